//! Planar geometry shared by every part of the simulator.
//!
//! Conventions (nuPlan's): global frame in metres, x east / y north, headings in radians,
//! counter-clockwise positive. A local (ego) frame has x forward and y to the left.
//! Polygons and containment go through `geo`; this module only adds the SE(2) algebra and the
//! arc-length parameterised polylines that lanes, paths and trajectories are made of.

use geo::{Coord, LineString, Polygon};
use serde::{Deserialize, Serialize};

pub use asyncdriver_geometry::{unwrap_angles, wrap_angle};

/// A pose in SE(2): position and heading.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct Pose {
    /// Global x, east (m).
    pub x: f64,
    /// Global y, north (m).
    pub y: f64,
    /// Heading (rad), counter-clockwise from the x axis.
    pub heading: f64,
}

impl Pose {
    /// Pose at `(x, y)` (m) with `heading` (rad); the heading is not wrapped.
    pub const fn new(x: f64, y: f64, heading: f64) -> Self {
        Self { x, y, heading }
    }

    /// Position `[x, y]` (m).
    pub fn point(&self) -> [f64; 2] {
        [self.x, self.y]
    }

    /// Expresses a global pose in this pose's local frame.
    pub fn to_local(&self, global: &Pose) -> Pose {
        let [x, y] = self.point_to_local([global.x, global.y]);
        Pose::new(x, y, wrap_angle(global.heading - self.heading))
    }

    /// Expresses a local pose (in this pose's frame) in the global frame.
    pub fn to_global(&self, local: &Pose) -> Pose {
        let [x, y] = self.point_to_global([local.x, local.y]);
        Pose::new(x, y, wrap_angle(local.heading + self.heading))
    }

    /// Expresses a global point in this pose's local frame (x forward, y left).
    pub fn point_to_local(&self, p: [f64; 2]) -> [f64; 2] {
        let (s, c) = self.heading.sin_cos();
        let dx = p[0] - self.x;
        let dy = p[1] - self.y;
        [c * dx + s * dy, -s * dx + c * dy]
    }

    /// Expresses a point given in this pose's local frame (x forward, y left) in the global frame.
    pub fn point_to_global(&self, p: [f64; 2]) -> [f64; 2] {
        let (s, c) = self.heading.sin_cos();
        [self.x + c * p[0] - s * p[1], self.y + s * p[0] + c * p[1]]
    }

    /// Rotates a global vector into this pose's frame.
    pub fn vector_to_local(&self, v: [f64; 2]) -> [f64; 2] {
        let (s, c) = self.heading.sin_cos();
        [c * v[0] + s * v[1], -s * v[0] + c * v[1]]
    }

    /// Rotates a local vector into the global frame.
    pub fn vector_to_global(&self, v: [f64; 2]) -> [f64; 2] {
        let (s, c) = self.heading.sin_cos();
        [c * v[0] - s * v[1], s * v[0] + c * v[1]]
    }

    /// The pose moved by `d` metres along its own heading.
    pub fn forward(&self, d: f64) -> Pose {
        let (s, c) = self.heading.sin_cos();
        Pose::new(self.x + d * c, self.y + d * s, self.heading)
    }

    /// Euclidean distance between the two positions (m); headings are ignored.
    pub fn distance_to(&self, other: &Pose) -> f64 {
        (self.x - other.x).hypot(self.y - other.y)
    }
}

/// Euclidean distance between two points (m).
pub fn distance(a: [f64; 2], b: [f64; 2]) -> f64 {
    (a[0] - b[0]).hypot(a[1] - b[1])
}

/// An oriented rectangle: a vehicle, pedestrian or object footprint.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct OrientedBox {
    /// Geometric centre and heading.
    pub center: Pose,
    /// Extent along the heading (m).
    pub length: f64,
    /// Extent across the heading (m).
    pub width: f64,
}

/// Corner order used everywhere: front-left, front-right, rear-right, rear-left (nuPlan's
/// `Point2D` corner order for `OrientedBox.all_corners()` is FL, RL, RR, FR; we name them
/// explicitly instead of relying on an order).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Corner {
    /// Index 0: `(+length/2, +width/2)` in the box frame.
    FrontLeft = 0,
    /// Index 1: `(+length/2, −width/2)` in the box frame.
    FrontRight = 1,
    /// Index 2: `(−length/2, −width/2)` in the box frame.
    RearRight = 2,
    /// Index 3: `(−length/2, +width/2)` in the box frame.
    RearLeft = 3,
}

