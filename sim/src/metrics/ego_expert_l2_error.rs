//! `ego_expert_l2_error` and `ego_expert_l2_error_with_yaw`: per-step distance between the ego's
//! and the expert's box centres, optionally plus a weighted absolute heading difference, with an
//! optional geometric discount over time.

use super::statistics::{Statistic, StatisticType, time_series_statistics};
use crate::geometry::{Pose, wrap_angle};
use serde::{Deserialize, Serialize};

/// nuPlan's name of the position-only metric; prefixes its statistic names.
pub const NAME: &str = "ego_expert_l2_error";
/// nuPlan's name of the metric with the heading term; prefixes its statistic names.
pub const NAME_WITH_YAW: &str = "ego_expert_l2_error_with_yaw";
/// Closed-loop configuration values.
pub const DISCOUNT_FACTOR: f64 = 1.0;
/// Weight `w` of the absolute heading difference (m per rad) in the `_with_yaw` variant.
pub const HEADING_DIFF_WEIGHT: f64 = 2.5;

/// `compute_traj_errors`: `‖Δxy‖ + w·|Δheading|` per step, times `discount^k`. The expert may
/// have one state more than the ego (it is then ignored). `ego`, `expert`: centre poses `[n]`.
pub fn trajectory_errors(ego: &[Pose], expert: &[Pose], heading_weight: f64, discount_factor: f64) -> Vec<f64> {
    ego.iter()
        .zip(expert)
        .enumerate()
        .map(|(k, (a, b))| {
            let mut e = (a.x - b.x).hypot(a.y - b.y);
            if heading_weight != 0.0 {
                e += heading_weight * wrap_angle(a.heading - b.heading).abs();
            }
            if discount_factor != 1.0 {
                e *= discount_factor.powi(k as i32);
            }
            e
        })
        .collect()
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
/// Per-step errors of one of the two L2 metrics.
pub struct L2ErrorResult {
    /// [`NAME`] or [`NAME_WITH_YAW`].
    pub name: String,
    /// One error per ego step, `[n]` (m, plus `w`·rad with the heading term).
    pub errors: Vec<f64>,
}

impl L2ErrorResult {
    /// MAX, MEAN, P90.
    pub fn statistics(&self) -> Vec<Statistic> {
        time_series_statistics(&self.name, &self.errors, &[StatisticType::Max, StatisticType::Mean, StatisticType::P90])
    }
}

/// Position error (no heading term).
pub fn ego_expert_l2_error(ego: &[Pose], expert: &[Pose], discount_factor: f64) -> L2ErrorResult {
    L2ErrorResult { name: NAME.into(), errors: trajectory_errors(ego, expert, 0.0, discount_factor) }
}

/// Position plus weighted heading error.
pub fn ego_expert_l2_error_with_yaw(
    ego: &[Pose],
    expert: &[Pose],
    discount_factor: f64,
    heading_diff_weight: f64,
) -> L2ErrorResult {
    L2ErrorResult {
        name: NAME_WITH_YAW.into(),
        errors: trajectory_errors(ego, expert, heading_diff_weight, discount_factor),
    }
}
