//! Conformance of our metrics with nuplan-devkit's own metric test scenes.
//!
//! A fixture directory holds one folder per metric (`<dir>/<metric>/<case>.json`). Each scene
//! gives the ego state and its future states (rear-axle pose, body-frame velocity and
//! acceleration, `time_us`), the tracked objects per step (`world`, `world_future_states`: box
//! centre pose, `[width, length]`, scalar speed), optionally the expert's states, the map name,
//! and the statistics nuPlan's Python computed (`expected`). The scene is turned into a history
//! the way nuplan-devkit's `testing_utils.setup_history` does (see [`load_fixture`]), the metric
//! named by the folder is computed, and every statistic is compared with the expected one.
//!
//! Metrics that need nuPlan map queries (lane containment, roadblocks, baselines, speed limits,
//! drivable area) cannot be answered without the nuPlan map and are reported as skipped, naming
//! the queries. Collisions and TTC depend on the map only through whether the ego's corners lie
//! in common or connected lanes (and, for TTC, whether its rear axle lies in an intersection);
//! those fixtures are computed under both extreme answers — always in lanes, never in lanes — and
//! compared only when both give the same statistics, which shows the result does not depend on
//! the map. Otherwise they are skipped with the steps where the answer matters.
//!
//! Every metric nuplan-devkit defines is listed in [`DEVKIT_METRICS`] under its devkit name; a
//! fixture folder naming any other metric is a gap in coverage ([`FixtureOutcome::Uncovered`]),
//! not a skip. Statistics are paired by type (`MAX`, `MIN`, … in order within a type), so a
//! reordered list still compares value with value; an expected time series that the metric did
//! not produce is a mismatch.
//!
//! Values are compared at the fixture's printed precision: within one unit of the last printed
//! decimal, values printed with fewer than two decimals read as two-decimal values
//! (nuplan-devkit's own fixture test uses `atol=1e-2`). Time series are compared as
//! nuplan-devkit does: rounded to two decimals, exactly.

use super::ego_expert_l2_error::{ego_expert_l2_error, ego_expert_l2_error_with_yaw};
use super::no_ego_at_fault_collisions::{CollisionResult, CollisionType, no_ego_at_fault_collisions};
use super::planner_expert::{self, PlannerExpertErrors};
use super::statistics::{Statistic, StatisticType, round_decimals};
use super::time_to_collision_within_bound::{TtcParams, time_to_collision};
use super::within_bound::Bounds;
use super::within_bound::WithinBoundResult;
use super::{
    ego_acceleration, ego_is_comfortable, ego_jerk, ego_lat_acceleration, ego_lat_jerk, ego_lon_acceleration,
    ego_lon_jerk, ego_mean_speed, ego_yaw_acceleration, ego_yaw_rate,
};
use crate::geometry::{Pose, wrap_angle};
use crate::state::{AgentKind, AgentState, EgoState, TrackedObject, VehicleParameters};
use crate::trajectory::Trajectory;
use serde_json::Value;
use std::io::Write;
use std::path::{Path, PathBuf};

/// Microseconds per second (fixture times are integer microseconds).
const US_PER_S: f64 = 1e6;
/// Fewest decimals a value is compared at (nuplan-devkit's fixture test uses `atol=1e-2`).
const MIN_DECIMALS: i32 = 2;
/// Decimals nuplan-devkit rounds time series to before comparing.
const TIME_SERIES_DECIMALS: i32 = 2;
/// Size nuPlan gives a box without a `size` field ([width, length], m).
const DEFAULT_BOX_SIZE: [f64; 2] = [0.5, 0.5];
/// `MockAbstractScenario` defaults, used when a scene has no future states.
const MOCK_INITIAL_TIME_US: f64 = 1_621_641_671_099.0;
const MOCK_TIME_STEP_S: f64 = 0.5;
const MOCK_FUTURE_ITERATIONS: usize = 10;
/// nuplan-devkit's `SimplePlanner` as `setup_history` configures it for every sample.
const SIMPLE_PLANNER_HORIZON_S: f64 = 10.0;
const SIMPLE_PLANNER_SAMPLING_S: f64 = 1.0;
const SIMPLE_PLANNER_MAX_VELOCITY: f64 = 5.0;

/// Every metric nuplan-devkit defines (`nuplan/planning/metrics/evaluation_metrics/common` and
/// `scenario_dependent`), by the name of its module there; each has a module of the same name in
/// [`super`]. The devkit's fixture folder for `no_ego_at_fault_collisions` is named
/// `no_ego_at_fault_collision` ([`devkit_metric_of_folder`]).
pub const DEVKIT_METRICS: [&str; 26] = [
    "drivable_area_compliance",
    "driving_direction_compliance",
    "ego_acceleration",
    "ego_expert_l2_error",
    "ego_expert_l2_error_with_yaw",
    "ego_is_comfortable",
    "ego_is_making_progress",
    "ego_jerk",
    "ego_lane_change",
    "ego_lat_acceleration",
    "ego_lat_jerk",
    "ego_lon_acceleration",
    "ego_lon_jerk",
    "ego_mean_speed",
    "ego_progress_along_expert_route",
    "ego_stop_at_stop_line",
    "ego_yaw_acceleration",
    "ego_yaw_rate",
    "no_ego_at_fault_collisions",
    "planner_expert_average_heading_error_within_bound",
    "planner_expert_average_l2_error_within_bound",
    "planner_expert_final_heading_error_within_bound",
    "planner_expert_final_l2_error_within_bound",
    "planner_miss_rate_within_bound",
    "speed_limit_compliance",
    "time_to_collision_within_bound",
];

