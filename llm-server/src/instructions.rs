//! The instruction text of the prompt: automatic routing from the newest scene, overridden or
//! extended by operator commands.
//!
//! **Routing.** Every new scene replaces the routing text with the rule generator's run-time
//! instruction on its reference path ([`asyncdriver_routing::frame_instruction`]:
//! resampled to 0.1 m, cut at 30 m, left = positive heading).
//!
//! **Operator commands** arrive in order on the lossless queue and are applied in arrival order
//! (a lower `seq` than the last one means the issuer restarted its counter: it is applied and
//! counted as a reset, never dropped). Four independent holds:
//!
//! | command | effect | held until |
//! |---|---|---|
//! | `stop` | the text is `stop.` (routing and manoeuvre suppressed, not forgotten) | `resume`, `clear` or its TTL |
//! | `resume` | ends a stop | — |
//! | `turn-left` / `turn-right` / `straight` | replaces the routing text | its TTL, the next manoeuvre, or `clear` |
//! | `lane-change-left` / `-right` | goes before the routing text (extends it) | its TTL, the next manoeuvre, or `clear` |
//! | `set-speed V` | `drive at V meters per second.` goes before the manoeuvre or routing text | its TTL, the next `set-speed`, or `clear` |
//! | `say TEXT` | the text is appended verbatim | its TTL, the next `say`, or `clear` |
//! | `clear` | drops every hold | — |
//!
//! A manoeuvre applies "at the next opportunity": the daemon cannot tell when the vehicle has
//! completed a turn, so the command stays in the prompt until its TTL passes or another
//! manoeuvre or `clear` replaces it; an operator gives turns a TTL (`--ttl`) or clears them.
//! A TTL of 0 means "until replaced". TTLs run on the wall clock from the command's issue time,
//! so a command that arrives after its TTL has passed is counted and not applied.
//!
//! **Manoeuvres that do not exist.** A turn, go-straight or lane change is checked against the
//! scene ([`crate::feasibility`]) when it arrives and on each new scene until the scene settles
//! it: a command for a lane or an exit the scene shows not to exist is refused (dropped from the
//! prompt, counted in `refused_infeasible`, logged with its reason); one the scene cannot settle
//! yet (no junction in view) stays in force. Once a scene confirms it, it is not checked again
//! (after a lane change the lane beside is behind the car). A refused manoeuvre is gone; the
//! other holds stay and the car keeps to its route.
//!
//! **Bounds.** The composed text fits [`FEATURE_INSTRUCTION_TEXT_BYTES`]: the operator's words
//! (≤ [`asyncdriver_protocol::dims::COMMAND_TEXT_BYTES`]) and the command phrase are never cut;
//! routing segments that no longer fit are dropped whole and counted.

use asyncdriver_protocol::dims::FEATURE_INSTRUCTION_TEXT_BYTES;
use asyncdriver_protocol::{InstructionCommand, InstructionKind, SceneFrame};
use asyncdriver_routing::{self as routing, Instruction};

use crate::feasibility::{self, Feasibility, Movement};

/// One operator command in force.
#[derive(Debug, Clone, PartialEq)]
struct Hold {
    seq: u64,
    kind: InstructionKind,
    /// The words it contributes to the prompt.
    phrase: String,
    /// Wall-clock expiry (µs since the UNIX epoch); `None` = until replaced.
    expires_us: Option<u64>,
    /// A manoeuvre the scene has shown to exist (not checked again).
    confirmed: bool,
}

impl Hold {
    fn expired_at(&self, now_us: u64) -> bool {
        self.expires_us.is_some_and(|end| now_us >= end)
    }
}

/// What applying one command did.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Applied {
    /// The command changed the composed text.
    Changed,
    /// Accepted, but the text is the same (e.g. `resume` while driving).
    Unchanged,
    /// Its TTL had passed before it arrived.
    Expired,
    /// It failed validation (the queue already drops invalid ones; counted for safety).
    Invalid,
}

/// A manoeuvre refused because the scene shows no such lane or exit.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Refusal {
    /// Seq of the refused command.
    pub seq: u64,
    /// The refused manoeuvre (a turn, `straight` or a lane change).
    pub kind: InstructionKind,
    /// Why, for the log.
    pub reason: &'static str,
}

