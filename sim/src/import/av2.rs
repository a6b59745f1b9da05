//! Argoverse 2: motion-forecasting scenarios (parquet + map JSON) and sensor-dataset logs
//! (feather annotations + ego poses + map JSON).
//!
//! Mapping shared by both:
//! - **Map** (`log_map_archive_*.json`): lane segments → lanes (`is_intersection` → connector;
//!   bike lanes left out), their left/right boundaries as given, successors/predecessors, and
//!   left/right neighbours kept only where they run the same way (AV2 neighbours may be
//!   opposite-direction lanes). Where a segment has no `centerline` (sensor-log maps) it is the
//!   mid-line of the boundaries, both resampled by arc length and averaged. Drivable areas →
//!   drivable-area polygons; pedestrian crossings (two edges) → crosswalk polygons.
//! - **Not in the source**: speed limits (every lane gets [`DEFAULT_SPEED_LIMIT`]), traffic
//!   lights (none; connectors are not signalised), stop lines.
//!
//! Forecasting scenarios: the `AV` track is the expert ego; its position is the AV2 ego-vehicle
//! origin, which AV2 places at the rear axle, so it is used as the rear axle directly. Objects
//! have no size in this format: per-category defaults are used. 110 steps at 10 Hz;
//! `t0_index` = 20 (a full 2 s history), not AV2's forecasting split at step 49.
//!
//! Sensor logs: each cuboid (`annotations.feather`, in the ego frame of its sweep) is composed
//! with the ego pose of the same timestamp (`city_SE3_egovehicle.feather`, quaternion +
//! translation) to get city-frame boxes; velocities are finite differences over a track's
//! consecutive sweeps. The ego is the pose itself (again the rear axle). Sweep timestamps are
//! the log steps; their small jitter around 0.1 s is ignored.

use super::{
    DEFAULT_SPEED_LIMIT, HISTORY_STEPS, ImportError, LOG_DT, MAX_LOG_STEPS, RawLane, build_lane_graph, choose_timing,
    ego_states, file_safe, finish_scenario, midline, midline_samples, timing_notes,
};
use crate::geometry::{Polyline, Pose, wrap_angle};
use crate::map::{Area, Crosswalk, Map};
use crate::scenario::{AgentTrack, FORMAT_VERSION, Scenario, ScenarioSource};
use crate::state::{AgentKind, AgentState};
use arrow_array::cast::AsArray;
use arrow_array::types::{Float32Type, Float64Type, Int32Type, Int64Type, UInt32Type, UInt64Type};
use arrow_array::{Array, ArrayRef, RecordBatch};
use serde::Deserialize;
use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

/// Track id of the autonomous vehicle in forecasting scenarios.
const AV_TRACK_ID: &str = "AV";
/// Nanoseconds per second.
const NS_PER_S: f64 = 1e9;
/// Largest gap between a sweep and its ego pose accepted as "the same timestamp" (ns).
const POSE_MATCH_TOLERANCE_NS: i64 = 5_000_000;

/// Imports Argoverse 2 data: a forecasting `scenario_*.parquet`, a sensor log's
/// `annotations.feather`, a directory holding either, or a directory of such directories.
pub fn import_av2(path: impl AsRef<Path>) -> Result<Vec<Scenario>, ImportError> {
    let path = path.as_ref();
    let _span = tracing::info_span!("import_av2", path = %path.display()).entered();
    if path.is_file() {
        let name = path.file_name().and_then(|n| n.to_str()).unwrap_or_default();
        return if name.ends_with(".parquet") {
            Ok(vec![import_forecasting(path)?])
        } else if name.ends_with(".feather") {
            let dir = path.parent().unwrap_or(Path::new("."));
            Ok(vec![import_sensor_log(dir, path)?])
        } else {
            Err(ImportError::invalid(path, "expected a scenario .parquet, an annotations .feather or a directory"))
        };
    }
    let entries = list_dir(path)?;
    let parquets: Vec<&PathBuf> = entries.iter().filter(|p| is_named(p, "scenario_", ".parquet")).collect();
    if !parquets.is_empty() {
        return parquets.into_iter().map(|p| import_forecasting(p)).collect();
    }
    if let Some(ann) = entries.iter().find(|p| is_named(p, "annotations", ".feather")) {
        return Ok(vec![import_sensor_log(path, ann)?]);
    }
    let mut out = Vec::new();
    for sub in entries.iter().filter(|p| p.is_dir()) {
        let inner = list_dir(sub)?;
        if inner.iter().any(|p| is_named(p, "scenario_", ".parquet") || is_named(p, "annotations", ".feather")) {
            out.extend(import_av2(sub)?);
        }
    }
    if out.is_empty() {
        return Err(ImportError::Missing {
            path: path.to_path_buf(),
            what: "Argoverse 2 scenario parquet or sensor-log annotations.feather".into(),
        });
    }
    Ok(out)
}

fn list_dir(dir: &Path) -> Result<Vec<PathBuf>, ImportError> {
    let mut v: Vec<PathBuf> =
        std::fs::read_dir(dir).map_err(|e| ImportError::io(dir, e))?.filter_map(|e| e.ok().map(|e| e.path())).collect();
    v.sort();
    Ok(v)
}

fn is_named(p: &Path, prefix: &str, suffix: &str) -> bool {
    p.is_file() && p.file_name().and_then(|n| n.to_str()).is_some_and(|n| n.starts_with(prefix) && n.ends_with(suffix))
}

