//! Feature pipeline cost beside llama.cpp. Prints ONE table with hardware and knobs:
//!
//! (a) cold prefill of the whole prompt from an empty KV cache, (b) warm refresh: the cached
//! prefix reused and only the varying suffix (map tokens + instruction + task + read-out)
//! computed, each at 1 and 2 threads, ours (f32 weights, bf16 on AMX tiles or with AVX512-BF16
//! where the CPU has either, and the GGUF's own Q4_1 blocks through candle's quantized matmul) and llama.cpp (via
//! `scripts/bench/llama_cpp_prefill.py`, its own prefix reuse) on the same model with the same
//! token ids and thread count: on the Q4_1 GGUF and on its F32, F16, BF16 and Q8_0 conversions
//! (`scripts/bench/convert_gguf.py` writes them beside the model; a missing one is reported and
//! its column left empty), each format through llama.cpp's own kernels for it. The ratios put
//! each of our modes against llama.cpp's fastest format on the row, and our quantized mode
//! against llama.cpp's Q4_1. Both produce the last position's output only (llama.cpp's last
//! layer keeps just the output rows, ours is `forward_last_hidden`). The llama.cpp worker stays
//! running and ours and theirs alternate run by run, so all see the same machine state (this VM's
//! speed drifts by tens of percent within minutes). (c) the full `FeaturePipeline::compute` (validate, tokenize,
//! scene encoder, splice, LLM suffix, adapters, heads) for several `map_tokens` at 1 thread on a
//! full scene, and with the default `map_tokens` on sparser scenes, in each of our weight modes.
//!
//! In (a) and (b) map tokens are stood in for by text tokens so that llama.cpp can run the same
//! sequence; the transformer's cost does not depend on where an input embedding came from.
//!
//! `cargo bench -p asyncdriver-model --bench feature` (needs the model: `scripts/fetch-model.sh`,
//! and `python3` with `llama-cpp-python` for the baseline; `ASYNCDRIVER_PYTHON` picks the
//! interpreter; `PYTHONPATH` reaches a llama-cpp-python built elsewhere). Each thread count runs
//! in a child process: candle reads `RAYON_NUM_THREADS` and rayon sizes its pool once per process.

mod common;
use std::io::{BufRead, BufReader, Write};
use std::path::Path;
use std::process::{Child, ChildStdin, ChildStdout, Command, Stdio};
use std::time::{Duration, Instant};

use asyncdriver_model::llm::model_path::default_model_path;
use asyncdriver_model::llm::{LlamaModel, LlmTokenizer, PrefixCache, WeightMode};
use asyncdriver_model::multimodal::prompt::PromptBuilder;
use asyncdriver_model::multimodal::synthetic::synthetic_frame;
use asyncdriver_model::multimodal::{FeatureConfig, FeaturePipeline, WeightModeSetting};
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

/// One measured row: label, threads, computed tokens / prompt tokens, ours per weight mode (absent
/// where the host lacks the mode), llama.cpp per GGUF format (absent where it did not run) (ms).
struct Row {
    case: String,
    threads: usize,
    tokens: String,
    ours: Vec<Option<Vec<f64>>>,
    theirs: Vec<Option<Vec<f64>>>,
}

/// Our weight modes in the table's column order, with the name `ASYNCDRIVER_BENCH_MODES` uses;
/// Bf16 runs only where AMX tiles or AVX512-BF16 exist.
const MODES: [(WeightMode, &str, &str); 3] = [
    (WeightMode::F32, "f32", "f32"),
    (WeightMode::Bf16, "bf16", "bf16"),
    (WeightMode::Quantized, "Q4_1 quantized", "quantized"),
];

/// llama.cpp's GGUF formats in the table's column order: the model as fetched, then the
/// conversions of `scripts/bench/convert_gguf.py`. `ASYNCDRIVER_BENCH_LLAMA_FORMATS` (comma-
/// separated) keeps some.
const LLAMA_FORMATS: [&str; 5] = ["Q4_1", "F32", "F16", "BF16", "Q8_0"];

