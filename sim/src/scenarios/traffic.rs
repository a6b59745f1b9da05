//! The logged world: vehicles (the expert included) driving along lane paths, pedestrians on
//! sidewalks and crosswalks, cyclists on the shoulder, static objects, and the traffic-light
//! program. [`World::rollout`] integrates everything jointly at the log rate, so that
//! background vehicles react to the expert as much as the expert reacts to them.
//!
//! Every vehicle moves along a [`Path`] (a chain of lanes) at arc length `s` of its box centre,
//! plus a lateral offset from a [`LateralPlan`] (lane changes, shoulder riding). Leaders are
//! found through the lane graph: another vehicle is ahead when a lane it occupies is on (or, for
//! a vehicle changing lanes, parallel to) this vehicle's path.

use super::driver::{
    ExpertInputs, ExpertParams, IdmParams, LateralPlan, Leader, Nudge, expert_accel, idm_accel, integrate,
};
use super::roads::{smooth_heading, smooth_pose};
use crate::command::{ActiveCommands, ScenarioCommand, stopping_distance};
use crate::geometry::{OrientedBox, Polyline, Pose};
use crate::map::{LaneId, Map};
use crate::scenario::{AgentTrack, TrafficLightTrack};
use crate::state::{AgentKind, AgentState, EgoState, SignalState, VehicleParameters};

/// Lateral acceleration background drivers accept in curves (m/s²).
const AGENT_LAT_ACCEL: f64 = 2.5;
/// How far ahead drivers look for curvature and speed limits (m).
const PREVIEW: f64 = 60.0;
/// Spacing of curvature preview samples (m).
const PREVIEW_STEP: f64 = 3.0;
/// How far ahead a leader is searched (m).
const LEADER_RANGE: f64 = 150.0;
/// Deceleration up to which a driver stops for a yellow light (m/s²).
const YELLOW_STOP_DECEL: f64 = 2.5;
/// Beyond the comfortable stopping distance, room for the jerk-limited onset of braking (m).
const COMMAND_STOP_MARGIN: f64 = 2.0;
/// Prediction horizon and step for pedestrian conflicts (s).
const PED_HORIZON: f64 = 4.0;
/// Lateral reach (m) from a vehicle's lane within which a pedestrian on a zebra counts as
/// crossing towards it.
const ZEBRA_REACH: f64 = 10.0;
const PED_STEP: f64 = 0.5;
/// Lateral clearance to a pedestrian, beyond half the vehicle width, that makes a driver
/// yield: now and predicted (m).
const PED_MARGIN_NOW: f64 = 2.0;
const PED_MARGIN_PREDICTED: f64 = 1.2;
/// Lateral clearance to a jaywalker beyond the half widths within which a driver brakes for
/// them: now and predicted (m), and the gap kept to them when stopping (m).
const JAYWALK_MARGIN_NOW: f64 = 0.8;
const JAYWALK_MARGIN_PREDICTED: f64 = 0.4;
const JAYWALK_STOP_BACK: f64 = 2.0;
/// Distance before a crosswalk at which a yielding driver stops its front bumper (m).
const CROSSWALK_STOP_BACK: f64 = 1.0;
/// Fraction of an upcoming lane's speed limit the expert aims for when entering it.
const LIMIT_MARGIN: f64 = 0.97;
/// Offset beyond which a lane-changing vehicle occupies the neighbouring lane (m).
const OCCUPY_SIDE: f64 = 0.9;

/// A crosswalk crossed by a path.
#[derive(Debug, Clone)]
pub struct Crossing {
    /// Index of the crosswalk in `Map::crosswalks`.
    pub crosswalk: usize,
    /// Arc length on the path's `line` where it enters the crosswalk (m, sampled every 0.5 m).
    pub s_enter: f64,
    /// Arc length on the path's `line` where it leaves the crosswalk (m).
    pub s_exit: f64,
    /// Path pose at the middle of the crossing.
    pub frame: Pose,
}

/// A lane chain with its concatenated centreline and precomputed look-ups.
#[derive(Debug, Clone)]
pub struct Path {
    /// The lane chain, in driving order.
    pub lanes: Vec<LaneId>,
    /// Concatenated centrelines of `lanes` (global frame); arc length `s` is measured along it.
    pub line: Polyline,
    /// Arc length at which each lane starts on `line`.
    pub lane_start: Vec<f64>,
    /// Centreline length of each lane (m).
    pub lane_len: Vec<f64>,
    /// Speed limit of each lane (m/s); infinite for a lane without one.
    pub speed_limits: Vec<f64>,
    /// Whether each lane is a connector controlled by a traffic light.
    pub signalized: Vec<bool>,
    /// Crosswalks the path runs over, in order of arc length.
    pub crossings: Vec<Crossing>,
    /// |curvature| sampled every [`PREVIEW_STEP`] metres.
    curvature: Vec<f64>,
    /// Maximum of `curvature` over the next [`AGENT_CURVE_PREVIEW`] metres from each sample.
    curvature_ahead: Vec<f64>,
}

/// How far ahead background drivers look for curvature (m).
const AGENT_CURVE_PREVIEW: f64 = 30.0;

impl Path {
    /// Builds the path over the lane chain `lanes` of `map`, with its curvature samples and the
    /// crosswalks it crosses.
    pub fn new(map: &Map, lanes: Vec<LaneId>) -> Self {
        let mut line = Polyline::default();
        let mut lane_start = vec![];
        let mut lane_len = vec![];
        let mut acc = 0.0;
        for &l in &lanes {
            let c = &map.lanes[l].centerline;
            lane_start.push(acc);
            lane_len.push(c.length());
            acc += c.length();
            line = if line.is_empty() { c.clone() } else { line.extended(c) };
        }
        let speed_limits = lanes.iter().map(|&l| map.lanes[l].speed_limit.unwrap_or(f64::INFINITY)).collect();
        let signalized = lanes.iter().map(|&l| map.lanes[l].signalized).collect();
        let n = (line.length() / PREVIEW_STEP).ceil() as usize + 1;
        let curvature: Vec<f64> = (0..n).map(|i| smooth_heading(&line, i as f64 * PREVIEW_STEP).1.abs()).collect();
        let w = (AGENT_CURVE_PREVIEW / PREVIEW_STEP).ceil() as usize;
        let curvature_ahead =
            (0..n).map(|i| curvature[i..(i + w + 1).min(n)].iter().copied().fold(0.0, f64::max)).collect();
        let mut crossings = vec![];
        if !map.crosswalks.is_empty() {
            let step = 0.5;
            let m = (line.length() / step) as usize;
            let mut open: Option<(usize, f64)> = None;
            for i in 0..=m {
                let s = i as f64 * step;
                let inside = map.crosswalk_containing(line.point_at(s));
                match (open, inside) {
                    (None, Some(c)) => open = Some((c, s)),
                    (Some((c, s0)), x) if x != Some(c) => {
                        let mid = 0.5 * (s0 + s);
                        crossings.push(Crossing {
                            crosswalk: c,
                            s_enter: s0,
                            s_exit: s,
                            frame: smooth_pose(&line, mid),
                        });
                        open = x.map(|c2| (c2, s));
                    }
                    _ => {}
                }
            }
        }
        Self { lanes, line, lane_start, lane_len, speed_limits, signalized, crossings, curvature, curvature_ahead }
    }

