//! When the daemon computes a feature.
//!
//! Triggers, checked once per loop pass:
//! - **Instruction change** (an operator command or a TTL expiry changed the text): at once,
//!   on the newest scene, in every mode.
//! - **New scene**, period mode (default): once [`ScheduleConfig::min_period`] has passed since
//!   the last computation started; a scene that arrives earlier waits, and only the newest one
//!   is computed when the period is over.
//! - **Frame interval N** (`--frame-interval N`, the paper's experiments, fact sheet §5): only
//!   scenes whose tick is a multiple of N (0, N, 2N, …), with no period; other ticks are
//!   counted as off-interval. A multiple that arrives while a computation runs is missed, as
//!   it would be on a vehicle.
//! - **Event-triggered** (`--event-triggered`): a scene is computed only when it differs from
//!   the last computed one beyond [`EventThresholds`] (the ego moved or changed speed, the
//!   light of the nearest lane or the routing manoeuvre changed, the count of agents close by
//!   changed), or when the last feature is `max_silence` old (a keep-alive below the planner's
//!   feature age limit, so that a quiet scene does not switch injection off). Each arrival
//!   judged like the last computed scene is counted as unchanged (a classification of
//!   arrivals: such a scene is also counted as superseded when a newer one replaces it, or
//!   computed by the keep-alive). The minimum period still applies.
//!
//! Skips: no scene yet → wait; an invalid scene (failed `validate()`) → counted by the caller
//! ([`Scheduler::note_invalid`]), the previous valid scene stays in use; a scene published
//! before the last computed one (by wall clock) → counted as stale, never computed.

use asyncdriver_protocol::SceneFrame;
use asyncdriver_protocol::dims::{lane, neighbor};
use std::time::{Duration, Instant};

/// Default minimum time between two scene-triggered computations.
pub const DEFAULT_MIN_PERIOD: Duration = Duration::from_millis(300);

/// Which triggers are on (see the module docs).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ScheduleConfig {
    /// Shortest time between the starts of two scene-triggered computations; instruction
    /// changes and the frame-interval mode are not held to it.
    pub min_period: Duration,
    /// `Some(N)`: compute on scene ticks 0, N, 2N, … only (N ≥ 1).
    pub frame_interval: Option<u64>,
    /// `Some`: event-triggered (see the module docs); excludes `frame_interval`.
    pub event: Option<EventThresholds>,
}

impl Default for ScheduleConfig {
    fn default() -> Self {
        Self { min_period: DEFAULT_MIN_PERIOD, frame_interval: None, event: None }
    }
}

/// When a scene counts as changed in the event-triggered mode.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EventThresholds {
    /// The ego moved this far (m, map frame).
    pub moved_m: f64,
    /// The ego's speed changed by this much (m/s).
    pub speed_mps: f64,
    /// Agents within this distance of the ego (m) are counted; a change of the count triggers.
    pub near_m: f32,
    /// A feature this old is refreshed whatever the scene.
    pub max_silence: Duration,
}

impl Default for EventThresholds {
    fn default() -> Self {
        Self { moved_m: 10.0, speed_mps: 2.0, near_m: 25.0, max_silence: Duration::from_millis(1500) }
    }
}

/// What the event-triggered mode compares between scenes.
#[derive(Debug, Clone, PartialEq)]
pub struct SceneSignature {
    position: [f64; 2],
    speed: f64,
    /// The light of the nearest lane (index into the one-hot; `None`: no lane).
    light: Option<usize>,
    /// The routing instruction's words without its numbers ("turn left in meters. ").
    manoeuvre: String,
    /// Agents within [`EventThresholds::near_m`].
    near_agents: usize,
}

