//! Batch evaluation: planners × scenarios in closed loop, in parallel, with sharding.

use crate::history::SimulationHistory;
use crate::import::real_splits::{self, RealEntry};
use crate::metrics;
use crate::observation::ObservationConfig;
use crate::planner::Planner;
use crate::planners::frame_idm::{FrameIdmAdapter, FrameIdmParams, FrameIdmPlanner};
use crate::planners::idm::IdmPlanner;
use crate::planners::instructed_pdm::InstructedPdmClosed;
use crate::planners::log_replay::LogReplayPlanner;
use crate::planners::pdm_closed::PdmClosedPlanner;
use crate::report::ScenarioResult;
use crate::scenario::{Scenario, ScenarioReadError};
use crate::scenarios::{self, splits::Split};
use crate::simulation::{self, SimulationConfig};
use indicatif::{ProgressBar, ProgressStyle};
use rayon::prelude::*;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

/// The planners the simulator ships.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, clap::ValueEnum, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum PlannerKind {
    /// The expert's logged future (nuPlan `LogFuturePlanner`); the reference drive.
    LogReplay,
    /// nuPlan's `IDMPlanner`: a fixed lane path along the route with IDM speed control.
    Idm,
    /// PDM-Closed (Dauner et al., CoRL 2023): IDM proposals on three lateral paths, scored by a
    /// forecast simulation with nuPlan-style metrics.
    PdmClosed,
    /// IDM along the `SceneFrame`'s reference path, seeing only the frame (the bridge's planner).
    FrameIdm,
    /// PDM-Closed reading the operator's commands (the compliance rule anchor).
    PdmClosedInstructed,
}

impl PlannerKind {
    /// The baselines the paper compares against (log replay is the expert).
    pub const BASELINES: [PlannerKind; 3] = [PlannerKind::LogReplay, PlannerKind::Idm, PlannerKind::PdmClosed];

    /// The command-line and report name (`log-replay`, `idm`, `pdm-closed`, `frame-idm`,
    /// `pdm-closed-instructed`).
    pub fn name(self) -> &'static str {
        match self {
            PlannerKind::LogReplay => "log-replay",
            PlannerKind::Idm => "idm",
            PlannerKind::PdmClosed => "pdm-closed",
            PlannerKind::FrameIdm => "frame-idm",
            PlannerKind::PdmClosedInstructed => "pdm-closed-instructed",
        }
    }

    /// A fresh planner for one scenario (log replay reads the scenario's expert log).
    pub fn build(self, scenario: &Arc<Scenario>) -> Box<dyn Planner> {
        match self {
            PlannerKind::LogReplay => Box::new(LogReplayPlanner::from_scenario(scenario)),
            PlannerKind::Idm => Box::new(IdmPlanner::default()),
            PlannerKind::PdmClosed => Box::new(PdmClosedPlanner::default()),
            PlannerKind::FrameIdm => Box::new(FrameIdmAdapter::new(
                FrameIdmPlanner::new(FrameIdmParams::default()),
                ObservationConfig::simulation(),
            )),
            PlannerKind::PdmClosedInstructed => Box::new(InstructedPdmClosed::default()),
        }
    }
}

/// Builds a fresh planner for one scenario: how planners that live outside this crate (the
/// learned planner) take part in [`evaluate_set_with`].
pub type PlannerFactory = Arc<dyn Fn(&Arc<Scenario>) -> Box<dyn Planner> + Send + Sync>;

/// A planner outside [`PlannerKind`]: its report name and its factory.
#[derive(Clone)]
pub struct CustomPlanner {
    /// Name in reports (`ScenarioResult::planner`).
    pub name: String,
    /// Builds the planner for each scenario.
    pub build: PlannerFactory,
}

impl std::fmt::Debug for CustomPlanner {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("CustomPlanner").field("name", &self.name).finish_non_exhaustive()
    }
}

