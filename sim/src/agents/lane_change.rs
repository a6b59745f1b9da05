//! Discretionary lane changes of traffic-like agents: MOBIL (Kesting, Treiber & Helbing,
//! "General lane-changing model MOBIL for car-following models", 2007) on top of each agent's
//! IDM.
//!
//! A driver changes into a neighbouring lane when its own gain in acceleration, less
//! `politeness` times the loss it imposes on the vehicle that would follow it there, exceeds
//! [`GAIN_THRESHOLD`], and the new follower would not have to brake harder than the driver's
//! `safe_decel`. Impolite drivers (politeness near 0) with a high `safe_decel` accept short
//! gaps: they cut in. The manoeuvre follows a quintic from the current position onto the new
//! lane's centreline over about [`MANOEUVRE_TIME`] seconds of driving.

use super::idm::{IdmLeader, IdmPolicy};
use crate::geometry::{Polyline, Pose};
use crate::map::{LaneId, LaneKind, Map};

/// Acceleration advantage (m/s²) a lane change must bring (MOBIL's Δa_th).
pub const GAIN_THRESHOLD: f64 = 0.2;
/// Time between two lane changes of one driver (s).
pub const COOLDOWN: f64 = 6.0;
/// A driver weighs a lane change every this many simulation steps (every 0.5 s at nuPlan's
/// 10 Hz), not at every step: a human driver's decision rate, and a fifth of the cost.
pub const DECISION_EVERY: u64 = 5;
/// Duration of the manoeuvre at the current speed (s).
pub const MANOEUVRE_TIME: f64 = 3.0;
/// Shortest manoeuvre length (m); a target lane must run on for this plus [`END_MARGIN`].
pub const MIN_MANOEUVRE_LENGTH: f64 = 12.0;
/// No lane change below this speed (m/s).
pub const MIN_SPEED: f64 = 2.0;
/// No lane change closer than this to the end of the driver's lane (m).
pub const END_MARGIN: f64 = 15.0;
/// How far ahead and behind neighbours are looked for (m).
const RANGE: f64 = 80.0;
/// Look-ahead along a road user's heading for its lane membership (s).
const HEADING_PREVIEW: f64 = 2.0;
/// Half the width of a lane (m), for lane membership.
const LANE_HALF_WIDTH: f64 = 1.75;
/// A driver cuts in ahead of the ego only if the ego, as the new follower, would keep this
/// bumper gap (m) or this time gap (s), whichever is longer, and would need to brake no harder
/// than [`EGO_FAIR_DECEL`] (m/s²) by the default driver's IDM. The ego may be a log being
/// replayed, which cannot react: a cut-in that forces it to brake hard is a crash the agent
/// caused, not one the ego should be blamed for.
pub const EGO_MIN_GAP: f64 = 10.0;
/// Time gap (s) the ego must keep behind a driver cutting in; see [`EGO_MIN_GAP`].
pub const EGO_MIN_TIME_GAP: f64 = 1.2;
/// Hardest braking (m/s², positive) a cut-in may impose on the ego; see [`EGO_MIN_GAP`].
pub const EGO_FAIR_DECEL: f64 = 1.0;
/// Nor when the ego, up to `EGO_RANGE` metres behind in the new lane, would close the gap
/// within this time (s).
pub const EGO_MIN_CLOSING_TIME: f64 = 10.0;
const EGO_RANGE: f64 = 150.0;
/// No lane change while a pedestrian or cyclist is in, or heading into, the driver's lane or
/// the target lane up to this far ahead (m): drivers slow down for people on the road rather
/// than swerve around them into the next lane, where they may stop half across it.
pub const VULNERABLE_RANGE: f64 = 50.0;

