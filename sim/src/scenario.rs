//! Scenarios and their file format.
//!
//! A scenario is a recorded (or generated) log: the map, the expert ego trajectory, every
//! agent's track and every signalised connector's light state, sampled at `dt` (0.1 s). Log step
//! `t0_index` is the simulation's iteration 0; the steps before it fill the planner's 2 s history
//! buffer, and the log continues past the last iteration so that the expert's 8 s future exists
//! at every iteration.
//!
//! # File format (version [`FORMAT_VERSION`])
//! The [`Scenario`] struct serialised with serde: `.json` files are human-readable JSON,
//! `.bin` files are bincode 2 (`config::standard()`) of the same struct. Every file starts with
//! `format_version`; readers refuse other versions. Coordinates are metres in a local planar
//! frame (x east, y north), headings radians CCW, times seconds, speeds m/s. See the README
//! section "Scenario files" for the field list.

use crate::command::ScenarioCommand;
use crate::map::{LaneId, Map, MapError, RoadblockId};
use crate::state::{AgentKind, AgentState, EgoState, SignalState, TrackedObject, VehicleParameters};
use serde::{Deserialize, Serialize};
use std::fmt;
use std::path::{Path, PathBuf};

/// Version written. Version 2 added [`Scenario::commands`], version 3 [`Scenario::ego_vehicle`];
/// older JSON files are still read, older `.bin` files are not (bincode has no defaults:
/// regenerate them).
pub const FORMAT_VERSION: u32 = 3;
/// Oldest JSON version read.
pub const OLDEST_JSON_VERSION: u32 = 1;

/// The 14 nuPlan challenge scenario types, with the ids AsyncDriver's evaluation uses, and the
/// long-tail families ([`ScenarioType::LONG_TAIL`], ids 14 and up) in the spirit of interPlan:
/// situations that nuPlan's types rarely contain and that a lane-following planner cannot solve.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ScenarioType {
    /// The ego starts a left turn through an intersection.
    StartingLeftTurn = 0,
    /// The ego starts a right turn through an intersection.
    StartingRightTurn = 1,
    /// The ego starts straight through a signalised intersection.
    StartingStraightTrafficLightIntersectionTraversal = 2,
    /// The ego brakes (harder than 0.6 m/s²) to a near stop (below 0.3 m/s) with a vehicle less
    /// than 6 m ahead.
    StoppingWithLead = 3,
    /// 1.5 < |lateral acceleration| < 3 m/s² with a high yaw rate on a curve, not in a turn.
    HighLateralAcceleration = 4,
    /// Speed above 9 m/s with low acceleration.
    HighMagnitudeSpeed = 5,
    /// 0.3 < speed < 1.2 m/s with low acceleration, without stopping.
    LowMagnitudeSpeed = 6,
    /// The ego drives through a pickup/drop-off area without stopping.
    TraversingPickupDropoff = 7,
    /// The ego waits for a nearby pedestrian to cross a crosswalk.
    WaitingForPedestrianToCross = 8,
    /// A long vehicle (8 m or more) leads 3–10 m ahead in the ego's lane.
    BehindLongVehicle = 9,
    /// The ego is stationary with more than six vehicles within 8 m.
    StationaryInTraffic = 10,
    /// The ego moves faster than 6 m/s with more than six moving vehicles within 8 m.
    NearMultipleVehicles = 11,
    /// The ego starts a lane change to an adjacent lane.
    ChangingLane = 12,
    /// The ego keeps its lane behind a vehicle moving faster than 3.5 m/s less than 7.5 m ahead.
    FollowingLaneWithLead = 13,
    /// Cones close the ego's lane ahead: change lanes into a gap in the neighbouring lane.
    LaneClosure = 14,
    /// Barriers and signs along a construction site occupy the ego's lane for a long stretch.
    ConstructionZone = 15,
    /// Two damaged vehicles and cones block the ego's lane.
    AccidentSite = 16,
    /// A broken-down vehicle stands in the ego's lane of a two-lane road: pass it over the
    /// centre line when oncoming traffic leaves room.
    OvertakeBrokenDownVehicle = 17,
    /// A pedestrian steps out from behind a parked vehicle, away from any crosswalk.
    JaywalkerBehindParkedVehicle = 18,
    /// A left turn on a shared green across dense oncoming traffic: wait for a gap.
    UnprotectedLeftDenseTraffic = 19,
}

