//! JSON views of the messages (written by hand: the wire types derive no serde) and `echo`.

use crate::{TopicArg, unix_time_us};
use anyhow::{Context, Result};
use asyncdriver_protocol::transport::{self, QueueReceiver, Wait};
use asyncdriver_protocol::{
    FixedText, Health, InstructionCommand, InstructionFeature, Message, PlannedTrajectory, SceneFrame,
};
use iceoryx2::prelude::{NodeBuilder, ipc};
use serde_json::{Value, json};
use std::io::Write;
use std::process::ExitCode;
use std::time::{Duration, Instant};

/// How long `echo` and `monitor` sleep between polls.
pub const POLL: Duration = Duration::from_millis(1);

/// A message as JSON, with its big arrays summarised unless `full`.
pub trait JsonView: Message {
    fn json(&self, full: bool) -> Value;
    /// End of the LLM run, for messages that carry one.
    fn llm_end_us(&self) -> Option<u64> {
        None
    }
}

fn text<const N: usize>(t: &FixedText<N>) -> Value {
    match t.as_str("text") {
        Ok(s) => Value::String(s.to_string()),
        Err(e) => json!({ "invalid": e.to_string() }),
    }
}

/// min / max / mean / L2 norm of a slice.
fn summary(v: &[f32]) -> Value {
    let (mut min, mut max, mut sum, mut sq) = (f32::INFINITY, f32::NEG_INFINITY, 0.0f64, 0.0f64);
    for &x in v {
        min = min.min(x);
        max = max.max(x);
        sum += x as f64;
        sq += (x as f64) * (x as f64);
    }
    let n = v.len().max(1) as f64;
    json!({ "len": v.len(), "min": min, "max": max, "mean": sum / n, "l2": sq.sqrt() })
}

impl JsonView for SceneFrame {
    fn json(&self, full: bool) -> Value {
        let mut v = json!({
            "seq": self.seq, "tick": self.tick, "timestamp_us": self.timestamp_us, "sim_time_us": self.sim_time_us,
            "ego_pose_global": self.ego_pose_global, "ego_speed": self.ego_speed, "ego_velocity": self.ego_velocity,
            "ego_acceleration": self.ego_acceleration, "speed_limit": self.speed_limit, "flags": self.flags,
            "neighbor_count": self.neighbor_count, "lane_count": self.lane_count,
            "crosswalk_count": self.crosswalk_count, "route_lane_count": self.route_lane_count,
            "reference_path_len": self.reference_path_len, "instruction": text(&self.instruction),
        });
        if full {
            let n = (self.neighbor_count as usize).min(self.neighbor_agents_past.len());
            let lanes = (self.lane_count as usize).min(self.map_lanes.len());
            v["ego_agent_past"] = json!(self.ego_agent_past.to_vec());
            v["neighbor_agents_past"] =
                json!(self.neighbor_agents_past[..n].iter().map(|a| a.to_vec()).collect::<Vec<_>>());
            v["map_lanes"] = json!(self.map_lanes[..lanes].iter().map(|l| l.to_vec()).collect::<Vec<_>>());
            v["reference_path"] = json!(
                self.reference_path()
                    .iter()
                    .map(|p| [p.x, p.y, p.heading, p.curvature, p.speed_limit])
                    .collect::<Vec<_>>()
            );
        }
        v
    }
}

impl JsonView for PlannedTrajectory {
    fn json(&self, full: bool) -> Value {
        let pose = |p: &asyncdriver_protocol::PlannedPose| json!([p.x, p.y, p.heading, p.speed, p.acceleration]);
        let t = &self.timing;
        let mut v = json!({
            "seq": self.seq, "timestamp_us": self.timestamp_us, "scene_seq": self.scene_seq,
            "scene_tick": self.scene_tick, "feature_seq": self.feature_seq, "feature_age_us": self.feature_age_us,
            "flags": self.flags,
            "timing_us": { "scene_wait": t.scene_wait_us, "preprocess": t.preprocess_us,
                "inference": t.inference_us, "postprocess": t.postprocess_us, "total": t.total_us },
            "first_pose": pose(&self.poses[0]), "last_pose": pose(&self.poses[self.poses.len() - 1]),
        });
        if full {
            v["poses"] = json!(self.poses.iter().map(pose).collect::<Vec<_>>());
        }
        v
    }
}

impl JsonView for InstructionFeature {
    fn json(&self, full: bool) -> Value {
        let a = &self.alignment;
        let mut v = json!({
            "seq": self.seq, "timestamp_us": self.timestamp_us, "llm_start_us": self.llm_start_us,
            "llm_end_us": self.llm_end_us, "source_scene_seq": self.source_scene_seq,
            "source_scene_tick": self.source_scene_tick, "source_scene_sim_time_us": self.source_scene_sim_time_us,
            "model_fingerprint": format!("{:016x}", self.model_fingerprint), "model_name": text(&self.model_name),
            "applied_command_seq": self.applied_command_seq, "flags": self.flags,
            "instruction_text": text(&self.instruction_text),
            "feature": if full { json!(self.feature.to_vec()) } else { summary(&self.feature) },
        });
        if self.has_alignment() {
            v["alignment"] = json!({ "ego_v_a": a.ego_v_a, "neighbour_lane": a.neighbour_lane,
                "acc_class": a.acc_class, "lane_change": a.lane_change, "traffic_light": a.traffic_light });
        }
        v
    }
    fn llm_end_us(&self) -> Option<u64> {
        Some(self.llm_end_us)
    }
}

