//! Long-tail families ([`ScenarioType::LONG_TAIL`]): generators and classifiers for situations
//! that a lane-following planner cannot solve by keeping its lane, in the spirit of interPlan
//! (lane closures, construction zones, accident sites, a broken-down vehicle to pass against
//! oncoming traffic, a jaywalker hidden by a parked vehicle, an unprotected left turn across
//! dense oncoming traffic).
//!
//! The expert must still drive each scenario comfortably and without contact: every candidate
//! goes through the same checks as the nuPlan types ([`super::generate_attempt`]). Blocking
//! vehicles (broken down, crashed, parked) are vehicles standing still through the whole log;
//! the `traffic` agent behaviour keeps them standing in closed loop
//! ([`crate::agents::AgentBehaviour::Traffic`]), where nuPlan's IDM agents would drive them off.

use super::classify::{MOVING_SPEED, View, box_distance};
use super::driver::{LateralPlan, Nudge};
use super::roads::{
    BuiltIntersection, Corridor, LANE_WIDTH, LAYBY_DEPTH, MapBuilder, Movement, build_corridor, smooth_pose,
};
use super::traffic::{Model, Pedestrian, Phase, ScriptedStop, SignalProgram, SpeedZone, StaticObject, Vehicle, World};
use super::types::{
    Ctx, Draft, PED_SIZE, SAME_DIRECTION_AHEAD, SAME_DIRECTION_BEHIND, StreetOpts, T0_TIME, TAG_TIME, background_lanes,
    ego_vehicle, finish, lane_change_lanes, platoon, set_expert_lane_change, street_extras, street_spec,
};
use super::{DT, LOG_LEN};
use crate::geometry::{Polyline, Pose};
use crate::map::{LaneId, Map};
use crate::scenario::ScenarioType;
use crate::state::{AgentKind, SignalState, VehicleParameters};
use std::f64::consts::PI;

/// What closes the expert's lane in a lane-blockage scenario.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Blockage {
    /// A taper of traffic cones, then cones along the lane line ([`ScenarioType::LaneClosure`]).
    Cones,
    /// A barrier row across the lane, a barrier wall along it, a work-zone sign and equipment
    /// inside ([`ScenarioType::ConstructionZone`]).
    Construction,
    /// Two vehicles at rest askew in the lane with warning cones before them
    /// ([`ScenarioType::AccidentSite`]).
    Accident,
}

/// Standing "forever" (past the end of the log).
const FOREVER: f64 = 1.0e9;
/// A vehicle counts as standing through the log below this speed at every step (m/s).
pub const STANDING_THROUGH_LOG: f64 = 0.05;

fn push_object(ctx: &mut Ctx, world: &mut World, kind: AgentKind, pose: Pose, length: f64, width: f64) {
    let id = ctx.id();
    world.objects.push(StaticObject { id, kind, pose, length, width });
}

/// A pose at axis arc length `s` and lateral offset `lat` (positive left), turned by `yaw`.
fn axis_pose(c: &Corridor, s: f64, lat: f64, yaw: f64) -> Pose {
    let base = smooth_pose(&c.axis, s);
    let q = base.point_to_global([0.0, lat]);
    Pose::new(q[0], q[1], base.heading + yaw)
}

/// `count` cones on a straight line from axis position `(s.0, lat.0)` to `(s.1, lat.1)`.
fn cone_taper(ctx: &mut Ctx, world: &mut World, c: &Corridor, s: (f64, f64), lat: (f64, f64), count: usize) {
    for k in 0..count {
        let f = k as f64 / (count.max(2) - 1) as f64;
        let pose = axis_pose(c, s.0 + f * (s.1 - s.0), lat.0 + f * (lat.1 - lat.0), 0.0);
        push_object(ctx, world, AgentKind::TrafficCone, pose, 0.4, 0.4);
    }
}

/// The expert's lane is closed ahead; it changes into the neighbouring lane through a gap in
/// that lane's traffic before reaching the closure. Followers in the closed lane queue before it.
pub fn lane_blockage(ctx: &mut Ctx, kind: Blockage) -> Result<Draft, String> {
    let opts = StreetOpts {
        forward: (2, 3),
        backward: (0, 2),
        limits_mph: &[25.0, 30.0, 35.0, 40.0],
        bend_radius: None,
        length: 650.0,
    };
    let spec = street_spec(ctx, &opts);
    let mut b = MapBuilder::new();
    let c = build_corridor(&mut b, &spec);
    let map_view = b.indexed_view();
    let mut world = World::new();
    let n = c.forward.len();
    let (src, dst) = lane_change_lanes(ctx, n);
    let path = world.path(&map_view, &c.forward[dst]);
    let from = (dst as f64 - src as f64) * LANE_WIDTH;
    let limit = spec.speed_limit;
    let v_des = limit * ctx.u(0.7, 0.95);
    let v0 = v_des * ctx.u(0.9, 1.0);
    let s0 = ctx.u(100.0, 140.0);
    let start = ctx.u(T0_TIME + 0.3, TAG_TIME);
    let duration = ctx.u(4.0, 6.0);
    let ego_len = VehicleParameters::PACIFICA.length;
    // The closure begins a little beyond where the lane change is 80 % done.
    let margin = ctx.within(ctx.long_tail.lane_blockage.closure_margin_m);
    let s_block = s0 + v0 * (start + 0.8 * duration) + ego_len / 2.0 + margin;
    // Towards the lane the expert moves into: lateral sign of `dst` seen from `src`.
    let toward = if dst > src { -1.0 } else { 1.0 };
    let lat_c = Corridor::forward_offset(src);
    let lat_near = lat_c + toward * LANE_WIDTH / 2.0;
    let lat_far = lat_c - toward * LANE_WIDTH / 2.0;
    let closed_len = match kind {
        Blockage::Cones => {
            let taper = ctx.u(12.0, 20.0);
            let along = ctx.u(40.0, 90.0);
            let n_taper = (taper / 3.0).ceil() as usize + 1;
            let lats = (lat_far + toward * 0.4, lat_near - toward * 0.3);
            cone_taper(ctx, &mut world, &c, (s_block, s_block + taper), lats, n_taper);
            let mut s = s_block + taper;
            while s < s_block + taper + along {
                s += ctx.u(5.0, 8.0);
                push_object(
                    ctx,
                    &mut world,
                    AgentKind::TrafficCone,
                    axis_pose(&c, s, lat_near - toward * 0.3, 0.0),
                    0.4,
                    0.4,
                );
            }
            taper + along
        }
        Blockage::Construction => {
            let along = ctx.u(80.0, 160.0);
            // A row of barriers across the lane, turned crosswise.
            let mut lat = lat_far + toward * 0.45;
            while toward * (lat_near - toward * 0.9 - lat) > 0.0 {
                push_object(ctx, &mut world, AgentKind::Barrier, axis_pose(&c, s_block, lat, PI / 2.0), 2.0, 0.5);
                lat += toward * 2.0;
            }
            push_object(ctx, &mut world, AgentKind::CzoneSign, axis_pose(&c, s_block - 1.5, lat_c, 0.0), 0.6, 0.6);
            let mut s = s_block + 1.5;
            while s < s_block + along {
                push_object(
                    ctx,
                    &mut world,
                    AgentKind::Barrier,
                    axis_pose(&c, s, lat_near - toward * 0.35, 0.0),
                    2.0,
                    0.5,
                );
                s += 2.2;
            }
            let n_gear = ctx.int(1, 3);
            for _ in 0..n_gear {
                let s = ctx.u(s_block + 10.0, s_block + along - 10.0);
                let (l, w) = (ctx.u(2.0, 5.0), ctx.u(1.5, 2.2));
                push_object(ctx, &mut world, AgentKind::GenericObject, axis_pose(&c, s, lat_c, 0.0), l, w);
            }
            along
        }
        Blockage::Accident => {
            let n_cones = ctx.int(3, 5);
            let taper = ctx.u(8.0, 14.0);
            let lats = (lat_far + toward * 0.4, lat_near - toward * 0.35);
            cone_taper(ctx, &mut world, &c, (s_block, s_block + taper), lats, n_cones);
            let mut s = s_block + taper + ctx.u(2.0, 5.0);
            for _ in 0..2 {
                let (l, w) = ctx.car();
                let yaw = ctx.u(0.08, 0.2) * if ctx.chance(0.5) { 1.0 } else { -1.0 };
                // The lateral extent of a box turned by `yaw` must stay inside the lane.
                let half_extent = 0.5 * (l * yaw.sin().abs() + w * yaw.cos());
                if half_extent > LANE_WIDTH / 2.0 - 0.2 {
                    return Err("crashed vehicle wider than its lane".into());
                }
                push_object(ctx, &mut world, AgentKind::Vehicle, axis_pose(&c, s + l / 2.0, lat_c, yaw), l, w);
                s += l + ctx.u(0.3, 1.5);
            }
            if ctx.chance(0.6) {
                push_object(ctx, &mut world, AgentKind::GenericObject, axis_pose(&c, s + 1.5, lat_c, 0.0), 0.8, 0.8);
            }
            s + 2.0 - s_block
        }
    };
    ctx.note(format!(
        "{kind:?} closes lane {src} from {s_block:.0} m over {closed_len:.0} m; lane change to lane {dst} at \
         {start:.1} s over {duration:.1} s, {v0:.1} m/s"
    ));
    // Target lane: a gap around the expert.
    let gap_behind = ctx.u(16.0, 32.0).max(1.5 * v0);
    let gap_ahead = ctx.u(25.0, 45.0).max(2.0 * v0);
    platoon(ctx, &mut world, path, 5.0, s0 - ego_len / 2.0 - gap_behind, v0, limit * 0.9, (1.0, 2.0));
    let ahead = platoon(ctx, &mut world, path, s0 + gap_ahead, c.axis.length() - 30.0, v0, limit, (1.3, 2.5));
    for i in ahead {
        if let Model::Idm(ip) = &mut world.vehicles[i].model {
            ip.v_des = (v0 * 1.05).min(limit);
        }
    }
    // The closed lane: followers that queue before the closure.
    let src_path = world.path(&map_view, &c.forward[src]);
    let back = ctx.u(10.0, 25.0);
    let followers = platoon(ctx, &mut world, src_path, 5.0, s0 - ego_len / 2.0 - back, v0, limit * 0.9, (1.3, 2.5));
    for i in followers {
        world.vehicles[i].stops.push(ScriptedStop { s: s_block - 2.0, until: FOREVER });
    }
    for jj in (0..n).filter(|&jj| jj != src && jj != dst) {
        let pp = world.path(&map_view, &c.forward[jj]);
        let v = limit * ctx.u(0.6, 0.95);
        platoon(
            ctx,
            &mut world,
            pp,
            (s0 - SAME_DIRECTION_BEHIND).max(5.0),
            s0 + SAME_DIRECTION_AHEAD,
            v,
            v,
            (1.2, 3.0),
        );
    }
    oncoming_platoons(ctx, &mut world, &map_view, &c, (1.5, 4.0));
    let mut p = ctx.expert(v_des);
    p.idm.headway = ctx.u(1.0, 1.4);
    ego_vehicle(&mut world, path, s0, v0, p);
    set_expert_lane_change(&mut world, &c, &map_view, dst, LateralPlan { from, start, duration });
    street_extras(ctx, &mut world, &c, &map_view, c.forward_edge() - super::roads::SIDEWALK_OFFSET, false);
    finish(ctx, b, world)
}

