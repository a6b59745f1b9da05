//! GameFormer (Huang et al., ICCV 2023) as AsyncDriver uses it, with the Adaptive Injection
//! Block in every decoder transformer (AsyncDriver fact sheet §2, §3.3).
//!
//! One plain module per network piece, each built by `load(vb, cfg)` from a [`VarBuilder`], so
//! the same code runs inference from safetensors and training from a `VarMap`:
//!
//! - [`config`]: sizes ([`GameFormerConfig::paper`], [`GameFormerConfig::cpu_default`]).
//! - [`inputs`]: [`SceneInputs`] from protocol `SceneFrame`s.
//! - [`encoder`]: LSTM agent encoders, vector map encoders, fusion transformer ([`lstm`]: the
//!   LSTM with a fused CPU cell).
//! - [`decoder`]: level-0 and interaction levels with GMM heads.
//! - [`planner`]: route cross-attention and plan MLP.
//! - [`injection`]: the Adaptive Injection Block, usable by any decoder layer.
//! - [`loss`]: level-k GMM and planning losses.
//!
//! Shapes: B batch, N = 1 + predicted neighbours decoded agents (ego first), M modes, T = 80
//! future steps at 10 Hz, d model width.
//!
//! [`VarBuilder`]: candle_nn::VarBuilder

pub mod config;
pub mod decoder;
pub mod encoder;
pub mod injection;
pub mod inputs;
pub mod layers;
pub mod loss;
pub mod lstm;
pub mod model;
pub mod planner;

pub use config::{ConfigError, GameFormerConfig};
pub use injection::{AdaptiveInjection, is_injection_variable};
pub use inputs::SceneInputs;
pub use loss::{LossBreakdown, Targets, gameformer_loss};
pub use model::{GameFormer, GameFormerOutput, LevelPrediction};

#[cfg(test)]
mod tests;
