//! One batch-1 GameFormer forward pass: `cpu_default` and `paper` configs, with and without an
//! instruction feature, on 1 and 2 threads. Prints one table (p50/p99 over the timed runs).
//!
//! `cargo bench -p asyncdriver-model --bench gameformer [-- --runs N]`
//!
//! candle's CPU matmul sizes its rayon pool from `RAYON_NUM_THREADS` once per process, so the
//! parent re-runs this binary once per thread count and collects the children's lines.

use std::process::Command;
use std::time::Instant;

use asyncdriver_model::gameformer::{GameFormer, GameFormerConfig, SceneInputs};
use asyncdriver_protocol::SceneFrame;
use asyncdriver_protocol::dims::*;
use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};

const CHILD_FLAG: &str = "--child";
const DEFAULT_RUNS: usize = 50;
const WARMUP_RUNS: usize = 5;

/// A full scene: 20 moving neighbours, 40 lanes, 5 crosswalks, 10 route lanes (the worst case
/// for the masks does not matter: every token is computed either way).
fn scene() -> Box<SceneFrame> {
    let mut f = SceneFrame::boxed_zeroed();
    let dt = STEP_S as f32;
    for (i, row) in f.ego_agent_past.iter_mut().enumerate() {
        row[ego::X] = 8.0 * (i as f32 - 20.0) * dt;
        row[ego::VX] = 8.0;
    }
    for a in 0..MAX_NEIGHBORS {
        for (i, row) in f.neighbor_agents_past[a].iter_mut().enumerate() {
            row[neighbor::X] = 5.0 * a as f32 - 30.0 + 6.0 * (i as f32 - 20.0) * dt;
            row[neighbor::Y] = if a % 2 == 0 { 3.5 } else { -3.5 };
            row[neighbor::VX] = 6.0;
            row[neighbor::LENGTH] = 4.6;
            row[neighbor::WIDTH] = 1.9;
            row[neighbor::IS_VEHICLE] = 1.0;
        }
    }
    for l in 0..MAX_LANES {
        for (p, pt) in f.map_lanes[l].iter_mut().enumerate() {
            pt[lane::X] = -30.0 + 1.5 * p as f32 + 0.01;
            pt[lane::Y] = 3.5 * (l as f32 - 20.0);
            pt[lane::LIGHT_UNKNOWN] = 1.0;
        }
    }
    for c in 0..MAX_CROSSWALKS {
        for (p, pt) in f.map_crosswalks[c].iter_mut().enumerate() {
            let a = p as f32 / CROSSWALK_POINTS as f32 * std::f32::consts::TAU;
            pt[polyline::X] = 20.0 * (c as f32 + 1.0) + 2.0 * a.cos();
            pt[polyline::Y] = 6.0 * a.sin();
        }
    }
    for r in 0..MAX_ROUTE_LANES {
        for (p, pt) in f.route_lanes[r].iter_mut().enumerate() {
            pt[polyline::X] = 0.5 + 1.5 * p as f32 + 75.0 * r as f32;
        }
    }
    f.neighbor_count = MAX_NEIGHBORS as u32;
    f.lane_count = MAX_LANES as u32;
    f.crosswalk_count = MAX_CROSSWALKS as u32;
    f.route_lane_count = MAX_ROUTE_LANES as u32;
    f
}

fn percentile(sorted: &[f64], q: f64) -> f64 {
    let i = ((sorted.len() as f64 - 1.0) * q).round() as usize;
    sorted[i.min(sorted.len() - 1)]
}

