//! [`TrajectoryValidator`]: the last gate before a plan leaves the planner (issue 5 item 4).
//!
//! Every plan is checked for finite values, kinematic limits (speed, acceleration, jerk,
//! curvature, yaw rate), a start near the ego and continuity with the last valid plan (the
//! position both give for the first step, compared in the current ego frame). A plan that fails
//! is replaced according to [`FailureAction`]: the last valid plan shifted to the current time,
//! or a comfortable stop. Both replacements are counted.

use asyncdriver_protocol::PlannedPose;
use asyncdriver_protocol::SceneFrame;
use asyncdriver_protocol::dims::{PLAN_POSES, STEP_S};
use serde::{Deserialize, Serialize};

use crate::path::{ReferencePath, wrap_angle};
use crate::postprocess::comfortable_stop;

const T: usize = PLAN_POSES;

/// What replaces a plan that fails validation.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FailureAction {
    /// The last valid plan, shifted to the current time; a comfortable stop when there is none
    /// or it is older than `max_republish_age_s`.
    #[default]
    RepublishLast,
    /// A comfortable stop along the reference path (straight ahead without one).
    ComfortableStop,
}

/// Limits of [`TrajectoryValidator`]; every field has a default.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ValidatorConfig {
    /// Lowest allowed pose speed (m/s).
    pub min_speed: f64,
    /// Highest allowed pose speed (m/s).
    pub max_speed: f64,
    /// Lowest allowed longitudinal acceleration (m/s², negative).
    pub min_acceleration: f64,
    /// Highest allowed longitudinal acceleration (m/s²).
    pub max_acceleration: f64,
    /// Largest |Δa/Δt| between poses (m/s³).
    pub max_jerk: f64,
    /// Largest |Δheading/Δdistance| over steps longer than `curvature_min_step_m` (1/m).
    pub max_curvature: f64,
    /// Steps this short or shorter are not checked for curvature, where a heading change
    /// over a tiny distance means nothing (m).
    pub curvature_min_step_m: f64,
    /// Largest |Δheading/Δt| (rad/s).
    pub max_yaw_rate: f64,
    /// The first pose may be at most `speed·0.1 s + this` from the ego (m).
    pub max_start_offset_m: f64,
    /// Largest distance between the first pose and the last valid plan at the same time (m).
    pub max_jump_m: f64,
    /// What replaces a plan that fails.
    pub action: FailureAction,
    /// Oldest last-valid plan that is republished (s).
    pub max_republish_age_s: f64,
    /// Deceleration of the comfortable stop (m/s²).
    pub stop_deceleration: f64,
}

impl Default for ValidatorConfig {
    fn default() -> Self {
        Self {
            min_speed: -0.5,
            max_speed: 40.0,
            min_acceleration: -9.8,
            max_acceleration: 9.8,
            max_jerk: 100.0,
            max_curvature: 0.5,
            curvature_min_step_m: 0.2,
            max_yaw_rate: 1.5,
            max_start_offset_m: 1.5,
            max_jump_m: 2.0,
            action: FailureAction::RepublishLast,
            max_republish_age_s: 1.0,
            stop_deceleration: 3.0,
        }
    }
}

/// Why a plan failed; `index` is the pose (0-based).
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum ValidationFailure {
    /// A pose has a NaN or infinite position, heading, speed or acceleration.
    #[error("pose {index} has a non-finite value")]
    NonFinite {
        /// Pose index (0-based).
        index: usize,
    },
    /// A pose's speed is outside `min_speed..=max_speed`.
    #[error("pose {index}: speed {value:.2} m/s outside the limits")]
    Speed {
        /// Pose index (0-based).
        index: usize,
        /// The pose's speed (m/s).
        value: f64,
    },
    /// A pose's acceleration is outside `min_acceleration..=max_acceleration`.
    #[error("pose {index}: acceleration {value:.2} m/s² outside the limits")]
    Acceleration {
        /// Pose index (0-based).
        index: usize,
        /// The pose's acceleration (m/s²).
        value: f64,
    },
    /// The acceleration changes faster than `max_jerk` (from the second pose on).
    #[error("pose {index}: jerk {value:.1} m/s³ over the limit")]
    Jerk {
        /// Pose index (0-based).
        index: usize,
        /// Jerk from the previous pose (m/s³).
        value: f64,
    },
    /// The heading turns more than `max_curvature` per metre travelled.
    #[error("pose {index}: curvature {value:.3} 1/m over the limit")]
    Curvature {
        /// Pose index (0-based).
        index: usize,
        /// Heading change over distance from the previous pose (1/m).
        value: f64,
    },
    /// The heading turns faster than `max_yaw_rate`.
    #[error("pose {index}: yaw rate {value:.2} rad/s over the limit")]
    YawRate {
        /// Pose index (0-based).
        index: usize,
        /// Heading change over 0.1 s from the previous pose (rad/s).
        value: f64,
    },
    /// The first pose is further from the ego than one step at its speed plus
    /// `max_start_offset_m`.
    #[error("first pose {distance:.2} m from the ego")]
    StartOffset {
        /// Distance of the first pose from the ego's rear axle (m).
        distance: f64,
    },
    /// The first pose is more than `max_jump_m` from where the last valid plan put the ego at
    /// the same time.
    #[error("first pose {distance:.2} m from the last valid plan")]
    Jump {
        /// Distance between the two positions (m).
        distance: f64,
    },
}

