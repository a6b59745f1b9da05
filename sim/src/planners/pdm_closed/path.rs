//! A discrete path interpolated by arc length (tuplan's `PDMPath`): vertices with their own
//! headings, linear interpolation of (x, y, unwrapped heading), projection of points.

use super::shapes::{Aabb, aabb_of, aabb_point_distance};
use crate::geometry::{Pose, wrap_angle};

/// Vertices closer than this are merged, so every segment has a direction (m).
const MIN_SEGMENT_LENGTH: f64 = 1e-6;
/// Interpolation clips arc length to at least this, as PDM does (m).
const MIN_INTERPOLATION_S: f64 = 1e-5;
/// Segments per bounding box of the projection index.
const CHUNK: usize = 16;

/// A polyline with per-vertex headings and arc lengths, global frame (tuplan's `PDMPath`): the
/// centerline and the lateral proposal paths. Vertices closer than 1 µm are merged, so every
/// segment has a direction.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct PdmPath {
    points: Vec<[f64; 2]>,
    /// Heading per vertex, unwrapped along the path (rad).
    headings: Vec<f64>,
    /// Cumulative arc length per vertex (m); `s[0] = 0`.
    s: Vec<f64>,
    /// Bounding box of segments `[k·CHUNK, (k+1)·CHUNK)`, to prune projections.
    chunks: Vec<Aabb>,
}

impl PdmPath {
    /// Builds a path from vertices; each vertex gets the heading of its outgoing segment (the
    /// last one that of its incoming segment), like nuPlan's baseline discrete paths.
    pub fn from_points(points: &[[f64; 2]]) -> Self {
        let mut pts: Vec<[f64; 2]> = Vec::with_capacity(points.len());
        for &p in points {
            if pts.last().is_none_or(|q| (q[0] - p[0]).hypot(q[1] - p[1]) > MIN_SEGMENT_LENGTH) {
                pts.push(p);
            }
        }
        let n = pts.len();
        let mut headings = Vec::with_capacity(n);
        for i in 0..n {
            let (a, b) = if i + 1 < n {
                (pts[i], pts[i + 1])
            } else if i > 0 {
                (pts[i - 1], pts[i])
            } else {
                (pts[i], pts[i])
            };
            headings.push((b[1] - a[1]).atan2(b[0] - a[0]));
        }
        Self::build(pts, headings)
    }

    /// Builds a path from vertices that carry their own headings.
    pub fn from_poses(poses: &[Pose]) -> Self {
        let mut pts: Vec<[f64; 2]> = Vec::with_capacity(poses.len());
        let mut headings = Vec::with_capacity(poses.len());
        for p in poses {
            if pts.last().is_none_or(|q: &[f64; 2]| (q[0] - p.x).hypot(q[1] - p.y) > MIN_SEGMENT_LENGTH) {
                pts.push([p.x, p.y]);
                headings.push(p.heading);
            }
        }
        Self::build(pts, headings)
    }

    fn build(points: Vec<[f64; 2]>, mut headings: Vec<f64>) -> Self {
        for i in 1..headings.len() {
            headings[i] = headings[i - 1] + wrap_angle(headings[i] - headings[i - 1]);
        }
        let s = asyncdriver_geometry::arc_lengths(&points);
        let segments = points.len().saturating_sub(1);
        let chunks = (0..segments.div_ceil(CHUNK))
            .map(|k| aabb_of(&points[k * CHUNK..((k + 1) * CHUNK + 1).min(points.len())]))
            .collect();
        Self { points, headings, s, chunks }
    }

    /// The parallel path `offset` metres to the left (negative = right) of every vertex.
    pub fn offset(&self, offset: f64) -> PdmPath {
        let poses: Vec<Pose> = self
            .points
            .iter()
            .zip(&self.headings)
            .map(|(p, &h)| Pose::new(p[0] - offset * h.sin(), p[1] + offset * h.cos(), h))
            .collect();
        PdmPath::from_poses(&poses)
    }

    /// Vertices (global x, y in m).
    pub fn points(&self) -> &[[f64; 2]] {
        &self.points
    }

    /// Number of vertices; a usable path has at least two.
    pub fn len(&self) -> usize {
        self.points.len()
    }

    /// Whether the path has no vertex.
    pub fn is_empty(&self) -> bool {
        self.points.is_empty()
    }

    /// Total length (m).
    pub fn length(&self) -> f64 {
        self.s.last().copied().unwrap_or(0.0)
    }

