//! Waymo Open Motion Dataset `Scenario` records (TFRecord of protobuf).
//!
//! The message structs below carry the field numbers of waymo-open-dataset's `scenario.proto`
//! and `map.proto` (package `waymo.open_dataset`), reduced to the fields we read; prost skips
//! the rest (lidar, camera tokens, speed bumps, driveways, ...).
//!
//! Mapping:
//! - **Lanes**: `LaneCenter` polylines (x, y; z dropped), `speed_limit_mph` → m/s, entry/exit
//!   lanes → predecessors/successors, the left/right neighbour with the longest overlap → our
//!   single neighbour. Bike lanes are left out of the lane graph.
//! - **Boundaries**: where a `BoundarySegment` covers a centerline point, the point is projected
//!   onto that road line/edge; elsewhere (typically inside intersections, or when the projection
//!   is on the wrong side or over 4 m away) the centerline is offset by half a 3.7 m lane.
//! - **Connectors** (lanes inside intersections): lanes with a traffic-signal state, lanes Waymo
//!   marks `interpolating`, and boundary-less lanes that start where a lane branches or end where
//!   lanes merge. Connector speed limits missing in the source take the highest limit of the
//!   lanes they join.
//! - **Traffic lights**: `dynamic_map_states[step].lane_states` → one [`SignalState`] track per
//!   signalised lane (stop/arrow-stop/flashing-stop → red, caution → yellow, go → green).
//! - **Stop signs** → stop lines at the start of the connectors the sign's lanes lead into.
//! - **Tracks**: vehicles, pedestrians, cyclists, others (as generic objects); the box size is
//!   the median over valid states. The SDC (`sdc_track_index`) is the expert ego.
//! - **Timing**: `t0_index = current_time_index` (10), so the history has 11 states.
//! - No drivable-area polygons (road edges are lines): drivable area = lanes and connectors.

use super::{
    DEFAULT_LANE_WIDTH, DEFAULT_SPEED_LIMIT, ImportError, LOG_DT, MAX_LOG_STEPS, MPH_TO_MPS, RawLane, build_lane_graph,
    choose_timing, ego_states, file_safe, fill_nearest, finish_scenario, read_file, rear_axle_from_center, tfrecord,
    timing_notes,
};
use crate::geometry::{Polyline, Pose, distance};
use crate::map::{Crosswalk, LaneId, Map, StopLine};
use crate::scenario::{AgentTrack, FORMAT_VERSION, Scenario, ScenarioSource, TrafficLightTrack};
use crate::state::{AgentKind, AgentState, EgoState, SignalState, VehicleParameters};
use prost::Message;
use std::collections::HashMap;
use std::path::Path;

/// A recorded SDC box within this much (m, length and width) of the Pacifica's is the Pacifica.
const PACIFICA_BOX_TOLERANCE_M: f64 = 0.25;
/// Farthest a road line/edge may be from the centerline to serve as the lane's boundary (m).
const MAX_BOUNDARY_DISTANCE: f64 = 4.0;
/// Depth of a stop-line polygon along the lane (m).
const STOP_LINE_DEPTH: f64 = 1.0;

/// `Track.ObjectType` values.
const TYPE_VEHICLE: i32 = 1;
const TYPE_PEDESTRIAN: i32 = 2;
const TYPE_CYCLIST: i32 = 3;
/// `LaneCenter.LaneType::TYPE_BIKE_LANE`.
const LANE_TYPE_BIKE: i32 = 3;

/// `scenario.proto` `Scenario`.
#[derive(Clone, PartialEq, Message)]
pub struct WaymoScenario {
    /// Unique id of the scenario; the imported name is `waymo_<id>` (`record<N>` when absent).
    #[prost(string, optional, tag = "5")]
    pub scenario_id: Option<String>,
    /// Time of each log step (s); only checked for the supported 0.1 s period (within 10 %).
    #[prost(double, repeated, tag = "1")]
    pub timestamps_seconds: Vec<f64>,
    /// Log step that is "now" in WOMD's prediction task (10): the preferred `t0_index`; absent
    /// means 10.
    #[prost(int32, optional, tag = "10")]
    pub current_time_index: Option<i32>,
    /// Every recorded object, the SDC included.
    #[prost(message, repeated, tag = "2")]
    pub tracks: Vec<Track>,
    /// Traffic-signal states, one entry per log step.
    #[prost(message, repeated, tag = "7")]
    pub dynamic_map_states: Vec<DynamicMapState>,
    /// The static map: lanes, road lines and edges, stop signs, crosswalks.
    #[prost(message, repeated, tag = "8")]
    pub map_features: Vec<MapFeature>,
    /// Index into [`WaymoScenario::tracks`] of the self-driving car, the expert ego; required.
    #[prost(int32, optional, tag = "6")]
    pub sdc_track_index: Option<i32>,
}

