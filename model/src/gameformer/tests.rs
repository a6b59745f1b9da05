//! Whole-network tests on small synthetic scenes.

use asyncdriver_protocol::SceneFrame;
use asyncdriver_protocol::dims::*;
use candle_core::{DType, Device, Tensor};
use candle_nn::{AdamW, Optimizer, ParamsAdamW, VarBuilder, VarMap};

use super::*;
use crate::multimodal::synthetic::Lcg;

/// A plausible scene: the ego driving straight at `speed`, a few neighbours, lanes, one
/// crosswalk and two route lanes; plus the matching future targets `(80, 3)` and `(20, 80, 3)`.
fn synthetic_scene(seed: u64) -> (Box<SceneFrame>, Vec<f32>, Vec<f32>) {
    let mut rng = Lcg(seed);
    let mut f = SceneFrame::boxed_zeroed();
    let speed = rng.range(3.0, 12.0);
    let curvature = rng.range(-0.02, 0.02);
    let dt = STEP_S as f32;
    for (i, row) in f.ego_agent_past.iter_mut().enumerate() {
        let t = (i as f32 - (EGO_PAST_STEPS - 1) as f32) * dt;
        row[ego::X] = speed * t;
        row[ego::VX] = speed;
    }
    let neighbors = 3 + (seed % 3) as usize;
    f.neighbor_count = neighbors as u32;
    for a in 0..neighbors {
        let (x0, y0) = (rng.range(-10.0, 40.0), rng.range(-8.0, 8.0));
        let v = rng.range(0.0, 10.0);
        for (i, row) in f.neighbor_agents_past[a].iter_mut().enumerate() {
            let t = (i as f32 - (NEIGHBOR_PAST_STEPS - 1) as f32) * dt;
            row[neighbor::X] = x0 + v * t;
            row[neighbor::Y] = y0;
            row[neighbor::VX] = v;
            row[neighbor::LENGTH] = 4.5;
            row[neighbor::WIDTH] = 1.9;
            row[neighbor::IS_VEHICLE] = 1.0;
        }
    }
    let lanes = 6;
    f.lane_count = lanes as u32;
    for l in 0..lanes {
        let y = (l as f32 - 2.5) * 3.5;
        for (p, pt) in f.map_lanes[l].iter_mut().enumerate() {
            pt[lane::X] = -20.0 + 2.0 * p as f32 + 0.01;
            pt[lane::Y] = y;
            pt[lane::LIGHT_UNKNOWN] = 1.0;
        }
    }
    f.crosswalk_count = 1;
    for (p, pt) in f.map_crosswalks[0].iter_mut().enumerate() {
        let a = p as f32 / CROSSWALK_POINTS as f32 * std::f32::consts::TAU;
        pt[polyline::X] = 30.0 + 2.0 * a.cos();
        pt[polyline::Y] = 6.0 * a.sin();
    }
    f.route_lane_count = 2;
    for r in 0..2 {
        for (p, pt) in f.route_lanes[r].iter_mut().enumerate() {
            pt[polyline::X] = 0.5 + 2.0 * p as f32 + 100.0 * r as f32;
            pt[polyline::Y] = 0.0;
        }
    }
    let mut ego_future = vec![0f32; PLAN_POSES * 3];
    for t in 0..PLAN_POSES {
        let s = speed * (t + 1) as f32 * dt;
        ego_future[t * 3] = s;
        ego_future[t * 3 + 1] = 0.5 * curvature * s * s;
        ego_future[t * 3 + 2] = curvature * s;
    }
    let mut nb_future = vec![0f32; MAX_NEIGHBORS * PLAN_POSES * 3];
    for a in 0..neighbors {
        let last = f.neighbor_agents_past[a][NEIGHBOR_PAST_STEPS - 1];
        // The last neighbour leaves the scene half-way (zero rows afterwards).
        let steps = if a + 1 == neighbors { PLAN_POSES / 2 } else { PLAN_POSES };
        for t in 0..steps {
            let i = (a * PLAN_POSES + t) * 3;
            nb_future[i] = last[neighbor::X] + last[neighbor::VX] * (t + 1) as f32 * dt;
            nb_future[i + 1] = last[neighbor::Y];
        }
    }
    (f, ego_future, nb_future)
}

