//! Road and map builders: multi-lane streets with smooth curves, signalised 4-way and T
//! intersections with crosswalks and stop lines, mid-block zebra crossings and kerb-side
//! pickup/drop-off lay-bys, all on the shared [`Map`] lane graph.
//!
//! Geometry conventions: right-hand traffic, lane width [`LANE_WIDTH`]. A street is built around
//! an *axis* polyline (the line between the two directions of travel); forward lanes lie to the
//! right of the axis, backward lanes to the right of the reversed axis. Lane index 0 is always
//! the leftmost lane of its direction (next to the axis), matching the left-to-right order of
//! [`Roadblock::lanes`]. Curves are built from a curvature profile with linear ramps (clothoid
//! transitions), so that curvature, and with it yaw rate and lateral acceleration, changes
//! continuously along every lane.

use crate::geometry::{Polyline, Pose, wrap_angle};
use crate::map::{
    Area, Crosswalk, Intersection, IntersectionId, Lane, LaneId, LaneKind, Map, MapError, Roadblock, RoadblockId,
    RoadblockKind, StopLine,
};
use std::f64::consts::{FRAC_PI_2, PI};

/// Lane width (m).
pub const LANE_WIDTH: f64 = 3.5;
/// Vertex spacing on curved pieces (m).
const CURVE_STEP: f64 = 1.0;
/// Vertex spacing on straight pieces (m); straights need few vertices, but roadblock splits
/// land on vertices.
const STRAIGHT_STEP: f64 = 10.0;
/// Length of a corridor roadblock (m) before the street is split into the next one.
const ROADBLOCK_LENGTH: f64 = 90.0;
/// Depth of a crosswalk across the road (m).
pub const CROSSWALK_DEPTH: f64 = 4.0;
/// Clearance between the intersection box and its crosswalks (m).
const CROSSWALK_SETBACK: f64 = 0.5;
/// Extra space between a crosswalk and the stop line at the lane end (m).
const STOP_LINE_SETBACK: f64 = 1.0;
/// Depth of a stop-line polygon along the lane (m).
const STOP_LINE_DEPTH: f64 = 0.5;
/// Kerb radius margin added to the intersection box beyond the crossing road's width (m).
/// Together with the crosswalk and stop-line setbacks it sets the tangent length of the
/// tightest right turn (rightmost lane into the rightmost lane of the widest crossing road):
/// 0.5·[`LANE_WIDTH`] + 6 + 5.5 = 13.25 m, which gives a minimum radius of about 10.4 m with
/// the clothoid ramps of [`turn_curve`], as on urban corners where a car turns right at
/// 4–5 m/s; left turns sweep across the box and come out wider (about 13 m and more).
const CORNER_MARGIN: f64 = 6.0;
/// Smallest turning radius any intersection connector has (m).
pub const MIN_TURN_RADIUS: f64 = 10.0;
/// Depth of a pickup/drop-off lay-by outside the rightmost lane (m).
pub const LAYBY_DEPTH: f64 = 3.0;
/// Lateral distance of a sidewalk path from the road edge (m).
pub const SIDEWALK_OFFSET: f64 = 2.0;

/// Accumulates lanes and roadblocks with dense ids.
#[derive(Debug, Default)]
pub struct MapBuilder {
    /// The map under construction; lane and roadblock ids are indices into its vectors.
    pub map: Map,
}

impl MapBuilder {
    /// An empty builder.
    pub fn new() -> Self {
        Self::default()
    }

    /// Appends an empty roadblock of `kind` (inside `intersection` for a connector roadblock) and
    /// returns its id.
    pub fn add_roadblock(&mut self, kind: RoadblockKind, intersection: Option<IntersectionId>) -> RoadblockId {
        let id = self.map.roadblocks.len();
        self.map.roadblocks.push(Roadblock {
            id,
            kind,
            lanes: vec![],
            successors: vec![],
            predecessors: vec![],
            intersection,
        });
        id
    }

    /// Adds a lane of width [`LANE_WIDTH`] whose boundaries are the centreline offset by half a
    /// width; appends it to its roadblock, so callers add lanes left to right.
    pub fn add_lane(
        &mut self,
        kind: LaneKind,
        roadblock: RoadblockId,
        centerline: Polyline,
        speed_limit: f64,
    ) -> LaneId {
        let id = self.map.lanes.len();
        let left = centerline.offset(LANE_WIDTH / 2.0);
        let right = centerline.offset(-LANE_WIDTH / 2.0);
        self.map.lanes.push(Lane::new(id, kind, roadblock, centerline, left, right, Some(speed_limit)));
        self.map.roadblocks[roadblock].lanes.push(id);
        id
    }

