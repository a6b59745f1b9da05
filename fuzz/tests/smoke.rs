//! A short pass of every fuzz target (the campaign figures come from `asyncdriver-fuzz`): each
//! seed must be accepted, and no mutant may panic or hang.

use std::time::Duration;

use asyncdriver_fuzz::{FuzzConfig, SeedSource, fuzz, targets};

/// Mutants per target: the fast readers get more, the importers of megabyte scenes fewer.
fn inputs(name: &str) -> u64 {
    match name {
        "records" | "ctl-args" => 3_000,
        "daemon-commands" => 1_000,
        "gguf" | "safetensors" | "commonroad" => 200,
        _ => 60,
    }
}

#[test]
fn no_target_panics_or_hangs_on_a_short_pass() {
    let source = SeedSource { data_root: asyncdriver_sim::import::data_root() };
    let mut ran = Vec::new();
    for target in targets::all() {
        let seeds = match (target.seeds)(&source) {
            Ok(s) => s,
            // Only the importers' seeds come from outside the code.
            Err(reason) if ["commonroad", "gpudrive", "scenarionet", "waymo", "av2"].contains(&target.name) => {
                eprintln!("skipping {}: {reason}", target.name);
                continue;
            }
            Err(reason) => panic!("{}: no seeds: {reason}", target.name),
        };
        let cfg = FuzzConfig {
            inputs: inputs(target.name),
            seed: 20261225,
            hang_after: Duration::from_secs(30),
            ..Default::default()
        };
        let r = fuzz(&target, &seeds, &cfg, |_| {});
        assert_eq!(r.seeds_refused, 0, "{}: a seed was refused: {:?}", target.name, r.first_panic);
        assert_eq!(
            r.panics, 0,
            "{}: {} of {} inputs panicked, first: {:?}",
            target.name, r.panics, r.inputs, r.first_panic
        );
        assert_eq!(r.hangs, 0, "{}: {} inputs took over 30 s", target.name, r.hangs);
        assert_eq!(r.accepted + r.rejected, r.inputs, "{}: every input is accepted or rejected", target.name);
        ran.push(target.name);
    }
    for name in ["records", "ctl-args", "daemon-commands", "gguf", "safetensors", "scenario"] {
        assert!(ran.contains(&name), "{name} did not run");
    }
}
