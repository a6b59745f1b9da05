use super::test_world::*;
use super::*;
use crate::metrics::savgol::savgol_derivative_w3;
use crate::state::{AgentKind, SignalState, TrackedObject, VehicleParameters};

fn input<'a>(
    map: &'a Map,
    route: &'a [RoadblockId],
    ego: &'a [EgoState],
    objects: &'a [Vec<TrackedObject>],
    lights: &'a [(LaneId, SignalState)],
) -> PlannerInput<'a> {
    PlannerInput {
        iteration: 3,
        ego_history: ego,
        object_history: objects,
        traffic_lights: lights,
        map,
        route_roadblocks: route,
        vehicle: VehicleParameters::PACIFICA,
        commands: &[],
    }
}

#[test]
fn savgol_and_resampling_helpers() {
    let d = savgol_derivative_w3(&[0.0, 1.0, 4.0, 9.0], 0.5);
    // Inside: (y[i+1] − y[i−1]) / (2δ); ends: plain differences.
    assert_eq!(d, vec![1.0, 4.0, 8.0, 5.0]);
    let mut out = [[0.0; 2]; 5];
    resample_by_index(&[[0.0, 0.0], [10.0, 0.0], [10.0, 20.0]], &mut out);
    assert_eq!(out, [[0.0, 0.0], [5.0, 0.0], [10.0, 0.0], [10.0, 10.0], [10.0, 20.0]]);
    resample_by_index(&[[3.0, 4.0]], &mut out);
    assert!(out.iter().all(|p| *p == [3.0, 4.0]));
}

#[test]
fn ego_past_is_in_the_current_frame_with_raw_velocities() {
    let (map, route) = t_junction();
    let mut ego = ego_history(22, -20.0, 0.0, 5.0);
    // Rotate the whole world by 90°: the local poses must not change, raw velocities stay.
    for e in &mut ego {
        e.rear_axle = Pose::new(-e.rear_axle.y, e.rear_axle.x, std::f64::consts::FRAC_PI_2);
        e.acceleration = [0.5, 0.1];
    }
    let objects = vec![vec![]; 22];
    let f = build_scene_frame(&input(&map, &route, &ego, &objects, &[]), &ObservationConfig::default());
    let last = f.ego_agent_past[EGO_PAST_STEPS - 1];
    assert_eq!(&last[..3], &[0.0, 0.0, 0.0]);
    let first = f.ego_agent_past[0];
    assert!((first[ego::X] + 10.0).abs() < 1e-4 && first[ego::Y].abs() < 1e-4, "{first:?}");
    assert_eq!(&first[ego::VX..], &[5.0, 0.0, 0.5, 0.1]);
    assert_eq!(f.tick, 3);
    assert_eq!(f.ego_speed, 5.0);
    f.validate().unwrap();
}

