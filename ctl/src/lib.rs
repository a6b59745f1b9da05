//! The operator tool's library half: its command line, so that the parser can be exercised
//! (tests, fuzzing) without a running system.

#![warn(missing_docs)]

pub mod cli;
