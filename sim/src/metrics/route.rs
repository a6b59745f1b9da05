//! Which lanes and connectors the ego occupies over time (nuPlan's `route_extractor`), on our
//! [`Map`]. nuPlan's lane objects become [`LaneId`]s: a LANE is a lane of kind
//! [`LaneKind::Lane`], a LANE_CONNECTOR one of kind [`LaneKind::Connector`]; outgoing edges are
//! successors, incoming edges predecessors; a roadblock contains a point when one of its lanes
//! does (our map stores no separate roadblock polygon).
//!
//! With a map that has no lanes every query comes back empty, which is how nuPlan behaves where
//! no lane objects exist: the ego is never in common or connected lanes.
//!
//! The map must be indexed ([`Map::validate`] or [`Map::build_index`]) before these queries and
//! the metrics built on them run; [`super::evaluate`] takes care of it.

use crate::geometry::Pose;
use crate::map::{LaneId, LaneKind, Map};
use crate::state::{EgoState, VehicleParameters};
use std::collections::BTreeSet;

/// Distance (m) under which a pose that left a connector keeps that connector (nuPlan filters
/// GPS-like jitter into neighbouring connectors inside intersections this way).
const CONNECTOR_PROXIMITY_M: f64 = 5.0;

/// Lane objects assigned to one position (possibly several overlapping connectors).
pub type RouteObjects = Vec<LaneId>;

/// nuPlan's footprint corner order: front-left, rear-left, rear-right, front-right.
pub fn corners_nuplan_order(footprint: &crate::geometry::OrientedBox) -> [[f64; 2]; 4] {
    let [fl, fr, rr, rl] = footprint.corners();
    [fl, rl, rr, fr]
}

/// The lane containing `p`, or else every connector containing it (`get_current_route_objects`).
pub fn current_route_objects(map: &Map, p: [f64; 2]) -> RouteObjects {
    let containing = map.lanes_containing(p);
    if let Some(&lane) = containing.iter().find(|&&id| map.lane(id).kind == LaneKind::Lane) {
        return vec![lane];
    }
    containing.into_iter().filter(|&id| map.lane(id).kind == LaneKind::Connector).collect()
}

/// Candidates containing `p`; failing that, when there is a single candidate, its successors
/// containing `p` (`get_route_obj_with_candidates`).
pub fn route_objects_with_candidates(map: &Map, p: [f64; 2], candidates: &[LaneId]) -> RouteObjects {
    let inside: RouteObjects = candidates.iter().copied().filter(|&id| map.lane(id).contains(p)).collect();
    if inside.is_empty()
        && let [only] = candidates
    {
        return map.lane(*only).successors.iter().copied().filter(|&id| map.lane(id).contains(p)).collect();
    }
    inside
}

fn is_connector(map: &Map, objs: &[LaneId]) -> bool {
    objs.first().is_some_and(|&id| map.lane(id).kind == LaneKind::Connector)
}

fn is_lane(map: &Map, objs: &[LaneId]) -> bool {
    objs.first().is_some_and(|&id| map.lane(id).kind == LaneKind::Lane)
}

/// Lane objects per position along a driven path (`get_route`): candidates from the previous
/// position first, a fresh map search otherwise, jitter between connectors suppressed, and runs
/// of several connectors culled to the one the path ends up in.
///
/// `points`: `[n]` positions (the ego box centre in nuPlan).
pub fn driven_route(map: &Map, points: &[[f64; 2]]) -> Vec<RouteObjects> {
    let mut route: Vec<RouteObjects> = Vec::with_capacity(points.len());
    let mut current: RouteObjects = Vec::new();
    for (i, &p) in points.iter().enumerate() {
        if !current.is_empty() {
            current = route_objects_with_candidates(map, p, &current);
        }
        if current.is_empty() {
            current = current_route_objects(map, p);
            if let Some(previous) = route.last()
                && i > 1
                && is_connector(map, previous)
                && (is_connector(map, &current) || (current.is_empty() && map.intersection_containing(p).is_some()))
            {
                let proximal: RouteObjects = previous
                    .iter()
                    .copied()
                    .filter(|&id| map.lane(id).distance_to(p) < CONNECTOR_PROXIMITY_M)
                    .collect();
                if !proximal.is_empty() {
                    current = proximal;
                }
            }
        }
        route.push(current.clone());
    }
    remove_extra_lane_connectors(map, route)
}

