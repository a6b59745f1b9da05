//! `asyncdriver-stack`: the whole AsyncDriver stack on a scenario set, each part its own
//! process as under systemd, but started from one command: the simulator bridge plays the
//! world (`asyncdriver-sim serve`), `asyncdriver-llm` publishes instruction features and
//! `asyncdriver-planner` plans at 10 Hz. All three share a service prefix unique to the run,
//! so runs never see each other's shared memory. At the end it prints the closed-loop tables
//! (from the bridge's report) and the daemons' latency summaries (from their `--stats-out`).

mod processes;

use anyhow::{Context, Result, bail};
use asyncdriver_sim::eval::{self, ScenarioSet};
use asyncdriver_sim::metrics::compliance;
use asyncdriver_sim::report::EvaluationReport;
use asyncdriver_sim::scenarios::instructed;
use clap::Parser;
use processes::{Member, binary};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

#[derive(Clone, Copy, clap::ValueEnum)]
enum Mode {
    /// The bridge waits for each tick's answer (reproducible; the default).
    LockStep,
    /// 10 Hz wall clock: the bridge uses whatever answer is newest.
    RealTime,
}

impl Mode {
    fn as_arg(self) -> &'static str {
        match self {
            Mode::LockStep => "lock-step",
            Mode::RealTime => "real-time",
        }
    }
}

#[derive(Parser)]
#[command(name = "asyncdriver-stack", version, about)]
struct Args {
    /// A split name (hard20, random20, …), a split file, or a directory of scenario files.
    #[arg(long, default_value = "hard20")]
    split: String,
    /// Scenarios per type taken from the split, in split order (0: all of them).
    #[arg(long, default_value_t = 1)]
    per_type: usize,
    /// Explicit scenarios (`TYPE:SEED` or files) instead of the split; repeatable.
    #[arg(long = "scenario")]
    scenarios: Vec<String>,
    #[arg(long, value_enum, default_value = "lock-step")]
    mode: Mode,
    /// Lock-step: longest wait of the bridge for each answer (ms).
    #[arg(long, default_value_t = 200)]
    deadline_ms: u64,
    /// Run only the first N iterations of each scenario.
    #[arg(long)]
    iterations: Option<usize>,
    /// Plan without the LLM daemon (the planner then never injects).
    #[arg(long)]
    no_llm: bool,
    /// Extra argument for `asyncdriver-llm` (repeatable, e.g. `--llm-arg=--fresh-adapters`).
    #[arg(long = "llm-arg", allow_hyphen_values = true)]
    llm_args: Vec<String>,
    /// Extra argument for `asyncdriver-planner` (repeatable).
    #[arg(long = "planner-arg", allow_hyphen_values = true)]
    planner_args: Vec<String>,
    /// Extra argument for the bridge, `asyncdriver-sim serve` (repeatable, e.g.
    /// `--bridge-arg=--static-object-rows=6` for weights trained with static-object rows).
    #[arg(long = "bridge-arg", allow_hyphen_values = true)]
    bridge_args: Vec<String>,
    /// Where the binaries are (default: next to this one).
    #[arg(long)]
    bin_dir: Option<PathBuf>,
    /// Report, statistics and logs go here (default: `out/stack-<split>`).
    #[arg(long)]
    out_dir: Option<PathBuf>,
}

