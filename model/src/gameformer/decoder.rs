//! Level-k decoder (fact sheet §2.2): cross/self transformers with Adaptive Injection Blocks,
//! the GMM head, the future encoder, the level-0 and interaction levels.
//!
//! This follows AsyncDriver's copy of the decoder, which differs from upstream GameFormer in
//! three places: no learned per-agent query embedding at level 0, no masking of an agent's own
//! interaction token in the level-k cross-attention, and no `detach` of the previous level's
//! trajectories in the future encoder.
//!
//! The reference decodes agent by agent, running one cross-attention over that agent's modes.
//! Cross-attention, LayerNorm and the FFN treat every query independently and all agents share
//! the keys and mask, so here all `N·M` queries go through one call: same result, one launch.

use asyncdriver_protocol::dims::STEP_S;
use candle_core::{CpuStorage, CustomOp1, D, DType, IndexOp, Layout, Module, ModuleT, Result, Shape, Tensor};
use candle_nn::{Embedding, Linear, VarBuilder, embedding};

use super::config::GameFormerConfig;
use super::injection::{AdaptiveInjection, INJECTION_SCOPE};
use super::layers::{
    Activation, FeedForward, LayerNorm, Mlp2, MultiHeadAttention, atan, linear, linear_nd, mask_bias, softmax_last,
};

/// Channels of a predicted step: μx, μy, log σx, log σy.
pub const GMM_CHANNELS: usize = 4;
/// Smallest forward displacement used for the heading of a predicted step (m), as in the
/// reference, so that a standing agent keeps heading ≈ 0 instead of an arbitrary angle.
const MIN_HEADING_DX_M: f64 = 1e-3;

fn injection(vb: VarBuilder, cfg: &GameFormerConfig) -> Result<Option<AdaptiveInjection>> {
    if cfg.injection {
        Ok(Some(AdaptiveInjection::load(vb.pp(INJECTION_SCOPE), cfg.d_model, cfg.feature_dim, cfg.heads)?))
    } else {
        Ok(None)
    }
}

fn inject(
    block: &Option<AdaptiveInjection>,
    attention: Tensor,
    query: &Tensor,
    feature: Option<&Tensor>,
) -> Result<Tensor> {
    match block {
        Some(block) => block.add_to(attention, query, feature),
        None => Ok(attention),
    }
}

/// Cross-attention block: `a = MHA(q, kv) (+ injection)`, `a = LN(a)` (no residual from the
/// query, as in the reference), `out = LN(a + FFN(a))`.
#[derive(Debug, Clone)]
pub struct CrossTransformer {
    attention: MultiHeadAttention,
    injection: Option<AdaptiveInjection>,
    norm1: LayerNorm,
    norm2: LayerNorm,
    ffn: FeedForward,
}

impl CrossTransformer {
    /// Builds the block from `vb` (`cross_attn`, `norm1`, `norm2`, `ffn`, and `injection` when
    /// `cfg.injection` is set).
    pub fn load(vb: VarBuilder, cfg: &GameFormerConfig) -> Result<Self> {
        Ok(Self {
            attention: MultiHeadAttention::load(vb.pp("cross_attn"), cfg.d_model, cfg.heads, cfg.dropout)?,
            injection: injection(vb.clone(), cfg)?,
            norm1: LayerNorm::load(vb.pp("norm1"), cfg.d_model)?,
            norm2: LayerNorm::load(vb.pp("norm2"), cfg.d_model)?,
            ffn: FeedForward::load(vb.pp("ffn"), cfg.d_model, cfg.ffn_dim, cfg.dropout)?,
        })
    }

    /// The block's Adaptive Injection Block; `None` when built with `cfg.injection` off.
    pub fn injection(&self) -> Option<&AdaptiveInjection> {
        self.injection.as_ref()
    }

    /// query `(B, Q, d)`, kv `(B, K, d)`, mask `(B, K)` (1.0 = padding), feature `(B, F, d_f)`
    /// → `(B, Q, d)`.
    pub fn forward_t(
        &self,
        query: &Tensor,
        kv: &Tensor,
        mask: &Tensor,
        feature: Option<&Tensor>,
        train: bool,
    ) -> Result<Tensor> {
        let attention = self.attention.forward_t(query, kv, Some(&mask_bias(mask)?), train)?;
        let attention = self.norm1.forward(&inject(&self.injection, attention, query, feature)?)?;
        self.norm2.forward(&(&attention + self.ffn.forward_t(&attention, train)?)?)
    }
}

