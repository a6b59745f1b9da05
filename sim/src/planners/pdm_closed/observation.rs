//! What PDM believes about its surroundings (`observation/*`): the drivable-area map around the
//! ego and constant-velocity forecasts of the tracked objects, with red on-route connectors as
//! extra obstacles.
//!
//! tuplan builds one shapely occupancy map per 0.2 s; here an object's footprint at a step is
//! its current rectangle translated by `velocity × t`, computed on demand (no per-step
//! allocation). Step `k` (0.1 s grid) reads the forecast of `t = ⌊k / res⌋ · res · dt`, as
//! PDM's `global_to_local_idcs` does.

use super::centerline::Route;
use super::config::ObservationConfig;
use super::shapes::{Rect, Ring, aabb_point_distance};
use crate::geometry::wrap_angle;
use crate::map::{LaneId, Map};
use crate::state::{AgentKind, EgoState, SignalState, TrackedObject, VehicleParameters};
use std::f64::consts::FRAC_PI_2;

/// A drivable polygon: a lane or connector, or a drivable area (car park).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DrivableId {
    /// A lane or connector, by map lane id.
    Lane(LaneId),
    /// A drivable area, by index into the map's `drivable_area_polygons()` (and
    /// [`MapRings::areas`]).
    Area(usize),
}

/// Geometry of every lane and drivable area, built once per map.
#[derive(Debug, Clone, Default)]
pub struct MapRings {
    /// `lanes[id]` is the ring of lane `id`.
    pub lanes: Vec<Ring>,
    /// `areas[i]` is the ring of the map's `i`-th drivable-area polygon.
    pub areas: Vec<Ring>,
}

impl MapRings {
    /// Rings of every lane and drivable area of `map`.
    pub fn new(map: &Map) -> Self {
        Self {
            lanes: map.lanes.iter().map(|l| Ring::from_polygon(l.polygon())).collect(),
            areas: map.drivable_area_polygons().iter().map(Ring::from_polygon).collect(),
        }
    }
}

/// The drivable polygons near the ego (`get_drivable_area_map`): every interior lane of the
/// roadblocks within the radius, and the drivable areas within it.
#[derive(Debug, Clone, Default)]
pub struct DrivableAreaMap {
    ids: Vec<DrivableId>,
    on_route: Vec<bool>,
}

impl DrivableAreaMap {
    /// Rebuilds the map around `center` (m), reusing its buffers.
    pub fn update(&mut self, map: &Map, rings: &MapRings, route: &Route, center: [f64; 2], radius: f64) {
        self.ids.clear();
        self.on_route.clear();
        for block in &map.roadblocks {
            let near = block.lanes.iter().any(|&l| {
                let r = &rings.lanes[l];
                aabb_point_distance(&r.aabb, center) <= radius && r.point_distance(center) <= radius
            });
            if near {
                for &l in &block.lanes {
                    self.ids.push(DrivableId::Lane(l));
                    self.on_route.push(route.contains_lane(l));
                }
            }
        }
        for (i, r) in rings.areas.iter().enumerate() {
            if aabb_point_distance(&r.aabb, center) <= radius && r.point_distance(center) <= radius {
                self.ids.push(DrivableId::Area(i));
                self.on_route.push(false);
            }
        }
    }

    /// Number of drivable polygons gathered.
    pub fn len(&self) -> usize {
        self.ids.len()
    }

    /// Whether no drivable polygon lies within the radius.
    pub fn is_empty(&self) -> bool {
        self.ids.is_empty()
    }

    /// The gathered polygons; positions in this slice are the `i` of [`DrivableAreaMap::ring`] and
    /// [`DrivableAreaMap::is_on_route`].
    pub fn ids(&self) -> &[DrivableId] {
        &self.ids
    }

    /// Whether polygon `i` is an on-route lane.
    pub fn is_on_route(&self, i: usize) -> bool {
        self.on_route[i]
    }

    /// Geometry of polygon `i` of this map, looked up in `rings`.
    pub fn ring<'a>(&self, rings: &'a MapRings, i: usize) -> &'a Ring {
        match self.ids[i] {
            DrivableId::Lane(l) => &rings.lanes[l],
            DrivableId::Area(a) => &rings.areas[a],
        }
    }
}

/// Identity of a forecast object: a track, or the red light of an on-route connector.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum ObjectId {
    /// A tracked object, by track id.
    Track(u32),
    /// The red light of an on-route connector, by its lane id.
    RedLight(LaneId),
}

impl ObjectId {
    /// Whether this is a red connector rather than a track.
    pub fn is_red_light(self) -> bool {
        matches!(self, ObjectId::RedLight(_))
    }
}

/// The footprint of a forecast object at t = 0.
#[derive(Debug, Clone, PartialEq)]
pub enum Footprint {
    /// A track's box.
    Rect(Rect),
    /// A red connector's lane polygon (index into [`MapRings::lanes`]) and its centroid.
    Lane {
        /// The red connector (map lane id).
        lane: LaneId,
        /// Centroid of the connector's polygon (global, m).
        centroid: [f64; 2],
    },
}

