//! The `asyncdriver-llm` binary as other processes see it: this test process publishes
//! `SceneFrame`s and reads `InstructionFeature`s over iceoryx2, the operator tool sends
//! commands, and the daemon runs on the real default model (small `--map-tokens`, fresh
//! adapters, so that a feature takes well under a second).
//!
//! `asyncdriver-ctl` is another package's binary: it is taken from the same target directory
//! as this test (`cargo test --workspace` builds it; alone, run `cargo build -p asyncdriver-ctl`).

use asyncdriver_llm::instructions::InstructionState;
use asyncdriver_model::llm::model_path;
use asyncdriver_model::multimodal::synthetic::synthetic_frame;
use asyncdriver_protocol::clock::unix_time_us as unix_us;
use asyncdriver_protocol::services::Topic;
use asyncdriver_protocol::transport::{
    self, MessagePublisher, NewestValue, QUEUE_SEND_TIMEOUT, QueuePublisher, TransportError, Update,
};
use asyncdriver_protocol::{InstructionCommand, InstructionFeature, InstructionKind, RoutePoint, SceneFrame};
use iceoryx2::node::Node;
use iceoryx2::prelude::{NodeBuilder, ipc};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::time::{Duration, Instant};

/// Generous: a loaded 2-core CI box runs the suite in parallel with this.
const FEATURE_TIMEOUT: Duration = Duration::from_secs(180);

fn unique_prefix(tag: &str) -> String {
    format!("llmd-test-{tag}-{}-{}", std::process::id(), unix_us())
}

/// The real default model, or `None` where the policy allows skipping.
fn model() -> Option<PathBuf> {
    model_path::model_for_tests().unwrap_or_else(|e| panic!("{e}"))
}

