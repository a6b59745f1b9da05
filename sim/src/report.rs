//! Evaluation results: per-scenario records, the paper's tables, JSON/CSV files, shard merging.
//!
//! Every closed-loop run of one planner on one scenario yields a [`ScenarioResult`]. An
//! [`EvaluationReport`] collects them for one split, recomputes the per-planner aggregates and
//! prints them in the layout of the paper's Table 1 (metric means) and Table 2 (score per scenario
//! type). Reports of disjoint (or overlapping but consistent) shards merge into the report of the
//! whole split; see [`EvaluationReport::merge`].

use crate::history::{PlannerFaults, SimulationHistory};
use crate::metrics::MetricScores;
use crate::metrics::compliance::ComplianceResult;
use crate::scenario::{Scenario, ScenarioType};
use serde::{Deserialize, Serialize};
use std::collections::{BTreeMap, btree_map::Entry};
use std::fmt::{self, Write as _};
use std::path::{Path, PathBuf};

/// Version of the [`EvaluationReport`] JSON layout; readers refuse other versions.
pub const REPORT_SCHEMA_VERSION: u32 = 1;

/// Tables print fractions in [0, 1] as percentages, like the paper.
const PERCENT: f64 = 100.0;
const MS_PER_S: f64 = 1000.0;
/// Latency quantiles reported per scenario.
const MEDIAN_QUANTILE: f64 = 0.5;
const TAIL_QUANTILE: f64 = 0.99;

/// One scenario's outcome for one planner.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ScenarioResult {
    /// Scenario name.
    pub scenario: String,
    /// The scenario's type; `None` when untagged.
    pub scenario_type: Option<ScenarioType>,
    /// Planner name.
    pub planner: String,
    /// The run's closed-loop metric values, each in [0, 1].
    pub metrics: MetricScores,
    /// nuPlan's scenario score in [0, 1] ([`MetricScores::score`]).
    pub score: f64,
    /// Planner errors and refused trajectories during the run.
    pub faults: PlannerFaults,
    /// Planner wall time per call (ms): p50, p99, max.
    pub planning_ms_p50: f64,
    /// 99th percentile of the planner wall time per call (ms).
    pub planning_ms_p99: f64,
    /// Slowest planner call (ms).
    pub planning_ms_max: f64,
    /// The operator-command verdict of an instructed scenario (absent otherwise).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub compliance: Option<ComplianceResult>,
}

impl ScenarioResult {
    /// The record of one closed-loop run: the score is [`MetricScores::score`] and the latency
    /// figures come from `history.planning_time_s` (0 when the planner was never called).
    pub fn from_history(scenario: &Scenario, history: &SimulationHistory, metrics: MetricScores) -> ScenarioResult {
        let ms: Vec<f64> = history.planning_time_s.iter().map(|t| t * MS_PER_S).collect();
        ScenarioResult {
            scenario: scenario.name.clone(),
            scenario_type: scenario.scenario_type,
            planner: history.planner.clone(),
            metrics,
            score: metrics.score(),
            faults: history.faults.clone(),
            planning_ms_p50: quantile(&ms, MEDIAN_QUANTILE),
            planning_ms_p99: quantile(&ms, TAIL_QUANTILE),
            planning_ms_max: ms.iter().copied().fold(0.0, f64::max),
            compliance: None,
        }
    }

    fn key(&self) -> (&str, &str) {
        (&self.planner, &self.scenario)
    }
}

/// Quantile `q` ∈ [0, 1] with linear interpolation between order statistics (numpy's default);
/// 0 for an empty sample.
pub fn quantile(values: &[f64], q: f64) -> f64 {
    if values.is_empty() {
        return 0.0;
    }
    let mut v = values.to_vec();
    v.sort_by(f64::total_cmp);
    let pos = q.clamp(0.0, 1.0) * (v.len() - 1) as f64;
    let lo = pos.floor() as usize;
    let hi = pos.ceil() as usize;
    v[lo] + (pos - lo as f64) * (v[hi] - v[lo])
}

/// Fault and latency totals of one planner over its scenarios.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct FaultSummary {
    /// Iterations, over all scenarios, whose trajectory failed validation.
    pub invalid_trajectories: usize,
    /// Iterations, over all scenarios, where the planner returned an error.
    pub planner_errors: usize,
    /// Scenarios with at least one invalid trajectory or planner error.
    pub scenarios_with_faults: usize,
    /// Median over scenarios of the per-scenario median planning time (ms).
    pub planning_ms_p50: f64,
    /// Largest per-scenario p99 planning time (ms): an upper bound of the pooled p99, since no
    /// scenario has more than 1 % of its calls above it.
    pub planning_ms_p99: f64,
    /// Slowest planner call (ms).
    pub planning_ms_max: f64,
}

