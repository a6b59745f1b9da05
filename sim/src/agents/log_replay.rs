//! Open-loop replay of logged objects.
//!
//! In reactive mode nuPlan replays pedestrians and static objects from the log
//! (`open_loop_detections_types`: PEDESTRIAN, BARRIER, CZONE_SIGN, TRAFFIC_CONE,
//! GENERIC_OBJECT); vehicles become IDM agents and bicycles are in neither list, so they vanish
//! from reactive simulations. We keep that quirk so scores stay comparable with nuPlan's.
//! In non-reactive mode every logged object is replayed.

use crate::scenario::Scenario;
use crate::state::{AgentKind, TrackedObject};

/// Kinds replayed from the log in reactive mode.
pub fn is_open_loop_kind(kind: AgentKind) -> bool {
    kind == AgentKind::Pedestrian || kind.is_static_object()
}

/// Objects of the open-loop kinds observed at a log step.
pub fn open_loop_objects(scenario: &Scenario, step: usize) -> Vec<TrackedObject> {
    scenario.agents.iter().filter(|a| is_open_loop_kind(a.kind)).filter_map(|a| a.object_at(step)).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bicycles_and_vehicles_are_not_open_loop() {
        assert!(is_open_loop_kind(AgentKind::Pedestrian));
        assert!(is_open_loop_kind(AgentKind::TrafficCone));
        assert!(is_open_loop_kind(AgentKind::GenericObject));
        assert!(!is_open_loop_kind(AgentKind::Vehicle));
        assert!(!is_open_loop_kind(AgentKind::Bicycle));
    }
}
