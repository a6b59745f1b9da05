//! Runs nuplan-devkit's metric fixtures through our metrics (see
//! `asyncdriver_sim::metrics::conformance`). The fixtures live outside the repository:
//! `$ASYNCDRIVER_FIXTURES`, or `../shared/data/nuplan-metric-fixtures` next to the workspace.

use asyncdriver_sim::metrics::conformance::{FixtureOutcome, run_conformance};
use std::path::PathBuf;

fn fixture_dir() -> PathBuf {
    std::env::var_os("ASYNCDRIVER_FIXTURES")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../shared/data/nuplan-metric-fixtures"))
}

/// The fixtures of `../shared/data/nuplan-metric-fixtures` that match today. One that turns from
/// matched into skipped or mismatched fails the test; the skipped ones need nuPlan map queries
/// (the report names them) or, for `ego_is_comfortable`, compare nothing of the scene.
const MATCHED: [&str; 23] = [
    "ego_acceleration/ego_acceleration",
    "ego_expert_l2_error/ego_expert_l2_error",
    "ego_expert_l2_error_with_yaw/ego_expert_l2_error_with_yaw",
    "ego_expert_l2_error_with_yaw/ego_expert_l2_error_with_yaw_zero",
    "ego_jerk/ego_jerk",
    "ego_lat_acceleration/ego_lat_acceleration",
    "ego_lon_acceleration/ego_lon_acceleration",
    "ego_lon_jerk/ego_lon_jerk",
    "ego_mean_speed/ego_mean_speed",
    "ego_yaw_acceleration/ego_yaw_acceleration",
    "ego_yaw_rate/ego_yaw_rate",
    "no_ego_at_fault_collision/active_front_collision",
    "no_ego_at_fault_collision/active_rear_collision",
    "no_ego_at_fault_collision/no_collision",
    "no_ego_at_fault_collision/stopped_ego_collision",
    "planner_expert_average_heading_error_within_bound/low_average_heading_error",
    "planner_expert_average_l2_error_within_bound/high_average_l2_error",
    "planner_expert_final_heading_error_within_bound/low_final_heading_error",
    "planner_expert_final_l2_error_within_bound/high_final_l2_error",
    "planner_miss_rate_within_bound/high_miss_rate",
    "time_to_collision_within_bound/ego_stopped",
    "time_to_collision_within_bound/no_collisions",
    "time_to_collision_within_bound/no_relevant_tracks",
];

#[test]
fn nuplan_metric_fixtures_conform() {
    let dir = fixture_dir();
    if !dir.is_dir() {
        println!("skipping: nuPlan metric fixtures not found at {}", dir.display());
        return;
    }
    let mut report = Vec::new();
    let summary = run_conformance(&dir, &mut report).expect("fixtures must be readable");
    let text = String::from_utf8_lossy(&report);
    println!("{text}");
    assert_eq!(summary.mismatched, 0, "mismatching fixtures:\n{text}");
    assert_eq!(summary.uncovered, 0, "fixtures of metrics without coverage:\n{text}");
    for label in MATCHED {
        let outcome = summary.fixtures.iter().find(|(l, _)| l == label).map(|(_, o)| o);
        assert_eq!(outcome, Some(&FixtureOutcome::Matched), "{label} no longer matches:\n{text}");
    }
}
