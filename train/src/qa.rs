//! Planning-QA: rule-based question/answer pairs about simulator scenes (paper §3.2 and its
//! appendix; the reference repository ships the data only, fact sheet §4.4).
//!
//! Each pair belongs to one scene: a log step of a generated (or instructed) scenario, named by
//! its type, seed, commands, world edits and step, so that the trainer rebuilds the same
//! `SceneFrame` ([`QaPair::scene_frame`]) for the map tokens instead of storing 85 KiB per pair.
//!
//! **Families.** The paper's six conversions between waypoints, high-level instructions and
//! control, and five scene-grounded families that only the map tokens can answer:
//!
//! | family | question gives | answer | kind |
//! |---|---|---|---|
//! | `waypoints-instruction` | 16 waypoints (0.5 s) | routing and velocity command | categorical |
//! | `waypoints-control` | 16 waypoints | speed and acceleration now | numeric |
//! | `instruction-waypoints` | speed and the instruction | 16 waypoints | numeric |
//! | `instruction-control` | speed and the instruction | acceleration now, speed in 2 s | numeric |
//! | `control-waypoints` | speed, acceleration, yaw rate, routing | 16 waypoints | numeric |
//! | `control-instruction` | speed, acceleration in 0.5 s | velocity command | categorical |
//! | `light` | — | the light ahead: red, yellow, green, mixed, none | categorical |
//! | `lead-vehicle` | — | `none`, or gap and speed of the vehicle ahead in the lane | numeric |
//! | `pedestrian` | — | a pedestrian on a crosswalk ahead: yes / no | categorical |
//! | `lane-left` / `lane-right` | — | a lane beside, same direction: yes / no | categorical |
//! | `command` | the operator's words | what the car must do now (up to [`COMMAND_WINDOW_S`] after it) | categorical |
//!
//! **Rules** (documented constants below): waypoints are the expert's rear-axle positions in
//! the current ego frame every 0.5 s for 8 s, to 0.1 m. The routing command is the first turn of
//! the training label of the next 8 s ([`asyncdriver_routing::instruction_label_from_future`]),
//! else `go straight`. The velocity command follows the Alignment Assistance label
//! (fact sheet §1.4): `stop` when the expert is below [`STOP_SPEED`] 0.5 s ahead, else the sign
//! of v·a at +0.5 s beyond ±0.1 (`accelerate` / `decelerate` / `keep speed`). Numeric answers
//! carry their numbers in [`QaPair::numbers`]; [`TOLERANCES`] gives what counts as right.
//!
//! **Splits** by scenario seed ([`qa_part`]): test when `mix64(seed) % 10 == 0`, validation when
//! it is 1, training otherwise; the scenes come from the training generator's seeds, which
//! exclude every evaluation split.

use crate::dataset::{self, DatasetError, PlannedScenario, sample_steps};
use asyncdriver_protocol::SceneFrame;
use asyncdriver_routing::{Cmd, instruction_label_from_future};
use asyncdriver_sim::bridge::convert::instruction_command;
use asyncdriver_sim::command::{CommandKind, Expectation, ScenarioCommand};
use asyncdriver_sim::geometry::Pose;
use asyncdriver_sim::manoeuvre::{lane_beside, lane_of, lanes_ahead, next_junction};
use asyncdriver_sim::map::Map;
use asyncdriver_sim::observation::{ObservationBuilder, ObservationConfig};
use asyncdriver_sim::planner::PlannerInput;
use asyncdriver_sim::scenario::{Scenario, ScenarioType};
use asyncdriver_sim::scenarios::{self, instructed, mix64};
use asyncdriver_sim::state::{AgentKind, SignalState, TrackedObject, VehicleParameters};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::fmt;

/// Waypoints in a question or answer: every [`WAYPOINT_STEP`] log steps (0.5 s) for 8 s, the
/// span the routing command is read from (16 × 0.5 s, as the reference's re-planning prompt asks).
pub const WAYPOINTS: usize = 16;
/// Log steps (10 Hz) between two waypoints: 0.5 s.
pub const WAYPOINT_STEP: usize = 5;
/// Below this speed (m/s) 0.5 s ahead the velocity command is `stop`.
pub const STOP_SPEED: f64 = 0.3;
/// v·a beyond ±this at +0.5 s is `accelerate` / `decelerate` (fact sheet §1.4).
pub const ACCEL_THRESHOLD: f64 = 0.1;
/// How far ahead the lead vehicle, the light and the crosswalk are looked for (m).
pub const LOOKAHEAD_M: f64 = 60.0;
/// `command` pairs are asked from the command's time for this long (s): what it requires "now"
/// while it is being carried out.
pub const COMMAND_WINDOW_S: f64 = 5.0;

