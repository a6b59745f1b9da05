//! One tick: the planner daemon and the in-process `FramePlanner` plan the same frames into
//! bit-identical trajectories.
//!
//! The in-process closed loop records every `SceneFrame` it plans and the trajectory that
//! `FramePlanner::tick` returns for it. The frames are then published, in order and one at a
//! time, to `asyncdriver-planner` in lock-step. Each answer's poses must equal the recorded ones
//! bit for bit. Both sides inject the same constant feature into the injection-trained weights,
//! whose gates are open, so the injected path is compared too, and not only GameFormer's.

mod support;

use asyncdriver_planner::pipeline::FeatureInput;
use asyncdriver_planner::{FramePlanner, PlannerConfig, PlanningNetwork};
use asyncdriver_protocol::services::Topic;
use asyncdriver_protocol::transport::{self, MessagePublisher, NewestValue};
use asyncdriver_protocol::{InstructionFeature, PlannedPose, PlannedTrajectory, SceneFrame};
use asyncdriver_sim::bridge::convert::plan_to_trajectory;
use asyncdriver_sim::eval::evaluate_planner;
use asyncdriver_sim::observation::{ObservationBuilder, ObservationConfig};
use asyncdriver_sim::planner::{Planner, PlannerError, PlannerInitialization, PlannerInput};
use asyncdriver_sim::scenario::ScenarioType;
use asyncdriver_sim::simulation::SimulationConfig;
use asyncdriver_sim::trajectory::Trajectory;
use std::path::Path;
use std::sync::{Arc, Mutex};
use std::time::Duration;
use support::*;

/// The committed injection-trained checkpoint (open gates).
const WEIGHTS: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../planner-rt/weights/cpu-small-injected");
const ITERATIONS: usize = 30;

/// A constant feature, as an LLM that keeps its newest result on the topic would offer.
fn feature_values() -> Vec<f32> {
    (0..asyncdriver_protocol::dims::FEATURE_DIM).map(|i| ((i % 13) as f32 - 6.0) * 0.15).collect()
}

type Recorded = Arc<Mutex<Vec<(Box<SceneFrame>, [PlannedPose; asyncdriver_protocol::dims::PLAN_POSES])>>>;

/// Builds each frame as the bridge does, plans it with `FramePlanner::tick`, and records both.
struct RecordingPlanner {
    planner: FramePlanner,
    feature: Vec<f32>,
    recorded: Recorded,
}

impl Planner for RecordingPlanner {
    fn name(&self) -> &str {
        "recording"
    }

    fn initialize(&mut self, _init: &PlannerInitialization) -> Result<(), PlannerError> {
        self.planner.reset();
        Ok(())
    }

    fn compute_trajectory(&mut self, input: &PlannerInput) -> Result<Trajectory, PlannerError> {
        let mut frame = SceneFrame::boxed_zeroed();
        ObservationBuilder::new(input.map, input.route_roadblocks, ObservationConfig::simulation())
            .fill(input, &mut frame);
        frame.validate().map_err(|e| PlannerError::Failed(format!("invalid frame: {e}")))?;
        let tick = self.planner.tick(&frame, Some(FeatureInput { values: &self.feature, seq: 1, age_us: 0 }));
        assert!(tick.plan.used_feature(), "the open gates must take the feature");
        self.recorded.lock().unwrap().push((frame, tick.plan.poses));
        Ok(plan_to_trajectory(input.current_ego(), &tick.plan))
    }
}