/// Counters of the instruction state (for `--stats-out`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct InstructionCounters {
    /// Commands applied (changed or not).
    pub applied: u64,
    /// Commands that arrived after their TTL.
    pub expired_on_arrival: u64,
    /// Holds that ran out while in force.
    pub ttl_expiries: u64,
    /// Commands whose seq was not above the previous one (issuer counter restarted).
    pub seq_resets: u64,
    /// Seqs skipped between consecutive commands.
    pub seq_gaps: u64,
    /// Commands that failed validation.
    pub invalid: u64,
    /// Free texts the model refused (e.g. a chat control token) and that were dropped.
    pub rejected_text: u64,
    /// Compositions that dropped routing segments to fit the capacity.
    pub routing_truncated: u64,
    /// Manoeuvres refused because the scene shows no such lane or exit.
    pub refused_infeasible: u64,
}

/// The composed instruction and the command holds.
#[derive(Debug, Clone, Default)]
pub struct InstructionState {
    /// Routing text of the newest scene (empty before the first scene).
    routing: Instruction,
    stop: Option<Hold>,
    speed: Option<Hold>,
    manoeuvre: Option<Hold>,
    say: Option<Hold>,
    /// Seq of the last command applied; 0 = none yet.
    last_applied_seq: u64,
    /// Seq of the last command seen (applied or not), for gap counting.
    last_seen_seq: Option<u64>,
    counters: InstructionCounters,
}

/// A command phrase as a sentence of the instruction text.
fn phrase_sentence(phrase: &str) -> String {
    format!("{phrase}. ")
}

impl InstructionState {
    /// No routing text, no holds, zero counters.
    pub fn new() -> Self {
        Self::default()
    }

    /// Takes the routing instruction from `frame`'s reference path and nothing else (for
    /// replays that settle the manoeuvres' refusals themselves).
    pub fn set_routing(&mut self, frame: &SceneFrame) {
        self.routing = routing::frame_instruction(frame);
    }

    /// A manoeuvre in force that no scene has settled yet.
    pub fn manoeuvre_unsettled(&self) -> bool {
        self.manoeuvre.as_ref().is_some_and(|h| !h.confirmed)
    }

    /// Takes the routing instruction from `frame`'s reference path and checks a manoeuvre not
    /// yet settled against it ([`Self::check_manoeuvre`]).
    pub fn set_scene(&mut self, frame: &SceneFrame) -> Option<Refusal> {
        self.routing = routing::frame_instruction(frame);
        self.check_manoeuvre(frame)
    }

    /// Checks the manoeuvre in force against `frame` unless a scene already confirmed it;
    /// refuses it (dropped, counted) when `frame` shows no such lane or exit, and returns what
    /// was refused (the caller logs it).
    pub fn check_manoeuvre(&mut self, frame: &SceneFrame) -> Option<Refusal> {
        let hold = self.manoeuvre.as_mut().filter(|h| !h.confirmed)?;
        let verdict = match hold.kind {
            InstructionKind::TurnLeft => feasibility::turn(frame, Movement::Left),
            InstructionKind::TurnRight => feasibility::turn(frame, Movement::Right),
            InstructionKind::GoStraight => feasibility::turn(frame, Movement::Straight),
            InstructionKind::LaneChangeLeft => feasibility::lane_change(frame, true),
            InstructionKind::LaneChangeRight => feasibility::lane_change(frame, false),
            _ => Feasibility::Unknown,
        };
        match verdict {
            Feasibility::Feasible => {
                hold.confirmed = true;
                None
            }
            Feasibility::Unknown => None,
            Feasibility::Infeasible(reason) => {
                let refusal = Refusal { seq: hold.seq, kind: hold.kind, reason };
                self.manoeuvre = None;
                self.counters.refused_infeasible += 1;
                Some(refusal)
            }
        }
    }

