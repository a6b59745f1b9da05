//! A trainable llama forward with LoRA adapters (fact sheet §9: rank 8, α 32, on all seven
//! projections q, k, v, o, gate, up, down).
//!
//! The daemons' forward ([`super::LlamaModel`]) runs fused custom kernels that have no
//! gradients. This one is built from candle's primitive tensor ops only (matmul, exp, sums,
//! narrow/cat), so candle's autograd reaches every LoRA factor and whatever feeds the input
//! embeddings (the map adapter, when map tokens are spliced in):
//!
//! ```text
//! y = x·Wᵀ + (α / r) · (x·Aᵀ)·Bᵀ        W (out, in) frozen f32, A (r, in), B (out, r) trained
//! ```
//!
//! - The base weights are dense f32 constants, dequantized once from any [`WeightSource`]. Their
//!   products run the inference path's blocked kernel with a backward that forms only the
//!   input's gradient (candle's matmul would also form the frozen weight's), at the cost of
//!   holding W beside Wᵀ.
//! - B starts at zero, so a fresh adapter is the base model exactly. A starts uniform in
//!   ±1/√in (PEFT's Kaiming-uniform bound), from a seed.
//! - [`LoraLlama::merged_weights`] folds W + (α/r)·B·A into a [`MemoryWeights`] checkpoint that
//!   [`super::LlamaModel::from_source`] loads. The inference path then gives the trained model's
//!   features with its own fast kernels.
//!
//! No KV cache: training sequences are short prompts processed whole.

use candle_core::quantized::QMatMul;
use candle_core::{D, DType, Device, Tensor, Var};

use super::config::{LlamaConfig, RopeVariant};
use super::error::{LlmError, Result};
use super::rope::RopeCache;
use super::weights::{MemoryWeights, TensorName, WeightMode, WeightSource};

/// Rank and scale of the adapters.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LoraConfig {
    /// r.
    pub rank: usize,
    /// α; the update is scaled by α / r.
    pub alpha: f64,
    /// Seed of A's initial values.
    pub seed: u64,
}

impl Default for LoraConfig {
    fn default() -> Self {
        Self { rank: 8, alpha: 32.0, seed: 7 }
    }
}

/// One adapted projection.
#[derive(Debug, Clone)]
pub struct LoraLinear {
    /// Wᵀ, (in, out), frozen.
    w_t: Tensor,
    /// W, (out, in), frozen: the backward's operand ([`super::linear::frozen_projection`]).
    w: Tensor,
    /// A, (r, in).
    a: Var,
    /// B, (out, r).
    b: Var,
    scale: f64,
}

/// splitmix64: a small seeded generator for A's initial values (the model crate has no `rand`).
fn splitmix(state: &mut u64) -> u64 {
    *state = state.wrapping_add(0x9E37_79B9_7F4A_7C15);
    let mut z = *state;
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

impl LoraLinear {
    /// `w`: the frozen (out, in) weight; `stream`: the seed of this projection's A.
    fn new(w: &Tensor, cfg: &LoraConfig, stream: u64) -> Result<Self> {
        let (out, inp) = w.dims2()?;
        let bound = 1.0 / (inp as f64).sqrt();
        let mut state = cfg.seed ^ stream.wrapping_mul(0xD6E8_FEB8_6659_FD93);
        let values: Vec<f32> = (0..cfg.rank * inp)
            .map(|_| ((splitmix(&mut state) >> 11) as f64 / (1u64 << 53) as f64 * 2.0 - 1.0) * bound)
            .map(|v| v as f32)
            .collect();
        let device = w.device();
        Ok(Self {
            w_t: w.t()?.contiguous()?,
            w: w.contiguous()?,
            a: Var::from_tensor(&Tensor::from_vec(values, (cfg.rank, inp), device)?)?,
            b: Var::zeros((out, cfg.rank), DType::F32, device)?,
            scale: cfg.alpha / cfg.rank as f64,
        })
    }

    /// (b, t, in) → (b, t, out).
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let base = super::linear::frozen_projection(x, &self.w_t, &self.w)?;
        let update = x.broadcast_matmul(&self.a.as_tensor().t()?)?.broadcast_matmul(&self.b.as_tensor().t()?)?;
        Ok((base + (update * self.scale)?)?)
    }

    /// W + (α/r)·B·A, (out, in).
    pub fn merged(&self) -> Result<Tensor> {
        let delta = (self.b.as_tensor().matmul(self.a.as_tensor())? * self.scale)?;
        Ok((self.w_t.t()? + delta)?.contiguous()?)
    }

    /// A and B.
    pub fn vars(&self) -> [&Var; 2] {
        [&self.a, &self.b]
    }
}

