//! The paper's rule-based routing instructions (AsyncDriver fact sheet §4.2).
//!
//! Pure text generation on a path of poses, shared by the simulator (its observation builder and
//! training labels) and the LLM daemon (which composes the instruction from a received
//! [`SceneFrame`]'s reference path with [`frame_instruction`]). It is not part of the wire
//! contract (`asyncdriver-protocol`), only a reader of its scene message. Poses are any type
//! implementing [`PathPose`]; [`Pose2`] is the plain one.
//!
//! A path in the ego frame (x forward, y left) is cut into segments by the heading of each pose
//! relative to the current ego heading: above [`HEADING_THRESHOLD_RAD`] the path turns left,
//! below its negative it turns right, otherwise it goes straight. Each segment carries the path
//! length it covers, rounded to centimetres, and the text reads
//! `"go straight in 20.01 meters. turn left in 12.3 meters. "`.
//!
//! Sign convention: a positive heading (counter-clockwise) is a LEFT turn. The reference
//! training-data generator writes the words the other way round and swaps them back at training
//! time (with a quirk when both words occur); we generate the intended words directly.
//!
//! Two variants:
//! - [`instruction_label_from_future`]: the training label from the expert's next 8 s, with stop
//!   detection (a step of at most [`STOP_STEP_M`]) and the `ins_wo_stop` rewrite that drops stop
//!   segments and merges equal neighbours.
//! - [`runtime_instruction`]: at run time, from the reference path truncated to
//!   [`RUNTIME_PATH_LENGTH_M`]; a path shorter than [`MIN_PATH_LENGTH_M`] reads `"stop. "`.

#![warn(missing_docs)]

use asyncdriver_geometry::wrap_angle;
use asyncdriver_protocol::SceneFrame;
use std::fmt::Write;

/// A pose of a path: position (m) and heading (rad, counter-clockwise), in the ego frame.
pub trait PathPose: Copy {
    /// Position x (m).
    fn x(&self) -> f64;
    /// Position y (m).
    fn y(&self) -> f64;
    /// Heading (rad).
    fn heading(&self) -> f64;
    /// A pose made by interpolation ([`resample_poses`]).
    fn from_xyh(x: f64, y: f64, heading: f64) -> Self;
}

/// The plain [`PathPose`].
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Pose2 {
    /// Position x (m).
    pub x: f64,
    /// Position y (m).
    pub y: f64,
    /// Heading (rad).
    pub heading: f64,
}

impl Pose2 {
    /// The pose at (`x`, `y`) facing `heading`.
    pub const fn new(x: f64, y: f64, heading: f64) -> Self {
        Self { x, y, heading }
    }
}

impl PathPose for Pose2 {
    fn x(&self) -> f64 {
        self.x
    }
    fn y(&self) -> f64 {
        self.y
    }
    fn heading(&self) -> f64 {
        self.heading
    }
    fn from_xyh(x: f64, y: f64, heading: f64) -> Self {
        Self { x, y, heading }
    }
}

/// Heading (rad) beyond which a pose counts as turning.
pub const HEADING_THRESHOLD_RAD: f64 = 0.5;
/// Training labels: a step of at most this length (m, between 0.1 s poses) is standing still.
pub const STOP_STEP_M: f64 = 0.1;
/// Run time: a path shorter than this (m) reads "stop".
pub const MIN_PATH_LENGTH_M: f64 = 0.5;
/// Run time: the reference path is cut to this length (m) before the instruction is made.
pub const RUNTIME_PATH_LENGTH_M: f64 = 30.0;
/// Run time: the spacing (m) the reference path is resampled to before truncation, as the
/// reference planner's path rows are 0.1 m apart.
pub const RUNTIME_PATH_STEP_M: f64 = 0.1;

/// One navigation command.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Cmd {
    /// The path turns left (heading change beyond [`HEADING_THRESHOLD_RAD`]).
    TurnLeft,
    /// The path turns right.
    TurnRight,
    /// The path keeps its heading.
    GoStraight,
    /// The path does not move (or is too short to say).
    Stop,
}

impl Cmd {
    /// The command's words as they start a sentence of the instruction text.
    pub fn phrase(self) -> &'static str {
        match self {
            Cmd::TurnLeft => "turn left in ",
            Cmd::TurnRight => "turn right in ",
            Cmd::GoStraight => "go straight in ",
            Cmd::Stop => "stop. ",
        }
    }
}

/// A run of poses with the same command, and the path length it covers (m, rounded to 0.01 as
/// numpy's `round(·, 2)` does).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Segment {
    /// What the path does over this run.
    pub cmd: Cmd,
    /// The run's path length (m); 0 for a stop.
    pub distance_m: f64,
}

