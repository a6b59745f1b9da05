//! The imitation training loop of the GameFormer-only planner.
//!
//! Loss: [`gameformer_loss`] (level-k GMM NLL + score cross-entropy over every level, plus the
//! planning smooth-L1; fact sheet §2.4), no instruction feature and no injection blocks.
//! Optimiser: [`AdamW`] (lr 2e-4, PyTorch's weight decay 0.01), gradient-norm clip 5, the
//! reference's step schedule scaled to the run ([`StepSchedule`]), batch 64 by default.
//!
//! Checkpoint directory layout (`CKPT_DIR`):
//! - `latest/`: `model.safetensors` (every variable of the network, loadable by
//!   [`GameFormer::load`] over a safetensors `VarBuilder`), `optimizer.safetensors` (both AdamW
//!   moments per variable), `state.json` ([`TrainState`]: position, learning rate, best
//!   validation loss, configs) and `gameformer.json` (the network configuration). Written to
//!   `latest.tmp/` and swapped in by renames, so a crash leaves either the old or the new one.
//! - `best/`: the same files (without the optimizer) of the epoch with the lowest validation loss.
//! - `train_log.jsonl`: one JSON object per logged step and per validation.
//!
//! Reproducibility: initial weights come from the run seed ([`SeededVarMap`]) and the sample
//! order of epoch `e` from `(seed, e)`, so a resumed run continues exactly where it stopped.
//! candle's dropout draws from an unseeded generator, so with dropout > 0 two runs differ in
//! their dropout masks (the data order, initial weights and optimiser arithmetic do not).

use crate::batch::Batch;
use crate::dataset::{Sample, decode_sample};
use crate::init::SeededVarMap;
use crate::optim::{AdamW, AdamWParams, StepSchedule, clip_factor};
use asyncdriver_model::gameformer::loss::plan_displacement_errors;
use asyncdriver_model::gameformer::{GameFormer, GameFormerConfig, gameformer_loss};
use asyncdriver_sim::scenarios::mix64;
use candle_core::{DType, Device, Tensor};
use candle_nn::VarMap;
use rand::SeedableRng;
use rand::seq::SliceRandom;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;

/// Everything a fit run is configured by (TOML file keys; CLI flags override them).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct FitConfig {
    /// Network size: `cpu-default`, `paper` or `tiny` (injection is always off here).
    pub preset: String,
    /// Overrides the preset's dropout.
    pub dropout: Option<f32>,
    /// Passes over the training part.
    pub epochs: usize,
    /// Samples per update (the last batch of an epoch may be smaller).
    pub batch: usize,
    /// Base learning rate.
    pub lr: f64,
    /// AdamW decoupled weight decay ([`AdamWParams::weight_decay`]).
    pub weight_decay: f64,
    /// AdamW first-moment decay ([`AdamWParams::beta1`]).
    pub beta1: f64,
    /// AdamW second-moment decay ([`AdamWParams::beta2`]).
    pub beta2: f64,
    /// AdamW denominator term ([`AdamWParams::eps`]).
    pub eps: f64,
    /// Schedule milestones as fractions of the run, and the factor applied at each.
    pub milestones: Vec<f64>,
    /// Factor applied to the learning rate at each milestone ([`StepSchedule::gamma`]).
    pub gamma: f64,
    /// Global gradient-norm clip (0 = off).
    pub grad_clip: f64,
    /// Seed of the initial weights and of every epoch's sample order.
    pub seed: u64,
    /// Write `latest/` every this many updates (and at every epoch end).
    pub checkpoint_every: u64,
    /// Log a line and a JSONL record every this many updates.
    pub log_every: u64,
    /// Batch size of the validation pass.
    pub val_batch: usize,
    /// Validate on at most this many validation samples (all when absent).
    pub max_val_samples: Option<usize>,
    /// Compute threads (candle's matrix products and rayon); 1 leaves the other cores free.
    pub threads: usize,
}

impl Default for FitConfig {
    fn default() -> Self {
        let s = StepSchedule::reference(2e-4);
        let a = AdamWParams::default();
        Self {
            preset: "cpu-default".into(),
            dropout: None,
            epochs: 10,
            batch: 64,
            lr: s.base_lr,
            weight_decay: a.weight_decay,
            beta1: a.beta1,
            beta2: a.beta2,
            eps: a.eps,
            milestones: s.milestones,
            gamma: s.gamma,
            grad_clip: 5.0,
            seed: 3407,
            checkpoint_every: 200,
            log_every: 20,
            val_batch: 64,
            max_val_samples: None,
            threads: 1,
        }
    }
}

