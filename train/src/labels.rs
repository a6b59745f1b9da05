//! Per-sample labels for the LLM side (fact sheet §1.4): the Alignment Assistance targets,
//! computed from the logged expert at one log step.

use asyncdriver_sim::geometry::{Pose, wrap_angle};
use asyncdriver_sim::map::{LaneId, LaneKind, Map};
use asyncdriver_sim::metrics::ego_lane_change::find_lane_changes;
use asyncdriver_sim::metrics::route::LaneContext;
use asyncdriver_sim::scenario::Scenario;
use asyncdriver_sim::state::{SignalState, VehicleParameters};
use serde::Serialize;

/// The longitudinal decision looks at the expert this many steps (0.5 s) ahead.
pub const ACCELERATION_LOOKAHEAD_STEPS: usize = 5;
/// |v_now · a_future| below this (m²/s³) is "keep".
pub const ACCELERATION_THRESHOLD: f64 = 0.1;
/// Lane changes are searched over the expert's next 5 s.
pub const LANE_CHANGE_HORIZON_STEPS: usize = 50;
/// Current-lane search gives up beyond this distance of the car centre (m).
pub const LANE_SEARCH_MAX_M: f64 = 3.0;

/// Longitudinal decision classes, in the reference's one-hot order. "Accelerate":
/// `v_now · a_future` above [`ACCELERATION_THRESHOLD`].
pub const ACCELERATE: u8 = 0;
/// Longitudinal class "decelerate": `v_now · a_future` below −[`ACCELERATION_THRESHOLD`].
pub const DECELERATE: u8 = 1;
/// Longitudinal class "keep": `|v_now · a_future|` within [`ACCELERATION_THRESHOLD`].
pub const KEEP: u8 = 2;

/// Traffic-light classes, in the reference's one-hot order (not the lane tensor's order). "Red".
pub const LIGHT_RED: u8 = 0;
/// Traffic-light class "yellow".
pub const LIGHT_YELLOW: u8 = 1;
/// Traffic-light class "green"; also a connector without a signal.
pub const LIGHT_GREEN: u8 = 2;
/// Traffic-light class "unknown": no state record, no connector, or disagreeing connectors.
pub const LIGHT_UNKNOWN: u8 = 3;

/// The Alignment Assistance labels of one sample, as stored in the shards.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, bincode::Encode, bincode::Decode)]
pub struct RawAlignmentLabels {
    /// [vx, vy, ax, ay] of the rear axle now, body frame (m/s, m/s²).
    pub ego_motion: [f32; 4],
    /// [left adjacent lane exists, right adjacent lane exists] of the current lane; `None` when
    /// no lane is within [`LANE_SEARCH_MAX_M`] of the car centre (the reference drops such
    /// samples; we keep them for the planner and let the LLM side skip them).
    pub adjacent_lanes: Option<[bool; 2]>,
    /// [`ACCELERATE`], [`DECELERATE`] or [`KEEP`].
    pub acceleration: u8,
    /// A lane change within the next 5 s.
    pub lane_change: bool,
    /// [`LIGHT_RED`] … [`LIGHT_UNKNOWN`].
    pub traffic_light: u8,
}

/// The lane under the car centre as the reference finds it: growing search radii (0.01, 0.1,
/// 1 m, then 0.1 m steps up to 3 m); among the candidates at the first radius that has any,
/// the one with the smallest heading error.
pub fn current_lane(map: &Map, center: &Pose) -> Option<LaneId> {
    let p = center.point();
    let steps = ((LANE_SEARCH_MAX_M - 1.0) / 0.1).round() as usize;
    let radii = [0.01, 0.1].into_iter().chain((0..=steps).map(|i| 1.0 + 0.1 * i as f64));
    for r in radii {
        let candidates = map.lanes_within(p, r);
        let heading_error = |id: LaneId| {
            let line = &map.lane(id).centerline;
            wrap_angle(line.heading_at(line.project(p).s) - center.heading).abs()
        };
        if let Some(best) = candidates.into_iter().min_by(|&a, &b| heading_error(a).total_cmp(&heading_error(b))) {
            return Some(best);
        }
    }
    None
}

/// The class of the lights relevant to the ego on `lane`: its outgoing connectors when on a
/// lane, the connector itself when on one. A connector without a signal counts as green, one
/// without a state record as unknown; no connector, or disagreeing connectors, is unknown.
pub fn traffic_light_class(map: &Map, lane: Option<LaneId>, lights: &[(LaneId, SignalState)]) -> u8 {
    let Some(lane) = lane else { return LIGHT_UNKNOWN };
    let l = map.lane(lane);
    let connectors: Vec<LaneId> = match l.kind {
        LaneKind::Lane => l.successors.iter().copied().filter(|&s| map.lane(s).is_connector()).collect(),
        LaneKind::Connector => vec![lane],
    };
    let mut classes = connectors.iter().map(|&c| {
        if !map.lane(c).signalized {
            return LIGHT_GREEN;
        }
        match lights.iter().find(|(id, _)| *id == c).map(|(_, s)| *s) {
            Some(SignalState::Red) => LIGHT_RED,
            Some(SignalState::Yellow) => LIGHT_YELLOW,
            Some(SignalState::Green) => LIGHT_GREEN,
            Some(SignalState::Unknown) | None => LIGHT_UNKNOWN,
        }
    });
    let Some(first) = classes.next() else { return LIGHT_UNKNOWN };
    if classes.all(|c| c == first) { first } else { LIGHT_UNKNOWN }
}

/// All labels at log step `step`; the caller guarantees that the log holds
/// [`LANE_CHANGE_HORIZON_STEPS`] more steps.
pub fn alignment_labels(sc: &Scenario, step: usize, vehicle: &VehicleParameters) -> RawAlignmentLabels {
    let now = &sc.ego[step];
    let ego_motion = [now.velocity[0], now.velocity[1], now.acceleration[0], now.acceleration[1]].map(|v| v as f32);

    let lane = current_lane(&sc.map, &now.center(vehicle));
    let adjacent_lanes = lane.map(|id| {
        let l = sc.map.lane(id);
        [l.left_neighbor.is_some(), l.right_neighbor.is_some()]
    });

    let ahead = &sc.ego[(step + ACCELERATION_LOOKAHEAD_STEPS).min(sc.ego.len() - 1)];
    let d = now.velocity[0] * ahead.acceleration[0] + now.velocity[1] * ahead.acceleration[1];
    let acceleration = if d > ACCELERATION_THRESHOLD {
        ACCELERATE
    } else if d < -ACCELERATION_THRESHOLD {
        DECELERATE
    } else {
        KEEP
    };

    let end = (step + LANE_CHANGE_HORIZON_STEPS).min(sc.ego.len() - 1);
    let future = &sc.ego[step + 1..=end];
    let lane_change = if future.len() < 2 {
        false
    } else {
        let ctx = LaneContext::new(&sc.map, future, vehicle);
        let times: Vec<f64> = future.iter().map(|s| s.time_s).collect();
        !find_lane_changes(&sc.map, &times, &ctx.common_or_connected).is_empty()
    };

    let traffic_light = traffic_light_class(&sc.map, lane, &sc.lights_at(step));
    RawAlignmentLabels { ego_motion, adjacent_lanes, acceleration, lane_change, traffic_light }
}
