//! Stage A of the LLM side: Planning-QA alignment (paper §3.3, fact sheet §9).
//!
//! Each step takes one Planning-QA pair ([`crate::qa`]) and rebuilds its scene. The trainable
//! map encoder and map adapter turn the scene into map tokens, spliced after the daemon's
//! prompt prefix exactly as the feature pipeline splices them. The next-token loss covers the
//! answer tokens only ([`LoraLlama::answer_loss`]).
//!
//! - **The Alignment Assistance heads** (fact sheet §1.4) read the hidden state of the daemon's
//!   own feature prompt for the same scene: prefix, map tokens, and the navigation text the
//!   daemon composes there ([`crate::dataset::prompt_instruction`]), read out at its last token.
//!   Their five terms enter the loss at `alignment_weight` (default 0.5, the paper's weight in
//!   its fine-tuning stage) and the heads' own waypoint term at `waypoint_weight` (default 0:
//!   an 8 s plan in metres outweighs the answer loss tenfold untrained, and the plan is stage
//!   B's business). A scene with no lane under the car has no adjacent-lane label and leaves the
//!   heads out of that step.
//! - **Trained:** the LoRA factors of the LLM, the map encoder, the map adapter and the heads,
//!   with AdamW. The feature adapter gets no gradient here: stage B trains it.
//! - **Sampling:** the families in turn, so the skewed scene-grounded families are not drowned
//!   by the six conversions. Within a family an answer class is drawn with probability ∝ √count
//!   (a red light, 0.2 % of the `light` answers, comes up in 3 % of its steps; uniform classes
//!   would replay its handful of scenes), then a pair of that class (seeded).
//! - **Text-only ablation** (`text_only`): the same recipe with no map tokens spliced in, so the
//!   model sees the question alone; the QA table's lower bound for the scene-grounded families.
//!
//! A run directory holds `latest/` with `lora.safetensors`, `adapters.safetensors` (in the
//! feature pipeline's checkpoint format), `optimizer.safetensors` and `state.json`, plus
//! `train_log.jsonl`, one line per step. `--resume` continues from `latest/`.

use crate::labels::{RawAlignmentLabels, alignment_labels};
use crate::optim::{AdamW, AdamWParams};
use crate::qa::{QaFamily, QaPair};
use asyncdriver_model::gameformer::SceneInputs;
use asyncdriver_model::llm::lora::{LoraConfig, LoraLlama};
use asyncdriver_model::llm::{GgufWeights, LlmTokenizer};
use asyncdriver_model::multimodal::adapters::Readout;
use asyncdriver_model::multimodal::scene_tokens::SceneTokenizer;
use asyncdriver_model::multimodal::{AdapterWeights, FeatureConfig, MapEncoderWidth, PromptBuilder};
use asyncdriver_model::multimodal::{AlignmentHeads, AlignmentLabels};
use asyncdriver_sim::scenario::Scenario;
use asyncdriver_sim::state::VehicleParameters;
use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::Path;

