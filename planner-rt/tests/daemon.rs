//! `asyncdriver-planner` as a process: with the simulator bridge (`asyncdriver-sim serve`),
//! through a `kill -9` and restart, under the feature-age policy, and on bad input.
//!
//! Every test uses its own service prefix. The tests that drive the daemon directly play the
//! simulator themselves: they publish `SceneFrame`s and read the answers on the trajectory
//! topic. The bridge tests need `target/<profile>/asyncdriver-sim` (built by
//! `cargo test --workspace`, or `cargo build -p asyncdriver-sim`).

use asyncdriver_planner::stop_guard::StopGuard;
use asyncdriver_protocol::clock::unix_time_us as now_us;
use asyncdriver_protocol::services::Topic;
use asyncdriver_protocol::transport::{
    self, AckOutcome, MessagePublisher, NewestValue, QUEUE_SEND_TIMEOUT, QueuePublisher,
};
use asyncdriver_protocol::{
    InstructionCommand, InstructionFeature, InstructionKind, PlannedTrajectory, SceneFrame, plan_flags,
};
use iceoryx2::node::{Node, NodeBuilder};
use iceoryx2::prelude::ipc;
use serde_json::Value;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{RwLock, RwLockReadGuard, RwLockWriteGuard};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

const PLANNER_BIN: &str = env!("CARGO_BIN_EXE_asyncdriver-planner");
/// Generous bounds for a debug build on a shared 2-core box; nothing asserts on speed.
const CONNECT_TIMEOUT: Duration = Duration::from_secs(60);
const ANSWER_TIMEOUT: Duration = Duration::from_secs(20);

/// The tests of this binary run in parallel and each spawns daemons; on a 2-core machine a
/// debug-built planner beside them can take longer than a 100 ms period per tick. Tests that
/// only check what is answered share the cores ([`share_cores`]); the one that checks when
/// (the real-time phase lock) runs alone ([`cores_alone`]).
static CORES: RwLock<()> = RwLock::new(());

fn share_cores() -> RwLockReadGuard<'static, ()> {
    CORES.read().unwrap_or_else(|poisoned| poisoned.into_inner())
}

fn cores_alone() -> RwLockWriteGuard<'static, ()> {
    CORES.write().unwrap_or_else(|poisoned| poisoned.into_inner())
}

fn unique_prefix(tag: &str) -> String {
    static COUNTER: AtomicUsize = AtomicUsize::new(0);
    let nanos = SystemTime::now().duration_since(UNIX_EPOCH).map_or(0, |d| d.subsec_nanos());
    format!("adplan-{}-{nanos}-{}-{tag}", std::process::id(), COUNTER.fetch_add(1, Ordering::Relaxed))
}

/// The simulator binary next to the planner binary.
fn sim_bin() -> PathBuf {
    let dir = Path::new(PLANNER_BIN).parent().expect("binary directory");
    let sim = dir.join("asyncdriver-sim");
    assert!(sim.is_file(), "{} is missing: run `cargo build -p asyncdriver-sim` first", sim.display());
    sim
}

struct Planner {
    child: Child,
    stats: PathBuf,
    log: PathBuf,
}

impl Drop for Planner {
    /// A test that fails before its `stop` leaves no daemon behind (after `stop` the child has
    /// exited and this is a no-op).
    fn drop(&mut self) {
        if let Ok(None) = self.child.try_wait() {
            let _ = self.child.kill();
            let _ = self.child.wait();
        }
    }
}

fn spawn_planner(dir: &Path, name: &str, prefix: &str, extra: &[&str]) -> Planner {
    let stats = dir.join(format!("{name}-stats.json"));
    let log = dir.join(format!("{name}.log"));
    let out = std::fs::File::create(&log).unwrap();
    let child = Command::new(PLANNER_BIN)
        .args(["--service-prefix", prefix, "--stats-out"])
        .arg(&stats)
        .args(extra)
        .stdin(Stdio::null())
        .stdout(out.try_clone().unwrap())
        .stderr(out)
        .spawn()
        .expect("planner starts");
    Planner { child, stats, log }
}