/// Aggregates of one planner over the scenarios it ran.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PlannerSummary {
    /// Planner name.
    pub planner: String,
    /// Scenarios it ran.
    pub num_scenarios: usize,
    /// Mean of the per-scenario scores, in [0, 1] (nuPlan's final score: the type-weighted mean
    /// of type means equals the plain mean over scenarios).
    pub score: f64,
    /// Mean of each metric over the scenarios, in [0, 1].
    pub metrics: MetricScores,
    /// Mean score per scenario type id (0–13); types without scenarios are absent.
    pub score_per_type: BTreeMap<usize, f64>,
    /// Number of scenarios per scenario type id.
    pub scenarios_per_type: BTreeMap<usize, usize>,
    /// Fault and latency totals.
    pub faults: FaultSummary,
}

impl PlannerSummary {
    /// Aggregates `results`, all of one planner; `None` when empty.
    fn from_results(results: &[&ScenarioResult]) -> Option<PlannerSummary> {
        let first = results.first()?;
        let n = results.len() as f64;
        let mean = |f: &dyn Fn(&ScenarioResult) -> f64| results.iter().map(|r| f(r)).sum::<f64>() / n;
        let metrics = MetricScores {
            drivable_area_compliance: mean(&|r| r.metrics.drivable_area_compliance),
            driving_direction_compliance: mean(&|r| r.metrics.driving_direction_compliance),
            ego_is_comfortable: mean(&|r| r.metrics.ego_is_comfortable),
            ego_progress_along_expert_route: mean(&|r| r.metrics.ego_progress_along_expert_route),
            no_ego_at_fault_collisions: mean(&|r| r.metrics.no_ego_at_fault_collisions),
            speed_limit_compliance: mean(&|r| r.metrics.speed_limit_compliance),
            time_to_collision_within_bound: mean(&|r| r.metrics.time_to_collision_within_bound),
            ego_is_making_progress: mean(&|r| r.metrics.ego_is_making_progress),
        };
        let mut type_sums: BTreeMap<usize, (f64, usize)> = BTreeMap::new();
        for r in results {
            if let Some(t) = r.scenario_type {
                let e = type_sums.entry(t.id()).or_default();
                e.0 += r.score;
                e.1 += 1;
            }
        }
        let p50s: Vec<f64> = results.iter().map(|r| r.planning_ms_p50).collect();
        let faults = FaultSummary {
            invalid_trajectories: results.iter().map(|r| r.faults.invalid_trajectories).sum(),
            planner_errors: results.iter().map(|r| r.faults.errors).sum(),
            scenarios_with_faults: results
                .iter()
                .filter(|r| r.faults.errors > 0 || r.faults.invalid_trajectories > 0)
                .count(),
            planning_ms_p50: quantile(&p50s, MEDIAN_QUANTILE),
            planning_ms_p99: results.iter().map(|r| r.planning_ms_p99).fold(0.0, f64::max),
            planning_ms_max: results.iter().map(|r| r.planning_ms_max).fold(0.0, f64::max),
        };
        Some(PlannerSummary {
            planner: first.planner.clone(),
            num_scenarios: results.len(),
            score: mean(&|r| r.score),
            metrics,
            score_per_type: type_sums.iter().map(|(&t, &(sum, k))| (t, sum / k as f64)).collect(),
            scenarios_per_type: type_sums.iter().map(|(&t, &(_, k))| (t, k)).collect(),
            faults,
        })
    }
}