    /// Length of the concatenated centreline (m).
    pub fn length(&self) -> f64 {
        self.line.length()
    }

    /// Index in `lanes` of the lane holding arc length `s`.
    pub fn lane_index(&self, s: f64) -> usize {
        self.lane_start.partition_point(|&v| v <= s).saturating_sub(1)
    }

    /// Maximum |curvature| over `[s0, s1]`.
    pub fn max_curvature(&self, s0: f64, s1: f64) -> f64 {
        let i0 = (s0.max(0.0) / PREVIEW_STEP).floor() as usize;
        let i1 = ((s1.max(0.0) / PREVIEW_STEP).ceil() as usize).min(self.curvature.len().saturating_sub(1));
        self.curvature.get(i0..=i1.max(i0)).map_or(0.0, |w| w.iter().copied().fold(0.0, f64::max))
    }

    /// Maximum |curvature| over the next `AGENT_CURVE_PREVIEW` metres from `s`.
    pub fn curvature_ahead(&self, s: f64) -> f64 {
        let i = (s.max(0.0) / PREVIEW_STEP) as usize;
        self.curvature_ahead.get(i.min(self.curvature_ahead.len().saturating_sub(1))).copied().unwrap_or(0.0)
    }

    /// Pose at arc length `s`, shifted laterally by `offset` (positive left).
    pub fn pose_at(&self, s: f64, offset: f64) -> Pose {
        let p = smooth_pose(&self.line, s);
        let q = p.point_to_global([0.0, offset]);
        Pose::new(q[0], q[1], p.heading)
    }
}

/// A change of path during the rollout: the instructed expert's turn (a path that shares the
/// lanes up to the junction and takes another connector) or lane change (the parallel lanes).
///
/// At log time `at` the vehicle is projected onto `path`; its lateral offset from the new path
/// then decays to zero over `duration` seconds (0 keeps the projected offset, for a turn whose
/// new path starts on the old one). `side_lanes` replace the vehicle's side lanes: the lanes it
/// leaves, indexed like the new path's lanes.
#[derive(Debug, Clone, PartialEq)]
pub struct PathSwitch {
    /// Log time of the switch (s, 0 at log step 0).
    pub at: f64,
    /// Index of the new path in [`World::paths`].
    pub path: usize,
    /// Time (s) over which the lateral offset to the new path decays to 0.
    pub duration: f64,
    /// Side lanes of the new path (for the lane-change occupancy and leader search).
    pub side_lanes: Vec<Option<LaneId>>,
}

/// How a vehicle chooses its acceleration.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Model {
    /// Background driver: IDM with curve-limited desired speed.
    Idm(IdmParams),
    /// The human-like expert driver ([`expert_accel`]).
    Expert(ExpertParams),
}

/// A stretch the driver takes at no more than `speed` (m/s): front-bumper arc lengths
/// `from..to` on the vehicle's first path (slowing to pass an obstacle).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SpeedZone {
    /// Front-bumper arc length where the zone starts (m).
    pub from: f64,
    /// Front-bumper arc length where the zone ends (m).
    pub to: f64,
    /// Speed cap inside the zone (m/s).
    pub speed: f64,
}

/// A scripted stop: the vehicle's front stops at path arc length `s` until time `until`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ScriptedStop {
    /// Front-bumper arc length of the stop point on the vehicle's path (m).
    pub s: f64,
    /// Log time (s) until which the stop holds.
    pub until: f64,
}

/// A vehicle of the logged world (vehicle 0 of a [`World`] is the expert): its box, its path and
/// start state, its driver model and the scripted behaviour on top of it.
#[derive(Debug, Clone)]
pub struct Vehicle {
    /// Track id (the expert's is not logged as a track).
    pub id: u32,
    /// Agent class of the track (`Vehicle` or `Bicycle`).
    pub kind: AgentKind,
    /// Box length (m).
    pub length: f64,
    /// Box width (m).
    pub width: f64,
    /// Index of the starting path in [`World::paths`].
    pub path: usize,
    /// Initial arc length of the box centre on the starting path (m).
    pub s0: f64,
    /// Initial speed (m/s).
    pub v0: f64,
    /// Longitudinal driver model.
    pub model: Model,
    /// Desired-speed changes: from time t (s), desired speed v (m/s).
    pub speed_schedule: Vec<(f64, f64)>,
    /// Scripted stops, each held until its time.
    pub stops: Vec<ScriptedStop>,
    /// Lateral offset plan from the start path (lane change, shoulder riding).
    pub lateral: LateralPlan,
    /// Lanes parallel to the path on the side the vehicle starts offset to (same indexing as
    /// the path's lanes), for a lane change.
    pub side_lanes: Vec<Option<LaneId>>,
    /// Whether the vehicle takes part in car following (shoulder cyclists do not).
    pub interacts: bool,
    /// Operator commands this vehicle obeys (the instructed expert, vehicle 0): a `stop` places a
    /// stop point a comfortable stopping distance ahead of where the command finds it and holds
    /// it until `resume` or its TTL; `set-speed` replaces the desired speed (the speed limit
    /// still caps it); turns and lane changes come as a [`PathSwitch`].
    pub commands: Vec<ScenarioCommand>,
    /// A path change at a given time (the instructed expert's manoeuvre).
    pub switch: Option<PathSwitch>,
    /// A swerve around an obstacle, on top of `lateral` (on the vehicle's first path).
    pub nudge: Option<Nudge>,
    /// Reaction time (s) after which the driver brakes for a pedestrian who walks into its
    /// corridor away from any crosswalk; `None`: the driver yields at crosswalks only. The
    /// driver sees only pedestrians who are walking and predicts them at constant velocity.
    pub yields_to_jaywalkers: Option<f64>,
    /// Speed caps on stretches of the first path; obeyed by the [`Model::Expert`] model only.
    pub speed_zones: Vec<SpeedZone>,
}