    /// Connects `from` → `to` in the lane graph and their roadblocks in the roadblock graph.
    pub fn link(&mut self, from: LaneId, to: LaneId) {
        push_unique(&mut self.map.lanes[from].successors, to);
        push_unique(&mut self.map.lanes[to].predecessors, from);
        let (rf, rt) = (self.map.lanes[from].roadblock, self.map.lanes[to].roadblock);
        push_unique(&mut self.map.roadblocks[rf].successors, rt);
        push_unique(&mut self.map.roadblocks[rt].predecessors, rf);
    }

    /// Marks lanes of one roadblock, given left to right, as each other's neighbours.
    pub fn set_neighbours(&mut self, left_to_right: &[LaneId]) {
        for w in left_to_right.windows(2) {
            self.map.lanes[w[0]].right_neighbor = Some(w[1]);
            self.map.lanes[w[1]].left_neighbor = Some(w[0]);
        }
    }

    /// A copy of the map so far with its spatial index built, for generators that query it
    /// (crosswalk crossings, lane look-ups) before the map is finished.
    pub fn indexed_view(&self) -> Map {
        let mut m = self.map.clone();
        m.build_index();
        m
    }

    /// Checks the map (`Map::validate`: ids, references, derived geometry) and returns it.
    pub fn finish(mut self) -> Result<Map, MapError> {
        self.map.validate()?;
        Ok(self.map)
    }
}

fn push_unique<T: PartialEq>(v: &mut Vec<T>, x: T) {
    if !v.contains(&x) {
        v.push(x);
    }
}

/// One piece of a street axis.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Piece {
    /// A straight of the given length (m).
    Straight(f64),
    /// A curve turning by `angle` (rad, positive = left) with minimum radius `radius` (m);
    /// curvature ramps linearly over `ramp` metres at each end.
    Curve {
        /// Radius of the constant-curvature middle (m).
        radius: f64,
        /// Total heading change (rad, positive = left).
        angle: f64,
        /// Length of each linear curvature ramp (m), capped at the curve's arc length.
        ramp: f64,
    },
}

/// Integrates a sequence of pieces from `start` into an axis polyline. Returns the polyline
/// and the arc length at which each piece ends.
pub fn build_axis(start: Pose, pieces: &[Piece]) -> (Polyline, Vec<f64>) {
    let mut pts = vec![[start.x, start.y]];
    let mut ends = Vec::with_capacity(pieces.len());
    let (mut x, mut y, mut h, mut s) = (start.x, start.y, start.heading, 0.0);
    for piece in pieces {
        match *piece {
            Piece::Straight(len) => {
                let n = (len / STRAIGHT_STEP).ceil().max(1.0) as usize;
                let ds = len / n as f64;
                for _ in 0..n {
                    x += ds * h.cos();
                    y += ds * h.sin();
                    pts.push([x, y]);
                }
                s += len;
            }
            Piece::Curve { radius, angle, ramp } => {
                let kappa = angle.signum() / radius;
                // Total turn = κ·(L_const + L_ramp) for a trapezoidal curvature profile.
                let turn_len = angle.abs() * radius;
                let ramp = ramp.min(turn_len);
                let const_len = turn_len - ramp;
                let total = const_len + 2.0 * ramp;
                let n = (total / CURVE_STEP).ceil().max(1.0) as usize;
                let ds = total / n as f64;
                let k_at = |u: f64| {
                    if ramp <= 0.0 { kappa } else { kappa * (u / ramp).min(1.0).min((total - u) / ramp).max(0.0) }
                };
                for i in 0..n {
                    // Midpoint rule on curvature keeps the integrated heading exact for the
                    // piecewise-linear profile up to O(ds²).
                    let u = (i as f64 + 0.5) * ds;
                    let dh = k_at(u) * ds;
                    let hm = h + dh / 2.0;
                    x += ds * hm.cos();
                    y += ds * hm.sin();
                    h += dh;
                    pts.push([x, y]);
                }
                s += total;
            }
        }
        ends.push(s);
    }
    (Polyline::new(pts), ends)
}

/// Heading at arc length `s`, interpolated between vertex tangents so that it is continuous.
/// Returns `(heading, curvature)`; curvature is the heading change per metre on the segment.
pub fn smooth_heading(path: &Polyline, s: f64) -> (f64, f64) {
    let pts = path.points();
    let cs = path.cumulative_s();
    let n = pts.len();
    if n < 2 {
        return (0.0, 0.0);
    }
    let s = s.clamp(0.0, path.length());
    let i = cs.partition_point(|&v| v <= s).saturating_sub(1).min(n - 2);
    let seg_h = |j: usize| (pts[j + 1][1] - pts[j][1]).atan2(pts[j + 1][0] - pts[j][0]);
    let vertex_h = |j: usize| {
        if j == 0 {
            seg_h(0)
        } else if j >= n - 1 {
            seg_h(n - 2)
        } else {
            let a = seg_h(j - 1);
            a + 0.5 * wrap_angle(seg_h(j) - a)
        }
    };
    let h0 = vertex_h(i);
    let h1 = vertex_h(i + 1);
    let len = (cs[i + 1] - cs[i]).max(1e-9);
    let t = ((s - cs[i]) / len).clamp(0.0, 1.0);
    let dh = wrap_angle(h1 - h0);
    (wrap_angle(h0 + t * dh), dh / len)
}

