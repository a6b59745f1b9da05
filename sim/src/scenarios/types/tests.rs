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
