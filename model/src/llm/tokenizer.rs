//! The model's BPE tokenizer, rebuilt from GGUF metadata with the `tokenizers` crate, and ChatML.
//!
//! candle's own GGUF tokenizer adds a prefix space (`ĠHello`) for SmolLM2, which is wrong; this
//! follows llama.cpp's `smollm` pre-tokenizer instead: split every digit on its own, then the GPT-2
//! byte-level split without a prefix space.

use std::collections::HashMap;
use std::fs::File;
use std::io::BufReader;
use std::path::Path;

use candle_core::quantized::gguf_file::{self, Value};
use tokenizers::decoders::byte_level::ByteLevel as ByteLevelDecoder;
use tokenizers::models::bpe::{BPE, Vocab};
use tokenizers::pre_tokenizers::byte_level::ByteLevel;
use tokenizers::pre_tokenizers::digits::Digits;
use tokenizers::pre_tokenizers::sequence::Sequence;
use tokenizers::{AddedToken, Tokenizer};

use super::config::gguf_string;
use super::error::{LlmError, Result};

/// llama.cpp's `llama_token_type` values that mark tokens matched verbatim in the input.
const TOKEN_TYPE_CONTROL: i64 = 3;
const TOKEN_TYPE_USER_DEFINED: i64 = 4;

/// Tokenizer of the loaded model.
#[derive(Clone)]
pub struct LlmTokenizer {
    inner: Tokenizer,
    bos_id: Option<u32>,
    eos_id: Option<u32>,
}

impl std::fmt::Debug for LlmTokenizer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("LlmTokenizer")
            .field("vocab_size", &self.vocab_size())
            .field("bos_id", &self.bos_id)
            .field("eos_id", &self.eos_id)
            .finish()
    }
}

impl LlmTokenizer {
    /// Reads only the GGUF header of `path` and builds the tokenizer from it.
    pub fn from_gguf_file(path: &Path) -> Result<Self> {
        let file = File::open(path).map_err(|source| LlmError::Open { path: path.to_path_buf(), source })?;
        let content = gguf_file::Content::read(&mut BufReader::new(file))
            .map_err(|e| LlmError::InvalidGguf { path: path.to_path_buf(), reason: e.to_string() })?;
        Self::from_gguf_metadata(&content.metadata)
    }

    /// Builds the tokenizer from `tokenizer.ggml.*` metadata (model `gpt2`, pre `smollm`).
    pub fn from_gguf_metadata(metadata: &HashMap<String, Value>) -> Result<Self> {
        let model = gguf_string(metadata, "tokenizer.ggml.model")?;
        if model != "gpt2" {
            return Err(LlmError::UnsupportedTokenizer(format!(
                "tokenizer.ggml.model = '{model}' (only byte-level BPE 'gpt2' is supported)"
            )));
        }
        // The pre-tokenizer regex differs per model family; only `smollm` is rebuilt and checked
        // against llama.cpp here, so anything else is refused rather than guessed.
        let pre = gguf_string(metadata, "tokenizer.ggml.pre")?;
        if pre != "smollm" {
            return Err(LlmError::UnsupportedTokenizer(format!(
                "tokenizer.ggml.pre = '{pre}' (only 'smollm' is supported)"
            )));
        }
        let tokens = string_array(metadata, "tokenizer.ggml.tokens")?;
        let merges = string_array(metadata, "tokenizer.ggml.merges")?;
        let token_types = int_array(metadata, "tokenizer.ggml.token_type")?;
        if token_types.len() != tokens.len() {
            return Err(LlmError::Metadata {
                key: "tokenizer.ggml.token_type".into(),
                reason: format!("{} types for {} tokens", token_types.len(), tokens.len()),
            });
        }

        let mut vocab = HashMap::with_capacity(tokens.len());
        for (id, token) in tokens.iter().enumerate() {
            let id = u32::try_from(id).map_err(|_| LlmError::Metadata {
                key: "tokenizer.ggml.tokens".into(),
                reason: "more than u32::MAX tokens".into(),
            })?;
            vocab.entry(token.to_string()).or_insert(id);
        }
        let merges = merges
            .iter()
            .map(|m| {
                m.split_once(' ').map(|(a, b)| (a.to_string(), b.to_string())).ok_or_else(|| LlmError::Metadata {
                    key: "tokenizer.ggml.merges".into(),
                    reason: format!("merge '{m}' is not two space-separated tokens"),
                })
            })
            .collect::<Result<Vec<_>>>()?;
        let bpe = BPE::builder()
            .vocab_and_merges(vocab.into_iter().collect::<Vocab>(), merges)
            .build()
            .map_err(|e| LlmError::Tokenizer(e.to_string()))?;

        let mut inner = Tokenizer::new(bpe);
        inner.with_pre_tokenizer(Some(Sequence::new(vec![
            Digits::new(true).into(),
            // add_prefix_space = false, trim_offsets = true, use_regex = true (GPT-2 split).
            ByteLevel::new(false, true, true).into(),
        ])));
        inner.with_decoder(Some(ByteLevelDecoder::default()));
        let specials: Vec<AddedToken> = tokens
            .iter()
            .zip(&token_types)
            .filter(|(_, ty)| matches!(**ty, TOKEN_TYPE_CONTROL | TOKEN_TYPE_USER_DEFINED))
            .map(|(tok, _)| AddedToken::from(tok.to_string(), true))
            .collect();
        inner.add_special_tokens(specials).map_err(|e| LlmError::Tokenizer(e.to_string()))?;

        let id_key = |key: &str| -> Result<Option<u32>> {
            match metadata.get(key) {
                None => Ok(None),
                Some(v) => {
                    v.to_u32().map(Some).map_err(|e| LlmError::Metadata { key: key.into(), reason: e.to_string() })
                }
            }
        };
        Ok(Self {
            inner,
            bos_id: id_key("tokenizer.ggml.bos_token_id")?,
            eos_id: id_key("tokenizer.ggml.eos_token_id")?,
        })
    }