impl Planner {
    fn log_text(&self) -> String {
        std::fs::read_to_string(&self.log).unwrap_or_default()
    }

    /// SIGTERM; the exit status and the statistics file.
    fn stop(mut self) -> (ExitStatus, Value) {
        let ok = Command::new("kill").arg("-TERM").arg(self.child.id().to_string()).status().unwrap().success();
        assert!(ok, "kill -TERM failed");
        let status = self.child.wait().unwrap();
        let text = std::fs::read_to_string(&self.stats)
            .unwrap_or_else(|e| panic!("no statistics ({e}); log:\n{}", self.log_text()));
        (status, serde_json::from_str(&text).unwrap())
    }
}

fn n(v: &Value, path: &str) -> u64 {
    let mut at = v;
    for key in path.split('.') {
        at = &at[key];
    }
    at.as_u64().unwrap_or_else(|| panic!("{path} is not a count in {v:#}"))
}

/// The test as the simulator: publishes frames, reads the planner's answers.
struct World {
    node: Node<ipc::Service>,
    scenes: MessagePublisher<ipc::Service, SceneFrame>,
    plans: NewestValue<ipc::Service, PlannedTrajectory>,
    prefix: String,
    frame: Box<SceneFrame>,
    seq: u64,
}

impl World {
    fn new(prefix: &str) -> Self {
        let node = NodeBuilder::new().create::<ipc::Service>().unwrap();
        let scenes = transport::open_publisher(&node, &Topic::Scene.service_name(prefix)).unwrap();
        let plans = NewestValue::open(&node, &Topic::Trajectory.service_name(prefix)).unwrap();
        let mut frame = SceneFrame::boxed_zeroed();
        frame.ego_speed = 3.0;
        frame.ego_velocity = [3.0, 0.0];
        Self { node, scenes, plans, prefix: prefix.to_string(), frame, seq: 0 }
    }

    fn feature_publisher(&self) -> MessagePublisher<ipc::Service, InstructionFeature> {
        transport::open_publisher(&self.node, &Topic::Feature.service_name(&self.prefix)).unwrap()
    }

    /// Publishes the next frame (after `edit`) and returns its seq.
    fn publish(&mut self, edit: impl FnOnce(&mut SceneFrame)) -> u64 {
        self.seq += 1;
        let mut f = self.frame.clone();
        f.seq = self.seq;
        f.tick = self.seq;
        f.sim_time_us = self.seq * 100_000;
        f.timestamp_us = now_us();
        edit(&mut f);
        transport::publish(&self.scenes, &f).unwrap();
        self.seq
    }

    /// The answer to frame `seq`, if it arrives within `timeout`.
    fn answer(&mut self, seq: u64, timeout: Duration) -> Option<PlannedTrajectory> {
        let start = Instant::now();
        while start.elapsed() < timeout {
            self.plans.poll().unwrap();
            if let Some(p) = self.plans.latest().filter(|p| p.scene_seq == seq) {
                return Some(*p);
            }
            std::thread::sleep(Duration::from_millis(1));
        }
        None
    }

    /// One frame and its answer, which must be a valid message.
    fn step(&mut self) -> PlannedTrajectory {
        let seq = self.publish(|_| {});
        let plan = self.answer(seq, ANSWER_TIMEOUT).unwrap_or_else(|| panic!("no answer to frame {seq}"));
        plan.validate().unwrap();
        plan
    }

    /// Publishes frames until the planner answers one (it has connected).
    fn wait_for_planner(&mut self, planner: &Planner) {
        let start = Instant::now();
        while start.elapsed() < CONNECT_TIMEOUT {
            let seq = self.publish(|_| {});
            if self.answer(seq, Duration::from_millis(200)).is_some() {
                return;
            }
        }
        panic!("the planner never answered; log:\n{}", planner.log_text());
    }

