//! `inspect`: what an MCAP recording holds, read back as a viewer would (`mcap info` in short):
//! per channel its topic, schema, message count, time span and rate, and the first message's
//! fields; plus the instruction commands in order (seq, kind) so a run's commands can be checked.

use anyhow::{Context, Result, bail};
use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::io::Write as _;
use std::path::Path;

const NS_PER_S: f64 = 1e9;

#[derive(Default)]
struct ChannelSummary {
    schema: String,
    encoding: String,
    count: u64,
    first_ns: Option<u64>,
    last_ns: u64,
    /// Keys of the first message (JSON channels).
    fields: Vec<String>,
    /// Publish→log latency samples (ns).
    latencies: Vec<u64>,
}

/// Prints the summary; an error when the file is not a readable MCAP file.
pub fn run(path: &Path) -> Result<()> {
    let bytes = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
    let mut channels: BTreeMap<String, ChannelSummary> = BTreeMap::new();
    let mut commands: Vec<(u64, String)> = Vec::new();
    let stream = mcap::MessageStream::new(&bytes).with_context(|| format!("{}: not an MCAP file", path.display()))?;
    for message in stream {
        let m = message.with_context(|| format!("{}: damaged MCAP record", path.display()))?;
        let c = channels.entry(m.channel.topic.clone()).or_default();
        if c.count == 0 {
            c.schema = m.channel.schema.as_ref().map_or_else(|| "-".into(), |s| format!("{} ({})", s.name, s.encoding));
            c.encoding = m.channel.message_encoding.clone();
            if c.encoding == "json"
                && let Ok(serde_json::Value::Object(map)) = serde_json::from_slice::<serde_json::Value>(&m.data)
            {
                c.fields = map.keys().cloned().collect();
            }
        }
        c.count += 1;
        c.first_ns = Some(c.first_ns.map_or(m.log_time, |f| f.min(m.log_time)));
        c.last_ns = c.last_ns.max(m.log_time);
        c.latencies.push(m.log_time.saturating_sub(m.publish_time));
        if m.channel.topic == "/instruction"
            && let Ok(v) = serde_json::from_slice::<serde_json::Value>(&m.data)
        {
            let seq = v.get("seq").and_then(|s| s.as_u64()).unwrap_or(0);
            let kind = v.get("kind").and_then(|k| k.as_str()).unwrap_or("?").to_string();
            commands.push((seq, kind));
        }
    }
    if channels.is_empty() {
        bail!("{}: no messages", path.display());
    }
    let mut out = String::new();
    // Writing into a String cannot fail.
    let _ = writeln!(
        out,
        "{}: {} channels, {} messages",
        path.display(),
        channels.len(),
        channels.values().map(|c| c.count).sum::<u64>()
    );
    let _ = writeln!(
        out,
        "{:<14} {:<46} {:>8} {:>9} {:>8} {:>14}",
        "topic", "schema", "messages", "span s", "rate Hz", "latency p50 ms"
    );
    for (topic, c) in &mut channels {
        let span = (c.last_ns - c.first_ns.unwrap_or(c.last_ns)) as f64 / NS_PER_S;
        let rate = if span > 0.0 { (c.count.saturating_sub(1)) as f64 / span } else { 0.0 };
        c.latencies.sort_unstable();
        let p50 = c.latencies.get(c.latencies.len() / 2).copied().unwrap_or(0) as f64 / 1e6;
        let _ = writeln!(out, "{topic:<14} {:<46} {:>8} {span:>9.1} {rate:>8.1} {p50:>14.2}", c.schema, c.count);
    }
    for (topic, c) in &channels {
        let _ = writeln!(out, "{topic} fields: {}", c.fields.join(", "));
    }
    if !commands.is_empty() {
        let list: Vec<String> = commands.iter().map(|(seq, kind)| format!("{seq}:{kind}")).collect();
        let _ = writeln!(out, "instruction commands in order: {}", list.join(" "));
    }
    // A closed pipe (`| head`) ends the output quietly, as other Unix tools do.
    match std::io::stdout().lock().write_all(out.as_bytes()) {
        Err(e) if e.kind() != std::io::ErrorKind::BrokenPipe => Err(e.into()),
        _ => Ok(()),
    }
}
