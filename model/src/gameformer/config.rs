//! Sizes of the GameFormer network.

use asyncdriver_protocol::dims;
use serde::{Deserialize, Serialize};

/// Why a [`GameFormerConfig`] cannot build a network.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ConfigError {
    /// A width, count or size that must be at least 1 is 0.
    #[error("{field} must be positive")]
    Zero {
        /// Name of the offending [`GameFormerConfig`] field (`map_mlp_dims[0]` for an array
        /// entry).
        field: &'static str,
    },
    /// `d_model` cannot be split into `heads` equal attention heads.
    #[error("d_model {d_model} is not divisible by heads {heads}")]
    HeadsDoNotDivide {
        /// The configured model width.
        d_model: usize,
        /// The configured number of attention heads.
        heads: usize,
    },
    /// `predicted_neighbors` (the value held) exceeds `dims::MAX_NEIGHBORS`.
    #[error("predicted_neighbors {0} exceeds the {max} neighbours of the scene", max = dims::MAX_NEIGHBORS)]
    TooManyNeighbors(usize),
    /// The dropout probability (the value held) is not in `[0, 1)`.
    #[error("dropout {0} is outside [0, 1)")]
    Dropout(f32),
    /// A polyline's point count is not a multiple of `map_group`, so max-pooling into map
    /// tokens would leave a partial group.
    #[error("{what} has {points} points, not a multiple of the pooling group {group}")]
    Group {
        /// Which polyline kind: `"lanes"`, `"crosswalks"` or `"route lanes"`.
        what: &'static str,
        /// Points per polyline of that kind (from `dims`).
        points: usize,
        /// The configured `map_group`.
        group: usize,
    },
    /// `d_model` (the value held) is odd; the sinusoidal positional encoding pairs sin/cos
    /// channels.
    #[error("d_model {0} must be even for the sinusoidal positional encoding")]
    OddModel(usize),
    /// `static_object_rows` (the value held) exceeds `dims::MAX_NEIGHBORS`.
    #[error("static_object_rows {0} exceeds the {max} neighbour rows of the scene", max = dims::MAX_NEIGHBORS)]
    TooManyStaticRows(usize),
}

/// Hyper-parameters of [`super::GameFormer`].
///
/// Tensor dimensions that come from the scene (history length, number of lanes, points per
/// lane, ...) are not here: they are fixed by [`asyncdriver_protocol::dims`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct GameFormerConfig {
    /// Width of every token (agent LSTM hidden size, map point MLP output, transformer width).
    pub d_model: usize,
    /// Attention heads of every transformer and of the Adaptive Injection Blocks.
    pub heads: usize,
    /// Hidden width of the transformer feed-forward blocks (reference: 4·d_model).
    pub ffn_dim: usize,
    /// Dropout probability used everywhere dropout appears in the reference.
    pub dropout: f32,
    /// Post-norm layers of the fusion encoder.
    pub encoder_layers: usize,
    /// Interaction (level-k, k ≥ 1) decoder levels; level 0 always exists, so the decoder
    /// produces `decoder_levels + 1` predictions.
    pub decoder_levels: usize,
    /// Trajectory modes per agent.
    pub modes: usize,
    /// Neighbours whose futures are decoded (the ego is added as agent 0).
    pub predicted_neighbors: usize,
    /// Steps of every predicted trajectory and of the plan (10 Hz).
    pub future_steps: usize,
    /// Hidden width of the point MLP of the vector map encoders (reference 64 → 128 → d).
    pub map_mlp_dims: [usize; 2],
    /// Points max-pooled into one map token.
    pub map_group: usize,
    /// Hidden width of the GMM trajectory MLP (reference 512 = 2·d_model).
    pub gmm_hidden: usize,
    /// Hidden width of the GMM score MLP (reference 64).
    pub score_hidden: usize,
    /// Hidden width of the future encoder MLP (reference 64).
    pub future_hidden: usize,
    /// Hidden width of the plan MLP (reference 256 = d_model).
    pub plan_hidden: usize,
    /// Width of the instruction feature injected by the Adaptive Injection Blocks.
    pub feature_dim: usize,
    /// Build the Adaptive Injection Blocks. Without them the network is the plain GameFormer
    /// and ignores any feature.
    pub injection: bool,
    /// Neighbour rows the weights expect to hold static objects (the observation's
    /// `static_object_rows`; `scene_flags::STATIC_OBJECT_ROWS`). Not a shape: the same network
    /// reads either observation, but weights trained on one plan blind to what the other
    /// shows, so whoever builds the frames for these weights builds them this way. 0 (the
    /// reference's agents-only observation) where a file does not say.
    #[serde(default)]
    pub static_object_rows: usize,
}