impl OrientedBox {
    /// Box centred on `center` (geometric centre, heading along the length), `length` × `width` (m).
    pub fn new(center: Pose, length: f64, width: f64) -> Self {
        Self { center, length, width }
    }

    /// Corners in [`Corner`] order.
    pub fn corners(&self) -> [[f64; 2]; 4] {
        let hl = self.length / 2.0;
        let hw = self.width / 2.0;
        [
            self.center.point_to_global([hl, hw]),
            self.center.point_to_global([hl, -hw]),
            self.center.point_to_global([-hl, -hw]),
            self.center.point_to_global([-hl, hw]),
        ]
    }

    /// The box as a closed `geo` polygon, corners in [`Corner`] order.
    pub fn polygon(&self) -> Polygon<f64> {
        let c = self.corners();
        let ring: Vec<Coord<f64>> =
            c.iter().chain(std::iter::once(&c[0])).map(|p| Coord { x: p[0], y: p[1] }).collect();
        Polygon::new(LineString::new(ring), vec![])
    }

    /// Radius of the circumscribed circle, for cheap pre-checks.
    pub fn circumradius(&self) -> f64 {
        0.5 * self.length.hypot(self.width)
    }

    /// Whether the segment from `a` to `b` meets the box: in the box frame the box is
    /// axis-aligned, so the segment is clipped against it (Liang–Barsky); touching counts, as in
    /// shapely's `intersects`.
    pub fn intersects_segment(&self, a: [f64; 2], b: [f64; 2]) -> bool {
        let pa = self.center.point_to_local(a);
        let pb = self.center.point_to_local(b);
        let (hl, hw) = (self.length / 2.0, self.width / 2.0);
        let d = [pb[0] - pa[0], pb[1] - pa[1]];
        let (mut t0, mut t1) = (0.0f64, 1.0f64);
        for (p, q) in [(-d[0], pa[0] + hl), (d[0], hl - pa[0]), (-d[1], pa[1] + hw), (d[1], hw - pa[1])] {
            if p == 0.0 {
                if q < 0.0 {
                    return false;
                }
            } else {
                let r = q / p;
                if p < 0.0 {
                    t0 = t0.max(r);
                } else {
                    t1 = t1.min(r);
                }
                if t0 > t1 {
                    return false;
                }
            }
        }
        true
    }

    /// Whether the point lies in the box (the boundary included).
    pub fn contains_point(&self, p: [f64; 2]) -> bool {
        let q = self.center.point_to_local(p);
        q[0].abs() <= self.length / 2.0 && q[1].abs() <= self.width / 2.0
    }

    /// Exact rectangle–rectangle overlap test (separating axis theorem); touching counts.
    pub fn intersects(&self, other: &OrientedBox) -> bool {
        if self.center.distance_to(&other.center) > self.circumradius() + other.circumradius() {
            return false;
        }
        let a = self.corners();
        let b = other.corners();
        for poly in [&a, &b] {
            for i in 0..2 {
                let p0 = poly[i];
                let p1 = poly[i + 1];
                let axis = [-(p1[1] - p0[1]), p1[0] - p0[0]];
                let proj = |pts: &[[f64; 2]; 4]| {
                    let mut lo = f64::INFINITY;
                    let mut hi = f64::NEG_INFINITY;
                    for p in pts {
                        let d = p[0] * axis[0] + p[1] * axis[1];
                        lo = lo.min(d);
                        hi = hi.max(d);
                    }
                    (lo, hi)
                };
                let (alo, ahi) = proj(&a);
                let (blo, bhi) = proj(&b);
                if ahi < blo || bhi < alo {
                    return false;
                }
            }
        }
        true
    }
}

/// Converts `[x, y]` to a `geo` coordinate.
pub fn to_coord(p: [f64; 2]) -> Coord<f64> {
    Coord { x: p[0], y: p[1] }
}

/// A `geo` polygon without holes from a ring of points; the ring is closed if its last point
/// differs from its first.
pub fn polygon_from_points(points: &[[f64; 2]]) -> Polygon<f64> {
    let mut ring: Vec<Coord<f64>> = points.iter().map(|p| to_coord(*p)).collect();
    if let (Some(first), Some(last)) = (ring.first().copied(), ring.last().copied())
        && first != last
    {
        ring.push(first);
    }
    Polygon::new(LineString::new(ring), vec![])
}

