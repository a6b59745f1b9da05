//! Scene encoder (fact sheet §2.1): LSTM agent encoders, vector map encoders and the fusion
//! transformer over `[ego | 20 neighbours | 200 lane tokens | 15 crosswalk tokens]`.

use asyncdriver_protocol::dims;
use candle_core::{D, DType, IndexOp, Module, ModuleT, Result, Tensor};
use candle_nn::{Dropout, Linear, VarBuilder};

use super::config::GameFormerConfig;
use super::layers::{FeedForward, LayerNorm, MultiHeadAttention, linear, linear_nd, mask_bias, sinusoidal_encoding};
use super::lstm::Lstm;

/// Channels of an actor's state that the decoder uses as its current state and that decide
/// whether a neighbour slot is empty: x, y, heading, vx, vy (the first five of both the ego
/// and the neighbour layouts).
pub const ACTOR_STATE_CHANNELS: usize = 5;
const _: () = assert!(dims::ego::VY + 1 == ACTOR_STATE_CHANNELS && dims::neighbor::VY + 1 == ACTOR_STATE_CHANNELS);

/// Encodes an actor's history: a 2-layer LSTM, output = hidden state at the current step.
#[derive(Debug, Clone)]
pub struct AgentEncoder {
    motion: Lstm,
}

impl AgentEncoder {
    /// Layers of the reference's agent LSTM.
    pub const LAYERS: usize = 2;

    /// Builds the encoder from `vb` (`motion`): an LSTM from `input` channels per history
    /// step to hidden size `d_model`.
    pub fn load(vb: VarBuilder, input: usize, d_model: usize) -> Result<Self> {
        Ok(Self { motion: Lstm::load(vb.pp("motion"), input, d_model, Self::LAYERS)? })
    }

    /// `(N, T, D)` → `(N, d)`.
    pub fn forward(&self, xs: &Tensor) -> Result<Tensor> {
        self.motion.forward_last(xs)
    }
}

/// Encodes polylines into tokens: per-point MLP `D → 64 → 128 → d` (ReLU), plus a sinusoidal
/// encoding of the point index, dropout, then a max-pool over consecutive groups of
/// `map_group` points. A token is padding when any point of its group has x == 0 exactly (the
/// reference's rule; zero rows are how the observation marks missing elements).
#[derive(Debug, Clone)]
pub struct VectorMapEncoder {
    fc1: Linear,
    fc2: Linear,
    fc3: Linear,
    /// `(P, d)`.
    position: Tensor,
    dropout: Dropout,
    group: usize,
}

impl VectorMapEncoder {
    /// Builds the encoder from `vb` (`point_net.fc1..fc3`) for polylines of `points` points
    /// with `point_dim` channels each; `points` must be a multiple of `cfg.map_group`.
    pub fn load(vb: VarBuilder, cfg: &GameFormerConfig, point_dim: usize, points: usize) -> Result<Self> {
        let [h1, h2] = cfg.map_mlp_dims;
        let vb_net = vb.pp("point_net");
        Ok(Self {
            fc1: linear(point_dim, h1, vb_net.pp("fc1"))?,
            fc2: linear(h1, h2, vb_net.pp("fc2"))?,
            fc3: linear(h2, cfg.d_model, vb_net.pp("fc3"))?,
            position: sinusoidal_encoding(points, cfg.d_model, vb.device())?.to_dtype(vb.dtype())?,
            dropout: Dropout::new(cfg.dropout),
            group: cfg.map_group,
        })
    }

    /// `(B, E, P, D)` → tokens `(B, E·P/group, d)` and padding mask `(B, E·P/group)` (1.0 =
    /// padding).
    pub fn forward_t(&self, xs: &Tensor, train: bool) -> Result<(Tensor, Tensor)> {
        let (b, e, p, _) = xs.dims4()?;
        let groups = p / self.group;
        let h = linear_nd(&self.fc1, xs)?.relu()?;
        let h = linear_nd(&self.fc2, &h)?.relu()?;
        let h = linear_nd(&self.fc3, &h)?.broadcast_add(&self.position)?;
        let h = self.dropout.forward(&h, train)?;
        let d = h.dim(D::Minus1)?;
        let tokens = h.reshape((b, e, groups, self.group, d))?.max(3)?.reshape((b, e * groups, d))?;
        let mask = xs
            .i((.., .., .., dims::polyline::X))?
            .eq(0.0)?
            .to_dtype(xs.dtype())?
            .reshape((b, e, groups, self.group))?
            .max(D::Minus1)?
            .reshape((b, e * groups))?;
        Ok((tokens, mask))
    }