/// A sequence of segments, nearest first.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Instruction {
    /// The runs in order along the path.
    pub segments: Vec<Segment>,
}

impl Instruction {
    /// The single-segment "stop" instruction.
    pub fn stop() -> Self {
        Self { segments: vec![Segment { cmd: Cmd::Stop, distance_m: 0.0 }] }
    }

    /// Whether every segment says stop.
    pub fn is_stop(&self) -> bool {
        self.segments.iter().all(|s| s.cmd == Cmd::Stop)
    }

    /// The prompt text: `"<cmd> in <d> meters. "` per segment, `"stop. "` without a distance.
    pub fn to_text(&self) -> String {
        let mut out = String::new();
        for s in &self.segments {
            push_segment(&mut out, s);
        }
        out
    }

    /// The text of as many leading segments as fit in `max_bytes`; `true` when some were cut.
    pub fn to_text_within(&self, max_bytes: usize) -> (String, bool) {
        let mut out = String::new();
        let mut piece = String::new();
        for (i, s) in self.segments.iter().enumerate() {
            piece.clear();
            push_segment(&mut piece, s);
            if out.len() + piece.len() > max_bytes {
                return (out, i < self.segments.len());
            }
            out.push_str(&piece);
        }
        (out, false)
    }

    /// The `ins_wo_stop` rewrite used for training: stop segments are dropped and consecutive
    /// equal commands merged, their rounded distances summed and rounded again. An instruction
    /// that is all stops is returned unchanged.
    pub fn without_stops(&self) -> Instruction {
        let mut merged: Vec<Segment> = Vec::new();
        for s in self.segments.iter().filter(|s| s.cmd != Cmd::Stop) {
            match merged.last_mut() {
                Some(last) if last.cmd == s.cmd => last.distance_m += s.distance_m,
                _ => merged.push(*s),
            }
        }
        if merged.is_empty() {
            return self.clone();
        }
        for s in &mut merged {
            s.distance_m = round2(s.distance_m);
        }
        Instruction { segments: merged }
    }
}

fn push_segment(out: &mut String, s: &Segment) {
    out.push_str(s.cmd.phrase());
    if s.cmd != Cmd::Stop {
        // Writing to a String cannot fail.
        let _ = write!(out, "{} meters. ", python_float(s.distance_m));
    }
}

/// numpy's `round(x, 2)`: scale, round half to even, unscale.
pub fn round2(x: f64) -> f64 {
    (x * 100.0).round_ties_even() / 100.0
}

/// Python's `str(float)` for the values an instruction prints: the shortest decimal that reads
/// back as the same float, always with a fractional part ("12.0", not "12"). Rust's `{}` gives
/// the same shortest digits; Python would switch to exponent notation only below 1e-4 or from
/// 1e16 on, which rounded path lengths never reach.
pub fn python_float(x: f64) -> String {
    let s = format!("{x}");
    if s.contains(['.', 'e', 'E']) || !x.is_finite() { s } else { format!("{s}.0") }
}

/// Per-step lengths and their running sum, as numpy computes them (`norm` of the xy difference
/// is `sqrt(dx² + dy²)`, `cumsum` adds left to right).
fn steps_and_cumulative<P: PathPose>(path: &[P]) -> (Vec<f64>, Vec<f64>) {
    let steps: Vec<f64> = path
        .windows(2)
        .map(|w| {
            let dx = w[1].x() - w[0].x();
            let dy = w[1].y() - w[0].y();
            (dx * dx + dy * dy).sqrt()
        })
        .collect();
    let mut acc = 0.0;
    let cumulative = steps
        .iter()
        .map(|d| {
            acc += d;
            acc
        })
        .collect();
    (steps, cumulative)
}

/// The segmentation shared by both variants. Pose `k + 1`'s heading and step `k` (pose k to
/// k + 1) classify step k. A segment's distance runs from the current start to the cumulative
/// length before the change; a stop segment does not move the start, so the next segment's
/// distance includes whatever creeping the stop covered.
fn segments<P: PathPose>(path: &[P], classify: impl Fn(f64, f64) -> Cmd) -> Vec<Segment> {
    let (steps, cumulative) = steps_and_cumulative(path);
    let mut out = Vec::new();
    let mut current: Option<Cmd> = None;
    let mut start = 0.0;
    for (k, &step) in steps.iter().enumerate() {
        let cmd = classify(path[k + 1].heading(), step);
        match current {
            None => current = Some(cmd),
            Some(cur) if cur != cmd => {
                out.push(Segment { cmd: cur, distance_m: round2(cumulative[k - 1] - start) });
                if cur != Cmd::Stop {
                    start = cumulative[k - 1];
                }
                current = Some(cmd);
            }
            Some(_) => {}
        }
    }
    match (current, cumulative.last()) {
        (Some(cur), Some(&total)) => out.push(Segment { cmd: cur, distance_m: round2(total - start) }),
        // Fewer than two poses: no step to classify (the reference would raise here).
        _ => out.push(Segment { cmd: Cmd::Stop, distance_m: 0.0 }),
    }
    out
}