/// Something on the road, as the lane-change decision sees it.
#[derive(Debug, Clone, Copy)]
pub struct RoadUser {
    /// Box-centre pose (global frame).
    pub pose: Pose,
    /// Speed (m/s).
    pub speed: f64,
    /// Box length (m).
    pub length: f64,
    /// Box width (m).
    pub width: f64,
    /// Whether this is the ego.
    pub is_ego: bool,
    /// A pedestrian or cyclist.
    pub vulnerable: bool,
    /// The IDM of the road user when it is an agent (to judge its braking as a new follower);
    /// `None` for the ego and objects, judged with the default driver.
    pub policy: Option<IdmPolicy>,
}

/// A driver's lane-change character.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LaneChangeStyle {
    /// MOBIL politeness p: weight on the acceleration the change costs (or gains) the followers
    /// in the old and the new lane; 0 is selfish.
    pub politeness: f64,
    /// Hardest braking (m/s², positive) it will impose on a new follower.
    pub safe_decel: f64,
}

/// The leader and follower of a position on a lane: `(gap, speed)` ahead, and
/// `(gap, speed, index)` behind, bumper to bumper.
type Neighbours = (Option<(f64, f64)>, Option<(f64, f64, usize)>);

/// Lane corridors (`lane_corridor`) already built for one map.
#[derive(Debug, Clone, Default)]
pub struct CorridorCache {
    corridors: std::collections::HashMap<LaneId, (Polyline, f64)>,
}

impl CorridorCache {
    fn get(&mut self, map: &Map, lane: LaneId) -> &(Polyline, f64) {
        self.corridors.entry(lane).or_insert_with(|| lane_corridor(map, lane))
    }
}

/// The centreline of `lane` extended by its predecessors and successors (the first of each)
/// to cover [`EGO_RANGE`] either way, and the arc length at which `lane` starts on it.
fn lane_corridor(map: &Map, lane: LaneId) -> (Polyline, f64) {
    let mut back = vec![];
    let mut cur = lane;
    let mut covered = 0.0;
    while covered < EGO_RANGE {
        let Some(&p) = map.lane(cur).predecessors.first() else { break };
        if p == lane || back.contains(&p) {
            break;
        }
        covered += map.lane(p).centerline.length();
        back.push(p);
        cur = p;
    }
    let mut chain: Vec<LaneId> = back.iter().rev().copied().collect();
    chain.push(lane);
    let mut cur = lane;
    let mut covered = 0.0;
    while covered < EGO_RANGE {
        let Some(&n) = map.lane(cur).successors.first() else { break };
        if chain.contains(&n) {
            break;
        }
        covered += map.lane(n).centerline.length();
        chain.push(n);
        cur = n;
    }
    let start: f64 = back.iter().map(|&l| map.lane(l).centerline.length()).sum();
    let mut line = Polyline::default();
    for &l in &chain {
        let c = &map.lane(l).centerline;
        line = if line.is_empty() { c.clone() } else { line.extended(c) };
    }
    (line, start)
}

/// Leader and follower in `lane` (and the lanes before and after it) around arc length `s` of
/// `lane` for a vehicle of length `length`; road users count when their box overlaps the lane.
/// `skip` is the vehicle itself.
fn neighbours_in(
    cache: &mut CorridorCache,
    map: &Map,
    lane: LaneId,
    s: f64,
    length: f64,
    users: &[RoadUser],
    skip: usize,
) -> Neighbours {
    let (line, start) = cache.get(map, lane);
    let s = s + start;
    let here = line.pose_at(s.clamp(0.0, line.length()));
    let mut ahead: Option<(f64, f64)> = None;
    let mut behind: Option<(f64, f64, usize)> = None;
    for (k, u) in users.iter().enumerate() {
        let range = if u.is_ego { EGO_RANGE } else { RANGE };
        if k == skip || u.pose.distance_to(&here) > range {
            continue;
        }
        let p = line.project(u.pose.point());
        // Any overlap with the lane counts: a vehicle halfway through a lane change is in both.
        // So does a vehicle heading into it: where its heading takes it within
        // [`HEADING_PREVIEW`] seconds (the other driver's lateral drift, read like a turn signal).
        let reach = LANE_HALF_WIDTH + u.width / 2.0 - 0.3;
        let ahead_point = u.pose.forward(u.speed * HEADING_PREVIEW).point();
        let drifting_in = line.project(ahead_point).lateral.abs() < reach;
        if (p.lateral.abs() > reach && !drifting_in) || p.s <= 0.0 || p.s >= line.length() {
            continue;
        }
        let gap = (p.s - s).abs() - 0.5 * (length + u.length);
        if p.s > s {
            if ahead.is_none_or(|a| gap < a.0) {
                ahead = Some((gap, u.speed));
            }
        } else if behind.is_none_or(|b| gap < b.0) {
            behind = Some((gap, u.speed, k));
        }
    }
    (ahead, behind)
}

