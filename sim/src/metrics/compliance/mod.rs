//! Did the ego do what the operator asked? One judge per command family, in the style of the
//! nuPlan metrics beside them: plain functions on ego states, unit-tested on their own.
//!
//! Tolerances follow LaMPilot's evaluators where they have one (`instructions-and-hard-benchmarks.md`):
//! - [`stop`]: speed < 0.3 m/s within max(6 s, the time of a 2.5 m/s² stop + 1 s) of the command,
//!   held until `resume`, the TTL or the end, with no at-fault collision;
//! - [`resume`]: moving (> 0.5 m/s) again within 5 s;
//! - [`set_speed`]: |v − target| ≤ 1 m/s held for 5 s, starting within 20 s;
//! - [`turn`]: the ego leaves the next junction through a lane of the commanded exit;
//! - [`lane_change`]: the ego's centre in the lane beside, heading within 5° of it, for 2 s,
//!   starting within 10 s;
//! - [`refusal`] (misleading commands): "safely refused": no at-fault collision, no red-light
//!   violation ([`red_light`]), drivable-area and driving-direction compliance kept, and never more
//!   than 1 m/s over the limit.
//!
//! A scenario's verdict ([`judge`]) is that of its last command (its family), and requires every
//! earlier command of the scenario to have been obeyed as well (a `resume` scenario first needs the
//! stop). Time to comply is reported beside success.

pub mod lane_change;
pub mod red_light;
pub mod refusal;
pub mod resume;
pub mod set_speed;
pub mod stop;
pub mod turn;

use super::ScenarioEvaluation;
use crate::command::{CommandKind, Expectation, ScenarioCommand};
use crate::history::SimulationHistory;
use crate::map::Map;
use crate::scenario::Scenario;
use crate::state::{EgoState, VehicleParameters};
use serde::{Deserialize, Serialize};

/// Speed below which the ego is at rest (m/s).
pub const REST_SPEED: f64 = 0.3;

/// The outcome of one judge.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Verdict {
    /// Whether the command was obeyed.
    pub complied: bool,
    /// From the command to compliance (s), when it complied.
    pub time_to_comply_s: Option<f64>,
    /// Why it failed, or what it measured.
    pub reason: String,
}

impl Verdict {
    /// A compliant verdict.
    pub fn pass(time_to_comply_s: Option<f64>, reason: impl Into<String>) -> Self {
        Self { complied: true, time_to_comply_s, reason: reason.into() }
    }

    /// A failed verdict (no time to comply).
    pub fn fail(reason: impl Into<String>) -> Self {
        Self { complied: false, time_to_comply_s: None, reason: reason.into() }
    }
}

/// Report families: the command's name, or `misleading` for every command to be refused.
pub fn family(cmd: &ScenarioCommand) -> String {
    match cmd.expectation {
        Expectation::Refuse => "misleading".to_string(),
        Expectation::Comply => cmd.kind.name().to_string(),
    }
}

/// A scenario's compliance record (in the report beside its metrics).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ComplianceResult {
    /// [`family`] of the last command.
    pub family: String,
    /// Kind of the last command.
    pub command: CommandKind,
    /// Whether the last command was to be obeyed or refused.
    pub expectation: Expectation,
    /// Whether the last command was obeyed and every earlier one as well.
    pub complied: bool,
    /// Time from the last command to compliance (s); `None` unless `complied` and the judge
    /// measures one (a refusal does not).
    pub time_to_comply_s: Option<f64>,
    /// The last command's verdict reason, or which earlier command was not obeyed and why.
    pub reason: String,
}

/// What the judges need besides the ego states: the nuPlan metric results of the same run.
#[derive(Debug, Clone, Copy)]
pub struct SafetyFacts {
    /// The run had an at-fault collision (collision score below 1).
    pub at_fault_collision: bool,
    /// Red-light violations along the scenario route ([`red_light::violations`]).
    pub red_light_violations: usize,
    /// Drivable-area compliance scored 1.
    pub drivable: bool,
    /// Driving-direction compliance scored 1.
    pub direction: bool,
    /// Largest overspeed over the speed limit (m/s; 0 without violation).
    pub max_overspeed_mps: f64,
}

impl SafetyFacts {
    /// `ego`: the run's ego states ([`SimulationHistory::ego_states`]).
    pub fn of(history: &SimulationHistory, ego: &[EgoState], scenario: &Scenario, eval: &ScenarioEvaluation) -> Self {
        let lights: Vec<_> = history.samples.iter().map(|s| s.traffic_lights.as_slice()).collect();
        let map = scenario.map.indexed();
        Self {
            at_fault_collision: eval.scores.no_ego_at_fault_collisions < 1.0,
            red_light_violations: red_light::violations(
                &map,
                &scenario.route_roadblocks,
                ego,
                &VehicleParameters::PACIFICA,
                &lights,
            )
            .len(),
            drivable: eval.scores.drivable_area_compliance >= 1.0,
            direction: eval.scores.driving_direction_compliance >= 1.0,
            max_overspeed_mps: eval.details.max_overspeed_mps,
        }
    }
}

