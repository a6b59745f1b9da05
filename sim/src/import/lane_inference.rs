//! Lane connectivity inferred from geometry, for sources that give lane centerlines without a
//! graph (the GPUDrive / Nocturne JSON layout; ScenarioNet's nuScenes scenes).
//!
//! The inference fills the Waymo map structures ([`MapFeature`] lanes) that
//! [`super::waymo`] turns into a lane graph, so every Waymo-derived source shares one
//! conversion. Tolerances ([`Tolerances::DEFAULT`]):
//! - **Successor**: lane B follows lane A when A's last point lies within `join_distance` of
//!   B's first point and their headings there differ by at most `join_heading`.
//! - **Neighbour**: lane B is A's left (right) neighbour when at least two of A's points at
//!   25 %, 50 % and 75 % of its length project inside B, `neighbour_lateral` away to the left
//!   (right), with headings within `neighbour_heading`; the candidate with the most such
//!   points, then the smallest offset, wins. Lanes linked as successor/predecessor are never
//!   neighbours.
//! - **Intersection lanes** (Waymo's `interpolating`): a lane with a predecessor and a successor
//!   whose centerline crosses another lane's centerline that it is not linked to (sharing no
//!   end point, not a neighbour). Lanes inside junctions cross each other; lanes between
//!   junctions do not.
//! - **Boundaries**: for each centerline point, the nearest road-line or road-edge segment on
//!   each side within 4 m (found through a grid of `boundary_search`-metre cells) names the
//!   boundary line there; runs of points with the same line become Waymo boundary segments, and
//!   the Waymo conversion offsets the centerline by half a default lane where none qualifies.

use super::waymo::{BoundarySegment, LaneNeighbor, MapFeature};
use crate::geometry::{Polyline, distance, wrap_angle};

/// Farthest a road line or edge may be from a lane point to bound it (m; as the Waymo
/// conversion's limit).
const BOUNDARY_DISTANCE: f64 = 4.0;

/// Distances in metres, angles in radians.
#[derive(Debug, Clone, Copy)]
pub struct Tolerances {
    /// Farthest a lane's last point may lie from another lane's first point for a successor
    /// link (m); also how close two end points must be to count as shared in the
    /// intersection-lane test.
    pub join_distance: f64,
    /// Largest heading difference at such a join (rad).
    pub join_heading: f64,
    /// `(min, max)` unsigned lateral offset of a lane's sample points from a neighbour's
    /// centerline (m).
    pub neighbour_lateral: (f64, f64),
    /// Largest heading difference between a lane and a neighbour at the sample points (rad).
    pub neighbour_heading: f64,
    /// Cell size of the road-line grid (m); a query scans the 3 × 3 cells around a point, so
    /// this must be at least the 4 m boundary distance.
    pub boundary_search: f64,
}

impl Tolerances {
    /// The tolerances [`infer_lane_graph`] uses: joins within 1 m and 45°, neighbours 2–5.5 m
    /// apart within 25°, 5 m grid cells.
    pub const DEFAULT: Tolerances = Tolerances {
        join_distance: 1.0,
        join_heading: std::f64::consts::FRAC_PI_4,
        neighbour_lateral: (2.0, 5.5),
        neighbour_heading: 25.0 * std::f64::consts::PI / 180.0,
        boundary_search: 5.0,
    };
}

/// What the inference found, for the scenario notes.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct InferenceReport {
    /// Lane features inferred over (an id and at least two distinct finite points).
    pub lanes: usize,
    /// Directed successor links found (each also a predecessor link of the other lane).
    pub successor_links: usize,
    /// Left and right neighbours assigned, counted per lane and side.
    pub neighbour_links: usize,
    /// Lanes marked `interpolating` (inside an intersection).
    pub intersection_lanes: usize,
    /// Lanes with a boundary segment on at least one side.
    pub lanes_with_boundaries: usize,
}

