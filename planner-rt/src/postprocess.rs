//! From the network's raw plan to executable poses (issue 5 item 3).
//!
//! [`PostProcessMode::Projected`] with a reference path:
//! 0. the path is the scene's route reference path, or a chain of the frame's map lanes that
//!    the network's plan goes along much better (a turn, a lane change, a way around a closed
//!    lane: [`crate::path_choice`]);
//! 1. every raw plan point is projected onto that path, giving the arc length
//!    the network wants at each step, `s_net[k]`;
//! 2. a QP over the arc lengths `S[k]` (every 0.2 s up to 8.0 s by default, see
//!    [`PostProcessConfig::qp_substeps`]), with speeds and accelerations tied to
//!    them (trapezoidal positions, constant acceleration within a step) and seeded with the
//!    frame's speed and acceleration. The cost
//!    follows the reference's speed planner: a pull of the speed towards the speed limit at the
//!    network's arc lengths, acceleration and jerk, and optionally an end condition (the last
//!    arc length within a tolerance of the network's) and step-by-step tracking of `s_net`
//!    (both off by default: see [`PostProcessConfig`]). Hard limits `v ≥ 0`,
//!    `a ∈ [a_min, a_max]` and speed ≤ the stricter of the map limit and `sqrt(a_lat / |κ|)`
//!    at the step's position (raised to the slowest speed that braking at `a_min` reaches,
//!    where the limit is out of reach, so that the QP is always feasible); a soft upper bound
//!    with its own non-negative slack: position ≤ the rear of what occupies the path at that
//!    step (predicted neighbours' best modes, red lanes on the path, the end of the path),
//!    minus the ego's front overhang and a gap; and where the network's plan ends at rest, a
//!    firm bound at its stop (the stop intent, [`PostProcessConfig::stop_intent_speed`]), so
//!    that a stop only the network knows of (an operator's command, read from the feature) is
//!    executed and not pulled back up to the speed limit;
//! 3. the poses are the path sampled at the optimised `S[k]`.
//!
//! The speed limit is looked up at the network's `s_net` first and at the optimised `S` in
//! later iterations ([`PostProcessConfig::iterations`]).
//!
//! Occupancy is decided per neighbour, once: at the first step its box comes within the ego's
//! half-width plus its own extent plus a margin of the path (ahead of the ego's front bumper),
//! the ego yields unless the network's plan is already past the box then. A yielded neighbour
//! bounds every later step at which it is still on the path. This keeps a stopped car a stop
//! for the whole horizon while letting the network pass in front of a crossing agent it clears.
//!
//! Without a reference path, or in [`PostProcessMode::Raw`], the raw plan is used with headings
//! derived from its own motion. A failed solve gives a comfortable stop along the path, counted
//! in [`PostProcessCounters::fallbacks`].

use asyncdriver_protocol::dims::{PLAN_POSES, STEP_S, lane};
use asyncdriver_protocol::{PlannedPose, SceneFrame};
use clarabel::algebra::CscMatrix;
use clarabel::solver::{DefaultSettingsBuilder, DefaultSolver, IPSolver, NonnegativeConeT, SolverStatus, ZeroConeT};
use serde::{Deserialize, Serialize};

use crate::network::{NetworkPlan, PredictedNeighbor};
use crate::path::{ReferencePath, wrap_angle};
use crate::path_choice::{PathChoiceConfig, PathSource, choose_path};

const T: usize = PLAN_POSES;

/// Most variables of the speed QP (with `qp_substeps` 1): arc lengths, speeds and
/// accelerations (3·T), one slack per step with an occupancy bound, the end slack and the
/// stop-intent slack.
pub const QP_MAX_VARIABLES: usize = 4 * T + 2;

/// Which plan the planner executes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "snake_case")]
pub enum PostProcessMode {
    /// The network's (x, y) with headings from its own motion (ablation).
    Raw,
    /// Path projection + speed-profile QP (see the module docs).
    #[default]
    Projected,
}

/// Knobs of [`PostProcessor`]; every field has a default, so a TOML file names only changes.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PostProcessConfig {
    /// Which plan is executed: the raw network plan or the projected, speed-optimised one.
    pub mode: PostProcessMode,
    /// Weight of `(S[k] − s_net[k])²` (1/m²): following the network's own speed profile step
    /// by step. The reference keeps only the end condition below (0 here).
    pub tracking_weight: f64,
    /// Weight of `(v[k] − v_max[k])²` (s²/m²), `v_max` looked up at the network's arc lengths:
    /// the pull towards the speed limit of the reference's speed planner (0.3², its weights
    /// multiply residuals).
    pub speed_target_weight: f64,
    /// Weight of the part of `|S[T−1] − s_net[T−1]|` beyond `end_tolerance_m` (1/m²). The
    /// reference's end condition is 3.0²; it is off by default because it ties the ego to the
    /// CPU network's short plans (hard20 shard 0/7, epoch-0 weights: 69.5 with it, 76.0 without).
    pub end_weight: f64,
    /// Distance between the optimised and the network's final arc length that is free (m).
    pub end_tolerance_m: f64,
    /// A network plan (made with an injected feature, see `stop_intent_without_feature`) whose
    /// last second moves slower than this (m/s) is a plan to stop: the
    /// optimised end is then held to at most the network's final arc length plus
    /// `stop_intent_tolerance_m`, with an exact penalty of `stop_intent_weight` (the upper half of the
    /// reference's end condition, on only where the network stops, and firm). This is how a stop the network plans for
    /// a reason the occupancy cannot see (an operator's command in the feature) is executed;
    /// 0 turns it off.
    pub stop_intent_speed: f64,
    /// Whether the stop intent applies to plans made without an injected feature too. Off by
    /// default: without the feature nothing but the scene can ask for a stop, the occupancy
    /// already stops for what the scene holds, and the GameFormer-only network plans to stay at
    /// rest in slow traffic where the expert moves on (`cpu-small-injected` blind on `hard20`:
    /// 91.16 with it, 92.04 without, `docs/results/2026-12-25-network-intent-post-processing.md`).
    pub stop_intent_without_feature: bool,
    /// Linear (1/m) and quadratic (1/m²) weight of the part of the final arc length beyond the
    /// network's stop.
    pub stop_intent_weight: f64,
    /// How far past the network's stop the ego may end (m). Small: the stop is re-planned
    /// every tick from where the ego is, so a tolerance of d lets a car held at rest creep up
    /// to d per horizon.
    pub stop_intent_tolerance_m: f64,
    /// Weight of `a[k]²` (s⁴/m²).
    pub acceleration_weight: f64,
    /// Weight of `jerk[k]²` (s⁶/m²).
    pub jerk_weight: f64,
    /// Hard lower acceleration limit, the strongest braking (m/s², negative).
    pub min_acceleration: f64,
    /// Hard upper acceleration limit (m/s²).
    pub max_acceleration: f64,
    /// Lateral acceleration allowed in curves (m/s²).
    pub max_lateral_acceleration: f64,
    /// Speed limit where neither the path point nor the frame has one (m/s).
    pub default_speed_limit: f64,
    /// Linear and quadratic weight of the occupancy slack (per m). An exact penalty: it must
    /// exceed what tracking can gain from a violation (≲ 2·tracking_weight·120 m·8 s).
    pub occupancy_slack_weight: f64,
    /// Rear axle to front bumper (m; Pacifica 4.049).
    pub ego_front_length: f64,
    /// Ego width (m; Pacifica 2.297).
    pub ego_width: f64,
    /// Extra lateral clearance for occupancy (m). The reference adds 0.3; 0 here because the
    /// CPU network's predictions of neighbours in the next lane drift by about a metre, and
    /// the margin turned that drift into phantom cut-ins (hard20 shard 0/7: 80.7 with 0.3,
    /// 85.7 with 0, no collisions either way).
    pub lateral_margin: f64,
    /// Gap kept between the ego's front bumper and what it stops behind (m).
    pub stop_gap: f64,
    /// Steps of the neighbours' predictions that make occupancy (≤ 80). The reference's safety
    /// term looks at the first 30 steps only; later predictions are the least accurate (hard20
    /// shard 0/7: 80 steps 69.9, 30 steps 80.7 with the second-stage weights).
    pub occupancy_horizon_steps: usize,
    /// Stop before red lanes on the path.
    pub red_lights: bool,
    /// A red lane is on the path when all its points that project inside the path lie this
    /// close to it (m).
    pub red_lane_on_path_m: f64,
    /// Most QP solves per plan: the first looks the speed limit up at the network's arc
    /// lengths, each later one also at the previous solution's (stopping when nothing changes).
    pub iterations: usize,
    /// Interior-point iteration limit of each solve.
    pub max_solver_iterations: u32,
    /// Output steps (0.1 s) per QP step: 1 solves on the output grid, 2 on a 0.2 s grid (a
    /// QP of half the size), the steps in between taken from each interval's constant
    /// acceleration. Must divide 80.
    pub qp_substeps: usize,
    /// Deceleration of the fallback stop profile (m/s²).
    pub fallback_deceleration: f64,
    /// Which path the QP follows: the route, or map lanes the network's plan goes along.
    pub path_choice: PathChoiceConfig,
}