/// A pose on a path with continuous heading.
pub fn smooth_pose(path: &Polyline, s: f64) -> Pose {
    let p = path.point_at(s);
    let (h, _) = smooth_heading(path, s);
    Pose::new(p[0], p[1], h)
}

/// Which side of the street an element lies on.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Side {
    /// The forward direction: along the axis, lanes right of it.
    Forward,
    /// The backward direction: against the axis, lanes left of it.
    Backward,
}

/// Specification of a street.
#[derive(Debug, Clone)]
pub struct CorridorSpec {
    /// Pose of the axis start (global frame); the forward direction is its heading.
    pub start: Pose,
    /// Axis pieces, in order from `start`.
    pub pieces: Vec<Piece>,
    /// Lanes in the forward direction (along the axis, right of it).
    pub forward_lanes: usize,
    /// Lanes in the backward direction (against the axis, left of it); 0 for a one-way street.
    pub backward_lanes: usize,
    /// Speed limit (m/s) of every lane.
    pub speed_limit: f64,
    /// Axis arc length of a mid-block zebra crossing's centre line, if any.
    pub crosswalk_at: Option<f64>,
    /// Axis arc-length range of a pickup/drop-off lay-by on the forward kerb, if any.
    pub pudo: Option<(f64, f64)>,
}

/// A built street: the axis and its lanes.
#[derive(Debug, Clone)]
pub struct Corridor {
    /// The axis polyline between the two directions (global frame).
    pub axis: Polyline,
    /// `forward[j]` = chain of lanes (one per roadblock, in travel order) of forward lane index j.
    pub forward: Vec<Vec<LaneId>>,
    /// `backward[j]` = chain of lanes (one per roadblock, in travel order) of backward lane index j.
    pub backward: Vec<Vec<LaneId>>,
    /// Forward roadblocks in travel order.
    pub forward_roadblocks: Vec<RoadblockId>,
    /// Backward roadblocks in travel order (against the axis).
    pub backward_roadblocks: Vec<RoadblockId>,
    /// Index in `Map::crosswalks` of the mid-block zebra crossing, if the spec has one.
    pub crosswalk: Option<usize>,
    /// Index in `Map::pickup_dropoff` of the lay-by's pickup/drop-off zone, if the spec has one.
    pub pudo: Option<usize>,
    /// The specification the street was built from.
    pub spec: CorridorSpec,
}

impl Corridor {
    /// Lateral offset (positive left of the axis) of forward lane `j`'s centreline.
    pub fn forward_offset(j: usize) -> f64 {
        -(j as f64 + 0.5) * LANE_WIDTH
    }

    /// Offset of the forward kerb (right road edge) from the axis.
    pub fn forward_edge(&self) -> f64 {
        -(self.spec.forward_lanes as f64) * LANE_WIDTH
    }

    /// Offset of the backward kerb from the axis (positive, on the axis's left).
    pub fn backward_edge(&self) -> f64 {
        self.spec.backward_lanes as f64 * LANE_WIDTH
    }

    /// A polyline parallel to the axis at a lateral offset, in the axis direction.
    pub fn parallel(&self, offset: f64) -> Polyline {
        self.axis.offset(offset)
    }
}

