//! [`SceneFrame`]: the planner's observation at one tick.

use crate::dims::{self, *};
use crate::error::{Result, check_abs, check_count, check_one_hot, check_range, check_zero, flat};
use crate::limits::*;
use crate::text::FixedText;
use iceoryx2::prelude::ZeroCopySend;

/// Bits of [`SceneFrame::flags`].
pub mod scene_flags {
    /// A reference path was found; `reference_path_len > 0`.
    pub const HAS_REFERENCE_PATH: u32 = 1 << 0;
    /// The map gave no speed limit for some of the path or the ego's lane; a default was used.
    pub const SPEED_LIMIT_DEFAULTED: u32 = 1 << 1;
    /// The routing instruction did not fit and was cut after its last whole segment.
    pub const INSTRUCTION_TRUNCATED: u32 = 1 << 2;
    /// The frame was built with static-object rows: after the agents, `neighbor_agents_past`
    /// may hold the nearest static objects ahead (cones, barriers, signs), each with an
    /// all-zero type one-hot and zero velocity (see `dims::neighbor::is_static_row`). Frames
    /// without it hold agents only, as the reference does.
    pub const STATIC_OBJECT_ROWS: u32 = 1 << 3;
    /// Every defined bit; a flags word with any other bit set is rejected.
    pub const ALL: u32 = HAS_REFERENCE_PATH | SPEED_LIMIT_DEFAULTED | INSTRUCTION_TRUNCATED | STATIC_OBJECT_ROWS;
}

/// One point of the route reference path, in the ego frame of the scene.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend, bincode::Encode, bincode::Decode)]
#[type_name("AsyncDriverRoutePointV1")]
pub struct RoutePoint {
    /// Position x (m), ego frame.
    pub x: f32,
    /// Position y (m), ego frame.
    pub y: f32,
    /// Tangent heading (rad), ego frame, wrapped to (−π, π].
    pub heading: f32,
    /// Signed curvature (1/m), positive turning left.
    pub curvature: f32,
    /// Speed limit of the lane under this point (m/s).
    pub speed_limit: f32,
}

impl RoutePoint {
    /// All fields zero.
    pub const ZERO: RoutePoint = RoutePoint { x: 0.0, y: 0.0, heading: 0.0, curvature: 0.0, speed_limit: 0.0 };

    fn as_array(&self) -> [f32; 5] {
        [self.x, self.y, self.heading, self.curvature, self.speed_limit]
    }
}

