//! Real recorded scenarios in: Waymo Open Motion (TFRecord, GPUDrive / Nocturne JSON), ScenarioNet
//! / MetaDrive pickles (nuScenes, Waymo), Argoverse 2 and CommonRoad → [`Scenario`].
//!
//! Every importer produces scenarios that run closed loop like generated ones: a lane graph that
//! passes [`Map::validate`], the expert ego at the rear axle, agent tracks, light states per
//! connector and the mission route. What a source does not provide is derived or defaulted here
//! and listed in [`Scenario::notes`], together with the metrics the source cannot support.
//!
//! Shared conventions (each importer's module doc adds its own):
//! - **Compression.** Every file is read through [`read_file`], which inflates gzip streams
//!   (recognised by their magic bytes, whatever the file is called); a corrupt stream is an
//!   [`ImportError::Gzip`] naming the file.
//! - **Timing.** Logs are sampled at 0.1 s. Iteration 0 is log step `t0_index`, chosen per
//!   source (Waymo: its `current_time_index`, 10; others: 2 s of history, 20, or less for short
//!   logs, see [`choose_timing`]). `num_iterations = steps − t0_index − 1`, so the last
//!   iteration still has one recorded step ahead. A short log gives a short scenario: metrics run
//!   over fewer iterations (nothing is stretched or extrapolated), and in the last 8 s the
//!   expert's future is cut at the log end.
//! - **History.** When fewer than 21 states precede and include `t0_index` (Waymo has 11), the
//!   log is *not* padded here; a consumer that needs a full 2 s buffer repeats the earliest
//!   state, and the scenario notes say so.
//! - **Ego.** Rear-axle pose; where a source gives the box centre, the rear axle lies behind it
//!   along the heading by the ego vehicle's offset. Where the source records the ego's box
//!   (CommonRoad's chosen vehicle, the WOMD SDC), [`Scenario::ego_vehicle`] is the Pacifica
//!   scaled to that box ([`VehicleParameters::with_box`]) and the notes say so; otherwise (AV2)
//!   the ego is the Pacifica (1.461 m offset).
//!   Velocity is rotated into the body frame; yaw rate, accelerations and steering come from
//!   central finite differences (one-sided at the ends); yaw rates and the velocities that are
//!   differentiated into accelerations are averaged over 0.5 s first, since recorded poses are
//!   noisy.
//! - **Roadblocks.** Parallel same-direction lanes (the neighbour relation, transitively) of the
//!   same kind form one roadblock; its lanes are ordered left to right by their lateral offset.
//!   Connector roadblocks whose footprints overlap form one intersection (its outline is their
//!   convex hull).
//! - **Route.** The roadblocks the expert's path passes through from `t0_index` on, gaps closed
//!   by a short search in the roadblock graph, extended by up to two successors past the end.

pub mod av2;
pub mod commonroad;
pub mod gpudrive;
pub mod lane_inference;
pub mod pickle;
pub mod real_splits;
pub mod scenarionet;
pub mod tfrecord;
pub mod waymo;

pub use av2::import_av2;
pub use commonroad::import_commonroad;
pub use gpudrive::import_gpudrive;
pub use scenarionet::import_scenarionet;
pub use waymo::import_waymo;

use crate::geometry::{Polyline, Pose, unwrap_angles, wrap_angle};
use crate::map::{Intersection, Lane, LaneId, LaneKind, Map, Roadblock, RoadblockId, RoadblockKind};
use crate::scenario::Scenario;
use crate::state::{EgoState, VehicleParameters};
use std::collections::{HashMap, VecDeque};
use std::path::{Path, PathBuf};

/// Log sample period of every supported source (s).
pub const LOG_DT: f64 = 0.1;
/// Past steps of a full 2 s history buffer (plus the current step = 21 states).
pub const HISTORY_STEPS: usize = 20;
/// Lane width assumed where a source gives no boundary (m).
pub const DEFAULT_LANE_WIDTH: f64 = 3.7;
/// Speed limit assumed where a source gives none: 35 mph, a common US urban limit (m/s).
pub const DEFAULT_SPEED_LIMIT: f64 = 35.0 * MPH_TO_MPS;
/// Metres per second in one mile per hour.
pub const MPH_TO_MPS: f64 = 0.447_04;
/// Largest inflated size of a gzip-compressed file (bytes); guards against decompression bombs.
pub const MAX_INFLATED_BYTES: u64 = 1 << 30;
/// Largest log length an importer accepts (steps); guards allocations against corrupt indices.
pub const MAX_LOG_STEPS: usize = 100_000;
/// Shortest log that still gives one iteration with a step ahead.
const MIN_LOG_STEPS: usize = 3;
/// Roadblocks appended to the route past the end of the expert's path.
const ROUTE_EXTENSION_ROADBLOCKS: usize = 2;
/// Deepest roadblock-graph search used to close a gap in the expert's roadblock sequence.
const ROUTE_GAP_SEARCH_DEPTH: usize = 4;
/// Margin added around connector footprints before testing them for overlap (m).
const INTERSECTION_MARGIN: f64 = 0.5;
/// Speed below which steering is not inferred from the yaw rate (m/s).
const STEERING_MIN_SPEED: f64 = 0.5;
/// Half width of the moving average applied before second derivatives (samples; 0.5 s window).
const SMOOTHING_HALF_WINDOW: usize = 2;
/// Steering angle limit used when inferring steering (rad; nuPlan's π/3).
const MAX_STEERING: f64 = std::f64::consts::FRAC_PI_3;

