//! Stage B of the LLM side: the planner fine-tuned with injection (paper §3.4, fact sheet §3.3,
//! §3.5, §9).
//!
//! The LLM is frozen after stage A, so what reaches the planner is its read-out hidden state
//! for each scene, which is computed once by the daemon's own [`FeaturePipeline`] and cached on
//! disk ([`HiddenCache`], keyed by scene, prompt and model fingerprint). Trained here: the whole
//! GameFormer (as the reference's final stage does) with its Adaptive Injection Blocks, which
//! start from the GameFormer-only weights with zero gates, and the Feature Adapter (LLM hidden
//! → 256-d feature), which starts from the stage-A checkpoint.
//!
//! - **Loss:** GameFormer's imitation loss (level-k + planning, [`gameformer_loss`]). The
//!   Alignment Assistance terms of the paper's final stage train the heads on the LLM's hidden
//!   state; with the LLM frozen they cannot move the planner, and stage A trained them.
//! - **Asynchrony:** each sample's feature is of the scene `age` log steps earlier, `age` drawn
//!   uniformly in `0..=max_age` per sample (seeded), with that scene's prompt: the planner learns
//!   to use a feature that is not of this frame.
//!
//! A run directory holds `latest/` (`model.safetensors` + `gameformer.json` in the planner's
//! checkpoint layout, `feature_adapter.safetensors`, `optimizer.safetensors`, `state.json`),
//! `train_log.jsonl`, and after [`InjectTrainer::export`] the deployable pair: the planner
//! directory and an adapters checkpoint (stage A's with the trained Feature Adapter).

use crate::batch::Batch;
use crate::dataset::{PlannedScenario, Sample, StaleView, scenario_samples_with_stale};
use crate::init::{SeededVarMap, set_vars_from};
use crate::optim::{AdamW, AdamWParams, clip_factor};
use asyncdriver_model::gameformer::loss::{plan_displacement_errors, plan_speed_loss};
use asyncdriver_model::gameformer::{GameFormer, GameFormerConfig, gameformer_loss, is_injection_variable};
use asyncdriver_model::multimodal::FeaturePipeline;
use asyncdriver_model::multimodal::adapters::FeatureAdapter;
use asyncdriver_protocol::SceneFrame;
use asyncdriver_sim::command::{CommandKind, ScenarioCommand};
use asyncdriver_sim::observation::ObservationConfig;
use asyncdriver_sim::scenarios::{DT, mix64};
use candle_core::{D, DType, Device, IndexOp, Tensor};
use candle_nn::{VarBuilder, VarMap};
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::io::{Read, Write};
use std::path::{Path, PathBuf};

/// Errors of stage B.
#[derive(Debug, thiserror::Error)]
pub enum InjectError {
    /// A tensor operation, or loading or saving a safetensors file, failed.
    #[error("tensor: {0}")]
    Candle(#[from] candle_core::Error),
    /// Computing a hidden state through the feature pipeline failed.
    #[error("feature pipeline: {0}")]
    Feature(#[from] asyncdriver_model::multimodal::FeatureError),
    /// Reading or writing a file or directory failed.
    #[error("{path}: {source}")]
    Io {
        /// The file or directory.
        path: PathBuf,
        /// The I/O error.
        source: std::io::Error,
    },
    /// A checkpoint, cache or spec does not fit this run: an unreadable `gameformer.json` or
    /// `state.json`, a planner with static-object rows, a hidden state of the wrong width, an
    /// adapters file without the Feature Adapter, or a zero batch or stride.
    #[error("{path}: {reason}")]
    Checkpoint {
        /// The file or directory concerned.
        path: PathBuf,
        /// What is wrong with it.
        reason: String,
    },
    /// A planned scenario could not be regenerated, or a scene frame could not be encoded for
    /// its cache key.
    #[error("scenario {name}: {reason}")]
    Scenario {
        /// The planned scenario (debug form) or `a scene frame`.
        name: String,
        /// What went wrong.
        reason: String,
    },
    /// No training samples.
    #[error("no training samples")]
    NoData,
    /// The objective at this (0-based) update was NaN or infinite; nothing was updated.
    #[error("non-finite loss at step {0}")]
    NonFinite(u64),
}

/// Result of stage B, [`InjectError`] by default.
pub type Result<T, E = InjectError> = std::result::Result<T, E>;

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> InjectError + '_ {
    move |source| InjectError::Io { path: path.to_path_buf(), source }
}

/// The knobs of a run (kept in `state.json`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct InjectSpec {
    /// Features are `0..=max_age` log steps (0.1 s each) old.
    pub max_age: usize,
    /// One sample every `stride` log steps.
    pub stride: usize,
    /// One sample every this many log steps in an instructed scenario (default `stride`): a
    /// command changes the plan at its onset, which a sparse stride samples a few times only.
    #[serde(default)]
    pub instructed_stride: Option<usize>,
    /// Samples per update.
    pub batch: usize,
    /// Passes over the epoch pool ([`epoch_pool`]).
    pub epochs: usize,
    /// AdamW learning rate (constant; the run is a short fine-tuning).
    pub lr: f64,
    /// AdamW decoupled weight decay.
    pub weight_decay: f64,
    /// Global gradient-norm clip (0 = off).
    pub grad_clip: f64,
    /// Seed of the ages, the sample order and the new injection blocks.
    pub seed: u64,
    /// Learning-rate factor of the parts new at this stage: the injection blocks (gates
    /// included) and the Feature Adapter. The pretrained GameFormer moves at `lr`; a zero gate
    /// at `lr` alone moves about `lr` per update and stays near zero for a short run.
    #[serde(default = "unit_scale")]
    pub new_parts_lr_scale: f64,
    /// The same-budget control: the same samples and updates with no feature, so only
    /// GameFormer's own weights learn (the injection blocks get no gradient and keep zero
    /// gates). Table 1's GameFormer-only row beside the injected run.
    #[serde(default)]
    pub blind: bool,
    /// How many times an epoch visits a sample within [`Self::onset_window_s`] after a
    /// command's onset (1: once, like every other sample). After the onset the scene itself
    /// soon shows the manoeuvre (the ego's history decelerates or swerves), so the samples where
    /// only the feature can tell the planner what to do are the first seconds after it.
    #[serde(default = "one")]
    pub onset_repeat: usize,
    /// The window after a command's onset that [`Self::onset_repeat`] weights (s).
    #[serde(default = "default_onset_window")]
    pub onset_window_s: f64,
    /// Weight of [`plan_speed_loss`] added to the imitation loss (0: the paper's losses only).
    /// A plan that the post-processor should read as a stop must end at rest, not creep; the
    /// position loss barely tells the two apart.
    #[serde(default)]
    pub speed_loss_weight: f64,
}

