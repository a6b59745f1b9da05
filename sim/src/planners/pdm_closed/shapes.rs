//! Small allocation-free planar predicates for PDM's hot loops: rectangles with precomputed
//! corners, rings (simple polygons), polylines; overlap and distance tests with box prefilters.
//! (Shapely does this work in tuplan; `geo` is used only off the hot path.)

use crate::geometry::{OrientedBox, Pose};

/// Axis-aligned box `[min_x, min_y, max_x, max_y]` (m).
pub type Aabb = [f64; 4];

/// Bounding box of `points`; for no points the empty box `[∞, ∞, −∞, −∞]`, which overlaps nothing.
pub fn aabb_of(points: &[[f64; 2]]) -> Aabb {
    let mut bb = [f64::INFINITY, f64::INFINITY, f64::NEG_INFINITY, f64::NEG_INFINITY];
    for p in points {
        bb[0] = bb[0].min(p[0]);
        bb[1] = bb[1].min(p[1]);
        bb[2] = bb[2].max(p[0]);
        bb[3] = bb[3].max(p[1]);
    }
    bb
}

/// Whether two boxes, each grown by `margin`, overlap.
pub fn aabb_overlap(a: &Aabb, b: &Aabb, margin: f64) -> bool {
    a[0] - margin <= b[2] && b[0] - margin <= a[2] && a[1] - margin <= b[3] && b[1] - margin <= a[3]
}

/// Distance between two boxes (0 when they overlap): a lower bound of the distance between
/// anything inside them.
pub fn aabb_distance(a: &Aabb, b: &Aabb) -> f64 {
    let dx = (a[0] - b[2]).max(b[0] - a[2]).max(0.0);
    let dy = (a[1] - b[3]).max(b[1] - a[3]).max(0.0);
    dx.hypot(dy)
}

/// Distance from a point to a box (0 inside).
pub fn aabb_point_distance(a: &Aabb, p: [f64; 2]) -> f64 {
    let dx = (a[0] - p[0]).max(p[0] - a[2]).max(0.0);
    let dy = (a[1] - p[1]).max(p[1] - a[3]).max(0.0);
    dx.hypot(dy)
}

/// Corner order of [`Rect`]: front-left, front-right, rear-right, rear-left.
pub const FRONT_LEFT: usize = 0;
/// Index of the front-right corner in [`Rect::corners`].
pub const FRONT_RIGHT: usize = 1;

/// An oriented rectangle with its corners and bounding box computed once.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Rect {
    /// Corners in front-left, front-right, rear-right, rear-left order.
    pub corners: [[f64; 2]; 4],
    /// Centre (m).
    pub center: [f64; 2],
    /// Heading of the box (rad).
    pub heading: f64,
    /// Bounding box of the corners.
    pub aabb: Aabb,
}

impl Rect {
    /// The `length × width` rectangle (m) centred on `center` and aligned with its heading.
    pub fn new(center: Pose, length: f64, width: f64) -> Self {
        Self::from_box(&OrientedBox::new(center, length, width))
    }

    /// The box's rectangle, corners and bounding box precomputed.
    pub fn from_box(b: &OrientedBox) -> Self {
        let corners = b.corners();
        Self { corners, center: b.center.point(), heading: b.center.heading, aabb: aabb_of(&corners) }
    }

    /// The same rectangle moved by `d`.
    pub fn translated(&self, d: [f64; 2]) -> Self {
        let mut r = *self;
        for c in &mut r.corners {
            c[0] += d[0];
            c[1] += d[1];
        }
        r.center = [r.center[0] + d[0], r.center[1] + d[1]];
        r.aabb = [r.aabb[0] + d[0], r.aabb[1] + d[1], r.aabb[2] + d[0], r.aabb[3] + d[1]];
        r
    }

