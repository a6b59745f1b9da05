//! `ego_jerk`: derivative of the smoothed acceleration magnitude, bounded in absolute value.

use super::savgol::SavgolError;
use super::within_bound::{AccelerationComponent, Bounds, WithinBoundResult, extract_jerk};
use crate::state::{EgoState, VehicleParameters};

/// nuPlan's metric name; prefixes the statistic names (`max_ego_jerk`, …).
pub const NAME: &str = "ego_jerk";
/// Closed-loop bound on |jerk| (m/s³).
pub const MAX_ABS_MAG_JERK: f64 = 8.37;

/// `states`: the ego history `[n]`; values in m/s³.
pub fn ego_jerk(
    states: &[EgoState],
    vehicle: &VehicleParameters,
    max_abs_mag_jerk: f64,
) -> Result<WithinBoundResult, SavgolError> {
    let values = extract_jerk(states, AccelerationComponent::Magnitude, vehicle)?;
    Ok(WithinBoundResult::new(NAME, values, Bounds::abs(max_abs_mag_jerk)))
}
