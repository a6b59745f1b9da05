//! Waymo Open Motion scenes in the GPUDrive / Nocturne JSON layout (plain or gzip).
//!
//! The layout (written by GPUDrive's and Nocturne's converters from WOMD protobufs) holds:
//! `objects` (per step `position`, `heading`, `velocity`, `valid`; box `length`/`width`;
//! `type` vehicle / pedestrian / cyclist), `roads` (polylines of `type` lane, road_edge,
//! road_line, crosswalk, stop_sign, speed_bump, driveway; feature `id`s in newer files),
//! `tl_states` (per lane id: a `state` string per step) and, in newer files,
//! `metadata.sdc_track_index`.
//!
//! Mapping, through the Waymo conversion ([`super::waymo`]):
//! - **Ego**: `metadata.sdc_track_index`; files without it get the **last object**, which is
//!   where WOMD stores the SDC (true for every file here that has the index, and for the WOMD
//!   TFRecord sample); the scenario notes say which rule chose it.
//! - **Headings**: Nocturne's converter wrote degrees, GPUDrive's radians, and neither says
//!   which. Both readings are compared with the direction of the recorded velocity of moving
//!   objects, and the one that agrees is used (noted); in a scene with too little motion,
//!   any heading beyond ±2π means degrees.
//! - **Lane graph**: none in the layout; inferred from geometry ([`super::lane_inference`]).
//!   No speed limits: [`super::DEFAULT_SPEED_LIMIT`] everywhere (noted). Files without road ids
//!   get ids by position in `roads`.
//! - **Stop signs** (a point, no lanes): the lanes outside junctions whose last point lies within
//!   [`STOP_SIGN_RADIUS`] of the sign; the Waymo conversion then puts stop lines at the start of
//!   the junction lanes they lead into.
//! - **Traffic lights**: `tl_states` → per-step signal states of the named lanes (state strings
//!   as in WOMD: stop / caution / go, arrow_ and flashing_ variants).
//! - Timing as WOMD: 10 Hz, current step 10.

use super::lane_inference::infer_lane_graph;
use super::waymo::{
    self, DynamicMapState, LaneCenter, MapFeature, MapPoint, ObjectState, PolygonFeature, PolylineFeature, StopSign,
    Track, TrafficSignalLaneState, WaymoScenario,
};
use super::{ImportError, MAX_LOG_STEPS, files_with_extension, read_file};
use crate::geometry::{distance, wrap_angle};
use crate::scenario::{Scenario, ScenarioSource};
use serde::Deserialize;
use std::collections::HashMap;
use std::path::Path;

/// Largest distance from a stop sign to the end of a lane it controls (m).
pub const STOP_SIGN_RADIUS: f64 = 8.0;
/// WOMD's current step (history 0..=10 of 91 steps).
const CURRENT_TIME_INDEX: i32 = 10;
/// Speed above which a recorded velocity tells the heading apart (m/s).
const HEADING_CHECK_SPEED: f64 = 2.0;
/// Moving samples needed to decide the heading unit by the velocity; below, by magnitude.
const MIN_MOVING_SAMPLES: usize = 10;

#[derive(Debug, Clone, Deserialize)]
struct Xy {
    x: f64,
    y: f64,
}

#[derive(Debug, Clone, Deserialize)]
struct JsonObject {
    position: Vec<Xy>,
    heading: Vec<f64>,
    velocity: Vec<Xy>,
    valid: Vec<bool>,
    length: f64,
    width: f64,
    #[serde(rename = "type")]
    kind: String,
    #[serde(default)]
    id: Option<i64>,
}

#[derive(Debug, Deserialize)]
struct JsonRoad {
    geometry: Vec<Xy>,
    #[serde(rename = "type")]
    kind: String,
    #[serde(default)]
    id: Option<i64>,
}

#[derive(Debug, Deserialize)]
struct JsonLight {
    state: Vec<String>,
    #[serde(default)]
    time_index: Vec<usize>,
}

#[derive(Debug, Default, Deserialize)]
struct JsonMetadata {
    #[serde(default)]
    sdc_track_index: Option<i64>,
}

#[derive(Debug, Deserialize)]
struct JsonScene {
    #[serde(default)]
    name: Option<String>,
    #[serde(default)]
    scenario_id: Option<String>,
    objects: Vec<JsonObject>,
    roads: Vec<JsonRoad>,
    #[serde(default)]
    tl_states: HashMap<String, JsonLight>,
    #[serde(default)]
    metadata: Option<JsonMetadata>,
}

