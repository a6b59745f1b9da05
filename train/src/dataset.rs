//! Imitation dataset: samples cut from generated scenarios, stored as compressed shards.
//!
//! A sample is one log step of one scenario where the expert's 8 s future exists: the
//! [`SceneFrame`] the simulator's [`ObservationBuilder`] makes from the logged state (expert ego
//! history, logged agents, map, lights), the expert's future, the futures of the first
//! [`PREDICTED_NEIGHBORS`] neighbour rows, the routing-instruction label and the Alignment
//! Assistance labels ([`crate::labels`]).
//!
//! Layout of a dataset directory: `manifest.json` ([`Manifest`]) and shard files
//! `train-NNNNN.bin` / `val-NNNNN.bin`. A shard is [`SHARD_MAGIC`] followed by the bincode 2
//! (`config::standard()`) encoding of [`ShardFile`], whose blobs are each one [`Sample`] in
//! bincode, LZ4-compressed with its size prepended (`lz4_flex::compress_prepend_size`). The
//! blobs stay compressed in memory during training (a frame is 85 KiB raw, mostly zero padding).
//!
//! Augmentation: with [`DatasetSpec::augment`] set, training samples may get one extra copy with
//! the ego's state perturbed ([`crate::augment`]); such a sample records its offset in
//! [`Sample::perturbation`]. Validation samples are never perturbed.
//!
//! Seeds: training scenarios use their own base seed ([`DEFAULT_BASE_SEED`]) and skip every
//! `(type, seed)` of the evaluation splits ([`EVAL_SPLITS`]).
//!
//! Instructed samples: with [`DatasetSpec::instructed_per_family`] set, each command family of
//! the `instruct` split ([`asyncdriver_sim::scenarios::instructed::Family`]) adds that many
//! instructed scenarios, drawn like the split's but from [`DEFAULT_INSTRUCTED_BASE_SEED`], whose
//! expert obeys the commands. Every sample carries [`Sample::prompt_instruction`]: the instruction
//! text the LLM daemon composes at that step (routing from the frame, then the commands issued so
//! far, through the daemon's own `InstructionState`), so an uninstructed sample has the routing
//! text alone.
//!
//! Recorded samples: with [`DatasetSpec::real_repeat`] set, the scenes of the `real-train` and
//! `real-val` splits ([`asyncdriver_sim::import::real_splits`], under `$ASYNCDRIVER_DATA`) add
//! their samples, one every [`DatasetSpec::real_stride`] log steps with at least
//! [`MIN_RECORDED_FUTURE_STEPS`] of logged future (the rest of the horizon masked): to training
//! each sample
//! `real_repeat` times (recorded scenes are few and short beside the generated ones), to
//! validation once. Those splits hold no recording of any held-out evaluation split.

use crate::augment::{AugmentError, AugmentSpec, shift_pose};
use crate::labels::{RawAlignmentLabels, alignment_labels};
use asyncdriver_llm::instructions::InstructionState;
use asyncdriver_protocol::SceneFrame;
use asyncdriver_protocol::dims::{MAX_NEIGHBORS, PLAN_POSES};
use asyncdriver_sim::bridge::convert::instruction_command;
use asyncdriver_sim::command::ScenarioCommand;
use asyncdriver_sim::geometry::Pose;
use asyncdriver_sim::import::real_splits;
use asyncdriver_sim::instructions::instruction_label_from_future;
use asyncdriver_sim::observation::{ObservationBuilder, ObservationConfig};
use asyncdriver_sim::planner::PlannerInput;
use asyncdriver_sim::scenario::{Scenario, ScenarioType};
use asyncdriver_sim::scenarios::instructed::{self, Family};
use asyncdriver_sim::scenarios::splits::load_split;
use asyncdriver_sim::scenarios::{self, HARD_VARIANT_SEED_BIT, mix64};
use asyncdriver_sim::state::{EgoState, TrackedObject, VehicleParameters};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::collections::{HashMap, HashSet};
use std::path::{Path, PathBuf};

/// Steps of every future target (8 s at 10 Hz).
pub const FUTURE_STEPS: usize = PLAN_POSES;
/// Neighbour rows whose futures are stored (GameFormer predicts 10).
pub const PREDICTED_NEIGHBORS: usize = 10;
/// States in the simulator's history buffer (2 s + current + the yaw-rate lead state).
pub const HISTORY_STATES: usize = scenarios::T0_INDEX + 1;
/// Base seed of the training scenarios (distinct from every evaluation split's base).
pub const DEFAULT_BASE_SEED: u64 = 0x0A5D_7A1E;
/// Base seed of the instructed training scenarios (distinct from the `instruct` split's).
pub const DEFAULT_INSTRUCTED_BASE_SEED: u64 = 0x0A5D_7A2F;
/// Version of the shard and manifest layout.
/// (2: [`Sample::perturbation`] and [`DatasetSpec::augment`]; 3: [`Sample::prompt_instruction`]
/// and instructed scenarios.)
pub const DATASET_FORMAT_VERSION: u32 = 3;
/// First bytes of every shard file.
pub const SHARD_MAGIC: [u8; 8] = *b"ADTRAIN1";
/// Evaluation splits whose scenarios never enter training.
pub const EVAL_SPLITS: [&str; 7] =
    ["random20", "hard20", "hard20_candidates", "hard20_v2_candidates", "instruct", "longtail", "longtail_candidates"];