/// Errors of the alignment stage.
#[derive(Debug, thiserror::Error)]
pub enum AlignError {
    /// Opening the GGUF model, building the LoRA model or tokenising failed.
    #[error("model: {0}")]
    Llm(#[from] asyncdriver_model::llm::LlmError),
    /// Building, validating or saving the adapters failed.
    #[error("feature pipeline parts: {0}")]
    Feature(#[from] asyncdriver_model::multimodal::FeatureError),
    /// A tensor operation, or loading a safetensors file, failed.
    #[error("tensor: {0}")]
    Candle(#[from] candle_core::Error),
    /// Reading or writing a run file failed.
    #[error("{path}: {source}")]
    Io {
        /// The file or directory.
        path: String,
        /// The I/O error.
        source: std::io::Error,
    },
    /// `state.json` could not be written or parsed.
    #[error("state file: {0}")]
    State(#[from] serde_json::Error),
    /// A pair's scenario could not be regenerated or encoded, or a stored or seeding checkpoint
    /// does not fit the adapters.
    #[error("scene of a pair: {0}")]
    Scene(String),
    /// No training pairs to sample from.
    #[error("no pairs to train on")]
    NoPairs,
}

/// Result of the alignment stage, [`AlignError`] by default.
pub type Result<T, E = AlignError> = std::result::Result<T, E>;

/// The knobs of a run (stored in `state.json`; a resumed run keeps them).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AlignSpec {
    /// Updates in total.
    pub steps: u64,
    /// AdamW learning rate (the reference's Planning-QA stage uses 1e-4).
    pub lr: f64,
    /// AdamW decoupled weight decay (default 0).
    pub weight_decay: f64,
    /// Gradient-norm clip.
    pub max_grad_norm: f64,
    /// Steps between two writes of `latest/` (and validation-probe losses).
    pub checkpoint_every: u64,
    /// Seed of the pair sampling, the fresh adapters and the LoRA factors.
    pub seed: u64,
    /// Map tokens spliced after `<map>` (the daemon's setting).
    pub map_tokens: usize,
    /// Rank of the LoRA factors.
    pub lora_rank: usize,
    /// LoRA scaling numerator: the low-rank update is scaled by `lora_alpha / lora_rank`.
    pub lora_alpha: f64,
    /// Weight of the five alignment terms.
    #[serde(default = "default_alignment_weight")]
    pub alignment_weight: f64,
    /// Weight of the heads' waypoint term.
    #[serde(default)]
    pub waypoint_weight: f64,
    /// No map tokens: the prompt's `<map></map>` stays empty (the text-only ablation).
    #[serde(default)]
    pub text_only: bool,
    /// Fusion layers and width of the LLM's scene encoder.
    #[serde(default = "default_map_encoder_layers")]
    pub map_encoder_layers: usize,
    /// Width preset of the scene encoder (its `d`); seeding from a GameFormer checkpoint needs
    /// the matching preset.
    #[serde(default)]
    pub map_encoder_width: MapEncoderWidth,
    /// A GameFormer checkpoint directory whose `encoder.*` weights seed the scene encoder (the
    /// reference initialises its map encoder from the pretrained GameFormer); `None`: seeded
    /// random values.
    #[serde(default)]
    pub map_encoder_from: Option<std::path::PathBuf>,
    /// Turns each scene-grounded family takes in one round of the families (1: every family
    /// once). The scene families are the ones the map tokens must answer; the conversions are
    /// learned from the question alone and need fewer steps.
    #[serde(default = "default_scene_repeat")]
    pub scene_repeat: u64,
}

fn default_scene_repeat() -> u64 {
    1
}

fn default_map_encoder_layers() -> usize {
    FeatureConfig::default().map_encoder_layers
}

impl AlignSpec {
    /// The feature pipeline's configuration this run's checkpoint is for (map tokens and the
    /// scene encoder's shape; the other knobs at their defaults).
    pub fn feature_config(&self) -> FeatureConfig {
        FeatureConfig {
            map_tokens: self.map_tokens,
            map_encoder_layers: self.map_encoder_layers,
            map_encoder_width: self.map_encoder_width,
            ..FeatureConfig::default()
        }
    }
}

fn default_alignment_weight() -> f64 {
    0.5
}

impl Default for AlignSpec {
    fn default() -> Self {
        let lora = LoraConfig::default();
        Self {
            steps: 2_000,
            lr: 1e-4,
            weight_decay: 0.0,
            max_grad_norm: 1.0,
            checkpoint_every: 100,
            seed: 7,
            map_tokens: FeatureConfig::default().map_tokens,
            lora_rank: lora.rank,
            lora_alpha: lora.alpha,
            alignment_weight: default_alignment_weight(),
            waypoint_weight: 0.0,
            text_only: false,
            map_encoder_layers: default_map_encoder_layers(),
            map_encoder_width: MapEncoderWidth::Paper,
            map_encoder_from: None,
            scene_repeat: default_scene_repeat(),
        }
    }
}

/// `state.json`: where a run is.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AlignState {
    /// The run's knobs.
    pub spec: AlignSpec,
    /// Updates done.
    pub step: u64,
    /// Exponential moving average of the loss (factor 0.98).
    pub loss_ema: Option<f64>,
    /// Where a resumed run changed its sampling: from `step` on, `scene_repeat` (the spec holds
    /// the current value; before the first entry the run sampled with 1).
    #[serde(default)]
    pub sampling_changes: Vec<SamplingChange>,
}

/// A change of the family schedule at a resume ([`AlignState::sampling_changes`]).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SamplingChange {
    /// First step (0-based) sampled with the new value.
    pub step: u64,
    /// The [`AlignSpec::scene_repeat`] in force from `step` on.
    pub scene_repeat: u64,
}

/// One logged step.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct StepLog {
    /// Updates done, this one included.
    pub step: u64,
    /// Family of the pair trained on.
    pub family: QaFamily,
    /// Total loss.
    pub loss: f64,
    /// The answer tokens' next-token loss.
    pub lm_loss: f64,
    /// The five alignment terms and the waypoint term (absent where the scene has no label).
    pub heads_loss: Option<f64>,
    /// Global L2 norm of the gradients before clipping.
    pub grad_norm: f64,
    /// Tokens of the answer the next-token loss covers.
    pub answer_tokens: usize,
    /// Map tokens spliced into the context (0 for text-only, or where the encoder kept none).
    pub map_tokens: usize,
    /// Wall time of the step (s).
    pub seconds: f64,
}

