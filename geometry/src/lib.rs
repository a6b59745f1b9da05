//! Plane geometry that the simulator, the planner daemon and the LLM daemon share.
//!
//! Conventions (nuPlan's): metres, radians, counter-clockwise positive; "left" of a directed
//! segment is the side its cross product with the point is positive on. Points are `[x, y]`
//! arrays so that every caller can keep its own pose and path types.

#![warn(missing_docs)]

use std::f64::consts::{PI, TAU};
use std::ops::Range;

/// Wraps an angle to (−π, π].
pub fn wrap_angle(a: f64) -> f64 {
    let r = (a + PI).rem_euclid(TAU) - PI;
    if r <= -PI { r + TAU } else { r }
}

/// Unwraps a sequence of angles so that consecutive differences lie in (−π, π] (`numpy.unwrap`).
pub fn unwrap_angles(angles: &[f64]) -> Vec<f64> {
    let mut out = Vec::with_capacity(angles.len());
    let mut offset = 0.0;
    for (i, &a) in angles.iter().enumerate() {
        if i > 0 {
            let d = a - angles[i - 1];
            offset += wrap_angle(d) - d;
        }
        out.push(a + offset);
    }
    out
}

/// Cumulative arc length at each point; the first is 0. Empty for no points.
pub fn arc_lengths(points: &[[f64; 2]]) -> Vec<f64> {
    let mut s = Vec::with_capacity(points.len());
    let mut acc = 0.0;
    for (i, p) in points.iter().enumerate() {
        if i > 0 {
            acc += (p[0] - points[i - 1][0]).hypot(p[1] - points[i - 1][1]);
        }
        s.push(acc);
    }
    s
}

/// The point of a polyline nearest to a query point.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct NearestPoint {
    /// Index of the segment `points[segment] → points[segment + 1]` that holds it.
    pub segment: usize,
    /// Position along that segment, in `[0, 1]`.
    pub t: f64,
    /// The nearest point itself.
    pub point: [f64; 2],
    /// Distance from the query point to it (m).
    pub distance: f64,
    /// Length of the segment (m, > 0).
    pub segment_length: f64,
    /// Cross product of the segment direction with the query point's offset from the segment
    /// start (m²): positive when the query point lies to the left of the segment.
    pub cross: f64,
}

impl NearestPoint {
    /// Arc length of the nearest point, given the polyline's cumulative arc lengths.
    pub fn station(&self, s: &[f64]) -> f64 {
        let i = self.segment;
        s[i] + self.t * (s[i + 1] - s[i])
    }

    /// A per-vertex quantity (heading, speed limit, …) interpolated linearly at the nearest point.
    pub fn interpolate(&self, per_vertex: &[f64]) -> f64 {
        let i = self.segment;
        per_vertex[i] + self.t * (per_vertex[i + 1] - per_vertex[i])
    }

    /// The distance with the side's sign: positive to the left of the segment, and on it.
    pub fn signed_distance(&self) -> f64 {
        self.distance.copysign(if self.cross == 0.0 { 1.0 } else { self.cross })
    }

    /// Signed distance from the query point to the segment's line (m), positive to the left.
    /// Beyond a polyline's ends this is the offset from the extended end segment, not the
    /// distance to the end point.
    pub fn line_offset(&self) -> f64 {
        self.cross / self.segment_length
    }
}

/// The nearest point of segment `segment` (`a → b`) to `p`; `None` when the segment has zero
/// length (it has no direction, and a neighbouring segment holds the same point).
fn nearest_on_segment(segment: usize, a: [f64; 2], b: [f64; 2], p: [f64; 2]) -> Option<NearestPoint> {
    let d = [b[0] - a[0], b[1] - a[1]];
    let len2 = d[0] * d[0] + d[1] * d[1];
    if len2 <= 0.0 || !len2.is_finite() {
        return None;
    }
    let t = (((p[0] - a[0]) * d[0] + (p[1] - a[1]) * d[1]) / len2).clamp(0.0, 1.0);
    let point = [a[0] + t * d[0], a[1] + t * d[1]];
    Some(NearestPoint {
        segment,
        t,
        point,
        distance: (p[0] - point[0]).hypot(p[1] - point[1]),
        segment_length: len2.sqrt(),
        cross: d[0] * (p[1] - a[1]) - d[1] * (p[0] - a[0]),
    })
}