    /// Pose at arc length `s`, clipped to `[1e-5, length]`; heading wrapped to (-π, π].
    pub fn interpolate(&self, s: f64) -> Pose {
        match self.points.len() {
            0 => Pose::default(),
            1 => Pose::new(self.points[0][0], self.points[0][1], wrap_angle(self.headings[0])),
            n => {
                let s = s.clamp(MIN_INTERPOLATION_S.min(self.length()), self.length());
                let i = self.s.partition_point(|&v| v <= s).saturating_sub(1).min(n - 2);
                let seg = self.s[i + 1] - self.s[i];
                let t = if seg > 0.0 { (s - self.s[i]) / seg } else { 0.0 };
                let a = self.points[i];
                let b = self.points[i + 1];
                let h = self.headings[i] + t * (self.headings[i + 1] - self.headings[i]);
                Pose::new(a[0] + t * (b[0] - a[0]), a[1] + t * (b[1] - a[1]), wrap_angle(h))
            }
        }
    }

    /// Arc length of the point of the path nearest to `p` (shapely's `project`); chunks whose
    /// bounding box is farther than the best distance so far are skipped.
    pub fn project(&self, p: [f64; 2]) -> f64 {
        let mut best: Option<asyncdriver_geometry::NearestPoint> = None;
        for (k, bb) in self.chunks.iter().enumerate() {
            if best.is_some_and(|b| aabb_point_distance(bb, p) > b.distance) {
                continue;
            }
            best = asyncdriver_geometry::nearest_point_in(&self.points, k * CHUNK..(k + 1) * CHUNK, p, best);
        }
        best.map_or(0.0, |hit| hit.station(&self.s))
    }

    /// The vertices whose arc length lies in `[s0, s1]` (PDM's fast substring); when fewer than
    /// two fall inside, the exact sub-line with interpolated ends.
    pub fn substring(&self, s0: f64, s1: f64) -> Vec<[f64; 2]> {
        let len = self.length();
        let s0 = s0.clamp(0.0, len);
        let s1 = s1.clamp(s0, len);
        let inside: Vec<[f64; 2]> =
            self.points.iter().zip(&self.s).filter(|(_, s)| **s >= s0 && **s <= s1).map(|(p, _)| *p).collect();
        if inside.len() > 1 {
            return inside;
        }
        let a = self.interpolate(s0);
        let b = self.interpolate(s1);
        let mut out = vec![[a.x, a.y]];
        out.extend(self.points.iter().zip(&self.s).filter(|(_, s)| **s > s0 && **s < s1).map(|(p, _)| *p));
        out.push([b.x, b.y]);
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn interpolation_projection_and_offset() {
        let path = PdmPath::from_points(&[[0.0, 0.0], [10.0, 0.0], [10.0, 0.0], [10.0, 10.0]]);
        assert_eq!(path.len(), 3);
        assert!((path.length() - 20.0).abs() < 1e-12);
        let p = path.interpolate(5.0);
        assert!((p.x - 5.0).abs() < 1e-12 && p.y.abs() < 1e-12);
        // Heading blends linearly between vertex headings (0 at the first, pi/2 at the corner).
        let q = path.interpolate(15.0);
        assert!((q.heading - std::f64::consts::FRAC_PI_2).abs() < 1e-12);
        assert!((path.project([11.0, 4.0]) - 14.0).abs() < 1e-12);
        let left = path.offset(1.0);
        assert!((left.points()[0][1] - 1.0).abs() < 1e-12);
        assert_eq!(path.substring(3.0, 12.0), vec![[3.0, 0.0], [10.0, 0.0], [10.0, 2.0]]);
        assert_eq!(path.substring(0.0, 20.0).len(), 3);
    }

    #[test]
    fn pruned_projection_matches_brute_force() {
        // A spiral long enough for many chunks, with points near several turns.
        let pts: Vec<[f64; 2]> = (0..500)
            .map(|i| {
                let a = i as f64 * 0.05;
                [(5.0 + a) * a.cos(), (5.0 + a) * a.sin()]
            })
            .collect();
        let path = PdmPath::from_points(&pts);
        for q in [[0.0, 0.0], [7.0, 3.0], [-20.0, 11.0], [30.0, -30.0]] {
            let mut best = (f64::INFINITY, 0.0);
            for i in 0..path.len() - 1 {
                let (a, b) = (path.points[i], path.points[i + 1]);
                let d = [b[0] - a[0], b[1] - a[1]];
                let len2 = d[0] * d[0] + d[1] * d[1];
                let t = (((q[0] - a[0]) * d[0] + (q[1] - a[1]) * d[1]) / len2).clamp(0.0, 1.0);
                let dist = (a[0] + t * d[0] - q[0]).hypot(a[1] + t * d[1] - q[1]);
                if dist < best.0 {
                    best = (dist, path.s[i] + t * (path.s[i + 1] - path.s[i]));
                }
            }
            assert!((path.project(q) - best.1).abs() < 1e-9);
        }
    }
}
