//! nuPlan's LQR trajectory tracker (`LQRTracker`), re-derived.
//!
//! The tracker decouples the kinematic bicycle into two small subsystems and solves a one-step
//! LQR problem for each:
//! - longitudinal: state `[v]`, input `a`; with `a` held over the horizon of `N` steps of `dt`,
//!   `v_N = v_0 + N·dt·a`, and the target is the reference velocity at `t + N·dt`;
//! - lateral: state `[e_lat, e_heading, δ]`, input `δ̇`; linearised, Euler-discretised dynamics
//!   `ė = v·e_ψ`, `ė_ψ = v·(δ/L − κ)`, `δ̇ = u`, composed over the `N` steps with the velocity the
//!   longitudinal command produces and the reference curvature, target zero error at step `N`.
//!
//! Reference velocity and curvature come from two regularised least-squares fits over the whole
//! trajectory resampled at `dt` ([`fit_velocity_curvature_profiles`]). When both the reference
//! and the current speed are at or below `stopping_velocity`, a proportional speed controller
//! with zero steering rate replaces both LQRs.

use crate::geometry::{Pose, wrap_angle};
use crate::state::{EgoState, VehicleParameters};
use crate::trajectory::Trajectory;
use nalgebra::{DMatrix, DVector, Matrix3, RowVector3, Vector3};

/// Small weight on the initial curvature in the curvature fit. It keeps the normal equations
/// positive definite when the fitted speed is zero everywhere (then no heading change carries
/// information about curvature).
const INITIAL_CURVATURE_PENALTY: f64 = 1e-10;

/// Positions in the lateral state vector.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LateralStateIndex {
    /// Rear-axle lateral offset from the reference pose, positive to its left (m).
    LateralError = 0,
    /// Heading minus reference heading (rad).
    HeadingError = 1,
    /// Front tyre steering angle (rad).
    SteeringAngle = 2,
}

const LAT: usize = LateralStateIndex::LateralError as usize;
const HEAD: usize = LateralStateIndex::HeadingError as usize;
const STEER: usize = LateralStateIndex::SteeringAngle as usize;

/// Tracker tuning; [`Default`] is nuPlan's `lqr_tracker.yaml`.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct LqrParams {
    /// Weight on the velocity error at the lookahead time.
    pub q_longitudinal: f64,
    /// Weight on the acceleration command.
    pub r_longitudinal: f64,
    /// Weights on [lateral error, heading error, steering angle] at the end of the horizon.
    pub q_lateral: [f64; 3],
    /// Weight on the steering-rate command.
    pub r_lateral: f64,
    /// Discretisation step of the tracking model and of the reference resampling (s).
    pub discretization_time: f64,
    /// Number of `discretization_time` steps to the lookahead (must be > 1: with Euler
    /// integration a steering rate only reaches the heading after two steps).
    pub tracking_horizon: usize,
    /// Regulariser on acceleration differences in the velocity fit.
    pub jerk_penalty: f64,
    /// Regulariser on curvature rate in the curvature fit.
    pub curvature_rate_penalty: f64,
    /// Gain of the stopping P controller (1/s).
    pub stopping_proportional_gain: f64,
    /// Speed at or below which the stopping controller takes over (m/s).
    pub stopping_velocity: f64,
}

impl Default for LqrParams {
    fn default() -> Self {
        Self {
            q_longitudinal: 10.0,
            r_longitudinal: 1.0,
            q_lateral: [1.0, 10.0, 0.0],
            r_lateral: 1.0,
            discretization_time: 0.1,
            tracking_horizon: 10,
            jerk_penalty: 1e-4,
            curvature_rate_penalty: 1e-2,
            stopping_proportional_gain: 0.5,
            stopping_velocity: 0.2,
        }
    }
}

