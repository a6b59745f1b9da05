//! The daemon's settings: a TOML file (every key optional) overridden by command-line flags.
//!
//! `deploy/config/planner.toml` lists every key with its default.

use anyhow::{Context, Result, bail};
use asyncdriver_planner::{PlannerConfig, PostProcessConfig, ValidatorConfig};
use asyncdriver_protocol::dims::PLAN_POSES;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};
use std::time::Duration;

/// When a tick happens.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum Mode {
    /// Plan each new `SceneFrame` as soon as it arrives (the bridge waits for the answer).
    #[default]
    LockStep,
    /// Plan on a fixed timer (`period_ms`, 10 Hz) with the newest frame.
    RealTime,
}

impl Mode {
    pub fn as_str(self) -> &'static str {
        match self {
            Mode::LockStep => "lock-step",
            Mode::RealTime => "real-time",
        }
    }
}

pub use asyncdriver_logging::LogFormat;

/// Network sizes a `--fresh-weights` run can be built with.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum FreshModel {
    /// The test-sized network (fast on any build).
    #[default]
    Tiny,
    CpuSmall,
    CpuDefault,
    Paper,
}

/// Everything the file can set. Field names are the TOML keys.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DaemonConfig {
    /// Services are `<prefix>/scene`, `<prefix>/feature`, `<prefix>/trajectory`, `<prefix>/health`.
    /// Unset: env `ASYNCDRIVER_SERVICE_PREFIX`, else `asyncdriver`.
    pub service_prefix: Option<String>,
    pub mode: Mode,
    /// A checkpoint directory (model.safetensors + config.json) or a safetensors file.
    /// Unset: env `ASYNCDRIVER_PLANNER_WEIGHTS`, else the committed CPU-default weights.
    pub weights: Option<PathBuf>,
    /// Plan with randomly initialised weights (pipeline checks only; logged as a warning).
    pub fresh_weights: bool,
    /// Size of the network that `fresh_weights` builds.
    pub fresh_model: FreshModel,
    /// Build the network with Adaptive Injection Blocks even when the checkpoint was trained
    /// without them (a GameFormer-only planner): the missing blocks start with zero gates, so
    /// the plans equal GameFormer's while features flow through. False: the checkpoint's own
    /// configuration decides (the committed CPU-default weights have none).
    pub injection: bool,
    /// Oldest instruction feature that is injected (ms); older ones are ignored.
    pub max_feature_age_ms: u64,
    /// Read the operator commands too and, while a `stop` holds, replace a plan that does not
    /// slow towards rest with the comfortable stop (`asyncdriver_planner::stop_guard`). Off by
    /// default so that learned compliance can be measured; on in `deploy/config/planner.toml`.
    pub stop_guard: bool,
    /// Only inject features whose `model_fingerprint` equals this. Unset: the fingerprint in
    /// the weights directory's `llm-fingerprint` file (written by the injection fine-tuning's
    /// export: the LLM side the planner was trained with), else every fingerprint (the feature
    /// width is always checked against the network).
    pub expected_fingerprint: Option<u64>,
    /// Ignore the weights directory's `llm-fingerprint` pin (experiments with other LLM
    /// adapters); an explicit `expected_fingerprint` still applies.
    pub accept_any_fingerprint: bool,
    /// A tick longer than this counts as a deadline miss (ms); both modes.
    pub tick_budget_ms: u64,
    /// Real-time mode: the timer period (ms).
    pub period_ms: u64,
    /// Real-time mode: slots follow the frames' phase (ms; 0 = a free-running timer). A frame
    /// that waited longer than this since its publication moves the next slot earlier by the
    /// excess, and a slot that finds no new frame polls this long for one before it counts
    /// idle. With a bridge publishing at the planner's rate, each frame is then planned within
    /// this margin of its arrival instead of anywhere up to a period late.
    pub phase_lock_ms: u64,
    /// Lock-step mode: sleep between polls for a new frame (µs). The bridge does not notify,
    /// so the daemon polls; this bounds the latency it adds.
    pub poll_us: u64,
    /// Period of the `Health` message (ms).
    pub health_period_ms: u64,
    /// Compute threads of the network (RAYON_NUM_THREADS when it is not set).
    pub compute_threads: usize,
    pub log_format: LogFormat,
    /// Write the statistics JSON here on exit.
    pub stats_out: Option<PathBuf>,
    /// `[postprocess]`: mode (`projected` or `raw`) and the speed-profile QP's knobs.
    pub postprocess: PostProcessConfig,
    /// `[validator]`: limits and the action on a failing plan (`republish_last`, `comfortable_stop`).
    pub validator: ValidatorConfig,
}

