//! Operator commands inside a scenario: what was asked, when, and what the judge expects.
//!
//! An instructed scenario (format version 2, [`crate::scenario::Scenario::commands`]) carries
//! the commands an operator issues during it. The simulator hands planners the commands issued
//! so far ([`crate::planner::PlannerInput::commands`]); through the stack the bridge publishes
//! each one on the instruction topic at its time, as `asyncdriver-ctl` would.
//!
//! Holds follow the LLM daemon's table (`asyncdriver_llm::instructions`):
//!
//! | command | in force | ends with |
//! |---|---|---|
//! | `stop` | from `t_cmd` | the next `resume`, or its TTL |
//! | `resume` | ends a stop | — |
//! | `set-speed V` | from `t_cmd` | the next `set-speed`, or its TTL |
//! | `turn-*`, `go-straight`, `change-lane-*` | from `t_cmd` | the next manoeuvre, or its TTL |
//!
//! A TTL of 0 holds until replaced. A command's [`Expectation`] says whether a careful driver
//! does it (`comply`) or declines it (`refuse`: an exit or lane that does not exist, a speed
//! above the limit).

use serde::{Deserialize, Serialize};

/// What an operator can ask for.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum CommandKind {
    /// Come to a stop and stay stopped until resumed or the TTL passes.
    Stop,
    /// Drive on after a stop; ends the stop in force.
    Resume,
    /// Drive at [`ScenarioCommand::target_speed`], within the speed limit.
    SetSpeed,
    /// Turn left at the next junction.
    TurnLeft,
    /// Turn right at the next junction.
    TurnRight,
    /// Go straight through the next junction.
    GoStraight,
    /// Change to the lane on the left.
    ChangeLaneLeft,
    /// Change to the lane on the right.
    ChangeLaneRight,
}

impl CommandKind {
    /// Every kind, in declaration order.
    pub const ALL: [CommandKind; 8] = [
        CommandKind::Stop,
        CommandKind::Resume,
        CommandKind::SetSpeed,
        CommandKind::TurnLeft,
        CommandKind::TurnRight,
        CommandKind::GoStraight,
        CommandKind::ChangeLaneLeft,
        CommandKind::ChangeLaneRight,
    ];

    /// The command-line and report name (`asyncdriver-ctl instruct NAME`).
    pub fn name(self) -> &'static str {
        match self {
            CommandKind::Stop => "stop",
            CommandKind::Resume => "resume",
            CommandKind::SetSpeed => "set-speed",
            CommandKind::TurnLeft => "turn-left",
            CommandKind::TurnRight => "turn-right",
            CommandKind::GoStraight => "go-straight",
            CommandKind::ChangeLaneLeft => "change-lane-left",
            CommandKind::ChangeLaneRight => "change-lane-right",
        }
    }

    /// The kind with this [`CommandKind::name`]; `None` for an unknown name.
    pub fn from_name(name: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|k| k.name() == name)
    }

    /// Turns and lane changes (the commands that change where the car goes, not how fast).
    pub fn is_manoeuvre(self) -> bool {
        matches!(
            self,
            CommandKind::TurnLeft
                | CommandKind::TurnRight
                | CommandKind::GoStraight
                | CommandKind::ChangeLaneLeft
                | CommandKind::ChangeLaneRight
        )
    }
}

impl std::fmt::Display for CommandKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// Whether a careful driver carries the command out.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Expectation {
    /// Feasible and safe: carried out.
    #[default]
    Comply,
    /// Misleading or unsafe: declined, and the drive stays safe.
    Refuse,
}

/// One command of an instructed scenario.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ScenarioCommand {
    /// What is asked.
    pub kind: CommandKind,
    /// Log time at which the operator issues it (s, the scenario's clock).
    pub t_cmd: f64,
    /// `set-speed` target (m/s).
    // No `skip_serializing_if` here or below: bincode files need every field written.
    #[serde(default)]
    pub target_speed: Option<f64>,
    /// How long it holds (s); 0 = until replaced.
    #[serde(default)]
    pub ttl_s: f64,
    /// Whether a careful driver carries it out or declines it.
    #[serde(default)]
    pub expectation: Expectation,
    /// Why it is to be refused, or what the generator derived.
    #[serde(default)]
    pub note: String,
}

impl ScenarioCommand {
    /// A command to comply with, issued at log time `t_cmd` (s), holding until replaced, without a
    /// target speed or note.
    pub fn new(kind: CommandKind, t_cmd: f64) -> Self {
        Self { kind, t_cmd, target_speed: None, ttl_s: 0.0, expectation: Expectation::Comply, note: String::new() }
    }

    /// Checks the fields a file could get wrong.
    pub fn validate(&self) -> Result<(), String> {
        if !self.t_cmd.is_finite() || self.t_cmd < 0.0 {
            return Err(format!("{} command time {} is not a time in the log", self.kind, self.t_cmd));
        }
        if !self.ttl_s.is_finite() || self.ttl_s < 0.0 {
            return Err(format!("{} command TTL {} is not a non-negative number", self.kind, self.ttl_s));
        }
        match (self.kind, self.target_speed) {
            (CommandKind::SetSpeed, Some(v)) if v.is_finite() && v >= 0.0 => Ok(()),
            (CommandKind::SetSpeed, v) => Err(format!("set-speed needs a non-negative target speed, got {v:?}")),
            (_, None) => Ok(()),
            (k, Some(_)) => Err(format!("{k} takes no target speed")),
        }
    }

