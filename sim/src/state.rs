//! Ego and agent states, and the ego vehicle's dimensions.

use crate::geometry::{OrientedBox, Pose};
use serde::{Deserialize, Serialize};

/// nuPlan's Chrysler Pacifica (`nuplan_vehicle_parameters.yaml`). Lengths in metres.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct VehicleParameters {
    /// Overall width (m).
    pub width: f64,
    /// Rear axle to front bumper.
    pub front_length: f64,
    /// Rear axle to rear bumper.
    pub rear_length: f64,
    /// Overall length, bumper to bumper (m): `front_length + rear_length`.
    pub length: f64,
    /// Rear axle to front axle (m); the kinematic bicycle's wheel base.
    pub wheel_base: f64,
    /// Rear axle to centre of gravity.
    pub cog_position_from_rear_axle: f64,
    /// Height (m).
    pub height: f64,
}

impl VehicleParameters {
    /// nuPlan's ego vehicle, the default wherever a scenario records no ego box.
    pub const PACIFICA: VehicleParameters = VehicleParameters {
        width: 2.297,
        front_length: 4.049,
        rear_length: 1.127,
        length: 5.176,
        wheel_base: 3.089,
        cog_position_from_rear_axle: 1.67,
        height: 1.777,
    };

    /// Rear axle to geometric centre: length/2 − rear_length (1.461 m for the Pacifica).
    pub fn rear_axle_to_center(&self) -> f64 {
        self.length / 2.0 - self.rear_length
    }

    /// Geometric-centre pose of the vehicle whose rear axle is at `rear_axle` (same heading).
    pub fn center_from_rear_axle(&self, rear_axle: &Pose) -> Pose {
        rear_axle.forward(self.rear_axle_to_center())
    }

    /// Rear-axle pose of the vehicle whose geometric centre is at `center`; inverse of
    /// [`VehicleParameters::center_from_rear_axle`].
    pub fn rear_axle_from_center(&self, center: &Pose) -> Pose {
        center.forward(-self.rear_axle_to_center())
    }

    /// Footprint box of the vehicle whose rear axle is at `rear_axle`.
    pub fn footprint(&self, rear_axle: &Pose) -> OrientedBox {
        OrientedBox::new(self.center_from_rear_axle(rear_axle), self.length, self.width)
    }

    /// A vehicle with a recorded box: the Pacifica's proportions (overhangs, wheel base, centre
    /// of gravity) scaled to `length`, and `width`. `None` unless the box is a plausible car or
    /// truck (length 2.5–20 m, width 1.2–3.5 m).
    pub fn with_box(length: f64, width: f64) -> Option<Self> {
        if !(2.5..=20.0).contains(&length) || !(1.2..=3.5).contains(&width) {
            return None;
        }
        let p = Self::PACIFICA;
        let k = length / p.length;
        Some(Self {
            width,
            front_length: p.front_length * k,
            rear_length: p.rear_length * k,
            length,
            wheel_base: p.wheel_base * k,
            cog_position_from_rear_axle: p.cog_position_from_rear_axle * k,
            height: p.height,
        })
    }
}

#[cfg(test)]
mod vehicle_tests {
    use super::*;

    #[test]
    fn a_recorded_box_scales_the_pacifica() {
        let v = VehicleParameters::with_box(4.6, 1.8).unwrap();
        assert_eq!((v.length, v.width), (4.6, 1.8));
        assert!((v.front_length + v.rear_length - v.length).abs() < 1e-9);
        let k = 4.6 / VehicleParameters::PACIFICA.length;
        assert!((v.rear_axle_to_center() - k * VehicleParameters::PACIFICA.rear_axle_to_center()).abs() < 1e-9);
        assert!((v.wheel_base - k * VehicleParameters::PACIFICA.wheel_base).abs() < 1e-9);
        for (l, w) in [(1.8, 1.7), (4.5, 0.5), (30.0, 2.5), (f64::NAN, 2.0)] {
            assert_eq!(VehicleParameters::with_box(l, w), None, "{l} × {w}");
        }
    }
}

impl Default for VehicleParameters {
    fn default() -> Self {
        Self::PACIFICA
    }
}

