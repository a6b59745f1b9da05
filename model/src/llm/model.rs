//! The llama model: embedding table, blocks, final RMSNorm and the (possibly tied) LM head.

use std::path::{Path, PathBuf};

use candle_core::quantized::QMatMul;
use candle_core::{DType, Device, Module, Tensor};

use super::attention::Attention;
use super::block::Block;
use super::cache::KvCache;
use super::config::LlamaConfig;
use super::error::{LlmError, Result};
use super::linear::Linear;
use super::mlp::Mlp;
use super::rope::RopeCache;
use super::weights::{GgufWeights, SafetensorsWeights, TensorName, WeightMode, WeightSource};

/// A llama-architecture decoder that takes input embeddings and returns post-norm hidden states.
#[derive(Debug, Clone)]
pub struct LlamaModel {
    config: LlamaConfig,
    mode: WeightMode,
    /// (vocab, d), always f32 (a lookup table gains nothing from quantization).
    embedding: candle_nn::Embedding,
    blocks: Vec<Block>,
    /// (d) final RMSNorm scale.
    output_norm: Tensor,
    /// (vocab, d); the embedding table when the checkpoint has no separate output matrix.
    lm_head: QMatMul,
    tied_embeddings: bool,
    rope: RopeCache,
    device: Device,
}

impl LlamaModel {
    /// Loads a GGUF checkpoint; hyper-parameters come from its `llama.*` metadata.
    pub fn from_gguf(path: &Path, mode: WeightMode, device: &Device) -> Result<Self> {
        let _span = tracing::debug_span!("llm.load_gguf", path = %path.display()).entered();
        let mut source = GgufWeights::open(path, device)?;
        let config = source.llama_config()?;
        Self::from_source(&mut source, config, mode, device)
    }

    /// Loads an HF `LlamaForCausalLM` checkpoint: safetensors files (or directories holding
    /// them) and its `config.json`. [`WeightMode::Quantized`] is not available here.
    pub fn from_safetensors(paths: &[PathBuf], config_json: &Path, mode: WeightMode, device: &Device) -> Result<Self> {
        let _span = tracing::debug_span!("llm.load_safetensors").entered();
        if mode == WeightMode::Quantized {
            return Err(LlmError::UnsupportedWeightMode { mode, source_kind: "safetensors" });
        }
        let config = LlamaConfig::from_hf_json(config_json)?;
        let mut source = SafetensorsWeights::open(paths, device)?;
        Self::from_source(&mut source, config, mode, device)
    }

    /// Builds the model from any weight source. The rope layout is the source's, whatever
    /// `config.rope` says, because it is a property of how the q/k rows were stored.
    pub fn from_source(
        source: &mut dyn WeightSource,
        mut config: LlamaConfig,
        mode: WeightMode,
        device: &Device,
    ) -> Result<Self> {
        config.rope = source.rope();
        config.validate()?;
        if mode == WeightMode::Bf16 && super::amx::Bf16Kernel::detect().is_none() {
            return Err(LlmError::Unsupported(
                "weight mode bf16 needs AMX-BF16 tiles (Sapphire Rapids or later, Linux ≥ 5.16) or AVX512-BF16 \
                 (Zen 4 or later, Cooper Lake)"
                    .into(),
            ));
        }
        let check = |source: &dyn WeightSource, name: TensorName| -> Result<()> {
            let found = source.stored_shape(name)?;
            let expected = name.shape(&config);
            if found != expected {
                let label = match source.kind() {
                    "GGUF" => name.gguf(),
                    _ => name.hf(),
                };
                return Err(LlmError::TensorShape { name: label, found, expected });
            }
            Ok(())
        };
        let matrix = |source: &mut dyn WeightSource, name: TensorName| -> Result<QMatMul> {
            check(source, name)?;
            source.matrix(name, mode)
        };
        let linear = |source: &mut dyn WeightSource, name: TensorName| -> Result<Linear> {
            match mode {
                WeightMode::Bf16 => Linear::tiles(matrix(source, name)?),
                _ => Linear::new(matrix(source, name)?),
            }
        };

        let mut blocks = Vec::with_capacity(config.num_layers);
        for l in 0..config.num_layers {
            let attention = Attention::new(
                linear(source, TensorName::Q(l))?,
                linear(source, TensorName::K(l))?,
                linear(source, TensorName::V(l))?,
                linear(source, TensorName::O(l))?,
                &config,
            )?;
            let mlp = Mlp::new(
                linear(source, TensorName::Gate(l))?,
                linear(source, TensorName::Up(l))?,
                linear(source, TensorName::Down(l))?,
            )?;
            check(source, TensorName::AttnNorm(l))?;
            check(source, TensorName::FfnNorm(l))?;
            blocks.push(Block::new(
                source.dense_f32(TensorName::AttnNorm(l))?,
                attention,
                source.dense_f32(TensorName::FfnNorm(l))?,
                mlp,
                config.rms_norm_eps,
            ));
        }
        check(source, TensorName::OutputNorm)?;
        let output_norm = source.dense_f32(TensorName::OutputNorm)?;
        check(source, TensorName::TokenEmbedding)?;
        let table = source.dense_f32(TensorName::TokenEmbedding)?;
        let tied_embeddings = !source.contains(TensorName::Output);
        let lm_head = match (tied_embeddings, mode) {
            (false, _) => matrix(source, TensorName::Output)?,
            // Share the f32 table instead of holding a second copy.
            // (Bf16 too: the head is not on the feature's path.)
            (true, WeightMode::F32 | WeightMode::Bf16) => QMatMul::Tensor(table.clone()),
            (true, _) => matrix(source, TensorName::TokenEmbedding)?,
        };
        let embedding = candle_nn::Embedding::new(table, config.hidden_size);
        let rope = RopeCache::new(&config, device)?;
        Ok(Self {
            config,
            mode,
            embedding,
            blocks,
            output_norm,
            lm_head,
            tied_embeddings,
            rope,
            device: device.clone(),
        })
    }

