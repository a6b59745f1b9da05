//! [`FeatureConfig`]: the knobs of the feature pipeline, loadable from TOML with defaults.

use serde::{Deserialize, Serialize};

use super::error::{FeatureError, Result};
use crate::gameformer::GameFormerConfig;
use crate::llm::WeightMode;

/// Scene tokens of the GameFormer encoder (1 ego + 20 neighbours + 200 lane + 15 crosswalk).
pub const MAX_MAP_TOKENS: usize = 236;

/// How the LLM's matrices are held; [`WeightMode`] in config form.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum WeightModeSetting {
    /// bf16 where the CPU has AMX-BF16 tiles ([`crate::llm::amx`]) or AVX512-BF16
    /// ([`crate::llm::dpbf16`]), both faster than f32 on one core; f32 everywhere else.
    #[default]
    Auto,
    /// Dequantized to f32 at load (the fastest path without AMX).
    F32,
    /// bf16 on AMX tiles or with AVX512-BF16; loading fails on a host with neither.
    Bf16,
    /// f16 matrices.
    F16,
    /// The GGUF's quantized blocks (small, slow in candle for Q4_1).
    Quantized,
}

impl From<WeightModeSetting> for WeightMode {
    /// `Auto` is decided here, on the host that loads the model.
    fn from(s: WeightModeSetting) -> Self {
        match s {
            WeightModeSetting::Auto if crate::llm::amx::bf16_available() => WeightMode::Bf16,
            WeightModeSetting::Auto | WeightModeSetting::F32 => WeightMode::F32,
            WeightModeSetting::Bf16 => WeightMode::Bf16,
            WeightModeSetting::F16 => WeightMode::F16,
            WeightModeSetting::Quantized => WeightMode::Quantized,
        }
    }
}

/// Width of the LLM's own scene encoder: a GameFormer encoder of one of the planner presets.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum MapEncoderWidth {
    /// The paper's (d = 256, 8 heads).
    #[default]
    Paper,
    /// The `cpu-default` planner's (d = 128): its trained encoder can seed this one.
    CpuDefault,
    /// The `cpu-small` planner's (d = 64).
    CpuSmall,
}

impl MapEncoderWidth {
    /// The preset whose encoder dimensions this width takes.
    pub fn preset(self) -> GameFormerConfig {
        match self {
            MapEncoderWidth::Paper => GameFormerConfig::paper(),
            MapEncoderWidth::CpuDefault => GameFormerConfig::cpu_default(),
            MapEncoderWidth::CpuSmall => GameFormerConfig::cpu_small(),
        }
    }

    /// The width whose encoder has the dimensions of `cfg`'s, if any.
    pub fn matching(cfg: &GameFormerConfig) -> Option<Self> {
        [MapEncoderWidth::Paper, MapEncoderWidth::CpuDefault, MapEncoderWidth::CpuSmall].into_iter().find(|w| {
            let p = w.preset();
            (p.d_model, p.heads, p.ffn_dim, p.map_mlp_dims, p.map_group)
                == (cfg.d_model, cfg.heads, cfg.ffn_dim, cfg.map_mlp_dims, cfg.map_group)
        })
    }
}