    /// Separating-axis overlap test; touching counts as overlap.
    pub fn intersects(&self, other: &Rect) -> bool {
        if !aabb_overlap(&self.aabb, &other.aabb, 0.0) {
            return false;
        }
        for poly in [&self.corners, &other.corners] {
            for i in 0..2 {
                let e = [poly[i + 1][0] - poly[i][0], poly[i + 1][1] - poly[i][1]];
                let axis = [-e[1], e[0]];
                let (alo, ahi) = project_corners(&self.corners, axis);
                let (blo, bhi) = project_corners(&other.corners, axis);
                if ahi < blo || bhi < alo {
                    return false;
                }
            }
        }
        true
    }

    /// Whether `p` lies inside the rectangle or on its boundary.
    pub fn contains_point(&self, p: [f64; 2]) -> bool {
        // Inside a convex quadrilateral iff on the same side of all four edges.
        let mut sign = 0.0;
        for i in 0..4 {
            let a = self.corners[i];
            let b = self.corners[(i + 1) % 4];
            let cross = (b[0] - a[0]) * (p[1] - a[1]) - (b[1] - a[1]) * (p[0] - a[0]);
            if cross != 0.0 {
                if sign != 0.0 && cross.signum() != sign {
                    return false;
                }
                sign = cross.signum();
            }
        }
        true
    }

    /// The four edges as corner pairs, in corner order (front, right side, rear, left side).
    pub fn edges(&self) -> [([f64; 2], [f64; 2]); 4] {
        let c = &self.corners;
        [(c[0], c[1]), (c[1], c[2]), (c[2], c[3]), (c[3], c[0])]
    }

    /// Polygon distance between two rectangles (0 when they overlap).
    pub fn distance(&self, other: &Rect) -> f64 {
        if self.intersects(other) {
            return 0.0;
        }
        let mut d = f64::INFINITY;
        for (a0, a1) in self.edges() {
            for (b0, b1) in other.edges() {
                d = d.min(segment_distance(a0, a1, b0, b1));
            }
        }
        d
    }

    /// Distance from the rectangle to a segment (0 when they touch).
    pub fn segment_distance(&self, p0: [f64; 2], p1: [f64; 2]) -> f64 {
        if self.contains_point(p0) || self.contains_point(p1) {
            return 0.0;
        }
        let mut d = f64::INFINITY;
        for (a, b) in self.edges() {
            d = d.min(segment_distance(a, b, p0, p1));
        }
        d
    }
}

fn project_corners(c: &[[f64; 2]; 4], axis: [f64; 2]) -> (f64, f64) {
    let mut lo = f64::INFINITY;
    let mut hi = f64::NEG_INFINITY;
    for p in c {
        let d = p[0] * axis[0] + p[1] * axis[1];
        lo = lo.min(d);
        hi = hi.max(d);
    }
    (lo, hi)
}

/// Distance from `p` to the closed segment `a`–`b` (to `a` when the segment is a point).
pub fn point_segment_distance(p: [f64; 2], a: [f64; 2], b: [f64; 2]) -> f64 {
    let d = [b[0] - a[0], b[1] - a[1]];
    let len2 = d[0] * d[0] + d[1] * d[1];
    let t = if len2 > 0.0 { (((p[0] - a[0]) * d[0] + (p[1] - a[1]) * d[1]) / len2).clamp(0.0, 1.0) } else { 0.0 };
    (a[0] + t * d[0] - p[0]).hypot(a[1] + t * d[1] - p[1])
}

fn orient(a: [f64; 2], b: [f64; 2], c: [f64; 2]) -> f64 {
    (b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0])
}

/// Whether two closed segments share a point.
pub fn segments_intersect(a0: [f64; 2], a1: [f64; 2], b0: [f64; 2], b1: [f64; 2]) -> bool {
    let d1 = orient(b0, b1, a0);
    let d2 = orient(b0, b1, a1);
    let d3 = orient(a0, a1, b0);
    let d4 = orient(a0, a1, b1);
    if ((d1 > 0.0 && d2 < 0.0) || (d1 < 0.0 && d2 > 0.0)) && ((d3 > 0.0 && d4 < 0.0) || (d3 < 0.0 && d4 > 0.0)) {
        return true;
    }
    let on = |p: [f64; 2], q: [f64; 2], r: [f64; 2], o: f64| {
        o == 0.0 && r[0] >= p[0].min(q[0]) && r[0] <= p[0].max(q[0]) && r[1] >= p[1].min(q[1]) && r[1] <= p[1].max(q[1])
    };
    on(b0, b1, a0, d1) || on(b0, b1, a1, d2) || on(a0, a1, b0, d3) || on(a0, a1, b1, d4)
}

