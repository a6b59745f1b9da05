//! One generator per scenario type: each draws a road, the expert's situation and background
//! traffic from the random stream, rolls the world out and assembles a [`Scenario`].
//!
//! Timing: the defining situation is aimed at nuPlan's tagged instant, [`TAG_TIME`] = 3 s after
//! iteration 0 (nuPlan's −3 s extraction offset), and must show up inside the classifier's
//! window (iterations 0..=50). Generators do not guarantee the type; [`super::generate`] keeps
//! only candidates that pass the classifier.

use super::driver::{ExpertParams, IdmParams, LateralPlan};
use super::roads::{
    ArmSpec, BuiltIntersection, Corridor, CorridorSpec, IntersectionSpec, LANE_WIDTH, LAYBY_DEPTH, MapBuilder,
    Movement, Piece, SIDEWALK_OFFSET, build_corridor, build_intersection, cross_arms, smooth_pose,
};
use super::traffic::{Model, Pedestrian, Phase, ScriptedStop, SignalProgram, StaticObject, Vehicle, World};
use super::{DT, LOG_LEN, NUM_ITERATIONS, T0_INDEX, TAG_OFFSET_ITERATIONS};
use crate::geometry::{Polyline, Pose};
use crate::map::{LaneId, Map, RoadblockId};
use crate::scenario::{FORMAT_VERSION, Scenario, ScenarioSource, ScenarioType};
use crate::state::{AgentKind, SignalState};
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use std::f64::consts::PI;

/// Log time of the tagged instant (s): t0 plus nuPlan's 3 s extraction offset.
pub const TAG_TIME: f64 = (T0_INDEX + TAG_OFFSET_ITERATIONS) as f64 * DT;
/// Log time of iteration 0 (s).
pub const T0_TIME: f64 = T0_INDEX as f64 * DT;
/// Log duration (s).
#[cfg(test)]
const LOG_TIME: f64 = LOG_LEN as f64 * DT;
pub(super) const MPH: f64 = 0.44704;
/// Pedestrian box size (m).
pub(super) const PED_SIZE: f64 = 0.6;

/// Log times (s) at which the hidden pedestrian of a harder variant may step out: after the
/// tag window, so that the type's defining situation is the one the classifier saw.
const HARD_EVENT_TIMES: (f64, f64) = (T0_TIME + 5.5, T0_TIME + 11.0);

/// Log times (s) at which the expert of a lane-closure variant begins its lane change: early
/// in the run, so that a planner that keeps its lane meets the cones with most of the run to go.
/// The types that carry it (a lead close ahead, fast driving) show their situation from t0 on.
const CLOSURE_TIMES: (f64, f64) = (T0_TIME + 1.0, T0_TIME + 4.0);

/// The right sidewalk's lateral offset: beyond the kerb-side bay of a harder variant.
fn right_sidewalk(ctx: &Ctx, c: &Corridor) -> f64 {
    if ctx.hard && c.pudo.is_some() {
        c.forward_edge() - super::roads::LAYBY_DEPTH - 1.5
    } else {
        c.forward_edge() - SIDEWALK_OFFSET
    }
}

/// Random draws and id bookkeeping for one candidate.
pub struct Ctx {
    pub rng: ChaCha8Rng,
    next_id: u32,
    pub notes: Vec<String>,
    /// Settings of the long-tail generators.
    pub long_tail: super::longtail_config::LongTailConfig,
    /// Draw the harder variant of the type where it has one (seeds with
    /// [`super::HARD_VARIANT_SEED_BIT`]).
    pub hard: bool,
}

impl Ctx {
    pub fn new(rng: ChaCha8Rng) -> Self {
        Self { rng, next_id: 1, notes: vec![], long_tail: Default::default(), hard: false }
    }

    /// Uniform draw from a configured range.
    pub(super) fn within(&mut self, r: [f64; 2]) -> f64 {
        self.u(r[0], r[1])
    }

    pub(super) fn u(&mut self, lo: f64, hi: f64) -> f64 {
        if hi > lo { self.rng.random_range(lo..hi) } else { lo }
    }

    pub(super) fn chance(&mut self, p: f64) -> bool {
        self.rng.random_bool(p.clamp(0.0, 1.0))
    }

    /// Uniform integer in `lo..=hi`.
    pub(super) fn int(&mut self, lo: usize, hi: usize) -> usize {
        if hi > lo { self.rng.random_range(lo..=hi) } else { lo }
    }

    pub(super) fn id(&mut self) -> u32 {
        let id = self.next_id;
        self.next_id += 1;
        id
    }

    pub(super) fn pick<T: Copy>(&mut self, xs: &[T]) -> T {
        xs[self.int(0, xs.len() - 1)]
    }

    /// Passenger car or van dimensions (length, width).
    pub(super) fn car(&mut self) -> (f64, f64) {
        if self.chance(0.15) { (self.u(5.2, 6.2), self.u(2.0, 2.15)) } else { (self.u(4.3, 5.1), self.u(1.8, 2.0)) }
    }

    pub(super) fn idm(&mut self, v_des: f64) -> IdmParams {
        IdmParams {
            v_des,
            a_max: self.u(0.8, 1.5),
            b_comf: self.u(1.8, 2.5),
            headway: self.u(1.0, 1.8),
            min_gap: self.u(1.5, 2.5),
        }
    }

    pub(super) fn expert(&mut self, v_des: f64) -> ExpertParams {
        ExpertParams {
            idm: IdmParams {
                v_des,
                a_max: self.u(1.0, 1.6),
                b_comf: self.u(1.6, 2.4),
                headway: self.u(1.0, 1.6),
                min_gap: self.u(1.5, 2.0),
            },
            lat_accel_max: self.u(1.6, 2.2),
            stop_decel: self.u(1.0, 1.6),
            stop_gap: self.u(2.2, 3.5),
            jerk: self.u(2.0, 3.5),
            decel_limit: 3.5,
        }
    }

    pub(super) fn speed_limit(&mut self, mph: &[f64]) -> f64 {
        self.pick(mph) * MPH
    }

    pub(super) fn note(&mut self, s: String) {
        self.notes.push(s);
    }
}

/// A map and world ready to be rolled out.
pub struct Draft {
    pub map: Map,
    pub world: World,
    pub notes: Vec<String>,
}

/// The event a nuPlan type's harder variant ([`Ctx::hard`]) adds to its scene.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum HardVariant {
    /// A pedestrian hidden in front of a car parked at the kerb steps out ahead of the expert
    /// ([`super::longtail::hidden_pedestrian_steps_out`]).
    HiddenPedestrian,
    /// Cones close the expert's lane ahead and it changes lanes through a gap
    /// ([`super::longtail::lane_closed_ahead`]).
    LaneClosedAhead,
}

/// The harder variant of type `ty`, if it has one.
pub fn hard_variant(ty: ScenarioType) -> Option<HardVariant> {
    match ty {
        ScenarioType::TraversingPickupDropoff | ScenarioType::ChangingLane => Some(HardVariant::HiddenPedestrian),
        ScenarioType::HighMagnitudeSpeed | ScenarioType::BehindLongVehicle | ScenarioType::FollowingLaneWithLead => {
            Some(HardVariant::LaneClosedAhead)
        }
        _ => None,
    }
}

/// Builds a candidate scenario of type `ty` from the random stream.
pub fn build(ty: ScenarioType, ctx: &mut Ctx) -> Result<Draft, String> {
    match ty {
        ScenarioType::StartingLeftTurn => intersection_traversal(ctx, Movement::Left),
        ScenarioType::StartingRightTurn => intersection_traversal(ctx, Movement::Right),
        ScenarioType::StartingStraightTrafficLightIntersectionTraversal => {
            intersection_traversal(ctx, Movement::Straight)
        }
        ScenarioType::StoppingWithLead => stopping_with_lead(ctx),
        ScenarioType::HighLateralAcceleration => high_lateral_acceleration(ctx),
        ScenarioType::HighMagnitudeSpeed => high_magnitude_speed(ctx),
        ScenarioType::LowMagnitudeSpeed => low_magnitude_speed(ctx),
        ScenarioType::TraversingPickupDropoff => traversing_pickup_dropoff(ctx),
        ScenarioType::WaitingForPedestrianToCross => waiting_for_pedestrian(ctx),
        ScenarioType::BehindLongVehicle => behind_long_vehicle(ctx),
        ScenarioType::StationaryInTraffic => stationary_in_traffic(ctx),
        ScenarioType::NearMultipleVehicles => near_multiple_vehicles(ctx),
        ScenarioType::ChangingLane => changing_lane(ctx),
        ScenarioType::FollowingLaneWithLead => following_lane_with_lead(ctx),
        ScenarioType::LaneClosure => super::longtail::lane_blockage(ctx, super::longtail::Blockage::Cones),
        ScenarioType::ConstructionZone => super::longtail::lane_blockage(ctx, super::longtail::Blockage::Construction),
        ScenarioType::AccidentSite => super::longtail::lane_blockage(ctx, super::longtail::Blockage::Accident),
        ScenarioType::OvertakeBrokenDownVehicle => super::longtail::overtake_broken_down_vehicle(ctx),
        ScenarioType::JaywalkerBehindParkedVehicle => super::longtail::jaywalker_behind_parked_vehicle(ctx),
        ScenarioType::UnprotectedLeftDenseTraffic => super::longtail::unprotected_left_dense_traffic(ctx),
    }
}

