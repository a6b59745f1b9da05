//! Longitudinal and lateral driver models used to roll out logged traffic and the expert.
//!
//! Two longitudinal models share the same inputs (speed, the gap to the nearest leader on the
//! path, stop points ahead):
//! - background vehicles use the Intelligent Driver Model (IDM) with an exponent of 4, treating
//!   stop points (red lights, yielding to pedestrians, scripted queue heads) as standing leaders;
//! - the expert ("human-like driver") adds to IDM a cruise controller with curvature preview
//!   (bounded lateral acceleration in curves), a constant-deceleration stopping profile for
//!   standing obstacles (so that it comes to a firm, not asymptotic, stop at a chosen gap), a
//!   standstill hold, and a jerk limit. Its output is bounded by comfortable limits.
//!
//! The lateral model is a quintic lane-change offset profile: zero lateral velocity and
//! acceleration at both ends, peak lateral acceleration 5.77·D/T² for an offset D over T seconds.

/// IDM parameters (SI units).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct IdmParams {
    /// Desired speed (m/s).
    pub v_des: f64,
    /// Maximum acceleration (m/s²).
    pub a_max: f64,
    /// Comfortable deceleration (m/s²).
    pub b_comf: f64,
    /// Time headway (s).
    pub headway: f64,
    /// Standstill gap (m).
    pub min_gap: f64,
}

/// IDM acceleration exponent.
const IDM_DELTA: f64 = 4.0;
/// Hardest deceleration any rolled-out vehicle uses (m/s²).
pub const EMERGENCY_DECEL: f64 = 6.0;

/// The nearest obstacle ahead on the path.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Leader {
    /// Bumper-to-bumper gap (m).
    pub gap: f64,
    /// Leader speed along the path (m/s).
    pub speed: f64,
}

/// Free-road term; above the desired speed it brakes gently instead of IDM's steep quartic.
fn idm_free(p: &IdmParams, v: f64) -> f64 {
    let v0 = p.v_des.max(0.1);
    if v <= v0 {
        p.a_max * (1.0 - (v / v0).powf(IDM_DELTA))
    } else {
        -p.b_comf * (1.0 - (v0 / v).powf(p.a_max * IDM_DELTA / p.b_comf))
    }
}

/// IDM acceleration (m/s²) for speed `v` behind an optional leader.
pub fn idm_accel(p: &IdmParams, v: f64, leader: Option<Leader>) -> f64 {
    let free = idm_free(p, v);
    let Some(l) = leader else { return free.max(-EMERGENCY_DECEL) };
    let dv = v - l.speed;
    let s_star = p.min_gap + (v * p.headway + v * dv / (2.0 * (p.a_max * p.b_comf).sqrt())).max(0.0);
    let gap = l.gap.max(0.05);
    let interaction = p.a_max * (s_star / gap).powi(2);
    (free - interaction).clamp(-EMERGENCY_DECEL, p.a_max)
}

/// The expert's extra parameters on top of its IDM.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ExpertParams {
    /// The expert's IDM (car following and free-road term); the rollout caps its `v_des` by the
    /// lane's speed limit.
    pub idm: IdmParams,
    /// Lateral acceleration the driver accepts in curves (m/s²).
    pub lat_accel_max: f64,
    /// Deceleration of the stopping profile (m/s²).
    pub stop_decel: f64,
    /// Gap kept to a standing obstacle (m).
    pub stop_gap: f64,
    /// Jerk limit when easing in acceleration (m/s³).
    pub jerk: f64,
    /// Comfortable deceleration bound of the output (m/s², positive).
    pub decel_limit: f64,
}

/// Longitudinal acceleration bound of the expert (m/s²); with [`EXPERT_DECEL_MAX`] the
/// comfort bounds it never leaves, inside nuPlan's comfort limits (−4.05, 2.40).
pub const EXPERT_ACCEL_MAX: f64 = 2.0;
/// Longitudinal deceleration bound of the expert (m/s², positive).
pub const EXPERT_DECEL_MAX: f64 = 3.6;

