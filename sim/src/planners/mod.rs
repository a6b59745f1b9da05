//! Baseline planners: log replay, IDM, PDM-Closed.
//!
//! - [`log_replay::LogReplayPlanner`]: the expert's logged future (nuPlan `LogFuturePlanner`).
//! - [`idm::IdmPlanner`]: route centerline + IDM speed control (nuPlan `IDMPlanner`).
//! - [`frame_idm::FrameIdmPlanner`]: IDM along a `SceneFrame`'s reference path (sees only the frame).
//! - [`route`]: the lane path along the mission route shared by the rule-based planners.
//! - [`pdm_closed::PdmClosedPlanner`]: PDM-Closed (tuplan_garage), with a reusable scorer.
//! - [`instructed_pdm::InstructedPdmClosed`]: PDM-Closed that obeys operator commands (the
//!   compliance benchmark's rule anchor).

pub mod frame_idm;
pub mod idm;
pub mod instructed_pdm;
pub mod log_replay;
pub mod pdm_closed;
pub mod route;

pub use frame_idm::{FrameIdmAdapter, FrameIdmPlanner};
pub use idm::{IdmPlanner, IdmPlannerParams};
pub use log_replay::LogReplayPlanner;
pub use pdm_closed::PdmClosedPlanner;
