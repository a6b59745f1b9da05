//! Whether an operator's manoeuvre exists in the scene, read from the vectorised map alone.
//!
//! The daemon has no lane graph: it sees the [`SceneFrame`]'s lane baselines (whole centerlines
//! of the lanes and connectors within the map radius, in the ego frame: x ahead, y left). From
//! them it answers two questions, and it answers [`Feasibility::Unknown`] whenever the view does
//! not settle them, because a command that may still become possible is never refused:
//!
//! - **Lane change.** The ego's lane is the baseline nearest the ego that runs its way. A lane
//!   exists on the commanded side when another baseline runs beside it ([`BESIDE_M`] to the side,
//!   heading within [`BESIDE_HEADING_RAD`]) for at least [`BESIDE_SPAN_M`] within
//!   [`BESIDE_WINDOW_M`] of the ego's station.
//! - **Turn or go straight.** From the end of the ego's lane the baselines that start there are
//!   its successors; the lanes that end beside it (same heading, level with it) form its approach
//!   and their successors count too, so an exit reached from another lane of the approach is
//!   possible (after a lane change). A junction is where a successor of the approach turns. Each successor's movement is its heading change, classified as the
//!   simulator classifies a connector (straight within 30°, a turn between 45° and 135°). Where
//!   every successor goes straight on the road only continues: the walk follows the ego's lane
//!   on, up to [`MAX_WALK_LANES`] lanes.
//!
//! A manoeuvre found impossible is refused by [`crate::instructions::InstructionState`]: it is
//! dropped from the prompt and counted.

use asyncdriver_geometry::wrap_angle;
use asyncdriver_protocol::SceneFrame;
use asyncdriver_protocol::dims::{LANE_POINTS, lane};
use std::f64::consts::PI;

/// Lateral offset of a lane beside the ego's (m): its centerline is one lane width away.
pub const BESIDE_M: std::ops::RangeInclusive<f64> = 2.2..=5.5;
/// Largest heading difference of a lane beside the ego's (rad): 20°.
pub const BESIDE_HEADING_RAD: f64 = PI / 9.0;
/// Stations around the ego's at which the lane beside is looked for (m).
pub const BESIDE_WINDOW_M: f64 = 15.0;
/// How far a lane must run beside the ego's to count (m): a connector that only starts level
/// with the ego's lane and then turns away is no lane to change into.
pub const BESIDE_SPAN_M: f64 = 12.0;
/// Largest distance from the ego to the centerline of its own lane (m).
pub const OWN_LANE_M: f64 = 2.5;
/// Largest gap between a lane's end and its successor's start (m).
pub const SUCCESSOR_GAP_M: f64 = 1.0;
/// Lanes followed along the ego's lane before the answer is "not in view".
pub const MAX_WALK_LANES: usize = 8;

/// What the scene says about a command.
#[derive(Debug, Clone, PartialEq)]
pub enum Feasibility {
    /// The manoeuvre exists in the scene.
    Feasible,
    /// It does not: the reason, for the log.
    Infeasible(&'static str),
    /// The scene does not show it either way (no lane under the ego, no junction in view).
    Unknown,
}

/// Where a manoeuvre leads, as the daemon distinguishes them.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Movement {
    /// A left turn: heading change between 45° and 135° to the left.
    Left,
    /// Straight on: heading change within 30°.
    Straight,
    /// A right turn: heading change between 45° and 135° to the right.
    Right,
}

impl Movement {
    /// The simulator's classification of a heading change (rad, positive left).
    pub fn of_heading_change(delta: f64) -> Option<Self> {
        let d = wrap_angle(delta);
        if d.abs() < PI / 6.0 {
            Some(Movement::Straight)
        } else if d > PI / 4.0 && d < 3.0 * PI / 4.0 {
            Some(Movement::Left)
        } else if d < -PI / 4.0 && d > -3.0 * PI / 4.0 {
            Some(Movement::Right)
        } else {
            None
        }
    }
}

/// One lane baseline of the frame as `(x, y, heading)` points.
struct Baseline {
    points: Vec<[f64; 3]>,
    /// The points' positions and cumulative arc lengths, for projections.
    xy: Vec<[f64; 2]>,
    s: Vec<f64>,
}

