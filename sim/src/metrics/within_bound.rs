//! The ego-dynamics signals of nuPlan's `state_extractors` and the within-bound check shared by
//! the low-level comfort metrics (acceleration, jerk, yaw rate/acceleration).
//!
//! Every signal is one value per history sample (`[n]`), smoothed or differentiated with the
//! Savitzky–Golay filter of [`super::savgol`] and rounded to 8 decimals, as nuPlan does.

use super::savgol::{SavgolError, SavgolParams, approximate_derivatives, savgol_filter};
use super::statistics::{Statistic, StatisticType, round_decimals, time_series_statistics};
use crate::state::{EgoState, VehicleParameters};
use serde::{Deserialize, Serialize};

/// Decimals nuPlan rounds extracted signals to.
const SIGNAL_DECIMALS: i32 = 8;
/// Acceleration smoothing: quadratic over 8 samples (an even window).
const ACCEL_WINDOW: usize = 8;
const ACCEL_POLY: usize = 2;
/// Jerk: first derivative of the smoothed acceleration, quadratic over 15 samples.
const JERK_WINDOW: usize = 15;
const JERK_POLY: usize = 2;
/// Yaw rate / acceleration: derivatives of the unwrapped heading over 5 samples. (nuPlan's
/// `extract_ego_yaw_rate` takes a window argument of 15 but never forwards it, so the
/// derivative helper's default of 5 applies.)
const YAW_WINDOW: usize = 5;
/// Polynomial order of the yaw-rate fit (first derivative).
pub const YAW_RATE_POLY: usize = 2;
/// Polynomial order of the yaw-acceleration fit (second derivative).
pub const YAW_ACCEL_POLY: usize = 3;

/// Which acceleration component a signal is built from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum AccelerationComponent {
    /// Body-frame longitudinal acceleration of the box centre.
    Longitudinal,
    /// Body-frame lateral acceleration of the box centre.
    Lateral,
    /// Magnitude of the rear-axle acceleration vector.
    Magnitude,
}

/// The raw (unsmoothed) acceleration component of one state (m/s²).
///
/// The centre acceleration follows nuPlan's `get_acceleration_shifted` with displacement
/// `(d, 0)`, `d` = rear axle to centre: it adds `d·ω²` and `d·α` to the x component and nothing to
/// y. (Physically the centripetal term points backwards and the angular term sideways; nuPlan's
/// formula is reproduced as is because its thresholds were tuned on it.)
pub fn raw_acceleration(state: &EgoState, component: AccelerationComponent, vehicle: &VehicleParameters) -> f64 {
    let d = vehicle.rear_axle_to_center();
    match component {
        AccelerationComponent::Longitudinal => {
            state.acceleration[0] + d * state.angular_velocity.powi(2) + d * state.angular_acceleration
        }
        AccelerationComponent::Lateral => state.acceleration[1],
        AccelerationComponent::Magnitude => state.acceleration[0].hypot(state.acceleration[1]),
    }
}

/// Smoothed acceleration per sample (`extract_ego_acceleration`), m/s², `[n]`.
pub fn extract_acceleration(
    states: &[EgoState],
    component: AccelerationComponent,
    vehicle: &VehicleParameters,
) -> Result<Vec<f64>, SavgolError> {
    let raw: Vec<f64> = states.iter().map(|s| raw_acceleration(s, component, vehicle)).collect();
    let smoothed = savgol_filter(&raw, SavgolParams::smoothing(ACCEL_WINDOW.min(raw.len()), ACCEL_POLY))?;
    Ok(smoothed.into_iter().map(|v| round_decimals(v, SIGNAL_DECIMALS)).collect())
}

/// Jerk per sample (`extract_ego_jerk`): derivative of the smoothed acceleration, m/s³, `[n]`.
pub fn extract_jerk(
    states: &[EgoState],
    component: AccelerationComponent,
    vehicle: &VehicleParameters,
) -> Result<Vec<f64>, SavgolError> {
    let accel = extract_acceleration(states, component, vehicle)?;
    let times: Vec<f64> = states.iter().map(|s| s.time_s).collect();
    let jerk = approximate_derivatives(&accel, &times, JERK_WINDOW.min(accel.len()), JERK_POLY, 1)?;
    Ok(jerk.into_iter().map(|v| round_decimals(v, SIGNAL_DECIMALS)).collect())
}

/// nuPlan's `phase_unwrap`: subtract 2π·round(Δ/2π) cumulatively, with numpy's round-half-even.
pub fn phase_unwrap(headings: &[f64]) -> Vec<f64> {
    let two_pi = 2.0 * std::f64::consts::PI;
    let mut adjustment = 0.0;
    headings
        .iter()
        .enumerate()
        .map(|(i, &h)| {
            if i > 0 {
                adjustment += ((h - headings[i - 1]) / two_pi).round_ties_even();
            }
            h - two_pi * adjustment
        })
        .collect()
}

/// Heading derivative of the rear axle (`extract_ego_yaw_rate`): `deriv` 1 with poly 2 is the yaw
/// rate (rad/s), `deriv` 2 with poly 3 the yaw acceleration (rad/s²). `[n]`.
pub fn extract_yaw_derivative(states: &[EgoState], deriv: usize, poly_order: usize) -> Result<Vec<f64>, SavgolError> {
    let headings: Vec<f64> = states.iter().map(|s| s.rear_axle.heading).collect();
    let times: Vec<f64> = states.iter().map(|s| s.time_s).collect();
    let d = approximate_derivatives(&phase_unwrap(&headings), &times, YAW_WINDOW, poly_order, deriv)?;
    Ok(d.into_iter().map(|v| round_decimals(v, SIGNAL_DECIMALS)).collect())
}

