//! Dataset and training-loop tests on tiny data.

use asyncdriver_model::gameformer::{GameFormer, GameFormerConfig};
use asyncdriver_protocol::dims::neighbor;
use asyncdriver_sim::observation::ObservationConfig;
use asyncdriver_sim::scenario::ScenarioType;
use asyncdriver_sim::scenarios;
use asyncdriver_train::augment::AugmentSpec;
use asyncdriver_train::dataset::{
    self, DEFAULT_BASE_SEED, FUTURE_STEPS, Part, Sample, decode_sample, encode_sample, plan_scenarios, training_seed,
};
use asyncdriver_train::fit::{FitConfig, Trainer, latest_checkpoint};
use candle_core::{DType, Device, Tensor};
use candle_nn::VarBuilder;
use std::collections::HashSet;
use std::sync::OnceLock;

/// Samples of one generated training scenario (cut once, shared by the tests).
fn samples() -> &'static [Sample] {
    static SAMPLES: OnceLock<Vec<Sample>> = OnceLock::new();
    SAMPLES.get_or_init(|| {
        let ty = ScenarioType::FollowingLaneWithLead;
        let seed = training_seed(DEFAULT_BASE_SEED, ty, 0);
        let sc = scenarios::generate(ty, seed).unwrap();
        dataset::scenario_samples(&sc, seed, 10, &ObservationConfig::training(), None)
    })
}

fn tiny_fit(epochs: usize, batch: usize) -> FitConfig {
    FitConfig {
        preset: "tiny".into(),
        dropout: Some(0.0),
        epochs,
        batch,
        lr: 1e-2,
        checkpoint_every: 1000,
        log_every: 1000,
        val_batch: 4,
        ..FitConfig::default()
    }
}

#[test]
fn dataset_excludes_eval_seeds() {
    let excluded = dataset::eval_exclusions().unwrap();
    // random20 (280), hard20_candidates (1400), hard20_v2_candidates (1400), instruct (450),
    // longtail (120) and longtail_candidates (600) are disjoint; hard20, hard20_v2 and
    // longtail_hard20 are subsets of their candidates.
    assert_eq!(excluded.len(), 14 * 20 + 2 * 14 * 100 + 450 + 6 * 20 + 6 * 100);
    let (long_tail, _) = dataset::plan_scenarios_of(&ScenarioType::LONG_TAIL, DEFAULT_BASE_SEED, 10, 10, &excluded);
    assert_eq!(long_tail.len(), 6 * 10);
    assert!(long_tail.iter().all(|p| p.scenario_type.is_long_tail() && !excluded.contains(&(p.scenario_type, p.seed))));
    // Harder variants: only the types that have one, every seed with the variant bit, none of
    // them a hard20_v2 candidate, none repeating a plain training scene's seed.
    let (hard, _) = dataset::plan_hard_variants(DEFAULT_BASE_SEED, 10, 10, &excluded);
    assert_eq!(hard.len(), dataset::hard_variant_types().len() * 10);
    assert_eq!(dataset::hard_variant_types().len(), 5);
    assert!(hard.iter().all(|p| {
        asyncdriver_sim::scenarios::types::hard_variant(p.scenario_type).is_some()
            && p.seed & asyncdriver_sim::scenarios::HARD_VARIANT_SEED_BIT != 0
            && !excluded.contains(&(p.scenario_type, p.seed))
    }));
    let plain_low: HashSet<u64> =
        plan_scenarios(DEFAULT_BASE_SEED, 10, 10, &excluded).0.iter().map(|p| p.seed).collect();
    assert!(hard.iter().all(|p| !plain_low.contains(&(p.seed & !asyncdriver_sim::scenarios::HARD_VARIANT_SEED_BIT))));
    let (plan, skipped) = plan_scenarios(DEFAULT_BASE_SEED, 50, 10, &excluded);
    assert_eq!(plan.len(), 14 * 50);
    assert_eq!(skipped, 0);
    assert!(plan.iter().all(|p| !excluded.contains(&(p.scenario_type, p.seed))));
    assert_eq!(plan.iter().filter(|p| p.part == Part::Val).count(), 14 * 5);

    // A base seed whose first candidates are evaluation scenarios: they are skipped, not used.
    let ty = ScenarioType::ChangingLane;
    let clash: HashSet<_> = (0..3).map(|i| (ty, training_seed(7, ty, i))).collect();
    let mut all = excluded.clone();
    all.extend(clash.iter().copied());
    let (plan, skipped) = plan_scenarios(7, 4, 10, &all);
    assert_eq!(skipped, 3);
    let of_type: Vec<u64> = plan.iter().filter(|p| p.scenario_type == ty).map(|p| p.seed).collect();
    assert_eq!(of_type.len(), 4);
    assert!(of_type.iter().all(|s| !clash.contains(&(ty, *s))));
    assert_eq!(of_type[0], training_seed(7, ty, 3));
}

