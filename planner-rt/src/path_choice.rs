//! Which lane the executed plan follows: the route's reference path, or a chain of the frame's
//! map lanes that the network's own plan follows better.
//!
//! The speed QP of [`crate::postprocess`] moves the ego along one path. With the route's
//! reference path alone, whatever the network plans sideways is lost: a turn or a lane change an
//! operator asked for, or a way around a lane that cones close. Here the lateral intent stays
//! the network's and the geometry stays the map's (as PDM's centerline proposals do), so the
//! executed path never leaves the lanes:
//! 1. lanes of `map_lanes` are joined where one ends within [`PathChoiceConfig::join_distance_m`]
//!    of another's start, heading on;
//! 2. every lane the ego stands in or beside (within [`PathChoiceConfig::max_start_offset_m`],
//!    heading within [`PathChoiceConfig::max_start_heading_rad`] of the ego's) starts chains of
//!    successors, from the ego's projection on, up to [`PathChoiceConfig::chain_length_m`];
//! 3. each chain becomes a path that starts at the ego's lateral offset from the lane and blends
//!    onto the centreline over [`PathChoiceConfig::blend_min_m`] or
//!    [`PathChoiceConfig::blend_time_s`] of travel, whichever is longer;
//! 4. a path's misfit is the mean distance to it of the far half of the network's plan (the
//!    points beyond half its travel, and beyond [`PathChoiceConfig::min_plan_length_m`]): where
//!    the plan is heading, not how it leaves the ego.
//!
//! The route stays unless it misfits the plan by more than
//! [`PathChoiceConfig::min_route_misfit_m`] while a lane chain fits within
//! [`PathChoiceConfig::max_lane_misfit_m`] and at most [`PathChoiceConfig::switch_ratio`] of the
//! route's misfit. A network that roughly follows its route keeps it, and so does one whose plan
//! fits no lane well: a plan that cuts or undershoots a turn of the route is not read as a wish
//! to go straight on (on `hard20` looser thresholds took the wrong branch at junctions).

use asyncdriver_protocol::SceneFrame;
use asyncdriver_protocol::dims::{PLAN_POSES, lane};
use serde::{Deserialize, Serialize};

use crate::path::{ReferencePath, wrap_angle};

/// Knobs of [`choose_path`]; every field has a default, so a TOML file names only changes.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PathChoiceConfig {
    /// Off (the default): the route's reference path is always the path. With a network that
    /// does not read operator commands, following its lateral intent costs more than it gives
    /// (`cpu-small-injected` blind on `hard20`: 91.01 on, 92.04 off, see
    /// `docs/results/2026-12-25-network-intent-post-processing.md`).
    pub enabled: bool,
    /// Lane ends and starts closer than this are joined (m).
    pub join_distance_m: f64,
    /// ... and only where the headings differ by less than this (rad).
    pub join_heading_rad: f64,
    /// A chain starts in a lane whose centreline passes this close to the ego (m).
    pub max_start_offset_m: f64,
    /// ... and whose heading there is within this of the ego's (rad).
    pub max_start_heading_rad: f64,
    /// Chains end once this long (m).
    pub chain_length_m: f64,
    /// Most lanes in one chain.
    pub max_chain_lanes: usize,
    /// Most chains scored per plan.
    pub max_candidates: usize,
    /// The offset blend's shortest length (m).
    pub blend_min_m: f64,
    /// The offset blend's length in seconds at the ego's speed (s).
    pub blend_time_s: f64,
    /// Plan points this far along the plan or less are not scored, and a plan shorter than
    /// this keeps the route (m): a car that plans to stand still has no lateral intent.
    pub min_plan_length_m: f64,
    /// The route is kept while its misfit is at most this (m).
    pub min_route_misfit_m: f64,
    /// A lane chain replaces the route only when its misfit is at most this (m) ...
    pub max_lane_misfit_m: f64,
    /// ... and at most this fraction of the route's.
    pub switch_ratio: f64,
    /// Without a route path, the best chain is used only when its misfit is at most this (m);
    /// otherwise the raw plan is executed as before.
    pub max_misfit_without_route_m: f64,
}

impl Default for PathChoiceConfig {
    fn default() -> Self {
        Self {
            enabled: false,
            join_distance_m: 1.5,
            join_heading_rad: 0.6,
            max_start_offset_m: 5.0,
            max_start_heading_rad: 0.6,
            chain_length_m: 120.0,
            max_chain_lanes: 5,
            max_candidates: 32,
            blend_min_m: 20.0,
            blend_time_s: 3.0,
            min_plan_length_m: 4.0,
            min_route_misfit_m: 2.5,
            max_lane_misfit_m: 1.0,
            switch_ratio: 0.4,
            max_misfit_without_route_m: 2.0,
        }
    }
}