/// Distance between the closed segments `a0`–`a1` and `b0`–`b1` (0 when they share a point).
pub fn segment_distance(a0: [f64; 2], a1: [f64; 2], b0: [f64; 2], b1: [f64; 2]) -> f64 {
    if segments_intersect(a0, a1, b0, b1) {
        return 0.0;
    }
    point_segment_distance(a0, b0, b1)
        .min(point_segment_distance(a1, b0, b1))
        .min(point_segment_distance(b0, a0, a1))
        .min(point_segment_distance(b1, a0, a1))
}

/// Edges per bounding box of a ring's point-in-polygon index.
const RING_CHUNK: usize = 8;

/// A simple polygon given by its ring (closing vertex not repeated) and bounding box.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Ring {
    /// Vertices in order (global, m), the closing vertex not repeated.
    pub points: Vec<[f64; 2]>,
    /// Bounding box of the vertices.
    pub aabb: Aabb,
    /// Bounding box of edges `[k·RING_CHUNK, (k+1)·RING_CHUNK)`: lane polygons have hundreds of
    /// vertices, and a ray only meets the few chunks that span the query's y.
    chunks: Vec<Aabb>,
}

impl Ring {
    /// A ring from its vertices; a repeated closing vertex is dropped.
    pub fn new(mut points: Vec<[f64; 2]>) -> Self {
        if points.len() > 1 && points.first() == points.last() {
            points.pop();
        }
        let aabb = aabb_of(&points);
        let n = points.len();
        let chunks = (0..n.div_ceil(RING_CHUNK))
            .map(|k| {
                let mut bb = aabb_of(&points[k * RING_CHUNK..((k + 1) * RING_CHUNK).min(n)]);
                // Include the closing vertex of the chunk's last edge.
                let closing = points[((k + 1) * RING_CHUNK).min(n) % n];
                bb = [bb[0].min(closing[0]), bb[1].min(closing[1]), bb[2].max(closing[0]), bb[3].max(closing[1])];
                bb
            })
            .collect();
        Self { points, aabb, chunks }
    }

    /// The exterior ring of `poly` (holes are ignored).
    pub fn from_polygon(poly: &geo::Polygon<f64>) -> Self {
        Self::new(poly.exterior().coords().map(|c| [c.x, c.y]).collect())
    }