impl Default for PostProcessConfig {
    fn default() -> Self {
        Self {
            mode: PostProcessMode::Projected,
            tracking_weight: 0.0,
            speed_target_weight: 0.09,
            end_weight: 0.0,
            end_tolerance_m: 3.0,
            stop_intent_speed: 0.5,
            stop_intent_without_feature: false,
            stop_intent_weight: 100.0,
            stop_intent_tolerance_m: 0.5,
            acceleration_weight: 0.01,
            jerk_weight: 1.0,
            min_acceleration: -4.0,
            max_acceleration: 2.4,
            max_lateral_acceleration: 3.0,
            default_speed_limit: 15.0,
            occupancy_slack_weight: 1.0e4,
            ego_front_length: 4.049,
            ego_width: 2.297,
            lateral_margin: 0.0,
            stop_gap: 2.0,
            occupancy_horizon_steps: 30,
            red_lights: true,
            red_lane_on_path_m: 0.5,
            iterations: 3,
            max_solver_iterations: 200,
            qp_substeps: 2,
            fallback_deceleration: 3.0,
            path_choice: PathChoiceConfig::default(),
        }
    }
}

impl PostProcessConfig {
    /// Steps of the speed QP, `None` when `qp_substeps` does not divide the plan's steps.
    pub fn qp_steps(&self) -> Option<usize> {
        (self.qp_substeps > 0 && T.is_multiple_of(self.qp_substeps)).then(|| T / self.qp_substeps)
    }
}

/// How a plan was made.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Outcome {
    /// Raw plan by configuration.
    Raw,
    /// Raw plan because the frame has no usable reference path.
    NoPath,
    /// Path projection and QP.
    Optimised,
    /// The QP failed or the raw plan was unusable: comfortable stop.
    Fallback,
}

/// Counts of [`Outcome`]s since the processor was made.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize)]
pub struct PostProcessCounters {
    /// Plans of [`Outcome::Raw`].
    pub raw: u64,
    /// Plans of [`Outcome::NoPath`].
    pub no_path: u64,
    /// Plans of [`Outcome::Optimised`].
    pub optimised: u64,
    /// Plans of [`Outcome::Fallback`] (comfortable stops).
    pub fallbacks: u64,
    /// Solves where an occupancy slack was active (> 1 cm) or the speed limit was out of
    /// braking reach (the bound was the braking envelope instead).
    pub slack_active: u64,
    /// Plans that followed a chain of map lanes instead of the route's reference path
    /// ([`crate::path_choice`]).
    pub lane_paths: u64,
    /// Plans the network ended at rest, so that its stop bounded the end
    /// ([`PostProcessConfig::stop_intent_speed`]).
    pub stop_intents: u64,
}

/// The post-processed plan, ego frame of the frame.
#[derive(Debug, Clone, PartialEq)]
pub struct ProcessedPlan {
    /// Poses at 0.1 … 8.0 s (ego frame; m, rad, m/s, m/s²).
    pub poses: [PlannedPose; T],
    /// How the poses were made.
    pub outcome: Outcome,
    /// The arc lengths the network asked for (empty without a path).
    pub network_s: Vec<f64>,
}

/// What bounds one speed solve, per output step: the speed limits, the occupancy's upper bounds
/// on the arc length, and the network's stop (the first step at rest and its arc length).
#[derive(Clone, Copy)]
struct SpeedBounds<'a> {
    limits: &'a [f64],
    upper: &'a [f64],
    stop_at: Option<(usize, f64)>,
}

/// Turns [`NetworkPlan`]s into poses; see the module docs.
#[derive(Debug, Clone, Default)]
pub struct PostProcessor {
    /// The knobs every [`PostProcessor::process`] call reads.
    pub config: PostProcessConfig,
    counters: PostProcessCounters,
}

/// A linear expression `Σ coef·x[i] + constant` over the QP variables.
#[derive(Debug, Clone, Default)]
struct Lin {
    terms: Vec<(usize, f64)>,
    constant: f64,
}

impl Lin {
    fn var(i: usize) -> Self {
        Self { terms: vec![(i, 1.0)], constant: 0.0 }
    }
    fn constant(c: f64) -> Self {
        Self { terms: Vec::new(), constant: c }
    }
    /// `(self − other) / d`.
    fn diff_over(&self, other: &Lin, d: f64) -> Lin {
        let mut terms: Vec<(usize, f64)> = self.terms.iter().map(|&(i, c)| (i, c / d)).collect();
        terms.extend(other.terms.iter().map(|&(i, c)| (i, -c / d)));
        terms.sort_by_key(|t| t.0);
        let mut merged: Vec<(usize, f64)> = Vec::with_capacity(terms.len());
        for (i, c) in terms {
            match merged.last_mut() {
                Some(last) if last.0 == i => last.1 += c,
                _ => merged.push((i, c)),
            }
        }
        merged.retain(|t| t.1 != 0.0);
        Lin { terms: merged, constant: (self.constant - other.constant) / d }
    }
}