/// Run-time rule on a path in the ego frame: `stop` if the path is shorter than
/// [`MIN_PATH_LENGTH_M`], otherwise turn left / turn right / go straight by pose heading; no
/// stop detection.
pub fn instructions_from_path<P: PathPose>(path: &[P]) -> Instruction {
    let (_, cumulative) = steps_and_cumulative(path);
    if cumulative.last().is_none_or(|&total| total < MIN_PATH_LENGTH_M) {
        return Instruction::stop();
    }
    let classify = |heading: f64, _step: f64| {
        if heading > HEADING_THRESHOLD_RAD {
            Cmd::TurnLeft
        } else if heading < -HEADING_THRESHOLD_RAD {
            Cmd::TurnRight
        } else {
            Cmd::GoStraight
        }
    };
    Instruction { segments: segments(path, classify) }
}

/// The training generator's raw segments on the expert's future poses (ego frame, 0.1 s apart):
/// heading first, then a step of at most [`STOP_STEP_M`] is a stop.
pub fn label_segments<P: PathPose>(future: &[P]) -> Instruction {
    let classify = |heading: f64, step: f64| {
        if heading > HEADING_THRESHOLD_RAD {
            Cmd::TurnLeft
        } else if heading < -HEADING_THRESHOLD_RAD {
            Cmd::TurnRight
        } else if step > STOP_STEP_M {
            Cmd::GoStraight
        } else {
            Cmd::Stop
        }
    };
    Instruction { segments: segments(future, classify) }
}

/// The training label: [`label_segments`] of the expert's next 8 s (80 poses at 0.1 s, ego
/// frame of the current state), rewritten by [`Instruction::without_stops`].
pub fn instruction_label_from_future<P: PathPose>(future: &[P]) -> Instruction {
    label_segments(future).without_stops()
}

/// The reference planner's truncation: with `c[j]` the path length up to pose `j + 1`, keep the
/// poses before the last `j` with `c[j] < max_length_m`. (At 0.1 m spacing this keeps about
/// `max_length_m − 0.3` m of path.) Returns an empty slice when even the first step is too long.
pub fn truncate_path<P: PathPose>(path: &[P], max_length_m: f64) -> &[P] {
    let (_, cumulative) = steps_and_cumulative(path);
    let keep = cumulative.iter().rposition(|&c| c < max_length_m).unwrap_or(0);
    &path[..keep]
}

/// The run-time instruction from a reference path in the ego frame: resampled to
/// [`RUNTIME_PATH_STEP_M`] (the reference path's row spacing; the caller may pass any
/// spacing), truncated to [`RUNTIME_PATH_LENGTH_M`], then [`instructions_from_path`].
pub fn runtime_instruction<P: PathPose>(reference_path: &[P]) -> Instruction {
    let dense = resample_poses(reference_path, RUNTIME_PATH_STEP_M, RUNTIME_PATH_LENGTH_M + 1.0);
    instructions_from_path(truncate_path(&dense, RUNTIME_PATH_LENGTH_M))
}

/// Poses every `step` metres along a pose sequence (positions and headings interpolated
/// linearly, headings along the shorter arc), up to `max_length` metres.
pub fn resample_poses<P: PathPose>(path: &[P], step: f64, max_length: f64) -> Vec<P> {
    let Some(first) = path.first() else { return Vec::new() };
    let mut out = vec![*first];
    // Targets are k·step (not a running sum) so that long paths do not drift.
    let mut k = 1usize;
    let mut s0 = 0.0;
    for w in path.windows(2) {
        let (a, b) = (w[0], w[1]);
        let seg = (b.x() - a.x()).hypot(b.y() - a.y());
        let dh = wrap_angle(b.heading() - a.heading());
        loop {
            let target = k as f64 * step;
            if seg <= 0.0 || target > s0 + seg || target > max_length {
                break;
            }
            let t = (target - s0) / seg;
            out.push(P::from_xyh(a.x() + t * (b.x() - a.x()), a.y() + t * (b.y() - a.y()), a.heading() + t * dh));
            k += 1;
        }
        s0 += seg;
        if k as f64 * step > max_length {
            break;
        }
    }
    out
}