#[test]
fn instructed_samples_carry_the_daemons_prompt_text() {
    use asyncdriver_sim::command::CommandKind;
    use asyncdriver_sim::scenarios::instructed::Family;
    let excluded = dataset::eval_exclusions().unwrap();
    let plan =
        dataset::plan_instructed(dataset::DEFAULT_INSTRUCTED_BASE_SEED, 1, 10, &excluded).expect("instructed plan");
    assert_eq!(plan.len(), Family::ALL.len());
    assert!(plan.iter().all(|p| !p.commands.is_empty() && !excluded.contains(&(p.scenario_type, p.seed))));
    let stop = plan.iter().find(|p| p.commands.len() == 1 && p.commands[0].kind == CommandKind::Stop).unwrap();
    let sc = asyncdriver_sim::scenarios::instructed::instruct(stop.scenario_type, stop.seed, &stop.commands)
        .unwrap()
        .instructed;
    let samples = dataset::scenario_samples(&sc, stop.seed, 5, &ObservationConfig::training(), None);
    let t_cmd = stop.commands[0].t_cmd;
    let before: Vec<_> = samples.iter().filter(|s| sc.ego[s.log_step as usize].time_s < t_cmd).collect();
    let after: Vec<_> = samples.iter().filter(|s| sc.ego[s.log_step as usize].time_s >= t_cmd).collect();
    assert!(!before.is_empty() && !after.is_empty());
    // Before the command: the routing text of the frame; from it on: the daemon's stop text.
    for s in &before {
        assert_eq!(s.prompt_instruction, dataset::prompt_instruction(&s.frame, &[], &[], 0.0));
    }
    assert!(after.iter().all(|s| s.prompt_instruction == "stop."), "{:?}", after[0].prompt_instruction);
    // A set-speed scenario's text names the speed.
    let speed =
        plan.iter().find(|p| p.commands[0].kind == CommandKind::SetSpeed && p.commands[0].target_speed.is_some());
    if let Some(p) = speed {
        let v = p.commands[0].target_speed.unwrap();
        let text = dataset::prompt_instruction(&samples[0].frame, &p.commands, &[], p.commands[0].t_cmd + 0.1);
        assert!(text.contains(&format!("{v}")) || text.contains(&format!("{v:.1}")), "{text}");
    }
}

