//! Subcommand implementations of the `asyncdriver-sim` binary.

pub mod generate;
pub mod serve;
