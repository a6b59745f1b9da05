//! The route and the centerline PDM follows (`abstract_pdm_planner.py`, `route_utils.py`,
//! `graph_search/{bfs_roadblock,dijkstra}.py`): route de-duplication and iteration-0 correction,
//! the starting lane, and a Dijkstra search over on-route lanes whose baselines, concatenated,
//! form the centerline.

use super::config::RouteConfig;
use super::shapes::{Rect, Ring, aabb_point_distance};
use crate::geometry::wrap_angle;
use crate::map::{LaneId, Map, RoadblockId, RoadblockKind};
use crate::state::{EgoState, VehicleParameters};
use geo::{Area, BooleanOps, MultiPolygon};
use std::cmp::Ordering;
use std::collections::{BinaryHeap, HashMap, VecDeque};

/// The mission route as PDM keeps it: ordered roadblocks and the set of their interior lanes.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Route {
    roadblocks: Vec<RoadblockId>,
    /// `on_route_lane[lane]` for every lane of the map.
    on_route_lane: Vec<bool>,
    /// Interior lanes in route order.
    lanes: Vec<LaneId>,
}

impl Route {
    /// Drops repeated roadblocks (keeping the first occurrence) and ids the map does not have.
    pub fn new(map: &Map, roadblocks: &[RoadblockId]) -> Self {
        let mut seen = vec![false; map.roadblocks.len()];
        let mut ids = Vec::with_capacity(roadblocks.len());
        for &r in roadblocks {
            if r < seen.len() && !seen[r] {
                seen[r] = true;
                ids.push(r);
            }
        }
        let mut on_route_lane = vec![false; map.lanes.len()];
        let mut lanes = Vec::new();
        for &r in &ids {
            for &l in &map.roadblock(r).lanes {
                if !on_route_lane[l] {
                    on_route_lane[l] = true;
                    lanes.push(l);
                }
            }
        }
        Self { roadblocks: ids, on_route_lane, lanes }
    }

    /// Route roadblocks in order, each once.
    pub fn roadblocks(&self) -> &[RoadblockId] {
        &self.roadblocks
    }

    /// Interior lanes of the route's roadblocks, in route order.
    pub fn lanes(&self) -> &[LaneId] {
        &self.lanes
    }

    /// Whether `lane` belongs to a route roadblock (false for ids the map does not have).
    pub fn contains_lane(&self, lane: LaneId) -> bool {
        self.on_route_lane.get(lane).copied().unwrap_or(false)
    }

    /// Whether `roadblock` is on the route.
    pub fn contains_roadblock(&self, roadblock: RoadblockId) -> bool {
        self.roadblocks.contains(&roadblock)
    }

    /// Whether no roadblock of the route exists on the map.
    pub fn is_empty(&self) -> bool {
        self.roadblocks.is_empty()
    }
}

/// Heading error (rad) and distance (m) from a pose to a lane's nearest baseline vertex; the
/// vertex heading is that of its outgoing segment.
fn nearest_vertex_errors(map: &Map, lane: LaneId, p: [f64; 2], heading: f64) -> (f64, f64) {
    let pts = map.lane(lane).centerline.points();
    let mut best = (f64::INFINITY, 0usize);
    for (i, q) in pts.iter().enumerate() {
        let d = (q[0] - p[0]).hypot(q[1] - p[1]);
        if d < best.0 {
            best = (d, i);
        }
    }
    let i = best.1;
    let (a, b) = if i + 1 < pts.len() { (pts[i], pts[i + 1]) } else { (pts[i.saturating_sub(1)], pts[i]) };
    let vertex_heading = (b[1] - a[1]).atan2(b[0] - a[0]);
    (wrap_angle(vertex_heading - heading).abs(), best.0)
}

/// Distance from a point to the nearest lane of a roadblock (0 inside one).
fn roadblock_distance(map: &Map, roadblock: RoadblockId, p: [f64; 2], rings: &[Ring]) -> f64 {
    map.roadblock(roadblock).lanes.iter().map(|&l| rings[l].point_distance(p)).fold(f64::INFINITY, f64::min)
}