/// The `log_map_archive_*.json` in `dir` or `dir/map`.
fn find_map(dir: &Path) -> Result<PathBuf, ImportError> {
    for d in [dir.to_path_buf(), dir.join("map")] {
        if d.is_dir()
            && let Some(p) = list_dir(&d)?.into_iter().find(|p| is_named(p, "log_map_archive_", ".json"))
        {
            return Ok(p);
        }
    }
    Err(ImportError::Missing { path: dir.to_path_buf(), what: "log_map_archive_*.json map".into() })
}

// --- Columnar access -------------------------------------------------------------------------

/// Named columns of a table read from parquet or feather, concatenated over its batches.
struct Table<'a> {
    path: &'a Path,
    batches: Vec<RecordBatch>,
}

impl<'a> Table<'a> {
    fn rows(&self) -> usize {
        self.batches.iter().map(|b| b.num_rows()).sum()
    }

    fn arrays(&self, name: &str) -> Result<Vec<&ArrayRef>, ImportError> {
        self.batches
            .iter()
            .map(|b| {
                b.column_by_name(name).ok_or_else(|| ImportError::Missing {
                    path: self.path.to_path_buf(),
                    what: format!("column `{name}`"),
                })
            })
            .collect()
    }

    fn type_error(&self, name: &str, a: &ArrayRef, want: &str) -> ImportError {
        ImportError::invalid(self.path, format!("column `{name}` has type {}, expected {want}", a.data_type()))
    }

    /// A numeric column as `f64` (nulls as `None`).
    fn f64s(&self, name: &str) -> Result<Vec<Option<f64>>, ImportError> {
        let mut out = Vec::with_capacity(self.rows());
        for a in self.arrays(name)? {
            macro_rules! push {
                ($arr:expr) => {
                    out.extend((0..a.len()).map(|i| (!$arr.is_null(i)).then(|| $arr.value(i) as f64)))
                };
            }
            if let Some(x) = a.as_primitive_opt::<Float64Type>() {
                push!(x)
            } else if let Some(x) = a.as_primitive_opt::<Float32Type>() {
                push!(x)
            } else if let Some(x) = a.as_primitive_opt::<Int64Type>() {
                push!(x)
            } else if let Some(x) = a.as_primitive_opt::<Int32Type>() {
                push!(x)
            } else {
                return Err(self.type_error(name, a, "a floating-point or integer type"));
            }
        }
        Ok(out)
    }

    /// An integer column as `i64` (nulls as `None`).
    fn i64s(&self, name: &str) -> Result<Vec<Option<i64>>, ImportError> {
        let mut out = Vec::with_capacity(self.rows());
        for a in self.arrays(name)? {
            macro_rules! push {
                ($arr:expr) => {
                    out.extend((0..a.len()).map(|i| (!$arr.is_null(i)).then(|| $arr.value(i) as i64)))
                };
            }
            if let Some(x) = a.as_primitive_opt::<Int64Type>() {
                push!(x)
            } else if let Some(x) = a.as_primitive_opt::<Int32Type>() {
                push!(x)
            } else if let Some(x) = a.as_primitive_opt::<UInt32Type>() {
                push!(x)
            } else if let Some(x) = a.as_primitive_opt::<UInt64Type>() {
                out.extend((0..a.len()).map(|i| (!x.is_null(i)).then(|| i64::try_from(x.value(i)).ok()).flatten()))
            } else {
                return Err(self.type_error(name, a, "an integer type"));
            }
        }
        Ok(out)
    }

    /// A string column (plain, large, view or dictionary-encoded), nulls as `None`.
    fn strings(&self, name: &str) -> Result<Vec<Option<String>>, ImportError> {
        let mut out = Vec::with_capacity(self.rows());
        for a in self.arrays(name)? {
            out.extend(self.string_values(name, a)?);
        }
        Ok(out)
    }

    fn string_values(&self, name: &str, a: &ArrayRef) -> Result<Vec<Option<String>>, ImportError> {
        let n = a.len();
        let owned = |i: usize, s: &str| (!a.is_null(i)).then(|| s.to_owned());
        if let Some(x) = a.as_string_opt::<i32>() {
            Ok((0..n).map(|i| owned(i, x.value(i))).collect())
        } else if let Some(x) = a.as_string_opt::<i64>() {
            Ok((0..n).map(|i| owned(i, x.value(i))).collect())
        } else if let Some(x) = a.as_string_view_opt() {
            Ok((0..n).map(|i| owned(i, x.value(i))).collect())
        } else if let Some(d) = a.as_any_dictionary_opt() {
            let values = self.string_values(name, d.values())?;
            let keys = d.normalized_keys();
            Ok((0..n).map(|i| if a.is_null(i) { None } else { values.get(keys[i]).cloned().flatten() }).collect())
        } else {
            Err(self.type_error(name, a, "a string type"))
        }
    }
}

fn read_parquet(path: &Path) -> Result<Table<'_>, ImportError> {
    use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
    let file = std::fs::File::open(path).map_err(|e| ImportError::io(path, e))?;
    let pq = |source| ImportError::Parquet { path: path.to_path_buf(), source };
    let batches = super::decode_guarded(path, "parquet", || {
        let reader = ParquetRecordBatchReaderBuilder::try_new(file).map_err(pq)?.build().map_err(pq)?;
        reader.collect::<Result<Vec<_>, _>>().map_err(|source| ImportError::Arrow { path: path.to_path_buf(), source })
    })?;
    Ok(Table { path, batches })
}