/// One object PDM forecasts at constant velocity over the horizon: a track within the radius,
/// or a red on-route connector (which never moves).
#[derive(Debug, Clone, PartialEq)]
pub struct ForecastObject {
    /// Track id, or the red connector.
    pub id: ObjectId,
    /// `None` for red lights.
    pub kind: Option<AgentKind>,
    /// Footprint at t = 0 (global frame).
    pub footprint: Footprint,
    /// Forecast displacement rate (m/s): |v| along the heading, flipped when the track moves
    /// backwards; zero for static objects and red lights.
    pub dxy: [f64; 2],
    /// Current speed |v| (m/s).
    pub speed: f64,
    /// Box heading (rad).
    pub heading: f64,
}

impl ForecastObject {
    /// Whether the object is a track of a moving kind (vehicle, pedestrian, bicycle).
    pub fn is_agent(&self) -> bool {
        self.kind.is_some_and(AgentKind::is_agent)
    }

    /// nuPlan's `is_track_stopped`: static objects always are; agents below the threshold.
    pub fn is_stopped(&self, threshold: f64) -> bool {
        !self.is_agent() || self.speed <= threshold
    }
}

/// Forecast objects of the current iteration plus the tracks PDM has already collided with.
#[derive(Debug, Clone, Default)]
pub struct Observation {
    objects: Vec<ForecastObject>,
    /// Tracks (and red lights) the ego already overlapped; ignored from then on.
    collided: Vec<ObjectId>,
    interval_s: f64,
    sample_resolution: usize,
    /// Largest valid forecast step on the 0.1 s grid.
    max_step: usize,
    scratch: Vec<(f64, ForecastObject)>,
}

impl Observation {
    /// Forgets everything, including past collisions (a new scenario).
    pub fn reset(&mut self) {
        self.objects.clear();
        self.collided.clear();
    }

    /// Builds the forecast for this iteration (`PDMObservation.update`).
    #[allow(clippy::too_many_arguments)]
    pub fn update(
        &mut self,
        cfg: &ObservationConfig,
        interval_s: f64,
        horizon_steps: usize,
        ego: &EgoState,
        vehicle: &VehicleParameters,
        objects: &[TrackedObject],
        lights: &[(LaneId, SignalState)],
        map: &Map,
        rings: &MapRings,
        route: &Route,
    ) {
        self.interval_s = interval_s;
        self.sample_resolution = cfg.sample_resolution.max(1);
        self.max_step = horizon_steps + self.sample_resolution - 1;
        self.objects.clear();
        let center = ego.center(vehicle).point();
        // Group by kind, each kind sorted by distance and truncated to its cap.
        let caps = [
            (Some(AgentKind::Vehicle), cfg.max_vehicles),
            (Some(AgentKind::Pedestrian), cfg.max_pedestrians),
            (Some(AgentKind::Bicycle), cfg.max_bicycles),
            (None, cfg.max_static_objects),
        ];
        for (kind, cap) in caps {
            self.scratch.clear();
            for o in objects {
                let matches = match kind {
                    Some(k) => o.kind == k,
                    None => o.kind.is_static_object(),
                };
                if !matches || self.collided.contains(&ObjectId::Track(o.id)) {
                    continue;
                }
                let c = o.state.center.point();
                let d = (c[0] - center[0]).hypot(c[1] - center[1]);
                if d > cfg.map_radius {
                    continue;
                }
                self.scratch.push((d, forecast_of(o)));
            }
            self.scratch.sort_by(|a, b| a.0.total_cmp(&b.0));
            self.objects.extend(self.scratch.drain(..).take(cap).map(|(_, f)| f));
        }
        for &(lane, signal) in lights {
            if signal == SignalState::Red && lane < map.lanes.len() && route.contains_lane(lane) {
                self.objects.push(ForecastObject {
                    id: ObjectId::RedLight(lane),
                    kind: None,
                    footprint: Footprint::Lane { lane, centroid: rings.lanes[lane].centroid() },
                    dxy: [0.0, 0.0],
                    speed: 0.0,
                    heading: 0.0,
                });
            }
        }
        // Objects already overlapping the ego are remembered and ignored from now on; a red
        // light only when the ego lies wholly inside the connector.
        let ego_rect = Rect::from_box(&ego.footprint(vehicle));
        for o in &self.objects {
            let hit = match &o.footprint {
                Footprint::Rect(r) => r.intersects(&ego_rect),
                Footprint::Lane { lane, .. } => rings.lanes[*lane].contains_rect(&ego_rect),
            };
            if hit && !self.collided.contains(&o.id) {
                self.collided.push(o.id);
            }
        }
    }