/// Oncoming traffic on every backward lane of a street, along its whole length.
fn oncoming_platoons(
    ctx: &mut Ctx,
    world: &mut World,
    map: &crate::map::Map,
    c: &Corridor,
    spacing: (f64, f64),
) -> Vec<usize> {
    let mut out = vec![];
    for chain in &c.backward {
        let pp = world.path(map, chain);
        let v = c.spec.speed_limit * ctx.u(0.6, 0.95);
        out.extend(platoon(ctx, world, pp, 5.0, c.axis.length() - 30.0, v, v, spacing));
    }
    out
}

/// Time span `[from, to]` (s) during which a vehicle moving at constant `speed` along the axis
/// in the oncoming direction, its centre at axis arc length `x0` at time 0, overlaps the axis
/// interval `[lo, hi]` with a box of length `len`.
fn oncoming_occupancy(x0: f64, speed: f64, len: f64, lo: f64, hi: f64) -> (f64, f64) {
    let v = speed.max(0.1);
    ((x0 - hi - len / 2.0) / v, (x0 - lo + len / 2.0) / v)
}

/// Time (s) at which the expert of a rollout first has its front at or beyond `s_front`, or
/// first comes to rest within `tol` before it.
fn arrival_time(roll: &[super::traffic::VehicleStep], ego_len: f64, s_front: f64, tol: f64) -> Option<f64> {
    roll.iter()
        .position(|st| st.s + ego_len / 2.0 >= s_front || (st.s + ego_len / 2.0 >= s_front - tol && st.v < 0.1))
        .map(|k| k as f64 * DT)
}

