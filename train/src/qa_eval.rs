//! Planning-QA accuracy of an LLM: greedy answers to test pairs, scored by [`crate::qa::is_correct`].
//!
//! The answers come from the daemon's own inference path ([`FeaturePipeline::answer`]): the
//! cached prompt prefix, the scene's map tokens from the pipeline's map encoder and adapter,
//! the question, then greedy decoding with the KV cache. An aligned model is its LoRA merged
//! into the base weights ([`FeaturePipeline::load_aligned`]), so the table measures what the
//! daemon would run.
//!
//! The test sample is the same for every model of one run: per family, the first `per_family`
//! test pairs in a seeded order.

use crate::qa::{Accuracy, QaFamily, QaPair, QaPart, is_correct};
use asyncdriver_model::multimodal::{FeatureConfig, FeaturePipeline};
use rand::SeedableRng;
use rand::seq::SliceRandom;
use rand_chacha::ChaCha8Rng;
use serde::Serialize;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// Errors of an evaluation.
#[derive(Debug, thiserror::Error)]
pub enum EvalError {
    /// Loading the model, adapters or LoRA, or answering, failed in the feature pipeline.
    #[error("feature pipeline: {0}")]
    Feature(#[from] asyncdriver_model::multimodal::FeatureError),
    /// A run's `latest/state.json` could not be read or parsed.
    #[error("{path}: {reason}")]
    Run {
        /// The state file.
        path: PathBuf,
        /// The I/O or JSON error.
        reason: String,
    },
    /// The scenario of a pair could not be regenerated.
    #[error("scene of a pair: {0}")]
    Scene(String),
}

/// One model to ask.
pub struct Answerer {
    /// The row's name in the table.
    pub name: String,
    pipeline: FeaturePipeline,
    /// Ask without map tokens.
    text_only: bool,
}

/// What a stage-A run directory's `latest/` holds that the evaluation needs.
#[derive(Debug, Clone)]
pub struct RunCheckpoint {
    /// `latest/lora.safetensors`: the LoRA weights merged into the base LLM.
    pub lora: PathBuf,
    /// `latest/adapters.safetensors`: the LLM-side weights outside the LLM (map encoder,
    /// map adapter, feature adapter, heads).
    pub adapters: PathBuf,
    /// The pipeline configuration the checkpoint is for (map tokens, scene encoder).
    pub features: FeatureConfig,
    /// The run trained without map tokens, so it is asked without them.
    pub text_only: bool,
    /// Optimiser steps the checkpoint had taken.
    pub step: u64,
}

impl RunCheckpoint {
    /// Reads `dir/latest/state.json` and names the two weight files beside it.
    pub fn of_run(dir: &Path) -> Result<Self, EvalError> {
        let latest = dir.join("latest");
        let state_path = latest.join("state.json");
        let bad = |reason: String| EvalError::Run { path: state_path.clone(), reason };
        let bytes = std::fs::read(&state_path).map_err(|e| bad(e.to_string()))?;
        let state: crate::align::AlignState = serde_json::from_slice(&bytes).map_err(|e| bad(e.to_string()))?;
        Ok(Self {
            lora: latest.join("lora.safetensors"),
            adapters: latest.join("adapters.safetensors"),
            features: state.spec.feature_config(),
            text_only: state.spec.text_only,
            step: state.step,
        })
    }
}

impl Answerer {
    /// The base model with fresh adapters from `seed` (the untrained map side).
    pub fn fresh(model: &Path, seed: u64) -> Result<Self, EvalError> {
        let pipeline = FeaturePipeline::with_fresh_adapters(FeatureConfig::default(), model, seed)?;
        Ok(Self { name: "fresh adapters (base LLM, untrained map side)".into(), pipeline, text_only: false })
    }

