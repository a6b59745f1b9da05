//! The planner's observation: world state → [`SceneFrame`] (AsyncDriver fact sheet §1).
//!
//! GameFormer's vectorised scene, in the ego frame of the current state (origin at the rear
//! axle, x forward, y left):
//! - `ego_agent_past` (21, 7): the last 21 ego states, poses transformed, velocities and
//!   accelerations left in each state's own body frame (as the reference does).
//! - `neighbor_agents_past` (20, 21, 11): vehicles, pedestrians and bicycles present now; a frame
//!   where one is missing takes its next later state (back-fill from the present); poses and
//!   velocities in the ego frame; yaw rate by a Savitzky–Golay derivative (window 3, order 2) of
//!   the unwrapped heading; nearest 20 by current distance; in simulation those more than 6 m
//!   behind the rear axle are then skipped. Optionally
//!   ([`ObservationConfig::static_object_rows`]) the nearest static objects ahead follow the
//!   agents in their own rows; the reference never shows the planner a cone.
//! - `map_lanes` (40, 50, 7), `map_crosswalks` (5, 30, 3), `route_lanes` (10, 50, 3): map
//!   elements within the map radius, nearest (by closest point) first, resampled by point index,
//!   with per-point headings and, for lanes, the traffic-light one-hot.
//!
//! The map radius is 60 m in training and simulation alike. The reference's closed loop queries
//! only 10 m (while its training data used 60 m); we deliberately do not reproduce that
//! mismatch.
//!
//! Beyond the reference tensors the frame carries the route reference path (see
//! [`ObservationBuilder`]), the ego's speed and acceleration, the current speed limit and the
//! run-time routing instruction ([`crate::instructions::runtime_instruction`] rule).
//!
//! [`ObservationBuilder`] precomputes per-map data once (lane and crosswalk bounding boxes, the
//! route's roadblock order); [`build_scene_frame`] is the one-call convenience form.

use crate::geometry::{Polyline, Pose, distance, wrap_angle};
use crate::instructions;
use crate::map::{LaneId, Map, RoadblockId};
use crate::planner::PlannerInput;
use crate::state::EgoState;
use asyncdriver_protocol::dims::*;
use asyncdriver_protocol::{FixedText, RoutePoint, SceneFrame, scene_flags};
use std::collections::HashMap;

/// How the observation is built.
#[derive(Debug, Clone, PartialEq)]
pub struct ObservationConfig {
    /// Radius of the map query around the rear axle (m).
    pub map_radius_m: f64,
    /// Skip agents more than `behind_cutoff_m` behind the rear axle (the reference does this in
    /// simulation only, and only after choosing the 20 nearest, so skipped agents are not
    /// replaced by farther ones).
    pub drop_agents_behind: bool,
    /// Current ego-frame x below which an agent is skipped (m, negative = behind).
    pub behind_cutoff_m: f64,
    /// Differentiate yaw rates over one extra, older frame that is not output. The reference's
    /// simulation history buffer holds 22 states and drops the oldest after the yaw rate, so
    /// the first output frame gets a central difference instead of the edge rule.
    pub yaw_rate_lead_frame: bool,
    /// Speed limit used where the map has none (m/s); such frames carry
    /// [`scene_flags::SPEED_LIMIT_DEFAULTED`].
    pub default_speed_limit_mps: f64,
    /// Reference path: lanes whose centerline is within this distance of the rear axle are
    /// start candidates (m); the reference planner uses 4 m.
    pub path_candidate_radius_m: f64,
    /// Reference path: no path when no lane centerline is this close (m); the reference
    /// planner gives up beyond 7 m from the route.
    pub path_max_start_distance_m: f64,
    /// At most this many neighbour rows hold static objects (cones, barriers, signs, parked
    /// obstacles the log marks static): the nearest ones not behind
    /// [`Self::behind_cutoff_m`], written after the agents, with an all-zero type one-hot and
    /// zero velocity; the agents keep the other rows. 0 (the default) is the reference's
    /// observation, which holds agents only and so never shows a planner a cone. Frames built
    /// with it carry [`scene_flags::STATIC_OBJECT_ROWS`].
    pub static_object_rows: usize,
}

impl ObservationConfig {
    /// The closed-loop configuration.
    pub fn simulation() -> Self {
        Self {
            map_radius_m: 60.0,
            drop_agents_behind: true,
            behind_cutoff_m: -6.0,
            yaw_rate_lead_frame: true,
            default_speed_limit_mps: 15.0,
            path_candidate_radius_m: 4.0,
            path_max_start_distance_m: 7.0,
            static_object_rows: 0,
        }
    }