impl SceneSignature {
    /// The signature of `frame`: ego position and speed, the nearest lane's light, the routing
    /// manoeuvre and the number of agents within `thresholds.near_m`.
    pub fn of(frame: &SceneFrame, thresholds: &EventThresholds) -> Self {
        let light = (frame.lane_count > 0).then(|| {
            let one_hot = &frame.map_lanes[0][0][lane::LIGHT_ONE_HOT];
            one_hot.iter().enumerate().max_by(|a, b| a.1.total_cmp(b.1)).map_or(0, |(i, _)| i)
        });
        let near_agents = frame.neighbor_agents_past
            [..(frame.neighbor_count as usize).min(frame.neighbor_agents_past.len())]
            .iter()
            .filter(|past| {
                let now = &past[past.len() - 1];
                now[neighbor::X].hypot(now[neighbor::Y]) <= thresholds.near_m
            })
            .count();
        Self {
            position: [frame.ego_pose_global[0], frame.ego_pose_global[1]],
            speed: f64::from(frame.ego_speed),
            light,
            manoeuvre: frame
                .instruction
                .as_str("instruction")
                .unwrap_or_default()
                .chars()
                .filter(|c| !c.is_ascii_digit() && *c != '.')
                .collect(),
            near_agents,
        }
    }

    /// Why `self` differs from `last` beyond the thresholds, or `None` where it does not.
    pub fn change_since(&self, last: &SceneSignature, t: &EventThresholds) -> Option<&'static str> {
        let moved = (self.position[0] - last.position[0]).hypot(self.position[1] - last.position[1]);
        if moved >= t.moved_m {
            Some("moved")
        } else if (self.speed - last.speed).abs() >= t.speed_mps {
            Some("speed")
        } else if self.light != last.light {
            Some("light")
        } else if self.manoeuvre != last.manoeuvre {
            Some("manoeuvre")
        } else if self.near_agents != last.near_agents {
            Some("agents")
        } else {
            None
        }
    }
}

/// Why a computation runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Trigger {
    /// Period mode: a new scene once the minimum period has passed.
    NewScene,
    /// An operator command or a TTL expiry changed the instruction text.
    InstructionChange,
    /// Frame-interval mode: a scene on a tick that is a multiple of N.
    FrameInterval,
    /// Event-triggered: the scene changed beyond the thresholds.
    SceneChange,
    /// Event-triggered: the last feature reached `max_silence`.
    KeepAlive,
}

impl Trigger {
    /// Snake-case name for logs and stats.
    pub fn name(self) -> &'static str {
        match self {
            Trigger::NewScene => "new_scene",
            Trigger::InstructionChange => "instruction_change",
            Trigger::FrameInterval => "frame_interval",
            Trigger::SceneChange => "scene_change",
            Trigger::KeepAlive => "keep_alive",
        }
    }
}

/// Counters of skipped scenes, by reason.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct SkipCounters {
    /// Newest samples that failed `validate()`.
    pub invalid: u64,
    /// Scenes published before the last computed one.
    pub stale: u64,
    /// Frame-interval mode: scenes on a tick that is not a multiple of N.
    pub off_interval: u64,
    /// Period mode: scenes replaced by a newer one before the period passed.
    pub superseded: u64,
    /// Event-triggered mode: scenes too like the last computed one.
    pub unchanged: u64,
    /// Scenes the engine refused or failed on (counted by the daemon).
    pub compute_error: u64,
}

/// Identity of a scene for ordering decisions.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SceneStamp {
    /// The scene publisher's sequence number.
    pub seq: u64,
    /// Simulation tick of the scene.
    pub tick: u64,
    /// Wall-clock publish time (µs since the UNIX epoch).
    pub timestamp_us: u64,
}

impl SceneStamp {
    /// The stamp of `frame`.
    pub fn of(frame: &SceneFrame) -> Self {
        Self { seq: frame.seq, tick: frame.tick, timestamp_us: frame.timestamp_us }
    }
}

/// The trigger state machine (pure: the caller passes the clock).
#[derive(Debug, Clone)]
pub struct Scheduler {
    cfg: ScheduleConfig,
    /// The newest scene not yet computed, if it qualifies.
    pending: Option<SceneStamp>,
    /// The scene of the last computation and when it started.
    last: Option<(SceneStamp, Instant)>,
    /// Event-triggered: the signature of the last computed scene, and of the pending one.
    last_signature: Option<SceneSignature>,
    pending_signature: Option<SceneSignature>,
    /// Event-triggered: the pending scene differs from the last computed one.
    pending_changed: bool,
    /// Whether any valid scene has arrived.
    have_scene: bool,
    instruction_changed: bool,
    skips: SkipCounters,
}