impl ValidationFailure {
    /// Index into [`ValidatorCounters::failures`].
    pub fn kind(&self) -> usize {
        match self {
            ValidationFailure::NonFinite { .. } => 0,
            ValidationFailure::Speed { .. } => 1,
            ValidationFailure::Acceleration { .. } => 2,
            ValidationFailure::Jerk { .. } => 3,
            ValidationFailure::Curvature { .. } => 4,
            ValidationFailure::YawRate { .. } => 5,
            ValidationFailure::StartOffset { .. } => 6,
            ValidationFailure::Jump { .. } => 7,
        }
    }

    /// Names of the failure kinds, indexed by [`ValidationFailure::kind`] (for stats output).
    pub const KIND_NAMES: [&'static str; 8] =
        ["non_finite", "speed", "acceleration", "jerk", "curvature", "yaw_rate", "start_offset", "jump"];
}

/// Counts since the validator was made.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize)]
pub struct ValidatorCounters {
    /// Plans validated.
    pub checked: u64,
    /// Plans that passed every check.
    pub passed: u64,
    /// By [`ValidationFailure::kind`].
    pub failures: [u64; 8],
    /// Failed plans replaced by the last valid plan.
    pub republished: u64,
    /// Failed plans replaced by a comfortable stop.
    pub stopped: u64,
}

/// What left the validator.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Verdict {
    /// Every check passed; the plan was sent as it is and became the last valid plan.
    Passed,
    /// Failed; the last valid plan was sent instead.
    Republished(ValidationFailure),
    /// Failed; a comfortable stop was sent instead.
    Stopped(ValidationFailure),
}

/// The last plan that passed, with where and when it was made.
#[derive(Debug, Clone, Copy)]
struct ValidPlan {
    time_s: f64,
    /// Map-frame rear-axle pose [x, y, heading] of the scene it answers.
    anchor: [f64; 3],
    speed: f64,
    poses: [PlannedPose; T],
}

/// Checks plans and replaces failing ones; keeps the last valid plan.
#[derive(Debug, Clone, Default)]
pub struct TrajectoryValidator {
    /// The limits and failure action every [`TrajectoryValidator::validate`] call reads.
    pub config: ValidatorConfig,
    last: Option<ValidPlan>,
    counters: ValidatorCounters,
}

/// `local` (in the frame of `anchor`) → map frame.
fn to_global(anchor: [f64; 3], local: [f64; 3]) -> [f64; 3] {
    let (s, c) = anchor[2].sin_cos();
    [anchor[0] + c * local[0] - s * local[1], anchor[1] + s * local[0] + c * local[1], anchor[2] + local[2]]
}

/// Map frame → the frame of `anchor`.
fn to_local(anchor: [f64; 3], global: [f64; 3]) -> [f64; 3] {
    let (s, c) = anchor[2].sin_cos();
    let (dx, dy) = (global[0] - anchor[0], global[1] - anchor[1]);
    [c * dx + s * dy, -s * dx + c * dy, global[2] - anchor[2]]
}

fn frame_time_s(frame: &SceneFrame) -> f64 {
    frame.sim_time_us as f64 * 1e-6
}

