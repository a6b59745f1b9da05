//! `time_to_collision_within_bound`: the time until the ego would hit a track if both kept their
//! current speed and heading, and whether it stays above 0.95 s throughout.
//!
//! Per step the candidate tracks are those not yet collided with that lie ahead (within 30° of
//! the ego heading), or — while the ego straddles unrelated lanes, is off-lane or has its rear
//! axle in an intersection — that are merely not behind (beyond 150°). At-fault collision steps
//! have TTC 0. A stopped ego (≤ 5 mm/s) or an empty candidate set gives ∞. Otherwise the boxes,
//! elongated over the horizon, pre-select tracks, and the ego (box centre, rear-axle speed along
//! its heading) and the tracks (centre, |v| along their heading) are stepped forward until the
//! first overlap.

use super::no_ego_at_fault_collisions::{BEHIND_ANGLE_DEG, CollisionResult, relative_angle, track_speed};
use super::statistics::{Statistic, StatisticType};
use crate::geometry::{OrientedBox, Pose};
use crate::state::{EgoState, TrackedObject, VehicleParameters};
use serde::{Deserialize, Serialize};
use std::collections::BTreeSet;

/// nuPlan's metric name, also the name of its BOOLEAN statistic.
pub const NAME: &str = "time_to_collision_within_bound";
/// A track within this angle (deg) of the ego heading is ahead of it.
pub const AHEAD_ANGLE_DEG: f64 = 30.0;
/// Ego speed (m/s) at or below which no TTC is computed.
pub const STOPPED_SPEED_THRESHOLD: f64 = 5e-3;

/// Projection parameters (closed-loop values in [`TtcParams::CLOSED_LOOP`]).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct TtcParams {
    /// Projection step (s).
    pub time_step: f64,
    /// Projection horizon (s).
    pub time_horizon: f64,
    /// Smallest acceptable TTC (s).
    pub least_min_ttc: f64,
}

impl TtcParams {
    /// nuPlan's closed-loop configuration: 0.1 s steps over a 3 s horizon, bound 0.95 s.
    pub const CLOSED_LOOP: TtcParams = TtcParams { time_step: 0.1, time_horizon: 3.0, least_min_ttc: 0.95 };
}

impl Default for TtcParams {
    fn default() -> Self {
        Self::CLOSED_LOOP
    }
}

fn is_ahead(ego_rear_axle: &Pose, p: [f64; 2]) -> bool {
    relative_angle(ego_rear_axle, p) < AHEAD_ANGLE_DEG.to_radians()
}

fn is_behind(ego_rear_axle: &Pose, p: [f64; 2]) -> bool {
    relative_angle(ego_rear_axle, p) > BEHIND_ANGLE_DEG.to_radians()
}

/// The box swept by `b` moving `(dx, dy)` per step for the whole horizon: centred half-way,
/// lengthened by the travel (nuPlan's `_get_elongated_box_length`).
fn elongated(b: &OrientedBox, dx: f64, dy: f64, steps: f64) -> OrientedBox {
    let center = Pose::new(b.center.x + steps / 2.0 * dx, b.center.y + steps / 2.0 * dy, b.center.heading);
    OrientedBox::new(center, b.length + (dx * steps).hypot(dy * steps), b.width)
}

/// TTC at one step given its candidate tracks (`_compute_time_to_collision_at_timestamp` after the
/// at-fault check). `None` means no projected collision within the horizon.
pub fn time_to_collision_at(
    ego: &EgoState,
    tracks: &[&TrackedObject],
    vehicle: &VehicleParameters,
    params: &TtcParams,
) -> Option<f64> {
    let speed = ego.speed();
    if tracks.is_empty() || speed <= STOPPED_SPEED_THRESHOLD {
        return None;
    }
    let ego_box = ego.footprint(vehicle);
    let dt = params.time_step;
    let steps = params.time_horizon / dt;
    let (ego_dx, ego_dy) = (ego_box.center.heading.cos() * speed * dt, ego_box.center.heading.sin() * speed * dt);
    let track_d: Vec<(f64, f64)> = tracks
        .iter()
        .map(|t| {
            let v = track_speed(t);
            let h = t.state.center.heading;
            (h.cos() * v * dt, h.sin() * v * dt)
        })
        .collect();
    let ego_swept = elongated(&ego_box, ego_dx, ego_dy, steps);
    let relevant: Vec<usize> = (0..tracks.len())
        .filter(|&i| ego_swept.intersects(&elongated(&tracks[i].footprint(), track_d[i].0, track_d[i].1, steps)))
        .collect();
    if relevant.is_empty() {
        return None;
    }
    // numpy's arange(step, horizon, step): ceil((horizon − step)/step) values, step·(k+1).
    let count = ((params.time_horizon - dt) / dt).ceil().max(0.0) as usize;
    let mut ego_pose = ego_box.center;
    let mut poses: Vec<Pose> = tracks.iter().map(|t| t.state.center).collect();
    for k in 0..count {
        let t = dt + k as f64 * dt;
        ego_pose.x += ego_dx;
        ego_pose.y += ego_dy;
        for (p, d) in poses.iter_mut().zip(&track_d) {
            p.x += d.0;
            p.y += d.1;
        }
        let ego_now = OrientedBox::new(ego_pose, ego_box.length, ego_box.width);
        for &i in &relevant {
            let b = tracks[i].footprint();
            if ego_now.intersects(&OrientedBox::new(poses[i], b.length, b.width)) {
                return Some(t);
            }
        }
    }
    None
}

