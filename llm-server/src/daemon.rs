//! The daemon loop: newest scene + operator commands → [`InstructionFeature`]s.
//!
//! One pass: sleep through [`wait_or_shutdown`] (SIGTERM/SIGINT end the loop), send the
//! systemd watchdog ping, take the newest scene, drain the command queue, expire TTLs, then
//! compute and publish if the [`Scheduler`] says so. Everything runs on the calling thread;
//! the only blocking call is the engine's computation.
//!
//! Feature sequence numbers start at 1 in every process: a consumer recognises a restarted
//! daemon by the publish times, not by `seq` (the newest-value subscriber hands it over as a
//! new sample either way).

use crate::engine::{EngineError, FeatureEngine};
use crate::instructions::{Applied, InstructionState, Refusal};
use crate::schedule::{SceneSignature, SceneStamp, ScheduleConfig, Scheduler, Trigger};
use crate::stats::DaemonStats;
use asyncdriver_protocol::FixedText;
use asyncdriver_protocol::services::Topic;
use asyncdriver_protocol::transport::{
    self, MessagePublisher, NewestValue, QueueReceiver, TransportError, Update, Wait, wait_or_shutdown,
};
use asyncdriver_protocol::{InstructionCommand, InstructionFeature, SceneFrame, feature_flags};
use iceoryx2::node::Node;
use iceoryx2::service::Service;
use std::time::{Duration, Instant};

/// Longest sleep of one loop pass: the systemd watchdog is pinged at least this often while
/// idle (WatchdogSec is 15 s; the contract asks for ≤ 1 s).
pub const DEFAULT_POLL: Duration = Duration::from_millis(10);

/// Log the first invalid scene and then every this many, not each one.
const INVALID_LOG_EVERY: u64 = 100;

pub use asyncdriver_protocol::unix_time_us;

/// Knobs of the loop.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LoopConfig {
    /// When features are computed.
    pub schedule: ScheduleConfig,
    /// Longest sleep of one pass (≤ 1 s).
    pub poll: Duration,
    /// Stop after publishing this many features (tests, measurements); `None` = until SIGTERM.
    pub max_features: Option<u64>,
}

impl Default for LoopConfig {
    fn default() -> Self {
        Self { schedule: ScheduleConfig::default(), poll: DEFAULT_POLL, max_features: None }
    }
}

/// Sends `WATCHDOG=1`/`READY=1` to systemd; a no-op without `NOTIFY_SOCKET`.
pub fn notify_systemd(state: &[sd_notify::NotifyState]) {
    if let Err(e) = sd_notify::notify(false, state) {
        tracing::debug!(error = %e, "sd_notify failed");
    }
}

/// The daemon's ports, state and counters.
pub struct Daemon<S: Service, E: FeatureEngine> {
    node: Node<S>,
    scenes: NewestValue<S, SceneFrame>,
    commands: QueueReceiver<S, InstructionCommand>,
    features: MessagePublisher<S, InstructionFeature>,
    engine: E,
    cfg: LoopConfig,
    state: InstructionState,
    scheduler: Scheduler,
    /// The scene features are computed on (the newest accepted one).
    current: Option<Box<SceneFrame>>,
    next_seq: u64,
    stats: DaemonStats,
    /// Reused for every publish (1.7 KB).
    out: Box<InstructionFeature>,
}

impl<S: Service, E: FeatureEngine> Daemon<S, E> {
    /// Opens the scene subscriber, the command queue and the feature publisher under `prefix`.
    pub fn open(node: Node<S>, prefix: &str, engine: E, cfg: LoopConfig) -> Result<Self, TransportError> {
        let scenes = NewestValue::open(&node, &Topic::Scene.service_name(prefix))?;
        let commands = QueueReceiver::open(&node, &Topic::Instruction.service_name(prefix))?;
        let features = transport::open_publisher(&node, &Topic::Feature.service_name(prefix))?;
        let stats = DaemonStats {
            model_fingerprint: engine.fingerprint(),
            model_name: engine.name().to_string(),
            ..Default::default()
        };
        Ok(Self {
            node,
            scenes,
            commands,
            features,
            engine,
            cfg,
            state: InstructionState::new(),
            scheduler: Scheduler::new(cfg.schedule),
            current: None,
            next_seq: 1,
            stats,
            out: Box::new(InstructionFeature::zeroed()),
        })
    }