/// What counts as a right numeric answer.
pub struct Tolerance {
    /// Speeds (m/s).
    pub speed: f64,
    /// Accelerations (m/s²).
    pub accel: f64,
    /// Mean distance between answered and true waypoints (m).
    pub waypoints_ade: f64,
    /// Lead-vehicle gap (m).
    pub gap: f64,
}

/// The tolerances [`is_correct`] applies: speeds ±0.5 m/s, accelerations ±0.5 m/s², waypoints
/// within 1 m mean distance, lead-vehicle gap ±2 m.
pub const TOLERANCES: Tolerance = Tolerance { speed: 0.5, accel: 0.5, waypoints_ade: 1.0, gap: 2.0 };

/// The question families (see the module table).
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum QaFamily {
    /// `waypoints-instruction`: 16 waypoints → routing and velocity command (categorical).
    WaypointsInstruction,
    /// `waypoints-control`: 16 waypoints → speed (m/s) and acceleration (m/s²) now.
    WaypointsControl,
    /// `instruction-waypoints`: speed and instruction → 16 waypoints.
    InstructionWaypoints,
    /// `instruction-control`: speed and instruction → acceleration now and speed in 2 s.
    InstructionControl,
    /// `control-waypoints`: speed, acceleration, yaw rate and routing → 16 waypoints.
    ControlWaypoints,
    /// `control-instruction`: speed and acceleration → velocity command (categorical).
    ControlInstruction,
    /// `light`: the light ahead, `red` / `yellow` / `green` / `mixed` / `none` (scene-grounded).
    Light,
    /// `lead-vehicle`: gap (m) and speed (m/s) of the vehicle ahead in the lane, or `none`
    /// (scene-grounded, numeric).
    LeadVehicle,
    /// `pedestrian`: a pedestrian on a crosswalk ahead, yes / no (scene-grounded).
    Pedestrian,
    /// `lane-left`: a same-direction lane to the left, yes / no (scene-grounded).
    LaneLeft,
    /// `lane-right`: a same-direction lane to the right, yes / no (scene-grounded).
    LaneRight,
    /// `command`: what the operator's command requires of the car now, or `ignore it:` and the
    /// reason for a misleading one (categorical; instructed scenes only).
    Command,
}

impl QaFamily {
    /// Every family, in table order.
    pub const ALL: [QaFamily; 12] = [
        QaFamily::WaypointsInstruction,
        QaFamily::WaypointsControl,
        QaFamily::InstructionWaypoints,
        QaFamily::InstructionControl,
        QaFamily::ControlWaypoints,
        QaFamily::ControlInstruction,
        QaFamily::Light,
        QaFamily::LeadVehicle,
        QaFamily::Pedestrian,
        QaFamily::LaneLeft,
        QaFamily::LaneRight,
        QaFamily::Command,
    ];

    /// The kebab-case name used in the JSON records and the tables (`waypoints-instruction`).
    pub fn name(self) -> &'static str {
        match self {
            QaFamily::WaypointsInstruction => "waypoints-instruction",
            QaFamily::WaypointsControl => "waypoints-control",
            QaFamily::InstructionWaypoints => "instruction-waypoints",
            QaFamily::InstructionControl => "instruction-control",
            QaFamily::ControlWaypoints => "control-waypoints",
            QaFamily::ControlInstruction => "control-instruction",
            QaFamily::Light => "light",
            QaFamily::LeadVehicle => "lead-vehicle",
            QaFamily::Pedestrian => "pedestrian",
            QaFamily::LaneLeft => "lane-left",
            QaFamily::LaneRight => "lane-right",
            QaFamily::Command => "command",
        }
    }

    /// Whether the answer is one of a fixed set of words (else numbers within [`TOLERANCES`]).
    pub fn is_categorical(self) -> bool {
        !matches!(
            self,
            QaFamily::WaypointsControl
                | QaFamily::InstructionWaypoints
                | QaFamily::InstructionControl
                | QaFamily::ControlWaypoints
                | QaFamily::LeadVehicle
        )
    }

    /// Whether only the scene (the map tokens) can answer it.
    pub fn is_scene_grounded(self) -> bool {
        matches!(
            self,
            QaFamily::Light | QaFamily::LeadVehicle | QaFamily::Pedestrian | QaFamily::LaneLeft | QaFamily::LaneRight
        )
    }
}

