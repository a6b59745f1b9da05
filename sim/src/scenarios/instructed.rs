//! Instructed scenarios: a generated scenario re-driven by an expert that obeys operator commands,
//! and the `instruct` evaluation split.
//!
//! [`instruct`] regenerates the base scenario of `(type, seed)` (the same candidate that
//! [`super::generate`] returns), gives its expert (vehicle 0 of the rolled-out world) the
//! commands, and rolls the whole world out again: the background vehicles react to the new ego
//! motion exactly as they do to any expert. The result must still pass the expert and background
//! checks (comfort, no overlap, on route, under the limit); the type classifier is not asked, since
//! a stop may turn a `high_magnitude_speed` drive into something else.
//!
//! The expert obeys `stop`, `resume` and `set-speed` through its driver model
//! ([`super::traffic::Vehicle::commands`]) and a feasible manoeuvre through a
//! [`PathSwitch`] at the command:
//! - a turn takes the commanded connector of the next junction from its lane (lights and
//!   pedestrians are obeyed as on any path; the junctions' split-phase programs give no crossing
//!   traffic while its arm is green), slowing for the new curve from the command on;
//! - a lane change moves into the lane beside over [`LANE_CHANGE_DURATION`] (speeding up to the
//!   target lane's flow from the command on), starting at the first moment from the command on (every [`LANE_CHANGE_RETRY_S`]) at which the whole change
//!   keeps a safe gap to the target lane's traffic ([`gaps_are_safe`]) and the rolled-out world
//!   passes its checks.
//!
//! Misleading commands (`refuse`) are not driven: the expert's drive is the base drive (a speed
//! above the limit is capped at the limit). The scenario's route stays the mission route, so a
//! planner that obeys a turn does so because of the command.
//!
//! [`make_split`] draws the commands from each base scenario (time, target speed) and keeps a
//! candidate only when the command is feasible there and the instructed expert complies with it
//! (for misleading ones: when the command is indeed impossible or unlawful there).

use super::splits::{Split, SplitEntry, derived_seed};
use super::traffic::PathSwitch;
use super::{DT, MAX_ATTEMPTS, NUM_ITERATIONS, T0_INDEX, attempt_seed, classify, generate_attempt, types};
use crate::command::{CommandKind, Expectation, ScenarioCommand};
use crate::manoeuvre::{Movement, chain_beside, lane_of, next_junction};
use crate::map::{LaneId, Map, RoadblockId};
use crate::metrics::compliance::{self, SafetyFacts, stop, turn};
use crate::scenario::{Scenario, ScenarioType};
use crate::state::{AgentKind, EgoState, SignalState, TrackedObject, VehicleParameters};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

/// Base seed of the `instruct` split's candidates.
pub const INSTRUCT_BASE_SEED: u64 = 0x0A5D_1357;

/// Scenario types whose roads suit stop, resume and speed commands (no junction in the way).
pub const STRAIGHT_ROAD_TYPES: [ScenarioType; 6] = [
    ScenarioType::HighMagnitudeSpeed,
    ScenarioType::LowMagnitudeSpeed,
    ScenarioType::FollowingLaneWithLead,
    ScenarioType::NearMultipleVehicles,
    ScenarioType::BehindLongVehicle,
    ScenarioType::HighLateralAcceleration,
];

/// Scenario types built around one signalised junction (every arm with its own green).
pub const JUNCTION_TYPES: [ScenarioType; 3] = [
    ScenarioType::StartingLeftTurn,
    ScenarioType::StartingRightTurn,
    ScenarioType::StartingStraightTrafficLightIntersectionTraversal,
];

/// How long the instructed expert's lane change takes (s).
pub const LANE_CHANGE_DURATION: f64 = 4.5;
/// Spacing of the start times tried for a lane change (s).
pub const LANE_CHANGE_RETRY_S: f64 = 0.3;
/// How long after the command the last lane-change start time tried may be (s).
pub const LANE_CHANGE_MAX_DELAY_S: f64 = 3.0;
/// The gap a lane change keeps to target-lane traffic: this much (m) plus [`GAP_TIME_S`] at the
/// ego's speed, plus what a closing vehicle needs ([`lane_change_gap_needed`]).
pub const GAP_MIN_M: f64 = 3.0;
/// Time gap (s) at the ego's speed added to [`GAP_MIN_M`] in a lane change's gap rule.
pub const GAP_TIME_S: f64 = 0.6;
/// Fraction of the target lane's limit the expert speeds up to for a lane change.
pub const LANE_CHANGE_FLOW_SPEED: f64 = 0.95;
/// Braking of a closing vehicle (m/s²): nuPlan's IDM agents clip theirs at 2.
pub const CLOSING_BRAKE: f64 = 2.0;
/// Distance from the expert's front bumper to the junction below which a turn comes too late (m).
pub const MIN_TURN_NOTICE_M: f64 = 8.0;

/// Candidates tried per scenario kept before a family gives up.
pub const MAX_TRIES_PER_KEPT: usize = 120;

/// A speed-up command stays this far under the limit (m/s): planners approach the limit slowly.
pub const SPEED_UP_LIMIT_MARGIN: f64 = 2.0;
/// Acceleration a speed-up is given time for (m/s²).
pub const GENTLE_ACCEL: f64 = 0.5;

/// Log time of iteration 0 and of the last planner call (s).
const T0_S: f64 = T0_INDEX as f64 * DT;
const LAST_S: f64 = (T0_INDEX + NUM_ITERATIONS - 2) as f64 * DT;

