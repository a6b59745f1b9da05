//! The committed LLM side and the committed injection-trained planner belong together: the
//! planner's `llm-fingerprint` pin is the fingerprint the daemon computes for the committed
//! adapters and LoRA with its default settings, so that the default stack injects the feature
//! and a feature of any other adapters is refused.

use asyncdriver_llm::config::{DEFAULT_ALIGNED_DIR, FileConfig, aligned_checkpoint, aligned_feature_config};
use asyncdriver_model::llm::model_path;
use asyncdriver_model::multimodal::{FeatureConfig, FeaturePipeline};
use std::path::Path;

/// The committed planner directory whose pin is checked (the planner daemon's default).
const PLANNER_DIR: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../planner-rt/weights/cpu-small-injected");

fn pinned(dir: &Path) -> u64 {
    let path = dir.join("llm-fingerprint");
    let text = std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let line = text.lines().map(str::trim).find(|l| !l.is_empty() && !l.starts_with('#')).expect("a fingerprint line");
    u64::from_str_radix(line, 16).unwrap_or_else(|e| panic!("{line:?}: {e}"))
}

#[test]
fn the_default_planner_pins_the_fingerprint_of_the_default_llm_side() {
    let Some(model) = model_path::model_for_tests().unwrap_or_else(|e| panic!("{e}")) else { return };
    let mut cfg = FileConfig::default();
    assert!(cfg.resolve_default_checkpoint());
    let (adapters, lora) = aligned_checkpoint();
    assert_eq!((cfg.adapters.as_ref(), cfg.lora.as_ref()), (Some(&adapters), Some(&lora)));
    let pipeline = FeaturePipeline::load_aligned(cfg.feature.clone(), &model, &adapters, &lora)
        .unwrap_or_else(|e| panic!("the committed checkpoint loads: {e}"));
    assert_eq!(
        format!("{:016x}", pipeline.fingerprint().hash),
        format!("{:016x}", pinned(Path::new(PLANNER_DIR))),
        "the committed planner is pinned to another LLM side than the committed one"
    );
}

#[test]
fn the_daemon_defaults_are_the_settings_the_committed_checkpoint_was_trained_with() {
    #[derive(serde::Deserialize)]
    struct Table {
        feature: FeatureConfig,
    }
    let path = Path::new(DEFAULT_ALIGNED_DIR).join("feature.toml");
    let text = std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let trained: Table = toml::from_str(&text).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    assert_eq!(trained.feature, aligned_feature_config());
    assert_eq!(FileConfig::default().feature, aligned_feature_config());
}