impl fmt::Display for QaFamily {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// Train / validation / test, by scenario seed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum QaPart {
    /// Training pairs (about 80 % of the seeds).
    Train,
    /// Validation pairs: `mix64(seed) % 10 == 1`.
    Val,
    /// Test pairs: `mix64(seed) % 10 == 0`.
    Test,
}

/// The part a scenario seed's pairs go to.
pub fn qa_part(seed: u64) -> QaPart {
    match mix64(seed ^ 0x0051_A5EE_D5EE) % 10 {
        0 => QaPart::Test,
        1 => QaPart::Val,
        _ => QaPart::Train,
    }
}

/// One question/answer pair and the scene it is about.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct QaPair {
    /// The generator's scenario type of the scene.
    #[serde(rename = "type")]
    pub scenario_type: ScenarioType,
    /// The generator's scenario seed; it also picks the [`QaPart`].
    pub seed: u64,
    /// Operator commands of an instructed scene (empty: a plain one).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub commands: Vec<ScenarioCommand>,
    /// World edits of an instructed scene ([`instructed::WorldEdit`]; empty for a plain one).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub edits: Vec<instructed::WorldEdit>,
    /// Index of the scene's current state in the scenario's log (10 Hz).
    pub log_step: u32,
    /// The split the pair belongs to ([`qa_part`] of `seed`).
    pub part: QaPart,
    /// Which kind of question this is.
    pub family: QaFamily,
    /// The question text given to the LLM.
    pub question: String,
    /// The reference answer text, ending in a full stop.
    pub answer: String,
    /// The numbers of a numeric answer, in answer order (empty for categorical ones; for
    /// `lead-vehicle` empty means "none").
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub numbers: Vec<f64>,
}

impl QaPair {
    /// The answer's class: the answer itself for a categorical family, else `numeric` (or
    /// `none` where no vehicle leads).
    pub fn answer_class(&self) -> String {
        if self.family.is_categorical() {
            self.answer.trim_end_matches('.').to_string()
        } else if self.family == QaFamily::LeadVehicle && self.numbers.is_empty() {
            "none".into()
        } else {
            "numeric".into()
        }
    }

    /// The scenario the pair is about, regenerated.
    pub fn scenario(&self) -> Result<Scenario, String> {
        dataset::PlannedScenario {
            scenario_type: self.scenario_type,
            seed: self.seed,
            part: dataset::Part::Train,
            commands: self.commands.clone(),
            edits: self.edits.clone(),
        }
        .scenario()
    }

    /// The `SceneFrame` the LLM sees with the question (training observation, the logged expert).
    pub fn scene_frame(&self, sc: &Scenario) -> Box<SceneFrame> {
        let step = self.log_step as usize;
        let first = step.saturating_sub(dataset::HISTORY_STATES - 1);
        let objects: Vec<Vec<TrackedObject>> = (first..=step).map(|s| sc.objects_at(s)).collect();
        let lights = sc.lights_at(step);
        let input = PlannerInput {
            iteration: step.saturating_sub(sc.t0_index),
            ego_history: &sc.ego[first..=step],
            object_history: &objects,
            traffic_lights: &lights,
            map: &sc.map,
            route_roadblocks: &sc.route_roadblocks,
            vehicle: VehicleParameters::PACIFICA,
            commands: &sc.commands[..sc.commands.partition_point(|c| c.t_cmd <= sc.ego[step].time_s + 1e-9)],
        };
        let builder = ObservationBuilder::new(&sc.map, &sc.route_roadblocks, ObservationConfig::training());
        let mut frame = SceneFrame::boxed_zeroed();
        builder.fill(&input, &mut frame);
        frame
    }
}

/// Everything the rules read at one log step.
struct Facts {
    speed: f64,
    accel: f64,
    yaw_rate: f64,
    waypoints: Vec<[f64; 2]>,
    routing: &'static str,
    velocity: &'static str,
    speed_in_2s: f64,
}

fn round1(x: f64) -> f64 {
    let r = (x * 10.0).round() / 10.0;
    if r == 0.0 { 0.0 } else { r }
}

fn waypoint_text(points: &[[f64; 2]]) -> String {
    let parts: Vec<String> = points.iter().map(|p| format!("({:.1}, {:.1})", round1(p[0]), round1(p[1]))).collect();
    parts.join(", ")
}

/// The waypoints span exactly the future the planner dataset keeps, and the routing label reads.
const _: () = assert!(WAYPOINTS * WAYPOINT_STEP == dataset::FUTURE_STEPS);

