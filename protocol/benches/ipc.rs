//! One-way publish→receive latency of an `InstructionFeature`: iceoryx2 (newest-value service,
//! busy-polling subscriber) against a Unix-domain stream socket carrying the same message as a
//! bincode record (the baseline), all measured in this run, publisher and subscriber on two
//! threads with their own nodes/ends.
//!
//! The socket runs with two waiting strategies: a non-blocking reader that polls in a spin loop,
//! as the iceoryx2 subscriber does (the like-for-like row, which the target is judged on), and
//! the plain blocking read, where every message costs a scheduler wake-up.
//!
//! Run: `cargo bench -p asyncdriver-protocol --bench ipc` (knobs: `IPC_BENCH_MESSAGES`,
//! `IPC_BENCH_GAP_US`). Latency = receive `Instant` − send `Instant` on a shared clock origin.

use asyncdriver_protocol::record::{decode_record, encode_record};
use asyncdriver_protocol::services::Topic;
use asyncdriver_protocol::transport::{self, receive_latest};
use asyncdriver_protocol::{INSTRUCTION_FEATURE_BYTES, InstructionFeature};
use iceoryx2::prelude::{NodeBuilder, ipc};
use std::io::{Read, Write};
use std::os::unix::net::UnixStream;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

fn knob(name: &str, default: u64) -> u64 {
    std::env::var(name).ok().and_then(|v| v.parse().ok()).unwrap_or(default)
}

fn feature(seq: u64, origin: Instant) -> InstructionFeature {
    let mut f = InstructionFeature::zeroed();
    f.seq = seq;
    // The send instant travels in the message (ns since the shared origin).
    f.timestamp_us = origin.elapsed().as_nanos() as u64;
    f.llm_start_us = 0;
    f.llm_end_us = 0;
    for (i, v) in f.feature.iter_mut().enumerate() {
        *v = (i as f32 * 0.001) + seq as f32 * 1e-6;
    }
    f
}

fn spin_until(t: Instant) {
    while Instant::now() < t {
        std::hint::spin_loop();
    }
}

/// Returns one-way latencies (ns) of the messages received.
fn iceoryx2_run(n: u64, gap: Duration) -> (Vec<u64>, u64) {
    let name = Topic::Feature.service_name(&format!("asyncdriver-bench-{}", std::process::id()));
    let origin = Instant::now();
    let ready = Arc::new(AtomicBool::new(false));
    let done = Arc::new(AtomicBool::new(false));
    let rx_name = name.clone();
    let (r, d) = (ready.clone(), done.clone());
    let receiver = std::thread::spawn(move || {
        let node = NodeBuilder::new().create::<ipc::Service>().expect("node");
        let sub = transport::open_subscriber::<_, InstructionFeature>(&node, &rx_name).expect("subscriber");
        r.store(true, Ordering::Release);
        let mut lat = Vec::with_capacity(n as usize);
        let mut checksum = 0.0f32;
        while !d.load(Ordering::Acquire) || lat.len() < n as usize {
            if let Some(f) = receive_latest(&sub).expect("receive") {
                let now = origin.elapsed().as_nanos() as u64;
                checksum += f.feature[255];
                lat.push(now.saturating_sub(f.timestamp_us));
            } else if d.load(Ordering::Acquire) {
                break;
            }
        }
        std::hint::black_box(checksum);
        lat
    });
    let node = NodeBuilder::new().create::<ipc::Service>().expect("node");
    let publisher = transport::open_publisher::<_, InstructionFeature>(&node, &name).expect("publisher");
    while !ready.load(Ordering::Acquire) {
        std::thread::yield_now();
    }
    std::thread::sleep(Duration::from_millis(20));
    let mut next = Instant::now();
    for seq in 1..=n {
        next += gap;
        spin_until(next);
        transport::publish(&publisher, &feature(seq, origin)).expect("publish");
    }
    std::thread::sleep(Duration::from_millis(20));
    done.store(true, Ordering::Release);
    let lat = receiver.join().expect("receiver thread");
    let dropped = n - lat.len() as u64;
    (lat, dropped)
}

/// How the socket reader waits for the next message.
#[derive(Clone, Copy)]
enum SocketWait {
    /// `read` blocks until bytes arrive.
    Blocking,
    /// Non-blocking `read` retried in a spin loop while it would block.
    BusyPoll,
}

/// `read_exact` on a non-blocking socket: spins while the read would block. An error or the end
/// of the stream before `buf` is full is an error.
fn read_exact_polling(rx: &mut UnixStream, mut buf: &mut [u8]) -> std::io::Result<()> {
    while !buf.is_empty() {
        match rx.read(buf) {
            Ok(0) => return Err(std::io::ErrorKind::UnexpectedEof.into()),
            Ok(k) => buf = &mut buf[k..],
            Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => std::hint::spin_loop(),
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
            Err(e) => return Err(e),
        }
    }
    Ok(())
}

fn uds_blocking(n: u64, gap: Duration) -> (Vec<u64>, u64) {
    uds_run(n, gap, SocketWait::Blocking)
}

fn uds_busy_poll(n: u64, gap: Duration) -> (Vec<u64>, u64) {
    uds_run(n, gap, SocketWait::BusyPoll)
}

