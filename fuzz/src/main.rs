//! `asyncdriver-fuzz`: a campaign over every target (or those named), with a progress bar per
//! target and a table of the figures at the end. Exits 1 when an input panicked or hung.

use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Duration;

use anyhow::{Result, bail};
use asyncdriver_fuzz::{FuzzConfig, SeedSource, fuzz, targets};
use clap::Parser;
use indicatif::{ProgressBar, ProgressStyle};

#[derive(Debug, Parser)]
#[command(name = "asyncdriver-fuzz", about = "Mutation-fuzz every reader of outside input")]
struct Args {
    /// Targets to run, comma-separated (default: all; `--list` names them).
    #[arg(long, value_delimiter = ',')]
    targets: Vec<String>,
    /// Print the targets and exit.
    #[arg(long)]
    list: bool,
    /// Mutated inputs per target.
    #[arg(long, default_value_t = 100_000)]
    inputs: u64,
    /// Seed of the mutation stream.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// An input slower than this counts as a hang (ms).
    #[arg(long, default_value_t = 2_000)]
    hang_ms: u64,
    /// An input still running after this long ends the run (s).
    #[arg(long, default_value_t = 60)]
    abort_s: u64,
    /// Where panicking and hanging inputs are saved.
    #[arg(long, default_value = "out/fuzz-crashes")]
    crashes: PathBuf,
    /// CPU threads of the model targets' kernels (candle reads `RAYON_NUM_THREADS`); one keeps
    /// a run on one core and out of the kernels' spin barriers.
    #[arg(long, default_value_t = 1)]
    threads: usize,
    /// Real-data root for the importers' seeds (default: `$ASYNCDRIVER_DATA` or `../shared/data`).
    #[arg(long)]
    data: Option<PathBuf>,
}

fn main() -> ExitCode {
    let args = Args::parse();
    if std::env::var_os("RAYON_NUM_THREADS").is_none() {
        // SAFETY: at the start of main, before any other thread exists.
        unsafe { std::env::set_var("RAYON_NUM_THREADS", args.threads.max(1).to_string()) };
    }
    match run(args) {
        Ok(true) => ExitCode::SUCCESS,
        Ok(false) => ExitCode::FAILURE,
        Err(e) => {
            eprintln!("asyncdriver-fuzz: {e:#}");
            ExitCode::from(2)
        }
    }
}

fn run(args: Args) -> Result<bool> {
    let all = targets::all();
    if args.list {
        for t in &all {
            println!("{:<16} {}", t.name, t.about);
        }
        return Ok(true);
    }
    for name in &args.targets {
        if !all.iter().any(|t| t.name == name) {
            bail!("no target {name:?}; --list names them");
        }
    }
    let chosen: Vec<_> =
        all.iter().filter(|t| args.targets.is_empty() || args.targets.contains(&t.name.to_string())).collect();
    let source = SeedSource { data_root: args.data.clone().unwrap_or_else(asyncdriver_sim::import::data_root) };
    let cfg = FuzzConfig {
        inputs: args.inputs,
        seed: args.seed,
        hang_after: Duration::from_millis(args.hang_ms),
        abort_after: Duration::from_secs(args.abort_s),
        crash_dir: Some(args.crashes.clone()),
        ..Default::default()
    };
    println!("host: {}", asyncdriver_hostinfo::Host::detect().describe());
    println!(
        "knobs: {} inputs per target, mutation seed {}, {} kernel thread(s), hang after {} ms, abort after {} s, data root {}, scratch {}, release build: {}",
        cfg.inputs,
        cfg.seed,
        args.threads.max(1),
        args.hang_ms,
        args.abort_s,
        source.data_root.display(),
        asyncdriver_fuzz::run::scratch_root().display(),
        !cfg!(debug_assertions)
    );
    let mut rows = Vec::new();
    let mut clean = true;
    for target in chosen {
        let seeds = match (target.seeds)(&source) {
            Ok(s) => s,
            Err(reason) => {
                println!("{}: skipped: {reason}", target.name);
                clean = false;
                continue;
            }
        };
        let pb = ProgressBar::new(cfg.inputs);
        pb.set_style(ProgressStyle::with_template("{prefix:>16} {bar:40} {pos}/{len} {per_sec} eta {eta}")?);
        pb.set_prefix(target.name);
        let report = fuzz(target, &seeds, &cfg, |n| pb.set_position(n));
        pb.finish_and_clear();
        if report.panics > 0 || report.hangs > 0 || report.seeds_refused > 0 {
            clean = false;
        }
        println!(
            "{}: {} inputs in {:.0} s, {} accepted, {} rejected, {} panics, {} hangs",
            target.name,
            report.inputs,
            report.elapsed.as_secs_f64(),
            report.accepted,
            report.rejected,
            report.panics,
            report.hangs
        );
        if let Some(p) = &report.first_panic {
            println!("{}: {p}", target.name);
        }
        for p in &report.saved {
            println!("{}: saved {}", target.name, p.display());
        }
        rows.push(report);
    }
    println!();
    println!(
        "| target | seeds (largest, bytes) | inputs | accepted | rejected | distinct errors | panics | hangs | slowest (ms) | inputs/s |"
    );
    println!("|---|---|---|---|---|---|---|---|---|---|");
    for r in &rows {
        println!(
            "| {} | {} ({}) | {} | {} | {} | {} | {} | {} | {:.1} | {:.0} |",
            r.target,
            r.seeds,
            r.largest_seed,
            r.inputs,
            r.accepted,
            r.rejected,
            r.distinct_errors,
            r.panics,
            r.hangs,
            r.slowest.as_secs_f64() * 1e3,
            r.rate()
        );
    }
    Ok(clean)
}
