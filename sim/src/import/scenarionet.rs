//! ScenarioNet / MetaDrive scenario-description pickles (plain or gzip), read with the
//! non-executing reader of [`super::pickle`].
//!
//! ScenarioNet is the common converter for nuPlan, nuScenes, Waymo and Argoverse logs, so this
//! is also the door for users who hold the full datasets. Two schemas occur:
//! - **ScenarioNet** (`metadata` block): `metadata.sdc_id` names the ego track, `metadata.ts`
//!   the timestamps, `metadata.dataset` the origin; track states hold `position`, `heading`,
//!   `velocity`, `valid` and `length`/`width`/`height` (or `size`).
//! - **Older MetaDrive** (no `metadata`): `sdc_track_index` (a track key, as text or integer)
//!   and `ts` at the top level, `size` arrays, lane links as `entry`/`exit` and boundaries as
//!   `{index: [start, end], id}`; the newer files of this schema are a `ScenarioDescription`
//!   (a dict subclass, read as a dict).
//!
//! Mapping, through the Waymo conversion ([`super::waymo`]):
//! - **Lanes** (`LANE_*` features): centerline (x, y), speed limit (`speed_limit_mph`, or
//!   `speed_limit_kmh` converted), `entry_lanes`/`exit_lanes`, the neighbour lists and boundary
//!   segments, `interpolating`. Scenes whose lanes carry no links at all (ScenarioNet's nuScenes
//!   conversion keeps lane surfaces only) get the lane graph inferred from geometry
//!   ([`super::lane_inference`]), noted.
//! - **Road lines / edges** (`ROAD_LINE_*`, `ROAD_EDGE_*`) serve as boundaries; `CROSS_WALK`
//!   polygons become crosswalks; `STOP_SIGN` features name their lanes. Polygon features
//!   without a type string (a self-referential `type` in older files) and speed bumps /
//!   driveways are left out, counted in the notes.
//! - **Tracks**: `VEHICLE`, `PEDESTRIAN`, `CYCLIST`; everything else (cones, barriers) as
//!   generic objects. Positions are box centres (MetaDrive's convention).
//! - **Traffic lights**: `dynamic_map_states` entries with per-step `lane` and
//!   `object_state` (WOMD's signal codes, or their names).
//! - **Timing**: the sample period from the timestamps must be 0.1 s; iteration 0 is step 20
//!   (2 s of history), or half the log when it is shorter.

use super::lane_inference::infer_lane_graph;
use super::pickle::{self, NdArray, Pickle, Value};
use super::waymo::{
    self, BoundarySegment, DynamicMapState, LaneCenter, LaneNeighbor, MapFeature, MapPoint, ObjectState,
    PolygonFeature, PolylineFeature, StopSign, Track, TrafficSignalLaneState, WaymoScenario,
};
use super::{HISTORY_STEPS, ImportError, MAX_LOG_STEPS, files_with_extension, read_file};
use crate::scenario::{Scenario, ScenarioSource};
use std::collections::HashMap;
use std::path::Path;

/// Kilometres per hour in one mile per hour.
const KMH_PER_MPH: f64 = 1.609_344;

/// Imports a ScenarioNet / MetaDrive pickle (`.pkl` or `.pkl.gz`), or every such file of a
/// directory.
pub fn import_scenarionet(path: impl AsRef<Path>) -> Result<Vec<Scenario>, ImportError> {
    let files = files_with_extension(path.as_ref(), ".pkl", "ScenarioNet .pkl or .pkl.gz file")?;
    files.iter().map(|f| import_file(f)).collect()
}

/// Reading context: the pickle and the file, for error messages.
struct Ctx<'a> {
    p: &'a Pickle,
    path: &'a Path,
}

