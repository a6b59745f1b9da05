//! The lane-graph map (nuPlan's semantic layers, reduced to what planning and metrics query).
//!
//! Layers: lanes and lane connectors (both [`Lane`], told apart by [`LaneKind`]), roadblocks and
//! roadblock connectors ([`Roadblock`]), intersections, crosswalks, stop lines, drivable-area
//! polygons (car parks and other drivable surface outside lanes), and pickup/drop-off areas.
//! Traffic lights are not a map layer: like nuPlan, the scenario carries a status per lane
//! connector per step (see [`crate::scenario::TrafficLightTrack`]).
//!
//! Ids are dense indices (`lanes[id]` is the lane with that id), checked by [`Map::validate`].
//! Derived geometry (lane polygons, bounding boxes) is rebuilt by [`Map::build_index`] after
//! deserialisation and is never stored in files.

use crate::geometry::{Polyline, polygon_from_points};
use geo::{BoundingRect, Contains, Coord, Distance, Euclidean, Point, Polygon, Rect};
use serde::{Deserialize, Serialize};

/// Index of a lane or lane connector in [`Map::lanes`].
pub type LaneId = usize;
/// Index of a roadblock or roadblock connector in [`Map::roadblocks`].
pub type RoadblockId = usize;
/// Index of an intersection in [`Map::intersections`].
pub type IntersectionId = usize;

/// Whether a [`Lane`] lies on a road segment or crosses an intersection.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum LaneKind {
    /// A lane on a road segment (nuPlan LANE).
    Lane,
    /// A lane through an intersection (nuPlan LANE_CONNECTOR).
    Connector,
}

/// A lane or lane connector: a directed centerline between two boundaries, linked to the lanes
/// before, after and beside it.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Lane {
    /// Its own index in [`Map::lanes`].
    pub id: LaneId,
    /// Lane or connector.
    pub kind: LaneKind,
    /// The roadblock (or roadblock connector) it belongs to.
    pub roadblock: RoadblockId,
    /// Baseline path in the direction of travel.
    pub centerline: Polyline,
    /// Left edge, in the direction of travel.
    pub left_boundary: Polyline,
    /// Right edge, in the direction of travel.
    pub right_boundary: Polyline,
    /// Speed limit (m/s); `None` when the source has none.
    pub speed_limit: Option<f64>,
    /// Lanes or connectors that continue from this one's end.
    pub successors: Vec<LaneId>,
    /// Lanes or connectors that lead into this one's start.
    pub predecessors: Vec<LaneId>,
    /// Adjacent lane to the left in the same direction, if any.
    pub left_neighbor: Option<LaneId>,
    /// Adjacent lane to the right in the same direction, if any.
    pub right_neighbor: Option<LaneId>,
    /// Connectors only: whether a traffic light controls this connector.
    #[serde(default)]
    pub signalized: bool,
    #[serde(skip)]
    polygon: Option<Polygon<f64>>,
    #[serde(skip)]
    bbox: Option<Rect<f64>>,
}

impl Lane {
    /// A lane without links (successors, predecessors, neighbours empty; not signalised) and without
    /// derived geometry until [`Map::build_index`] runs.
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        id: LaneId,
        kind: LaneKind,
        roadblock: RoadblockId,
        centerline: Polyline,
        left_boundary: Polyline,
        right_boundary: Polyline,
        speed_limit: Option<f64>,
    ) -> Self {
        Self {
            id,
            kind,
            roadblock,
            centerline,
            left_boundary,
            right_boundary,
            speed_limit,
            successors: vec![],
            predecessors: vec![],
            left_neighbor: None,
            right_neighbor: None,
            signalized: false,
            polygon: None,
            bbox: None,
        }
    }

    /// The lane's area: left boundary forward, right boundary backward.
    pub fn polygon(&self) -> &Polygon<f64> {
        self.polygon.as_ref().expect("Map::build_index must run before polygon queries")
    }

    fn build(&mut self) {
        let mut ring: Vec<[f64; 2]> = self.left_boundary.points().to_vec();
        ring.extend(self.right_boundary.points().iter().rev());
        let poly = polygon_from_points(&ring);
        self.bbox = poly.bounding_rect();
        self.polygon = Some(poly);
    }

    /// Whether `p` lies in the lane's area; `false` before [`Map::build_index`] has run.
    pub fn contains(&self, p: [f64; 2]) -> bool {
        let Some(bb) = self.bbox else { return false };
        if p[0] < bb.min().x || p[0] > bb.max().x || p[1] < bb.min().y || p[1] > bb.max().y {
            return false;
        }
        self.polygon().contains(&Coord { x: p[0], y: p[1] })
    }

    /// Distance from a point to the lane area (0 inside).
    pub fn distance_to(&self, p: [f64; 2]) -> f64 {
        Euclidean.distance(&Point::new(p[0], p[1]), self.polygon())
    }

    /// Whether this is a lane connector (inside an intersection).
    pub fn is_connector(&self) -> bool {
        self.kind == LaneKind::Connector
    }
}

