//! Planning head (fact sheet §2.3): route encoder, route cross-attention, plan MLP.

use asyncdriver_protocol::dims;
use candle_core::{D, IndexOp, ModuleT, Result, Tensor};
use candle_nn::VarBuilder;

use super::config::GameFormerConfig;
use super::decoder::CrossTransformer;
use super::encoder::VectorMapEncoder;
use super::injection::AdaptiveInjection;
use super::layers::{Activation, Mlp2};

/// Points of a plan step: x, y (ego frame, m).
pub const PLAN_CHANNELS: usize = 2;

/// Turns the ego's last-level content and the route lanes into the ego plan.
#[derive(Debug, Clone)]
pub struct NeuralPlanner {
    route_encoder: VectorMapEncoder,
    route_fusion: CrossTransformer,
    plan_decoder: Mlp2,
    future_steps: usize,
}

impl NeuralPlanner {
    /// Builds the head from `vb` (`route_encoder`, `route_fusion`, `plan_decoder`: MLP
    /// `2·d → plan_hidden → T·2`, ELU).
    pub fn load(vb: VarBuilder, cfg: &GameFormerConfig) -> Result<Self> {
        Ok(Self {
            route_encoder: VectorMapEncoder::load(
                vb.pp("route_encoder"),
                cfg,
                dims::ROUTE_LANE_CHANNELS,
                dims::ROUTE_LANE_POINTS,
            )?,
            route_fusion: CrossTransformer::load(vb.pp("route_fusion"), cfg)?,
            plan_decoder: Mlp2::load(
                vb.pp("plan_decoder"),
                [2 * cfg.d_model, cfg.plan_hidden, cfg.future_steps * PLAN_CHANNELS],
                Activation::Elu,
                cfg.dropout,
            )?,
            future_steps: cfg.future_steps,
        })
    }

    /// The Adaptive Injection Block of the route cross-attention (none when built without
    /// injection).
    pub fn injections(&self) -> Vec<&AdaptiveInjection> {
        self.route_fusion.injection().into_iter().collect()
    }

    /// ego content `(B, M, d)` (last level, agent 0), route lanes `(B, 10, 50, 3)` →
    /// plan `(B, T, 2)`: absolute ego-frame (x, y) at 0.1 … T·0.1 s.
    ///
    /// The first route token is never masked (the reference's rule), so that the
    /// cross-attention always has a key even without a route.
    pub fn forward_t(
        &self,
        ego_content: &Tensor,
        route_lanes: &Tensor,
        feature: Option<&Tensor>,
        train: bool,
    ) -> Result<Tensor> {
        let _span = tracing::trace_span!("gameformer_planner").entered();
        let (route, mask) = self.route_encoder.forward_t(route_lanes, train)?;
        let (b, k) = mask.dims2()?;
        let first_valid = Tensor::zeros((b, 1), mask.dtype(), mask.device())?;
        let mask = Tensor::cat(&[&first_valid, &mask.i((.., 1..k))?], 1)?;
        self.plan(ego_content, &route, &mask, feature, train)
    }

    /// Batch of one, inference: as [`Self::forward_t`] without dropout, with the masked route
    /// tokens left out (same plan up to summation order).
    pub fn forward_unmasked(
        &self,
        ego_content: &Tensor,
        route_lanes: &Tensor,
        feature: Option<&Tensor>,
    ) -> Result<Tensor> {
        let _span = tracing::trace_span!("gameformer_planner", unmasked = true).entered();
        let groups = self.route_encoder.unmasked_groups(route_lanes, Some(0))?;
        let route = self.route_encoder.forward_groups(route_lanes, &groups)?;
        let mask = Tensor::zeros((1, groups.len()), route.dtype(), route.device())?;
        self.plan(ego_content, &route, &mask, feature, false)
    }

    /// Route cross-attention and the plan MLP: ego content `(B, M, d)`, route tokens
    /// `(B, K, d)` with padding `mask (B, K)` → plan `(B, T, 2)`.
    fn plan(
        &self,
        ego_content: &Tensor,
        route: &Tensor,
        mask: &Tensor,
        feature: Option<&Tensor>,
        train: bool,
    ) -> Result<Tensor> {
        let b = ego_content.dim(0)?;
        let env = ego_content.max_keepdim(1)?;
        let route_encoding = self.route_fusion.forward_t(&env, route, mask, feature, train)?;
        let fused = Tensor::cat(&[&env, &route_encoding], D::Minus1)?.squeeze(1)?;
        self.plan_decoder.forward_t(&fused, train)?.reshape((b, self.future_steps, PLAN_CHANNELS))
    }
}
