//! Instructed-scenario generation rate beside plain generation of the same bases (one thread).
//!
//! `cargo bench -p asyncdriver-sim --bench instructed -- [--entries N]`: the first N entries of
//! the `instruct` split (default 40); per entry, the base `generate` and the instructed
//! `instruct` (which regenerates the base and rolls the world out again with the commands).

use asyncdriver_sim::report::quantile;
use asyncdriver_sim::scenarios::{self, instructed, splits};
use std::time::Instant;

/// The machine's CPU, cores and kernel-selecting flags, for the table's header.
fn cpu_model() -> String {
    asyncdriver_hostinfo::Host::detect().describe()
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let entries: usize = args
        .iter()
        .position(|a| a == "--entries")
        .and_then(|i| args.get(i + 1))
        .and_then(|v| v.parse().ok())
        .unwrap_or(40);
    let split = splits::load_split("instruct").expect("sim/splits/instruct.toml");
    // Spread the sample over the families.
    let step = (split.scenarios.len() / entries.max(1)).max(1);
    let sample: Vec<_> = split.scenarios.iter().step_by(step).take(entries).collect();
    let (mut base_ms, mut inst_ms) = (Vec::new(), Vec::new());
    for e in &sample {
        let t = Instant::now();
        scenarios::generate(e.scenario_type, e.seed).expect("base generates");
        base_ms.push(t.elapsed().as_secs_f64() * 1e3);
        let t = Instant::now();
        instructed::instruct_entry(e).expect("instructed generates");
        inst_ms.push(t.elapsed().as_secs_f64() * 1e3);
    }
    println!("instructed-scenario generation, {} entries of `instruct`, one thread, CPU {}", sample.len(), cpu_model());
    println!("| what | p50 ms | p90 ms | mean ms | scenarios per hour per core |");
    println!("|---|---|---|---|---|");
    for (what, ms) in
        [("base scenario (`generate`, baseline)", &base_ms), ("instructed scenario (`instruct`)", &inst_ms)]
    {
        let mean = ms.iter().sum::<f64>() / ms.len().max(1) as f64;
        println!(
            "| {what} | {:.1} | {:.1} | {:.1} | {:.0} |",
            quantile(ms, 0.5),
            quantile(ms, 0.9),
            mean,
            3.6e6 / mean.max(1e-9)
        );
    }
}
