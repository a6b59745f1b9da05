//! `asyncdriver-sim`: evaluate planners in closed loop, check metric conformance, render.

use anyhow::{Context, Result};
use asyncdriver_sim::import;
use clap::{Parser, Subcommand, ValueEnum};
use std::path::PathBuf;

#[derive(Parser)]
#[command(name = "asyncdriver-sim", version, about)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Import recorded scenarios (Waymo Open Motion, Argoverse 2, CommonRoad) as scenario files.
    Import(ImportArgs),
}

#[derive(Clone, Copy, ValueEnum)]
enum ImportSource {
    /// Waymo Open Motion `Scenario` TFRecord file.
    Waymo,
    /// Argoverse 2 forecasting parquet, sensor-log directory, or a directory of either.
    Av2,
    /// CommonRoad XML file or a directory of them.
    Commonroad,
}

#[derive(Clone, Copy, ValueEnum)]
enum ScenarioFormat {
    Json,
    Bin,
}

#[derive(clap::Args)]
struct ImportArgs {
    source: ImportSource,
    /// File or directory to import.
    path: PathBuf,
    /// Directory the scenario files are written to (created if missing).
    #[arg(long)]
    out_dir: PathBuf,
    #[arg(long, value_enum, default_value = "json")]
    format: ScenarioFormat,
}

fn run_import(args: ImportArgs) -> Result<()> {
    let source = match args.source {
        ImportSource::Waymo => import::Source::Waymo,
        ImportSource::Av2 => import::Source::Argoverse2,
        ImportSource::Commonroad => import::Source::CommonRoad,
    };
    let ext = match args.format {
        ScenarioFormat::Json => "json",
        ScenarioFormat::Bin => "bin",
    };
    let scenarios = import::import(source, &args.path)?;
    std::fs::create_dir_all(&args.out_dir).with_context(|| format!("creating {}", args.out_dir.display()))?;
    for sc in &scenarios {
        let out = args.out_dir.join(format!("{}.{ext}", sc.name));
        sc.write(&out)?;
        println!("{} -> {}", import::summary_line(sc), out.display());
    }
    Ok(())
}

fn main() -> Result<()> {
    tracing_subscriber::fmt()
        .with_env_filter(tracing_subscriber::EnvFilter::from_default_env())
        .with_writer(std::io::stderr)
        .init();
    let cli = Cli::parse();
    match cli.command {
        Command::Import(args) => run_import(args),
    }
}