impl GameFormerConfig {
    /// The configuration AsyncDriver trains and evaluates (fact sheet §2).
    pub fn paper() -> Self {
        Self {
            d_model: 256,
            heads: 8,
            ffn_dim: 1024,
            dropout: 0.1,
            encoder_layers: 3,
            decoder_levels: 2,
            modes: 6,
            predicted_neighbors: 10,
            future_steps: dims::PLAN_POSES,
            map_mlp_dims: [64, 128],
            map_group: 10,
            gmm_hidden: 512,
            score_hidden: 64,
            future_hidden: 64,
            plan_hidden: 256,
            feature_dim: dims::FEATURE_DIM,
            injection: true,
            static_object_rows: 0,
        }
    }

    /// The configuration of the real-time planner on one CPU core: the paper's structure
    /// (all inputs, 6 modes, 10 predicted neighbours, 80 steps) at half the width, two encoder
    /// layers, one interaction level and a future-encoder hidden width of 32 (its second layer
    /// runs on all 11·6·80 predicted steps and was the decoder's largest cost), so that a batch-1 forward pass stays a few
    /// milliseconds on one core (see `benches/gameformer.rs`).
    pub fn cpu_default() -> Self {
        Self {
            d_model: 128,
            heads: 4,
            ffn_dim: 256,
            dropout: 0.1,
            encoder_layers: 2,
            decoder_levels: 1,
            modes: 6,
            predicted_neighbors: 10,
            future_steps: dims::PLAN_POSES,
            map_mlp_dims: [64, 128],
            map_group: 10,
            gmm_hidden: 256,
            score_hidden: 64,
            future_hidden: 32,
            plan_hidden: 128,
            feature_dim: dims::FEATURE_DIM,
            injection: true,
            static_object_rows: 0,
        }
    }

    /// A narrower real-time configuration for a tick well inside 15 ms on one core: the
    /// structure of [`Self::cpu_default`] at width 64 (the agent LSTMs, the fusion layers and
    /// the map point nets scale with the square of the width), map point nets 32 → 64.
    pub fn cpu_small() -> Self {
        Self {
            d_model: 64,
            heads: 4,
            ffn_dim: 128,
            map_mlp_dims: [32, 64],
            gmm_hidden: 192,
            score_hidden: 32,
            plan_hidden: 128,
            ..Self::cpu_default()
        }
    }

    /// A very small configuration for tests (same structure, every width tiny).
    pub fn tiny() -> Self {
        Self {
            d_model: 16,
            heads: 2,
            ffn_dim: 32,
            dropout: 0.1,
            encoder_layers: 1,
            decoder_levels: 1,
            modes: 3,
            predicted_neighbors: 2,
            future_steps: dims::PLAN_POSES,
            map_mlp_dims: [8, 16],
            map_group: 10,
            gmm_hidden: 32,
            score_hidden: 8,
            future_hidden: 8,
            plan_hidden: 16,
            feature_dim: 12,
            injection: true,
            static_object_rows: 0,
        }
    }

    /// Agents decoded per level: the ego plus the predicted neighbours.
    pub fn decoded_agents(&self) -> usize {
        self.predicted_neighbors + 1
    }

