//! The operator's command line: what `asyncdriver-ctl` accepts, checked before anything is
//! published (every number finite and within the protocol's limits, texts that fit).

use asyncdriver_protocol::dims::COMMAND_TEXT_BYTES;
use asyncdriver_protocol::services::{PREFIX_ENV, Topic};
use asyncdriver_protocol::{InstructionCommand, InstructionKind};
use clap::{Parser, Subcommand, ValueEnum};
use std::path::PathBuf;

/// The whole command line of `asyncdriver-ctl`: the global prefix and one subcommand.
#[derive(Debug, Parser)]
#[command(name = "asyncdriver-ctl", version, about = "Operate a running AsyncDriver system")]
pub struct Cli {
    /// Service prefix: topics are `<prefix>/scene`, `<prefix>/instruction`, ...
    #[arg(long, global = true, env = PREFIX_ENV, default_value = asyncdriver_protocol::services::DEFAULT_PREFIX)]
    pub prefix: String,
    /// What to do.
    #[command(subcommand)]
    pub command: Command,
}

/// The subcommands of `asyncdriver-ctl`.
#[derive(Debug, Subcommand)]
pub enum Command {
    /// Send one operator command to the LLM daemon and planner.
    Instruct {
        /// The command to send.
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
        /// The topic to print.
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

/// The operator commands `instruct` sends, one per [`InstructionKind`].
#[derive(Debug, Clone, Subcommand)]
pub enum Kind {
    /// Come to a stop and stay stopped until resumed.
    Stop,
    /// Drive on after a stop.
    Resume,
    /// Turn left at the next junction (or `--in` metres ahead).
    TurnLeft {
        /// Distance ahead (m).
        #[arg(long = "in", value_name = "METRES", value_parser = distance_metres)]
        distance: Option<f32>,
    },
    /// Turn right at the next junction (or `--in` metres ahead).
    TurnRight {
        /// Distance ahead (m).
        #[arg(long = "in", value_name = "METRES", value_parser = distance_metres)]
        distance: Option<f32>,
    },
    /// Go straight through the next junction.
    Straight,
    /// Change to the lane on the left (now, or `--in` metres ahead).
    LaneChangeLeft {
        /// Distance ahead (m).
        #[arg(long = "in", value_name = "METRES", value_parser = distance_metres)]
        distance: Option<f32>,
    },
    /// Change to the lane on the right (now, or `--in` metres ahead).
    LaneChangeRight {
        /// Distance ahead (m).
        #[arg(long = "in", value_name = "METRES", value_parser = distance_metres)]
        distance: Option<f32>,
    },
    /// Withdraw every earlier command and follow the route again.
    Clear,
    /// Free text for the LLM.
    Say {
        /// The text: not empty and no longer than the protocol's command text capacity (bytes).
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
    pub fn command(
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

    /// The protocol kind, the distance ahead (m) and the free text of the command; a
    /// `set-speed`'s target speed is not among them (see [`Kind::command`]).
    pub fn parts(&self) -> (InstructionKind, Option<f32>, Option<&str>) {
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

/// A topic as the command line names it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum TopicArg {
    /// Scene frames: simulator (or vehicle) → planner and LLM daemon.
    Scene,
    /// Instruction features: LLM daemon → planner.
    Feature,
    /// Planned trajectories: planner → simulator.
    Trajectory,
    /// Operator commands: operator console → LLM daemon (and planner).
    Instruction,
    /// Health reports: every process → monitor.
    Health,
}

impl TopicArg {
    /// The protocol topic.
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