/// Imports a GPUDrive / Nocturne JSON scene (`.json` or `.json.gz`), or every such file of a
/// directory.
pub fn import_gpudrive(path: impl AsRef<Path>) -> Result<Vec<Scenario>, ImportError> {
    let files = files_with_extension(path.as_ref(), ".json", "GPUDrive .json or .json.gz file")?;
    files.iter().map(|f| import_file(f)).collect()
}

/// WOMD signal state code of a Nocturne / GPUDrive state string.
fn signal_code(s: &str) -> i32 {
    match s.to_ascii_lowercase().as_str() {
        "arrow_stop" => 1,
        "arrow_caution" => 2,
        "arrow_go" => 3,
        "stop" => 4,
        "caution" => 5,
        "go" => 6,
        "flashing_stop" => 7,
        "flashing_caution" => 8,
        _ => 0,
    }
}

/// Whether headings are in degrees: the reading whose headings agree better with the
/// direction of motion of moving objects wins; with too little motion, headings beyond ±2π
/// mean degrees.
fn headings_in_degrees(objects: &[JsonObject]) -> bool {
    let (mut err_rad, mut err_deg, mut n) = (0.0, 0.0, 0usize);
    for o in objects {
        for ((h, v), valid) in o.heading.iter().zip(&o.velocity).zip(&o.valid) {
            if !valid || !h.is_finite() || v.x.hypot(v.y) < HEADING_CHECK_SPEED {
                continue;
            }
            let dir = v.y.atan2(v.x);
            err_rad += wrap_angle(h - dir).abs();
            err_deg += wrap_angle(h.to_radians() - dir).abs();
            n += 1;
        }
    }
    if n >= MIN_MOVING_SAMPLES {
        return err_deg < err_rad;
    }
    // Too little motion to compare: radians never leave [-2π, 2π].
    objects
        .iter()
        .flat_map(|o| o.heading.iter().zip(&o.valid))
        .any(|(h, valid)| *valid && h.is_finite() && h.abs() > std::f64::consts::TAU + 1e-3)
}

fn points(g: &[Xy]) -> Vec<MapPoint> {
    g.iter().map(|p| MapPoint { x: Some(p.x), y: Some(p.y) }).collect()
}

fn import_file(path: &Path) -> Result<Scenario, ImportError> {
    let _span = tracing::info_span!("import_gpudrive", path = %path.display()).entered();
    let bytes = read_file(path)?;
    let scene: JsonScene =
        serde_json::from_slice(&bytes).map_err(|source| ImportError::Json { path: path.to_path_buf(), source })?;
    let invalid = |reason: String| ImportError::invalid(path, reason);
    if scene.objects.is_empty() {
        return Err(ImportError::Missing { path: path.to_path_buf(), what: "object".into() });
    }
    let mut notes = vec![];

    // --- Ego -------------------------------------------------------------------------------
    let declared = scene.metadata.as_ref().and_then(|m| m.sdc_track_index);
    let sdc = match declared {
        Some(i) => usize::try_from(i).ok().filter(|&i| i < scene.objects.len()).ok_or_else(|| {
            invalid(format!("metadata.sdc_track_index {i} is not one of the {} objects", scene.objects.len()))
        })?,
        None => {
            notes.push(format!(
                "no metadata.sdc_track_index: the last object (index {}) is the ego, where WOMD stores the SDC",
                scene.objects.len() - 1
            ));
            scene.objects.len() - 1
        }
    };

    let tracks = read_tracks(&scene, sdc, &mut notes, &invalid)?;
    let steps = tracks[sdc].states.len();
    let features = read_roads(&scene, &mut notes);
    let dynamic = read_lights(&scene, steps, &invalid)?;

    let id = scene.scenario_id.clone().or_else(|| scene.name.clone()).unwrap_or_else(|| "scene".into());
    let msg = WaymoScenario {
        scenario_id: Some(id.clone()),
        timestamps_seconds: vec![],
        current_time_index: Some(CURRENT_TIME_INDEX),
        tracks,
        dynamic_map_states: dynamic,
        map_features: features,
        sdc_track_index: Some(sdc as i32),
    };
    let mut sc = waymo::convert(path, 0, &msg)?;
    sc.name = super::file_safe(&format!("gpudrive_{}", id.trim_end_matches(".json")));
    sc.source = ScenarioSource::GpuDrive { file: path.display().to_string() };
    sc.notes.extend(notes);
    Ok(sc)
}