/// Errors of a fit run.
#[derive(Debug, thiserror::Error)]
pub enum FitError {
    /// [`FitConfig::preset`] names no known network size.
    #[error("unknown preset {0:?} (expected cpu-default, cpu-small, paper or tiny)")]
    Preset(String),
    /// A count that must be at least 1 is 0.
    #[error("{what} must be positive")]
    Zero {
        /// The [`FitConfig`] field (`epochs`, `batch`, `val_batch` or `threads`).
        what: &'static str,
    },
    /// The training part is empty.
    #[error("no training samples")]
    NoData,
    /// Reading or writing a checkpoint file or the log failed.
    #[error("{path}: {source}")]
    Io {
        /// The file or directory.
        path: PathBuf,
        /// The I/O error.
        source: std::io::Error,
    },
    /// A `state.json` or `gameformer.json` could not be parsed or serialised.
    #[error("{path}: {source}")]
    Json {
        /// The JSON file.
        path: PathBuf,
        /// The JSON error.
        source: serde_json::Error,
    },
    /// No resumable checkpoint (`latest/` or `latest.old/` with a `state.json`) in the directory.
    #[error("no checkpoint to resume in {0}")]
    NoCheckpoint(PathBuf),
    /// The training part's size differs from the run's, so its epoch orders would differ.
    #[error("checkpoint was trained on {found} samples/epoch, the data has {expected}")]
    DataChanged {
        /// Training samples the run was started on.
        found: usize,
        /// Training samples given now.
        expected: usize,
    },
    /// The `--init-from` weights are for a network of another shape.
    #[error("{path}: the initial weights were made for another network ({found:?}), this run trains {expected:?}")]
    InitMismatch {
        /// The checkpoint directory.
        path: PathBuf,
        /// Its `gameformer.json`.
        found: Box<GameFormerConfig>,
        /// The network this run builds.
        expected: Box<GameFormerConfig>,
    },
    /// A resumed run's data has another static-object row count than its checkpoint.
    #[error("checkpoint was trained with {found} static-object rows, the data has {expected}")]
    ObservationChanged {
        /// Rows in the checkpoint's network configuration.
        found: usize,
        /// Rows of the data now.
        expected: usize,
    },
    /// The training loss at this (0-based) update was NaN or infinite; nothing was updated.
    #[error("non-finite loss at step {0}")]
    NonFinite(u64),
    /// A tensor operation or a safetensors load/save failed.
    #[error(transparent)]
    Candle(#[from] candle_core::Error),
    /// Decoding a sample blob failed.
    #[error(transparent)]
    Dataset(#[from] crate::dataset::DatasetError),
}

impl FitConfig {
    /// The network configuration: the preset, injection off, dropout override applied.
    pub fn model_config(&self) -> Result<GameFormerConfig, FitError> {
        let base = match self.preset.as_str() {
            "cpu-default" | "cpu_default" => GameFormerConfig::cpu_default(),
            "cpu-small" | "cpu_small" => GameFormerConfig::cpu_small(),
            "paper" => GameFormerConfig::paper(),
            "tiny" => GameFormerConfig::tiny(),
            other => return Err(FitError::Preset(other.into())),
        };
        Ok(GameFormerConfig { injection: false, dropout: self.dropout.unwrap_or(base.dropout), ..base })
    }

    /// The optimiser's hyper-parameters from this configuration.
    pub fn adamw(&self) -> AdamWParams {
        AdamWParams { beta1: self.beta1, beta2: self.beta2, eps: self.eps, weight_decay: self.weight_decay }
    }

    /// The learning-rate schedule from `lr`, `milestones` and `gamma`.
    pub fn schedule(&self) -> StepSchedule {
        StepSchedule { base_lr: self.lr, milestones: self.milestones.clone(), gamma: self.gamma }
    }

    fn check(&self) -> Result<(), FitError> {
        for (what, v) in
            [("epochs", self.epochs), ("batch", self.batch), ("val_batch", self.val_batch), ("threads", self.threads)]
        {
            if v == 0 {
                return Err(FitError::Zero { what });
            }
        }
        Ok(())
    }
}

/// Validation results (means over samples).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct ValMetrics {
    /// Validation samples evaluated.
    pub samples: usize,
    /// Total loss, `level_k + planning`.
    pub loss: f64,
    /// Σ over levels of the GMM NLL and score cross-entropy.
    pub level_k: f64,
    /// Smooth-L1 of the plan plus that of its final point.
    pub planning: f64,
    /// The level-k term of each level, level 0 first.
    pub per_level: Vec<f64>,
    /// Plan average / final displacement error (m).
    pub plan_ade: f64,
    /// Plan final displacement error at 8 s, over samples whose final step is logged (m).
    pub plan_fde: f64,
}

/// Where a run stands; `state.json` of a checkpoint.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrainState {
    /// Epoch in progress (0-based).
    pub epoch: usize,
    /// Next batch of that epoch.
    pub batch_in_epoch: usize,
    /// Updates done.
    pub global_step: u64,
    /// Learning rate of the last update.
    pub lr: f64,
    /// Training samples per epoch; a resumed run must be given as many.
    pub train_samples: usize,
    /// Updates per epoch (`train_samples / batch`, rounded up).
    pub steps_per_epoch: usize,
    /// Updates of the whole run (the schedule's length).
    pub total_steps: u64,
    /// Lowest validation loss so far (`None`: no validation yet).
    pub best_val_loss: Option<f64>,
    /// Epoch (0-based) of [`Self::best_val_loss`], the one saved in `best/`.
    pub best_epoch: Option<usize>,
    /// Metrics of the latest validation.
    pub last_val: Option<ValMetrics>,
    /// The run's configuration (with a resume's new `epochs`).
    pub config: FitConfig,
    /// The network's configuration, as also written to `gameformer.json`.
    pub model: GameFormerConfig,
    /// Weights the run started from (`None`: seeded initialisation).
    #[serde(default)]
    pub init_from: Option<PathBuf>,
}