impl Ctx<'_> {
    fn err(&self, what: &str, reason: impl std::fmt::Display) -> ImportError {
        ImportError::invalid(self.path, format!("{what}: {reason}"))
    }

    fn array(&self, v: &Value, what: &str) -> Result<NdArray, ImportError> {
        self.p.array(v).map_err(|e| self.err(what, e))
    }

    fn field<'v>(&'v self, v: &'v Value, key: &str, what: &str) -> Result<&'v Value, ImportError> {
        self.p.get(v, key).ok_or_else(|| self.err(what, format!("no `{key}`")))
    }

    /// Integers of a list (values may be ints or decimal strings).
    fn ids(&self, v: Option<&Value>) -> Vec<i64> {
        v.and_then(|v| self.p.seq(v))
            .map(|items| items.iter().filter_map(|x| self.p.number(x)).map(|x| x as i64).collect())
            .unwrap_or_default()
    }

    /// `(x, y)` points of a polyline or polygon (extra columns such as z are dropped).
    fn points(&self, v: &Value, what: &str) -> Result<Vec<MapPoint>, ImportError> {
        let a = self.array(v, what)?;
        if a.shape.len() != 2 || a.cols() < 2 {
            return Err(self.err(what, format!("shape {:?} is not (n, 2+)", a.shape)));
        }
        Ok((0..a.rows()).map(|i| MapPoint { x: Some(a.row(i)[0]), y: Some(a.row(i)[1]) }).collect())
    }
}

/// One column of a per-step array: `(n,)` or `(n, k)` (column `col`).
fn column(a: &NdArray, col: usize) -> Option<Vec<f64>> {
    match a.shape.len() {
        1 if col == 0 => Some(a.data.clone()),
        2 if col < a.cols() => Some((0..a.rows()).map(|i| a.row(i)[col]).collect()),
        _ => None,
    }
}

fn object_type(kind: &str) -> i32 {
    match kind {
        "VEHICLE" => 1,
        "PEDESTRIAN" => 2,
        "CYCLIST" => 3,
        _ => 4,
    }
}

/// WOMD signal code of a ScenarioNet light state given by name.
fn signal_code_of_name(name: &str) -> i32 {
    let n = name.to_ascii_uppercase();
    let arrow = n.contains("ARROW");
    let flashing = n.contains("FLASHING");
    if n.contains("STOP") || n.contains("RED") {
        if flashing {
            7
        } else if arrow {
            1
        } else {
            4
        }
    } else if n.contains("CAUTION") || n.contains("YELLOW") {
        if flashing {
            8
        } else if arrow {
            2
        } else {
            5
        }
    } else if n.contains("GO") || n.contains("GREEN") {
        if arrow { 3 } else { 6 }
    } else {
        0
    }
}

fn import_file(path: &Path) -> Result<Scenario, ImportError> {
    let _span = tracing::info_span!("import_scenarionet", path = %path.display()).entered();
    let bytes = read_file(path)?;
    let p = pickle::read(&bytes).map_err(|source| ImportError::Pickle { path: path.to_path_buf(), source })?;
    let ctx = Ctx { p: &p, path };
    let root = &p.root;
    if p.dict(root).is_none() {
        return Err(ctx.err("scenario", "the pickle's root is not a dict"));
    }
    let metadata = p.get(root, "metadata").filter(|m| p.dict(m).is_some());
    let meta = |key: &str| metadata.and_then(|m| p.get(m, key));
    let mut notes: Vec<String> = vec![];

    let dataset = meta("dataset").and_then(|d| p.str(d)).map(str::to_string).unwrap_or_else(|| {
        notes.push("older MetaDrive schema (no metadata block): the source dataset is not named".into());
        "metadrive".into()
    });
    let id = p
        .get(root, "id")
        .and_then(|v| p.key_text(v))
        .or_else(|| meta("scenario_id").and_then(|v| p.key_text(v)))
        .unwrap_or_else(|| "scene".into());
    let sdc_key = meta("sdc_id")
        .or_else(|| p.get(root, "sdc_track_index"))
        .and_then(|v| p.key_text(v))
        .ok_or_else(|| ctx.err("scenario", "neither metadata.sdc_id nor sdc_track_index names the ego"))?;

    // --- Timing ----------------------------------------------------------------------------
    let timestamps: Vec<f64> = match meta("ts").or_else(|| p.get(root, "ts")) {
        Some(ts) => ctx.array(ts, "timestamps")?.data,
        None => vec![],
    };

    let (tracks, sdc) = read_tracks(&ctx, root, &sdc_key)?;
    let steps = tracks[sdc].states.len();
    let features = read_map_features(&ctx, root, &mut notes)?;
    let dynamic = read_lights(&ctx, root, steps)?;

    let msg = WaymoScenario {
        scenario_id: Some(id.clone()),
        timestamps_seconds: timestamps,
        current_time_index: Some(HISTORY_STEPS as i32),
        tracks,
        dynamic_map_states: dynamic,
        map_features: features,
        sdc_track_index: Some(sdc as i32),
    };
    let mut sc = waymo::convert(path, 0, &msg)?;
    sc.name = super::file_safe(&format!("scenarionet_{dataset}_{id}"));
    sc.source = ScenarioSource::ScenarioNet { file: path.display().to_string(), dataset };
    notes.push("positions read as box centres (MetaDrive's convention)".into());
    sc.notes.extend(notes);
    Ok(sc)
}