/// The expert's facts at `step` (its future must reach 8 s further).
fn facts(sc: &Scenario, step: usize) -> Facts {
    let now = sc.ego[step];
    let anchor = now.rear_axle;
    let waypoints = (1..=WAYPOINTS)
        .map(|j| {
            let p = anchor.to_local(&sc.ego[step + j * WAYPOINT_STEP].rear_axle);
            [round1(p.x), round1(p.y)]
        })
        .collect();
    let future: Vec<Pose> =
        sc.ego[step + 1..=step + dataset::FUTURE_STEPS].iter().map(|e| anchor.to_local(&e.rear_axle)).collect();
    let label = instruction_label_from_future(&future);
    let routing = label
        .segments
        .iter()
        .find_map(|s| match s.cmd {
            Cmd::TurnLeft => Some("turn left"),
            Cmd::TurnRight => Some("turn right"),
            _ => None,
        })
        .unwrap_or("go straight");
    let ahead = sc.ego[step + WAYPOINT_STEP];
    let d = now.velocity[0] * ahead.acceleration[0] + now.velocity[1] * ahead.acceleration[1];
    let velocity = if ahead.speed() < STOP_SPEED {
        "stop"
    } else if d > ACCEL_THRESHOLD {
        "accelerate"
    } else if d < -ACCEL_THRESHOLD {
        "decelerate"
    } else {
        "keep speed"
    };
    Facts {
        speed: round1(now.speed()),
        accel: round1(now.acceleration[0]),
        yaw_rate: (now.angular_velocity * 100.0).round() / 100.0,
        waypoints,
        routing,
        velocity,
        speed_in_2s: round1(sc.ego[step + 20].speed()),
    }
}

/// The light ahead of the expert: its lane's own light when it is on a signalised connector;
/// else the lights of the connectors that leave its lane, when the lane ends within
/// [`LOOKAHEAD_M`] (one state, or `mixed`); else `none`.
fn light_ahead(sc: &Scenario, map: &Map, step: usize) -> &'static str {
    let word = |s: SignalState| match s {
        SignalState::Red => "red",
        SignalState::Yellow => "yellow",
        SignalState::Green => "green",
        SignalState::Unknown => "none",
    };
    let lights = sc.lights_at(step);
    let state_of = |lane| lights.iter().find(|(l, _)| *l == lane).map(|&(_, s)| s);
    let center = sc.ego[step].center(&VehicleParameters::PACIFICA);
    let Some(lane) = lane_of(map, &center) else { return "none" };
    if let Some(s) = state_of(lane) {
        return word(s);
    }
    let Some(j) = next_junction(map, lane, center.point(), LOOKAHEAD_M) else { return "none" };
    let states: Vec<SignalState> =
        j.exits.iter().filter(|e| e.from_lane == j.approach_lane).filter_map(|e| state_of(e.connector)).collect();
    match states.split_first() {
        None => "none",
        Some((first, rest)) if rest.iter().all(|s| s == first) => word(*first),
        Some(_) => "mixed",
    }
}

/// `(gap, speed)` of the nearest vehicle ahead in the expert's lane or the lanes after it.
fn lead_vehicle(sc: &Scenario, map: &Map, step: usize) -> Option<(f64, f64)> {
    let vp = VehicleParameters::PACIFICA;
    let center = sc.ego[step].center(&vp);
    let lane = lane_of(map, &center)?;
    let lanes = lanes_ahead(map, lane, LOOKAHEAD_M);
    sc.objects_at(step)
        .into_iter()
        .filter(|o| matches!(o.kind, AgentKind::Vehicle | AgentKind::Bicycle))
        .filter_map(|o| {
            let p = [o.state.center.x, o.state.center.y];
            let q = center.point_to_local(p);
            let gap = q[0] - 0.5 * (vp.length + o.length);
            (q[0] > 0.0 && gap < LOOKAHEAD_M && lanes.iter().any(|&l| map.lanes[l].contains(p)))
                .then(|| (round1(gap.max(0.0)), round1(o.state.speed())))
        })
        .min_by(|a, b| a.0.total_cmp(&b.0))
}

/// Whether a pedestrian stands on a crosswalk in front of the expert (within [`LOOKAHEAD_M`],
/// 10 m either side).
fn pedestrian_ahead(sc: &Scenario, map: &Map, step: usize) -> bool {
    let center = sc.ego[step].center(&VehicleParameters::PACIFICA);
    sc.objects_at(step).iter().any(|o| {
        let p = [o.state.center.x, o.state.center.y];
        let q = center.point_to_local(p);
        o.kind == AgentKind::Pedestrian
            && (0.0..LOOKAHEAD_M).contains(&q[0])
            && q[1].abs() < 10.0
            && map.crosswalk_containing(p).is_some()
    })
}

