//! Llama hyper-parameters, read from GGUF metadata (`llama.*` keys) or an HF `config.json`.

use std::collections::HashMap;
use std::path::Path;

use candle_core::quantized::gguf_file::Value;
use serde::Deserialize;

use super::error::{LlmError, Result};

/// Which rotary-embedding layout the q/k projections were stored for.
///
/// Both are the same rotation; they differ in which pairs of head dimensions rotate together.
/// llama.cpp's converter permutes the q/k rows so that interleaved rope on a GGUF checkpoint equals
/// rotate-half rope on the original HF checkpoint.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RopeVariant {
    /// Pairs (2i, 2i+1) rotate together (GGUF / llama.cpp layout), `candle_nn::rotary_emb::rope_i`.
    Interleaved,
    /// Pairs (i, i + head_dim/2) rotate together (HF layout), `candle_nn::rotary_emb::rope`.
    RotateHalf,
}

/// Upper bounds of what a header may declare, well above every published llama-family model
/// (Llama 3.1 405B: context 131 072, 126 blocks, width 16 384, feed-forward 53 248, 128 heads,
/// vocabulary 128 256).
pub const MAX_CONTEXT: usize = 1 << 20;
/// See [`MAX_CONTEXT`].
pub const MAX_LAYERS: usize = 1024;
/// See [`MAX_CONTEXT`] (hidden and feed-forward width).
pub const MAX_WIDTH: usize = 1 << 18;
/// See [`MAX_CONTEXT`].
pub const MAX_HEADS: usize = 1024;
/// See [`MAX_CONTEXT`].
pub const MAX_VOCAB: usize = 1 << 22;

/// Shape and numerics of a llama-architecture model.
#[derive(Debug, Clone, PartialEq)]
pub struct LlamaConfig {
    /// Number of token embeddings (rows of the embedding table).
    pub vocab_size: usize,
    /// Model width d.
    pub hidden_size: usize,
    /// Width of the SwiGLU MLP.
    pub intermediate_size: usize,
    /// Number of transformer blocks.
    pub num_layers: usize,
    /// Number of query heads.
    pub num_heads: usize,
    /// Number of key/value heads (grouped-query attention when < `num_heads`).
    pub num_kv_heads: usize,
    /// Width of one head; `hidden_size / num_heads` for every model we load.
    pub head_dim: usize,
    /// Rope base frequency θ.
    pub rope_theta: f32,
    /// ε inside every RMSNorm.
    pub rms_norm_eps: f32,
    /// Longest sequence (prefix + new tokens) the rope cache covers.
    pub max_position: usize,
    /// Rope layout of the q/k weights.
    pub rope: RopeVariant,
}

impl LlamaConfig {
    /// Checks the relations the layer code relies on.
    pub fn validate(&self) -> Result<()> {
        let bad = |reason: String| LlmError::Metadata { key: "config".into(), reason };
        if self.num_heads == 0 || self.num_kv_heads == 0 || self.num_layers == 0 {
            return Err(bad("head and layer counts must be positive".into()));
        }
        if !self.num_heads.is_multiple_of(self.num_kv_heads) {
            return Err(bad(format!(
                "{} query heads are not a multiple of {} kv heads",
                self.num_heads, self.num_kv_heads
            )));
        }
        if self.head_dim * self.num_heads != self.hidden_size || !self.head_dim.is_multiple_of(2) {
            return Err(bad(format!(
                "head_dim {} × {} heads must equal hidden size {} (and head_dim be even)",
                self.head_dim, self.num_heads, self.hidden_size
            )));
        }
        if self.max_position == 0 {
            return Err(bad("context length must be positive".into()));
        }
        // Sizes come from the file; memory is allocated from them (the rope cache covers the
        // whole context, the block list every layer) before any tensor is read. A corrupt header
        // must fail here, not abort the process on an impossible allocation.
        let limits = [
            ("context length", self.max_position, MAX_CONTEXT),
            ("block count", self.num_layers, MAX_LAYERS),
            ("hidden size", self.hidden_size, MAX_WIDTH),
            ("feed-forward size", self.intermediate_size, MAX_WIDTH),
            ("head count", self.num_heads, MAX_HEADS),
            ("vocabulary", self.vocab_size, MAX_VOCAB),
        ];
        for (what, value, max) in limits {
            if value > max {
                return Err(bad(format!("{what} {value} is beyond any llama-family model (at most {max})")));
            }
        }
        if !self.rope_theta.is_finite() || self.rope_theta <= 0.0 {
            return Err(bad(format!("rope base {} must be finite and positive", self.rope_theta)));
        }
        if !self.rms_norm_eps.is_finite() || self.rms_norm_eps < 0.0 {
            return Err(bad(format!("RMSNorm ε {} must be finite and non-negative", self.rms_norm_eps)));
        }
        Ok(())
    }