/// `scenario.proto` `ObjectState` (box centre, size, heading, global velocity).
#[derive(Clone, PartialEq, Message)]
pub struct ObjectState {
    /// Box centre x, global frame (m).
    #[prost(double, optional, tag = "2")]
    pub center_x: Option<f64>,
    /// Box centre y, global frame (m).
    #[prost(double, optional, tag = "3")]
    pub center_y: Option<f64>,
    /// Box length along the heading (m).
    #[prost(float, optional, tag = "5")]
    pub length: Option<f32>,
    /// Box width (m).
    #[prost(float, optional, tag = "6")]
    pub width: Option<f32>,
    /// Box heading, global frame (rad).
    #[prost(float, optional, tag = "8")]
    pub heading: Option<f32>,
    /// Velocity x, global frame (m/s); absent reads as 0.
    #[prost(float, optional, tag = "9")]
    pub velocity_x: Option<f32>,
    /// Velocity y, global frame (m/s); absent reads as 0.
    #[prost(float, optional, tag = "10")]
    pub velocity_y: Option<f32>,
    /// Whether the object was observed at this step; absent means not.
    #[prost(bool, optional, tag = "11")]
    pub valid: Option<bool>,
}

/// `scenario.proto` `Track`.
#[derive(Clone, PartialEq, Message)]
pub struct Track {
    /// Object id, unique within the scenario; the agent id (the track's index when absent).
    #[prost(int32, optional, tag = "1")]
    pub id: Option<i32>,
    /// `Track.ObjectType`: 1 vehicle, 2 pedestrian, 3 cyclist; anything else becomes a generic
    /// object.
    #[prost(int32, optional, tag = "2")]
    pub object_type: Option<i32>,
    /// One state per log step, aligned with [`WaymoScenario::timestamps_seconds`].
    #[prost(message, repeated, tag = "3")]
    pub states: Vec<ObjectState>,
}

/// `scenario.proto` `DynamicMapState`: signal states at one step.
#[derive(Clone, PartialEq, Message)]
pub struct DynamicMapState {
    /// One entry per signal-controlled lane.
    #[prost(message, repeated, tag = "1")]
    pub lane_states: Vec<TrafficSignalLaneState>,
}

/// `map.proto` `TrafficSignalLaneState`.
#[derive(Clone, PartialEq, Message)]
pub struct TrafficSignalLaneState {
    /// Feature id of the lane the signal controls.
    #[prost(int64, optional, tag = "1")]
    pub lane: Option<i64>,
    /// `TrafficSignalLaneState.State`: 0 unknown; 1–3 arrow stop / caution / go; 4–6 stop /
    /// caution / go; 7–8 flashing stop / caution.
    #[prost(int32, optional, tag = "2")]
    pub state: Option<i32>,
}

/// `map.proto` `MapFeature`: the `feature_data` oneof is read as separate optional fields
/// (identical on the wire).
#[derive(Clone, PartialEq, Message)]
pub struct MapFeature {
    /// Feature id, unique within the scenario; lane links, boundaries, stop signs and signal
    /// states refer to it.
    #[prost(int64, optional, tag = "1")]
    pub id: Option<i64>,
    /// Set when the feature is a lane centerline.
    #[prost(message, optional, tag = "3")]
    pub lane: Option<LaneCenter>,
    /// Set when the feature is a painted road line.
    #[prost(message, optional, tag = "4")]
    pub road_line: Option<PolylineFeature>,
    /// Set when the feature is a road edge (kerb, median).
    #[prost(message, optional, tag = "5")]
    pub road_edge: Option<PolylineFeature>,
    /// Set when the feature is a stop sign.
    #[prost(message, optional, tag = "7")]
    pub stop_sign: Option<StopSign>,
    /// Set when the feature is a crosswalk.
    #[prost(message, optional, tag = "8")]
    pub crosswalk: Option<PolygonFeature>,
}

/// `map.proto` `MapPoint`.
#[derive(Clone, PartialEq, Message)]
pub struct MapPoint {
    /// x, global frame (m).
    #[prost(double, optional, tag = "1")]
    pub x: Option<f64>,
    /// y, global frame (m).
    #[prost(double, optional, tag = "2")]
    pub y: Option<f64>,
}

/// `map.proto` `BoundarySegment`.
#[derive(Clone, PartialEq, Message)]
pub struct BoundarySegment {
    /// First index into the lane's polyline that this boundary runs beside (0 when absent).
    #[prost(int32, optional, tag = "1")]
    pub lane_start_index: Option<i32>,
    /// Last index, inclusive (when absent, the segment covers no point).
    #[prost(int32, optional, tag = "2")]
    pub lane_end_index: Option<i32>,
    /// Feature id of the road line or road edge.
    #[prost(int64, optional, tag = "3")]
    pub boundary_feature_id: Option<i64>,
}

/// `map.proto` `LaneNeighbor`.
#[derive(Clone, PartialEq, Message)]
pub struct LaneNeighbor {
    /// Feature id of the neighbouring lane.
    #[prost(int64, optional, tag = "1")]
    pub feature_id: Option<i64>,
    /// First index into this lane's polyline alongside the neighbour.
    #[prost(int32, optional, tag = "2")]
    pub self_start_index: Option<i32>,
    /// Last index alongside the neighbour; the neighbour with the longest span is kept.
    #[prost(int32, optional, tag = "3")]
    pub self_end_index: Option<i32>,
}

