//! The LLM's fused element-wise ops beside candle's: attention's softmax over the score rows of
//! one prefill, and SwiGLU over one MLP's joined product. One thread, interleaved runs. Prints
//! one table (p50 / p90 µs).
//!
//! `RAYON_NUM_THREADS=1 cargo bench -p asyncdriver-model --bench elementwise [-- --runs N]`
//!
//! Shapes are SmolLM2-135M's: 9 heads, hidden 576, MLP width 1536.

use std::time::Instant;

use asyncdriver_model::llm::elementwise::{softmax_last_dim, swiglu};
use candle_core::{Device, Tensor};

const DEFAULT_RUNS: usize = 200;

fn pct(xs: &mut [f64]) -> (f64, f64) {
    xs.sort_by(f64::total_cmp);
    let at = |q: f64| xs[((xs.len() - 1) as f64 * q).round() as usize];
    (at(0.5), at(0.9))
}

/// p50 / p90 µs of `a` and `b`, run alternately `runs` times each after one warm-up.
fn time_pair(runs: usize, mut a: impl FnMut(), mut b: impl FnMut()) -> ((f64, f64), (f64, f64)) {
    a();
    b();
    let (mut ta, mut tb) = (Vec::with_capacity(runs), Vec::with_capacity(runs));
    for _ in 0..runs {
        let t = Instant::now();
        a();
        ta.push(t.elapsed().as_secs_f64() * 1e6);
        let t = Instant::now();
        b();
        tb.push(t.elapsed().as_secs_f64() * 1e6);
    }
    (pct(&mut ta), pct(&mut tb))
}

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let runs = args
        .iter()
        .position(|a| a == "--runs")
        .and_then(|i| args.get(i + 1))
        .and_then(|v| v.parse().ok())
        .unwrap_or(DEFAULT_RUNS);
    let host = asyncdriver_hostinfo::Host::detect();
    println!("# Fused element-wise ops");
    println!(
        "hardware: {}; RAYON_NUM_THREADS {}; {runs} runs each, alternating; release={}",
        host.describe(),
        std::env::var("RAYON_NUM_THREADS").unwrap_or_else(|_| "unset".into()),
        !cfg!(debug_assertions)
    );
    let dev = Device::Cpu;
    println!("| op | shape | candle p50 (p90) µs | ours p50 (p90) µs | ours / candle |");
    println!("|---|---|---|---|---|");
    for t in [106usize, 256] {
        // Scores of one layer's prefill: (1, heads, t, t), causal mask applied (−∞ above the
        // diagonal), as attention hands them to the softmax.
        let scores = Tensor::randn(0f32, 2.0, (1, 9, t, t), &dev)?;
        let mask: Vec<f32> = (0..t * t).map(|k| if k % t > k / t { f32::NEG_INFINITY } else { 0.0 }).collect();
        let scores = scores.broadcast_add(&Tensor::from_vec(mask, (t, t), &dev)?)?;
        let (c, o) = time_pair(
            runs,
            || drop(candle_nn::ops::softmax_last_dim(&scores).expect("candle softmax")),
            || drop(softmax_last_dim(&scores).expect("fused softmax")),
        );
        println!(
            "| softmax | (1, 9, {t}, {t}) | {:.1} ({:.1}) | {:.1} ({:.1}) | {:.2} |",
            c.0,
            c.1,
            o.0,
            o.1,
            o.0 / c.0
        );
    }
    for t in [106usize, 256] {
        let joined = Tensor::randn(0f32, 2.0, (1, t, 2 * 1536), &dev)?;
        let (c, o) = time_pair(
            runs,
            || {
                let gate = joined.narrow(2, 0, 1536).expect("gate");
                let up = joined.narrow(2, 1536, 1536).expect("up");
                drop((candle_nn::ops::silu(&gate).expect("silu") * up).expect("product"))
            },
            || drop(swiglu(&joined).expect("fused swiglu")),
        );
        println!(
            "| SwiGLU | (1, {t}, 2·1536) | {:.1} ({:.1}) | {:.1} ({:.1}) | {:.2} |",
            c.0,
            c.1,
            o.0,
            o.1,
            o.0 / c.0
        );
    }
    Ok(())
}
