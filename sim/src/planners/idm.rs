//! The IDM planner (nuPlan `IDMPlanner`): a fixed lane path along the route plus IDM speed
//! control behind the nearest object or red light in the path corridor.
//!
//! At the first call the path is built from the ego's lane along the route
//! ([`super::route::route_lanes`]) and kept for the whole scenario; the target speed becomes
//! the first lane's speed limit (or `target_velocity`), or the ego's speed if that is higher.
//! Each call rolls the IDM forward `planned_trajectory_samples` steps of
//! `planned_trajectory_sample_interval`: at every step the corridor ahead of the (projected)
//! ego — the path from its progress over `target · horizon` metres, buffered by half the ego
//! width with square caps, joined with the ego footprint — is intersected with the boxes of the
//! objects within `occupancy_map_radius` and the areas of red connectors on the route; the
//! nearest hit to the ego footprint is the leader. The 0.5 s IDM states are then resampled at
//! 0.1 s by linear interpolation, which is exactly what the tracker would read off nuPlan's
//! interpolated 0.5 s trajectory.

use super::route::route_lanes;
use crate::agents::occupancy::{CapStyle, Shape};
use crate::agents::{IdmLeader, IdmParams, IdmPolicy};
use crate::geometry::{Polyline, wrap_angle};
use crate::map::LaneId;
use crate::planner::{Planner, PlannerError, PlannerInitialization, PlannerInput};
use crate::state::{EgoState, SignalState, TrackedObject, VehicleParameters};
use crate::trajectory::{NUM_POSES, STEP_S, Trajectory};

/// nuPlan's `idm_planner.yaml`.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct IdmPlannerParams {
    /// Desired speed (m/s) where the first route lane has no speed limit; the ego's speed at the
    /// first call is used instead when higher.
    pub target_velocity: f64,
    /// IDM jam distance s₀ (m).
    pub min_gap_to_lead_agent: f64,
    /// IDM desired time headway T (s).
    pub headway_time: f64,
    /// IDM maximum acceleration a (m/s²).
    pub accel_max: f64,
    /// IDM comfortable deceleration b, positive (m/s²); also the clip on braking.
    pub decel_max: f64,
    /// IDM steps rolled out per call; with `planned_trajectory_sample_interval` this sets the
    /// horizon (nuPlan: 16 × 0.5 s = 8 s).
    pub planned_trajectory_samples: usize,
    /// (s)
    pub planned_trajectory_sample_interval: f64,
    /// Objects whose centre is farther from the ego centre are ignored (m).
    pub occupancy_map_radius: f64,
}

impl Default for IdmPlannerParams {
    fn default() -> Self {
        Self {
            target_velocity: 10.0,
            min_gap_to_lead_agent: 1.0,
            headway_time: 1.5,
            accel_max: 1.0,
            decel_max: 3.0,
            planned_trajectory_samples: 16,
            planned_trajectory_sample_interval: 0.5,
            occupancy_map_radius: 40.0,
        }
    }
}

/// What the corridor search can hit.
#[derive(Debug, Clone, Copy)]
enum Obstacle<'a> {
    Object(&'a TrackedObject),
    RedLight,
}

/// nuPlan's `IDMPlanner`: IDM speed control along one route lane path fixed at the first call
/// (see the module docs). Fails if the route has no roadblocks or no route lane is near the ego.
#[derive(Debug, Clone)]
pub struct IdmPlanner {
    params: IdmPlannerParams,
    policy: IdmPolicy,
    route_roadblocks: Vec<usize>,
    /// Lanes of every route roadblock (red connectors among them are obstacles).
    candidate_lanes: Vec<LaneId>,
    /// Centre-of-box path, fixed at the first call.
    path: Option<Polyline>,
}

impl IdmPlanner {
    /// A planner with `params`; the route comes from [`Planner::initialize`].
    pub fn new(params: IdmPlannerParams) -> Self {
        let policy = IdmPolicy::new(IdmParams {
            target_velocity: params.target_velocity,
            min_gap_to_lead_agent: params.min_gap_to_lead_agent,
            headway_time: params.headway_time,
            accel_max: params.accel_max,
            decel_max: params.decel_max,
            ..IdmParams::default()
        });
        Self { params, policy, route_roadblocks: vec![], candidate_lanes: vec![], path: None }
    }

    fn horizon_s(&self) -> f64 {
        self.params.planned_trajectory_samples as f64 * self.params.planned_trajectory_sample_interval
    }

    /// The ego state at `progress` along the path (box centre on the path, zero steering).
    fn state_on_path(path: &Polyline, progress: f64, v: f64, time_s: f64, vehicle: &VehicleParameters) -> EgoState {
        let center = path.pose_at(progress.clamp(0.0, path.length()));
        EgoState { time_s, rear_axle: vehicle.rear_axle_from_center(&center), velocity: [v, 0.0], ..Default::default() }
    }
}

