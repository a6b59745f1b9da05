//! Log replay: the expert's logged future, as nuPlan's `LogFuturePlanner`.

use crate::planner::{Planner, PlannerError, PlannerInput};
use crate::scenario::Scenario;
use crate::state::EgoState;
use crate::trajectory::{NUM_POSES, Trajectory};

/// Returns, at each iteration, the logged ego state and the next 8 s of the log (fewer where
/// the log ends). It ignores the simulated ego, so in closed loop the controller pulls the ego
/// onto the expert's path.
#[derive(Debug, Clone)]
pub struct LogReplayPlanner {
    expert: Vec<EgoState>,
    t0_index: usize,
    num_poses: usize,
}

impl LogReplayPlanner {
    /// `expert` is the whole logged ego track, `t0_index` the log step of iteration 0.
    pub fn new(expert: Vec<EgoState>, t0_index: usize) -> Self {
        Self { expert, t0_index, num_poses: NUM_POSES }
    }

    /// Replays `scenario.ego` from the scenario's `t0_index`.
    pub fn from_scenario(scenario: &Scenario) -> Self {
        Self::new(scenario.ego.clone(), scenario.t0_index)
    }
}

impl Planner for LogReplayPlanner {
    fn name(&self) -> &str {
        "log-replay"
    }

    fn compute_trajectory(&mut self, input: &PlannerInput) -> Result<Trajectory, PlannerError> {
        let step = self.t0_index + input.iteration;
        let end = (step + self.num_poses).min(self.expert.len().saturating_sub(1));
        if step >= end {
            return Err(PlannerError::Failed(format!("the log ends at step {} (asked for {step})", self.expert.len())));
        }
        Ok(Trajectory::new(self.expert[step..=end].to_vec()))
    }
}