/// A block's tensor name for a layer index (`TensorName::Q`, …).
type NameOf = fn(usize) -> TensorName;

/// The seven adapted projections of one block.
#[derive(Debug, Clone)]
struct LoraBlock {
    attn_norm: Tensor,
    ffn_norm: Tensor,
    q: LoraLinear,
    k: LoraLinear,
    v: LoraLinear,
    o: LoraLinear,
    gate: LoraLinear,
    up: LoraLinear,
    down: LoraLinear,
}

impl LoraBlock {
    fn projections(&self) -> [(NameOf, &LoraLinear); 7] {
        [
            (TensorName::Q, &self.q),
            (TensorName::K, &self.k),
            (TensorName::V, &self.v),
            (TensorName::O, &self.o),
            (TensorName::Gate, &self.gate),
            (TensorName::Up, &self.up),
            (TensorName::Down, &self.down),
        ]
    }
}

/// RMSNorm from primitive ops: x / √(mean(x²) + ε) · w.
fn rms_norm(x: &Tensor, w: &Tensor, eps: f32) -> Result<Tensor> {
    let ms = x.sqr()?.mean_keepdim(D::Minus1)?;
    Ok(x.broadcast_div(&(ms + eps as f64)?.sqrt()?)?.broadcast_mul(w)?)
}

/// Softmax over the last axis from primitive ops (the row maximum is a constant shift).
fn softmax_last(x: &Tensor) -> Result<Tensor> {
    let shifted = x.broadcast_sub(&x.max_keepdim(D::Minus1)?.detach())?;
    let e = shifted.exp()?;
    Ok(e.broadcast_div(&e.sum_keepdim(D::Minus1)?)?)
}

/// x · sigmoid(x).
fn silu(x: &Tensor) -> Result<Tensor> {
    Ok((x / (x.neg()?.exp()? + 1.0)?)?)
}

/// Rope on (b, h, t, d) with (t, d/2) tables, in either q/k layout.
fn rope(x: &Tensor, cos: &Tensor, sin: &Tensor, variant: RopeVariant) -> Result<Tensor> {
    let (b, h, t, d) = x.dims4()?;
    let half = d / 2;
    let (cos, sin) = (cos.reshape((1, 1, t, half))?, sin.reshape((1, 1, t, half))?);
    Ok(match variant {
        RopeVariant::RotateHalf => {
            let (x1, x2) = (x.narrow(3, 0, half)?, x.narrow(3, half, half)?);
            let r1 = (x1.broadcast_mul(&cos)? - x2.broadcast_mul(&sin)?)?;
            let r2 = (x2.broadcast_mul(&cos)? + x1.broadcast_mul(&sin)?)?;
            Tensor::cat(&[r1, r2], 3)?
        }
        RopeVariant::Interleaved => {
            let pairs = x.reshape((b, h, t, half, 2))?;
            let (even, odd) = (pairs.narrow(4, 0, 1)?.squeeze(4)?, pairs.narrow(4, 1, 1)?.squeeze(4)?);
            let r_even = (even.broadcast_mul(&cos)? - odd.broadcast_mul(&sin)?)?;
            let r_odd = (even.broadcast_mul(&sin)? + odd.broadcast_mul(&cos)?)?;
            Tensor::stack(&[r_even, r_odd], 4)?.reshape((b, h, t, d))?
        }
    })
}

/// The llama forward with LoRA adapters (see the module docs).
#[derive(Debug, Clone)]
pub struct LoraLlama {
    config: LlamaConfig,
    /// (vocab, d), frozen.
    embedding: Tensor,
    /// (vocab, d) output head; the embedding table when tied.
    head: Tensor,
    tied_embeddings: bool,
    blocks: Vec<LoraBlock>,
    output_norm: Tensor,
    rope: RopeCache,
    lora: LoraConfig,
    device: Device,
}