/// An importer failure, always naming the file.
#[derive(Debug, thiserror::Error)]
pub enum ImportError {
    /// Reading the file, or listing the directory, failed.
    #[error("{path}: {source}")]
    Io {
        /// File or directory concerned.
        path: PathBuf,
        /// The operating system's error.
        source: std::io::Error,
    },
    /// The file starts with the gzip magic bytes but does not inflate.
    #[error("{path}: corrupt gzip stream: {source}")]
    Gzip {
        /// File concerned.
        path: PathBuf,
        /// The inflater's error.
        source: std::io::Error,
    },
    /// The ScenarioNet pickle is malformed or asks for a global the reader refuses.
    #[error("{path}: not a readable pickle: {source}")]
    Pickle {
        /// File concerned.
        path: PathBuf,
        /// What the pickle reader rejected, with its byte offset.
        source: pickle::PickleError,
    },
    /// The Waymo file's TFRecord framing is cut short or fails a CRC check.
    #[error("{path}: malformed TFRecord: {source}")]
    TfRecord {
        /// File concerned.
        path: PathBuf,
        /// Which record is bad, and how.
        source: tfrecord::TfRecordError,
    },
    /// A TFRecord payload does not decode as a `waymo.open_dataset.Scenario` message.
    #[error("{path}: record {record} is not a Waymo Scenario protobuf: {source}")]
    Protobuf {
        /// File concerned.
        path: PathBuf,
        /// Index of the record in the file (from 0).
        record: usize,
        /// The protobuf decoder's error.
        source: prost::DecodeError,
    },
    /// An AV2 forecasting-scenario parquet file is malformed.
    #[error("{path}: malformed parquet: {source}")]
    Parquet {
        /// File concerned.
        path: PathBuf,
        /// The parquet reader's error.
        source: parquet::errors::ParquetError,
    },
    /// Arrow record batches are malformed: an AV2 feather (Arrow IPC) file, or parquet pages
    /// decoded into Arrow.
    #[error("{path}: malformed Arrow/feather data: {source}")]
    Arrow {
        /// File concerned.
        path: PathBuf,
        /// The Arrow reader's error.
        source: arrow_schema::ArrowError,
    },
    /// A GPUDrive scene or an AV2 map archive is not JSON of the expected layout.
    #[error("{path}: malformed JSON: {source}")]
    Json {
        /// File concerned.
        path: PathBuf,
        /// The JSON parser's error.
        source: serde_json::Error,
    },
    /// A CommonRoad file is not well-formed XML.
    #[error("{path}: malformed XML: {source}")]
    Xml {
        /// File concerned.
        path: PathBuf,
        /// The XML parser's error.
        source: roxmltree::Error,
    },
    /// The file parses but its content cannot be imported (bad value, unsupported sample
    /// period, too short a log, no derivable route, ...).
    #[error("{path}: {reason}")]
    Invalid {
        /// File or directory concerned.
        path: PathBuf,
        /// What is wrong, for the user.
        reason: String,
    },
    /// Something the importer needs is absent (a record, a column, the map, the ego track).
    #[error("{path}: no {what} found")]
    Missing {
        /// File or directory searched.
        path: PathBuf,
        /// What was looked for, as a noun phrase ("TFRecord record", "column `x`").
        what: String,
    },
    /// The assembled scenario failed [`Map::validate`] or [`Scenario::validate`].
    #[error("{path}: the imported scenario is inconsistent: {reason}")]
    Inconsistent {
        /// File concerned.
        path: PathBuf,
        /// The validator's message.
        reason: String,
    },
    /// A third-party decoder panicked on malformed input (caught by `decode_guarded`).
    #[error("{path}: the {decoder} decoder failed on malformed input: {message}")]
    DecoderPanic {
        /// File concerned.
        path: PathBuf,
        /// Which decoder panicked (`"parquet"`, `"Arrow IPC"`).
        decoder: &'static str,
        /// The panic's message, or a placeholder when it carried none.
        message: String,
    },
}

/// Runs a third-party decoder over untrusted bytes, turning a panic into
/// [`ImportError::DecoderPanic`]. The parquet and Arrow IPC readers assert on some malformed
/// pages instead of returning an error (parquet 60.2: a data page whose dictionary page was
/// never read panics with "Decoder for dict should have been set"). The decoder's state dies
/// with the closure, so nothing half-built is reused. Needs the default `panic = "unwind"`.
pub(crate) fn decode_guarded<T>(
    path: &Path,
    decoder: &'static str,
    decode: impl FnOnce() -> Result<T, ImportError>,
) -> Result<T, ImportError> {
    std::panic::catch_unwind(std::panic::AssertUnwindSafe(decode)).unwrap_or_else(|payload| {
        let message = payload
            .downcast_ref::<&str>()
            .map(|s| (*s).to_owned())
            .or_else(|| payload.downcast_ref::<String>().cloned())
            .unwrap_or_else(|| "panic without a message".to_owned());
        Err(ImportError::DecoderPanic { path: path.to_path_buf(), decoder, message })
    })
}

impl ImportError {
    pub(crate) fn invalid(path: &Path, reason: impl Into<String>) -> Self {
        ImportError::Invalid { path: path.to_path_buf(), reason: reason.into() }
    }

    pub(crate) fn io(path: &Path, source: std::io::Error) -> Self {
        ImportError::Io { path: path.to_path_buf(), source }
    }
}

/// The data sets the CLI can import.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Source {
    /// Waymo Open Motion `Scenario` protobufs in a TFRecord file ([`import_waymo`]).
    Waymo,
    /// An Argoverse 2 forecasting-scenario or sensor-log directory ([`import_av2`]).
    Argoverse2,
    /// CommonRoad XML, including the NGSIM scenes ([`import_commonroad`]).
    CommonRoad,
    /// Waymo Open Motion scenes in the GPUDrive / Nocturne JSON layout.
    GpuDrive,
    /// ScenarioNet / MetaDrive scenario-description pickles.
    ScenarioNet,
}

impl Source {
    /// The source a file's name suggests (`.tfrecord`, `.json`, `.pkl`, `.xml`, each optionally
    /// `.gz`), or an AV2 scenario directory.
    pub fn guess(path: &Path) -> Option<Source> {
        if path.is_dir() {
            return Some(Source::Argoverse2);
        }
        let name = path.file_name()?.to_str()?.to_ascii_lowercase();
        let name = name.strip_suffix(".gz").unwrap_or(&name);
        if name.ends_with(".xml") {
            Some(Source::CommonRoad)
        } else if name.ends_with(".pkl") {
            Some(Source::ScenarioNet)
        } else if name.ends_with(".json") {
            Some(Source::GpuDrive)
        } else if name.contains(".tfrecord") {
            Some(Source::Waymo)
        } else {
            None
        }
    }
}

/// Imports every scenario a path holds, from the given source.
pub fn import(source: Source, path: &Path) -> Result<Vec<Scenario>, ImportError> {
    match source {
        Source::Waymo => import_waymo(path),
        Source::Argoverse2 => import_av2(path),
        Source::CommonRoad => import_commonroad(path),
        Source::GpuDrive => import_gpudrive(path),
        Source::ScenarioNet => import_scenarionet(path),
    }
}

/// Root of the real-data samples: `$ASYNCDRIVER_DATA`, else `shared/data` beside the project.
pub fn data_root() -> PathBuf {
    match std::env::var_os("ASYNCDRIVER_DATA") {
        Some(p) => PathBuf::from(p),
        None => PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/../../shared/data")),
    }
}

/// Fraction of the expert's logged rear-axle positions that lie inside some lane or connector.
///
/// The map must be indexed ([`Scenario::validate`] does that).
pub fn ego_on_lane_fraction(sc: &Scenario) -> f64 {
    if sc.ego.is_empty() {
        return 0.0;
    }
    let inside = sc.ego.iter().filter(|e| !sc.map.lanes_containing(e.rear_axle.point()).is_empty()).count();
    inside as f64 / sc.ego.len() as f64
}

/// One line describing an imported scenario: sizes, ego-on-lane fraction and notes.
pub fn summary_line(sc: &Scenario) -> String {
    let connectors = sc.map.lanes.iter().filter(|l| l.is_connector()).count();
    format!(
        "{}: {} steps (t0 {}, {} iterations), {} agents, {} lanes ({} connectors), {} roadblocks, route {} roadblocks, \
         {} signal tracks, ego on lane {:.3}; notes: {}",
        sc.name,
        sc.log_len(),
        sc.t0_index,
        sc.num_iterations,
        sc.agents.len(),
        sc.map.lanes.len(),
        connectors,
        sc.map.roadblocks.len(),
        sc.route_roadblocks.len(),
        sc.traffic_lights.len(),
        ego_on_lane_fraction(sc),
        sc.notes.join("; ")
    )
}

