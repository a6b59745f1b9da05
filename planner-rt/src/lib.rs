//! AsyncDriver's real-time planner, as a library: `SceneFrame` in, `PlannedTrajectory` out.
//!
//! - [`network`]: [`PlanningNetwork`], GameFormer (with Adaptive Injection) from safetensors.
//! - [`path`]: the scene's reference path in arc-length coordinates.
//! - [`path_choice`]: which lane the plan follows, the route or the map lanes the network's
//!   plan goes along (a turn, a lane change, a way around a closed lane).
//! - [`postprocess`]: path projection and the speed-profile QP ([`PostProcessor`]).
//! - [`validator`]: [`TrajectoryValidator`], kinematic and continuity checks with fallbacks.
//! - [`pipeline`]: [`FramePlanner`], the three in a row for one frame (the daemon's tick and
//!   the in-process evaluation's), and [`PlannerConfig`].
//!
//! The crate sees only protocol messages and links neither the simulator nor its file formats,
//! so that the daemon runs it unchanged on frames read from the transport; the simulator's
//! adapter lives in `asyncdriver-eval`.

#![warn(missing_docs)]

pub mod error;
pub mod network;
pub mod path;
pub mod path_choice;
pub mod pipeline;
pub mod postprocess;
pub mod stop_guard;
pub mod validator;

pub use error::NetworkError;
pub use network::{NetworkPlan, PlanningNetwork, PredictedNeighbor};
pub use pipeline::{FramePlanner, PlannerConfig, PlannerCounters, PlannerTick};
pub use postprocess::{PostProcessConfig, PostProcessMode, PostProcessor};
pub use validator::{FailureAction, TrajectoryValidator, ValidatorConfig, Verdict};
