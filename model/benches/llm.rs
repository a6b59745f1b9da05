//! LLM prefill cost: cold prefill of a 256-token prompt and a warm refresh (prefix reused, the last
//! 40 tokens varying), per weight mode and thread count. Prints one table with hardware and knobs.
//!
//! `cargo bench -p asyncdriver-model --bench llm` (needs the model: `scripts/fetch-model.sh`).
//! Each thread count runs in a child process because candle and rayon read `RAYON_NUM_THREADS`
//! once per process.

mod common;
use std::process::Command;
use std::time::{Duration, Instant};

use asyncdriver_model::llm::model_path::default_model_path;
use asyncdriver_model::llm::{LlamaModel, LlmTokenizer, PrefixCache, WeightMode};
use candle_core::Device;

/// Prompt length of the cold prefill.
const PROMPT_TOKENS: usize = 256;
/// Tokens after the cached prefix that change between refreshes.
const VARYING_TOKENS: usize = 40;
const THREAD_COUNTS: [usize; 2] = [1, 2];
const CHILD_FLAG: &str = "--llm-bench-child";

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
    println!("# LLM prefill bench");
    println!(
        "hardware: {cpu}, {cores} logical cores; build: {}",
        if cfg!(debug_assertions) { "debug" } else { "release" }
    );
    println!("model: {}", model.display());
    println!(
        "knobs: cold = {PROMPT_TOKENS}-token prompt from empty cache; warm = prefix of {} tokens cached, \
         {VARYING_TOKENS} new tokens; median of runs (F32: 1 warm-up + 5, Quantized: 2)",
        PROMPT_TOKENS - VARYING_TOKENS
    );
    println!(
        "| mode | threads | cold prefill {PROMPT_TOKENS} tok (ms) | warm refresh {VARYING_TOKENS} tok (ms) | load (ms) |"
    );
    println!("|---|---|---|---|---|");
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

/// A deterministic prompt of exactly `PROMPT_TOKENS` tokens: ChatML text repeated and cut.
fn prompt_ids(tok: &LlmTokenizer) -> Result<Vec<u32>, Box<dyn std::error::Error>> {
    let text = "<|im_start|>system\nYou are the driver of an autonomous car. You receive the ego state, \
                the surrounding agents and the map, and the navigation instructions.<|im_end|>\n\
                <|im_start|>user\nEnvironment: a two-lane road, a cyclist 12.5 m ahead on the right, \
                traffic light green in 40 m.\nNavigation instructions: go straight in 35.2 meters. turn \
                left in 12.0 meters. ";
    let mut ids = Vec::new();
    while ids.len() < PROMPT_TOKENS {
        ids.extend(tok.encode(text)?);
    }
    ids.truncate(PROMPT_TOKENS);
    Ok(ids)
}

fn child(threads: usize) -> Result<(), Box<dyn std::error::Error>> {
    let path = default_model_path();
    let dev = Device::Cpu;
    let tok = LlmTokenizer::from_gguf_file(&path)?;
    let ids = prompt_ids(&tok)?;
    let split = PROMPT_TOKENS - VARYING_TOKENS;
    for (mode, warmups, runs) in [(WeightMode::F32, 1, 5), (WeightMode::Quantized, 0, 2)] {
        let t0 = Instant::now();
        let model = LlamaModel::from_gguf(&path, mode, &dev)?;
        let load = t0.elapsed();
        let embeds = model.embed_ids(&ids)?;
        let mut cold = Vec::new();
        for i in 0..warmups + runs {
            let mut cache = model.new_cache();
            let t = Instant::now();
            let h = model.forward_hidden(&embeds, 0, &mut cache)?;
            // Touch the last-token vector, which is what the daemon publishes.
            let _last: Vec<f32> = h.get(0)?.get(PROMPT_TOKENS - 1)?.to_vec1()?;
            if i >= warmups {
                cold.push(t.elapsed());
            }
        }
        let prefix = PrefixCache::new(&model, &ids[..split])?;
        let mut warm = Vec::new();
        for i in 0..warmups + runs {
            // Vary the suffix so nothing but the prefix can be reused.
            let mut suffix = ids[split..].to_vec();
            suffix[0] = suffix[0].wrapping_add(i as u32) % model.config().vocab_size as u32;
            let t = Instant::now();
            let suffix_embeds = model.embed_ids(&suffix)?;
            let (h, _) = prefix.forward_suffix(&model, &suffix_embeds)?;
            let _last: Vec<f32> = h.get(0)?.get(VARYING_TOKENS - 1)?.to_vec1()?;
            if i >= warmups {
                warm.push(t.elapsed());
            }
        }
        println!(
            "| {mode:?} | {threads} | {:.0} | {:.0} | {:.0} |",
            median(cold),
            median(warm),
            load.as_secs_f64() * 1e3
        );
    }
    Ok(())
}
