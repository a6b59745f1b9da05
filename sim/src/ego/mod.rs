//! The ego controller: nuPlan's two-stage controller (LQR tracker + kinematic bicycle).
//!
//! Each simulation step, [`LqrTracker::track`] turns the planner's trajectory into an
//! acceleration and a steering-rate command, and [`KinematicBicycle::propagate`] applies them
//! (through first-order actuator lags) for one step.

pub mod bicycle;
pub mod lqr;

pub use bicycle::{BicycleParams, KinematicBicycle};
pub use lqr::{
    LqrParams, LqrParamsError, LqrTracker, ReferenceProfiles, fit_velocity_curvature_profiles, sample_trajectory_poses,
};

use crate::state::{EgoState, VehicleParameters};
use crate::trajectory::Trajectory;

/// Tracker then motion model, as nuPlan's `TwoStageController`.
#[derive(Debug, Clone, Default)]
pub struct TwoStageController {
    /// Turns the planned trajectory into (acceleration, steering-rate) commands.
    pub tracker: LqrTracker,
    /// Applies the commands to the ego state for one step.
    pub motion: KinematicBicycle,
}

impl TwoStageController {
    /// A controller from tracker tuning and motion-model constants.
    ///
    /// # Panics
    /// If `tracker` fails [`LqrParams::validate`] (see [`LqrTracker::new`]).
    pub fn new(tracker: LqrParams, motion: BicycleParams) -> Self {
        Self { tracker: LqrTracker::new(tracker), motion: KinematicBicycle::new(motion) }
    }

    /// The ego state `dt` seconds after `current` while tracking `trajectory`.
    pub fn step(&self, current: &EgoState, trajectory: &Trajectory, dt: f64, vehicle: &VehicleParameters) -> EgoState {
        let (accel, steering_rate) = self.tracker.track(current, trajectory, vehicle);
        self.motion.propagate(current, accel, steering_rate, dt, vehicle)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::{Pose, wrap_angle};

    const DT: f64 = 0.1;

    /// An 8 s trajectory from `t0` along a pose function of time.
    fn trajectory_from(t0: f64, f: impl Fn(f64) -> (Pose, f64)) -> Trajectory {
        Trajectory::new(
            (0..=80)
                .map(|k| {
                    let t = k as f64 * DT;
                    let (pose, v) = f(t);
                    EgoState { time_s: t0 + t, rear_axle: pose, velocity: [v, 0.0], ..Default::default() }
                })
                .collect(),
        )
    }

    /// Closed loop over `steps`: the reference is re-planned from the reference function at each
    /// step (like a planner that always returns the same path), starting from `start`.
    fn run(start: EgoState, steps: usize, reference: impl Fn(f64) -> (Pose, f64)) -> Vec<EgoState> {
        let ctrl = TwoStageController::default();
        let veh = VehicleParameters::PACIFICA;
        let mut s = start;
        let mut out = vec![s];
        for _ in 0..steps {
            let t0 = s.time_s;
            let traj = trajectory_from(t0, |t| reference(t0 + t));
            s = ctrl.step(&s, &traj, DT, &veh);
            out.push(s);
        }
        out
    }

    #[test]
    fn straight_constant_speed_keeps_zero_error() {
        let v = 8.0;
        let start = EgoState { rear_axle: Pose::new(0.0, 0.0, 0.0), velocity: [v, 0.0], ..Default::default() };
        let states = run(start, 100, |t| (Pose::new(v * t, 0.0, 0.0), v));
        for s in &states {
            let along = v * s.time_s;
            assert!((s.rear_axle.x - along).abs() < 1e-3, "x {} vs {along}", s.rear_axle.x);
            assert!(s.rear_axle.y.abs() < 1e-9 && s.rear_axle.heading.abs() < 1e-9);
            assert!((s.velocity[0] - v).abs() < 1e-3);
        }
    }

    #[test]
    fn circular_arc_converges() {
        // Radius 30 m at 6 m/s; the ego starts 0.5 m outside the circle.
        let (r, v) = (30.0, 6.0);
        let on_circle = |t: f64| {
            let th = v * t / r;
            (Pose::new(r * th.sin(), r * (1.0 - th.cos()), th), v)
        };
        let start = EgoState { rear_axle: Pose::new(0.0, -0.5, 0.0), velocity: [v, 0.0], ..Default::default() };
        let states = run(start, 150, on_circle);
        let radial_error = |s: &EgoState| (s.rear_axle.x.hypot(s.rear_axle.y - r) - r).abs();
        assert!((radial_error(&states[0]) - 0.5).abs() < 1e-9);
        let last = states.last().copied().unwrap_or_default();
        assert!(radial_error(&last) < 0.1, "radial error {}", radial_error(&last));
        let (ref_pose, _) = on_circle(last.time_s);
        let tangent = (last.rear_axle.x).atan2(r - last.rear_axle.y);
        assert!(wrap_angle(last.rear_axle.heading - tangent).abs() < 0.02);
        assert!(last.rear_axle.distance_to(&ref_pose) < 1.0);
        // Steady-state steering ≈ atan(L/R).
        let expected = (VehicleParameters::PACIFICA.wheel_base / r).atan();
        assert!((last.steering_angle - expected).abs() < 0.02, "steering {}", last.steering_angle);
    }

    #[test]
    fn stop_trajectory_brings_vehicle_to_rest() {
        // Reference: decelerate from 5 m/s at 1 m/s² and stop at 12.5 m.
        let (v0, decel) = (5.0, 1.0);
        let stop_t = v0 / decel;
        let reference = |t: f64| {
            let tt = t.min(stop_t);
            let x = v0 * tt - 0.5 * decel * tt * tt;
            (Pose::new(x, 0.0, 0.0), (v0 - decel * tt).max(0.0))
        };
        let start = EgoState { velocity: [v0, 0.0], ..Default::default() };
        let states = run(start, 150, reference);
        let last = states.last().copied().unwrap_or_default();
        assert!(last.velocity[0].abs() < 0.2, "final speed {}", last.velocity[0]);
        assert!((last.rear_axle.x - 12.5).abs() < 1.5, "stopped at {}", last.rear_axle.x);
        assert!(states.iter().all(|s| s.rear_axle.x < 14.0));
    }
}