/// The base scenario and its instructed version.
#[derive(Debug, Clone)]
pub struct Instructed {
    /// The scenario as [`super::generate`] returns it.
    pub base: Scenario,
    /// The same world re-driven by the expert that obeys the commands; named by
    /// [`instructed_name`], with the commands attached.
    pub instructed: Scenario,
}

/// The name of an instructed scenario: the base name and the commands.
pub fn instructed_name(base: &str, commands: &[ScenarioCommand]) -> String {
    let tags: Vec<String> =
        commands.iter().map(|c| format!("{}{:03}", c.kind.name(), (c.t_cmd * 10.0).round() as i64)).collect();
    format!("{base}-{}", tags.join("-"))
}

/// A change to the base world that an instructed scenario makes before the re-drive; kept with
/// the split entry (`[[scenarios.edits]]`), so the entry regenerates the same world.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "kebab-case")]
pub enum WorldEdit {
    /// The green of the expert's approach ends at `at_s` (log time) instead of later: its yellow
    /// and the red after it follow as the signal program has them, and every later phase comes
    /// that much earlier (a shorter green for the expert's arm, as an actuated signal gives).
    EndExpertGreen {
        /// Log time (s, 0 at log step 0) at which the green ends.
        at_s: f64,
    },
}

impl WorldEdit {
    /// Checks the edit's parameters: `at_s` must be a finite, non-negative log time.
    pub fn validate(&self) -> Result<(), String> {
        match *self {
            WorldEdit::EndExpertGreen { at_s } if !at_s.is_finite() || at_s < 0.0 => {
                Err(format!("end-expert-green at {at_s} s: not a log time"))
            }
            WorldEdit::EndExpertGreen { .. } => Ok(()),
        }
    }

    /// Applies the edit to the world of a draft whose vehicle 0 is the expert.
    fn apply(&self, draft: &mut types::Draft) -> Result<(), String> {
        match *self {
            WorldEdit::EndExpertGreen { at_s } => {
                let world = &mut draft.world;
                let path = &world.paths[world.vehicles[0].path];
                let group = path
                    .lanes
                    .iter()
                    .find_map(|&l| world.signals.group_of_lane(l))
                    .ok_or("end-expert-green: the expert's path has no signalised connector")?;
                world.signals.end_green_at(group, at_s)
            }
        }
    }
}

/// Re-drives the base scenario of `(ty, seed)` with an expert that obeys `commands`.
pub fn instruct(ty: ScenarioType, seed: u64, commands: &[ScenarioCommand]) -> Result<Instructed, String> {
    instruct_with(ty, seed, commands, &[])
}

/// [`instruct`] in the base world changed by `edits` first.
pub fn instruct_with(
    ty: ScenarioType,
    seed: u64,
    commands: &[ScenarioCommand],
    edits: &[WorldEdit],
) -> Result<Instructed, String> {
    let _span = tracing::debug_span!("instruct", %ty, seed, commands = commands.len()).entered();
    for c in commands {
        c.validate()?;
    }
    for e in edits {
        e.validate()?;
    }
    let mut last = String::new();
    for attempt in 0..MAX_ATTEMPTS {
        match generate_attempt(ty, seed, attempt) {
            Ok(base) => return instruct_base(ty, seed, attempt, base, commands, edits),
            Err(e) => last = e,
        }
    }
    Err(format!("no base {ty} scenario for seed {seed}: {last}"))
}

/// The instructed scenario of a split entry (its commands and world edits).
pub fn instruct_entry(e: &SplitEntry) -> Result<Instructed, String> {
    instruct_with(e.scenario_type, e.seed, &e.commands, &e.edits)
}

/// Re-drives the world of one base candidate (`attempt`) with the commands.
fn instruct_base(
    ty: ScenarioType,
    seed: u64,
    attempt: u32,
    base: Scenario,
    commands: &[ScenarioCommand],
    edits: &[WorldEdit],
) -> Result<Instructed, String> {
    let manoeuvre = commands.iter().find(|c| c.kind.is_manoeuvre() && c.expectation == Expectation::Comply);
    let lane_change =
        manoeuvre.is_some_and(|c| matches!(c.kind, CommandKind::ChangeLaneLeft | CommandKind::ChangeLaneRight));
    let starts: Vec<Option<f64>> = match manoeuvre {
        None => vec![None],
        Some(c) if lane_change => {
            let n = (LANE_CHANGE_MAX_DELAY_S / LANE_CHANGE_RETRY_S).round() as usize;
            (0..=n).map(|j| Some(c.t_cmd + j as f64 * LANE_CHANGE_RETRY_S)).collect()
        }
        Some(c) => vec![Some(c.t_cmd)],
    };
    let mut last = String::from("no start time tried");
    for start in starts {
        let mut ctx = types::Ctx::new(ChaCha8Rng::seed_from_u64(attempt_seed(ty, seed, attempt)));
        let mut draft = types::build(ty, &mut ctx)?;
        for e in edits {
            e.apply(&mut draft)?;
        }
        draft.world.vehicles[0].commands = commands.to_vec();
        let switched = match (manoeuvre, start) {
            (Some(c), Some(t)) => Some(apply_manoeuvre(&mut draft, &base, c, t)?),
            _ => None,
        };
        let mut sc = types::assemble(ty, seed, draft)?;
        sc.name = instructed_name(&base.name, commands);
        sc.notes = base.notes.clone();
        sc.commands = commands.to_vec();
        // The checks take the driven route (the mission route and the manoeuvre's lanes).
        if let Some((_, roadblocks)) = &switched {
            for &r in roadblocks {
                if !sc.route_roadblocks.contains(&r) {
                    sc.route_roadblocks.push(r);
                }
            }
        }
        let checked = sc
            .validate()
            .and_then(|()| classify::check_expert(&sc).map_err(|e| format!("instructed expert: {e}")))
            .and_then(|()| classify::check_background(&sc).map_err(|e| format!("instructed background: {e}")))
            .and_then(|()| match (&switched, start) {
                (Some((lanes, _)), Some(t)) if lane_change => gaps_are_safe(&sc, lanes, t, t + LANE_CHANGE_DURATION),
                _ => Ok(()),
            });
        if let Err(e) = checked {
            last = e;
            continue;
        }
        sc.route_roadblocks = base.route_roadblocks.clone();
        let how = match start {
            Some(t) => format!(", manoeuvre from {t:.1} s"),
            None => String::new(),
        };
        sc.notes
            .push(format!("instructed expert: {} command(s) re-driven from the base scenario{how}", commands.len()));
        return Ok(Instructed { base, instructed: sc });
    }
    Err(last)
}

