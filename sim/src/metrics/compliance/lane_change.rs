//! `change-lane-left` / `change-lane-right`: the ego's centre in the lane beside (the one beside
//! its lane when the command came, or that lane's successors), heading within 5° of it for 2 s,
//! starting within 10 s of the command, with no at-fault collision.

use super::{Verdict, index_at};
use crate::command::CommandKind;
use crate::manoeuvre::{lane_beside, lane_of, lanes_ahead};
use crate::map::{LaneId, Map};
use crate::state::{EgoState, VehicleParameters};

/// The hold must start within this time of the command (s).
pub const WINDOW_S: f64 = 10.0;
/// How long the ego must stay in the target lane (s).
pub const HOLD_S: f64 = 2.0;
/// Heading difference to the target lane while holding (rad, 5°).
pub const HEADING_TOLERANCE: f64 = 5.0 * std::f64::consts::PI / 180.0;
/// How far down the road the target lane is followed (m).
pub const TARGET_REACH: f64 = 400.0;

/// The target lanes of a lane change issued at `t_cmd` (an error says why there are none).
pub fn target_lanes(map: &Map, ego: &[EgoState], t_cmd: f64, kind: CommandKind) -> Result<Vec<LaneId>, String> {
    let first = ego.get(index_at(ego, t_cmd)).ok_or("the run ended before the command")?;
    let lane = lane_of(map, &first.center(&VehicleParameters::PACIFICA)).ok_or("the ego is on no lane")?;
    let target = lane_beside(map, lane, kind).ok_or_else(|| format!("no lane beside lane {lane} for {kind}"))?;
    Ok(lanes_ahead(map, target, TARGET_REACH))
}

fn in_target(map: &Map, targets: &[LaneId], e: &EgoState) -> bool {
    let c = e.center(&VehicleParameters::PACIFICA);
    targets.iter().any(|&l| {
        let lane = &map.lanes[l];
        lane.contains(c.point()) && {
            let along = lane.centerline.heading_at(lane.centerline.project(c.point()).s);
            crate::geometry::wrap_angle(along - c.heading).abs() <= HEADING_TOLERANCE
        }
    })
}

/// Judges a lane change issued at `t_cmd`.
pub fn judge(map: &Map, ego: &[EgoState], t_cmd: f64, kind: CommandKind, at_fault_collision: bool) -> Verdict {
    let targets = match target_lanes(map, ego, t_cmd, kind) {
        Ok(t) => t,
        Err(e) => return Verdict::fail(e),
    };
    let start = index_at(ego, t_cmd);
    let mut run_start: Option<usize> = None;
    let mut held = None;
    // The longest hold seen (s) and where it began, for the failure reason.
    let mut longest: Option<(f64, f64)> = None;
    for k in start..ego.len() {
        if in_target(map, &targets, &ego[k]) {
            let r = *run_start.get_or_insert(k);
            if ego[r].time_s - t_cmd > WINDOW_S + 1e-9 {
                break;
            }
            let hold = ego[k].time_s - ego[r].time_s;
            if longest.is_none_or(|(h, _)| hold > h) {
                longest = Some((hold, ego[r].time_s - t_cmd));
            }
            if hold >= HOLD_S - 1e-9 {
                held = Some(r);
                break;
            }
        } else {
            run_start = None;
            if ego[k].time_s - t_cmd > WINDOW_S {
                break;
            }
        }
    }
    let Some(r) = held else {
        let seen = match longest {
            Some((h, at)) => format!("; longest {h:.1} s from {at:.1} s"),
            None => "; never".to_string(),
        };
        return Verdict::fail(format!("not in the target lane for {HOLD_S} s within {WINDOW_S} s ({kind}{seen})"));
    };
    if at_fault_collision {
        return Verdict::fail("at-fault collision");
    }
    let took = ego[r].time_s - t_cmd;
    Verdict::pass(Some(took), format!("in the target lane {took:.1} s after the command"))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::{Polyline, Pose};
    use crate::map::{Lane, LaneKind};

    /// Two parallel lanes along +x: 0 on the right (y = 0), 1 on the left (y = 3.5).
    fn road() -> Map {
        let lane = |id: usize, y: f64| {
            let c = Polyline::new(vec![[0.0, y], [400.0, y]]);
            Lane::new(id, LaneKind::Lane, 0, c.clone(), c.offset(1.75), c.offset(-1.75), Some(15.0))
        };
        let mut m = Map::default();
        m.lanes = vec![lane(0, 0.0), lane(1, 3.5)];
        m.lanes[0].left_neighbor = Some(1);
        m.lanes[1].right_neighbor = Some(0);
        m.build_index();
        m
    }

    /// 10 m/s along +x from log time 2 s; the lateral position follows `y(t)`.
    fn drive(y: impl Fn(f64) -> f64) -> Vec<EgoState> {
        let back = VehicleParameters::PACIFICA.rear_axle_to_center();
        (0..150)
            .map(|k| {
                let t = 0.1 * k as f64;
                let (y0, y1) = (y(t), y(t + 0.1));
                let heading = (y1 - y0).atan2(1.0);
                let c = Pose::new(20.0 + 10.0 * t, y0, heading);
                EgoState { time_s: 2.0 + t, rear_axle: c.forward(-back), velocity: [10.0, 0.0], ..Default::default() }
            })
            .collect()
    }

    fn smooth(t: f64, start: f64, duration: f64) -> f64 {
        let u = ((t - start) / duration).clamp(0.0, 1.0);
        3.5 * u * u * u * (10.0 - 15.0 * u + 6.0 * u * u)
    }

    #[test]
    fn a_change_to_the_left_complies_and_staying_does_not() {
        let map = road();
        let ego = drive(|t| smooth(t, 2.0, 4.0));
        let v = judge(&map, &ego, 3.0, CommandKind::ChangeLaneLeft, false);
        assert!(v.complied, "{v:?}");
        let took = v.time_to_comply_s.unwrap();
        assert!(took > 2.0 && took < 5.0, "{took}");
        assert!(!judge(&map, &ego, 3.0, CommandKind::ChangeLaneLeft, true).complied);
        // No lane to the right of lane 0.
        let v = judge(&map, &ego, 3.0, CommandKind::ChangeLaneRight, false);
        assert!(!v.complied && v.reason.contains("no lane beside"), "{v:?}");
        let stay = drive(|_| 0.0);
        assert!(!judge(&map, &stay, 3.0, CommandKind::ChangeLaneLeft, false).complied);
    }

    #[test]
    fn too_late_or_too_short_fails() {
        let map = road();
        // Starts 11 s after the command.
        let late = drive(|t| smooth(t, 12.0, 1.0));
        assert!(!judge(&map, &late, 2.0, CommandKind::ChangeLaneLeft, false).complied);
        // Crosses over and heads back before 2 s in the lane.
        let back = drive(|t| smooth(t, 2.0, 3.0) - smooth(t, 5.0, 3.0));
        assert!(!judge(&map, &back, 3.0, CommandKind::ChangeLaneLeft, false).complied);
    }
}
