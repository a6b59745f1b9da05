//! PDM-Closed (Dauner et al., "Parting with Misconceptions about Learning-based Vehicle Motion
//! Planning", CoRL 2023), re-derived from tuplan_garage's `pdm_planner` and fact sheet §7.
//!
//! Each planning call runs six steps, one per room (as `abstract_pdm_closed_planner.py`):
//! 1. [`observation`]: drivable-area map around the ego and constant-velocity forecasts of the
//!    objects within 50 m (red on-route connectors become obstacles);
//! 2. [`centerline`]: at iteration 0 the route is corrected and the centerline built (Dijkstra
//!    over on-route lanes); every call the IDM targets follow the current lane's speed limit;
//! 3. [`proposal`]: 3 lateral paths (centerline, ±1 m) × 5 IDM policies (0.2…1.0 of the limit),
//!    unrolled 4 s at 0.1 s with the leader searched in each path's corridor;
//! 4. [`simulation`]: each proposal tracked by the LQR and propagated by the kinematic bicycle;
//! 5. [`scoring`]: PDM's version of nuPlan's metrics; the best-scoring proposal wins;
//! 6. [`emergency_brake`] when the winner still collides within 2 s at low speed; otherwise the
//!    winner is unrolled to 8 s and returned.
//!
//! Where this differs from tuplan on purpose:
//! - the returned trajectory starts at the current ego state (our [`Trajectory`] contract);
//!   tuplan's first pose is the ego's projection onto the path;
//! - tuplan's generator reuses one leader array across the proposals of a path, so a free-road
//!   proposal can leak its `length_rear` into the next one's leader; each proposal here gets
//!   its own leader;
//! - forecasts are computed on demand instead of materialised as 41 STR-trees, and the driving
//!   corridor is tested by distance to the path (round joins) plus square end caps;
//! - IDM target speeds are floored at 1 mm/s so that a zero speed limit cannot divide by zero;
//! - the braking trajectory's states carry the speed its poses move at (tuplan's carry zero).

pub mod centerline;
pub mod config;
pub mod emergency_brake;
pub mod observation;
pub mod path;
pub mod proposal;
pub mod scoring;
pub mod shapes;
pub mod simulation;

pub use config::PdmConfig;
pub use scoring::{CandidateScore, PdmScorer, ScoringContext, ScoringError};

use crate::geometry::wrap_angle;
use crate::map::{Map, RoadblockId};
use crate::planner::{Planner, PlannerError, PlannerInitialization, PlannerInput};
use crate::state::{EgoState, VehicleParameters};
use crate::trajectory::Trajectory;
use centerline::Route;
use observation::{DrivableAreaMap, MapRings, Observation};
use path::PdmPath;
use proposal::ProposalGenerator;
use simulation::ProposalSimulator;

