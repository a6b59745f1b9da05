//! `asyncdriver-planner-eval`: the GameFormer planner in the simulator's closed loop on a split,
//! reported beside the baselines exactly as `asyncdriver-sim eval` reports them.

use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};

use anyhow::{Context, Result, bail};
use asyncdriver_eval::GameFormerPlanner;
use asyncdriver_model::gameformer::GameFormerConfig;
use asyncdriver_planner::network::{named_config, read_config};
use asyncdriver_planner::pipeline::PlannerCounters;
use asyncdriver_planner::validator::ValidationFailure;
use asyncdriver_planner::{FramePlanner, PlannerConfig, PlanningNetwork, PostProcessMode};
use asyncdriver_sim::eval::{self, CustomPlanner, EvalOptions, PlannerKind};
use asyncdriver_sim::observation::ObservationConfig;
use asyncdriver_sim::render::{self, RenderOptions};
use asyncdriver_sim::report::EvaluationReport;
use asyncdriver_sim::scenario::{Scenario, ScenarioType};
use asyncdriver_sim::scenarios;
use asyncdriver_sim::simulation::{AgentMode, SimulationConfig};
use clap::Parser;

#[derive(Parser)]
#[command(about = "Closed-loop evaluation of the GameFormer planner beside the baselines")]
struct Args {
    /// A split name (hard20, random20, ...), a split file, or a directory of scenario files.
    #[arg(long, default_value = "hard20")]
    split: String,
    /// GameFormer weights (safetensors). Its configuration is read from gameformer.json,
    /// config.json or config.toml next to it unless --model-config or --model-size is given.
    #[arg(long, required_unless_present = "fresh_weights")]
    weights: Option<PathBuf>,
    /// Plan with randomly initialised weights (pipeline checks only: the plans mean nothing).
    #[arg(long, conflicts_with = "weights")]
    fresh_weights: bool,
    /// GameFormerConfig file (JSON or TOML).
    #[arg(long, conflicts_with = "model_size")]
    model_config: Option<PathBuf>,
    /// A shipped GameFormerConfig: paper, cpu_default, cpu_small or tiny.
    #[arg(long)]
    model_size: Option<String>,
    /// Planner configuration (TOML: `[postprocess]`, `[validator]`).
    #[arg(long)]
    config: Option<PathBuf>,
    /// Execute the raw network plan (ablation of the post-processing).
    #[arg(long)]
    raw: bool,
    /// Run both the post-processed and the raw planner.
    #[arg(long, conflicts_with = "raw")]
    ablation: bool,
    /// Baselines run beside it (comma-separated; `--baselines` with no value for none).
    #[arg(long, value_enum, value_delimiter = ',', num_args = 0.., default_value = "log-replay,idm,pdm-closed")]
    baselines: Vec<PlannerKind>,
    /// Worker threads (scenarios run in parallel).
    #[arg(long, default_value_t = 2)]
    jobs: usize,
    /// Evaluate only shard i of n (`i/n`, 0-based).
    #[arg(long, default_value = "0/1", value_parser = eval::parse_shard)]
    shard: (usize, usize),
    /// Agents replay their logs instead of reacting to the ego.
    #[arg(long)]
    non_reactive: bool,
    /// How reactive agents behave (default: what the split names, else nuplan; traffic for a
    /// rendered long-tail scenario).
    #[arg(long, value_enum)]
    agents: Option<asyncdriver_sim::agents::AgentBehaviour>,
    /// GameFormer and the baselines see only the objects in sight of the ego.
    #[arg(long)]
    occlusion: bool,
    /// Directory for report.json and report.csv (default: `out/planner-eval-<split>`).
    #[arg(long)]
    out_dir: Option<PathBuf>,
    /// Hide the progress bar.
    #[arg(long)]
    quiet: bool,
    /// Instead of evaluating a split: run the first GameFormer variant on one generated scenario
    /// (`TYPE:SEED`, type name or id) and write a bird's-eye GIF of it to `--gif-out`.
    #[arg(long, requires = "gif_out")]
    render: Option<String>,
    /// The GIF written by `--render`.
    #[arg(long)]
    gif_out: Option<PathBuf>,
    /// `--render`: GIF frame stride (every k-th 10 Hz sample) and image size (px).
    #[arg(long, default_value_t = RenderOptions::default().gif_stride)]
    gif_stride: usize,
    #[arg(long, default_value_t = RenderOptions::default().width_px)]
    size: u32,
    /// `--render`: also write the frame of each of these iterations as `<gif-out>-<ITER>.png`
    /// (comma-separated), to look at one moment closely.
    #[arg(long, value_delimiter = ',')]
    png_at: Vec<usize>,
}

