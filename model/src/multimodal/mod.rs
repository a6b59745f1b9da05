//! The multimodal LLM side (paper §4.1, fact sheet §3–§4): scene + routing instructions → the
//! 256-d instruction feature for the planner, with the Alignment heads' telemetry.
//!
//! - [`prompt`]: the ChatML template, the cacheable prefix, the `<map>` splice point and the
//!   read-out token.
//! - [`scene_tokens`]: the LLM's own GameFormer scene encoder, the map-token selection knob and
//!   the Map Adapter.
//! - [`heads`]: the Alignment Assistance and waypoint heads on the read-out hidden state.
//! - [`adapters`]: the Feature Adapter and the Alignment heads → protocol telemetry.
//! - [`checkpoint`]: their weights in one safetensors file (strict loading, saving).
//! - [`pipeline`]: [`FeaturePipeline::compute`] with prefix reuse, stage timings and spans.
//! - [`config`]: [`FeatureConfig`] (serde defaults, for the daemon's TOML).
//! - [`fingerprint`]: [`ModelFingerprint`] for the protocol.

pub mod adapters;
pub mod checkpoint;
pub mod config;
pub mod error;
pub mod fingerprint;
pub mod heads;
mod init;
pub mod pipeline;
pub mod prompt;
pub mod scene_tokens;
pub mod synthetic;

pub use checkpoint::{AdapterOrigin, AdapterWeights};
pub use config::{FeatureConfig, MAX_MAP_TOKENS, MapEncoderWidth, WeightModeSetting};
pub use error::{FeatureError, Result};
pub use fingerprint::ModelFingerprint;
pub use heads::{AlignmentHeads, AlignmentLabels, AlignmentOutputs};
pub use pipeline::{FeatureOutput, FeaturePipeline, StageTimings, TokenCounts};
pub use prompt::PromptBuilder;

#[cfg(test)]
mod tests;