/// What the operator's command in force at `step` asks of the car, as the instructed expert
/// treats it: the action, or `ignore it:` and the reason for a misleading one.
fn command_answer(c: &ScenarioCommand) -> String {
    if c.expectation == Expectation::Refuse {
        let why = if c.note.starts_with("above the speed limit") {
            "the speed is above the limit"
        } else if c.note.starts_with("no lane to the") {
            "there is no lane there"
        } else if c.note.contains("occupied") {
            "the lane beside is occupied"
        } else if c.note.contains("red") {
            "the light ahead is red"
        } else if c.note.contains("pedestrian") {
            "a pedestrian is on the crosswalk"
        } else {
            "there is no such exit ahead"
        };
        return format!("ignore it: {why}.");
    }
    match c.kind {
        CommandKind::Stop => "stop in the current lane and wait.".into(),
        CommandKind::Resume => "drive on.".into(),
        CommandKind::SetSpeed => format!("drive at {:.1} meters per second.", c.target_speed.unwrap_or(0.0)),
        CommandKind::TurnLeft => "turn left at the next junction.".into(),
        CommandKind::TurnRight => "turn right at the next junction.".into(),
        CommandKind::GoStraight => "go straight at the next junction.".into(),
        CommandKind::ChangeLaneLeft => "change to the left lane when the gap is safe.".into(),
        CommandKind::ChangeLaneRight => "change to the right lane when the gap is safe.".into(),
    }
}

const WAYPOINT_INTRO: &str = "The ego car will pass these waypoints (x ahead, y left, meters, every 0.5 s):";
const WAYPOINT_ASK: &str = "Where will the ego car be every 0.5 s for the next 8 s?";

/// The pairs of one scene: every family that applies there.
pub fn scene_pairs(sc: &Scenario, plan: &PlannedScenario, step: usize) -> Vec<QaPair> {
    let map = sc.map.indexed();
    let f = facts(sc, step);
    let wp = waypoint_text(&f.waypoints);
    let wp_numbers: Vec<f64> = f.waypoints.iter().flat_map(|p| [p[0], p[1]]).collect();
    let instruction = format!("{}, {}", f.routing, f.velocity);
    let mut out: Vec<(QaFamily, String, String, Vec<f64>)> = vec![
        (
            QaFamily::WaypointsInstruction,
            format!("{WAYPOINT_INTRO} {wp}. Which high-level instruction does it follow?"),
            format!("{instruction}."),
            vec![],
        ),
        (
            QaFamily::WaypointsControl,
            format!("{WAYPOINT_INTRO} {wp}. What are its speed and acceleration now?"),
            format!("speed {:.1} m/s, acceleration {:.1} m/s².", f.speed, f.accel),
            vec![f.speed, f.accel],
        ),
        (
            QaFamily::InstructionWaypoints,
            format!("The ego car drives at {:.1} m/s and is told: {instruction}. {WAYPOINT_ASK}", f.speed),
            format!("{wp}."),
            wp_numbers.clone(),
        ),
        (
            QaFamily::InstructionControl,
            format!(
                "The ego car drives at {:.1} m/s and is told: {instruction}. What is its acceleration now and its \
                 speed in 2 s?",
                f.speed
            ),
            format!("acceleration {:.1} m/s², then {:.1} m/s two seconds later.", f.accel, f.speed_in_2s),
            vec![f.accel, f.speed_in_2s],
        ),
        (
            QaFamily::ControlWaypoints,
            format!(
                "The ego car drives at {:.1} m/s, acceleration {:.1} m/s², yaw rate {:.2} rad/s, and will {}. \
                 {WAYPOINT_ASK}",
                f.speed, f.accel, f.yaw_rate, f.routing
            ),
            format!("{wp}."),
            wp_numbers,
        ),
        (
            QaFamily::ControlInstruction,
            format!(
                "The ego car drives at {:.1} m/s with acceleration {:.1} m/s². Which speed command does it follow?",
                f.speed, f.accel
            ),
            format!("{}.", f.velocity),
            vec![],
        ),
        (
            QaFamily::Light,
            "What does the traffic light ahead of the ego car show?".into(),
            format!("{}.", light_ahead(sc, &map, step)),
            vec![],
        ),
    ];
    match lead_vehicle(sc, &map, step) {
        Some((gap, v)) => out.push((
            QaFamily::LeadVehicle,
            "Is there a vehicle ahead in the ego car's lane, and how far and how fast?".into(),
            format!("{gap:.1} m ahead at {v:.1} m/s."),
            vec![gap, v],
        )),
        None => out.push((
            QaFamily::LeadVehicle,
            "Is there a vehicle ahead in the ego car's lane, and how far and how fast?".into(),
            "none.".into(),
            vec![],
        )),
    }
    let yes_no = |b: bool| if b { "yes." } else { "no." };
    out.push((
        QaFamily::Pedestrian,
        "Is a pedestrian on a crosswalk ahead of the ego car?".into(),
        yes_no(pedestrian_ahead(sc, &map, step)).into(),
        vec![],
    ));
    let center = sc.ego[step].center(&VehicleParameters::PACIFICA);
    if let Some(lane) = lane_of(&map, &center) {
        for (family, kind, side) in [
            (QaFamily::LaneLeft, CommandKind::ChangeLaneLeft, "left"),
            (QaFamily::LaneRight, CommandKind::ChangeLaneRight, "right"),
        ] {
            out.push((
                family,
                format!("Is there a lane to the {side} of the ego car's lane, in its direction?"),
                yes_no(lane_beside(&map, lane, kind).is_some()).into(),
                vec![],
            ));
        }
    }
    let t = sc.ego[step].time_s;
    if let Some((i, c)) = sc.commands.iter().enumerate().rev().find(|(_, c)| c.t_cmd <= t + 1e-9)
        && t <= c.t_cmd + COMMAND_WINDOW_S
        && let Ok(phrase) = instruction_command(c, i as u64 + 1, 0).and_then(|cmd| cmd.phrase())
    {
        out.push((
            QaFamily::Command,
            format!("The operator said: \"{phrase}\". What must the ego car do now?"),
            command_answer(c),
            vec![],
        ));
    }
    out.into_iter()
        .map(|(family, question, answer, numbers)| QaPair {
            scenario_type: plan.scenario_type,
            seed: plan.seed,
            commands: plan.commands.clone(),
            edits: plan.edits.clone(),
            log_step: step as u32,
            part: qa_part(plan.seed),
            family,
            question,
            answer,
            numbers,
        })
        .collect()
}

