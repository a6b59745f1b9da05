//! Log set-up shared by every binary of the workspace.
//!
//! Logs go to stderr, so that a binary's stdout stays its output (tables, JSON reports). The
//! filter is `RUST_LOG` when it is set and valid, else the binary's own default: daemons log
//! `info` (their start-up and health lines are what an operator reads in the journal), tools
//! that print a result log `warn` or `error`. Colours only on a terminal: the journal and log
//! files get plain text.

#![warn(missing_docs)]

use serde::{Deserialize, Serialize};
use std::io::IsTerminal;
use tracing_subscriber::EnvFilter;

/// Log line format.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum LogFormat {
    /// Human-readable lines.
    #[default]
    Text,
    /// One JSON object per line.
    Json,
}

/// The filter `RUST_LOG` names, or `default` (a directive such as `info` or
/// `asyncdriver_sim=debug,warn`) when it is unset or does not parse.
pub fn filter(default: &str) -> EnvFilter {
    EnvFilter::try_from_default_env().unwrap_or_else(|_| EnvFilter::new(default))
}

/// Installs the global subscriber. A second call in the same process (tests that start a binary's
/// `main` twice) leaves the first one in place.
pub fn init(default: &str, format: LogFormat) {
    let builder = tracing_subscriber::fmt()
        .with_env_filter(filter(default))
        .with_writer(std::io::stderr)
        .with_ansi(std::io::stderr().is_terminal());
    // `try_init` fails only when a subscriber is already installed.
    let _ = match format {
        LogFormat::Text => builder.try_init(),
        LogFormat::Json => builder.json().try_init(),
    };
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn formats_read_from_toml_and_the_command_line_alike() {
        #[derive(Deserialize)]
        struct Cfg {
            log_format: LogFormat,
        }
        let cfg: Cfg = serde_json::from_str(r#"{"log_format": "json"}"#).unwrap();
        assert_eq!(cfg.log_format, LogFormat::Json);
        assert_eq!(<LogFormat as clap::ValueEnum>::from_str("text", false), Ok(LogFormat::Text));
        assert!(serde_json::from_str::<Cfg>(r#"{"log_format": "xml"}"#).is_err());
    }

    #[test]
    fn the_default_applies_when_rust_log_is_absent_or_invalid() {
        // SAFETY: this test binary's only test touching the environment.
        unsafe { std::env::set_var("RUST_LOG", "not a [valid directive") };
        assert_eq!(filter("warn").to_string(), "warn");
        unsafe { std::env::set_var("RUST_LOG", "debug") };
        assert_eq!(filter("warn").to_string(), "debug");
        unsafe { std::env::remove_var("RUST_LOG") };
        assert_eq!(filter("asyncdriver_sim=debug,warn").to_string(), "asyncdriver_sim=debug,warn");
    }
}
