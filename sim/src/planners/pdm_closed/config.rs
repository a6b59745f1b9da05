//! Every number PDM-Closed uses, with its unit. `Default` gives the published configuration
//! (fact sheet §7, `pdm_closed_planner.yaml` and the constants of tuplan_garage's PDM rooms).

use serde::{Deserialize, Serialize};

/// Time grid of proposals and of the output trajectory (both share one interval).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct SamplingConfig {
    /// Poses of the returned trajectory after the current state (80 ⇒ 8 s).
    pub trajectory_num_poses: usize,
    /// Poses of each proposal after the current state (40 ⇒ 4 s).
    pub proposal_num_poses: usize,
    /// Interval between poses (s).
    pub interval_s: f64,
}

impl Default for SamplingConfig {
    fn default() -> Self {
        Self { trajectory_num_poses: 80, proposal_num_poses: 40, interval_s: 0.1 }
    }
}

/// Longitudinal policies: one IDM per speed-limit fraction.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct IdmConfig {
    /// Target speed base when the current lane has no speed limit (m/s).
    pub fallback_target_velocity: f64,
    /// Fractions of the lane speed limit used as target speeds (one policy each).
    pub speed_limit_fractions: Vec<f64>,
    /// Minimum gap to the leader (m).
    pub min_gap_to_lead_agent: f64,
    /// Desired time headway (s).
    pub headway_time: f64,
    /// Maximum acceleration (m/s²).
    pub accel_max: f64,
    /// Comfortable deceleration, positive (m/s²).
    pub decel_max: f64,
    /// Free-road exponent δ of the IDM.
    pub acceleration_exponent: f64,
    /// Smallest target speed used, so that a zero speed limit cannot divide by zero (m/s).
    pub min_target_velocity: f64,
}

impl Default for IdmConfig {
    fn default() -> Self {
        Self {
            fallback_target_velocity: 15.0,
            speed_limit_fractions: vec![0.2, 0.4, 0.6, 0.8, 1.0],
            min_gap_to_lead_agent: 1.0,
            headway_time: 1.5,
            accel_max: 1.5,
            decel_max: 3.0,
            acceleration_exponent: 10.0,
            min_target_velocity: 1e-3,
        }
    }
}

/// Route correction at iteration 0 (`route_utils.py`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct RouteConfig {
    /// Radius around the rear axle for current-roadblock candidates (m).
    pub candidate_radius: f64,
    /// Maximum heading error of a candidate lane (rad).
    pub heading_error_thresh: f64,
    /// Maximum distance from the rear axle to a candidate lane's baseline vertex (m).
    pub displacement_error_thresh: f64,
    /// Depth of the backward roadblock search (roadblocks).
    pub search_depth_backward: usize,
    /// Depth of the forward roadblock search (roadblocks).
    pub search_depth_forward: usize,
    /// Overlap area above which a repeated connector counts as a route loop (m²).
    pub loop_overlap_area: f64,
    /// Roadblocks ahead of the current one that the centerline Dijkstra search may reach.
    pub centerline_search_depth: usize,
}

impl Default for RouteConfig {
    fn default() -> Self {
        Self {
            candidate_radius: 1.0,
            heading_error_thresh: std::f64::consts::FRAC_PI_4,
            displacement_error_thresh: 3.0,
            search_depth_backward: 15,
            search_depth_forward: 30,
            loop_overlap_area: 1.0,
            centerline_search_depth: 30,
        }
    }
}

/// Forecast of the surroundings (`pdm_observation.py`, `pdm_object_manager.py`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ObservationConfig {
    /// Objects farther than this from the ego centre are ignored (m); also the drivable-map
    /// radius unless `drivable_radius` is set.
    pub map_radius: f64,
    /// Radius of the drivable-area map (m); `None`: `map_radius`, as in the reference.
    #[serde(default)]
    pub drivable_radius: Option<f64>,
    /// Forecast steps per occupancy map (2 ⇒ one map per 0.2 s).
    pub sample_resolution: usize,
    /// Most vehicles forecast, nearest to the ego centre first.
    pub max_vehicles: usize,
    /// Most pedestrians forecast, nearest first.
    pub max_pedestrians: usize,
    /// Most bicycles forecast, nearest first.
    pub max_bicycles: usize,
    /// Most static objects (every kind that is not an agent) forecast, nearest first.
    pub max_static_objects: usize,
}