/// Where the executed path came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PathSource {
    /// The frame's route reference path.
    Route,
    /// A chain of map lanes that fits the network's plan better than the route.
    Lanes,
}

/// The chosen path and what was weighed.
#[derive(Debug, Clone)]
pub struct PathChoice {
    /// The path the speed QP moves the ego along (ego frame).
    pub path: ReferencePath,
    /// Whether [`PathChoice::path`] is the route or a lane chain.
    pub source: PathSource,
    /// The route's misfit (m), when the frame has a route path and the plan was scored.
    pub route_misfit: Option<f64>,
    /// The best lane chain's misfit (m), when any chain was built.
    pub best_lane_misfit: Option<f64>,
}

/// One map lane of the frame: its centreline in the ego frame.
struct LanePolyline {
    points: Vec<[f64; 2]>,
}

impl LanePolyline {
    fn start_heading(&self) -> f64 {
        let (a, b) = (self.points[0], self.points[1]);
        (b[1] - a[1]).atan2(b[0] - a[0])
    }

    fn end_heading(&self) -> f64 {
        let n = self.points.len();
        let (a, b) = (self.points[n - 2], self.points[n - 1]);
        (b[1] - a[1]).atan2(b[0] - a[0])
    }
}

/// The frame's valid lane rows with at least two distinct finite points.
fn frame_lanes(frame: &SceneFrame) -> Vec<LanePolyline> {
    let count = (frame.lane_count as usize).min(frame.map_lanes.len());
    frame.map_lanes[..count]
        .iter()
        .filter_map(|row| {
            let mut points: Vec<[f64; 2]> = Vec::with_capacity(row.len());
            for p in row.iter() {
                let q = [p[lane::X] as f64, p[lane::Y] as f64];
                if !(q[0].is_finite() && q[1].is_finite()) {
                    return None;
                }
                if points.last().is_none_or(|l: &[f64; 2]| (q[0] - l[0]).hypot(q[1] - l[1]) >= 0.01) {
                    points.push(q);
                }
            }
            (points.len() >= 2).then_some(LanePolyline { points })
        })
        .collect()
}

/// Lanes that continue each lane.
fn successors(lanes: &[LanePolyline], cfg: &PathChoiceConfig) -> Vec<Vec<usize>> {
    lanes
        .iter()
        .enumerate()
        .map(|(i, a)| {
            let end = a.points[a.points.len() - 1];
            let h = a.end_heading();
            lanes
                .iter()
                .enumerate()
                .filter(|&(j, b)| {
                    j != i
                        && (b.points[0][0] - end[0]).hypot(b.points[0][1] - end[1]) <= cfg.join_distance_m
                        && wrap_angle(b.start_heading() - h).abs() <= cfg.join_heading_rad
                })
                .map(|(j, _)| j)
                .collect()
        })
        .collect()
}

/// Chains of lane indices from each start lane (depth first, at most `max_candidates`), with
/// the start lane's arc length at the ego's projection.
fn chains(lanes: &[LanePolyline], cfg: &PathChoiceConfig) -> Vec<(f64, Vec<usize>)> {
    let next = successors(lanes, cfg);
    let lengths: Vec<f64> =
        lanes.iter().map(|l| ReferencePath::from_points(&l.points, 0.0).map_or(0.0, |q| q.length())).collect();
    let mut out: Vec<(f64, Vec<usize>)> = Vec::new();
    for (i, l) in lanes.iter().enumerate() {
        let Some(path) = ReferencePath::from_points(&l.points, 0.0) else { continue };
        let p = path.project([0.0, 0.0]);
        let aligned = wrap_angle(p.heading).abs() <= cfg.max_start_heading_rad;
        if !aligned || p.lateral.abs() > cfg.max_start_offset_m || p.s >= path.length() - 0.5 {
            continue;
        }
        // A projection clamped to the lane's start means the lane begins ahead of the ego;
        // its distance then is not a lateral offset.
        let [sx, sy, sh] = path.pose_at(p.s);
        let along = (0.0 - sx) * sh.cos() + (0.0 - sy) * sh.sin();
        if p.s <= 0.0 && along < -0.5 {
            continue;
        }
        let mut stack: Vec<(Vec<usize>, f64)> = vec![(vec![i], path.length() - p.s)];
        while let Some((chain, length)) = stack.pop() {
            if out.len() >= cfg.max_candidates {
                return out;
            }
            let last = chain[chain.len() - 1];
            let more: Vec<usize> = next[last].iter().copied().filter(|j| !chain.contains(j)).collect();
            if length >= cfg.chain_length_m || chain.len() >= cfg.max_chain_lanes || more.is_empty() {
                out.push((p.s, chain));
                continue;
            }
            for j in more.into_iter().rev() {
                let mut c = chain.clone();
                c.push(j);
                stack.push((c, length + lengths[j]));
            }
        }
    }
    out
}

