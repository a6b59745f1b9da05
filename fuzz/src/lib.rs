//! Mutation fuzzing of every reader of outside input: protocol records, operator commands on
//! the ctl and in the LLM daemon, GGUF and safetensors model files, scenario files, and the
//! real-data importers.
//!
//! Each [`Target`] starts from valid seeds and feeds mutants to the reader under
//! `catch_unwind`, counting what it accepts, what it refuses, what panics and what takes too
//! long. The stable toolchain has no sanitizer coverage, so the mutation is blind (AFL's havoc
//! stage without the feedback); the seeds being valid keeps the mutants close to the paths
//! where checks matter. `asyncdriver-fuzz` runs long campaigns; the crate's tests run a short
//! smoke pass of every target.

pub mod mutate;
pub mod run;
pub mod targets;

pub use run::{FuzzConfig, FuzzReport, Scratch, SeedSource, Target, Verdict, fuzz};
