//! `asyncdriver-sim generate`: write generated scenarios to files.

use anyhow::{Context, Result, bail};
use asyncdriver_sim::scenario::ScenarioType;
use asyncdriver_sim::scenarios::longtail_config::LongTailConfig;
use asyncdriver_sim::scenarios::{generate_with, splits};
use rayon::prelude::*;
use std::path::PathBuf;

#[derive(clap::Args)]
pub struct GenerateArgs {
    /// Scenario type: id 0–19 or name (the 14 nuPlan types, then the long-tail families).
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
    /// Settings of the long-tail generators (TOML; see `sim/src/scenarios/longtail_config.rs`).
    #[arg(long)]
    long_tail_config: Option<PathBuf>,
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
    let cfg = match &args.long_tail_config {
        Some(path) => LongTailConfig::read(path)?,
        None => LongTailConfig::default(),
    };
    if let Some(t) = &args.scenario_type {
        let ty = parse_type(t)?;
        let (Some(seed), Some(out)) = (args.seed, args.out.as_ref()) else { bail!("--type needs --seed and --out") };
        let sc = generate_with(ty, seed, &cfg)?;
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
            let sc = generate_with(e.scenario_type, e.seed, &cfg)?;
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