/// Rolls a draft out and assembles the scenario.
pub fn assemble(ty: ScenarioType, seed: u64, draft: Draft) -> Result<Scenario, String> {
    let Draft { map, world, notes } = draft;
    let roll = world.rollout(&map, LOG_LEN, DT).map_err(|e| e.to_string())?;
    let ego = world.ego_states(&roll.vehicles[0], DT);
    let agents = world.agent_tracks(&roll, LOG_LEN);
    let traffic_lights = world.light_tracks(LOG_LEN, DT);
    let mut route_roadblocks: Vec<RoadblockId> = vec![];
    let ego_path = &world.paths[world.vehicles[0].path];
    for &l in &ego_path.lanes {
        let rb = map.lanes[l].roadblock;
        if route_roadblocks.last() != Some(&rb) {
            route_roadblocks.push(rb);
        }
    }
    Ok(Scenario {
        format_version: FORMAT_VERSION,
        name: super::scenario_name(ty, seed),
        source: ScenarioSource::Generated { seed },
        scenario_type: Some(ty),
        dt: DT,
        t0_index: T0_INDEX,
        num_iterations: NUM_ITERATIONS,
        map,
        ego,
        agents,
        traffic_lights,
        route_roadblocks,
        notes,
        commands: vec![],
        ego_vehicle: None,
    })
}

/// Options for a street layout.
pub(super) struct StreetOpts {
    pub(super) forward: (usize, usize),
    pub(super) backward: (usize, usize),
    pub(super) limits_mph: &'static [f64],
    /// Minimum curve radius of gentle bends (m); `None` for a straight street.
    pub(super) bend_radius: Option<f64>,
    pub(super) length: f64,
}

pub(super) fn street_spec(ctx: &mut Ctx, o: &StreetOpts) -> CorridorSpec {
    let forward_lanes = ctx.int(o.forward.0, o.forward.1);
    let backward_lanes = ctx.int(o.backward.0, o.backward.1);
    let speed_limit = ctx.speed_limit(o.limits_mph);
    let mut pieces = vec![];
    match o.bend_radius {
        Some(r_min) if ctx.chance(0.6) => {
            let first = ctx.u(0.25, 0.5) * o.length;
            let radius = ctx.u(r_min, 2.5 * r_min);
            let angle = ctx.u(0.1, 0.35) * if ctx.chance(0.5) { 1.0 } else { -1.0 };
            let ramp = ctx.u(30.0, 50.0);
            pieces.push(Piece::Straight(first));
            pieces.push(Piece::Curve { radius, angle, ramp });
            let used = first + angle.abs() * radius + ramp;
            pieces.push(Piece::Straight((o.length - used).max(100.0)));
        }
        _ => pieces.push(Piece::Straight(o.length)),
    }
    let heading = ctx.u(-PI, PI);
    CorridorSpec {
        start: Pose::new(0.0, 0.0, heading),
        pieces,
        forward_lanes,
        backward_lanes,
        speed_limit,
        crosswalk_at: None,
        pudo: None,
    }
}

/// Places a platoon on `path` with centres from `s_hi` down to `s_lo`, at speed `v` with
/// desired speed `v_des`; headways are drawn per vehicle and scaled by `spacing`.
#[allow(clippy::too_many_arguments)]
pub(super) fn platoon(
    ctx: &mut Ctx,
    world: &mut World,
    path: usize,
    s_lo: f64,
    s_hi: f64,
    v: f64,
    v_des: f64,
    spacing: (f64, f64),
) -> Vec<usize> {
    platoon_tuned(ctx, world, path, s_lo, s_hi, v, v_des, spacing, |_, _| {})
}

/// [`platoon`] whose drivers' IDM parameters are adjusted by `tune` before their initial gaps
/// are drawn, so that every car starts at the gap its own parameters ask for.
#[allow(clippy::too_many_arguments)]
fn platoon_tuned(
    ctx: &mut Ctx,
    world: &mut World,
    path: usize,
    s_lo: f64,
    s_hi: f64,
    v: f64,
    v_des: f64,
    spacing: (f64, f64),
    tune: impl Fn(&mut Ctx, &mut IdmParams),
) -> Vec<usize> {
    let mut out = vec![];
    let mut rear = s_hi + 2.5;
    loop {
        let (len, wid) = ctx.car();
        let draw = ctx.u(0.9, 1.05);
        let mut p = ctx.idm(v_des * draw);
        tune(ctx, &mut p);
        let gap = (p.min_gap + v * p.headway) * ctx.u(spacing.0, spacing.1);
        let s = rear - gap - len / 2.0;
        if s < s_lo {
            break;
        }
        let id = ctx.id();
        world.vehicles.push(Vehicle::new(id, AgentKind::Vehicle, len, wid, path, s, v, Model::Idm(p)));
        out.push(world.vehicles.len() - 1);
        rear = s - len / 2.0;
    }
    out
}

/// Places a standing queue on `path` whose head's front bumper is at `head_front`, extending
/// back to `s_lo`; the head holds until `release` and every car keeps its initial gap.
pub(super) fn standing_queue(
    ctx: &mut Ctx,
    world: &mut World,
    path: usize,
    head_front: f64,
    s_lo: f64,
    release: f64,
) -> Vec<usize> {
    let mut out = vec![];
    let mut rear = head_front;
    let mut first = true;
    loop {
        let (len, wid) = ctx.car();
        let gap = if first { 0.0 } else { ctx.u(1.8, 3.0) };
        let s = rear - gap - len / 2.0;
        if s - len / 2.0 < s_lo {
            break;
        }
        let mut p = ctx.idm(10.0);
        if !first {
            // A standing IDM driver creeps unless its standstill gap equals its current gap.
            p.min_gap = gap;
        }
        let id = ctx.id();
        let mut v = Vehicle::new(id, AgentKind::Vehicle, len, wid, path, s, 0.0, Model::Idm(p));
        if first {
            v.stops.push(ScriptedStop { s: head_front + 0.05, until: release });
        }
        world.vehicles.push(v);
        out.push(world.vehicles.len() - 1);
        rear = s - len / 2.0;
        first = false;
    }
    out
}

/// Adds pedestrians on the sidewalks, cyclists on the right shoulder and static objects on
/// the left kerb of a street, each with some probability.
pub(super) fn street_extras(
    ctx: &mut Ctx,
    world: &mut World,
    c: &Corridor,
    map: &Map,
    right_sidewalk: f64,
    cyclists: bool,
) {
    let len = c.axis.length();
    let n_peds = ctx.int(0, 4);
    for _ in 0..n_peds {
        let offset = if ctx.chance(0.5) { right_sidewalk } else { c.backward_edge() + SIDEWALK_OFFSET };
        let line = c.parallel(offset);
        let s0 = ctx.u(20.0, len - 60.0);
        let walk = ctx.u(30.0, 50.0);
        let mut sub = line.substring(s0, s0 + walk);
        if ctx.chance(0.5) {
            sub = Polyline::new(sub.points().iter().rev().copied().collect());
        }
        let speed = ctx.u(1.0, 1.6);
        let start = ctx.u(0.0, 5.0);
        let id = ctx.id();
        world.pedestrians.push(Pedestrian { id, path: sub, speed, start, size: PED_SIZE, jaywalks: false });
    }
    if cyclists && ctx.chance(0.35) {
        let j = c.forward.len() - 1;
        let path = world.path(map, &c.forward[j]);
        let id = ctx.id();
        let v = ctx.u(3.5, 6.0);
        let p = IdmParams { v_des: v, a_max: 0.8, b_comf: 1.5, headway: 1.0, min_gap: 1.0 };
        let s0 = ctx.u(20.0, 200.0);
        let mut bike = Vehicle::new(id, AgentKind::Bicycle, 1.8, 0.7, path, s0, v, Model::Idm(p));
        bike.lateral = LateralPlan::constant(-(LANE_WIDTH / 2.0 + 1.0));
        bike.interacts = false;
        world.vehicles.push(bike);
    }
    if ctx.chance(0.3) {
        let n = ctx.int(2, 5);
        let s0 = ctx.u(60.0, len - 80.0);
        let barrier = ctx.chance(0.4);
        for k in 0..n {
            let s = s0 + k as f64 * ctx.u(3.0, 5.0);
            let base = smooth_pose(&c.axis, s);
            let lat = c.backward_edge() + ctx.u(0.6, 1.0);
            let q = base.point_to_global([0.0, lat]);
            let (kind, l, w) =
                if barrier { (AgentKind::Barrier, 2.0, 0.5) } else { (AgentKind::TrafficCone, 0.4, 0.4) };
            let id = ctx.id();
            world.objects.push(StaticObject {
                id,
                kind,
                pose: Pose::new(q[0], q[1], base.heading),
                length: l,
                width: w,
            });
        }
    }
}

