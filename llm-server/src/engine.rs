//! [`FeatureEngine`]: what the daemon needs from the feature computation.
//!
//! The daemon loop is written against this trait so that scheduling, instruction handling and
//! publishing are tested without loading an LLM; the shipped binary only ever uses the real
//! [`asyncdriver_model::multimodal::FeaturePipeline`] (see [`crate::pipeline`]).

use asyncdriver_protocol::dims::FEATURE_DIM;
use asyncdriver_protocol::{AlignmentTelemetry, SceneFrame};
use std::time::Duration;

/// Wall time of each stage of one computation (zero where an engine has no such stage).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Stages {
    /// Tokenising the instruction text of the prompt.
    pub tokenize: Duration,
    /// Building the scene tensors and running the map encoder (the map tokens).
    pub scene_encode: Duration,
    /// The LLM forward over the prompt (the suffix after the cached prefix, when cached).
    pub prefill: Duration,
    /// The Feature Adapter and Alignment heads on the read-out hidden state.
    pub adapters: Duration,
}

/// One computed feature.
#[derive(Debug, Clone)]
pub struct EngineOutput {
    /// `(FEATURE_DIM)`: the Feature Adapter's output.
    pub feature: [f32; FEATURE_DIM],
    /// The Alignment heads' outputs, when the engine has them.
    pub alignment: Option<AlignmentTelemetry>,
    /// Where the computation's time went.
    pub stages: Stages,
}

/// Why a computation failed; decides what the daemon does next.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum EngineError {
    /// The scene was refused (invalid content): skip it, keep the previous feature.
    #[error("scene refused: {0}")]
    Scene(String),
    /// The instruction text was refused (too long, a control token): drop the operator's
    /// free text and retry with the routing instruction.
    #[error("instruction refused: {0}")]
    Instruction(String),
    /// Anything else (numerical failure, non-finite output): skip this computation.
    #[error("computation failed: {0}")]
    Compute(String),
}

/// The feature computation as the daemon drives it.
pub trait FeatureEngine {
    /// The feature for `frame` with `instruction` as the navigation text.
    fn compute(&mut self, frame: &SceneFrame, instruction: &str) -> Result<EngineOutput, EngineError>;
    /// Identity of the weights and the knobs that change the output (published with features).
    fn fingerprint(&self) -> u64;
    /// Human-readable model name (published, cut to the protocol's capacity).
    fn name(&self) -> &str;
}