/// The tracks in the Waymo layout, and the index of the ego's (`sdc_key`).
fn read_tracks(ctx: &Ctx, root: &Value, sdc_key: &str) -> Result<(Vec<Track>, usize), ImportError> {
    let p = ctx.p;
    let tracks_v = ctx.field(root, "tracks", "scenario")?;
    let entries = p.dict(tracks_v).ok_or_else(|| ctx.err("tracks", "not a dict"))?;
    let mut tracks: Vec<Track> = Vec::with_capacity(entries.len());
    let mut sdc_index = None;
    for (i, (key, track)) in entries.iter().enumerate() {
        let key = p.key_text(key).unwrap_or_default();
        let what = format!("track {key}");
        let kind = ctx.field(track, "type", &what).ok().and_then(|t| p.str(t)).unwrap_or("");
        let state = ctx.field(track, "state", &what)?;
        let pos = ctx.array(ctx.field(state, "position", &what)?, &what)?;
        let n = pos.rows();
        if n > MAX_LOG_STEPS {
            return Err(ctx.err(&what, format!("{n} states, more than the supported {MAX_LOG_STEPS}")));
        }
        let col = |name: &str, c: usize| -> Result<Vec<f64>, ImportError> {
            let a = ctx.array(ctx.field(state, name, &what)?, &what)?;
            let v = column(&a, c).ok_or_else(|| ctx.err(&what, format!("`{name}` has shape {:?}", a.shape)))?;
            if v.len() != n {
                return Err(ctx.err(&what, format!("`{name}` has {} rows, `position` {n}", v.len())));
            }
            Ok(v)
        };
        let (x, y) = (column(&pos, 0).unwrap_or_default(), column(&pos, 1).unwrap_or_default());
        if x.len() != n || y.len() != n {
            return Err(ctx.err(&what, format!("`position` has shape {:?}", pos.shape)));
        }
        let heading = col("heading", 0)?;
        let (vx, vy) = (col("velocity", 0)?, col("velocity", 1)?);
        let valid = col("valid", 0)?;
        let (length, width) = if p.get(state, "size").is_some() {
            (col("size", 0)?, col("size", 1)?)
        } else {
            (col("length", 0)?, col("width", 0)?)
        };
        let states = (0..n)
            .map(|k| ObjectState {
                center_x: Some(x[k]),
                center_y: Some(y[k]),
                length: Some(length[k] as f32),
                width: Some(width[k] as f32),
                heading: Some(heading[k] as f32),
                velocity_x: Some(vx[k] as f32),
                velocity_y: Some(vy[k] as f32),
                valid: Some(valid[k] != 0.0),
            })
            .collect();
        if key == sdc_key {
            sdc_index = Some(i);
        }
        let track_id = key.parse::<i32>().unwrap_or(i as i32);
        tracks.push(Track { id: Some(track_id), object_type: Some(object_type(kind)), states });
    }
    let sdc =
        sdc_index.ok_or_else(|| ctx.err("scenario", format!("the ego track {sdc_key:?} is not among the tracks")))?;

    Ok((tracks, sdc))
}