/// Background traffic on the backward lanes and on forward lanes other than `ego_lane`.
pub(super) const SAME_DIRECTION_BEHIND: f64 = 120.0;
pub(super) const SAME_DIRECTION_AHEAD: f64 = 250.0;

/// Same-direction traffic is placed within [`SAME_DIRECTION_BEHIND`] behind to
/// [`SAME_DIRECTION_AHEAD`] ahead of the expert's start `ego_s` (it moves along with the
/// expert); oncoming traffic along the whole street (it sweeps past).
pub(super) fn background_lanes(
    ctx: &mut Ctx,
    world: &mut World,
    map: &Map,
    c: &Corridor,
    ego_lane: Option<usize>,
    ego_s: f64,
    density: f64,
) {
    let len = c.axis.length();
    let limit = c.spec.speed_limit;
    let lanes: Vec<(bool, usize)> =
        (0..c.forward.len()).map(|j| (true, j)).chain((0..c.backward.len()).map(|j| (false, j))).collect();
    for (fwd, j) in lanes {
        if fwd && Some(j) == ego_lane {
            continue;
        }
        let chain = if fwd { &c.forward[j] } else { &c.backward[j] };
        let path = world.path(map, chain);
        let v = limit * ctx.u(0.6, 0.95);
        let sparse = 1.0 / density.max(0.1);
        let v_des = limit * ctx.u(0.8, 1.0);
        let (lo, hi) = if fwd {
            ((ego_s - SAME_DIRECTION_BEHIND).max(5.0), (ego_s + SAME_DIRECTION_AHEAD).min(len - 30.0))
        } else {
            (5.0, len - 30.0)
        };
        let spread = if fwd { (1.0 * sparse, 3.0 * sparse) } else { (2.0 * sparse, 5.0 * sparse) };
        platoon(ctx, world, path, lo, hi, v, v_des, spread);
    }
}

pub(super) fn ego_vehicle(world: &mut World, path: usize, s0: f64, v0: f64, p: ExpertParams) {
    let vp = crate::state::VehicleParameters::PACIFICA;
    let ego = Vehicle::new(0, AgentKind::Vehicle, vp.length, vp.width, path, s0, v0, Model::Expert(p));
    world.vehicles.insert(0, ego);
}

/// Removes vehicles (other than the ego at index 0) overlapping the ego's initial box region
/// along the same path.
pub(super) fn clear_around(world: &mut World, path: usize, s_lo: f64, s_hi: f64) {
    let keep: Vec<bool> = world
        .vehicles
        .iter()
        .enumerate()
        .map(|(i, v)| i == 0 || v.path != path || v.s0 + v.length / 2.0 < s_lo || v.s0 - v.length / 2.0 > s_hi)
        .collect();
    let mut it = keep.iter();
    world.vehicles.retain(|_| *it.next().unwrap_or(&true));
}

pub(super) fn finish(ctx: &mut Ctx, b: MapBuilder, world: World) -> Result<Draft, String> {
    let map = b.finish().map_err(|e| e.to_string())?;
    Ok(Draft { map, world, notes: std::mem::take(&mut ctx.notes) })
}

fn high_magnitude_speed(ctx: &mut Ctx) -> Result<Draft, String> {
    let mut opts = StreetOpts {
        forward: (1, 3),
        backward: (0, 3),
        limits_mph: &[35.0, 40.0, 45.0],
        bend_radius: Some(300.0),
        length: 800.0,
    };
    if ctx.hard {
        opts.forward.0 = opts.forward.0.max(2);
    }
    let spec = street_spec(ctx, &opts);
    let mut b = MapBuilder::new();
    let c = build_corridor(&mut b, &spec);
    let map_view = b.indexed_view();
    let mut world = World::new();
    let j = ctx.int(0, c.forward.len() - 1);
    let v_des = spec.speed_limit * ctx.u(0.75, 0.95);
    let v0 = v_des * ctx.u(0.92, 1.0);
    let s0 = ctx.u(80.0, 120.0);
    ctx.note(format!("speed limit {:.1} m/s, expert desired speed {v_des:.1} m/s, lane {j}", spec.speed_limit));
    let path = world.path(&map_view, &c.forward[j]);
    background_lanes(ctx, &mut world, &map_view, &c, Some(j), s0, 1.0);
    platoon(ctx, &mut world, path, 5.0, s0 - 30.0, v0, spec.speed_limit, (1.2, 2.5));
    if ctx.chance(0.7) {
        let lead_s = s0 + ctx.u(50.0, 90.0);
        let ids = platoon(ctx, &mut world, path, lead_s, lead_s + 1.0, v0, spec.speed_limit, (1.0, 1.0));
        for i in ids {
            if let Model::Idm(p) = &mut world.vehicles[i].model {
                p.v_des = spec.speed_limit;
            }
        }
    }
    let p = ctx.expert(v_des);
    ego_vehicle(&mut world, path, s0, v0, p);
    street_extras(ctx, &mut world, &c, &map_view, c.forward_edge() - SIDEWALK_OFFSET, true);
    if ctx.hard {
        super::longtail::lane_closed_ahead(ctx, &mut world, &map_view, &c, j, CLOSURE_TIMES)?;
    }
    finish(ctx, b, world)
}

fn low_magnitude_speed(ctx: &mut Ctx) -> Result<Draft, String> {
    let opts = StreetOpts {
        forward: (1, 3),
        backward: (0, 2),
        limits_mph: &[25.0, 30.0, 35.0],
        bend_radius: Some(200.0),
        length: 500.0,
    };
    let spec = street_spec(ctx, &opts);
    let mut b = MapBuilder::new();
    let c = build_corridor(&mut b, &spec);
    let map_view = b.indexed_view();
    let mut world = World::new();
    let j = ctx.int(0, c.forward.len() - 1);
    let path = world.path(&map_view, &c.forward[j]);
    let v_creep = ctx.u(0.5, 1.0);
    let release = ctx.u(10.0, 16.0);
    let ahead = ctx.int(0, 2);
    let s0 = ctx.u(100.0, 160.0);
    let draw = ctx.u(0.7, 0.9);
    let mut p = ctx.expert(spec.speed_limit * draw);
    p.idm.headway = ctx.u(1.0, 1.5);
    ctx.note(format!("creeping queue at {v_creep:.2} m/s released at {release:.1} s, {ahead} cars between"));
    // Queue ahead of the ego, built from the ego forwards at IDM equilibrium gaps.
    let ego_len = crate::state::VehicleParameters::PACIFICA.length;
    let mut front = s0 + ego_len / 2.0;
    let mut gap = p.idm.min_gap + v_creep * p.idm.headway;
    for k in 0..=ahead {
        let (len, wid) = ctx.car();
        let mut ip = ctx.idm(spec.speed_limit * 0.8);
        let s = front + gap + len / 2.0;
        let id = ctx.id();
        let mut veh = Vehicle::new(id, AgentKind::Vehicle, len, wid, path, s, v_creep, Model::Idm(ip));
        if k == ahead {
            ip.v_des = v_creep;
            veh.model = Model::Idm(ip);
            veh.speed_schedule = vec![(0.0, v_creep), (release, spec.speed_limit * 0.8)];
        }
        world.vehicles.push(veh);
        front = s + len / 2.0;
        gap = ip.min_gap + v_creep * ip.headway;
    }
    // Followers behind the ego, also creeping.
    let behind_hi = s0 - ego_len / 2.0 - 1.0;
    platoon(ctx, &mut world, path, s0 - 40.0, behind_hi, v_creep, spec.speed_limit * 0.8, (1.0, 1.3));
    // Neighbouring lanes are congested too.
    for jj in 0..c.forward.len() {
        if jj == j {
            continue;
        }
        let pp = world.path(&map_view, &c.forward[jj]);
        let v = ctx.u(0.3, 2.5);
        let ids = platoon(ctx, &mut world, pp, s0 - 60.0, s0 + 60.0, v, v, (1.0, 1.4));
        if let Some(&head) = ids.first() {
            world.vehicles[head].speed_schedule = vec![(0.0, v), (release + ctx.u(-2.0, 2.0), spec.speed_limit * 0.8)];
        }
    }
    for jj in 0..c.backward.len() {
        let pp = world.path(&map_view, &c.backward[jj]);
        let v = spec.speed_limit * ctx.u(0.5, 0.9);
        platoon(ctx, &mut world, pp, 5.0, c.axis.length() - 30.0, v, v, (1.5, 3.0));
    }
    ego_vehicle(&mut world, path, s0, v_creep, p);
    street_extras(ctx, &mut world, &c, &map_view, c.forward_edge() - SIDEWALK_OFFSET, true);
    finish(ctx, b, world)
}