/// The devkit metric a fixture folder holds scenes of, if it is one.
pub fn devkit_metric_of_folder(folder: &str) -> Option<&'static str> {
    let name = if folder == "no_ego_at_fault_collision" { "no_ego_at_fault_collisions" } else { folder };
    DEVKIT_METRICS.iter().copied().find(|&m| m == name)
}

/// Why the runner could not proceed (a fixture it cannot read is an error, not a mismatch).
#[derive(Debug, thiserror::Error)]
pub enum ConformanceError {
    /// A fixture directory or file could not be read.
    #[error("{path}: {source}")]
    Io {
        /// The directory or file.
        path: PathBuf,
        /// The underlying error.
        source: std::io::Error,
    },
    /// A fixture file is not JSON, even after Python's `Infinity`/`NaN` literals are replaced.
    #[error("{path}: invalid JSON: {source}")]
    Json {
        /// The fixture file.
        path: PathBuf,
        /// The parser's error.
        source: serde_json::Error,
    },
    /// A fixture parses but lacks a field or has one of the wrong shape.
    #[error("{path}: {reason}")]
    Fixture {
        /// The fixture file.
        path: PathBuf,
        /// What is missing or malformed.
        reason: String,
    },
    /// Writing the per-fixture report to the output failed.
    #[error("writing the report: {0}")]
    Write(#[from] std::io::Error),
    /// The directory holds no `<metric>/<case>.json` files.
    #[error("{0}: no fixture files found")]
    Empty(PathBuf),
}

/// How one fixture came out.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum FixtureOutcome {
    /// Every expected statistic (and the time series, if any) matched.
    Matched,
    /// At least one statistic or the time series differed, or was missing.
    Mismatched,
    /// The answer depends on nuPlan map queries that the fixture cannot answer (the reason).
    Skipped(String),
    /// The folder names no metric nuplan-devkit defines, or one without an evaluation here: a
    /// failure of coverage.
    Uncovered(String),
}

/// Totals over a fixture directory.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct ConformanceSummary {
    /// Fixtures with outcome [`FixtureOutcome::Matched`].
    pub matched: usize,
    /// Fixtures with outcome [`FixtureOutcome::Mismatched`].
    pub mismatched: usize,
    /// Fixtures with outcome [`FixtureOutcome::Skipped`].
    pub skipped: usize,
    /// Fixtures with outcome [`FixtureOutcome::Uncovered`].
    pub uncovered: usize,
    /// `(metric/case, outcome)` per fixture, in the order run.
    pub fixtures: Vec<(String, FixtureOutcome)>,
}

/// A scene converted to our types.
#[derive(Debug, Clone)]
pub struct Fixture {
    /// Name of the fixture's folder: the metric (as nuplan-devkit names its fixture folder).
    pub metric: String,
    /// The scene's nuPlan map (`map.area`); empty when it names none.
    pub map_name: String,
    /// Ego history `[n]` (the scene's `ego` then `ego_future_states`).
    pub ego: Vec<EgoState>,
    /// Tracked objects per history step `[n]`.
    pub objects: Vec<Vec<TrackedObject>>,
    /// The expert trajectory the mock scenario returns.
    pub expert: Vec<EgoState>,
    /// The mock scenario's sample interval (s).
    pub database_interval: f64,
    /// The scene's `metric_parameters` object (thresholds and settings of the metric), as is.
    pub metric_parameters: Option<Value>,
    /// `expected` (first entry when it is a list); `None` when the scene has none, which only a
    /// fixture that is skipped may lack.
    pub expected: Option<Value>,
}

fn fixture_err(path: &Path, reason: impl Into<String>) -> ConformanceError {
    ConformanceError::Fixture { path: path.to_path_buf(), reason: reason.into() }
}

/// Replaces the non-JSON literals Python's `json` writes (`Infinity`, `-Infinity`, `NaN`)
/// outside strings by marker strings, so that the text parses.
fn sanitize_python_json(text: &str) -> String {
    let mut out = String::with_capacity(text.len());
    let mut in_string = false;
    let mut escaped = false;
    let mut rest = text;
    while let Some(c) = rest.chars().next() {
        if in_string {
            out.push(c);
            if escaped {
                escaped = false;
            } else if c == '\\' {
                escaped = true;
            } else if c == '"' {
                in_string = false;
            }
            rest = &rest[c.len_utf8()..];
            continue;
        }
        let replaced = [("-Infinity", "\"-Infinity\""), ("Infinity", "\"Infinity\""), ("NaN", "\"NaN\"")]
            .iter()
            .find(|(token, _)| rest.starts_with(token));
        if let Some((token, marker)) = replaced {
            out.push_str(marker);
            rest = &rest[token.len()..];
            continue;
        }
        if c == '"' {
            in_string = true;
        }
        out.push(c);
        rest = &rest[c.len_utf8()..];
    }
    out
}

/// A JSON number, or one of the marker strings of [`sanitize_python_json`].
fn number(v: &Value) -> Option<f64> {
    match v {
        Value::Number(n) => n.as_f64(),
        Value::String(s) if s == "Infinity" => Some(f64::INFINITY),
        Value::String(s) if s == "-Infinity" => Some(f64::NEG_INFINITY),
        Value::String(s) if s == "NaN" => Some(f64::NAN),
        Value::Bool(b) => Some(if *b { 1.0 } else { 0.0 }),
        _ => None,
    }
}

