//! Thin publish-subscribe helpers with newest-value semantics.
//!
//! Every topic carries state, not events: a reader wants the newest scene, plan or feature and
//! nothing older. So every service is opened with history 1, a subscriber buffer of 1 and safe
//! overflow (a new sample replaces an unread one instead of blocking the publisher), and
//! [`receive_latest`] drains whatever is queued and returns only the newest sample.
//!
//! The helpers are generic over the iceoryx2 service variant: `ipc::Service` between
//! processes, `local::Service` inside one process (tests, in-process bridges).

use crate::Message;
use iceoryx2::node::Node;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::{ServiceName, ZeroCopySend};
use iceoryx2::service::Service;

/// The port types of a message `T` on service variant `S`.
pub type MessagePublisher<S, T> = Publisher<S, T, ()>;
pub type MessageSubscriber<S, T> = Subscriber<S, T, ()>;

/// Sample history kept for late subscribers and per-subscriber queue length: the newest only.
pub const NEWEST_ONLY: usize = 1;

/// A transport operation that failed. The iceoryx2 errors are kept as their `Debug` names
/// (they are `Copy` enums whose `Display` is the variant name anyway).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum TransportError {
    #[error("invalid service name {name:?}: {reason}")]
    ServiceName { name: String, reason: String },
    #[error("opening service {name:?}: {reason}")]
    OpenService { name: String, reason: String },
    #[error("creating a publisher on {name:?}: {reason}")]
    CreatePublisher { name: String, reason: String },
    #[error("creating a subscriber on {name:?}: {reason}")]
    CreateSubscriber { name: String, reason: String },
    #[error("loaning a sample: {0}")]
    Loan(String),
    #[error("sending a sample: {0}")]
    Send(String),
    #[error("receiving a sample: {0}")]
    Receive(String),
    #[error("received an invalid message: {0}")]
    Invalid(#[from] crate::ProtocolError),
}

fn service<S: Service, T: Message>(
    node: &Node<S>,
    name: &str,
) -> Result<iceoryx2::service::port_factory::publish_subscribe::PortFactory<S, T, ()>, TransportError> {
    let service_name = ServiceName::new(name)
        .map_err(|e| TransportError::ServiceName { name: name.to_string(), reason: format!("{e:?}") })?;
    node.service_builder(&service_name)
        .publish_subscribe::<T>()
        .history_size(NEWEST_ONLY)
        .subscriber_max_buffer_size(NEWEST_ONLY)
        .enable_safe_overflow(true)
        .open_or_create()
        .map_err(|e| TransportError::OpenService { name: name.to_string(), reason: format!("{e:?}") })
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{OperatorCommand, OperatorInstruction, PlannedTrajectory, SceneFrame, services::Topic};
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

    #[test]
    fn late_subscriber_gets_the_history_sample() {
        let node = NodeBuilder::new().create::<local::Service>().unwrap();
        let name = Topic::Instruction.service_name(&unique_prefix("late"));
        let publisher = open_publisher::<_, OperatorInstruction>(&node, &name).unwrap();
        publish(&publisher, &OperatorInstruction::new(1, 10, OperatorCommand::Stop, None)).unwrap();
        publish(&publisher, &OperatorInstruction::new(2, 20, OperatorCommand::TurnLeft, Some(12.0))).unwrap();
        let subscriber = open_subscriber::<_, OperatorInstruction>(&node, &name).unwrap();
        // History is delivered when the publisher next updates its connections.
        use iceoryx2::port::update_connections::UpdateConnections;
        publisher.update_connections().unwrap();
        let got = receive_latest(&subscriber).unwrap().expect("history sample");
        assert_eq!(got.seq, 2);
        assert_eq!(got.command().unwrap(), OperatorCommand::TurnLeft);
    }

    #[test]
    fn bad_service_name_is_a_typed_error() {
        let node = NodeBuilder::new().create::<local::Service>().unwrap();
        let err = open_publisher::<_, PlannedTrajectory>(&node, "").unwrap_err();
        assert!(matches!(err, TransportError::ServiceName { .. }));
    }
}
