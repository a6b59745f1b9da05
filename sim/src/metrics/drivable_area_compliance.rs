//! `drivable_area_compliance`: whether the ego ever leaves the drivable surface by more than
//! 0.3 m.
//!
//! Per step, a footprint corner is outside when it lies in no lane object and not in the
//! DRIVABLE_AREA layer. An outside corner is far unless it is within the threshold of the lane
//! objects of the ego centre or of the drivable area. Being far once makes the score 0.
//!
//! nuPlan's DRIVABLE_AREA layer covers the whole road surface (roadblocks, intersections, car
//! parks). Our map stores lanes and connectors, intersection polygons, and separate
//! drivable-area polygons for the rest, so the layer here is their union
//! ([`on_drivable_layer`]), and the distance to it is the smallest distance to a lane polygon,
//! an intersection or a drivable-area polygon. Intersections matter where the lanes do not tile
//! the junction: recorded maps whose connectors are centerlines with offset boundaries leave
//! gaps between them that the junction's surface covers.

use super::route::{LaneContext, RouteObjects, corners_nuplan_order};
use super::statistics::Statistic;
use crate::map::Map;
use crate::state::{EgoState, VehicleParameters};
use serde::{Deserialize, Serialize};

/// nuPlan's metric name, also the name of its single BOOLEAN statistic.
pub const NAME: &str = "drivable_area_compliance";
/// Tolerated distance (m) of a corner outside the drivable surface.
pub const MAX_VIOLATION_THRESHOLD: f64 = 0.3;

/// Whether `p` lies on the drivable layer as defined above.
pub fn on_drivable_layer(map: &Map, p: [f64; 2]) -> bool {
    map.is_drivable(p) || map.intersection_containing(p).is_some()
}

/// Distance (m) from `p` to the drivable layer as defined above (∞ on an empty map).
pub fn distance_to_drivable_layer(map: &Map, p: [f64; 2]) -> f64 {
    let lanes = map.lanes.iter().map(|l| l.distance_to(p)).fold(f64::INFINITY, f64::min);
    lanes.min(map.distance_to_drivable_area(p)).min(map.distance_to_intersection(p))
}

fn corner_is_far(map: &Map, center_objects: &RouteObjects, corner: [f64; 2], threshold: f64) -> bool {
    if !center_objects.is_empty() {
        let d = center_objects.iter().map(|&id| map.lane(id).distance_to(corner)).fold(f64::INFINITY, f64::min);
        if d < threshold {
            return false;
        }
    }
    distance_to_drivable_layer(map, corner) >= threshold
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
/// Per-step drivable-surface status of the ego footprint.
pub struct DrivableAreaResult {
    /// Per step: 1 when all four corners are on the drivable surface.
    pub corners_in_drivable_area: Vec<f64>,
    /// First step at which a corner was farther out than the threshold.
    pub first_far_step: Option<usize>,
}

impl DrivableAreaResult {
    /// 1 when no corner was ever farther out than the threshold, else 0.
    pub fn score(&self) -> f64 {
        if self.first_far_step.is_some() { 0.0 } else { 1.0 }
    }

    /// nuPlan's statistic list: one BOOLEAN named [`NAME`], true when compliant.
    pub fn statistics(&self) -> Vec<Statistic> {
        vec![Statistic::boolean(NAME, self.first_far_step.is_none())]
    }
}

/// `ego`: `[n]` states; `lanes`: the lane context of the same history.
pub fn drivable_area_compliance(
    map: &Map,
    ego: &[EgoState],
    lanes: &LaneContext,
    vehicle: &VehicleParameters,
    threshold: f64,
) -> DrivableAreaResult {
    let mut corners_in = Vec::with_capacity(ego.len());
    let mut first_far_step = None;
    for (step, state) in ego.iter().enumerate() {
        let corners = corners_nuplan_order(&state.footprint(vehicle));
        let empty = Default::default();
        let corner_objs = lanes.corners_route.get(step).unwrap_or(&empty);
        let center = lanes.ego_driven_route.get(step).map_or(&[][..], |v| v.as_slice()).to_vec();
        let outside: Vec<usize> =
            (0..4).filter(|&k| corner_objs[k].is_empty() && !on_drivable_layer(map, corners[k])).collect();
        if first_far_step.is_none() && outside.iter().any(|&k| corner_is_far(map, &center, corners[k], threshold)) {
            first_far_step = Some(step);
        }
        corners_in.push(if outside.is_empty() { 1.0 } else { 0.0 });
    }
    DrivableAreaResult { corners_in_drivable_area: corners_in, first_far_step }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::Pose;
    use crate::metrics::testing::{drive, straight_road};

    const V: VehicleParameters = VehicleParameters::PACIFICA;

    fn run(map: &Map, ego: &[EgoState]) -> DrivableAreaResult {
        let lanes = LaneContext::new(map, ego, &V);
        drivable_area_compliance(map, ego, &lanes, &V, MAX_VIOLATION_THRESHOLD)
    }

    /// Drifts sideways at 1 m/s from the lane centre for 5 s.
    fn drift() -> Vec<EgoState> {
        drive(51, |t| Pose::new(50.0 + 5.0 * t, t, 0.0), 5.0)
    }

    #[test]
    fn leaving_the_road_is_a_violation() {
        let r = run(&straight_road(false), &drift());
        // Corners leave the lane once y > 1.75 − 1.1485; "far" 0.3 m later, at y ≈ 0.90.
        let step = r.first_far_step.expect("the ego left the road");
        assert!((9..=10).contains(&step), "{step}");
        assert_eq!(r.score(), 0.0);
        assert!(r.corners_in_drivable_area[..6].iter().all(|&v| v == 1.0));
    }

    #[test]
    fn a_car_park_beside_the_road_is_drivable() {
        let r = run(&straight_road(true), &drift());
        assert_eq!(r.first_far_step, None);
        assert_eq!(r.score(), 1.0);
        let small_excursion = drive(11, |t| Pose::new(50.0, 0.5 + t, 0.0), 1.0);
        // Within 0.3 m of the lane: tolerated.
        let r = run(&straight_road(false), &small_excursion[..3]);
        assert_eq!(r.score(), 1.0);
    }

    #[test]
    fn an_intersection_surface_is_drivable() {
        // The junction's surface beside the lane, as nuPlan's DRIVABLE_AREA layer has it.
        let mut map = straight_road(false);
        map.intersections = vec![crate::map::Intersection {
            id: 0,
            outline: vec![[40.0, 0.0], [120.0, 0.0], [120.0, 20.0], [40.0, 20.0]],
            signalized: false,
        }];
        map.validate().expect("test map is valid");
        assert!(!map.is_drivable([60.0, 5.0]) && on_drivable_layer(&map, [60.0, 5.0]));
        assert_eq!(run(&map, &drift()).first_far_step, None);
        assert!((distance_to_drivable_layer(&map, [60.0, 21.0]) - 1.0).abs() < 1e-9);
    }
}
