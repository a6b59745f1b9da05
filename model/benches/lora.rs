//! LoRA training-step cost on the real model: the training forward, forward + backward of a
//! next-token loss, and a whole SGD step over the adapters, beside the inference prefill of the
//! same tokens (the baseline), per thread count. Prints one table with hardware and knobs.
//!
//! `cargo bench -p asyncdriver-model --bench lora` (needs the model: `scripts/fetch-model.sh`).
//! Each thread count runs in a child process (candle and rayon read `RAYON_NUM_THREADS` once).

mod common;
use std::process::Command;
use std::time::{Duration, Instant};

use asyncdriver_model::llm::lora::{LoraConfig, LoraLlama};
use asyncdriver_model::llm::model_path::default_model_path;
use asyncdriver_model::llm::{GgufWeights, LlamaModel, WeightMode};
use candle_core::{Device, Tensor};

/// Tokens per training sample (a Planning-QA prompt with its answer is about this long).
const TOKENS: usize = 120;
/// Answer tokens at the end of a sample: the SGD step's loss covers only these (as Planning-QA's).
const ANSWER_TOKENS: usize = 40;
const THREAD_COUNTS: [usize; 2] = [1, 2];
const RUNS: usize = 3;
const CHILD_FLAG: &str = "--lora-bench-child";

fn main() {
    let args: Vec<String> = std::env::args().collect();
    if let Some(pos) = args.iter().position(|a| a == CHILD_FLAG) {
        let threads = args.get(pos + 1).and_then(|s| s.parse().ok()).unwrap_or(1);
        if let Err(e) = child(threads) {
            eprintln!("bench child failed: {e}");
            std::process::exit(1);
        }
        return;
    }
    let model = default_model_path();
    if !model.is_file() {
        eprintln!("model {} not found: run scripts/fetch-model.sh", model.display());
        std::process::exit(1);
    }
    let (cpu, cores) = common::cpu_and_cores();
    println!("# LoRA training-step bench");
    println!(
        "hardware: {cpu}, {cores} logical cores; build: {}",
        if cfg!(debug_assertions) { "debug" } else { "release" }
    );
    println!("model: {} (dequantized to f32)", model.display());
    let lora = LoraConfig::default();
    println!(
        "knobs: {TOKENS} tokens, batch 1, LoRA rank {} α {} on q k v o gate up down; SGD step = forward, next-token \
         loss on the last {ANSWER_TOKENS} positions, backward, update of A and B; median of {RUNS} runs after 1 warm-up",
        lora.rank, lora.alpha
    );
    println!(
        "| threads | inference prefill (ms, baseline) | training forward (ms) | forward + backward, loss on all positions (ms) | SGD step, answer loss (ms) | samples/s |"
    );
    println!("|---|---|---|---|---|---|");
    let exe = std::env::current_exe().expect("bench executable path");
    for threads in THREAD_COUNTS {
        let status = Command::new(&exe)
            .args([CHILD_FLAG, &threads.to_string()])
            .env("RAYON_NUM_THREADS", threads.to_string())
            .status()
            .expect("spawn bench child");
        if !status.success() {
            eprintln!("bench child with {threads} threads failed");
            std::process::exit(1);
        }
    }
}

fn median(mut xs: Vec<Duration>) -> f64 {
    xs.sort();
    xs[xs.len() / 2].as_secs_f64() * 1e3
}

fn time<T>(mut f: impl FnMut() -> anyhow::Result<T>) -> anyhow::Result<f64> {
    f()?;
    let mut runs = Vec::with_capacity(RUNS);
    for _ in 0..RUNS {
        let t = Instant::now();
        f()?;
        runs.push(t.elapsed());
    }
    Ok(median(runs))
}

fn child(threads: usize) -> anyhow::Result<()> {
    let device = Device::Cpu;
    let path = default_model_path();
    let mut source = GgufWeights::open(&path, &device)?;
    let config = source.llama_config()?;
    let model = LlamaModel::from_gguf(&path, WeightMode::F32, &device)?;
    let lora = LoraLlama::from_source(&mut source, config, LoraConfig::default(), &device)?;
    let ids: Vec<u32> = (0..TOKENS as u32).map(|i| 100 + (i * 37) % 5000).collect();
    let embeds = lora.embed_ids(&ids[..TOKENS - 1])?;
    let target = Tensor::new(&ids[1..], &device)?;
    let vars = lora.trainable();
    let prefill = time(|| {
        let e = model.embed_ids(&ids)?;
        Ok(model.forward_last_hidden(&e, 0, &mut model.new_cache())?)
    })?;
    let forward = time(|| Ok(lora.forward_hidden(&embeds)?))?;
    let loss_on = |positions: usize| -> anyhow::Result<Tensor> {
        let hidden = lora.forward_hidden(&embeds)?;
        let from = TOKENS - 1 - positions;
        let logits = lora.logits(&hidden.narrow(1, from, positions)?)?.squeeze(0)?;
        Ok(candle_nn::loss::cross_entropy(&logits, &target.narrow(0, from, positions)?)?)
    };
    let backward = time(|| Ok(loss_on(TOKENS - 1)?.backward()?))?;
    let step = time(|| {
        let grads = loss_on(ANSWER_TOKENS)?.backward()?;
        for v in &vars {
            if let Some(g) = grads.get(v.as_tensor()) {
                v.set(&(v.as_tensor() - (g * 1e-4)?)?)?;
            }
        }
        Ok(())
    })?;
    println!("| {threads} | {prefill:.0} | {forward:.0} | {backward:.0} | {step:.0} | {:.2} |", 1e3 / step);
    Ok(())
}