impl ValidPlan {
    /// Pose (own frame), speed and acceleration at absolute time `t`; before the first pose it
    /// interpolates from the anchor, past the last it holds the last position at rest.
    fn sample(&self, t: f64) -> PlannedPose {
        let x = (t - self.time_s) / STEP_S; // pose k is at x = k + 1
        if x >= T as f64 {
            return PlannedPose { speed: 0.0, acceleration: 0.0, ..self.poses[T - 1] };
        }
        let start = PlannedPose { speed: self.speed as f32, ..PlannedPose::ZERO };
        let i = x.floor().max(0.0) as usize; // between point i and i + 1 (point 0 = anchor)
        let w = (x - i as f64).clamp(0.0, 1.0) as f32;
        let a = if i == 0 { start } else { self.poses[i - 1] };
        let b = self.poses[i.min(T - 1)];
        let lerp = |p: f32, q: f32| p + w * (q - p);
        PlannedPose {
            x: lerp(a.x, b.x),
            y: lerp(a.y, b.y),
            heading: lerp(a.heading, b.heading),
            speed: lerp(a.speed, b.speed),
            acceleration: lerp(a.acceleration, b.acceleration),
        }
    }

    /// The pose at absolute time `t` in the ego frame of `frame`.
    fn sample_in(&self, frame: &SceneFrame, t: f64) -> PlannedPose {
        let p = self.sample(t);
        let g = to_global(self.anchor, [p.x as f64, p.y as f64, p.heading as f64]);
        let l = to_local(frame.ego_pose_global, g);
        PlannedPose { x: l[0] as f32, y: l[1] as f32, heading: wrap_angle(l[2]) as f32, ..p }
    }
}

impl TrajectoryValidator {
    /// A validator with `config`, no last valid plan and zero counters.
    pub fn new(config: ValidatorConfig) -> Self {
        Self { config, last: None, counters: ValidatorCounters::default() }
    }

    /// Counts since [`TrajectoryValidator::new`] ([`TrajectoryValidator::reset`] keeps them).
    pub fn counters(&self) -> ValidatorCounters {
        self.counters
    }

    /// Forgets the last valid plan (a new scenario).
    pub fn reset(&mut self) {
        self.last = None;
    }

    /// Checks `poses` (ego frame of `frame`) without changing any state.
    pub fn check(&self, frame: &SceneFrame, poses: &[PlannedPose; T]) -> Result<(), ValidationFailure> {
        let c = &self.config;
        for (index, p) in poses.iter().enumerate() {
            if ![p.x, p.y, p.heading, p.speed, p.acceleration].iter().all(|v| v.is_finite()) {
                return Err(ValidationFailure::NonFinite { index });
            }
        }
        let v0 = (frame.ego_speed as f64).max(0.0);
        let (mut prev_xy, mut prev_h, mut prev_a) = ([0.0f64, 0.0], 0.0f64, frame.ego_acceleration[0] as f64);
        if !prev_a.is_finite() {
            prev_a = 0.0;
        }
        for (index, p) in poses.iter().enumerate() {
            let (v, a, h) = (p.speed as f64, p.acceleration as f64, p.heading as f64);
            if !(c.min_speed..=c.max_speed).contains(&v) {
                return Err(ValidationFailure::Speed { index, value: v });
            }
            if !(c.min_acceleration..=c.max_acceleration).contains(&a) {
                return Err(ValidationFailure::Acceleration { index, value: a });
            }
            // The frame's acceleration seeds the first jerk only loosely (it is measured, the
            // plan's is commanded), so the first step is not held to the jerk limit.
            let jerk = (a - prev_a) / STEP_S;
            if index > 0 && jerk.abs() > c.max_jerk {
                return Err(ValidationFailure::Jerk { index, value: jerk });
            }
            let dh = wrap_angle(h - prev_h);
            let yaw_rate = dh / STEP_S;
            if yaw_rate.abs() > c.max_yaw_rate {
                return Err(ValidationFailure::YawRate { index, value: yaw_rate });
            }
            let step = (p.x as f64 - prev_xy[0]).hypot(p.y as f64 - prev_xy[1]);
            if step > c.curvature_min_step_m {
                let kappa = dh / step;
                if kappa.abs() > c.max_curvature {
                    return Err(ValidationFailure::Curvature { index, value: kappa });
                }
            }
            if index == 0 {
                let distance = step;
                if distance > v0 * STEP_S + c.max_start_offset_m {
                    return Err(ValidationFailure::StartOffset { distance });
                }
            }
            prev_xy = [p.x as f64, p.y as f64];
            prev_h = h;
            prev_a = a;
        }
        if let Some(last) = &self.last {
            let t = frame_time_s(frame) + STEP_S;
            if t < last.time_s + T as f64 * STEP_S {
                let q = last.sample_in(frame, t);
                let distance = ((poses[0].x - q.x) as f64).hypot((poses[0].y - q.y) as f64);
                if distance > c.max_jump_m {
                    return Err(ValidationFailure::Jump { distance });
                }
            }
        }
        Ok(())
    }

