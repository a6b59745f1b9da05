//! `asyncdriver-sim generate`: write generated scenarios to files.

use anyhow::{Context, Result, bail};
use asyncdriver_sim::scenario::ScenarioType;
use asyncdriver_sim::scenarios::{generate, splits};
use rayon::prelude::*;
use std::path::PathBuf;

#[derive(clap::Args)]
pub struct GenerateArgs {
    /// Scenario type: id 0–13 or nuPlan name.
    #[arg(long = "type", conflicts_with = "split", requires_all = ["seed", "out"])]
    scenario_type: Option<String>,
    #[arg(long)]
    seed: Option<u64>,
    /// Output file (.json or .bin).
    #[arg(long)]
    out: Option<PathBuf>,
    /// Split name (e.g. random20) or split file path.
    #[arg(long, requires = "out_dir")]
    split: Option<String>,
    /// Output directory for a split.
    #[arg(long)]
    out_dir: Option<PathBuf>,
    /// File extension for split outputs.
    #[arg(long, default_value = "bin", value_parser = ["bin", "json"])]
    format: String,
}

pub fn parse_type(s: &str) -> Result<ScenarioType> {
    if let Ok(id) = s.parse::<usize>() {
        return ScenarioType::from_id(id).with_context(|| format!("no scenario type with id {id}"));
    }
    ScenarioType::from_name(s).with_context(|| format!("unknown scenario type {s:?}"))
}

pub fn run(args: GenerateArgs) -> Result<()> {
    if let Some(t) = &args.scenario_type {
        let ty = parse_type(t)?;
        let (Some(seed), Some(out)) = (args.seed, args.out.as_ref()) else { bail!("--type needs --seed and --out") };
        let sc = generate(ty, seed)?;
        sc.write(out)?;
        eprintln!("wrote {} ({})", out.display(), sc.name);
        return Ok(());
    }
    let (Some(name), Some(dir)) = (args.split.as_ref(), args.out_dir.as_ref()) else {
        bail!("give either --type/--seed/--out or --split/--out-dir")
    };
    let split = splits::load_split(name)?;
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let bar = indicatif::ProgressBar::new(split.scenarios.len() as u64);
    let results: Vec<Result<String>> = split
        .scenarios
        .par_iter()
        .map(|e| {
            let sc = generate(e.scenario_type, e.seed)?;
            let path = dir.join(format!("{}.{}", sc.name, args.format));
            sc.write(&path)?;
            bar.inc(1);
            Ok(sc.name)
        })
        .collect();
    bar.finish_and_clear();
    let mut failed = 0;
    for r in &results {
        if let Err(e) = r {
            eprintln!("error: {e:#}");
            failed += 1;
        }
    }
    eprintln!("wrote {} scenarios of split {} to {}", results.len() - failed, split.name, dir.display());
    if failed > 0 {
        bail!("{failed} scenarios could not be generated");
    }
    Ok(())
}