/// The observation of one tick: GameFormer's vectorised scene (AsyncDriver fact sheet §1) plus
/// the route reference path, the ego's dynamic state and the routing instruction.
///
/// Frame: every tensor is in the ego frame of the current state: origin at the rear axle, x
/// forward, y left, headings counter-clockwise. Units are metres, radians, seconds, m/s, m/s².
/// Rows past a count are zero, as are rows the reference leaves zero (missing elements).
#[repr(C)]
#[derive(Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("AsyncDriverSceneFrameV1")]
pub struct SceneFrame {
    /// Sequence number of the publisher (stamped when published; 0 before).
    pub seq: u64,
    /// Scenario iteration (simulation tick) of the current state.
    pub tick: u64,
    /// Wall-clock publish time (µs since the UNIX epoch; 0 before publishing).
    pub timestamp_us: u64,
    /// Scenario time of the current state (µs since the log start).
    pub sim_time_us: u64,
    /// Rear-axle pose in the map frame [x (m), y (m), heading (rad)], so that a receiver can
    /// turn ego-frame answers back into map coordinates. Not an input of learned planners.
    pub ego_pose_global: [f64; 3],
    /// [`scene_flags`] bits.
    pub flags: u32,
    /// Valid rows of `neighbor_agents_past` (≤ [`MAX_NEIGHBORS`]).
    pub neighbor_count: u32,
    /// Valid rows of `map_lanes` (≤ [`MAX_LANES`]).
    pub lane_count: u32,
    /// Valid rows of `map_crosswalks` (≤ [`MAX_CROSSWALKS`]).
    pub crosswalk_count: u32,
    /// Valid rows of `route_lanes` (≤ [`MAX_ROUTE_LANES`]).
    pub route_lane_count: u32,
    /// Valid points of `reference_path` (≤ [`REFERENCE_PATH_POINTS`]).
    pub reference_path_len: u32,
    /// Rear-axle speed (m/s).
    pub ego_speed: f32,
    /// Rear-axle velocity [vx, vy] in the body frame (m/s).
    pub ego_velocity: [f32; 2],
    /// Rear-axle acceleration [ax, ay] in the body frame (m/s²).
    pub ego_acceleration: [f32; 2],
    /// Yaw rate (rad/s).
    pub ego_yaw_rate: f32,
    /// Front-wheel steering angle (rad).
    pub ego_steering_angle: f32,
    /// Speed limit of the ego's current lane (m/s).
    pub speed_limit: f32,
    /// (21, 7): ego history, oldest first, last row = current; channels [`dims::ego`].
    pub ego_agent_past: [[f32; EGO_CHANNELS]; EGO_PAST_STEPS],
    /// (20, 21, 11): nearest agents first; channels [`dims::neighbor`].
    pub neighbor_agents_past: [[[f32; NEIGHBOR_CHANNELS]; NEIGHBOR_PAST_STEPS]; MAX_NEIGHBORS],
    /// (40, 50, 7): lane and connector baselines, nearest first; channels [`dims::lane`].
    pub map_lanes: [[[f32; LANE_CHANNELS]; LANE_POINTS]; MAX_LANES],
    /// (5, 30, 3): crosswalk outlines (closed rings), nearest first; channels [`dims::polyline`].
    pub map_crosswalks: [[[f32; CROSSWALK_CHANNELS]; CROSSWALK_POINTS]; MAX_CROSSWALKS],
    /// (10, 50, 3): route lane baselines, nearest first; channels [`dims::polyline`].
    pub route_lanes: [[[f32; ROUTE_LANE_CHANNELS]; ROUTE_LANE_POINTS]; MAX_ROUTE_LANES],
    /// The route reference path, [`REFERENCE_PATH_STEP_M`] apart from the ego's projection on
    /// its lane onwards.
    pub reference_path: [RoutePoint; REFERENCE_PATH_POINTS],
    /// The rule-based routing instruction, e.g. "turn left in 12.3 meters. ".
    pub instruction: FixedText<INSTRUCTION_TEXT_BYTES>,
}

/// Size of a [`SceneFrame`] on the wire (bytes); a change of layout must change the version.
pub const SCENE_FRAME_BYTES: usize = 85_640;
const _: () = assert!(core::mem::size_of::<SceneFrame>() == SCENE_FRAME_BYTES);

impl SceneFrame {
    /// An all-zero frame (no agents, no map, no path, empty instruction).
    pub const fn zeroed() -> Self {
        Self {
            seq: 0,
            tick: 0,
            timestamp_us: 0,
            sim_time_us: 0,
            ego_pose_global: [0.0; 3],
            flags: 0,
            neighbor_count: 0,
            lane_count: 0,
            crosswalk_count: 0,
            route_lane_count: 0,
            reference_path_len: 0,
            ego_speed: 0.0,
            ego_velocity: [0.0; 2],
            ego_acceleration: [0.0; 2],
            ego_yaw_rate: 0.0,
            ego_steering_angle: 0.0,
            speed_limit: 0.0,
            ego_agent_past: [[0.0; EGO_CHANNELS]; EGO_PAST_STEPS],
            neighbor_agents_past: [[[0.0; NEIGHBOR_CHANNELS]; NEIGHBOR_PAST_STEPS]; MAX_NEIGHBORS],
            map_lanes: [[[0.0; LANE_CHANNELS]; LANE_POINTS]; MAX_LANES],
            map_crosswalks: [[[0.0; CROSSWALK_CHANNELS]; CROSSWALK_POINTS]; MAX_CROSSWALKS],
            route_lanes: [[[0.0; ROUTE_LANE_CHANNELS]; ROUTE_LANE_POINTS]; MAX_ROUTE_LANES],
            reference_path: [RoutePoint::ZERO; REFERENCE_PATH_POINTS],
            instruction: FixedText::zeroed(),
        }
    }

