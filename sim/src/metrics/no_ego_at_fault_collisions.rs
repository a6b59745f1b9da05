//! `no_ego_at_fault_collisions`: collisions the ego could have avoided, and the score they cost.
//!
//! A track collides at most once (later overlaps with it are ignored). Each collision is
//! classified from the ego's and the track's state at its first step; front-bumper collisions,
//! collisions with stopped tracks, and lateral collisions while the ego straddles unrelated lanes
//! (or is off-lane) are at fault. The score multiplies, per object class, `max(0, 1 − n/(thr+1))`
//! with thresholds 0 (VRUs), 0 (vehicles) and 1 (static objects).

use super::statistics::{Statistic, StatisticType, mean};
use crate::geometry::Pose;
use crate::state::{AgentKind, EgoState, TrackedObject, VehicleParameters};
use serde::{Deserialize, Serialize};
use std::collections::BTreeSet;

/// nuPlan's metric name, also the name of its BOOLEAN statistic.
pub const NAME: &str = "no_ego_at_fault_collisions";
/// Speed (m/s) at or below which the ego or a track counts as stopped.
pub const STOPPED_SPEED_THRESHOLD: f64 = 5e-2;
/// A track whose centre lies more than this angle (deg) off the ego heading is behind it.
pub const BEHIND_ANGLE_DEG: f64 = 150.0;
/// Threshold `thr` for VRUs: `n` at-fault collisions of a class score `max(0, 1 − n/(thr+1))`,
/// so one VRU collision zeroes the score.
pub const MAX_VIOLATIONS_VRU: usize = 0;
/// Threshold `thr` for vehicles (see [`MAX_VIOLATIONS_VRU`]): one collision zeroes the score.
pub const MAX_VIOLATIONS_VEHICLE: usize = 0;
/// Threshold `thr` for static objects: one collision halves the score, two zero it.
pub const MAX_VIOLATIONS_OBJECT: usize = 1;
/// Both masses (kg) of nuPlan's collision-energy proxy.
const EGO_MASS: f64 = 2000.0;
const AGENT_MASS: f64 = 2000.0;

/// nuPlan's `CollisionType`, decided from the states at the first contact in the order listed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum CollisionType {
    /// The ego was stopped (speed ≤ [`STOPPED_SPEED_THRESHOLD`]); never at fault.
    StoppedEgo,
    /// The ego moved and the track was a static object or a stopped agent; at fault.
    StoppedTrack,
    /// Both moved and the track touches the ego's front bumper (front-left to front-right corner);
    /// at fault.
    ActiveFront,
    /// Both moved and the track centre lies behind the ego (more than [`BEHIND_ANGLE_DEG`] off its
    /// heading); not at fault.
    ActiveRear,
    /// Both moved, any other contact; at fault only while the ego's corners are not in common or
    /// connected lane objects.
    ActiveLateral,
}

/// The three object classes the score distinguishes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum CollisionClass {
    /// Pedestrians and cyclists.
    Vru,
    /// Cars, trucks and buses.
    Vehicle,
    /// Static objects (barriers, cones, signs, generic objects).
    Object,
}

impl CollisionClass {
    /// The class an agent kind is scored in.
    pub fn of(kind: AgentKind) -> Self {
        if kind.is_vru() {
            CollisionClass::Vru
        } else if kind == AgentKind::Vehicle {
            CollisionClass::Vehicle
        } else {
            CollisionClass::Object
        }
    }
}

/// One first contact between the ego and a track.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Collision {
    /// History sample index.
    pub step: usize,
    /// Id of the track hit.
    pub track_id: u32,
    /// Kind of the track hit.
    pub kind: AgentKind,
    /// Classification at the first contact.
    pub collision_type: CollisionType,
    /// nuPlan's ego Δv proxy (m/s).
    pub ego_delta_v: f64,
    /// Whether the collision counts against the ego (see [`CollisionType`]).
    pub at_fault: bool,
}