/// The results of one or more planners on one split, with per-planner aggregates.
///
/// # JSON schema (`schema_version` 1)
/// ```text
/// {
///   "schema_version": 1,
///   "split": "hard20",                      // name of the evaluated split
///   "planners": [                            // sorted by planner name
///     {
///       "planner": "pdm-closed",
///       "num_scenarios": 280,
///       "score": 0.6418,                     // mean per-scenario score, in [0, 1]
///       "metrics": {                         // mean of each metric over the scenarios, in [0, 1]
///         "drivable_area_compliance": 0.95, "driving_direction_compliance": 0.99,
///         "ego_is_comfortable": 0.77, "ego_progress_along_expert_route": 0.68,
///         "no_ego_at_fault_collisions": 0.88, "speed_limit_compliance": 0.99,
///         "time_to_collision_within_bound": 0.73, "ego_is_making_progress": 0.97
///       },
///       "score_per_type": { "0": 0.87, ..., "13": 0.72 },   // type id -> mean score
///       "scenarios_per_type": { "0": 20, ..., "13": 20 },   // type id -> scenario count
///       "faults": {
///         "invalid_trajectories": 0,         // iterations, summed over scenarios
///         "planner_errors": 0,               // iterations, summed over scenarios
///         "scenarios_with_faults": 0,
///         "planning_ms_p50": 3.1,            // median of per-scenario medians
///         "planning_ms_p99": 9.8,            // max of per-scenario p99s (upper bound)
///         "planning_ms_max": 14.2            // slowest call
///       }
///     }
///   ],
///   "scenarios": [                           // sorted by (planner, scenario)
///     {
///       "scenario": "gen-000123", "scenario_type": "stopping_with_lead",  // or null
///       "planner": "pdm-closed",
///       "metrics": { ...the eight metric values of this run... },
///       "score": 0.81,
///       "faults": { "errors": 0, "invalid_trajectories": 0 },
///       "planning_ms_p50": 3.0, "planning_ms_p99": 8.7, "planning_ms_max": 9.1
///     }
///   ]
/// }
/// ```
/// The aggregates are always recomputed from `scenarios` when a report is built, read or
/// merged; the stored ones are for other readers.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EvaluationReport {
    /// JSON layout version, [`REPORT_SCHEMA_VERSION`].
    pub schema_version: u32,
    /// Name of the evaluated split (or scenario directory).
    pub split: String,
    /// Per-planner aggregates, sorted by planner name.
    pub planners: Vec<PlannerSummary>,
    /// Every result, sorted by (planner, scenario), each pair once.
    pub scenarios: Vec<ScenarioResult>,
}

/// A report that could not be built, read, merged or written.
#[derive(Debug, thiserror::Error)]
pub enum ReportError {
    /// The file could not be read or written.
    #[error("{path}: {source}")]
    Io {
        /// The report file.
        path: PathBuf,
        /// The underlying error.
        source: std::io::Error,
    },
    /// The file is not report JSON, or the report could not be serialised.
    #[error("{path}: not an evaluation report: {source}")]
    Json {
        /// The report file.
        path: PathBuf,
        /// The underlying error.
        source: serde_json::Error,
    },
    /// The file's `schema_version` is not [`REPORT_SCHEMA_VERSION`].
    #[error("{path}: report schema version {found} is not supported (expected {REPORT_SCHEMA_VERSION})")]
    SchemaVersion {
        /// The report file.
        path: PathBuf,
        /// The file's schema version.
        found: u32,
    },
    /// Shards of different splits were merged.
    #[error("shard {shard} is of split {found:?}, expected {expected:?}")]
    SplitMismatch {
        /// Index of the offending shard, in merge order.
        shard: usize,
        /// Split of the first shard.
        expected: String,
        /// Split of this shard.
        found: String,
    },
    /// A (planner, scenario) pair has two different results.
    #[error(
        "planner {planner:?} on scenario {scenario:?} has two different results{}",
        .shard.map(|s| format!(" (second one in shard {s})")).unwrap_or_default()
    )]
    ConflictingDuplicate {
        /// Index of the shard (in merge order) that brought the second result; `None` when
        /// both came in one list of results.
        shard: Option<usize>,
        /// Planner name.
        planner: String,
        /// Scenario name.
        scenario: String,
    },
    /// [`EvaluationReport::merge`] got no reports.
    #[error("no shards to merge")]
    NoShards,
    /// A result holds a NaN or infinite value, which JSON cannot hold.
    #[error("planner {planner:?} on scenario {scenario:?} has non-finite values")]
    NonFinite {
        /// Planner name.
        planner: String,
        /// Scenario name.
        scenario: String,
    },
}

impl EvaluationReport {
    /// Builds the report of `results`; errors when a (planner, scenario) pair occurs twice with
    /// different content (identical duplicates are dropped) or a value is not finite (JSON
    /// cannot hold it).
    pub fn new(split: impl Into<String>, results: Vec<ScenarioResult>) -> Result<EvaluationReport, ReportError> {
        let mut unique: BTreeMap<(String, String), ScenarioResult> = BTreeMap::new();
        insert_results(&mut unique, results, None)?;
        Ok(Self::from_unique(split.into(), unique))
    }