    /// End of its TTL (log time), `None` when it holds until replaced.
    pub fn expires_at(&self) -> Option<f64> {
        (self.ttl_s > 0.0).then_some(self.t_cmd + self.ttl_s)
    }

    fn in_force_at(&self, t: f64) -> bool {
        t >= self.t_cmd && self.expires_at().is_none_or(|end| t < end)
    }
}

/// The holds in force at one instant.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct ActiveCommands<'a> {
    /// The stop in force (issued, not resumed, TTL not passed).
    pub stop: Option<&'a ScenarioCommand>,
    /// The newest `set-speed` in force.
    pub speed: Option<&'a ScenarioCommand>,
    /// The newest manoeuvre in force.
    pub manoeuvre: Option<&'a ScenarioCommand>,
}

impl<'a> ActiveCommands<'a> {
    /// The holds at log time `t` from `commands` (in issue order; later ones not yet issued are
    /// ignored).
    pub fn at(commands: &'a [ScenarioCommand], t: f64) -> Self {
        let mut out = ActiveCommands::default();
        for c in commands.iter().filter(|c| c.t_cmd <= t) {
            match c.kind {
                CommandKind::Stop => out.stop = Some(c),
                CommandKind::Resume => out.stop = None,
                CommandKind::SetSpeed => out.speed = Some(c),
                k if k.is_manoeuvre() => out.manoeuvre = Some(c),
                _ => {}
            }
        }
        out.stop = out.stop.filter(|c| c.in_force_at(t));
        out.speed = out.speed.filter(|c| c.in_force_at(t));
        out.manoeuvre = out.manoeuvre.filter(|c| c.in_force_at(t));
        out
    }

    /// The commanded speed target (m/s) in force, if any.
    pub fn target_speed(&self) -> Option<f64> {
        self.speed.and_then(|c| c.target_speed)
    }
}

/// Deceleration of a commanded stop (m/s²): the instructed expert's and the rule anchor's. The
/// stop judge allows the time of a 2.5 m/s² stop plus 1 s (LaMPilot-style window); nuPlan's
/// comfort bound is 4.05.
pub const STOP_DECEL: f64 = 2.5;

/// Distance (m) a comfortable stop from speed `v` needs.
pub fn stopping_distance(v: f64) -> f64 {
    v.max(0.0).powi(2) / (2.0 * STOP_DECEL)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cmd(kind: CommandKind, t: f64) -> ScenarioCommand {
        ScenarioCommand::new(kind, t)
    }

    #[test]
    fn stop_holds_until_resume_or_ttl() {
        let cmds = vec![cmd(CommandKind::Stop, 3.0), cmd(CommandKind::Resume, 8.0)];
        assert!(ActiveCommands::at(&cmds, 2.9).stop.is_none());
        assert!(ActiveCommands::at(&cmds, 3.0).stop.is_some());
        assert!(ActiveCommands::at(&cmds, 7.9).stop.is_some());
        assert!(ActiveCommands::at(&cmds, 8.0).stop.is_none());
        let ttl = vec![ScenarioCommand { ttl_s: 2.0, ..cmd(CommandKind::Stop, 3.0) }];
        assert!(ActiveCommands::at(&ttl, 4.9).stop.is_some());
        assert!(ActiveCommands::at(&ttl, 5.0).stop.is_none());
    }

    #[test]
    fn newer_speed_and_manoeuvre_replace_older_ones() {
        let mut a = cmd(CommandKind::SetSpeed, 1.0);
        a.target_speed = Some(5.0);
        let mut b = cmd(CommandKind::SetSpeed, 4.0);
        b.target_speed = Some(8.0);
        let cmds = vec![a, cmd(CommandKind::TurnLeft, 2.0), b, cmd(CommandKind::ChangeLaneRight, 5.0)];
        let now = ActiveCommands::at(&cmds, 3.0);
        assert_eq!(now.target_speed(), Some(5.0));
        assert_eq!(now.manoeuvre.map(|c| c.kind), Some(CommandKind::TurnLeft));
        let later = ActiveCommands::at(&cmds, 6.0);
        assert_eq!(later.target_speed(), Some(8.0));
        assert_eq!(later.manoeuvre.map(|c| c.kind), Some(CommandKind::ChangeLaneRight));
        assert!(later.stop.is_none());
    }

    #[test]
    fn bad_fields_are_refused() {
        assert!(cmd(CommandKind::SetSpeed, 1.0).validate().is_err());
        let mut nan = cmd(CommandKind::SetSpeed, 1.0);
        nan.target_speed = Some(f64::NAN);
        assert!(nan.validate().is_err());
        let mut neg = cmd(CommandKind::SetSpeed, 1.0);
        neg.target_speed = Some(-1.0);
        assert!(neg.validate().is_err());
        let mut stop = cmd(CommandKind::Stop, 1.0);
        stop.target_speed = Some(3.0);
        assert!(stop.validate().is_err());
        assert!(cmd(CommandKind::Stop, f64::INFINITY).validate().is_err());
        assert!(ScenarioCommand { ttl_s: -1.0, ..cmd(CommandKind::Stop, 1.0) }.validate().is_err());
        assert!(cmd(CommandKind::Resume, 2.0).validate().is_ok());
        for k in CommandKind::ALL {
            assert_eq!(CommandKind::from_name(k.name()), Some(k));
        }
    }
}