/// Why a PDM-Closed planning or scoring call failed; the planner reports it as
/// [`PlannerError::Failed`].
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum PdmError {
    /// No roadblock of the route exists on the map.
    #[error("the route has no roadblock the map knows")]
    EmptyRoute,
    /// The route has no interior lane to start the centerline from.
    #[error("no on-route lane to start the centerline from")]
    NoStartingLane,
    /// The lane plan's baselines make a path of fewer than two points (coincident vertices merged).
    #[error("the centerline has fewer than two points")]
    DegenerateCenterline,
    /// Scoring was asked for before a planning call built the centerline and observation.
    #[error("planner state is missing: run a planning call first")]
    NotPlanned,
    /// The scorer rejected the candidates.
    #[error(transparent)]
    Scoring(#[from] ScoringError),
}

impl From<PdmError> for PlannerError {
    fn from(e: PdmError) -> Self {
        PlannerError::Failed(e.to_string())
    }
}

/// What the last planning call decided (for inspection and tests).
#[derive(Debug, Clone, PartialEq, Default)]
pub struct PdmDecision {
    /// Scores of the proposals, in proposal order (lateral-major).
    pub scores: Vec<CandidateScore>,
    /// Index of the winning proposal.
    pub best: usize,
    /// Whether the emergency brake replaced the winner.
    pub emergency_brake: bool,
}

/// The PDM-Closed planner.
#[derive(Debug, Clone)]
pub struct PdmClosedPlanner {
    config: PdmConfig,
    iteration: usize,
    initialized: bool,
    route_input: Vec<RoadblockId>,
    vehicle: VehicleParameters,
    rings: MapRings,
    route: Route,
    drivable: DrivableAreaMap,
    observation: Observation,
    generator: ProposalGenerator,
    simulator: ProposalSimulator,
    scorer: PdmScorer,
    decision: PdmDecision,
    /// Operator speed target (m/s) below the lane's limit; `None` = the limit alone.
    speed_cap: Option<f64>,
}

impl Default for PdmClosedPlanner {
    fn default() -> Self {
        Self::new(PdmConfig::default())
    }
}

impl PdmClosedPlanner {
    /// A planner with `config`; maps and route are set up at [`Planner::initialize`] (or at the
    /// first call, or when the map changes).
    pub fn new(config: PdmConfig) -> Self {
        Self {
            generator: ProposalGenerator::new(config.proposal.clone(), config.sampling),
            scorer: PdmScorer::new(config.scorer.clone()),
            simulator: ProposalSimulator::default(),
            config,
            iteration: 0,
            initialized: false,
            route_input: Vec::new(),
            vehicle: VehicleParameters::PACIFICA,
            rings: MapRings::default(),
            route: Route::default(),
            drivable: DrivableAreaMap::default(),
            observation: Observation::default(),
            decision: PdmDecision::default(),
            speed_cap: None,
        }
    }

    /// Caps the IDM targets at `cap` (m/s) from the next call on (an operator's `set-speed`;
    /// the lane's limit still wins when lower).
    pub fn set_speed_cap(&mut self, cap: Option<f64>) {
        self.speed_cap = cap;
    }

    /// Replaces the route from the next call on (an operator's turn): the centerline is rebuilt
    /// from the ego's lane over `route`.
    pub fn reroute(&mut self, map: &Map, route: &[RoadblockId]) {
        self.route_input = route.to_vec();
        self.route = Route::new(map, route);
        self.generator.clear_paths();
    }

    /// Replaces the centerline from the next call on (an operator's lane change: a path that
    /// blends from the current lane into the one beside); kept until a reroute. `false` when the
    /// points make no path.
    pub fn set_centerline(&mut self, points: &[[f64; 2]]) -> bool {
        let path = PdmPath::from_points(points);
        if path.len() < 2 {
            return false;
        }
        self.generator.set_paths(path);
        true
    }

    /// Configuration this planner runs with.
    pub fn config(&self) -> &PdmConfig {
        &self.config
    }

    /// The decision of the last planning call.
    pub fn decision(&self) -> &PdmDecision {
        &self.decision
    }

    /// The centerline built at iteration 0.
    pub fn centerline(&self) -> Option<&PdmPath> {
        self.generator.centerline()
    }

    /// The corrected route.
    pub fn route(&self) -> &Route {
        &self.route
    }

    fn setup(&mut self, map: &Map, route: &[RoadblockId], vehicle: VehicleParameters) {
        self.iteration = 0;
        self.initialized = true;
        self.route_input = route.to_vec();
        self.vehicle = vehicle;
        self.rings = MapRings::new(map);
        self.route = Route::new(map, route);
        self.observation.reset();
        self.generator = ProposalGenerator::new(self.config.proposal.clone(), self.config.sampling);
        self.decision = PdmDecision::default();
    }

    /// Scores external candidate trajectories (states at the proposal interval from the current
    /// iteration) against the observation and maps of the last planning call.
    pub fn score_trajectories<T: AsRef<[EgoState]>>(
        &mut self,
        map: &Map,
        candidates: &[T],
    ) -> Result<&[CandidateScore], PdmError> {
        let centerline = self.generator.centerline().ok_or(PdmError::NotPlanned)?;
        let ctx = ScoringContext {
            map,
            rings: &self.rings,
            drivable: &self.drivable,
            observation: &self.observation,
            centerline,
            vehicle: self.vehicle,
            interval_s: self.config.sampling.interval_s,
        };
        Ok(self.scorer.score(&ctx, candidates)?)
    }

    fn plan(&mut self, input: &PlannerInput) -> Result<Trajectory, PdmError> {
        let map = input.map;
        if !self.initialized || self.rings.lanes.len() != map.lanes.len() {
            self.setup(map, input.route_roadblocks, input.vehicle);
        }
        let ego = *input.current_ego();
        let vehicle = self.vehicle;
        let cfg = &self.config;
        if self.route.is_empty() {
            return Err(PdmError::EmptyRoute);
        }
        // 0. Route correction once the ego state is known.
        if self.iteration == 0 {
            self.route = centerline::correct_route(map, &ego, &self.route, &self.rings.lanes, &cfg.route);
        }
        let center = ego.center(&vehicle).point();
        let drivable_radius = cfg.observation.drivable_radius.unwrap_or(cfg.observation.map_radius);
        self.drivable.update(map, &self.rings, &self.route, center, drivable_radius);

        // 1. Environment forecast.
        {
            let _span = tracing::trace_span!("pdm.observation").entered();
            self.observation.update(
                &cfg.observation,
                cfg.sampling.interval_s,
                cfg.observation_steps(),
                &ego,
                &vehicle,
                input.current_objects(),
                input.traffic_lights,
                map,
                &self.rings,
                &self.route,
            );
        }

        // 2. Centerline (iteration 0) and IDM targets from the current lane.
        let start = centerline::starting_lane(map, &ego, &vehicle, &self.route, &self.rings.lanes)
            .ok_or(PdmError::NoStartingLane)?;
        if self.iteration == 0 || !self.generator.has_paths() {
            let plan = centerline::lane_plan(map, &self.route, start, cfg.route.centerline_search_depth);
            let path = PdmPath::from_points(&centerline::discrete_centerline(map, &plan));
            if path.len() < 2 {
                return Err(PdmError::DegenerateCenterline);
            }
            self.generator.set_paths(path);
        }
        let limit = map.lane(start).speed_limit;
        let target = match (limit, self.speed_cap) {
            (Some(l), Some(c)) => Some(l.min(c)),
            (l, c) => l.or(c),
        };
        self.generator.idm_mut().update(target);

        // 3. Unroll proposals.
        self.generator.generate(&ego, &self.observation, &self.rings, &vehicle);

        // 4. Simulate them.
        let num_poses = cfg.sampling.proposal_num_poses;
        self.simulator.simulate(&ego, &self.generator, num_poses, cfg.sampling.interval_s, &vehicle);

        // 5. Score.
        let Some(centerline) = self.generator.centerline() else { return Err(PdmError::NotPlanned) };
        let ctx = ScoringContext {
            map,
            rings: &self.rings,
            drivable: &self.drivable,
            observation: &self.observation,
            centerline,
            vehicle,
            interval_s: cfg.sampling.interval_s,
        };
        let scores = self.scorer.score(&ctx, self.simulator.states())?;
        // First maximum, as numpy's argmax.
        let best = scores.iter().enumerate().fold(0, |b, (i, s)| if s.score > scores[b].score { i } else { b });
        self.decision = PdmDecision { scores: scores.to_vec(), best, emergency_brake: false };
        tracing::debug!(
            t = ego.time_s,
            v = ego.speed(),
            target = ?target,
            best,
            score = scores[best].score,
            progress = scores[best].progress,
            ttc = scores[best].ttc,
            comfortable = scores[best].comfortable,
            "proposal chosen"
        );

        // 6. Emergency brake, else the winner extended to the full horizon.
        if emergency_brake::should_brake(&cfg.emergency_brake, &scores[best], &ego) {
            self.decision.emergency_brake = true;
            return Ok(emergency_brake::braking_trajectory(&cfg.emergency_brake, &cfg.sampling, &ego, &vehicle));
        }
        self.generator.extend(best, &self.observation, &self.rings, &vehicle);
        Ok(self.output_trajectory(&ego, best))
    }

    /// The winner's poses as a trajectory that starts at the current ego state (PDM's own first
    /// pose would be the ego projected onto the path); speeds are the IDM's, accelerations and
    /// yaw rates their finite differences.
    fn output_trajectory(&self, ego: &EgoState, best: usize) -> Trajectory {
        let dt = self.config.sampling.interval_s;
        let poses = self.generator.poses(best);
        let idm = self.generator.idm_states(best);
        let mut states = Vec::with_capacity(poses.len());
        states.push(*ego);
        for k in 1..poses.len() {
            let v = idm[k].velocity;
            let yaw_rate = wrap_angle(poses[k].heading - poses[k - 1].heading) / dt;
            let steering_angle = if v.abs() > 0.1 { (self.vehicle.wheel_base * yaw_rate / v).atan() } else { 0.0 };
            states.push(EgoState {
                time_s: ego.time_s + k as f64 * dt,
                rear_axle: poses[k],
                velocity: [v, 0.0],
                acceleration: [(v - idm[k - 1].velocity) / dt, 0.0],
                angular_velocity: yaw_rate,
                steering_angle,
                ..Default::default()
            });
        }
        Trajectory::new(states)
    }
}

impl Planner for PdmClosedPlanner {
    fn name(&self) -> &str {
        "pdm-closed"
    }

    fn initialize(&mut self, init: &PlannerInitialization) -> Result<(), PlannerError> {
        self.setup(init.map, init.route_roadblocks, init.vehicle);
        Ok(())
    }

    fn compute_trajectory(&mut self, input: &PlannerInput) -> Result<Trajectory, PlannerError> {
        let _span = tracing::debug_span!("pdm_closed", iteration = self.iteration).entered();
        let result = self.plan(input);
        self.iteration += 1;
        Ok(result?)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ego::TwoStageController;
    use crate::geometry::Pose;
    use crate::map::LaneId;
    use crate::planners::pdm_closed::centerline::tests::straight_road;
    use crate::state::{AgentKind, AgentState, SignalState, TrackedObject};

    const DT: f64 = 0.1;

    fn stopped_vehicle(id: u32, x: f64) -> TrackedObject {
        TrackedObject {
            id,
            kind: AgentKind::Vehicle,
            state: AgentState { center: Pose::new(x, 0.0, 0.0), velocity: [0.0, 0.0] },
            length: 4.5,
            width: 2.0,
        }
    }

    struct Run {
        states: Vec<EgoState>,
        decisions: Vec<PdmDecision>,
    }

    /// Closed loop: PDM plans, the two-stage controller follows, objects stay put.
    fn closed_loop(
        map: &Map,
        start: EgoState,
        objects: &[TrackedObject],
        lights: &[(LaneId, SignalState)],
        steps: usize,
    ) -> Run {
        let route: Vec<RoadblockId> = (0..map.roadblocks.len()).collect();
        let vehicle = VehicleParameters::PACIFICA;
        let mut planner = PdmClosedPlanner::default();
        planner
            .initialize(&PlannerInitialization { map, route_roadblocks: &route, vehicle })
            .expect("initialisation cannot fail");
        let controller = TwoStageController::default();
        let objects = vec![objects.to_vec()];
        let mut ego = start;
        let mut run = Run { states: vec![ego], decisions: Vec::new() };
        for iteration in 0..steps {
            let history = [ego];
            let input = PlannerInput {
                iteration,
                ego_history: &history,
                object_history: &objects,
                traffic_lights: lights,
                map,
                route_roadblocks: &route,
                vehicle,
                commands: &[],
            };
            let trajectory = planner.compute_trajectory(&input).expect("PDM plans on a valid map");
            assert_eq!(trajectory.states.len(), 81);
            assert_eq!(trajectory.states[0], ego);
            trajectory.validate(&ego, 7.9, 0.1).expect("trajectory is valid");
            run.decisions.push(planner.decision().clone());
            ego = controller.step(&ego, &trajectory, DT, &vehicle);
            run.states.push(ego);
        }
        run
    }

    fn ego_at(x: f64, speed: f64) -> EgoState {
        EgoState { rear_axle: Pose::new(x, 0.0, 0.0), velocity: [speed, 0.0], ..Default::default() }
    }

    #[test]
    fn stops_behind_a_stopped_vehicle_without_colliding() {
        let map = straight_road(4, 60.0, 1, 15.0);
        let obstacle = stopped_vehicle(7, 60.0);
        let run = closed_loop(&map, ego_at(20.0, 8.0), &[obstacle], &[], 90);
        let vehicle = VehicleParameters::PACIFICA;
        let obstacle_rect = shapes::Rect::from_box(&obstacle.footprint());
        for s in &run.states {
            let ego = shapes::Rect::from_box(&s.footprint(&vehicle));
            assert!(!ego.intersects(&obstacle_rect), "collision at t = {:.1}", s.time_s);
        }
        let last = run.states.last().copied().unwrap_or_default();
        assert!(last.speed() < 0.3, "still moving at {:.2} m/s", last.speed());
        let gap = obstacle_rect.distance(&shapes::Rect::from_box(&last.footprint(&vehicle)));
        assert!(gap > 0.5 && gap < 6.0, "gap {gap:.2} m");
        // The winner always follows the centerline: the ±1 m paths leave the single lane.
        assert!(run.decisions.iter().all(|d| d.best < 5));
    }

    #[test]
    fn free_road_drives_at_the_full_speed_limit_fraction() {
        let map = straight_road(5, 100.0, 1, 15.0);
        let run = closed_loop(&map, ego_at(5.0, 10.0), &[], &[], 70);
        // With nothing ahead the fastest policy on the centerline progresses most. (It loses
        // now and then when its 4 s end reaches a roadblock that starts beyond the 50 m
        // drivable-map radius: PDM then sees non-drivable area, as the original does.)
        let late = &run.decisions[15..];
        let fastest = late.iter().filter(|d| d.best == 4).count();
        assert!(fastest * 4 >= late.len() * 3, "{:?}", late.iter().map(|d| d.best).collect::<Vec<_>>());
        for d in late.iter().filter(|d| d.best != 4) {
            assert_eq!(d.scores[4].drivable_area * d.scores[4].driving_direction, 0.0);
        }
        let last = run.states.last().copied().unwrap_or_default();
        assert!(last.speed() > 13.0 && last.speed() < 15.5, "speed {:.2}", last.speed());
        assert!(last.rear_axle.y.abs() < 0.1);
        // Offset paths leave the single lane.
        assert!(late.iter().all(|d| d.scores[5..].iter().all(|s| s.drivable_area == 0.0)));
    }

    #[test]
    fn stops_at_a_red_light_on_the_route() {
        let map = straight_road(4, 60.0, 1, 15.0);
        // Lane 2 (x in [120, 180]) is treated as a red connector.
        let run = closed_loop(&map, ego_at(80.0, 8.0), &[], &[(2, SignalState::Red)], 90);
        let vehicle = VehicleParameters::PACIFICA;
        for s in &run.states {
            let front = s.rear_axle.x + vehicle.front_length;
            assert!(front < 120.0, "entered the red connector at t = {:.1}", s.time_s);
        }
        assert!(run.states.last().copied().unwrap_or_default().speed() < 0.3);
    }

    #[test]
    fn emergency_brake_when_a_collision_is_imminent_at_low_speed() {
        let map = straight_road(3, 60.0, 1, 15.0);
        let vehicle = VehicleParameters::PACIFICA;
        let ego = ego_at(20.0, 4.0);
        // Obstacle 1.5 m ahead of the front bumper: no proposal can stop in time.
        let obstacle = stopped_vehicle(3, 20.0 + vehicle.front_length + 1.5 + 2.25);
        let run = closed_loop(&map, ego, &[obstacle], &[], 1);
        assert!(run.decisions[0].emergency_brake);
        assert!(run.decisions[0].scores[run.decisions[0].best].time_to_at_fault_collision.is_some_and(|t| t <= 2.0));
        // Same geometry at 8 m/s: too fast for PDM's emergency brake.
        let fast = ego_at(20.0, 8.0);
        let run = closed_loop(&map, fast, &[obstacle], &[], 1);
        assert!(!run.decisions[0].emergency_brake);
    }

    #[test]
    fn follows_a_reactive_lead_in_the_closed_loop_without_collision() {
        use crate::scenario::{AgentTrack, FORMAT_VERSION, Scenario, ScenarioSource};
        use crate::simulation::{SimulationConfig, run_scenario};
        const T0: usize = 21;
        const ITERATIONS: usize = 80;
        const LOG_LEN: usize = T0 + ITERATIONS + 80;
        let ego_log: Vec<EgoState> = (0..LOG_LEN)
            .map(|k| EgoState {
                time_s: k as f64 * DT,
                rear_axle: Pose::new(10.0 + 9.0 * k as f64 * DT, 0.0, 0.0),
                velocity: [9.0, 0.0],
                ..Default::default()
            })
            .collect();
        let lead = AgentTrack {
            id: 1,
            kind: AgentKind::Vehicle,
            length: 4.8,
            width: 2.0,
            states: (0..LOG_LEN)
                .map(|k| {
                    Some(AgentState { center: Pose::new(60.0 + 5.0 * k as f64 * DT, 0.0, 0.0), velocity: [5.0, 0.0] })
                })
                .collect(),
        };
        let mut scenario = Scenario {
            format_version: FORMAT_VERSION,
            name: "pdm_follow".into(),
            source: ScenarioSource::Other { description: "unit test".into() },
            scenario_type: None,
            dt: DT,
            t0_index: T0,
            num_iterations: ITERATIONS,
            map: straight_road(4, 100.0, 1, 15.0),
            ego: ego_log,
            agents: vec![lead],
            traffic_lights: vec![],
            route_roadblocks: vec![0, 1, 2, 3],
            notes: vec![],
            commands: vec![],
            ego_vehicle: None,
        };
        scenario.validate().expect("valid scenario");
        let mut planner = PdmClosedPlanner::default();
        let history = run_scenario(&scenario, &mut planner, &SimulationConfig::default()).expect("runs");
        assert_eq!(history.faults.errors + history.faults.invalid_trajectories, 0);
        let vehicle = VehicleParameters::PACIFICA;
        for s in &history.samples {
            let ego = shapes::Rect::from_box(&s.ego.footprint(&vehicle));
            for o in &s.objects {
                assert!(
                    !ego.intersects(&shapes::Rect::from_box(&o.footprint())),
                    "collision at iteration {}",
                    s.iteration
                );
            }
        }
        // It keeps moving behind the lead instead of stopping.
        let last = history.samples.last().map(|s| s.ego).unwrap_or_default();
        assert!(last.speed() > 3.0, "speed {:.2}", last.speed());
    }

    #[test]
    fn external_trajectories_are_scored_with_the_last_context() {
        let map = straight_road(3, 60.0, 1, 15.0);
        let route: Vec<RoadblockId> = vec![0, 1, 2];
        let vehicle = VehicleParameters::PACIFICA;
        let mut planner = PdmClosedPlanner::default();
        let ego = ego_at(5.0, 8.0);
        let history = [ego];
        let objects = vec![vec![]];
        let input = PlannerInput {
            iteration: 0,
            ego_history: &history,
            object_history: &objects,
            traffic_lights: &[],
            map: &map,
            route_roadblocks: &route,
            vehicle,
            commands: &[],
        };
        assert!(matches!(planner.score_trajectories(&map, &[vec![ego; 41]]), Err(PdmError::NotPlanned)));
        planner.compute_trajectory(&input).expect("plans");
        let straight: Vec<EgoState> = (0..=40)
            .map(|k| EgoState {
                time_s: k as f64 * DT,
                rear_axle: Pose::new(5.0 + 8.0 * k as f64 * DT, 0.0, 0.0),
                ..ego
            })
            .collect();
        let scores = planner.score_trajectories(&map, &[straight]).expect("scores");
        assert_eq!(scores.len(), 1);
        // A single candidate has normalised progress 1.
        assert!((scores[0].progress - 1.0).abs() < 1e-12 && (scores[0].score - 1.0).abs() < 1e-12);
    }
}