    /// The training-data configuration: no behind filter, 21-frame yaw rates.
    pub fn training() -> Self {
        Self { drop_agents_behind: false, yaw_rate_lead_frame: false, ..Self::simulation() }
    }

    /// This configuration with `rows` static-object rows ([`Self::static_object_rows`]).
    pub fn with_static_object_rows(self, rows: usize) -> Self {
        Self { static_object_rows: rows.min(MAX_NEIGHBORS), ..self }
    }
}

impl Default for ObservationConfig {
    fn default() -> Self {
        Self::simulation()
    }
}

mod agents;
mod polylines;
#[cfg(test)]
pub(crate) mod test_world;
#[cfg(test)]
mod tests;

use agents::*;
pub use polylines::resample_by_index;
use polylines::*;

/// Builds [`SceneFrame`]s for one map and route; construct once per scenario.
#[derive(Debug, Clone)]
pub struct ObservationBuilder<'a> {
    map: &'a Map,
    cfg: ObservationConfig,
    /// Bounds of each lane's polygon (its boundaries and centerline), by lane id.
    lane_bounds: Vec<[f64; 4]>,
    /// Each crosswalk's outline as a closed ring, and its bounds.
    crosswalk_rings: Vec<(Vec<[f64; 2]>, [f64; 4])>,
    /// The route's roadblocks in order.
    route: Vec<RoadblockId>,
    /// Position of each roadblock in the route (first occurrence).
    route_position: HashMap<RoadblockId, usize>,
}

impl<'a> ObservationBuilder<'a> {
    /// Precomputes the per-map data. The map must be indexed ([`Map::validate`] or
    /// [`Map::build_index`]), as for every other map query.
    pub fn new(map: &'a Map, route: &[RoadblockId], cfg: ObservationConfig) -> Self {
        let lane_bounds = map
            .lanes
            .iter()
            .map(|l| {
                let pts = l.left_boundary.points().iter().chain(l.right_boundary.points()).chain(l.centerline.points());
                bounds(pts.copied())
            })
            .collect();
        let crosswalk_rings = map
            .crosswalks
            .iter()
            .map(|c| {
                let mut ring = c.outline.clone();
                if let (Some(&first), Some(&last)) = (ring.first(), ring.last())
                    && first != last
                {
                    ring.push(first);
                }
                let b = bounds(ring.iter().copied());
                (ring, b)
            })
            .collect();
        let mut route_position = HashMap::new();
        for (i, &r) in route.iter().enumerate() {
            route_position.entry(r).or_insert(i);
        }
        Self { map, cfg, lane_bounds, crosswalk_rings, route: route.to_vec(), route_position }
    }

    /// The settings it builds frames with.
    pub fn config(&self) -> &ObservationConfig {
        &self.cfg
    }

    /// Builds the frame of one iteration (85 KiB by value; see [`Self::fill`] to write into an
    /// existing frame).
    pub fn build(&self, input: &PlannerInput) -> SceneFrame {
        let mut frame = SceneFrame::zeroed();
        self.fill(input, &mut frame);
        frame
    }

    /// Overwrites `frame` with the observation of `input`. `seq` and `timestamp_us` are left 0
    /// for the publisher to stamp.
    pub fn fill(&self, input: &PlannerInput, frame: &mut SceneFrame) {
        self.fill_with_track_ids(input, frame);
    }

    /// [`Self::fill`], also returning the track id of each neighbour row: entry `i` belongs to
    /// row `i` of `neighbor_agents_past`, valid for `i < frame.neighbor_count` (0 beyond).
    /// Training uses it to look up the neighbours' logged futures in the same row order.
    pub fn fill_with_track_ids(&self, input: &PlannerInput, frame: &mut SceneFrame) -> [u32; MAX_NEIGHBORS] {
        let _span = tracing::trace_span!("build_scene_frame", iteration = input.iteration).entered();
        *frame = SceneFrame::zeroed();
        let ego = *input.current_ego();
        frame.tick = input.iteration as u64;
        frame.sim_time_us = (ego.time_s.max(0.0) * 1e6).round() as u64;
        frame.ego_pose_global = [ego.rear_axle.x, ego.rear_axle.y, ego.rear_axle.heading];
        frame.ego_speed = ego.speed() as f32;
        frame.ego_velocity = [ego.velocity[0] as f32, ego.velocity[1] as f32];
        frame.ego_acceleration = [ego.acceleration[0] as f32, ego.acceleration[1] as f32];
        frame.ego_yaw_rate = ego.angular_velocity as f32;
        frame.ego_steering_angle = ego.steering_angle as f32;

        let window = HistoryWindow::new(input, self.cfg.yaw_rate_lead_frame);
        fill_ego_past(&window, &ego.rear_axle, frame);
        let mut track_ids = [0u32; MAX_NEIGHBORS];
        frame.neighbor_count = fill_neighbors(&window, &ego.rear_axle, &self.cfg, frame, &mut track_ids) as u32;
        if self.cfg.static_object_rows > 0 {
            frame.flags |= scene_flags::STATIC_OBJECT_ROWS;
        }
        self.fill_map(input, &ego.rear_axle, frame);
        self.fill_reference_path(&ego, frame);
        track_ids
    }

