//! Map tokens for the LLM (fact sheet §3.1): the LLM's own GameFormer scene encoder (same code
//! as the planner's, separate weights under `map_encoder.`), a selection of its fused tokens, and
//! the Map Adapter `Linear(256 → d_llm, no bias)` under `map_adapter.`.
//!
//! Selection (`map_tokens = K`): the first K *valid* (unmasked) fused tokens in scene order, i.e.
//! the ego, the present neighbours (nearest first), the lane tokens (nearest lane first, each
//! lane's 10-point groups in order along it), then the crosswalk tokens. Rationale:
//! - Dropping padded tokens loses nothing: the reference masks them out of the LLM's attention.
//!   With K = 236 the LLM therefore sees exactly the reference's visible set.
//! - The tokens are taken after the fusion transformer, so every kept token has already attended
//!   to all valid ones; a dropped far lane still informs the near tokens.
//! - Scene order is nearest first for every element kind, so a budget keeps the closest context.
//!   Pooling (e.g. averaging groups) was not chosen: it mixes unrelated elements into one token
//!   and gives the adapter a different input distribution from the one it sees at K = 236.
//!
//! The number of tokens used varies with the scene (at most K, at least 1: the ego is never
//! masked); the suffix is computed per refresh anyway, so nothing is padded.

use candle_core::{IndexOp, Module, Tensor};
use candle_nn::{Init, Linear, VarBuilder};

use super::error::Result;
use crate::gameformer::encoder::Encoder;
use crate::gameformer::{GameFormerConfig, SceneInputs};

/// `Linear(enc_d → d_llm)` without bias, initialised U(±1/√enc_d).
#[derive(Debug, Clone)]
pub struct MapAdapter {
    linear: Linear,
}

impl MapAdapter {
    /// Reads `weight` `(llm_dim, encoder_dim)` from `vb` (a fresh `VarMap` gets the uniform
    /// initialisation above).
    pub fn load(vb: VarBuilder, encoder_dim: usize, llm_dim: usize) -> candle_core::Result<Self> {
        let bound = 1.0 / (encoder_dim as f64).sqrt();
        let weight = vb.get_with_hints((llm_dim, encoder_dim), "weight", Init::Uniform { lo: -bound, up: bound })?;
        Ok(Self { linear: Linear::new(weight, None) })
    }

    /// `(B, k, enc_d)` → `(B, k, d_llm)`.
    pub fn forward(&self, xs: &Tensor) -> candle_core::Result<Tensor> {
        self.linear.forward(xs)
    }
}

/// The scene → map-embedding path.
#[derive(Debug, Clone)]
pub struct SceneTokenizer {
    encoder: Encoder,
    adapter: MapAdapter,
    map_tokens: usize,
}

/// Map embeddings ready to splice.
#[derive(Debug, Clone)]
pub struct MapEmbeddings {
    /// `(1, k, d_llm)`, `None` when k = 0 (`map_tokens = 0`).
    pub embeddings: Option<Tensor>,
    /// Indices of the kept tokens in the encoder's unmasked encoding (the 21 actor slots, then
    /// the unmasked map tokens in scene order).
    pub kept: Vec<u32>,
    /// Valid (unmasked) tokens the scene had.
    pub valid: usize,
}

impl SceneTokenizer {
    /// Loads `map_encoder.*` and `map_adapter.*` from `vb` (the checkpoint root).
    pub fn load(
        vb: VarBuilder,
        cfg: &GameFormerConfig,
        llm_dim: usize,
        map_tokens: usize,
    ) -> candle_core::Result<Self> {
        Ok(Self {
            encoder: Encoder::load(vb.pp("map_encoder"), cfg)?,
            adapter: MapAdapter::load(vb.pp("map_adapter"), cfg.d_model, llm_dim)?,
            map_tokens,
        })
    }

    /// The selection budget K: at most this many valid fused tokens are spliced (0: none).
    pub fn map_tokens(&self) -> usize {
        self.map_tokens
    }

    /// One scene (batch 1) → selected, adapted map embeddings.
    pub fn encode(&self, inputs: &SceneInputs) -> Result<MapEmbeddings> {
        // The masked map tokens are left out before the fusion layers (the unmasked ones get
        // the values they have in the full encoding, and keep their order), so the cost
        // follows the scene instead of the padded 236.
        let out = self.encoder.forward_unmasked(
            &inputs.ego_past,
            &inputs.neighbors_past,
            &inputs.lanes,
            &inputs.crosswalks,
        )?;
        let mask = out.mask.i(0)?.to_vec1::<f32>()?;
        let valid = mask.iter().filter(|m| **m == 0.0).count();
        let kept = select_valid(&mask, self.map_tokens);
        if kept.is_empty() {
            return Ok(MapEmbeddings { embeddings: None, kept, valid });
        }
        let index = Tensor::new(kept.as_slice(), out.encoding.device())?;
        let tokens = out.encoding.index_select(&index, 1)?;
        let embeddings = self.adapter.forward(&tokens)?;
        Ok(MapEmbeddings { embeddings: Some(embeddings), kept, valid })
    }
}

/// Indices of the first `k` entries of `mask` that are 0 (valid), in order.
pub fn select_valid(mask: &[f32], k: usize) -> Vec<u32> {
    mask.iter().enumerate().filter(|(_, m)| **m == 0.0).take(k).map(|(i, _)| i as u32).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn selection_keeps_valid_tokens_in_order_up_to_k() {
        let mask = [0.0, 1.0, 0.0, 0.0, 1.0, 0.0];
        assert_eq!(select_valid(&mask, 3), vec![0, 2, 3]);
        assert_eq!(select_valid(&mask, 10), vec![0, 2, 3, 5]);
        assert!(select_valid(&mask, 0).is_empty());
    }
}
