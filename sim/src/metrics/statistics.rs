//! Named statistics as nuPlan's metrics report them (`MetricStatisticsType`), and the
//! time-series reductions they use.

use serde::{Deserialize, Serialize};
use std::fmt;

/// nuPlan's statistic types; `Display` prints nuPlan's names (`MAX`, `BOOLEAN`, …).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "SCREAMING_SNAKE_CASE")]
pub enum StatisticType {
    /// Maximum of a time series (`max_<metric>`).
    Max,
    /// Minimum of a time series (`min_<metric>`).
    Min,
    /// 90th percentile of a time series (`p90_<metric>`), see [`nan_percentile_closest_observation`].
    P90,
    /// Mean of a time series (`avg_<metric>`).
    Mean,
    /// A count of events (violations, collisions, lane changes).
    Count,
    /// A single scalar (a score, a distance, a speed).
    Value,
    /// A speed (m/s).
    Velocity,
    /// A pass/fail flag, stored as 1.0 / 0.0.
    Boolean,
    /// A ratio, e.g. ego-to-expert progress or a miss rate.
    Ratio,
}

impl StatisticType {
    /// nuPlan's upper-case name (`MAX`, `P90`, `BOOLEAN`, …).
    pub fn name(self) -> &'static str {
        match self {
            StatisticType::Max => "MAX",
            StatisticType::Min => "MIN",
            StatisticType::P90 => "P90",
            StatisticType::Mean => "MEAN",
            StatisticType::Count => "COUNT",
            StatisticType::Value => "VALUE",
            StatisticType::Velocity => "VELOCITY",
            StatisticType::Boolean => "BOOLEAN",
            StatisticType::Ratio => "RATIO",
        }
    }

    /// Inverse of [`StatisticType::name`]; `None` for a name nuPlan does not define.
    pub fn from_name(name: &str) -> Option<Self> {
        [
            StatisticType::Max,
            StatisticType::Min,
            StatisticType::P90,
            StatisticType::Mean,
            StatisticType::Count,
            StatisticType::Value,
            StatisticType::Velocity,
            StatisticType::Boolean,
            StatisticType::Ratio,
        ]
        .into_iter()
        .find(|t| t.name() == name)
    }
}

impl fmt::Display for StatisticType {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// One reported number. Booleans are stored as 1.0 / 0.0.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Statistic {
    /// nuPlan's statistic name, e.g. `max_ego_jerk` or `abs_ego_jerk_within_bounds`.
    pub name: String,
    /// Statistic type; decides how the value is compared and printed.
    pub kind: StatisticType,
    /// The number, in the unit of the metric.
    pub value: f64,
}

impl Statistic {
    /// A statistic of any type.
    pub fn new(name: impl Into<String>, kind: StatisticType, value: f64) -> Self {
        Self { name: name.into(), kind, value }
    }

    /// A BOOLEAN statistic: `true` is stored as 1.0, `false` as 0.0.
    pub fn boolean(name: impl Into<String>, value: bool) -> Self {
        Self::new(name, StatisticType::Boolean, if value { 1.0 } else { 0.0 })
    }

    /// A COUNT statistic.
    pub fn count(name: impl Into<String>, value: usize) -> Self {
        Self::new(name, StatisticType::Count, value as f64)
    }
}

fn non_nan(values: &[f64]) -> impl Iterator<Item = f64> + '_ {
    values.iter().copied().filter(|v| !v.is_nan())
}

/// `np.nanmax` (NaN when every value is NaN or the slice is empty).
pub fn nan_max(values: &[f64]) -> f64 {
    non_nan(values).reduce(f64::max).unwrap_or(f64::NAN)
}

/// `np.nanmin`.
pub fn nan_min(values: &[f64]) -> f64 {
    non_nan(values).reduce(f64::min).unwrap_or(f64::NAN)
}