/// Whether a [`Roadblock`] lies on a road segment or crosses an intersection.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RoadblockKind {
    /// A road segment's group of lanes (nuPlan ROADBLOCK).
    Roadblock,
    /// A group of connectors through an intersection (nuPlan ROADBLOCK_CONNECTOR).
    Connector,
}

/// A group of parallel lanes (or connectors) travelled in the same direction.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Roadblock {
    /// Its own index in [`Map::roadblocks`].
    pub id: RoadblockId,
    /// Roadblock or roadblock connector.
    pub kind: RoadblockKind,
    /// Interior lanes, ordered left to right.
    pub lanes: Vec<LaneId>,
    /// Roadblocks that continue from this one.
    pub successors: Vec<RoadblockId>,
    /// Roadblocks that lead into this one.
    pub predecessors: Vec<RoadblockId>,
    /// Intersection this roadblock connector lies in.
    pub intersection: Option<IntersectionId>,
}

/// A junction area that the lane connectors cross.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Intersection {
    /// Its own index in [`Map::intersections`].
    pub id: IntersectionId,
    /// Exterior ring (m, global frame).
    pub outline: Vec<[f64; 2]>,
    /// Whether traffic lights control it (some connector in it is signalised).
    pub signalized: bool,
}

/// A pedestrian crossing.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Crosswalk {
    /// Index in [`Map::crosswalks`].
    pub id: usize,
    /// Closed exterior ring.
    pub outline: Vec<[f64; 2]>,
}

/// A stop line guarding the entry of a lane connector.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct StopLine {
    /// Index in [`Map::stop_lines`].
    pub id: usize,
    /// Exterior ring of the stop-line polygon (m, global frame).
    pub outline: Vec<[f64; 2]>,
    /// The connector it guards.
    pub lane: LaneId,
}

/// A polygonal map area: a drivable area or a pickup/drop-off area.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Area {
    /// Index in its layer ([`Map::drivable_areas`] or [`Map::pickup_dropoff`]).
    pub id: usize,
    /// Exterior ring (m, global frame).
    pub outline: Vec<[f64; 2]>,
}

/// The map: every layer as a dense vector indexed by id, plus the derived polygons (not
/// serialised) that [`Map::build_index`] builds.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct Map {
    /// Lanes and lane connectors.
    pub lanes: Vec<Lane>,
    /// Roadblocks and roadblock connectors.
    pub roadblocks: Vec<Roadblock>,
    /// Intersections.
    pub intersections: Vec<Intersection>,
    /// Pedestrian crossings.
    pub crosswalks: Vec<Crosswalk>,
    /// Stop lines at connector entries.
    pub stop_lines: Vec<StopLine>,
    /// Drivable surface outside lanes (car parks, shoulders).
    pub drivable_areas: Vec<Area>,
    /// Pickup/drop-off areas (nuPlan's PUDO layer, used by the traversing_pickup_dropoff type).
    pub pickup_dropoff: Vec<Area>,
    #[serde(skip)]
    polygons: MapPolygons,
}

#[derive(Debug, Clone, Default)]
struct MapPolygons {
    drivable: Vec<Polygon<f64>>,
    pickup_dropoff: Vec<Polygon<f64>>,
    crosswalks: Vec<Polygon<f64>>,
    intersections: Vec<Polygon<f64>>,
    stop_lines: Vec<Polygon<f64>>,
    built: bool,
}

