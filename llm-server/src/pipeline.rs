//! The real engine: [`FeaturePipeline`] behind [`FeatureEngine`], and its loading.

use crate::engine::{EngineError, EngineOutput, FeatureEngine, Stages};
use asyncdriver_model::multimodal::{FeatureConfig, FeatureError, FeaturePipeline};
use asyncdriver_protocol::SceneFrame;
use std::path::Path;

/// Where the adapter weights come from.
#[derive(Debug, Clone, PartialEq)]
pub enum AdapterSource<'a> {
    /// A safetensors checkpoint of the map encoder, adapters and heads, used with the LLM's
    /// weights unchanged.
    Checkpoint(&'a Path),
    /// A stage-A checkpoint: the adapters and the LoRA factors merged into the LLM's weights.
    Aligned {
        /// Safetensors checkpoint of the map encoder, adapters and heads.
        adapters: &'a Path,
        /// Safetensors file of the LLM's LoRA factors.
        lora: &'a Path,
    },
    /// Freshly initialised from this seed (explicit; the feature carries no learned meaning).
    Fresh {
        /// Seed of the initialisation.
        seed: u64,
    },
}

/// The loaded pipeline as the daemon's engine.
pub struct PipelineEngine {
    pipeline: FeaturePipeline,
    name: String,
}

impl PipelineEngine {
    /// Loads the LLM and the adapters; a missing, truncated or foreign file is an error.
    pub fn load(config: FeatureConfig, model: &Path, adapters: AdapterSource<'_>) -> Result<Self, FeatureError> {
        let pipeline = match adapters {
            AdapterSource::Checkpoint(path) => FeaturePipeline::load(config, model, path)?,
            AdapterSource::Aligned { adapters, lora } => FeaturePipeline::load_aligned(config, model, adapters, lora)?,
            AdapterSource::Fresh { seed } => FeaturePipeline::with_fresh_adapters(config, model, seed)?,
        };
        let name = pipeline.fingerprint().name.clone();
        Ok(Self { pipeline, name })
    }

    /// The loaded feature pipeline.
    pub fn pipeline(&self) -> &FeaturePipeline {
        &self.pipeline
    }
}

impl FeatureEngine for PipelineEngine {
    fn compute(&mut self, frame: &SceneFrame, instruction: &str) -> Result<EngineOutput, EngineError> {
        match self.pipeline.compute(frame, instruction) {
            Ok(out) => Ok(EngineOutput {
                feature: out.feature,
                alignment: Some(out.alignment),
                stages: Stages {
                    tokenize: out.timings.tokenize,
                    scene_encode: out.timings.scene_encode,
                    prefill: out.timings.prefill,
                    adapters: out.timings.adapters,
                },
            }),
            Err(e) => Err(classify(e)),
        }
    }

    fn fingerprint(&self) -> u64 {
        self.pipeline.fingerprint().hash
    }

    fn name(&self) -> &str {
        &self.name
    }
}

/// Maps the pipeline's errors to what the daemon does about them.
fn classify(e: FeatureError) -> EngineError {
    match e {
        FeatureError::InvalidScene(_) => EngineError::Scene(e.to_string()),
        FeatureError::InstructionTooLong { .. } | FeatureError::ControlTokenInInstruction { .. } => {
            EngineError::Instruction(e.to_string())
        }
        other => EngineError::Compute(other.to_string()),
    }
}