/// The map features in the Waymo layout (lanes, road lines and edges, crosswalks, stop signs);
/// lane links are inferred from the geometry when the source has none.
fn read_map_features(ctx: &Ctx, root: &Value, notes: &mut Vec<String>) -> Result<Vec<MapFeature>, ImportError> {
    let p = ctx.p;
    let features_v = ctx.field(root, "map_features", "scenario")?;
    let map_entries = p.dict(features_v).ok_or_else(|| ctx.err("map_features", "not a dict"))?;
    // Numeric keys are kept (lane links refer to them); others get ids above the largest.
    let numeric: Vec<Option<i64>> =
        map_entries.iter().map(|(k, _)| p.key_text(k).and_then(|t| t.parse::<i64>().ok())).collect();
    let mut next_id = numeric.iter().flatten().max().copied().unwrap_or(0) + 1;
    let mut features: Vec<MapFeature> = Vec::with_capacity(map_entries.len());
    let mut skipped: HashMap<String, usize> = HashMap::new();
    let mut has_links = false;
    for ((key, f), num) in map_entries.iter().zip(&numeric) {
        let fid = match num {
            Some(n) => *n,
            None => {
                next_id += 1;
                next_id - 1
            }
        };
        let what = format!("map feature {}", p.key_text(key).unwrap_or_default());
        let Some(kind) = p.get(f, "type").and_then(|t| p.str(t)) else {
            *skipped.entry("features without a type string".into()).or_default() += 1;
            continue;
        };
        let mut feature = MapFeature { id: Some(fid), ..Default::default() };
        let geometry = || p.get(f, "polyline").or_else(|| p.get(f, "polygon"));
        if kind.starts_with("LANE") {
            let lane = read_lane(ctx, f, kind, &what)?;
            has_links |= !lane.entry_lanes.is_empty() || !lane.exit_lanes.is_empty();
            feature.lane = Some(lane);
        } else if kind.starts_with("ROAD_LINE") || kind.starts_with("ROAD_EDGE") {
            let line = ctx.field(f, "polyline", &what)?;
            let pf = PolylineFeature { polyline: ctx.points(line, &what)? };
            if kind.starts_with("ROAD_LINE") {
                feature.road_line = Some(pf);
            } else {
                feature.road_edge = Some(pf);
            }
        } else if kind == "CROSS_WALK" || kind == "CROSSWALK" {
            let g = geometry().ok_or_else(|| ctx.err(&what, "crosswalk without a polygon"))?;
            feature.crosswalk = Some(PolygonFeature { polygon: ctx.points(g, &what)? });
        } else if kind.eq_ignore_ascii_case("STOP_SIGN") {
            feature.stop_sign = Some(StopSign { lane: ctx.ids(p.get(f, "lane").or_else(|| p.get(f, "lanes"))) });
        } else {
            *skipped.entry(kind.to_string()).or_default() += 1;
            continue;
        }
        features.push(feature);
    }
    if !skipped.is_empty() {
        let mut list: Vec<String> = skipped.iter().map(|(k, v)| format!("{v} {k}")).collect();
        list.sort();
        notes.push(format!("map features not used: {}", list.join(", ")));
    }
    if !has_links {
        let report = infer_lane_graph(&mut features);
        notes.push(format!("no lane links in the source: {}", report.note()));
    }

    Ok(features)
}

