//! The planning loop: scene in, feature (maybe) in, trajectory and health out.
//!
//! **When it ticks.** Lock-step: on every new valid `SceneFrame`. The bridge publishes without
//! an event notification, so the loop polls the newest-value subscriber and sleeps `poll_us`
//! between polls through the termination-aware [`wait_or_shutdown`]; that bounds the latency
//! it adds to `poll_us`. Real-time: on a fixed `period_ms` timer, planning the newest frame
//! if one arrived since the last plan (a slot without one is counted idle; slots lost to a
//! long tick are counted skipped and the timer re-synchronises instead of bursting). With
//! `phase_lock_ms` the slots follow the frames' phase: a frame that waited for its slot moves
//! the next slot earlier, and after a slot without a frame the first frame to arrive opens a
//! slot at once (both counted `phase_shifts`), so a bridge at the same rate gets each answer a
//! tick's time after its frame, not up to a period later.
//!
//! **One tick** (each a `tracing` span): feature read (poll, copy, [`FeaturePolicy`]) →
//! inputs → network → post-processing → validation (the library's [`TrajectoryValidator`]
//! with its configured fallback, then the protocol's own check) → publish. A tick longer
//! than `tick_budget_ms` is a deadline miss. Nothing in a tick waits for the LLM.
//!
//! **What goes out.** `PlannedTrajectory` with the frame's seq/tick, the feature's seq and age
//! when one was injected (`USED_FEATURE`), `FALLBACK` when the trajectory is not the network's
//! own plan, and the timing: `scene_wait_us` (scene publish → read, wall clock),
//! `preprocess_us` (feature read + inputs), `inference_us` (network), `postprocess_us`
//! (post-processing + validation), `total_us` (read → publish call). A trajectory that fails
//! the protocol check even after the fallback is never published (counted `withheld`).
//! `Health` every `health_period_ms`; `WATCHDOG=1` to systemd on every tick and while idle.
//!
//! **Stop guard** (`stop_guard`, on in `deploy/`): the daemon also drains the instruction
//! queue each tick, and while an operator's `stop` holds, a plan that does not slow towards rest
//! (`asyncdriver_planner::stop_guard`) is replaced by the validator's comfortable stop, flagged
//! `FALLBACK`, counted, and the health message carries `STOP_GUARD_ACTIVE`.
//!
//! **Bad input.** A scene that fails `validate()` (NaN, out-of-range) is counted and not
//! answered; the previous frame is not re-planned. An invalid feature is counted by the
//! subscriber and never injected.

use crate::config::{DaemonConfig, Mode};
use crate::policy::{Candidate, FeaturePolicy, Rejection};
use crate::stats::{DaemonStats, Fallback, Stage};
use asyncdriver_planner::pipeline::FeatureInput;
use asyncdriver_planner::stop_guard::StopGuard;
use asyncdriver_planner::validator::ValidationFailure;
use asyncdriver_planner::{FramePlanner, PlanningNetwork, Verdict};
use asyncdriver_protocol::services::Topic;
use asyncdriver_protocol::transport::{
    self, MessagePublisher, NewestValue, QueueReceiver, TransportError, Update, Wait, wait_or_shutdown,
};
use asyncdriver_protocol::{
    Component, Health, HealthState, InstructionCommand, InstructionFeature, PlanTiming, PlannedTrajectory, SceneFrame,
    health_flags, plan_flags,
};
use iceoryx2::node::Node;
use iceoryx2::prelude::ipc;
use std::time::{Duration, Instant};

type Svc = ipc::Service;

/// Longest sleep of an idle loop, so that watchdog and health keep their period.
const MAX_IDLE_SLEEP: Duration = Duration::from_millis(50);
/// Watchdog pings while idle at least this often (the unit's WatchdogSec is 2 s).
const IDLE_WATCHDOG: Duration = Duration::from_millis(250);

use asyncdriver_protocol::unix_time_us;

fn us_u32(d: Duration) -> u32 {
    d.as_micros().min(u32::MAX as u128) as u32
}

/// The iceoryx2 side of the daemon.
pub struct Ports {
    pub node: Node<Svc>,
    scenes: NewestValue<Svc, SceneFrame>,
    features: NewestValue<Svc, InstructionFeature>,
    plans: MessagePublisher<Svc, PlannedTrajectory>,
    /// `None` when the health service could not be joined (e.g. its publisher slots are
    /// taken): planning goes on, the failure is counted once.
    health: Option<MessagePublisher<Svc, Health>>,
    /// The operator commands, read only with the stop guard on.
    instructions: Option<QueueReceiver<Svc, InstructionCommand>>,
}