/// Angle (rad) between `from`'s heading and the direction to `to`, in [0, π]; NaN when the two
/// positions coincide (nuPlan divides by the zero distance, and NaN compares false everywhere).
pub fn relative_angle(from: &Pose, to: [f64; 2]) -> f64 {
    let dx = to[0] - from.x;
    let dy = to[1] - from.y;
    let norm = dx.hypot(dy);
    let dot = (from.heading.cos() * dx + from.heading.sin() * dy) / norm;
    // numpy's arccos returns NaN just outside [−1, 1] as well; keep that.
    dot.acos()
}

/// Whether the track centre lies more than [`BEHIND_ANGLE_DEG`] off the ego's heading, seen
/// from the rear axle (false when the two positions coincide).
pub fn is_agent_behind(ego_rear_axle: &Pose, track_center: [f64; 2]) -> bool {
    relative_angle(ego_rear_axle, track_center) > BEHIND_ANGLE_DEG.to_radians()
}

/// nuPlan's tracked-object speed: the velocity magnitude for agents, 0 for static objects.
pub fn track_speed(track: &TrackedObject) -> f64 {
    if track.kind.is_agent() { track.speed() } else { 0.0 }
}

/// `ego_delta_v_collision`: mass ratio × |v_ego − v_track| by the law of cosines, using the
/// rear-axle heading against the track heading.
pub fn ego_delta_v(ego: &EgoState, track: &TrackedObject) -> f64 {
    let ratio = AGENT_MASS / (AGENT_MASS + EGO_MASS);
    let ve = ego.speed();
    let vt = track_speed(track);
    let cos = (ego.rear_axle.heading - track.state.center.heading).cos();
    ratio * (ve * ve + vt * vt - 2.0 * ve * vt * cos).sqrt()
}

/// Classifies a collision (`_get_collision_type`).
pub fn collision_type(ego: &EgoState, track: &TrackedObject, vehicle: &VehicleParameters) -> CollisionType {
    if ego.speed() <= STOPPED_SPEED_THRESHOLD {
        return CollisionType::StoppedEgo;
    }
    if !track.kind.is_agent() || track.speed() <= STOPPED_SPEED_THRESHOLD {
        return CollisionType::StoppedTrack;
    }
    if is_agent_behind(&ego.rear_axle, track.state.center.point()) {
        return CollisionType::ActiveRear;
    }
    let [front_left, front_right, _, _] = ego.footprint(vehicle).corners();
    if track.footprint().intersects_segment(front_left, front_right) {
        CollisionType::ActiveFront
    } else {
        CollisionType::ActiveLateral
    }
}

/// Finds and classifies every first contact (`find_new_collisions` + `classify_at_fault_collisions`).
///
/// `ego`: `[n]` states; `objects`: `[n]` object lists; `in_common_or_connected`: `[n]` whether the
/// ego's corners lie in common or connected lane objects (decides lateral collisions).
pub fn find_collisions(
    ego: &[EgoState],
    objects: &[Vec<TrackedObject>],
    in_common_or_connected: &[bool],
    vehicle: &VehicleParameters,
) -> Vec<Collision> {
    let _span = tracing::debug_span!("find_collisions", steps = ego.len()).entered();
    let mut collided: BTreeSet<u32> = BTreeSet::new();
    let mut out = Vec::new();
    for (step, (state, objs)) in ego.iter().zip(objects).enumerate() {
        let footprint = state.footprint(vehicle);
        let in_lanes = in_common_or_connected.get(step).copied().unwrap_or(false);
        for track in objs {
            if collided.contains(&track.id) || !footprint.intersects(&track.footprint()) {
                continue;
            }
            collided.insert(track.id);
            let collision_type = collision_type(state, track, vehicle);
            let at_fault = matches!(collision_type, CollisionType::ActiveFront | CollisionType::StoppedTrack)
                || (collision_type == CollisionType::ActiveLateral && !in_lanes);
            out.push(Collision {
                step,
                track_id: track.id,
                kind: track.kind,
                collision_type,
                ego_delta_v: ego_delta_v(state, track),
                at_fault,
            });
        }
    }
    out
}

fn class_score(n: usize, threshold: usize) -> f64 {
    (1.0 - n as f64 / (threshold + 1) as f64).max(0.0)
}