    fn from_unique(split: String, unique: BTreeMap<(String, String), ScenarioResult>) -> EvaluationReport {
        // Sorted by (planner, scenario): the report does not depend on how the work was sharded.
        let scenarios: Vec<ScenarioResult> = unique.into_values().collect();
        let mut planners = Vec::new();
        let mut start = 0;
        while start < scenarios.len() {
            let name = &scenarios[start].planner;
            let end = start + scenarios[start..].iter().take_while(|r| &r.planner == name).count();
            let group: Vec<&ScenarioResult> = scenarios[start..end].iter().collect();
            planners.extend(PlannerSummary::from_results(&group));
            start = end;
        }
        EvaluationReport { schema_version: REPORT_SCHEMA_VERSION, split, planners, scenarios }
    }

    /// The same results with every planner named `from` renamed `to` (the aggregates follow),
    /// e.g. a stack run named after the configuration that actually ran. Errors like
    /// [`Self::new`] when the new name collides with another planner's results.
    pub fn renamed(self, from: &str, to: &str) -> Result<EvaluationReport, ReportError> {
        let results = self
            .scenarios
            .into_iter()
            .map(|mut r| {
                if r.planner == from {
                    r.planner = to.to_string();
                }
                r
            })
            .collect();
        Self::new(self.split, results)
    }

    /// Joins shard reports of one split into one: results are deduplicated by (planner,
    /// scenario), and the aggregates are recomputed. Errors when the splits differ, when the
    /// same key has different content, or when there is nothing to merge.
    pub fn merge(shards: impl IntoIterator<Item = EvaluationReport>) -> Result<EvaluationReport, ReportError> {
        let mut split: Option<String> = None;
        let mut unique = BTreeMap::new();
        for (shard, report) in shards.into_iter().enumerate() {
            match &split {
                None => split = Some(report.split.clone()),
                Some(s) if *s != report.split => {
                    return Err(ReportError::SplitMismatch { shard, expected: s.clone(), found: report.split });
                }
                Some(_) => {}
            }
            insert_results(&mut unique, report.scenarios, Some(shard))?;
        }
        let split = split.ok_or(ReportError::NoShards)?;
        Ok(Self::from_unique(split, unique))
    }

    /// Reads a report JSON file; the aggregates are recomputed from its scenarios.
    pub fn read(path: &Path) -> Result<EvaluationReport, ReportError> {
        let p = || path.to_path_buf();
        let bytes = std::fs::read(path).map_err(|source| ReportError::Io { path: p(), source })?;
        #[derive(Deserialize)]
        struct Header {
            schema_version: u32,
        }
        let h: Header = serde_json::from_slice(&bytes).map_err(|source| ReportError::Json { path: p(), source })?;
        if h.schema_version != REPORT_SCHEMA_VERSION {
            return Err(ReportError::SchemaVersion { path: p(), found: h.schema_version });
        }
        let r: EvaluationReport =
            serde_json::from_slice(&bytes).map_err(|source| ReportError::Json { path: p(), source })?;
        EvaluationReport::new(r.split, r.scenarios)
    }

    /// Writes the report as pretty-printed JSON.
    pub fn write_json(&self, path: &Path) -> Result<(), ReportError> {
        let p = || path.to_path_buf();
        let bytes = serde_json::to_vec_pretty(self).map_err(|source| ReportError::Json { path: p(), source })?;
        std::fs::write(path, bytes).map_err(|source| ReportError::Io { path: p(), source })
    }

    /// Writes one CSV row per (planner, scenario) with every metric, the score, the faults and
    /// the latency figures.
    pub fn write_csv(&self, path: &Path) -> Result<(), ReportError> {
        std::fs::write(path, self.to_csv()).map_err(|source| ReportError::Io { path: path.to_path_buf(), source })
    }

