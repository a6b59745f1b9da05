//! The PDM scorer (`scoring/pdm_scorer.py`, `pdm_comfort_metrics.py`): nuPlan's closed-loop
//! metrics re-done over short simulated futures, for any batch of candidate trajectories.
//!
//! Each candidate is a slice of ego states at the proposal interval starting at the current
//! iteration (`states[k]` at `t0 + k·dt`, so step `k` reads the forecast of step `k`). The score
//! is `Π multiplicative · Σ w·weighted / Σ w` with
//! - multiplicative: no at-fault collision (0 for agents, 0.5 for static objects; red lights
//!   ignored), drivable area (0 if any corner ever leaves every drivable polygon), driving
//!   direction (longest run of centre travel outside on-route lanes: < 2 m → 1, < 6 m → 0.5);
//! - weighted: progress along the centerline normalised by the batch's best (5), TTC within
//!   0.9 s at 0.3 s resolution (5), comfort (2).
//!
//! The same function scores PDM's own proposals and external trajectories (the AsyncDriver
//! variant): a batch of one has normalised progress 1 unless its multiplier is 0.

use super::config::ScorerConfig;
use super::observation::{DrivableAreaMap, MapRings, ObjectId, Observation};
use super::path::PdmPath;
use super::shapes::{FRONT_LEFT, FRONT_RIGHT, Rect, aabb_overlap};
use crate::geometry::{Pose, unwrap_angles};
use crate::map::Map;
use crate::metrics::savgol::{SavgolError, SavgolFilter, SavgolParams};
use crate::state::{EgoState, VehicleParameters};

/// Everything the scorer reads besides the candidates.
#[derive(Debug, Clone, Copy)]
pub struct ScoringContext<'a> {
    /// Map of the scenario (intersections, for the TTC rule).
    pub map: &'a Map,
    /// Lane and drivable-area geometry of `map`.
    pub rings: &'a MapRings,
    /// Drivable polygons around the ego at the current iteration.
    pub drivable: &'a DrivableAreaMap,
    /// Forecast objects and past collisions of the current iteration.
    pub observation: &'a Observation,
    /// Path along which progress is measured.
    pub centerline: &'a PdmPath,
    /// Ego dimensions, for the footprint of each candidate state (rear axle).
    pub vehicle: VehicleParameters,
    /// Interval between candidate states (s).
    pub interval_s: f64,
}

/// Why a batch of candidates could not be scored.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum ScoringError {
    /// A candidate's length differs from the first's, or is below 2.
    #[error("candidate {index} has {len} states; every candidate needs the same number, at least 2")]
    BadLength {
        /// Position of the offending candidate in the batch.
        index: usize,
        /// Its number of states.
        len: usize,
    },
    /// The comfort filters cannot be built for this candidate length (at most 3 states, or
    /// windows the configuration sets too wide for the polynomial order).
    #[error("comfort filter: {0}")]
    Filter(#[from] SavgolError),
}

/// Per-candidate metric values and the final score.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct CandidateScore {
    /// Final score in [0, 1]: the product of the multiplicative terms times the weighted mean of
    /// progress, TTC and comfort.
    pub score: f64,
    /// 1 without an at-fault collision, 0 after one with an agent,
    /// `static_object_collision_score` (0.5) after one with a static object only.
    pub no_at_fault_collision: f64,
    /// 1 while every footprint stays in the drivable polygons, else 0.
    pub drivable_area: f64,
    /// 1, 0.5 or 0 for the longest run the centre travels outside on-route lanes (by default
    /// under 2 m, under 6 m, longer).
    pub driving_direction: f64,
    /// Normalised progress in [0, 1].
    pub progress: f64,
    /// Raw progress along the centerline (m, ≥ 0).
    pub progress_m: f64,
    /// 1 when no projected ego box hits a relevant object within the TTC offsets, else 0.
    pub ttc: f64,
    /// 1 when every nuPlan comfort bound holds over the candidate, else 0.
    pub comfortable: f64,
    /// Time of the first at-fault collision after t0 (s).
    pub time_to_at_fault_collision: Option<f64>,
    /// Time of the first TTC infraction after t0 (s).
    pub time_to_ttc_infraction: Option<f64>,
}

