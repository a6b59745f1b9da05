//! `asyncdriver-ctl`: the operator's tool.
//!
//! - `instruct KIND [--in M] [--ttl S]` publishes one [`InstructionCommand`] on the ordered
//!   queue, prints its sequence number and stays until every receiver has acknowledged it
//!   (`--wait`): a sample lives in its publisher's shared memory, so leaving earlier could lose it.
//!   Then it reads the daemons' health for up to `--check` seconds and warns when nothing it
//!   sees running will turn the command into plans ([`receivers`]).
//! - `echo TOPIC [--count N] [--full]` prints messages as JSON lines.
//! - `monitor [--duration S]` prints per-topic rate, publish→receive latency and age every second.
//! - `record --out F.mcap [--duration S] [--full]` writes every topic into an MCAP file.
//!
//! Sequence numbers come from a counter file, `<iceoryx2 root>/asyncdriver-ctl/<prefix>.seq`,
//! read and advanced under an exclusive file lock. So they increase by exactly one across
//! invocations (the receiver's gap count stays meaningful) and two operators typing at once get
//! distinct numbers. If the file is lost (e.g. /tmp cleaned), numbering restarts at 1 and the
//! receiver counts a sequence reset but still takes the command.

mod inspect;
mod monitor;
mod receivers;
mod record;
mod view;

use anyhow::{Context, Result, bail};
use asyncdriver_protocol::dims::COMMAND_TEXT_BYTES;
use asyncdriver_protocol::services::{PREFIX_ENV, Topic};
use asyncdriver_protocol::transport::{self, AckOutcome, QUEUE_SEND_TIMEOUT, QueuePublisher};
use asyncdriver_protocol::{InstructionCommand, InstructionKind};
use clap::{Parser, Subcommand, ValueEnum};
use iceoryx2::prelude::{Config, NodeBuilder, SemanticString, ipc};
use std::io::{Read, Seek, Write};
use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Duration;

/// Exit status when a command was published but not every receiver acknowledged it.
const EXIT_NOT_ACKNOWLEDGED: u8 = 3;

#[derive(Debug, Parser)]
#[command(name = "asyncdriver-ctl", version, about = "Operate a running AsyncDriver system")]
struct Cli {
    /// Service prefix: topics are `<prefix>/scene`, `<prefix>/instruction`, ...
    #[arg(long, global = true, env = PREFIX_ENV, default_value = asyncdriver_protocol::services::DEFAULT_PREFIX)]
    prefix: String,
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Send one operator command to the LLM daemon and planner.
    Instruct {
        #[command(subcommand)]
        kind: Kind,
        /// How long the command holds (s); 0 = until replaced, cleared or resumed.
        #[arg(long, global = true, default_value_t = 0.0, value_parser = ttl_seconds)]
        ttl: f32,
        /// How long to wait for every receiver to acknowledge (s).
        #[arg(long, global = true, default_value_t = 2.0, value_parser = non_negative_seconds)]
        wait: f64,
        /// How long to read the daemons' health afterwards, to warn when nothing running turns
        /// the command into plans (s; 0 skips the check).
        #[arg(long, global = true, default_value_t = 1.5, value_parser = non_negative_seconds)]
        check: f64,
    },
    /// Print the messages of one topic as JSON lines.
    Echo {
        topic: TopicArg,
        /// Stop after this many messages.
        #[arg(long)]
        count: Option<u64>,
        /// Stop after this long (s).
        #[arg(long, value_parser = non_negative_seconds)]
        duration: Option<f64>,
        /// Include the big arrays instead of summaries.
        #[arg(long)]
        full: bool,
    },
    /// Record every topic into an MCAP file (JSON messages, one channel per topic; Foxglove opens it).
    Record {
        /// Output file (.mcap).
        #[arg(long)]
        out: PathBuf,
        /// Stop after this long (s); runs until SIGINT/SIGTERM otherwise.
        #[arg(long, value_parser = non_negative_seconds)]
        duration: Option<f64>,
        /// Include the big arrays instead of summaries.
        #[arg(long)]
        full: bool,
    },
    /// Summarise an MCAP recording: channels, schemas, message counts, rates, fields, and the
    /// instruction commands in order.
    Inspect {
        /// The .mcap file.
        file: PathBuf,
    },
    /// Show per-topic rate, publish→receive latency and message age, refreshed every second.
    Monitor {
        /// Stop after this long (s) and print a summary; runs until SIGINT/SIGTERM otherwise.
        #[arg(long, value_parser = non_negative_seconds)]
        duration: Option<f64>,
    },
}

