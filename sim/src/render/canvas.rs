//! The world-to-image mapping and the drawing primitives the bird's-eye pictures are made of.

use crate::geometry::Pose;
use std::f64::consts::FRAC_PI_2;
use tiny_skia::{
    Color, FillRule, LineCap, LineJoin, Mask, Paint, Path, PathBuilder, Pixmap, Stroke, StrokeDash, Transform,
};

/// An RGBA colour (straight alpha, 0–255 per channel).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Rgba(pub u8, pub u8, pub u8, pub u8);

impl Rgba {
    /// Fully opaque colour.
    pub const fn opaque(r: u8, g: u8, b: u8) -> Rgba {
        Rgba(r, g, b, u8::MAX)
    }

    /// The same colour with alpha `a`.
    pub const fn with_alpha(self, a: u8) -> Rgba {
        Rgba(self.0, self.1, self.2, a)
    }

    /// The tiny-skia colour.
    pub fn color(self) -> Color {
        Color::from_rgba8(self.0, self.1, self.2, self.3)
    }
}

/// Maps world coordinates (m, x east, y north) to image pixels (x right, y down).
///
/// The view centre lands on the image centre; with a rotation the given world heading points up.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct View {
    /// World point at the image centre (m).
    pub center: [f64; 2],
    /// World heading that points up in the image (rad); π/2 is north-up.
    pub up_heading: f64,
    /// Scale (px/m).
    pub px_per_m: f64,
    /// Image width (px).
    pub width_px: u32,
    /// Image height (px).
    pub height_px: u32,
}

impl View {
    /// A north-up view.
    pub fn north_up(center: [f64; 2], px_per_m: f64, width_px: u32, height_px: u32) -> View {
        View { center, up_heading: FRAC_PI_2, px_per_m, width_px, height_px }
    }

    /// Image pixel (x right, y down) of a world point.
    pub fn to_pixel(&self, p: [f64; 2]) -> [f32; 2] {
        // Rotate so that `up_heading` maps to +y, then flip y for the image.
        let frame = Pose::new(self.center[0], self.center[1], self.up_heading - FRAC_PI_2);
        let [lx, ly] = frame.point_to_local(p);
        [
            (0.5 * self.width_px as f64 + lx * self.px_per_m) as f32,
            (0.5 * self.height_px as f64 - ly * self.px_per_m) as f32,
        ]
    }

    /// Axis-aligned world box (min, max) that covers the whole image, whatever the rotation.
    pub fn world_bounds(&self) -> ([f64; 2], [f64; 2]) {
        let half_diag = 0.5 * (self.width_px as f64).hypot(self.height_px as f64) / self.px_per_m;
        (
            [self.center[0] - half_diag, self.center[1] - half_diag],
            [self.center[0] + half_diag, self.center[1] + half_diag],
        )
    }

    /// Whether a set of world points may show in the image (bounding-box test).
    pub fn may_see(&self, points: &[[f64; 2]]) -> bool {
        let Some((lo, hi)) = bounds(points) else { return false };
        let (vlo, vhi) = self.world_bounds();
        lo[0] <= vhi[0] && hi[0] >= vlo[0] && lo[1] <= vhi[1] && hi[1] >= vlo[1]
    }

    /// A world length in pixels, never thinner than `min_px`.
    pub fn px(&self, metres: f64, min_px: f32) -> f32 {
        ((metres * self.px_per_m) as f32).max(min_px)
    }
}

/// Bounding box (min, max) of points; `None` when empty.
pub fn bounds(points: &[[f64; 2]]) -> Option<([f64; 2], [f64; 2])> {
    let first = *points.first()?;
    Some(
        points.iter().fold((first, first), |(lo, hi), p| {
            ([lo[0].min(p[0]), lo[1].min(p[1])], [hi[0].max(p[0]), hi[1].max(p[1])])
        }),
    )
}

/// A line style: width in pixels and an optional dash pattern (on, off) in pixels.
#[derive(Debug, Clone, Copy)]
pub struct Pen {
    /// Line colour.
    pub color: Rgba,
    /// Line width (px).
    pub width_px: f32,
    /// Dash pattern `[on, off]` (px); `None` for a solid line.
    pub dash_px: Option<[f32; 2]>,
}

impl Pen {
    /// A solid line, round caps.
    pub fn solid(color: Rgba, width_px: f32) -> Pen {
        Pen { color, width_px, dash_px: None }
    }

    /// A dashed line, `on_px` drawn then `off_px` blank, butt caps.
    pub fn dashed(color: Rgba, width_px: f32, on_px: f32, off_px: f32) -> Pen {
        Pen { color, width_px, dash_px: Some([on_px, off_px]) }
    }
}

/// A pixmap plus the view that maps the world onto it.
pub struct Canvas {
    /// The image drawn into.
    pub pixmap: Pixmap,
    /// World-to-pixel mapping of `pixmap`.
    pub view: View,
}

fn paint(color: Rgba) -> Paint<'static> {
    let mut p = Paint::default();
    p.set_color(color.color());
    p.anti_alias = true;
    p
}

impl Canvas {
    /// `None` when the view's image size is zero or too large for tiny-skia.
    pub fn new(view: View, background: Rgba) -> Option<Canvas> {
        let mut pixmap = Pixmap::new(view.width_px, view.height_px)?;
        pixmap.fill(background.color());
        Some(Canvas { pixmap, view })
    }

