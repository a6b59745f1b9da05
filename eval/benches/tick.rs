//! Per-tick latency of the planner pipeline on closed-loop frames, beside PDM-Closed on the
//! same ticks, all in one run. Prints one table (p50/p99 in ms).
//!
//! `cargo bench -p asyncdriver-eval --bench tick [-- --scenarios N --real M --stride K
//! --weights planner-rt/weights/cpu-small/model.safetensors --configs trained,cpu_default]`
//!
//! Rows come twice: on `N` generated scenarios and on `M` recorded ones from the real splits
//! (one per source in turn; `--real 0` skips them, and they are skipped without data).
//!
//! PDM-Closed drives the ego (so the frames are those of a sensible closed loop); at every
//! `stride`-th tick the probe also builds the `SceneFrame` and runs, for each variant
//! (`trained` when `--weights` is given, `cpu_small`/`cpu_default`/`paper` freshly initialised; each
//! without and with a random 256-d feature), scene → inputs, the network (encoder, then the
//! decoder and planning head) and post-processing (projection, speed QP, validation). The network's cost
//! does not depend on the weights' values; the post-processor's does (it sees the network's
//! plans and predictions), so only the `trained` rows show the closed-loop QP cost.
//!
//! candle's CPU matmul sizes its rayon pool from `RAYON_NUM_THREADS` (unset: every core); set it
//! to 1 to measure the one-core budget.

use std::sync::Arc;
use std::time::Instant;

use asyncdriver_model::gameformer::GameFormerConfig;
use asyncdriver_planner::{PlanningNetwork, PostProcessor, TrajectoryValidator};
use asyncdriver_protocol::SceneFrame;
use asyncdriver_protocol::dims::FEATURE_DIM;
use asyncdriver_sim::observation::{ObservationBuilder, ObservationConfig};
use asyncdriver_sim::planner::{Planner, PlannerError, PlannerInitialization, PlannerInput};
use asyncdriver_sim::planners::pdm_closed::PdmClosedPlanner;
use asyncdriver_sim::scenario::{Scenario, ScenarioType};
use asyncdriver_sim::simulation::{self, SimulationConfig};
use asyncdriver_sim::trajectory::Trajectory;
use rand::{Rng, SeedableRng};

struct Variant {
    name: String,
    network: PlanningNetwork,
    feature: Option<Vec<f32>>,
    post: PostProcessor,
    validator: TrajectoryValidator,
    inputs_ms: Vec<f64>,
    encode_ms: Vec<f64>,
    decode_ms: Vec<f64>,
    post_ms: Vec<f64>,
    total_ms: Vec<f64>,
}

struct Probe {
    pdm: PdmClosedPlanner,
    variants: Vec<Variant>,
    stride: usize,
    frame: Box<SceneFrame>,
    scene_ms: Vec<f64>,
    pdm_ms: Vec<f64>,
    errors: usize,
}

fn ms(d: std::time::Duration) -> f64 {
    d.as_secs_f64() * 1e3
}

impl Planner for Probe {
    fn name(&self) -> &str {
        "tick-probe"
    }

    fn initialize(&mut self, init: &PlannerInitialization) -> Result<(), PlannerError> {
        self.pdm = PdmClosedPlanner::default();
        for v in &mut self.variants {
            v.validator.reset();
        }
        self.pdm.initialize(init)
    }

    fn compute_trajectory(&mut self, input: &PlannerInput) -> Result<Trajectory, PlannerError> {
        let t = Instant::now();
        let trajectory = self.pdm.compute_trajectory(input)?;
        let pdm = ms(t.elapsed());
        if !input.iteration.is_multiple_of(self.stride) {
            return Ok(trajectory);
        }
        self.pdm_ms.push(pdm);
        let t = Instant::now();
        ObservationBuilder::new(input.map, input.route_roadblocks, ObservationConfig::simulation())
            .fill(input, &mut self.frame);
        self.scene_ms.push(ms(t.elapsed()));
        for v in &mut self.variants {
            let t = Instant::now();
            let plan = match v.network.plan(&self.frame, v.feature.as_deref()) {
                Ok(p) => p,
                Err(e) => {
                    eprintln!("{}: {e}", v.name);
                    self.errors += 1;
                    continue;
                }
            };
            let t_post = Instant::now();
            let mut poses = v.post.process(&self.frame, &plan).poses;
            v.validator.validate(&self.frame, &mut poses);
            let done = Instant::now();
            v.inputs_ms.push(plan.timing.inputs_us as f64 * 1e-3);
            v.encode_ms.push(plan.timing.encode_us as f64 * 1e-3);
            v.decode_ms.push(plan.timing.decode_us as f64 * 1e-3);
            v.post_ms.push(ms(done - t_post));
            v.total_ms.push(ms(done - t));
        }
        Ok(trajectory)
    }
}

