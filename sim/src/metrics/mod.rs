//! nuPlan's closed-loop metrics and the scenario score.
//!
//! [`evaluate`] runs the metrics of nuPlan's `closed_loop_reactive_agents` configuration on a
//! recorded [`SimulationHistory`] and aggregates them with [`MetricScores::score`]. Every metric
//! is also exposed as a function on plain slices (ego states, per-step object lists, the map) in
//! its own module, so planners (PDM's scorer), tests and the fixture [`conformance`] runner can
//! call them directly.
//!
//! Lane-aware metrics share a [`route::LaneContext`] (which lane objects the ego centre and
//! corners occupy per step), computed once per history as nuPlan's `ego_lane_change` metric does.

pub mod compliance;
pub mod conformance;
pub mod drivable_area_compliance;
pub mod driving_direction_compliance;
pub mod ego_acceleration;
pub mod ego_expert_l2_error;
pub mod ego_is_comfortable;
pub mod ego_is_making_progress;
pub mod ego_jerk;
pub mod ego_lane_change;
pub mod ego_lat_acceleration;
pub mod ego_lat_jerk;
pub mod ego_lon_acceleration;
pub mod ego_lon_jerk;
pub mod ego_mean_speed;
pub mod ego_progress_along_expert_route;
pub mod ego_stop_at_stop_line;
pub mod ego_yaw_acceleration;
pub mod ego_yaw_rate;
pub mod no_ego_at_fault_collisions;
pub mod planner_expert;
pub mod route;
pub mod savgol;
pub mod speed_limit_compliance;
pub mod statistics;
pub mod time_to_collision_within_bound;
pub mod within_bound;

use crate::history::SimulationHistory;
use crate::scenario::Scenario;
use crate::state::{EgoState, TrackedObject, VehicleParameters};
use ego_is_comfortable::ComfortResult;
use no_ego_at_fault_collisions::{Collision, CollisionType};
use route::LaneContext;
use serde::{Deserialize, Serialize};
use time_to_collision_within_bound::TtcParams;

/// The per-scenario metric values that enter nuPlan's closed-loop score (each in [0, 1]).
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct MetricScores {
    /// Multiplier: 0 once a footprint corner was more than 0.3 m off the drivable surface, else 1.
    pub drivable_area_compliance: f64,
    /// Multiplier: 1, 0.5 or 0 by the largest backwards progress within 1 s (under 2 m, under 6 m,
    /// more).
    pub driving_direction_compliance: f64,
    /// Weight 2: 1 when all six comfort checks held, else 0 (also for too short a history).
    pub ego_is_comfortable: f64,
    /// Weight 5: ego-to-expert progress ratio along the expert route.
    pub ego_progress_along_expert_route: f64,
    /// Multiplier: product of the per-class at-fault collision scores.
    pub no_ego_at_fault_collisions: f64,
    /// Weight 4: `max(0, 1 − Σ overspeed·dt / (2.23 m/s · scenario duration))`, 1 without overspeed.
    pub speed_limit_compliance: f64,
    /// Weight 5: 1 when the TTC stayed above 0.95 s at every step, else 0.
    pub time_to_collision_within_bound: f64,
    /// Multiplier: 1 when the progress ratio reached 0.2, else 0.
    pub ego_is_making_progress: f64,
}

impl MetricScores {
    /// `(5·Prog + 5·TTC + 4·Lim + 2·Comf)/16 · Coll · Drivable · MP · Direct`
    /// (`closed_loop_reactive_agents_weighted_average`).
    pub fn score(&self) -> f64 {
        let weighted = (5.0 * self.ego_progress_along_expert_route
            + 5.0 * self.time_to_collision_within_bound
            + 4.0 * self.speed_limit_compliance
            + 2.0 * self.ego_is_comfortable)
            / 16.0;
        weighted
            * self.no_ego_at_fault_collisions
            * self.drivable_area_compliance
            * self.ego_is_making_progress
            * self.driving_direction_compliance
    }
}

