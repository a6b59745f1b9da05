//! [`FeaturePipeline`]: scene + instruction → the 256-d instruction feature (paper §4.1).
//!
//! `compute` = validate the frame → tokenize the suffix → encode the scene into map
//! embeddings → run `[map embeddings | suffix text]` after the cached prefix → Feature Adapter
//! and Alignment heads on the post-norm hidden state of the last position (`<|im_end|>`).

use std::path::Path;
use std::time::{Duration, Instant};

use asyncdriver_protocol::dims::FEATURE_DIM;
use asyncdriver_protocol::{AlignmentTelemetry, SceneFrame};
use candle_core::{Device, IndexOp, Tensor};

use super::adapters::Readout;
use super::checkpoint::AdapterWeights;
use super::config::FeatureConfig;
use super::error::{FeatureError, Result};
use super::fingerprint::{Fnv64, ModelFingerprint, hash_llm_file, stem};
use super::prompt::PromptBuilder;
use super::scene_tokens::SceneTokenizer;
use crate::gameformer::SceneInputs;
use crate::llm::lora::merge_adapters;
use crate::llm::{GgufWeights, LlamaModel, LlmError, LlmTokenizer, PrefixCache, WeightMode};

/// Token counts of one prompt.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct TokenCounts {
    /// Cached prefix (text up to `<map>`).
    pub prefix: usize,
    /// Map embeddings spliced after `<map>`.
    pub map: usize,
    /// Text tokens after the map (`</map>` … `<|im_end|>`).
    pub suffix_text: usize,
}

impl TokenCounts {
    /// Positions of the whole prompt.
    pub fn total(&self) -> usize {
        self.prefix + self.map + self.suffix_text
    }

    /// Positions computed per refresh when the prefix is reused.
    pub fn per_refresh(&self) -> usize {
        self.map + self.suffix_text
    }
}

/// Wall time of each stage of one `compute`.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct StageTimings {
    /// Tokenizing the instruction suffix (the instruction check included).
    pub tokenize: Duration,
    /// The LLM-side scene encoder and Map Adapter: scene frame → map token embeddings.
    pub scene_encode: Duration,
    /// The LLM forward (suffix after the cached prefix, or the whole prompt when uncached).
    pub prefill: Duration,
    /// Feature Adapter and Alignment heads on the read-out hidden state.
    pub adapters: Duration,
    /// The whole call, scene validation included.
    pub total: Duration,
}

/// Result of one `compute`.
#[derive(Debug, Clone)]
pub struct FeatureOutput {
    /// The Feature Adapter's output: the feature published to the planner.
    pub feature: [f32; FEATURE_DIM],
    /// The Alignment heads as protocol telemetry.
    pub alignment: AlignmentTelemetry,
    /// Post-norm hidden state of the read-out token, `(d_llm)`.
    pub last_hidden: Vec<f32>,
    /// Prompt positions per segment.
    pub tokens: TokenCounts,
    /// Wall time per stage.
    pub timings: StageTimings,
}

/// The LLM feature pipeline. Immutable once built: `compute` takes `&self` (the prefix cache is
/// cloned per call, which copies reference-counted tensor handles only).
#[derive(Debug, Clone)]
pub struct FeaturePipeline {
    config: FeatureConfig,
    llm: LlamaModel,
    prompt: PromptBuilder,
    scene: SceneTokenizer,
    readout: Readout,
    adapters: AdapterWeights,
    prefix: PrefixCache,
    fingerprint: ModelFingerprint,
}

impl FeaturePipeline {
    /// Loads the GGUF LLM at `model_path` and the adapter checkpoint at `checkpoint`.
    pub fn load(config: FeatureConfig, model_path: &Path, checkpoint: &Path) -> Result<Self> {
        config.validate()?;
        let (llm, tokenizer) = load_llm(&config, model_path)?;
        let adapters = AdapterWeights::load(checkpoint, &config.map_encoder(), llm.config().hidden_size, llm.device())?;
        Self::from_parts(config, llm, tokenizer, adapters, model_path)
    }

