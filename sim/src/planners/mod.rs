//! Baseline planners.

pub mod pdm_closed;
