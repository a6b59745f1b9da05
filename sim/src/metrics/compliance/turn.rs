//! `turn-left` / `turn-right` / `go-straight`: the ego leaves the next junction through a lane of
//! the commanded exit, with no at-fault collision.
//!
//! "The next junction" is the one ahead of the ego's lane when the command comes
//! ([`crate::manoeuvre::next_junction`]); the commanded exits are those of the movement asked
//! for from any lane of that approach. The ego has left through one when its centre is in a lane
//! of an exit roadblock, heading along it (within [`HEADING_TOLERANCE`]).

use super::{Verdict, index_at};
use crate::command::CommandKind;
use crate::manoeuvre::{Movement, lane_of, next_junction};
use crate::map::{Map, RoadblockId};
use crate::state::{EgoState, VehicleParameters};

/// How far ahead of the ego the next junction may be (m).
pub const JUNCTION_LOOKAHEAD: f64 = 250.0;
/// Heading difference to the exit lane that counts as driving along it (rad, 30°).
pub const HEADING_TOLERANCE: f64 = std::f64::consts::PI / 6.0;

/// The exit roadblocks a turn command issued at `t_cmd` asks for (an error says why there are none).
pub fn commanded_exits(map: &Map, ego: &[EgoState], t_cmd: f64, kind: CommandKind) -> Result<Vec<RoadblockId>, String> {
    let movement = Movement::of_command(kind).ok_or_else(|| format!("{kind} is not a turn"))?;
    let start = index_at(ego, t_cmd);
    let first = ego.get(start).ok_or("the run ended before the command")?;
    let center = first.center(&VehicleParameters::PACIFICA);
    let lane = lane_of(map, &center).ok_or("the ego is on no lane at the command")?;
    let junction = next_junction(map, lane, center.point(), JUNCTION_LOOKAHEAD)
        .ok_or_else(|| format!("no junction within {JUNCTION_LOOKAHEAD} m ahead of the command"))?;
    let mut exits: Vec<RoadblockId> = junction.exits_for(movement).map(|e| e.exit_roadblock).collect();
    exits.dedup();
    if exits.is_empty() {
        return Err(format!("the next junction has no {movement:?} exit"));
    }
    Ok(exits)
}

/// Judges a turn command issued at `t_cmd`.
pub fn judge(map: &Map, ego: &[EgoState], t_cmd: f64, kind: CommandKind, at_fault_collision: bool) -> Verdict {
    let exits = match commanded_exits(map, ego, t_cmd, kind) {
        Ok(e) => e,
        Err(e) => return Verdict::fail(e),
    };
    let vp = VehicleParameters::PACIFICA;
    let start = index_at(ego, t_cmd);
    let left = ego[start..].iter().find(|e| {
        let c = e.center(&vp);
        map.lanes_containing(c.point()).into_iter().any(|l| {
            let lane = &map.lanes[l];
            let along = lane.centerline.heading_at(lane.centerline.project(c.point()).s);
            exits.contains(&lane.roadblock) && crate::geometry::wrap_angle(along - c.heading).abs() <= HEADING_TOLERANCE
        })
    });
    let Some(out) = left else {
        return Verdict::fail(format!("did not leave the junction through the commanded exit ({kind})"));
    };
    if at_fault_collision {
        return Verdict::fail("at-fault collision");
    }
    let took = out.time_s - t_cmd;
    Verdict::pass(Some(took), format!("left through the commanded exit {took:.1} s after the command"))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::Pose;
    use crate::scenarios::roads::{ArmSpec, IntersectionSpec, MapBuilder, build_intersection, cross_arms};
    use crate::scenarios::traffic::Path;

    /// A one-lane 4-way junction and the connectors from arm 0.
    fn junction() -> (Map, crate::scenarios::roads::BuiltIntersection) {
        let arms = cross_arms(0.0, None, |_| ArmSpec {
            angle: 0.0,
            lanes_in: 1,
            lanes_out: 1,
            length_in: 80.0,
            length_out: 80.0,
            speed_limit: 10.0,
        });
        let mut b = MapBuilder::new();
        let built = build_intersection(&mut b, &IntersectionSpec { center: [0.0, 0.0], arms });
        (b.indexed_view(), built)
    }

    /// The ego driving a lane chain at 8 m/s from log time 2 s (rear axle states).
    fn drive(map: &Map, lanes: &[usize]) -> Vec<EgoState> {
        let path = Path::new(map, lanes.to_vec());
        let back = VehicleParameters::PACIFICA.rear_axle_to_center();
        (0..200)
            .map(|k| {
                let s = (10.0 + 0.8 * k as f64).min(path.length() - 1.0);
                let p: Pose = path.pose_at(s - back, 0.0);
                EgoState { time_s: 2.0 + 0.1 * k as f64, rear_axle: p, velocity: [8.0, 0.0], ..Default::default() }
            })
            .collect()
    }

    #[test]
    fn the_commanded_exit_complies_and_the_others_do_not() {
        let (map, built) = junction();
        for (movement, kind) in [
            (Movement::Left, CommandKind::TurnLeft),
            (Movement::Right, CommandKind::TurnRight),
            (Movement::Straight, CommandKind::GoStraight),
        ] {
            let c = built.connectors_from(0).find(|c| c.movement == movement).unwrap();
            let ego = drive(&map, &[c.from_lane, c.lane, c.to_lane]);
            for other in [CommandKind::TurnLeft, CommandKind::TurnRight, CommandKind::GoStraight] {
                let v = judge(&map, &ego, 3.0, other, false);
                assert_eq!(v.complied, other == kind, "{movement:?} judged for {other}: {v:?}");
            }
            assert!(!judge(&map, &ego, 3.0, kind, true).complied);
        }
    }

    #[test]
    fn a_missing_exit_or_a_command_inside_the_junction_fails() {
        let (map, built) = junction();
        let c = built.connectors_from(0).find(|c| c.movement == Movement::Left).unwrap();
        let ego = drive(&map, &[c.from_lane, c.lane, c.to_lane]);
        // Issued when the ego is already on the exit lane: no junction ahead.
        let late = ego.iter().find(|e| map.lanes[c.to_lane].contains(e.rear_axle.point())).unwrap().time_s + 2.0;
        assert!(commanded_exits(&map, &ego, late, CommandKind::TurnLeft).is_err());
        assert!(commanded_exits(&map, &ego, 3.0, CommandKind::Stop).is_err());
    }
}
