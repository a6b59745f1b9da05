//! `asyncdriver-llm`, the slow half of AsyncDriver: the newest [`SceneFrame`] and the routing
//! instructions go through the LLM feature pipeline, and the 256-d instruction feature is
//! published for the real-time planner, which never waits for it (paper §4.1, §4.3).
//!
//! - [`instructions`]: routing text from the scene's reference path, overridden or extended
//!   by operator commands (stop/resume, manoeuvres, free text, clear; TTLs).
//! - [`feasibility`]: whether a commanded lane or exit exists in the scene's lanes.
//! - [`schedule`]: when to compute (new scene after a minimum period, instruction change at
//!   once, the paper's fixed frame interval) and which scenes are skipped.
//! - [`engine`]: the [`engine::FeatureEngine`] trait the loop drives.
//! - [`daemon`]: the loop over iceoryx2, with SIGTERM handling and the systemd watchdog.
//! - [`stats`]: the `--stats-out` counters and percentiles.
//! - [`config`]: TOML configuration; [`pipeline`]: the real engine, `FeaturePipeline`.
//!
//! [`SceneFrame`]: asyncdriver_protocol::SceneFrame

#![warn(missing_docs)]

pub mod config;
pub mod daemon;
pub mod engine;
pub mod feasibility;
pub mod instructions;
pub mod pipeline;
pub mod schedule;
pub mod stats;
