//! The deployment stop guard: a deterministic layer that makes an operator's `stop` hold.
//!
//! The guard reads the operator commands itself (the instruction queue, beside the LLM daemon).
//! While a `stop` is in force (issued, not resumed or cleared, TTL not passed) it checks every
//! plan: a plan must be at least as slow, pose by pose, as a [`GUARD_DECEL`] stop from the
//! current speed (plus [`SPEED_TOLERANCE_MPS`]); otherwise the validator's comfortable stop
//! replaces it. Off when learned compliance is measured: then the LLM's feature is the only path
//! by which a command can shape the plan.

use asyncdriver_protocol::dims::PLAN_POSES as T;
use asyncdriver_protocol::{InstructionCommand, InstructionKind, PlannedPose};

/// The slowest stop a plan may still be following (m/s²).
pub const GUARD_DECEL: f32 = 1.5;
/// Speed a plan may exceed that profile by (m/s).
pub const SPEED_TOLERANCE_MPS: f32 = 0.5;
/// Time between planned poses (s).
const POSE_DT: f32 = 0.1;

/// Counters of the guard (for `--stats-out`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct StopGuardCounters {
    /// Commands read from the queue.
    pub commands: u64,
    /// Stops that came into force.
    pub stops: u64,
    /// Plans replaced by the comfortable stop.
    pub overrides: u64,
}

/// The stop in force, if any, and the counters.
#[derive(Debug, Clone, Default)]
pub struct StopGuard {
    /// Expiry of the stop in force (µs since the UNIX epoch; `u64::MAX` = until resumed).
    active_until_us: Option<u64>,
    counters: StopGuardCounters,
}

impl StopGuard {
    /// A guard with no stop in force and zero counters.
    pub fn new() -> Self {
        Self::default()
    }

    /// Takes one command (already validated by the queue): `stop` starts a hold, `resume` and
    /// `clear` end it, everything else leaves it.
    pub fn apply(&mut self, cmd: &InstructionCommand) {
        self.counters.commands += 1;
        match cmd.kind() {
            Ok(InstructionKind::Stop) => {
                self.active_until_us = Some(cmd.expires_us().unwrap_or(u64::MAX));
                self.counters.stops += 1;
            }
            Ok(InstructionKind::Resume | InstructionKind::Clear) => self.active_until_us = None,
            _ => {}
        }
    }

    /// Whether a stop is in force at wall-clock time `now_us`.
    pub fn active(&mut self, now_us: u64) -> bool {
        if self.active_until_us.is_some_and(|end| now_us >= end) {
            self.active_until_us = None;
        }
        self.active_until_us.is_some()
    }

    /// Whether `poses` (planned from speed `v0`) fail to slow towards rest: some pose is faster
    /// than a [`GUARD_DECEL`] stop from `v0` allows.
    pub fn plan_ignores_stop(poses: &[PlannedPose; T], v0: f32) -> bool {
        let v0 = if v0.is_finite() { v0.max(0.0) } else { 0.0 };
        poses.iter().enumerate().any(|(k, p)| {
            let t = (k + 1) as f32 * POSE_DT;
            let allowed = (v0 - GUARD_DECEL * t).max(0.0) + SPEED_TOLERANCE_MPS;
            // A NaN speed is never within the profile.
            p.speed.is_nan() || p.speed > allowed
        })
    }

    /// Counts one replaced plan.
    pub fn record_override(&mut self) {
        self.counters.overrides += 1;
    }

    /// Counts since [`StopGuard::new`].
    pub fn counters(&self) -> StopGuardCounters {
        self.counters
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn plan(speed: impl Fn(f32) -> f32) -> [PlannedPose; T] {
        let mut poses = [PlannedPose::ZERO; T];
        for (k, p) in poses.iter_mut().enumerate() {
            p.speed = speed((k + 1) as f32 * POSE_DT);
        }
        poses
    }

    #[test]
    fn stop_holds_until_resume_clear_or_ttl() {
        let mut g = StopGuard::new();
        assert!(!g.active(0));
        g.apply(&InstructionCommand::new(1, 1_000_000, InstructionKind::Stop, None, 0.0, None).unwrap());
        assert!(g.active(u64::MAX - 1));
        g.apply(&InstructionCommand::new(2, 2_000_000, InstructionKind::TurnLeft, None, 0.0, None).unwrap());
        assert!(g.active(3_000_000), "a manoeuvre does not lift the stop");
        g.apply(&InstructionCommand::new(3, 3_000_000, InstructionKind::Resume, None, 0.0, None).unwrap());
        assert!(!g.active(3_000_000));
        g.apply(&InstructionCommand::new(4, 4_000_000, InstructionKind::Stop, None, 2.0, None).unwrap());
        assert!(g.active(5_999_999) && !g.active(6_000_000));
        g.apply(&InstructionCommand::new(5, 7_000_000, InstructionKind::Stop, None, 0.0, None).unwrap());
        g.apply(&InstructionCommand::new(6, 7_000_000, InstructionKind::Clear, None, 0.0, None).unwrap());
        assert!(!g.active(7_000_000));
        assert_eq!(g.counters(), StopGuardCounters { commands: 6, stops: 3, overrides: 0 });
    }

    #[test]
    fn plans_that_keep_speed_are_caught_and_stopping_ones_pass() {
        // Cruising at 10 m/s: ignores the stop.
        assert!(StopGuard::plan_ignores_stop(&plan(|_| 10.0), 10.0));
        // A 2.5 m/s² stop: slows towards rest.
        assert!(!StopGuard::plan_ignores_stop(&plan(|t| (10.0 - 2.5 * t).max(0.0)), 10.0));
        // A 1 m/s² slow-down is too lazy.
        assert!(StopGuard::plan_ignores_stop(&plan(|t| (10.0 - 1.0 * t).max(0.0)), 10.0));
        // At rest, creeping off at 1 m/s is caught; standing is fine.
        assert!(StopGuard::plan_ignores_stop(&plan(|_| 1.0), 0.0));
        assert!(!StopGuard::plan_ignores_stop(&plan(|_| 0.0), 0.0));
        // NaN speeds in a plan never pass.
        assert!(StopGuard::plan_ignores_stop(&plan(|_| f32::NAN), 0.0));
    }
}