/// `map.proto` `LaneCenter`.
#[derive(Clone, PartialEq, Message)]
pub struct LaneCenter {
    /// Speed limit (mph); absent or non-positive means none given.
    #[prost(double, optional, tag = "1")]
    pub speed_limit_mph: Option<f64>,
    /// `LaneCenter.LaneType`: 0 undefined, 1 freeway, 2 surface street, 3 bike lane (left out).
    #[prost(int32, optional, tag = "2")]
    pub lane_type: Option<i32>,
    /// Whether the lane interpolates between two other lanes (WOMD's lanes through
    /// intersections); marks a connector.
    #[prost(bool, optional, tag = "3")]
    pub interpolating: Option<bool>,
    /// Centerline, in the direction of travel.
    #[prost(message, repeated, tag = "8")]
    pub polyline: Vec<MapPoint>,
    /// Feature ids of the lanes that lead into this one (predecessors).
    #[prost(int64, repeated, tag = "9")]
    pub entry_lanes: Vec<i64>,
    /// Feature ids of the lanes this one leads into (successors).
    #[prost(int64, repeated, tag = "10")]
    pub exit_lanes: Vec<i64>,
    /// Road lines / edges along the left side, each over a range of polyline indices.
    #[prost(message, repeated, tag = "13")]
    pub left_boundaries: Vec<BoundarySegment>,
    /// Road lines / edges along the right side, each over a range of polyline indices.
    #[prost(message, repeated, tag = "14")]
    pub right_boundaries: Vec<BoundarySegment>,
    /// Adjacent lanes on the left; the one alongside for the longest span becomes the neighbour.
    #[prost(message, repeated, tag = "11")]
    pub left_neighbors: Vec<LaneNeighbor>,
    /// Adjacent lanes on the right; chosen as on the left.
    #[prost(message, repeated, tag = "12")]
    pub right_neighbors: Vec<LaneNeighbor>,
}

/// `map.proto` `RoadLine` / `RoadEdge` (same layout: type 1, polyline 2).
#[derive(Clone, PartialEq, Message)]
pub struct PolylineFeature {
    /// The line's points.
    #[prost(message, repeated, tag = "2")]
    pub polyline: Vec<MapPoint>,
}

/// `map.proto` `StopSign`.
#[derive(Clone, PartialEq, Message)]
pub struct StopSign {
    /// Feature ids of the lanes the sign controls.
    #[prost(int64, repeated, tag = "1")]
    pub lane: Vec<i64>,
}

/// `map.proto` `Crosswalk` (polygon 1).
#[derive(Clone, PartialEq, Message)]
pub struct PolygonFeature {
    /// Outline vertices of the crosswalk.
    #[prost(message, repeated, tag = "1")]
    pub polygon: Vec<MapPoint>,
}

/// Imports every `Scenario` record of a Waymo Open Motion TFRecord file.
pub fn import_waymo(path: impl AsRef<Path>) -> Result<Vec<Scenario>, ImportError> {
    let path = path.as_ref();
    let _span = tracing::info_span!("import_waymo", path = %path.display()).entered();
    let bytes = read_file(path)?;
    let records =
        tfrecord::read_records(&bytes).map_err(|source| ImportError::TfRecord { path: path.to_path_buf(), source })?;
    if records.is_empty() {
        return Err(ImportError::Missing { path: path.to_path_buf(), what: "TFRecord record".into() });
    }
    records.iter().enumerate().map(|(i, r)| decode_record(path, i, r)).collect()
}

/// Decodes and converts one `Scenario` record.
fn decode_record(path: &Path, index: usize, record: &[u8]) -> Result<Scenario, ImportError> {
    let msg = WaymoScenario::decode(record).map_err(|source| ImportError::Protobuf {
        path: path.to_path_buf(),
        record: index,
        source,
    })?;
    convert(path, index, &msg)
}

/// Imports record `index` of a Waymo Open Motion TFRecord file, decoding only that record.
pub fn import_waymo_record(path: impl AsRef<Path>, index: usize) -> Result<Scenario, ImportError> {
    let path = path.as_ref();
    let _span = tracing::info_span!("import_waymo_record", path = %path.display(), index).entered();
    let bytes = read_file(path)?;
    let records =
        tfrecord::read_records(&bytes).map_err(|source| ImportError::TfRecord { path: path.to_path_buf(), source })?;
    let record = records
        .get(index)
        .ok_or_else(|| ImportError::invalid(path, format!("holds {} records, not {}", records.len(), index + 1)))?;
    decode_record(path, index, record)
}

fn point(p: &MapPoint) -> [f64; 2] {
    [p.x.unwrap_or(f64::NAN), p.y.unwrap_or(f64::NAN)]
}