/// What the expert sees at one step.
#[derive(Debug, Clone, Default)]
pub struct ExpertInputs {
    /// Current speed (m/s).
    pub v: f64,
    /// Acceleration applied at the previous step (m/s²).
    pub a_prev: f64,
    /// Nearest moving or standing vehicle ahead.
    pub leader: Option<Leader>,
    /// Distances (m, from the front bumper) to stop points ahead: red lights, crosswalks with
    /// pedestrians, scripted stops.
    pub stops: Vec<f64>,
    /// Speed cap (m/s) at preview distances: `(distance ahead, max speed)` from speed limits and
    /// curvature.
    pub speed_caps: Vec<(f64, f64)>,
}

/// Speed below which a leader counts as standing (m/s).
pub const STANDING_SPEED: f64 = 0.2;
/// Speed below which the expert is considered at rest (m/s).
const REST_SPEED: f64 = 0.05;

/// Acceleration demanded by the constant-deceleration stopping profile for a standing obstacle
/// `d` metres beyond the desired stopping point; `None` when braking is not needed yet.
fn stop_profile(p: &ExpertParams, v: f64, d: f64) -> Option<f64> {
    if d <= 0.0 {
        return Some(if v > REST_SPEED { -p.decel_limit } else { 0.0 });
    }
    let needed = v * v / (2.0 * d);
    (needed >= p.stop_decel).then_some(-needed)
}

/// The expert's acceleration (m/s²) for one step of length `dt`.
pub fn expert_accel(p: &ExpertParams, inp: &ExpertInputs, dt: f64) -> f64 {
    let v = inp.v;
    // Cruise: approach the lowest speed cap reachable at a comfortable deceleration.
    let mut a = idm_free(&p.idm, v);
    for &(dist, cap) in &inp.speed_caps {
        if v > cap {
            let needed = if dist <= 0.5 { 2.0 * (cap - v) } else { (cap * cap - v * v) / (2.0 * dist) };
            a = a.min(needed);
        } else if dist <= 0.5 {
            // Track the cap where we are without overshooting it.
            a = a.min(cap - v);
        }
    }
    let mut hold = false;
    if let Some(l) = inp.leader {
        a = a.min(idm_accel(&p.idm, v, Some(l)));
        if l.speed < STANDING_SPEED {
            let d = l.gap - p.stop_gap;
            if let Some(s) = stop_profile(p, v, d) {
                a = a.min(s);
            }
            // Do not creep up to a standing leader once stopped near the chosen gap.
            if d < 1.5 && v < 0.3 {
                hold = true;
            }
        }
    }
    for &d_stop in &inp.stops {
        let virtual_leader = Leader { gap: d_stop.max(0.05), speed: 0.0 };
        a = a.min(idm_accel(&p.idm, v, Some(virtual_leader)));
        let d = d_stop - 0.5;
        if let Some(s) = stop_profile(p, v, d) {
            a = a.min(s);
        }
        if d < 2.0 && v < 0.3 {
            hold = true;
        }
    }
    if hold && v < 0.3 {
        // Brake the last few centimetres per second to rest and stay there.
        return if v > REST_SPEED { -(v / dt).min(p.decel_limit) } else { -v / dt };
    }
    // Jerk limit when easing in acceleration or easing off braking; braking harder is allowed
    // faster, like a driver's foot moving to the brake.
    let up = p.jerk * dt;
    let down = 3.0 * p.jerk * dt;
    let mut a = a.clamp(inp.a_prev - down, inp.a_prev + up);
    // The desired speed is capped by the speed limit: never step over it.
    if v <= p.idm.v_des {
        a = a.min((p.idm.v_des - v) / dt);
    }
    a.clamp(-p.decel_limit.min(EXPERT_DECEL_MAX), p.idm.a_max.min(EXPERT_ACCEL_MAX))
}