/// Errors of building or reading a dataset.
#[derive(Debug, thiserror::Error)]
pub enum DatasetError {
    /// Reading or writing a file or directory failed.
    #[error("{path}: {source}")]
    Io {
        /// The file or directory.
        path: PathBuf,
        /// The I/O error.
        source: std::io::Error,
    },
    /// A shard file does not start with [`SHARD_MAGIC`].
    #[error("{path}: not a training shard (bad magic)")]
    Magic {
        /// The shard file.
        path: PathBuf,
    },
    /// A shard's bincode body does not decode as a [`ShardFile`].
    #[error("{path}: shard decode: {source}")]
    Decode {
        /// The shard file.
        path: PathBuf,
        /// The bincode error.
        source: bincode::error::DecodeError,
    },
    /// Encoding a sample or a shard with bincode failed.
    #[error("shard encode: {0}")]
    Encode(#[from] bincode::error::EncodeError),
    /// A sample blob does not LZ4-decompress or bincode-decode as a [`Sample`].
    #[error("sample blob: {0}")]
    Blob(String),
    /// `manifest.json` could not be parsed or serialised.
    #[error("{path}: manifest: {source}")]
    Manifest {
        /// The manifest file.
        path: PathBuf,
        /// The JSON error.
        source: serde_json::Error,
    },
    /// A shard or manifest of another [`DATASET_FORMAT_VERSION`]: rebuild the dataset.
    #[error("{path}: dataset format {found}, expected {DATASET_FORMAT_VERSION}")]
    Version {
        /// The shard or manifest file.
        path: PathBuf,
        /// The version it records.
        found: u32,
    },
    /// [`DatasetSpec::augment`] is invalid.
    #[error(transparent)]
    Augment(#[from] AugmentError),
    /// An evaluation or recorded split could not be loaded, or an instructed candidate could not
    /// be drawn.
    #[error("evaluation split {name}: {reason}")]
    Split {
        /// The split (or `instructed FAMILY`).
        name: String,
        /// What went wrong.
        reason: String,
    },
}

/// One training sample (see the module docs).
#[derive(Debug, Clone, bincode::Encode, bincode::Decode)]
pub struct Sample {
    /// The scenario's name ([`Scenario::name`]).
    pub scenario: String,
    /// [`ScenarioType::id`].
    pub scenario_type: u8,
    /// The generator seed; for a recorded scene, a hash of its name.
    pub seed: u64,
    /// Log step of the current state.
    pub log_step: u32,
    /// The observation, ego frame of the current state.
    pub frame: Box<SceneFrame>,
    /// `(80, 3)`: expert rear-axle (x, y, heading) at 0.1 … 8 s, ego frame.
    pub ego_future: Vec<[f32; 3]>,
    /// `(80)`: whether the log has the expert at that step (always true for generated logs).
    pub ego_future_valid: Vec<bool>,
    /// Track id of each stored neighbour row (the first `min(neighbor_count, 10)` rows).
    pub neighbor_track_ids: Vec<u32>,
    /// `(rows·80, 3)`: each stored neighbour's centre (x, y, heading), ego frame; zero where
    /// the agent is not observed.
    pub neighbors_future: Vec<[f32; 3]>,
    /// `(rows·80)`: whether the agent is observed at that step.
    pub neighbors_future_valid: Vec<bool>,
    /// The routing-instruction label from the expert's next 8 s (`ins_wo_stop` form).
    pub instruction: String,
    /// The instruction text of the LLM's prompt at this step: the daemon's composition of the
    /// frame's routing and the operator commands issued so far.
    pub prompt_instruction: String,
    /// The Alignment Assistance labels of the logged expert at this step (the same for a
    /// perturbed copy).
    pub labels: RawAlignmentLabels,
    /// The ego-state offset `(dx, dy, dθ)` of a perturbed copy, in the expert's frame at the
    /// current state (`None` for a sample of the logged expert).
    pub perturbation: Option<[f32; 3]>,
}

impl Sample {
    /// Neighbour rows whose futures are stored (at most [`PREDICTED_NEIGHBORS`]).
    pub fn neighbor_rows(&self) -> usize {
        self.neighbor_track_ids.len()
    }

    /// `(10, 80, 3)` flattened, rows beyond [`Self::neighbor_rows`] and invalid steps zero:
    /// the layout [`asyncdriver_model::gameformer::Targets::neighbors_future`] takes.
    pub fn neighbors_future_padded(&self) -> Vec<f32> {
        let mut out = vec![0f32; PREDICTED_NEIGHBORS * FUTURE_STEPS * 3];
        for (i, (p, &valid)) in self.neighbors_future.iter().zip(&self.neighbors_future_valid).enumerate() {
            if valid {
                out[i * 3..i * 3 + 3].copy_from_slice(p);
            }
        }
        out
    }
}

/// The on-disk content of one shard after [`SHARD_MAGIC`].
#[derive(Debug, Clone, bincode::Encode, bincode::Decode)]
pub struct ShardFile {
    /// [`DATASET_FORMAT_VERSION`] of the writer.
    pub format_version: u32,
    /// Each blob: one LZ4-compressed bincode [`Sample`].
    pub samples: Vec<Vec<u8>>,
}

/// One sample as a shard blob: bincode (`config::standard()`), then LZ4 with its size prepended.
pub fn encode_sample(s: &Sample) -> Result<Vec<u8>, DatasetError> {
    let raw = bincode::encode_to_vec(s, bincode::config::standard())?;
    Ok(lz4_flex::compress_prepend_size(&raw))
}

/// Inverse of [`encode_sample`]; [`DatasetError::Blob`] when the blob is corrupt.
pub fn decode_sample(blob: &[u8]) -> Result<Sample, DatasetError> {
    let raw = lz4_flex::decompress_size_prepended(blob).map_err(|e| DatasetError::Blob(e.to_string()))?;
    let (s, _): (Sample, usize) =
        bincode::decode_from_slice(&raw, bincode::config::standard()).map_err(|e| DatasetError::Blob(e.to_string()))?;
    Ok(s)
}

/// Writes a shard of encoded blobs to `path` ([`SHARD_MAGIC`], then the [`ShardFile`]), through a
/// `.bin.tmp` file renamed into place so that a crash leaves no half-written shard.
pub fn write_shard(path: &Path, blobs: Vec<Vec<u8>>) -> Result<(), DatasetError> {
    let shard = ShardFile { format_version: DATASET_FORMAT_VERSION, samples: blobs };
    let mut bytes = SHARD_MAGIC.to_vec();
    bytes.extend(bincode::encode_to_vec(&shard, bincode::config::standard())?);
    let tmp = path.with_extension("bin.tmp");
    let io = |source| DatasetError::Io { path: path.to_path_buf(), source };
    std::fs::write(&tmp, bytes).map_err(io)?;
    std::fs::rename(&tmp, path).map_err(io)
}

/// The blobs of the shard at `path`, still compressed; refuses a bad magic or another format
/// version.
pub fn read_shard(path: &Path) -> Result<Vec<Vec<u8>>, DatasetError> {
    let bytes = std::fs::read(path).map_err(|source| DatasetError::Io { path: path.to_path_buf(), source })?;
    let Some(body) = bytes.strip_prefix(&SHARD_MAGIC[..]) else {
        return Err(DatasetError::Magic { path: path.to_path_buf() });
    };
    let (shard, _): (ShardFile, usize) = bincode::decode_from_slice(body, bincode::config::standard())
        .map_err(|source| DatasetError::Decode { path: path.to_path_buf(), source })?;
    if shard.format_version != DATASET_FORMAT_VERSION {
        return Err(DatasetError::Version { path: path.to_path_buf(), found: shard.format_version });
    }
    Ok(shard.samples)
}

/// Train or validation.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Part {
    /// Training samples (may carry perturbed copies).
    Train,
    /// Validation samples (never perturbed).
    Val,
}

/// One planned scenario.
#[derive(Debug, Clone, PartialEq)]
pub struct PlannedScenario {
    /// The generator's scenario type.
    pub scenario_type: ScenarioType,
    /// The generator seed ([`HARD_VARIANT_SEED_BIT`] set for a harder variant).
    pub seed: u64,
    /// Which part its samples go to.
    pub part: Part,
    /// Operator commands of an instructed scenario (empty: the plain one).
    pub commands: Vec<ScenarioCommand>,
    /// The world edits of an instructed scenario ([`instructed::WorldEdit`]).
    pub edits: Vec<instructed::WorldEdit>,
}

impl PlannedScenario {
    /// The scenario, generated (and instructed, for one with commands).
    pub fn scenario(&self) -> Result<Scenario, String> {
        if self.commands.is_empty() {
            scenarios::generate(self.scenario_type, self.seed).map_err(|e| e.to_string())
        } else {
            instructed::instruct_with(self.scenario_type, self.seed, &self.commands, &self.edits).map(|i| i.instructed)
        }
    }
}

/// The `index`-th candidate training seed of a type (below 2³², like the split seeds).
pub fn training_seed(base: u64, ty: ScenarioType, index: u64) -> u64 {
    mix64(base ^ mix64(0x7A1E_0000_0000_0000 ^ ((ty.id() as u64) << 40) ^ index)) & 0xFFFF_FFFF
}

/// Every `(type, seed)` of the [`EVAL_SPLITS`] (from `sim/splits/`).
pub fn eval_exclusions() -> Result<HashSet<(ScenarioType, u64)>, DatasetError> {
    let mut out = HashSet::new();
    for name in EVAL_SPLITS {
        let split = load_split(name).map_err(|e| DatasetError::Split { name: name.into(), reason: e.to_string() })?;
        out.extend(split.scenarios.iter().map(|e| (e.scenario_type, e.seed)));
    }
    Ok(out)
}

/// `per_type` seeds per type from `base`, skipping excluded pairs (and repeats); every
/// `val_every`-th scenario of a type goes to validation. Returns the plan and how many
/// candidates were skipped because they are excluded.
pub fn plan_scenarios(
    base: u64,
    per_type: usize,
    val_every: usize,
    excluded: &HashSet<(ScenarioType, u64)>,
) -> (Vec<PlannedScenario>, usize) {
    plan_scenarios_of(&ScenarioType::ALL, base, per_type, val_every, excluded)
}

/// [`plan_scenarios`] over the given types (the long-tail families, say).
pub fn plan_scenarios_of(
    types: &[ScenarioType],
    base: u64,
    per_type: usize,
    val_every: usize,
    excluded: &HashSet<(ScenarioType, u64)>,
) -> (Vec<PlannedScenario>, usize) {
    plan_seeds(types, per_type, val_every, excluded, |ty, index| training_seed(base, ty, index))
}

/// `per_type` distinct seeds per type, `seed(type, index)` for index 0, 1, …, skipping excluded
/// pairs (counted) and repeats; every `val_every`-th kept scenario of a type goes to validation.
fn plan_seeds(
    types: &[ScenarioType],
    per_type: usize,
    val_every: usize,
    excluded: &HashSet<(ScenarioType, u64)>,
    seed: impl Fn(ScenarioType, u64) -> u64,
) -> (Vec<PlannedScenario>, usize) {
    let mut plan = Vec::with_capacity(per_type * types.len());
    let mut skipped = 0;
    for &ty in types {
        let mut seen = HashSet::new();
        let mut index = 0u64;
        while seen.len() < per_type {
            let seed = seed(ty, index);
            index += 1;
            if excluded.contains(&(ty, seed)) {
                skipped += 1;
                continue;
            }
            if !seen.insert(seed) {
                continue;
            }
            let k = seen.len();
            let part = if val_every > 0 && k % val_every == 0 { Part::Val } else { Part::Train };
            plan.push(PlannedScenario { scenario_type: ty, seed, part, commands: Vec::new(), edits: Vec::new() });
        }
    }
    (plan, skipped)
}

/// The nuPlan types that have a harder variant.
pub fn hard_variant_types() -> Vec<ScenarioType> {
    ScenarioType::ALL.into_iter().filter(|&ty| asyncdriver_sim::scenarios::types::hard_variant(ty).is_some()).collect()
}

/// `per_type` harder-variant scenarios for each of [`hard_variant_types`], as [`plan_scenarios_of`]
/// does but from a base of their own (so the plain scenes under the same index are not repeated)
/// and with [`HARD_VARIANT_SEED_BIT`] set; excluded pairs (the `hard20_v2` seeds) are skipped.
pub fn plan_hard_variants(
    base: u64,
    per_type: usize,
    val_every: usize,
    excluded: &HashSet<(ScenarioType, u64)>,
) -> (Vec<PlannedScenario>, usize) {
    plan_seeds(&hard_variant_types(), per_type, val_every, excluded, |ty, index| {
        training_seed(base ^ HARD_VARIANT_BASE_MIX, ty, index) | HARD_VARIANT_SEED_BIT
    })
}

/// Mixed into the base seed of [`plan_hard_variants`].
const HARD_VARIANT_BASE_MIX: u64 = 0x4A5D_7A21_0000_0000;

/// `per_family` instructed scenarios per command family from `base`, skipping excluded pairs;
/// every `val_every`-th one of a family goes to validation. Candidates are tried in index order
/// as for the `instruct` split (at most [`instructed::MAX_TRIES_PER_KEPT`] per kept one).
pub fn plan_instructed(
    base: u64,
    per_family: usize,
    val_every: usize,
    excluded: &HashSet<(ScenarioType, u64)>,
) -> Result<Vec<PlannedScenario>, DatasetError> {
    let mut plan = Vec::new();
    for family in Family::ALL {
        let mut kept = 0;
        let mut index = 0;
        while kept < per_family && index < per_family * instructed::MAX_TRIES_PER_KEPT {
            let candidate = instructed::try_candidate(base, family, index)
                .map_err(|reason| DatasetError::Split { name: format!("instructed {}", family.name()), reason })?;
            index += 1;
            let Some(entry) = candidate else { continue };
            if excluded.contains(&(entry.scenario_type, entry.seed)) {
                continue;
            }
            kept += 1;
            let part = if val_every > 0 && kept % val_every == 0 { Part::Val } else { Part::Train };
            plan.push(PlannedScenario {
                scenario_type: entry.scenario_type,
                seed: entry.seed,
                part,
                commands: entry.commands,
                edits: entry.edits,
            });
        }
    }
    Ok(plan)
}

/// The LLM daemon's instruction text at log time `t` of a scenario: the routing of `frame`
/// and the commands issued by `t` (applied at their times, TTLs run on the log clock), less the
/// manoeuvres the daemon has refused by `t` (`refused_at[i]`: when command `i` is refused, see
/// [`refusal_times`]; missing entries: never).
pub fn prompt_instruction(
    frame: &SceneFrame,
    commands: &[ScenarioCommand],
    refused_at: &[Option<f64>],
    t: f64,
) -> String {
    let mut state = InstructionState::new();
    let us = |t: f64| (t.max(0.0) * 1e6) as u64;
    for (i, c) in commands.iter().enumerate().filter(|(_, c)| c.t_cmd <= t + 1e-9) {
        if refused_at.get(i).copied().flatten().is_some_and(|r| r <= t + 1e-9) {
            continue;
        }
        if let Ok(cmd) = instruction_command(c, i as u64 + 1, us(c.t_cmd)) {
            state.apply(&cmd, us(c.t_cmd));
        }
    }
    state.expire(us(t));
    state.set_routing(frame);
    state.text()
}

/// When the LLM daemon refuses each command of `sc` (log time; `None`: never), replaying the
/// scenes it would receive, one per log step from the command on, through its own check
/// ([`InstructionState::check_manoeuvre`]) until a scene settles the manoeuvre.
pub fn refusal_times(sc: &Scenario, obs: &ObservationConfig) -> Vec<Option<f64>> {
    if !sc.commands.iter().any(|c| c.kind.is_manoeuvre()) {
        return vec![None; sc.commands.len()];
    }
    let builder = ObservationBuilder::new(&sc.map, &sc.route_roadblocks, obs.clone());
    let objects: Vec<Vec<TrackedObject>> = (0..sc.log_len()).map(|s| sc.objects_at(s)).collect();
    let us = |t: f64| (t.max(0.0) * 1e6) as u64;
    let mut frame = SceneFrame::boxed_zeroed();
    sc.commands
        .iter()
        .enumerate()
        .map(|(i, c)| {
            let mut state = InstructionState::new();
            state.apply(&instruction_command(c, i as u64 + 1, us(c.t_cmd)).ok()?, us(c.t_cmd));
            let from = sc.ego.partition_point(|e| e.time_s < c.t_cmd - 1e-9);
            for step in from..sc.log_len() {
                if !state.manoeuvre_unsettled() {
                    return None;
                }
                let first = step.saturating_sub(HISTORY_STATES - 1);
                let lights = sc.lights_at(step);
                let input = PlannerInput {
                    iteration: step.saturating_sub(sc.t0_index),
                    ego_history: &sc.ego[first..=step],
                    object_history: &objects[first..=step],
                    traffic_lights: &lights,
                    map: &sc.map,
                    route_roadblocks: &sc.route_roadblocks,
                    vehicle: VehicleParameters::PACIFICA,
                    commands: &sc.commands[..=i],
                };
                builder.fill(&input, &mut frame);
                if state.check_manoeuvre(&frame).is_some() {
                    return Some(sc.ego[step].time_s);
                }
            }
            None
        })
        .collect()
}

/// Log steps of a scenario that become samples: from iteration 0 every `stride` steps while
/// the expert's 8 s future (and the 5 s lane-change horizon) lies in the log.
pub fn sample_steps(sc: &Scenario, stride: usize) -> Vec<usize> {
    sample_steps_with_future(sc, stride, FUTURE_STEPS)
}

/// Future steps a recorded sample needs at least (3 s): recorded scenes are often shorter than
/// 8 s past their first iteration, so their samples may have a future that ends early, which
/// the loss masks ([`Sample::ego_future_valid`]).
pub const MIN_RECORDED_FUTURE_STEPS: usize = 30;

/// [`sample_steps`] with at least `min_future` logged future steps instead of the full horizon.
pub fn sample_steps_with_future(sc: &Scenario, stride: usize, min_future: usize) -> Vec<usize> {
    let stride = stride.max(1);
    let len = sc.log_len().min(sc.ego.len());
    let Some(last) = len.checked_sub(min_future.clamp(1, FUTURE_STEPS) + 1) else { return Vec::new() };
    (sc.t0_index..=last).step_by(stride).collect()
}

/// The samples of a recorded scene: every `stride` log steps with at least
/// [`MIN_RECORDED_FUTURE_STEPS`] of logged future, no perturbed copies.
pub fn recorded_samples(sc: &Scenario, seed: u64, stride: usize, obs: &ObservationConfig) -> Vec<Sample> {
    let _span = tracing::debug_span!("recorded_samples", scenario = %sc.name).entered();
    let cutter = SampleCutter::new(sc, seed, obs);
    sample_steps_with_future(sc, stride, MIN_RECORDED_FUTURE_STEPS).into_iter().map(|s| cutter.cut(s, None)).collect()
}

/// Cuts the samples of one scenario (see [`sample_steps`]); with `augment`, each step may also
/// give a perturbed copy right after its logged sample.
pub fn scenario_samples(
    sc: &Scenario,
    seed: u64,
    stride: usize,
    obs: &ObservationConfig,
    augment: Option<&AugmentSpec>,
) -> Vec<Sample> {
    let _span = tracing::debug_span!("scenario_samples", scenario = %sc.name).entered();
    let cutter = SampleCutter::new(sc, seed, obs);
    let mut out = Vec::new();
    for step in sample_steps(sc, stride) {
        out.push(cutter.cut(step, None));
        if let Some(offset) = augment.and_then(|a| a.draw(seed, step).map(|o| (a, o))) {
            out.push(cutter.cut(step, Some(offset)));
        }
    }
    out
}

/// A sample and what the LLM daemon saw `age` log steps earlier: that scene's frame and prompt
/// instruction (stage B trains on features as old as the asynchronous daemon delivers them).
#[derive(Debug, Clone)]
pub struct StaleView {
    /// The logged sample at the current step (the planner's input and targets).
    pub sample: Sample,
    /// Log steps between the scene the feature is of and the sample's (0: the same scene).
    pub age: usize,
    /// The daemon's scene, `age` steps earlier (ego frame of that earlier state).
    pub frame: Box<SceneFrame>,
    /// The daemon's prompt instruction text at that earlier step.
    pub prompt_instruction: String,
}

/// The logged samples of one scenario (no perturbed copies), each with the scene `age(step)`
/// log steps earlier (clamped to the first sample step).
pub fn scenario_samples_with_stale(
    sc: &Scenario,
    seed: u64,
    stride: usize,
    obs: &ObservationConfig,
    age: impl Fn(usize) -> usize,
) -> Vec<StaleView> {
    let _span = tracing::debug_span!("scenario_samples_with_stale", scenario = %sc.name).entered();
    let cutter = SampleCutter::new(sc, seed, obs);
    sample_steps(sc, stride)
        .into_iter()
        .map(|step| {
            let earlier = step.saturating_sub(age(step)).max(sc.t0_index);
            let sample = cutter.cut(step, None);
            let (frame, prompt_instruction) = if earlier == step {
                (sample.frame.clone(), sample.prompt_instruction.clone())
            } else {
                let old = cutter.cut(earlier, None);
                (old.frame, old.prompt_instruction)
            };
            StaleView { sample, age: step - earlier, frame, prompt_instruction }
        })
        .collect()
}

/// What every sample of one scenario shares.
struct SampleCutter<'a> {
    sc: &'a Scenario,
    seed: u64,
    vehicle: VehicleParameters,
    builder: ObservationBuilder<'a>,
    objects: Vec<Vec<TrackedObject>>,
    track_index: HashMap<u32, usize>,
    scenario_type: u8,
    /// When the LLM daemon refuses each command ([`refusal_times`]).
    refused_at: Vec<Option<f64>>,
}