impl InferenceReport {
    /// One sentence for [`crate::scenario::Scenario::notes`].
    pub fn note(&self) -> String {
        let t = Tolerances::DEFAULT;
        format!(
            "lane graph inferred from geometry ({} lanes): {} successor links (end within {} m of a start, headings \
             within {:.0} deg), {} neighbour links (offset {}-{} m, headings within {:.0} deg), {} intersection lanes \
             (crossing an unlinked lane); {} lanes have a road line or edge within 4 m beside them",
            self.lanes,
            self.successor_links,
            t.join_distance,
            t.join_heading.to_degrees(),
            self.neighbour_links,
            t.neighbour_lateral.0,
            t.neighbour_lateral.1,
            t.neighbour_heading.to_degrees(),
            self.intersection_lanes,
            self.lanes_with_boundaries,
        )
    }
}

fn points_of(f: &MapFeature) -> Vec<[f64; 2]> {
    f.lane
        .as_ref()
        .map(|l| l.polyline.iter().map(|p| [p.x.unwrap_or(f64::NAN), p.y.unwrap_or(f64::NAN)]).collect())
        .unwrap_or_default()
}

fn line_points(f: &MapFeature) -> Option<Vec<[f64; 2]>> {
    let line = f.road_line.as_ref().or(f.road_edge.as_ref())?;
    Some(line.polyline.iter().map(|p| [p.x.unwrap_or(f64::NAN), p.y.unwrap_or(f64::NAN)]).collect())
}

fn finite(points: &[[f64; 2]]) -> bool {
    points.iter().all(|p| p[0].is_finite() && p[1].is_finite())
}

/// `[min x, min y, max x, max y]`.
fn bbox(points: &[[f64; 2]]) -> [f64; 4] {
    points.iter().fold([f64::INFINITY, f64::INFINITY, f64::NEG_INFINITY, f64::NEG_INFINITY], |b, p| {
        [b[0].min(p[0]), b[1].min(p[1]), b[2].max(p[0]), b[3].max(p[1])]
    })
}

fn near(a: [f64; 4], b: [f64; 4], margin: f64) -> bool {
    a[0] - margin <= b[2] && b[0] - margin <= a[2] && a[1] - margin <= b[3] && b[1] - margin <= a[3]
}

/// Whether segments `ab` and `cd` properly cross.
fn segments_cross(a: [f64; 2], b: [f64; 2], c: [f64; 2], d: [f64; 2]) -> bool {
    let orient = |p: [f64; 2], q: [f64; 2], r: [f64; 2]| (q[0] - p[0]) * (r[1] - p[1]) - (q[1] - p[1]) * (r[0] - p[0]);
    let (d1, d2) = (orient(a, b, c), orient(a, b, d));
    let (d3, d4) = (orient(c, d, a), orient(c, d, b));
    d1 * d2 < 0.0 && d3 * d4 < 0.0
}

fn polylines_cross(a: &Polyline, b: &Polyline) -> bool {
    let (pa, pb) = (a.points(), b.points());
    pa.windows(2).any(|s| {
        let sb = bbox(s);
        pb.windows(2).any(|t| near(sb, bbox(t), 0.0) && segments_cross(s[0], s[1], t[0], t[1]))
    })
}

/// A road-line segment: the line's feature id and the segment's end points.
type LineSegment = (i64, [f64; 2], [f64; 2]);

/// Road-line and road-edge segments bucketed in square cells, for nearest-boundary queries.
struct SegmentGrid {
    cell: f64,
    buckets: std::collections::HashMap<(i64, i64), Vec<LineSegment>>,
}

impl SegmentGrid {
    fn new(features: &[MapFeature], cell: f64) -> Self {
        let mut buckets: std::collections::HashMap<(i64, i64), Vec<LineSegment>> = Default::default();
        let key = |p: [f64; 2]| ((p[0] / cell).floor() as i64, (p[1] / cell).floor() as i64);
        for f in features {
            let (Some(id), Some(pts)) = (f.id, line_points(f)) else { continue };
            if !finite(&pts) {
                continue;
            }
            for w in pts.windows(2) {
                // A segment goes into every cell its bounding box touches.
                let (k0, k1) = (
                    key([w[0][0].min(w[1][0]), w[0][1].min(w[1][1])]),
                    key([w[0][0].max(w[1][0]), w[0][1].max(w[1][1])]),
                );
                // Long segments span many cells; cap the loop (such segments are rare and straight).
                if (k1.0 - k0.0).abs() > 64 || (k1.1 - k0.1).abs() > 64 {
                    continue;
                }
                for i in k0.0..=k1.0 {
                    for j in k0.1..=k1.1 {
                        buckets.entry((i, j)).or_default().push((id, w[0], w[1]));
                    }
                }
            }
        }
        Self { cell, buckets }
    }

