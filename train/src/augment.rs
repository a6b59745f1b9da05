//! Ego-state perturbation of training samples.
//!
//! A planner trained only on the expert's states never sees the states its own small errors lead
//! to in closed loop (a lateral offset from the lane centre, a heading error), so it has not learnt
//! how to come back. A perturbed copy of a sample moves the ego's current rear axle by a random
//! offset `δ = (dx, dy, dθ)` in the expert's own frame and asks for a future that returns to the
//! expert's:
//!
//! - the **history** drifts into the offset: a state `τ` seconds before the current one is moved by
//!   `w(τ)·δ` with `w` a smoothstep from 1 (now) to 0 (`history_buildup_s` ago), so the LSTM sees a
//!   drift that could have happened, not a jump;
//! - the **target** starts at the offset and fades it out: the expert's pose at `t` is moved by
//!   `(1 − smoothstep(t / return_horizon_s))·δ`, so after `return_horizon_s` the target is the
//!   expert's path and timing again;
//! - the map, the agents and their futures are unchanged in the world; everything is expressed in
//!   the perturbed ego frame by the same [`ObservationBuilder`](asyncdriver_sim::observation) code
//!   that builds the unperturbed sample.
//!
//! Offsets are applied as rigid motions about the expert's current rear axle (a partial offset
//! `w·δ` is the motion `(w·dx, w·dy, w·dθ)` in that frame). Only training samples get copies; the
//! validation part stays unperturbed so that validation losses compare across datasets.

use asyncdriver_sim::geometry::Pose;
use asyncdriver_sim::scenarios::mix64;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

/// What the perturbed copies look like (the `dataset --augment-*` flags).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct AugmentSpec {
    /// Probability that a training sample gets one perturbed copy (the original is kept).
    pub probability: f64,
    /// Standard deviation of the offset along the expert's heading (m).
    pub longitudinal_sigma_m: f64,
    /// Standard deviation of the offset across the expert's heading (m).
    pub lateral_sigma_m: f64,
    /// Standard deviation of the heading offset (rad).
    pub heading_sigma_rad: f64,
    /// Offsets are clipped at this many standard deviations.
    pub clip_sigmas: f64,
    /// Seconds of history over which the offset builds up.
    pub history_buildup_s: f64,
    /// Seconds of future over which the target returns to the expert's.
    pub return_horizon_s: f64,
}

impl Default for AugmentSpec {
    fn default() -> Self {
        Self {
            probability: 0.5,
            longitudinal_sigma_m: 0.5,
            lateral_sigma_m: 0.5,
            heading_sigma_rad: 0.1,
            clip_sigmas: 2.0,
            history_buildup_s: 1.0,
            return_horizon_s: 3.0,
        }
    }
}

/// Why an [`AugmentSpec`] is refused by [`AugmentSpec::validate`].
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum AugmentError {
    /// [`AugmentSpec::probability`] lies outside [0, 1] (or is NaN).
    #[error("augmentation probability {0} is not in [0, 1]")]
    Probability(f64),
    /// A standard deviation or `clip_sigmas` is negative or not finite.
    #[error("augmentation {name} = {value} must be finite and ≥ 0")]
    Sigma {
        /// Name of the offending [`AugmentSpec`] field.
        name: &'static str,
        /// Its value.
        value: f64,
    },
    /// `history_buildup_s` or `return_horizon_s` is not a finite positive duration.
    #[error("augmentation {name} = {value} s must be finite and > 0")]
    Horizon {
        /// Name of the offending [`AugmentSpec`] field.
        name: &'static str,
        /// Its value (s).
        value: f64,
    },
}

impl AugmentSpec {
    /// Checks that the probability is in [0, 1], the standard deviations and the clip are finite
    /// and ≥ 0, and both horizons are finite and > 0.
    pub fn validate(&self) -> Result<(), AugmentError> {
        if !(0.0..=1.0).contains(&self.probability) {
            return Err(AugmentError::Probability(self.probability));
        }
        for (name, value) in [
            ("longitudinal_sigma_m", self.longitudinal_sigma_m),
            ("lateral_sigma_m", self.lateral_sigma_m),
            ("heading_sigma_rad", self.heading_sigma_rad),
            ("clip_sigmas", self.clip_sigmas),
        ] {
            if !value.is_finite() || value < 0.0 {
                return Err(AugmentError::Sigma { name, value });
            }
        }
        for (name, value) in
            [("history_buildup_s", self.history_buildup_s), ("return_horizon_s", self.return_horizon_s)]
        {
            if !value.is_finite() || value <= 0.0 {
                return Err(AugmentError::Horizon { name, value });
            }
        }
        Ok(())
    }

