//! Recording: messages to and from bytes with bincode 2's native derive.
//!
//! serde cannot derive for arrays longer than 32, so the messages use bincode's own
//! `Encode`/`Decode`. The configuration is bincode's standard one with fixed-width integers:
//! every record of a message type then has the same length, and f32 arrays are copied as is.

use crate::Message;
use crate::error::{ProtocolError, Result};

/// The bincode configuration of every record.
pub fn record_config() -> impl bincode::config::Config {
    bincode::config::standard().with_fixed_int_encoding()
}

/// Encodes one message.
pub fn encode_record<T: Message>(msg: &T) -> Result<Vec<u8>> {
    bincode::encode_to_vec(msg, record_config()).map_err(|e| ProtocolError::Encode(e.to_string()))
}

/// Decodes one message that fills `bytes` exactly, and validates it.
pub fn decode_record<T: Message>(bytes: &[u8]) -> Result<T> {
    let (msg, used): (T, usize) =
        bincode::decode_from_slice(bytes, record_config()).map_err(|e| ProtocolError::Decode(e.to_string()))?;
    if used != bytes.len() {
        return Err(ProtocolError::TrailingBytes(bytes.len() - used));
    }
    msg.validate()?;
    Ok(msg)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::*;

    fn round_trip<T: Message + PartialEq>(msg: &T) {
        let bytes = encode_record(msg).unwrap();
        let back: T = decode_record(&bytes).unwrap();
        assert!(back == *msg, "{msg:?} did not survive the round trip");
        // Truncated and padded records are refused, not misread.
        assert!(decode_record::<T>(&bytes[..bytes.len() - 1]).is_err());
        let mut longer = bytes.clone();
        longer.push(0);
        assert!(matches!(decode_record::<T>(&longer), Err(ProtocolError::TrailingBytes(1))));
    }

    #[test]
    fn every_message_round_trips() {
        let mut scene = SceneFrame::boxed_zeroed();
        scene.seq = 9;
        scene.tick = 4;
        scene.ego_pose_global = [664_430.5, 3_997_940.25, -1.25];
        scene.neighbor_count = 1;
        for row in scene.neighbor_agents_past[0].iter_mut() {
            row[dims::neighbor::X] = -3.5;
            row[dims::neighbor::IS_PEDESTRIAN] = 1.0;
        }
        scene.instruction.set("turn left in 12.3 meters. ", "instruction").unwrap();
        round_trip(&*scene);
        // The frame has no padding, so its record is exactly its in-memory size.
        assert_eq!(encode_record(&*scene).unwrap().len(), SCENE_FRAME_BYTES);

        let mut plan = PlannedTrajectory::zeroed();
        plan.scene_seq = 9;
        plan.poses[3].heading = 0.125;
        plan.timing.total_us = 1234;
        round_trip(&plan);

        let mut feature = InstructionFeature::zeroed();
        feature.feature[100] = -0.5;
        feature.llm_start_us = 1;
        feature.llm_end_us = 2;
        feature.timestamp_us = 3;
        feature.applied_command_seq = 7;
        feature.model_name.set("SmolLM2", "model_name").unwrap();
        feature.instruction_text.set("stop", "instruction_text").unwrap();
        round_trip(&feature);
        // The feature has no implicit padding either.
        assert_eq!(encode_record(&feature).unwrap().len(), INSTRUCTION_FEATURE_BYTES);

        round_trip(&InstructionCommand::new(3, 4, InstructionKind::TurnLeft, Some(40.0), 5.0, None).unwrap());
        round_trip(&InstructionCommand::new(4, 5, InstructionKind::Say, None, 0.0, Some("slow down, kids")).unwrap());
        assert_eq!(
            encode_record(&InstructionCommand::zeroed()).unwrap().len(),
            INSTRUCTION_COMMAND_BYTES,
            "the command record is its in-memory size"
        );

        let mut health = Health::new(Component::Simulator, HealthState::Ok);
        health.ticks = 150;
        health.set_last_error("none");
        round_trip(&health);
    }

    #[test]
    fn fixed_width_records() {
        let a = encode_record(&PlannedTrajectory::zeroed()).unwrap();
        let mut p = PlannedTrajectory::zeroed();
        p.seq = u64::MAX;
        let b = encode_record(&p).unwrap();
        assert_eq!(a.len(), b.len());
    }

    #[test]
    fn invalid_content_is_refused_on_decode() {
        let mut plan = PlannedTrajectory::zeroed();
        plan.poses[0].x = 5000.0;
        let bytes = encode_record(&plan).unwrap();
        assert!(matches!(decode_record::<PlannedTrajectory>(&bytes), Err(ProtocolError::OutOfRange { .. })));
    }
}
