//! The Intelligent Driver Model and nuPlan's reactive IDM agents (`observation/idm/*`).
//!
//! [`IdmPolicy`] is the longitudinal law shared by the agents and by the IDM planner.
//! [`IdmAgents`] holds the reactive vehicles of one scenario: spawned from the VEHICLE tracks
//! seen at iteration 0, each follows a lane path, and each step picks a leader in its path
//! corridor and advances along the path with one forward-Euler IDM step.

use super::lane_change::{self, LaneChangeStyle, RoadUser};
use super::occupancy::{CapStyle, Shape};
use crate::geometry::{OrientedBox, Polyline, Pose, wrap_angle};
use crate::map::{LaneId, LaneKind, Map};
use crate::scenario::Scenario;
use crate::state::{AgentKind, AgentState, EgoState, SignalState, TrackedObject, VehicleParameters};
use std::collections::VecDeque;

/// IDM parameters; [`Default`] is nuPlan's `idm_agents_observation.yaml`.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct IdmParams {
    /// Desired free-road speed (m/s); replaced by lane speed limits where known.
    pub target_velocity: f64,
    /// Jam distance s₀ (m).
    pub min_gap_to_lead_agent: f64,
    /// Desired time headway T (s).
    pub headway_time: f64,
    /// Maximum acceleration a (m/s²).
    pub accel_max: f64,
    /// Comfortable deceleration b, positive (m/s²); also the clip on braking.
    pub decel_max: f64,
    /// Free-road exponent δ.
    pub acceleration_exponent: f64,
}

impl Default for IdmParams {
    fn default() -> Self {
        Self {
            target_velocity: 10.0,
            min_gap_to_lead_agent: 1.0,
            headway_time: 1.5,
            accel_max: 1.0,
            decel_max: 2.0,
            acceleration_exponent: 4.0,
        }
    }
}

/// What an IDM follower sees ahead, in path coordinates relative to the follower (whose own
/// progress is 0).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct IdmLeader {
    /// Distance to the leader's reference point along the path (m).
    pub progress: f64,
    /// Leader speed along the follower's path (m/s).
    pub velocity: f64,
    /// Subtracted from `progress` to get the gap (m): half the follower's length when the
    /// "leader" is the end of the path, 0 when `progress` is already a gap between footprints.
    pub length_rear: f64,
}

/// The IDM longitudinal law.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct IdmPolicy {
    /// IDM parameters of this law.
    pub params: IdmParams,
}

impl IdmPolicy {
    /// The IDM law with the given parameters.
    pub fn new(params: IdmParams) -> Self {
        Self { params }
    }

    /// Unclipped IDM acceleration (m/s²) of a follower at speed `v`.
    pub fn acceleration(&self, v: f64, leader: &IdmLeader) -> f64 {
        let p = &self.params;
        let desired_gap = p.min_gap_to_lead_agent
            + v * p.headway_time
            + v * (v - leader.velocity) / (2.0 * (p.accel_max * p.decel_max).sqrt());
        // Clamped from below so that touching or overlapping leaders do not divide by zero.
        let gap = (leader.progress - leader.length_rear).max(p.min_gap_to_lead_agent);
        // A non-positive target would divide by zero; nuPlan asserts it away, we floor it.
        let target = p.target_velocity.max(1e-3);
        p.accel_max * (1.0 - (v / target).powf(p.acceleration_exponent) - (desired_gap / gap).powi(2))
    }

    /// One forward-Euler step of `dt`: returns (distance travelled, new speed). The distance uses
    /// the speed at the start of the step; the acceleration is clipped to
    /// `[-decel_max, accel_max]` and the new speed floored at 0.
    pub fn step(&self, v: f64, leader: &IdmLeader, dt: f64) -> (f64, f64) {
        let p = &self.params;
        let a = self.acceleration(v, leader).clamp(-p.decel_max, p.accel_max);
        (v * dt, (v + dt * a).max(0.0))
    }
}

/// How reactive vehicles are set up from the log.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize, clap::ValueEnum)]
#[serde(rename_all = "snake_case")]
pub enum AgentBehaviour {
    /// nuPlan's IDM agents: every logged vehicle becomes an IDM agent with the shared
    /// parameters (a parked car drives off towards its lane's speed limit).
    #[default]
    Nuplan,
    /// Traffic-like agents: vehicles that stand still through the whole log (parked, broken
    /// down, crashed) stay where they are, as replayed objects; on generated scenarios every
    /// driver draws its own desired speed, headway, jam distance, acceleration and braking
    /// ([`driver_draw`]), seeded by the scenario and the track so that runs repeat. Recorded
    /// scenarios keep the logged speed and headway of each driver.
    Traffic,
}

impl AgentBehaviour {
    /// The behaviour a lone scenario is run with unless a run says otherwise: traffic agents
    /// on a long-tail family (their splits ask for them), nuPlan's elsewhere.
    pub fn default_for(scenario: &Scenario) -> Self {
        if scenario.scenario_type.is_some_and(|t| t.is_long_tail()) { Self::Traffic } else { Self::Nuplan }
    }
}

/// A vehicle track that never moves: below this speed (m/s) at every logged step.
pub const STANDING_SPEED: f64 = 0.05;

/// Whether a track stands still at every step it is observed.
pub fn stands_through_log(track: &crate::scenario::AgentTrack) -> bool {
    track.states.iter().flatten().all(|s| s.velocity[0].hypot(s.velocity[1]) < STANDING_SPEED)
}

