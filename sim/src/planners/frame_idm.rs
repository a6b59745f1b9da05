//! A planner that sees only a [`SceneFrame`]: IDM speed control along the frame's route
//! reference path.
//!
//! [`FrameIdmPlanner::plan`] is a pure function of the frame (no state between calls), so the
//! same frame gives bitwise the same [`PlannedTrajectory`] in any process. That is what lets the
//! bridge test compare an in-process run ([`FrameIdmAdapter`]) with a run through the process
//! bridge and expect identical results.
//!
//! The plan, in the ego frame of the scene (rear axle, x forward, y left):
//! - the rear axle follows the reference path from its projection of the origin;
//! - the leader is the nearest of (a) neighbour agents whose current box overlaps the ego's
//!   corridor along the path, predicted at constant speed along the path, (b) the start of a red
//!   lane that lies on the path ahead of the ego's front bumper, (c) the end of the path;
//! - the desired speed is the speed limit of the path point under the ego;
//! - the IDM law ([`crate::agents::IdmPolicy`]) is rolled out over 80 steps of 0.1 s.
//!
//! Without a reference path the plan brakes straight ahead.

use crate::agents::{IdmLeader, IdmParams, IdmPolicy};
use crate::bridge::convert::plan_to_trajectory;
use crate::geometry::{unwrap_angles, wrap_angle};
use crate::observation::{ObservationBuilder, ObservationConfig};
use crate::planner::{Planner, PlannerError, PlannerInput};
use crate::state::VehicleParameters;
use crate::trajectory::Trajectory;
use asyncdriver_protocol::dims::{NEIGHBOR_PAST_STEPS, PLAN_POSES, STEP_S, lane, neighbor};
use asyncdriver_protocol::{PlannedPose, PlannedTrajectory, SceneFrame};

/// Settings of [`FrameIdmPlanner`].
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct FrameIdmParams {
    /// IDM law; `target_velocity` is used only where the frame gives no speed limit.
    pub idm: IdmParams,
    /// The ego's dimensions (the frame does not carry them).
    pub vehicle: VehicleParameters,
    /// Extra lateral clearance added to the corridor on each side (m).
    pub corridor_margin_m: f64,
    /// A red lane is on the path when every one of its points that projects inside the path
    /// lies this close to it (m).
    pub red_lane_on_path_m: f64,
    /// Deceleration of the plan when the frame has no reference path (m/s²).
    pub no_path_deceleration: f64,
}

impl Default for FrameIdmParams {
    fn default() -> Self {
        Self {
            idm: IdmParams { decel_max: 3.0, ..IdmParams::default() },
            vehicle: VehicleParameters::PACIFICA,
            corridor_margin_m: 0.2,
            red_lane_on_path_m: 0.5,
            no_path_deceleration: 3.0,
        }
    }
}

/// The frame's reference path in f64 with cumulative arc length and unwrapped headings.
struct FramePath {
    points: Vec<[f64; 2]>,
    /// Unwrapped tangent headings (rad).
    headings: Vec<f64>,
    /// Cumulative arc length (m), `s[0] = 0`.
    s: Vec<f64>,
    /// Speed limit per point (m/s).
    limits: Vec<f64>,
}

/// A point projected on a [`FramePath`].
#[derive(Debug, Clone, Copy)]
struct PathProjection {
    s: f64,
    distance: f64,
    heading: f64,
}

impl FramePath {
    fn from_frame(frame: &SceneFrame) -> Option<FramePath> {
        let pts = frame.reference_path();
        if pts.len() < 2 {
            return None;
        }
        let points: Vec<[f64; 2]> = pts.iter().map(|p| [p.x as f64, p.y as f64]).collect();
        let headings = unwrap_angles(&pts.iter().map(|p| p.heading as f64).collect::<Vec<_>>());
        let s = asyncdriver_geometry::arc_lengths(&points);
        let limits = pts.iter().map(|p| p.speed_limit as f64).collect();
        Some(FramePath { points, headings, s, limits })
    }

    fn length(&self) -> f64 {
        self.s.last().copied().unwrap_or(0.0)
    }

    /// Segment index and weight of arc length `s` (clamped to the path).
    fn locate(&self, s: f64) -> (usize, f64) {
        let s = s.clamp(0.0, self.length());
        let i = self.s.partition_point(|&v| v <= s).saturating_sub(1).min(self.points.len() - 2);
        let span = self.s[i + 1] - self.s[i];
        let w = if span > 0.0 { ((s - self.s[i]) / span).clamp(0.0, 1.0) } else { 0.0 };
        (i, w)
    }