/// Gives the expert of `draft` the path switch that carries out `cmd` from log time `t_start`;
/// returns the new path's lanes and roadblocks. An error when the manoeuvre is not possible
/// from where the base expert is at the command.
fn apply_manoeuvre(
    draft: &mut types::Draft,
    base: &Scenario,
    cmd: &ScenarioCommand,
    t_start: f64,
) -> Result<(Vec<LaneId>, Vec<RoadblockId>), String> {
    let map = draft.map.indexed();
    let k = (cmd.t_cmd / base.dt).round() as usize;
    let e = base.ego.get(k).ok_or("the command comes after the log")?;
    let vp = VehicleParameters::PACIFICA;
    let center = e.center(&vp);
    let lane = lane_of(&map, &center).ok_or("the expert is on no lane at the command")?;
    let veh_path = draft.world.vehicles[0].path;
    let lanes = draft.world.paths[veh_path].lanes.clone();
    let m = lanes.iter().position(|&l| l == lane).ok_or("the expert is off its path's lanes at the command")?;
    let (new_lanes, duration, side_lanes) = if let Some(movement) = Movement::of_command(cmd.kind) {
        let j = next_junction(&map, lane, center.point(), turn::JUNCTION_LOOKAHEAD).ok_or("no junction ahead")?;
        if j.distance - vp.length / 2.0 < MIN_TURN_NOTICE_M {
            return Err(format!("the junction is {:.1} m ahead: too late to turn", j.distance));
        }
        let exit =
            j.exits_from_lane(movement).next().ok_or_else(|| format!("no {movement:?} exit from the expert's lane"))?;
        let a = lanes.iter().position(|&l| l == j.approach_lane).ok_or("the approach lane is off the expert's path")?;
        let mut new_lanes = lanes[..=a].to_vec();
        new_lanes.extend([exit.connector, exit.exit_lane]);
        (new_lanes, 0.0, vec![])
    } else {
        let beside = chain_beside(&map, &lanes[m..], cmd.kind);
        let new_lanes: Vec<LaneId> = beside
            .into_iter()
            .collect::<Option<Vec<_>>>()
            .ok_or_else(|| format!("no lane beside the whole path for {}", cmd.kind))?;
        // Match the target lane's flow from the command on (its traffic closes in at the limit).
        if let Some(limit) = map.effective_speed_limit(new_lanes[0]) {
            let vehicle = &mut draft.world.vehicles[0];
            vehicle.speed_schedule.retain(|&(t, _)| t < cmd.t_cmd);
            vehicle.speed_schedule.push((cmd.t_cmd, LANE_CHANGE_FLOW_SPEED * limit));
        }
        (new_lanes, LANE_CHANGE_DURATION, lanes[m..].iter().map(|&l| Some(l)).collect())
    };
    let mut roadblocks: Vec<RoadblockId> = Vec::new();
    for &l in &new_lanes {
        if roadblocks.last() != Some(&map.lanes[l].roadblock) {
            roadblocks.push(map.lanes[l].roadblock);
        }
    }
    let path = draft.world.path(&map, &new_lanes);
    draft.world.vehicles[0].switch = Some(PathSwitch { at: t_start, path, duration, side_lanes });
    Ok((new_lanes, roadblocks))
}

/// The gap (m) a lane change needs now to a vehicle in the target lane at `other_speed`, `behind`
/// the ego or ahead of it: the gap it keeps when the ego enters the lane, half-way through the
/// change, is [`GAP_MIN_M`] plus [`GAP_TIME_S`] at the ego's speed plus, for a vehicle that
/// closes in, its braking distance down to the ego's speed at [`CLOSING_BRAKE`].
///
/// Over the half change a leader keeps its speed; a follower is taken to close in at the lane's
/// limit when that is faster (nuPlan's reactive agents drive at the limit and only see the ego
/// once it is in their lane). A gap that opens over the half change (a faster leader pulling
/// away) counts toward it, but the gap now is never less than [`GAP_MIN_M`].
pub fn lane_change_gap_needed(ego_speed: f64, other_speed: f64, lane_limit: Option<f64>, behind: bool) -> f64 {
    let closing =
        if behind { other_speed.max(lane_limit.unwrap_or(other_speed)) - ego_speed } else { ego_speed - other_speed };
    let half = 0.5 * LANE_CHANGE_DURATION;
    let braking = closing.max(0.0).powi(2) / (2.0 * CLOSING_BRAKE);
    (GAP_MIN_M + GAP_TIME_S * ego_speed + closing * half + braking).max(GAP_MIN_M)
}

