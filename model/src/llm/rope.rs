//! Rotary position embedding: one cos/sin table, applied in either layout.

use candle_core::{DType, Device, Tensor};

use super::config::{LlamaConfig, RopeVariant};
use super::error::{LlmError, Result};

/// Precomputed cos/sin for every position of the context window.
#[derive(Debug, Clone)]
pub struct RopeCache {
    /// (max_position, head_dim / 2)
    cos: Tensor,
    /// (max_position, head_dim / 2)
    sin: Tensor,
    variant: RopeVariant,
    max_position: usize,
}

impl RopeCache {
    /// Angles θ_{p,i} = p · base^(−2i / head_dim) for positions p < `max_position`.
    pub fn new(config: &LlamaConfig, device: &Device) -> Result<Self> {
        let half = config.head_dim / 2;
        let inv_freq: Vec<f32> =
            (0..half).map(|i| 1.0 / config.rope_theta.powf(2.0 * i as f32 / config.head_dim as f32)).collect();
        let inv_freq = Tensor::from_vec(inv_freq, (1, half), device)?;
        let positions = Tensor::arange(0u32, config.max_position as u32, device)?
            .to_dtype(DType::F32)?
            .reshape((config.max_position, 1))?;
        let angles = positions.broadcast_mul(&inv_freq)?;
        Ok(Self { cos: angles.cos()?, sin: angles.sin()?, variant: config.rope, max_position: config.max_position })
    }

    /// Rotates q or k.
    ///
    /// `x`: (b, heads, t, head_dim), contiguous; positions `index_pos .. index_pos + t`.
    /// Returns the same shape.
    pub fn apply(&self, x: &Tensor, index_pos: usize) -> Result<Tensor> {
        let (_, _, t, _) = x.dims4()?;
        if index_pos + t > self.max_position {
            return Err(LlmError::ContextOverflow { end: index_pos + t, max: self.max_position });
        }
        let cos = self.cos.narrow(0, index_pos, t)?;
        let sin = self.sin.narrow(0, index_pos, t)?;
        Ok(match self.variant {
            RopeVariant::Interleaved => candle_nn::rotary_emb::rope_i(x, &cos, &sin)?,
            RopeVariant::RotateHalf => candle_nn::rotary_emb::rope(x, &cos, &sin)?,
        })
    }

    /// `(cos, sin)` rows for positions `index_pos..index_pos + t`, each (t, head_dim / 2).
    pub fn tables(&self, index_pos: usize, t: usize) -> Result<(Tensor, Tensor)> {
        if index_pos + t > self.max_position {
            return Err(LlmError::ContextOverflow { end: index_pos + t, max: self.max_position });
        }
        Ok((self.cos.narrow(0, index_pos, t)?, self.sin.narrow(0, index_pos, t)?))
    }

    /// The q/k layout the tables rotate.
    pub fn variant(&self) -> RopeVariant {
        self.variant
    }

    /// Longest sequence the table covers.
    pub fn max_position(&self) -> usize {
        self.max_position
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn config(rope: RopeVariant) -> LlamaConfig {
        LlamaConfig {
            vocab_size: 8,
            hidden_size: 8,
            intermediate_size: 16,
            num_layers: 1,
            num_heads: 2,
            num_kv_heads: 1,
            head_dim: 4,
            rope_theta: 10_000.0,
            rms_norm_eps: 1e-5,
            max_position: 16,
            rope,
        }
    }

    #[test]
    fn position_zero_is_identity_and_norm_is_kept() {
        let dev = Device::Cpu;
        for variant in [RopeVariant::Interleaved, RopeVariant::RotateHalf] {
            let rope = RopeCache::new(&config(variant), &dev).unwrap();
            let x = Tensor::arange(0f32, 8.0, &dev).unwrap().reshape((1, 1, 2, 4)).unwrap();
            let y = rope.apply(&x, 0).unwrap();
            let first: Vec<f32> = y.get(0).unwrap().get(0).unwrap().get(0).unwrap().to_vec1().unwrap();
            assert_eq!(first, vec![0., 1., 2., 3.]);
            // A rotation keeps each row's length.
            let nx = x.sqr().unwrap().sum_all().unwrap().to_scalar::<f32>().unwrap();
            let ny = y.sqr().unwrap().sum_all().unwrap().to_scalar::<f32>().unwrap();
            assert!((nx - ny).abs() < 1e-4);
        }
    }

    #[test]
    fn interleaved_pairs_adjacent_dims() {
        // Only dim 0 set: interleaved rope mixes it into dim 1, rotate-half into dim 2.
        let dev = Device::Cpu;
        let x = Tensor::from_vec(vec![1f32, 0., 0., 0.], (1, 1, 1, 4), &dev).unwrap();
        let at = |variant| {
            let rope = RopeCache::new(&config(variant), &dev).unwrap();
            rope.apply(&x, 1).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap()
        };
        let i = at(RopeVariant::Interleaved);
        let h = at(RopeVariant::RotateHalf);
        assert!(i[1].abs() > 0.5 && i[2] == 0.0, "{i:?}");
        assert!(h[2].abs() > 0.5 && h[1] == 0.0, "{h:?}");
    }

    #[test]
    fn overflow_is_an_error() {
        let dev = Device::Cpu;
        let rope = RopeCache::new(&config(RopeVariant::Interleaved), &dev).unwrap();
        let x = Tensor::zeros((1, 1, 4, 4), DType::F32, &dev).unwrap();
        assert!(matches!(rope.apply(&x, 14), Err(LlmError::ContextOverflow { end: 18, max: 16 })));
    }
}