/// Walks the route backwards and narrows multi-connector entries using the entry after them
/// (`remove_extra_lane_connectors`).
fn remove_extra_lane_connectors(map: &Map, mut route: Vec<RouteObjects>) -> Vec<RouteObjects> {
    route.reverse();
    for i in 1..route.len() {
        let original = route[i].clone();
        if original.len() <= 1 {
            continue;
        }
        let next = route[i - 1].clone();
        if original.len() > next.len() && next.iter().all(|id| original.contains(id)) {
            route[i] = next.clone();
        }
        // nuPlan tests the length of the original entry again here, so this step always runs.
        if is_lane(map, &next) {
            let incoming = &map.lane(next[0]).predecessors;
            let keep: RouteObjects = original.iter().copied().filter(|id| incoming.contains(id)).collect();
            if !keep.is_empty() {
                route[i] = keep;
            }
        }
    }
    route.reverse();
    route
}

/// Lane objects of each footprint corner per sample (`extract_corners_route`), corners in
/// nuPlan order (FL, RL, RR, FR).
///
/// nuPlan seeds the candidate set from the map search only at the second sample (`ind == 1`);
/// that quirk is kept because it decides which lanes later corners are matched against.
pub fn corners_route(map: &Map, corners: &[[[f64; 2]; 4]]) -> Vec<[RouteObjects; 4]> {
    let mut out = Vec::with_capacity(corners.len());
    let mut candidates: RouteObjects = Vec::new();
    for (i, sample) in corners.iter().enumerate() {
        let mut next_candidates: RouteObjects = Vec::new();
        let mut objs: [RouteObjects; 4] = Default::default();
        for (k, &corner) in sample.iter().enumerate() {
            let mut found = if candidates.is_empty() {
                Vec::new()
            } else {
                route_objects_with_candidates(map, corner, &candidates)
            };
            if found.is_empty() {
                found = current_route_objects(map, corner);
                if i == 1 {
                    for &id in &found {
                        if !candidates.contains(&id) {
                            candidates.push(id);
                        }
                    }
                }
            }
            for &id in &found {
                if !next_candidates.contains(&id) {
                    next_candidates.push(id);
                }
            }
            objs[k] = found;
        }
        out.push(objs);
        candidates = next_candidates;
    }
    out
}

fn successors_of(map: &Map, objs: &[LaneId]) -> BTreeSet<LaneId> {
    objs.iter().flat_map(|&id| map.lane(id).successors.iter().copied()).collect()
}

fn predecessors_of(map: &Map, objs: &[LaneId]) -> BTreeSet<LaneId> {
    objs.iter().flat_map(|&id| map.lane(id).predecessors.iter().copied()).collect()
}

/// The lane objects all four corners share or are connected through
/// (`extract_common_or_connecting_route_objs`): `Some(empty)` when every corner is off-lane,
/// `None` when only some are or the corners lie in unrelated lanes.
pub fn common_or_connected_objects(map: &Map, corners: &[RouteObjects; 4]) -> Option<BTreeSet<LaneId>> {
    let outside = corners.iter().filter(|c| c.is_empty()).count();
    if outside == corners.len() {
        return Some(BTreeSet::new());
    }
    if outside > 0 {
        return None;
    }
    let ids: Vec<BTreeSet<LaneId>> = corners.iter().map(|c| c.iter().copied().collect()).collect();
    let common: BTreeSet<LaneId> =
        ids[0].iter().copied().filter(|id| ids[1..].iter().all(|s| s.contains(id))).collect();
    if !common.is_empty() {
        return Some(common);
    }
    let [fl, rl, rr, fr] = corners;
    let (fl_ids, rl_ids, rr_ids, fr_ids) = (&ids[0], &ids[1], &ids[2], &ids[3]);
    let rr_or_out: BTreeSet<LaneId> = rr_ids.union(&successors_of(map, rr)).copied().collect();
    let rl_or_out: BTreeSet<LaneId> = rl_ids.union(&successors_of(map, rl)).copied().collect();
    let rear_connected =
        rl_ids.intersection(&rr_or_out).next().is_some() || rr_ids.intersection(&rl_or_out).next().is_some();
    if rear_connected {
        let fl_or_in: BTreeSet<LaneId> = fl_ids.union(&predecessors_of(map, fl)).copied().collect();
        let fr_or_in: BTreeSet<LaneId> = fr_ids.union(&predecessors_of(map, fr)).copied().collect();
        let fl_rr: BTreeSet<LaneId> = fl_or_in.intersection(&rr_or_out).copied().collect();
        let fr_rl: BTreeSet<LaneId> = fr_or_in.intersection(&rl_or_out).copied().collect();
        let connected: BTreeSet<LaneId> = fl_rr.intersection(&fr_rl).copied().collect();
        if !connected.is_empty() {
            return Some(connected);
        }
    }
    None
}