/// The path of a chain: the centreline from the ego's projection on, offset by the ego's
/// lateral offset at the start and blended onto the centreline over `blend` metres
/// (smoothstep).
fn chain_path(lanes: &[LanePolyline], start_s: f64, chain: &[usize], blend: f64, limit: f64) -> Option<ReferencePath> {
    let mut points: Vec<[f64; 2]> = Vec::new();
    for &j in chain {
        points.extend_from_slice(&lanes[j].points);
    }
    let centre = ReferencePath::from_points(&points, limit)?;
    let p = centre.project([0.0, 0.0]);
    let s0 = start_s.max(p.s.min(centre.length()));
    let d0 = p.lateral;
    let step = 1.0;
    let n = ((centre.length() - s0) / step).floor() as usize;
    let mut out: Vec<[f64; 2]> = Vec::with_capacity(n + 2);
    for k in 0..=n {
        let s = s0 + k as f64 * step;
        let u = ((s - s0) / blend.max(1.0)).clamp(0.0, 1.0);
        let w = 1.0 - u * u * (3.0 - 2.0 * u);
        let [x, y, h] = centre.pose_at(s);
        out.push([x - d0 * w * h.sin(), y + d0 * w * h.cos()]);
    }
    ReferencePath::from_points(&out, limit)
}

/// Mean distance to `path` of the plan points beyond half the plan's travel and beyond
/// `min_travel` metres; `None` when the plan travels `min_travel` or less.
fn misfit(path: &ReferencePath, plan: &[[f32; 2]; PLAN_POSES], min_travel: f64) -> Option<f64> {
    let mut travelled = [0.0f64; PLAN_POSES];
    let (mut travel, mut prev) = (0.0f64, [0.0f64, 0.0]);
    for (k, p) in plan.iter().enumerate() {
        let q = [p[0] as f64, p[1] as f64];
        if !(q[0].is_finite() && q[1].is_finite()) {
            return None;
        }
        travel += (q[0] - prev[0]).hypot(q[1] - prev[1]);
        travelled[k] = travel;
        prev = q;
    }
    if travel <= min_travel {
        return None;
    }
    let from = (0.5 * travel).max(min_travel);
    let (mut sum, mut n) = (0.0, 0usize);
    for (p, &t) in plan.iter().zip(&travelled) {
        if t < from {
            continue;
        }
        let q = [p[0] as f64, p[1] as f64];
        // Beyond the path's end the projection clamps; the distance to the end point is
        // still the right misfit.
        let [x, y, _] = path.pose_at(path.project(q).s);
        sum += (q[0] - x).hypot(q[1] - y);
        n += 1;
    }
    (n > 0).then(|| sum / n as f64)
}