fn uds_run(n: u64, gap: Duration, wait: SocketWait) -> (Vec<u64>, u64) {
    let (mut tx, mut rx) = UnixStream::pair().expect("socket pair");
    if let SocketWait::BusyPoll = wait {
        rx.set_nonblocking(true).expect("non-blocking socket");
    }
    let origin = Instant::now();
    let receiver = std::thread::spawn(move || {
        let record_len = encode_record(&InstructionFeature::zeroed()).expect("encode").len();
        let mut buf = vec![0u8; record_len];
        let mut lat = Vec::with_capacity(n as usize);
        let mut len = [0u8; 4];
        let mut checksum = 0.0f32;
        let read = |rx: &mut UnixStream, buf: &mut [u8]| match wait {
            SocketWait::Blocking => rx.read_exact(buf),
            SocketWait::BusyPoll => read_exact_polling(rx, buf),
        };
        for _ in 0..n {
            if read(&mut rx, &mut len).is_err() {
                break;
            }
            let l = u32::from_le_bytes(len) as usize;
            buf.resize(l, 0);
            read(&mut rx, &mut buf).expect("read");
            let f: InstructionFeature = decode_record(&buf).expect("decode");
            let now = origin.elapsed().as_nanos() as u64;
            checksum += f.feature[255];
            lat.push(now.saturating_sub(f.timestamp_us));
        }
        std::hint::black_box(checksum);
        lat
    });
    let mut next = Instant::now();
    let mut frame = Vec::with_capacity(INSTRUCTION_FEATURE_BYTES + 16);
    for seq in 1..=n {
        next += gap;
        spin_until(next);
        let bytes = encode_record(&feature(seq, origin)).expect("encode");
        frame.clear();
        frame.extend_from_slice(&(bytes.len() as u32).to_le_bytes());
        frame.extend_from_slice(&bytes);
        tx.write_all(&frame).expect("write");
    }
    drop(tx);
    let lat = receiver.join().expect("receiver thread");
    let dropped = n - lat.len() as u64;
    (lat, dropped)
}

/// One transport's measurement: latencies (ns) of the received messages, and the dropped count.
type Run = fn(u64, Duration) -> (Vec<u64>, u64);

fn q(sorted: &[u64], p: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let rank = ((p * sorted.len() as f64).ceil() as usize).clamp(1, sorted.len());
    sorted[rank - 1] as f64 / 1e3
}

fn cpu() -> (String, usize) {
    let host = asyncdriver_hostinfo::Host::detect();
    (host.describe(), host.logical_cores)
}

fn main() {
    // `cargo bench` passes `--bench`; nothing else is accepted.
    let n = knob("IPC_BENCH_MESSAGES", 10_000);
    let gap = Duration::from_micros(knob("IPC_BENCH_GAP_US", 200));
    let (model, cores) = cpu();
    println!(
        "hardware: {model}, {cores} cores visible; profile: {}",
        if cfg!(debug_assertions) { "debug" } else { "release" }
    );
    println!(
        "knobs: {n} messages of {INSTRUCTION_FEATURE_BYTES} B each, one every {} µs (spin-timed), publisher and \
         subscriber on two threads; iceoryx2 newest-value service (history 1, buffer 1, safe overflow) with a \
         busy-polling subscriber; baseline: Unix stream socket pair, u32 length prefix + bincode record \
         (fixed-int), read non-blocking in a spin loop (like for like) and with blocking reads",
        gap.as_micros()
    );
    let _ = transport::cleanup_stale_nodes::<ipc::Service>();
    let mut rows = Vec::new();
    let runs: [(&str, Run); 3] = [
        ("iceoryx2 (busy poll)", iceoryx2_run),
        ("UDS + bincode (busy poll)", uds_busy_poll),
        ("UDS + bincode (blocking read)", uds_blocking),
    ];
    for (label, run) in runs {
        let (mut lat, dropped) = run(n, gap);
        lat.sort_unstable();
        rows.push((
            label,
            q(&lat, 0.5),
            q(&lat, 0.99),
            lat.last().map_or(f64::NAN, |&m| m as f64 / 1e3),
            lat.len(),
            dropped,
        ));
    }
    println!("\n| transport | p50 (µs) | p99 (µs) | max (µs) | received | dropped |\n|---|---|---|---|---|---|");
    for (label, p50, p99, max, got, dropped) in &rows {
        println!("| {label} | {p50:.2} | {p99:.2} | {max:.1} | {got} | {dropped} |");
    }
    let (iox, uds, blocking) = (&rows[0], &rows[1], &rows[2]);
    println!(
        "\ntargets: iceoryx2 p99 ≤ 10 µs: {} ({:.2} µs); ≥ 2× faster than the socket with the same waiting \
         (busy poll) at p50: {} ({:.1}×), at p99: {:.1}×; against the blocking socket: {:.1}× at p50, {:.1}× at p99",
        if iox.2 <= 10.0 { "met" } else { "NOT met" },
        iox.2,
        if uds.1 / iox.1 >= 2.0 { "met" } else { "NOT met" },
        uds.1 / iox.1,
        uds.2 / iox.2,
        blocking.1 / iox.1,
        blocking.2 / iox.2
    );
}
