//! nuPlan's kinematic bicycle motion model (`KinematicBicycleModel`), re-derived.
//!
//! Reference point: the rear axle. One propagation step of `dt`:
//! 1. first-order lags on the commands: the acceleration moves towards the commanded one with
//!    gain `dt/(dt+τ_a)`, and the steering angle towards `δ + dt·δ̇_cmd` with gain `dt/(dt+τ_δ)`;
//!    the applied steering rate is the lagged angle change over `dt`;
//! 2. forward Euler from the *current* speed, heading and steering angle:
//!    `ẋ = v cos ψ`, `ẏ = v sin ψ`, `ψ̇ = v tan δ / L`, `v̇ = a_lagged`, `δ̇ = δ̇_lagged`;
//! 3. the steering angle is clipped to ±`max_steering_angle`, lateral velocity is zero, the new
//!    yaw rate is `v' tan δ' / L`, and the yaw acceleration is its change over `dt`.
//!
//! The propagated state's acceleration is the lagged acceleration that was integrated (as in
//! nuPlan, so the metrics see the command after the lag, not the raw tracker output).

use crate::geometry::{Pose, wrap_angle};
use crate::state::{EgoState, VehicleParameters};
use std::f64::consts::FRAC_PI_3;

/// Motion-model constants; [`Default`] is nuPlan's (π/3, 0.2 s, 0.05 s).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct BicycleParams {
    /// Largest absolute front tyre angle (rad).
    pub max_steering_angle: f64,
    /// Time constant of the acceleration lag (s).
    pub accel_time_constant: f64,
    /// Time constant of the steering-angle lag (s).
    pub steering_time_constant: f64,
}

impl Default for BicycleParams {
    fn default() -> Self {
        Self { max_steering_angle: FRAC_PI_3, accel_time_constant: 0.2, steering_time_constant: 0.05 }
    }
}

/// Kinematic bicycle with first-order actuator lags.
#[derive(Debug, Clone, Default)]
pub struct KinematicBicycle {
    /// Steering limit and actuator time constants.
    pub params: BicycleParams,
}

impl KinematicBicycle {
    /// A bicycle model with the given steering limit and actuator lags.
    pub fn new(params: BicycleParams) -> Self {
        Self { params }
    }

    /// Propagates `state` by `dt` seconds under an acceleration command (m/s²) and a
    /// steering-rate command (rad/s). `dt` must be positive.
    pub fn propagate(
        &self,
        state: &EgoState,
        accel_cmd: f64,
        steering_rate_cmd: f64,
        dt: f64,
        vehicle: &VehicleParameters,
    ) -> EgoState {
        debug_assert!(dt > 0.0, "propagation step must be positive");
        let p = &self.params;
        let accel = state.acceleration[0];
        let steering = state.steering_angle;

        let lagged_accel = accel + dt / (dt + p.accel_time_constant) * (accel_cmd - accel);
        let ideal_steering = steering + dt * steering_rate_cmd;
        let lagged_steering = steering + dt / (dt + p.steering_time_constant) * (ideal_steering - steering);
        let lagged_steering_rate = (lagged_steering - steering) / dt;

        let v = state.velocity[0];
        let heading = state.rear_axle.heading;
        let yaw_rate = v * steering.tan() / vehicle.wheel_base;
        let rear_axle = Pose::new(
            state.rear_axle.x + v * heading.cos() * dt,
            state.rear_axle.y + v * heading.sin() * dt,
            wrap_angle(heading + yaw_rate * dt),
        );
        let next_v = v + lagged_accel * dt;
        let next_steering = (steering + lagged_steering_rate * dt).clamp(-p.max_steering_angle, p.max_steering_angle);
        let next_yaw_rate = next_v * next_steering.tan() / vehicle.wheel_base;

        EgoState {
            time_s: state.time_s + dt,
            rear_axle,
            velocity: [next_v, 0.0],
            acceleration: [lagged_accel, 0.0],
            angular_velocity: next_yaw_rate,
            angular_acceleration: (next_yaw_rate - state.angular_velocity) / dt,
            steering_angle: next_steering,
            steering_rate: lagged_steering_rate,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn straight_constant_speed_moves_forward() {
        let m = KinematicBicycle::default();
        let s = EgoState { velocity: [10.0, 0.0], ..Default::default() };
        let n = m.propagate(&s, 0.0, 0.0, 0.1, &VehicleParameters::PACIFICA);
        assert!((n.rear_axle.x - 1.0).abs() < 1e-12 && n.rear_axle.y.abs() < 1e-12);
        assert!((n.velocity[0] - 10.0).abs() < 1e-12);
        assert!((n.time_s - 0.1).abs() < 1e-12);
    }

    #[test]
    fn acceleration_lags_the_command() {
        let m = KinematicBicycle::default();
        let s = EgoState { velocity: [5.0, 0.0], ..Default::default() };
        let n = m.propagate(&s, 3.0, 0.0, 0.1, &VehicleParameters::PACIFICA);
        // Gain 0.1/(0.1+0.2) = 1/3.
        assert!((n.acceleration[0] - 1.0).abs() < 1e-12);
        assert!((n.velocity[0] - 5.1).abs() < 1e-12);
    }

    #[test]
    fn steering_lags_and_clips_and_sets_yaw_rate() {
        let m = KinematicBicycle::default();
        let veh = VehicleParameters::PACIFICA;
        let s = EgoState { velocity: [5.0, 0.0], ..Default::default() };
        let n = m.propagate(&s, 0.0, 1.0, 0.1, &veh);
        // Ideal angle 0.1 rad, gain 0.1/0.15 = 2/3.
        assert!((n.steering_angle - 0.1 * 2.0 / 3.0).abs() < 1e-12);
        assert!((n.steering_rate - 2.0 / 3.0).abs() < 1e-12);
        assert!((n.angular_velocity - 5.0 * n.steering_angle.tan() / veh.wheel_base).abs() < 1e-12);
        assert!((n.angular_acceleration - n.angular_velocity / 0.1).abs() < 1e-9);
        // Heading used the old (zero) steering angle.
        assert_eq!(n.rear_axle.heading, 0.0);

        let near_max = EgoState { steering_angle: 1.04, ..s };
        let n = m.propagate(&near_max, 0.0, 10.0, 0.1, &veh);
        assert!((n.steering_angle - FRAC_PI_3).abs() < 1e-12);
    }
}