impl Ports {
    pub fn open(node: Node<Svc>, prefix: &str, stop_guard: bool) -> Result<Self, TransportError> {
        let instructions =
            if stop_guard { Some(QueueReceiver::open(&node, &Topic::Instruction.service_name(prefix))?) } else { None };
        let scenes = NewestValue::open(&node, &Topic::Scene.service_name(prefix))?;
        let features = NewestValue::open(&node, &Topic::Feature.service_name(prefix))?;
        let plans = transport::open_publisher(&node, &Topic::Trajectory.service_name(prefix))?;
        let health = match transport::open_publisher(&node, &Topic::Health.service_name(prefix)) {
            Ok(p) => Some(p),
            Err(e) => {
                tracing::warn!(error = %e, "no health publisher; planning without status messages");
                None
            }
        };
        Ok(Self { node, scenes, features, plans, health, instructions })
    }
}

/// The planner's state across ticks.
pub struct Daemon {
    cfg: DaemonConfig,
    /// The tick's network, post-processing and validation: the same code path as the in-process
    /// evaluation's.
    planner: FramePlanner,
    policy: FeaturePolicy,
    pub stats: DaemonStats,
    started: Instant,
    next_seq: u64,
    health_seq: u64,
    /// `(tick, sim_time_us)` of the last frame planned, to notice a new scenario.
    last_frame_clock: Option<(u64, u64)>,
    last_watchdog: Instant,
    last_health: Instant,
    last_tick_us: u32,
    /// Age of the kept feature at the last tick, if one is kept.
    last_feature_age: Option<Duration>,
    /// The last tick fell back or missed its deadline (for the health state).
    degraded: bool,
    /// The deployment stop guard, when configured.
    pub stop_guard: Option<StopGuard>,
}

impl Daemon {
    pub fn new(cfg: DaemonConfig, network: PlanningNetwork) -> Self {
        let planner = cfg.planner_config();
        let policy = FeaturePolicy {
            max_age: cfg.max_feature_age(),
            expected_fingerprint: cfg.expected_fingerprint,
            network_feature_dim: network.config().feature_dim,
            network_has_injection: network.has_injection(),
            network_max_gate: network.max_gate(),
        };
        let now = Instant::now();
        let stop_guard = cfg.stop_guard.then(StopGuard::new);
        let stats = DaemonStats {
            validator_failures: ValidationFailure::KIND_NAMES.iter().map(|k| (*k, 0)).collect(),
            ..DaemonStats::default()
        };
        Self {
            cfg,
            planner: FramePlanner::new(network, &planner),
            policy,
            stats,
            started: now,
            next_seq: 1,
            health_seq: 1,
            last_frame_clock: None,
            last_watchdog: now,
            last_health: now,
            last_tick_us: 0,
            last_feature_age: None,
            degraded: false,
            stop_guard,
        }
    }

    pub fn network(&self) -> &PlanningNetwork {
        self.planner.network()
    }

    /// The frame planner's counters (post-processing and validation).
    pub fn planner_counters(&self) -> asyncdriver_planner::PlannerCounters {
        self.planner.counters()
    }

    pub fn policy(&self) -> &FeaturePolicy {
        &self.policy
    }

    pub fn uptime(&self) -> Duration {
        self.started.elapsed()
    }

    /// Runs until SIGTERM/SIGINT.
    pub fn run(&mut self, ports: &mut Ports) {
        match self.cfg.mode {
            Mode::LockStep => self.run_lock_step(ports),
            Mode::RealTime => self.run_real_time(ports),
        }
        self.publish_health(ports, HealthState::Stopping);
    }

    fn run_lock_step(&mut self, ports: &mut Ports) {
        let poll = Duration::from_micros(self.cfg.poll_us).min(MAX_IDLE_SLEEP);
        loop {
            let read_at = Instant::now();
            if self.poll_scene(ports) {
                self.tick(ports, read_at);
            } else {
                self.idle(ports);
                if wait_or_shutdown(&ports.node, poll) == Wait::Shutdown {
                    return;
                }
            }
        }
    }

