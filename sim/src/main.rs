//! `asyncdriver-sim`: evaluate planners in closed loop, check metric conformance, import real
//! data, render scenarios, merge shard reports.

use anyhow::{Context, Result, bail};
use asyncdriver_sim::import;
use asyncdriver_sim::report::EvaluationReport;
use clap::{Parser, Subcommand, ValueEnum};
use std::path::{Path, PathBuf};

mod cli;

#[derive(Parser)]
#[command(name = "asyncdriver-sim", version, about)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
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
    /// Evaluate planners in closed loop on a split or a directory of scenarios and print the
    /// paper's Table 1 and Table 2 layouts (JSON and CSV are written too).
    Eval(cli::eval::EvalArgs),
    /// Run one planner on one scenario and draw it: a PNG of one iteration or a GIF of the run.
    Render(cli::eval::RenderArgs),
    /// Print the routing instruction made from the expert's next 8 s at a few iterations.
    Instructions(cli::eval::InstructionsArgs),
    /// Make the hard20 split: PDM-Closed on 100 candidates per type, keep the 20 lowest per type.
    MakeSplit(cli::eval::MakeSplitArgs),
    /// Make the `instruct` split: instructed scenarios per command family (stop, resume,
    /// set-speed, misleading), kept where the command is feasible and the instructed expert obeys.
    MakeInstructSplit(cli::eval::MakeInstructSplitArgs),
    /// Generate scenarios: one (`--type`, `--seed`, `--out`) or a whole split (`--split`, `--out-dir`).
    Generate(cli::generate::GenerateArgs),
    /// Import recorded scenarios (Waymo Open Motion, Argoverse 2, CommonRoad) as scenario files.
    Import(ImportArgs),
    /// Run scenarios closed loop against a planner in another process (iceoryx2 bridge).
    Serve(cli::serve::ServeArgs),
}

#[derive(Clone, Copy, ValueEnum)]
enum ImportSource {
    /// Waymo Open Motion `Scenario` TFRecord file.
    Waymo,
    /// Argoverse 2 forecasting parquet, sensor-log directory, or a directory of either.
    Av2,
    /// CommonRoad XML file (or `.xml.gz`) or a directory of them.
    Commonroad,
    /// Waymo Open Motion scene in the GPUDrive / Nocturne JSON layout (or `.json.gz`), or a
    /// directory of them.
    Gpudrive,
    /// ScenarioNet / MetaDrive scenario pickle (or `.pkl.gz`), or a directory of them; read
    /// without executing anything.
    Scenarionet,
    /// The source the file name suggests (`.tfrecord`, `.json`, `.pkl`, `.xml`, optionally
    /// `.gz`; a directory is read as Argoverse 2).
    Auto,
}

#[derive(Clone, Copy, ValueEnum)]
enum ScenarioFormat {
    Json,
    Bin,
}

impl ScenarioFormat {
    fn extension(self) -> &'static str {
        match self {
            ScenarioFormat::Json => "json",
            ScenarioFormat::Bin => "bin",
        }
    }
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

fn main() -> Result<()> {
    asyncdriver_logging::init("error", asyncdriver_logging::LogFormat::Text);
    let cli = Cli::parse();
    match cli.command {
        Command::Merge { out, inputs, csv } => merge(&out, &inputs, csv.as_deref()),
        Command::Conformance { dir } => {
            let summary = asyncdriver_sim::metrics::conformance::run_conformance(&dir, &mut std::io::stdout().lock())?;
            if summary.mismatched > 0 || summary.uncovered > 0 {
                bail!(
                    "{} fixture(s) mismatched, {} fixture(s) of metrics without coverage",
                    summary.mismatched,
                    summary.uncovered
                );
            }
            Ok(())
        }
        Command::Import(args) => run_import(args),
        Command::Generate(args) => cli::generate::run(args),
        Command::Eval(args) => cli::eval::run_eval(args),
        Command::Render(args) => cli::eval::run_render(args),
        Command::MakeSplit(args) => cli::eval::run_make_split(args),
        Command::MakeInstructSplit(args) => cli::eval::run_make_instruct_split(args),
        Command::Instructions(args) => cli::eval::run_instructions(args),
        Command::Serve(args) => cli::serve::run(args),
    }
}

fn merge(out: &Path, inputs: &[PathBuf], csv: Option<&Path>) -> Result<()> {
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

fn run_import(args: ImportArgs) -> Result<()> {
    let source = match args.source {
        ImportSource::Waymo => import::Source::Waymo,
        ImportSource::Av2 => import::Source::Argoverse2,
        ImportSource::Commonroad => import::Source::CommonRoad,
        ImportSource::Gpudrive => import::Source::GpuDrive,
        ImportSource::Scenarionet => import::Source::ScenarioNet,
        ImportSource::Auto => import::Source::guess(&args.path)
            .with_context(|| format!("cannot tell the source of {} from its name", args.path.display()))?,
    };
    let ext = args.format.extension();
    let scenarios = import::import(source, &args.path)?;
    std::fs::create_dir_all(&args.out_dir).with_context(|| format!("creating {}", args.out_dir.display()))?;
    for sc in &scenarios {
        let out = args.out_dir.join(format!("{}.{ext}", sc.name));
        sc.write(&out)?;
        println!("{} -> {}", import::summary_line(sc), out.display());
    }
    Ok(())
}
