//! Stage A of the LLM side: Planning-QA alignment (paper §3.3, fact sheet §9).
//!
//! Each step takes one Planning-QA pair ([`crate::qa`]) and rebuilds its scene. The trainable
//! map encoder and map adapter turn the scene into map tokens, spliced after the daemon's
//! prompt prefix exactly as the feature pipeline splices them. The next-token loss covers the
//! answer tokens only ([`LoraLlama::answer_loss`]).
//!
//! - **Trained:** the LoRA factors of the LLM, the map encoder and the map adapter, with AdamW.
//! - **Not yet:** the feature adapter and the alignment heads, so the five Alignment Assistance
//!   losses are not part of this stage yet.
//! - **Sampling:** the families in turn, so the skewed scene-grounded families are not drowned
//!   by the six conversions. A pair is drawn at random within its family (seeded).
//!
//! A run directory holds `latest/` with `lora.safetensors`, `adapters.safetensors` (in the
//! feature pipeline's checkpoint format), `optimizer.safetensors` and `state.json`, plus
//! `train_log.jsonl`, one line per step. `--resume` continues from `latest/`.

use crate::optim::{AdamW, AdamWParams};
use crate::qa::{QaFamily, QaPair};
use asyncdriver_model::gameformer::SceneInputs;
use asyncdriver_model::llm::lora::{LoraConfig, LoraLlama};
use asyncdriver_model::llm::{GgufWeights, LlamaConfig, LlmTokenizer, TensorName, WeightSource};
use asyncdriver_model::multimodal::scene_tokens::SceneTokenizer;
use asyncdriver_model::multimodal::{AdapterWeights, FeatureConfig, PromptBuilder};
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
    #[error("model: {0}")]
    Llm(#[from] asyncdriver_model::llm::LlmError),
    #[error("feature pipeline parts: {0}")]
    Feature(#[from] asyncdriver_model::multimodal::FeatureError),
    #[error("tensor: {0}")]
    Candle(#[from] candle_core::Error),
    #[error("{path}: {source}")]
    Io { path: String, source: std::io::Error },
    #[error("state file: {0}")]
    State(#[from] serde_json::Error),
    #[error("scene of a pair: {0}")]
    Scene(String),
    #[error("no pairs to train on")]
    NoPairs,
}

pub type Result<T, E = AlignError> = std::result::Result<T, E>;

/// The knobs of a run (stored in `state.json`; a resumed run keeps them).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AlignSpec {
    /// Updates in total.
    pub steps: u64,
    /// AdamW learning rate (the reference's Planning-QA stage uses 1e-4).
    pub lr: f64,
    pub weight_decay: f64,
    /// Gradient-norm clip.
    pub max_grad_norm: f64,
    pub checkpoint_every: u64,
    /// Seed of the pair sampling, the fresh adapters and the LoRA factors.
    pub seed: u64,
    /// Map tokens spliced after `<map>` (the daemon's setting).
    pub map_tokens: usize,
    pub lora_rank: usize,
    pub lora_alpha: f64,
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
        }
    }
}

/// `state.json`: where a run is.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AlignState {
    pub spec: AlignSpec,
    /// Updates done.
    pub step: u64,
    /// Exponential moving average of the loss (factor 0.98).
    pub loss_ema: Option<f64>,
}

/// One logged step.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct StepLog {
    pub step: u64,
    pub family: QaFamily,
    pub loss: f64,
    pub grad_norm: f64,
    pub answer_tokens: usize,
    pub map_tokens: usize,
    pub seconds: f64,
}

