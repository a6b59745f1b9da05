//! `monitor`: per-topic rate, publish→receive latency and message age.
//!
//! Latency is the receive wall time minus the message's `timestamp_us` (its publish time), so it
//! includes this tool's polling delay (≤ [`POLL`] plus scheduling). Newest-value topics keep one
//! sample per subscriber, so a topic published faster than the poll shows a lower rate than sent.

use crate::unix_time_us;
use crate::view::{JsonView, POLL};
use anyhow::{Context, Result};
use asyncdriver_protocol::services::Topic;
use asyncdriver_protocol::transport::{self, MessageSubscriber, QueueReceiver, Wait};
use asyncdriver_protocol::{Health, InstructionCommand, InstructionFeature, PlannedTrajectory, SceneFrame};
use iceoryx2::node::Node;
use iceoryx2::prelude::{NodeBuilder, ipc};
use std::process::ExitCode;
use std::time::{Duration, Instant};

const REFRESH: Duration = Duration::from_secs(1);

/// What one topic saw over a window.
#[derive(Debug, Default, Clone)]
struct Window {
    messages: u64,
    invalid: u64,
    latency_us: Vec<u64>,
}

impl Window {
    fn add(&mut self, other: &Window) {
        self.messages += other.messages;
        self.invalid += other.invalid;
        self.latency_us.extend_from_slice(&other.latency_us);
    }
}

/// The nearest-rank quantile of `v` (sorted in place); `None` when empty.
fn quantile(v: &mut [u64], q: f64) -> Option<u64> {
    if v.is_empty() {
        return None;
    }
    v.sort_unstable();
    let rank = ((q * v.len() as f64).ceil() as usize).clamp(1, v.len());
    Some(v[rank - 1])
}

trait Probe {
    fn name(&self) -> &'static str;
    fn poll(&mut self, window: &mut Window) -> Result<()>;
    /// Publish time and LLM end time of the newest message seen.
    fn newest(&self) -> Option<(u64, Option<u64>)>;
}

struct NewestProbe<T: JsonView> {
    topic: Topic,
    subscriber: MessageSubscriber<ipc::Service, T>,
    newest: Option<(u64, Option<u64>)>,
}

impl<T: JsonView> Probe for NewestProbe<T> {
    fn name(&self) -> &'static str {
        self.topic.suffix()
    }
    fn poll(&mut self, window: &mut Window) -> Result<()> {
        while let Some(sample) = self.subscriber.receive().map_err(|e| anyhow::anyhow!("receiving: {e:?}"))? {
            let now = unix_time_us();
            let msg = sample.payload();
            window.messages += 1;
            if msg.validate().is_err() {
                window.invalid += 1;
            }
            window.latency_us.push(now.saturating_sub(msg.timestamp_us()));
            self.newest = Some((msg.timestamp_us(), msg.llm_end_us()));
        }
        Ok(())
    }
    fn newest(&self) -> Option<(u64, Option<u64>)> {
        self.newest
    }
}

fn newest_probe<T: JsonView>(node: &Node<ipc::Service>, prefix: &str, topic: Topic) -> Result<Box<dyn Probe>> {
    let subscriber = transport::open_subscriber::<_, T>(node, &topic.service_name(prefix))?;
    Ok(Box::new(NewestProbe { topic, subscriber, newest: None }))
}

struct QueueProbe {
    queue: QueueReceiver<ipc::Service, InstructionCommand>,
    newest: Option<u64>,
}

impl Probe for QueueProbe {
    fn name(&self) -> &'static str {
        Topic::Instruction.suffix()
    }
    fn poll(&mut self, window: &mut Window) -> Result<()> {
        let before = self.queue.stats().invalid;
        for cmd in self.queue.drain_vec()? {
            let now = unix_time_us();
            window.messages += 1;
            window.latency_us.push(now.saturating_sub(cmd.timestamp_us));
            self.newest = Some(cmd.timestamp_us);
        }
        let invalid = self.queue.stats().invalid - before;
        window.messages += invalid;
        window.invalid += invalid;
        Ok(())
    }
    fn newest(&self) -> Option<(u64, Option<u64>)> {
        self.newest.map(|t| (t, None))
    }
}