impl Baseline {
    fn new(points: Vec<[f64; 3]>) -> Self {
        let xy: Vec<[f64; 2]> = points.iter().map(|p| [p[0], p[1]]).collect();
        let s = asyncdriver_geometry::arc_lengths(&xy);
        Self { points, xy, s }
    }

    fn start(&self) -> [f64; 3] {
        self.points[0]
    }

    fn end(&self) -> [f64; 3] {
        self.points[self.points.len() - 1]
    }

    /// Heading change from the first segment to the last (rad, positive left).
    fn heading_change(&self) -> f64 {
        // The last point repeats the previous segment's heading; the first is its own segment's.
        wrap_angle(self.end()[2] - self.start()[2])
    }

    /// `(station, signed lateral offset, heading)` of the nearest point of the baseline to `p`
    /// (lateral positive to the left of the baseline), or `None` when every point is the same.
    fn project(&self, p: [f64; 2]) -> Option<(f64, f64, f64)> {
        let hit = asyncdriver_geometry::nearest_point(&self.xy, p)?;
        let (a, b) = (self.xy[hit.segment], self.xy[hit.segment + 1]);
        Some((hit.station(&self.s), hit.signed_distance(), (b[1] - a[1]).atan2(b[0] - a[0])))
    }

    /// `(x, y, heading)` at arc length `s` (clamped to the baseline).
    fn point_at(&self, s: f64) -> [f64; 3] {
        let mut rest = s.max(0.0);
        for w in self.points.windows(2) {
            let (a, b) = (w[0], w[1]);
            let len = ((b[0] - a[0]).powi(2) + (b[1] - a[1]).powi(2)).sqrt();
            if len < 1e-6 {
                continue;
            }
            if rest <= len {
                let u = rest / len;
                return [a[0] + u * (b[0] - a[0]), a[1] + u * (b[1] - a[1]), (b[1] - a[1]).atan2(b[0] - a[0])];
            }
            rest -= len;
        }
        self.end()
    }

    fn length(&self) -> f64 {
        self.s.last().copied().unwrap_or(0.0)
    }
}

/// The frame's lane baselines; rows with non-finite points are left out.
fn baselines(frame: &SceneFrame) -> Vec<Baseline> {
    let n = (frame.lane_count as usize).min(frame.map_lanes.len());
    frame.map_lanes[..n]
        .iter()
        .filter_map(|row| {
            let points: Vec<[f64; 3]> =
                row.iter().map(|p| [p[lane::X] as f64, p[lane::Y] as f64, p[lane::HEADING] as f64]).collect();
            let finite = points.iter().all(|p| p.iter().all(|v| v.is_finite()));
            (finite && points.len() == LANE_POINTS).then(|| Baseline::new(points))
        })
        .collect()
}

/// The baseline under the ego (nearest to the origin, running the ego's way).
fn own_lane(lanes: &[Baseline]) -> Option<usize> {
    lanes
        .iter()
        .enumerate()
        .filter_map(|(i, l)| {
            let (_, lateral, heading) = l.project([0.0, 0.0])?;
            (lateral.abs() <= OWN_LANE_M && wrap_angle(heading).abs() < PI / 5.0).then_some((lateral.abs(), i))
        })
        .min_by(|a, b| a.0.total_cmp(&b.0))
        .map(|(_, i)| i)
}

/// Whether the lane on `left` (or the right) of the ego's lane exists: another baseline runs
/// beside the ego's lane, seen from the ego's lane every metre of the window around the car.
pub fn lane_change(frame: &SceneFrame, left: bool) -> Feasibility {
    let lanes = baselines(frame);
    let Some(own) = own_lane(&lanes) else { return Feasibility::Unknown };
    let base = &lanes[own];
    let Some((s0, _, _)) = base.project([0.0, 0.0]) else { return Feasibility::Unknown };
    let length = base.length();
    let side = if left { 1.0 } else { -1.0 };
    let from = (s0 - BESIDE_WINDOW_M).max(0.0);
    let to = (s0 + BESIDE_WINDOW_M).min(length);
    let stations: Vec<f64> = (0..).map(|k| from + k as f64).take_while(|&s| s <= to).collect();
    let beside = lanes.iter().enumerate().filter(|&(i, _)| i != own).any(|(_, l)| {
        // Stations of the ego's lane at which this baseline runs beside it on the commanded side:
        // the ego's lane is then on the other side of it, one lane width away, running its way.
        let along: Vec<f64> = stations
            .iter()
            .copied()
            .filter(|&s| {
                let p = base.point_at(s);
                l.project([p[0], p[1]]).is_some_and(|(_, lateral, heading)| {
                    BESIDE_M.contains(&(-side * lateral)) && wrap_angle(p[2] - heading).abs() <= BESIDE_HEADING_RAD
                })
            })
            .collect();
        along.last().zip(along.first()).is_some_and(|(hi, lo)| hi - lo >= BESIDE_SPAN_M)
    });
    if beside {
        Feasibility::Feasible
    } else if left {
        Feasibility::Infeasible("no lane to the left of the ego's lane")
    } else {
        Feasibility::Infeasible("no lane to the right of the ego's lane")
    }
}

