//! The daemon's configuration: a TOML file (every key optional) overridden by command-line
//! flags. `deploy/config/llm.toml` documents every key with its default.

use crate::daemon::{DEFAULT_POLL, LoopConfig};
use crate::schedule::{DEFAULT_MIN_PERIOD, EventThresholds, ScheduleConfig};
use asyncdriver_model::multimodal::{FeatureConfig, MapEncoderWidth};
use serde::Deserialize;
use std::path::{Path, PathBuf};
use std::time::Duration;

pub use asyncdriver_logging::LogFormat;

/// The `[daemon]`-level keys of the TOML file; `[feature]` is the pipeline's own table.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct FileConfig {
    /// Service prefix (default: env `ASYNCDRIVER_SERVICE_PREFIX`, else `asyncdriver`).
    pub service_prefix: Option<String>,
    /// The LLM GGUF (default: env `ASYNCDRIVER_MODEL`, else the cache path).
    pub model: Option<PathBuf>,
    /// Safetensors checkpoint of the map encoder, adapters and heads. Unset (and no
    /// `fresh_adapters`): the committed aligned checkpoint ([`aligned_checkpoint`]) with its
    /// LoRA factors.
    pub adapters: Option<PathBuf>,
    /// LoRA factors of the LLM (stage A), merged into its weights at load; needs `adapters`.
    pub lora: Option<PathBuf>,
    /// Run with freshly initialised adapters instead of a checkpoint (explicit; logged).
    pub fresh_adapters: bool,
    /// Seed of the fresh initialisation.
    pub fresh_seed: u64,
    /// Minimum time between two scene-triggered features (ms).
    pub min_period_ms: u64,
    /// The paper's fixed interval: compute on scene ticks 0, N, 2N, … (0 = off).
    pub frame_interval: u64,
    /// Event-triggered features: only when the scene changed beyond the default thresholds
    /// (see `schedule.rs`) or the last one is `event_max_silence_ms` old.
    pub event_triggered: bool,
    /// The event mode's keep-alive (ms); keep it below the planner's `max_feature_age_ms`.
    pub event_max_silence_ms: u64,
    /// Longest sleep of one loop pass (ms, 1–1000): the watchdog ping period while idle.
    pub poll_ms: u64,
    /// Log line format (`text` or `json`).
    pub log_format: LogFormat,
    /// Where to write the stats JSON on exit.
    pub stats_out: Option<PathBuf>,
    /// The feature pipeline's knobs (map tokens, threads, weight mode, ...).
    pub feature: FeatureConfig,
}

impl Default for FileConfig {
    fn default() -> Self {
        Self {
            service_prefix: None,
            model: None,
            adapters: None,
            lora: None,
            fresh_adapters: false,
            fresh_seed: 0,
            min_period_ms: DEFAULT_MIN_PERIOD.as_millis() as u64,
            frame_interval: 0,
            event_triggered: false,
            event_max_silence_ms: EventThresholds::default().max_silence.as_millis() as u64,
            poll_ms: DEFAULT_POLL.as_millis() as u64,
            log_format: LogFormat::Text,
            stats_out: None,
            feature: aligned_feature_config(),
        }
    }
}

/// The committed aligned checkpoint of the LLM side (stage A's LoRA factors and map side, with
/// stage B's Feature Adapter), resolved at build time; `weights/aligned/README.md` gives the
/// commands that made it.
pub const DEFAULT_ALIGNED_DIR: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/weights/aligned");
/// Overrides [`DEFAULT_ALIGNED_DIR`]: a directory with `adapters.safetensors` and
/// `lora.safetensors`.
pub const ALIGNED_ENV: &str = "ASYNCDRIVER_LLM_WEIGHTS";

/// The adapters and LoRA files of the default checkpoint: env [`ALIGNED_ENV`], else
/// [`DEFAULT_ALIGNED_DIR`].
pub fn aligned_checkpoint() -> (PathBuf, PathBuf) {
    let dir = std::env::var_os(ALIGNED_ENV)
        .filter(|v| !v.is_empty())
        .map_or_else(|| PathBuf::from(DEFAULT_ALIGNED_DIR), PathBuf::from);
    (dir.join("adapters.safetensors"), dir.join("lora.safetensors"))
}