fn numbers<const N: usize>(v: Option<&Value>, path: &Path, what: &str) -> Result<[f64; N], ConformanceError> {
    let arr = v.and_then(Value::as_array).ok_or_else(|| fixture_err(path, format!("{what}: expected an array")))?;
    if arr.len() != N {
        return Err(fixture_err(path, format!("{what}: expected {N} numbers, found {}", arr.len())));
    }
    let mut out = [0.0; N];
    for (o, x) in out.iter_mut().zip(arr) {
        *o = number(x).ok_or_else(|| fixture_err(path, format!("{what}: not a number")))?;
    }
    Ok(out)
}

/// A scene ego state: the pose is the rear axle, velocity and acceleration are body-frame
/// rear-axle vectors (`EgoState.build_from_rear_axle`), no yaw rate or steering.
fn ego_state(v: &Value, path: &Path) -> Result<EgoState, ConformanceError> {
    let pose = numbers::<3>(v.get("pose"), path, "ego pose")?;
    let velocity = numbers::<2>(v.get("velocity"), path, "ego velocity")?;
    let acceleration = numbers::<2>(v.get("acceleration"), path, "ego acceleration")?;
    let time_us = v.get("time_us").and_then(number).ok_or_else(|| fixture_err(path, "ego state without time_us"))?;
    Ok(EgoState {
        time_s: time_us / US_PER_S,
        rear_axle: Pose::new(pose[0], pose[1], pose[2]),
        velocity,
        acceleration,
        ..Default::default()
    })
}

/// The objects of one `world` entry, as `from_scene_to_tracked_objects` reads them: vehicles,
/// bicycles and pedestrians only (other lists are ignored), the box pose is the centre, `size`
/// is `[width, length]`, and the velocity is `(speed, 0)` in the global frame — only its
/// magnitude is ever used.
fn world_objects(world: &Value, path: &Path) -> Result<Vec<TrackedObject>, ConformanceError> {
    let mut out = Vec::new();
    for (label, kind) in
        [("vehicles", AgentKind::Vehicle), ("bicycles", AgentKind::Bicycle), ("pedestrians", AgentKind::Pedestrian)]
    {
        let Some(list) = world.get(label).and_then(Value::as_array) else { continue };
        for obj in list {
            let id =
                obj.get("id").and_then(Value::as_u64).ok_or_else(|| fixture_err(path, "object without integer id"))?;
            let id = u32::try_from(id).map_err(|_| fixture_err(path, "object id out of range"))?;
            let b = obj.get("box").ok_or_else(|| fixture_err(path, "object without box"))?;
            let pose = numbers::<3>(b.get("pose"), path, "box pose")?;
            let size =
                if b.get("size").is_some() { numbers::<2>(b.get("size"), path, "box size")? } else { DEFAULT_BOX_SIZE };
            let speed = obj.get("speed").and_then(number).unwrap_or(0.0);
            out.push(TrackedObject {
                id,
                kind,
                state: AgentState { center: Pose::new(pose[0], pose[1], pose[2]), velocity: [speed, 0.0] },
                width: size[0],
                length: size[1],
            });
        }
    }
    Ok(out)
}

/// nuplan-devkit's `SimplePlanner` (straight ahead, speed capped at 5 m/s) rolled out with its
/// kinematic bicycle model at 1 s steps for 10 s. Reproduced because the open-loop
/// planner-vs-expert fixtures compare against exactly these plans. With zero steering the
/// bicycle keeps the heading, moves by the longitudinal speed only, and its first-order
/// acceleration lag is inert (the commanded acceleration is the current one), so an
/// acceleration set by the speed cap persists on later steps.
pub fn simple_planner_trajectory(start: &EgoState) -> Trajectory {
    let dt = SIMPLE_PLANNER_SAMPLING_S;
    let steps = (SIMPLE_PLANNER_HORIZON_S / dt).round() as usize;
    let mut state = EgoState { acceleration: [0.0, 0.0], steering_angle: 0.0, angular_velocity: 0.0, ..*start };
    let mut states = vec![state];
    for _ in 0..steps {
        let speed = state.speed();
        if speed > SIMPLE_PLANNER_MAX_VELOCITY {
            state.acceleration = [SIMPLE_PLANNER_MAX_VELOCITY - speed, 0.0];
        }
        let vx = state.velocity[0];
        let h = state.rear_axle.heading;
        state = EgoState {
            time_s: state.time_s + dt,
            rear_axle: Pose::new(
                state.rear_axle.x + vx * h.cos() * dt,
                state.rear_axle.y + vx * h.sin() * dt,
                wrap_angle(h),
            ),
            velocity: [vx + state.acceleration[0] * dt, 0.0],
            acceleration: [state.acceleration[0], 0.0],
            ..Default::default()
        };
        states.push(state);
    }
    Trajectory::new(states)
}

/// The expert a `MockAbstractScenario` returns when the scene has none: a `SimplePlanner`
/// roll-out from the origin at 1 m/s.
fn mock_expert(initial_time_s: f64, time_step_s: f64) -> Vec<EgoState> {
    let mut state = EgoState { time_s: initial_time_s, velocity: [1.0, 0.0], ..Default::default() };
    let mut out = vec![state];
    for _ in 0..MOCK_FUTURE_ITERATIONS {
        let vx = state.velocity[0];
        state = EgoState {
            time_s: state.time_s + time_step_s,
            rear_axle: Pose::new(state.rear_axle.x + vx * time_step_s, 0.0, 0.0),
            velocity: [vx, 0.0],
            ..Default::default()
        };
        out.push(state);
    }
    out
}

