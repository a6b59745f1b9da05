//! Simulation of the proposals (`simulation/pdm_simulator.py`): every proposal is tracked from
//! the current ego state by nuPlan's LQR and propagated by the kinematic bicycle, 40 steps of
//! 0.1 s, so that the scorer sees what the ego would actually do.
//!
//! Like tuplan's batch LQR, the reference velocity and curvature profiles of each proposal are
//! fitted once (`update(proposal_states)`) and reused at every step; the per-step control law is
//! the one of [`crate::ego::LqrTracker::track`] (a test checks both give the same commands).
//! The motion model is [`crate::ego::KinematicBicycle`].

use super::proposal::ProposalGenerator;
use crate::ego::{
    BicycleParams, KinematicBicycle, LqrParams, LqrTracker, ReferenceProfiles, fit_velocity_curvature_profiles,
    sample_trajectory_poses,
};
use crate::state::{EgoState, VehicleParameters};
use crate::trajectory::Trajectory;

/// A reference trajectory with its fitted profiles.
#[derive(Debug, Clone, Default)]
struct Reference {
    trajectory: Trajectory,
    /// Times of the profile samples (s).
    times: Vec<f64>,
    profiles: ReferenceProfiles,
}

/// nuPlan's LQR with the reference profiles fitted once per trajectory.
#[derive(Debug, Clone)]
pub struct CachedLqr {
    params: LqrParams,
    tracker: LqrTracker,
}

impl CachedLqr {
    /// A tracker with `params`.
    ///
    /// # Panics
    /// If `params` fail [`LqrParams::validate`].
    pub fn new(params: LqrParams) -> Self {
        let tracker = LqrTracker::new(params);
        Self { params, tracker }
    }

    fn fit(&self, trajectory: Trajectory) -> Reference {
        let p = &self.params;
        let (mut times, poses) = sample_trajectory_poses(&trajectory, p.discretization_time);
        let profiles =
            fit_velocity_curvature_profiles(&poses, p.discretization_time, p.jerk_penalty, p.curvature_rate_penalty);
        // Profiles hold one sample fewer than the poses.
        times.truncate(times.len().saturating_sub(1));
        Reference { trajectory, times, profiles }
    }

    /// (acceleration command m/s², steering-rate command rad/s) at `current.time_s`.
    fn command(&self, current: &EgoState, reference: &Reference, vehicle: &VehicleParameters) -> (f64, f64) {
        self.tracker.track_profiles(current, &reference.trajectory, &reference.times, &reference.profiles, vehicle)
    }
}

/// Tracks and propagates every proposal; keeps its output buffers between calls.
#[derive(Debug, Clone)]
pub struct ProposalSimulator {
    tracker: CachedLqr,
    motion: KinematicBicycle,
    /// `states[p][k]`: simulated ego state of proposal `p` at step `k` (k = 0 is the current state).
    states: Vec<Vec<EgoState>>,
}

impl Default for ProposalSimulator {
    fn default() -> Self {
        Self::new(LqrParams::default(), BicycleParams::default())
    }
}

impl ProposalSimulator {
    /// A simulator with the given tracker tuning and motion-model constants (panics, as
    /// [`LqrTracker::new`], on invalid `lqr`).
    pub fn new(lqr: LqrParams, bicycle: BicycleParams) -> Self {
        Self { tracker: CachedLqr::new(lqr), motion: KinematicBicycle::new(bicycle), states: Vec::new() }
    }

    /// Simulates the first `num_poses` steps of every proposal of `generator` from `ego`.
    pub fn simulate(
        &mut self,
        ego: &EgoState,
        generator: &ProposalGenerator,
        num_poses: usize,
        dt: f64,
        vehicle: &VehicleParameters,
    ) -> &[Vec<EgoState>] {
        let _span = tracing::trace_span!("pdm.simulate").entered();
        let n = generator.proposals().len();
        self.states.resize_with(n, Vec::new);
        for (p, out) in self.states.iter_mut().enumerate() {
            let poses = generator.poses(p);
            let idm = generator.idm_states(p);
            let count = (num_poses + 1).min(poses.len());
            let reference_states: Vec<EgoState> = (0..count)
                .map(|k| EgoState {
                    time_s: ego.time_s + k as f64 * dt,
                    rear_axle: poses[k],
                    velocity: [idm[k].velocity, 0.0],
                    ..Default::default()
                })
                .collect();
            let reference = self.tracker.fit(Trajectory::new(reference_states));
            out.clear();
            out.push(*ego);
            for _ in 1..count {
                let current = out[out.len() - 1];
                let (accel, steering_rate) = self.tracker.command(&current, &reference, vehicle);
                out.push(self.motion.propagate(&current, accel, steering_rate, dt, vehicle));
            }
        }
        &self.states
    }

    /// `states()[p][k]`: simulated ego state of proposal `p` at step `k` of the last
    /// [`ProposalSimulator::simulate`] (k = 0 is the current state).
    pub fn states(&self) -> &[Vec<EgoState>] {
        &self.states
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ego::LqrTracker;
    use crate::geometry::Pose;

    #[test]
    fn cached_commands_equal_the_ego_tracker() {
        let vehicle = VehicleParameters::PACIFICA;
        // A gentle left curve with a speed change, and an ego off the path.
        let states: Vec<EgoState> = (0..=40)
            .map(|k| {
                let t = k as f64 * 0.1;
                let s = 6.0 * t + 0.2 * t * t;
                let th = s / 40.0;
                EgoState {
                    time_s: 3.0 + t,
                    rear_axle: Pose::new(40.0 * th.sin(), 40.0 * (1.0 - th.cos()), th),
                    ..Default::default()
                }
            })
            .collect();
        let trajectory = Trajectory::new(states);
        let cached = CachedLqr::new(LqrParams::default());
        let reference = cached.fit(trajectory.clone());
        let tracker = LqrTracker::new(LqrParams::default());
        for (k, y) in [(0usize, 0.4), (5, -0.3), (20, 0.0)] {
            let current = EgoState {
                time_s: 3.0 + k as f64 * 0.1,
                rear_axle: Pose::new(k as f64 * 0.6, y, 0.05),
                velocity: [5.5, 0.0],
                steering_angle: 0.02,
                ..Default::default()
            };
            let a = cached.command(&current, &reference, &vehicle);
            let b = tracker.track(&current, &trajectory, &vehicle);
            assert!((a.0 - b.0).abs() < 1e-9 && (a.1 - b.1).abs() < 1e-9, "{a:?} vs {b:?}");
        }
        // Near standstill the stopping controller applies.
        let stopped =
            Trajectory::new((0..=40).map(|k| EgoState { time_s: k as f64 * 0.1, ..Default::default() }).collect());
        let reference = cached.fit(stopped.clone());
        let current = EgoState { velocity: [0.1, 0.0], ..Default::default() };
        let a = cached.command(&current, &reference, &vehicle);
        assert_eq!(a, tracker.track(&current, &stopped, &vehicle));
    }
}