/// Self-attention block: `a = MHA(x, x) (+ injection)`, `a = LN(a + x)`, `out = LN(a + FFN(a))`.
#[derive(Debug, Clone)]
pub struct SelfTransformer {
    attention: MultiHeadAttention,
    injection: Option<AdaptiveInjection>,
    norm1: LayerNorm,
    norm2: LayerNorm,
    ffn: FeedForward,
}

impl SelfTransformer {
    /// Builds the block from `vb` (`self_attn`, `norm1`, `norm2`, `ffn`, and `injection` when
    /// `cfg.injection` is set).
    pub fn load(vb: VarBuilder, cfg: &GameFormerConfig) -> Result<Self> {
        Ok(Self {
            attention: MultiHeadAttention::load(vb.pp("self_attn"), cfg.d_model, cfg.heads, cfg.dropout)?,
            injection: injection(vb.clone(), cfg)?,
            norm1: LayerNorm::load(vb.pp("norm1"), cfg.d_model)?,
            norm2: LayerNorm::load(vb.pp("norm2"), cfg.d_model)?,
            ffn: FeedForward::load(vb.pp("ffn"), cfg.d_model, cfg.ffn_dim, cfg.dropout)?,
        })
    }

    /// The block's Adaptive Injection Block; `None` when built with `cfg.injection` off.
    pub fn injection(&self) -> Option<&AdaptiveInjection> {
        self.injection.as_ref()
    }

    /// xs `(B, T, d)`, mask `(B, T)`, feature `(B, F, d_f)` → `(B, T, d)`.
    pub fn forward_t(&self, xs: &Tensor, mask: &Tensor, feature: Option<&Tensor>, train: bool) -> Result<Tensor> {
        let attention = self.attention.forward_t(xs, xs, Some(&mask_bias(mask)?), train)?;
        let attention = inject(&self.injection, attention, xs, feature)?;
        let attention = self.norm1.forward(&(attention + xs)?)?;
        self.norm2.forward(&(&attention + self.ffn.forward_t(&attention, train)?)?)
    }
}

/// Gaussian-mixture head: per mode a trajectory of `(μx, μy, log σx, log σy)` and a score.
#[derive(Debug, Clone)]
pub struct GmmPredictor {
    gaussian: Mlp2,
    score: Mlp2,
    future_steps: usize,
}

impl GmmPredictor {
    /// Builds the head from `vb`: `gaussian` (MLP `d → gmm_hidden → T·4`, ELU) and `score`
    /// (MLP `d → score_hidden → 1`, ELU).
    pub fn load(vb: VarBuilder, cfg: &GameFormerConfig) -> Result<Self> {
        Ok(Self {
            gaussian: Mlp2::load(
                vb.pp("gaussian"),
                [cfg.d_model, cfg.gmm_hidden, cfg.future_steps * GMM_CHANNELS],
                Activation::Elu,
                cfg.dropout,
            )?,
            score: Mlp2::load(vb.pp("score"), [cfg.d_model, cfg.score_hidden, 1], Activation::Elu, cfg.dropout)?,
            future_steps: cfg.future_steps,
        })
    }

    /// `(B, N, M, d)` → trajectories `(B, N, M, T, 4)` (relative to the agent's current
    /// position), scores `(B, N, M)` (logits).
    pub fn forward_t(&self, xs: &Tensor, train: bool) -> Result<(Tensor, Tensor)> {
        let (b, n, m, _) = xs.dims4()?;
        let traj = self.gaussian.forward_t(xs, train)?.reshape((b, n, m, self.future_steps, GMM_CHANNELS))?;
        let score = self.score.forward_t(xs, train)?.squeeze(D::Minus1)?;
        Ok((traj, score))
    }
}

/// Encodes predicted trajectories: per step (x, y, heading, vx, vy) → MLP `5 → 64 → d` (ReLU)
/// → max over time. One instance is shared by every interaction level.
#[derive(Debug, Clone)]
pub struct FutureEncoder {
    fc1: Linear,
    fc2: Linear,
}

impl FutureEncoder {
    /// Per-step features of the encoded trajectory.
    const STATE_CHANNELS: usize = 5;

    /// Builds the encoder from `vb` (`mlp.fc1`, `mlp.fc2`).
    pub fn load(vb: VarBuilder, cfg: &GameFormerConfig) -> Result<Self> {
        // The reference has no dropout in this MLP.
        let vb = vb.pp("mlp");
        Ok(Self {
            fc1: linear(Self::STATE_CHANNELS, cfg.future_hidden, vb.pp("fc1"))?,
            fc2: linear(cfg.future_hidden, cfg.d_model, vb.pp("fc2"))?,
        })
    }

