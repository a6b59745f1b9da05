//! The process bridge: the closed loop drives a planner in another process over iceoryx2.
//!
//! - [`convert`]: ego-frame plans ↔ global trajectories (one code path for every planner).
//! - [`remote`]: [`RemotePlanner`], the simulator side (a [`crate::planner::Planner`]), its
//!   lock-step and real-time modes and [`BridgeStats`].
//! - [`endpoint`]: [`PlannerEndpoint`], the planner process's side.
//!
//! Wire: `<prefix>/scene` carries [`asyncdriver_protocol::SceneFrame`]s (simulator → planner),
//! `<prefix>/trajectory` carries [`asyncdriver_protocol::PlannedTrajectory`]s back; both are
//! newest-value services (history 1, buffer 1, safe overflow). A planner answers a frame by
//! setting `scene_seq` to the frame's `seq`.

pub mod convert;
pub mod endpoint;
pub mod remote;

pub use convert::{plan_to_trajectory, trajectory_to_plan};
pub use endpoint::{EndpointStats, PlannerEndpoint};
pub use remote::{BridgeConfig, BridgeMode, BridgeStats, Exchange, LatencySummary, RemotePlanner};

use asyncdriver_protocol::transport::TransportError;

/// A bridge operation that failed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum BridgeError {
    #[error("bridge setup: {0}")]
    Setup(String),
    #[error(transparent)]
    Transport(#[from] TransportError),
    #[error("receiving a sample: {0}")]
    Receive(String),
    #[error("no planner connected on service prefix {prefix:?} within {waited_s:.1} s")]
    NoPlanner { prefix: String, waited_s: f64 },
    #[error("terminated by SIGINT/SIGTERM")]
    Terminated,
}