#[test]
fn neighbours_selection_backfill_and_channels() {
    let (map, route) = t_junction();
    let ego = ego_history(22, -20.0, 0.0, 5.0);
    let mut objects: Vec<Vec<TrackedObject>> = vec![vec![]; 22];
    for (t, frame) in objects.iter_mut().enumerate() {
        // 25 parked vehicles ahead at 2 m spacing, present throughout.
        for k in 0..25 {
            frame.push(agent(100 + k, AgentKind::Vehicle, Pose::new(-15.0 + 2.0 * k as f64, 5.0, 0.0), [0.0; 2]));
        }
        // A pedestrian appearing at frame 10, walking north at 1 m/s.
        if t >= 10 {
            frame.push(agent(7, AgentKind::Pedestrian, Pose::new(-18.0, -3.0 + 0.1 * t as f64, 1.0), [0.0, 1.0]));
        }
        // A cyclist turning left at 0.3 rad/s.
        frame.push(agent(8, AgentKind::Bicycle, Pose::new(-21.0, 2.0, 0.03 * t as f64), [2.0, 0.0]));
        // A barrier: never a neighbour.
        frame.push(agent(9, AgentKind::Barrier, Pose::new(-20.0, 0.5, 0.0), [0.0; 2]));
        // A vehicle 10 m behind, visible only in the past: not present now, never kept.
        if t < 21 {
            frame.push(agent(10, AgentKind::Vehicle, Pose::new(-19.5, 0.0, 0.0), [0.0; 2]));
        }
    }
    let lights = [];
    let inp = input(&map, &route, &ego, &objects, &lights);

    let f = build_scene_frame(&inp, &ObservationConfig::training());
    assert_eq!(f.neighbor_count, 20);
    let rows: Vec<_> = f.neighbor_agents_past.iter().map(|a| a[EGO_PAST_STEPS - 1]).collect();
    // Nearest first.
    let d: Vec<f32> = rows.iter().map(|r| r[neighbor::X].hypot(r[neighbor::Y])).collect();
    assert!(d.windows(2).all(|w| w[0] <= w[1]), "{d:?}");
    // The pedestrian is ~3.6 m away; its missing early frames repeat its first seen state.
    let ped = f.neighbor_agents_past.iter().position(|a| a[20][neighbor::IS_PEDESTRIAN] == 1.0).unwrap();
    let p = &f.neighbor_agents_past[ped];
    // Training outputs log frames 1..=21, so log frame 10 is output frame 9.
    let first_seen = 9;
    assert!(p[..first_seen].iter().all(|row| *row == p[first_seen]));
    assert_ne!(p[first_seen], p[first_seen + 1]);
    assert!((p[20][neighbor::X] - 2.0).abs() < 1e-5 && (p[20][neighbor::Y] + 0.9).abs() < 1e-5);
    // Velocity (0, 1) global is (0, 1) in an east-facing ego frame.
    assert_eq!(&p[20][neighbor::VX..=neighbor::VY], &[0.0, 1.0]);
    assert_eq!(&p[20][neighbor::LENGTH..=neighbor::WIDTH], &[4.5, 1.9]);
    // Cyclist: 0.3 rad/s inside; training edges are plain differences (0.03).
    let cyc = f.neighbor_agents_past.iter().position(|a| a[20][neighbor::IS_BICYCLE] == 1.0).unwrap();
    let c = &f.neighbor_agents_past[cyc];
    assert!((c[10][neighbor::YAW_RATE] - 0.3).abs() < 1e-4);
    assert!((c[0][neighbor::YAW_RATE] - 0.03).abs() < 1e-5 && (c[20][neighbor::YAW_RATE] - 0.03).abs() < 1e-5);
    // No barrier, no vanished vehicle.
    assert!(f.neighbor_agents_past.iter().all(|a| a[20][neighbor::X] != 0.0 || a[20][neighbor::Y] != 0.5));
    f.validate().unwrap();

    // Simulation: the cyclist (1 m behind) is kept, and its first frame's yaw rate is a
    // central difference thanks to the lead frame.
    let f = build_scene_frame(&inp, &ObservationConfig::simulation());
    let cyc = f.neighbor_agents_past.iter().position(|a| a[20][neighbor::IS_BICYCLE] == 1.0).unwrap();
    assert!((f.neighbor_agents_past[cyc][0][neighbor::YAW_RATE] - 0.3).abs() < 1e-4);
}

#[test]
fn behind_filter_drops_without_replacement() {
    let (map, route) = t_junction();
    let ego = ego_history(22, -20.0, 0.0, 5.0);
    let mut now = vec![agent(1, AgentKind::Vehicle, Pose::new(-28.0, 0.0, 0.0), [0.0; 2])];
    for k in 0..20 {
        now.push(agent(10 + k, AgentKind::Vehicle, Pose::new(-15.0 + 2.0 * k as f64, 8.0, 0.0), [0.0; 2]));
    }
    let objects = vec![now; 22];
    let inp = input(&map, &route, &ego, &objects, &[]);
    // 21 agents; the one 8 m behind is among the 20 nearest.
    let training = build_scene_frame(&inp, &ObservationConfig::training());
    assert_eq!(training.neighbor_count, 20);
    assert!(training.neighbor_agents_past.iter().any(|a| (a[20][neighbor::X] + 8.0).abs() < 1e-5));
    let sim = build_scene_frame(&inp, &ObservationConfig::simulation());
    assert_eq!(sim.neighbor_count, 19);
    assert!(sim.neighbor_agents_past.iter().all(|a| a[20][neighbor::X] >= -6.0));
    sim.validate().unwrap();
}