/// The pipeline knobs of the daemon: the feature pipeline's defaults with the scene encoder's
/// shape of the committed checkpoint (the `cpu-default` planner's encoder, 2 fusion layers,
/// which seeded it).
pub fn aligned_feature_config() -> FeatureConfig {
    FeatureConfig { map_encoder_layers: 2, map_encoder_width: MapEncoderWidth::CpuDefault, ..FeatureConfig::default() }
}

/// A configuration error (one clear line).
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    /// The TOML file could not be read.
    #[error("cannot read config {path}: {source}")]
    Read {
        /// The configuration file.
        path: PathBuf,
        /// Underlying I/O error.
        source: std::io::Error,
    },
    /// The file is not valid TOML or has an unknown key or a wrongly typed value.
    #[error("config {path}: {message}")]
    Parse {
        /// The configuration file.
        path: PathBuf,
        /// The TOML parser's message on one line.
        message: String,
    },
    /// A value is out of range or settings contradict each other ([`FileConfig::validate`]).
    #[error("invalid setting: {0}")]
    Invalid(String),
}

impl FileConfig {
    /// Reads and parses the TOML file at `path` (no range checks: see [`Self::validate`]).
    pub fn load(path: &Path) -> Result<Self, ConfigError> {
        let text =
            std::fs::read_to_string(path).map_err(|source| ConfigError::Read { path: path.to_path_buf(), source })?;
        Self::parse(&text).map_err(|message| ConfigError::Parse { path: path.to_path_buf(), message })
    }

    /// Parses a TOML document; the error is the parser's message on one line.
    pub fn parse(text: &str) -> Result<Self, String> {
        toml::from_str(text).map_err(|e| e.to_string().trim().replace('\n', " "))
    }

    /// Fills in the committed aligned checkpoint where none of `adapters`, `lora` and
    /// `fresh_adapters` is set (a `lora` alone is left for [`Self::validate`] to refuse: LoRA
    /// factors belong to the adapters of their run). Returns whether it did.
    pub fn resolve_default_checkpoint(&mut self) -> bool {
        if self.fresh_adapters || self.adapters.is_some() || self.lora.is_some() {
            return false;
        }
        let (adapters, lora) = aligned_checkpoint();
        self.adapters = Some(adapters);
        self.lora = Some(lora);
        true
    }

    /// Range checks of every knob, including the pipeline's.
    pub fn validate(&self) -> Result<(), ConfigError> {
        if !(1..=1000).contains(&self.poll_ms) {
            return Err(ConfigError::Invalid(format!("poll_ms {} is outside 1..=1000", self.poll_ms)));
        }
        if self.fresh_adapters && self.adapters.is_some() {
            return Err(ConfigError::Invalid("both an adapters checkpoint and fresh_adapters are set".into()));
        }
        if self.event_triggered && self.frame_interval > 0 {
            return Err(ConfigError::Invalid("event_triggered and frame_interval exclude each other".into()));
        }
        if self.event_triggered && self.event_max_silence_ms == 0 {
            return Err(ConfigError::Invalid("event_max_silence_ms must be positive".into()));
        }
        if self.lora.is_some() && self.adapters.is_none() {
            return Err(ConfigError::Invalid(
                "LoRA factors without their adapters checkpoint: the map side was trained with them (set adapters)"
                    .into(),
            ));
        }
        if !self.fresh_adapters && self.adapters.is_none() {
            return Err(ConfigError::Invalid(
                "no adapters checkpoint: pass --adapters PATH, or --fresh-adapters to run untrained adapters \
                 (the committed one is filled in by resolve_default_checkpoint)"
                    .into(),
            ));
        }
        self.feature.validate().map_err(|e| ConfigError::Invalid(e.to_string()))
    }

