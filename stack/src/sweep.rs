//! `asyncdriver-sweep`: the asynchrony measured (paper Table 5, Fig. 3). Runs
//! `asyncdriver-stack` once per LLM schedule — a feature every N scene frames
//! (`asyncdriver-llm --frame-interval N`) for each N, then the event-triggered mode — on the same
//! scenarios, and tabulates per schedule the closed-loop score, the operator-command compliance,
//! the LLM's features and its CPU time as the process itself reports it (`/proc/self/stat`), and
//! the planner's deadline misses and feature age. Writes `sweep.json`, `sweep.md` and a PNG of
//! score, compliance and LLM CPU time against the schedule.

use anyhow::{Context, Result, bail};
use asyncdriver_sim::render::Rgba;
use asyncdriver_sim::render::chart::{CategoryChart, Panel, Series};
use asyncdriver_sim::report::EvaluationReport;
use clap::Parser;
use serde::Serialize;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Instant;

#[derive(Parser)]
#[command(name = "asyncdriver-sweep", version, about)]
struct Args {
    /// Split for every run (a name, a split file or a directory of scenario files).
    #[arg(long, default_value = "instruct")]
    split: String,
    /// Scenarios per type (per command family for instructed splits).
    #[arg(long, default_value_t = 2)]
    per_type: usize,
    /// The LLM's frame intervals, comma-separated (the paper's 1, 3, 5, 10, 20).
    #[arg(long, default_value = "1,3,5,10,20", value_delimiter = ',')]
    intervals: Vec<u64>,
    /// Leave out the event-triggered run.
    #[arg(long)]
    no_event: bool,
    /// `real-time` (the setting: 10 Hz wall clock) or `lock-step`.
    #[arg(long, default_value = "real-time")]
    mode: String,
    /// Extra argument for `asyncdriver-llm` in every run (repeatable).
    #[arg(long = "llm-arg", allow_hyphen_values = true)]
    llm_args: Vec<String>,
    /// Extra argument for `asyncdriver-planner` in every run (repeatable).
    #[arg(long = "planner-arg", allow_hyphen_values = true)]
    planner_args: Vec<String>,
    /// Where `asyncdriver-stack` and the daemons are (default: next to this binary).
    #[arg(long)]
    bin_dir: Option<PathBuf>,
    /// Each run's directory and the sweep's tables and plot go here.
    #[arg(long, default_value = "out/sweep")]
    out_dir: PathBuf,
}

/// One schedule's measurements.
#[derive(Debug, Clone, Serialize)]
struct Row {
    schedule: String,
    scenarios: usize,
    score: f64,
    /// Commands complied with (or safely refused), percent of instructed scenarios.
    compliance_pct: Option<f64>,
    features: u64,
    llm_cpu_s: f64,
    /// LLM CPU time per simulated second.
    llm_cpu_per_sim_s: f64,
    deadline_misses: u64,
    planner_ticks: u64,
    feature_age_p50_ms: f64,
    injected: u64,
    wall_s: f64,
}

fn number(v: &serde_json::Value, path: &[&str]) -> Option<f64> {
    let mut cur = v;
    for k in path {
        cur = cur.get(k)?;
    }
    cur.as_f64()
}

fn read_json(path: &Path) -> Result<serde_json::Value> {
    let text = std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    serde_json::from_str(&text).with_context(|| format!("parsing {}", path.display()))
}

