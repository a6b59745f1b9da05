//! Every fixed dimension of the wire messages, defined once.
//!
//! Tensor shapes follow GameFormer's vectorised scene (AsyncDriver fact sheet §1.1); the channel
//! index modules name each channel so that no consumer indexes with bare numbers.

/// Sample period of the closed loop and of every time series in the messages (s).
pub const STEP_S: f64 = 0.1;

/// Ego history frames: 20 past samples over 2 s plus the current one.
pub const EGO_PAST_STEPS: usize = 21;
/// Channels of `ego_agent_past`, see [`ego`].
pub const EGO_CHANNELS: usize = 7;

/// Neighbouring agents kept (nearest first).
pub const MAX_NEIGHBORS: usize = 20;
/// History frames per neighbour (same time grid as the ego's).
pub const NEIGHBOR_PAST_STEPS: usize = EGO_PAST_STEPS;
/// Channels of `neighbor_agents_past`, see [`neighbor`].
pub const NEIGHBOR_CHANNELS: usize = 11;

/// Lane and lane-connector baselines kept (nearest first).
pub const MAX_LANES: usize = 40;
/// Points per lane after resampling.
pub const LANE_POINTS: usize = 50;
/// Channels of `map_lanes`, see [`lane`].
pub const LANE_CHANNELS: usize = 7;

/// Crosswalk outlines kept (nearest first).
pub const MAX_CROSSWALKS: usize = 5;
/// Points per crosswalk outline after resampling.
pub const CROSSWALK_POINTS: usize = 30;
/// Channels of `map_crosswalks` (x, y, heading), see [`polyline`].
pub const CROSSWALK_CHANNELS: usize = 3;

/// Route lanes kept (nearest first).
pub const MAX_ROUTE_LANES: usize = 10;
/// Points per route lane after resampling.
pub const ROUTE_LANE_POINTS: usize = 50;
/// Channels of `route_lanes` (x, y, heading), see [`polyline`].
pub const ROUTE_LANE_CHANNELS: usize = 3;

/// Points of the route reference path carried in a scene.
///
/// 120 points spaced [`REFERENCE_PATH_STEP_M`] apart cover 119 m ahead of the ego's projection
/// on its lane: the reference planner searches 120 m of route (fact sheet §4.3), and at 1 m the
/// path costs 2.4 KiB instead of the reference's 1200 rows at 0.1 m. Consumers that need a finer
/// path interpolate.
pub const REFERENCE_PATH_POINTS: usize = 120;
/// Arc-length spacing of the reference path points (m).
pub const REFERENCE_PATH_STEP_M: f64 = 1.0;

/// Capacity of the routing instruction text (UTF-8 bytes). A run-time instruction covers 30 m
/// of path, which in practice is one to three segments of about 27 bytes each.
pub const INSTRUCTION_TEXT_BYTES: usize = 256;

/// Poses of a planned trajectory: 8 s at [`STEP_S`].
pub const PLAN_POSES: usize = 80;

/// Width of the LLM instruction feature (the feature adapter's output).
pub const FEATURE_DIM: usize = 256;

/// Capacity of an operator command's free text (UTF-8 bytes): one or two spoken sentences.
pub const COMMAND_TEXT_BYTES: usize = 256;

/// Capacity of the instruction text an LLM feature was computed with (UTF-8 bytes): the
/// routing instruction plus the operator's words.
pub const FEATURE_INSTRUCTION_TEXT_BYTES: usize = 512;

/// Capacity of the model name carried with a feature (UTF-8 bytes); the fingerprint is the
/// exact identity, the name is for people.
pub const MODEL_NAME_BYTES: usize = 60;

/// Capacity of the free-text error field of a health message (UTF-8 bytes).
pub const HEALTH_TEXT_BYTES: usize = 128;