/// Tracker parameters that make the problem ill-posed.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum LqrParamsError {
    /// `q_longitudinal` or an entry of `q_lateral` is negative or not finite.
    #[error("state weights must be non-negative")]
    NegativeStateWeight,
    /// `r_longitudinal` or `r_lateral` is not a positive finite number.
    #[error("input weights must be positive")]
    NonPositiveInputWeight,
    /// `discretization_time` is not a positive finite number of seconds.
    #[error("discretization_time must be positive")]
    NonPositiveDiscretization,
    /// `tracking_horizon` is 0 or 1 (the lateral subsystem needs two steps to act on the heading).
    #[error("tracking_horizon must be greater than 1")]
    HorizonTooShort,
    /// `jerk_penalty` or `curvature_rate_penalty` is not a positive finite number.
    #[error("jerk and curvature-rate penalties must be positive")]
    NonPositivePenalty,
    /// `stopping_proportional_gain` or `stopping_velocity` is not a positive finite number.
    #[error("stopping gain and stopping velocity must be positive")]
    NonPositiveStopping,
}

impl LqrParams {
    /// Checks that the weights, step, horizon, penalties and stopping constants give a well-posed
    /// tracking problem; the first violated rule is the error.
    pub fn validate(&self) -> Result<(), LqrParamsError> {
        let finite_nonneg = |v: f64| v.is_finite() && v >= 0.0;
        let finite_pos = |v: f64| v.is_finite() && v > 0.0;
        if !finite_nonneg(self.q_longitudinal) || !self.q_lateral.iter().all(|&q| finite_nonneg(q)) {
            return Err(LqrParamsError::NegativeStateWeight);
        }
        if !finite_pos(self.r_longitudinal) || !finite_pos(self.r_lateral) {
            return Err(LqrParamsError::NonPositiveInputWeight);
        }
        if !finite_pos(self.discretization_time) {
            return Err(LqrParamsError::NonPositiveDiscretization);
        }
        if self.tracking_horizon <= 1 {
            return Err(LqrParamsError::HorizonTooShort);
        }
        if !finite_pos(self.jerk_penalty) || !finite_pos(self.curvature_rate_penalty) {
            return Err(LqrParamsError::NonPositivePenalty);
        }
        if !finite_pos(self.stopping_proportional_gain) || !finite_pos(self.stopping_velocity) {
            return Err(LqrParamsError::NonPositiveStopping);
        }
        Ok(())
    }
}

/// Velocity and curvature profiles fitted to poses sampled every `dt`.
///
/// For `N` poses there are `M = N − 1` displacements; `velocity` and `curvature` have `M`
/// entries (at the times of poses `0..M`), `acceleration` and `curvature_rate` have `M − 1`.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct ReferenceProfiles {
    /// Velocity at poses `0..M` (m/s).
    pub velocity: Vec<f64>,
    /// Acceleration between consecutive velocity samples (m/s²).
    pub acceleration: Vec<f64>,
    /// Curvature at poses `0..M` (1/m).
    pub curvature: Vec<f64>,
    /// Curvature rate between consecutive curvature samples (1/(m·s)).
    pub curvature_rate: Vec<f64>,
}

/// `initial + [0, cumsum(derivatives·dt)]`: the profile that the derivatives integrate to.
fn integrate_profile(initial: f64, derivatives: &[f64], dt: f64) -> Vec<f64> {
    let mut out = Vec::with_capacity(derivatives.len() + 1);
    let mut acc = initial;
    out.push(acc);
    for d in derivatives {
        acc += d * dt;
        out.push(acc);
    }
    out
}

/// In-place Cholesky solve of `H x = b` on a dense row-major `m × m` matrix; `None` when `H` is
/// not numerically positive definite. Plain loops rather than nalgebra's generic kernels: the
/// tracker runs once per simulation step (and many times per step inside PDM-Closed), and these
/// loops stay fast in unoptimised test builds.
fn cholesky_solve(h: &[f64], b: &[f64], m: usize) -> Option<Vec<f64>> {
    let mut l = vec![0.0; m * m];
    for i in 0..m {
        for j in 0..=i {
            let mut sum = h[i * m + j];
            for k in 0..j {
                sum -= l[i * m + k] * l[j * m + k];
            }
            if i == j {
                if !(sum > 0.0 && sum.is_finite()) {
                    return None;
                }
                l[i * m + i] = sum.sqrt();
            } else {
                l[i * m + j] = sum / l[j * m + j];
            }
        }
    }
    let mut y = vec![0.0; m];
    for i in 0..m {
        let mut sum = b[i];
        for k in 0..i {
            sum -= l[i * m + k] * y[k];
        }
        y[i] = sum / l[i * m + i];
    }
    let mut x = vec![0.0; m];
    for i in (0..m).rev() {
        let mut sum = y[i];
        for k in i + 1..m {
            sum -= l[k * m + i] * x[k];
        }
        x[i] = sum / l[i * m + i];
    }
    Some(x)
}

