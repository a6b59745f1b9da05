//! Operator commands on both ends: the words an operator types into `asyncdriver-ctl`, and the
//! command structs the LLM daemon takes off the instruction topic.

use std::ffi::OsStr;
use std::os::unix::ffi::OsStrExt;
use std::sync::OnceLock;

use asyncdriver_ctl::cli::{Cli, Command};
use asyncdriver_llm::instructions::{Applied, InstructionState};
use asyncdriver_protocol::dims::FEATURE_INSTRUCTION_TEXT_BYTES;
use asyncdriver_protocol::record::{decode_record, encode_record, record_config};
use asyncdriver_protocol::{INSTRUCTION_COMMAND_BYTES, InstructionCommand, InstructionKind, SceneFrame};
use clap::Parser;

use super::{frames, seed_scenario};
use crate::run::{Scratch, SeedSource, Target, Verdict};

/// The ctl's command line, then what the daemon makes of what it accepts.
pub const CTL_ARGS: Target = Target {
    name: "ctl-args",
    about: "asyncdriver-ctl's command line (NUL-separated words); an accepted `instruct` must decode and apply in the LLM daemon",
    seeds: ctl_seeds,
    run: ctl_run,
};

/// The daemon's instruction state fed raw command structs.
pub const DAEMON_COMMANDS: Target = Target {
    name: "daemon-commands",
    about: "sequences of raw instruction-command structs (any bit pattern, as shared memory holds them) applied, expired and checked against scenes by the LLM daemon",
    seeds: daemon_seeds,
    run: daemon_run,
};

/// A fixed wall clock, so runs reproduce.
const NOW_US: u64 = 1_766_000_000_000_000;

fn ctl_seeds(_: &SeedSource) -> Result<Vec<Vec<u8>>, String> {
    let lines: [&[&str]; 9] = [
        &["instruct", "stop"],
        &["instruct", "resume"],
        &["instruct", "turn-left", "--in", "12.5"],
        &["instruct", "lane-change-right", "--ttl", "8"],
        &["instruct", "set-speed", "5", "--ttl", "3", "--wait", "0.5"],
        &["instruct", "say", "please pull over at the next stop"],
        &["--prefix", "car7", "instruct", "straight", "--check", "0"],
        &["echo", "scene", "--count", "3"],
        &["monitor", "--duration", "2.5"],
    ];
    Ok(lines.iter().map(|words| words.join("\0").into_bytes()).collect())
}

fn ctl_run(_: &Scratch, data: &[u8]) -> Verdict {
    let args = std::iter::once(OsStr::new("asyncdriver-ctl")).chain(data.split(|&b| b == 0).map(OsStr::from_bytes));
    let cli = match Cli::try_parse_from(args) {
        Ok(cli) => cli,
        Err(e) => return Verdict::Rejected(format!("{:?}", e.kind())),
    };
    let Command::Instruct { kind, ttl, .. } = cli.command else {
        return Verdict::Accepted;
    };
    let cmd = match kind.command(1, NOW_US, ttl) {
        Ok(cmd) => cmd,
        Err(e) => return Verdict::Rejected(e.to_string()),
    };
    // What the ctl lets through, the wire and the daemon must take: anything else would be a
    // command the operator saw published and the car never heard.
    let bytes = encode_record(&cmd).expect("a checked command encodes");
    let back: InstructionCommand = decode_record(&bytes)
        .unwrap_or_else(|e| panic!("ctl accepted {kind:?} (ttl {ttl}) but its record does not decode: {e}"));
    let mut state = InstructionState::new();
    let applied = state.apply(&back, NOW_US);
    assert!(
        matches!(applied, Applied::Changed | Applied::Unchanged),
        "ctl accepted {kind:?} (ttl {ttl}) but the daemon found it {applied:?}"
    );
    check_text(&mut state);
    Verdict::Accepted
}

fn check_text(state: &mut InstructionState) {
    let text = state.text_for_feature();
    assert!(
        text.len() <= FEATURE_INSTRUCTION_TEXT_BYTES,
        "the prompt's instruction text is {} bytes, over {FEATURE_INSTRUCTION_TEXT_BYTES}",
        text.len()
    );
}

fn daemon_seeds(_: &SeedSource) -> Result<Vec<Vec<u8>>, String> {
    let new = |seq, kind, distance, ttl, text| {
        InstructionCommand::new(seq, NOW_US - 1_000, kind, distance, ttl, text).map_err(|e| e.to_string())
    };
    let sequences = [
        vec![new(1, InstructionKind::Stop, None, 0.0, None)?, new(2, InstructionKind::Resume, None, 0.0, None)?],
        vec![
            new(1, InstructionKind::TurnLeft, Some(40.0), 5.0, None)?,
            new(2, InstructionKind::Clear, None, 0.0, None)?,
        ],
        vec![
            new(5, InstructionKind::Say, None, 0.0, Some("mind the cyclist"))?,
            InstructionCommand::set_speed(6, NOW_US - 1_000, 4.5, 2.0).map_err(|e| e.to_string())?,
        ],
        vec![
            new(1, InstructionKind::LaneChangeLeft, Some(30.0), 0.0, None)?,
            new(2, InstructionKind::GoStraight, None, 1.0, None)?,
            new(3, InstructionKind::LaneChangeRight, None, 0.0, None)?,
        ],
    ];
    sequences
        .iter()
        .map(|cmds| {
            let mut out = Vec::new();
            for c in cmds {
                out.extend(encode_record(c).map_err(|e| e.to_string())?);
            }
            Ok(out)
        })
        .collect()
}

/// Two scenes of the seed scenario to settle manoeuvres against.
fn scenes() -> &'static [Box<SceneFrame>] {
    static SCENES: OnceLock<Vec<Box<SceneFrame>>> = OnceLock::new();
    SCENES.get_or_init(|| {
        seed_scenario().map(|sc| frames(&sc, &[sc.t0_index, sc.t0_index + 60], &[])).unwrap_or_default()
    })
}

fn daemon_run(_: &Scratch, data: &[u8]) -> Verdict {
    let mut state = InstructionState::new();
    let mut last = Verdict::Rejected("no whole command".into());
    for (i, chunk) in data.chunks_exact(INSTRUCTION_COMMAND_BYTES).enumerate() {
        // Shared memory hands the daemon the struct as it lies there: decode without the
        // record's validation, which `apply` must do itself.
        let Ok((cmd, _)) = bincode::decode_from_slice::<InstructionCommand, _>(chunk, record_config()) else {
            return Verdict::Rejected("not a command struct".into());
        };
        let now = NOW_US + i as u64 * 100_000;
        last = match state.apply(&cmd, now) {
            Applied::Changed | Applied::Unchanged => Verdict::Accepted,
            other => Verdict::Rejected(format!("{other:?}")),
        };
        state.expire(now + 50_000);
        if let Some(scene) = scenes().get(i % 2) {
            let _ = state.set_scene(scene);
        }
        check_text(&mut state);
    }
    last
}