    /// A zeroed frame on the heap, for callers that keep frames around (85 KiB each).
    pub fn boxed_zeroed() -> Box<Self> {
        Box::new(Self::zeroed())
    }

    /// The valid part of the reference path.
    pub fn reference_path(&self) -> &[RoutePoint] {
        &self.reference_path[..(self.reference_path_len as usize).min(REFERENCE_PATH_POINTS)]
    }

    /// Whether the frame carries a route reference path ([`scene_flags::HAS_REFERENCE_PATH`]).
    pub fn has_reference_path(&self) -> bool {
        self.flags & scene_flags::HAS_REFERENCE_PATH != 0
    }

    /// The routing instruction text (checked UTF-8).
    pub fn instruction_text(&self) -> Result<&str> {
        self.instruction.as_str("instruction")
    }

    /// Checks the whole frame: counts within capacity, every value finite and plausible,
    /// one-hot channels one-hot, padding zero, the instruction valid UTF-8.
    pub fn validate(&self) -> Result<()> {
        if self.flags & !scene_flags::ALL != 0 {
            return Err(crate::ProtocolError::UnknownCode { field: "flags", value: self.flags });
        }
        check_count(self.neighbor_count, MAX_NEIGHBORS, "neighbor_count")?;
        check_count(self.lane_count, MAX_LANES, "lane_count")?;
        check_count(self.crosswalk_count, MAX_CROSSWALKS, "crosswalk_count")?;
        check_count(self.route_lane_count, MAX_ROUTE_LANES, "route_lane_count")?;
        check_count(self.reference_path_len, REFERENCE_PATH_POINTS, "reference_path_len")?;
        if self.has_reference_path() != (self.reference_path_len > 0) {
            return Err(crate::ProtocolError::UnknownCode { field: "flags", value: self.flags });
        }
        for (i, v) in self.ego_pose_global.iter().enumerate() {
            check_abs(*v, MAX_GLOBAL_COORD_M, || format!("ego_pose_global[{i}]"))?;
        }
        check_range(self.ego_speed as f64, 0.0, MAX_SPEED_MPS, || "ego_speed".into())?;
        for i in 0..2 {
            check_abs(self.ego_velocity[i] as f64, MAX_SPEED_MPS, || format!("ego_velocity[{i}]"))?;
            check_abs(self.ego_acceleration[i] as f64, MAX_ACCEL_MPS2, || format!("ego_acceleration[{i}]"))?;
        }
        check_abs(self.ego_yaw_rate as f64, MAX_YAW_RATE_RPS, || "ego_yaw_rate".into())?;
        check_abs(self.ego_steering_angle as f64, MAX_STEERING_RAD, || "ego_steering_angle".into())?;
        check_range(self.speed_limit as f64, 0.0, MAX_SPEED_MPS, || "speed_limit".into())?;

        for (t, row) in self.ego_agent_past.iter().enumerate() {
            let f = |c: usize| move || format!("ego_agent_past[{t}][{c}]");
            check_abs(row[ego::X] as f64, MAX_COORD_M, f(ego::X))?;
            check_abs(row[ego::Y] as f64, MAX_COORD_M, f(ego::Y))?;
            check_abs(row[ego::HEADING] as f64, MAX_WRAPPED_HEADING_RAD, f(ego::HEADING))?;
            for c in [ego::VX, ego::VY] {
                check_abs(row[c] as f64, MAX_SPEED_MPS, f(c))?;
            }
            for c in [ego::AX, ego::AY] {
                check_abs(row[c] as f64, MAX_ACCEL_MPS2, f(c))?;
            }
        }

        let static_rows = self.flags & scene_flags::STATIC_OBJECT_ROWS != 0;
        for (i, agent) in self.neighbor_agents_past.iter().enumerate() {
            if i >= self.neighbor_count as usize {
                check_zero(flat(agent), || format!("neighbor_agents_past[{i}]"))?;
                continue;
            }
            for (t, row) in agent.iter().enumerate() {
                let f = |c: usize| move || format!("neighbor_agents_past[{i}][{t}][{c}]");
                use dims::neighbor as n;
                check_abs(row[n::X] as f64, MAX_COORD_M, f(n::X))?;
                check_abs(row[n::Y] as f64, MAX_COORD_M, f(n::Y))?;
                check_abs(row[n::HEADING] as f64, MAX_WRAPPED_HEADING_RAD, f(n::HEADING))?;
                check_abs(row[n::VX] as f64, MAX_SPEED_MPS, f(n::VX))?;
                check_abs(row[n::VY] as f64, MAX_SPEED_MPS, f(n::VY))?;
                check_abs(row[n::YAW_RATE] as f64, MAX_YAW_RATE_RPS, f(n::YAW_RATE))?;
                check_range(row[n::LENGTH] as f64, 0.0, MAX_AGENT_SIZE_M, f(n::LENGTH))?;
                check_range(row[n::WIDTH] as f64, 0.0, MAX_AGENT_SIZE_M, f(n::WIDTH))?;
                let one_hot = &row[n::TYPE_ONE_HOT];
                // A static-object row (all-zero one-hot) is allowed only in frames that say
                // they hold them; it must then not move.
                if static_rows && one_hot.iter().all(|v| *v == 0.0) {
                    for c in [n::VX, n::VY, n::YAW_RATE] {
                        if row[c] != 0.0 {
                            return Err(crate::ProtocolError::OutOfRange {
                                field: f(c)(),
                                value: row[c] as f64,
                                min: 0.0,
                                max: 0.0,
                            });
                        }
                    }
                } else {
                    check_one_hot(one_hot, || format!("neighbor_agents_past[{i}][{t}][type]"))?;
                }
            }
        }

        for (i, el) in self.map_lanes.iter().enumerate() {
            if i >= self.lane_count as usize {
                check_zero(flat(el), || format!("map_lanes[{i}]"))?;
                continue;
            }
            for (p, pt) in el.iter().enumerate() {
                check_point(pt, "map_lanes", i, p)?;
                check_one_hot(&pt[lane::LIGHT_ONE_HOT], || format!("map_lanes[{i}][{p}][traffic_light]"))?;
            }
        }
        check_polyline_set(&self.map_crosswalks, self.crosswalk_count, "map_crosswalks")?;
        check_polyline_set(&self.route_lanes, self.route_lane_count, "route_lanes")?;

        for (k, pt) in self.reference_path.iter().enumerate() {
            if k >= self.reference_path_len as usize {
                check_zero(&pt.as_array(), || format!("reference_path[{k}]"))?;
                continue;
            }
            check_abs(pt.x as f64, MAX_COORD_M, || format!("reference_path[{k}].x"))?;
            check_abs(pt.y as f64, MAX_COORD_M, || format!("reference_path[{k}].y"))?;
            check_abs(pt.heading as f64, MAX_WRAPPED_HEADING_RAD, || format!("reference_path[{k}].heading"))?;
            check_abs(pt.curvature as f64, MAX_CURVATURE_PER_M, || format!("reference_path[{k}].curvature"))?;
            check_range(pt.speed_limit as f64, 0.0, MAX_SPEED_MPS, || format!("reference_path[{k}].speed_limit"))?;
        }
        self.instruction.validate("instruction")
    }
}