/// The objects as tracks in the Waymo layout (headings in the unit that agrees with the
/// velocities).
fn read_tracks(
    scene: &JsonScene,
    sdc: usize,
    notes: &mut Vec<String>,
    invalid: &dyn Fn(String) -> ImportError,
) -> Result<Vec<Track>, ImportError> {
    let degrees = headings_in_degrees(&scene.objects);
    notes.push(format!(
        "headings read as {} (the reading that agrees with the recorded velocities)",
        if degrees { "degrees" } else { "radians" }
    ));
    let steps = scene.objects[sdc].position.len();
    if steps > MAX_LOG_STEPS {
        return Err(invalid(format!("the ego has {steps} states, more than the supported {MAX_LOG_STEPS}")));
    }
    let mut tracks = Vec::with_capacity(scene.objects.len());
    for (i, o) in scene.objects.iter().enumerate() {
        let n = o.position.len();
        if o.heading.len() != n || o.velocity.len() != n || o.valid.len() != n {
            return Err(invalid(format!(
                "object {i}: {} positions, {} headings, {} velocities, {} valid flags",
                n,
                o.heading.len(),
                o.velocity.len(),
                o.valid.len()
            )));
        }
        let object_type = match o.kind.as_str() {
            "vehicle" => 1,
            "pedestrian" => 2,
            "cyclist" => 3,
            _ => 4,
        };
        let states = (0..n)
            .map(|k| ObjectState {
                center_x: Some(o.position[k].x),
                center_y: Some(o.position[k].y),
                length: Some(o.length as f32),
                width: Some(o.width as f32),
                heading: Some(if degrees { o.heading[k].to_radians() } else { o.heading[k] } as f32),
                velocity_x: Some(o.velocity[k].x as f32),
                velocity_y: Some(o.velocity[k].y as f32),
                valid: Some(o.valid[k]),
            })
            .collect();
        tracks.push(Track { id: Some(o.id.unwrap_or(i as i64) as i32), object_type: Some(object_type), states });
    }

    Ok(tracks)
}

/// The roads as map features in the Waymo layout, lane links inferred from the geometry, stop
/// signs on the lanes that end near them.
fn read_roads(scene: &JsonScene, notes: &mut Vec<String>) -> Vec<MapFeature> {
    let with_ids = scene.roads.iter().all(|r| r.id.is_some());
    if !with_ids {
        notes.push("roads carry no ids: ids assigned by position in `roads`".into());
    }
    let mut features: Vec<MapFeature> = Vec::with_capacity(scene.roads.len());
    let mut stop_signs: Vec<(usize, [f64; 2])> = vec![];
    let mut skipped: HashMap<&str, usize> = HashMap::new();
    for (i, r) in scene.roads.iter().enumerate() {
        let id = if with_ids { r.id } else { Some(i as i64) };
        let mut f = MapFeature { id, ..Default::default() };
        match r.kind.as_str() {
            "lane" => {
                f.lane = Some(LaneCenter { polyline: points(&r.geometry), lane_type: Some(2), ..Default::default() })
            }
            "road_line" => f.road_line = Some(PolylineFeature { polyline: points(&r.geometry) }),
            "road_edge" => f.road_edge = Some(PolylineFeature { polyline: points(&r.geometry) }),
            "crosswalk" => f.crosswalk = Some(PolygonFeature { polygon: points(&r.geometry) }),
            "stop_sign" => match r.geometry.first() {
                Some(p) => {
                    stop_signs.push((features.len(), [p.x, p.y]));
                    f.stop_sign = Some(StopSign { lane: vec![] });
                }
                None => *skipped.entry("stop_sign without a position").or_default() += 1,
            },
            other => *skipped.entry(other).or_default() += 1,
        }
        features.push(f);
    }
    if !skipped.is_empty() {
        let mut list: Vec<String> = skipped.iter().map(|(k, v)| format!("{v} {k}")).collect();
        list.sort();
        notes.push(format!("map features not used: {}", list.join(", ")));
    }
    let report = infer_lane_graph(&mut features);
    notes.push(report.note());
    // Stop signs: the lanes (outside junctions) that end near the sign.
    let lane_ends: Vec<(i64, [f64; 2])> = features
        .iter()
        .filter_map(|f| {
            let lane = f.lane.as_ref()?;
            if lane.interpolating == Some(true) {
                return None;
            }
            let p = lane.polyline.last()?;
            Some((f.id?, [p.x?, p.y?]))
        })
        .collect();
    for (k, pos) in stop_signs {
        let lanes: Vec<i64> =
            lane_ends.iter().filter(|(_, e)| distance(*e, pos) <= STOP_SIGN_RADIUS).map(|(id, _)| *id).collect();
        if let Some(sign) = features[k].stop_sign.as_mut() {
            sign.lane = lanes;
        }
    }

    features
}