#[test]
fn static_object_rows_follow_the_agents_nearest_first_and_skip_those_behind() {
    let (map, route) = t_junction();
    let ego = ego_history(22, -20.0, 0.0, 5.0);
    let mut now = Vec::new();
    // 19 vehicles ahead, 8 cones in the ego's lane from 10 m ahead, one cone 10 m behind.
    for k in 0..19 {
        now.push(agent(10 + k, AgentKind::Vehicle, Pose::new(-15.0 + 2.0 * k as f64, 8.0, 0.0), [0.0; 2]));
    }
    for k in 0..8 {
        let mut cone = agent(100 + k, AgentKind::TrafficCone, Pose::new(-10.0 + 3.0 * k as f64, 0.5, 0.0), [0.0; 2]);
        (cone.length, cone.width) = (0.5, 0.5);
        now.push(cone);
    }
    now.push(agent(200, AgentKind::Barrier, Pose::new(-30.0, 0.0, 0.0), [0.0; 2]));
    let objects = vec![now; 22];
    let inp = input(&map, &route, &ego, &objects, &[]);

    // The reference observation: agents only, not flagged.
    let plain = build_scene_frame(&inp, &ObservationConfig::training());
    assert_eq!(plain.neighbor_count, 19);
    assert_eq!(plain.flags & scene_flags::STATIC_OBJECT_ROWS, 0);
    assert!(plain.neighbor_agents_past.iter().all(|a| !neighbor::is_static_row(&a[20])));

    // Five static rows: the five nearest cones ahead, after the 15 nearest vehicles.
    let f = build_scene_frame(&inp, &ObservationConfig::training().with_static_object_rows(5));
    assert_eq!(f.neighbor_count, 20);
    assert_ne!(f.flags & scene_flags::STATIC_OBJECT_ROWS, 0);
    let now_rows: Vec<_> = f.neighbor_agents_past.iter().map(|a| a[20]).collect();
    assert!(now_rows[..15].iter().all(|r| r[neighbor::IS_VEHICLE] == 1.0));
    for (k, r) in now_rows[15..].iter().enumerate() {
        assert!(neighbor::is_static_row(r), "row {}", 15 + k);
        assert!((r[neighbor::X] - (10.0 + 3.0 * k as f32)).abs() < 1e-5 && (r[neighbor::Y] - 0.5).abs() < 1e-5);
        assert_eq!(&r[neighbor::VX..=neighbor::YAW_RATE], &[0.0, 0.0, 0.0]);
        assert_eq!(&r[neighbor::LENGTH..=neighbor::WIDTH], &[0.5, 0.5]);
    }
    // The barrier 10 m behind is never chosen, in training as in simulation.
    assert!(now_rows.iter().all(|r| r[neighbor::X] > -6.0 || r[neighbor::IS_VEHICLE] == 1.0));
    f.validate().unwrap();
    let sim = build_scene_frame(&inp, &ObservationConfig::simulation().with_static_object_rows(5));
    assert_eq!(sim.neighbor_count, 20);
    sim.validate().unwrap();
}

#[test]
fn lead_frame_gives_a_central_first_yaw_rate() {
    let (map, route) = t_junction();
    let ego = ego_history(22, -20.0, 0.0, 5.0);
    let objects: Vec<Vec<TrackedObject>> = (0..22)
        .map(|t| vec![agent(1, AgentKind::Vehicle, Pose::new(-10.0, 3.0, 0.02 * t as f64), [1.0, 0.0])])
        .collect();
    let inp = input(&map, &route, &ego, &objects, &[]);
    let sim = build_scene_frame(&inp, &ObservationConfig::simulation());
    assert!((sim.neighbor_agents_past[0][0][neighbor::YAW_RATE] - 0.2).abs() < 1e-4);
    assert!((sim.neighbor_agents_past[0][20][neighbor::YAW_RATE] - 0.02).abs() < 1e-5);
    let train = build_scene_frame(&inp, &ObservationConfig::training());
    assert!((train.neighbor_agents_past[0][0][neighbor::YAW_RATE] - 0.02).abs() < 1e-5);
}