    fn run_real_time(&mut self, ports: &mut Ports) {
        let period = Duration::from_millis(self.cfg.period_ms);
        let lock = Duration::from_millis(self.cfg.phase_lock_ms).min(period / 2);
        let poll = Duration::from_micros(self.cfg.poll_us).min(MAX_IDLE_SLEEP);
        let mut next = Instant::now() + period;
        // The last slot found no frame: the frames stopped or their phase is unknown (start,
        // a pause between scenarios), so the first one to arrive opens a slot at once.
        // (Only with the phase lock; without it the timer runs free.)
        let locking = lock > Duration::ZERO;
        let mut waiting_for_frames = locking;
        loop {
            // Sleep to the slot boundary in short steps (watchdog, health, signals); while
            // waiting for frames, poll for one at the poll interval instead.
            let mut fresh = false;
            loop {
                let now = Instant::now();
                if now >= next {
                    break;
                }
                self.idle(ports);
                let step = if waiting_for_frames { poll } else { MAX_IDLE_SLEEP };
                if wait_or_shutdown(&ports.node, (next - now).min(step)) == Wait::Shutdown {
                    return;
                }
                if waiting_for_frames && self.poll_scene(ports) {
                    fresh = true;
                    next = Instant::now();
                    self.stats.phase_shifts += 1;
                    break;
                }
            }
            let slot = Instant::now();
            if !fresh {
                fresh = self.poll_scene(ports);
            }
            // A frame due about now may still be on its way: wait the lock margin for it.
            while !fresh && slot.elapsed() < lock {
                if wait_or_shutdown(&ports.node, poll) == Wait::Shutdown {
                    return;
                }
                fresh = self.poll_scene(ports);
            }
            next += period;
            if fresh {
                let lag = ports.scenes.latest().map(|f| unix_time_us().saturating_sub(f.timestamp_us));
                self.tick(ports, Instant::now());
                // The frame waited `lag` for this slot: move the next slot earlier so that it
                // opens `lock` after the next frame is expected (never into the past).
                if let Some(lag) = lag.map(Duration::from_micros)
                    && lock > Duration::ZERO
                    && lag > lock
                    && lag < period
                {
                    next = (next - (lag - lock)).max(Instant::now());
                    self.stats.phase_shifts += 1;
                }
            } else {
                self.stats.idle_slots += 1;
                self.idle(ports);
            }
            waiting_for_frames = locking && !fresh;
            let now = Instant::now();
            if now >= next {
                // A tick overran whole slots: count them and start afresh rather than burst.
                let behind = (now - next).as_nanos() / period.as_nanos().max(1) + 1;
                self.stats.skipped_slots += behind as u64;
                next += period * behind as u32;
            }
        }
    }

    /// Stop guard: takes the operator commands that arrived (and acknowledges them).
    fn read_commands(&mut self, ports: &mut Ports) {
        if let (Some(queue), Some(guard)) = (ports.instructions.as_mut(), self.stop_guard.as_mut())
            && let Err(e) = queue.drain(|cmd| guard.apply(&cmd))
        {
            self.stats.receive_errors += 1;
            tracing::warn!(error = %e, "reading operator commands failed");
        }
    }

    /// Watchdog, health and command duties of a loop iteration without a tick.
    fn idle(&mut self, ports: &mut Ports) {
        self.read_commands(ports);
        if self.last_watchdog.elapsed() >= IDLE_WATCHDOG {
            self.watchdog();
        }
        self.maybe_health(ports);
    }

    fn watchdog(&mut self) {
        // A no-op without NOTIFY_SOCKET (not under systemd).
        if let Err(e) = sd_notify::notify(false, &[sd_notify::NotifyState::Watchdog]) {
            tracing::debug!(error = %e, "watchdog notification failed");
        }
        self.last_watchdog = Instant::now();
    }

    /// Polls the scene subscriber; true when a new valid frame arrived (and is kept).
    fn poll_scene(&mut self, ports: &mut Ports) -> bool {
        match ports.scenes.poll() {
            Ok(Update::New) => {
                self.stats.frames_received += 1;
                true
            }
            Ok(Update::Unchanged) => false,
            Ok(Update::Invalid(e)) => {
                self.stats.frames_received += 1;
                self.stats.frames_invalid += 1;
                tracing::warn!(error = %e, "invalid scene frame; not answered");
                self.stats.error(format!("invalid scene: {e}"));
                false
            }
            Err(e) => {
                self.stats.receive_errors += 1;
                self.stats.error(format!("scene: {e}"));
                tracing::warn!(error = %e, "receiving scenes failed");
                false
            }
        }
    }