/// Appends the row `expr (op) rhs` to a triplet matrix and its right-hand side.
fn push_row(rows: &mut (Vec<usize>, Vec<usize>, Vec<f64>), rhs: &mut Vec<f64>, e: &Lin, value: f64) {
    let row = rhs.len();
    for &(i, c) in &e.terms {
        rows.0.push(row);
        rows.1.push(i);
        rows.2.push(c);
    }
    rhs.push(value - e.constant);
}

/// Upper-triangular cost `½xᵀPx + qᵀx` and constraints `Ax ≤ b` being assembled.
struct QpBuilder {
    n: usize,
    p: (Vec<usize>, Vec<usize>, Vec<f64>),
    q: Vec<f64>,
    a: (Vec<usize>, Vec<usize>, Vec<f64>),
    b: Vec<f64>,
    /// Equality rows `Ex = f`, kept apart because Clarabel wants them in their own cone.
    e: (Vec<usize>, Vec<usize>, Vec<f64>),
    f: Vec<f64>,
}

impl QpBuilder {
    fn new(n: usize) -> Self {
        Self {
            n,
            p: Default::default(),
            q: vec![0.0; n],
            a: Default::default(),
            b: Vec::new(),
            e: Default::default(),
            f: Vec::new(),
        }
    }

    /// Adds `expr = value`.
    fn equal(&mut self, e: &Lin, value: f64) {
        push_row(&mut self.e, &mut self.f, e, value);
    }

    /// Adds `w · expr²`.
    fn square(&mut self, w: f64, e: &Lin) {
        for &(i, ci) in &e.terms {
            self.q[i] += 2.0 * w * e.constant * ci;
            for &(j, cj) in &e.terms {
                if i <= j {
                    self.p.0.push(i);
                    self.p.1.push(j);
                    self.p.2.push(2.0 * w * ci * cj);
                }
            }
        }
    }

    /// Adds `lin·x[i] + quad·x[i]²`.
    fn penalty(&mut self, i: usize, lin: f64, quad: f64) {
        self.q[i] += lin;
        self.p.0.push(i);
        self.p.1.push(i);
        self.p.2.push(2.0 * quad);
    }

    /// Adds `expr ≤ upper`.
    fn at_most(&mut self, e: &Lin, upper: f64) {
        push_row(&mut self.a, &mut self.b, e, upper);
    }

    fn solve(mut self, max_iter: u32) -> Option<Vec<f64>> {
        let (m_eq, m_in) = (self.f.len(), self.b.len());
        let p = CscMatrix::new_from_triplets(self.n, self.n, self.p.0, self.p.1, self.p.2);
        // Rows: equalities first (zero cone), then inequalities (non-negative cone).
        self.e.0.extend(self.a.0.iter().map(|r| r + m_eq));
        self.e.1.extend(self.a.1);
        self.e.2.extend(self.a.2);
        self.f.extend(self.b);
        let a = CscMatrix::new_from_triplets(m_eq + m_in, self.n, self.e.0, self.e.1, self.e.2);
        let settings = DefaultSettingsBuilder::default().verbose(false).max_iter(max_iter).build().ok()?;
        let cones = [ZeroConeT(m_eq), NonnegativeConeT(m_in)];
        let mut solver = match DefaultSolver::new(&p, &self.q, &a, &self.f, &cones, settings) {
            Ok(s) => s,
            Err(e) => {
                tracing::warn!(error = %e, "speed QP setup failed");
                return None;
            }
        };
        solver.solve();
        match solver.solution.status {
            SolverStatus::Solved | SolverStatus::AlmostSolved => Some(solver.solution.x.clone()),
            status => {
                tracing::warn!(?status, "speed QP did not solve");
                None
            }
        }
    }
}

/// The raw plan as poses: headings from each step's motion (the previous heading while nearly
/// still), speeds and accelerations from finite differences starting at the frame's speed.
pub fn raw_poses(plan: &[[f32; 2]; T], v0: f64) -> [PlannedPose; T] {
    let mut poses = [PlannedPose::ZERO; T];
    let (mut prev, mut heading, mut v_prev) = ([0.0f64, 0.0], 0.0f64, v0);
    for (k, p) in plan.iter().enumerate() {
        let q = [p[0] as f64, p[1] as f64];
        let (dx, dy) = (q[0] - prev[0], q[1] - prev[1]);
        let step = dx.hypot(dy);
        if step > 0.05 {
            heading += wrap_angle(dy.atan2(dx) - heading);
        }
        let v = step / STEP_S;
        let a = if k == 0 { 0.0 } else { (v - v_prev) / STEP_S };
        poses[k] = PlannedPose {
            x: q[0] as f32,
            y: q[1] as f32,
            heading: heading as f32,
            speed: v as f32,
            acceleration: a as f32,
        };
        prev = q;
        v_prev = v;
    }
    poses
}

impl PostProcessor {
    /// A processor with `config` and zero counters.
    pub fn new(config: PostProcessConfig) -> Self {
        Self { config, counters: PostProcessCounters::default() }
    }

    /// Counts since [`PostProcessor::new`].
    pub fn counters(&self) -> PostProcessCounters {
        self.counters
    }

    /// Post-processes `plan`, made for `frame`.
    pub fn process(&mut self, frame: &SceneFrame, plan: &NetworkPlan) -> ProcessedPlan {
        let _span = tracing::debug_span!("postprocess", tick = frame.tick).entered();
        let v0 = if frame.ego_speed.is_finite() { (frame.ego_speed as f64).max(0.0) } else { 0.0 };
        let raw_finite = plan.plan.iter().flatten().all(|v| v.is_finite());
        let route = ReferencePath::from_frame(frame);
        let path = match self.config.mode {
            PostProcessMode::Projected if raw_finite => choose_path(frame, route, &plan.plan, &self.config.path_choice)
                .map(|choice| {
                    if choice.source == PathSource::Lanes {
                        self.counters.lane_paths += 1;
                        tracing::debug!(
                            tick = frame.tick,
                            route_misfit = choice.route_misfit,
                            lane_misfit = choice.best_lane_misfit,
                            "the plan follows map lanes off the route"
                        );
                    }
                    choice.path
                }),
            _ => route,
        };
        let (outcome, poses, network_s) = match (self.config.mode, path) {
            (_, None) if !raw_finite => (Outcome::Fallback, self.stop_straight(v0), Vec::new()),
            (PostProcessMode::Raw, _) if raw_finite => (Outcome::Raw, raw_poses(&plan.plan, v0), Vec::new()),
            (_, None) => (Outcome::NoPath, raw_poses(&plan.plan, v0), Vec::new()),
            (_, Some(path)) if !raw_finite => (Outcome::Fallback, self.stop_along(&path, 0.0, v0), Vec::new()),
            (_, Some(path)) => self.optimise(frame, plan, &path, v0),
        };
        match outcome {
            Outcome::Raw => self.counters.raw += 1,
            Outcome::NoPath => self.counters.no_path += 1,
            Outcome::Optimised => self.counters.optimised += 1,
            Outcome::Fallback => self.counters.fallbacks += 1,
        }
        ProcessedPlan { poses, outcome, network_s }
    }

