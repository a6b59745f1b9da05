//! Imitation losses (fact sheet §2.4), built from differentiable ops only.

use candle_core::{D, DType, IndexOp, Result, Tensor};

use super::model::GameFormerOutput;

/// Label smoothing of the mode-score cross-entropy.
pub const SCORE_LABEL_SMOOTHING: f64 = 0.2;
/// Bounds of the predicted log σ in the NLL.
pub const LOG_SIGMA_RANGE: (f64, f64) = (-2.0, 2.0);
/// Transition point of the smooth-L1 loss (PyTorch's default β).
const SMOOTH_L1_BETA: f64 = 1.0;

/// Ground truth of one batch, ego frame of the current state.
#[derive(Debug, Clone)]
pub struct Targets {
    /// `(B, T, ≥2)`: the expert's future rear-axle (x, y, …) at 0.1 … T·0.1 s.
    pub ego_future: Tensor,
    /// `(B, ≥P, T, ≥2)`: the neighbours' futures in the order of the input slots; all-zero where
    /// the agent is missing at that step. Only the first P = `predicted_neighbors` are used.
    pub neighbors_future: Tensor,
    /// `(B, T)` 1.0 / 0.0: whether the log has the expert at that step (a recorded scene may
    /// end before the horizon). `None`: every step is valid, as in generated logs.
    pub ego_future_valid: Option<Tensor>,
}

/// The terms of the loss, each a scalar tensor.
#[derive(Debug, Clone)]
pub struct LossBreakdown {
    /// `level_k + planning`, what training minimises.
    pub total: Tensor,
    /// Σ over levels of (GMM NLL + score cross-entropy).
    pub level_k: Tensor,
    /// Smooth-L1 of the plan plus that of its final point.
    pub planning: Tensor,
    /// The level-k term of each level, level 0 first.
    pub per_level: Vec<Tensor>,
}

/// Smooth L1 (β = 1), mean over all elements: `0.5·m² + (|d| − m)` with `m = min(|d|, 1)`,
/// which is `0.5·d²` below 1 and `|d| − 0.5` above, in ops that all have gradients.
pub fn smooth_l1(pred: &Tensor, target: &Tensor) -> Result<Tensor> {
    smooth_l1_elements(pred, target)?.mean_all()
}

/// The reference's planning loss: smoothL1(plan, GT) + smoothL1(plan[T−1], GT[T−1]).
/// plan `(B, T, 2)`, ego future `(B, T, ≥2)`.
pub fn planning_loss(plan: &Tensor, ego_future: &Tensor) -> Result<Tensor> {
    let gt = ego_future.narrow(D::Minus1, 0, 2)?;
    let t = plan.dim(1)?;
    smooth_l1(plan, &gt)? + smooth_l1(&plan.i((.., t - 1))?, &gt.i((.., t - 1))?)?
}

/// Smooth-L1 of the plan's per-step velocity against the expert's (m/s), mean over steps and
/// axes: `(p[t] − p[t−1]) / dt` with `p[−1]` the origin (the ego now). Positions alone weigh a
/// plan that creeps at 1 m/s where the expert rests by centimetres per step; this term weighs
/// it by its speed. plan `(B, T, 2)`, ego future `(B, T, ≥2)`; every step valid.
pub fn plan_speed_loss(plan: &Tensor, ego_future: &Tensor, dt: f64) -> Result<Tensor> {
    let gt = ego_future.narrow(D::Minus1, 0, 2)?;
    let velocity = |p: &Tensor| -> Result<Tensor> {
        let (b, t, _) = p.dims3()?;
        let start = Tensor::zeros((b, 1, 2), p.dtype(), p.device())?;
        let before = Tensor::cat(&[&start, &p.narrow(1, 0, t - 1)?], 1)?;
        (p - before)? / dt
    };
    smooth_l1(&velocity(plan)?, &velocity(&gt)?)
}

/// Smooth L1 per element (β = 1), no reduction.
fn smooth_l1_elements(pred: &Tensor, target: &Tensor) -> Result<Tensor> {
    let d = (pred - target)?.abs()?;
    let m = d.minimum(SMOOTH_L1_BETA)?;
    (m.sqr()? * 0.5)? + (d - m)?
}

