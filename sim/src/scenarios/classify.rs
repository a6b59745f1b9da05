//! Per-type scenario classifiers and the expert sanity checks.
//!
//! nuPlan tags a log at one instant and its challenge mapping extracts the 15 s scenario with a
//! −3 s offset, so the tagged instant lies 3 s after iteration 0. We read every definition as a
//! predicate on one log step and accept a scenario when the predicate holds at some step of the
//! *tag window*, iterations `0..=`[`WINDOW_ITERATIONS`] (t0 … t0 + 5 s), which contains the
//! tagged instant with ±2 s slack. Thresholds are the paper appendix's; where it gives none we
//! state ours next to the predicate ([`LOW_ACCEL`], [`HIGH_YAW_RATE`], [`LONG_VEHICLE_LENGTH`],
//! [`MOVING_SPEED`], [`STATIONARY_SPEED`], turn angles). Distances between objects are
//! bumper-to-bumper gaps along the ego heading for leaders and polygon (box-to-box) distances
//! for "within N metres".

use crate::geometry::{OrientedBox, Pose, unwrap_angles, wrap_angle};
use crate::map::{LaneId, LaneKind, Map};
use crate::scenario::{Scenario, ScenarioType};
use crate::state::{AgentKind, TrackedObject, VehicleParameters};
use geo::{Contains, Coord, Distance, Euclidean, Point};

/// Iterations after t0 searched for the defining situation.
pub const WINDOW_ITERATIONS: usize = 50;
/// "Low acceleration" (m/s²): |longitudinal acceleration| below this.
pub const LOW_ACCEL: f64 = 1.0;
/// "High yaw rate" (rad/s) accompanying high lateral acceleration.
pub const HIGH_YAW_RATE: f64 = 0.1;
/// A "long vehicle" (bus, truck) is at least this long (m).
pub const LONG_VEHICLE_LENGTH: f64 = 8.0;
/// An agent moving slower than this (m/s) counts as not moving.
pub const MOVING_SPEED: f64 = 0.5;
/// The ego is stationary below this speed (m/s).
pub const STATIONARY_SPEED: f64 = 0.1;
/// The ego is "not stopped" above this speed (m/s).
pub const NOT_STOPPED_SPEED: f64 = 0.3;
/// Heading change through an intersection (rad, entry to exit) beyond which the ego made a
/// left (positive) or right (negative) turn: π/4.
pub const TURN_ANGLE: f64 = std::f64::consts::FRAC_PI_4;
/// Largest |heading change| through an intersection (rad) that still counts as going straight:
/// π/9 (20°).
pub const STRAIGHT_ANGLE: f64 = std::f64::consts::PI / 9.0;
/// Lateral offset (m) within which a vehicle ahead counts as in the ego's lane corridor.
const SAME_LANE_LATERAL: f64 = 1.75;
/// nuPlan comfort bound (`ego_is_comfortable`) on longitudinal acceleration (m/s²): the
/// expert's must lie strictly inside `(min, max)`.
pub const COMFORT_LON_ACCEL: (f64, f64) = (-4.05, 2.40);
/// nuPlan comfort bound on |lateral acceleration| (m/s²), exclusive.
pub const COMFORT_LAT_ACCEL: f64 = 4.89;
/// nuPlan comfort bound on |yaw rate| (rad/s), exclusive; applied both to the logged angular
/// velocity and to the step-to-step heading change.
pub const COMFORT_YAW_RATE: f64 = 0.95;

/// Minimum distance between two boxes (0 when they overlap).
pub fn box_distance(a: &OrientedBox, b: &OrientedBox) -> f64 {
    if a.intersects(b) {
        return 0.0;
    }
    let ca = a.corners();
    let cb = b.corners();
    let mut best = f64::INFINITY;
    for (pts, other) in [(&ca, &cb), (&cb, &ca)] {
        for p in pts.iter() {
            for i in 0..4 {
                best = best.min(point_segment_distance(*p, other[i], other[(i + 1) % 4]));
            }
        }
    }
    best
}