impl ScenarioType {
    /// nuPlan's 14 challenge types, in id order (`ALL[id]` has that id).
    pub const ALL: [ScenarioType; 14] = [
        ScenarioType::StartingLeftTurn,
        ScenarioType::StartingRightTurn,
        ScenarioType::StartingStraightTrafficLightIntersectionTraversal,
        ScenarioType::StoppingWithLead,
        ScenarioType::HighLateralAcceleration,
        ScenarioType::HighMagnitudeSpeed,
        ScenarioType::LowMagnitudeSpeed,
        ScenarioType::TraversingPickupDropoff,
        ScenarioType::WaitingForPedestrianToCross,
        ScenarioType::BehindLongVehicle,
        ScenarioType::StationaryInTraffic,
        ScenarioType::NearMultipleVehicles,
        ScenarioType::ChangingLane,
        ScenarioType::FollowingLaneWithLead,
    ];

    /// The long-tail families, in id order.
    pub const LONG_TAIL: [ScenarioType; 6] = [
        ScenarioType::LaneClosure,
        ScenarioType::ConstructionZone,
        ScenarioType::AccidentSite,
        ScenarioType::OvertakeBrokenDownVehicle,
        ScenarioType::JaywalkerBehindParkedVehicle,
        ScenarioType::UnprotectedLeftDenseTraffic,
    ];

    /// Numeric id: 0–13 for nuPlan's types in AsyncDriver's order, 14 and up for the long-tail
    /// families.
    pub fn id(self) -> usize {
        self as usize
    }

    /// The type with this [`ScenarioType::id`]; `None` for an unknown id.
    pub fn from_id(id: usize) -> Option<Self> {
        Self::ALL.get(id).or_else(|| Self::LONG_TAIL.get(id.checked_sub(Self::ALL.len())?)).copied()
    }

    /// Every type: the 14 nuPlan types, then the long-tail families.
    pub fn every() -> impl Iterator<Item = ScenarioType> {
        Self::ALL.into_iter().chain(Self::LONG_TAIL)
    }

    /// Whether this is a long-tail family rather than one of nuPlan's 14 types.
    pub fn is_long_tail(self) -> bool {
        self.id() >= Self::ALL.len()
    }

    /// nuPlan's name for the type.
    pub fn name(self) -> &'static str {
        match self {
            ScenarioType::StartingLeftTurn => "starting_left_turn",
            ScenarioType::StartingRightTurn => "starting_right_turn",
            ScenarioType::StartingStraightTrafficLightIntersectionTraversal => {
                "starting_straight_traffic_light_intersection_traversal"
            }
            ScenarioType::StoppingWithLead => "stopping_with_lead",
            ScenarioType::HighLateralAcceleration => "high_lateral_acceleration",
            ScenarioType::HighMagnitudeSpeed => "high_magnitude_speed",
            ScenarioType::LowMagnitudeSpeed => "low_magnitude_speed",
            ScenarioType::TraversingPickupDropoff => "traversing_pickup_dropoff",
            ScenarioType::WaitingForPedestrianToCross => "waiting_for_pedestrian_to_cross",
            ScenarioType::BehindLongVehicle => "behind_long_vehicle",
            ScenarioType::StationaryInTraffic => "stationary_in_traffic",
            ScenarioType::NearMultipleVehicles => "near_multiple_vehicles",
            ScenarioType::ChangingLane => "changing_lane",
            ScenarioType::FollowingLaneWithLead => "following_lane_with_lead",
            ScenarioType::LaneClosure => "lane_closure",
            ScenarioType::ConstructionZone => "construction_zone",
            ScenarioType::AccidentSite => "accident_site",
            ScenarioType::OvertakeBrokenDownVehicle => "overtake_broken_down_vehicle",
            ScenarioType::JaywalkerBehindParkedVehicle => "jaywalker_behind_parked_vehicle",
            ScenarioType::UnprotectedLeftDenseTraffic => "unprotected_left_dense_traffic",
        }
    }

    /// The type with this [`ScenarioType::name`]; `None` for an unknown name.
    pub fn from_name(name: &str) -> Option<Self> {
        Self::every().find(|t| t.name() == name)
    }
}

