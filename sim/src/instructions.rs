//! The paper's rule-based routing instructions (AsyncDriver fact sheet §4.2).
//!
//! The generator is the crate [`asyncdriver_routing`], so that the LLM daemon composes the
//! same text from a received scene's reference path; this module re-exports it and makes the
//! simulator's [`Pose`] a path pose.

pub use asyncdriver_routing::*;

use crate::geometry::Pose;

impl PathPose for Pose {
    fn x(&self) -> f64 {
        self.x
    }
    fn y(&self) -> f64 {
        self.y
    }
    fn heading(&self) -> f64 {
        self.heading
    }
    fn from_xyh(x: f64, y: f64, heading: f64) -> Self {
        Pose::new(x, y, heading)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn simulator_poses_read_like_plain_poses() {
        let sim: Vec<Pose> = (0..=40).map(|i| Pose::new(i as f64, 0.02 * i as f64, 0.0)).collect();
        let plain: Vec<Pose2> = sim.iter().map(|p| Pose2::new(p.x, p.y, p.heading)).collect();
        assert_eq!(instructions_from_path(&sim), instructions_from_path(&plain));
        assert_eq!(runtime_instruction(&sim).to_text(), runtime_instruction(&plain).to_text());
        assert_eq!(resample_poses(&sim, 0.5, 10.0).len(), 21);
    }
}