fn points(ps: &[MapPoint]) -> Vec<[f64; 2]> {
    ps.iter().map(point).collect()
}

pub(crate) fn signal_state(state: i32) -> SignalState {
    match state {
        // ARROW_STOP, STOP, FLASHING_STOP
        1 | 4 | 7 => SignalState::Red,
        // ARROW_CAUTION, CAUTION, FLASHING_CAUTION
        2 | 5 | 8 => SignalState::Yellow,
        // ARROW_GO, GO
        3 | 6 => SignalState::Green,
        _ => SignalState::Unknown,
    }
}

/// Default box sizes (length, width in m) where a track gives none.
fn default_size(kind: AgentKind) -> (f64, f64) {
    match kind {
        AgentKind::Vehicle => (4.8, 2.0),
        AgentKind::Pedestrian => (0.6, 0.6),
        AgentKind::Bicycle => (1.8, 0.7),
        _ => (1.0, 1.0),
    }
}

fn median(mut v: Vec<f64>) -> Option<f64> {
    if v.is_empty() {
        return None;
    }
    v.sort_by(f64::total_cmp);
    Some(v[v.len() / 2])
}

/// A centerline with consecutive duplicates removed, remembering each kept point's index in the
/// source polyline (boundary segments refer to source indices).
fn dedup_with_index(pts: &[[f64; 2]]) -> (Vec<[f64; 2]>, Vec<usize>) {
    let mut out: Vec<[f64; 2]> = Vec::with_capacity(pts.len());
    let mut idx = Vec::with_capacity(pts.len());
    for (i, p) in pts.iter().enumerate() {
        if out.last().is_none_or(|q| (q[0] - p[0]).hypot(q[1] - p[1]) > 1e-9) {
            out.push(*p);
            idx.push(i);
        }
    }
    (out, idx)
}

/// Boundary points of one side of a lane, one per centerline point: the nearest qualifying
/// point of the road lines/edges that the lane's boundary segments name for it. Returns the points and
/// how many of them fell back to the default offset.
fn lane_side(
    center: &[[f64; 2]],
    source_index: &[usize],
    segments: &[BoundarySegment],
    features: &HashMap<i64, Polyline>,
    side: f64,
) -> (Vec<[f64; 2]>, usize) {
    let n = center.len();
    let mut fell_back = 0;
    let out = (0..n)
        .map(|k| {
            let a = center[k.saturating_sub(1)];
            let b = center[(k + 1).min(n - 1)];
            let h = (b[1] - a[1]).atan2(b[0] - a[0]);
            let (s, c) = h.sin_cos();
            let p = center[k];
            let src = source_index[k] as i64;
            let projected = segments
                .iter()
                .filter(|seg| {
                    let lo = seg.lane_start_index.unwrap_or(0) as i64;
                    let hi = seg.lane_end_index.unwrap_or(-1) as i64;
                    lo <= src && src <= hi
                })
                .filter_map(|seg| features.get(&seg.boundary_feature_id?))
                .map(|line| {
                    let proj = line.project(p);
                    line.point_at(proj.s)
                })
                .filter(|q| {
                    let dx = q[0] - p[0];
                    let dy = q[1] - p[1];
                    // Signed lateral offset: positive to the left of the direction of travel.
                    let lateral = c * dy - s * dx;
                    let dist = dx.hypot(dy);
                    dist <= MAX_BOUNDARY_DISTANCE && lateral * side > 0.0
                })
                // Several lines may qualify (inferred candidates list every line nearby): the
                // nearest one bounds the lane.
                .min_by(|a, b| distance(*a, p).total_cmp(&distance(*b, p)));
            match projected {
                Some(q) => q,
                None => {
                    fell_back += 1;
                    let d = side * DEFAULT_LANE_WIDTH / 2.0;
                    [p[0] - d * s, p[1] + d * c]
                }
            }
        })
        .collect();
    (out, fell_back)
}

fn longest_neighbor(list: &[LaneNeighbor], index_of: &HashMap<i64, usize>) -> Option<usize> {
    list.iter()
        .filter_map(|nb| {
            let idx = *index_of.get(&nb.feature_id?)?;
            let span = nb.self_end_index.unwrap_or(0) as i64 - nb.self_start_index.unwrap_or(0) as i64;
            Some((idx, span))
        })
        .max_by_key(|&(_, span)| span)
        .map(|(idx, _)| idx)
}

