//! [`PlanningNetwork`]: GameFormer weights and configuration from disk, one forward pass per
//! [`SceneFrame`].

use std::path::{Path, PathBuf};
use std::time::Instant;

use asyncdriver_model::gameformer::model::EGO_AGENT;
use asyncdriver_model::gameformer::{GameFormer, GameFormerConfig, SceneInputs};
use asyncdriver_protocol::SceneFrame;
use asyncdriver_protocol::dims::{NEIGHBOR_PAST_STEPS, PLAN_POSES, neighbor};
use candle_core::{D, DType, Device, IndexOp, Tensor};
use candle_nn::{VarBuilder, VarMap};

use crate::error::NetworkError;

/// Configuration file names looked up next to a weights file, in this order.
pub const CONFIG_FILE_NAMES: [&str; 3] = ["gameformer.json", "config.json", "config.toml"];

/// One predicted neighbour: the best mode of the final decoder level.
#[derive(Debug, Clone, PartialEq)]
pub struct PredictedNeighbor {
    /// Row of the neighbour in `SceneFrame::neighbor_agents_past`.
    pub row: usize,
    /// Box length and width at the current step (m).
    pub length: f32,
    pub width: f32,
    /// Heading at the current step (rad, ego frame).
    pub heading: f32,
    /// Ego-frame (x, y) at 0.1 … T·0.1 s, `future_steps` entries.
    pub positions: Vec<[f32; 2]>,
}

/// Where the time of [`PlanningNetwork::plan`] went (µs).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct NetworkTiming {
    /// SceneFrame (and feature) → tensors.
    pub inputs_us: u32,
    /// Encoder + decoder + planning head, including reading the outputs back.
    pub forward_us: u32,
}

/// The network's answer to one frame, in the ego frame of the frame.
#[derive(Debug, Clone, PartialEq)]
pub struct NetworkPlan {
    /// Raw ego plan (x, y) at 0.1 … 8.0 s.
    pub plan: [[f32; 2]; PLAN_POSES],
    /// Valid neighbours among the decoded ones, nearest first.
    pub neighbors: Vec<PredictedNeighbor>,
    /// Whether an instruction feature was injected.
    pub used_feature: bool,
    pub timing: NetworkTiming,
}

/// Where the network's weights came from.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum WeightSource {
    File(PathBuf),
    /// Random initialisation (tests, pipeline checks): the plans mean nothing.
    Fresh,
}

/// GameFormer ready for batch-1 inference on the CPU.
#[derive(Debug, Clone)]
pub struct PlanningNetwork {
    model: GameFormer,
    device: Device,
    source: WeightSource,
}

fn to_us(d: std::time::Duration) -> u32 {
    d.as_micros().min(u32::MAX as u128) as u32
}

impl PlanningNetwork {
    /// Loads `weights` (safetensors) with the configuration found next to it
    /// ([`CONFIG_FILE_NAMES`]).
    pub fn load(weights: &Path) -> Result<Self, NetworkError> {
        let cfg = find_config(weights)?;
        Self::load_with_config(weights, &cfg)
    }

    /// Loads `weights` (safetensors) for the configuration `cfg`. Every variable of the network
    /// must be in the file with its shape; nothing is initialised silently.
    pub fn load_with_config(weights: &Path, cfg: &GameFormerConfig) -> Result<Self, NetworkError> {
        cfg.validate().map_err(NetworkError::Config)?;
        let bytes =
            std::fs::read(weights).map_err(|source| NetworkError::Io { path: weights.to_path_buf(), source })?;
        let device = Device::Cpu;
        // Parsing the header and the tensor table happens here; a truncated or garbled file
        // fails before any variable is looked up.
        let vb = VarBuilder::from_buffered_safetensors(bytes, DType::F32, &device)
            .map_err(|source| NetworkError::Corrupted { path: weights.to_path_buf(), source })?;
        let model = GameFormer::load(vb, cfg)
            .map_err(|source| NetworkError::Mismatch { path: weights.to_path_buf(), source })?;
        tracing::info!(path = %weights.display(), d_model = cfg.d_model, "GameFormer weights loaded");
        Ok(Self { model, device, source: WeightSource::File(weights.to_path_buf()) })
    }

    /// Randomly initialised weights: for pipeline checks only, the plans mean nothing.
    pub fn fresh(cfg: &GameFormerConfig) -> Result<Self, NetworkError> {
        cfg.validate().map_err(NetworkError::Config)?;
        let device = Device::Cpu;
        let vm = VarMap::new();
        let model =
            GameFormer::load(VarBuilder::from_varmap(&vm, DType::F32, &device), cfg).map_err(NetworkError::Build)?;
        tracing::warn!("GameFormer with freshly initialised weights: its plans are meaningless");
        Ok(Self { model, device, source: WeightSource::Fresh })
    }

    pub fn config(&self) -> &GameFormerConfig {
        self.model.config()
    }

    pub fn source(&self) -> &WeightSource {
        &self.source
    }

