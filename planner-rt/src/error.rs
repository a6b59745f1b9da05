//! Errors of the planner library.

use std::path::PathBuf;

/// Why the network cannot be loaded or cannot plan.
#[derive(Debug, thiserror::Error)]
pub enum NetworkError {
    #[error("{path}: {source}")]
    Io { path: PathBuf, source: std::io::Error },
    #[error("{path}: not a readable safetensors file: {source}")]
    Corrupted { path: PathBuf, source: candle_core::Error },
    #[error("{path}: weights do not fit the configuration: {source}")]
    Mismatch { path: PathBuf, source: candle_core::Error },
    #[error("no GameFormer configuration (gameformer.json, config.json or config.toml) in {dir}")]
    NoConfig { dir: PathBuf },
    #[error("{path}: {reason}")]
    BadConfig { path: PathBuf, reason: String },
    #[error(transparent)]
    Config(#[from] asyncdriver_model::gameformer::ConfigError),
    #[error("building the network: {0}")]
    Build(candle_core::Error),
    #[error("forward pass: {0}")]
    Forward(candle_core::Error),
    #[error("instruction feature has {got} values, the network expects {expected}")]
    FeatureWidth { got: usize, expected: usize },
    #[error("instruction feature has a non-finite value")]
    FeatureNotFinite,
    #[error("the network's plan has a non-finite value")]
    PlanNotFinite,
}
