//! Stage B on a tiny planner: zero gates start as the GameFormer-only planner, the feature
//! becomes useful where the scene alone cannot tell the targets apart, and the run's files
//! resume and export.

use asyncdriver_model::gameformer::{GameFormer, GameFormerConfig};
use asyncdriver_model::multimodal::adapters::FeatureAdapter;
use asyncdriver_sim::command::CommandKind;
use asyncdriver_sim::observation::ObservationConfig;
use asyncdriver_sim::scenario::ScenarioType;
use asyncdriver_sim::scenarios;
use asyncdriver_train::dataset::{self, DEFAULT_BASE_SEED, training_seed};
use asyncdriver_train::init::SeededVarMap;
use asyncdriver_train::inject::{InjectSample, InjectSpec, InjectTrainer};
use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use std::path::Path;

const LLM_DIM: usize = 8;

/// A GameFormer-only checkpoint (no injection variables) and a stage-A adapters file.
fn checkpoints(dir: &Path) {
    let cfg = GameFormerConfig { feature_dim: 256, injection: false, dropout: 0.0, ..GameFormerConfig::tiny() };
    let vars = VarMap::new();
    GameFormer::load(SeededVarMap::builder(&vars, 5, DType::F32, &Device::Cpu), &cfg).unwrap();
    let planner = dir.join("planner");
    std::fs::create_dir_all(&planner).unwrap();
    vars.save(planner.join("model.safetensors")).unwrap();
    std::fs::write(planner.join("gameformer.json"), serde_json::to_vec(&cfg).unwrap()).unwrap();
    let adapter_vars = VarMap::new();
    FeatureAdapter::load(SeededVarMap::builder(&adapter_vars, 6, DType::F32, &Device::Cpu), LLM_DIM).unwrap();
    let mut tensors: std::collections::HashMap<String, Tensor> = adapter_vars
        .data()
        .lock()
        .unwrap()
        .iter()
        .map(|(k, v)| (format!("feature_adapter.{k}"), v.as_tensor().clone()))
        .collect();
    tensors.insert("map_adapter.weight".into(), Tensor::ones((3, 2), DType::F32, &Device::Cpu).unwrap());
    candle_core::safetensors::save(&tensors, dir.join("adapters.safetensors")).unwrap();
}

/// Two scenes, each twice: once with the expert's future and feature `+1`, once with a future
/// at a third of the expert's progress and feature `−1`. Only the feature tells them apart.
fn samples() -> Vec<InjectSample> {
    let ty = ScenarioType::FollowingLaneWithLead;
    let seed = training_seed(DEFAULT_BASE_SEED, ty, 0);
    let sc = scenarios::generate(ty, seed).unwrap();
    let cut = dataset::scenario_samples(&sc, seed, 40, &ObservationConfig::training(), None);
    let mut out = Vec::new();
    for s in cut.into_iter().skip(1).take(2) {
        let mut slow = s.clone();
        for p in &mut slow.ego_future {
            p[0] /= 3.0;
            p[1] /= 3.0;
        }
        let (command, since_onset) = (None, None);
        out.push(InjectSample {
            sample: s,
            hidden: vec![1.0; LLM_DIM],
            age: 0,
            instructed: false,
            command,
            since_onset,
        });
        let (command, since_onset) = (Some(CommandKind::Stop), Some(0.5));
        out.push(InjectSample {
            sample: slow,
            hidden: vec![-1.0; LLM_DIM],
            age: 0,
            instructed: true,
            command,
            since_onset,
        });
    }
    out
}

fn spec() -> InjectSpec {
    InjectSpec { batch: 4, epochs: 1, lr: 1e-2, weight_decay: 0.0, new_parts_lr_scale: 1.0, ..InjectSpec::default() }
}

#[test]
fn zero_gates_start_blind_and_the_feature_separates_what_the_scene_cannot() {
    let dir = tempfile::tempdir().unwrap();
    checkpoints(dir.path());
    let data = samples();
    let mut trainer =
        InjectTrainer::new(&dir.path().join("planner"), &dir.path().join("adapters.safetensors"), LLM_DIM, spec())
            .unwrap();
    let (with, without) = (trainer.evaluate(&data, true).unwrap(), trainer.evaluate(&data, false).unwrap());
    assert_eq!(with.max_gate, 0.0);
    assert!((with.loss - without.loss).abs() < 1e-6, "zero gates must add nothing: {} vs {}", with.loss, without.loss);
    let batch: Vec<&InjectSample> = data.iter().collect();
    for _ in 0..80 {
        trainer.step(&batch).unwrap();
    }
    let (with, without) = (trainer.evaluate(&data, true).unwrap(), trainer.evaluate(&data, false).unwrap());
    assert!(with.max_gate > 0.01, "gates stayed shut: {}", with.max_gate);
    assert!(
        with.planning < 0.7 * without.planning,
        "the feature did not help: planning loss {} with it, {} without",
        with.planning,
        without.planning
    );
}