/// The traffic-light states per step over the ego's `steps` (empty without any light).
fn read_lights(
    scene: &JsonScene,
    steps: usize,
    invalid: &dyn Fn(String) -> ImportError,
) -> Result<Vec<DynamicMapState>, ImportError> {
    let mut dynamic: Vec<DynamicMapState> = vec![DynamicMapState::default(); steps];
    for (lane, light) in &scene.tl_states {
        let Ok(lane) = lane.parse::<i64>() else {
            return Err(invalid(format!("tl_states key {lane:?} is not a lane id")));
        };
        for (k, state) in light.state.iter().enumerate() {
            let step = light.time_index.get(k).copied().unwrap_or(k);
            if let Some(d) = dynamic.get_mut(step) {
                d.lane_states.push(TrafficSignalLaneState { lane: Some(lane), state: Some(signal_code(state)) });
            }
        }
    }
    if scene.tl_states.is_empty() {
        dynamic.clear();
    }

    Ok(dynamic)
}

#[cfg(test)]
mod tests {
    use super::super::test_support::{corrupt_compressed_and_plain, sample};
    use super::super::{ego_on_lane_fraction, summary_line};
    use super::*;

    #[test]
    fn samples_with_and_without_sdc_index_import() {
        for rel in
            ["womd-gpudrive/womd_2af8a17d6cee3f8.json.gz", "womd-gpudrive/womd_tfrecord-00001-of-01000_49.json.gz"]
        {
            let Some(path) = sample(rel) else { return };
            let scenarios = import_gpudrive(&path).unwrap();
            let sc = &scenarios[0];
            println!("{}", summary_line(sc));
            assert_eq!(sc.log_len(), 91);
            assert_eq!(sc.t0_index, 10);
            assert!(sc.map.lanes.iter().any(|l| !l.successors.is_empty()), "no successor inferred");
            assert!(ego_on_lane_fraction(sc) >= 0.8, "ego on lane {}", ego_on_lane_fraction(sc));
        }
    }

    #[test]
    fn degrees_are_told_from_radians() {
        let obj = |h: f64| JsonObject {
            position: vec![Xy { x: 0.0, y: 0.0 }],
            heading: vec![h],
            velocity: vec![Xy { x: 0.0, y: 5.0 }],
            valid: vec![true],
            length: 4.0,
            width: 2.0,
            kind: "vehicle".into(),
            id: None,
        };
        let moving = |h: f64| vec![obj(h); MIN_MOVING_SAMPLES];
        assert!(headings_in_degrees(&moving(90.0)));
        assert!(!headings_in_degrees(&moving(std::f64::consts::FRAC_PI_2)));
        // Too few moving samples: decided by magnitude.
        assert!(headings_in_degrees(&[obj(90.0)]));
        assert!(!headings_in_degrees(&[obj(1.0)]));
    }

    #[test]
    fn corrupted_copies_never_panic() {
        let Some(path) = sample("womd-gpudrive/womd_2af8a17d6cee3f8.json.gz") else { return };
        let (compressed, plain) =
            corrupt_compressed_and_plain(&path, "gpudrive", "json", 0x5EED_0031, |p| import_gpudrive(p));
        // gzip's CRC-32 and length trailer catch every truncation and bit flip.
        assert_eq!(compressed, 20);
        // On the inflated text every truncation is an error; a flipped bit may still be valid JSON.
        assert!(plain >= 8, "only {plain} corrupted JSON copies were rejected");
    }
}
