//! Shared helpers of the multi-process tests: finding the workspace's binaries, running them
//! as child processes with their output in log files, and watching the topics of a run.
//!
//! The binaries belong to other packages, so `CARGO_BIN_EXE_…` does not name them here; they
//! are taken from the target directory this test was built into (`target/<profile>/deps/<test>`
//! → `target/<profile>/<bin>`). `cargo test --workspace` builds them; alone, run
//! `cargo build -p asyncdriver-sim -p asyncdriver-llm -p asyncdriver-planner -p asyncdriver-ctl`
//! first.

#![allow(dead_code)] // each test file uses its own subset

pub use asyncdriver_protocol::clock::unix_time_us as unix_us;
use asyncdriver_protocol::services::Topic;
use asyncdriver_protocol::transport::{NewestValue, Update};
use asyncdriver_protocol::{InstructionFeature, PlannedTrajectory, plan_flags};
use iceoryx2::node::{Node, NodeBuilder};
use iceoryx2::prelude::ipc;
use serde_json::Value;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::{Duration, Instant};

/// Bounds for waiting on a loaded 2-core box running a debug build; nothing asserts on speed.
pub const LONG_WAIT: Duration = Duration::from_secs(180);

/// A service prefix no other test or run uses.
pub fn unique_prefix(tag: &str) -> String {
    static COUNTER: AtomicUsize = AtomicUsize::new(0);
    format!("adtest-{tag}-{}-{}-{}", std::process::id(), unix_us(), COUNTER.fetch_add(1, Ordering::Relaxed))
}

/// `name` from the target directory of this test executable.
pub fn bin(name: &str) -> PathBuf {
    let exe = std::env::current_exe().expect("test executable path");
    let dir = exe.parent().and_then(Path::parent).expect("target/<profile>");
    let path = dir.join(format!("{name}{}", std::env::consts::EXE_SUFFIX));
    assert!(
        path.is_file(),
        "{} is missing: build it first (`cargo build -p asyncdriver-sim -p asyncdriver-llm \
         -p asyncdriver-planner -p asyncdriver-ctl`, or `cargo test --workspace`)",
        path.display()
    );
    path
}

/// A child process with its stdout and stderr in `<dir>/<tag>.log`. Dropping it kills it.
pub struct Proc {
    pub tag: String,
    child: Option<Child>,
    pub log: PathBuf,
    pub stats: PathBuf,
}

impl Proc {
    /// Starts `program args…`; `--stats-out <dir>/<tag>-stats.json` is appended when `stats`.
    pub fn spawn(dir: &Path, tag: &str, program: &Path, args: &[String], stats: bool) -> Proc {
        let log = dir.join(format!("{tag}.log"));
        let stats_path = dir.join(format!("{tag}-stats.json"));
        let out = std::fs::File::create(&log).unwrap();
        let mut cmd = Command::new(program);
        cmd.args(args);
        if stats {
            cmd.arg("--stats-out").arg(&stats_path);
        }
        let child = cmd
            .env("RUST_LOG", "info")
            .stdin(Stdio::null())
            .stdout(out.try_clone().unwrap())
            .stderr(out)
            .spawn()
            .unwrap_or_else(|e| panic!("starting {}: {e}", program.display()));
        Proc { tag: tag.to_string(), child: Some(child), log, stats: stats_path }
    }

    pub fn log_text(&self) -> String {
        std::fs::read_to_string(&self.log).unwrap_or_default()
    }

    fn child(&mut self) -> &mut Child {
        self.child.as_mut().expect("process already reaped")
    }

    pub fn pid(&mut self) -> u32 {
        self.child().id()
    }

    /// `Some(status)` once it has exited.
    pub fn try_status(&mut self) -> Option<ExitStatus> {
        self.child().try_wait().unwrap()
    }

    /// Waits for it to exit by itself, calling `each` meanwhile.
    pub fn wait(&mut self, timeout: Duration, mut each: impl FnMut()) -> ExitStatus {
        let start = Instant::now();
        loop {
            if let Some(s) = self.try_status() {
                return s;
            }
            assert!(start.elapsed() < timeout, "{} did not exit in {timeout:?}; log:\n{}", self.tag, self.log_text());
            each();
            std::thread::sleep(Duration::from_millis(2));
        }
    }

    /// SIGTERM (the daemons' clean-shutdown path), then the exit status.
    pub fn terminate(&mut self) -> ExitStatus {
        let pid = self.pid().to_string();
        let ok = Command::new("kill").args(["-TERM", &pid]).status().unwrap().success();
        assert!(ok, "kill -TERM {pid} failed");
        self.wait(Duration::from_secs(60), || {})
    }

    /// SIGKILL: no cleanup, no statistics.
    pub fn kill9(&mut self) {
        let child = self.child();
        child.kill().unwrap();
        child.wait().unwrap();
        self.child = None;
    }

    /// The `--stats-out` file (after a clean exit).
    pub fn stats_json(&self) -> Value {
        let text = std::fs::read_to_string(&self.stats)
            .unwrap_or_else(|e| panic!("{}: no statistics ({e}); log:\n{}", self.tag, self.log_text()));
        serde_json::from_str(&text).unwrap()
    }
}

impl Drop for Proc {
    fn drop(&mut self) {
        if let Some(mut c) = self.child.take()
            && c.try_wait().ok().flatten().is_none()
        {
            c.kill().ok();
            c.wait().ok();
        }
    }
}