    fn optimise(
        &mut self,
        frame: &SceneFrame,
        plan: &NetworkPlan,
        path: &ReferencePath,
        v0: f64,
    ) -> (Outcome, [PlannedPose; T], Vec<f64>) {
        let cfg = &self.config;
        let s0 = path.project([0.0, 0.0]).s;
        let network_s: Vec<f64> = plan.plan.iter().map(|p| path.project([p[0] as f64, p[1] as f64]).s).collect();
        let upper = self.occupancy_bounds(frame, path, &plan.neighbors, s0, &network_s);
        let a0 = frame.ego_acceleration[0] as f64;
        let a0 = if a0.is_finite() { a0.clamp(cfg.min_acceleration, cfg.max_acceleration) } else { 0.0 };
        let default_limit = if frame.speed_limit > 0.0 { frame.speed_limit as f64 } else { cfg.default_speed_limit };
        let limit_at = |s: f64| path.speed_limit_at(s, default_limit, cfg.max_lateral_acceleration);
        // Limits only tighten from one solve to the next, so that a step that was somewhere
        // slow in an earlier solve stays bounded when the next solve moves it.
        let mut limits: Vec<f64> = network_s.iter().map(|&s| limit_at(s.max(s0))).collect();
        let stop_at =
            if plan.used_feature || cfg.stop_intent_without_feature { self.stop_intent(&network_s) } else { None };
        let mut solution = None;
        for _ in 0..cfg.iterations.max(1) {
            let bounds = SpeedBounds { limits: &limits, upper: &upper, stop_at };
            let Some((s, slack)) = self.solve_speed(s0, v0, a0, &network_s, bounds) else {
                solution = None;
                break;
            };
            let mut tightened = false;
            for (limit, &sk) in limits.iter_mut().zip(&s) {
                let here = limit_at(sk);
                if here < *limit - 1e-6 {
                    *limit = here;
                    tightened = true;
                }
            }
            solution = Some((s, slack));
            if !tightened {
                break;
            }
        }
        let Some((s, slack_active)) = solution else {
            return (Outcome::Fallback, self.stop_along(path, s0, v0), network_s);
        };
        if stop_at.is_some() {
            self.counters.stop_intents += 1;
        }
        if slack_active {
            self.counters.slack_active += 1;
        }
        tracing::trace!(
            s0,
            v0,
            net_end = network_s[T - 1],
            bound_min = upper.iter().copied().fold(f64::INFINITY, f64::min),
            bound_first = upper[0],
            v_1s = (s[9] - s[8]) / STEP_S,
            end = s[T - 1],
            slack_active,
            "speed profile"
        );
        let mut poses = [PlannedPose::ZERO; T];
        let (mut prev_s, mut prev_v) = (s0, v0);
        for (k, pose) in poses.iter_mut().enumerate() {
            let v = ((s[k] - prev_s) / STEP_S).max(0.0);
            let a = (v - prev_v) / STEP_S;
            let [x, y, h] = path.pose_at(s[k]);
            *pose =
                PlannedPose { x: x as f32, y: y as f32, heading: h as f32, speed: v as f32, acceleration: a as f32 };
            prev_s = s[k];
            prev_v = v;
        }
        (Outcome::Optimised, poses, network_s)
    }

    /// When the network's plan ends at rest (see [`PostProcessConfig::stop_intent_speed`]):
    /// the first output step from which it stays within 0.2 m of its end, and that end's arc
    /// length.
    fn stop_intent(&self, network_s: &[f64]) -> Option<(usize, f64)> {
        let cfg = &self.config;
        let last_second = (1.0 / STEP_S).round() as usize;
        if cfg.stop_intent_speed <= 0.0 || cfg.stop_intent_weight <= 0.0 || network_s.len() <= last_second {
            return None;
        }
        let end = network_s[network_s.len() - 1];
        let before = network_s[network_s.len() - 1 - last_second];
        let speed = (end - before) / (last_second as f64 * STEP_S);
        if !(end.is_finite() && speed.is_finite() && speed < cfg.stop_intent_speed) {
            return None;
        }
        let rest = network_s.iter().position(|&s| (end - s).abs() < 0.2).unwrap_or(network_s.len() - 1);
        Some((rest, end))
    }

    /// Per-step upper bound on the rear axle's arc length (+∞ where free).
    fn occupancy_bounds(
        &self,
        frame: &SceneFrame,
        path: &ReferencePath,
        neighbors: &[PredictedNeighbor],
        s0: f64,
        network_s: &[f64],
    ) -> Vec<f64> {
        let cfg = &self.config;
        let length = path.length();
        let ego_front0 = s0 + cfg.ego_front_length;
        let stop = |s_rear: f64| s_rear - cfg.ego_front_length - cfg.stop_gap;
        // Where the rear axle stops at the end of the path: it may drive up to it.
        let mut upper = vec![length; T];
        let horizon = cfg.occupancy_horizon_steps.min(T);
        for agent in neighbors {
            // As in the reference: a neighbour whose first predicted position projects behind
            // the ego is following it; keeping clear of the ego is its job, and yielding to a
            // follower's prediction of running into us would freeze the ego in a queue.
            match agent.positions.first() {
                Some(p) if p[0].is_finite() && p[1].is_finite() => {
                    if path.project([p[0] as f64, p[1] as f64]).s <= s0 {
                        continue;
                    }
                }
                _ => continue,
            }
            let (l2, w2) = (agent.length as f64 / 2.0, agent.width as f64 / 2.0);
            let mut heading = agent.heading as f64;
            let mut prev: Option<[f64; 2]> = None;
            let mut yielding: Option<bool> = None;
            for (k, p) in agent.positions.iter().enumerate().take(horizon) {
                let q = [p[0] as f64, p[1] as f64];
                if !(q[0].is_finite() && q[1].is_finite()) {
                    break;
                }
                if let Some(pr) = prev
                    && (q[0] - pr[0]).hypot(q[1] - pr[1]) > 0.05
                {
                    heading = (q[1] - pr[1]).atan2(q[0] - pr[0]);
                }
                prev = Some(q);
                let proj = path.project(q);
                let rel = wrap_angle(heading - proj.heading);
                let (sr, cr) = rel.sin_cos();
                let lateral_extent = sr.abs() * l2 + cr.abs() * w2;
                let longitudinal_extent = cr.abs() * l2 + sr.abs() * w2;
                let on_path =
                    proj.lateral.abs() <= cfg.ego_width / 2.0 + cfg.lateral_margin + lateral_extent && proj.s < length;
                let (s_lo, s_hi) = (proj.s - longitudinal_extent, proj.s + longitudinal_extent);
                if !on_path || s_hi < ego_front0 {
                    continue;
                }
                let yield_now = *yielding.get_or_insert_with(|| {
                    // The network passes first if its rear axle is already beyond the box.
                    network_s[k] <= s_hi
                });
                if yield_now {
                    upper[k] = upper[k].min(stop(s_lo));
                }
            }
            // A yielded neighbour that stays on the path past the horizon is taken to stay
            // where it was last seen.
            if yielding == Some(true) && horizon < T && horizon > 0 {
                let last = upper[horizon - 1];
                for u in upper.iter_mut().skip(horizon) {
                    *u = u.min(last);
                }
            }
        }
        if cfg.red_lights {
            for el in frame.map_lanes.iter().take(frame.lane_count as usize) {
                if el[0][lane::LIGHT_RED] != 1.0 {
                    continue;
                }
                let projections: Vec<_> = el
                    .iter()
                    .map(|p| {
                        let q = [p[lane::X] as f64, p[lane::Y] as f64];
                        path.project(q)
                    })
                    .collect();
                let mut inside = projections.iter().filter(|p| p.s < length).peekable();
                let on_path = inside.peek().is_some() && inside.all(|p| p.lateral.abs() <= cfg.red_lane_on_path_m);
                let start = projections[0];
                if on_path && start.lateral.abs() <= cfg.red_lane_on_path_m && start.s >= ego_front0 {
                    for u in upper.iter_mut() {
                        *u = u.min(stop(start.s));
                    }
                }
            }
        }
        upper
    }