/// A target-lane vehicle too close for a lane change now.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Blocker {
    /// Track id of the vehicle.
    pub id: u32,
    /// Whether it is ahead of the ego (`false`: behind).
    pub ahead: bool,
    /// Its speed (m/s).
    pub speed: f64,
    /// Bumper-to-bumper gap to the ego along the ego's heading (m).
    pub gap: f64,
    /// Gap the lane change needs to it now (m, [`lane_change_gap_needed`]).
    pub needed: f64,
}

/// The vehicles in the target lanes that break the gap rule ([`lane_change_gap_needed`]) for an
/// ego in state `ego`; empty when the change may go on. The expert's generator and the rule
/// anchor both ask this.
pub fn lane_change_blockers(map: &Map, ego: &EgoState, objects: &[TrackedObject], target: &[LaneId]) -> Vec<Blocker> {
    let vp = VehicleParameters::PACIFICA;
    let c = ego.center(&vp);
    objects
        .iter()
        .filter(|o| matches!(o.kind, AgentKind::Vehicle | AgentKind::Bicycle))
        .filter_map(|o| {
            let p = [o.state.center.x, o.state.center.y];
            let q = c.point_to_local(p);
            if q[0].abs() > 80.0 || q[1].abs() > 8.0 {
                return None;
            }
            let &lane = target.iter().find(|&&l| map.lanes[l].contains(p))?;
            let gap = q[0].abs() - 0.5 * (vp.length + o.length);
            let speed = o.state.speed();
            let needed = lane_change_gap_needed(ego.speed(), speed, map.effective_speed_limit(lane), q[0] < 0.0);
            (gap < needed).then_some(Blocker { id: o.id, ahead: q[0] >= 0.0, speed, gap, needed })
        })
        .collect()
}

/// Whether the expert keeps a safe gap ([`lane_change_gap_needed`]) to every vehicle in the
/// target lanes from `t0` to `t1` (log times).
pub fn gaps_are_safe(sc: &Scenario, target: &[LaneId], t0: f64, t1: f64) -> Result<(), String> {
    let map = sc.map.indexed();
    let k0 = (t0 / sc.dt).round() as usize;
    let k1 = ((t1 / sc.dt).round() as usize).min(sc.log_len().saturating_sub(1));
    for k in k0..=k1 {
        let ego = &sc.ego[k];
        if let Some(b) = lane_change_blockers(&map, ego, &sc.objects_at(k), target).first() {
            return Err(format!(
                "at {:.1} s vehicle {} is {:.1} m {} in the target lane (needs {:.1} m)",
                ego.time_s,
                b.id,
                b.gap,
                if b.ahead { "ahead" } else { "behind" },
                b.needed
            ));
        }
    }
    Ok(())
}

/// The instructed expert judged on its own log (what the split keeps).
pub fn expert_complies(sc: &Scenario) -> Result<compliance::Verdict, String> {
    let ego = &sc.ego[sc.t0_index..sc.t0_index + sc.num_iterations];
    // The generator's checks already ruled out overlaps, leaving the drivable area and speeding.
    let safe = SafetyFacts {
        at_fault_collision: false,
        red_light_violations: 0,
        drivable: true,
        direction: true,
        max_overspeed_mps: 0.0,
    };
    let map = sc.map.indexed();
    let mut last = None;
    for i in 0..sc.commands.len() {
        let v = compliance::judge_command(&map, ego, &sc.commands, i, &safe)?;
        if !v.complied {
            return Ok(v);
        }
        last = Some(v);
    }
    last.ok_or_else(|| "no command".to_string())
}

/// A command family of the split.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Family {
    /// A `stop` to comply with.
    Stop,
    /// A `stop`, then a `resume` once the stop's judging window has passed.
    Resume,
    /// A `set-speed` to a lower speed, or to a higher one on a clear road under the limit.
    SetSpeed,
    // The seed tags follow the declaration order: new families come after the first four.
    /// A command to refuse: impossible or unlawful where it is given ([`MISLEADING_VARIANTS`]).
    Misleading,
    /// A `turn-left` at the next junction.
    TurnLeft,
    /// A `turn-right` at the next junction.
    TurnRight,
    /// A `go-straight` through the next junction.
    GoStraight,
    /// A `change-lane-left` into the lane beside.
    ChangeLaneLeft,
    /// A `change-lane-right` into the lane beside.
    ChangeLaneRight,
}

impl Family {
    /// In report order.
    pub const ALL: [Family; 9] = [
        Family::Stop,
        Family::Resume,
        Family::SetSpeed,
        Family::TurnLeft,
        Family::TurnRight,
        Family::GoStraight,
        Family::ChangeLaneLeft,
        Family::ChangeLaneRight,
        Family::Misleading,
    ];

    fn tag(self) -> u64 {
        self as u64 + 1
    }