/// The roadblock the ego is in and the other plausible candidates (`get_current_roadblock_candidates`).
fn current_roadblock_candidates(
    map: &Map,
    ego: &EgoState,
    route: &Route,
    rings: &[Ring],
    cfg: &RouteConfig,
) -> Option<(RoadblockId, Vec<RoadblockId>)> {
    let p = ego.rear_axle.point();
    let mut candidates: Vec<RoadblockId> = (0..map.roadblocks.len())
        .filter(|&r| {
            map.roadblock(r).lanes.iter().any(|&l| {
                aabb_point_distance(&rings[l].aabb, p) <= cfg.candidate_radius
                    && rings[l].point_distance(p) <= cfg.candidate_radius
            })
        })
        .collect();
    if candidates.is_empty() {
        // Nothing within the radius: the nearest roadblock and the nearest connector.
        for kind in [RoadblockKind::Roadblock, RoadblockKind::Connector] {
            let nearest = (0..map.roadblocks.len())
                .filter(|&r| map.roadblock(r).kind == kind && !map.roadblock(r).lanes.is_empty())
                .map(|r| (roadblock_distance(map, r, p, rings), r))
                .min_by(|a, b| a.0.total_cmp(&b.0));
            if let Some((_, r)) = nearest {
                candidates.push(r);
            }
        }
    }
    let mut on_route: Vec<(RoadblockId, f64)> = Vec::new();
    let mut off_route: Vec<(RoadblockId, f64)> = Vec::new();
    let mut best_any: Option<(RoadblockId, f64)> = None;
    for &r in &candidates {
        let mut block_displacement = f64::INFINITY;
        for &l in &map.roadblock(r).lanes {
            let (heading_error, displacement) = nearest_vertex_errors(map, l, p, ego.rear_axle.heading);
            block_displacement = block_displacement.min(displacement);
            if heading_error < cfg.heading_error_thresh && displacement < cfg.displacement_error_thresh {
                if route.contains_roadblock(r) {
                    on_route.push((r, displacement));
                } else {
                    off_route.push((r, displacement));
                }
            }
        }
        if best_any.is_none_or(|(_, d)| block_displacement < d) {
            best_any = Some((r, block_displacement));
        }
    }
    let argmin = |v: &[(RoadblockId, f64)]| v.iter().min_by(|a, b| a.1.total_cmp(&b.1)).map(|x| x.0);
    if let Some(best) = argmin(&on_route) {
        return Some((best, on_route.iter().map(|x| x.0).collect()));
    }
    if let Some(best) = argmin(&off_route) {
        return Some((best, off_route.iter().map(|x| x.0).collect()));
    }
    best_any.map(|(r, _)| (r, candidates))
}

/// Breadth-first search over roadblocks from `start` to any of `targets`, at most `max_depth`
/// roadblocks deep (the start has depth 1). Returns the path in driving order, start and target
/// included.
fn bfs_roadblocks(
    map: &Map,
    start: RoadblockId,
    targets: &[RoadblockId],
    max_depth: usize,
    forward: bool,
) -> Option<Vec<RoadblockId>> {
    let mut parent: HashMap<RoadblockId, Option<RoadblockId>> = HashMap::new();
    let mut queue: VecDeque<(RoadblockId, usize)> = VecDeque::new();
    parent.insert(start, None);
    queue.push_back((start, 1));
    while let Some((current, depth)) = queue.pop_front() {
        if depth > max_depth {
            break;
        }
        if targets.contains(&current) {
            let mut path = vec![current];
            let mut node = current;
            while let Some(Some(prev)) = parent.get(&node) {
                path.push(*prev);
                node = *prev;
            }
            // Built from the target back to the start: for a forward search that is reversed
            // driving order; for a backward search it already is driving order.
            if forward {
                path.reverse();
            }
            return Some(path);
        }
        let block = map.roadblock(current);
        let neighbors = if forward { &block.successors } else { &block.predecessors };
        for &next in neighbors {
            if let std::collections::hash_map::Entry::Vacant(e) = parent.entry(next) {
                e.insert(Some(current));
                queue.push_back((next, depth + 1));
            }
        }
    }
    None
}

