//! The `instruct` split end to end: its scenarios regenerate, the instructed expert obeys every
//! command (and the uninstructed original does not where it did something else), its seeds stay
//! out of the other evaluation splits, and the rule anchor obeys in closed loop.

use asyncdriver_sim::command::{CommandKind, Expectation};
use asyncdriver_sim::eval::{self, EvalOptions, PlannerKind, ScenarioSet};
use asyncdriver_sim::scenario::Scenario;
use asyncdriver_sim::scenarios::instructed::{self, expert_complies};
use asyncdriver_sim::scenarios::splits::{self, Split};
use asyncdriver_sim::simulation::SimulationConfig;
use std::collections::HashSet;

fn instruct_split() -> Split {
    splits::load_split("instruct").expect("sim/splits/instruct.toml")
}

/// The first `n` entries of each family (by the last command's kind, misleading apart).
fn sample(split: &Split, n: usize) -> Split {
    let mut seen: std::collections::HashMap<String, usize> = Default::default();
    let scenarios = split
        .scenarios
        .iter()
        .filter(|e| {
            let last = e.commands.last().expect("instructed entry");
            let family = match last.expectation {
                Expectation::Refuse => "misleading".to_string(),
                Expectation::Comply => last.kind.name().to_string(),
            };
            let count = seen.entry(family).or_default();
            *count += 1;
            *count <= n
        })
        .cloned()
        .collect();
    Split { scenarios, ..split.clone() }
}

#[test]
fn the_split_has_every_family_and_its_seeds_are_its_own() {
    let split = instruct_split();
    let count = |f: &dyn Fn(&splits::SplitEntry) -> bool| split.scenarios.iter().filter(|e| f(e)).count();
    let last = |e: &splits::SplitEntry| e.commands.last().cloned().unwrap();
    let comply =
        |k: CommandKind| move |e: &splits::SplitEntry| last(e).kind == k && last(e).expectation == Expectation::Comply;
    assert!(count(&comply(CommandKind::Stop)) >= 50);
    assert!(count(&comply(CommandKind::Resume)) >= 50);
    assert!(count(&comply(CommandKind::SetSpeed)) >= 50);
    assert!(count(&|e| last(e).expectation == Expectation::Refuse) >= 50);
    let mine: HashSet<(_, u64)> = split.scenarios.iter().map(|e| (e.scenario_type, e.seed)).collect();
    for other in ["random20", "hard20", "hard20_candidates"] {
        let other = splits::load_split(other).unwrap();
        let theirs: HashSet<(_, u64)> = other.scenarios.iter().map(|e| (e.scenario_type, e.seed)).collect();
        assert!(mine.is_disjoint(&theirs), "instruct shares seeds with {}", other.name);
    }
}

#[test]
fn instructed_experts_obey_and_the_originals_do_not() {
    let split = sample(&instruct_split(), 3);
    let mut originals_refused = 0;
    for e in &split.scenarios {
        let inst = instructed::instruct(e.scenario_type, e.seed, &e.commands).expect("instructed scenario generates");
        // Both file formats keep the commands.
        let dir = std::env::temp_dir().join(format!("instruct-test-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        for ext in ["json", "bin"] {
            let path = dir.join(format!("{}.{ext}", inst.instructed.name));
            inst.instructed.write(&path).unwrap();
            let back = Scenario::read(&path).unwrap();
            assert_eq!(back.commands, e.commands, "{ext}");
            std::fs::remove_file(&path).ok();
        }
        let verdict = expert_complies(&inst.instructed).unwrap();
        assert!(verdict.complied, "{}: {verdict:?}", inst.instructed.name);
        // The original drive judged against the same commands.
        let mut original = inst.base.clone();
        original.commands = e.commands.clone();
        let last = e.commands.last().unwrap();
        if last.expectation == Expectation::Comply {
            let original_verdict = expert_complies(&original).unwrap();
            if !original_verdict.complied {
                originals_refused += 1;
            }
            if last.kind == CommandKind::Stop {
                assert!(
                    !original_verdict.complied,
                    "{}: the base drive did not stop: {original_verdict:?}",
                    original.name
                );
            }
        }
    }
    assert!(originals_refused >= 6, "only {originals_refused} of 9 originals failed their command");
}

#[test]
fn the_rule_anchor_obeys_in_closed_loop_where_blind_pdm_does_not() {
    let split = sample(&instruct_split(), 2);
    let opts = EvalOptions {
        planners: vec![PlannerKind::PdmClosed, PlannerKind::PdmClosedInstructed],
        jobs: 2,
        shard: (0, 1),
        simulation: SimulationConfig::default(),
        progress: false,
    };
    let results = eval::evaluate_set(&ScenarioSet::Split(split.clone()), &opts).unwrap();
    let rate = |planner: &str, family: &str| {
        let rs: Vec<_> = results
            .iter()
            .filter(|r| r.planner == planner && r.compliance.as_ref().is_some_and(|c| c.family == family))
            .collect();
        assert_eq!(rs.len(), 2, "{planner} {family}");
        rs.iter().filter(|r| r.compliance.as_ref().unwrap().complied).count()
    };
    for family in ["stop", "resume", "set-speed", "misleading"] {
        assert_eq!(rate("pdm-closed-instructed", family), 2, "anchor on {family}: {results:#?}");
    }
    assert_eq!(rate("pdm-closed", "stop"), 0, "blind PDM-Closed does not stop on command");
}
