//! Typed errors of the feature pipeline.

use std::path::PathBuf;

/// Everything that can go wrong while loading or running the [`super::FeaturePipeline`].
#[derive(Debug, thiserror::Error)]
pub enum FeatureError {
    /// Loading or running the LLM failed (missing/corrupt GGUF, tokenizer, context overflow...).
    #[error(transparent)]
    Llm(#[from] crate::llm::LlmError),
    /// The scene frame failed `SceneFrame::validate` (NaN, out of range, bad padding, ...).
    #[error("invalid scene frame: {0}")]
    InvalidScene(#[source] asyncdriver_protocol::ProtocolError),
    /// The instruction text is longer than the configured bound.
    #[error("instruction text has {bytes} bytes, at most {max} are accepted")]
    InstructionTooLong {
        /// Length of the instruction text (bytes of UTF-8).
        bytes: usize,
        /// The configured bound (bytes).
        max: usize,
    },
    /// The instruction text contains a control token of the chat template.
    #[error("instruction text contains the control token {token}")]
    ControlTokenInInstruction {
        /// The special-token string found (e.g. `<|im_end|>`).
        token: String,
    },
    /// The prompt template does not fit the tokenizer.
    #[error("prompt: {0}")]
    Prompt(String),
    /// The configuration is inconsistent.
    #[error("invalid feature config: {0}")]
    Config(String),
    /// The adapter checkpoint does not exist or cannot be read.
    #[error("cannot read adapter checkpoint {path}: {source}")]
    CheckpointOpen {
        /// The checkpoint file.
        path: PathBuf,
        /// The I/O error.
        #[source]
        source: std::io::Error,
    },
    /// The adapter checkpoint is not a readable safetensors file (truncated, corrupt).
    #[error("{path} is not a readable safetensors checkpoint (corrupt or truncated?): {reason}")]
    InvalidCheckpoint {
        /// The checkpoint file.
        path: PathBuf,
        /// The parser's message.
        reason: String,
    },
    /// A tensor the pipeline needs is missing from the checkpoint.
    #[error("adapter checkpoint {path} lacks tensor '{name}'")]
    MissingTensor {
        /// The checkpoint file.
        path: PathBuf,
        /// The missing tensor's name (e.g. `feature_adapter.weight`).
        name: String,
    },
    /// The checkpoint has a tensor the pipeline does not know (a typo or another model's file).
    #[error("adapter checkpoint {path} has unexpected tensor '{name}'")]
    UnexpectedTensor {
        /// The checkpoint file.
        path: PathBuf,
        /// The unknown tensor's name.
        name: String,
    },
    /// A checkpoint tensor has the wrong shape (e.g. saved for another LLM width).
    #[error("adapter checkpoint {path}: tensor '{name}' has shape {found:?}, expected {expected:?}")]
    TensorShape {
        /// The checkpoint file.
        path: PathBuf,
        /// The tensor's name.
        name: String,
        /// Shape in the file.
        found: Vec<usize>,
        /// Shape the configured network needs.
        expected: Vec<usize>,
    },
    /// Writing the adapter checkpoint failed.
    #[error("cannot save adapter checkpoint {path}: {reason}")]
    Save {
        /// The file being written.
        path: PathBuf,
        /// What failed.
        reason: String,
    },
    /// The network produced a non-finite or implausibly large value.
    #[error("non-finite or out-of-range output in {what}")]
    BadOutput {
        /// Which output (e.g. `"feature"`, `"alignment heads"`, `"LLM hidden state"`).
        what: &'static str,
    },
    /// A candle operation of the scene encoder, adapters or heads failed.
    #[error(transparent)]
    Candle(#[from] candle_core::Error),
}

/// Result alias of the multimodal module.
pub type Result<T> = std::result::Result<T, FeatureError>;