/// The polygon of a roadblock: the union of its lanes.
fn roadblock_polygon(map: &Map, roadblock: RoadblockId) -> MultiPolygon<f64> {
    let mut union = MultiPolygon::new(vec![]);
    for &l in &map.roadblock(roadblock).lanes {
        union = union.union(&MultiPolygon::new(vec![map.lane(l).polygon().clone()]));
    }
    union
}

/// Cuts the route where a connector overlaps an earlier connector of the route (a loop through
/// the same intersection).
fn remove_route_loops(map: &Map, route: &mut Vec<RoadblockId>, min_overlap_area: f64) {
    let mut seen: Vec<MultiPolygon<f64>> = Vec::new();
    for idx in 0..route.len() {
        if map.roadblock(route[idx]).kind != RoadblockKind::Connector {
            continue;
        }
        let poly = roadblock_polygon(map, route[idx]);
        if idx > 0 && seen.iter().any(|s| s.intersection(&poly).unsigned_area() > min_overlap_area) {
            route.truncate(idx);
            return;
        }
        seen.push(poly);
    }
}

/// Corrects the route at iteration 0 (`route_roadblock_correction`): prepends the path from the
/// ego's roadblock when the ego starts off-route, fills gaps between unconnected roadblocks and
/// removes loops.
pub fn correct_route(map: &Map, ego: &EgoState, route: &Route, rings: &[Ring], cfg: &RouteConfig) -> Route {
    let mut ids = route.roadblocks().to_vec();
    if ids.is_empty() {
        return route.clone();
    }
    if let Some((start, start_candidates)) = current_roadblock_candidates(map, ego, route, rings, cfg)
        && !ids.contains(&start)
    {
        if let Some(path) = bfs_roadblocks(map, ids[0], &start_candidates, cfg.search_depth_backward, false) {
            // `path` runs from the ego's roadblock to the first route roadblock.
            let prefix = &path[..path.len() - 1];
            ids.splice(0..0, prefix.iter().copied());
        } else {
            let heads: Vec<RoadblockId> = ids.iter().take(3).copied().collect();
            if let Some(path) = bfs_roadblocks(map, start, &heads, cfg.search_depth_forward, true)
                && let Some(&joined) = path.last()
            {
                let end = ids.iter().position(|&r| r == joined).unwrap_or(0);
                let mut corrected = path.clone();
                corrected.extend_from_slice(&ids[end + 1..]);
                ids = corrected;
            }
        }
    }
    let mut filled: Vec<RoadblockId> = Vec::with_capacity(ids.len());
    for i in 0..ids.len() {
        filled.push(ids[i]);
        if i + 1 == ids.len() || map.roadblock(ids[i + 1]).predecessors.contains(&ids[i]) {
            continue;
        }
        if let Some(path) = bfs_roadblocks(map, ids[i], &[ids[i + 1]], cfg.search_depth_forward, true)
            && path.len() >= 3
        {
            filled.extend_from_slice(&path[1..path.len() - 1]);
        }
    }
    remove_route_loops(map, &mut filled, cfg.loop_overlap_area);
    Route::new(map, &filled)
}