    /// Reads the `llama.*` keys of a GGUF file. `vocab_size` comes from the embedding table
    /// because not every converter writes `llama.vocab_size`.
    pub fn from_gguf_metadata(metadata: &HashMap<String, Value>, vocab_size: usize) -> Result<Self> {
        let arch = gguf_string(metadata, "general.architecture")?;
        if arch != "llama" {
            return Err(LlmError::WrongArchitecture { found: arch });
        }
        let hidden_size = gguf_usize(metadata, "llama.embedding_length")?;
        let num_heads = gguf_usize(metadata, "llama.attention.head_count")?;
        let num_kv_heads = match metadata.get("llama.attention.head_count_kv") {
            Some(_) => gguf_usize(metadata, "llama.attention.head_count_kv")?,
            None => num_heads,
        };
        let head_dim = match metadata.get("llama.rope.dimension_count") {
            Some(_) => gguf_usize(metadata, "llama.rope.dimension_count")?,
            None => hidden_size / num_heads.max(1),
        };
        // llama.cpp's defaults when a converter leaves the key out.
        const DEFAULT_ROPE_THETA: f32 = 10_000.0;
        const DEFAULT_RMS_EPS: f32 = 1e-5;
        let rope_theta = match metadata.get("llama.rope.freq_base") {
            Some(_) => gguf_f32(metadata, "llama.rope.freq_base")?,
            None => DEFAULT_ROPE_THETA,
        };
        let rms_norm_eps = match metadata.get("llama.attention.layer_norm_rms_epsilon") {
            Some(_) => gguf_f32(metadata, "llama.attention.layer_norm_rms_epsilon")?,
            None => DEFAULT_RMS_EPS,
        };
        let config = Self {
            vocab_size,
            hidden_size,
            intermediate_size: gguf_usize(metadata, "llama.feed_forward_length")?,
            num_layers: gguf_usize(metadata, "llama.block_count")?,
            num_heads,
            num_kv_heads,
            head_dim,
            rope_theta,
            rms_norm_eps,
            max_position: gguf_usize(metadata, "llama.context_length")?,
            rope: RopeVariant::Interleaved,
        };
        config.validate()?;
        Ok(config)
    }

    /// Parses an HF `config.json` (`LlamaForCausalLM`).
    pub fn from_hf_json(path: &Path) -> Result<Self> {
        let text =
            std::fs::read_to_string(path).map_err(|source| LlmError::Open { path: path.to_path_buf(), source })?;
        Self::from_hf_json_str(&text).map_err(|err| match err {
            LlmError::Config { reason, .. } => LlmError::Config { path: path.to_path_buf(), reason },
            other => other,
        })
    }