fn main() -> Result<()> {
    asyncdriver_logging::init("info", asyncdriver_logging::LogFormat::Text);
    let args = Args::parse();
    let bin_dir = match &args.bin_dir {
        Some(d) => d.clone(),
        None => std::env::current_exe()?.parent().context("the runner's own directory")?.to_path_buf(),
    };
    let label = Path::new(&args.split).file_stem().and_then(|s| s.to_str()).unwrap_or("stack").to_string();
    let out_dir = args.out_dir.clone().unwrap_or_else(|| PathBuf::from(format!("out/stack-{label}")));
    std::fs::create_dir_all(&out_dir).with_context(|| format!("creating {}", out_dir.display()))?;
    let scenarios = if args.scenarios.is_empty() {
        split_scenarios(&args.split, args.per_type, &out_dir.join("scenarios"))?
    } else {
        args.scenarios.clone()
    };
    if scenarios.is_empty() {
        bail!("no scenarios selected");
    }
    let prefix = format!("asyncdriver-stack-{}", std::process::id());
    let report_path = out_dir.join("report.json");
    let planner_stats = out_dir.join("planner-stats.json");
    let llm_stats = out_dir.join("llm-stats.json");
    for stale in [&report_path, &planner_stats, &llm_stats] {
        std::fs::remove_file(stale).ok();
    }

    let started = Instant::now();
    let mut llm = if args.no_llm {
        None
    } else {
        let mut a = vec!["--service-prefix".into(), prefix.clone(), "--stats-out".into(), path_arg(&llm_stats)];
        a.extend(args.llm_args.iter().cloned());
        Some(Member::spawn("asyncdriver-llm", &binary(&bin_dir, "asyncdriver-llm")?, &a, &out_dir)?)
    };
    let mut planner = {
        let mut a = vec![
            "--service-prefix".into(),
            prefix.clone(),
            "--mode".into(),
            args.mode.as_arg().into(),
            "--stats-out".into(),
            path_arg(&planner_stats),
        ];
        a.extend(args.planner_args.iter().cloned());
        Member::spawn("asyncdriver-planner", &binary(&bin_dir, "asyncdriver-planner")?, &a, &out_dir)?
    };
    let mut bridge = {
        let mut a = vec![
            "serve".into(),
            "--service-prefix".into(),
            prefix.clone(),
            "--mode".into(),
            args.mode.as_arg().into(),
            "--deadline-ms".into(),
            args.deadline_ms.to_string(),
            "--planner-name".into(),
            STACK_PLANNER.into(),
            "--out".into(),
            path_arg(&report_path),
        ];
        if let Some(n) = args.iterations {
            a.extend(["--iterations".into(), n.to_string()]);
        }
        for s in &scenarios {
            a.extend(["--scenario".into(), s.clone()]);
        }
        a.extend(args.bridge_args.iter().cloned());
        Member::spawn("bridge", &binary(&bin_dir, "asyncdriver-sim")?, &a, &out_dir)?
    };
    println!(
        "stack: {} scenarios, {} mode, service prefix {prefix}, logs in {}",
        scenarios.len(),
        args.mode.as_arg(),
        out_dir.display()
    );

    // A lock-step tick never waits longer than the deadline; real time is 10 Hz. 150 ticks per
    // scenario plus start-up is a generous bound that still ends a hung run.
    let per_tick = Duration::from_millis(args.deadline_ms.max(100));
    let timeout = Duration::from_secs(60) + per_tick * 160 * scenarios.len() as u32;
    let bridge_status = {
        let mut others: Vec<&mut Member> = vec![&mut planner];
        if let Some(l) = llm.as_mut() {
            others.push(l);
        }
        bridge.wait_with(&mut others, timeout)?
    };
    let planner_status = planner.stop(Duration::from_secs(10))?;
    let llm_status = match llm.as_mut() {
        Some(l) => Some(l.stop(Duration::from_secs(10))?),
        None => None,
    };
    let wall = started.elapsed();
    if !bridge_status.success() {
        bail!("the bridge failed with {bridge_status} (log: {})", bridge.log.display());
    }

    // The row is named after what ran (the planner's statistics say whether a feature was ever
    // injected through an open gate), not after whether an LLM process was started.
    let configuration = planner_configuration(&planner_stats);
    let report =
        EvaluationReport::read(&report_path)?.renamed(STACK_PLANNER, &format!("{STACK_PLANNER}-{configuration}"))?;
    report.write_json(&report_path)?;
    println!("\n== closed loop ({label}, {} scenarios, {:.1} s wall)\n", scenarios.len(), wall.as_secs_f64());
    println!("{}", report.table_metrics());
    println!("{}", report.table_per_type());
    println!("{}", report.table_faults());
    if report.scenarios.iter().any(|r| r.compliance.is_some()) {
        println!("== operator-command compliance (commands sent over the instruction topic)\n");
        println!("{}", report.table_compliance());
    }
    println!("== latency summary\n");
    print_stats("asyncdriver-planner", &planner_stats, planner_status.success());
    if let Some(status) = llm_status {
        print_stats("asyncdriver-llm", &llm_stats, status.success());
    }
    if !planner_status.success() || llm_status.is_some_and(|s| !s.success()) {
        bail!(
            "a daemon did not shut down cleanly on SIGTERM (planner {planner_status}, llm {})",
            llm_status.map_or("not run".to_string(), |s| s.to_string())
        );
    }
    Ok(())
}

