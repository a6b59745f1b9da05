//! What a closed-loop run records: one sample per planner call.

use crate::map::LaneId;
use crate::state::{EgoState, SignalState, TrackedObject, VehicleParameters};
use crate::trajectory::Trajectory;
use serde::{Deserialize, Serialize};

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct SimulationSample {
    pub iteration: usize,
    pub ego: EgoState,
    pub objects: Vec<TrackedObject>,
    pub traffic_lights: Vec<(LaneId, SignalState)>,
    /// The trajectory the ego followed from this iteration (the planner's, or the last valid one).
    pub trajectory: Trajectory,
}

/// Counters of planner misbehaviour during a run.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct PlannerFaults {
    /// Iterations where the planner returned an error.
    pub errors: usize,
    /// Iterations where the returned trajectory failed validation.
    pub invalid_trajectories: usize,
}

#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct SimulationHistory {
    pub planner: String,
    pub scenario: String,
    pub samples: Vec<SimulationSample>,
    pub faults: PlannerFaults,
    /// Wall time of each planner call (s).
    pub planning_time_s: Vec<f64>,
    /// The ego's vehicle in this run ([`crate::scenario::Scenario::vehicle_or`]).
    #[serde(default)]
    pub vehicle: VehicleParameters,
}

impl SimulationHistory {
    pub fn ego_states(&self) -> Vec<EgoState> {
        self.samples.iter().map(|s| s.ego).collect()
    }
}