/// x, y within range and a wrapped heading: the first three channels of every map point.
fn check_point(pt: &[f32], name: &'static str, i: usize, p: usize) -> Result<()> {
    let f = |c: usize| move || format!("{name}[{i}][{p}][{c}]");
    check_abs(pt[polyline::X] as f64, MAX_COORD_M, f(polyline::X))?;
    check_abs(pt[polyline::Y] as f64, MAX_COORD_M, f(polyline::Y))?;
    check_abs(pt[polyline::HEADING] as f64, MAX_WRAPPED_HEADING_RAD, f(polyline::HEADING))
}

fn check_polyline_set<const P: usize, const C: usize>(
    set: &[[[f32; C]; P]],
    count: u32,
    name: &'static str,
) -> Result<()> {
    for (i, el) in set.iter().enumerate() {
        if i >= count as usize {
            check_zero(flat(el), || format!("{name}[{i}]"))?;
            continue;
        }
        for (p, pt) in el.iter().enumerate() {
            check_point(pt, name, i, p)?;
        }
    }
    Ok(())
}

// bincode by hand: the derived `Decode` builds every nested array on the stack and moves it up
// level by level, which overflows a 2 MiB thread stack in debug builds. These impls decode
// into one zeroed frame in place. The wire order is the field order, arrays row-major.
macro_rules! scene_scalars {
    ($m:ident, $f:expr, $x:expr) => {
        $m!($f.seq, $x);
        $m!($f.tick, $x);
        $m!($f.timestamp_us, $x);
        $m!($f.sim_time_us, $x);
        $m!($f.ego_pose_global, $x);
        $m!($f.flags, $x);
        $m!($f.neighbor_count, $x);
        $m!($f.lane_count, $x);
        $m!($f.crosswalk_count, $x);
        $m!($f.route_lane_count, $x);
        $m!($f.reference_path_len, $x);
        $m!($f.ego_speed, $x);
        $m!($f.ego_velocity, $x);
        $m!($f.ego_acceleration, $x);
        $m!($f.ego_yaw_rate, $x);
        $m!($f.ego_steering_angle, $x);
        $m!($f.speed_limit, $x);
    };
}