pub(crate) fn convert(path: &Path, record: usize, msg: &WaymoScenario) -> Result<Scenario, ImportError> {
    let _span = tracing::info_span!("waymo_convert", record).entered();
    let invalid = |reason: String| ImportError::invalid(path, format!("record {record}: {reason}"));
    let mut notes: Vec<String> = Vec::new();

    let sdc = msg.sdc_track_index.ok_or_else(|| invalid("sdc_track_index is missing".into()))?;
    let sdc = usize::try_from(sdc)
        .ok()
        .filter(|&i| i < msg.tracks.len())
        .ok_or_else(|| invalid(format!("sdc_track_index {sdc} is not one of the {} tracks", msg.tracks.len())))?;
    let n = msg.tracks[sdc].states.len();
    if n > MAX_LOG_STEPS {
        return Err(invalid(format!("the SDC track has {n} states, more than the supported {MAX_LOG_STEPS}")));
    }
    if msg.timestamps_seconds.len() >= 2 {
        let ts = &msg.timestamps_seconds;
        let dt = median(ts.windows(2).map(|w| w[1] - w[0]).collect()).unwrap_or(LOG_DT);
        let supported = (dt - LOG_DT).abs() <= 0.1 * LOG_DT;
        if !supported {
            return Err(invalid(format!("sample period {dt} s is not the supported {LOG_DT} s")));
        }
    }
    let current = msg.current_time_index.unwrap_or(10).max(0) as usize;
    let (t0, iterations) = choose_timing(path, n, current)?;

    let (agents, sdc_states, sdc_box) = read_tracks(msg, sdc, n, &invalid)?;
    let (ego, ego_vehicle) = sdc_ego(&sdc_states, sdc_box, &mut notes, &invalid)?;
    let (map, lane_by_feature) = read_map(msg, &mut notes, &invalid)?;
    let traffic_lights = light_tracks(msg, n, &lane_by_feature, &mut notes);

    let mut all_notes = timing_notes(n, t0, iterations);
    all_notes.extend(notes);
    let id = msg.scenario_id.clone().unwrap_or_else(|| format!("record{record}"));
    let sc = Scenario {
        format_version: FORMAT_VERSION,
        name: file_safe(&format!("waymo_{id}")),
        source: ScenarioSource::Waymo { file: path.display().to_string() },
        scenario_type: None,
        dt: LOG_DT,
        t0_index: t0,
        num_iterations: iterations,
        map,
        ego,
        agents,
        traffic_lights,
        route_roadblocks: vec![],
        notes: all_notes,
        commands: vec![],
        ego_vehicle,
    };
    finish_scenario(path, sc)
}

/// The agents (every track but the SDC's with a valid state), the SDC's states and its median
/// recorded box, over the SDC's `n` steps.
#[allow(clippy::type_complexity)]
fn read_tracks(
    msg: &WaymoScenario,
    sdc: usize,
    n: usize,
    invalid: &dyn Fn(String) -> ImportError,
) -> Result<(Vec<AgentTrack>, Vec<Option<AgentState>>, Option<(f64, f64)>), ImportError> {
    let state_of = |s: &ObjectState, track: usize, step: usize| -> Result<Option<AgentState>, ImportError> {
        if !s.valid.unwrap_or(false) {
            return Ok(None);
        }
        let vals = [
            s.center_x.unwrap_or(f64::NAN),
            s.center_y.unwrap_or(f64::NAN),
            s.heading.unwrap_or(f32::NAN) as f64,
            s.velocity_x.unwrap_or(0.0) as f64,
            s.velocity_y.unwrap_or(0.0) as f64,
        ];
        if vals.iter().any(|v| !v.is_finite()) {
            return Err(invalid(format!("track {track} has a non-finite or missing value at step {step}")));
        }
        Ok(Some(AgentState { center: Pose::new(vals[0], vals[1], vals[2]), velocity: [vals[3], vals[4]] }))
    };
    let mut agents = Vec::new();
    let mut sdc_states: Vec<Option<AgentState>> = Vec::new();
    let mut sdc_box: Option<(f64, f64)> = None;
    for (ti, track) in msg.tracks.iter().enumerate() {
        let mut states: Vec<Option<AgentState>> = Vec::with_capacity(n);
        for step in 0..n {
            states.push(match track.states.get(step) {
                Some(s) => state_of(s, ti, step)?,
                None => None,
            });
        }
        if ti == sdc {
            sdc_states = states;
            let valid: Vec<&ObjectState> = track.states.iter().filter(|s| s.valid.unwrap_or(false)).collect();
            let size = |f: fn(&ObjectState) -> Option<f32>| {
                median(valid.iter().filter_map(|s| f(s)).map(f64::from).filter(|v| v.is_finite() && *v > 0.0).collect())
            };
            sdc_box = size(|s| s.length).zip(size(|s| s.width));
            continue;
        }
        if states.iter().all(Option::is_none) {
            continue;
        }
        let kind = match track.object_type.unwrap_or(0) {
            TYPE_VEHICLE => AgentKind::Vehicle,
            TYPE_PEDESTRIAN => AgentKind::Pedestrian,
            TYPE_CYCLIST => AgentKind::Bicycle,
            _ => AgentKind::GenericObject,
        };
        let valid: Vec<&ObjectState> = track.states.iter().filter(|s| s.valid.unwrap_or(false)).collect();
        let size = |f: fn(&ObjectState) -> Option<f32>| {
            median(valid.iter().filter_map(|s| f(s)).map(f64::from).filter(|v| v.is_finite() && *v > 0.0).collect())
        };
        let (dl, dw) = default_size(kind);
        agents.push(AgentTrack {
            id: track.id.unwrap_or(ti as i32) as u32,
            kind,
            length: size(|s| s.length).unwrap_or(dl),
            width: size(|s| s.width).unwrap_or(dw),
            states,
        });
    }
    Ok((agents, sdc_states, sdc_box))
}