    /// Loads an HF `tokenizer.json` as is. It has no bos/eos fields, so they are looked up by
    /// their ChatML names (`<|im_start|>`, `<|im_end|>`) and are `None` for other vocabularies.
    pub fn from_tokenizer_json(path: &Path) -> Result<Self> {
        let inner = Tokenizer::from_file(path).map_err(|e| LlmError::Tokenizer(format!("{}: {e}", path.display())))?;
        // Same ids as SmolLM2's GGUF metadata (bos 1 = <|im_start|>, eos 2 = <|im_end|>).
        let bos_id = inner.token_to_id("<|im_start|>");
        let eos_id = inner.token_to_id("<|im_end|>");
        Ok(Self { inner, bos_id, eos_id })
    }

    /// Token ids of `text`. Special tokens written in the text (`<|im_start|>`) become their ids;
    /// no BOS is added (SmolLM2's GGUF sets `add_bos_token = false`).
    pub fn encode(&self, text: &str) -> Result<Vec<u32>> {
        let _span = tracing::trace_span!("llm.tokenize", bytes = text.len()).entered();
        let encoding = self.inner.encode_fast(text, false).map_err(|e| LlmError::Tokenizer(e.to_string()))?;
        Ok(encoding.get_ids().to_vec())
    }

    /// Text of `ids`; special tokens are dropped when `skip_special` is set.
    pub fn decode(&self, ids: &[u32], skip_special: bool) -> Result<String> {
        self.inner.decode(ids, skip_special).map_err(|e| LlmError::Tokenizer(e.to_string()))
    }

    /// Id of a token string, added tokens included.
    pub fn token_id(&self, token: &str) -> Option<u32> {
        self.inner.token_to_id(token)
    }

    /// Vocabulary size including added tokens.
    pub fn vocab_size(&self) -> usize {
        self.inner.get_vocab_size(true)
    }

    /// Beginning-of-sequence id (`tokenizer.ggml.bos_token_id`, or `<|im_start|>` for a
    /// `tokenizer.json`); `None` when the source names none. [`Self::encode`] never adds it.
    pub fn bos_id(&self) -> Option<u32> {
        self.bos_id
    }

    /// End-of-sequence id (`tokenizer.ggml.eos_token_id`, or `<|im_end|>` for a
    /// `tokenizer.json`); `None` when the source names none.
    pub fn eos_id(&self) -> Option<u32> {
        self.eos_id
    }

    /// The underlying `tokenizers` tokenizer.
    pub fn inner(&self) -> &Tokenizer {
        &self.inner
    }
}

/// One turn of a chat.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ChatMessage {
    /// `system`, `user` or `assistant`.
    pub role: String,
    /// Text of the turn, inserted verbatim between the ChatML markers.
    pub content: String,
}

impl ChatMessage {
    /// A turn from a role and its text.
    pub fn new(role: impl Into<String>, content: impl Into<String>) -> Self {
        Self { role: role.into(), content: content.into() }
    }
}