/// One driver's IDM parameters for [`AgentBehaviour::Traffic`], drawn from `seed`: desired
/// speed 0.85–1.10 × the base target (never below the logged speed, see `spawn`), time headway 0.9–2.0 s, jam distance 1.0–3.0 m, maximum
/// acceleration 0.8–1.6 m/s², comfortable braking 1.5–3.0 m/s² (ranges of the IDM calibrations
/// on NGSIM and highD trajectories reported by Treiber & Kesting and by Punzo et al.), and a
/// lane-change style: MOBIL politeness 0–0.6, safe braking 2–4 m/s².
/// Returns the parameters and the factor on the lane speed limit that the driver's target speed
/// keeps as the limit changes.
pub fn driver_draw(base: IdmParams, seed: u64) -> (IdmParams, f64, LaneChangeStyle) {
    let mut state = seed;
    let mut unit = || {
        state = crate::scenarios::mix64(state);
        (state >> 11) as f64 / (1u64 << 53) as f64
    };
    let mut within = |lo: f64, hi: f64| lo + (hi - lo) * unit();
    let speed_factor = within(0.85, 1.10);
    let params = IdmParams {
        target_velocity: base.target_velocity * speed_factor,
        headway_time: within(0.9, 2.0),
        min_gap_to_lead_agent: within(1.0, 3.0),
        accel_max: within(0.8, 1.6),
        decel_max: within(1.5, 3.0),
        acceleration_exponent: base.acceleration_exponent,
    };
    let style = LaneChangeStyle { politeness: within(0.0, 0.6), safe_decel: within(2.0, 4.0) };
    (params, speed_factor, style)
}

/// Settings of the reactive agents; [`Default`] is nuPlan's plus our route choice.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct IdmAgentsConfig {
    /// IDM parameters every agent starts from, before speed limits, logged speeds and headways, or
    /// a [`driver_draw`] adjust them.
    pub idm: IdmParams,
    /// Path length an agent keeps ahead of itself beyond `target_velocity · headway_time` (m).
    pub minimum_path_length: f64,
    /// Agents whose centre is farther than this from the ego centre are removed (m).
    pub radius: f64,
    /// Most recent lanes remembered for red-light stop lines (nuPlan's route deque length).
    pub max_route_len: usize,
    /// Whether an agent extends its path along the lanes its logged track follows, before
    /// falling back to the lowest-curvature successor. nuPlan (`false`) starts every agent on its
    /// snapped lane only and always takes the lowest-curvature successor, so logged turns become
    /// straight drives; `true` keeps the logged route where the lane graph allows it.
    pub follow_logged_lanes: bool,
    /// Whether a path that ends at the map's edge (a lane without any successor) is open road.
    /// nuPlan (`false`) stops every agent at the end of its path; on nuPlan's city maps that is a
    /// real dead end, but the maps here (generated, or imported crops of a recording) end where
    /// the road goes on, and agents braking for the crop's edge slowed whole platoons below the
    /// speeds they were logged at. A path that ends at a red light still ends there.
    #[serde(default = "open_map_edges_default")]
    pub open_map_edges: bool,
    /// How logged vehicles become agents: nuPlan's shared IDM, or traffic-like drivers that
    /// leave standing vehicles in place and draw their own parameters.
    #[serde(default)]
    pub behaviour: AgentBehaviour,
    /// On recorded scenarios, an agent's IDM target speed is at least this quantile of its own
    /// logged speeds (`None`: the speed limit alone, as in nuPlan). nuPlan's logs are its own
    /// city drives, where traffic keeps near the mapped limits; imported recordings often have
    /// no limits (a 35 mph default) or traffic above them (NGSIM's US-101), and agents held to
    /// the limit fell behind their logs, so the replayed expert ran into them from behind.
    /// Generated scenarios keep nuPlan's rule (except under [`AgentBehaviour::Traffic`], whose
    /// drivers never aim below their logged speed either).
    #[serde(default = "logged_speed_quantile_default")]
    pub logged_speed_quantile: Option<f64>,
    /// On recorded scenarios, an agent's IDM time headway is at most the one it keeps to its
    /// leader at iteration 0 in the log (not below this many seconds; `None`: nuPlan's 1.5 s
    /// for all). Recorded drivers in dense traffic keep about 1 s; agents that opened their
    /// gaps to 1.5 s sent braking waves back into the replayed expert, which ran into them.
    #[serde(default = "logged_headway_min_default")]
    pub logged_headway_min: Option<f64>,
}

impl IdmAgentsConfig {
    /// The same settings with nuPlan's target speed and headway on recorded scenarios too.
    pub fn nuplan_on_recordings(self) -> Self {
        Self { logged_speed_quantile: None, logged_headway_min: None, ..self }
    }
}

fn logged_headway_min_default() -> Option<f64> {
    Some(0.5)
}

/// The time headway a vehicle keeps at one logged step: the gap to the nearest vehicle ahead of
/// it in its lane (centre within 1.5 m laterally), less the jam distance, over its speed.
/// `None` when it has no leader within 60 m or moves under 2 m/s.
fn logged_headway(me: &TrackedObject, others: &[TrackedObject], jam: f64) -> Option<f64> {
    let v = me.state.velocity[0].hypot(me.state.velocity[1]);
    if v < 2.0 {
        return None;
    }
    let gap = others
        .iter()
        .filter(|o| o.id != me.id)
        .filter_map(|o| {
            let local = me.state.center.point_to_local(o.state.center.point());
            (local[0] > 0.0 && local[1].abs() < 1.5).then(|| local[0] - 0.5 * (me.length + o.length))
        })
        .filter(|g| *g < 60.0)
        .min_by(f64::total_cmp)?;
    Some(((gap - jam) / v).max(0.0))
}

fn open_map_edges_default() -> bool {
    true
}

fn logged_speed_quantile_default() -> Option<f64> {
    Some(0.9)
}