impl<'a> SampleCutter<'a> {
    fn new(sc: &'a Scenario, seed: u64, obs: &ObservationConfig) -> Self {
        Self {
            sc,
            seed,
            vehicle: VehicleParameters::PACIFICA,
            builder: ObservationBuilder::new(&sc.map, &sc.route_roadblocks, obs.clone()),
            objects: (0..sc.log_len()).map(|s| sc.objects_at(s)).collect(),
            track_index: sc.agents.iter().enumerate().map(|(i, a)| (a.id, i)).collect(),
            scenario_type: sc.scenario_type.map_or(u8::MAX, |t| t.id() as u8),
            refused_at: refusal_times(sc, obs),
        }
    }

    /// The sample at log step `step`: the logged expert's, or with `perturbed` the copy whose ego
    /// is moved by the offset (history and target blended as [`crate::augment`] describes).
    fn cut(&self, step: usize, perturbed: Option<(&AugmentSpec, Pose)>) -> Sample {
        let sc = self.sc;
        let first = step.saturating_sub(HISTORY_STATES - 1);
        let expert_anchor = sc.ego[step].rear_axle;
        let ego_history: Vec<EgoState> = match perturbed {
            None => sc.ego[first..=step].to_vec(),
            Some((spec, offset)) => sc.ego[first..=step]
                .iter()
                .map(|e| {
                    let w = spec.history_weight(sc.ego[step].time_s - e.time_s);
                    EgoState { rear_axle: shift_pose(&expert_anchor, &offset, w, &e.rear_axle), ..*e }
                })
                .collect(),
        };
        let lights = sc.lights_at(step);
        let input = PlannerInput {
            iteration: step - sc.t0_index,
            ego_history: &ego_history,
            object_history: &self.objects[first..=step],
            traffic_lights: &lights,
            map: &sc.map,
            route_roadblocks: &sc.route_roadblocks,
            vehicle: self.vehicle,
            commands: &self.sc.commands
                [..self.sc.commands.partition_point(|c| c.t_cmd <= self.sc.ego[step].time_s + 1e-9)],
        };
        let mut frame = SceneFrame::boxed_zeroed();
        let ids = self.builder.fill_with_track_ids(&input, &mut frame);
        // The frame the sample is expressed in: the (possibly perturbed) current rear axle.
        let anchor = ego_history[ego_history.len() - 1].rear_axle;

        // A recorded log may end before the horizon: the steps beyond it are zero and invalid.
        let available = (sc.ego.len() - 1 - step).min(FUTURE_STEPS);
        let expert_future = &sc.ego[step + 1..=step + available];
        let expert_local: Vec<Pose> = expert_future.iter().map(|e| expert_anchor.to_local(&e.rear_axle)).collect();
        let mut ego_future: Vec<[f32; 3]> = match perturbed {
            None => expert_local.iter().map(|p| [p.x as f32, p.y as f32, p.heading as f32]).collect(),
            Some((spec, offset)) => expert_future
                .iter()
                .map(|e| {
                    let w = spec.future_weight(e.time_s - sc.ego[step].time_s);
                    let p = anchor.to_local(&shift_pose(&expert_anchor, &offset, w, &e.rear_axle));
                    [p.x as f32, p.y as f32, p.heading as f32]
                })
                .collect(),
        };
        ego_future.resize(FUTURE_STEPS, [0.0; 3]);
        let mut ego_future_valid = vec![true; available];
        ego_future_valid.resize(FUTURE_STEPS, false);

        let rows = (frame.neighbor_count as usize).min(PREDICTED_NEIGHBORS).min(MAX_NEIGHBORS);
        let neighbor_track_ids = ids[..rows].to_vec();
        let mut neighbors_future = vec![[0f32; 3]; rows * FUTURE_STEPS];
        let mut neighbors_future_valid = vec![false; rows * FUTURE_STEPS];
        for (r, id) in neighbor_track_ids.iter().enumerate() {
            let Some(track) = self.track_index.get(id).map(|&i| &sc.agents[i]) else { continue };
            for k in 0..FUTURE_STEPS {
                if let Some(state) = track.states.get(step + 1 + k).copied().flatten() {
                    let p = anchor.to_local(&state.center);
                    neighbors_future[r * FUTURE_STEPS + k] = [p.x as f32, p.y as f32, p.heading as f32];
                    neighbors_future_valid[r * FUTURE_STEPS + k] = true;
                }
            }
        }
        let prompt_instruction = prompt_instruction(&frame, &sc.commands, &self.refused_at, sc.ego[step].time_s);
        Sample {
            scenario: sc.name.clone(),
            scenario_type: self.scenario_type,
            seed: self.seed,
            log_step: step as u32,
            frame,
            ego_future,
            ego_future_valid,
            neighbor_track_ids,
            neighbors_future,
            neighbors_future_valid,
            // Labels describe what the expert did, perturbed or not.
            instruction: instruction_label_from_future(&expert_local).to_text(),
            prompt_instruction,
            labels: alignment_labels(sc, step, &self.vehicle),
            perturbation: perturbed.map(|(_, o)| [o.x as f32, o.y as f32, o.heading as f32]),
        }
    }
}