/// Whether the next junction ahead of the ego has an exit of `movement` from its approach.
pub fn turn(frame: &SceneFrame, movement: Movement) -> Feasibility {
    let lanes = baselines(frame);
    let Some(mut current) = own_lane(&lanes) else { return Feasibility::Unknown };
    let near = |a: [f64; 3], b: [f64; 3]| ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)).sqrt() <= SUCCESSOR_GAP_M;
    let successors_of = |i: usize| -> Vec<usize> {
        let end = lanes[i].end();
        (0..lanes.len())
            .filter(|&j| {
                j != i && near(lanes[j].start(), end) && wrap_angle(lanes[j].start()[2] - end[2]).abs() < PI / 3.0
            })
            .collect()
    };
    for _ in 0..MAX_WALK_LANES {
        let end = lanes[current].end();
        // The approach: the ego's lane and the lanes that end level with it, beside it.
        let approach: Vec<usize> = (0..lanes.len())
            .filter(|&j| {
                let e = lanes[j].end();
                let (dx, dy) = (e[0] - end[0], e[1] - end[1]);
                let (c, s) = (end[2].cos(), end[2].sin());
                let along = dx * c + dy * s;
                let across = -dx * s + dy * c;
                j == current || (along.abs() < 3.0 && across.abs() < 12.0 && wrap_angle(e[2] - end[2]).abs() < PI / 9.0)
            })
            .collect();
        let own_successors = successors_of(current);
        let movements: Vec<Option<Movement>> = approach
            .iter()
            .flat_map(|&a| successors_of(a))
            .map(|j| Movement::of_heading_change(lanes[j].heading_change()))
            .collect();
        let junction = movements.iter().any(|m| *m != Some(Movement::Straight));
        if junction {
            return if movements.contains(&Some(movement)) {
                Feasibility::Feasible
            } else {
                Feasibility::Infeasible(match movement {
                    Movement::Left => "the next junction has no exit to the left",
                    Movement::Straight => "the next junction has no exit straight on",
                    Movement::Right => "the next junction has no exit to the right",
                })
            };
        }
        // The road only goes on: follow the ego's lane (no successor in view: not known).
        match own_successors.first() {
            Some(&next) => current = next,
            None => return Feasibility::Unknown,
        }
    }
    Feasibility::Unknown
}

/// Scene builders for the tests of this crate.
#[cfg(test)]
pub(crate) mod testing {
    use super::*;

    /// Writes a polyline from `a` with heading `h0` through a circular arc of total heading
    /// change `turn` and length `len` into row `row`.
    pub(crate) fn put_arc(frame: &mut SceneFrame, row: usize, a: [f64; 2], h0: f64, turn: f64, len: f64) -> [f64; 3] {
        let mut p = a;
        let mut h = h0;
        let step = len / (LANE_POINTS - 1) as f64;
        let dh = turn / (LANE_POINTS - 1) as f64;
        let mut pts = vec![];
        for _ in 0..LANE_POINTS {
            pts.push(p);
            p = [p[0] + step * (h + dh / 2.0).cos(), p[1] + step * (h + dh / 2.0).sin()];
            h += dh;
        }
        for k in 0..LANE_POINTS {
            let (q, r) = if k + 1 < LANE_POINTS { (pts[k], pts[k + 1]) } else { (pts[k - 1], pts[k]) };
            let out = &mut frame.map_lanes[row][k];
            out[lane::X] = pts[k][0] as f32;
            out[lane::Y] = pts[k][1] as f32;
            out[lane::HEADING] = (r[1] - q[1]).atan2(r[0] - q[0]) as f32;
        }
        frame.lane_count = frame.lane_count.max(row as u32 + 1);
        let last = pts[LANE_POINTS - 1];
        [last[0], last[1], h0 + turn]
    }
}