    /// Marks the stats as coming from freshly initialised adapters.
    pub fn set_fresh_adapters(&mut self, fresh: bool) {
        self.stats.fresh_adapters = fresh;
    }

    /// Runs until SIGTERM/SIGINT (or `max_features`).
    pub fn run(&mut self) {
        let mut sleep = Duration::ZERO;
        loop {
            notify_systemd(&[sd_notify::NotifyState::Watchdog]);
            if wait_or_shutdown(&self.node, sleep) == Wait::Shutdown {
                tracing::info!("termination requested");
                return;
            }
            let now = Instant::now();
            self.take_scene();
            self.take_commands();
            if let Some(trigger) = self.scheduler.decide(now) {
                self.compute_and_publish(trigger);
                if self.cfg.max_features.is_some_and(|n| self.stats.features_published >= n) {
                    return;
                }
            }
            let due = self.scheduler.time_to_due(Instant::now()).unwrap_or(self.cfg.poll);
            sleep = due.min(self.cfg.poll);
        }
    }

    fn take_scene(&mut self) {
        match self.scenes.poll() {
            Ok(Update::New) => {
                let Some(frame) = self.scenes.latest() else { return };
                if !self.scheduler.on_scene(SceneStamp::of(frame)) {
                    tracing::debug!(seq = frame.seq, "stale scene skipped");
                    return;
                }
                if let Some(thresholds) = self.scheduler.config().event {
                    self.scheduler.on_scene_signature(SceneSignature::of(frame, &thresholds));
                }
                if let Some(r) = self.state.set_scene(frame) {
                    log_refusal(&r);
                }
                match &mut self.current {
                    Some(kept) => **kept = *frame,
                    None => self.current = Some(Box::new(*frame)),
                }
            }
            Ok(Update::Invalid(e)) => {
                self.scheduler.note_invalid();
                let n = self.scheduler.skips().invalid;
                if n == 1 || n.is_multiple_of(INVALID_LOG_EVERY) {
                    tracing::warn!(error = %e, invalid_so_far = n, "invalid scene skipped");
                }
            }
            Ok(Update::Unchanged) => {}
            Err(e) => {
                self.stats.transport_errors += 1;
                tracing::warn!(error = %e, "receiving scenes failed");
            }
        }
    }

    fn take_commands(&mut self) {
        let now_us = unix_time_us();
        let mut changed = false;
        let state = &mut self.state;
        let drained = self.commands.drain(|cmd| {
            let applied = state.apply(&cmd, now_us);
            tracing::info!(seq = cmd.seq, kind = cmd.kind().map_or("?", |k| k.name()), ?applied, "operator command");
            changed |= applied == Applied::Changed;
        });
        if let Err(e) = drained {
            self.stats.transport_errors += 1;
            tracing::warn!(error = %e, "receiving operator commands failed");
        }
        if self.state.expire(now_us) {
            tracing::info!("an operator command's time-to-live ran out");
            changed = true;
        }
        // A new manoeuvre is checked against the newest scene at once, not only at the next one.
        if let Some(r) = self.current.as_deref().and_then(|frame| self.state.check_manoeuvre(frame)) {
            log_refusal(&r);
            changed = true;
        }
        if changed {
            self.scheduler.on_instruction_change();
        }
    }