/// The expert ego from the SDC's states (gaps filled with the nearest valid state) and its box
/// (the Pacifica unless the recorded box is another plausible car's).
fn sdc_ego(
    sdc_states: &[Option<AgentState>],
    sdc_box: Option<(f64, f64)>,
    notes: &mut Vec<String>,
    invalid: &dyn Fn(String) -> ImportError,
) -> Result<(Vec<EgoState>, Option<VehicleParameters>), ImportError> {
    let missing_ego = sdc_states.iter().filter(|s| s.is_none()).count();
    let sdc_filled = fill_nearest(sdc_states).ok_or_else(|| invalid("the SDC track has no valid state".into()))?;
    if missing_ego > 0 {
        notes.push(format!("{missing_ego} invalid SDC states were filled with the nearest valid one"));
    }
    let centers: Vec<Pose> = sdc_filled.iter().map(|s| s.center).collect();
    let vel: Vec<[f64; 2]> = sdc_filled.iter().map(|s| s.velocity).collect();
    // WOMD's SDC is a Chrysler Pacifica, labelled with a box about 0.1 m larger than nuPlan's
    // parameters of the same car (5.29 × 2.33 m against 5.18 × 2.30 m): such a box keeps the
    // Pacifica. Other recorded egos (nuScenes' Renault Zoe through ScenarioNet) get their box.
    // A car is longer than it is wide; ScenarioNet's nuScenes scenes store the ego's box as
    // width × length.
    let sdc_box = sdc_box.map(|(l, w)| {
        if l < w {
            notes.push(format!("the SDC's recorded box {l:.2} × {w:.2} m is read as {w:.2} × {l:.2} m (length first)"));
            (w, l)
        } else {
            (l, w)
        }
    });
    let pacifica = VehicleParameters::PACIFICA;
    let is_pacifica = |(l, w): (f64, f64)| {
        (l - pacifica.length).abs() <= PACIFICA_BOX_TOLERANCE_M
            && (w - pacifica.width).abs() <= PACIFICA_BOX_TOLERANCE_M
    };
    let ego_vehicle = sdc_box.filter(|b| !is_pacifica(*b)).and_then(|(l, w)| VehicleParameters::with_box(l, w));
    match (&ego_vehicle, sdc_box) {
        (Some(v), _) => notes.push(format!(
            "the ego's box is the SDC's recorded one, {:.2} × {:.2} m (the Pacifica's proportions scaled to it)",
            v.length, v.width
        )),
        (None, Some((l, w))) if is_pacifica((l, w)) => notes.push(format!(
            "the SDC's recorded box ({l:.2} × {w:.2} m) is the Pacifica's within {PACIFICA_BOX_TOLERANCE_M} m: the ego \
             is nuPlan's Pacifica"
        )),
        (None, Some((l, w))) => {
            notes.push(format!("the SDC's recorded box ({l:.2} × {w:.2} m) is implausible; the ego is the Pacifica"))
        }
        (None, None) => notes.push("the SDC has no recorded box; the ego is the Pacifica".into()),
    }
    let (rear, rear_vel) =
        rear_axle_from_center(&centers, Some(&vel), LOG_DT, &ego_vehicle.unwrap_or(VehicleParameters::PACIFICA));
    let ego = ego_states(&rear, rear_vel.as_deref(), LOG_DT);

    Ok((ego, ego_vehicle))
}

