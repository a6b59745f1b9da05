//! [`RemotePlanner`]: a [`Planner`] whose plans come from another process over iceoryx2.
//!
//! Each call builds the tick's [`SceneFrame`], publishes it on `<prefix>/scene` and waits for a
//! [`PlannedTrajectory`] on `<prefix>/trajectory`:
//! - [`BridgeMode::LockStep`]: wait for the answer to *this* frame, up to the deadline. Given a
//!   deterministic planner the run is reproducible, whatever the machine's speed.
//! - [`BridgeMode::RealTime`]: the tick occupies a fixed 100 ms slot of wall-clock time; at its
//!   end the newest valid answer to this or an earlier frame (not older than the one already
//!   in use) is taken. Answers to earlier frames are converted with *their* frame's ego state,
//!   so the controller reads them at the right time.
//!
//! A tick without a usable answer returns [`PlannerError`], so the closed loop keeps following
//! the last valid trajectory; the tick is counted as a miss in [`BridgeStats`]. Invalid answers
//! (`validate()` fails, or they answer a frame never published), stale answers and misses while
//! no planner is connected (it died or never came) are counted separately.
//!
//! Operator commands of an instructed scenario are published on `<prefix>/instruction` (the
//! lossless queue `asyncdriver-ctl` uses) at the first tick at or after their time, before that
//! tick's frame; a scenario that sent commands is followed by a `clear` at the next scenario's
//! start. Each is logged with its sequence number and counted in [`BridgeStats`].
//!
//! The ports live on iceoryx2's `ipc_threadsafe` service variant: same shared memory and wire
//! layout as `ipc::Service` (the planner process uses that one), but its ports are `Send`, which
//! the [`Planner`] trait requires.
//!
//! Waiting polls the subscriber, first spinning for a short window and then sleeping through
//! `Node::wait`, which is also where iceoryx2's SIGINT/SIGTERM handler lives: a termination
//! request ends the wait, marks the planner [`RemotePlanner::terminated`] and every later call
//! fails at once, so a run ends within a few simulation steps.

use super::BridgeError;
use super::convert::{instruction_command, plan_to_trajectory};
use crate::observation::{ObservationBuilder, ObservationConfig};
use crate::planner::{Planner, PlannerError, PlannerInitialization, PlannerInput};
use crate::report::quantile;
use crate::state::EgoState;
use crate::trajectory::Trajectory;
use asyncdriver_protocol::error::ProtocolError;
use asyncdriver_protocol::services::{DEFAULT_PREFIX, Topic};
use asyncdriver_protocol::transport::{
    self, MessagePublisher, MessageSubscriber, NEWEST_ONLY, QUEUE_SEND_TIMEOUT, QueuePublisher,
};
use asyncdriver_protocol::{InstructionCommand, InstructionKind, PlannedTrajectory, SceneFrame};
use iceoryx2::node::{Node, NodeBuilder, NodeWaitFailure};
use iceoryx2::prelude::{PortFactory, ServiceName, ipc_threadsafe};
use iceoryx2::service::port_factory::publish_subscribe::PortFactory as PubSubFactory;
use std::collections::VecDeque;
use std::time::{Duration, Instant};

/// The service variant of the simulator side (see the module docs).
pub type SimService = ipc_threadsafe::Service;

/// Scene frames kept for converting late answers in real-time mode (3.2 s at 10 Hz).
const PENDING_FRAMES: usize = 32;
const US_PER_S: f64 = 1e6;
/// Lock-step: how often a wait checks that the planner process is still there.
const LIVENESS_CHECK: Duration = Duration::from_millis(10);
const MS_PER_S: f64 = 1e3;

/// How a tick waits for its answer.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum BridgeMode {
    /// Wait for the answer to this tick's frame up to the deadline (reproducible).
    LockStep,
    /// 10 Hz wall clock: use the newest valid answer at the end of the tick's slot.
    RealTime,
}

