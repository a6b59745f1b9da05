//! `ego_lon_jerk`: derivative of the smoothed longitudinal acceleration, bounded in absolute
//! value.

use super::savgol::SavgolError;
use super::within_bound::{AccelerationComponent, Bounds, WithinBoundResult, extract_jerk};
use crate::state::{EgoState, VehicleParameters};

/// nuPlan's metric name; prefixes the statistic names (`max_ego_lon_jerk`, …).
pub const NAME: &str = "ego_lon_jerk";
/// Closed-loop bound on |longitudinal jerk| (m/s³).
pub const MAX_ABS_LON_JERK: f64 = 4.13;

/// `states`: the ego history `[n]`; values in m/s³.
pub fn ego_lon_jerk(
    states: &[EgoState],
    vehicle: &VehicleParameters,
    max_abs_lon_jerk: f64,
) -> Result<WithinBoundResult, SavgolError> {
    let values = extract_jerk(states, AccelerationComponent::Longitudinal, vehicle)?;
    Ok(WithinBoundResult::new(NAME, values, Bounds::abs(max_abs_lon_jerk)))
}