fn read_feather(path: &Path) -> Result<Table<'_>, ImportError> {
    let file = std::fs::File::open(path).map_err(|e| ImportError::io(path, e))?;
    let arrow = |source| ImportError::Arrow { path: path.to_path_buf(), source };
    let batches = super::decode_guarded(path, "Arrow IPC", || {
        let reader = arrow_ipc::reader::FileReader::try_new_buffered(file, None).map_err(arrow)?;
        reader.collect::<Result<Vec<_>, _>>().map_err(arrow)
    })?;
    Ok(Table { path, batches })
}

/// The value of a required cell, or an error naming the column and row.
fn need<T: Copy>(path: &Path, col: &[Option<T>], row: usize, name: &str) -> Result<T, ImportError> {
    col.get(row).copied().flatten().ok_or_else(|| ImportError::invalid(path, format!("row {row}: `{name}` is null")))
}

fn finite(path: &Path, values: &[f64], what: &str) -> Result<(), ImportError> {
    if values.iter().all(|v| v.is_finite()) {
        Ok(())
    } else {
        Err(ImportError::invalid(path, format!("{what} has a non-finite value")))
    }
}

// --- Map -------------------------------------------------------------------------------------

#[derive(Debug, Deserialize)]
struct JsonPoint {
    x: f64,
    y: f64,
}

#[derive(Debug, Deserialize)]
struct LaneSegment {
    id: i64,
    #[serde(default)]
    is_intersection: bool,
    #[serde(default)]
    lane_type: String,
    #[serde(default)]
    centerline: Option<Vec<JsonPoint>>,
    left_lane_boundary: Vec<JsonPoint>,
    right_lane_boundary: Vec<JsonPoint>,
    #[serde(default)]
    successors: Vec<i64>,
    #[serde(default)]
    predecessors: Vec<i64>,
    #[serde(default)]
    left_neighbor_id: Option<i64>,
    #[serde(default)]
    right_neighbor_id: Option<i64>,
}

#[derive(Debug, Deserialize)]
struct DrivableArea {
    area_boundary: Vec<JsonPoint>,
}

#[derive(Debug, Deserialize)]
struct PedestrianCrossing {
    edge1: Vec<JsonPoint>,
    edge2: Vec<JsonPoint>,
}

#[derive(Debug, Deserialize)]
struct MapArchive {
    lane_segments: BTreeMap<String, LaneSegment>,
    #[serde(default)]
    drivable_areas: BTreeMap<String, DrivableArea>,
    #[serde(default)]
    pedestrian_crossings: BTreeMap<String, PedestrianCrossing>,
}

fn xy(points: &[JsonPoint]) -> Vec<[f64; 2]> {
    points.iter().map(|p| [p.x, p.y]).collect()
}

/// Reads an AV2 map archive into a map, adding notes on derived content.
fn read_map(path: &Path, notes: &mut Vec<String>) -> Result<Map, ImportError> {
    let _span = tracing::info_span!("av2_map", path = %path.display()).entered();
    let bytes = super::read_file(path)?;
    let archive: MapArchive =
        serde_json::from_slice(&bytes).map_err(|source| ImportError::Json { path: path.to_path_buf(), source })?;
    let segments: Vec<&LaneSegment> = archive.lane_segments.values().filter(|s| s.lane_type != "BIKE").collect();
    let bike = archive.lane_segments.len() - segments.len();
    let index_of: HashMap<i64, usize> = segments.iter().enumerate().map(|(i, s)| (s.id, i)).collect();
    let refs = |ids: &[i64]| -> Vec<usize> { ids.iter().filter_map(|id| index_of.get(id).copied()).collect() };
    let mut derived = 0;
    let mut raw: Vec<RawLane> = Vec::with_capacity(segments.len());
    for s in &segments {
        let left = xy(&s.left_lane_boundary);
        let right = xy(&s.right_lane_boundary);
        for (what, pts) in [("left boundary", &left), ("right boundary", &right)] {
            finite(path, &pts.iter().flatten().copied().collect::<Vec<_>>(), &format!("lane segment {} {what}", s.id))?;
        }
        let centerline = match &s.centerline {
            Some(c) if c.len() >= 2 => xy(c),
            _ => {
                derived += 1;
                if left.len() < 2 || right.len() < 2 {
                    return Err(ImportError::invalid(
                        path,
                        format!("lane segment {} has neither a centerline nor two boundaries", s.id),
                    ));
                }
                midline(&left, &right, midline_samples(&left, &right))
            }
        };
        raw.push(RawLane {
            name: s.id.to_string(),
            centerline,
            left,
            right,
            speed_limit: None,
            successors: refs(&s.successors),
            predecessors: refs(&s.predecessors),
            left_neighbor: s.left_neighbor_id.and_then(|id| index_of.get(&id).copied()),
            right_neighbor: s.right_neighbor_id.and_then(|id| index_of.get(&id).copied()),
            connector: s.is_intersection,
            signalized: false,
        });
    }
    // Keep neighbours that run the same way (heading difference under 90° at mid-length).
    let mid_heading: Vec<f64> = raw
        .iter()
        .map(|r| {
            let c = Polyline::new(r.centerline.clone());
            c.heading_at(0.5 * c.length())
        })
        .collect();
    let mut opposite = 0;
    for i in 0..raw.len() {
        for side in [0, 1] {
            let nb = if side == 0 { &mut raw[i].left_neighbor } else { &mut raw[i].right_neighbor };
            if let Some(j) = *nb
                && wrap_angle(mid_heading[i] - mid_heading[j]).abs() >= std::f64::consts::FRAC_PI_2
            {
                *nb = None;
                opposite += 1;
            }
        }
    }
    let defaulted = super::fill_speed_limits(&mut raw);
    notes.push(format!(
        "no speed limits in Argoverse 2 maps: {defaulted} lanes get the default {DEFAULT_SPEED_LIMIT:.2} m/s \
         (speed_limit_compliance is against this default)"
    ));
    notes.push("no traffic lights in Argoverse 2 data: connectors are unsignalised; no stop lines".into());
    if derived > 0 {
        notes.push(format!("{derived} lane segments have no centerline: derived as the mid-line of their boundaries"));
    }
    if bike > 0 {
        notes.push(format!("{bike} bike lane(s) left out of the lane graph"));
    }
    if opposite > 0 {
        notes.push(format!("{opposite} opposite-direction neighbour links dropped"));
    }
    let graph = build_lane_graph(raw);
    if !graph.dropped.is_empty() {
        notes.push(format!("degenerate lane segments dropped: {}", graph.dropped.join(", ")));
    }
    let mut map = graph.map;
    for a in archive.drivable_areas.values() {
        let outline = xy(&a.area_boundary);
        finite(path, &outline.iter().flatten().copied().collect::<Vec<_>>(), "a drivable area")?;
        if outline.len() >= 3 {
            map.drivable_areas.push(Area { id: map.drivable_areas.len(), outline });
        }
    }
    for c in archive.pedestrian_crossings.values() {
        let (e1, mut e2) = (xy(&c.edge1), xy(&c.edge2));
        if e1.len() < 2 || e2.len() < 2 {
            continue;
        }
        // Walk edge 1 forward and edge 2 back; flip edge 2 if it runs the other way.
        let d = |a: [f64; 2], b: [f64; 2]| crate::geometry::distance(a, b);
        if d(e1[e1.len() - 1], e2[e2.len() - 1]) > d(e1[e1.len() - 1], e2[0]) {
            e2.reverse();
        }
        let mut outline = e1;
        outline.extend(e2.into_iter().rev());
        finite(path, &outline.iter().flatten().copied().collect::<Vec<_>>(), "a pedestrian crossing")?;
        map.crosswalks.push(Crosswalk { id: map.crosswalks.len(), outline });
    }
    Ok(map)
}