    fn edges(&self) -> impl Iterator<Item = ([f64; 2], [f64; 2])> + '_ {
        let n = self.points.len();
        (0..n).map(move |i| (self.points[i], self.points[(i + 1) % n]))
    }

    /// Even–odd point-in-polygon test with a bounding-box prefilter.
    pub fn contains(&self, p: [f64; 2]) -> bool {
        if p[0] < self.aabb[0] || p[0] > self.aabb[2] || p[1] < self.aabb[1] || p[1] > self.aabb[3] {
            return false;
        }
        let n = self.points.len();
        let mut inside = false;
        for (k, bb) in self.chunks.iter().enumerate() {
            // A +x ray from p can only cross edges that span p's y and reach right of p.
            if p[1] < bb[1] || p[1] >= bb[3] || bb[2] <= p[0] {
                continue;
            }
            for i in k * RING_CHUNK..((k + 1) * RING_CHUNK).min(n) {
                let a = self.points[i];
                let b = self.points[(i + 1) % n];
                if (a[1] > p[1]) != (b[1] > p[1]) {
                    let x = a[0] + (p[1] - a[1]) / (b[1] - a[1]) * (b[0] - a[0]);
                    if p[0] < x {
                        inside = !inside;
                    }
                }
            }
        }
        inside
    }

    /// Distance from a point to the polygon (0 inside).
    pub fn point_distance(&self, p: [f64; 2]) -> f64 {
        if self.contains(p) {
            return 0.0;
        }
        self.edges().map(|(a, b)| point_segment_distance(p, a, b)).fold(f64::INFINITY, f64::min)
    }

    /// Polygon distance to a rectangle (0 when they overlap).
    pub fn rect_distance(&self, r: &Rect) -> f64 {
        if r.corners.iter().any(|&c| self.contains(c)) || self.points.first().is_some_and(|&p| r.contains_point(p)) {
            return 0.0;
        }
        // Chunks whose box is farther than the nearest edge so far cannot hold a nearer edge.
        let n = self.points.len();
        let mut d = f64::INFINITY;
        for (k, bb) in self.chunks.iter().enumerate() {
            if aabb_distance(bb, &r.aabb) > d {
                continue;
            }
            for i in k * RING_CHUNK..((k + 1) * RING_CHUNK).min(n) {
                d = d.min(r.segment_distance(self.points[i], self.points[(i + 1) % n]));
            }
        }
        d
    }

    /// Whether the rectangle lies inside the polygon (all corners inside, no edge crossing).
    pub fn contains_rect(&self, r: &Rect) -> bool {
        r.corners.iter().all(|&c| self.contains(c))
            && !self.edges().any(|(a, b)| r.edges().iter().any(|&(c, d)| segments_intersect(a, b, c, d)))
    }

    /// Distance to a polyline (0 when they touch).
    pub fn polyline_distance(&self, line: &[[f64; 2]]) -> f64 {
        if line.iter().any(|&p| self.contains(p)) {
            return 0.0;
        }
        let mut d = f64::INFINITY;
        for w in line.windows(2) {
            for (a, b) in self.edges() {
                d = d.min(segment_distance(a, b, w[0], w[1]));
            }
        }
        d
    }

    /// Whether the polyline comes within `distance` of the polygon (touching or inside counts):
    /// `polyline_distance(line) <= distance`, with the pairs of a segment and an edge chunk whose
    /// boxes are farther apart than `distance` skipped. A lane polygon of a recorded map has
    /// hundreds of edges and a corridor tens of segments; few pairs are near.
    /// `segment_aabbs[i]` is the box of `line[i]`–`line[i + 1]`.
    pub fn within_polyline(&self, line: &[[f64; 2]], segment_aabbs: &[Aabb], distance: f64) -> bool {
        if line.iter().any(|&p| self.contains(p)) {
            return true;
        }
        let n = self.points.len();
        line.windows(2).zip(segment_aabbs).any(|(w, bb)| {
            self.chunks.iter().enumerate().any(|(k, chunk)| {
                aabb_overlap(bb, chunk, distance)
                    && (k * RING_CHUNK..((k + 1) * RING_CHUNK).min(n))
                        .any(|i| segment_distance(self.points[i], self.points[(i + 1) % n], w[0], w[1]) <= distance)
            })
        })
    }

    /// Area-weighted centroid (shoelace); the vertex mean for degenerate rings.
    pub fn centroid(&self) -> [f64; 2] {
        let mut a = 0.0;
        let mut cx = 0.0;
        let mut cy = 0.0;
        for (p, q) in self.edges() {
            let cross = p[0] * q[1] - q[0] * p[1];
            a += cross;
            cx += (p[0] + q[0]) * cross;
            cy += (p[1] + q[1]) * cross;
        }
        if a.abs() < 1e-12 {
            let n = self.points.len().max(1) as f64;
            let s = self.points.iter().fold([0.0, 0.0], |s, p| [s[0] + p[0], s[1] + p[1]]);
            return [s[0] / n, s[1] / n];
        }
        [cx / (3.0 * a), cy / (3.0 * a)]
    }
}

/// A path buffered by a half width with square caps (PDM's driving corridor): the points within
/// `half_width` of the polyline (round joins, as shapely's default) plus a `half_width` deep
/// square at each end.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Corridor {
    points: Vec<[f64; 2]>,
    segment_aabbs: Vec<Aabb>,
    caps: Vec<Rect>,
    half_width: f64,
    aabb: Aabb,
}

