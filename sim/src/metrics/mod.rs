//! nuPlan's closed-loop metrics and the scenario score.
//!
//! (The metric implementations are being written; the score aggregation below is the contract
//! the reports rely on.)

use serde::{Deserialize, Serialize};

/// The per-scenario metric values that enter nuPlan's closed-loop score (each in [0, 1]).
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct MetricScores {
    pub drivable_area_compliance: f64,
    pub driving_direction_compliance: f64,
    pub ego_is_comfortable: f64,
    pub ego_progress_along_expert_route: f64,
    pub no_ego_at_fault_collisions: f64,
    pub speed_limit_compliance: f64,
    pub time_to_collision_within_bound: f64,
    pub ego_is_making_progress: f64,
}

impl MetricScores {
    /// `(5·Prog + 5·TTC + 4·Lim + 2·Comf)/16 · Coll · Drivable · MP · Direct`
    /// (`closed_loop_reactive_agents_weighted_average`).
    pub fn score(&self) -> f64 {
        let weighted = (5.0 * self.ego_progress_along_expert_route
            + 5.0 * self.time_to_collision_within_bound
            + 4.0 * self.speed_limit_compliance
            + 2.0 * self.ego_is_comfortable)
            / 16.0;
        weighted
            * self.no_ego_at_fault_collisions
            * self.drivable_area_compliance
            * self.ego_is_making_progress
            * self.driving_direction_compliance
    }
}
