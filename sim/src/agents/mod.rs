//! Everything on the road except the ego: reactive IDM vehicles and replayed log objects.
//!
//! [`AgentSimulation`] is what the closed loop drives: [`AgentMode::Reactive`] is nuPlan's
//! `idm_agents_observation` (vehicles seen at iteration 0 become [`idm::IdmAgents`],
//! pedestrians and static objects replay the log, bicycles are dropped);
//! [`AgentMode::NonReactive`] replays every logged object (nuPlan `box_observation`).

pub mod idm;
pub mod log_replay;
pub mod occupancy;

pub use idm::{IdmAgents, IdmAgentsConfig, IdmLeader, IdmParams, IdmPolicy};

use crate::scenario::Scenario;
use crate::state::{EgoState, TrackedObject, VehicleParameters};

/// How the other road users behave.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum AgentMode {
    /// IDM vehicles reacting to the ego (nuPlan closed loop, reactive agents).
    #[default]
    Reactive,
    /// Everything replays the log (nuPlan closed loop, non-reactive agents).
    NonReactive,
}

/// The non-ego part of one closed-loop run.
#[derive(Debug, Clone)]
pub struct AgentSimulation {
    idm: Option<IdmAgents>,
}

impl AgentSimulation {
    /// Sets the agents up at iteration 0; `ego` is the ego state at iteration 0.
    pub fn new(
        scenario: &Scenario,
        mode: AgentMode,
        ego: &EgoState,
        vehicle: &VehicleParameters,
        cfg: IdmAgentsConfig,
    ) -> Self {
        let idm = match mode {
            AgentMode::Reactive => {
                let open_loop = log_replay::open_loop_objects(scenario, scenario.log_step(0));
                Some(IdmAgents::spawn(scenario, &open_loop, ego, vehicle, cfg))
            }
            AgentMode::NonReactive => None,
        };
        Self { idm }
    }

    pub fn mode(&self) -> AgentMode {
        if self.idm.is_some() { AgentMode::Reactive } else { AgentMode::NonReactive }
    }

    pub fn idm_agents(&self) -> Option<&IdmAgents> {
        self.idm.as_ref()
    }

    /// Objects observed at `iteration` (IDM agents first, then replayed objects, as nuPlan).
    pub fn observe(&self, scenario: &Scenario, iteration: usize) -> Vec<TrackedObject> {
        let step = scenario.log_step(iteration);
        match &self.idm {
            Some(idm) => {
                let mut objects = idm.objects();
                objects.extend(log_replay::open_loop_objects(scenario, step));
                objects
            }
            None => scenario.objects_at(step),
        }
    }

    /// Moves the agents from `next_iteration − 1` to `next_iteration`; `ego` is the ego state at
    /// the earlier iteration (nuPlan updates observations from the pre-propagation ego).
    pub fn step(
        &mut self,
        scenario: &Scenario,
        ego: &EgoState,
        next_iteration: usize,
        vehicle: &VehicleParameters,
        dt: f64,
    ) {
        if let Some(idm) = &mut self.idm {
            let step = scenario.log_step(next_iteration);
            let lights = scenario.lights_at(step);
            let open_loop = log_replay::open_loop_objects(scenario, step);
            idm.step(&scenario.map, ego, vehicle, &lights, &open_loop, dt);
        }
    }
}