    /// Batch of one: the groups that [`Self::forward_t`] does not mask (every point has
    /// x ≠ 0), as indices `element·(P/group) + k`, in order; plus `always` when given (the
    /// planner's first route token, which is never masked).
    pub fn unmasked_groups(&self, xs: &Tensor, always: Option<u32>) -> Result<Vec<u32>> {
        let (b, e, p, _) = xs.dims4()?;
        if b != 1 {
            candle_core::bail!("unmasked_groups: batch of {b}, expected 1");
        }
        let x: Vec<f32> = xs.i((0, .., .., dims::polyline::X))?.flatten_all()?.to_vec1()?;
        let groups = (e * p / self.group) as u32;
        Ok((0..groups)
            .filter(|&g| {
                Some(g) == always || {
                    let start = g as usize * self.group;
                    x[start..start + self.group].iter().all(|v| *v != 0.0)
                }
            })
            .collect())
    }

    /// Batch of one, inference: the tokens of `groups` only (from [`Self::unmasked_groups`]),
    /// `(1, E, P, D)` → `(1, G, d)`, equal to those rows of [`Self::forward_t`]'s tokens. The
    /// masked groups are never looked at by the attention that follows, so skipping them saves
    /// their MLP and their keys without changing any unmasked output.
    pub fn forward_groups(&self, xs: &Tensor, groups: &[u32]) -> Result<Tensor> {
        let (_, e, p, c) = xs.dims4()?;
        let per_element = p / self.group;
        let d = self.position.dim(1)?;
        let dev = xs.device();
        let index = Tensor::from_slice(groups, groups.len(), dev)?;
        let position_index: Vec<u32> = groups.iter().map(|g| g % per_element as u32).collect();
        let position = self
            .position
            .reshape((per_element, self.group, d))?
            .index_select(&Tensor::from_vec(position_index, groups.len(), dev)?, 0)?;
        let points = xs.reshape((e * per_element, self.group, c))?.index_select(&index, 0)?;
        let h = linear_nd(&self.fc1, &points)?.relu()?;
        let h = linear_nd(&self.fc2, &h)?.relu()?;
        let h = (linear_nd(&self.fc3, &h)? + position)?;
        h.max(1)?.unsqueeze(0)
    }
}

/// `nn.TransformerEncoderLayer` (post-norm, GELU, dropout): `x = LN(x + Drop(SA(x)))`,
/// `x = LN(x + FFN(x))`.
#[derive(Debug, Clone)]
pub struct FusionLayer {
    attention: MultiHeadAttention,
    norm1: LayerNorm,
    norm2: LayerNorm,
    ffn: FeedForward,
    dropout: Dropout,
}

impl FusionLayer {
    /// Builds one layer from `vb` (`self_attn`, `norm1`, `norm2`, `ffn`).
    pub fn load(vb: VarBuilder, cfg: &GameFormerConfig) -> Result<Self> {
        Ok(Self {
            attention: MultiHeadAttention::load(vb.pp("self_attn"), cfg.d_model, cfg.heads, cfg.dropout)?,
            norm1: LayerNorm::load(vb.pp("norm1"), cfg.d_model)?,
            norm2: LayerNorm::load(vb.pp("norm2"), cfg.d_model)?,
            ffn: FeedForward::load(vb.pp("ffn"), cfg.d_model, cfg.ffn_dim, cfg.dropout)?,
            dropout: Dropout::new(cfg.dropout),
        })
    }