// --- Forecasting scenarios ---------------------------------------------------------------------

/// Box size (length, width in m) and kind assumed for an AV2 forecasting object type.
fn forecasting_category(object_type: &str) -> (AgentKind, f64, f64) {
    match object_type {
        "vehicle" => (AgentKind::Vehicle, 4.8, 2.0),
        "bus" => (AgentKind::Vehicle, 12.0, 2.6),
        "pedestrian" => (AgentKind::Pedestrian, 0.7, 0.7),
        "cyclist" | "motorcyclist" => (AgentKind::Bicycle, 2.0, 0.8),
        "riderless_bicycle" => (AgentKind::Bicycle, 1.8, 0.6),
        "construction" => (AgentKind::TrafficCone, 0.5, 0.5),
        _ => (AgentKind::GenericObject, 1.0, 1.0),
    }
}

fn import_forecasting(path: &Path) -> Result<Scenario, ImportError> {
    let _span = tracing::info_span!("av2_forecasting", path = %path.display()).entered();
    let table = read_parquet(path)?;
    let track_id = table.strings("track_id")?;
    let object_type = table.strings("object_type")?;
    let timestep = table.i64s("timestep")?;
    let px = table.f64s("position_x")?;
    let py = table.f64s("position_y")?;
    let heading = table.f64s("heading")?;
    let vx = table.f64s("velocity_x")?;
    let vy = table.f64s("velocity_y")?;
    let scenario_id = table.strings("scenario_id")?;
    let rows = table.rows();
    if rows == 0 {
        return Err(ImportError::Missing { path: path.to_path_buf(), what: "track rows".into() });
    }
    let mut n = 0usize;
    for (r, t) in timestep.iter().enumerate() {
        let t = t.ok_or_else(|| ImportError::invalid(path, format!("row {r}: `timestep` is null")))?;
        let t = usize::try_from(t)
            .ok()
            .filter(|&t| t < MAX_LOG_STEPS)
            .ok_or_else(|| ImportError::invalid(path, format!("row {r}: timestep {t} is out of range")))?;
        n = n.max(t + 1);
    }
    // Tracks in first-seen order; the AV separately.
    let mut order: Vec<String> = Vec::new();
    let mut states: HashMap<String, (String, Vec<Option<AgentState>>)> = HashMap::new();
    for r in 0..rows {
        let id =
            track_id[r].clone().ok_or_else(|| ImportError::invalid(path, format!("row {r}: `track_id` is null")))?;
        let t = need(path, &timestep, r, "timestep")? as usize;
        let vals = [
            need(path, &px, r, "position_x")?,
            need(path, &py, r, "position_y")?,
            need(path, &heading, r, "heading")?,
            vx[r].unwrap_or(0.0),
            vy[r].unwrap_or(0.0),
        ];
        finite(path, &vals, &format!("row {r}"))?;
        let entry = states.entry(id.clone()).or_insert_with(|| {
            order.push(id.clone());
            (object_type[r].clone().unwrap_or_default(), vec![None; n])
        });
        entry.1[t] = Some(AgentState { center: Pose::new(vals[0], vals[1], vals[2]), velocity: [vals[3], vals[4]] });
    }
    let (_, av) = states
        .remove(AV_TRACK_ID)
        .ok_or_else(|| ImportError::Missing { path: path.to_path_buf(), what: format!("`{AV_TRACK_ID}` track") })?;
    let mut notes: Vec<String> = Vec::new();
    let missing = av.iter().filter(|s| s.is_none()).count();
    let av = super::fill_nearest(&av).ok_or_else(|| ImportError::invalid(path, "the AV track has no state"))?;
    if missing > 0 {
        notes.push(format!("{missing} missing AV states filled with the nearest recorded one"));
    }
    let rear: Vec<Pose> = av.iter().map(|s| s.center).collect();
    let vel: Vec<[f64; 2]> = av.iter().map(|s| s.velocity).collect();
    let ego = ego_states(&rear, Some(&vel), LOG_DT);
    let mut agents = Vec::new();
    for (k, id) in order.iter().filter(|id| id.as_str() != AV_TRACK_ID).enumerate() {
        let Some((ty, st)) = states.remove(id) else { continue };
        let (kind, length, width) = forecasting_category(&ty);
        agents.push(AgentTrack { id: k as u32, kind, length, width, states: st });
    }
    notes.push(
        "no object sizes in Argoverse 2 forecasting data: per-category default boxes (vehicle 4.8x2.0 m, bus \
         12.0x2.6 m, pedestrian 0.7x0.7 m, cyclist 2.0x0.8 m); collision and TTC metrics use these boxes"
            .into(),
    );
    notes.push("the AV position is the AV2 ego-vehicle origin, taken as the rear axle".into());
    let dir = path.parent().unwrap_or(Path::new("."));
    let map_path = find_map(dir)?;
    let map = read_map(&map_path, &mut notes)?;
    let id = scenario_id.iter().flatten().next().cloned().unwrap_or_else(|| {
        path.file_stem().and_then(|s| s.to_str()).unwrap_or("scenario").trim_start_matches("scenario_").to_owned()
    });
    assemble(path, format!("av2_{id}"), n, map, ego, agents, notes)
}