    /// The loop's knobs.
    pub fn loop_config(&self) -> LoopConfig {
        LoopConfig {
            schedule: ScheduleConfig {
                min_period: Duration::from_millis(self.min_period_ms),
                frame_interval: (self.frame_interval > 0).then_some(self.frame_interval),
                event: self.event_triggered.then(|| EventThresholds {
                    max_silence: Duration::from_millis(self.event_max_silence_ms),
                    ..EventThresholds::default()
                }),
            },
            poll: Duration::from_millis(self.poll_ms),
            max_features: None,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn empty_file_is_the_default_and_typos_are_refused() {
        assert_eq!(FileConfig::parse("").unwrap(), FileConfig::default());
        let c = FileConfig::parse("min_period_ms = 100\nframe_interval = 3\n[feature]\nmap_tokens = 8\n").unwrap();
        assert_eq!((c.min_period_ms, c.frame_interval, c.feature.map_tokens), (100, 3, 8));
        let l = c.loop_config();
        assert_eq!((l.schedule.min_period, l.schedule.frame_interval), (Duration::from_millis(100), Some(3)));
        let err = FileConfig::parse("min_period = 100").unwrap_err();
        assert!(err.contains("min_period"), "{err}");
        assert!(FileConfig::parse("[feature]\nmap_token = 3").is_err());
    }

    #[test]
    fn the_committed_checkpoint_is_the_default_and_fresh_adapters_are_explicit() {
        let mut c = FileConfig::default();
        assert!(matches!(c.validate(), Err(ConfigError::Invalid(m)) if m.contains("--fresh-adapters")));
        assert!(c.resolve_default_checkpoint());
        let (adapters, lora) = aligned_checkpoint();
        assert_eq!((c.adapters.as_deref(), c.lora.as_deref()), (Some(adapters.as_path()), Some(lora.as_path())));
        c.validate().unwrap();
        // An explicit checkpoint, or fresh adapters, are left alone.
        let mut own = FileConfig { adapters: Some("a.safetensors".into()), ..FileConfig::default() };
        assert!(!own.resolve_default_checkpoint());
        assert_eq!(own.lora, None);
        let mut lora_only = FileConfig { lora: Some("l.safetensors".into()), ..FileConfig::default() };
        assert!(!lora_only.resolve_default_checkpoint(), "an explicit LoRA is never swapped for the committed one");
        assert!(lora_only.validate().is_err());
        let mut fresh = FileConfig { fresh_adapters: true, ..FileConfig::default() };
        assert!(!fresh.resolve_default_checkpoint());
        fresh.validate().unwrap();
        fresh.adapters = Some("a.safetensors".into());
        assert!(fresh.validate().is_err());
        let c = FileConfig { fresh_adapters: true, poll_ms: 0, ..FileConfig::default() };
        assert!(c.validate().is_err());
        // LoRA factors belong to an adapters checkpoint of the same run.
        let lora_alone =
            FileConfig { fresh_adapters: true, lora: Some("l.safetensors".into()), ..FileConfig::default() };
        assert!(matches!(lora_alone.validate(), Err(ConfigError::Invalid(m)) if m.contains("adapters")));
    }

    #[test]
    fn the_committed_checkpoint_fits_the_default_scene_encoder() {
        let (adapters, lora) = aligned_checkpoint();
        assert!(lora.is_file(), "{} is committed", lora.display());
        let cfg = aligned_feature_config();
        // SmolLM2-135M's width; a wrong encoder width or layer count fails on the shapes.
        asyncdriver_model::multimodal::AdapterWeights::load(
            &adapters,
            &cfg.map_encoder(),
            576,
            &candle_core::Device::Cpu,
        )
        .unwrap_or_else(|e| panic!("{}: {e}", adapters.display()));
        let paper = FeatureConfig::default();
        assert!(
            asyncdriver_model::multimodal::AdapterWeights::load(
                &adapters,
                &paper.map_encoder(),
                576,
                &candle_core::Device::Cpu
            )
            .is_err()
        );
    }

    #[test]
    fn event_triggering_excludes_the_frame_interval_and_needs_a_keep_alive() {
        let base = FileConfig { fresh_adapters: true, event_triggered: true, ..FileConfig::default() };
        base.validate().unwrap();
        let event = base.loop_config().schedule.event.expect("event mode");
        assert_eq!(event.max_silence, Duration::from_millis(1500));
        assert!(FileConfig { frame_interval: 3, ..base.clone() }.validate().is_err());
        assert!(FileConfig { event_max_silence_ms: 0, ..base.clone() }.validate().is_err());
        assert!(FileConfig::default().loop_config().schedule.event.is_none());
    }

    #[test]
    fn the_shipped_config_parses_to_the_defaults() {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../deploy/config/llm.toml");
        let text = std::fs::read_to_string(&path).unwrap().replace("@STATEDIR@", "/var/lib/asyncdriver");
        let c = FileConfig::parse(&text).unwrap();
        let defaults = FileConfig {
            adapters: c.adapters.clone(),
            lora: c.lora.clone(),
            model: c.model.clone(),
            stats_out: c.stats_out.clone(),
            ..FileConfig::default()
        };
        assert_eq!(c, defaults, "deploy/config/llm.toml must state the defaults");
        assert!(c.adapters.is_some() && c.lora.is_some(), "the deployed daemon loads the aligned checkpoint");
    }
}