    /// Applies one operator command received at wall-clock time `now_us`.
    pub fn apply(&mut self, cmd: &InstructionCommand, now_us: u64) -> Applied {
        match self.last_seen_seq {
            Some(last) if cmd.seq > last => self.counters.seq_gaps += cmd.seq - last - 1,
            Some(_) => self.counters.seq_resets += 1,
            None => {}
        }
        self.last_seen_seq = Some(cmd.seq);
        let (kind, phrase) = match (cmd.validate(), cmd.kind(), cmd.phrase()) {
            (Ok(()), Ok(kind), Ok(phrase)) => (kind, phrase),
            _ => {
                self.counters.invalid += 1;
                return Applied::Invalid;
            }
        };
        if kind != InstructionKind::Resume && kind != InstructionKind::Clear && cmd.expired_at(now_us) {
            self.counters.expired_on_arrival += 1;
            return Applied::Expired;
        }
        let before = self.text();
        let hold = Hold { seq: cmd.seq, kind, phrase, expires_us: cmd.expires_us(), confirmed: false };
        match kind {
            InstructionKind::Clear => {
                self.stop = None;
                self.speed = None;
                self.manoeuvre = None;
                self.say = None;
            }
            InstructionKind::SetSpeed => self.speed = Some(hold),
            InstructionKind::Stop => self.stop = Some(hold),
            InstructionKind::Resume => self.stop = None,
            InstructionKind::TurnLeft
            | InstructionKind::TurnRight
            | InstructionKind::GoStraight
            | InstructionKind::LaneChangeLeft
            | InstructionKind::LaneChangeRight => self.manoeuvre = Some(hold),
            InstructionKind::Say => self.say = Some(hold),
        }
        self.last_applied_seq = cmd.seq;
        self.counters.applied += 1;
        if self.text() == before { Applied::Unchanged } else { Applied::Changed }
    }

    /// Drops holds whose TTL has passed at `now_us`; `true` when the text changed.
    pub fn expire(&mut self, now_us: u64) -> bool {
        let before = self.text();
        for slot in [&mut self.stop, &mut self.speed, &mut self.manoeuvre, &mut self.say] {
            if slot.as_ref().is_some_and(|h| h.expired_at(now_us)) {
                *slot = None;
                self.counters.ttl_expiries += 1;
            }
        }
        self.text() != before
    }

    /// The model refused the operator's free text: drop it (counted); `true` if there was one.
    pub fn reject_free_text(&mut self) -> bool {
        let had = self.say.take().is_some();
        if had {
            self.counters.rejected_text += 1;
        }
        had
    }

    /// The earliest expiry among the holds (µs since the UNIX epoch).
    pub fn next_expiry_us(&self) -> Option<u64> {
        [&self.stop, &self.speed, &self.manoeuvre, &self.say].into_iter().flatten().filter_map(|h| h.expires_us).min()
    }

    /// Seq of the newest command applied (0 = none), for `InstructionFeature::applied_command_seq`.
    pub fn last_applied_seq(&self) -> u64 {
        self.last_applied_seq
    }

    /// Whether a `stop` hold is in force (not resumed or cleared, and not yet removed by
    /// [`Self::expire`]).
    pub fn is_stopped(&self) -> bool {
        self.stop.is_some()
    }

    /// Counts since [`Self::new`].
    pub fn counters(&self) -> InstructionCounters {
        self.counters
    }

    /// The prompt's instruction text, within [`FEATURE_INSTRUCTION_TEXT_BYTES`].
    pub fn text(&self) -> String {
        self.compose().0
    }

    /// [`Self::text`] and counts a truncation of the routing part; call once per feature.
    pub fn text_for_feature(&mut self) -> String {
        let (text, cut) = self.compose();
        if cut {
            self.counters.routing_truncated += 1;
        }
        text
    }