impl Vehicle {
    /// A vehicle with box `length × width` (m) starting at centre arc length `s0` (m) with
    /// speed `v0` (m/s) on path index `path`.
    #[allow(clippy::too_many_arguments)]
    pub fn new(id: u32, kind: AgentKind, length: f64, width: f64, path: usize, s0: f64, v0: f64, model: Model) -> Self {
        Self {
            id,
            kind,
            length,
            width,
            path,
            s0,
            v0,
            model,
            speed_schedule: vec![],
            stops: vec![],
            lateral: LateralPlan::default(),
            side_lanes: vec![],
            interacts: true,
            commands: vec![],
            switch: None,
            nudge: None,
            yields_to_jaywalkers: None,
            speed_zones: vec![],
        }
    }

    fn desired_speed(&self, t: f64) -> f64 {
        let base = match self.model {
            Model::Idm(p) => p.v_des,
            Model::Expert(p) => p.idm.v_des,
        };
        if let Some(target) = ActiveCommands::at(&self.commands, t).target_speed() {
            return target;
        }
        self.speed_schedule.iter().rev().find(|(t0, _)| t >= *t0).map_or(base, |x| x.1)
    }
}

/// A pedestrian walking a polyline at constant speed from `start` (s), standing before and after.
#[derive(Debug, Clone)]
pub struct Pedestrian {
    /// Track id in the scenario log.
    pub id: u32,
    /// Walking polyline (global frame, m).
    pub path: Polyline,
    /// Walking speed (m/s).
    pub speed: f64,
    /// Log time (s) at which it starts walking.
    pub start: f64,
    /// Side of its square footprint (m): the track's length and width.
    pub size: f64,
    /// Walks on without waiting at the kerb for traffic (a jaywalker).
    pub jaywalks: bool,
}

impl Pedestrian {
    /// State after walking `walked` metres along the path.
    pub fn state_after(&self, walked: f64, moving: bool) -> AgentState {
        let w = walked.clamp(0.0, self.path.length());
        let p = self.path.pose_at(w);
        let v = if moving { self.speed } else { 0.0 };
        AgentState { center: p, velocity: [v * p.heading.cos(), v * p.heading.sin()] }
    }

    /// Distance walked `tau` seconds after time `t` if it keeps walking from `walked`.
    fn walked_ahead(&self, walked: f64, t: f64, tau: f64) -> f64 {
        let begin = t.max(self.start);
        walked + self.speed * (t + tau - begin).max(0.0)
    }

    /// Points where the path steps from the kerb onto a lane, as walking distances at which the
    /// pedestrian waits, with the corridor it will then cross.
    fn kerb_points(&self, map: &Map) -> Vec<(f64, OrientedBox)> {
        if self.jaywalks {
            return vec![];
        }
        let step = 0.25;
        let n = (self.path.length() / step) as usize;
        let mut out = vec![];
        let mut was_on_road = !map.lanes_containing(self.path.point_at(0.0)).is_empty();
        for i in 1..=n {
            let w = i as f64 * step;
            let on_road = !map.lanes_containing(self.path.point_at(w)).is_empty();
            if on_road && !was_on_road {
                let mid = self.path.pose_at(w + KERB_CORRIDOR_LENGTH / 2.0);
                let corridor = OrientedBox::new(mid, KERB_CORRIDOR_LENGTH, KERB_CORRIDOR_WIDTH);
                out.push(((w - KERB_WAIT_BACK).max(0.0), corridor));
            }
            was_on_road = on_road;
        }
        out
    }
}

/// A pedestrian about to step onto the road waits while a vehicle occupies, or is about to
/// reach at its current speed, the corridor it is going to cross: length along its path and
/// width (m), how far before the kerb it stands (m), and the look-ahead (s).
const KERB_CORRIDOR_LENGTH: f64 = 7.0;
const KERB_CORRIDOR_WIDTH: f64 = 3.0;
const KERB_WAIT_BACK: f64 = 0.3;
const KERB_LOOKAHEAD: f64 = 2.5;

/// An object that stands still for the whole log (parked vehicle, barrier, cone, …).
#[derive(Debug, Clone, Copy)]
pub struct StaticObject {
    /// Track id in the scenario log.
    pub id: u32,
    /// Agent class of the track.
    pub kind: AgentKind,
    /// Box centre and heading (global frame).
    pub pose: Pose,
    /// Box length (m).
    pub length: f64,
    /// Box width (m).
    pub width: f64,
}

/// One phase of a signal cycle: `green` group (if any) shows `state`, all others red.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Phase {
    /// Phase length (s).
    pub duration: f64,
    /// Index into [`SignalProgram::groups`] of the group that shows `state`; `None`: all red.
    pub group: Option<usize>,
    /// Signal shown by `group` during the phase.
    pub state: SignalState,
}

/// A fixed-time signal program over groups of connectors.
#[derive(Debug, Clone, Default)]
pub struct SignalProgram {
    /// Signal groups: the connector lanes that share one light each.
    pub groups: Vec<Vec<LaneId>>,
    /// Phases of one cycle, in order.
    pub phases: Vec<Phase>,
    /// Time (s) at which the first phase starts; the cycle repeats both ways.
    pub offset: f64,
}

impl SignalProgram {
    /// Cycle length (s): the sum of the phase durations.
    pub fn period(&self) -> f64 {
        self.phases.iter().map(|p| p.duration).sum()
    }

    fn group_of(&self, lane: LaneId) -> Option<usize> {
        self.groups.iter().position(|g| g.contains(&lane))
    }

    /// The signal group that `lane` belongs to.
    pub fn group_of_lane(&self, lane: LaneId) -> Option<usize> {
        self.group_of(lane)
    }