fn unit_scale() -> f64 {
    1.0
}

fn one() -> usize {
    1
}

fn default_onset_window() -> f64 {
    3.0
}

impl Default for InjectSpec {
    fn default() -> Self {
        Self {
            max_age: 10,
            stride: 10,
            instructed_stride: None,
            batch: 16,
            epochs: 4,
            lr: 1e-4,
            weight_decay: 0.01,
            grad_clip: 5.0,
            seed: 3407,
            new_parts_lr_scale: 10.0,
            blind: false,
            onset_repeat: 1,
            onset_window_s: default_onset_window(),
            speed_loss_weight: 0.0,
        }
    }
}

/// Whether a variable of the stage-B optimiser (`planner.…` / `feature_adapter.…`) is new at
/// this stage.
pub fn is_new_at_stage_b(name: &str) -> bool {
    name.starts_with("feature_adapter.") || name.strip_prefix("planner.").is_some_and(is_injection_variable)
}

/// The age of the feature of the sample at `step` of scenario `seed`: uniform in `0..=max_age`.
pub fn feature_age(seed: u64, step: usize, max_age: usize) -> usize {
    (mix64(seed ^ mix64(0xA6E0_0000 ^ step as u64)) % (max_age as u64 + 1)) as usize
}

/// The read-out hidden states of the daemon's pipeline, on disk: one append-only file per model
/// fingerprint, `DIR/{fingerprint:016x}.hidden`, of records `key (u64 LE) · d × f32 LE`. A torn
/// last record (a run killed mid-write) is dropped at open.
pub struct HiddenCache {
    path: PathBuf,
    dim: usize,
    map: HashMap<u64, Vec<f32>>,
    file: std::fs::File,
    /// Records dropped at open because the file ended inside one.
    pub torn: usize,
}

impl HiddenCache {
    /// Opens (or creates) the cache of `fingerprint` under `dir` for hidden states of width `dim`.
    pub fn open(dir: &Path, fingerprint: u64, dim: usize) -> Result<Self> {
        std::fs::create_dir_all(dir).map_err(io(dir))?;
        let path = dir.join(format!("{fingerprint:016x}.hidden"));
        let record = 8 + 4 * dim;
        let mut bytes = Vec::new();
        if path.exists() {
            std::fs::File::open(&path).and_then(|mut f| f.read_to_end(&mut bytes)).map_err(io(&path))?;
        }
        let whole = bytes.len() / record * record;
        let torn = usize::from(whole != bytes.len());
        let mut map = HashMap::with_capacity(whole / record);
        for rec in bytes[..whole].chunks_exact(record) {
            let key = u64::from_le_bytes(rec[..8].try_into().unwrap_or_default());
            let values: Vec<f32> =
                rec[8..].chunks_exact(4).map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])).collect();
            map.insert(key, values);
        }
        let file = std::fs::OpenOptions::new().create(true).append(true).open(&path).map_err(io(&path))?;
        if torn > 0 {
            file.set_len(whole as u64).map_err(io(&path))?;
            tracing::warn!(path = %path.display(), "hidden-state cache ended inside a record; the torn record was dropped");
        }
        Ok(Self { path, dim, map, file, torn })
    }

    /// The key of a scene and prompt: FNV-1a over the frame's encoding and the prompt text.
    pub fn key(frame: &SceneFrame, prompt: &str) -> Result<u64> {
        let mut h = asyncdriver_model::multimodal::fingerprint::Fnv64::new();
        let bytes = bincode::encode_to_vec(frame, bincode::config::standard())
            .map_err(|e| InjectError::Scenario { name: "a scene frame".into(), reason: format!("encoding: {e}") })?;
        h.write(&bytes);
        h.write(&[0xFF]);
        h.write(prompt.as_bytes());
        Ok(h.finish())
    }

    /// The cached hidden state (`dim` values) of a [`Self::key`], if computed before.
    pub fn get(&self, key: u64) -> Option<&[f32]> {
        self.map.get(&key).map(Vec::as_slice)
    }

    /// Hidden states in the cache.
    pub fn len(&self) -> usize {
        self.map.len()
    }

    /// Whether the cache holds no hidden state.
    pub fn is_empty(&self) -> bool {
        self.map.is_empty()
    }

    /// Stores one hidden state (appended to the file at once).
    pub fn insert(&mut self, key: u64, hidden: &[f32]) -> Result<()> {
        if hidden.len() != self.dim {
            return Err(InjectError::Checkpoint {
                path: self.path.clone(),
                reason: format!("a hidden state of width {} in a cache of width {}", hidden.len(), self.dim),
            });
        }
        let mut rec = Vec::with_capacity(8 + 4 * self.dim);
        rec.extend_from_slice(&key.to_le_bytes());
        for v in hidden {
            rec.extend_from_slice(&v.to_le_bytes());
        }
        self.file.write_all(&rec).map_err(io(&self.path))?;
        self.map.insert(key, hidden.to_vec());
        Ok(())
    }
}