    /// trajectories `(B, N, M, T, 2)` (absolute ego-frame x, y), current `(B, N, 2)` →
    /// `(B, N, M, d)`.
    ///
    /// Velocities are finite differences with the current position prepended; heading =
    /// atan2(dy, max(dx, 1 mm)). Gradients flow back into the previous level's trajectories, as
    /// in AsyncDriver's copy (upstream GameFormer detaches them).
    pub fn forward(&self, trajectories: &Tensor, current: &Tensor) -> Result<Tensor> {
        let untracked = [trajectories, current, self.fc1.weight(), self.fc2.weight()].iter().all(|x| !x.track_op());
        if untracked && trajectories.device().is_cpu() && trajectories.dtype() == DType::F32 {
            return self.forward_inference(trajectories, current);
        }
        let (b, n, m, t, _) = trajectories.dims5()?;
        let start = current.reshape((b, n, 1, 1, 2))?.broadcast_as((b, n, m, 1, 2))?;
        let with_start = Tensor::cat(&[&start, trajectories], 3)?;
        let delta = (with_start.narrow(3, 1, t)? - with_start.narrow(3, 0, t)?)?;
        let dx = delta.narrow(4, 0, 1)?;
        let dy = delta.narrow(4, 1, 1)?;
        let heading = atan(&(dy / dx.maximum(MIN_HEADING_DX_M)?)?)?;
        let velocity = (delta / STEP_S)?;
        let states = Tensor::cat(&[trajectories, &heading, &velocity], 4)?;
        let hidden = linear_nd(&self.fc1, &states)?.relu()?;
        // The output bias is the same at every step, so it is added after the max over time
        // (same result, one pass over B·N·M·d instead of B·N·M·T·d).
        let projected = hidden.reshape((b * n * m * t, ()))?.matmul(&self.fc2.weight().t()?)?;
        let pooled = projected.reshape((b, n, m, t, ()))?.max(3)?;
        match self.fc2.bias() {
            Some(bias) => pooled.broadcast_add(bias),
            None => Ok(pooled),
        }
    }

    /// [`Self::forward`] when nothing needs a gradient, on the CPU: the per-step states are
    /// made in one loop (instead of about forty tensor ops for the differences and the
    /// polynomial arctangent) and the max over time reads the projection in place. Same
    /// function; `atan` from the standard library (within 1e-6 of the polynomial).
    fn forward_inference(&self, trajectories: &Tensor, current: &Tensor) -> Result<Tensor> {
        let (b, n, m, t, c) = trajectories.dims5()?;
        if c != 2 {
            candle_core::bail!("future encoder: {c} channels, expected x, y");
        }
        let traj: Vec<f32> = trajectories.flatten_all()?.to_vec1()?;
        let start: Vec<f32> = current.flatten_all()?.to_vec1()?;
        let mut states = Vec::with_capacity(b * n * m * t * Self::STATE_CHANNELS);
        let (step, min_dx) = (STEP_S as f32, MIN_HEADING_DX_M as f32);
        for (row, xy) in traj.chunks_exact(t * 2).enumerate() {
            let agent = row / m;
            let (mut px, mut py) = (start[agent * 2], start[agent * 2 + 1]);
            for p in xy.chunks_exact(2) {
                let (dx, dy) = (p[0] - px, p[1] - py);
                states.extend_from_slice(&[p[0], p[1], (dy / dx.max(min_dx)).atan(), dx / step, dy / step]);
                (px, py) = (p[0], p[1]);
            }
        }
        let states = Tensor::from_vec(states, (b * n * m * t, Self::STATE_CHANNELS), trajectories.device())?;
        let hidden = self.fc1.forward(&states)?.relu()?;
        let projected = hidden.matmul(&self.fc2.weight().t()?)?;
        let pooled = projected.apply_op1_no_bwd(&MaxOverSteps { steps: t })?.reshape((b, n, m, ()))?;
        match self.fc2.bias() {
            Some(bias) => pooled.broadcast_add(bias),
            None => Ok(pooled),
        }
    }
}

/// `(R·steps, D)` → `(R, D)`: the max over each run of `steps` consecutive rows (f32, CPU).
struct MaxOverSteps {
    steps: usize,
}