    /// The nearest segment's line on side `side` (+1 left, −1 right of the direction of travel)
    /// within the Waymo conversion's 4 m, for point `p` heading `h`.
    fn nearest(&self, p: [f64; 2], h: f64, side: f64) -> Option<i64> {
        let (ci, cj) = ((p[0] / self.cell).floor() as i64, (p[1] / self.cell).floor() as i64);
        let (s, c) = h.sin_cos();
        let mut best: Option<(i64, f64)> = None;
        for i in ci - 1..=ci + 1 {
            for j in cj - 1..=cj + 1 {
                for &(id, a, b) in self.buckets.get(&(i, j)).into_iter().flatten() {
                    let (dx, dy) = (b[0] - a[0], b[1] - a[1]);
                    let len2 = dx * dx + dy * dy;
                    let t = if len2 > 0.0 {
                        (((p[0] - a[0]) * dx + (p[1] - a[1]) * dy) / len2).clamp(0.0, 1.0)
                    } else {
                        0.0
                    };
                    let q = [a[0] + t * dx, a[1] + t * dy];
                    let (qx, qy) = (q[0] - p[0], q[1] - p[1]);
                    let lateral = c * qy - s * qx;
                    let d = qx.hypot(qy);
                    if lateral * side > 0.0 && d <= BOUNDARY_DISTANCE && best.is_none_or(|(_, bd)| d < bd) {
                        best = Some((id, d));
                    }
                }
            }
        }
        best.map(|b| b.0)
    }

    /// Boundary segments of one side of a lane (indices into its source polyline): runs of
    /// points whose nearest line on that side is the same.
    fn boundary_segments(&self, points: &[[f64; 2]], side: f64) -> Vec<BoundarySegment> {
        let n = points.len();
        let mut out: Vec<BoundarySegment> = vec![];
        for k in 0..n {
            let (a, b) = (points[k.saturating_sub(1)], points[(k + 1).min(n - 1)]);
            let h = (b[1] - a[1]).atan2(b[0] - a[0]);
            let Some(id) = self.nearest(points[k], h, side) else { continue };
            match out.last_mut() {
                Some(seg) if seg.boundary_feature_id == Some(id) && seg.lane_end_index == Some(k as i32 - 1) => {
                    seg.lane_end_index = Some(k as i32);
                }
                _ => out.push(BoundarySegment {
                    lane_start_index: Some(k as i32),
                    lane_end_index: Some(k as i32),
                    boundary_feature_id: Some(id),
                }),
            }
        }
        out
    }
}

struct LaneGeom {
    feature: usize,
    id: i64,
    line: Polyline,
    bbox: [f64; 4],
    start_heading: f64,
    end_heading: f64,
}