/// One stage-B sample: the imitation sample and the LLM hidden state of its (possibly older)
/// scene.
#[derive(Debug, Clone)]
pub struct InjectSample {
    /// The logged imitation sample at the current step.
    pub sample: Sample,
    /// The LLM's read-out hidden state (its width `d`) for the scene `age` steps earlier and
    /// that scene's prompt.
    pub hidden: Vec<f32>,
    /// Log steps between the feature's scene and the sample's.
    pub age: usize,
    /// Whether the sample's scenario carries operator commands.
    pub instructed: bool,
    /// The latest command issued by the time of the feature's scene (what its prompt carries,
    /// unless a TTL ran out or the daemon refused it).
    pub command: Option<CommandKind>,
    /// Seconds from the latest command's onset to the sample's time (`None`: none issued yet).
    pub since_onset: Option<f64>,
}

/// The latest of `commands` issued by log time `t` and how long before `t`.
fn latest_command(commands: &[ScenarioCommand], t: f64) -> Option<(CommandKind, f64)> {
    commands
        .iter()
        .filter(|c| c.t_cmd <= t + 1e-9)
        .max_by(|a, b| a.t_cmd.total_cmp(&b.t_cmd))
        .map(|c| (c.kind, t - c.t_cmd))
}

impl InjectSample {
    /// Whether an epoch visits this sample [`InjectSpec::onset_repeat`] times.
    pub fn near_onset(&self, window_s: f64) -> bool {
        self.since_onset.is_some_and(|s| s <= window_s)
    }
}

/// The sample indices of one epoch before shuffling: each sample once, those near a command's
/// onset `spec.onset_repeat` times.
pub fn epoch_pool(samples: &[InjectSample], spec: &InjectSpec) -> Vec<usize> {
    let mut pool = Vec::with_capacity(samples.len());
    for (i, s) in samples.iter().enumerate() {
        let times = if s.near_onset(spec.onset_window_s) { spec.onset_repeat.max(1) } else { 1 };
        pool.extend(std::iter::repeat_n(i, times));
    }
    pool
}

/// The samples of one planned scenario with their hidden states, from the cache or computed by
/// `pipeline` (and cached). Returns the samples and how many hidden states were computed.
pub fn scenario_inject_samples(
    plan: &PlannedScenario,
    spec: &InjectSpec,
    pipeline: &FeaturePipeline,
    cache: &mut HiddenCache,
) -> Result<(Vec<InjectSample>, usize)> {
    let sc = plan.scenario().map_err(|reason| InjectError::Scenario { name: format!("{plan:?}"), reason })?;
    let stride = if plan.commands.is_empty() { spec.stride } else { spec.instructed_stride.unwrap_or(spec.stride) };
    let views: Vec<StaleView> =
        scenario_samples_with_stale(&sc, plan.seed, stride, &ObservationConfig::training(), |step| {
            feature_age(plan.seed, step, spec.max_age)
        });
    let mut computed = 0;
    let mut out = Vec::with_capacity(views.len());
    for view in views {
        let key = HiddenCache::key(&view.frame, &view.prompt_instruction)?;
        let hidden = match cache.get(key) {
            Some(h) => h.to_vec(),
            None => {
                let h = pipeline.compute(&view.frame, &view.prompt_instruction)?.last_hidden;
                cache.insert(key, &h)?;
                computed += 1;
                h
            }
        };
        let step = view.sample.log_step as usize;
        let time = |k: usize| sc.ego.get(k).map_or(k as f64 * DT, |e| e.time_s);
        let (t_sample, t_feature) = (time(step), time(step - view.age));
        let command = latest_command(&plan.commands, t_feature).map(|(kind, _)| kind);
        let since_onset = latest_command(&plan.commands, t_sample).map(|(_, since)| since);
        out.push(InjectSample {
            sample: view.sample,
            hidden,
            age: view.age,
            instructed: !plan.commands.is_empty(),
            command,
            since_onset,
        });
    }
    Ok((out, computed))
}

/// How well the frozen LLM's hidden states tell the active command apart: a nearest-centroid
/// classifier on standardised hidden states, fitted on the training samples and asked on the
/// validation ones. Classes are the command the feature's prompt carries, or `none`. A planner
/// can only follow a command through the feature if this is well above the majority rate.
#[derive(Debug, Clone, Default, Serialize)]
pub struct CommandProbe {
    /// Validation accuracy over every sample.
    pub accuracy: f64,
    /// The accuracy of always answering the training set's most common class.
    pub majority: f64,
    /// Per class: (validation samples, correct).
    pub per_class: Vec<(String, usize, usize)>,
}