impl CustomOp1 for MaxOverSteps {
    fn name(&self) -> &'static str {
        "max-over-steps"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> Result<(CpuStorage, Shape)> {
        let (rows, d) = layout.shape().dims2()?;
        let Some((lo, hi)) = layout.contiguous_offsets() else {
            candle_core::bail!("max-over-steps: input is not contiguous");
        };
        if self.steps == 0 || !rows.is_multiple_of(self.steps) {
            candle_core::bail!("max-over-steps: {rows} rows are not runs of {}", self.steps);
        }
        let xs = &storage.as_slice::<f32>()?[lo..hi];
        let mut out = Vec::with_capacity(rows / self.steps * d);
        for run in xs.chunks_exact(self.steps * d) {
            let mut best = run[..d].to_vec();
            for row in run[d..].chunks_exact(d) {
                for (b, x) in best.iter_mut().zip(row) {
                    *b = b.max(*x);
                }
            }
            out.extend_from_slice(&best);
        }
        Ok((CpuStorage::F32(out), Shape::from((rows / self.steps, d))))
    }
}

/// Adds each agent's current (x, y) to the μ channels of its trajectories.
/// trajectories `(B, N, M, T, 4)`, current `(B, N, 2)`.
fn to_absolute(trajectories: &Tensor, current_xy: &Tensor) -> Result<Tensor> {
    let (b, n, _, _, c) = trajectories.dims5()?;
    if c != GMM_CHANNELS {
        candle_core::bail!("to_absolute: {c} channels, expected {GMM_CHANNELS}");
    }
    // (B, N, 4) = [x, y, 0, 0]: log σ stays untouched.
    let offset = Tensor::cat(&[current_xy, &current_xy.zeros_like()?], D::Minus1)?;
    trajectories.broadcast_add(&offset.reshape((b, n, 1, 1, c))?)
}

/// One decoder level's output.
#[derive(Debug, Clone)]
pub struct LevelOutput {
    /// `(B, N, M, d)`: per agent and mode query content.
    pub content: Tensor,
    /// `(B, N, M, T, 4)`: absolute ego-frame μ and log σ.
    pub trajectories: Tensor,
    /// `(B, N, M)`: mode logits.
    pub scores: Tensor,
}

/// Level 0: query = agent token + learned mode embedding, cross-attention to the scene.
#[derive(Debug, Clone)]
pub struct InitialPredictionDecoder {
    modes: Embedding,
    query_encoder: CrossTransformer,
    predictor: GmmPredictor,
    agents: usize,
    n_modes: usize,
}

impl InitialPredictionDecoder {
    /// Builds level 0 from `vb` (`mode_embedding`, `query_encoder`, `predictor`).
    pub fn load(vb: VarBuilder, cfg: &GameFormerConfig) -> Result<Self> {
        Ok(Self {
            modes: embedding(cfg.modes, cfg.d_model, vb.pp("mode_embedding"))?,
            query_encoder: CrossTransformer::load(vb.pp("query_encoder"), cfg)?,
            predictor: GmmPredictor::load(vb.pp("predictor"), cfg)?,
            agents: cfg.decoded_agents(),
            n_modes: cfg.modes,
        })
    }

    /// The Adaptive Injection Blocks of this level (none when built without injection).
    pub fn injections(&self) -> Vec<&AdaptiveInjection> {
        self.query_encoder.injection().into_iter().collect()
    }

    /// current xy `(B, 21, 2)`, encoding `(B, S, d)`, mask `(B, S)`.
    pub fn forward_t(
        &self,
        current_xy: &Tensor,
        encoding: &Tensor,
        mask: &Tensor,
        feature: Option<&Tensor>,
        train: bool,
    ) -> Result<LevelOutput> {
        let (b, _, d) = encoding.dims3()?;
        let (n, m) = (self.agents, self.n_modes);
        let agents = encoding.narrow(1, 0, n)?.unsqueeze(2)?;
        let query = agents.broadcast_add(&self.modes.embeddings().reshape((1, 1, m, d))?)?.reshape((b, n * m, d))?;
        let content = self.query_encoder.forward_t(&query, encoding, mask, feature, train)?.reshape((b, n, m, d))?;
        let (trajectories, scores) = self.predictor.forward_t(&content, train)?;
        let trajectories = to_absolute(&trajectories, &current_xy.narrow(1, 0, n)?)?;
        Ok(LevelOutput { content, trajectories, scores })
    }
}

/// Level k ≥ 1: encode the previous level's futures, let agents interact (self-attention over
/// their score-weighted futures), then cross-attend to `[interaction tokens | scene]`.
#[derive(Debug, Clone)]
pub struct InteractionDecoder {
    interaction_encoder: SelfTransformer,
    query_encoder: CrossTransformer,
    predictor: GmmPredictor,
}