/// Where the scenarios of an evaluation come from.
#[derive(Debug, Clone)]
pub enum ScenarioSet {
    /// A split defined in the repository (generated from seeds on the fly).
    Split(Split),
    /// Every `.json`/`.bin` scenario file in a directory (sorted by name).
    Dir(PathBuf),
    /// A named split of real recorded scenarios, imported on the fly
    /// ([`crate::import::real_splits`]).
    Real {
        /// Split name, one of `real_splits::REAL_SPLITS`.
        name: String,
        /// The recordings, in split order.
        entries: Vec<RealEntry>,
    },
}

impl ScenarioSet {
    /// The agent behaviour the set asks for (a split's `agents`), if any.
    pub fn agent_behaviour(&self) -> Option<crate::agents::AgentBehaviour> {
        match self {
            ScenarioSet::Split(s) => s.agents,
            _ => None,
        }
    }

    /// Number of scenarios, where known without reading files (`None` for a directory).
    pub fn known_len(&self) -> Option<usize> {
        match self {
            ScenarioSet::Split(s) => Some(s.scenarios.len()),
            ScenarioSet::Real { entries, .. } => Some(entries.len()),
            ScenarioSet::Dir(_) => None,
        }
    }
}

/// A batch evaluation that could not run to the end.
#[derive(Debug, thiserror::Error)]
pub enum EvalError {
    /// A scenario file of a directory set could not be read.
    #[error(transparent)]
    Read(#[from] ScenarioReadError),
    /// A scenario directory could not be listed.
    #[error("{path}: {source}")]
    Io {
        /// The directory.
        path: PathBuf,
        /// The underlying error.
        source: std::io::Error,
    },
    /// A recorded scenario could not be imported (batch runs skip these and count them).
    #[error("importing a recorded scenario: {0}")]
    Import(#[from] crate::import::ImportError),
    /// The generator could not build a split's scenario.
    #[error("generating {ty} seed {seed}: {reason}")]
    Generate {
        /// Scenario type name.
        ty: String,
        /// Generator seed.
        seed: u64,
        /// Why the generator failed.
        reason: String,
    },
    /// [`EvalOptions::shard`] is not a shard of the set.
    #[error("shard {index}/{count} is invalid (need 0 <= index < count)")]
    Shard {
        /// Requested shard index (0-based).
        index: usize,
        /// Requested shard count.
        count: usize,
    },
    /// The closed loop failed.
    #[error("simulating {scenario} with {planner}: {reason}")]
    Simulation {
        /// Scenario name.
        scenario: String,
        /// Planner name.
        planner: String,
        /// Why the run failed.
        reason: String,
    },
    /// The rayon thread pool could not be built.
    #[error("building the thread pool: {0}")]
    Pool(String),
}

/// One unit of work: a scenario reference that can be materialised on a worker.
#[derive(Debug, Clone)]
enum ScenarioRef {
    Generated { ty: crate::scenario::ScenarioType, seed: u64 },
    Instructed(crate::scenarios::splits::SplitEntry),
    File(PathBuf),
    Imported(RealEntry),
}

impl ScenarioRef {
    fn load(&self) -> Result<Scenario, EvalError> {
        match self {
            ScenarioRef::Generated { ty, seed } => scenarios::generate(*ty, *seed).map_err(|e| EvalError::Generate {
                ty: ty.name().to_string(),
                seed: *seed,
                reason: e.to_string(),
            }),
            ScenarioRef::Instructed(e) => scenarios::instructed::instruct_entry(e)
                .map(|i| i.instructed)
                .map_err(|reason| EvalError::Generate { ty: e.scenario_type.name().to_string(), seed: e.seed, reason }),
            ScenarioRef::File(p) => Ok(Scenario::read(p)?),
            ScenarioRef::Imported(e) => Ok(e.load()?),
        }
    }
}

fn scenario_refs(set: &ScenarioSet) -> Result<Vec<ScenarioRef>, EvalError> {
    match set {
        ScenarioSet::Split(split) => Ok(split
            .scenarios
            .iter()
            .map(|e| match e.commands.is_empty() {
                true => ScenarioRef::Generated { ty: e.scenario_type, seed: e.seed },
                false => ScenarioRef::Instructed(e.clone()),
            })
            .collect()),
        ScenarioSet::Dir(dir) => {
            let rd = std::fs::read_dir(dir).map_err(|source| EvalError::Io { path: dir.clone(), source })?;
            let mut files: Vec<PathBuf> = rd
                .filter_map(|e| e.ok().map(|e| e.path()))
                .filter(|p| matches!(p.extension().and_then(|e| e.to_str()), Some("json" | "bin")))
                .collect();
            files.sort();
            Ok(files.into_iter().map(ScenarioRef::File).collect())
        }
        ScenarioSet::Real { entries, .. } => Ok(entries.iter().cloned().map(ScenarioRef::Imported).collect()),
    }
}

/// Runs one planner on one scenario and scores it.
pub fn evaluate_one(
    scenario: &Arc<Scenario>,
    kind: PlannerKind,
    cfg: &SimulationConfig,
) -> Result<(ScenarioResult, SimulationHistory), EvalError> {
    evaluate_planner(scenario, kind.build(scenario), cfg)
}

/// Runs an already built planner on one scenario and scores it.
pub fn evaluate_planner(
    scenario: &Arc<Scenario>,
    mut planner: Box<dyn Planner>,
    cfg: &SimulationConfig,
) -> Result<(ScenarioResult, SimulationHistory), EvalError> {
    let history = simulation::run_scenario(scenario, planner.as_mut(), cfg).map_err(|e| EvalError::Simulation {
        scenario: scenario.name.clone(),
        planner: planner.name().to_string(),
        reason: e.to_string(),
    })?;
    let evaluation = metrics::evaluate(&history, scenario, &history.vehicle);
    let mut result = ScenarioResult::from_history(scenario, &history, evaluation.scores);
    result.compliance = metrics::compliance::judge(&history, scenario, &evaluation);
    Ok((result, history))
}

/// Options of a batch evaluation.
#[derive(Debug, Clone)]
pub struct EvalOptions {
    /// Built-in planners to run on every scenario, in this order.
    pub planners: Vec<PlannerKind>,
    /// Worker threads (0 is treated as 1); scenarios are the unit of parallel work.
    pub jobs: usize,
    /// (index, count): evaluate only scenarios whose position modulo `count` is `index`.
    pub shard: (usize, usize),
    /// Closed-loop settings shared by every run.
    pub simulation: SimulationConfig,
    /// Whether to draw a progress bar on the terminal.
    pub progress: bool,
}

/// Evaluates every planner on every scenario of the set (this shard), in parallel.
pub fn evaluate_set(set: &ScenarioSet, opts: &EvalOptions) -> Result<Vec<ScenarioResult>, EvalError> {
    evaluate_set_with(set, opts, &[])
}

/// [`evaluate_set`] with planners from outside this crate run after `opts.planners` on each
/// scenario.
pub fn evaluate_set_with(
    set: &ScenarioSet,
    opts: &EvalOptions,
    custom: &[CustomPlanner],
) -> Result<Vec<ScenarioResult>, EvalError> {
    let (index, count) = opts.shard;
    if count == 0 || index >= count {
        return Err(EvalError::Shard { index, count });
    }
    let refs: Vec<ScenarioRef> =
        scenario_refs(set)?.into_iter().enumerate().filter(|(k, _)| in_shard(*k, opts.shard)).map(|(_, r)| r).collect();
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(opts.jobs.max(1))
        .build()
        .map_err(|e| EvalError::Pool(e.to_string()))?;
    let bar = if opts.progress {
        let b = ProgressBar::new((refs.len() * (opts.planners.len() + custom.len())) as u64);
        b.set_style(
            ProgressStyle::with_template("{elapsed_precise} [{bar:40}] {pos}/{len} {msg} (eta {eta})")
                .unwrap_or_else(|_| ProgressStyle::default_bar()),
        );
        b
    } else {
        ProgressBar::hidden()
    };
    let started = Instant::now();
    let skipped = std::sync::atomic::AtomicUsize::new(0);
    let results: Result<Vec<Vec<ScenarioResult>>, EvalError> = pool.install(|| {
        refs.par_iter()
            .map(|r| {
                let scenario = match r.load() {
                    Ok(s) => Arc::new(s),
                    // A recording that cannot be used (e.g. an ego parked off the lanes) is
                    // skipped and counted, not fatal to the whole split.
                    Err(EvalError::Import(e)) => {
                        tracing::warn!(error = %e, "recorded scenario skipped");
                        skipped.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                        bar.inc((opts.planners.len() + custom.len()) as u64);
                        return Ok(vec![]);
                    }
                    Err(e) => return Err(e),
                };
                let mut out = Vec::with_capacity(opts.planners.len() + custom.len());
                for &kind in &opts.planners {
                    let (res, _) = evaluate_one(&scenario, kind, &opts.simulation)?;
                    bar.set_message(format!("{} {}", kind.name(), scenario.name));
                    bar.inc(1);
                    out.push(res);
                }
                for c in custom {
                    let (res, _) = evaluate_planner(&scenario, (c.build)(&scenario), &opts.simulation)?;
                    bar.set_message(format!("{} {}", c.name, scenario.name));
                    bar.inc(1);
                    out.push(res);
                }
                Ok(out)
            })
            .collect()
    });
    bar.finish_and_clear();
    let skipped = skipped.into_inner();
    if skipped > 0 {
        eprintln!("{skipped} recorded scenario(s) could not be imported and were skipped (see the warnings)");
    }
    tracing::info!(elapsed_s = started.elapsed().as_secs_f64(), skipped, "evaluation finished");
    let mut flat: Vec<ScenarioResult> = results?.into_iter().flatten().collect();
    flat.sort_by(|a, b| (a.planner.as_str(), a.scenario.as_str()).cmp(&(b.planner.as_str(), b.scenario.as_str())));
    Ok(flat)
}

/// Whether the `k`-th scenario of a set (0-based, in the set's order) belongs to shard
/// `(index, count)`: scenario `k` is shard `k mod count`'s, so the shards of one count cover a
/// set once. A cluster job runs one shard per task (`deploy/cluster/`).
pub fn in_shard(k: usize, (index, count): (usize, usize)) -> bool {
    count > 0 && k % count == index
}

/// How many scenarios a set holds (a split's entries, or a directory's scenario files).
pub fn set_len(set: &ScenarioSet) -> Result<usize, EvalError> {
    scenario_refs(set).map(|r| r.len())
}

/// Parses a `--shard i/n` argument (0-based shard `i` of `n`).
pub fn parse_shard(s: &str) -> Result<(usize, usize), String> {
    let (i, n) = s.split_once('/').ok_or_else(|| format!("shard {s:?} is not i/n"))?;
    let i: usize = i.parse().map_err(|_| format!("shard index {i:?} is not a number"))?;
    let n: usize = n.parse().map_err(|_| format!("shard count {n:?} is not a number"))?;
    if n == 0 || i >= n {
        return Err(format!("shard {i}/{n}: need 0 <= i < n"));
    }
    Ok((i, n))
}

/// Resolves `--split`: a split name known to the repository, a real split (`real-ngsim`, …,
/// `real-all-full`, `real-train`: [`real_splits::REAL_SPLITS`], under `$ASYNCDRIVER_DATA`), or
/// a directory of scenario files.
pub fn resolve_set(spec: &str) -> Result<ScenarioSet, String> {
    let p = Path::new(spec);
    if p.is_dir() {
        return Ok(ScenarioSet::Dir(p.to_path_buf()));
    }
    if real_splits::REAL_SPLITS.contains(&spec) {
        let entries = real_splits::resolve(spec).map_err(|e| e.to_string())?;
        return Ok(ScenarioSet::Real { name: spec.to_string(), entries });
    }
    scenarios::splits::load_split(spec).map(ScenarioSet::Split).map_err(|e| e.to_string())
}
