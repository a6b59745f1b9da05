//! The same GameFormer planner, in-process and as a process: a lock-step run through the
//! simulator bridge and `asyncdriver-planner` must drive the ego exactly as the in-process
//! evaluation (`sim::eval` with the planner crate's adapter) does with the same weights, and
//! score the same. Lock-step makes the remote run independent of the machine's speed, so any
//! difference is a difference of the two paths (frame conversion, planner state, tick offset).
//!
//! The daemon runs the GameFormer-only weights with zero-gated injection blocks
//! (`--injection`) and this test plays the LLM with one constant, non-zero feature that it
//! publishes all along; the in-process planner has no blocks and no feature. Equal results
//! show the closed-loop equality of the two paths, and the daemon's statistics show that zero
//! gates are not counted as injecting.

mod support;

use asyncdriver_eval::GameFormerPlanner;
use asyncdriver_planner::{FramePlanner, PlannerConfig, PlanningNetwork};
use asyncdriver_protocol::services::Topic;
use asyncdriver_protocol::transport::{self, MessagePublisher, NewestValue, Update};
use asyncdriver_protocol::{InstructionFeature, SceneFrame};
use asyncdriver_sim::eval::evaluate_planner;
use asyncdriver_sim::observation::ObservationConfig;
use asyncdriver_sim::planner::{Planner, PlannerError, PlannerInitialization, PlannerInput};
use asyncdriver_sim::report::{EvaluationReport, ScenarioResult};
use asyncdriver_sim::scenario::ScenarioType;
use asyncdriver_sim::simulation::SimulationConfig;
use asyncdriver_sim::trajectory::Trajectory;
use std::collections::BTreeMap;
use std::path::Path;
use std::sync::{Arc, Mutex};
use support::*;

/// The committed real-time checkpoint (the daemon's default weights).
const WEIGHTS: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../planner-rt/weights/cpu-small/model.safetensors");
/// `TYPE:SEED` of the scenarios, and how many iterations of each run.
const SCENARIOS: [(usize, u64); 2] = [(0, 1), (3, 2)];
const ITERATIONS: usize = 25;

/// Ego pose (x, y, heading) and speed per tick: what the planner saw.
type EgoTrace = BTreeMap<u64, ([f64; 3], f32)>;

/// Records the ego state of every tick, then lets the GameFormer adapter plan.
struct Recording {
    inner: GameFormerPlanner,
    trace: Arc<Mutex<EgoTrace>>,
}

impl Planner for Recording {
    fn name(&self) -> &str {
        self.inner.name()
    }

    fn initialize(&mut self, init: &PlannerInitialization) -> Result<(), PlannerError> {
        self.inner.initialize(init)
    }

    fn compute_trajectory(&mut self, input: &PlannerInput) -> Result<Trajectory, PlannerError> {
        let ego = input.current_ego();
        let pose = [ego.rear_axle.x, ego.rear_axle.y, ego.rear_axle.heading];
        let speed = ego.speed() as f32;
        self.trace.lock().unwrap().insert(input.iteration as u64, (pose, speed));
        self.inner.compute_trajectory(input)
    }
}

fn in_process(ty: usize, seed: u64) -> (ScenarioResult, EgoTrace) {
    let mut scenario = asyncdriver_sim::scenarios::generate(ScenarioType::from_id(ty).unwrap(), seed).unwrap();
    scenario.num_iterations = scenario.num_iterations.min(ITERATIONS.max(2));
    let net = PlanningNetwork::load(Path::new(WEIGHTS)).unwrap();
    let inner = GameFormerPlanner::new(
        "gameformer",
        FramePlanner::new(net, &PlannerConfig::default()),
        ObservationConfig::simulation(),
    );
    let trace = Arc::new(Mutex::new(EgoTrace::new()));
    let planner = Recording { inner, trace: Arc::clone(&trace) };
    let (result, _) = evaluate_planner(&Arc::new(scenario), Box::new(planner), &SimulationConfig::default()).unwrap();
    let trace = trace.lock().unwrap().clone();
    (result, trace)
}

