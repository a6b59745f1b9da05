//! Model files: a GGUF checkpoint and an HF safetensors checkpoint with its `config.json`,
//! loaded by the code the LLM daemon loads the real model with, then run for two tokens.
//!
//! The seeds are a one-layer llama small enough that a load takes microseconds (the real
//! model's 100 MB would spend the run copying bytes); the loader's checks do not depend on
//! the model's size.

use std::collections::HashMap;

use asyncdriver_model::llm::{LlamaConfig, LlamaModel, TensorName, WeightMode, permute_qk_hf_to_gguf};
use candle_core::quantized::gguf_file::{self, Value};
use candle_core::quantized::{GgmlDType, QTensor};
use candle_core::{Device, Tensor};

use crate::run::{Scratch, SeedSource, Target, Verdict};

/// `LlamaModel::from_gguf`.
pub const GGUF: Target = Target {
    name: "gguf",
    about: "a GGUF llama checkpoint (F32 and Q4_1 seeds) loaded with quantized weights and run for two tokens",
    seeds: gguf_seeds,
    run: gguf_run,
};

/// `LlamaModel::from_safetensors`.
pub const SAFETENSORS: Target = Target {
    name: "safetensors",
    about: "an HF config.json and safetensors checkpoint (split at a marker line) loaded in f32 and run for two tokens",
    seeds: safetensors_seeds,
    run: safetensors_run,
};

const VOCAB: usize = 32;
const HIDDEN: usize = 32;
const FFN: usize = 64;
const HEADS: usize = 2;
const KV_HEADS: usize = 1;
const CONTEXT: usize = 64;
/// Between the config and the weights in a safetensors input.
const MARKER: &[u8] = b"\n--8<--\n";

fn config_json() -> String {
    format!(
        r#"{{"architectures":["LlamaForCausalLM"],"model_type":"llama","vocab_size":{VOCAB},"hidden_size":{HIDDEN},"intermediate_size":{FFN},"num_hidden_layers":1,"num_attention_heads":{HEADS},"num_key_value_heads":{KV_HEADS},"rope_theta":10000.0,"rms_norm_eps":1e-5,"max_position_embeddings":{CONTEXT},"tie_word_embeddings":true}}"#
    )
}

fn names() -> Vec<TensorName> {
    let mut names = vec![TensorName::TokenEmbedding, TensorName::OutputNorm];
    names.extend([
        TensorName::AttnNorm(0),
        TensorName::Q(0),
        TensorName::K(0),
        TensorName::V(0),
        TensorName::O(0),
        TensorName::FfnNorm(0),
        TensorName::Gate(0),
        TensorName::Up(0),
        TensorName::Down(0),
    ]);
    names
}

/// Deterministic small weights, HF names.
fn hf_weights() -> Result<(LlamaConfig, HashMap<String, Tensor>), String> {
    let config = LlamaConfig::from_hf_json_str(&config_json()).map_err(|e| e.to_string())?;
    let mut weights = HashMap::new();
    for (i, name) in names().into_iter().enumerate() {
        let shape = name.shape(&config);
        let n: usize = shape.iter().product();
        let values: Vec<f32> = (0..n)
            .map(|k| if shape.len() == 1 { 1.0 } else { 0.05 * ((k * 7 + i * 13) as f32 * 0.618).sin() })
            .collect();
        let t = Tensor::from_vec(values, shape, &Device::Cpu).map_err(|e| e.to_string())?;
        weights.insert(name.hf(), t);
    }
    Ok((config, weights))
}