    /// Parses the text of an HF `config.json`; errors carry an empty path.
    pub fn from_hf_json_str(text: &str) -> Result<Self> {
        let config_err = |reason: String| LlmError::Config { path: Default::default(), reason };
        let hf: HfLlamaConfig = serde_json::from_str(text).map_err(|e| config_err(e.to_string()))?;
        if let Some(model_type) = &hf.model_type
            && model_type != "llama"
        {
            return Err(LlmError::WrongArchitecture { found: model_type.clone() });
        }
        if let Some(scaling) = &hf.rope_scaling
            && !scaling.is_null()
        {
            return Err(config_err(format!("rope_scaling {scaling} is not supported")));
        }
        let num_kv_heads = hf.num_key_value_heads.unwrap_or(hf.num_attention_heads);
        let head_dim = hf.head_dim.unwrap_or(hf.hidden_size / hf.num_attention_heads.max(1));
        let config = Self {
            vocab_size: hf.vocab_size,
            hidden_size: hf.hidden_size,
            intermediate_size: hf.intermediate_size,
            num_layers: hf.num_hidden_layers,
            num_heads: hf.num_attention_heads,
            num_kv_heads,
            head_dim,
            rope_theta: hf.rope_theta.unwrap_or(10_000.0),
            rms_norm_eps: hf.rms_norm_eps.unwrap_or(1e-6),
            max_position: hf.max_position_embeddings,
            rope: RopeVariant::RotateHalf,
        };
        config.validate().map_err(|e| config_err(e.to_string()))?;
        Ok(config)
    }
}

/// The subset of an HF llama `config.json` we read.
#[derive(Debug, Deserialize)]
struct HfLlamaConfig {
    model_type: Option<String>,
    vocab_size: usize,
    hidden_size: usize,
    intermediate_size: usize,
    num_hidden_layers: usize,
    num_attention_heads: usize,
    num_key_value_heads: Option<usize>,
    head_dim: Option<usize>,
    rope_theta: Option<f32>,
    rms_norm_eps: Option<f32>,
    max_position_embeddings: usize,
    rope_scaling: Option<serde_json::Value>,
}

fn gguf_value<'a>(metadata: &'a HashMap<String, Value>, key: &str) -> Result<&'a Value> {
    metadata.get(key).ok_or_else(|| LlmError::Metadata { key: key.into(), reason: "missing".into() })
}

/// Reads an unsigned integer stored with any integer width (converters differ).
pub(crate) fn gguf_usize(metadata: &HashMap<String, Value>, key: &str) -> Result<usize> {
    let value = gguf_value(metadata, key)?;
    let wide: Option<u64> = match value {
        Value::U8(v) => Some(u64::from(*v)),
        Value::U16(v) => Some(u64::from(*v)),
        Value::U32(v) => Some(u64::from(*v)),
        Value::U64(v) => Some(*v),
        Value::I8(v) => u64::try_from(*v).ok(),
        Value::I16(v) => u64::try_from(*v).ok(),
        Value::I32(v) => u64::try_from(*v).ok(),
        Value::I64(v) => u64::try_from(*v).ok(),
        _ => None,
    };
    wide.and_then(|v| usize::try_from(v).ok()).ok_or_else(|| LlmError::Metadata {
        key: key.into(),
        reason: format!("expected a non-negative integer, found {value:?}"),
    })
}

pub(crate) fn gguf_f32(metadata: &HashMap<String, Value>, key: &str) -> Result<f32> {
    match gguf_value(metadata, key)? {
        Value::F32(v) => Ok(*v),
        Value::F64(v) => Ok(*v as f32),
        other => Err(LlmError::Metadata { key: key.into(), reason: format!("expected a float, found {other:?}") }),
    }
}