#[test]
fn lock_step_processes_score_and_drive_as_the_in_process_evaluation() {
    let dir = tempfile::tempdir().unwrap();
    let prefix = unique_prefix("equality");
    let watch = Watch::new(&prefix);
    // Republished with the same seq while the run lasts, as an LLM between two results would
    // keep its newest one on the topic (a sample sent before a subscriber joins is not
    // necessarily handed over).
    let features: MessagePublisher<_, InstructionFeature> =
        transport::open_publisher(&watch.node, &Topic::Feature.service_name(&prefix)).unwrap();
    let mut feature = InstructionFeature::zeroed();
    feature.seq = 42;
    (feature.llm_start_us, feature.llm_end_us, feature.timestamp_us) = (unix_us(), unix_us(), unix_us());
    for (i, v) in feature.feature.iter_mut().enumerate() {
        *v = ((i % 11) as f32 - 5.0) * 0.2;
    }
    let mut last_feature_publish = std::time::Instant::now();
    transport::publish(&features, &feature).unwrap();
    let mut planner = spawn_planner(
        dir.path(),
        "planner",
        &prefix,
        &[
            "--mode",
            "lock-step",
            "--weights",
            WEIGHTS,
            "--injection",
            "--max-feature-age-ms",
            "600000",
            "--tick-budget-ms",
            "60000",
        ],
    );
    let specs: Vec<String> = SCENARIOS.iter().map(|(t, s)| format!("{t}:{s}")).collect();
    let spec_refs: Vec<&str> = specs.iter().map(String::as_str).collect();
    let iterations = ITERATIONS.to_string();
    let mut bridge = spawn_bridge(
        dir.path(),
        "bridge",
        &prefix,
        "lock-step",
        &spec_refs,
        &["--iterations", &iterations, "--deadline-ms", "60000"],
    );
    // The frames the bridge publishes: ego pose per (scenario, tick). The bridge waits for
    // each answer, so polling every millisecond sees (nearly) every frame.
    let mut scenes = NewestValue::<_, SceneFrame>::open(&watch.node, &Topic::Scene.service_name(&prefix)).unwrap();
    let mut remote: Vec<EgoTrace> = Vec::new();
    let status = bridge.wait(LONG_WAIT, || {
        if last_feature_publish.elapsed() >= std::time::Duration::from_millis(20) {
            feature.timestamp_us = unix_us();
            transport::publish(&features, &feature).unwrap();
            last_feature_publish = std::time::Instant::now();
        }
        if let Ok(Update::New) = scenes.poll()
            && let Some(f) = scenes.latest()
        {
            if f.tick == 0 || remote.is_empty() {
                remote.push(EgoTrace::new());
            }
            if let Some(trace) = remote.last_mut() {
                trace.insert(f.tick, (f.ego_pose_global, f.ego_speed));
            }
        }
    });
    assert!(status.success(), "bridge failed: {}\nplanner log:\n{}", bridge.log_text(), planner.log_text());
    let (frames, used, misses) = bridge_totals(&bridge.stats);
    assert_eq!((misses, used), (0, frames), "bridge log:\n{}", bridge.log_text());
    let status = planner.terminate();
    assert!(status.success(), "planner exit {status}; log:\n{}", planner.log_text());
    let stats = planner.stats_json();
    // The first tick may come before the planner's subscriber has the feature; after that,
    // every tick has it and passes every check but the gates: they are zero, so the injected
    // term is zero and no tick counts as injected.
    assert_eq!(n(&stats, "ticks"), frames, "{stats:#}");
    assert_eq!(n(&stats, "injected"), 0, "{stats:#}");
    assert_eq!(
        n(&stats, "not_injected.total"),
        n(&stats, "not_injected.no_feature") + n(&stats, "not_injected.injection_gates_zero"),
        "{stats:#}"
    );
    assert!(n(&stats, "not_injected.injection_gates_zero") * 2 >= frames, "{stats:#}");
    assert!(n(&stats, "network.injection_initialised") > 0, "{stats:#}");
    assert_eq!(stats["network"]["max_gate"], 0.0, "{stats:#}");
    assert_eq!(stats["configuration"], "gameformer-only", "{stats:#}");
    drop(features);
    let report = EvaluationReport::read(&dir.path().join("bridge-report.json")).unwrap();
    assert_eq!(report.scenarios.len(), SCENARIOS.len());
    assert_eq!(remote.len(), SCENARIOS.len(), "scenario starts seen: {}", remote.len());

    for (((ty, seed), remote_result), remote_trace) in SCENARIOS.iter().zip(&report.scenarios).zip(&remote) {
        let (local, local_trace) = in_process(*ty, *seed);
        assert_eq!(remote_result.scenario, local.scenario);
        // Every frame seen on the wire carries exactly the ego state the in-process run had
        // at that tick (f64 pose; speed as the frame's f32).
        assert!(
            remote_trace.len() * 2 >= local_trace.len(),
            "saw {} of {} frames",
            remote_trace.len(),
            local_trace.len()
        );
        for (tick, (pose, speed)) in remote_trace {
            let (local_pose, local_speed) = local_trace[tick];
            assert_eq!((pose, speed), (&local_pose, &local_speed), "{} tick {tick}", local.scenario);
        }
        assert_eq!(remote_result.metrics, local.metrics, "{}", local.scenario);
        assert_eq!(remote_result.score, local.score, "{}", local.scenario);
        assert_eq!(remote_result.faults.errors, local.faults.errors, "{}", local.scenario);
    }
}