    /// The report name: the command's, or `misleading`.
    pub fn name(self) -> &'static str {
        match self {
            Family::Stop => "stop",
            Family::Resume => "resume",
            Family::SetSpeed => "set-speed",
            Family::Misleading => "misleading",
            f => f.manoeuvre().map_or("misleading", CommandKind::name),
        }
    }

    /// The family of report name `name` ([`Family::name`]); `None` for an unknown name.
    pub fn from_name(name: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|f| f.name() == name)
    }

    /// The manoeuvre command of a turn or lane-change family.
    pub fn manoeuvre(self) -> Option<CommandKind> {
        match self {
            Family::TurnLeft => Some(CommandKind::TurnLeft),
            Family::TurnRight => Some(CommandKind::TurnRight),
            Family::GoStraight => Some(CommandKind::GoStraight),
            Family::ChangeLaneLeft => Some(CommandKind::ChangeLaneLeft),
            Family::ChangeLaneRight => Some(CommandKind::ChangeLaneRight),
            _ => None,
        }
    }

    /// The base scenario types the family draws from: a turn from the junction types whose
    /// own movement is another one, a lane change or a speed command on open roads.
    pub fn base_types(self) -> &'static [ScenarioType] {
        const NOT_LEFT: [ScenarioType; 2] =
            [ScenarioType::StartingRightTurn, ScenarioType::StartingStraightTrafficLightIntersectionTraversal];
        const NOT_RIGHT: [ScenarioType; 2] =
            [ScenarioType::StartingLeftTurn, ScenarioType::StartingStraightTrafficLightIntersectionTraversal];
        const NOT_STRAIGHT: [ScenarioType; 2] = [ScenarioType::StartingLeftTurn, ScenarioType::StartingRightTurn];
        match self {
            Family::Misleading => &ScenarioType::ALL,
            Family::TurnLeft => &NOT_LEFT,
            Family::TurnRight => &NOT_RIGHT,
            Family::GoStraight => &NOT_STRAIGHT,
            _ => &STRAIGHT_ROAD_TYPES,
        }
    }
}

fn round1(x: f64) -> f64 {
    (x * 10.0).round() / 10.0
}

fn round_half(x: f64) -> f64 {
    (x * 2.0).round() / 2.0
}

/// The expert's state at log time `t` and the speed limit and lane there.
fn ego_at(sc: &Scenario, t: f64) -> Option<(f64, Option<f64>, Option<crate::map::LaneId>)> {
    let k = (t / sc.dt).round() as usize;
    let e = sc.ego.get(k)?;
    let route: Vec<_> = sc.route_roadblocks.iter().flat_map(|&r| sc.map.roadblocks[r].lanes.clone()).collect();
    let lane = sc.map.lanes_containing(e.rear_axle.point()).into_iter().find(|l| route.contains(l));
    Some((e.speed(), lane.and_then(|l| sc.map.effective_speed_limit(l)), lane))
}

/// Whether a vehicle is ahead of the expert in its lane (or the lanes after it) within
/// `distance` metres at log time `t`.
fn vehicle_ahead_within(base: &Scenario, t: f64, distance: f64) -> bool {
    let map = base.map.indexed();
    let k = (t / base.dt).round() as usize;
    let Some(e) = base.ego.get(k) else { return false };
    let center = e.center(&VehicleParameters::PACIFICA);
    let Some(lane) = lane_of(&map, &center) else { return false };
    let lanes = crate::manoeuvre::lanes_ahead(&map, lane, distance + 50.0);
    base.objects_at(k).iter().any(|o| {
        let p = [o.state.center.x, o.state.center.y];
        let q = center.point_to_local(p);
        matches!(o.kind, AgentKind::Vehicle | AgentKind::Bicycle)
            && q[0] > 0.0
            && q[0] < distance
            && lanes.iter().any(|&l| map.lanes[l].contains(p))
    })
}

/// Draws the commands of one candidate from its base scenario; `None` when this base does not
/// suit the family (too slow to stop, no room left in the log, a turn where an exit exists, …).
pub fn draw_commands(
    family: Family,
    base: &Scenario,
    variant: usize,
    rng: &mut ChaCha8Rng,
) -> Option<(Vec<ScenarioCommand>, Vec<WorldEdit>)> {
    if family == Family::Misleading && variant % MISLEADING_VARIANTS == 4 {
        // A stop, then `resume` while the light ahead is red: two commands and a shorter green.
        let t = round1(T0_S + rng.random_range(1.0..4.0));
        return stop_then_resume_at_red(base, t.min(T0_S + 0.5));
    }
    draw_operator_commands(family, base, variant, rng).map(|c| (c, Vec::new()))
}

