//! A tiny random llama written as HF safetensors and as GGUF: both loaders, the rope layouts, the
//! KV cache, prefix reuse and the error paths, without the real model.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use asyncdriver_model::llm::{LlamaModel, LlmError, PrefixCache, TensorName, WeightMode, permute_qk_hf_to_gguf};
use candle_core::quantized::gguf_file::{self, Value};
use candle_core::quantized::{GgmlDType, QTensor};
use candle_core::{DType, Device, IndexOp, Tensor};

const VOCAB: usize = 96;
const HIDDEN: usize = 64;
const FFN: usize = 128;
const LAYERS: usize = 2;
const HEADS: usize = 4;
const KV_HEADS: usize = 2;
const HEAD_DIM: usize = HIDDEN / HEADS;
const CONTEXT: usize = 128;
const ROPE_THETA: f32 = 10_000.0;
const RMS_EPS: f32 = 1e-5;

/// Deterministic uniform values in [-scale, scale) (splitmix64), so failures reproduce.
struct Rng(u64);

impl Rng {
    fn next_f32(&mut self) -> f32 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^= z >> 31;
        (z >> 40) as f32 / (1u64 << 24) as f32 * 2.0 - 1.0
    }

    fn tensor(&mut self, shape: &[usize], scale: f32, offset: f32) -> Tensor {
        let n: usize = shape.iter().product();
        let data: Vec<f32> = (0..n).map(|_| offset + scale * self.next_f32()).collect();
        Tensor::from_vec(data, shape, &Device::Cpu).unwrap()
    }
}

/// HF-named random weights (untied LM head when `tied` is false).
fn random_hf_weights(seed: u64, tied: bool) -> HashMap<String, Tensor> {
    let config = hf_config();
    let mut rng = Rng(seed);
    let mut names = vec![TensorName::TokenEmbedding, TensorName::OutputNorm];
    if !tied {
        names.push(TensorName::Output);
    }
    for l in 0..LAYERS {
        names.extend([
            TensorName::AttnNorm(l),
            TensorName::Q(l),
            TensorName::K(l),
            TensorName::V(l),
            TensorName::O(l),
            TensorName::FfnNorm(l),
            TensorName::Gate(l),
            TensorName::Up(l),
            TensorName::Down(l),
        ]);
    }
    names
        .into_iter()
        .map(|name| {
            let shape = name.shape(&config);
            // Norm scales near 1, matrices small enough that 2 blocks stay well conditioned.
            let t = if shape.len() == 1 {
                rng.tensor(&shape, 0.2, 1.0)
            } else {
                rng.tensor(&shape, 0.5 / (shape[1] as f32).sqrt() * 1.7, 0.0)
            };
            (name.hf(), t)
        })
        .collect()
}

fn hf_config() -> asyncdriver_model::llm::LlamaConfig {
    asyncdriver_model::llm::LlamaConfig::from_hf_json_str(&config_json()).unwrap()
}

fn config_json() -> String {
    format!(
        r#"{{"architectures":["LlamaForCausalLM"],"model_type":"llama","vocab_size":{VOCAB},
        "hidden_size":{HIDDEN},"intermediate_size":{FFN},"num_hidden_layers":{LAYERS},
        "num_attention_heads":{HEADS},"num_key_value_heads":{KV_HEADS},"rope_theta":{ROPE_THETA},
        "rms_norm_eps":{RMS_EPS},"max_position_embeddings":{CONTEXT},"rope_scaling":null,
        "tie_word_embeddings":false,"torch_dtype":"float32"}}"#
    )
}

fn write_hf(dir: &Path, weights: &HashMap<String, Tensor>) -> (PathBuf, PathBuf) {
    let st = dir.join("model.safetensors");
    candle_core::safetensors::save(weights, &st).unwrap();
    let cfg = dir.join("config.json");
    std::fs::write(&cfg, config_json()).unwrap();
    (st, cfg)
}