/// The run-time instruction from a received scene's reference path ([`runtime_instruction`]
/// on its points; `"stop. "` when the scene has no path).
pub fn frame_instruction(frame: &SceneFrame) -> Instruction {
    let path: Vec<Pose2> =
        frame.reference_path().iter().map(|p| Pose2::new(p.x as f64, p.y as f64, p.heading as f64)).collect();
    runtime_instruction(&path)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A path along a circle of signed radius `r` (positive = left) after `straight` metres.
    fn arc_path(straight: f64, r: f64, arc_len: f64, step: f64) -> Vec<Pose2> {
        let total = straight + arc_len;
        let n = (total / step).round() as usize;
        (0..=n)
            .map(|i| {
                let s = i as f64 * step;
                if s <= straight {
                    Pose2::new(s, 0.0, 0.0)
                } else {
                    let phi = (s - straight) / r;
                    Pose2::new(straight + r * phi.sin(), r * (1.0 - phi.cos()), phi)
                }
            })
            .collect()
    }

    #[test]
    fn straight_path_reads_go_straight() {
        let path: Vec<Pose2> = (0..=40).map(|i| Pose2::new(i as f64, 0.0, 0.0)).collect();
        let ins = instructions_from_path(&path);
        assert_eq!(ins.to_text(), "go straight in 40.0 meters. ");
    }

    #[test]
    fn left_and_right_curves_read_left_and_right() {
        let left = instructions_from_path(&arc_path(10.0, 10.0, 15.0, 0.1));
        let text = left.to_text();
        assert!(text.starts_with("go straight in ") && text.contains("turn left in "), "{text}");
        assert!(!text.contains("right"), "{text}");
        // Heading passes 0.5 rad after 5 m of arc: the straight part covers 10 + 5 m.
        assert_eq!(left.segments[0], Segment { cmd: Cmd::GoStraight, distance_m: 15.0 });
        assert_eq!(left.segments[1].cmd, Cmd::TurnLeft);
        assert!((left.segments[1].distance_m - 10.0).abs() <= 0.11, "{:?}", left.segments);

        let right = instructions_from_path(&arc_path(10.0, -10.0, 15.0, 0.1));
        let text = right.to_text();
        assert!(text.contains("turn right in ") && !text.contains("left"), "{text}");
    }

    #[test]
    fn stationary_and_short_paths_read_stop() {
        let still = vec![Pose2::new(0.0, 0.0, 0.0); 30];
        assert_eq!(instructions_from_path(&still).to_text(), "stop. ");
        let short: Vec<Pose2> = (0..5).map(|i| Pose2::new(0.1 * i as f64, 0.0, 0.0)).collect();
        assert_eq!(instructions_from_path(&short).to_text(), "stop. ");
        assert_eq!(instructions_from_path::<Pose2>(&[]).to_text(), "stop. ");
        assert_eq!(runtime_instruction(&[Pose2::default()]).to_text(), "stop. ");
    }

    #[test]
    fn text_format_matches_python() {
        let ins = Instruction {
            segments: vec![
                Segment { cmd: Cmd::TurnLeft, distance_m: round2(12.3) },
                Segment { cmd: Cmd::GoStraight, distance_m: round2(20.0149) },
            ],
        };
        assert_eq!(ins.to_text(), "turn left in 12.3 meters. go straight in 20.01 meters. ");
        assert_eq!(python_float(0.0), "0.0");
        assert_eq!(python_float(7.0), "7.0");
        assert_eq!(python_float(round2(0.125)), "0.12"); // half to even
        // numpy scales before rounding: 2.675 (2.67499… in binary) · 100 rounds to 267.5, which
        // rounds to even, 268. Python's built-in round would say 2.67; numpy says 2.68.
        assert_eq!(python_float(round2(2.675)), "2.68");
        assert_eq!(python_float(round2(16.055)), "16.06");
        assert_eq!(python_float(round2(1.0 / 3.0)), "0.33");
    }

    #[test]
    fn text_within_capacity_cuts_whole_segments() {
        let seg = Segment { cmd: Cmd::GoStraight, distance_m: 10.5 };
        let ins = Instruction { segments: vec![seg; 3] };
        let one = "go straight in 10.5 meters. ";
        assert_eq!(ins.to_text_within(one.len() * 2 + 5), (one.repeat(2), true));
        assert_eq!(ins.to_text_within(1000), (one.repeat(3), false));
    }

    #[test]
    fn training_label_detects_stops_and_merges_them_away() {
        // 2 s at 5 m/s, 3 s standing, 3 s at 5 m/s: 80 future poses at 0.1 s.
        let mut x = 0.0;
        let future: Vec<Pose2> = (0..80)
            .map(|k| {
                let v = if (20..50).contains(&k) { 0.0 } else { 5.0 };
                x += v * 0.1;
                Pose2::new(x, 0.0, 0.0)
            })
            .collect();
        let raw = label_segments(&future);
        let cmds: Vec<Cmd> = raw.segments.iter().map(|s| s.cmd).collect();
        assert_eq!(cmds, [Cmd::GoStraight, Cmd::Stop, Cmd::GoStraight]);
        assert_eq!(raw.to_text(), "go straight in 9.5 meters. stop. go straight in 15.0 meters. ");
        let label = instruction_label_from_future(&future);
        assert_eq!(label.to_text(), "go straight in 24.5 meters. ");
        // A stationary expert keeps its stop.
        let still = vec![Pose2::default(); 80];
        assert_eq!(instruction_label_from_future(&still).to_text(), "stop. ");
        // Left is positive heading in the label too.
        let turning: Vec<Pose2> = (0..80).map(|k| Pose2::new(k as f64 * 0.5, 0.0, 0.01 * k as f64)).collect();
        assert!(instruction_label_from_future(&turning).to_text().contains("turn left"));
    }

    #[test]
    fn runtime_truncation_follows_the_reference_rule() {
        // 0.125 m steps are exact in binary, so the cumulative lengths are exact too.
        let path: Vec<Pose2> = (0..=400).map(|i| Pose2::new(0.125 * i as f64, 0.0, 0.0)).collect();
        // Last j with c[j] = 0.125 (j + 1) < 30 is j = 238; poses 0..238 are kept (29.625 m).
        assert_eq!(truncate_path(&path, 30.0).len(), 238);
        assert!(truncate_path(&path, 0.1).is_empty());

        let fine: Vec<Pose2> = (0..=600).map(|i| Pose2::new(0.1 * i as f64, 0.0, 0.0)).collect();
        let ins = runtime_instruction(&fine);
        assert_eq!(ins.segments.len(), 1);
        assert_eq!(ins.segments[0].cmd, Cmd::GoStraight);
        assert!((ins.segments[0].distance_m - 29.7).abs() <= 0.1 + 1e-9, "{ins:?}");
        // A coarse 1 m path is densified first, so it reads the same.
        let coarse: Vec<Pose2> = (0..=60).map(|i| Pose2::new(i as f64, 0.0, 0.0)).collect();
        assert_eq!(runtime_instruction(&coarse).to_text(), ins.to_text());
    }

    #[test]
    fn resampling_keeps_spacing_and_heading() {
        let path = [Pose2::new(0.0, 0.0, 0.0), Pose2::new(1.0, 0.0, 0.0), Pose2::new(1.0, 1.0, 1.0)];
        let r = resample_poses(&path, 0.25, 10.0);
        assert_eq!(r.len(), 9);
        assert!((r[6].y - 0.5).abs() < 1e-12 && (r[6].heading - 0.5).abs() < 1e-12);
        assert_eq!(resample_poses(&path, 0.25, 0.6).len(), 3);
    }

    #[test]
    fn frame_instruction_reads_the_reference_path() {
        let mut f = SceneFrame::boxed_zeroed();
        assert_eq!(frame_instruction(&f).to_text(), "stop. ");
        for k in 0..60 {
            f.reference_path[k] =
                asyncdriver_protocol::RoutePoint { x: k as f32, ..asyncdriver_protocol::RoutePoint::ZERO };
        }
        f.reference_path_len = 60;
        let fine: Vec<Pose2> = (0..=600).map(|i| Pose2::new(0.1 * i as f64, 0.0, 0.0)).collect();
        assert_eq!(frame_instruction(&f).to_text(), runtime_instruction(&fine).to_text());
        // A left bend 10 m ahead reads "turn left" after going straight.
        for k in 10..60 {
            let phi = (k - 10) as f32 / 10.0;
            f.reference_path[k] = asyncdriver_protocol::RoutePoint {
                x: 10.0 + 10.0 * phi.sin(),
                y: 10.0 * (1.0 - phi.cos()),
                heading: phi,
                ..asyncdriver_protocol::RoutePoint::ZERO
            };
        }
        let text = frame_instruction(&f).to_text();
        assert!(text.starts_with("go straight in ") && text.contains("turn left in "), "{text}");
    }
}