#[test]
fn sample_targets_are_consistent_with_the_frame() {
    let samples = samples();
    assert!(samples.len() >= 10, "{} samples", samples.len());
    for s in samples {
        assert_eq!(s.ego_future.len(), FUTURE_STEPS);
        // The first future pose is one 0.1 s step from the current rear axle.
        let speed = s.frame.ego_speed;
        let [x0, y0, h0] = s.ego_future[0];
        assert!(x0.hypot(y0) <= 0.1 * speed + 0.3, "step 0 at ({x0}, {y0}) with speed {speed}");
        assert!(h0.abs() < 0.1);
        for w in s.ego_future.windows(2) {
            let dh =
                (w[1][2] - w[0][2] + std::f32::consts::PI).rem_euclid(std::f32::consts::TAU) - std::f32::consts::PI;
            assert!(dh.abs() < 0.2, "heading jumps by {dh}");
            assert!((w[1][0] - w[0][0]).hypot(w[1][1] - w[0][1]) < 4.0);
        }
        // Neighbour rows: futures follow on from the row's current position in the frame.
        let rows = s.neighbor_rows();
        assert_eq!(rows, (s.frame.neighbor_count as usize).min(10));
        assert_eq!(s.neighbors_future.len(), rows * FUTURE_STEPS);
        for r in 0..rows {
            let now = s.frame.neighbor_agents_past[r][20];
            if s.neighbors_future_valid[r * FUTURE_STEPS] {
                let [x, y, _] = s.neighbors_future[r * FUTURE_STEPS];
                let d = (x - now[neighbor::X]).hypot(y - now[neighbor::Y]);
                assert!(d < 0.1 * now[neighbor::VX].hypot(now[neighbor::VY]) + 0.5, "row {r} jumps {d} m");
            }
        }
        assert!(s.instruction.ends_with(". "), "{:?}", s.instruction);
        assert!(s.labels.acceleration <= 2 && s.labels.traffic_light <= 3);
    }
    // Compressed blobs round-trip.
    let blob = encode_sample(&samples[0]).unwrap();
    let back = decode_sample(&blob).unwrap();
    assert_eq!(back.frame, samples[0].frame);
    assert_eq!(back.ego_future, samples[0].ego_future);
    assert_eq!(back.labels, samples[0].labels);
    assert!(blob.len() < 85_640 / 2, "blob {} bytes", blob.len());
}

#[test]
fn shards_round_trip() {
    let dir = tempfile::tempdir().unwrap();
    let blobs: Vec<Vec<u8>> = samples()[..3].iter().map(|s| encode_sample(s).unwrap()).collect();
    let path = dir.path().join("train-00000.bin");
    dataset::write_shard(&path, blobs.clone()).unwrap();
    assert_eq!(dataset::read_shard(&path).unwrap(), blobs);
    std::fs::write(&path, b"not a shard").unwrap();
    assert!(dataset::read_shard(&path).is_err());
}

fn loss_of(trainer: &Trainer, blobs: &[Vec<u8>]) -> f64 {
    trainer.evaluate(blobs).unwrap().loss
}

#[test]
fn thirty_steps_on_four_samples_reduce_the_loss() {
    let dev = Device::Cpu;
    let four: Vec<Sample> = samples()[..4].to_vec();
    let blobs: Vec<Vec<u8>> = four.iter().map(|s| encode_sample(s).unwrap()).collect();
    let mut trainer = Trainer::new(tiny_fit(30, 4), 4, &dev).unwrap();
    // The same seed gives the same initial weights.
    let twin = Trainer::new(tiny_fit(30, 4), 4, &dev).unwrap();
    let initial = loss_of(&trainer, &blobs);
    assert_eq!(initial, loss_of(&twin, &blobs));
    for _ in 0..30 {
        trainer.train_step(&four).unwrap();
    }
    let last = loss_of(&trainer, &blobs);
    assert!(last < 0.5 * initial, "loss {initial} → {last}");
    let metrics = trainer.evaluate(&blobs).unwrap();
    assert!(metrics.plan_ade.is_finite() && metrics.plan_fde >= 0.0);
}

fn params(trainer: &Trainer) -> Vec<(String, Vec<f32>)> {
    let data = trainer.vars.data().lock().unwrap();
    let mut out: Vec<(String, Vec<f32>)> =
        data.iter().map(|(k, v)| (k.clone(), v.as_tensor().flatten_all().unwrap().to_vec1().unwrap())).collect();
    out.sort_by(|a, b| a.0.cmp(&b.0));
    out
}