impl Scheduler {
    /// A scheduler with no scene yet and zero counters.
    pub fn new(cfg: ScheduleConfig) -> Self {
        Self {
            cfg,
            pending: None,
            last: None,
            last_signature: None,
            pending_signature: None,
            pending_changed: false,
            have_scene: false,
            instruction_changed: false,
            skips: SkipCounters::default(),
        }
    }

    /// A newest scene failed validation (the caller keeps using the previous valid one).
    pub fn note_invalid(&mut self) {
        self.skips.invalid += 1;
    }

    /// The engine failed on the scene it was given.
    pub fn note_compute_error(&mut self) {
        self.skips.compute_error += 1;
    }

    /// A new valid scene arrived. Returns `false` when it is skipped (stale or off-interval);
    /// the caller then keeps computing on the scene it had (instruction changes use it).
    pub fn on_scene(&mut self, stamp: SceneStamp) -> bool {
        if let Some((last, _)) = self.last
            && stamp.timestamp_us < last.timestamp_us
        {
            self.skips.stale += 1;
            return false;
        }
        if let Some(n) = self.cfg.frame_interval
            && !stamp.tick.is_multiple_of(n.max(1))
        {
            self.skips.off_interval += 1;
            // The scene is still the newest view of the world for an instruction change.
            self.have_scene = true;
            return true;
        }
        if self.pending.replace(stamp).is_some() {
            self.skips.superseded += 1;
        }
        self.have_scene = true;
        true
    }

    /// Event-triggered mode: the signature of the scene just passed to [`Self::on_scene`]
    /// (ignored in the other modes). A scene like the last computed one waits for the keep-alive.
    pub fn on_scene_signature(&mut self, signature: SceneSignature) {
        let Some(thresholds) = self.cfg.event else { return };
        let changed = match &self.last_signature {
            None => true,
            Some(last) => signature.change_since(last, &thresholds).is_some(),
        };
        if !changed {
            self.skips.unchanged += 1;
        }
        self.pending_changed |= changed;
        self.pending_signature = Some(signature);
    }

    /// The operator's instruction changed.
    pub fn on_instruction_change(&mut self) {
        self.instruction_changed = true;
    }

    /// Whether to compute now, and why. The caller then computes on its newest scene and calls
    /// [`Self::computed`].
    pub fn decide(&self, now: Instant) -> Option<Trigger> {
        if !self.have_scene {
            return None;
        }
        if self.instruction_changed {
            return Some(Trigger::InstructionChange);
        }
        self.pending?;
        if self.cfg.frame_interval.is_some() {
            return Some(Trigger::FrameInterval);
        }
        let since_last = self.last.map(|(_, at)| now.duration_since(at));
        if since_last.is_some_and(|d| d < self.cfg.min_period) {
            return None;
        }
        match self.cfg.event {
            None => Some(Trigger::NewScene),
            Some(_) if self.pending_changed => Some(Trigger::SceneChange),
            Some(t) if since_last.is_none_or(|d| d >= t.max_silence) => Some(Trigger::KeepAlive),
            Some(_) => None,
        }
    }

    /// How long until [`Self::decide`] may say yes without new input (for the loop's sleep).
    pub fn time_to_due(&self, now: Instant) -> Option<Duration> {
        if !self.have_scene {
            return None;
        }
        if self.instruction_changed {
            return Some(Duration::ZERO);
        }
        self.pending?;
        if self.cfg.frame_interval.is_some() {
            return Some(Duration::ZERO);
        }
        let since_last = self.last.map_or(Duration::MAX, |(_, at)| now.duration_since(at));
        let wait = match self.cfg.event {
            Some(t) if !self.pending_changed => t.max_silence.max(self.cfg.min_period),
            _ => self.cfg.min_period,
        };
        Some(wait.saturating_sub(since_last))
    }

    /// A computation on `stamp` started at `started`.
    pub fn computed(&mut self, stamp: SceneStamp, started: Instant) {
        self.last = Some((stamp, started));
        self.pending = None;
        self.instruction_changed = false;
        if let Some(signature) = self.pending_signature.take() {
            self.last_signature = Some(signature);
        }
        self.pending_changed = false;
    }