    /// Steps until `done(answer)`, at most `timeout`; the answers seen.
    fn step_until(
        &mut self,
        timeout: Duration,
        mut done: impl FnMut(&PlannedTrajectory) -> bool,
    ) -> Vec<PlannedTrajectory> {
        let start = Instant::now();
        let mut seen = Vec::new();
        while start.elapsed() < timeout {
            let p = self.step();
            seen.push(p);
            if done(&p) {
                return seen;
            }
            std::thread::sleep(Duration::from_millis(10));
        }
        panic!(
            "condition not reached in {timeout:?}; last answers {:?}",
            seen.iter().rev().take(3).map(|p| (p.flags, p.feature_seq)).collect::<Vec<_>>()
        );
    }
}

fn feature(seq: u64, fingerprint: u64) -> InstructionFeature {
    let mut f = InstructionFeature::zeroed();
    f.seq = seq;
    f.model_fingerprint = fingerprint;
    let t = now_us();
    (f.llm_start_us, f.llm_end_us, f.timestamp_us) = (t, t, t);
    for (i, v) in f.feature.iter_mut().enumerate() {
        *v = ((i % 7) as f32 - 3.0) * 0.1;
    }
    f
}

fn injected(p: &PlannedTrajectory) -> Option<u64> {
    (p.flags & plan_flags::USED_FEATURE != 0).then_some(p.feature_seq)
}

#[test]
fn fresh_features_are_injected_stale_ones_are_not_and_injection_resumes() {
    let _cores = share_cores();
    let dir = tempfile::tempdir().unwrap();
    let prefix = unique_prefix("age");
    let mut world = World::new(&prefix);
    let planner = spawn_planner(dir.path(), "planner", &prefix, &["--fresh-weights", "--max-feature-age-ms", "300"]);
    world.wait_for_planner(&planner);
    // No feature yet: GameFormer alone.
    assert_eq!(injected(&world.step()), None);

    // Fresh feature → injected, with exactly its seq.
    let publisher = world.feature_publisher();
    transport::publish(&publisher, &feature(77, 0)).unwrap();
    let seen = world.step_until(ANSWER_TIMEOUT, |p| injected(p).is_some());
    assert_eq!(injected(seen.last().unwrap()), Some(77));
    let age_us = seen.last().unwrap().feature_age_us;
    assert!(age_us <= 300_000, "injected a feature {age_us} µs old");

    // The publisher stops: the planner keeps its copy until it is older than the maximum age,
    // then plans without it.
    drop(publisher);
    world.step_until(ANSWER_TIMEOUT, |p| injected(p).is_none());
    assert_eq!(injected(&world.step()), None, "a stale feature came back");

    // A new publisher (restarted LLM): injected again, with the new seq.
    let publisher = world.feature_publisher();
    transport::publish(&publisher, &feature(78, 0)).unwrap();
    let seen = world.step_until(ANSWER_TIMEOUT, |p| injected(p).is_some());
    assert_eq!(injected(seen.last().unwrap()), Some(78));

    // A NaN feature is never used; the planner keeps the valid copy meanwhile.
    let mut bad = feature(79, 0);
    bad.feature[5] = f32::NAN;
    transport::publish(&publisher, &bad).unwrap();
    for _ in 0..5 {
        assert_ne!(injected(&world.step()), Some(79));
    }

    let (status, stats) = planner.stop();
    assert!(status.success(), "exit {status}");
    assert!(n(&stats, "not_injected.stale") >= 1, "{stats:#}");
    assert!(n(&stats, "not_injected.no_feature") >= 1, "{stats:#}");
    assert!(n(&stats, "injected") >= 2, "{stats:#}");
    assert_eq!(n(&stats, "features.invalid"), 1, "{stats:#}");
    assert_eq!(n(&stats, "injected") + n(&stats, "not_injected.total"), n(&stats, "ticks"));
    assert_eq!(n(&stats, "withheld"), 0);
}

/// The committed injection-trained checkpoint (the daemon's default weights).
const INJECTED_WEIGHTS: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/weights/cpu-small-injected");