impl Default for DaemonConfig {
    fn default() -> Self {
        Self {
            service_prefix: None,
            mode: Mode::LockStep,
            weights: None,
            fresh_weights: false,
            fresh_model: FreshModel::Tiny,
            injection: false,
            max_feature_age_ms: 2000,
            stop_guard: false,
            expected_fingerprint: None,
            accept_any_fingerprint: false,
            tick_budget_ms: 100,
            period_ms: 100,
            phase_lock_ms: 3,
            poll_us: 500,
            health_period_ms: 1000,
            compute_threads: 1,
            log_format: LogFormat::Text,
            stats_out: None,
            postprocess: PostProcessConfig::default(),
            validator: ValidatorConfig::default(),
        }
    }
}

/// The committed real-time checkpoint, resolved at build time: the `cpu-small` GameFormer-only
/// planner fine-tuned with Adaptive Injection Blocks on the committed LLM side's features (stage
/// B); its `llm-fingerprint` pins that LLM side. The GameFormer-only weights it started from are
/// `weights/cpu-small`.
pub const DEFAULT_WEIGHTS_DIR: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/weights/cpu-small-injected");
/// Overrides [`DEFAULT_WEIGHTS_DIR`].
pub const WEIGHTS_ENV: &str = "ASYNCDRIVER_PLANNER_WEIGHTS";
/// Weights file name inside a checkpoint directory.
pub const WEIGHTS_FILE: &str = "model.safetensors";
/// The LLM fingerprint a checkpoint directory's planner was trained with (hex, one line;
/// `#` comment lines allowed).
pub const FINGERPRINT_FILE: &str = "llm-fingerprint";

/// Reads a [`FINGERPRINT_FILE`]: the first line that is neither blank nor a `#` comment, 16 hex
/// digits (an optional `0x`).
pub fn read_fingerprint_file(path: &Path) -> Result<u64> {
    let text = std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    let Some(line) = text.lines().map(str::trim).find(|l| !l.is_empty() && !l.starts_with('#')) else {
        bail!("{} holds no fingerprint", path.display());
    };
    let hex = line.strip_prefix("0x").unwrap_or(line);
    if hex.is_empty() || hex.len() > 16 {
        bail!("{}: {line:?} is not a 64-bit hex fingerprint", path.display());
    }
    u64::from_str_radix(hex, 16)
        .with_context(|| format!("{}: {line:?} is not a 64-bit hex fingerprint", path.display()))
}

impl DaemonConfig {
    pub fn from_toml_str(text: &str) -> Result<Self, toml::de::Error> {
        toml::from_str(text)
    }

