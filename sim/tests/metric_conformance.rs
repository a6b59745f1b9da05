//! Runs nuplan-devkit's metric fixtures through our metrics (see
//! `asyncdriver_sim::metrics::conformance`). The fixtures live outside the repository:
//! `$ASYNCDRIVER_FIXTURES`, or `../shared/data/nuplan-metric-fixtures` next to the workspace.

use asyncdriver_sim::metrics::conformance::run_conformance;
use std::path::PathBuf;

fn fixture_dir() -> PathBuf {
    std::env::var_os("ASYNCDRIVER_FIXTURES")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../shared/data/nuplan-metric-fixtures"))
}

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
    assert!(summary.matched > 0, "no fixture was compared");
    assert_eq!(summary.mismatched, 0, "mismatching fixtures:\n{text}");
}
