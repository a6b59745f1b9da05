//! Everything on the road except the ego: reactive IDM vehicles and replayed log objects.
//!
//! [`AgentSimulation`] is what the closed loop drives: [`AgentMode::Reactive`] is nuPlan's
//! `idm_agents_observation` (vehicles seen at iteration 0 become [`idm::IdmAgents`],
//! pedestrians and static objects replay the log, bicycles are dropped);
//! [`AgentMode::NonReactive`] replays every logged object (nuPlan `box_observation`).

pub mod idm;
pub mod lane_change;
pub mod log_replay;
pub mod occupancy;

pub use idm::{AgentBehaviour, IdmAgents, IdmAgentsConfig, IdmLeader, IdmParams, IdmPolicy};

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
    /// Indices in `scenario.agents` of vehicles replayed although agents are reactive: those
    /// standing through the log under [`AgentBehaviour::Traffic`].
    replayed_vehicles: Vec<usize>,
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
        let replayed_vehicles = match (mode, cfg.behaviour) {
            (AgentMode::Reactive, AgentBehaviour::Traffic) => scenario
                .agents
                .iter()
                .enumerate()
                .filter(|(_, a)| a.kind == crate::state::AgentKind::Vehicle && idm::stands_through_log(a))
                .map(|(i, _)| i)
                .collect(),
            _ => vec![],
        };
        let mut sim = Self { idm: None, replayed_vehicles };
        if mode == AgentMode::Reactive {
            let open_loop = sim.open_loop(scenario, scenario.log_step(0));
            sim.idm = Some(IdmAgents::spawn(scenario, &open_loop, ego, vehicle, cfg));
        }
        sim
    }

    /// Objects replayed from the log at `step` while agents are reactive.
    fn open_loop(&self, scenario: &Scenario, step: usize) -> Vec<TrackedObject> {
        let mut objects = log_replay::open_loop_objects(scenario, step);
        objects.extend(self.replayed_vehicles.iter().filter_map(|&i| scenario.agents[i].object_at(step)));
        objects
    }

    /// [`AgentMode::Reactive`] when IDM agents were spawned, else [`AgentMode::NonReactive`].
    pub fn mode(&self) -> AgentMode {
        if self.idm.is_some() { AgentMode::Reactive } else { AgentMode::NonReactive }
    }

    /// The reactive vehicles; `None` in non-reactive mode.
    pub fn idm_agents(&self) -> Option<&IdmAgents> {
        self.idm.as_ref()
    }

    /// Objects observed at `iteration` (IDM agents first, then replayed objects, as nuPlan).
    pub fn observe(&self, scenario: &Scenario, iteration: usize) -> Vec<TrackedObject> {
        let step = scenario.log_step(iteration);
        match &self.idm {
            Some(idm) => {
                let mut objects = idm.objects();
                objects.extend(self.open_loop(scenario, step));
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
        if self.idm.is_some() {
            let step = scenario.log_step(next_iteration);
            let lights = scenario.lights_at(step);
            let open_loop = self.open_loop(scenario, step);
            let Some(idm) = &mut self.idm else { return };
            idm.step(&scenario.map, ego, vehicle, &lights, &open_loop, dt);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scenario::ScenarioType;
    use crate::state::AgentKind;

    /// Runs the agents of `scenario` for `steps` iterations with the expert's log as the ego and
    /// returns the observed objects then.
    fn run(scenario: &Scenario, behaviour: AgentBehaviour, steps: usize) -> Vec<TrackedObject> {
        let vp = VehicleParameters::PACIFICA;
        let cfg = IdmAgentsConfig { behaviour, ..Default::default() };
        let ego = |i: usize| scenario.ego[scenario.log_step(i)];
        let mut sim = AgentSimulation::new(scenario, AgentMode::Reactive, &ego(0), &vp, cfg);
        for i in 1..=steps {
            sim.step(scenario, &ego(i - 1), i, &vp, scenario.dt);
        }
        sim.observe(scenario, steps)
    }

    #[test]
    fn traffic_agents_keep_a_broken_down_vehicle_standing_where_nuplan_drives_it_off() {
        let sc = crate::scenarios::generate(ScenarioType::OvertakeBrokenDownVehicle, 1).unwrap();
        let t0 = sc.t0_index;
        let standing: Vec<_> = sc
            .agents
            .iter()
            .filter(|a| a.kind == AgentKind::Vehicle && idm::stands_through_log(a))
            .filter_map(|a| a.object_at(t0))
            .collect();
        assert!(!standing.is_empty());
        let moved = |objects: &[TrackedObject]| {
            standing
                .iter()
                .map(|s| {
                    objects
                        .iter()
                        .find(|o| o.id == s.id)
                        .map_or(f64::INFINITY, |o| o.state.center.distance_to(&s.state.center))
                })
                .fold(0.0, f64::max)
        };
        assert!(moved(&run(&sc, AgentBehaviour::Traffic, 50)) < 1e-9);
        assert!(moved(&run(&sc, AgentBehaviour::Nuplan, 50)) > 1.0);
    }

    #[test]
    fn traffic_drivers_change_lanes_and_nuplan_drivers_do_not() {
        let vp = VehicleParameters::PACIFICA;
        let changes = |behaviour: AgentBehaviour| {
            let mut total = 0;
            for seed in 1..=3 {
                let sc = crate::scenarios::generate(ScenarioType::NearMultipleVehicles, seed).unwrap();
                let cfg = IdmAgentsConfig { behaviour, ..Default::default() };
                let ego = |i: usize| sc.ego[sc.log_step(i)];
                let mut sim = AgentSimulation::new(&sc, AgentMode::Reactive, &ego(0), &vp, cfg);
                for i in 1..=sc.num_iterations {
                    sim.step(&sc, &ego(i - 1), i, &vp, sc.dt);
                }
                total += sim.idm_agents().map_or(0, |a| a.lane_changes());
            }
            total
        };
        assert_eq!(changes(AgentBehaviour::Nuplan), 0);
        assert!(changes(AgentBehaviour::Traffic) > 0);
    }

    #[test]
    fn traffic_drivers_differ_from_each_other_and_repeat_across_runs() {
        let base = IdmParams::default();
        let a = idm::driver_draw(base, 7);
        let b = idm::driver_draw(base, 8);
        assert_eq!(a, idm::driver_draw(base, 7));
        assert_ne!(a, b);
        for seed in 0..200 {
            let (p, factor, style) = idm::driver_draw(base, seed);
            assert!((0.0..=0.6).contains(&style.politeness) && (2.0..=4.0).contains(&style.safe_decel));
            assert_eq!(p.target_velocity, base.target_velocity * factor);
            assert!((0.85..=1.10).contains(&(p.target_velocity / base.target_velocity)));
            assert!((0.9..=2.0).contains(&p.headway_time) && (1.0..=3.0).contains(&p.min_gap_to_lead_agent));
            assert!((0.8..=1.6).contains(&p.accel_max) && (1.5..=3.0).contains(&p.decel_max));
        }
    }
}