    /// A stage-A run's checkpoint, merged; a text-only run is asked without map tokens.
    pub fn of_run(model: &Path, run: &Path) -> Result<Self, EvalError> {
        let ckpt = RunCheckpoint::of_run(run)?;
        let pipeline = FeaturePipeline::load_aligned(ckpt.features.clone(), model, &ckpt.adapters, &ckpt.lora)?;
        let kind = if ckpt.text_only { "text-only (no map tokens)" } else { "aligned" };
        Ok(Self { name: format!("{kind}, {} steps", ckpt.step), pipeline, text_only: ckpt.text_only })
    }

    /// The model's answer to one pair.
    pub fn answer(&self, pair: &QaPair, max_tokens: usize) -> Result<String, EvalError> {
        let frame = if self.text_only {
            None
        } else {
            let sc = pair.scenario().map_err(EvalError::Scene)?;
            Some(pair.scene_frame(&sc))
        };
        Ok(self.pipeline.answer(frame.as_deref(), &pair.question, max_tokens)?)
    }

    /// The pipeline's fingerprint name (which weights answered).
    pub fn weights_name(&self) -> &str {
        &self.pipeline.fingerprint().name
    }
}

/// The test sample: per family, the first `per_family` test pairs in an order shuffled by `seed`.
pub fn test_sample(pairs: &[QaPair], per_family: usize, seed: u64) -> Vec<&QaPair> {
    let mut by_family: BTreeMap<QaFamily, Vec<&QaPair>> = BTreeMap::new();
    for p in pairs.iter().filter(|p| p.part == QaPart::Test) {
        by_family.entry(p.family).or_default().push(p);
    }
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut out = Vec::new();
    for list in by_family.values_mut() {
        list.shuffle(&mut rng);
        out.extend(list.iter().take(per_family).copied());
    }
    out
}

/// One answered pair (for the run's JSON record).
#[derive(Debug, Clone, Serialize)]
pub struct Answered {
    /// The pair's family.
    pub family: QaFamily,
    /// The reference answer's [`QaPair::answer_class`].
    pub class: String,
    /// The reference answer text.
    pub expected: String,
    /// The model's answer text.
    pub answer: String,
    /// Whether [`is_correct`] accepted it.
    pub right: bool,
}

/// A model's scores on the sample.
#[derive(Debug, Default, Clone)]
pub struct Scores {
    /// Right / asked per family.
    pub accuracy: Accuracy,
    /// `(family, answer class) → (right, asked)`.
    pub recall: BTreeMap<(QaFamily, String), (usize, usize)>,
    /// Every answered pair, in the order asked.
    pub answered: Vec<Answered>,
}

impl Scores {
    /// Scores the model's `answer` to `pair` and records it in all three tallies.
    pub fn add(&mut self, pair: &QaPair, answer: String) {
        let right = is_correct(pair, &answer);
        self.accuracy.add(pair.family, right);
        let class = pair.answer_class();
        let e = self.recall.entry((pair.family, class.clone())).or_default();
        e.0 += usize::from(right);
        e.1 += 1;
        self.answered.push(Answered { family: pair.family, class, expected: pair.answer.clone(), answer, right });
    }
}

/// Mean of the per-family shares of `acc` over the families `keep` selects (None if none asked).
pub fn mean_share(acc: &Accuracy, keep: impl Fn(QaFamily) -> bool) -> Option<f64> {
    let shares: Vec<f64> = QaFamily::ALL.into_iter().filter(|f| keep(*f)).filter_map(|f| acc.share(f)).collect();
    (!shares.is_empty()).then(|| shares.iter().sum::<f64>() / shares.len() as f64)
}

/// Selects families (for the table's means).
type FamilyFilter = fn(QaFamily) -> bool;

/// The accuracy table: one row per family, one column per model (percent), then the means of
/// the categorical, numeric and scene-grounded families.
pub fn table(columns: &[(&str, &Accuracy)]) -> String {
    let mut out = String::from("| family | kind | asked |");
    for (name, _) in columns {
        out.push_str(&format!(" {name} |"));
    }
    out.push_str("\n|---|---|---|");
    out.push_str(&"---|".repeat(columns.len()));
    out.push('\n');
    let pct = |v: Option<f64>| v.map_or("–".to_string(), |v| format!("{:.1}", 100.0 * v));
    for family in QaFamily::ALL {
        let asked = columns.iter().find_map(|(_, a)| a.per_family.get(&family).map(|&(_, n)| n)).unwrap_or(0);
        if asked == 0 {
            continue;
        }
        let kind = match (family.is_categorical(), family.is_scene_grounded()) {
            (true, true) => "categorical, scene",
            (true, false) => "categorical",
            (false, true) => "numeric, scene",
            (false, false) => "numeric",
        };
        out.push_str(&format!("| {} | {kind} | {asked} |", family.name()));
        for (_, acc) in columns {
            out.push_str(&format!(" {} |", pct(acc.share(family))));
        }
        out.push('\n');
    }
    let means: [(&str, FamilyFilter); 3] = [
        ("mean, categorical", QaFamily::is_categorical),
        ("mean, numeric", |f| !f.is_categorical()),
        ("mean, scene-grounded", QaFamily::is_scene_grounded),
    ];
    for (label, keep) in means {
        out.push_str(&format!("| **{label}** | | |"));
        for (_, acc) in columns {
            out.push_str(&format!(" {} |", pct(mean_share(acc, keep))));
        }
        out.push('\n');
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use asyncdriver_sim::scenario::ScenarioType;

    fn pair(family: QaFamily, part: QaPart, seed: u64, answer: &str) -> QaPair {
        QaPair {
            scenario_type: ScenarioType::ChangingLane,
            seed,
            commands: vec![],
            edits: vec![],
            log_step: 20,
            part,
            family,
            question: "q".into(),
            answer: answer.into(),
            numbers: vec![],
        }
    }

    #[test]
    fn the_sample_takes_test_pairs_only_and_is_reproducible() {
        let mut pairs = Vec::new();
        for seed in 0..30 {
            for (family, part) in [(QaFamily::Light, QaPart::Test), (QaFamily::Pedestrian, QaPart::Train)] {
                pairs.push(pair(family, part, seed, "no."));
            }
        }
        let a = test_sample(&pairs, 10, 3);
        assert_eq!(a.len(), 10);
        assert!(a.iter().all(|p| p.part == QaPart::Test && p.family == QaFamily::Light));
        let b = test_sample(&pairs, 10, 3);
        assert_eq!(a.iter().map(|p| p.seed).collect::<Vec<_>>(), b.iter().map(|p| p.seed).collect::<Vec<_>>());
        assert_ne!(
            a.iter().map(|p| p.seed).collect::<Vec<_>>(),
            test_sample(&pairs, 10, 4).iter().map(|p| p.seed).collect::<Vec<_>>()
        );
    }

    #[test]
    fn scores_count_accuracy_and_recall_per_class() {
        let mut s = Scores::default();
        s.add(&pair(QaFamily::Light, QaPart::Test, 1, "red."), "red.".into());
        s.add(&pair(QaFamily::Light, QaPart::Test, 2, "none."), "red.".into());
        s.add(&pair(QaFamily::Light, QaPart::Test, 3, "none."), "none".into());
        assert_eq!(s.accuracy.per_family[&QaFamily::Light], (2, 3));
        assert_eq!(s.recall[&(QaFamily::Light, "red".to_string())], (1, 1));
        assert_eq!(s.recall[&(QaFamily::Light, "none".to_string())], (1, 2));
        let t = table(&[("m", &s.accuracy)]);
        assert!(t.contains("| light | categorical, scene | 3 | 66.7 |"), "{t}");
        assert!(t.contains("| **mean, scene-grounded** | | | 66.7 |"), "{t}");
    }
}
