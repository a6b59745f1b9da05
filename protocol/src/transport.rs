//! Publish-subscribe helpers: newest-value topics, the lossless command queue, stale-node
//! cleanup and the termination-aware wait every daemon loops on.
//!
//! **Newest value.** Scene, plan, feature and health carry state, not events: a reader wants
//! the newest sample and nothing older. Those services have history 1, a subscriber buffer of
//! 1 and safe overflow (a new sample replaces an unread one instead of blocking the publisher).
//! [`receive_latest`] drains the queue and returns the newest sample; [`NewestValue`] also
//! keeps its own copy with the instant it arrived, because a sample in shared memory is gone
//! once its publisher's process exits, and a planner must keep driving on the last feature.
//!
//! **Ordered queue.** Operator commands are events: losing or reordering one is a bug. Their
//! service keeps [`QUEUE_DEPTH`] samples of history and per-subscriber buffer with safe
//! overflow *off*; a [`QueuePublisher`] whose subscriber's buffer is full retries for up to
//! [`QUEUE_SEND_TIMEOUT`] and then fails the send with [`TransportError::Undeliverable`]
//! instead of dropping silently. A [`QueueReceiver`] drains in order and counts sequence gaps.
//!
//! **Process hygiene.** Every daemon and tool calls [`cleanup_stale_nodes`] once at start (a
//! process killed with SIGKILL leaves its node, ports and shared memory behind), and sleeps
//! only through [`wait_or_shutdown`]: iceoryx2 installs its SIGINT/SIGTERM handler on the first
//! `Node::wait`, so a daemon that sleeps any other way dies on SIGTERM without cleaning up.
//!
//! The helpers are generic over the iceoryx2 service variant: `ipc::Service` between
//! processes, `local::Service` inside one process (tests, in-process bridges).

use crate::{Message, ProtocolError};
use iceoryx2::config::Config;
use iceoryx2::node::{Node, NodeState, NodeView, NodeWaitFailure};
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::port::update_connections::UpdateConnections;
use iceoryx2::port::{BackpressureAction, BackpressureInfo, SendError};
use iceoryx2::prelude::{BackpressureStrategy, CallbackProgression, PortFactory as _, ServiceName, ZeroCopySend};
use iceoryx2::service::Service;
use iceoryx2::service::port_factory::publish_subscribe::PortFactory;
use std::time::{Duration, Instant};

/// The port types of a message `T` on service variant `S`.
pub type MessagePublisher<S, T> = Publisher<S, T, ()>;
/// The subscriber port of a message `T` on service variant `S`.
pub type MessageSubscriber<S, T> = Subscriber<S, T, ()>;

/// Sample history kept for late subscribers and per-subscriber queue length: the newest only.
pub const NEWEST_ONLY: usize = 1;

/// A transport operation that failed. The iceoryx2 errors are kept as their `Debug` names
/// (they are `Copy` enums whose `Display` is the variant name anyway).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum TransportError {
    /// iceoryx2 refused the service name.
    #[error("invalid service name {name:?}: {reason}")]
    ServiceName {
        /// The name asked for.
        name: String,
        /// iceoryx2's reason.
        reason: String,
    },
    /// The service could not be created or opened (for example, incompatible settings).
    #[error("opening service {name:?}: {reason}")]
    OpenService {
        /// The service name.
        name: String,
        /// iceoryx2's reason.
        reason: String,
    },
    /// No publisher port could be created.
    #[error("creating a publisher on {name:?}: {reason}")]
    CreatePublisher {
        /// The service name.
        name: String,
        /// iceoryx2's reason.
        reason: String,
    },
    /// No subscriber port could be created.
    #[error("creating a subscriber on {name:?}: {reason}")]
    CreateSubscriber {
        /// The service name.
        name: String,
        /// iceoryx2's reason.
        reason: String,
    },
    /// No shared-memory sample could be loaned for publishing.
    #[error("loaning a sample: {0}")]
    Loan(String),
    /// A loaned sample could not be sent.
    #[error("sending a sample: {0}")]
    Send(String),
    /// Receiving failed (not: nothing was there).
    #[error("receiving a sample: {0}")]
    Receive(String),
    /// A received message failed `validate()`.
    #[error("received an invalid message: {0}")]
    Invalid(#[from] crate::ProtocolError),
    /// A lossless queue's subscriber did not make room in time.
    #[error("a subscriber's queue stayed full for {waited_ms} ms; the message was not delivered to it")]
    Undeliverable {
        /// How long the publisher waited (ms).
        waited_ms: u64,
    },
    /// The iceoryx2 node list could not be read (stale-node cleanup).
    #[error("listing iceoryx2 nodes: {0}")]
    ListNodes(String),
}

/// The publish-subscribe service factory of a message `T` on service variant `S`.
pub type MessageService<S, T> = PortFactory<S, T, ()>;

fn service_name(name: &str) -> Result<ServiceName, TransportError> {
    ServiceName::new(name).map_err(|e| TransportError::ServiceName { name: name.to_string(), reason: format!("{e:?}") })
}