#[test]
fn the_default_checkpoint_injects_only_features_of_its_pinned_llm() {
    let _cores = share_cores();
    let dir = tempfile::tempdir().unwrap();
    let text = std::fs::read_to_string(Path::new(INJECTED_WEIGHTS).join("llm-fingerprint")).unwrap();
    let pinned = text.lines().find(|l| !l.starts_with('#') && !l.trim().is_empty()).unwrap();
    let pinned = u64::from_str_radix(pinned.trim(), 16).unwrap();
    let prefix = unique_prefix("pin");
    let mut world = World::new(&prefix);
    let planner = spawn_planner(dir.path(), "pin", &prefix, &["--weights", INJECTED_WEIGHTS]);
    world.wait_for_planner(&planner);
    let publisher = world.feature_publisher();
    // A feature of other adapters (and one of unknown origin) is not injected...
    for (seq, foreign) in [(30, pinned ^ 1), (31, 0)] {
        transport::publish(&publisher, &feature(seq, foreign)).unwrap();
        for _ in 0..3 {
            assert_eq!(injected(&world.step()), None, "feature {seq} of {foreign:016x} was injected");
        }
    }
    // ...the pinned LLM's is.
    transport::publish(&publisher, &feature(32, pinned)).unwrap();
    let seen = world.step_until(ANSWER_TIMEOUT, |p| injected(p).is_some());
    assert_eq!(injected(seen.last().unwrap()), Some(32));
    drop(publisher);
    let (status, stats) = planner.stop();
    assert!(status.success(), "exit {status}");
    assert!(n(&stats, "not_injected.fingerprint") >= 6, "{stats:#}");
}

#[test]
fn wrong_fingerprint_and_wrong_width_are_not_injected() {
    let _cores = share_cores();
    let dir = tempfile::tempdir().unwrap();
    // Pinned fingerprint: 5 is accepted, 6 is not.
    let prefix = unique_prefix("fp");
    let mut world = World::new(&prefix);
    let planner = spawn_planner(dir.path(), "pinned", &prefix, &["--fresh-weights", "--expected-fingerprint", "5"]);
    world.wait_for_planner(&planner);
    let publisher = world.feature_publisher();
    transport::publish(&publisher, &feature(10, 6)).unwrap();
    for _ in 0..5 {
        assert_eq!(injected(&world.step()), None);
    }
    transport::publish(&publisher, &feature(11, 5)).unwrap();
    let seen = world.step_until(ANSWER_TIMEOUT, |p| injected(p).is_some());
    assert_eq!(injected(seen.last().unwrap()), Some(11));
    drop(publisher);
    let (status, stats) = planner.stop();
    assert!(status.success());
    assert!(n(&stats, "not_injected.fingerprint") >= 5, "{stats:#}");

    // A checkpoint whose network takes 12-wide features (the tiny config) never gets the
    // 256-wide wire feature.
    let ckpt = dir.path().join("tiny");
    std::fs::create_dir(&ckpt).unwrap();
    save_tiny_checkpoint(&ckpt);
    let prefix = unique_prefix("width");
    let mut world = World::new(&prefix);
    let planner = spawn_planner(dir.path(), "narrow", &prefix, &["--weights", ckpt.to_str().unwrap()]);
    world.wait_for_planner(&planner);
    let publisher = world.feature_publisher();
    transport::publish(&publisher, &feature(20, 0)).unwrap();
    for _ in 0..5 {
        assert_eq!(injected(&world.step()), None);
    }
    drop(publisher);
    let (status, stats) = planner.stop();
    assert!(status.success());
    assert!(n(&stats, "not_injected.feature_size") >= 5, "{stats:#}");
    assert_eq!(n(&stats, "injected"), 0);
}