/// The trainable chain and its optimizer.
pub struct Aligner {
    lora: LoraLlama,
    adapters: AdapterWeights,
    scene: SceneTokenizer,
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
    /// Fresh adapters and LoRA factors over the GGUF model at `model_path`.
    pub fn new(model_path: &Path, spec: AlignSpec) -> Result<Self> {
        let device = Device::Cpu;
        let mut source = GgufWeights::open(model_path, &device)?;
        let vocab = source.stored_shape(TensorName::TokenEmbedding)?[0];
        let config = LlamaConfig::from_gguf_metadata(source.metadata(), vocab)?;
        let lora_cfg = LoraConfig { rank: spec.lora_rank, alpha: spec.lora_alpha, seed: spec.seed };
        let lora = LoraLlama::from_source(&mut source, config, lora_cfg, &device)?;
        let d = lora.config().hidden_size;
        let features = FeatureConfig { map_tokens: spec.map_tokens, ..FeatureConfig::default() };
        features.validate()?;
        let adapters = AdapterWeights::fresh(spec.seed, &features.map_encoder(), d, &device)?;
        // The scene modules over the variables themselves (not detached): gradients reach them.
        let vb = VarBuilder::from_varmap(adapters.vars(), DType::F32, &device);
        let scene = SceneTokenizer::load(vb, &features.map_encoder(), d, spec.map_tokens)?;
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
            prompt,
            prefix_embeds,
            optimizer,
            state: AlignState { spec, step: 0, loss_ema: None },
            device,
        })
    }

    pub fn state(&self) -> &AlignState {
        &self.state
    }

    /// The context embeddings of a pair: the prompt prefix, then its scene's map tokens.
    fn context(&self, pair: &QaPair) -> Result<(Tensor, usize)> {
        let sc = pair.scenario().map_err(AlignError::Scene)?;
        let frame = pair.scene_frame(&sc);
        let inputs = SceneInputs::from_frame(&frame, &self.device).map_err(|e| AlignError::Scene(e.to_string()))?;
        let map = self.scene.encode(&inputs)?;
        let k = map.kept.len();
        Ok(match map.embeddings {
            Some(m) => (Tensor::cat(&[&self.prefix_embeds, &m], 1)?, k),
            None => (self.prefix_embeds.clone(), 0),
        })
    }

    /// The answer loss of one pair (no update).
    pub fn loss(&self, pair: &QaPair) -> Result<(Tensor, usize, usize)> {
        let (context, map_tokens) = self.context(pair)?;
        let (question, answer) = self.prompt.qa_ids(&pair.question, &pair.answer)?;
        Ok((self.lora.answer_loss(Some(&context), &question, &answer)?, answer.len(), map_tokens))
    }

    /// One AdamW update on one pair.
    pub fn step(&mut self, pair: &QaPair) -> Result<StepLog> {
        let started = std::time::Instant::now();
        let (loss, answer_tokens, map_tokens) = self.loss(pair)?;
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
    pub fn resume(model_path: &Path, dir: &Path) -> Result<Self> {
        let state_path = dir.join("state.json");
        let state: AlignState = serde_json::from_slice(&std::fs::read(&state_path).map_err(io(&state_path))?)?;
        let mut aligner = Self::new(model_path, state.spec.clone())?;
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

/// The pair of step `step` (0-based): the families present in turn, a seeded draw within one.
pub fn pair_for_step<'a>(
    by_family: &'a BTreeMap<QaFamily, Vec<&'a QaPair>>,
    seed: u64,
    step: u64,
) -> Option<&'a QaPair> {
    let families: Vec<&QaFamily> = by_family.keys().collect();
    if families.is_empty() {
        return None;
    }
    let family = families[(step % families.len() as u64) as usize];
    let list = &by_family[family];
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ step.wrapping_mul(0x9E37_79B9_7F4A_7C15));
    list.get(rng.random_range(0..list.len())).copied()
}

/// The training pairs grouped by family.
pub fn by_family(pairs: &[QaPair]) -> BTreeMap<QaFamily, Vec<&QaPair>> {
    let mut out: BTreeMap<QaFamily, Vec<&QaPair>> = BTreeMap::new();
    for p in pairs {
        out.entry(p.family).or_default().push(p);
    }
    out
}