fn command_class(s: &InjectSample) -> &'static str {
    s.command.map_or("none", CommandKind::name)
}

/// Fits and asks the probe (see [`CommandProbe`]); `None` when either set is empty.
pub fn command_probe(train: &[InjectSample], val: &[InjectSample]) -> Option<CommandProbe> {
    let d = train.first()?.hidden.len();
    if val.is_empty() || d == 0 {
        return None;
    }
    let n = train.len() as f64;
    let mut mean = vec![0f64; d];
    for s in train {
        for (m, &v) in mean.iter_mut().zip(&s.hidden) {
            *m += f64::from(v) / n;
        }
    }
    let mut std = vec![0f64; d];
    for s in train {
        for ((sd, &v), m) in std.iter_mut().zip(&s.hidden).zip(&mean) {
            *sd += (f64::from(v) - m).powi(2) / n;
        }
    }
    for sd in &mut std {
        *sd = sd.sqrt().max(1e-6);
    }
    let standard = |s: &InjectSample| -> Vec<f64> {
        s.hidden.iter().zip(&mean).zip(&std).map(|((&v, m), sd)| (f64::from(v) - m) / sd).collect()
    };
    let mut sums: std::collections::BTreeMap<&'static str, (Vec<f64>, usize)> = Default::default();
    for s in train {
        let entry = sums.entry(command_class(s)).or_insert_with(|| (vec![0.0; d], 0));
        for (a, v) in entry.0.iter_mut().zip(standard(s)) {
            *a += v;
        }
        entry.1 += 1;
    }
    let centroids: Vec<(&'static str, Vec<f64>)> =
        sums.iter().map(|(c, (sum, k))| (*c, sum.iter().map(|v| v / *k as f64).collect())).collect();
    let majority_class = sums.iter().max_by_key(|(_, (_, k))| *k).map(|(c, _)| *c)?;
    let mut per_class: std::collections::BTreeMap<&'static str, (usize, usize)> = Default::default();
    let (mut correct, mut majority) = (0usize, 0usize);
    for s in val {
        let x = standard(s);
        let guess = centroids
            .iter()
            .map(|(c, mu)| (*c, x.iter().zip(mu).map(|(a, b)| (a - b).powi(2)).sum::<f64>()))
            .min_by(|a, b| a.1.total_cmp(&b.1))
            .map(|(c, _)| c)?;
        let truth = command_class(s);
        let entry = per_class.entry(truth).or_default();
        entry.0 += 1;
        if guess == truth {
            entry.1 += 1;
            correct += 1;
        }
        majority += usize::from(truth == majority_class);
    }
    Some(CommandProbe {
        accuracy: correct as f64 / val.len() as f64,
        majority: majority as f64 / val.len() as f64,
        per_class: per_class.into_iter().map(|(c, (n, k))| (c.to_string(), n, k)).collect(),
    })
}

/// Where a run is (`state.json`).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct InjectState {
    /// The run's knobs.
    pub spec: InjectSpec,
    /// Updates done.
    pub step: u64,
    /// Epochs completed.
    pub epoch: usize,
    /// The planner's configuration (injection on), as written to `gameformer.json`.
    pub model: GameFormerConfig,
    /// The GameFormer-only checkpoint the planner started from.
    pub planner_from: PathBuf,
    /// The stage-A adapters checkpoint the Feature Adapter started from.
    pub adapters_from: PathBuf,
    /// What the run trains on: the LLM's fingerprint and the training samples (a resumed run
    /// must see the same).
    #[serde(default)]
    pub llm_fingerprint: u64,
    /// Training samples (before the onset repeats of [`epoch_pool`]).
    #[serde(default)]
    pub train_samples: usize,
}

/// Losses of one update or one evaluation.
#[derive(Debug, Clone, Default, Serialize)]
pub struct InjectStats {
    /// Objective: in an update, the imitation loss plus the weighted speed loss; in an
    /// evaluation, the imitation loss alone.
    pub loss: f64,
    /// Level-k term of the imitation loss.
    pub level_k: f64,
    /// Planning term of the imitation loss.
    pub planning: f64,
    /// Plan average displacement error (m).
    pub plan_ade: f64,
    /// Plan final displacement error at 8 s (m).
    pub plan_fde: f64,
    /// Global L2 norm of the gradients before clipping (0 in an evaluation).
    pub grad_norm: f64,
    /// Largest |tanh(gate)| over every block and head.
    pub max_gate: f64,
}

/// Open-loop agreement on stopping over the samples after a `stop` (see
/// [`InjectTrainer::stop_agreement`]).
#[derive(Debug, Clone, Default, Serialize)]
pub struct StopAgreement {
    /// Samples whose expert future ends at rest.
    pub expert_at_rest: usize,
    /// Of those, plans that end at rest too.
    pub plan_at_rest_with_expert: usize,
    /// Samples whose expert is still moving in its last second (decelerating towards the stop).
    pub expert_moving: usize,
    /// Of those, plans that end at rest anyway.
    pub plan_at_rest_without_expert: usize,
    /// Mean distance of the plan's last second (m).
    pub plan_last_second_m: f64,
    /// Mean distance of the expert's last second (m).
    pub expert_last_second_m: f64,
}

