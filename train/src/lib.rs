//! Imitation training of the GameFormer-only planner (AsyncDriver's GameFormer pretraining
//! stage, fact sheet §2.4 and §9) on scenarios from the simulator's generator.
//!
//! - [`dataset`]: samples cut from generated scenarios (the simulator's observation builder on
//!   the logged expert), compressed shards and their manifest; evaluation seeds are excluded.
//! - [`augment`]: ego-state perturbation of training samples (a drift into an offset and a
//!   target that returns to the expert).
//! - [`labels`]: the Alignment Assistance labels stored with each sample for the LLM side.
//! - [`batch`]: samples → [`asyncdriver_model::gameformer::SceneInputs`] and targets.
//! - [`init`]: a seeded variable initialiser, so that a run is reproducible from its seed.
//! - [`optim`]: AdamW with exportable moments, gradient-norm clipping, the step schedule.
//! - [`fit`]: the training loop, validation and resumable checkpoints.
//! - [`qa`]: Planning-QA pairs about simulator scenes, their scorer and the majority baseline.
//! - [`align`]: stage A of the LLM side, LoRA and map-side training on Planning-QA.
//! - [`inject`]: stage B, the planner fine-tuned with injection on cached LLM hidden states.
//! - [`qa_eval`]: Planning-QA accuracy of a model through the daemon's inference path.

#![warn(missing_docs)]

pub mod align;
pub mod augment;
pub mod batch;
pub mod dataset;
pub mod fit;
pub mod init;
pub mod inject;
pub mod labels;
pub mod optim;
pub mod qa;
pub mod qa_eval;
