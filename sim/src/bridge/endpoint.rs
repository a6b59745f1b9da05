//! The planner's side of the bridge: receive the newest [`SceneFrame`], answer with a
//! [`PlannedTrajectory`].
//!
//! Generic over the iceoryx2 service variant; planner processes use `ipc::Service` (their ports
//! never leave the main thread). [`PlannerEndpoint::run`] loops until SIGINT/SIGTERM, sleeping
//! through `Node::wait` so that iceoryx2's termination handler is active.

use super::BridgeError;
use super::remote::{duration_us_u32, unix_time_us};
use asyncdriver_protocol::services::Topic;
use asyncdriver_protocol::transport::{self, MessagePublisher, MessageSubscriber};
use asyncdriver_protocol::{PlannedTrajectory, SceneFrame};
use iceoryx2::node::{Node, NodeBuilder, NodeWaitFailure};
use iceoryx2::service::Service;
use std::time::{Duration, Instant};

/// Counters of a planner endpoint.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
pub struct EndpointStats {
    /// New frames read (the newest of each poll).
    pub frames_received: u64,
    /// Frames that failed `validate()` and were not answered.
    pub invalid_frames: u64,
    /// Answers published.
    pub answers_sent: u64,
    /// Valid frames the handler chose not to answer.
    pub unanswered: u64,
}

/// A newest-value subscriber to scenes and a publisher of plans under one service prefix.
pub struct PlannerEndpoint<S: Service> {
    node: Node<S>,
    scenes: MessageSubscriber<S, SceneFrame>,
    plans: MessagePublisher<S, PlannedTrajectory>,
    frame: Box<SceneFrame>,
    next_seq: u64,
    /// Counters since [`PlannerEndpoint::open`].
    pub stats: EndpointStats,
}

impl<S: Service> PlannerEndpoint<S> {
    /// Opens (or creates) `<prefix>/scene` and `<prefix>/trajectory`.
    pub fn open(prefix: &str) -> Result<Self, BridgeError> {
        let node = NodeBuilder::new()
            .create::<S>()
            .map_err(|e| BridgeError::Setup(format!("creating the iceoryx2 node: {e:?}")))?;
        let scenes = transport::open_subscriber::<_, SceneFrame>(&node, &Topic::Scene.service_name(prefix))?;
        let plans = transport::open_publisher::<_, PlannedTrajectory>(&node, &Topic::Trajectory.service_name(prefix))?;
        Ok(Self {
            node,
            scenes,
            plans,
            frame: SceneFrame::boxed_zeroed(),
            next_seq: 1,
            stats: EndpointStats::default(),
        })
    }

    /// Sleeps `d` through `Node::wait`; true when SIGINT/SIGTERM was received.
    pub fn wait(&self, d: Duration) -> bool {
        match self.node.wait(d) {
            Ok(()) => false,
            Err(NodeWaitFailure::TerminationRequest) => true,
            Err(NodeWaitFailure::Interrupt) => self.node.wait(Duration::ZERO).is_err(),
        }
    }

    /// The newest frame received since the last call, if any (copied out of shared memory).
    /// An invalid newest frame is counted and yields `Ok(None)`.
    pub fn poll(&mut self) -> Result<Option<&SceneFrame>, BridgeError> {
        let mut got = false;
        while let Some(sample) = self.scenes.receive().map_err(|e| BridgeError::Receive(format!("{e:?}")))? {
            *self.frame = *sample.payload();
            got = true;
        }
        if !got {
            return Ok(None);
        }
        self.stats.frames_received += 1;
        if let Err(e) = self.frame.validate() {
            tracing::warn!(seq = self.frame.seq, error = %e, "invalid scene frame; not answered");
            self.stats.invalid_frames += 1;
            return Ok(None);
        }
        Ok(Some(&self.frame))
    }

    /// Stamps `plan` (seq, wall time, scene wait and total time from `received`) and publishes it.
    pub fn answer(
        &mut self,
        mut plan: PlannedTrajectory,
        received: Instant,
        scene_timestamp_us: u64,
    ) -> Result<(), BridgeError> {
        plan.seq = self.next_seq;
        self.next_seq += 1;
        plan.timestamp_us = unix_time_us();
        plan.timing.total_us = duration_us_u32(received.elapsed());
        let received_us = plan.timestamp_us.saturating_sub(plan.timing.total_us as u64);
        plan.timing.scene_wait_us = received_us.saturating_sub(scene_timestamp_us).min(u32::MAX as u64) as u32;
        transport::publish(&self.plans, &plan)?;
        self.stats.answers_sent += 1;
        Ok(())
    }

    /// Serves until SIGINT/SIGTERM: every new valid frame goes to `handler`, whose answer (if
    /// any) is published. After a frame the loop spins for `spin` (`yield_now`) before it falls
    /// back to sleeping `poll_interval` between polls.
    pub fn run(
        &mut self,
        spin: Duration,
        poll_interval: Duration,
        mut handler: impl FnMut(&SceneFrame) -> Option<PlannedTrajectory>,
    ) -> Result<EndpointStats, BridgeError> {
        let mut last_activity = Instant::now();
        loop {
            let received = Instant::now();
            let answer = match self.poll()? {
                Some(frame) => {
                    last_activity = received;
                    let ts = frame.timestamp_us;
                    match handler(frame) {
                        Some(plan) => Some((plan, ts)),
                        None => {
                            self.stats.unanswered += 1;
                            None
                        }
                    }
                }
                None => None,
            };
            if let Some((plan, ts)) = answer {
                self.answer(plan, received, ts)?;
                continue;
            }
            if last_activity.elapsed() < spin {
                std::thread::yield_now();
                // Still check for termination now and then without sleeping.
                if self.wait(Duration::ZERO) {
                    return Ok(self.stats);
                }
            } else if self.wait(poll_interval) {
                return Ok(self.stats);
            }
        }
    }
}