/// `np.nanmean`.
pub fn nan_mean(values: &[f64]) -> f64 {
    let (sum, n) = non_nan(values).fold((0.0, 0usize), |(s, n), v| (s + v, n + 1));
    if n == 0 { f64::NAN } else { sum / n as f64 }
}

/// Plain mean (NaN for an empty slice).
pub fn mean(values: &[f64]) -> f64 {
    if values.is_empty() { f64::NAN } else { values.iter().sum::<f64>() / values.len() as f64 }
}

/// `np.nanpercentile(values, q, method='closest_observation')` as numpy 1.22–1.26 computes it
/// (the numpy nuPlan ran on): virtual index `n·q/100 − 1.5`; the lower neighbour is taken only
/// when the index is integral and even, otherwise the upper one. numpy 2 changed the parity rule;
/// the fixtures were produced with the 1.x rule (a 5-sample P90 picks the maximum).
pub fn nan_percentile_closest_observation(values: &[f64], q: f64) -> f64 {
    let mut sorted: Vec<f64> = non_nan(values).collect();
    if sorted.is_empty() {
        return f64::NAN;
    }
    sorted.sort_by(f64::total_cmp);
    let n = sorted.len();
    let index = n as f64 * (q / 100.0) - 1.0 - 0.5;
    let previous = index.floor();
    let gamma = index - previous;
    let chosen = if gamma == 0.0 && previous.rem_euclid(2.0) == 0.0 { previous } else { previous + 1.0 };
    let chosen = chosen.clamp(0.0, (n - 1) as f64) as usize;
    sorted[chosen]
}

/// The four summary statistics of within-bound metrics, named after the metric.
pub fn time_series_statistics(metric: &str, values: &[f64], kinds: &[StatisticType]) -> Vec<Statistic> {
    kinds
        .iter()
        .filter_map(|&kind| {
            let (name, value) = match kind {
                StatisticType::Max => (format!("max_{metric}"), nan_max(values)),
                StatisticType::Min => (format!("min_{metric}"), nan_min(values)),
                StatisticType::Mean => (format!("avg_{metric}"), nan_mean(values)),
                StatisticType::P90 => (format!("p90_{metric}"), nan_percentile_closest_observation(values, 90.0)),
                _ => return None,
            };
            Some(Statistic::new(name, kind, value))
        })
        .collect()
}

/// `np.round(x, decimals)`: scale, round half to even, unscale.
pub fn round_decimals(x: f64, decimals: i32) -> f64 {
    let scale = 10f64.powi(decimals);
    (x * scale).round_ties_even() / scale
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn percentile_uses_numpy_1x_closest_observation() {
        assert_eq!(nan_percentile_closest_observation(&[0.0, 0.0, 0.0, 0.0, 5.0], 90.0), 5.0);
        let v: Vec<f64> = (0..12).map(|i| i as f64).collect();
        // index 12·0.9 − 1.5 = 9.3 → upper neighbour.
        assert_eq!(nan_percentile_closest_observation(&v, 90.0), 10.0);
        // index 10·0.9 − 1.5 = 7.5 → upper neighbour; NaN is ignored.
        let mut w: Vec<f64> = (0..10).map(|i| i as f64).collect();
        w.push(f64::NAN);
        assert_eq!(nan_percentile_closest_observation(&w, 90.0), 8.0);
        assert_eq!(nan_percentile_closest_observation(&[3.0], 90.0), 3.0);
    }

    #[test]
    fn reductions_skip_nan() {
        let v = [1.0, f64::NAN, 3.0];
        assert_eq!(nan_max(&v), 3.0);
        assert_eq!(nan_min(&v), 1.0);
        assert_eq!(nan_mean(&v), 2.0);
        assert!(nan_mean(&[]).is_nan());
        assert_eq!(round_decimals(0.125, 2), 0.12);
        assert_eq!(round_decimals(-1.23456789, 4), -1.2346);
    }
}