impl fmt::Display for ScenarioType {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// Where a scenario came from; importers also list what the source could not provide.
///
/// Externally tagged (`{"waymo": {"file": ...}}`): an internally tagged enum needs
/// `deserialize_any`, which bincode does not support, so `.bin` files could not be read back.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ScenarioSource {
    /// Built by the procedural generator ([`crate::scenarios`]).
    Generated {
        /// Generator seed that reproduces the scenario.
        seed: u64,
    },
    /// Imported from a Waymo Open Motion Dataset record.
    Waymo {
        /// Source file.
        file: String,
    },
    /// Imported from an Argoverse 2 motion-forecasting scenario or sensor-dataset log.
    Argoverse2 {
        /// Source file.
        file: String,
    },
    /// Imported from a CommonRoad scenario.
    CommonRoad {
        /// Source file.
        file: String,
    },
    /// Anything else (hand-built scenarios, tests).
    Other {
        /// Free-form origin.
        description: String,
    },
    // Appended after `Other` so that bincode's variant indices of older files stay valid.
    /// A Waymo Open Motion scene in the GPUDrive / Nocturne JSON layout.
    GpuDrive {
        /// Source file.
        file: String,
    },
    /// A ScenarioNet / MetaDrive scenario description; `dataset` as its metadata names it.
    ScenarioNet {
        /// Source file.
        file: String,
        /// Dataset name from the scenario's metadata.
        dataset: String,
    },
}

/// One agent's recorded track.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AgentTrack {
    /// Track id, stable over the scenario (becomes [`TrackedObject::id`]).
    pub id: u32,
    /// Object class.
    pub kind: AgentKind,
    /// Box extent along the heading (m), constant over the track.
    pub length: f64,
    /// Box extent across the heading (m), constant over the track.
    pub width: f64,
    /// State per log step (`None` where the agent is not observed); same length as the log.
    pub states: Vec<Option<AgentState>>,
}

impl AgentTrack {
    /// The object as observed at log step `step`; `None` where it is not observed or past the log.
    pub fn object_at(&self, step: usize) -> Option<TrackedObject> {
        self.states.get(step).copied().flatten().map(|state| TrackedObject {
            id: self.id,
            kind: self.kind,
            state,
            length: self.length,
            width: self.width,
        })
    }
}

/// The light state of one signalised lane connector, per log step.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrafficLightTrack {
    /// The signalised lane connector.
    pub lane: LaneId,
    /// State per log step; same length as the log.
    pub states: Vec<SignalState>,
}

/// One scenario: map, expert ego log, agent tracks and light states on a common log clock, plus
/// the mission route. See the module docs for the timing and the file format.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Scenario {
    /// File format version; [`FORMAT_VERSION`] once read (older JSON files are upgraded).
    pub format_version: u32,
    /// Unique, file-name-safe name.
    pub name: String,
    /// Where the scenario came from.
    pub source: ScenarioSource,
    /// The scenario type it was generated or tagged as; `None` when untagged.
    pub scenario_type: Option<ScenarioType>,
    /// Log sample period (s).
    pub dt: f64,
    /// Log step of simulation iteration 0.
    pub t0_index: usize,
    /// Simulation iterations (150 for nuPlan's 15 s scenarios; fewer for short real logs).
    pub num_iterations: usize,
    /// The map; indexed by [`Scenario::validate`].
    pub map: Map,
    /// Expert ego states per log step.
    pub ego: Vec<EgoState>,
    /// Every agent's and static object's track.
    pub agents: Vec<AgentTrack>,
    /// Light state of each signalised connector that has a record.
    pub traffic_lights: Vec<TrafficLightTrack>,
    /// Roadblocks of the mission route, in order.
    pub route_roadblocks: Vec<RoadblockId>,
    /// Notes on derived or missing content (importers flag defaults here).
    #[serde(default)]
    pub notes: Vec<String>,
    /// Operator commands issued during the scenario, in issue order (version 2; empty for an
    /// uninstructed scenario). The expert log is the instructed expert's drive.
    #[serde(default)]
    pub commands: Vec<ScenarioCommand>,
    /// The expert's own vehicle where the recording gives its box (version 3); `None`: the
    /// simulation's vehicle (nuPlan's Pacifica). A recorded expert replayed in a box larger
    /// than its own overlaps neighbours and kerbs it never touched.
    #[serde(default)]
    pub ego_vehicle: Option<VehicleParameters>,
}