/// Builds a street into `b`.
pub fn build_corridor(b: &mut MapBuilder, spec: &CorridorSpec) -> Corridor {
    let (axis, _) = build_axis(spec.start, &spec.pieces);
    let pts = axis.points().to_vec();
    let cs = axis.cumulative_s().to_vec();
    let total = axis.length();
    // Roadblock split vertices: the vertex nearest each multiple of the roadblock length,
    // leaving no stub shorter than half a roadblock at the end.
    let nblocks = ((total / ROADBLOCK_LENGTH).round() as usize).max(1);
    let mut cuts = vec![0usize];
    for k in 1..nblocks {
        let target = total * k as f64 / nblocks as f64;
        let idx = cs.partition_point(|&v| v < target).min(pts.len() - 2);
        if idx > *cuts.last().unwrap_or(&0) {
            cuts.push(idx);
        }
    }
    cuts.push(pts.len() - 1);

    let mut forward = vec![vec![]; spec.forward_lanes];
    let mut backward = vec![vec![]; spec.backward_lanes];
    let mut forward_roadblocks = vec![];
    let mut backward_roadblocks = vec![];
    let full_fwd: Vec<Polyline> = (0..spec.forward_lanes).map(|j| axis.offset(Corridor::forward_offset(j))).collect();
    let rev_axis = Polyline::new(pts.iter().rev().copied().collect());
    let full_bwd: Vec<Polyline> =
        (0..spec.backward_lanes).map(|j| rev_axis.offset(Corridor::forward_offset(j))).collect();
    let slice = |line: &Polyline, a: usize, z: usize| Polyline::new(line.points()[a..=z].to_vec());
    for w in cuts.windows(2) {
        let rb = b.add_roadblock(RoadblockKind::Roadblock, None);
        forward_roadblocks.push(rb);
        let ids: Vec<LaneId> = full_fwd
            .iter()
            .map(|line| b.add_lane(LaneKind::Lane, rb, slice(line, w[0], w[1]), spec.speed_limit))
            .collect();
        b.set_neighbours(&ids);
        for (j, &id) in ids.iter().enumerate() {
            if let Some(&prev) = forward[j].last() {
                b.link(prev, id);
            }
            forward[j].push(id);
        }
    }
    let n = pts.len() - 1;
    if spec.backward_lanes > 0 {
        for w in cuts.windows(2).rev() {
            let (a, z) = (n - w[1], n - w[0]);
            let rb = b.add_roadblock(RoadblockKind::Roadblock, None);
            backward_roadblocks.push(rb);
            let ids: Vec<LaneId> = full_bwd
                .iter()
                .map(|line| b.add_lane(LaneKind::Lane, rb, slice(line, a, z), spec.speed_limit))
                .collect();
            b.set_neighbours(&ids);
            for (j, &id) in ids.iter().enumerate() {
                if let Some(&prev) = backward[j].last() {
                    b.link(prev, id);
                }
                backward[j].push(id);
            }
        }
    }
    let mut corridor = Corridor {
        axis,
        forward,
        backward,
        forward_roadblocks,
        backward_roadblocks,
        crosswalk: None,
        pudo: None,
        spec: spec.clone(),
    };
    let left_edge = corridor.backward_edge();
    let right_edge = corridor.forward_edge();
    if let Some(sc) = spec.crosswalk_at {
        let outline = band_outline(
            &corridor.axis,
            sc - CROSSWALK_DEPTH / 2.0,
            sc + CROSSWALK_DEPTH / 2.0,
            right_edge - 0.5,
            left_edge + 0.5,
        );
        let id = b.map.crosswalks.len();
        b.map.crosswalks.push(Crosswalk { id, outline });
        corridor.crosswalk = Some(id);
    }
    if let Some((s0, s1)) = spec.pudo {
        // The zone covers the rightmost lane and the lay-by beside it; the lay-by itself is
        // drivable surface outside the lanes.
        let outline = band_outline(&corridor.axis, s0, s1, right_edge - LAYBY_DEPTH, right_edge + LANE_WIDTH);
        let id = b.map.pickup_dropoff.len();
        b.map.pickup_dropoff.push(Area { id, outline });
        corridor.pudo = Some(id);
        let layby = band_outline(&corridor.axis, s0, s1, right_edge - LAYBY_DEPTH, right_edge);
        let did = b.map.drivable_areas.len();
        b.map.drivable_areas.push(Area { id: did, outline: layby });
    }
    corridor
}

/// Closed outline of the band between axis arc lengths `s0..s1` and lateral offsets
/// `lat_lo..lat_hi` (positive left), following the axis.
pub fn band_outline(axis: &Polyline, s0: f64, s1: f64, lat_lo: f64, lat_hi: f64) -> Vec<[f64; 2]> {
    let n = (((s1 - s0) / CURVE_STEP).ceil() as usize).max(1);
    let at = |s: f64, lat: f64| {
        let p = smooth_pose(axis, s);
        p.point_to_global([0.0, lat])
    };
    let mut ring: Vec<[f64; 2]> = (0..=n).map(|i| at(s0 + (s1 - s0) * i as f64 / n as f64, lat_lo)).collect();
    ring.extend((0..=n).rev().map(|i| at(s0 + (s1 - s0) * i as f64 / n as f64, lat_hi)));
    ring.push(ring[0]);
    ring
}

pub use crate::manoeuvre::Movement;

/// One arm of an intersection.
#[derive(Debug, Clone)]
pub struct ArmSpec {
    /// Direction from the centre outwards (rad).
    pub angle: f64,
    /// Lanes arriving at the intersection.
    pub lanes_in: usize,
    /// Lanes leaving it.
    pub lanes_out: usize,
    /// Length of the arriving lanes (m).
    pub length_in: f64,
    /// Length of the leaving lanes (m).
    pub length_out: f64,
    /// Speed limit (m/s) of the arm's lanes and of the connectors leaving it.
    pub speed_limit: f64,
}

