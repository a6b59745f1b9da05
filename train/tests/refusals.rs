//! The LLM daemon's refusals ([`asyncdriver_llm::feasibility`], replayed by
//! [`dataset::refusal_times`]) against the map's truth on the `instruct` split: no feasible
//! manoeuvre is refused, and every command for a lane or a junction exit the map lacks is.

use asyncdriver_sim::command::Expectation;
use asyncdriver_sim::observation::ObservationConfig;
use asyncdriver_sim::scenarios::instructed;
use asyncdriver_sim::scenarios::splits::load_split;
use asyncdriver_train::dataset;

#[test]
fn the_daemon_refuses_exactly_the_lanes_and_exits_that_do_not_exist() {
    let split = load_split("instruct").expect("the instruct split loads");
    let obs = ObservationConfig::simulation();
    let (mut kept, mut refused, mut wrong) = (0, 0, Vec::new());
    for e in split.scenarios.iter().filter(|e| e.commands.iter().any(|c| c.kind.is_manoeuvre())) {
        let sc = instructed::instruct_entry(e).expect("instructed scenario").instructed;
        let times = dataset::refusal_times(&sc, &obs);
        for (c, at) in e.commands.iter().zip(&times) {
            if !c.kind.is_manoeuvre() {
                assert_eq!(*at, None, "{}: only manoeuvres are refused", sc.name);
                continue;
            }
            // The generator's notes name why a misleading command is wrong.
            let missing = c.expectation == Expectation::Refuse
                && (c.note.starts_with("no lane to the") || c.note == "the next junction has no such exit");
            match (missing, at) {
                (true, Some(t)) => {
                    refused += 1;
                    // Refused from the scene at the command, not seconds later.
                    if *t > c.t_cmd + 0.5 {
                        wrong.push(format!("{}: refused only at {t:.1} s", sc.name));
                    }
                }
                (false, None) => kept += 1,
                (true, None) => wrong.push(format!("{}: {} ({}) not refused", sc.name, c.kind.name(), c.note)),
                (false, Some(t)) => wrong.push(format!("{}: {} refused at {t:.1} s", sc.name, c.kind.name())),
            }
        }
    }
    println!("{kept} manoeuvres kept, {refused} refused");
    assert!(wrong.is_empty(), "{} disagreements:\n{}", wrong.len(), wrong.join("\n"));
    assert!(kept >= 250 && refused >= 8, "{kept} kept, {refused} refused");
}