    /// Objects forecast this iteration: vehicles, pedestrians, bicycles, static objects (each kind
    /// nearest first, capped), then red on-route connectors.
    pub fn objects(&self) -> &[ForecastObject] {
        &self.objects
    }

    /// Whether the ego has already overlapped `id` in this scenario (it is then ignored).
    pub fn is_collided(&self, id: ObjectId) -> bool {
        self.collided.contains(&id)
    }

    /// Tracks and red lights the ego has overlapped so far, in the order it first did.
    pub fn collided(&self) -> &[ObjectId] {
        &self.collided
    }

    /// Forecast time (s) read at step `k` of the 0.1 s grid.
    pub fn forecast_time(&self, step: usize) -> f64 {
        let step = step.min(self.max_step);
        ((step / self.sample_resolution) * self.sample_resolution) as f64 * self.interval_s
    }

    /// Footprint rectangle of a track at step `k`; `None` for red lights.
    pub fn rect_at(&self, object: &ForecastObject, step: usize) -> Option<Rect> {
        match &object.footprint {
            Footprint::Rect(r) => {
                let t = self.forecast_time(step);
                Some(r.translated([object.dxy[0] * t, object.dxy[1] * t]))
            }
            Footprint::Lane { .. } => None,
        }
    }

    /// Centroid of an object's footprint at step `k`.
    pub fn centroid_at(&self, object: &ForecastObject, step: usize) -> [f64; 2] {
        match &object.footprint {
            Footprint::Rect(r) => {
                let t = self.forecast_time(step);
                [r.center[0] + object.dxy[0] * t, r.center[1] + object.dxy[1] * t]
            }
            Footprint::Lane { centroid, .. } => *centroid,
        }
    }
}

fn forecast_of(o: &TrackedObject) -> ForecastObject {
    let rect = Rect::from_box(&o.footprint());
    let speed = o.speed();
    let dxy = if o.kind.is_agent() {
        let v = o.state.velocity;
        let velocity_angle = v[1].atan2(v[0]);
        let forward = wrap_angle(o.state.center.heading - velocity_angle).abs() < FRAC_PI_2;
        let heading =
            if forward { o.state.center.heading } else { wrap_angle(o.state.center.heading + std::f64::consts::PI) };
        [heading.cos() * speed, heading.sin() * speed]
    } else {
        [0.0, 0.0]
    };
    ForecastObject {
        id: ObjectId::Track(o.id),
        kind: Some(o.kind),
        footprint: Footprint::Rect(rect),
        dxy,
        speed,
        heading: o.state.center.heading,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::Pose;
    use crate::planners::pdm_closed::centerline::tests::straight_road;
    use crate::state::AgentState;

    pub(crate) fn vehicle(id: u32, x: f64, y: f64, vx: f64) -> TrackedObject {
        TrackedObject {
            id,
            kind: AgentKind::Vehicle,
            state: AgentState { center: Pose::new(x, y, 0.0), velocity: [vx, 0.0] },
            length: 4.5,
            width: 2.0,
        }
    }

    #[test]
    fn forecast_moves_at_constant_velocity_in_0_2_s_steps() {
        let map = straight_road(2, 60.0, 1, 15.0);
        let rings = MapRings::new(&map);
        let route = Route::new(&map, &[0, 1]);
        let ego = EgoState { rear_axle: Pose::new(0.0, 0.0, 0.0), ..Default::default() };
        let mut obs = Observation::default();
        let objects = [vehicle(1, 20.0, 0.0, 5.0), vehicle(2, 120.0, 0.0, 0.0), vehicle(3, 1.0, 0.0, 0.0)];
        let v = VehicleParameters::PACIFICA;
        obs.update(
            &ObservationConfig::default(),
            0.1,
            80,
            &ego,
            &v,
            &objects,
            &[(1, SignalState::Red)],
            &map,
            &rings,
            &route,
        );
        // The far vehicle is dropped; the overlapping one is recorded as collided.
        assert_eq!(obs.objects().len(), 3);
        assert!(obs.is_collided(ObjectId::Track(3)));
        let o = &obs.objects()[obs.objects().iter().position(|o| o.id == ObjectId::Track(1)).unwrap()];
        assert!((obs.centroid_at(o, 3)[0] - 21.0).abs() < 1e-12);
        assert!((obs.centroid_at(o, 4)[0] - 22.0).abs() < 1e-12);
        assert!(obs.objects().iter().any(|o| o.id == ObjectId::RedLight(1)));
        // Next iteration: the collided track is no longer observed.
        obs.update(&ObservationConfig::default(), 0.1, 80, &ego, &v, &objects, &[], &map, &rings, &route);
        assert_eq!(obs.objects().len(), 1);
        let mut drivable = DrivableAreaMap::default();
        drivable.update(&map, &rings, &route, [0.0, 0.0], 50.0);
        assert_eq!(drivable.len(), 1);
        drivable.update(&map, &rings, &route, [70.0, 0.0], 50.0);
        assert_eq!(drivable.len(), 2);
    }
}
