//! End-to-end tests of the generator: every type, determinism, expert comfort and safety,
//! classifier discrimination, file round trips.

use super::*;
use crate::map::LaneKind;
use crate::state::{AgentKind, VehicleParameters};

const SEEDS: [u64; 3] = [1, 2, 3];

fn bytes(sc: &Scenario) -> Vec<u8> {
    bincode::serde::encode_to_vec(sc, bincode::config::standard()).unwrap()
}

/// Comfort bounds and overlap checks written out here, independently of `check_expert`.
fn assert_expert_comfortable_and_collision_free(sc: &Scenario) {
    let vp = VehicleParameters::PACIFICA;
    for (k, e) in sc.ego.iter().enumerate() {
        assert!(
            e.acceleration[0] > -4.05 && e.acceleration[0] < 2.4,
            "{} step {k}: lon {}",
            sc.name,
            e.acceleration[0]
        );
        assert!(e.acceleration[1].abs() < 4.89, "{} step {k}: lat {}", sc.name, e.acceleration[1]);
        assert!(e.angular_velocity.abs() < 0.95, "{} step {k}: yaw rate {}", sc.name, e.angular_velocity);
        let ego = e.footprint(&vp);
        for o in sc.objects_at(k) {
            assert!(!ego.intersects(&o.footprint()), "{} step {k}: expert overlaps {:?} {}", sc.name, o.kind, o.id);
        }
    }
}

#[test]
fn every_type_generates_valid_scenarios_of_its_type() {
    for ty in ScenarioType::ALL {
        for seed in SEEDS {
            let sc = generate(ty, seed).unwrap_or_else(|e| panic!("{e}"));
            assert_eq!(sc.log_len(), LOG_LEN);
            assert_eq!((sc.t0_index, sc.num_iterations, sc.dt), (T0_INDEX, NUM_ITERATIONS, DT));
            assert_eq!(sc.scenario_type, Some(ty));
            assert!(!sc.route_roadblocks.is_empty());
            let mut copy = sc.clone();
            copy.validate().unwrap();
            classify::matches_type(&copy, ty).unwrap();
            assert_expert_comfortable_and_collision_free(&copy);
            // The route covers the expert's whole drive.
            let vp = VehicleParameters::PACIFICA;
            for (k, e) in copy.ego.iter().enumerate() {
                let c = e.center(&vp).point();
                let on_route = copy
                    .route_roadblocks
                    .iter()
                    .flat_map(|&r| copy.map.roadblocks[r].lanes.iter())
                    .any(|&l| copy.map.lanes[l].contains(c));
                assert!(on_route, "{} step {k}: expert off its route", sc.name);
            }
        }
    }
}

#[test]
fn generation_is_deterministic_and_seeds_differ() {
    for ty in [ScenarioType::StartingLeftTurn, ScenarioType::ChangingLane, ScenarioType::WaitingForPedestrianToCross] {
        let a = generate(ty, 11).unwrap();
        let b = generate(ty, 11).unwrap();
        assert_eq!(bytes(&a), bytes(&b), "{ty}");
        let c = generate(ty, 12).unwrap();
        assert_ne!(bytes(&a), bytes(&c), "{ty}");
    }
}

#[test]
fn types_are_not_trivially_confused() {
    let pairs = [
        (ScenarioType::StationaryInTraffic, ScenarioType::HighMagnitudeSpeed),
        (ScenarioType::StationaryInTraffic, ScenarioType::NearMultipleVehicles),
        (ScenarioType::HighMagnitudeSpeed, ScenarioType::LowMagnitudeSpeed),
        (ScenarioType::HighMagnitudeSpeed, ScenarioType::StationaryInTraffic),
        (ScenarioType::LowMagnitudeSpeed, ScenarioType::HighMagnitudeSpeed),
        (ScenarioType::StartingLeftTurn, ScenarioType::StartingRightTurn),
        (ScenarioType::StartingRightTurn, ScenarioType::StartingStraightTrafficLightIntersectionTraversal),
        (ScenarioType::ChangingLane, ScenarioType::StationaryInTraffic),
        (ScenarioType::HighLateralAcceleration, ScenarioType::StartingLeftTurn),
        (ScenarioType::FollowingLaneWithLead, ScenarioType::TraversingPickupDropoff),
    ];
    for (made, other) in pairs {
        let mut sc = generate(made, 5).unwrap();
        sc.validate().unwrap();
        assert!(classify::matches_type(&sc, other).is_err(), "a {made} scenario passes as {other}");
    }
}