    /// The model's hyper-parameters, with `rope` set to the layout of the loaded weights.
    pub fn config(&self) -> &LlamaConfig {
        &self.config
    }

    /// How the projection weights are held (as requested at load).
    pub fn weight_mode(&self) -> WeightMode {
        self.mode
    }

    /// The device the weights and every output live on.
    pub fn device(&self) -> &Device {
        &self.device
    }

    /// True when the LM head reuses the embedding table.
    pub fn tied_embeddings(&self) -> bool {
        self.tied_embeddings
    }

    /// An empty KV cache sized for this model.
    pub fn new_cache(&self) -> KvCache {
        KvCache::new(self.config.num_layers)
    }

    /// Token ids (b, t) u32 → embeddings (b, t, d) f32.
    pub fn embed(&self, ids: &Tensor) -> Result<Tensor> {
        if ids.rank() != 2 {
            return Err(LlmError::InputShape { found: ids.dims().to_vec(), expected: "token ids (b, t)" });
        }
        Ok(self.embedding.forward(ids)?)
    }

    /// One sequence of ids → embeddings (1, t, d).
    pub fn embed_ids(&self, ids: &[u32]) -> Result<Tensor> {
        let ids = Tensor::new(ids, &self.device)?.unsqueeze(0)?;
        self.embed(&ids)
    }

    /// Runs the blocks over `embeds` (b, t, d) at positions `index_pos..index_pos + t`, appending
    /// to `cache`, and returns the hidden states after the final RMSNorm, (b, t, d).
    ///
    /// `index_pos` must equal `cache.len()`; it is passed explicitly so a caller that splices
    /// extra embeddings (map tokens) keeps its position bookkeeping visible.
    pub fn forward_hidden(&self, embeds: &Tensor, index_pos: usize, cache: &mut KvCache) -> Result<Tensor> {
        self.forward_blocks(embeds, index_pos, cache, false)
    }

    /// [`Self::forward_hidden`] for the last position only: (b, t, d) → (b, 1, d).
    ///
    /// The feature is read at the last position, and in the last block no later computation
    /// needs the other positions, so that block computes their keys and values (for the cache)
    /// but attention output and MLP for the last position alone: 1/L of a refresh saved, the
    /// same numbers as the last row of [`Self::forward_hidden`].
    pub fn forward_last_hidden(&self, embeds: &Tensor, index_pos: usize, cache: &mut KvCache) -> Result<Tensor> {
        self.forward_blocks(embeds, index_pos, cache, true)
    }

    fn forward_blocks(
        &self,
        embeds: &Tensor,
        index_pos: usize,
        cache: &mut KvCache,
        last_only: bool,
    ) -> Result<Tensor> {
        let (_, t, d) = embeds
            .dims3()
            .map_err(|_| LlmError::InputShape { found: embeds.dims().to_vec(), expected: "embeddings (b, t, d)" })?;
        if d != self.config.hidden_size || t == 0 {
            return Err(LlmError::InputShape {
                found: embeds.dims().to_vec(),
                expected: "embeddings (b, t ≥ 1, hidden_size)",
            });
        }
        if cache.num_layers() != self.blocks.len() {
            return Err(LlmError::CacheLayers { found: cache.num_layers(), expected: self.blocks.len() });
        }
        if index_pos != cache.len() {
            return Err(LlmError::CachePosition { index_pos, cache_len: cache.len() });
        }
        if index_pos + t > self.rope.max_position() {
            return Err(LlmError::ContextOverflow { end: index_pos + t, max: self.rope.max_position() });
        }
        let _span = tracing::debug_span!("llm.forward_hidden", t, index_pos, last_only).entered();
        let mask = if t > 1 { Some(self.additive_mask(t, index_pos)?) } else { None };
        let embeds = embeds.to_dtype(DType::F32)?.contiguous()?;
        let mut x = embeds;
        let last_layer = self.blocks.len().saturating_sub(1);
        for (layer, block) in self.blocks.iter().enumerate() {
            x = block.forward(
                &x,
                &self.rope,
                index_pos,
                mask.as_ref(),
                layer,
                cache,
                last_only && layer == last_layer,
            )?;
        }
        cache.advance(t);
        Ok(candle_nn::ops::rms_norm(&x, &self.output_norm, self.config.rms_norm_eps)?)
    }

    /// Post-norm hidden states (b, t, d) → logits (b, t, vocab).
    pub fn logits(&self, hidden: &Tensor) -> Result<Tensor> {
        let _span = tracing::debug_span!("llm.logits").entered();
        Ok(self.lm_head.forward(&hidden.contiguous()?)?)
    }

    /// (t, index_pos + t) with 0 where key j is visible to query i (j ≤ index_pos + i), −∞ else.
    fn additive_mask(&self, t: usize, index_pos: usize) -> Result<Tensor> {
        let blocked = candle_transformers::utils::build_causal_mask(t, index_pos, &self.device)?;
        let zeros = Tensor::zeros(blocked.shape(), DType::F32, &self.device)?;
        let neg_inf = Tensor::full(f32::NEG_INFINITY, blocked.shape(), &self.device)?;
        Ok(blocked.where_cond(&neg_inf, &zeros)?)
    }
}