#[test]
fn gameformer_only_weights_never_count_as_injected_not_even_with_zero_gated_blocks() {
    let _cores = share_cores();
    use asyncdriver_model::gameformer::GameFormerConfig;
    let dir = tempfile::tempdir().unwrap();
    // A GameFormer-only checkpoint that takes wire-wide features: without blocks, or with the
    // zero-gated ones `--injection` adds, a feature cannot change its plans.
    let ckpt = dir.path().join("plain");
    std::fs::create_dir(&ckpt).unwrap();
    let cfg = GameFormerConfig {
        injection: false,
        feature_dim: asyncdriver_protocol::dims::FEATURE_DIM,
        ..GameFormerConfig::tiny()
    };
    save_checkpoint(&ckpt, &cfg);
    for (name, extra, blocks) in [("plain", &[][..], false), ("injection", &["--injection"][..], true)] {
        let prefix = unique_prefix(name);
        let mut world = World::new(&prefix);
        let mut args = vec!["--weights", ckpt.to_str().unwrap()];
        args.extend(extra);
        let planner = spawn_planner(dir.path(), name, &prefix, &args);
        world.wait_for_planner(&planner);
        let publisher = world.feature_publisher();
        transport::publish(&publisher, &feature(30, 0)).unwrap();
        // With or without the added (zero-gated) blocks, the feature changes nothing, and no
        // trajectory says it was used.
        for _ in 0..5 {
            let p = world.step();
            assert_eq!(injected(&p), None);
            assert_eq!((p.feature_seq, p.feature_age_us), (0, 0));
        }
        drop(publisher);
        let (status, stats) = planner.stop();
        assert!(status.success(), "exit {status}");
        assert_eq!(stats["network"]["injection"], blocks, "{stats:#}");
        assert_eq!(stats["network"]["max_gate"], 0.0, "{stats:#}");
        assert_eq!(stats["configuration"], "gameformer-only", "{stats:#}");
        assert_eq!(n(&stats, "injected"), 0, "{stats:#}");
        if blocks {
            assert!(n(&stats, "network.injection_initialised") > 0, "{stats:#}");
            assert_eq!(n(&stats, "not_injected.network_has_no_injection"), 0, "{stats:#}");
            assert!(n(&stats, "not_injected.injection_gates_zero") >= 5, "{stats:#}");
        } else {
            assert!(n(&stats, "not_injected.network_has_no_injection") >= 5, "{stats:#}");
        }
    }
}

/// A randomly initialised tiny GameFormer saved as a checkpoint directory.
fn save_tiny_checkpoint(dir: &Path) {
    save_checkpoint(dir, &asyncdriver_model::gameformer::GameFormerConfig::tiny());
}

/// A randomly initialised GameFormer of `cfg` saved as a checkpoint directory.
fn save_checkpoint(dir: &Path, cfg: &asyncdriver_model::gameformer::GameFormerConfig) {
    use asyncdriver_model::gameformer::GameFormer;
    use candle_core::{DType, Device};
    use candle_nn::{VarBuilder, VarMap};
    let vm = VarMap::new();
    GameFormer::load(VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu), cfg).unwrap();
    // Open gates, as a checkpoint trained with injection has them (fresh ones are zero, and a
    // zero gate injects nothing).
    for (name, var) in vm.data().lock().unwrap().iter() {
        if name.ends_with("injection.gate") {
            var.set(&(var.as_tensor().ones_like().unwrap() * 0.5).unwrap()).unwrap();
        }
    }
    vm.save(dir.join("model.safetensors")).unwrap();
    std::fs::write(dir.join("config.json"), serde_json::to_string(cfg).unwrap()).unwrap();
}

#[test]
fn bad_scenes_are_not_answered_and_every_answer_is_valid() {
    let _cores = share_cores();
    let dir = tempfile::tempdir().unwrap();
    let prefix = unique_prefix("badscene");
    let mut world = World::new(&prefix);
    let planner = spawn_planner(dir.path(), "planner", &prefix, &["--fresh-weights"]);
    world.wait_for_planner(&planner);
    let before = world.seq;
    let nan = world.publish(|f| f.ego_speed = f32::NAN);
    assert!(world.answer(nan, Duration::from_millis(300)).is_none());
    let fast = world.publish(|f| f.ego_speed = 1.0e4);
    assert!(world.answer(fast, Duration::from_millis(300)).is_none());
    let far = world.publish(|f| f.ego_agent_past[3][0] = 1.0e9);
    assert!(world.answer(far, Duration::from_millis(300)).is_none());
    for _ in 0..5 {
        world.step();
    }
    let (status, stats) = planner.stop();
    assert!(status.success());
    assert_eq!(n(&stats, "frames.invalid"), 3, "{stats:#}");
    assert_eq!(n(&stats, "withheld"), 0);
    assert_eq!(n(&stats, "published"), n(&stats, "ticks"));
    // Every valid frame after the bad ones was answered, none of the bad ones.
    assert!(n(&stats, "ticks") >= world.seq - before - 3);
}