/// Settings of a [`RemotePlanner`].
#[derive(Debug, Clone, PartialEq)]
pub struct BridgeConfig {
    /// Lock-step or real-time waiting.
    pub mode: BridgeMode,
    /// Lock-step: longest wait for the answer to a frame.
    pub deadline: Duration,
    /// Real-time: length of one tick's wall-clock slot (the simulation step).
    pub period: Duration,
    /// Service names are `<prefix>/scene` and `<prefix>/trajectory`.
    pub service_prefix: String,
    /// Busy-poll window after publishing (spinning with `yield_now`), for low latency.
    pub spin: Duration,
    /// Sleep between polls after the spin window (via `Node::wait`).
    pub poll_interval: Duration,
    /// How the frames are built.
    pub observation: ObservationConfig,
    /// Name of the planner in reports.
    pub planner_name: String,
}

impl Default for BridgeConfig {
    fn default() -> Self {
        Self {
            mode: BridgeMode::LockStep,
            deadline: Duration::from_millis(200),
            period: Duration::from_millis(100),
            service_prefix: DEFAULT_PREFIX.to_string(),
            spin: Duration::from_micros(200),
            poll_interval: Duration::from_micros(50),
            observation: ObservationConfig::simulation(),
            planner_name: "remote".to_string(),
        }
    }
}

/// p50 / p99 / max of a latency sample (ms); 0 when empty.
#[derive(Debug, Clone, Copy, PartialEq, Default, serde::Serialize, serde::Deserialize)]
pub struct LatencySummary {
    /// Median (ms).
    pub p50_ms: f64,
    /// 99th percentile (ms).
    pub p99_ms: f64,
    /// Largest sample (ms).
    pub max_ms: f64,
}

impl LatencySummary {
    /// Summary of samples given in seconds (quantiles interpolated as numpy's default).
    pub fn from_seconds(samples: &[f64]) -> Self {
        let ms: Vec<f64> = samples.iter().map(|s| s * MS_PER_S).collect();
        Self { p50_ms: quantile(&ms, 0.5), p99_ms: quantile(&ms, 0.99), max_ms: ms.iter().copied().fold(0.0, f64::max) }
    }
}

/// What happened on the bridge during one or more runs.
#[derive(Debug, Clone, PartialEq, Default, serde::Serialize, serde::Deserialize)]
pub struct BridgeStats {
    /// Scene frames published (one per tick).
    pub frames_published: u64,
    /// Trajectory samples received, whatever their content.
    pub answers_received: u64,
    /// Ticks that used an answer to their own frame.
    pub answers_used: u64,
    /// Real-time ticks that used an answer to an earlier frame.
    pub late_answers: u64,
    /// Ticks without a usable answer (the last valid trajectory was kept).
    pub misses: u64,
    /// Of the misses, those where no planner publisher was connected (dead or never started).
    pub misses_planner_absent: u64,
    /// Answers that failed `validate()` or answered a frame never published.
    pub invalid_answers: u64,
    /// Valid answers to a frame older than the one needed (or already superseded).
    pub stale_answers: u64,
    /// Real-time ticks whose slot had already ended when the tick started.
    pub overruns: u64,
    /// Operator commands published on the instruction queue (scenario commands and clears).
    pub commands_published: u64,
    /// Of those, deliveries to receivers (summed over receivers; 0 when none was connected).
    pub command_deliveries: u64,
    /// A SIGINT/SIGTERM ended the run early.
    pub terminated: bool,
    /// Scene published → its answer received.
    pub round_trip: LatencySummary,
}

