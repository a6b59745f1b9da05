//! `speed_limit_compliance`: how much and how long the ego exceeds the speed limit.
//!
//! Per step the overspeed is `speed − limit` when positive. The limit is the lane's own for a
//! lane, and for connectors the maximum over the incoming and outgoing edges of every connector
//! the ego centre occupies; steps off-lane, or where any of those limits is missing (or zero, which
//! nuPlan's truthiness test treats as missing), are skipped. The score is 1 without violation,
//! otherwise `max(0, 1 − Σ overspeed · mean dt / (2.23 m/s · scenario duration))`.

use super::route::RouteObjects;
use super::statistics::{Statistic, StatisticType};
use crate::map::{LaneKind, Map};
use crate::state::EgoState;
use serde::{Deserialize, Serialize};

/// nuPlan's metric name, also the name of its BOOLEAN statistic.
pub const NAME: &str = "speed_limit_compliance";
/// Overspeed (m/s) that, held for the whole scenario, costs the full score.
pub const MAX_OVERSPEED_VALUE_THRESHOLD: f64 = 2.23;
/// nuPlan's floor under the threshold so that a zero threshold does not divide by zero.
const MIN_OVERSPEED_THRESHOLD: f64 = 1e-3;

/// The limit (m/s) that applies to a set of lane objects, as described above.
pub fn applicable_speed_limit(map: &Map, objects: &RouteObjects) -> Option<f64> {
    let first = *objects.first()?;
    let limits: Vec<Option<f64>> = if map.lane(first).kind == LaneKind::Lane {
        vec![map.lane(first).speed_limit]
    } else {
        objects
            .iter()
            .flat_map(|&id| {
                let l = map.lane(id);
                l.successors.iter().chain(&l.predecessors).map(|&n| map.lane(n).speed_limit).collect::<Vec<_>>()
            })
            .collect()
    };
    // An isolated connector has no edges to read a limit from (nuPlan would fail on the empty
    // maximum); we treat it as unknown.
    if limits.is_empty() || limits.iter().any(|l| l.is_none_or(|v| v == 0.0)) {
        return None;
    }
    limits.into_iter().flatten().reduce(f64::max)
}

/// One contiguous run of overspeeding steps.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SpeedViolation {
    /// History index of the first overspeeding step.
    pub start_step: usize,
    /// Time from the first overspeeding step to the first compliant one (or the last step) (s).
    pub duration_s: f64,
    /// Largest overspeed of the run (m/s).
    pub max_overspeed: f64,
    /// Mean overspeed over the run's steps (m/s).
    pub mean_overspeed: f64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
/// Per-step overspeed of the ego, its violation runs and the metric's score.
pub struct SpeedLimitResult {
    /// Overspeed per step (m/s; 0 when compliant or skipped).
    pub overspeed: Vec<f64>,
    /// Contiguous overspeeding runs, in order.
    pub violations: Vec<SpeedViolation>,
    /// The score in [0, 1] (see the module docs).
    pub score: f64,
}

impl SpeedLimitResult {
    /// Largest per-step overspeed (m/s); 0 without violation.
    pub fn max_overspeed(&self) -> f64 {
        self.overspeed.iter().copied().fold(0.0, f64::max)
    }

    /// nuPlan's violation statistics: BOOLEAN alone without violation; otherwise COUNT, MAX, MIN,
    /// duration-weighted MEAN of the per-violation extrema and means, BOOLEAN.
    pub fn statistics(&self) -> Vec<Statistic> {
        if self.violations.is_empty() {
            return vec![Statistic::boolean(NAME, true)];
        }
        let extrema: Vec<f64> = self.violations.iter().map(|v| v.max_overspeed).collect();
        let total: f64 = self.violations.iter().map(|v| v.duration_s).sum();
        let weighted: f64 = self.violations.iter().map(|v| v.mean_overspeed * v.duration_s).sum();
        vec![
            Statistic::count(format!("number_of_violations_of_{NAME}"), self.violations.len()),
            Statistic::new(
                format!("max_violation_of_{NAME}"),
                StatisticType::Max,
                extrema.iter().copied().fold(f64::NEG_INFINITY, f64::max),
            ),
            Statistic::new(
                format!("min_violation_of_{NAME}"),
                StatisticType::Min,
                extrema.iter().copied().fold(f64::INFINITY, f64::min),
            ),
            Statistic::new(format!("mean_violation_of_{NAME}"), StatisticType::Mean, weighted / total),
            Statistic::boolean(NAME, false),
        ]
    }
}