fn stationary_in_traffic(ctx: &mut Ctx) -> Result<Draft, String> {
    let opts = StreetOpts {
        forward: (3, 4),
        backward: (0, 2),
        limits_mph: &[25.0, 30.0, 35.0, 40.0],
        bend_radius: Some(250.0),
        length: 450.0,
    };
    let spec = street_spec(ctx, &opts);
    let mut b = MapBuilder::new();
    let c = build_corridor(&mut b, &spec);
    let map_view = b.indexed_view();
    let mut world = World::new();
    let n = c.forward.len();
    let j = ctx.int(1, n - 2);
    let path = world.path(&map_view, &c.forward[j]);
    let s0 = ctx.u(120.0, 180.0);
    let draw = ctx.u(0.7, 0.9);
    let p = ctx.expert(spec.speed_limit * draw);
    let ego_len = crate::state::VehicleParameters::PACIFICA.length;
    let release = ctx.u(TAG_TIME + 2.0, 14.0);
    ctx.note(format!("jam on {n} lanes, expert in lane {j}, released from {release:.1} s"));
    // Ego's own lane: a standing queue built from the ego forwards; the frontmost car holds
    // until the release, every car keeps its gap to the one ahead.
    let gap = p.stop_gap + ctx.u(0.0, 1.0);
    let cars_ahead = ctx.int(1, 4);
    let mut rear = s0 + ego_len / 2.0 + gap;
    let mut queued: Vec<usize> = vec![];
    for k in 0..cars_ahead {
        let (len, wid) = ctx.car();
        let s = rear + len / 2.0;
        let gap_ahead = ctx.u(1.8, 3.0);
        let mut ip = ctx.idm(spec.speed_limit * 0.8);
        ip.min_gap = gap_ahead;
        let id = ctx.id();
        let mut v = Vehicle::new(id, AgentKind::Vehicle, len, wid, path, s, 0.0, Model::Idm(ip));
        if k + 1 == cars_ahead {
            v.stops.push(ScriptedStop { s: s + len / 2.0 + 0.05, until: release });
        }
        world.vehicles.push(v);
        queued.push(world.vehicles.len() - 1);
        rear = s + len / 2.0 + gap_ahead;
    }
    let behind_front = s0 - ego_len / 2.0 - ctx.u(2.0, 3.0);
    let behind = standing_queue(ctx, &mut world, path, behind_front, s0 - 50.0, 1e9);
    // The car right behind the ego must not hold on a scripted stop: it follows the ego.
    if let Some(&first) = behind.first() {
        world.vehicles[first].stops.clear();
        if let Model::Idm(ip) = &mut world.vehicles[first].model {
            ip.min_gap = 2.0;
        }
    }
    for jj in 0..n {
        if jj == j {
            continue;
        }
        let pp = world.path(&map_view, &c.forward[jj]);
        let hf = s0 + ctx.u(15.0, 45.0);
        let rel = release + ctx.u(-1.5, 3.0);
        standing_queue(ctx, &mut world, pp, hf, s0 - 45.0, rel);
    }
    for jj in 0..c.backward.len() {
        let pp = world.path(&map_view, &c.backward[jj]);
        let v = spec.speed_limit * ctx.u(0.5, 0.9);
        platoon(ctx, &mut world, pp, 5.0, c.axis.length() - 30.0, v, v, (1.3, 3.0));
    }
    ego_vehicle(&mut world, path, s0, 0.0, p);
    street_extras(ctx, &mut world, &c, &map_view, c.forward_edge() - SIDEWALK_OFFSET, true);
    finish(ctx, b, world)
}

fn near_multiple_vehicles(ctx: &mut Ctx) -> Result<Draft, String> {
    let opts = StreetOpts {
        forward: (4, 4),
        backward: (2, 2),
        limits_mph: &[30.0, 35.0, 40.0],
        bend_radius: Some(300.0),
        length: 600.0,
    };
    let spec = street_spec(ctx, &opts);
    let mut b = MapBuilder::new();
    let c = build_corridor(&mut b, &spec);
    let map_view = b.indexed_view();
    let mut world = World::new();
    // The second lane from the centre line: one forward lane and the nearest oncoming lane on
    // one side, two forward lanes on the other, so that enough neighbours are within 8 m
    // without anyone tailgating.
    let j = 1;
    let path = world.path(&map_view, &c.forward[j]);
    let v_t = ctx.u(6.6, 8.5).min(spec.speed_limit * 0.95);
    let s0 = ctx.u(150.0, 200.0);
    let mut p = ctx.expert(v_t + 1.0);
    // Human following in dense traffic: about 1.3–1.6 s plus 2 m, not bumper to bumper.
    p.idm.headway = ctx.u(1.3, 1.6);
    p.idm.min_gap = ctx.u(2.0, 2.5);
    ctx.note(format!("dense traffic at {v_t:.1} m/s on 4 lanes, expert in lane {j}"));
    let ego_len = crate::state::VehicleParameters::PACIFICA.length;
    for jj in 0..c.forward.len() {
        let pp = world.path(&map_view, &c.forward[jj]);
        let v = v_t * ctx.u(0.97, 1.03);
        let ids = if jj == j {
            // The expert's lane keeps gaps at least as long as a reactive agent's desired gap
            // (1 m + 1.5 s, fact sheet §6.1), so that when the log is replayed no agent ahead
            // brakes below its logged speed into the expert's path.
            platoon_tuned(ctx, &mut world, pp, s0 - 60.0, s0 + 200.0, v, v * 1.1, (1.0, 1.15), |ctx, ip| {
                ip.headway = ctx.u(1.5, 1.9);
                ip.min_gap = ctx.u(2.0, 3.0);
            })
        } else {
            platoon_tuned(ctx, &mut world, pp, s0 - 60.0, s0 + 200.0, v, v * 1.1, (1.0, 1.15), |ctx, ip| {
                ip.headway = ctx.u(1.0, 1.5);
                ip.min_gap = ctx.u(1.8, 2.6);
            })
        };
        // Lane heads set the pace.
        if let Some(&head) = ids.first()
            && let Model::Idm(ip) = &mut world.vehicles[head].model
        {
            ip.v_des = v;
        }
    }
    // Room for the expert at its own following distance behind the car ahead of it.
    let gap_ahead = p.idm.min_gap + v_t * p.idm.headway;
    clear_around(&mut world, path, s0 - ego_len / 2.0 - 4.0, s0 + ego_len / 2.0 + gap_ahead);
    for jj in 0..c.backward.len() {
        let pp = world.path(&map_view, &c.backward[jj]);
        let v = ctx.u(6.0, 10.0).min(spec.speed_limit);
        // Only the oncoming lane next to the centre line is close enough to count.
        let spread = if jj == 0 { (0.6, 1.0) } else { (1.5, 3.0) };
        // Oncoming lanes run the other way: their arc length at the expert is length − s0.
        let at_ego = c.axis.length() - s0;
        platoon(ctx, &mut world, pp, (at_ego - 250.0).max(5.0), at_ego + 120.0, v, v, spread);
    }
    ego_vehicle(&mut world, path, s0, v_t, p);
    street_extras(ctx, &mut world, &c, &map_view, c.forward_edge() - SIDEWALK_OFFSET, false);
    finish(ctx, b, world)
}

fn following_lane_with_lead(ctx: &mut Ctx) -> Result<Draft, String> {
    let mut opts = StreetOpts {
        forward: (1, 3),
        backward: (0, 2),
        limits_mph: &[25.0, 30.0, 35.0],
        bend_radius: Some(250.0),
        length: 450.0,
    };
    if ctx.hard {
        opts.forward.0 = opts.forward.0.max(2);
    }
    let spec = street_spec(ctx, &opts);
    let mut b = MapBuilder::new();
    let c = build_corridor(&mut b, &spec);
    let map_view = b.indexed_view();
    let mut world = World::new();
    let j = ctx.int(0, c.forward.len() - 1);
    let path = world.path(&map_view, &c.forward[j]);
    let v_lead = ctx.u(3.9, 6.0);
    let s0 = ctx.u(80.0, 120.0);
    let draw = ctx.u(2.0, 5.0);
    let mut p = ctx.expert((v_lead + draw).min(spec.speed_limit));
    p.idm.min_gap = ctx.u(1.5, 2.0);
    let t_max = ((6.6 - p.idm.min_gap) / v_lead).min(1.0);
    p.idm.headway = ctx.u(0.6_f64.min(t_max), t_max);
    let gap = (p.idm.min_gap + v_lead * p.idm.headway) * ctx.u(1.0, 1.08);
    ctx.note(format!("lead at {v_lead:.1} m/s, initial gap {gap:.1} m, headway {:.2} s", p.idm.headway));
    let ego_len = crate::state::VehicleParameters::PACIFICA.length;
    let (len, wid) = ctx.car();
    let lead_s = s0 + ego_len / 2.0 + gap + len / 2.0;
    let mut ip = ctx.idm(v_lead);
    ip.v_des = v_lead;
    let id = ctx.id();
    let mut lead = Vehicle::new(id, AgentKind::Vehicle, len, wid, path, lead_s, v_lead, Model::Idm(ip));
    if ctx.chance(0.5) {
        let t = ctx.u(9.0, 16.0);
        lead.speed_schedule = vec![(t, (v_lead * ctx.u(0.8, 1.4)).min(spec.speed_limit))];
    }
    world.vehicles.push(lead);
    // Traffic further ahead at the lead's pace and behind the ego.
    let lead_front = lead_s + len / 2.0;
    platoon(ctx, &mut world, path, lead_front + 15.0, lead_front + 120.0, v_lead, v_lead, (1.5, 3.0));
    platoon(ctx, &mut world, path, 5.0, s0 - ego_len / 2.0 - 4.0, v_lead, spec.speed_limit * 0.9, (1.2, 2.0));
    background_lanes(ctx, &mut world, &map_view, &c, Some(j), s0, 1.0);
    ego_vehicle(&mut world, path, s0, v_lead, p);
    street_extras(ctx, &mut world, &c, &map_view, c.forward_edge() - SIDEWALK_OFFSET, true);
    if ctx.hard {
        super::longtail::lane_closed_ahead(ctx, &mut world, &map_view, &c, j, CLOSURE_TIMES)?;
    }
    finish(ctx, b, world)
}