#[test]
fn classifiers_reject_scenarios_without_their_defining_feature() {
    // Shrinking the long vehicle to car size.
    let mut sc = generate(ScenarioType::BehindLongVehicle, 4).unwrap();
    sc.validate().unwrap();
    for a in &mut sc.agents {
        if a.kind == AgentKind::Vehicle {
            a.length = a.length.min(5.0);
        }
    }
    assert!(classify::matches_type(&sc, ScenarioType::BehindLongVehicle).is_err());
    // Removing the pedestrians.
    let mut sc = generate(ScenarioType::WaitingForPedestrianToCross, 4).unwrap();
    sc.validate().unwrap();
    sc.agents.retain(|a| a.kind != AgentKind::Pedestrian);
    assert!(classify::matches_type(&sc, ScenarioType::WaitingForPedestrianToCross).is_err());
    // Removing the lead and the queue.
    let mut sc = generate(ScenarioType::StoppingWithLead, 4).unwrap();
    sc.validate().unwrap();
    sc.agents.retain(|a| a.kind != AgentKind::Vehicle);
    assert!(classify::matches_type(&sc, ScenarioType::StoppingWithLead).is_err());
    // Removing the pickup/drop-off zone.
    let mut sc = generate(ScenarioType::TraversingPickupDropoff, 4).unwrap();
    sc.map.pickup_dropoff.clear();
    sc.validate().unwrap();
    assert!(classify::matches_type(&sc, ScenarioType::TraversingPickupDropoff).is_err());
}

#[test]
fn intersection_maps_are_complete() {
    let mut sc = generate(ScenarioType::StartingStraightTrafficLightIntersectionTraversal, 8).unwrap();
    sc.validate().unwrap();
    let map = &sc.map;
    let connectors: Vec<_> = map.lanes.iter().filter(|l| l.kind == LaneKind::Connector).collect();
    assert!(!connectors.is_empty() && map.crosswalks.len() >= 3 && !map.intersections.is_empty());
    for c in &connectors {
        assert!(c.signalized);
        assert!(map.stop_lines.iter().any(|s| s.lane == c.id), "connector {} has no stop line", c.id);
        assert!(sc.traffic_lights.iter().any(|t| t.lane == c.id && t.states.len() == sc.log_len()));
        assert_eq!(c.predecessors.len(), 1);
        assert_eq!(c.successors.len(), 1);
    }
    for l in &map.lanes {
        for &s in &l.successors {
            assert!(map.lanes[s].predecessors.contains(&l.id));
        }
    }
    // Roadblock lanes run left to right.
    for rb in &map.roadblocks {
        for w in rb.lanes.windows(2) {
            let (a, b) = (&map.lanes[w[0]], &map.lanes[w[1]]);
            let p = b.centerline.point_at(b.centerline.length() / 2.0);
            assert!(a.centerline.project(p).lateral < 0.0, "roadblock {} not ordered left to right", rb.id);
        }
    }
}