    /// Ends the green of `group` that shows at `t` (in the cycle that starts at the offset) at
    /// `t` itself: that phase is shortened, so the phases after it come earlier. An error when
    /// `group` is not green at `t` in that cycle.
    pub fn end_green_at(&mut self, group: usize, t: f64) -> Result<(), String> {
        let mut start = self.offset;
        for p in &mut self.phases {
            if p.group == Some(group) && p.state == SignalState::Green && start <= t && t < start + p.duration {
                p.duration = t - start;
                return Ok(());
            }
            start += p.duration;
        }
        Err(format!("signal group {group} is not green at {t:.1} s in the cycle from {:.1} s", self.offset))
    }

    /// Signal shown on `lane` at log time `t` (s); `Unknown` for a lane in no group or an empty
    /// program.
    pub fn state(&self, lane: LaneId, t: f64) -> SignalState {
        let Some(g) = self.group_of(lane) else { return SignalState::Unknown };
        let period = self.period();
        if period <= 0.0 {
            return SignalState::Unknown;
        }
        let mut u = (t - self.offset).rem_euclid(period);
        for p in &self.phases {
            if u < p.duration {
                return if p.group == Some(g) { p.state } else { SignalState::Red };
            }
            u -= p.duration;
        }
        SignalState::Red
    }

    /// The green interval `(start, end)` of `group` that contains time `t`, or else the next
    /// one after `t`.
    pub fn green_interval_containing_or_after(&self, group: usize, t: f64) -> Option<(f64, f64)> {
        let period = self.period();
        let mut start = self.offset + ((t - self.offset) / period).floor() * period - period;
        for _ in 0..3 {
            let mut u = start;
            for p in &self.phases {
                if p.group == Some(group) && p.state == SignalState::Green && u + p.duration > t {
                    return Some((u, u + p.duration));
                }
                u += p.duration;
            }
            start += period;
        }
        None
    }
}

/// Everything a rollout produced: per vehicle and per pedestrian, one entry per log step.
#[derive(Debug, Clone)]
pub struct Rollout {
    /// Per vehicle (indexed like [`World::vehicles`]), its state at every log step.
    pub vehicles: Vec<Vec<VehicleStep>>,
    /// Per pedestrian (indexed like [`World::pedestrians`]), its state at every log step.
    pub pedestrians: Vec<Vec<AgentState>>,
}

/// Per-step kinematic state of a rolled-out vehicle.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct VehicleStep {
    /// Index of the path `s` and `offset` refer to (changes at a [`PathSwitch`]).
    pub path: usize,
    /// Arc length of the box centre on the path (m).
    pub s: f64,
    /// Speed along the path (m/s).
    pub v: f64,
    /// Acceleration applied from this step to the next (m/s²).
    pub a: f64,
    /// Lateral offset from the path (m, positive left).
    pub offset: f64,
    /// Time derivative of `offset` (m/s).
    pub offset_rate: f64,
    /// d offset / ds of a [`Nudge`] (0 without one): the heading follows the swerve's geometry
    /// even at walking pace.
    pub offset_slope: f64,
    /// Whether the vehicle is still on its path; once it drives off the end it is frozen and
    /// logged as absent.
    pub active: bool,
}

impl VehicleStep {
    /// Heading of the vehicle relative to its path's tangent (rad).
    pub fn relative_heading(&self) -> f64 {
        if self.offset_slope == 0.0 {
            self.offset_rate.atan2(self.v.max(0.5))
        } else {
            ((self.offset_rate - self.offset_slope * self.v) / self.v.max(0.5) + self.offset_slope).atan()
        }
    }
}

/// Everything in the logged world.
#[derive(Debug, Clone)]
pub struct World {
    /// Paths the vehicles drive, referenced by index.
    pub paths: Vec<Path>,
    /// Vehicles; index 0 is the expert.
    pub vehicles: Vec<Vehicle>,
    /// Pedestrians; logged as tracks after the background vehicles.
    pub pedestrians: Vec<Pedestrian>,
    /// Static objects; logged as tracks after the pedestrians.
    pub objects: Vec<StaticObject>,
    /// Traffic-light program of the map's signalised connectors.
    pub signals: SignalProgram,
}

/// Why a rollout could not be completed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum RolloutError {
    /// The expert reached the end of its path at this log step before the rollout ended.
    #[error("the expert reached the end of its path at step {0}")]
    EgoOffPath(usize),
}

impl World {
    /// An empty world.
    pub fn new() -> Self {
        Self {
            paths: vec![],
            vehicles: vec![],
            pedestrians: vec![],
            objects: vec![],
            signals: SignalProgram::default(),
        }
    }

    /// Adds (or reuses) a path over a lane chain and returns its index.
    pub fn path(&mut self, map: &Map, lanes: &[LaneId]) -> usize {
        if let Some(i) = self.paths.iter().position(|p| p.lanes == lanes) {
            return i;
        }
        self.paths.push(Path::new(map, lanes.to_vec()));
        self.paths.len() - 1
    }

    /// The side lanes of vehicle `i` in state `st` (those of its switch once it switched).
    fn side_lanes(&self, i: usize, st: &VehicleStep) -> &[Option<LaneId>] {
        let veh = &self.vehicles[i];
        match &veh.switch {
            Some(sw) if st.path == sw.path && st.path != veh.path => &sw.side_lanes,
            _ => &veh.side_lanes,
        }
    }

    fn occupancy(&self, i: usize, st: &VehicleStep) -> [Option<(LaneId, f64)>; 2] {
        let path = &self.paths[st.path];
        let m = path.lane_index(st.s).min(path.lanes.len() - 1);
        let sl = st.s - path.lane_start[m];
        let primary = (st.offset.abs() < LANE_CHANGE_PRIMARY).then_some((path.lanes[m], sl));
        let side = if st.offset.abs() > OCCUPY_SIDE {
            self.side_lanes(i, st).get(m).copied().flatten().map(|l| (l, sl))
        } else {
            None
        };
        [primary, side]
    }