/// Channel indices of `ego_agent_past` rows. Velocities and accelerations are the rear axle's in
/// the body frame of each sample (not rotated into the current frame), as in the reference.
pub mod ego {
    /// Rear-axle x in the current ego frame (m).
    pub const X: usize = 0;
    /// Rear-axle y in the current ego frame (m).
    pub const Y: usize = 1;
    /// Heading in the current ego frame (rad).
    pub const HEADING: usize = 2;
    /// Longitudinal velocity in the sample's body frame (m/s).
    pub const VX: usize = 3;
    /// Lateral velocity in the sample's body frame (m/s).
    pub const VY: usize = 4;
    /// Longitudinal acceleration in the sample's body frame (m/s²).
    pub const AX: usize = 5;
    /// Lateral acceleration in the sample's body frame (m/s²).
    pub const AY: usize = 6;
}

/// Channel indices of `neighbor_agents_past` rows (nuPlan's `AgentFeatureIndex` order plus the
/// type one-hot). Velocities are rotated into the current ego frame.
pub mod neighbor {
    /// Box-centre x in the current ego frame (m).
    pub const X: usize = 0;
    /// Box-centre y in the current ego frame (m).
    pub const Y: usize = 1;
    /// Heading in the current ego frame (rad).
    pub const HEADING: usize = 2;
    /// Velocity x in the current ego frame (m/s).
    pub const VX: usize = 3;
    /// Velocity y in the current ego frame (m/s).
    pub const VY: usize = 4;
    /// Yaw rate (rad/s).
    pub const YAW_RATE: usize = 5;
    /// Box length (m).
    pub const LENGTH: usize = 6;
    /// Box width (m).
    pub const WIDTH: usize = 7;
    /// 1 for a vehicle, else 0.
    pub const IS_VEHICLE: usize = 8;
    /// 1 for a pedestrian, else 0.
    pub const IS_PEDESTRIAN: usize = 9;
    /// 1 for a bicycle, else 0.
    pub const IS_BICYCLE: usize = 10;
    /// The type one-hot block.
    pub const TYPE_ONE_HOT: core::ops::Range<usize> = IS_VEHICLE..IS_BICYCLE + 1;

    /// Whether an observed row (`state` is its current frame) is a static object: an all-zero
    /// type one-hot. Only frames flagged `scene_flags::STATIC_OBJECT_ROWS` hold such rows;
    /// an all-zero row (not observed) is not one.
    pub fn is_static_row(state: &[f32; super::NEIGHBOR_CHANNELS]) -> bool {
        state[TYPE_ONE_HOT].iter().all(|v| *v == 0.0) && state.iter().any(|v| *v != 0.0)
    }
}

/// Channel indices of `map_lanes` points. The traffic-light one-hot is nuPlan's
/// `TrafficLightStatusType` order [green, yellow, red, unknown].
pub mod lane {
    /// Point x in the current ego frame (m).
    pub const X: usize = 0;
    /// Point y in the current ego frame (m).
    pub const Y: usize = 1;
    /// Direction of travel at the point, in the current ego frame (rad).
    pub const HEADING: usize = 2;
    /// 1 when the lane's light is green.
    pub const LIGHT_GREEN: usize = 3;
    /// 1 when the lane's light is yellow.
    pub const LIGHT_YELLOW: usize = 4;
    /// 1 when the lane's light is red.
    pub const LIGHT_RED: usize = 5;
    /// 1 when the light is unknown or the lane has none.
    pub const LIGHT_UNKNOWN: usize = 6;
    /// The traffic-light one-hot block.
    pub const LIGHT_ONE_HOT: core::ops::Range<usize> = LIGHT_GREEN..LIGHT_UNKNOWN + 1;
}

/// Channel indices of crosswalk and route-lane points.
pub mod polyline {
    /// Point x in the current ego frame (m).
    pub const X: usize = 0;
    /// Point y in the current ego frame (m).
    pub const Y: usize = 1;
    /// Direction of the polyline at the point, in the current ego frame (rad).
    pub const HEADING: usize = 2;
}