    fn fill_map(&self, input: &PlannerInput, anchor: &Pose, frame: &mut SceneFrame) {
        let _span = tracing::trace_span!("observation_map").entered();
        let p = [anchor.x, anchor.y];
        let r = self.cfg.map_radius_m;

        // Lanes and connectors whose area comes within the radius (nuPlan's proximal query).
        let mut lanes: Vec<(f64, LaneId)> = Vec::new();
        for lane in &self.map.lanes {
            if bounds_distance(&self.lane_bounds[lane.id], p) > r {
                continue;
            }
            let closest = min_point_distance(lane.centerline.points(), p);
            if closest <= r || lane.distance_to(p) <= r {
                lanes.push((closest, lane.id));
            }
        }
        let mut in_radius_roadblocks: Vec<RoadblockId> =
            lanes.iter().map(|&(_, id)| self.map.lanes[id].roadblock).collect();
        in_radius_roadblocks.sort_unstable();
        in_radius_roadblocks.dedup();

        // Stable sorts keep lane-id order among equal distances.
        lanes.sort_by(|a, b| a.0.total_cmp(&b.0));
        lanes.truncate(MAX_LANES);
        for (row, &(_, id)) in lanes.iter().enumerate() {
            let out = &mut frame.map_lanes[row];
            write_polyline(self.map.lanes[id].centerline.points(), anchor, out);
            let light = lane_light_one_hot(input.traffic_lights, id);
            for pt in out.iter_mut() {
                pt[lane::LIGHT_ONE_HOT].copy_from_slice(&light);
            }
        }
        frame.lane_count = lanes.len() as u32;

        let mut crosswalks: Vec<(f64, usize)> = Vec::new();
        for (i, (ring, b)) in self.crosswalk_rings.iter().enumerate() {
            if ring.is_empty() || bounds_distance(b, p) > r {
                continue;
            }
            let closest = min_point_distance(ring, p);
            let within = closest <= r
                || self.map.crosswalk_polygons().get(i).is_some_and(|poly| {
                    use geo::{Distance, Euclidean, Point};
                    Euclidean.distance(&Point::new(p[0], p[1]), poly) <= r
                });
            if within {
                crosswalks.push((closest, i));
            }
        }
        crosswalks.sort_by(|a, b| a.0.total_cmp(&b.0));
        crosswalks.truncate(MAX_CROSSWALKS);
        for (row, &(_, i)) in crosswalks.iter().enumerate() {
            write_polyline(&self.crosswalk_rings[i].0, anchor, &mut frame.map_crosswalks[row]);
        }
        frame.crosswalk_count = crosswalks.len() as u32;

        // Route lanes: every interior lane of the route roadblocks that lie in the radius,
        // keeping only the first contiguous in-radius run of the route.
        let mut route_lanes: Vec<(f64, LaneId)> = Vec::new();
        let mut started = false;
        for &rb in &self.route {
            if in_radius_roadblocks.binary_search(&rb).is_ok() {
                started = true;
                for &id in &self.map.roadblocks[rb].lanes {
                    route_lanes.push((min_point_distance(self.map.lanes[id].centerline.points(), p), id));
                }
            } else if started {
                break;
            }
        }
        route_lanes.sort_by(|a, b| a.0.total_cmp(&b.0));
        route_lanes.truncate(MAX_ROUTE_LANES);
        for (row, &(_, id)) in route_lanes.iter().enumerate() {
            write_polyline(self.map.lanes[id].centerline.points(), anchor, &mut frame.route_lanes[row]);
        }
        frame.route_lane_count = route_lanes.len() as u32;
    }

    fn route_pos(&self, lane: LaneId) -> Option<usize> {
        self.route_position.get(&self.map.lanes[lane].roadblock).copied()
    }