/// Open or closed thresholds of a within-bound check (strict inequalities).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Bounds {
    /// Lower threshold; values must be strictly greater. `None`: no lower bound.
    pub min: Option<f64>,
    /// Upper threshold; values must be strictly smaller. `None`: no upper bound.
    pub max: Option<f64>,
}

impl Bounds {
    /// Bounds from optional thresholds; `new(None, None)` reports no BOOLEAN statistic.
    pub const fn new(min: Option<f64>, max: Option<f64>) -> Self {
        Self { min, max }
    }

    /// Symmetric `(−a, a)`.
    pub const fn abs(a: f64) -> Self {
        Self { min: Some(-a), max: Some(a) }
    }

    /// nuPlan's `_compute_within_bound`: `None` when neither threshold is set — and, as in
    /// nuPlan's truthiness test, a threshold of exactly 0 counts as unset for that decision —
    /// otherwise whether every value lies strictly inside.
    pub fn check(&self, values: &[f64]) -> Option<bool> {
        let set = |t: Option<f64>| t.is_some_and(|v| v != 0.0);
        if !set(self.min) && !set(self.max) {
            return None;
        }
        let lo = self.min.unwrap_or(f64::NEG_INFINITY);
        let hi = self.max.unwrap_or(f64::INFINITY);
        Some(values.iter().all(|&v| v > lo && v < hi))
    }
}

/// A low-level dynamics metric: its time series and bound status.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct WithinBoundResult {
    /// nuPlan's metric name (e.g. `ego_jerk`); prefixes the statistic names.
    pub name: String,
    /// One value per history sample.
    pub values: Vec<f64>,
    /// `None` when the metric has no thresholds.
    pub within_bound: Option<bool>,
}

impl WithinBoundResult {
    /// Checks `values` against `bounds` ([`Bounds::check`]) and keeps the series.
    pub fn new(name: &str, values: Vec<f64>, bounds: Bounds) -> Self {
        let within_bound = bounds.check(&values);
        Self { name: name.to_string(), values, within_bound }
    }

    /// nuPlan's statistic list: MAX, MIN, MEAN, P90 and, with thresholds, a BOOLEAN.
    pub fn statistics(&self) -> Vec<Statistic> {
        let kinds = [StatisticType::Max, StatisticType::Min, StatisticType::Mean, StatisticType::P90];
        let mut stats = time_series_statistics(&self.name, &self.values, &kinds);
        if let Some(ok) = self.within_bound {
            stats.push(Statistic::boolean(format!("abs_{}_within_bounds", self.name), ok));
        }
        stats
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::Pose;

    fn state(t: f64, heading: f64, ax: f64) -> EgoState {
        EgoState { time_s: t, rear_axle: Pose::new(0.0, 0.0, heading), acceleration: [ax, 0.0], ..Default::default() }
    }

    #[test]
    fn unwrap_follows_numpy_rounding() {
        let pi = std::f64::consts::PI;
        let u = phase_unwrap(&[3.0, -3.0, 3.1]);
        assert!((u[1] - (-3.0 + 2.0 * pi)).abs() < 1e-12);
        assert!((u[2] - 3.1).abs() < 1e-12);
        // A jump of less than π is left alone (nuPlan's yaw-rate fixture depends on it).
        assert_eq!(phase_unwrap(&[-1.5, 1.5]), vec![-1.5, 1.5]);
    }

    #[test]
    fn constant_turn_gives_constant_yaw_rate() {
        let states: Vec<EgoState> = (0..20).map(|i| state(i as f64 * 0.1, -3.0 + 0.3 * i as f64, 0.0)).collect();
        let rate = extract_yaw_derivative(&states, 1, YAW_RATE_POLY).unwrap();
        assert!(rate.iter().all(|r| (r - 3.0).abs() < 1e-6), "{rate:?}");
        let accel = extract_yaw_derivative(&states, 2, YAW_ACCEL_POLY).unwrap();
        assert!(accel.iter().all(|a| a.abs() < 1e-6));
    }

    #[test]
    fn bounds_follow_nuplan_truthiness() {
        assert_eq!(Bounds::new(None, None).check(&[1.0]), None);
        assert_eq!(Bounds::new(Some(0.0), None).check(&[1.0]), None);
        assert_eq!(Bounds::new(Some(0.0), Some(10.0)).check(&[0.5]), Some(true));
        assert_eq!(Bounds::new(Some(0.0), Some(10.0)).check(&[0.0]), Some(false));
        assert_eq!(Bounds::abs(1.0).check(&[-0.5, 1.0]), Some(false));
    }

    #[test]
    fn linear_ramp_in_acceleration_gives_constant_jerk() {
        let states: Vec<EgoState> = (0..30).map(|i| state(i as f64 * 0.1, 0.0, 0.2 * i as f64)).collect();
        let v = VehicleParameters::PACIFICA;
        let jerk = extract_jerk(&states, AccelerationComponent::Longitudinal, &v).unwrap();
        // The even smoothing window evaluates interior samples half a step late while the edge
        // fits do not, so only jerk windows that lie wholly in the interior see the exact slope.
        let interior = 4 + 7..30 - 4 - 7;
        assert!(jerk[interior].iter().all(|j| (j - 2.0).abs() < 1e-6), "{jerk:?}");
        assert!((jerk[0] - 2.0).abs() > 0.1);
    }
}