/// A broken-down vehicle stands in the expert's lane of a two-lane road, partly on the verge.
/// The expert slows, waits behind it if oncoming traffic leaves no room, and swerves past it
/// across the centre line through a gap in the oncoming traffic, its centre staying in its own
/// lane. The swerve is wider than 1 m in about half of the candidates.
pub fn overtake_broken_down_vehicle(ctx: &mut Ctx) -> Result<Draft, String> {
    let opts = StreetOpts {
        forward: (1, 1),
        backward: (1, 1),
        limits_mph: &[25.0, 30.0, 35.0],
        bend_radius: None,
        length: 600.0,
    };
    let spec = street_spec(ctx, &opts);
    let mut b = MapBuilder::new();
    let c = build_corridor(&mut b, &spec);
    let map_view = b.indexed_view();
    let mut world = World::new();
    let path = world.path(&map_view, &c.forward[0]);
    let limit = spec.speed_limit;
    let v_des = limit * ctx.u(0.75, 0.95);
    let v0 = v_des * ctx.u(0.9, 1.0);
    let s0 = ctx.u(90.0, 130.0);
    let vp = VehicleParameters::PACIFICA;
    let (bl, bw) = if ctx.chance(0.3) { (ctx.u(6.0, 8.5), ctx.u(2.2, 2.45)) } else { ctx.car() };
    // How far the broken-down vehicle's left side reaches into the lane from the kerb (m).
    let intrusion = ctx.within(ctx.long_tail.broken_down_vehicle.intrusion_m);
    let clearance = ctx.u(0.4, 0.65);
    let bd_left = c.forward_edge() + intrusion;
    let offset = bd_left + clearance + vp.width / 2.0 - Corridor::forward_offset(0);
    let d0 = ctx.u(10.0, 35.0);
    let bd_rear = s0 + vp.length / 2.0 + v0 * T0_TIME + d0;
    push_object_vehicle(ctx, &mut world, &c, bd_rear + bl / 2.0, bd_left - bw / 2.0, bl, bw);
    let v_pass = ctx.within(ctx.long_tail.broken_down_vehicle.pass_speed_mps).min(v0);
    let ramp = Nudge::ramp_for(offset, v_pass, 1.4).max(7.0);
    let s_c0 = bd_rear - 0.5 - ramp - vp.length / 2.0;
    let hold = (bd_rear + bl + 0.5 + vp.length / 2.0) - (s_c0 + ramp);
    let nudge = Nudge { offset, s_start: s_c0, ramp, hold };
    let stop_front = s_c0 + vp.length / 2.0 - 0.2;
    // Axis interval (m) the expert's box sweeps while it is out of its lane, with a margin.
    let zone = (s_c0 - vp.length / 2.0 - 3.0, nudge.s_end() + vp.length / 2.0 + 3.0);
    let onc: Vec<u32> = oncoming_platoons(ctx, &mut world, &map_view, &c, (1.0, 2.0))
        .into_iter()
        .map(|i| world.vehicles[i].id)
        .collect();
    let back = ctx.u(12.0, 30.0);
    let followers = platoon(ctx, &mut world, path, 5.0, s0 - vp.length / 2.0 - back, v0, limit * 0.9, (1.5, 3.0));
    for &i in &followers {
        world.vehicles[i].stops.push(ScriptedStop { s: bd_rear - 3.0, until: FOREVER });
    }
    let mut p = ctx.expert(v_des);
    p.stop_gap = 1.0;
    ego_vehicle(&mut world, path, s0, v0, p);
    world.vehicles[0].nudge = Some(nudge);
    world.vehicles[0].speed_zones.push(SpeedZone {
        from: stop_front - 3.0,
        to: nudge.s_end() + vp.length / 2.0,
        speed: v_pass,
    });
    // First roll out with the expert held behind the obstacle, to learn when it gets there.
    world.vehicles[0].stops.push(ScriptedStop { s: stop_front, until: FOREVER });
    let held = world.rollout(&map_view, LOG_LEN, DT).map_err(|e| e.to_string())?;
    let t_stop =
        arrival_time(&held.vehicles[0], vp.length, stop_front, 3.0).ok_or("expert never reaches the obstacle")?;
    let waits = ctx.chance(ctx.long_tail.broken_down_vehicle.wait_probability);
    // Time to sweep the zone: from rest (accelerating at about 1 m/s²) or at the passing speed.
    let zone_len = zone.1 - zone.0 + vp.length;
    let sweep = if waits {
        let d_acc = v_pass * v_pass / 2.0;
        v_pass + (zone_len - d_acc).max(0.0) / v_pass
    } else {
        zone_len / v_pass
    };
    let t_gap = if waits { t_stop + ctx.u(0.5, 3.0) } else { t_stop - ctx.u(0.5, 1.5) };
    let window = (t_gap - 1.5, t_gap + sweep + 3.0);
    // Carve the gap: drop oncoming vehicles that would be in the zone during the window.
    let len_axis = c.axis.length();
    let mut drop = vec![];
    for v in world.vehicles.iter().filter(|v| onc.contains(&v.id)) {
        let x0 = len_axis - v.s0;
        let speed = match v.model {
            Model::Idm(ip) => ip.v_des.min(limit),
            Model::Expert(ep) => ep.idm.v_des,
        };
        let (a, z) = oncoming_occupancy(x0, v.v0.max(speed * 0.9), v.length, zone.0, zone.1);
        if a < window.1 && z > window.0 {
            drop.push(v.id);
        }
    }
    world.vehicles.retain(|v| !drop.contains(&v.id));
    let n_oncoming = onc.len() - drop.len();
    if n_oncoming < 3 {
        return Err("too little oncoming traffic".into());
    }
    world.vehicles[0].stops.clear();
    if waits {
        world.vehicles[0].stops.push(ScriptedStop { s: stop_front, until: t_gap });
    }
    ctx.note(format!(
        "broken-down vehicle {bl:.1} m reaching {intrusion:.1} m into the lane at {bd_rear:.0} m; swerve {offset:.2} m \
         at {v_pass:.1} m/s{}; gap in the oncoming traffic from {t_gap:.1} s",
        if waits { format!(", waiting from {t_stop:.1} s") } else { String::new() }
    ));
    street_extras(ctx, &mut world, &c, &map_view, c.forward_edge() - super::roads::SIDEWALK_OFFSET, false);
    finish(ctx, b, world)
}

/// A vehicle at rest through the log, at axis arc length `s` (centre) and lateral `lat`.
fn push_object_vehicle(ctx: &mut Ctx, world: &mut World, c: &Corridor, s: f64, lat: f64, length: f64, width: f64) {
    push_object(ctx, world, AgentKind::Vehicle, axis_pose(c, s, lat, 0.0), length, width);
}

/// Cars parked in a kerb-side bay; a pedestrian standing in the gap in front of one of them
/// steps out across the road as the expert approaches. The expert sees the pedestrian only once
/// walking, brakes after its reaction time and waits; the required deceleration is drawn in
/// 2.2–3.3 m/s², firm but within the comfort bounds.
pub fn jaywalker_behind_parked_vehicle(ctx: &mut Ctx) -> Result<Draft, String> {
    let opts =
        StreetOpts { forward: (1, 2), backward: (1, 2), limits_mph: &[25.0, 30.0], bend_radius: None, length: 450.0 };
    let mut spec = street_spec(ctx, &opts);
    let vp = VehicleParameters::PACIFICA;
    let limit = spec.speed_limit;
    let v0 = ctx.u(6.0, 10.0).min(limit * 0.95);
    let s0 = ctx.u(80.0, 110.0);
    let t_step = ctx.u(T0_TIME + 0.8, TAG_TIME + 1.0);
    let reaction = ctx.within(ctx.long_tail.jaywalker.reaction_s);
    let decel = ctx.within(ctx.long_tail.jaywalker.required_decel_mps2);
    let walk_speed = ctx.within(ctx.long_tail.jaywalker.walk_speed_mps);
    // Distance from the expert's front to the crossing line when it starts braking.
    let d_brake = 2.3 + v0 * v0 / (2.0 * decel);
    // The pedestrian reaches the expert's corridor about 1.5 m into the road; braking must start
    // before that, at the reaction time after the first step.
    let s_cross = s0 + vp.length / 2.0 + v0 * (t_step + reaction) + d_brake;
    let (occ_len, occ_w) = if ctx.chance(0.5) { (ctx.u(5.0, 6.2), ctx.u(2.0, 2.2)) } else { ctx.car() };
    let occ_front = s_cross - ctx.u(0.5, 0.8);
    let bay = (occ_front - occ_len - ctx.u(8.0, 20.0), s_cross + ctx.u(6.0, 15.0));
    spec.pudo = Some(bay);
    let mut b = MapBuilder::new();
    let c = build_corridor(&mut b, &spec);
    let map_view = b.indexed_view();
    let mut world = World::new();
    let j = c.forward.len() - 1;
    let path = world.path(&map_view, &c.forward[j]);
    let edge = c.forward_edge();
    let bay_lat = edge - LAYBY_DEPTH / 2.0;
    push_object_vehicle(ctx, &mut world, &c, occ_front - occ_len / 2.0, bay_lat, occ_len, occ_w);
    // More parked cars behind the one that hides the pedestrian, and maybe one ahead.
    let max_parked = ctx.long_tail.jaywalker.parked_vehicles_max;
    let mut parked = 1;
    let mut rear = occ_front - occ_len - ctx.u(0.8, 2.0);
    while rear - 4.0 > bay.0 + 1.0 && parked < max_parked {
        let (l, w) = ctx.car();
        if rear - l < bay.0 + 1.0 || ctx.chance(0.25) {
            break;
        }
        push_object_vehicle(ctx, &mut world, &c, rear - l / 2.0, bay_lat, l, w);
        parked += 1;
        rear -= l + ctx.u(0.8, 2.5);
    }
    if parked < max_parked && ctx.chance(0.5) {
        let (l, w) = ctx.car();
        let front = s_cross + 1.0 + l;
        if front < bay.1 - 0.5 {
            push_object_vehicle(ctx, &mut world, &c, front - l / 2.0, bay_lat, l, w);
        }
    }
    let q = |s: f64, lat: f64| smooth_pose(&c.axis, s).point_to_global([0.0, lat]);
    let drift = ctx.u(-2.0, 2.0);
    let far = c.backward_edge() + super::roads::SIDEWALK_OFFSET;
    // Standing in line with the parked vehicle, just beyond its front: hidden from behind.
    let stand = bay_lat + ctx.u(-0.3, 0.3);
    let ped_path = Polyline::new(vec![q(s_cross, stand), q(s_cross, edge), q(s_cross + drift, far)]);
    let id = ctx.id();
    world.pedestrians.push(Pedestrian {
        id,
        path: ped_path,
        speed: walk_speed,
        start: t_step,
        size: PED_SIZE,
        jaywalks: true,
    });
    ctx.note(format!(
        "pedestrian steps out at {s_cross:.0} m from in front of a parked vehicle at {t_step:.1} s, {walk_speed:.1} m/s; \
         expert at {v0:.1} m/s reacts after {reaction:.1} s, needs {decel:.1} m/s²"
    ));
    // Oncoming and neighbouring traffic also brakes for the pedestrian.
    let before = world.vehicles.len();
    background_lanes(ctx, &mut world, &map_view, &c, Some(j), s0, 0.5);
    let back = ctx.u(20.0, 35.0);
    platoon(ctx, &mut world, path, 5.0, s0 - vp.length / 2.0 - back, v0, limit * 0.9, (2.5, 4.0));
    for v in &mut world.vehicles[before..] {
        v.yields_to_jaywalkers = Some(0.5);
    }
    let mut p = ctx.expert(v0);
    p.stop_decel = 1.0;
    ego_vehicle(&mut world, path, s0, v0, p);
    world.vehicles[0].yields_to_jaywalkers = Some(reaction);
    street_extras(ctx, &mut world, &c, &map_view, edge - LAYBY_DEPTH - 1.5, false);
    finish(ctx, b, world)
}

