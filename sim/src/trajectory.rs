//! Planned trajectories: what every planner returns and the ego controller tracks.

use crate::geometry::{Pose, wrap_angle};
use crate::state::EgoState;
use serde::{Deserialize, Serialize};

/// Planning horizon (s) of nuPlan's closed loop: 80 poses at 0.1 s.
pub const HORIZON_S: f64 = 8.0;
/// Time between consecutive trajectory states (s).
pub const STEP_S: f64 = 0.1;
/// States after the start state in a full-horizon trajectory: `HORIZON_S / STEP_S`.
pub const NUM_POSES: usize = 80;

/// A time-stamped sequence of ego states in the global frame. The first state is the state the
/// plan starts from (the current ego state); the rest follow at increasing times.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct Trajectory {
    /// States, the plan's start first, in strictly increasing time ([`Trajectory::validate`]).
    pub states: Vec<EgoState>,
}

/// Why a trajectory was refused by the simulator.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum TrajectoryError {
    /// Fewer than 2 states (the count).
    #[error("trajectory has {0} states; at least 2 are needed")]
    TooFewStates(usize),
    /// A NaN or infinite time, pose, velocity or acceleration (the state's index).
    #[error("state {0} has a non-finite value")]
    NonFinite(usize),
    /// A time not after its predecessor's (the state's index).
    #[error("times are not strictly increasing at state {0}")]
    NonMonotonicTime(usize),
    /// The plan ends too soon after the current time (its future, s).
    #[error("trajectory covers only {0:.2} s after the current time")]
    TooShort(f64),
    /// At the current time the plan lies too far from the ego rear axle (the distance, m); usually
    /// a plan in the wrong frame.
    #[error("trajectory starts {0:.1} m away from the ego")]
    OutOfFrame(f64),
}

impl Trajectory {
    /// A trajectory from states in time order; [`Trajectory::validate`] checks them.
    pub fn new(states: Vec<EgoState>) -> Self {
        Self { states }
    }

    /// Time of the first state (s); 0 when empty.
    pub fn start_time(&self) -> f64 {
        self.states.first().map_or(0.0, |s| s.time_s)
    }

    /// Time of the last state (s); 0 when empty.
    pub fn end_time(&self) -> f64 {
        self.states.last().map_or(0.0, |s| s.time_s)
    }

    /// State at time `t` (s), linearly interpolated; clamped to the ends.
    pub fn state_at(&self, t: f64) -> EgoState {
        let n = self.states.len();
        if n == 0 {
            return EgoState::default();
        }
        if t <= self.states[0].time_s {
            return self.states[0];
        }
        if t >= self.states[n - 1].time_s {
            return self.states[n - 1];
        }
        let i = self.states.partition_point(|s| s.time_s <= t) - 1;
        let a = &self.states[i];
        let b = &self.states[i + 1];
        let w = (t - a.time_s) / (b.time_s - a.time_s);
        let lerp = |x: f64, y: f64| x + w * (y - x);
        EgoState {
            time_s: t,
            rear_axle: Pose::new(
                lerp(a.rear_axle.x, b.rear_axle.x),
                lerp(a.rear_axle.y, b.rear_axle.y),
                wrap_angle(a.rear_axle.heading + w * wrap_angle(b.rear_axle.heading - a.rear_axle.heading)),
            ),
            velocity: [lerp(a.velocity[0], b.velocity[0]), lerp(a.velocity[1], b.velocity[1])],
            acceleration: [lerp(a.acceleration[0], b.acceleration[0]), lerp(a.acceleration[1], b.acceleration[1])],
            angular_velocity: lerp(a.angular_velocity, b.angular_velocity),
            angular_acceleration: lerp(a.angular_acceleration, b.angular_acceleration),
            steering_angle: lerp(a.steering_angle, b.steering_angle),
            steering_rate: lerp(a.steering_rate, b.steering_rate),
        }
    }

    /// Checks the trajectory against the current ego state: finite, increasing times, at least
    /// `min_horizon_s` of future, and a start within `max_start_offset_m` of the ego.
    pub fn validate(
        &self,
        current: &EgoState,
        min_horizon_s: f64,
        max_start_offset_m: f64,
    ) -> Result<(), TrajectoryError> {
        if self.states.len() < 2 {
            return Err(TrajectoryError::TooFewStates(self.states.len()));
        }
        for (i, s) in self.states.iter().enumerate() {
            let vals = [
                s.time_s,
                s.rear_axle.x,
                s.rear_axle.y,
                s.rear_axle.heading,
                s.velocity[0],
                s.velocity[1],
                s.acceleration[0],
                s.acceleration[1],
            ];
            if vals.iter().any(|v| !v.is_finite()) {
                return Err(TrajectoryError::NonFinite(i));
            }
            if i > 0 && s.time_s <= self.states[i - 1].time_s {
                return Err(TrajectoryError::NonMonotonicTime(i));
            }
        }
        let horizon = self.end_time() - current.time_s;
        if horizon < min_horizon_s {
            return Err(TrajectoryError::TooShort(horizon));
        }
        let d = self.state_at(current.time_s).rear_axle.distance_to(&current.rear_axle);
        if d > max_start_offset_m {
            return Err(TrajectoryError::OutOfFrame(d));
        }
        Ok(())
    }
}
