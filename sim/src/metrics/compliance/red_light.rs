//! Red-light violations: the ego's front bumper enters a signalised connector of its route while
//! that connector's light is red.
//!
//! Only connectors of the route's roadblocks count: inside a junction the ego crosses the polygons
//! of the crossing directions' connectors, whose lights are red while its own is green. A car whose
//! front crossed the line on yellow is not counted when the light turns red behind it.

use crate::map::{LaneId, Map, RoadblockId};
use crate::state::{EgoState, SignalState, VehicleParameters};

/// `(sample, connector)` of every entry on red; `lights[k]` are the light states at sample `k`.
pub fn violations(
    map: &Map,
    route: &[RoadblockId],
    ego: &[EgoState],
    vehicle: &VehicleParameters,
    lights: &[&[(LaneId, SignalState)]],
) -> Vec<(usize, LaneId)> {
    let signalised_at = |k: usize| -> Vec<LaneId> {
        let p = ego[k].rear_axle.forward(vehicle.front_length).point();
        map.lanes
            .iter()
            .filter(|l| l.signalized && route.contains(&l.roadblock) && l.contains(p))
            .map(|l| l.id)
            .collect()
    };
    let mut out = Vec::new();
    let mut before = if ego.is_empty() { vec![] } else { signalised_at(0) };
    for k in 1..ego.len() {
        let now = signalised_at(k);
        for &lane in now.iter().filter(|l| !before.contains(l)) {
            let red = lights.get(k).is_some_and(|ls| ls.iter().any(|&(l, s)| l == lane && s == SignalState::Red));
            if red {
                out.push((k, lane));
            }
        }
        before = now;
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::{Polyline, Pose};
    use crate::map::{Lane, LaneKind};

    /// A lane 0..50 m and a signalised connector 50..70 m along +x.
    fn map() -> Map {
        let lane = |id: usize, kind: LaneKind, x0: f64, x1: f64| {
            let c = Polyline::new(vec![[x0, 0.0], [x1, 0.0]]);
            Lane::new(id, kind, id, c.clone(), c.offset(1.75), c.offset(-1.75), Some(10.0))
        };
        let mut m = Map::default();
        m.lanes = vec![lane(0, LaneKind::Lane, 0.0, 50.0), lane(1, LaneKind::Connector, 50.0, 70.0)];
        m.lanes[1].signalized = true;
        m.build_index();
        m
    }

    fn at(x: f64) -> EgoState {
        EgoState { rear_axle: Pose::new(x, 0.0, 0.0), ..Default::default() }
    }

    #[test]
    fn entering_on_red_counts_and_on_green_does_not() {
        let m = map();
        let red = [(1usize, SignalState::Red)];
        let green = [(1usize, SignalState::Green)];
        let all_red: Vec<&[(LaneId, SignalState)]> = vec![&red; 4];
        let v = VehicleParameters::PACIFICA;
        let route = [0, 1];
        // The front bumper is `front_length` ahead of the rear axle.
        let ego: Vec<EgoState> = [45.0, 48.0, 51.0, 55.0].into_iter().map(|x| at(x - v.front_length)).collect();
        assert_eq!(violations(&m, &route, &ego, &v, &all_red), vec![(2, 1)]);
        let all_green: Vec<&[(LaneId, SignalState)]> = vec![&green; 4];
        assert!(violations(&m, &route, &ego, &v, &all_green).is_empty());
        // A connector off the route (a crossing direction) does not count.
        assert!(violations(&m, &[0], &ego, &v, &all_red).is_empty());
        // Stopped before the connector on red: nothing.
        let waiting: Vec<EgoState> = [45.0, 48.0, 49.0, 49.0].into_iter().map(|x| at(x - v.front_length)).collect();
        assert!(violations(&m, &route, &waiting, &v, &all_red).is_empty());
        // Front over the line on yellow, red afterwards: nothing.
        let yellow = [(1usize, SignalState::Yellow)];
        let turning: Vec<&[(LaneId, SignalState)]> = vec![&green, &green, &yellow, &red];
        assert!(violations(&m, &route, &ego, &v, &turning).is_empty());
    }
}
