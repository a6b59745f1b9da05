//! `ego_yaw_rate`: first derivative of the unwrapped rear-axle heading, bounded in absolute value.

use super::savgol::SavgolError;
use super::within_bound::{Bounds, WithinBoundResult, YAW_RATE_POLY, extract_yaw_derivative};
use crate::state::EgoState;

/// nuPlan's metric name; prefixes the statistic names (`max_ego_yaw_rate`, …).
pub const NAME: &str = "ego_yaw_rate";
/// Closed-loop bound on |yaw rate| (rad/s).
pub const MAX_ABS_YAW_RATE: f64 = 0.95;

/// `states`: the ego history `[n]`; values in rad/s.
pub fn ego_yaw_rate(states: &[EgoState], max_abs_yaw_rate: f64) -> Result<WithinBoundResult, SavgolError> {
    let values = extract_yaw_derivative(states, 1, YAW_RATE_POLY)?;
    Ok(WithinBoundResult::new(NAME, values, Bounds::abs(max_abs_yaw_rate)))
}
