//! Where a manoeuvre command leads on the map: the exits of the next junction ahead and the lane
//! beside the ego's.
//!
//! The instructed expert, the judges and the rule anchor all ask these functions, so that a
//! `turn-left` means the same exit to each of them. Movements are classified from the map alone
//! (the heading change across a connector), so the same code serves generated and imported maps.

use crate::command::CommandKind;
use crate::geometry::{Pose, wrap_angle};
use crate::map::{LaneId, Map, RoadblockId};
use std::collections::VecDeque;
use std::f64::consts::PI;

/// What a connector does, from its heading change.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Movement {
    /// Heading change between +45° and +135°.
    Left,
    /// |heading change| below 30°.
    Straight,
    /// Heading change between −45° and −135°.
    Right,
}

impl Movement {
    /// The movement a turn command asks for.
    pub fn of_command(kind: CommandKind) -> Option<Self> {
        match kind {
            CommandKind::TurnLeft => Some(Movement::Left),
            CommandKind::TurnRight => Some(Movement::Right),
            CommandKind::GoStraight => Some(Movement::Straight),
            _ => None,
        }
    }

    /// Heading change `delta` (rad, positive left): straight within 30°, a turn between 45° and
    /// 135°, anything else (a U-turn, a slip) none of the three.
    pub fn of_heading_change(delta: f64) -> Option<Self> {
        let d = wrap_angle(delta);
        if d.abs() < PI / 6.0 {
            Some(Movement::Straight)
        } else if d > PI / 4.0 && d < 3.0 * PI / 4.0 {
            Some(Movement::Left)
        } else if d < -PI / 4.0 && d > -3.0 * PI / 4.0 {
            Some(Movement::Right)
        } else {
            None
        }
    }
}

/// One way out of a junction.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct JunctionExit {
    /// What the connector does.
    pub movement: Movement,
    /// The lane the connector starts from (a lane of the approach roadblock).
    pub from_lane: LaneId,
    /// The lane connector through the junction.
    pub connector: LaneId,
    /// The lane after the connector and its roadblock.
    pub exit_lane: LaneId,
    /// The roadblock of `exit_lane`.
    pub exit_roadblock: RoadblockId,
}

/// The next junction ahead of a lane.
#[derive(Debug, Clone, PartialEq)]
pub struct NextJunction {
    /// The approach lanes' roadblock (the one whose lanes lead into connectors).
    pub approach_roadblock: RoadblockId,
    /// The lane of the ego's own chain that ends at the junction.
    pub approach_lane: LaneId,
    /// Distance from the query point to the end of `approach_lane` (m).
    pub distance: f64,
    /// Every exit from any lane of the approach roadblock.
    pub exits: Vec<JunctionExit>,
}

impl NextJunction {
    /// Exits of `movement`.
    pub fn exits_for(&self, movement: Movement) -> impl Iterator<Item = &JunctionExit> {
        self.exits.iter().filter(move |e| e.movement == movement)
    }

    /// Exits of `movement` that start from the approach lane itself (no lane change needed).
    pub fn exits_from_lane(&self, movement: Movement) -> impl Iterator<Item = &JunctionExit> {
        self.exits_for(movement).filter(|e| e.from_lane == self.approach_lane)
    }
}

fn connector_movement(map: &Map, lane: LaneId) -> Option<Movement> {
    let c = &map.lanes[lane].centerline;
    if c.len() < 2 {
        return None;
    }
    Movement::of_heading_change(c.heading_at(c.length()) - c.heading_at(0.0))
}

/// The junction ahead of `lane` (from position `p` on it), following the lane chain through
/// non-connector successors for at most `max_distance` metres. `None` when `lane` is itself a
/// connector (already in a junction) or no junction is that close.
pub fn next_junction(map: &Map, lane: LaneId, p: [f64; 2], max_distance: f64) -> Option<NextJunction> {
    if map.lanes[lane].is_connector() {
        return None;
    }
    let first = &map.lanes[lane].centerline;
    let mut distance = first.length() - first.project(p).s;
    let mut current = lane;
    for _ in 0..64 {
        let here = &map.lanes[current];
        let connectors: Vec<LaneId> =
            here.successors.iter().copied().filter(|&l| map.lanes[l].is_connector()).collect();
        if !connectors.is_empty() {
            if distance > max_distance {
                return None;
            }
            let approach_roadblock = here.roadblock;
            let mut exits = Vec::new();
            for &from_lane in &map.roadblocks[approach_roadblock].lanes {
                for &connector in &map.lanes[from_lane].successors {
                    if !map.lanes[connector].is_connector() {
                        continue;
                    }
                    let Some(movement) = connector_movement(map, connector) else { continue };
                    for &exit_lane in &map.lanes[connector].successors {
                        exits.push(JunctionExit {
                            movement,
                            from_lane,
                            connector,
                            exit_lane,
                            exit_roadblock: map.lanes[exit_lane].roadblock,
                        });
                    }
                }
            }
            return Some(NextJunction { approach_roadblock, approach_lane: current, distance, exits });
        }
        let next = here.successors.first().copied()?;
        if distance > max_distance {
            return None;
        }
        distance += map.lanes[next].centerline.length();
        current = next;
    }
    None
}

