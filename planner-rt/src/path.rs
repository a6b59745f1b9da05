//! The scene's route reference path in arc-length coordinates.

use asyncdriver_protocol::SceneFrame;

/// A point projected on a [`ReferencePath`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Projection {
    /// Arc length of the closest point (m).
    pub s: f64,
    /// Signed lateral offset (m), positive to the left of the path.
    pub lateral: f64,
    /// Path heading at the closest point (rad, unwrapped).
    pub heading: f64,
}

/// The valid part of `SceneFrame::reference_path` in f64: positions, unwrapped headings,
/// curvature and speed limits against cumulative arc length. At least two points.
#[derive(Debug, Clone, PartialEq)]
pub struct ReferencePath {
    points: Vec<[f64; 2]>,
    headings: Vec<f64>,
    curvature: Vec<f64>,
    limits: Vec<f64>,
    s: Vec<f64>,
}

pub use asyncdriver_geometry::wrap_angle;

impl ReferencePath {
    /// `None` when the frame has fewer than two path points or any of them is not finite.
    pub fn from_frame(frame: &SceneFrame) -> Option<Self> {
        let pts = frame.reference_path();
        if pts.len() < 2
            || pts.iter().any(|p| ![p.x, p.y, p.heading, p.curvature, p.speed_limit].iter().all(|v| v.is_finite()))
        {
            return None;
        }
        let mut points: Vec<[f64; 2]> = Vec::with_capacity(pts.len());
        let mut headings: Vec<f64> = Vec::with_capacity(pts.len());
        let mut s = Vec::with_capacity(pts.len());
        let mut acc = 0.0;
        for (k, p) in pts.iter().enumerate() {
            let q = [p.x as f64, p.y as f64];
            let h = p.heading as f64;
            if k > 0 {
                let prev = points[k - 1];
                acc += (q[0] - prev[0]).hypot(q[1] - prev[1]);
                let last: f64 = headings[k - 1];
                headings.push(last + wrap_angle(h - last));
            } else {
                headings.push(h);
            }
            points.push(q);
            s.push(acc);
        }
        if acc <= 0.0 {
            return None;
        }
        Some(Self {
            points,
            headings,
            curvature: pts.iter().map(|p| p.curvature as f64).collect(),
            limits: pts.iter().map(|p| p.speed_limit as f64).collect(),
            s,
        })
    }

    /// A path through `points` (ego frame, m) with one speed limit (m/s) throughout: headings
    /// from the chords, unwrapped, and curvature as heading change per arc length between the
    /// neighbouring points. Points closer than 1 cm to the previous one are dropped. `None` with
    /// fewer than two points left or any point not finite.
    pub fn from_points(points: &[[f64; 2]], speed_limit: f64) -> Option<Self> {
        let mut kept: Vec<[f64; 2]> = Vec::with_capacity(points.len());
        for &p in points {
            if !(p[0].is_finite() && p[1].is_finite()) {
                return None;
            }
            if kept.last().is_none_or(|q| (p[0] - q[0]).hypot(p[1] - q[1]) >= 0.01) {
                kept.push(p);
            }
        }
        let n = kept.len();
        if n < 2 {
            return None;
        }
        let s = asyncdriver_geometry::arc_lengths(&kept);
        let chord = |a: usize, b: usize| (kept[b][1] - kept[a][1]).atan2(kept[b][0] - kept[a][0]);
        let mut headings: Vec<f64> = Vec::with_capacity(n);
        for k in 0..n {
            let h = match k {
                0 => chord(0, 1),
                _ if k == n - 1 => chord(n - 2, n - 1),
                _ => chord(k - 1, k + 1),
            };
            let h = match headings.last() {
                Some(&last) => last + wrap_angle(h - last),
                None => h,
            };
            headings.push(h);
        }
        let curvature: Vec<f64> = (0..n)
            .map(|k| {
                let (a, b) = (k.saturating_sub(1), (k + 1).min(n - 1));
                let ds = s[b] - s[a];
                if ds > 1e-6 { (headings[b] - headings[a]) / ds } else { 0.0 }
            })
            .collect();
        let limit = if speed_limit.is_finite() && speed_limit > 0.0 { speed_limit } else { 0.0 };
        Some(Self { points: kept, headings, curvature, limits: vec![limit; n], s })
    }

