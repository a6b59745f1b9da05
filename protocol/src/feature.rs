//! [`InstructionFeature`]: the LLM daemon's 256-d feature for the planner.

use crate::dims::{FEATURE_DIM, FEATURE_INSTRUCTION_TEXT_BYTES, MODEL_NAME_BYTES};
use crate::error::{ProtocolError, Result, check_abs, check_range, check_zero};
use crate::limits::*;
use crate::text::FixedText;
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
    /// All heads zero (no alignment output).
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
    /// Every defined bit; a flags word with any other bit set is rejected.
    pub const ALL: u32 = HAS_ALIGNMENT;
}

/// The LLM's instruction feature: the feature adapter's output (5120 → 256) on the last token
/// of the prompt built from scene `source_scene_seq`, with everything needed to judge how old
/// it is and what it was computed from.
///
/// Times are wall clock, µs since the UNIX epoch: `llm_start_us ≤ llm_end_us ≤ timestamp_us`.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend, bincode::Encode, bincode::Decode)]
#[type_name("AsyncDriverInstructionFeatureV2")]
pub struct InstructionFeature {
    /// Publisher's sequence number, increasing by one per feature.
    pub seq: u64,
    /// Publish time.
    pub timestamp_us: u64,
    /// The LLM started on the prompt.
    pub llm_start_us: u64,
    /// The feature was ready.
    pub llm_end_us: u64,
    /// `seq`, `tick` and simulation time (µs) of the scene the prompt was built from.
    pub source_scene_seq: u64,
    /// The source scene's simulation tick.
    pub source_scene_tick: u64,
    /// The source scene's simulation time (µs).
    pub source_scene_sim_time_us: u64,
    /// Identity of the weights (a hash of the model file and adapter; 0 = unknown).
    pub model_fingerprint: u64,
    /// `seq` of the newest [`crate::InstructionCommand`] the prompt included; 0 = none.
    pub applied_command_seq: u64,
    /// [`feature_flags`] bits.
    pub flags: u32,
    /// Human-readable model name, e.g. `SmolLM2-135M-Instruct.Q4_1`.
    pub model_name: FixedText<MODEL_NAME_BYTES>,
    /// The instruction text the prompt actually carried (routing plus operator words).
    pub instruction_text: FixedText<FEATURE_INSTRUCTION_TEXT_BYTES>,
    /// The instruction feature the planner's Adaptive Injection Block attends to.
    pub feature: [f32; FEATURE_DIM],
    /// The Alignment Assistance heads' outputs on the same hidden state (valid with
    /// [`feature_flags::HAS_ALIGNMENT`]).
    pub alignment: AlignmentTelemetry,
}

/// Size of an [`InstructionFeature`] on the wire (checked at compile time).
pub const INSTRUCTION_FEATURE_BYTES: usize = 1_736;
const _: () = assert!(core::mem::size_of::<InstructionFeature>() == INSTRUCTION_FEATURE_BYTES);

impl InstructionFeature {
    /// All fields zero.
    pub const fn zeroed() -> Self {
        Self {
            seq: 0,
            timestamp_us: 0,
            llm_start_us: 0,
            llm_end_us: 0,
            source_scene_seq: 0,
            source_scene_tick: 0,
            source_scene_sim_time_us: 0,
            model_fingerprint: 0,
            applied_command_seq: 0,
            flags: 0,
            model_name: FixedText::zeroed(),
            instruction_text: FixedText::zeroed(),
            feature: [0.0; FEATURE_DIM],
            alignment: AlignmentTelemetry::ZERO,
        }
    }

    /// Whether `alignment` holds the heads' outputs.
    pub fn has_alignment(&self) -> bool {
        self.flags & feature_flags::HAS_ALIGNMENT != 0
    }

    /// Time from the end of the LLM run to `now_us` (µs), 0 if `now_us` is earlier.
    pub fn age_since_llm_end_us(&self, now_us: u64) -> u64 {
        now_us.saturating_sub(self.llm_end_us)
    }

    /// Checks flags, time order, texts, the feature's finiteness and magnitude, and the
    /// telemetry's probabilities.
    pub fn validate(&self) -> Result<()> {
        if self.flags & !feature_flags::ALL != 0 {
            return Err(ProtocolError::UnknownCode { field: "flags", value: self.flags });
        }
        let order =
            [("llm_start_us", self.llm_start_us, self.llm_end_us), ("llm_end_us", self.llm_end_us, self.timestamp_us)];
        for (field, earlier, later) in order {
            if earlier > later {
                return Err(ProtocolError::OutOfRange {
                    field: field.into(),
                    value: earlier as f64,
                    min: 0.0,
                    max: later as f64,
                });
            }
        }
        self.model_name.validate("model_name")?;
        self.instruction_text.validate("instruction_text")?;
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
        h.llm_start_us = 10;
        assert!(matches!(h.validate(), Err(ProtocolError::OutOfRange { field, .. }) if field == "llm_start_us"));
        h.llm_end_us = 20;
        assert!(matches!(h.validate(), Err(ProtocolError::OutOfRange { field, .. }) if field == "llm_end_us"));
        h.timestamp_us = 25;
        h.validate().unwrap();
        assert_eq!((h.age_since_llm_end_us(30), h.age_since_llm_end_us(5)), (10, 0));
        h.model_name.set("SmolLM2-135M", "model_name").unwrap();
        h.instruction_text.set("turn left in 12.0 meters", "instruction_text").unwrap();
        h.validate().unwrap();
        h.instruction_text.bytes[3] = 0xfe;
        assert!(matches!(h.validate(), Err(ProtocolError::InvalidUtf8 { field: "instruction_text", .. })));
    }
}