impl StopAgreement {
    /// One line for the training log.
    pub fn line(&self) -> String {
        format!(
            "plans at rest where the expert rests {}/{}, where it still moves {}/{}; last second {:.2} m (expert {:.2} m)",
            self.plan_at_rest_with_expert,
            self.expert_at_rest,
            self.plan_at_rest_without_expert,
            self.expert_moving,
            self.plan_last_second_m,
            self.expert_last_second_m
        )
    }
}

/// The network, Feature Adapter and optimiser of a stage-B run.
pub struct InjectTrainer {
    /// GameFormer's variables (names as in the planner's checkpoint).
    planner_vars: VarMap,
    /// The Feature Adapter's (`linear.*`... as under `feature_adapter.` in an adapters file).
    adapter_vars: VarMap,
    model: GameFormer,
    adapter: FeatureAdapter,
    opt: AdamW,
    /// Where the run stands (saved as `state.json`).
    pub state: InjectState,
    device: Device,
}

/// Reads `dir/gameformer.json`.
fn read_config(dir: &Path) -> Result<GameFormerConfig> {
    let path = dir.join("gameformer.json");
    let text = std::fs::read_to_string(&path).map_err(io(&path))?;
    serde_json::from_str(&text).map_err(|e| InjectError::Checkpoint { path, reason: e.to_string() })
}

/// Sets every variable of `vars` from `file`'s tensor of the same name (prefixed by `prefix`);
/// a variable the file lacks is an error unless `may_lack(name)`. Returns how many were absent.
fn set_from_file(vars: &VarMap, file: &Path, prefix: &str, may_lack: impl Fn(&str) -> bool) -> Result<usize> {
    let stored = candle_core::safetensors::load(file, &Device::Cpu)?;
    let source = file.display().to_string();
    let (_, absent) = set_vars_from(vars, &stored, &source, |name| Some(format!("{prefix}{name}")), may_lack)?;
    Ok(absent)
}

impl InjectTrainer {
    /// A run whose planner starts from the GameFormer-only checkpoint `planner_dir`
    /// (`model.safetensors`, `gameformer.json`; new injection blocks with zero gates) and whose
    /// Feature Adapter starts from the adapters checkpoint `adapters` (for an LLM of width
    /// `llm_dim`).
    pub fn new(planner_dir: &Path, adapters: &Path, llm_dim: usize, spec: InjectSpec) -> Result<Self> {
        if spec.batch == 0 || spec.stride == 0 || spec.instructed_stride == Some(0) {
            return Err(InjectError::Checkpoint {
                path: planner_dir.to_path_buf(),
                reason: "batch and stride must be at least 1".into(),
            });
        }
        let device = Device::Cpu;
        let cfg = GameFormerConfig { injection: true, ..read_config(planner_dir)? };
        if cfg.static_object_rows > 0 {
            // Stage B cuts agents-only frames (`scenario_inject_samples`); fine-tuning such a
            // planner on them would train it on an observation it is not deployed with.
            return Err(InjectError::Checkpoint {
                path: planner_dir.to_path_buf(),
                reason: format!(
                    "the planner was trained with {} static-object rows; stage B builds agents-only frames",
                    cfg.static_object_rows
                ),
            });
        }
        let planner_vars = VarMap::new();
        let model = GameFormer::load(SeededVarMap::builder(&planner_vars, spec.seed, DType::F32, &device), &cfg)?;
        let weights = planner_dir.join("model.safetensors");
        let absent = set_from_file(&planner_vars, &weights, "", is_injection_variable)?;
        if absent == 0 {
            tracing::info!(path = %weights.display(), "the planner checkpoint already has injection blocks; their gates are kept");
        }
        let adapter_vars = VarMap::new();
        let adapter = FeatureAdapter::load(VarBuilder::from_varmap(&adapter_vars, DType::F32, &device), llm_dim)?;
        set_from_file(&adapter_vars, adapters, "feature_adapter.", |_| false)?;
        let opt = Self::optimizer(&planner_vars, &adapter_vars, &spec)?;
        let state = InjectState {
            spec,
            step: 0,
            epoch: 0,
            model: cfg,
            planner_from: planner_dir.to_path_buf(),
            adapters_from: adapters.to_path_buf(),
            llm_fingerprint: 0,
            train_samples: 0,
        };
        Ok(Self { planner_vars, adapter_vars, model, adapter, opt, state, device })
    }

    fn optimizer(planner: &VarMap, adapter: &VarMap, spec: &InjectSpec) -> Result<AdamW> {
        let all = VarMap::new();
        {
            let mut data = all.data().lock().map_err(|_| candle_core::Error::Msg("VarMap lock poisoned".into()))?;
            for (prefix, vars) in [("planner.", planner), ("feature_adapter.", adapter)] {
                let src = vars.data().lock().map_err(|_| candle_core::Error::Msg("VarMap lock poisoned".into()))?;
                for (name, var) in src.iter() {
                    data.insert(format!("{prefix}{name}"), var.clone());
                }
            }
        }
        let mut opt = AdamW::new(&all, AdamWParams { weight_decay: spec.weight_decay, ..AdamWParams::default() })?;
        let scale = spec.new_parts_lr_scale;
        let scaled = opt.set_lr_scales(|name| if is_new_at_stage_b(name) { scale } else { 1.0 });
        tracing::info!(scaled, factor = scale, "stage-B parameter groups");
        Ok(opt)
    }

    /// The checkpoint to resume from under a run directory: `latest/`, or `latest.old/` when a
    /// crash came between the two renames of [`Self::save`].
    pub fn latest(run: &Path) -> Option<PathBuf> {
        ["latest", "latest.old"].iter().map(|d| run.join(d)).find(|d| d.join("state.json").is_file())
    }

