//! Bridge round trip vs in-process call, plus observation building.
//!
//! `cargo bench -p asyncdriver-sim --bench bridge` (release). Prints one table with the
//! hardware and knobs:
//! - observation: `ObservationBuilder::new` + `fill` per closed-loop step, over real runs;
//! - in-process: the trivial planner (`constant_velocity_plan`) called directly on a frame;
//! - bridge: `RemotePlanner::exchange` in lock-step with the trivial planner in a second process
//!   (`asyncdriver-frame-planner --planner constant-velocity`): stamp + publish the 85 KiB
//!   frame → planner copies, validates, plans, publishes → answer received.
//!
//! Environment knobs: `BRIDGE_BENCH_TICKS` (default 2000).

use asyncdriver_protocol::SceneFrame;
use asyncdriver_sim::bridge::{BridgeConfig, BridgeMode, Exchange, RemotePlanner};
use asyncdriver_sim::observation::{ObservationBuilder, ObservationConfig};
use asyncdriver_sim::planner::{Planner, PlannerError, PlannerInput};
use asyncdriver_sim::planners::frame_idm::{FrameIdmAdapter, constant_velocity_plan};
use asyncdriver_sim::report::quantile;
use asyncdriver_sim::scenario::ScenarioType;
use asyncdriver_sim::scenarios::generate;
use asyncdriver_sim::simulation::{SimulationConfig, run_scenario};
use asyncdriver_sim::state::EgoState;
use asyncdriver_sim::trajectory::Trajectory;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

const PLANNER_BIN: &str = env!("CARGO_BIN_EXE_asyncdriver-frame-planner");
const US_PER_S: f64 = 1e6;

/// Drives with the frame IDM planner and records every frame, its anchor and its build time.
struct Recorder {
    inner: FrameIdmAdapter,
    frames: Vec<(Box<SceneFrame>, EgoState)>,
    build_s: Vec<f64>,
}

impl Planner for Recorder {
    fn name(&self) -> &str {
        "recorder"
    }

    fn compute_trajectory(&mut self, input: &PlannerInput) -> Result<Trajectory, PlannerError> {
        let mut frame = SceneFrame::boxed_zeroed();
        let t = Instant::now();
        ObservationBuilder::new(input.map, input.route_roadblocks, ObservationConfig::simulation())
            .fill(input, &mut frame);
        self.build_s.push(t.elapsed().as_secs_f64());
        self.frames.push((frame, *input.current_ego()));
        self.inner.compute_trajectory(input)
    }
}

fn summary(samples_s: &[f64]) -> [f64; 3] {
    let us: Vec<f64> = samples_s.iter().map(|s| s * US_PER_S).collect();
    [quantile(&us, 0.5), quantile(&us, 0.99), us.iter().copied().fold(0.0, f64::max)]
}

/// The machine's CPU, cores and kernel-selecting flags, for the table's header.
fn cpu_model() -> String {
    asyncdriver_hostinfo::Host::detect().describe()
}

/// Round trips through a planner process started with `planner_args`.
fn bridge_round_trips(
    frames: &[(Box<SceneFrame>, EgoState)],
    ticks: usize,
    cfg: BridgeConfig,
    planner_args: &[&str],
) -> Result<(Vec<f64>, u64), String> {
    let mut child = Command::new(PLANNER_BIN)
        .args(["--service-prefix", &cfg.service_prefix, "--planner", "constant-velocity"])
        .args(planner_args)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .map_err(|e| format!("starting {PLANNER_BIN}: {e}"))?;
    let result = (|| {
        let mut remote = RemotePlanner::new(cfg).map_err(|e| e.to_string())?;
        remote.wait_for_planner(Duration::from_secs(10)).map_err(|e| e.to_string())?;
        let mut frame = SceneFrame::boxed_zeroed();
        let mut times = Vec::with_capacity(ticks);
        let mut misses = 0;
        for i in 0..ticks {
            let (src, anchor) = &frames[i % frames.len()];
            *frame = **src;
            let t = Instant::now();
            match remote.exchange(&mut frame, anchor).map_err(|e| e.to_string())? {
                Exchange::Answer(_) => times.push(t.elapsed().as_secs_f64()),
                _ => misses += 1,
            }
        }
        Ok((times, misses))
    })();
    let _ = Command::new("kill").arg("-TERM").arg(child.id().to_string()).status();
    let _ = child.wait();
    result
}