/// Specification of a signalised intersection ([`build_intersection`]).
#[derive(Debug, Clone)]
pub struct IntersectionSpec {
    /// Centre of the intersection (global frame, m).
    pub center: [f64; 2],
    /// Arms, in any order; their index is the arm id used by the built intersection.
    pub arms: Vec<ArmSpec>,
}

/// A connector: its lane id, where it comes from and goes to.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ConnectorInfo {
    /// Connector lane id.
    pub lane: LaneId,
    /// Index of the arm it comes from.
    pub from_arm: usize,
    /// Arriving lane it continues.
    pub from_lane: LaneId,
    /// Index of the arm it leads into.
    pub to_arm: usize,
    /// Leaving lane it joins.
    pub to_lane: LaneId,
    /// Turn it makes.
    pub movement: Movement,
}

/// A built intersection arm: its lanes, crosswalk and pedestrian paths.
#[derive(Debug, Clone)]
pub struct BuiltArm {
    /// Arriving lanes, leftmost first.
    pub lanes_in: Vec<LaneId>,
    /// Leaving lanes, leftmost first.
    pub lanes_out: Vec<LaneId>,
    /// Roadblock of the arriving lanes.
    pub roadblock_in: RoadblockId,
    /// Roadblock of the leaving lanes.
    pub roadblock_out: RoadblockId,
    /// Index in `Map::crosswalks` of the crosswalk across the arm.
    pub crosswalk: usize,
    /// Sidewalk paths along this arm, walking towards the centre, on the right side
    /// (arriving lanes' kerb) and the left side (leaving lanes' kerb).
    pub sidewalks: [Polyline; 2],
    /// The crosswalk's crossing line, from the right sidewalk to the left sidewalk.
    pub crossing: Polyline,
}

/// A built signalised intersection ([`build_intersection`]).
#[derive(Debug, Clone)]
pub struct BuiltIntersection {
    /// Id of the map intersection.
    pub id: IntersectionId,
    /// Built arms, indexed like the spec's arms.
    pub arms: Vec<BuiltArm>,
    /// Every connector of the intersection (each one is a signalised lane with a stop line).
    pub connectors: Vec<ConnectorInfo>,
    /// Distance from the centre at which arm lanes end (m).
    pub lane_end_distance: f64,
    /// The specification it was built from.
    pub spec: IntersectionSpec,
}

impl BuiltIntersection {
    /// The connector from arriving lane `from_lane` of arm `from_arm` making `movement`, if any.
    pub fn connector(&self, from_arm: usize, from_lane: LaneId, movement: Movement) -> Option<&ConnectorInfo> {
        self.connectors.iter().find(|c| c.from_arm == from_arm && c.from_lane == from_lane && c.movement == movement)
    }

    /// Connectors leaving an arm.
    pub fn connectors_from(&self, arm: usize) -> impl Iterator<Item = &ConnectorInfo> {
        self.connectors.iter().filter(move |c| c.from_arm == arm)
    }
}

/// A smooth turn from pose `a` to pose `b`: a symmetric clothoid–arc–clothoid curve padded with
/// straights so that it meets both poses tangentially. Falls back to a straight line when the
/// headings agree.
pub fn turn_curve(a: Pose, b: Pose) -> Polyline {
    let delta = wrap_angle(b.heading - a.heading);
    if delta.abs() < 1e-3 {
        return Polyline::new(vec![a.point(), b.point()]);
    }
    // Tangent lines: a + t1·u_a = b − t2·u_b.
    let ua = [a.heading.cos(), a.heading.sin()];
    let ub = [b.heading.cos(), b.heading.sin()];
    // Cramer's rule on t1·u_a + t2·u_b = b − a.
    let det = ua[0] * ub[1] - ua[1] * ub[0];
    let d = [b.x - a.x, b.y - a.y];
    let t1 = (d[0] * ub[1] - d[1] * ub[0]) / det;
    let t2 = (ua[0] * d[1] - ua[1] * d[0]) / det;
    // Unit-scale symmetric curve turning by delta: ramp fraction of the length at each end.
    // Fraction of the length spent ramping curvature at each end: long enough for a smooth
    // steering input, short enough not to sharpen the central arc much beyond the circle's.
    const RAMP: f64 = 0.25;
    const N: usize = 200;
    let k_max = delta / (1.0 - RAMP);
    let unit = |scale: f64| {
        let mut pts = vec![[0.0, 0.0]];
        let (mut x, mut y, mut h) = (0.0, 0.0, 0.0);
        let ds = 1.0 / N as f64;
        for i in 0..N {
            let u = (i as f64 + 0.5) * ds;
            let k = k_max * (u / RAMP).min(1.0).min((1.0 - u) / RAMP);
            let dh = k * ds;
            let hm = h + dh / 2.0;
            x += ds * hm.cos();
            y += ds * hm.sin();
            h += dh;
            pts.push([x * scale, y * scale]);
        }
        pts
    };
    let probe = unit(1.0);
    let e = probe[N];
    // Tangent length of the unit curve from its start: where the end tangent crosses the x axis.
    let unit_tangent = e[0] - e[1] / delta.tan();
    let t_avail = t1.min(t2).max(0.5);
    let scale = t_avail / unit_tangent;
    let curve_local = unit(scale);
    let start = Pose::new(a.x + ua[0] * (t1 - t_avail), a.y + ua[1] * (t1 - t_avail), a.heading);
    let mut pts = vec![a.point()];
    pts.extend(curve_local.iter().map(|p| start.point_to_global(*p)));
    pts.push(b.point());
    // Resample to drop the densest vertices while keeping the curve shape.
    let line = Polyline::new(pts);
    Polyline::new(line.resample(0.5).iter().map(|p| p.point()).collect())
}