fn assemble(
    path: &Path,
    name: String,
    n: usize,
    map: Map,
    ego: Vec<crate::state::EgoState>,
    agents: Vec<AgentTrack>,
    notes: Vec<String>,
) -> Result<Scenario, ImportError> {
    let (t0, iterations) = choose_timing(path, n, HISTORY_STEPS)?;
    let mut all_notes = timing_notes(n, t0, iterations);
    all_notes.extend(notes);
    let sc = Scenario {
        format_version: FORMAT_VERSION,
        name: file_safe(&name),
        source: ScenarioSource::Argoverse2 { file: path.display().to_string() },
        scenario_type: None,
        dt: LOG_DT,
        t0_index: t0,
        num_iterations: iterations,
        map,
        ego,
        agents,
        traffic_lights: vec![],
        route_roadblocks: vec![],
        notes: all_notes,
        commands: vec![],
        // AV2 records no box for the AV.
        ego_vehicle: None,
    };
    finish_scenario(path, sc)
}

// --- Sensor logs -------------------------------------------------------------------------------

/// Rotation matrix of a unit quaternion (normalised first; a zero quaternion is an error).
fn rotation(q: [f64; 4]) -> Option<[[f64; 3]; 3]> {
    let norm = q.iter().map(|v| v * v).sum::<f64>().sqrt();
    if !(norm.is_finite() && norm > 1e-9) {
        return None;
    }
    let [w, x, y, z] = q.map(|v| v / norm);
    Some([
        [1.0 - 2.0 * (y * y + z * z), 2.0 * (x * y - w * z), 2.0 * (x * z + w * y)],
        [2.0 * (x * y + w * z), 1.0 - 2.0 * (x * x + z * z), 2.0 * (y * z - w * x)],
        [2.0 * (x * z - w * y), 2.0 * (y * z + w * x), 1.0 - 2.0 * (x * x + y * y)],
    ])
}

fn mat_mul(a: &[[f64; 3]; 3], b: &[[f64; 3]; 3]) -> [[f64; 3]; 3] {
    let mut m = [[0.0; 3]; 3];
    for (i, row) in m.iter_mut().enumerate() {
        for (j, v) in row.iter_mut().enumerate() {
            *v = (0..3).map(|k| a[i][k] * b[k][j]).sum();
        }
    }
    m
}

/// A rigid transform: rotation and translation (city ← ego, or ego ← object).
#[derive(Debug, Clone, Copy)]
struct Se3 {
    r: [[f64; 3]; 3],
    t: [f64; 3],
}

impl Se3 {
    fn compose(&self, other: &Se3) -> Se3 {
        let r = mat_mul(&self.r, &other.r);
        let t = [0, 1, 2].map(|i| (0..3).map(|k| self.r[i][k] * other.t[k]).sum::<f64>() + self.t[i]);
        Se3 { r, t }
    }

    /// Planar pose: translation x, y and the yaw of the rotated x axis.
    fn pose(&self) -> Pose {
        Pose::new(self.t[0], self.t[1], self.r[1][0].atan2(self.r[0][0]))
    }
}