    /// Solves the speed QP; `None` when the solver fails. Returns the arc lengths and whether a
    /// slack (or the braking envelope) was active.
    fn solve_speed(
        &self,
        s0: f64,
        v0: f64,
        a0: f64,
        network_s: &[f64],
        bounds: SpeedBounds<'_>,
    ) -> Option<(Vec<f64>, bool)> {
        let SpeedBounds { limits, upper, stop_at } = bounds;
        let cfg = &self.config;
        let Some(n) = cfg.qp_steps() else {
            tracing::warn!(qp_substeps = cfg.qp_substeps, "qp_substeps does not divide the plan's steps");
            return None;
        };
        let m = cfg.qp_substeps;
        let dt = STEP_S * m as f64;
        // Coarse step k ends at output step (k+1)·m − 1; limits and occupancy bounds are the
        // strictest over the output steps it covers.
        let strictest = |xs: &[f64], k: usize| xs[k * m..(k + 1) * m].iter().copied().fold(f64::INFINITY, f64::min);
        let network_s: Vec<f64> = (0..n).map(|k| network_s[(k + 1) * m - 1]).collect();
        let limits: Vec<f64> = (0..n).map(|k| strictest(limits, k)).collect();
        let upper: Vec<f64> = (0..n).map(|k| strictest(upper, k)).collect();
        // Variables: S[0..n], speeds V [n..2n], accelerations A [2n..3n], then one slack per
        // step with a finite occupancy bound, then the end slack when the end condition is on.
        // V and A are tied to S by equalities (backward differences seeded with v0, a0)
        // instead of being written as second and third differences of S: the jerk term then
        // has coefficients of 1/Δt rather than 1/Δt³, which keeps the interior-point solver
        // well conditioned.
        let (speed_var, accel_var) = (n, 2 * n);
        let bounded: Vec<usize> = (0..n).filter(|&k| upper[k].is_finite()).collect();
        let end_on = cfg.end_weight > 0.0 && network_s[n - 1].is_finite();
        let end_slack = 3 * n + bounded.len();
        let stop_slack = end_slack + usize::from(end_on);
        let mut qp = QpBuilder::new(stop_slack + usize::from(stop_at.is_some()));
        let position = |k: isize| if k < 0 { Lin::constant(s0) } else { Lin::var(k as usize) };
        let speed = |k: isize| if k < 0 { Lin::constant(v0) } else { Lin::var(speed_var + k as usize) };
        let accel = |k: isize| if k < 0 { Lin::constant(a0) } else { Lin::var(accel_var + k as usize) };
        // The speed limit is hard, but never below the slowest speed that braking at a_min
        // from v0 can reach (so the QP is always feasible): where the limit is out of reach the
        // ego brakes as hard as allowed, which is what an exact penalty on a slack gives too,
        // at one variable and one row less per step.
        let mut envelope_active = false;
        for k in 0..n {
            let ki = k as isize;
            let (v, a) = (speed(ki), accel(ki));
            // S[k] − S[k−1] = Δt·(V[k−1] + V[k])/2 and A[k] = (V[k] − V[k−1])/Δt: V is the
            // speed at the end of each step and A the constant acceleration within it, exact
            // for the motion that the output steps are sampled from.
            let mut moved = position(ki).diff_over(&position(ki - 1), 1.0);
            moved.terms.push((speed_var + k, -0.5 * dt));
            if k == 0 {
                moved.constant -= 0.5 * dt * v0;
            } else {
                moved.terms.push((speed_var + k - 1, -0.5 * dt));
            }
            qp.equal(&moved, 0.0);
            let mut sped = v.diff_over(&speed(ki - 1), 1.0);
            sped.terms.push((accel_var + k, -dt));
            qp.equal(&sped, 0.0);
            let jerk = a.diff_over(&accel(ki - 1), dt);
            let target = if network_s[k].is_finite() { network_s[k] } else { s0 };
            if cfg.tracking_weight > 0.0 {
                qp.square(cfg.tracking_weight, &Lin { terms: vec![(k, 1.0)], constant: -target });
            }
            let limit = limits[k].max(0.0);
            if cfg.speed_target_weight > 0.0 {
                let mut above = v.clone();
                above.constant -= limit;
                qp.square(cfg.speed_target_weight, &above);
            }
            qp.square(cfg.acceleration_weight, &a);
            qp.square(cfg.jerk_weight, &jerk);
            // 0 ≤ v ≤ max(limit, slowest reachable), a_min ≤ a ≤ a_max.
            let slowest = (v0 + cfg.min_acceleration * (k + 1) as f64 * dt).max(0.0);
            envelope_active |= slowest > limit + 0.01;
            qp.at_most(&Lin::constant(0.0).diff_over(&v, 1.0), 0.0);
            qp.at_most(&v, limit.max(slowest));
            qp.at_most(&a, cfg.max_acceleration);
            qp.at_most(&Lin::constant(0.0).diff_over(&a, 1.0), -cfg.min_acceleration);
        }
        // S − σ_o ≤ upper, σ_o ≥ 0, exact penalty on σ_o.
        for (i, &k) in bounded.iter().enumerate() {
            let slack = 3 * n + i;
            qp.at_most(&Lin { terms: vec![(k, 1.0), (slack, -1.0)], constant: 0.0 }, upper[k]);
            qp.at_most(&Lin { terms: vec![(slack, -1.0)], constant: 0.0 }, 0.0);
            qp.penalty(slack, cfg.occupancy_slack_weight, cfg.occupancy_slack_weight);
        }
        // |S[n−1] − s_net[T−1]| ≤ tolerance + σ_e, σ_e ≥ 0, cost end_weight·σ_e².
        if end_on {
            let (end_target, tol) = (network_s[n - 1], cfg.end_tolerance_m.max(0.0));
            qp.at_most(&Lin { terms: vec![(n - 1, 1.0), (end_slack, -1.0)], constant: 0.0 }, end_target + tol);
            qp.at_most(&Lin { terms: vec![(n - 1, -1.0), (end_slack, -1.0)], constant: 0.0 }, tol - end_target);
            qp.at_most(&Lin { terms: vec![(end_slack, -1.0)], constant: 0.0 }, 0.0);
            qp.penalty(end_slack, 0.0, cfg.end_weight);
        }
        // S[k] ≤ s_stop + tolerance + σ_s and V[k] ≤ σ_s from the step at
        // which the network rests on, σ_s ≥ 0, cost w·(σ_s + σ_s²).
        if let Some((rest, stop)) = stop_at {
            let tol = cfg.stop_intent_tolerance_m.max(0.0);
            for k in (0..n).filter(|&k| (k + 1) * m > rest) {
                qp.at_most(&Lin { terms: vec![(k, 1.0), (stop_slack, -1.0)], constant: 0.0 }, stop + tol);
                // At rest where the network rests, not creeping up to the bound.
                qp.at_most(&Lin { terms: vec![(speed_var + k, 1.0), (stop_slack, -1.0)], constant: 0.0 }, 0.0);
            }
            qp.at_most(&Lin { terms: vec![(stop_slack, -1.0)], constant: 0.0 }, 0.0);
            // An exact penalty (linear and quadratic), as on the occupancy slacks: the speed
            // target's pull must not leave a crawl past the stop.
            qp.penalty(stop_slack, cfg.stop_intent_weight, cfg.stop_intent_weight);
        }
        let x = qp.solve(cfg.max_solver_iterations)?;
        if x.iter().any(|v| !v.is_finite()) {
            return None;
        }
        // The end slack is a cost, not a violated limit.
        let slack = envelope_active || x[3 * n..end_slack].iter().any(|&v| v > 0.01);
        // Output steps: within QP step k the acceleration A[k] is constant from speed V[k−1].
        let mut s = Vec::with_capacity(T);
        for k in 0..n {
            let (start, v_start) = if k == 0 { (s0, v0) } else { (x[k - 1], x[speed_var + k - 1]) };
            let a = x[accel_var + k];
            for sub in 1..=m {
                let t = sub as f64 * STEP_S;
                s.push(start + v_start * t + 0.5 * a * t * t);
            }
        }
        // The interior-point solution meets `v ≥ 0` only to its tolerance; make it exact.
        let mut prev = s0;
        for v in s.iter_mut() {
            *v = v.max(prev);
            prev = *v;
        }
        Some((s, slack))
    }