    /// Plans one frame. `feature`: an instruction feature of `feature_dim` values (one token),
    /// or `None` to plan without injection. The frame is taken as it is (validate frames that
    /// come from another process first).
    pub fn plan(&self, frame: &SceneFrame, feature: Option<&[f32]>) -> Result<NetworkPlan, NetworkError> {
        let _span = tracing::debug_span!("network_plan", tick = frame.tick).entered();
        let cfg = self.model.config();
        let started = Instant::now();
        let inputs = SceneInputs::from_frame(frame, &self.device).map_err(NetworkError::Forward)?;
        let feature = match feature {
            Some(f) if f.len() != cfg.feature_dim => {
                return Err(NetworkError::FeatureWidth { got: f.len(), expected: cfg.feature_dim });
            }
            Some(f) if f.iter().any(|v| !v.is_finite()) => return Err(NetworkError::FeatureNotFinite),
            Some(f) => {
                Some(Tensor::from_slice(f, (1, 1, cfg.feature_dim), &self.device).map_err(NetworkError::Forward)?)
            }
            None => None,
        };
        let inputs_done = Instant::now();
        let out = self.model.forward_t(&inputs, feature.as_ref(), false).map_err(NetworkError::Forward)?;
        let (plan, neighbors) = read_outputs(&out, frame, cfg).map_err(NetworkError::Forward)?;
        let done = Instant::now();
        if plan.iter().flatten().any(|v| !v.is_finite()) {
            return Err(NetworkError::PlanNotFinite);
        }
        Ok(NetworkPlan {
            plan,
            neighbors,
            used_feature: feature.is_some(),
            timing: NetworkTiming { inputs_us: to_us(inputs_done - started), forward_us: to_us(done - inputs_done) },
        })
    }
}

type Outputs = ([[f32; 2]; PLAN_POSES], Vec<PredictedNeighbor>);

fn read_outputs(
    out: &asyncdriver_model::gameformer::GameFormerOutput,
    frame: &SceneFrame,
    cfg: &GameFormerConfig,
) -> candle_core::Result<Outputs> {
    // (1, T, 2) → T rows.
    let rows: Vec<Vec<f32>> = out.plan.i(0)?.to_vec2()?;
    if rows.len() != PLAN_POSES {
        candle_core::bail!("plan has {} steps, expected {PLAN_POSES}", rows.len());
    }
    let mut plan = [[0.0f32; 2]; PLAN_POSES];
    for (p, r) in plan.iter_mut().zip(&rows) {
        *p = [r[0], r[1]];
    }
    let last = out.final_level()?;
    // scores (1, N, M) → best mode per agent; trajectories (1, N, M, T, 4).
    let best: Vec<u32> = last.scores.i(0)?.argmax(D::Minus1)?.to_vec1()?;
    let traj = last.trajectories.i(0)?;
    let now = NEIGHBOR_PAST_STEPS - 1;
    let mut neighbors = Vec::new();
    for (agent, &mode) in best.iter().enumerate() {
        if agent == EGO_AGENT {
            continue;
        }
        let row = agent - 1;
        if row >= frame.neighbor_count as usize {
            continue;
        }
        let state = &frame.neighbor_agents_past[row][now];
        if state.iter().all(|v| *v == 0.0) {
            continue; // not observed now: the reference leaves such rows empty
        }
        let xy: Vec<Vec<f32>> = traj.i((agent, mode as usize))?.narrow(D::Minus1, 0, 2)?.to_vec2()?;
        neighbors.push(PredictedNeighbor {
            row,
            length: state[neighbor::LENGTH],
            width: state[neighbor::WIDTH],
            heading: state[neighbor::HEADING],
            positions: xy.into_iter().map(|r| [r[0], r[1]]).collect(),
        });
    }
    debug_assert!(neighbors.len() <= cfg.predicted_neighbors);
    Ok((plan, neighbors))
}

/// Reads the [`GameFormerConfig`] next to `weights`: the first of [`CONFIG_FILE_NAMES`] that
/// exists. A JSON file may hold the configuration itself or under a `"model"` key (a training
/// run's config).
pub fn find_config(weights: &Path) -> Result<GameFormerConfig, NetworkError> {
    let dir = weights.parent().unwrap_or(Path::new("."));
    for name in CONFIG_FILE_NAMES {
        let path = dir.join(name);
        if path.is_file() {
            return read_config(&path);
        }
    }
    Err(NetworkError::NoConfig { dir: dir.to_path_buf() })
}

