//! The LLM side: a llama-architecture forward built from candle's public parts.
//!
//! - [`LlamaModel`]: embeddings in, post-norm hidden states out, logits on request, KV cache.
//!   Loads GGUF (interleaved rope) and HF safetensors (rotate-half rope) through the same layers.
//! - [`LlmTokenizer`]: the GGUF's BPE tokenizer rebuilt with the `tokenizers` crate; ChatML.
//! - [`PrefixCache`]: computes a fixed prompt prefix once and reuses its KV cache.
//! - [`model_path`]: where the default model lives and the policy for tests that need it.

pub mod amx;
mod attention;
mod block;
mod cache;
mod config;
pub mod dpbf16;
pub mod elementwise;
mod error;
mod linear;
pub mod lora;
mod mlp;
mod model;
pub mod model_path;
mod prefix;
mod rope;
mod tokenizer;
mod weights;

pub use attention::Attention;
pub use block::Block;
pub use cache::KvCache;
pub use config::{LlamaConfig, RopeVariant};
pub use error::{LlmError, Result};
pub use linear::{Fused, Linear};
pub use mlp::Mlp;
pub use model::LlamaModel;
pub use prefix::PrefixCache;
pub use rope::RopeCache;
pub use tokenizer::{ChatMessage, LlmTokenizer, chatml};
pub use weights::{
    GgufWeights, MemoryWeights, SafetensorsWeights, TensorName, WeightMode, WeightSource, permute_qk_hf_to_gguf,
};