    pub fn from_file(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path).with_context(|| format!("reading config {}", path.display()))?;
        Self::from_toml_str(&text).with_context(|| format!("parsing config {}", path.display()))
    }

    /// Rejects values the loop cannot work with.
    pub fn check(&self) -> Result<()> {
        for (name, v) in [("tick_budget_ms", self.tick_budget_ms), ("period_ms", self.period_ms)] {
            if v == 0 {
                bail!("{name} must be at least 1");
            }
        }
        if self.health_period_ms == 0 {
            bail!("health_period_ms must be at least 1");
        }
        if self.compute_threads == 0 {
            bail!("compute_threads must be at least 1");
        }
        if self.fresh_weights && self.weights.is_some() {
            bail!("weights and fresh_weights exclude each other");
        }
        if self.postprocess.qp_steps().is_none() {
            // Every tick would fall back to a comfortable stop: refuse the file instead.
            bail!(
                "postprocess.qp_substeps must divide the plan's {PLAN_POSES} steps (got {})",
                self.postprocess.qp_substeps
            );
        }
        Ok(())
    }

    pub fn planner_config(&self) -> PlannerConfig {
        PlannerConfig { postprocess: self.postprocess.clone(), validator: self.validator.clone() }
    }

    pub fn max_feature_age(&self) -> Duration {
        Duration::from_millis(self.max_feature_age_ms)
    }

    pub fn tick_budget(&self) -> Duration {
        Duration::from_millis(self.tick_budget_ms)
    }

    /// The fingerprint to pin and where it came from: `expected_fingerprint`, else (unless
    /// `accept_any_fingerprint` or `fresh_weights`) the weights directory's
    /// [`FINGERPRINT_FILE`]; `None` accepts every fingerprint. A malformed file is an error.
    pub fn fingerprint_pin(&self) -> Result<Option<(u64, String)>> {
        if let Some(fp) = self.expected_fingerprint {
            return Ok(Some((fp, "expected_fingerprint".into())));
        }
        if self.accept_any_fingerprint || self.fresh_weights {
            return Ok(None);
        }
        let file = self.weights_file().with_file_name(FINGERPRINT_FILE);
        if !file.is_file() {
            return Ok(None);
        }
        Ok(Some((read_fingerprint_file(&file)?, file.display().to_string())))
    }

    /// The weights file to load (not for `fresh_weights`): the configured path (a directory
    /// means its `model.safetensors`), else the env override, else the committed default.
    pub fn weights_file(&self) -> PathBuf {
        let base = match &self.weights {
            Some(p) => p.clone(),
            None => match std::env::var_os(WEIGHTS_ENV).filter(|v| !v.is_empty()) {
                Some(p) => PathBuf::from(p),
                None => PathBuf::from(DEFAULT_WEIGHTS_DIR),
            },
        };
        if base.extension().is_some_and(|e| e == "safetensors") { base } else { base.join(WEIGHTS_FILE) }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use asyncdriver_planner::PostProcessMode;

    #[test]
    fn empty_file_is_the_defaults_and_unknown_keys_fail() {
        assert_eq!(DaemonConfig::from_toml_str("").unwrap(), DaemonConfig::default());
        assert!(DaemonConfig::from_toml_str("max_feature_age = 3\n").is_err());
        let c = DaemonConfig::from_toml_str(
            "mode = \"real-time\"\ninjection = true\nmax_feature_age_ms = 500\nexpected_fingerprint = 42\n\
             [postprocess]\nmode = \"raw\"\n[validator]\naction = \"comfortable_stop\"\n",
        )
        .unwrap();
        assert_eq!(c.mode, Mode::RealTime);
        assert!(c.injection);
        assert_eq!(c.max_feature_age(), Duration::from_millis(500));
        assert_eq!(c.expected_fingerprint, Some(42));
        assert_eq!(c.postprocess.mode, PostProcessMode::Raw);
        assert_eq!(c.validator.action, asyncdriver_planner::FailureAction::ComfortableStop);
        c.check().unwrap();
    }

    #[test]
    fn the_shipped_file_parses_to_the_defaults() {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../deploy/config/planner.toml");
        let mut shipped = DaemonConfig::from_file(&path).unwrap();
        // The installed copy of the committed weights (install.sh fills in @STATEDIR@).
        assert_eq!(shipped.weights.take(), Some(PathBuf::from("@STATEDIR@/planner/cpu-small-injected")));
        // Deployed, the stop guard is on (off by default so learned compliance can be measured).
        assert!(std::mem::take(&mut shipped.stop_guard));
        assert_eq!(shipped, DaemonConfig::default());
    }

    #[test]
    fn weights_paths() {
        let dir = DaemonConfig { weights: Some("/x/ckpt".into()), ..DaemonConfig::default() };
        assert_eq!(dir.weights_file(), PathBuf::from("/x/ckpt/model.safetensors"));
        let file = DaemonConfig { weights: Some("/x/w.safetensors".into()), ..DaemonConfig::default() };
        assert_eq!(file.weights_file(), PathBuf::from("/x/w.safetensors"));
        let bad = DaemonConfig { fresh_weights: true, ..file };
        assert!(bad.check().is_err());
        assert!(DaemonConfig { period_ms: 0, ..DaemonConfig::default() }.check().is_err());
        let mut coarse = DaemonConfig::default();
        for (substeps, ok) in [(1, true), (2, true), (4, true), (0, false), (3, false)] {
            coarse.postprocess.qp_substeps = substeps;
            assert_eq!(coarse.check().is_ok(), ok, "qp_substeps {substeps}");
        }
    }

    #[test]
    fn the_weights_directory_pins_its_llm_fingerprint_unless_told_otherwise() {
        let dir = tempfile::tempdir().unwrap();
        std::fs::write(dir.path().join(WEIGHTS_FILE), b"").unwrap();
        let base = DaemonConfig { weights: Some(dir.path().to_path_buf()), ..DaemonConfig::default() };
        assert_eq!(base.fingerprint_pin().unwrap(), None, "no file: any fingerprint");
        let file = dir.path().join(FINGERPRINT_FILE);
        std::fs::write(&file, "# trained with SmolLM2+lora\n1bdee5e170ab6314\n").unwrap();
        assert_eq!(base.fingerprint_pin().unwrap().map(|p| p.0), Some(0x1bde_e5e1_70ab_6314));
        let explicit = DaemonConfig { expected_fingerprint: Some(7), ..base.clone() };
        assert_eq!(explicit.fingerprint_pin().unwrap().map(|p| p.0), Some(7));
        let any = DaemonConfig { accept_any_fingerprint: true, ..base.clone() };
        assert_eq!(any.fingerprint_pin().unwrap(), None);
        for bad in ["", "# only a comment\n", "xyz\n", "0x\n", "1234567890abcdef0\n"] {
            std::fs::write(&file, bad).unwrap();
            let err = base.fingerprint_pin().unwrap_err().to_string();
            assert!(err.contains("llm-fingerprint"), "{bad:?}: {err}");
        }
    }
}