    /// Polls the feature subscriber and applies the policy: `(values, seq, age)` to inject.
    fn read_feature(&mut self, ports: &mut Ports) -> Option<(Box<[f32]>, u64, Duration)> {
        let _span = tracing::debug_span!("feature_read").entered();
        match ports.features.poll() {
            Ok(Update::New) => self.stats.features_received += 1,
            Ok(Update::Unchanged) => {}
            Ok(Update::Invalid(e)) => {
                self.stats.features_received += 1;
                self.stats.features_invalid += 1;
                tracing::warn!(error = %e, "invalid instruction feature; not used");
                self.stats.error(format!("invalid feature: {e}"));
            }
            Err(e) => {
                self.stats.receive_errors += 1;
                self.stats.error(format!("feature: {e}"));
            }
        }
        let candidate = match (ports.features.latest(), ports.features.age()) {
            (Some(feature), Some(received_age)) => Some(Candidate { feature, received_age, now_us: unix_time_us() }),
            _ => None,
        };
        self.last_feature_age = candidate.as_ref().map(|c| c.age());
        match self.policy.decide(candidate.as_ref()) {
            Ok(age) => {
                let f = candidate.map(|c| c.feature)?;
                self.stats.injected += 1;
                self.stats.feature_age.record(age);
                Some((f.feature.to_vec().into_boxed_slice(), f.seq, age))
            }
            Err(reason) => {
                self.stats.not_injected[reason.index()] += 1;
                if !reason.is_by_design() {
                    tracing::debug!(reason = reason.name(), "planning without the instruction feature");
                }
                None
            }
        }
    }

    /// Plans the kept frame and publishes the answer.
    fn tick(&mut self, ports: &mut Ports, read_at: Instant) {
        let Some(frame) = ports.scenes.latest().copied().map(Box::new) else { return };
        let _span = tracing::info_span!("tick", scene_seq = frame.seq, scene_tick = frame.tick).entered();
        self.stats.ticks += 1;
        let clock = (frame.tick, frame.sim_time_us);
        if self.last_frame_clock.is_some_and(|(tick, t)| clock.0 < tick || clock.1 < t) {
            // Time went backwards: a new scenario (or a restarted simulator). The last valid
            // plan belongs to another world; do not republish or compare against it.
            tracing::info!(tick = frame.tick, "scene clock restarted; forgetting the last valid plan");
            self.planner.reset();
        }
        self.last_frame_clock = Some(clock);

        let received_us = unix_time_us();
        let scene_wait_us = received_us.saturating_sub(frame.timestamp_us).min(u32::MAX as u64) as u32;

        self.read_commands(ports);

        let t_feature = Instant::now();
        let feature = self.read_feature(ports);
        let feature_us = t_feature.elapsed();
        self.stats.stage(Stage::FeatureRead, feature_us);

        let mut fallback = [false; 5];
        let ticked = self.planner.tick(
            &frame,
            feature.as_ref().map(|(values, seq, age)| FeatureInput {
                values,
                seq: *seq,
                age_us: age.as_micros().min(u64::MAX as u128) as u64,
            }),
        );
        let t_checks = Instant::now();
        let mut out = PlannedTrajectory { timing: PlanTiming { scene_wait_us, ..ticked.plan.timing }, ..ticked.plan };
        out.timing.preprocess_us = out.timing.preprocess_us.saturating_add(us_u32(feature_us));
        if let Some(t) = ticked.network_timing {
            self.stats.stage(Stage::Inputs, Duration::from_micros(t.inputs_us as u64));
            self.stats.stage(Stage::Encode, Duration::from_micros(t.encode_us as u64));
            self.stats.stage(Stage::Decode, Duration::from_micros(t.decode_us as u64));
            self.stats.stage(Stage::PostProcess, ticked.postprocess_time);
        }
        if let Some(e) = &ticked.network_error {
            tracing::warn!(error = %e, "network failed; sending a comfortable stop");
            self.stats.error(format!("network: {e}"));
            fallback[Fallback::NetworkError as usize] = true;
        }
        fallback[Fallback::PostProcess as usize] = ticked.postprocess_fallback;
        match ticked.verdict {
            Some(Verdict::Republished(f)) => {
                fallback[Fallback::Republished as usize] = true;
                self.stats.validator_failures[f.kind()].1 += 1;
            }
            Some(Verdict::Stopped(f)) => {
                fallback[Fallback::Stopped as usize] = true;
                self.stats.validator_failures[f.kind()].1 += 1;
            }
            Some(Verdict::Passed) | None => {}
        }
        if out.validate().is_err() {
            fallback[Fallback::ProtocolCheck as usize] = true;
            out.poses = self.planner.stop(&frame);
            out.flags &= !plan_flags::USED_FEATURE;
            (out.feature_seq, out.feature_age_us) = (0, 0);
        }
        let mut guarded = false;
        if let Some(guard) = self.stop_guard.as_mut()
            && guard.active(unix_time_us())
            && StopGuard::plan_ignores_stop(&out.poses, frame.ego_speed)
        {
            out.poses = self.planner.stop(&frame);
            out.flags &= !plan_flags::USED_FEATURE;
            (out.feature_seq, out.feature_age_us) = (0, 0);
            guard.record_override();
            guarded = true;
            tracing::debug!("stop guard: the plan did not slow towards rest; comfortable stop sent");
        }
        let fell_back = guarded || fallback.iter().any(|f| *f);
        if fell_back {
            out.flags |= plan_flags::FALLBACK;
        }
        let valid = out.validate();
        let checks = t_checks.elapsed();
        self.stats.stage(Stage::Validate, ticked.validate_time + checks);
        out.timing.postprocess_us = out.timing.postprocess_us.saturating_add(us_u32(checks));
        for (i, f) in fallback.iter().enumerate() {
            self.stats.fallbacks[i] += u64::from(*f);
        }
        self.stats.fallback_ticks += u64::from(fell_back);

        let t_publish = Instant::now();
        match valid {
            Ok(()) => {
                out.seq = self.next_seq;
                out.timestamp_us = unix_time_us();
                out.timing.total_us = us_u32(read_at.elapsed());
                let _s = tracing::debug_span!("publish").entered();
                match transport::publish(&ports.plans, &out) {
                    Ok(()) => {
                        self.next_seq += 1;
                        self.stats.published += 1;
                    }
                    Err(e) => {
                        self.stats.publish_errors += 1;
                        self.stats.error(format!("publish: {e}"));
                        tracing::warn!(error = %e, "publishing the trajectory failed");
                    }
                }
            }
            Err(e) => {
                // Not even the stop is a valid message (a frame beyond the protocol's limits
                // slipped through): answer nothing rather than something invalid.
                self.stats.withheld += 1;
                self.stats.error(format!("trajectory withheld: {e}"));
                tracing::error!(error = %e, "no valid trajectory for this frame; nothing published");
            }
        }
        self.stats.stage(Stage::Publish, t_publish.elapsed());

        let took = read_at.elapsed();
        self.stats.tick.record(took);
        self.last_tick_us = us_u32(took);
        let missed = took > self.cfg.tick_budget();
        if missed {
            self.stats.deadline_misses += 1;
            tracing::warn!(tick_ms = took.as_secs_f64() * 1e3, budget_ms = self.cfg.tick_budget_ms, "tick over budget");
        }
        self.degraded = missed || fell_back;
        self.watchdog();
        self.maybe_health(ports);
    }