/// A 4-way intersection whose opposite approaches share a green: the expert turns left from
/// its leftmost lane across dense oncoming traffic, waits at the stop line and goes through a
/// gap of at least its critical gap.
pub fn unprotected_left_dense_traffic(ctx: &mut Ctx) -> Result<Draft, String> {
    let rotation = ctx.u(-PI, PI);
    let mut arm_rng: Vec<(usize, usize, f64)> = vec![];
    for _ in 0..4 {
        let lin = ctx.int(1, 2);
        let lout = ctx.int(1, 2);
        let lim = ctx.speed_limit(&[25.0, 30.0, 35.0]);
        arm_rng.push((lin, lout, lim));
    }
    let mut b = MapBuilder::new();
    let built = super::types::cross_intersection(&mut b, rotation, None, &arm_rng);
    let map_view = b.indexed_view();
    let ego_arm = ctx.int(0, 3);
    let opp_arm = (ego_arm + 2) % 4;
    let from_lane = built.arms[ego_arm].lanes_in[0];
    let ec = *built.connector(ego_arm, from_lane, Movement::Left).ok_or("no left turn from the leftmost lane")?;
    let mut world = World::new();
    let ego_path = world.path(&map_view, &[ec.from_lane, ec.lane, ec.to_lane]);
    let lane_len = map_view.lanes[ec.from_lane].centerline.length();
    let limit = map_view.lanes[ec.from_lane].speed_limit.unwrap_or(11.0);
    let vp = VehicleParameters::PACIFICA;
    let v0 = ctx.u(4.0, 8.0).min(limit * 0.9);
    let t_arrive = ctx.u(T0_TIME + 1.5, TAG_TIME + 1.0);
    let brake = 1.0;
    let approach = v0 * (t_arrive - v0 / brake).max(0.0) + v0 * v0 / (2.0 * brake);
    let stop_front = lane_len - 0.6;
    let s0 = stop_front - vp.length / 2.0 - approach;
    if s0 < 20.0 {
        return Err("expert would start before its lane".into());
    }
    // Shared green for the expert's and the opposite approach; the crossing arms alternate.
    let green_start = ctx.u(-10.0, 0.0);
    let green = ctx.u(28.0, 40.0);
    let side_a = (ego_arm + 1) % 4;
    let side_b = (ego_arm + 3) % 4;
    let conns = |a: usize| built.connectors_from(a).map(|c| c.lane).collect::<Vec<_>>();
    let mut main = conns(ego_arm);
    main.extend(conns(opp_arm));
    let mut cross = conns(side_a);
    cross.extend(conns(side_b));
    let phases = vec![
        Phase { duration: green, group: Some(0), state: SignalState::Green },
        Phase { duration: 3.0, group: Some(0), state: SignalState::Yellow },
        Phase { duration: 2.0, group: None, state: SignalState::Red },
        Phase { duration: ctx.u(12.0, 18.0), group: Some(1), state: SignalState::Green },
        Phase { duration: 3.0, group: Some(1), state: SignalState::Yellow },
        Phase { duration: 2.0, group: None, state: SignalState::Red },
    ];
    world.signals = SignalProgram { groups: vec![main, cross], phases, offset: green_start };
    let oncoming = dense_oncoming(ctx, &mut world, &built, &map_view, opp_arm);
    queue_at_red(ctx, &mut world, &built, &map_view, [side_a, side_b]);
    // Leaving traffic on the exits and a few vehicles behind the expert.
    for arm in &built.arms {
        for &lane in &arm.lanes_out {
            let pp = world.path(&map_view, &[lane]);
            let len = map_view.lanes[lane].centerline.length();
            let lim = map_view.lanes[lane].speed_limit.unwrap_or(11.0);
            let v = lim * ctx.u(0.7, 0.95);
            platoon(ctx, &mut world, pp, 60.0, len - 20.0, v, v, (2.0, 4.0));
        }
    }
    let back = ctx.u(8.0, 20.0);
    platoon(ctx, &mut world, ego_path, 5.0, s0 - vp.length / 2.0 - back, v0, limit * 0.9, (1.5, 3.0));
    let draw = ctx.u(0.7, 0.9);
    let mut p = ctx.expert(limit * draw);
    p.lat_accel_max = ctx.u(1.8, 2.3);
    ego_vehicle(&mut world, ego_path, s0, v0, p);
    // Where the expert's turn crosses each oncoming path (arc lengths on both).
    let ego_line = world.paths[ego_path].line.clone();
    let oncoming: Vec<usize> = oncoming.iter().map(|i| i + 1).collect();
    let mut conflicts: Vec<(u32, f64)> = vec![];
    for &i in &oncoming {
        let line = &world.paths[world.vehicles[i].path].line;
        if let Some((_, so)) = crossing_point(&ego_line, line) {
            conflicts.push((world.vehicles[i].id, so));
        }
    }
    if conflicts.is_empty() {
        return Err("the turn crosses no oncoming path".into());
    }
    world.vehicles[0].stops.push(ScriptedStop { s: stop_front, until: FOREVER });
    let critical_gap = ctx.within(ctx.long_tail.unprotected_left.critical_gap_s);
    let wait = ctx.within(ctx.long_tail.unprotected_left.wait_s);
    let (t_go, t_stop, busy) = wait_for_gap(&mut world, &map_view, &mut conflicts, stop_front, wait, critical_gap)?;
    let green_end = green_start + green + 3.0;
    if t_go + critical_gap > green_end {
        return Err("the gap comes after the green".into());
    }
    let passed = busy.iter().filter(|&&(_, a, _)| a < t_go && a > t_stop - 2.0).count();
    if passed < 2 {
        return Err(format!("only {passed} oncoming vehicles pass while the expert waits"));
    }
    world.vehicles[0].stops.clear();
    world.vehicles[0].stops.push(ScriptedStop { s: stop_front, until: t_go });
    ctx.note(format!(
        "unprotected left from arm {ego_arm}; expert at the stop line at {t_stop:.1} s, {passed} oncoming vehicles pass, \
         goes at {t_go:.1} s (critical gap {critical_gap:.1} s); shared green {green_start:.1}–{:.1} s",
        green_start + green
    ));
    finish(ctx, b, world)
}