/// Replaces every character that is not ASCII alphanumeric, `-` or `_`, so names are file-safe.
pub(crate) fn file_safe(name: &str) -> String {
    name.chars().map(|c| if c.is_ascii_alphanumeric() || c == '-' || c == '_' { c } else { '_' }).collect()
}

/// Reads a whole file, naming it in the error; a gzip stream (magic `1f 8b`) is inflated, at
/// most [`MAX_INFLATED_BYTES`].
pub fn read_file(path: &Path) -> Result<Vec<u8>, ImportError> {
    use std::io::Read;
    let bytes = std::fs::read(path).map_err(|e| ImportError::io(path, e))?;
    if !bytes.starts_with(&[0x1f, 0x8b]) {
        return Ok(bytes);
    }
    let _span = tracing::debug_span!("gunzip", path = %path.display(), compressed = bytes.len()).entered();
    let mut out = Vec::with_capacity(bytes.len() * 4);
    let mut decoder = flate2::read::MultiGzDecoder::new(&bytes[..]).take(MAX_INFLATED_BYTES + 1);
    decoder.read_to_end(&mut out).map_err(|source| ImportError::Gzip { path: path.to_path_buf(), source })?;
    if out.len() as u64 > MAX_INFLATED_BYTES {
        return Err(ImportError::invalid(path, format!("inflates to more than {MAX_INFLATED_BYTES} bytes")));
    }
    Ok(out)
}

/// Whether a file name ends in `ext` or `ext.gz` (`ext` with its dot, lower case).
pub(crate) fn has_extension(path: &Path, ext: &str) -> bool {
    let Some(name) = path.file_name().and_then(|n| n.to_str()) else { return false };
    let name = name.to_ascii_lowercase();
    name.ends_with(ext) || name.strip_suffix(".gz").is_some_and(|n| n.ends_with(ext))
}

/// Files of a directory whose names end in `ext` (or `ext.gz`), sorted; a file path is returned
/// as it is.
pub(crate) fn files_with_extension(path: &Path, ext: &str, what: &str) -> Result<Vec<PathBuf>, ImportError> {
    if !path.is_dir() {
        return Ok(vec![path.to_path_buf()]);
    }
    let mut files: Vec<PathBuf> = std::fs::read_dir(path)
        .map_err(|e| ImportError::io(path, e))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.is_file() && has_extension(p, ext))
        .collect();
    files.sort();
    if files.is_empty() {
        return Err(ImportError::Missing { path: path.to_path_buf(), what: what.into() });
    }
    Ok(files)
}

/// `(t0_index, num_iterations)` for a log of `steps` steps: `t0_index` is `preferred_t0`, or
/// half the log when that leaves too little to simulate; one recorded step stays ahead of the
/// last iteration.
pub fn choose_timing(path: &Path, steps: usize, preferred_t0: usize) -> Result<(usize, usize), ImportError> {
    if steps < MIN_LOG_STEPS {
        return Err(ImportError::invalid(
            path,
            format!("the ego is recorded for {steps} steps; at least {MIN_LOG_STEPS} are needed"),
        ));
    }
    let t0 = preferred_t0.min((steps - 1) / 2);
    Ok((t0, steps - t0 - 1))
}

/// Notes every importer adds about timing and history.
pub(crate) fn timing_notes(steps: usize, t0: usize, iterations: usize) -> Vec<String> {
    let mut notes = vec![format!(
        "log of {steps} steps ({:.1} s): simulation runs {iterations} iterations ({:.1} s) from log step {t0}; \
         metrics are computed over these iterations (nuPlan scenarios have 150), and the expert's 8 s future is \
         cut at the log end",
        steps.saturating_sub(1) as f64 * LOG_DT,
        iterations as f64 * LOG_DT
    )];
    if t0 < HISTORY_STEPS {
        notes.push(format!(
            "history before iteration 0 has {} states, not 21: the log is not padded; a 2 s history buffer repeats \
             the earliest state",
            t0 + 1
        ));
    }
    notes
}

/// Central finite differences of a uniformly sampled signal (one-sided at the ends).
pub(crate) fn derivative(values: &[f64], dt: f64) -> Vec<f64> {
    let n = values.len();
    (0..n)
        .map(|i| match n {
            0 | 1 => 0.0,
            _ if i == 0 => (values[1] - values[0]) / dt,
            _ if i == n - 1 => (values[n - 1] - values[n - 2]) / dt,
            _ => (values[i + 1] - values[i - 1]) / (2.0 * dt),
        })
        .collect()
}

/// Centred moving average over `2·half + 1` samples (the window shrinks at the ends).
pub(crate) fn smooth(values: &[f64], half: usize) -> Vec<f64> {
    let n = values.len();
    (0..n)
        .map(|i| {
            let lo = i.saturating_sub(half);
            let hi = (i + half + 1).min(n);
            values[lo..hi].iter().sum::<f64>() / (hi - lo) as f64
        })
        .collect()
}

/// Yaw rate per step (rad/s) from headings, unwrapped first so ±π crossings are smooth, then
/// averaged over 0.5 s: recorded headings jitter (NGSIM by up to 0.5 rad between samples), and
/// the yaw rate also feeds the rear-axle velocity and the steering angle.
pub(crate) fn yaw_rates(headings: &[f64], dt: f64) -> Vec<f64> {
    smooth(&derivative(&unwrap_angles(headings), dt), SMOOTHING_HALF_WINDOW)
}

/// Rear-axle poses and global rear-axle velocities of a vehicle recorded at its box centre.
///
/// `center_velocity` is the global velocity of the centre where the source records it; the
/// rear axle's is `v_c − ω × r` with `r` the rear-axle-to-centre offset. Without it, velocities
/// come from finite differences of the rear-axle positions later.
pub(crate) fn rear_axle_from_center(
    centers: &[Pose],
    center_velocity: Option<&[[f64; 2]]>,
    dt: f64,
    vehicle: &VehicleParameters,
) -> (Vec<Pose>, Option<Vec<[f64; 2]>>) {
    let d = vehicle.rear_axle_to_center();
    let rear: Vec<Pose> = centers.iter().map(|c| c.forward(-d)).collect();
    let velocity = center_velocity.map(|vc| {
        let omega = yaw_rates(&centers.iter().map(|c| c.heading).collect::<Vec<_>>(), dt);
        centers
            .iter()
            .zip(vc)
            .zip(omega)
            .map(|((c, v), w)| {
                let (s, co) = c.heading.sin_cos();
                // ω × r for r = d·(cos θ, sin θ) is ω·d·(−sin θ, cos θ).
                [v[0] + w * d * s, v[1] - w * d * co]
            })
            .collect()
    });
    (rear, velocity)
}

