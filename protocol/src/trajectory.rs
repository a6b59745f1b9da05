//! [`PlannedTrajectory`]: a planner's answer to one [`crate::SceneFrame`].

use crate::dims::PLAN_POSES;
use crate::error::{ProtocolError, Result, check_abs, check_range};
use crate::limits::*;
use iceoryx2::prelude::ZeroCopySend;

/// Bits of [`PlannedTrajectory::flags`].
pub mod plan_flags {
    /// An instruction feature was used; `feature_seq` and `feature_age_us` are meaningful.
    pub const USED_FEATURE: u32 = 1 << 0;
    /// The planner fell back to its rule-based path (no learned plan this tick).
    pub const FALLBACK: u32 = 1 << 1;
    /// Every defined bit; a flags word with any other bit set is rejected.
    pub const ALL: u32 = USED_FEATURE | FALLBACK;
}

/// One planned pose, in the ego frame of the answered scene.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend, bincode::Encode, bincode::Decode)]
#[type_name("AsyncDriverPlannedPoseV1")]
pub struct PlannedPose {
    /// Rear-axle position x (m).
    pub x: f32,
    /// Rear-axle position y (m).
    pub y: f32,
    /// Heading (rad); may be unwrapped.
    pub heading: f32,
    /// Longitudinal speed (m/s).
    pub speed: f32,
    /// Longitudinal acceleration (m/s²).
    pub acceleration: f32,
}

impl PlannedPose {
    /// All fields zero.
    pub const ZERO: PlannedPose = PlannedPose { x: 0.0, y: 0.0, heading: 0.0, speed: 0.0, acceleration: 0.0 };
}

/// Where the planner's time went (µs).
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, ZeroCopySend, bincode::Encode, bincode::Decode)]
#[type_name("AsyncDriverPlanTimingV1")]
pub struct PlanTiming {
    /// From the scene's publish time to the planner reading it.
    pub scene_wait_us: u32,
    /// Turning the scene into model inputs.
    pub preprocess_us: u32,
    /// The network (or rule) forward pass.
    pub inference_us: u32,
    /// Post-processing (path refinement, speed profile).
    pub postprocess_us: u32,
    /// Reading the scene to publishing the answer.
    pub total_us: u32,
}

/// 80 poses at 0.1 s (t = 0.1 … 8.0 s after the scene's current state), in the ego frame of the
/// answered scene (rear axle, x forward, y left).
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend, bincode::Encode, bincode::Decode)]
#[type_name("AsyncDriverPlannedTrajectoryV1")]
pub struct PlannedTrajectory {
    /// Sequence number of the publisher.
    pub seq: u64,
    /// Wall-clock publish time (µs since the UNIX epoch).
    pub timestamp_us: u64,
    /// `seq` of the answered scene.
    pub scene_seq: u64,
    /// `tick` of the answered scene.
    pub scene_tick: u64,
    /// `seq` of the instruction feature used (see [`plan_flags::USED_FEATURE`]).
    pub feature_seq: u64,
    /// Age of that feature when the plan was made (µs).
    pub feature_age_us: u64,
    /// [`plan_flags`] bits.
    pub flags: u32,
    /// Where the planner's time went on this plan.
    pub timing: PlanTiming,
    /// The plan: [`PLAN_POSES`] poses at [`crate::dims::STEP_S`], starting one step ahead.
    pub poses: [PlannedPose; PLAN_POSES],
}

/// Size of a [`PlannedTrajectory`] on the wire (checked at compile time).
pub const PLANNED_TRAJECTORY_BYTES: usize = 1_672;
const _: () = assert!(core::mem::size_of::<PlannedTrajectory>() == PLANNED_TRAJECTORY_BYTES);

impl PlannedTrajectory {
    /// All fields zero.
    pub const fn zeroed() -> Self {
        Self {
            seq: 0,
            timestamp_us: 0,
            scene_seq: 0,
            scene_tick: 0,
            feature_seq: 0,
            feature_age_us: 0,
            flags: 0,
            timing: PlanTiming { scene_wait_us: 0, preprocess_us: 0, inference_us: 0, postprocess_us: 0, total_us: 0 },
            poses: [PlannedPose::ZERO; PLAN_POSES],
        }
    }

    /// Whether the plan used an instruction feature ([`plan_flags::USED_FEATURE`]).
    pub fn used_feature(&self) -> bool {
        self.flags & plan_flags::USED_FEATURE != 0
    }

    /// Checks flags and that every pose is finite and plausible.
    pub fn validate(&self) -> Result<()> {
        if self.flags & !plan_flags::ALL != 0 {
            return Err(ProtocolError::UnknownCode { field: "flags", value: self.flags });
        }
        for (k, p) in self.poses.iter().enumerate() {
            check_abs(p.x as f64, MAX_COORD_M, || format!("poses[{k}].x"))?;
            check_abs(p.y as f64, MAX_COORD_M, || format!("poses[{k}].y"))?;
            check_abs(p.heading as f64, MAX_PLAN_HEADING_RAD, || format!("poses[{k}].heading"))?;
            check_range(p.speed as f64, -MAX_SPEED_MPS, MAX_SPEED_MPS, || format!("poses[{k}].speed"))?;
            check_abs(p.acceleration as f64, MAX_ACCEL_MPS2, || format!("poses[{k}].acceleration"))?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    pub(crate) fn sample_plan() -> PlannedTrajectory {
        let mut t = PlannedTrajectory::zeroed();
        t.scene_seq = 3;
        t.scene_tick = 2;
        for (k, p) in t.poses.iter_mut().enumerate() {
            p.x = 0.5 * (k + 1) as f32;
            p.speed = 5.0;
        }
        t
    }

    #[test]
    fn validation() {
        sample_plan().validate().unwrap();
        let mut t = sample_plan();
        t.poses[79].y = f32::INFINITY;
        assert!(matches!(t.validate(), Err(ProtocolError::NonFinite { field, .. }) if field == "poses[79].y"));
        let mut t = sample_plan();
        t.poses[4].speed = 70.0;
        assert!(matches!(t.validate(), Err(ProtocolError::OutOfRange { field, .. }) if field == "poses[4].speed"));
        let mut t = sample_plan();
        t.flags = 1 << 7;
        assert!(matches!(t.validate(), Err(ProtocolError::UnknownCode { field: "flags", .. })));
    }
}