/// The bridge's name for the planner of a stack run, before it is named after what ran.
const STACK_PLANNER: &str = "stack";

/// `configuration` of the planner's statistics (`asyncdriver` or `gameformer-only`);
/// `unknown` when the file is missing or says nothing.
fn planner_configuration(stats: &Path) -> String {
    std::fs::read_to_string(stats)
        .ok()
        .and_then(|text| serde_json::from_str::<serde_json::Value>(&text).ok())
        .and_then(|v| v["configuration"].as_str().map(str::to_string))
        .unwrap_or_else(|| "unknown".into())
}

fn path_arg(p: &Path) -> String {
    p.to_string_lossy().into_owned()
}

/// `TYPE:SEED` (or file paths) of the first `per_type` scenarios of each type in the split.
/// Instructed entries are grouped by command family instead of type, and written as scenario
/// files into `instructed_dir` (the bridge then publishes their commands on the instruction topic).
fn split_scenarios(spec: &str, per_type: usize, instructed_dir: &Path) -> Result<Vec<String>> {
    match eval::resolve_set(spec).map_err(anyhow::Error::msg)? {
        ScenarioSet::Split(split) => {
            let mut taken: BTreeMap<String, usize> = BTreeMap::new();
            let mut out = Vec::new();
            for e in &split.scenarios {
                let group = match e.commands.last() {
                    Some(c) => compliance::family(c),
                    None => e.scenario_type.name().to_string(),
                };
                let n = taken.entry(group).or_default();
                *n += 1;
                if per_type != 0 && *n > per_type {
                    continue;
                }
                if e.commands.is_empty() {
                    out.push(format!("{}:{}", e.scenario_type.name(), e.seed));
                    continue;
                }
                let sc = instructed::instruct_entry(e)
                    .map_err(anyhow::Error::msg)
                    .with_context(|| format!("instructed {}:{}", e.scenario_type.name(), e.seed))?
                    .instructed;
                std::fs::create_dir_all(instructed_dir)
                    .with_context(|| format!("creating {}", instructed_dir.display()))?;
                let path = instructed_dir.join(format!("{}.bin", sc.name));
                sc.write(&path)?;
                out.push(path_arg(&path));
            }
            Ok(out)
        }
        ScenarioSet::Real { name, entries } => {
            // Recorded scenarios are imported once and handed to the bridge as files.
            let take = if per_type > 0 { per_type * 14 } else { entries.len() };
            let dir = instructed_dir.join(&name);
            std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
            let mut out = Vec::new();
            for e in entries.iter().take(take) {
                let sc = e.load().with_context(|| format!("importing {}", e.path.display()))?;
                let path = dir.join(format!("{}.bin", sc.name));
                sc.write(&path)?;
                out.push(path_arg(&path));
            }
            Ok(out)
        }
        ScenarioSet::Dir(dir) => {
            let mut files: Vec<String> = std::fs::read_dir(&dir)
                .with_context(|| format!("reading {}", dir.display()))?
                .filter_map(|e| e.ok().map(|e| e.path()))
                .filter(|p| p.extension().is_some_and(|x| x == "json" || x == "bin"))
                .map(|p| path_arg(&p))
                .collect();
            files.sort();
            if per_type > 0 {
                files.truncate(per_type * 14);
            }
            Ok(files)
        }
    }
}