/// Where the ego is at one step (`EgoAreaIndex`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
struct EgoArea {
    multiple_lanes: bool,
    non_drivable: bool,
    oncoming: bool,
}

impl EgoArea {
    fn multiple_lanes_or_non_drivable(self) -> bool {
        self.multiple_lanes || self.non_drivable
    }
}

/// nuPlan's collision classes (`CollisionType`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum CollisionType {
    StoppedEgo,
    StoppedTrack,
    ActiveFront,
    ActiveRear,
    ActiveLateral,
}

/// The comfort filters for one signal length (`ego_is_comfortable` with PDM's windows).
#[derive(Debug, Clone)]
struct ComfortFilters {
    len: usize,
    /// Accelerations, window = whole signal (poly 2).
    accel_full: SavgolFilter,
    /// Accelerations feeding the jerk, nuPlan's default window 8 (poly 2).
    accel_for_jerk: SavgolFilter,
    /// Jerk: first derivative, window = whole signal (poly 2).
    jerk: SavgolFilter,
    /// Yaw rate: first derivative, window 5 (poly 2).
    yaw_rate: SavgolFilter,
    /// Yaw acceleration: second derivative, window 5 (poly 3).
    yaw_accel: SavgolFilter,
}

/// Largest polynomial order any comfort filter uses (yaw acceleration).
const MAX_COMFORT_POLY: usize = 3;

impl ComfortFilters {
    fn new(len: usize, dt: f64, cfg: &ScorerConfig) -> Result<Self, SavgolError> {
        let c = &cfg.comfort;
        Ok(Self {
            len,
            accel_full: SavgolFilter::new(len, SavgolParams { window: len, poly_order: 2, deriv: 0, delta: dt })?,
            accel_for_jerk: SavgolFilter::new(
                len,
                SavgolParams { window: c.accel_window_for_jerk.min(len), poly_order: 2, deriv: 0, delta: dt },
            )?,
            jerk: SavgolFilter::new(len, SavgolParams { window: len, poly_order: 2, deriv: 1, delta: dt })?,
            yaw_rate: SavgolFilter::new(
                len,
                SavgolParams { window: c.yaw_window.min(len), poly_order: 2, deriv: 1, delta: dt },
            )?,
            yaw_accel: SavgolFilter::new(
                len,
                SavgolParams { window: c.yaw_window.min(len), poly_order: 3, deriv: 2, delta: dt },
            )?,
        })
    }
}

/// Reusable scorer: keeps its buffers between calls.
#[derive(Debug, Clone)]
pub struct PdmScorer {
    cfg: ScorerConfig,
    filters: Option<(f64, ComfortFilters)>,
    rects: Vec<Rect>,
    areas: Vec<EgoArea>,
    ignored: Vec<ObjectId>,
    scores: Vec<CandidateScore>,
    signal: [Vec<f64>; 3],
}

fn round_to(x: f64, decimals: i32) -> f64 {
    let f = 10f64.powi(decimals);
    (x * f).round_ties_even() / f
}

/// Angle (rad, in [0, π]) between the pose's heading and the direction to `p`; `None` when
/// `p` coincides with the pose (nuPlan's arccos of a NaN).
fn relative_angle(pose: &Pose, p: [f64; 2]) -> Option<f64> {
    let d = [p[0] - pose.x, p[1] - pose.y];
    let n = d[0].hypot(d[1]);
    if n == 0.0 {
        return None;
    }
    let dot = (pose.heading.cos() * d[0] + pose.heading.sin() * d[1]) / n;
    Some(dot.clamp(-1.0, 1.0).acos())
}

impl PdmScorer {
    /// A scorer with `cfg`; buffers and comfort filters are built at the first call.
    pub fn new(cfg: ScorerConfig) -> Self {
        Self {
            cfg,
            filters: None,
            rects: Vec::new(),
            areas: Vec::new(),
            ignored: Vec::new(),
            scores: Vec::new(),
            signal: Default::default(),
        }
    }

