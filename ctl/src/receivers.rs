//! After `instruct`: whether anything running will turn the command into plans.
//!
//! An acknowledgement says that a process took the command off the queue, not that a plan will
//! follow it. A command changes the trajectory only through the LLM daemon's feature injected
//! by a planner whose injection gates are open, or through the planner's stop guard. The daemons'
//! health messages say who is running and how wide the planner's gates are, so the tool reads
//! them for a moment and warns about what it can see is missing.

use anyhow::{Result, anyhow};
use asyncdriver_protocol::services::Topic;
use asyncdriver_protocol::transport;
use asyncdriver_protocol::{Component, Health, HealthState};
use iceoryx2::node::Node;
use iceoryx2::prelude::ipc;
use std::collections::BTreeMap;
use std::time::{Duration, Instant};

/// The newest valid health message of each component seen within `window`; returns as soon
/// as both daemons have reported.
pub fn newest_health(node: &Node<ipc::Service>, prefix: &str, window: Duration) -> Result<Vec<Health>> {
    let subscriber = transport::open_subscriber::<_, Health>(node, &Topic::Health.service_name(prefix))?;
    let deadline = Instant::now() + window;
    let mut newest: BTreeMap<u32, Health> = BTreeMap::new();
    loop {
        while let Some(sample) = subscriber.receive().map_err(|e| anyhow!("receiving health: {e:?}"))? {
            let h = *sample.payload();
            // An invalid message says nothing trustworthy about its sender.
            if h.validate().is_ok() {
                newest.insert(h.component, h);
            }
        }
        let both = [Component::Planner, Component::LlmDaemon].iter().all(|c| newest.contains_key(&(*c as u32)));
        if both || Instant::now() >= deadline {
            return Ok(newest.into_values().collect());
        }
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// What stands between a command and the plans, from the health messages seen (empty: nothing
/// seen is missing).
pub fn warnings(health: &[Health]) -> Vec<String> {
    let running = |c: Component| {
        health.iter().find(|h| h.component().ok() == Some(c) && h.state().ok() != Some(HealthState::Stopping))
    };
    let mut out = Vec::new();
    match running(Component::Planner) {
        None => out.push("no running planner reported its health: no plan will follow the command".to_string()),
        Some(p) if p.injection_gate <= 0.0 => out.push(
            "the running planner's injection gates are zero (GameFormer alone): the command reaches its plans only \
             through its stop guard, when that is enabled"
                .to_string(),
        ),
        Some(_) => {}
    }
    if running(Component::LlmDaemon).is_none() {
        out.push(
            "no running LLM daemon reported its health: no instruction feature will carry the command".to_string(),
        );
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn health(component: Component, gate: f32) -> Health {
        let mut h = Health::new(component, HealthState::Ok);
        h.injection_gate = gate;
        h
    }

    #[test]
    fn each_missing_link_is_named() {
        assert!(warnings(&[health(Component::Planner, 0.04), health(Component::LlmDaemon, 0.0)]).is_empty());
        let w = warnings(&[health(Component::LlmDaemon, 0.0)]);
        assert_eq!(w.len(), 1);
        assert!(w[0].contains("no running planner"), "{w:?}");
        let w = warnings(&[health(Component::Planner, 0.0), health(Component::LlmDaemon, 0.0)]);
        assert!(w.len() == 1 && w[0].contains("gates are zero"), "{w:?}");
        let w = warnings(&[health(Component::Planner, 0.04)]);
        assert!(w.len() == 1 && w[0].contains("LLM daemon"), "{w:?}");
        // A planner that says it is stopping is not running.
        let stopping = Health::new(Component::Planner, HealthState::Stopping);
        assert_eq!(warnings(&[stopping, health(Component::LlmDaemon, 0.0)]).len(), 1);
        assert_eq!(warnings(&[]).len(), 2);
    }
}
