//! Closed-loop cost table: simulation step without the planner, planning time of PDM-Closed
//! beside IDM and log replay, for nuPlan's IDM agents, the traffic-like agents
//! ([`AgentBehaviour::Traffic`]: drawn drivers, MOBIL lane changes) and the occluded
//! observation, and (with `--full SPLIT`) the wall time of a whole evaluation under the agents
//! the split names.
//!
//! `cargo bench -p asyncdriver-sim --bench closed_loop -- [--per-type N] [--full hard20] [--jobs 2]`

use asyncdriver_sim::agents::{AgentBehaviour, IdmAgentsConfig};
use asyncdriver_sim::eval::{self, EvalOptions, PlannerKind, ScenarioSet};
use asyncdriver_sim::report::quantile;
use asyncdriver_sim::scenario::ScenarioType;
use asyncdriver_sim::scenarios;
use asyncdriver_sim::simulation::{AgentMode, SimulationConfig};
use std::sync::Arc;
use std::time::Instant;

/// The machine's CPU, cores and kernel-selecting flags, for the table's header.
fn cpu_model() -> String {
    asyncdriver_hostinfo::Host::detect().describe()
}

fn arg_value(args: &[String], name: &str) -> Option<String> {
    args.iter().position(|a| a == name).and_then(|i| args.get(i + 1).cloned())
}

struct Row {
    what: String,
    n: usize,
    p50_ms: f64,
    p99_ms: f64,
    max_ms: f64,
}

fn row(what: impl Into<String>, samples_ms: &[f64]) -> Row {
    Row {
        what: what.into(),
        n: samples_ms.len(),
        p50_ms: quantile(samples_ms, 0.5),
        p99_ms: quantile(samples_ms, 0.99),
        max_ms: samples_ms.iter().copied().fold(0.0, f64::max),
    }
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let per_type: u64 = arg_value(&args, "--per-type").and_then(|v| v.parse().ok()).unwrap_or(1);
    let jobs: usize = arg_value(&args, "--jobs").and_then(|v| v.parse().ok()).unwrap_or(2);
    let full = arg_value(&args, "--full");

    println!("closed-loop benchmark");
    println!(
        "hardware: {} ({} logical cores); build: {}; scenarios: {per_type} per type x 14 (random20 seeds)",
        cpu_model(),
        std::thread::available_parallelism().map(|n| n.get()).unwrap_or(0),
        if cfg!(debug_assertions) { "debug" } else { "release" }
    );

    let split = scenarios::splits::random20();
    let mut chosen = Vec::new();
    for ty in ScenarioType::ALL {
        chosen.extend(split.scenarios.iter().filter(|e| e.scenario_type == ty).take(per_type as usize).cloned());
    }
    let scenarios: Vec<Arc<_>> = chosen
        .iter()
        .map(|e| Arc::new(scenarios::generate(e.scenario_type, e.seed).expect("split scenarios generate")))
        .collect();

    let mut rows = Vec::new();
    let traffic = IdmAgentsConfig { behaviour: AgentBehaviour::Traffic, ..IdmAgentsConfig::default() };
    let configs = [
        ("reactive", SimulationConfig::default()),
        ("traffic", SimulationConfig { agents: traffic, ..SimulationConfig::default() }),
        ("traffic+occl", SimulationConfig { agents: traffic, occlusion: true, ..SimulationConfig::default() }),
        ("non-reactive", SimulationConfig { mode: AgentMode::NonReactive, ..SimulationConfig::default() }),
    ];
    for (label, cfg) in configs {
        let mode = cfg.mode;
        for kind in PlannerKind::BASELINES {
            if (mode == AgentMode::NonReactive || label == "traffic+occl") && kind != PlannerKind::LogReplay {
                continue;
            }
            let mut plan_ms = Vec::new();
            let mut step_ms = Vec::new();
            for sc in &scenarios {
                let start = Instant::now();
                let (_, history) = eval::evaluate_one(sc, kind, &cfg).expect("closed loop runs");
                let total = start.elapsed().as_secs_f64() * 1e3;
                let planning: f64 = history.planning_time_s.iter().sum::<f64>() * 1e3;
                let n = history.samples.len().max(1) as f64;
                step_ms.push((total - planning) / n);
                plan_ms.extend(history.planning_time_s.iter().map(|t| t * 1e3));
            }
            rows.push(row(format!("{label:<12} {:<10} planner call", kind.name()), &plan_ms));
            rows.push(row(format!("{label:<12} {:<10} sim step (no planner, incl. metrics)", kind.name()), &step_ms));
        }
    }
    println!("\n{:<58} {:>7} {:>9} {:>9} {:>9}", "what (per iteration)", "n", "p50 ms", "p99 ms", "max ms");
    for r in &rows {
        println!("{:<58} {:>7} {:>9.3} {:>9.3} {:>9.3}", r.what, r.n, r.p50_ms, r.p99_ms, r.max_ms);
    }
    println!("(sim step = (run wall time - planner time) / iterations; it includes the final metric evaluation)");

    if let Some(name) = full {
        let split = scenarios::splits::load_split(&name).expect("split exists");
        let n = split.scenarios.len();
        let agents = IdmAgentsConfig { behaviour: split.agents.unwrap_or_default(), ..IdmAgentsConfig::default() };
        for kind in [PlannerKind::Idm, PlannerKind::PdmClosed] {
            let opts = EvalOptions {
                planners: vec![kind],
                jobs,
                shard: (0, 1),
                simulation: SimulationConfig { agents, ..SimulationConfig::default() },
                progress: false,
            };
            let start = Instant::now();
            let results = eval::evaluate_set(&ScenarioSet::Split(split.clone()), &opts).expect("evaluation runs");
            let mean = results.iter().map(|r| r.score).sum::<f64>() / results.len().max(1) as f64;
            println!(
                "whole {name} ({n} scenarios, {:?} agents) with {:<10} {jobs} jobs: {:>7.1} s wall, score {:.2}",
                agents.behaviour,
                kind.name(),
                start.elapsed().as_secs_f64(),
                100.0 * mean
            );
        }
    }
}