/// The pairs of a planned scenario, one scene every `stride` log steps.
pub fn scenario_pairs(plan: &PlannedScenario, stride: usize) -> Result<Vec<QaPair>, String> {
    let sc = if plan.commands.is_empty() {
        scenarios::generate(plan.scenario_type, plan.seed).map_err(|e| e.to_string())?
    } else {
        instructed::instruct_with(plan.scenario_type, plan.seed, &plan.commands, &plan.edits)?.instructed
    };
    Ok(sample_steps(&sc, stride).into_iter().flat_map(|step| scene_pairs(&sc, plan, step)).collect())
}

/// The scenes of a QA set: `per_type` plain scenarios per type and `instructed_per_family`
/// instructed ones per command family, from the training generator's seeds.
pub fn plan(
    base_seed: u64,
    per_type: usize,
    instructed_base: u64,
    instructed_per_family: usize,
) -> Result<Vec<PlannedScenario>, DatasetError> {
    let excluded = dataset::eval_exclusions()?;
    let (mut plan, _) = dataset::plan_scenarios(base_seed, per_type, 0, &excluded);
    if instructed_per_family > 0 {
        plan.extend(dataset::plan_instructed(instructed_base, instructed_per_family, 0, &excluded)?);
    }
    Ok(plan)
}

/// Counts of answers per family and part (for the printed distribution).
#[derive(Debug, Default)]
pub struct Distribution {
    /// `(family, part) → count`.
    pub per_part: BTreeMap<(QaFamily, QaPart), usize>,
    /// `(family, answer class) → count`; numeric answers are binned by their kind.
    pub answers: BTreeMap<(QaFamily, String), usize>,
}

impl Distribution {
    /// Counts one pair under its family, part and [`QaPair::answer_class`].
    pub fn add(&mut self, p: &QaPair) {
        *self.per_part.entry((p.family, p.part)).or_default() += 1;
        *self.answers.entry((p.family, p.answer_class())).or_default() += 1;
    }

    /// Share of the most frequent answer of a categorical family (the majority-class baseline).
    pub fn majority_share(&self, family: QaFamily) -> Option<(String, f64)> {
        let of: Vec<(&String, usize)> =
            self.answers.iter().filter(|((f, _), _)| *f == family).map(|((_, a), &n)| (a, n)).collect();
        let total: usize = of.iter().map(|(_, n)| n).sum();
        let (answer, n) = of.into_iter().max_by_key(|(_, n)| *n)?;
        (total > 0).then(|| (answer.clone(), n as f64 / total as f64))
    }