impl InteractionDecoder {
    /// Builds one interaction level from `vb` (`interaction_encoder`, `query_encoder`,
    /// `predictor`).
    pub fn load(vb: VarBuilder, cfg: &GameFormerConfig) -> Result<Self> {
        Ok(Self {
            interaction_encoder: SelfTransformer::load(vb.pp("interaction_encoder"), cfg)?,
            query_encoder: CrossTransformer::load(vb.pp("query_encoder"), cfg)?,
            predictor: GmmPredictor::load(vb.pp("predictor"), cfg)?,
        })
    }

    /// The Adaptive Injection Blocks of this level, interaction encoder first (none when built
    /// without injection).
    pub fn injections(&self) -> Vec<&AdaptiveInjection> {
        self.interaction_encoder.injection().into_iter().chain(self.query_encoder.injection()).collect()
    }

    /// `future_encoder`: the shared [`FutureEncoder`]; `last`: the previous level; current xy
    /// `(B, 21, 2)`; encoding `(B, S, d)`; mask `(B, S)`.
    #[allow(clippy::too_many_arguments)]
    pub fn forward_t(
        &self,
        future_encoder: &FutureEncoder,
        last: &LevelOutput,
        current_xy: &Tensor,
        encoding: &Tensor,
        mask: &Tensor,
        feature: Option<&Tensor>,
        train: bool,
    ) -> Result<LevelOutput> {
        let (b, n, m, d) = last.content.dims4()?;
        let current = current_xy.narrow(1, 0, n)?;
        let futures = future_encoder.forward(&last.trajectories.narrow(4, 0, 2)?, &current)?;
        // Mean over modes of the softmax-weighted mode features (the reference's choice; a sum
        // would only rescale by M).
        let weights = softmax_last(&last.scores)?.unsqueeze(D::Minus1)?;
        let pooled = futures.broadcast_mul(&weights)?.mean(2)?;
        let agent_mask = mask.narrow(1, 0, n)?;
        let interaction = self.interaction_encoder.forward_t(&pooled, &agent_mask, feature, train)?;
        let encoding = Tensor::cat(&[&interaction, encoding], 1)?;
        let mask = Tensor::cat(&[&agent_mask, mask], 1)?;
        let query = (&last.content + &futures)?.reshape((b, n * m, d))?;
        let content = self.query_encoder.forward_t(&query, &encoding, &mask, feature, train)?.reshape((b, n, m, d))?;
        let (trajectories, scores) = self.predictor.forward_t(&content, train)?;
        let trajectories = to_absolute(&trajectories, &current)?;
        Ok(LevelOutput { content, trajectories, scores })
    }
}

/// Level 0 followed by `decoder_levels` interaction levels sharing one future encoder.
#[derive(Debug, Clone)]
pub struct Decoder {
    initial: InitialPredictionDecoder,
    future_encoder: FutureEncoder,
    levels: Vec<InteractionDecoder>,
}

impl Decoder {
    /// Builds the decoder from `vb` (`initial`, `future_encoder`, `level_1` … `level_k` for
    /// k = `cfg.decoder_levels`).
    pub fn load(vb: VarBuilder, cfg: &GameFormerConfig) -> Result<Self> {
        Ok(Self {
            initial: InitialPredictionDecoder::load(vb.pp("initial"), cfg)?,
            future_encoder: FutureEncoder::load(vb.pp("future_encoder"), cfg)?,
            levels: (1..=cfg.decoder_levels)
                .map(|k| InteractionDecoder::load(vb.pp(format!("level_{k}")), cfg))
                .collect::<Result<Vec<_>>>()?,
        })
    }

    /// Every Adaptive Injection Block of the decoder, level 0 first.
    pub fn injections(&self) -> Vec<&AdaptiveInjection> {
        let mut all = self.initial.injections();
        for level in &self.levels {
            all.extend(level.injections());
        }
        all
    }

    /// current states `(B, 21, 5)`, encoding `(B, S, d)`, mask `(B, S)` → every level, level 0
    /// first.
    pub fn forward_t(
        &self,
        current_states: &Tensor,
        encoding: &Tensor,
        mask: &Tensor,
        feature: Option<&Tensor>,
        train: bool,
    ) -> Result<Vec<LevelOutput>> {
        let _span = tracing::trace_span!("gameformer_decoder").entered();
        let current_xy = current_states.i((.., .., 0..2))?.contiguous()?;
        let mut last = self.initial.forward_t(&current_xy, encoding, mask, feature, train)?;
        let mut out = Vec::with_capacity(self.levels.len() + 1);
        for level in &self.levels {
            let next = level.forward_t(&self.future_encoder, &last, &current_xy, encoding, mask, feature, train)?;
            out.push(std::mem::replace(&mut last, next));
        }
        out.push(last);
        Ok(out)
    }
}