    /// Position and (interpolated, unwrapped) heading at arc length `s`.
    fn pose_at(&self, s: f64) -> [f64; 3] {
        let (i, w) = self.locate(s);
        let (a, b) = (self.points[i], self.points[i + 1]);
        let h = self.headings[i] + w * (self.headings[i + 1] - self.headings[i]);
        [a[0] + w * (b[0] - a[0]), a[1] + w * (b[1] - a[1]), h]
    }

    /// Speed limit of the point at or before arc length `s`.
    fn limit_at(&self, s: f64) -> f64 {
        let (i, w) = self.locate(s);
        if w >= 1.0 { self.limits[i + 1] } else { self.limits[i] }
    }

    /// Closest point of the path to `p`.
    fn project(&self, p: [f64; 2]) -> PathProjection {
        match asyncdriver_geometry::nearest_point(&self.points, p) {
            Some(hit) => PathProjection {
                s: hit.station(&self.s),
                distance: hit.distance,
                heading: hit.interpolate(&self.headings),
            },
            // Every point the same: the path is its first point.
            None => PathProjection {
                s: 0.0,
                distance: (p[0] - self.points[0][0]).hypot(p[1] - self.points[0][1]),
                heading: self.headings[0],
            },
        }
    }
}

/// An obstacle ahead in path coordinates.
#[derive(Debug, Clone, Copy)]
struct PathObstacle {
    /// Arc length of the obstacle's rear face at t = 0 (m).
    s_rear: f64,
    /// Speed along the path (m/s, ≥ 0).
    speed: f64,
}

/// IDM along a [`SceneFrame`]'s reference path; see the module docs.
#[derive(Debug, Clone, Default)]
pub struct FrameIdmPlanner {
    /// IDM law, ego dimensions and corridor settings.
    pub params: FrameIdmParams,
}

impl FrameIdmPlanner {
    /// A planner with the given settings.
    pub fn new(params: FrameIdmParams) -> Self {
        Self { params }
    }

    /// Agents in the corridor and red lanes on the path, ahead of the ego's front bumper.
    fn obstacles(&self, frame: &SceneFrame, path: &FramePath, ego_front_s: f64) -> Vec<PathObstacle> {
        let half_width = self.params.vehicle.width / 2.0 + self.params.corridor_margin_m;
        let mut out = Vec::new();
        let now = NEIGHBOR_PAST_STEPS - 1;
        for agent in frame.neighbor_agents_past.iter().take(frame.neighbor_count as usize) {
            let row = &agent[now];
            let (x, y) = (row[neighbor::X] as f64, row[neighbor::Y] as f64);
            let proj = path.project([x, y]);
            // Beyond the end of the path the projection distance is to the end point; such
            // agents are off the route.
            if proj.s >= path.length() && proj.distance > half_width {
                continue;
            }
            let rel = wrap_angle(row[neighbor::HEADING] as f64 - proj.heading);
            let (sr, cr) = rel.sin_cos();
            let (l2, w2) = (row[neighbor::LENGTH] as f64 / 2.0, row[neighbor::WIDTH] as f64 / 2.0);
            let lateral_extent = sr.abs() * l2 + cr.abs() * w2;
            let longitudinal_extent = cr.abs() * l2 + sr.abs() * w2;
            if proj.distance > half_width + lateral_extent {
                continue;
            }
            let s_rear = proj.s - longitudinal_extent;
            if proj.s + longitudinal_extent < ego_front_s {
                continue; // behind the front bumper: not a leader
            }
            let (sh, ch) = proj.heading.sin_cos();
            let along = row[neighbor::VX] as f64 * ch + row[neighbor::VY] as f64 * sh;
            out.push(PathObstacle { s_rear, speed: along.max(0.0) });
        }
        for (i, el) in frame.map_lanes.iter().enumerate().take(frame.lane_count as usize) {
            if el[0][lane::LIGHT_RED] != 1.0 {
                continue;
            }
            let projections: Vec<PathProjection> =
                el.iter().map(|p| path.project([p[lane::X] as f64, p[lane::Y] as f64])).collect();
            let inside: Vec<&PathProjection> = projections.iter().filter(|p| p.s < path.length()).collect();
            let on_path = !inside.is_empty() && inside.iter().all(|p| p.distance <= self.params.red_lane_on_path_m);
            let start = projections[0];
            if on_path && start.distance <= self.params.red_lane_on_path_m && start.s >= ego_front_s {
                tracing::trace!(lane_row = i, s = start.s, "red lane on the path");
                out.push(PathObstacle { s_rear: start.s, speed: 0.0 });
            }
        }
        out
    }