    /// Skipped scenes so far, by reason.
    pub fn skips(&self) -> SkipCounters {
        self.skips
    }

    /// The configuration it was made with.
    pub fn config(&self) -> ScheduleConfig {
        self.cfg
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn stamp(seq: u64, tick: u64) -> SceneStamp {
        SceneStamp { seq, tick, timestamp_us: 1_000 + seq * 100_000 }
    }

    const MS: Duration = Duration::from_millis(1);

    #[test]
    fn waits_for_the_first_scene() {
        let mut s = Scheduler::new(ScheduleConfig::default());
        let t0 = Instant::now();
        assert_eq!(s.decide(t0), None);
        s.on_instruction_change();
        assert_eq!(s.decide(t0), None, "an instruction without a scene waits");
        assert!(s.on_scene(stamp(1, 0)));
        assert_eq!(s.decide(t0), Some(Trigger::InstructionChange));
    }

    #[test]
    fn new_scenes_respect_the_minimum_period() {
        let mut s = Scheduler::new(ScheduleConfig { min_period: 300 * MS, ..ScheduleConfig::default() });
        let t0 = Instant::now();
        s.on_scene(stamp(1, 0));
        assert_eq!(s.decide(t0), Some(Trigger::NewScene));
        s.computed(stamp(1, 0), t0);
        assert_eq!(s.decide(t0 + 500 * MS), None, "nothing new");
        s.on_scene(stamp(2, 1));
        s.on_scene(stamp(3, 2));
        assert_eq!(s.skips().superseded, 1);
        assert_eq!(s.decide(t0 + 100 * MS), None);
        assert_eq!(s.time_to_due(t0 + 100 * MS), Some(200 * MS));
        assert_eq!(s.decide(t0 + 300 * MS), Some(Trigger::NewScene));
        // An instruction change does not wait for the period.
        s.computed(stamp(3, 2), t0 + 300 * MS);
        s.on_instruction_change();
        assert_eq!(s.decide(t0 + 301 * MS), Some(Trigger::InstructionChange));
        assert_eq!(s.time_to_due(t0 + 301 * MS), Some(Duration::ZERO));
    }

    #[test]
    fn stale_scenes_are_skipped() {
        let mut s = Scheduler::new(ScheduleConfig::default());
        let t0 = Instant::now();
        s.on_scene(stamp(5, 5));
        s.computed(stamp(5, 5), t0);
        assert!(!s.on_scene(stamp(4, 4)));
        assert_eq!(s.skips().stale, 1);
        assert_eq!(s.decide(t0 + Duration::from_secs(1)), None);
        // A restarted publisher (seq and tick from 0) with a newer publish time is not stale.
        let restarted = SceneStamp { seq: 1, tick: 0, timestamp_us: stamp(6, 0).timestamp_us };
        assert!(s.on_scene(restarted));
        assert_eq!(s.decide(t0 + Duration::from_secs(1)), Some(Trigger::NewScene));
    }

    #[test]
    fn frame_interval_computes_on_multiples_of_n() {
        let mut s = Scheduler::new(ScheduleConfig {
            min_period: Duration::from_secs(100),
            frame_interval: Some(3),
            ..ScheduleConfig::default()
        });
        let t0 = Instant::now();
        let mut computed = Vec::new();
        for tick in 0..10u64 {
            s.on_scene(stamp(tick + 1, tick));
            if let Some(trigger) = s.decide(t0) {
                assert_eq!(trigger, Trigger::FrameInterval);
                computed.push(tick);
                s.computed(stamp(tick + 1, tick), t0);
            }
        }
        assert_eq!(computed, [0, 3, 6, 9], "no period applies in interval mode");
        assert_eq!(s.skips().off_interval, 6);
        // Instruction changes still apply at once, on the newest (off-interval) scene.
        s.on_scene(stamp(11, 10));
        s.on_instruction_change();
        assert_eq!(s.decide(t0), Some(Trigger::InstructionChange));
    }

    fn frame_at(x: f64, speed: f32, instruction: &str) -> Box<SceneFrame> {
        let mut f = SceneFrame::boxed_zeroed();
        f.ego_pose_global = [x, 0.0, 0.0];
        f.ego_speed = speed;
        f.instruction.set(instruction, "instruction").unwrap();
        f
    }

    #[test]
    fn event_mode_computes_on_change_and_keeps_the_feature_alive() {
        let t = EventThresholds { max_silence: 1000 * MS, ..EventThresholds::default() };
        let mut s =
            Scheduler::new(ScheduleConfig { min_period: 100 * MS, event: Some(t), ..ScheduleConfig::default() });
        let t0 = Instant::now();
        let feed = |s: &mut Scheduler, seq: u64, frame: &SceneFrame| {
            s.on_scene(stamp(seq, seq));
            s.on_scene_signature(SceneSignature::of(frame, &t));
        };
        feed(&mut s, 1, &frame_at(0.0, 5.0, "turn left in 30.5 meters. "));
        assert_eq!(s.decide(t0), Some(Trigger::SceneChange), "the first scene is a change");
        s.computed(stamp(1, 1), t0);
        // 2 m on, the distance in the instruction shrinks: the same scene for the LLM.
        feed(&mut s, 2, &frame_at(2.0, 5.5, "turn left in 28.5 meters. "));
        assert_eq!(s.decide(t0 + 200 * MS), None);
        assert_eq!(s.skips().unchanged, 1);
        assert_eq!(s.time_to_due(t0 + 200 * MS), Some(800 * MS), "the keep-alive is due");
        assert_eq!(s.decide(t0 + 1000 * MS), Some(Trigger::KeepAlive));
        s.computed(stamp(2, 2), t0 + 1000 * MS);
        // Each kind of change triggers, within the minimum period's limit.
        let changes = [
            frame_at(13.0, 5.5, "turn left in 17.5 meters. "),
            frame_at(2.0, 8.0, "turn left in 28.5 meters. "),
            frame_at(2.0, 5.5, "go straight in 28.5 meters. "),
        ];
        let mut at = t0 + 1000 * MS;
        for (i, frame) in changes.iter().enumerate() {
            let seq = 3 + 2 * i as u64;
            feed(&mut s, seq, frame);
            assert_eq!(s.decide(at + 50 * MS), None, "change {i} waits for the minimum period");
            at += 100 * MS;
            assert_eq!(s.decide(at), Some(Trigger::SceneChange), "change {i}");
            s.computed(stamp(seq, seq), at);
            // Back to the reference scene: that is a change again, so compute it too.
            feed(&mut s, seq + 1, &frame_at(2.0, 5.5, "turn left in 28.5 meters. "));
            at += 100 * MS;
            assert_eq!(s.decide(at), Some(Trigger::SceneChange), "back from change {i}");
            s.computed(stamp(seq + 1, seq + 1), at);
        }
        // An agent coming within 25 m, and a light turning red on the nearest lane.
        let mut close = frame_at(2.0, 5.5, "turn left in 28.5 meters. ");
        close.neighbor_count = 1;
        let last = close.neighbor_agents_past[0].len() - 1;
        close.neighbor_agents_past[0][last][neighbor::X] = 12.0;
        let reference = SceneSignature::of(&frame_at(2.0, 5.5, "turn left in 28.5 meters. "), &t);
        assert_eq!(SceneSignature::of(&close, &t).change_since(&reference, &t), Some("agents"));
        let mut red = frame_at(2.0, 5.5, "turn left in 28.5 meters. ");
        red.lane_count = 1;
        red.map_lanes[0][0][lane::LIGHT_RED] = 1.0;
        let mut green = red.clone();
        green.map_lanes[0][0][lane::LIGHT_RED] = 0.0;
        green.map_lanes[0][0][lane::LIGHT_GREEN] = 1.0;
        assert_eq!(SceneSignature::of(&red, &t).change_since(&SceneSignature::of(&green, &t), &t), Some("light"));
    }

    #[test]
    fn invalid_and_failed_scenes_are_counted() {
        let mut s = Scheduler::new(ScheduleConfig::default());
        s.note_invalid();
        s.note_invalid();
        s.note_compute_error();
        assert_eq!(s.decide(Instant::now()), None);
        assert_eq!((s.skips().invalid, s.skips().compute_error), (2, 1));
    }
}