/// The GGUF llama.cpp's converter would write for these HF weights: renamed tensors, q/k rows
/// permuted for interleaved rope, `llama.*` metadata. `dtype` picks the tensor storage.
fn write_gguf(path: &Path, weights: &HashMap<String, Tensor>, dtype: GgmlDType, arch: &str, skip: Option<TensorName>) {
    let config = hf_config();
    let mut tensors: Vec<(String, QTensor)> = Vec::new();
    let mut names = vec![TensorName::TokenEmbedding, TensorName::OutputNorm, TensorName::Output];
    for l in 0..LAYERS {
        names.extend([
            TensorName::AttnNorm(l),
            TensorName::Q(l),
            TensorName::K(l),
            TensorName::V(l),
            TensorName::O(l),
            TensorName::FfnNorm(l),
            TensorName::Gate(l),
            TensorName::Up(l),
            TensorName::Down(l),
        ]);
    }
    for name in names {
        if Some(name) == skip {
            continue;
        }
        let Some(t) = weights.get(&name.hf()) else {
            continue;
        };
        let t = match name {
            TensorName::Q(_) => permute_qk_hf_to_gguf(t, config.num_heads).unwrap(),
            TensorName::K(_) => permute_qk_hf_to_gguf(t, config.num_kv_heads).unwrap(),
            _ => t.clone(),
        };
        // llama.cpp keeps 1-D norm scales in f32 whatever the matrix type.
        let ty = if t.rank() == 1 { GgmlDType::F32 } else { dtype };
        tensors.push((name.gguf(), QTensor::quantize(&t, ty).unwrap()));
    }
    let metadata: Vec<(&str, Value)> = vec![
        ("general.architecture", Value::String(arch.into())),
        ("llama.embedding_length", Value::U32(HIDDEN as u32)),
        ("llama.feed_forward_length", Value::U32(FFN as u32)),
        ("llama.block_count", Value::U32(LAYERS as u32)),
        ("llama.attention.head_count", Value::U32(HEADS as u32)),
        ("llama.attention.head_count_kv", Value::U32(KV_HEADS as u32)),
        ("llama.rope.dimension_count", Value::U32(HEAD_DIM as u32)),
        ("llama.rope.freq_base", Value::F32(ROPE_THETA)),
        ("llama.attention.layer_norm_rms_epsilon", Value::F32(RMS_EPS)),
        ("llama.context_length", Value::U32(CONTEXT as u32)),
    ];
    let md: Vec<(&str, &Value)> = metadata.iter().map(|(k, v)| (*k, v)).collect();
    let ts: Vec<(&str, &QTensor)> = tensors.iter().map(|(k, v)| (k.as_str(), v)).collect();
    let mut file = std::fs::File::create(path).unwrap();
    gguf_file::write(&mut file, &md, &ts).unwrap();
}

fn ids(n: usize) -> Vec<u32> {
    (0..n).map(|i| ((i * 37 + 11) % VOCAB) as u32).collect()
}

fn run(model: &LlamaModel, ids: &[u32]) -> Tensor {
    let mut cache = model.new_cache();
    let embeds = model.embed_ids(ids).unwrap();
    model.forward_hidden(&embeds, 0, &mut cache).unwrap()
}

fn max_abs_diff(a: &Tensor, b: &Tensor) -> f32 {
    (a - b).unwrap().abs().unwrap().flatten_all().unwrap().max(0).unwrap().to_scalar::<f32>().unwrap()
}

/// Smallest per-position cosine between two (1, t, d) tensors.
fn min_cosine(a: &Tensor, b: &Tensor) -> f32 {
    let dot = (a * b).unwrap().sum(2).unwrap();
    let na = a.sqr().unwrap().sum(2).unwrap().sqrt().unwrap();
    let nb = b.sqr().unwrap().sum(2).unwrap().sqrt().unwrap();
    let cos = (dot / (na * nb).unwrap()).unwrap();
    cos.flatten_all().unwrap().min(0).unwrap().to_scalar::<f32>().unwrap()
}

