//! Evaluation results: per-scenario records, tables, JSON/CSV, shard merging.
//!
//! (Tables and files are being written; [`ScenarioResult`] is the record every evaluation
//! produces.)

use crate::history::PlannerFaults;
use crate::metrics::MetricScores;
use crate::scenario::ScenarioType;
use serde::{Deserialize, Serialize};

/// One scenario's outcome for one planner.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ScenarioResult {
    pub scenario: String,
    pub scenario_type: Option<ScenarioType>,
    pub planner: String,
    pub metrics: MetricScores,
    pub score: f64,
    pub faults: PlannerFaults,
    /// Planner wall time per call (ms): p50, p99, max.
    pub planning_ms_p50: f64,
    pub planning_ms_p99: f64,
    pub planning_ms_max: f64,
}
