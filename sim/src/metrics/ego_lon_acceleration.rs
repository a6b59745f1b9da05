//! `ego_lon_acceleration`: smoothed longitudinal acceleration of the box centre, in an open
//! interval.

use super::savgol::SavgolError;
use super::within_bound::{AccelerationComponent, Bounds, WithinBoundResult, extract_acceleration};
use crate::state::{EgoState, VehicleParameters};

/// nuPlan's metric name; prefixes the statistic names (`max_ego_lon_acceleration`, …).
pub const NAME: &str = "ego_lon_acceleration";
/// Closed-loop lower bound (m/s²).
pub const MIN_LON_ACCEL: f64 = -4.05;
/// Closed-loop upper bound (m/s²).
pub const MAX_LON_ACCEL: f64 = 2.40;

/// `states`: the ego history `[n]`; values in m/s².
pub fn ego_lon_acceleration(
    states: &[EgoState],
    vehicle: &VehicleParameters,
    min_lon_accel: f64,
    max_lon_accel: f64,
) -> Result<WithinBoundResult, SavgolError> {
    let values = extract_acceleration(states, AccelerationComponent::Longitudinal, vehicle)?;
    Ok(WithinBoundResult::new(NAME, values, Bounds::new(Some(min_lon_accel), Some(max_lon_accel))))
}