/// Opens (or creates) the newest-value service `name` for `T`.
pub fn open_service<S: Service, T: Message>(
    node: &Node<S>,
    name: &str,
) -> Result<MessageService<S, T>, TransportError> {
    node.service_builder(&service_name(name)?)
        .publish_subscribe::<T>()
        .history_size(NEWEST_ONLY)
        .subscriber_max_buffer_size(NEWEST_ONLY)
        .enable_safe_overflow(true)
        .open_or_create()
        .map_err(|e| TransportError::OpenService { name: name.to_string(), reason: format!("{e:?}") })
}

fn service<S: Service, T: Message>(node: &Node<S>, name: &str) -> Result<MessageService<S, T>, TransportError> {
    open_service(node, name)
}

/// Opens (or creates) the service `name` for `T` and a publisher on it.
pub fn open_publisher<S: Service, T: Message>(
    node: &Node<S>,
    name: &str,
) -> Result<MessagePublisher<S, T>, TransportError> {
    let svc = service::<S, T>(node, name)?;
    svc.publisher_builder()
        .create()
        .map_err(|e| TransportError::CreatePublisher { name: name.to_string(), reason: format!("{e:?}") })
}

/// Opens (or creates) the service `name` for `T` and a subscriber on it that keeps only the
/// newest sample.
pub fn open_subscriber<S: Service, T: Message>(
    node: &Node<S>,
    name: &str,
) -> Result<MessageSubscriber<S, T>, TransportError> {
    let svc = service::<S, T>(node, name)?;
    svc.subscriber_builder()
        .buffer_size(NEWEST_ONLY)
        .create()
        .map_err(|e| TransportError::CreateSubscriber { name: name.to_string(), reason: format!("{e:?}") })
}

/// Publishes a copy of `msg`, written straight into the loaned shared-memory sample.
pub fn publish<S: Service, T: Message + ZeroCopySend>(
    publisher: &MessagePublisher<S, T>,
    msg: &T,
) -> Result<(), TransportError> {
    let sample = publisher.loan_uninit().map_err(|e| TransportError::Loan(format!("{e:?}")))?;
    sample.write_payload(*msg).send().map_err(|e| TransportError::Send(format!("{e:?}")))?;
    Ok(())
}

/// Drains the subscriber and returns a copy of the newest sample, if any arrived since the
/// last call. The copy is the caller's: the sample's shared memory is released at once.
pub fn receive_latest<S: Service, T: Message>(
    subscriber: &MessageSubscriber<S, T>,
) -> Result<Option<T>, TransportError> {
    let mut newest = None;
    while let Some(sample) = subscriber.receive().map_err(|e| TransportError::Receive(format!("{e:?}")))? {
        newest = Some(*sample.payload());
    }
    Ok(newest)
}

/// [`receive_latest`], then [`Message::validate`]: an invalid newest sample is an error
/// ([`TransportError::Invalid`]), never silently used.
pub fn receive_latest_valid<S: Service, T: Message>(
    subscriber: &MessageSubscriber<S, T>,
) -> Result<Option<T>, TransportError> {
    match receive_latest(subscriber)? {
        Some(msg) => {
            msg.validate()?;
            Ok(Some(msg))
        }
        None => Ok(None),
    }
}

/// What one [`NewestValue::poll`] found.
#[derive(Debug, Clone, PartialEq)]
pub enum Update {
    /// Nothing new arrived; the kept copy (if any) is unchanged.
    Unchanged,
    /// A valid sample arrived and is now the kept copy.
    New,
    /// The newest sample failed `validate()`; it was counted and the previous copy kept.
    Invalid(ProtocolError),
}

/// Counters of a [`NewestValue`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct NewestStats {
    /// Polls that found a new valid sample.
    pub updates: u64,
    /// Newest samples that failed validation.
    pub invalid: u64,
}

/// A newest-value subscriber that owns a copy of the newest valid sample and the instant it
/// arrived, so the value outlives its publisher and its age is always known.
pub struct NewestValue<S: Service, T: Message> {
    service: MessageService<S, T>,
    subscriber: MessageSubscriber<S, T>,
    /// The newest valid sample and when it was received.
    kept: Option<(Box<T>, Instant)>,
    /// Where samples land before validation (a scene frame is 85 KB: allocate once).
    scratch: Option<Box<T>>,
    stats: NewestStats,
}

impl<S: Service, T: Message> NewestValue<S, T> {
    /// Opens (or creates) the newest-value service `name` and a subscriber on it.
    pub fn open(node: &Node<S>, name: &str) -> Result<Self, TransportError> {
        let service = open_service::<S, T>(node, name)?;
        let subscriber = service
            .subscriber_builder()
            .buffer_size(NEWEST_ONLY)
            .create()
            .map_err(|e| TransportError::CreateSubscriber { name: name.to_string(), reason: format!("{e:?}") })?;
        Ok(Self { service, subscriber, kept: None, scratch: None, stats: NewestStats::default() })
    }