/// Expert ego states from rear-axle poses, one per log step, and (if recorded) the rear axle's
/// global velocity. Accelerations, yaw rate/acceleration and steering are finite differences;
/// steering follows the kinematic bicycle, `δ = atan(ω·L / v)`, above walking speed.
pub(crate) fn ego_states(rear: &[Pose], velocity_global: Option<&[[f64; 2]]>, dt: f64) -> Vec<EgoState> {
    let n = rear.len();
    let xs: Vec<f64> = rear.iter().map(|p| p.x).collect();
    let ys: Vec<f64> = rear.iter().map(|p| p.y).collect();
    let (vx, vy): (Vec<f64>, Vec<f64>) = match velocity_global {
        Some(v) if v.len() == n => (v.iter().map(|v| v[0]).collect(), v.iter().map(|v| v[1]).collect()),
        _ => (derivative(&xs, dt), derivative(&ys, dt)),
    };
    // Recorded positions and headings are noisy (NGSIM especially); second derivatives are
    // taken of smoothed first derivatives so single-sample jitter does not become a 15 m/s² spike.
    let ax = derivative(&smooth(&vx, SMOOTHING_HALF_WINDOW), dt);
    let ay = derivative(&smooth(&vy, SMOOTHING_HALF_WINDOW), dt);
    let omega = yaw_rates(&rear.iter().map(|p| p.heading).collect::<Vec<_>>(), dt);
    let alpha = derivative(&omega, dt);
    let wheel_base = VehicleParameters::PACIFICA.wheel_base;
    let mut out: Vec<EgoState> = (0..n)
        .map(|i| {
            let pose = Pose::new(rear[i].x, rear[i].y, wrap_angle(rear[i].heading));
            let velocity = pose.vector_to_local([vx[i], vy[i]]);
            let acceleration = pose.vector_to_local([ax[i], ay[i]]);
            let steering_angle = if velocity[0].abs() > STEERING_MIN_SPEED {
                (omega[i] * wheel_base / velocity[0]).atan().clamp(-MAX_STEERING, MAX_STEERING)
            } else {
                0.0
            };
            EgoState {
                time_s: i as f64 * dt,
                rear_axle: pose,
                velocity,
                acceleration,
                angular_velocity: omega[i],
                angular_acceleration: alpha[i],
                steering_angle,
                steering_rate: 0.0,
            }
        })
        .collect();
    let steering: Vec<f64> = out.iter().map(|e| e.steering_angle).collect();
    for (e, r) in out.iter_mut().zip(derivative(&steering, dt)) {
        e.steering_rate = r;
    }
    out
}

/// Fills unobserved steps of a track with the nearest observed one (earlier wins on ties).
/// Returns `None` when nothing is observed.
pub(crate) fn fill_nearest<T: Copy>(values: &[Option<T>]) -> Option<Vec<T>> {
    let first = values.iter().flatten().next().copied()?;
    let n = values.len();
    let mut prev: Vec<Option<usize>> = vec![None; n];
    let mut next: Vec<Option<usize>> = vec![None; n];
    let mut last = None;
    for i in 0..n {
        if values[i].is_some() {
            last = Some(i);
        }
        prev[i] = last;
    }
    last = None;
    for i in (0..n).rev() {
        if values[i].is_some() {
            last = Some(i);
        }
        next[i] = last;
    }
    let out = (0..n)
        .map(|i| {
            let j = match (prev[i], next[i]) {
                (Some(p), Some(q)) => {
                    if q - i < i - p {
                        q
                    } else {
                        p
                    }
                }
                (Some(p), None) => p,
                (None, Some(q)) => q,
                (None, None) => i,
            };
            values[j].unwrap_or(first)
        })
        .collect();
    Some(out)
}

/// Mid-line of two boundaries running the same way: both resampled at the same arc-length
/// fractions and averaged. `samples` points (at least 2).
pub(crate) fn midline(left: &[[f64; 2]], right: &[[f64; 2]], samples: usize) -> Vec<[f64; 2]> {
    let l = Polyline::new(left.to_vec());
    let r = Polyline::new(right.to_vec());
    let samples = samples.max(2);
    (0..samples)
        .map(|k| {
            let f = k as f64 / (samples - 1) as f64;
            let a = l.point_at(f * l.length());
            let b = r.point_at(f * r.length());
            [0.5 * (a[0] + b[0]), 0.5 * (a[1] + b[1])]
        })
        .collect()
}

/// Number of mid-line samples for boundaries of the given lengths: about one per metre.
pub(crate) fn midline_samples(left: &[[f64; 2]], right: &[[f64; 2]]) -> usize {
    let len = Polyline::new(left.to_vec()).length().max(Polyline::new(right.to_vec()).length());
    // Both lengths are finite here (callers check coordinates first); cap keeps the count sane.
    (len.ceil() as usize).clamp(2, 2000)
}

/// A lane as an importer reads it, before ids are assigned and roadblocks derived.
#[derive(Debug, Clone, Default)]
pub(crate) struct RawLane {
    /// The source's id, for messages.
    pub name: String,
    pub centerline: Vec<[f64; 2]>,
    /// Left and right boundaries along the direction of travel; fewer than 2 points means
    /// "unknown" and the centerline is offset by half [`DEFAULT_LANE_WIDTH`] instead.
    pub left: Vec<[f64; 2]>,
    pub right: Vec<[f64; 2]>,
    pub speed_limit: Option<f64>,
    /// Indices into the importer's raw-lane list.
    pub successors: Vec<usize>,
    pub predecessors: Vec<usize>,
    pub left_neighbor: Option<usize>,
    pub right_neighbor: Option<usize>,
    pub connector: bool,
    pub signalized: bool,
}

/// The lane graph built from raw lanes.
pub(crate) struct LaneGraph {
    /// Lanes, roadblocks and intersections; the other layers are left empty for the importer.
    pub map: Map,
    /// Map lane id of each raw lane (`None` where the raw lane was dropped as degenerate).
    pub lane_of_raw: Vec<Option<LaneId>>,
    /// Source ids of raw lanes dropped because their centerline had fewer than two distinct
    /// points or a non-finite coordinate.
    pub dropped: Vec<String>,
    /// Lane boundaries that were missing and offset from the centerline instead.
    pub offset_boundaries: usize,
}

fn finite_points(points: &[[f64; 2]]) -> bool {
    points.iter().all(|p| p[0].is_finite() && p[1].is_finite())
}

/// Disjoint-set forest over `0..n` (path halving, no ranks: the sets here are small).
struct UnionFind(Vec<usize>);

impl UnionFind {
    fn new(n: usize) -> Self {
        Self((0..n).collect())
    }

    fn find(&mut self, mut a: usize) -> usize {
        while self.0[a] != a {
            self.0[a] = self.0[self.0[a]];
            a = self.0[a];
        }
        a
    }

    fn union(&mut self, a: usize, b: usize) {
        let (ra, rb) = (self.find(a), self.find(b));
        if ra != rb {
            self.0[ra.max(rb)] = ra.min(rb);
        }
    }
}