/// Modes the host can run; `ASYNCDRIVER_BENCH_MODES=f32` (or `bf16`, `quantized`, comma-separated)
/// keeps some.
fn mode_runs_here(mode: WeightMode) -> bool {
    let name = MODES.iter().find(|m| m.0 == mode).map_or("?", |m| m.2);
    let wanted =
        std::env::var("ASYNCDRIVER_BENCH_MODES").map_or(true, |list| list.split(',').any(|m| m.trim() == name));
    wanted && (mode != WeightMode::Bf16 || asyncdriver_model::llm::amx::bf16_available())
}

/// The GGUF llama.cpp runs for `format`: the model itself for its own format, else the
/// conversion beside it (`<stem>.<FORMAT>.gguf`, as `convert_gguf.py` names it).
fn llama_model_for(model: &Path, format: &str) -> Option<std::path::PathBuf> {
    let wanted = std::env::var("ASYNCDRIVER_BENCH_LLAMA_FORMATS")
        .map_or(true, |list| list.split(',').any(|f| f.trim().eq_ignore_ascii_case(format)));
    if !wanted {
        return None;
    }
    let name = model.file_name()?.to_str()?;
    if name.to_ascii_uppercase().ends_with(&format!(".{format}.GGUF")) {
        return Some(model.to_path_buf());
    }
    let stem = name.strip_suffix(".gguf")?;
    let stem = LLAMA_FORMATS.iter().find_map(|f| stem.strip_suffix(&format!(".{f}"))).unwrap_or(stem);
    let path = model.with_file_name(format!("{stem}.{format}.gguf"));
    if path.is_file() {
        Some(path)
    } else {
        eprintln!("llama.cpp {format}: {} not found (python3 scripts/bench/convert_gguf.py writes it)", path.display());
        None
    }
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
            // As the daemon sets it: candle's elementwise kernels stay on the calling thread
            // (their spinning helper threads would compete with the matmul threads).
            .env("CANDLE_NUM_THREADS", "1")
            .stderr(Stdio::inherit())
            .output()?;
        if !out.status.success() {
            return Err(format!("bench child with {threads} threads failed").into());
        }
        lines.extend(String::from_utf8(out.stdout)?.lines().map(str::to_string));
    }
    // Child lines: ROW \t case \t threads \t tokens \t ours ms,ms,... per mode, ";"-separated, "-" for
    // a mode not run \t llama.cpp ms,... per format, the same way;
    // LLAMA \t system info.
    let mut rows = Vec::new();
    let mut llama_info = None;
    for line in &lines {
        let f: Vec<&str> = line.split('\t').collect();
        match f.first() {
            Some(&"LLAMA") => {
                llama_info.get_or_insert_with(|| f.get(1).unwrap_or(&"").to_string());
            }
            Some(&"ROW") if f.len() >= 6 => {
                let parse = |x: &str| -> Result<Vec<f64>, BoxError> {
                    Ok(x.split(',').map(str::parse).collect::<Result<_, _>>()?)
                };
                let per_column = |field: &str| {
                    field.split(';').map(|m| if m == "-" { Ok(None) } else { parse(m).map(Some) }).collect::<Result<
                        Vec<_>,
                        BoxError,
                    >>(
                    )
                };
                let ours = per_column(f[4])?;
                let theirs = per_column(f[5])?;
                rows.push(Row { case: f[1].into(), threads: f[2].parse()?, tokens: f[3].into(), ours, theirs });
            }
            _ => {}
        }
    }

    let (cpu, cores) = common::cpu_and_cores();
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
        "ours: f32 = gemm kernels {}; bf16 = {}; Q4_1 quantized = candle's QMatMul on the GGUF's blocks",
        gemm_kernel(),
        asyncdriver_model::llm::amx::Bf16Kernel::detect()
            .map_or("no bf16 kernel on this host (not run)", asyncdriver_model::llm::amx::Bf16Kernel::describe)
    );
    println!("cpu flags: {}", asyncdriver_hostinfo::Host::detect().flag_table());
    match &llama_info {
        Some(info) => println!("llama.cpp build: {info}"),
        None => println!("llama.cpp: unavailable (see the messages above)"),
    }
    println!(
        "knobs: ours = Q4_1 dequantized to f32 (f32: f32 products; bf16: rounded to bf16, f32 sums) or kept \
         (quantized); llama.cpp = its kernels for each GGUF format, f16 KV; default config map_tokens = {}, threads = {}, weight_mode = {:?} (here: {:?}); \
         {WARMUPS} warm-up + {RUNS} runs, our modes and llama.cpp alternating run by run in (a)/(b), (c) round-robin; \
         p50 (p90); tokens = computed/prompt",
        cfg.map_tokens,
        cfg.threads,
        cfg.weight_mode,
        WeightMode::from(cfg.weight_mode)
    );
    let names: Vec<&str> = MODES.iter().map(|m| m.1).collect();
    println!(
        "| case | threads | tokens | {} | {} | llama.cpp fastest | {} | quantized / llama.cpp Q4_1 |",
        names.iter().map(|n| format!("ours {n} p50 (p90) ms")).collect::<Vec<_>>().join(" | "),
        LLAMA_FORMATS.iter().map(|f| format!("llama.cpp {f} p50 (p90) ms")).collect::<Vec<_>>().join(" | "),
        names.iter().map(|n| format!("{n} / fastest")).collect::<Vec<_>>().join(" | ")
    );
    println!(
        "|---|---|---|{}{}---|{}---|",
        "---|".repeat(names.len()),
        "---|".repeat(LLAMA_FORMATS.len()),
        "---|".repeat(names.len())
    );
    let cell = |o: &Option<Vec<f64>>| o.as_ref().map_or("—".into(), |o| format!("{:.1} ({:.1})", pct(o).0, pct(o).1));
    let p50 = |o: &Option<Vec<f64>>| o.as_ref().map(|o| pct(o).0);
    let ratio = |a: Option<f64>, b: Option<f64>| match (a, b) {
        (Some(a), Some(b)) => format!("{:.2}", a / b),
        _ => "—".into(),
    };
    for r in rows {
        let fastest = r
            .theirs
            .iter()
            .zip(LLAMA_FORMATS)
            .filter_map(|(t, f)| p50(t).map(|ms| (ms, f)))
            .min_by(|a, b| a.0.total_cmp(&b.0));
        let quantized = MODES.iter().position(|m| m.0 == WeightMode::Quantized).and_then(|i| p50(&r.ours[i]));
        println!(
            "| {} | {} | {} | {} | {} | {} | {} | {} |",
            r.case,
            r.threads,
            r.tokens,
            r.ours.iter().map(cell).collect::<Vec<_>>().join(" | "),
            r.theirs.iter().map(cell).collect::<Vec<_>>().join(" | "),
            fastest.map_or("—".into(), |(ms, f)| format!("{f} {ms:.1}")),
            r.ours.iter().map(|o| ratio(p50(o), fastest.map(|f| f.0))).collect::<Vec<_>>().join(" | "),
            ratio(quantized, r.theirs.first().and_then(p50)),
        );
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

/// Which f32 microkernels `gemm` picks on this CPU (it dispatches at run time).
fn gemm_kernel() -> &'static str {
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx512f") {
            return "AVX-512 (x86-v4)";
        }
        if std::arch::is_x86_feature_detected!("fma") {
            return "AVX2 + FMA";
        }
    }
    "scalar or non-x86"
}