    /// Drains the subscriber; a valid newest sample replaces the kept copy.
    pub fn poll(&mut self) -> Result<Update, TransportError> {
        let mut got = false;
        while let Some(sample) = self.subscriber.receive().map_err(|e| TransportError::Receive(format!("{e:?}")))? {
            match &mut self.scratch {
                Some(buf) => **buf = *sample.payload(),
                None => self.scratch = Some(Box::new(*sample.payload())),
            }
            got = true;
        }
        let Some(buf) = self.scratch.as_mut().filter(|_| got) else { return Ok(Update::Unchanged) };
        if let Err(e) = buf.validate() {
            self.stats.invalid += 1;
            return Ok(Update::Invalid(e));
        }
        let now = Instant::now();
        match &mut self.kept {
            Some((kept, at)) => {
                std::mem::swap(kept, buf);
                *at = now;
            }
            None => self.kept = self.scratch.take().map(|b| (b, now)),
        }
        self.stats.updates += 1;
        Ok(Update::New)
    }

    /// The newest valid sample received so far (kept after its publisher is gone).
    pub fn latest(&self) -> Option<&T> {
        self.kept.as_ref().map(|(m, _)| &**m)
    }

    /// When [`Self::latest`] was received.
    pub fn received_at(&self) -> Option<Instant> {
        self.kept.as_ref().map(|(_, at)| *at)
    }

    /// How long ago [`Self::latest`] was received.
    pub fn age(&self) -> Option<Duration> {
        self.received_at().map(|at| at.elapsed())
    }

    /// The receive counters so far.
    pub fn stats(&self) -> NewestStats {
        self.stats
    }

    /// Publishers now attached to the service (a crashed one counts until cleaned up).
    pub fn publishers(&self) -> usize {
        self.service.dynamic_config().number_of_publishers()
    }
}

/// History and per-subscriber buffer of the ordered queue: commands a receiver may fall behind
/// by, or that a receiver starting late still gets (from the publisher's history).
pub const QUEUE_DEPTH: usize = 64;
/// How long a queue send waits for a full subscriber buffer to drain before it fails.
pub const QUEUE_SEND_TIMEOUT: Duration = Duration::from_secs(1);

/// Opens (or creates) the ordered-queue service `name` for `T`.
pub fn open_queue_service<S: Service, T: Message>(
    node: &Node<S>,
    name: &str,
) -> Result<MessageService<S, T>, TransportError> {
    node.service_builder(&service_name(name)?)
        .publish_subscribe::<T>()
        .history_size(QUEUE_DEPTH)
        .subscriber_max_buffer_size(QUEUE_DEPTH)
        .enable_safe_overflow(false)
        .open_or_create()
        .map_err(|e| TransportError::OpenService { name: name.to_string(), reason: format!("{e:?}") })
}

/// A receiver's acknowledgement on `<queue>/ack`: it has taken every message up to `seq`.
///
/// Needed because a sample lives in its publisher's shared memory: if a short-lived publisher
/// (the operator tool) exits before a receiver has connected to it, the sample is lost. So the
/// publisher stays until every receiver has acknowledged, see [`QueuePublisher::wait_for_acks`].
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Eq, ZeroCopySend)]
#[type_name("AsyncDriverQueueAckV1")]
pub struct QueueAck {
    /// Identifies the receiver (low 64 bits of its subscriber port id).
    pub receiver: u64,
    /// The newest seq it has taken off the queue.
    pub seq: u64,
}

/// Receivers and publishers an acknowledgement service allows.
const ACK_PORTS: usize = 8;

/// The acknowledgement service of queue `queue`.
pub fn ack_service_name(queue: &str) -> String {
    format!("{queue}/ack")
}

fn open_ack_service<S: Service>(node: &Node<S>, queue: &str) -> Result<MessageService<S, QueueAck>, TransportError> {
    let name = ack_service_name(queue);
    node.service_builder(&service_name(&name)?)
        .publish_subscribe::<QueueAck>()
        .history_size(0)
        .subscriber_max_buffer_size(ACK_PORTS)
        .enable_safe_overflow(true)
        .max_publishers(ACK_PORTS)
        .max_subscribers(ACK_PORTS)
        .open_or_create()
        .map_err(|e| TransportError::OpenService { name, reason: format!("{e:?}") })
}

/// Outcome of [`QueuePublisher::wait_for_acks`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum AckOutcome {
    /// Every connected receiver (at least one) acknowledged; how many.
    Acknowledged(usize),
    /// The timeout passed; how many had acknowledged and how many receivers were connected.
    TimedOut {
        /// Receivers that acknowledged.
        acked: usize,
        /// Receivers connected.
        receivers: usize,
    },
    /// SIGINT/SIGTERM arrived while waiting.
    Shutdown,
}

/// The sending end of an ordered lossless queue.
pub struct QueuePublisher<S: Service, T: Message> {
    service: MessageService<S, T>,
    publisher: MessagePublisher<S, T>,
    acks: Subscriber<S, QueueAck, ()>,
}