/// One `LANE*` feature: centreline, links, boundaries, neighbours and speed limit.
fn read_lane(ctx: &Ctx, f: &Value, kind: &str, what: &str) -> Result<LaneCenter, ImportError> {
    let p = ctx.p;
    let line = ctx.field(f, "polyline", what)?;
    let speed_mph = p
        .get(f, "speed_limit_mph")
        .and_then(|v| p.number(v))
        .or_else(|| p.get(f, "speed_limit_kmh").and_then(|v| p.number(v)).map(|k| k / KMH_PER_MPH));
    let neighbours = |side: &str| -> Vec<LaneNeighbor> {
        p.get(f, side)
            .and_then(|v| p.seq(v))
            .map(|items| {
                items
                    .iter()
                    .filter_map(|nb| {
                        let fid = p.get(nb, "feature_id").or_else(|| p.get(nb, "id")).and_then(|v| p.number(v))?;
                        let idx = |k: &str| p.get(nb, k).and_then(|v| p.number(v)).map(|x| x as i32);
                        Some(LaneNeighbor {
                            feature_id: Some(fid as i64),
                            self_start_index: idx("self_start_index").or(Some(0)),
                            self_end_index: idx("self_end_index").or(Some(i32::MAX)),
                        })
                    })
                    .collect()
            })
            .unwrap_or_default()
    };
    let boundaries = |side: &str| -> Vec<BoundarySegment> {
        p.get(f, side)
            .and_then(|v| p.seq(v))
            .map(|items| {
                items
                    .iter()
                    .filter_map(|b| {
                        let id =
                            p.get(b, "boundary_feature_id").or_else(|| p.get(b, "id")).and_then(|v| p.number(v))?;
                        let span = p.get(b, "index").and_then(|v| p.seq(v));
                        let idx = |k: &str, slot: usize| {
                            p.get(b, k)
                                .or_else(|| span.and_then(|s| s.get(slot)))
                                .and_then(|v| p.number(v))
                                .map(|x| x as i32)
                        };
                        Some(BoundarySegment {
                            lane_start_index: idx("lane_start_index", 0),
                            lane_end_index: idx("lane_end_index", 1),
                            boundary_feature_id: Some(id as i64),
                        })
                    })
                    .collect()
            })
            .unwrap_or_default()
    };
    Ok(LaneCenter {
        speed_limit_mph: speed_mph,
        lane_type: Some(match kind {
            "LANE_FREEWAY" => 1,
            "LANE_SURFACE_STREET" => 2,
            "LANE_BIKE_LANE" => 3,
            _ => 0,
        }),
        interpolating: p.get(f, "interpolating").map(|v| matches!(v, Value::Bool(true))),
        polyline: ctx.points(line, what)?,
        entry_lanes: ctx.ids(p.get(f, "entry_lanes").or_else(|| p.get(f, "entry"))),
        exit_lanes: ctx.ids(p.get(f, "exit_lanes").or_else(|| p.get(f, "exit"))),
        left_boundaries: boundaries("left_boundaries"),
        right_boundaries: boundaries("right_boundaries"),
        left_neighbors: neighbours("left_neighbor"),
        right_neighbors: neighbours("right_neighbor"),
    })
}

