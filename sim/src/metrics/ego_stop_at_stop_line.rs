//! `ego_stop_at_stop_line`: whether the ego, as the first vehicle at a stop line, comes to a
//! stop there (nuPlan's scenario-dependent metric of the same name).
//!
//! Per history step, as nuplan-devkit's `EgoStopAtStopLineStatistics` does:
//! 1. the ego's front edge (front-left to front-right corner) has its midpoint on a LANE (not a
//!    connector); the nearest stop-line polygon to that midpoint is taken, and kept only if it
//!    overlaps that lane;
//! 2. the front edge touches the stop-line polygon;
//! 3. no other object lies on the ego's path to go (the rest of its lane's baseline from the ego
//!    centre's projection, widened to the ego's width): the ego is the first vehicle at the line;
//! 4. the step's speed and the distance from the front edge to the polygon's first edge (the line
//!    itself) are recorded, grouped by stop line while the stop line stays the same.
//!
//! Each group is judged at its record of smallest distance: stopped when that distance is below
//! `distance_threshold` and the speed there below `velocity_threshold`. No group gives no
//! statistics at all (nuPlan returns an empty list).

use super::statistics::{Statistic, StatisticType};
use crate::geometry::{OrientedBox, Pose};
use crate::map::{LaneKind, Map};
use crate::state::{EgoState, TrackedObject, VehicleParameters};
use geo::{Coord, Distance, Euclidean, Intersects, Line, Polygon};
use serde::{Deserialize, Serialize};

/// nuPlan's metric name.
pub const NAME: &str = "ego_stop_at_stop_line";
/// nuPlan's `ego_stop_at_stop_line_statistics.yaml`: the ego front within 5 m of the line …
pub const DISTANCE_THRESHOLD: f64 = 5.0;
/// … and slower than 0.1 m/s counts as stopped.
pub const VELOCITY_THRESHOLD: f64 = 0.1;

/// The two thresholds of the stop decision.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StopLineParams {
    /// Largest distance from the front edge to the line that still counts as at the line (m).
    pub distance_threshold: f64,
    /// Speed below which the ego counts as stopped (m/s).
    pub velocity_threshold: f64,
}

impl Default for StopLineParams {
    fn default() -> Self {
        Self { distance_threshold: DISTANCE_THRESHOLD, velocity_threshold: VELOCITY_THRESHOLD }
    }
}

/// One step with the ego's front on a stop line and nobody ahead.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct StopLineRecord {
    /// Simulation time of the step (s).
    pub time_s: f64,
    /// Rear-axle speed (m/s).
    pub speed: f64,
    /// Distance from the front edge to the stop line's first edge (m).
    pub distance_to_stop_line: f64,
}

/// Consecutive records at one stop line.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StopLineVisit {
    /// Index into `Map::stop_lines`.
    pub stop_line: usize,
    /// The qualifying steps, in time order; never empty for a visit produced by the metric.
    pub records: Vec<StopLineRecord>,
}

impl StopLineVisit {
    /// The record of smallest distance (the first one on ties, as `np.argmin`).
    pub fn closest(&self) -> Option<&StopLineRecord> {
        self.records
            .iter()
            .reduce(|best, r| if r.distance_to_stop_line < best.distance_to_stop_line { r } else { best })
    }

    /// Whether the ego stopped at this line.
    pub fn stopped(&self, params: &StopLineParams) -> bool {
        self.closest()
            .is_some_and(|r| r.distance_to_stop_line < params.distance_threshold && r.speed < params.velocity_threshold)
    }
}

/// The visits of one history and the thresholds they are judged by.
#[derive(Debug, Clone, PartialEq)]
pub struct StopAtStopLineResult {
    /// Every stop-line visit, in time order.
    pub visits: Vec<StopLineVisit>,
    /// Thresholds [`StopLineVisit::stopped`] is judged with.
    pub params: StopLineParams,
}

impl StopAtStopLineResult {
    /// COUNT stops, COUNT visits, VALUE mean closest distance, VALUE mean speed there; empty
    /// without visits.
    pub fn statistics(&self) -> Vec<Statistic> {
        let closest: Vec<&StopLineRecord> = self.visits.iter().filter_map(StopLineVisit::closest).collect();
        if closest.is_empty() {
            return Vec::new();
        }
        let n = closest.len() as f64;
        let stops = self.visits.iter().filter(|v| v.stopped(&self.params)).count();
        vec![
            Statistic::count("number_of_ego_stop_before_stop_line", stops),
            Statistic::count("number_of_ego_before_stop_line", closest.len()),
            Statistic::new(
                "mean_ego_min_distance_to_stop_line",
                StatisticType::Value,
                closest.iter().map(|r| r.distance_to_stop_line).sum::<f64>() / n,
            ),
            Statistic::new(
                "mean_ego_min_velocity_before_stop_line",
                StatisticType::Value,
                closest.iter().map(|r| r.speed).sum::<f64>() / n,
            ),
        ]
    }