/// The on-route lane to start the centerline from (`_get_starting_lane`): among on-route lanes
/// containing the rear axle the one with the smallest heading error; otherwise the first route
/// lane containing the centre, else the route lane nearest to the footprint.
pub fn starting_lane(
    map: &Map,
    ego: &EgoState,
    vehicle: &VehicleParameters,
    route: &Route,
    rings: &[Ring],
) -> Option<LaneId> {
    let p = ego.rear_axle.point();
    let containing = route
        .lanes()
        .iter()
        .filter(|&&l| rings[l].contains(p))
        .map(|&l| (l, nearest_vertex_errors(map, l, p, ego.rear_axle.heading).0))
        .min_by(|a, b| a.1.total_cmp(&b.1));
    if let Some((l, _)) = containing {
        return Some(l);
    }
    let center = ego.center(vehicle).point();
    if let Some(&l) = route.lanes().iter().find(|&&l| rings[l].contains(center)) {
        return Some(l);
    }
    let footprint = Rect::from_box(&ego.footprint(vehicle));
    route
        .lanes()
        .iter()
        .map(|&l| (l, rings[l].rect_distance(&footprint)))
        .min_by(|a, b| a.1.total_cmp(&b.1))
        .map(|(l, _)| l)
}

#[derive(Debug, Clone, Copy, PartialEq)]
struct Frontier {
    dist: f64,
    order: usize,
    lane: LaneId,
    depth: usize,
}

impl Eq for Frontier {}

impl Ord for Frontier {
    fn cmp(&self, other: &Self) -> Ordering {
        // Min-heap on distance, then on insertion order (PDM scans its list for the minimum).
        other.dist.total_cmp(&self.dist).then(other.order.cmp(&self.order))
    }
}

impl PartialOrd for Frontier {
    fn partial_cmp(&self, other: &Self) -> Option<Ordering> {
        Some(self.cmp(other))
    }
}

/// Lane sequence from `start` to a lane of the last roadblock in the `depth`-roadblock window
/// of the route that begins at the start lane's roadblock (Dijkstra, cost = baseline length).
/// When the target cannot be reached, the cheapest among the deepest expanded lanes ends it.
pub fn lane_plan(map: &Map, route: &Route, start: LaneId, depth: usize) -> Vec<LaneId> {
    let blocks = route.roadblocks();
    let start_block = map.lane(start).roadblock;
    let start_idx = blocks.iter().position(|&r| r == start_block).unwrap_or(0);
    let Some(&target) = blocks[start_idx..].iter().take(depth.max(1)).next_back() else {
        return vec![start];
    };
    let mut parent: HashMap<LaneId, Option<LaneId>> = HashMap::new();
    let mut best: HashMap<LaneId, f64> = HashMap::new();
    let mut expanded: HashMap<LaneId, (f64, usize)> = HashMap::new();
    let mut heap = BinaryHeap::new();
    let mut order = 0usize;
    parent.insert(start, None);
    best.insert(start, 1.0);
    heap.push(Frontier { dist: 1.0, order, lane: start, depth: 1 });
    let mut end = None;
    while let Some(f) = heap.pop() {
        if expanded.contains_key(&f.lane) || best.get(&f.lane).is_some_and(|&d| d < f.dist) {
            continue;
        }
        if map.lane(f.lane).roadblock == target {
            end = Some(f.lane);
            break;
        }
        expanded.insert(f.lane, (f.dist, f.depth));
        for &next in &map.lane(f.lane).successors {
            if !route.contains_lane(next) || expanded.contains_key(&next) {
                continue;
            }
            let alt = f.dist + map.lane(next).centerline.length();
            if best.get(&next).is_none_or(|&d| alt < d) {
                best.insert(next, alt);
                parent.insert(next, Some(f.lane));
                order += 1;
                heap.push(Frontier { dist: alt, order, lane: next, depth: f.depth + 1 });
            }
        }
    }
    let end = end.unwrap_or_else(|| {
        let max_depth = expanded.values().map(|v| v.1).max().unwrap_or(1);
        expanded
            .iter()
            .filter(|(_, v)| v.1 == max_depth)
            .min_by(|a, b| a.1.0.total_cmp(&b.1.0).then(a.0.cmp(b.0)))
            .map(|(&l, _)| l)
            .unwrap_or(start)
    });
    let mut plan = vec![end];
    let mut node = end;
    while let Some(Some(prev)) = parent.get(&node) {
        plan.push(*prev);
        node = *prev;
    }
    plan.reverse();
    plan
}