/// The metric over a history.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TtcResult {
    /// TTC per step (s); ∞ where none was found.
    pub ttc: Vec<f64>,
    /// Smallest per-step TTC (s); ∞ when no collision was ever projected.
    pub min_ttc: f64,
    /// Whether every step's TTC exceeds `least_min_ttc` (strictly).
    pub within_bound: bool,
}

impl TtcResult {
    /// 1 when within bound, else 0.
    pub fn score(&self) -> f64 {
        if self.within_bound { 1.0 } else { 0.0 }
    }

    /// nuPlan's statistic list: MIN TTC, BOOLEAN.
    pub fn statistics(&self) -> Vec<Statistic> {
        vec![
            Statistic::new("min_time_to_collision", StatisticType::Min, self.min_ttc),
            Statistic::boolean(NAME, self.within_bound),
        ]
    }
}

/// TTC per step (`compute_time_to_collision`).
///
/// `ego`, `objects`, `in_common_or_connected`, `rear_axle_in_intersection`: `[n]`;
/// `collisions`: the collision metric's result on the same history.
pub fn time_to_collision(
    ego: &[EgoState],
    objects: &[Vec<TrackedObject>],
    collisions: &CollisionResult,
    in_common_or_connected: &[bool],
    rear_axle_in_intersection: &[bool],
    vehicle: &VehicleParameters,
    params: &TtcParams,
) -> TtcResult {
    let _span = tracing::debug_span!("time_to_collision", steps = ego.len()).entered();
    let at_fault_steps = collisions.at_fault_steps();
    let mut collided: BTreeSet<u32> = BTreeSet::new();
    let mut ttc = vec![f64::INFINITY; ego.len()];
    for (step, (state, objs)) in ego.iter().zip(objects).enumerate() {
        collided.extend(collisions.collisions.iter().filter(|c| c.step == step).map(|c| c.track_id));
        if at_fault_steps.contains(&step) {
            ttc[step] = 0.0;
            continue;
        }
        let lateral_too = !in_common_or_connected.get(step).copied().unwrap_or(false)
            || rear_axle_in_intersection.get(step).copied().unwrap_or(false);
        let candidates: Vec<&TrackedObject> = objs
            .iter()
            .filter(|t| !collided.contains(&t.id))
            .filter(|t| {
                let p = t.state.center.point();
                is_ahead(&state.rear_axle, p) || (lateral_too && !is_behind(&state.rear_axle, p))
            })
            .collect();
        if let Some(t) = time_to_collision_at(state, &candidates, vehicle, params) {
            ttc[step] = t;
        }
    }
    let min_ttc = ttc.iter().copied().fold(f64::INFINITY, f64::min);
    let within_bound = ttc.iter().all(|&t| params.least_min_ttc < t);
    TtcResult { ttc, min_ttc, within_bound }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::metrics::no_ego_at_fault_collisions::no_ego_at_fault_collisions;
    use crate::state::{AgentKind, AgentState};

    const V: VehicleParameters = VehicleParameters::PACIFICA;

    fn ego(speed: f64) -> EgoState {
        EgoState { rear_axle: Pose::new(0.0, 0.0, 0.0), velocity: [speed, 0.0], ..Default::default() }
    }

    fn lead(x: f64, y: f64, speed: f64) -> TrackedObject {
        TrackedObject {
            id: 7,
            kind: AgentKind::Vehicle,
            state: AgentState { center: Pose::new(x, y, 0.0), velocity: [speed, 0.0] },
            length: 4.0,
            width: 2.0,
        }
    }

    fn run(e: EgoState, t: TrackedObject, in_lanes: bool) -> TtcResult {
        let objects = vec![vec![t]];
        let c = no_ego_at_fault_collisions(&[e], &objects, &[in_lanes], &V);
        time_to_collision(&[e], &objects, &c, &[in_lanes], &[false], &V, &TtcParams::CLOSED_LOOP)
    }

    #[test]
    fn closing_on_a_stopped_lead_violates_the_bound() {
        // Gap between the ego front (x = 4.049) and the lead's rear (x = 8): 3.951 m at 10 m/s →
        // first overlap after 0.4 s of 0.1 s steps.
        let r = run(ego(10.0), lead(10.0, 0.0, 0.0), true);
        assert!((r.min_ttc - 0.4).abs() < 1e-9, "{r:?}");
        assert!(!r.within_bound);
        assert_eq!(r.score(), 0.0);
    }

    #[test]
    fn a_far_or_faster_lead_is_fine_and_a_stopped_ego_has_no_ttc() {
        assert!(run(ego(10.0), lead(60.0, 0.0, 0.0), true).within_bound);
        assert!(run(ego(10.0), lead(10.0, 0.0, 20.0), true).min_ttc.is_infinite());
        assert!(run(ego(0.0), lead(10.0, 0.0, 0.0), true).min_ttc.is_infinite());
    }

    #[test]
    fn lateral_tracks_count_only_off_lane() {
        // A track converging from the side (60° off the heading): ignored while in lane.
        let mut t = lead(4.0, 7.0, 5.0);
        t.state.center.heading = -std::f64::consts::FRAC_PI_2;
        t.state.velocity = [0.0, -5.0];
        assert!(run(ego(5.0), t, true).min_ttc.is_infinite());
        assert!(run(ego(5.0), t, false).min_ttc < 3.0);
    }

    #[test]
    fn at_fault_collisions_have_zero_ttc() {
        let r = run(ego(5.0), lead(5.5, 0.0, 0.0), true);
        assert_eq!(r.ttc, vec![0.0]);
    }
}