/// The path the speed QP follows for `plan` in `frame` (see the module docs); `None` when the
/// frame has no route path and no lane chain fits the plan.
pub fn choose_path(
    frame: &SceneFrame,
    route: Option<ReferencePath>,
    plan: &[[f32; 2]; PLAN_POSES],
    cfg: &PathChoiceConfig,
) -> Option<PathChoice> {
    let _span = tracing::trace_span!("path_choice").entered();
    let keep_route = |route: ReferencePath, route_misfit, best_lane_misfit| PathChoice {
        path: route,
        source: PathSource::Route,
        route_misfit,
        best_lane_misfit,
    };
    if !cfg.enabled {
        return route.map(|r| keep_route(r, None, None));
    }
    let route_misfit = route.as_ref().and_then(|r| misfit(r, plan, cfg.min_plan_length_m));
    if route.is_some() && route_misfit.is_none_or(|m| m <= cfg.min_route_misfit_m) {
        return route.map(|r| keep_route(r, route_misfit, None));
    }
    let lanes = frame_lanes(frame);
    let v0 = if frame.ego_speed.is_finite() { (frame.ego_speed as f64).max(0.0) } else { 0.0 };
    let blend = cfg.blend_min_m.max(v0 * cfg.blend_time_s);
    let limit = if frame.speed_limit.is_finite() && frame.speed_limit > 0.0 { frame.speed_limit as f64 } else { 0.0 };
    let mut best: Option<(f64, ReferencePath)> = None;
    for (start_s, chain) in chains(&lanes, cfg) {
        let Some(path) = chain_path(&lanes, start_s, &chain, blend, limit) else { continue };
        let Some(m) = misfit(&path, plan, cfg.min_plan_length_m) else { continue };
        if best.as_ref().is_none_or(|(b, _)| m < *b) {
            best = Some((m, path));
        }
    }
    let best_lane_misfit = best.as_ref().map(|(m, _)| *m);
    match (route, best) {
        (Some(_), Some((m, path)))
            if m <= cfg.max_lane_misfit_m && route_misfit.is_some_and(|r| m <= cfg.switch_ratio * r) =>
        {
            Some(PathChoice { path, source: PathSource::Lanes, route_misfit, best_lane_misfit })
        }
        (Some(route), _) => Some(keep_route(route, route_misfit, best_lane_misfit)),
        (None, Some((m, path))) if m <= cfg.max_misfit_without_route_m => {
            Some(PathChoice { path, source: PathSource::Lanes, route_misfit: None, best_lane_misfit })
        }
        (None, _) => None,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use asyncdriver_protocol::dims::LANE_POINTS;
    use asyncdriver_protocol::{RoutePoint, scene_flags};

    /// A straight lane along x at lateral offset `y`, from `x0` to `x1`.
    fn straight(frame: &mut SceneFrame, row: usize, y: f32, x0: f32, x1: f32) {
        for k in 0..LANE_POINTS {
            let x = x0 + (x1 - x0) * k as f32 / (LANE_POINTS - 1) as f32;
            frame.map_lanes[row][k][lane::X] = x;
            frame.map_lanes[row][k][lane::Y] = y;
        }
    }

    /// A quarter circle to the left of radius `r` from (x0, 0) heading +x.
    fn left_arc(frame: &mut SceneFrame, row: usize, x0: f32, r: f32) {
        for k in 0..LANE_POINTS {
            let a = k as f32 / (LANE_POINTS - 1) as f32 * std::f32::consts::FRAC_PI_2;
            frame.map_lanes[row][k][lane::X] = x0 + r * a.sin();
            frame.map_lanes[row][k][lane::Y] = r * (1.0 - a.cos());
        }
    }

    /// Two lanes (ego's at y = 0, one to the left at y = 3.5), a left-turn connector at the
    /// end of the ego's lane and the lane leaving it; the route is the ego's lane straight on.
    fn junction_frame() -> Box<SceneFrame> {
        let mut f = SceneFrame::boxed_zeroed();
        straight(&mut f, 0, 0.0, -20.0, 30.0);
        straight(&mut f, 1, 3.5, -20.0, 80.0);
        left_arc(&mut f, 2, 30.0, 15.0);
        for k in 0..LANE_POINTS {
            f.map_lanes[3][k][lane::X] = 45.0;
            f.map_lanes[3][k][lane::Y] = 15.0 + 60.0 * k as f32 / (LANE_POINTS - 1) as f32;
        }
        straight(&mut f, 4, 0.0, 30.0, 90.0);
        f.lane_count = 5;
        f.flags = scene_flags::HAS_REFERENCE_PATH;
        f.reference_path_len = 90;
        for k in 0..90 {
            f.reference_path[k] = RoutePoint { x: k as f32, y: 0.0, heading: 0.0, curvature: 0.0, speed_limit: 12.0 };
        }
        f.ego_speed = 8.0;
        f.speed_limit = 12.0;
        f
    }

    /// The point `d` metres along the junction frame's left turn: 30 m straight, the connector's
    /// arc, then up the leaving lane.
    fn left_turn_at(d: f64) -> [f64; 2] {
        let arc = 15.0 * std::f64::consts::FRAC_PI_2;
        if d <= 30.0 {
            [d, 0.0]
        } else if d <= 30.0 + arc {
            let a = (d - 30.0) / 15.0;
            [30.0 + 15.0 * a.sin(), 15.0 * (1.0 - a.cos())]
        } else {
            [45.0, 15.0 + d - 30.0 - arc]
        }
    }

    fn on() -> PathChoiceConfig {
        PathChoiceConfig { enabled: true, ..PathChoiceConfig::default() }
    }

    fn plan_along(points: impl Fn(f64) -> [f64; 2]) -> [[f32; 2]; PLAN_POSES] {
        std::array::from_fn(|k| {
            let p = points((k + 1) as f64 * 0.1);
            [p[0] as f32, p[1] as f32]
        })
    }

    #[test]
    fn a_plan_along_the_route_keeps_it() {
        let f = junction_frame();
        let route = ReferencePath::from_frame(&f);
        let plan = plan_along(|t| [8.0 * t, 0.3]);
        let c = choose_path(&f, route, &plan, &on()).unwrap();
        assert_eq!(c.source, PathSource::Route);
        assert!(c.route_misfit.unwrap() < 0.5);
    }

    #[test]
    fn a_plan_into_the_left_lane_follows_it() {
        let f = junction_frame();
        let route = ReferencePath::from_frame(&f);
        // Over to y = 3.5 within 30 m, then straight on.
        let plan = plan_along(|t| {
            let x = 8.0 * t;
            let u = (x / 30.0).min(1.0);
            [x, 3.5 * u * u * (3.0 - 2.0 * u)]
        });
        let c = choose_path(&f, route, &plan, &on()).unwrap();
        assert_eq!(c.source, PathSource::Lanes, "{:?} {:?}", c.route_misfit, c.best_lane_misfit);
        let [_, y, _] = c.path.pose_at(0.0);
        assert!(y.abs() < 0.2, "the path starts at the ego: {y}");
        let [_, y, _] = c.path.pose_at(50.0);
        assert!((y - 3.5).abs() < 0.1, "and ends in the left lane: {y}");
    }

    #[test]
    fn a_plan_that_turns_left_takes_the_connector() {
        let f = junction_frame();
        let route = ReferencePath::from_frame(&f);
        // 30 m straight, then the arc at 8 m/s.
        let plan = plan_along(|t| left_turn_at(8.0 * t));
        let c = choose_path(&f, route, &plan, &on()).unwrap();
        assert_eq!(c.source, PathSource::Lanes);
        let end = c.path.pose_at(c.path.length());
        assert!((end[0] - 45.0).abs() < 0.5 && end[1] > 30.0, "the path goes up the leaving lane: {end:?}");
    }

    #[test]
    fn a_plan_that_cuts_wide_of_the_routes_turn_keeps_the_route() {
        let mut f = junction_frame();
        // The route takes the left turn: 30 m straight, the arc, then up the leaving lane.
        for k in 0..90 {
            let [x, y] = left_turn_at(k as f64);
            f.reference_path[k] = RoutePoint { x: x as f32, y: y as f32, ..f.reference_path[k] };
        }
        // A lazy turn of twice the radius, starting late: between the route and straight on.
        let plan = plan_along(|t| {
            let d = 8.0 * t;
            if d <= 32.0 {
                [d, 0.0]
            } else {
                let a = ((d - 32.0) / 30.0).min(std::f64::consts::FRAC_PI_2);
                [32.0 + 30.0 * a.sin(), 30.0 * (1.0 - a.cos())]
            }
        });
        let c = choose_path(&f, ReferencePath::from_frame(&f), &plan, &on()).unwrap();
        assert_eq!(c.source, PathSource::Route, "{:?} {:?}", c.route_misfit, c.best_lane_misfit);
    }

    #[test]
    fn off_it_keeps_the_route_and_short_plans_keep_it_too() {
        let f = junction_frame();
        let plan = plan_along(|t| {
            let x = 8.0 * t;
            [x, 3.5 * (x / 30.0).min(1.0)]
        });
        let cfg = PathChoiceConfig::default();
        let c = choose_path(&f, ReferencePath::from_frame(&f), &plan, &cfg).unwrap();
        assert_eq!(c.source, PathSource::Route);
        // Standing still: no lateral intent.
        let still = plan_along(|t| [0.2 * t, 0.5 * t]);
        let c = choose_path(&f, ReferencePath::from_frame(&f), &still, &on()).unwrap();
        assert_eq!(c.source, PathSource::Route);
    }

    #[test]
    fn without_a_route_a_fitting_lane_is_used_and_a_wild_plan_gets_none() {
        let mut f = junction_frame();
        f.flags = 0;
        f.reference_path_len = 0;
        let plan = plan_along(|t| [8.0 * t, 3.4]);
        let c = choose_path(&f, None, &plan, &on()).unwrap();
        assert_eq!(c.source, PathSource::Lanes);
        let wild = plan_along(|t| [-3.0 * t, -20.0 * t]);
        assert!(choose_path(&f, None, &wild, &on()).is_none());
        // Not-finite lane points are skipped, not followed.
        f.map_lanes[1][10][lane::X] = f32::NAN;
        let c = choose_path(&f, None, &plan, &on());
        assert!(c.is_none_or(|c| c.best_lane_misfit.unwrap() > 1.0));
    }
}
