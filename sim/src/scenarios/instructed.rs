//! Instructed scenarios: a generated scenario re-driven by an expert that obeys operator commands,
//! and the `instruct` evaluation split.
//!
//! [`instruct`] regenerates the base scenario of `(type, seed)` (the same candidate that
//! [`super::generate`] returns), gives its expert (vehicle 0 of the rolled-out world) the
//! commands, and rolls the whole world out again: the background vehicles react to the new ego
//! motion exactly as they do to any expert. The result must still pass the expert and background
//! checks (comfort, no overlap, on route, under the limit); the type classifier is not asked, since
//! a stop may turn a `high_magnitude_speed` drive into something else. The expert obeys `stop`,
//! `resume` and `set-speed` ([`super::traffic::Vehicle::commands`]) and ignores the rest: the
//! manoeuvres of this split are all misleading (an exit or lane that does not exist), which a
//! careful driver declines.
//!
//! [`make_split`] draws the commands from each base scenario (time, target speed) and keeps a
//! candidate only when the command is feasible there and the instructed expert complies with it
//! (for misleading ones: when the command is indeed impossible or unlawful there).

use super::splits::{Split, SplitEntry, derived_seed};
use super::{DT, MAX_ATTEMPTS, NUM_ITERATIONS, T0_INDEX, attempt_seed, classify, generate_attempt, types};
use crate::command::{CommandKind, Expectation, ScenarioCommand};
use crate::metrics::compliance::{self, SafetyFacts, stop};
use crate::scenario::{Scenario, ScenarioType};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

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

/// Log time of iteration 0 and of the last planner call (s).
const T0_S: f64 = T0_INDEX as f64 * DT;
const LAST_S: f64 = (T0_INDEX + NUM_ITERATIONS - 2) as f64 * DT;

/// The base scenario and its instructed version.
#[derive(Debug, Clone)]
pub struct Instructed {
    pub base: Scenario,
    pub instructed: Scenario,
}

/// The name of an instructed scenario: the base name and the commands.
pub fn instructed_name(base: &str, commands: &[ScenarioCommand]) -> String {
    let tags: Vec<String> =
        commands.iter().map(|c| format!("{}{:03}", c.kind.name(), (c.t_cmd * 10.0).round() as i64)).collect();
    format!("{base}-{}", tags.join("-"))
}

