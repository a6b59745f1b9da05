//! Occluded observation: the objects a sensor on the ego can see.
//!
//! nuPlan hands planners every tracked object, seen or not; with occlusion switched on
//! ([`crate::simulation::SimulationConfig::occlusion`]) a planner sees only objects to which
//! some line of sight from the ego's centre is clear of other occluding boxes. Vehicles and
//! barriers, construction signs and generic objects occlude; pedestrians, cyclists and traffic
//! cones are seen over but do not hide what is behind them. An object counts as visible when
//! its centre or any of its corners (pulled 10 % towards the centre) is in sight. The metrics
//! keep judging against every object: occlusion changes what the planner knows, not the world.

use crate::geometry::OrientedBox;
use crate::state::{AgentKind, TrackedObject};

/// Whether objects of this kind hide what is behind them.
pub fn occludes(kind: AgentKind) -> bool {
    matches!(kind, AgentKind::Vehicle | AgentKind::Barrier | AgentKind::CzoneSign | AgentKind::GenericObject)
}

/// The objects visible from `sensor` (the ego's centre), in their given order.
pub fn visible_objects(sensor: [f64; 2], objects: &[TrackedObject]) -> Vec<TrackedObject> {
    let _span = tracing::trace_span!("occlusion", objects = objects.len()).entered();
    let boxes: Vec<OrientedBox> = objects.iter().map(|o| o.footprint()).collect();
    let occluders: Vec<usize> = (0..objects.len()).filter(|&i| occludes(objects[i].kind)).collect();
    objects
        .iter()
        .enumerate()
        .filter(|(i, _)| {
            let b = &boxes[*i];
            let c = b.center.point();
            let mut targets = vec![c];
            targets.extend(b.corners().iter().map(|p| [c[0] + 0.9 * (p[0] - c[0]), c[1] + 0.9 * (p[1] - c[1])]));
            targets.iter().any(|&t| {
                occluders.iter().filter(|&&j| j != *i).all(|&j| {
                    // Occluders that contain the sensor (overlapping the ego) hide nothing.
                    boxes[j].contains_point(sensor) || !boxes[j].intersects_segment(sensor, t)
                })
            })
        })
        .map(|(_, o)| *o)
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::Pose;
    use crate::state::AgentState;

    fn object(id: u32, kind: AgentKind, x: f64, y: f64, length: f64, width: f64) -> TrackedObject {
        TrackedObject {
            id,
            kind,
            state: AgentState { center: Pose::new(x, y, 0.0), velocity: [0.0, 0.0] },
            length,
            width,
        }
    }

    #[test]
    fn clipping_finds_crossings_and_misses() {
        let b = OrientedBox::new(Pose::new(5.0, 0.0, 0.3), 4.0, 2.0);
        assert!(b.intersects_segment([0.0, 0.0], [10.0, 0.0]));
        assert!(!b.intersects_segment([0.0, 5.0], [10.0, 5.0]));
        assert!(!b.intersects_segment([0.0, 0.0], [2.0, 0.0]));
        assert!(b.intersects_segment([4.0, 0.0], [4.5, 0.1]));
    }

    #[test]
    fn a_pedestrian_behind_a_van_is_hidden_and_a_cone_hides_nothing() {
        let van = object(1, AgentKind::Vehicle, 10.0, 0.0, 5.5, 2.1);
        let ped = object(2, AgentKind::Pedestrian, 14.0, 0.0, 0.6, 0.6);
        let cone = object(3, AgentKind::TrafficCone, 20.0, 5.0, 0.4, 0.4);
        let far = object(4, AgentKind::Vehicle, 30.0, 5.0, 4.5, 1.9);
        let seen = visible_objects([0.0, 0.0], &[van, ped, cone, far]);
        let ids: Vec<u32> = seen.iter().map(|o| o.id).collect();
        assert_eq!(ids, vec![1, 3, 4]);
        // Beside the van it is in sight.
        let stepped_out = object(2, AgentKind::Pedestrian, 14.0, 2.5, 0.6, 0.6);
        assert_eq!(visible_objects([0.0, 0.0], &[van, stepped_out]).len(), 2);
    }
}