fn point_segment_distance(p: [f64; 2], a: [f64; 2], b: [f64; 2]) -> f64 {
    let d = [b[0] - a[0], b[1] - a[1]];
    let len2 = d[0] * d[0] + d[1] * d[1];
    let t = if len2 > 0.0 { (((p[0] - a[0]) * d[0] + (p[1] - a[1]) * d[1]) / len2).clamp(0.0, 1.0) } else { 0.0 };
    (p[0] - a[0] - t * d[0]).hypot(p[1] - a[1] - t * d[1])
}

/// Read-only helpers over one scenario's log.
pub(super) struct View<'a> {
    pub(super) sc: &'a Scenario,
    vp: VehicleParameters,
}

/// The nearest vehicle ahead in the ego's lane.
#[derive(Debug, Clone, Copy)]
struct LeadInfo {
    object: TrackedObject,
    /// Bumper-to-bumper gap (m).
    gap: f64,
    /// Lateral offset of its centre in the ego's rear-axle frame (m).
    lateral: f64,
}

impl<'a> View<'a> {
    pub(super) fn new(sc: &'a Scenario) -> Self {
        Self { sc, vp: VehicleParameters::PACIFICA }
    }

    pub(super) fn map(&self) -> &Map {
        &self.sc.map
    }

    pub(super) fn window(&self) -> std::ops::RangeInclusive<usize> {
        let t0 = self.sc.t0_index;
        t0..=(t0 + WINDOW_ITERATIONS).min(self.sc.log_len() - 1)
    }

    pub(super) fn speed(&self, k: usize) -> f64 {
        self.sc.ego[k].speed()
    }

    pub(super) fn center(&self, k: usize) -> Pose {
        self.sc.ego[k].center(&self.vp)
    }

    pub(super) fn ego_box(&self, k: usize) -> OrientedBox {
        self.sc.ego[k].footprint(&self.vp)
    }

    pub(super) fn front_point(&self, k: usize) -> [f64; 2] {
        self.sc.ego[k].rear_axle.point_to_global([self.vp.front_length, 0.0])
    }

    pub(super) fn ego_lane(&self, k: usize) -> Option<LaneId> {
        let c = self.center(k);
        self.map().best_lane_for_pose(c.point(), c.heading)
    }

    fn same_lane(&self, a: LaneId, b: LaneId) -> bool {
        let m = self.map();
        m.lanes_connected(a, b) || m.lanes[a].successors.iter().any(|&s| m.lanes_connected(s, b))
    }

    /// Nearest vehicle ahead within the ego's lane corridor and in the same lane.
    fn lead(&self, k: usize) -> Option<LeadInfo> {
        let ego_lane = self.ego_lane(k)?;
        let rear = self.sc.ego[k].rear_axle;
        let mut best: Option<LeadInfo> = None;
        for o in self.sc.objects_at(k) {
            if o.kind != AgentKind::Vehicle {
                continue;
            }
            let q = rear.point_to_local(o.state.center.point());
            let gap = q[0] - o.length / 2.0 - self.vp.front_length;
            if q[0] <= 0.0 || gap > 60.0 || q[1].abs() > SAME_LANE_LATERAL {
                continue;
            }
            let lane = self.map().best_lane_for_pose(o.state.center.point(), o.state.center.heading);
            if !lane.is_some_and(|l| self.same_lane(ego_lane, l)) {
                continue;
            }
            if best.is_none_or(|b| gap < b.gap) {
                best = Some(LeadInfo { object: o, gap, lateral: q[1] });
            }
        }
        best
    }

    /// Vehicles whose box is within `radius` of the ego's box, optionally only moving ones.
    fn vehicles_within(&self, k: usize, radius: f64, moving_only: bool) -> usize {
        let ego = self.ego_box(k);
        self.sc
            .objects_at(k)
            .iter()
            .filter(|o| o.kind == AgentKind::Vehicle && (!moving_only || o.speed() > MOVING_SPEED))
            .filter(|o| box_distance(&ego, &o.footprint()) < radius)
            .count()
    }