    /// The offset for one sample, or `None` when it gets no copy. Deterministic in
    /// `(seed, step)`, so a dataset is reproducible whatever the thread count.
    pub fn draw(&self, seed: u64, step: usize) -> Option<Pose> {
        let mut rng = ChaCha8Rng::seed_from_u64(mix64(seed ^ mix64(0xA06E_0000 ^ step as u64)));
        if rng.random::<f64>() >= self.probability {
            return None;
        }
        let mut normal =
            |sigma: f64| (standard_normal(&mut rng) * sigma).clamp(-self.clip_sigmas * sigma, self.clip_sigmas * sigma);
        let dx = normal(self.longitudinal_sigma_m);
        let dy = normal(self.lateral_sigma_m);
        let dh = normal(self.heading_sigma_rad);
        Some(Pose::new(dx, dy, dh))
    }

    /// Weight of the offset on a history state `seconds_before` the current one.
    pub fn history_weight(&self, seconds_before: f64) -> f64 {
        smoothstep(1.0 - seconds_before / self.history_buildup_s)
    }

    /// Weight of the offset on the target `seconds_ahead` of the current state.
    pub fn future_weight(&self, seconds_ahead: f64) -> f64 {
        1.0 - smoothstep(seconds_ahead / self.return_horizon_s)
    }
}

/// Box–Muller (rand 0.9 without `rand_distr`).
fn standard_normal(rng: &mut impl Rng) -> f64 {
    let u1 = rng.random::<f64>().max(f64::MIN_POSITIVE);
    let u2 = rng.random::<f64>();
    (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
}

/// `3x² − 2x³` on `x` clamped to [0, 1].
pub fn smoothstep(x: f64) -> f64 {
    let x = x.clamp(0.0, 1.0);
    x * x * (3.0 - 2.0 * x)
}

/// `pose` moved by the fraction `weight` of the rigid offset `offset`, which is expressed in
/// `anchor`'s frame (see the module docs).
pub fn shift_pose(anchor: &Pose, offset: &Pose, weight: f64, pose: &Pose) -> Pose {
    let partial = Pose::new(weight * offset.x, weight * offset.y, weight * offset.heading);
    anchor.to_global(&partial.to_global(&anchor.to_local(pose)))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn weights_run_from_full_offset_to_none() {
        let spec = AugmentSpec::default();
        assert_eq!(spec.history_weight(0.0), 1.0);
        assert_eq!(spec.history_weight(spec.history_buildup_s), 0.0);
        assert_eq!(spec.history_weight(5.0), 0.0);
        assert!(spec.future_weight(0.1) > 0.99);
        assert_eq!(spec.future_weight(spec.return_horizon_s), 0.0);
        assert_eq!(spec.future_weight(8.0), 0.0);
        let mid = spec.future_weight(spec.return_horizon_s / 2.0);
        assert!((mid - 0.5).abs() < 1e-12, "{mid}");
    }

    #[test]
    fn shifting_the_anchor_gives_the_offset_pose() {
        let anchor = Pose::new(10.0, -3.0, 0.7);
        let offset = Pose::new(0.4, -1.2, 0.15);
        let moved = shift_pose(&anchor, &offset, 1.0, &anchor);
        let local = anchor.to_local(&moved);
        assert!((local.x - 0.4).abs() < 1e-12 && (local.y + 1.2).abs() < 1e-12 && (local.heading - 0.15).abs() < 1e-12);
        let same = shift_pose(&anchor, &offset, 0.0, &Pose::new(3.0, 4.0, -1.0));
        assert!((same.x - 3.0).abs() < 1e-12 && (same.y - 4.0).abs() < 1e-12 && (same.heading + 1.0).abs() < 1e-12);
    }

    #[test]
    fn draws_are_deterministic_clipped_and_follow_the_probability() {
        let spec = AugmentSpec::default();
        assert_eq!(spec.draw(7, 30), spec.draw(7, 30));
        let drawn: Vec<Pose> = (0..4000).filter_map(|s| spec.draw(11, s)).collect();
        let share = drawn.len() as f64 / 4000.0;
        assert!((share - 0.5).abs() < 0.05, "{share}");
        let clip = spec.clip_sigmas * spec.lateral_sigma_m;
        assert!(
            drawn.iter().all(|d| d.y.abs() <= clip && d.heading.abs() <= spec.clip_sigmas * spec.heading_sigma_rad)
        );
        let var = drawn.iter().map(|d| d.y * d.y).sum::<f64>() / drawn.len() as f64;
        // A normal clipped at ±2σ has variance ≈ 0.92 σ² (σ² = 0.25 here).
        assert!(var > 0.6 * 0.25 && var < 1.05 * 0.25, "{var}");
        assert!(AugmentSpec { probability: 0.0, ..spec }.draw(1, 1).is_none());
        assert!(AugmentSpec { probability: 1.0, ..spec }.draw(1, 1).is_some());
    }

    #[test]
    fn invalid_specs_are_refused() {
        let spec = AugmentSpec::default();
        assert_eq!(AugmentSpec { probability: 1.5, ..spec }.validate(), Err(AugmentError::Probability(1.5)));
        assert!(AugmentSpec { lateral_sigma_m: f64::NAN, ..spec }.validate().is_err());
        assert!(AugmentSpec { return_horizon_s: 0.0, ..spec }.validate().is_err());
        assert!(spec.validate().is_ok());
    }
}