/// The measurements of one finished stack run in `dir`.
fn collect(schedule: &str, dir: &Path, wall_s: f64) -> Result<Row> {
    let report = EvaluationReport::read(&dir.join("report.json"))?;
    let planner = report.planners.first().context("the report has no planner")?;
    let instructed: Vec<bool> =
        report.scenarios.iter().filter_map(|r| r.compliance.as_ref().map(|c| c.complied)).collect();
    let compliance_pct = (!instructed.is_empty())
        .then(|| 100.0 * instructed.iter().filter(|c| **c).count() as f64 / instructed.len() as f64);
    let llm = read_json(&dir.join("llm-stats.json"))?;
    let plan = read_json(&dir.join("planner-stats.json"))?;
    let llm_cpu_s = number(&llm, &["process_cpu_s", "total"])
        .context("llm-stats.json has no process_cpu_s (the LLM's CPU time is read from /proc/self/stat)")?;
    let ticks = number(&plan, &["ticks"]).unwrap_or(0.0) as u64;
    let sim_s = ticks as f64 * 0.1;
    Ok(Row {
        schedule: schedule.to_string(),
        scenarios: report.scenarios.len(),
        score: planner.score * 100.0,
        compliance_pct,
        features: number(&llm, &["features_published"]).unwrap_or(0.0) as u64,
        llm_cpu_s,
        llm_cpu_per_sim_s: if sim_s > 0.0 { llm_cpu_s / sim_s } else { f64::NAN },
        deadline_misses: number(&plan, &["deadline_misses"]).unwrap_or(0.0) as u64,
        planner_ticks: ticks,
        feature_age_p50_ms: number(&plan, &["feature_age_ms", "p50"]).unwrap_or(f64::NAN),
        injected: number(&plan, &["injected"]).unwrap_or(0.0) as u64,
        wall_s,
    })
}

fn table(rows: &[Row]) -> String {
    let base = rows.first().map(|r| (r.score, r.llm_cpu_s));
    let mut out = String::from(
        "| LLM schedule | scenarios | score | Δ score vs first | compliance % | features | LLM CPU s | LLM CPU vs first | deadline misses / ticks | feature age p50 ms | wall s |\n|---|---|---|---|---|---|---|---|---|---|---|\n",
    );
    for r in rows {
        let (ds, dc) = match base {
            Some((s, c)) => (
                format!("{:+.2} %", 100.0 * (r.score - s) / s),
                if c > 0.0 { format!("{:.0} %", 100.0 * r.llm_cpu_s / c) } else { "-".into() },
            ),
            None => ("-".into(), "-".into()),
        };
        out.push_str(&format!(
            "| {} | {} | {:.2} | {ds} | {} | {} | {:.1} | {dc} | {} / {} | {:.0} | {:.0} |\n",
            r.schedule,
            r.scenarios,
            r.score,
            r.compliance_pct.map_or("-".into(), |c| format!("{c:.1}")),
            r.features,
            r.llm_cpu_s,
            r.deadline_misses,
            r.planner_ticks,
            r.feature_age_p50_ms,
            r.wall_s
        ));
    }
    out
}

fn chart(rows: &[Row]) -> CategoryChart {
    let categories: Vec<String> = rows.iter().map(|r| r.schedule.to_uppercase()).collect();
    let detached = rows.iter().map(|r| r.schedule == "event").collect();
    let series = |label: &str, color: Rgba, f: &dyn Fn(&Row) -> Option<f64>| Series {
        label: label.into(),
        values: rows.iter().map(f).collect(),
        color,
    };
    CategoryChart {
        categories,
        detached,
        panels: vec![
            Panel {
                title: "CLOSED LOOP BY LLM INTERVAL".into(),
                y_label: "PERCENT".into(),
                series: vec![
                    series("SCORE", Rgba(200, 40, 40, 255), &|r| Some(r.score)),
                    series("COMPLIANCE", Rgba(40, 90, 200, 255), &|r| r.compliance_pct),
                ],
            },
            Panel {
                title: "LLM PROCESS CPU TIME".into(),
                y_label: "CPU SECONDS".into(),
                series: vec![series("LLM CPU S", Rgba(30, 140, 60, 255), &|r| Some(r.llm_cpu_s))],
            },
        ],
    }
}

