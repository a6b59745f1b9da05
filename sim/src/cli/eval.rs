//! `asyncdriver-sim eval`, `render` and `make-split`: closed-loop runs of the shipped planners.

use anyhow::{Context, Result, bail};
use asyncdriver_sim::eval::{self, EvalOptions, PlannerKind, ScenarioSet};
use asyncdriver_sim::render::{self, RenderOptions};
use asyncdriver_sim::report::EvaluationReport;
use asyncdriver_sim::scenario::Scenario;
use asyncdriver_sim::scenarios::{self, splits};
use asyncdriver_sim::simulation::{AgentMode, SimulationConfig};
use std::path::{Path, PathBuf};
use std::sync::Arc;

#[derive(Clone, Copy, clap::ValueEnum)]
pub enum Mode {
    /// IDM agents react to the ego (nuPlan closed_loop_reactive_agents).
    Reactive,
    /// Every agent replays its log.
    NonReactive,
}

impl From<Mode> for AgentMode {
    fn from(m: Mode) -> Self {
        match m {
            Mode::Reactive => AgentMode::Reactive,
            Mode::NonReactive => AgentMode::NonReactive,
        }
    }
}

#[derive(clap::Args)]
pub struct EvalArgs {
    /// Planners to evaluate (comma-separated).
    #[arg(long, value_enum, value_delimiter = ',', default_value = "log-replay,idm,pdm-closed")]
    pub planner: Vec<PlannerKind>,
    /// A split name (hard20, random20, hard20_candidates), a split file, or a directory of
    /// scenario files.
    #[arg(long, default_value = "hard20")]
    pub split: String,
    /// Worker threads (scenarios run in parallel).
    #[arg(long, default_value_t = 2)]
    pub jobs: usize,
    /// Evaluate only shard i of n (`i/n`, 0-based): scenario k belongs to shard k mod n.
    #[arg(long, default_value = "0/1", value_parser = eval::parse_shard)]
    pub shard: (usize, usize),
    #[arg(long, value_enum, default_value = "reactive")]
    pub mode: Mode,
    /// Reactive agents exactly as nuPlan's on recorded scenarios too: IDM target speed = the
    /// speed limit, 1.5 s headway (by default agents there keep their logged speed and gap).
    #[arg(long)]
    pub nuplan_agents: bool,
    /// How reactive agents behave (default: what the split names, else nuplan).
    #[arg(long, value_enum)]
    pub agents: Option<asyncdriver_sim::agents::AgentBehaviour>,
    /// Planners see only the objects in sight of the ego (line of sight past vehicles and
    /// static objects); by default they see every object, as in nuPlan.
    #[arg(long)]
    pub occlusion: bool,
    /// Directory for report.json and report.csv (default: out/eval-<split>[-shard-i-of-n]).
    #[arg(long)]
    pub out_dir: Option<PathBuf>,
    /// Hide the progress bar.
    #[arg(long)]
    pub quiet: bool,
}

fn split_label(spec: &str) -> String {
    Path::new(spec).file_stem().and_then(|s| s.to_str()).unwrap_or(spec).to_string()
}

pub fn run_eval(args: EvalArgs) -> Result<()> {
    let set = eval::resolve_set(&args.split).map_err(anyhow::Error::msg)?;
    let label = split_label(&args.split);
    let opts = EvalOptions {
        planners: args.planner.clone(),
        jobs: args.jobs,
        shard: args.shard,
        simulation: SimulationConfig {
            mode: args.mode.into(),
            agents: agents_config(args.nuplan_agents, args.agents.or(set.agent_behaviour())),
            occlusion: args.occlusion,
            ..SimulationConfig::default()
        },
        progress: !args.quiet,
    };
    let count = set.known_len().unwrap_or(0);
    eprintln!(
        "evaluating {} on {label} ({} scenarios in the split, shard {}/{}, {} jobs, {} agents{}{})",
        args.planner.iter().map(|p| p.name()).collect::<Vec<_>>().join(", "),
        count,
        args.shard.0,
        args.shard.1,
        args.jobs,
        match args.mode {
            Mode::Reactive => "reactive",
            Mode::NonReactive => "non-reactive",
        },
        match (args.mode, opts.simulation.agents.behaviour) {
            (Mode::Reactive, asyncdriver_sim::agents::AgentBehaviour::Traffic) => " (traffic)",
            _ => "",
        },
        if args.occlusion { ", occluded observation" } else { "" }
    );
    let started = std::time::Instant::now();
    let results = eval::evaluate_set(&set, &opts)?;
    let elapsed = started.elapsed().as_secs_f64();
    let report = EvaluationReport::new(label.clone(), results)?;
    let out_dir = args.out_dir.unwrap_or_else(|| {
        let shard =
            if args.shard.1 > 1 { format!("-shard-{}-of-{}", args.shard.0, args.shard.1) } else { String::new() };
        PathBuf::from(format!("out/eval-{label}{shard}"))
    });
    std::fs::create_dir_all(&out_dir).with_context(|| format!("creating {}", out_dir.display()))?;
    report.write_json(&out_dir.join("report.json"))?;
    report.write_csv(&out_dir.join("report.csv"))?;
    print!("{report}");
    println!("wall time {elapsed:.1} s; report written to {}", out_dir.join("report.json").display());
    Ok(())
}

