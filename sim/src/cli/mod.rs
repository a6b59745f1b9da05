//! Subcommand implementations of the `asyncdriver-sim` binary.

pub mod eval;
pub mod generate;
