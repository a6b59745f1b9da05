//! `ego_lane_change`: lane changes and the share that failed.
//!
//! A lane change starts when the corners, previously all in common or connected lane objects
//! (the initial lane), stop sharing one; it ends at the next step where they share one again. It
//! succeeds when that final lane is neither the initial lane nor one of its successors; it fails
//! when it returns, leaves the drivable area (all corners off-lane) or is still open at the end.

use super::statistics::{Statistic, StatisticType, mean};
use crate::map::{LaneId, Map};
use serde::{Deserialize, Serialize};
use std::collections::BTreeSet;

/// nuPlan's metric name; used in its statistic names (`number_of_ego_lane_change`, …).
pub const NAME: &str = "ego_lane_change";
/// Largest acceptable failed/total ratio.
pub const MAX_FAIL_RATE: f64 = 0.3;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
/// One lane change, from the step the corners stop sharing a lane object to the step they share
/// one again (or the end of the history).
pub struct LaneChange {
    /// History index of the first step whose corners no longer share a lane object.
    pub start_step: usize,
    /// Time (s) from `start_step` to the step that ends the change, or to the last sample when
    /// the change is still open.
    pub duration_s: f64,
    /// Whether the ego ended in a lane other than the initial one and its successors (see the
    /// module docs).
    pub success: bool,
}

/// `times_s`, `common_or_connected`: `[n]` (see [`super::route::LaneContext`]).
pub fn find_lane_changes(
    map: &Map,
    times_s: &[f64],
    common_or_connected: &[Option<BTreeSet<LaneId>>],
) -> Vec<LaneChange> {
    let mut out = Vec::new();
    // (start step, initial lane objects)
    let mut open: Option<(usize, BTreeSet<LaneId>)> = None;
    for i in 1..common_or_connected.len() {
        let current = &common_or_connected[i];
        match (&open, current) {
            (None, None) => {
                // A change only starts from a step where the corners shared a lane object.
                if let Some(initial) = &common_or_connected[i - 1]
                    && !initial.is_empty()
                {
                    open = Some((i, initial.clone()));
                }
            }
            (Some((start, initial)), Some(final_lane)) => {
                let success = if final_lane.is_empty() {
                    false
                } else {
                    let successors: BTreeSet<LaneId> =
                        initial.iter().flat_map(|&id| map.lane(id).successors.iter().copied()).collect();
                    !final_lane.iter().any(|id| initial.contains(id) || successors.contains(id))
                };
                out.push(LaneChange { start_step: *start, duration_s: times_s[i] - times_s[*start], success });
                open = None;
            }
            _ => {}
        }
    }
    if let (Some((start, _)), Some(&last)) = (open, times_s.last()) {
        out.push(LaneChange { start_step: start, duration_s: last - times_s[start], success: false });
    }
    out
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
/// Every lane change of a history and whether the failure rate is acceptable.
pub struct LaneChangeResult {
    /// Lane changes in order of their start.
    pub lane_changes: Vec<LaneChange>,
    /// `true` without lane changes, otherwise whether failed/total ≤ the `max_fail_rate` given
    /// to [`LaneChangeResult::new`].
    pub fail_rate_below_threshold: bool,
}

impl LaneChangeResult {
    /// Evaluates `lane_changes` against `max_fail_rate` (closed loop: [`MAX_FAIL_RATE`]).
    pub fn new(lane_changes: Vec<LaneChange>, max_fail_rate: f64) -> Self {
        let ok = lane_changes.is_empty() || max_fail_rate >= Self::failed_ratio_of(&lane_changes);
        Self { lane_changes, fail_rate_below_threshold: ok }
    }

    fn failed_ratio_of(changes: &[LaneChange]) -> f64 {
        changes.iter().filter(|c| !c.success).count() as f64 / changes.len() as f64
    }

    /// nuPlan's statistic list: COUNT and BOOLEAN without lane changes; otherwise COUNT, MAX and
    /// MEAN duration, RATIO failed, BOOLEAN.
    pub fn statistics(&self) -> Vec<Statistic> {
        let n = self.lane_changes.len();
        if n == 0 {
            return vec![
                Statistic::count(format!("number_of_{NAME}"), 0),
                Statistic::boolean(format!("{NAME}_fail_rate_below_threshold"), true),
            ];
        }
        let durations: Vec<f64> = self.lane_changes.iter().map(|c| c.duration_s).collect();
        vec![
            Statistic::count(format!("number_of_{NAME}"), n),
            Statistic::new(
                format!("max_{NAME}_duration"),
                StatisticType::Max,
                durations.iter().copied().fold(f64::NEG_INFINITY, f64::max),
            ),
            Statistic::new(format!("avg_{NAME}_duration"), StatisticType::Mean, mean(&durations)),
            Statistic::new(
                format!("ratio_of_failed_{NAME}"),
                StatisticType::Ratio,
                Self::failed_ratio_of(&self.lane_changes),
            ),
            Statistic::boolean(format!("{NAME}_fail_rate_below_threshold"), self.fail_rate_below_threshold),
        ]
    }
}
