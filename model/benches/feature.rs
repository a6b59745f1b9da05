//! Feature pipeline cost beside llama.cpp. Prints ONE table with hardware and knobs:
//!
//! (a) cold prefill of the whole prompt from an empty KV cache, (b) warm refresh: the cached
//! prefix reused and only the varying suffix (map tokens + instruction + task + read-out)
//! computed, each at 1 and 2 threads, ours (f32 weights) and llama.cpp (its Q4_1 kernels, via
//! `scripts/bench/llama_cpp_prefill.py`, its own prefix reuse) on the same GGUF with the same
//! token ids and thread count; (c) the full `FeaturePipeline::compute` (validate, tokenize,
//! scene encoder, splice, LLM suffix, adapters, heads) for several `map_tokens` at 1 thread on a
//! full scene, and with the default `map_tokens` on sparser scenes.
//!
//! In (a) and (b) map tokens are stood in for by text tokens so that llama.cpp can run the same
//! sequence; the transformer's cost does not depend on where an input embedding came from.
//!
//! `cargo bench -p asyncdriver-model --bench feature` (needs the model: `scripts/fetch-model.sh`,
//! and `python3` with `llama-cpp-python` for the baseline; `ASYNCDRIVER_PYTHON` picks the
//! interpreter). Each thread count runs in a child process: candle reads `RAYON_NUM_THREADS` and
//! rayon sizes its pool once per process.

use std::io::Write;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use asyncdriver_model::llm::model_path::default_model_path;
use asyncdriver_model::llm::{LlamaModel, LlmTokenizer, PrefixCache, WeightMode};
use asyncdriver_model::multimodal::prompt::PromptBuilder;
use asyncdriver_model::multimodal::synthetic::synthetic_frame;
use asyncdriver_model::multimodal::{FeatureConfig, FeaturePipeline};
use candle_core::Device;

const THREAD_COUNTS: [usize; 2] = [1, 2];
const MAP_TOKEN_SWEEP: [usize; 5] = [0, 16, 32, 64, 236];
/// (agents, lanes, crosswalks) of the sparser scenes timed with the default config; the valid
/// scene tokens are 1 + agents + 5·lanes + 3·crosswalks (96 and 42 here, 236 for the full one).
const SPARSER_SCENES: [(usize, usize, usize); 2] = [(10, 16, 2), (5, 6, 2)];
const CHILD_FLAG: &str = "--feature-bench-child";
const WARMUPS: usize = 1;
const RUNS: usize = 7;
/// The instruction of the benchmark prompt (a typical two-segment routing instruction).
const INSTRUCTION: &str = "go straight in 20.01 meters. turn left in 12.3 meters. ";
/// Filler text whose tokens stand in for map tokens in (a)/(b).
const FILLER: &str = "a cyclist ahead on the right, lane 2 merges in 35.5 m, light green; ";

type BoxError = Box<dyn std::error::Error>;

/// One measured row: label, threads, computed tokens / prompt tokens, ours, llama.cpp (ms).
struct Row {
    case: String,
    threads: usize,
    tokens: String,
    ours: Vec<f64>,
    theirs: Option<Vec<f64>>,
}

fn main() {
    if let Err(e) = run() {
        eprintln!("feature bench failed: {e}");
        std::process::exit(1);
    }
}