/// [`planning_loss`] over the valid steps only: `valid` `(B, T)` 1.0 / 0.0. The first term is
/// the mean over valid steps; the final-point term counts the samples whose final step is
/// valid (0 when none is). With every step valid this is [`planning_loss`].
pub fn masked_planning_loss(plan: &Tensor, ego_future: &Tensor, valid: &Tensor) -> Result<Tensor> {
    let gt = ego_future.narrow(D::Minus1, 0, 2)?;
    let t = plan.dim(1)?;
    let per_step = smooth_l1_elements(plan, &gt)?.sum(D::Minus1)?;
    let steps = valid.sum_all()?.maximum(1.0)?;
    let along = ((per_step * valid)?.sum_all()? / (steps * 2.0)?)?;
    let final_valid = valid.i((.., t - 1))?;
    let finals = final_valid.sum_all()?.maximum(1.0)?;
    let last = smooth_l1_elements(&plan.i((.., t - 1))?, &gt.i((.., t - 1))?)?.sum(D::Minus1)?;
    let at_end = ((last * final_valid)?.sum_all()? / (finals * 2.0)?)?;
    along + at_end
}

/// One level's imitation loss.
///
/// trajectories `(B, N, M, T, 4)`, scores `(B, N, M)`, ground truth `(B, N, T, 2)`, agent
/// validity `(B, N)` (1.0 / 0.0). Returns the loss and the best mode `(B, N)` (u32).
///
/// Best mode = argmin over modes of the time-mean L2 distance; NLL of the best mode with log σ
/// clamped to [−2, 2], mean over batch, agents and steps; score cross-entropy against the best
/// mode with label smoothing 0.2, weighted by agent validity and averaged over all B·N agents.
pub fn imitation_loss(
    trajectories: &Tensor,
    scores: &Tensor,
    ground_truth: &Tensor,
    agent_valid: &Tensor,
) -> Result<(Tensor, Tensor)> {
    let (b, n, m, t, _) = trajectories.dims5()?;
    let mu = trajectories.narrow(4, 0, 2)?;
    let gt = ground_truth.unsqueeze(2)?;
    // Mode selection needs no gradient.
    let distance = mu.detach().broadcast_sub(&gt)?.sqr()?.sum(D::Minus1)?.sqrt()?.mean(D::Minus1)?;
    let best_mode = distance.argmin(D::Minus1)?;
    let modes = Tensor::arange(0u32, m as u32, trajectories.device())?.reshape((1, 1, m))?;
    let one_hot = modes.broadcast_eq(&best_mode.unsqueeze(D::Minus1)?)?.to_dtype(trajectories.dtype())?;

    // (B, N, T, 4): the best mode's μ and log σ.
    let best = trajectories.broadcast_mul(&one_hot.reshape((b, n, m, 1, 1))?)?.sum(2)?;
    let delta = (ground_truth - best.narrow(3, 0, 2)?)?;
    let log_sigma = best.narrow(3, 2, 2)?.clamp(LOG_SIGMA_RANGE.0, LOG_SIGMA_RANGE.1)?;
    let sigma = log_sigma.exp()?;
    let nll = (log_sigma.sum(D::Minus1)? + ((delta / sigma)?.sqr()?.sum(D::Minus1)? * 0.5)?)?;
    let gmm_loss = nll.mean_all()?;
    debug_assert_eq!(nll.dims(), &[b, n, t]);

    let log_p = candle_nn::ops::log_softmax(scores, D::Minus1)?;
    let smoothed = ((one_hot * (1.0 - SCORE_LABEL_SMOOTHING))? + SCORE_LABEL_SMOOTHING / m as f64)?;
    let cross_entropy = (smoothed * log_p)?.sum(D::Minus1)?.neg()?;
    let score_loss = (cross_entropy * agent_valid)?.mean_all()?;
    Ok(((gmm_loss + score_loss)?, best_mode))
}

