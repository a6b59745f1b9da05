//! Every reader of outside input, as a fuzz target.

mod commands;
mod importers;
mod protocol;
mod scenario;
mod weights;

use asyncdriver_protocol::SceneFrame;
use asyncdriver_sim::command::ScenarioCommand;
use asyncdriver_sim::observation::{ObservationBuilder, ObservationConfig};
use asyncdriver_sim::planner::PlannerInput;
use asyncdriver_sim::scenario::{Scenario, ScenarioType};
use asyncdriver_sim::scenarios::{self, T0_INDEX};
use asyncdriver_sim::state::{TrackedObject, VehicleParameters};

use crate::run::Target;

/// All targets, in the order the report lists them.
pub fn all() -> Vec<Target> {
    vec![
        protocol::RECORDS,
        commands::CTL_ARGS,
        commands::DAEMON_COMMANDS,
        weights::GGUF,
        weights::SAFETENSORS,
        scenario::SCENARIO_FILES,
        importers::COMMONROAD,
        importers::GPUDRIVE,
        importers::SCENARIONET,
        importers::WAYMO,
        importers::AV2,
    ]
}

/// A generated scenario the seeds are cut from (a left turn at a signalised junction: lanes,
/// connectors, lights and agents).
pub(crate) fn seed_scenario() -> Result<Scenario, String> {
    scenarios::generate(ScenarioType::StartingLeftTurn, 11).map_err(|e| e.to_string())
}

/// The scene frames the simulator sends for `sc` at the given log steps.
pub(crate) fn frames(sc: &Scenario, steps: &[usize], commands: &[ScenarioCommand]) -> Vec<Box<SceneFrame>> {
    let builder = ObservationBuilder::new(&sc.map, &sc.route_roadblocks, ObservationConfig::simulation());
    let objects: Vec<Vec<TrackedObject>> = (0..sc.log_len()).map(|s| sc.objects_at(s)).collect();
    steps
        .iter()
        .filter(|&&s| s < sc.log_len())
        .map(|&step| {
            let first = step.saturating_sub(T0_INDEX);
            let lights = sc.lights_at(step);
            let input = PlannerInput {
                iteration: step.saturating_sub(sc.t0_index),
                ego_history: &sc.ego[first..=step],
                object_history: &objects[first..=step],
                traffic_lights: &lights,
                map: &sc.map,
                route_roadblocks: &sc.route_roadblocks,
                vehicle: VehicleParameters::PACIFICA,
                commands,
            };
            let mut frame = SceneFrame::boxed_zeroed();
            builder.fill(&input, &mut frame);
            frame
        })
        .collect()
}
