//! The simulator's observations cross the process boundary intact: during a closed-loop
//! PDM-Closed run, every `SceneFrame` built from the planner input passes the protocol's
//! validation and survives a record round trip bit for bit.

use asyncdriver_protocol::SceneFrame;
use asyncdriver_protocol::record::{decode_record, encode_record};
use asyncdriver_sim::observation::{ObservationBuilder, ObservationConfig};
use asyncdriver_sim::planner::{Planner, PlannerError, PlannerInitialization, PlannerInput};
use asyncdriver_sim::planners::pdm_closed::PdmClosedPlanner;
use asyncdriver_sim::scenario::ScenarioType;
use asyncdriver_sim::scenarios;
use asyncdriver_sim::simulation::{SimulationConfig, run_scenario};
use asyncdriver_sim::trajectory::Trajectory;

/// Delegates planning to PDM-Closed and checks the frame it would publish at every iteration.
struct FrameChecker {
    inner: PdmClosedPlanner,
    frames: usize,
    nonempty_lanes: usize,
}

impl Planner for FrameChecker {
    fn name(&self) -> &str {
        "frame-checker"
    }

    fn initialize(&mut self, init: &PlannerInitialization) -> Result<(), PlannerError> {
        self.inner.initialize(init)
    }

    fn compute_trajectory(&mut self, input: &PlannerInput) -> Result<Trajectory, PlannerError> {
        let builder = ObservationBuilder::new(input.map, input.route_roadblocks, ObservationConfig::simulation());
        let frame: SceneFrame = builder.build(input);
        frame.validate().map_err(|e| PlannerError::Failed(format!("iteration {}: {e}", input.iteration)))?;
        let bytes = encode_record(&frame).map_err(|e| PlannerError::Failed(e.to_string()))?;
        let back: SceneFrame = decode_record(&bytes).map_err(|e| PlannerError::Failed(e.to_string()))?;
        assert_eq!(encode_record(&back).map_err(|e| PlannerError::Failed(e.to_string()))?, bytes);
        self.frames += 1;
        if frame.map_lanes.iter().any(|lane| lane.iter().any(|p| p.iter().any(|v| *v != 0.0))) {
            self.nonempty_lanes += 1;
        }
        self.inner.compute_trajectory(input)
    }
}

#[test]
fn closed_loop_frames_validate_and_round_trip() {
    for ty in [ScenarioType::StartingLeftTurn, ScenarioType::FollowingLaneWithLead] {
        let mut scenario = scenarios::generate(ty, 1).expect("generates");
        scenario.num_iterations = 40;
        let mut planner = FrameChecker { inner: PdmClosedPlanner::default(), frames: 0, nonempty_lanes: 0 };
        let history = run_scenario(&scenario, &mut planner, &SimulationConfig::default()).expect("runs");
        assert_eq!(history.faults.errors, 0, "a frame failed validation or the planner failed: {:?}", history.faults);
        // nuPlan calls the planner at iterations 0..N-2 (149 calls for 150 iterations).
        assert_eq!(planner.frames, scenario.num_iterations - 1);
        assert_eq!(planner.nonempty_lanes, planner.frames, "every frame of a generated street scene has lanes");
    }
}