impl LoraLlama {
    /// Loads the base weights from `source` (dequantized to f32) and gives every projection a
    /// fresh adapter.
    pub fn from_source(
        source: &mut dyn WeightSource,
        mut config: LlamaConfig,
        lora: LoraConfig,
        device: &Device,
    ) -> Result<Self> {
        config.rope = source.rope();
        config.validate()?;
        if lora.rank == 0 {
            return Err(LlmError::Unsupported("LoRA rank 0".into()));
        }
        let dense = |source: &mut dyn WeightSource, name: TensorName| -> Result<Tensor> {
            let found = source.stored_shape(name)?;
            let expected = name.shape(&config);
            if found != expected {
                return Err(LlmError::TensorShape { name: name.hf(), found, expected });
            }
            match source.matrix(name, WeightMode::F32)? {
                QMatMul::Tensor(w) => Ok(w.to_device(device)?),
                _ => Err(LlmError::Unsupported(format!("{} is not dense f32 after loading", name.hf()))),
            }
        };
        let mut blocks = Vec::with_capacity(config.num_layers);
        for l in 0..config.num_layers {
            let stream = |k: u64| (l as u64) * 8 + k;
            let adapt = |w: Tensor, k| LoraLinear::new(&w, &lora, stream(k));
            blocks.push(LoraBlock {
                attn_norm: source.dense_f32(TensorName::AttnNorm(l))?.to_device(device)?,
                ffn_norm: source.dense_f32(TensorName::FfnNorm(l))?.to_device(device)?,
                q: adapt(dense(source, TensorName::Q(l))?, 0)?,
                k: adapt(dense(source, TensorName::K(l))?, 1)?,
                v: adapt(dense(source, TensorName::V(l))?, 2)?,
                o: adapt(dense(source, TensorName::O(l))?, 3)?,
                gate: adapt(dense(source, TensorName::Gate(l))?, 4)?,
                up: adapt(dense(source, TensorName::Up(l))?, 5)?,
                down: adapt(dense(source, TensorName::Down(l))?, 6)?,
            });
        }
        let embedding = source.dense_f32(TensorName::TokenEmbedding)?.to_device(device)?;
        let tied_embeddings = !source.contains(TensorName::Output);
        let head = if tied_embeddings { embedding.clone() } else { dense(source, TensorName::Output)? };
        Ok(Self {
            output_norm: source.dense_f32(TensorName::OutputNorm)?.to_device(device)?,
            rope: RopeCache::new(&config, device)?,
            config,
            embedding,
            head,
            tied_embeddings,
            blocks,
            lora,
            device: device.clone(),
        })
    }

    /// The base model's hyper-parameters, with `rope` set to the layout of the loaded weights.
    pub fn config(&self) -> &LlamaConfig {
        &self.config
    }

    /// Rank, α and seed of the adapters.
    pub fn lora_config(&self) -> &LoraConfig {
        &self.lora
    }

    /// One sequence of ids → embeddings (1, t, d).
    pub fn embed_ids(&self, ids: &[u32]) -> Result<Tensor> {
        let ids = Tensor::new(ids, &self.device)?;
        Ok(self.embedding.index_select(&ids, 0)?.unsqueeze(0)?)
    }

    /// Post-norm hidden states (b, t, d) of a whole sequence of embeddings (b, t, d) from
    /// position 0, with the causal mask.
    pub fn forward_hidden(&self, embeds: &Tensor) -> Result<Tensor> {
        let (b, t, d) = embeds.dims3()?;
        if d != self.config.hidden_size || t == 0 {
            return Err(LlmError::InputShape { found: embeds.dims().to_vec(), expected: "embeddings (b, t ≥ 1, d)" });
        }
        let c = &self.config;
        let (cos, sin) = self.rope.tables(0, t)?;
        let blocked = candle_transformers::utils::build_causal_mask(t, 0, &self.device)?;
        let mask = blocked.where_cond(
            &Tensor::full(f32::NEG_INFINITY, (t, t), &self.device)?,
            &Tensor::zeros((t, t), DType::F32, &self.device)?,
        )?;
        let split = |y: Tensor, heads: usize| -> Result<Tensor> {
            Ok(y.reshape((b, t, heads, c.head_dim))?.transpose(1, 2)?.contiguous()?)
        };
        let n_rep = c.num_heads / c.num_kv_heads;
        let scale = 1.0 / (c.head_dim as f64).sqrt();
        let mut x = embeds.to_dtype(DType::F32)?;
        for block in &self.blocks {
            let h = rms_norm(&x, &block.attn_norm, c.rms_norm_eps)?;
            let q = rope(&split(block.q.forward(&h)?, c.num_heads)?, &cos, &sin, c.rope)?;
            let k = rope(&split(block.k.forward(&h)?, c.num_kv_heads)?, &cos, &sin, c.rope)?;
            let v = split(block.v.forward(&h)?, c.num_kv_heads)?;
            let k = candle_transformers::utils::repeat_kv(k, n_rep)?;
            let v = candle_transformers::utils::repeat_kv(v, n_rep)?;
            let scores = (q.matmul(&k.t()?)? * scale)?.broadcast_add(&mask)?;
            let attn = softmax_last(&scores)?.matmul(&v)?.transpose(1, 2)?.reshape((b, t, c.num_heads * c.head_dim))?;
            x = (x + block.o.forward(&attn)?)?;
            let h = rms_norm(&x, &block.ffn_norm, c.rms_norm_eps)?;
            let hidden = (silu(&block.gate.forward(&h)?)? * block.up.forward(&h)?)?;
            x = (x + block.down.forward(&hidden)?)?;
        }
        rms_norm(&x, &self.output_norm, c.rms_norm_eps)
    }