/// The lane a pose is in: the best lane for its position and heading.
pub fn lane_of(map: &Map, pose: &Pose) -> Option<LaneId> {
    map.best_lane_for_pose(pose.point(), pose.heading)
}

/// The lane beside `lane` on the commanded side, `None` when there is none.
pub fn lane_beside(map: &Map, lane: LaneId, kind: CommandKind) -> Option<LaneId> {
    match kind {
        CommandKind::ChangeLaneLeft => map.lanes[lane].left_neighbor,
        CommandKind::ChangeLaneRight => map.lanes[lane].right_neighbor,
        _ => None,
    }
}

/// `lane` and every lane reachable from it through successors within `max_distance` metres of
/// its start (the target of a lane change further down the road).
pub fn lanes_ahead(map: &Map, lane: LaneId, max_distance: f64) -> Vec<LaneId> {
    let mut out = vec![lane];
    let mut queue = VecDeque::from([(lane, 0.0)]);
    while let Some((l, start)) = queue.pop_front() {
        let end = start + map.lanes[l].centerline.length();
        if end > max_distance {
            continue;
        }
        for &s in &map.lanes[l].successors {
            if !out.contains(&s) {
                out.push(s);
                queue.push_back((s, end));
            }
        }
    }
    out
}

/// The chain of lanes beside `lanes` on one side (`None` where a lane has no neighbour there).
pub fn chain_beside(map: &Map, lanes: &[LaneId], kind: CommandKind) -> Vec<Option<LaneId>> {
    lanes.iter().map(|&l| lane_beside(map, l, kind)).collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scenarios::roads::{ArmSpec, IntersectionSpec, MapBuilder, build_intersection, cross_arms};

    fn four_way(lanes_in: usize) -> Map {
        let arms = cross_arms(0.3, None, |_| ArmSpec {
            angle: 0.0,
            lanes_in,
            lanes_out: 1,
            length_in: 100.0,
            length_out: 100.0,
            speed_limit: 10.0,
        });
        let mut b = MapBuilder::new();
        build_intersection(&mut b, &IntersectionSpec { center: [0.0, 0.0], arms });
        b.indexed_view()
    }

    #[test]
    fn a_four_way_junction_has_three_exits_from_a_single_lane() {
        let map = four_way(1);
        let approach = map.lanes.iter().find(|l| !l.is_connector() && !l.successors.is_empty()).unwrap();
        let p = approach.centerline.point_at(10.0);
        let j = next_junction(&map, approach.id, p, 200.0).unwrap();
        assert_eq!(j.approach_lane, approach.id);
        assert!((j.distance - (approach.centerline.length() - 10.0)).abs() < 1e-6);
        for m in [Movement::Left, Movement::Straight, Movement::Right] {
            assert_eq!(j.exits_from_lane(m).count(), 1, "{m:?}");
        }
        let exits: Vec<RoadblockId> = j.exits.iter().map(|e| e.exit_roadblock).collect();
        assert_eq!(exits.len(), 3);
        assert!(exits.iter().all(|&r| r != approach.roadblock));
        // Too far away, or already inside the junction: none.
        assert!(next_junction(&map, approach.id, p, 20.0).is_none());
        let connector = j.exits[0].connector;
        assert!(next_junction(&map, connector, map.lanes[connector].centerline.point_at(1.0), 200.0).is_none());
    }

    #[test]
    fn turns_leave_only_from_the_outer_lanes() {
        let map = four_way(2);
        let approach = map.lanes.iter().find(|l| !l.is_connector() && l.right_neighbor.is_some()).unwrap();
        let j = next_junction(&map, approach.id, approach.centerline.point_at(5.0), 200.0).unwrap();
        // The left lane turns left and goes straight; the right lane's right turn is not its own.
        assert_eq!(j.exits_from_lane(Movement::Left).count(), 1);
        assert_eq!(j.exits_from_lane(Movement::Right).count(), 0);
        assert_eq!(j.exits_for(Movement::Right).count(), 1);
        assert_eq!(lane_beside(&map, approach.id, CommandKind::ChangeLaneRight), approach.right_neighbor);
        assert_eq!(lane_beside(&map, approach.id, CommandKind::ChangeLaneLeft), None);
        // The lane, its two connectors and their exit lanes.
        assert_eq!(lanes_ahead(&map, approach.id, 1e6).len(), 5);
    }

    #[test]
    fn heading_changes_classify() {
        assert_eq!(Movement::of_heading_change(0.1), Some(Movement::Straight));
        assert_eq!(Movement::of_heading_change(PI / 2.0), Some(Movement::Left));
        assert_eq!(Movement::of_heading_change(-PI / 2.0), Some(Movement::Right));
        assert_eq!(Movement::of_heading_change(PI), None);
        assert_eq!(Movement::of_heading_change(0.65), None);
        assert_eq!(Movement::of_command(CommandKind::GoStraight), Some(Movement::Straight));
        assert_eq!(Movement::of_command(CommandKind::Stop), None);
    }
}