    /// Continues the run saved in `dir` (a `latest/` directory).
    pub fn resume(dir: &Path, llm_dim: usize) -> Result<Self> {
        let path = dir.join("state.json");
        let text = std::fs::read_to_string(&path).map_err(io(&path))?;
        let state: InjectState = serde_json::from_str(&text)
            .map_err(|e| InjectError::Checkpoint { path: path.clone(), reason: e.to_string() })?;
        let device = Device::Cpu;
        let planner_vars = VarMap::new();
        let model =
            GameFormer::load(SeededVarMap::builder(&planner_vars, state.spec.seed, DType::F32, &device), &state.model)?;
        set_from_file(&planner_vars, &dir.join("model.safetensors"), "", |_| false)?;
        let adapter_vars = VarMap::new();
        let adapter = FeatureAdapter::load(VarBuilder::from_varmap(&adapter_vars, DType::F32, &device), llm_dim)?;
        set_from_file(&adapter_vars, &dir.join("feature_adapter.safetensors"), "feature_adapter.", |_| false)?;
        let mut opt = Self::optimizer(&planner_vars, &adapter_vars, &state.spec)?;
        opt.load(&dir.join("optimizer.safetensors"), state.step, &device)?;
        Ok(Self { planner_vars, adapter_vars, model, adapter, opt, state, device })
    }

    /// `(B, 1, 256)` features of a batch's hidden states.
    fn features(&self, samples: &[&InjectSample]) -> Result<Tensor> {
        let d = samples.first().map_or(0, |s| s.hidden.len());
        let flat: Vec<f32> = samples.iter().flat_map(|s| s.hidden.iter().copied()).collect();
        let hidden = Tensor::from_vec(flat, (samples.len(), d), &self.device)?;
        Ok(self.adapter.forward(&hidden)?.unsqueeze(1)?)
    }

    fn batch(&self, samples: &[&InjectSample]) -> Result<Batch> {
        let plain: Vec<Sample> = samples.iter().map(|s| s.sample.clone()).collect();
        Ok(Batch::from_samples(&plain, &self.device)?)
    }

    /// Largest |tanh(gate)| of the network's blocks.
    pub fn max_gate(&self) -> Result<f64> {
        let mut m = 0f64;
        for block in self.model.injections() {
            let g = block.gate().tanh()?.abs()?.max_all()?.to_scalar::<f32>()?;
            m = m.max(f64::from(g));
        }
        Ok(m)
    }

    /// One AdamW update on `samples`.
    pub fn step(&mut self, samples: &[&InjectSample]) -> Result<InjectStats> {
        let _span = tracing::debug_span!("inject_step", step = self.state.step).entered();
        let batch = self.batch(samples)?;
        let feature = if self.state.spec.blind { None } else { Some(self.features(samples)?) };
        let out = self.model.forward_t(&batch.inputs, feature.as_ref(), true)?;
        let loss = gameformer_loss(&out, &batch.targets)?;
        let objective = match self.state.spec.speed_loss_weight {
            // Generated scenes only: every step of the expert's future is valid.
            w if w > 0.0 && batch.targets.ego_future_valid.is_none() => {
                (&loss.total + (plan_speed_loss(&out.plan, &batch.targets.ego_future, DT)? * w)?)?
            }
            _ => loss.total.clone(),
        };
        let total = f64::from(objective.to_dtype(DType::F32)?.to_scalar::<f32>()?);
        if !total.is_finite() {
            return Err(InjectError::NonFinite(self.state.step));
        }
        let grads = objective.backward()?;
        let grad_norm = self.opt.grad_norm(&grads)?;
        self.opt.step(&grads, self.state.spec.lr, clip_factor(grad_norm, self.state.spec.grad_clip))?;
        self.state.step += 1;
        let (ade, fde) = plan_displacement_errors(&out.plan, &batch.targets)?;
        Ok(InjectStats {
            loss: total,
            level_k: f64::from(loss.level_k.to_dtype(DType::F32)?.to_scalar::<f32>()?),
            planning: f64::from(loss.planning.to_dtype(DType::F32)?.to_scalar::<f32>()?),
            plan_ade: f64::from(ade),
            plan_fde: f64::from(fde),
            grad_norm,
            max_gate: self.max_gate()?,
        })
    }

    /// Mean losses and plan errors over `samples` (dropout off), with the feature injected or,
    /// with `inject = false`, without it (the same weights planning blind).
    pub fn evaluate(&self, samples: &[InjectSample], inject: bool) -> Result<InjectStats> {
        let mut m = InjectStats::default();
        let mut n = 0usize;
        for chunk in samples.chunks(32) {
            let refs: Vec<&InjectSample> = chunk.iter().collect();
            let batch = self.batch(&refs)?;
            let feature = if inject { Some(self.features(&refs)?) } else { None };
            let out = self.model.forward_t(&batch.inputs, feature.as_ref(), false)?;
            let loss = gameformer_loss(&out, &batch.targets)?;
            let (ade, fde) = plan_displacement_errors(&out.plan, &batch.targets)?;
            let w = chunk.len() as f64;
            m.loss += w * f64::from(loss.total.to_dtype(DType::F32)?.to_scalar::<f32>()?);
            m.level_k += w * f64::from(loss.level_k.to_dtype(DType::F32)?.to_scalar::<f32>()?);
            m.planning += w * f64::from(loss.planning.to_dtype(DType::F32)?.to_scalar::<f32>()?);
            m.plan_ade += w * f64::from(ade);
            m.plan_fde += w * f64::from(fde);
            n += chunk.len();
        }
        if n > 0 {
            for v in [&mut m.loss, &mut m.level_k, &mut m.planning, &mut m.plan_ade, &mut m.plan_fde] {
                *v /= n as f64;
            }
        }
        m.max_gate = self.max_gate()?;
        Ok(m)
    }