    /// The path's points (ego frame, m).
    pub fn points(&self) -> &[[f64; 2]] {
        &self.points
    }

    /// Total arc length from the first point to the last (m, > 0).
    pub fn length(&self) -> f64 {
        self.s[self.s.len() - 1]
    }

    /// Segment and weight of arc length `s`, clamped to the path.
    fn locate(&self, s: f64) -> (usize, f64) {
        let s = if s.is_finite() { s.clamp(0.0, self.length()) } else { 0.0 };
        let i = self.s.partition_point(|&v| v <= s).saturating_sub(1).min(self.points.len() - 2);
        let span = self.s[i + 1] - self.s[i];
        let w = if span > 0.0 { ((s - self.s[i]) / span).clamp(0.0, 1.0) } else { 0.0 };
        (i, w)
    }

    /// Position and heading at arc length `s` (clamped to the path).
    pub fn pose_at(&self, s: f64) -> [f64; 3] {
        let (i, w) = self.locate(s);
        let (a, b) = (self.points[i], self.points[i + 1]);
        let h = self.headings[i] + w * (self.headings[i + 1] - self.headings[i]);
        [a[0] + w * (b[0] - a[0]), a[1] + w * (b[1] - a[1]), h]
    }

    /// The strictest of the map speed limit and the curvature limit `sqrt(a_lat / |κ|)` over the
    /// points within `[s − 0.5, s + 0.5]` (m/s). Points with no map limit (0) use `default`.
    pub fn speed_limit_at(&self, s: f64, default: f64, max_lateral_accel: f64) -> f64 {
        let (i, _) = self.locate(s);
        let mut limit = f64::INFINITY;
        for k in i..=(i + 1) {
            let map = if self.limits[k] > 0.0 { self.limits[k] } else { default };
            let kappa = self.curvature[k].abs();
            let curve = if kappa > 1e-6 { (max_lateral_accel / kappa).sqrt() } else { f64::INFINITY };
            limit = limit.min(map).min(curve);
        }
        limit
    }

    /// Closest point of the path to `p`.
    pub fn project(&self, p: [f64; 2]) -> Projection {
        // Both constructors leave a positive length, so some segment has one.
        match asyncdriver_geometry::nearest_point(&self.points, p) {
            Some(hit) => Projection {
                s: hit.station(&self.s),
                lateral: hit.signed_distance(),
                heading: hit.interpolate(&self.headings),
            },
            None => Projection { s: 0.0, lateral: 0.0, heading: self.headings[0] },
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use asyncdriver_protocol::{RoutePoint, scene_flags};

    #[test]
    fn quarter_circle_projects_and_samples_consistently() {
        let mut f = SceneFrame::boxed_zeroed();
        let r = 20.0f32;
        f.flags = scene_flags::HAS_REFERENCE_PATH;
        f.reference_path_len = 31;
        for k in 0..31 {
            let a = k as f32 / 30.0 * std::f32::consts::FRAC_PI_2;
            f.reference_path[k] = RoutePoint {
                x: r * a.sin(),
                y: r * (1.0 - a.cos()),
                heading: a,
                curvature: 1.0 / r,
                speed_limit: 15.0,
            };
        }
        let path = ReferencePath::from_frame(&f).unwrap();
        assert!((path.length() - 31.4).abs() < 0.1, "{}", path.length());
        let [x, y, h] = path.pose_at(10.0);
        let p = path.project([x, y]);
        assert!((p.s - 10.0).abs() < 1e-6 && p.lateral.abs() < 1e-6);
        assert!((h - 0.5).abs() < 0.01);
        // Inside the curve is left.
        assert!(path.project([x - 0.5 * h.sin(), y + 0.5 * h.cos()]).lateral > 0.4);
        // sqrt(3 / 0.05) = 7.75 m/s is below the map's 15 m/s.
        assert!((path.speed_limit_at(5.0, 10.0, 3.0) - 60f64.sqrt()).abs() < 1e-4);
        assert!(ReferencePath::from_frame(&SceneFrame::zeroed()).is_none());
    }
}