    /// Whether the ego's lateral offset from its lane's centreline is small (not mid-change).
    pub(super) fn centred_in_lane(&self, k: usize, tol: f64) -> bool {
        let Some(l) = self.ego_lane(k) else { return false };
        let c = self.center(k);
        self.map().lanes[l].centerline.project(c.point()).lateral.abs() < tol
    }

    pub(super) fn exists(&self, pred: impl Fn(usize) -> bool) -> Option<usize> {
        self.window().find(|&k| pred(k))
    }
}

/// Checks that the scenario is of type `ty` (see the module docs for the reading).
pub fn matches_type(scenario: &Scenario, ty: ScenarioType) -> Result<(), String> {
    let v = View::new(scenario);
    if scenario.log_len() <= scenario.t0_index {
        return Err("log ends before t0".into());
    }
    let found = match ty {
        ScenarioType::StartingLeftTurn => return intersection_start(&v, Turn::Left),
        ScenarioType::StartingRightTurn => return intersection_start(&v, Turn::Right),
        ScenarioType::StartingStraightTrafficLightIntersectionTraversal => {
            return intersection_start(&v, Turn::Straight);
        }
        // Decelerating harder than 0.6 m/s² below 0.3 m/s with a vehicle ahead within 6 m.
        ScenarioType::StoppingWithLead => v.exists(|k| {
            let e = &scenario.ego[k];
            e.speed() < 0.3 && e.acceleration[0] < -0.6 && v.lead(k).is_some_and(|l| l.gap < 6.0)
        }),
        // 1.5 < |lateral acceleration| < 3 m/s² with a high yaw rate, outside intersections and
        // on a lane (not a connector): a curve, not a turn.
        ScenarioType::HighLateralAcceleration => v.exists(|k| {
            let e = &scenario.ego[k];
            let lat = e.acceleration[1].abs();
            lat > 1.5
                && lat < 3.0
                && e.angular_velocity.abs() > HIGH_YAW_RATE
                && v.map().intersection_containing(v.center(k).point()).is_none()
                && v.ego_lane(k).is_some_and(|l| v.map().lanes[l].kind == LaneKind::Lane)
        }),
        // Speed above 9 m/s with low acceleration.
        ScenarioType::HighMagnitudeSpeed => {
            v.exists(|k| v.speed(k) > 9.0 && scenario.ego[k].acceleration[0].abs() < LOW_ACCEL)
        }
        // 0.3 < speed < 1.2 m/s with low acceleration, and no stop within ±1–2 s.
        ScenarioType::LowMagnitudeSpeed => v.exists(|k| {
            let s = v.speed(k);
            let lo = k.saturating_sub(10);
            let hi = (k + 20).min(scenario.log_len() - 1);
            s > 0.3
                && s < 1.2
                && scenario.ego[k].acceleration[0].abs() < LOW_ACCEL
                && (lo..=hi).all(|j| v.speed(j) > STATIONARY_SPEED)
        }),
        // Ego centre inside a pickup/drop-off area while moving, and it never stops while
        // inside that stretch of area.
        ScenarioType::TraversingPickupDropoff => v.exists(|k| {
            let inside = |j: usize| v.map().in_pickup_dropoff(v.center(j).point());
            if !inside(k) || v.speed(k) <= NOT_STOPPED_SPEED {
                return false;
            }
            let mut lo = k;
            while lo > 0 && inside(lo - 1) {
                lo -= 1;
            }
            let mut hi = k;
            while hi + 1 < scenario.log_len() && inside(hi + 1) {
                hi += 1;
            }
            (lo..=hi).all(|j| v.speed(j) > NOT_STOPPED_SPEED)
        }),
        ScenarioType::WaitingForPedestrianToCross => v.exists(|k| waiting_for_pedestrian_at(&v, k)),
        // A long vehicle is the lead, 3–10 m ahead, laterally within 0.5 m.
        ScenarioType::BehindLongVehicle => v.exists(|k| {
            v.lead(k).is_some_and(|l| {
                l.object.length >= LONG_VEHICLE_LENGTH && l.gap >= 3.0 && l.gap <= 10.0 && l.lateral.abs() < 0.5
            })
        }),
        // Stationary with more than six vehicles within 8 m.
        ScenarioType::StationaryInTraffic => {
            v.exists(|k| v.speed(k) < STATIONARY_SPEED && v.vehicles_within(k, 8.0, false) > 6)
        }
        // Faster than 6 m/s with more than six moving vehicles within 8 m.
        ScenarioType::NearMultipleVehicles => v.exists(|k| v.speed(k) > 6.0 && v.vehicles_within(k, 8.0, true) > 6),
        ScenarioType::ChangingLane => return changing_lane(&v),
        // A vehicle ahead in the same lane faster than 3.5 m/s within 7.5 m, ego keeping its lane.
        ScenarioType::LaneClosure
        | ScenarioType::ConstructionZone
        | ScenarioType::AccidentSite
        | ScenarioType::OvertakeBrokenDownVehicle
        | ScenarioType::JaywalkerBehindParkedVehicle
        | ScenarioType::UnprotectedLeftDenseTraffic => return super::longtail::matches_family(&v, ty),
        ScenarioType::FollowingLaneWithLead => {
            v.exists(|k| v.centred_in_lane(k, 0.7) && v.lead(k).is_some_and(|l| l.object.speed() > 3.5 && l.gap < 7.5))
        }
    };
    match found {
        Some(_) => Ok(()),
        None => Err(format!("{ty}: the defining situation does not occur in iterations 0..={WINDOW_ITERATIONS}")),
    }
}

