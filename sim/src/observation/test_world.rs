//! Small hand-made worlds for the observation tests and the timing run.

use crate::geometry::{Polyline, Pose};
use crate::map::{Crosswalk, Lane, LaneKind, Map, Roadblock, RoadblockKind};
use crate::state::{AgentKind, AgentState, EgoState, TrackedObject};

pub const HALF_LANE_M: f64 = 1.75;

pub fn lane(id: usize, kind: LaneKind, roadblock: usize, pts: Vec<[f64; 2]>, limit: Option<f64>) -> Lane {
    let c = Polyline::new(pts);
    Lane::new(id, kind, roadblock, c.clone(), c.offset(HALF_LANE_M), c.offset(-HALF_LANE_M), limit)
}

pub fn roadblock(id: usize, kind: RoadblockKind, lanes: Vec<usize>) -> Roadblock {
    Roadblock { id, kind, lanes, successors: vec![], predecessors: vec![], intersection: None }
}

pub fn line(a: [f64; 2], b: [f64; 2], step: f64) -> Vec<[f64; 2]> {
    let n = ((b[0] - a[0]).hypot(b[1] - a[1]) / step).ceil().max(1.0) as usize;
    (0..=n)
        .map(|i| {
            let t = i as f64 / n as f64;
            [a[0] + t * (b[0] - a[0]), a[1] + t * (b[1] - a[1])]
        })
        .collect()
}

pub fn connect(map: &mut Map, from: usize, to: usize) {
    map.lanes[from].successors.push(to);
    map.lanes[to].predecessors.push(from);
    let (ra, rb) = (map.lanes[from].roadblock, map.lanes[to].roadblock);
    if !map.roadblocks[ra].successors.contains(&rb) {
        map.roadblocks[ra].successors.push(rb);
        map.roadblocks[rb].predecessors.push(ra);
    }
}

/// A T-junction: lane 0 (roadblock 0) runs east from (−100, 0) to (0, 0); connector 1
/// (roadblock 1) goes straight to (20, 0), connector 2 (roadblock 2) turns left on a 10 m
/// radius to (10, 10); lane 3 (roadblock 3) continues east to (120, 0); lane 4 (roadblock 4)
/// runs north from (10, 10) to (10, 110); lane 5 (roadblock 0) is lane 0's left neighbour at
/// y = 3.5 and ends at x = 0. A crosswalk spans lane 3 at x = 30. Speed limits 13 m/s on
/// lanes, none on connectors' own records. Route: 0 → 2 → 4 (the left turn).
pub fn t_junction() -> (Map, Vec<usize>) {
    use LaneKind::*;
    let arc: Vec<[f64; 2]> = (0..=16)
        .map(|i| {
            let phi = std::f64::consts::FRAC_PI_2 * i as f64 / 16.0;
            [10.0 * phi.sin(), 10.0 * (1.0 - phi.cos())]
        })
        .collect();
    let mut map = Map::default();
    map.lanes = vec![
        lane(0, Lane, 0, line([-100.0, 0.0], [0.0, 0.0], 1.0), Some(13.0)),
        lane(1, Connector, 1, line([0.0, 0.0], [20.0, 0.0], 1.0), None),
        lane(2, Connector, 2, arc, None),
        lane(3, Lane, 3, line([20.0, 0.0], [120.0, 0.0], 1.0), Some(13.0)),
        lane(4, Lane, 4, line([10.0, 10.0], [10.0, 110.0], 1.0), Some(11.0)),
        lane(5, Lane, 0, line([-100.0, 3.5], [0.0, 3.5], 1.0), Some(13.0)),
    ];
    map.roadblocks = vec![
        roadblock(0, RoadblockKind::Roadblock, vec![5, 0]),
        roadblock(1, RoadblockKind::Connector, vec![1]),
        roadblock(2, RoadblockKind::Connector, vec![2]),
        roadblock(3, RoadblockKind::Roadblock, vec![3]),
        roadblock(4, RoadblockKind::Roadblock, vec![4]),
    ];
    map.crosswalks = vec![Crosswalk { id: 0, outline: vec![[28.0, -4.0], [32.0, -4.0], [32.0, 4.0], [28.0, 4.0]] }];
    map.lanes[0].left_neighbor = Some(5);
    map.lanes[5].right_neighbor = Some(0);
    connect(&mut map, 0, 1);
    connect(&mut map, 0, 2);
    connect(&mut map, 1, 3);
    connect(&mut map, 2, 4);
    map.validate().expect("valid test map");
    (map, vec![0, 2, 4])
}