/// Renders `messages` in ChatML: `<|im_start|>role\ncontent<|im_end|>\n` per turn, then
/// `<|im_start|>assistant\n` when `add_generation_prompt`. Unlike SmolLM2's Jinja template no
/// default system prompt is inserted: the caller decides what the model is told.
pub fn chatml(messages: &[ChatMessage], add_generation_prompt: bool) -> String {
    let mut out = String::new();
    for m in messages {
        out.push_str("<|im_start|>");
        out.push_str(&m.role);
        out.push('\n');
        out.push_str(&m.content);
        out.push_str("<|im_end|>\n");
    }
    if add_generation_prompt {
        out.push_str("<|im_start|>assistant\n");
    }
    out
}

fn array<'a>(metadata: &'a HashMap<String, Value>, key: &str) -> Result<&'a Vec<Value>> {
    match metadata.get(key) {
        Some(Value::Array(values)) => Ok(values),
        Some(other) => Err(LlmError::Metadata {
            key: key.into(),
            reason: format!("expected an array, found {:?}", other.value_type()),
        }),
        None => Err(LlmError::Metadata { key: key.into(), reason: "missing".into() }),
    }
}

fn string_array<'a>(metadata: &'a HashMap<String, Value>, key: &str) -> Result<Vec<&'a str>> {
    array(metadata, key)?
        .iter()
        .map(|v| match v {
            Value::String(s) => Ok(s.as_str()),
            other => Err(LlmError::Metadata {
                key: key.into(),
                reason: format!("expected strings, found {:?}", other.value_type()),
            }),
        })
        .collect()
}

fn int_array(metadata: &HashMap<String, Value>, key: &str) -> Result<Vec<i64>> {
    array(metadata, key)?
        .iter()
        .map(|v| match v {
            Value::I32(x) => Ok(i64::from(*x)),
            Value::U32(x) => Ok(i64::from(*x)),
            Value::I8(x) => Ok(i64::from(*x)),
            Value::U8(x) => Ok(i64::from(*x)),
            Value::I64(x) => Ok(*x),
            other => Err(LlmError::Metadata {
                key: key.into(),
                reason: format!("expected integers, found {:?}", other.value_type()),
            }),
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A toy byte-level vocabulary: the characters of "ab1 " in byte-level form plus merges.
    fn toy_metadata() -> HashMap<String, Value> {
        let tokens = ["<|endoftext|>", "<|im_start|>", "a", "b", "1", "2", "Ġ", "ab", "Ġa", "Ċ"];
        let types = [3, 3, 1, 1, 1, 1, 1, 1, 1, 1];
        let merges = ["a b", "Ġ a"];
        let mut m = HashMap::new();
        m.insert("tokenizer.ggml.model".into(), Value::String("gpt2".into()));
        m.insert("tokenizer.ggml.pre".into(), Value::String("smollm".into()));
        m.insert(
            "tokenizer.ggml.tokens".into(),
            Value::Array(tokens.iter().map(|t| Value::String(t.to_string())).collect()),
        );
        m.insert("tokenizer.ggml.token_type".into(), Value::Array(types.iter().map(|t| Value::I32(*t)).collect()));
        m.insert(
            "tokenizer.ggml.merges".into(),
            Value::Array(merges.iter().map(|t| Value::String(t.to_string())).collect()),
        );
        m.insert("tokenizer.ggml.eos_token_id".into(), Value::U32(0));
        m
    }

    #[test]
    fn toy_gguf_tokenizer_splits_digits_and_parses_specials() {
        let tok = LlmTokenizer::from_gguf_metadata(&toy_metadata()).unwrap();
        // No prefix space on the first word; digits split one by one; a special in the text.
        assert_eq!(tok.encode("ab 12").unwrap(), vec![7, 6, 4, 5]);
        assert_eq!(tok.encode("<|im_start|>ab a").unwrap(), vec![1, 7, 8]);
        assert_eq!(tok.decode(&[1, 7, 8], false).unwrap(), "<|im_start|>ab a");
        assert_eq!(tok.decode(&[1, 7, 8], true).unwrap(), "ab a");
        assert_eq!(tok.eos_id(), Some(0));
        assert_eq!(tok.bos_id(), None);
    }

    #[test]
    fn other_pre_tokenizers_are_refused() {
        let mut m = toy_metadata();
        m.insert("tokenizer.ggml.pre".into(), Value::String("llama3".into()));
        assert!(matches!(LlmTokenizer::from_gguf_metadata(&m), Err(LlmError::UnsupportedTokenizer(_))));
    }

    #[test]
    fn chatml_layout() {
        let text = chatml(&[ChatMessage::new("system", "Drive."), ChatMessage::new("user", "Go")], true);
        assert_eq!(
            text,
            "<|im_start|>system\nDrive.<|im_end|>\n<|im_start|>user\nGo<|im_end|>\n<|im_start|>assistant\n"
        );
    }
}
