//! Grouped-query causal self-attention with rope and a KV cache.

use candle_core::quantized::QMatMul;
use candle_core::{D, Module, Tensor};

use super::cache::KvCache;
use super::config::LlamaConfig;
use super::error::Result;
use super::rope::RopeCache;

/// Self-attention of one block.
#[derive(Debug, Clone)]
pub struct Attention {
    /// (heads·head_dim, d)
    q: QMatMul,
    /// (kv_heads·head_dim, d)
    k: QMatMul,
    /// (kv_heads·head_dim, d)
    v: QMatMul,
    /// (d, heads·head_dim)
    o: QMatMul,
    num_heads: usize,
    num_kv_heads: usize,
    head_dim: usize,
}

impl Attention {
    pub fn new(q: QMatMul, k: QMatMul, v: QMatMul, o: QMatMul, config: &LlamaConfig) -> Self {
        Self { q, k, v, o, num_heads: config.num_heads, num_kv_heads: config.num_kv_heads, head_dim: config.head_dim }
    }

    /// `x`: (b, t, d) at positions `index_pos..index_pos + t`; `mask`: additive (t, len + t) with
    /// −∞ above the causal diagonal, `None` when t = 1. Appends this block's k/v to `cache`.
    /// Returns (b, t, d).
    pub fn forward(
        &self,
        x: &Tensor,
        rope: &RopeCache,
        index_pos: usize,
        mask: Option<&Tensor>,
        layer: usize,
        cache: &mut KvCache,
    ) -> Result<Tensor> {
        let (b, t, _) = x.dims3()?;
        // (b, t, heads·hd) → (b, heads, t, hd); rope needs contiguous input.
        let split = |y: Tensor, heads: usize| -> Result<Tensor> {
            Ok(y.reshape((b, t, heads, self.head_dim))?.transpose(1, 2)?.contiguous()?)
        };
        let q = split(self.q.forward(x)?, self.num_heads)?;
        let k = split(self.k.forward(x)?, self.num_kv_heads)?;
        let v = split(self.v.forward(x)?, self.num_kv_heads)?;
        let q = rope.apply(&q, index_pos)?;
        let k = rope.apply(&k, index_pos)?;

        let (k, v) = cache.append(layer, k, v)?;
        let n_rep = self.num_heads / self.num_kv_heads;
        let k = candle_transformers::utils::repeat_kv(k, n_rep)?;
        let v = candle_transformers::utils::repeat_kv(v, n_rep)?;

        let scale = 1.0 / (self.head_dim as f64).sqrt();
        // (b, heads, t, len + t)
        let scores = (q.matmul(&k.t()?)? * scale)?;
        let scores = match mask {
            Some(mask) => scores.broadcast_add(mask)?,
            None => scores,
        };
        let probs = candle_nn::ops::softmax_last_dim(&scores)?;
        // (b, heads, t, hd) → (b, t, heads·hd)
        let out = probs.matmul(&v.contiguous()?)?.transpose(1, 2)?.reshape((b, t, self.num_heads * self.head_dim))?;
        debug_assert_eq!(out.dim(D::Minus1)?, self.num_heads * self.head_dim);
        Ok(self.o.forward(&out)?)
    }
}