/// Times one configuration; returns (p50, p99, mean) in ms.
fn time_config(cfg: &GameFormerConfig, with_feature: bool, runs: usize) -> candle_core::Result<(f64, f64, f64)> {
    let dev = Device::Cpu;
    let vm = VarMap::new();
    // Load the weights as plain tensors, as the daemon does from safetensors: the fused
    // inference kernels then run (a VarMap-backed model takes the differentiable paths).
    let _ = GameFormer::load(VarBuilder::from_varmap(&vm, DType::F32, &dev), cfg)?;
    let tensors = vm
        .data()
        .lock()
        .map_err(|_| candle_core::Error::Msg("poisoned VarMap".into()))?
        .iter()
        .map(|(k, v)| (k.clone(), v.as_tensor().detach()))
        .collect();
    let model = GameFormer::load(VarBuilder::from_tensors(tensors, DType::F32, &dev), cfg)?;
    let frame = scene();
    let feature = Tensor::randn(0f32, 1.0, (1, 1, cfg.feature_dim), &dev)?;
    let feature = with_feature.then_some(&feature);
    let mut times = Vec::with_capacity(runs);
    for i in 0..WARMUP_RUNS + runs {
        let start = Instant::now();
        let inputs = SceneInputs::from_frame(&frame, &dev)?;
        let out = model.forward_t(&inputs, feature, false)?;
        // Reading the plan back is part of a tick.
        let _plan: Vec<Vec<f32>> = out.plan.squeeze(0)?.to_vec2()?;
        if i >= WARMUP_RUNS {
            times.push(start.elapsed().as_secs_f64() * 1e3);
        }
    }
    times.sort_by(f64::total_cmp);
    let mean = times.iter().sum::<f64>() / times.len() as f64;
    Ok((percentile(&times, 0.5), percentile(&times, 0.99), mean))
}

fn configs() -> [(&'static str, GameFormerConfig); 2] {
    [("cpu_default", GameFormerConfig::cpu_default()), ("paper", GameFormerConfig::paper())]
}

fn parameter_count(cfg: &GameFormerConfig) -> candle_core::Result<usize> {
    let vm = VarMap::new();
    let _ = GameFormer::load(VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu), cfg)?;
    Ok(vm.all_vars().iter().map(|v| v.elem_count()).sum())
}

fn child(runs: usize) -> candle_core::Result<()> {
    let threads = std::env::var("RAYON_NUM_THREADS").unwrap_or_else(|_| "?".into());
    for (name, cfg) in configs() {
        for with_feature in [false, true] {
            let (p50, p99, mean) = time_config(&cfg, with_feature, runs)?;
            println!(
                "| {name} | {} | {threads} | {p50:.2} | {p99:.2} | {mean:.2} |",
                if with_feature { "yes" } else { "no" }
            );
        }
    }
    Ok(())
}

/// The machine's CPU, cores and kernel-selecting flags, for the table's header.
fn cpu_model() -> String {
    asyncdriver_hostinfo::Host::detect().describe()
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().collect();
    let runs = args
        .iter()
        .position(|a| a == "--runs")
        .and_then(|i| args.get(i + 1))
        .and_then(|v| v.parse().ok())
        .unwrap_or(DEFAULT_RUNS);
    if args.iter().any(|a| a == CHILD_FLAG) {
        return Ok(child(runs)?);
    }
    println!("GameFormer forward pass, batch 1, release, CPU f32");
    println!(
        "cpu: {} ({} logical cores visible), candle 0.11.1, runs {runs} after {WARMUP_RUNS} warm-up; \
         a run = SceneFrame → tensors → forward → plan read back",
        cpu_model(),
        std::thread::available_parallelism().map(|n| n.get()).unwrap_or(0)
    );
    for (name, cfg) in configs() {
        println!(
            "{name}: d {} heads {} ffn {} enc layers {} interaction levels {} modes {} neighbours {} params {}",
            cfg.d_model,
            cfg.heads,
            cfg.ffn_dim,
            cfg.encoder_layers,
            cfg.decoder_levels,
            cfg.modes,
            cfg.predicted_neighbors,
            parameter_count(&cfg)?
        );
    }
    println!();
    println!("| config | feature | threads | p50 ms | p99 ms | mean ms |");
    println!("|---|---|---|---|---|---|");
    let exe = std::env::current_exe()?;
    for threads in [1, 2] {
        let out = Command::new(&exe)
            .args([CHILD_FLAG, "--runs", &runs.to_string()])
            .env("RAYON_NUM_THREADS", threads.to_string())
            .output()?;
        if !out.status.success() {
            return Err(format!("child ({threads} threads) failed: {}", String::from_utf8_lossy(&out.stderr)).into());
        }
        print!("{}", String::from_utf8_lossy(&out.stdout));
    }
    Ok(())
}