/// A pedestrian within 8 m (box distance) of the moving ego, less than 1.5 s from a crosswalk
/// (0 when on it) at its current speed, not in a pickup/drop-off area; the crosswalk lies on
/// the ego's way (its centre passes through it later) and the ego yields (slows below 1 m/s)
/// before its front reaches it.
fn waiting_for_pedestrian_at(v: &View, k: usize) -> bool {
    let sc = v.sc;
    if v.speed(k) <= NOT_STOPPED_SPEED {
        return false;
    }
    let ego = v.ego_box(k);
    let polys = v.map().crosswalk_polygons();
    for o in sc.objects_at(k) {
        if o.kind != AgentKind::Pedestrian || box_distance(&ego, &o.footprint()) >= 8.0 {
            continue;
        }
        let p = o.state.center.point();
        if v.map().in_pickup_dropoff(p) {
            continue;
        }
        let pt = Point::new(p[0], p[1]);
        for poly in polys {
            let d = Euclidean.distance(&pt, poly);
            let time = if d <= 0.0 { 0.0 } else { d / o.speed().max(0.1) };
            if time >= 1.5 {
                continue;
            }
            let front_in = |j: usize| {
                let f = v.front_point(j);
                poly.contains(&Coord { x: f[0], y: f[1] })
            };
            if front_in(k) {
                continue;
            }
            let center_in = |j: usize| {
                let c = v.center(j).point();
                poly.contains(&Coord { x: c[0], y: c[1] })
            };
            let later_on = (k..sc.log_len()).find(|&j| center_in(j) || front_in(j));
            let Some(reach) = later_on else { continue };
            let yielded = (k..=reach).any(|j| v.speed(j) < 1.0);
            if yielded {
                return true;
            }
        }
    }
    false
}

#[derive(Debug, Clone, Copy, PartialEq)]
enum Turn {
    Left,
    Right,
    Straight,
}