    fn maybe_health(&mut self, ports: &mut Ports) {
        if self.last_health.elapsed() >= Duration::from_millis(self.cfg.health_period_ms) {
            let state = if self.degraded { HealthState::Degraded } else { HealthState::Ok };
            self.publish_health(ports, state);
        }
    }

    /// The status message: counters since start, the kept feature's age and the last error.
    ///
    /// `fallbacks` counts ticks whose trajectory was a fallback plus ticks that planned
    /// without the feature although one was kept (stale, wrong model or size), as the
    /// protocol defines it; a network without injection blocks is not a fallback. The split
    /// is in the statistics file.
    fn publish_health(&mut self, ports: &mut Ports, state: HealthState) {
        self.last_health = Instant::now();
        let Some(publisher) = &ports.health else { return };
        let s = &self.stats;
        let mut h = Health::new(Component::Planner, state);
        h.seq = self.health_seq;
        h.timestamp_us = unix_time_us();
        h.uptime_us = self.started.elapsed().as_micros() as u64;
        h.ticks = s.ticks;
        h.deadline_misses = s.deadline_misses;
        let feature_fallbacks: u64 =
            Rejection::ALL.iter().filter(|r| !r.is_by_design()).map(|r| s.not_injected[r.index()]).sum();
        h.fallbacks = (s.fallback_ticks + feature_fallbacks).min(s.ticks);
        h.errors = s.errors;
        h.invalid_messages = s.frames_invalid + s.features_invalid;
        if let Some(age) = self.last_feature_age {
            h.flags |= health_flags::HAS_FEATURE;
            h.feature_age_us = age.as_micros() as u64;
        }
        if self.stop_guard.as_mut().is_some_and(|g| g.active(unix_time_us())) {
            h.flags |= health_flags::STOP_GUARD_ACTIVE;
        }
        h.last_tick_us = self.last_tick_us;
        h.injection_gate = self.planner.network().max_gate();
        h.set_last_error(&s.last_error);
        match transport::publish(publisher, &h) {
            Ok(()) => {
                self.health_seq += 1;
                self.stats.health_published += 1;
            }
            Err(e) => {
                self.stats.health_errors += 1;
                tracing::debug!(error = %e, "publishing health failed");
            }
        }
    }
}
