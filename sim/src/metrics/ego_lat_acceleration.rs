//! `ego_lat_acceleration`: smoothed lateral acceleration of the box centre, bounded in absolute
//! value.

use super::savgol::SavgolError;
use super::within_bound::{AccelerationComponent, Bounds, WithinBoundResult, extract_acceleration};
use crate::state::{EgoState, VehicleParameters};

/// nuPlan's metric name; prefixes the statistic names (`max_ego_lat_acceleration`, …).
pub const NAME: &str = "ego_lat_acceleration";
/// Closed-loop bound on |lateral acceleration| (m/s²).
pub const MAX_ABS_LAT_ACCEL: f64 = 4.89;

/// `states`: the ego history `[n]`; values in m/s².
pub fn ego_lat_acceleration(
    states: &[EgoState],
    vehicle: &VehicleParameters,
    max_abs_lat_accel: f64,
) -> Result<WithinBoundResult, SavgolError> {
    let values = extract_acceleration(states, AccelerationComponent::Lateral, vehicle)?;
    Ok(WithinBoundResult::new(NAME, values, Bounds::abs(max_abs_lat_accel)))
}