#[test]
fn resume_continues_with_identical_parameters() {
    let dev = Device::Cpu;
    let data: Vec<Vec<u8>> = samples()[..6].iter().map(|s| encode_sample(s).unwrap()).collect();
    let val = &data[..2];
    // Two epochs of three batches of two; a checkpoint every 2 updates.
    let cfg = FitConfig { checkpoint_every: 2, ..tiny_fit(2, 2) };
    let full_dir = tempfile::tempdir().unwrap();
    let mut full = Trainer::new(cfg.clone(), data.len(), &dev).unwrap();
    full.run(full_dir.path(), &data, val, None, &mut |_, _, _| {}).unwrap();
    assert_eq!(full.state.global_step, 6);

    // The same run stopped after 4 updates (mid epoch 1) and resumed from its checkpoint.
    let dir = tempfile::tempdir().unwrap();
    let mut first = Trainer::new(cfg, data.len(), &dev).unwrap();
    first.run(dir.path(), &data, val, Some(4), &mut |_, _, _| {}).unwrap();
    let latest = latest_checkpoint(dir.path()).unwrap();
    let mut resumed = Trainer::resume(&latest, data.len(), None, &dev).unwrap();
    assert_eq!((resumed.state.global_step, resumed.state.epoch, resumed.state.batch_in_epoch), (4, 1, 1));
    assert_eq!(params(&first), params(&resumed), "checkpoint does not hold the parameters");
    resumed.run(dir.path(), &data, val, None, &mut |_, _, _| {}).unwrap();
    assert_eq!(resumed.state.global_step, 6);
    assert_eq!(params(&full), params(&resumed), "resumed run diverged");
    assert_eq!(full.state.best_val_loss, resumed.state.best_val_loss);

    // The weights load into the inference network from plain safetensors.
    let latest = latest_checkpoint(dir.path()).unwrap();
    let tensors = candle_core::safetensors::load(latest.join("model.safetensors"), &dev).unwrap();
    let text = std::fs::read_to_string(latest.join("gameformer.json")).unwrap();
    let cfg: GameFormerConfig = serde_json::from_str(&text).unwrap();
    assert!(!cfg.injection);
    let model = GameFormer::load(VarBuilder::from_tensors(tensors, DType::F32, &dev), &cfg).unwrap();
    let batch = asyncdriver_train::batch::Batch::from_samples(&samples()[..1], &dev).unwrap();
    let plan: Tensor = model.forward_t(&batch.inputs, None, false).unwrap().plan;
    assert!(plan.flatten_all().unwrap().to_vec1::<f32>().unwrap().iter().all(|v| v.is_finite()));
    assert!(dir.path().join("best/model.safetensors").is_file());
    let log = std::fs::read_to_string(dir.path().join("train_log.jsonl")).unwrap();
    assert_eq!(log.lines().filter(|l| l.contains("\"kind\":\"val\"")).count(), 2);
}

#[test]
fn init_from_starts_a_fresh_run_at_the_given_weights() {
    let dev = Device::Cpu;
    let data: Vec<Vec<u8>> = samples()[..4].iter().map(|s| encode_sample(s).unwrap()).collect();
    let dir = tempfile::tempdir().unwrap();
    let mut first = Trainer::new(tiny_fit(1, 2), data.len(), &dev).unwrap();
    first.run(dir.path(), &data, &data[..2], None, &mut |_, _, _| {}).unwrap();
    let latest = latest_checkpoint(dir.path()).unwrap();

    // Another seed would initialise differently; the loaded weights win.
    let cfg = FitConfig { seed: 99, ..tiny_fit(2, 2) };
    let second = Trainer::init_from(cfg.clone(), data.len(), &latest, &dev).unwrap();
    assert_eq!(params(&first), params(&second));
    assert_eq!((second.state.global_step, second.state.epoch), (0, 0));
    assert_eq!(second.state.init_from.as_deref(), Some(latest.as_path()));
    assert_ne!(params(&Trainer::new(cfg, data.len(), &dev).unwrap()), params(&second));

    // Weights of another network size are refused with a typed error.
    let other = FitConfig { preset: "cpu-default".into(), ..tiny_fit(1, 2) };
    let err = Trainer::init_from(other, data.len(), &latest, &dev).err().expect("size mismatch accepted");
    assert!(matches!(err, asyncdriver_train::fit::FitError::InitMismatch { .. }), "{err}");
}