impl Corridor {
    /// The corridor of `line` (m, global) at `half_width` on either side. A one-point line gives a
    /// disc; a zero-length end segment gets no cap.
    pub fn new(line: &[[f64; 2]], half_width: f64) -> Self {
        let points = line.to_vec();
        let n = points.len();
        let mut caps = Vec::with_capacity(2);
        if n >= 2 {
            for (end, before) in [(points[0], points[1]), (points[n - 1], points[n - 2])] {
                let d = [end[0] - before[0], end[1] - before[1]];
                let len = d[0].hypot(d[1]);
                if len > 0.0 {
                    let u = [d[0] / len, d[1] / len];
                    let c =
                        Pose::new(end[0] + u[0] * half_width / 2.0, end[1] + u[1] * half_width / 2.0, u[1].atan2(u[0]));
                    caps.push(Rect::new(c, half_width, 2.0 * half_width));
                }
            }
        }
        let segment_aabbs = points.windows(2).map(aabb_of).collect();
        let mut aabb = aabb_of(&points);
        for c in &caps {
            aabb = [aabb[0].min(c.aabb[0]), aabb[1].min(c.aabb[1]), aabb[2].max(c.aabb[2]), aabb[3].max(c.aabb[3])];
        }
        Self { points, segment_aabbs, caps, half_width, aabb }
    }

    /// The buffered polyline.
    pub fn points(&self) -> &[[f64; 2]] {
        &self.points
    }

    /// Whether the rectangle overlaps the corridor (touching counts).
    pub fn intersects_rect(&self, r: &Rect) -> bool {
        if !aabb_overlap(&self.aabb, &r.aabb, self.half_width) {
            return false;
        }
        if self.points.len() == 1 {
            return r.contains_point(self.points[0])
                || r.edges().iter().any(|&(a, b)| point_segment_distance(self.points[0], a, b) <= self.half_width);
        }
        self.caps.iter().any(|c| c.intersects(r))
            || self.points.windows(2).zip(&self.segment_aabbs).any(|(w, bb)| {
                aabb_overlap(bb, &r.aabb, self.half_width) && r.segment_distance(w[0], w[1]) <= self.half_width
            })
    }

    /// Whether the polygon comes within `half_width` of the polyline or overlaps an end cap.
    pub fn intersects_ring(&self, ring: &Ring) -> bool {
        aabb_overlap(&self.aabb, &ring.aabb, self.half_width)
            && (ring.within_polyline(&self.points, &self.segment_aabbs, self.half_width)
                || self.caps.iter().any(|c| ring.rect_distance(c) == 0.0))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rect_predicates() {
        let a = Rect::new(Pose::new(0.0, 0.0, 0.0), 4.0, 2.0);
        let b = Rect::new(Pose::new(6.0, 0.0, 0.0), 4.0, 2.0);
        assert!(!a.intersects(&b));
        assert!((a.distance(&b) - 2.0).abs() < 1e-12);
        assert!(a.intersects(&b.translated([-2.5, 0.0])));
        assert!(a.contains_point([1.9, 0.9]) && !a.contains_point([2.1, 0.0]));
        assert!((a.segment_distance([0.0, 3.0], [5.0, 3.0]) - 2.0).abs() < 1e-12);
    }

    #[test]
    fn pruned_polygon_tests_agree_with_the_full_scan() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        for case in 0..400 {
            // A wobbly lane-like ring of 20–300 vertices and a corridor line of 2–30 points.
            let n = rng.random_range(20..300);
            let (cx, cy) = (rng.random_range(-20.0..20.0), rng.random_range(-20.0..20.0));
            let ring = Ring::new(
                (0..n)
                    .map(|i| {
                        let a = i as f64 / n as f64 * std::f64::consts::TAU;
                        let r = rng.random_range(3.0..12.0);
                        [cx + 2.0 * r * a.cos(), cy + r * a.sin()]
                    })
                    .collect(),
            );
            let m = rng.random_range(2..30);
            let mut p = [rng.random_range(-60.0..60.0), rng.random_range(-60.0..60.0)];
            let line: Vec<[f64; 2]> = (0..m)
                .map(|_| {
                    p = [p[0] + rng.random_range(-4.0..4.0), p[1] + rng.random_range(-4.0..4.0)];
                    p
                })
                .collect();
            let boxes: Vec<Aabb> = line.windows(2).map(aabb_of).collect();
            let rect = Rect::new(Pose::new(p[0], p[1], rng.random_range(-3.0..3.0)), 5.0, 2.0);
            let brute = if rect.corners.iter().any(|&c| ring.contains(c)) || rect.contains_point(ring.points[0]) {
                0.0
            } else {
                ring.edges().map(|(a, b)| rect.segment_distance(a, b)).fold(f64::INFINITY, f64::min)
            };
            assert!((ring.rect_distance(&rect) - brute).abs() < 1e-9, "case {case}");
            let d = ring.polyline_distance(&line);
            for t in [0.0, 0.5, 1.0, 2.0, d, d * 0.999, d * 1.001] {
                assert_eq!(ring.within_polyline(&line, &boxes, t), d <= t, "case {case}: distance {d}, threshold {t}");
            }
        }
    }