    /// How many further route roadblocks can be reached from `lane` by following successors in
    /// route order (depth-limited).
    fn route_progress(&self, lane: LaneId, depth: usize) -> usize {
        let Some(pos) = self.route_pos(lane) else { return 0 };
        if depth == 0 {
            return 0;
        }
        self.map.lanes[lane]
            .successors
            .iter()
            .filter(|&&s| self.route_pos(s) == Some(pos + 1))
            .map(|&s| 1 + self.route_progress(s, depth - 1))
            .max()
            .unwrap_or(0)
    }

    /// The successor to follow: the next route roadblock (the one that keeps the route going
    /// longest), else a later route roadblock, else the straightest.
    fn next_lane(&self, lane: LaneId) -> Option<LaneId> {
        let l = &self.map.lanes[lane];
        let pos = self.route_pos(lane);
        let end_heading = l.centerline.heading_at(l.centerline.length());
        let turn = |s: LaneId| wrap_angle(self.map.lanes[s].centerline.heading_at(0.0) - end_heading).abs();
        let rank = |s: LaneId| {
            let sp = self.route_pos(s);
            match (pos, sp) {
                // Lower is better: (class, tie-break within the class).
                (Some(p), Some(q)) if q == p + 1 => (0, usize::MAX - self.route_progress(s, ROUTE_LOOKAHEAD)),
                (_, Some(q)) if pos.is_none_or(|p| q > p) => (1, q),
                _ => (2, 0),
            }
        };
        l.successors.iter().copied().min_by(|&a, &b| rank(a).cmp(&rank(b)).then(turn(a).total_cmp(&turn(b))))
    }

    /// The lane the reference path starts on: among lanes whose centerline passes within the
    /// candidate radius (else the nearest within the start limit), the one that follows the
    /// route furthest, then the nearest with the smaller heading error.
    fn start_lane(&self, pose: &Pose) -> Option<(LaneId, f64)> {
        let p = pose.point();
        let mut candidates: Vec<(LaneId, f64, f64, f64)> = Vec::new();
        for lane in &self.map.lanes {
            if bounds_distance(&self.lane_bounds[lane.id], p) > self.cfg.path_max_start_distance_m {
                continue;
            }
            let proj = lane.centerline.project(p);
            if proj.distance > self.cfg.path_max_start_distance_m {
                continue;
            }
            let heading_err = wrap_angle(lane.centerline.heading_at(proj.s) - pose.heading).abs();
            if heading_err > std::f64::consts::FRAC_PI_2 {
                continue; // driving against this lane
            }
            candidates.push((lane.id, proj.s, proj.distance, heading_err));
        }
        let close: Vec<_> = candidates.iter().copied().filter(|c| c.2 <= self.cfg.path_candidate_radius_m).collect();
        let pool = if close.is_empty() {
            candidates.iter().copied().min_by(|a, b| a.2.total_cmp(&b.2)).into_iter().collect()
        } else {
            close
        };
        let on_route_depth =
            |id: LaneId| if self.route_pos(id).is_some() { 1 + self.route_progress(id, ROUTE_LOOKAHEAD) } else { 0 };
        pool.into_iter()
            .max_by(|a, b| on_route_depth(a.0).cmp(&on_route_depth(b.0)).then((b.2 + b.3).total_cmp(&(a.2 + a.3))))
            .map(|c| (c.0, c.1))
    }

    /// A lane's speed limit as the speed-limit metric reads it, or the default (`true`).
    fn speed_limit(&self, lane: LaneId) -> (f64, bool) {
        match self.map.effective_speed_limit(lane) {
            Some(v) => (v, false),
            None => (self.cfg.default_speed_limit_mps, true),
        }
    }