/// Knobs of [`super::FeaturePipeline`]. Every field has a default (`#[serde(default)]`), so an
/// empty TOML table is the default configuration; unknown keys are refused.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct FeatureConfig {
    /// Map tokens spliced after `<map>`, at most [`MAX_MAP_TOKENS`]. The first `map_tokens`
    /// valid scene tokens in scene order are kept (see [`super::scene_tokens`]); the paper uses
    /// all 236. Default 16: each map token costs a position of the 30-layer LLM at every
    /// refresh (about 3 ms on one core here), and with 16 the one-core refresh of the default
    /// prompt (16 + 48 positions after the cached prefix) is measured in `benches/feature.rs`.
    pub map_tokens: usize,
    /// CPU threads of the LLM. candle reads `RAYON_NUM_THREADS` (per matmul, and rayon once per
    /// process), so the daemon must export this value before it starts any computation; the
    /// pipeline warns when the environment disagrees. Default 1: the planner keeps the other core.
    pub threads: usize,
    /// How the LLM's weights are held. Default `auto`: bf16 on AMX or AVX512-BF16 hosts, f32
    /// elsewhere.
    pub weight_mode: WeightModeSetting,
    /// Longest instruction text accepted (UTF-8 bytes); longer text is an error, not truncated.
    pub max_instruction_bytes: usize,
    /// Fusion transformer layers of the LLM's own scene encoder (reference: 3).
    pub map_encoder_layers: usize,
    /// Width of that encoder (reference: the paper's; a planner preset's lets a trained
    /// planner encoder seed it). The adapters checkpoint must have been trained with it.
    pub map_encoder_width: MapEncoderWidth,
}

impl Default for FeatureConfig {
    fn default() -> Self {
        Self {
            map_tokens: 16,
            threads: 1,
            weight_mode: WeightModeSetting::Auto,
            max_instruction_bytes: 512,
            map_encoder_layers: 3,
            map_encoder_width: MapEncoderWidth::Paper,
        }
    }
}

impl FeatureConfig {
    /// Checks the ranges of every knob.
    pub fn validate(&self) -> Result<()> {
        if self.map_tokens > MAX_MAP_TOKENS {
            return Err(FeatureError::Config(format!("map_tokens {} exceeds {MAX_MAP_TOKENS}", self.map_tokens)));
        }
        if self.threads == 0 {
            return Err(FeatureError::Config("threads must be at least 1".into()));
        }
        if self.max_instruction_bytes == 0 {
            return Err(FeatureError::Config("max_instruction_bytes must be positive".into()));
        }
        if self.map_encoder_layers == 0 {
            return Err(FeatureError::Config("map_encoder_layers must be positive".into()));
        }
        Ok(())
    }

    /// The LLM's scene encoder: a GameFormer encoder of `map_encoder_width` (default the
    /// paper's, d = 256, 8 heads) with `map_encoder_layers` fusion layers.
    pub fn map_encoder(&self) -> GameFormerConfig {
        GameFormerConfig { encoder_layers: self.map_encoder_layers, ..self.map_encoder_width.preset() }
    }

    /// The thread count `RAYON_NUM_THREADS` asks for, if set.
    pub fn threads_from_env() -> Option<usize> {
        std::env::var("RAYON_NUM_THREADS").ok().and_then(|s| s.parse().ok())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn toml_defaults_and_overrides() {
        let empty: FeatureConfig = toml::from_str("").unwrap();
        assert_eq!(empty, FeatureConfig::default());
        empty.validate().unwrap();
        let cfg: FeatureConfig = toml::from_str("map_tokens = 64\nweight_mode = \"quantized\"").unwrap();
        assert_eq!(cfg.map_tokens, 64);
        assert_eq!(WeightMode::from(cfg.weight_mode), WeightMode::Quantized);
        assert_eq!(cfg.threads, 1);
        let cfg: FeatureConfig = toml::from_str("weight_mode = \"bf16\"").unwrap();
        assert_eq!(WeightMode::from(cfg.weight_mode), WeightMode::Bf16);
        let expected_auto = if crate::llm::amx::bf16_available() { WeightMode::Bf16 } else { WeightMode::F32 };
        assert_eq!(WeightMode::from(FeatureConfig::default().weight_mode), expected_auto);
        assert!(toml::from_str::<FeatureConfig>("map_token = 3").is_err(), "typo must be refused");
        let cfg = FeatureConfig { map_tokens: 237, ..FeatureConfig::default() };
        assert!(matches!(cfg.validate(), Err(FeatureError::Config(_))));
        let cfg = FeatureConfig { threads: 0, ..FeatureConfig::default() };
        assert!(cfg.validate().is_err());
    }
}