/// `TYPE:SEED` → the generated scenario.
fn generated_scenario(spec: &str) -> Result<Scenario> {
    let Some((ty, seed)) = spec.split_once(':') else { bail!("{spec:?} is not TYPE:SEED") };
    let ty = match ty.parse::<usize>() {
        Ok(id) => ScenarioType::from_id(id),
        Err(_) => ScenarioType::from_name(ty),
    }
    .with_context(|| format!("unknown scenario type {ty:?}"))?;
    let seed: u64 = seed.parse().with_context(|| format!("seed {seed:?} is not a number"))?;
    Ok(scenarios::generate(ty, seed)?)
}

fn model_config(args: &Args) -> Result<Option<GameFormerConfig>> {
    if let Some(path) = &args.model_config {
        return Ok(Some(read_config(path)?));
    }
    match &args.model_size {
        Some(name) => match named_config(name) {
            Some(cfg) => Ok(Some(cfg)),
            None => bail!("unknown --model-size {name:?} (paper, cpu_default, cpu_small, tiny)"),
        },
        None => Ok(None),
    }
}

fn load_network(args: &Args) -> Result<PlanningNetwork> {
    let cfg = model_config(args)?;
    if args.fresh_weights {
        let cfg = cfg.unwrap_or_else(GameFormerConfig::cpu_default);
        eprintln!("WARNING: freshly initialised weights; the plans mean nothing (pipeline check only)");
        return Ok(PlanningNetwork::fresh(&cfg)?);
    }
    let Some(weights) = &args.weights else { bail!("--weights or --fresh-weights is required") };
    Ok(match cfg {
        Some(cfg) => PlanningNetwork::load_with_config(weights, &cfg)?,
        None => PlanningNetwork::load(weights)?,
    })
}

fn print_counters(name: &str, c: &PlannerCounters) {
    let p = &c.postprocess;
    let v = &c.validator;
    let failures: Vec<String> = ValidationFailure::KIND_NAMES
        .iter()
        .zip(v.failures)
        .filter(|(_, n)| *n > 0)
        .map(|(k, n)| format!("{k} {n}"))
        .collect();
    println!(
        "{name}: {} ticks, network errors {}, observation mismatches {}; post-process optimised {} raw {} no-path {} fallback {} slack-active {} lane-paths {} stop-intents {}; \
         validator passed {}/{} (republished {}, stopped {}; {})",
        c.ticks,
        c.network_errors,
        c.observation_mismatches,
        p.optimised,
        p.raw,
        p.no_path,
        p.fallbacks,
        p.slack_active,
        p.lane_paths,
        p.stop_intents,
        v.passed,
        v.checked,
        v.republished,
        v.stopped,
        if failures.is_empty() { "no failures".to_string() } else { failures.join(", ") }
    );
}