/// The trainable chain and its optimizer.
pub struct Aligner {
    lora: LoraLlama,
    adapters: AdapterWeights,
    scene: SceneTokenizer,
    readout: Readout,
    prompt: PromptBuilder,
    prefix_embeds: Tensor,
    optimizer: AdamW,
    state: AlignState,
    device: Device,
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> AlignError + '_ {
    move |source| AlignError::Io { path: path.display().to_string(), source }
}

impl Aligner {
    /// Fresh adapters and LoRA factors over the GGUF model at `model_path`, on `device` (CPU,
    /// or a CUDA device in a build with candle's CUDA backend; the frozen projections then run
    /// candle's matmul).
    pub fn new(model_path: &Path, spec: AlignSpec, device: &Device) -> Result<Self> {
        let device = device.clone();
        let mut source = GgufWeights::open(model_path, &device)?;
        let config = source.llama_config()?;
        let lora_cfg = LoraConfig { rank: spec.lora_rank, alpha: spec.lora_alpha, seed: spec.seed };
        let lora = LoraLlama::from_source(&mut source, config, lora_cfg, &device)?;
        let d = lora.config().hidden_size;
        let features = spec.feature_config();
        features.validate()?;
        let adapters = AdapterWeights::fresh(spec.seed, &features.map_encoder(), d, &device)?;
        if let Some(dir) = &spec.map_encoder_from {
            seed_map_encoder(&adapters, dir)?;
        }
        // The scene modules over the variables themselves (not detached): gradients reach them.
        let vb = VarBuilder::from_varmap(adapters.vars(), DType::F32, &device);
        let scene = SceneTokenizer::load(vb.clone(), &features.map_encoder(), d, spec.map_tokens)?;
        let readout = Readout::load(vb, d)?;
        let prompt = PromptBuilder::new(LlmTokenizer::from_gguf_file(model_path)?, features.max_instruction_bytes)?;
        let prefix_embeds = lora.embed_ids(prompt.prefix_ids())?;
        // One optimizer over the LoRA factors and the adapters' variables.
        let all = VarMap::new();
        {
            let mut data = all.data().lock().map_err(|_| candle_core::Error::Msg("VarMap lock poisoned".into()))?;
            for (name, var) in lora.named_vars() {
                data.insert(name, var);
            }
            let adapter_vars =
                adapters.vars().data().lock().map_err(|_| candle_core::Error::Msg("VarMap lock poisoned".into()))?;
            for (name, var) in adapter_vars.iter() {
                data.insert(format!("adapters.{name}"), var.clone());
            }
        }
        let params = AdamWParams { weight_decay: spec.weight_decay, ..AdamWParams::default() };
        let optimizer = AdamW::new(&all, params)?;
        Ok(Self {
            lora,
            adapters,
            scene,
            readout,
            prompt,
            prefix_embeds,
            optimizer,
            state: AlignState { spec, step: 0, loss_ema: None, sampling_changes: Vec::new() },
            device,
        })
    }

    /// Changes the scene families' turns from the next step on (a resumed run's new schedule),
    /// recorded in [`AlignState::sampling_changes`].
    pub fn set_scene_repeat(&mut self, scene_repeat: u64) {
        let scene_repeat = scene_repeat.max(1);
        if scene_repeat != self.state.spec.scene_repeat {
            self.state.spec.scene_repeat = scene_repeat;
            self.state.sampling_changes.push(SamplingChange { step: self.state.step, scene_repeat });
        }
    }

