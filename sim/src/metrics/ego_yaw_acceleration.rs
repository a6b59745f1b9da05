//! `ego_yaw_acceleration`: second derivative (cubic fit) of the unwrapped rear-axle heading,
//! bounded in absolute value.

use super::savgol::SavgolError;
use super::within_bound::{Bounds, WithinBoundResult, YAW_ACCEL_POLY, extract_yaw_derivative};
use crate::state::EgoState;

/// nuPlan's metric name; prefixes the statistic names (`max_ego_yaw_acceleration`, …).
pub const NAME: &str = "ego_yaw_acceleration";
/// Closed-loop bound on |yaw acceleration| (rad/s²).
pub const MAX_ABS_YAW_ACCEL: f64 = 1.93;

/// `states`: the ego history `[n]`; values in rad/s².
pub fn ego_yaw_acceleration(states: &[EgoState], max_abs_yaw_accel: f64) -> Result<WithinBoundResult, SavgolError> {
    let values = extract_yaw_derivative(states, 2, YAW_ACCEL_POLY)?;
    Ok(WithinBoundResult::new(NAME, values, Bounds::abs(max_abs_yaw_accel)))
}