/// The `q` quantile of a track's logged speeds, `None` without states.
fn logged_speed(track: &crate::scenario::AgentTrack, q: f64) -> Option<f64> {
    let mut v: Vec<f64> =
        track.states.iter().flatten().map(|s| s.velocity[0].hypot(s.velocity[1])).filter(|v| v.is_finite()).collect();
    if v.is_empty() {
        return None;
    }
    v.sort_by(f64::total_cmp);
    let k = ((v.len() - 1) as f64 * q.clamp(0.0, 1.0)).round() as usize;
    Some(v[k])
}

impl Default for IdmAgentsConfig {
    fn default() -> Self {
        Self {
            idm: IdmParams::default(),
            minimum_path_length: 20.0,
            radius: 100.0,
            max_route_len: 5,
            follow_logged_lanes: true,
            open_map_edges: true,
            logged_speed_quantile: logged_speed_quantile_default(),
            logged_headway_min: logged_headway_min_default(),
            behaviour: AgentBehaviour::Nuplan,
        }
    }
}

/// Light state as the agents read it: a connector may be entered if it is signalised and green,
/// or unsignalised and not red.
fn may_enter(map: &Map, lane: LaneId, lights: &[(LaneId, SignalState)]) -> bool {
    let state = lights.iter().find(|(l, _)| *l == lane).map(|(_, s)| *s);
    if map.lane(lane).signalized { state == Some(SignalState::Green) } else { state != Some(SignalState::Red) }
}

/// |curvature| at the start of a lane's baseline (0 for two-point lanes).
fn start_curvature(map: &Map, lane: LaneId) -> f64 {
    map.lane(lane).centerline.curvatures().first().copied().unwrap_or(0.0).abs()
}

/// The lane an agent starts on (nuPlan `get_starting_segment`): lanes containing the centre, or
/// failing that connectors containing it (nuPlan asks for the centre to be in an intersection
/// polygon first; maps without intersection outlines would lose every agent inside a junction,
/// so containment by the connector itself is enough here). Among candidates, the smallest heading
/// difference to the nearest baseline pose wins (wrapped; nuPlan compares raw differences).
/// Returns the lane and the arc length of the projection.
pub fn starting_lane(map: &Map, center: &Pose) -> Option<(LaneId, f64)> {
    let p = center.point();
    let containing = map.lanes_containing(p);
    let of_kind =
        |k: LaneKind| -> Vec<LaneId> { containing.iter().copied().filter(|&l| map.lane(l).kind == k).collect() };
    let mut candidates = of_kind(LaneKind::Lane);
    if candidates.is_empty() {
        candidates = of_kind(LaneKind::Connector);
    }
    candidates
        .into_iter()
        .map(|l| {
            let line = &map.lane(l).centerline;
            let proj = line.project(p);
            (l, proj.s, wrap_angle(line.heading_at(proj.s) - center.heading).abs())
        })
        .min_by(|a, b| a.2.total_cmp(&b.2))
        .map(|(l, s, _)| (l, s))
}

/// Lanes the logged track drives through after `start`, following successor links: each later
/// logged centre that leaves the current lane is matched to a successor (or a successor's
/// successor, for short connectors) that contains it, smallest heading difference first. Logged
/// positions that match no successor (lane changes, off-map driving) are skipped.
fn logged_lane_sequence(map: &Map, start: LaneId, centers: impl Iterator<Item = Pose>) -> Vec<LaneId> {
    let mut current = start;
    let mut out = Vec::new();
    for c in centers {
        let p = c.point();
        if map.lane(current).contains(p) {
            continue;
        }
        let mut best: Option<(Vec<LaneId>, f64)> = None;
        for &s1 in &map.lane(current).successors {
            let mut options = vec![vec![s1]];
            options.extend(map.lane(s1).successors.iter().map(|&s2| vec![s1, s2]));
            for chain in options {
                let Some(&last) = chain.last() else { continue };
                let lane = map.lane(last);
                if !lane.contains(p) {
                    continue;
                }
                let proj = lane.centerline.project(p);
                let err = wrap_angle(lane.centerline.heading_at(proj.s) - c.heading).abs();
                // One-link chains win ties over two-link ones (listed first, strict `<`).
                if best.as_ref().is_none_or(|(_, e)| err < *e) {
                    best = Some((chain, err));
                }
            }
        }
        if let Some((chain, _)) = best {
            current = *chain.last().unwrap_or(&current);
            out.extend(chain);
        }
    }
    out
}

/// One reactive vehicle.
#[derive(Debug, Clone)]
pub struct IdmAgent {
    /// Track id of the logged vehicle it was spawned from.
    pub id: u32,
    /// Box length (m).
    pub length: f64,
    /// Box width (m).
    pub width: f64,
    /// Path of box centres; progress 0 is its start.
    path: Polyline,
    /// Progress along `path` (m); may run past the end, poses use the clamped value.
    progress: f64,
    /// Speed along the path (m/s).
    velocity: f64,
    policy: IdmPolicy,
    /// The most recent lanes appended to the path (the last is the end segment).
    route: VecDeque<LaneId>,
    /// Logged lanes still to append, in order.
    planned: VecDeque<LaneId>,
    /// Its entry in the occupancy map: the snapped box at spawn, then the projected footprint.
    occupancy: Shape,
    /// Lowest target speed (m/s): the logged-speed floor of recorded scenarios, else 0.
    speed_floor: f64,
    /// Target speed over the speed limit (1 but for drawn traffic drivers).
    speed_factor: f64,
    /// Discretionary lane changes (traffic drivers on generated scenarios), else `None`.
    lane_change: Option<LaneChangeStyle>,
    /// Time since the last lane change (s).
    since_lane_change: f64,
    /// The step, modulo [`lane_change::DECISION_EVERY`], at which this driver weighs a lane
    /// change: drivers are staggered so that the cost spreads over the steps.
    decision_phase: u64,
}