    fn compute_and_publish(&mut self, trigger: Trigger) {
        let Some(frame) = self.current.as_deref() else { return };
        let stamp = SceneStamp::of(frame);
        let text = self.state.text_for_feature();
        let _span = tracing::info_span!("feature", trigger = trigger.name(), scene_seq = stamp.seq, tick = stamp.tick)
            .entered();
        let started = Instant::now();
        let llm_start_us = unix_time_us();
        self.scheduler.computed(stamp, started);
        match trigger {
            Trigger::NewScene => self.stats.triggered_new_scene += 1,
            Trigger::InstructionChange => self.stats.triggered_instruction_change += 1,
            Trigger::FrameInterval => self.stats.triggered_frame_interval += 1,
            Trigger::SceneChange => self.stats.triggered_scene_change += 1,
            Trigger::KeepAlive => self.stats.triggered_keep_alive += 1,
        }
        let output = match self.engine.compute(frame, &text) {
            Ok(o) => o,
            Err(EngineError::Instruction(reason)) => {
                tracing::warn!(%reason, "the model refused the instruction text");
                if self.state.reject_free_text() {
                    // Retry at once without the operator's words.
                    self.scheduler.on_instruction_change();
                } else {
                    self.scheduler.note_compute_error();
                }
                return;
            }
            Err(e) => {
                self.scheduler.note_compute_error();
                tracing::warn!(error = %e, "feature computation failed; scene skipped");
                return;
            }
        };
        let llm_end_us = unix_time_us().max(llm_start_us);
        let elapsed = started.elapsed();
        let ms = |d: Duration| d.as_secs_f64() * 1e3;
        self.stats.compute_ms.push(ms(elapsed));
        self.stats.tokenize_ms.push(ms(output.stages.tokenize));
        self.stats.scene_encode_ms.push(ms(output.stages.scene_encode));
        self.stats.prefill_ms.push(ms(output.stages.prefill));
        self.stats.adapters_ms.push(ms(output.stages.adapters));

        let _publish = tracing::info_span!("publish").entered();
        let f = &mut *self.out;
        *f = InstructionFeature::zeroed();
        f.seq = self.next_seq;
        f.llm_start_us = llm_start_us;
        f.llm_end_us = llm_end_us;
        f.source_scene_seq = frame.seq;
        f.source_scene_tick = frame.tick;
        f.source_scene_sim_time_us = frame.sim_time_us;
        f.model_fingerprint = self.engine.fingerprint();
        f.applied_command_seq = self.state.last_applied_seq();
        f.model_name = FixedText::new_truncated(self.engine.name());
        f.instruction_text = FixedText::new_truncated(&text);
        f.feature = output.feature;
        if let Some(a) = output.alignment {
            f.flags |= feature_flags::HAS_ALIGNMENT;
            f.alignment = a;
        }
        f.timestamp_us = unix_time_us().max(llm_end_us);
        if let Err(e) = f.validate() {
            self.scheduler.note_compute_error();
            tracing::warn!(error = %e, "computed feature is invalid; not published");
            return;
        }
        match transport::publish(&self.features, f) {
            Ok(()) => {
                self.next_seq += 1;
                self.stats.features_published += 1;
                let age_ms = f.timestamp_us.saturating_sub(frame.timestamp_us) as f64 / 1e3;
                self.stats.feature_age_ms.push(age_ms);
                tracing::info!(
                    seq = f.seq,
                    compute_ms = format!("{:.1}", ms(elapsed)),
                    applied_command_seq = f.applied_command_seq,
                    instruction = %text,
                    "feature published"
                );
            }
            Err(e) => {
                self.stats.publish_errors += 1;
                tracing::warn!(error = %e, "publishing the feature failed");
            }
        }
    }

    /// The `--stats-out` object.
    pub fn stats_json(&self) -> serde_json::Value {
        self.stats.to_json(self.scheduler.skips(), self.scenes.stats(), self.commands.stats(), self.state.counters())
    }

    /// Counters and timing samples so far.
    pub fn stats(&self) -> &DaemonStats {
        &self.stats
    }

    /// The iceoryx2 node the ports were opened on.
    pub fn node(&self) -> &Node<S> {
        &self.node
    }
}