    /// Rolls the world out for `steps` log steps of `dt` seconds. Vehicle 0 is the expert.
    pub fn rollout(&self, map: &Map, steps: usize, dt: f64) -> Result<Rollout, RolloutError> {
        let _span = tracing::debug_span!("scenario_rollout", vehicles = self.vehicles.len(), steps).entered();
        let nv = self.vehicles.len();
        let mut out: Vec<Vec<VehicleStep>> = vec![Vec::with_capacity(steps); nv];
        let mut cur: Vec<VehicleStep> = self
            .vehicles
            .iter()
            .map(|v| {
                let (offset, offset_rate) = v.lateral.at(0.0);
                let (n_off, slope) = v.nudge.map_or((0.0, 0.0), |n| n.at(v.s0));
                VehicleStep {
                    path: v.path,
                    s: v.s0,
                    v: v.v0,
                    a: 0.0,
                    offset: offset + n_off,
                    offset_rate: offset_rate + slope * v.v0,
                    offset_slope: slope,
                    active: true,
                }
            })
            .collect();
        let mut committed: Vec<Option<usize>> = vec![None; nv];
        // The lateral plan in force: the vehicle's own, or the one its switch started.
        let mut laterals: Vec<LateralPlan> = self.vehicles.iter().map(|v| v.lateral).collect();
        // Front-bumper arc length of each vehicle's commanded stop point while a stop holds.
        let mut commanded_stop: Vec<Option<f64>> = vec![None; nv];
        let mut ped_cache: Vec<Vec<AgentState>> = Vec::new();
        let kerbs: Vec<Vec<(f64, OrientedBox)>> = self.pedestrians.iter().map(|p| p.kerb_points(map)).collect();
        let mut walked = vec![0.0; self.pedestrians.len()];
        let mut ped_out: Vec<Vec<AgentState>> = vec![Vec::with_capacity(steps); self.pedestrians.len()];
        let mut by_lane: Vec<Vec<(f64, usize)>> = vec![Vec::new(); map.lanes.len()];
        for k in 0..steps {
            let t = k as f64 * dt;
            // Pedestrian positions over the prediction horizon, shared by every vehicle.
            ped_cache.clear();
            let nh = (PED_HORIZON / PED_STEP) as usize;
            for h in 0..=nh {
                ped_cache.push(
                    self.pedestrians
                        .iter()
                        .zip(&walked)
                        .map(|(p, &w)| p.state_after(p.walked_ahead(w, t, h as f64 * PED_STEP), false))
                        .collect(),
                );
            }
            for (i, veh) in self.vehicles.iter().enumerate() {
                if let Some(sw) = &veh.switch
                    && cur[i].active
                    && cur[i].path != sw.path
                    && t + 1e-9 >= sw.at
                {
                    let here = self.paths[cur[i].path].pose_at(cur[i].s, cur[i].offset);
                    let proj = self.paths[sw.path].line.project(here.point());
                    laterals[i] = LateralPlan { from: proj.lateral, start: t, duration: sw.duration };
                    let (offset, offset_rate) = laterals[i].at(t);
                    cur[i] = VehicleStep { path: sw.path, s: proj.s, offset, offset_rate, ..cur[i] };
                    committed[i] = None;
                }
            }
            self.step_pedestrians(&cur, &kerbs, &mut walked, &mut ped_out, t, dt);
            // Who occupies which lane, at which arc length along it.
            for b in &mut by_lane {
                b.clear();
            }
            for (j, st) in cur.iter().enumerate() {
                if st.active && self.vehicles[j].interacts {
                    for (lane, sl) in self.occupancy(j, st).into_iter().flatten() {
                        by_lane[lane].push((sl, j));
                    }
                }
            }
            for b in &mut by_lane {
                b.sort_by(|x, y| x.0.total_cmp(&y.0));
            }
            let mut next = cur.clone();
            for i in 0..nv {
                let st = cur[i];
                if !st.active {
                    continue;
                }
                let veh = &self.vehicles[i];
                let path = &self.paths[st.path];
                let leader = self.leader_of(map, i, &st, &cur, &by_lane);
                let stops =
                    self.stop_distances(i, &st, t, &ped_cache, &walked, &mut committed[i], &mut commanded_stop[i]);
                let a_cmd = self.commanded_accel(i, &st, leader, stops, t, dt);
                let (s1, v1, a1) = integrate(st.s, st.v, a_cmd, dt);
                let (mut offset, mut offset_rate) = laterals[i].at(t + dt);
                let mut offset_slope = 0.0;
                if let Some(n) = veh.nudge.filter(|_| st.path == veh.path) {
                    let (n_off, slope) = n.at(s1);
                    offset += n_off;
                    offset_rate += slope * v1;
                    offset_slope = slope;
                }
                // The logged acceleration of step k is the one applied from k to k+1.
                out[i].push(VehicleStep { a: a1, ..st });
                let active = s1 + veh.length / 2.0 < path.length();
                if !active && i == 0 {
                    return Err(RolloutError::EgoOffPath(k));
                }
                next[i] = VehicleStep { path: st.path, s: s1, v: v1, a: a1, offset, offset_rate, offset_slope, active };
            }
            for i in 0..nv {
                if !cur[i].active {
                    out[i].push(VehicleStep { active: false, ..cur[i] });
                }
            }
            cur = next;
        }
        Ok(Rollout { vehicles: out, pedestrians: ped_out })
    }

    /// The nearest vehicle ahead of vehicle `i` through the lane graph: occupants of its path's
    /// lanes ahead, and of the lanes beside them while a lane change still overlaps the side lane.
    fn leader_of(
        &self,
        map: &Map,
        i: usize,
        st: &VehicleStep,
        cur: &[VehicleStep],
        by_lane: &[Vec<(f64, usize)>],
    ) -> Option<Leader> {
        let veh = &self.vehicles[i];
        let path = &self.paths[st.path];
        let side_lanes = self.side_lanes(i, st);
        let li = path.lane_index(st.s);
        let mut leader: Option<Leader> = None;
        if veh.interacts {
            let side_active = st.offset.abs() > OCCUPY_SIDE;
            let hi = (li + 6).min(path.lanes.len());
            // Occupants are sorted by arc length: the first one ahead in the nearest lane
            // that has one is the leader.
            let first_ahead = |lane: LaneId, start: f64, scale: f64| {
                let occ = &by_lane[lane];
                let idx = occ.partition_point(|e| start + e.0 * scale <= st.s);
                occ[idx..].iter().find(|e| e.1 != i).map(|e| (start + e.0 * scale, e.1))
            };
            for m in li..hi {
                if path.lane_start[m] - st.s > LEADER_RANGE {
                    break;
                }
                let mut found = first_ahead(path.lanes[m], path.lane_start[m], 1.0);
                if side_active && let Some(side) = side_lanes.get(m).copied().flatten() {
                    let scale = path.lane_len[m] / map.lanes[side].centerline.length().max(1e-6);
                    if let Some(f) = first_ahead(side, path.lane_start[m], scale)
                        && found.is_none_or(|g| f.0 < g.0)
                    {
                        found = Some(f);
                    }
                }
                if let Some((s_on, j)) = found {
                    let gap = s_on - st.s - 0.5 * (veh.length + self.vehicles[j].length);
                    leader = Some(Leader { gap, speed: cur[j].v });
                    break;
                }
            }
        }
        leader
    }

