//! Agreement with llama.cpp on the real SmolLM2 GGUF, from the committed golden files written by
//! `scripts/golden/make_goldens.py`. Needs the model (`scripts/fetch-model.sh`); see
//! `asyncdriver_model::llm::model_path::model_for_tests` for the policy when it is absent.
//!
//! Run with `--nocapture` to see the per-mode statistics.

use std::path::{Path, PathBuf};

use asyncdriver_model::llm::model_path::model_for_tests;
use asyncdriver_model::llm::{ChatMessage, LlamaModel, LlmTokenizer, PrefixCache, WeightMode, chatml};
use candle_core::{DType, Device, IndexOp, Tensor};
use serde::Deserialize;

/// Teacher-forced argmax must match llama.cpp at this fraction of positions or more.
const MIN_ARGMAX_AGREEMENT: f64 = 0.95;
/// Every position's hidden state must have at least this cosine with llama.cpp's.
const MIN_COSINE: f32 = 0.99;

#[derive(Deserialize)]
struct TokenGolden {
    cases: Vec<TokenCase>,
}

#[derive(Deserialize)]
struct TokenCase {
    text: String,
    ids: Vec<u32>,
}

#[derive(Deserialize)]
struct ForwardGolden {
    n_embd: usize,
    prompts: Vec<PromptGolden>,
}

#[derive(Deserialize)]
struct PromptGolden {
    name: String,
    text: String,
    ids: Vec<u32>,
    argmax: Vec<u32>,
    top2_margin: Vec<f32>,
    hidden_f16_b64: String,
}

fn golden_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("testdata").join("golden")
}