    /// Comfortable stop along the path from arc length `s0`.
    fn stop_along(&self, path: &ReferencePath, s0: f64, v0: f64) -> [PlannedPose; T] {
        let mut poses = self.stop_straight(v0);
        for p in poses.iter_mut() {
            let [x, y, h] = path.pose_at(s0 + p.x as f64);
            (p.x, p.y, p.heading) = (x as f32, y as f32, h as f32);
        }
        poses
    }

    /// Comfortable stop straight ahead.
    fn stop_straight(&self, v0: f64) -> [PlannedPose; T] {
        comfortable_stop(v0, self.config.fallback_deceleration)
    }
}

/// Constant deceleration `decel` from `v0` to a stop, straight along x.
pub fn comfortable_stop(v0: f64, decel: f64) -> [PlannedPose; T] {
    let b = if decel > 0.0 { decel } else { 3.0 };
    let stop_t = v0 / b;
    let mut poses = [PlannedPose::ZERO; T];
    for (k, pose) in poses.iter_mut().enumerate() {
        let t = (k + 1) as f64 * STEP_S;
        let tc = t.min(stop_t);
        let moving = t < stop_t;
        *pose = PlannedPose {
            x: (v0 * tc - 0.5 * b * tc * tc) as f32,
            y: 0.0,
            heading: 0.0,
            speed: if moving { (v0 - b * t) as f32 } else { 0.0 },
            acceleration: if moving { -b as f32 } else { 0.0 },
        };
    }
    poses
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::network::NetworkTiming;
    use asyncdriver_protocol::{RoutePoint, scene_flags};

    fn straight_frame(v0: f32, limit: f32) -> Box<SceneFrame> {
        let mut f = SceneFrame::boxed_zeroed();
        f.ego_speed = v0;
        f.ego_velocity = [v0, 0.0];
        f.speed_limit = limit;
        f.flags = scene_flags::HAS_REFERENCE_PATH;
        f.reference_path_len = 120;
        for (k, p) in f.reference_path.iter_mut().enumerate() {
            *p = RoutePoint { x: k as f32, y: 0.0, heading: 0.0, curvature: 0.0, speed_limit: limit };
        }
        f
    }

    /// A network plan at constant speed `v`, offset sideways by `y`.
    fn plan_at(v: f32, y: f32) -> NetworkPlan {
        let mut plan = [[0.0f32; 2]; T];
        for (k, p) in plan.iter_mut().enumerate() {
            *p = [v * (k + 1) as f32 * 0.1, y];
        }
        NetworkPlan { plan, neighbors: Vec::new(), used_feature: false, timing: NetworkTiming::default() }
    }

    fn stopped_car(x: f32) -> PredictedNeighbor {
        PredictedNeighbor { row: 0, length: 4.5, width: 2.0, heading: 0.0, positions: vec![[x, 0.2]; T] }
    }

    fn assert_finite(p: &ProcessedPlan) {
        assert!(p.poses.iter().all(|q| [q.x, q.y, q.heading, q.speed, q.acceleration].iter().all(|v| v.is_finite())));
    }

    #[test]
    fn straight_path_tracks_the_network_and_snaps_onto_the_path() {
        let f = straight_frame(8.0, 15.0);
        let mut pp = PostProcessor::default();
        let out = pp.process(&f, &plan_at(8.0, 0.4));
        assert_eq!(out.outcome, Outcome::Optimised);
        assert_finite(&out);
        assert!(out.poses.iter().all(|p| p.y == 0.0 && p.heading == 0.0));
        // Defaults: pulled from 8 m/s towards the 15 m/s limit, never above it.
        let last = out.poses[T - 1];
        assert!(last.speed > 12.0 && out.poses.iter().all(|p| p.speed <= 15.05), "{last:?}");
        assert!(out.poses.iter().all(|p| p.acceleration >= -4.01 && p.acceleration <= 2.41));
        assert_eq!(pp.counters().optimised, 1);
        // With the reference's end condition the end stays within a few metres of the
        // network's 64 m.
        let ended = PostProcessConfig { end_weight: 9.0, ..Default::default() };
        let last = PostProcessor::new(ended).process(&f, &plan_at(8.0, 0.4)).poses[T - 1];
        assert!(last.x > 64.0 && last.x < 64.0 + 3.0 + 1.5, "{last:?}");
        // Step-by-step tracking instead: the network's constant 8 m/s.
        let tracking = PostProcessConfig {
            tracking_weight: 1.0,
            speed_target_weight: 0.0,
            end_weight: 0.0,
            acceleration_weight: 0.5,
            jerk_weight: 0.05,
            ..Default::default()
        };
        let last = PostProcessor::new(tracking).process(&f, &plan_at(8.0, 0.4)).poses[T - 1];
        assert!((last.x - 64.0).abs() < 1.0, "{last:?}");
        assert!((last.speed - 8.0).abs() < 0.3, "{last:?}");

        let mut raw = PostProcessor::new(PostProcessConfig { mode: PostProcessMode::Raw, ..Default::default() });
        let r = raw.process(&f, &plan_at(8.0, 0.4));
        assert_eq!(r.outcome, Outcome::Raw);
        assert_eq!(r.poses[T - 1].y, 0.4);
    }

    /// A plan that brakes from `v` to rest `stop` metres ahead and stays there.
    fn plan_stopping(v: f32, stop: f32) -> NetworkPlan {
        let mut plan = NetworkPlan { used_feature: true, ..plan_at(v, 0.0) };
        let decel = v * v / (2.0 * stop);
        for (k, p) in plan.plan.iter_mut().enumerate() {
            let t = ((k + 1) as f32 * 0.1).min(v / decel);
            *p = [v * t - 0.5 * decel * t * t, 0.0];
        }
        plan
    }

    #[test]
    fn a_plan_that_ends_at_rest_is_a_stop_and_a_moving_one_is_not() {
        let f = straight_frame(8.0, 15.0);
        let mut pp = PostProcessor::default();
        // Nothing on the path: only the network's intent stops the car, within the tolerance.
        let out = pp.process(&f, &plan_stopping(8.0, 25.0));
        assert_finite(&out);
        // The plan rests from 6.25 s on; the car never passes its stop by more than the
        // tolerance (it may creep up to it: the next ticks' plans stop it there).
        assert!(out.poses.iter().all(|p| p.x < 25.0 + 0.5 + 0.05), "{:?}", out.poses[T - 1]);
        assert!(out.poses[66..].iter().all(|p| p.speed < 0.5), "{:?} {:?}", out.poses[66], out.poses[T - 1]);
        // Held at rest by a plan that stays where it is: no creep.
        let mut still = straight_frame(0.0, 15.0);
        still.ego_velocity = [0.0, 0.0];
        let out = pp.process(&still, &NetworkPlan { used_feature: true, ..plan_at(0.0, 0.0) });
        assert!(out.poses.iter().all(|p| p.x < 0.2 && p.speed < 0.1), "{:?}", out.poses[T - 1]);
        assert_eq!(pp.counters().stop_intents, 2);
        // A slow plan still moving is no stop: the limit pulls as before.
        let out = pp.process(&f, &NetworkPlan { used_feature: true, ..plan_at(2.0, 0.0) });
        assert!(out.poses[T - 1].speed > 10.0, "{:?}", out.poses[T - 1]);
        assert_eq!(pp.counters().stop_intents, 2);
        // Made without a feature, the same stop plan is driven through by default, and
        // stopped for when the configuration says so.
        let blind = NetworkPlan { used_feature: false, ..plan_stopping(8.0, 25.0) };
        assert!(pp.process(&f, &blind).poses[T - 1].x > 60.0);
        let always = PostProcessConfig { stop_intent_without_feature: true, ..Default::default() };
        assert!(PostProcessor::new(always).process(&f, &blind).poses[T - 1].x < 25.6);
        // Off: the stop plan is driven through.
        let off = PostProcessConfig { stop_intent_speed: 0.0, ..Default::default() };
        let out = PostProcessor::new(off).process(&f, &plan_stopping(8.0, 25.0));
        assert!(out.poses[T - 1].x > 60.0, "{:?}", out.poses[T - 1]);
    }

    #[test]
    fn with_path_choice_a_plan_into_the_next_lane_is_driven_there() {
        let mut f = straight_frame(8.0, 15.0);
        for (row, y) in [(0usize, 0.0f32), (1, 3.5)] {
            for (k, p) in f.map_lanes[row].iter_mut().enumerate() {
                p[lane::X] = -10.0 + 130.0 * k as f32 / 49.0;
                p[lane::Y] = y;
            }
        }
        f.lane_count = 2;
        let mut plan = plan_at(8.0, 0.0);
        for p in plan.plan.iter_mut() {
            let u = (p[0] / 30.0).min(1.0);
            p[1] = 3.5 * u * u * (3.0 - 2.0 * u);
        }
        // The default: the route, whatever the network plans sideways.
        let mut pp = PostProcessor::default();
        assert!(pp.process(&f, &plan).poses.iter().all(|p| p.y == 0.0));
        assert_eq!(pp.counters().lane_paths, 0);
        let on = PostProcessConfig {
            path_choice: PathChoiceConfig { enabled: true, ..PathChoiceConfig::default() },
            ..PostProcessConfig::default()
        };
        let mut pp = PostProcessor::new(on);
        let out = pp.process(&f, &plan);
        assert_eq!(out.outcome, Outcome::Optimised);
        assert!((out.poses[T - 1].y - 3.5).abs() < 0.1, "{:?}", out.poses[T - 1]);
        assert!(out.poses[0].y.abs() < 0.1, "{:?}", out.poses[0]);
        assert_eq!(pp.counters().lane_paths, 1);
    }

    #[test]
    fn stopped_obstacle_ahead_gives_a_stop_before_it() {
        let f = straight_frame(10.0, 15.0);
        let mut plan = plan_at(10.0, 0.0); // the network drives straight through
        plan.neighbors.push(stopped_car(50.0));
        let mut pp = PostProcessor::default();
        let out = pp.process(&f, &plan);
        assert_eq!(out.outcome, Outcome::Optimised);
        assert_finite(&out);
        let cfg = PostProcessConfig::default();
        let rear = 50.0 - 2.25;
        for p in &out.poses {
            assert!(p.x as f64 + cfg.ego_front_length <= rear - cfg.stop_gap + 0.05, "{p:?}");
        }
        // Braking all the way down (the jerk cost may leave a crawl at the horizon's end:
        // 2.55 m/s on the 0.2 s grid, below 2.5 on the 0.1 s one).
        assert!(out.poses[T - 1].speed < 3.0, "{:?}", out.poses[T - 1]);
        assert!(out.poses.windows(2).skip(30).all(|w| w[1].speed <= w[0].speed + 0.05));
        // The same car one lane over is no obstacle.
        let mut beside = plan_at(10.0, 0.0);
        beside.neighbors.push(PredictedNeighbor { positions: vec![[50.0, 3.7]; T], ..stopped_car(50.0) });
        assert!(pp.process(&f, &beside).poses[T - 1].x > 70.0);
        // Too close to stop: the slack gives way instead of failing, braking hard.
        let mut close = plan_at(10.0, 0.0);
        close.neighbors.push(stopped_car(12.0));
        let out = pp.process(&f, &close);
        assert_eq!(out.outcome, Outcome::Optimised);
        assert!(
            out.poses.iter().all(|p| p.acceleration >= -4.01),
            "{:?}",
            out.poses.iter().map(|p| p.acceleration).collect::<Vec<_>>()
        );
        assert!(pp.counters().slack_active >= 1);
    }

    #[test]
    fn the_coarse_qp_grid_gives_the_fine_grids_motion() {
        let f = straight_frame(8.0, 15.0);
        let mut stop = plan_at(10.0, 0.0);
        stop.neighbors.push(stopped_car(60.0));
        for plan in [plan_at(10.0, 0.0), stop] {
            let run = |qp_substeps: usize| {
                let mut pp = PostProcessor::new(PostProcessConfig { qp_substeps, ..PostProcessConfig::default() });
                let out = pp.process(&f, &plan);
                assert_eq!(out.outcome, Outcome::Optimised);
                out.poses
            };
            let (fine, coarse) = (run(1), run(2));
            for (a, b) in fine.iter().zip(&coarse) {
                assert!((a.x - b.x).abs() < 1.0 && (a.speed - b.speed).abs() < 0.5, "{a:?} vs {b:?}");
                assert!(b.acceleration >= -4.01 && b.acceleration <= 2.41, "{b:?}");
            }
        }
        // A grid that does not divide the plan is refused (comfortable stop, counted).
        let mut pp = PostProcessor::new(PostProcessConfig { qp_substeps: 3, ..PostProcessConfig::default() });
        assert_eq!(pp.process(&f, &plan_at(10.0, 0.0)).outcome, Outcome::Fallback);
    }

    #[test]
    fn a_follower_predicted_to_run_into_the_ego_does_not_stop_it() {
        let f = straight_frame(0.0, 10.0);
        let mut plan = plan_at(5.0, 0.0);
        // Starts 8 m behind the ego's rear axle and is predicted to drive through it at 8 m/s.
        let positions: Vec<[f32; 2]> = (0..T).map(|k| [-8.0 + 0.8 * (k + 1) as f32, 0.0]).collect();
        plan.neighbors.push(PredictedNeighbor { positions, ..stopped_car(0.0) });
        let out = PostProcessor::default().process(&f, &plan);
        assert_eq!(out.outcome, Outcome::Optimised);
        assert!(out.poses[T - 1].x > 20.0, "{:?}", out.poses[T - 1]);
        // The same motion starting ahead of the ego is a lead car it stays behind.
        let mut lead = plan_at(5.0, 0.0);
        let positions: Vec<[f32; 2]> = (0..T).map(|k| [8.0 + 0.1 * (k + 1) as f32, 0.0]).collect();
        lead.neighbors.push(PredictedNeighbor { positions, ..stopped_car(0.0) });
        let out = PostProcessor::default().process(&f, &lead);
        assert!(out.poses.iter().all(|p| p.x + 4.049 <= 16.0 - 2.25 + 0.05), "{:?}", out.poses[T - 1]);
    }

    #[test]
    fn speed_limit_and_curve_limit_are_respected() {
        let f = straight_frame(10.0, 10.0);
        let mut pp = PostProcessor::default();
        let out = pp.process(&f, &plan_at(20.0, 0.0)); // the network wants 20 m/s
        assert!(
            out.poses.iter().all(|p| p.speed <= 10.05),
            "{:?}",
            out.poses.iter().map(|p| p.speed).fold(0.0, f32::max)
        );
        // A tight curve 40 m ahead: κ = 0.12 ⇒ sqrt(3/0.12) = 5 m/s there.
        let mut f = straight_frame(10.0, 10.0);
        for p in f.reference_path.iter_mut().skip(40) {
            p.curvature = 0.12;
        }
        let out = pp.process(&f, &plan_at(10.0, 0.0));
        for p in &out.poses {
            if p.x > 41.0 {
                assert!(p.speed <= 5.1, "{p:?}");
            }
        }
    }

    #[test]
    fn red_lane_on_the_path_is_a_stop() {
        let mut f = straight_frame(8.0, 15.0);
        f.lane_count = 1;
        for (p, pt) in f.map_lanes[0].iter_mut().enumerate() {
            pt[lane::X] = 40.0 + p as f32 * 0.3;
            pt[lane::LIGHT_RED] = 1.0;
        }
        let out = PostProcessor::default().process(&f, &plan_at(8.0, 0.0));
        assert!(out.poses.iter().all(|p| p.x + 4.049 < 40.0), "{:?}", out.poses[T - 1]);
    }

    #[test]
    fn degenerate_inputs_give_finite_plans() {
        let mut pp = PostProcessor::default();
        // No path: raw plan with derived headings.
        let mut turn = plan_at(5.0, 0.0);
        for (k, p) in turn.plan.iter_mut().enumerate() {
            p[1] = 0.02 * (k * k) as f32;
        }
        let out = pp.process(&SceneFrame::zeroed(), &turn);
        assert_eq!(out.outcome, Outcome::NoPath);
        assert!(out.poses[T - 1].heading > 0.5);
        assert_finite(&out);
        // Standing still, a plan that never moves, a plan that goes backwards.
        let f = straight_frame(0.0, 0.0);
        for plan in [plan_at(0.0, 0.0), plan_at(-3.0, 0.0)] {
            let out = pp.process(&f, &plan);
            assert_finite(&out);
            assert!(out.poses.iter().all(|p| p.speed >= 0.0 && p.x >= -1e-3));
        }
        // A non-finite plan: counted fallback.
        let mut nan = plan_at(5.0, 0.0);
        nan.plan[3][0] = f32::NAN;
        let out = pp.process(&straight_frame(5.0, 10.0), &nan);
        assert_eq!(out.outcome, Outcome::Fallback);
        assert_finite(&out);
        assert_eq!(out.poses[T - 1].speed, 0.0);
        assert_eq!(pp.process(&SceneFrame::zeroed(), &nan).outcome, Outcome::Fallback);
        assert_eq!(pp.counters().fallbacks, 2);
        // A path with every point in one place has no length: treated as no path.
        let mut f = straight_frame(5.0, 10.0);
        for p in f.reference_path.iter_mut() {
            p.x = 0.0;
        }
        assert_eq!(pp.process(&f, &plan_at(5.0, 0.0)).outcome, Outcome::NoPath);
        // Neighbour predictions that are NaN are ignored.
        let mut p = plan_at(5.0, 0.0);
        p.neighbors.push(PredictedNeighbor { positions: vec![[f32::NAN, 0.0]; T], ..stopped_car(0.0) });
        assert_finite(&pp.process(&straight_frame(5.0, 10.0), &p));
    }

    #[test]
    fn config_reads_from_partial_toml() {
        let cfg: PostProcessConfig = toml::from_str("mode = \"raw\"\nstop_gap = 3.0").unwrap();
        assert_eq!(cfg.mode, PostProcessMode::Raw);
        assert_eq!(cfg.stop_gap, 3.0);
        assert_eq!(cfg.max_acceleration, 2.4);
        assert!(toml::from_str::<PostProcessConfig>("stop_gapp = 1.0").is_err());
    }
}
