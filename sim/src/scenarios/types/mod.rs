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
    /// The candidate's random stream (seeded per attempt by [`super::attempt_seed`]).
    pub rng: ChaCha8Rng,
    next_id: u32,
    /// Free-text notes on what was drawn; they become the scenario's notes.
    pub notes: Vec<String>,
    /// Settings of the long-tail generators.
    pub long_tail: super::longtail_config::LongTailConfig,
    /// Draw the harder variant of the type where it has one (seeds with
    /// [`super::HARD_VARIANT_SEED_BIT`]).
    pub hard: bool,
}

impl Ctx {
    /// A context drawing from `rng`, with default long-tail settings, the ordinary variant, and
    /// agent ids counting from 1 (id 0 is left to the expert).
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
    /// The built map.
    pub map: Map,
    /// The world to roll out; vehicle 0 is the expert.
    pub world: World,
    /// The generator's notes, carried into [`Scenario::notes`].
    pub notes: Vec<String>,
}

/// The event a nuPlan type's harder variant ([`Ctx::hard`]) adds to its scene.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum HardVariant {
    /// A pedestrian hidden in front of a car parked at the kerb steps out ahead of the expert
    /// (`longtail::hidden_pedestrian_steps_out`).
    HiddenPedestrian,
    /// Cones close the expert's lane ahead and it changes lanes through a gap
    /// (`longtail::lane_closed_ahead`).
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

mod corridor;
mod junction;
#[cfg(test)]
mod tests;

use corridor::*;
pub(super) use corridor::{lane_change_lanes, set_expert_lane_change};
pub(super) use junction::cross_intersection;
use junction::*;