impl bincode::Encode for SceneFrame {
    fn encode<E: bincode::enc::Encoder>(&self, e: &mut E) -> Result<(), bincode::error::EncodeError> {
        macro_rules! enc {
            ($field:expr, $e:expr) => {
                bincode::Encode::encode(&$field, $e)?
            };
        }
        scene_scalars!(enc, self, e);
        let tensors: [&[f32]; 5] = [
            self.ego_agent_past.as_flattened(),
            self.neighbor_agents_past.as_flattened().as_flattened(),
            self.map_lanes.as_flattened().as_flattened(),
            self.map_crosswalks.as_flattened().as_flattened(),
            self.route_lanes.as_flattened().as_flattened(),
        ];
        for v in tensors.into_iter().flatten() {
            bincode::Encode::encode(v, e)?;
        }
        for p in &self.reference_path {
            bincode::Encode::encode(p, e)?;
        }
        bincode::Encode::encode(&self.instruction, e)
    }
}

impl<C> bincode::Decode<C> for SceneFrame {
    fn decode<D: bincode::de::Decoder<Context = C>>(d: &mut D) -> Result<Self, bincode::error::DecodeError> {
        let mut f = SceneFrame::zeroed();
        macro_rules! dec {
            ($field:expr, $d:expr) => {
                $field = bincode::Decode::decode($d)?
            };
        }
        scene_scalars!(dec, f, d);
        let tensors: [&mut [f32]; 5] = [
            f.ego_agent_past.as_flattened_mut(),
            f.neighbor_agents_past.as_flattened_mut().as_flattened_mut(),
            f.map_lanes.as_flattened_mut().as_flattened_mut(),
            f.map_crosswalks.as_flattened_mut().as_flattened_mut(),
            f.route_lanes.as_flattened_mut().as_flattened_mut(),
        ];
        for v in tensors.into_iter().flatten() {
            *v = bincode::Decode::decode(d)?;
        }
        for p in f.reference_path.iter_mut() {
            *p = bincode::Decode::decode(d)?;
        }
        f.instruction = bincode::Decode::decode(d)?;
        Ok(f)
    }
}

bincode::impl_borrow_decode!(SceneFrame);

impl core::fmt::Debug for SceneFrame {
    /// A summary: the tensors are far too large to print.
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.debug_struct("SceneFrame")
            .field("seq", &self.seq)
            .field("tick", &self.tick)
            .field("timestamp_us", &self.timestamp_us)
            .field("sim_time_us", &self.sim_time_us)
            .field("ego_pose_global", &self.ego_pose_global)
            .field("flags", &self.flags)
            .field("ego_speed", &self.ego_speed)
            .field("speed_limit", &self.speed_limit)
            .field("neighbor_count", &self.neighbor_count)
            .field("lane_count", &self.lane_count)
            .field("crosswalk_count", &self.crosswalk_count)
            .field("route_lane_count", &self.route_lane_count)
            .field("reference_path_len", &self.reference_path_len)
            .field("instruction", &self.instruction)
            .finish_non_exhaustive()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ProtocolError;