/// What [`build_dataset`] is asked for.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct DatasetSpec {
    /// Base seed of the generated training scenarios ([`DEFAULT_BASE_SEED`]).
    pub base_seed: u64,
    /// Generated scenarios per nuPlan scenario type.
    pub per_type: usize,
    /// One sample every `stride` log steps (10 Hz) of a generated scenario.
    pub stride: usize,
    /// Every `val_every`-th scenario of a type is validation (10 → 90/10).
    pub val_every: usize,
    /// Samples per shard file (the last shard of a part may hold fewer).
    pub samples_per_shard: usize,
    /// Perturbed copies of training samples (`None`: none).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub augment: Option<AugmentSpec>,
    /// Instructed scenarios per command family (0: none).
    #[serde(default)]
    pub instructed_per_family: usize,
    /// Base seed of the instructed scenarios ([`DEFAULT_INSTRUCTED_BASE_SEED`]).
    #[serde(default = "default_instructed_base_seed")]
    pub instructed_base_seed: u64,
    /// Times each training sample of a recorded scene is stored (0: no recorded scenes).
    #[serde(default)]
    pub real_repeat: usize,
    /// Scenarios per long-tail family ([`ScenarioType::LONG_TAIL`]; 0: none).
    #[serde(default)]
    pub long_tail_per_type: usize,
    /// Harder variants per nuPlan type that has one ([`asyncdriver_sim::scenarios::types::hard_variant`]:
    /// seeds with [`asyncdriver_sim::scenarios::HARD_VARIANT_SEED_BIT`]; 0: none).
    #[serde(default)]
    pub hard_variant_per_type: usize,
    /// One recorded sample every K log steps.
    #[serde(default = "default_real_stride")]
    pub real_stride: usize,
    /// Neighbour rows given to static objects in the frames
    /// ([`ObservationConfig::static_object_rows`]; 0: agents only, the reference). A planner
    /// fitted on this data records it in its `gameformer.json`.
    #[serde(default)]
    pub static_object_rows: usize,
}