fn run() -> Result<(), BoxError> {
    let args: Vec<String> = std::env::args().collect();
    if let Some(pos) = args.iter().position(|a| a == CHILD_FLAG) {
        let threads = args.get(pos + 1).and_then(|s| s.parse().ok()).unwrap_or(1);
        return child(threads);
    }
    let model = default_model_path();
    if !model.is_file() {
        return Err(format!("model {} not found: run scripts/fetch-model.sh", model.display()).into());
    }
    let exe = std::env::current_exe()?;
    let mut lines = Vec::new();
    for threads in THREAD_COUNTS {
        let out = Command::new(&exe)
            .args([CHILD_FLAG, &threads.to_string()])
            .env("RAYON_NUM_THREADS", threads.to_string())
            .stderr(Stdio::inherit())
            .output()?;
        if !out.status.success() {
            return Err(format!("bench child with {threads} threads failed").into());
        }
        lines.extend(String::from_utf8(out.stdout)?.lines().map(str::to_string));
    }
    // Child lines: ROW \t case \t threads \t tokens \t ms,ms,... [\t IDS \t prefix_len \t id,id,...]
    let mut rows = Vec::new();
    for line in lines.iter().filter(|l| l.starts_with("ROW\t")) {
        let f: Vec<&str> = line.split('\t').collect();
        let threads: usize = f[2].parse()?;
        let ours: Vec<f64> = f[4].split(',').map(str::parse).collect::<Result<_, _>>()?;
        let theirs = if f.len() > 7 {
            let prefix_len: usize = f[6].parse()?;
            let ids: Vec<u32> = f[7].split(',').map(str::parse).collect::<Result<_, _>>()?;
            let cold = f[1].starts_with("(a)");
            match llama_cpp(&model.display().to_string(), threads, &ids, prefix_len) {
                Ok((c, w)) => Some(if cold { c } else { w }),
                Err(e) => {
                    eprintln!("llama.cpp baseline unavailable: {e}");
                    None
                }
            }
        } else {
            None
        };
        rows.push(Row { case: f[1].into(), threads, tokens: f[3].into(), ours, theirs });
    }

    let cpu = std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("model name"))
                .map(|l| l.split(':').nth(1).unwrap_or("").trim().to_string())
        })
        .unwrap_or_else(|| "unknown".into());
    let cores = std::thread::available_parallelism().map_or(0, |n| n.get());
    let load = std::fs::read_to_string("/proc/loadavg").unwrap_or_default();
    let cfg = FeatureConfig::default();
    println!("# Feature pipeline bench");
    println!(
        "hardware: {cpu}, {cores} logical cores; load average at end: {}; build: {}",
        load.split_whitespace().take(3).collect::<Vec<_>>().join(" "),
        if cfg!(debug_assertions) { "debug" } else { "release" }
    );
    println!("model: {}", model.display());
    println!(
        "knobs: ours = f32 weights (dequantized Q4_1), llama.cpp = Q4_1 kernels, f16 KV; default config map_tokens = {}, \
         threads = {}, weight_mode = {:?}; {WARMUPS} warm-up + {RUNS} runs, p50 (p90); tokens = computed/prompt",
        cfg.map_tokens, cfg.threads, cfg.weight_mode
    );
    println!("| case | threads | tokens | ours p50 (p90) ms | llama.cpp p50 (p90) ms | ours / llama.cpp |");
    println!("|---|---|---|---|---|---|");
    for r in rows {
        let (o50, o90) = pct(&r.ours);
        let (theirs, ratio) = match &r.theirs {
            Some(t) => {
                let (t50, t90) = pct(t);
                (format!("{t50:.1} ({t90:.1})"), format!("{:.2}", o50 / t50))
            }
            None => ("—".into(), "—".into()),
        };
        println!("| {} | {} | {} | {o50:.1} ({o90:.1}) | {theirs} | {ratio} |", r.case, r.threads, r.tokens);
    }
    Ok(())
}

/// (p50, p90) of milliseconds.
fn pct(xs: &[f64]) -> (f64, f64) {
    let mut v = xs.to_vec();
    v.sort_by(f64::total_cmp);
    let at = |q: f64| v[((v.len() - 1) as f64 * q).round() as usize];
    (at(0.5), at(0.9))
}

fn ms(d: Duration) -> f64 {
    d.as_secs_f64() * 1e3
}

fn join<T: ToString>(xs: &[T]) -> String {
    xs.iter().map(T::to_string).collect::<Vec<_>>().join(",")
}

/// Runs the llama.cpp script; returns (cold, warm) milliseconds.
fn llama_cpp(model: &str, threads: usize, ids: &[u32], prefix_len: usize) -> Result<(Vec<f64>, Vec<f64>), BoxError> {
    let python = std::env::var("ASYNCDRIVER_PYTHON").unwrap_or_else(|_| "python3".into());
    let script = concat!(env!("CARGO_MANIFEST_DIR"), "/../scripts/bench/llama_cpp_prefill.py");
    let mut child =
        Command::new(python).arg(script).stdin(Stdio::piped()).stdout(Stdio::piped()).stderr(Stdio::piped()).spawn()?;
    let req = serde_json::json!({
        "model": model, "threads": threads, "ids": ids, "prefix_len": prefix_len, "warmups": WARMUPS, "runs": RUNS,
    });
    child.stdin.take().ok_or("no stdin")?.write_all(req.to_string().as_bytes())?;
    let out = child.wait_with_output()?;
    if !out.status.success() {
        return Err(String::from_utf8_lossy(&out.stderr).into_owned().into());
    }
    let v: serde_json::Value = serde_json::from_slice(&out.stdout)?;
    let list = |k: &str| -> Result<Vec<f64>, BoxError> {
        Ok(v[k].as_array().ok_or("bad JSON")?.iter().filter_map(serde_json::Value::as_f64).collect())
    };
    Ok((list("cold_ms")?, list("warm_ms")?))
}

/// The benchmark prompt as ids: prefix, `map` filler tokens, the suffix for [`INSTRUCTION`].
fn prompt_ids(prompt: &PromptBuilder, tok: &LlmTokenizer, map: usize) -> Result<Vec<u32>, BoxError> {
    let mut filler = Vec::new();
    while filler.len() < map {
        filler.extend(tok.encode(FILLER)?);
    }
    filler.truncate(map);
    let mut ids = prompt.prefix_ids().to_vec();
    ids.extend(filler);
    ids.extend(prompt.suffix_ids(INSTRUCTION)?);
    Ok(ids)
}

