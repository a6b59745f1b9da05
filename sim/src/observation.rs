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

use crate::geometry::{Polyline, Pose, distance, unwrap_angles, wrap_angle};
use crate::instructions;
use crate::map::{LaneId, Map, RoadblockId};
use crate::planner::PlannerInput;
use crate::state::{AgentKind, EgoState, SignalState, TrackedObject};
use asyncdriver_protocol::dims::{self, *};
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

/// Axis-aligned bounds [min_x, min_y, max_x, max_y] of a point set.
fn bounds(points: impl IntoIterator<Item = [f64; 2]>) -> [f64; 4] {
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
fn bounds_distance(b: &[f64; 4], p: [f64; 2]) -> f64 {
    let dx = (b[0] - p[0]).max(p[0] - b[2]).max(0.0);
    let dy = (b[1] - p[1]).max(p[1] - b[3]).max(0.0);
    dx.hypot(dy)
}

fn min_point_distance(points: &[[f64; 2]], p: [f64; 2]) -> f64 {
    points.iter().map(|q| distance(*q, p)).fold(f64::INFINITY, f64::min)
}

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

/// The frames the tensors are computed over: the last `len` steps of the history, oldest
/// first. A history shorter than that is front-padded with its oldest step, timestamps
/// extrapolated back by [`dims::STEP_S`] so that they stay increasing.
struct HistoryWindow<'i> {
    ego: Vec<&'i EgoState>,
    objects: Vec<&'i [TrackedObject]>,
    times: Vec<f64>,
    /// Frames computed but not output (the yaw-rate lead frame).
    lead: usize,
}

impl<'i> HistoryWindow<'i> {
    fn new(input: &PlannerInput<'i>, lead_frame: bool) -> Self {
        let lead = usize::from(lead_frame);
        let len = EGO_PAST_STEPS + lead;
        let n = input.ego_history.len();
        let m = input.object_history.len();
        let mut ego = Vec::with_capacity(len);
        let mut objects = Vec::with_capacity(len);
        let mut times = Vec::with_capacity(len);
        for t in 0..len {
            let back = len - 1 - t; // steps before the current one
            let e = &input.ego_history[n - 1 - back.min(n - 1)];
            ego.push(e);
            times.push(input.ego_history[n - 1 - back.min(n - 1)].time_s - back.saturating_sub(n - 1) as f64 * STEP_S);
            objects.push(if m == 0 { &[][..] } else { input.object_history[m - 1 - back.min(m - 1)].as_slice() });
        }
        Self { ego, objects, times, lead }
    }

    fn len(&self) -> usize {
        self.ego.len()
    }
}

fn fill_ego_past(window: &HistoryWindow, anchor: &Pose, frame: &mut SceneFrame) {
    for (row, e) in frame.ego_agent_past.iter_mut().zip(&window.ego[window.lead..]) {
        let local = anchor.to_local(&e.rear_axle);
        row[ego::X] = local.x as f32;
        row[ego::Y] = local.y as f32;
        row[ego::HEADING] = local.heading as f32;
        row[ego::VX] = e.velocity[0] as f32;
        row[ego::VY] = e.velocity[1] as f32;
        row[ego::AX] = e.acceleration[0] as f32;
        row[ego::AY] = e.acceleration[1] as f32;
    }
}

/// The Savitzky–Golay first derivative with window 3 and order 2 as nuPlan computes it: the
/// central difference `(y[i+1] − y[i−1]) / 2δ` inside, and at both ends the plain difference of
/// the two end samples, NOT divided by δ (nuPlan's edge rule; kept for fidelity).
pub fn savgol_derivative_w3(y: &[f64], delta: f64) -> Vec<f64> {
    let n = y.len();
    match n {
        0 => Vec::new(),
        1 => vec![0.0],
        _ => {
            let mut d = vec![0.0; n];
            for i in 1..n - 1 {
                d[i] = (y[i + 1] - y[i - 1]) / (2.0 * delta);
            }
            d[0] = y[1] - y[0];
            d[n - 1] = y[n - 1] - y[n - 2];
            d
        }
    }
}

/// One agent at one frame, in the ego frame.
#[derive(Debug, Clone, Copy)]
struct AgentSample {
    pose: Pose,
    /// Velocity rotated into the ego frame (m/s).
    velocity: [f64; 2],
    length: f64,
    width: f64,
}