    /// `(B, T, d)`, bias `(B, 1, 1, T)` → `(B, T, d)`.
    pub fn forward_t(&self, xs: &Tensor, bias: &Tensor, train: bool) -> Result<Tensor> {
        let attn = self.attention.forward_t(xs, xs, Some(bias), train)?;
        let xs = self.norm1.forward(&(xs + self.dropout.forward(&attn, train)?)?)?;
        self.norm2.forward(&(&xs + self.ffn.forward_t(&xs, train)?)?)
    }
}

/// What the encoder hands to the decoder.
#[derive(Debug, Clone)]
pub struct EncoderOutput {
    /// `(B, 21, 5)`: current (x, y, heading, vx, vy) of the ego and the 20 neighbour slots.
    pub current_states: Tensor,
    /// `(B, 236, d)`: fused scene tokens.
    pub encoding: Tensor,
    /// `(B, 236)`: 1.0 where the token is padding.
    pub mask: Tensor,
}

/// The scene encoder.
#[derive(Debug, Clone)]
pub struct Encoder {
    ego_encoder: AgentEncoder,
    agent_encoder: AgentEncoder,
    lane_encoder: VectorMapEncoder,
    crosswalk_encoder: VectorMapEncoder,
    layers: Vec<FusionLayer>,
}

impl Encoder {
    /// Builds the encoder from `vb` (`ego_encoder`, `agent_encoder`, `lane_encoder`,
    /// `crosswalk_encoder`, `fusion.0` … `fusion.{encoder_layers-1}`).
    pub fn load(vb: VarBuilder, cfg: &GameFormerConfig) -> Result<Self> {
        Ok(Self {
            ego_encoder: AgentEncoder::load(vb.pp("ego_encoder"), dims::EGO_CHANNELS, cfg.d_model)?,
            agent_encoder: AgentEncoder::load(vb.pp("agent_encoder"), dims::NEIGHBOR_CHANNELS, cfg.d_model)?,
            lane_encoder: VectorMapEncoder::load(vb.pp("lane_encoder"), cfg, dims::LANE_CHANNELS, dims::LANE_POINTS)?,
            crosswalk_encoder: VectorMapEncoder::load(
                vb.pp("crosswalk_encoder"),
                cfg,
                dims::CROSSWALK_CHANNELS,
                dims::CROSSWALK_POINTS,
            )?,
            layers: (0..cfg.encoder_layers)
                .map(|i| FusionLayer::load(vb.pp(format!("fusion.{i}")), cfg))
                .collect::<Result<Vec<_>>>()?,
        })
    }

    /// ego `(B, 21, 7)`, neighbours `(B, 20, 21, 11)`, lanes `(B, 40, 50, 7)`, crosswalks
    /// `(B, 5, 30, 3)`.
    ///
    /// Actor mask: a neighbour slot is padding when x + y + heading + vx + vy of its current
    /// frame sum to 0 (the reference's rule). The ego is never masked, unlike the reference, in
    /// which a standing ego (at the origin by construction, heading 0, speed 0) is masked from
    /// every attention. The ego is always present, and keeping its token also guarantees every
    /// query at least one valid key.
    pub fn forward_t(
        &self,
        ego: &Tensor,
        neighbors: &Tensor,
        lanes: &Tensor,
        crosswalks: &Tensor,
        train: bool,
    ) -> Result<EncoderOutput> {
        let _span = tracing::trace_span!("gameformer_encoder").entered();
        let (b, n, t, c) = neighbors.dims4()?;
        let encoded_ego = self.ego_encoder.forward(ego)?.unsqueeze(1)?;
        let encoded_neighbors = self.agent_encoder.forward(&neighbors.reshape((b * n, t, c))?)?.reshape((b, n, ()))?;
        let (current_states, actor_mask) = actor_states(ego, neighbors)?;
        let (lane_tokens, lane_mask) = self.lane_encoder.forward_t(lanes, train)?;
        let (crosswalk_tokens, crosswalk_mask) = self.crosswalk_encoder.forward_t(crosswalks, train)?;
        let encoding = Tensor::cat(&[&encoded_ego, &encoded_neighbors, &lane_tokens, &crosswalk_tokens], 1)?;
        let mask =
            Tensor::cat(&[&actor_mask, &lane_mask.to_dtype(DType::F32)?, &crosswalk_mask.to_dtype(DType::F32)?], 1)?;
        self.fuse(current_states, encoding, mask, train)
    }