/// Dense oncoming traffic, straight and right, on every lane of the arm `opp_arm`; returns the
/// vehicles' indices in `world` (before the expert is inserted first).
fn dense_oncoming(
    ctx: &mut Ctx,
    world: &mut World,
    built: &BuiltIntersection,
    map_view: &Map,
    opp_arm: usize,
) -> Vec<usize> {
    let mut oncoming = vec![];
    for &lane in &built.arms[opp_arm].lanes_in {
        let options: Vec<_> =
            built.connectors.iter().filter(|c| c.from_lane == lane && c.movement != Movement::Left).copied().collect();
        if options.is_empty() {
            continue;
        }
        let len = map_view.lanes[lane].centerline.length();
        let lim = map_view.lanes[lane].speed_limit.unwrap_or(11.0);
        let v = lim * ctx.u(0.7, 0.9);
        let mut cursor = len + ctx.u(0.0, 40.0);
        while cursor > 10.0 {
            let (l, w) = ctx.car();
            let s = cursor - l / 2.0;
            let conn = ctx.pick(&options);
            let pp = world.path(map_view, &[lane, conn.lane, conn.to_lane]);
            let draw = ctx.u(0.85, 1.0);
            let mut ip = ctx.idm(lim * draw);
            ip.headway = ctx.u(0.9, 1.4);
            let id = ctx.id();
            world.vehicles.push(Vehicle::new(id, AgentKind::Vehicle, l, w, pp, s, v, Model::Idm(ip)));
            oncoming.push(world.vehicles.len() - 1);
            cursor = s - l / 2.0 - (ip.min_gap + v * ip.headway) * ctx.u(0.8, 1.5);
        }
    }
    oncoming
}

/// Crossing traffic queued at its red light on the arms `arms` (each lane with probability 0.7,
/// one to three standing cars).
fn queue_at_red(ctx: &mut Ctx, world: &mut World, built: &BuiltIntersection, map_view: &Map, arms: [usize; 2]) {
    for arm in arms {
        for &lane in &built.arms[arm].lanes_in {
            let options: Vec<_> = built.connectors.iter().filter(|c| c.from_lane == lane).copied().collect();
            if options.is_empty() || ctx.chance(0.3) {
                continue;
            }
            let len = map_view.lanes[lane].centerline.length();
            let n_q = ctx.int(1, 3);
            let mut front = len - 0.8;
            let mut prev_gap = 0.0;
            for qk in 0..n_q {
                let (l, w) = ctx.car();
                let conn = ctx.pick(&options);
                let pp = world.path(map_view, &[lane, conn.lane, conn.to_lane]);
                let mut ip = ctx.idm(map_view.lanes[lane].speed_limit.unwrap_or(11.0) * 0.9);
                let gap = ctx.u(2.0, 3.0);
                if qk > 0 {
                    // Standing IDM drivers creep unless their standstill gap is their gap.
                    ip.min_gap = prev_gap;
                }
                let id = ctx.id();
                world.vehicles.push(Vehicle::new(
                    id,
                    AgentKind::Vehicle,
                    l,
                    w,
                    pp,
                    front - l / 2.0,
                    0.0,
                    Model::Idm(ip),
                ));
                front -= l + gap;
                prev_gap = gap;
            }
        }
    }
}

/// The time the expert goes at the stop line `stop_front` after `wait` s: oncoming vehicles
/// (`conflicts`: id and arc length of its conflict point) that would leave no `critical_gap` then
/// are dropped; the vehicles behind them close up, so occupancy is measured again until a gap
/// holds. Returns (go, arrival at the stop line, each conflict's occupancy).
#[allow(clippy::type_complexity)]
fn wait_for_gap(
    world: &mut World,
    map_view: &Map,
    conflicts: &mut Vec<(u32, f64)>,
    stop_front: f64,
    wait: f64,
    critical_gap: f64,
) -> Result<(f64, f64, Vec<(u32, f64, f64)>), String> {
    let vp = VehicleParameters::PACIFICA;
    let mut t_go = None;
    let mut t_stop = 0.0;
    let mut busy: Vec<(u32, f64, f64)> = vec![];
    for _ in 0..4 {
        let held = world.rollout(map_view, LOG_LEN, DT).map_err(|e| e.to_string())?;
        t_stop =
            arrival_time(&held.vehicles[0], vp.length, stop_front, 3.0).ok_or("expert never reaches the stop line")?;
        busy = conflict_occupancy(world, &held, conflicts);
        let target = t_stop + wait;
        if busy.iter().all(|&(_, a, z)| z < target - 0.5 || a > target + critical_gap) {
            t_go = Some(target);
            break;
        }
        let drop: Vec<u32> = busy
            .iter()
            .filter(|&&(_, a, z)| !(z < target - 0.5 || a > target + critical_gap))
            .map(|&(id, _, _)| id)
            .collect();
        world.vehicles.retain(|v| !drop.contains(&v.id));
        conflicts.retain(|c| !drop.contains(&c.0));
    }
    let t_go = t_go.ok_or("no gap in the oncoming traffic")?;
    Ok((t_go, t_stop, busy))
}

/// For each oncoming vehicle `(id, arc length of its conflict point)`, the first and last time
/// its box (plus 2.5 m) covers the conflict point in a rollout.
fn conflict_occupancy(world: &World, roll: &super::traffic::Rollout, conflicts: &[(u32, f64)]) -> Vec<(u32, f64, f64)> {
    let mut busy = vec![];
    for &(id, so) in conflicts {
        let Some(i) = world.vehicles.iter().position(|v| v.id == id) else { continue };
        let half = world.vehicles[i].length / 2.0 + 2.5;
        let mut covering = roll.vehicles[i]
            .iter()
            .enumerate()
            .filter(|(_, st)| st.active && (st.s - so).abs() < half)
            .map(|(k, _)| k as f64 * DT);
        if let Some(a) = covering.next() {
            let z = covering.next_back().unwrap_or(a);
            busy.push((id, a, z));
        }
    }
    busy
}

/// The first crossing of two polylines: arc lengths on `a` and on `b`.
fn crossing_point(a: &Polyline, b: &Polyline) -> Option<(f64, f64)> {
    let (pa, sa) = (a.points(), a.cumulative_s());
    let (pb, sb) = (b.points(), b.cumulative_s());
    for i in 0..pa.len().saturating_sub(1) {
        for j in 0..pb.len().saturating_sub(1) {
            let (p, r) = (pa[i], [pa[i + 1][0] - pa[i][0], pa[i + 1][1] - pa[i][1]]);
            let (q, s) = (pb[j], [pb[j + 1][0] - pb[j][0], pb[j + 1][1] - pb[j][1]]);
            let den = r[0] * s[1] - r[1] * s[0];
            if den.abs() < 1e-12 {
                continue;
            }
            let qp = [q[0] - p[0], q[1] - p[1]];
            let t = (qp[0] * s[1] - qp[1] * s[0]) / den;
            let u = (qp[0] * r[1] - qp[1] * r[0]) / den;
            if (0.0..=1.0).contains(&t) && (0.0..=1.0).contains(&u) {
                let la = r[0].hypot(r[1]);
                let lb = s[0].hypot(s[1]);
                return Some((sa[i] + t * la, sb[j] + u * lb));
            }
        }
    }
    None
}

/// Iterations after t0 searched for a long-tail family's defining situation: the whole
/// simulated span, since a situation such as a wait for a gap takes longer to resolve than the
/// nuPlan types' tag window; what counts is that the planner meets it in closed loop.
pub const LONG_TAIL_WINDOW_ITERATIONS: usize = super::NUM_ITERATIONS;

/// Checks that a scenario shows the situation of long-tail family `ty`.
pub(super) fn matches_family(v: &View, ty: ScenarioType) -> Result<(), String> {
    match ty {
        ScenarioType::LaneClosure => lane_blocked(v, &[AgentKind::TrafficCone], 4),
        ScenarioType::ConstructionZone => lane_blocked(v, &[AgentKind::Barrier, AgentKind::CzoneSign], 4),
        ScenarioType::AccidentSite => lane_blocked(v, &[AgentKind::Vehicle], 2),
        ScenarioType::OvertakeBrokenDownVehicle => swerves_past_standing_vehicle(v),
        ScenarioType::JaywalkerBehindParkedVehicle => yields_to_hidden_pedestrian(v),
        ScenarioType::UnprotectedLeftDenseTraffic => waits_for_gap_in_left_turn(v),
        other => Err(format!("{other} is not a long-tail family")),
    }
}