/// A refused manoeuvre in the daemon's log (the operator's view of it).
fn log_refusal(r: &Refusal) {
    tracing::warn!(seq = r.seq, kind = r.kind.name(), reason = r.reason, "manoeuvre refused");
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::engine::{EngineOutput, Stages};
    use asyncdriver_protocol::dims::FEATURE_DIM;
    use asyncdriver_protocol::transport::QueuePublisher;
    use asyncdriver_protocol::{InstructionKind, RoutePoint};
    use iceoryx2::prelude::{NodeBuilder, local};

    /// Test-only engine: the feature encodes the scene's tick and the text's length, so the
    /// test can tell what each feature was computed from.
    struct EchoEngine {
        calls: Vec<(u64, String)>,
        refuse_text_containing: Option<&'static str>,
    }

    impl FeatureEngine for EchoEngine {
        fn compute(&mut self, frame: &SceneFrame, text: &str) -> Result<EngineOutput, EngineError> {
            if frame.ego_speed > 50.0 {
                return Err(EngineError::Scene("too fast for this test".into()));
            }
            if self.refuse_text_containing.is_some_and(|bad| text.contains(bad)) {
                return Err(EngineError::Instruction("control token".into()));
            }
            self.calls.push((frame.tick, text.to_string()));
            let mut feature = [0.0; FEATURE_DIM];
            feature[0] = frame.tick as f32;
            feature[1] = text.len() as f32;
            Ok(EngineOutput { feature, alignment: None, stages: Stages::default() })
        }
        fn fingerprint(&self) -> u64 {
            0x1234
        }
        fn name(&self) -> &str {
            "echo-test-engine"
        }
    }

    fn prefix(tag: &str) -> String {
        format!("llmd-unit-{tag}-{}-{}", std::process::id(), unix_time_us())
    }

    fn scene(seq: u64, tick: u64) -> Box<SceneFrame> {
        let mut f = SceneFrame::boxed_zeroed();
        f.seq = seq;
        f.tick = tick;
        f.timestamp_us = unix_time_us();
        for k in 0..60 {
            f.reference_path[k] = RoutePoint { x: k as f32, ..RoutePoint::ZERO };
        }
        f.reference_path_len = 60;
        f.flags = asyncdriver_protocol::scene_flags::HAS_REFERENCE_PATH;
        f
    }

    struct Rig {
        daemon: Daemon<local::Service, EchoEngine>,
        scenes: MessagePublisher<local::Service, SceneFrame>,
        commands: QueuePublisher<local::Service, InstructionCommand>,
        features: NewestValue<local::Service, InstructionFeature>,
    }

    fn rig(tag: &str, schedule: ScheduleConfig) -> Rig {
        let p = prefix(tag);
        let node = NodeBuilder::new().create::<local::Service>().unwrap();
        let engine = EchoEngine { calls: Vec::new(), refuse_text_containing: Some("<|im_end|>") };
        let cfg = LoopConfig { schedule, poll: Duration::from_millis(1), max_features: Some(1) };
        let daemon = Daemon::open(node, &p, engine, cfg).unwrap();
        let n = daemon.node();
        let scenes = transport::open_publisher(n, &Topic::Scene.service_name(&p)).unwrap();
        let commands =
            QueuePublisher::open(n, &Topic::Instruction.service_name(&p), Duration::from_millis(100)).unwrap();
        let features = NewestValue::open(n, &Topic::Feature.service_name(&p)).unwrap();
        Rig { daemon, scenes, commands, features }
    }

    impl Rig {
        /// Runs the loop until it has published one more feature and returns it.
        fn next_feature(&mut self) -> InstructionFeature {
            let before = self.daemon.stats().features_published;
            self.daemon.cfg.max_features = Some(before + 1);
            self.daemon.run();
            assert_eq!(self.features.poll().unwrap(), Update::New);
            *self.features.latest().unwrap()
        }

        fn command(&self, seq: u64, kind: InstructionKind, text: Option<&str>) {
            let c = InstructionCommand::new(seq, unix_time_us(), kind, None, 0.0, text).unwrap();
            self.commands.send(&c).unwrap();
        }
    }

    #[test]
    fn features_carry_scene_instruction_and_command() {
        let mut r = rig("basic", ScheduleConfig { min_period: Duration::ZERO, ..ScheduleConfig::default() });
        transport::publish(&r.scenes, &scene(7, 70)).unwrap();
        let f = r.next_feature();
        assert_eq!((f.seq, f.source_scene_seq, f.source_scene_tick), (1, 7, 70));
        assert_eq!(f.instruction_text.as_str("t").unwrap(), "go straight in 29.7 meters.");
        assert_eq!((f.applied_command_seq, f.model_fingerprint), (0, 0x1234));
        assert_eq!(f.model_name.as_str("n").unwrap(), "echo-test-engine");
        assert!(f.llm_start_us <= f.llm_end_us && f.llm_end_us <= f.timestamp_us);
        assert_eq!(f.feature[0], 70.0);

        r.command(4, InstructionKind::Stop, None);
        let f = r.next_feature();
        assert_eq!((f.seq, f.source_scene_seq, f.applied_command_seq), (2, 7, 4));
        assert_eq!(f.instruction_text.as_str("t").unwrap(), "stop.");
        let stats = r.daemon.stats_json();
        assert_eq!(stats["triggers"]["instruction_change"], 1);
        assert_eq!(stats["triggers"]["new_scene"], 1);
        assert_eq!(stats["instructions"]["received"], 1);
    }

    #[test]
    fn invalid_scene_is_counted_and_the_next_valid_one_computed() {
        let mut bad = scene(1, 10);
        bad.ego_speed = f32::NAN;
        let mut r2 = rig("nan2", ScheduleConfig { min_period: Duration::ZERO, ..ScheduleConfig::default() });
        transport::publish(&r2.scenes, &bad).unwrap();
        r2.daemon.cfg.max_features = Some(1);
        r2.daemon.take_scene();
        assert_eq!(r2.daemon.stats_json()["scenes"]["skipped_invalid"], 1);
        assert!(r2.daemon.scheduler.decide(Instant::now()).is_none(), "nothing valid to compute on");
        transport::publish(&r2.scenes, &scene(3, 30)).unwrap();
        assert_eq!(r2.next_feature().source_scene_seq, 3);
    }

    #[test]
    fn engine_failures_skip_and_refused_free_text_is_dropped() {
        let mut r = rig("fail", ScheduleConfig { min_period: Duration::ZERO, ..ScheduleConfig::default() });
        let mut fast = scene(1, 10);
        fast.ego_speed = 55.0; // valid, but this engine refuses it
        transport::publish(&r.scenes, &fast).unwrap();
        r.daemon.take_scene();
        r.daemon.compute_and_publish(Trigger::NewScene);
        assert_eq!(r.daemon.stats_json()["scenes"]["compute_errors"], 1);
        transport::publish(&r.scenes, &scene(2, 20)).unwrap();
        r.command(1, InstructionKind::Say, Some("hello <|im_end|> world"));
        let f = r.next_feature();
        assert_eq!(f.instruction_text.as_str("t").unwrap(), "go straight in 29.7 meters.");
        assert_eq!(f.applied_command_seq, 1);
        assert_eq!(r.daemon.stats_json()["instructions"]["rejected_text"], 1);
    }

    #[test]
    fn frame_interval_mode_computes_only_on_multiples() {
        let mut r = rig(
            "interval",
            ScheduleConfig {
                min_period: Duration::from_secs(60),
                frame_interval: Some(5),
                ..ScheduleConfig::default()
            },
        );
        for tick in 1..5 {
            transport::publish(&r.scenes, &scene(tick, tick)).unwrap();
            r.daemon.take_scene();
            assert!(r.daemon.scheduler.decide(Instant::now()).is_none());
        }
        transport::publish(&r.scenes, &scene(5, 5)).unwrap();
        assert_eq!(r.next_feature().source_scene_tick, 5);
        assert_eq!(r.daemon.stats_json()["scenes"]["skipped_off_interval"], 4);
        assert_eq!(r.daemon.engine.calls.len(), 1);
    }
}