    /// Checks `poses`; a failing plan is replaced in place according to the configured
    /// [`FailureAction`].
    pub fn validate(&mut self, frame: &SceneFrame, poses: &mut [PlannedPose; T]) -> Verdict {
        let _span = tracing::trace_span!("validate_plan", tick = frame.tick).entered();
        self.counters.checked += 1;
        let failure = match self.check(frame, poses) {
            Ok(()) => {
                self.counters.passed += 1;
                self.last = Some(ValidPlan {
                    time_s: frame_time_s(frame),
                    anchor: frame.ego_pose_global,
                    speed: (frame.ego_speed as f64).max(0.0),
                    poses: *poses,
                });
                return Verdict::Passed;
            }
            Err(f) => f,
        };
        self.counters.failures[failure.kind()] += 1;
        tracing::debug!(%failure, tick = frame.tick, "plan failed validation");
        let now = frame_time_s(frame);
        let fresh_last = self.last.filter(|l| now >= l.time_s && now - l.time_s <= self.config.max_republish_age_s);
        match (self.config.action, fresh_last) {
            (FailureAction::RepublishLast, Some(last)) => {
                for (k, p) in poses.iter_mut().enumerate() {
                    *p = last.sample_in(frame, now + (k + 1) as f64 * STEP_S);
                }
                self.counters.republished += 1;
                Verdict::Republished(failure)
            }
            _ => {
                *poses = self.stop(frame);
                self.counters.stopped += 1;
                Verdict::Stopped(failure)
            }
        }
    }