    /// Loads the GGUF LLM at `model_path` with the LoRA adapters of `lora` merged into its
    /// weights ([`crate::llm::lora::merge_adapters`]), and the adapter checkpoint at
    /// `checkpoint`: the aligned model of stage A, run by the inference kernels. The fingerprint
    /// covers the LoRA file too. A quantized weight mode is refused (the merged weights are
    /// dense).
    pub fn load_aligned(config: FeatureConfig, model_path: &Path, checkpoint: &Path, lora: &Path) -> Result<Self> {
        config.validate()?;
        let _span =
            tracing::info_span!("feature.load_aligned", path = %model_path.display(), lora = %lora.display()).entered();
        let mut source = GgufWeights::open(model_path, &Device::Cpu)?;
        let llm_config = source.llama_config()?;
        let mut merged = merge_adapters(&mut source, &llm_config, lora)?;
        let llm = LlamaModel::from_source(&mut merged, llm_config, WeightMode::from(config.weight_mode), &Device::Cpu)?;
        let tokenizer = LlmTokenizer::from_gguf_file(model_path)?;
        let adapters = AdapterWeights::load(checkpoint, &config.map_encoder(), llm.config().hidden_size, llm.device())?;
        Self::assemble(config, llm, tokenizer, adapters, model_path, Some(lora))
    }

    /// Loads the LLM and initialises the adapters, encoder and heads afresh from `seed`. The
    /// feature is then meaningless to a trained planner; this exists for training from scratch
    /// and for measurements, must be asked for explicitly, and logs a warning.
    pub fn with_fresh_adapters(config: FeatureConfig, model_path: &Path, seed: u64) -> Result<Self> {
        config.validate()?;
        let (llm, tokenizer) = load_llm(&config, model_path)?;
        let adapters = AdapterWeights::fresh(seed, &config.map_encoder(), llm.config().hidden_size, llm.device())?;
        tracing::warn!(seed, "feature pipeline runs with FRESHLY INITIALISED (untrained) adapters, encoder and heads");
        Self::from_parts(config, llm, tokenizer, adapters, model_path)
    }

    /// Assembles a pipeline from loaded parts; `model_path` is the LLM file (for the fingerprint).
    pub fn from_parts(
        config: FeatureConfig,
        llm: LlamaModel,
        tokenizer: LlmTokenizer,
        adapters: AdapterWeights,
        model_path: &Path,
    ) -> Result<Self> {
        Self::assemble(config, llm, tokenizer, adapters, model_path, None)
    }