    #[test]
    fn ring_predicates() {
        let ring = Ring::new(vec![[0.0, 0.0], [10.0, 0.0], [10.0, 4.0], [0.0, 4.0], [0.0, 0.0]]);
        assert_eq!(ring.points.len(), 4);
        assert!(ring.contains([5.0, 2.0]) && !ring.contains([11.0, 2.0]));
        assert!((ring.point_distance([13.0, 2.0]) - 3.0).abs() < 1e-12);
        let c = ring.centroid();
        assert!((c[0] - 5.0).abs() < 1e-12 && (c[1] - 2.0).abs() < 1e-12);
        let inside = Rect::new(Pose::new(5.0, 2.0, 0.0), 4.0, 2.0);
        assert!(ring.contains_rect(&inside) && ring.rect_distance(&inside) == 0.0);
        let outside = Rect::new(Pose::new(15.0, 2.0, 0.0), 4.0, 2.0);
        assert!((ring.rect_distance(&outside) - 3.0).abs() < 1e-12);
    }

    #[test]
    fn chunked_containment_matches_plain_ray_casting() {
        // A wavy strip with many vertices (like a lane polygon).
        let top: Vec<[f64; 2]> = (0..=100).map(|i| [i as f64, 2.0 + (i as f64 * 0.2).sin()]).collect();
        let mut pts = top.clone();
        pts.extend(top.iter().rev().map(|p| [p[0], p[1] - 3.5]));
        let ring = Ring::new(pts.clone());
        let plain = |p: [f64; 2]| {
            let mut inside = false;
            for i in 0..pts.len() {
                let (a, b) = (pts[i], pts[(i + 1) % pts.len()]);
                if (a[1] > p[1]) != (b[1] > p[1]) && p[0] < a[0] + (p[1] - a[1]) / (b[1] - a[1]) * (b[0] - a[0]) {
                    inside = !inside;
                }
            }
            inside
        };
        for i in 0..400 {
            let p = [(i as f64 * 0.37) % 104.0 - 2.0, (i as f64 * 0.113) % 6.0 - 2.5];
            assert_eq!(ring.contains(p), plain(p), "{p:?}");
        }
    }

    #[test]
    fn corridor_membership() {
        let corridor = Corridor::new(&[[0.0, 0.0], [20.0, 0.0]], 1.0);
        assert!(corridor.intersects_rect(&Rect::new(Pose::new(10.0, 1.8, 0.0), 2.0, 2.0)));
        assert!(!corridor.intersects_rect(&Rect::new(Pose::new(10.0, 2.2, 0.0), 2.0, 2.0)));
        // Square cap: the corridor reaches half a width past the end, corners included.
        assert!(corridor.intersects_rect(&Rect::new(Pose::new(20.9, 0.9, 0.0), 0.1, 0.1)));
        assert!(!corridor.intersects_rect(&Rect::new(Pose::new(21.2, 0.0, 0.0), 0.2, 0.2)));
        assert!(corridor.intersects_rect(&Rect::new(Pose::new(-0.9, -0.9, 0.0), 0.1, 0.1)));
    }
}