/// The ego centre enters an intersection inside the window, turns by more than 45° (left,
/// right) or less than 20° (straight) between entering and leaving it, and never drops below
/// 0.3 m/s in between. Straight traversal also needs a signalised intersection whose
/// connectors on the ego's route carry traffic lights.
fn intersection_start(v: &View, turn: Turn) -> Result<(), String> {
    let sc = v.sc;
    let inside = |k: usize| v.map().intersection_containing(v.center(k).point());
    let headings = unwrap_angles(&sc.ego.iter().map(|e| e.rear_axle.heading).collect::<Vec<_>>());
    for k in v.window() {
        if k == 0 {
            continue;
        }
        let Some(ix) = inside(k) else { continue };
        if inside(k - 1) == Some(ix) {
            continue;
        }
        let exit = (k..sc.log_len()).find(|&j| inside(j) != Some(ix)).unwrap_or(sc.log_len() - 1);
        let delta = headings[exit] - headings[k - 1];
        let ok_turn = match turn {
            Turn::Left => delta > TURN_ANGLE,
            Turn::Right => delta < -TURN_ANGLE,
            Turn::Straight => delta.abs() < STRAIGHT_ANGLE,
        };
        if !ok_turn {
            return Err(format!("ego enters intersection {ix} at step {k} but turns by {:.0}°", delta.to_degrees()));
        }
        if let Some(j) = (k..=exit).find(|&j| v.speed(j) <= NOT_STOPPED_SPEED) {
            return Err(format!("ego is halted in the intersection at step {j}"));
        }
        if turn == Turn::Straight {
            let signalised = v.map().intersections[ix].signalized;
            let lights = sc.traffic_lights.iter().any(|t| {
                let rb = v.map().lanes[t.lane].roadblock;
                sc.route_roadblocks.contains(&rb) && v.map().roadblocks[rb].intersection == Some(ix)
            });
            if !(signalised && lights) {
                return Err(format!("intersection {ix} on the route is not signalised"));
            }
        }
        return Ok(());
    }
    Err(format!("ego does not enter an intersection in iterations 0..={WINDOW_ITERATIONS}"))
}

/// The lane at t0 (A) is a lane the ego is centred in; at some step of the window the ego's
/// lane is a left or right neighbour of A or of A's lane-following chain.
fn changing_lane(v: &View) -> Result<(), String> {
    let t0 = v.sc.t0_index;
    let a = v.ego_lane(t0).ok_or("ego is on no lane at t0")?;
    if !v.centred_in_lane(t0, 0.6) {
        return Err("ego is already between lanes at t0".into());
    }
    let map = v.map();
    let mut chain = vec![a];
    for dir in [true, false] {
        let mut cur = a;
        for _ in 0..4 {
            let next = if dir { &map.lanes[cur].successors } else { &map.lanes[cur].predecessors };
            let [n] = next.as_slice() else { break };
            chain.push(*n);
            cur = *n;
        }
    }
    let neighbours: Vec<LaneId> =
        chain.iter().flat_map(|&l| [map.lanes[l].left_neighbor, map.lanes[l].right_neighbor]).flatten().collect();
    match v.exists(|k| v.ego_lane(k).is_some_and(|l| !chain.contains(&l) && neighbours.contains(&l))) {
        Some(_) => Ok(()),
        None => Err(format!("changing_lane: ego stays in lane {a}'s chain through the window")),
    }
}

/// Checks the expert log: nuPlan comfort bounds at every step, no overlap with any agent or
/// object, always on drivable surface of its route, never above the speed limit.
pub fn check_expert(sc: &Scenario) -> Result<(), String> {
    let v = View::new(sc);
    let map = v.map();
    let route_lanes: Vec<LaneId> = sc.route_roadblocks.iter().flat_map(|&r| map.roadblocks[r].lanes.clone()).collect();
    let headings = unwrap_angles(&sc.ego.iter().map(|e| e.rear_axle.heading).collect::<Vec<_>>());
    for (k, e) in sc.ego.iter().enumerate() {
        let (lo, hi) = COMFORT_LON_ACCEL;
        if !(e.acceleration[0] > lo && e.acceleration[0] < hi) {
            return Err(format!("step {k}: longitudinal acceleration {:.2} m/s²", e.acceleration[0]));
        }
        if e.acceleration[1].abs() >= COMFORT_LAT_ACCEL {
            return Err(format!("step {k}: lateral acceleration {:.2} m/s²", e.acceleration[1]));
        }
        if e.angular_velocity.abs() >= COMFORT_YAW_RATE {
            return Err(format!("step {k}: yaw rate {:.2} rad/s", e.angular_velocity));
        }
        if k + 1 < sc.ego.len() {
            let rate = wrap_angle(headings[k + 1] - headings[k]) / sc.dt;
            if rate.abs() >= COMFORT_YAW_RATE {
                return Err(format!("step {k}: heading changes at {rate:.2} rad/s"));
            }
        }
        let ego = v.ego_box(k);
        let reach = ego.circumradius();
        for o in sc.objects_at(k) {
            if o.state.center.distance_to(&ego.center) > reach + 0.5 * o.length.hypot(o.width) {
                continue;
            }
            if ego.intersects(&o.footprint()) {
                return Err(format!("step {k}: expert overlaps {:?} {}", o.kind, o.id));
            }
        }
        for c in ego.corners() {
            if !map.is_drivable(c) {
                return Err(format!("step {k}: expert corner ({:.1}, {:.1}) off drivable surface", c[0], c[1]));
            }
        }
        let c = v.center(k).point();
        let limits: Vec<Option<f64>> =
            route_lanes.iter().filter(|&&l| map.lanes[l].contains(c)).map(|&l| map.effective_speed_limit(l)).collect();
        if limits.is_empty() {
            return Err(format!("step {k}: expert centre is off its route"));
        }
        let limit = limits.iter().map(|l| l.unwrap_or(f64::INFINITY)).fold(0.0, f64::max);
        if e.speed() > limit + 1e-6 {
            return Err(format!("step {k}: speed {:.2} above the limit {limit:.2}", e.speed()));
        }
    }
    Ok(())
}