    /// Mean next-token cross-entropy of `answer_ids` after `context` (embeddings (1, c, d): the
    /// prompt prefix and map tokens; may be empty, c = 0) and `prompt_ids` (the question). Only
    /// the answer's positions enter the loss and the LM head.
    pub fn answer_loss(&self, context: Option<&Tensor>, prompt_ids: &[u32], answer_ids: &[u32]) -> Result<Tensor> {
        let n = answer_ids.len();
        if n == 0 || prompt_ids.is_empty() {
            return Err(LlmError::InputShape { found: vec![prompt_ids.len(), n], expected: "a prompt and an answer" });
        }
        // The inputs end one token before the answer's last: position i predicts token i + 1.
        let mut text: Vec<u32> = prompt_ids.to_vec();
        text.extend_from_slice(&answer_ids[..n - 1]);
        let mut parts = Vec::with_capacity(2);
        if let Some(c) = context {
            parts.push(c.clone());
        }
        parts.push(self.embed_ids(&text)?);
        let embeds = Tensor::cat(&parts, 1)?;
        let t = embeds.dim(1)?;
        let hidden = self.forward_hidden(&embeds)?.narrow(1, t - n, n)?;
        let logits = self.logits(&hidden)?.squeeze(0)?;
        let target = Tensor::new(answer_ids, &self.device)?;
        Ok(candle_nn::loss::cross_entropy(&logits, &target)?)
    }

    /// Hidden states (b, t, d) → logits (b, t, vocab).
    pub fn logits(&self, hidden: &Tensor) -> Result<Tensor> {
        Ok(hidden.broadcast_matmul(&self.head.t()?)?)
    }

    /// Every trained variable (A and B of each projection of each block, in block order).
    pub fn trainable(&self) -> Vec<Var> {
        self.named_vars().into_iter().map(|(_, v)| v).collect()
    }

    /// The trained variables by name, `lora.{layer}.{projection}.{a|b}` (the projection by its
    /// HF name: `q_proj`, …, `down_proj`), in block order.
    pub fn named_vars(&self) -> Vec<(String, Var)> {
        let mut out = Vec::with_capacity(self.blocks.len() * 14);
        for (l, block) in self.blocks.iter().enumerate() {
            for (name, p) in block.projections() {
                let hf = name(l).hf();
                let proj = hf.trim_end_matches(".weight").rsplit('.').next().unwrap_or("proj").to_string();
                let [a, b] = p.vars();
                out.push((format!("lora.{l}.{proj}.a"), a.clone()));
                out.push((format!("lora.{l}.{proj}.b"), b.clone()));
            }
        }
        out
    }

    /// Writes the adapters (A and B of every projection) to a safetensors file, with the rank
    /// and α as one-element tensors [`RANK_KEY`] and [`ALPHA_KEY`] (a merge needs the scale).
    pub fn save_adapters(&self, path: &std::path::Path) -> Result<()> {
        let mut tensors: std::collections::HashMap<String, Tensor> =
            self.named_vars().into_iter().map(|(k, v)| (k, v.as_tensor().clone())).collect();
        tensors.insert(RANK_KEY.into(), Tensor::new(&[self.lora.rank as f32], &self.device)?);
        tensors.insert(ALPHA_KEY.into(), Tensor::new(&[self.lora.alpha as f32], &self.device)?);
        Ok(candle_core::safetensors::save(&tensors, path)?)
    }

    /// Loads adapters written by [`Self::save_adapters`]: every variable must be there with its
    /// shape, rank and α must be this model's, and nothing else may be there.
    pub fn load_adapters(&self, path: &std::path::Path) -> Result<()> {
        let mut stored = candle_core::safetensors::load(path, &self.device)
            .map_err(|e| LlmError::InvalidSafetensors { path: path.to_path_buf(), reason: e.to_string() })?;
        let (rank, alpha) = stored_rank_alpha(&mut stored, path)?;
        if rank != self.lora.rank || (alpha - self.lora.alpha).abs() > 1e-6 * alpha.abs().max(1.0) {
            return Err(LlmError::Unsupported(format!(
                "{} holds adapters of rank {rank}, α {alpha}; this model has rank {}, α {}",
                path.display(),
                self.lora.rank,
                self.lora.alpha
            )));
        }
        let vars = self.named_vars();
        for (name, var) in &vars {
            let t = stored.remove(name).ok_or_else(|| LlmError::MissingTensor { name: name.clone() })?;
            if t.dims() != var.dims() {
                return Err(LlmError::TensorShape {
                    name: name.clone(),
                    found: t.dims().to_vec(),
                    expected: var.dims().to_vec(),
                });
            }
            var.set(&t.to_dtype(DType::F32)?)?;
        }
        if let Some(extra) = stored.keys().next() {
            return Err(LlmError::Unsupported(format!(
                "{} holds {extra}, which these adapters do not have",
                path.display()
            )));
        }
        Ok(())
    }

