//! Command-line behaviour of `asyncdriver-ctl`: bad input is a usage error that publishes
//! nothing; a good command is published, acknowledged and numbered in order.

use asyncdriver_protocol::InstructionCommand;
use asyncdriver_protocol::services::Topic;
use asyncdriver_protocol::transport::QueueReceiver;
use iceoryx2::prelude::{NodeBuilder, ipc};
use std::process::{Command, Output};
use std::time::{Duration, Instant};

fn prefix(tag: &str) -> String {
    let nanos = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_nanos());
    format!("adctl-{tag}-{}-{nanos}", std::process::id())
}

fn ctl(prefix: &str, args: &[&std::ffi::OsStr]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_asyncdriver-ctl"))
        .env("ASYNCDRIVER_SERVICE_PREFIX", prefix)
        .args(args)
        .output()
        .expect("run asyncdriver-ctl")
}

fn os(args: &[&str]) -> Vec<std::ffi::OsString> {
    args.iter().map(|a| a.into()).collect()
}

/// Runs `args` while a receiver drains the queue; returns the output and what arrived.
fn with_receiver(prefix: &str, args: &[std::ffi::OsString]) -> (Output, Vec<InstructionCommand>) {
    let name = Topic::Instruction.service_name(prefix);
    let (tx, rx) = std::sync::mpsc::channel();
    let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let s = stop.clone();
    let t = std::thread::spawn(move || {
        let node = NodeBuilder::new().create::<ipc::Service>().unwrap();
        let mut q = QueueReceiver::<_, InstructionCommand>::open(&node, &name).unwrap();
        tx.send(()).unwrap();
        let mut got = Vec::new();
        let end = Instant::now() + Duration::from_secs(30);
        while !s.load(std::sync::atomic::Ordering::Acquire) && Instant::now() < end {
            q.drain(|c| got.push(c)).unwrap();
            std::thread::sleep(Duration::from_millis(1));
        }
        q.drain(|c| got.push(c)).unwrap();
        got
    });
    rx.recv().unwrap();
    let refs: Vec<&std::ffi::OsStr> = args.iter().map(|a| a.as_os_str()).collect();
    let out = ctl(prefix, &refs);
    stop.store(true, std::sync::atomic::Ordering::Release);
    (out, t.join().unwrap())
}

#[test]
fn bad_input_is_a_usage_error_and_publishes_nothing() {
    use std::os::unix::ffi::OsStringExt;
    let p = prefix("bad");
    let long = "x".repeat(asyncdriver_protocol::dims::COMMAND_TEXT_BYTES + 1);
    let cases: Vec<Vec<std::ffi::OsString>> = vec![
        os(&["instruct", "fly"]),
        os(&["instruct", "turn-left", "--in", "-5"]),
        os(&["instruct", "turn-left", "--in=-5"]),
        os(&["instruct", "turn-right", "--in", "NaN"]),
        os(&["instruct", "turn-right", "--in", "inf"]),
        os(&["instruct", "stop", "--ttl=-1"]),
        os(&["instruct", "stop", "--ttl", "1e9"]),
        os(&["instruct", "say", &long]),
        os(&["instruct", "say", ""]),
        os(&["instruct", "stop", "--in", "3"]),
        os(&["bogus"]),
        vec!["instruct".into(), "say".into(), std::ffi::OsString::from_vec(vec![b'h', 0xff, b'i'])],
    ];
    for args in cases {
        let (out, got) = with_receiver(&p, &args);
        assert_eq!(out.status.code(), Some(2), "{args:?}: {}", String::from_utf8_lossy(&out.stderr));
        assert!(out.stdout.is_empty(), "{args:?} printed a sequence number");
        assert!(got.is_empty(), "{args:?} published {got:?}");
    }
}

#[test]
fn commands_are_published_acknowledged_and_numbered_in_order() {
    let p = prefix("good");
    let mut seqs = Vec::new();
    for args in [os(&["instruct", "turn-left", "--in", "30", "--ttl", "5"]), os(&["instruct", "say", "mind the bus"])] {
        let (out, got) = with_receiver(&p, &args);
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
        let seq: u64 = String::from_utf8(out.stdout).unwrap().trim().parse().unwrap();
        assert_eq!(got.len(), 1);
        assert_eq!(got[0].seq, seq);
        seqs.push((seq, got[0]));
    }
    assert_eq!(seqs[1].0, seqs[0].0 + 1);
    assert_eq!(seqs[0].1.distance(), Some(30.0));
    assert_eq!(seqs[0].1.ttl_s, 5.0);
    assert_eq!(seqs[1].1.text().unwrap(), "mind the bus");
    // Nobody listening: published, but not acknowledged within the wait.
    let out = ctl(&prefix("alone"), &["instruct".as_ref(), "stop".as_ref(), "--wait".as_ref(), "0.05".as_ref()]);
    assert_eq!(out.status.code(), Some(3));
}