/// Per-row SE(3) transforms from `qw, qx, qy, qz, tx_m, ty_m, tz_m` columns.
fn transforms(table: &Table) -> Result<Vec<Se3>, ImportError> {
    let cols: Vec<Vec<Option<f64>>> =
        ["qw", "qx", "qy", "qz", "tx_m", "ty_m", "tz_m"].iter().map(|c| table.f64s(c)).collect::<Result<_, _>>()?;
    (0..table.rows())
        .map(|r| {
            let v: Vec<f64> = cols.iter().map(|c| c[r].unwrap_or(f64::NAN)).collect();
            finite(table.path, &v, &format!("row {r} (pose)"))?;
            let rot = rotation([v[0], v[1], v[2], v[3]])
                .ok_or_else(|| ImportError::invalid(table.path, format!("row {r}: zero quaternion")))?;
            Ok(Se3 { r: rot, t: [v[4], v[5], v[6]] })
        })
        .collect()
}

/// Kind of an AV2 sensor-dataset annotation category.
fn sensor_kind(category: &str) -> AgentKind {
    match category {
        "PEDESTRIAN" | "OFFICIAL_SIGNALER" | "WHEELCHAIR" | "STROLLER" => AgentKind::Pedestrian,
        "BICYCLIST" | "MOTORCYCLIST" | "WHEELED_RIDER" | "BICYCLE" | "MOTORCYCLE" | "WHEELED_DEVICE" => {
            AgentKind::Bicycle
        }
        "CONSTRUCTION_CONE" | "CONSTRUCTION_BARREL" => AgentKind::TrafficCone,
        "BOLLARD" => AgentKind::Barrier,
        "SIGN" | "STOP_SIGN" | "MOBILE_PEDESTRIAN_CROSSING_SIGN" | "MESSAGE_BOARD_TRAILER" => AgentKind::CzoneSign,
        c if c.contains("VEHICLE")
            || c.contains("BUS")
            || c.contains("TRUCK")
            || c.contains("TRAILER")
            || c == "TRUCK_CAB" =>
        {
            AgentKind::Vehicle
        }
        _ => AgentKind::GenericObject,
    }
}

fn import_sensor_log(dir: &Path, annotations_path: &Path) -> Result<Scenario, ImportError> {
    let _span = tracing::info_span!("av2_sensor_log", dir = %dir.display()).entered();
    let ann = read_feather(annotations_path)?;
    let pose_path = dir.join("city_SE3_egovehicle.feather");
    let poses = read_feather(&pose_path)?;

    // Ego poses by timestamp.
    let pose_ts = poses.i64s("timestamp_ns")?;
    let pose_tf = transforms(&poses)?;
    let mut ego_by_ts: Vec<(i64, Se3)> = Vec::with_capacity(pose_ts.len());
    for (r, tf) in pose_tf.into_iter().enumerate() {
        ego_by_ts.push((need(&pose_path, &pose_ts, r, "timestamp_ns")?, tf));
    }
    ego_by_ts.sort_by_key(|p| p.0);
    let pose_at = |ts: i64| -> Option<Se3> {
        let i = ego_by_ts.partition_point(|p| p.0 < ts);
        [i.checked_sub(1), Some(i)]
            .into_iter()
            .flatten()
            .filter_map(|j| ego_by_ts.get(j))
            .filter(|p| (p.0 - ts).abs() <= POSE_MATCH_TOLERANCE_NS)
            .min_by_key(|p| (p.0 - ts).abs())
            .map(|p| p.1)
    };

    // Steps = the annotated sweeps.
    let ts = ann.i64s("timestamp_ns")?;
    let mut sweeps: Vec<i64> = Vec::with_capacity(ts.len());
    for r in 0..ts.len() {
        sweeps.push(need(annotations_path, &ts, r, "timestamp_ns")?);
    }
    sweeps.sort_unstable();
    sweeps.dedup();
    let n = sweeps.len();
    if n > MAX_LOG_STEPS {
        return Err(ImportError::invalid(annotations_path, format!("{n} sweeps exceed the supported {MAX_LOG_STEPS}")));
    }
    let step_of: HashMap<i64, usize> = sweeps.iter().enumerate().map(|(i, &t)| (t, i)).collect();
    let mut ego_tf: Vec<Se3> = Vec::with_capacity(n);
    for &t in &sweeps {
        ego_tf.push(pose_at(t).ok_or_else(|| {
            ImportError::invalid(&pose_path, format!("no ego pose within 5 ms of annotated sweep {t} ns"))
        })?);
    }
    let times: Vec<f64> = sweeps.iter().map(|&t| (t - sweeps[0]) as f64 / NS_PER_S).collect();
    let mut notes: Vec<String> = Vec::new();
    if n >= 2 {
        let max_jitter = times.windows(2).map(|w| (w[1] - w[0] - LOG_DT).abs()).fold(0.0, f64::max);
        if max_jitter > 0.5 * LOG_DT {
            return Err(ImportError::invalid(
                annotations_path,
                format!("sweeps are not at 10 Hz (a gap deviates from 0.1 s by {max_jitter:.3} s)"),
            ));
        }
        notes.push(format!(
            "sweep timestamps deviate from the 0.1 s grid by up to {:.1} ms (ignored)",
            1e3 * max_jitter
        ));
    }
    let ego_poses: Vec<Pose> = ego_tf.iter().map(|t| t.pose()).collect();
    let ego = ego_states(&ego_poses, None, LOG_DT);

    // Cuboids → city-frame boxes per track.
    let uuid = ann.strings("track_uuid")?;
    let category = ann.strings("category")?;
    let length = ann.f64s("length_m")?;
    let width = ann.f64s("width_m")?;
    let obj_tf = transforms(&ann)?;
    struct Pending {
        kind: AgentKind,
        lengths: Vec<f64>,
        widths: Vec<f64>,
        poses: Vec<Option<Pose>>,
    }
    let mut order: Vec<String> = Vec::new();
    let mut tracks: HashMap<String, Pending> = HashMap::new();
    for r in 0..ann.rows() {
        let id =
            uuid[r].clone().ok_or_else(|| ImportError::invalid(annotations_path, format!("row {r}: null uuid")))?;
        let step = step_of[&need(annotations_path, &ts, r, "timestamp_ns")?];
        let city = ego_tf[step].compose(&obj_tf[r]);
        let entry = tracks.entry(id.clone()).or_insert_with(|| {
            order.push(id.clone());
            Pending {
                kind: sensor_kind(category[r].as_deref().unwrap_or("")),
                lengths: vec![],
                widths: vec![],
                poses: vec![None; n],
            }
        });
        entry.poses[step] = Some(city.pose());
        for (v, out) in [(length[r], &mut entry.lengths), (width[r], &mut entry.widths)] {
            if let Some(v) = v.filter(|v| v.is_finite() && *v > 0.0) {
                out.push(v);
            }
        }
    }
    let median = |mut v: Vec<f64>| {
        v.sort_by(f64::total_cmp);
        v.get(v.len() / 2).copied()
    };
    let mut agents = Vec::with_capacity(order.len());
    for (k, id) in order.iter().enumerate() {
        let Some(p) = tracks.remove(id) else { continue };
        let (Some(length), Some(width)) = (median(p.lengths), median(p.widths)) else { continue };
        let states = (0..n)
            .map(|i| {
                let pose = p.poses[i]?;
                // Velocity from the neighbouring sweeps this track is seen in (central where possible).
                let before = i.checked_sub(1).and_then(|j| p.poses[j].map(|q| (j, q)));
                let after = p.poses.get(i + 1).copied().flatten().map(|q| (i + 1, q));
                let (a, b) = match (before, after) {
                    (Some(a), Some(b)) => (a, b),
                    (Some(a), None) => (a, (i, pose)),
                    (None, Some(b)) => ((i, pose), b),
                    (None, None) => ((i, pose), (i, pose)),
                };
                let dt = times[b.0] - times[a.0];
                let velocity = if dt > 0.0 { [(b.1.x - a.1.x) / dt, (b.1.y - a.1.y) / dt] } else { [0.0, 0.0] };
                Some(AgentState { center: pose, velocity })
            })
            .collect();
        agents.push(AgentTrack { id: k as u32, kind: p.kind, length, width, states });
    }
    notes.push("cuboids composed with the ego pose of their sweep; agent velocities are finite differences".into());
    notes.push("the ego is the AV2 ego-vehicle origin (rear axle); its velocity is a finite difference".into());
    let map_path = find_map(dir)?;
    let map = read_map(&map_path, &mut notes)?;
    let log_id = dir.file_name().and_then(|s| s.to_str()).unwrap_or("log").to_owned();
    assemble(annotations_path, format!("av2_log_{log_id}"), n, map, ego, agents, notes)
}