fn main() -> Result<()> {
    let args = Args::parse();
    let bin_dir = match &args.bin_dir {
        Some(d) => d.clone(),
        None => std::env::current_exe()?.parent().context("the sweep's own directory")?.to_path_buf(),
    };
    let stack = bin_dir.join("asyncdriver-stack");
    if !stack.is_file() {
        bail!(
            "{} not found; build the stack first (`cargo build --release --bins`) or pass --bin-dir",
            stack.display()
        );
    }
    if args.intervals.contains(&0) {
        bail!("an interval of 0 means no interval; give intervals of at least 1");
    }
    let mut schedules: Vec<(String, Vec<String>)> =
        args.intervals.iter().map(|n| (n.to_string(), vec![format!("--llm-arg=--frame-interval={n}")])).collect();
    if !args.no_event {
        schedules.push(("event".into(), vec!["--llm-arg=--event-triggered".into()]));
    }
    std::fs::create_dir_all(&args.out_dir).with_context(|| format!("creating {}", args.out_dir.display()))?;
    println!(
        "sweep: {} schedules on {} ({} per type, {} mode); runs in {}",
        schedules.len(),
        args.split,
        args.per_type,
        args.mode,
        args.out_dir.display()
    );
    let mut rows = Vec::new();
    for (label, schedule_args) in &schedules {
        let dir = args.out_dir.join(format!("llm-{label}"));
        std::fs::create_dir_all(&dir)?;
        let log = dir.join("stack.log");
        let mut cmd = Command::new(&stack);
        cmd.args(["--split", &args.split, "--per-type", &args.per_type.to_string(), "--mode", &args.mode])
            .arg("--out-dir")
            .arg(&dir)
            .args(schedule_args)
            .args(args.llm_args.iter().map(|a| format!("--llm-arg={a}")))
            .args(args.planner_args.iter().map(|a| format!("--planner-arg={a}")))
            .arg("--bin-dir")
            .arg(&bin_dir);
        let out = std::fs::File::create(&log).with_context(|| format!("creating {}", log.display()))?;
        cmd.stdout(out.try_clone()?).stderr(out);
        let started = Instant::now();
        let status = cmd.status().with_context(|| format!("running {}", stack.display()))?;
        if !status.success() {
            bail!("the stack run for schedule {label} failed with {status} (log: {})", log.display());
        }
        let row = collect(label, &dir, started.elapsed().as_secs_f64())?;
        println!(
            "  {label:>6}: score {:.2}, compliance {}, {} features, LLM CPU {:.1} s, {} deadline misses",
            row.score,
            row.compliance_pct.map_or("-".into(), |c| format!("{c:.1} %")),
            row.features,
            row.llm_cpu_s,
            row.deadline_misses
        );
        rows.push(row);
    }
    let md = table(&rows);
    println!("\n{md}");
    std::fs::write(args.out_dir.join("sweep.md"), &md)?;
    std::fs::write(args.out_dir.join("sweep.json"), serde_json::to_vec_pretty(&rows)?)?;
    let png = args.out_dir.join("sweep.png");
    chart(&rows).write_png(&png)?;
    println!("sweep: tables in {0}/sweep.md and sweep.json, plot {1}", args.out_dir.display(), png.display());
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn row(schedule: &str, score: f64, cpu: f64) -> Row {
        Row {
            schedule: schedule.into(),
            scenarios: 2,
            score,
            compliance_pct: Some(50.0),
            features: 10,
            llm_cpu_s: cpu,
            llm_cpu_per_sim_s: cpu / 30.0,
            deadline_misses: 0,
            planner_ticks: 300,
            feature_age_p50_ms: 120.0,
            injected: 290,
            wall_s: 31.0,
        }
    }

    #[test]
    fn the_table_compares_each_schedule_with_the_first_and_the_chart_detaches_the_event_mode() {
        let rows = [row("1", 80.0, 20.0), row("10", 79.6, 2.0), row("event", 80.4, 3.0)];
        let t = table(&rows);
        assert!(t.contains("| 10 | 2 | 79.60 | -0.50 % |"), "{t}");
        assert!(t.contains("| 10 % |"), "{t}");
        let c = chart(&rows);
        assert_eq!(c.detached, vec![false, false, true]);
        assert_eq!(c.panels[1].series[0].values, vec![Some(20.0), Some(2.0), Some(3.0)]);
        c.draw().unwrap();
    }

    #[test]
    fn a_run_directory_without_the_llm_statistics_is_an_error_naming_the_file() {
        let dir = std::env::temp_dir().join(format!("asyncdriver-sweep-test-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let err = collect("1", &dir, 1.0).unwrap_err();
        assert!(format!("{err:#}").contains("report.json"), "{err:#}");
        std::fs::remove_dir_all(&dir).ok();
    }
}
