//! What a closed-loop run records: one sample per planner call.

use crate::map::LaneId;
use crate::state::{EgoState, SignalState, TrackedObject, VehicleParameters};
use crate::trajectory::Trajectory;
use serde::{Deserialize, Serialize};

/// The state of the world at one planner call of a closed-loop run.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct SimulationSample {
    /// Simulation iteration (0 is the scenario's log step `t0_index`).
    pub iteration: usize,
    /// Simulated ego state when the planner was called.
    pub ego: EgoState,
    /// Every object at this iteration (IDM agents and replayed log), whether the planner saw it
    /// or not.
    pub objects: Vec<TrackedObject>,
    /// Light state of each signalised connector that has a record, from the log.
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

/// Everything one closed-loop run of a planner on a scenario recorded; the input of the
/// metrics.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct SimulationHistory {
    /// Planner name ([`crate::planner::Planner::name`]).
    pub planner: String,
    /// Scenario name.
    pub scenario: String,
    /// One sample per planner call, in iteration order: `num_iterations − 1` of them.
    pub samples: Vec<SimulationSample>,
    /// Planner errors and refused trajectories during the run.
    pub faults: PlannerFaults,
    /// Wall time of each planner call (s).
    pub planning_time_s: Vec<f64>,
    /// The ego's vehicle in this run ([`crate::scenario::Scenario::vehicle_or`]).
    #[serde(default)]
    pub vehicle: VehicleParameters,
}

impl SimulationHistory {
    /// The simulated ego state of every sample, in order.
    pub fn ego_states(&self) -> Vec<EgoState> {
        self.samples.iter().map(|s| s.ego).collect()
    }
}