    /// Where the run is: its spec, step count and loss average.
    pub fn state(&self) -> &AlignState {
        &self.state
    }

    /// The context embeddings of a scene: the prompt prefix, then its map tokens.
    fn context(&self, frame: &asyncdriver_protocol::SceneFrame) -> Result<(Tensor, usize)> {
        if self.state.spec.text_only {
            return Ok((self.prefix_embeds.clone(), 0));
        }
        let inputs = SceneInputs::from_frame(frame, &self.device).map_err(|e| AlignError::Scene(e.to_string()))?;
        let map = self.scene.encode(&inputs)?;
        let k = map.kept.len();
        Ok(match map.embeddings {
            Some(m) => (Tensor::cat(&[&self.prefix_embeds, &m], 1)?, k),
            None => (self.prefix_embeds.clone(), 0),
        })
    }

    /// The answer loss of one pair (no update): `(loss, answer tokens, map tokens)`.
    pub fn loss(&self, pair: &QaPair) -> Result<(Tensor, usize, usize)> {
        let sc = pair.scenario().map_err(AlignError::Scene)?;
        let frame = pair.scene_frame(&sc);
        let (context, map_tokens) = self.context(&frame)?;
        let (loss, answer_tokens) = self.answer_loss(pair, &context)?;
        Ok((loss, answer_tokens, map_tokens))
    }

    /// The answer loss of `pair` after `context`, and its answer's token count.
    fn answer_loss(&self, pair: &QaPair, context: &Tensor) -> Result<(Tensor, usize)> {
        let (question, answer) = self.prompt.qa_ids(&pair.question, &pair.answer)?;
        Ok((self.lora.answer_loss(Some(context), &question, &answer)?, answer.len()))
    }

    /// The heads' loss on the daemon's feature prompt for the pair's scene, or `None` where the
    /// scene has no adjacent-lane label.
    fn heads_loss(
        &self,
        pair: &QaPair,
        sc: &Scenario,
        frame: &asyncdriver_protocol::SceneFrame,
        context: &Tensor,
    ) -> Result<Option<Tensor>> {
        let step = pair.log_step as usize;
        let raw = alignment_labels(sc, step, &VehicleParameters::PACIFICA);
        let Some(labels) = label_tensors(&raw, sc, step, &self.device)? else { return Ok(None) };
        let refused = crate::dataset::refusal_times(sc, &asyncdriver_sim::observation::ObservationConfig::training());
        let text = crate::dataset::prompt_instruction(frame, &sc.commands, &refused, sc.ego[step].time_s);
        let suffix = self.lora.embed_ids(&self.prompt.suffix_ids(&text)?)?;
        let embeds = Tensor::cat(&[context, &suffix], 1)?;
        let t = embeds.dim(1)?;
        let hidden = self.lora.forward_hidden(&embeds)?.narrow(1, t - 1, 1)?.squeeze(1)?;
        let out = self.readout.heads.forward_t(&hidden, true)?;
        let losses = AlignmentHeads::loss(&out, &labels)?;
        let spec = &self.state.spec;
        Ok(Some(((losses.alignment * spec.alignment_weight)? + (losses.waypoints * spec.waypoint_weight)?)?))
    }

    /// One AdamW update on one pair: its answer loss plus the heads' loss on its scene.
    pub fn step(&mut self, pair: &QaPair) -> Result<StepLog> {
        let started = std::time::Instant::now();
        let sc = pair.scenario().map_err(AlignError::Scene)?;
        let frame = pair.scene_frame(&sc);
        let (context, map_tokens) = self.context(&frame)?;
        let (lm, answer_tokens) = self.answer_loss(pair, &context)?;
        let heads = self.heads_loss(pair, &sc, &frame, &context)?;
        let loss = match &heads {
            Some(h) => (&lm + h)?,
            None => lm.clone(),
        };
        let grads = loss.backward()?;
        let grad_norm = self.optimizer.grad_norm(&grads)?;
        let scale = crate::optim::clip_factor(grad_norm, self.state.spec.max_grad_norm);
        self.optimizer.step(&grads, self.state.spec.lr, scale)?;
        let value = f64::from(loss.to_scalar::<f32>()?);
        self.state.step += 1;
        self.state.loss_ema = Some(self.state.loss_ema.map_or(value, |e| 0.98 * e + 0.02 * value));
        Ok(StepLog {
            step: self.state.step,
            family: pair.family,
            loss: value,
            lm_loss: f64::from(lm.to_scalar::<f32>()?),
            heads_loss: heads.map(|h| h.to_scalar::<f32>().map(f64::from)).transpose()?,
            grad_norm,
            answer_tokens,
            map_tokens,
            seconds: started.elapsed().as_secs_f64(),
        })
    }

