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
