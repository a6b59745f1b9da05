//! SwiGLU feed-forward: down(silu(gate(x)) · up(x)).

use candle_core::quantized::QMatMul;
use candle_core::{Module, Tensor};

use super::error::Result;

/// The MLP of one block.
#[derive(Debug, Clone)]
pub struct Mlp {
    /// (intermediate, d)
    gate: QMatMul,
    /// (intermediate, d)
    up: QMatMul,
    /// (d, intermediate)
    down: QMatMul,
}

impl Mlp {
    pub fn new(gate: QMatMul, up: QMatMul, down: QMatMul) -> Self {
        Self { gate, up, down }
    }

    /// `x`: (b, t, d) → (b, t, d).
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let gate = candle_nn::ops::silu(&self.gate.forward(x)?)?;
        let up = self.up.forward(x)?;
        Ok(self.down.forward(&(gate * up)?)?)
    }
}