    /// The base checkpoint with every adapter merged, for [`super::LlamaModel::from_source`].
    pub fn merged_weights(&self) -> Result<MemoryWeights> {
        let mut out = MemoryWeights::new(self.config.rope);
        out.insert(TensorName::TokenEmbedding, self.embedding.clone());
        out.insert(TensorName::OutputNorm, self.output_norm.clone());
        if !self.tied_embeddings {
            out.insert(TensorName::Output, self.head.clone());
        }
        for (l, block) in self.blocks.iter().enumerate() {
            out.insert(TensorName::AttnNorm(l), block.attn_norm.clone());
            out.insert(TensorName::FfnNorm(l), block.ffn_norm.clone());
            for (name, p) in block.projections() {
                out.insert(name(l), p.merged()?);
            }
        }
        Ok(out)
    }
}

/// Key of the rank in an adapter file.
pub const RANK_KEY: &str = "lora.rank";
/// Key of α in an adapter file.
pub const ALPHA_KEY: &str = "lora.alpha";

/// Removes and reads the rank and α entries of an adapter file's tensors.
fn stored_rank_alpha(
    stored: &mut std::collections::HashMap<String, Tensor>,
    path: &std::path::Path,
) -> Result<(usize, f64)> {
    let mut scalar = |key: &str| -> Result<f64> {
        let t = stored
            .remove(key)
            .ok_or_else(|| LlmError::MissingTensor { name: format!("{key} in {}", path.display()) })?;
        let v: Vec<f32> = t.flatten_all()?.to_dtype(DType::F32)?.to_vec1()?;
        match v.as_slice() {
            [x] if x.is_finite() && *x > 0.0 => Ok(f64::from(*x)),
            _ => Err(LlmError::Unsupported(format!("{} has a bad {key}: {v:?}", path.display()))),
        }
    };
    let rank = scalar(RANK_KEY)?;
    let alpha = scalar(ALPHA_KEY)?;
    if rank.fract() != 0.0 {
        return Err(LlmError::Unsupported(format!("{} has a fractional rank {rank}", path.display())));
    }
    Ok((rank as usize, alpha))
}