fn behind_long_vehicle(ctx: &mut Ctx) -> Result<Draft, String> {
    let mut opts = StreetOpts {
        forward: (1, 3),
        backward: (0, 2),
        limits_mph: &[25.0, 30.0, 35.0],
        bend_radius: Some(600.0),
        length: 450.0,
    };
    if ctx.hard {
        opts.forward.0 = opts.forward.0.max(2);
    }
    let spec = street_spec(ctx, &opts);
    let mut b = MapBuilder::new();
    let c = build_corridor(&mut b, &spec);
    let map_view = b.indexed_view();
    let mut world = World::new();
    let j = ctx.int(0, c.forward.len() - 1);
    let path = world.path(&map_view, &c.forward[j]);
    let s0 = ctx.u(80.0, 120.0);
    // The harder variant's long vehicle keeps moving up to the lane closure.
    let standing = ctx.chance(0.3) && !ctx.hard;
    let v_lv = if standing { 0.0 } else { ctx.u(if ctx.hard { 3.5 } else { 1.5 }, 5.5) };
    let draw = ctx.u(3.0, 6.0);
    let mut p = ctx.expert((v_lv + draw).min(spec.speed_limit));
    p.idm.min_gap = ctx.u(2.5, 3.3);
    p.idm.headway = ctx.u(0.8, 1.1);
    p.stop_gap = ctx.u(3.2, 4.5);
    let gap = if standing { p.stop_gap + ctx.u(0.0, 0.8) } else { (p.idm.min_gap + v_lv * p.idm.headway).max(3.3) };
    let (len, wid) = if ctx.chance(0.5) { (ctx.u(10.5, 13.5), 2.55) } else { (ctx.u(8.5, 16.0), ctx.u(2.45, 2.6)) };
    ctx.note(format!("long vehicle {len:.1} m at {v_lv:.1} m/s, gap {gap:.1} m"));
    let ego_len = crate::state::VehicleParameters::PACIFICA.length;
    let lv_s = s0 + ego_len / 2.0 + gap + len / 2.0;
    let mut ip = ctx.idm(v_lv.max(4.0));
    ip.v_des = if standing { ctx.u(5.0, 8.0) } else { v_lv };
    let id = ctx.id();
    let mut lv = Vehicle::new(id, AgentKind::Vehicle, len, wid, path, lv_s, v_lv, Model::Idm(ip));
    if standing {
        lv.stops.push(ScriptedStop { s: lv_s + len / 2.0 + 0.05, until: ctx.u(TAG_TIME + 1.0, 10.0) });
    }
    world.vehicles.push(lv);
    platoon(ctx, &mut world, path, 5.0, s0 - ego_len / 2.0 - 4.0, v_lv, spec.speed_limit * 0.9, (1.2, 2.0));
    background_lanes(ctx, &mut world, &map_view, &c, Some(j), s0, 0.8);
    ego_vehicle(&mut world, path, s0, v_lv, p);
    street_extras(ctx, &mut world, &c, &map_view, c.forward_edge() - SIDEWALK_OFFSET, true);
    if ctx.hard {
        super::longtail::lane_closed_ahead(ctx, &mut world, &map_view, &c, j, CLOSURE_TIMES)?;
    }
    finish(ctx, b, world)
}

fn stopping_with_lead(ctx: &mut Ctx) -> Result<Draft, String> {
    let opts = StreetOpts {
        forward: (1, 3),
        backward: (0, 2),
        limits_mph: &[25.0, 30.0, 35.0, 40.0],
        bend_radius: Some(400.0),
        length: 450.0,
    };
    let spec = street_spec(ctx, &opts);
    let mut b = MapBuilder::new();
    let c = build_corridor(&mut b, &spec);
    let map_view = b.indexed_view();
    let mut world = World::new();
    let j = ctx.int(0, c.forward.len() - 1);
    let path = world.path(&map_view, &c.forward[j]);
    let s0 = ctx.u(80.0, 120.0);
    let v0 = ctx.u(3.0, 7.5).min(spec.speed_limit * 0.9);
    let mut p = ctx.expert(v0);
    p.idm.headway = ctx.u(1.2, 1.8);
    p.stop_decel = ctx.u(0.9, 1.5);
    p.stop_gap = ctx.u(2.0, 3.5);
    let ego_len = crate::state::VehicleParameters::PACIFICA.length;
    // The lead is another human driver who brakes firmly for a standing queue.
    let mut lp = ctx.expert(v0);
    lp.stop_decel = ctx.u(1.0, 1.7);
    lp.stop_gap = ctx.u(2.0, 3.0);
    let gap = (p.idm.min_gap + v0 * p.idm.headway) * ctx.u(1.0, 1.2);
    let (len, wid) = ctx.car();
    let lead_s = s0 + ego_len / 2.0 + gap + len / 2.0;
    let t_brake = ctx.u(0.0, 1.0);
    let tail = lead_s + len / 2.0 + v0 * t_brake + v0 * v0 / (2.0 * lp.stop_decel) + lp.stop_gap;
    let release = ctx.u(TAG_TIME + 4.0, 16.0);
    ctx.note(format!(
        "lead at {v0:.1} m/s brakes at {:.1} m/s² from {t_brake:.1} s; queue released at {release:.1} s",
        lp.stop_decel
    ));
    let id = ctx.id();
    world.vehicles.push(Vehicle::new(id, AgentKind::Vehicle, len, wid, path, lead_s, v0, Model::Expert(lp)));
    let queue_len = ctx.u(6.0, 25.0);
    let ids = standing_queue(ctx, &mut world, path, tail + queue_len, tail - 0.1, release);
    if ids.is_empty() {
        return Err("no room for the standing queue".into());
    }
    platoon(ctx, &mut world, path, 5.0, s0 - ego_len / 2.0 - 4.0, v0, spec.speed_limit * 0.9, (1.2, 2.0));
    background_lanes(ctx, &mut world, &map_view, &c, Some(j), s0, 0.8);
    ego_vehicle(&mut world, path, s0, v0, p);
    street_extras(ctx, &mut world, &c, &map_view, c.forward_edge() - SIDEWALK_OFFSET, true);
    finish(ctx, b, world)
}

fn high_lateral_acceleration(ctx: &mut Ctx) -> Result<Draft, String> {
    let forward_lanes = ctx.int(1, 2);
    let backward_lanes = ctx.int(0, 2);
    let j = ctx.int(0, forward_lanes - 1);
    let left = ctx.chance(0.5);
    let r_ego = ctx.u(35.0, 90.0);
    let lane_off = (j as f64 + 0.5) * LANE_WIDTH;
    // Forward lanes lie right of the axis: outside the axis on a left curve, inside on a right.
    let r_axis = if left { r_ego - lane_off } else { r_ego + lane_off };
    let a_lat = ctx.u(1.8, 2.6);
    let v = (a_lat * r_ego).sqrt();
    let limits = [25.0, 30.0, 35.0, 40.0, 45.0, 50.0];
    let limit = limits.iter().map(|m| m * MPH).find(|l| *l >= v * 1.05).unwrap_or(50.0 * MPH);
    if v > limit {
        return Err("curve speed above every speed limit".into());
    }
    let ramp = ctx.u(15.0, 30.0);
    let t_reach = ctx.u(1.0, 3.5);
    let min_angle = (ramp + 3.5 * v) / r_axis;
    let angle = ctx.u(0.9, 1.6).max(min_angle).min(2.6);
    let first = ctx.u(120.0, 180.0);
    let s0 = first - v * t_reach;
    if s0 < 30.0 {
        return Err("curve too close to the street start".into());
    }
    let pieces = vec![
        Piece::Straight(first),
        Piece::Curve { radius: r_axis, angle: if left { angle } else { -angle }, ramp },
        Piece::Straight(ctx.u(300.0, 400.0)),
    ];
    ctx.note(format!(
        "curve radius {r_ego:.0} m ({} turn {:.0} deg), speed {v:.1} m/s, lateral {a_lat:.2} m/s²",
        if left { "left" } else { "right" },
        angle.to_degrees()
    ));
    let spec = CorridorSpec {
        start: Pose::new(0.0, 0.0, ctx.u(-PI, PI)),
        pieces,
        forward_lanes,
        backward_lanes,
        speed_limit: limit,
        crosswalk_at: None,
        pudo: None,
    };
    let mut b = MapBuilder::new();
    let c = build_corridor(&mut b, &spec);
    let map_view = b.indexed_view();
    let mut world = World::new();
    let path = world.path(&map_view, &c.forward[j]);
    let mut p = ctx.expert(v);
    p.lat_accel_max = (a_lat + 0.4).min(2.9);
    background_lanes(ctx, &mut world, &map_view, &c, Some(j), s0, 0.8);
    let ego_len = crate::state::VehicleParameters::PACIFICA.length;
    platoon(ctx, &mut world, path, 5.0, s0 - ego_len / 2.0 - 15.0, v, limit, (1.5, 3.0));
    ego_vehicle(&mut world, path, s0, v, p);
    street_extras(ctx, &mut world, &c, &map_view, c.forward_edge() - SIDEWALK_OFFSET, false);
    finish(ctx, b, world)
}