    /// Writes `dir/{lora,adapters,optimizer}.safetensors` and `dir/state.json`.
    pub fn save(&self, dir: &Path) -> Result<()> {
        std::fs::create_dir_all(dir).map_err(io(dir))?;
        self.lora.save_adapters(&dir.join("lora.safetensors"))?;
        self.adapters.save(&dir.join("adapters.safetensors"))?;
        self.optimizer.save(&dir.join("optimizer.safetensors"))?;
        let state = dir.join("state.json");
        std::fs::write(&state, serde_json::to_vec_pretty(&self.state)?).map_err(io(&state))?;
        Ok(())
    }

    /// A run continued from a directory written by [`Self::save`] (its stored spec wins).
    pub fn resume(model_path: &Path, dir: &Path, device: &Device) -> Result<Self> {
        let state_path = dir.join("state.json");
        let state: AlignState = serde_json::from_slice(&std::fs::read(&state_path).map_err(io(&state_path))?)?;
        // The stored adapters replace the scene encoder's seed, so the seed's directory is not
        // needed (it may have moved since).
        let spec = AlignSpec { map_encoder_from: None, ..state.spec.clone() };
        let mut aligner = Self::new(model_path, spec, device)?;
        aligner.lora.load_adapters(&dir.join("lora.safetensors"))?;
        let stored = candle_core::safetensors::load(dir.join("adapters.safetensors"), &aligner.device)?;
        let vars = aligner
            .adapters
            .vars()
            .data()
            .lock()
            .map_err(|_| candle_core::Error::Msg("VarMap lock poisoned".into()))?
            .clone();
        for (name, var) in vars {
            let t = stored.get(&name).ok_or_else(|| AlignError::Scene(format!("{} lacks {name}", dir.display())))?;
            var.set(t)?;
        }
        aligner.optimizer.load(&dir.join("optimizer.safetensors"), state.step, &aligner.device)?;
        aligner.state = state;
        Ok(aligner)
    }
}

/// Training pairs by family, and within a family by answer class ([`QaPair::answer_class`]).
pub type ClassGroups<'a> = BTreeMap<QaFamily, Vec<Vec<&'a QaPair>>>;

/// Sets every `map_encoder.*` variable of `adapters` from the `encoder.*` tensor of the same
/// name in `dir/model.safetensors` (a GameFormer checkpoint whose encoder has the same shape).
fn seed_map_encoder(adapters: &AdapterWeights, dir: &Path) -> Result<()> {
    let path = dir.join("model.safetensors");
    let stored = candle_core::safetensors::load(&path, &Device::Cpu)?;
    let key_of = |name: &str| name.strip_prefix("map_encoder.").map(|rest| format!("encoder.{rest}"));
    let (seeded, _) =
        crate::init::set_vars_from(adapters.vars(), &stored, &path.display().to_string(), key_of, |_| false)?;
    let in_file = stored.keys().filter(|k| k.starts_with("encoder.")).count();
    if seeded == 0 || seeded != in_file {
        return Err(AlignError::Scene(format!(
            "{} has {in_file} encoder tensors, the scene encoder {seeded}: not the same encoder",
            path.display()
        )));
    }
    tracing::info!(path = %path.display(), tensors = seeded, "scene encoder seeded from a GameFormer checkpoint");
    Ok(())
}

