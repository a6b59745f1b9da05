//! `ego_mean_speed`: mean rear-axle speed over the history.

use super::statistics::{Statistic, StatisticType, mean};
use crate::state::EgoState;

/// nuPlan's metric name.
pub const NAME: &str = "ego_mean_speed";

/// Mean speed (m/s) of `states` (NaN when empty).
pub fn ego_mean_speed(states: &[EgoState]) -> f64 {
    let speeds: Vec<f64> = states.iter().map(EgoState::speed).collect();
    mean(&speeds)
}

/// nuPlan's statistic list: one VALUE, `ego_mean_speed_value` (m/s).
pub fn statistics(mean_speed: f64) -> Vec<Statistic> {
    vec![Statistic::new("ego_mean_speed_value", StatisticType::Value, mean_speed)]
}