/// A scenario file that could not be read.
#[derive(Debug, thiserror::Error)]
pub enum ScenarioReadError {
    /// The file could not be read.
    #[error("{path}: {source}")]
    Io {
        /// The scenario file.
        path: PathBuf,
        /// The underlying error.
        source: std::io::Error,
    },
    /// JSON that does not parse as a scenario.
    #[error("{path}: not a scenario JSON file: {source}")]
    Json {
        /// The scenario file.
        path: PathBuf,
        /// The underlying error.
        source: serde_json::Error,
    },
    /// Bincode that does not decode as a scenario of this version.
    #[error("{path}: not a scenario bincode file: {source}")]
    Bincode {
        /// The scenario file.
        path: PathBuf,
        /// The underlying error.
        source: bincode::error::DecodeError,
    },
    /// Neither `.json` nor `.bin`.
    #[error("{path}: unknown extension (expected .json or .bin)")]
    Extension {
        /// The scenario file.
        path: PathBuf,
    },
    /// A format version this build cannot read.
    #[error("{path}: format version {found} is not supported (expected {FORMAT_VERSION})")]
    Version {
        /// The scenario file.
        path: PathBuf,
        /// The version the file declares.
        found: u32,
    },
    /// The map is inconsistent (not produced by [`Scenario::read`], which reports map errors as
    /// `Invalid`).
    #[error("{path}: invalid map: {source}")]
    Map {
        /// The scenario file.
        path: PathBuf,
        /// The underlying error.
        source: MapError,
    },
    /// The content is inconsistent ([`Scenario::validate`] failed).
    #[error("{path}: invalid scenario: {reason}")]
    Invalid {
        /// The scenario file.
        path: PathBuf,
        /// What is inconsistent.
        reason: String,
    },
}

/// A scenario file that could not be written.
#[derive(Debug, thiserror::Error)]
pub enum ScenarioWriteError {
    /// The file could not be written.
    #[error("{path}: {source}")]
    Io {
        /// The scenario file.
        path: PathBuf,
        /// The underlying error.
        source: std::io::Error,
    },
    /// JSON serialisation failed.
    #[error("{path}: {source}")]
    Json {
        /// The scenario file.
        path: PathBuf,
        /// The underlying error.
        source: serde_json::Error,
    },
    /// Bincode encoding failed.
    #[error("{path}: {source}")]
    Bincode {
        /// The scenario file.
        path: PathBuf,
        /// The underlying error.
        source: bincode::error::EncodeError,
    },
    /// Neither `.json` nor `.bin`.
    #[error("{path}: unknown extension (expected .json or .bin)")]
    Extension {
        /// The scenario file.
        path: PathBuf,
    },
}

impl Scenario {
    /// Whether the scenario is a recording (imported), not generated or hand-built.
    pub fn is_recorded(&self) -> bool {
        !matches!(self.source, ScenarioSource::Generated { .. } | ScenarioSource::Other { .. })
    }

    /// The ego's vehicle in this scenario: its recorded one, else `default`.
    pub fn vehicle_or(&self, default: &VehicleParameters) -> VehicleParameters {
        self.ego_vehicle.unwrap_or(*default)
    }

    /// Number of log steps.
    pub fn log_len(&self) -> usize {
        self.ego.len()
    }

    /// Log step of a simulation iteration.
    pub fn log_step(&self, iteration: usize) -> usize {
        self.t0_index + iteration
    }

    /// Log time of a simulation iteration (s): its log step × `dt`.
    pub fn time_of_iteration(&self, iteration: usize) -> f64 {
        self.log_step(iteration) as f64 * self.dt
    }

    /// Objects observed at a log step.
    pub fn objects_at(&self, step: usize) -> Vec<TrackedObject> {
        self.agents.iter().filter_map(|a| a.object_at(step)).collect()
    }

    /// Light states at a log step (connectors without a record are not listed).
    pub fn lights_at(&self, step: usize) -> Vec<(LaneId, SignalState)> {
        self.traffic_lights.iter().map(|t| (t.lane, t.states.get(step).copied().unwrap_or_default())).collect()
    }

