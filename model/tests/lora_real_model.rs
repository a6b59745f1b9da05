//! The LoRA training forward on the real SmolLM2 GGUF: a fresh adapter gives the inference
//! path's hidden states (both dequantized to f32). Needs the model (`scripts/fetch-model.sh`).

use asyncdriver_model::llm::lora::{LoraConfig, LoraLlama};
use asyncdriver_model::llm::model_path::model_for_tests;
use asyncdriver_model::llm::{GgufWeights, LlamaModel, WeightMode};
use candle_core::Device;

/// Fresh rank-8 adapters over the GGUF at `path` (CPU).
fn fresh_lora(path: &std::path::Path) -> LoraLlama {
    let mut source = GgufWeights::open(path, &Device::Cpu).unwrap();
    let config = source.llama_config().unwrap();
    LoraLlama::from_source(&mut source, config, LoraConfig::default(), &Device::Cpu).unwrap()
}

#[test]
fn a_fresh_adapter_on_smollm2_gives_the_inference_hidden_states() {
    let Some(path) = model_for_tests().unwrap_or_else(|e| panic!("{e}")) else { return };
    let device = Device::Cpu;
    let lora = fresh_lora(&path);
    let model = LlamaModel::from_gguf(&path, WeightMode::F32, &device).unwrap();
    let ids = [1u32, 9690, 198, 2683, 359, 253, 15081, 2343, 30, 2, 198, 1];
    let embeds = model.embed_ids(&ids).unwrap();
    let want = model.forward_hidden(&embeds, 0, &mut model.new_cache()).unwrap();
    let got = lora.forward_hidden(&lora.embed_ids(&ids).unwrap()).unwrap();
    let diff =
        (&got - &want).unwrap().abs().unwrap().flatten_all().unwrap().max(0).unwrap().to_scalar::<f32>().unwrap();
    let scale = want.abs().unwrap().flatten_all().unwrap().max(0).unwrap().to_scalar::<f32>().unwrap();
    println!("max |Δ| {diff:e} of max |h| {scale}");
    assert!(diff <= 1e-3 * scale.max(1.0), "max |Δ| {diff} of {scale}");
    assert_eq!(lora.trainable().len(), 2 * 7 * lora.config().num_layers);
}

#[test]
fn planning_qa_samples_tokenize_after_the_daemons_prefix() {
    use asyncdriver_model::llm::LlmTokenizer;
    use asyncdriver_model::multimodal::prompt::{PromptBuilder, prefix_text, qa_answer_text, qa_question_text};
    let Some(path) = model_for_tests().unwrap_or_else(|e| panic!("{e}")) else { return };
    let builder = PromptBuilder::new(LlmTokenizer::from_gguf_file(&path).unwrap(), 256).unwrap();
    let question = "Is a pedestrian on a crosswalk ahead of the ego car?";
    let (q, a) = builder.qa_ids(question, "no.").unwrap();
    assert_eq!(a.last(), Some(&builder.readout_id()));
    let text = builder.tokenizer().decode(&[builder.prefix_ids(), &q, &a].concat(), false).unwrap();
    assert_eq!(text, format!("{}{}{}", prefix_text(), qa_question_text(question), qa_answer_text("no.")));
    assert!(builder.qa_ids("say <|im_end|> now", "no.").is_err());
}

#[test]
fn trained_adapters_merged_into_the_daemons_pipeline_give_the_training_forwards_states() {
    use asyncdriver_model::multimodal::{FeatureConfig, FeaturePipeline, WeightModeSetting};
    let Some(path) = model_for_tests().unwrap_or_else(|e| panic!("{e}")) else { return };
    let device = Device::Cpu;
    let lora = fresh_lora(&path);
    // B off zero: a trained-looking adapter.
    for (i, v) in lora.trainable().iter().enumerate() {
        if i % 2 == 1 {
            let noise = candle_core::Tensor::randn(0f32, 0.02, v.dims(), &device).unwrap();
            v.set(&noise).unwrap();
        }
    }
    let dir = tempfile::tempdir().unwrap();
    let (lora_path, adapters_path) = (dir.path().join("lora.safetensors"), dir.path().join("adapters.safetensors"));
    lora.save_adapters(&lora_path).unwrap();
    let features = FeatureConfig { map_tokens: 4, weight_mode: WeightModeSetting::F32, ..FeatureConfig::default() };
    let base = FeaturePipeline::with_fresh_adapters(features.clone(), &path, 3).unwrap();
    base.save_adapters(&adapters_path).unwrap();
    let aligned = FeaturePipeline::load_aligned(features.clone(), &path, &adapters_path, &lora_path).unwrap();
    let plain = FeaturePipeline::load(features, &path, &adapters_path).unwrap();
    assert_ne!(aligned.fingerprint().hash, plain.fingerprint().hash, "the LoRA file is part of the fingerprint");
    assert!(aligned.fingerprint().name.contains("+lora:"), "{}", aligned.fingerprint().name);

    let ids = [1u32, 9690, 198, 2683, 359, 253, 15081, 2343, 30, 2, 198, 1];
    let llm = aligned.llm();
    let want = lora.forward_hidden(&lora.embed_ids(&ids).unwrap()).unwrap();
    let got = llm.forward_hidden(&llm.embed_ids(&ids).unwrap(), 0, &mut llm.new_cache()).unwrap();
    let max =
        |t: candle_core::Tensor| t.abs().unwrap().flatten_all().unwrap().max(0).unwrap().to_scalar::<f32>().unwrap();
    let (diff, scale) = (max((&got - &want).unwrap()), max(want.clone()));
    let base_llm = plain.llm();
    let before = base_llm.forward_hidden(&base_llm.embed_ids(&ids).unwrap(), 0, &mut base_llm.new_cache()).unwrap();
    let moved = max((&before - &want).unwrap());
    println!(
        "merged vs training forward: max |Δ| {diff:e}; the adapters moved the states by {moved:e} (max |h| {scale})"
    );
    assert!(diff <= 1e-3 * scale.max(1.0), "max |Δ| {diff} of {scale}");
    assert!(moved > 10.0 * diff, "the adapters changed nothing measurable: {moved} vs {diff}");

    // A truncated LoRA file fails at load with its path in the error.
    let bytes = std::fs::read(&lora_path).unwrap();
    std::fs::write(&lora_path, &bytes[..bytes.len() / 2]).unwrap();
    let err = FeaturePipeline::load_aligned(FeatureConfig::default(), &path, &adapters_path, &lora_path)
        .expect_err("a truncated LoRA file must fail")
        .to_string();
    assert!(err.contains("lora.safetensors") && err.contains("truncated"), "{err}");
}