/// Everything the lane-aware metrics share (nuPlan computes it in `ego_lane_change` and hands it
/// to the others).
#[derive(Debug, Clone, Default)]
pub struct LaneContext {
    /// Lane objects of the ego centre per sample.
    pub ego_driven_route: Vec<RouteObjects>,
    /// Lane objects of each corner (FL, RL, RR, FR) per sample.
    pub corners_route: Vec<[RouteObjects; 4]>,
    /// Common or connected lane objects of the corners per sample (see
    /// [`common_or_connected_objects`]).
    pub common_or_connected: Vec<Option<BTreeSet<LaneId>>>,
    /// Whether all four corners lie in common or connected lane objects, per sample.
    pub in_common_or_connected: Vec<bool>,
    /// Whether the ego rear axle lies in an intersection, per sample.
    pub rear_axle_in_intersection: Vec<bool>,
}

impl LaneContext {
    /// `states`: the ego history `[n]`.
    pub fn new(map: &Map, states: &[EgoState], vehicle: &VehicleParameters) -> Self {
        let centers: Vec<[f64; 2]> = states.iter().map(|s| s.center(vehicle).point()).collect();
        let corners: Vec<[[f64; 2]; 4]> = states.iter().map(|s| corners_nuplan_order(&s.footprint(vehicle))).collect();
        let ego_driven_route = driven_route(map, &centers);
        let corners_route = corners_route(map, &corners);
        let common_or_connected: Vec<Option<BTreeSet<LaneId>>> =
            corners_route.iter().map(|c| common_or_connected_objects(map, c)).collect();
        let in_common_or_connected =
            common_or_connected.iter().map(|c| c.as_ref().is_some_and(|s| !s.is_empty())).collect();
        let rear_axle_in_intersection =
            states.iter().map(|s| map.intersection_containing(s.rear_axle.point()).is_some()).collect();
        Self { ego_driven_route, corners_route, common_or_connected, in_common_or_connected, rear_axle_in_intersection }
    }

    /// The context nuPlan would see on a map without lane objects: never in lanes, never in an
    /// intersection.
    pub fn without_lanes(n: usize) -> Self {
        Self {
            ego_driven_route: vec![Vec::new(); n],
            corners_route: vec![Default::default(); n],
            common_or_connected: vec![Some(BTreeSet::new()); n],
            in_common_or_connected: vec![false; n],
            rear_axle_in_intersection: vec![false; n],
        }
    }
}

/// Arc length of the point of `lane`'s centerline closest to `p` (shapely `project`).
pub fn distance_along_baseline(map: &Map, lane: LaneId, p: [f64; 2]) -> f64 {
    map.lane(lane).centerline.project(p).s
}

/// Whether any lane of `roadblock` contains `p`.
pub fn roadblock_contains(map: &Map, roadblock: usize, p: [f64; 2]) -> bool {
    map.roadblock(roadblock).lanes.iter().any(|&id| map.lane(id).contains(p))
}

/// Centre positions of a state sequence.
pub fn centers(states: &[EgoState], vehicle: &VehicleParameters) -> Vec<[f64; 2]> {
    states.iter().map(|s| s.center(vehicle).point()).collect()
}

/// Centre poses of a state sequence.
pub fn center_poses(states: &[EgoState], vehicle: &VehicleParameters) -> Vec<Pose> {
    states.iter().map(|s| s.center(vehicle)).collect()
}