#[test]
fn the_blind_control_trains_gameformer_on_the_same_samples_and_leaves_the_gates_shut() {
    let dir = tempfile::tempdir().unwrap();
    checkpoints(dir.path());
    let data = samples();
    let blind = InjectSpec { blind: true, ..spec() };
    let mut trainer =
        InjectTrainer::new(&dir.path().join("planner"), &dir.path().join("adapters.safetensors"), LLM_DIM, blind)
            .unwrap();
    let start = trainer.evaluate(&data, false).unwrap();
    let batch: Vec<&InjectSample> = data.iter().collect();
    for _ in 0..10 {
        trainer.step(&batch).unwrap();
    }
    let (with, without) = (trainer.evaluate(&data, true).unwrap(), trainer.evaluate(&data, false).unwrap());
    assert_eq!(with.max_gate, 0.0, "no feature, no gradient into the gates");
    assert!((with.loss - without.loss).abs() < 1e-6, "{} vs {}", with.loss, without.loss);
    assert!(without.loss < start.loss, "GameFormer itself learns: {} -> {}", start.loss, without.loss);
}

#[test]
fn a_saved_run_resumes_identically_and_exports_the_deployable_pair() {
    let dir = tempfile::tempdir().unwrap();
    checkpoints(dir.path());
    let data = samples();
    let batch: Vec<&InjectSample> = data.iter().collect();
    let adapters = dir.path().join("adapters.safetensors");
    let mut a = InjectTrainer::new(&dir.path().join("planner"), &adapters, LLM_DIM, spec()).unwrap();
    a.step(&batch).unwrap();
    let latest = dir.path().join("run/latest");
    a.save(&latest).unwrap();
    let mut b = InjectTrainer::resume(&latest, LLM_DIM).unwrap();
    assert_eq!(b.state.step, 1);
    let (sa, sb) = (a.step(&batch).unwrap(), b.step(&batch).unwrap());
    assert!((sa.loss - sb.loss).abs() < 1e-9 * sa.loss.abs().max(1.0), "{} vs {}", sa.loss, sb.loss);

    let export = dir.path().join("export");
    a.export(&export.join("planner"), &export.join("llm-adapters.safetensors")).unwrap();
    let out = candle_core::safetensors::load(export.join("llm-adapters.safetensors"), &Device::Cpu).unwrap();
    let before = candle_core::safetensors::load(&adapters, &Device::Cpu).unwrap();
    assert!(out.contains_key("map_adapter.weight"), "the stage-A parts are kept");
    let moved = |k: &str| {
        (out[k].clone() - before[k].clone()).unwrap().abs().unwrap().sum_all().unwrap().to_scalar::<f32>().unwrap()
    };
    assert!(moved("feature_adapter.weight") > 0.0, "the trained Feature Adapter replaces stage A's");
    let cfg: GameFormerConfig =
        serde_json::from_slice(&std::fs::read(export.join("planner/gameformer.json")).unwrap()).unwrap();
    assert!(cfg.injection);
    let vb = unsafe {
        VarBuilder::from_mmaped_safetensors(&[export.join("planner/model.safetensors")], DType::F32, &Device::Cpu)
    }
    .unwrap();
    GameFormer::load(vb, &cfg).expect("the exported planner loads with injection");
}

#[test]
fn checkpoints_that_do_not_fit_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    checkpoints(dir.path());
    let planner = dir.path().join("planner");
    // An adapters file without a Feature Adapter.
    let bad = dir.path().join("no-feature-adapter.safetensors");
    let ones = Tensor::ones((3, 2), DType::F32, &Device::Cpu).unwrap();
    candle_core::safetensors::save(&std::collections::HashMap::from([("map_adapter.weight".to_string(), ones)]), &bad)
        .unwrap();
    let err = InjectTrainer::new(&planner, &bad, LLM_DIM, spec()).err().expect("must fail").to_string();
    assert!(err.contains("feature_adapter"), "{err}");
    // A Feature Adapter for another LLM width.
    let adapters = dir.path().join("adapters.safetensors");
    let err = InjectTrainer::new(&planner, &adapters, LLM_DIM + 1, spec()).err().expect("must fail").to_string();
    assert!(err.contains("shape"), "{err}");
    // A planner file that lacks a non-injection variable.
    let mut stored = candle_core::safetensors::load(planner.join("model.safetensors"), &Device::Cpu).unwrap();
    let name = stored.keys().find(|k| k.starts_with("encoder.")).unwrap().clone();
    stored.remove(&name);
    candle_core::safetensors::save(&stored, planner.join("model.safetensors")).unwrap();
    let err = InjectTrainer::new(&planner, &adapters, LLM_DIM, spec()).err().expect("must fail").to_string();
    assert!(err.contains(&name), "{err}");
}