fn ms(us: Option<u64>) -> String {
    us.map_or_else(|| "-".to_string(), |v| format!("{:.3}", v as f64 / 1e3))
}

fn print_table(title: &str, probes: &[Box<dyn Probe>], windows: &mut [Window], span: Duration) {
    let now = unix_time_us();
    println!("{title}");
    println!(
        "| topic | msgs | rate (Hz) | invalid | latency p50 (ms) | latency p99 (ms) | age (ms) | age since LLM end (ms) |"
    );
    println!("|---|---|---|---|---|---|---|---|");
    for (p, w) in probes.iter().zip(windows.iter_mut()) {
        let (age, llm_age) = match p.newest() {
            Some((ts, llm)) => (Some(now.saturating_sub(ts)), llm.map(|e| now.saturating_sub(e))),
            None => (None, None),
        };
        println!(
            "| {} | {} | {:.1} | {} | {} | {} | {} | {} |",
            p.name(),
            w.messages,
            w.messages as f64 / span.as_secs_f64().max(1e-9),
            w.invalid,
            ms(quantile(&mut w.latency_us, 0.5)),
            ms(quantile(&mut w.latency_us, 0.99)),
            ms(age),
            ms(llm_age),
        );
    }
    println!();
}

/// Runs until `duration` passes or SIGINT/SIGTERM, then prints the whole run's summary.
pub fn run(prefix: &str, duration: Option<Duration>) -> Result<ExitCode> {
    transport::cleanup_stale_nodes::<ipc::Service>()?;
    let node = NodeBuilder::new().create::<ipc::Service>().context("creating the iceoryx2 node")?;
    let probes: Vec<Box<dyn Probe>> = vec![
        newest_probe::<SceneFrame>(&node, prefix, Topic::Scene)?,
        newest_probe::<InstructionFeature>(&node, prefix, Topic::Feature)?,
        newest_probe::<PlannedTrajectory>(&node, prefix, Topic::Trajectory)?,
        Box::new(QueueProbe {
            queue: QueueReceiver::open(&node, &Topic::Instruction.service_name(prefix))?,
            newest: None,
        }),
        newest_probe::<Health>(&node, prefix, Topic::Health)?,
    ];
    let mut probes = probes;
    let start = Instant::now();
    let mut window_start = start;
    let mut windows = vec![Window::default(); probes.len()];
    let mut totals = vec![Window::default(); probes.len()];
    loop {
        for (p, w) in probes.iter_mut().zip(windows.iter_mut()) {
            p.poll(w)?;
        }
        let now = Instant::now();
        let finished = duration.is_some_and(|d| now - start >= d);
        if now - window_start >= REFRESH || finished {
            for (t, w) in totals.iter_mut().zip(&windows) {
                t.add(w);
            }
            print_table(
                &format!("## last {:.1} s", (now - window_start).as_secs_f64()),
                &probes,
                &mut windows,
                now - window_start,
            );
            windows.iter_mut().for_each(|w| *w = Window::default());
            window_start = now;
        }
        if finished || transport::wait_or_shutdown(&node, POLL) == Wait::Shutdown {
            break;
        }
    }
    let span = start.elapsed();
    print_table(&format!("## summary over {:.1} s", span.as_secs_f64()), &probes, &mut totals, span);
    Ok(ExitCode::SUCCESS)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nearest_rank_quantiles() {
        let mut v = vec![5, 1, 4, 2, 3];
        assert_eq!(quantile(&mut v, 0.5), Some(3));
        assert_eq!(quantile(&mut v, 0.99), Some(5));
        assert_eq!(quantile(&mut v, 0.0), Some(1));
        assert_eq!(quantile(&mut [], 0.5), None);
    }
}