/// Reads a [`GameFormerConfig`] from a `.json` or `.toml` file.
pub fn read_config(path: &Path) -> Result<GameFormerConfig, NetworkError> {
    let text = std::fs::read_to_string(path).map_err(|source| NetworkError::Io { path: path.to_path_buf(), source })?;
    let bad = |reason: String| NetworkError::BadConfig { path: path.to_path_buf(), reason };
    let cfg: GameFormerConfig = if path.extension().is_some_and(|e| e == "toml") {
        toml::from_str(&text).map_err(|e| bad(e.to_string()))?
    } else {
        let value: serde_json::Value = serde_json::from_str(&text).map_err(|e| bad(e.to_string()))?;
        let inner = value.get("model").cloned().unwrap_or(value);
        serde_json::from_value(inner).map_err(|e| bad(e.to_string()))?
    };
    cfg.validate().map_err(NetworkError::Config)?;
    Ok(cfg)
}

/// A named configuration for command lines.
pub fn named_config(name: &str) -> Option<GameFormerConfig> {
    match name {
        "paper" => Some(GameFormerConfig::paper()),
        "cpu_default" | "cpu-default" => Some(GameFormerConfig::cpu_default()),
        "tiny" => Some(GameFormerConfig::tiny()),
        _ => None,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use asyncdriver_protocol::dims::neighbor;

    fn save_tiny(dir: &Path, cfg: &GameFormerConfig) -> PathBuf {
        let vm = VarMap::new();
        GameFormer::load(VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu), cfg).unwrap();
        let path = dir.join("model.safetensors");
        vm.save(&path).unwrap();
        path
    }

    fn frame_with_neighbor() -> Box<SceneFrame> {
        let mut f = SceneFrame::boxed_zeroed();
        f.ego_speed = 5.0;
        f.neighbor_count = 1;
        for row in f.neighbor_agents_past[0].iter_mut() {
            row[neighbor::X] = 12.0;
            row[neighbor::LENGTH] = 4.5;
            row[neighbor::WIDTH] = 2.0;
            row[neighbor::IS_VEHICLE] = 1.0;
        }
        f
    }

    #[test]
    fn saved_weights_reload_with_their_config_and_plan_the_same() {
        let dir = tempfile::tempdir().unwrap();
        let cfg = GameFormerConfig::tiny();
        let path = save_tiny(dir.path(), &cfg);
        std::fs::write(dir.path().join("config.json"), serde_json::json!({ "model": cfg }).to_string()).unwrap();
        let a = PlanningNetwork::load(&path).unwrap();
        let b = PlanningNetwork::load_with_config(&path, &cfg).unwrap();
        let f = frame_with_neighbor();
        let feature = vec![0.5f32; cfg.feature_dim];
        let pa = a.plan(&f, Some(&feature)).unwrap();
        let pb = b.plan(&f, Some(&feature)).unwrap();
        assert_eq!(pa.plan, pb.plan);
        assert!(pa.used_feature);
        assert_eq!(pa.neighbors.len(), 1);
        assert_eq!(pa.neighbors[0].positions.len(), PLAN_POSES);
        assert_eq!(pa.neighbors[0].width, 2.0);
        assert!(matches!(a.plan(&f, Some(&[0.0; 3])), Err(NetworkError::FeatureWidth { got: 3, expected: 12 })));
    }

    #[test]
    fn missing_truncated_and_mismatched_files_are_typed_errors() {
        let dir = tempfile::tempdir().unwrap();
        let cfg = GameFormerConfig::tiny();
        let missing = dir.path().join("nothing.safetensors");
        assert!(matches!(PlanningNetwork::load_with_config(&missing, &cfg), Err(NetworkError::Io { .. })));
        assert!(matches!(PlanningNetwork::load(&missing), Err(NetworkError::NoConfig { .. })));

        let path = save_tiny(dir.path(), &cfg);
        let bytes = std::fs::read(&path).unwrap();
        let truncated = dir.path().join("truncated.safetensors");
        std::fs::write(&truncated, &bytes[..bytes.len() / 2]).unwrap();
        let e = PlanningNetwork::load_with_config(&truncated, &cfg).unwrap_err();
        assert!(matches!(e, NetworkError::Corrupted { .. }), "{e}");

        // Saved for one size, loaded for another: shapes differ.
        let wider = GameFormerConfig { d_model: 32, ..cfg.clone() };
        let e = PlanningNetwork::load_with_config(&path, &wider).unwrap_err();
        assert!(matches!(e, NetworkError::Mismatch { .. }), "{e}");
        assert!(e.to_string().contains("model.safetensors"), "{e}");

        std::fs::write(dir.path().join("config.toml"), "d_model = \"wide\"").unwrap();
        assert!(matches!(PlanningNetwork::load(&path), Err(NetworkError::BadConfig { .. })));
    }

    #[test]
    fn toml_config_next_to_weights_is_found() {
        let dir = tempfile::tempdir().unwrap();
        let cfg = GameFormerConfig::tiny();
        let path = save_tiny(dir.path(), &cfg);
        std::fs::write(dir.path().join("config.toml"), toml::to_string(&cfg).unwrap()).unwrap();
        assert_eq!(find_config(&path).unwrap(), cfg);
        assert!(PlanningNetwork::fresh(&cfg).unwrap().plan(&SceneFrame::zeroed(), None).is_ok());
    }
}