fn scratch_dir(tag: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(unique_prefix(tag));
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

/// `asyncdriver-ctl` from this test's target directory.
fn ctl_exe() -> PathBuf {
    let exe = std::env::current_exe().unwrap();
    // target/<profile>/deps/<test> → target/<profile>/asyncdriver-ctl
    let dir = exe.parent().and_then(Path::parent).unwrap();
    let ctl = dir.join(format!("asyncdriver-ctl{}", std::env::consts::EXE_SUFFIX));
    assert!(
        ctl.is_file(),
        "{} is missing: run `cargo build -p asyncdriver-ctl` (or cargo test --workspace)",
        ctl.display()
    );
    ctl
}

/// A valid scene with a straight 60 m reference path.
fn scene(seq: u64, tick: u64) -> Box<SceneFrame> {
    let mut f = synthetic_frame(seq, 3, 4, 0);
    for k in 0..60 {
        f.reference_path[k] = RoutePoint { x: k as f32, speed_limit: 13.9, ..RoutePoint::ZERO };
    }
    f.reference_path_len = 60;
    f.flags |= asyncdriver_protocol::scene_flags::HAS_REFERENCE_PATH;
    f.seq = seq;
    f.tick = tick;
    f.sim_time_us = tick * 100_000;
    f.timestamp_us = unix_us();
    f.validate().unwrap();
    f
}

struct DaemonProcess {
    child: Child,
    stderr: PathBuf,
    stats: PathBuf,
}

impl DaemonProcess {
    fn spawn(prefix: &str, model: &Path, dir: &Path, tag: &str, extra: &[&str]) -> Self {
        let stderr = dir.join(format!("{tag}.stderr"));
        let stats = dir.join(format!("{tag}-stats.json"));
        let child = Command::new(env!("CARGO_BIN_EXE_asyncdriver-llm"))
            .args(["--service-prefix", prefix, "--fresh-adapters", "--map-tokens", "4", "--min-period-ms", "0"])
            .args(["--poll-ms", "5", "--log-format", "json", "--model"])
            .arg(model)
            .arg("--stats-out")
            .arg(&stats)
            .args(extra)
            .env("RUST_LOG", "info")
            .stdout(Stdio::null())
            .stderr(std::fs::File::create(&stderr).unwrap())
            .spawn()
            .expect("start asyncdriver-llm");
        Self { child, stderr, stats }
    }

    fn log(&self) -> String {
        std::fs::read_to_string(&self.stderr).unwrap_or_default()
    }

    /// SIGTERM, then the exit status (the test fails after 60 s).
    fn terminate(&mut self) -> ExitStatus {
        let ok = Command::new("kill").args(["-TERM", &self.child.id().to_string()]).status().unwrap();
        assert!(ok.success());
        let deadline = Instant::now() + Duration::from_secs(60);
        loop {
            if let Some(status) = self.child.try_wait().unwrap() {
                return status;
            }
            assert!(Instant::now() < deadline, "no exit 60 s after SIGTERM; log:\n{}", self.log());
            std::thread::sleep(Duration::from_millis(20));
        }
    }

    fn stats_json(&self) -> serde_json::Value {
        let text = std::fs::read_to_string(&self.stats)
            .unwrap_or_else(|e| panic!("stats file {}: {e}; log:\n{}", self.stats.display(), self.log()));
        serde_json::from_str(&text).unwrap()
    }
}

impl Drop for DaemonProcess {
    fn drop(&mut self) {
        if self.child.try_wait().ok().flatten().is_none() {
            let _ = self.child.kill();
            let _ = self.child.wait();
        }
    }
}

/// The test's side of the wire: a scene publisher and a feature subscriber.
struct World {
    node: Node<ipc::Service>,
    prefix: String,
    scenes: MessagePublisher<ipc::Service, SceneFrame>,
    features: NewestValue<ipc::Service, InstructionFeature>,
    next_scene: u64,
}

impl World {
    fn new(prefix: &str) -> Self {
        let node = NodeBuilder::new().create::<ipc::Service>().unwrap();
        let scenes = transport::open_publisher(&node, &Topic::Scene.service_name(prefix)).unwrap();
        let features = NewestValue::open(&node, &Topic::Feature.service_name(prefix)).unwrap();
        Self { node, prefix: prefix.to_string(), scenes, features, next_scene: 1 }
    }

    fn publish_scene(&mut self) -> u64 {
        let seq = self.next_scene;
        self.next_scene += 1;
        transport::publish(&self.scenes, &scene(seq, seq - 1)).unwrap();
        seq
    }

    /// Publishes a scene every 100 ms until a feature satisfying `want` arrives.
    fn wait_feature(
        &mut self,
        daemon: &DaemonProcess,
        want: impl Fn(&InstructionFeature) -> bool,
    ) -> InstructionFeature {
        self.wait_feature_with(daemon, true, want)
    }

    /// Waits for a feature satisfying `want`, publishing scenes meanwhile if `republish`.
    fn wait_feature_with(
        &mut self,
        daemon: &DaemonProcess,
        republish: bool,
        want: impl Fn(&InstructionFeature) -> bool,
    ) -> InstructionFeature {
        let deadline = Instant::now() + FEATURE_TIMEOUT;
        let mut last_scene = Instant::now() - Duration::from_secs(1);
        loop {
            if republish && last_scene.elapsed() >= Duration::from_millis(100) {
                self.publish_scene();
                last_scene = Instant::now();
            }
            if self.features.poll().unwrap() == Update::New {
                let f = *self.features.latest().unwrap();
                f.validate().unwrap();
                if want(&f) {
                    return f;
                }
            }
            assert!(Instant::now() < deadline, "no matching feature in {FEATURE_TIMEOUT:?}; log:\n{}", daemon.log());
            std::thread::sleep(Duration::from_millis(5));
        }
    }

    /// `asyncdriver-ctl --prefix P ARGS…`: (exit status, stdout, stderr).
    fn ctl(&self, args: &[&str]) -> (ExitStatus, String, String) {
        let out = Command::new(ctl_exe()).arg("--prefix").arg(&self.prefix).args(args).output().unwrap();
        (
            out.status,
            String::from_utf8_lossy(&out.stdout).into_owned(),
            String::from_utf8_lossy(&out.stderr).into_owned(),
        )
    }
}

fn text(f: &InstructionFeature) -> &str {
    f.instruction_text.as_str("instruction_text").unwrap()
}

#[test]
fn stop_from_ctl_reaches_the_next_feature_and_sigterm_exits_cleanly() {
    let Some(model) = model() else { return };
    let prefix = unique_prefix("e2e");
    let dir = scratch_dir("e2e");
    let mut world = World::new(&prefix);
    let mut daemon = DaemonProcess::spawn(&prefix, &model, &dir, "e2e", &[]);

    let first = world.wait_feature(&daemon, |_| true);
    assert_eq!(text(&first), "go straight in 29.7 meters.");
    assert_eq!(first.applied_command_seq, 0);
    assert!(first.source_scene_seq >= 1 && first.model_fingerprint != 0);
    assert!(first.model_name.as_str("model_name").unwrap().contains("fresh-0"), "{:?}", first.model_name);
    assert!(first.has_alignment());

    let (status, stdout, stderr) = world.ctl(&["instruct", "stop", "--wait", "120"]);
    assert!(status.success(), "ctl failed: {status} {stderr}");
    let seq: u64 = stdout.trim().parse().unwrap_or_else(|_| panic!("ctl printed {stdout:?}"));
    let stopped = world.wait_feature(&daemon, |f| f.applied_command_seq == seq);
    assert_eq!(text(&stopped), "stop.");
    assert!(stopped.seq > first.seq, "{} after {}", stopped.seq, first.seq);
    assert!(stopped.llm_start_us >= first.timestamp_us);

    let status = daemon.terminate();
    assert!(status.success(), "SIGTERM must end in exit 0, got {status}; log:\n{}", daemon.log());
    let stats = daemon.stats_json();
    assert!(stats["features_published"].as_u64().unwrap() >= 2, "{stats}");
    assert_eq!(stats["instructions"]["received"], 1);
    assert_eq!(stats["fresh_adapters"], 1);
    assert!(stats["compute_ms"]["p50"].as_f64().unwrap() > 0.0, "{stats}");
    assert!(stats["feature_age_ms"]["count"].as_u64().unwrap() >= 2);
    let log = daemon.log();
    assert!(log.lines().all(|l| l.starts_with('{')), "--log-format json: one object per line:\n{log}");
    assert!(log.contains("UNTRAINED"), "fresh adapters are logged as a warning");
    assert!(!log.contains("panicked"));
}

#[test]
fn sigkill_then_restart_leaves_the_subscriber_working() {
    let Some(model) = model() else { return };
    let prefix = unique_prefix("kill");
    let dir = scratch_dir("kill");
    let mut world = World::new(&prefix);
    let mut first = DaemonProcess::spawn(&prefix, &model, &dir, "first", &[]);
    let before = world.wait_feature(&first, |_| true);
    first.child.kill().unwrap(); // SIGKILL: no cleanup
    first.child.wait().unwrap();
    let killed_at = unix_us();
    assert!(world.features.latest().is_some(), "the subscriber keeps its copy");

    let mut second = DaemonProcess::spawn(&prefix, &model, &dir, "second", &[]);
    let after = world.wait_feature(&second, |f| f.llm_start_us > killed_at);
    assert_eq!(after.model_fingerprint, before.model_fingerprint);
    assert!(after.source_scene_seq > before.source_scene_seq);
    assert_eq!(world.features.publishers(), 1, "the killed daemon's port was cleaned up");
    assert!(second.terminate().success(), "log:\n{}", second.log());
}

#[test]
fn bad_scenes_command_floods_and_oversize_text_never_stop_the_daemon() {
    let Some(model) = model() else { return };
    let prefix = unique_prefix("bad");
    let dir = scratch_dir("bad");
    let mut world = World::new(&prefix);
    let mut daemon = DaemonProcess::spawn(&prefix, &model, &dir, "bad", &[]);
    world.wait_feature(&daemon, |_| true);

    // Let the daemon catch up and go idle (nothing pending), so that it reads the NaN scene.
    let last = world.publish_scene();
    world.wait_feature_with(&daemon, false, |f| f.source_scene_seq == last);
    // NaN in a scene: skipped and counted, the next valid scene is computed.
    let mut nan = scene(world.next_scene, 0);
    nan.ego_speed = f32::NAN;
    let until = Instant::now() + Duration::from_secs(1);
    while Instant::now() < until {
        transport::publish(&world.scenes, &nan).unwrap();
        std::thread::sleep(Duration::from_millis(20));
    }
    let valid = world.publish_scene();
    world.wait_feature(&daemon, |f| f.source_scene_seq >= valid);

    // Oversize free text: ctl refuses it, nothing is published.
    let long = "x".repeat(asyncdriver_protocol::dims::COMMAND_TEXT_BYTES + 1);
    let (status, stdout, stderr) = world.ctl(&["instruct", "say", &long]);
    assert!(!status.success() && stdout.is_empty(), "{status} {stdout:?}");
    assert!(stderr.contains("256"), "{stderr}");

    // A flood of 1000 commands: every one is consumed or counted as undeliverable here.
    let queue = QueuePublisher::<_, InstructionCommand>::open(
        &world.node,
        &Topic::Instruction.service_name(&prefix),
        QUEUE_SEND_TIMEOUT,
    )
    .unwrap();
    let kinds = [InstructionKind::TurnLeft, InstructionKind::Stop, InstructionKind::Resume, InstructionKind::Say];
    let (mut delivered, mut undeliverable, mut last_delivered) = (0u64, 0u64, 0u64);
    // The daemon's rules replayed on what it received: the same routing scene, then every
    // delivered command in order. Its text is what the feature must carry, whichever commands the
    // queue refused under the flood.
    let mut expected = InstructionState::new();
    expected.set_scene(&scene(valid, valid - 1));
    let mut delivered_seqs = Vec::new();
    for seq in 1..=1000u64 {
        let kind = kinds[seq as usize % kinds.len()];
        let words = format!("flood message {seq}");
        let cmd = InstructionCommand::new(
            seq,
            unix_us(),
            kind,
            kind.takes_distance().then_some(20.0),
            0.0,
            (kind == InstructionKind::Say).then_some(words.as_str()),
        )
        .unwrap();
        match queue.send(&cmd) {
            Ok(1) => {
                delivered += 1;
                last_delivered = seq;
                delivered_seqs.push(seq);
                expected.apply(&cmd, unix_us());
            }
            Ok(_) | Err(TransportError::Undeliverable { .. }) => undeliverable += 1,
            Err(e) => panic!("{e}"),
        }
    }
    eprintln!("flood: {delivered} delivered, {undeliverable} undeliverable, last delivered {last_delivered}");
    assert_eq!(delivered + undeliverable, 1000);
    assert!(delivered > 0, "the queue refused every command of the flood");
    let acked = queue.wait_for_acks(&world.node, last_delivered, FEATURE_TIMEOUT, Duration::from_millis(5)).unwrap();
    assert!(matches!(acked, transport::AckOutcome::Acknowledged(1)), "{acked:?}; log:\n{}", daemon.log());
    let flooded = world.wait_feature(&daemon, |f| f.applied_command_seq == last_delivered);
    assert_eq!(expected.last_applied_seq(), last_delivered);
    assert_eq!(text(&flooded), expected.text(), "after {delivered} delivered commands");
    // The same from the documented table alone: a stop (newer than the last resume) replaces
    // everything but the words, else the newest turn replaces the routing text; the newest `say`
    // goes at the end.
    let newest = |kind: InstructionKind| {
        delivered_seqs.iter().rev().copied().find(|&seq| kinds[seq as usize % kinds.len()] == kind)
    };
    let stopped = newest(InstructionKind::Stop) > newest(InstructionKind::Resume);
    let head = if stopped {
        "stop."
    } else if newest(InstructionKind::TurnLeft).is_some() {
        "turn left in 20.0 meters."
    } else {
        "go straight in 29.7 meters."
    };
    let documented = match newest(InstructionKind::Say) {
        Some(seq) => format!("{head} flood message {seq}"),
        None => head.to_string(),
    };
    assert_eq!(text(&flooded), documented);

    assert!(daemon.terminate().success(), "log:\n{}", daemon.log());
    let stats = daemon.stats_json();
    assert!(stats["scenes"]["skipped_invalid"].as_u64().unwrap() >= 1, "{stats}");
    assert_eq!(stats["instructions"]["received"].as_u64().unwrap(), delivered, "{stats}");
    assert!(stats["instructions"]["gaps"].as_u64().unwrap() <= undeliverable, "{stats}");
    assert!(!daemon.log().contains("panicked"));
}

/// Runs the daemon on `model` and expects a non-zero exit with one clear line naming `needle`.
fn expect_load_failure(model: &Path, dir: &Path, tag: &str, needle: &str) {
    let prefix = unique_prefix(tag);
    let mut daemon = DaemonProcess::spawn(&prefix, model, dir, tag, &["--log-format", "text"]);
    let status = daemon.child.wait().unwrap();
    let log = daemon.log();
    assert_eq!(status.code(), Some(1), "{tag}: {status}; log:\n{log}");
    let errors: Vec<&str> = log.lines().filter(|l| l.starts_with("asyncdriver-llm:")).collect();
    assert_eq!(errors.len(), 1, "{tag}: one error line:\n{log}");
    assert!(errors[0].contains(needle), "{tag}: {:?} lacks {needle:?}", errors[0]);
    assert!(!log.contains("panicked"), "{tag}:\n{log}");
    assert!(!log.contains("ready for scenes"), "{tag}: must fail before READY:\n{log}");
}

#[test]
fn missing_truncated_and_foreign_model_files_fail_before_ready() {
    let Some(model) = model() else { return };
    let dir = scratch_dir("models");
    expect_load_failure(&dir.join("nope.gguf"), &dir, "missing", "does not exist");

    let bytes = std::fs::read(&model).unwrap();
    let truncated = dir.join("truncated.gguf");
    std::fs::write(&truncated, &bytes[..bytes.len() / 3]).unwrap();
    expect_load_failure(&truncated, &dir, "truncated", "truncated.gguf");

    let foreign = dir.join("not-a-model.gguf");
    std::fs::write(&foreign, b"this is a text file, not GGUF\n".repeat(100)).unwrap();
    expect_load_failure(&foreign, &dir, "foreign", "not-a-model.gguf");
}

#[test]
fn without_an_adapter_choice_the_committed_checkpoint_is_loaded_and_a_missing_one_is_named() {
    let Some(model) = model() else { return };
    let dir = scratch_dir("default-checkpoint");
    let empty = dir.join("no-checkpoint");
    std::fs::create_dir_all(&empty).unwrap();
    let stderr = dir.join("missing.stderr");
    let status = Command::new(env!("CARGO_BIN_EXE_asyncdriver-llm"))
        .args(["--service-prefix", &unique_prefix("nockpt"), "--log-format", "text", "--model"])
        .arg(&model)
        .env("ASYNCDRIVER_LLM_WEIGHTS", &empty)
        .stdout(Stdio::null())
        .stderr(std::fs::File::create(&stderr).unwrap())
        .status()
        .unwrap();
    let log = std::fs::read_to_string(&stderr).unwrap();
    assert_eq!(status.code(), Some(1), "{log}");
    let errors: Vec<&str> = log.lines().filter(|l| l.starts_with("asyncdriver-llm:")).collect();
    assert_eq!(errors.len(), 1, "one error line:\n{log}");
    // The error names the missing file of the checkpoint (the LoRA factors are read first).
    assert!(errors[0].contains("no-checkpoint/") && errors[0].contains(".safetensors"), "{}", errors[0]);
    assert!(!log.contains("panicked"), "{log}");
    let out = Command::new(env!("CARGO_BIN_EXE_asyncdriver-llm"))
        .args(["--fresh-adapters", "--map-tokens", "999"])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2), "{}", String::from_utf8_lossy(&out.stderr));
}