    /// Distances from vehicle `i`'s front bumper to where it must stop: scripted stops, an
    /// operator's stop (fixed where the command finds it, kept in `commanded_stop`), the first
    /// signalised connector ahead on red or yellow (`committed`: the connector it is already
    /// committed to on yellow), pedestrians at crosswalks, jaywalkers.
    #[allow(clippy::too_many_arguments)]
    fn stop_distances(
        &self,
        i: usize,
        st: &VehicleStep,
        t: f64,
        ped_cache: &[Vec<AgentState>],
        walked: &[f64],
        committed: &mut Option<usize>,
        commanded_stop: &mut Option<f64>,
    ) -> Vec<f64> {
        let veh = &self.vehicles[i];
        let path = &self.paths[st.path];
        let front = st.s + veh.length / 2.0;
        let li = path.lane_index(st.s);
        let mut stops: Vec<f64> = vec![];
        for sc in &veh.stops {
            if t < sc.until && front < sc.s + 0.5 {
                stops.push(sc.s - front);
            }
        }
        if !veh.commands.is_empty() {
            // Fixed where the command finds the vehicle (`t` is the log time).
            if ActiveCommands::at(&veh.commands, t + 1e-9).stop.is_some() {
                let at = *commanded_stop.get_or_insert(front + stopping_distance(st.v) + COMMAND_STOP_MARGIN);
                stops.push(at - front);
            } else {
                *commanded_stop = None;
            }
        }
        if veh.interacts {
            // Traffic lights: the first signalised connector ahead.
            for m in li..path.lanes.len() {
                let entry = path.lane_start[m];
                if entry - front > PREVIEW {
                    break;
                }
                if !path.signalized[m] || front > entry + 0.2 {
                    continue;
                }
                if *committed == Some(m) {
                    break;
                }
                let d = entry - front;
                let needed = st.v * st.v / (2.0 * d.max(0.1));
                match self.signals.state(path.lanes[m], t) {
                    SignalState::Red if needed < super::driver::EMERGENCY_DECEL => stops.push(d),
                    SignalState::Yellow if needed <= YELLOW_STOP_DECEL => stops.push(d),
                    SignalState::Red | SignalState::Yellow => *committed = Some(m),
                    _ => {}
                }
                break;
            }
            // Pedestrians about to be in front of the vehicle at a crosswalk.
            for c in &path.crossings {
                if front > c.s_enter + 0.3 || c.s_enter - front > PREVIEW {
                    continue;
                }
                let half_depth = 0.5 * (c.s_exit - c.s_enter) + 0.8;
                // In (or about to be in) front of the vehicle within the horizon.
                let in_band = ped_cache.iter().enumerate().any(|(h, peds)| {
                    let margin = if h == 0 { PED_MARGIN_NOW } else { PED_MARGIN_PREDICTED };
                    peds.iter().any(|p| {
                        let q = c.frame.point_to_local([p.center.x, p.center.y]);
                        q[0].abs() < half_depth && q[1].abs() < veh.width / 2.0 + margin
                    })
                });
                // On the zebra (or at its kerb) facing towards this vehicle's lane: drivers
                // yield to pedestrians who are crossing, in whichever lane they are now.
                let approaching = ped_cache.first().is_some_and(|peds| {
                    peds.iter().any(|p| {
                        let q = c.frame.point_to_local([p.center.x, p.center.y]);
                        let toward = -q[1].signum() * (p.center.heading - c.frame.heading).sin();
                        q[0].abs() < half_depth && q[1].abs() < ZEBRA_REACH && toward > 0.3
                    })
                });
                let conflict = in_band || approaching;
                if conflict {
                    stops.push(c.s_enter - front - CROSSWALK_STOP_BACK);
                }
            }
        }
        if let Some(reaction) = veh.yields_to_jaywalkers {
            stops.extend(self.jaywalker_stop(path, st, veh, walked, t, reaction));
        }
        stops
    }

    /// Vehicle `i`'s acceleration: its IDM or expert driver towards its desired speed (capped by
    /// the limit and curves), behind `leader` and short of every stop in `stops`.
    fn commanded_accel(
        &self,
        i: usize,
        st: &VehicleStep,
        leader: Option<Leader>,
        stops: Vec<f64>,
        t: f64,
        dt: f64,
    ) -> f64 {
        let veh = &self.vehicles[i];
        let path = &self.paths[st.path];
        let front = st.s + veh.length / 2.0;
        let li = path.lane_index(st.s);
        let limit = path.speed_limits[li.min(path.lanes.len() - 1)];
        let v_des = veh.desired_speed(t).min(limit);
        match veh.model {
            Model::Idm(p) => {
                let kmax = path.curvature_ahead(st.s);
                let v_curve = if kmax > 1e-4 { (AGENT_LAT_ACCEL / kmax).sqrt() } else { f64::INFINITY };
                let p = IdmParams { v_des: v_des.min(v_curve), ..p };
                let mut a = idm_accel(&p, st.v, leader);
                for &d in &stops {
                    a = a.min(idm_accel(&p, st.v, Some(Leader { gap: d.max(0.05), speed: 0.0 })));
                }
                a
            }
            Model::Expert(p) => {
                let mut caps = vec![];
                let mut dist = 0.0;
                while dist <= PREVIEW {
                    let s_here = st.s + dist;
                    let kmax = path.max_curvature(s_here - 1.5, s_here + 1.5);
                    if kmax > 1e-4 {
                        caps.push((dist, (p.lat_accel_max / kmax).sqrt()));
                    }
                    dist += PREVIEW_STEP;
                }
                if st.path == veh.path {
                    for z in veh.speed_zones.iter().filter(|z| front < z.to) {
                        caps.push(((z.from - front).max(0.0), z.speed));
                    }
                }
                for m in li + 1..path.lanes.len() {
                    let d = path.lane_start[m] - front;
                    if d > PREVIEW {
                        break;
                    }
                    // Aim slightly under a lower limit ahead so as to enter at or below it.
                    caps.push((d.max(0.0), path.speed_limits[m] * LIMIT_MARGIN));
                }
                let p = ExpertParams { idm: IdmParams { v_des, ..p.idm }, ..p };
                let inp = ExpertInputs { v: st.v, a_prev: st.a, leader, stops, speed_caps: caps };
                expert_accel(&p, &inp, dt)
            }
        }
    }