#[test]
fn map_layers_selection_resampling_and_lights() {
    let (map, route) = t_junction();
    let ego = ego_history(22, -20.0, 0.0, 5.0);
    let objects = vec![vec![]; 22];
    let lights = [(1, SignalState::Green), (2, SignalState::Red), (3, SignalState::Yellow)];
    let f = build_scene_frame(&input(&map, &route, &ego, &objects, &lights), &ObservationConfig::default());
    // All six lanes touch the 60 m circle around (−20, 0); lane 4 ends 20 m north of it.
    assert_eq!(f.lane_count, 6);
    // Nearest first: lane 0 (on it), then lane 5 (3.5 m), then the connectors (20 m).
    let row_of = |x: f32, y: f32| {
        f.map_lanes[..6].iter().position(|l| (l[0][lane::X] - x).abs() < 1e-3 && (l[0][lane::Y] - y).abs() < 1e-3)
    };
    assert_eq!(row_of(-80.0, 0.0), Some(0));
    assert_eq!(row_of(-80.0, 3.5), Some(1));
    let lane0 = &f.map_lanes[0];
    // 101 points resampled to 50 by index: point j at x = −80 + 100 j / 49.
    assert!((lane0[49][lane::X] - 20.0).abs() < 1e-4 && (lane0[10][lane::X] - (-80.0 + 1000.0 / 49.0)).abs() < 1e-3);
    assert!(lane0.iter().all(|p| p[lane::HEADING] == 0.0 && p[lane::LIGHT_UNKNOWN] == 1.0));
    let straight = row_of(20.0, 0.0).unwrap();
    assert!(f.map_lanes[straight].iter().all(|p| p[lane::LIGHT_GREEN] == 1.0));
    let left = row_of(20.0, 0.0).map(|_| {
        f.map_lanes[..6]
            .iter()
            .position(|l| (l[49][lane::X] - 30.0).abs() < 1e-3 && (l[49][lane::Y] - 10.0).abs() < 1e-3)
    });
    let left = left.flatten().expect("left connector");
    assert!(f.map_lanes[left].iter().all(|p| p[lane::LIGHT_RED] == 1.0));
    // The left turn's last heading repeats the one before it (≈ +90°).
    let h = f.map_lanes[left][49][lane::HEADING];
    assert_eq!(h, f.map_lanes[left][48][lane::HEADING]);
    assert!((h - std::f32::consts::FRAC_PI_2).abs() < 0.1, "{h}");
    // Yellow is encoded as unknown, like the reference.
    let after = row_of(40.0, 0.0).unwrap();
    assert_eq!(f.map_lanes[after][0][lane::LIGHT_ONE_HOT], [0.0, 0.0, 0.0, 1.0]);

    // The crosswalk: a closed ring resampled to 30 points.
    assert_eq!(f.crosswalk_count, 1);
    let cw = &f.map_crosswalks[0];
    assert_eq!(cw[0][..2], cw[29][..2]);
    assert!((cw[0][polyline::X] - 48.0).abs() < 1e-4 && (cw[0][polyline::Y] + 4.0).abs() < 1e-4);

    // Route lanes: roadblocks 0 (lanes 0 and 5), 2 (the left connector) and 4 (north lane).
    assert_eq!(f.route_lane_count, 4);
    f.validate().unwrap();
}

#[test]
fn route_lanes_keep_only_the_first_contiguous_run() {
    let (map, _) = t_junction();
    let ego = ego_history(22, -20.0, 0.0, 5.0);
    let objects = vec![vec![]; 22];
    // Pretend the route leaves the radius (roadblock 4 is far with a 25 m radius) and comes
    // back (roadblock 3): the run stops at the first gap.
    let route = vec![0, 2, 4, 3];
    let cfg = ObservationConfig { map_radius_m: 25.0, ..ObservationConfig::default() };
    let f = build_scene_frame(&input(&map, &route, &ego, &objects, &[]), &cfg);
    // Roadblock 0 (2 lanes) and 2 (1 lane) are in radius; 4 is not; 3 (in radius) is cut.
    assert_eq!(f.route_lane_count, 3);
    assert!(f.route_lanes[..3].iter().all(|l| l[0][polyline::X] < 30.0));
}

