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
//!
//! Skips: no scene yet → wait; an invalid scene (failed `validate()`) → counted by the caller
//! ([`Scheduler::note_invalid`]), the previous valid scene stays in use; a scene published
//! before the last computed one (by wall clock) → counted as stale, never computed.

use asyncdriver_protocol::SceneFrame;
use std::time::{Duration, Instant};

/// Default minimum time between two scene-triggered computations.
pub const DEFAULT_MIN_PERIOD: Duration = Duration::from_millis(300);

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ScheduleConfig {
    pub min_period: Duration,
    /// `Some(N)`: compute on scene ticks 0, N, 2N, … only (N ≥ 1).
    pub frame_interval: Option<u64>,
}

impl Default for ScheduleConfig {
    fn default() -> Self {
        Self { min_period: DEFAULT_MIN_PERIOD, frame_interval: None }
    }
}

/// Why a computation runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Trigger {
    NewScene,
    InstructionChange,
    FrameInterval,
}

impl Trigger {
    pub fn name(self) -> &'static str {
        match self {
            Trigger::NewScene => "new_scene",
            Trigger::InstructionChange => "instruction_change",
            Trigger::FrameInterval => "frame_interval",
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
    /// Scenes the engine refused or failed on (counted by the daemon).
    pub compute_error: u64,
}

/// Identity of a scene for ordering decisions.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SceneStamp {
    pub seq: u64,
    pub tick: u64,
    /// Wall-clock publish time (µs since the UNIX epoch).
    pub timestamp_us: u64,
}

impl SceneStamp {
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
    /// Whether any valid scene has arrived.
    have_scene: bool,
    instruction_changed: bool,
    skips: SkipCounters,
}

impl Scheduler {
    pub fn new(cfg: ScheduleConfig) -> Self {
        Self {
            cfg,
            pending: None,
            last: None,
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
        match self.last {
            Some((_, at)) if now.duration_since(at) < self.cfg.min_period => None,
            _ => Some(Trigger::NewScene),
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
        Some(self.last.map_or(Duration::ZERO, |(_, at)| self.cfg.min_period.saturating_sub(now.duration_since(at))))
    }

    /// A computation on `stamp` started at `started`.
    pub fn computed(&mut self, stamp: SceneStamp, started: Instant) {
        self.last = Some((stamp, started));
        self.pending = None;
        self.instruction_changed = false;
    }

    pub fn skips(&self) -> SkipCounters {
        self.skips
    }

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
        let mut s = Scheduler::new(ScheduleConfig { min_period: 300 * MS, frame_interval: None });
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
        let mut s = Scheduler::new(ScheduleConfig { min_period: Duration::from_secs(100), frame_interval: Some(3) });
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