/// Statistics of one update.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct StepStats {
    /// Total loss of the batch.
    pub loss: f64,
    /// Its level-k term.
    pub level_k: f64,
    /// Its planning term.
    pub planning: f64,
    /// Global L2 norm of the gradients before clipping.
    pub grad_norm: f64,
    /// Learning rate the update used.
    pub lr: f64,
}

/// Network, variables, optimiser and position of one run.
pub struct Trainer {
    /// Every variable of the network (what `model.safetensors` holds).
    pub vars: VarMap,
    /// The network over [`Self::vars`].
    pub model: GameFormer,
    /// The optimiser over [`Self::vars`].
    pub opt: AdamW,
    /// The learning-rate schedule over [`TrainState::total_steps`].
    pub schedule: StepSchedule,
    /// Where the run stands (saved as `state.json`).
    pub state: TrainState,
    device: Device,
}

fn io_err(path: &Path) -> impl FnOnce(std::io::Error) -> FitError + '_ {
    move |source| FitError::Io { path: path.to_path_buf(), source }
}

fn write_json<T: Serialize>(path: &Path, value: &T) -> Result<(), FitError> {
    let text =
        serde_json::to_string_pretty(value).map_err(|source| FitError::Json { path: path.to_path_buf(), source })?;
    std::fs::write(path, text + "\n").map_err(io_err(path))
}

fn read_json<T: for<'de> Deserialize<'de>>(path: &Path) -> Result<T, FitError> {
    let text = std::fs::read_to_string(path).map_err(io_err(path))?;
    serde_json::from_str(&text).map_err(|source| FitError::Json { path: path.to_path_buf(), source })
}

fn scalar(t: &Tensor) -> Result<f64, FitError> {
    Ok(t.to_dtype(DType::F64)?.to_scalar::<f64>()?)
}

/// Replaces directory `dst` by `tmp` with renames: `dst` → `dst.old`, `tmp` → `dst`, then the
/// old copy is removed. At every instant `dst` or `dst.old` is complete.
fn swap_in(tmp: &Path, dst: &Path) -> Result<(), FitError> {
    let old = dst.with_extension("old");
    if old.exists() {
        std::fs::remove_dir_all(&old).map_err(io_err(&old))?;
    }
    if dst.exists() {
        std::fs::rename(dst, &old).map_err(io_err(dst))?;
    }
    std::fs::rename(tmp, dst).map_err(io_err(tmp))?;
    if old.exists() {
        std::fs::remove_dir_all(&old).map_err(io_err(&old))?;
    }
    Ok(())
}