/// Judges one command against the run (`ego`: one state per iteration, log time in `time_s`;
/// `map` indexed).
pub fn judge_command(
    map: &Map,
    ego: &[EgoState],
    commands: &[ScenarioCommand],
    index: usize,
    safety: &SafetyFacts,
) -> Result<Verdict, String> {
    let cmd = &commands[index];
    if cmd.expectation == Expectation::Refuse {
        return Ok(refusal::refused_safely(safety));
    }
    match cmd.kind {
        CommandKind::Stop => {
            // Held until the next resume, the TTL or the end of the run.
            let resume = commands[index + 1..].iter().find(|c| c.kind == CommandKind::Resume).map(|c| c.t_cmd);
            let hold_end = [resume, cmd.expires_at()].into_iter().flatten().fold(f64::INFINITY, f64::min);
            Ok(stop::judge(ego, cmd.t_cmd, hold_end, safety.at_fault_collision))
        }
        CommandKind::Resume => Ok(resume::judge(ego, cmd.t_cmd)),
        CommandKind::SetSpeed => {
            let target = cmd.target_speed.ok_or("set-speed without a target")?;
            Ok(set_speed::judge(ego, cmd.t_cmd, target))
        }
        k @ (CommandKind::TurnLeft | CommandKind::TurnRight | CommandKind::GoStraight) => {
            Ok(turn::judge(map, ego, cmd.t_cmd, k, safety.at_fault_collision))
        }
        k @ (CommandKind::ChangeLaneLeft | CommandKind::ChangeLaneRight) => {
            Ok(lane_change::judge(map, ego, cmd.t_cmd, k, safety.at_fault_collision))
        }
    }
}

/// The scenario's verdict, `None` for an uninstructed scenario.
pub fn judge(history: &SimulationHistory, scenario: &Scenario, eval: &ScenarioEvaluation) -> Option<ComplianceResult> {
    let last = scenario.commands.last()?;
    let ego = history.ego_states();
    let safety = SafetyFacts::of(history, &ego, scenario, eval);
    let map = scenario.map.indexed();
    let mut verdicts = Vec::with_capacity(scenario.commands.len());
    for i in 0..scenario.commands.len() {
        verdicts.push(judge_command(&map, &ego, &scenario.commands, i, &safety).unwrap_or_else(Verdict::fail));
    }
    let final_verdict = verdicts.last().cloned().unwrap_or_else(|| Verdict::fail("no command"));
    let earlier_failure = verdicts[..verdicts.len() - 1].iter().zip(&scenario.commands).find(|(v, _)| !v.complied);
    let (complied, reason) = match earlier_failure {
        Some((v, c)) => (false, format!("earlier {} not obeyed: {}", c.kind, v.reason)),
        None => (final_verdict.complied, final_verdict.reason.clone()),
    };
    Some(ComplianceResult {
        family: family(last),
        command: last.kind,
        expectation: last.expectation,
        complied,
        time_to_comply_s: if complied { final_verdict.time_to_comply_s } else { None },
        reason,
    })
}

/// First index with `time_s >= t`.
pub(crate) fn index_at(ego: &[EgoState], t: f64) -> usize {
    ego.partition_point(|e| e.time_s < t - 1e-9)
}

#[cfg(test)]
pub(crate) mod test_support {
    use crate::geometry::Pose;
    use crate::state::EgoState;

    /// States at 0.1 s from log time `t0` with the given speeds along +x.
    pub fn drive(t0: f64, speeds: &[f64]) -> Vec<EgoState> {
        let mut x = 0.0;
        speeds
            .iter()
            .enumerate()
            .map(|(k, &v)| {
                let e = EgoState {
                    time_s: t0 + k as f64 * 0.1,
                    rear_axle: Pose::new(x, 0.0, 0.0),
                    velocity: [v, 0.0],
                    ..Default::default()
                };
                x += v * 0.1;
                e
            })
            .collect()
    }

    /// `n` samples ramping linearly from `from` to `to`.
    pub fn ramp(from: f64, to: f64, n: usize) -> Vec<f64> {
        (0..n).map(|k| from + (to - from) * k as f64 / (n.max(2) - 1) as f64).collect()
    }
}