    /// Plans 80 poses at 0.1 s in the ego frame of `frame`. `scene_seq`/`scene_tick` are set
    /// from the frame; `seq`, timestamps and timings are the publisher's to fill.
    pub fn plan(&self, frame: &SceneFrame) -> PlannedTrajectory {
        let _span = tracing::trace_span!("frame_idm_plan", tick = frame.tick).entered();
        let mut out = PlannedTrajectory::zeroed();
        out.scene_seq = frame.seq;
        out.scene_tick = frame.tick;
        let v0 = (frame.ego_speed as f64).max(0.0);
        let Some(path) = FramePath::from_frame(frame) else {
            self.brake_straight(v0, &mut out.poses);
            return out;
        };
        let front = self.params.vehicle.front_length;
        let mut s = path.project([0.0, 0.0]).s;
        let obstacles = self.obstacles(frame, &path, s + front);
        let default_limit =
            if frame.speed_limit > 0.0 { frame.speed_limit as f64 } else { self.params.idm.target_velocity };
        let mut v = v0;
        for (k, pose) in out.poses.iter_mut().enumerate() {
            let t = k as f64 * STEP_S;
            let front_s = s + front;
            // Nearest obstacle ahead at this time (constant speed along the path), else the end
            // of the path.
            let leader = obstacles
                .iter()
                .map(|o| (o.s_rear + o.speed * t - front_s, o.speed))
                .filter(|(gap, _)| *gap > -front)
                .min_by(|a, b| a.0.total_cmp(&b.0))
                .map_or(IdmLeader { progress: path.length() - s, velocity: 0.0, length_rear: 0.0 }, |(gap, speed)| {
                    IdmLeader { progress: gap.max(0.0), velocity: speed, length_rear: 0.0 }
                });
            let limit = path.limit_at(s);
            let target = if limit > 0.0 { limit } else { default_limit };
            let policy = IdmPolicy::new(IdmParams { target_velocity: target, ..self.params.idm });
            let (ds, nv) = policy.step(v, &leader, STEP_S);
            let accel = (nv - v) / STEP_S;
            s += ds;
            v = nv;
            let [x, y, h] = path.pose_at(s);
            *pose = PlannedPose {
                x: x as f32,
                y: y as f32,
                heading: h as f32,
                speed: v as f32,
                acceleration: accel as f32,
            };
        }
        out
    }

    fn brake_straight(&self, v0: f64, poses: &mut [PlannedPose; PLAN_POSES]) {
        let b = self.params.no_path_deceleration;
        let stop_t = if b > 0.0 { v0 / b } else { f64::INFINITY };
        for (k, pose) in poses.iter_mut().enumerate() {
            let t = ((k + 1) as f64 * STEP_S).min(stop_t);
            let moving = ((k + 1) as f64 * STEP_S) < stop_t;
            *pose = PlannedPose {
                x: (v0 * t - 0.5 * b * t * t) as f32,
                y: 0.0,
                heading: 0.0,
                speed: if moving { (v0 - b * t) as f32 } else { 0.0 },
                acceleration: if moving { -b as f32 } else { 0.0 },
            };
        }
    }
}

/// The simplest possible answer: constant speed straight ahead (the bench's trivial planner).
pub fn constant_velocity_plan(frame: &SceneFrame) -> PlannedTrajectory {
    let mut out = PlannedTrajectory::zeroed();
    out.scene_seq = frame.seq;
    out.scene_tick = frame.tick;
    let v = frame.ego_speed;
    for (k, pose) in out.poses.iter_mut().enumerate() {
        let t = (k + 1) as f32 * STEP_S as f32;
        *pose = PlannedPose { x: v * t, y: 0.0, heading: 0.0, speed: v, acceleration: 0.0 };
    }
    out
}

/// [`FrameIdmPlanner`] in-process: builds the frame with the simulator's
/// [`ObservationBuilder`], plans, and converts back with the bridge's
/// [`plan_to_trajectory`] — the same steps the process bridge takes, minus the transport.
#[derive(Debug, Clone, Default)]
pub struct FrameIdmAdapter {
    /// The planner that plans from each frame.
    pub planner: FrameIdmPlanner,
    /// How the [`SceneFrame`] is built from the simulator's input each call.
    pub observation: ObservationConfig,
    frame: Option<Box<SceneFrame>>,
}

impl FrameIdmAdapter {
    /// An adapter that observes with `observation` and plans with `planner`.
    pub fn new(planner: FrameIdmPlanner, observation: ObservationConfig) -> Self {
        Self { planner, observation, frame: None }
    }
}

impl Planner for FrameIdmAdapter {
    fn name(&self) -> &str {
        "frame-idm"
    }