/// Statistics behind the scores, for reports and debugging.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct MetricDetails {
    /// History samples evaluated.
    pub num_samples: usize,
    /// Every first contact, at fault or not.
    pub collisions: Vec<Collision>,
    /// At-fault collisions per collision type.
    pub at_fault_by_type: Vec<(CollisionType, usize)>,
    /// At-fault collisions with VRUs (pedestrians, cyclists).
    pub at_fault_vru: usize,
    /// At-fault collisions with vehicles.
    pub at_fault_vehicle: usize,
    /// At-fault collisions with static objects.
    pub at_fault_object: usize,
    /// Smallest time to collision (s); `None` when no collision was projected.
    pub min_ttc_s: Option<f64>,
    /// Largest overspeed (m/s); 0 without violation.
    pub max_overspeed_mps: f64,
    /// Number of overspeeding runs.
    pub speed_violations: usize,
    /// Ego progress along the expert route (m); `None` without a route.
    pub ego_progress_m: Option<f64>,
    /// Expert progress along its own route (m); `None` without a route.
    pub expert_progress_m: Option<f64>,
    /// Ego-to-expert progress ratio, the `ego_progress_along_expert_route` score.
    pub progress_ratio: f64,
    /// Largest backwards progress within a 1 s window (m).
    pub max_backwards_progress_m: f64,
    /// First step with a corner farther than 0.3 m outside the drivable surface.
    pub first_off_drivable_step: Option<usize>,
    /// Comfort sub-results; `None` when the history is too short to differentiate (fewer than 4
    /// samples), in which case comfort scores 0.
    pub comfort: Option<ComfortResult>,
    /// Lane changes (nuPlan's `ego_lane_change`; reported, not scored).
    pub lane_changes: usize,
    /// Lane changes that failed (returned, left the lanes or were still open at the end).
    pub failed_lane_changes: usize,
    /// Mean ego speed over the history (m/s).
    pub ego_mean_speed_mps: f64,
}

/// One scenario's metric scores, overall score and supporting statistics.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ScenarioEvaluation {
    /// The eight metric values of the score.
    pub scores: MetricScores,
    /// nuPlan's closed-loop score in [0, 1], [`MetricScores::score`] of `scores`.
    pub score: f64,
    /// Statistics behind the scores.
    pub details: MetricDetails,
}

/// The expert states over the simulated iterations (nuPlan's `get_expert_ego_trajectory`).
pub fn expert_states(scenario: &Scenario) -> &[EgoState] {
    let start = scenario.t0_index.min(scenario.ego.len());
    let end = (scenario.t0_index + scenario.num_iterations).min(scenario.ego.len());
    &scenario.ego[start..end]
}