/// Level-k loss summed over levels, and the planning loss.
///
/// Validity: a neighbour step is valid when its GT x ≠ 0; invalid neighbour steps have their
/// predictions zeroed before the loss (so they add 0, as in the reference). A neighbour's score
/// term counts when its GT x at the first step ≠ 0. The ego is always valid (the reference
/// drops the ego's score term when its first future x is exactly 0, i.e. when it stands still;
/// we keep it, matching the encoder's never-masked ego).
pub fn gameformer_loss(output: &GameFormerOutput, targets: &Targets) -> Result<LossBreakdown> {
    let last = output.final_level()?;
    let (b, n, _, t, _) = last.trajectories.dims5()?;
    let neighbors = n - 1;
    let ego_gt = targets.ego_future.narrow(D::Minus1, 0, 2)?.unsqueeze(1)?;
    let nb_gt = targets.neighbors_future.narrow(1, 0, neighbors)?.narrow(D::Minus1, 0, 2)?;
    if ego_gt.dims() != [b, 1, t, 2] || nb_gt.dims() != [b, neighbors, t, 2] {
        candle_core::bail!(
            "targets: ego {:?} / neighbours {:?} do not fit predictions {:?}",
            targets.ego_future.dims(),
            targets.neighbors_future.dims(),
            last.trajectories.dims()
        );
    }
    let dtype = last.trajectories.dtype();
    let ground_truth = Tensor::cat(&[&ego_gt, &nb_gt], 1)?;
    // (B, N−1, T): per-step validity of the neighbours.
    let step_valid = nb_gt.i((.., .., .., 0))?.ne(0.0)?.to_dtype(dtype)?;
    let ego_valid = Tensor::ones((b, 1), dtype, ground_truth.device())?;
    let agent_valid = Tensor::cat(&[&ego_valid, &step_valid.i((.., .., 0))?], 1)?;
    // The ego's steps beyond its log are masked like a missing neighbour's (zero GT, zeroed
    // prediction).
    let ego_steps = match &targets.ego_future_valid {
        Some(valid) => valid.to_dtype(dtype)?.reshape((b, 1, t))?,
        None => Tensor::ones((b, 1, t), dtype, ground_truth.device())?,
    };
    let prediction_mask = Tensor::cat(&[&ego_steps, &step_valid], 1)?.reshape((b, n, 1, t, 1))?;

    let mut per_level = Vec::with_capacity(output.levels.len());
    for level in &output.levels {
        let masked = level.trajectories.broadcast_mul(&prediction_mask)?;
        let (loss, _) = imitation_loss(&masked, &level.scores, &ground_truth, &agent_valid)?;
        per_level.push(loss);
    }
    let level_k = Tensor::stack(&per_level, 0)?.sum_all()?;
    let planning = match &targets.ego_future_valid {
        Some(valid) => masked_planning_loss(&output.plan, &targets.ego_future, &valid.to_dtype(dtype)?)?,
        None => planning_loss(&output.plan, &targets.ego_future)?,
    };
    Ok(LossBreakdown { total: (&level_k + &planning)?, level_k, planning, per_level })
}

