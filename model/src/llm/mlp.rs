//! SwiGLU feed-forward: down(silu(gate(x)) · up(x)).

use candle_core::Tensor;

use super::elementwise;
use super::error::Result;
use super::linear::{Fused, Linear};

/// The MLP of one block.
#[derive(Debug, Clone)]
pub struct Mlp {
    /// [gate | up]: (intermediate, d) each.
    gate_up: Fused,
    /// (d, intermediate)
    down: Linear,
}

impl Mlp {
    /// Builds the MLP from its projections: `gate` and `up` (intermediate, d), `down`
    /// (d, intermediate); gate and up are joined into one product where their kinds allow.
    pub fn new(gate: Linear, up: Linear, down: Linear) -> Result<Self> {
        Ok(Self { gate_up: Fused::new(vec![gate, up])?, down })
    }

    /// `x`: (b, t, d) → (b, t, d).
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let hidden = match &self.gate_up {
            // One product [gate | up] → one fused pass.
            Fused::Joined { linear, .. } => elementwise::swiglu(&linear.forward(x)?)?,
            Fused::Parts(_) => {
                let [gate, up]: [Tensor; 2] = self
                    .gate_up
                    .forward(x)?
                    .try_into()
                    .map_err(|_| candle_core::Error::Msg("gate/up has two parts".into()))?;
                (candle_nn::ops::silu(&gate)? * up)?
            }
        };
        self.down.forward(&hidden)
    }
}