/// Reads one scene (see the module docs for the conventions).
pub fn load_fixture(path: &Path) -> Result<Fixture, ConformanceError> {
    let text =
        std::fs::read_to_string(path).map_err(|source| ConformanceError::Io { path: path.to_path_buf(), source })?;
    let scene: Value = serde_json::from_str(&sanitize_python_json(&text))
        .map_err(|source| ConformanceError::Json { path: path.to_path_buf(), source })?;
    let metric = path
        .parent()
        .and_then(Path::file_name)
        .and_then(|s| s.to_str())
        .ok_or_else(|| fixture_err(path, "fixture is not inside a metric folder"))?
        .to_string();
    let map_name = scene.pointer("/map/area").and_then(Value::as_str).unwrap_or("").to_string();
    let first = ego_state(scene.get("ego").ok_or_else(|| fixture_err(path, "no ego"))?, path)?;
    let empty = Vec::new();
    let futures = scene.get("ego_future_states").and_then(Value::as_array).unwrap_or(&empty);
    let world_futures = scene.get("world_future_states").and_then(Value::as_array).unwrap_or(&empty);
    if futures.len() != world_futures.len() {
        return Err(fixture_err(path, "ego_future_states and world_future_states differ in length"));
    }
    let mut ego = vec![first];
    let mut objects = vec![world_objects(scene.get("world").unwrap_or(&Value::Null), path)?];
    for (e, w) in futures.iter().zip(world_futures) {
        ego.push(ego_state(e, path)?);
        objects.push(world_objects(w, path)?);
    }
    // MockAbstractScenario takes its start time and step from the scene when it has futures.
    let (initial_time_s, database_interval) = if ego.len() > 1 {
        (first.time_s, ego[1].time_s - first.time_s)
    } else {
        (MOCK_INITIAL_TIME_US / US_PER_S, MOCK_TIME_STEP_S)
    };
    let expert = match scene.get("expert_ego_states").and_then(Value::as_array) {
        Some(list) if !list.is_empty() => list.iter().map(|e| ego_state(e, path)).collect::<Result<Vec<_>, _>>()?,
        _ => mock_expert(initial_time_s, database_interval),
    };
    let expected = match scene.get("expected") {
        Some(Value::Array(list)) => list.first().cloned(),
        Some(v) => Some(v.clone()),
        None => None,
    };
    Ok(Fixture {
        metric,
        map_name,
        ego,
        objects,
        expert,
        database_interval,
        metric_parameters: scene.get("metric_parameters").cloned(),
        expected,
    })
}

/// What a metric produced for comparison.
struct Computed {
    statistics: Vec<Statistic>,
    time_series: Option<Vec<f64>>,
}

impl Computed {
    fn within(r: WithinBoundResult) -> Self {
        Self { statistics: r.statistics(), time_series: Some(r.values) }
    }
}

enum Evaluation {
    Computed(Computed),
    Skipped(String),
    Uncovered(String),
}

/// The map queries each map-bound metric needs, for the skip message.
fn map_queries(metric: &str) -> Option<&'static str> {
    Some(match metric {
        "drivable_area_compliance" => {
            "LANE/LANE_CONNECTOR containment of the four footprint corners and the centre per step, \
             is_in_layer(DRIVABLE_AREA), get_distance_to_nearest_map_object(DRIVABLE_AREA), lane polygon distances"
        }
        "driving_direction_compliance" => {
            "LANE/LANE_CONNECTOR containment of the ego centre per step with outgoing edges, and projections onto \
             their baseline paths"
        }
        "ego_lane_change" => {
            "LANE/LANE_CONNECTOR containment of the four footprint corners per step with incoming and outgoing edges"
        }
        "ego_progress_along_expert_route" | "ego_is_making_progress" => {
            "LANE/LANE_CONNECTOR containment of the expert and ego centres per step, ROADBLOCK/ROADBLOCK_CONNECTOR \
             containment, and projections onto lane baseline paths"
        }
        "speed_limit_compliance" => {
            "LANE/LANE_CONNECTOR containment of the ego centre per step, and speed_limit_mps of lanes and of \
             connectors' incoming and outgoing edges"
        }
        "ego_stop_at_stop_line" => {
            "LANE containment of the front-edge midpoint and the box centre per step, the nearest STOP_LINE polygon \
             and its overlap with the lane, and the lane's baseline path for leading agents"
        }
        _ => return None,
    })
}

fn param(f: &Fixture, key: &str, path: &Path) -> Result<f64, ConformanceError> {
    f.metric_parameters
        .as_ref()
        .and_then(|p| p.get(key))
        .and_then(number)
        .ok_or_else(|| fixture_err(path, format!("metric_parameters.{key} missing")))
}

fn same_statistics(a: &[Statistic], b: &[Statistic]) -> bool {
    a.len() == b.len()
        && a.iter().zip(b).all(|(x, y)| x.kind == y.kind && (x.value == y.value || (x.value - y.value).abs() < 1e-9))
}

/// Steps at which the lane answer changes the classification of a collision.
fn lane_sensitive_collisions(in_lanes: &CollisionResult, no_lanes: &CollisionResult) -> String {
    in_lanes
        .collisions
        .iter()
        .zip(&no_lanes.collisions)
        .filter(|(a, b)| a.at_fault != b.at_fault && a.collision_type == CollisionType::ActiveLateral)
        .map(|(a, _)| format!("ACTIVE_LATERAL collision with track {} at step {}", a.track_id, a.step))
        .collect::<Vec<_>>()
        .join(", ")
}

