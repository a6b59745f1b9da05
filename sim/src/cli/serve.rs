//! `asyncdriver-sim serve`: closed-loop runs against a planner in another process.

use anyhow::{Context, Result, bail};
use asyncdriver_sim::bridge::{BridgeConfig, BridgeMode, BridgeStats, RemotePlanner};
use asyncdriver_sim::metrics;
use asyncdriver_sim::observation::ObservationConfig;
use asyncdriver_sim::report::{EvaluationReport, ScenarioResult};
use asyncdriver_sim::scenario::Scenario;
use asyncdriver_sim::scenarios::generate;
use asyncdriver_sim::simulation::{SimulationConfig, run_scenario};
use std::path::{Path, PathBuf};
use std::time::Duration;

#[derive(clap::Args)]
pub struct ServeArgs {
    /// Scenario file (.json/.bin) or `TYPE:SEED` (type id 0–13 or nuPlan name); repeatable.
    #[arg(long = "scenario", required = true)]
    scenarios: Vec<String>,
    #[arg(long, value_enum, default_value = "lock-step")]
    mode: BridgeMode,
    /// Lock-step: longest wait for each answer (ms).
    #[arg(long, default_value_t = 200)]
    deadline_ms: u64,
    /// Services are `<prefix>/scene` and `<prefix>/trajectory`; use a unique one per run.
    #[arg(long, default_value = asyncdriver_protocol::services::DEFAULT_PREFIX)]
    service_prefix: String,
    /// How long to wait for the planner process to connect (s).
    #[arg(long, default_value_t = 10.0)]
    connect_timeout_s: f64,
    /// Run only the first N iterations of each scenario.
    #[arg(long)]
    iterations: Option<usize>,
    /// Planner name in the report.
    #[arg(long, default_value = "remote")]
    planner_name: String,
    /// Write the evaluation report here (JSON, the `eval`/`merge` format).
    #[arg(long)]
    out: Option<PathBuf>,
    /// Write the per-scenario bridge statistics here (JSON).
    #[arg(long)]
    stats_out: Option<PathBuf>,
    /// How reactive agents behave (default: traffic on long-tail families, else nuplan).
    #[arg(long, value_enum)]
    agents: Option<asyncdriver_sim::agents::AgentBehaviour>,
    /// The planner, and through its scenes the LLM daemon, see only the objects in sight of
    /// the ego.
    #[arg(long)]
    occlusion: bool,
    /// Neighbour rows given to static objects (cones, barriers) in the frames; set it to the
    /// planner weights' `static_object_rows` (0: agents only, the reference's observation).
    #[arg(long, default_value_t = 0)]
    static_object_rows: usize,
}

/// `FILE` if it exists, else `TYPE:SEED`.
fn load_scenario(spec: &str) -> Result<Scenario> {
    let path = Path::new(spec);
    if path.exists() {
        return Scenario::read(path).with_context(|| format!("reading scenario {spec}"));
    }
    let Some((ty, seed)) = spec.rsplit_once(':') else {
        bail!("scenario {spec:?} is neither an existing file nor TYPE:SEED");
    };
    let ty = super::generate::parse_type(ty)?;
    let seed: u64 = seed.parse().with_context(|| format!("seed {seed:?} in {spec:?} is not a number"))?;
    generate(ty, seed).with_context(|| format!("generating {spec}"))
}

#[derive(serde::Serialize)]
struct ScenarioStats<'a> {
    scenario: &'a str,
    bridge: &'a BridgeStats,
}

pub fn run(args: ServeArgs) -> Result<()> {
    let mut scenarios = args.scenarios.iter().map(|s| load_scenario(s)).collect::<Result<Vec<_>>>()?;
    if let Some(n) = args.iterations {
        for sc in &mut scenarios {
            sc.num_iterations = sc.num_iterations.min(n.max(2));
        }
    }
    let cfg = BridgeConfig {
        mode: args.mode,
        deadline: Duration::from_millis(args.deadline_ms),
        service_prefix: args.service_prefix.clone(),
        planner_name: args.planner_name.clone(),
        observation: ObservationConfig::simulation().with_static_object_rows(args.static_object_rows),
        ..BridgeConfig::default()
    };
    let mut planner = RemotePlanner::new(cfg)?;
    eprintln!("waiting for a planner on {}/{{scene,trajectory}} ...", args.service_prefix);
    planner.wait_for_planner(Duration::from_secs_f64(args.connect_timeout_s.max(0.0)))?;

    let mut results = Vec::new();
    let mut per_scenario: Vec<(String, BridgeStats)> = Vec::new();
    for sc in &scenarios {
        let behaviour = args.agents.unwrap_or_else(|| asyncdriver_sim::agents::AgentBehaviour::default_for(sc));
        let sim = SimulationConfig {
            agents: asyncdriver_sim::agents::IdmAgentsConfig { behaviour, ..Default::default() },
            occlusion: args.occlusion,
            ..SimulationConfig::default()
        };
        let history = run_scenario(sc, &mut planner, &sim)?;
        let stats = planner.take_stats();
        if planner.terminated() {
            eprintln!("terminated by signal during {}; its result is discarded", sc.name);
            break;
        }
        let evaluation = metrics::evaluate(&history, sc, &history.vehicle);
        let mut result = ScenarioResult::from_history(sc, &history, evaluation.scores);
        result.compliance = metrics::compliance::judge(&history, sc, &evaluation);
        results.push(result);
        eprintln!("{}: score {:.3}, {} misses", sc.name, evaluation.score, stats.misses);
        per_scenario.push((sc.name.clone(), stats));
    }
    let completed = results.len();
    if completed > 0 {
        let report = EvaluationReport::new("serve", results)?;
        print!("{report}");
        if let Some(out) = &args.out {
            report.write_json(out)?;
        }
    }
    println!("\n{}", planner.total_stats());
    if let Some(path) = &args.stats_out {
        let rows: Vec<ScenarioStats> =
            per_scenario.iter().map(|(s, b)| ScenarioStats { scenario: s, bridge: b }).collect();
        let json = serde_json::to_string_pretty(&rows)?;
        std::fs::write(path, json).with_context(|| format!("writing {}", path.display()))?;
    }
    if planner.terminated() {
        bail!("terminated by signal after {completed} of {} scenarios", scenarios.len());
    }
    Ok(())
}