/// Inconsistent map content.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum MapError {
    /// `lanes[index].id` is not `index`.
    #[error("lane at index {index} has id {id}")]
    LaneIdMismatch {
        /// Position in [`Map::lanes`].
        index: usize,
        /// The id the lane carries.
        id: LaneId,
    },
    /// `roadblocks[index].id` is not `index`.
    #[error("roadblock at index {index} has id {id}")]
    RoadblockIdMismatch {
        /// Position in [`Map::roadblocks`].
        index: usize,
        /// The id the roadblock carries.
        id: RoadblockId,
    },
    /// A lane's roadblock, successor, predecessor or neighbour (`what`) is not in the map.
    #[error("lane {lane} refers to missing {what} {target}")]
    DanglingLaneRef {
        /// The referring lane.
        lane: LaneId,
        /// Kind of reference: `"roadblock"`, `"successor"`, `"predecessor"`, `"left neighbour"`
        /// or `"right neighbour"`.
        what: &'static str,
        /// The missing id.
        target: usize,
    },
    /// A roadblock's lane, successor, predecessor or intersection (`what`) is not in the map.
    #[error("roadblock {roadblock} refers to missing {what} {target}")]
    DanglingRoadblockRef {
        /// The referring roadblock.
        roadblock: RoadblockId,
        /// Kind of reference: `"lane"`, `"roadblock"` or `"intersection"`.
        what: &'static str,
        /// The missing id.
        target: usize,
    },
    /// A centerline has fewer than 2 points.
    #[error("lane {lane} has a centerline with fewer than 2 points")]
    DegenerateLane {
        /// The lane whose centerline is too short.
        lane: LaneId,
    },
    /// A lane line or an outline (`what`, `id`) has a NaN or infinite coordinate.
    #[error("{what} {id} has a non-finite coordinate")]
    NonFinite {
        /// Layer: `"lane"`, `"crosswalk"`, `"stop line"`, `"drivable area"`,
        /// `"pickup/drop-off area"` or `"intersection"`.
        what: &'static str,
        /// Id within that layer.
        id: usize,
    },
}

impl Map {
    /// Checks ids and references, then builds the derived geometry.
    pub fn validate(&mut self) -> Result<(), MapError> {
        let nl = self.lanes.len();
        let nr = self.roadblocks.len();
        for (i, l) in self.lanes.iter().enumerate() {
            if l.id != i {
                return Err(MapError::LaneIdMismatch { index: i, id: l.id });
            }
            if l.centerline.len() < 2 {
                return Err(MapError::DegenerateLane { lane: i });
            }
            for line in [&l.centerline, &l.left_boundary, &l.right_boundary] {
                if line.points().iter().any(|p| !p[0].is_finite() || !p[1].is_finite()) {
                    return Err(MapError::NonFinite { what: "lane", id: i });
                }
            }
            if l.roadblock >= nr {
                return Err(MapError::DanglingLaneRef { lane: i, what: "roadblock", target: l.roadblock });
            }
            let refs = l
                .successors
                .iter()
                .map(|&t| ("successor", t))
                .chain(l.predecessors.iter().map(|&t| ("predecessor", t)))
                .chain(l.left_neighbor.map(|t| ("left neighbour", t)))
                .chain(l.right_neighbor.map(|t| ("right neighbour", t)));
            for (what, t) in refs {
                if t >= nl {
                    return Err(MapError::DanglingLaneRef { lane: i, what, target: t });
                }
            }
        }
        for (i, r) in self.roadblocks.iter().enumerate() {
            if r.id != i {
                return Err(MapError::RoadblockIdMismatch { index: i, id: r.id });
            }
            for &t in &r.lanes {
                if t >= nl {
                    return Err(MapError::DanglingRoadblockRef { roadblock: i, what: "lane", target: t });
                }
            }
            for &t in r.successors.iter().chain(&r.predecessors) {
                if t >= nr {
                    return Err(MapError::DanglingRoadblockRef { roadblock: i, what: "roadblock", target: t });
                }
            }
            if let Some(t) = r.intersection
                && t >= self.intersections.len()
            {
                return Err(MapError::DanglingRoadblockRef { roadblock: i, what: "intersection", target: t });
            }
        }
        let outlines = self
            .crosswalks
            .iter()
            .map(|c| ("crosswalk", c.id, &c.outline))
            .chain(self.stop_lines.iter().map(|c| ("stop line", c.id, &c.outline)))
            .chain(self.drivable_areas.iter().map(|c| ("drivable area", c.id, &c.outline)))
            .chain(self.pickup_dropoff.iter().map(|c| ("pickup/drop-off area", c.id, &c.outline)))
            .chain(self.intersections.iter().map(|c| ("intersection", c.id, &c.outline)));
        for (what, id, outline) in outlines {
            if outline.iter().any(|p| !p[0].is_finite() || !p[1].is_finite()) {
                return Err(MapError::NonFinite { what, id });
            }
        }
        self.build_index();
        Ok(())
    }

