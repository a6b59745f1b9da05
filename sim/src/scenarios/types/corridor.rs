//! The types on a straight or curved street: speed, traffic, leads, lane changes, the pick-up
//! and drop-off lay-by and the pedestrian crossing mid-block.

use super::*;

pub(super) fn high_magnitude_speed(ctx: &mut Ctx) -> Result<Draft, String> {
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
        crate::scenarios::longtail::lane_closed_ahead(ctx, &mut world, &map_view, &c, j, CLOSURE_TIMES)?;
    }
    finish(ctx, b, world)
}

pub(super) fn low_magnitude_speed(ctx: &mut Ctx) -> Result<Draft, String> {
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

pub(super) fn stationary_in_traffic(ctx: &mut Ctx) -> Result<Draft, String> {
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

pub(super) fn near_multiple_vehicles(ctx: &mut Ctx) -> Result<Draft, String> {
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

pub(super) fn following_lane_with_lead(ctx: &mut Ctx) -> Result<Draft, String> {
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
        crate::scenarios::longtail::lane_closed_ahead(ctx, &mut world, &map_view, &c, j, CLOSURE_TIMES)?;
    }
    finish(ctx, b, world)
}

pub(super) fn behind_long_vehicle(ctx: &mut Ctx) -> Result<Draft, String> {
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
        crate::scenarios::longtail::lane_closed_ahead(ctx, &mut world, &map_view, &c, j, CLOSURE_TIMES)?;
    }
    finish(ctx, b, world)
}

pub(super) fn stopping_with_lead(ctx: &mut Ctx) -> Result<Draft, String> {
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

pub(super) fn high_lateral_acceleration(ctx: &mut Ctx) -> Result<Draft, String> {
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
pub(in crate::scenarios) fn lane_change_lanes(ctx: &mut Ctx, n: usize) -> (usize, usize) {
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
pub(in crate::scenarios) fn set_expert_lane_change(
    world: &mut World,
    c: &Corridor,
    map: &Map,
    dst: usize,
    plan: LateralPlan,
) {
    let side: Vec<Option<LaneId>> = c.forward[dst]
        .iter()
        .map(|&l| if plan.from > 0.0 { map.lanes[l].left_neighbor } else { map.lanes[l].right_neighbor })
        .collect();
    world.vehicles[0].lateral = plan;
    world.vehicles[0].side_lanes = side;
}

pub(super) fn changing_lane(ctx: &mut Ctx) -> Result<Draft, String> {
    let opts = StreetOpts {
        forward: (2, 4),
        backward: (0, 2),
        limits_mph: &[25.0, 30.0, 35.0, 40.0, 45.0],
        bend_radius: Some(250.0),
        length: 700.0,
    };
    let mut spec = street_spec(ctx, &opts);
    let bay = crate::scenarios::longtail::hard_variant_bay(opts.length);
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
        crate::scenarios::longtail::hidden_pedestrian_steps_out(ctx, &mut world, &map_view, &c, bay, HARD_EVENT_TIMES)?;
    }
    finish(ctx, b, world)
}

pub(super) fn traversing_pickup_dropoff(ctx: &mut Ctx) -> Result<Draft, String> {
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
        crate::scenarios::longtail::hidden_pedestrian_steps_out(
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

pub(super) fn waiting_for_pedestrian(ctx: &mut Ctx) -> Result<Draft, String> {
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
    let cw_near = s_cross - crate::scenarios::roads::CROSSWALK_DEPTH / 2.0;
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