    /// The recorded speeds of every visit, in order (nuPlan's time series).
    pub fn speeds(&self) -> Vec<f64> {
        self.visits.iter().flat_map(|v| v.records.iter().map(|r| r.speed)).collect()
    }
}

fn coord(p: [f64; 2]) -> Coord<f64> {
    Coord { x: p[0], y: p[1] }
}

/// The stop line a front edge midpoint is nearest to, with its polygon, when the midpoint lies on
/// a LANE and the polygon overlaps that lane.
fn nearest_stop_line_in_lane(map: &Map, front_mid: [f64; 2]) -> Option<(usize, &Polygon<f64>)> {
    let lane = map.lanes.iter().find(|l| l.kind == LaneKind::Lane && l.contains(front_mid))?;
    let point = geo::Point::new(front_mid[0], front_mid[1]);
    let (index, polygon) = map
        .stop_line_polygons()
        .iter()
        .enumerate()
        .map(|(i, p)| (i, p, Euclidean.distance(&point, p)))
        .min_by(|a, b| a.2.total_cmp(&b.2))
        .map(|(i, p, _)| (i, p))?;
    polygon.intersects(lane.polygon()).then_some((index, polygon))
}

/// Whether any object lies on the ego's path to go: its lane's baseline from the projection of
/// the box centre onward, one box per segment as wide as the ego (flat ends).
fn has_leading_agent(map: &Map, ego: &OrientedBox, objects: &[TrackedObject]) -> bool {
    if objects.is_empty() {
        return false;
    }
    let centre = ego.center.point();
    let Some(lane) = map.lanes.iter().find(|l| l.kind == LaneKind::Lane && l.contains(centre)) else {
        return false;
    };
    let baseline = &lane.centerline;
    let path = baseline.substring(baseline.project(centre).s, baseline.length());
    let corridor: Vec<OrientedBox> = path
        .points()
        .windows(2)
        .filter_map(|w| {
            let (a, b) = (w[0], w[1]);
            let length = crate::geometry::distance(a, b);
            (length > 0.0).then(|| {
                let mid = Pose::new(0.5 * (a[0] + b[0]), 0.5 * (a[1] + b[1]), (b[1] - a[1]).atan2(b[0] - a[0]));
                OrientedBox::new(mid, length, ego.width)
            })
        })
        .collect();
    objects.iter().any(|o| {
        let footprint = o.footprint();
        corridor.iter().any(|c| c.intersects(&footprint))
    })
}