/// The nearest point to `p` on the segments `segments` of the polyline `points`, or `best` when
/// none of them is strictly nearer. Ties go to the earlier segment, so scanning a polyline in
/// chunks gives the same answer as scanning it whole.
pub fn nearest_point_in(
    points: &[[f64; 2]],
    segments: Range<usize>,
    p: [f64; 2],
    mut best: Option<NearestPoint>,
) -> Option<NearestPoint> {
    let end = segments.end.min(points.len().saturating_sub(1));
    for segment in segments.start..end {
        let Some(hit) = nearest_on_segment(segment, points[segment], points[segment + 1], p) else {
            continue;
        };
        if best.is_none_or(|b| hit.distance < b.distance) {
            best = Some(hit);
        }
    }
    best
}

/// The nearest point to `p` on the polyline `points`; `None` when it has no segment of non-zero
/// length.
pub fn nearest_point(points: &[[f64; 2]], p: [f64; 2]) -> Option<NearestPoint> {
    nearest_point_in(points, 0..points.len().saturating_sub(1), p, None)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn angles_wrap_into_the_half_open_interval_and_unwrap_like_numpy() {
        assert_eq!(wrap_angle(PI), PI);
        assert_eq!(wrap_angle(-PI), PI);
        assert!((wrap_angle(3.0 * PI / 2.0) + PI / 2.0).abs() < 1e-12);
        assert!((wrap_angle(-5.0 * PI / 2.0) + PI / 2.0).abs() < 1e-12);
        let u = unwrap_angles(&[3.0, -3.0, 3.1, -3.1]);
        let expected = [3.0, TAU - 3.0, 3.1, TAU - 3.1];
        for (a, b) in u.iter().zip(expected) {
            assert!((a - b).abs() < 1e-12, "{u:?}");
        }
        assert!(unwrap_angles(&[]).is_empty());
    }

    #[test]
    fn arc_lengths_accumulate_segment_lengths() {
        assert_eq!(arc_lengths(&[[0.0, 0.0], [3.0, 4.0], [3.0, 4.0], [3.0, 6.0]]), [0.0, 5.0, 5.0, 7.0]);
        assert!(arc_lengths(&[]).is_empty());
    }

    #[test]
    fn nearest_point_reports_station_side_and_offsets() {
        // An L: east 10 m, then north 10 m.
        let pts = [[0.0, 0.0], [10.0, 0.0], [10.0, 10.0]];
        let s = arc_lengths(&pts);
        let left = nearest_point(&pts, [4.0, 1.5]).unwrap();
        assert_eq!((left.segment, left.point), (0, [4.0, 0.0]));
        assert!((left.station(&s) - 4.0).abs() < 1e-12);
        assert!((left.signed_distance() - 1.5).abs() < 1e-12 && (left.line_offset() - 1.5).abs() < 1e-12);
        let right = nearest_point(&pts, [12.0, 6.0]).unwrap();
        assert_eq!(right.segment, 1);
        assert!((right.station(&s) - 16.0).abs() < 1e-12 && (right.signed_distance() + 2.0).abs() < 1e-12);
        assert!((right.interpolate(&[0.0, 1.0, 3.0]) - 2.2).abs() < 1e-12);
        // Past the start: the distance is to the end point, the line offset to the extended
        // first segment.
        let before = nearest_point(&pts, [-3.0, 4.0]).unwrap();
        assert_eq!((before.t, before.distance), (0.0, 5.0));
        assert!((before.line_offset() - 4.0).abs() < 1e-12);
    }

    #[test]
    fn zero_length_segments_never_win_and_chunks_agree_with_the_whole() {
        let pts = [[0.0, 0.0], [0.0, 0.0], [5.0, 0.0], [5.0, 0.0], [5.0, 5.0]];
        let whole = nearest_point(&pts, [6.0, 2.0]).unwrap();
        assert_eq!(whole.segment, 3);
        let chunked = nearest_point_in(&pts, 2..4, [6.0, 2.0], nearest_point_in(&pts, 0..2, [6.0, 2.0], None));
        assert_eq!(chunked, Some(whole));
        assert_eq!(nearest_point(&[[1.0, 1.0], [1.0, 1.0]], [0.0, 0.0]), None);
        assert_eq!(nearest_point(&[[1.0, 1.0]], [0.0, 0.0]), None);
        // A range past the end is cut to the polyline.
        assert_eq!(nearest_point_in(&pts, 0..99, [6.0, 2.0], None), Some(whole));
    }
}