#[test]
fn safetensors_and_gguf_give_the_same_hidden_states() {
    let dir = tempfile::tempdir().unwrap();
    let weights = random_hf_weights(7, false);
    let (st, cfg) = write_hf(dir.path(), &weights);
    let gguf = dir.path().join("tiny.gguf");
    write_gguf(&gguf, &weights, GgmlDType::F32, "llama", None);

    let dev = Device::Cpu;
    let hf = LlamaModel::from_safetensors(&[st], &cfg, WeightMode::F32, &dev).unwrap();
    let gg = LlamaModel::from_gguf(&gguf, WeightMode::F32, &dev).unwrap();
    assert_eq!(hf.config().rope, asyncdriver_model::llm::RopeVariant::RotateHalf);
    assert_eq!(gg.config().rope, asyncdriver_model::llm::RopeVariant::Interleaved);
    assert!(!hf.tied_embeddings() && !gg.tied_embeddings());

    let tokens = ids(23);
    let h_hf = run(&hf, &tokens);
    let h_gg = run(&gg, &tokens);
    assert_eq!(h_hf.dims(), &[1, 23, HIDDEN]);
    let diff = max_abs_diff(&h_hf, &h_gg);
    assert!(diff <= 1e-4, "hidden states differ by {diff}");
    let diff = max_abs_diff(&hf.logits(&h_hf).unwrap(), &gg.logits(&h_gg).unwrap());
    assert!(diff <= 1e-4, "logits differ by {diff}");

    // Loading the GGUF as if it were HF-ordered (rotate-half on permuted rows) must NOT agree:
    // this is what makes the equality above a check of the permutation + rope pairing.
    let mut hf_named_perm: HashMap<String, Tensor> = weights.clone();
    for l in 0..LAYERS {
        let q = permute_qk_hf_to_gguf(&weights[&TensorName::Q(l).hf()], HEADS).unwrap();
        let k = permute_qk_hf_to_gguf(&weights[&TensorName::K(l).hf()], KV_HEADS).unwrap();
        hf_named_perm.insert(TensorName::Q(l).hf(), q);
        hf_named_perm.insert(TensorName::K(l).hf(), k);
    }
    let wrong_dir = tempfile::tempdir().unwrap();
    let (st2, cfg2) = write_hf(wrong_dir.path(), &hf_named_perm);
    let wrong = LlamaModel::from_safetensors(&[st2], &cfg2, WeightMode::F32, &dev).unwrap();
    let diff = max_abs_diff(&h_hf, &run(&wrong, &tokens));
    assert!(diff > 1e-2, "rope layout had no effect ({diff})");
}

#[test]
fn directory_input_and_tied_embeddings() {
    let dir = tempfile::tempdir().unwrap();
    let weights = random_hf_weights(11, true);
    let (_, cfg) = write_hf(dir.path(), &weights);
    let dev = Device::Cpu;
    let model = LlamaModel::from_safetensors(&[dir.path().to_path_buf()], &cfg, WeightMode::F32, &dev).unwrap();
    assert!(model.tied_embeddings());
    let h = run(&model, &ids(5));
    let logits = model.logits(&h).unwrap();
    assert_eq!(logits.dims(), &[1, 5, VOCAB]);
    // Tied head: logits are dot products with the embedding rows.
    let table = &weights[&TensorName::TokenEmbedding.hf()];
    let manual = h.i(0).unwrap().matmul(&table.t().unwrap()).unwrap();
    assert!(max_abs_diff(&logits.i(0).unwrap(), &manual) <= 1e-4);
}

#[test]
fn kv_cache_incremental_equals_full_and_prefix_cache_equals_uncached() {
    let dir = tempfile::tempdir().unwrap();
    let weights = random_hf_weights(3, false);
    let gguf = dir.path().join("tiny.gguf");
    write_gguf(&gguf, &weights, GgmlDType::F32, "llama", None);
    let model = LlamaModel::from_gguf(&gguf, WeightMode::F32, &Device::Cpu).unwrap();
    let tokens = ids(30);
    let full = run(&model, &tokens);

    // Token by token through one cache.
    let mut cache = model.new_cache();
    let mut rows = Vec::new();
    for (pos, &id) in tokens.iter().enumerate() {
        let e = model.embed_ids(&[id]).unwrap();
        rows.push(model.forward_hidden(&e, pos, &mut cache).unwrap());
    }
    assert_eq!(cache.len(), tokens.len());
    let stepwise = Tensor::cat(&rows, 1).unwrap();
    assert!(max_abs_diff(&full, &stepwise) <= 1e-4);

    // Prefix of 18, two different suffixes from the same cached prefix.
    let prefix = PrefixCache::new(&model, &tokens[..18]).unwrap();
    let (suffix_h, ext) = prefix.forward_prompt(&model, &tokens).unwrap();
    assert_eq!(ext.len(), 30);
    assert_eq!(prefix.len(), 18);
    let joined = Tensor::cat(&[prefix.hidden(), &suffix_h], 1).unwrap();
    assert!(max_abs_diff(&full, &joined) <= 1e-4);
    let other: Vec<u32> = tokens[..18].iter().copied().chain([5, 6, 7]).collect();
    let (other_h, _) = prefix.forward_prompt(&model, &other).unwrap();
    let other_full = run(&model, &other);
    assert!(max_abs_diff(&other_full.narrow(1, 18, 3).unwrap(), &other_h) <= 1e-4);

    // Truncating a cache back to the prefix gives the same continuation again.
    let mut cache = ext.clone();
    cache.truncate(18).unwrap();
    let again = model.forward_hidden(&model.embed_ids(&tokens[18..]).unwrap(), 18, &mut cache).unwrap();
    assert!(max_abs_diff(&again, &suffix_h) <= 1e-6);

    // Wrong index_pos is refused, not silently mis-masked.
    let mut cache = model.new_cache();
    let e = model.embed_ids(&tokens[..3]).unwrap();
    assert!(matches!(model.forward_hidden(&e, 2, &mut cache), Err(LlmError::CachePosition { .. })));
    // So is running past the context window.
    let long = model.embed_ids(&ids(CONTEXT + 1)).unwrap();
    assert!(matches!(model.forward_hidden(&long, 0, &mut model.new_cache()), Err(LlmError::ContextOverflow { .. })));
}