    /// The CSV text of [`EvaluationReport::write_csv`] (header line first).
    pub fn to_csv(&self) -> String {
        let mut out = String::from(
            "planner,scenario,scenario_type_id,scenario_type,score,drivable_area_compliance,\
             driving_direction_compliance,ego_is_comfortable,ego_progress_along_expert_route,\
             no_ego_at_fault_collisions,speed_limit_compliance,time_to_collision_within_bound,\
             ego_is_making_progress,planner_errors,invalid_trajectories,planning_ms_p50,planning_ms_p99,\
             planning_ms_max\n",
        );
        for r in &self.scenarios {
            let m = &r.metrics;
            let (type_id, type_name) =
                r.scenario_type.map_or((String::new(), String::new()), |t| (t.id().to_string(), t.name().to_string()));
            // Writing to a String cannot fail.
            let _ = writeln!(
                out,
                "{},{},{type_id},{type_name},{},{},{},{},{},{},{},{},{},{},{},{},{},{}",
                csv_field(&r.planner),
                csv_field(&r.scenario),
                r.score,
                m.drivable_area_compliance,
                m.driving_direction_compliance,
                m.ego_is_comfortable,
                m.ego_progress_along_expert_route,
                m.no_ego_at_fault_collisions,
                m.speed_limit_compliance,
                m.time_to_collision_within_bound,
                m.ego_is_making_progress,
                r.faults.errors,
                r.faults.invalid_trajectories,
                r.planning_ms_p50,
                r.planning_ms_p99,
                r.planning_ms_max,
            );
        }
        out
    }

    /// The aggregates of the planner with this name, if it is in the report.
    pub fn planner(&self, name: &str) -> Option<&PlannerSummary> {
        self.planners.iter().find(|p| p.planner == name)
    }

    /// Table 1 of the paper: one row per planner, metric means ×100.
    pub fn table_metrics(&self) -> String {
        let header = ["Planner", "N", "Score", "Drivable", "Direct.", "Comf.", "Prog.", "Coll.", "Lim.", "TTC"];
        let rows = self
            .planners
            .iter()
            .map(|p| {
                let m = &p.metrics;
                let mut row = vec![p.planner.clone(), p.num_scenarios.to_string()];
                row.extend(
                    [
                        p.score,
                        m.drivable_area_compliance,
                        m.driving_direction_compliance,
                        m.ego_is_comfortable,
                        m.ego_progress_along_expert_route,
                        m.no_ego_at_fault_collisions,
                        m.speed_limit_compliance,
                        m.time_to_collision_within_bound,
                    ]
                    .map(percent),
                );
                row
            })
            .collect();
        format_table(&header.map(String::from), rows)
    }

    /// Table 2 of the paper: score ×100 per scenario type (columns 0–13, `-` where a planner ran
    /// no scenario of the type; the nuPlan columns are left out when only long-tail families
    /// ran), then the long-tail families that ran (14 and up), then a legend of the type names.
    pub fn table_per_type(&self) -> String {
        let ran = |t: &ScenarioType| self.planners.iter().any(|p| p.score_per_type.contains_key(&t.id()));
        let any_nuplan = ScenarioType::ALL.iter().any(ran);
        let any_long_tail = ScenarioType::LONG_TAIL.iter().any(ran);
        let types: Vec<ScenarioType> = ScenarioType::every()
            .filter(|t| if t.is_long_tail() { ran(t) } else { any_nuplan || !any_long_tail })
            .collect();
        let mut header = vec!["Planner".to_string()];
        header.extend(types.iter().map(|t| t.id().to_string()));
        let rows = self
            .planners
            .iter()
            .map(|p| {
                let mut row = vec![p.planner.clone()];
                row.extend(
                    types
                        .iter()
                        .map(|t| p.score_per_type.get(&t.id()).map_or_else(|| "-".to_string(), |&s| percent(s))),
                );
                row
            })
            .collect();
        let mut out = format_table(&header, rows);
        out.push_str("Scenario types:\n");
        for t in &types {
            let _ = writeln!(out, "  {:>2} {}", t.id(), t.name());
        }
        out
    }

