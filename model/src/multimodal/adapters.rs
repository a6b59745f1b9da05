//! The LLM-side read-out: the Feature Adapter `Linear(d_llm → 256, bias)` under
//! `feature_adapter.` and the Alignment Assistance heads (fact sheet §3.4) under `heads.`, both
//! on the post-norm hidden state of the read-out token.

use asyncdriver_protocol::AlignmentTelemetry;
use asyncdriver_protocol::dims::{FEATURE_DIM, PLAN_POSES};
use asyncdriver_protocol::limits::{MAX_ACCEL_MPS2, MAX_SPEED_MPS};
use candle_core::{IndexOp, Module, Tensor};
use candle_nn::{Linear, VarBuilder};

use super::error::{FeatureError, Result};
use super::heads::{AlignmentHeads, AlignmentOutputs};
use crate::gameformer::layers::linear;

/// Dropout of the heads during training (reference 0.1); inference never drops.
pub const HEAD_DROPOUT: f32 = 0.1;

/// `Linear(d_llm → 256)` with bias.
#[derive(Debug, Clone)]
pub struct FeatureAdapter {
    linear: Linear,
}

impl FeatureAdapter {
    /// Reads `weight` `(256, d_llm)` and `bias` `(256)` from `vb` (a fresh `VarMap` gets
    /// PyTorch's `nn.Linear` initialisation).
    pub fn load(vb: VarBuilder, llm_dim: usize) -> candle_core::Result<Self> {
        Ok(Self { linear: linear(llm_dim, FEATURE_DIM, vb)? })
    }

    /// `(B, d_llm)` → `(B, 256)`.
    pub fn forward(&self, hidden: &Tensor) -> candle_core::Result<Tensor> {
        self.linear.forward(hidden)
    }
}

/// Feature Adapter plus Alignment heads.
#[derive(Debug, Clone)]
pub struct Readout {
    /// Hidden state → the 256-d instruction feature injected into the planner.
    pub feature_adapter: FeatureAdapter,
    /// Hidden state → the Alignment Assistance outputs (telemetry, training losses).
    pub heads: AlignmentHeads,
}

/// What the read-out produces for one prompt.
#[derive(Debug, Clone)]
pub struct ReadoutValues {
    /// The instruction feature, finite and within `limits::MAX_FEATURE_ABS` in magnitude.
    pub feature: [f32; FEATURE_DIM],
    /// The heads' outputs as probabilities and clamped ego motion ([`telemetry`]).
    pub alignment: AlignmentTelemetry,
}

impl Readout {
    /// Loads `feature_adapter.*` and `heads.*` from `vb` (the checkpoint root).
    pub fn load(vb: VarBuilder, llm_dim: usize) -> candle_core::Result<Self> {
        Ok(Self {
            feature_adapter: FeatureAdapter::load(vb.pp("feature_adapter"), llm_dim)?,
            heads: AlignmentHeads::load(vb.pp("heads"), llm_dim, PLAN_POSES, HEAD_DROPOUT)?,
        })
    }

    /// hidden `(1, d_llm)` → the 256-d feature and the heads' telemetry.
    pub fn forward(&self, hidden: &Tensor) -> Result<ReadoutValues> {
        let feature: Vec<f32> = self.feature_adapter.forward(hidden)?.i(0)?.to_vec1()?;
        let feature: [f32; FEATURE_DIM] =
            feature.try_into().map_err(|_| FeatureError::BadOutput { what: "feature width" })?;
        if feature.iter().any(|v| !v.is_finite() || f64::from(v.abs()) > asyncdriver_protocol::limits::MAX_FEATURE_ABS)
        {
            return Err(FeatureError::BadOutput { what: "feature" });
        }
        let alignment = telemetry(&self.heads.forward_t(hidden, false)?)?;
        Ok(ReadoutValues { feature, alignment })
    }
}

