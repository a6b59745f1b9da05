//! `ego_is_comfortable`: all six dynamics signals stay within nuPlan's comfort bounds over the
//! whole history (strict inequalities).

use super::savgol::SavgolError;
use super::statistics::Statistic;
use super::within_bound::WithinBoundResult;
use super::{ego_jerk, ego_lat_acceleration, ego_lon_acceleration, ego_lon_jerk, ego_yaw_acceleration, ego_yaw_rate};
use crate::state::{EgoState, VehicleParameters};
use serde::{Deserialize, Serialize};

/// nuPlan's metric name, also the name of its single BOOLEAN statistic.
pub const NAME: &str = "ego_is_comfortable";

/// One comfort check's outcome.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ComfortCheck {
    /// Name of the underlying dynamics metric (e.g. `ego_lon_jerk`).
    pub name: String,
    /// Whether every value lay strictly inside the bounds; `false` also when the metric has no
    /// bounds (nuPlan's `np.all` over `None`).
    pub within_bound: bool,
    /// Smallest signal value (+∞ for an empty series).
    pub min: f64,
    /// Largest signal value (−∞ for an empty series).
    pub max: f64,
}

impl From<&WithinBoundResult> for ComfortCheck {
    fn from(r: &WithinBoundResult) -> Self {
        Self {
            name: r.name.clone(),
            // nuPlan's `np.all` treats an unset status (None) as false.
            within_bound: r.within_bound.unwrap_or(false),
            min: r.values.iter().copied().fold(f64::INFINITY, f64::min),
            max: r.values.iter().copied().fold(f64::NEG_INFINITY, f64::max),
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
/// Outcome of the six comfort checks.
pub struct ComfortResult {
    /// One entry per check, in the order lon. acceleration, lat. acceleration, jerk, lon. jerk, yaw
    /// acceleration, yaw rate.
    pub checks: Vec<ComfortCheck>,
    /// Whether all checks passed; the metric's score is 1 when true, 0 otherwise.
    pub comfortable: bool,
}

impl ComfortResult {
    /// nuPlan's statistic list: one BOOLEAN named [`NAME`].
    pub fn statistics(&self) -> Vec<Statistic> {
        vec![Statistic::boolean(NAME, self.comfortable)]
    }
}

/// The six checks with the closed-loop thresholds. `states`: the ego history `[n]`, n ≥ 4 (the
/// cubic yaw-acceleration fit needs four samples).
pub fn ego_is_comfortable(states: &[EgoState], vehicle: &VehicleParameters) -> Result<ComfortResult, SavgolError> {
    let results = [
        ego_lon_acceleration::ego_lon_acceleration(
            states,
            vehicle,
            ego_lon_acceleration::MIN_LON_ACCEL,
            ego_lon_acceleration::MAX_LON_ACCEL,
        )?,
        ego_lat_acceleration::ego_lat_acceleration(states, vehicle, ego_lat_acceleration::MAX_ABS_LAT_ACCEL)?,
        ego_jerk::ego_jerk(states, vehicle, ego_jerk::MAX_ABS_MAG_JERK)?,
        ego_lon_jerk::ego_lon_jerk(states, vehicle, ego_lon_jerk::MAX_ABS_LON_JERK)?,
        ego_yaw_acceleration::ego_yaw_acceleration(states, ego_yaw_acceleration::MAX_ABS_YAW_ACCEL)?,
        ego_yaw_rate::ego_yaw_rate(states, ego_yaw_rate::MAX_ABS_YAW_RATE)?,
    ];
    let checks: Vec<ComfortCheck> = results.iter().map(ComfortCheck::from).collect();
    let comfortable = checks.iter().all(|c| c.within_bound);
    Ok(ComfortResult { checks, comfortable })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::Pose;

    fn drive(accel: impl Fn(f64) -> f64) -> Vec<EgoState> {
        (0..150)
            .map(|i| {
                let t = i as f64 * 0.1;
                EgoState {
                    time_s: t,
                    rear_axle: Pose::new(t * 10.0, 0.0, 0.0),
                    velocity: [10.0, 0.0],
                    acceleration: [accel(t), 0.0],
                    ..Default::default()
                }
            })
            .collect()
    }

    #[test]
    fn smooth_driving_is_comfortable() {
        let r = ego_is_comfortable(&drive(|t| 0.5 * (t / 3.0).sin()), &VehicleParameters::PACIFICA).unwrap();
        assert!(r.comfortable, "{r:?}");
        assert_eq!(r.checks.len(), 6);
    }

    #[test]
    fn harsh_braking_is_not() {
        // A step from 0 to −6 m/s² violates the longitudinal bound and the jerk bounds.
        let r = ego_is_comfortable(&drive(|t| if t < 7.0 { 0.0 } else { -6.0 }), &VehicleParameters::PACIFICA).unwrap();
        assert!(!r.comfortable);
        let failed: Vec<&str> = r.checks.iter().filter(|c| !c.within_bound).map(|c| c.name.as_str()).collect();
        assert!(failed.contains(&"ego_lon_acceleration") && failed.contains(&"ego_lon_jerk"), "{failed:?}");
    }
}