/// Result of projecting a point onto a polyline.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Projection {
    /// Arc length of the closest point (m), clamped to [0, length].
    pub s: f64,
    /// Signed lateral offset, positive to the left of the direction of travel (m).
    pub lateral: f64,
    /// Index of the segment holding the closest point.
    pub segment: usize,
    /// Euclidean distance to the closest point (m).
    pub distance: f64,
}

/// A polyline parameterised by arc length.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(from = "Vec<[f64; 2]>", into = "Vec<[f64; 2]>")]
pub struct Polyline {
    points: Vec<[f64; 2]>,
    /// Cumulative arc length at each point; `s[0] = 0`.
    s: Vec<f64>,
}

impl From<Vec<[f64; 2]>> for Polyline {
    fn from(points: Vec<[f64; 2]>) -> Self {
        Self::new(points)
    }
}

impl From<Polyline> for Vec<[f64; 2]> {
    fn from(p: Polyline) -> Self {
        p.points
    }
}

impl Polyline {
    /// Builds a polyline; consecutive duplicate points are dropped so that every segment has a
    /// direction.
    pub fn new(points: Vec<[f64; 2]>) -> Self {
        let mut pts: Vec<[f64; 2]> = Vec::with_capacity(points.len());
        for p in points {
            if pts.last().is_none_or(|q| distance(*q, p) > 1e-9) {
                pts.push(p);
            }
        }
        let s = asyncdriver_geometry::arc_lengths(&pts);
        Self { points: pts, s }
    }

    /// Vertices, with consecutive duplicates removed.
    pub fn points(&self) -> &[[f64; 2]] {
        &self.points
    }

    /// Cumulative arc length at each vertex (m); starts at 0, same length as [`Polyline::points`].
    pub fn cumulative_s(&self) -> &[f64] {
        &self.s
    }

    /// Number of vertices.
    pub fn len(&self) -> usize {
        self.points.len()
    }

    /// Whether the polyline has no vertices.
    pub fn is_empty(&self) -> bool {
        self.points.is_empty()
    }

    /// Total arc length (m).
    pub fn length(&self) -> f64 {
        self.s.last().copied().unwrap_or(0.0)
    }

    fn segment_at(&self, s: f64) -> usize {
        if self.points.len() < 2 {
            return 0;
        }
        let i = self.s.partition_point(|&v| v <= s);
        i.saturating_sub(1).min(self.points.len() - 2)
    }

    /// Point at arc length `s` (clamped to the ends).
    pub fn point_at(&self, s: f64) -> [f64; 2] {
        match self.points.len() {
            0 => [0.0, 0.0],
            1 => self.points[0],
            _ => {
                let s = s.clamp(0.0, self.length());
                let i = self.segment_at(s);
                let seg = self.s[i + 1] - self.s[i];
                let t = if seg > 0.0 { (s - self.s[i]) / seg } else { 0.0 };
                let a = self.points[i];
                let b = self.points[i + 1];
                [a[0] + t * (b[0] - a[0]), a[1] + t * (b[1] - a[1])]
            }
        }
    }

    /// Heading of the segment holding arc length `s`.
    pub fn heading_at(&self, s: f64) -> f64 {
        if self.points.len() < 2 {
            return 0.0;
        }
        let i = self.segment_at(s.clamp(0.0, self.length()));
        let a = self.points[i];
        let b = self.points[i + 1];
        (b[1] - a[1]).atan2(b[0] - a[0])
    }

    /// Pose (point and tangent heading) at arc length `s`.
    pub fn pose_at(&self, s: f64) -> Pose {
        let p = self.point_at(s);
        Pose::new(p[0], p[1], self.heading_at(s))
    }

    /// Closest point on the polyline to `p`.
    pub fn project(&self, p: [f64; 2]) -> Projection {
        match asyncdriver_geometry::nearest_point(&self.points, p) {
            Some(hit) => Projection {
                s: self.s[hit.segment] + hit.t * hit.segment_length,
                lateral: hit.line_offset(),
                segment: hit.segment,
                distance: hit.distance,
            },
            None => {
                let q = self.points.first().copied().unwrap_or([0.0, 0.0]);
                Projection { s: 0.0, lateral: 0.0, segment: 0, distance: distance(p, q) }
            }
        }
    }

    /// The part of the polyline between arc lengths `s0` and `s1` (clamped).
    pub fn substring(&self, s0: f64, s1: f64) -> Polyline {
        let s0 = s0.clamp(0.0, self.length());
        let s1 = s1.clamp(s0, self.length());
        let mut pts = vec![self.point_at(s0)];
        for (i, &si) in self.s.iter().enumerate() {
            if si > s0 && si < s1 {
                pts.push(self.points[i]);
            }
        }
        pts.push(self.point_at(s1));
        Polyline::new(pts)
    }