impl JsonView for InstructionCommand {
    fn json(&self, _full: bool) -> Value {
        json!({
            "seq": self.seq, "timestamp_us": self.timestamp_us,
            "kind": self.kind().map_or_else(|_| json!(self.kind), |k| json!(k.name())),
            "distance_m": self.distance(), "target_speed_mps": self.target_speed(), "ttl_s": self.ttl_s, "text": text(&self.text),
        })
    }
}

impl JsonView for Health {
    fn json(&self, _full: bool) -> Value {
        json!({
            "seq": self.seq, "timestamp_us": self.timestamp_us,
            "component": self.component().map_or_else(|_| json!(self.component), |c| json!(format!("{c:?}"))),
            "state": self.state().map_or_else(|_| json!(self.state), |s| json!(format!("{s:?}"))),
            "uptime_us": self.uptime_us, "ticks": self.ticks, "deadline_misses": self.deadline_misses,
            "fallbacks": self.fallbacks, "errors": self.errors, "invalid_messages": self.invalid_messages,
            "feature_age_us": self.feature_age_us, "last_tick_us": self.last_tick_us, "flags": self.flags,
            "injection_gate": self.injection_gate, "last_error": text(&self.last_error),
        })
    }
}

/// One JSON line: the view plus the receive time and the validation verdict.
pub fn line<T: JsonView>(msg: &T, full: bool) -> Value {
    let mut v = msg.json(full);
    v["received_us"] = json!(unix_time_us());
    v["valid"] = match msg.validate() {
        Ok(()) => json!(true),
        Err(e) => json!(e.to_string()),
    };
    v
}

struct EchoLimits {
    count: Option<u64>,
    deadline: Option<Instant>,
}

impl EchoLimits {
    fn done(&self, printed: u64) -> bool {
        self.count.is_some_and(|c| printed >= c) || self.deadline.is_some_and(|d| Instant::now() >= d)
    }
}

fn echo_newest<T: JsonView>(prefix: &str, topic: TopicArg, limits: &EchoLimits, full: bool) -> Result<()> {
    let node = NodeBuilder::new().create::<ipc::Service>().context("creating the iceoryx2 node")?;
    let subscriber = transport::open_subscriber::<_, T>(&node, &topic.topic().service_name(prefix))?;
    let mut out = std::io::stdout().lock();
    let mut printed = 0;
    while !limits.done(printed) {
        while let Some(sample) = subscriber.receive().map_err(|e| anyhow::anyhow!("receiving: {e:?}"))? {
            let msg = *sample.payload();
            drop(sample);
            writeln!(out, "{}", line(&msg, full))?;
            printed += 1;
            if limits.done(printed) {
                break;
            }
        }
        out.flush()?;
        if transport::wait_or_shutdown(&node, POLL) == Wait::Shutdown {
            break;
        }
    }
    Ok(())
}

fn echo_queue(prefix: &str, limits: &EchoLimits) -> Result<()> {
    let node = NodeBuilder::new().create::<ipc::Service>().context("creating the iceoryx2 node")?;
    let mut queue = QueueReceiver::<_, InstructionCommand>::open(&node, &Topic::Instruction.service_name(prefix))?;
    let mut out = std::io::stdout().lock();
    let mut printed = 0;
    while !limits.done(printed) {
        for cmd in queue.drain_vec()? {
            if !limits.done(printed) {
                writeln!(out, "{}", line(&cmd, false))?;
                printed += 1;
            }
        }
        out.flush()?;
        if transport::wait_or_shutdown(&node, POLL) == Wait::Shutdown {
            break;
        }
    }
    let st = queue.stats();
    if st.gaps + st.invalid + st.seq_resets > 0 {
        eprintln!("instruction queue: {} gaps, {} invalid, {} sequence resets", st.gaps, st.invalid, st.seq_resets);
    }
    Ok(())
}

use asyncdriver_protocol::services::Topic;

/// `echo`: prints the messages of `topic` as JSON lines until `count` or `duration`.
pub fn echo(
    prefix: &str,
    topic: TopicArg,
    count: Option<u64>,
    duration: Option<Duration>,
    full: bool,
) -> Result<ExitCode> {
    transport::cleanup_stale_nodes::<ipc::Service>()?;
    let limits = EchoLimits { count, deadline: duration.map(|d| Instant::now() + d) };
    match topic {
        TopicArg::Scene => echo_newest::<SceneFrame>(prefix, topic, &limits, full)?,
        TopicArg::Feature => echo_newest::<InstructionFeature>(prefix, topic, &limits, full)?,
        TopicArg::Trajectory => echo_newest::<PlannedTrajectory>(prefix, topic, &limits, full)?,
        TopicArg::Health => echo_newest::<Health>(prefix, topic, &limits, full)?,
        TopicArg::Instruction => echo_queue(prefix, &limits)?,
    }
    Ok(ExitCode::SUCCESS)
}