fn long_window(v: &View) -> std::ops::RangeInclusive<usize> {
    let t0 = v.sc.t0_index;
    t0..=(t0 + LONG_TAIL_WINDOW_ITERATIONS).min(v.sc.log_len() - 1)
}

/// Objects of the log that stand still at every step, at their t0 pose.
fn standing_objects(v: &View, kinds: &[AgentKind]) -> Vec<crate::state::TrackedObject> {
    let t0 = v.sc.t0_index;
    v.sc.agents
        .iter()
        .filter(|a| kinds.contains(&a.kind))
        .filter(|a| {
            a.states.iter().all(|s| s.is_none_or(|s| s.velocity[0].hypot(s.velocity[1]) < STANDING_THROUGH_LOG))
        })
        .filter_map(|a| a.object_at(t0))
        .collect()
}

/// The lane the ego is centred in at t0 and the lanes that follow it (up to 6).
fn lane_chain(v: &View) -> Result<Vec<LaneId>, String> {
    let t0 = v.sc.t0_index;
    let a = v.ego_lane(t0).ok_or("ego is on no lane at t0")?;
    if !v.centred_in_lane(t0, 0.6) {
        return Err("ego is between lanes at t0".into());
    }
    let map = v.map();
    let mut chain = vec![a];
    let mut cur = a;
    for _ in 0..6 {
        let [n] = map.lanes[cur].successors.as_slice() else { break };
        chain.push(*n);
        cur = *n;
    }
    Ok(chain)
}

/// At t0 at least `min_count` standing objects of `kinds` lie in the ego's lane chain within
/// 150 m ahead, and the ego moves into a neighbouring lane before reaching the first of them.
fn lane_blocked(v: &View, kinds: &[AgentKind], min_count: usize) -> Result<(), String> {
    let t0 = v.sc.t0_index;
    let chain = lane_chain(v)?;
    let map = v.map();
    let ego = v.center(t0);
    let blocking: Vec<f64> = standing_objects(v, kinds)
        .iter()
        .filter(|o| chain.iter().any(|&l| map.lanes[l].contains(o.state.center.point())))
        .map(|o| ego.point_to_local(o.state.center.point())[0])
        .filter(|&x| x > 0.0 && x < 150.0)
        .collect();
    if blocking.len() < min_count {
        return Err(format!("{} blocking objects in the ego's lane ahead at t0, {min_count} needed", blocking.len()));
    }
    let first = blocking.iter().copied().fold(f64::INFINITY, f64::min);
    let neighbours: Vec<LaneId> =
        chain.iter().flat_map(|&l| [map.lanes[l].left_neighbor, map.lanes[l].right_neighbor]).flatten().collect();
    let changed =
        long_window(v).find(|&k| v.ego_lane(k).is_some_and(|l| !chain.contains(&l) && neighbours.contains(&l)));
    let Some(k) = changed else { return Err("ego stays in the blocked lane".into()) };
    let reached = ego.point_to_local(v.front_point(k))[0];
    if reached >= first {
        return Err(format!("ego leaves the blocked lane only {:.1} m past the blockage", reached - first));
    }
    Ok(())
}

/// A vehicle stands in the ego's lane ahead at t0 and through the log; the road beside it
/// carries moving oncoming traffic; the ego drives past it (its centre ends up beyond it) with
/// its centre more than 0.5 m off its lane's centreline while alongside, without leaving its
/// lane.
fn swerves_past_standing_vehicle(v: &View) -> Result<(), String> {
    let t0 = v.sc.t0_index;
    let chain = lane_chain(v)?;
    let map = v.map();
    let ego = v.center(t0);
    let lane_boxes: Vec<_> = chain.iter().map(|&l| map.lanes[l].clone()).collect();
    let obstacle = standing_objects(v, &[AgentKind::Vehicle])
        .into_iter()
        .filter(|o| {
            let x = ego.point_to_local(o.state.center.point())[0];
            x > 0.0 && x < 150.0 && o.footprint().corners().iter().any(|c| lane_boxes.iter().any(|l| l.contains(*c)))
        })
        .min_by(|a, b| {
            let xa = ego.point_to_local(a.state.center.point())[0];
            let xb = ego.point_to_local(b.state.center.point())[0];
            xa.total_cmp(&xb)
        })
        .ok_or("no standing vehicle in the ego's lane ahead")?;
    let oncoming = v.sc.agents.iter().any(|a| {
        a.kind == AgentKind::Vehicle
            && a.object_at(t0).is_some_and(|o| {
                o.speed() > MOVING_SPEED
                    && (crate::geometry::wrap_angle(o.state.center.heading - ego.heading)).abs() > 2.5
            })
    });
    if !oncoming {
        return Err("no oncoming traffic".into());
    }
    let ob = obstacle.state.center;
    let beside = long_window(v).filter(|&k| ob.point_to_local(v.center(k).point())[0].abs() < obstacle.length / 2.0);
    let mut swerved = false;
    for k in beside {
        // A swerve inside the lane, not a lane change.
        if v.ego_lane(k).is_some_and(|l| !chain.contains(&l)) {
            return Err("ego changes lanes to pass the standing vehicle".into());
        }
        let c = v.center(k);
        let off = chain
            .iter()
            .map(|&l| map.lanes[l].centerline.project(c.point()))
            .min_by(|a, b| a.distance.total_cmp(&b.distance))
            .map_or(0.0, |p| p.lateral.abs());
        swerved |= off > 0.5;
    }
    let past = long_window(v).any(|k| ob.point_to_local(v.center(k).point())[0] > obstacle.length / 2.0 + 2.0);
    match (swerved, past) {
        (true, true) => Ok(()),
        (false, _) => Err("ego does not swerve beside the standing vehicle".into()),
        (true, false) => Err("ego does not get past the standing vehicle".into()),
    }
}

/// A pedestrian who stood within 2.5 m of a parked vehicle starts walking inside the window,
/// away from any crosswalk, and enters the ego's lane less than 40 m ahead of the moving ego,
/// which brakes harder than 1.5 m/s² within 3 s of the first step.
fn yields_to_hidden_pedestrian(v: &View) -> Result<(), String> {
    let sc = v.sc;
    let parked = standing_objects(v, &[AgentKind::Vehicle]);
    let map = v.map();
    for track in sc.agents.iter().filter(|a| a.kind == AgentKind::Pedestrian) {
        let speed =
            |k: usize| track.states.get(k).copied().flatten().map_or(0.0, |s| s.velocity[0].hypot(s.velocity[1]));
        let Some(k_start) = long_window(v).find(|&k| speed(k) > 0.3 && (k == 0 || speed(k - 1) <= 0.3)) else {
            continue;
        };
        let Some(at_start) = track.object_at(k_start) else { continue };
        if !parked.iter().any(|p| box_distance(&p.footprint(), &at_start.footprint()) < 2.5) {
            continue;
        }
        let enters = (k_start..sc.log_len().min(k_start + 60)).find(|&k| {
            let Some(o) = track.object_at(k) else { return false };
            let p = o.state.center.point();
            let Some(lane) = v.ego_lane(k) else { return false };
            let ahead = v.sc.ego[k].rear_axle.point_to_local(p)[0];
            map.lanes[lane].contains(p)
                && map.crosswalk_containing(p).is_none()
                && ahead > 0.0
                && ahead < 40.0
                && v.speed(k) > 1.0
        });
        if enters.is_none() {
            continue;
        }
        let brakes = (k_start..sc.log_len().min(k_start + 30)).any(|k| sc.ego[k].acceleration[0] < -1.5);
        if brakes {
            return Ok(());
        }
    }
    Err("no pedestrian steps out from beside a parked vehicle into the ego's lane ahead".into())
}