fn planner_errors(f: &Fixture, vehicle: &VehicleParameters) -> PlannerExpertErrors {
    let horizons = planner_expert::COMPARISON_HORIZONS_S;
    let frequency = planner_expert::COMPARISON_FREQUENCY_HZ;
    let max_h = horizons.iter().copied().max().unwrap_or(0);
    // MockAbstractScenario: expert sampled every `step` states, then its lambda future of
    // `expert[it .. it + h + 1 : h / n][1 .. n + 1]` after the last sampled iteration.
    let step = ((1.0 / f.database_interval) / frequency as f64).max(1.0) as usize;
    let sampled: Vec<usize> = (0..f.ego.len()).step_by(step).collect();
    let mut expert: Vec<EgoState> = f.expert.iter().step_by(step).copied().collect();
    if let Some(&last) = sampled.last() {
        let stride = (max_h / (max_h / frequency).max(1)).max(1);
        let window: Vec<EgoState> = f.expert.iter().skip(last).take(max_h + 1).step_by(stride).copied().collect();
        expert.extend(window.into_iter().skip(1).take(max_h / frequency));
    }
    let plans: Vec<Trajectory> = sampled.iter().map(|&i| simple_planner_trajectory(&f.ego[i])).collect();
    planner_expert::planner_expert_errors(&plans, &expert, &horizons, frequency, vehicle)
}

fn evaluate_fixture(f: &Fixture, path: &Path, vehicle: &VehicleParameters) -> Result<Evaluation, ConformanceError> {
    let n = f.ego.len();
    let savgol = |e: super::savgol::SavgolError| fixture_err(path, e.to_string());
    let centers: Vec<Pose> = f.ego.iter().map(|s| s.center(vehicle)).collect();
    let expert_centers: Vec<Pose> = f.expert.iter().map(|s| s.center(vehicle)).collect();
    let computed = match f.metric.as_str() {
        // Bounds are the ones nuplan-devkit's tests construct these metrics with.
        "ego_acceleration" => Computed::within(ego_acceleration::ego_acceleration(&f.ego, vehicle).map_err(savgol)?),
        "ego_jerk" => Computed::within(ego_jerk::ego_jerk(&f.ego, vehicle, 7.0).map_err(savgol)?),
        "ego_lat_acceleration" => {
            Computed::within(ego_lat_acceleration::ego_lat_acceleration(&f.ego, vehicle, 10.0).map_err(savgol)?)
        }
        "ego_lon_acceleration" => {
            Computed::within(ego_lon_acceleration::ego_lon_acceleration(&f.ego, vehicle, 0.0, 10.0).map_err(savgol)?)
        }
        "ego_lon_jerk" => Computed::within(ego_lon_jerk::ego_lon_jerk(&f.ego, vehicle, 8.0).map_err(savgol)?),
        "ego_yaw_rate" => Computed::within(ego_yaw_rate::ego_yaw_rate(&f.ego, 5.0).map_err(savgol)?),
        "ego_yaw_acceleration" => {
            Computed::within(ego_yaw_acceleration::ego_yaw_acceleration(&f.ego, 3.0).map_err(savgol)?)
        }
        "ego_lat_jerk" => {
            // nuPlan configures it without thresholds.
            let r = ego_lat_jerk::ego_lat_jerk(&f.ego, vehicle, Bounds::new(None, None)).map_err(savgol)?;
            Computed::within(r)
        }
        "ego_is_comfortable" => {
            // nuplan-devkit's test builds the six component metrics (with the closed-loop bounds
            // used here too) but never computes them, and `WithinBoundMetricBase` starts with
            // `within_bound_status = False`: its expected value is `np.all` over six Falses,
            // whatever the scene. Nothing of the scene can be compared, so the fixture is skipped
            // with what the scene does give.
            let r = ego_is_comfortable::ego_is_comfortable(&f.ego, vehicle).map_err(savgol)?;
            let checks: Vec<String> =
                r.checks.iter().map(|c| format!("{} {}", c.name, if c.within_bound { "in" } else { "out" })).collect();
            return Ok(Evaluation::Skipped(format!(
                "the devkit test never computes the six component metrics (within_bound_status starts False), so \
                 its expected value does not depend on the scene; computed from the scene: {} ({})",
                r.comfortable,
                checks.join(", ")
            )));
        }
        "ego_mean_speed" => Computed {
            statistics: ego_mean_speed::statistics(ego_mean_speed::ego_mean_speed(&f.ego)),
            time_series: None,
        },
        "ego_expert_l2_error" => {
            let r = ego_expert_l2_error(&centers, &expert_centers, 1.0);
            Computed { statistics: r.statistics(), time_series: Some(r.errors) }
        }
        "ego_expert_l2_error_with_yaw" => {
            let r = ego_expert_l2_error_with_yaw(&centers, &expert_centers, 1.0, 2.5);
            Computed { statistics: r.statistics(), time_series: Some(r.errors) }
        }
        "planner_expert_average_l2_error_within_bound" => {
            let e = planner_errors(f, vehicle);
            let s = planner_expert::open_loop_statistics(
                "planner_expert_ADE",
                &f.metric,
                &e.horizons,
                &e.average_displacement,
                8.0,
            );
            Computed { statistics: s, time_series: None }
        }
        "planner_expert_final_l2_error_within_bound" => {
            let e = planner_errors(f, vehicle);
            let s = planner_expert::open_loop_statistics(
                "planner_expert_FDE",
                &f.metric,
                &e.horizons,
                &e.final_displacement,
                8.0,
            );
            Computed { statistics: s, time_series: None }
        }
        "planner_expert_average_heading_error_within_bound" => {
            let e = planner_errors(f, vehicle);
            let s = planner_expert::open_loop_statistics(
                "planner_expert_AHE",
                &f.metric,
                &e.horizons,
                &e.average_heading,
                0.8,
            );
            Computed { statistics: s, time_series: None }
        }
        "planner_expert_final_heading_error_within_bound" => {
            let e = planner_errors(f, vehicle);
            let s = planner_expert::open_loop_statistics(
                "planner_expert_FHE",
                &f.metric,
                &e.horizons,
                &e.final_heading,
                0.8,
            );
            Computed { statistics: s, time_series: None }
        }
        "planner_miss_rate_within_bound" => {
            let e = planner_errors(f, vehicle);
            Computed { statistics: planner_expert::miss_rate_statistics(&e, &[6.0, 8.0, 16.0], 0.3), time_series: None }
        }
        "no_ego_at_fault_collision" => {
            let in_lanes = no_ego_at_fault_collisions(&f.ego, &f.objects, &vec![true; n], vehicle);
            let no_lanes = no_ego_at_fault_collisions(&f.ego, &f.objects, &vec![false; n], vehicle);
            if !same_statistics(&in_lanes.statistics(), &no_lanes.statistics()) {
                return Ok(Evaluation::Skipped(format!(
                    "needs map {} (LANE/LANE_CONNECTOR containment of the footprint corners, with incoming/outgoing \
                     edges, decides whether the {} is at fault)",
                    f.map_name,
                    lane_sensitive_collisions(&in_lanes, &no_lanes)
                )));
            }
            Computed { statistics: in_lanes.statistics(), time_series: None }
        }
        "time_to_collision_within_bound" => {
            let params = TtcParams {
                time_step: param(f, "time_step_size", path)?,
                time_horizon: param(f, "time_horizon", path)?,
                least_min_ttc: param(f, "least_min_ttc", path)?,
            };
            let run = |in_lanes: bool| {
                let lanes = vec![in_lanes; n];
                let c = no_ego_at_fault_collisions(&f.ego, &f.objects, &lanes, vehicle);
                time_to_collision(&f.ego, &f.objects, &c, &lanes, &vec![false; n], vehicle, &params)
            };
            let (a, b) = (run(true), run(false));
            if !same_statistics(&a.statistics(), &b.statistics()) {
                let steps: Vec<String> = a
                    .ttc
                    .iter()
                    .zip(&b.ttc)
                    .enumerate()
                    .filter(|(_, (x, y))| x != y)
                    .map(|(i, _)| i.to_string())
                    .collect();
                return Ok(Evaluation::Skipped(format!(
                    "needs map {} (LANE/LANE_CONNECTOR containment of the footprint corners and is_in_layer(INTERSECTION) \
                     at the rear axle decide whether lateral tracks are TTC candidates at step(s) {})",
                    f.map_name,
                    steps.join(", ")
                )));
            }
            Computed { statistics: a.statistics(), time_series: Some(a.ttc) }
        }
        other => {
            return Ok(match (devkit_metric_of_folder(other), map_queries(other)) {
                (Some(_), Some(q)) => Evaluation::Skipped(format!("needs map {} ({q})", f.map_name)),
                (Some(_), None) => Evaluation::Uncovered(format!("devkit metric `{other}` has no evaluation here")),
                (None, _) => Evaluation::Uncovered(format!("`{other}` is not a metric nuplan-devkit defines")),
            });
        }
    };
    Ok(Evaluation::Computed(computed))
}

