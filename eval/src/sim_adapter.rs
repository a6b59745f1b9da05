//! [`GameFormerPlanner`]: the pipeline as a simulator [`Planner`], in-process.
//!
//! Each tick: the simulator's [`ObservationBuilder`] makes the `SceneFrame` (as the process
//! bridge does), [`FramePlanner`] plans it, and the bridge's conversion turns the ego-frame plan
//! into a global trajectory.

use asyncdriver_protocol::SceneFrame;
use asyncdriver_sim::bridge::convert::plan_to_trajectory;
use asyncdriver_sim::observation::{ObservationBuilder, ObservationConfig};
use asyncdriver_sim::planner::{Planner, PlannerError, PlannerInitialization, PlannerInput};
use asyncdriver_sim::trajectory::Trajectory;

use std::sync::{Arc, Mutex};

use asyncdriver_planner::pipeline::{FeatureInput, FramePlanner, PlannerCounters};

/// Where planners add their counters when dropped (an evaluation's totals).
pub type CounterSink = Arc<Mutex<PlannerCounters>>;

/// GameFormer + post-processing + validation driving the simulated ego.
#[derive(Debug)]
pub struct GameFormerPlanner {
    name: String,
    planner: FramePlanner,
    observation: ObservationConfig,
    /// A fixed instruction feature injected every tick (`None`: plan without one).
    feature: Option<Vec<f32>>,
    frame: Box<SceneFrame>,
    sink: Option<CounterSink>,
}

impl GameFormerPlanner {
    /// A planner reported to the simulator as `name`, planning with `planner` on frames built
    /// with `observation`; no feature and no counter sink.
    pub fn new(name: impl Into<String>, planner: FramePlanner, observation: ObservationConfig) -> Self {
        Self { name: name.into(), planner, observation, feature: None, frame: SceneFrame::boxed_zeroed(), sink: None }
    }

    /// Adds this planner's counters to `sink` when it is dropped.
    pub fn with_counter_sink(mut self, sink: CounterSink) -> Self {
        self.sink = Some(sink);
        self
    }

    /// Injects `feature` every tick.
    pub fn with_feature(mut self, feature: Vec<f32>) -> Self {
        self.feature = Some(feature);
        self
    }

    /// The wrapped [`FramePlanner`]'s counts so far.
    pub fn counters(&self) -> PlannerCounters {
        self.planner.counters()
    }
}

impl Drop for GameFormerPlanner {
    fn drop(&mut self) {
        if let Some(sink) = &self.sink {
            // A poisoned sink means another planner panicked; the totals are moot then.
            if let Ok(mut total) = sink.lock() {
                total.accumulate(&self.planner.counters());
            }
        }
    }
}

impl Planner for GameFormerPlanner {
    fn name(&self) -> &str {
        &self.name
    }

    fn initialize(&mut self, _init: &PlannerInitialization) -> Result<(), PlannerError> {
        self.planner.reset();
        Ok(())
    }

    fn compute_trajectory(&mut self, input: &PlannerInput) -> Result<Trajectory, PlannerError> {
        ObservationBuilder::new(input.map, input.route_roadblocks, self.observation.clone())
            .fill(input, &mut self.frame);
        self.frame.validate().map_err(|e| PlannerError::Failed(format!("invalid scene frame: {e}")))?;
        let feature = self.feature.as_deref().map(|values| FeatureInput { values, seq: 0, age_us: 0 });
        let plan = self.planner.plan(&self.frame, feature);
        Ok(plan_to_trajectory(input.current_ego(), &plan))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use asyncdriver_model::gameformer::GameFormerConfig;
    use asyncdriver_planner::network::PlanningNetwork;
    use asyncdriver_planner::pipeline::PlannerConfig;
    use asyncdriver_sim::eval::evaluate_planner;
    use asyncdriver_sim::scenario::ScenarioType;
    use asyncdriver_sim::simulation::SimulationConfig;
    use std::sync::Arc;

    #[test]
    fn closed_loop_run_with_fresh_weights_finishes_with_finite_trajectories() {
        let scenario = Arc::new(asyncdriver_sim::scenarios::generate(ScenarioType::FollowingLaneWithLead, 3).unwrap());
        let net = PlanningNetwork::fresh(&GameFormerConfig::tiny()).unwrap();
        let planner = GameFormerPlanner::new(
            "gameformer",
            FramePlanner::new(net, &PlannerConfig::default()),
            ObservationConfig::simulation(),
        );
        let (result, history) = evaluate_planner(&scenario, Box::new(planner), &SimulationConfig::default()).unwrap();
        assert_eq!(result.planner, "gameformer");
        assert!(result.score.is_finite());
        assert!(history.samples.len() > 100);
    }
}