    /// How often the plan ends at rest where the expert's future does, and where it does not,
    /// over the samples whose latest command is `stop` (injected or blind). A plan "ends at rest"
    /// when its last second covers less than `speed` m — what the planner's post-processor
    /// reads as a plan to stop.
    /// `within_s` keeps the samples at most that long after the onset (`None`: all of them).
    pub fn stop_agreement(
        &self,
        samples: &[InjectSample],
        inject: bool,
        speed: f64,
        within_s: Option<f64>,
    ) -> Result<StopAgreement> {
        let stops: Vec<&InjectSample> = samples
            .iter()
            .filter(|s| s.command == Some(CommandKind::Stop))
            .filter(|s| s.since_onset.is_some_and(|t| within_s.is_none_or(|w| t <= w)))
            .collect();
        let mut a = StopAgreement::default();
        for chunk in stops.chunks(32) {
            let batch = self.batch(chunk)?;
            let feature = if inject { Some(self.features(chunk)?) } else { None };
            let out = self.model.forward_t(&batch.inputs, feature.as_ref(), false)?;
            let last_second = |t: &Tensor| -> Result<Vec<f32>> {
                let t = t.narrow(D::Minus1, 0, 2)?.to_dtype(DType::F32)?;
                let n = t.dim(1)?;
                let k = ((1.0 / DT).round() as usize).min(n - 1);
                let d = (t.i((.., n - 1))? - t.i((.., n - 1 - k))?)?;
                Ok(d.sqr()?.sum(D::Minus1)?.sqrt()?.to_vec1::<f32>()?)
            };
            let plan = last_second(&out.plan)?;
            let expert = last_second(&batch.targets.ego_future)?;
            for (p, e) in plan.iter().zip(&expert) {
                let (p_rest, e_rest) = (f64::from(*p) < speed, f64::from(*e) < speed);
                if e_rest {
                    a.expert_at_rest += 1;
                    a.plan_at_rest_with_expert += usize::from(p_rest);
                } else {
                    a.expert_moving += 1;
                    a.plan_at_rest_without_expert += usize::from(p_rest);
                }
                a.plan_last_second_m += f64::from(*p);
                a.expert_last_second_m += f64::from(*e);
            }
        }
        let n = (a.expert_at_rest + a.expert_moving).max(1) as f64;
        a.plan_last_second_m /= n;
        a.expert_last_second_m /= n;
        Ok(a)
    }

    /// Writes `dir/` (replacing it): the planner's checkpoint files, the Feature Adapter, the
    /// optimizer moments and `state.json`.
    pub fn save(&self, dir: &Path) -> Result<()> {
        let tmp = dir.with_extension("tmp");
        if tmp.exists() {
            std::fs::remove_dir_all(&tmp).map_err(io(&tmp))?;
        }
        std::fs::create_dir_all(&tmp).map_err(io(&tmp))?;
        self.planner_vars.save(tmp.join("model.safetensors"))?;
        self.save_adapter(&tmp.join("feature_adapter.safetensors"))?;
        self.opt.save(&tmp.join("optimizer.safetensors"))?;
        let write = |name: &str, bytes: Vec<u8>| -> Result<()> {
            let p = tmp.join(name);
            std::fs::write(&p, bytes).map_err(io(&p))
        };
        write("gameformer.json", serde_json::to_vec_pretty(&self.state.model).unwrap_or_default())?;
        write("state.json", serde_json::to_vec_pretty(&self.state).unwrap_or_default())?;
        // The old copy is moved aside before the new one takes its name, so that at every
        // instant one of `dir`, `dir.old` is complete ([`InjectTrainer::latest`] finds it).
        let old = dir.with_extension("old");
        if old.exists() {
            std::fs::remove_dir_all(&old).map_err(io(&old))?;
        }
        if dir.exists() {
            std::fs::rename(dir, &old).map_err(io(dir))?;
        }
        std::fs::rename(&tmp, dir).map_err(io(&tmp))?;
        if old.exists() {
            std::fs::remove_dir_all(&old).map_err(io(&old))?;
        }
        Ok(())
    }

    fn adapter_tensors(&self) -> Result<HashMap<String, Tensor>> {
        let data =
            self.adapter_vars.data().lock().map_err(|_| candle_core::Error::Msg("VarMap lock poisoned".into()))?;
        Ok(data.iter().map(|(k, v)| (format!("feature_adapter.{k}"), v.as_tensor().clone())).collect())
    }

    fn save_adapter(&self, path: &Path) -> Result<()> {
        Ok(candle_core::safetensors::save(&self.adapter_tensors()?, path)?)
    }