#[derive(clap::Args)]
pub struct RenderArgs {
    /// A scenario file, `TYPE:SEED` for a generated one (type id or name), or `SPLIT#INDEX`.
    pub scenario: String,
    #[arg(long, value_enum, default_value = "pdm-closed")]
    pub planner: PlannerKind,
    /// Output picture: `.png` (the frame at `--iteration`) or `.gif` (the whole run).
    #[arg(long)]
    pub out: PathBuf,
    /// Iteration drawn into a PNG.
    #[arg(long, default_value_t = 0)]
    pub iteration: usize,
    /// Draw every k-th iteration into a GIF.
    #[arg(long, default_value_t = 2)]
    pub stride: usize,
    /// Image width and height (px).
    #[arg(long, default_value_t = RenderOptions::default().width_px)]
    pub size: u32,
    #[arg(long, value_enum, default_value = "reactive")]
    pub mode: Mode,
    /// Reactive agents exactly as nuPlan's on recorded scenarios too: IDM target speed = the
    /// speed limit, 1.5 s headway (by default agents there keep their logged speed and gap).
    #[arg(long)]
    pub nuplan_agents: bool,
    /// How reactive agents behave (default: traffic on a long-tail family, else nuplan).
    #[arg(long, value_enum)]
    pub agents: Option<asyncdriver_sim::agents::AgentBehaviour>,
    /// The planner sees only the objects in sight of the ego.
    #[arg(long)]
    pub occlusion: bool,
}

fn agents_config(
    nuplan: bool,
    behaviour: Option<asyncdriver_sim::agents::AgentBehaviour>,
) -> asyncdriver_sim::agents::idm::IdmAgentsConfig {
    let default = asyncdriver_sim::agents::idm::IdmAgentsConfig {
        behaviour: behaviour.unwrap_or_default(),
        ..Default::default()
    };
    if nuplan { default.nuplan_on_recordings() } else { default }
}

/// Reads a scenario file or a recording (the first scenario of any format `import` reads), or
/// generates `TYPE:SEED` or the entry `SPLIT#INDEX` of a split (0-based; an instructed entry of
/// `instruct` gives its instructed scenario; a real split's entry is imported).
pub fn load_scenario(spec: &str) -> Result<Scenario> {
    use asyncdriver_sim::import::{self, real_splits};
    let path = Path::new(spec);
    if path.exists() {
        return match Scenario::read(path) {
            Ok(sc) => Ok(sc),
            Err(read_error) => {
                let Some(source) = import::Source::guess(path) else { return Err(read_error.into()) };
                let mut all = import::import(source, path).with_context(|| {
                    format!("{} is neither a scenario file ({read_error}) nor a recording", path.display())
                })?;
                if all.is_empty() {
                    bail!("{} holds no scenario", path.display());
                }
                Ok(all.swap_remove(0))
            }
        };
    }
    if let Some((split, index)) = spec.rsplit_once('#') {
        let index: usize = index.parse().with_context(|| format!("entry {index:?} is not a number"))?;
        if real_splits::REAL_SPLITS.contains(&split) {
            let entries = real_splits::resolve(split)?;
            let e = entries
                .get(index)
                .with_context(|| format!("split {split} has {} entries, not {}", entries.len(), index + 1))?;
            return Ok(e.load()?);
        }
        let split = splits::load_split(split)?;
        let e = split.scenarios.get(index).with_context(|| {
            format!("split {} has {} entries, not {}", split.name, split.scenarios.len(), index + 1)
        })?;
        if e.commands.is_empty() {
            return Ok(scenarios::generate(e.scenario_type, e.seed)?);
        }
        return scenarios::instructed::instruct_entry(e).map(|i| i.instructed).map_err(anyhow::Error::msg);
    }
    let Some((ty, seed)) = spec.split_once(':') else {
        bail!("{spec:?} is neither a scenario file nor TYPE:SEED");
    };
    let ty = super::generate::parse_type(ty)?;
    let seed: u64 = seed.parse().with_context(|| format!("seed {seed:?} is not a number"))?;
    Ok(scenarios::generate(ty, seed)?)
}