    /// Per planner and command family (instructed scenarios only): success, time to comply
    /// p50 / p90 over the successes, comfort, at-fault collisions and the nuPlan score of the
    /// same runs (against the instructed expert). `misleading` counts a safe refusal as success.
    pub fn table_compliance(&self) -> String {
        let header = [
            "Planner",
            "Command",
            "N",
            "Success %",
            "Comply p50 s",
            "Comply p90 s",
            "Comfort",
            "At-fault coll.",
            "Score",
        ];
        let mut groups: BTreeMap<(String, String), Vec<&ScenarioResult>> = BTreeMap::new();
        for r in &self.scenarios {
            if let Some(c) = &r.compliance {
                groups.entry((r.planner.clone(), c.family.clone())).or_default().push(r);
            }
        }
        let rows = groups
            .into_iter()
            .map(|((planner, family), rs)| {
                let n = rs.len() as f64;
                let ok = rs.iter().filter(|r| r.compliance.as_ref().is_some_and(|c| c.complied)).count();
                let times: Vec<f64> =
                    rs.iter().filter_map(|r| r.compliance.as_ref().and_then(|c| c.time_to_comply_s)).collect();
                let q = |p: f64| if times.is_empty() { "-".to_string() } else { format!("{:.1}", quantile(&times, p)) };
                let comfort = rs.iter().map(|r| r.metrics.ego_is_comfortable).sum::<f64>() / n;
                let at_fault = rs.iter().filter(|r| r.metrics.no_ego_at_fault_collisions < 1.0).count();
                let score = rs.iter().map(|r| r.score).sum::<f64>() / n;
                vec![
                    planner,
                    family,
                    rs.len().to_string(),
                    format!("{:.1}", PERCENT * ok as f64 / n),
                    q(MEDIAN_QUANTILE),
                    q(0.9),
                    percent(comfort),
                    at_fault.to_string(),
                    percent(score),
                ]
            })
            .collect();
        format_table(&header.map(String::from), rows)
    }

    /// Per planner: fault counts and planning latency.
    pub fn table_faults(&self) -> String {
        let header = ["Planner", "Invalid traj.", "Errors", "Faulty scen.", "p50 ms", "p99 ms", "max ms"];
        let rows = self
            .planners
            .iter()
            .map(|p| {
                let f = &p.faults;
                vec![
                    p.planner.clone(),
                    f.invalid_trajectories.to_string(),
                    f.planner_errors.to_string(),
                    f.scenarios_with_faults.to_string(),
                    format!("{:.2}", f.planning_ms_p50),
                    format!("{:.2}", f.planning_ms_p99),
                    format!("{:.2}", f.planning_ms_max),
                ]
            })
            .collect();
        format_table(&header.map(String::from), rows)
    }
}

impl fmt::Display for EvaluationReport {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        writeln!(f, "Split {} ({} results)", self.split, self.scenarios.len())?;
        writeln!(f, "\nClosed-loop metrics (means x100)")?;
        f.write_str(&self.table_metrics())?;
        writeln!(f, "\nScore per scenario type (x100)")?;
        f.write_str(&self.table_per_type())?;
        writeln!(f, "\nFaults and planning latency")?;
        f.write_str(&self.table_faults())?;
        if self.scenarios.iter().any(|r| r.compliance.is_some()) {
            writeln!(f, "\nOperator-command compliance (instructed scenarios)")?;
            f.write_str(&self.table_compliance())?;
        }
        Ok(())
    }
}

/// Adds `results` to `unique`, refusing conflicting duplicates and non-finite values.
fn insert_results(
    unique: &mut BTreeMap<(String, String), ScenarioResult>,
    results: Vec<ScenarioResult>,
    shard: Option<usize>,
) -> Result<(), ReportError> {
    for r in results {
        if !is_finite(&r) {
            return Err(ReportError::NonFinite { planner: r.planner, scenario: r.scenario });
        }
        let (planner, scenario) = r.key();
        match unique.entry((planner.to_string(), scenario.to_string())) {
            Entry::Vacant(e) => {
                e.insert(r);
            }
            Entry::Occupied(e) => {
                if *e.get() != r {
                    return Err(ReportError::ConflictingDuplicate { shard, planner: r.planner, scenario: r.scenario });
                }
            }
        }
    }
    Ok(())
}

fn is_finite(r: &ScenarioResult) -> bool {
    let m = &r.metrics;
    [
        r.score,
        m.drivable_area_compliance,
        m.driving_direction_compliance,
        m.ego_is_comfortable,
        m.ego_progress_along_expert_route,
        m.no_ego_at_fault_collisions,
        m.speed_limit_compliance,
        m.time_to_collision_within_bound,
        m.ego_is_making_progress,
        r.planning_ms_p50,
        r.planning_ms_p99,
        r.planning_ms_max,
        r.compliance.as_ref().and_then(|c| c.time_to_comply_s).unwrap_or(0.0),
    ]
    .iter()
    .all(|v| v.is_finite())
}

fn percent(v: f64) -> String {
    format!("{:.2}", v * PERCENT)
}

/// Quotes a CSV field when it holds a separator, a quote or a line break (RFC 4180).
fn csv_field(s: &str) -> String {
    if s.contains([',', '"', '\n', '\r']) { format!("\"{}\"", s.replace('"', "\"\"")) } else { s.to_string() }
}