/// The llama.cpp worker (`scripts/bench/llama_cpp_prefill.py`), kept running beside our runs.
struct LlamaCpp {
    child: Child,
    stdin: ChildStdin,
    stdout: BufReader<ChildStdout>,
}

impl LlamaCpp {
    /// Starts the worker and loads `model` with `threads` threads; returns it and its build info.
    fn start(model: &str, threads: usize, n_ctx: usize) -> Result<(Self, String), BoxError> {
        let python = std::env::var("ASYNCDRIVER_PYTHON").unwrap_or_else(|_| "python3".into());
        let script = concat!(env!("CARGO_MANIFEST_DIR"), "/../scripts/bench/llama_cpp_prefill.py");
        let mut child = Command::new(python)
            .arg(script)
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit())
            .spawn()?;
        let stdin = child.stdin.take().ok_or("no stdin")?;
        let stdout = BufReader::new(child.stdout.take().ok_or("no stdout")?);
        let mut worker = Self { child, stdin, stdout };
        let v = worker.ask(serde_json::json!({"op": "load", "model": model, "threads": threads, "n_ctx": n_ctx}))?;
        let info = v["system_info"].as_str().unwrap_or("unknown").to_string();
        let version = v["version"].as_str().unwrap_or("?");
        Ok((worker, format!("llama-cpp-python {version}; {info}")))
    }

    fn ask(&mut self, req: serde_json::Value) -> Result<serde_json::Value, BoxError> {
        writeln!(self.stdin, "{req}")?;
        self.stdin.flush()?;
        let mut line = String::new();
        if self.stdout.read_line(&mut line)? == 0 {
            return Err("the llama.cpp worker exited".into());
        }
        let v: serde_json::Value = serde_json::from_str(&line)?;
        if let Some(e) = v["error"].as_str() {
            return Err(e.to_string().into());
        }
        Ok(v)
    }

    /// Milliseconds of one timed request.
    fn time(&mut self, req: serde_json::Value) -> Result<f64, BoxError> {
        self.ask(req)?["ms"].as_f64().ok_or_else(|| "no time in the answer".into())
    }
}