pub fn run_render(args: RenderArgs) -> Result<()> {
    let scenario = Arc::new(load_scenario(&args.scenario)?);
    let behaviour =
        Some(args.agents.unwrap_or_else(|| asyncdriver_sim::agents::AgentBehaviour::default_for(&scenario)));
    let cfg = SimulationConfig {
        mode: args.mode.into(),
        agents: agents_config(args.nuplan_agents, behaviour),
        occlusion: args.occlusion,
        ..SimulationConfig::default()
    };
    let (result, history) = eval::evaluate_one(&scenario, args.planner, &cfg)?;
    let compliance_label = result.compliance.as_ref().map(|c| match (c.complied, c.time_to_comply_s) {
        (true, Some(t)) => format!("VERDICT: COMPLIED IN {t:.1} S"),
        (true, None) => "VERDICT: COMPLIED (REFUSED SAFELY)".to_string(),
        (false, _) => format!("VERDICT: NOT OBEYED - {}", c.reason),
    });
    let opts = RenderOptions {
        gif_stride: args.stride,
        width_px: args.size.max(64),
        height_px: args.size.max(64),
        compliance_label,
        vehicle: history.vehicle,
        ..RenderOptions::default()
    };
    match args.out.extension().and_then(|e| e.to_str()) {
        Some("gif") => {
            let frames = render::render_gif(&scenario, &history, &args.out, &opts)?;
            eprintln!("wrote {} ({frames} frames)", args.out.display());
        }
        Some("png") => {
            let sample = history.samples.get(args.iteration).with_context(|| {
                format!("iteration {} is past the run's {} samples", args.iteration, history.samples.len())
            })?;
            render::render_png(&scenario, sample, &args.out, &opts)?;
            eprintln!("wrote {}", args.out.display());
        }
        _ => bail!("{}: the output must end in .png or .gif", args.out.display()),
    }
    println!("{} {} score {:.4}", result.planner, result.scenario, result.score);
    if let Some(c) = &result.compliance {
        println!("compliance: {}", serde_json::to_string(c)?);
    }
    println!("metrics: {}", serde_json::to_string(&result.metrics)?);
    let evaluation = asyncdriver_sim::metrics::evaluate(&history, &scenario, &history.vehicle);
    println!("details: {}", serde_json::to_string(&evaluation.details)?);
    Ok(())
}

#[derive(clap::Args)]
pub struct MakeSplitArgs {
    /// Candidate split (100 scenarios per type).
    #[arg(long, default_value = "hard20_candidates")]
    pub candidates: String,
    /// Scenarios kept per type (the lowest PDM-Closed scores).
    #[arg(long, default_value_t = 20)]
    pub per_type: usize,
    #[arg(long, default_value = "hard20")]
    pub name: String,
    /// Output split file (default: sim/splits/<name>.toml).
    #[arg(long)]
    pub out: Option<PathBuf>,
    #[arg(long, default_value_t = 2)]
    pub jobs: usize,
}

/// Hard20 exactly as the paper made it: run PDM-Closed on the candidates (100 per type) and keep
/// the 20 lowest-scoring per type.
pub fn run_make_split(args: MakeSplitArgs) -> Result<()> {
    let candidates = splits::load_split(&args.candidates)?;
    let opts = EvalOptions {
        planners: vec![PlannerKind::PdmClosed],
        jobs: args.jobs,
        shard: (0, 1),
        simulation: SimulationConfig { agents: agents_config(false, candidates.agents), ..SimulationConfig::default() },
        progress: true,
    };
    let results = eval::evaluate_set(&ScenarioSet::Split(candidates.clone()), &opts)?;
    let by_name: std::collections::HashMap<&str, f64> =
        results.iter().map(|r| (r.scenario.as_str(), r.score)).collect();
    let scores = candidates
        .scenarios
        .iter()
        .map(|e| {
            let name = scenarios::scenario_name(e.scenario_type, e.seed);
            by_name.get(name.as_str()).copied().with_context(|| format!("no result for {name}"))
        })
        .collect::<Result<Vec<f64>>>()?;
    let mut split = splits::select_hardest(&candidates, &scores, args.per_type)?;
    split.name = args.name.clone();
    split.description = format!(
        "The {} lowest-scoring scenarios per type of PDM-Closed (reactive closed loop) among `{}`, made by `asyncdriver-sim make-split`.",
        args.per_type, candidates.name
    );
    let out = args.out.unwrap_or_else(|| Path::new(splits::SPLITS_DIR).join(format!("{}.toml", args.name)));
    splits::write_split(&out, &split)?;
    let report = EvaluationReport::new(candidates.name.clone(), results)?;
    print!("{report}");
    let report_dir = Path::new("out").join(format!("make-split-{}", args.name));
    std::fs::create_dir_all(&report_dir).with_context(|| format!("creating {}", report_dir.display()))?;
    report.write_json(&report_dir.join("report.json"))?;
    report.write_csv(&report_dir.join("report.csv"))?;
    println!(
        "wrote {} ({} scenarios); the candidates' report in {}",
        out.display(),
        split.scenarios.len(),
        report_dir.display()
    );
    Ok(())
}