fn default_real_stride() -> usize {
    DEFAULT_REAL_STRIDE
}

/// Default [`DatasetSpec::real_stride`]: recorded scenes are short, so they are cut densely.
pub const DEFAULT_REAL_STRIDE: usize = 2;

fn default_instructed_base_seed() -> u64 {
    DEFAULT_INSTRUCTED_BASE_SEED
}

/// One shard file of a part.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct ShardEntry {
    /// File name inside the dataset directory (`train-00000.bin`).
    pub file: String,
    /// Sample blobs in it.
    pub samples: usize,
}

/// The training or validation part of a dataset.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct PartManifest {
    /// Scenarios and recorded scenes whose samples went into this part.
    pub scenarios: usize,
    /// Samples in all its shards (repeated recorded samples counted each time).
    pub samples: usize,
    /// Of [`Self::samples`], the perturbed copies.
    #[serde(default)]
    pub perturbed: usize,
    /// Its shard files, in write order.
    pub shards: Vec<ShardEntry>,
}

/// What one planned scenario gave (one per [`PlannedScenario`], in plan order).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct ScenarioRecord {
    /// The generator's scenario type.
    #[serde(rename = "type")]
    pub scenario_type: ScenarioType,
    /// The generator seed.
    pub seed: u64,
    /// The part its samples went to.
    pub part: Part,
    /// Samples cut from it (0 when generation failed).
    pub samples: usize,
    /// The operator commands of an instructed scenario.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub commands: Vec<ScenarioCommand>,
    /// Its world edits.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub edits: Vec<instructed::WorldEdit>,
    /// Why generation failed (`None`: it succeeded).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub error: Option<String>,
}

