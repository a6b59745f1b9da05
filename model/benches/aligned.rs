//! The feature refresh of the aligned model (stage-A LoRA merged into the weights) beside the
//! base model's, same adapters, same scene, same instruction, one thread, alternating run by run
//! so both see the same machine state. Prints one table with the hardware and knobs.
//!
//! `cargo bench -p asyncdriver-model --bench aligned` (needs `scripts/fetch-model.sh`). The LoRA
//! and adapters of a stage-A run are taken from `ASYNCDRIVER_ALIGN_RUN` (a run directory with
//! `latest/`); without it the bench writes adapters with seeded non-zero factors (the merged
//! model's cost does not depend on the values).

mod common;
use asyncdriver_model::llm::GgufWeights;
use asyncdriver_model::llm::lora::{LoraConfig, LoraLlama};
use asyncdriver_model::llm::model_path::default_model_path;
use asyncdriver_model::multimodal::synthetic::synthetic_frame;
use asyncdriver_model::multimodal::{FeatureConfig, FeaturePipeline, WeightModeSetting};
use candle_core::{Device, Tensor};
use std::path::PathBuf;
use std::time::Instant;

const RUNS: usize = 15;
const INSTRUCTION: &str = "go straight in 20.01 meters. turn left in 12.3 meters. ";

type BoxError = Box<dyn std::error::Error>;

fn main() {
    if let Err(e) = run() {
        eprintln!("aligned bench failed: {e}");
        std::process::exit(1);
    }
}

/// `(lora, adapters)` files: a stage-A run's, or seeded ones written to `dir`.
fn checkpoint(
    model: &std::path::Path,
    dir: &std::path::Path,
    cfg: &FeatureConfig,
) -> Result<(PathBuf, PathBuf, String), BoxError> {
    if let Some(run) = std::env::var_os("ASYNCDRIVER_ALIGN_RUN") {
        let latest = PathBuf::from(run).join("latest");
        return Ok((
            latest.join("lora.safetensors"),
            latest.join("adapters.safetensors"),
            latest.display().to_string(),
        ));
    }
    let mut source = GgufWeights::open(model, &Device::Cpu)?;
    let config = source.llama_config()?;
    let lora = LoraLlama::from_source(&mut source, config, LoraConfig::default(), &Device::Cpu)?;
    for (i, v) in lora.trainable().iter().enumerate() {
        if i % 2 == 1 {
            v.set(&Tensor::randn(0f32, 0.02, v.dims(), &Device::Cpu)?)?;
        }
    }
    let (lora_path, adapters_path) = (dir.join("lora.safetensors"), dir.join("adapters.safetensors"));
    lora.save_adapters(&lora_path)?;
    FeaturePipeline::with_fresh_adapters(cfg.clone(), model, 1)?.save_adapters(&adapters_path)?;
    Ok((lora_path, adapters_path, "seeded factors (ASYNCDRIVER_ALIGN_RUN unset)".into()))
}

fn run() -> Result<(), BoxError> {
    let model = default_model_path();
    if !model.is_file() {
        return Err(format!("model {} not found: run scripts/fetch-model.sh", model.display()).into());
    }
    // SAFETY: before any thread exists.
    unsafe { std::env::set_var("RAYON_NUM_THREADS", "1") };
    let cfg = FeatureConfig { weight_mode: WeightModeSetting::F32, threads: 1, ..FeatureConfig::default() };
    let dir = std::env::temp_dir().join(format!("asyncdriver-aligned-bench-{}", std::process::id()));
    std::fs::create_dir_all(&dir)?;
    let (lora, adapters, origin) = checkpoint(&model, &dir, &cfg)?;
    let t = Instant::now();
    let base = FeaturePipeline::load(cfg.clone(), &model, &adapters)?;
    let base_load = t.elapsed().as_secs_f64();
    let t = Instant::now();
    let aligned = FeaturePipeline::load_aligned(cfg.clone(), &model, &adapters, &lora)?;
    let aligned_load = t.elapsed().as_secs_f64();
    let frame = synthetic_frame(3, 20, 40, 4);
    let (mut b, mut a) = (Vec::new(), Vec::new());
    for run in 0..=RUNS {
        let tb = base.compute(&frame, INSTRUCTION)?.timings.total.as_secs_f64() * 1e3;
        let ta = aligned.compute(&frame, INSTRUCTION)?.timings.total.as_secs_f64() * 1e3;
        // Run 0 warms both up.
        if run > 0 {
            b.push(tb);
            a.push(ta);
        }
    }
    std::fs::remove_dir_all(&dir).ok();
    let (cpu, cores) = common::cpu_and_cores();
    let p = |xs: &[f64], q: f64| {
        let mut v = xs.to_vec();
        v.sort_by(f64::total_cmp);
        v[((v.len() - 1) as f64 * q).round() as usize]
    };
    println!("# Aligned (LoRA merged) vs base feature refresh");
    println!(
        "hardware: {cpu}, {cores} logical cores; build: {}",
        if cfg!(debug_assertions) { "debug" } else { "release" }
    );
    println!(
        "knobs: {}; f32 weights, 1 thread, map_tokens {}, full synthetic scene (20 agents, 40 lanes, 4 crosswalks), \
         cached prefix, 1 warm-up + {RUNS} runs alternating; LoRA: {origin}",
        model.display(),
        cfg.map_tokens
    );
    println!("| model | load (s) | refresh p50 (ms) | p90 (ms) | p50 / base |");
    println!("|---|---|---|---|---|");
    println!("| base ({}) | {base_load:.2} | {:.1} | {:.1} | 1.00 |", base.fingerprint().name, p(&b, 0.5), p(&b, 0.9));
    println!(
        "| aligned ({}) | {aligned_load:.2} | {:.1} | {:.1} | {:.2} |",
        aligned.fingerprint().name,
        p(&a, 0.5),
        p(&a, 0.9),
        p(&a, 0.5) / p(&b, 0.5)
    );
    Ok(())
}