#[cfg(test)]
mod tests {
    use super::super::test_support::{corrupt_and_import, sample, temp_dir};
    use super::super::{ego_on_lane_fraction, summary_line};
    use super::*;
    use arrow_array::Int64Array;
    use std::sync::Arc;

    const FORECASTING: &str = "av2/0a1e6f0a-1817-4a98-b02e-db8c9327d151";
    const LOGS: [&str; 2] = ["av2/adcf7d18-0510-35b0-a2fa-b4cea13a6d76", "av2/7fab2350-7eaf-3b7e-a39d-6937a4c1bede"];

    #[test]
    fn forecasting_sample_imports() {
        let Some(dir) = sample(FORECASTING) else { return };
        let mut scenarios = import_av2(&dir).unwrap();
        assert_eq!(scenarios.len(), 1);
        let sc = &mut scenarios[0];
        sc.validate().unwrap();
        println!("{}", summary_line(sc));
        assert_eq!(sc.log_len(), 110);
        // 58 tracks = the AV + 57 others.
        assert_eq!(sc.agents.len(), 57);
        assert_eq!((sc.t0_index, sc.num_iterations), (20, 89));
        // 71 lane segments, 37 of them bike lanes (left out).
        assert_eq!(sc.map.lanes.len(), 34);
        assert!(sc.notes.iter().any(|n| n.contains("37 bike lane(s)")));
        assert!(!sc.map.drivable_areas.is_empty() && !sc.map.crosswalks.is_empty());
        assert!(sc.map.lanes.iter().all(|l| l.speed_limit == Some(DEFAULT_SPEED_LIMIT)));
        assert!(sc.traffic_lights.is_empty());
        let frac = ego_on_lane_fraction(sc);
        println!("av2 forecasting ego-on-lane fraction {frac:.3}");
        assert!(frac >= 0.8, "ego on lane fraction {frac}");
    }