/// The metric over a history.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CollisionResult {
    /// Every first contact, at fault or not, in step order.
    pub collisions: Vec<Collision>,
    /// At-fault collisions with VRUs (pedestrians, cyclists).
    pub at_fault_vru: usize,
    /// At-fault collisions with vehicles.
    pub at_fault_vehicle: usize,
    /// At-fault collisions with static objects.
    pub at_fault_object: usize,
    /// Product of the per-class scores, in [0, 1]; 1 without at-fault collisions.
    pub score: f64,
}

impl CollisionResult {
    /// Counts the at-fault collisions per class and scores them with the closed-loop thresholds.
    pub fn from_collisions(collisions: Vec<Collision>) -> Self {
        let count = |class| collisions.iter().filter(|c| c.at_fault && CollisionClass::of(c.kind) == class).count();
        let (vru, vehicle, object) =
            (count(CollisionClass::Vru), count(CollisionClass::Vehicle), count(CollisionClass::Object));
        let score = if vru + vehicle + object == 0 {
            1.0
        } else {
            class_score(vru, MAX_VIOLATIONS_VRU)
                * class_score(vehicle, MAX_VIOLATIONS_VEHICLE)
                * class_score(object, MAX_VIOLATIONS_OBJECT)
        };
        Self { collisions, at_fault_vru: vru, at_fault_vehicle: vehicle, at_fault_object: object, score }
    }

    /// At-fault collisions over all classes.
    pub fn at_fault_count(&self) -> usize {
        self.at_fault_vru + self.at_fault_vehicle + self.at_fault_object
    }

    /// Steps with at least one at-fault collision.
    pub fn at_fault_steps(&self) -> BTreeSet<usize> {
        self.collisions.iter().filter(|c| c.at_fault).map(|c| c.step).collect()
    }

    /// nuPlan's statistic list: BOOLEAN, total COUNT, COUNT per class (VRUs, vehicles, objects),
    /// then MAX/MIN/MEAN collision energy for each class that has at-fault collisions.
    pub fn statistics(&self) -> Vec<Statistic> {
        let mut stats = vec![
            Statistic::boolean(NAME, self.at_fault_count() == 0),
            Statistic::count("number_of_all_at_fault_collisions", self.at_fault_count()),
        ];
        let classes =
            [(CollisionClass::Vru, "VRUs"), (CollisionClass::Vehicle, "vehicles"), (CollisionClass::Object, "objects")];
        let energies: Vec<Vec<f64>> = classes
            .iter()
            .map(|(class, _)| {
                self.collisions
                    .iter()
                    .filter(|c| c.at_fault && CollisionClass::of(c.kind) == *class)
                    .map(|c| c.ego_delta_v)
                    .collect()
            })
            .collect();
        for ((_, label), e) in classes.iter().zip(&energies) {
            stats.push(Statistic::count(format!("number_of_at_fault_collisions_with_{label}"), e.len()));
        }
        for ((_, label), e) in classes.iter().zip(&energies) {
            if e.is_empty() {
                continue;
            }
            stats.push(Statistic::new(
                format!("max_collision_energy_with_{label}"),
                StatisticType::Max,
                e.iter().copied().fold(f64::NEG_INFINITY, f64::max),
            ));
            stats.push(Statistic::new(
                format!("min_collision_energy_with_{label}"),
                StatisticType::Min,
                e.iter().copied().fold(f64::INFINITY, f64::min),
            ));
            stats.push(Statistic::new(format!("mean_collision_energy_with_{label}"), StatisticType::Mean, mean(e)));
        }
        stats
    }
}