/// Decimals of the shortest representation of `x` (`0.71` → 2, `5` → 0).
fn printed_decimals(x: f64) -> i32 {
    let s = format!("{x}");
    s.split_once('.').map_or(0, |(_, frac)| frac.len() as i32)
}

/// One unit of the last printed decimal, reading values printed with fewer than two decimals as
/// two-decimal values (so `5.0` means 5.00 ± 0.01).
fn tolerance(expected: f64) -> f64 {
    10f64.powi(-printed_decimals(expected).max(MIN_DECIMALS))
}

fn values_match(computed: f64, expected: f64) -> bool {
    if expected.is_infinite() || computed.is_infinite() {
        return computed == expected;
    }
    if expected.is_nan() {
        return computed.is_nan();
    }
    (computed - expected).abs() <= tolerance(expected) + 1e-12
}

fn fmt_value(kind: StatisticType, v: f64) -> String {
    match kind {
        StatisticType::Boolean => (if v != 0.0 { "true" } else { "false" }).to_string(),
        StatisticType::Count => format!("{v}"),
        _ => format!("{v:.4}"),
    }
}

/// The computed statistic paired with the `occurrence`-th expected statistic of type `kind`.
fn computed_of_type(computed: &[Statistic], kind: StatisticType, occurrence: usize) -> Option<&Statistic> {
    computed.iter().filter(|c| c.kind == kind).nth(occurrence)
}