/// Prints a daemon's statistics file as `key  value` rows (nested keys joined with dots).
fn print_stats(name: &str, path: &Path, clean_exit: bool) {
    let text = match std::fs::read_to_string(path) {
        Ok(t) => t,
        Err(e) => {
            println!("{name}: no statistics ({}: {e}); clean exit: {clean_exit}\n", path.display());
            return;
        }
    };
    let value: serde_json::Value = match serde_json::from_str(&text) {
        Ok(v) => v,
        Err(e) => {
            println!("{name}: unreadable statistics {}: {e}\n", path.display());
            return;
        }
    };
    let mut rows = Vec::new();
    flatten("", &value, &mut rows);
    println!("{name} (clean exit on SIGTERM: {clean_exit})");
    let width = rows.iter().map(|(k, _)| k.len()).max().unwrap_or(0);
    for (k, v) in rows {
        println!("  {k:<width$}  {v}");
    }
    println!();
}

fn flatten(prefix: &str, v: &serde_json::Value, out: &mut Vec<(String, String)>) {
    match v {
        serde_json::Value::Object(map) => {
            for (k, child) in map {
                let key = if prefix.is_empty() { k.clone() } else { format!("{prefix}.{k}") };
                flatten(&key, child, out);
            }
        }
        serde_json::Value::Number(n) => {
            let s = match n.as_f64() {
                Some(f) if n.is_f64() => format!("{f:.3}"),
                _ => n.to_string(),
            };
            out.push((prefix.to_string(), s));
        }
        other => out.push((prefix.to_string(), other.to_string())),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn split_selection_takes_the_first_per_type_in_order() {
        let dir = std::env::temp_dir();
        let all = split_scenarios("random20", 0, &dir).unwrap();
        assert_eq!(all.len(), 280);
        let one = split_scenarios("random20", 1, &dir).unwrap();
        assert_eq!(one.len(), 14);
        assert_eq!(one[0], all[0]);
        assert!(one.iter().all(|s| s.contains(':')));
        let two = split_scenarios("random20", 2, &dir).unwrap();
        assert_eq!(two.len(), 28);
    }

    #[test]
    fn instructed_entries_are_taken_per_family_as_files() {
        let dir = tempfile_dir("instructed");
        let one = split_scenarios("instruct", 1, &dir).unwrap();
        // One per command family: the eight commands and the misleading ones.
        assert_eq!(one.len(), 9, "{one:?}");
        let mut families = std::collections::BTreeSet::new();
        for path in &one {
            let sc = asyncdriver_sim::scenario::Scenario::read(Path::new(path)).unwrap();
            let last = sc.commands.last().unwrap_or_else(|| panic!("{path} has no command"));
            families.insert(compliance::family(last));
        }
        assert_eq!(families.len(), 9, "{families:?}");
        std::fs::remove_dir_all(&dir).ok();
    }

    fn tempfile_dir(tag: &str) -> PathBuf {
        std::env::temp_dir().join(format!("asyncdriver-stack-test-{tag}-{}", std::process::id()))
    }

    #[test]
    fn statistics_are_flattened_with_dotted_keys() {
        let v: serde_json::Value = serde_json::json!({"ticks": 10, "tick_ms": {"p50": 1.5, "p99": 3.25}});
        let mut rows = Vec::new();
        flatten("", &v, &mut rows);
        assert_eq!(
            rows,
            vec![
                ("tick_ms.p50".to_string(), "1.500".to_string()),
                ("tick_ms.p99".to_string(), "3.250".to_string()),
                ("ticks".to_string(), "10".to_string()),
            ]
        );
    }
}