impl BridgeStats {
    /// Adds `other`'s counters to these (latency summaries are not additive and are kept).
    pub fn accumulate(&mut self, other: &BridgeStats) {
        self.frames_published += other.frames_published;
        self.answers_received += other.answers_received;
        self.answers_used += other.answers_used;
        self.late_answers += other.late_answers;
        self.misses += other.misses;
        self.misses_planner_absent += other.misses_planner_absent;
        self.invalid_answers += other.invalid_answers;
        self.stale_answers += other.stale_answers;
        self.overruns += other.overruns;
        self.commands_published += other.commands_published;
        self.command_deliveries += other.command_deliveries;
        self.terminated |= other.terminated;
    }
}

impl std::fmt::Display for BridgeStats {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        writeln!(f, "| bridge | value |\n|---|---|")?;
        let rows: [(&str, String); 12] = [
            ("frames published", self.frames_published.to_string()),
            ("answers received", self.answers_received.to_string()),
            ("answers used (own frame)", self.answers_used.to_string()),
            ("late answers used", self.late_answers.to_string()),
            ("misses", self.misses.to_string()),
            ("misses, no planner connected", self.misses_planner_absent.to_string()),
            ("invalid answers", self.invalid_answers.to_string()),
            ("stale answers", self.stale_answers.to_string()),
            ("slot overruns", self.overruns.to_string()),
            ("terminated by signal", self.terminated.to_string()),
            ("round trip p50 / p99 (ms)", format!("{:.3} / {:.3}", self.round_trip.p50_ms, self.round_trip.p99_ms)),
            ("round trip max (ms)", format!("{:.3}", self.round_trip.max_ms)),
        ];
        for (k, v) in rows {
            writeln!(f, "| {k} | {v} |")?;
        }
        Ok(())
    }
}

/// The outcome of one [`RemotePlanner::exchange`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Exchange {
    /// The answer to the published frame.
    Answer(PlannedTrajectory),
    /// Real-time mode: the newest valid answer was to the earlier frame `scene_seq`.
    Late(PlannedTrajectory),
    /// No usable answer by the deadline / slot end.
    Miss,
    /// A SIGINT/SIGTERM arrived while waiting.
    Terminated,
}

pub use asyncdriver_protocol::unix_time_us;

/// A [`Planner`] served by another process; see the module docs.
pub struct RemotePlanner {
    cfg: BridgeConfig,
    node: Node<SimService>,
    scenes: MessagePublisher<SimService, SceneFrame>,
    scene_service: PubSubFactory<SimService, SceneFrame, ()>,
    plans: MessageSubscriber<SimService, PlannedTrajectory>,
    plan_service: PubSubFactory<SimService, PlannedTrajectory, ()>,
    frame: Box<SceneFrame>,
    next_seq: u64,
    /// Published frames that a late answer may still refer to: (seq, ego state it was built from).
    pending: VecDeque<(u64, EgoState)>,
    /// `scene_seq` of the answer in use; older answers are stale.
    newest_used: u64,
    /// End of the current real-time slot.
    slot_end: Option<Instant>,
    stats: BridgeStats,
    round_trip_s: Vec<f64>,
    /// Counters and round trips of every [`Self::take_stats`] so far.
    totals: BridgeStats,
    all_round_trip_s: Vec<f64>,
    terminated: bool,
    /// The answer to the frame being waited for arrived and was invalid (lock-step: no point
    /// waiting further, a planner answers each frame once).
    own_rejected: bool,
    /// The instruction queue, opened at the first command.
    instructions: Option<QueuePublisher<SimService, InstructionCommand>>,
    /// Sequence number of the next command (increasing over the bridge's life).
    next_command_seq: u64,
    /// Commands of the current scenario already published.
    commands_sent: usize,
    /// The previous scenario left commands in force at the receivers.
    commands_to_clear: bool,
}

