//! Polyline helpers of the map tensors: bounds for the radius query, resampling by point
//! index, the ego-frame write-out and the traffic-light one-hot.

use crate::geometry::{Pose, distance};
use crate::map::LaneId;
use crate::state::SignalState;
use asyncdriver_protocol::dims::*;

/// Axis-aligned bounds [min_x, min_y, max_x, max_y] of a point set.
pub(super) fn bounds(points: impl IntoIterator<Item = [f64; 2]>) -> [f64; 4] {
    let mut b = [f64::INFINITY, f64::INFINITY, f64::NEG_INFINITY, f64::NEG_INFINITY];
    for p in points {
        b[0] = b[0].min(p[0]);
        b[1] = b[1].min(p[1]);
        b[2] = b[2].max(p[0]);
        b[3] = b[3].max(p[1]);
    }
    b
}

/// Distance from a point to axis-aligned bounds (0 inside); a lower bound of the distance to
/// anything inside them.
pub(super) fn bounds_distance(b: &[f64; 4], p: [f64; 2]) -> f64 {
    let dx = (b[0] - p[0]).max(p[0] - b[2]).max(0.0);
    let dy = (b[1] - p[1]).max(p[1] - b[3]).max(0.0);
    dx.hypot(dy)
}

pub(super) fn min_point_distance(points: &[[f64; 2]], p: [f64; 2]) -> f64 {
    points.iter().map(|q| distance(*q, p)).fold(f64::INFINITY, f64::min)
}

/// Linear interpolation over point index to `out.len()` points, as torch's
/// `interpolate(mode="linear", align_corners=True)`: output j samples index j·(n−1)/(m−1).
pub fn resample_by_index(points: &[[f64; 2]], out: &mut [[f64; 2]]) {
    let n = points.len();
    let m = out.len();
    if n == 0 || m == 0 {
        return;
    }
    if n == 1 || m == 1 {
        out.fill(points[0]);
        return;
    }
    let scale = (n - 1) as f64 / (m - 1) as f64;
    for (j, o) in out.iter_mut().enumerate() {
        let src = scale * j as f64;
        let i0 = (src.floor() as usize).min(n - 1);
        let i1 = (i0 + 1).min(n - 1);
        let w = src - i0 as f64;
        let (a, b) = (points[i0], points[i1]);
        *o = [a[0] + w * (b[0] - a[0]), a[1] + w * (b[1] - a[1])];
    }
}

/// Resamples a global polyline to `P` points, moves it into the ego frame and writes x, y and
/// the per-point heading (atan2 of the step to the next point; the last repeats the previous).
pub(super) fn write_polyline<const P: usize, const C: usize>(
    points: &[[f64; 2]],
    anchor: &Pose,
    out: &mut [[f32; C]; P],
) {
    let mut resampled = [[0.0; 2]; P];
    resample_by_index(points, &mut resampled);
    let local = resampled.map(|q| anchor.point_to_local(q));
    for j in 0..P {
        let (a, b) = if j + 1 < P { (local[j], local[j + 1]) } else { (local[P.saturating_sub(2)], local[P - 1]) };
        out[j][polyline::X] = local[j][0] as f32;
        out[j][polyline::Y] = local[j][1] as f32;
        out[j][polyline::HEADING] = (b[1] - a[1]).atan2(b[0] - a[0]) as f32;
    }
}

/// nuPlan's lane traffic-light encoding [green, yellow, red, unknown]: unknown by default,
/// green if the lane has a green record, red if it has a red one (red wins). Yellow records
/// are never encoded (they read as unknown), as in the reference.
pub(super) fn lane_light_one_hot(lights: &[(LaneId, SignalState)], lane: LaneId) -> [f32; 4] {
    let mut state = SignalState::Unknown;
    for &(_, s) in lights.iter().filter(|(id, s)| *id == lane && *s == SignalState::Green) {
        state = s;
    }
    if lights.iter().any(|&(id, s)| id == lane && s == SignalState::Red) {
        state = SignalState::Red;
    }
    match state {
        SignalState::Green => [1.0, 0.0, 0.0, 0.0],
        SignalState::Red => [0.0, 0.0, 1.0, 0.0],
        _ => [0.0, 0.0, 0.0, 1.0],
    }
}
