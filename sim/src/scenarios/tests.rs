use super::*;

#[test]
fn diag_attempt_stats() {
    for ty in ScenarioType::ALL {
        let mut ok = 0;
        let mut reasons: Vec<String> = vec![];
        let t = std::time::Instant::now();
        let n = 12;
        for a in 0..n {
            match generate_attempt(ty, 7, a) {
                Ok(_) => ok += 1,
                Err(e) => reasons.push(e.chars().take(110).collect()),
            }
        }
        println!("{ty}: {ok}/{n} ok, {:.0} ms/attempt", t.elapsed().as_secs_f64() * 1000.0 / n as f64);
        for r in reasons.iter().take(4) {
            println!("    {r}");
        }
    }
}

#[test]
fn diag_profile() {
    let ty = ScenarioType::WaitingForPedestrianToCross;
    let mut ctx = types::Ctx::new(ChaCha8Rng::seed_from_u64(attempt_seed(ty, 7, 0)));
    let d = types::build(ty, &mut ctx).unwrap();
    let w = &d.world;
    let path = &w.paths[w.vehicles[0].path];
    println!("crossings {:?}", path.crossings);
    println!("crosswalks {}", d.map.crosswalks.len());
    let ped = &w.pedestrians[0];
    println!("ped path {:?} start {}", ped.path.points(), ped.start);
}

#[test]
fn diag_timing() {
    use std::time::Instant;
    let ty = ScenarioType::NearMultipleVehicles;
    let mut ctx = types::Ctx::new(ChaCha8Rng::seed_from_u64(attempt_seed(ty, 7, 0)));
    let t = Instant::now();
    let d = types::build(ty, &mut ctx).unwrap();
    println!("build {:?} vehicles {}", t.elapsed(), d.world.vehicles.len());
    let t = Instant::now();
    let roll = d.world.rollout(&d.map, LOG_LEN, DT).unwrap();
    println!("rollout {:?}", t.elapsed());
    let _ = roll;
    let t = Instant::now();
    let mut sc = types::assemble(ty, 7, d).unwrap();
    println!("assemble {:?}", t.elapsed());
    let t = Instant::now();
    sc.validate().unwrap();
    println!("validate {:?}", t.elapsed());
    let t = Instant::now();
    let _ = classify::check_expert(&sc);
    println!("expert {:?}", t.elapsed());
    let t = Instant::now();
    let _ = classify::check_background(&sc);
    println!("bg {:?}", t.elapsed());
    let t = Instant::now();
    let _ = classify::matches_type(&sc, ty);
    println!("classify {:?}", t.elapsed());
}