/// Fills the neighbour tensor and the track id of each written row; returns how many rows were
/// written.
fn fill_neighbors(
    window: &HistoryWindow,
    anchor: &Pose,
    cfg: &ObservationConfig,
    frame: &mut SceneFrame,
    track_ids: &mut [u32; MAX_NEIGHBORS],
) -> usize {
    let _span = tracing::trace_span!("observation_agents").entered();
    let frames = window.len();
    let with_statics = cfg.static_object_rows > 0;
    let observed = |o: &TrackedObject| o.kind.is_agent() || (with_statics && o.kind.is_static_object());
    let current: Vec<&TrackedObject> = window.objects[frames - 1].iter().filter(|o| observed(o)).collect();
    if current.is_empty() {
        return 0;
    }
    // Per past frame, where each track id sits.
    let index: Vec<HashMap<u32, &TrackedObject>> = window.objects[..frames - 1]
        .iter()
        .map(|objs| objs.iter().filter(|o| observed(o)).map(|o| (o.id, o)).collect())
        .collect();

    // Back-filled, ego-frame histories: [agent][frame].
    let histories: Vec<Vec<AgentSample>> = current
        .iter()
        .map(|&now| {
            let mut states = vec![now; frames];
            for t in (0..frames - 1).rev() {
                states[t] = index[t].get(&now.id).copied().unwrap_or(states[t + 1]);
            }
            states
                .iter()
                .map(|o| AgentSample {
                    pose: anchor.to_local(&o.state.center),
                    velocity: anchor.vector_to_local(o.state.velocity),
                    length: o.length,
                    width: o.width,
                })
                .collect()
        })
        .collect();

    let delta = (window.times[frames - 1] - window.times[0]) / (frames - 1) as f64;
    let dist = |i: usize| {
        let p = histories[i][frames - 1].pose;
        p.x.hypot(p.y)
    };
    let by_distance = |mut rows: Vec<usize>| {
        rows.sort_by(|&a, &b| dist(a).total_cmp(&dist(b)));
        rows
    };
    // Static objects behind the ego are never useful to plan with, so they are skipped before
    // the nearest are chosen (in training too), and their rows go to objects ahead.
    let mut statics = by_distance(
        (0..current.len())
            .filter(|&i| current[i].kind.is_static_object() && histories[i][frames - 1].pose.x >= cfg.behind_cutoff_m)
            .collect(),
    );
    statics.truncate(cfg.static_object_rows);
    let mut order = by_distance((0..current.len()).filter(|&i| current[i].kind.is_agent()).collect());
    order.truncate(MAX_NEIGHBORS - statics.len());
    let agent_rows = order.len();
    order.extend(statics);

    let mut written = 0;
    for (rank, i) in order.into_iter().enumerate() {
        let h = &histories[i];
        if rank < agent_rows && cfg.drop_agents_behind && h[frames - 1].pose.x < cfg.behind_cutoff_m {
            continue;
        }
        let headings: Vec<f64> = h.iter().map(|s| s.pose.heading).collect();
        let yaw_rate = savgol_derivative_w3(&unwrap_angles(&headings), delta);
        let one_hot = match current[i].kind {
            AgentKind::Vehicle => [1.0, 0.0, 0.0],
            AgentKind::Pedestrian => [0.0, 1.0, 0.0],
            AgentKind::Bicycle => [0.0, 0.0, 1.0],
            _ => [0.0, 0.0, 0.0],
        };
        let is_static = current[i].kind.is_static_object();
        for (t, row) in frame.neighbor_agents_past[written].iter_mut().enumerate() {
            let f = window.lead + t;
            let a = &h[f];
            use dims::neighbor as n;
            row[n::X] = a.pose.x as f32;
            row[n::Y] = a.pose.y as f32;
            row[n::HEADING] = a.pose.heading as f32;
            // A static object does not move, whatever jitter a recorded track has.
            if !is_static {
                row[n::VX] = a.velocity[0] as f32;
                row[n::VY] = a.velocity[1] as f32;
                row[n::YAW_RATE] = yaw_rate[f] as f32;
            }
            row[n::LENGTH] = a.length as f32;
            row[n::WIDTH] = a.width as f32;
            row[n::TYPE_ONE_HOT].copy_from_slice(&one_hot);
        }
        track_ids[written] = current[i].id;
        written += 1;
    }
    written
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
fn write_polyline<const P: usize, const C: usize>(points: &[[f64; 2]], anchor: &Pose, out: &mut [[f32; C]; P]) {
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
fn lane_light_one_hot(lights: &[(LaneId, SignalState)], lane: LaneId) -> [f32; 4] {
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

#[cfg(test)]
pub(crate) mod test_world {
    //! Small hand-made worlds for the observation tests and the timing run.

    use crate::geometry::{Polyline, Pose};
    use crate::map::{Crosswalk, Lane, LaneKind, Map, Roadblock, RoadblockKind};
    use crate::state::{AgentKind, AgentState, EgoState, TrackedObject};

    pub const HALF_LANE_M: f64 = 1.75;

    pub fn lane(id: usize, kind: LaneKind, roadblock: usize, pts: Vec<[f64; 2]>, limit: Option<f64>) -> Lane {
        let c = Polyline::new(pts);
        Lane::new(id, kind, roadblock, c.clone(), c.offset(HALF_LANE_M), c.offset(-HALF_LANE_M), limit)
    }

    pub fn roadblock(id: usize, kind: RoadblockKind, lanes: Vec<usize>) -> Roadblock {
        Roadblock { id, kind, lanes, successors: vec![], predecessors: vec![], intersection: None }
    }

    pub fn line(a: [f64; 2], b: [f64; 2], step: f64) -> Vec<[f64; 2]> {
        let n = ((b[0] - a[0]).hypot(b[1] - a[1]) / step).ceil().max(1.0) as usize;
        (0..=n)
            .map(|i| {
                let t = i as f64 / n as f64;
                [a[0] + t * (b[0] - a[0]), a[1] + t * (b[1] - a[1])]
            })
            .collect()
    }

    pub fn connect(map: &mut Map, from: usize, to: usize) {
        map.lanes[from].successors.push(to);
        map.lanes[to].predecessors.push(from);
        let (ra, rb) = (map.lanes[from].roadblock, map.lanes[to].roadblock);
        if !map.roadblocks[ra].successors.contains(&rb) {
            map.roadblocks[ra].successors.push(rb);
            map.roadblocks[rb].predecessors.push(ra);
        }
    }

    /// A T-junction: lane 0 (roadblock 0) runs east from (−100, 0) to (0, 0); connector 1
    /// (roadblock 1) goes straight to (20, 0), connector 2 (roadblock 2) turns left on a 10 m
    /// radius to (10, 10); lane 3 (roadblock 3) continues east to (120, 0); lane 4 (roadblock 4)
    /// runs north from (10, 10) to (10, 110); lane 5 (roadblock 0) is lane 0's left neighbour at
    /// y = 3.5 and ends at x = 0. A crosswalk spans lane 3 at x = 30. Speed limits 13 m/s on
    /// lanes, none on connectors' own records. Route: 0 → 2 → 4 (the left turn).
    pub fn t_junction() -> (Map, Vec<usize>) {
        use LaneKind::*;
        let arc: Vec<[f64; 2]> = (0..=16)
            .map(|i| {
                let phi = std::f64::consts::FRAC_PI_2 * i as f64 / 16.0;
                [10.0 * phi.sin(), 10.0 * (1.0 - phi.cos())]
            })
            .collect();
        let mut map = Map::default();
        map.lanes = vec![
            lane(0, Lane, 0, line([-100.0, 0.0], [0.0, 0.0], 1.0), Some(13.0)),
            lane(1, Connector, 1, line([0.0, 0.0], [20.0, 0.0], 1.0), None),
            lane(2, Connector, 2, arc, None),
            lane(3, Lane, 3, line([20.0, 0.0], [120.0, 0.0], 1.0), Some(13.0)),
            lane(4, Lane, 4, line([10.0, 10.0], [10.0, 110.0], 1.0), Some(11.0)),
            lane(5, Lane, 0, line([-100.0, 3.5], [0.0, 3.5], 1.0), Some(13.0)),
        ];
        map.roadblocks = vec![
            roadblock(0, RoadblockKind::Roadblock, vec![5, 0]),
            roadblock(1, RoadblockKind::Connector, vec![1]),
            roadblock(2, RoadblockKind::Connector, vec![2]),
            roadblock(3, RoadblockKind::Roadblock, vec![3]),
            roadblock(4, RoadblockKind::Roadblock, vec![4]),
        ];
        map.crosswalks = vec![Crosswalk { id: 0, outline: vec![[28.0, -4.0], [32.0, -4.0], [32.0, 4.0], [28.0, 4.0]] }];
        map.lanes[0].left_neighbor = Some(5);
        map.lanes[5].right_neighbor = Some(0);
        connect(&mut map, 0, 1);
        connect(&mut map, 0, 2);
        connect(&mut map, 1, 3);
        connect(&mut map, 2, 4);
        map.validate().expect("valid test map");
        (map, vec![0, 2, 4])
    }

    /// An ego history of `n` states driving east along y = `y` at `speed`, the last at x = `x`.
    pub fn ego_history(n: usize, x: f64, y: f64, speed: f64) -> Vec<EgoState> {
        (0..n)
            .map(|k| {
                let back = (n - 1 - k) as f64;
                EgoState {
                    time_s: 10.0 - 0.1 * back,
                    rear_axle: Pose::new(x - speed * 0.1 * back, y, 0.0),
                    velocity: [speed, 0.0],
                    ..Default::default()
                }
            })
            .collect()
    }

    pub fn agent(id: u32, kind: AgentKind, pose: Pose, velocity: [f64; 2]) -> TrackedObject {
        TrackedObject { id, kind, state: AgentState { center: pose, velocity }, length: 4.5, width: 1.9 }
    }

    /// A grid town for timing: `n × n` intersections 100 m apart, two lanes each way on every
    /// road (points every metre), straight/left/right connectors at every junction and a
    /// crosswalk on each approach. Returns the map and an eastbound route along the middle row.
    pub fn grid_town(n: usize) -> (Map, Vec<usize>) {
        const SPACING: f64 = 100.0;
        const HALF_JUNCTION: f64 = 12.0;
        let mut map = Map::default();
        let dirs: [[f64; 2]; 4] = [[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0], [0.0, -1.0]];
        let center = |i: usize, j: usize| [i as f64 * SPACING, j as f64 * SPACING];
        let in_grid = |i: isize, j: isize| i >= 0 && j >= 0 && (i as usize) < n && (j as usize) < n;
        // (i, j, dir) → [inner lane, outer lane] of the segment leaving junction (i, j) along dir.
        let mut segment_lanes = std::collections::HashMap::new();
        let offset = |d: [f64; 2], k: usize| {
            let left = [-d[1], d[0]];
            let o = HALF_LANE_M + 2.0 * HALF_LANE_M * k as f64;
            [-left[0] * o, -left[1] * o]
        };
        for i in 0..n {
            for j in 0..n {
                for (di, d) in dirs.iter().enumerate() {
                    let (ni, nj) = (i as isize + d[0] as isize, j as isize + d[1] as isize);
                    if !in_grid(ni, nj) {
                        continue;
                    }
                    let (a, b) = (center(i, j), center(ni as usize, nj as usize));
                    let rb = map.roadblocks.len();
                    let mut ids = vec![];
                    for k in 0..2 {
                        let o = offset(*d, k);
                        let s = [a[0] + d[0] * HALF_JUNCTION + o[0], a[1] + d[1] * HALF_JUNCTION + o[1]];
                        let e = [b[0] - d[0] * HALF_JUNCTION + o[0], b[1] - d[1] * HALF_JUNCTION + o[1]];
                        let id = map.lanes.len();
                        map.lanes.push(lane(id, LaneKind::Lane, rb, line(s, e, 1.0), Some(13.4)));
                        ids.push(id);
                    }
                    map.lanes[ids[0]].right_neighbor = Some(ids[1]);
                    map.lanes[ids[1]].left_neighbor = Some(ids[0]);
                    map.roadblocks.push(roadblock(rb, RoadblockKind::Roadblock, ids.clone()));
                    segment_lanes.insert((i, j, di), ids);
                }
            }
        }
        for i in 0..n {
            for j in 0..n {
                let c = center(i, j);
                for (din, d) in dirs.iter().enumerate() {
                    // Incoming along d: the segment leaving the junction behind us.
                    let (pi, pj) = (i as isize - d[0] as isize, j as isize - d[1] as isize);
                    if !in_grid(pi, pj) {
                        continue;
                    }
                    let incoming = segment_lanes[&(pi as usize, pj as usize, din)].clone();
                    let p = [c[0] - d[0] * (HALF_JUNCTION - 1.0), c[1] - d[1] * (HALF_JUNCTION - 1.0)];
                    let across = [-d[1] * 8.0, d[0] * 8.0];
                    let along = [d[0] * 1.5, d[1] * 1.5];
                    map.crosswalks.push(Crosswalk {
                        id: map.crosswalks.len(),
                        outline: vec![
                            [p[0] - across[0] - along[0], p[1] - across[1] - along[1]],
                            [p[0] + across[0] - along[0], p[1] + across[1] - along[1]],
                            [p[0] + across[0] + along[0], p[1] + across[1] + along[1]],
                            [p[0] - across[0] + along[0], p[1] - across[1] + along[1]],
                        ],
                    });
                    // (turn, lane index in, lane index out): straight both lanes, left from the
                    // inner lane, right from the outer lane.
                    for (turn, kin, kout) in [(0usize, 0usize, 0usize), (0, 1, 1), (1, 0, 0), (3, 1, 1)] {
                        let dout = (din + turn) % 4;
                        let Some(outgoing) = segment_lanes.get(&(i, j, dout)).cloned() else { continue };
                        let from = incoming[kin];
                        let to = outgoing[kout];
                        let p0 = *map.lanes[from].centerline.points().last().expect("lane points");
                        let p2 = map.lanes[to].centerline.points()[0];
                        let e = dirs[dout];
                        // Control point: where the incoming and outgoing lines cross.
                        let cross = d[0] * e[1] - d[1] * e[0];
                        let ctrl = if cross.abs() < 1e-9 {
                            [(p0[0] + p2[0]) / 2.0, (p0[1] + p2[1]) / 2.0]
                        } else {
                            let w = [p2[0] - p0[0], p2[1] - p0[1]];
                            let t = (w[0] * e[1] - w[1] * e[0]) / cross;
                            [p0[0] + d[0] * t, p0[1] + d[1] * t]
                        };
                        let pts: Vec<[f64; 2]> = (0..=20)
                            .map(|s| {
                                let t = s as f64 / 20.0;
                                let u = 1.0 - t;
                                [
                                    u * u * p0[0] + 2.0 * u * t * ctrl[0] + t * t * p2[0],
                                    u * u * p0[1] + 2.0 * u * t * ctrl[1] + t * t * p2[1],
                                ]
                            })
                            .collect();
                        let rb = map.roadblocks.len();
                        let id = map.lanes.len();
                        map.lanes.push(lane(id, LaneKind::Connector, rb, pts, None));
                        map.roadblocks.push(roadblock(rb, RoadblockKind::Connector, vec![id]));
                        connect(&mut map, from, id);
                        connect(&mut map, id, to);
                    }
                }
            }
        }
        map.validate().expect("valid grid town");
        // Eastbound along the middle row: segment, straight connector of the inner lane, ...
        let row = n / 2;
        let mut route = vec![];
        for i in 0..n - 1 {
            let seg = &segment_lanes[&(i, row, 0)];
            route.push(map.lanes[seg[0]].roadblock);
            if i + 1 < n - 1 {
                let straight = map.lanes[seg[0]]
                    .successors
                    .iter()
                    .copied()
                    .find(|&c| {
                        let next = map.lanes[c].successors[0];
                        segment_lanes[&(i + 1, row, 0)].contains(&next)
                    })
                    .expect("straight connector");
                route.push(map.lanes[straight].roadblock);
            }
        }
        (map, route)
    }
}

#[cfg(test)]
mod tests {
    use super::test_world::*;
    use super::*;
    use crate::state::VehicleParameters;

    fn input<'a>(
        map: &'a Map,
        route: &'a [RoadblockId],
        ego: &'a [EgoState],
        objects: &'a [Vec<TrackedObject>],
        lights: &'a [(LaneId, SignalState)],
    ) -> PlannerInput<'a> {
        PlannerInput {
            iteration: 3,
            ego_history: ego,
            object_history: objects,
            traffic_lights: lights,
            map,
            route_roadblocks: route,
            vehicle: VehicleParameters::PACIFICA,
            commands: &[],
        }
    }

    #[test]
    fn savgol_and_resampling_helpers() {
        let d = savgol_derivative_w3(&[0.0, 1.0, 4.0, 9.0], 0.5);
        // Inside: (y[i+1] − y[i−1]) / (2δ); ends: plain differences.
        assert_eq!(d, vec![1.0, 4.0, 8.0, 5.0]);
        let mut out = [[0.0; 2]; 5];
        resample_by_index(&[[0.0, 0.0], [10.0, 0.0], [10.0, 20.0]], &mut out);
        assert_eq!(out, [[0.0, 0.0], [5.0, 0.0], [10.0, 0.0], [10.0, 10.0], [10.0, 20.0]]);
        resample_by_index(&[[3.0, 4.0]], &mut out);
        assert!(out.iter().all(|p| *p == [3.0, 4.0]));
    }

    #[test]
    fn ego_past_is_in_the_current_frame_with_raw_velocities() {
        let (map, route) = t_junction();
        let mut ego = ego_history(22, -20.0, 0.0, 5.0);
        // Rotate the whole world by 90°: the local poses must not change, raw velocities stay.
        for e in &mut ego {
            e.rear_axle = Pose::new(-e.rear_axle.y, e.rear_axle.x, std::f64::consts::FRAC_PI_2);
            e.acceleration = [0.5, 0.1];
        }
        let objects = vec![vec![]; 22];
        let f = build_scene_frame(&input(&map, &route, &ego, &objects, &[]), &ObservationConfig::default());
        let last = f.ego_agent_past[EGO_PAST_STEPS - 1];
        assert_eq!(&last[..3], &[0.0, 0.0, 0.0]);
        let first = f.ego_agent_past[0];
        assert!((first[ego::X] + 10.0).abs() < 1e-4 && first[ego::Y].abs() < 1e-4, "{first:?}");
        assert_eq!(&first[ego::VX..], &[5.0, 0.0, 0.5, 0.1]);
        assert_eq!(f.tick, 3);
        assert_eq!(f.ego_speed, 5.0);
        f.validate().unwrap();
    }

    #[test]
    fn neighbours_selection_backfill_and_channels() {
        let (map, route) = t_junction();
        let ego = ego_history(22, -20.0, 0.0, 5.0);
        let mut objects: Vec<Vec<TrackedObject>> = vec![vec![]; 22];
        for (t, frame) in objects.iter_mut().enumerate() {
            // 25 parked vehicles ahead at 2 m spacing, present throughout.
            for k in 0..25 {
                frame.push(agent(100 + k, AgentKind::Vehicle, Pose::new(-15.0 + 2.0 * k as f64, 5.0, 0.0), [0.0; 2]));
            }
            // A pedestrian appearing at frame 10, walking north at 1 m/s.
            if t >= 10 {
                frame.push(agent(7, AgentKind::Pedestrian, Pose::new(-18.0, -3.0 + 0.1 * t as f64, 1.0), [0.0, 1.0]));
            }
            // A cyclist turning left at 0.3 rad/s.
            frame.push(agent(8, AgentKind::Bicycle, Pose::new(-21.0, 2.0, 0.03 * t as f64), [2.0, 0.0]));
            // A barrier: never a neighbour.
            frame.push(agent(9, AgentKind::Barrier, Pose::new(-20.0, 0.5, 0.0), [0.0; 2]));
            // A vehicle 10 m behind, visible only in the past: not present now, never kept.
            if t < 21 {
                frame.push(agent(10, AgentKind::Vehicle, Pose::new(-19.5, 0.0, 0.0), [0.0; 2]));
            }
        }
        let lights = [];
        let inp = input(&map, &route, &ego, &objects, &lights);

        let f = build_scene_frame(&inp, &ObservationConfig::training());
        assert_eq!(f.neighbor_count, 20);
        let rows: Vec<_> = f.neighbor_agents_past.iter().map(|a| a[EGO_PAST_STEPS - 1]).collect();
        // Nearest first.
        let d: Vec<f32> = rows.iter().map(|r| r[neighbor::X].hypot(r[neighbor::Y])).collect();
        assert!(d.windows(2).all(|w| w[0] <= w[1]), "{d:?}");
        // The pedestrian is ~3.6 m away; its missing early frames repeat its first seen state.
        let ped = f.neighbor_agents_past.iter().position(|a| a[20][neighbor::IS_PEDESTRIAN] == 1.0).unwrap();
        let p = &f.neighbor_agents_past[ped];
        // Training outputs log frames 1..=21, so log frame 10 is output frame 9.
        let first_seen = 9;
        assert!(p[..first_seen].iter().all(|row| *row == p[first_seen]));
        assert_ne!(p[first_seen], p[first_seen + 1]);
        assert!((p[20][neighbor::X] - 2.0).abs() < 1e-5 && (p[20][neighbor::Y] + 0.9).abs() < 1e-5);
        // Velocity (0, 1) global is (0, 1) in an east-facing ego frame.
        assert_eq!(&p[20][neighbor::VX..=neighbor::VY], &[0.0, 1.0]);
        assert_eq!(&p[20][neighbor::LENGTH..=neighbor::WIDTH], &[4.5, 1.9]);
        // Cyclist: 0.3 rad/s inside; training edges are plain differences (0.03).
        let cyc = f.neighbor_agents_past.iter().position(|a| a[20][neighbor::IS_BICYCLE] == 1.0).unwrap();
        let c = &f.neighbor_agents_past[cyc];
        assert!((c[10][neighbor::YAW_RATE] - 0.3).abs() < 1e-4);
        assert!((c[0][neighbor::YAW_RATE] - 0.03).abs() < 1e-5 && (c[20][neighbor::YAW_RATE] - 0.03).abs() < 1e-5);
        // No barrier, no vanished vehicle.
        assert!(f.neighbor_agents_past.iter().all(|a| a[20][neighbor::X] != 0.0 || a[20][neighbor::Y] != 0.5));
        f.validate().unwrap();

        // Simulation: the cyclist (1 m behind) is kept, and its first frame's yaw rate is a
        // central difference thanks to the lead frame.
        let f = build_scene_frame(&inp, &ObservationConfig::simulation());
        let cyc = f.neighbor_agents_past.iter().position(|a| a[20][neighbor::IS_BICYCLE] == 1.0).unwrap();
        assert!((f.neighbor_agents_past[cyc][0][neighbor::YAW_RATE] - 0.3).abs() < 1e-4);
    }

    #[test]
    fn behind_filter_drops_without_replacement() {
        let (map, route) = t_junction();
        let ego = ego_history(22, -20.0, 0.0, 5.0);
        let mut now = vec![agent(1, AgentKind::Vehicle, Pose::new(-28.0, 0.0, 0.0), [0.0; 2])];
        for k in 0..20 {
            now.push(agent(10 + k, AgentKind::Vehicle, Pose::new(-15.0 + 2.0 * k as f64, 8.0, 0.0), [0.0; 2]));
        }
        let objects = vec![now; 22];
        let inp = input(&map, &route, &ego, &objects, &[]);
        // 21 agents; the one 8 m behind is among the 20 nearest.
        let training = build_scene_frame(&inp, &ObservationConfig::training());
        assert_eq!(training.neighbor_count, 20);
        assert!(training.neighbor_agents_past.iter().any(|a| (a[20][neighbor::X] + 8.0).abs() < 1e-5));
        let sim = build_scene_frame(&inp, &ObservationConfig::simulation());
        assert_eq!(sim.neighbor_count, 19);
        assert!(sim.neighbor_agents_past.iter().all(|a| a[20][neighbor::X] >= -6.0));
        sim.validate().unwrap();
    }

    #[test]
    fn static_object_rows_follow_the_agents_nearest_first_and_skip_those_behind() {
        let (map, route) = t_junction();
        let ego = ego_history(22, -20.0, 0.0, 5.0);
        let mut now = Vec::new();
        // 19 vehicles ahead, 8 cones in the ego's lane from 10 m ahead, one cone 10 m behind.
        for k in 0..19 {
            now.push(agent(10 + k, AgentKind::Vehicle, Pose::new(-15.0 + 2.0 * k as f64, 8.0, 0.0), [0.0; 2]));
        }
        for k in 0..8 {
            let mut cone =
                agent(100 + k, AgentKind::TrafficCone, Pose::new(-10.0 + 3.0 * k as f64, 0.5, 0.0), [0.0; 2]);
            (cone.length, cone.width) = (0.5, 0.5);
            now.push(cone);
        }
        now.push(agent(200, AgentKind::Barrier, Pose::new(-30.0, 0.0, 0.0), [0.0; 2]));
        let objects = vec![now; 22];
        let inp = input(&map, &route, &ego, &objects, &[]);

        // The reference observation: agents only, not flagged.
        let plain = build_scene_frame(&inp, &ObservationConfig::training());
        assert_eq!(plain.neighbor_count, 19);
        assert_eq!(plain.flags & scene_flags::STATIC_OBJECT_ROWS, 0);
        assert!(plain.neighbor_agents_past.iter().all(|a| !neighbor::is_static_row(&a[20])));

        // Five static rows: the five nearest cones ahead, after the 15 nearest vehicles.
        let f = build_scene_frame(&inp, &ObservationConfig::training().with_static_object_rows(5));
        assert_eq!(f.neighbor_count, 20);
        assert_ne!(f.flags & scene_flags::STATIC_OBJECT_ROWS, 0);
        let now_rows: Vec<_> = f.neighbor_agents_past.iter().map(|a| a[20]).collect();
        assert!(now_rows[..15].iter().all(|r| r[neighbor::IS_VEHICLE] == 1.0));
        for (k, r) in now_rows[15..].iter().enumerate() {
            assert!(neighbor::is_static_row(r), "row {}", 15 + k);
            assert!((r[neighbor::X] - (10.0 + 3.0 * k as f32)).abs() < 1e-5 && (r[neighbor::Y] - 0.5).abs() < 1e-5);
            assert_eq!(&r[neighbor::VX..=neighbor::YAW_RATE], &[0.0, 0.0, 0.0]);
            assert_eq!(&r[neighbor::LENGTH..=neighbor::WIDTH], &[0.5, 0.5]);
        }
        // The barrier 10 m behind is never chosen, in training as in simulation.
        assert!(now_rows.iter().all(|r| r[neighbor::X] > -6.0 || r[neighbor::IS_VEHICLE] == 1.0));
        f.validate().unwrap();
        let sim = build_scene_frame(&inp, &ObservationConfig::simulation().with_static_object_rows(5));
        assert_eq!(sim.neighbor_count, 20);
        sim.validate().unwrap();
    }

    #[test]
    fn lead_frame_gives_a_central_first_yaw_rate() {
        let (map, route) = t_junction();
        let ego = ego_history(22, -20.0, 0.0, 5.0);
        let objects: Vec<Vec<TrackedObject>> = (0..22)
            .map(|t| vec![agent(1, AgentKind::Vehicle, Pose::new(-10.0, 3.0, 0.02 * t as f64), [1.0, 0.0])])
            .collect();
        let inp = input(&map, &route, &ego, &objects, &[]);
        let sim = build_scene_frame(&inp, &ObservationConfig::simulation());
        assert!((sim.neighbor_agents_past[0][0][neighbor::YAW_RATE] - 0.2).abs() < 1e-4);
        assert!((sim.neighbor_agents_past[0][20][neighbor::YAW_RATE] - 0.02).abs() < 1e-5);
        let train = build_scene_frame(&inp, &ObservationConfig::training());
        assert!((train.neighbor_agents_past[0][0][neighbor::YAW_RATE] - 0.02).abs() < 1e-5);
    }

    #[test]
    fn map_layers_selection_resampling_and_lights() {
        let (map, route) = t_junction();
        let ego = ego_history(22, -20.0, 0.0, 5.0);
        let objects = vec![vec![]; 22];
        let lights = [(1, SignalState::Green), (2, SignalState::Red), (3, SignalState::Yellow)];
        let f = build_scene_frame(&input(&map, &route, &ego, &objects, &lights), &ObservationConfig::default());
        // All six lanes touch the 60 m circle around (−20, 0); lane 4 ends 20 m north of it.
        assert_eq!(f.lane_count, 6);
        // Nearest first: lane 0 (on it), then lane 5 (3.5 m), then the connectors (20 m).
        let row_of = |x: f32, y: f32| {
            f.map_lanes[..6].iter().position(|l| (l[0][lane::X] - x).abs() < 1e-3 && (l[0][lane::Y] - y).abs() < 1e-3)
        };
        assert_eq!(row_of(-80.0, 0.0), Some(0));
        assert_eq!(row_of(-80.0, 3.5), Some(1));
        let lane0 = &f.map_lanes[0];
        // 101 points resampled to 50 by index: point j at x = −80 + 100 j / 49.
        assert!(
            (lane0[49][lane::X] - 20.0).abs() < 1e-4 && (lane0[10][lane::X] - (-80.0 + 1000.0 / 49.0)).abs() < 1e-3
        );
        assert!(lane0.iter().all(|p| p[lane::HEADING] == 0.0 && p[lane::LIGHT_UNKNOWN] == 1.0));
        let straight = row_of(20.0, 0.0).unwrap();
        assert!(f.map_lanes[straight].iter().all(|p| p[lane::LIGHT_GREEN] == 1.0));
        let left = row_of(20.0, 0.0).map(|_| {
            f.map_lanes[..6]
                .iter()
                .position(|l| (l[49][lane::X] - 30.0).abs() < 1e-3 && (l[49][lane::Y] - 10.0).abs() < 1e-3)
        });
        let left = left.flatten().expect("left connector");
        assert!(f.map_lanes[left].iter().all(|p| p[lane::LIGHT_RED] == 1.0));
        // The left turn's last heading repeats the one before it (≈ +90°).
        let h = f.map_lanes[left][49][lane::HEADING];
        assert_eq!(h, f.map_lanes[left][48][lane::HEADING]);
        assert!((h - std::f32::consts::FRAC_PI_2).abs() < 0.1, "{h}");
        // Yellow is encoded as unknown, like the reference.
        let after = row_of(40.0, 0.0).unwrap();
        assert_eq!(f.map_lanes[after][0][lane::LIGHT_ONE_HOT], [0.0, 0.0, 0.0, 1.0]);

        // The crosswalk: a closed ring resampled to 30 points.
        assert_eq!(f.crosswalk_count, 1);
        let cw = &f.map_crosswalks[0];
        assert_eq!(cw[0][..2], cw[29][..2]);
        assert!((cw[0][polyline::X] - 48.0).abs() < 1e-4 && (cw[0][polyline::Y] + 4.0).abs() < 1e-4);

        // Route lanes: roadblocks 0 (lanes 0 and 5), 2 (the left connector) and 4 (north lane).
        assert_eq!(f.route_lane_count, 4);
        f.validate().unwrap();
    }

    #[test]
    fn route_lanes_keep_only_the_first_contiguous_run() {
        let (map, _) = t_junction();
        let ego = ego_history(22, -20.0, 0.0, 5.0);
        let objects = vec![vec![]; 22];
        // Pretend the route leaves the radius (roadblock 4 is far with a 25 m radius) and comes
        // back (roadblock 3): the run stops at the first gap.
        let route = vec![0, 2, 4, 3];
        let cfg = ObservationConfig { map_radius_m: 25.0, ..ObservationConfig::default() };
        let f = build_scene_frame(&input(&map, &route, &ego, &objects, &[]), &cfg);
        // Roadblock 0 (2 lanes) and 2 (1 lane) are in radius; 4 is not; 3 (in radius) is cut.
        assert_eq!(f.route_lane_count, 3);
        assert!(f.route_lanes[..3].iter().all(|l| l[0][polyline::X] < 30.0));
    }

    #[test]
    fn reference_path_follows_the_route_and_reads_turn_left() {
        let (map, route) = t_junction();
        // Ego 20 m before the junction, closer to the left lane (y = 2): the route continues
        // only from lane 0, so the path starts there.
        let ego = ego_history(22, -20.0, 2.0, 5.0);
        let objects = vec![vec![]; 22];
        let f = build_scene_frame(&input(&map, &route, &ego, &objects, &[]), &ObservationConfig::default());
        assert!(f.has_reference_path());
        let path = f.reference_path();
        // 20 m + a quarter circle (15.7 m) + 100 m north: the full 120 points.
        assert_eq!(path.len(), REFERENCE_PATH_POINTS);
        assert!((path[0].x).abs() < 1e-5 && (path[0].y + 2.0).abs() < 1e-5);
        assert!((path[10].x - 10.0).abs() < 1e-4 && path[10].heading.abs() < 1e-4);
        // On the arc: curvature ≈ 1/10, heading rising; then north with heading ≈ π/2.
        assert!((path[28].curvature - 0.1).abs() < 0.02, "{:?}", path[28]);
        let last = path[119];
        assert!((last.x - 30.0).abs() < 0.5 && (last.heading - std::f32::consts::FRAC_PI_2).abs() < 1e-3, "{last:?}");
        // Lane limit 13 m/s, the connector takes the max of its neighbours (13), north 11.
        assert_eq!(path[0].speed_limit, 13.0);
        assert_eq!(path[25].speed_limit, 13.0);
        assert_eq!(last.speed_limit, 11.0);
        assert_eq!(f.speed_limit, 13.0);
        assert_eq!(f.flags & scene_flags::SPEED_LIMIT_DEFAULTED, 0);
        // The arc's chords turn 0.098 rad each; the sixth (0.54 rad) starts 4.9 m into the arc,
        // so the path reads 20 + 4.9 m straight, then left until the 30 m cut.
        let text = f.instruction_text().unwrap();
        assert!(text.starts_with("go straight in 24.9 meters. turn left in "), "{text}");
        assert!(!text.contains("right"), "{text}");
        f.validate().unwrap();
    }

    #[test]
    fn no_lane_near_means_no_path_and_a_stop_instruction() {
        let (map, route) = t_junction();
        let ego = ego_history(22, -20.0, -30.0, 0.0);
        let objects = vec![vec![]; 22];
        let f = build_scene_frame(&input(&map, &route, &ego, &objects, &[]), &ObservationConfig::default());
        assert!(!f.has_reference_path());
        assert_eq!(f.reference_path_len, 0);
        assert_eq!(f.instruction_text().unwrap(), "stop. ");
        f.validate().unwrap();
    }

    #[test]
    fn missing_speed_limits_are_defaulted_and_flagged() {
        let (mut map, route) = t_junction();
        map.lanes[0].speed_limit = None;
        let ego = ego_history(22, -20.0, 0.0, 5.0);
        let objects = vec![vec![]; 22];
        let f = build_scene_frame(&input(&map, &route, &ego, &objects, &[]), &ObservationConfig::default());
        assert_eq!(f.speed_limit, 15.0);
        assert_ne!(f.flags & scene_flags::SPEED_LIMIT_DEFAULTED, 0);
    }

    #[test]
    fn short_history_is_front_padded() {
        let (map, route) = t_junction();
        let ego = ego_history(3, -20.0, 0.0, 5.0);
        let objects = vec![vec![agent(1, AgentKind::Vehicle, Pose::new(-10.0, 3.0, 0.0), [1.0, 0.0])]; 3];
        let f = build_scene_frame(&input(&map, &route, &ego, &objects, &[]), &ObservationConfig::default());
        // The oldest state fills the missing frames.
        assert_eq!(f.ego_agent_past[0], f.ego_agent_past[18]);
        assert!((f.ego_agent_past[18][ego::X] + 1.0).abs() < 1e-5);
        assert_eq!(f.neighbor_count, 1);
        f.validate().unwrap();
    }

    /// Release-build timing of one observation per step in the grid town (not run by default:
    /// `cargo test --release -p asyncdriver-sim observation_timing -- --ignored --nocapture`).
    #[test]
    #[ignore = "timing run; use --release --ignored --nocapture"]
    fn observation_timing() {
        let (map, route) = grid_town(6);
        let lane_ids: Vec<usize> = (0..map.lanes.len()).collect();
        // 120 vehicles and 20 pedestrians on lanes, with 22 frames of history.
        let objects: Vec<Vec<TrackedObject>> = (0..22)
            .map(|t| {
                (0..140u32)
                    .map(|k| {
                        let l = &map.lanes[lane_ids[(k as usize * 37) % lane_ids.len()]];
                        let s = (k as f64 * 7.0) % l.centerline.length().max(1.0);
                        let pose = l.centerline.pose_at((s + 0.8 * t as f64).min(l.centerline.length()));
                        let kind = if k % 7 == 0 { AgentKind::Pedestrian } else { AgentKind::Vehicle };
                        agent(k, kind, pose, [8.0 * pose.heading.cos(), 8.0 * pose.heading.sin()])
                    })
                    .collect()
            })
            .collect();
        let lights: Vec<(LaneId, SignalState)> = map
            .lanes
            .iter()
            .filter(|l| l.is_connector())
            .map(|l| (l.id, if l.id % 2 == 0 { SignalState::Green } else { SignalState::Red }))
            .collect();
        let start = map.lanes[map.roadblocks[route[2]].lanes[0]].centerline.points()[5];
        let builder = ObservationBuilder::new(&map, &route, ObservationConfig::simulation());
        let mut frame = SceneFrame::boxed_zeroed();
        let mut times = Vec::new();
        let mut medians = Vec::new();
        let mut fresh_times = Vec::new();
        for step in 0..400 {
            let x = start[0] + 0.5 * step as f64;
            let ego = ego_history(22, x, start[1], 10.0);
            let inp = input(&map, &route, &ego, &objects, &lights);
            // Five runs per step: every run counts for the raw percentiles; the per-step median
            // filters out the scheduling stalls of a shared 2-core machine.
            let mut runs = [0.0; 5];
            for r in &mut runs {
                let t0 = std::time::Instant::now();
                builder.fill(&inp, &mut frame);
                *r = t0.elapsed().as_secs_f64() * 1e3;
            }
            times.extend_from_slice(&runs);
            runs.sort_by(f64::total_cmp);
            medians.push(runs[2]);
            if step % 10 == 0 {
                let t0 = std::time::Instant::now();
                let f = build_scene_frame(&inp, &ObservationConfig::simulation());
                fresh_times.push(t0.elapsed().as_secs_f64() * 1e3);
                assert_eq!(f, *frame);
            }
            frame.validate().unwrap();
        }
        let pct = |v: &mut Vec<f64>, q: f64| {
            v.sort_by(f64::total_cmp);
            v[((v.len() - 1) as f64 * q).round() as usize]
        };
        println!(
            "grid town: {} lanes, {} crosswalks, 140 agents; last frame: {} neighbours, {} lanes, {} crosswalks, {} route lanes, path {} pts",
            map.lanes.len(),
            map.crosswalks.len(),
            frame.neighbor_count,
            frame.lane_count,
            frame.crosswalk_count,
            frame.route_lane_count,
            frame.reference_path_len
        );
        println!("instruction: {:?}", frame.instruction_text().unwrap());
        println!(
            "ObservationBuilder::fill   p50 {:.3} ms  p99 {:.3} ms  max {:.3} ms  (n = {})",
            pct(&mut times, 0.5),
            pct(&mut times, 0.99),
            pct(&mut times, 1.0),
            times.len()
        );
        println!(
            "  per-step median of 5     p50 {:.3} ms  p99 {:.3} ms  max {:.3} ms  (n = {})",
            pct(&mut medians, 0.5),
            pct(&mut medians, 0.99),
            pct(&mut medians, 1.0),
            medians.len()
        );
        println!(
            "build_scene_frame (fresh)  p50 {:.3} ms  p99 {:.3} ms  (n = {})",
            pct(&mut fresh_times, 0.5),
            pct(&mut fresh_times, 0.99),
            fresh_times.len()
        );
        println!("SceneFrame: {} bytes", std::mem::size_of::<SceneFrame>());
    }
}