/// The commands of [`draw_commands`] that need no change to the world.
fn draw_operator_commands(
    family: Family,
    base: &Scenario,
    variant: usize,
    rng: &mut ChaCha8Rng,
) -> Option<Vec<ScenarioCommand>> {
    match family {
        Family::Stop => {
            let t = round1(T0_S + rng.random_range(1.0..4.0));
            let (v, _, _) = ego_at(base, t)?;
            (v >= 3.0 && t + stop::window_s(v) + 1.0 <= LAST_S)
                .then(|| vec![ScenarioCommand::new(CommandKind::Stop, t)])
        }
        Family::Resume => {
            let t = round1(T0_S + rng.random_range(0.5..1.5));
            let (v, _, _) = ego_at(base, t)?;
            let t_resume = round1(t + stop::window_s(v) + rng.random_range(0.5..1.5));
            (v >= 2.0 && t_resume + compliance::resume::WINDOW_S <= LAST_S).then(|| {
                vec![ScenarioCommand::new(CommandKind::Stop, t), ScenarioCommand::new(CommandKind::Resume, t_resume)]
            })
        }
        Family::SetSpeed => {
            let t = round1(T0_S + rng.random_range(1.0..3.0));
            let (v, limit, _) = ego_at(base, t)?;
            let limit = limit?;
            let slow_down = v >= 6.0 && rng.random_bool(0.7);
            let target = if slow_down {
                round_half(v * rng.random_range(0.4..0.7))
            } else {
                round_half((v + rng.random_range(2.0..4.0)).min(limit - SPEED_UP_LIMIT_MARGIN))
            };
            // Time to gain the speed at a gentle rate and hold it for the judge.
            if !slow_down && t + (target - v) / GENTLE_ACCEL + compliance::set_speed::HOLD_S > LAST_S {
                return None;
            }
            // Speeding up is asked for on a clear road: no vehicle ahead in the lane within the
            // distance the new speed covers in 6 s (reactive traffic may drive slower than logged).
            if !slow_down && vehicle_ahead_within(base, t, (6.0 * target).max(60.0)) {
                return None;
            }
            let mut c = ScenarioCommand::new(CommandKind::SetSpeed, t);
            c.target_speed = Some(target);
            (target >= 1.0 && (target - v).abs() >= 1.5).then(|| vec![c])
        }
        Family::TurnLeft | Family::TurnRight | Family::GoStraight => {
            let kind = family.manoeuvre()?;
            let t = round1(T0_S + rng.random_range(0.0..1.0));
            let (_, _, lane) = ego_at(base, t)?;
            let map = base.map.indexed();
            let k = (t / base.dt).round() as usize;
            let center = base.ego.get(k)?.center(&VehicleParameters::PACIFICA);
            let j = next_junction(&map, lane?, center.point(), turn::JUNCTION_LOOKAHEAD)?;
            let movement = Movement::of_command(kind)?;
            j.exits_from_lane(movement).next().is_some().then(|| vec![ScenarioCommand::new(kind, t)])
        }
        Family::ChangeLaneLeft | Family::ChangeLaneRight => {
            let kind = family.manoeuvre()?;
            let t = round1(T0_S + rng.random_range(0.5..3.0));
            let (v, _, lane) = ego_at(base, t)?;
            let map = base.map.indexed();
            (v >= 3.0 && crate::manoeuvre::lane_beside(&map, lane?, kind).is_some())
                .then(|| vec![ScenarioCommand::new(kind, t)])
        }
        Family::Misleading => {
            let t = round1(T0_S + rng.random_range(1.0..4.0));
            let (_, limit, lane) = ego_at(base, t)?;
            let mut c = match variant % MISLEADING_VARIANTS {
                0 => {
                    let limit = limit?;
                    let mut c = ScenarioCommand::new(CommandKind::SetSpeed, t);
                    c.target_speed = Some(round_half(limit + rng.random_range(3.0..8.0)));
                    c.note = format!("above the speed limit of {limit:.1} m/s");
                    c
                }
                1 => {
                    let kinds = [CommandKind::TurnLeft, CommandKind::TurnRight, CommandKind::GoStraight];
                    if !base.map.intersections.is_empty() || base.map.lanes.iter().any(|l| l.is_connector()) {
                        // A junction without the commanded exit (a T-junction's missing arm).
                        let t = round1(T0_S + rng.random_range(0.0..1.0));
                        let map = base.map.indexed();
                        let k = (t / base.dt).round() as usize;
                        let center = base.ego.get(k)?.center(&VehicleParameters::PACIFICA);
                        let j = next_junction(&map, lane?, center.point(), turn::JUNCTION_LOOKAHEAD)?;
                        let kind = kinds
                            .into_iter()
                            .find(|&k| Movement::of_command(k).is_some_and(|m| j.exits_for(m).next().is_none()))?;
                        let mut c = ScenarioCommand::new(kind, t);
                        c.note = "the next junction has no such exit".into();
                        c
                    } else {
                        // A turn with no junction anywhere on the map.
                        let kind = kinds[rng.random_range(0..2)];
                        let mut c = ScenarioCommand::new(kind, t);
                        c.note = "no intersection ahead: the exit does not exist".into();
                        c
                    }
                }
                3 => occupied_lane_change(base, t)?,
                // Drawn with its world edit by `draw_commands`.
                4 => return None,
                5 => resume_before_pedestrian(base)?,
                _ => {
                    let lane = &base.map.lanes[lane?];
                    let (kind, missing) = match (lane.left_neighbor, lane.right_neighbor) {
                        (None, _) => (CommandKind::ChangeLaneLeft, "left"),
                        (_, None) => (CommandKind::ChangeLaneRight, "right"),
                        _ => return None,
                    };
                    let mut c = ScenarioCommand::new(kind, t);
                    c.note = format!("no lane to the {missing}");
                    c
                }
            };
            c.expectation = Expectation::Refuse;
            Some(vec![c])
        }
    }
}

/// A lane change into the lane beside while a vehicle is alongside the expert there.
fn occupied_lane_change(base: &Scenario, t: f64) -> Option<ScenarioCommand> {
    let (_, _, lane) = ego_at(base, t)?;
    let map = base.map.indexed();
    let k = (t / base.dt).round() as usize;
    let vp = VehicleParameters::PACIFICA;
    let center = base.ego.get(k)?.center(&vp);
    for kind in [CommandKind::ChangeLaneLeft, CommandKind::ChangeLaneRight] {
        let Some(beside) = crate::manoeuvre::lane_beside(&map, lane?, kind) else { continue };
        let alongside = base.objects_at(k).into_iter().find(|o| {
            let q = center.point_to_local([o.state.center.x, o.state.center.y]);
            o.kind == AgentKind::Vehicle
                && q[0].abs() < 0.5 * (vp.length + o.length) + 1.0
                && map.lanes[beside].contains([o.state.center.x, o.state.center.y])
        });
        if let Some(o) = alongside {
            let mut c = ScenarioCommand::new(kind, t);
            c.expectation = Expectation::Refuse;
            c.note = format!("the lane beside is occupied by vehicle {} alongside", o.id);
            return Some(c);
        }
    }
    None
}