fn open_service<T: asyncdriver_protocol::Message>(
    node: &Node<SimService>,
    name: &str,
) -> Result<PubSubFactory<SimService, T, ()>, BridgeError> {
    let service_name =
        ServiceName::new(name).map_err(|e| BridgeError::Setup(format!("invalid service name {name:?}: {e:?}")))?;
    // Same settings as `asyncdriver_protocol::transport`, so either side may create the service.
    node.service_builder(&service_name)
        .publish_subscribe::<T>()
        .history_size(NEWEST_ONLY)
        .subscriber_max_buffer_size(NEWEST_ONLY)
        .enable_safe_overflow(true)
        .open_or_create()
        .map_err(|e| BridgeError::Setup(format!("opening service {name:?}: {e:?}")))
}

impl RemotePlanner {
    /// Opens the node and both services under `cfg.service_prefix` (creating them if the
    /// planner process has not yet), and installs iceoryx2's termination handler.
    pub fn new(cfg: BridgeConfig) -> Result<Self, BridgeError> {
        let node = NodeBuilder::new()
            .create::<SimService>()
            .map_err(|e| BridgeError::Setup(format!("creating the iceoryx2 node: {e:?}")))?;
        let scene_name = Topic::Scene.service_name(&cfg.service_prefix);
        let plan_name = Topic::Trajectory.service_name(&cfg.service_prefix);
        let scene_service = open_service::<SceneFrame>(&node, &scene_name)?;
        let scenes = transport::open_publisher::<_, SceneFrame>(&node, &scene_name)?;
        let plan_service = open_service::<PlannedTrajectory>(&node, &plan_name)?;
        let plans = transport::open_subscriber::<_, PlannedTrajectory>(&node, &plan_name)?;
        // The handler is installed lazily by the first wait; do it now so that a signal during
        // the run is a termination request and not the default "kill the process".
        let terminated = matches!(node.wait(Duration::ZERO), Err(NodeWaitFailure::TerminationRequest));
        Ok(Self {
            cfg,
            node,
            scenes,
            scene_service,
            plans,
            plan_service,
            frame: SceneFrame::boxed_zeroed(),
            next_seq: 1,
            pending: VecDeque::with_capacity(PENDING_FRAMES + 1),
            newest_used: 0,
            slot_end: None,
            stats: BridgeStats::default(),
            round_trip_s: Vec::new(),
            totals: BridgeStats::default(),
            all_round_trip_s: Vec::new(),
            terminated,
            own_rejected: false,
            instructions: None,
            next_command_seq: 1,
            commands_sent: 0,
            commands_to_clear: false,
        })
    }

    /// Publishes one operator command on the instruction queue (opened on first use).
    fn publish_command(
        &mut self,
        make: impl FnOnce(u64, u64) -> Result<InstructionCommand, ProtocolError>,
    ) -> Result<(), BridgeError> {
        if self.instructions.is_none() {
            let name = Topic::Instruction.service_name(&self.cfg.service_prefix);
            self.instructions = Some(QueuePublisher::open(&self.node, &name, QUEUE_SEND_TIMEOUT)?);
        }
        let seq = self.next_command_seq;
        let cmd = make(seq, unix_time_us()).map_err(|e| BridgeError::Setup(format!("operator command: {e}")))?;
        let queue = self.instructions.as_ref().ok_or_else(|| BridgeError::Setup("instruction queue".into()))?;
        queue.update_connections()?;
        let delivered = queue.send(&cmd)?;
        self.next_command_seq += 1;
        self.stats.commands_published += 1;
        self.stats.command_deliveries += delivered as u64;
        tracing::info!(seq, kind = cmd.kind().map_or("?", |k| k.name()), delivered, "operator command published");
        Ok(())
    }

    /// The settings it was opened with.
    pub fn config(&self) -> &BridgeConfig {
        &self.cfg
    }

    /// A SIGINT/SIGTERM was received; every later call fails at once.
    pub fn terminated(&self) -> bool {
        self.terminated
    }

    /// Whether a planner is connected: a publisher on the trajectory service and a subscriber
    /// on the scene service. Dead processes are cleaned up first so they do not count.
    pub fn planner_connected(&self) -> bool {
        self.node.try_cleanup_dead_nodes();
        self.plan_service.dynamic_config().number_of_publishers() > 0
            && self.scene_service.dynamic_config().number_of_subscribers() > 0
    }