    /// Rebuilds lane polygons and area polygons (idempotent).
    pub fn build_index(&mut self) {
        for l in &mut self.lanes {
            l.build();
        }
        let polys = |areas: &[Area]| areas.iter().map(|a| polygon_from_points(&a.outline)).collect();
        self.polygons = MapPolygons {
            drivable: polys(&self.drivable_areas),
            pickup_dropoff: polys(&self.pickup_dropoff),
            crosswalks: self.crosswalks.iter().map(|c| polygon_from_points(&c.outline)).collect(),
            intersections: self.intersections.iter().map(|c| polygon_from_points(&c.outline)).collect(),
            stop_lines: self.stop_lines.iter().map(|c| polygon_from_points(&c.outline)).collect(),
            built: true,
        };
    }

    /// Whether [`Map::build_index`] has run; the polygon queries need it.
    pub fn is_indexed(&self) -> bool {
        self.polygons.built
    }

    /// This map ready for polygon queries: itself when indexed, else an indexed copy.
    pub fn indexed(&self) -> std::borrow::Cow<'_, Map> {
        if self.is_indexed() {
            std::borrow::Cow::Borrowed(self)
        } else {
            let mut m = self.clone();
            m.build_index();
            std::borrow::Cow::Owned(m)
        }
    }

    /// The lane or connector with this id; panics if it is missing.
    pub fn lane(&self, id: LaneId) -> &Lane {
        &self.lanes[id]
    }

    /// The roadblock with this id; panics if it is missing.
    pub fn roadblock(&self, id: RoadblockId) -> &Roadblock {
        &self.roadblocks[id]
    }

    /// Lanes and connectors whose area contains `p`.
    pub fn lanes_containing(&self, p: [f64; 2]) -> Vec<LaneId> {
        self.lanes.iter().filter(|l| l.contains(p)).map(|l| l.id).collect()
    }

    /// Lanes and connectors within `radius` of `p` (by polygon distance).
    pub fn lanes_within(&self, p: [f64; 2], radius: f64) -> Vec<LaneId> {
        self.lanes
            .iter()
            .filter(|l| {
                let Some(bb) = l.bbox else { return false };
                let dx = (bb.min().x - p[0]).max(p[0] - bb.max().x).max(0.0);
                let dy = (bb.min().y - p[1]).max(p[1] - bb.max().y).max(0.0);
                dx.hypot(dy) <= radius && l.distance_to(p) <= radius
            })
            .map(|l| l.id)
            .collect()
    }

    /// The lane whose centerline best matches a pose: containing lanes first, smallest heading
    /// error; otherwise the lane with the nearest centerline.
    pub fn best_lane_for_pose(&self, p: [f64; 2], heading: f64) -> Option<LaneId> {
        let heading_err = |l: &Lane| {
            let proj = l.centerline.project(p);
            crate::geometry::wrap_angle(l.centerline.heading_at(proj.s) - heading).abs()
        };
        let containing = self.lanes_containing(p);
        if !containing.is_empty() {
            return containing
                .into_iter()
                .min_by(|&a, &b| heading_err(&self.lanes[a]).total_cmp(&heading_err(&self.lanes[b])));
        }
        self.lanes
            .iter()
            .min_by(|a, b| a.centerline.project(p).distance.total_cmp(&b.centerline.project(p).distance))
            .map(|l| l.id)
    }

    /// Whether `p` lies on a lane, a connector or a drivable area.
    pub fn is_drivable(&self, p: [f64; 2]) -> bool {
        self.lanes.iter().any(|l| l.contains(p)) || self.in_drivable_area(p)
    }

    /// Whether `p` lies in a drivable-area polygon (not counting lanes).
    pub fn in_drivable_area(&self, p: [f64; 2]) -> bool {
        let c = Coord { x: p[0], y: p[1] };
        self.polygons.drivable.iter().any(|a| a.contains(&c))
    }

    /// Distance from `p` to the nearest drivable-area polygon (∞ if there is none).
    pub fn distance_to_drivable_area(&self, p: [f64; 2]) -> f64 {
        let q = Point::new(p[0], p[1]);
        self.polygons.drivable.iter().map(|a| Euclidean.distance(&q, a)).fold(f64::INFINITY, f64::min)
    }

    /// Distance from `p` to the nearest intersection polygon (∞ if there is none; 0 inside).
    pub fn distance_to_intersection(&self, p: [f64; 2]) -> f64 {
        let q = Point::new(p[0], p[1]);
        self.polygons.intersections.iter().map(|a| Euclidean.distance(&q, a)).fold(f64::INFINITY, f64::min)
    }

    /// Whether `p` lies in a pickup/drop-off area.
    pub fn in_pickup_dropoff(&self, p: [f64; 2]) -> bool {
        let c = Coord { x: p[0], y: p[1] };
        self.polygons.pickup_dropoff.iter().any(|a| a.contains(&c))
    }

    /// Index of the first crosswalk containing `p`, if any.
    pub fn crosswalk_containing(&self, p: [f64; 2]) -> Option<usize> {
        let c = Coord { x: p[0], y: p[1] };
        self.polygons.crosswalks.iter().position(|a| a.contains(&c))
    }

    /// The first intersection containing `p`, if any.
    pub fn intersection_containing(&self, p: [f64; 2]) -> Option<IntersectionId> {
        let c = Coord { x: p[0], y: p[1] };
        self.polygons.intersections.iter().position(|a| a.contains(&c))
    }

    /// Crosswalk polygons, indexed like [`Map::crosswalks`]; empty before [`Map::build_index`].
    pub fn crosswalk_polygons(&self) -> &[Polygon<f64>] {
        &self.polygons.crosswalks
    }

    /// Drivable-area polygons, indexed like [`Map::drivable_areas`]; empty before
    /// [`Map::build_index`].
    pub fn drivable_area_polygons(&self) -> &[Polygon<f64>] {
        &self.polygons.drivable
    }

    /// Stop-line polygons, indexed like [`Map::stop_lines`]; empty before [`Map::build_index`].
    pub fn stop_line_polygons(&self) -> &[Polygon<f64>] {
        &self.polygons.stop_lines
    }

    /// Whether two lane objects are the same or directly connected (successor/predecessor).
    pub fn lanes_connected(&self, a: LaneId, b: LaneId) -> bool {
        a == b || self.lanes[a].successors.contains(&b) || self.lanes[a].predecessors.contains(&b)
    }

    /// Speed limit of a lane object as nuPlan's speed-limit metric reads it: a lane's own limit;
    /// a connector's maximum over its incoming and outgoing edges (falling back to its own).
    pub fn effective_speed_limit(&self, id: LaneId) -> Option<f64> {
        let l = &self.lanes[id];
        match l.kind {
            LaneKind::Lane => l.speed_limit,
            LaneKind::Connector => {
                let around: Vec<Option<f64>> =
                    l.predecessors.iter().chain(&l.successors).map(|&n| self.lanes[n].speed_limit).collect();
                if around.is_empty() {
                    return l.speed_limit;
                }
                if around.iter().any(|v| v.is_none()) {
                    return None;
                }
                around.into_iter().flatten().reduce(f64::max)
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn straight_lane(id: LaneId, y: f64) -> Lane {
        let c = Polyline::new(vec![[0.0, y], [50.0, y]]);
        Lane::new(id, LaneKind::Lane, 0, c.clone(), c.offset(1.75), c.offset(-1.75), Some(15.0))
    }

    #[test]
    fn containment_and_validation() {
        let mut map = Map {
            lanes: vec![straight_lane(0, 0.0), straight_lane(1, 3.5)],
            roadblocks: vec![Roadblock {
                id: 0,
                kind: RoadblockKind::Roadblock,
                lanes: vec![1, 0],
                successors: vec![],
                predecessors: vec![],
                intersection: None,
            }],
            ..Default::default()
        };
        map.lanes[0].left_neighbor = Some(1);
        map.validate().unwrap();
        assert_eq!(map.lanes_containing([10.0, 0.5]), vec![0]);
        assert_eq!(map.lanes_containing([10.0, 3.0]), vec![1]);
        assert!(map.lanes_containing([10.0, 8.0]).is_empty());
        assert!(!map.is_drivable([10.0, 8.0]));
        map.lanes[0].successors.push(7);
        assert!(matches!(map.validate(), Err(MapError::DanglingLaneRef { .. })));
    }
}