impl<S: Service, T: Message> QueuePublisher<S, T> {
    /// Opens the queue `name` with a publisher that waits up to `send_timeout` for a full
    /// subscriber and then fails the send rather than dropping the message silently.
    pub fn open(node: &Node<S>, name: &str, send_timeout: Duration) -> Result<Self, TransportError> {
        let service = open_queue_service::<S, T>(node, name)?;
        let publisher = service
            .publisher_builder()
            .backpressure_strategy(BackpressureStrategy::RetryUntilDelivered)
            .set_backpressure_handler(move |info: &BackpressureInfo| {
                if info.elapsed_time >= send_timeout {
                    BackpressureAction::DiscardDataAndFail
                } else {
                    // Give the receiver the core on a 2-core box instead of spinning hot.
                    std::thread::yield_now();
                    BackpressureAction::Retry
                }
            })
            .create()
            .map_err(|e| TransportError::CreatePublisher { name: name.to_string(), reason: format!("{e:?}") })?;
        let acks =
            open_ack_service(node, name)?.subscriber_builder().buffer_size(ACK_PORTS).create().map_err(|e| {
                TransportError::CreateSubscriber { name: ack_service_name(name), reason: format!("{e:?}") }
            })?;
        Ok(Self { service, publisher, acks })
    }

    /// Waits until every receiver connected to the queue has acknowledged `seq` (and there is
    /// at least one), up to `timeout`, polling every `poll`. Meanwhile receivers that connect
    /// late are handed the history, so a command given before its receiver started arrives.
    pub fn wait_for_acks(
        &self,
        node: &Node<S>,
        seq: u64,
        timeout: Duration,
        poll: Duration,
    ) -> Result<AckOutcome, TransportError> {
        let start = Instant::now();
        let mut acked: Vec<u64> = Vec::new();
        loop {
            while let Some(ack) = self.acks.receive().map_err(|e| TransportError::Receive(format!("{e:?}")))? {
                if ack.seq >= seq && !acked.contains(&ack.receiver) {
                    acked.push(ack.receiver);
                }
            }
            let receivers = self.subscribers();
            if !acked.is_empty() && acked.len() >= receivers {
                return Ok(AckOutcome::Acknowledged(acked.len()));
            }
            if start.elapsed() >= timeout {
                return Ok(AckOutcome::TimedOut { acked: acked.len(), receivers });
            }
            self.update_connections()?;
            if wait_or_shutdown(node, poll) == Wait::Shutdown {
                return Ok(AckOutcome::Shutdown);
            }
        }
    }

    /// Sends a copy of `msg`; returns how many connected subscribers it was delivered to.
    ///
    /// A full subscriber fails the send with [`TransportError::Undeliverable`] after the
    /// timeout (iceoryx2's `DiscardDataAndFail` reports `UnableToDeliver` when any receiver
    /// missed the sample; the queue test shows it). `Ok(0)` is not a loss: no subscriber was
    /// connected yet, and the sample waits in the history for the next one to connect. Whether
    /// it arrived is what [`Self::wait_for_acks`] tells.
    pub fn send(&self, msg: &T) -> Result<usize, TransportError> {
        let sample = self.publisher.loan_uninit().map_err(|e| TransportError::Loan(format!("{e:?}")))?;
        let started = Instant::now();
        sample.write_payload(*msg).send().map_err(|e| match e {
            SendError::UnableToDeliver => {
                TransportError::Undeliverable { waited_ms: started.elapsed().as_millis() as u64 }
            }
            e => TransportError::Send(format!("{e:?}")),
        })
    }

    /// Subscribers now attached to the queue.
    pub fn subscribers(&self) -> usize {
        self.service.dynamic_config().number_of_subscribers()
    }

    /// Connects subscribers that arrived since the last send and hands them the history.
    pub fn update_connections(&self) -> Result<(), TransportError> {
        self.publisher.update_connections().map_err(|e| TransportError::Send(format!("{e:?}")))
    }
}

/// Counters of a [`QueueReceiver`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct QueueStats {
    /// Valid messages handed out.
    pub received: u64,
    /// Messages that failed `validate()` (dropped, but their seq still advances the tracking).
    pub invalid: u64,
    /// Sequence numbers skipped between consecutive messages (lost or never sent).
    pub gaps: u64,
    /// Messages whose seq was not above the previous one (issuer restarted its counter).
    pub seq_resets: u64,
}

/// The receiving end of an ordered lossless queue: drains in order and checks `seq`.
pub struct QueueReceiver<S: Service, T: Message> {
    service: MessageService<S, T>,
    subscriber: MessageSubscriber<S, T>,
    acks: Publisher<S, QueueAck, ()>,
    last_seq: Option<u64>,
    stats: QueueStats,
}

impl<S: Service, T: Message> QueueReceiver<S, T> {
    /// Opens the queue `name` with a subscriber that receives up to [`QUEUE_DEPTH`] messages of
    /// history from publishers that are still alive.
    pub fn open(node: &Node<S>, name: &str) -> Result<Self, TransportError> {
        let service = open_queue_service::<S, T>(node, name)?;
        let subscriber = service
            .subscriber_builder()
            .buffer_size(QUEUE_DEPTH)
            .create()
            .map_err(|e| TransportError::CreateSubscriber { name: name.to_string(), reason: format!("{e:?}") })?;
        let acks = open_ack_service(node, name)?
            .publisher_builder()
            .create()
            .map_err(|e| TransportError::CreatePublisher { name: ack_service_name(name), reason: format!("{e:?}") })?;
        Ok(Self { service, subscriber, acks, last_seq: None, stats: QueueStats::default() })
    }

