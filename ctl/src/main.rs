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
pub use asyncdriver_ctl::cli::TopicArg;
use asyncdriver_ctl::cli::{Cli, Command, Kind};
use asyncdriver_protocol::InstructionCommand;
use asyncdriver_protocol::services::Topic;
use asyncdriver_protocol::transport::{self, AckOutcome, QUEUE_SEND_TIMEOUT, QueuePublisher};
use clap::Parser;
use iceoryx2::prelude::{Config, NodeBuilder, SemanticString, ipc};
use std::io::{Read, Seek, Write};
use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Duration;

/// Exit status when a command was published but not every receiver acknowledged it.
const EXIT_NOT_ACKNOWLEDGED: u8 = 3;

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
    asyncdriver_logging::init("warn", asyncdriver_logging::LogFormat::Text);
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