/// `asyncdriver-llm` on the real default model with fresh adapters and few map tokens, so
/// that a feature takes about a second in a debug build.
pub fn spawn_llm(dir: &Path, tag: &str, prefix: &str, model: &Path) -> Proc {
    let args: Vec<String> = [
        "--service-prefix",
        prefix,
        "--fresh-adapters",
        "--map-tokens",
        "4",
        "--min-period-ms",
        "0",
        "--poll-ms",
        "5",
        "--model",
        &model.to_string_lossy(),
    ]
    .iter()
    .map(|s| s.to_string())
    .collect();
    Proc::spawn(dir, tag, &bin("asyncdriver-llm"), &args, true)
}

pub fn spawn_planner(dir: &Path, tag: &str, prefix: &str, extra: &[&str]) -> Proc {
    let mut args = vec!["--service-prefix".to_string(), prefix.to_string()];
    args.extend(extra.iter().map(|s| s.to_string()));
    Proc::spawn(dir, tag, &bin("asyncdriver-planner"), &args, true)
}

/// `asyncdriver-sim serve` on `scenarios`; its report goes to `<dir>/<tag>-report.json`.
pub fn spawn_bridge(dir: &Path, tag: &str, prefix: &str, mode: &str, scenarios: &[&str], extra: &[&str]) -> Proc {
    let mut args: Vec<String> = ["serve", "--service-prefix", prefix, "--mode", mode, "--connect-timeout-s", "120"]
        .iter()
        .map(|s| s.to_string())
        .collect();
    args.push("--out".into());
    args.push(dir.join(format!("{tag}-report.json")).to_string_lossy().into_owned());
    for s in scenarios {
        args.extend(["--scenario".to_string(), s.to_string()]);
    }
    args.extend(extra.iter().map(|s| s.to_string()));
    Proc::spawn(dir, tag, &bin("asyncdriver-sim"), &args, true)
}

/// Per-scenario bridge statistics (`serve --stats-out`), summed:
/// (frames published, answers used, misses).
pub fn bridge_totals(path: &Path) -> (u64, u64, u64) {
    let rows: Vec<Value> = serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap();
    rows.iter().fold((0, 0, 0), |(f, a, m), r| {
        let b = &r["bridge"];
        (f + n(b, "frames_published"), a + n(b, "answers_used"), m + n(b, "misses"))
    })
}

/// A count at a dotted path of a statistics object.
pub fn n(v: &Value, path: &str) -> u64 {
    let mut at = v;
    for key in path.split('.') {
        at = &at[key];
    }
    at.as_u64().unwrap_or_else(|| panic!("{path} is not a count in {v:#}"))
}

/// The seq of the feature a trajectory injected, if it injected one.
pub fn injected(p: &PlannedTrajectory) -> Option<u64> {
    (p.flags & plan_flags::USED_FEATURE != 0).then_some(p.feature_seq)
}

/// A feature as the test saw it on the wire.
#[derive(Debug, Clone)]
pub struct SeenFeature {
    pub seq: u64,
    pub timestamp_us: u64,
    pub applied_command_seq: u64,
    pub text: String,
}

/// The test as a third listener: every trajectory and feature of the run, in arrival order
/// (the topics keep only the newest sample, so [`Watch::poll`] must be called often).
pub struct Watch {
    pub node: Node<ipc::Service>,
    plans_sub: NewestValue<ipc::Service, PlannedTrajectory>,
    features_sub: NewestValue<ipc::Service, InstructionFeature>,
    pub plans: Vec<PlannedTrajectory>,
    pub features: Vec<SeenFeature>,
}

impl Watch {
    pub fn new(prefix: &str) -> Watch {
        let node = NodeBuilder::new().create::<ipc::Service>().unwrap();
        let plans_sub = NewestValue::open(&node, &Topic::Trajectory.service_name(prefix)).unwrap();
        let features_sub = NewestValue::open(&node, &Topic::Feature.service_name(prefix)).unwrap();
        Watch { node, plans_sub, features_sub, plans: Vec::new(), features: Vec::new() }
    }

    pub fn poll(&mut self) {
        if let Ok(Update::New) = self.plans_sub.poll()
            && let Some(p) = self.plans_sub.latest()
        {
            self.plans.push(*p);
        }
        if let Ok(Update::New) = self.features_sub.poll()
            && let Some(f) = self.features_sub.latest()
        {
            self.features.push(SeenFeature {
                seq: f.seq,
                timestamp_us: f.timestamp_us,
                applied_command_seq: f.applied_command_seq,
                text: f.instruction_text.as_str("instruction_text").unwrap_or("<invalid>").to_string(),
            });
        }
    }

    /// Polls until `done(self)` holds; panics with `what` after `timeout`.
    pub fn until(&mut self, what: &str, timeout: Duration, mut done: impl FnMut(&Watch) -> bool) {
        let start = Instant::now();
        loop {
            self.poll();
            if done(self) {
                return;
            }
            assert!(
                start.elapsed() < timeout,
                "timed out waiting for {what}; {} plans, last {:?}; features {:?}",
                self.plans.len(),
                self.plans.last().map(|p| (p.scene_seq, p.flags, p.feature_seq, p.feature_age_us)),
                self.features.iter().rev().take(3).collect::<Vec<_>>()
            );
            std::thread::sleep(Duration::from_millis(1));
        }
    }
}