/// The pair of step `step` (0-based): the families present in turn, each scene-grounded one
/// taking `scene_repeat` turns per round; within one, a class drawn with probability ∝ √(its
/// pairs), then a pair of it (seeded by `seed` and `step`).
pub fn pair_for_step<'a>(groups: &ClassGroups<'a>, seed: u64, step: u64, scene_repeat: u64) -> Option<&'a QaPair> {
    let families: Vec<&QaFamily> = groups
        .keys()
        .flat_map(|f| {
            let turns = if f.is_scene_grounded() { scene_repeat.max(1) } else { 1 };
            std::iter::repeat_n(f, turns as usize)
        })
        .collect();
    if families.is_empty() {
        return None;
    }
    let family = families[(step % families.len() as u64) as usize];
    let classes = &groups[family];
    let weights: Vec<f64> = classes.iter().map(|c| (c.len() as f64).sqrt()).collect();
    let total: f64 = weights.iter().sum();
    if total <= 0.0 {
        return None;
    }
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ step.wrapping_mul(0x9E37_79B9_7F4A_7C15));
    let mut draw = rng.random::<f64>() * total;
    let mut class = &classes[classes.len() - 1];
    for (c, w) in classes.iter().zip(&weights) {
        if draw < *w {
            class = c;
            break;
        }
        draw -= w;
    }
    class.get(rng.random_range(0..class.len().max(1))).copied()
}

/// The training pairs grouped by family.
pub fn by_family(pairs: &[QaPair]) -> BTreeMap<QaFamily, Vec<&QaPair>> {
    let mut out: BTreeMap<QaFamily, Vec<&QaPair>> = BTreeMap::new();
    for p in pairs {
        out.entry(p.family).or_default().push(p);
    }
    out
}

/// The training pairs grouped by family and answer class (classes in name order).
pub fn by_class(pairs: &[QaPair]) -> ClassGroups<'_> {
    let mut nested: BTreeMap<QaFamily, BTreeMap<String, Vec<&QaPair>>> = BTreeMap::new();
    for p in pairs {
        nested.entry(p.family).or_default().entry(p.answer_class()).or_default().push(p);
    }
    nested.into_iter().map(|(f, classes)| (f, classes.into_values().collect())).collect()
}

/// The heads' targets as tensors (batch 1): one-hot classes, the expert's 8 s future in the
/// current ego frame; `None` without an adjacent-lane label.
fn label_tensors(
    raw: &RawAlignmentLabels,
    sc: &Scenario,
    step: usize,
    device: &Device,
) -> Result<Option<AlignmentLabels>> {
    let Some([left, right]) = raw.adjacent_lanes else { return Ok(None) };
    let one_hot = |k: u8, n: usize| -> Result<Tensor> {
        let v: Vec<f32> = (0..n).map(|i| if i == k as usize { 1.0 } else { 0.0 }).collect();
        Ok(Tensor::from_vec(v, (1, n), device)?)
    };
    let flag = |b: bool| if b { 1.0f32 } else { 0.0 };
    let anchor = sc.ego[step].rear_axle;
    let last = sc.ego.len() - 1;
    let future: Vec<f32> = (1..=crate::dataset::FUTURE_STEPS)
        .flat_map(|k| {
            let p = anchor.to_local(&sc.ego[(step + k).min(last)].rear_axle);
            [p.x as f32, p.y as f32]
        })
        .collect();
    Ok(Some(AlignmentLabels {
        ego_motion: Tensor::from_vec(raw.ego_motion.to_vec(), (1, 4), device)?,
        adjacent_lanes: Tensor::from_vec(vec![flag(left), flag(right)], (1, 2), device)?,
        acceleration: one_hot(raw.acceleration, 3)?,
        lane_change: Tensor::from_vec(vec![flag(raw.lane_change)], (1, 1), device)?,
        traffic_light: one_hot(raw.traffic_light, 4)?,
        ego_future: Tensor::from_vec(future, (1, crate::dataset::FUTURE_STEPS, 2), device)?,
    }))
}

#[cfg(test)]
mod tests {
    use super::*;
    use asyncdriver_model::gameformer::{GameFormer, GameFormerConfig};

    /// A GameFormer checkpoint directory with `encoder_layers` layers of the cpu-small width.
    fn planner_dir(dir: &Path, encoder_layers: usize) -> std::path::PathBuf {
        let cfg = GameFormerConfig { encoder_layers, ..GameFormerConfig::cpu_small() };
        let vars = VarMap::new();
        GameFormer::load(VarBuilder::from_varmap(&vars, DType::F32, &Device::Cpu), &cfg).unwrap();
        let out = dir.join(format!("planner-{encoder_layers}"));
        std::fs::create_dir_all(&out).unwrap();
        vars.save(out.join("model.safetensors")).unwrap();
        out
    }

