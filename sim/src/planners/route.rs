//! The lane path along the mission route that the rule-based planners drive.
//!
//! Choices (nuPlan's `IDMPlanner._breadth_first_search`, made a little more forgiving):
//! - start lane: a lane or connector of any route roadblock whose area contains the ego centre,
//!   smallest heading error first (nuPlan looks only at the first two roadblocks and takes the
//!   first containing lane); if none contains it, the route lane nearest to the centre;
//! - then a breadth-first search along successor links that move to the next roadblock of the
//!   route, until a lane of the last route roadblock is reached; when the route cannot be
//!   completed (a lane change would be needed), the deepest lane sequence found is used;
//! - the path is the concatenation of the chosen lanes' baselines.

use crate::geometry::{Polyline, Pose, wrap_angle};
use crate::map::{LaneId, Map, RoadblockId};
use std::collections::VecDeque;

/// The lane the ego starts on and its index in the route.
fn start_lane(map: &Map, route_roadblocks: &[RoadblockId], ego: &Pose) -> Option<(LaneId, usize)> {
    let p = ego.point();
    let route_lanes = || {
        route_roadblocks
            .iter()
            .enumerate()
            .filter(|(_, rb)| **rb < map.roadblocks.len())
            .flat_map(|(i, &rb)| map.roadblock(rb).lanes.iter().map(move |&l| (l, i)))
    };
    let heading_error = |l: LaneId| {
        let line = &map.lane(l).centerline;
        wrap_angle(line.heading_at(line.project(p).s) - ego.heading).abs()
    };
    let containing = route_lanes()
        .filter(|&(l, _)| map.lane(l).contains(p))
        .min_by(|a, b| heading_error(a.0).total_cmp(&heading_error(b.0)).then(a.1.cmp(&b.1)));
    containing
        .or_else(|| route_lanes().min_by(|a, b| map.lane(a.0).distance_to(p).total_cmp(&map.lane(b.0).distance_to(p))))
}

/// Lanes from the ego's lane to the end of the route (or as far as successor links allow).
pub fn route_lanes(map: &Map, route_roadblocks: &[RoadblockId], ego: &Pose) -> Option<Vec<LaneId>> {
    let (start, start_index) = start_lane(map, route_roadblocks, ego)?;
    // Breadth-first over (lane, route index); parents rebuild the sequence.
    let mut nodes: Vec<(LaneId, usize, Option<usize>)> = vec![(start, start_index, None)];
    let mut queue = VecDeque::from([0usize]);
    let mut deepest = 0usize;
    let mut seen = vec![start];
    while let Some(n) = queue.pop_front() {
        let (lane, index, _) = nodes[n];
        if index > nodes[deepest].1 {
            deepest = n;
        }
        if index + 1 == route_roadblocks.len() {
            deepest = n;
            break;
        }
        let next_block = route_roadblocks[index + 1];
        for &s in &map.lane(lane).successors {
            if map.lane(s).roadblock == next_block && !seen.contains(&s) {
                seen.push(s);
                nodes.push((s, index + 1, Some(n)));
                queue.push_back(nodes.len() - 1);
            }
        }
    }
    let mut lanes = Vec::new();
    let mut cur = Some(deepest);
    while let Some(n) = cur {
        lanes.push(nodes[n].0);
        cur = nodes[n].2;
    }
    lanes.reverse();
    Some(lanes)
}

/// The concatenated baselines of [`route_lanes`].
pub fn route_centerline(map: &Map, route_roadblocks: &[RoadblockId], ego: &Pose) -> Option<Polyline> {
    let lanes = route_lanes(map, route_roadblocks, ego)?;
    let points: Vec<[f64; 2]> = lanes.iter().flat_map(|&l| map.lane(l).centerline.points().iter().copied()).collect();
    Some(Polyline::new(points))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::agents::idm::tests::straight_road;

    #[test]
    fn follows_the_route_to_its_end() {
        let map = straight_road();
        let lanes = route_lanes(&map, &[0, 1, 2], &Pose::new(30.0, 0.2, 0.0));
        assert_eq!(lanes, Some(vec![0, 1, 2]));
        let line = route_centerline(&map, &[0, 1, 2], &Pose::new(30.0, 0.2, 0.0)).unwrap_or_default();
        assert!((line.length() - 200.0).abs() < 1e-9);
        // Starting on the connector skips the first roadblock.
        assert_eq!(route_lanes(&map, &[0, 1, 2], &Pose::new(105.0, 0.0, 0.0)), Some(vec![1, 2]));
        // A route that stops early gives the lanes up to its end.
        assert_eq!(route_lanes(&map, &[0, 1], &Pose::new(30.0, 0.0, 0.0)), Some(vec![0, 1]));
        assert_eq!(route_lanes(&map, &[], &Pose::new(30.0, 0.0, 0.0)), None);
    }
}