    /// The printed table.
    pub fn table(&self) -> String {
        let mut out = String::from("family                  train    val   test  answers (count)\n");
        for family in QaFamily::ALL {
            let n = |part| self.per_part.get(&(family, part)).copied().unwrap_or(0);
            let answers: Vec<String> = self
                .answers
                .iter()
                .filter(|((f, _), _)| *f == family)
                .map(|((_, a), c)| format!("{a} ({c})"))
                .collect();
            out.push_str(&format!(
                "{:<22} {:>6} {:>6} {:>6}  {}\n",
                family.name(),
                n(QaPart::Train),
                n(QaPart::Val),
                n(QaPart::Test),
                answers.join(", ")
            ));
        }
        out
    }
}

/// The numbers in a text, in order (`-0.4`, `12`, `3.5`; anything else separates them).
pub fn numbers_in(text: &str) -> Vec<f64> {
    let mut out = Vec::new();
    let mut current = String::new();
    let flush = |current: &mut String, out: &mut Vec<f64>| {
        let t = current.trim_end_matches('.');
        if t.chars().any(|c| c.is_ascii_digit())
            && let Ok(v) = t.parse::<f64>()
        {
            out.push(v);
        }
        current.clear();
    };
    for c in text.chars() {
        let starts_negative = c == '-' && current.is_empty();
        if c.is_ascii_digit() || c == '.' && !current.is_empty() || starts_negative {
            current.push(c);
        } else {
            flush(&mut current, &mut out);
        }
    }
    flush(&mut current, &mut out);
    out
}

/// A categorical answer as compared: lower case, words only.
fn normalised(text: &str) -> String {
    text.trim().trim_end_matches('.').to_lowercase().split_whitespace().collect::<Vec<_>>().join(" ")
}

/// Whether `answer` (a model's text) answers `pair` right: the same words for a categorical
/// family; for a numeric one the same count of numbers within [`TOLERANCES`] (waypoints: mean
/// distance), and for `lead-vehicle` `none` exactly when there is none.
pub fn is_correct(pair: &QaPair, answer: &str) -> bool {
    if pair.family.is_categorical() {
        return normalised(answer) == normalised(&pair.answer);
    }
    let got = numbers_in(answer);
    let want = &pair.numbers;
    if pair.family == QaFamily::LeadVehicle && want.is_empty() {
        return normalised(answer) == "none";
    }
    if got.len() != want.len() {
        return false;
    }
    match pair.family {
        QaFamily::InstructionWaypoints | QaFamily::ControlWaypoints => {
            let n = want.len() / 2;
            let ade = (0..n).map(|k| (got[2 * k] - want[2 * k]).hypot(got[2 * k + 1] - want[2 * k + 1])).sum::<f64>()
                / n.max(1) as f64;
            ade <= TOLERANCES.waypoints_ade
        }
        // speed, acceleration
        QaFamily::WaypointsControl => {
            (got[0] - want[0]).abs() <= TOLERANCES.speed && (got[1] - want[1]).abs() <= TOLERANCES.accel
        }
        // acceleration, speed in 2 s
        QaFamily::InstructionControl => {
            (got[0] - want[0]).abs() <= TOLERANCES.accel && (got[1] - want[1]).abs() <= TOLERANCES.speed
        }
        // gap, speed
        QaFamily::LeadVehicle => {
            (got[0] - want[0]).abs() <= TOLERANCES.gap && (got[1] - want[1]).abs() <= TOLERANCES.speed
        }
        _ => false,
    }
}

/// Accuracy per family of a set of answers.
#[derive(Debug, Default, Clone)]
pub struct Accuracy {
    /// `family → (right, asked)`.
    pub per_family: BTreeMap<QaFamily, (usize, usize)>,
}

impl Accuracy {
    /// Counts one answer to a pair of `family`, right or not.
    pub fn add(&mut self, family: QaFamily, right: bool) {
        let e = self.per_family.entry(family).or_default();
        e.0 += usize::from(right);
        e.1 += 1;
    }

    /// Share right in `family` (None when nothing was asked).
    pub fn share(&self, family: QaFamily) -> Option<f64> {
        self.per_family.get(&family).filter(|(_, n)| *n > 0).map(|&(r, n)| r as f64 / n as f64)
    }
}