/// The lane graph (lanes, connectors, boundaries from road lines and edges, speed limits),
/// crosswalks and stop lines, and which lane each lane feature became.
fn read_map(
    msg: &WaymoScenario,
    notes: &mut Vec<String>,
    invalid: &dyn Fn(String) -> ImportError,
) -> Result<(Map, HashMap<i64, LaneId>), ImportError> {
    let mut boundary_lines: HashMap<i64, Polyline> = HashMap::new();
    for f in &msg.map_features {
        if let (Some(id), Some(line)) = (f.id, f.road_line.as_ref().or(f.road_edge.as_ref())) {
            let pts = points(&line.polyline);
            if pts.len() >= 2 && pts.iter().all(|p| p[0].is_finite() && p[1].is_finite()) {
                boundary_lines.insert(id, Polyline::new(pts));
            }
        }
    }
    let lane_features: Vec<(i64, &LaneCenter)> = msg
        .map_features
        .iter()
        .filter_map(|f| Some((f.id?, f.lane.as_ref()?)))
        .filter(|(_, l)| l.lane_type.unwrap_or(0) != LANE_TYPE_BIKE)
        .collect();
    let bike_lanes = msg.map_features.iter().filter(|f| f.lane.is_some()).count() - lane_features.len();
    let index_of: HashMap<i64, usize> = lane_features.iter().enumerate().map(|(i, (id, _))| (*id, i)).collect();
    let signalized: std::collections::HashSet<i64> =
        msg.dynamic_map_states.iter().flat_map(|d| d.lane_states.iter().filter_map(|s| s.lane)).collect();
    let refs = |ids: &[i64]| -> Vec<usize> { ids.iter().filter_map(|id| index_of.get(id).copied()).collect() };
    let mut raw: Vec<RawLane> = Vec::with_capacity(lane_features.len());
    let mut fallback_points = 0usize;
    let mut boundary_points = 0usize;
    for (id, lane) in &lane_features {
        let pts = points(&lane.polyline);
        if pts.iter().any(|p| !p[0].is_finite() || !p[1].is_finite()) {
            return Err(invalid(format!("lane {id} has a non-finite or missing coordinate")));
        }
        let (center, src_index) = dedup_with_index(&pts);
        let (left, right) = if center.len() >= 2 {
            let (l, fl) = lane_side(&center, &src_index, &lane.left_boundaries, &boundary_lines, 1.0);
            let (r, fr) = lane_side(&center, &src_index, &lane.right_boundaries, &boundary_lines, -1.0);
            fallback_points += fl + fr;
            boundary_points += 2 * center.len();
            (l, r)
        } else {
            (vec![], vec![])
        };
        let speed_limit = lane.speed_limit_mph.filter(|v| v.is_finite() && *v > 0.0).map(|mph| mph * MPH_TO_MPS);
        raw.push(RawLane {
            name: id.to_string(),
            centerline: center,
            left,
            right,
            speed_limit,
            successors: refs(&lane.exit_lanes),
            predecessors: refs(&lane.entry_lanes),
            left_neighbor: longest_neighbor(&lane.left_neighbors, &index_of),
            right_neighbor: longest_neighbor(&lane.right_neighbors, &index_of),
            connector: false,
            signalized: signalized.contains(id),
        });
    }
    // Connectors: see the module doc.
    let exits: Vec<usize> = lane_features.iter().map(|(_, l)| refs(&l.exit_lanes).len()).collect();
    let entries: Vec<usize> = lane_features.iter().map(|(_, l)| refs(&l.entry_lanes).len()).collect();
    for (i, (_, lane)) in lane_features.iter().enumerate() {
        let no_boundaries = lane.left_boundaries.is_empty() && lane.right_boundaries.is_empty();
        let preds = refs(&lane.entry_lanes);
        let succs = refs(&lane.exit_lanes);
        let branching = preds.iter().any(|&p| exits[p] >= 2) || succs.iter().any(|&s| entries[s] >= 2);
        raw[i].connector = raw[i].signalized
            || lane.interpolating.unwrap_or(false)
            || (no_boundaries && !preds.is_empty() && !succs.is_empty() && branching);
    }
    let defaulted = super::fill_speed_limits(&mut raw);
    if defaulted > 0 {
        notes.push(format!(
            "{defaulted} lanes have no speed limit in the source: {DEFAULT_SPEED_LIMIT:.2} m/s assumed \
             (speed_limit_compliance there is against this default)"
        ));
    }
    if bike_lanes > 0 {
        notes.push(format!("{bike_lanes} bike lane(s) left out of the lane graph"));
    }
    if fallback_points > 0 {
        notes.push(format!(
            "{:.0}% of lane boundary points have no road line/edge beside them (intersections, unpainted \
             edges): the centerline was offset by half a {DEFAULT_LANE_WIDTH} m lane there",
            100.0 * fallback_points as f64 / boundary_points.max(1) as f64
        ));
    }
    let graph = build_lane_graph(raw);
    if !graph.dropped.is_empty() {
        notes.push(format!("degenerate lanes (under two distinct points) dropped: {}", graph.dropped.join(", ")));
    }
    if graph.offset_boundaries > 0 {
        notes.push(format!("{} lane boundaries missing: centerline offsets used", graph.offset_boundaries));
    }
    let lane_by_feature: HashMap<i64, LaneId> =
        index_of.iter().filter_map(|(&id, &i)| Some((id, graph.lane_of_raw[i]?))).collect();
    let lane_of = |id: i64| lane_by_feature.get(&id).copied();
    let mut map = graph.map;

    for f in &msg.map_features {
        if let Some(cw) = &f.crosswalk {
            let outline = points(&cw.polygon);
            if outline.len() >= 3 {
                map.crosswalks.push(Crosswalk { id: map.crosswalks.len(), outline });
            }
        }
    }
    let mut guarded: Vec<LaneId> = Vec::new();
    for f in &msg.map_features {
        let Some(sign) = &f.stop_sign else { continue };
        for l in sign.lane.iter().filter_map(|&id| lane_of(id)) {
            let lane = &map.lanes[l];
            if lane.is_connector() {
                guarded.push(l);
            } else {
                let next: Vec<LaneId> =
                    lane.successors.iter().copied().filter(|&s| map.lanes[s].is_connector()).collect();
                if next.is_empty() { guarded.push(l) } else { guarded.extend(next) }
            }
        }
    }
    guarded.sort_unstable();
    guarded.dedup();
    for l in guarded {
        let outline = super::stop_line_outline(&map.lanes[l], STOP_LINE_DEPTH);
        map.stop_lines.push(StopLine { id: map.stop_lines.len(), outline, lane: l });
    }
    notes.push("no drivable-area polygons in the source: drivable area = lanes and connectors".into());

    Ok((map, lane_by_feature))
}

