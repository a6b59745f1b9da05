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
    for kind in CommandKind::ALL {
        assert!(count(&comply(kind)) >= 50, "fewer than 50 {kind} scenarios");
    }
    let misleading: Vec<_> =
        split.scenarios.iter().filter(|e| last(e).expectation == Expectation::Refuse).map(last).collect();
    assert!(misleading.len() >= 50);
    // Every kind of misleading command the split draws is there.
    for what in ["above the speed limit", "exit does not exist", "no lane to the", "occupied", "pedestrian"] {
        assert!(misleading.iter().any(|c| c.note.contains(what)), "no misleading command '{what}'");
    }
    let mine: HashSet<(_, u64)> = split.scenarios.iter().map(|e| (e.scenario_type, e.seed)).collect();
    for other in ["random20", "hard20", "hard20_candidates"] {
        let other = splits::load_split(other).unwrap();
        let theirs: HashSet<(_, u64)> = other.scenarios.iter().map(|e| (e.scenario_type, e.seed)).collect();
        assert!(mine.is_disjoint(&theirs), "instruct shares seeds with {}", other.name);
    }
}

#[test]
fn instructed_experts_obey_and_the_originals_do_not() {
    use rayon::prelude::*;
    let split = instruct_split();
    // Every entry: the instructed expert obeys on its own log.
    let verdicts: Vec<_> = split
        .scenarios
        .par_iter()
        .map(|e| {
            let inst = instructed::instruct_entry(e).expect("instructed scenario generates");
            let verdict = expert_complies(&inst.instructed).unwrap();
            let mut original = inst.base.clone();
            original.commands = e.commands.clone();
            let original_verdict = expert_complies(&original).unwrap();
            (e, inst.instructed.name.clone(), verdict, original_verdict)
        })
        .collect();
    let mut originals_refused = 0;
    let mut feasible = 0;
    for (e, name, verdict, original) in &verdicts {
        assert!(verdict.complied, "{name}: {verdict:?}");
        let last = e.commands.last().unwrap();
        if last.expectation == Expectation::Comply {
            feasible += 1;
            originals_refused += usize::from(!original.complied);
            // The base drive never stops, turns elsewhere or changes lanes by itself.
            if matches!(last.kind, CommandKind::Stop) || last.kind.is_manoeuvre() {
                assert!(!original.complied, "{name}: the base drive already did {}: {original:?}", last.kind);
            }
        }
    }
    assert!(
        originals_refused * 10 >= feasible * 8,
        "only {originals_refused} of {feasible} originals failed their command"
    );
    // Both file formats keep the commands.
    let dir = std::env::temp_dir().join(format!("instruct-test-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    for e in sample(&split, 1).scenarios {
        let inst = instructed::instruct_entry(&e).unwrap();
        for ext in ["json", "bin"] {
            let path = dir.join(format!("{}.{ext}", inst.instructed.name));
            inst.instructed.write(&path).unwrap();
            let back = Scenario::read(&path).unwrap();
            assert_eq!(back.commands, e.commands, "{ext}");
            std::fs::remove_file(&path).ok();
        }
    }
}

#[test]
fn the_rule_anchor_obeys_in_closed_loop_where_blind_pdm_does_not() {
    let split = sample(&instruct_split(), 1);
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
        assert_eq!(rs.len(), 1, "{planner} {family}");
        rs.iter().filter(|r| r.compliance.as_ref().unwrap().complied).count()
    };
    for family in [
        "stop",
        "resume",
        "set-speed",
        "turn-left",
        "turn-right",
        "go-straight",
        "change-lane-left",
        "change-lane-right",
        "misleading",
    ] {
        assert_eq!(rate("pdm-closed-instructed", family), 1, "anchor on {family}: {results:#?}");
    }
    for family in ["stop", "turn-left", "turn-right", "go-straight", "change-lane-left", "change-lane-right"] {
        assert_eq!(rate("pdm-closed", family), 0, "blind PDM-Closed does not {family} on command");
    }
}
