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
        os(&["instruct", "set-speed"]),
        os(&["instruct", "set-speed", "-1"]),
        os(&["instruct", "set-speed", "NaN"]),
        os(&["instruct", "set-speed", "99"]),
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
    for args in [
        os(&["instruct", "turn-left", "--in", "30", "--ttl", "5"]),
        os(&["instruct", "say", "mind the bus"]),
        os(&["instruct", "set-speed", "5"]),
    ] {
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
    assert_eq!(seqs[2].1.target_speed(), Some(5.0));
    assert_eq!(seqs[2].1.phrase().unwrap(), "drive at 5.0 meters per second");
    // Nobody listening: published, but not acknowledged within the wait.
    let out = ctl(&prefix("alone"), &["instruct".as_ref(), "stop".as_ref(), "--wait".as_ref(), "0.05".as_ref()]);
    assert_eq!(out.status.code(), Some(3));
}

#[test]
fn record_writes_every_topic_into_an_mcap_file() {
    use asyncdriver_protocol::transport::{self, AckOutcome, QUEUE_SEND_TIMEOUT, QueuePublisher};
    use asyncdriver_protocol::{InstructionKind, SceneFrame};
    let p = prefix("record");
    let dir = std::env::temp_dir().join(&p);
    std::fs::create_dir_all(&dir).unwrap();
    let file = dir.join("run.mcap");
    let recorder = Command::new(env!("CARGO_BIN_EXE_asyncdriver-ctl"))
        .env("ASYNCDRIVER_SERVICE_PREFIX", &p)
        .args(["record", "--duration", "60", "--out"])
        .arg(&file)
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let node = NodeBuilder::new().create::<ipc::Service>().unwrap();
    let queue =
        QueuePublisher::<_, InstructionCommand>::open(&node, &Topic::Instruction.service_name(&p), QUEUE_SEND_TIMEOUT)
            .unwrap();
    let scenes = transport::open_publisher::<_, SceneFrame>(&node, &Topic::Scene.service_name(&p)).unwrap();
    // The recorder is up once it acknowledges a command (it reads the queue losslessly).
    let stop = InstructionCommand::new(1, 1, InstructionKind::Stop, None, 0.0, None).unwrap();
    queue.send(&stop).unwrap();
    let acked = queue.wait_for_acks(&node, 1, Duration::from_secs(30), Duration::from_millis(2)).unwrap();
    assert!(matches!(acked, AckOutcome::Acknowledged(1)), "{acked:?}");
    let mut frame = SceneFrame::boxed_zeroed();
    for seq in 1..=5 {
        frame.seq = seq;
        transport::publish(&scenes, &frame).unwrap();
        std::thread::sleep(Duration::from_millis(50));
    }
    assert!(Command::new("kill").arg("-TERM").arg(recorder.id().to_string()).status().unwrap().success());
    let out = recorder.wait_with_output().unwrap();
    assert!(out.status.success());
    let summary = String::from_utf8_lossy(&out.stdout).into_owned();
    let bytes = std::fs::read(&file).unwrap();
    let mut per_topic: std::collections::BTreeMap<String, Vec<serde_json::Value>> = Default::default();
    for m in mcap::MessageStream::new(&bytes).unwrap() {
        let m = m.unwrap();
        assert_eq!(m.channel.message_encoding, "json");
        assert_eq!(m.channel.schema.as_ref().unwrap().encoding, "jsonschema");
        per_topic.entry(m.channel.topic.clone()).or_default().push(serde_json::from_slice(&m.data).unwrap());
    }
    assert_eq!(per_topic["/instruction"].len(), 1, "{summary}");
    assert_eq!(per_topic["/instruction"][0]["kind"], "stop");
    // Newest-value sampling: at least the last scene, never more than were sent.
    let scenes_seen = per_topic["/scene"].len();
    assert!((1..=5).contains(&scenes_seen), "{summary}");
    assert_eq!(per_topic["/scene"].last().unwrap()["seq"], 5);
    assert!(summary.contains(&format!("/scene: {scenes_seen} messages")), "{summary}");
    // `inspect` reads it back as a viewer would.
    let info = ctl(&p, &["inspect".as_ref(), file.as_os_str()]);
    assert!(info.status.success(), "{info:?}");
    let text = String::from_utf8_lossy(&info.stdout);
    assert!(text.contains("asyncdriver.SceneFrame (jsonschema)"), "{text}");
    assert!(text.contains("instruction commands in order: 1:stop"), "{text}");
    assert!(text.lines().any(|l| l.starts_with("/scene ") && l.contains(&format!(" {scenes_seen} "))), "{text}");
    // Not an MCAP file: a clear error, no panic.
    let junk = dir.join("junk.mcap");
    std::fs::write(&junk, b"not an mcap file at all").unwrap();
    let bad = ctl(&p, &["inspect".as_ref(), junk.as_os_str()]);
    assert_eq!(bad.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&bad.stderr).contains("junk.mcap"), "{bad:?}");
    std::fs::remove_dir_all(&dir).ok();
}