/// Plan errors for logs: average displacement (m) over the valid steps of the batch, and final
/// displacement over the samples whose final step is valid (0 when none is).
pub fn plan_displacement_errors(plan: &Tensor, targets: &Targets) -> Result<(f32, f32)> {
    let gt = targets.ego_future.narrow(D::Minus1, 0, 2)?;
    let dist = (plan - gt)?.sqr()?.sum(D::Minus1)?.sqrt()?;
    let t = dist.dim(1)?;
    let scalar = |x: Tensor| x.to_dtype(DType::F32)?.to_scalar::<f32>();
    match &targets.ego_future_valid {
        None => Ok((scalar(dist.mean_all()?)?, scalar(dist.i((.., t - 1))?.mean_all()?)?)),
        Some(valid) => {
            let valid = valid.to_dtype(dist.dtype())?;
            let ade = ((&dist * &valid)?.sum_all()? / valid.sum_all()?.maximum(1.0)?)?;
            let final_valid = valid.i((.., t - 1))?;
            let fde = ((dist.i((.., t - 1))? * &final_valid)?.sum_all()? / final_valid.sum_all()?.maximum(1.0)?)?;
            Ok((scalar(ade)?, scalar(fde)?))
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    fn scalar(t: &Tensor) -> f32 {
        t.to_scalar::<f32>().unwrap()
    }

    #[test]
    fn smooth_l1_has_both_branches() {
        let dev = Device::Cpu;
        let p = Tensor::new(&[0.5f32, 3.0, -2.0], &dev).unwrap();
        let z = p.zeros_like().unwrap();
        // (0.125 + 2.5 + 1.5) / 3
        assert!((scalar(&smooth_l1(&p, &z).unwrap()) - 4.125 / 3.0).abs() < 1e-6);
    }

    #[test]
    fn imitation_loss_picks_the_closest_mode_and_matches_a_hand_computation() {
        let dev = Device::Cpu;
        // B 1, N 1, M 2, T 1. Mode 1 is at the GT with log σ = 0 and −3 (clamped to −2).
        let traj =
            Tensor::new(&[5.0f32, 5.0, 0.0, 0.0, 1.0, 2.0, 0.0, -3.0], &dev).unwrap().reshape((1, 1, 2, 1, 4)).unwrap();
        let scores = Tensor::new(&[[[0.0f32, 0.0]]], &dev).unwrap();
        let gt = Tensor::new(&[[[[1.0f32, 2.5]]]], &dev).unwrap();
        let valid = Tensor::new(&[[1.0f32]], &dev).unwrap();
        let (loss, best) = imitation_loss(&traj, &scores, &gt, &valid).unwrap();
        assert_eq!(best.to_vec2::<u32>().unwrap(), vec![vec![1]]);
        // NLL: 0 + (−2) + 0.5·(0.5 / e^−2)² ; CE with equal logits = ln 2 whatever the target.
        let sigma_y = (-2.0f32).exp();
        let expected = -2.0 + 0.5 * (0.5 / sigma_y).powi(2) + std::f32::consts::LN_2;
        assert!((scalar(&loss) - expected).abs() < 1e-4, "{} vs {expected}", scalar(&loss));
        // An invalid agent drops the score term.
        let (loss, _) = imitation_loss(&traj, &scores, &gt, &valid.zeros_like().unwrap()).unwrap();
        assert!((scalar(&loss) - (expected - std::f32::consts::LN_2)).abs() < 1e-4);
    }

    #[test]
    fn planning_loss_counts_the_final_point_twice() {
        let dev = Device::Cpu;
        let plan = Tensor::new(&[[[0.0f32, 0.0], [0.0, 0.0]]], &dev).unwrap();
        let gt = Tensor::new(&[[[0.0f32, 0.0, 0.0], [0.0, 2.0, 0.0]]], &dev).unwrap();
        // mean over 4 values of [0, 0, 0, 1.5] + mean over 2 values of [0, 1.5]
        assert!((scalar(&planning_loss(&plan, &gt).unwrap()) - (1.5 / 4.0 + 1.5 / 2.0)).abs() < 1e-6);
        let targets =
            Targets { ego_future: gt.clone(), neighbors_future: gt.zeros_like().unwrap(), ego_future_valid: None };
        let (ade, fde) = plan_displacement_errors(&plan, &targets).unwrap();
        assert_eq!((ade, fde), (1.0, 2.0));
    }

    #[test]
    fn masked_planning_loss_ignores_steps_beyond_the_log() {
        let dev = Device::Cpu;
        // B 2, T 2: sample 0 has both steps, sample 1 only the first, whose far-off second
        // target must not count.
        let plan = Tensor::new(&[[[0.0f32, 0.0], [0.0, 0.0]], [[0.0, 0.0], [0.0, 0.0]]], &dev).unwrap();
        let gt =
            Tensor::new(&[[[0.0f32, 0.0, 0.0], [0.0, 2.0, 0.0]], [[0.5, 0.0, 0.0], [90.0, 90.0, 0.0]]], &dev).unwrap();
        let all = Tensor::ones((2, 2), DType::F32, &dev).unwrap();
        let full = scalar(&masked_planning_loss(&plan, &gt, &all).unwrap());
        assert!((full - scalar(&planning_loss(&plan, &gt).unwrap())).abs() < 1e-5, "{full}");
        let valid = Tensor::new(&[[1.0f32, 1.0], [1.0, 0.0]], &dev).unwrap();
        // Along: (0 + 0 + 0 + 1.5 + 0.125 + 0) over 3 valid steps · 2; end: 1.5 over 1 sample · 2.
        let masked = scalar(&masked_planning_loss(&plan, &gt, &valid).unwrap());
        assert!((masked - (1.625 / 6.0 + 1.5 / 2.0)).abs() < 1e-6, "{masked}");
        let targets = Targets {
            ego_future: gt.clone(),
            neighbors_future: Tensor::zeros((2, 1, 2, 3), DType::F32, &dev).unwrap(),
            ego_future_valid: Some(valid),
        };
        let (ade, fde) = plan_displacement_errors(&plan, &targets).unwrap();
        assert!((ade - (0.0 + 2.0 + 0.5) / 3.0).abs() < 1e-6 && (fde - 2.0).abs() < 1e-6, "{ade} {fde}");
    }
}
