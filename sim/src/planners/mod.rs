//! Baseline planners: log replay, IDM, PDM-Closed.
//!
//! - [`log_replay::LogReplayPlanner`]: the expert's logged future (nuPlan `LogFuturePlanner`).
//! - [`idm::IdmPlanner`]: route centerline + IDM speed control (nuPlan `IDMPlanner`).
//! - [`route`]: the lane path along the mission route shared by the rule-based planners.
//! - [`pdm_closed::PdmClosedPlanner`]: PDM-Closed (tuplan_garage), with a reusable scorer.

pub mod idm;
pub mod log_replay;
pub mod pdm_closed;
pub mod route;

pub use idm::{IdmPlanner, IdmPlannerParams};
pub use log_replay::LogReplayPlanner;
pub use pdm_closed::PdmClosedPlanner;