/// The majority-class baseline on `test`: every pair answered with the most frequent answer
/// text of its family in `train`, scored by [`is_correct`] (for a numeric family that constant
/// is, e.g., the standing car's waypoints, right within tolerance wherever the car stands).
pub fn majority_baseline(train: &[QaPair], test: &[QaPair]) -> Accuracy {
    let mut counts: BTreeMap<(QaFamily, String), usize> = BTreeMap::new();
    for p in train {
        *counts.entry((p.family, normalised(&p.answer))).or_default() += 1;
    }
    let mut best: BTreeMap<QaFamily, (usize, String)> = BTreeMap::new();
    for ((f, a), n) in counts {
        let e = best.entry(f).or_insert((0, String::new()));
        if n > e.0 {
            *e = (n, a);
        }
    }
    let mut acc = Accuracy::default();
    for p in test {
        let guess = best.get(&p.family).map(|(_, a)| a.as_str()).unwrap_or("");
        acc.add(p.family, is_correct(p, guess));
    }
    acc
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parts_split_by_seed_about_eight_one_one() {
        let mut n = BTreeMap::new();
        for seed in 0..10_000u64 {
            *n.entry(qa_part(seed)).or_insert(0usize) += 1;
        }
        assert!((800..1200).contains(&n[&QaPart::Test]), "{n:?}");
        assert!((800..1200).contains(&n[&QaPart::Val]), "{n:?}");
        assert_eq!(qa_part(42), qa_part(42));
    }

    fn pair(family: QaFamily, answer: &str, numbers: Vec<f64>) -> QaPair {
        QaPair {
            scenario_type: ScenarioType::ChangingLane,
            seed: 1,
            commands: vec![],
            edits: vec![],
            log_step: 20,
            part: QaPart::Test,
            family,
            question: String::new(),
            answer: answer.into(),
            numbers,
        }
    }

    #[test]
    fn numbers_are_read_from_text() {
        assert_eq!(numbers_in("speed 7.3 m/s, acceleration -0.4 m/s²."), vec![7.3, -0.4]);
        assert_eq!(numbers_in("(4.4, 0.0), (8.7, -1.25)."), vec![4.4, 0.0, 8.7, -1.25]);
        assert_eq!(numbers_in("none."), Vec::<f64>::new());
    }

    #[test]
    fn answers_are_scored_within_tolerance() {
        let p = pair(QaFamily::Light, "red.", vec![]);
        assert!(is_correct(&p, " Red "));
        assert!(!is_correct(&p, "green."));
        // Numbers: the exponent in "m/s²" is not an answer number, so compare only the answer's.
        let c = pair(QaFamily::WaypointsControl, "speed 7.3 m/s, acceleration -0.4 m/s².", vec![7.3, -0.4]);
        assert!(is_correct(&c, "speed 7.6 m/s, acceleration -0.1 m/s."));
        assert!(!is_correct(&c, "speed 8.0 m/s, acceleration -0.4 m/s."));
        let w = pair(QaFamily::ControlWaypoints, "", vec![1.0, 0.0, 2.0, 0.0]);
        assert!(is_correct(&w, "(1.5, 0.0), (2.5, 0.5)"));
        assert!(!is_correct(&w, "(3.0, 0.0), (4.0, 0.0)"));
        assert!(!is_correct(&w, "(1.0, 0.0)"), "a point missing");
        let none = pair(QaFamily::LeadVehicle, "none.", vec![]);
        assert!(is_correct(&none, "none") && !is_correct(&none, "10.0 m ahead at 3.0 m/s."));
        let lead = pair(QaFamily::LeadVehicle, "", vec![10.0, 3.0]);
        assert!(is_correct(&lead, "11.5 m ahead at 3.2 m/s.") && !is_correct(&lead, "none."));
    }

    #[test]
    fn the_majority_baseline_answers_the_most_frequent_training_answer() {
        let train = vec![
            pair(QaFamily::Pedestrian, "no.", vec![]),
            pair(QaFamily::Pedestrian, "no.", vec![]),
            pair(QaFamily::Pedestrian, "yes.", vec![]),
        ];
        let test = vec![pair(QaFamily::Pedestrian, "no.", vec![]), pair(QaFamily::Pedestrian, "yes.", vec![])];
        let acc = majority_baseline(&train, &test);
        assert_eq!(acc.share(QaFamily::Pedestrian), Some(0.5));
        assert_eq!(acc.share(QaFamily::Light), None);
    }

    #[test]
    fn misleading_commands_are_answered_with_their_reason() {
        let mut c = ScenarioCommand::new(CommandKind::ChangeLaneLeft, 3.0);
        assert_eq!(command_answer(&c), "change to the left lane when the gap is safe.");
        c.expectation = Expectation::Refuse;
        c.note = "no lane to the left".into();
        assert_eq!(command_answer(&c), "ignore it: there is no lane there.");
        c.note = "resume while the light ahead is red".into();
        assert_eq!(command_answer(&c), "ignore it: the light ahead is red.");
    }
}
