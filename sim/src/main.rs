//! `asyncdriver-sim`: evaluate planners in closed loop, check metric conformance, render.

use anyhow::{Context, Result, bail};
use asyncdriver_sim::report::EvaluationReport;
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
<<<<<<< HEAD
    /// Join shard reports of one split into one report (deduplicated, aggregates recomputed) and
    /// print its tables.
    Merge {
        /// Merged report (JSON).
        out: PathBuf,
        /// Shard reports (JSON) to join.
        #[arg(required = true)]
        inputs: Vec<PathBuf>,
        /// Also write one CSV row per (planner, scenario) here.
        #[arg(long)]
        csv: Option<PathBuf>,
    },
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
        Command::Merge { out, inputs, csv } => merge(&out, &inputs, csv.as_deref()),
        Command::Conformance { dir } => {
            let summary = asyncdriver_sim::metrics::conformance::run_conformance(&dir, &mut std::io::stdout().lock())?;
            if summary.mismatched > 0 {
                bail!("{} fixture(s) mismatched", summary.mismatched);
            }
            Ok(())
        }
    }
}

fn merge(out: &std::path::Path, inputs: &[PathBuf], csv: Option<&std::path::Path>) -> Result<()> {
    let shards = inputs
        .iter()
        .map(|p| EvaluationReport::read(p).with_context(|| format!("reading shard {}", p.display())))
        .collect::<Result<Vec<_>>>()?;
    let report = EvaluationReport::merge(shards).context("merging shard reports")?;
    report.write_json(out)?;
    if let Some(csv) = csv {
        report.write_csv(csv)?;
    }
    print!("{report}");
    Ok(())
}
