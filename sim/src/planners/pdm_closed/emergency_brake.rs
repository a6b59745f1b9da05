//! Emergency brake (`utils/pdm_emergency_brake.py`): when the best proposal still runs into an
//! at-fault collision soon and the ego is slow, PDM drops the proposals and returns a straight
//! braking trajectory instead.

use super::config::{EmergencyBrakeConfig, SamplingConfig};
use super::scoring::CandidateScore;
use crate::state::{EgoState, VehicleParameters};
use crate::trajectory::Trajectory;

/// Whether to brake, given the best proposal's score and the current ego speed.
pub fn should_brake(cfg: &EmergencyBrakeConfig, best: &CandidateScore, ego: &EgoState) -> bool {
    best.time_to_at_fault_collision.is_some_and(|t| t <= cfg.time_to_infraction_threshold)
        && ego.speed() <= cfg.max_ego_speed
}

/// The braking trajectory: poses on the straight line along the ego's heading from its centre,
/// at the constant "correcting" speed of PDM's controller (which turns negative when one step of
/// the clipped command would overshoot zero, so the poses step backwards and the tracker brakes
/// harder). States carry that speed; the first state is the current one.
pub fn braking_trajectory(
    cfg: &EmergencyBrakeConfig,
    sampling: &SamplingConfig,
    ego: &EgoState,
    vehicle: &VehicleParameters,
) -> Trajectory {
    let d = vehicle.rear_axle_to_center();
    // Centre velocity/acceleration along the body x axis, as nuPlan derives them from the rear
    // axle (its shift adds d·ω² to the longitudinal acceleration).
    let velocity = ego.velocity[0];
    let acceleration = ego.acceleration[0] + d * ego.angular_velocity * ego.angular_velocity;
    let correcting_velocity = if velocity > cfg.moving_speed_threshold {
        let u = (cfg.moving_kp * -velocity).clamp(cfg.min_long_accel, cfg.max_long_accel);
        cfg.moving_velocity_factor * (velocity + u)
    } else {
        let u = cfg.stopping_kp * -velocity + cfg.stopping_kd * -acceleration;
        u.clamp(cfg.min_long_accel, cfg.max_long_accel)
    };
    let center = ego.center(vehicle);
    let mut states = Vec::with_capacity(sampling.trajectory_num_poses + 1);
    states.push(*ego);
    for k in 1..=sampling.trajectory_num_poses {
        let t = k as f64 * sampling.interval_s;
        let rear_axle = vehicle.rear_axle_from_center(&center.forward(correcting_velocity * t));
        states.push(EgoState {
            time_s: ego.time_s + t,
            rear_axle,
            velocity: [correcting_velocity, 0.0],
            ..Default::default()
        });
    }
    Trajectory::new(states)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::Pose;

    #[test]
    fn brakes_only_when_slow_and_collision_is_near() {
        let cfg = EmergencyBrakeConfig::default();
        let slow = EgoState { velocity: [4.0, 0.0], ..Default::default() };
        let fast = EgoState { velocity: [8.0, 0.0], ..Default::default() };
        let soon = CandidateScore { time_to_at_fault_collision: Some(1.5), ..Default::default() };
        let late = CandidateScore { time_to_at_fault_collision: Some(3.0), ..Default::default() };
        assert!(should_brake(&cfg, &soon, &slow));
        assert!(!should_brake(&cfg, &soon, &fast));
        assert!(!should_brake(&cfg, &late, &slow));
        assert!(!should_brake(&cfg, &CandidateScore::default(), &slow));
    }

    #[test]
    fn braking_line_follows_the_heading() {
        let cfg = EmergencyBrakeConfig::default();
        let v = VehicleParameters::PACIFICA;
        let ego =
            EgoState { time_s: 2.0, rear_axle: Pose::new(1.0, 2.0, 0.5), velocity: [3.0, 0.0], ..Default::default() };
        let traj = braking_trajectory(&cfg, &SamplingConfig::default(), &ego, &v);
        assert_eq!(traj.states.len(), 81);
        assert_eq!(traj.states[0], ego);
        // 3 m/s: command clipped to −4.05 ⇒ correcting speed 1.1·(3 − 4.05) < 0 (backwards).
        let expected = 1.1 * (3.0 - 4.05);
        let last = traj.states[80];
        assert!((last.time_s - 10.0).abs() < 1e-12);
        let disp = [last.rear_axle.x - 1.0, last.rear_axle.y - 2.0];
        assert!((disp[0] - expected * 8.0 * 0.5f64.cos()).abs() < 1e-9);
        assert!((disp[1] - expected * 8.0 * 0.5f64.sin()).abs() < 1e-9);
        // Already standing: the stopping branch holds the ego in place.
        let still = EgoState { velocity: [0.0, 0.0], ..ego };
        let traj = braking_trajectory(&cfg, &SamplingConfig::default(), &still, &v);
        assert!(traj.states[80].rear_axle.distance_to(&still.rear_axle) < 1e-9);
    }
}