/// Fills `entry_lanes`, `exit_lanes`, neighbours, `interpolating` and candidate boundary
/// segments of every lane feature from geometry (replacing what was there). Lanes with fewer
/// than two distinct finite points are left alone (the conversion drops them).
pub fn infer_lane_graph(features: &mut [MapFeature]) -> InferenceReport {
    let _span = tracing::info_span!("infer_lane_graph", features = features.len()).entered();
    let tol = Tolerances::DEFAULT;
    let lanes: Vec<LaneGeom> = features
        .iter()
        .enumerate()
        .filter_map(|(i, f)| {
            let pts = points_of(f);
            if f.lane.is_none() || !finite(&pts) {
                return None;
            }
            let line = Polyline::new(pts);
            if line.len() < 2 {
                return None;
            }
            Some(LaneGeom {
                feature: i,
                id: f.id?,
                bbox: bbox(line.points()),
                start_heading: line.heading_at(0.0),
                end_heading: line.heading_at(line.length()),
                line,
            })
        })
        .collect();
    let n = lanes.len();
    let mut report = InferenceReport { lanes: n, ..Default::default() };

    // Successors.
    let mut exits: Vec<Vec<usize>> = vec![vec![]; n];
    let mut entries: Vec<Vec<usize>> = vec![vec![]; n];
    for (a, la) in lanes.iter().enumerate() {
        let end = *la.line.points().last().unwrap_or(&[f64::NAN; 2]);
        for (b, lb) in lanes.iter().enumerate() {
            if a == b {
                continue;
            }
            let start = lb.line.points()[0];
            if distance(end, start) <= tol.join_distance
                && wrap_angle(la.end_heading - lb.start_heading).abs() <= tol.join_heading
            {
                exits[a].push(b);
                entries[b].push(a);
                report.successor_links += 1;
            }
        }
    }

    // Neighbours.
    let linked = |a: usize, b: usize| exits[a].contains(&b) || entries[a].contains(&b);
    let mut left: Vec<Option<usize>> = vec![None; n];
    let mut right: Vec<Option<usize>> = vec![None; n];
    for (a, la) in lanes.iter().enumerate() {
        let len = la.line.length();
        let samples: Vec<([f64; 2], f64)> =
            [0.25, 0.5, 0.75].iter().map(|f| (la.line.point_at(f * len), la.line.heading_at(f * len))).collect();
        // (candidate, matches, summed |offset|) per side.
        let mut best: [Option<(usize, usize, f64)>; 2] = [None, None];
        for (b, lb) in lanes.iter().enumerate() {
            if a == b || linked(a, b) || !near(la.bbox, lb.bbox, tol.neighbour_lateral.1) {
                continue;
            }
            let mut counts = [(0usize, 0.0f64); 2];
            for &(p, h) in &samples {
                let proj = lb.line.project(p);
                let inside = proj.s > 0.0 && proj.s < lb.line.length();
                let off = proj.lateral.abs();
                let aligned = wrap_angle(lb.line.heading_at(proj.s) - h).abs() <= tol.neighbour_heading;
                if inside && aligned && off >= tol.neighbour_lateral.0 && off <= tol.neighbour_lateral.1 {
                    // `p` left of B (lateral > 0) means B is A's right neighbour.
                    let side = usize::from(proj.lateral > 0.0);
                    counts[side].0 += 1;
                    counts[side].1 += off;
                }
            }
            for side in 0..2 {
                let (m, off) = counts[side];
                if m < 2 {
                    continue;
                }
                let better = match best[side] {
                    None => true,
                    Some((_, bm, boff)) => m > bm || (m == bm && off / m as f64 <= boff / bm as f64),
                };
                if better {
                    best[side] = Some((b, m, off));
                }
            }
        }
        left[a] = best[0].map(|b| b.0);
        right[a] = best[1].map(|b| b.0);
        report.neighbour_links += best.iter().flatten().count();
    }

    // Intersection lanes.
    let mut crossing = vec![false; n];
    for a in 0..n {
        if entries[a].is_empty() || exits[a].is_empty() {
            continue;
        }
        let la = &lanes[a];
        let (sa, ea) = (la.line.points()[0], *la.line.points().last().unwrap_or(&[0.0; 2]));
        crossing[a] = lanes.iter().enumerate().any(|(b, lb)| {
            if a == b || linked(a, b) || left[a] == Some(b) || right[a] == Some(b) || !near(la.bbox, lb.bbox, 0.0) {
                return false;
            }
            let (sb, eb) = (lb.line.points()[0], *lb.line.points().last().unwrap_or(&[0.0; 2]));
            let shares_end =
                [sb, eb].iter().any(|q| distance(*q, sa) <= tol.join_distance || distance(*q, ea) <= tol.join_distance);
            !shares_end && polylines_cross(&la.line, &lb.line)
        });
    }
    report.intersection_lanes = crossing.iter().filter(|&&c| c).count();

    // Boundaries: per lane point, the nearest road line/edge segment on each side.
    let grid = SegmentGrid::new(features, tol.boundary_search);

    for (a, la) in lanes.iter().enumerate() {
        let ids = |v: &[usize]| v.iter().map(|&j| lanes[j].id).collect::<Vec<i64>>();
        let neighbor = |j: Option<usize>| -> Vec<LaneNeighbor> {
            j.map(|j| LaneNeighbor {
                feature_id: Some(lanes[j].id),
                self_start_index: Some(0),
                self_end_index: Some(la.line.len() as i32 - 1),
            })
            .into_iter()
            .collect()
        };
        let raw = points_of(&features[la.feature]);
        let (left_b, right_b) = (grid.boundary_segments(&raw, 1.0), grid.boundary_segments(&raw, -1.0));
        if !left_b.is_empty() || !right_b.is_empty() {
            report.lanes_with_boundaries += 1;
        }
        let (exit_ids, entry_ids, l, r) = (ids(&exits[a]), ids(&entries[a]), neighbor(left[a]), neighbor(right[a]));
        if let Some(lane) = features[la.feature].lane.as_mut() {
            lane.exit_lanes = exit_ids;
            lane.entry_lanes = entry_ids;
            lane.left_neighbors = l;
            lane.right_neighbors = r;
            lane.interpolating = Some(crossing[a]);
            lane.left_boundaries = left_b;
            lane.right_boundaries = right_b;
        }
    }
    report
}