/// The ego turns left through an intersection whose oncoming approach has green at the same
/// time as the ego's, stops before entering it, and at least two oncoming vehicles cross the
/// ego's later path while it waits.
fn waits_for_gap_in_left_turn(v: &View) -> Result<(), String> {
    let sc = v.sc;
    let map = v.map();
    let inside = |k: usize| map.intersection_containing(v.center(k).point());
    let k_enter = long_window(v).find(|&k| inside(k).is_some()).ok_or("ego enters no intersection")?;
    let headings = crate::geometry::unwrap_angles(&sc.ego.iter().map(|e| e.rear_axle.heading).collect::<Vec<_>>());
    let ix = inside(k_enter);
    let k_exit = (k_enter..sc.log_len()).find(|&k| inside(k) != ix).unwrap_or(sc.log_len() - 1);
    if headings[k_exit] - headings[k_enter.saturating_sub(1)] <= std::f64::consts::FRAC_PI_4 {
        return Err("ego does not turn left".into());
    }
    let k_wait = (sc.t0_index..k_enter).find(|&k| v.speed(k) < 0.3).ok_or("ego does not stop before turning")?;
    // The ego's path through the junction, as a polyline of its centres.
    let turn = Polyline::new((k_enter..=k_exit).map(|k| v.center(k).point()).collect());
    let ego_heading = sc.ego[k_wait].rear_axle.heading;
    let mut crossing = 0;
    for a in sc.agents.iter().filter(|a| a.kind == AgentKind::Vehicle) {
        let Some(o) = a.object_at(k_wait) else { continue };
        if crate::geometry::wrap_angle(o.state.center.heading - ego_heading).abs() < 2.3 {
            continue;
        }
        let track: Vec<[f64; 2]> =
            (k_wait..k_enter).filter_map(|k| a.object_at(k)).map(|o| o.state.center.point()).collect();
        if track.len() >= 2 && crossing_point(&turn, &Polyline::new(track)).is_some() {
            crossing += 1;
        }
    }
    let shared_green = sc.traffic_lights.iter().any(|t| t.states.get(k_wait) == Some(&SignalState::Green))
        && sc.traffic_lights.iter().filter(|t| t.states.get(k_wait) == Some(&SignalState::Green)).count() >= 2;
    if !shared_green {
        return Err("no shared green while the ego waits".into());
    }
    if crossing < 2 {
        return Err(format!("{crossing} oncoming vehicles cross the turn while the ego waits"));
    }
    Ok(())
}

/// The harder variant of a street type ([`Ctx::hard`]): cars parked in the kerb-side bay
/// `bay` (axis arc lengths) of corridor `c`, and a pedestrian standing just in front of one of
/// them, hidden from behind, who steps out across the road as the expert comes by at a log time
/// in `t_range` (s). As in [`ScenarioType::JaywalkerBehindParkedVehicle`], whose settings it
/// draws from, the expert sees the pedestrian only once walking and brakes after its reaction
/// time at the drawn deceleration; the other drivers brake for the pedestrian too.
///
/// Called on a finished world (the expert is vehicle 0): a rollout of it finds when the expert,
/// with no vehicle ahead of it up to the crossing, is far enough from a point of the bay.
pub(super) fn hidden_pedestrian_steps_out(
    ctx: &mut Ctx,
    world: &mut World,
    map: &crate::map::Map,
    c: &Corridor,
    bay: (f64, f64),
    t_range: (f64, f64),
) -> Result<(), String> {
    let vp = VehicleParameters::PACIFICA;
    let reaction = ctx.within(ctx.long_tail.jaywalker.reaction_s);
    let decel = ctx.within(ctx.long_tail.jaywalker.required_decel_mps2);
    let walk_speed = ctx.within(ctx.long_tail.jaywalker.walk_speed_mps);
    let (occ_len, occ_w) = if ctx.chance(0.5) { (ctx.u(5.0, 6.2), ctx.u(2.0, 2.2)) } else { ctx.car() };
    let held = world.rollout(map, LOG_LEN, DT).map_err(|e| e.to_string())?;
    let mut feasible = vec![];
    for (k, st) in held.vehicles[0].iter().enumerate() {
        let t = k as f64 * DT;
        if t < t_range.0 || t > t_range.1 || st.v < 3.0 {
            continue;
        }
        let front = st.s + vp.length / 2.0;
        let s_path = front + st.v * reaction + 2.3 + st.v * st.v / (2.0 * decel);
        let q = world.paths[st.path].pose_at(s_path, 0.0);
        let s_axis = c.axis.project(q.point()).s;
        if s_axis - occ_len - 1.0 < bay.0 || s_axis + 3.0 > bay.1 {
            continue;
        }
        let lead_between = held.vehicles.iter().zip(&world.vehicles).skip(1).any(|(roll, v)| {
            let o = &roll[k];
            o.active && o.path == st.path && o.s - v.length / 2.0 < s_path + 8.0 && o.s + v.length / 2.0 > front
        });
        if !lead_between {
            feasible.push((t, s_axis, st.v));
        }
    }
    // One of the moments that work, drawn uniformly.
    let found = (!feasible.is_empty()).then(|| feasible[ctx.int(0, feasible.len() - 1)]);
    let (t_step, s_cross, v) =
        found.ok_or("the expert passes the bay at no time when a pedestrian could step out ahead of it")?;
    let edge = c.forward_edge();
    let bay_lat = edge - LAYBY_DEPTH / 2.0;
    let occ_front = s_cross - ctx.u(0.5, 0.8);
    let occluder = axis_pose(c, occ_front - occ_len / 2.0, bay_lat, 0.0);
    let overlaps = |o: &StaticObject, pose: Pose, l: f64, w: f64| {
        crate::geometry::OrientedBox::new(pose, l + 1.0, w + 0.4)
            .intersects(&crate::geometry::OrientedBox::new(o.pose, o.length, o.width))
    };
    let clear = |world: &World, pose: Pose, l: f64, w: f64| world.objects.iter().all(|o| !overlaps(o, pose, l, w));
    // The hiding car takes the place of a car already parked there.
    world.objects.retain(|o| !overlaps(o, occluder, occ_len, occ_w));
    push_object(ctx, world, AgentKind::Vehicle, occluder, occ_len, occ_w);
    // More cars parked behind the one that hides the pedestrian.
    let mut rear = occ_front - occ_len - ctx.u(0.8, 2.0);
    for _ in 0..ctx.int(0, 2) {
        let (l, w) = ctx.car();
        let pose = axis_pose(c, rear - l / 2.0, bay_lat, 0.0);
        if rear - l < bay.0 + 1.0 || !clear(world, pose, l, w) {
            break;
        }
        push_object(ctx, world, AgentKind::Vehicle, pose, l, w);
        rear -= l + ctx.u(0.8, 2.5);
    }
    let q = |s: f64, lat: f64| smooth_pose(&c.axis, s).point_to_global([0.0, lat]);
    let drift = ctx.u(-2.0, 2.0);
    let far = c.backward_edge() + super::roads::SIDEWALK_OFFSET;
    let stand = bay_lat + ctx.u(-0.3, 0.3);
    let id = ctx.id();
    world.pedestrians.push(Pedestrian {
        id,
        path: Polyline::new(vec![q(s_cross, stand), q(s_cross, edge), q(s_cross + drift, far)]),
        speed: walk_speed,
        start: t_step,
        size: PED_SIZE,
        jaywalks: true,
    });
    for (i, veh) in world.vehicles.iter_mut().enumerate() {
        veh.yields_to_jaywalkers = Some(if i == 0 { reaction } else { 0.5 });
        if i == 0
            && let Model::Expert(ep) = &mut veh.model
        {
            ep.stop_decel = 1.0;
        }
    }
    ctx.note(format!(
        "harder variant: a pedestrian steps out at {s_cross:.0} m from in front of a parked vehicle at {t_step:.1} s, \
         {walk_speed:.1} m/s; expert at {v:.1} m/s reacts after {reaction:.1} s, needs {decel:.1} m/s²"
    ));
    Ok(())
}