/// Compares and prints one fixture; returns whether everything matched.
fn compare(out: &mut dyn Write, computed: &Computed, expected: &Value, path: &Path) -> Result<bool, ConformanceError> {
    let stats = expected
        .get("statistics")
        .and_then(Value::as_array)
        .ok_or_else(|| fixture_err(path, "expected.statistics missing"))?;
    let mut all = true;
    if stats.len() != computed.statistics.len() {
        writeln!(out, "  statistics: computed {} vs expected {}  MISMATCH", computed.statistics.len(), stats.len())?;
        all = false;
    }
    let mut seen: Vec<(StatisticType, usize)> = Vec::new();
    for (i, e) in stats.iter().enumerate() {
        let (Some(kind), Some(value)) = (e.get(0).and_then(Value::as_str), e.get(1).and_then(number)) else {
            return Err(fixture_err(path, format!("expected.statistics[{i}] is not [type, value]")));
        };
        let Some(expected_kind) = StatisticType::from_name(kind) else {
            writeln!(out, "  {kind:<8} is not a statistic type nuPlan defines  MISMATCH")?;
            all = false;
            continue;
        };
        let occurrence = match seen.iter_mut().find(|(k, _)| *k == expected_kind) {
            Some((_, n)) => {
                *n += 1;
                *n - 1
            }
            None => {
                seen.push((expected_kind, 1));
                0
            }
        };
        let Some(c) = computed_of_type(&computed.statistics, expected_kind, occurrence) else {
            writeln!(out, "  {kind:<8} computed -        vs expected {value}  MISMATCH")?;
            all = false;
            continue;
        };
        let ok = values_match(c.value, value);
        all &= ok;
        let shown_expected =
            if c.kind == StatisticType::Boolean { fmt_value(c.kind, value) } else { format!("{value}") };
        writeln!(
            out,
            "  {:<8} {:<44} computed {:>10} vs expected {:<8}  {}",
            kind,
            c.name,
            fmt_value(c.kind, c.value),
            shown_expected,
            if ok { "MATCH" } else { "MISMATCH" }
        )?;
    }
    let expected_series = expected.pointer("/time_series/values").and_then(Value::as_array);
    match (expected_series, &computed.time_series) {
        (Some(series), Some(values)) => {
            let exp: Vec<f64> = series.iter().filter_map(number).collect();
            let rounded: Vec<f64> = values
                .iter()
                .map(|&v| if v.is_finite() { round_decimals(v, TIME_SERIES_DECIMALS) } else { v })
                .collect();
            let ok = exp.len() == rounded.len()
                && rounded.iter().zip(&exp).all(|(a, b)| a == b || (a.is_finite() && (a - b).abs() < 1e-9));
            all &= ok;
            let shown: Vec<String> = rounded.iter().map(|v| format!("{v}")).collect();
            writeln!(
                out,
                "  time series ({} values, rounded to {TIME_SERIES_DECIMALS} decimals) computed [{}]  {}",
                exp.len(),
                shown.join(", "),
                if ok { "MATCH" } else { "MISMATCH" }
            )?;
        }
        (Some(series), None) => {
            writeln!(out, "  time series ({} values expected) not computed  MISMATCH", series.len())?;
            all = false;
        }
        (None, _) => {}
    }
    Ok(all)
}

fn fixture_files(dir: &Path) -> Result<Vec<PathBuf>, ConformanceError> {
    let read = |d: &Path| std::fs::read_dir(d).map_err(|source| ConformanceError::Io { path: d.to_path_buf(), source });
    let mut files = Vec::new();
    for entry in read(dir)? {
        let entry = entry.map_err(|source| ConformanceError::Io { path: dir.to_path_buf(), source })?;
        let sub = entry.path();
        if !sub.is_dir() {
            continue;
        }
        for f in read(&sub)? {
            let f = f.map_err(|source| ConformanceError::Io { path: sub.clone(), source })?.path();
            if f.extension().is_some_and(|e| e == "json") {
                files.push(f);
            }
        }
    }
    files.sort();
    Ok(files)
}