/// Aligned plain-text table: first column left-aligned, the others right-aligned.
fn format_table(header: &[String], rows: Vec<Vec<String>>) -> String {
    let mut widths: Vec<usize> = header.iter().map(|h| h.chars().count()).collect();
    for row in &rows {
        for (w, cell) in widths.iter_mut().zip(row) {
            *w = (*w).max(cell.chars().count());
        }
    }
    let mut out = String::new();
    let line = |out: &mut String, cells: &[String]| {
        for (i, (cell, w)) in cells.iter().zip(&widths).enumerate() {
            let _ = if i == 0 { write!(out, "{cell:<w$}") } else { write!(out, "  {cell:>w$}") };
        }
        out.push('\n');
    };
    line(&mut out, header);
    let total: usize = widths.iter().sum::<usize>() + 2 * widths.len().saturating_sub(1);
    out.push_str(&"-".repeat(total));
    out.push('\n');
    for row in &rows {
        line(&mut out, row);
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn metrics(progress: f64, ttc: f64, coll: f64) -> MetricScores {
        MetricScores {
            drivable_area_compliance: 1.0,
            driving_direction_compliance: 1.0,
            ego_is_comfortable: 1.0,
            ego_progress_along_expert_route: progress,
            no_ego_at_fault_collisions: coll,
            speed_limit_compliance: 1.0,
            time_to_collision_within_bound: ttc,
            ego_is_making_progress: 1.0,
        }
    }

    fn result(planner: &str, scenario: &str, t: ScenarioType, m: MetricScores, p99: f64) -> ScenarioResult {
        ScenarioResult {
            scenario: scenario.to_string(),
            scenario_type: Some(t),
            planner: planner.to_string(),
            metrics: m,
            score: m.score(),
            faults: PlannerFaults { errors: usize::from(p99 > 10.0), invalid_trajectories: 1 },
            planning_ms_p50: p99 / 2.0,
            planning_ms_p99: p99,
            planning_ms_max: p99 + 1.0,
            compliance: None,
        }
    }

    fn synthetic() -> Vec<ScenarioResult> {
        vec![
            result("idm", "s0", ScenarioType::StartingLeftTurn, metrics(1.0, 1.0, 1.0), 4.0),
            result("idm", "s1", ScenarioType::StartingLeftTurn, metrics(0.5, 0.0, 1.0), 6.0),
            result("idm", "s2", ScenarioType::ChangingLane, metrics(1.0, 1.0, 0.0), 12.0),
            result("pdm", "s0", ScenarioType::StartingLeftTurn, metrics(1.0, 1.0, 1.0), 2.0),
            result("pdm", "s2", ScenarioType::ChangingLane, metrics(0.25, 1.0, 1.0), 3.0),
        ]
    }

    #[test]
    fn renaming_a_planner_moves_its_results_and_aggregates() {
        let report =
            EvaluationReport::new("test", synthetic()).unwrap().renamed("idm", "stack-gameformer-only").unwrap();
        let names: Vec<&str> = report.planners.iter().map(|p| p.planner.as_str()).collect();
        assert_eq!(names, ["pdm", "stack-gameformer-only"]);
        assert_eq!(report.planner("stack-gameformer-only").unwrap().num_scenarios, 3);
        assert!(report.planner("idm").is_none());
        // Onto a planner that has a different result for the same scenario: refused.
        assert!(EvaluationReport::new("test", synthetic()).unwrap().renamed("idm", "pdm").is_err());
    }

    #[test]
    fn aggregation_math() {
        let report = EvaluationReport::new("test", synthetic()).unwrap();
        assert_eq!(report.planners.iter().map(|p| p.planner.as_str()).collect::<Vec<_>>(), ["idm", "pdm"]);
        let idm = report.planner("idm").unwrap();
        assert_eq!(idm.num_scenarios, 3);
        // Scores: s0 = 1, s1 = (5·0.5 + 5·0 + 4 + 2)/16 = 8.5/16, s2 = 0 (at-fault collision).
        let s1 = 8.5 / 16.0;
        assert!((idm.score - (1.0 + s1) / 3.0).abs() < 1e-12);
        assert!((idm.metrics.ego_progress_along_expert_route - 2.5 / 3.0).abs() < 1e-12);
        assert!((idm.metrics.no_ego_at_fault_collisions - 2.0 / 3.0).abs() < 1e-12);
        assert!((idm.score_per_type[&0] - (1.0 + s1) / 2.0).abs() < 1e-12);
        assert_eq!(idm.score_per_type[&12], 0.0);
        assert_eq!(idm.scenarios_per_type[&0], 2);
        assert!(!idm.score_per_type.contains_key(&5));
        assert_eq!(idm.faults.invalid_trajectories, 3);
        assert_eq!(idm.faults.planner_errors, 1);
        assert_eq!(idm.faults.scenarios_with_faults, 3);
        assert_eq!(idm.faults.planning_ms_p50, 3.0);
        assert_eq!(idm.faults.planning_ms_p99, 12.0);
        assert_eq!(idm.faults.planning_ms_max, 13.0);
        let table = report.table_metrics();
        assert!(table.contains(&format!("{:.2}", 100.0 * (1.0 + s1) / 3.0)), "{table}");
        let per_type = report.table_per_type();
        assert!(per_type.contains("12 changing_lane"), "{per_type}");
        let pdm_row = per_type.lines().find(|l| l.starts_with("pdm")).unwrap();
        assert_eq!(pdm_row.split_whitespace().filter(|c| *c == "-").count(), 12, "{pdm_row}");
    }

    #[test]
    fn quantile_interpolates() {
        assert_eq!(quantile(&[], 0.5), 0.0);
        assert_eq!(quantile(&[3.0, 1.0, 2.0], 0.5), 2.0);
        assert!((quantile(&[0.0, 10.0], 0.99) - 9.9).abs() < 1e-12);
        assert_eq!(quantile(&[4.0, 1.0], 1.0), 4.0);
    }

    #[test]
    fn merged_shards_equal_unsharded_report() {
        let all = synthetic();
        let whole = EvaluationReport::new("test", all.clone()).unwrap();
        // Shards overlap on one identical result and list results in another order.
        let a = EvaluationReport::new("test", vec![all[4].clone(), all[0].clone(), all[2].clone()]).unwrap();
        let b = EvaluationReport::new("test", vec![all[3].clone(), all[1].clone(), all[2].clone()]).unwrap();
        let merged = EvaluationReport::merge([a, b]).unwrap();
        assert_eq!(merged, whole);
    }

    #[test]
    fn json_round_trip_through_files() {
        let dir = std::env::temp_dir().join(format!("asyncdriver-report-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("r.json");
        let report = EvaluationReport::new("test", synthetic()).unwrap();
        report.write_json(&path).unwrap();
        assert_eq!(EvaluationReport::read(&path).unwrap(), report);
        let csv = report.to_csv();
        assert_eq!(csv.lines().count(), 1 + report.scenarios.len());
        let header_cols = csv.lines().next().unwrap().split(',').count();
        assert!(csv.lines().all(|l| l.split(',').count() == header_cols));
        assert!(csv.contains("idm,s2,12,changing_lane,0,"));
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn conflicting_duplicates_and_split_mismatch_are_errors() {
        let all = synthetic();
        let mut changed = all[0].clone();
        changed.metrics.ego_is_comfortable = 0.0;
        changed.score = changed.metrics.score();
        let a = EvaluationReport::new("test", vec![all[0].clone()]).unwrap();
        let b = EvaluationReport::new("test", vec![changed.clone()]).unwrap();
        assert!(matches!(
            EvaluationReport::merge([a.clone(), b]),
            Err(ReportError::ConflictingDuplicate { shard: Some(1), .. })
        ));
        assert!(matches!(
            EvaluationReport::new("test", vec![all[0].clone(), changed]),
            Err(ReportError::ConflictingDuplicate { shard: None, .. })
        ));
        let other = EvaluationReport::new("val14", vec![all[1].clone()]).unwrap();
        assert!(matches!(EvaluationReport::merge([a, other]), Err(ReportError::SplitMismatch { shard: 1, .. })));
        assert!(matches!(EvaluationReport::merge(Vec::new()), Err(ReportError::NoShards)));
        let mut nan = all[1].clone();
        nan.score = f64::NAN;
        assert!(matches!(EvaluationReport::new("test", vec![nan]), Err(ReportError::NonFinite { .. })));
    }

    #[test]
    fn csv_quotes_separators() {
        assert_eq!(csv_field("a,b"), "\"a,b\"");
        assert_eq!(csv_field("say \"hi\""), "\"say \"\"hi\"\"\"");
        assert_eq!(csv_field("plain"), "plain");
    }
}