/// The kerb-side bay of a street type's harder variant: from 120 m to 40 m before the end.
pub(super) fn hard_variant_bay(length: f64) -> (f64, f64) {
    (120.0, length - 40.0)
}

/// The expert of [`lane_closed_ahead`] starts its lane change at this speed or faster (m/s).
const LANE_CHANGE_MIN_SPEED: f64 = 3.5;

/// The harder variant of a multi-lane street type ([`Ctx::hard`]): the expert's lane `j` of
/// corridor `c` is closed by a cone taper ahead, so after the tag window (at a log time in
/// `t_range`, s) the expert changes into a neighbouring lane through a gap in its traffic, as in
/// [`ScenarioType::LaneClosure`]; the vehicles of the closed lane queue before the cones.
///
/// Called on a finished world (the expert is vehicle 0, on lane `j`'s path): a rollout of it
/// places the closure where the expert, moving at [`LANE_CHANGE_MIN_SPEED`] or more, has done
/// most of its change.
pub(super) fn lane_closed_ahead(
    ctx: &mut Ctx,
    world: &mut World,
    map: &crate::map::Map,
    c: &Corridor,
    j: usize,
    t_range: (f64, f64),
) -> Result<(), String> {
    let n = c.forward.len();
    if n < 2 {
        return Err("a lane closure needs a second lane".into());
    }
    let dst = if j == 0 {
        1
    } else if j == n - 1 || ctx.chance(0.5) {
        j - 1
    } else {
        j + 1
    };
    let vp = VehicleParameters::PACIFICA;
    let duration = ctx.u(4.0, 6.0);
    let t_want = ctx.u(t_range.0, t_range.1);
    let held = world.rollout(map, LOG_LEN, DT).map_err(|e| e.to_string())?;
    let ego = &held.vehicles[0];
    let k_c = (0..ego.len())
        .find(|&k| k as f64 * DT >= t_want && ego[k].v >= LANE_CHANGE_MIN_SPEED && (k as f64 * DT) <= t_range.1 + 2.0)
        .ok_or_else(|| {
            let top = ego.iter().map(|st| st.v).fold(0.0, f64::max);
            format!("the expert is not moving when it would change lanes (top speed {top:.1} m/s)")
        })?;
    let t_c = k_c as f64 * DT;
    let k_done = ((t_c + 0.8 * duration) / DT).round() as usize;
    let st_done = ego.get(k_done).ok_or("the lane change would end after the log")?;
    let margin = ctx.within(ctx.long_tail.lane_blockage.closure_margin_m);
    let axis_s = |world: &World, st: &super::traffic::VehicleStep| {
        c.axis.project(world.paths[st.path].pose_at(st.s, st.offset).point()).s
    };
    // The expert's leader in the closed lane reaches the cones only once the expert is out of
    // it: it is still driving when the change ends (a slowing leader beside a lane change is a
    // near miss), then brakes at about 1.5 m/s² and stops before the cones. The vehicles
    // between it and the closure leave the scene (they would queue at the cones, in its way).
    let ego_axis = axis_s(world, &ego[k_c]);
    let k_end = ((t_c + duration + 1.0) / DT).round() as usize;
    let mut s_block = axis_s(world, st_done) + vp.length / 2.0 + margin;
    let mut drop: Vec<u32> = vec![];
    let in_lane_j = |world: &World, i: usize| world.paths[world.vehicles[i].path].lanes.first() == c.forward[j].first();
    let leader = (1..world.vehicles.len())
        .filter(|&i| in_lane_j(world, i) && held.vehicles[i][k_c].active)
        .map(|i| (i, axis_s(world, &held.vehicles[i][k_c])))
        .filter(|&(_, s)| s > ego_axis)
        .min_by(|a, b| a.1.total_cmp(&b.1));
    if let Some((i, s_lead)) = leader {
        let end = held.vehicles[i].get(k_end).ok_or("the lane change would end after the log")?;
        s_block = s_block.max(axis_s(world, end) + world.vehicles[i].length / 2.0 + end.v * end.v / 3.0 + 5.0);
        drop.extend(
            (1..world.vehicles.len())
                .filter(|&k| k != i && in_lane_j(world, k))
                .filter(|&k| {
                    let s = axis_s(world, &held.vehicles[k][k_c]);
                    s > s_lead && s < s_block + 100.0
                })
                .map(|k| world.vehicles[k].id),
        );
    }
    let taper = ctx.u(12.0, 20.0);
    let along = ctx.u(40.0, 90.0);
    if s_block + taper + along > c.axis.length() - 20.0 {
        return Err("the closure would run past the street's end".into());
    }
    // Who is where: lane of each vehicle's path, axis position at each step.
    let on_lane = |world: &World, i: usize, lane: usize| {
        world.paths[world.vehicles[i].path].lanes.first() == c.forward[lane].first()
    };
    let v_c = ego[k_c].v;
    let (room_ahead, room_behind) = (8.0 + 1.0 * v_c, 10.0 + 1.5 * v_c);
    let window = (k_c.saturating_sub(10), (k_done + 20).min(ego.len() - 1));
    for i in 1..world.vehicles.len() {
        let len = world.vehicles[i].length;
        if on_lane(world, i, dst) {
            let crowds = (window.0..=window.1).any(|k| {
                let o = &held.vehicles[i][k];
                let d = axis_s(world, o) - axis_s(world, &ego[k]);
                o.active && d < room_ahead + (len + vp.length) / 2.0 && d > -(room_behind + (len + vp.length) / 2.0)
            });
            if crowds {
                drop.push(world.vehicles[i].id);
            }
        } else if on_lane(world, i, j) {
            let s0 = axis_s(world, &held.vehicles[i][0]);
            if s0 + len / 2.0 > s_block - 10.0 && s0 - len / 2.0 < s_block + taper + along + 5.0 {
                // Would start among the cones.
                drop.push(world.vehicles[i].id);
            }
        }
    }
    world.vehicles.retain(|v| !drop.contains(&v.id));
    for i in 1..world.vehicles.len() {
        if on_lane(world, i, j) {
            let path = &world.paths[world.vehicles[i].path];
            let stop = path.line.project(axis_pose(c, s_block, Corridor::forward_offset(j), 0.0).point()).s;
            world.vehicles[i].stops.push(ScriptedStop { s: stop - 2.0, until: FOREVER });
        }
    }
    // The cones: a taper across lane j towards the lane the expert moves into, then a line.
    let toward = if dst > j { -1.0 } else { 1.0 };
    let lat_c = Corridor::forward_offset(j);
    let lat_near = lat_c + toward * LANE_WIDTH / 2.0;
    let lat_far = lat_c - toward * LANE_WIDTH / 2.0;
    let n_taper = (taper / 3.0).ceil() as usize + 1;
    cone_taper(ctx, world, c, (s_block, s_block + taper), (lat_far + toward * 0.4, lat_near - toward * 0.3), n_taper);
    let mut s = s_block + taper;
    while s < s_block + taper + along {
        s += ctx.u(5.0, 8.0);
        push_object(ctx, world, AgentKind::TrafficCone, axis_pose(c, s, lat_near - toward * 0.3, 0.0), 0.4, 0.4);
    }
    let path = world.path(map, &c.forward[dst]);
    let side_lanes = c.forward[j].iter().map(|&l| Some(l)).collect();
    world.vehicles[0].switch = Some(super::traffic::PathSwitch { at: t_c, path, duration, side_lanes });
    ctx.note(format!(
        "harder variant: lane {j} closed by cones from {s_block:.0} m; the expert changes to lane {dst} at {t_c:.1} s \
         over {duration:.1} s at {v_c:.1} m/s ({} vehicles moved out of the way)",
        drop.len()
    ));
    Ok(())
}