/// `ego`, `route` (lane objects of the ego centre): `[n]`.
pub fn speed_limit_compliance(
    map: &Map,
    ego: &[EgoState],
    route: &[RouteObjects],
    max_overspeed_value_threshold: f64,
) -> SpeedLimitResult {
    let mut overspeed = Vec::with_capacity(ego.len());
    let mut violations = Vec::new();
    let mut open: Option<(usize, Vec<f64>)> = None;
    let close = |open: &mut Option<(usize, Vec<f64>)>, end_step: usize, violations: &mut Vec<SpeedViolation>| {
        if let Some((start, depths)) = open.take() {
            violations.push(SpeedViolation {
                start_step: start,
                duration_s: ego[end_step].time_s - ego[start].time_s,
                max_overspeed: depths.iter().copied().fold(f64::NEG_INFINITY, f64::max),
                mean_overspeed: depths.iter().sum::<f64>() / depths.len() as f64,
            });
        }
    };
    for (step, state) in ego.iter().enumerate() {
        let excess = route
            .get(step)
            .and_then(|objs| applicable_speed_limit(map, objs))
            .map(|limit| state.speed() - limit)
            .filter(|&e| e > 0.0);
        match excess {
            Some(e) => {
                open.get_or_insert_with(|| (step, Vec::new())).1.push(e);
                overspeed.push(e);
            }
            None => {
                overspeed.push(0.0);
                close(&mut open, step, &mut violations);
            }
        }
    }
    if !ego.is_empty() {
        close(&mut open, ego.len() - 1, &mut violations);
    }
    let score = if violations.is_empty() {
        1.0
    } else {
        let n = ego.len();
        let duration = ego[n - 1].time_s - ego[0].time_s;
        if duration <= 0.0 {
            1.0
        } else {
            let dt = duration / (n - 1) as f64;
            let threshold = max_overspeed_value_threshold.max(MIN_OVERSPEED_THRESHOLD);
            (1.0 - overspeed.iter().sum::<f64>() * dt / (threshold * duration)).max(0.0)
        }
    };
    SpeedLimitResult { overspeed, violations, score }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::Pose;
    use crate::metrics::route::{centers, driven_route};
    use crate::metrics::testing::{SPEED_LIMIT, drive, straight_road};
    use crate::state::VehicleParameters;

    fn run(speed: f64) -> SpeedLimitResult {
        let map = straight_road(false);
        let ego = drive(21, |t| Pose::new(10.0 + speed * t, 0.0, 0.0), speed);
        let route = driven_route(&map, &centers(&ego, &VehicleParameters::PACIFICA));
        speed_limit_compliance(&map, &ego, &route, MAX_OVERSPEED_VALUE_THRESHOLD)
    }

    #[test]
    fn overspeed_costs_score_in_proportion() {
        let r = run(SPEED_LIMIT + 1.0);
        // 1 m/s over for the whole 2 s: 1 − (21 · 1 · 0.1)/(2.23 · 2).
        assert!((r.score - (1.0 - 2.1 / (2.23 * 2.0))).abs() < 1e-9, "{r:?}");
        assert_eq!(r.violations.len(), 1);
        assert!((r.max_overspeed() - 1.0).abs() < 1e-9);
        assert_eq!(r.statistics().len(), 5);
        assert_eq!(run(SPEED_LIMIT + 10.0).score, 0.0);
    }

    #[test]
    fn compliant_or_off_lane_driving_scores_one() {
        let r = run(SPEED_LIMIT - 0.5);
        assert_eq!((r.score, r.violations.len()), (1.0, 0));
        let map = straight_road(false);
        let ego = drive(5, |_| Pose::new(10.0, 50.0, 0.0), 30.0);
        let route = driven_route(&map, &centers(&ego, &VehicleParameters::PACIFICA));
        assert_eq!(speed_limit_compliance(&map, &ego, &route, MAX_OVERSPEED_VALUE_THRESHOLD).score, 1.0);
    }
}