/// A lateral offset plan relative to the path: the offset decays from `from` to 0 between
/// `start` and `start + duration` (s) with a quintic profile; a constant offset when
/// `duration` is 0.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct LateralPlan {
    /// Lateral offset (m, positive left) at and before `start`.
    pub from: f64,
    /// Time (s) at which the offset starts to decay; log time (0 at log step 0) in the rollout.
    pub start: f64,
    /// Time (s) over which the offset decays to 0; 0 holds `from` for ever.
    pub duration: f64,
}

impl LateralPlan {
    /// A constant offset `offset` (m, positive left), such as a cyclist riding on the shoulder.
    pub fn constant(offset: f64) -> Self {
        Self { from: offset, start: 0.0, duration: 0.0 }
    }

    /// Offset (m, positive left) and its time derivative (m/s) at time `t`.
    pub fn at(&self, t: f64) -> (f64, f64) {
        if self.duration <= 0.0 {
            return (self.from, 0.0);
        }
        let tau = ((t - self.start) / self.duration).clamp(0.0, 1.0);
        let q = tau * tau * tau * (10.0 - 15.0 * tau + 6.0 * tau * tau);
        let dq = 30.0 * tau * tau * (1.0 - tau) * (1.0 - tau) / self.duration;
        (self.from * (1.0 - q), -self.from * dq)
    }

    /// Whether the plan is a lane change: an offset of more than 0.5 m that decays over a
    /// non-zero `duration`.
    pub fn is_lane_change(&self) -> bool {
        self.duration > 0.0 && self.from.abs() > 0.5
    }
}

/// A lateral offset as a function of arc length: a swerve around an obstacle. The offset rises
/// from 0 to `offset` over `[s_start, s_start + ramp]`, holds for `hold` metres and returns to 0
/// over the next `ramp` metres, with quintic ramps (zero slope and curvature at both ends). Tied
/// to arc length rather than time so that a driver who waits behind the obstacle swerves along
/// the same line once it drives on.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Nudge {
    /// Peak lateral offset (m, positive left).
    pub offset: f64,
    /// Arc length of the box centre on the path at which the offset starts to rise (m).
    pub s_start: f64,
    /// Length of each quintic ramp (m).
    pub ramp: f64,
    /// Length of the stretch held at `offset` (m).
    pub hold: f64,
}

impl Nudge {
    /// Offset (m, positive left) and its slope d offset / ds at arc length `s`.
    pub fn at(&self, s: f64) -> (f64, f64) {
        let ramp = self.ramp.max(1e-6);
        let up = (s - self.s_start) / ramp;
        let down = (s - self.s_start - ramp - self.hold) / ramp;
        let quintic = |tau: f64| {
            let tau = tau.clamp(0.0, 1.0);
            (tau * tau * tau * (10.0 - 15.0 * tau + 6.0 * tau * tau), 30.0 * tau * tau * (1.0 - tau) * (1.0 - tau))
        };
        if down > 0.0 {
            let (q, dq) = quintic(down);
            (self.offset * (1.0 - q), -self.offset * dq / ramp)
        } else {
            let (q, dq) = quintic(up);
            (self.offset * q, self.offset * dq / ramp)
        }
    }

    /// Arc length after which the offset is back to 0.
    pub fn s_end(&self) -> f64 {
        self.s_start + 2.0 * self.ramp + self.hold
    }

    /// The shortest quintic ramp (m) that shifts by `offset` at `speed` within lateral
    /// acceleration `lat_accel`: the quintic's peak curvature is `5.77 · offset / ramp²`.
    pub fn ramp_for(offset: f64, speed: f64, lat_accel: f64) -> f64 {
        (5.774 * offset.abs() * speed * speed / lat_accel.max(0.1)).sqrt()
    }
}