/// Solves the symmetric positive (semi-)definite normal equations `H x = b` (row-major `H`),
/// using Cholesky and falling back to the SVD pseudo-inverse (nuPlan uses `pinv` throughout)
/// when `H` is singular.
fn solve_normal_equations(h: Vec<f64>, b: Vec<f64>) -> Vec<f64> {
    let m = b.len();
    if let Some(x) = cholesky_solve(&h, &b, m) {
        return x;
    }
    let hm = DMatrix::from_row_slice(m, m, &h);
    match hm.pseudo_inverse(1e-15) {
        Ok(pinv) => (pinv * DVector::from_vec(b)).iter().copied().collect(),
        // Only reachable for a non-finite matrix; zero is the neutral fit.
        Err(_) => vec![0.0; m],
    }
}

/// Normal equations of the lower-triangular "initial value plus integrated rate" design shared by
/// both fits: row `k` is `w_k·[1, dt, dt, …, dt (k times), 0, …]` over unknowns
/// `[x_0, ẋ_0, …, ẋ_{M-2}]`, observation `y_k`. Returns `(AᵀA, Aᵀy)` built in O(M²) from suffix
/// sums instead of forming `A`: entry `(i, j)` only sums rows `k ≥ max(i, j)`.
fn integrated_design_normal_equations(weights: &[f64], y: &[f64], dt: f64) -> (Vec<f64>, Vec<f64>) {
    let m = weights.len();
    // suffix_w2[k] = Σ_{r≥k} w_r², suffix_wy[k] = Σ_{r≥k} w_r·y_r.
    let mut suffix_w2 = vec![0.0; m + 1];
    let mut suffix_wy = vec![0.0; m + 1];
    for k in (0..m).rev() {
        suffix_w2[k] = suffix_w2[k + 1] + weights[k] * weights[k];
        suffix_wy[k] = suffix_wy[k + 1] + weights[k] * y[k];
    }
    let column_scale = |j: usize| if j == 0 { 1.0 } else { dt };
    let mut h = vec![0.0; m * m];
    for i in 0..m {
        for j in 0..m {
            h[i * m + j] = column_scale(i) * column_scale(j) * suffix_w2[i.max(j)];
        }
    }
    let b = (0..m).map(|i| column_scale(i) * suffix_wy[i]).collect();
    (h, b)
}

/// Fits initial velocity and accelerations to pose displacements (nuPlan's jerk-penalised fit).
///
/// Displacement `k` is modelled as `dt·v_k·(cos h_k, sin h_k)` with `v_k = v_0 + dt·Σ_{j<k} a_j`.
/// Because the direction is a unit vector, the 2-D residual splits into a constant (the part of the
/// displacement across the heading) plus the scalar residual `dt·v_k − (cos h_k, sin h_k)·Δp_k`,
/// so we solve that scalar problem: it has the same minimiser and a 2× smaller design matrix.
fn fit_velocity(displacements: &[[f64; 2]], headings: &[f64], dt: f64, jerk_penalty: f64) -> (f64, Vec<f64>) {
    let m = displacements.len();
    // Unknowns: [v_0, a_0, ..., a_{M-2}].
    let y: Vec<f64> = displacements
        .iter()
        .zip(headings)
        .map(|(d, h)| {
            let (s, c) = h.sin_cos();
            c * d[0] + s * d[1]
        })
        .collect();
    let (mut h, b) = integrated_design_normal_equations(&vec![dt; m], &y, dt);
    // Jerk regulariser: squared differences of consecutive accelerations (columns 1..M).
    for i in 1..m.saturating_sub(1) {
        h[i * m + i] += jerk_penalty;
        h[(i + 1) * m + i + 1] += jerk_penalty;
        h[i * m + i + 1] -= jerk_penalty;
        h[(i + 1) * m + i] -= jerk_penalty;
    }
    let x = solve_normal_equations(h, b);
    (x[0], x.iter().skip(1).copied().collect())
}