#[test]
fn reference_path_follows_the_route_and_reads_turn_left() {
    let (map, route) = t_junction();
    // Ego 20 m before the junction, closer to the left lane (y = 2): the route continues
    // only from lane 0, so the path starts there.
    let ego = ego_history(22, -20.0, 2.0, 5.0);
    let objects = vec![vec![]; 22];
    let f = build_scene_frame(&input(&map, &route, &ego, &objects, &[]), &ObservationConfig::default());
    assert!(f.has_reference_path());
    let path = f.reference_path();
    // 20 m + a quarter circle (15.7 m) + 100 m north: the full 120 points.
    assert_eq!(path.len(), REFERENCE_PATH_POINTS);
    assert!((path[0].x).abs() < 1e-5 && (path[0].y + 2.0).abs() < 1e-5);
    assert!((path[10].x - 10.0).abs() < 1e-4 && path[10].heading.abs() < 1e-4);
    // On the arc: curvature ≈ 1/10, heading rising; then north with heading ≈ π/2.
    assert!((path[28].curvature - 0.1).abs() < 0.02, "{:?}", path[28]);
    let last = path[119];
    assert!((last.x - 30.0).abs() < 0.5 && (last.heading - std::f32::consts::FRAC_PI_2).abs() < 1e-3, "{last:?}");
    // Lane limit 13 m/s, the connector takes the max of its neighbours (13), north 11.
    assert_eq!(path[0].speed_limit, 13.0);
    assert_eq!(path[25].speed_limit, 13.0);
    assert_eq!(last.speed_limit, 11.0);
    assert_eq!(f.speed_limit, 13.0);
    assert_eq!(f.flags & scene_flags::SPEED_LIMIT_DEFAULTED, 0);
    // The arc's chords turn 0.098 rad each; the sixth (0.54 rad) starts 4.9 m into the arc,
    // so the path reads 20 + 4.9 m straight, then left until the 30 m cut.
    let text = f.instruction_text().unwrap();
    assert!(text.starts_with("go straight in 24.9 meters. turn left in "), "{text}");
    assert!(!text.contains("right"), "{text}");
    f.validate().unwrap();
}

#[test]
fn no_lane_near_means_no_path_and_a_stop_instruction() {
    let (map, route) = t_junction();
    let ego = ego_history(22, -20.0, -30.0, 0.0);
    let objects = vec![vec![]; 22];
    let f = build_scene_frame(&input(&map, &route, &ego, &objects, &[]), &ObservationConfig::default());
    assert!(!f.has_reference_path());
    assert_eq!(f.reference_path_len, 0);
    assert_eq!(f.instruction_text().unwrap(), "stop. ");
    f.validate().unwrap();
}

#[test]
fn missing_speed_limits_are_defaulted_and_flagged() {
    let (mut map, route) = t_junction();
    map.lanes[0].speed_limit = None;
    let ego = ego_history(22, -20.0, 0.0, 5.0);
    let objects = vec![vec![]; 22];
    let f = build_scene_frame(&input(&map, &route, &ego, &objects, &[]), &ObservationConfig::default());
    assert_eq!(f.speed_limit, 15.0);
    assert_ne!(f.flags & scene_flags::SPEED_LIMIT_DEFAULTED, 0);
}

#[test]
fn short_history_is_front_padded() {
    let (map, route) = t_junction();
    let ego = ego_history(3, -20.0, 0.0, 5.0);
    let objects = vec![vec![agent(1, AgentKind::Vehicle, Pose::new(-10.0, 3.0, 0.0), [1.0, 0.0])]; 3];
    let f = build_scene_frame(&input(&map, &route, &ego, &objects, &[]), &ObservationConfig::default());
    // The oldest state fills the missing frames.
    assert_eq!(f.ego_agent_past[0], f.ego_agent_past[18]);
    assert!((f.ego_agent_past[18][ego::X] + 1.0).abs() < 1e-5);
    assert_eq!(f.neighbor_count, 1);
    f.validate().unwrap();
}