fn percentile(xs: &[f64], q: f64) -> f64 {
    if xs.is_empty() {
        return f64::NAN;
    }
    let mut v = xs.to_vec();
    v.sort_by(f64::total_cmp);
    v[((v.len() - 1) as f64 * q).round() as usize]
}

fn cell(xs: &[f64]) -> String {
    format!("{:>7.2} {:>7.2}", percentile(xs, 0.5), percentile(xs, 0.99))
}

fn arg(args: &[String], name: &str, default: usize) -> usize {
    args.iter().position(|a| a == name).and_then(|i| args.get(i + 1)).and_then(|v| v.parse().ok()).unwrap_or(default)
}

/// The machine's CPU, cores and kernel-selecting flags, for the table's header.
fn cpu_model() -> String {
    asyncdriver_hostinfo::Host::detect().describe()
}

/// `n` recorded scenarios from the real splits, taken in turn from each source so that dense
/// WOMD / nuScenes maps sit beside NGSIM highways.
fn real_scenarios(n: usize) -> Vec<Arc<Scenario>> {
    let Ok(all) = asyncdriver_sim::import::real_splits::resolve("real-all-full") else { return vec![] };
    let mut by_source: Vec<Vec<&asyncdriver_sim::import::real_splits::RealEntry>> = Vec::new();
    for e in &all {
        match by_source.iter_mut().find(|g| g[0].source == e.source) {
            Some(g) => g.push(e),
            None => by_source.push(vec![e]),
        }
    }
    let mut out = Vec::new();
    let mut round = 0;
    while out.len() < n && by_source.iter().any(|g| g.len() > round) {
        for g in &by_source {
            if out.len() >= n {
                break;
            }
            if let Some(sc) = g.get(round).and_then(|e| e.load().ok()) {
                out.push(Arc::new(sc));
            }
        }
        round += 1;
    }
    out
}

