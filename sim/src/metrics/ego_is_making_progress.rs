//! `ego_is_making_progress`: whether the ego covered at least 20 % of the expert's progress along
//! the expert route.

use super::statistics::Statistic;

/// nuPlan's metric name, also the name of its single BOOLEAN statistic.
pub const NAME: &str = "ego_is_making_progress";
/// Minimum ego-to-expert progress ratio.
pub const MIN_PROGRESS_THRESHOLD: f64 = 0.2;

/// `progress_ratio`: the result of [`super::ego_progress_along_expert_route`].
pub fn ego_is_making_progress(progress_ratio: f64, min_progress_threshold: f64) -> bool {
    progress_ratio >= min_progress_threshold
}

/// nuPlan's statistic list: one BOOLEAN named [`NAME`].
pub fn statistics(making_progress: bool) -> Vec<Statistic> {
    vec![Statistic::boolean(NAME, making_progress)]
}