#[derive(clap::Args)]
pub struct MakeInstructSplitArgs {
    /// Scenarios kept per command family.
    #[arg(long, default_value_t = 50)]
    pub per_family: usize,
    /// Families to make (default: all, in report order): stop, resume, set-speed, turn-left,
    /// turn-right, go-straight, change-lane-left, change-lane-right, misleading.
    #[arg(long, value_delimiter = ',')]
    pub families: Vec<String>,
    #[arg(long, default_value_t = scenarios::instructed::INSTRUCT_BASE_SEED)]
    pub base_seed: u64,
    /// Output split file (default: sim/splits/instruct.toml).
    #[arg(long)]
    pub out: Option<PathBuf>,
    #[arg(long, default_value_t = 2)]
    pub jobs: usize,
}

/// The `instruct` split: instructed candidates per command family, kept where feasible.
pub fn run_make_instruct_split(args: MakeInstructSplitArgs) -> Result<()> {
    use scenarios::instructed::Family;
    let families: Vec<Family> = if args.families.is_empty() {
        Family::ALL.to_vec()
    } else {
        args.families
            .iter()
            .map(|n| Family::from_name(n).ok_or_else(|| anyhow::anyhow!("unknown command family {n:?}")))
            .collect::<Result<_>>()?
    };
    let pool = rayon::ThreadPoolBuilder::new().num_threads(args.jobs.max(1)).build()?;
    let bar = indicatif::ProgressBar::new((args.per_family * families.len()) as u64);
    bar.set_style(
        indicatif::ProgressStyle::with_template("{elapsed_precise} [{bar:40}] {pos}/{len} kept {msg}")
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    let done_before = std::sync::Mutex::new(0usize);
    let started = std::time::Instant::now();
    let split = pool.install(|| {
        scenarios::instructed::make_split(args.base_seed, args.per_family, &families, &|family, kept, tried| {
            let families_done = families.iter().position(|f| *f == family).unwrap_or(0);
            let mut d = done_before.lock().unwrap_or_else(|e| e.into_inner());
            *d = families_done * args.per_family + kept;
            bar.set_position(*d as u64);
            bar.set_message(format!("{family:?}: {kept} of {tried} tried"));
        })
    });
    bar.finish_and_clear();
    let split = split.map_err(anyhow::Error::msg)?;
    let out = args.out.unwrap_or_else(|| Path::new(splits::SPLITS_DIR).join("instruct.toml"));
    splits::write_split(&out, &split)?;
    println!(
        "wrote {} ({} scenarios) in {:.1} s with {} jobs",
        out.display(),
        split.scenarios.len(),
        started.elapsed().as_secs_f64(),
        args.jobs
    );
    Ok(())
}

#[derive(clap::Args)]
pub struct InstructionsArgs {
    /// A scenario file, or `TYPE:SEED` for a generated one.
    pub scenario: String,
    /// Iterations at which to read the expert's next 8 s (comma-separated).
    #[arg(long, value_delimiter = ',', default_value = "0,30,60,90")]
    pub iterations: Vec<usize>,
}

/// Prints the training-label routing instruction (paper §3.2 rules, left = positive heading
/// change) made from the expert's next 8 s at a few iterations.
pub fn run_instructions(args: InstructionsArgs) -> Result<()> {
    use asyncdriver_sim::instructions::instruction_label_from_future;
    use asyncdriver_sim::trajectory::NUM_POSES;
    let scenario = load_scenario(&args.scenario)?;
    for &it in &args.iterations {
        let now = scenario.log_step(it);
        if now + NUM_POSES >= scenario.ego.len() {
            println!("iteration {it:>3}: the log has no 8 s future here");
            continue;
        }
        let anchor = scenario.ego[now].rear_axle;
        let future: Vec<_> =
            scenario.ego[now + 1..=now + NUM_POSES].iter().map(|s| anchor.to_local(&s.rear_axle)).collect();
        let heading_change = future.last().map_or(0.0, |p| p.heading.to_degrees());
        println!(
            "iteration {it:>3} ({}; expert heading change over 8 s {heading_change:+.0} deg): {}",
            scenario.name,
            instruction_label_from_future(&future).to_text()
        );
    }
    Ok(())
}
