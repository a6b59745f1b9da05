//! Open-loop comparisons of each planned trajectory with the expert's future:
//! `planner_expert_average_l2_error_within_bound` (ADE), `planner_expert_final_l2_error_within_bound`
//! (FDE), `planner_expert_average_heading_error_within_bound` (AHE),
//! `planner_expert_final_heading_error_within_bound` (FHE) and `planner_miss_rate_within_bound`
//! (share of frames whose maximum displacement exceeds a per-horizon threshold).
//!
//! Every sampled frame's plan is interpolated at the expert's sampled timestamps up to the longest
//! horizon and compared with the expert's box centre poses; errors are averaged over the first
//! `h` comparison steps (or taken at the `h`-th) for each horizon `h`.

use super::statistics::{Statistic, StatisticType, mean};
use crate::geometry::{Pose, wrap_angle};
use crate::state::{EgoState, VehicleParameters};
use crate::trajectory::Trajectory;
use serde::{Deserialize, Serialize};

/// Comparison horizons (s). This and the constants below are nuPlan's configuration values.
pub const COMPARISON_HORIZONS_S: [usize; 3] = [3, 5, 8];
/// Rate (Hz) at which planned and expert poses are compared.
pub const COMPARISON_FREQUENCY_HZ: usize = 1;
/// Bound on the ADE, the mean over frames and horizons (m).
pub const MAX_AVERAGE_L2_ERROR: f64 = 8.0;
/// Bound on the FDE, averaged likewise (m).
pub const MAX_FINAL_L2_ERROR: f64 = 8.0;
/// Bound on the AHE, averaged likewise (rad).
pub const MAX_AVERAGE_HEADING_ERROR: f64 = 0.8;
/// Bound on the FHE, averaged likewise (rad).
pub const MAX_FINAL_HEADING_ERROR: f64 = 0.8;
/// Maximum-displacement threshold (m) per horizon of [`COMPARISON_HORIZONS_S`] above which a
/// frame counts as a miss.
pub const MISS_RATE_DISPLACEMENT_THRESHOLDS: [f64; 3] = [6.0, 8.0, 16.0];
/// Largest acceptable miss rate per horizon.
pub const MAX_MISS_RATE: f64 = 0.3;

/// Error matrices, `[horizon][frame]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PlannerExpertErrors {
    /// The horizons (s), one per matrix row.
    pub horizons: Vec<usize>,
    /// Mean displacement over the first `h` comparison steps (m).
    pub average_displacement: Vec<Vec<f64>>,
    /// Largest displacement over the first `h` comparison steps (m); the miss-rate input.
    pub maximum_displacement: Vec<Vec<f64>>,
    /// Displacement at the `h`-th comparison step (m).
    pub final_displacement: Vec<Vec<f64>>,
    /// Mean absolute heading difference over the first `h` comparison steps (rad).
    pub average_heading: Vec<Vec<f64>>,
    /// Absolute heading difference at the `h`-th comparison step (rad).
    pub final_heading: Vec<Vec<f64>>,
}