/// Builds a signalised intersection with arms, connectors, crosswalks, stop lines.
pub fn build_intersection(b: &mut MapBuilder, spec: &IntersectionSpec) -> BuiltIntersection {
    let c = spec.center;
    let max_lanes = spec.arms.iter().map(|a| a.lanes_in.max(a.lanes_out)).max().unwrap_or(1) as f64;
    let box_half = max_lanes * LANE_WIDTH + CORNER_MARGIN;
    let lane_end = box_half + CROSSWALK_SETBACK + CROSSWALK_DEPTH + STOP_LINE_SETBACK;
    let id = b.map.intersections.len();
    // Outline: road edge corners of every arm at the lane-end distance, in angular order.
    let mut corners: Vec<(f64, [f64; 2])> = vec![];
    for arm in &spec.arms {
        let frame = Pose::new(c[0], c[1], arm.angle);
        let left = arm.lanes_in as f64 * LANE_WIDTH;
        let right = arm.lanes_out as f64 * LANE_WIDTH;
        for p in [frame.point_to_global([lane_end, left]), frame.point_to_global([lane_end, -right])] {
            corners.push(((p[1] - c[1]).atan2(p[0] - c[0]), p));
        }
    }
    corners.sort_by(|x, y| x.0.total_cmp(&y.0));
    let mut outline: Vec<[f64; 2]> = corners.iter().map(|x| x.1).collect();
    outline.push(outline[0]);
    b.map.intersections.push(Intersection { id, outline: outline.clone(), signalized: true });
    let did = b.map.drivable_areas.len();
    b.map.drivable_areas.push(Area { id: did, outline });

    let mut arms = vec![];
    for arm in &spec.arms {
        let frame = Pose::new(c[0], c[1], arm.angle);
        // Arriving lanes travel towards the centre (heading angle + π), on the +normal side.
        let rb_in = b.add_roadblock(RoadblockKind::Roadblock, None);
        let lanes_in: Vec<LaneId> = (0..arm.lanes_in)
            .map(|j| {
                let lat = (j as f64 + 0.5) * LANE_WIDTH;
                let p0 = frame.point_to_global([lane_end + arm.length_in, lat]);
                let p1 = frame.point_to_global([lane_end, lat]);
                b.add_lane(LaneKind::Lane, rb_in, Polyline::new(vec![p0, p1]), arm.speed_limit)
            })
            .collect();
        b.set_neighbours(&lanes_in);
        let rb_out = b.add_roadblock(RoadblockKind::Roadblock, None);
        let lanes_out: Vec<LaneId> = (0..arm.lanes_out)
            .map(|j| {
                let lat = -(j as f64 + 0.5) * LANE_WIDTH;
                let p0 = frame.point_to_global([lane_end, lat]);
                let p1 = frame.point_to_global([lane_end + arm.length_out, lat]);
                b.add_lane(LaneKind::Lane, rb_out, Polyline::new(vec![p0, p1]), arm.speed_limit)
            })
            .collect();
        b.set_neighbours(&lanes_out);
        let left = arm.lanes_in as f64 * LANE_WIDTH;
        let right = arm.lanes_out as f64 * LANE_WIDTH;
        let x0 = box_half + CROSSWALK_SETBACK;
        let x1 = x0 + CROSSWALK_DEPTH;
        let cw_outline = vec![
            frame.point_to_global([x0, -right - 0.5]),
            frame.point_to_global([x1, -right - 0.5]),
            frame.point_to_global([x1, left + 0.5]),
            frame.point_to_global([x0, left + 0.5]),
            frame.point_to_global([x0, -right - 0.5]),
        ];
        let cw = b.map.crosswalks.len();
        b.map.crosswalks.push(Crosswalk { id: cw, outline: cw_outline });
        let xm = 0.5 * (x0 + x1);
        let walk_len = arm.length_in.min(arm.length_out).min(80.0);
        let sidewalk_right = Polyline::new(vec![
            frame.point_to_global([lane_end + walk_len, left + SIDEWALK_OFFSET]),
            frame.point_to_global([xm, left + SIDEWALK_OFFSET]),
        ]);
        let sidewalk_left = Polyline::new(vec![
            frame.point_to_global([lane_end + walk_len, -right - SIDEWALK_OFFSET]),
            frame.point_to_global([xm, -right - SIDEWALK_OFFSET]),
        ]);
        let crossing = Polyline::new(vec![
            frame.point_to_global([xm, left + SIDEWALK_OFFSET]),
            frame.point_to_global([xm, -right - SIDEWALK_OFFSET]),
        ]);
        arms.push(BuiltArm {
            lanes_in,
            lanes_out,
            roadblock_in: rb_in,
            roadblock_out: rb_out,
            crosswalk: cw,
            sidewalks: [sidewalk_right, sidewalk_left],
            crossing,
        });
    }

    // Connectors, grouped into one roadblock connector per (from arm, to arm).
    let mut connectors = vec![];
    for (ai, arm) in spec.arms.iter().enumerate() {
        let heading_in = arm.angle + PI;
        let mut targets: Vec<(usize, Movement)> = spec
            .arms
            .iter()
            .enumerate()
            .filter(|(bi, _)| *bi != ai)
            .filter_map(|(bi, other)| Movement::of_heading_change(other.angle - heading_in).map(|m| (bi, m)))
            .collect();
        targets.sort_by_key(|t| t.1);
        let n_in = arms[ai].lanes_in.len();
        for (bi, movement) in targets {
            let n_out = arms[bi].lanes_out.len();
            let pairs: Vec<(usize, usize)> = match movement {
                Movement::Left => vec![(0, 0)],
                Movement::Right => vec![(n_in - 1, n_out - 1)],
                Movement::Straight => (0..n_in.min(n_out)).map(|j| (j, j)).collect(),
            };
            let rb = b.add_roadblock(RoadblockKind::Connector, Some(id));
            for (jin, jout) in pairs {
                let from = arms[ai].lanes_in[jin];
                let to = arms[bi].lanes_out[jout];
                let a_pose = b.map.lanes[from].centerline.pose_at(f64::INFINITY);
                let b_pose = b.map.lanes[to].centerline.pose_at(0.0);
                let curve = turn_curve(a_pose, b_pose);
                let lane = b.add_lane(LaneKind::Connector, rb, curve, arm.speed_limit);
                b.map.lanes[lane].signalized = true;
                b.link(from, lane);
                b.link(lane, to);
                connectors.push(ConnectorInfo {
                    lane,
                    from_arm: ai,
                    from_lane: from,
                    to_arm: bi,
                    to_lane: to,
                    movement,
                });
                // Stop line: a thin band across the connector's entry.
                let f = a_pose;
                let sl = vec![
                    f.point_to_global([0.0, LANE_WIDTH / 2.0]),
                    f.point_to_global([0.0, -LANE_WIDTH / 2.0]),
                    f.point_to_global([-STOP_LINE_DEPTH, -LANE_WIDTH / 2.0]),
                    f.point_to_global([-STOP_LINE_DEPTH, LANE_WIDTH / 2.0]),
                    f.point_to_global([0.0, LANE_WIDTH / 2.0]),
                ];
                let sid = b.map.stop_lines.len();
                b.map.stop_lines.push(StopLine { id: sid, outline: sl, lane });
            }
        }
    }
    BuiltIntersection { id, arms, connectors, lane_end_distance: lane_end, spec: spec.clone() }
}