#[cfg(test)]
mod tests {
    use super::testing::put_arc as put;
    use super::*;

    /// A two-lane road ahead (the ego's lane and one to its left) ending 40 m ahead at a
    /// junction whose exits from the ego's lane are `exits` (heading changes).
    fn junction(exits: &[f64], left_lane: bool) -> Box<SceneFrame> {
        let mut f = SceneFrame::boxed_zeroed();
        let end = put(&mut f, 0, [-20.0, 0.0], 0.0, 0.0, 60.0);
        let mut row = 1;
        if left_lane {
            put(&mut f, row, [-20.0, 3.5], 0.0, 0.0, 60.0);
            row += 1;
        }
        for &t in exits {
            put(&mut f, row, [end[0], end[1]], 0.0, t, 18.0);
            row += 1;
        }
        // An oncoming lane to the right is not a lane beside.
        put(&mut f, row, [40.0, -3.5], PI, 0.0, 60.0);
        f
    }

    #[test]
    fn lane_beside_is_found_on_its_side_only() {
        let f = junction(&[0.0], true);
        assert_eq!(lane_change(&f, true), Feasibility::Feasible);
        assert!(matches!(lane_change(&f, false), Feasibility::Infeasible(_)));
        let f = junction(&[0.0], false);
        assert!(matches!(lane_change(&f, true), Feasibility::Infeasible(_)));
    }

    #[test]
    fn a_connector_that_turns_away_is_no_lane_beside() {
        // The ego on a right-turn connector; a straight connector starts level with it, 3.5 m left.
        let mut f = SceneFrame::boxed_zeroed();
        put(&mut f, 0, [-2.7, 0.0], 0.0, -PI / 2.0, 22.0);
        put(&mut f, 1, [-2.7, 3.5], 0.0, 0.0, 44.0);
        assert!(matches!(lane_change(&f, true), Feasibility::Infeasible(_)));
    }

    #[test]
    fn junction_exits_decide_turns() {
        let f = junction(&[PI / 2.0, 0.0, -PI / 2.0], false);
        for m in [Movement::Left, Movement::Straight, Movement::Right] {
            assert_eq!(turn(&f, m), Feasibility::Feasible, "{m:?}");
        }
        // A T-junction's stem: no straight exit.
        let f = junction(&[PI / 2.0, -PI / 2.0], false);
        assert!(matches!(turn(&f, Movement::Straight), Feasibility::Infeasible(_)));
        // One exit that turns right is a junction too.
        let f = junction(&[-PI / 2.0], false);
        assert!(matches!(turn(&f, Movement::Left), Feasibility::Infeasible(_)));
        assert_eq!(turn(&f, Movement::Right), Feasibility::Feasible);
    }

    #[test]
    fn an_exit_from_the_lane_beside_counts() {
        // The left lane has the left turn; the ego's lane goes straight only.
        let mut f = junction(&[0.0], true);
        let row = f.lane_count as usize;
        put(&mut f, row, [40.0, 3.5], 0.0, PI / 2.0, 15.0);
        assert_eq!(turn(&f, Movement::Left), Feasibility::Feasible);
        assert!(matches!(turn(&f, Movement::Right), Feasibility::Infeasible(_)));
    }

    #[test]
    fn a_road_without_a_junction_in_view_is_not_known() {
        let mut f = SceneFrame::boxed_zeroed();
        let end = put(&mut f, 0, [-20.0, 0.0], 0.0, 0.0, 50.0);
        put(&mut f, 1, [end[0], end[1]], 0.0, 0.1, 50.0);
        assert_eq!(turn(&f, Movement::Left), Feasibility::Unknown);
        // No lane under the ego at all.
        let f = SceneFrame::boxed_zeroed();
        assert_eq!(turn(&f, Movement::Left), Feasibility::Unknown);
        assert_eq!(lane_change(&f, true), Feasibility::Unknown);
        // NaN rows are left out, not trusted.
        let mut f = junction(&[PI / 2.0], true);
        f.map_lanes[1][10][lane::X] = f32::NAN;
        assert!(matches!(lane_change(&f, true), Feasibility::Infeasible(_)));
    }
}
