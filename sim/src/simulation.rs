//! The closed loop (nuPlan `Simulation` + `SimulationRunner`, one scenario at a time).
//!
//! Timeline for a scenario with `N = num_iterations` iterations (150 for nuPlan's 15 s):
//! - the history buffer (`history_buffer_len` = 22 states: 2.1 s at 10 Hz) is pre-filled with the
//!   logged ego states and logged objects before iteration 0; its last entry is iteration 0, with
//!   the ego from the log and the objects from the agent model;
//! - the planner is initialised once, then called at iterations `0..N-1` (0…148): nuPlan's time
//!   controller stops when the index reaches `N − 1`, so `N − 1` samples are recorded;
//! - after each call the sample (ego, objects, lights, trajectory followed) is recorded, and
//!   unless it was the last call the ego is propagated over `dt` by the two-stage controller and
//!   the agents step (from the pre-propagation ego state, with the lights of the next iteration).
//!
//! A planner error or a trajectory failing [`Trajectory::validate`] is counted in
//! [`SimulationHistory::faults`] and the ego keeps following the last valid trajectory. Before
//! any valid trajectory exists the fallback is a straight braking trajectory from the current
//! state ([`braking_trajectory`]), so a planner failing at iteration 0 stops the ego instead of
//! aborting the run.

use crate::agents::{AgentSimulation, IdmAgentsConfig};
use crate::ego::{BicycleParams, LqrParams, LqrParamsError, TwoStageController};
use crate::history::{PlannerFaults, SimulationHistory, SimulationSample};
use crate::planner::{Planner, PlannerError, PlannerInitialization, PlannerInput};
use crate::scenario::Scenario;
use crate::state::{EgoState, TrackedObject, VehicleParameters};
use crate::trajectory::{HORIZON_S, STEP_S, Trajectory};
use std::collections::VecDeque;
use std::time::Instant;

pub use crate::agents::AgentMode;

/// Tracker and motion-model settings of the ego controller.
#[derive(Debug, Clone, Copy, PartialEq, Default, serde::Serialize, serde::Deserialize)]
pub struct ControllerConfig {
    /// LQR trajectory tracker (first stage).
    pub tracker: LqrParams,
    /// Kinematic bicycle that propagates the tracker's commands (second stage).
    pub motion: BicycleParams,
}

/// Deceleration of the fallback trajectory used before the planner produced a valid one (m/s²).
pub const FALLBACK_DECELERATION: f64 = 3.0;

/// Closed-loop settings; [`Default`] is nuPlan's reactive closed loop.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct SimulationConfig {
    /// Reactive IDM agents or pure log replay.
    pub mode: AgentMode,
    /// Ego vehicle where the scenario records none ([`Scenario::vehicle_or`]).
    pub vehicle: VehicleParameters,
    /// The ego's two-stage controller.
    pub controller: ControllerConfig,
    /// Settings of the reactive agents (used in [`AgentMode::Reactive`]).
    pub agents: IdmAgentsConfig,
    /// States in the planner's history buffer, the current one included (22 = 2.0 s + 0.1 s
    /// at 10 Hz, as nuPlan's `simulation_history_buffer_duration`).
    pub history_buffer_len: usize,
    /// Shortest future a trajectory must cover to be accepted (s). 1.0 s is the LQR lookahead
    /// (10 steps of 0.1 s); shorter plans leave the tracker extrapolating.
    pub min_trajectory_horizon_s: f64,
    /// Largest distance between the trajectory at the current time and the ego rear axle (m).
    /// nuPlan has no such check; 5 m flags trajectories in the wrong frame (e.g. ego-relative
    /// coordinates returned as global) without refusing a plan that starts slightly off.
    pub max_trajectory_start_offset_m: f64,
    /// The planner sees only the objects in sight of the ego ([`crate::occlusion`]); nuPlan's
    /// observation (every object) when `false`. The metrics always judge against every object.
    #[serde(default)]
    pub occlusion: bool,
}

impl Default for SimulationConfig {
    fn default() -> Self {
        Self {
            mode: AgentMode::Reactive,
            vehicle: VehicleParameters::PACIFICA,
            controller: ControllerConfig::default(),
            agents: IdmAgentsConfig::default(),
            history_buffer_len: 22,
            min_trajectory_horizon_s: 1.0,
            max_trajectory_start_offset_m: 5.0,
            occlusion: false,
        }
    }
}