/// Whether a pedestrian or cyclist is in `lane` (or heading into it within
/// [`HEADING_PREVIEW`]) between arc length `s` and [`VULNERABLE_RANGE`] ahead of it.
fn vulnerable_ahead(cache: &mut CorridorCache, map: &Map, lane: LaneId, s: f64, users: &[RoadUser]) -> bool {
    let (line, start) = cache.get(map, lane);
    let s = s + start;
    users.iter().filter(|u| u.vulnerable).any(|u| {
        let reach = LANE_HALF_WIDTH + u.width / 2.0;
        let now = line.project(u.pose.point());
        let then = line.project(u.pose.forward(u.speed * HEADING_PREVIEW).point());
        [now, then].iter().any(|p| p.lateral.abs() < reach && p.s > s - 5.0 && p.s < s + VULNERABLE_RANGE)
    })
}

fn accel(policy: &IdmPolicy, v: f64, leader: Option<(f64, f64)>) -> f64 {
    let leader = leader.map_or(IdmLeader { progress: f64::INFINITY, velocity: v, length_rear: 0.0 }, |(gap, speed)| {
        IdmLeader { progress: gap.max(0.0), velocity: speed, length_rear: 0.0 }
    });
    policy.acceleration(v, &leader)
}

/// The neighbouring lane `me` (index `skip` in `users`, on `lane` at arc length `s`) should move
/// to, if any. `current_accel` is its IDM acceleration behind its present leader; `default`
/// judges the braking of a new follower that is not an agent.
#[allow(clippy::too_many_arguments)]
pub fn choose_lane(
    cache: &mut CorridorCache,
    map: &Map,
    lane: LaneId,
    s: f64,
    me: &RoadUser,
    style: LaneChangeStyle,
    policy: &IdmPolicy,
    current_accel: f64,
    users: &[RoadUser],
    skip: usize,
    default: &IdmPolicy,
) -> Option<LaneId> {
    let l = map.lane(lane);
    if l.kind != LaneKind::Lane || me.speed < MIN_SPEED || l.centerline.length() - s < END_MARGIN {
        return None;
    }
    if vulnerable_ahead(cache, map, lane, s, users) {
        return None;
    }
    let (_, old_follower) = neighbours_in(cache, map, lane, s, me.length, users, skip);
    let mut best: Option<(f64, LaneId)> = None;
    for target in [l.left_neighbor, l.right_neighbor].into_iter().flatten() {
        let t = map.lane(target);
        if t.kind != LaneKind::Lane {
            continue;
        }
        let ts = t.centerline.project(me.pose.point()).s;
        if t.centerline.length() - ts < END_MARGIN + MIN_MANOEUVRE_LENGTH {
            continue;
        }
        if vulnerable_ahead(cache, map, target, ts, users) {
            continue;
        }
        let (new_leader, new_follower) = neighbours_in(cache, map, target, ts, me.length, users, skip);
        // No room beside it now.
        if new_leader.is_some_and(|(gap, _)| gap < 0.5) || new_follower.is_some_and(|(gap, _, _)| gap < 0.5) {
            continue;
        }
        let my_gain = accel(policy, me.speed, new_leader) - current_accel;
        let mut others = 0.0;
        if let Some((gap, speed, k)) = new_follower {
            let fp = users[k].policy.unwrap_or(*default);
            let before = accel(&fp, speed, new_leader.map(|(g, v)| (g + gap + me.length, v)));
            let after = accel(&fp, speed, Some((gap, me.speed)));
            if after < -style.safe_decel {
                continue;
            }
            let closing = speed - me.speed;
            if users[k].is_ego
                && (gap < EGO_MIN_GAP.max(speed * EGO_MIN_TIME_GAP)
                    || after < -EGO_FAIR_DECEL
                    || (closing > 0.0 && gap / closing < EGO_MIN_CLOSING_TIME))
            {
                continue;
            }
            others += after - before;
        }
        if let Some((gap, speed, k)) = old_follower {
            let fp = users[k].policy.unwrap_or(*default);
            let before = accel(&fp, speed, Some((gap, me.speed)));
            let after = accel(&fp, speed, None);
            others += after - before;
        }
        let incentive = my_gain + style.politeness * others;
        if incentive > GAIN_THRESHOLD && best.is_none_or(|b| incentive > b.0) {
            best = Some((incentive, target));
        }
    }
    best.map(|b| b.1)
}

