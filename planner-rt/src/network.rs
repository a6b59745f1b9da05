//! [`PlanningNetwork`]: GameFormer weights and configuration from disk, one forward pass per
//! [`SceneFrame`].

use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};
use std::time::Instant;

use asyncdriver_model::gameformer::layers::untracked_tensors;
use asyncdriver_model::gameformer::model::EGO_AGENT;
use asyncdriver_model::gameformer::{GameFormer, GameFormerConfig, SceneInputs, is_injection_variable};
use asyncdriver_protocol::dims::{NEIGHBOR_PAST_STEPS, PLAN_POSES, neighbor};
use asyncdriver_protocol::{SceneFrame, scene_flags};
use candle_core::safetensors::BufferedSafetensors;
use candle_core::{D, DType, Device, IndexOp, Shape, Tensor};
use candle_nn::var_builder::SimpleBackend;
use candle_nn::{Init, VarBuilder, VarMap};

use crate::error::NetworkError;

/// Configuration file names looked up next to a weights file, in this order.
pub const CONFIG_FILE_NAMES: [&str; 3] = ["gameformer.json", "config.json", "config.toml"];

/// The gate (before `tanh`) of every Adaptive Injection Block of [`PlanningNetwork::fresh`].
pub const FRESH_GATE: f64 = 0.5;

/// One predicted neighbour: the best mode of the final decoder level.
#[derive(Debug, Clone, PartialEq)]
pub struct PredictedNeighbor {
    /// Row of the neighbour in `SceneFrame::neighbor_agents_past`.
    pub row: usize,
    /// Box length at the current step (m).
    pub length: f32,
    /// Box width at the current step (m).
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
    /// Encoder + decoder + planning head, including reading the outputs back
    /// (`encode_us + decode_us`).
    pub forward_us: u32,
    /// Scene encoder (agent LSTMs, map point nets, fusion transformer).
    pub encode_us: u32,
    /// Decoder levels, planning head and reading the outputs back.
    pub decode_us: u32,
}

/// The network's answer to one frame, in the ego frame of the frame.
#[derive(Debug, Clone, PartialEq)]
pub struct NetworkPlan {
    /// Raw ego plan (x, y) at 0.1 … 8.0 s.
    pub plan: [[f32; 2]; PLAN_POSES],
    /// Valid neighbours among the decoded ones, nearest first.
    pub neighbors: Vec<PredictedNeighbor>,
    /// Whether an instruction feature was injected and the injected term is non-zero (the
    /// network has blocks and a gate that is not zero).
    pub used_feature: bool,
    /// Time spent on this forward pass.
    pub timing: NetworkTiming,
}

/// Where the network's weights came from.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum WeightSource {
    /// Loaded from this safetensors file.
    File(PathBuf),
    /// Random initialisation (tests, pipeline checks): the plans mean nothing.
    Fresh,
}

/// What loading does with Adaptive Injection variables that the checkpoint lacks.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum MissingInjection {
    /// Every variable of the network must be in the file.
    #[default]
    Error,
    /// A checkpoint without any injection variable (a GameFormer-only planner, the starting
    /// point of the paper's injection training) gets new blocks: gates exactly zero, so every
    /// plan equals the plain network's, and randomly initialised projections. Only a file
    /// with no injection variable at all qualifies: one with some of them must have all, and
    /// every other variable must be present with its shape either way.
    ZeroGates,
}

/// A safetensors file that supplies freshly initialised Adaptive Injection variables it does
/// not hold (see [`MissingInjection::ZeroGates`]); every other lookup goes to the file.
struct WithFreshInjection {
    file: BufferedSafetensors,
    /// Names of the variables initialised here, in lookup order.
    initialised: Arc<Mutex<Vec<String>>>,
}

impl SimpleBackend for WithFreshInjection {
    fn get(&self, s: Shape, name: &str, h: Init, dtype: DType, dev: &Device) -> candle_core::Result<Tensor> {
        if is_injection_variable(name) && !self.file.contains_tensor(name) {
            // The gate's hint is `Const(0)`: exact zeros, whatever the projections hold.
            let fresh = h.var(s, dtype, dev)?.as_detached_tensor();
            if let Ok(mut names) = self.initialised.lock() {
                names.push(name.to_string());
            }
            return Ok(fresh);
        }
        SimpleBackend::get(&self.file, s, name, h, dtype, dev)
    }

