//! The whole network: encoder → level-k decoder → planning head.

use candle_core::{IndexOp, Result, Tensor};
use candle_nn::VarBuilder;

use super::config::GameFormerConfig;
use super::decoder::{Decoder, LevelOutput};
use super::encoder::{Encoder, EncoderOutput};
use super::injection::AdaptiveInjection;
use super::inputs::SceneInputs;
use super::planner::NeuralPlanner;

/// Index of the ego among the decoded agents.
pub const EGO_AGENT: usize = 0;

/// One decoder level's prediction.
#[derive(Debug, Clone)]
pub struct LevelPrediction {
    /// `(B, N, M, T, 4)`: absolute ego-frame (μx, μy, log σx, log σy), agent 0 = ego.
    pub trajectories: Tensor,
    /// `(B, N, M)`: mode logits.
    pub scores: Tensor,
}

/// What [`GameFormer::forward_t`] returns.
#[derive(Debug, Clone)]
pub struct GameFormerOutput {
    /// Level 0 first; `decoder_levels + 1` entries.
    pub levels: Vec<LevelPrediction>,
    /// `(B, T, 2)`: the ego plan, absolute ego-frame (x, y) at 0.1 … T·0.1 s.
    pub plan: Tensor,
}

impl GameFormerOutput {
    /// The last (most refined) level.
    pub fn final_level(&self) -> Result<&LevelPrediction> {
        match self.levels.last() {
            Some(level) => Ok(level),
            None => candle_core::bail!("GameFormerOutput without levels"),
        }
    }
}

/// GameFormer with Adaptive Injection Blocks in every decoder transformer (when
/// `cfg.injection`).
#[derive(Debug, Clone)]
pub struct GameFormer {
    encoder: Encoder,
    decoder: Decoder,
    planner: NeuralPlanner,
    cfg: GameFormerConfig,
}

impl GameFormer {
    /// Builds the network from `vb`: a `VarMap`-backed builder for training (missing variables
    /// are initialised) or a safetensors-backed one for inference.
    pub fn load(vb: VarBuilder, cfg: &GameFormerConfig) -> Result<Self> {
        cfg.validate().map_err(candle_core::Error::wrap)?;
        Ok(Self {
            encoder: Encoder::load(vb.pp("encoder"), cfg)?,
            decoder: Decoder::load(vb.pp("decoder"), cfg)?,
            planner: NeuralPlanner::load(vb.pp("planner"), cfg)?,
            cfg: cfg.clone(),
        })
    }

    /// The configuration the network was built with.
    pub fn config(&self) -> &GameFormerConfig {
        &self.cfg
    }

    /// Every Adaptive Injection Block, decoder levels first, then the planner's.
    pub fn injections(&self) -> Vec<&AdaptiveInjection> {
        let mut all = self.decoder.injections();
        all.extend(self.planner.injections());
        all
    }

    /// `feature`: the instruction feature `(B, K, feature_dim)`, or `None` to plan without
    /// injection (no LLM, or its feature too old). `train` enables dropout.
    pub fn forward_t(&self, inputs: &SceneInputs, feature: Option<&Tensor>, train: bool) -> Result<GameFormerOutput> {
        let _span = tracing::debug_span!("gameformer_forward").entered();
        self.check_inputs(inputs, feature)?;
        let enc = self.encoder.forward_t(
            &inputs.ego_past,
            &inputs.neighbors_past,
            &inputs.lanes,
            &inputs.crosswalks,
            train,
        )?;
        let levels = self.decoder.forward_t(&enc.current_states, &enc.encoding, &enc.mask, feature, train)?;
        let plan = self.planner.forward_t(&Self::ego_content(&levels)?, &inputs.route_lanes, feature, train)?;
        Ok(Self::output(levels, plan))
    }

    /// Inference on a batch of one, first half: the scene encoding with the masked map tokens
    /// left out ([`Encoder::forward_unmasked`]). With [`Self::decode_unmasked`] it gives
    /// [`Self::forward_t`]`(…, false)`'s outputs up to summation order, at a cost that grows
    /// with the map elements present instead of the padded maximum.
    pub fn encode_unmasked(&self, inputs: &SceneInputs, feature: Option<&Tensor>) -> Result<EncoderOutput> {
        let b = self.check_inputs(inputs, feature)?;
        if b != 1 {
            candle_core::bail!("encode_unmasked: batch of {b}, expected 1");
        }
        self.encoder.forward_unmasked(&inputs.ego_past, &inputs.neighbors_past, &inputs.lanes, &inputs.crosswalks)
    }

    /// Inference on a batch of one, second half: decoder levels and the planning head (masked
    /// route tokens left out) on [`Self::encode_unmasked`]'s encoding.
    pub fn decode_unmasked(
        &self,
        enc: &EncoderOutput,
        inputs: &SceneInputs,
        feature: Option<&Tensor>,
    ) -> Result<GameFormerOutput> {
        let levels = self.decoder.forward_t(&enc.current_states, &enc.encoding, &enc.mask, feature, false)?;
        let plan = self.planner.forward_unmasked(&Self::ego_content(&levels)?, &inputs.route_lanes, feature)?;
        Ok(Self::output(levels, plan))
    }

    /// Checks the input shapes and the feature's against the batch; returns the batch size.
    fn check_inputs(&self, inputs: &SceneInputs, feature: Option<&Tensor>) -> Result<usize> {
        let b = inputs.check_shapes()?;
        if let Some(f) = feature {
            let (fb, _, fd) = f.dims3()?;
            if fb != b || fd != self.cfg.feature_dim {
                candle_core::bail!(
                    "instruction feature shape {:?}, expected ({b}, K, {})",
                    f.dims(),
                    self.cfg.feature_dim
                );
            }
        }
        Ok(b)
    }

    /// The ego's content of the last level, `(B, M, d)`.
    fn ego_content(levels: &[LevelOutput]) -> Result<Tensor> {
        match levels.last() {
            Some(last) => last.content.i((.., EGO_AGENT)),
            None => candle_core::bail!("decoder returned no level"),
        }
    }

    fn output(levels: Vec<LevelOutput>, plan: Tensor) -> GameFormerOutput {
        GameFormerOutput {
            levels: levels
                .into_iter()
                .map(|l| LevelPrediction { trajectories: l.trajectories, scores: l.scores })
                .collect(),
            plan,
        }
    }
}