impl Default for ObservationConfig {
    fn default() -> Self {
        Self {
            map_radius: 50.0,
            drivable_radius: None,
            sample_resolution: 2,
            max_vehicles: 50,
            max_pedestrians: 25,
            max_bicycles: 10,
            max_static_objects: 50,
        }
    }
}

/// Proposal generation (`abstract_pdm_closed_planner.py`, `pdm_generator.py`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ProposalConfig {
    /// Lateral offsets of the extra paths from the centerline (m, positive = left).
    pub lateral_offsets: Vec<f64>,
    /// The leader is searched again every this many steps.
    pub leading_agent_update_rate: usize,
    /// The longitudinal IDM policies, one per speed-limit fraction.
    pub idm: IdmConfig,
}

impl Default for ProposalConfig {
    fn default() -> Self {
        Self { lateral_offsets: vec![-1.0, 1.0], leading_agent_update_rate: 2, idm: IdmConfig::default() }
    }
}

/// nuPlan's comfort bounds as the PDM scorer applies them (strict inequalities).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ComfortConfig {
    /// Lower longitudinal acceleration bound (m/s², negative).
    pub min_lon_accel: f64,
    /// Upper longitudinal acceleration bound (m/s²).
    pub max_lon_accel: f64,
    /// |lateral acceleration| bound (m/s²).
    pub max_abs_lat_accel: f64,
    /// |jerk magnitude| bound (m/s³).
    pub max_abs_mag_jerk: f64,
    /// |longitudinal jerk| bound (m/s³).
    pub max_abs_lon_jerk: f64,
    /// |yaw acceleration| bound (rad/s²).
    pub max_abs_yaw_accel: f64,
    /// |yaw rate| bound (rad/s).
    pub max_abs_yaw_rate: f64,
    /// Savitzky–Golay window for accelerations that feed the jerk (samples).
    pub accel_window_for_jerk: usize,
    /// Savitzky–Golay window of the yaw derivatives (samples).
    pub yaw_window: usize,
    /// Decimal places signals are rounded to, as nuPlan does.
    pub decimals: i32,
}

impl Default for ComfortConfig {
    fn default() -> Self {
        Self {
            min_lon_accel: -4.05,
            max_lon_accel: 2.40,
            max_abs_lat_accel: 4.89,
            max_abs_mag_jerk: 8.37,
            max_abs_lon_jerk: 4.13,
            max_abs_yaw_accel: 1.93,
            max_abs_yaw_rate: 0.95,
            accel_window_for_jerk: 8,
            yaw_window: 5,
            decimals: 8,
        }
    }
}

/// The PDM scorer (`pdm_scorer.py`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ScorerConfig {
    /// Weight of the normalised progress.
    pub weight_progress: f64,
    /// Weight of the time-to-collision term.
    pub weight_ttc: f64,
    /// Weight of comfort.
    pub weight_comfortable: f64,
    /// Oncoming-lane distance below which driving direction scores 1 (m).
    pub driving_direction_compliance_threshold: f64,
    /// Oncoming-lane distance below which driving direction scores 0.5 (m).
    pub driving_direction_violation_threshold: f64,
    /// Ego speeds below this are skipped by the TTC check (m/s).
    pub ttc_stopped_speed_threshold: f64,
    /// Speeds at or below this count as stopped when classifying collisions (m/s).
    pub collision_stopped_speed_threshold: f64,
    /// If the best raw progress is at most this, progress is not normalised (m).
    pub progress_distance_threshold: f64,
    /// Steps ahead at which the TTC projection is checked (×interval: 0, 0.3, 0.6, 0.9 s).
    pub ttc_future_steps: Vec<usize>,
    /// Angle below which a track counts as ahead of the ego (deg).
    pub ahead_angle_deg: f64,
    /// Angle above which a track counts as behind the ego (deg).
    pub behind_angle_deg: f64,
    /// Score of the collision term after an at-fault hit of a static object.
    pub static_object_collision_score: f64,
    /// Bounds of the comfort term.
    pub comfort: ComfortConfig,
}

