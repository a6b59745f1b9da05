//! The one interface every planner implements.

use crate::command::{ActiveCommands, ScenarioCommand};
use crate::map::{LaneId, Map, RoadblockId};
use crate::state::{EgoState, SignalState, TrackedObject, VehicleParameters};
use crate::trajectory::Trajectory;

/// Given to a planner once, before iteration 0.
#[derive(Debug, Clone, Copy)]
pub struct PlannerInitialization<'a> {
    /// The scenario's map, indexed.
    pub map: &'a Map,
    /// Mission route, in order.
    pub route_roadblocks: &'a [RoadblockId],
    /// The ego vehicle of this run.
    pub vehicle: VehicleParameters,
}

/// What a planner observes at one iteration.
#[derive(Debug, Clone, Copy)]
pub struct PlannerInput<'a> {
    /// Simulation iteration, from 0.
    pub iteration: usize,
    /// Ego states over the history buffer, oldest first; the last one is the current state.
    pub ego_history: &'a [EgoState],
    /// Observed objects at the same steps as `ego_history`.
    pub object_history: &'a [Vec<TrackedObject>],
    /// Current light state of every signalised connector that has a record.
    pub traffic_lights: &'a [(LaneId, SignalState)],
    /// The scenario's map, indexed.
    pub map: &'a Map,
    /// Mission route, in order.
    pub route_roadblocks: &'a [RoadblockId],
    /// The ego vehicle of this run.
    pub vehicle: VehicleParameters,
    /// Operator commands issued up to now, in issue order (empty without an operator). The
    /// holds in force: [`ActiveCommands::at`] with the current ego time.
    pub commands: &'a [ScenarioCommand],
}

impl PlannerInput<'_> {
    /// The operator's holds in force now.
    pub fn active_commands(&self) -> ActiveCommands<'_> {
        ActiveCommands::at(self.commands, self.current_ego().time_s)
    }

    /// The current ego state: the last of `ego_history`.
    pub fn current_ego(&self) -> &EgoState {
        self.ego_history.last().expect("history buffer is never empty")
    }

    /// The objects observed now: the last of `object_history` (empty if it is empty).
    pub fn current_objects(&self) -> &[TrackedObject] {
        self.object_history.last().map_or(&[], |v| v.as_slice())
    }

    /// Current light state of a connector; `None` when it has no record.
    pub fn light_of(&self, lane: LaneId) -> Option<SignalState> {
        self.traffic_lights.iter().find(|(l, _)| *l == lane).map(|(_, s)| *s)
    }
}

/// Why a planner could not initialise or plan.
#[derive(Debug, Clone, thiserror::Error)]
pub enum PlannerError {
    /// Any failure, described.
    #[error("planner failed: {0}")]
    Failed(String),
}

/// A closed-loop planner (nuPlan `AbstractPlanner`): initialised once per scenario, then called
/// at every iteration. A planner error or an invalid trajectory during the run is counted, and the
/// ego keeps following the last valid trajectory.
pub trait Planner: Send {
    /// Short name used in reports (`log-replay`, `idm`, `pdm-closed`, ...).
    fn name(&self) -> &str;

    /// Called once before iteration 0 with the map, route and vehicle; the default does nothing.
    /// An error aborts the run.
    fn initialize(&mut self, _init: &PlannerInitialization) -> Result<(), PlannerError> {
        Ok(())
    }

    /// An 8 s trajectory at 0.1 s starting at the current ego state (global frame).
    fn compute_trajectory(&mut self, input: &PlannerInput) -> Result<Trajectory, PlannerError>;
}