    /// Width of one attention head.
    pub fn head_dim(&self) -> usize {
        self.d_model / self.heads
    }

    /// Scene tokens of the fusion encoder: ego, neighbours, lane groups, crosswalk groups.
    pub fn scene_tokens(&self) -> usize {
        1 + dims::MAX_NEIGHBORS
            + dims::MAX_LANES * (dims::LANE_POINTS / self.map_group)
            + dims::MAX_CROSSWALKS * (dims::CROSSWALK_POINTS / self.map_group)
    }

    /// Checks that the sizes are consistent.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let positive = [
            ("d_model", self.d_model),
            ("heads", self.heads),
            ("ffn_dim", self.ffn_dim),
            ("modes", self.modes),
            ("future_steps", self.future_steps),
            ("map_mlp_dims[0]", self.map_mlp_dims[0]),
            ("map_mlp_dims[1]", self.map_mlp_dims[1]),
            ("map_group", self.map_group),
            ("gmm_hidden", self.gmm_hidden),
            ("score_hidden", self.score_hidden),
            ("future_hidden", self.future_hidden),
            ("plan_hidden", self.plan_hidden),
            ("feature_dim", self.feature_dim),
        ];
        for (field, v) in positive {
            if v == 0 {
                return Err(ConfigError::Zero { field });
            }
        }
        if !self.d_model.is_multiple_of(self.heads) {
            return Err(ConfigError::HeadsDoNotDivide { d_model: self.d_model, heads: self.heads });
        }
        if !self.d_model.is_multiple_of(2) {
            return Err(ConfigError::OddModel(self.d_model));
        }
        if self.predicted_neighbors > dims::MAX_NEIGHBORS {
            return Err(ConfigError::TooManyNeighbors(self.predicted_neighbors));
        }
        if self.static_object_rows > dims::MAX_NEIGHBORS {
            return Err(ConfigError::TooManyStaticRows(self.static_object_rows));
        }
        if !(0.0..1.0).contains(&self.dropout) {
            return Err(ConfigError::Dropout(self.dropout));
        }
        for (what, points) in [
            ("lanes", dims::LANE_POINTS),
            ("crosswalks", dims::CROSSWALK_POINTS),
            ("route lanes", dims::ROUTE_LANE_POINTS),
        ] {
            if !points.is_multiple_of(self.map_group) {
                return Err(ConfigError::Group { what, points, group: self.map_group });
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shipped_configs_are_valid() {
        for cfg in [GameFormerConfig::paper(), GameFormerConfig::cpu_default(), GameFormerConfig::tiny()] {
            cfg.validate().unwrap();
        }
        assert_eq!(GameFormerConfig::paper().scene_tokens(), 236);
        assert_eq!(GameFormerConfig::paper().decoded_agents(), 11);
    }

    #[test]
    fn inconsistent_sizes_are_rejected() {
        let cfg = GameFormerConfig { heads: 3, ..GameFormerConfig::paper() };
        assert!(matches!(cfg.validate(), Err(ConfigError::HeadsDoNotDivide { .. })));
        let cfg = GameFormerConfig { predicted_neighbors: 21, ..GameFormerConfig::paper() };
        assert_eq!(cfg.validate(), Err(ConfigError::TooManyNeighbors(21)));
        let cfg = GameFormerConfig { map_group: 7, ..GameFormerConfig::paper() };
        assert!(matches!(cfg.validate(), Err(ConfigError::Group { .. })));
        let cfg = GameFormerConfig { dropout: 1.0, ..GameFormerConfig::paper() };
        assert_eq!(cfg.validate(), Err(ConfigError::Dropout(1.0)));
        let cfg = GameFormerConfig { modes: 0, ..GameFormerConfig::paper() };
        assert_eq!(cfg.validate(), Err(ConfigError::Zero { field: "modes" }));
    }
}