impl Default for ScorerConfig {
    fn default() -> Self {
        Self {
            weight_progress: 5.0,
            weight_ttc: 5.0,
            weight_comfortable: 2.0,
            driving_direction_compliance_threshold: 2.0,
            driving_direction_violation_threshold: 6.0,
            ttc_stopped_speed_threshold: 5e-3,
            collision_stopped_speed_threshold: 5e-2,
            progress_distance_threshold: 0.1,
            ttc_future_steps: vec![0, 3, 6, 9],
            ahead_angle_deg: 30.0,
            behind_angle_deg: 150.0,
            static_object_collision_score: 0.5,
            comfort: ComfortConfig::default(),
        }
    }
}

/// Emergency brake (`pdm_emergency_brake.py`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct EmergencyBrakeConfig {
    /// Brake when the best proposal's time to an at-fault collision is at most this (s).
    pub time_to_infraction_threshold: f64,
    /// ... and the ego is not faster than this (m/s).
    pub max_ego_speed: f64,
    /// Upper bound of the braking command (m/s²).
    pub max_long_accel: f64,
    /// Lower bound of the braking command (m/s², negative).
    pub min_long_accel: f64,
    /// Speed above which the proportional braking branch is used (m/s).
    pub moving_speed_threshold: f64,
    /// Gain of the moving branch, a P controller on velocity (1/s).
    pub moving_kp: f64,
    /// Gain on velocity of the stopping branch, a PD controller (1/s).
    pub stopping_kp: f64,
    /// Gain on acceleration of the stopping branch (dimensionless).
    pub stopping_kd: f64,
    /// Factor applied to the corrected speed in the moving branch (PDM's 11/10).
    pub moving_velocity_factor: f64,
}

impl Default for EmergencyBrakeConfig {
    fn default() -> Self {
        Self {
            time_to_infraction_threshold: 2.0,
            max_ego_speed: 5.0,
            max_long_accel: 2.40,
            min_long_accel: -4.05,
            moving_speed_threshold: 0.2,
            moving_kp: 10.0,
            stopping_kp: 4.0,
            stopping_kd: 1.0,
            moving_velocity_factor: 1.1,
        }
    }
}

/// Full PDM-Closed configuration.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct PdmConfig {
    /// Time grid of the proposals and of the returned trajectory.
    pub sampling: SamplingConfig,
    /// Route correction and centerline search.
    pub route: RouteConfig,
    /// Object forecast and drivable-area radius.
    pub observation: ObservationConfig,
    /// Lateral paths and IDM policies of the proposals.
    pub proposal: ProposalConfig,
    /// Weights and thresholds of the proposal scorer.
    pub scorer: ScorerConfig,
    /// When and how the emergency brake replaces the winner.
    pub emergency_brake: EmergencyBrakeConfig,
}

impl PdmConfig {
    /// Number of proposals: (centerline + offsets) × longitudinal policies.
    pub fn num_proposals(&self) -> usize {
        (1 + self.proposal.lateral_offsets.len()) * self.proposal.idm.speed_limit_fractions.len()
    }

    /// Forecast horizon in steps: the trajectory horizon, or the proposal horizon plus 1 s for the
    /// TTC projection, whichever is longer (PDM: max(40 + 10, 80) = 80).
    pub fn observation_steps(&self) -> usize {
        let s = &self.sampling;
        let one_second = (1.0 / s.interval_s).round() as usize;
        (s.proposal_num_poses + one_second).max(s.trajectory_num_poses)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_match_fact_sheet() {
        let c = PdmConfig::default();
        assert_eq!(c.num_proposals(), 15);
        assert_eq!(c.observation_steps(), 80);
        assert_eq!(c.scorer.weight_progress + c.scorer.weight_ttc + c.scorer.weight_comfortable, 12.0);
    }
}