/// A source lane drawn among `n` forward lanes and the neighbour the expert changes into.
pub(super) fn lane_change_lanes(ctx: &mut Ctx, n: usize) -> (usize, usize) {
    let src = ctx.int(0, n - 1);
    let dst = if src == 0 {
        1
    } else if src == n - 1 {
        n - 2
    } else if ctx.chance(0.5) {
        src - 1
    } else {
        src + 1
    };
    (src, dst)
}

/// Gives the expert (vehicle 0, on forward lane `dst`) the lane change `plan` from the lane it
/// starts in, and that lane as its side lanes.
pub(super) fn set_expert_lane_change(world: &mut World, c: &Corridor, map: &Map, dst: usize, plan: LateralPlan) {
    let side: Vec<Option<LaneId>> = c.forward[dst]
        .iter()
        .map(|&l| if plan.from > 0.0 { map.lanes[l].left_neighbor } else { map.lanes[l].right_neighbor })
        .collect();
    world.vehicles[0].lateral = plan;
    world.vehicles[0].side_lanes = side;
}

fn changing_lane(ctx: &mut Ctx) -> Result<Draft, String> {
    let opts = StreetOpts {
        forward: (2, 4),
        backward: (0, 2),
        limits_mph: &[25.0, 30.0, 35.0, 40.0, 45.0],
        bend_radius: Some(250.0),
        length: 700.0,
    };
    let mut spec = street_spec(ctx, &opts);
    let bay = super::longtail::hard_variant_bay(opts.length);
    if ctx.hard {
        spec.pudo = Some(bay);
    }
    let mut b = MapBuilder::new();
    let c = build_corridor(&mut b, &spec);
    let map_view = b.indexed_view();
    let mut world = World::new();
    let n = c.forward.len();
    let (src, dst) = lane_change_lanes(ctx, n);
    let path = world.path(&map_view, &c.forward[dst]);
    let from = (dst as f64 - src as f64) * LANE_WIDTH;
    let v_des = spec.speed_limit * ctx.u(0.65, 0.95);
    let v0 = v_des * ctx.u(0.9, 1.0);
    let s0 = ctx.u(100.0, 150.0);
    let start = ctx.u(T0_TIME + 0.1, T0_TIME + 1.4);
    let duration = ctx.u(4.0, 6.0);
    ctx.note(format!(
        "lane change {} from lane {src} to {dst} at {start:.1} s over {duration:.1} s, {v0:.1} m/s",
        if dst < src { "left" } else { "right" }
    ));
    let ego_len = crate::state::VehicleParameters::PACIFICA.length;
    // Target lane: a gap around the ego.
    let gap_behind = ctx.u(20.0, 35.0).max(1.5 * v0);
    let gap_ahead = ctx.u(25.0, 50.0).max(2.0 * v0);
    platoon(ctx, &mut world, path, 5.0, s0 - ego_len / 2.0 - gap_behind, v0, spec.speed_limit * 0.9, (1.2, 2.5));
    let ahead =
        platoon(ctx, &mut world, path, s0 + gap_ahead, c.axis.length() - 30.0, v0, spec.speed_limit, (1.5, 3.0));
    for i in ahead {
        if let Model::Idm(ip) = &mut world.vehicles[i].model {
            ip.v_des = (v0 * 1.05).min(spec.speed_limit);
        }
    }
    // Source lane: a slower leader ahead gives the reason to change lanes.
    let src_path = world.path(&map_view, &c.forward[src]);
    if ctx.chance(0.7) {
        let lead_s = s0 + ctx.u(20.0, 40.0);
        let ids = platoon(ctx, &mut world, src_path, lead_s, lead_s + 1.0, v0 * 0.8, v0 * 0.75, (1.0, 1.0));
        let more =
            platoon(ctx, &mut world, src_path, lead_s + 20.0, c.axis.length() - 30.0, v0 * 0.75, v0 * 0.8, (1.5, 3.0));
        let _ = (ids, more);
    }
    platoon(ctx, &mut world, src_path, 5.0, s0 - ego_len / 2.0 - 15.0, v0, spec.speed_limit * 0.9, (1.5, 3.0));
    for jj in 0..n {
        if jj == src || jj == dst {
            continue;
        }
        let pp = world.path(&map_view, &c.forward[jj]);
        let v = spec.speed_limit * ctx.u(0.6, 0.95);
        let (lo, hi) = ((s0 - SAME_DIRECTION_BEHIND).max(5.0), s0 + SAME_DIRECTION_AHEAD);
        platoon(ctx, &mut world, pp, lo, hi, v, v, (1.2, 3.0));
    }
    for jj in 0..c.backward.len() {
        let pp = world.path(&map_view, &c.backward[jj]);
        let v = spec.speed_limit * ctx.u(0.6, 0.95);
        platoon(ctx, &mut world, pp, 5.0, c.axis.length() - 30.0, v, v, (1.2, 3.0));
    }
    let mut p = ctx.expert(v_des);
    p.idm.headway = ctx.u(1.0, 1.4);
    ego_vehicle(&mut world, path, s0, v0, p);
    set_expert_lane_change(&mut world, &c, &map_view, dst, LateralPlan { from, start, duration });
    street_extras(ctx, &mut world, &c, &map_view, right_sidewalk(ctx, &c), true);
    if ctx.hard {
        super::longtail::hidden_pedestrian_steps_out(ctx, &mut world, &map_view, &c, bay, HARD_EVENT_TIMES)?;
    }
    finish(ctx, b, world)
}

fn traversing_pickup_dropoff(ctx: &mut Ctx) -> Result<Draft, String> {
    let opts = StreetOpts {
        forward: (1, 3),
        backward: (0, 2),
        limits_mph: &[25.0, 30.0, 35.0],
        bend_radius: Some(400.0),
        length: 500.0,
    };
    let mut spec = street_spec(ctx, &opts);
    let v_des = spec.speed_limit * ctx.u(0.5, 0.9);
    let v0 = v_des * ctx.u(0.85, 1.0);
    let s0 = ctx.u(80.0, 110.0);
    let t_enter = ctx.u(T0_TIME + 0.5, TAG_TIME + 0.5);
    let pudo_start = s0 + v0 * t_enter;
    let pudo_len = ctx.u(25.0, 45.0);
    // The zone must lie on a straight part: force a straight street.
    spec.pieces = vec![Piece::Straight(opts.length)];
    spec.pudo = Some((pudo_start, pudo_start + pudo_len));
    let mut b = MapBuilder::new();
    let c = build_corridor(&mut b, &spec);
    let map_view = b.indexed_view();
    let mut world = World::new();
    let j = c.forward.len() - 1;
    let path = world.path(&map_view, &c.forward[j]);
    ctx.note(format!("pickup/drop-off zone {pudo_start:.0}–{:.0} m, expert at {v0:.1} m/s", pudo_start + pudo_len));
    let ego_len = crate::state::VehicleParameters::PACIFICA.length;
    background_lanes(ctx, &mut world, &map_view, &c, Some(j), s0, 0.8);
    platoon(ctx, &mut world, path, 5.0, s0 - ego_len / 2.0 - 12.0, v0, spec.speed_limit * 0.9, (1.3, 2.5));
    if ctx.chance(0.5) {
        let lead_s = s0 + ctx.u(30.0, 60.0);
        let ids = platoon(ctx, &mut world, path, lead_s, lead_s + 1.0, v0, v_des * 1.1, (1.0, 1.0));
        for i in ids {
            if let Model::Idm(ip) = &mut world.vehicles[i].model {
                ip.v_des = (v_des * 1.1).min(spec.speed_limit);
            }
        }
    }
    // Parked cars in the lay-by and a passenger walking to the sidewalk.
    let edge = c.forward_edge();
    let n_parked = ctx.int(0, 2);
    let mut s_park = pudo_start + ctx.u(3.0, 8.0);
    for _ in 0..n_parked {
        let (len, wid) = ctx.car();
        if s_park + len > pudo_start + pudo_len - 2.0 {
            break;
        }
        let base = smooth_pose(&c.axis, s_park + len / 2.0);
        let q = base.point_to_global([0.0, edge - LAYBY_DEPTH / 2.0]);
        let id = ctx.id();
        world.objects.push(StaticObject {
            id,
            kind: AgentKind::Vehicle,
            pose: Pose::new(q[0], q[1], base.heading),
            length: len,
            width: wid,
        });
        if ctx.chance(0.6) {
            // From the kerb beside the car to the sidewalk.
            let from = base.point_to_global([ctx.u(-1.0, 1.0), edge - LAYBY_DEPTH - 0.4]);
            let to = base.point_to_global([ctx.u(-4.0, 4.0), edge - LAYBY_DEPTH - 3.0]);
            let id = ctx.id();
            let speed = ctx.u(0.8, 1.4);
            let start = ctx.u(0.0, 8.0);
            world.pedestrians.push(Pedestrian {
                id,
                path: Polyline::new(vec![from, to]),
                speed,
                start,
                size: PED_SIZE,
                jaywalks: false,
            });
        }
        s_park += len + ctx.u(1.5, 5.0);
    }
    let p = ctx.expert(v_des);
    ego_vehicle(&mut world, path, s0, v0, p);
    street_extras(ctx, &mut world, &c, &map_view, edge - LAYBY_DEPTH - 1.5, false);
    if ctx.hard {
        // A passenger crossing from in front of a car stopped in the zone.
        let zone = (pudo_start, pudo_start + pudo_len);
        super::longtail::hidden_pedestrian_steps_out(
            ctx,
            &mut world,
            &map_view,
            &c,
            zone,
            (T0_TIME + 0.5, T0_TIME + 9.0),
        )?;
    }
    finish(ctx, b, world)
}