/// Runs nuPlan's closed-loop metrics on a history and scores it.
///
/// An empty history scores 0 with default details. The scenario's map is used as is when it is
/// indexed, otherwise an indexed copy is made.
pub fn evaluate(history: &SimulationHistory, scenario: &Scenario, vehicle: &VehicleParameters) -> ScenarioEvaluation {
    let _span = tracing::info_span!("evaluate", scenario = %scenario.name, samples = history.samples.len()).entered();
    let ego = history.ego_states();
    if ego.is_empty() {
        return ScenarioEvaluation { scores: MetricScores::default(), score: 0.0, details: MetricDetails::default() };
    }
    let map = scenario.map.indexed();
    let objects: Vec<Vec<TrackedObject>> = history.samples.iter().map(|s| s.objects.clone()).collect();
    let times: Vec<f64> = ego.iter().map(|s| s.time_s).collect();
    let centers = route::centers(&ego, vehicle);
    let lanes = LaneContext::new(&map, &ego, vehicle);

    let collisions =
        no_ego_at_fault_collisions::no_ego_at_fault_collisions(&ego, &objects, &lanes.in_common_or_connected, vehicle);
    let ttc = time_to_collision_within_bound::time_to_collision(
        &ego,
        &objects,
        &collisions,
        &lanes.in_common_or_connected,
        &lanes.rear_axle_in_intersection,
        vehicle,
        &TtcParams::CLOSED_LOOP,
    );
    let drivable = drivable_area_compliance::drivable_area_compliance(
        &map,
        &ego,
        &lanes,
        vehicle,
        drivable_area_compliance::MAX_VIOLATION_THRESHOLD,
    );
    let direction = driving_direction_compliance::driving_direction_compliance(
        &map,
        &centers,
        &lanes.ego_driven_route,
        &times,
        driving_direction_compliance::COMPLIANCE_THRESHOLD,
        driving_direction_compliance::VIOLATION_THRESHOLD,
        driving_direction_compliance::TIME_HORIZON,
    );
    let comfort = ego_is_comfortable::ego_is_comfortable(&ego, vehicle).ok();
    let expert_centers = route::centers(expert_states(scenario), vehicle);
    let progress = ego_progress_along_expert_route::ego_progress_along_expert_route(
        &map,
        &centers,
        &expert_centers,
        ego_progress_along_expert_route::SCORE_PROGRESS_THRESHOLD,
    );
    let making_progress =
        ego_is_making_progress::ego_is_making_progress(progress.ratio, ego_is_making_progress::MIN_PROGRESS_THRESHOLD);
    let speed = speed_limit_compliance::speed_limit_compliance(
        &map,
        &ego,
        &lanes.ego_driven_route,
        speed_limit_compliance::MAX_OVERSPEED_VALUE_THRESHOLD,
    );
    let lane_changes = ego_lane_change::LaneChangeResult::new(
        ego_lane_change::find_lane_changes(&map, &times, &lanes.common_or_connected),
        ego_lane_change::MAX_FAIL_RATE,
    );

    let flag = |b: bool| if b { 1.0 } else { 0.0 };
    let scores = MetricScores {
        drivable_area_compliance: drivable.score(),
        driving_direction_compliance: direction.score,
        ego_is_comfortable: flag(comfort.as_ref().is_some_and(|c| c.comfortable)),
        ego_progress_along_expert_route: progress.ratio,
        no_ego_at_fault_collisions: collisions.score,
        speed_limit_compliance: speed.score,
        time_to_collision_within_bound: ttc.score(),
        ego_is_making_progress: flag(making_progress),
    };
    let types = [
        CollisionType::StoppedEgo,
        CollisionType::StoppedTrack,
        CollisionType::ActiveFront,
        CollisionType::ActiveRear,
        CollisionType::ActiveLateral,
    ];
    let details = MetricDetails {
        num_samples: ego.len(),
        at_fault_by_type: types
            .iter()
            .map(|&t| (t, collisions.collisions.iter().filter(|c| c.at_fault && c.collision_type == t).count()))
            .collect(),
        at_fault_vru: collisions.at_fault_vru,
        at_fault_vehicle: collisions.at_fault_vehicle,
        at_fault_object: collisions.at_fault_object,
        collisions: collisions.collisions,
        min_ttc_s: ttc.min_ttc.is_finite().then_some(ttc.min_ttc),
        max_overspeed_mps: speed.max_overspeed(),
        speed_violations: speed.violations.len(),
        ego_progress_m: progress.ego_total,
        expert_progress_m: progress.expert_total,
        progress_ratio: progress.ratio,
        max_backwards_progress_m: direction.max_negative_progress,
        first_off_drivable_step: drivable.first_far_step,
        comfort,
        lane_changes: lane_changes.lane_changes.len(),
        failed_lane_changes: lane_changes.lane_changes.iter().filter(|c| !c.success).count(),
        ego_mean_speed_mps: ego_mean_speed::ego_mean_speed(&ego),
    };
    ScenarioEvaluation { score: scores.score(), scores, details }
}

/// Small worlds for the metric tests: a straight one-lane road and drives along it.
#[cfg(test)]
pub(crate) mod testing {
    use crate::geometry::{Polyline, Pose};
    use crate::map::{Area, Lane, LaneKind, Map, Roadblock, RoadblockKind};
    use crate::state::EgoState;

    /// Lane half width (m); the Pacifica (2.297 m wide) fits with 0.6 m to spare.
    pub const HALF_WIDTH: f64 = 1.75;
    pub const SPEED_LIMIT: f64 = 10.0;

    /// One lane along +x from 0 to 300 m (y ∈ [−1.75, 1.75]), optionally with a drivable area
    /// (a car park) north of it.
    pub fn straight_road(with_car_park: bool) -> Map {
        let c = Polyline::new(vec![[0.0, 0.0], [300.0, 0.0]]);
        let lane =
            Lane::new(0, LaneKind::Lane, 0, c.clone(), c.offset(HALF_WIDTH), c.offset(-HALF_WIDTH), Some(SPEED_LIMIT));
        let mut map = Map::default();
        map.lanes = vec![lane];
        map.roadblocks = vec![Roadblock {
            id: 0,
            kind: RoadblockKind::Roadblock,
            lanes: vec![0],
            successors: vec![],
            predecessors: vec![],
            intersection: None,
        }];
        if with_car_park {
            map.drivable_areas =
                vec![Area { id: 0, outline: vec![[0.0, HALF_WIDTH], [300.0, HALF_WIDTH], [300.0, 20.0], [0.0, 20.0]] }];
        }
        map.validate().expect("test map is valid");
        map
    }