    /// Weights and thresholds this scorer applies.
    pub fn config(&self) -> &ScorerConfig {
        &self.cfg
    }

    /// Scores each candidate; all candidates must have the same length `n ≥ 2` (PDM: 41).
    pub fn score<T: AsRef<[EgoState]>>(
        &mut self,
        ctx: &ScoringContext,
        candidates: &[T],
    ) -> Result<&[CandidateScore], ScoringError> {
        let _span = tracing::trace_span!("pdm.score", candidates = candidates.len()).entered();
        let n_steps = candidates.first().map_or(0, |c| c.as_ref().len());
        for (index, c) in candidates.iter().enumerate() {
            let len = c.as_ref().len();
            if len != n_steps || len < 2 {
                return Err(ScoringError::BadLength { index, len });
            }
        }
        let n = candidates.len();
        self.scores.clear();
        self.scores.resize(n, CandidateScore::default());
        if n == 0 {
            return Ok(&self.scores);
        }
        if n_steps <= MAX_COMFORT_POLY {
            return Err(ScoringError::Filter(SavgolError::PolyOrderTooHigh {
                poly_order: MAX_COMFORT_POLY,
                window: n_steps,
            }));
        }
        if self.filters.as_ref().is_none_or(|(dt, f)| f.len != n_steps || *dt != ctx.interval_s) {
            self.filters = Some((ctx.interval_s, ComfortFilters::new(n_steps, ctx.interval_s, &self.cfg)?));
        }
        self.rects.clear();
        self.areas.clear();
        for c in candidates {
            for s in c.as_ref() {
                let r = Rect::from_box(&ctx.vehicle.footprint(&s.rear_axle));
                self.areas.push(ego_area(ctx, &r));
                self.rects.push(r);
            }
        }
        for (i, c) in candidates.iter().enumerate() {
            let states = c.as_ref();
            let base = i * n_steps;
            let (collision, t_collision) = self.no_at_fault_collision(ctx, states, base);
            let direction = self.driving_direction(base, n_steps);
            let drivable = if self.areas[base..base + n_steps].iter().any(|a| a.non_drivable) { 0.0 } else { 1.0 };
            let start = self.rects[base].center;
            let end = self.rects[base + n_steps - 1].center;
            let progress_m = (ctx.centerline.project(end) - ctx.centerline.project(start)).max(0.0);
            let (ttc, t_ttc) = self.ttc(ctx, states, base);
            let comfortable = if self.is_comfortable(states) { 1.0 } else { 0.0 };
            self.scores[i] = CandidateScore {
                score: 0.0,
                no_at_fault_collision: collision,
                drivable_area: drivable,
                driving_direction: direction,
                progress: 0.0,
                progress_m,
                ttc,
                comfortable,
                time_to_at_fault_collision: t_collision.map(|k| k as f64 * ctx.interval_s),
                time_to_ttc_infraction: t_ttc.map(|k| k as f64 * ctx.interval_s),
            };
        }
        self.aggregate();
        Ok(&self.scores)
    }

    fn aggregate(&mut self) {
        let c = &self.cfg;
        let multiplier = |s: &CandidateScore| s.no_at_fault_collision * s.drivable_area * s.driving_direction;
        let best = self.scores.iter().map(|s| s.progress_m * multiplier(s)).fold(0.0, f64::max);
        let total_weight = c.weight_progress + c.weight_ttc + c.weight_comfortable;
        for s in &mut self.scores {
            let m = multiplier(s);
            s.progress = if best > c.progress_distance_threshold {
                s.progress_m * m / best
            } else if m == 0.0 {
                0.0
            } else {
                1.0
            };
            let weighted =
                (c.weight_progress * s.progress + c.weight_ttc * s.ttc + c.weight_comfortable * s.comfortable)
                    / total_weight;
            s.score = m * weighted;
        }
    }