pub(crate) fn gguf_string(metadata: &HashMap<String, Value>, key: &str) -> Result<String> {
    match gguf_value(metadata, key)? {
        Value::String(s) => Ok(s.clone()),
        other => Err(LlmError::Metadata { key: key.into(), reason: format!("expected a string, found {other:?}") }),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn smollm_like_metadata() -> HashMap<String, Value> {
        let mut m = HashMap::new();
        m.insert("general.architecture".into(), Value::String("llama".into()));
        m.insert("llama.embedding_length".into(), Value::U32(576));
        m.insert("llama.attention.head_count".into(), Value::U32(9));
        m.insert("llama.attention.head_count_kv".into(), Value::U32(3));
        m.insert("llama.feed_forward_length".into(), Value::U32(1536));
        m.insert("llama.block_count".into(), Value::U32(30));
        m.insert("llama.rope.freq_base".into(), Value::F32(100_000.0));
        m.insert("llama.attention.layer_norm_rms_epsilon".into(), Value::F32(1e-5));
        m.insert("llama.context_length".into(), Value::U32(8192));
        m
    }

    #[test]
    fn gguf_metadata_gives_smollm_shape() {
        let config = LlamaConfig::from_gguf_metadata(&smollm_like_metadata(), 49_152).unwrap();
        assert_eq!(config.head_dim, 64);
        assert_eq!(config.num_kv_heads, 3);
        assert_eq!(config.rope, RopeVariant::Interleaved);
        assert_eq!(config.rope_theta, 100_000.0);
    }

    #[test]
    fn gguf_wrong_architecture_is_rejected() {
        let mut m = smollm_like_metadata();
        m.insert("general.architecture".into(), Value::String("qwen2".into()));
        let err = LlamaConfig::from_gguf_metadata(&m, 10).unwrap_err();
        assert!(matches!(err, LlmError::WrongArchitecture { found } if found == "qwen2"));
    }

    #[test]
    fn gguf_missing_key_is_named() {
        let mut m = smollm_like_metadata();
        m.remove("llama.block_count");
        let err = LlamaConfig::from_gguf_metadata(&m, 10).unwrap_err();
        assert!(err.to_string().contains("llama.block_count"), "{err}");
    }

    #[test]
    fn hf_config_parses_and_checks() {
        let json = r#"{"model_type":"llama","vocab_size":100,"hidden_size":64,
            "intermediate_size":128,"num_hidden_layers":2,"num_attention_heads":4,
            "num_key_value_heads":2,"rope_theta":10000.0,"rms_norm_eps":1e-5,
            "max_position_embeddings":256,"rope_scaling":null}"#;
        let config = LlamaConfig::from_hf_json_str(json).unwrap();
        assert_eq!(config.head_dim, 16);
        assert_eq!(config.rope, RopeVariant::RotateHalf);

        let mistral = json.replace("\"llama\"", "\"mistral\"");
        assert!(matches!(LlamaConfig::from_hf_json_str(&mistral), Err(LlmError::WrongArchitecture { .. })));
        let bad_heads = json.replace("\"num_key_value_heads\":2", "\"num_key_value_heads\":3");
        assert!(matches!(LlamaConfig::from_hf_json_str(&bad_heads), Err(LlmError::Config { .. })));
    }

    #[test]
    fn sizes_no_model_has_are_refused_before_anything_is_allocated() {
        let ok = LlamaConfig::from_gguf_metadata(&smollm_like_metadata(), 49_152).unwrap();
        let cases: [(&str, Value); 4] = [
            ("llama.context_length", Value::U32(u32::MAX)),
            ("llama.block_count", Value::U32(1 << 24)),
            ("llama.rope.freq_base", Value::F32(f32::NAN)),
            ("llama.attention.layer_norm_rms_epsilon", Value::F32(f32::INFINITY)),
        ];
        for (key, value) in cases {
            let mut m = smollm_like_metadata();
            m.insert(key.into(), value);
            let err = LlamaConfig::from_gguf_metadata(&m, 49_152).unwrap_err();
            assert!(matches!(err, LlmError::Metadata { .. }), "{key}: {err}");
        }
        assert!(LlamaConfig::from_gguf_metadata(&smollm_like_metadata(), MAX_VOCAB + 1).is_err());
        // The largest published llama-family shapes stay well inside the bounds.
        let big = LlamaConfig {
            max_position: 131_072,
            num_layers: 126,
            hidden_size: 16_384,
            intermediate_size: 53_248,
            num_heads: 128,
            num_kv_heads: 8,
            head_dim: 128,
            vocab_size: 128_256,
            ..ok
        };
        big.validate().unwrap();
    }
}