impl IdmAgent {
    /// Progress along the current path (m); may exceed the path length.
    pub fn progress(&self) -> f64 {
        self.progress
    }

    /// Speed along the path (m/s), never negative.
    pub fn velocity(&self) -> f64 {
        self.velocity
    }

    /// The most recent lanes appended to the path, oldest first (at most
    /// [`IdmAgentsConfig::max_route_len`]; the last is the lane the path ends on).
    pub fn route(&self) -> impl Iterator<Item = LaneId> + '_ {
        self.route.iter().copied()
    }

    fn bounded_progress(&self) -> f64 {
        self.progress.clamp(0.0, self.path.length())
    }

    /// Box-centre pose.
    pub fn pose(&self) -> Pose {
        self.path.pose_at(self.bounded_progress())
    }

    /// Bounding box at [`IdmAgent::pose`].
    pub fn footprint(&self) -> OrientedBox {
        OrientedBox::new(self.pose(), self.length, self.width)
    }

    /// Path length left ahead of the box centre (m); negative once the agent has run past the end.
    pub fn progress_to_go(&self) -> f64 {
        self.path.length() - self.progress
    }

    /// The path from the box centre to its end (global frame).
    pub fn path_to_go(&self) -> Polyline {
        self.path.substring(self.bounded_progress(), self.path.length())
    }

    /// The agent as a VEHICLE observation: box-centre pose, velocity along the heading in the global
    /// frame.
    pub fn tracked_object(&self) -> TrackedObject {
        let pose = self.pose();
        let (s, c) = pose.heading.sin_cos();
        TrackedObject {
            id: self.id,
            kind: AgentKind::Vehicle,
            state: AgentState { center: pose, velocity: [self.velocity * c, self.velocity * s] },
            length: self.length,
            width: self.width,
        }
    }

    /// Box plus the path ahead over the headway distance, buffered by half the width.
    fn projected_footprint(&self) -> Shape {
        let len = self.path.length();
        let start = (self.progress - self.length / 2.0).clamp(0.0, len);
        let end = (self.progress + self.length / 2.0 + self.velocity * self.policy.params.headway_time).clamp(0.0, len);
        Shape::corridor(&self.path.substring(start, end), self.width / 2.0, CapStyle::Flat)
            .union(Shape::from_box(&self.footprint()))
    }

    /// Changes lanes if MOBIL says so ([`lane_change::choose_lane`]): the path becomes the
    /// manoeuvre onto the new lane, whose lane the route then starts from. Returns whether it
    /// changed.
    #[allow(clippy::too_many_arguments)]
    fn consider_lane_change(
        &mut self,
        corridors: &mut lane_change::CorridorCache,
        map: &Map,
        style: LaneChangeStyle,
        leader: &IdmLeader,
        users: &[RoadUser],
        me: usize,
        default: &IdmPolicy,
    ) -> bool {
        let pose = self.pose();
        let Some(lane) = self.route.iter().rev().copied().find(|&l| map.lane(l).contains(pose.point())) else {
            return false;
        };
        let s = map.lane(lane).centerline.project(pose.point()).s;
        let user = RoadUser {
            pose,
            speed: self.velocity,
            length: self.length,
            width: self.width,
            is_ego: false,
            vulnerable: false,
            policy: Some(self.policy),
        };
        let current = self.policy.acceleration(self.velocity, leader);
        let Some(target) =
            lane_change::choose_lane(corridors, map, lane, s, &user, style, &self.policy, current, users, me, default)
        else {
            return false;
        };
        tracing::debug!(agent = self.id, from = lane, to = target, speed = self.velocity, "lane change");
        self.path = lane_change::manoeuvre_path(map, target, &pose, self.velocity);
        self.progress = 0.0;
        self.route.clear();
        self.route.push_back(target);
        self.planned.clear();
        self.since_lane_change = 0.0;
        true
    }

    fn push_route(&mut self, lane: LaneId, max_len: usize) {
        self.route.push_back(lane);
        while self.route.len() > max_len.max(1) {
            self.route.pop_front();
        }
    }

    /// Extends the path while less than `minimum_path_length + target·headway` remains
    /// (nuPlan `plan_route`). The next lane is the next logged lane when there is one and it is
    /// a successor, else the lowest-curvature successor; only lanes the lights allow are taken,
    /// and if the logged next lane is not allowed the path is not extended this step.
    fn plan_route(&mut self, map: &Map, lights: &[(LaneId, SignalState)], cfg: &IdmAgentsConfig) {
        // Bounds the loop on maps with zero-length lanes in a cycle.
        const MAX_APPENDS_PER_STEP: usize = 32;
        for _ in 0..MAX_APPENDS_PER_STEP {
            let needed = cfg.minimum_path_length + self.policy.params.target_velocity * self.policy.params.headway_time;
            if self.progress_to_go() >= needed {
                break;
            }
            let Some(&end) = self.route.back() else { break };
            let successors = &map.lane(end).successors;
            let logged = self.planned.front().copied().filter(|l| successors.contains(l));
            let next = match logged {
                Some(l) => may_enter(map, l, lights).then_some(l),
                None => {
                    self.planned.clear();
                    successors
                        .iter()
                        .copied()
                        .filter(|&l| may_enter(map, l, lights))
                        .min_by(|&a, &b| start_curvature(map, a).total_cmp(&start_curvature(map, b)))
                }
            };
            let Some(next) = next else { break };
            if logged.is_some() {
                self.planned.pop_front();
            }
            self.path = self.path_to_go().extended(&map.lane(next).centerline);
            self.progress = 0.0;
            self.push_route(next, cfg.max_route_len);
        }
    }
}