fn batch(seeds: &[u64], dev: &Device) -> (SceneInputs, Targets) {
    let scenes: Vec<_> = seeds.iter().map(|s| synthetic_scene(*s)).collect();
    let frames: Vec<&SceneFrame> = scenes.iter().map(|(f, _, _)| f.as_ref()).collect();
    let inputs = SceneInputs::from_frames(&frames, dev).unwrap();
    let b = seeds.len();
    let ego: Vec<f32> = scenes.iter().flat_map(|(_, e, _)| e.iter().copied()).collect();
    let nb: Vec<f32> = scenes.iter().flat_map(|(_, _, n)| n.iter().copied()).collect();
    let targets = Targets {
        ego_future: Tensor::from_vec(ego, (b, PLAN_POSES, 3), dev).unwrap(),
        neighbors_future: Tensor::from_vec(nb, (b, MAX_NEIGHBORS, PLAN_POSES, 3), dev).unwrap(),
        ego_future_valid: None,
    };
    (inputs, targets)
}

fn max_abs_diff(a: &Tensor, b: &Tensor) -> f32 {
    (a - b).unwrap().abs().unwrap().flatten_all().unwrap().max(0).unwrap().to_scalar::<f32>().unwrap()
}

fn outputs_diff(a: &GameFormerOutput, b: &GameFormerOutput) -> f32 {
    let mut d = max_abs_diff(&a.plan, &b.plan);
    for (la, lb) in a.levels.iter().zip(&b.levels) {
        d = d.max(max_abs_diff(&la.trajectories, &lb.trajectories)).max(max_abs_diff(&la.scores, &lb.scores));
    }
    d
}

fn set_gates(vm: &VarMap, value: f32) {
    let data = vm.data().lock().unwrap();
    let mut n = 0;
    for (name, var) in data.iter() {
        if name.ends_with("injection.gate") {
            let heads = var.dims()[1];
            let values: Vec<f32> = (0..heads).map(|h| value * (1.0 + h as f32)).collect();
            var.set(&Tensor::from_vec(values, (1, heads, 1, 1), var.device()).unwrap()).unwrap();
            n += 1;
        }
    }
    assert!(n > 0, "no gates found");
}

fn feature(cfg: &GameFormerConfig, b: usize, k: usize, dev: &Device) -> Tensor {
    Tensor::randn(0f32, 1.0, (b, k, cfg.feature_dim), dev).unwrap()
}

#[test]
fn forward_shapes_and_finite_outputs() {
    let dev = Device::Cpu;
    let cfg = GameFormerConfig::tiny();
    let vm = VarMap::new();
    let model = GameFormer::load(VarBuilder::from_varmap(&vm, DType::F32, &dev), &cfg).unwrap();
    assert_eq!(model.injections().len(), 2 * cfg.decoder_levels + 2);
    let (inputs, _) = batch(&[1, 2], &dev);
    let out = model.forward_t(&inputs, Some(&feature(&cfg, 2, 1, &dev)), true).unwrap();
    assert_eq!(out.levels.len(), cfg.decoder_levels + 1);
    let n = cfg.decoded_agents();
    for level in &out.levels {
        assert_eq!(level.trajectories.dims(), &[2, n, cfg.modes, cfg.future_steps, 4]);
        assert_eq!(level.scores.dims(), &[2, n, cfg.modes]);
        assert!(level.trajectories.flatten_all().unwrap().to_vec1::<f32>().unwrap().iter().all(|v| v.is_finite()));
    }
    assert_eq!(out.plan.dims(), &[2, cfg.future_steps, 2]);
    // A feature of the wrong width or batch is refused.
    assert!(model.forward_t(&inputs, Some(&Tensor::zeros((2, 1, 7), DType::F32, &dev).unwrap()), false).is_err());
    assert!(model.forward_t(&inputs, Some(&feature(&cfg, 1, 1, &dev)), false).is_err());
}