fn main() {
    let ticks: usize = std::env::var("BRIDGE_BENCH_TICKS").ok().and_then(|v| v.parse().ok()).unwrap_or(2000);
    let mut rec = Recorder { inner: FrameIdmAdapter::default(), frames: Vec::new(), build_s: Vec::new() };
    let sim = SimulationConfig::default();
    let types = ["following_lane_with_lead", "stopping_with_lead", "starting_left_turn", "high_magnitude_speed"];
    for (k, name) in types.iter().cycle().take(8).enumerate() {
        let Some(ty) = ScenarioType::from_name(name) else { continue };
        match generate(ty, 1 + k as u64 / types.len() as u64) {
            Ok(sc) => {
                if let Err(e) = run_scenario(&sc, &mut rec, &sim) {
                    eprintln!("{name}: {e}");
                }
            }
            Err(e) => eprintln!("{name}: {e}"),
        }
    }
    assert!(!rec.frames.is_empty(), "no frames recorded");

    let mut inproc = Vec::with_capacity(ticks);
    let mut sink = 0.0f32;
    for i in 0..ticks {
        let (f, _) = &rec.frames[i % rec.frames.len()];
        let t = Instant::now();
        let p = constant_velocity_plan(std::hint::black_box(f));
        inproc.push(t.elapsed().as_secs_f64());
        sink += p.poses[79].x;
    }
    std::hint::black_box(sink);
    // In-process with the same per-frame work the planner process does (frame copy + validate).
    let mut inproc_full = Vec::with_capacity(ticks);
    let mut copy = SceneFrame::boxed_zeroed();
    for i in 0..ticks {
        let (f, _) = &rec.frames[i % rec.frames.len()];
        let t = Instant::now();
        *copy = **f;
        let ok = copy.validate().is_ok();
        let p = constant_velocity_plan(std::hint::black_box(&copy));
        inproc_full.push(t.elapsed().as_secs_f64());
        sink += p.poses[79].x + ok as u8 as f32;
    }
    std::hint::black_box(sink);

    let base = BridgeConfig { mode: BridgeMode::LockStep, deadline: Duration::from_secs(1), ..BridgeConfig::default() };
    let variants: [(&str, BridgeConfig, Vec<&str>); 3] = [
        (
            "sleep-poll 50 µs both sides, no spin",
            BridgeConfig { spin: Duration::ZERO, ..base.clone() },
            vec!["--poll-us", "50"],
        ),
        ("sim spins 200 µs, planner sleep-polls 50 µs (defaults)", base.clone(), vec!["--poll-us", "50"]),
        (
            "sim spins 200 µs, planner spins 2 ms after each frame",
            base.clone(),
            vec!["--poll-us", "50", "--spin-us", "2000"],
        ),
    ];
    let cores = std::thread::available_parallelism().map_or(0, |n| n.get());
    println!("\n## bridge bench\n");
    println!(
        "hardware: {} ({} logical cores available), load average: {}",
        cpu_model(),
        cores,
        std::fs::read_to_string("/proc/loadavg")
            .unwrap_or_default()
            .split_whitespace()
            .take(3)
            .collect::<Vec<_>>()
            .join(" ")
    );
    println!("ticks per row: {ticks}; frames from {} closed-loop steps of {} scenario runs\n", rec.frames.len(), 8);
    println!("| what | p50 (µs) | p99 (µs) | max (µs) | n | misses |");
    println!("|---|---|---|---|---|---|");
    let row = |name: &str, s: &[f64], misses: u64| {
        let [p50, p99, max] = summary(s);
        println!("| {name} | {p50:.1} | {p99:.1} | {max:.1} | {} | {misses} |", s.len());
    };
    row("observation build (ObservationBuilder::new + fill)", &rec.build_s, 0);
    row("in-process trivial planner", &inproc, 0);
    row("in-process copy + validate + trivial planner", &inproc_full, 0);
    let inproc_p = summary(&inproc);
    for (k, (name, mut cfg, args)) in variants.into_iter().enumerate() {
        cfg.service_prefix = format!("adbench-{}-{k}", std::process::id());
        match bridge_round_trips(&rec.frames, ticks, cfg, &args) {
            Ok((times, misses)) => {
                row(&format!("bridge round trip: {name}"), &times, misses);
                let p = summary(&times);
                println!("| ↳ overhead vs in-process | {:.1} | {:.1} | | | |", p[0] - inproc_p[0], p[1] - inproc_p[1]);
            }
            Err(e) => println!("| bridge round trip: {name} | failed: {e} | | | | |"),
        }
    }
}