/// Turns the heads' raw outputs (batch 1) into protocol telemetry: sigmoid for the binary heads,
/// softmax for the classifiers. The ego motion regression is clamped into the protocol's
/// plausibility bounds, so that an untrained head cannot make a published message invalid.
pub fn telemetry(out: &AlignmentOutputs) -> Result<AlignmentTelemetry> {
    let row = |t: &Tensor| -> Result<Vec<f32>> { Ok(t.i(0)?.to_vec1::<f32>()?) };
    let sigmoid = |v: Vec<f32>| v.into_iter().map(|z| 1.0 / (1.0 + (-z).exp())).collect::<Vec<f32>>();
    let softmax = |v: Vec<f32>| {
        let max = v.iter().copied().fold(f32::NEG_INFINITY, f32::max);
        let e: Vec<f32> = v.iter().map(|z| (z - max).exp()).collect();
        let sum: f32 = e.iter().sum();
        e.into_iter().map(|x| x / sum).collect::<Vec<f32>>()
    };
    let ego = row(&out.ego_motion)?;
    let lanes = sigmoid(row(&out.adjacent_lanes)?);
    let acc = softmax(row(&out.acceleration)?);
    let lane_change = sigmoid(row(&out.lane_change)?);
    let light = softmax(row(&out.traffic_light)?);
    if ego.iter().chain(&lanes).chain(&acc).chain(&lane_change).chain(&light).any(|v| !v.is_finite()) {
        return Err(FeatureError::BadOutput { what: "alignment heads" });
    }
    fn fixed<const N: usize>(v: Vec<f32>, what: &'static str) -> Result<[f32; N]> {
        v.try_into().map_err(|_| FeatureError::BadOutput { what })
    }
    let ego: [f32; 4] = fixed(ego, "ego motion head")?;
    let mut ego_v_a = [0f32; 4];
    for (i, (dst, src)) in ego_v_a.iter_mut().zip(ego).enumerate() {
        let bound = if i < 2 { MAX_SPEED_MPS } else { MAX_ACCEL_MPS2 } as f32;
        *dst = src.clamp(-bound, bound);
    }
    let [lane_change] = fixed(lane_change, "lane change head")?;
    Ok(AlignmentTelemetry {
        ego_v_a,
        neighbour_lane: fixed(lanes, "adjacent lane head")?,
        acc_class: fixed(acc, "acceleration head")?,
        lane_change,
        traffic_light: fixed(light, "traffic light head")?,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn telemetry_activations_and_clamping() {
        let dev = Device::Cpu;
        let t = |v: &[f32]| Tensor::new(v, &dev).unwrap().unsqueeze(0).unwrap();
        let out = AlignmentOutputs {
            ego_motion: t(&[5.0, -1e6, 0.5, 1e6]),
            adjacent_lanes: t(&[0.0, 100.0]),
            acceleration: t(&[0.0, 0.0, 0.0]),
            lane_change: t(&[-100.0]),
            traffic_light: t(&[10.0, 0.0, 0.0, 0.0]),
            waypoints: Tensor::zeros((1, PLAN_POSES, 2), candle_core::DType::F32, &dev).unwrap(),
        };
        let a = telemetry(&out).unwrap();
        assert_eq!(a.ego_v_a, [5.0, -MAX_SPEED_MPS as f32, 0.5, MAX_ACCEL_MPS2 as f32]);
        assert!((a.neighbour_lane[0] - 0.5).abs() < 1e-6 && (a.neighbour_lane[1] - 1.0).abs() < 1e-6);
        assert!(a.acc_class.iter().all(|p| (p - 1.0 / 3.0).abs() < 1e-6));
        assert!(a.lane_change < 1e-6);
        assert!(a.traffic_light[0] > 0.99);
        let mut bad = out.clone();
        bad.acceleration = t(&[f32::NAN, 0.0, 0.0]);
        assert!(matches!(telemetry(&bad), Err(FeatureError::BadOutput { .. })));
    }
}