/// The observation of the data (its static-object rows) travels with the weights: the
/// checkpoint's `gameformer.json` records it, a run started from other weights takes the data's,
/// and a resumed run cannot change it.
#[test]
fn static_object_rows_of_the_data_are_recorded_in_the_checkpoint() {
    let dev = Device::Cpu;
    let data: Vec<Vec<u8>> = samples()[..4].iter().map(|s| encode_sample(s).unwrap()).collect();
    let dir = tempfile::tempdir().unwrap();
    let mut plain = Trainer::new(tiny_fit(1, 2), data.len(), &dev).unwrap();
    plain.set_static_object_rows(0).unwrap();
    plain.run(dir.path(), &data, &data[..2], None, &mut |_, _, _| {}).unwrap();
    let latest = latest_checkpoint(dir.path()).unwrap();

    let mut with_statics = Trainer::init_from(tiny_fit(1, 2), data.len(), &latest, &dev).unwrap();
    with_statics.set_static_object_rows(6).unwrap();
    let out = tempfile::tempdir().unwrap();
    with_statics.run(out.path(), &data, &data[..2], None, &mut |_, _, _| {}).unwrap();
    let saved = latest_checkpoint(out.path()).unwrap();
    let cfg: GameFormerConfig =
        serde_json::from_str(&std::fs::read_to_string(saved.join("gameformer.json")).unwrap()).unwrap();
    assert_eq!(cfg.static_object_rows, 6);

    let mut resumed = Trainer::resume(&saved, data.len(), Some(2), &dev).unwrap();
    assert_eq!(resumed.state.model.static_object_rows, 6);
    let err = resumed.set_static_object_rows(0).unwrap_err();
    assert!(matches!(err, asyncdriver_train::fit::FitError::ObservationChanged { found: 6, expected: 0 }), "{err}");
}