/// The checkpoint of `source` with the adapters of the file at `path` (written by
/// [`LoraLlama::save_adapters`]) merged in: W + (α/r)·B·A for every adapted projection, the
/// other tensors as stored (f32). Every projection of every block must have its A and B with
/// shapes that fit `config`, and the file may hold nothing else; otherwise loading fails.
///
/// This is what the inference path loads to run an aligned model with its own kernels, without
/// building the training model (which holds W and Wᵀ).
pub fn merge_adapters(
    source: &mut dyn WeightSource,
    config: &LlamaConfig,
    path: &std::path::Path,
) -> Result<MemoryWeights> {
    let mut stored = candle_core::safetensors::load(path, &Device::Cpu)
        .map_err(|e| LlmError::InvalidSafetensors { path: path.to_path_buf(), reason: e.to_string() })?;
    let (rank, alpha) = stored_rank_alpha(&mut stored, path)?;
    let scale = alpha / rank as f64;
    let mut out = MemoryWeights::new(source.rope());
    out.insert(TensorName::TokenEmbedding, source.dense_f32(TensorName::TokenEmbedding)?);
    out.insert(TensorName::OutputNorm, source.dense_f32(TensorName::OutputNorm)?);
    if source.contains(TensorName::Output) {
        out.insert(TensorName::Output, source.dense_f32(TensorName::Output)?);
    }
    let names: [NameOf; 7] = [
        TensorName::Q,
        TensorName::K,
        TensorName::V,
        TensorName::O,
        TensorName::Gate,
        TensorName::Up,
        TensorName::Down,
    ];
    for l in 0..config.num_layers {
        out.insert(TensorName::AttnNorm(l), source.dense_f32(TensorName::AttnNorm(l))?);
        out.insert(TensorName::FfnNorm(l), source.dense_f32(TensorName::FfnNorm(l))?);
        for name in names {
            let expected = name(l).shape(config);
            let w = source.dense_f32(name(l))?;
            if w.dims() != expected.as_slice() {
                return Err(LlmError::TensorShape { name: name(l).hf(), found: w.dims().to_vec(), expected });
            }
            let hf = name(l).hf();
            let proj = hf.trim_end_matches(".weight").rsplit('.').next().unwrap_or("proj").to_string();
            let mut take = |part: &str, shape: [usize; 2]| -> Result<Tensor> {
                let key = format!("lora.{l}.{proj}.{part}");
                let t = stored
                    .remove(&key)
                    .ok_or_else(|| LlmError::MissingTensor { name: format!("{key} in {}", path.display()) })?;
                if t.dims() != shape {
                    return Err(LlmError::TensorShape {
                        name: key,
                        found: t.dims().to_vec(),
                        expected: shape.to_vec(),
                    });
                }
                Ok(t.to_dtype(DType::F32)?)
            };
            let a = take("a", [rank, expected[1]])?;
            let b = take("b", [expected[0], rank])?;
            let merged = (w + (b.matmul(&a)? * scale)?)?;
            out.insert(name(l), merged.contiguous()?);
        }
    }
    if let Some(extra) = stored.keys().next() {
        return Err(LlmError::Unsupported(format!(
            "{} holds {extra}, which a model of {} blocks does not have",
            path.display(),
            config.num_layers
        )));
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::llm::LlamaModel;

    /// A small random checkpoint: 2 blocks, d 32, 4 heads over 2 kv heads, vocab 50.
    fn tiny(rope: RopeVariant, tied: bool) -> (MemoryWeights, LlamaConfig) {
        let config = LlamaConfig {
            vocab_size: 50,
            hidden_size: 32,
            intermediate_size: 48,
            num_layers: 2,
            num_heads: 4,
            num_kv_heads: 2,
            head_dim: 8,
            rope_theta: 10_000.0,
            rms_norm_eps: 1e-5,
            max_position: 64,
            rope,
        };
        let mut state = 99u64;
        let mut w = MemoryWeights::new(rope);
        let mut names = vec![TensorName::TokenEmbedding, TensorName::OutputNorm];
        if !tied {
            names.push(TensorName::Output);
        }
        for l in 0..config.num_layers {
            names.extend([
                TensorName::AttnNorm(l),
                TensorName::FfnNorm(l),
                TensorName::Q(l),
                TensorName::K(l),
                TensorName::V(l),
                TensorName::O(l),
                TensorName::Gate(l),
                TensorName::Up(l),
                TensorName::Down(l),
            ]);
        }
        for name in names {
            let shape = name.shape(&config);
            let n: usize = shape.iter().product();
            let norm = shape.len() == 1;
            let values: Vec<f32> = (0..n)
                .map(|_| {
                    let u = (splitmix(&mut state) >> 11) as f32 / (1u64 << 53) as f32 * 2.0 - 1.0;
                    if norm { 1.0 + 0.1 * u } else { 0.3 * u }
                })
                .collect();
            w.insert(name, Tensor::from_vec(values, shape, &Device::Cpu).unwrap());
        }
        (w, config)
    }

    fn max_abs_diff(a: &Tensor, b: &Tensor) -> f32 {
        (a - b).unwrap().abs().unwrap().flatten_all().unwrap().max(0).unwrap().to_scalar::<f32>().unwrap()
    }

    const IDS: [u32; 7] = [3, 17, 42, 8, 8, 29, 1];

    #[test]
    fn a_fresh_adapter_is_the_inference_model_in_both_rope_layouts() {
        for (rope, tied) in [(RopeVariant::RotateHalf, true), (RopeVariant::Interleaved, false)] {
            let (mut w, config) = tiny(rope, tied);
            let lora = LoraLlama::from_source(&mut w, config.clone(), LoraConfig::default(), &Device::Cpu).unwrap();
            let model = LlamaModel::from_source(&mut w, config, WeightMode::F32, &Device::Cpu).unwrap();
            let embeds = model.embed_ids(&IDS).unwrap();
            let want = model.forward_hidden(&embeds, 0, &mut model.new_cache()).unwrap();
            let got = lora.forward_hidden(&lora.embed_ids(&IDS).unwrap()).unwrap();
            assert!(max_abs_diff(&got, &want) < 1e-4, "{rope:?}: {}", max_abs_diff(&got, &want));
            let logits = (lora.logits(&got).unwrap(), model.logits(&want).unwrap());
            assert!(max_abs_diff(&logits.0, &logits.1) < 1e-3, "{rope:?} logits");
        }
    }

    #[test]
    fn gradients_reach_every_factor_and_merged_weights_give_the_same_forward() {
        let (mut w, config) = tiny(RopeVariant::RotateHalf, true);
        let lora = LoraLlama::from_source(&mut w, config.clone(), LoraConfig::default(), &Device::Cpu).unwrap();
        let vars = lora.trainable();
        assert_eq!(vars.len(), 2 * 7 * config.num_layers);
        // One SGD step on a next-token loss moves B off zero.
        let embeds = lora.embed_ids(&IDS[..6]).unwrap();
        let logits = lora.logits(&lora.forward_hidden(&embeds).unwrap()).unwrap().squeeze(0).unwrap();
        let target = Tensor::new(&IDS[1..], &Device::Cpu).unwrap();
        let loss = candle_nn::loss::cross_entropy(&logits, &target).unwrap();
        let grads = loss.backward().unwrap();
        for (i, v) in vars.iter().enumerate() {
            let g = grads.get(v.as_tensor()).unwrap_or_else(|| panic!("no gradient for variable {i}"));
            if i % 2 == 1 {
                // dL/dB = (α/r)·(dL/dy)ᵀ·(x·Aᵀ) ≠ 0 even at B = 0.
                assert!(g.abs().unwrap().sum_all().unwrap().to_scalar::<f32>().unwrap() > 0.0, "B {i}");
            }
            v.set(&(v.as_tensor() - (g * 0.5).unwrap()).unwrap()).unwrap();
        }
        let trained = lora.forward_hidden(&embeds).unwrap();
        let mut merged = lora.merged_weights().unwrap();
        let model = LlamaModel::from_source(&mut merged, config, WeightMode::F32, &Device::Cpu).unwrap();
        let base = LlamaModel::from_source(&mut w, lora.config().clone(), WeightMode::F32, &Device::Cpu).unwrap();
        let after = model.forward_hidden(&embeds, 0, &mut model.new_cache()).unwrap();
        let before = base.forward_hidden(&embeds, 0, &mut base.new_cache()).unwrap();
        assert!(max_abs_diff(&trained, &after) < 1e-4, "merged: {}", max_abs_diff(&trained, &after));
        assert!(max_abs_diff(&trained, &before) > 1e-3, "the step changed nothing");
        let loss_after = candle_nn::loss::cross_entropy(&lora.logits(&trained).unwrap().squeeze(0).unwrap(), &target)
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        assert!(loss_after < loss.to_scalar::<f32>().unwrap(), "the step did not lower the loss");
    }

    #[test]
    fn the_answer_loss_covers_the_answer_only_and_falls_when_trained() {
        let (mut w, config) = tiny(RopeVariant::RotateHalf, true);
        let lora = LoraLlama::from_source(&mut w, config, LoraConfig::default(), &Device::Cpu).unwrap();
        let context = lora.embed_ids(&[5, 6, 7]).unwrap();
        let (prompt, answer) = ([11u32, 12, 13], [21u32, 22, 23, 24]);
        let loss = lora.answer_loss(Some(&context), &prompt, &answer).unwrap();
        // The same number by hand: the last 4 positions of the whole sequence.
        let all = lora.embed_ids(&[5, 6, 7, 11, 12, 13, 21, 22, 23]).unwrap();
        let hidden = lora.forward_hidden(&all).unwrap().narrow(1, 5, 4).unwrap();
        let logits = lora.logits(&hidden).unwrap().squeeze(0).unwrap();
        let by_hand = candle_nn::loss::cross_entropy(&logits, &Tensor::new(&answer, &Device::Cpu).unwrap()).unwrap();
        assert!(max_abs_diff(&loss, &by_hand) < 1e-5);
        // Plain SGD on the adapters alone fits one answer.
        let first = loss.to_scalar::<f32>().unwrap();
        let vars = lora.trainable();
        for _ in 0..40 {
            let grads = lora.answer_loss(Some(&context), &prompt, &answer).unwrap().backward().unwrap();
            for v in &vars {
                let g = grads.get(v.as_tensor()).unwrap();
                v.set(&(v.as_tensor() - (g * 0.2).unwrap()).unwrap()).unwrap();
            }
        }
        let last = lora.answer_loss(Some(&context), &prompt, &answer).unwrap().to_scalar::<f32>().unwrap();
        assert!(last < 0.5 * first, "{first} → {last}");
        assert!(lora.answer_loss(None, &[], &answer).is_err() && lora.answer_loss(None, &prompt, &[]).is_err());
    }

    #[test]
    fn adapters_round_trip_through_a_file_and_foreign_ones_are_refused() {
        let (mut w, config) = tiny(RopeVariant::RotateHalf, true);
        let a = LoraLlama::from_source(&mut w, config.clone(), LoraConfig::default(), &Device::Cpu).unwrap();
        let b = LoraLlama::from_source(
            &mut w,
            config.clone(),
            LoraConfig { seed: 8, ..LoraConfig::default() },
            &Device::Cpu,
        )
        .unwrap();
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("lora.safetensors");
        for v in a.trainable() {
            v.set(&(v.as_tensor() + 0.25).unwrap()).unwrap();
        }
        a.save_adapters(&path).unwrap();
        b.load_adapters(&path).unwrap();
        for ((na, va), (nb, vb)) in a.named_vars().iter().zip(b.named_vars().iter()) {
            assert_eq!(na, nb);
            assert!(max_abs_diff(va.as_tensor(), vb.as_tensor()) == 0.0, "{na}");
        }
        assert!(a.named_vars()[0].0 == "lora.0.q_proj.a");
        // Rank 4 adapters do not load into rank 8 ones.
        let small =
            LoraLlama::from_source(&mut w, config, LoraConfig { rank: 4, ..LoraConfig::default() }, &Device::Cpu)
                .unwrap();
        small.save_adapters(&path).unwrap();
        assert!(b.load_adapters(&path).is_err());
    }

    #[test]
    fn merging_an_adapter_file_equals_the_training_models_merge_and_bad_files_are_refused() {
        for (rope, tied) in [(RopeVariant::RotateHalf, true), (RopeVariant::Interleaved, false)] {
            let (mut w, config) = tiny(rope, tied);
            let lora = LoraLlama::from_source(&mut w, config.clone(), LoraConfig::default(), &Device::Cpu).unwrap();
            for (i, v) in lora.trainable().iter().enumerate() {
                v.set(&(v.as_tensor() + 0.01 * (i % 5) as f64).unwrap()).unwrap();
            }
            let dir = tempfile::tempdir().unwrap();
            let path = dir.path().join("lora.safetensors");
            lora.save_adapters(&path).unwrap();
            let mut from_file = merge_adapters(&mut w, &config, &path).unwrap();
            let mut in_memory = lora.merged_weights().unwrap();
            let a = LlamaModel::from_source(&mut from_file, config.clone(), WeightMode::F32, &Device::Cpu).unwrap();
            let b = LlamaModel::from_source(&mut in_memory, config.clone(), WeightMode::F32, &Device::Cpu).unwrap();
            let embeds = a.embed_ids(&IDS).unwrap();
            let ha = a.forward_hidden(&embeds, 0, &mut a.new_cache()).unwrap();
            let hb = b.forward_hidden(&embeds, 0, &mut b.new_cache()).unwrap();
            assert!(max_abs_diff(&ha, &hb) < 1e-5, "{rope:?}: {}", max_abs_diff(&ha, &hb));
            let trained = lora.forward_hidden(&lora.embed_ids(&IDS).unwrap()).unwrap();
            assert!(max_abs_diff(&ha, &trained) < 1e-4, "{rope:?}: merged vs training forward");

            // A file missing one factor, one with a stray tensor, one for fewer blocks.
            let mut stored = candle_core::safetensors::load(&path, &Device::Cpu).unwrap();
            let bad = dir.path().join("bad.safetensors");
            let b0 = stored.remove("lora.1.down_proj.b").unwrap();
            candle_core::safetensors::save(&stored, &bad).unwrap();
            let err = merge_adapters(&mut w, &config, &bad).unwrap_err().to_string();
            assert!(err.contains("lora.1.down_proj.b"), "{err}");
            stored.insert("lora.1.down_proj.b".into(), b0);
            stored.insert("lora.2.q_proj.a".into(), Tensor::zeros((8, 32), DType::F32, &Device::Cpu).unwrap());
            candle_core::safetensors::save(&stored, &bad).unwrap();
            let err = merge_adapters(&mut w, &config, &bad).unwrap_err().to_string();
            assert!(err.contains("lora.2.q_proj.a"), "{err}");
            stored.remove("lora.2.q_proj.a");
            stored.remove(ALPHA_KEY);
            candle_core::safetensors::save(&stored, &bad).unwrap();
            assert!(merge_adapters(&mut w, &config, &bad).is_err(), "no α");
            std::fs::write(&bad, b"not a safetensors file").unwrap();
            assert!(merge_adapters(&mut w, &config, &bad).is_err(), "garbage");
        }
    }

    #[test]
    fn bad_checkpoints_are_refused() {
        let (mut w, mut config) = tiny(RopeVariant::RotateHalf, true);
        config.hidden_size = 40;
        assert!(LoraLlama::from_source(&mut w, config, LoraConfig::default(), &Device::Cpu).is_err());
        let (mut w, config) = tiny(RopeVariant::RotateHalf, true);
        let zero = LoraConfig { rank: 0, ..LoraConfig::default() };
        assert!(LoraLlama::from_source(&mut w, config, zero, &Device::Cpu).is_err());
    }
}