/// Runs every fixture under `dir`, printing per fixture and statistic, and ends with
/// `conformance: N matched, M mismatched, K skipped, U uncovered`.
pub fn run_conformance(dir: &Path, out: &mut dyn Write) -> Result<ConformanceSummary, ConformanceError> {
    let _span = tracing::info_span!("conformance", dir = %dir.display()).entered();
    let files = fixture_files(dir)?;
    if files.is_empty() {
        return Err(ConformanceError::Empty(dir.to_path_buf()));
    }
    let vehicle = VehicleParameters::PACIFICA;
    let mut summary = ConformanceSummary::default();
    for path in files {
        let fixture = load_fixture(&path)?;
        let label = format!("{}/{}", fixture.metric, path.file_stem().and_then(|s| s.to_str()).unwrap_or_default());
        let outcome = match evaluate_fixture(&fixture, &path, &vehicle)? {
            Evaluation::Skipped(reason) => {
                writeln!(out, "{label}: skipped: {reason}")?;
                FixtureOutcome::Skipped(reason)
            }
            Evaluation::Uncovered(reason) => {
                writeln!(out, "{label}: UNCOVERED: {reason}")?;
                FixtureOutcome::Uncovered(reason)
            }
            Evaluation::Computed(c) => {
                writeln!(out, "{label}:")?;
                let expected = fixture.expected.as_ref().ok_or_else(|| fixture_err(&path, "no expected statistics"))?;
                if compare(out, &c, expected, &path)? {
                    writeln!(out, "  => MATCH")?;
                    FixtureOutcome::Matched
                } else {
                    writeln!(out, "  => MISMATCH")?;
                    FixtureOutcome::Mismatched
                }
            }
        };
        match outcome {
            FixtureOutcome::Matched => summary.matched += 1,
            FixtureOutcome::Mismatched => summary.mismatched += 1,
            FixtureOutcome::Skipped(_) => summary.skipped += 1,
            FixtureOutcome::Uncovered(_) => summary.uncovered += 1,
        }
        summary.fixtures.push((label, outcome));
    }
    writeln!(
        out,
        "conformance: {} matched, {} mismatched, {} skipped, {} uncovered",
        summary.matched, summary.mismatched, summary.skipped, summary.uncovered
    )?;
    Ok(summary)
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    /// A fresh directory under the system's temporary directory.
    fn scratch(tag: &str) -> PathBuf {
        let dir = std::env::temp_dir().join(format!("asyncdriver-conformance-{tag}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        dir
    }

    /// A scene in nuplan-devkit's fixture layout: 13 states 1 s apart at 5 m/s along +x, no
    /// objects, the TTC parameters its fixtures carry.
    fn scene(expected: Value) -> Value {
        let state = |i: u64| {
            json!({"pose": [5.0 * i as f64, 0.0, 0.0], "velocity": [5.0, 0.0], "acceleration": [0.0, 0.0],
                   "time_us": 1_000_000 * i})
        };
        json!({
            "map": {"area": "us-nv-las-vegas-strip"},
            "ego": state(0),
            "ego_future_states": (1..13).map(state).collect::<Vec<_>>(),
            "world": {"vehicles": []},
            "world_future_states": (1..13).map(|_| json!({"vehicles": []})).collect::<Vec<_>>(),
            "metric_parameters": {"time_step_size": 0.1, "time_horizon": 3.0, "least_min_ttc": 0.95},
            "expected": expected,
        })
    }

    fn write(dir: &Path, folder: &str, case: &str, scene: &Value) {
        std::fs::create_dir_all(dir.join(folder)).unwrap();
        std::fs::write(dir.join(folder).join(format!("{case}.json")), scene.to_string()).unwrap();
    }

    #[test]
    fn every_devkit_metric_is_evaluated_or_named_map_bound() {
        let dir = scratch("coverage");
        for metric in DEVKIT_METRICS {
            let folder = if metric == "no_ego_at_fault_collisions" { "no_ego_at_fault_collision" } else { metric };
            write(&dir, folder, "straight", &scene(json!({"statistics": []})));
        }
        let summary = run_conformance(&dir, &mut Vec::new()).unwrap();
        assert_eq!(summary.fixtures.len(), DEVKIT_METRICS.len());
        let uncovered: Vec<&(String, FixtureOutcome)> =
            summary.fixtures.iter().filter(|(_, o)| matches!(o, FixtureOutcome::Uncovered(_))).collect();
        assert!(uncovered.is_empty(), "{uncovered:?}");
        // Only the map-bound ones are skipped; the rest are computed (and mismatch the empty list).
        let skipped: Vec<&str> = summary
            .fixtures
            .iter()
            .filter(|(_, o)| matches!(o, FixtureOutcome::Skipped(_)))
            .map(|(label, _)| label.split('/').next().unwrap_or_default())
            .collect();
        assert_eq!(
            skipped,
            [
                "drivable_area_compliance",
                "driving_direction_compliance",
                "ego_is_comfortable",
                "ego_is_making_progress",
                "ego_lane_change",
                "ego_progress_along_expert_route",
                "ego_stop_at_stop_line",
                "speed_limit_compliance"
            ]
        );
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn a_folder_naming_no_devkit_metric_is_a_coverage_failure() {
        let dir = scratch("unknown");
        write(&dir, "ego_lateral_wobble", "case", &scene(json!({"statistics": [["MAX", 0.0]]})));
        let mut report = Vec::new();
        let summary = run_conformance(&dir, &mut report).unwrap();
        assert_eq!((summary.uncovered, summary.skipped, summary.matched), (1, 0, 0));
        let text = String::from_utf8_lossy(&report);
        assert!(text.contains("UNCOVERED: `ego_lateral_wobble` is not a metric nuplan-devkit defines"), "{text}");
        assert!(text.contains("0 skipped, 1 uncovered"), "{text}");
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn statistics_pair_by_type_and_a_missing_series_is_a_mismatch() {
        let dir = scratch("pairing");
        // At constant speed every mean-speed statistic is 5 m/s.
        let in_order = json!({"statistics": [["VALUE", 5.0]]});
        write(&dir, "ego_mean_speed", "constant", &scene(in_order));
        // Lateral jerk of straight driving: MAX, MIN, MEAN, P90 all 0, listed out of order.
        let shuffled = json!({"statistics": [["P90", 0.0], ["MEAN", 0.0], ["MIN", 0.0], ["MAX", 0.0]]});
        write(&dir, "ego_lat_jerk", "shuffled", &scene(shuffled));
        // The same with a wrong value, and one expecting a series the metric does not produce.
        write(
            &dir,
            "ego_lat_jerk",
            "wrong",
            &scene(json!({"statistics": [["P90", 0.5], ["MEAN", 0.0], ["MIN", 0.0], ["MAX", 0.0]]})),
        );
        write(
            &dir,
            "ego_mean_speed",
            "series",
            &scene(json!({"statistics": [["VALUE", 5.0]], "time_series": {"values": [5.0, 5.0]}})),
        );
        let mut report = Vec::new();
        let summary = run_conformance(&dir, &mut report).unwrap();
        let text = String::from_utf8_lossy(&report);
        let outcome = |label: &str| summary.fixtures.iter().find(|(l, _)| l == label).map(|(_, o)| o.clone());
        assert_eq!(outcome("ego_mean_speed/constant"), Some(FixtureOutcome::Matched), "{text}");
        assert_eq!(outcome("ego_lat_jerk/shuffled"), Some(FixtureOutcome::Matched), "{text}");
        assert_eq!(outcome("ego_lat_jerk/wrong"), Some(FixtureOutcome::Mismatched), "{text}");
        assert_eq!(outcome("ego_mean_speed/series"), Some(FixtureOutcome::Mismatched), "{text}");
        assert!(text.contains("not computed  MISMATCH"), "{text}");
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn a_skipped_metric_needs_no_expected_statistics_but_a_computed_one_does() {
        let dir = scratch("expected");
        let mut no_expected = scene(Value::Null);
        no_expected.as_object_mut().unwrap().remove("expected");
        write(&dir, "ego_stop_at_stop_line", "case", &no_expected);
        let summary = run_conformance(&dir, &mut Vec::new()).unwrap();
        assert_eq!(summary.skipped, 1);
        write(&dir, "ego_lat_jerk", "case", &no_expected);
        let err = run_conformance(&dir, &mut Vec::new()).unwrap_err();
        assert!(err.to_string().contains("no expected statistics"), "{err}");
        let _ = std::fs::remove_dir_all(&dir);
    }
}