    /// [`Self::from_parts`]; `lora`: the LoRA file merged into `llm`, for the fingerprint.
    fn assemble(
        config: FeatureConfig,
        llm: LlamaModel,
        tokenizer: LlmTokenizer,
        adapters: AdapterWeights,
        model_path: &Path,
        lora: Option<&Path>,
    ) -> Result<Self> {
        config.validate()?;
        let env_threads = FeatureConfig::threads_from_env();
        if env_threads != Some(config.threads) {
            tracing::warn!(
                configured = config.threads,
                env = ?env_threads,
                "RAYON_NUM_THREADS does not match the configured thread count; candle follows the environment"
            );
        }
        let d = llm.config().hidden_size;
        let (scene, readout) = adapters.modules(&config.map_encoder(), d, config.map_tokens, llm.device())?;
        let prompt = PromptBuilder::new(tokenizer, config.max_instruction_bytes)?;
        let prefix = {
            let _span = tracing::info_span!("feature.prefix", tokens = prompt.prefix_ids().len()).entered();
            PrefixCache::new(&llm, prompt.prefix_ids())?
        };
        let mut hash = Fnv64::new();
        hash_llm_file(model_path, &mut hash)?;
        hash.write(&adapters.content_hash().to_le_bytes());
        let lora_name = match lora {
            Some(path) => {
                let bytes =
                    std::fs::read(path).map_err(|source| LlmError::Read { path: path.to_path_buf(), source })?;
                hash.write(b"lora");
                hash.write(&bytes);
                format!("+lora:{}", stem(path))
            }
            None => String::new(),
        };
        // Knobs that change what the feature means for the same weights. The weight mode is
        // left out: `auto` resolves per host (bf16 on AMX, else f32), and the same trained
        // weights must keep one identity so that a planner can pin it on every host; the modes
        // agree to their rounding (`llm_synthetic.rs`: weight modes stay close to f32).
        hash.write(&(config.map_tokens as u64).to_le_bytes());
        let fingerprint = ModelFingerprint {
            hash: hash.finish(),
            name: format!("{}{lora_name}+{}", stem(model_path), adapters.short_name()),
        };
        tracing::info!(fingerprint = %format!("{:016x}", fingerprint.hash), name = %fingerprint.name,
            prefix_tokens = prefix.len(), map_tokens = config.map_tokens, weight_mode = ?llm.weight_mode(),
            "feature pipeline ready");
        Ok(Self { config, llm, prompt, scene, readout, adapters, prefix, fingerprint })
    }

    /// Feature for `frame` and `instruction`, reusing the cached prefix.
    pub fn compute(&self, frame: &SceneFrame, instruction: &str) -> Result<FeatureOutput> {
        self.run(frame, instruction, true)
    }

    /// The same computation from an empty KV cache (whole prompt). For tests and benchmarks.
    pub fn compute_uncached(&self, frame: &SceneFrame, instruction: &str) -> Result<FeatureOutput> {
        self.run(frame, instruction, false)
    }

    fn run(&self, frame: &SceneFrame, instruction: &str, reuse_prefix: bool) -> Result<FeatureOutput> {
        let _span = tracing::debug_span!("feature.compute", reuse_prefix).entered();
        let start = Instant::now();
        frame.validate().map_err(FeatureError::InvalidScene)?;

        let t = Instant::now();
        let suffix_ids = {
            let _s = tracing::debug_span!("tokenize").entered();
            self.prompt.suffix_ids(instruction)?
        };
        let tokenize = t.elapsed();

        let t = Instant::now();
        let map = {
            let _s = tracing::debug_span!("scene_encode").entered();
            let inputs = SceneInputs::from_frame(frame, self.llm.device())?;
            self.scene.encode(&inputs)?
        };
        let scene_encode = t.elapsed();
        let tokens = TokenCounts { prefix: self.prefix.len(), map: map.kept.len(), suffix_text: suffix_ids.len() };

        let t = Instant::now();
        let hidden = {
            let _s = tracing::debug_span!(
                "prefill",
                tokens = if reuse_prefix { tokens.per_refresh() } else { tokens.total() }
            )
            .entered();
            let text = self.llm.embed_ids(&suffix_ids)?;
            let mut parts: Vec<Tensor> = Vec::with_capacity(3);
            if !reuse_prefix {
                parts.push(self.llm.embed_ids(self.prefix.ids())?);
            }
            if let Some(m) = map.embeddings {
                parts.push(m);
            }
            parts.push(text);
            let embeds = Tensor::cat(&parts, 1)?;
            // Only the read-out position's hidden state is used.
            let hidden = if reuse_prefix {
                self.prefix.forward_suffix_last(&self.llm, &embeds)?.0
            } else {
                let mut cache = self.llm.new_cache();
                self.llm.forward_last_hidden(&embeds, 0, &mut cache)?
            };
            hidden.i((.., 0, ..))?.contiguous()?
        };
        let prefill = t.elapsed();

        let t = Instant::now();
        let (values, last_hidden) = {
            let _s = tracing::debug_span!("adapters").entered();
            let last_hidden: Vec<f32> = hidden.i(0)?.to_vec1()?;
            if last_hidden.iter().any(|v| !v.is_finite()) {
                return Err(FeatureError::BadOutput { what: "LLM hidden state" });
            }
            (self.readout.forward(&hidden)?, last_hidden)
        };
        let adapters = t.elapsed();
        Ok(FeatureOutput {
            feature: values.feature,
            alignment: values.alignment,
            last_hidden,
            tokens,
            timings: StageTimings { tokenize, scene_encode, prefill, adapters, total: start.elapsed() },
        })
    }