/// A closed-loop run that could not start.
#[derive(Debug, thiserror::Error)]
pub enum SimulationError {
    /// The scenario cannot be simulated (too few iterations, log too short, map not indexed,
    /// bad `dt`).
    #[error("scenario {scenario}: {reason}")]
    InvalidScenario {
        /// Scenario name.
        scenario: String,
        /// What is wrong with it.
        reason: String,
    },
    /// The tracker parameters are invalid.
    #[error("invalid controller parameters: {0}")]
    Controller(#[from] LqrParamsError),
    /// [`Planner::initialize`] failed.
    #[error("planner {planner} failed to initialise: {source}")]
    PlannerInit {
        /// Planner name.
        planner: String,
        /// The planner's error.
        source: PlannerError,
    },
}

/// A straight trajectory from `state` braking at `deceleration` to a stop, then standing, over
/// the 8 s horizon at 0.1 s.
pub fn braking_trajectory(state: &EgoState, deceleration: f64) -> Trajectory {
    let v0 = state.velocity[0].max(0.0);
    let stop_t = if deceleration > 0.0 { v0 / deceleration } else { f64::INFINITY };
    let states = (0..=crate::trajectory::NUM_POSES)
        .map(|k| {
            let t = k as f64 * STEP_S;
            let tt = t.min(stop_t);
            let travelled = v0 * tt - 0.5 * deceleration * tt * tt;
            let moving = t < stop_t;
            EgoState {
                time_s: state.time_s + t,
                rear_axle: state.rear_axle.forward(travelled),
                velocity: [if moving { v0 - deceleration * t } else { 0.0 }, 0.0],
                acceleration: [if moving { -deceleration } else { 0.0 }, 0.0],
                ..Default::default()
            }
        })
        .collect();
    debug_assert!((crate::trajectory::NUM_POSES as f64 * STEP_S - HORIZON_S).abs() < 1e-9);
    Trajectory::new(states)
}

fn check_scenario(scenario: &Scenario) -> Result<(), SimulationError> {
    let invalid = |reason: String| SimulationError::InvalidScenario { scenario: scenario.name.clone(), reason };
    if scenario.num_iterations < 2 {
        return Err(invalid(format!("{} iterations; at least 2 are needed", scenario.num_iterations)));
    }
    if scenario.log_step(scenario.num_iterations - 1) >= scenario.log_len() {
        return Err(invalid(format!(
            "log has {} steps but t0_index {} + num_iterations {} exceeds it",
            scenario.log_len(),
            scenario.t0_index,
            scenario.num_iterations
        )));
    }
    if !scenario.map.is_indexed() {
        return Err(invalid("map index not built (call Scenario::validate)".into()));
    }
    if !(scenario.dt > 0.0 && scenario.dt.is_finite()) {
        return Err(invalid(format!("dt {} is not a positive number", scenario.dt)));
    }
    Ok(())
}

/// Bounded FIFO of the last `cap` items, kept contiguous for [`PlannerInput`].
struct Buffer<T> {
    items: VecDeque<T>,
    cap: usize,
}

impl<T> Buffer<T> {
    fn new(cap: usize) -> Self {
        Self { items: VecDeque::with_capacity(cap + 1), cap: cap.max(1) }
    }

    fn push(&mut self, item: T) {
        self.items.push_back(item);
        while self.items.len() > self.cap {
            self.items.pop_front();
        }
    }

