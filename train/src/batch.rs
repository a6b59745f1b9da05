//! Samples → network inputs and loss targets.

use crate::dataset::{FUTURE_STEPS, PREDICTED_NEIGHBORS, Sample};
use asyncdriver_model::gameformer::{SceneInputs, Targets};
use candle_core::{Device, Result, Tensor};

/// One batch on a device.
#[derive(Debug, Clone)]
pub struct Batch {
    /// Network inputs stacked from the samples' scene frames (ego frame of each sample).
    pub inputs: SceneInputs,
    /// Ego future `(B, 80, 3)`, neighbour futures `(B, 10, 80, 3)` and, when some ego step lies
    /// beyond the log, the ego validity mask `(B, 80)`.
    pub targets: Targets,
}

impl Batch {
    /// Stacks samples in order: inputs from their frames, ego future `(B, 80, 3)` (zero beyond
    /// the log, with its validity when some step is), neighbour futures `(B, 10, 80, 3)` with
    /// missing rows and steps zero.
    pub fn from_samples(samples: &[Sample], device: &Device) -> Result<Self> {
        let b = samples.len();
        let frames: Vec<&asyncdriver_protocol::SceneFrame> = samples.iter().map(|s| s.frame.as_ref()).collect();
        let inputs = SceneInputs::from_frames(&frames, device)?;
        let mut ego: Vec<f32> = Vec::with_capacity(b * FUTURE_STEPS * 3);
        let mut neighbors: Vec<f32> = Vec::with_capacity(b * PREDICTED_NEIGHBORS * FUTURE_STEPS * 3);
        let mut valid: Vec<f32> = Vec::with_capacity(b * FUTURE_STEPS);
        for s in samples {
            if s.ego_future.len() != FUTURE_STEPS || s.ego_future_valid.len() != FUTURE_STEPS {
                candle_core::bail!("sample {}@{}: ego future has {} steps", s.scenario, s.log_step, s.ego_future.len());
            }
            // Steps beyond the log are zero, as the loss's masking expects.
            for (p, &ok) in s.ego_future.iter().zip(&s.ego_future_valid) {
                ego.extend(if ok { *p } else { [0.0; 3] });
            }
            valid.extend(s.ego_future_valid.iter().map(|&ok| if ok { 1.0 } else { 0.0 }));
            neighbors.extend(s.neighbors_future_padded());
        }
        // A batch of full futures keeps the unmasked loss of the reference.
        let ego_future_valid = if valid.iter().all(|&v| v == 1.0) {
            None
        } else {
            Some(Tensor::from_vec(valid, (b, FUTURE_STEPS), device)?)
        };
        Ok(Self {
            inputs,
            targets: Targets {
                ego_future: Tensor::from_vec(ego, (b, FUTURE_STEPS, 3), device)?,
                neighbors_future: Tensor::from_vec(neighbors, (b, PREDICTED_NEIGHBORS, FUTURE_STEPS, 3), device)?,
                ego_future_valid,
            },
        })
    }
}