    /// Hands every queued valid message to `f` in arrival order and returns how many, then
    /// acknowledges the newest seq taken ([`QueueAck`]). The first message after creation sets
    /// the reference; later ones count the seqs skipped as gaps.
    pub fn drain(&mut self, mut f: impl FnMut(T)) -> Result<usize, TransportError> {
        let mut n = 0;
        let mut seen = false;
        while let Some(sample) = self.subscriber.receive().map_err(|e| TransportError::Receive(format!("{e:?}")))? {
            let msg = *sample.payload();
            drop(sample);
            let seq = msg.seq();
            seen = true;
            match self.last_seq {
                Some(last) if seq > last => self.stats.gaps += seq - last - 1,
                Some(_) => self.stats.seq_resets += 1,
                None => {}
            }
            self.last_seq = Some(seq);
            if let Err(e) = msg.validate() {
                tracing::warn!(seq, error = %e, "invalid queued message dropped");
                self.stats.invalid += 1;
                continue;
            }
            self.stats.received += 1;
            n += 1;
            f(msg);
        }
        if let (true, Some(seq)) = (seen, self.last_seq) {
            let ack = QueueAck { receiver: self.subscriber.id().value() as u64, seq };
            self.acks.send_copy(ack).map_err(|e| TransportError::Send(format!("{e:?}")))?;
        }
        Ok(n)
    }

    /// [`Self::drain`] into a vector.
    pub fn drain_vec(&mut self) -> Result<Vec<T>, TransportError> {
        let mut out = Vec::new();
        self.drain(|m| out.push(m))?;
        Ok(out)
    }

    /// The seq of the newest message seen (valid or not).
    pub fn last_seq(&self) -> Option<u64> {
        self.last_seq
    }

    /// The receive counters so far.
    pub fn stats(&self) -> QueueStats {
        self.stats
    }

    /// Publishers now attached to the queue.
    pub fn publishers(&self) -> usize {
        self.service.dynamic_config().number_of_publishers()
    }
}

/// What [`cleanup_stale_nodes`] did.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct CleanupReport {
    /// Nodes whose process is alive.
    pub alive: usize,
    /// Ids of dead nodes whose resources this call removed.
    pub removed: Vec<u128>,
    /// Dead nodes that could not be cleaned (another process was at it, or no permission).
    pub failed: usize,
    /// Nodes this process may not inspect, or in an inconsistent state.
    pub unknown: usize,
}

/// Removes the nodes, ports and shared memory left behind by processes that died without
/// cleaning up (SIGKILL, OOM, power loss), under the global iceoryx2 configuration. Every
/// daemon and tool calls this once at start, before opening its own node.
pub fn cleanup_stale_nodes<S: Service>() -> Result<CleanupReport, TransportError> {
    let mut report = CleanupReport::default();
    Node::<S>::list(Config::global_config(), |state| {
        match state {
            NodeState::Alive(_) => report.alive += 1,
            NodeState::Dead(view) => {
                let id = view.id().value();
                match view.try_remove_stale_resources() {
                    Ok(()) => report.removed.push(id),
                    Err(e) => {
                        tracing::warn!(node = format!("{id:x}"), error = ?e, "stale node not cleaned");
                        report.failed += 1;
                    }
                }
            }
            NodeState::Inaccessible(_) | NodeState::Undefined(_) => report.unknown += 1,
        }
        CallbackProgression::Continue
    })
    .map_err(|e| TransportError::ListNodes(format!("{e:?}")))?;
    if !report.removed.is_empty() {
        tracing::info!(removed = report.removed.len(), "cleaned up stale iceoryx2 nodes");
    }
    Ok(report)
}

/// Why a [`wait_or_shutdown`] returned.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[must_use]
pub enum Wait {
    /// The cycle passed; carry on.
    Continue,
    /// SIGTERM or SIGINT arrived: finish the current step, publish nothing new, exit cleanly.
    Shutdown,
}

/// Sleeps `cycle` through `Node::wait`, the only place iceoryx2 installs and reads its
/// SIGINT/SIGTERM handler. Daemons must sleep only through this (or a WaitSet), otherwise a
/// SIGTERM kills them with the default action and leaves stale resources behind.
///
/// A signal that merely interrupts the sleep (not SIGINT/SIGTERM) is not a shutdown.
pub fn wait_or_shutdown<S: Service>(node: &Node<S>, cycle: Duration) -> Wait {
    match node.wait(cycle) {
        Ok(()) => Wait::Continue,
        Err(NodeWaitFailure::TerminationRequest) => Wait::Shutdown,
        // The sleep was cut short by a signal; SIGINT/SIGTERM show up on the next check.
        Err(NodeWaitFailure::Interrupt) => match node.wait(Duration::ZERO) {
            Ok(()) => Wait::Continue,
            Err(_) => Wait::Shutdown,
        },
    }
}