/// Computes the error matrices.
///
/// `plans`: the trajectory planned at each sampled frame `[f]`; `expert`: the expert states at
/// the sampled frames followed by its future after the last one (nuPlan concatenates the sampled
/// expert trajectory with `get_ego_future_trajectory`); `horizons` in seconds, `frequency` in Hz.
pub fn planner_expert_errors(
    plans: &[Trajectory],
    expert: &[EgoState],
    horizons: &[usize],
    frequency: usize,
    vehicle: &VehicleParameters,
) -> PlannerExpertErrors {
    let max_h = horizons.iter().copied().max().unwrap_or(0);
    let expert_poses: Vec<Pose> = expert.iter().map(|s| s.center(vehicle)).collect();
    let expert_traj = Trajectory::new(expert.to_vec());
    let frames = plans.len();
    let zeros = || vec![vec![0.0; frames]; horizons.len()];
    let mut out = PlannerExpertErrors {
        horizons: horizons.to_vec(),
        average_displacement: zeros(),
        maximum_displacement: zeros(),
        final_displacement: zeros(),
        average_heading: zeros(),
        final_heading: zeros(),
    };
    for (f, plan) in plans.iter().enumerate() {
        // nuPlan offsets the frame index by the horizon in seconds (exact at 1 Hz comparisons).
        let last = (f + max_h).min(expert.len().saturating_sub(1));
        let mut planned: Vec<Pose> = expert[f.min(last)..=last]
            .iter()
            .filter(|s| s.time_s <= plan.end_time())
            .map(|s| plan.state_at(s.time_s).center(vehicle))
            .collect();
        let reference: Vec<Pose> = if planned.len() < max_h + 1 {
            // The plan ends before the horizon: compare its last state with the expert at that time.
            if let Some(end) = plan.states.last() {
                planned.push(end.center(vehicle));
            }
            let mut r: Vec<Pose> = expert_poses[(f + 1).min(last + 1)..(f + max_h).min(expert_poses.len())].to_vec();
            r.push(expert_traj.state_at(plan.end_time()).center(vehicle));
            r
        } else {
            expert_poses[f + 1..=last].to_vec()
        };
        let pairs: Vec<(&Pose, &Pose)> = planned.iter().skip(1).zip(&reference).collect();
        let displacement: Vec<f64> = pairs.iter().map(|(a, b)| (a.x - b.x).hypot(a.y - b.y)).collect();
        let heading: Vec<f64> = pairs.iter().map(|(a, b)| wrap_angle(a.heading - b.heading).abs()).collect();
        for (hi, &h) in horizons.iter().enumerate() {
            let n = (h / frequency.max(1)).min(displacement.len());
            if n == 0 {
                continue;
            }
            out.average_displacement[hi][f] = mean(&displacement[..n]);
            out.maximum_displacement[hi][f] = displacement[..n].iter().copied().fold(f64::NEG_INFINITY, f64::max);
            out.final_displacement[hi][f] = displacement[n - 1];
            out.average_heading[hi][f] = mean(&heading[..n]);
            out.final_heading[hi][f] = heading[n - 1];
        }
    }
    out
}

/// nuPlan's open-loop statistic list for one error matrix: MEAN per horizon, BOOLEAN (overall
/// mean ≤ threshold), MEAN over all horizons.
pub fn open_loop_statistics(
    label: &str,
    metric: &str,
    horizons: &[usize],
    values: &[Vec<f64>],
    threshold: f64,
) -> Vec<Statistic> {
    let mut stats: Vec<Statistic> = horizons
        .iter()
        .zip(values)
        .map(|(h, row)| Statistic::new(format!("{label}_horizon_{h}"), StatisticType::Mean, mean(row)))
        .collect();
    let all: Vec<f64> = values.iter().flatten().copied().collect();
    let overall = mean(&all);
    stats.push(Statistic::boolean(metric, overall <= threshold));
    stats.push(Statistic::new(format!("avg_{label}_over_all_horizons"), StatisticType::Mean, overall));
    stats
}

/// Miss rate per horizon and whether all stay within `max_miss_rate`.
pub fn miss_rate_statistics(errors: &PlannerExpertErrors, thresholds: &[f64], max_miss_rate: f64) -> Vec<Statistic> {
    let rates: Vec<f64> = errors
        .maximum_displacement
        .iter()
        .zip(thresholds)
        .map(|(row, &thr)| row.iter().filter(|&&e| e > thr).count() as f64 / row.len().max(1) as f64)
        .collect();
    let mut stats: Vec<Statistic> = errors
        .horizons
        .iter()
        .zip(&rates)
        .map(|(h, &r)| Statistic::new(format!("planner_miss_rate_horizon_{h}"), StatisticType::Ratio, r))
        .collect();
    stats.push(Statistic::boolean("planner_miss_rate_within_bound", rates.iter().all(|&r| r <= max_miss_rate)));
    stats
}