/// The ego's dynamic state at the rear axle (nuPlan `EgoState`).
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct EgoState {
    /// Time since the scenario's log start (s).
    pub time_s: f64,
    /// Rear-axle pose, global frame.
    pub rear_axle: Pose,
    /// Rear-axle velocity in the body frame (m/s); vy is 0 for the kinematic bicycle.
    pub velocity: [f64; 2],
    /// Rear-axle acceleration in the body frame (m/s²).
    pub acceleration: [f64; 2],
    /// Yaw rate (rad/s).
    pub angular_velocity: f64,
    /// Yaw acceleration (rad/s²).
    pub angular_acceleration: f64,
    /// Front tyre steering angle (rad).
    pub steering_angle: f64,
    /// Steering rate (rad/s).
    pub steering_rate: f64,
}

impl EgoState {
    /// Speed (m/s): norm of the body-frame rear-axle velocity.
    pub fn speed(&self) -> f64 {
        self.velocity[0].hypot(self.velocity[1])
    }

    /// Geometric-centre pose of `vehicle` in this state.
    pub fn center(&self, vehicle: &VehicleParameters) -> Pose {
        vehicle.center_from_rear_axle(&self.rear_axle)
    }

    /// Footprint box of `vehicle` in this state.
    pub fn footprint(&self, vehicle: &VehicleParameters) -> OrientedBox {
        vehicle.footprint(&self.rear_axle)
    }

    /// Centre-of-box velocity in the global frame (rigid body: v_c = v_r + ω × r).
    pub fn center_velocity_global(&self, vehicle: &VehicleParameters) -> [f64; 2] {
        let d = vehicle.rear_axle_to_center();
        let local = [self.velocity[0], self.velocity[1] + self.angular_velocity * d];
        self.rear_axle.vector_to_global(local)
    }
}

/// Object class, nuPlan's `TrackedObjectType` without `EGO`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum AgentKind {
    /// Cars, trucks and buses (nuPlan VEHICLE).
    Vehicle,
    /// nuPlan PEDESTRIAN.
    Pedestrian,
    /// Cyclists (nuPlan BICYCLE).
    Bicycle,
    /// Barriers (nuPlan BARRIER); static, as are the kinds below.
    Barrier,
    /// nuPlan TRAFFIC_CONE; static.
    TrafficCone,
    /// Construction-zone sign (nuPlan CZONE_SIGN); static.
    CzoneSign,
    /// Any other object (nuPlan GENERIC_OBJECT); static.
    GenericObject,
}

impl AgentKind {
    /// nuPlan "agents" (vs static objects).
    pub fn is_agent(self) -> bool {
        matches!(self, AgentKind::Vehicle | AgentKind::Pedestrian | AgentKind::Bicycle)
    }

    /// Vulnerable road users.
    pub fn is_vru(self) -> bool {
        matches!(self, AgentKind::Pedestrian | AgentKind::Bicycle)
    }

    /// Static objects: every kind that is not an agent (barriers, cones, signs, generic objects).
    pub fn is_static_object(self) -> bool {
        !self.is_agent()
    }
}

/// One agent's state at one step: box centre and global velocity.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct AgentState {
    /// Box-centre pose, global frame.
    pub center: Pose,
    /// Global-frame velocity (m/s).
    pub velocity: [f64; 2],
}

impl AgentState {
    /// Speed (m/s): norm of the global velocity.
    pub fn speed(&self) -> f64 {
        self.velocity[0].hypot(self.velocity[1])
    }
}

/// An object the planner and metrics see at one step.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct TrackedObject {
    /// Track id, stable over the scenario.
    pub id: u32,
    /// Object class.
    pub kind: AgentKind,
    /// Box-centre pose and velocity at this step.
    pub state: AgentState,
    /// Box extent along the heading (m).
    pub length: f64,
    /// Box extent across the heading (m).
    pub width: f64,
}

impl TrackedObject {
    /// Footprint box at this step.
    pub fn footprint(&self) -> OrientedBox {
        OrientedBox::new(self.state.center, self.length, self.width)
    }

    /// Speed (m/s).
    pub fn speed(&self) -> f64 {
        self.state.speed()
    }
}

/// Traffic-light state of one lane connector (nuPlan `TrafficLightStatusType`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum SignalState {
    /// Go.
    Green,
    /// Amber: the light is about to turn red.
    Yellow,
    /// Stop; the state that the red-light-running metric checks.
    Red,
    /// No information: the default where a connector has no record at a step.
    #[default]
    Unknown,
}
