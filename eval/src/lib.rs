//! The planner in the simulator's closed loop, in-process.
//!
//! The deployed planner (`asyncdriver-planner`) sees only protocol messages and links neither
//! the simulator nor its file formats; this crate is where the two meet:
//!
//! - [`sim_adapter`]: [`GameFormerPlanner`], the planner's [`FramePlanner`] as a simulator
//!   `Planner` (the simulator's observation builder makes each `SceneFrame`, as the process
//!   bridge does);
//! - `asyncdriver-planner-eval`: the planner on a split beside the baselines;
//! - `benches/tick.rs`: the tick's latency on closed-loop frames beside PDM-Closed.
//!
//! [`FramePlanner`]: asyncdriver_planner::FramePlanner

#![warn(missing_docs)]

pub mod sim_adapter;

pub use sim_adapter::{CounterSink, GameFormerPlanner};