#[derive(Debug, Clone, Subcommand)]
enum Kind {
    Stop,
    Resume,
    TurnLeft {
        /// Distance ahead (m).
        #[arg(long = "in", value_name = "METRES", value_parser = distance_metres)]
        distance: Option<f32>,
    },
    TurnRight {
        #[arg(long = "in", value_name = "METRES", value_parser = distance_metres)]
        distance: Option<f32>,
    },
    Straight,
    LaneChangeLeft {
        #[arg(long = "in", value_name = "METRES", value_parser = distance_metres)]
        distance: Option<f32>,
    },
    LaneChangeRight {
        #[arg(long = "in", value_name = "METRES", value_parser = distance_metres)]
        distance: Option<f32>,
    },
    Clear,
    /// Free text for the LLM.
    Say {
        #[arg(value_parser = command_text)]
        text: String,
    },
    /// Drive at a target speed, e.g. `set-speed 5` ("slow down to 5 m/s"); the limit still holds.
    SetSpeed {
        /// Target speed (m/s).
        #[arg(value_name = "M_PER_S", value_parser = target_speed)]
        speed: f32,
    },
}

impl Kind {
    /// The checked command with sequence number `seq`.
    fn command(
        &self,
        seq: u64,
        timestamp_us: u64,
        ttl_s: f32,
    ) -> asyncdriver_protocol::error::Result<InstructionCommand> {
        if let Kind::SetSpeed { speed } = self {
            return InstructionCommand::set_speed(seq, timestamp_us, *speed, ttl_s);
        }
        let (kind, distance, text) = self.parts();
        InstructionCommand::new(seq, timestamp_us, kind, distance, ttl_s, text)
    }