fn gguf_bytes(dtype: GgmlDType) -> Result<Vec<u8>, String> {
    let (config, weights) = hf_weights()?;
    let err = |e: candle_core::Error| e.to_string();
    let mut tensors = Vec::new();
    for name in names() {
        let t = weights.get(&name.hf()).ok_or("missing seed tensor")?;
        let t = match name {
            TensorName::Q(_) => permute_qk_hf_to_gguf(t, config.num_heads).map_err(|e| e.to_string())?,
            TensorName::K(_) => permute_qk_hf_to_gguf(t, config.num_kv_heads).map_err(|e| e.to_string())?,
            _ => t.clone(),
        };
        let ty = if t.rank() == 1 { GgmlDType::F32 } else { dtype };
        tensors.push((name.gguf(), QTensor::quantize(&t, ty).map_err(err)?));
    }
    let metadata = [
        ("general.architecture", Value::String("llama".into())),
        ("llama.embedding_length", Value::U32(HIDDEN as u32)),
        ("llama.feed_forward_length", Value::U32(FFN as u32)),
        ("llama.block_count", Value::U32(1)),
        ("llama.attention.head_count", Value::U32(HEADS as u32)),
        ("llama.attention.head_count_kv", Value::U32(KV_HEADS as u32)),
        ("llama.rope.dimension_count", Value::U32((HIDDEN / HEADS) as u32)),
        ("llama.rope.freq_base", Value::F32(10_000.0)),
        ("llama.attention.layer_norm_rms_epsilon", Value::F32(1e-5)),
        ("llama.context_length", Value::U32(CONTEXT as u32)),
    ];
    let md: Vec<(&str, &Value)> = metadata.iter().map(|(k, v)| (*k, v)).collect();
    let ts: Vec<(&str, &QTensor)> = tensors.iter().map(|(k, v)| (k.as_str(), v)).collect();
    let mut out = std::io::Cursor::new(Vec::new());
    gguf_file::write(&mut out, &md, &ts).map_err(err)?;
    Ok(out.into_inner())
}

fn gguf_seeds(_: &SeedSource) -> Result<Vec<Vec<u8>>, String> {
    Ok(vec![gguf_bytes(GgmlDType::F32)?, gguf_bytes(GgmlDType::Q4_1)?])
}

/// Two tokens through the loaded model: the shapes the loader accepted must also run.
fn two_tokens(model: &LlamaModel) -> Verdict {
    let ids: Vec<u32> = (0..model.config().vocab_size.min(2) as u32).collect();
    let r = model.embed_ids(&ids).and_then(|e| {
        let mut cache = model.new_cache();
        model.forward_last_hidden(&e, 0, &mut cache)
    });
    Verdict::of(r)
}

fn gguf_run(scratch: &Scratch, data: &[u8]) -> Verdict {
    let path = match scratch.write("model.gguf", data) {
        Ok(p) => p,
        Err(e) => return Verdict::Rejected(format!("scratch: {e}")),
    };
    match LlamaModel::from_gguf(&path, WeightMode::Quantized, &Device::Cpu) {
        Ok(model) => two_tokens(&model),
        Err(e) => Verdict::Rejected(e.to_string()),
    }
}

fn safetensors_seeds(_: &SeedSource) -> Result<Vec<Vec<u8>>, String> {
    let (_, weights) = hf_weights()?;
    let dir = Scratch::new("safetensors-seed").map_err(|e| e.to_string())?;
    let path = dir.dir().join("seed.safetensors");
    candle_core::safetensors::save(&weights, &path).map_err(|e| e.to_string())?;
    let bytes = std::fs::read(&path).map_err(|e| e.to_string())?;
    let mut out = config_json().into_bytes();
    out.extend_from_slice(MARKER);
    out.extend(bytes);
    Ok(vec![out])
}

fn safetensors_run(scratch: &Scratch, data: &[u8]) -> Verdict {
    static DEFAULT_CONFIG: std::sync::OnceLock<String> = std::sync::OnceLock::new();
    let (config, weights) = match data.windows(MARKER.len()).position(|w| w == MARKER) {
        Some(i) => (&data[..i], &data[i + MARKER.len()..]),
        None => (DEFAULT_CONFIG.get_or_init(config_json).as_bytes(), data),
    };
    let (Ok(cfg), Ok(st)) = (scratch.write("config.json", config), scratch.write("model.safetensors", weights)) else {
        return Verdict::Rejected("scratch".into());
    };
    match LlamaModel::from_safetensors(&[st], &cfg, WeightMode::F32, &Device::Cpu) {
        Ok(model) => two_tokens(&model),
        Err(e) => Verdict::Rejected(e.to_string()),
    }
}