fn main() -> Result<()> {
    asyncdriver_logging::init("warn", asyncdriver_logging::LogFormat::Text);
    let args = Args::parse();
    let base = match &args.config {
        Some(path) => PlannerConfig::from_toml_file(path)?,
        None => PlannerConfig::default(),
    };
    let network = load_network(&args)?;
    let mut modes = Vec::new();
    if args.raw {
        modes.push(PostProcessMode::Raw);
    } else {
        modes.push(base.postprocess.mode);
        if args.ablation {
            modes.push(match base.postprocess.mode {
                PostProcessMode::Raw => PostProcessMode::Projected,
                PostProcessMode::Projected => PostProcessMode::Raw,
            });
        }
    }
    let mut custom = Vec::new();
    let mut sinks = Vec::new();
    for mode in modes {
        let name = match mode {
            PostProcessMode::Projected => "gameformer",
            PostProcessMode::Raw => "gameformer-raw",
        };
        let mut cfg = base.clone();
        cfg.postprocess.mode = mode;
        let sink = Arc::new(Mutex::new(PlannerCounters::default()));
        sinks.push((name, sink.clone()));
        let net = network.clone();
        // The frames these weights were trained on: with their static-object rows, if any.
        let observation = ObservationConfig::simulation().with_static_object_rows(network.config().static_object_rows);
        custom.push(CustomPlanner {
            name: name.to_string(),
            build: Arc::new(move |_scenario| {
                Box::new(
                    GameFormerPlanner::new(name, FramePlanner::new(net.clone(), &cfg), observation.clone())
                        .with_counter_sink(sink.clone()),
                )
            }),
        });
    }

    if let (Some(spec), Some(out)) = (&args.render, &args.gif_out) {
        let scenario = Arc::new(generated_scenario(spec)?);
        let Some(first) = custom.first() else { bail!("no GameFormer variant to render") };
        let behaviour = args.agents.unwrap_or_else(|| asyncdriver_sim::agents::AgentBehaviour::default_for(&scenario));
        let sim = SimulationConfig {
            mode: if args.non_reactive { AgentMode::NonReactive } else { AgentMode::Reactive },
            agents: asyncdriver_sim::agents::IdmAgentsConfig { behaviour, ..Default::default() },
            occlusion: args.occlusion,
            ..SimulationConfig::default()
        };
        let (result, history) = eval::evaluate_planner(&scenario, (first.build)(&scenario), &sim)?;
        let opts = RenderOptions {
            gif_stride: args.gif_stride,
            width_px: args.size,
            height_px: args.size,
            ..Default::default()
        };
        let frames = render::render_gif(&scenario, &history, out, &opts)?;
        for &iteration in &args.png_at {
            let Some(sample) = history.samples.get(iteration) else {
                bail!("--png-at {iteration}: the run has {} samples", history.samples.len())
            };
            let png = out.with_extension(format!("{iteration}.png"));
            render::render_png(&scenario, sample, &png, &opts)?;
            println!("wrote {}", png.display());
        }
        println!(
            "{} {} score {:.4}; wrote {} ({frames} frames)",
            first.name,
            result.scenario,
            result.score,
            out.display()
        );
        return Ok(());
    }
    let set = eval::resolve_set(&args.split).map_err(anyhow::Error::msg)?;
    let label = Path::new(&args.split).file_stem().and_then(|s| s.to_str()).unwrap_or(&args.split).to_string();
    let count = set.known_len().unwrap_or(0);
    let opts = EvalOptions {
        planners: args.baselines.clone(),
        jobs: args.jobs,
        shard: args.shard,
        simulation: SimulationConfig {
            mode: if args.non_reactive { AgentMode::NonReactive } else { AgentMode::Reactive },
            agents: asyncdriver_sim::agents::IdmAgentsConfig {
                behaviour: args.agents.or(set.agent_behaviour()).unwrap_or_default(),
                ..Default::default()
            },
            occlusion: args.occlusion,
            ..SimulationConfig::default()
        },
        progress: !args.quiet,
    };
    let mcfg = network.config();
    eprintln!(
        "evaluating {} + {} on {label} ({count} scenarios in the split, shard {}/{}, {} jobs); GameFormer d_model {} \
         levels {} injection {} static-object rows {}, weights {:?}",
        custom.iter().map(|c| c.name.as_str()).collect::<Vec<_>>().join(", "),
        args.baselines.iter().map(|p| p.name()).collect::<Vec<_>>().join(", "),
        args.shard.0,
        args.shard.1,
        args.jobs,
        mcfg.d_model,
        mcfg.decoder_levels,
        mcfg.injection,
        mcfg.static_object_rows,
        network.source(),
    );
    let started = std::time::Instant::now();
    let results = eval::evaluate_set_with(&set, &opts, &custom)?;
    let elapsed = started.elapsed().as_secs_f64();
    let report = EvaluationReport::new(label.clone(), results)?;
    let out_dir = args.out_dir.clone().unwrap_or_else(|| PathBuf::from(format!("out/planner-eval-{label}")));
    std::fs::create_dir_all(&out_dir).with_context(|| format!("creating {}", out_dir.display()))?;
    report.write_json(&out_dir.join("report.json"))?;
    report.write_csv(&out_dir.join("report.csv"))?;
    print!("{report}");
    for (name, sink) in &sinks {
        let c = *sink.lock().map_err(|_| anyhow::anyhow!("counter sink poisoned"))?;
        print_counters(name, &c);
    }
    println!("wall time {elapsed:.1} s; report written to {}", out_dir.join("report.json").display());
    Ok(())
}