#[test]
fn paper_config_has_six_injection_blocks() {
    let dev = Device::Cpu;
    let vm = VarMap::new();
    let model = GameFormer::load(VarBuilder::from_varmap(&vm, DType::F32, &dev), &GameFormerConfig::paper()).unwrap();
    assert_eq!(model.injections().len(), 6);
}

#[test]
fn zero_gates_reproduce_the_plain_planner_exactly() {
    let dev = Device::Cpu;
    let cfg = GameFormerConfig::tiny();
    let vm = VarMap::new();
    let injected = GameFormer::load(VarBuilder::from_varmap(&vm, DType::F32, &dev), &cfg).unwrap();
    // The plain network reads the same variables and has no injection blocks at all.
    let plain_cfg = GameFormerConfig { injection: false, ..cfg.clone() };
    let plain = GameFormer::load(VarBuilder::from_varmap(&vm, DType::F32, &dev), &plain_cfg).unwrap();
    assert!(plain.injections().is_empty());
    let (inputs, _) = batch(&[7], &dev);
    let reference = plain.forward_t(&inputs, None, false).unwrap();
    let one_key = feature(&cfg, 1, 1, &dev);
    let three_keys = feature(&cfg, 1, 3, &dev);
    for f in [None, Some(&one_key), Some(&three_keys)] {
        let out = injected.forward_t(&inputs, f, false).unwrap();
        assert_eq!(outputs_diff(&out, &reference), 0.0, "feature {:?}", f.map(|t| t.dims().to_vec()));
    }
    // The plain network ignores a feature.
    assert_eq!(outputs_diff(&plain.forward_t(&inputs, Some(&one_key), false).unwrap(), &reference), 0.0);

    set_gates(&vm, 0.3);
    for f in [&one_key, &three_keys] {
        let out = injected.forward_t(&inputs, Some(f), false).unwrap();
        assert!(outputs_diff(&out, &reference) > 1e-4, "an open gate must change the output");
    }
    // No feature means no injection, whatever the gates.
    assert_eq!(outputs_diff(&injected.forward_t(&inputs, None, false).unwrap(), &reference), 0.0);
}

#[test]
fn gradients_reach_every_parameter() {
    let dev = Device::Cpu;
    let cfg = GameFormerConfig::tiny();
    let vm = VarMap::new();
    let model = GameFormer::load(VarBuilder::from_varmap(&vm, DType::F32, &dev), &cfg).unwrap();
    // Open gates and two keys, so that W_q, W_k and W_v all shape the output.
    set_gates(&vm, 0.3);
    let (inputs, targets) = batch(&[3, 4], &dev);
    let out = model.forward_t(&inputs, Some(&feature(&cfg, 2, 2, &dev)), true).unwrap();
    let loss = gameformer_loss(&out, &targets).unwrap();
    assert!(loss.total.to_scalar::<f32>().unwrap().is_finite());
    let grads = loss.total.backward().unwrap();
    let data = vm.data().lock().unwrap();
    let mut missing = Vec::new();
    for (name, var) in data.iter() {
        let Some(grad) = grads.get(var.as_tensor()) else {
            missing.push(format!("{name}: not in the graph"));
            continue;
        };
        // Sum of squares in f64: with random weights some attention weights are tiny and their
        // gradients (≈1e-30) would underflow when squared in f32.
        let norm = grad.to_dtype(DType::F64).unwrap().sqr().unwrap().sum_all().unwrap().to_scalar::<f64>().unwrap();
        // A softmax is invariant to a shift shared by all its inputs, so the bias of an
        // attention key projection and the bias of the mode-score output get exactly zero
        // gradient (as in PyTorch); they only have to be in the graph.
        let shift_invariant =
            name.ends_with("k_proj.bias") || name.ends_with("injection.wk.bias") || name.ends_with("score.fc2.bias");
        if !norm.is_finite() || (norm == 0.0 && !shift_invariant) {
            missing.push(format!("{name}: {norm}"));
        }
    }
    assert!(missing.is_empty(), "no gradient for {missing:?} of {}", data.len());
}