/// `states`: the ego history `[n]`; `objects`: the tracked objects per step `[n]` (a shorter
/// list counts the missing steps as empty). The map's stop lines are its `stop_lines`.
pub fn ego_stop_at_stop_line(
    states: &[EgoState],
    objects: &[Vec<TrackedObject>],
    map: &Map,
    vehicle: &VehicleParameters,
    params: StopLineParams,
) -> StopAtStopLineResult {
    let map = map.indexed();
    let mut visits: Vec<StopLineVisit> = Vec::new();
    // nuPlan keeps the previous stop line across steps that record nothing.
    let mut previous: Option<usize> = None;
    for (i, state) in states.iter().enumerate() {
        let footprint = state.footprint(vehicle);
        let corners = footprint.corners();
        let front = Line::new(coord(corners[0]), coord(corners[1]));
        let front_mid = [0.5 * (corners[0][0] + corners[1][0]), 0.5 * (corners[0][1] + corners[1][1])];
        let Some((stop_line, polygon)) = nearest_stop_line_in_lane(&map, front_mid) else { continue };
        if !front.intersects(polygon) {
            continue;
        }
        let step_objects = objects.get(i).map_or(&[][..], Vec::as_slice);
        if has_leading_agent(&map, &footprint, step_objects) {
            continue;
        }
        let ring = &polygon.exterior().0;
        let Some(line) = ring.get(..2).map(|p| Line::new(p[0], p[1])) else { continue };
        let record = StopLineRecord {
            time_s: state.time_s,
            speed: state.speed(),
            distance_to_stop_line: Euclidean.distance(&line, &front),
        };
        match visits.last_mut() {
            Some(visit) if previous == Some(stop_line) => visit.records.push(record),
            _ => visits.push(StopLineVisit { stop_line, records: vec![record] }),
        }
        previous = Some(stop_line);
    }
    StopAtStopLineResult { visits, params }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::Polyline;
    use crate::map::{Lane, StopLine};
    use crate::state::{AgentKind, AgentState};

    const WIDTH: f64 = 3.5;

    /// One straight lane along +x from 0 to 60 m and a connector beyond; a 0.5 m stop band
    /// ending at x = 60 (its first edge), as the generator draws it.
    fn approach() -> Map {
        let lane = |id, kind, x0: f64, x1: f64, rb| {
            let line = |y: f64| Polyline::new(vec![[x0, y], [x1, y]]);
            Lane::new(id, kind, rb, line(0.0), line(WIDTH / 2.0), line(-WIDTH / 2.0), Some(10.0))
        };
        let mut map = Map::default();
        map.lanes = vec![lane(0, LaneKind::Lane, 0.0, 60.0, 0), lane(1, LaneKind::Connector, 60.0, 80.0, 1)];
        map.stop_lines = vec![StopLine {
            id: 0,
            outline: vec![[60.0, 1.75], [60.0, -1.75], [59.5, -1.75], [59.5, 1.75], [60.0, 1.75]],
            lane: 1,
        }];
        map.build_index();
        map
    }

    /// The ego's front edge at `front_x` at each step, with the given speeds.
    fn drive(fronts_and_speeds: &[(f64, f64)]) -> Vec<EgoState> {
        let v = VehicleParameters::PACIFICA;
        fronts_and_speeds
            .iter()
            .enumerate()
            .map(|(i, &(front, speed))| EgoState {
                time_s: i as f64 * 0.1,
                rear_axle: Pose::new(front - v.front_length, 0.0, 0.0),
                velocity: [speed, 0.0],
                ..Default::default()
            })
            .collect()
    }

    fn run(states: &[EgoState], objects: &[Vec<TrackedObject>]) -> StopAtStopLineResult {
        ego_stop_at_stop_line(states, objects, &approach(), &VehicleParameters::PACIFICA, StopLineParams::default())
    }

    #[test]
    fn stopping_with_the_nose_on_the_band_counts_as_a_stop() {
        let states = drive(&[(55.0, 3.0), (59.4, 1.0), (59.6, 0.3), (59.7, 0.05), (59.7, 0.0)]);
        let r = run(&states, &[]);
        assert_eq!(r.visits.len(), 1);
        // Only the three steps with the front edge inside the band are recorded.
        assert_eq!(r.visits[0].records.len(), 3);
        let stats = r.statistics();
        let value = |name: &str| stats.iter().find(|s| s.name == name).map(|s| s.value);
        assert_eq!(value("number_of_ego_stop_before_stop_line"), Some(1.0));
        assert_eq!(value("number_of_ego_before_stop_line"), Some(1.0));
        // The first record at the smallest distance (0.3 m) is the one judged.
        assert!((value("mean_ego_min_distance_to_stop_line").unwrap() - 0.3).abs() < 1e-9);
        assert!((value("mean_ego_min_velocity_before_stop_line").unwrap() - 0.05).abs() < 1e-9);
        assert_eq!(r.speeds(), vec![0.3, 0.05, 0.0]);
    }

    #[test]
    fn rolling_through_is_a_visit_without_a_stop() {
        let states = drive(&[(59.4, 8.0), (59.8, 8.0), (60.6, 8.0)]);
        let stats = run(&states, &[]).statistics();
        assert_eq!(stats[0].value, 0.0, "{stats:?}");
        assert_eq!(stats[1].value, 1.0, "{stats:?}");
    }

    #[test]
    fn a_vehicle_ahead_in_the_lane_means_the_ego_is_not_first() {
        let states = drive(&[(59.7, 0.0), (59.7, 0.0)]);
        // A pedestrian on the band just ahead of the bumper, still in the lane.
        let ahead = TrackedObject {
            id: 7,
            kind: AgentKind::Pedestrian,
            state: AgentState { center: Pose::new(59.98, 0.0, 0.0), velocity: [0.0, 0.0] },
            length: 0.5,
            width: 0.5,
        };
        // At the second step someone is ahead: only the first one is recorded.
        let r = run(&states, &[vec![], vec![ahead]]);
        assert_eq!(r.visits.len(), 1);
        assert_eq!(r.visits[0].records.len(), 1);
        // Someone in the next lane over is not ahead.
        let beside = TrackedObject { state: AgentState { center: Pose::new(59.0, 4.0, 0.0), ..ahead.state }, ..ahead };
        let r = run(&states, &[vec![beside], vec![beside]]);
        assert_eq!(r.visits[0].records.len(), 2);
    }

    #[test]
    fn never_reaching_a_stop_line_gives_no_statistics() {
        let states = drive(&[(10.0, 5.0), (20.0, 5.0)]);
        let r = run(&states, &[]);
        assert!(r.visits.is_empty());
        assert!(r.statistics().is_empty());
        let mut no_lines = approach();
        no_lines.stop_lines.clear();
        no_lines.build_index();
        let r = ego_stop_at_stop_line(&states, &[], &no_lines, &VehicleParameters::PACIFICA, StopLineParams::default());
        assert!(r.statistics().is_empty());
    }
}