fn waiting_for_pedestrian(ctx: &mut Ctx) -> Result<Draft, String> {
    let opts =
        StreetOpts { forward: (1, 2), backward: (1, 2), limits_mph: &[25.0, 30.0], bend_radius: None, length: 450.0 };
    let mut spec = street_spec(ctx, &opts);
    let v0 = ctx.u(4.0, 9.0).min(spec.speed_limit * 0.95);
    let s_cross = ctx.u(140.0, 180.0);
    spec.crosswalk_at = Some(s_cross);
    let mut b = MapBuilder::new();
    let c = build_corridor(&mut b, &spec);
    let map_view = b.indexed_view();
    let mut world = World::new();
    let j = ctx.int(0, c.forward.len() - 1);
    let path = world.path(&map_view, &c.forward[j]);
    // The pedestrian walks along the near sidewalk to the zebra, then across.
    let speed = ctx.u(1.1, 1.6);
    let t_arrive = ctx.u(TAG_TIME - 1.0, TAG_TIME + 1.0);
    let t_start = ctx.u(0.0, 1.0);
    let right_walk = c.forward_edge() - SIDEWALK_OFFSET;
    let left_walk = c.backward_edge() + SIDEWALK_OFFSET;
    // Distance walked before the crosswalk polygon starts (it reaches 0.5 m beyond the kerb).
    let to_polygon = SIDEWALK_OFFSET - 0.5;
    let along = ((t_arrive - t_start) * speed - to_polygon).max(0.5);
    let approach_from_behind = ctx.chance(0.5);
    let sign = if approach_from_behind { -1.0 } else { 1.0 };
    let q = |s: f64, lat: f64| smooth_pose(&c.axis, s).point_to_global([0.0, lat]);
    let ped_path = Polyline::new(vec![
        q(s_cross + sign * along, right_walk),
        q(s_cross, right_walk),
        q(s_cross, left_walk),
        q(s_cross - sign * ctx.u(5.0, 15.0), left_walk),
    ]);
    let id = ctx.id();
    world.pedestrians.push(Pedestrian { id, path: ped_path, speed, start: t_start, size: PED_SIZE, jaywalks: false });
    if ctx.chance(0.3) {
        // A second pedestrian crossing the other way a little later.
        let id = ctx.id();
        let p2 = Polyline::new(vec![q(s_cross + 0.8, left_walk), q(s_cross + 0.8, right_walk)]);
        let start = ctx.u(TAG_TIME, TAG_TIME + 4.0);
        world.pedestrians.push(Pedestrian {
            id,
            path: p2,
            speed: ctx.u(1.1, 1.5),
            start,
            size: PED_SIZE,
            jaywalks: false,
        });
    }
    let ego_len = crate::state::VehicleParameters::PACIFICA.length;
    // Free-flow arrival of the expert's front at the zebra near the pedestrian's arrival.
    let delay = ctx.u(0.3, 2.5);
    let cw_near = s_cross - super::roads::CROSSWALK_DEPTH / 2.0;
    let s0 = cw_near - ego_len / 2.0 - v0 * (t_arrive + delay);
    if s0 < 30.0 {
        return Err("expert would start before the street".into());
    }
    ctx.note(format!("pedestrian at {speed:.1} m/s reaches the zebra at {t_arrive:.1} s; expert at {v0:.1} m/s"));
    let mut p = ctx.expert(v0);
    p.stop_decel = ctx.u(1.0, 1.6);
    background_lanes(ctx, &mut world, &map_view, &c, Some(j), s0, 0.6);
    platoon(ctx, &mut world, path, 5.0, s0 - ego_len / 2.0 - 12.0, v0, spec.speed_limit * 0.9, (1.3, 2.5));
    ego_vehicle(&mut world, path, s0, v0, p);
    street_extras(ctx, &mut world, &c, &map_view, right_walk, true);
    finish(ctx, b, world)
}

/// Signal program with split phasing: every approach gets its own green in turn (so no two
/// approaches ever conflict), then an exclusive pedestrian phase. The expert's approach is
/// green from `ego_green_start` for `ego_green` seconds.
fn split_phase_program(
    ctx: &mut Ctx,
    built: &BuiltIntersection,
    ego_arm: usize,
    ego_green_start: f64,
    ego_green: f64,
) -> (SignalProgram, f64) {
    let n = built.arms.len();
    let groups: Vec<Vec<LaneId>> = (0..n).map(|a| built.connectors_from(a).map(|c| c.lane).collect()).collect();
    let mut phases = vec![];
    let ped_phase = 14.0;
    for k in 0..n {
        let a = (ego_arm + k) % n;
        let g = if k == 0 { ego_green } else { ctx.u(8.0, 14.0) };
        phases.push(Phase { duration: g, group: Some(a), state: SignalState::Green });
        phases.push(Phase { duration: 3.0, group: Some(a), state: SignalState::Yellow });
        phases.push(Phase { duration: 2.0, group: None, state: SignalState::Red });
    }
    phases.push(Phase { duration: ped_phase, group: None, state: SignalState::Red });
    (SignalProgram { groups, phases, offset: ego_green_start }, ped_phase)
}

/// A 4-way (or, with `missing`, T) intersection at the origin turned by `rotation`, arm `k`
/// with `arms[k]` = (lanes in, lanes out, speed limit), 160 m arriving and 280 m leaving lanes.
pub(super) fn cross_intersection(
    b: &mut MapBuilder,
    rotation: f64,
    missing: Option<usize>,
    arms: &[(usize, usize, f64)],
) -> BuiltIntersection {
    let specs = cross_arms(rotation, missing, |k| ArmSpec {
        angle: 0.0,
        lanes_in: arms[k].0,
        lanes_out: arms[k].1,
        length_in: 160.0,
        length_out: 280.0,
        speed_limit: arms[k].2,
    });
    build_intersection(b, &IntersectionSpec { center: [0.0, 0.0], arms: specs })
}