    /// A comfortable stop along the frame's reference path (straight ahead without one).
    pub fn stop(&self, frame: &SceneFrame) -> [PlannedPose; T] {
        let v0 = if frame.ego_speed.is_finite() { (frame.ego_speed as f64).max(0.0) } else { 0.0 };
        let mut poses = comfortable_stop(v0, self.config.stop_deceleration);
        if let Some(path) = ReferencePath::from_frame(frame) {
            let s0 = path.project([0.0, 0.0]).s;
            for p in poses.iter_mut() {
                let [x, y, h] = path.pose_at(s0 + p.x as f64);
                (p.x, p.y, p.heading) = (x as f32, y as f32, h as f32);
            }
        }
        poses
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn frame_at(time_s: f64, x: f64, speed: f32) -> Box<SceneFrame> {
        let mut f = SceneFrame::boxed_zeroed();
        f.sim_time_us = (time_s * 1e6) as u64;
        f.ego_pose_global = [x, 0.0, 0.0];
        f.ego_speed = speed;
        f
    }

    fn cruise(v: f32) -> [PlannedPose; T] {
        let mut poses = [PlannedPose::ZERO; T];
        for (k, p) in poses.iter_mut().enumerate() {
            *p = PlannedPose { x: v * (k + 1) as f32 * 0.1, y: 0.0, heading: 0.0, speed: v, acceleration: 0.0 };
        }
        poses
    }

    #[test]
    fn a_good_plan_passes_and_each_failure_kind_is_caught() {
        let v = TrajectoryValidator::default();
        let f = frame_at(0.0, 0.0, 10.0);
        assert_eq!(v.check(&f, &cruise(10.0)), Ok(()));

        let mut p = cruise(10.0);
        p[5].y = f32::NAN;
        assert_eq!(v.check(&f, &p), Err(ValidationFailure::NonFinite { index: 5 }));

        let mut p = cruise(10.0);
        p[7].speed = 45.0;
        assert!(matches!(v.check(&f, &p), Err(ValidationFailure::Speed { index: 7, .. })));

        let mut p = cruise(10.0);
        p[3].acceleration = -12.0;
        assert!(matches!(v.check(&f, &p), Err(ValidationFailure::Acceleration { index: 3, .. })));

        let mut p = cruise(10.0);
        p[9].acceleration = -1.5;
        p[10].acceleration = 9.0; // −1.5 → 9 m/s² in 0.1 s: 105 m/s³
        assert!(matches!(v.check(&f, &p), Err(ValidationFailure::Jerk { index: 10, .. })));

        // A 0.1 rad kink over one 1 m step: curvature 0.1 ok, yaw rate 1.0 rad/s ok; a 0.8 rad
        // kink over 1 m: curvature 0.8 (and yaw 8 rad/s).
        let mut p = cruise(10.0);
        for q in p.iter_mut().skip(20) {
            q.heading = 0.1;
        }
        assert_eq!(v.check(&f, &p), Ok(()));
        let loose_yaw = TrajectoryValidator::new(ValidatorConfig { max_yaw_rate: 100.0, ..Default::default() });
        let mut p = cruise(10.0);
        for q in p.iter_mut().skip(20) {
            q.heading = 0.8;
        }
        assert!(matches!(loose_yaw.check(&f, &p), Err(ValidationFailure::Curvature { index: 20, .. })));
        assert!(matches!(v.check(&f, &p), Err(ValidationFailure::YawRate { index: 20, .. })));

        let mut p = cruise(10.0);
        for q in p.iter_mut() {
            q.y += 3.0;
        }
        assert!(matches!(v.check(&f, &p), Err(ValidationFailure::StartOffset { .. })));
    }

    #[test]
    fn jump_against_the_last_plan_is_caught_and_the_last_plan_republished_shifted() {
        let mut v = TrajectoryValidator::default();
        let mut first = cruise(10.0);
        assert_eq!(v.validate(&frame_at(0.0, 100.0, 10.0), &mut first), Verdict::Passed);
        // 0.1 s later the ego is 1 m further; a plan that starts 1.2 m to the side is within the
        // start tolerance but 1.2 m... not a jump; 2.5 m away from the old plan is.
        let f = frame_at(0.1, 101.0, 10.0);
        let mut same = cruise(10.0);
        assert_eq!(v.check(&f, &same), Ok(()));
        let mut sideways = cruise(10.0);
        for q in sideways.iter_mut() {
            q.y += 1.2;
        }
        assert_eq!(v.check(&f, &sideways), Ok(()));
        let mut jumped = cruise(10.0);
        for q in jumped.iter_mut() {
            q.x -= 2.5; // starts 1.5 m behind the ego: a 2.5 m jump against the old plan
        }
        assert!(matches!(v.check(&f, &jumped), Err(ValidationFailure::Jump { .. })));
        let verdict = v.validate(&f, &mut jumped);
        assert!(matches!(verdict, Verdict::Republished(ValidationFailure::Jump { .. })));
        // The replacement is the old plan seen from the new pose: 1 m ahead per 0.1 s.
        assert!((jumped[0].x - 1.0).abs() < 1e-4, "{:?}", jumped[0]);
        assert!((jumped[10].x - 11.0).abs() < 1e-3, "{:?}", jumped[10]);
        // The tail past the old plan's horizon holds still.
        assert_eq!(jumped[T - 1].speed, 0.0);
        assert_eq!(v.validate(&f, &mut same), Verdict::Passed);
        let c = v.counters();
        assert_eq!((c.checked, c.passed, c.republished, c.failures[7]), (3, 2, 1, 1));
    }

    #[test]
    fn comfortable_stop_when_configured_or_when_nothing_fresh_to_republish() {
        let mut bad = cruise(10.0);
        bad[0].x = f32::INFINITY;
        let mut stop =
            TrajectoryValidator::new(ValidatorConfig { action: FailureAction::ComfortableStop, ..Default::default() });
        let mut p = bad;
        assert!(matches!(stop.validate(&frame_at(0.0, 0.0, 6.0), &mut p), Verdict::Stopped(_)));
        assert_eq!(p[T - 1].speed, 0.0);
        assert!((p[T - 1].x - 6.0).abs() < 1e-4); // v²/2b
        // Republish without any valid plan, then with one that is too old: stop.
        let mut v = TrajectoryValidator::default();
        let mut p = bad;
        assert!(matches!(v.validate(&frame_at(0.0, 0.0, 6.0), &mut p), Verdict::Stopped(_)));
        let mut good = cruise(6.0);
        assert_eq!(v.validate(&frame_at(1.0, 0.0, 6.0), &mut good), Verdict::Passed);
        let mut p = bad;
        assert!(matches!(v.validate(&frame_at(2.5, 9.0, 6.0), &mut p), Verdict::Stopped(_)));
        assert_eq!(v.counters().stopped, 2);
        assert!(stop.check(&frame_at(0.0, 0.0, 6.0), &p).is_ok());
    }
}