    /// Waits until a planner is connected ([`Self::planner_connected`]), up to `timeout`.
    pub fn wait_for_planner(&mut self, timeout: Duration) -> Result<(), BridgeError> {
        let start = Instant::now();
        loop {
            if self.planner_connected() {
                return Ok(());
            }
            if start.elapsed() >= timeout {
                return Err(BridgeError::NoPlanner {
                    prefix: self.cfg.service_prefix.clone(),
                    waited_s: timeout.as_secs_f64(),
                });
            }
            if self.sleep(Duration::from_millis(5)) {
                return Err(BridgeError::Terminated);
            }
        }
    }

    /// The counters since the last call (or since creation), with the round-trip summary.
    pub fn take_stats(&mut self) -> BridgeStats {
        let mut stats = std::mem::take(&mut self.stats);
        stats.round_trip = LatencySummary::from_seconds(&self.round_trip_s);
        stats.terminated = self.terminated;
        self.totals.accumulate(&stats);
        self.all_round_trip_s.append(&mut self.round_trip_s);
        stats
    }

    /// Everything since creation: the sum of all [`Self::take_stats`] results plus the counters
    /// not yet taken, with the round-trip summary over all ticks.
    pub fn total_stats(&self) -> BridgeStats {
        let mut total = self.totals.clone();
        total.accumulate(&self.stats);
        let all: Vec<f64> = self.all_round_trip_s.iter().chain(&self.round_trip_s).copied().collect();
        total.round_trip = LatencySummary::from_seconds(&all);
        total.terminated = self.terminated;
        total
    }

    /// Sleeps through `Node::wait`; true when a termination was requested.
    fn sleep(&mut self, d: Duration) -> bool {
        match self.node.wait(d) {
            Ok(()) => false,
            Err(NodeWaitFailure::TerminationRequest) => {
                self.terminated = true;
                true
            }
            // Some other signal cut the sleep short; a zero wait tells whether it was SIGINT or
            // SIGTERM (both are termination requests to iceoryx2's handler).
            Err(NodeWaitFailure::Interrupt) => {
                if self.node.wait(Duration::ZERO).is_err() {
                    self.terminated = true;
                }
                self.terminated
            }
        }
    }

    /// Drains the subscriber; returns the newest acceptable answer. `own` is the seq of the
    /// frame just published; `accept_earlier` admits valid answers to earlier pending frames.
    fn drain(&mut self, own: u64, accept_earlier: bool) -> Result<Option<PlannedTrajectory>, BridgeError> {
        let mut best: Option<PlannedTrajectory> = None;
        loop {
            let sample = self.plans.receive().map_err(|e| BridgeError::Receive(format!("{e:?}")))?;
            let Some(sample) = sample else { break };
            let plan = *sample.payload();
            drop(sample);
            self.stats.answers_received += 1;
            if let Err(e) = plan.validate() {
                tracing::debug!(scene_seq = plan.scene_seq, error = %e, "invalid answer");
                self.stats.invalid_answers += 1;
                self.own_rejected |= plan.scene_seq == own;
                continue;
            }
            let s = plan.scene_seq;
            if s > own || s == 0 {
                tracing::debug!(scene_seq = s, own, "answer to a frame never published");
                self.stats.invalid_answers += 1;
                continue;
            }
            let usable = s == own || (accept_earlier && s > self.newest_used && self.anchor_of(s).is_some());
            if !usable {
                self.stats.stale_answers += 1;
                continue;
            }
            match best {
                Some(b) if b.scene_seq >= s => self.stats.stale_answers += 1,
                _ => {
                    if best.replace(plan).is_some() {
                        self.stats.stale_answers += 1;
                    }
                }
            }
        }
        Ok(best)
    }