/// Every weight mode this host runs: Bf16 needs AMX tiles or AVX512-BF16 (elsewhere loading it is an error).
fn weight_modes_here() -> Vec<WeightMode> {
    let mut modes = vec![WeightMode::F32, WeightMode::Quantized, WeightMode::F16];
    if asyncdriver_model::llm::amx::bf16_available() {
        modes.push(WeightMode::Bf16);
    } else {
        eprintln!("no bf16 kernel (AMX or AVX512-BF16) here: weight mode Bf16 is not exercised");
    }
    modes
}

#[test]
fn bf16_mode_without_amx_is_a_clear_error() {
    if asyncdriver_model::llm::amx::bf16_available() {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let gguf = dir.path().join("tiny-q8.gguf");
    write_gguf(&gguf, &random_hf_weights(3, false), GgmlDType::Q8_0, "llama", None);
    assert!(matches!(LlamaModel::from_gguf(&gguf, WeightMode::Bf16, &Device::Cpu), Err(LlmError::Unsupported(_))));
}

#[test]
fn last_position_forward_equals_the_last_row_in_every_weight_mode() {
    let dir = tempfile::tempdir().unwrap();
    let weights = random_hf_weights(9, false);
    let gguf = dir.path().join("tiny-q8.gguf");
    write_gguf(&gguf, &weights, GgmlDType::Q8_0, "llama", None);
    let tokens = ids(26);
    // F32 and Bf16 (AMX tiles, where the host has them) run the joined [q|k|v] / [gate|up]
    // products, the other modes one product per part.
    for mode in weight_modes_here() {
        let model = LlamaModel::from_gguf(&gguf, mode, &Device::Cpu).unwrap();
        let full = run(&model, &tokens);
        let mut cache = model.new_cache();
        let last = model.forward_last_hidden(&model.embed_ids(&tokens).unwrap(), 0, &mut cache).unwrap();
        assert_eq!(last.dims(), &[1, 1, HIDDEN]);
        assert!(max_abs_diff(&full.narrow(1, 25, 1).unwrap(), &last) <= 1e-5, "{mode:?}");
        // The cache still holds every position: continuing from it matches the full run.
        assert_eq!(cache.len(), 26);
        let longer: Vec<u32> = tokens.iter().copied().chain([3, 4]).collect();
        let next = model.forward_hidden(&model.embed_ids(&[3, 4]).unwrap(), 26, &mut cache).unwrap();
        assert!(max_abs_diff(&run(&model, &longer).narrow(1, 26, 2).unwrap(), &next) <= 1e-4, "{mode:?}");
        // From a cached prefix, and for a one-position suffix.
        let prefix = PrefixCache::new(&model, &tokens[..20]).unwrap();
        let (h, _) = prefix.forward_suffix_last(&model, &model.embed_ids(&tokens[20..]).unwrap()).unwrap();
        assert!(max_abs_diff(&full.narrow(1, 25, 1).unwrap(), &h) <= 1e-4, "{mode:?}");
        let prefix = PrefixCache::new(&model, &tokens[..25]).unwrap();
        let (h, _) = prefix.forward_suffix_last(&model, &model.embed_ids(&tokens[25..]).unwrap()).unwrap();
        assert!(max_abs_diff(&full.narrow(1, 25, 1).unwrap(), &h) <= 1e-4, "{mode:?}");
    }
}

#[test]
fn weight_modes_stay_close_to_f32() {
    let dir = tempfile::tempdir().unwrap();
    let weights = random_hf_weights(5, false);
    let gguf = dir.path().join("tiny-q8.gguf");
    write_gguf(&gguf, &weights, GgmlDType::Q8_0, "llama", None);
    let dev = Device::Cpu;
    let tokens = ids(17);
    let f32_h = run(&LlamaModel::from_gguf(&gguf, WeightMode::F32, &dev).unwrap(), &tokens);
    for mode in weight_modes_here().into_iter().filter(|&m| m != WeightMode::F32) {
        let model = LlamaModel::from_gguf(&gguf, mode, &dev).unwrap();
        let h = run(&model, &tokens);
        let cos = min_cosine(&f32_h, &h);
        assert!(cos > 0.995, "{mode:?}: min cosine {cos}");
        assert!(max_abs_diff(&f32_h, &h) > 0.0 || mode == WeightMode::F16);
    }
    // safetensors has nothing quantized to keep.
    let (st, cfg) = write_hf(dir.path(), &weights);
    assert!(matches!(
        LlamaModel::from_safetensors(&[st], &cfg, WeightMode::Quantized, &dev),
        Err(LlmError::UnsupportedWeightMode { .. })
    ));
}

#[test]
fn bad_files_give_typed_errors() {
    let dir = tempfile::tempdir().unwrap();
    let dev = Device::Cpu;
    let weights = random_hf_weights(9, false);

    let missing = dir.path().join("absent.gguf");
    assert!(matches!(LlamaModel::from_gguf(&missing, WeightMode::F32, &dev), Err(LlmError::Open { .. })));

    let good = dir.path().join("good.gguf");
    write_gguf(&good, &weights, GgmlDType::F32, "llama", None);
    let bytes = std::fs::read(&good).unwrap();
    // Cut inside the magic, the metadata, the tensor table and the tensor data.
    for cut in [0, 3, 40, 300, bytes.len() / 2, bytes.len() - 1] {
        let truncated = dir.path().join(format!("cut-{cut}.gguf"));
        std::fs::write(&truncated, &bytes[..cut]).unwrap();
        let err = LlamaModel::from_gguf(&truncated, WeightMode::F32, &dev).unwrap_err();
        assert!(matches!(err, LlmError::InvalidGguf { .. } | LlmError::Truncated { .. }), "cut at {cut}: {err}");
    }
    let half = dir.path().join("cut-half.gguf");
    std::fs::write(&half, &bytes[..bytes.len() / 2]).unwrap();
    let err = LlamaModel::from_gguf(&half, WeightMode::F32, &dev).unwrap_err();
    assert!(matches!(err, LlmError::Truncated { .. }), "{err}");

    let wrong_arch = dir.path().join("gpt2.gguf");
    write_gguf(&wrong_arch, &weights, GgmlDType::F32, "gpt2", None);
    assert!(matches!(
        LlamaModel::from_gguf(&wrong_arch, WeightMode::F32, &dev),
        Err(LlmError::WrongArchitecture { found }) if found == "gpt2"
    ));

    let holey = dir.path().join("holey.gguf");
    write_gguf(&holey, &weights, GgmlDType::F32, "llama", Some(TensorName::Up(1)));
    let err = LlamaModel::from_gguf(&holey, WeightMode::F32, &dev).unwrap_err();
    assert!(matches!(&err, LlmError::MissingTensor { name } if name == "blk.1.ffn_up.weight"), "{err}");

    // safetensors: a missing tensor is named with its HF name; a truncated file is an error.
    let mut partial = weights.clone();
    partial.remove(&TensorName::V(0).hf());
    let st_dir = tempfile::tempdir().unwrap();
    let (st, cfg) = write_hf(st_dir.path(), &partial);
    let err = LlamaModel::from_safetensors(std::slice::from_ref(&st), &cfg, WeightMode::F32, &dev).unwrap_err();
    assert!(
        matches!(&err, LlmError::MissingTensor { name } if name == "model.layers.0.self_attn.v_proj.weight"),
        "{err}"
    );
    let st_bytes = std::fs::read(&st).unwrap();
    std::fs::write(&st, &st_bytes[..st_bytes.len() / 3]).unwrap();
    assert!(matches!(
        LlamaModel::from_safetensors(&[st], &cfg, WeightMode::F32, &dev),
        Err(LlmError::InvalidSafetensors { .. })
    ));

    // A wrong shape is reported with the tensor name.
    let mut reshaped = weights.clone();
    reshaped.insert(TensorName::Gate(0).hf(), Tensor::zeros((FFN + 1, HIDDEN), DType::F32, &dev).unwrap());
    let (st, cfg) = write_hf(st_dir.path(), &reshaped);
    assert!(matches!(
        LlamaModel::from_safetensors(&[st], &cfg, WeightMode::F32, &dev),
        Err(LlmError::TensorShape { name, .. }) if name == "model.layers.0.mlp.gate_proj.weight"
    ));
}
