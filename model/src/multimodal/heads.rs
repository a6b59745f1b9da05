//! Alignment Assistance heads and the waypoint head (paper §4.1, fact sheet §3.4).
//!
//! They read the LLM's last-token hidden state `(B, d_llm)`, the read-out of this module's
//! pipeline, and are trained with the LLM; the daemon reports their outputs as telemetry. Each head is
//! `Linear(d_llm, hidden) → ELU → Dropout → Linear(hidden, k)`, returning logits; the activation
//! belongs to the loss.
//!
//! Deviation from the reference: its `acc_classification` and `traffic_light` heads apply a
//! softmax and then `cross_entropy`, which applies another (a double softmax that flattens the
//! gradients); here the cross-entropy takes the logits.

use candle_core::{D, ModuleT, Result, Tensor};
use candle_nn::VarBuilder;

use crate::gameformer::layers::{Activation, Mlp2};
use crate::gameformer::loss::smooth_l1;

/// Hidden width of every head (reference 256).
pub const HEAD_HIDDEN: usize = 256;
/// Outputs of the ego velocity/acceleration head: vx, vy, ax, ay (body frame).
pub const EGO_MOTION_OUTPUTS: usize = 4;
/// Outputs of the adjacent-lane head: left lane exists, right lane exists.
pub const ADJACENT_LANE_OUTPUTS: usize = 2;
/// Classes of the longitudinal-decision head: accelerate, decelerate, keep.
pub const ACCELERATION_CLASSES: usize = 3;
/// Outputs of the lane-change head: a lane change within the next 5 s.
pub const LANE_CHANGE_OUTPUTS: usize = 1;
/// Classes of the traffic-light head: red, yellow, green, unknown (the reference's label order).
pub const TRAFFIC_LIGHT_CLASSES: usize = 4;

/// One MLP head.
#[derive(Debug, Clone)]
pub struct MlpHead {
    mlp: Mlp2,
    outputs: usize,
}

impl MlpHead {
    /// Builds the head from `vb` (`fc1`, `fc2`): `input → hidden → outputs`, ELU, `dropout`
    /// between the layers in training only.
    pub fn load(vb: VarBuilder, input: usize, hidden: usize, outputs: usize, dropout: f32) -> Result<Self> {
        Ok(Self { mlp: Mlp2::load(vb, [input, hidden, outputs], Activation::Elu, dropout)?, outputs })
    }

    /// Width of the head's output (logits or regressed values).
    pub fn outputs(&self) -> usize {
        self.outputs
    }
}

impl ModuleT for MlpHead {
    /// `(B, input)` → `(B, outputs)`.
    fn forward_t(&self, xs: &Tensor, train: bool) -> Result<Tensor> {
        self.mlp.forward_t(xs, train)
    }
}

/// Raw outputs of [`AlignmentHeads`] (logits where a head classifies).
#[derive(Debug, Clone)]
pub struct AlignmentOutputs {
    /// `(B, 4)`.
    pub ego_motion: Tensor,
    /// `(B, 2)` logits.
    pub adjacent_lanes: Tensor,
    /// `(B, 3)` logits.
    pub acceleration: Tensor,
    /// `(B, 1)` logits.
    pub lane_change: Tensor,
    /// `(B, 4)` logits.
    pub traffic_light: Tensor,
    /// `(B, T, 2)`: the LLM's own plan, ego frame.
    pub waypoints: Tensor,
}

/// Labels for [`AlignmentHeads::loss`] (fact sheet §1.4).
#[derive(Debug, Clone)]
pub struct AlignmentLabels {
    /// `(B, 4)`: [vx, vy, ax, ay] now.
    pub ego_motion: Tensor,
    /// `(B, 2)` in {0, 1}.
    pub adjacent_lanes: Tensor,
    /// `(B, 3)`: one-hot or soft target.
    pub acceleration: Tensor,
    /// `(B, 1)` in {0, 1}.
    pub lane_change: Tensor,
    /// `(B, 4)`: one-hot or soft target.
    pub traffic_light: Tensor,
    /// `(B, T, ≥2)`: expert future.
    pub ego_future: Tensor,
}

/// Loss terms of the heads (scalars).
#[derive(Debug, Clone)]
pub struct AlignmentLosses {
    /// Sum of the five alignment terms.
    pub alignment: Tensor,
    /// Waypoint smooth-L1 (all points + final point).
    pub waypoints: Tensor,
    /// The five terms: ego motion, adjacent lanes, acceleration, lane change, traffic light.
    pub terms: [Tensor; 5],
}

/// The five Alignment Assistance heads plus the waypoint head.
#[derive(Debug, Clone)]
pub struct AlignmentHeads {
    ego_motion: MlpHead,
    adjacent_lanes: MlpHead,
    acceleration: MlpHead,
    lane_change: MlpHead,
    traffic_light: MlpHead,
    waypoints: MlpHead,
    future_steps: usize,
}

impl AlignmentHeads {
    /// `input`: the LLM's hidden width; `future_steps`: waypoints of the LLM plan (80).
    pub fn load(vb: VarBuilder, input: usize, future_steps: usize, dropout: f32) -> Result<Self> {
        let head = |name: &str, k: usize| MlpHead::load(vb.pp(name), input, HEAD_HIDDEN, k, dropout);
        Ok(Self {
            ego_motion: head("ego_motion", EGO_MOTION_OUTPUTS)?,
            adjacent_lanes: head("adjacent_lanes", ADJACENT_LANE_OUTPUTS)?,
            acceleration: head("acceleration", ACCELERATION_CLASSES)?,
            lane_change: head("lane_change", LANE_CHANGE_OUTPUTS)?,
            traffic_light: head("traffic_light", TRAFFIC_LIGHT_CLASSES)?,
            waypoints: head("waypoints", future_steps * 2)?,
            future_steps,
        })
    }