    /// A small valid frame: one neighbour, one lane, one point of path, an instruction.
    pub(crate) fn sample_frame() -> Box<SceneFrame> {
        let mut f = SceneFrame::boxed_zeroed();
        f.tick = 7;
        f.ego_speed = 5.0;
        f.ego_velocity = [5.0, 0.0];
        f.speed_limit = 13.4;
        f.ego_agent_past[EGO_PAST_STEPS - 1][ego::VX] = 5.0;
        f.neighbor_count = 1;
        for row in f.neighbor_agents_past[0].iter_mut() {
            row[neighbor::X] = 10.0;
            row[neighbor::LENGTH] = 4.5;
            row[neighbor::WIDTH] = 1.9;
            row[neighbor::IS_VEHICLE] = 1.0;
        }
        f.lane_count = 1;
        for (p, pt) in f.map_lanes[0].iter_mut().enumerate() {
            pt[lane::X] = p as f32;
            pt[lane::LIGHT_UNKNOWN] = 1.0;
        }
        f.reference_path_len = 1;
        f.flags = scene_flags::HAS_REFERENCE_PATH;
        f.reference_path[0].speed_limit = 13.4;
        f.instruction.set("go straight in 30.0 meters. ", "instruction").unwrap();
        f
    }

    #[test]
    fn zeroed_and_sample_frames_are_valid() {
        SceneFrame::zeroed().validate().unwrap();
        sample_frame().validate().unwrap();
    }

    #[test]
    fn static_object_rows_need_the_flag_and_must_not_move() {
        let mut f = sample_frame();
        for row in f.neighbor_agents_past[0].iter_mut() {
            row[neighbor::IS_VEHICLE] = 0.0;
        }
        assert!(neighbor::is_static_row(&f.neighbor_agents_past[0][EGO_PAST_STEPS - 1]));
        assert!(matches!(f.validate(), Err(ProtocolError::InvalidOneHot { .. })));
        f.flags |= scene_flags::STATIC_OBJECT_ROWS;
        f.validate().unwrap();
        f.neighbor_agents_past[0][4][neighbor::VX] = 0.5;
        assert!(
            matches!(f.validate(), Err(ProtocolError::OutOfRange { field, .. }) if field == "neighbor_agents_past[0][4][3]")
        );
        assert!(!neighbor::is_static_row(&[0.0; NEIGHBOR_CHANNELS]));
    }

    #[test]
    fn rejects_bad_content_naming_the_field() {
        let mut f = sample_frame();
        f.neighbor_agents_past[0][3][neighbor::VX] = f32::NAN;
        let e = f.validate().unwrap_err();
        assert!(matches!(&e, ProtocolError::NonFinite { field, .. } if field == "neighbor_agents_past[0][3][3]"));

        let mut f = sample_frame();
        f.map_lanes[0][10][lane::Y] = 1500.0;
        assert!(matches!(f.validate(), Err(ProtocolError::OutOfRange { field, .. }) if field == "map_lanes[0][10][1]"));

        let mut f = sample_frame();
        f.ego_speed = 61.0;
        assert!(matches!(f.validate(), Err(ProtocolError::OutOfRange { field, .. }) if field == "ego_speed"));

        let mut f = sample_frame();
        f.lane_count = 41;
        assert!(matches!(f.validate(), Err(ProtocolError::InvalidCount { field: "lane_count", .. })));

        let mut f = sample_frame();
        f.map_lanes[5][0][lane::X] = 1.0; // past lane_count
        assert!(matches!(f.validate(), Err(ProtocolError::PaddingNotZero { field }) if field == "map_lanes[5]"));

        let mut f = sample_frame();
        f.map_lanes[0][0][lane::LIGHT_RED] = 1.0; // two lights at once
        assert!(matches!(f.validate(), Err(ProtocolError::InvalidOneHot { .. })));

        let mut f = sample_frame();
        f.instruction.bytes[0] = 0xC3; // a lone UTF-8 lead byte
        f.instruction.bytes[1] = b'(';
        assert!(matches!(f.validate(), Err(ProtocolError::InvalidUtf8 { field: "instruction", .. })));

        let mut f = sample_frame();
        f.reference_path_len = 0; // flag says there is a path
        assert!(f.validate().is_err());
    }
}