    fn fill_reference_path(&self, ego: &EgoState, frame: &mut SceneFrame) {
        let _span = tracing::trace_span!("observation_reference_path").entered();
        let anchor = ego.rear_axle;

        let Some((start, s0)) = self.start_lane(&anchor) else {
            // No lane near: the speed limit comes from the best-matching lane, if any.
            let (limit, defaulted) = match self.map.best_lane_for_pose(anchor.point(), anchor.heading) {
                Some(l) => self.speed_limit(l),
                None => (self.cfg.default_speed_limit_mps, true),
            };
            frame.speed_limit = limit as f32;
            if defaulted {
                frame.flags |= scene_flags::SPEED_LIMIT_DEFAULTED;
            }
            frame.instruction = FixedText::new_truncated(&instructions::Instruction::stop().to_text());
            return;
        };
        let (limit, mut defaulted) = self.speed_limit(start);
        frame.speed_limit = limit as f32;

        // Concatenate centerlines from the ego's projection on, remembering where each lane starts.
        let target = (REFERENCE_PATH_POINTS - 1) as f64 * REFERENCE_PATH_STEP_M + REFERENCE_PATH_STEP_M;
        let first = &self.map.lanes[start].centerline;
        let mut points: Vec<[f64; 2]> = first.substring(s0, first.length()).points().to_vec();
        let mut spans: Vec<(f64, LaneId)> = vec![(0.0, start)];
        let mut length = first.length() - s0.min(first.length());
        let mut lane = start;
        for _ in 0..MAX_PATH_LANES {
            if length >= target {
                break;
            }
            let Some(next) = self.next_lane(lane) else { break };
            let c = &self.map.lanes[next].centerline;
            if let (Some(&last), Some(&head)) = (points.last(), c.points().first()) {
                length += distance(last, head);
            }
            spans.push((length, next));
            points.extend_from_slice(c.points());
            length += c.length();
            lane = next;
        }
        let path = Polyline::new(points);
        let limits: Vec<(f64, f64)> = spans
            .iter()
            .map(|&(s, id)| {
                let (v, d) = self.speed_limit(id);
                defaulted |= d;
                (s, v)
            })
            .collect();
        let limit_at = |s: f64| {
            let i = limits.partition_point(|&(start_s, _)| start_s <= s).saturating_sub(1);
            limits[i].1
        };

        let n = ((path.length() / REFERENCE_PATH_STEP_M).floor() as usize + 1).min(REFERENCE_PATH_POINTS);
        let local: Vec<[f64; 2]> =
            (0..n).map(|k| anchor.point_to_local(path.point_at(k as f64 * REFERENCE_PATH_STEP_M))).collect();
        let headings: Vec<f64> = (0..n)
            .map(|k| {
                if n < 2 {
                    return wrap_angle(path.heading_at(0.0) - anchor.heading);
                }
                let (a, b) = if k == 0 {
                    (local[0], local[1])
                } else if k == n - 1 {
                    (local[n - 2], local[n - 1])
                } else {
                    (local[k - 1], local[k + 1])
                };
                (b[1] - a[1]).atan2(b[0] - a[0])
            })
            .collect();
        // Curvature by central differences of the heading over 2 steps; the ends copy their
        // neighbours.
        let curvature_at = |k: usize| wrap_angle(headings[k + 1] - headings[k - 1]) / (2.0 * REFERENCE_PATH_STEP_M);
        for k in 0..n {
            let curvature = if n < 3 { 0.0 } else { curvature_at(k.clamp(1, n - 2)) };
            frame.reference_path[k] = RoutePoint {
                x: local[k][0] as f32,
                y: local[k][1] as f32,
                heading: headings[k] as f32,
                curvature: curvature as f32,
                speed_limit: limit_at(k as f64 * REFERENCE_PATH_STEP_M) as f32,
            };
        }
        frame.reference_path_len = n as u32;
        frame.flags |= scene_flags::HAS_REFERENCE_PATH;

        // The instruction from the first 30 m at the reference planner's 0.1 m row spacing.
        let step = instructions::RUNTIME_PATH_STEP_M;
        let rows = ((instructions::RUNTIME_PATH_LENGTH_M + 1.0).min(path.length()) / step).floor() as usize + 1;
        let dense: Vec<Pose> = (0..rows).map(|k| anchor.to_local(&path.pose_at(k as f64 * step))).collect();
        let ins = instructions::instructions_from_path(instructions::truncate_path(
            &dense,
            instructions::RUNTIME_PATH_LENGTH_M,
        ));
        let (text, truncated) = ins.to_text_within(INSTRUCTION_TEXT_BYTES);
        frame.instruction = FixedText::new_truncated(&text);
        if truncated {
            frame.flags |= scene_flags::INSTRUCTION_TRUNCATED;
        }
        if defaulted {
            frame.flags |= scene_flags::SPEED_LIMIT_DEFAULTED;
        }
    }
}

/// Route roadblocks looked ahead when ranking lanes by how far they follow the route.
const ROUTE_LOOKAHEAD: usize = 8;
/// Most lanes concatenated into one reference path (guards against degenerate short lanes).
const MAX_PATH_LANES: usize = 64;

/// Builds the observation of one iteration. Precomputes the per-map data on every call; keep an
/// [`ObservationBuilder`] when building many frames of one scenario.
pub fn build_scene_frame(input: &PlannerInput, cfg: &ObservationConfig) -> SceneFrame {
    ObservationBuilder::new(input.map, input.route_roadblocks, cfg.clone()).build(input)
}