/// Fits initial curvature and curvature rates to heading displacements given the velocities:
/// `Δh_k = dt·v_k·κ_k`, `κ_k = κ_0 + dt·Σ_{j<k} κ̇_j`, with a curvature-rate penalty.
fn fit_curvature(
    heading_displacements: &[f64],
    velocity: &[f64],
    dt: f64,
    curvature_rate_penalty: f64,
) -> (f64, Vec<f64>) {
    let m = heading_displacements.len();
    let weights: Vec<f64> = velocity[..m].iter().map(|v| v * dt).collect();
    let (mut h, b) = integrated_design_normal_equations(&weights, heading_displacements, dt);
    h[0] += INITIAL_CURVATURE_PENALTY;
    for i in 1..m {
        h[i * m + i] += curvature_rate_penalty;
    }
    let x = solve_normal_equations(h, b);
    (x[0], x.iter().skip(1).copied().collect())
}

/// Joint velocity / curvature estimation from poses sampled every `dt` (nuPlan's
/// `get_velocity_curvature_profiles_with_derivatives_from_poses`). Needs at least two poses;
/// with fewer the profiles are empty.
pub fn fit_velocity_curvature_profiles(
    poses: &[Pose],
    dt: f64,
    jerk_penalty: f64,
    curvature_rate_penalty: f64,
) -> ReferenceProfiles {
    if poses.len() < 2 {
        return ReferenceProfiles::default();
    }
    let displacements: Vec<[f64; 2]> = poses.windows(2).map(|w| [w[1].x - w[0].x, w[1].y - w[0].y]).collect();
    let heading_displacements: Vec<f64> = poses.windows(2).map(|w| wrap_angle(w[1].heading - w[0].heading)).collect();
    let headings: Vec<f64> = poses[..poses.len() - 1].iter().map(|p| p.heading).collect();

    let (v0, acceleration) = fit_velocity(&displacements, &headings, dt, jerk_penalty);
    let velocity = integrate_profile(v0, &acceleration, dt);
    let (k0, curvature_rate) = fit_curvature(&heading_displacements, &velocity, dt, curvature_rate_penalty);
    let curvature = integrate_profile(k0, &curvature_rate, dt);
    ReferenceProfiles { velocity, acceleration, curvature, curvature_rate }
}

/// Resamples a trajectory every `dt` from its start: times `start, start+dt, …` strictly before
/// the end, plus one more when it still fits (nuPlan's `get_interpolated_reference_trajectory_poses`).
/// Times are counted in whole microseconds like nuPlan, so that 8.0 s / 0.1 s gives 81 samples.
pub fn sample_trajectory_poses(trajectory: &Trajectory, dt: f64) -> (Vec<f64>, Vec<Pose>) {
    const US_PER_S: f64 = 1e6;
    let start_us = (trajectory.start_time() * US_PER_S).round() as i64;
    let end_us = (trajectory.end_time() * US_PER_S).round() as i64;
    let step_us = ((dt * US_PER_S) as i64).max(1);
    let mut times_us: Vec<i64> = (start_us..end_us).step_by(step_us as usize).collect();
    match times_us.last().copied() {
        Some(last) if last + step_us <= end_us => times_us.push(last + step_us),
        None => times_us.push(start_us),
        _ => {}
    }
    let times: Vec<f64> = times_us.iter().map(|&t| t as f64 / US_PER_S).collect();
    let poses = times.iter().map(|&t| trajectory.state_at(t).rear_axle).collect();
    (times, poses)
}

/// `numpy.interp` for one point: linear inside `xs`, clamped to the end values outside.
fn interp(x: f64, xs: &[f64], ys: &[f64]) -> f64 {
    let n = xs.len().min(ys.len());
    if n == 0 {
        return 0.0;
    }
    if x <= xs[0] {
        return ys[0];
    }
    if x >= xs[n - 1] {
        return ys[n - 1];
    }
    let i = xs[..n].partition_point(|&v| v <= x) - 1;
    let w = (x - xs[i]) / (xs[i + 1] - xs[i]);
    ys[i] + w * (ys[i + 1] - ys[i])
}