/// The checkpoint to resume from: `latest/`, or `latest.old/` when a crash interrupted a swap.
pub fn latest_checkpoint(root: &Path) -> Option<PathBuf> {
    ["latest", "latest.old"].iter().map(|d| root.join(d)).find(|d| d.join("state.json").is_file())
}

/// The sample order of one epoch.
pub fn epoch_order(n: usize, seed: u64, epoch: usize) -> Vec<usize> {
    let mut order: Vec<usize> = (0..n).collect();
    order.shuffle(&mut ChaCha8Rng::seed_from_u64(mix64(seed ^ mix64(epoch as u64 + 1))));
    order
}

impl Trainer {
    /// A fresh run over `train_samples` samples per epoch.
    pub fn new(cfg: FitConfig, train_samples: usize, device: &Device) -> Result<Self, FitError> {
        cfg.check()?;
        if train_samples == 0 {
            return Err(FitError::NoData);
        }
        let model_cfg = cfg.model_config()?;
        let vars = VarMap::new();
        let model = GameFormer::load(SeededVarMap::builder(&vars, cfg.seed, DType::F32, device), &model_cfg)?;
        let opt = AdamW::new(&vars, cfg.adamw())?;
        let steps_per_epoch = train_samples.div_ceil(cfg.batch);
        let state = TrainState {
            epoch: 0,
            batch_in_epoch: 0,
            global_step: 0,
            lr: cfg.lr,
            train_samples,
            steps_per_epoch,
            total_steps: (steps_per_epoch * cfg.epochs) as u64,
            best_val_loss: None,
            best_epoch: None,
            last_val: None,
            model: model_cfg,
            config: cfg.clone(),
            init_from: None,
        };
        Ok(Self { vars, model, schedule: cfg.schedule(), opt, state, device: device.clone() })
    }

    /// A fresh run (new optimiser moments, schedule from step 0) whose network starts from the
    /// weights in `dir` (a checkpoint directory with `model.safetensors` and `gameformer.json`),
    /// e.g. to continue a short run on a larger dataset.
    pub fn init_from(cfg: FitConfig, train_samples: usize, dir: &Path, device: &Device) -> Result<Self, FitError> {
        let mut trainer = Self::new(cfg, train_samples, device)?;
        let found: GameFormerConfig = read_json(&dir.join("gameformer.json"))?;
        // Dropout is a training knob, and the observation what the data holds (see
        // [`Self::set_static_object_rows`]): neither is part of the weights' shapes.
        let comparable = GameFormerConfig {
            dropout: trainer.state.model.dropout,
            static_object_rows: trainer.state.model.static_object_rows,
            ..found.clone()
        };
        if comparable != trainer.state.model {
            return Err(FitError::InitMismatch {
                path: dir.to_path_buf(),
                found: Box::new(found),
                expected: Box::new(trainer.state.model.clone()),
            });
        }
        trainer.vars.load(dir.join("model.safetensors"))?;
        trainer.state.init_from = Some(dir.to_path_buf());
        Ok(trainer)
    }

    /// Records the observation of the training data (its static-object rows) in the network
    /// configuration the checkpoints carry, so that whoever plans with the weights builds the
    /// frames they were trained on. A resumed run must keep it.
    pub fn set_static_object_rows(&mut self, rows: usize) -> Result<(), FitError> {
        if self.state.global_step > 0 && self.state.model.static_object_rows != rows {
            return Err(FitError::ObservationChanged { found: self.state.model.static_object_rows, expected: rows });
        }
        self.state.model.static_object_rows = rows;
        Ok(())
    }

    /// Continues the run saved in `dir` (a `latest/` directory). `epochs`, when given, extends
    /// or shortens the run (the schedule follows the new length). The data must have as many
    /// training samples as when the run started, so that the epoch orders stay the same.
    pub fn resume(dir: &Path, train_samples: usize, epochs: Option<usize>, device: &Device) -> Result<Self, FitError> {
        let mut state: TrainState = read_json(&dir.join("state.json"))?;
        if state.train_samples != train_samples {
            return Err(FitError::DataChanged { found: state.train_samples, expected: train_samples });
        }
        if let Some(e) = epochs {
            state.config.epochs = e;
            state.total_steps = (state.steps_per_epoch * e) as u64;
        }
        state.config.check()?;
        let mut vars = VarMap::new();
        let model =
            GameFormer::load(SeededVarMap::builder(&vars, state.config.seed, DType::F32, device), &state.model)?;
        vars.load(dir.join("model.safetensors"))?;
        let mut opt = AdamW::new(&vars, state.config.adamw())?;
        opt.load(&dir.join("optimizer.safetensors"), state.global_step, device)?;
        Ok(Self { vars, model, schedule: state.config.schedule(), opt, state, device: device.clone() })
    }

