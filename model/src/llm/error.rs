//! Typed errors of the LLM side: loading (GGUF, safetensors, config), tokenizing, running.

use std::path::PathBuf;

/// Everything that can go wrong while loading or running the LLM.
#[derive(Debug, thiserror::Error)]
pub enum LlmError {
    /// The model file (or a tokenizer/config file) does not exist or cannot be opened.
    #[error("cannot open {path}: {source}")]
    Open {
        /// The file that could not be opened.
        path: PathBuf,
        /// The I/O error of the open.
        #[source]
        source: std::io::Error,
    },
    /// Reading a file failed after it was opened.
    #[error("cannot read {path}: {source}")]
    Read {
        /// The file being read.
        path: PathBuf,
        /// The I/O error of the read.
        #[source]
        source: std::io::Error,
    },
    /// The GGUF header, metadata or tensor table could not be parsed (bad magic, cut short, ...).
    #[error("{path} is not a readable GGUF file (corrupt or truncated?): {reason}")]
    InvalidGguf {
        /// The GGUF file.
        path: PathBuf,
        /// The parser's message.
        reason: String,
    },
    /// The file ends before the data of a tensor it declares.
    #[error("{path} is truncated: tensor '{tensor}' needs bytes up to offset {needed}, file has {file_size}")]
    Truncated {
        /// The GGUF file.
        path: PathBuf,
        /// Name of the first tensor whose data lies past the end of the file.
        tensor: String,
        /// File offset (bytes) up to which that tensor's data extends.
        needed: u64,
        /// Actual file size (bytes).
        file_size: u64,
    },
    /// A safetensors file could not be parsed.
    #[error("{path} is not a readable safetensors file (corrupt or truncated?): {reason}")]
    InvalidSafetensors {
        /// The safetensors file.
        path: PathBuf,
        /// The parser's message.
        reason: String,
    },
    /// The checkpoint is not a llama-architecture model.
    #[error("unsupported architecture '{found}' (only 'llama' is supported)")]
    WrongArchitecture {
        /// The architecture the file declares (`general.architecture` or `model_type`).
        found: String,
    },
    /// A required metadata key is missing or has the wrong type.
    #[error("metadata key '{key}' is missing or invalid: {reason}")]
    Metadata {
        /// The metadata key (GGUF) or config field.
        key: String,
        /// What is wrong with it (`"missing"`, the type found, ...).
        reason: String,
    },
    /// `config.json` cannot be parsed or describes an unsupported variant.
    #[error("invalid model config {path}: {reason}")]
    Config {
        /// The `config.json` file (empty when the text was parsed without a file).
        path: PathBuf,
        /// What could not be parsed or is unsupported.
        reason: String,
    },
    /// A tensor the architecture needs is not in the checkpoint.
    #[error("tensor '{name}' is missing from the checkpoint")]
    MissingTensor {
        /// The tensor's name, followed by `in <file>` where several files are read.
        name: String,
    },
    /// A tensor is present but its shape does not fit the config.
    #[error("tensor '{name}' has shape {found:?}, expected {expected:?}")]
    TensorShape {
        /// The tensor's name.
        name: String,
        /// Shape in the checkpoint.
        found: Vec<usize>,
        /// Shape the config calls for.
        expected: Vec<usize>,
    },
    /// The weight mode cannot be used with this kind of checkpoint.
    #[error("weight mode {mode:?} is not available for {source_kind} checkpoints")]
    UnsupportedWeightMode {
        /// The requested mode.
        mode: super::WeightMode,
        /// The checkpoint format, e.g. `"safetensors"`.
        source_kind: &'static str,
    },
    /// The tokenizer described by the metadata is not one we can build faithfully.
    #[error("unsupported tokenizer: {0}")]
    UnsupportedTokenizer(String),
    /// The `tokenizers` crate failed (building, encoding or decoding).
    #[error("tokenizer error: {0}")]
    Tokenizer(String),
    /// The sequence would run past the model's context window.
    #[error("position {end} exceeds the context length {max}")]
    ContextOverflow {
        /// One past the last position the call would fill (`index_pos + t`).
        end: usize,
        /// The context length (positions the rope tables cover).
        max: usize,
    },
    /// The KV cache length and the position the caller passed disagree.
    #[error("index_pos {index_pos} does not match the KV cache length {cache_len}")]
    CachePosition {
        /// The position the caller passed.
        index_pos: usize,
        /// Positions already held by the cache.
        cache_len: usize,
    },
    /// A KV cache was built for a different model shape.
    #[error("KV cache has {found} layers, model has {expected}")]
    CacheLayers {
        /// Layers of the cache.
        found: usize,
        /// Layers of the model.
        expected: usize,
    },
    /// The input tensor does not have the shape the call expects.
    #[error("bad input shape {found:?}: {expected}")]
    InputShape {
        /// The offending dimensions (a tensor's shape, or the lengths involved).
        found: Vec<usize>,
        /// What the call expects, in words.
        expected: &'static str,
    },
    /// The CPU or the kernel lacks what a requested compute path needs.
    #[error("unsupported on this host: {0}")]
    Unsupported(String),
    /// A candle operation failed.
    #[error(transparent)]
    Candle(#[from] candle_core::Error),
}

/// Result alias for the LLM module.
pub type Result<T> = std::result::Result<T, LlmError>;