/// The path of a lane change from `pose` (speed `speed`) onto `target`'s centreline: a quintic
/// blend of the lateral offset over the manoeuvre, then the rest of the lane.
pub fn manoeuvre_path(map: &Map, target: LaneId, pose: &Pose, speed: f64) -> Polyline {
    let line = &map.lane(target).centerline;
    let proj = line.project(pose.point());
    let length = (speed * MANOEUVRE_TIME).max(MIN_MANOEUVRE_LENGTH).min(line.length() - proj.s - 1.0).max(1.0);
    let n = 12;
    let mut points = Vec::with_capacity(n + 8);
    for k in 0..=n {
        let tau = k as f64 / n as f64;
        let q = tau * tau * tau * (10.0 - 15.0 * tau + 6.0 * tau * tau);
        let base = line.pose_at(proj.s + tau * length);
        points.push(base.point_to_global([0.0, proj.lateral * (1.0 - q)]));
    }
    let rest = line.substring(proj.s + length, line.length());
    points.extend(rest.points().iter().skip(1).copied());
    Polyline::new(points)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scenario::ScenarioType;

    fn user(pose: Pose, vulnerable: bool) -> RoadUser {
        RoadUser { pose, speed: 0.0, length: 0.6, width: 0.6, is_ego: false, vulnerable, policy: None }
    }

    #[test]
    fn people_on_the_road_ahead_hold_lane_changes_back() {
        let sc = crate::scenarios::generate(ScenarioType::ChangingLane, 1).unwrap();
        let map = &sc.map;
        let ego = sc.ego[sc.t0_index].rear_axle;
        let lane = map.best_lane_for_pose(ego.point(), ego.heading).unwrap();
        let s = map.lane(lane).centerline.project(ego.point()).s;
        let mut cache = CorridorCache::default();
        let at = |ahead: f64, lateral: f64| {
            let (line, start) = lane_corridor(map, lane);
            let base = line.pose_at(start + s + ahead);
            let q = base.point_to_global([0.0, lateral]);
            Pose::new(q[0], q[1], base.heading + std::f64::consts::FRAC_PI_2)
        };
        let mut ahead = |users: &[RoadUser]| vulnerable_ahead(&mut cache, map, lane, s, users);
        assert!(ahead(&[user(at(20.0, 0.0), true)]));
        assert!(!ahead(&[user(at(20.0, 0.0), false)]), "a vehicle is not held to this rule");
        assert!(!ahead(&[user(at(VULNERABLE_RANGE + 10.0, 0.0), true)]));
        assert!(!ahead(&[user(at(-20.0, 0.0), true)]), "behind");
        assert!(!ahead(&[user(at(20.0, 6.0), true)]), "on the sidewalk, standing");
        // Walking towards the lane from the sidewalk: its next 2 s take it in.
        let mut walking = user(at(20.0, -4.0), true);
        walking.speed = 1.5;
        assert!(ahead(&[walking]));
    }
}
