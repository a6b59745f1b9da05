//! Ego and agent states, and the ego vehicle's dimensions.

use crate::geometry::{OrientedBox, Pose};
use serde::{Deserialize, Serialize};

/// nuPlan's Chrysler Pacifica (`nuplan_vehicle_parameters.yaml`). Lengths in metres.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct VehicleParameters {
    pub width: f64,
    /// Rear axle to front bumper.
    pub front_length: f64,
    /// Rear axle to rear bumper.
    pub rear_length: f64,
    pub length: f64,
    pub wheel_base: f64,
    /// Rear axle to centre of gravity.
    pub cog_position_from_rear_axle: f64,
    pub height: f64,
}

impl VehicleParameters {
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

    pub fn center_from_rear_axle(&self, rear_axle: &Pose) -> Pose {
        rear_axle.forward(self.rear_axle_to_center())
    }

    pub fn rear_axle_from_center(&self, center: &Pose) -> Pose {
        center.forward(-self.rear_axle_to_center())
    }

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
    pub fn speed(&self) -> f64 {
        self.velocity[0].hypot(self.velocity[1])
    }

    pub fn center(&self, vehicle: &VehicleParameters) -> Pose {
        vehicle.center_from_rear_axle(&self.rear_axle)
    }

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

#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum AgentKind {
    Vehicle,
    Pedestrian,
    Bicycle,
    /// Static objects (nuPlan BARRIER, CZONE_SIGN, TRAFFIC_CONE, GENERIC_OBJECT).
    Barrier,
    TrafficCone,
    CzoneSign,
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

    pub fn is_static_object(self) -> bool {
        !self.is_agent()
    }
}

/// One agent's state at one step: box centre and global velocity.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct AgentState {
    pub center: Pose,
    /// Global-frame velocity (m/s).
    pub velocity: [f64; 2],
}

impl AgentState {
    pub fn speed(&self) -> f64 {
        self.velocity[0].hypot(self.velocity[1])
    }
}

/// An object the planner and metrics see at one step.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct TrackedObject {
    /// Track id, stable over the scenario.
    pub id: u32,
    pub kind: AgentKind,
    pub state: AgentState,
    pub length: f64,
    pub width: f64,
}

impl TrackedObject {
    pub fn footprint(&self) -> OrientedBox {
        OrientedBox::new(self.state.center, self.length, self.width)
    }

    pub fn speed(&self) -> f64 {
        self.state.speed()
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum SignalState {
    Green,
    Yellow,
    Red,
    #[default]
    Unknown,
}