fn read_json<T: for<'de> Deserialize<'de>>(name: &str) -> T {
    let path = golden_dir().join(name);
    let text = std::fs::read_to_string(&path)
        .unwrap_or_else(|e| panic!("{}: {e} (run scripts/golden/make_goldens.py)", path.display()));
    serde_json::from_str(&text).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

fn model_or_skip() -> Option<PathBuf> {
    model_for_tests().unwrap_or_else(|e| panic!("{e}"))
}

/// Standard base64 (with padding) → bytes.
fn base64_decode(text: &str) -> Vec<u8> {
    let value = |c: u8| -> u32 {
        match c {
            b'A'..=b'Z' => u32::from(c - b'A'),
            b'a'..=b'z' => u32::from(c - b'a') + 26,
            b'0'..=b'9' => u32::from(c - b'0') + 52,
            b'+' => 62,
            b'/' => 63,
            _ => panic!("bad base64 byte {c}"),
        }
    };
    let bytes: Vec<u8> = text.bytes().filter(|&c| c != b'=').collect();
    let mut out = Vec::with_capacity(bytes.len() * 3 / 4);
    for chunk in bytes.chunks(4) {
        let mut acc = 0u32;
        for (i, &c) in chunk.iter().enumerate() {
            acc |= value(c) << (18 - 6 * i);
        }
        let n = chunk.len() * 6 / 8;
        out.extend_from_slice(&acc.to_be_bytes()[1..1 + n]);
    }
    out
}

/// llama.cpp's hidden states of a prompt as (t, d) f32.
fn golden_hidden(p: &PromptGolden, d: usize) -> Tensor {
    let raw = base64_decode(&p.hidden_f16_b64);
    Tensor::from_raw_buffer(&raw, DType::F16, &[p.ids.len(), d], &Device::Cpu).unwrap().to_dtype(DType::F32).unwrap()
}

/// Per-row cosine of two (t, d) tensors.
fn row_cosines(a: &Tensor, b: &Tensor) -> Vec<f32> {
    let dot = (a * b).unwrap().sum(1).unwrap();
    let na = a.sqr().unwrap().sum(1).unwrap().sqrt().unwrap();
    let nb = b.sqr().unwrap().sum(1).unwrap().sqrt().unwrap();
    (dot / (na * nb).unwrap()).unwrap().to_vec1().unwrap()
}

fn argmax_rows(logits: &Tensor) -> Vec<u32> {
    logits.argmax(1).unwrap().to_vec1().unwrap()
}

#[test]
fn tokenizer_matches_llama_cpp_on_all_golden_strings() {
    let Some(path) = model_or_skip() else { return };
    let tok = LlmTokenizer::from_gguf_file(&path).unwrap();
    let golden: TokenGolden = read_json("tokens.json");
    assert!(golden.cases.len() >= 500);
    let forward: ForwardGolden = read_json("forward.json");
    let mut mismatches = Vec::new();
    let all = golden.cases.iter().map(|c| (&c.text, &c.ids)).chain(forward.prompts.iter().map(|p| (&p.text, &p.ids)));
    let mut total = 0;
    for (text, ids) in all {
        total += 1;
        let ours = tok.encode(text).unwrap();
        if &ours != ids {
            mismatches.push(format!("{text:?}: ours {ours:?} llama.cpp {ids:?}"));
        }
        // Byte-level BPE is lossless.
        assert_eq!(&tok.decode(&ours, false).unwrap(), text);
    }
    eprintln!("tokenizer: {}/{total} strings match llama.cpp", total - mismatches.len());

    // The tokenizer.json path: our GGUF-built tokenizer saved as JSON and loaded back must agree.
    let dir = tempfile::tempdir().unwrap();
    let json = dir.path().join("tokenizer.json");
    std::fs::write(&json, tok.inner().to_string(false).unwrap()).unwrap();
    let from_json = LlmTokenizer::from_tokenizer_json(&json).unwrap();
    assert_eq!((from_json.bos_id(), from_json.eos_id()), (tok.bos_id(), tok.eos_id()));
    for case in &golden.cases {
        assert_eq!(from_json.encode(&case.text).unwrap(), case.ids, "{:?}", case.text);
    }
    assert!(
        mismatches.is_empty(),
        "{} of {total} differ:\n{}",
        mismatches.len(),
        mismatches[..mismatches.len().min(10)].join("\n")
    );
}

/// Compares one weight mode with llama.cpp over all golden prompts.
fn check_forward(mode: WeightMode) {
    let Some(path) = model_or_skip() else { return };
    let model = LlamaModel::from_gguf(&path, mode, &Device::Cpu).unwrap();
    let golden: ForwardGolden = read_json("forward.json");
    assert!(golden.prompts.len() >= 5);
    assert_eq!(golden.n_embd, model.config().hidden_size);

    let (mut agree, mut positions) = (0usize, 0usize);
    let (mut cos_min, mut cos_sum) = (f32::INFINITY, 0f64);
    let (mut head_agree, mut flips_on_close_calls) = (0usize, 0usize);
    for p in &golden.prompts {
        let mut cache = model.new_cache();
        let hidden = model.forward_hidden(&model.embed_ids(&p.ids).unwrap(), 0, &mut cache).unwrap().i(0).unwrap();
        let theirs = golden_hidden(p, golden.n_embd);
        let cos = row_cosines(&hidden, &theirs);
        let ours_argmax = argmax_rows(&model.logits(&hidden.unsqueeze(0).unwrap()).unwrap().i(0).unwrap());
        // Our LM head on llama.cpp's vectors must give llama.cpp's argmax: this is what shows the
        // golden vectors are the post-norm hidden states (the LM head's input).
        let head_on_theirs = argmax_rows(&model.logits(&theirs.unsqueeze(0).unwrap()).unwrap().i(0).unwrap());
        let mut prompt_agree = 0;
        for i in 0..p.ids.len() {
            if ours_argmax[i] == p.argmax[i] {
                prompt_agree += 1;
            } else if p.top2_margin[i] < 0.5 {
                flips_on_close_calls += 1;
            }
            head_agree += usize::from(head_on_theirs[i] == p.argmax[i]);
        }
        let pmin = cos.iter().copied().fold(f32::INFINITY, f32::min);
        eprintln!(
            "{mode:?} {:<16} {:>3} tok: argmax {prompt_agree}/{} cos min {pmin:.5} mean {:.5}",
            p.name,
            p.ids.len(),
            p.ids.len(),
            cos.iter().map(|&c| f64::from(c)).sum::<f64>() / cos.len() as f64,
        );
        agree += prompt_agree;
        positions += p.ids.len();
        cos_min = cos_min.min(pmin);
        cos_sum += cos.iter().map(|&c| f64::from(c)).sum::<f64>();
    }
    let agreement = agree as f64 / positions as f64;
    eprintln!(
        "{mode:?} total: argmax agreement {agree}/{positions} = {:.2}% ({flips_on_close_calls} of \
         the misses at top-2 margin < 0.5), cosine min {cos_min:.5} mean {:.5}, our head on \
         llama.cpp hidden: {head_agree}/{positions}",
        100.0 * agreement,
        cos_sum / positions as f64
    );
    assert!(agreement >= MIN_ARGMAX_AGREEMENT, "{mode:?}: agreement {agreement}");
    assert!(cos_min >= MIN_COSINE, "{mode:?}: min cosine {cos_min}");
    assert!(
        head_agree as f64 >= MIN_ARGMAX_AGREEMENT * positions as f64,
        "llama.cpp's vectors are not the LM head input: {head_agree}/{positions}"
    );
}

#[test]
fn forward_matches_llama_cpp_f32_weights() {
    check_forward(WeightMode::F32);
}

#[test]
fn forward_matches_llama_cpp_quantized_weights() {
    check_forward(WeightMode::Quantized);
}

/// bf16 (AMX tiles or AVX512-BF16): weights and activations rounded to bf16 at every projection, f32 sums. On a
/// host with neither, loading must fail with `Unsupported` (and nothing else is checked).
#[test]
fn forward_matches_llama_cpp_bf16_tile_weights() {
    if !asyncdriver_model::llm::amx::bf16_available() {
        let Some(path) = model_or_skip() else { return };
        let err = LlamaModel::from_gguf(&path, WeightMode::Bf16, &Device::Cpu).unwrap_err();
        assert!(matches!(err, asyncdriver_model::llm::LlmError::Unsupported(_)), "{err}");
        eprintln!("no bf16 kernel (AMX or AVX512-BF16) here: {err}");
        return;
    }
    check_forward(WeightMode::Bf16);
}

#[test]
fn prefix_reuse_matches_uncached_on_real_model() {
    let Some(path) = model_or_skip() else { return };
    let model = LlamaModel::from_gguf(&path, WeightMode::F32, &Device::Cpu).unwrap();
    let tok = LlmTokenizer::from_gguf_file(&path).unwrap();
    let system = ChatMessage::new("system", "You drive an autonomous car. Follow the navigation.");
    let prompt = |instruction: &str| chatml(&[system.clone(), ChatMessage::new("user", instruction)], true);
    let prefix_ids = tok.encode(&chatml(std::slice::from_ref(&system), false)).unwrap();
    let prefix = PrefixCache::new(&model, &prefix_ids).unwrap();
    for instruction in ["Turn left in 12.3 meters.", "Stop. A pedestrian is crossing."] {
        let ids = tok.encode(&prompt(instruction)).unwrap();
        assert!(prefix.serves(&ids), "prompt does not start with the prefix tokens");
        let (suffix_h, cache) = prefix.forward_prompt(&model, &ids).unwrap();
        assert_eq!(cache.len(), ids.len());
        let mut full_cache = model.new_cache();
        let full = model.forward_hidden(&model.embed_ids(&ids).unwrap(), 0, &mut full_cache).unwrap();
        let joined = Tensor::cat(&[prefix.hidden(), &suffix_h], 1).unwrap();
        let diff = (&full - &joined)
            .unwrap()
            .abs()
            .unwrap()
            .flatten_all()
            .unwrap()
            .max(0)
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        assert!(diff <= 1e-4, "{instruction}: max |Δ| {diff}");
        let last = |t: &Tensor| t.i((0, t.dim(1).unwrap() - 1)).unwrap();
        let cos = row_cosines(&last(&full).unsqueeze(0).unwrap(), &last(&joined).unsqueeze(0).unwrap());
        assert!(cos[0] > 0.999_999, "last token cosine {}", cos[0]);
    }
}

#[test]
fn greedy_chat_answer_names_paris() {
    let Some(path) = model_or_skip() else { return };
    let model = LlamaModel::from_gguf(&path, WeightMode::F32, &Device::Cpu).unwrap();
    let tok = LlmTokenizer::from_gguf_file(&path).unwrap();
    let prompt = chatml(&[ChatMessage::new("user", "What is the capital of France?")], true);
    let mut ids = tok.encode(&prompt).unwrap();
    let eos = tok.token_id("<|im_end|>").unwrap();
    let mut cache = model.new_cache();
    let mut next = ids.clone();
    let mut answer = Vec::new();
    for _ in 0..16 {
        let h = model.forward_hidden(&model.embed_ids(&next).unwrap(), cache.len(), &mut cache).unwrap();
        let logits = model.logits(&h).unwrap().i((0, h.dim(1).unwrap() - 1)).unwrap();
        let id = logits.argmax(0).unwrap().to_scalar::<u32>().unwrap();
        if id == eos {
            break;
        }
        answer.push(id);
        ids.push(id);
        next = vec![id];
    }
    let text = tok.decode(&answer, true).unwrap();
    assert!(text.contains("Paris"), "answer: {text:?}");
}

#[test]
fn truncated_real_gguf_is_a_clear_error() {
    let Some(path) = model_or_skip() else { return };
    let bytes = std::fs::read(&path).unwrap();
    let dir = tempfile::tempdir().unwrap();
    // Inside the metadata (tokenizer tables), then inside the tensor data.
    for (cut, want_truncated) in [(1 << 20, false), (bytes.len() / 2, true), (bytes.len() - 16, true)] {
        let file = dir.path().join("cut.gguf");
        std::fs::write(&file, &bytes[..cut]).unwrap();
        let err = LlamaModel::from_gguf(&file, WeightMode::F32, &Device::Cpu).unwrap_err();
        let message = err.to_string();
        assert!(message.contains("cut.gguf"), "{message}");
        if want_truncated {
            assert!(matches!(err, asyncdriver_model::llm::LlmError::Truncated { .. }), "{message}");
        } else {
            assert!(matches!(err, asyncdriver_model::llm::LlmError::InvalidGguf { .. }), "{message}");
        }
        assert!(LlmTokenizer::from_gguf_file(&file).is_ok() == want_truncated, "tokenizer at cut {cut}");
    }
}
