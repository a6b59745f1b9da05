//! `driving_direction_compliance`: how far the ego drives against its lane's direction within any
//! 1 s window.
//!
//! Per step the progress is the change of the centre's projection onto the baseline of the lane
//! object it occupies (0 when off-lane or on entering a new lane object); summed over the last
//! `n = int(1 s / mean dt)` steps plus the current one. With `m = |min window sum|`, the score is
//! 1 when `m < 2 m`, 0.5 when `m < 6 m`, else 0.

use super::route::{RouteObjects, distance_along_baseline};
use super::statistics::{Statistic, StatisticType};
use crate::map::{LaneId, Map};
use serde::{Deserialize, Serialize};

/// nuPlan's metric name; `<NAME>_score` is its VALUE statistic.
pub const NAME: &str = "driving_direction_compliance";
/// Backwards progress (m) tolerated within the window.
pub const COMPLIANCE_THRESHOLD: f64 = 2.0;
/// Backwards progress (m) above which the score is 0.
pub const VIOLATION_THRESHOLD: f64 = 6.0;
/// Window length (s).
pub const TIME_HORIZON: f64 = 1.0;

/// Per-step progress along the occupied baseline (`_extract_metric` before windowing).
///
/// `centers`, `route`: `[n]`.
pub fn progress_along_baselines(map: &Map, centers: &[[f64; 2]], route: &[RouteObjects]) -> Vec<f64> {
    let mut prev_obj: Option<LaneId> = route.first().and_then(|r| r.first().copied());
    let mut prev_distance: Option<f64> = None;
    centers
        .iter()
        .zip(route)
        .map(|(&p, objs)| {
            let Some(&obj) = objs.first() else { return 0.0 };
            if prev_obj == Some(obj) {
                let d = distance_along_baseline(map, obj, p);
                // nuPlan skips the difference when the new distance is exactly 0 (a falsy value).
                let progress = match prev_distance {
                    Some(prev) if d != 0.0 => d - prev,
                    _ => 0.0,
                };
                prev_distance = Some(d);
                progress
            } else {
                prev_distance = None;
                prev_obj = Some(obj);
                0.0
            }
        })
        .collect()
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
/// Backwards progress of the ego over 1 s windows and the resulting score.
pub struct DrivingDirectionResult {
    /// Window sums per step (m).
    pub progress_over_horizon: Vec<f64>,
    /// `|min window sum|` (m).
    pub max_negative_progress: f64,
    /// 1, 0.5 or 0 (see the module docs).
    pub score: f64,
}

impl DrivingDirectionResult {
    /// nuPlan's statistic list: the score (VALUE) and `−max_negative_progress` (MIN, m).
    pub fn statistics(&self) -> Vec<Statistic> {
        vec![
            Statistic::new(format!("{NAME}_score"), StatisticType::Value, self.score),
            Statistic::new(
                format!("min_progress_along_driving_direction_in_{TIME_HORIZON}_second_interval"),
                StatisticType::Min,
                -self.max_negative_progress,
            ),
        ]
    }
}

/// `centers`, `route`, `times_s`: `[n]`.
pub fn driving_direction_compliance(
    map: &Map,
    centers: &[[f64; 2]],
    route: &[RouteObjects],
    times_s: &[f64],
    compliance_threshold: f64,
    violation_threshold: f64,
    time_horizon: f64,
) -> DrivingDirectionResult {
    let progress = progress_along_baselines(map, centers, route);
    // nuPlan works on integer microsecond timestamps and truncates the ratio with int().
    let n_horizon = match (times_s.first(), times_s.last()) {
        (Some(&first), Some(&last)) if times_s.len() > 1 => {
            let span_us = ((last - first) * 1e6).round();
            let mean_dt_us = span_us / (times_s.len() - 1) as f64;
            if mean_dt_us > 0.0 { (time_horizon * 1e6 / mean_dt_us) as usize } else { 0 }
        }
        _ => 0,
    };
    let windowed: Vec<f64> =
        (0..progress.len()).map(|i| progress[i.saturating_sub(n_horizon)..=i].iter().sum()).collect();
    let min = windowed.iter().copied().fold(f64::INFINITY, f64::min);
    let m = if min.is_finite() { min.abs() } else { 0.0 };
    let score = if m < compliance_threshold {
        1.0
    } else if m < violation_threshold {
        0.5
    } else {
        0.0
    };
    DrivingDirectionResult { progress_over_horizon: windowed, max_negative_progress: m, score }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::Pose;
    use crate::metrics::route::{centers, driven_route};
    use crate::metrics::testing::{drive, straight_road};
    use crate::state::VehicleParameters;

    /// Drives along the lane at `v` m/s (negative: reversing) for 3 s.
    fn run(v: f64) -> DrivingDirectionResult {
        let map = straight_road(false);
        let ego = drive(31, |t| Pose::new(100.0 + v * t, 0.0, 0.0), v.abs());
        let c = centers(&ego, &VehicleParameters::PACIFICA);
        let route = driven_route(&map, &c);
        let times: Vec<f64> = ego.iter().map(|s| s.time_s).collect();
        driving_direction_compliance(&map, &c, &route, &times, COMPLIANCE_THRESHOLD, VIOLATION_THRESHOLD, TIME_HORIZON)
    }

    #[test]
    fn driving_backwards_is_penalised_by_distance() {
        assert_eq!(run(8.0).score, 1.0);
        // A window sums the current and the 10 previous per-step progresses (1.1 s of motion):
        // 3 m/s backwards → 3.3 m → 0.5; 10 m/s → 11 m → 0.
        let slight = run(-3.0);
        assert!((slight.max_negative_progress - 3.3).abs() < 1e-9, "{slight:?}");
        assert_eq!(slight.score, 0.5);
        assert_eq!(run(-10.0).score, 0.0);
    }
}