/// The signal state of each signalised lane at every one of the `n` steps.
fn light_tracks(
    msg: &WaymoScenario,
    n: usize,
    lane_by_feature: &HashMap<i64, LaneId>,
    notes: &mut Vec<String>,
) -> Vec<TrafficLightTrack> {
    let lane_of = |id: i64| lane_by_feature.get(&id).copied();
    let mut lights: HashMap<LaneId, Vec<SignalState>> = HashMap::new();
    for (step, d) in msg.dynamic_map_states.iter().enumerate().take(n) {
        for s in &d.lane_states {
            let Some(l) = s.lane.and_then(lane_of) else { continue };
            let track = lights.entry(l).or_insert_with(|| vec![SignalState::Unknown; n]);
            track[step] = signal_state(s.state.unwrap_or(0));
        }
    }
    let mut traffic_lights: Vec<TrafficLightTrack> =
        lights.into_iter().map(|(lane, states)| TrafficLightTrack { lane, states }).collect();
    traffic_lights.sort_by_key(|t| t.lane);
    if traffic_lights.is_empty() {
        notes.push("no traffic-signal states: traffic-light metrics see no signals".into());
    }

    traffic_lights
}

#[cfg(test)]
mod tests {
    use super::super::test_support::{corrupt_and_import, sample, temp_dir};
    use super::super::{ego_on_lane_fraction, summary_line};
    use super::*;

    const SAMPLE: &str = "womd/motion_data_one_scenario.tfrecord";

    #[test]
    fn sample_imports_with_expected_counts() {
        let Some(path) = sample(SAMPLE) else { return };
        let mut scenarios = import_waymo(&path).unwrap();
        assert_eq!(scenarios.len(), 1);
        let sc = &mut scenarios[0];
        sc.validate().unwrap();
        println!("{}", summary_line(sc));
        assert_eq!(sc.log_len(), 91);
        assert_eq!(sc.t0_index, 10);
        assert_eq!(sc.num_iterations, 80);
        // 83 tracks = the SDC + 82 others.
        assert_eq!(sc.agents.len(), 82);
        let count = |k: AgentKind| sc.agents.iter().filter(|a| a.kind == k).count();
        assert_eq!((count(AgentKind::Vehicle), count(AgentKind::Pedestrian), count(AgentKind::Bicycle)), (69, 10, 3));
        assert!(sc.map.lanes.len() > 150, "lanes: {}", sc.map.lanes.len());
        assert!(sc.map.lanes.iter().any(|l| l.is_connector()));
        assert!(!sc.traffic_lights.is_empty());
        assert!(sc.traffic_lights.iter().all(|t| sc.map.lanes[t.lane].is_connector()));
        assert!(!sc.map.crosswalks.is_empty());
        assert!(!sc.route_roadblocks.is_empty());
        let frac = ego_on_lane_fraction(sc);
        println!("waymo ego-on-lane fraction {frac:.3}");
        assert!(frac >= 0.8, "ego on lane fraction {frac}");
        // The SDC waits (stationary) in this sample; the ego is its recorded box, whose rear
        // axle sits behind the box centre along the heading.
        assert!(sc.ego.iter().all(|e| e.speed() < 0.05));
        // WOMD's SDC is a Pacifica: its recorded box keeps nuPlan's parameters.
        assert!(sc.notes.iter().any(|n| n.contains("is the Pacifica's within")), "{:?}", sc.notes);
        assert_eq!(sc.ego_vehicle, None);
        let centre = sc.ego[0].center(&sc.vehicle_or(&crate::state::VehicleParameters::PACIFICA));
        assert!((centre.x - (-7785.9167)).abs() < 1e-3 && (centre.y - (-6683.4060)).abs() < 1e-3);
    }

    #[test]
    fn corrupted_copies_never_panic() {
        let Some(path) = sample(SAMPLE) else { return };
        let dir = temp_dir("waymo");
        let target = dir.join("corrupt.tfrecord");
        let rejected = corrupt_and_import(&path, &target, 0x5EED_0001, |p| import_waymo(p));
        // The CRCs catch every bit flip and every truncation except the empty file, which is
        // also an error (no record).
        assert_eq!(rejected, 20);
        let _ = std::fs::remove_dir_all(dir);
    }

    #[test]
    fn signal_states_map_to_colours() {
        assert_eq!(signal_state(4), SignalState::Red);
        assert_eq!(signal_state(5), SignalState::Yellow);
        assert_eq!(signal_state(6), SignalState::Green);
        assert_eq!(signal_state(0), SignalState::Unknown);
    }
}