/// Convex hull (counter-clockwise, not closed) by Andrew's monotone chain.
pub(crate) fn convex_hull(points: &[[f64; 2]]) -> Vec<[f64; 2]> {
    let mut pts: Vec<[f64; 2]> = points.iter().copied().filter(|p| p[0].is_finite() && p[1].is_finite()).collect();
    pts.sort_by(|a, b| a[0].total_cmp(&b[0]).then(a[1].total_cmp(&b[1])));
    pts.dedup();
    if pts.len() < 3 {
        return pts;
    }
    let cross = |o: [f64; 2], a: [f64; 2], b: [f64; 2]| (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0]);
    let mut hull: Vec<[f64; 2]> = Vec::with_capacity(2 * pts.len());
    for pass in 0..2 {
        let start = hull.len();
        let iter: Box<dyn Iterator<Item = &[f64; 2]>> =
            if pass == 0 { Box::new(pts.iter()) } else { Box::new(pts.iter().rev()) };
        for &p in iter {
            while hull.len() >= start + 2 && cross(hull[hull.len() - 2], hull[hull.len() - 1], p) <= 0.0 {
                hull.pop();
            }
            hull.push(p);
        }
        // The last point of each chain starts the other one.
        hull.pop();
    }
    hull
}

fn bbox(points: &[[f64; 2]]) -> [f64; 4] {
    let mut b = [f64::INFINITY, f64::INFINITY, f64::NEG_INFINITY, f64::NEG_INFINITY];
    for p in points {
        b[0] = b[0].min(p[0]);
        b[1] = b[1].min(p[1]);
        b[2] = b[2].max(p[0]);
        b[3] = b[3].max(p[1]);
    }
    b
}

fn bboxes_overlap(a: [f64; 4], b: [f64; 4], margin: f64) -> bool {
    a[0] - margin <= b[2] && b[0] - margin <= a[2] && a[1] - margin <= b[3] && b[1] - margin <= a[3]
}

/// Builds lanes, roadblocks and intersections from raw lanes.
///
/// Drops lanes with fewer than two distinct centerline points (and every reference to them),
/// makes successor/predecessor links symmetric, replaces missing boundaries by centerline
/// offsets, and derives roadblocks and intersections as the module doc describes.
pub(crate) fn build_lane_graph(raw: Vec<RawLane>) -> LaneGraph {
    let _span = tracing::info_span!("build_lane_graph", lanes = raw.len()).entered();
    let RawLanes { mut lanes, lane_of_raw, dropped, offset_boundaries } = lanes_of(&raw);
    let mut roadblocks = roadblocks_of(&mut lanes);
    let intersections = intersections_of(&lanes, &mut roadblocks);
    let mut map = Map::default();
    map.lanes = lanes;
    map.roadblocks = roadblocks;
    map.intersections = intersections;
    LaneGraph { map, lane_of_raw, dropped, offset_boundaries }
}

/// The lanes of [`build_lane_graph`] before roadblocks: which raw lane became which, the names
/// of those dropped, and how many boundaries were offsets of the centreline.
struct RawLanes {
    lanes: Vec<Lane>,
    lane_of_raw: Vec<Option<LaneId>>,
    dropped: Vec<String>,
    offset_boundaries: usize,
}

/// Lanes with at least two finite centreline points, their links made symmetric and
/// deduplicated, missing boundaries offset from the centreline by half a default lane.
fn lanes_of(raw: &[RawLane]) -> RawLanes {
    let mut lane_of_raw: Vec<Option<LaneId>> = vec![None; raw.len()];
    let mut kept: Vec<usize> = Vec::new();
    for (i, r) in raw.iter().enumerate() {
        let c = Polyline::new(r.centerline.clone());
        if c.len() >= 2 && finite_points(&r.centerline) && finite_points(&r.left) && finite_points(&r.right) {
            lane_of_raw[i] = Some(kept.len());
            kept.push(i);
        }
    }
    let dropped: Vec<String> =
        raw.iter().zip(&lane_of_raw).filter(|(_, l)| l.is_none()).map(|(r, _)| r.name.clone()).collect();
    let map_ref = |t: usize| lane_of_raw.get(t).copied().flatten();
    let n = kept.len();
    let mut successors: Vec<Vec<LaneId>> = vec![vec![]; n];
    let mut predecessors: Vec<Vec<LaneId>> = vec![vec![]; n];
    for (id, &ri) in kept.iter().enumerate() {
        for t in raw[ri].successors.iter().filter_map(|&t| map_ref(t)) {
            if t != id {
                successors[id].push(t);
                predecessors[t].push(id);
            }
        }
        for t in raw[ri].predecessors.iter().filter_map(|&t| map_ref(t)) {
            if t != id {
                predecessors[id].push(t);
                successors[t].push(id);
            }
        }
    }
    for v in successors.iter_mut().chain(predecessors.iter_mut()) {
        v.sort_unstable();
        v.dedup();
    }
    let mut offset_boundaries = 0;
    let mut lanes: Vec<Lane> = Vec::with_capacity(n);
    for (id, &ri) in kept.iter().enumerate() {
        let r = &raw[ri];
        let centerline = Polyline::new(r.centerline.clone());
        let mut boundary = |pts: &[[f64; 2]], side: f64| {
            let b = Polyline::new(pts.to_vec());
            if b.len() >= 2 {
                b
            } else {
                offset_boundaries += 1;
                centerline.offset(side * DEFAULT_LANE_WIDTH / 2.0)
            }
        };
        let left = boundary(&r.left, 1.0);
        let right = boundary(&r.right, -1.0);
        let kind = if r.connector { LaneKind::Connector } else { LaneKind::Lane };
        let mut lane = Lane::new(id, kind, 0, centerline, left, right, r.speed_limit);
        lane.successors = std::mem::take(&mut successors[id]);
        lane.predecessors = std::mem::take(&mut predecessors[id]);
        // Neighbours must be of the same kind to share a roadblock; others are kept as links.
        lane.left_neighbor = r.left_neighbor.and_then(map_ref).filter(|&t| t != id);
        lane.right_neighbor = r.right_neighbor.and_then(map_ref).filter(|&t| t != id);
        lane.signalized = r.connector && r.signalized;
        lanes.push(lane);
    }

    RawLanes { lanes, lane_of_raw, dropped, offset_boundaries }
}