    fn as_slice(&mut self) -> &[T] {
        self.items.make_contiguous()
    }
}

/// Runs one scenario in closed loop and returns what happened.
pub fn run_scenario(
    scenario: &Scenario,
    planner: &mut dyn Planner,
    cfg: &SimulationConfig,
) -> Result<SimulationHistory, SimulationError> {
    let _span = tracing::info_span!("run_scenario", scenario = %scenario.name, planner = planner.name()).entered();
    check_scenario(scenario)?;
    cfg.controller.tracker.validate()?;
    let controller = TwoStageController::new(cfg.controller.tracker, cfg.controller.motion);
    let vehicle = scenario.vehicle_or(&cfg.vehicle);
    let dt = scenario.dt;
    let t0 = scenario.log_step(0);

    let mut ego = scenario.ego[t0];
    let mut agents = AgentSimulation::new(scenario, cfg.mode, &ego, &vehicle, cfg.agents);

    // History buffer: logged past, then the current state with the agent model's objects. With
    // occlusion the planner's copy holds only what the ego saw at each step.
    let mut ego_buffer = Buffer::new(cfg.history_buffer_len);
    let mut object_buffer: Buffer<Vec<TrackedObject>> = Buffer::new(cfg.history_buffer_len);
    let mut seen_buffer: Buffer<Vec<TrackedObject>> = Buffer::new(cfg.history_buffer_len);
    let sight = |ego: &EgoState, objects: &[TrackedObject]| {
        crate::occlusion::visible_objects(ego.center(&vehicle).point(), objects)
    };
    let first = t0.saturating_sub(cfg.history_buffer_len.saturating_sub(1));
    for step in first..t0 {
        ego_buffer.push(scenario.ego[step]);
        object_buffer.push(scenario.objects_at(step));
        if cfg.occlusion {
            seen_buffer.push(sight(&scenario.ego[step], &scenario.objects_at(step)));
        }
    }
    ego_buffer.push(ego);
    object_buffer.push(agents.observe(scenario, 0));
    if cfg.occlusion {
        seen_buffer.push(sight(&ego, &agents.observe(scenario, 0)));
    }

    planner
        .initialize(&PlannerInitialization {
            map: &scenario.map,
            route_roadblocks: &scenario.route_roadblocks,
            vehicle,
        })
        .map_err(|source| SimulationError::PlannerInit { planner: planner.name().to_string(), source })?;

    let last_call = scenario.num_iterations - 1;
    let mut history = SimulationHistory {
        planner: planner.name().to_string(),
        scenario: scenario.name.clone(),
        samples: Vec::with_capacity(last_call),
        faults: PlannerFaults::default(),
        planning_time_s: Vec::with_capacity(last_call),
        vehicle,
    };
    let mut last_valid: Option<Trajectory> = None;

    for iteration in 0..last_call {
        let _it_span = tracing::debug_span!("iteration", iteration).entered();
        let lights = scenario.lights_at(scenario.log_step(iteration));
        let objects_now = object_buffer.as_slice().last().cloned().unwrap_or_default();
        // Commands reach the planner at their issue time, never earlier.
        let now_s = ego.time_s;
        let issued = scenario.commands.partition_point(|c| c.t_cmd <= now_s + 1e-9);
        let started = Instant::now();
        let result = {
            let input = PlannerInput {
                iteration,
                ego_history: ego_buffer.as_slice(),
                object_history: if cfg.occlusion { seen_buffer.as_slice() } else { object_buffer.as_slice() },
                traffic_lights: &lights,
                map: &scenario.map,
                route_roadblocks: &scenario.route_roadblocks,
                vehicle,
                commands: &scenario.commands[..issued],
            };
            planner.compute_trajectory(&input)
        };
        history.planning_time_s.push(started.elapsed().as_secs_f64());

        match result {
            Ok(traj) => match traj.validate(&ego, cfg.min_trajectory_horizon_s, cfg.max_trajectory_start_offset_m) {
                Ok(()) => last_valid = Some(traj),
                Err(e) => {
                    tracing::warn!(iteration, error = %e, "invalid trajectory; keeping the last valid one");
                    history.faults.invalid_trajectories += 1;
                }
            },
            Err(e) => {
                tracing::warn!(iteration, error = %e, "planner error; keeping the last valid trajectory");
                history.faults.errors += 1;
            }
        }
        let trajectory = last_valid.clone().unwrap_or_else(|| braking_trajectory(&ego, FALLBACK_DECELERATION));

        if iteration + 1 < last_call {
            let next_ego = controller.step(&ego, &trajectory, dt, &vehicle);
            agents.step(scenario, &ego, iteration + 1, &vehicle, dt);
            history.samples.push(SimulationSample {
                iteration,
                ego,
                objects: objects_now,
                traffic_lights: lights,
                trajectory,
            });
            ego = next_ego;
            ego_buffer.push(ego);
            let observed = agents.observe(scenario, iteration + 1);
            if cfg.occlusion {
                seen_buffer.push(sight(&ego, &observed));
            }
            object_buffer.push(observed);
        } else {
            history.samples.push(SimulationSample {
                iteration,
                ego,
                objects: objects_now,
                traffic_lights: lights,
                trajectory,
            });
        }
    }
    Ok(history)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::{Polyline, Pose};
    use crate::map::{Lane, LaneKind, Map, Roadblock, RoadblockKind};
    use crate::planners::{IdmPlanner, LogReplayPlanner};
    use crate::scenario::{AgentTrack, FORMAT_VERSION, ScenarioSource};
    use crate::state::{AgentKind, AgentState};

    const T0: usize = 21;
    const ITERATIONS: usize = 150;
    const LOG_LEN: usize = T0 + ITERATIONS + 80;
    const DT: f64 = 0.1;

    /// Straight two-lane road along +x (lanes at y = 0 and y = 3.5, 0..400 m, 15 m/s limit).
    fn two_lane_map() -> Map {
        let mk = |id: usize, y: f64| {
            let c = Polyline::new((0..=80).map(|k| [k as f64 * 5.0, y]).collect());
            Lane::new(id, LaneKind::Lane, 0, c.clone(), c.offset(1.75), c.offset(-1.75), Some(15.0))
        };
        let mut map = Map::default();
        map.lanes = vec![mk(0, 0.0), mk(1, 3.5)];
        map.lanes[0].left_neighbor = Some(1);
        map.lanes[1].right_neighbor = Some(0);
        map.roadblocks = vec![Roadblock {
            id: 0,
            kind: RoadblockKind::Roadblock,
            lanes: vec![1, 0],
            successors: vec![],
            predecessors: vec![],
            intersection: None,
        }];
        map
    }

    /// Constant-speed motion along y = 0 from `x0` at log step 0.
    fn ego_log(x0: f64, v: f64) -> Vec<EgoState> {
        (0..LOG_LEN)
            .map(|k| EgoState {
                time_s: k as f64 * DT,
                rear_axle: Pose::new(x0 + v * k as f64 * DT, 0.0, 0.0),
                velocity: [v, 0.0],
                ..Default::default()
            })
            .collect()
    }

    fn vehicle_track(id: u32, x0: f64, y: f64, v: f64) -> AgentTrack {
        AgentTrack {
            id,
            kind: AgentKind::Vehicle,
            length: 4.8,
            width: 2.0,
            states: (0..LOG_LEN)
                .map(|k| Some(AgentState { center: Pose::new(x0 + v * k as f64 * DT, y, 0.0), velocity: [v, 0.0] }))
                .collect(),
        }
    }

    fn scenario(ego: Vec<EgoState>, agents: Vec<AgentTrack>) -> Scenario {
        let mut sc = Scenario {
            format_version: FORMAT_VERSION,
            name: "straight_two_lane".into(),
            source: ScenarioSource::Other { description: "unit test".into() },
            scenario_type: None,
            dt: DT,
            t0_index: T0,
            num_iterations: ITERATIONS,
            map: two_lane_map(),
            ego,
            agents,
            traffic_lights: vec![],
            route_roadblocks: vec![0],
            notes: vec![],
            commands: vec![],
            ego_vehicle: None,
        };
        sc.validate().expect("test scenario is valid");
        sc
    }

    /// Smallest gap between the ego footprint and any object over the run (negative = overlap).
    fn min_clearance(history: &SimulationHistory, vehicle: &VehicleParameters) -> f64 {
        history
            .samples
            .iter()
            .flat_map(|s| {
                let ego = Shape::from_box(&s.ego.footprint(vehicle));
                s.objects
                    .iter()
                    .map(move |o| {
                        let b = o.footprint();
                        if b.intersects(&s.ego.footprint(vehicle)) { -1.0 } else { ego.distance(&Shape::from_box(&b)) }
                    })
                    .collect::<Vec<_>>()
            })
            .fold(f64::INFINITY, f64::min)
    }

    use crate::agents::occupancy::Shape;

    /// Records what it is given and replays the log.
    struct Probe {
        inner: LogReplayPlanner,
        calls: Vec<(usize, usize, usize, bool)>,
    }

    impl Planner for Probe {
        fn name(&self) -> &str {
            "probe"
        }
        fn compute_trajectory(&mut self, input: &PlannerInput) -> Result<Trajectory, PlannerError> {
            let consistent = input.ego_history.windows(2).all(|w| (w[1].time_s - w[0].time_s - DT).abs() < 1e-9);
            self.calls.push((input.iteration, input.ego_history.len(), input.object_history.len(), consistent));
            self.inner.compute_trajectory(input)
        }
    }

    #[test]
    fn log_replay_reproduces_the_expert_in_closed_loop() {
        let sc = scenario(ego_log(10.0, 8.0), vec![vehicle_track(1, 40.0, 0.0, 8.0)]);
        let cfg = SimulationConfig::default();
        let mut probe = Probe { inner: LogReplayPlanner::from_scenario(&sc), calls: vec![] };
        let history = run_scenario(&sc, &mut probe, &cfg).expect("runs");
        assert_eq!(history.samples.len(), ITERATIONS - 1);
        assert_eq!(history.planning_time_s.len(), ITERATIONS - 1);
        assert_eq!(history.faults, PlannerFaults::default());
        let iterations: Vec<usize> = probe.calls.iter().map(|c| c.0).collect();
        assert_eq!(iterations, (0..ITERATIONS - 1).collect::<Vec<_>>());
        assert!(probe.calls.iter().all(|c| c.1 == 22 && c.2 == 22 && c.3), "buffer lengths/timing");
        let max_err = history
            .samples
            .iter()
            .map(|s| s.ego.rear_axle.distance_to(&sc.ego[T0 + s.iteration].rear_axle))
            .fold(0.0, f64::max);
        assert!(max_err < 0.05, "max deviation from the expert {max_err} m");
        // Samples record the time-stamped ego and the reactive lead vehicle.
        assert!((history.samples[148].ego.time_s - (T0 + 148) as f64 * DT).abs() < 1e-6);
        assert!(history.samples.iter().all(|s| s.objects.len() == 1 && s.objects[0].id == 1));
    }

    /// An expert that speeds up from 6 to 10 m/s and changes lane (y 0 → 3.5 m over 5 s).
    fn lane_change_log() -> Vec<EgoState> {
        let pose_at = |t: f64| {
            let ramp = (t / 10.0).min(1.0);
            let x = 10.0 + 6.0 * t + 4.0 * (if t < 10.0 { t * t / 20.0 } else { t - 5.0 });
            let phase = ((t - 5.0) / 5.0).clamp(0.0, 1.0);
            let y = 1.75 * (1.0 - (std::f64::consts::PI * phase).cos());
            (x, y, 6.0 + 4.0 * ramp)
        };
        (0..LOG_LEN)
            .map(|k| {
                let t = k as f64 * DT;
                let (x, y, v) = pose_at(t);
                let (x1, y1, _) = pose_at(t + 1e-3);
                EgoState {
                    time_s: t,
                    rear_axle: Pose::new(x, y, (y1 - y).atan2(x1 - x)),
                    velocity: [v, 0.0],
                    ..Default::default()
                }
            })
            .collect()
    }

    #[test]
    fn log_replay_tracks_an_accelerating_lane_change() {
        let sc = scenario(lane_change_log(), vec![]);
        let history =
            run_scenario(&sc, &mut LogReplayPlanner::from_scenario(&sc), &SimulationConfig::default()).expect("runs");
        // Errors in the expert's frame. The longitudinal LQR tracks velocity, not position, so
        // the lag built up while the expert accelerates is never recovered (as in nuPlan);
        // the cross-track error stays small.
        let (mut max_lon, mut max_lat) = (0.0f64, 0.0f64);
        for s in &history.samples {
            let local = sc.ego[T0 + s.iteration].rear_axle.to_local(&s.ego.rear_axle);
            max_lon = max_lon.max(local.x.abs());
            max_lat = max_lat.max(local.y.abs());
        }
        assert!(max_lat < 0.2, "cross-track error {max_lat} m");
        assert!(max_lon < 0.7, "along-track error {max_lon} m");
        let last = history.samples.last().expect("samples");
        assert!((last.ego.rear_axle.y - 3.5).abs() < 0.1, "ended at y {}", last.ego.rear_axle.y);
    }

    #[test]
    fn idm_agent_stops_behind_a_stationary_ego() {
        // Ego parked at x = 100; a vehicle 45 m behind it at 8 m/s.
        let sc = scenario(ego_log(100.0, 0.0), vec![vehicle_track(3, 55.0, 0.0, 8.0)]);
        let cfg = SimulationConfig::default();
        let history = run_scenario(&sc, &mut LogReplayPlanner::from_scenario(&sc), &cfg).expect("runs");
        let clearance = min_clearance(&history, &cfg.vehicle);
        assert!(clearance > 0.5, "agent came within {clearance} m");
        let last = history.samples.last().map(|s| s.objects[0]).expect("agent present");
        assert!(last.speed() < 0.1, "agent still moving at {}", last.speed());
        // The agent did move up behind the ego.
        assert!(last.state.center.x > 80.0, "agent stopped at {}", last.state.center.x);
    }

    #[test]
    fn non_reactive_agents_replay_the_log() {
        // Same set-up: the logged vehicle drives through the parked ego.
        let sc = scenario(ego_log(100.0, 0.0), vec![vehicle_track(3, 55.0, 0.0, 8.0)]);
        let cfg = SimulationConfig { mode: AgentMode::NonReactive, ..Default::default() };
        let history = run_scenario(&sc, &mut LogReplayPlanner::from_scenario(&sc), &cfg).expect("runs");
        for s in &history.samples {
            let logged = sc.agents[0].object_at(T0 + s.iteration).expect("logged");
            assert_eq!(s.objects, vec![logged]);
        }
        assert!(min_clearance(&history, &cfg.vehicle) < 0.0);
    }

    #[test]
    fn idm_planner_follows_a_lead_vehicle_without_collision() {
        // Lead at 5 m/s, 30 m ahead of an ego doing 10 m/s; the lead replays the log.
        let sc = scenario(ego_log(10.0, 10.0), vec![vehicle_track(5, 45.0, 0.0, 5.0)]);
        for mode in [AgentMode::NonReactive, AgentMode::Reactive] {
            let cfg = SimulationConfig { mode, ..Default::default() };
            let history = run_scenario(&sc, &mut IdmPlanner::default(), &cfg).expect("runs");
            assert_eq!(history.faults, PlannerFaults::default(), "{mode:?}");
            let clearance = min_clearance(&history, &cfg.vehicle);
            assert!(clearance > 1.0, "{mode:?}: ego came within {clearance} m of the lead");
            let last = history.samples.last().expect("samples");
            let lead = last.objects[0];
            if mode == AgentMode::Reactive {
                // The reactive lead speeds up to the 15 m/s limit; only safety is checked.
                continue;
            }
            // Following: close to the lead's speed, within a sensible distance.
            assert!(
                (last.ego.speed() - lead.speed()).abs() < 1.5,
                "{mode:?}: ego {} lead {}",
                last.ego.speed(),
                lead.speed()
            );
            let gap = lead.state.center.x - last.ego.center(&cfg.vehicle).x;
            assert!(gap < 30.0, "{mode:?}: gap {gap}");
            // Stayed in its lane.
            assert!(history.samples.iter().all(|s| s.ego.rear_axle.y.abs() < 0.3));
        }
    }

    /// Replays the log for a few iterations, then returns NaN trajectories.
    struct GoesNan {
        inner: LogReplayPlanner,
        good_until: usize,
    }

    impl Planner for GoesNan {
        fn name(&self) -> &str {
            "goes-nan"
        }
        fn compute_trajectory(&mut self, input: &PlannerInput) -> Result<Trajectory, PlannerError> {
            let mut t = self.inner.compute_trajectory(input)?;
            if input.iteration >= self.good_until {
                t.states[3].rear_axle.x = f64::NAN;
            }
            Ok(t)
        }
    }

    struct AlwaysFails;

    impl Planner for AlwaysFails {
        fn name(&self) -> &str {
            "always-fails"
        }
        fn compute_trajectory(&mut self, _: &PlannerInput) -> Result<Trajectory, PlannerError> {
            Err(PlannerError::Failed("no plan".into()))
        }
    }

    #[test]
    fn invalid_trajectories_are_counted_and_the_last_valid_one_is_kept() {
        let sc = scenario(ego_log(10.0, 8.0), vec![]);
        let cfg = SimulationConfig::default();
        let mut planner = GoesNan { inner: LogReplayPlanner::from_scenario(&sc), good_until: 10 };
        let history = run_scenario(&sc, &mut planner, &cfg).expect("runs");
        assert_eq!(history.faults.invalid_trajectories, ITERATIONS - 1 - 10);
        assert_eq!(history.faults.errors, 0);
        let kept = &history.samples[9].trajectory;
        assert!(history.samples[10..].iter().all(|s| &s.trajectory == kept));
        // The ego keeps tracking the 8 s plan from iteration 9 (then holds its last state).
        let s = &history.samples[60];
        assert!(s.ego.rear_axle.x.is_finite() && (s.ego.rear_axle.x - sc.ego[T0 + 60].rear_axle.x).abs() < 0.5);

        let history = run_scenario(&sc, &mut AlwaysFails, &cfg).expect("runs");
        assert_eq!(history.faults.errors, ITERATIONS - 1);
        let last = history.samples.last().expect("samples");
        assert!(last.ego.speed() < 0.2, "fallback should brake to a stop, speed {}", last.ego.speed());
    }

    #[test]
    fn braking_trajectory_stops_and_is_valid() {
        let s = EgoState { time_s: 3.0, velocity: [6.0, 0.0], ..Default::default() };
        let t = braking_trajectory(&s, 3.0);
        assert_eq!(t.states.len(), 81);
        assert!(t.validate(&s, 1.0, 0.1).is_ok());
        assert!((t.end_time() - 11.0).abs() < 1e-9);
        assert!((t.states[80].rear_axle.x - 6.0).abs() < 1e-9);
        assert_eq!(t.states[80].velocity[0], 0.0);
    }
}

#[cfg(test)]
mod occlusion_tests {
    use super::*;
    use crate::planners::log_replay::LogReplayPlanner;
    use crate::scenario::ScenarioType;
    use crate::state::AgentKind;