    /// nuPlan's at-fault collision rule over the candidate (PDM variant: a lateral hit is at
    /// fault when the ego spans several lanes or leaves the drivable area).
    fn no_at_fault_collision(
        &mut self,
        ctx: &ScoringContext,
        states: &[EgoState],
        base: usize,
    ) -> (f64, Option<usize>) {
        let obs = ctx.observation;
        self.ignored.clear();
        self.ignored.extend_from_slice(obs.collided());
        let mut score: f64 = 1.0;
        let mut first = None;
        for (k, s) in states.iter().enumerate() {
            let ego = &self.rects[base + k];
            for o in obs.objects() {
                if o.id.is_red_light() || self.ignored.contains(&o.id) {
                    continue;
                }
                let Some(track) = obs.rect_at(o, k) else { continue };
                if !ego.intersects(&track) {
                    continue;
                }
                let kind =
                    self.collision_type(s, ego, o.is_stopped(self.cfg.collision_stopped_speed_threshold), &track);
                let at_fault = matches!(kind, CollisionType::ActiveFront | CollisionType::StoppedTrack)
                    || (kind == CollisionType::ActiveLateral && self.areas[base + k].multiple_lanes_or_non_drivable());
                if at_fault {
                    let value = if o.is_agent() { 0.0 } else { self.cfg.static_object_collision_score };
                    score = score.min(value);
                    first = Some(first.map_or(k, |f: usize| f.min(k)));
                } else {
                    self.ignored.push(o.id);
                }
            }
        }
        (score, first)
    }

    fn collision_type(&self, s: &EgoState, ego: &Rect, track_stopped: bool, track: &Rect) -> CollisionType {
        let threshold = self.cfg.collision_stopped_speed_threshold;
        if s.velocity[0].hypot(s.velocity[1]) <= threshold {
            CollisionType::StoppedEgo
        } else if track_stopped {
            CollisionType::StoppedTrack
        } else if relative_angle(&s.rear_axle, track.center).is_some_and(|a| a > self.cfg.behind_angle_deg.to_radians())
        {
            CollisionType::ActiveRear
        } else if track.segment_distance(ego.corners[FRONT_LEFT], ego.corners[FRONT_RIGHT]) == 0.0 {
            CollisionType::ActiveFront
        } else {
            CollisionType::ActiveLateral
        }
    }

    /// Longest contiguous distance the centre travels outside on-route lanes, thresholded.
    fn driving_direction(&self, base: usize, n_steps: usize) -> f64 {
        let mut longest: f64 = 0.0;
        let mut run = 0.0;
        for k in 0..n_steps {
            let area = self.areas[base + k];
            if !area.oncoming {
                run = 0.0;
                continue;
            }
            if k > 0 && self.areas[base + k - 1].oncoming {
                let a = self.rects[base + k - 1].center;
                let b = self.rects[base + k].center;
                run += (b[0] - a[0]).hypot(b[1] - a[1]);
            } else if k > 0 {
                // Entering the oncoming area: PDM counts the step that led into it.
                let a = self.rects[base + k - 1].center;
                let b = self.rects[base + k].center;
                run = (b[0] - a[0]).hypot(b[1] - a[1]);
            }
            longest = longest.max(run);
        }
        let c = &self.cfg;
        if longest < c.driving_direction_compliance_threshold {
            1.0
        } else if longest < c.driving_direction_violation_threshold {
            0.5
        } else {
            0.0
        }
    }