/// Roadblocks: same-kind neighbours, transitively, ordered left to right, linked as their
/// lanes are; each lane learns its roadblock.
fn roadblocks_of(lanes: &mut [Lane]) -> Vec<Roadblock> {
    let n = lanes.len();
    let mut uf = UnionFind::new(n);
    for l in lanes.iter() {
        for nb in [l.left_neighbor, l.right_neighbor].into_iter().flatten() {
            if lanes[nb].kind == l.kind {
                uf.union(l.id, nb);
            }
        }
    }
    let mut group_of_root: HashMap<usize, RoadblockId> = HashMap::new();
    let mut groups: Vec<Vec<LaneId>> = Vec::new();
    for (id, lane) in lanes.iter_mut().enumerate() {
        let root = uf.find(id);
        let g = *group_of_root.entry(root).or_insert_with(|| {
            groups.push(vec![]);
            groups.len() - 1
        });
        groups[g].push(id);
        lane.roadblock = g;
    }
    let mut roadblocks: Vec<Roadblock> = groups
        .into_iter()
        .enumerate()
        .map(|(rid, mut members)| {
            let reference = lanes[members[0]].centerline.clone();
            let lateral = |l: &Lane| {
                let mid = l.centerline.point_at(0.5 * l.centerline.length());
                reference.project(mid).lateral
            };
            members.sort_by(|&a, &b| lateral(&lanes[b]).total_cmp(&lateral(&lanes[a])));
            let kind =
                if lanes[members[0]].is_connector() { RoadblockKind::Connector } else { RoadblockKind::Roadblock };
            Roadblock { id: rid, kind, lanes: members, successors: vec![], predecessors: vec![], intersection: None }
        })
        .collect();
    for rb in &mut roadblocks {
        let mut succ: Vec<RoadblockId> = vec![];
        let mut pred: Vec<RoadblockId> = vec![];
        for &l in &rb.lanes {
            succ.extend(lanes[l].successors.iter().map(|&s| lanes[s].roadblock));
            pred.extend(lanes[l].predecessors.iter().map(|&s| lanes[s].roadblock));
        }
        for v in [&mut succ, &mut pred] {
            v.retain(|&r| r != rb.id);
            v.sort_unstable();
            v.dedup();
        }
        rb.successors = succ;
        rb.predecessors = pred;
    }

    roadblocks
}

/// Intersections: connector roadblocks whose footprints overlap, each outlined by the convex
/// hull of its connectors' boundaries; each such roadblock learns its intersection.
fn intersections_of(lanes: &[Lane], roadblocks: &mut [Roadblock]) -> Vec<Intersection> {
    let connector_rbs: Vec<RoadblockId> =
        roadblocks.iter().filter(|r| r.kind == RoadblockKind::Connector).map(|r| r.id).collect();
    let footprint = |rb: &Roadblock| -> Vec<[f64; 2]> {
        rb.lanes
            .iter()
            .flat_map(|&l| lanes[l].left_boundary.points().iter().chain(lanes[l].right_boundary.points()).copied())
            .collect()
    };
    let boxes: Vec<[f64; 4]> = connector_rbs.iter().map(|&r| bbox(&footprint(&roadblocks[r]))).collect();
    let mut uf = UnionFind::new(connector_rbs.len());
    for i in 0..connector_rbs.len() {
        for j in i + 1..connector_rbs.len() {
            if bboxes_overlap(boxes[i], boxes[j], INTERSECTION_MARGIN) {
                uf.union(i, j);
            }
        }
    }
    let mut intersections: Vec<Intersection> = Vec::new();
    let mut inter_of_root: HashMap<usize, usize> = HashMap::new();
    let mut hull_points: Vec<Vec<[f64; 2]>> = Vec::new();
    for (i, &r) in connector_rbs.iter().enumerate() {
        let root = uf.find(i);
        let k = *inter_of_root.entry(root).or_insert_with(|| {
            hull_points.push(vec![]);
            intersections.push(Intersection { id: intersections.len(), outline: vec![], signalized: false });
            intersections.len() - 1
        });
        hull_points[k].extend(footprint(&roadblocks[r]));
        intersections[k].signalized |= roadblocks[r].lanes.iter().any(|&l| lanes[l].signalized);
        roadblocks[r].intersection = Some(k);
    }
    for (inter, pts) in intersections.iter_mut().zip(hull_points) {
        inter.outline = convex_hull(&pts);
    }
    intersections
}

/// Fills missing speed limits: a connector takes the highest limit of the lanes it joins; what
/// is still missing gets [`DEFAULT_SPEED_LIMIT`]. Returns how many lanes got the default.
pub(crate) fn fill_speed_limits(raw: &mut [RawLane]) -> usize {
    let known: Vec<Option<f64>> = raw.iter().map(|r| r.speed_limit).collect();
    for r in raw.iter_mut().filter(|r| r.connector && r.speed_limit.is_none()) {
        r.speed_limit = r
            .predecessors
            .iter()
            .chain(&r.successors)
            .filter_map(|&t| known.get(t).copied().flatten())
            .reduce(f64::max);
    }
    let mut defaulted = 0;
    for r in raw.iter_mut().filter(|r| r.speed_limit.is_none()) {
        r.speed_limit = Some(DEFAULT_SPEED_LIMIT);
        defaulted += 1;
    }
    defaulted
}

/// A stop-line polygon `depth` metres deep, across a lane and ending at its start.
pub(crate) fn stop_line_outline(lane: &Lane, depth: f64) -> Vec<[f64; 2]> {
    let start = lane.centerline.pose_at(0.0);
    let width = match (lane.left_boundary.points().first(), lane.right_boundary.points().first()) {
        (Some(l), Some(r)) => crate::geometry::distance(*l, *r),
        _ => DEFAULT_LANE_WIDTH,
    };
    let hw = 0.5 * if width.is_finite() && width > 0.5 { width } else { DEFAULT_LANE_WIDTH };
    [[0.0, hw], [0.0, -hw], [-depth, -hw], [-depth, hw]].iter().map(|&p| start.point_to_global(p)).collect()
}

/// The lane an expert pose is driving in: among lanes containing the point, the one with the
/// smallest heading error, if that error is under 90°.
fn lane_of_pose(map: &Map, p: [f64; 2], heading: f64) -> Option<LaneId> {
    map.lanes_containing(p)
        .into_iter()
        .map(|id| {
            let c = &map.lanes[id].centerline;
            (id, wrap_angle(c.heading_at(c.project(p).s) - heading).abs())
        })
        .filter(|&(_, err)| err < std::f64::consts::FRAC_PI_2)
        .min_by(|a, b| a.1.total_cmp(&b.1))
        .map(|(id, _)| id)
}

/// Shortest roadblock path `from → … → to` through successors, at most `depth` hops, without
/// the end points.
fn roadblock_bridge(map: &Map, from: RoadblockId, to: RoadblockId, depth: usize) -> Option<Vec<RoadblockId>> {
    let mut parent: HashMap<RoadblockId, RoadblockId> = HashMap::new();
    let mut queue = VecDeque::from([(from, 0usize)]);
    parent.insert(from, from);
    while let Some((r, d)) = queue.pop_front() {
        if r == to {
            let mut path = vec![];
            let mut cur = parent[&to];
            while cur != from {
                path.push(cur);
                cur = parent[&cur];
            }
            path.reverse();
            return Some(path);
        }
        if d == depth {
            continue;
        }
        for &s in &map.roadblocks[r].successors {
            if let std::collections::hash_map::Entry::Vacant(e) = parent.entry(s) {
                e.insert(r);
                queue.push_back((s, d + 1));
            }
        }
    }
    None
}