/// The traffic lights as per-step lane states over the ego's `steps` (empty when no light has a
/// known state).
fn read_lights(ctx: &Ctx, root: &Value, steps: usize) -> Result<Vec<DynamicMapState>, ImportError> {
    let p = ctx.p;
    let mut dynamic: Vec<DynamicMapState> = vec![DynamicMapState::default(); steps];
    let mut lights = 0;
    if let Some(entries) = p.get(root, "dynamic_map_states").and_then(|d| p.dict(d)) {
        for (key, light) in entries {
            let what = format!("traffic light {}", p.key_text(key).unwrap_or_default());
            let Some(state) = p.get(light, "state") else { continue };
            let lanes = match p.get(state, "lane") {
                Some(l) => ctx.array(l, &what)?.data,
                None => continue,
            };
            let codes: Vec<i32> = match p.get(state, "object_state") {
                Some(s) => match p.array(s) {
                    Ok(a) => a.data.iter().map(|&c| c as i32).collect(),
                    Err(_) => p
                        .seq(s)
                        .map(|items| items.iter().map(|v| p.str(v).map(signal_code_of_name).unwrap_or(0)).collect())
                        .unwrap_or_default(),
                },
                None => continue,
            };
            let mut any = false;
            for (step, (lane, code)) in lanes.iter().zip(&codes).enumerate().take(steps) {
                // Steps without a known state carry placeholder lanes (0) as well.
                if *code != 0 {
                    dynamic[step]
                        .lane_states
                        .push(TrafficSignalLaneState { lane: Some(*lane as i64), state: Some(*code) });
                    any = true;
                }
            }
            lights += usize::from(any);
        }
    }
    if lights == 0 {
        dynamic.clear();
    }

    Ok(dynamic)
}

#[cfg(test)]
mod tests {
    use super::super::test_support::{corrupt_compressed_and_plain, sample, temp_dir};
    use super::super::{ego_on_lane_fraction, summary_line};
    use super::*;

    #[test]
    fn both_schemas_import() {
        for rel in [
            "scenarionet/nuscenes_mini_scene-0061.pkl.gz",
            "scenarionet/womd_1446dc44bd6fd420.pkl.gz",
            "scenarionet/womd_61fa872f2d274223.pkl.gz",
            "scenarionet/womd_4d320edc9cb801a3.pkl.gz",
        ] {
            let Some(path) = sample(rel) else { return };
            let scenarios = import_scenarionet(&path).unwrap();
            let sc = &scenarios[0];
            println!("{}", summary_line(sc));
            assert!(sc.log_len() > 150, "{rel}: {} steps", sc.log_len());
            assert_eq!(sc.t0_index, 20);
            assert!(ego_on_lane_fraction(sc) >= 0.8, "{rel}: ego on lane {}", ego_on_lane_fraction(sc));
        }
    }

    #[test]
    fn light_names_map_to_codes() {
        assert_eq!(signal_code_of_name("LANE_STATE_STOP"), 4);
        assert_eq!(signal_code_of_name("LANE_STATE_ARROW_CAUTION"), 2);
        assert_eq!(signal_code_of_name("LANE_STATE_GO"), 6);
        assert_eq!(signal_code_of_name("LANE_STATE_UNKNOWN"), 0);
    }

    #[test]
    fn a_pickle_that_would_call_a_function_is_refused() {
        // `pickle.dumps(Evil())` where `Evil.__reduce__` returns `(os.system, ("echo pwned",))`.
        let evil: &[u8] = b"\x80\x04\x95%\x00\x00\x00\x00\x00\x00\x00\x8c\x05posix\x94\x8c\x06system\x94\x93\x94\x8c\x0aecho pwned\x94\x85\x94R\x94.";
        let dir = temp_dir("scenarionet-evil");
        let target = dir.join("evil.pkl");
        std::fs::write(&target, evil).unwrap();
        let err = import_scenarionet(&target).unwrap_err();
        let msg = err.to_string();
        assert!(matches!(err, ImportError::Pickle { source: pickle::PickleError::RefusedGlobal { .. }, .. }), "{msg}");
        assert!(msg.contains("posix.system") && msg.contains("evil.pkl"), "{msg}");
        let _ = std::fs::remove_dir_all(dir);
    }

    #[test]
    fn corrupted_copies_never_panic() {
        let Some(path) = sample("scenarionet/womd_250011f460de6135.pkl.gz") else { return };
        let (compressed, plain) =
            corrupt_compressed_and_plain(&path, "scenarionet", "pkl", 0x5EED_0041, |p| import_scenarionet(p));
        assert_eq!(compressed, 20);
        // On the inflated pickle every truncation is an error (no STOP); a flipped bit may land in data.
        assert!(plain >= 8, "only {plain} corrupted pickle copies were rejected");
    }
}