fn child(threads: usize) -> Result<(), BoxError> {
    let path = default_model_path();
    let dev = Device::Cpu;
    let cfg = FeatureConfig::default();
    let tok = LlmTokenizer::from_gguf_file(&path)?;
    let prompt = PromptBuilder::new(tok.clone(), cfg.max_instruction_bytes)?;
    let model = LlamaModel::from_gguf(&path, WeightMode::F32, &dev)?;
    let p = prompt.prefix_ids().len();

    // (a)/(b) at the default map_tokens, and a 256-token cold prompt (the paper-sized budget).
    let default_ids = prompt_ids(&prompt, &tok, cfg.map_tokens)?;
    let base = default_ids.len() - cfg.map_tokens;
    let long_ids = prompt_ids(&prompt, &tok, 256usize.saturating_sub(base))?;
    for (label, ids) in
        [("(a) cold prefill, default prompt", &default_ids), ("(a) cold prefill, 256 tokens", &long_ids)]
    {
        let embeds = model.embed_ids(ids)?;
        let mut times = Vec::new();
        for i in 0..WARMUPS + RUNS {
            let mut cache = model.new_cache();
            let t = Instant::now();
            let h = model.forward_hidden(&embeds, 0, &mut cache)?;
            let _last: Vec<f32> = h.get(0)?.get(ids.len() - 1)?.to_vec1()?;
            if i >= WARMUPS {
                times.push(ms(t.elapsed()));
            }
        }
        println!("ROW\t{label}\t{threads}\t{}/{}\t{}\tIDS\t{p}\t{}", ids.len(), ids.len(), join(&times), join(ids));
    }
    let prefix = PrefixCache::new(&model, &default_ids[..p])?;
    let mut times = Vec::new();
    for i in 0..WARMUPS + RUNS {
        let t = Instant::now();
        let suffix = model.embed_ids(&default_ids[p..])?;
        let (h, _) = prefix.forward_suffix(&model, &suffix)?;
        let _last: Vec<f32> = h.get(0)?.get(default_ids.len() - p - 1)?.to_vec1()?;
        if i >= WARMUPS {
            times.push(ms(t.elapsed()));
        }
    }
    println!(
        "ROW\t(b) warm refresh (prefix {p} cached)\t{threads}\t{}/{}\t{}\tIDS\t{p}\t{}",
        default_ids.len() - p,
        default_ids.len(),
        join(&times),
        join(&default_ids)
    );

    // (c) the whole pipeline, 1 thread only: the map-token sweep on a full scene (236 valid
    // tokens), then the default config on sparser scenes (the encoder's cost follows the valid
    // tokens; the LLM's follows map_tokens only).
    if threads == 1 {
        let dense = (20, 40, 5);
        let runs = MAP_TOKEN_SWEEP
            .iter()
            .map(|&m| (m, dense))
            .chain(SPARSER_SCENES.iter().map(|&scene| (FeatureConfig::default().map_tokens, scene)));
        for (map_tokens, (neighbors, lanes, crosswalks)) in runs {
            let frame = synthetic_frame(7, neighbors, lanes, crosswalks);
            let scene = format!("{neighbors} agents, {lanes} lanes, {crosswalks} crosswalks");
            let cfg = FeatureConfig { map_tokens, ..FeatureConfig::default() };
            let adapters = asyncdriver_model::multimodal::AdapterWeights::fresh(
                1,
                &cfg.map_encoder(),
                model.config().hidden_size,
                &dev,
            )?;
            let pipe = FeaturePipeline::from_parts(cfg, model.clone(), tok.clone(), adapters, &path)?;
            let (mut total, mut enc, mut llm) = (Vec::new(), Vec::new(), Vec::new());
            let mut tokens = None;
            for i in 0..WARMUPS + RUNS {
                let out = pipe.compute(&frame, INSTRUCTION)?;
                if i >= WARMUPS {
                    total.push(ms(out.timings.total));
                    enc.push(ms(out.timings.scene_encode));
                    llm.push(ms(out.timings.prefill));
                }
                tokens = Some(out.tokens);
            }
            let t = tokens.ok_or("no run")?;
            println!(
                "ROW\t(c) compute, map_tokens {map_tokens}, {scene} [encoder p50 {:.1} ms, LLM p50 {:.1} ms]\t{threads}\t{}/{}\t{}",
                pct(&enc).0,
                pct(&llm).0,
                t.per_refresh(),
                t.total(),
                join(&total)
            );
        }
    }
    std::io::stdout().flush()?;
    Ok(())
}