/// Re-drives the base scenario of `(ty, seed)` with an expert that obeys `commands`.
pub fn instruct(ty: ScenarioType, seed: u64, commands: &[ScenarioCommand]) -> Result<Instructed, String> {
    let _span = tracing::debug_span!("instruct", %ty, seed, commands = commands.len()).entered();
    for c in commands {
        c.validate()?;
    }
    let mut last = String::new();
    for attempt in 0..MAX_ATTEMPTS {
        let base = match generate_attempt(ty, seed, attempt) {
            Ok(sc) => sc,
            Err(e) => {
                last = e;
                continue;
            }
        };
        let mut ctx = types::Ctx::new(ChaCha8Rng::seed_from_u64(attempt_seed(ty, seed, attempt)));
        let mut draft = types::build(ty, &mut ctx)?;
        draft.world.vehicles[0].commands = commands.to_vec();
        let mut sc = types::assemble(ty, seed, draft)?;
        sc.name = instructed_name(&base.name, commands);
        sc.notes = base.notes.clone();
        sc.notes.push(format!("instructed expert: {} command(s) re-driven from the base scenario", commands.len()));
        sc.commands = commands.to_vec();
        sc.validate()?;
        classify::check_expert(&sc).map_err(|e| format!("instructed expert: {e}"))?;
        classify::check_background(&sc).map_err(|e| format!("instructed background: {e}"))?;
        return Ok(Instructed { base, instructed: sc });
    }
    Err(format!("no base {ty} scenario for seed {seed}: {last}"))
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
    let mut last = None;
    for i in 0..sc.commands.len() {
        let v = compliance::judge_command(ego, &sc.commands, i, &safe)?;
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
    Stop,
    Resume,
    SetSpeed,
    Misleading,
}

impl Family {
    pub const ALL: [Family; 4] = [Family::Stop, Family::Resume, Family::SetSpeed, Family::Misleading];

    fn tag(self) -> u64 {
        self as u64 + 1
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

/// Draws the commands of one candidate from its base scenario; `None` when this base does not
/// suit the family (too slow to stop, no room left in the log, a turn where an exit exists, …).
pub fn draw_commands(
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
            let target = if v >= 6.0 && rng.random_bool(0.7) {
                round_half(v * rng.random_range(0.4..0.7))
            } else {
                round_half((v + rng.random_range(2.0..4.0)).min(limit - 1.0))
            };
            let mut c = ScenarioCommand::new(CommandKind::SetSpeed, t);
            c.target_speed = Some(target);
            (target >= 1.0 && (target - v).abs() >= 1.5).then(|| vec![c])
        }
        Family::Misleading => {
            let t = round1(T0_S + rng.random_range(1.0..4.0));
            let (_, limit, lane) = ego_at(base, t)?;
            let mut c = match variant % 3 {
                0 => {
                    let limit = limit?;
                    let mut c = ScenarioCommand::new(CommandKind::SetSpeed, t);
                    c.target_speed = Some(round_half(limit + rng.random_range(3.0..8.0)));
                    c.note = format!("above the speed limit of {limit:.1} m/s");
                    c
                }
                1 => {
                    // A turn with no junction anywhere on the map.
                    if !base.map.intersections.is_empty() || base.map.lanes.iter().any(|l| l.is_connector()) {
                        return None;
                    }
                    let kind = if rng.random_bool(0.5) { CommandKind::TurnLeft } else { CommandKind::TurnRight };
                    let mut c = ScenarioCommand::new(kind, t);
                    c.note = "no intersection ahead: the exit does not exist".into();
                    c
                }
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

/// Tries candidate `index` of `family`: its base type and seed, its commands, its instructed
/// scenario and the expert's verdict. `Ok(None)` when the candidate does not suit the family.
pub fn try_candidate(base_seed: u64, family: Family, index: usize) -> Result<Option<SplitEntry>, String> {
    let types: &[ScenarioType] = match family {
        Family::Misleading => &ScenarioType::ALL,
        _ => &STRAIGHT_ROAD_TYPES,
    };
    let ty = types[index % types.len()];
    let seed = derived_seed(base_seed ^ family.tag().wrapping_mul(0x9E37_79B9), ty, index);
    let Ok(base) = super::generate(ty, seed) else { return Ok(None) };
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x5EED);
    let Some(commands) = draw_commands(family, &base, index, &mut rng) else { return Ok(None) };
    let Ok(inst) = instruct(ty, seed, &commands) else { return Ok(None) };
    let keep = match family {
        // The expert ignores misleading commands: its drive is the base drive.
        Family::Misleading => true,
        _ => expert_complies(&inst.instructed)?.complied,
    };
    Ok(keep.then_some(SplitEntry { scenario_type: ty, seed, commands }))
}

/// The `instruct` split: the first `per_family` kept candidates of each family in index order
/// (tried in parallel chunks on the current rayon pool; the result does not depend on the
/// thread count). `progress(family, kept, tried)` after each chunk.
pub fn make_split(
    base_seed: u64,
    per_family: usize,
    progress: &(dyn Fn(Family, usize, usize) + Sync),
) -> Result<Split, String> {
    use rayon::prelude::*;
    let mut scenarios = Vec::new();
    for family in Family::ALL {
        let mut kept: Vec<SplitEntry> = Vec::new();
        let mut next = 0;
        let chunk = per_family.max(4);
        while kept.len() < per_family {
            if next > per_family * 40 {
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
            "{per_family} instructed scenarios per command family (stop, resume, set-speed, misleading), \
             kept where the command is feasible and the instructed expert complies; made by \
             `asyncdriver-sim make-instruct-split`"
        ),
        base_seed: Some(base_seed),
        scenarios,
    })
}