    /// Distance from the front bumper to the point where a driver who yields to jaywalkers stops
    /// for the nearest walking pedestrian that is, or within [`PED_HORIZON`] will be at constant
    /// velocity, inside its corridor; `None` when there is none. Pedestrians who started walking
    /// less than `reaction` seconds ago are not seen yet.
    fn jaywalker_stop(
        &self,
        path: &Path,
        st: &VehicleStep,
        veh: &Vehicle,
        walked: &[f64],
        t: f64,
        reaction: f64,
    ) -> Option<f64> {
        let front = st.s + veh.length / 2.0;
        let nh = (PED_HORIZON / PED_STEP) as usize;
        let mut nearest: Option<f64> = None;
        for (p, &w) in self.pedestrians.iter().zip(walked) {
            if t < p.start + reaction || w >= p.path.length() {
                continue;
            }
            let now = p.state_after(w, true);
            if now.center.distance_to(&path.pose_at(st.s, st.offset)) > PREVIEW + veh.length {
                continue;
            }
            for h in 0..=nh {
                let tau = h as f64 * PED_STEP;
                let q = [now.center.x + now.velocity[0] * tau, now.center.y + now.velocity[1] * tau];
                let proj = path.line.project(q);
                let ahead = proj.s - front;
                let margin = if h == 0 { JAYWALK_MARGIN_NOW } else { JAYWALK_MARGIN_PREDICTED };
                if ahead > -0.5 * veh.length
                    && ahead < PREVIEW
                    && (proj.lateral - st.offset).abs() < veh.width / 2.0 + p.size / 2.0 + margin
                {
                    let d = ahead - p.size / 2.0 - JAYWALK_STOP_BACK;
                    nearest = Some(nearest.map_or(d, |n: f64| n.min(d)));
                    break;
                }
            }
        }
        nearest
    }

    /// Box of vehicle `i` in a rollout state.
    fn vehicle_box(&self, i: usize, st: &VehicleStep) -> OrientedBox {
        let v = &self.vehicles[i];
        OrientedBox::new(self.paths[st.path].pose_at(st.s, st.offset), v.length, v.width)
    }

    /// Advances every pedestrian one step, recording its state at time `t`; a pedestrian at a
    /// kerb waits while a vehicle is in, or about to reach, the corridor it would cross.
    fn step_pedestrians(
        &self,
        cur: &[VehicleStep],
        kerbs: &[Vec<(f64, OrientedBox)>],
        walked: &mut [f64],
        out: &mut [Vec<AgentState>],
        t: f64,
        dt: f64,
    ) {
        for (pi, p) in self.pedestrians.iter().enumerate() {
            let w = walked[pi];
            let started = t >= p.start && w < p.path.length();
            let mut next = if started { (w + p.speed * dt).min(p.path.length()) } else { w };
            if started {
                for (wait_at, corridor) in &kerbs[pi] {
                    if w <= wait_at + 1e-9 && next > *wait_at && self.corridor_blocked(cur, corridor) {
                        next = *wait_at;
                    }
                }
            }
            out[pi].push(p.state_after(w, started && next > w));
            walked[pi] = next;
        }
    }

    fn corridor_blocked(&self, cur: &[VehicleStep], corridor: &OrientedBox) -> bool {
        let reach = corridor.circumradius() + 60.0;
        self.vehicles.iter().enumerate().any(|(i, v)| {
            let st = &cur[i];
            if !st.active {
                return false;
            }
            let b = self.vehicle_box(i, st);
            if b.center.distance_to(&corridor.center) > reach {
                return false;
            }
            if b.intersects(corridor) {
                return true;
            }
            if st.v < 0.5 {
                return false;
            }
            let n = (KERB_LOOKAHEAD / 0.5) as usize;
            (1..=n).any(|h| {
                let ahead = OrientedBox::new(b.center.forward(st.v * h as f64 * 0.5), v.length, v.width);
                ahead.intersects(corridor)
            })
        })
    }

    /// Converts the rollout of vehicle 0 into expert ego states at the rear axle.
    pub fn ego_states(&self, roll: &[VehicleStep], dt: f64) -> Vec<EgoState> {
        let vp = VehicleParameters::PACIFICA;
        let back = vp.rear_axle_to_center();
        let poses: Vec<Pose> = roll
            .iter()
            .map(|st| {
                let mut p = self.paths[st.path].pose_at(st.s - back, st.offset);
                p.heading += st.relative_heading();
                p
            })
            .collect();
        let headings = crate::geometry::unwrap_angles(&poses.iter().map(|p| p.heading).collect::<Vec<_>>());
        let n = roll.len();
        let yaw_rate: Vec<f64> = (0..n)
            .map(|k| {
                let (a, b) = (k.saturating_sub(1), (k + 1).min(n - 1));
                if b > a { (headings[b] - headings[a]) / ((b - a) as f64 * dt) } else { 0.0 }
            })
            .collect();
        let curvature: Vec<f64> = (0..n)
            .map(|k| {
                let st = roll[k];
                if st.v > 0.5 { yaw_rate[k] / st.v } else { smooth_heading(&self.paths[st.path].line, st.s - back).1 }
            })
            .collect();
        let steering: Vec<f64> = curvature.iter().map(|k| (vp.wheel_base * k).atan()).collect();
        (0..n)
            .map(|k| {
                let st = roll[k];
                let (a, b) = (k.saturating_sub(1), (k + 1).min(n - 1));
                let span = (b - a).max(1) as f64 * dt;
                EgoState {
                    time_s: k as f64 * dt,
                    rear_axle: Pose::new(poses[k].x, poses[k].y, crate::geometry::wrap_angle(headings[k])),
                    velocity: [st.v, 0.0],
                    acceleration: [st.a, st.v * yaw_rate[k]],
                    angular_velocity: yaw_rate[k],
                    angular_acceleration: (yaw_rate[b] - yaw_rate[a]) / span,
                    steering_angle: steering[k],
                    steering_rate: (steering[b] - steering[a]) / span,
                }
            })
            .collect()
    }

