//! Ego-frame [`PlannedTrajectory`] ↔ global [`Trajectory`].
//!
//! One conversion for every path a plan can take (in-process adapter, process bridge), so that
//! the two give bitwise the same trajectories for the same plan.

use crate::command::{CommandKind, ScenarioCommand};
use crate::geometry::Pose;
use crate::state::EgoState;
use crate::trajectory::{STEP_S, Trajectory};
use asyncdriver_protocol::error::ProtocolError;
use asyncdriver_protocol::{InstructionCommand, InstructionKind, PlannedPose, PlannedTrajectory};

/// The wire form of a scenario's operator command, as `asyncdriver-ctl` would send it (no
/// distance: manoeuvres apply at the next opportunity).
pub fn instruction_command(
    c: &ScenarioCommand,
    seq: u64,
    timestamp_us: u64,
) -> Result<InstructionCommand, ProtocolError> {
    let ttl = c.ttl_s as f32;
    let kind = match c.kind {
        CommandKind::SetSpeed => {
            return InstructionCommand::set_speed(seq, timestamp_us, c.target_speed.unwrap_or(f64::NAN) as f32, ttl);
        }
        CommandKind::Stop => InstructionKind::Stop,
        CommandKind::Resume => InstructionKind::Resume,
        CommandKind::TurnLeft => InstructionKind::TurnLeft,
        CommandKind::TurnRight => InstructionKind::TurnRight,
        CommandKind::GoStraight => InstructionKind::GoStraight,
        CommandKind::ChangeLaneLeft => InstructionKind::LaneChangeLeft,
        CommandKind::ChangeLaneRight => InstructionKind::LaneChangeRight,
    };
    InstructionCommand::new(seq, timestamp_us, kind, None, ttl, None)
}

/// Turns a plan made in the ego frame of `anchor` (the state the answered scene was built
/// from) into a global trajectory: the first state is `anchor` itself, pose `k` (0-based) of the
/// plan is placed at `anchor.time_s + (k + 1) · 0.1 s`, speeds and accelerations become
/// longitudinal body-frame components (the lateral ones are 0, as for the kinematic bicycle).
pub fn plan_to_trajectory(anchor: &EgoState, plan: &PlannedTrajectory) -> Trajectory {
    let mut states = Vec::with_capacity(plan.poses.len() + 1);
    states.push(*anchor);
    for (k, p) in plan.poses.iter().enumerate() {
        states.push(EgoState {
            time_s: anchor.time_s + (k + 1) as f64 * STEP_S,
            rear_axle: anchor.rear_axle.to_global(&Pose::new(p.x as f64, p.y as f64, p.heading as f64)),
            velocity: [p.speed as f64, 0.0],
            acceleration: [p.acceleration as f64, 0.0],
            ..Default::default()
        });
    }
    Trajectory::new(states)
}

/// The inverse of [`plan_to_trajectory`] at the plan's time grid: the trajectory's states at
/// `anchor.time_s + (k + 1) · 0.1 s`, expressed in the ego frame of `anchor` (f32). Poses past
/// the trajectory's end repeat its last state.
pub fn trajectory_to_plan(anchor: &EgoState, trajectory: &Trajectory) -> PlannedTrajectory {
    let mut plan = PlannedTrajectory::zeroed();
    for (k, p) in plan.poses.iter_mut().enumerate() {
        let s = trajectory.state_at(anchor.time_s + (k + 1) as f64 * STEP_S);
        let local = anchor.rear_axle.to_local(&s.rear_axle);
        *p = PlannedPose {
            x: local.x as f32,
            y: local.y as f32,
            heading: local.heading as f32,
            speed: s.velocity[0] as f32,
            acceleration: s.acceleration[0] as f32,
        };
    }
    plan
}

#[cfg(test)]
mod tests {
    use super::*;
    use asyncdriver_protocol::dims::PLAN_POSES;

    fn anchor() -> EgoState {
        EgoState { time_s: 3.2, rear_axle: Pose::new(100.0, -50.0, 1.0), velocity: [5.0, 0.0], ..Default::default() }
    }

    #[test]
    fn plan_is_placed_in_the_anchor_frame_with_times_after_it() {
        let mut plan = PlannedTrajectory::zeroed();
        for (k, p) in plan.poses.iter_mut().enumerate() {
            p.x = 0.5 * (k + 1) as f32;
            p.speed = 5.0;
        }
        let t = plan_to_trajectory(&anchor(), &plan);
        assert_eq!(t.states.len(), PLAN_POSES + 1);
        assert_eq!(t.states[0], anchor());
        let s1 = t.states[1];
        assert!((s1.time_s - 3.3).abs() < 1e-12);
        assert!((s1.rear_axle.x - (100.0 + 0.5 * 1f64.cos())).abs() < 1e-9);
        assert!((s1.rear_axle.y - (-50.0 + 0.5 * 1f64.sin())).abs() < 1e-9);
        assert!((s1.rear_axle.heading - 1.0).abs() < 1e-12);
        t.validate(&anchor(), 1.0, 5.0).unwrap();
    }

    #[test]
    fn round_trip_through_the_plan_is_f32_exact() {
        let mut plan = PlannedTrajectory::zeroed();
        for (k, p) in plan.poses.iter_mut().enumerate() {
            let t = (k + 1) as f32 * 0.1;
            *p = PlannedPose { x: 6.0 * t, y: 0.2 * t * t, heading: 0.05 * t, speed: 6.0, acceleration: 0.25 };
        }
        let back = trajectory_to_plan(&anchor(), &plan_to_trajectory(&anchor(), &plan));
        for (a, b) in plan.poses.iter().zip(&back.poses) {
            assert!((a.x - b.x).abs() < 1e-4 && (a.y - b.y).abs() < 1e-4 && (a.heading - b.heading).abs() < 1e-5);
            assert_eq!(a.speed, b.speed);
        }
    }
}