#[test]
fn missing_and_corrupt_weights_are_one_clear_error() {
    let _cores = share_cores();
    let dir = tempfile::tempdir().unwrap();
    let run = |args: &[&str]| {
        let out = Command::new(PLANNER_BIN)
            .args(["--service-prefix", &unique_prefix("weights")])
            .args(args)
            .env("RUST_LOG", "off")
            .output()
            .unwrap();
        (out.status, String::from_utf8_lossy(&out.stderr).into_owned())
    };
    let missing = dir.path().join("nowhere");
    let (status, err) = run(&["--weights", missing.to_str().unwrap()]);
    assert!(!status.success());
    assert_eq!(err.lines().count(), 1, "{err}");
    assert!(err.contains("not found") && err.contains("nowhere"), "{err}");

    let ckpt = dir.path().join("corrupt");
    std::fs::create_dir(&ckpt).unwrap();
    save_tiny_checkpoint(&ckpt);
    let weights = ckpt.join("model.safetensors");
    let bytes = std::fs::read(&weights).unwrap();
    std::fs::write(&weights, &bytes[..bytes.len() / 3]).unwrap();
    let (status, err) = run(&["--weights", ckpt.to_str().unwrap()]);
    assert!(!status.success());
    assert_eq!(err.lines().count(), 1, "{err}");
    assert!(err.contains("model.safetensors"), "{err}");

    // Without --weights the daemon takes the env override (else the committed weights, which
    // load and run, so they are not exercised here); a missing override names its path.
    let absent = dir.path().join("absent-default");
    let out = Command::new(PLANNER_BIN)
        .args(["--service-prefix", &unique_prefix("weights-env")])
        .env("RUST_LOG", "off")
        .env("ASYNCDRIVER_PLANNER_WEIGHTS", &absent)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(err.contains("absent-default") && err.contains("model.safetensors"), "{err}");
}

/// Per-scenario bridge statistics of `serve --stats-out`, summed.
fn bridge_totals(path: &Path) -> (u64, u64, u64, u64) {
    let rows: Vec<Value> = serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap();
    rows.iter().fold((0, 0, 0, 0), |(f, a, m, absent), r| {
        let b = &r["bridge"];
        (
            f + n(b, "frames_published"),
            a + n(b, "answers_used"),
            m + n(b, "misses"),
            absent + n(b, "misses_planner_absent"),
        )
    })
}

fn spawn_bridge(dir: &Path, prefix: &str, scenarios: &[&str], extra: &[&str]) -> (Child, PathBuf) {
    let stats = dir.join("bridge-stats.json");
    let log = std::fs::File::create(dir.join("bridge.log")).unwrap();
    let mut cmd = Command::new(sim_bin());
    cmd.args(["serve", "--mode", "lock-step", "--service-prefix", prefix, "--connect-timeout-s", "60", "--stats-out"])
        .arg(&stats)
        .args(extra);
    for s in scenarios {
        cmd.args(["--scenario", s]);
    }
    let child = cmd.stdin(Stdio::null()).stdout(log.try_clone().unwrap()).stderr(log).spawn().expect("bridge starts");
    (child, stats)
}