impl Default for IdmPlanner {
    fn default() -> Self {
        Self::new(IdmPlannerParams::default())
    }
}

impl Planner for IdmPlanner {
    fn name(&self) -> &str {
        "idm"
    }

    fn initialize(&mut self, init: &PlannerInitialization) -> Result<(), PlannerError> {
        if init.route_roadblocks.is_empty() {
            return Err(PlannerError::Failed("the route has no roadblocks".into()));
        }
        self.route_roadblocks = init.route_roadblocks.to_vec();
        self.candidate_lanes = init
            .route_roadblocks
            .iter()
            .filter(|&&rb| rb < init.map.roadblocks.len())
            .flat_map(|&rb| init.map.roadblock(rb).lanes.iter().copied())
            .collect();
        self.path = None;
        Ok(())
    }

    fn compute_trajectory(&mut self, input: &PlannerInput) -> Result<Trajectory, PlannerError> {
        let _span = tracing::trace_span!("idm_planner").entered();
        let vehicle = input.vehicle;
        let ego = *input.current_ego();
        let center = ego.center(&vehicle);
        if self.path.is_none() {
            let lanes = route_lanes(input.map, &self.route_roadblocks, &center)
                .ok_or_else(|| PlannerError::Failed("no route lane near the ego".into()))?;
            let points: Vec<[f64; 2]> =
                lanes.iter().flat_map(|&l| input.map.lane(l).centerline.points().iter().copied()).collect();
            let limit =
                lanes.first().and_then(|&l| input.map.lane(l).speed_limit).unwrap_or(self.params.target_velocity);
            self.policy.params.target_velocity = limit.max(ego.speed());
            self.path = Some(Polyline::new(points));
        }
        let Some(path) = self.path.as_ref() else {
            return Err(PlannerError::Failed("path not initialised".into()));
        };
        if path.len() < 2 {
            return Err(PlannerError::Failed("route path has fewer than two points".into()));
        }

        let objects: Vec<(Obstacle, Shape)> = input
            .current_objects()
            .iter()
            .filter(|o| o.state.center.distance_to(&center) < self.params.occupancy_map_radius)
            .map(|o| (Obstacle::Object(o), Shape::from_box(&o.footprint())))
            .chain(
                input
                    .traffic_lights
                    .iter()
                    .filter(|(l, s)| *s == SignalState::Red && self.candidate_lanes.contains(l))
                    .map(|&(l, _)| (Obstacle::RedLight, Shape::from_polygon(input.map.lane(l).polygon().clone()))),
            )
            .collect();

        let dt = self.params.planned_trajectory_sample_interval;
        let lookahead = self.policy.params.target_velocity.abs() * self.horizon_s();
        let mut progress = path.project(center.point()).s;
        let mut v = ego.velocity[0];
        let mut state = Self::state_on_path(path, progress, v, ego.time_s, &vehicle);
        // nuPlan measures the corridor and the gaps from the real ego footprint at the first
        // step and from the projected footprints afterwards.
        let mut footprint = Shape::from_box(&ego.footprint(&vehicle));
        let mut heading = center.heading;
        let mut states = vec![state];
        for k in 1..=self.params.planned_trajectory_samples {
            let len = path.length();
            let ahead = path.substring(progress.clamp(0.0, len), (progress + lookahead).clamp(0.0, len));
            let corridor = Shape::corridor(&ahead, vehicle.width / 2.0, CapStyle::Square).union(footprint.clone());
            let nearest = objects
                .iter()
                .filter(|(_, s)| corridor.intersects(s))
                .map(|(o, s)| (*o, footprint.distance(s)))
                .min_by(|a, b| a.1.total_cmp(&b.1));
            let leader = match nearest {
                Some((Obstacle::RedLight, d)) => IdmLeader { progress: d, velocity: 0.0, length_rear: 0.0 },
                Some((Obstacle::Object(o), d)) => {
                    let speed = if o.kind.is_agent() {
                        o.speed() * wrap_angle(o.state.center.heading - heading).cos()
                    } else {
                        0.0
                    };
                    IdmLeader { progress: d, velocity: speed, length_rear: 0.0 }
                }
                None => IdmLeader { progress: len - progress, velocity: 0.0, length_rear: vehicle.length / 2.0 },
            };
            let (ds, nv) = self.policy.step(v, &leader, dt);
            progress += ds;
            v = nv;
            state = Self::state_on_path(path, progress, v, ego.time_s + k as f64 * dt, &vehicle);
            footprint = Shape::from_box(&state.footprint(&vehicle));
            heading = state.center(&vehicle).heading;
            states.push(state);
        }
        let coarse = Trajectory::new(states);
        let n_fine = ((coarse.end_time() - ego.time_s) / STEP_S).round() as usize;
        let fine = (0..=n_fine.min(NUM_POSES)).map(|k| coarse.state_at(ego.time_s + k as f64 * STEP_S)).collect();
        Ok(Trajectory::new(fine))
    }
}