/// Arms for a 4-way intersection (`t_junction = false`) or a T (the arm at `missing` dropped),
/// rotated by `rotation`.
pub fn cross_arms(rotation: f64, missing: Option<usize>, make: impl Fn(usize) -> ArmSpec) -> Vec<ArmSpec> {
    (0..4)
        .filter(|k| Some(*k) != missing)
        .map(|k| {
            let mut a = make(k);
            a.angle = wrap_angle(rotation + k as f64 * FRAC_PI_2);
            a
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn curve_turns_by_the_requested_angle_with_continuous_curvature() {
        let (axis, ends) = build_axis(
            Pose::new(0.0, 0.0, 0.0),
            &[
                Piece::Straight(50.0),
                Piece::Curve { radius: 40.0, angle: FRAC_PI_2, ramp: 20.0 },
                Piece::Straight(30.0),
            ],
        );
        let (h_end, _) = smooth_heading(&axis, axis.length());
        assert!((h_end - FRAC_PI_2).abs() < 1e-3, "end heading {h_end}");
        assert_eq!(ends.len(), 3);
        let mut prev = 0.0;
        let mut max_k: f64 = 0.0;
        let mut s = 0.0;
        while s < axis.length() {
            let (_, k) = smooth_heading(&axis, s);
            assert!((k - prev).abs() < 0.01, "curvature jump at {s}: {prev} -> {k}");
            max_k = max_k.max(k);
            prev = k;
            s += 0.25;
        }
        assert!((max_k - 1.0 / 40.0).abs() < 2e-3);
    }

    #[test]
    fn corridor_links_and_neighbours() {
        let mut b = MapBuilder::new();
        let spec = CorridorSpec {
            start: Pose::new(0.0, 0.0, 0.3),
            pieces: vec![Piece::Straight(200.0), Piece::Curve { radius: 60.0, angle: -1.0, ramp: 20.0 }],
            forward_lanes: 3,
            backward_lanes: 2,
            speed_limit: 13.0,
            crosswalk_at: Some(100.0),
            pudo: Some((150.0, 180.0)),
        };
        let c = build_corridor(&mut b, &spec);
        let map = b.finish().unwrap();
        assert!(c.forward_roadblocks.len() >= 3);
        for chain in c.forward.iter().chain(&c.backward) {
            for w in chain.windows(2) {
                assert_eq!(map.lanes[w[0]].successors, vec![w[1]]);
                let end = map.lanes[w[0]].centerline.pose_at(f64::INFINITY);
                let start = map.lanes[w[1]].centerline.pose_at(0.0);
                assert!(end.distance_to(&start) < 1e-9);
            }
        }
        let rb = &map.roadblocks[c.forward_roadblocks[0]];
        // Left to right: each lane's right neighbour is the next one, and it lies to the right.
        for w in rb.lanes.windows(2) {
            assert_eq!(map.lanes[w[0]].right_neighbor, Some(w[1]));
            let p = map.lanes[w[1]].centerline.point_at(10.0);
            assert!(map.lanes[w[0]].centerline.project(p).lateral < -3.0);
        }
        assert!(map.crosswalk_containing(c.axis.point_at(100.0)).is_some());
        let pudo_pt = smooth_pose(&c.axis, 165.0).point_to_global([0.0, c.forward_edge() + 1.0]);
        assert!(map.in_pickup_dropoff(pudo_pt));
    }

    #[test]
    fn intersection_connectors_meet_their_lanes() {
        let mut b = MapBuilder::new();
        // The widest road has 3 lanes: its rightmost arriving lane turns right tightest.
        let arms = cross_arms(0.4, Some(3), |k| ArmSpec {
            angle: 0.0,
            lanes_in: 1 + k,
            lanes_out: 2 + k / 2,
            length_in: 100.0,
            length_out: 150.0,
            speed_limit: 12.0,
        });
        let built = build_intersection(&mut b, &IntersectionSpec { center: [10.0, -5.0], arms });
        let map = b.finish().unwrap();
        assert!(built.connectors.iter().any(|c| c.movement == Movement::Left));
        assert!(built.connectors.iter().any(|c| c.movement == Movement::Right));
        for ci in &built.connectors {
            let l = &map.lanes[ci.lane];
            let from = &map.lanes[ci.from_lane];
            let to = &map.lanes[ci.to_lane];
            assert!(l.centerline.pose_at(0.0).distance_to(&from.centerline.pose_at(f64::INFINITY)) < 1e-6);
            assert!(l.centerline.pose_at(f64::INFINITY).distance_to(&to.centerline.pose_at(0.0)) < 1e-6);
            let turn = wrap_angle(to.centerline.heading_at(0.0) - from.centerline.heading_at(f64::INFINITY));
            match ci.movement {
                Movement::Left => assert!(turn > 1.0),
                Movement::Right => assert!(turn < -1.0),
                Movement::Straight => assert!(turn.abs() < 0.1),
            }
            assert_eq!(map.roadblocks[l.roadblock].intersection, Some(built.id));
            assert!(map.stop_lines.iter().any(|s| s.lane == ci.lane));
            // Curvature stays bounded (no kinks) along the connector.
            let ks = l.centerline.curvatures();
            let k_max = ks.iter().fold(0.0f64, |m, k| m.max(k.abs()));
            assert!(
                k_max < 1.0 / MIN_TURN_RADIUS,
                "connector {} ({:?}) radius {:.1} m",
                ci.lane,
                ci.movement,
                1.0 / k_max
            );
        }
    }
}