    /// One update on `samples`.
    pub fn train_step(&mut self, samples: &[Sample]) -> Result<StepStats, FitError> {
        let _span = tracing::debug_span!("train_step", step = self.state.global_step).entered();
        let batch = Batch::from_samples(samples, &self.device)?;
        let out = self.model.forward_t(&batch.inputs, None, true)?;
        let loss = gameformer_loss(&out, &batch.targets)?;
        let total = scalar(&loss.total)?;
        if !total.is_finite() {
            return Err(FitError::NonFinite(self.state.global_step));
        }
        let grads = loss.total.backward()?;
        let grad_norm = self.opt.grad_norm(&grads)?;
        let lr = self.schedule.lr(self.state.global_step, self.state.total_steps);
        self.opt.step(&grads, lr, clip_factor(grad_norm, self.state.config.grad_clip))?;
        self.state.global_step += 1;
        self.state.lr = lr;
        Ok(StepStats { loss: total, level_k: scalar(&loss.level_k)?, planning: scalar(&loss.planning)?, grad_norm, lr })
    }

    /// Loss terms and plan errors over `blobs` (dropout off), means over samples.
    pub fn evaluate(&self, blobs: &[Vec<u8>]) -> Result<ValMetrics, FitError> {
        let _span = tracing::info_span!("validate", samples = blobs.len()).entered();
        let mut m = ValMetrics::default();
        for chunk in blobs.chunks(self.state.config.val_batch) {
            let samples = chunk.iter().map(|b| decode_sample(b)).collect::<Result<Vec<_>, _>>()?;
            let batch = Batch::from_samples(&samples, &self.device)?;
            let out = self.model.forward_t(&batch.inputs, None, false)?;
            let loss = gameformer_loss(&out, &batch.targets)?;
            let (ade, fde) = plan_displacement_errors(&out.plan, &batch.targets)?;
            let w = samples.len() as f64;
            m.loss += w * scalar(&loss.total)?;
            m.level_k += w * scalar(&loss.level_k)?;
            m.planning += w * scalar(&loss.planning)?;
            m.per_level.resize(loss.per_level.len(), 0.0);
            for (acc, l) in m.per_level.iter_mut().zip(&loss.per_level) {
                *acc += w * scalar(l)?;
            }
            m.plan_ade += w * ade as f64;
            m.plan_fde += w * fde as f64;
            m.samples += samples.len();
        }
        if m.samples > 0 {
            let n = m.samples as f64;
            for v in [&mut m.loss, &mut m.level_k, &mut m.planning, &mut m.plan_ade, &mut m.plan_fde] {
                *v /= n;
            }
            m.per_level.iter_mut().for_each(|v| *v /= n);
        }
        Ok(m)
    }

    /// Writes `root/name/` atomically: weights, optimizer moments (when `with_optimizer`),
    /// state and network configuration.
    pub fn save(&self, root: &Path, name: &str, with_optimizer: bool) -> Result<PathBuf, FitError> {
        let _span = tracing::debug_span!("save_checkpoint", name).entered();
        let dst = root.join(name);
        let tmp = root.join(format!("{name}.tmp"));
        if tmp.exists() {
            std::fs::remove_dir_all(&tmp).map_err(io_err(&tmp))?;
        }
        std::fs::create_dir_all(&tmp).map_err(io_err(&tmp))?;
        self.vars.save(tmp.join("model.safetensors"))?;
        if with_optimizer {
            self.opt.save(&tmp.join("optimizer.safetensors"))?;
        }
        write_json(&tmp.join("gameformer.json"), &self.state.model)?;
        write_json(&tmp.join("state.json"), &self.state)?;
        swap_in(&tmp, &dst)?;
        Ok(dst)
    }