    /// Replays the log and records which pedestrians it was shown at each call.
    struct PedestrianWatcher {
        inner: LogReplayPlanner,
        seen: Vec<usize>,
    }

    impl Planner for PedestrianWatcher {
        fn name(&self) -> &str {
            "watcher"
        }
        fn compute_trajectory(&mut self, input: &PlannerInput) -> Result<Trajectory, PlannerError> {
            let now =
                input.object_history.last().map_or(0, |o| o.iter().filter(|o| o.kind == AgentKind::Pedestrian).count());
            self.seen.push(now);
            self.inner.compute_trajectory(input)
        }
    }

    #[test]
    fn occlusion_hides_the_jaywalker_behind_the_parked_vehicle_until_it_steps_out() {
        let sc = crate::scenarios::generate(ScenarioType::JaywalkerBehindParkedVehicle, 1).unwrap();
        let jaywalker = sc
            .agents
            .iter()
            .find(|a| {
                a.kind == AgentKind::Pedestrian
                    && a.states.iter().flatten().any(|s| s.velocity[0].hypot(s.velocity[1]) > 1.2)
            })
            .map(|a| a.id);
        assert!(jaywalker.is_some());
        let run = |occlusion: bool| {
            // Traffic agents keep the parked vehicles (nuPlan's would drop them, having no lane).
            let agents = IdmAgentsConfig { behaviour: crate::agents::AgentBehaviour::Traffic, ..Default::default() };
            let cfg = SimulationConfig { occlusion, agents, ..SimulationConfig::default() };
            let mut w = PedestrianWatcher { inner: LogReplayPlanner::from_scenario(&sc), seen: vec![] };
            let history = run_scenario(&sc, &mut w, &cfg).unwrap();
            (w.seen, history)
        };
        let (full, full_history) = run(false);
        let (occluded, occluded_history) = run(true);
        // The world and its judge are the same; only the planner's view differs.
        assert_eq!(
            full_history.samples.iter().map(|s| s.objects.len()).collect::<Vec<_>>(),
            occluded_history.samples.iter().map(|s| s.objects.len()).collect::<Vec<_>>()
        );
        assert!(full.iter().zip(&occluded).all(|(f, o)| o <= f));
        assert!(full.iter().zip(&occluded).any(|(f, o)| o < f), "occlusion hid no pedestrian");
        // Once it has stepped out into the road it is in sight.
        assert_eq!(full.last(), occluded.last());
    }
}