#[test]
fn scenarios_round_trip_through_files() {
    let sc = generate(ScenarioType::TraversingPickupDropoff, 9).unwrap();
    let dir = std::env::temp_dir().join(format!("asyncdriver-gen-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    // The .bin file is the bincode encoding. (Reading .bin back is not checked here: the shared
    // `ScenarioSource` is an internally tagged enum, which bincode cannot decode.)
    let p = dir.join("s.bin");
    sc.write(&p).unwrap();
    assert_eq!(std::fs::read(&p).unwrap(), bytes(&sc));
    // JSON text parsing may differ in the last bit of a float.
    let p = dir.join("s.json");
    sc.write(&p).unwrap();
    let back = Scenario::read(&p).unwrap();
    assert_eq!(
        (back.name.as_str(), back.agents.len(), back.ego.len()),
        (sc.name.as_str(), sc.agents.len(), sc.ego.len())
    );
    assert_eq!(back.traffic_lights, sc.traffic_lights);
    for (a, b) in back.ego.iter().zip(&sc.ego) {
        assert!(a.rear_axle.distance_to(&b.rear_axle) < 1e-9 && (a.velocity[0] - b.velocity[0]).abs() < 1e-9);
    }
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn attempt_seeds_are_distinct_per_type_and_attempt() {
    let mut seen = std::collections::BTreeSet::new();
    for ty in ScenarioType::ALL {
        for a in 0..MAX_ATTEMPTS {
            assert!(seen.insert(attempt_seed(ty, 42, a)));
        }
    }
}

#[test]
fn every_long_tail_family_generates_valid_scenarios_of_its_family() {
    for ty in ScenarioType::LONG_TAIL {
        for seed in [1, 2] {
            let sc = generate(ty, seed).unwrap_or_else(|e| panic!("{e}"));
            assert_eq!(sc.scenario_type, Some(ty));
            let mut copy = sc.clone();
            copy.validate().unwrap();
            classify::matches_type(&copy, ty).unwrap();
            classify::check_background(&copy).unwrap();
            assert_expert_comfortable_and_collision_free(&copy);
            // A long-tail scenario is not one of the other families by accident.
            for other in ScenarioType::LONG_TAIL.into_iter().filter(|&o| o != ty) {
                let same_kind = matches!(
                    (ty, other),
                    (ScenarioType::LaneClosure | ScenarioType::ConstructionZone | ScenarioType::AccidentSite, _)
                        if matches!(other, ScenarioType::LaneClosure | ScenarioType::ConstructionZone | ScenarioType::AccidentSite)
                );
                if !same_kind {
                    assert!(classify::matches_type(&copy, other).is_err(), "{} also classifies as {other}", sc.name);
                }
            }
        }
    }
}

#[test]
fn long_tail_classifiers_reject_the_nuplan_types() {
    for ty in [ScenarioType::ChangingLane, ScenarioType::FollowingLaneWithLead, ScenarioType::StartingLeftTurn] {
        let sc = generate(ty, 1).unwrap();
        for lt in ScenarioType::LONG_TAIL {
            assert!(classify::matches_type(&sc, lt).is_err(), "{} classifies as {lt}", sc.name);
        }
    }
}

#[test]
fn types_round_trip_through_ids_and_names() {
    for ty in ScenarioType::every() {
        assert_eq!(ScenarioType::from_id(ty.id()), Some(ty));
        assert_eq!(ScenarioType::from_name(ty.name()), Some(ty));
        assert_eq!(ty.is_long_tail(), ScenarioType::LONG_TAIL.contains(&ty));
    }
    assert_eq!(ScenarioType::from_id(ScenarioType::ALL.len() + ScenarioType::LONG_TAIL.len()), None);
}

#[test]
fn long_tail_settings_shape_the_scene_and_impossible_ones_are_refused() {
    use longtail_config::LongTailConfig;
    let ty = ScenarioType::JaywalkerBehindParkedVehicle;
    let default = LongTailConfig::default();
    assert_eq!(bytes(&generate_with(ty, 4, &default).unwrap()), bytes(&generate(ty, 4).unwrap()));
    let mut one = LongTailConfig::default();
    one.jaywalker.parked_vehicles_max = 1;
    let sc = generate_with(ty, 4, &one).unwrap();
    let parked =
        sc.agents.iter().filter(|a| a.kind == AgentKind::Vehicle && crate::agents::idm::stands_through_log(a)).count();
    assert_eq!(parked, 1);
    classify::matches_type(&sc, ty).unwrap();
    let mut none = LongTailConfig::default();
    none.jaywalker.parked_vehicles_max = 0;
    let err = generate_with(ty, 4, &none).unwrap_err().to_string();
    assert!(err.contains("jaywalker.parked_vehicles_max"), "{err}");
}

#[test]
fn harder_variants_add_their_event_and_keep_their_type() {
    let hard_types = [ScenarioType::TraversingPickupDropoff, ScenarioType::ChangingLane];
    for ty in hard_types {
        for seed in SEEDS {
            let hard = generate(ty, seed | HARD_VARIANT_SEED_BIT).unwrap_or_else(|e| panic!("{e}"));
            assert_eq!(hard.scenario_type, Some(ty));
            assert_expert_comfortable_and_collision_free(&hard);
            assert!(hard.notes.iter().any(|n| n.starts_with("harder variant")), "{}: {:?}", hard.name, hard.notes);
            // The jaywalker family's own classifier recognises the event.
            let view = classify::View::new(&hard);
            longtail::matches_family(&view, ScenarioType::JaywalkerBehindParkedVehicle)
                .unwrap_or_else(|e| panic!("{}: {e}", hard.name));
            let plain = generate(ty, seed).unwrap();
            assert!(!plain.notes.iter().any(|n| n.starts_with("harder variant")));
            assert!(
                longtail::matches_family(&classify::View::new(&plain), ScenarioType::JaywalkerBehindParkedVehicle)
                    .is_err()
            );
        }
    }
    // The lane closed ahead: cones in the expert's lane at t0 that it leaves before reaching.
    for ty in [ScenarioType::HighMagnitudeSpeed, ScenarioType::BehindLongVehicle, ScenarioType::FollowingLaneWithLead] {
        assert_eq!(types::hard_variant(ty), Some(types::HardVariant::LaneClosedAhead));
        for seed in SEEDS {
            let hard = generate(ty, seed | HARD_VARIANT_SEED_BIT).unwrap_or_else(|e| panic!("{e}"));
            assert_eq!(hard.scenario_type, Some(ty));
            assert_expert_comfortable_and_collision_free(&hard);
            assert!(hard.notes.iter().any(|n| n.starts_with("harder variant: lane")), "{:?}", hard.notes);
            let cones = |sc: &Scenario| sc.agents.iter().filter(|a| a.kind == AgentKind::TrafficCone).count();
            let plain = generate(ty, seed).unwrap();
            assert!(
                cones(&hard) >= cones(&plain) + 6,
                "{}: {} cones, {} in the plain one",
                hard.name,
                cones(&hard),
                cones(&plain)
            );
        }
    }
    // Types without a harder variant draw the standard one under the bit as well.
    let sc = generate(ScenarioType::StoppingWithLead, 1 | HARD_VARIANT_SEED_BIT).unwrap();
    assert!(!sc.notes.iter().any(|n| n.starts_with("harder variant")));
}