    /// Points resampled every `step` metres (the last point is always included).
    pub fn resample(&self, step: f64) -> Vec<Pose> {
        let len = self.length();
        let n = (len / step).floor() as usize;
        let mut out: Vec<Pose> = (0..=n).map(|k| self.pose_at(k as f64 * step)).collect();
        if len - n as f64 * step > 1e-6 {
            out.push(self.pose_at(len));
        }
        out
    }

    /// Appends another polyline, skipping its first point when it repeats our last one.
    pub fn extended(&self, other: &Polyline) -> Polyline {
        let mut pts = self.points.clone();
        pts.extend_from_slice(other.points());
        Polyline::new(pts)
    }

    /// A polyline offset laterally by `d` metres (positive = left), point by point.
    pub fn offset(&self, d: f64) -> Polyline {
        let n = self.points.len();
        if n < 2 {
            return self.clone();
        }
        let pts = (0..n)
            .map(|i| {
                let h = if i == 0 {
                    self.heading_at(0.0)
                } else if i == n - 1 {
                    self.heading_at(self.length())
                } else {
                    let h0 = self.heading_at(self.s[i] - 1e-9);
                    let h1 = self.heading_at(self.s[i] + 1e-9);
                    h0 + 0.5 * wrap_angle(h1 - h0)
                };
                let p = self.points[i];
                [p[0] - d * h.sin(), p[1] + d * h.cos()]
            })
            .collect();
        Polyline::new(pts)
    }

    /// Signed curvature (1/m) at each point from the discrete turning angle.
    pub fn curvatures(&self) -> Vec<f64> {
        let n = self.points.len();
        let mut k = vec![0.0; n];
        for (i, ki) in k.iter_mut().enumerate().take(n.saturating_sub(1)).skip(1) {
            let h0 = self.heading_at(self.s[i] - 1e-9);
            let h1 = self.heading_at(self.s[i] + 1e-9);
            let ds = 0.5 * (self.s[i + 1] - self.s[i - 1]);
            if ds > 0.0 {
                *ki = wrap_angle(h1 - h0) / ds;
            }
        }
        if n >= 3 {
            k[0] = k[1];
            k[n - 1] = k[n - 2];
        }
        k
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::f64::consts::PI;

    #[test]
    fn pose_round_trip() {
        let frame = Pose::new(3.0, -2.0, 0.7);
        let g = Pose::new(10.0, 4.0, -2.5);
        let back = frame.to_global(&frame.to_local(&g));
        assert!((back.x - g.x).abs() < 1e-12 && (back.y - g.y).abs() < 1e-12);
        assert!(wrap_angle(back.heading - g.heading).abs() < 1e-12);
    }

    #[test]
    fn projection_sign_and_arclength() {
        let line = Polyline::new(vec![[0.0, 0.0], [10.0, 0.0], [10.0, 10.0]]);
        let p = line.project([5.0, 1.0]);
        assert!((p.s - 5.0).abs() < 1e-12 && (p.lateral - 1.0).abs() < 1e-12);
        let p = line.project([11.0, 5.0]);
        assert!((p.s - 15.0).abs() < 1e-12 && (p.lateral + 1.0).abs() < 1e-12);
        assert!((line.length() - 20.0).abs() < 1e-12);
        let q = line.point_at(12.5);
        assert!((q[0] - 10.0).abs() < 1e-12 && (q[1] - 2.5).abs() < 1e-12);
    }

    #[test]
    fn box_overlap() {
        let a = OrientedBox::new(Pose::new(0.0, 0.0, 0.0), 4.0, 2.0);
        let b = OrientedBox::new(Pose::new(3.9, 0.0, 0.3), 4.0, 2.0);
        let c = OrientedBox::new(Pose::new(0.0, 2.5, 0.0), 4.0, 2.0);
        assert!(a.intersects(&b));
        assert!(!a.intersects(&c));
    }

    #[test]
    fn unwrap_matches_numpy() {
        let u = unwrap_angles(&[3.0, -3.0, -2.9]);
        assert!((u[1] - (-3.0 + 2.0 * PI)).abs() < 1e-12);
        assert!((u[2] - (-2.9 + 2.0 * PI)).abs() < 1e-12);
    }
}