/// Checks that no two vehicles (or a vehicle and a pedestrian or object) overlap in the log.
/// Pedestrians may pass each other on sidewalks and are not checked against each other.
pub fn check_background(sc: &Scenario) -> Result<(), String> {
    let is_vehicle = |k: AgentKind| matches!(k, AgentKind::Vehicle | AgentKind::Bicycle);
    let mut order: Vec<(f64, f64, usize)> = vec![];
    for k in 0..sc.log_len() {
        let objs = sc.objects_at(k);
        let boxes: Vec<OrientedBox> = objs.iter().map(|o| o.footprint()).collect();
        // Sweep along x over circumscribed circles: only boxes whose x-extents overlap are tested.
        // Sweep along the axis on which the objects spread most (roads are nearly 1-D).
        let spread = |f: fn(&OrientedBox) -> f64| {
            let (lo, hi) =
                boxes.iter().map(f).fold((f64::INFINITY, f64::NEG_INFINITY), |a, v| (a.0.min(v), a.1.max(v)));
            hi - lo
        };
        let along_x = spread(|b| b.center.x) >= spread(|b| b.center.y);
        order.clear();
        order.extend(boxes.iter().enumerate().map(|(i, b)| {
            let r = b.circumradius();
            let c = if along_x { b.center.x } else { b.center.y };
            (c - r, c + r, i)
        }));
        order.sort_by(|a, b| a.0.total_cmp(&b.0));
        for (n, &(_, hi, i)) in order.iter().enumerate() {
            for &(lo_j, _, j) in &order[n + 1..] {
                if lo_j > hi {
                    break;
                }
                if !is_vehicle(objs[i].kind) && !is_vehicle(objs[j].kind) {
                    continue;
                }
                if boxes[i].intersects(&boxes[j]) {
                    return Err(format!(
                        "step {k}: {:?} {} overlaps {:?} {}",
                        objs[i].kind, objs[i].id, objs[j].kind, objs[j].id
                    ));
                }
            }
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn box_distance_is_zero_on_overlap_and_exact_apart() {
        let a = OrientedBox::new(Pose::new(0.0, 0.0, 0.0), 4.0, 2.0);
        let b = OrientedBox::new(Pose::new(7.0, 0.0, 0.0), 4.0, 2.0);
        assert!((box_distance(&a, &b) - 3.0).abs() < 1e-12);
        let c = OrientedBox::new(Pose::new(1.0, 0.5, 0.4), 4.0, 2.0);
        assert_eq!(box_distance(&a, &c), 0.0);
        let d = OrientedBox::new(Pose::new(0.0, 5.0, std::f64::consts::FRAC_PI_2), 4.0, 2.0);
        assert!((box_distance(&a, &d) - 2.0).abs() < 1e-12);
    }
}