/// Collisions and score over a history.
pub fn no_ego_at_fault_collisions(
    ego: &[EgoState],
    objects: &[Vec<TrackedObject>],
    in_common_or_connected: &[bool],
    vehicle: &VehicleParameters,
) -> CollisionResult {
    CollisionResult::from_collisions(find_collisions(ego, objects, in_common_or_connected, vehicle))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::state::AgentState;

    const V: VehicleParameters = VehicleParameters::PACIFICA;

    fn ego(x: f64, speed: f64) -> EgoState {
        EgoState { rear_axle: Pose::new(x, 0.0, 0.0), velocity: [speed, 0.0], ..Default::default() }
    }

    fn track(id: u32, kind: AgentKind, x: f64, y: f64, heading: f64, speed: f64) -> TrackedObject {
        TrackedObject {
            id,
            kind,
            state: AgentState {
                center: Pose::new(x, y, heading),
                velocity: [speed * heading.cos(), speed * heading.sin()],
            },
            length: 4.0,
            width: 2.0,
        }
    }

    /// Ego rear axle at the origin heading +x: its box spans x ∈ [−1.127, 4.049], |y| ≤ 1.15.
    fn classify(t: TrackedObject, ego_speed: f64, in_lanes: bool) -> Collision {
        let c = find_collisions(&[ego(0.0, ego_speed)], &[vec![t]], &[in_lanes], &V);
        assert_eq!(c.len(), 1, "expected one collision");
        c[0].clone()
    }

    #[test]
    fn each_collision_type_is_classified() {
        let front = classify(track(1, AgentKind::Vehicle, 5.5, 0.0, 0.0, 2.0), 5.0, true);
        assert_eq!((front.collision_type, front.at_fault), (CollisionType::ActiveFront, true));
        let rear = classify(track(2, AgentKind::Vehicle, -2.8, 0.0, 0.0, 8.0), 5.0, true);
        assert_eq!((rear.collision_type, rear.at_fault), (CollisionType::ActiveRear, false));
        let stopped_ego = classify(track(3, AgentKind::Vehicle, 5.5, 0.0, 0.0, 2.0), 0.0, true);
        assert_eq!((stopped_ego.collision_type, stopped_ego.at_fault), (CollisionType::StoppedEgo, false));
        let stopped_track = classify(track(4, AgentKind::Vehicle, 5.5, 0.0, 0.0, 0.0), 5.0, true);
        assert_eq!((stopped_track.collision_type, stopped_track.at_fault), (CollisionType::StoppedTrack, true));
        let cone = classify(track(5, AgentKind::TrafficCone, 5.5, 0.0, 0.0, 3.0), 5.0, true);
        assert_eq!(cone.collision_type, CollisionType::StoppedTrack);
        // Side swipe: the track beside the ego, not touching the front bumper.
        let lateral_in_lane = classify(track(6, AgentKind::Vehicle, 1.5, 2.0, 0.0, 5.0), 5.0, true);
        assert_eq!((lateral_in_lane.collision_type, lateral_in_lane.at_fault), (CollisionType::ActiveLateral, false));
        let lateral_off_lane = classify(track(6, AgentKind::Vehicle, 1.5, 2.0, 0.0, 5.0), 5.0, false);
        assert!(lateral_off_lane.at_fault);
    }

    #[test]
    fn a_track_collides_once_and_scores_per_class() {
        let ped = track(1, AgentKind::Pedestrian, 5.0, 0.0, 0.0, 0.0);
        let cone = track(2, AgentKind::TrafficCone, 3.0, 1.5, 0.0, 0.0);
        let states = [ego(0.0, 5.0), ego(0.1, 5.0)];
        let only_cone = no_ego_at_fault_collisions(&states, &[vec![cone], vec![cone]], &[true, true], &V);
        assert_eq!(only_cone.collisions.len(), 1);
        assert_eq!(only_cone.score, 0.5);
        let both = no_ego_at_fault_collisions(&states, &[vec![cone], vec![cone, ped]], &[true, true], &V);
        assert_eq!((both.at_fault_vru, both.at_fault_object), (1, 1));
        assert_eq!(both.score, 0.0);
        assert_eq!(both.at_fault_steps().into_iter().collect::<Vec<_>>(), vec![0, 1]);
        let none = no_ego_at_fault_collisions(&states, &[vec![], vec![]], &[true, true], &V);
        assert_eq!(none.score, 1.0);
    }

    #[test]
    fn delta_v_uses_the_law_of_cosines() {
        let e = ego(0.0, 5.0);
        let t = track(1, AgentKind::Vehicle, 5.5, 0.0, std::f64::consts::PI, 3.0);
        assert!((ego_delta_v(&e, &t) - 4.0).abs() < 1e-12);
    }
}