/// Identifies what a leader search found.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Entry {
    Ego,
    Agent(usize),
    OpenLoop,
    StopLine,
}

/// The reactive vehicles of one scenario (nuPlan `IDMAgentManager` + builder).
#[derive(Debug, Clone)]
pub struct IdmAgents {
    agents: Vec<IdmAgent>,
    cfg: IdmAgentsConfig,
    /// Lane changes made so far.
    lane_changes: usize,
    /// Lane corridors for lane-change decisions, built once per lane.
    corridors: lane_change::CorridorCache,
    /// Steps taken, for the staggered lane-change decisions.
    steps: u64,
}

impl IdmAgents {
    /// Spawns agents from the VEHICLE tracks observed at iteration 0 (nuPlan
    /// `build_idm_agents_on_map_rails`): each is snapped onto its starting lane and dropped if it
    /// has none or if its snapped box collides with the ego, an open-loop object or an agent
    /// spawned before it. The initial speed is the track's speed.
    pub fn spawn(
        scenario: &Scenario,
        open_loop: &[TrackedObject],
        ego: &EgoState,
        vehicle: &VehicleParameters,
        cfg: IdmAgentsConfig,
    ) -> Self {
        let _span = tracing::debug_span!("idm_spawn").entered();
        let map = &scenario.map;
        let t0 = scenario.log_step(0);
        let mut taken: Vec<Shape> = open_loop.iter().map(|o| Shape::from_box(&o.footprint())).collect();
        taken.push(Shape::from_box(&ego.footprint(vehicle)));
        let mut agents = Vec::new();
        // Every vehicle at iteration 0 as logged, the expert ego included (id u32::MAX).
        let mut logged_vehicles: Vec<TrackedObject> =
            scenario.agents.iter().filter(|a| a.kind == AgentKind::Vehicle).filter_map(|a| a.object_at(t0)).collect();
        let ego_center = ego.center(vehicle);
        let (es, ec) = ego.rear_axle.heading.sin_cos();
        logged_vehicles.push(TrackedObject {
            id: u32::MAX,
            kind: AgentKind::Vehicle,
            state: AgentState { center: ego_center, velocity: [ego.velocity[0] * ec, ego.velocity[0] * es] },
            length: vehicle.length,
            width: vehicle.width,
        });
        let traffic = cfg.behaviour == AgentBehaviour::Traffic;
        let scenario_seed = crate::scenarios::fnv1a(&scenario.name);
        for track in scenario.agents.iter().filter(|a| a.kind == AgentKind::Vehicle) {
            if traffic && stands_through_log(track) {
                // Replayed as an object by the caller (`open_loop`).
                continue;
            }
            let Some(obj) = track.object_at(t0) else { continue };
            let Some((lane, s)) = starting_lane(map, &obj.state.center) else { continue };
            let path = map.lane(lane).centerline.clone();
            let snapped = OrientedBox::new(path.pose_at(s), obj.length, obj.width);
            let shape = Shape::from_box(&snapped);
            if taken.iter().any(|t| t.intersects(&shape)) {
                continue;
            }
            taken.push(shape.clone());
            let planned: VecDeque<LaneId> = if cfg.follow_logged_lanes {
                let later = track.states.iter().skip(t0 + 1).flatten().map(|st| st.center);
                logged_lane_sequence(map, lane, later).into()
            } else {
                VecDeque::new()
            };
            // Traffic drivers never aim below the speed they were logged at either: a driver
            // drawn slower than its log would be run into by a replayed expert.
            let speed_floor = match cfg.logged_speed_quantile {
                Some(q) if scenario.is_recorded() || traffic => logged_speed(track, q).unwrap_or(0.0),
                _ => 0.0,
            };
            let limit = map.lane(lane).speed_limit.unwrap_or(cfg.idm.target_velocity);
            let headway_time = match cfg.logged_headway_min {
                Some(min) if scenario.is_recorded() => {
                    logged_headway(&obj, &logged_vehicles, cfg.idm.min_gap_to_lead_agent)
                        .map_or(cfg.idm.headway_time, |h| h.clamp(min, cfg.idm.headway_time))
                }
                _ => cfg.idm.headway_time,
            };
            let mut idm = IdmParams { target_velocity: limit.max(speed_floor), headway_time, ..cfg.idm };
            let mut speed_factor = 1.0;
            let mut lane_change = None;
            if traffic && !scenario.is_recorded() {
                let style;
                (idm, speed_factor, style) = driver_draw(idm, scenario_seed ^ crate::scenarios::mix64(track.id as u64));
                lane_change = Some(style);
            }
            agents.push(IdmAgent {
                id: track.id,
                length: obj.length,
                width: obj.width,
                path,
                progress: s,
                velocity: obj.speed(),
                policy: IdmPolicy::new(idm),
                route: VecDeque::from([lane]),
                planned,
                occupancy: shape,
                speed_floor,
                speed_factor,
                lane_change,
                since_lane_change: 0.0,
                decision_phase: track.id as u64 % lane_change::DECISION_EVERY,
            });
        }
        tracing::debug!(agents = agents.len(), "spawned IDM agents");
        Self { agents, cfg, lane_changes: 0, corridors: Default::default(), steps: 0 }
    }

    /// Lane changes the agents have made so far ([`AgentBehaviour::Traffic`] only).
    pub fn lane_changes(&self) -> usize {
        self.lane_changes
    }

    /// Agents still in the simulation (those beyond [`IdmAgentsConfig::radius`] of the ego are
    /// dropped as they step).
    pub fn agents(&self) -> &[IdmAgent] {
        &self.agents
    }