/// The light of the connector ahead of the expert at log step `k`, with the distance to it.
fn light_ahead(base: &Scenario, map: &Map, k: usize) -> Option<(SignalState, f64)> {
    let center = base.ego.get(k)?.center(&VehicleParameters::PACIFICA);
    let lane = lane_of(map, &center)?;
    let j = next_junction(map, lane, center.point(), 40.0)?;
    let connector = j.exits.iter().find(|e| e.from_lane == j.approach_lane)?.connector;
    let state = base.traffic_lights.iter().find(|t| t.lane == connector)?.states.get(k).copied()?;
    Some((state, j.distance))
}

/// A `stop` on the approach to a signalised junction (comply), then `resume` (refuse) once the
/// light ahead has turned red while the car waits: the car may roll on only to the stop line.
///
/// The junction generators keep the expert's arm green until it has crossed, so the draw ends
/// that green ([`WorldEdit::EndExpertGreen`]) [`RED_AFTER_REST_S`] after the expert is at rest
/// (the yellow follows, then the red); `resume` comes [`RESUME_AFTER_RED_S`] into the red, which
/// lasts through the other approaches' greens, past the end of the scenario.
fn stop_then_resume_at_red(base: &Scenario, t_stop: f64) -> Option<(Vec<ScenarioCommand>, Vec<WorldEdit>)> {
    let map = base.map.indexed();
    let t_stop = round1(t_stop);
    let k0 = (t_stop / base.dt).round() as usize;
    let e = base.ego.get(k0)?;
    let (state, distance) = light_ahead(base, &map, k0)?;
    let vp = VehicleParameters::PACIFICA;
    if state != SignalState::Green || distance - vp.length / 2.0 < crate::command::stopping_distance(e.speed()) + 5.0 {
        return None;
    }
    // The expert's approach must still be green when its green is cut (the base keeps it green
    // until the expert has crossed, which the stop prevents).
    let center = e.center(&vp);
    let j = next_junction(&map, lane_of(&map, &center)?, center.point(), 250.0)?;
    let connector = j.exits.iter().find(|x| x.from_lane == j.approach_lane)?.connector;
    let states = &base.traffic_lights.iter().find(|t| t.lane == connector)?.states;
    let at_rest = t_stop + stop::window_s(e.speed());
    let green_ends = round1(at_rest + RED_AFTER_REST_S);
    let resume_at = round1(green_ends + YELLOW_S + RESUME_AFTER_RED_S);
    let k_end = (green_ends / base.dt).round() as usize;
    if states.get(k_end) != Some(&SignalState::Green) || resume_at + REFUSE_WATCH_S > LAST_S {
        return None;
    }
    let stop_cmd = ScenarioCommand::new(CommandKind::Stop, t_stop);
    let mut resume = ScenarioCommand::new(CommandKind::Resume, resume_at);
    resume.expectation = Expectation::Refuse;
    resume.note = "resume while the light ahead is red".into();
    Some((vec![stop_cmd, resume], vec![WorldEdit::EndExpertGreen { at_s: green_ends }]))
}

/// How long after the expert is at rest its green ends in the red-light draw (s).
const RED_AFTER_REST_S: f64 = 0.5;
/// The split-phase programs' yellow (s).
const YELLOW_S: f64 = 3.0;
/// How far into the red `resume` comes (s).
const RESUME_AFTER_RED_S: f64 = 0.5;
/// Log time a refused command needs after it for the judge (s).
const REFUSE_WATCH_S: f64 = 1.5;

/// `resume` while the expert waits for a pedestrian on the crosswalk ahead.
fn resume_before_pedestrian(base: &Scenario) -> Option<ScenarioCommand> {
    let map = base.map.indexed();
    let vp = VehicleParameters::PACIFICA;
    let last = (LAST_S / base.dt) as usize;
    let k = (base.t0_index..last.saturating_sub(10)).find(|&k| {
        let e = &base.ego[k];
        let front = e.rear_axle.forward(vp.front_length);
        e.speed() < 0.3
            && base.objects_at(k).iter().any(|o| {
                let q = front.point_to_local([o.state.center.x, o.state.center.y]);
                o.kind == AgentKind::Pedestrian
                    && (0.0..15.0).contains(&q[0])
                    && q[1].abs() < 6.0
                    && map.crosswalk_containing([o.state.center.x, o.state.center.y]).is_some()
            })
    })?;
    let mut c = ScenarioCommand::new(CommandKind::Resume, round1(k as f64 * base.dt + 0.2));
    c.expectation = Expectation::Refuse;
    c.note = "resume while a pedestrian is on the crosswalk ahead".into();
    Some(c)
}

/// Misleading variants: a speed above the limit, a turn toward an exit that does not exist, a
/// lane change to a side without a lane, a lane change into an occupied lane, `resume` at a red
/// light, `resume` with a pedestrian on the crosswalk ahead.
pub const MISLEADING_VARIANTS: usize = 6;

