//! Errors of the planner library.

use std::path::PathBuf;

/// Why the network cannot be loaded or cannot plan.
#[derive(Debug, thiserror::Error)]
pub enum NetworkError {
    /// The weights or configuration file could not be read.
    #[error("{path}: {source}")]
    Io {
        /// File that failed to read.
        path: PathBuf,
        /// Underlying I/O error.
        source: std::io::Error,
    },
    /// The weights file is not a parseable safetensors file (truncated or garbled header or
    /// tensor table).
    #[error("{path}: not a readable safetensors file: {source}")]
    Corrupted {
        /// Weights file.
        path: PathBuf,
        /// Parse error from candle.
        source: candle_core::Error,
    },
    /// A variable the configuration needs is absent from the file or has another shape, or
    /// an injection gate is not finite.
    #[error("{path}: weights do not fit the configuration: {source}")]
    Mismatch {
        /// Weights file.
        path: PathBuf,
        /// Lookup error naming the variable.
        source: candle_core::Error,
    },
    /// None of `network::CONFIG_FILE_NAMES` exists next to the weights.
    #[error("no GameFormer configuration (gameformer.json, config.json or config.toml) in {dir}")]
    NoConfig {
        /// Directory that was searched (the weights file's parent).
        dir: PathBuf,
    },
    /// A configuration file exists but does not parse as a `GameFormerConfig`.
    #[error("{path}: {reason}")]
    BadConfig {
        /// Configuration file.
        path: PathBuf,
        /// JSON or TOML parser message.
        reason: String,
    },
    /// The configuration parsed but fails `GameFormerConfig::validate`.
    #[error(transparent)]
    Config(#[from] asyncdriver_model::gameformer::ConfigError),
    /// Building randomly initialised weights ([`PlanningNetwork::fresh`]) failed.
    ///
    /// [`PlanningNetwork::fresh`]: crate::network::PlanningNetwork::fresh
    #[error("building the network: {0}")]
    Build(candle_core::Error),
    /// Building the input tensors or running the forward pass failed.
    #[error("forward pass: {0}")]
    Forward(candle_core::Error),
    /// The instruction feature's length differs from the configuration's `feature_dim`.
    #[error("instruction feature has {got} values, the network expects {expected}")]
    FeatureWidth {
        /// Length of the feature passed in.
        got: usize,
        /// `feature_dim` of the network.
        expected: usize,
    },
    /// The instruction feature holds a NaN or infinity.
    #[error("instruction feature has a non-finite value")]
    FeatureNotFinite,
    /// The network's output plan holds a NaN or infinity.
    #[error("the network's plan has a non-finite value")]
    PlanNotFinite,
}