    fn get_unchecked(&self, name: &str, dtype: DType, dev: &Device) -> candle_core::Result<Tensor> {
        self.file.get_unchecked(name, dtype, dev)
    }

    fn contains_tensor(&self, name: &str) -> bool {
        self.file.contains_tensor(name)
    }
}

/// GameFormer ready for batch-1 inference on the CPU.
#[derive(Debug, Clone)]
pub struct PlanningNetwork {
    model: GameFormer,
    device: Device,
    source: WeightSource,
    /// How many Adaptive Injection variables were initialised at load time rather than read.
    initialised_injection: usize,
    /// max |tanh(gate)| over the Adaptive Injection Blocks (0 without any): whether an
    /// injected feature changes anything.
    max_gate: f32,
}

/// max |tanh(gate)| over `model`'s Adaptive Injection Blocks (0 without any).
fn largest_gate(model: &GameFormer) -> candle_core::Result<f32> {
    let mut largest = 0f32;
    for block in model.injections() {
        largest = largest.max(block.gate().tanh()?.abs()?.max_all()?.to_scalar::<f32>()?);
    }
    Ok(largest)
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
        Self::load_with_options(weights, cfg, MissingInjection::Error)
    }

    /// Loads `weights` with the configuration found next to it, but with Adaptive Injection
    /// Blocks whatever that configuration says: a GameFormer-only checkpoint gets zero-gated
    /// blocks ([`MissingInjection::ZeroGates`]), one trained with injection keeps its own.
    pub fn load_with_injection(weights: &Path) -> Result<Self, NetworkError> {
        let cfg = GameFormerConfig { injection: true, ..find_config(weights)? };
        Self::load_with_options(weights, &cfg, MissingInjection::ZeroGates)
    }

    /// Loads `weights` (safetensors) for `cfg`; `missing` says whether absent injection
    /// variables are an error or start as zero-gated blocks. Any other absent or mis-shaped
    /// variable is [`NetworkError::Mismatch`].
    pub fn load_with_options(
        weights: &Path,
        cfg: &GameFormerConfig,
        missing: MissingInjection,
    ) -> Result<Self, NetworkError> {
        cfg.validate().map_err(NetworkError::Config)?;
        let bytes =
            std::fs::read(weights).map_err(|source| NetworkError::Io { path: weights.to_path_buf(), source })?;
        let device = Device::Cpu;
        // Parsing the header and the tensor table happens here; a truncated or garbled file
        // fails before any variable is looked up.
        let file = BufferedSafetensors::new(bytes)
            .map_err(|source| NetworkError::Corrupted { path: weights.to_path_buf(), source })?;
        let has_injection = file.tensors().iter().any(|(name, _)| is_injection_variable(name));
        let initialised = Arc::new(Mutex::new(Vec::new()));
        let backend: Box<dyn SimpleBackend> = if missing == MissingInjection::ZeroGates && !has_injection {
            Box::new(WithFreshInjection { file, initialised: Arc::clone(&initialised) })
        } else {
            Box::new(file)
        };
        let vb = VarBuilder::from_backend(backend, DType::F32, device.clone());
        let model = GameFormer::load(vb, cfg)
            .map_err(|source| NetworkError::Mismatch { path: weights.to_path_buf(), source })?;
        let initialised_injection = initialised.lock().map_or(0, |names| names.len());
        tracing::info!(
            path = %weights.display(),
            d_model = cfg.d_model,
            injection = cfg.injection,
            initialised_injection,
            "GameFormer weights loaded"
        );
        if initialised_injection > 0 {
            tracing::info!(
                blocks = model.injections().len(),
                "checkpoint without injection: Adaptive Injection Blocks added with zero gates (plans equal GameFormer's)"
            );
        }
        let max_gate =
            largest_gate(&model).map_err(|source| NetworkError::Mismatch { path: weights.to_path_buf(), source })?;
        if !max_gate.is_finite() {
            return Err(NetworkError::Mismatch {
                path: weights.to_path_buf(),
                source: candle_core::Error::Msg("an injection gate is not finite".into()),
            });
        }
        Ok(Self { model, device, source: WeightSource::File(weights.to_path_buf()), initialised_injection, max_gate })
    }

    /// Randomly initialised weights: for pipeline checks only, the plans mean nothing.
    pub fn fresh(cfg: &GameFormerConfig) -> Result<Self, NetworkError> {
        cfg.validate().map_err(NetworkError::Config)?;
        let device = Device::Cpu;
        let vm = VarMap::new();
        GameFormer::load(VarBuilder::from_varmap(&vm, DType::F32, &device), cfg).map_err(NetworkError::Build)?;
        // The initialised values as plain tensors, as a checkpoint would give them: trainable
        // variables would send the forward through the tensor-op paths that keep gradients,
        // not the inference kernels, and misstate the cost of a loaded network.
        let mut plain = untracked_tensors(&vm).map_err(NetworkError::Build)?;
        // Training starts the gates at zero; a network for pipeline checks opens them, so that
        // an injected feature takes the same path, and costs the same, as in a trained one.
        for (name, t) in plain.iter_mut() {
            if is_injection_variable(name) && name.ends_with(".gate") {
                *t = t.ones_like().and_then(|ones| ones * FRESH_GATE).map_err(NetworkError::Build)?;
            }
        }
        let model =
            GameFormer::load(VarBuilder::from_tensors(plain, DType::F32, &device), cfg).map_err(NetworkError::Build)?;
        let max_gate = largest_gate(&model).map_err(NetworkError::Build)?;
        tracing::warn!("GameFormer with freshly initialised weights: its plans are meaningless");
        Ok(Self { model, device, source: WeightSource::Fresh, initialised_injection: 0, max_gate })
    }

    /// The GameFormer configuration the network was built for.
    pub fn config(&self) -> &GameFormerConfig {
        self.model.config()
    }

    /// Where the weights came from (a file, or random initialisation).
    pub fn source(&self) -> &WeightSource {
        &self.source
    }

    /// Whether the network has Adaptive Injection Blocks, i.e. whether a feature can be
    /// injected at all.
    pub fn has_injection(&self) -> bool {
        self.model.config().injection
    }

    /// max |tanh(gate)| over the Adaptive Injection Blocks: 0 without blocks or with every gate
    /// zero (a GameFormer-only checkpoint with added blocks), when an injected feature changes
    /// nothing.
    pub fn max_gate(&self) -> f32 {
        self.max_gate
    }

    /// Injection variables initialised at load time (zero gates) rather than read from the
    /// checkpoint; 0 for a checkpoint trained with injection or one without any.
    pub fn initialised_injection(&self) -> usize {
        self.initialised_injection
    }

    /// Plans one frame. `feature`: an instruction feature of `feature_dim` values (one token),
    /// or `None` to plan without injection. A network without injection blocks checks the
    /// feature but cannot use it (`used_feature` is false). The frame is taken as it is
    /// (validate frames that come from another process first).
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
        // Masked map and route tokens are left out (same outputs as `forward_t`, test
        // `unmasked_inference_equals_the_full_forward`): the cost follows the scene's content.
        let enc = self.model.encode_unmasked(&inputs, feature.as_ref()).map_err(NetworkError::Forward)?;
        let encode_done = Instant::now();
        let out = self.model.decode_unmasked(&enc, &inputs, feature.as_ref()).map_err(NetworkError::Forward)?;
        let (plan, neighbors) = read_outputs(&out, frame, cfg).map_err(NetworkError::Forward)?;
        let done = Instant::now();
        if plan.iter().flatten().any(|v| !v.is_finite()) {
            return Err(NetworkError::PlanNotFinite);
        }
        Ok(NetworkPlan {
            plan,
            neighbors,
            used_feature: feature.is_some() && cfg.injection && self.max_gate > 0.0,
            timing: NetworkTiming {
                inputs_us: to_us(inputs_done - started),
                forward_us: to_us(done - inputs_done),
                encode_us: to_us(encode_done - inputs_done),
                decode_us: to_us(done - encode_done),
            },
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
    // Static-object rows (frames flagged so) stay where they are: their occupancy is their
    // current box over the whole horizon, whether the network predicted the row or not.
    if frame.flags & scene_flags::STATIC_OBJECT_ROWS != 0 {
        let rows = &frame.neighbor_agents_past;
        neighbors.retain(|n| !neighbor::is_static_row(&rows[n.row][now]));
        for (row, past) in rows.iter().enumerate().take(frame.neighbor_count as usize) {
            let state = &past[now];
            if neighbor::is_static_row(state) {
                neighbors.push(PredictedNeighbor {
                    row,
                    length: state[neighbor::LENGTH],
                    width: state[neighbor::WIDTH],
                    heading: state[neighbor::HEADING],
                    positions: vec![[state[neighbor::X], state[neighbor::Y]]; cfg.future_steps],
                });
            }
        }
    }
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
        "cpu_small" | "cpu-small" => Some(GameFormerConfig::cpu_small()),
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
        // Saved straight after initialisation: every gate is zero, so the injected term is
        // zero and the feature does not count as used.
        assert_eq!(a.max_gate(), 0.0);
        assert!(!pa.used_feature);
        assert_eq!(pa.plan, a.plan(&f, None).unwrap().plan);
        assert_eq!(pa.neighbors.len(), 1);
        assert_eq!(pa.neighbors[0].positions.len(), PLAN_POSES);
        assert_eq!(pa.neighbors[0].width, 2.0);
        assert!(matches!(a.plan(&f, Some(&[0.0; 3])), Err(NetworkError::FeatureWidth { got: 3, expected: 12 })));
    }

    #[test]
    fn static_object_rows_are_stationary_occupancy_predicted_or_not() {
        let dir = tempfile::tempdir().unwrap();
        let cfg = GameFormerConfig { static_object_rows: 4, ..GameFormerConfig::tiny() };
        let net = PlanningNetwork::load_with_config(&save_tiny(dir.path(), &cfg), &cfg).unwrap();
        // Row 0 a vehicle, rows 1..=3 cones: tiny predicts 2 neighbours, so row 1 is predicted
        // and rows 2 and 3 are not.
        let mut f = frame_with_neighbor();
        f.flags |= scene_flags::STATIC_OBJECT_ROWS;
        f.neighbor_count = 4;
        for r in 1..4 {
            for row in f.neighbor_agents_past[r].iter_mut() {
                row[neighbor::X] = 20.0 + r as f32;
                row[neighbor::Y] = 0.5;
                row[neighbor::LENGTH] = 0.5;
                row[neighbor::WIDTH] = 0.5;
            }
        }
        f.validate().unwrap();
        let plan = net.plan(&f, None).unwrap();
        let rows: Vec<usize> = plan.neighbors.iter().map(|n| n.row).collect();
        assert_eq!(rows, [0, 1, 2, 3]);
        for n in &plan.neighbors[1..] {
            assert_eq!(n.positions.len(), PLAN_POSES);
            assert!(n.positions.iter().all(|p| *p == [20.0 + n.row as f32, 0.5]), "row {}", n.row);
        }
        // The vehicle keeps its network prediction.
        assert!(plan.neighbors[0].positions.iter().any(|p| *p != [12.0, 0.0]));
        // Unflagged, the same rows are not static objects: only the predicted rows come back.
        let mut unflagged = f.clone();
        unflagged.flags &= !scene_flags::STATIC_OBJECT_ROWS;
        assert_eq!(net.plan(&unflagged, None).unwrap().neighbors.len(), 2);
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

    fn plan_bits(p: &NetworkPlan) -> Vec<u32> {
        p.plan.iter().flatten().map(|v| v.to_bits()).collect()
    }

    #[test]
    fn gameformer_only_checkpoint_gets_zero_gated_injection_and_plans_bit_identically() {
        let dir = tempfile::tempdir().unwrap();
        let plain_cfg = GameFormerConfig { injection: false, ..GameFormerConfig::tiny() };
        let path = save_tiny(dir.path(), &plain_cfg);
        std::fs::write(dir.path().join("gameformer.json"), serde_json::to_string(&plain_cfg).unwrap()).unwrap();

        let plain = PlanningNetwork::load(&path).unwrap();
        assert!(!plain.has_injection());
        // Strict loading of the same file into an injection network fails: nothing silent.
        let injected_cfg = GameFormerConfig { injection: true, ..plain_cfg.clone() };
        let e = PlanningNetwork::load_with_config(&path, &injected_cfg).unwrap_err();
        assert!(matches!(e, NetworkError::Mismatch { .. }), "{e}");

        let injected = PlanningNetwork::load_with_injection(&path).unwrap();
        assert!(injected.has_injection());
        assert_eq!(injected.config(), &injected_cfg);
        // 2 blocks per decoder level + level 0 + the planner's, each wq/wk/wv (weight, bias) + gate.
        let blocks = 2 * plain_cfg.decoder_levels + 2;
        assert_eq!(injected.initialised_injection(), blocks * 7);
        assert!(
            injected
                .model
                .injections()
                .iter()
                .all(|b| { b.gate().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap() == 0.0 })
        );

        let f = frame_with_neighbor();
        let feature: Vec<f32> = (0..plain_cfg.feature_dim).map(|i| 0.25 + i as f32 * 0.5).collect();
        let reference = plain.plan(&f, None).unwrap();
        let ignored = plain.plan(&f, Some(&feature)).unwrap();
        assert!(!ignored.used_feature, "a network without injection cannot use a feature");
        let with_feature = injected.plan(&f, Some(&feature)).unwrap();
        assert!(!with_feature.used_feature, "zero gates inject a zero term: not a use of the feature");
        assert_eq!(injected.max_gate(), 0.0);
        assert_eq!(plan_bits(&with_feature), plan_bits(&reference));
        assert_eq!(plan_bits(&ignored), plan_bits(&reference));
        assert_eq!(with_feature.neighbors, reference.neighbors);

        // A checkpoint trained with injection keeps its own blocks.
        let trained_dir = tempfile::tempdir().unwrap();
        let trained = save_tiny(trained_dir.path(), &injected_cfg);
        std::fs::write(trained_dir.path().join("gameformer.json"), serde_json::to_string(&injected_cfg).unwrap())
            .unwrap();
        assert_eq!(PlanningNetwork::load_with_injection(&trained).unwrap().initialised_injection(), 0);
    }

    #[test]
    fn zero_gate_loading_still_refuses_other_missing_or_misshaped_variables() {
        let dir = tempfile::tempdir().unwrap();
        let plain_cfg = GameFormerConfig { injection: false, ..GameFormerConfig::tiny() };
        let injected_cfg = GameFormerConfig { injection: true, ..plain_cfg.clone() };
        let path = save_tiny(dir.path(), &plain_cfg);
        let tensors = candle_core::safetensors::load(&path, &Device::Cpu).unwrap();
        let load = |tensors: &std::collections::HashMap<String, Tensor>, name: &str| {
            let file = dir.path().join(name);
            candle_core::safetensors::save(tensors, &file).unwrap();
            PlanningNetwork::load_with_options(&file, &injected_cfg, MissingInjection::ZeroGates)
        };
        assert!(load(&tensors, "complete.safetensors").is_ok());

        // A non-injection variable missing.
        let victim = tensors.keys().find(|k| k.starts_with("planner.")).unwrap().clone();
        let mut missing = tensors.clone();
        missing.remove(&victim);
        let e = load(&missing, "missing.safetensors").unwrap_err();
        assert!(matches!(e, NetworkError::Mismatch { .. }), "{e}");

        // One with the wrong shape.
        let mut misshaped = tensors.clone();
        misshaped.insert(victim.clone(), Tensor::zeros(7, DType::F32, &Device::Cpu).unwrap());
        let e = load(&misshaped, "misshaped.safetensors").unwrap_err();
        assert!(matches!(e, NetworkError::Mismatch { .. }), "{e}");

        // Some injection variables but not all: not a GameFormer-only checkpoint, so not filled in.
        let full = save_tiny(dir.path(), &injected_cfg);
        let mut partial = candle_core::safetensors::load(&full, &Device::Cpu).unwrap();
        let gate = partial.keys().find(|k| k.ends_with("injection.gate")).unwrap().clone();
        partial.remove(&gate);
        let e = load(&partial, "partial.safetensors").unwrap_err();
        assert!(matches!(e, NetworkError::Mismatch { .. }), "{e}");
        assert!(e.to_string().contains("partial.safetensors"), "{e}");
    }

    #[test]
    fn an_open_gate_makes_the_feature_count_and_change_the_plan() {
        let net = PlanningNetwork::fresh(&GameFormerConfig::tiny()).unwrap();
        assert!((f64::from(net.max_gate()) - FRESH_GATE.tanh()).abs() < 1e-6);
        let f = frame_with_neighbor();
        let feature: Vec<f32> = (0..net.config().feature_dim).map(|i| 0.25 + i as f32 * 0.5).collect();
        let blind = net.plan(&f, None).unwrap();
        let injected = net.plan(&f, Some(&feature)).unwrap();
        assert!(injected.used_feature && !blind.used_feature);
        assert_ne!(plan_bits(&injected), plan_bits(&blind));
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
