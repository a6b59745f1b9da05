//! The types at a signalised junction: the left, right and straight traversals, their signal
//! program, background traffic and pedestrians.

use super::*;

/// Signal program with split phasing: every approach gets its own green in turn (so no two
/// approaches ever conflict), then an exclusive pedestrian phase. The expert's approach is
/// green from `ego_green_start` for `ego_green` seconds.
pub(super) fn split_phase_program(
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
pub(in crate::scenarios) fn cross_intersection(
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

pub(super) fn intersection_traversal(ctx: &mut Ctx, movement: Movement) -> Result<Draft, String> {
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
pub(super) struct EgoApproach {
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
pub(super) fn junction_traffic(
    ctx: &mut Ctx,
    world: &mut World,
    built: &BuiltIntersection,
    map_view: &Map,
    ego: &EgoApproach,
) {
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
pub(super) fn junction_pedestrians(ctx: &mut Ctx, world: &mut World, built: &BuiltIntersection, green_start: f64) {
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