/// What one recorded scene gave.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct RealRecord {
    /// The scenario name (or the file, when it did not import).
    pub scenario: String,
    /// [`RealEntry::recording`](asyncdriver_sim::import::real_splits::RealEntry::recording).
    pub recording: String,
    /// `real-train` → [`Part::Train`], `real-val` → [`Part::Val`].
    pub part: Part,
    /// Distinct samples cut from it (stored `real_repeat` times in training).
    pub samples: usize,
    /// Why the scene did not import (`None`: it did).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub error: Option<String>,
}

/// `manifest.json` of a dataset directory.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Manifest {
    /// [`DATASET_FORMAT_VERSION`] of the writer; [`Manifest::read`] refuses any other.
    pub format_version: u32,
    /// What the dataset was built from.
    pub spec: DatasetSpec,
    /// Observation configuration name ("training": no behind filter, 21-frame yaw rates).
    pub observation: String,
    /// [`FUTURE_STEPS`] of the writer.
    pub future_steps: usize,
    /// [`PREDICTED_NEIGHBORS`] of the writer.
    pub predicted_neighbors: usize,
    /// Candidate seeds skipped because an evaluation split holds them.
    pub excluded_skipped: usize,
    /// The training part.
    pub train: PartManifest,
    /// The validation part.
    pub val: PartManifest,
    /// Every planned scenario, in plan order, failed ones included.
    pub scenarios: Vec<ScenarioRecord>,
    /// The recorded scenes, when [`DatasetSpec::real_repeat`] is set.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub real_scenarios: Vec<RealRecord>,
}