#[test]
fn the_daemon_and_the_in_process_planner_plan_the_same_frames_bit_for_bit() {
    // In process.
    let mut scenario = asyncdriver_sim::scenarios::generate(ScenarioType::from_id(3).unwrap(), 2).unwrap();
    scenario.num_iterations = scenario.num_iterations.min(ITERATIONS);
    let network = PlanningNetwork::load(&Path::new(WEIGHTS).join("model.safetensors")).unwrap();
    assert!(network.max_gate() > 0.0);
    let recorded: Recorded = Arc::default();
    let planner = RecordingPlanner {
        planner: FramePlanner::new(network, &PlannerConfig::default()),
        feature: feature_values(),
        recorded: Arc::clone(&recorded),
    };
    evaluate_planner(&Arc::new(scenario), Box::new(planner), &SimulationConfig::default()).unwrap();
    let recorded = std::mem::take(&mut *recorded.lock().unwrap());
    assert!(recorded.len() >= ITERATIONS - 2, "{} frames", recorded.len());

    // The daemon, on the same frames.
    let dir = tempfile::tempdir().unwrap();
    let prefix = unique_prefix("onetick");
    let watch = Watch::new(&prefix);
    let features: MessagePublisher<_, InstructionFeature> =
        transport::open_publisher(&watch.node, &Topic::Feature.service_name(&prefix)).unwrap();
    let scenes: MessagePublisher<_, SceneFrame> =
        transport::open_publisher(&watch.node, &Topic::Scene.service_name(&prefix)).unwrap();
    let mut plans =
        NewestValue::<_, PlannedTrajectory>::open(&watch.node, &Topic::Trajectory.service_name(&prefix)).unwrap();
    let mut feature = InstructionFeature::zeroed();
    feature.seq = 1;
    feature.feature.copy_from_slice(&feature_values());
    let mut planner = spawn_planner(
        dir.path(),
        "planner",
        &prefix,
        &[
            "--mode",
            "lock-step",
            "--weights",
            WEIGHTS,
            "--accept-any-fingerprint",
            "--max-feature-age-ms",
            "600000",
            "--tick-budget-ms",
            "60000",
        ],
    );
    let publish_feature = |f: &mut InstructionFeature| {
        (f.llm_start_us, f.llm_end_us, f.timestamp_us) = (unix_us(), unix_us(), unix_us());
        transport::publish(&features, f).unwrap();
    };
    // A warm-up frame far in the future of the scenario's clock is answered first, and only
    // with the feature: then the run's first frame starts a new scenario (its clock is
    // earlier), so the daemon forgets the warm-up plan as the in-process planner starts fresh.
    let mut warm_up = recorded[0].0.clone();
    (warm_up.seq, warm_up.tick, warm_up.sim_time_us) = (1_000_000, 1_000_000, 1_000_000_000_000);
    let start = std::time::Instant::now();
    loop {
        publish_feature(&mut feature);
        warm_up.timestamp_us = unix_us();
        transport::publish(&scenes, &*warm_up).unwrap();
        std::thread::sleep(Duration::from_millis(50));
        plans.poll().unwrap();
        if plans.latest().is_some_and(|p| p.scene_seq == warm_up.seq && injected(p).is_some()) {
            break;
        }
        assert!(start.elapsed() < LONG_WAIT, "no injected answer to the warm-up; log:\n{}", planner.log_text());
    }
    for (i, (frame, expected)) in recorded.iter().enumerate() {
        let mut f = frame.clone();
        f.seq = i as u64 + 1;
        f.timestamp_us = unix_us();
        publish_feature(&mut feature);
        transport::publish(&scenes, &*f).unwrap();
        let answer = loop {
            plans.poll().unwrap();
            if let Some(p) = plans.latest().filter(|p| p.scene_seq == f.seq) {
                break *p;
            }
            assert!(start.elapsed() < LONG_WAIT, "no answer to frame {}; log:\n{}", f.seq, planner.log_text());
            std::thread::sleep(Duration::from_millis(1));
        };
        assert_eq!(injected(&answer), Some(1), "frame {}: the daemon did not inject", f.seq);
        let bits = |poses: &[PlannedPose]| -> Vec<[u32; 5]> {
            poses.iter().map(|p| [p.x, p.y, p.heading, p.speed, p.acceleration].map(f32::to_bits)).collect()
        };
        assert_eq!(bits(&answer.poses), bits(expected), "frame {} (tick {}) differs", f.seq, frame.tick);
    }
    let status = planner.terminate();
    assert!(status.success(), "planner exit {status}; log:\n{}", planner.log_text());
    assert_eq!(planner.stats_json()["configuration"], "asyncdriver");
}