fn wait_exit(child: &mut Child, timeout: Duration, what: &str) -> ExitStatus {
    let start = Instant::now();
    while start.elapsed() < timeout {
        if let Some(s) = child.try_wait().unwrap() {
            return s;
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    child.kill().ok();
    panic!("{what} did not finish in {timeout:?}");
}

#[test]
fn bridge_run_completes_without_misses() {
    let _cores = share_cores();
    let dir = tempfile::tempdir().unwrap();
    let prefix = unique_prefix("bridge");
    let planner = spawn_planner(dir.path(), "planner", &prefix, &["--fresh-weights", "--mode", "lock-step"]);
    // A long deadline: the point is that every frame is answered, not how fast.
    let (mut bridge, stats) =
        spawn_bridge(dir.path(), &prefix, &["0:1", "3:2"], &["--iterations", "40", "--deadline-ms", "5000"]);
    let status = wait_exit(&mut bridge, Duration::from_secs(300), "the bridge");
    let log = std::fs::read_to_string(dir.path().join("bridge.log")).unwrap_or_default();
    assert!(status.success(), "bridge failed: {log}\nplanner:\n{}", planner.log_text());
    let (frames, used, misses, _) = bridge_totals(&stats);
    assert!(frames >= 2 * 38, "{frames} frames");
    assert_eq!((misses, used), (0, frames), "bridge log:\n{log}");
    let (status, pstats) = planner.stop();
    assert!(status.success());
    assert_eq!(n(&pstats, "published"), frames);
    assert_eq!(n(&pstats, "ticks"), frames);
    assert_eq!(n(&pstats, "frames.invalid"), 0);
}

#[test]
fn killed_planner_costs_misses_and_a_restarted_one_resumes() {
    let _cores = share_cores();
    let dir = tempfile::tempdir().unwrap();
    let prefix = unique_prefix("kill");
    let first = spawn_planner(dir.path(), "first", &prefix, &["--fresh-weights"]);
    let (mut bridge, stats) = spawn_bridge(dir.path(), &prefix, &["0:1", "3:2"], &["--deadline-ms", "2000"]);
    // Watch the bridge's frames and the planner's answers.
    let node = NodeBuilder::new().create::<ipc::Service>().unwrap();
    let mut scenes = NewestValue::<_, SceneFrame>::open(&node, &Topic::Scene.service_name(&prefix)).unwrap();
    let mut plans = NewestValue::<_, PlannedTrajectory>::open(&node, &Topic::Trajectory.service_name(&prefix)).unwrap();
    let wait_for = |what: &str, cond: &mut dyn FnMut() -> bool| {
        let start = Instant::now();
        while !cond() {
            assert!(start.elapsed() < CONNECT_TIMEOUT, "timed out waiting for {what}");
            std::thread::sleep(Duration::from_millis(2));
        }
    };
    wait_for("10 answers", &mut || {
        plans.poll().unwrap();
        plans.latest().is_some_and(|p| p.seq >= 10)
    });
    let mut first = first;
    first.child.kill().unwrap(); // SIGKILL: no cleanup, no statistics
    first.child.wait().unwrap();
    // Frames keep coming without answers: the bridge is counting misses.
    scenes.poll().unwrap();
    let at_kill = scenes.latest().map_or(0, |f| f.seq);
    wait_for("3 frames without a planner", &mut || {
        scenes.poll().unwrap();
        scenes.latest().is_some_and(|f| f.seq >= at_kill + 3)
    });
    let second = spawn_planner(dir.path(), "second", &prefix, &["--fresh-weights"]);
    let status = wait_exit(&mut bridge, Duration::from_secs(300), "the bridge");
    let log = std::fs::read_to_string(dir.path().join("bridge.log")).unwrap_or_default();
    assert!(status.success(), "bridge failed: {log}");
    let (frames, used, misses, absent) = bridge_totals(&stats);
    assert!(misses >= 2 && absent >= 2, "misses {misses}, absent {absent}; {log}");
    assert_eq!(used + misses, frames);
    let (status, pstats) = second.stop();
    assert!(status.success());
    let resumed = n(&pstats, "published");
    assert!(resumed > 0, "the restarted planner answered nothing");
    assert!(used >= 10, "used {used}");
}

#[test]
fn real_time_slots_lock_onto_the_frames_phase() {
    let _cores = cores_alone();
    // A bridge at the planner's rate: with the phase lock each frame is planned soon after
    // it is published and answered before the next one, whatever the start phase, and again
    // after a pause.
    let dir = tempfile::tempdir().unwrap();
    let prefix = unique_prefix("phase");
    let mut world = World::new(&prefix);
    let planner = spawn_planner(dir.path(), "planner", &prefix, &["--fresh-weights", "--mode", "real-time"]);
    world.wait_for_planner(&planner);
    // `frames` frames at 10 Hz from `start`; per frame the answer's wait for its slot (µs), if
    // the answer came within the frame's period.
    let period = Duration::from_millis(100);
    let mut publish_at_10_hz = |start: Instant, frames: u32| -> Vec<Option<u32>> {
        (0..frames)
            .map(|k| {
                let at = start + period * k;
                std::thread::sleep(at.saturating_duration_since(Instant::now()));
                let seq = world.publish(|_| {});
                let answer = world.answer(seq, (at + period).saturating_duration_since(Instant::now()));
                answer.map(|p| p.timing.scene_wait_us)
            })
            .collect()
    };
    let answered = publish_at_10_hz(Instant::now() + Duration::from_millis(37), 30);
    // A pause (as between two scenarios), then frames at another phase: the first one is
    // planned on arrival, not at a slot of the old phase.
    std::thread::sleep(Duration::from_millis(430));
    let after_pause = publish_at_10_hz(Instant::now(), 5);
    let (status, stats) = planner.stop();
    assert!(status.success());
    assert!(n(&stats, "real_time.phase_shifts") >= 2, "{stats:#}");
    assert!(n(&stats, "real_time.idle_slots") >= 3, "{stats:#}");
    // The first frame after the pause opens a slot at once: answered within its period after a
    // few milliseconds at most (an old-phase slot would make it wait up to 100 ms).
    assert!(after_pause[0].is_some_and(|wait| wait <= 30_000), "first frame after the pause: {after_pause:?}");
    // After the first few frames (the lock needs one frame), nearly every frame is answered
    // within its period, having waited a few milliseconds for its slot at most. The allowance
    // (4 of 29) covers a debug build sharing two cores with the other tests of this binary;
    // without the lock most frames would wait for a slot of the wrong phase.
    let late: Vec<_> =
        answered[5..].iter().chain(&after_pause[1..]).filter(|a| a.is_none_or(|wait| wait > 30_000)).collect();
    assert!(late.len() <= 4, "late or unanswered: {late:?} of {answered:?} then {after_pause:?}");
}

#[test]
fn the_stop_guard_holds_an_operator_stop_until_resume() {
    let _cores = share_cores();
    let dir = tempfile::tempdir().unwrap();
    let prefix = unique_prefix("guard");
    let mut world = World::new(&prefix);
    world.frame.ego_speed = 10.0;
    world.frame.ego_velocity = [10.0, 0.0];
    let planner = spawn_planner(dir.path(), "planner", &prefix, &["--fresh-weights", "--stop-guard"]);
    world.wait_for_planner(&planner);
    let queue = QueuePublisher::<_, InstructionCommand>::open(
        &world.node,
        &Topic::Instruction.service_name(&prefix),
        QUEUE_SEND_TIMEOUT,
    )
    .unwrap();
    let send = |world: &World, seq, kind| {
        let cmd = InstructionCommand::new(seq, now_us(), kind, None, 0.0, None).unwrap();
        queue.send(&cmd).unwrap();
        let acked = queue.wait_for_acks(&world.node, seq, ANSWER_TIMEOUT, Duration::from_millis(2)).unwrap();
        assert!(matches!(acked, AckOutcome::Acknowledged(1)), "{acked:?}; log:\n{}", planner.log_text());
    };
    send(&world, 1, InstructionKind::Stop);
    // Whatever the (random) network plans, every answer while the stop holds slows towards rest.
    for _ in 0..5 {
        let p = world.step();
        assert!(!StopGuard::plan_ignores_stop(&p.poses, world.frame.ego_speed), "{:?}", &p.poses[..5]);
    }
    send(&world, 2, InstructionKind::Resume);
    for _ in 0..3 {
        world.step();
    }
    let (status, stats) = planner.stop();
    assert!(status.success());
    assert_eq!((n(&stats, "stop_guard.commands"), n(&stats, "stop_guard.stops")), (2, 1), "{stats:#}");
    // Only the 5 frames planned while the stop held can have been replaced.
    assert!(n(&stats, "stop_guard.overrides") <= 5, "{stats:#}");
    assert!(stats["stop_guard"]["enabled"].as_bool().unwrap());
}