    fn anchor_of(&self, seq: u64) -> Option<&EgoState> {
        self.pending.iter().find(|(s, _)| *s == seq).map(|(_, e)| e)
    }

    /// Stamps `frame` with the next seq and the wall time, publishes it, and waits for the
    /// answer as the mode says. `anchor` is the ego state the frame was built from (kept for
    /// converting late answers).
    pub fn exchange(&mut self, frame: &mut SceneFrame, anchor: &EgoState) -> Result<Exchange, BridgeError> {
        let _span = tracing::debug_span!("bridge_exchange", tick = frame.tick).entered();
        if self.terminated {
            return Ok(Exchange::Terminated);
        }
        let now = Instant::now();
        let slot_end = match self.cfg.mode {
            BridgeMode::LockStep => now + self.cfg.deadline,
            BridgeMode::RealTime => match self.slot_end {
                Some(end) if end > now => end,
                Some(_) => {
                    self.stats.overruns += 1;
                    now + self.cfg.period
                }
                None => now + self.cfg.period,
            },
        };
        let seq = self.next_seq;
        self.next_seq += 1;
        frame.seq = seq;
        frame.timestamp_us = unix_time_us();
        self.pending.push_back((seq, *anchor));
        while self.pending.len() > PENDING_FRAMES {
            self.pending.pop_front();
        }
        let published = Instant::now();
        transport::publish(&self.scenes, frame)?;
        self.stats.frames_published += 1;

        let real_time = self.cfg.mode == BridgeMode::RealTime;
        let mut best: Option<PlannedTrajectory> = None;
        self.own_rejected = false;
        let mut last_liveness_check = published;
        let mut planner_gone = false;
        loop {
            if let Some(p) = self.drain(seq, real_time)? {
                match best {
                    Some(b) if b.scene_seq >= p.scene_seq => self.stats.stale_answers += 1,
                    _ => {
                        if p.scene_seq == seq {
                            self.round_trip_s.push(published.elapsed().as_secs_f64());
                        }
                        if best.replace(p).is_some() {
                            self.stats.stale_answers += 1;
                        }
                    }
                }
                if !real_time {
                    break;
                }
            }
            if !real_time && self.own_rejected {
                break;
            }
            let now = Instant::now();
            if now >= slot_end {
                break;
            }
            // Lock-step: a dead planner will never answer; do not sit out the deadline.
            if !real_time && now - last_liveness_check >= LIVENESS_CHECK {
                last_liveness_check = now;
                if !self.planner_connected() {
                    planner_gone = true;
                    break;
                }
            }
            if now - published < self.cfg.spin {
                std::thread::yield_now();
            } else if self.sleep(self.cfg.poll_interval.min(slot_end - now)) {
                return Ok(Exchange::Terminated);
            }
        }
        if real_time {
            self.slot_end = Some(slot_end + self.cfg.period);
        }
        Ok(match best {
            Some(p) => {
                self.newest_used = p.scene_seq;
                if p.scene_seq == seq {
                    self.stats.answers_used += 1;
                    Exchange::Answer(p)
                } else {
                    self.stats.late_answers += 1;
                    Exchange::Late(p)
                }
            }
            None => {
                self.stats.misses += 1;
                if planner_gone || !self.planner_connected() {
                    self.stats.misses_planner_absent += 1;
                }
                Exchange::Miss
            }
        })
    }
}

impl Planner for RemotePlanner {
    fn name(&self) -> &str {
        &self.cfg.planner_name
    }

    /// A new scenario: answers to earlier scenarios' frames become stale, the real-time clock
    /// restarts.
    fn initialize(&mut self, _init: &PlannerInitialization) -> Result<(), PlannerError> {
        self.pending.clear();
        self.newest_used = self.next_seq.saturating_sub(1);
        self.slot_end = None;
        self.commands_sent = 0;
        if std::mem::take(&mut self.commands_to_clear) {
            self.publish_command(|seq, now| InstructionCommand::new(seq, now, InstructionKind::Clear, None, 0.0, None))
                .map_err(|e| PlannerError::Failed(e.to_string()))?;
        }
        Ok(())
    }