    /// Time-to-collision: the ego box projected at constant speed along its heading for each
    /// configured offset must not hit a relevant object.
    fn ttc(&mut self, ctx: &ScoringContext, states: &[EgoState], base: usize) -> (f64, Option<usize>) {
        let obs = ctx.observation;
        self.ignored.clear();
        self.ignored.extend_from_slice(obs.collided());
        let ahead = self.cfg.ahead_angle_deg.to_radians();
        let behind = self.cfg.behind_angle_deg.to_radians();
        let mut score: f64 = 1.0;
        let mut first = None;
        for (k, s) in states.iter().enumerate() {
            let speed = s.velocity[0].hypot(s.velocity[1]);
            if speed < self.cfg.ttc_stopped_speed_threshold {
                continue;
            }
            let dxy = [s.rear_axle.heading.cos() * speed, s.rear_axle.heading.sin() * speed];
            let area = self.areas[base + k];
            for &offset in &self.cfg.ttc_future_steps {
                let dt = offset as f64 * ctx.interval_s;
                let ego = self.rects[base + k].translated([dxy[0] * dt, dxy[1] * dt]);
                let step = k + offset;
                for o in obs.objects() {
                    if o.id.is_red_light() || self.ignored.contains(&o.id) {
                        continue;
                    }
                    let Some(track) = obs.rect_at(o, step) else { continue };
                    if !ego.intersects(&track) {
                        continue;
                    }
                    let angle = relative_angle(&s.rear_axle, track.center);
                    let is_ahead = angle.is_some_and(|a| a < ahead);
                    let is_behind = angle.is_some_and(|a| a > behind);
                    let in_intersection = || ctx.map.intersection_containing(s.rear_axle.point()).is_some();
                    if is_ahead || ((area.multiple_lanes_or_non_drivable() || in_intersection()) && !is_behind) {
                        score = 0.0;
                        first = Some(first.map_or(k, |f: usize| f.min(k)));
                    } else {
                        self.ignored.push(o.id);
                    }
                }
            }
        }
        (score, first)
    }

    /// nuPlan's six comfort bounds on rear-axle signals with PDM's windows.
    fn is_comfortable(&mut self, states: &[EgoState]) -> bool {
        let Some((_, f)) = &self.filters else { return false };
        let c = &self.cfg.comfort;
        let n = states.len();
        let [raw, smooth, out] = &mut self.signal;
        for v in [&mut *raw, &mut *smooth, &mut *out] {
            v.clear();
            v.resize(n, 0.0);
        }
        let within = |v: &[f64], lo: f64, hi: f64| v.iter().all(|&x| x > lo && x < hi);
        let round_all = |v: &mut [f64]| v.iter_mut().for_each(|x| *x = round_to(*x, c.decimals));

        // Longitudinal and lateral acceleration, smoothed over the whole window.
        for (r, s) in raw.iter_mut().zip(states) {
            *r = s.acceleration[0];
        }
        f.accel_full.apply(raw, out);
        round_all(out);
        if !within(out, c.min_lon_accel, c.max_lon_accel) {
            return false;
        }
        // Longitudinal jerk: default-window smoothing, then a whole-window derivative.
        f.accel_for_jerk.apply(raw, smooth);
        round_all(smooth);
        f.jerk.apply(smooth, out);
        round_all(out);
        if !within(out, -c.max_abs_lon_jerk, c.max_abs_lon_jerk) {
            return false;
        }
        for (r, s) in raw.iter_mut().zip(states) {
            *r = s.acceleration[1];
        }
        f.accel_full.apply(raw, out);
        round_all(out);
        if !within(out, -c.max_abs_lat_accel, c.max_abs_lat_accel) {
            return false;
        }
        // Jerk of the acceleration magnitude.
        for (r, s) in raw.iter_mut().zip(states) {
            *r = s.acceleration[0].hypot(s.acceleration[1]);
        }
        f.accel_for_jerk.apply(raw, smooth);
        round_all(smooth);
        f.jerk.apply(smooth, out);
        round_all(out);
        if !within(out, -c.max_abs_mag_jerk, c.max_abs_mag_jerk) {
            return false;
        }
        // Yaw rate and yaw acceleration from the unwrapped heading.
        let headings: Vec<f64> = states.iter().map(|s| s.rear_axle.heading).collect();
        raw.copy_from_slice(&unwrap_angles(&headings));
        f.yaw_rate.apply(raw, out);
        round_all(out);
        if !within(out, -c.max_abs_yaw_rate, c.max_abs_yaw_rate) {
            return false;
        }
        f.yaw_accel.apply(raw, out);
        round_all(out);
        within(out, -c.max_abs_yaw_accel, c.max_abs_yaw_accel)
    }
}