    fn path(&self, points: &[[f64; 2]], close: bool) -> Option<Path> {
        let mut pb = PathBuilder::new();
        let mut it = points.iter().map(|p| self.view.to_pixel(*p));
        let [x0, y0] = it.next()?;
        pb.move_to(x0, y0);
        for [x, y] in it {
            pb.line_to(x, y);
        }
        if close {
            pb.close();
        }
        pb.finish()
    }

    /// Fills a polygon given by its exterior ring (closed or not).
    pub fn fill_polygon(&mut self, ring: &[[f64; 2]], color: Rgba) {
        if ring.len() < 3 || !self.view.may_see(ring) {
            return;
        }
        if let Some(path) = self.path(ring, true) {
            self.pixmap.fill_path(&path, &paint(color), FillRule::Winding, Transform::identity(), None);
        }
    }

    /// Strokes an open polyline (or a closed ring when `close`).
    pub fn stroke(&mut self, points: &[[f64; 2]], pen: Pen, close: bool) {
        self.stroke_masked(points, pen, close, None);
    }

    fn stroke_masked(&mut self, points: &[[f64; 2]], pen: Pen, close: bool, mask: Option<&Mask>) {
        if points.len() < 2 || !self.view.may_see(points) {
            return;
        }
        let Some(path) = self.path(points, close) else { return };
        let stroke = Stroke {
            width: pen.width_px,
            line_cap: if pen.dash_px.is_some() { LineCap::Butt } else { LineCap::Round },
            line_join: LineJoin::Round,
            dash: pen.dash_px.and_then(|[on, off]| StrokeDash::new(vec![on, off], 0.0)),
            ..Stroke::default()
        };
        self.pixmap.stroke_path(&path, &paint(pen.color), &stroke, Transform::identity(), mask);
    }

    /// Fills a polygon with parallel stripes running along `stripe_heading` (rad, world frame),
    /// `period_m` apart and `stripe_m` wide, clipped to the polygon.
    pub fn hatch_polygon(&mut self, ring: &[[f64; 2]], stripe_heading: f64, period_m: f64, stripe_m: f64, color: Rgba) {
        if ring.len() < 3 || !self.view.may_see(ring) || period_m <= 0.0 {
            return;
        }
        let Some(path) = self.path(ring, true) else { return };
        let Some(mut mask) = Mask::new(self.view.width_px, self.view.height_px) else { return };
        mask.fill_path(&path, FillRule::Winding, true, Transform::identity());
        // Stripes in a frame aligned with them; cover the polygon's extent in that frame.
        let Some((lo, _)) = bounds(ring) else { return };
        let frame = Pose::new(lo[0], lo[1], stripe_heading);
        let local: Vec<[f64; 2]> = ring.iter().map(|p| frame.point_to_local(*p)).collect();
        let Some((llo, lhi)) = bounds(&local) else { return };
        let pen = Pen::solid(color, self.view.px(stripe_m, 1.0));
        let mut y = llo[1] + 0.5 * period_m;
        while y < lhi[1] {
            let a = frame.point_to_global([llo[0] - 1.0, y]);
            let b = frame.point_to_global([lhi[0] + 1.0, y]);
            let Some(line) = self.path(&[a, b], false) else { break };
            let stroke = Stroke { width: pen.width_px, line_cap: LineCap::Butt, ..Stroke::default() };
            self.pixmap.stroke_path(&line, &paint(pen.color), &stroke, Transform::identity(), Some(&mask));
            y += period_m;
        }
    }

    /// Fills a circle of radius `radius_px` pixels around a world point.
    pub fn fill_circle(&mut self, center: [f64; 2], radius_px: f32, color: Rgba) {
        let [x, y] = self.view.to_pixel(center);
        if let Some(path) = PathBuilder::from_circle(x, y, radius_px) {
            self.pixmap.fill_path(&path, &paint(color), FillRule::Winding, Transform::identity(), None);
        }
    }

    /// Fills an image-space rectangle (HUD elements).
    pub fn fill_rect_px(&mut self, x: f32, y: f32, w: f32, h: f32, color: Rgba) {
        if let Some(r) = tiny_skia::Rect::from_xywh(x, y, w, h) {
            self.pixmap.fill_rect(r, &paint(color), Transform::identity(), None);
        }
    }

    /// Strokes an image-space segment (HUD elements).
    pub fn line_px(&mut self, a: [f32; 2], b: [f32; 2], width_px: f32, color: Rgba) {
        let mut pb = PathBuilder::new();
        pb.move_to(a[0], a[1]);
        pb.line_to(b[0], b[1]);
        if let Some(path) = pb.finish() {
            let stroke = Stroke { width: width_px, line_cap: LineCap::Butt, ..Stroke::default() };
            self.pixmap.stroke_path(&path, &paint(color), &stroke, Transform::identity(), None);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn view_maps_center_and_rotation() {
        let v = View::north_up([10.0, 20.0], 10.0, 200, 100);
        assert_eq!(v.to_pixel([10.0, 20.0]), [100.0, 50.0]);
        // North is up: +y world goes to smaller image y; east goes right.
        assert_eq!(v.to_pixel([10.0, 21.0]), [100.0, 40.0]);
        assert_eq!(v.to_pixel([11.0, 20.0]), [110.0, 50.0]);
        // Heading east pointing up: a point 1 m east of the centre is 10 px above it.
        let east_up = View { up_heading: 0.0, ..v };
        let [x, y] = east_up.to_pixel([11.0, 20.0]);
        assert!((x - 100.0).abs() < 1e-4 && (y - 40.0).abs() < 1e-4);
        assert!(v.may_see(&[[0.0, 0.0], [10.0, 20.0]]));
        assert!(!v.may_see(&[[500.0, 500.0], [510.0, 500.0]]));
    }
}