impl Manifest {
    /// `dir/manifest.json`.
    pub fn path(dir: &Path) -> PathBuf {
        dir.join("manifest.json")
    }

    /// Reads `dir/manifest.json`; [`DatasetError::Version`] for another format version.
    pub fn read(dir: &Path) -> Result<Manifest, DatasetError> {
        let path = Self::path(dir);
        let text = std::fs::read_to_string(&path).map_err(|source| DatasetError::Io { path: path.clone(), source })?;
        let m: Manifest =
            serde_json::from_str(&text).map_err(|source| DatasetError::Manifest { path: path.clone(), source })?;
        if m.format_version != DATASET_FORMAT_VERSION {
            return Err(DatasetError::Version { path, found: m.format_version });
        }
        Ok(m)
    }

    /// The manifest of `part`.
    pub fn part(&self, part: Part) -> &PartManifest {
        match part {
            Part::Train => &self.train,
            Part::Val => &self.val,
        }
    }
}

/// Every compressed sample blob of one part, in manifest order.
pub fn load_part(dir: &Path, manifest: &Manifest, part: Part) -> Result<Vec<Vec<u8>>, DatasetError> {
    let mut out = Vec::with_capacity(manifest.part(part).samples);
    for shard in &manifest.part(part).shards {
        out.extend(read_shard(&dir.join(&shard.file))?);
    }
    Ok(out)
}

/// The recorded scenes of `real-train` and `real-val`, cut and pushed (see the module docs).
fn add_real_scenes(
    spec: &DatasetSpec,
    obs: &ObservationConfig,
    train: &mut ShardWriter,
    val: &mut ShardWriter,
    progress: &(dyn Fn(&RealRecord) + Sync),
) -> Result<Vec<RealRecord>, DatasetError> {
    let mut planned = Vec::new();
    for (name, part) in [("real-train", Part::Train), ("real-val", Part::Val)] {
        let entries =
            real_splits::resolve(name).map_err(|e| DatasetError::Split { name: name.into(), reason: e.to_string() })?;
        planned.extend(entries.into_iter().map(|e| (e, part)));
    }
    let mut records = Vec::with_capacity(planned.len());
    let chunk = 4 * rayon::current_num_threads().max(1);
    for group in planned.chunks(chunk) {
        let results: Vec<RealSceneResult> = group
            .par_iter()
            .map(|(entry, part)| {
                let recording = entry.recording();
                let file = entry.path.display().to_string();
                let (record, blobs) = match entry.load() {
                    Ok(sc) => {
                        let seed = recorded_seed(&sc.name);
                        let samples = recorded_samples(&sc, seed, spec.real_stride, obs);
                        let blobs: Result<Vec<_>, _> = samples.iter().map(encode_sample).collect();
                        let n = blobs.as_ref().map_or(0, Vec::len);
                        (RealRecord { scenario: sc.name, recording, part: *part, samples: n, error: None }, blobs)
                    }
                    Err(e) => (
                        RealRecord { scenario: file, recording, part: *part, samples: 0, error: Some(e.to_string()) },
                        Ok(Vec::new()),
                    ),
                };
                progress(&record);
                (record, blobs)
            })
            .collect();
        for (record, blobs) in results {
            let blobs = blobs?;
            if record.error.is_none() && !blobs.is_empty() {
                match record.part {
                    Part::Train => {
                        let mut repeated = Vec::with_capacity(blobs.len() * spec.real_repeat);
                        for _ in 0..spec.real_repeat {
                            repeated.extend(blobs.iter().cloned());
                        }
                        train.push(repeated, 0)?
                    }
                    Part::Val => val.push(blobs, 0)?,
                }
            }
            records.push(record);
        }
    }
    Ok(records)
}

/// A recorded scene's sample seed: a hash of its name (it has no generator seed).
fn recorded_seed(name: &str) -> u64 {
    scenarios::fnv1a(name) & 0xFFFF_FFFF
}

/// Accumulates blobs of one part into shards.
struct ShardWriter {
    dir: PathBuf,
    prefix: &'static str,
    per_shard: usize,
    pending: Vec<Vec<u8>>,
    manifest: PartManifest,
}