/// nuPlan's LQR tracker: turns a trajectory into an acceleration and a steering-rate command.
#[derive(Debug, Clone)]
pub struct LqrTracker {
    params: LqrParams,
}

impl Default for LqrTracker {
    fn default() -> Self {
        Self::new(LqrParams::default())
    }
}

impl LqrTracker {
    /// # Panics
    /// If the parameters fail [`LqrParams::validate`] (a configuration bug); use
    /// [`LqrTracker::try_new`] for parameters read from user input.
    pub fn new(params: LqrParams) -> Self {
        match Self::try_new(params) {
            Ok(t) => t,
            Err(e) => panic!("invalid LQR parameters: {e}"),
        }
    }

    /// A tracker with validated `params`; the error names the first ill-posed parameter.
    pub fn try_new(params: LqrParams) -> Result<Self, LqrParamsError> {
        params.validate()?;
        Ok(Self { params })
    }

    /// Tuning this tracker runs with.
    pub fn params(&self) -> &LqrParams {
        &self.params
    }

    /// Returns (rear-axle longitudinal acceleration command m/s², steering-rate command rad/s)
    /// for tracking `trajectory` from `current` (at `current.time_s`).
    pub fn track(&self, current: &EgoState, trajectory: &Trajectory, vehicle: &VehicleParameters) -> (f64, f64) {
        let _span = tracing::trace_span!("lqr_track").entered();
        let p = &self.params;
        // Reference profiles over the whole trajectory; velocity at the lookahead time and the
        // curvature over the horizon are read off them.
        let (mut times, poses) = sample_trajectory_poses(trajectory, p.discretization_time);
        let profiles =
            fit_velocity_curvature_profiles(&poses, p.discretization_time, p.jerk_penalty, p.curvature_rate_penalty);
        // Profiles hold one sample fewer than the poses.
        times.truncate(times.len().saturating_sub(1));
        self.track_profiles(current, trajectory, &times, &profiles, vehicle)
    }

    /// [`LqrTracker::track`] with the reference profiles already fitted (`profile_times[i]` is the
    /// time of `profiles.velocity[i]`): lets a caller that tracks one trajectory over many steps
    /// (PDM-Closed's proposal simulation) fit once.
    pub fn track_profiles(
        &self,
        current: &EgoState,
        trajectory: &Trajectory,
        profile_times: &[f64],
        profiles: &ReferenceProfiles,
        vehicle: &VehicleParameters,
    ) -> (f64, f64) {
        let p = &self.params;
        let dt = p.discretization_time;
        let n = p.tracking_horizon;
        let now = current.time_s;

        // Initial error in the frame of the reference pose at the current time.
        let reference_now = trajectory.state_at(now).rear_axle;
        let dx = current.rear_axle.x - reference_now.x;
        let dy = current.rear_axle.y - reference_now.y;
        let (s, c) = reference_now.heading.sin_cos();
        let lateral_error = -dx * s + dy * c;
        let heading_error = wrap_angle(current.rear_axle.heading - reference_now.heading);
        let initial_velocity = current.velocity[0];
        let initial_lateral = Vector3::new(lateral_error, heading_error, current.steering_angle);

        let reference_velocity = interp(now + n as f64 * dt, profile_times, &profiles.velocity);
        if reference_velocity <= p.stopping_velocity && initial_velocity <= p.stopping_velocity {
            return self.stopping_controller(initial_velocity, reference_velocity);
        }
        let accel = self.longitudinal(initial_velocity, reference_velocity);
        let velocity: Vec<f64> = (0..n).map(|k| initial_velocity + k as f64 * dt * accel).collect();
        let curvature: Vec<f64> =
            (0..n).map(|k| interp(now + k as f64 * dt, profile_times, &profiles.curvature)).collect();
        let steering_rate = self.lateral(initial_lateral, &velocity, &curvature, vehicle.wheel_base);
        (accel, steering_rate)
    }