/// Classifies one ego footprint against the drivable polygons (`_calculate_ego_area`).
fn ego_area(ctx: &ScoringContext, ego: &Rect) -> EgoArea {
    let mut corner_covered = [false; 4];
    let mut polygons_touched = 0usize;
    let mut any_holds_all = false;
    let mut center_on_route = false;
    for i in 0..ctx.drivable.len() {
        let ring = ctx.drivable.ring(ctx.rings, i);
        if !aabb_overlap(&ring.aabb, &ego.aabb, 0.0) {
            continue;
        }
        let mut inside = 0;
        for (c, covered) in ego.corners.iter().zip(&mut corner_covered) {
            if ring.contains(*c) {
                inside += 1;
                *covered = true;
            }
        }
        if inside > 0 {
            polygons_touched += 1;
        }
        if inside == 4 {
            any_holds_all = true;
        }
        if !center_on_route && ctx.drivable.is_on_route(i) && ring.contains(ego.center) {
            center_on_route = true;
        }
    }
    EgoArea {
        multiple_lanes: polygons_touched > 1 && !any_holds_all,
        non_drivable: corner_covered.iter().any(|c| !c),
        oncoming: !center_on_route,
    }
}

/// Samples a trajectory at `t0 + k·dt` for `k = 0..=num_poses`, so that external trajectories
/// can be scored on the proposal grid.
pub fn resample_for_scoring(
    trajectory: &crate::trajectory::Trajectory,
    t0: f64,
    dt: f64,
    num_poses: usize,
) -> Vec<EgoState> {
    (0..=num_poses).map(|k| trajectory.state_at(t0 + k as f64 * dt)).collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::planners::pdm_closed::centerline::Route;
    use crate::planners::pdm_closed::centerline::tests::straight_road;
    use crate::planners::pdm_closed::config::ObservationConfig;
    use crate::state::{AgentKind, AgentState, TrackedObject};

    const DT: f64 = 0.1;

    /// States at 0.1 s from x0 along y(t), with speed v(t) and the given accelerations.
    fn candidate(x0: f64, v: impl Fn(f64) -> f64, y: impl Fn(f64) -> f64, accel: [f64; 2]) -> Vec<EgoState> {
        let mut x = x0;
        (0..=40)
            .map(|k| {
                let t = k as f64 * DT;
                if k > 0 {
                    x += v(t - DT) * DT;
                }
                let heading = ((y(t + 1e-3) - y(t)) / 1e-3).atan2(v(t).max(1e-3));
                EgoState {
                    time_s: t,
                    rear_axle: Pose::new(x, y(t), heading),
                    velocity: [v(t), 0.0],
                    acceleration: accel,
                    ..Default::default()
                }
            })
            .collect()
    }

    fn scores_with(kind: AgentKind, candidates: &[Vec<EgoState>]) -> Vec<CandidateScore> {
        let map = straight_road(2, 60.0, 1, 15.0);
        let rings = MapRings::new(&map);
        let route = Route::new(&map, &[0, 1]);
        let vehicle = VehicleParameters::PACIFICA;
        let ego = candidates[0][0];
        let mut drivable = DrivableAreaMap::default();
        drivable.update(&map, &rings, &route, ego.center(&vehicle).point(), 50.0);
        let obstacle = TrackedObject {
            id: 1,
            kind,
            state: AgentState { center: Pose::new(30.0, 0.0, 0.0), velocity: [0.0, 0.0] },
            length: 4.5,
            width: 2.0,
        };
        let mut observation = Observation::default();
        observation.update(
            &ObservationConfig::default(),
            DT,
            80,
            &ego,
            &vehicle,
            &[obstacle],
            &[],
            &map,
            &rings,
            &route,
        );
        let centerline = PdmPath::from_points(&[[0.0, 0.0], [120.0, 0.0]]);
        let ctx = ScoringContext {
            map: &map,
            rings: &rings,
            drivable: &drivable,
            observation: &observation,
            centerline: &centerline,
            vehicle,
            interval_s: DT,
        };
        let mut scorer = PdmScorer::new(ScorerConfig::default());
        scorer.score(&ctx, candidates).expect("valid candidates").to_vec()
    }

    fn braking() -> Vec<EgoState> {
        candidate(5.0, |t| (5.0 - 1.25 * t).max(0.0), |_| 0.0, [-1.25, 0.0])
    }

    #[test]
    fn collisions_and_leaving_the_road_score_zero() {
        let into_vehicle = candidate(5.0, |_| 10.0, |_| 0.0, [0.0, 0.0]);
        let off_road = candidate(5.0, |_| 5.0, |t| t, [0.0, 0.0]);
        let uncomfortable = candidate(5.0, |t| (5.0 - 1.25 * t).max(0.0), |_| 0.0, [-1.25, 6.0]);
        let s = scores_with(AgentKind::Vehicle, &[into_vehicle, off_road, braking(), uncomfortable]);
        // Hitting the stopped vehicle ahead is at fault: the whole score is 0.
        assert_eq!(s[0].no_at_fault_collision, 0.0);
        assert_eq!(s[0].score, 0.0);
        assert!(s[0].time_to_at_fault_collision.is_some_and(|t| t > 1.5 && t < 2.0), "{:?}", s[0]);
        assert_eq!(s[0].ttc, 0.0);
        // Drifting 4 m to the left leaves the single lane.
        assert_eq!(s[1].drivable_area, 0.0);
        assert_eq!(s[1].score, 0.0);
        // Its centre runs more than 6 m outside on-route lanes.
        assert_eq!(s[1].driving_direction, 0.0);
        // Braking in time: the best (and only) admissible candidate gets full marks.
        assert_eq!(s[2].no_at_fault_collision, 1.0);
        assert_eq!(s[2].time_to_at_fault_collision, None);
        assert!((s[2].progress - 1.0).abs() < 1e-12 && (s[2].score - 1.0).abs() < 1e-12, "{:?}", s[2]);
        // 6 m/s² lateral acceleration breaks comfort only.
        assert_eq!(s[3].comfortable, 0.0);
        assert!((s[3].score - 10.0 / 12.0).abs() < 1e-12);
    }

    #[test]
    fn static_object_hit_halves_the_collision_term() {
        let into_cone = candidate(5.0, |_| 10.0, |_| 0.0, [0.0, 0.0]);
        let s = scores_with(AgentKind::TrafficCone, &[into_cone, braking()]);
        assert_eq!(s[0].no_at_fault_collision, 0.5);
        // Progress is normalised by the best admissible raw progress (the half-scored one's).
        assert!(s[0].progress_m > s[1].progress_m);
        assert!((s[0].progress - 1.0).abs() < 1e-12);
        assert!(s[1].progress < 1.0 && s[1].progress > 0.0);
    }

    #[test]
    fn late_hard_braking_fails_ttc_without_colliding() {
        let late_brake =
            candidate(5.0, |t| if t < 1.0 { 10.0 } else { (10.0 - 8.0 * (t - 1.0)).max(0.0) }, |_| 0.0, [0.0, 0.0]);
        let s = scores_with(AgentKind::Vehicle, &[late_brake, braking()]);
        assert_eq!(s[0].no_at_fault_collision, 1.0);
        assert_eq!(s[0].ttc, 0.0);
        assert!(s[0].time_to_ttc_infraction.is_some_and(|t| (t - 1.0).abs() < 0.15), "{:?}", s[0]);
        assert_eq!(s[1].ttc, 1.0);
    }

    #[test]
    fn mismatched_lengths_are_refused() {
        let short = braking()[..20].to_vec();
        let map = straight_road(1, 60.0, 1, 15.0);
        let rings = MapRings::new(&map);
        let observation = Observation::default();
        let drivable = DrivableAreaMap::default();
        let centerline = PdmPath::from_points(&[[0.0, 0.0], [60.0, 0.0]]);
        let ctx = ScoringContext {
            map: &map,
            rings: &rings,
            drivable: &drivable,
            observation: &observation,
            centerline: &centerline,
            vehicle: VehicleParameters::PACIFICA,
            interval_s: DT,
        };
        let mut scorer = PdmScorer::new(ScorerConfig::default());
        assert!(matches!(scorer.score(&ctx, &[braking(), short]), Err(ScoringError::BadLength { index: 1, .. })));
    }
}