fn intersection_traversal(ctx: &mut Ctx, movement: Movement) -> Result<Draft, String> {
    let t_junction = ctx.chance(0.35);
    let missing = if t_junction { Some(ctx.int(0, 3)) } else { None };
    let rotation = ctx.u(-PI, PI);
    let mut arm_rng: Vec<(usize, usize, f64)> = vec![];
    for _ in 0..4 {
        let lin = ctx.int(1, 3);
        let lout = ctx.int(1, 2).max(if lin == 3 { 2 } else { 1 });
        let lim = ctx.speed_limit(&[25.0, 30.0, 35.0]);
        arm_rng.push((lin, lout, lim));
    }
    let mut b = MapBuilder::new();
    let built = cross_intersection(&mut b, rotation, missing, &arm_rng);
    let map_view = b.indexed_view();
    let candidates: Vec<usize> =
        (0..built.arms.len()).filter(|&a| built.connectors_from(a).any(|c| c.movement == movement)).collect();
    if candidates.is_empty() {
        return Err(format!("no arm allows {movement:?}"));
    }
    let ego_arm = ctx.pick(&candidates);
    let ego_conns: Vec<_> = built.connectors_from(ego_arm).filter(|c| c.movement == movement).copied().collect();
    let ec = ctx.pick(&ego_conns);
    let mut world = World::new();
    let ego_path = world.path(&map_view, &[ec.from_lane, ec.lane, ec.to_lane]);
    let lane_len = map_view.lanes[ec.from_lane].centerline.length();
    let limit = map_view.lanes[ec.from_lane].speed_limit.unwrap_or(11.0);
    let draw = ctx.u(0.7, 0.95);
    let mut p = ctx.expert(limit * draw);
    p.lat_accel_max = ctx.u(1.8, 2.4);
    let v0 = ctx.u(5.0, 11.0).min(p.idm.v_des);
    let t_enter = ctx.u(T0_TIME + 1.0, TAG_TIME + 1.0);
    let ego_len = crate::state::VehicleParameters::PACIFICA.length;
    // Where to start so that the expert's front reaches the intersection at t_enter, allowing
    // for braking (about 1.2 m/s²) to its turning speed before the connector.
    let kappa = world.paths[ego_path].max_curvature(lane_len, lane_len + map_view.lanes[ec.lane].centerline.length());
    let v_turn = if kappa > 1e-3 { (p.lat_accel_max / kappa).sqrt().min(v0) } else { v0 };
    let brake = 1.2;
    let t_brake = (v0 - v_turn) / brake;
    let d_brake = (v0 * v0 - v_turn * v_turn) / (2.0 * brake);
    let approach = if t_enter > t_brake { d_brake + v0 * (t_enter - t_brake) } else { 0.5 * (v0 + v_turn) * t_enter };
    let s0 = lane_len - ego_len / 2.0 - approach;
    let green_start = ctx.u(-8.0, t_enter - 1.5);
    let green = ctx.u(12.0, 20.0).max(t_enter - green_start + 6.0);
    let (program, _) = split_phase_program(ctx, &built, ego_arm, green_start, green);
    ctx.note(format!(
        "{} intersection, {movement:?} from arm {ego_arm}; expert at {v0:.1} m/s, green {green_start:.1}–{:.1} s",
        if t_junction { "T" } else { "4-way" },
        green_start + green
    ));
    world.signals = program;
    let ego = EgoApproach {
        arm: ego_arm,
        lane: ec.from_lane,
        s0,
        v0,
        length: ego_len,
        min_gap: p.idm.min_gap,
        headway: p.idm.headway,
    };
    junction_traffic(ctx, &mut world, &built, &map_view, &ego);
    junction_pedestrians(ctx, &mut world, &built, green_start);
    ego_vehicle(&mut world, ego_path, s0, v0, p);
    finish(ctx, b, world)
}

/// The expert's approach, for the traffic placed around it.
struct EgoApproach {
    arm: usize,
    lane: LaneId,
    /// Arc length of its centre on `lane` at the start (m) and its speed (m/s).
    s0: f64,
    v0: f64,
    length: f64,
    /// Its driver's standstill gap (m) and time headway (s).
    min_gap: f64,
    headway: f64,
}

/// Background traffic of a signalised junction: on every arriving lane cars ahead of and behind
/// the expert (its own lane) or a standing queue at a red light, then approaching traffic far
/// enough back to stop; platoons leaving on every exit.
fn junction_traffic(ctx: &mut Ctx, world: &mut World, built: &BuiltIntersection, map_view: &Map, ego: &EgoApproach) {
    for (ai, arm) in built.arms.iter().enumerate() {
        for &lane in &arm.lanes_in {
            let conns: Vec<_> = built.connectors.iter().filter(|c| c.from_lane == lane).copied().collect();
            if conns.is_empty() {
                continue;
            }
            let len = map_view.lanes[lane].centerline.length();
            let lim = map_view.lanes[lane].speed_limit.unwrap_or(11.0);
            let red_now = world.signals.state(conns[0].lane, 0.0) != SignalState::Green;
            let mut rear = len;
            let is_ego_lane = ai == ego.arm && lane == ego.lane;
            if is_ego_lane {
                // Cars ahead of the expert and behind it on its lane.
                let n_ahead = ctx.int(0, 2);
                let mut front = ego.s0 + ego.length / 2.0 + (ego.min_gap + ego.v0 * ego.headway) * ctx.u(1.2, 2.5);
                for _ in 0..n_ahead {
                    let (l, w) = ctx.car();
                    let s = front + l / 2.0;
                    if s + l / 2.0 > len - 2.0 {
                        break;
                    }
                    let c = ctx.pick(&conns);
                    let pp = world.path(map_view, &[lane, c.lane, c.to_lane]);
                    let draw = ctx.u(0.8, 1.0);
                    let ip = ctx.idm(lim * draw);
                    let id = ctx.id();
                    world.vehicles.push(Vehicle::new(id, AgentKind::Vehicle, l, w, pp, s, ego.v0, Model::Idm(ip)));
                    front = s + l / 2.0 + (ip.min_gap + ego.v0 * ip.headway) * ctx.u(1.2, 2.0);
                }
                rear = ego.s0 - ego.length / 2.0 - ctx.u(8.0, 20.0);
            } else if red_now && ctx.chance(0.8) {
                // A standing queue at the stop line.
                let n_q = ctx.int(1, 4);
                let mut front = len - 0.5;
                let mut prev_gap = 0.0;
                for qk in 0..n_q {
                    let (l, w) = ctx.car();
                    let s = front - l / 2.0;
                    let c = ctx.pick(&conns);
                    let pp = world.path(map_view, &[lane, c.lane, c.to_lane]);
                    let draw = ctx.u(0.8, 1.0);
                    let mut ip = ctx.idm(lim * draw);
                    let gap = ctx.u(2.0, 3.0);
                    if qk > 0 {
                        // Standing IDM drivers creep unless their standstill gap is their gap.
                        ip.min_gap = prev_gap;
                    }
                    let id = ctx.id();
                    world.vehicles.push(Vehicle::new(id, AgentKind::Vehicle, l, w, pp, s, 0.0, Model::Idm(ip)));
                    front = s - l / 2.0 - gap;
                    prev_gap = gap;
                    rear = front;
                }
                rear -= 25.0;
            }
            // Approaching traffic further back, far enough from a red light to stop comfortably.
            let v = lim * ctx.u(0.6, 0.9);
            let mut cursor = if red_now && !is_ego_lane { rear.min(len - v * v / 2.0 - 10.0) } else { rear };
            let lo = if is_ego_lane { 5.0 } else { 20.0 };
            while cursor > lo {
                let (l, w) = ctx.car();
                let draw = ctx.u(0.8, 1.0);
                let ip = ctx.idm(lim * draw);
                let s = cursor - l / 2.0;
                if s < lo {
                    break;
                }
                let c = ctx.pick(&conns);
                let pp = world.path(map_view, &[lane, c.lane, c.to_lane]);
                let id = ctx.id();
                world.vehicles.push(Vehicle::new(id, AgentKind::Vehicle, l, w, pp, s, v, Model::Idm(ip)));
                cursor = s - l / 2.0 - (ip.min_gap + v * ip.headway) * ctx.u(1.5, 4.0);
            }
        }
        for &lane in &arm.lanes_out {
            let pp = world.path(map_view, &[lane]);
            let len = map_view.lanes[lane].centerline.length();
            let lim = map_view.lanes[lane].speed_limit.unwrap_or(11.0);
            let v = lim * ctx.u(0.7, 0.95);
            platoon(ctx, world, pp, 40.0, len - 20.0, v, v, (1.5, 4.0));
        }
    }
}

/// Pedestrians: sidewalk walkers and crossers in the pedestrian phase just before the expert's
/// green (which starts at `green_start`).
fn junction_pedestrians(ctx: &mut Ctx, world: &mut World, built: &BuiltIntersection, green_start: f64) {
    for arm in &built.arms {
        if ctx.chance(0.4) {
            let side = &arm.sidewalks[ctx.int(0, 1)];
            let id = ctx.id();
            let start = ctx.u(0.0, 6.0);
            let s_from = ctx.u(0.0, side.length() * 0.5);
            let walk = side.substring(s_from, side.length());
            world.pedestrians.push(Pedestrian {
                id,
                path: walk,
                speed: ctx.u(1.0, 1.6),
                start,
                size: PED_SIZE,
                jaywalks: false,
            });
        }
        let ped_end = green_start;
        let ped_begin = ped_end - 14.0;
        if ped_end > 0.5 && ctx.chance(0.5) {
            let mut line = arm.crossing.clone();
            if ctx.chance(0.5) {
                line = Polyline::new(line.points().iter().rev().copied().collect());
            }
            let speed = (line.length() / 10.0).max(1.2);
            let id = ctx.id();
            let start = ped_begin + ctx.u(0.0, 1.5);
            world.pedestrians.push(Pedestrian { id, path: line, speed, start, size: PED_SIZE, jaywalks: false });
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn every_type_builds_a_valid_map() {
        for ty in ScenarioType::ALL {
            let mut ok = false;
            for s in 0..4u64 {
                let mut ctx = Ctx::new(ChaCha8Rng::seed_from_u64(s));
                if let Ok(d) = build(ty, &mut ctx) {
                    assert!(!d.world.vehicles.is_empty());
                    assert_eq!(d.world.vehicles[0].id, 0);
                    ok = true;
                    break;
                }
            }
            assert!(ok, "{ty} never built");
        }
    }

    #[test]
    fn log_duration_matches_the_format() {
        assert!((LOG_TIME - 25.1).abs() < 1e-9);
        assert!((TAG_TIME - 5.1).abs() < 1e-9);
    }
}