    /// Checks internal consistency and builds the map index.
    pub fn validate(&mut self) -> Result<(), String> {
        if self.format_version != FORMAT_VERSION {
            return Err(format!("format version {} != {FORMAT_VERSION}", self.format_version));
        }
        if !(self.dt > 0.0 && self.dt.is_finite()) {
            return Err(format!("dt {} is not a positive number", self.dt));
        }
        let n = self.ego.len();
        if self.num_iterations == 0 || self.t0_index + self.num_iterations > n {
            return Err(format!(
                "log has {n} steps but t0_index {} + num_iterations {} exceeds it",
                self.t0_index, self.num_iterations
            ));
        }
        for (i, e) in self.ego.iter().enumerate() {
            let vals = [e.time_s, e.rear_axle.x, e.rear_axle.y, e.rear_axle.heading, e.velocity[0], e.velocity[1]];
            if vals.iter().any(|v| !v.is_finite()) {
                return Err(format!("ego state at step {i} has a non-finite value"));
            }
        }
        for a in &self.agents {
            if a.states.len() != n {
                return Err(format!("agent {} has {} states, log has {n}", a.id, a.states.len()));
            }
            if !(a.length > 0.0 && a.width > 0.0 && a.length.is_finite() && a.width.is_finite()) {
                return Err(format!("agent {} has a non-positive size", a.id));
            }
            for (i, s) in a.states.iter().enumerate() {
                if let Some(s) = s {
                    let vals = [s.center.x, s.center.y, s.center.heading, s.velocity[0], s.velocity[1]];
                    if vals.iter().any(|v| !v.is_finite()) {
                        return Err(format!("agent {} has a non-finite state at step {i}", a.id));
                    }
                }
            }
        }
        for t in &self.traffic_lights {
            if t.lane >= self.map.lanes.len() {
                return Err(format!("traffic light refers to missing lane {}", t.lane));
            }
            if t.states.len() != n {
                return Err(format!("traffic light of lane {} has {} states, log has {n}", t.lane, t.states.len()));
            }
        }
        let mut last_t = f64::NEG_INFINITY;
        for c in &self.commands {
            c.validate()?;
            if c.t_cmd < last_t {
                return Err(format!("command {} at {} s comes before the previous one at {last_t} s", c.kind, c.t_cmd));
            }
            last_t = c.t_cmd;
        }
        for &r in &self.route_roadblocks {
            if r >= self.map.roadblocks.len() {
                return Err(format!("route refers to missing roadblock {r}"));
            }
        }
        self.map.validate().map_err(|e| e.to_string())
    }

    /// Reads a `.json` or `.bin` scenario file and validates it.
    pub fn read(path: &Path) -> Result<Scenario, ScenarioReadError> {
        let p = || path.to_path_buf();
        let bytes = std::fs::read(path).map_err(|source| ScenarioReadError::Io { path: p(), source })?;
        let mut sc: Scenario = match path.extension().and_then(|e| e.to_str()) {
            Some("json") => {
                // Check the version first so an old file gets a version error, not a field error.
                #[derive(Deserialize)]
                struct Header {
                    format_version: u32,
                }
                let h: Header =
                    serde_json::from_slice(&bytes).map_err(|source| ScenarioReadError::Json { path: p(), source })?;
                if !(OLDEST_JSON_VERSION..=FORMAT_VERSION).contains(&h.format_version) {
                    return Err(ScenarioReadError::Version { path: p(), found: h.format_version });
                }
                let mut sc: Scenario =
                    serde_json::from_slice(&bytes).map_err(|source| ScenarioReadError::Json { path: p(), source })?;
                sc.format_version = FORMAT_VERSION;
                sc
            }
            Some("bin") => {
                let (sc, _): (Scenario, usize) = bincode::serde::decode_from_slice(&bytes, bincode::config::standard())
                    .map_err(|source| ScenarioReadError::Bincode { path: p(), source })?;
                sc
            }
            _ => return Err(ScenarioReadError::Extension { path: p() }),
        };
        if sc.format_version != FORMAT_VERSION {
            return Err(ScenarioReadError::Version { path: p(), found: sc.format_version });
        }
        sc.validate().map_err(|reason| ScenarioReadError::Invalid { path: p(), reason })?;
        Ok(sc)
    }

    /// Writes the scenario as `.json` or `.bin` depending on the extension.
    pub fn write(&self, path: &Path) -> Result<(), ScenarioWriteError> {
        let p = || path.to_path_buf();
        let bytes = match path.extension().and_then(|e| e.to_str()) {
            Some("json") => {
                serde_json::to_vec(self).map_err(|source| ScenarioWriteError::Json { path: p(), source })?
            }
            Some("bin") => bincode::serde::encode_to_vec(self, bincode::config::standard())
                .map_err(|source| ScenarioWriteError::Bincode { path: p(), source })?,
            _ => return Err(ScenarioWriteError::Extension { path: p() }),
        };
        std::fs::write(path, bytes).map_err(|source| ScenarioWriteError::Io { path: p(), source })
    }
}
