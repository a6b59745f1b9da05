//! Grouped-query causal self-attention with rope and a KV cache.

use candle_core::{D, Tensor};

use super::cache::KvCache;
use super::config::LlamaConfig;
use super::error::Result;
use super::linear::{Fused, Linear};
use super::rope::RopeCache;

/// Self-attention of one block.
#[derive(Debug, Clone)]
pub struct Attention {
    /// [q | k | v]: (heads·head_dim, d), (kv_heads·head_dim, d), (kv_heads·head_dim, d).
    qkv: Fused,
    /// (d, heads·head_dim)
    o: Linear,
    num_heads: usize,
    num_kv_heads: usize,
    head_dim: usize,
}

impl Attention {
    /// Builds the attention from its projections, each (out, in) as loaded: `q`
    /// (heads·head_dim, d), `k` and `v` (kv_heads·head_dim, d), `o` (d, heads·head_dim);
    /// q, k and v are joined into one product where their kinds allow ([`Fused::new`]).
    pub fn new(q: Linear, k: Linear, v: Linear, o: Linear, config: &LlamaConfig) -> Result<Self> {
        Ok(Self {
            qkv: Fused::new(vec![q, k, v])?,
            o,
            num_heads: config.num_heads,
            num_kv_heads: config.num_kv_heads,
            head_dim: config.head_dim,
        })
    }

    /// `x`: (b, t, d) at positions `index_pos..index_pos + t`; `mask`: additive (t, len + t) with
    /// −∞ above the causal diagonal, `None` when t = 1. Appends this block's k/v to `cache`.
    /// Returns (b, t, d), or (b, 1, d) for the last position alone when `last_only` (its keys
    /// and values are still those of all t positions; no mask is needed for the last query).
    #[allow(clippy::too_many_arguments)]
    pub fn forward(
        &self,
        x: &Tensor,
        rope: &RopeCache,
        index_pos: usize,
        mask: Option<&Tensor>,
        layer: usize,
        cache: &mut KvCache,
        last_only: bool,
    ) -> Result<Tensor> {
        let (b, t, _) = x.dims3()?;
        // (b, t, heads·hd) → (b, heads, t, hd); rope needs contiguous input.
        let split = |y: &Tensor, heads: usize| -> Result<Tensor> {
            let t = y.dim(1)?;
            Ok(y.reshape((b, t, heads, self.head_dim))?.transpose(1, 2)?.contiguous()?)
        };
        let [q, k, v]: [Tensor; 3] =
            self.qkv.forward(x)?.try_into().map_err(|_| candle_core::Error::Msg("qkv has three parts".into()))?;
        let (q, q_pos) = if last_only && t > 1 { (q.narrow(1, t - 1, 1)?, index_pos + t - 1) } else { (q, index_pos) };
        let q = rope.apply(&split(&q, self.num_heads)?, q_pos)?;
        let k = rope.apply(&split(&k, self.num_kv_heads)?, index_pos)?;
        let v = split(&v, self.num_kv_heads)?;

        let (k, v) = cache.append(layer, k, v)?;
        let n_rep = self.num_heads / self.num_kv_heads;
        let k = candle_transformers::utils::repeat_kv(k, n_rep)?;
        let v = candle_transformers::utils::repeat_kv(v, n_rep)?;

        let scale = 1.0 / (self.head_dim as f64).sqrt();
        // (b, heads, t_q, len + t)
        let scores = (q.matmul(&k.t()?)? * scale)?;
        let scores = match mask {
            Some(mask) if !last_only => scores.broadcast_add(mask)?,
            _ => scores,
        };
        let probs = super::elementwise::softmax_last_dim(&scores)?;
        let t_q = probs.dim(2)?;
        // (b, heads, t_q, hd) → (b, t_q, heads·hd)
        let out = probs.matmul(&v.contiguous()?)?.transpose(1, 2)?.reshape((b, t_q, self.num_heads * self.head_dim))?;
        debug_assert_eq!(out.dim(D::Minus1)?, self.num_heads * self.head_dim);
        self.o.forward(&out)
    }
}