impl ShardWriter {
    fn new(dir: &Path, prefix: &'static str, per_shard: usize) -> Self {
        Self {
            dir: dir.to_path_buf(),
            prefix,
            per_shard: per_shard.max(1),
            pending: Vec::new(),
            manifest: Default::default(),
        }
    }

    fn push(&mut self, blobs: Vec<Vec<u8>>, perturbed: usize) -> Result<(), DatasetError> {
        self.manifest.scenarios += 1;
        self.manifest.perturbed += perturbed;
        self.pending.extend(blobs);
        while self.pending.len() >= self.per_shard {
            let rest = self.pending.split_off(self.per_shard);
            let full = std::mem::replace(&mut self.pending, rest);
            self.flush(full)?;
        }
        Ok(())
    }

    fn flush(&mut self, blobs: Vec<Vec<u8>>) -> Result<(), DatasetError> {
        if blobs.is_empty() {
            return Ok(());
        }
        let file = format!("{}-{:05}.bin", self.prefix, self.manifest.shards.len());
        let samples = blobs.len();
        write_shard(&self.dir.join(&file), blobs)?;
        self.manifest.samples += samples;
        self.manifest.shards.push(ShardEntry { file, samples });
        Ok(())
    }

    fn finish(mut self) -> Result<PartManifest, DatasetError> {
        let rest = std::mem::take(&mut self.pending);
        self.flush(rest)?;
        Ok(self.manifest)
    }
}

/// One recorded scene's record and its encoded samples (or the error that stopped their
/// encoding).
type RealSceneResult = (RealRecord, Result<Vec<Vec<u8>>, DatasetError>);

/// One scenario's samples, each bincode-encoded, and how many of them are perturbed copies; or
/// the error that stopped their encoding.
type EncodedSamples = Result<(Vec<Vec<u8>>, usize), DatasetError>;

/// Generates the planned scenarios (rayon, in chunks so memory stays bounded and the output
/// order is deterministic), cuts their samples and writes shards and the manifest to `dir`.
/// `progress` is called once per finished scenario, `real_progress` once per recorded scene.
pub fn build_dataset(
    dir: &Path,
    spec: &DatasetSpec,
    excluded: &HashSet<(ScenarioType, u64)>,
    progress: &(dyn Fn(&ScenarioRecord) + Sync),
    real_progress: &(dyn Fn(&RealRecord) + Sync),
) -> Result<Manifest, DatasetError> {
    if let Some(a) = &spec.augment {
        a.validate()?;
    }
    std::fs::create_dir_all(dir).map_err(|source| DatasetError::Io { path: dir.to_path_buf(), source })?;
    let (mut plan, mut excluded_skipped) = plan_scenarios(spec.base_seed, spec.per_type, spec.val_every, excluded);
    if spec.long_tail_per_type > 0 {
        let (long_tail, skipped) = plan_scenarios_of(
            &ScenarioType::LONG_TAIL,
            spec.base_seed,
            spec.long_tail_per_type,
            spec.val_every,
            excluded,
        );
        plan.extend(long_tail);
        excluded_skipped += skipped;
    }
    if spec.hard_variant_per_type > 0 {
        let (hard, skipped) = plan_hard_variants(spec.base_seed, spec.hard_variant_per_type, spec.val_every, excluded);
        plan.extend(hard);
        excluded_skipped += skipped;
    }
    if spec.instructed_per_family > 0 {
        plan.extend(plan_instructed(spec.instructed_base_seed, spec.instructed_per_family, spec.val_every, excluded)?);
    }
    let obs = ObservationConfig::training().with_static_object_rows(spec.static_object_rows);
    let mut train = ShardWriter::new(dir, "train", spec.samples_per_shard);
    let mut val = ShardWriter::new(dir, "val", spec.samples_per_shard);
    let mut records = Vec::with_capacity(plan.len());
    let chunk = 4 * rayon::current_num_threads().max(1);
    for group in plan.chunks(chunk) {
        let results: Vec<(ScenarioRecord, EncodedSamples)> = group
            .par_iter()
            .map(|p| {
                let (blobs, error) = match p.scenario() {
                    Ok(sc) => {
                        let augment = spec.augment.as_ref().filter(|_| p.part == Part::Train);
                        let samples = scenario_samples(&sc, p.seed, spec.stride, &obs, augment);
                        let perturbed = samples.iter().filter(|s| s.perturbation.is_some()).count();
                        let blobs: Result<Vec<_>, _> = samples.iter().map(encode_sample).collect();
                        (blobs.map(|b| (b, perturbed)), None)
                    }
                    Err(e) => (Ok((Vec::new(), 0)), Some(e)),
                };
                let samples = blobs.as_ref().map_or(0, |(b, _)| b.len());
                let record = ScenarioRecord {
                    scenario_type: p.scenario_type,
                    seed: p.seed,
                    part: p.part,
                    samples,
                    commands: p.commands.clone(),
                    edits: p.edits.clone(),
                    error,
                };
                progress(&record);
                (record, blobs)
            })
            .collect();
        for (record, blobs) in results {
            let (blobs, perturbed) = blobs?;
            if record.error.is_none() {
                match record.part {
                    Part::Train => train.push(blobs, perturbed)?,
                    Part::Val => val.push(blobs, perturbed)?,
                }
            }
            records.push(record);
        }
    }
    let real_scenarios = if spec.real_repeat > 0 {
        add_real_scenes(spec, &obs, &mut train, &mut val, real_progress)?
    } else {
        Vec::new()
    };
    let manifest = Manifest {
        format_version: DATASET_FORMAT_VERSION,
        spec: spec.clone(),
        observation: "training".into(),
        future_steps: FUTURE_STEPS,
        predicted_neighbors: PREDICTED_NEIGHBORS,
        excluded_skipped,
        train: train.finish()?,
        val: val.finish()?,
        scenarios: records,
        real_scenarios,
    };
    let path = Manifest::path(dir);
    let text = serde_json::to_string_pretty(&manifest)
        .map_err(|source| DatasetError::Manifest { path: path.clone(), source })?;
    std::fs::write(&path, text + "\n").map_err(|source| DatasetError::Io { path, source })?;
    Ok(manifest)
}
