//! Stage A on the real SmolLM2 model: steps on one Planning-QA pair lower its answer loss, the
//! heads' loss on the scene's feature prompt is part of each step, and a run resumes from its
//! checkpoint where it stopped. Needs the model (`scripts/fetch-model.sh`).

use asyncdriver_model::llm::model_path::model_for_tests;
use asyncdriver_sim::scenario::ScenarioType;
use asyncdriver_train::align::{AlignSpec, Aligner};
use asyncdriver_train::dataset::{Part, PlannedScenario};
use asyncdriver_train::qa::{self, QaFamily};
use asyncdriver_train::qa_eval::Answerer;

#[test]
fn alignment_steps_fit_a_pair_and_resume_from_the_checkpoint() {
    let Some(model) = model_for_tests().unwrap_or_else(|e| panic!("{e}")) else { return };
    let plan = PlannedScenario {
        scenario_type: ScenarioType::FollowingLaneWithLead,
        seed: 11,
        part: Part::Train,
        commands: vec![],
        edits: vec![],
    };
    let pairs = qa::scenario_pairs(&plan, 20).unwrap();
    let pair = pairs.iter().find(|p| p.family == QaFamily::LaneLeft).unwrap();
    let spec = AlignSpec { lr: 1e-3, steps: 10, ..AlignSpec::default() };
    let mut aligner = Aligner::new(&model, spec, &candle_core::Device::Cpu).unwrap();
    let before = aligner.loss(pair).unwrap().0.to_scalar::<f32>().unwrap();
    for _ in 0..4 {
        let log = aligner.step(pair).unwrap();
        assert!(log.loss.is_finite() && log.map_tokens > 0 && log.answer_tokens >= 2, "{log:?}");
        // The heads read the daemon's feature prompt of the same scene (a lane is under the car).
        let heads = log.heads_loss.expect("the heads' loss");
        assert!(heads.is_finite() && (log.loss - log.lm_loss - heads).abs() < 1e-3, "{log:?}");
    }
    let after = aligner.loss(pair).unwrap().0.to_scalar::<f32>().unwrap();
    assert!(after < 0.5 * before, "answer loss {before} → {after}");
    let run = tempfile::tempdir().unwrap();
    let dir = run.path().join("latest");
    aligner.save(&dir).unwrap();
    let resumed = Aligner::resume(&model, &dir, &candle_core::Device::Cpu).unwrap();
    assert_eq!(resumed.state(), aligner.state());
    let again = resumed.loss(pair).unwrap().0.to_scalar::<f32>().unwrap();
    assert!((again - after).abs() < 1e-5, "{again} vs {after}: the checkpoint is not the run");

    // The checkpoint merged into the daemon's inference path answers the fitted pair greedily.
    let answerer = Answerer::of_run(&model, run.path()).unwrap();
    assert!(answerer.weights_name().contains("+lora:"), "{}", answerer.weights_name());
    let answer = answerer.answer(pair, 12).unwrap();
    println!("answer loss {before} → {after}; greedy answer {answer:?} (expected {:?})", pair.answer);
    assert!(qa::is_correct(pair, &answer), "{answer:?} for {:?} after the loss fell to {after}", pair.answer);
}
