//! `record`: every topic of a running system into one MCAP file (open it in Foxglove).
//!
//! Layout: one channel per topic, named `/<topic>` (`/scene`, `/feature`, `/trajectory`,
//! `/instruction`, `/health`), message encoding `json`, schema encoding `jsonschema` with the
//! schema name `asyncdriver.<Message>`. Each message is the JSON view that `echo` prints (big
//! arrays summarised unless `--full`), with `received_us` and `valid`. `log_time` is the
//! receive time, `publish_time` the message's own `timestamp_us` (both ns since the UNIX
//! epoch). Newest-value topics are sampled as `echo` reads them (every new sample while the
//! recorder keeps up); the instruction queue is read losslessly, as a receiver that acknowledges.

use crate::unix_time_us;
use crate::view::{JsonView, POLL, line};
use anyhow::{Context, Result};
use asyncdriver_protocol::services::Topic;
use asyncdriver_protocol::transport::{self, MessageSubscriber, QueueReceiver, Wait};
use asyncdriver_protocol::{Health, InstructionCommand, InstructionFeature, PlannedTrajectory, SceneFrame};
use iceoryx2::prelude::{NodeBuilder, ipc};
use mcap::records::MessageHeader;
use std::collections::BTreeMap;
use std::fs::File;
use std::io::BufWriter;
use std::path::Path;
use std::process::ExitCode;
use std::time::{Duration, Instant};

const NS_PER_US: u64 = 1000;
/// Minimal JSON schema: Foxglove shows the fields from the messages themselves.
const OBJECT_SCHEMA: &[u8] = br#"{"type":"object"}"#;

type McapWriter = mcap::Writer<BufWriter<File>>;

/// One recorded channel.
struct Channel {
    id: u16,
    sequence: u32,
    written: u64,
}

impl Channel {
    fn open(writer: &mut McapWriter, topic: Topic, type_name: &str) -> Result<Self> {
        let schema = writer.add_schema(&format!("asyncdriver.{type_name}"), "jsonschema", OBJECT_SCHEMA)?;
        let id = writer.add_channel(schema, &format!("/{}", topic.suffix()), "json", &BTreeMap::new())?;
        Ok(Self { id, sequence: 0, written: 0 })
    }

    fn write<T: JsonView>(&mut self, writer: &mut McapWriter, msg: &T, full: bool) -> Result<()> {
        let received = unix_time_us();
        let data = serde_json::to_vec(&line(msg, full))?;
        let header = MessageHeader {
            channel_id: self.id,
            sequence: self.sequence,
            log_time: received * NS_PER_US,
            publish_time: msg.timestamp_us() * NS_PER_US,
        };
        writer.write_to_known_channel(&header, &data)?;
        self.sequence = self.sequence.wrapping_add(1);
        self.written += 1;
        Ok(())
    }
}

fn drain<T: JsonView>(
    sub: &MessageSubscriber<ipc::Service, T>,
    ch: &mut Channel,
    w: &mut McapWriter,
    full: bool,
) -> Result<()> {
    while let Some(sample) = sub.receive().map_err(|e| anyhow::anyhow!("receiving: {e:?}"))? {
        let msg = *sample.payload();
        drop(sample);
        ch.write(w, &msg, full)?;
    }
    Ok(())
}

/// Records until `duration` passes or SIGINT/SIGTERM; prints the messages written per channel.
pub fn run(prefix: &str, out: &Path, duration: Option<Duration>, full: bool) -> Result<ExitCode> {
    transport::cleanup_stale_nodes::<ipc::Service>()?;
    let node = NodeBuilder::new().create::<ipc::Service>().context("creating the iceoryx2 node")?;
    let name = |t: Topic| t.service_name(prefix);
    let scenes = transport::open_subscriber::<_, SceneFrame>(&node, &name(Topic::Scene))?;
    let features = transport::open_subscriber::<_, InstructionFeature>(&node, &name(Topic::Feature))?;
    let plans = transport::open_subscriber::<_, PlannedTrajectory>(&node, &name(Topic::Trajectory))?;
    let health = transport::open_subscriber::<_, Health>(&node, &name(Topic::Health))?;
    let mut commands = QueueReceiver::<_, InstructionCommand>::open(&node, &name(Topic::Instruction))?;

    let file = File::create(out).with_context(|| format!("creating {}", out.display()))?;
    let mut w = mcap::WriteOptions::new()
        .compression(None)
        .profile("asyncdriver")
        .create(BufWriter::new(file))
        .with_context(|| format!("starting {}", out.display()))?;
    let mut ch_scene = Channel::open(&mut w, Topic::Scene, "SceneFrame")?;
    let mut ch_feature = Channel::open(&mut w, Topic::Feature, "InstructionFeature")?;
    let mut ch_plan = Channel::open(&mut w, Topic::Trajectory, "PlannedTrajectory")?;
    let mut ch_command = Channel::open(&mut w, Topic::Instruction, "InstructionCommand")?;
    let mut ch_health = Channel::open(&mut w, Topic::Health, "Health")?;

    let deadline = duration.map(|d| Instant::now() + d);
    eprintln!("recording {prefix}/* into {} ...", out.display());
    loop {
        let _span = tracing::debug_span!("record_poll").entered();
        drain(&scenes, &mut ch_scene, &mut w, full)?;
        drain(&features, &mut ch_feature, &mut w, full)?;
        drain(&plans, &mut ch_plan, &mut w, full)?;
        drain(&health, &mut ch_health, &mut w, full)?;
        for cmd in commands.drain_vec()? {
            ch_command.write(&mut w, &cmd, full)?;
        }
        if deadline.is_some_and(|d| Instant::now() >= d) || transport::wait_or_shutdown(&node, POLL) == Wait::Shutdown {
            break;
        }
    }
    w.finish().with_context(|| format!("finishing {}", out.display()))?;
    for (topic, ch) in [
        ("scene", &ch_scene),
        ("feature", &ch_feature),
        ("trajectory", &ch_plan),
        ("instruction", &ch_command),
        ("health", &ch_health),
    ] {
        println!("/{topic}: {} messages", ch.written);
    }
    Ok(ExitCode::SUCCESS)
}
