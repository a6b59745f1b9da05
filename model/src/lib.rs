//! Network code shared by both daemons and training (candle).
//!
//! - `llm`: a llama-architecture forward that takes input embeddings and returns post-norm
//!   hidden states, GGUF and safetensors loading, the GGUF tokenizer.
//! - `gameformer`: the GameFormer scene encoder, decoder levels, planning head and the Adaptive
//!   Injection Block.
//! - `multimodal`: the LLM feature pipeline (prompt with spliced map tokens, adapters, heads).

#![warn(missing_docs)]

pub mod gameformer;
pub mod llm;
pub mod multimodal;