    /// hidden `(B, input)` → every head's output.
    pub fn forward_t(&self, hidden: &Tensor, train: bool) -> Result<AlignmentOutputs> {
        let b = hidden.dim(0)?;
        Ok(AlignmentOutputs {
            ego_motion: self.ego_motion.forward_t(hidden, train)?,
            adjacent_lanes: self.adjacent_lanes.forward_t(hidden, train)?,
            acceleration: self.acceleration.forward_t(hidden, train)?,
            lane_change: self.lane_change.forward_t(hidden, train)?,
            traffic_light: self.traffic_light.forward_t(hidden, train)?,
            waypoints: self.waypoints.forward_t(hidden, train)?.reshape((b, self.future_steps, 2))?,
        })
    }

    /// Smooth-L1 for the ego motion, binary cross-entropy for adjacent lanes and lane change,
    /// soft-target cross-entropy for acceleration and traffic light; the waypoint loss as the
    /// planner's (all points + final point).
    pub fn loss(out: &AlignmentOutputs, labels: &AlignmentLabels) -> Result<AlignmentLosses> {
        let terms = [
            smooth_l1(&out.ego_motion, &labels.ego_motion)?,
            binary_cross_entropy_with_logits(&out.adjacent_lanes, &labels.adjacent_lanes)?,
            soft_cross_entropy(&out.acceleration, &labels.acceleration)?,
            binary_cross_entropy_with_logits(&out.lane_change, &labels.lane_change)?,
            soft_cross_entropy(&out.traffic_light, &labels.traffic_light)?,
        ];
        let alignment = Tensor::stack(&terms, 0)?.sum_all()?;
        let waypoints = crate::gameformer::loss::planning_loss(&out.waypoints, &labels.ego_future)?;
        Ok(AlignmentLosses { alignment, waypoints, terms })
    }
}

/// Mean binary cross-entropy of logits `z` against targets `y`, in the stable form
/// `max(z, 0) − z·y + log(1 + e^(−|z|))`.
pub fn binary_cross_entropy_with_logits(logits: &Tensor, targets: &Tensor) -> Result<Tensor> {
    let softplus = (logits.abs()?.neg()?.exp()? + 1.0)?.log()?;
    ((logits.relu()? - (logits * targets)?)? + softplus)?.mean_all()
}

/// Mean over the batch of `−Σ_c y_c·log softmax(z)_c` for logits `(B, C)` and (soft) targets.
pub fn soft_cross_entropy(logits: &Tensor, targets: &Tensor) -> Result<Tensor> {
    let log_p = candle_nn::ops::log_softmax(logits, D::Minus1)?;
    (targets * log_p)?.sum(D::Minus1)?.neg()?.mean_all()
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device};
    use candle_nn::VarMap;

    #[test]
    fn heads_have_the_documented_shapes_and_losses_are_finite() {
        let dev = Device::Cpu;
        let vm = VarMap::new();
        let heads = AlignmentHeads::load(VarBuilder::from_varmap(&vm, DType::F32, &dev), 24, 80, 0.1).unwrap();
        let h = Tensor::randn(0f32, 1.0, (3, 24), &dev).unwrap();
        let out = heads.forward_t(&h, true).unwrap();
        assert_eq!(out.ego_motion.dims(), &[3, 4]);
        assert_eq!(out.adjacent_lanes.dims(), &[3, 2]);
        assert_eq!(out.acceleration.dims(), &[3, 3]);
        assert_eq!(out.lane_change.dims(), &[3, 1]);
        assert_eq!(out.traffic_light.dims(), &[3, 4]);
        assert_eq!(out.waypoints.dims(), &[3, 80, 2]);
        let labels = AlignmentLabels {
            ego_motion: Tensor::zeros((3, 4), DType::F32, &dev).unwrap(),
            adjacent_lanes: Tensor::ones((3, 2), DType::F32, &dev).unwrap(),
            acceleration: Tensor::new(&[[1f32, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]], &dev).unwrap(),
            lane_change: Tensor::zeros((3, 1), DType::F32, &dev).unwrap(),
            traffic_light: Tensor::new(&[[0f32, 0.0, 0.0, 1.0]; 3], &dev).unwrap(),
            ego_future: Tensor::zeros((3, 80, 3), DType::F32, &dev).unwrap(),
        };
        let losses = AlignmentHeads::loss(&out, &labels).unwrap();
        let total = (&losses.alignment + &losses.waypoints).unwrap();
        let grads = total.backward().unwrap();
        for var in vm.all_vars() {
            assert!(grads.get(var.as_tensor()).is_some());
        }
        assert!(losses.alignment.to_scalar::<f32>().unwrap().is_finite());
    }

    #[test]
    fn classification_losses_match_closed_forms() {
        let dev = Device::Cpu;
        let z = Tensor::new(&[[0f32, 2.0]], &dev).unwrap();
        let y = Tensor::new(&[[1f32, 0.0]], &dev).unwrap();
        // BCE: [ln 2, 2 + ln(1 + e^−2)] / 2
        let expected = (std::f32::consts::LN_2 + 2.0 + (1.0 + (-2.0f32).exp()).ln()) / 2.0;
        let got = binary_cross_entropy_with_logits(&z, &y).unwrap().to_scalar::<f32>().unwrap();
        assert!((got - expected).abs() < 1e-6);
        // CE against class 0: ln(1 + e²)
        let got = soft_cross_entropy(&z, &y).unwrap().to_scalar::<f32>().unwrap();
        assert!((got - (1.0 + 2f32.exp()).ln()).abs() < 1e-6);
    }
}
