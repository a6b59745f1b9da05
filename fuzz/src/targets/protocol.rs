//! The wire: a record of any of the five message types, decoded and validated as a receiver
//! does; an accepted scene also goes through the LLM daemon's routing read-out.

use asyncdriver_protocol::health::{Component, Health, HealthState};
use asyncdriver_protocol::record::{decode_record, encode_record};
use asyncdriver_protocol::{
    InstructionCommand, InstructionFeature, InstructionKind, Message, PlannedTrajectory, SceneFrame,
};

use super::{frames, seed_scenario};
use crate::run::{Scratch, SeedSource, Target, Verdict};

/// `protocol::record::decode_record` of every message type.
pub const RECORDS: Target = Target {
    name: "records",
    about: "protocol records of the five message types (first byte picks the type), decoded and validated",
    seeds,
    run,
};

fn tagged<T: Message>(tag: u8, msg: &T) -> Result<Vec<u8>, String> {
    let mut out = vec![tag];
    out.extend(encode_record(msg).map_err(|e| e.to_string())?);
    Ok(out)
}

fn seeds(_: &SeedSource) -> Result<Vec<Vec<u8>>, String> {
    let sc = seed_scenario()?;
    let mut out = Vec::new();
    for frame in frames(&sc, &[sc.t0_index, sc.t0_index + 40], &[]) {
        out.push(tagged(0, &*frame)?);
    }
    let mut plan = PlannedTrajectory::zeroed();
    plan.scene_seq = 9;
    for (k, pose) in plan.poses.iter_mut().enumerate() {
        pose.x = 0.8 * k as f32;
        pose.heading = 0.01 * k as f32;
    }
    plan.timing.total_us = 1234;
    out.push(tagged(1, &plan)?);
    let mut feature = InstructionFeature::zeroed();
    for (k, v) in feature.feature.iter_mut().enumerate() {
        *v = ((k as f32) * 0.37).sin();
    }
    feature.llm_start_us = 1;
    feature.llm_end_us = 2;
    feature.timestamp_us = 3;
    feature.model_name.set("SmolLM2", "model_name").map_err(|e| e.to_string())?;
    feature.instruction_text.set("turn left in 20 meters. stop. ", "instruction_text").map_err(|e| e.to_string())?;
    out.push(tagged(2, &feature)?);
    let cmd =
        |r: Result<InstructionCommand, _>| r.map_err(|e: asyncdriver_protocol::error::ProtocolError| e.to_string());
    out.push(tagged(3, &cmd(InstructionCommand::new(3, 4, InstructionKind::TurnLeft, Some(40.0), 5.0, None))?)?);
    out.push(tagged(3, &cmd(InstructionCommand::new(4, 5, InstructionKind::Say, None, 0.0, Some("slow down")))?)?);
    out.push(tagged(3, &cmd(InstructionCommand::set_speed(5, 6, 4.5, 2.0))?)?);
    let mut health = Health::new(Component::Planner, HealthState::Degraded);
    health.ticks = 150;
    health.set_last_error("feature stale");
    out.push(tagged(4, &health)?);
    Ok(out)
}

fn run(_: &Scratch, data: &[u8]) -> Verdict {
    let Some((&tag, record)) = data.split_first() else {
        return Verdict::Rejected("empty".into());
    };
    match tag % 5 {
        0 => match decode_record::<SceneFrame>(record) {
            Ok(frame) => {
                // What the LLM daemon makes of an accepted scene.
                let _ = asyncdriver_routing::frame_instruction(&frame);
                Verdict::Accepted
            }
            Err(e) => Verdict::Rejected(e.to_string()),
        },
        1 => Verdict::of(decode_record::<PlannedTrajectory>(record)),
        2 => Verdict::of(decode_record::<InstructionFeature>(record)),
        3 => Verdict::of(decode_record::<InstructionCommand>(record)),
        _ => Verdict::of(decode_record::<Health>(record)),
    }
}
