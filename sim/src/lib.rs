//! AsyncDriver-rs simulator and judge.
//!
//! A closed-loop driving simulator faithful to nuPlan's reactive setting: 10 Hz, 15 s scenarios,
//! an LQR + kinematic-bicycle ego, IDM agents, nuPlan's closed-loop metrics and score, a seeded
//! generator of the 14 nuPlan challenge scenario types, and the log-replay, IDM and PDM-Closed
//! baselines.
//!
//! Module map (data → simulation → judgement):
//! - [`geometry`], [`map`], [`state`], [`scenario`]: the world model and its file format.
//! - [`trajectory`], [`planner`]: what planners receive and return; [`command`]: operator
//!   commands of instructed scenarios.
//! - [`ego`]: LQR tracker and kinematic bicycle (nuPlan's two-stage controller).
//! - [`agents`]: reactive IDM agents and log replay of everything else.
//! - [`simulation`]: the closed loop, recording a [`history::SimulationHistory`].
//! - [`metrics`]: nuPlan's metrics, the scenario score and the fixture conformance runner.
//! - [`scenarios`]: procedural scenario generator, type classifiers, splits.
//! - [`planners`]: log replay, IDM, PDM-Closed.
//! - [`bridge`]: a planner in another process drives the ego over iceoryx2.
//! - [`report`], [`render`]: tables, JSON/CSV, shard merging, bird's-eye pictures.

#![warn(missing_docs)]

pub mod agents;
pub mod bridge;
pub mod command;
pub mod ego;
pub mod eval;
pub mod geometry;
pub mod history;
pub mod import;
pub mod instructions;
pub mod manoeuvre;
pub mod map;
pub mod metrics;
pub mod observation;
pub mod occlusion;
pub mod planner;
pub mod planners;
pub mod render;
pub mod report;
pub mod scenario;
pub mod scenarios;
pub mod simulation;
pub mod state;
pub mod trajectory;