    /// Agent tracks: every vehicle but the expert, then pedestrians, then static objects.
    pub fn agent_tracks(&self, rollout: &Rollout, steps: usize) -> Vec<AgentTrack> {
        let roll = &rollout.vehicles;
        let mut tracks = vec![];
        for (i, veh) in self.vehicles.iter().enumerate().skip(1) {
            let states = roll[i]
                .iter()
                .map(|st| {
                    st.active.then(|| {
                        let mut p = self.paths[st.path].pose_at(st.s, st.offset);
                        let base = p.heading;
                        p.heading += st.relative_heading();
                        let vel = [
                            st.v * base.cos() - st.offset_rate * base.sin(),
                            st.v * base.sin() + st.offset_rate * base.cos(),
                        ];
                        AgentState { center: p, velocity: vel }
                    })
                })
                .collect();
            tracks.push(AgentTrack { id: veh.id, kind: veh.kind, length: veh.length, width: veh.width, states });
        }
        for (p, walk) in self.pedestrians.iter().zip(&rollout.pedestrians) {
            let states = walk.iter().map(|s| Some(*s)).collect();
            tracks.push(AgentTrack { id: p.id, kind: AgentKind::Pedestrian, length: p.size, width: p.size, states });
        }
        for o in &self.objects {
            let st = AgentState { center: o.pose, velocity: [0.0, 0.0] };
            tracks.push(AgentTrack {
                id: o.id,
                kind: o.kind,
                length: o.length,
                width: o.width,
                states: vec![Some(st); steps],
            });
        }
        tracks
    }

    /// Light tracks for every signalised connector in the program.
    pub fn light_tracks(&self, steps: usize, dt: f64) -> Vec<TrafficLightTrack> {
        let mut lanes: Vec<LaneId> = self.signals.groups.iter().flatten().copied().collect();
        lanes.sort_unstable();
        lanes.dedup();
        lanes
            .into_iter()
            .map(|lane| TrafficLightTrack {
                lane,
                states: (0..steps).map(|k| self.signals.state(lane, k as f64 * dt)).collect(),
            })
            .collect()
    }
}

impl Default for World {
    fn default() -> Self {
        Self::new()
    }
}

/// Offset below which a lane-changing vehicle still occupies its path lane (m).
const LANE_CHANGE_PRIMARY: f64 = 2.6;

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scenarios::roads::{CorridorSpec, MapBuilder, Piece, build_corridor};

    fn idm(v: f64) -> Model {
        Model::Idm(IdmParams { v_des: v, a_max: 1.0, b_comf: 2.0, headway: 1.5, min_gap: 2.0 })
    }

    #[test]
    fn followers_keep_their_distance_and_stop_behind_a_scripted_stop() {
        let mut b = MapBuilder::new();
        let spec = CorridorSpec {
            start: Pose::new(0.0, 0.0, 0.0),
            pieces: vec![Piece::Straight(600.0)],
            forward_lanes: 1,
            backward_lanes: 0,
            speed_limit: 15.0,
            crosswalk_at: None,
            pudo: None,
        };
        let c = build_corridor(&mut b, &spec);
        let map = b.finish().unwrap();
        let mut w = World::new();
        let p = w.path(&map, &c.forward[0]);
        w.vehicles.push(Vehicle::new(0, AgentKind::Vehicle, 5.0, 2.0, p, 50.0, 10.0, idm(12.0)));
        let mut lead = Vehicle::new(1, AgentKind::Vehicle, 5.0, 2.0, p, 80.0, 10.0, idm(12.0));
        lead.stops.push(ScriptedStop { s: 200.0, until: 1e9 });
        w.vehicles.push(lead);
        let roll = w.rollout(&map, 300, 0.1).unwrap().vehicles;
        for (k, (follower, lead)) in roll[0].iter().zip(&roll[1]).enumerate() {
            let gap = lead.s - follower.s - 5.0;
            assert!(gap > 1.0, "gap {gap} at step {k}");
        }
        let last = roll[1][299];
        assert!(last.v < 0.05 && last.s + 2.5 < 200.6);
    }

    #[test]
    fn signal_program_cycles() {
        let prog = SignalProgram {
            groups: vec![vec![3], vec![4]],
            phases: vec![
                Phase { duration: 10.0, group: Some(0), state: SignalState::Green },
                Phase { duration: 3.0, group: Some(0), state: SignalState::Yellow },
                Phase { duration: 10.0, group: Some(1), state: SignalState::Green },
            ],
            offset: -2.0,
        };
        assert_eq!(prog.state(3, 0.0), SignalState::Green);
        assert_eq!(prog.state(3, 9.0), SignalState::Yellow);
        assert_eq!(prog.state(4, 9.0), SignalState::Red);
        assert_eq!(prog.state(4, 12.0), SignalState::Green);
        assert_eq!(prog.state(3, 23.0), SignalState::Green);
        assert_eq!(prog.state(7, 0.0), SignalState::Unknown);
        assert_eq!(prog.green_interval_containing_or_after(1, 0.0), Some((11.0, 21.0)));

        // Ending group 0's green at 4 s: yellow from 4, group 1 green from 7.
        let mut cut = prog.clone();
        cut.end_green_at(0, 4.0).unwrap();
        assert_eq!(cut.state(3, 3.9), SignalState::Green);
        assert_eq!(cut.state(3, 4.0), SignalState::Yellow);
        assert_eq!(cut.state(3, 7.5), SignalState::Red);
        assert_eq!(cut.state(4, 7.5), SignalState::Green);
        // Not green then, or a group that is never green: refused, program unchanged.
        let mut same = prog.clone();
        assert!(same.end_green_at(0, 9.0).is_err());
        assert!(same.end_green_at(1, 4.0).is_err());
        assert_eq!(same.phases, prog.phases);
    }
}