/// A perturbed copy: the ego sits at the offset in the expert's frame, its history drifts into
/// it, its target starts there and ends on the expert's; everything else is the same world seen
/// from the moved ego.
#[test]
fn perturbed_copies_move_the_ego_and_return_to_the_expert() {
    let ty = ScenarioType::FollowingLaneWithLead;
    let seed = training_seed(DEFAULT_BASE_SEED, ty, 0);
    let sc = scenarios::generate(ty, seed).unwrap();
    let spec = AugmentSpec { probability: 1.0, ..AugmentSpec::default() };
    let all = dataset::scenario_samples(&sc, seed, 10, &ObservationConfig::training(), Some(&spec));
    let plain = samples();
    assert_eq!(all.len(), 2 * plain.len());
    for (pair, logged) in all.chunks(2).zip(plain) {
        let (orig, copy) = (&pair[0], &pair[1]);
        // The logged sample is unchanged by asking for copies.
        assert_eq!(orig.perturbation, None);
        assert_eq!(orig.ego_future, logged.ego_future);
        assert_eq!(orig.frame.ego_pose_global, logged.frame.ego_pose_global);
        let [dx, dy, dh] = copy.perturbation.expect("probability 1 gives a copy");
        assert!(dx != 0.0 || dy != 0.0 || dh != 0.0);
        assert_eq!((copy.log_step, &copy.instruction), (orig.log_step, &orig.instruction));

        // The copy's ego pose is the expert's moved by the offset in the expert's frame.
        let [ex, ey, eh] = orig.frame.ego_pose_global;
        let [cx, cy, ch] = copy.frame.ego_pose_global;
        let (lx, ly) = ((cx - ex) * eh.cos() + (cy - ey) * eh.sin(), -(cx - ex) * eh.sin() + (cy - ey) * eh.cos());
        assert!((lx - dx as f64).abs() < 1e-4 && (ly - dy as f64).abs() < 1e-4, "{lx} {ly} vs {dx} {dy}");
        assert!((ch - eh - dh as f64).abs() < 1e-4);

        // The first target is within one step's travel of the moved ego; the last is the expert's
        // end pose, seen from the moved ego.
        let first = copy.ego_future[0];
        let step_travel = orig.ego_future[0][0].hypot(orig.ego_future[0][1]) + 0.05;
        assert!(first[0].hypot(first[1]) < step_travel + 0.1, "{first:?} vs {step_travel}");
        let [fx, fy, fh] = *orig.ego_future.last().unwrap();
        // Expert end pose in the world, then in the copy's frame.
        let (wx, wy) =
            (ex + fx as f64 * eh.cos() - fy as f64 * eh.sin(), ey + fx as f64 * eh.sin() + fy as f64 * eh.cos());
        let (qx, qy) = ((wx - cx) * ch.cos() + (wy - cy) * ch.sin(), -(wx - cx) * ch.sin() + (wy - cy) * ch.cos());
        let last = *copy.ego_future.last().unwrap();
        assert!((last[0] as f64 - qx).abs() < 1e-3 && (last[1] as f64 - qy).abs() < 1e-3, "{last:?} vs {qx} {qy}");
        assert!((last[2] as f64 - (fh as f64 - dh as f64)).abs() < 1e-3);

        // The same neighbours are seen (the world did not move); rows are sorted by distance to
        // the ego, so the moved ego may see them in another order.
        let sorted = |ids: &[u32]| {
            let mut v = ids.to_vec();
            v.sort_unstable();
            v
        };
        assert_eq!(sorted(&copy.neighbor_track_ids), sorted(&orig.neighbor_track_ids));
        assert_eq!(copy.frame.neighbor_count, orig.frame.neighbor_count);
    }
}

#[test]
fn a_log_that_ends_before_the_horizon_gives_masked_samples() {
    use asyncdriver_train::batch::Batch;
    let ty = ScenarioType::FollowingLaneWithLead;
    let seed = training_seed(DEFAULT_BASE_SEED, ty, 0);
    let mut sc = scenarios::generate(ty, seed).unwrap();
    // Keep 4 s past iteration 0, as a short recording would.
    sc.ego.truncate(sc.t0_index + 40 + 1);
    let obs = ObservationConfig::training();
    assert!(dataset::sample_steps(&sc, 5).is_empty(), "no step has the full 8 s future");
    let recorded = dataset::recorded_samples(&sc, seed, 5, &obs);
    // Steps t0, t0 + 5 and t0 + 10 keep at least 3 s of logged future.
    assert_eq!(recorded.len(), 3);
    for s in &recorded {
        let available = (sc.ego.len() - 1 - s.log_step as usize).min(FUTURE_STEPS);
        assert!(available >= dataset::MIN_RECORDED_FUTURE_STEPS);
        assert!(s.ego_future_valid[..available].iter().all(|&v| v));
        assert!(s.ego_future_valid[available..].iter().all(|&v| !v));
        assert!(s.ego_future[available..].iter().all(|p| *p == [0.0; 3]));
    }
    let batch = Batch::from_samples(&recorded, &Device::Cpu).unwrap();
    let valid = batch.targets.ego_future_valid.expect("a masked batch").to_vec2::<f32>().unwrap();
    assert_eq!(valid[0].iter().sum::<f32>() as usize, 40);
    // A batch of full futures carries no mask.
    assert!(Batch::from_samples(&samples()[..2], &Device::Cpu).unwrap().targets.ego_future_valid.is_none());
}