/// Installs iceoryx2's termination handler now (it is otherwise installed by the first wait),
/// so that a signal arriving during start-up is a request, not a kill. Returns
/// [`Wait::Shutdown`] if one already arrived.
pub fn install_termination_handler<S: Service>(node: &Node<S>) -> Wait {
    wait_or_shutdown(node, Duration::ZERO)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{
        InstructionCommand, InstructionFeature, InstructionKind, PlannedTrajectory, SceneFrame, services::Topic,
    };
    use iceoryx2::prelude::{NodeBuilder, ipc, local};

    /// A service prefix no other test or process uses.
    fn unique_prefix(tag: &str) -> String {
        let nanos = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_nanos());
        format!("asyncdriver-test-{tag}-{}-{nanos}", std::process::id())
    }

    #[test]
    fn burst_delivers_only_the_newest_local() {
        let node = NodeBuilder::new().create::<local::Service>().unwrap();
        let name = Topic::Trajectory.service_name(&unique_prefix("burst"));
        let publisher = open_publisher::<_, PlannedTrajectory>(&node, &name).unwrap();
        let subscriber = open_subscriber::<_, PlannedTrajectory>(&node, &name).unwrap();
        assert_eq!(receive_latest(&subscriber).unwrap(), None);
        for seq in 1..=50u64 {
            let mut t = PlannedTrajectory::zeroed();
            t.seq = seq;
            t.poses[0].x = seq as f32;
            publish(&publisher, &t).unwrap();
        }
        let got = receive_latest(&subscriber).unwrap().expect("a sample");
        assert_eq!(got.seq, 50);
        assert_eq!(got.poses[0].x, 50.0);
        // Nothing older is left queued behind it.
        assert_eq!(receive_latest(&subscriber).unwrap(), None);
    }

    #[test]
    fn scene_frames_cross_ipc_and_garbage_is_rejected() {
        let node = NodeBuilder::new().create::<ipc::Service>().unwrap();
        let name = Topic::Scene.service_name(&unique_prefix("scene"));
        let publisher = open_publisher::<_, SceneFrame>(&node, &name).unwrap();
        let subscriber = open_subscriber::<_, SceneFrame>(&node, &name).unwrap();
        let mut f = SceneFrame::boxed_zeroed();
        for seq in 1..=3 {
            f.seq = seq;
            publish(&publisher, &f).unwrap();
        }
        let got = receive_latest_valid(&subscriber).unwrap().expect("a frame");
        assert_eq!(got.seq, 3);
        f.seq = 4;
        f.ego_speed = f32::NAN;
        publish(&publisher, &f).unwrap();
        assert!(matches!(receive_latest_valid(&subscriber), Err(TransportError::Invalid(_))));
    }

    fn command(seq: u64) -> InstructionCommand {
        InstructionCommand::new(seq, seq * 10, InstructionKind::TurnLeft, Some(12.0), 0.0, None).unwrap()
    }

    #[test]
    fn late_subscriber_gets_the_history_sample() {
        let node = NodeBuilder::new().create::<local::Service>().unwrap();
        let name = Topic::Feature.service_name(&unique_prefix("late"));
        let publisher = open_publisher::<_, InstructionFeature>(&node, &name).unwrap();
        for seq in 1..=2 {
            let mut f = InstructionFeature::zeroed();
            f.seq = seq;
            publish(&publisher, &f).unwrap();
        }
        let subscriber = open_subscriber::<_, InstructionFeature>(&node, &name).unwrap();
        // History is delivered when the publisher next updates its connections.
        publisher.update_connections().unwrap();
        let got = receive_latest(&subscriber).unwrap().expect("history sample");
        assert_eq!(got.seq, 2);
    }

    #[test]
    fn newest_value_keeps_its_copy_after_the_publisher_is_gone() {
        let prefix = unique_prefix("kept");
        let name = Topic::Feature.service_name(&prefix);
        let reader_node = NodeBuilder::new().create::<ipc::Service>().unwrap();
        let mut newest = NewestValue::<_, InstructionFeature>::open(&reader_node, &name).unwrap();
        assert_eq!(newest.poll().unwrap(), Update::Unchanged);
        assert!(newest.latest().is_none() && newest.age().is_none());
        {
            let writer_node = NodeBuilder::new().create::<ipc::Service>().unwrap();
            let publisher = open_publisher::<_, InstructionFeature>(&writer_node, &name).unwrap();
            assert_eq!(newest.publishers(), 1);
            for seq in 1..=5 {
                let mut f = InstructionFeature::zeroed();
                f.seq = seq;
                f.feature[0] = seq as f32;
                publish(&publisher, &f).unwrap();
            }
            assert_eq!(newest.poll().unwrap(), Update::New);
            assert_eq!(newest.latest().map(|f| f.seq), Some(5));
            // An invalid newest sample is counted and does not replace the valid copy.
            let mut bad = InstructionFeature::zeroed();
            bad.seq = 6;
            bad.feature[3] = f32::INFINITY;
            publish(&publisher, &bad).unwrap();
            assert!(matches!(newest.poll().unwrap(), Update::Invalid(ProtocolError::NonFinite { .. })));
            assert_eq!(newest.latest().map(|f| f.seq), Some(5));
        }
        // Publisher and node are gone: the shared memory is released, the copy stays.
        let before = newest.age().unwrap();
        std::thread::sleep(Duration::from_millis(2));
        assert_eq!(newest.poll().unwrap(), Update::Unchanged);
        assert_eq!(newest.publishers(), 0);
        let kept = newest.latest().unwrap();
        assert_eq!((kept.seq, kept.feature[0]), (5, 5.0));
        assert!(newest.age().unwrap() > before);
        assert_eq!(newest.stats(), NewestStats { updates: 1, invalid: 1 });
    }

    #[test]
    fn queue_is_ordered_counts_gaps_and_refuses_to_drop() {
        let name = Topic::Instruction.service_name(&unique_prefix("queue"));
        let tx_node = NodeBuilder::new().create::<ipc::Service>().unwrap();
        let rx_node = NodeBuilder::new().create::<ipc::Service>().unwrap();
        let mut rx = QueueReceiver::<_, InstructionCommand>::open(&rx_node, &name).unwrap();
        let tx = QueuePublisher::<_, InstructionCommand>::open(&tx_node, &name, Duration::from_millis(20)).unwrap();
        assert_eq!(tx.subscribers(), 1);
        // 4 and 5 are never sent: a gap of 2.
        let sent: Vec<u64> = (1..=10).filter(|s| !(4..=5).contains(s)).collect();
        for &seq in &sent {
            assert_eq!(tx.send(&command(seq)).unwrap(), 1);
        }
        let got: Vec<u64> = rx.drain_vec().unwrap().iter().map(|c| c.seq).collect();
        assert_eq!(got, sent);
        assert_eq!(rx.stats(), QueueStats { received: 8, invalid: 0, gaps: 2, seq_resets: 0 });
        assert_eq!(rx.last_seq(), Some(10));

        // A receiver that does not drain: the publisher fills its buffer, then the next send
        // fails after the timeout instead of silently overwriting the oldest command.
        for seq in 11..11 + QUEUE_DEPTH as u64 {
            tx.send(&command(seq)).unwrap();
        }
        assert!(matches!(tx.send(&command(999)), Err(TransportError::Undeliverable { .. })));
        let got = rx.drain_vec().unwrap();
        assert_eq!(got.len(), QUEUE_DEPTH);
        assert!(got.windows(2).all(|w| w[1].seq == w[0].seq + 1));
        assert_eq!(rx.stats().gaps, 2);

        // An invalid command is counted and not handed out; a lower seq is a counter reset.
        let mut bad = command(80);
        bad.kind = 77;
        tx.send(&bad).unwrap();
        tx.send(&command(3)).unwrap();
        let got = rx.drain_vec().unwrap();
        assert_eq!(got.iter().map(|c| c.seq).collect::<Vec<_>>(), vec![3]);
        let st = rx.stats();
        assert_eq!((st.invalid, st.seq_resets, st.gaps), (1, 1, 7));
    }

    #[test]
    fn a_short_lived_publisher_waits_for_the_receivers_ack() {
        let name = Topic::Instruction.service_name(&unique_prefix("ack"));
        let tx_node = NodeBuilder::new().create::<ipc::Service>().unwrap();
        let tx = QueuePublisher::<_, InstructionCommand>::open(&tx_node, &name, QUEUE_SEND_TIMEOUT).unwrap();
        // No receiver yet: nobody can acknowledge.
        tx.send(&command(1)).unwrap();
        let outcome = tx.wait_for_acks(&tx_node, 1, Duration::from_millis(5), Duration::from_millis(1)).unwrap();
        assert_eq!(outcome, AckOutcome::TimedOut { acked: 0, receivers: 0 });
        // A receiver starting late (own thread and node, like another process) gets the
        // command from the history while the publisher waits, and acknowledges it.
        let rx_name = name.clone();
        let receiver = std::thread::spawn(move || {
            let node = NodeBuilder::new().create::<ipc::Service>().unwrap();
            let mut rx = QueueReceiver::<_, InstructionCommand>::open(&node, &rx_name).unwrap();
            let mut got = Vec::new();
            let deadline = Instant::now() + Duration::from_secs(20);
            while got.is_empty() && Instant::now() < deadline {
                rx.drain(|c| got.push(c.seq)).unwrap();
                std::thread::sleep(Duration::from_millis(1));
            }
            got
        });
        let outcome = tx.wait_for_acks(&tx_node, 1, Duration::from_secs(20), Duration::from_millis(1)).unwrap();
        drop(tx);
        let received = receiver.join();
        assert_eq!(outcome, AckOutcome::Acknowledged(1), "receiver: {received:?}");
        assert_eq!(received.unwrap(), vec![1]);
    }

    /// Env var that turns [`child_process_entry`] into a child process: `MODE:SERVICE_NAME`.
    const CHILD_ENV: &str = "ASYNCDRIVER_TRANSPORT_TEST_CHILD";

    /// Re-runs this test binary as a child that executes only `child_process_entry`.
    fn spawn_child(mode: &str, name: &str) -> std::process::Child {
        let exe = std::env::current_exe().unwrap();
        std::process::Command::new(exe)
            .args(["transport::tests::child_process_entry", "--exact", "--ignored", "--nocapture", "--test-threads=1"])
            .env(CHILD_ENV, format!("{mode}:{name}"))
            .stdout(std::process::Stdio::piped())
            .stderr(std::process::Stdio::null())
            .spawn()
            .unwrap()
    }

    /// Reads the child's stdout until a line starting with `key=`; returns the rest.
    fn read_key(child: &mut std::process::Child, key: &str) -> String {
        use std::io::BufRead;
        let out = child.stdout.as_mut().unwrap();
        let mut lines = std::io::BufReader::new(out).lines();
        let prefix = format!("{key}=");
        loop {
            let line = lines.next().expect("child ended early").unwrap();
            // The harness may print "test ... " on the same line first.
            if let Some(at) = line.find(&prefix) {
                return line[at + prefix.len()..].trim().to_string();
            }
        }
    }

    /// The child side of the process tests (does nothing unless spawned by them).
    #[test]
    #[ignore = "runs only as a child process of the tests below"]
    fn child_process_entry() {
        let Ok(spec) = std::env::var(CHILD_ENV) else { return };
        let (mode, name) = spec.split_once(':').unwrap();
        let node = NodeBuilder::new().create::<ipc::Service>().unwrap();
        let publisher = open_publisher::<_, InstructionFeature>(&node, name).unwrap();
        let mut f = InstructionFeature::zeroed();
        f.seq = 41;
        publish(&publisher, &f).unwrap();
        if mode == "wait" {
            assert_eq!(install_termination_handler(&node), Wait::Continue);
        }
        println!("node_id={:x}", node.id().value());
        let deadline = Instant::now() + Duration::from_secs(60);
        while Instant::now() < deadline {
            match mode {
                "wait" => {
                    if wait_or_shutdown(&node, Duration::from_millis(5)) == Wait::Shutdown {
                        println!("shutdown=clean");
                        return;
                    }
                }
                _ => std::thread::sleep(Duration::from_millis(5)),
            }
        }
        panic!("the parent never stopped this child");
    }

    /// The tests that clean up stale nodes run one at a time: a cleanup is machine-wide, so one
    /// test's cleanup would remove another's deliberately killed child before it looks.
    static CLEANUP_SERIAL: std::sync::Mutex<()> = std::sync::Mutex::new(());

    #[test]
    fn sigkilled_publisher_is_cleaned_up_and_replaced() {
        let _serial = CLEANUP_SERIAL.lock().unwrap_or_else(|e| e.into_inner());
        let name = Topic::Feature.service_name(&unique_prefix("kill"));
        let mut child = spawn_child("sleep", &name);
        let child_node = u128::from_str_radix(&read_key(&mut child, "node_id"), 16).unwrap();
        let node = NodeBuilder::new().create::<ipc::Service>().unwrap();
        let mut newest = NewestValue::<_, InstructionFeature>::open(&node, &name).unwrap();
        assert_eq!(newest.publishers(), 1);
        child.kill().unwrap(); // SIGKILL: no chance to clean up
        child.wait().unwrap();
        assert_eq!(newest.publishers(), 1, "a killed process's port stays until cleanup");
        let report = cleanup_stale_nodes::<ipc::Service>().unwrap();
        assert!(report.removed.contains(&child_node), "{report:?} lacks {child_node:x}");
        assert_eq!(newest.publishers(), 0);
        let again = cleanup_stale_nodes::<ipc::Service>().unwrap();
        assert!(!again.removed.contains(&child_node));
        // A new publisher takes over and the old subscriber hears it.
        let publisher = open_publisher::<_, InstructionFeature>(&node, &name).unwrap();
        let mut f = InstructionFeature::zeroed();
        f.seq = 42;
        publish(&publisher, &f).unwrap();
        assert_eq!(newest.poll().unwrap(), Update::New);
        assert_eq!(newest.latest().map(|f| f.seq), Some(42));
    }

    #[test]
    fn sigterm_ends_the_wait_loop_cleanly() {
        let _serial = CLEANUP_SERIAL.lock().unwrap_or_else(|e| e.into_inner());
        let name = Topic::Feature.service_name(&unique_prefix("term"));
        let mut child = spawn_child("wait", &name);
        let child_node = u128::from_str_radix(&read_key(&mut child, "node_id"), 16).unwrap();
        let status = std::process::Command::new("kill").args(["-TERM", &child.id().to_string()]).status().unwrap();
        assert!(status.success());
        assert_eq!(read_key(&mut child, "shutdown"), "clean");
        assert!(child.wait().unwrap().success());
        // It left nothing behind to clean.
        let report = cleanup_stale_nodes::<ipc::Service>().unwrap();
        assert!(!report.removed.contains(&child_node));
    }

    #[test]
    fn bad_service_name_is_a_typed_error() {
        let node = NodeBuilder::new().create::<local::Service>().unwrap();
        let err = open_publisher::<_, PlannedTrajectory>(&node, "").unwrap_err();
        assert!(matches!(err, TransportError::ServiceName { .. }));
    }
}