/// Release-build timing of one observation per step in the grid town (not run by default:
/// `cargo test --release -p asyncdriver-sim observation_timing -- --ignored --nocapture`).
#[test]
#[ignore = "timing run; use --release --ignored --nocapture"]
fn observation_timing() {
    let (map, route) = grid_town(6);
    let lane_ids: Vec<usize> = (0..map.lanes.len()).collect();
    // 120 vehicles and 20 pedestrians on lanes, with 22 frames of history.
    let objects: Vec<Vec<TrackedObject>> = (0..22)
        .map(|t| {
            (0..140u32)
                .map(|k| {
                    let l = &map.lanes[lane_ids[(k as usize * 37) % lane_ids.len()]];
                    let s = (k as f64 * 7.0) % l.centerline.length().max(1.0);
                    let pose = l.centerline.pose_at((s + 0.8 * t as f64).min(l.centerline.length()));
                    let kind = if k % 7 == 0 { AgentKind::Pedestrian } else { AgentKind::Vehicle };
                    agent(k, kind, pose, [8.0 * pose.heading.cos(), 8.0 * pose.heading.sin()])
                })
                .collect()
        })
        .collect();
    let lights: Vec<(LaneId, SignalState)> = map
        .lanes
        .iter()
        .filter(|l| l.is_connector())
        .map(|l| (l.id, if l.id % 2 == 0 { SignalState::Green } else { SignalState::Red }))
        .collect();
    let start = map.lanes[map.roadblocks[route[2]].lanes[0]].centerline.points()[5];
    let builder = ObservationBuilder::new(&map, &route, ObservationConfig::simulation());
    let mut frame = SceneFrame::boxed_zeroed();
    let mut times = Vec::new();
    let mut medians = Vec::new();
    let mut fresh_times = Vec::new();
    for step in 0..400 {
        let x = start[0] + 0.5 * step as f64;
        let ego = ego_history(22, x, start[1], 10.0);
        let inp = input(&map, &route, &ego, &objects, &lights);
        // Five runs per step: every run counts for the raw percentiles; the per-step median
        // filters out the scheduling stalls of a shared 2-core machine.
        let mut runs = [0.0; 5];
        for r in &mut runs {
            let t0 = std::time::Instant::now();
            builder.fill(&inp, &mut frame);
            *r = t0.elapsed().as_secs_f64() * 1e3;
        }
        times.extend_from_slice(&runs);
        runs.sort_by(f64::total_cmp);
        medians.push(runs[2]);
        if step % 10 == 0 {
            let t0 = std::time::Instant::now();
            let f = build_scene_frame(&inp, &ObservationConfig::simulation());
            fresh_times.push(t0.elapsed().as_secs_f64() * 1e3);
            assert_eq!(f, *frame);
        }
        frame.validate().unwrap();
    }
    let pct = |v: &mut Vec<f64>, q: f64| {
        v.sort_by(f64::total_cmp);
        v[((v.len() - 1) as f64 * q).round() as usize]
    };
    println!(
        "grid town: {} lanes, {} crosswalks, 140 agents; last frame: {} neighbours, {} lanes, {} crosswalks, {} route lanes, path {} pts",
        map.lanes.len(),
        map.crosswalks.len(),
        frame.neighbor_count,
        frame.lane_count,
        frame.crosswalk_count,
        frame.route_lane_count,
        frame.reference_path_len
    );
    println!("instruction: {:?}", frame.instruction_text().unwrap());
    println!(
        "ObservationBuilder::fill   p50 {:.3} ms  p99 {:.3} ms  max {:.3} ms  (n = {})",
        pct(&mut times, 0.5),
        pct(&mut times, 0.99),
        pct(&mut times, 1.0),
        times.len()
    );
    println!(
        "  per-step median of 5     p50 {:.3} ms  p99 {:.3} ms  max {:.3} ms  (n = {})",
        pct(&mut medians, 0.5),
        pct(&mut medians, 0.99),
        pct(&mut medians, 1.0),
        medians.len()
    );
    println!(
        "build_scene_frame (fresh)  p50 {:.3} ms  p99 {:.3} ms  (n = {})",
        pct(&mut fresh_times, 0.5),
        pct(&mut fresh_times, 0.99),
        fresh_times.len()
    );
    println!("SceneFrame: {} bytes", std::mem::size_of::<SceneFrame>());
}
