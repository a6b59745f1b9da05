//! `asyncdriver-sim`: evaluate planners in closed loop, check metric conformance, render.

use anyhow::{Result, bail};
use clap::{Parser, Subcommand};
use std::path::PathBuf;

#[derive(Parser)]
#[command(name = "asyncdriver-sim", version, about)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Check our metrics against nuplan-devkit's metric fixture scenes (`DIR/<metric>/*.json`).
    Conformance {
        /// Fixture root, e.g. `../shared/data/nuplan-metric-fixtures`.
        dir: PathBuf,
    },
}

fn main() -> Result<()> {
    tracing_subscriber::fmt()
        .with_env_filter(tracing_subscriber::EnvFilter::from_default_env())
        .with_writer(std::io::stderr)
        .init();
    let cli = Cli::parse();
    match cli.command {
        Command::Conformance { dir } => {
            let summary = asyncdriver_sim::metrics::conformance::run_conformance(&dir, &mut std::io::stdout().lock())?;
            if summary.mismatched > 0 {
                bail!("{} fixture(s) mismatched", summary.mismatched);
            }
            Ok(())
        }
    }
}
