//! Checkpoint loading and saving without the LLM (a tiny LLM width stands in for it).

use candle_core::Device;

use super::*;
use crate::gameformer::GameFormerConfig;

const LLM_DIM: usize = 8;

fn encoder() -> GameFormerConfig {
    FeatureConfig { map_encoder_layers: 1, ..FeatureConfig::default() }.map_encoder()
}

#[test]
fn fresh_weights_are_reproducible_and_round_trip() {
    let dev = Device::Cpu;
    let a = AdapterWeights::fresh(3, &encoder(), LLM_DIM, &dev).unwrap();
    let names = a.shapes();
    for prefix in ["map_encoder.", "map_adapter.", "feature_adapter.", "heads."] {
        assert!(names.keys().any(|n| n.starts_with(prefix)), "{prefix}");
    }
    assert_eq!(names["map_adapter.weight"], vec![LLM_DIM, 256]);
    assert_eq!(names["feature_adapter.weight"], vec![256, LLM_DIM]);

    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("adapters.safetensors");
    a.save(&path).unwrap();
    let b = AdapterWeights::load(&path, &encoder(), LLM_DIM, &dev).unwrap();
    assert_eq!(b.shapes(), names);
    assert_eq!(b.origin(), &AdapterOrigin::Checkpoint(path.clone()));
    assert_eq!(b.short_name(), "adapters");
    let value = |w: &AdapterWeights| {
        let data = w.vars().data().lock().unwrap();
        data["feature_adapter.weight"].as_tensor().flatten_all().unwrap().to_vec1::<f32>().unwrap()
    };
    assert_eq!(value(&a), value(&b));
    let again = AdapterWeights::fresh(3, &encoder(), LLM_DIM, &dev).unwrap();
    assert_eq!(value(&a), value(&again));
    assert_ne!(value(&a), value(&AdapterWeights::fresh(4, &encoder(), LLM_DIM, &dev).unwrap()));
    assert_ne!(a.content_hash(), b.content_hash());
}

#[test]
fn bad_checkpoints_give_typed_errors() {
    let dev = Device::Cpu;
    let dir = tempfile::tempdir().unwrap();
    let missing = dir.path().join("nope.safetensors");
    assert!(matches!(
        AdapterWeights::load(&missing, &encoder(), LLM_DIM, &dev),
        Err(FeatureError::CheckpointOpen { .. })
    ));

    let good = dir.path().join("good.safetensors");
    AdapterWeights::fresh(1, &encoder(), LLM_DIM, &dev).unwrap().save(&good).unwrap();
    let bytes = std::fs::read(&good).unwrap();
    let truncated = dir.path().join("truncated.safetensors");
    std::fs::write(&truncated, &bytes[..bytes.len() / 2]).unwrap();
    assert!(matches!(
        AdapterWeights::load(&truncated, &encoder(), LLM_DIM, &dev),
        Err(FeatureError::InvalidCheckpoint { .. })
    ));
    let garbage = dir.path().join("garbage.safetensors");
    std::fs::write(&garbage, b"not a safetensors file").unwrap();
    assert!(matches!(
        AdapterWeights::load(&garbage, &encoder(), LLM_DIM, &dev),
        Err(FeatureError::InvalidCheckpoint { .. })
    ));

    // Saved for another LLM width.
    match AdapterWeights::load(&good, &encoder(), 2 * LLM_DIM, &dev) {
        Err(FeatureError::TensorShape { name, found, expected, .. }) => {
            assert_eq!(found.iter().product::<usize>() * 2, expected.iter().product::<usize>(), "{name}");
        }
        other => panic!("expected a shape error, got {other:?}"),
    }
    // Saved for a deeper encoder: the extra layer's tensors are unexpected here.
    let deep = dir.path().join("deep.safetensors");
    let deeper = FeatureConfig { map_encoder_layers: 2, ..FeatureConfig::default() }.map_encoder();
    AdapterWeights::fresh(1, &deeper, LLM_DIM, &dev).unwrap().save(&deep).unwrap();
    assert!(matches!(
        AdapterWeights::load(&deep, &encoder(), LLM_DIM, &dev),
        Err(FeatureError::UnexpectedTensor { name, .. }) if name.starts_with("map_encoder.fusion.1")
    ));
    // ... and a shallower file lacks the second layer.
    assert!(matches!(
        AdapterWeights::load(&good, &deeper, LLM_DIM, &dev),
        Err(FeatureError::MissingTensor { name, .. }) if name.starts_with("map_encoder.fusion.1")
    ));
}