    #[test]
    fn sensor_logs_import() {
        for rel in LOGS {
            let Some(dir) = sample(rel) else { return };
            let mut scenarios = import_av2(&dir).unwrap();
            let sc = &mut scenarios[0];
            sc.validate().unwrap();
            println!("{}", summary_line(sc));
            assert!(sc.log_len() >= 150, "15.5 s at 10 Hz, got {}", sc.log_len());
            assert!(sc.agents.len() > 10);
            assert!(sc.notes.iter().any(|n| n.contains("mid-line")));
            let frac = ego_on_lane_fraction(sc);
            println!("av2 sensor log {rel} ego-on-lane fraction {frac:.3}");
            assert!(frac >= 0.8, "ego on lane fraction {frac}");
            // Vehicles near the ego move consistently with their finite-difference velocity.
            let moving = sc.agents.iter().filter(|a| a.states.iter().flatten().any(|s| s.speed() > 1.0)).count();
            assert!(moving > 0);
        }
    }

    #[test]
    fn quaternion_composition() {
        // 90° yaw about z: the object 1 m ahead of the ego lies 1 m "north" of it in the city.
        let half = std::f64::consts::FRAC_PI_4;
        let ego = Se3 { r: rotation([half.cos(), 0.0, 0.0, half.sin()]).unwrap(), t: [10.0, 5.0, 0.0] };
        let obj = Se3 { r: rotation([1.0, 0.0, 0.0, 0.0]).unwrap(), t: [1.0, 0.0, 0.0] };
        let p = ego.compose(&obj).pose();
        assert!((p.x - 10.0).abs() < 1e-12 && (p.y - 6.0).abs() < 1e-12);
        assert!((p.heading - std::f64::consts::FRAC_PI_2).abs() < 1e-12);
        assert!(rotation([0.0; 4]).is_none());
    }

    /// A parquet file whose integer column's dictionary page is marked as an index page: the
    /// data pages then refer to a dictionary that was never read. parquet 60.2's reader panics
    /// there ("Decoder for dict should have been set"; found by `asyncdriver-fuzz --targets
    /// av2`); the import must fail with an error instead.
    #[test]
    fn a_data_page_without_its_dictionary_is_an_error_not_a_panic() {
        use parquet::arrow::ArrowWriter;
        use parquet::file::reader::{FileReader, SerializedFileReader};
        let steps: Vec<i64> = (0..200).map(|i| i % 3).collect();
        let batch = RecordBatch::try_from_iter([("timestep", Arc::new(Int64Array::from(steps)) as ArrayRef)]).unwrap();
        let mut bytes = Vec::new();
        let mut writer = ArrowWriter::try_new(&mut bytes, batch.schema(), None).unwrap();
        writer.write(&batch).unwrap();
        writer.close().unwrap();
        let scratch = temp_dir("av2-dict");
        let path = scratch.join("scenario_dict.parquet");
        std::fs::write(&path, &bytes).unwrap();
        let reader = SerializedFileReader::new(std::fs::File::open(&path).unwrap()).unwrap();
        let at = reader.metadata().row_group(0).column(0).dictionary_page_offset().expect("a dictionary page") as usize;
        // Compact thrift: field 1 (page type, i32) = zigzag(2) DICTIONARY_PAGE.
        assert_eq!(&bytes[at..at + 2], &[0x15, 0x04], "page header layout");
        bytes[at + 1] = 0x02; // INDEX_PAGE
        std::fs::write(&path, &bytes).unwrap();
        let err = read_parquet(&path).map(|t| t.rows()).unwrap_err();
        println!("{err}");
        assert!(matches!(err, ImportError::DecoderPanic { .. } | ImportError::Parquet { .. }), "{err}");
    }

    #[test]
    fn corrupted_copies_never_panic() {
        let Some(dir) = sample(FORECASTING) else { return };
        let scratch = temp_dir("av2");
        let parquet = list_dir(&dir).unwrap().into_iter().find(|p| is_named(p, "scenario_", ".parquet")).unwrap();
        let map = find_map(&dir).unwrap();
        // Corrupt the parquet with an intact map beside it, then the map with an intact parquet.
        let pq_target = scratch.join(parquet.file_name().unwrap());
        std::fs::copy(&map, scratch.join(map.file_name().unwrap())).unwrap();
        let rejected = corrupt_and_import(&parquet, &pq_target, 0x5EED_0002, |p| import_av2(p));
        println!("parquet: {rejected} of 20 corrupted copies rejected");
        assert!(rejected >= 8, "every truncation must be rejected");
        std::fs::copy(&parquet, &pq_target).unwrap();
        let map_target = scratch.join(map.file_name().unwrap());
        let rejected = corrupt_and_import(&map, &map_target, 0x5EED_0003, |_| import_av2(&pq_target));
        println!("map JSON: {rejected} of 20 corrupted copies rejected");
        assert!(rejected >= 8);
        // Sensor-log feathers.
        let Some(log) = sample(LOGS[0]) else { return };
        let log_dir = scratch.join("log");
        std::fs::create_dir_all(log_dir.join("map")).unwrap();
        let log_map = find_map(&log).unwrap();
        std::fs::copy(&log_map, log_dir.join("map").join(log_map.file_name().unwrap())).unwrap();
        for name in ["annotations.feather", "city_SE3_egovehicle.feather"] {
            for other in ["annotations.feather", "city_SE3_egovehicle.feather"] {
                std::fs::copy(log.join(other), log_dir.join(other)).unwrap();
            }
            let rejected =
                corrupt_and_import(&log.join(name), &log_dir.join(name), 0x5EED_0004, |_| import_av2(&log_dir));
            println!("{name}: {rejected} of 20 corrupted copies rejected");
            assert!(rejected >= 8);
        }
        let _ = std::fs::remove_dir_all(scratch);
    }
}