    #[test]
    fn the_scene_encoder_is_seeded_from_a_planner_encoder_of_the_same_shape_only() {
        let dir = tempfile::tempdir().unwrap();
        let features = FeatureConfig {
            map_encoder_width: MapEncoderWidth::CpuSmall,
            map_encoder_layers: 2,
            ..FeatureConfig::default()
        };
        let adapters = AdapterWeights::fresh(1, &features.map_encoder(), 16, &Device::Cpu).unwrap();
        let two = planner_dir(dir.path(), 2);
        seed_map_encoder(&adapters, &two).unwrap();
        let stored = candle_core::safetensors::load(two.join("model.safetensors"), &Device::Cpu).unwrap();
        let vars = adapters.vars().data().lock().unwrap().clone();
        let mut compared = 0;
        for (name, var) in &vars {
            if let Some(rest) = name.strip_prefix("map_encoder.") {
                let diff = (var.as_tensor() - &stored[&format!("encoder.{rest}")]).unwrap().abs().unwrap();
                assert_eq!(diff.max_all().unwrap().to_scalar::<f32>().unwrap(), 0.0, "{name}");
                compared += 1;
            }
        }
        assert!(compared > 10, "{compared}");
        assert!(vars.keys().any(|k| k.starts_with("map_adapter.")), "the map adapter stays fresh");
        // One layer more or fewer in the file, or another width: refused.
        for bad in [planner_dir(dir.path(), 1), planner_dir(dir.path(), 3)] {
            let err = seed_map_encoder(&adapters, &bad).unwrap_err().to_string();
            assert!(err.contains("encoder"), "{err}");
        }
        let paper = AdapterWeights::fresh(1, &FeatureConfig::default().map_encoder(), 16, &Device::Cpu).unwrap();
        let err = seed_map_encoder(&paper, &two).unwrap_err().to_string();
        assert!(err.contains("shape") || err.contains("has no"), "{err}");
        assert_eq!(MapEncoderWidth::matching(&GameFormerConfig::cpu_default()), Some(MapEncoderWidth::CpuDefault));
        assert_eq!(MapEncoderWidth::matching(&GameFormerConfig::tiny()), None);
    }

    fn qa(family: QaFamily, answer: &str, seed: u64) -> QaPair {
        QaPair {
            scenario_type: asyncdriver_sim::scenario::ScenarioType::ChangingLane,
            seed,
            commands: vec![],
            edits: vec![],
            log_step: 20,
            part: crate::qa::QaPart::Train,
            family,
            question: String::new(),
            answer: answer.into(),
            numbers: vec![],
        }
    }

    #[test]
    fn scene_families_take_scene_repeat_turns_and_classes_are_drawn_by_root_count() {
        // One conversion family with one class, one scene family with 1 "yes" and 99 "no".
        let mut pairs = vec![qa(QaFamily::ControlInstruction, "keep", 0)];
        pairs.push(qa(QaFamily::LaneLeft, "yes", 1));
        pairs.extend((0..99).map(|i| qa(QaFamily::LaneLeft, "no", 10 + i)));
        let groups = by_class(&pairs);
        let count = |repeat: u64| {
            let mut n: BTreeMap<(QaFamily, String), usize> = BTreeMap::new();
            for step in 0..3000 {
                let p = pair_for_step(&groups, 7, step, repeat).unwrap();
                *n.entry((p.family, p.answer.clone())).or_default() += 1;
            }
            n
        };
        let once = count(1);
        assert_eq!(once[&(QaFamily::ControlInstruction, "keep".to_string())], 1500);
        let thrice = count(3);
        assert_eq!(thrice[&(QaFamily::ControlInstruction, "keep".to_string())], 750);
        let lane = |n: &BTreeMap<(QaFamily, String), usize>, a: &str| n[&(QaFamily::LaneLeft, a.to_string())] as f64;
        assert_eq!(lane(&thrice, "yes") + lane(&thrice, "no"), 2250.0);
        // √1 : √99 = 1 : 9.95, so "yes" is about 9 % of the family's turns.
        let share = lane(&thrice, "yes") / 2250.0;
        assert!((0.06..0.13).contains(&share), "{share}");
        // The schedule is a function of (seed, step, repeat) only.
        assert_eq!(count(3), thrice);
    }
}