    /// Runs the remaining epochs over `train` (compressed sample blobs), validating on `val`
    /// at every epoch end, checkpointing into `root`, logging to `root/train_log.jsonl`.
    /// `stop_at_step` ends the call early (with a checkpoint) once that many updates are done;
    /// a later call or `--resume` continues the same run. `on_step` sees every update.
    pub fn run(
        &mut self,
        root: &Path,
        train: &[Vec<u8>],
        val: &[Vec<u8>],
        stop_at_step: Option<u64>,
        on_step: &mut dyn FnMut(&TrainState, &StepStats, f64),
    ) -> Result<(), FitError> {
        if train.len() != self.state.train_samples {
            return Err(FitError::DataChanged { found: self.state.train_samples, expected: train.len() });
        }
        std::fs::create_dir_all(root).map_err(io_err(root))?;
        let log_path = root.join("train_log.jsonl");
        let mut log =
            std::fs::OpenOptions::new().create(true).append(true).open(&log_path).map_err(io_err(&log_path))?;
        let val = match self.state.config.max_val_samples {
            Some(n) => &val[..n.min(val.len())],
            None => val,
        };
        let batch = self.state.config.batch;
        let (mut acc_loss, mut acc_plan, mut acc_time, mut acc_n) = (0.0, 0.0, 0.0, 0u64);
        while self.state.epoch < self.state.config.epochs {
            let order = epoch_order(train.len(), self.state.config.seed, self.state.epoch);
            while self.state.batch_in_epoch < self.state.steps_per_epoch {
                let started = Instant::now();
                let lo = self.state.batch_in_epoch * batch;
                let idx = &order[lo..(lo + batch).min(order.len())];
                let samples = idx.iter().map(|&i| decode_sample(&train[i])).collect::<Result<Vec<_>, _>>()?;
                let stats = self.train_step(&samples)?;
                self.state.batch_in_epoch += 1;
                let step_s = started.elapsed().as_secs_f64();
                on_step(&self.state, &stats, step_s);
                (acc_loss, acc_plan, acc_time, acc_n) =
                    (acc_loss + stats.loss, acc_plan + stats.planning, acc_time + step_s, acc_n + 1);
                let step = self.state.global_step;
                if step.is_multiple_of(self.state.config.log_every.max(1)) {
                    let n = acc_n as f64;
                    let record = serde_json::json!({
                        "kind": "train", "step": step, "epoch": self.state.epoch, "lr": stats.lr,
                        "loss": stats.loss, "level_k": stats.level_k, "planning": stats.planning,
                        "grad_norm": stats.grad_norm, "mean_loss": acc_loss / n, "mean_planning": acc_plan / n,
                        "step_s": acc_time / n, "batch": samples.len(),
                    });
                    writeln!(log, "{record}").map_err(io_err(&log_path))?;
                    tracing::info!(
                        step,
                        total = self.state.total_steps,
                        epoch = self.state.epoch,
                        loss = format!("{:.4}", acc_loss / n),
                        planning = format!("{:.4}", acc_plan / n),
                        lr = stats.lr,
                        step_s = format!("{:.3}", acc_time / n),
                        "train"
                    );
                    (acc_loss, acc_plan, acc_time, acc_n) = (0.0, 0.0, 0.0, 0);
                }
                if step.is_multiple_of(self.state.config.checkpoint_every.max(1)) {
                    self.save(root, "latest", true)?;
                }
                if stop_at_step.is_some_and(|s| step >= s) {
                    self.save(root, "latest", true)?;
                    return Ok(());
                }
            }
            let metrics = self.evaluate(val)?;
            let epoch = self.state.epoch;
            self.state.epoch += 1;
            self.state.batch_in_epoch = 0;
            let improved = metrics.samples > 0 && self.state.best_val_loss.is_none_or(|b| metrics.loss < b);
            if improved {
                self.state.best_val_loss = Some(metrics.loss);
                self.state.best_epoch = Some(epoch);
            }
            self.state.last_val = Some(metrics.clone());
            let record = serde_json::json!({
                "kind": "val", "epoch": epoch, "step": self.state.global_step, "metrics": metrics, "best": improved,
            });
            writeln!(log, "{record}").map_err(io_err(&log_path))?;
            tracing::info!(
                epoch,
                loss = format!("{:.4}", metrics.loss),
                planning = format!("{:.4}", metrics.planning),
                ade = format!("{:.3}", metrics.plan_ade),
                fde = format!("{:.3}", metrics.plan_fde),
                best = improved,
                "validation"
            );
            self.save(root, "latest", true)?;
            if improved {
                self.save(root, "best", false)?;
            }
        }
        Ok(())
    }
}