/// The discrete centerline: the lane plan's baselines concatenated.
pub fn discrete_centerline(map: &Map, plan: &[LaneId]) -> Vec<[f64; 2]> {
    plan.iter().flat_map(|&l| map.lane(l).centerline.points().iter().copied()).collect()
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::geometry::{Polyline, Pose};
    use crate::map::{Lane, LaneKind, Roadblock};

    /// A chain of straight roadblocks along +x, each `len` long with `lanes` lanes of 3.5 m
    /// (lane 0 of each block is the rightmost, centred on y = 0).
    pub(crate) fn straight_road(blocks: usize, len: f64, lanes: usize, speed_limit: f64) -> Map {
        let mut map = Map::default();
        for b in 0..blocks {
            let mut ids = Vec::new();
            for k in 0..lanes {
                let id = map.lanes.len();
                let y = 3.5 * k as f64;
                let x0 = b as f64 * len;
                let pts: Vec<[f64; 2]> = (0..=10).map(|i| [x0 + len * i as f64 / 10.0, y]).collect();
                let c = Polyline::new(pts);
                let mut lane =
                    Lane::new(id, LaneKind::Lane, b, c.clone(), c.offset(1.75), c.offset(-1.75), Some(speed_limit));
                if b > 0 {
                    lane.predecessors.push(id - lanes);
                }
                if b + 1 < blocks {
                    lane.successors.push(id + lanes);
                }
                if k > 0 {
                    lane.right_neighbor = Some(id - 1);
                }
                if k + 1 < lanes {
                    lane.left_neighbor = Some(id + 1);
                }
                map.lanes.push(lane);
                ids.push(id);
            }
            ids.reverse();
            map.roadblocks.push(Roadblock {
                id: b,
                kind: RoadblockKind::Roadblock,
                lanes: ids,
                successors: if b + 1 < blocks { vec![b + 1] } else { vec![] },
                predecessors: if b > 0 { vec![b - 1] } else { vec![] },
                intersection: None,
            });
        }
        map.validate().expect("test map is consistent");
        map
    }

    pub(crate) fn lane_rings(map: &Map) -> Vec<Ring> {
        map.lanes.iter().map(|l| Ring::from_polygon(l.polygon())).collect()
    }

    fn ego_at(x: f64, y: f64) -> EgoState {
        EgoState { rear_axle: Pose::new(x, y, 0.0), ..Default::default() }
    }

    #[test]
    fn route_correction_prepends_the_ego_roadblock() {
        let map = straight_road(4, 30.0, 1, 15.0);
        let rings = lane_rings(&map);
        let route = Route::new(&map, &[2, 2, 3]);
        assert_eq!(route.roadblocks(), &[2, 3]);
        let fixed = correct_route(&map, &ego_at(5.0, 0.0), &route, &rings, &RouteConfig::default());
        assert_eq!(fixed.roadblocks(), &[0, 1, 2, 3]);
        // A gap in the route is filled.
        let gappy = Route::new(&map, &[0, 3]);
        let fixed = correct_route(&map, &ego_at(5.0, 0.0), &gappy, &rings, &RouteConfig::default());
        assert_eq!(fixed.roadblocks(), &[0, 1, 2, 3]);
    }

    #[test]
    fn centerline_follows_the_route_lanes() {
        let map = straight_road(3, 30.0, 2, 15.0);
        let rings = lane_rings(&map);
        let route = Route::new(&map, &[0, 1, 2]);
        let ego = ego_at(5.0, 3.4);
        let start = starting_lane(&map, &ego, &VehicleParameters::PACIFICA, &route, &rings);
        assert_eq!(start, Some(1));
        let plan = lane_plan(&map, &route, 1, 30);
        assert_eq!(plan, vec![1, 3, 5]);
        let line = discrete_centerline(&map, &plan);
        assert!(line.iter().all(|p| (p[1] - 3.5).abs() < 1e-9));
        assert!((line.last().unwrap()[0] - 90.0).abs() < 1e-9);
    }
}
