//! Footprints and path corridors for leader search (the part of nuPlan's occupancy map that the
//! IDM agents and the IDM planner use).
//!
//! A [`Shape`] is a union of convex-ish polygons kept as separate parts, so that intersection and
//! distance reduce to pairwise polygon tests behind bounding-box pre-checks. A path corridor
//! (nuPlan: a linestring buffered by a half width) is the union of one rectangle per path
//! segment. Shapely's buffer also fills the wedge on the outer side of each bend with a round
//! join; we leave those wedges out, which on lane centerlines (bends of a few degrees per
//! vertex) changes the corridor by millimetres.

use crate::geometry::{OrientedBox, Polyline, Pose, polygon_from_points};
use geo::{BoundingRect, Distance, Euclidean, Intersects, Polygon, Rect};

#[derive(Debug, Clone)]
struct Part {
    polygon: Polygon<f64>,
    bbox: Rect<f64>,
}

impl Part {
    fn new(polygon: Polygon<f64>) -> Option<Self> {
        let bbox = polygon.bounding_rect()?;
        Some(Self { polygon, bbox })
    }
}

fn rects_overlap(a: &Rect<f64>, b: &Rect<f64>) -> bool {
    a.min().x <= b.max().x && b.min().x <= a.max().x && a.min().y <= b.max().y && b.min().y <= a.max().y
}

/// Gap between two rectangles (0 when they overlap): a lower bound on the parts' distance.
fn rect_gap(a: &Rect<f64>, b: &Rect<f64>) -> f64 {
    let dx = (a.min().x - b.max().x).max(b.min().x - a.max().x).max(0.0);
    let dy = (a.min().y - b.max().y).max(b.min().y - a.max().y).max(0.0);
    dx.hypot(dy)
}

/// Ends of a corridor along its path.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CapStyle {
    /// The corridor stops at the path's end points (shapely `CAP_STYLE.flat`).
    Flat,
    /// The corridor extends half its width past each end (shapely `CAP_STYLE.square`).
    Square,
}

/// A region of the plane: a union of polygons.
#[derive(Debug, Clone, Default)]
pub struct Shape {
    parts: Vec<Part>,
}

impl Shape {
    /// The box's rectangle as a single-part shape.
    pub fn from_box(b: &OrientedBox) -> Self {
        Self::from_polygon(b.polygon())
    }

    /// A single-part shape; empty if the polygon has no bounding box (no points).
    pub fn from_polygon(polygon: Polygon<f64>) -> Self {
        Self { parts: Part::new(polygon).into_iter().collect() }
    }

    /// A closed ring of points (e.g. a stop-line outline).
    pub fn from_outline(outline: &[[f64; 2]]) -> Self {
        if outline.len() < 3 {
            return Self::default();
        }
        Self::from_polygon(polygon_from_points(outline))
    }

    /// `path` buffered by `half_width` on both sides, as one rectangle per segment.
    pub fn corridor(path: &Polyline, half_width: f64, cap: CapStyle) -> Self {
        let pts = path.points();
        let n = pts.len();
        let mut parts = Vec::with_capacity(n.saturating_sub(1));
        for i in 0..n.saturating_sub(1) {
            let (a, b) = (pts[i], pts[i + 1]);
            let heading = (b[1] - a[1]).atan2(b[0] - a[0]);
            let len = (b[0] - a[0]).hypot(b[1] - a[1]);
            let ext_back = if cap == CapStyle::Square && i == 0 { half_width } else { 0.0 };
            let ext_front = if cap == CapStyle::Square && i + 2 == n { half_width } else { 0.0 };
            let start = Pose::new(a[0], a[1], heading).forward(-ext_back);
            let total = len + ext_back + ext_front;
            let center = start.forward(total / 2.0);
            let rect = OrientedBox::new(center, total, 2.0 * half_width);
            parts.extend(Part::new(rect.polygon()));
        }
        Self { parts }
    }

    /// The union of two shapes.
    pub fn union(mut self, other: Shape) -> Shape {
        self.parts.extend(other.parts);
        self
    }

    /// Whether the shape has no parts (covers no point).
    pub fn is_empty(&self) -> bool {
        self.parts.is_empty()
    }

    /// Whether the shapes share at least one point (touching counts, as in shapely).
    pub fn intersects(&self, other: &Shape) -> bool {
        self.parts
            .iter()
            .any(|a| other.parts.iter().any(|b| rects_overlap(&a.bbox, &b.bbox) && a.polygon.intersects(&b.polygon)))
    }

    /// Smallest distance between the shapes (0 when they intersect; ∞ if either is empty).
    pub fn distance(&self, other: &Shape) -> f64 {
        let mut best = f64::INFINITY;
        for a in &self.parts {
            for b in &other.parts {
                if rect_gap(&a.bbox, &b.bbox) >= best {
                    continue;
                }
                let d = if rects_overlap(&a.bbox, &b.bbox) && a.polygon.intersects(&b.polygon) {
                    0.0
                } else {
                    Euclidean.distance(&a.polygon, &b.polygon)
                };
                best = best.min(d);
                if best == 0.0 {
                    return 0.0;
                }
            }
        }
        best
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn corridor_intersection_and_distance() {
        let path = Polyline::new(vec![[0.0, 0.0], [10.0, 0.0], [20.0, 0.0]]);
        let flat = Shape::corridor(&path, 1.0, CapStyle::Flat);
        let ahead = Shape::from_box(&OrientedBox::new(Pose::new(15.0, 0.5, 0.0), 4.0, 2.0));
        let beside = Shape::from_box(&OrientedBox::new(Pose::new(15.0, 3.5, 0.0), 4.0, 2.0));
        let past_end = Shape::from_box(&OrientedBox::new(Pose::new(20.6, 0.0, 0.0), 1.0, 1.0));
        assert!(flat.intersects(&ahead));
        assert!(!flat.intersects(&beside));
        assert!((flat.distance(&beside) - 1.5).abs() < 1e-9);
        // 0.1 m past the flat end, inside the square cap.
        assert!(!flat.intersects(&past_end));
        assert!(Shape::corridor(&path, 1.0, CapStyle::Square).intersects(&past_end));
        let a = Shape::from_box(&OrientedBox::new(Pose::new(0.0, 0.0, 0.0), 4.0, 2.0));
        let b = Shape::from_box(&OrientedBox::new(Pose::new(10.0, 0.0, 0.0), 4.0, 2.0));
        assert!((a.distance(&b) - 6.0).abs() < 1e-9);
        assert_eq!(a.clone().union(b.clone()).distance(&b), 0.0);
    }
}