    /// The fusion layers over `encoding (B, S, d)` with padding `mask (B, S)`.
    fn fuse(&self, current_states: Tensor, mut encoding: Tensor, mask: Tensor, train: bool) -> Result<EncoderOutput> {
        let mask = mask.to_dtype(encoding.dtype())?;
        let bias = mask_bias(&mask)?;
        for layer in &self.layers {
            encoding = layer.forward_t(&encoding, &bias, train)?;
        }
        Ok(EncoderOutput { current_states, encoding, mask })
    }

    /// `(N, T, C)` neighbour histories → `(N, d)`, running the LSTM once for all empty slots
    /// (every value 0): its output on a zero history is the same for each of them, so it is
    /// computed on one row and copied (same values as encoding every slot).
    fn encode_neighbor_slots(&self, neighbors: &Tensor) -> Result<Tensor> {
        let (n, t, c) = neighbors.dims3()?;
        let values: Vec<f32> = neighbors.flatten_all()?.to_vec1()?;
        let mut rows: Vec<u32> = Vec::with_capacity(n);
        let mut empty_row = None;
        let mut source = Vec::with_capacity(n);
        for slot in 0..n {
            let empty = values[slot * t * c..(slot + 1) * t * c].iter().all(|v| *v == 0.0);
            if empty && let Some(row) = empty_row {
                source.push(row);
                continue;
            }
            let row = rows.len() as u32;
            rows.push(slot as u32);
            if empty {
                empty_row = Some(row);
            }
            source.push(row);
        }
        if rows.len() == n {
            return self.agent_encoder.forward(neighbors);
        }
        let dev = neighbors.device();
        let encoded =
            self.agent_encoder.forward(&neighbors.index_select(&Tensor::from_slice(&rows, rows.len(), dev)?, 0)?)?;
        encoded.index_select(&Tensor::from_vec(source, n, dev)?, 0)
    }

    /// Batch of one, inference: as [`Self::forward_t`] without dropout, but the masked map
    /// tokens are left out of the encoding (`(1, 21 + G, d)`, mask `(1, 21 + G)`). Actor tokens
    /// all stay, in place, because the decoder reads the first agents by position. Every
    /// unmasked token gets the value it has in the full encoding (up to summation order).
    pub fn forward_unmasked(
        &self,
        ego: &Tensor,
        neighbors: &Tensor,
        lanes: &Tensor,
        crosswalks: &Tensor,
    ) -> Result<EncoderOutput> {
        let _span = tracing::trace_span!("gameformer_encoder", unmasked = true).entered();
        let (b, n, t, c) = neighbors.dims4()?;
        if b != 1 {
            candle_core::bail!("forward_unmasked: batch of {b}, expected 1");
        }
        let encoded_ego = self.ego_encoder.forward(ego)?.unsqueeze(1)?;
        let encoded_neighbors = self.encode_neighbor_slots(&neighbors.reshape((n, t, c))?)?.unsqueeze(0)?;
        let mut tokens = vec![encoded_ego, encoded_neighbors];
        let (current_states, actor_mask) = actor_states(ego, neighbors)?;
        let mut map_tokens = 0;
        for (encoder, xs) in [(&self.lane_encoder, lanes), (&self.crosswalk_encoder, crosswalks)] {
            let groups = encoder.unmasked_groups(xs, None)?;
            if !groups.is_empty() {
                map_tokens += groups.len();
                tokens.push(encoder.forward_groups(xs, &groups)?);
            }
        }
        let map_mask = Tensor::zeros((1, map_tokens), DType::F32, ego.device())?;
        let mask = Tensor::cat(&[&actor_mask, &map_mask], 1)?;
        self.fuse(current_states, Tensor::cat(&tokens, 1)?, mask, false)
    }
}