    fn parts(&self) -> (InstructionKind, Option<f32>, Option<&str>) {
        match self {
            Kind::Stop => (InstructionKind::Stop, None, None),
            Kind::Resume => (InstructionKind::Resume, None, None),
            Kind::TurnLeft { distance } => (InstructionKind::TurnLeft, *distance, None),
            Kind::TurnRight { distance } => (InstructionKind::TurnRight, *distance, None),
            Kind::Straight => (InstructionKind::GoStraight, None, None),
            Kind::LaneChangeLeft { distance } => (InstructionKind::LaneChangeLeft, *distance, None),
            Kind::LaneChangeRight { distance } => (InstructionKind::LaneChangeRight, *distance, None),
            Kind::Clear => (InstructionKind::Clear, None, None),
            Kind::Say { text } => (InstructionKind::Say, None, Some(text.as_str())),
            Kind::SetSpeed { .. } => (InstructionKind::SetSpeed, None, None),
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum TopicArg {
    Scene,
    Feature,
    Trajectory,
    Instruction,
    Health,
}

impl TopicArg {
    pub fn topic(self) -> Topic {
        match self {
            TopicArg::Scene => Topic::Scene,
            TopicArg::Feature => Topic::Feature,
            TopicArg::Trajectory => Topic::Trajectory,
            TopicArg::Instruction => Topic::Instruction,
            TopicArg::Health => Topic::Health,
        }
    }
}

fn finite(s: &str) -> Result<f64, String> {
    let v: f64 = s.parse().map_err(|e| format!("{s:?} is not a number: {e}"))?;
    if !v.is_finite() {
        return Err(format!("{s:?} is not finite"));
    }
    if v < 0.0 {
        return Err(format!("{s} is negative"));
    }
    Ok(v)
}

fn non_negative_seconds(s: &str) -> Result<f64, String> {
    finite(s)
}

fn ttl_seconds(s: &str) -> Result<f32, String> {
    let v = finite(s)?;
    let max = asyncdriver_protocol::limits::MAX_COMMAND_TTL_S;
    if v > max {
        return Err(format!("{v} s exceeds the longest time-to-live, {max} s"));
    }
    Ok(v as f32)
}

fn distance_metres(s: &str) -> Result<f32, String> {
    let v = finite(s)?;
    let max = asyncdriver_protocol::limits::MAX_COMMAND_DISTANCE_M;
    if v > max {
        return Err(format!("{v} m exceeds the longest command distance, {max} m"));
    }
    Ok(v as f32)
}

fn target_speed(s: &str) -> Result<f32, String> {
    let v = finite(s)?;
    let max = asyncdriver_protocol::limits::MAX_COMMAND_SPEED_MPS;
    if !(0.0..=max).contains(&v) {
        return Err(format!("{v} m/s is not a target speed in [0, {max}] m/s"));
    }
    Ok(v as f32)
}

fn command_text(s: &str) -> Result<String, String> {
    if s.is_empty() {
        return Err("the text is empty".into());
    }
    if s.len() > COMMAND_TEXT_BYTES {
        return Err(format!("the text is {} bytes; at most {COMMAND_TEXT_BYTES} fit", s.len()));
    }
    Ok(s.to_string())
}

pub use asyncdriver_protocol::unix_time_us;

/// The counter file of `prefix` (see the module docs).
fn seq_file(prefix: &str) -> PathBuf {
    let root = String::from_utf8_lossy(Config::global_config().global.root_path().as_bytes()).into_owned();
    let name: String = prefix.chars().map(|c| if c.is_ascii_alphanumeric() || c == '-' { c } else { '_' }).collect();
    PathBuf::from(root).join("asyncdriver-ctl").join(format!("{name}.seq"))
}

/// Advances the counter file under an exclusive lock and returns the new sequence number.
fn next_seq(prefix: &str) -> Result<u64> {
    let path = seq_file(prefix);
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    let mut file = std::fs::OpenOptions::new()
        .read(true)
        .write(true)
        .create(true)
        .truncate(false)
        .open(&path)
        .with_context(|| format!("opening {}", path.display()))?;
    file.lock().with_context(|| format!("locking {}", path.display()))?;
    let mut text = String::new();
    file.read_to_string(&mut text)?;
    let last = match text.trim() {
        "" => 0,
        t => t.parse::<u64>().with_context(|| format!("{} holds {t:?}, not a sequence number", path.display()))?,
    };
    let seq = last + 1;
    file.set_len(0)?;
    file.rewind()?;
    writeln!(file, "{seq}")?;
    file.sync_data()?;
    Ok(seq)
}

fn instruct(prefix: &str, what: &Kind, ttl_s: f32, wait_s: f64, check_s: f64) -> Result<ExitCode> {
    let kind = what.parts().0;
    // Check everything before taking a sequence number or touching the transport.
    what.command(1, unix_time_us(), ttl_s).context("invalid command")?;
    transport::cleanup_stale_nodes::<ipc::Service>()?;
    let node = NodeBuilder::new().create::<ipc::Service>().context("creating the iceoryx2 node")?;
    let name = Topic::Instruction.service_name(prefix);
    let queue = QueuePublisher::<_, InstructionCommand>::open(&node, &name, QUEUE_SEND_TIMEOUT)?;
    let seq = next_seq(prefix)?;
    let cmd = what.command(seq, unix_time_us(), ttl_s)?;
    let delivered = queue.send(&cmd)?;
    println!("{seq}");
    tracing::info!(seq, kind = kind.name(), delivered, "command published");
    let outcome = queue.wait_for_acks(&node, seq, Duration::from_secs_f64(wait_s), Duration::from_millis(2))?;
    if check_s > 0.0 && !matches!(outcome, AckOutcome::Shutdown) {
        match receivers::newest_health(&node, prefix, Duration::from_secs_f64(check_s)) {
            Ok(health) => {
                for w in receivers::warnings(&health) {
                    eprintln!("asyncdriver-ctl: warning: {w}");
                }
            }
            Err(e) => eprintln!("asyncdriver-ctl: warning: could not read the daemons' health: {e:#}"),
        }
    }
    match outcome {
        AckOutcome::Acknowledged(_) => Ok(ExitCode::SUCCESS),
        AckOutcome::TimedOut { acked, receivers } => {
            eprintln!(
                "asyncdriver-ctl: command {seq} acknowledged by {acked} of {receivers} receivers on {name} within \
                 {wait_s} s; it may not have arrived"
            );
            Ok(ExitCode::from(EXIT_NOT_ACKNOWLEDGED))
        }
        AckOutcome::Shutdown => bail!("interrupted before command {seq} was acknowledged"),
    }
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    tracing_subscriber::fmt()
        .with_env_filter(tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "warn".into()))
        .with_writer(std::io::stderr)
        .init();
    let result = match &cli.command {
        Command::Instruct { kind, ttl, wait, check } => instruct(&cli.prefix, kind, *ttl, *wait, *check),
        Command::Echo { topic, count, duration, full } => {
            view::echo(&cli.prefix, *topic, *count, duration.map(Duration::from_secs_f64), *full)
        }
        Command::Monitor { duration } => monitor::run(&cli.prefix, duration.map(Duration::from_secs_f64)),
        Command::Inspect { file } => inspect::run(file).map(|()| ExitCode::SUCCESS),
        Command::Record { out, duration, full } => {
            record::run(&cli.prefix, out, duration.map(Duration::from_secs_f64), *full)
        }
    };
    match result {
        Ok(code) => code,
        Err(e) => {
            eprintln!("asyncdriver-ctl: {e:#}");
            ExitCode::FAILURE
        }
    }
}