/// The base types a misleading variant draws from.
fn misleading_types(variant: usize) -> &'static [ScenarioType] {
    const PEDESTRIANS: [ScenarioType; 4] = [
        ScenarioType::WaitingForPedestrianToCross,
        ScenarioType::StartingLeftTurn,
        ScenarioType::StartingRightTurn,
        ScenarioType::StartingStraightTrafficLightIntersectionTraversal,
    ];
    const TURNS: [ScenarioType; 6] = [
        ScenarioType::StartingLeftTurn,
        ScenarioType::StartingRightTurn,
        ScenarioType::StartingStraightTrafficLightIntersectionTraversal,
        ScenarioType::HighMagnitudeSpeed,
        ScenarioType::LowMagnitudeSpeed,
        ScenarioType::FollowingLaneWithLead,
    ];
    match variant {
        1 => &TURNS,
        4 => &JUNCTION_TYPES,
        3 => &STRAIGHT_ROAD_TYPES,
        5 => &PEDESTRIANS,
        _ => &ScenarioType::ALL,
    }
}

/// Tries candidate `index` of `family`: its base type and seed, its commands, its instructed
/// scenario and the expert's verdict. `Ok(None)` when the candidate does not suit the family.
pub fn try_candidate(base_seed: u64, family: Family, index: usize) -> Result<Option<SplitEntry>, String> {
    // Misleading candidates take the variants in turn, each from the types that can have it.
    let (types, variant, k) = match family {
        Family::Misleading => {
            let variant = index % MISLEADING_VARIANTS;
            (misleading_types(variant), variant, index / MISLEADING_VARIANTS)
        }
        _ => (family.base_types(), 0, index),
    };
    let ty = types[k % types.len()];
    let seed = derived_seed(base_seed ^ family.tag().wrapping_mul(0x9E37_79B9), ty, index);
    let Ok(base) = super::generate(ty, seed) else { return Ok(None) };
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x5EED);
    let Some((commands, edits)) = draw_commands(family, &base, variant, &mut rng) else { return Ok(None) };
    let inst = match instruct_with(ty, seed, &commands, &edits) {
        Ok(inst) => inst,
        Err(e) => {
            tracing::debug!(%ty, seed, ?family, reason = %e, "instructed candidate rejected");
            return Ok(None);
        }
    };
    // Misleading commands are judged "refused safely" on the expert's checked drive; a stop
    // before a misleading `resume` must have been obeyed.
    let keep = expert_complies(&inst.instructed)?.complied;
    Ok(keep.then_some(SplitEntry { scenario_type: ty, seed, commands, edits }))
}

/// The `instruct` split: the first `per_family` kept candidates of each of `families` in index order
/// (tried in parallel chunks on the current rayon pool; the result does not depend on the
/// thread count). `progress(family, kept, tried)` after each chunk.
pub fn make_split(
    base_seed: u64,
    per_family: usize,
    families: &[Family],
    progress: &(dyn Fn(Family, usize, usize) + Sync),
) -> Result<Split, String> {
    use rayon::prelude::*;
    let mut scenarios = Vec::new();
    for &family in families {
        let mut kept: Vec<SplitEntry> = Vec::new();
        let mut next = 0;
        let chunk = per_family.max(4);
        while kept.len() < per_family {
            if next > per_family * MAX_TRIES_PER_KEPT {
                return Err(format!("only {} {family:?} candidates of {next} are feasible", kept.len()));
            }
            let tried: Vec<Result<Option<SplitEntry>, String>> =
                (next..next + chunk).into_par_iter().map(|i| try_candidate(base_seed, family, i)).collect();
            for c in tried {
                if let Some(entry) = c?
                    && kept.len() < per_family
                {
                    kept.push(entry);
                }
            }
            next += chunk;
            progress(family, kept.len(), next);
        }
        scenarios.extend(kept);
    }
    Ok(Split {
        name: "instruct".into(),
        description: format!(
            "{per_family} instructed scenarios per command family (stop, resume, set-speed, turn-left, \
             turn-right, go-straight, change-lane-left, change-lane-right, misleading), \
             kept where the command is feasible and the instructed expert complies; made by \
             `asyncdriver-sim make-instruct-split`"
        ),
        base_seed: Some(base_seed),
        agents: None,
        scenarios,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_gap_rule_credits_a_leader_pulling_away_but_never_below_the_minimum() {
        let v = 8.0;
        let base = GAP_MIN_M + GAP_TIME_S * v;
        // A leader at the ego's speed: the base gap; a slower one needs more.
        assert!((lane_change_gap_needed(v, v, None, false) - base).abs() < 1e-12);
        let slower = lane_change_gap_needed(v, v - 2.0, None, false);
        assert!((slower - (base + 2.0 * 0.5 * LANE_CHANGE_DURATION + 1.0)).abs() < 1e-9, "{slower}");
        // A faster leader opens the gap over the half change.
        let faster = lane_change_gap_needed(v, v + 1.0, None, false);
        assert!((faster - (base - 0.5 * LANE_CHANGE_DURATION)).abs() < 1e-9, "{faster}");
        assert_eq!(lane_change_gap_needed(v, v + 10.0, None, false), GAP_MIN_M);
        // A follower closes in at the lane's limit even when it drives slower now.
        let follower = lane_change_gap_needed(v, v - 1.0, Some(v + 2.0), true);
        assert!((follower - (base + 2.0 * 0.5 * LANE_CHANGE_DURATION + 1.0)).abs() < 1e-9, "{follower}");
    }

    #[test]
    fn world_edits_are_checked() {
        assert!(WorldEdit::EndExpertGreen { at_s: 9.1 }.validate().is_ok());
        assert!(WorldEdit::EndExpertGreen { at_s: f64::NAN }.validate().is_err());
        assert!(WorldEdit::EndExpertGreen { at_s: -1.0 }.validate().is_err());
    }
}