/// The mission route: roadblocks of the lanes the expert drives in from `from_step` on.
///
/// The map must be indexed. Revisits are cut (a loop back to an earlier roadblock keeps the
/// first visit), gaps are bridged through the roadblock graph where a short path exists, and
/// the route is extended past the end so planners see road ahead of the expert's last pose.
pub(crate) fn derive_route(
    map: &Map,
    ego: &[EgoState],
    vehicle: &VehicleParameters,
    from_step: usize,
    notes: &mut Vec<String>,
) -> Vec<RoadblockId> {
    let _span = tracing::info_span!("derive_route", steps = ego.len()).entered();
    let mut visited: Vec<(RoadblockId, LaneId)> = Vec::new();
    let mut off_lane = 0usize;
    for e in ego.iter().skip(from_step) {
        let c = e.center(vehicle);
        match lane_of_pose(map, c.point(), c.heading) {
            Some(l) => {
                let rb = map.lanes[l].roadblock;
                if let Some(pos) = visited.iter().position(|&(r, _)| r == rb) {
                    if pos + 1 != visited.len() {
                        visited.truncate(pos + 1);
                    }
                    visited[pos].1 = l;
                } else {
                    visited.push((rb, l));
                }
            }
            None => off_lane += 1,
        }
    }
    if off_lane > 0 {
        notes.push(format!("route: {off_lane} expert poses lie in no lane of matching direction and were skipped"));
    }
    let mut route: Vec<RoadblockId> = Vec::new();
    let mut gaps = 0;
    for (i, &(rb, _)) in visited.iter().enumerate() {
        if i > 0 {
            let prev = visited[i - 1].0;
            if !map.roadblocks[prev].successors.contains(&rb) {
                match roadblock_bridge(map, prev, rb, ROUTE_GAP_SEARCH_DEPTH) {
                    Some(bridge) => {
                        for r in bridge {
                            if !route.contains(&r) {
                                route.push(r);
                            }
                        }
                    }
                    None => gaps += 1,
                }
            }
        }
        if !route.contains(&rb) {
            route.push(rb);
        }
    }
    if gaps > 0 {
        notes.push(format!("route: {gaps} consecutive roadblocks of the expert's path are not connected in the map"));
    }
    // Extend past the end along the first successor of the last lane driven in.
    if let Some(&(_, mut lane)) = visited.last() {
        let mut added = 0;
        while added < ROUTE_EXTENSION_ROADBLOCKS {
            let Some(&next) = map.lanes[lane].successors.first() else { break };
            let rb = map.lanes[next].roadblock;
            if route.contains(&rb) {
                break;
            }
            route.push(rb);
            lane = next;
            added += 1;
        }
        if added > 0 {
            notes.push(format!("route extended by {added} roadblock(s) past the end of the expert's path"));
        }
    }
    route
}

/// Final assembly shared by the importers: route, timing notes, validation.
pub(crate) fn finish_scenario(path: &Path, mut sc: Scenario) -> Result<Scenario, ImportError> {
    sc.map.validate().map_err(|e| ImportError::Inconsistent { path: path.to_path_buf(), reason: e.to_string() })?;
    let mut notes = Vec::new();
    let vehicle = sc.vehicle_or(&VehicleParameters::PACIFICA);
    sc.route_roadblocks = derive_route(&sc.map, &sc.ego, &vehicle, sc.t0_index, &mut notes);
    if sc.route_roadblocks.is_empty() {
        let travelled: f64 = sc.ego.windows(2).map(|w| w[0].rear_axle.distance_to(&w[1].rear_axle)).sum();
        return Err(ImportError::invalid(
            path,
            format!(
                "the expert's logged path ({travelled:.1} m travelled) lies on no lane of matching direction: no \
                 route can be derived"
            ),
        ));
    }
    sc.notes.extend(notes);
    sc.validate().map_err(|reason| ImportError::Inconsistent { path: path.to_path_buf(), reason })?;
    Ok(sc)
}

#[cfg(test)]
pub(crate) mod test_support {
    //! Helpers for the importers' tests: sample paths and the bad-input harness.

    use super::*;

    /// A sample under the data root, or `None` (after printing a skip message) if it is missing.
    pub fn sample(rel: &str) -> Option<PathBuf> {
        let p = data_root().join(rel);
        if p.exists() {
            Some(p)
        } else {
            eprintln!("skipping: sample {} not found (set ASYNCDRIVER_DATA)", p.display());
            None
        }
    }