/// ego `(B, T, 7)`, neighbours `(B, N, T, 11)` → current states `(B, 1 + N, 5)` and the actor
/// padding mask `(B, 1 + N)` (f32, 1.0 = padding; see [`Encoder::forward_t`] for the rule).
fn actor_states(ego: &Tensor, neighbors: &Tensor) -> Result<(Tensor, Tensor)> {
    let (b, _, t, _) = neighbors.dims4()?;
    let ego_now = ego.i((.., t - 1, ..ACTOR_STATE_CHANNELS))?.unsqueeze(1)?;
    let neighbors_now = neighbors.i((.., .., t - 1, ..ACTOR_STATE_CHANNELS))?;
    let current_states = Tensor::cat(&[&ego_now, &neighbors_now], 1)?.contiguous()?;
    let neighbor_mask = neighbors_now.sum(D::Minus1)?.eq(0.0)?.to_dtype(DType::F32)?;
    let ego_mask = Tensor::zeros((b, 1), DType::F32, ego.device())?;
    Ok((current_states, Tensor::cat(&[&ego_mask, &neighbor_mask], 1)?))
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;
    use candle_nn::VarMap;

    #[test]
    fn map_tokens_pool_groups_and_mask_zero_points() {
        let dev = Device::Cpu;
        let cfg = GameFormerConfig::tiny();
        let vm = VarMap::new();
        let enc = VectorMapEncoder::load(VarBuilder::from_varmap(&vm, DType::F32, &dev), &cfg, 3, 30).unwrap();
        // One element: points 0..9 valid, point 13 has x == 0, points 20..29 valid.
        let mut pts = vec![0f32; 30 * 3];
        for p in 0..30 {
            pts[p * 3] = if p == 13 { 0.0 } else { 1.0 + p as f32 };
            pts[p * 3 + 1] = 0.5;
        }
        let xs = Tensor::from_vec(pts, (1, 1, 30, 3), &dev).unwrap();
        let (tokens, mask) = enc.forward_t(&xs, false).unwrap();
        assert_eq!(tokens.dims(), &[1, 3, cfg.d_model]);
        assert_eq!(mask.to_vec2::<f32>().unwrap(), vec![vec![0.0, 1.0, 0.0]]);
    }

    #[test]
    fn empty_neighbour_slots_are_masked_but_a_standing_ego_is_not() {
        let dev = Device::Cpu;
        let cfg = GameFormerConfig::tiny();
        let vm = VarMap::new();
        let enc = Encoder::load(VarBuilder::from_varmap(&vm, DType::F32, &dev), &cfg).unwrap();
        let ego = Tensor::zeros((1, 21, 7), DType::F32, &dev).unwrap();
        let mut nb = vec![0f32; 20 * 21 * 11];
        // Neighbour 3 is present now (x = 5 m).
        nb[(3 * 21 + 20) * 11] = 5.0;
        let neighbors = Tensor::from_vec(nb, (1, 20, 21, 11), &dev).unwrap();
        let lanes = Tensor::zeros((1, 40, 50, 7), DType::F32, &dev).unwrap();
        let crosswalks = Tensor::zeros((1, 5, 30, 3), DType::F32, &dev).unwrap();
        let out = enc.forward_t(&ego, &neighbors, &lanes, &crosswalks, false).unwrap();
        assert_eq!(out.encoding.dims(), &[1, cfg.scene_tokens(), cfg.d_model]);
        let mask = out.mask.to_vec2::<f32>().unwrap().remove(0);
        assert_eq!(mask[0], 0.0, "ego");
        assert_eq!(mask[1 + 3], 0.0, "present neighbour");
        assert_eq!(mask.iter().filter(|m| **m == 0.0).count(), 2);
        assert_eq!(out.current_states.dims(), &[1, 21, ACTOR_STATE_CHANNELS]);
        // Finite everywhere, even with every map token padded.
        assert!(out.encoding.flatten_all().unwrap().to_vec1::<f32>().unwrap().iter().all(|x| x.is_finite()));
    }
}
