//! Prefix reuse: the fixed start of a prompt is run once and its KV cache shared by every refresh.

use candle_core::Tensor;

use super::cache::KvCache;
use super::error::{LlmError, Result};
use super::model::LlamaModel;

/// The KV cache (and hidden states) of a fixed prompt prefix.
#[derive(Debug, Clone)]
pub struct PrefixCache {
    ids: Vec<u32>,
    cache: KvCache,
    /// (1, prefix_len, d) post-norm hidden states of the prefix.
    hidden: Tensor,
}

impl PrefixCache {
    /// Runs `prefix_ids` (at least one token) through `model` from position 0.
    pub fn new(model: &LlamaModel, prefix_ids: &[u32]) -> Result<Self> {
        if prefix_ids.is_empty() {
            return Err(LlmError::InputShape { found: vec![0], expected: "a non-empty prefix" });
        }
        let _span = tracing::debug_span!("llm.prefix", len = prefix_ids.len()).entered();
        let mut cache = model.new_cache();
        let embeds = model.embed_ids(prefix_ids)?;
        let hidden = model.forward_hidden(&embeds, 0, &mut cache)?;
        Ok(Self { ids: prefix_ids.to_vec(), cache, hidden })
    }

    /// Token ids of the prefix.
    pub fn ids(&self) -> &[u32] {
        &self.ids
    }

    /// Number of cached positions.
    pub fn len(&self) -> usize {
        self.ids.len()
    }

    /// Never true: a prefix has at least one token.
    pub fn is_empty(&self) -> bool {
        self.ids.is_empty()
    }

    /// Post-norm hidden states of the prefix, (1, prefix_len, d).
    pub fn hidden(&self) -> &Tensor {
        &self.hidden
    }

    /// Whether a prompt starts with this prefix, i.e. whether the cache can serve it.
    pub fn serves(&self, prompt_ids: &[u32]) -> bool {
        prompt_ids.starts_with(&self.ids)
    }

    /// Runs `suffix_embeds` (1, s, d) after the cached prefix; returns the suffix's post-norm
    /// hidden states (1, s, d) and the extended cache (the prefix cache itself is untouched).
    pub fn forward_suffix(&self, model: &LlamaModel, suffix_embeds: &Tensor) -> Result<(Tensor, KvCache)> {
        let mut cache = self.cache.clone();
        let hidden = model.forward_hidden(suffix_embeds, self.len(), &mut cache)?;
        Ok((hidden, cache))
    }

    /// [`Self::forward_suffix`] returning the last position's hidden state only, (1, 1, d)
    /// (see [`LlamaModel::forward_last_hidden`]).
    pub fn forward_suffix_last(&self, model: &LlamaModel, suffix_embeds: &Tensor) -> Result<(Tensor, KvCache)> {
        let mut cache = self.cache.clone();
        let hidden = model.forward_last_hidden(suffix_embeds, self.len(), &mut cache)?;
        Ok((hidden, cache))
    }

    /// [`Self::forward_suffix`] for a full prompt given as ids that must start with the prefix.
    pub fn forward_prompt(&self, model: &LlamaModel, prompt_ids: &[u32]) -> Result<(Tensor, KvCache)> {
        if !self.serves(prompt_ids) || prompt_ids.len() == self.len() {
            return Err(LlmError::InputShape {
                found: vec![prompt_ids.len()],
                expected: "prompt ids that extend the cached prefix",
            });
        }
        let suffix = model.embed_ids(&prompt_ids[self.len()..])?;
        self.forward_suffix(model, &suffix)
    }
}