    /// A fresh, empty temporary directory for one test.
    pub fn temp_dir(tag: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("asyncdriver-import-{tag}-{}", std::process::id()));
        // A leftover from an earlier run with the same pid is removed first.
        let _ = std::fs::remove_dir_all(&d);
        std::fs::create_dir_all(&d).expect("temp dir is writable");
        d
    }

    /// Deterministic xorshift64* generator for bit-flip positions (fixed seed per test).
    pub struct XorShift(pub u64);

    impl XorShift {
        pub fn next(&mut self) -> u64 {
            self.0 ^= self.0 >> 12;
            self.0 ^= self.0 << 25;
            self.0 ^= self.0 >> 27;
            self.0.wrapping_mul(0x2545_F491_4F6C_DD1D)
        }
    }

    /// Truncated copies (several cut points) and bit-flipped copies (several positions) of
    /// `original`, each written to `target` and handed to `import`; a panic fails the test with
    /// the variant's description. Returns how many variants were rejected with an error.
    pub fn corrupt_and_import(
        original: &Path,
        target: &Path,
        seed: u64,
        import: impl Fn(&Path) -> Result<Vec<Scenario>, ImportError>,
    ) -> usize {
        let bytes = std::fs::read(original).expect("sample is readable");
        let n = bytes.len();
        let mut variants: Vec<(String, Vec<u8>)> = Vec::new();
        for frac in [0.0, 0.01, 0.1, 0.35, 0.5, 0.77, 0.99] {
            let cut = ((n as f64) * frac) as usize;
            variants.push((format!("truncated to {cut} of {n} bytes"), bytes[..cut].to_vec()));
        }
        variants.push((format!("truncated to {} of {n} bytes", n - 1), bytes[..n - 1].to_vec()));
        let mut rng = XorShift(seed);
        for _ in 0..12 {
            let pos = (rng.next() % n as u64) as usize;
            let bit = (rng.next() % 8) as u8;
            let mut b = bytes.clone();
            b[pos] ^= 1 << bit;
            variants.push((format!("bit {bit} of byte {pos} flipped"), b));
        }
        let mut rejected = 0;
        for (what, data) in variants {
            std::fs::write(target, &data).expect("temp file is writable");
            let result = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| import(target)));
            match result {
                Ok(Ok(_)) => {}
                Ok(Err(e)) => {
                    let msg = e.to_string();
                    let dir = target.parent().unwrap_or(target).display().to_string();
                    assert!(
                        msg.contains(&dir),
                        "error for {} ({what}) does not name the file: {msg}",
                        original.display()
                    );
                    rejected += 1;
                }
                Err(_) => panic!("importing {} with {what} panicked", original.display()),
            }
        }
        rejected
    }

    /// [`corrupt_and_import`] on a gzip-compressed sample and then on its inflated content
    /// (written as `plain.<ext>`), so that the format's own parser sees the corruptions that the
    /// gzip layer would otherwise catch first. Returns `(gzip rejections, plain rejections)`.
    pub fn corrupt_compressed_and_plain(
        original: &Path,
        tag: &str,
        ext: &str,
        seed: u64,
        import: impl Fn(&Path) -> Result<Vec<Scenario>, ImportError>,
    ) -> (usize, usize) {
        let dir = temp_dir(tag);
        let compressed = corrupt_and_import(original, &dir.join(format!("corrupt.{ext}.gz")), seed, &import);
        let plain = dir.join(format!("plain.{ext}"));
        std::fs::write(&plain, read_file(original).expect("sample inflates")).expect("temp file is writable");
        let inflated = corrupt_and_import(&plain, &dir.join(format!("corrupt.{ext}")), seed ^ 1, &import);
        let _ = std::fs::remove_dir_all(dir);
        (compressed, inflated)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn straight(y: f64, x0: f64, x1: f64) -> Vec<[f64; 2]> {
        (0..=10).map(|k| [x0 + (x1 - x0) * k as f64 / 10.0, y]).collect()
    }

    #[test]
    fn finite_differences_and_ego_frame() {
        let d = derivative(&[0.0, 1.0, 4.0, 9.0], 1.0);
        assert_eq!(d, vec![1.0, 2.0, 4.0, 5.0]);
        assert_eq!(smooth(&[0.0, 3.0, 0.0, 3.0], 1), vec![1.5, 1.0, 2.0, 1.5]);
        // A car driving north at 10 m/s: body-frame velocity is forward, time stamps follow dt.
        let rear: Vec<Pose> = (0..5).map(|i| Pose::new(0.0, i as f64, std::f64::consts::FRAC_PI_2)).collect();
        let ego = ego_states(&rear, None, 0.1);
        assert!((ego[2].velocity[0] - 10.0).abs() < 1e-9 && ego[2].velocity[1].abs() < 1e-9);
        assert!((ego[4].time_s - 0.4).abs() < 1e-12);
        assert!(ego.iter().all(|e| e.acceleration[0].abs() < 1e-9 && e.steering_angle == 0.0));
        // Rear axle from a centre: 1.461 m behind along the heading, same velocity when not turning.
        let centers = [Pose::new(5.0, 0.0, 0.0), Pose::new(6.0, 0.0, 0.0)];
        let (r, v) =
            rear_axle_from_center(&centers, Some(&[[10.0, 0.0], [10.0, 0.0]]), 0.1, &VehicleParameters::PACIFICA);
        assert!((r[0].x - (5.0 - 1.461)).abs() < 1e-9);
        assert_eq!(v.unwrap()[1], [10.0, 0.0]);
    }

    #[test]
    fn fill_nearest_prefers_closest_observation() {
        assert_eq!(fill_nearest(&[None, Some(1), None, None, None, Some(5), None]), Some(vec![1, 1, 1, 1, 5, 5, 5]));
        assert_eq!(fill_nearest::<u8>(&[None, None]), None);
    }

    #[test]
    fn midline_and_hull() {
        let m = midline(&[[0.0, 2.0], [10.0, 2.0]], &[[0.0, 0.0], [5.0, 0.0], [10.0, 0.0]], 3);
        assert_eq!(m, vec![[0.0, 1.0], [5.0, 1.0], [10.0, 1.0]]);
        let h = convex_hull(&[[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0], [0.5, 0.5]]);
        assert_eq!(h.len(), 4);
        assert!(!h.contains(&[0.5, 0.5]));
    }

    #[test]
    fn lane_graph_roadblocks_route() {
        // Two parallel lanes (0 left of 1) → a connector (2) → a single lane (3); lane 4 is
        // degenerate and must be dropped with its references.
        let mut raw = vec![
            RawLane { name: "a".into(), centerline: straight(3.7, 0.0, 50.0), ..Default::default() },
            RawLane { name: "b".into(), centerline: straight(0.0, 0.0, 50.0), ..Default::default() },
            RawLane { name: "c".into(), centerline: straight(0.0, 50.0, 60.0), connector: true, ..Default::default() },
            RawLane { name: "d".into(), centerline: straight(0.0, 60.0, 120.0), ..Default::default() },
            RawLane { name: "e".into(), centerline: vec![[1.0, 1.0]], ..Default::default() },
        ];
        raw[1].left_neighbor = Some(0);
        raw[0].right_neighbor = Some(1);
        raw[1].successors = vec![2, 4];
        raw[3].predecessors = vec![2];
        let g = build_lane_graph(raw);
        assert_eq!(g.dropped, vec!["e".to_string()]);
        assert_eq!(g.lane_of_raw[4], None);
        assert_eq!(g.offset_boundaries, 8);
        let mut map = g.map;
        map.validate().unwrap();
        assert_eq!(map.roadblocks.len(), 3);
        assert_eq!(map.roadblocks[0].lanes, vec![0, 1], "ordered left to right");
        assert_eq!(map.lanes[2].predecessors, vec![1]);
        assert_eq!(map.lanes[2].successors, vec![3], "symmetric links");
        assert_eq!(map.intersections.len(), 1);
        assert_eq!(map.roadblocks[map.lanes[2].roadblock].intersection, Some(0));
        // An expert driving along y = 0 through all three roadblocks, skipping the connector's
        // samples: the route bridges the gap through the connector.
        let rear: Vec<Pose> = [5.0, 20.0, 45.0, 70.0, 90.0].iter().map(|&x| Pose::new(x, 0.0, 0.0)).collect();
        let ego = ego_states(&rear, None, 0.1);
        let mut notes = vec![];
        let route = derive_route(&map, &ego, &VehicleParameters::PACIFICA, 0, &mut notes);
        assert_eq!(route, vec![map.lanes[1].roadblock, map.lanes[2].roadblock, map.lanes[3].roadblock]);
    }

    #[test]
    fn imported_scenario_round_trips_through_files() {
        let Some(path) = test_support::sample("commonroad/USA_Peach-4_8_T-1.xml") else { return };
        let sc = import_commonroad(&path).unwrap().remove(0);
        let dir = test_support::temp_dir("roundtrip");
        for ext in ["json", "bin"] {
            let file = dir.join(format!("{}.{ext}", sc.name));
            sc.write(&file).unwrap();
            let back = Scenario::read(&file).unwrap();
            // JSON may round the last digit of a float; bincode is exact.
            let tol = if ext == "json" { 1e-9 } else { 0.0 };
            assert_eq!(back.ego.len(), sc.ego.len());
            for (a, b) in back.ego.iter().zip(&sc.ego) {
                assert!(a.rear_axle.distance_to(&b.rear_axle) <= tol && (a.velocity[0] - b.velocity[0]).abs() <= tol);
            }
            assert_eq!(back.agents.len(), sc.agents.len());
            assert_eq!(back.traffic_lights, sc.traffic_lights);
            assert_eq!(back.route_roadblocks, sc.route_roadblocks);
            assert_eq!(back.map.lanes.len(), sc.map.lanes.len());
            assert_eq!(back.notes, sc.notes);
        }
        let _ = std::fs::remove_dir_all(dir);
    }

    #[test]
    fn timing_rules() {
        let p = Path::new("x");
        assert_eq!(choose_timing(p, 91, 10).unwrap(), (10, 80));
        assert_eq!(choose_timing(p, 32, HISTORY_STEPS).unwrap(), (15, 16));
        assert!(choose_timing(p, 2, 10).is_err());
    }
}