impl Drop for LlamaCpp {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// Times (ms) of each of our runs, and of each llama.cpp worker's when it ran.
type Timings = (Vec<Vec<f64>>, Vec<Option<Vec<f64>>>);

/// One llama.cpp worker per GGUF format, `None` where its model is missing or it failed.
type Workers = Vec<Option<LlamaCpp>>;

/// A timed run of ours: milliseconds.
type OurRun<'a> = Box<dyn FnMut() -> Result<f64, BoxError> + 'a>;

/// Times each of `ours` and each worker that is there on `theirs`, alternating run by run; a
/// failing llama.cpp run drops that format's baseline for this row (reported) but keeps the rest.
fn alternate(
    workers: &mut Workers,
    ours: &mut [OurRun<'_>],
    theirs: impl Fn() -> serde_json::Value,
) -> Result<Timings, BoxError> {
    let mut a = vec![Vec::new(); ours.len()];
    let mut b: Vec<Option<Vec<f64>>> = workers.iter().map(|w| w.as_ref().map(|_| Vec::new())).collect();
    for i in 0..WARMUPS + RUNS {
        for (times, run) in a.iter_mut().zip(ours.iter_mut()) {
            let t = run()?;
            if i >= WARMUPS {
                times.push(t);
            }
        }
        for (worker, times) in workers.iter_mut().zip(b.iter_mut()) {
            let (Some(w), Some(list)) = (worker.as_mut(), times.as_mut()) else { continue };
            match w.time(theirs()) {
                Ok(t) if i >= WARMUPS => list.push(t),
                Ok(_) => {}
                Err(e) => {
                    eprintln!("llama.cpp run failed: {e}");
                    *times = None;
                }
            }
        }
    }
    Ok((a, b))
}

fn column(xs: &[Option<Vec<f64>>]) -> String {
    xs.iter().map(|o| o.as_ref().map_or_else(|| "-".to_string(), |o| join(o))).collect::<Vec<_>>().join(";")
}

/// `ours`: per entry of [`MODES`], the times of that mode or `None` where it did not run;
/// `theirs`: per entry of [`LLAMA_FORMATS`], the same.
fn row(label: &str, threads: usize, tokens: String, ours: &[Option<Vec<f64>>], theirs: &[Option<Vec<f64>>]) {
    println!("ROW\t{label}\t{threads}\t{tokens}\t{}\t{}", column(ours), column(theirs));
}

/// Spreads the times of the modes that ran back over [`MODES`] (`None` for the others).
fn per_mode(ran: &[WeightMode], mut times: Vec<Vec<f64>>) -> Vec<Option<Vec<f64>>> {
    MODES.iter().map(|(m, ..)| ran.iter().position(|r| r == m).map(|i| std::mem::take(&mut times[i]))).collect()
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
    let mut models = Vec::new();
    for (mode, ..) in MODES {
        if mode_runs_here(mode) {
            models.push((mode, LlamaModel::from_gguf(&path, mode, &dev)?));
        }
    }
    let ran: Vec<WeightMode> = models.iter().map(|(m, _)| *m).collect();

    llm_rows(&models, &ran, &prompt, &tok, &path, threads)?;
    if threads == 1 {
        pipeline_rows(&models, &ran, &tok, &path, &dev)?;
    }
    std::io::stdout().flush()?;
    Ok(())
}

/// Rows (a) and (b): the LLM alone on the default prompt and a 256-token prompt cold, then the
/// warm refresh after the cached prefix; llama.cpp beside each where its worker starts.
fn llm_rows(
    models: &[(WeightMode, LlamaModel)],
    ran: &[WeightMode],
    prompt: &PromptBuilder,
    tok: &LlmTokenizer,
    path: &Path,
    threads: usize,
) -> Result<(), BoxError> {
    let cfg = FeatureConfig::default();
    let p = prompt.prefix_ids().len();
    // (a)/(b) at the default map_tokens, and a 256-token cold prompt (the paper-sized budget).
    let default_ids = prompt_ids(prompt, tok, cfg.map_tokens)?;
    let base = default_ids.len() - cfg.map_tokens;
    let long_ids = prompt_ids(prompt, tok, 256usize.saturating_sub(base))?;
    let mut workers: Workers = LLAMA_FORMATS
        .iter()
        .map(|format| {
            let model = llama_model_for(path, format)?;
            match LlamaCpp::start(&model.display().to_string(), threads, 512) {
                Ok((w, info)) => {
                    println!("LLAMA\t{info}");
                    Some(w)
                }
                Err(e) => {
                    eprintln!("llama.cpp {format} baseline unavailable: {e}");
                    None
                }
            }
        })
        .collect();
    for (label, ids) in
        [("(a) cold prefill, default prompt", &default_ids), ("(a) cold prefill, 256 tokens", &long_ids)]
    {
        let mut ours: Vec<OurRun<'_>> = Vec::new();
        for (_, model) in models {
            let embeds = model.embed_ids(ids)?;
            ours.push(Box::new(move || {
                let mut cache = model.new_cache();
                let t = Instant::now();
                let h = model.forward_last_hidden(&embeds, 0, &mut cache)?;
                let _last: Vec<f32> = h.get(0)?.get(0)?.to_vec1()?;
                Ok(ms(t.elapsed()))
            }));
        }
        let (a, b) = alternate(&mut workers, &mut ours, || serde_json::json!({"op": "cold", "ids": ids}))?;
        row(label, threads, format!("{}/{}", ids.len(), ids.len()), &per_mode(ran, a), &b);
    }
    for worker in &mut workers {
        if let Some(w) = worker.as_mut()
            && let Err(e) = w.ask(serde_json::json!({"op": "prefix", "ids": &default_ids[..p]}))
        {
            eprintln!("llama.cpp prefix failed: {e}");
            *worker = None;
        }
    }
    let mut ours: Vec<OurRun<'_>> = Vec::new();
    for (_, model) in models {
        let prefix = PrefixCache::new(model, &default_ids[..p])?;
        let suffix_ids = &default_ids[p..];
        ours.push(Box::new(move || {
            let t = Instant::now();
            let suffix = model.embed_ids(suffix_ids)?;
            let (h, _) = prefix.forward_suffix_last(model, &suffix)?;
            let _last: Vec<f32> = h.get(0)?.get(0)?.to_vec1()?;
            Ok(ms(t.elapsed()))
        }));
    }
    let (a, b) = alternate(
        &mut workers,
        &mut ours,
        || serde_json::json!({"op": "warm", "prefix_len": p, "ids": &default_ids[p..]}),
    )?;
    drop(ours);
    row(
        &format!("(b) warm refresh (prefix {p} cached)"),
        threads,
        format!("{}/{}", default_ids.len() - p, default_ids.len()),
        &per_mode(ran, a),
        &b,
    );
    drop(workers);
    Ok(())
}

/// Rows (c), the whole pipeline (called with 1 thread only): the map-token sweep on a full scene
/// (236 valid tokens), then the default config on sparser scenes (the encoder's cost follows
/// the valid tokens; the LLM's follows map_tokens only), one pipeline per weight mode.
fn pipeline_rows(
    models: &[(WeightMode, LlamaModel)],
    ran: &[WeightMode],
    tok: &LlmTokenizer,
    path: &Path,
    dev: &Device,
) -> Result<(), BoxError> {
    let dense = (20, 40, 5);
    let runs = MAP_TOKEN_SWEEP
        .iter()
        .map(|&m| (m, dense))
        .chain(SPARSER_SCENES.iter().map(|&scene| (FeatureConfig::default().map_tokens, scene)));
    // All configurations are built first and then run round-robin, one compute each per
    // round, so that a drift of the machine's speed spreads over every row alike.
    struct Timed {
        pipe: FeaturePipeline,
        total: Vec<f64>,
        enc: Vec<f64>,
        llm: Vec<f64>,
    }
    struct Case {
        label: String,
        frame: Box<asyncdriver_protocol::SceneFrame>,
        modes: Vec<Timed>,
        tokens: Option<asyncdriver_model::multimodal::TokenCounts>,
    }
    let mut cases = Vec::new();
    for (map_tokens, (neighbors, lanes, crosswalks)) in runs {
        let mut modes = Vec::new();
        for (mode, model) in models {
            let weight_mode = match mode {
                WeightMode::Bf16 => WeightModeSetting::Bf16,
                WeightMode::Quantized => WeightModeSetting::Quantized,
                WeightMode::F16 => WeightModeSetting::F16,
                WeightMode::F32 => WeightModeSetting::F32,
            };
            let cfg = FeatureConfig { map_tokens, weight_mode, ..FeatureConfig::default() };
            let adapters = asyncdriver_model::multimodal::AdapterWeights::fresh(
                1,
                &cfg.map_encoder(),
                model.config().hidden_size,
                dev,
            )?;
            let pipe = FeaturePipeline::from_parts(cfg, model.clone(), tok.clone(), adapters, path)?;
            modes.push(Timed { pipe, total: Vec::new(), enc: Vec::new(), llm: Vec::new() });
        }
        cases.push(Case {
            label: format!("map_tokens {map_tokens}, {neighbors} agents, {lanes} lanes, {crosswalks} crosswalks"),
            frame: synthetic_frame(7, neighbors, lanes, crosswalks),
            modes,
            tokens: None,
        });
    }
    for i in 0..WARMUPS + RUNS {
        for c in &mut cases {
            for m in &mut c.modes {
                let out = m.pipe.compute(&c.frame, INSTRUCTION)?;
                if i >= WARMUPS {
                    m.total.push(ms(out.timings.total));
                    m.enc.push(ms(out.timings.scene_encode));
                    m.llm.push(ms(out.timings.prefill));
                }
                c.tokens = Some(out.tokens);
            }
        }
    }
    for c in &cases {
        let t = c.tokens.as_ref().ok_or("no run")?;
        let parts: Vec<String> = ran
            .iter()
            .zip(&c.modes)
            .map(|(mode, m)| {
                let name = MODES.iter().find(|x| x.0 == *mode).map_or("?", |x| x.1);
                format!("{name}: encoder {:.1}, LLM {:.1}", pct(&m.enc).0, pct(&m.llm).0)
            })
            .collect();
        let label = format!("(c) compute, {} [p50 ms {}]", c.label, parts.join("; "));
        let totals = c.modes.iter().map(|m| m.total.clone()).collect();
        let no_baseline = vec![None; LLAMA_FORMATS.len()];
        row(&label, 1, format!("{}/{}", t.per_refresh(), t.total()), &per_mode(ran, totals), &no_baseline);
    }
    Ok(())
}