    fn compute_trajectory(&mut self, input: &PlannerInput) -> Result<Trajectory, PlannerError> {
        if self.terminated {
            return Err(PlannerError::Failed("terminated by signal".into()));
        }
        // Commands issued by now reach the receivers before this tick's frame.
        while let Some(c) = input.commands.get(self.commands_sent) {
            self.publish_command(|seq, now| instruction_command(c, seq, now))
                .map_err(|e| PlannerError::Failed(e.to_string()))?;
            self.commands_sent += 1;
            self.commands_to_clear = true;
        }
        let mut frame = std::mem::replace(&mut self.frame, SceneFrame::boxed_zeroed());
        ObservationBuilder::new(input.map, input.route_roadblocks, self.cfg.observation.clone())
            .fill(input, &mut frame);
        let anchor = *input.current_ego();
        let outcome = self.exchange(&mut frame, &anchor);
        self.frame = frame;
        match outcome.map_err(|e| PlannerError::Failed(e.to_string()))? {
            Exchange::Answer(p) => Ok(plan_to_trajectory(&anchor, &p)),
            Exchange::Late(p) => match self.anchor_of(p.scene_seq) {
                Some(a) => Ok(plan_to_trajectory(a, &p)),
                None => Err(PlannerError::Failed(format!("no frame state kept for scene {}", p.scene_seq))),
            },
            Exchange::Miss => {
                Err(PlannerError::Failed(format!("no valid answer to scene tick {} by the deadline", input.iteration)))
            }
            Exchange::Terminated => Err(PlannerError::Failed("terminated by signal".into())),
        }
    }
}

/// Seconds as whole microseconds, saturating (for the `u32` timing fields of the protocol).
pub fn duration_us_u32(d: Duration) -> u32 {
    (d.as_secs_f64() * US_PER_S).min(u32::MAX as f64) as u32
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stats_accumulate_counters_and_summaries_cover_the_samples() {
        let mut a = BridgeStats { frames_published: 3, misses: 1, invalid_answers: 2, ..BridgeStats::default() };
        let b = BridgeStats { frames_published: 4, stale_answers: 5, terminated: true, ..BridgeStats::default() };
        a.accumulate(&b);
        assert_eq!((a.frames_published, a.misses, a.invalid_answers, a.stale_answers), (7, 1, 2, 5));
        assert!(a.terminated);
        let s = LatencySummary::from_seconds(&[0.001, 0.002, 0.003]);
        assert_eq!((s.p50_ms, s.max_ms), (2.0, 3.0));
        assert_eq!(LatencySummary::from_seconds(&[]), LatencySummary::default());
        assert!(a.to_string().contains("| misses | 1 |"));
    }

    #[test]
    fn no_planner_is_a_typed_error_and_a_lone_exchange_misses() {
        let prefix = format!("adunit-{}-lone", std::process::id());
        let cfg =
            BridgeConfig { service_prefix: prefix, deadline: Duration::from_millis(5), ..BridgeConfig::default() };
        let mut remote = RemotePlanner::new(cfg).unwrap();
        assert!(!remote.planner_connected());
        assert!(matches!(remote.wait_for_planner(Duration::ZERO), Err(BridgeError::NoPlanner { .. })));
        let mut frame = SceneFrame::boxed_zeroed();
        assert_eq!(remote.exchange(&mut frame, &EgoState::default()).unwrap(), Exchange::Miss);
        assert_eq!(frame.seq, 1);
        let stats = remote.take_stats();
        assert_eq!((stats.frames_published, stats.misses, stats.misses_planner_absent), (1, 1, 1));
        assert_eq!(remote.total_stats().misses, 1);
    }
}
