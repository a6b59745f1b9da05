//! `ego_acceleration`: smoothed magnitude of the rear-axle acceleration (no bound; reported only).

use super::savgol::SavgolError;
use super::within_bound::{AccelerationComponent, Bounds, WithinBoundResult, extract_acceleration};
use crate::state::{EgoState, VehicleParameters};

/// nuPlan's metric name; prefixes the statistic names (`max_ego_acceleration`, …).
pub const NAME: &str = "ego_acceleration";

/// `states`: the ego history `[n]`; values in m/s².
pub fn ego_acceleration(states: &[EgoState], vehicle: &VehicleParameters) -> Result<WithinBoundResult, SavgolError> {
    let values = extract_acceleration(states, AccelerationComponent::Magnitude, vehicle)?;
    Ok(WithinBoundResult::new(NAME, values, Bounds::new(None, None)))
}