    /// `n` states at 0.1 s; `pose(t)` gives the rear axle, `speed` the body-frame speed.
    pub fn drive(n: usize, pose: impl Fn(f64) -> Pose, speed: f64) -> Vec<EgoState> {
        (0..n)
            .map(|i| {
                let t = i as f64 * 0.1;
                EgoState { time_s: t, rear_axle: pose(t), velocity: [speed, 0.0], ..Default::default() }
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::testing::{drive, straight_road};
    use super::*;
    use crate::geometry::Pose;
    use crate::history::SimulationSample;
    use crate::scenario::{FORMAT_VERSION, ScenarioSource};
    use crate::state::{AgentKind, AgentState};
    use crate::trajectory::Trajectory;

    fn scenario(expert: Vec<EgoState>) -> Scenario {
        Scenario {
            format_version: FORMAT_VERSION,
            name: "straight".into(),
            source: ScenarioSource::Generated { seed: 0 },
            scenario_type: None,
            dt: 0.1,
            t0_index: 0,
            num_iterations: expert.len(),
            map: straight_road(false),
            ego: expert,
            agents: vec![],
            traffic_lights: vec![],
            route_roadblocks: vec![0],
            notes: vec![],
            commands: vec![],
            ego_vehicle: None,
        }
    }

    fn history(ego: &[EgoState], objects: impl Fn(usize) -> Vec<TrackedObject>) -> SimulationHistory {
        SimulationHistory {
            samples: ego
                .iter()
                .enumerate()
                .map(|(i, &e)| SimulationSample {
                    iteration: i,
                    ego: e,
                    objects: objects(i),
                    traffic_lights: vec![],
                    trajectory: Trajectory::default(),
                })
                .collect(),
            ..Default::default()
        }
    }

    const V: VehicleParameters = VehicleParameters::PACIFICA;

    #[test]
    fn following_the_expert_scores_one() {
        let expert = drive(150, |t| Pose::new(10.0 + 8.0 * t, 0.0, 0.0), 8.0);
        let eval = evaluate(&history(&expert, |_| vec![]), &scenario(expert.clone()), &V);
        assert_eq!(eval.scores.ego_progress_along_expert_route, 1.0);
        assert_eq!(eval.score, 1.0, "{:?}", eval.scores);
        assert!(eval.details.comfort.as_ref().is_some_and(|c| c.comfortable));
        assert_eq!(eval.details.min_ttc_s, None);
        assert!((eval.details.expert_progress_m.unwrap() - 8.0 * 14.9).abs() < 1e-6);
    }

    #[test]
    fn standing_still_makes_no_progress_and_scores_zero() {
        let expert = drive(150, |t| Pose::new(10.0 + 8.0 * t, 0.0, 0.0), 8.0);
        let ego = drive(150, |_| Pose::new(10.0, 0.0, 0.0), 0.0);
        let eval = evaluate(&history(&ego, |_| vec![]), &scenario(expert), &V);
        assert!(eval.scores.ego_progress_along_expert_route < 0.2);
        assert_eq!(eval.scores.ego_is_making_progress, 0.0);
        assert_eq!(eval.score, 0.0);
    }

    #[test]
    fn rear_ending_a_stopped_car_is_at_fault() {
        let expert = drive(150, |t| Pose::new(10.0 + 8.0 * t, 0.0, 0.0), 8.0);
        let parked = TrackedObject {
            id: 3,
            kind: AgentKind::Vehicle,
            state: AgentState { center: Pose::new(60.0, 0.0, 0.0), velocity: [0.0, 0.0] },
            length: 4.5,
            width: 2.0,
        };
        let eval = evaluate(&history(&expert, |_| vec![parked]), &scenario(expert.clone()), &V);
        assert_eq!(eval.scores.no_ego_at_fault_collisions, 0.0);
        assert_eq!(eval.details.at_fault_vehicle, 1);
        assert_eq!(eval.scores.time_to_collision_within_bound, 0.0);
        assert_eq!(eval.details.min_ttc_s, Some(0.0));
        assert_eq!(eval.score, 0.0);
    }

    #[test]
    fn empty_history_scores_zero() {
        let expert = drive(10, |t| Pose::new(8.0 * t, 0.0, 0.0), 8.0);
        let eval = evaluate(&SimulationHistory::default(), &scenario(expert), &V);
        assert_eq!(eval.score, 0.0);
        assert_eq!(eval.details.num_samples, 0);
    }
}
