//! The Adaptive Injection Block (paper §4.2, fact sheet §3.3).
//!
//! A decoder layer's query attends to the projected instruction feature of the LLM; the result,
//! scaled per head by `tanh(gate)`, is added to that layer's attention output before its first
//! LayerNorm:
//!
//! `out_h = tanh(g_h) · softmax(q_h k_hᵀ / √d_h) · v_h`, `q = W_q·query`, `k = W_k·f`, `v = W_v·f`.
//!
//! The gate is zero-initialised, so a freshly built (or re-zeroed) block adds exactly zero and the
//! planner behaves as the plain GameFormer. The block knows nothing about GameFormer: any layer
//! with a `(B, Q, d)` query can own one.
//!
//! Deviation from the reference code, on purpose: the reference's cross-attention layers add the
//! term twice (an in-place `+=` executed once inside a debug comparison and once for real); here
//! every layer adds it once. The reference also builds an unused output projection `wo`; there is
//! none here.

use candle_core::{Module, Result, Tensor};
use candle_nn::{Linear, VarBuilder};

use super::layers::{linear, softmax_last};

/// Name of the variable scope of an Adaptive Injection Block inside the layer that owns it
/// (`….injection.{wq,wk,wv}.{weight,bias}`, `….injection.gate`).
pub const INJECTION_SCOPE: &str = "injection";

/// Whether the variable `name` (a dotted path) belongs to an Adaptive Injection Block.
pub fn is_injection_variable(name: &str) -> bool {
    name.split('.').any(|part| part == INJECTION_SCOPE)
}

/// One Adaptive Injection Block.
#[derive(Debug, Clone)]
pub struct AdaptiveInjection {
    wq: Linear,
    wk: Linear,
    wv: Linear,
    /// `(1, heads, 1, 1)`, zero-initialised.
    gate: Tensor,
    heads: usize,
    head_dim: usize,
}

impl AdaptiveInjection {
    /// `d_model`: width of the query and of the output; `feature_dim`: width of the feature.
    pub fn load(vb: VarBuilder, d_model: usize, feature_dim: usize, heads: usize) -> Result<Self> {
        if heads == 0 || !d_model.is_multiple_of(heads) {
            candle_core::bail!("adaptive injection: d_model {d_model} not divisible by heads {heads}");
        }
        Ok(Self {
            wq: linear(d_model, d_model, vb.pp("wq"))?,
            wk: linear(feature_dim, d_model, vb.pp("wk"))?,
            wv: linear(feature_dim, d_model, vb.pp("wv"))?,
            gate: vb.get_with_hints((1, heads, 1, 1), "gate", candle_nn::Init::Const(0.0))?,
            heads,
            head_dim: d_model / heads,
        })
    }

    /// The per-head gate parameter `(1, heads, 1, 1)` (before `tanh`).
    pub fn gate(&self) -> &Tensor {
        &self.gate
    }

    /// query `(B, Q, d)`, feature `(B, K, d_f)` → the term to add to the attention output,
    /// `(B, Q, d)`; `None` when there is no feature (stale or no LLM), i.e. no injection.
    pub fn forward(&self, query: &Tensor, feature: Option<&Tensor>) -> Result<Option<Tensor>> {
        let Some(feature) = feature else { return Ok(None) };
        let (b, q_len, d) = query.dims3()?;
        let (fb, k_len, _) = feature.dims3()?;
        if fb != b {
            candle_core::bail!("adaptive injection: feature batch {fb} differs from query batch {b}");
        }
        let heads = |xs: Tensor, len: usize| -> Result<Tensor> {
            xs.reshape((b, len, self.heads, self.head_dim))?.transpose(1, 2)?.contiguous()
        };
        // (B, h, K, d_h)
        let v = heads(self.wv.forward(feature)?, k_len)?;
        let attended = if k_len == 1 {
            // A softmax over one key is exactly 1: every query reads v itself, and W_q/W_k
            // cannot change the output. Skip the two projections.
            v.broadcast_as((b, self.heads, q_len, self.head_dim))?
        } else {
            let q = heads(self.wq.forward(query)?, q_len)?;
            let k = heads(self.wk.forward(feature)?, k_len)?;
            let logits = (q.matmul(&k.t()?)? / (self.head_dim as f64).sqrt())?;
            softmax_last(&logits)?.matmul(&v)?
        };
        let gated = attended.broadcast_mul(&self.gate.tanh()?)?;
        Ok(Some(gated.transpose(1, 2)?.reshape((b, q_len, d))?))
    }

    /// `attention + injection` when a feature is present, `attention` unchanged otherwise.
    pub fn add_to(&self, attention: Tensor, query: &Tensor, feature: Option<&Tensor>) -> Result<Tensor> {
        match self.forward(query, feature)? {
            Some(term) => attention + term,
            None => Ok(attention),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device};
    use candle_nn::VarMap;

    #[test]
    fn injection_variables_are_recognised_by_their_scope() {
        assert!(is_injection_variable("decoder.initial.query_encoder.injection.gate"));
        assert!(is_injection_variable("planner.route_fusion.injection.wv.weight"));
        assert!(!is_injection_variable("planner.route_fusion.attention.q_proj.weight"));
        assert!(!is_injection_variable("decoder.injections_total"));
    }

    fn block(vm: &VarMap) -> AdaptiveInjection {
        AdaptiveInjection::load(VarBuilder::from_varmap(vm, DType::F32, &Device::Cpu), 8, 6, 2).unwrap()
    }

    #[test]
    fn zero_gate_adds_exact_zero_and_no_feature_adds_nothing() {
        let vm = VarMap::new();
        let b = block(&vm);
        let q = Tensor::randn(0f32, 1.0, (2, 5, 8), &Device::Cpu).unwrap();
        let f = Tensor::randn(0f32, 1.0, (2, 3, 6), &Device::Cpu).unwrap();
        let term = b.forward(&q, Some(&f)).unwrap().unwrap();
        assert_eq!(term.dims(), &[2, 5, 8]);
        assert_eq!(term.abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap(), 0.0);
        assert!(b.forward(&q, None).unwrap().is_none());
    }

    #[test]
    fn single_key_shortcut_equals_full_attention() {
        let vm = VarMap::new();
        let b = block(&vm);
        vm.data().lock().unwrap()["gate"]
            .set(&Tensor::new(&[0.5f32, -1.0], &Device::Cpu).unwrap().reshape((1, 2, 1, 1)).unwrap())
            .unwrap();
        let q = Tensor::randn(0f32, 1.0, (1, 4, 8), &Device::Cpu).unwrap();
        let f = Tensor::randn(0f32, 1.0, (1, 1, 6), &Device::Cpu).unwrap();
        let short = b.forward(&q, Some(&f)).unwrap().unwrap();
        // Two identical keys give the same attention result as one, through the full path.
        let f2 = Tensor::cat(&[&f, &f], 1).unwrap();
        let full = b.forward(&q, Some(&f2)).unwrap().unwrap();
        let diff = (short.clone() - full).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
        assert!(diff < 1e-6, "{diff}");
        assert!(short.abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap() > 0.0);
    }
}
