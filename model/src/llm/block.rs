//! One pre-norm transformer block: x + attn(norm(x)), then h + mlp(norm(h)).

use candle_core::Tensor;

use super::attention::Attention;
use super::cache::KvCache;
use super::error::Result;
use super::mlp::Mlp;
use super::rope::RopeCache;

/// A transformer block.
#[derive(Debug, Clone)]
pub struct Block {
    /// (d) RMSNorm scale before attention.
    attn_norm: Tensor,
    attention: Attention,
    /// (d) RMSNorm scale before the MLP.
    ffn_norm: Tensor,
    mlp: Mlp,
    rms_norm_eps: f32,
}

impl Block {
    /// Assembles a block from its RMSNorm scales `attn_norm` and `ffn_norm` (d each), its
    /// attention and MLP, and the RMSNorm ε.
    pub fn new(attn_norm: Tensor, attention: Attention, ffn_norm: Tensor, mlp: Mlp, rms_norm_eps: f32) -> Self {
        Self { attn_norm, attention, ffn_norm, mlp, rms_norm_eps }
    }

    /// `x`: (b, t, d) → (b, t, d), or (b, 1, d) for the last position alone when `last_only`
    /// (the cache still gets all t positions); see [`Attention::forward`] for the other arguments.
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
        let _span = tracing::trace_span!("llm.block", layer).entered();
        let normed = candle_nn::ops::rms_norm(x, &self.attn_norm, self.rms_norm_eps)?;
        let attn = self.attention.forward(&normed, rope, index_pos, mask, layer, cache, last_only)?;
        let t = x.dim(1)?;
        let residual = if last_only && t > 1 { x.narrow(1, t - 1, 1)? } else { x.clone() };
        let h = (residual + attn)?;
        let normed = candle_nn::ops::rms_norm(&h, &self.ffn_norm, self.rms_norm_eps)?;
        Ok((&h + self.mlp.forward(&normed)?)?)
    }
}