    /// Every agent as a [`TrackedObject`], in agent order.
    pub fn objects(&self) -> Vec<TrackedObject> {
        self.agents.iter().map(IdmAgent::tracked_object).collect()
    }

    /// Advances every agent by `dt` (nuPlan `propagate_agents`). `ego` is the ego state at the
    /// step's start; `lights` and `open_loop` are those of the step's end. Agents are updated in
    /// order, so later agents see the updated footprints of earlier ones.
    pub fn step(
        &mut self,
        map: &Map,
        ego: &EgoState,
        vehicle: &VehicleParameters,
        lights: &[(LaneId, SignalState)],
        open_loop: &[TrackedObject],
        dt: f64,
    ) {
        let _span = tracing::trace_span!("idm_step", agents = self.agents.len()).entered();
        let ego_center = ego.center(vehicle);
        let radius = self.cfg.radius;
        self.agents.retain(|a| a.pose().distance_to(&ego_center) <= radius);

        let ego_shape = Shape::from_box(&ego.footprint(vehicle));
        let open_shapes: Vec<Shape> = open_loop.iter().map(|o| Shape::from_box(&o.footprint())).collect();
        let cfg = self.cfg;
        // Road users at the step's start, for lane-change decisions: the ego, the agents (index
        // i + 1), the replayed objects.
        let step = self.steps;
        self.steps += 1;
        let decides = |a: &IdmAgent| a.lane_change.is_some() && step % lane_change::DECISION_EVERY == a.decision_phase;
        let users: Vec<RoadUser> = if self.agents.iter().any(decides) {
            let ego_speed = ego.velocity[0].hypot(ego.velocity[1]);
            let ego_user = RoadUser {
                pose: ego_center,
                speed: ego_speed,
                length: vehicle.length,
                width: vehicle.width,
                is_ego: true,
                vulnerable: false,
                policy: None,
            };
            std::iter::once(ego_user)
                .chain(self.agents.iter().map(|a| RoadUser {
                    pose: a.pose(),
                    speed: a.velocity,
                    length: a.length,
                    width: a.width,
                    is_ego: false,
                    vulnerable: false,
                    policy: Some(a.policy),
                }))
                .chain(open_loop.iter().map(|o| RoadUser {
                    pose: o.state.center,
                    speed: o.speed(),
                    length: o.length,
                    width: o.width,
                    is_ego: false,
                    vulnerable: o.kind.is_vru(),
                    policy: None,
                }))
                .collect()
        } else {
            vec![]
        };
        for i in 0..self.agents.len() {
            self.agents[i].plan_route(map, lights, &cfg);
            let agent = &self.agents[i];
            let stop_lines: Vec<Shape> = agent
                .route()
                .filter(|&l| lights.iter().any(|(ll, s)| *ll == l && *s == SignalState::Red))
                .flat_map(|l| map.stop_lines.iter().filter(move |sl| sl.lane == l))
                .map(|sl| Shape::from_outline(&sl.outline))
                .collect();
            let corridor = Shape::corridor(&agent.path_to_go(), agent.width / 2.0, CapStyle::Flat);
            let entries = std::iter::once((Entry::Ego, &ego_shape))
                .chain(
                    self.agents
                        .iter()
                        .enumerate()
                        .filter(|(j, _)| *j != i)
                        .map(|(j, a)| (Entry::Agent(j), &a.occupancy)),
                )
                .chain(open_shapes.iter().map(|s| (Entry::OpenLoop, s)))
                .chain(stop_lines.iter().map(|s| (Entry::StopLine, s)));
            let nearest = entries
                .filter(|(_, s)| corridor.intersects(s))
                .map(|(e, s)| (e, agent.occupancy.distance(s)))
                .min_by(|a, b| a.1.total_cmp(&b.1));
            let heading = agent.pose().heading;
            let leader = match nearest {
                Some((entry, distance)) => {
                    let (speed, rel_heading) = match entry {
                        Entry::Ego => (ego.velocity[0].hypot(ego.velocity[1]), ego.rear_axle.heading - heading),
                        Entry::Agent(j) => (self.agents[j].velocity, self.agents[j].pose().heading - heading),
                        // nuPlan treats open-loop objects (pedestrians included) as static leaders.
                        Entry::OpenLoop | Entry::StopLine => (0.0, 0.0),
                    };
                    IdmLeader { progress: distance, velocity: speed * wrap_angle(rel_heading).cos(), length_rear: 0.0 }
                }
                None if cfg.open_map_edges
                    && agent.route.back().is_some_and(|&l| map.lane(l).successors.is_empty()) =>
                {
                    IdmLeader { progress: f64::INFINITY, velocity: 0.0, length_rear: 0.0 }
                }
                None => IdmLeader { progress: agent.progress_to_go(), velocity: 0.0, length_rear: agent.length / 2.0 },
            };
            let decide = decides(&self.agents[i]);
            let agent = &mut self.agents[i];
            agent.since_lane_change += dt;
            if let Some(style) = agent.lane_change
                && decide
                && agent.since_lane_change >= lane_change::COOLDOWN
                && agent.consider_lane_change(
                    &mut self.corridors,
                    map,
                    style,
                    &leader,
                    &users,
                    i + 1,
                    &IdmPolicy::new(cfg.idm),
                )
            {
                self.lane_changes += 1;
            }
            // The speed limit of the path's last lane becomes the target (nuPlan reads the end
            // segment, not the lane under the agent).
            if let Some(limit) = agent.route.back().and_then(|&l| map.lane(l).speed_limit)
                && limit > 0.0
            {
                agent.policy.params.target_velocity = (limit * agent.speed_factor).max(agent.speed_floor);
            }
            let (ds, v) = agent.policy.step(agent.velocity, &leader, dt);
            agent.progress += ds;
            agent.velocity = v;
            agent.occupancy = agent.projected_footprint();
        }
        if cfg.open_map_edges {
            // Driven off the map's edge: gone, as a logged track that ends there.
            self.agents.retain(|a| {
                a.progress <= a.path.length() || a.route.back().is_none_or(|&l| !map.lane(l).successors.is_empty())
            });
        }
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::map::{Lane, Roadblock, RoadblockKind, StopLine};

    fn vehicle(id: u32, x: f64, y: f64, v: f64) -> TrackedObject {
        TrackedObject {
            id,
            kind: AgentKind::Vehicle,
            state: AgentState { center: Pose::new(x, y, 0.0), velocity: [v, 0.0] },
            length: 4.0,
            width: 2.0,
        }
    }

    #[test]
    fn logged_headway_reads_the_gap_to_the_leader_in_lane() {
        let me = vehicle(1, 0.0, 0.0, 10.0);
        // Leader 15 m ahead (centre to centre), 4 m boxes: gap 11 m, less 1 m jam, at 10 m/s.
        let others = [vehicle(2, 15.0, 0.3, 10.0), vehicle(3, 8.0, 3.7, 10.0), vehicle(4, -10.0, 0.0, 10.0)];
        let h = logged_headway(&me, &others, 1.0).unwrap();
        assert!((h - 1.0).abs() < 1e-9, "{h}");
        // No leader in its lane, or standing still: no headway.
        assert!(logged_headway(&me, &others[1..], 1.0).is_none());
        assert!(logged_headway(&vehicle(1, 0.0, 0.0, 0.5), &others, 1.0).is_none());
    }

    #[test]
    fn logged_speed_quantile_of_a_track() {
        let states: Vec<Option<AgentState>> = (0..11)
            .map(|i| Some(AgentState { center: Pose::new(0.0, 0.0, 0.0), velocity: [i as f64, 0.0] }))
            .chain([None])
            .collect();
        let track = crate::scenario::AgentTrack { id: 1, kind: AgentKind::Vehicle, length: 4.0, width: 2.0, states };
        assert_eq!(logged_speed(&track, 0.9), Some(9.0));
        assert_eq!(logged_speed(&track, 1.0), Some(10.0));
    }

    #[test]
    fn idm_free_road_and_following() {
        let policy = IdmPolicy::new(IdmParams::default());
        let far = IdmLeader { progress: 1e6, velocity: 0.0, length_rear: 0.0 };
        // At rest, free road: full acceleration.
        assert!((policy.acceleration(0.0, &far) - 1.0).abs() < 1e-9);
        // At the target speed, free road: zero.
        let far_moving = IdmLeader { velocity: 10.0, ..far };
        assert!(policy.acceleration(10.0, &far_moving).abs() < 1e-9);
        // Closing fast on a stopped leader: clipped braking.
        let close = IdmLeader { progress: 5.0, velocity: 0.0, length_rear: 0.0 };
        let (ds, v) = policy.step(8.0, &close, 0.1);
        assert!((ds - 0.8).abs() < 1e-12 && (v - 7.8).abs() < 1e-12);
        // Speed never goes negative.
        let touching = IdmLeader { progress: 0.5, ..close };
        let (_, v) = policy.step(0.05, &touching, 1.0);
        assert_eq!(v, 0.0);
    }

    /// A straight road along +x from x = 0 to 200 with lane 0 (0..100) then connector 1
    /// (100..110, signalised, with a stop line at its entry) then lane 2 (110..200).
    pub(crate) fn straight_road() -> Map {
        let mk = |id: LaneId, kind, x0: f64, x1: f64| {
            let c = Polyline::new((0..=((x1 - x0) as usize)).map(|k| [x0 + k as f64, 0.0]).collect());
            Lane::new(id, kind, id, c.clone(), c.offset(1.75), c.offset(-1.75), Some(15.0))
        };
        let mut lanes = vec![
            mk(0, LaneKind::Lane, 0.0, 100.0),
            mk(1, LaneKind::Connector, 100.0, 110.0),
            mk(2, LaneKind::Lane, 110.0, 200.0),
        ];
        lanes[0].successors = vec![1];
        lanes[1].predecessors = vec![0];
        lanes[1].successors = vec![2];
        lanes[1].signalized = true;
        lanes[2].predecessors = vec![1];
        let roadblocks = (0..3)
            .map(|id| Roadblock {
                id,
                kind: if id == 1 { RoadblockKind::Connector } else { RoadblockKind::Roadblock },
                lanes: vec![id],
                successors: if id < 2 { vec![id + 1] } else { vec![] },
                predecessors: if id > 0 { vec![id - 1] } else { vec![] },
                intersection: None,
            })
            .collect();
        let mut map = Map::default();
        map.lanes = lanes;
        map.roadblocks = roadblocks;
        map.stop_lines = vec![StopLine {
            id: 0,
            outline: vec![[99.5, -1.75], [100.0, -1.75], [100.0, 1.75], [99.5, 1.75]],
            lane: 1,
        }];
        map.validate().expect("test map is valid");
        map
    }

    fn agent_on(map: &Map, x: f64, v: f64) -> IdmAgent {
        let path = map.lane(0).centerline.clone();
        let pose = path.pose_at(x);
        IdmAgent {
            id: 7,
            length: 4.5,
            width: 2.0,
            path,
            progress: x,
            velocity: v,
            policy: IdmPolicy::new(IdmParams { target_velocity: 15.0, ..IdmParams::default() }),
            route: VecDeque::from([0]),
            planned: VecDeque::new(),
            occupancy: Shape::from_box(&OrientedBox::new(pose, 4.5, 2.0)),
            speed_floor: 0.0,
            speed_factor: 1.0,
            lane_change: None,
            since_lane_change: 0.0,
            decision_phase: 0,
        }
    }

    fn run_agent(
        map: &Map,
        agent: IdmAgent,
        ego: EgoState,
        lights: &[(LaneId, SignalState)],
        steps: usize,
    ) -> IdmAgents {
        let mut agents = IdmAgents {
            agents: vec![agent],
            cfg: IdmAgentsConfig::default(),
            lane_changes: 0,
            corridors: Default::default(),
            steps: 0,
        };
        for _ in 0..steps {
            agents.step(map, &ego, &VehicleParameters::PACIFICA, lights, &[], 0.1);
        }
        agents
    }

    #[test]
    fn agent_stops_behind_stationary_ego() {
        let map = straight_road();
        let veh = VehicleParameters::PACIFICA;
        // Ego parked with its rear axle at x = 60 (rear bumper at 58.873).
        let ego = EgoState { rear_axle: Pose::new(60.0, 0.0, 0.0), ..Default::default() };
        let agents = run_agent(&map, agent_on(&map, 20.0, 8.0), ego, &[], 300);
        let a = &agents.agents()[0];
        assert!(a.velocity() < 0.05, "speed {}", a.velocity());
        let gap = ego.footprint(&veh).center.x - veh.length / 2.0 - (a.pose().x + a.length / 2.0);
        assert!(gap > 0.5 && gap < 5.0, "gap {gap}");
        assert!(!a.footprint().intersects(&ego.footprint(&veh)));
    }

    #[test]
    fn a_path_ending_at_the_map_edge_is_open_road_unless_configured_as_nuplan() {
        let map = straight_road();
        // Lane 2 (110..200) has no successor: the map's edge.
        let on_last = |x: f64| {
            let mut a = agent_on(&map, 0.0, 12.0);
            a.path = map.lane(2).centerline.clone();
            a.progress = x - 110.0;
            a.route = VecDeque::from([2]);
            a
        };
        let ego = EgoState { rear_axle: Pose::new(150.0, 30.0, 0.0), ..Default::default() };
        let lights = [(1, SignalState::Green)];
        let open = run_agent(&map, on_last(150.0), ego, &lights, 25);
        let a = &open.agents()[0];
        assert!(a.velocity() >= 12.0, "open edge: {} m/s", a.velocity());
        // Driven past the edge: removed.
        let gone = run_agent(&map, on_last(150.0), ego, &lights, 60);
        assert!(gone.agents().is_empty());
        // nuPlan's rule: the end of the path is a stop.
        let mut closed = IdmAgents {
            agents: vec![on_last(150.0)],
            cfg: IdmAgentsConfig { open_map_edges: false, ..IdmAgentsConfig::default() },
            lane_changes: 0,
            corridors: Default::default(),
            steps: 0,
        };
        for _ in 0..25 {
            closed.step(&map, &ego, &VehicleParameters::PACIFICA, &lights, &[], 0.1);
        }
        assert!(closed.agents()[0].velocity() < 11.0, "{}", closed.agents()[0].velocity());
    }

    #[test]
    fn agent_stops_at_red_light_and_goes_on_green() {
        let map = straight_road();
        // Ego parked off the road, within the 100 m radius.
        let ego = EgoState { rear_axle: Pose::new(80.0, 30.0, 0.0), ..Default::default() };
        let red = [(1, SignalState::Red)];
        let agents = run_agent(&map, agent_on(&map, 60.0, 8.0), ego, &red, 300);
        let a = &agents.agents()[0];
        assert!(a.velocity() < 0.05, "speed {}", a.velocity());
        // Red when the path needed extending: the path ends at the connector, the agent stops
        // before its end.
        let front = a.pose().x + a.length / 2.0;
        assert!(front < 100.0 && front > 95.0, "front at {front}");
        assert_eq!(a.route().collect::<Vec<_>>(), vec![0]);

        // Green long enough to take the connector into the route, then red: the connector's stop
        // line (99.5..100) becomes the leader.
        let mut agents = run_agent(&map, agent_on(&map, 60.0, 8.0), ego, &[(1, SignalState::Green)], 1);
        assert!(agents.agents()[0].route().any(|l| l == 1));
        for _ in 0..300 {
            agents.step(&map, &ego, &VehicleParameters::PACIFICA, &red, &[], 0.1);
        }
        let a = &agents.agents()[0];
        let front = a.pose().x + a.length / 2.0;
        assert!(a.velocity() < 0.05 && front < 99.5 && front > 96.0, "front at {front}, v {}", a.velocity());

        let green = [(1, SignalState::Green)];
        for _ in 0..100 {
            agents.step(&map, &ego, &VehicleParameters::PACIFICA, &green, &[], 0.1);
        }
        let a = &agents.agents()[0];
        assert!(a.pose().x > 105.0, "x {}", a.pose().x);
        assert!(a.route().any(|l| l == 1));
    }

    #[test]
    fn agents_beyond_radius_are_removed() {
        let map = straight_road();
        let ego = EgoState { rear_axle: Pose::new(190.0, 0.0, 0.0), ..Default::default() };
        let agents = run_agent(&map, agent_on(&map, 20.0, 0.0), ego, &[], 1);
        assert!(agents.agents().is_empty());
    }

    #[test]
    fn logged_lanes_follow_successors() {
        let map = straight_road();
        let centers = (0..40).map(|k| Pose::new(90.0 + k as f64, 0.0, 0.0));
        assert_eq!(logged_lane_sequence(&map, 0, centers), vec![1, 2]);
        assert_eq!(starting_lane(&map, &Pose::new(50.0, 0.3, 0.1)).map(|(l, _)| l), Some(0));
        assert_eq!(starting_lane(&map, &Pose::new(50.0, 5.0, 0.0)), None);
    }
}