    /// The LLM's greedy answer to a Planning-QA `question` about `frame`, in the layout it was
    /// trained on ([`super::prompt::qa_question_text`]): the cached prefix, the scene's map
    /// tokens (none when `frame` is `None`: the text-only ablation), the question, then tokens
    /// decoded one at a time with the KV cache until the read-out token `<|im_end|>` or
    /// `max_tokens`.
    pub fn answer(&self, frame: Option<&SceneFrame>, question: &str, max_tokens: usize) -> Result<String> {
        let _span = tracing::debug_span!("feature.answer", text_only = frame.is_none()).entered();
        let question_ids = self.prompt.qa_question_ids(question)?;
        let mut parts: Vec<Tensor> = Vec::with_capacity(2);
        if let Some(frame) = frame {
            frame.validate().map_err(FeatureError::InvalidScene)?;
            let inputs = SceneInputs::from_frame(frame, self.llm.device())?;
            if let Some(m) = self.scene.encode(&inputs)?.embeddings {
                parts.push(m);
            }
        }
        parts.push(self.llm.embed_ids(&question_ids)?);
        let (mut hidden, mut cache) = self.prefix.forward_suffix_last(&self.llm, &Tensor::cat(&parts, 1)?)?;
        let mut out: Vec<u32> = Vec::new();
        while out.len() < max_tokens {
            let next = self.llm.logits(&hidden)?.flatten_all()?.argmax(0)?.to_scalar::<u32>()?;
            if next == self.prompt.readout_id() {
                break;
            }
            out.push(next);
            let embed = self.llm.embed_ids(&[next])?;
            hidden = self.llm.forward_last_hidden(&embed, cache.len(), &mut cache)?;
        }
        Ok(self.prompt.tokenizer().decode(&out, true)?)
    }

    /// Writes the adapter, encoder and head weights (for training).
    pub fn save_adapters(&self, path: &Path) -> Result<()> {
        self.adapters.save(path)
    }

    /// Identity of the LLM file, LoRA, adapter weights and map-token count behind every feature
    /// this pipeline computes.
    pub fn fingerprint(&self) -> &ModelFingerprint {
        &self.fingerprint
    }

    /// The configuration the pipeline was built with.
    pub fn config(&self) -> &FeatureConfig {
        &self.config
    }

    /// The LLM forward.
    pub fn llm(&self) -> &LlamaModel {
        &self.llm
    }

    /// The prompt tokenizer and instruction guard.
    pub fn prompt(&self) -> &PromptBuilder {
        &self.prompt
    }

    /// The map encoder, adapter and head weights in use.
    pub fn adapters(&self) -> &AdapterWeights {
        &self.adapters
    }

    /// Tokens of the cached prefix.
    pub fn prefix_len(&self) -> usize {
        self.prefix.len()
    }
}

/// The LLM and its tokenizer from a GGUF file (CPU).
fn load_llm(config: &FeatureConfig, model_path: &Path) -> Result<(LlamaModel, LlmTokenizer)> {
    let _span = tracing::info_span!("feature.load_llm", path = %model_path.display()).entered();
    let llm = LlamaModel::from_gguf(model_path, WeightMode::from(config.weight_mode), &Device::Cpu)?;
    let tokenizer = LlmTokenizer::from_gguf_file(model_path)?;
    Ok((llm, tokenizer))
}