fn print_table(probe: &Probe) {
    println!(
        "{:<22} | {:^15} | {:^15} | {:^15} | {:^15} | {:^15}",
        "ms (p50 p99)", "scene→inputs", "encode", "decode+head", "post-process", "total"
    );
    println!("{}", "-".repeat(112));
    let blank = format!("{:>15}", "");
    for v in &probe.variants {
        println!(
            "{:<22} | {} | {} | {} | {} | {}",
            v.name,
            cell(&v.inputs_ms),
            cell(&v.encode_ms),
            cell(&v.decode_ms),
            cell(&v.post_ms),
            cell(&v.total_ms)
        );
    }
    println!("{:<22} | {blank} | {blank} | {blank} | {blank} | {}", "SceneFrame build", cell(&probe.scene_ms));
    println!("{:<22} | {blank} | {blank} | {blank} | {blank} | {}", "PDM-Closed (baseline)", cell(&probe.pdm_ms));
    println!("network errors {}", probe.errors);
}

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let scenarios = arg(&args, "--scenarios", 2);
    let stride = arg(&args, "--stride", 3).max(1);
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
    let feature: Vec<f32> = (0..FEATURE_DIM).map(|_| rng.random_range(-1.0..1.0)).collect();
    let weights = args.iter().position(|a| a == "--weights").and_then(|i| args.get(i + 1)).cloned();
    let only = args.iter().position(|a| a == "--configs").and_then(|i| args.get(i + 1)).cloned();
    let mut networks = Vec::new();
    if let Some(path) = &weights {
        // Trained weights (given injection blocks with zero gates when they have none), so the
        // post-processor sees the plans it sees in closed loop.
        networks.push(("trained".to_string(), PlanningNetwork::load_with_injection(std::path::Path::new(path))?));
    }
    for (cfg_name, cfg) in [
        ("cpu_small", GameFormerConfig::cpu_small()),
        ("cpu_default", GameFormerConfig::cpu_default()),
        ("paper", GameFormerConfig::paper()),
    ] {
        networks.push((cfg_name.to_string(), PlanningNetwork::fresh(&cfg)?));
    }
    if let Some(only) = &only {
        let keep: Vec<&str> = only.split(',').collect();
        networks.retain(|(name, _)| keep.contains(&name.as_str()));
    }
    let new_probe = || {
        let mut variants = Vec::new();
        for (cfg_name, network) in &networks {
            for with_feature in [false, true] {
                variants.push(Variant {
                    name: format!("{cfg_name}{}", if with_feature { " + feature" } else { "" }),
                    network: network.clone(),
                    feature: with_feature.then(|| feature.clone()),
                    post: PostProcessor::default(),
                    validator: TrajectoryValidator::default(),
                    inputs_ms: Vec::new(),
                    encode_ms: Vec::new(),
                    decode_ms: Vec::new(),
                    post_ms: Vec::new(),
                    total_ms: Vec::new(),
                });
            }
        }
        Probe {
            pdm: PdmClosedPlanner::default(),
            variants,
            stride,
            frame: SceneFrame::boxed_zeroed(),
            scene_ms: Vec::new(),
            pdm_ms: Vec::new(),
            errors: 0,
        }
    };
    let types = [
        ScenarioType::FollowingLaneWithLead,
        ScenarioType::StartingLeftTurn,
        ScenarioType::NearMultipleVehicles,
        ScenarioType::StoppingWithLead,
    ];
    let mut groups: Vec<(String, Vec<Arc<Scenario>>)> = vec![(
        format!("generated ({scenarios} scenarios)"),
        types
            .iter()
            .cycle()
            .take(scenarios)
            .enumerate()
            .map(|(i, ty)| asyncdriver_sim::scenarios::generate(*ty, 100 + i as u64).map(Arc::new))
            .collect::<Result<_, _>>()?,
    )];
    let real = arg(&args, "--real", 4);
    if real > 0 {
        let picked = real_scenarios(real);
        if picked.is_empty() {
            println!("no recorded scenarios found (set ASYNCDRIVER_DATA): real-scene rows skipped");
        } else {
            let names: Vec<String> = picked.iter().map(|s| format!("{} ({} agents)", s.name, s.agents.len())).collect();
            groups.push((format!("real ({})", names.join(", ")), picked));
        }
    }

    let threads = std::env::var("RAYON_NUM_THREADS").unwrap_or_else(|_| "unset (all cores)".into());
    println!(
        "hardware: {}, {} cores visible; RAYON_NUM_THREADS {threads}; weights: {}; f32 CPU; release={}",
        cpu_model(),
        std::thread::available_parallelism().map_or(0, |n| n.get()),
        weights.as_deref().map_or("fresh".to_string(), |w| format!("`trained` = {w}, others fresh")),
        !cfg!(debug_assertions)
    );
    for (label, group) in groups {
        let mut probe = new_probe();
        let started = Instant::now();
        for scenario in &group {
            simulation::run_scenario(scenario, &mut probe, &SimulationConfig::default())?;
        }
        let wall = started.elapsed().as_secs_f64();
        println!(
            "\nplanner tick latency on {label}: {} ticks measured (every {stride}th tick, PDM-Closed driving), wall {wall:.1} s",
            probe.scene_ms.len()
        );
        print_table(&probe);
    }
    println!(
        "knobs: post-process defaults (QP on a {:.1} s grid, ≤ {} variables, up to {} solves per tick), validator \
         defaults",
        0.1 * PostProcessor::default().config.qp_substeps as f64,
        asyncdriver_planner::postprocess::QP_MAX_VARIABLES / PostProcessor::default().config.qp_substeps.max(1) + 1,
        PostProcessor::default().config.iterations,
    );
    Ok(())
}
