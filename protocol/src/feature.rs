//! [`InstructionFeature`]: the LLM daemon's 256-d feature for the planner.

use crate::dims::FEATURE_DIM;
use crate::error::{ProtocolError, Result, check_abs, check_range, check_zero};
use crate::limits::*;
use iceoryx2::prelude::ZeroCopySend;

/// The alignment-assistance heads' outputs (fact sheet §3.4), for telemetry and debugging.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend, bincode::Encode, bincode::Decode)]
#[type_name("AsyncDriverAlignmentTelemetryV1")]
pub struct AlignmentTelemetry {
    /// Predicted [vx, vy, ax, ay] of the rear axle, body frame (m/s, m/s²).
    pub ego_v_a: [f32; 4],
    /// Probabilities [left lane exists, right lane exists].
    pub neighbour_lane: [f32; 2],
    /// Probabilities [accelerate, decelerate, keep].
    pub acc_class: [f32; 3],
    /// Probability of a lane change within 5 s.
    pub lane_change: f32,
    /// Probabilities [red, yellow, green, unknown] (the heads' order, not the lane tensor's).
    pub traffic_light: [f32; 4],
}

impl AlignmentTelemetry {
    pub const ZERO: AlignmentTelemetry = AlignmentTelemetry {
        ego_v_a: [0.0; 4],
        neighbour_lane: [0.0; 2],
        acc_class: [0.0; 3],
        lane_change: 0.0,
        traffic_light: [0.0; 4],
    };

    /// Every probability output with its field name and index.
    fn probabilities(&self) -> impl Iterator<Item = (&'static str, usize, f32)> + '_ {
        fn tagged<'a>(name: &'static str, v: &'a [f32]) -> impl Iterator<Item = (&'static str, usize, f32)> + 'a {
            v.iter().copied().enumerate().map(move |(i, x)| (name, i, x))
        }
        tagged("alignment.neighbour_lane", &self.neighbour_lane)
            .chain(tagged("alignment.acc_class", &self.acc_class))
            .chain(tagged("alignment.lane_change", std::slice::from_ref(&self.lane_change)))
            .chain(tagged("alignment.traffic_light", &self.traffic_light))
    }

    fn as_flat(&self) -> [f32; 14] {
        let mut out = [0.0; 14];
        out[..4].copy_from_slice(&self.ego_v_a);
        out[4..6].copy_from_slice(&self.neighbour_lane);
        out[6..9].copy_from_slice(&self.acc_class);
        out[9] = self.lane_change;
        out[10..].copy_from_slice(&self.traffic_light);
        out
    }
}

/// Bits of [`InstructionFeature::flags`].
pub mod feature_flags {
    /// `alignment` holds the heads' outputs; otherwise it is zero.
    pub const HAS_ALIGNMENT: u32 = 1 << 0;
    pub const ALL: u32 = HAS_ALIGNMENT;
}

/// The LLM's instruction feature: the feature adapter's output (5120 → 256) on the last token
/// of the prompt built from scene `source_scene_seq`.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend, bincode::Encode, bincode::Decode)]
#[type_name("AsyncDriverInstructionFeatureV1")]
pub struct InstructionFeature {
    pub seq: u64,
    /// Wall-clock publish time (µs since the UNIX epoch).
    pub timestamp_us: u64,
    /// Wall-clock time the LLM started on this feature (µs since the UNIX epoch).
    pub started_us: u64,
    /// `seq` and `tick` of the scene the prompt was built from.
    pub source_scene_seq: u64,
    pub source_scene_tick: u64,
    /// [`feature_flags`] bits.
    pub flags: u32,
    pub feature: [f32; FEATURE_DIM],
    pub alignment: AlignmentTelemetry,
}

pub const INSTRUCTION_FEATURE_BYTES: usize = 1_128;
const _: () = assert!(core::mem::size_of::<InstructionFeature>() == INSTRUCTION_FEATURE_BYTES);

impl InstructionFeature {
    pub const fn zeroed() -> Self {
        Self {
            seq: 0,
            timestamp_us: 0,
            started_us: 0,
            source_scene_seq: 0,
            source_scene_tick: 0,
            flags: 0,
            feature: [0.0; FEATURE_DIM],
            alignment: AlignmentTelemetry::ZERO,
        }
    }

    pub fn has_alignment(&self) -> bool {
        self.flags & feature_flags::HAS_ALIGNMENT != 0
    }

    /// Checks flags, the feature's finiteness and magnitude, and the telemetry's probabilities.
    pub fn validate(&self) -> Result<()> {
        if self.flags & !feature_flags::ALL != 0 {
            return Err(ProtocolError::UnknownCode { field: "flags", value: self.flags });
        }
        if self.started_us > self.timestamp_us {
            return Err(ProtocolError::OutOfRange {
                field: "started_us".into(),
                value: self.started_us as f64,
                min: 0.0,
                max: self.timestamp_us as f64,
            });
        }
        for (i, &v) in self.feature.iter().enumerate() {
            check_abs(v as f64, MAX_FEATURE_ABS, || format!("feature[{i}]"))?;
        }
        if !self.has_alignment() {
            return check_zero(&self.alignment.as_flat(), || "alignment".into());
        }
        let a = &self.alignment;
        for (i, &v) in a.ego_v_a.iter().enumerate() {
            let bound = if i < 2 { MAX_SPEED_MPS } else { MAX_ACCEL_MPS2 };
            check_abs(v as f64, bound, || format!("alignment.ego_v_a[{i}]"))?;
        }
        for (name, i, v) in a.probabilities() {
            check_range(v as f64, 0.0, 1.0, || format!("{name}[{i}]"))?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn validation() {
        let mut f = InstructionFeature::zeroed();
        f.feature[17] = 0.25;
        f.validate().unwrap();
        f.flags = feature_flags::HAS_ALIGNMENT;
        f.alignment.traffic_light = [0.1, 0.1, 0.7, 0.1];
        f.validate().unwrap();
        f.alignment.acc_class[2] = 1.5;
        assert!(
            matches!(f.validate(), Err(ProtocolError::OutOfRange { field, .. }) if field == "alignment.acc_class[2]")
        );
        f.flags = 0; // telemetry present but not flagged
        assert!(matches!(f.validate(), Err(ProtocolError::PaddingNotZero { .. })));
        let mut g = InstructionFeature::zeroed();
        g.feature[255] = f32::NAN;
        assert!(matches!(g.validate(), Err(ProtocolError::NonFinite { field, .. }) if field == "feature[255]"));
        let mut h = InstructionFeature::zeroed();
        h.started_us = 10;
        assert!(h.validate().is_err());
    }
}