    fn compute_trajectory(&mut self, input: &PlannerInput) -> Result<Trajectory, PlannerError> {
        let frame = self.frame.get_or_insert_with(SceneFrame::boxed_zeroed);
        ObservationBuilder::new(input.map, input.route_roadblocks, self.observation.clone()).fill(input, frame);
        frame.validate().map_err(|e| PlannerError::Failed(format!("invalid scene frame: {e}")))?;
        let plan = self.planner.plan(frame);
        Ok(plan_to_trajectory(input.current_ego(), &plan))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use asyncdriver_protocol::{RoutePoint, scene_flags};

    /// A straight path along x at 1 m spacing with a 10 m/s limit, ego at 8 m/s.
    fn straight_frame() -> Box<SceneFrame> {
        let mut f = SceneFrame::boxed_zeroed();
        f.ego_speed = 8.0;
        f.speed_limit = 10.0;
        f.flags = scene_flags::HAS_REFERENCE_PATH;
        f.reference_path_len = 100;
        for (k, p) in f.reference_path.iter_mut().take(100).enumerate() {
            *p = RoutePoint { x: k as f32, y: 0.0, heading: 0.0, curvature: 0.0, speed_limit: 10.0 };
        }
        f
    }

    fn add_agent(f: &mut SceneFrame, x: f32, y: f32, vx: f32) {
        let i = f.neighbor_count as usize;
        for row in f.neighbor_agents_past[i].iter_mut() {
            row[neighbor::X] = x;
            row[neighbor::Y] = y;
            row[neighbor::VX] = vx;
            row[neighbor::LENGTH] = 4.5;
            row[neighbor::WIDTH] = 2.0;
            row[neighbor::IS_VEHICLE] = 1.0;
        }
        f.neighbor_count += 1;
    }

    #[test]
    fn free_road_accelerates_towards_the_limit_along_the_path() {
        let f = straight_frame();
        let plan = FrameIdmPlanner::default().plan(&f);
        plan.validate().unwrap();
        let last = plan.poses[PLAN_POSES - 1];
        assert!(last.speed > 8.0 && last.speed <= 10.0, "{last:?}");
        assert!(plan.poses.iter().all(|p| p.y == 0.0 && p.heading == 0.0));
        assert!(plan.poses.windows(2).all(|w| w[1].x >= w[0].x));
    }

    #[test]
    fn stopped_leader_in_lane_stops_the_ego_behind_it_and_adjacent_one_does_not() {
        let mut f = straight_frame();
        add_agent(&mut f, 30.0, 0.3, 0.0);
        let plan = FrameIdmPlanner::default().plan(&f);
        let last = plan.poses[PLAN_POSES - 1];
        let front = VehicleParameters::PACIFICA.front_length as f32;
        assert!(last.x + front < 30.0 - 2.25, "ran into the leader: {last:?}");
        assert!(last.speed < 1.0, "{last:?}");

        let mut f = straight_frame();
        add_agent(&mut f, 30.0, 3.7, 0.0); // next lane
        let free = FrameIdmPlanner::default().plan(&f);
        assert!(free.poses[PLAN_POSES - 1].speed > 8.0);
    }

    #[test]
    fn red_lane_on_the_path_is_a_stop_and_one_beside_it_is_not() {
        let mut f = straight_frame();
        f.lane_count = 2;
        for (row, y) in [(0usize, 0.0f32), (1, 3.5)] {
            for (p, pt) in f.map_lanes[row].iter_mut().enumerate() {
                pt[lane::X] = 40.0 + p as f32 * 0.3;
                pt[lane::Y] = y;
                pt[lane::LIGHT_RED] = if row == 0 { 1.0 } else { 0.0 };
                pt[lane::LIGHT_GREEN] = if row == 1 { 1.0 } else { 0.0 };
            }
        }
        let plan = FrameIdmPlanner::default().plan(&f);
        let last = plan.poses[PLAN_POSES - 1];
        assert!(last.x + (VehicleParameters::PACIFICA.front_length as f32) < 40.0, "{last:?}");
        // Only the red lane beside the path: drive on.
        for pt in f.map_lanes[0].iter_mut() {
            pt[lane::LIGHT_RED] = 0.0;
            pt[lane::LIGHT_GREEN] = 1.0;
        }
        for pt in f.map_lanes[1].iter_mut() {
            pt[lane::LIGHT_RED] = 1.0;
            pt[lane::LIGHT_GREEN] = 0.0;
        }
        assert!(FrameIdmPlanner::default().plan(&f).poses[PLAN_POSES - 1].speed > 8.0);
    }

    #[test]
    fn no_path_brakes_straight_and_plans_are_deterministic() {
        let mut f = SceneFrame::boxed_zeroed();
        f.ego_speed = 6.0;
        let p = FrameIdmPlanner::default();
        let plan = p.plan(&f);
        plan.validate().unwrap();
        assert_eq!(plan.poses[PLAN_POSES - 1].speed, 0.0);
        assert!((plan.poses[PLAN_POSES - 1].x - 6.0).abs() < 1e-4); // v²/2b = 36/6
        let g = straight_frame();
        assert_eq!(p.plan(&g), p.plan(&g));
        let c = constant_velocity_plan(&g);
        c.validate().unwrap();
        assert_eq!(c.poses[9].x, 8.0);
    }
}
