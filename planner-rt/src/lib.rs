//! AsyncDriver's real-time planner, as a library: `SceneFrame` in, `PlannedTrajectory` out.
//!
//! - [`network`]: [`PlanningNetwork`], GameFormer (with Adaptive Injection) from safetensors.
//! - [`path`]: the scene's reference path in arc-length coordinates.
//! - [`postprocess`]: path projection and the speed-profile QP ([`PostProcessor`]).
//! - [`validator`]: [`TrajectoryValidator`], kinematic and continuity checks with fallbacks.
//! - [`pipeline`]: [`FramePlanner`], the three in a row for one frame, and [`PlannerConfig`].
//! - [`sim_adapter`]: [`GameFormerPlanner`], the pipeline as a simulator `Planner`.
//!
//! The core (everything but [`sim_adapter`]) sees only protocol messages, so that the daemon
//! runs it unchanged on frames read from the transport.

pub mod error;
pub mod network;
pub mod path;
pub mod pipeline;
pub mod postprocess;
pub mod sim_adapter;
pub mod stop_guard;
pub mod validator;

pub use error::NetworkError;
pub use network::{NetworkPlan, PlanningNetwork, PredictedNeighbor};
pub use pipeline::{FramePlanner, PlannerConfig, PlannerCounters};
pub use postprocess::{PostProcessConfig, PostProcessMode, PostProcessor};
pub use sim_adapter::GameFormerPlanner;
pub use validator::{FailureAction, TrajectoryValidator, ValidatorConfig, Verdict};
