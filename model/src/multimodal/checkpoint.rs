//! [`AdapterWeights`]: the trainable LLM-side weights outside the LLM, in one safetensors file.
//!
//! | prefix | module |
//! |---|---|
//! | `map_encoder.` | GameFormer scene encoder ([`crate::gameformer::encoder::Encoder`]) |
//! | `map_adapter.` | [`super::scene_tokens::MapAdapter`] |
//! | `feature_adapter.` | [`super::adapters::FeatureAdapter`] |
//! | `heads.` | [`crate::multimodal::AlignmentHeads`] |
//!
//! Loading is strict: every expected tensor must be present with its exact shape and nothing
//! else may be in the file, so a checkpoint made for another LLM width or encoder depth is a
//! clear error instead of a half-loaded network.

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};

use super::adapters::Readout;
use super::error::{FeatureError, Result};
use super::fingerprint::{Fnv64, stem};
use super::init::SeededInit;
use super::scene_tokens::SceneTokenizer;
use crate::gameformer::GameFormerConfig;

/// Where the adapter weights came from.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum AdapterOrigin {
    /// Loaded from this safetensors file ([`AdapterWeights::load`]).
    Checkpoint(PathBuf),
    /// Freshly initialised from this seed (untrained: the feature carries no learned meaning).
    Fresh {
        /// The seed given to [`AdapterWeights::fresh`].
        seed: u64,
    },
}

/// The adapter weights as trainable variables.
#[derive(Clone)]
pub struct AdapterWeights {
    vars: VarMap,
    origin: AdapterOrigin,
    /// FNV-1a of the checkpoint bytes, or of the seed for fresh weights.
    content_hash: u64,
}

impl std::fmt::Debug for AdapterWeights {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("AdapterWeights")
            .field("tensors", &self.vars.all_vars().len())
            .field("origin", &self.origin)
            .field("content_hash", &format_args!("{:016x}", self.content_hash))
            .finish()
    }
}

impl AdapterWeights {
    /// Fresh, reproducible weights (PyTorch-style initialisation) for an LLM of width `llm_dim`.
    pub fn fresh(seed: u64, encoder: &GameFormerConfig, llm_dim: usize, device: &Device) -> Result<Self> {
        let vars = VarMap::new();
        let backend = SeededInit { seed, vars: vars.clone() };
        let vb = VarBuilder::from_backend(Box::new(backend), DType::F32, device.clone());
        SceneTokenizer::load(vb.clone(), encoder, llm_dim, 0)?;
        Readout::load(vb, llm_dim)?;
        let mut hash = Fnv64::new();
        hash.write(b"fresh");
        hash.write(&seed.to_le_bytes());
        Ok(Self { vars, origin: AdapterOrigin::Fresh { seed }, content_hash: hash.finish() })
    }

    /// Names and shapes the modules expect, sorted by name.
    pub fn expected_shapes(encoder: &GameFormerConfig, llm_dim: usize) -> Result<BTreeMap<String, Vec<usize>>> {
        let fresh = Self::fresh(0, encoder, llm_dim, &Device::Cpu)?;
        Ok(fresh.shapes())
    }

    /// Loads and checks a checkpoint written by [`Self::save`] (or by training code using the
    /// same prefixes).
    pub fn load(path: &Path, encoder: &GameFormerConfig, llm_dim: usize, device: &Device) -> Result<Self> {
        let bytes = std::fs::read(path).map_err(|source| FeatureError::CheckpointOpen { path: path.into(), source })?;
        let tensors = candle_core::safetensors::load_buffer(&bytes, device)
            .map_err(|e| FeatureError::InvalidCheckpoint { path: path.into(), reason: e.to_string() })?;
        let expected = Self::expected_shapes(encoder, llm_dim)?;
        let sorted: BTreeMap<&String, &Tensor> = tensors.iter().collect();
        if let Some(name) = sorted.keys().find(|n| !expected.contains_key(n.as_str())) {
            return Err(FeatureError::UnexpectedTensor { path: path.into(), name: (*name).clone() });
        }
        for (name, shape) in &expected {
            let t = tensors
                .get(name)
                .ok_or_else(|| FeatureError::MissingTensor { path: path.into(), name: name.clone() })?;
            if t.dims() != shape.as_slice() {
                return Err(FeatureError::TensorShape {
                    path: path.into(),
                    name: name.clone(),
                    found: t.dims().to_vec(),
                    expected: shape.clone(),
                });
            }
        }
        let vars = VarMap::new();
        {
            let mut data = vars.data().lock().map_err(|_| poisoned())?;
            for (name, t) in tensors {
                data.insert(name, candle_core::Var::from_tensor(&t.to_dtype(DType::F32)?)?);
            }
        }
        let mut hash = Fnv64::new();
        hash.write(&bytes);
        Ok(Self { vars, origin: AdapterOrigin::Checkpoint(path.into()), content_hash: hash.finish() })
    }

    /// Writes every variable to a safetensors file.
    pub fn save(&self, path: &Path) -> Result<()> {
        self.vars.save(path).map_err(|e| FeatureError::Save { path: path.into(), reason: e.to_string() })
    }

    /// The trainable variables (for an optimizer).
    pub fn vars(&self) -> &VarMap {
        &self.vars
    }

    /// Checkpoint path or seed the weights came from.
    pub fn origin(&self) -> &AdapterOrigin {
        &self.origin
    }

    /// FNV-1a 64 of the checkpoint file's bytes (or of `"fresh"` and the seed for fresh
    /// weights), as read at load: it does not follow later training updates. Part of the
    /// [`super::ModelFingerprint`] hash.
    pub fn content_hash(&self) -> u64 {
        self.content_hash
    }

    /// Short name: the checkpoint's file stem, or `fresh-SEED`.
    pub fn short_name(&self) -> String {
        match &self.origin {
            AdapterOrigin::Checkpoint(p) => stem(p),
            AdapterOrigin::Fresh { seed } => format!("fresh-{seed}"),
        }
    }

    /// Name → shape of every variable, sorted.
    pub fn shapes(&self) -> BTreeMap<String, Vec<usize>> {
        self.vars
            .data()
            .lock()
            .map(|d| d.iter().map(|(k, v)| (k.clone(), v.dims().to_vec())).collect())
            .unwrap_or_default()
    }

    /// Inference modules over detached views of the variables: they share the storage (an
    /// optimizer step is visible to them) but build no autograd graph, so the fused kernels run.
    pub fn modules(
        &self,
        encoder: &GameFormerConfig,
        llm_dim: usize,
        map_tokens: usize,
        device: &Device,
    ) -> Result<(SceneTokenizer, Readout)> {
        let detached: HashMap<String, Tensor> = self
            .vars
            .data()
            .lock()
            .map_err(|_| poisoned())?
            .iter()
            .map(|(k, v)| (k.clone(), v.as_tensor().detach()))
            .collect();
        let vb = VarBuilder::from_tensors(detached, DType::F32, device);
        Ok((SceneTokenizer::load(vb.clone(), encoder, llm_dim, map_tokens)?, Readout::load(vb, llm_dim)?))
    }
}

fn poisoned() -> FeatureError {
    FeatureError::Candle(candle_core::Error::Msg("adapter VarMap lock poisoned".into()))
}