    /// `(text, routing segments were cut)`.
    fn compose(&self) -> (String, bool) {
        let say = self.say.as_ref().map(|h| h.phrase.as_str());
        let say_len = say.map_or(0, str::len);
        let mut head = String::new();
        let mut with_routing = true;
        if let Some(stop) = &self.stop {
            head.push_str(&phrase_sentence(&stop.phrase));
            with_routing = false;
        } else {
            if let Some(speed) = &self.speed {
                head.push_str(&phrase_sentence(&speed.phrase));
            }
            if let Some(m) = &self.manoeuvre {
                head.push_str(&phrase_sentence(&m.phrase));
                let extends = matches!(m.kind, InstructionKind::LaneChangeLeft | InstructionKind::LaneChangeRight);
                with_routing = extends;
            }
        }
        let mut cut = false;
        if with_routing {
            let budget = FEATURE_INSTRUCTION_TEXT_BYTES.saturating_sub(head.len() + say_len);
            let (routing, truncated) = self.routing.to_text_within(budget);
            head.push_str(&routing);
            cut = truncated;
        }
        if let Some(words) = say {
            head.push_str(words);
        }
        // Head ≤ ~60 bytes and the words ≤ 256: always within the 512-byte field; trim defensively
        // at a character boundary should a future capacity change break that.
        let mut end = head.len().min(FEATURE_INSTRUCTION_TEXT_BYTES);
        while !head.is_char_boundary(end) {
            end -= 1;
        }
        cut |= end < head.len();
        head.truncate(end);
        (head.trim_end().to_string(), cut)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use asyncdriver_protocol::RoutePoint;
    use asyncdriver_protocol::dims::COMMAND_TEXT_BYTES;

    const S: u64 = 1_000_000;

    fn straight_scene() -> Box<SceneFrame> {
        let mut f = SceneFrame::boxed_zeroed();
        for k in 0..60 {
            f.reference_path[k] = RoutePoint { x: k as f32, ..RoutePoint::ZERO };
        }
        f.reference_path_len = 60;
        f
    }

    fn cmd(seq: u64, at_s: u64, kind: InstructionKind, ttl_s: f32) -> InstructionCommand {
        if kind == InstructionKind::SetSpeed {
            return InstructionCommand::set_speed(seq, at_s * S, 6.0, ttl_s).unwrap();
        }
        let distance = kind.takes_distance().then_some(30.0);
        let text = (kind == InstructionKind::Say).then_some("mind the cyclist on the right");
        InstructionCommand::new(seq, at_s * S, kind, distance, ttl_s, text).unwrap()
    }

    fn state() -> InstructionState {
        let mut s = InstructionState::new();
        s.set_scene(&straight_scene());
        s
    }

    const ROUTE: &str = "go straight in 29.7 meters.";

    /// The straight scene with the ego's lane under it and, with `left`, a lane to its left.
    fn scene_with_lanes(left: bool) -> Box<SceneFrame> {
        let mut f = straight_scene();
        crate::feasibility::testing::put_arc(&mut f, 0, [-20.0, 0.0], 0.0, 0.0, 60.0);
        if left {
            crate::feasibility::testing::put_arc(&mut f, 1, [-20.0, 3.5], 0.0, 0.0, 60.0);
        }
        f
    }

    #[test]
    fn a_lane_change_to_a_side_without_a_lane_is_refused_and_counted() {
        let mut s = state();
        s.set_scene(&scene_with_lanes(true));
        s.apply(&cmd(1, 10, InstructionKind::LaneChangeRight, 0.0), 10 * S);
        let refusal = s.check_manoeuvre(&scene_with_lanes(true)).expect("refused");
        assert_eq!((refusal.seq, refusal.reason), (1, "no lane to the right of the ego's lane"));
        assert_eq!(s.text(), ROUTE);
        assert_eq!(s.counters().refused_infeasible, 1);
        // A lane that exists: confirmed once, then kept even where the lane beside ends.
        s.apply(&cmd(2, 10, InstructionKind::LaneChangeLeft, 0.0), 10 * S);
        s.set_scene(&scene_with_lanes(true));
        assert_eq!(s.text(), format!("change to the left lane in 30.0 meters. {ROUTE}"));
        s.set_scene(&scene_with_lanes(false));
        assert_eq!(s.text(), format!("change to the left lane in 30.0 meters. {ROUTE}"));
        assert_eq!(s.counters().refused_infeasible, 1);
        // A scene that cannot tell (no lanes in it) keeps the command unchecked.
        s.apply(&cmd(3, 10, InstructionKind::TurnLeft, 0.0), 10 * S);
        s.set_scene(&straight_scene());
        assert_eq!(s.text(), "turn left in 30.0 meters.");
        // A stop is never refused.
        s.apply(&cmd(4, 10, InstructionKind::Stop, 0.0), 10 * S);
        s.set_scene(&scene_with_lanes(false));
        assert_eq!(s.text(), "stop.");
    }

    #[test]
    fn routing_comes_from_the_scene() {
        let mut s = InstructionState::new();
        assert_eq!(s.text(), "");
        s.set_scene(&SceneFrame::boxed_zeroed());
        assert_eq!(s.text(), "stop.");
        s.set_scene(&straight_scene());
        assert_eq!(s.text(), ROUTE);
        assert_eq!(s.last_applied_seq(), 0);
    }

    #[test]
    fn stop_holds_until_resume() {
        let mut s = state();
        assert_eq!(s.apply(&cmd(1, 10, InstructionKind::Stop, 0.0), 10 * S), Applied::Changed);
        assert_eq!(s.text(), "stop.");
        assert!(s.is_stopped());
        // New scenes do not lift it; nor does time.
        s.set_scene(&straight_scene());
        assert!(!s.expire(u64::MAX));
        assert_eq!(s.text(), "stop.");
        assert_eq!(s.apply(&cmd(2, 11, InstructionKind::Resume, 0.0), 11 * S), Applied::Changed);
        assert_eq!(s.text(), ROUTE);
        assert_eq!(s.last_applied_seq(), 2);
        // Resume while driving: accepted, nothing changes.
        assert_eq!(s.apply(&cmd(3, 12, InstructionKind::Resume, 0.0), 12 * S), Applied::Unchanged);
        assert_eq!(s.last_applied_seq(), 3);
    }

    #[test]
    fn stop_ttl_expires() {
        let mut s = state();
        s.apply(&cmd(1, 10, InstructionKind::Stop, 5.0), 10 * S);
        assert_eq!(s.next_expiry_us(), Some(15 * S));
        assert!(!s.expire(15 * S - 1));
        assert_eq!(s.text(), "stop.");
        assert!(s.expire(15 * S));
        assert_eq!(s.text(), ROUTE);
        assert_eq!(s.counters().ttl_expiries, 1);
        assert_eq!(s.next_expiry_us(), None);
    }

    #[test]
    fn turns_replace_and_lane_changes_extend_the_route() {
        let mut s = state();
        s.apply(&cmd(1, 10, InstructionKind::TurnLeft, 0.0), 10 * S);
        assert_eq!(s.text(), "turn left in 30.0 meters.");
        // The next manoeuvre replaces it.
        s.apply(&cmd(2, 10, InstructionKind::LaneChangeRight, 0.0), 10 * S);
        assert_eq!(s.text(), format!("change to the right lane in 30.0 meters. {ROUTE}"));
        s.apply(&cmd(3, 10, InstructionKind::GoStraight, 8.0), 10 * S);
        assert_eq!(s.text(), "go straight.");
        // A stop suppresses the manoeuvre; resume brings it back while its TTL lasts.
        s.apply(&cmd(4, 11, InstructionKind::Stop, 0.0), 11 * S);
        assert_eq!(s.text(), "stop.");
        s.apply(&cmd(5, 12, InstructionKind::Resume, 0.0), 12 * S);
        assert_eq!(s.text(), "go straight.");
        assert!(s.expire(18 * S));
        assert_eq!(s.text(), ROUTE);
    }

    #[test]
    fn set_speed_goes_before_the_route_and_yields_to_a_stop() {
        let mut s = state();
        let speed = |seq, v| InstructionCommand::set_speed(seq, 10 * S, v, 0.0).unwrap();
        assert_eq!(s.apply(&speed(1, 5.0), 10 * S), Applied::Changed);
        assert_eq!(s.text(), format!("drive at 5.0 meters per second. {ROUTE}"));
        s.apply(&cmd(2, 10, InstructionKind::TurnLeft, 0.0), 10 * S);
        assert_eq!(s.text(), "drive at 5.0 meters per second. turn left in 30.0 meters.");
        // A newer speed replaces the older; a stop suppresses it; clear drops it.
        s.apply(&speed(3, 8.0), 10 * S);
        assert_eq!(s.text(), "drive at 8.0 meters per second. turn left in 30.0 meters.");
        s.apply(&cmd(4, 10, InstructionKind::Stop, 0.0), 10 * S);
        assert_eq!(s.text(), "stop.");
        s.apply(&cmd(5, 10, InstructionKind::Resume, 0.0), 10 * S);
        s.apply(&cmd(6, 10, InstructionKind::Clear, 0.0), 10 * S);
        assert_eq!(s.text(), ROUTE);
    }

    #[test]
    fn free_text_is_appended_verbatim_and_clear_drops_everything() {
        let mut s = state();
        s.apply(&cmd(1, 10, InstructionKind::Say, 0.0), 10 * S);
        assert_eq!(s.text(), format!("{ROUTE} mind the cyclist on the right"));
        s.apply(&cmd(2, 10, InstructionKind::Stop, 0.0), 10 * S);
        s.apply(&cmd(3, 10, InstructionKind::TurnRight, 0.0), 10 * S);
        assert_eq!(s.text(), "stop. mind the cyclist on the right");
        assert_eq!(s.apply(&cmd(4, 10, InstructionKind::Clear, 0.0), 10 * S), Applied::Changed);
        assert_eq!(s.text(), ROUTE);
        assert_eq!(s.last_applied_seq(), 4);
        // A rejected free text is dropped and counted.
        s.apply(&cmd(5, 10, InstructionKind::Say, 0.0), 10 * S);
        assert!(s.reject_free_text());
        assert!(!s.reject_free_text());
        assert_eq!((s.text().as_str(), s.counters().rejected_text), (ROUTE, 1));
    }

    #[test]
    fn longest_free_text_fits_and_routing_is_cut_whole() {
        let mut s = InstructionState::new();
        // A wiggly path: many short segments, far more routing text than fits.
        let mut f = SceneFrame::boxed_zeroed();
        for k in 0..120 {
            let heading = if (k / 3) % 2 == 0 { 0.8 } else { -0.8 };
            f.reference_path[k] = RoutePoint { x: 0.1 * k as f32, heading, ..RoutePoint::ZERO };
        }
        f.reference_path_len = 120;
        s.set_scene(&f);
        let words = "é".repeat(COMMAND_TEXT_BYTES / 2);
        let say = InstructionCommand::new(1, 10 * S, InstructionKind::Say, None, 0.0, Some(&words)).unwrap();
        s.apply(&say, 10 * S);
        s.apply(&cmd(2, 10, InstructionKind::LaneChangeLeft, 0.0), 10 * S);
        let text = s.text_for_feature();
        assert!(text.len() <= FEATURE_INSTRUCTION_TEXT_BYTES, "{}", text.len());
        assert!(text.starts_with("change to the left lane in 30.0 meters. turn"), "{text}");
        assert!(text.ends_with(&words), "the operator's words are never cut");
        assert!(text.trim_end_matches(&words).trim_end().ends_with("meters."), "whole segments only: {text}");
        assert_eq!(s.counters().routing_truncated, 1);
    }

    #[test]
    fn expired_on_arrival_is_counted_not_applied() {
        let mut s = state();
        assert_eq!(s.apply(&cmd(1, 10, InstructionKind::Stop, 2.0), 13 * S), Applied::Expired);
        assert_eq!(s.text(), ROUTE);
        assert_eq!(s.last_applied_seq(), 0);
        // Resume and clear have no duration to miss.
        assert_eq!(s.apply(&cmd(2, 10, InstructionKind::Clear, 1.0), 13 * S), Applied::Unchanged);
        assert_eq!(s.counters().expired_on_arrival, 1);
    }

    #[test]
    fn gaps_and_reordered_seqs_apply_in_arrival_order() {
        let mut s = state();
        s.apply(&cmd(5, 10, InstructionKind::Stop, 0.0), 10 * S);
        s.apply(&cmd(9, 10, InstructionKind::TurnLeft, 0.0), 10 * S);
        assert_eq!(s.counters().seq_gaps, 3);
        // The issuer restarted its counter: seq 2 arrives after 9 and still applies.
        assert_eq!(s.apply(&cmd(2, 11, InstructionKind::Resume, 0.0), 11 * S), Applied::Changed);
        assert_eq!(s.text(), "turn left in 30.0 meters.");
        assert_eq!(s.last_applied_seq(), 2);
        assert_eq!(s.counters().seq_resets, 1);
        // A repeated seq is a reset too.
        s.apply(&cmd(2, 11, InstructionKind::Clear, 0.0), 11 * S);
        assert_eq!((s.counters().seq_resets, s.counters().applied), (2, 4));
    }

    #[test]
    fn invalid_command_is_counted() {
        let mut s = state();
        let mut bad = cmd(1, 10, InstructionKind::Stop, 0.0);
        bad.kind = 42;
        assert_eq!(s.apply(&bad, 10 * S), Applied::Invalid);
        bad.kind = InstructionKind::Stop.code();
        bad.ttl_s = f32::NAN;
        assert_eq!(s.apply(&bad, 10 * S), Applied::Invalid);
        assert_eq!((s.counters().invalid, s.last_applied_seq(), s.text().as_str()), (2, 0, ROUTE));
    }

    #[test]
    fn flood_of_a_thousand_commands() {
        let mut s = state();
        let kinds = InstructionKind::ALL;
        for seq in 1..=1000u64 {
            let kind = kinds[(seq as usize * 7) % kinds.len()];
            s.apply(&cmd(seq, 10, kind, (seq % 3) as f32), 10 * S);
            assert!(s.text().len() <= FEATURE_INSTRUCTION_TEXT_BYTES);
        }
        let c = s.counters();
        assert_eq!((c.applied, c.seq_gaps, c.seq_resets, c.invalid), (1000, 0, 0, 0));
        assert_eq!(s.last_applied_seq(), 1000);
        s.expire(u64::MAX);
        s.apply(&cmd(1001, 20, InstructionKind::Clear, 0.0), 20 * S);
        assert_eq!(s.text(), ROUTE);
    }
}
