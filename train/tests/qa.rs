//! Planning-QA pairs: every family is asked, the answers follow the rules from the expert's own
//! log, the scene a pair names rebuilds the frame the planner dataset cuts, and generation is
//! deterministic.

use asyncdriver_sim::command::CommandKind;
use asyncdriver_sim::observation::ObservationConfig;
use asyncdriver_sim::scenario::ScenarioType;
use asyncdriver_sim::scenarios::splits::load_split;
use asyncdriver_sim::scenarios::{self, instructed};
use asyncdriver_train::dataset::{self, Part, PlannedScenario};
use asyncdriver_train::qa::{self, QaFamily};

fn planned(ty: ScenarioType, seed: u64, e: Option<&asyncdriver_sim::scenarios::splits::SplitEntry>) -> PlannedScenario {
    PlannedScenario {
        scenario_type: ty,
        seed,
        part: Part::Train,
        commands: e.map(|e| e.commands.clone()).unwrap_or_default(),
        edits: e.map(|e| e.edits.clone()).unwrap_or_default(),
    }
}

#[test]
fn pairs_follow_the_rules_and_name_their_scene() {
    let plan = planned(ScenarioType::FollowingLaneWithLead, 11, None);
    let sc = scenarios::generate(plan.scenario_type, plan.seed).unwrap();
    let pairs = qa::scenario_pairs(&plan, 10).unwrap();
    assert_eq!(pairs, qa::scenario_pairs(&plan, 10).unwrap(), "deterministic");
    for family in QaFamily::ALL.into_iter().filter(|&f| f != QaFamily::Command) {
        assert!(pairs.iter().any(|p| p.family == family), "{family} missing");
    }
    assert!(pairs.iter().all(|p| p.family != QaFamily::Command), "no command in a plain scene");
    assert!(pairs.iter().all(|p| p.answer.ends_with('.') && p.part == qa::qa_part(11)));
    // Every reference answer scores as right, and its numbers are the answer's own.
    for p in &pairs {
        assert!(qa::is_correct(p, &p.answer), "{p:?}");
        if !p.family.is_categorical() {
            assert_eq!(qa::numbers_in(&p.answer), p.numbers, "{p:?}");
        }
    }
    // Waypoint answers are the expert's positions every 0.5 s in its own frame.
    for p in pairs.iter().filter(|p| p.family == QaFamily::InstructionWaypoints) {
        let step = p.log_step as usize;
        assert_eq!(p.numbers.len(), 2 * qa::WAYPOINTS);
        let anchor = sc.ego[step].rear_axle;
        for j in 0..qa::WAYPOINTS {
            let q = anchor.to_local(&sc.ego[step + (j + 1) * qa::WAYPOINT_STEP].rear_axle);
            assert!((p.numbers[2 * j] - q.x).abs() <= 0.051 && (p.numbers[2 * j + 1] - q.y).abs() <= 0.051);
        }
        let speed = sc.ego[step].speed();
        assert!(p.question.contains(&format!("drives at {speed:.1} m/s")), "{}", p.question);
    }
    // A lead vehicle's gap and speed answer in numbers.
    for p in pairs.iter().filter(|p| p.family == QaFamily::LeadVehicle) {
        assert!(p.numbers.is_empty() == (p.answer == "none."), "{p:?}");
    }
    // The scene a pair names is the frame the planner dataset cuts at that step.
    let samples = dataset::scenario_samples(&sc, plan.seed, 10, &ObservationConfig::training(), None);
    let p = &pairs[pairs.len() / 2];
    let s = samples.iter().find(|s| s.log_step == p.log_step).expect("same steps");
    assert!(*p.scene_frame(&sc) == *s.frame, "the pair's frame differs from the sample's");
}

#[test]
fn a_stop_command_is_asked_while_it_is_carried_out() {
    let split = load_split("instruct").unwrap();
    let e = split.scenarios.iter().find(|e| e.commands.len() == 1 && e.commands[0].kind == CommandKind::Stop).unwrap();
    let plan = planned(e.scenario_type, e.seed, Some(e));
    let sc = instructed::instruct_entry(e).unwrap().instructed;
    let pairs = qa::scenario_pairs(&plan, 5).unwrap();
    let t_cmd = e.commands[0].t_cmd;
    let commands: Vec<_> = pairs.iter().filter(|p| p.family == QaFamily::Command).collect();
    assert!(!commands.is_empty());
    for p in &commands {
        let t = sc.ego[p.log_step as usize].time_s;
        assert!(t >= t_cmd - 1e-9 && t <= t_cmd + qa::COMMAND_WINDOW_S + 1e-9, "{t}");
        assert_eq!(p.answer, "stop in the current lane and wait.");
        assert!(p.question.contains("\"stop\""), "{}", p.question);
    }
    // Once the expert is at rest, its speed command is `stop`.
    let at_rest = pairs
        .iter()
        .filter(|p| p.family == QaFamily::ControlInstruction)
        .filter(|p| sc.ego[p.log_step as usize + qa::WAYPOINT_STEP].speed() < qa::STOP_SPEED)
        .collect::<Vec<_>>();
    assert!(!at_rest.is_empty());
    assert!(at_rest.iter().all(|p| p.answer == "stop."));
}