/// An ego history of `n` states driving east along y = `y` at `speed`, the last at x = `x`.
pub fn ego_history(n: usize, x: f64, y: f64, speed: f64) -> Vec<EgoState> {
    (0..n)
        .map(|k| {
            let back = (n - 1 - k) as f64;
            EgoState {
                time_s: 10.0 - 0.1 * back,
                rear_axle: Pose::new(x - speed * 0.1 * back, y, 0.0),
                velocity: [speed, 0.0],
                ..Default::default()
            }
        })
        .collect()
}

pub fn agent(id: u32, kind: AgentKind, pose: Pose, velocity: [f64; 2]) -> TrackedObject {
    TrackedObject { id, kind, state: AgentState { center: pose, velocity }, length: 4.5, width: 1.9 }
}

/// A grid town for timing: `n × n` intersections 100 m apart, two lanes each way on every
/// road (points every metre), straight/left/right connectors at every junction and a
/// crosswalk on each approach. Returns the map and an eastbound route along the middle row.
pub fn grid_town(n: usize) -> (Map, Vec<usize>) {
    const SPACING: f64 = 100.0;
    const HALF_JUNCTION: f64 = 12.0;
    let mut map = Map::default();
    let dirs: [[f64; 2]; 4] = [[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0], [0.0, -1.0]];
    let center = |i: usize, j: usize| [i as f64 * SPACING, j as f64 * SPACING];
    let in_grid = |i: isize, j: isize| i >= 0 && j >= 0 && (i as usize) < n && (j as usize) < n;
    // (i, j, dir) → [inner lane, outer lane] of the segment leaving junction (i, j) along dir.
    let mut segment_lanes = std::collections::HashMap::new();
    let offset = |d: [f64; 2], k: usize| {
        let left = [-d[1], d[0]];
        let o = HALF_LANE_M + 2.0 * HALF_LANE_M * k as f64;
        [-left[0] * o, -left[1] * o]
    };
    for i in 0..n {
        for j in 0..n {
            for (di, d) in dirs.iter().enumerate() {
                let (ni, nj) = (i as isize + d[0] as isize, j as isize + d[1] as isize);
                if !in_grid(ni, nj) {
                    continue;
                }
                let (a, b) = (center(i, j), center(ni as usize, nj as usize));
                let rb = map.roadblocks.len();
                let mut ids = vec![];
                for k in 0..2 {
                    let o = offset(*d, k);
                    let s = [a[0] + d[0] * HALF_JUNCTION + o[0], a[1] + d[1] * HALF_JUNCTION + o[1]];
                    let e = [b[0] - d[0] * HALF_JUNCTION + o[0], b[1] - d[1] * HALF_JUNCTION + o[1]];
                    let id = map.lanes.len();
                    map.lanes.push(lane(id, LaneKind::Lane, rb, line(s, e, 1.0), Some(13.4)));
                    ids.push(id);
                }
                map.lanes[ids[0]].right_neighbor = Some(ids[1]);
                map.lanes[ids[1]].left_neighbor = Some(ids[0]);
                map.roadblocks.push(roadblock(rb, RoadblockKind::Roadblock, ids.clone()));
                segment_lanes.insert((i, j, di), ids);
            }
        }
    }
    for i in 0..n {
        for j in 0..n {
            let c = center(i, j);
            for (din, d) in dirs.iter().enumerate() {
                // Incoming along d: the segment leaving the junction behind us.
                let (pi, pj) = (i as isize - d[0] as isize, j as isize - d[1] as isize);
                if !in_grid(pi, pj) {
                    continue;
                }
                let incoming = segment_lanes[&(pi as usize, pj as usize, din)].clone();
                let p = [c[0] - d[0] * (HALF_JUNCTION - 1.0), c[1] - d[1] * (HALF_JUNCTION - 1.0)];
                let across = [-d[1] * 8.0, d[0] * 8.0];
                let along = [d[0] * 1.5, d[1] * 1.5];
                map.crosswalks.push(Crosswalk {
                    id: map.crosswalks.len(),
                    outline: vec![
                        [p[0] - across[0] - along[0], p[1] - across[1] - along[1]],
                        [p[0] + across[0] - along[0], p[1] + across[1] - along[1]],
                        [p[0] + across[0] + along[0], p[1] + across[1] + along[1]],
                        [p[0] - across[0] + along[0], p[1] - across[1] + along[1]],
                    ],
                });
                // (turn, lane index in, lane index out): straight both lanes, left from the
                // inner lane, right from the outer lane.
                for (turn, kin, kout) in [(0usize, 0usize, 0usize), (0, 1, 1), (1, 0, 0), (3, 1, 1)] {
                    let dout = (din + turn) % 4;
                    let Some(outgoing) = segment_lanes.get(&(i, j, dout)).cloned() else { continue };
                    let from = incoming[kin];
                    let to = outgoing[kout];
                    let p0 = *map.lanes[from].centerline.points().last().expect("lane points");
                    let p2 = map.lanes[to].centerline.points()[0];
                    let e = dirs[dout];
                    // Control point: where the incoming and outgoing lines cross.
                    let cross = d[0] * e[1] - d[1] * e[0];
                    let ctrl = if cross.abs() < 1e-9 {
                        [(p0[0] + p2[0]) / 2.0, (p0[1] + p2[1]) / 2.0]
                    } else {
                        let w = [p2[0] - p0[0], p2[1] - p0[1]];
                        let t = (w[0] * e[1] - w[1] * e[0]) / cross;
                        [p0[0] + d[0] * t, p0[1] + d[1] * t]
                    };
                    let pts: Vec<[f64; 2]> = (0..=20)
                        .map(|s| {
                            let t = s as f64 / 20.0;
                            let u = 1.0 - t;
                            [
                                u * u * p0[0] + 2.0 * u * t * ctrl[0] + t * t * p2[0],
                                u * u * p0[1] + 2.0 * u * t * ctrl[1] + t * t * p2[1],
                            ]
                        })
                        .collect();
                    let rb = map.roadblocks.len();
                    let id = map.lanes.len();
                    map.lanes.push(lane(id, LaneKind::Connector, rb, pts, None));
                    map.roadblocks.push(roadblock(rb, RoadblockKind::Connector, vec![id]));
                    connect(&mut map, from, id);
                    connect(&mut map, id, to);
                }
            }
        }
    }
    map.validate().expect("valid grid town");
    // Eastbound along the middle row: segment, straight connector of the inner lane, ...
    let row = n / 2;
    let mut route = vec![];
    for i in 0..n - 1 {
        let seg = &segment_lanes[&(i, row, 0)];
        route.push(map.lanes[seg[0]].roadblock);
        if i + 1 < n - 1 {
            let straight = map.lanes[seg[0]]
                .successors
                .iter()
                .copied()
                .find(|&c| {
                    let next = map.lanes[c].successors[0];
                    segment_lanes[&(i + 1, row, 0)].contains(&next)
                })
                .expect("straight connector");
            route.push(map.lanes[straight].roadblock);
        }
    }
    (map, route)
}