    /// Proportional speed control with zero steering rate, near standstill.
    fn stopping_controller(&self, initial_velocity: f64, reference_velocity: f64) -> (f64, f64) {
        (-self.params.stopping_proportional_gain * (initial_velocity - reference_velocity), 0.0)
    }

    /// One-step LQR on `v_N = v_0 + (N·dt)·a` towards the reference velocity.
    fn longitudinal(&self, initial_velocity: f64, reference_velocity: f64) -> f64 {
        let p = &self.params;
        let b = p.tracking_horizon as f64 * p.discretization_time;
        let error_zero_input = initial_velocity - reference_velocity;
        -(b * p.q_longitudinal * error_zero_input) / (b * p.q_longitudinal * b + p.r_longitudinal)
    }

    /// One-step LQR on the lateral model composed over the horizon: `x_N = A x_0 + B u + g`.
    fn lateral(&self, initial: Vector3<f64>, velocity: &[f64], curvature: &[f64], wheel_base: f64) -> f64 {
        let p = &self.params;
        let dt = p.discretization_time;
        let mut a = Matrix3::<f64>::identity();
        let mut b = Vector3::<f64>::zeros();
        let mut g = Vector3::<f64>::zeros();
        let mut input = Vector3::<f64>::zeros();
        input[STEER] = dt;
        for (&v, &k) in velocity.iter().zip(curvature) {
            let mut step = Matrix3::<f64>::identity();
            step[(LAT, HEAD)] = v * dt;
            step[(HEAD, STEER)] = v * dt / wheel_base;
            let mut affine = Vector3::<f64>::zeros();
            affine[HEAD] = -v * k * dt;
            a = step * a;
            b = step * b + input;
            g = step * g + affine;
        }
        let mut error_zero_input = a * initial + g;
        for idx in [HEAD, STEER] {
            error_zero_input[idx] = wrap_angle(error_zero_input[idx]);
        }
        let q = Matrix3::from_diagonal(&Vector3::from(p.q_lateral));
        let bt: RowVector3<f64> = b.transpose();
        let denom = (bt * q * b)[(0, 0)] + p.r_lateral;
        -(bt * q * error_zero_input)[(0, 0)] / denom
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn straight_trajectory(speed: f64, t0: f64) -> Trajectory {
        let states = (0..=80)
            .map(|k| {
                let t = k as f64 * 0.1;
                EgoState {
                    time_s: t0 + t,
                    rear_axle: Pose::new(speed * t, 0.0, 0.0),
                    velocity: [speed, 0.0],
                    ..Default::default()
                }
            })
            .collect();
        Trajectory::new(states)
    }

    #[test]
    fn profile_fit_recovers_constant_speed_and_curvature() {
        // Circle of radius 20 m at 5 m/s.
        let (r, v, dt) = (20.0, 5.0, 0.1);
        let poses: Vec<Pose> = (0..=40)
            .map(|k| {
                let th = v * k as f64 * dt / r;
                Pose::new(r * th.sin(), r * (1.0 - th.cos()), th)
            })
            .collect();
        let prof = fit_velocity_curvature_profiles(&poses, dt, 1e-4, 1e-2);
        assert_eq!(prof.velocity.len(), 40);
        assert_eq!(prof.acceleration.len(), 39);
        // Chord vs arc: the fitted speed is the chord speed, within 0.01 %.
        for vk in &prof.velocity {
            assert!((vk - v).abs() < 1e-3, "velocity {vk}");
        }
        for kk in &prof.curvature {
            assert!((kk - 1.0 / r).abs() < 1e-3, "curvature {kk}");
        }
    }

    /// The structured normal equations equal the explicit 2-D design of nuPlan's velocity fit.
    #[test]
    fn structured_velocity_fit_matches_dense_two_dimensional_fit() {
        let dt = 0.1;
        let poses: Vec<Pose> = (0..=30)
            .map(|k| {
                let t = k as f64 * dt;
                Pose::new(3.0 * t + 0.4 * t * t, 0.5 * (1.3 * t).sin(), 0.2 * (1.3 * t).cos() + 0.05 * t)
            })
            .collect();
        let m = poses.len() - 1;
        let mut a = DMatrix::<f64>::zeros(2 * m, m);
        let mut y = DVector::<f64>::zeros(2 * m);
        for k in 0..m {
            let (s, c) = poses[k].heading.sin_cos();
            y[2 * k] = poses[k + 1].x - poses[k].x;
            y[2 * k + 1] = poses[k + 1].y - poses[k].y;
            a[(2 * k, 0)] = c * dt;
            a[(2 * k + 1, 0)] = s * dt;
            for j in 1..=k {
                a[(2 * k, j)] = c * dt * dt;
                a[(2 * k + 1, j)] = s * dt * dt;
            }
        }
        let mut jerk = DMatrix::<f64>::zeros(m - 2, m);
        for r in 0..m - 2 {
            jerk[(r, r + 1)] = -1.0;
            jerk[(r, r + 2)] = 1.0;
        }
        let h = a.transpose() * &a + 1e-4 * jerk.transpose() * &jerk;
        let dense = h.pseudo_inverse(1e-15).unwrap() * a.transpose() * y;
        let displacements: Vec<[f64; 2]> = poses.windows(2).map(|w| [w[1].x - w[0].x, w[1].y - w[0].y]).collect();
        let headings: Vec<f64> = poses[..m].iter().map(|p| p.heading).collect();
        let (v0, acc) = fit_velocity(&displacements, &headings, dt, 1e-4);
        assert!((v0 - dense[0]).abs() < 1e-6, "{v0} vs {}", dense[0]);
        for (j, aj) in acc.iter().enumerate() {
            assert!((aj - dense[j + 1]).abs() < 1e-5, "a[{j}] {aj} vs {}", dense[j + 1]);
        }
    }

    #[test]
    fn sampling_counts_like_nuplan() {
        let traj = straight_trajectory(5.0, 1.3);
        let (times, poses) = sample_trajectory_poses(&traj, 0.1);
        assert_eq!(times.len(), 81);
        assert_eq!(poses.len(), 81);
        assert!((times[80] - 9.3).abs() < 1e-9);
    }

    #[test]
    fn on_reference_gives_zero_commands() {
        let traj = straight_trajectory(5.0, 0.0);
        let tracker = LqrTracker::default();
        let (a, u) = tracker.track(&traj.states[0], &traj, &VehicleParameters::PACIFICA);
        assert!(a.abs() < 1e-6, "accel {a}");
        assert!(u.abs() < 1e-9, "steering rate {u}");
    }

    #[test]
    fn lateral_offset_steers_back() {
        let traj = straight_trajectory(5.0, 0.0);
        let mut ego = traj.states[0];
        // Ego 0.5 m to the left of the reference: steer right (negative rate).
        ego.rear_axle.y = 0.5;
        let (_, u) = LqrTracker::default().track(&ego, &traj, &VehicleParameters::PACIFICA);
        assert!(u < -1e-3, "steering rate {u}");
    }

    #[test]
    fn slower_than_reference_accelerates_and_stop_uses_p_controller() {
        let traj = straight_trajectory(5.0, 0.0);
        let mut ego = traj.states[0];
        ego.velocity = [3.0, 0.0];
        let (a, _) = LqrTracker::default().track(&ego, &traj, &VehicleParameters::PACIFICA);
        // 10·1·(5−3)/(10·1+1) = 1.818 m/s².
        assert!((a - 20.0 / 11.0).abs() < 1e-3, "accel {a}");

        let stop = straight_trajectory(0.0, 0.0);
        let mut ego = stop.states[0];
        ego.velocity = [0.1, 0.0];
        let (a, u) = LqrTracker::default().track(&ego, &stop, &VehicleParameters::PACIFICA);
        assert!((a + 0.05).abs() < 1e-6, "accel {a}");
        assert_eq!(u, 0.0);
    }

    #[test]
    fn invalid_params_are_refused() {
        let p = LqrParams { tracking_horizon: 1, ..Default::default() };
        assert_eq!(LqrTracker::try_new(p).unwrap_err(), LqrParamsError::HorizonTooShort);
        let p = LqrParams { r_lateral: 0.0, ..Default::default() };
        assert_eq!(LqrTracker::try_new(p).unwrap_err(), LqrParamsError::NonPositiveInputWeight);
    }
}
