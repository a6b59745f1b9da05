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
    /// Creating the iceoryx2 node, opening a service or building an operator command failed.
    #[error("bridge setup: {0}")]
    Setup(String),
    /// A publish/subscribe or queue operation of the protocol transport failed.
    #[error(transparent)]
    Transport(#[from] TransportError),
    /// Reading a sample from a subscriber failed.
    #[error("receiving a sample: {0}")]
    Receive(String),
    /// No planner process connected in time ([`RemotePlanner::wait_for_planner`]).
    #[error("no planner connected on service prefix {prefix:?} within {waited_s:.1} s")]
    NoPlanner {
        /// Service prefix waited on.
        prefix: String,
        /// How long it waited (s).
        waited_s: f64,
    },
    /// A SIGINT/SIGTERM arrived.
    #[error("terminated by SIGINT/SIGTERM")]
    Terminated,
}