/// Integrates one step of longitudinal motion; returns `(s, v, a_applied)` where the applied
/// acceleration accounts for the speed floor at zero.
pub fn integrate(s: f64, v: f64, a: f64, dt: f64) -> (f64, f64, f64) {
    let v1 = (v + a * dt).max(0.0);
    let a_applied = (v1 - v) / dt;
    (s + 0.5 * (v + v1) * dt, v1, a_applied)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn expert() -> ExpertParams {
        ExpertParams {
            idm: IdmParams { v_des: 10.0, a_max: 1.5, b_comf: 2.0, headway: 1.2, min_gap: 1.5 },
            lat_accel_max: 2.0,
            stop_decel: 1.2,
            stop_gap: 2.5,
            jerk: 3.0,
            decel_limit: 3.5,
        }
    }

    #[test]
    fn idm_follows_at_equilibrium_and_brakes_when_close() {
        let p = IdmParams { v_des: 15.0, a_max: 1.0, b_comf: 2.0, headway: 1.5, min_gap: 2.0 };
        assert!(idm_accel(&p, 0.0, None) > 0.9);
        let far = idm_accel(&p, 10.0, Some(Leader { gap: 200.0, speed: 10.0 }));
        let near = idm_accel(&p, 10.0, Some(Leader { gap: 5.0, speed: 10.0 }));
        assert!(far > 0.0 && near < -1.0);
        assert!(idm_free(&p, 30.0) < 0.0 && idm_free(&p, 30.0) >= -p.b_comf);
    }

    #[test]
    fn expert_stops_firmly_at_the_chosen_gap_behind_a_standing_leader() {
        let p = expert();
        let dt = 0.1;
        let (mut s, mut v, mut a) = (0.0, 8.0, 0.0);
        let obstacle = 60.0;
        let mut min_a_below = 0.0f64;
        for _ in 0..400 {
            let inp = ExpertInputs {
                v,
                a_prev: a,
                leader: Some(Leader { gap: obstacle - s, speed: 0.0 }),
                ..Default::default()
            };
            let cmd = expert_accel(&p, &inp, dt);
            let (s1, v1, a1) = integrate(s, v, cmd, dt);
            if v > 0.0 && v < 0.3 {
                min_a_below = min_a_below.min(a1);
            }
            assert!(a1 > -EXPERT_DECEL_MAX - 1e-9 && a1 < EXPERT_ACCEL_MAX + 1e-9);
            (s, v, a) = (s1, v1, a1);
        }
        assert_eq!(v, 0.0);
        let gap = obstacle - s;
        assert!(gap > 1.5 && gap < 4.0, "stopped at gap {gap}");
        assert!(min_a_below < -0.6, "final braking was only {min_a_below}");
    }

    #[test]
    fn nudge_rises_holds_and_returns_smoothly() {
        let n = Nudge { offset: 1.5, s_start: 10.0, ramp: 12.0, hold: 8.0 };
        assert_eq!(n.at(0.0), (0.0, 0.0));
        assert_eq!(n.at(22.0).0, 1.5);
        assert!((n.at(16.0).0 - 0.75).abs() < 1e-9 && n.at(16.0).1 > 0.0);
        assert!((n.at(36.0).0 - 0.75).abs() < 1e-9 && n.at(36.0).1 < 0.0);
        assert_eq!(n.at(n.s_end() + 1.0), (0.0, 0.0));
        // Peak curvature of the ramp chosen for 8 m/s and 1.5 m/s² gives that acceleration.
        let ramp = Nudge::ramp_for(1.5, 8.0, 1.5);
        let m = Nudge { ramp, ..n };
        let h = 1e-3;
        let peak = (0..1000)
            .map(|i| {
                let s = m.s_start + ramp * i as f64 / 1000.0;
                ((m.at(s + h).1 - m.at(s - h).1) / (2.0 * h)).abs()
            })
            .fold(0.0, f64::max);
        assert!((peak * 64.0 - 1.5).abs() < 0.02, "peak lateral acceleration {}", peak * 64.0);
    }

    #[test]
    fn lane_change_profile_is_smooth() {
        let lc = LateralPlan { from: 3.5, start: 1.0, duration: 4.0 };
        assert_eq!(lc.at(0.0), (3.5, 0.0));
        assert!(lc.at(5.0).0.abs() < 1e-12 && lc.at(5.0).1.abs() < 1e-12);
        let (mid, vel) = lc.at(3.0);
        assert!((mid - 1.75).abs() < 1e-9 && vel < 0.0);
    }
}
