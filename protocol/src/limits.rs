//! Plausibility bounds used by every `validate()`. A value outside them is a bug or garbage,
//! not an unusual driving situation.

/// Largest |x| or |y| of anything expressed in the ego frame (m).
pub const MAX_COORD_M: f64 = 1000.0;
/// Largest |x| or |y| of a global (map-frame) pose (m); generous for UTM-like frames.
pub const MAX_GLOBAL_COORD_M: f64 = 1.0e8;
/// Largest speed or velocity component (m/s); about 216 km/h.
pub const MAX_SPEED_MPS: f64 = 60.0;
/// Largest acceleration component (m/s²); far above any vehicle, below numerical blow-ups.
pub const MAX_ACCEL_MPS2: f64 = 100.0;
/// Largest |yaw rate| (rad/s). Finite differences of noisy pedestrian headings over 0.2 s can
/// reach 2π / 0.2 ≈ 31 rad/s after unwrapping, so the bound sits above that.
pub const MAX_YAW_RATE_RPS: f64 = 50.0;
/// Largest |heading| of a wrapped angle (rad); the slack absorbs f32 rounding of π.
pub const MAX_WRAPPED_HEADING_RAD: f64 = std::f64::consts::PI + 1e-3;
/// Largest |heading| of a planned pose (rad): plans may be unwrapped, but 8 s of driving never
/// turns a full circle.
pub const MAX_PLAN_HEADING_RAD: f64 = 2.0 * std::f64::consts::PI;
/// Largest |steering angle| (rad).
pub const MAX_STEERING_RAD: f64 = std::f64::consts::FRAC_PI_2;
/// Largest agent length or width (m).
pub const MAX_AGENT_SIZE_M: f64 = 50.0;
/// Largest |curvature| of a reference path (1/m): a 0.2 m radius.
pub const MAX_CURVATURE_PER_M: f64 = 5.0;
/// Largest |value| of an instruction feature element.
pub const MAX_FEATURE_ABS: f64 = 1.0e4;
/// Largest distance of an operator command (m).
pub const MAX_COMMAND_DISTANCE_M: f64 = 1000.0;
/// Longest time-to-live of an operator command (s); 0 means "until replaced".
pub const MAX_COMMAND_TTL_S: f64 = 3600.0;
/// Highest `set-speed` target accepted (m/s, 144 km/h).
pub const MAX_COMMAND_SPEED_MPS: f64 = 40.0;