    /// The deployable pair: `planner_dir/` (`model.safetensors`, `gameformer.json`) and
    /// `adapters` (the stage-A adapters checkpoint this run started from, with the trained
    /// Feature Adapter in place of its own).
    pub fn export(&self, planner_dir: &Path, adapters: &Path) -> Result<()> {
        std::fs::create_dir_all(planner_dir).map_err(io(planner_dir))?;
        self.planner_vars.save(planner_dir.join("model.safetensors"))?;
        let cfg_path = planner_dir.join("gameformer.json");
        std::fs::write(&cfg_path, serde_json::to_vec_pretty(&self.state.model).unwrap_or_default())
            .map_err(io(&cfg_path))?;
        let mut tensors = candle_core::safetensors::load(&self.state.adapters_from, &Device::Cpu)?;
        for (name, t) in self.adapter_tensors()? {
            if tensors.insert(name.clone(), t).is_none() {
                return Err(InjectError::Checkpoint {
                    path: self.state.adapters_from.clone(),
                    reason: format!("has no {name} to replace"),
                });
            }
        }
        Ok(candle_core::safetensors::save(&tensors, adapters)?)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ages_stay_in_range_and_cover_it() {
        let ages: Vec<usize> = (0..400).map(|s| feature_age(7, s, 10)).collect();
        assert!(ages.iter().all(|&a| a <= 10));
        for a in 0..=10 {
            assert!(ages.contains(&a), "age {a} never drawn");
        }
        assert!((0..100).all(|s| feature_age(7, s, 0) == 0));
        assert_eq!(feature_age(7, 3, 10), feature_age(7, 3, 10));
    }

    fn probe_sample(command: Option<CommandKind>, hidden: Vec<f32>) -> InjectSample {
        static SAMPLE: std::sync::OnceLock<Sample> = std::sync::OnceLock::new();
        let sample = SAMPLE.get_or_init(|| {
            let ty = asyncdriver_sim::scenario::ScenarioType::ALL[0];
            let sc = asyncdriver_sim::scenarios::generate(ty, 1).unwrap();
            crate::dataset::scenario_samples(&sc, 1, 50, &ObservationConfig::training(), None).remove(0)
        });
        InjectSample {
            sample: sample.clone(),
            hidden,
            age: 0,
            instructed: command.is_some(),
            command,
            since_onset: None,
        }
    }

    #[test]
    fn the_probe_separates_separable_classes_and_not_identical_ones() {
        let stop = Some(CommandKind::Stop);
        let mk = |c: Option<CommandKind>, x: f32, jitter: f32| probe_sample(c, vec![x + jitter, 1.0 - x, jitter]);
        let train: Vec<_> =
            (0..20).map(|i| mk(if i % 2 == 0 { stop } else { None }, (i % 2) as f32, i as f32 * 1e-3)).collect();
        let val: Vec<_> = (0..10).map(|i| mk(if i % 2 == 0 { stop } else { None }, (i % 2) as f32, 5e-4)).collect();
        let p = command_probe(&train, &val).unwrap();
        assert_eq!(p.accuracy, 1.0);
        assert_eq!(p.majority, 0.5);
        // The same hidden state for both classes: the probe cannot beat a coin.
        let same: Vec<_> =
            (0..20).map(|i| probe_sample(if i % 2 == 0 { stop } else { None }, vec![1.0, 2.0])).collect();
        let p = command_probe(&same, &same).unwrap();
        assert_eq!(p.accuracy, 0.5);
        assert!(command_probe(&[], &val).is_none());
    }

    #[test]
    fn onset_samples_are_repeated_in_the_pool() {
        let mut near = probe_sample(Some(CommandKind::Stop), vec![0.0]);
        near.since_onset = Some(1.0);
        let mut late = near.clone();
        late.since_onset = Some(9.0);
        let plain = probe_sample(None, vec![0.0]);
        let spec = InjectSpec { onset_repeat: 4, ..InjectSpec::default() };
        assert_eq!(epoch_pool(&[near, late, plain], &spec), vec![0, 0, 0, 0, 1, 2]);
        let c = |t| ScenarioCommand::new(CommandKind::Stop, t);
        assert_eq!(latest_command(&[c(2.0), c(5.0)], 4.0), Some((CommandKind::Stop, 2.0)));
        assert_eq!(latest_command(&[c(2.0)], 1.0), None);
    }

    #[test]
    fn the_cache_survives_a_reopen_and_drops_a_torn_record() {
        let dir = tempfile::tempdir().unwrap();
        let frame = SceneFrame::boxed_zeroed();
        let (k1, k2) = (HiddenCache::key(&frame, "go").unwrap(), HiddenCache::key(&frame, "stop").unwrap());
        assert_ne!(k1, k2);
        {
            let mut c = HiddenCache::open(dir.path(), 0xAB, 3).unwrap();
            c.insert(k1, &[1.0, 2.0, 3.0]).unwrap();
            c.insert(k2, &[4.0, 5.0, 6.0]).unwrap();
            assert!(c.insert(7, &[1.0]).is_err(), "wrong width");
        }
        let path = dir.path().join(format!("{:016x}.hidden", 0xABu64));
        let len = std::fs::metadata(&path).unwrap().len();
        let f = std::fs::OpenOptions::new().write(true).open(&path).unwrap();
        f.set_len(len - 5).unwrap();
        let c = HiddenCache::open(dir.path(), 0xAB, 3).unwrap();
        assert_eq!((c.len(), c.torn), (1, 1));
        assert_eq!(c.get(k1), Some(&[1.0f32, 2.0, 3.0][..]));
        assert!(c.get(k2).is_none());
        assert!(HiddenCache::open(dir.path(), 0xCD, 3).unwrap().is_empty(), "another fingerprint, another file");
    }
}