#[cfg(test)]
mod tests {
    use super::super::waymo::{LaneCenter, MapPoint, PolylineFeature};
    use super::*;

    fn lane(id: i64, pts: &[[f64; 2]]) -> MapFeature {
        MapFeature {
            id: Some(id),
            lane: Some(LaneCenter {
                polyline: pts.iter().map(|p| MapPoint { x: Some(p[0]), y: Some(p[1]) }).collect(),
                ..Default::default()
            }),
            ..Default::default()
        }
    }

    fn line(id: i64, pts: &[[f64; 2]]) -> MapFeature {
        MapFeature {
            id: Some(id),
            road_line: Some(PolylineFeature {
                polyline: pts.iter().map(|p| MapPoint { x: Some(p[0]), y: Some(p[1]) }).collect(),
            }),
            ..Default::default()
        }
    }

    #[test]
    fn infers_successors_neighbours_and_intersection_lanes() {
        // Two parallel eastbound lanes 3.7 m apart, each continued by a lane; a northbound lane
        // through the middle of the continuation, itself linked before and after.
        let mut f = vec![
            lane(1, &[[0.0, 0.0], [50.0, 0.0]]),
            lane(2, &[[0.0, 3.7], [50.0, 3.7]]),
            lane(3, &[[50.0, 0.0], [80.0, 0.0]]),
            lane(4, &[[65.0, -30.0], [65.0, -10.0]]),
            lane(5, &[[65.0, -10.0], [65.0, 10.0]]),
            lane(6, &[[65.0, 10.0], [65.0, 30.0]]),
            line(9, &[[0.0, -1.85], [50.0, -1.85]]),
        ];
        let report = infer_lane_graph(&mut f);
        let l = |i: usize| f[i].lane.as_ref().unwrap();
        assert_eq!(l(0).exit_lanes, vec![3]);
        assert_eq!(l(2).entry_lanes, vec![1]);
        assert_eq!(l(0).left_neighbors.first().and_then(|n| n.feature_id), Some(2));
        assert_eq!(l(1).right_neighbors.first().and_then(|n| n.feature_id), Some(1));
        assert!(l(0).right_neighbors.is_empty());
        // Lane 5 crosses lane 3 and has a predecessor and a successor.
        assert_eq!(l(4).interpolating, Some(true));
        assert_eq!(l(2).interpolating, Some(false));
        assert!(!l(0).right_boundaries.is_empty());
        assert_eq!(report.successor_links, 3);
        assert_eq!(report.neighbour_links, 2);
        assert_eq!(report.intersection_lanes, 1);
    }
}