#[test]
fn safetensors_round_trip() {
    let dev = Device::Cpu;
    let cfg = GameFormerConfig::tiny();
    let vm = VarMap::new();
    let model = GameFormer::load(VarBuilder::from_varmap(&vm, DType::F32, &dev), &cfg).unwrap();
    set_gates(&vm, 0.2);
    let dir = std::env::temp_dir().join(format!("gameformer-roundtrip-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("tiny.safetensors");
    vm.save(&path).unwrap();

    let (inputs, _) = batch(&[11], &dev);
    let f = feature(&cfg, 1, 1, &dev);
    let expected = model.forward_t(&inputs, Some(&f), false).unwrap();

    // Training side: a fresh VarMap (random init), then the saved values.
    let mut vm2 = VarMap::new();
    let restored = GameFormer::load(VarBuilder::from_varmap(&vm2, DType::F32, &dev), &cfg).unwrap();
    assert!(outputs_diff(&restored.forward_t(&inputs, Some(&f), false).unwrap(), &expected) > 0.0);
    vm2.load(&path).unwrap();
    assert_eq!(outputs_diff(&restored.forward_t(&inputs, Some(&f), false).unwrap(), &expected), 0.0);

    // Inference side: plain tensors (the fused kernels run here), equal up to rounding.
    let tensors = candle_core::safetensors::load(&path, &dev).unwrap();
    let frozen = GameFormer::load(VarBuilder::from_tensors(tensors, DType::F32, &dev), &cfg).unwrap();
    let d = outputs_diff(&frozen.forward_t(&inputs, Some(&f), false).unwrap(), &expected);
    assert!(d < 1e-3, "{d}");
    // A checkpoint that lacks a variable is an error, not a silent re-initialisation.
    let mut partial = candle_core::safetensors::load(&path, &dev).unwrap();
    partial.retain(|name, _| !name.ends_with("injection.gate"));
    assert!(GameFormer::load(VarBuilder::from_tensors(partial, DType::F32, &dev), &cfg).is_err());
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn thirty_adamw_steps_overfit_two_scenes() {
    let dev = Device::Cpu;
    let cfg = GameFormerConfig { dropout: 0.0, ..GameFormerConfig::tiny() };
    let vm = VarMap::new();
    let model = GameFormer::load(VarBuilder::from_varmap(&vm, DType::F32, &dev), &cfg).unwrap();
    let (inputs, targets) = batch(&[21, 22], &dev);
    let loss_now = || {
        let out = model.forward_t(&inputs, None, false).unwrap();
        gameformer_loss(&out, &targets).unwrap().total.to_scalar::<f32>().unwrap()
    };
    let initial = loss_now();
    let params = ParamsAdamW { lr: 1e-2, weight_decay: 0.0, ..Default::default() };
    let mut opt = AdamW::new(vm.all_vars(), params).unwrap();
    for _ in 0..30 {
        let out = model.forward_t(&inputs, None, true).unwrap();
        let loss = gameformer_loss(&out, &targets).unwrap();
        opt.backward_step(&loss.total).unwrap();
    }
    let last = loss_now();
    assert!(last < 0.5 * initial, "loss {initial} → {last}");
    let out = model.forward_t(&inputs, None, false).unwrap();
    let (ade, _) = loss::plan_displacement_errors(&out.plan, &targets).unwrap();
    assert!(ade.is_finite());
}

#[test]
fn unmasked_inference_equals_the_full_forward() {
    let dev = Device::Cpu;
    let cfg = GameFormerConfig::tiny();
    let vm = VarMap::new();
    let model = GameFormer::load(VarBuilder::from_varmap(&vm, DType::F32, &dev), &cfg).unwrap();
    set_gates(&vm, 0.3);
    for seed in [3, 11] {
        let (mut frame, _, _) = synthetic_scene(seed);
        // A lane with one missing point masks one of its groups only; a route lane that
        // starts with a missing point masks the first route token, which the planner keeps.
        frame.map_lanes[2][13][lane::X] = 0.0;
        frame.route_lanes[0][0][polyline::X] = 0.0;
        let inputs = SceneInputs::from_frame(&frame, &dev).unwrap();
        let f = feature(&cfg, 1, 1, &dev);
        for feature in [None, Some(&f)] {
            let full = model.forward_t(&inputs, feature, false).unwrap();
            let enc = model.encode_unmasked(&inputs, feature).unwrap();
            // 21 actors + 5 lanes × 5 groups + 4 of the broken lane's + 3 crosswalk groups.
            assert_eq!(enc.encoding.dim(1).unwrap(), 21 + 5 * 5 + 4 + 3);
            let fast = model.decode_unmasked(&enc, &inputs, feature).unwrap();
            let diff = outputs_diff(&fast, &full);
            assert!(diff < 1e-4, "seed {seed}: {diff}");
        }
    }
    // A scene without any map element still encodes (actors only).
    let (mut frame, _, _) = synthetic_scene(5);
    frame.map_lanes.as_flattened_mut().as_flattened_mut().fill(0.0);
    frame.map_crosswalks.as_flattened_mut().as_flattened_mut().fill(0.0);
    let inputs = SceneInputs::from_frame(&frame, &dev).unwrap();
    let full = model.forward_t(&inputs, None, false).unwrap();
    let enc = model.encode_unmasked(&inputs, None).unwrap();
    assert_eq!(enc.encoding.dim(1).unwrap(), 21);
    assert!(outputs_diff(&model.decode_unmasked(&enc, &inputs, None).unwrap(), &full) < 1e-4);
    // Batches of more than one take the full path only.
    let (two, _) = batch(&[1, 2], &dev);
    assert!(model.encode_unmasked(&two, None).is_err());
}

#[test]
fn inference_kernels_match_the_training_path() {
    // The same weights as trainable variables (tensor-op paths) and as plain tensors, as a
    // safetensors checkpoint gives them (LSTM recurrence and future-encoder kernels).
    let dev = Device::Cpu;
    let cfg = GameFormerConfig { d_model: 24, heads: 2, ..GameFormerConfig::tiny() };
    let vm = VarMap::new();
    let trainable = GameFormer::load(VarBuilder::from_varmap(&vm, DType::F32, &dev), &cfg).unwrap();
    set_gates(&vm, 0.2);
    let plain = layers::untracked_tensors(&vm).unwrap();
    let inference = GameFormer::load(VarBuilder::from_tensors(plain, DType::F32, &dev), &cfg).unwrap();
    let f = feature(&cfg, 1, 1, &dev);
    for seed in [4, 9] {
        let (inputs, _) = batch(&[seed], &dev);
        let reference = trainable.forward_t(&inputs, Some(&f), false).unwrap();
        let full = inference.forward_t(&inputs, Some(&f), false).unwrap();
        assert!(outputs_diff(&full, &reference) < 1e-4, "seed {seed}: {}", outputs_diff(&full, &reference));
        let enc = inference.encode_unmasked(&inputs, Some(&f)).unwrap();
        let fast = inference.decode_unmasked(&enc, &inputs, Some(&f)).unwrap();
        assert!(outputs_diff(&fast, &reference) < 1e-4, "seed {seed}: {}", outputs_diff(&fast, &reference));
    }
}
