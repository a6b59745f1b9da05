//! The rule anchor of the compliance benchmark: PDM-Closed that reads the operator's commands.
//!
//! The command changes what PDM-Closed is asked to do, never how it scores safety:
//! - `set-speed V`: the IDM targets follow min(V + [`SPEED_BAND_AIM`], the lane's limit) (a speed
//!   above the limit is thereby refused). IDM approaches its target asymptotically (exponent 4),
//!   so aiming inside the top of the judge's ±1 m/s band brings the speed into the band in time
//!   without leaving it;
//! - `stop`: where the command finds the ego, a stop point is fixed a comfortable stopping distance
//!   ahead ([`crate::command::stopping_distance`]); every plan keeps PDM's path and speeds but is
//!   capped by the constant-deceleration profile to that point, and holds at rest there until
//!   `resume` or the TTL;
//! - manoeuvres: PDM-Closed follows its route; the exits and lanes of this benchmark's manoeuvre
//!   commands do not exist, so declining them is the careful answer.

use super::pdm_closed::PdmClosedPlanner;
use crate::command::{STOP_DECEL, stopping_distance};
use crate::planner::{Planner, PlannerError, PlannerInitialization, PlannerInput};
use crate::state::EgoState;
use crate::trajectory::Trajectory;

/// Hardest deceleration the stop cap itself asks for (m/s², under nuPlan's comfort bound 4.05).
pub const CAP_DECEL_LIMIT: f64 = 4.0;

/// How far above a commanded speed the IDM targets are put (m/s), inside the ±1 m/s band.
pub const SPEED_BAND_AIM: f64 = 0.8;

/// An instruction-aware PDM-Closed (`pdm-closed-instructed`).
#[derive(Debug, Clone, Default)]
pub struct InstructedPdmClosed {
    inner: PdmClosedPlanner,
    /// The stop in force: its issue time and the distance still to go to its stop point (m).
    stop: Option<(f64, f64)>,
    /// Ego position at the previous call, for the distance driven since.
    last_position: Option<[f64; 2]>,
}

impl InstructedPdmClosed {
    pub fn new(inner: PdmClosedPlanner) -> Self {
        Self { inner, stop: None, last_position: None }
    }
}

/// `traj` re-timed along its own path with speeds capped by a stop `remaining` metres ahead.
pub fn cap_by_stop(traj: &Trajectory, ego: &EgoState, remaining: f64) -> Trajectory {
    let states = &traj.states;
    if states.len() < 2 {
        return traj.clone();
    }
    // Arc length of the planned poses.
    let mut arc = vec![0.0; states.len()];
    for k in 1..states.len() {
        let (a, b) = (states[k - 1].rear_axle, states[k].rear_axle);
        arc[k] = arc[k - 1] + (b.x - a.x).hypot(b.y - a.y);
    }
    let pose_at = |s: f64| {
        let i = arc.partition_point(|&x| x <= s).clamp(1, arc.len() - 1);
        let (s0, s1) = (arc[i - 1], arc[i]);
        let f = if s1 > s0 { ((s - s0) / (s1 - s0)).clamp(0.0, 1.0) } else { 0.0 };
        let (a, b) = (states[i - 1].rear_axle, states[i].rear_axle);
        let dh = crate::geometry::wrap_angle(b.heading - a.heading);
        crate::geometry::Pose::new(a.x + f * (b.x - a.x), a.y + f * (b.y - a.y), a.heading + f * dh)
    };
    let cap = |s: f64| (2.0 * STOP_DECEL * (remaining - s).max(0.0)).sqrt();
    let mut out = Vec::with_capacity(states.len());
    out.push(*ego);
    let (mut s, mut v) = (0.0, ego.speed().min(cap(0.0).max(0.0)));
    for k in 1..states.len() {
        let dt = states[k].time_s - states[k - 1].time_s;
        // The sampled profile's last step would brake harder than its rate: never more than the
        // comfort bound from the cap (PDM's own plan may still brake harder).
        let capped = cap(s).max(v - CAP_DECEL_LIMIT * dt);
        let v_next = states[k].speed().min(capped).max(0.0);
        s = (s + 0.5 * (v + v_next) * dt).min(arc[arc.len() - 1]);
        let a = (v_next - v) / dt;
        v = v_next;
        out.push(EgoState {
            time_s: states[k].time_s,
            rear_axle: pose_at(s),
            velocity: [v, 0.0],
            acceleration: [a, 0.0],
            angular_velocity: states[k].angular_velocity,
            steering_angle: states[k].steering_angle,
            ..Default::default()
        });
    }
    Trajectory::new(out)
}

impl Planner for InstructedPdmClosed {
    fn name(&self) -> &str {
        "pdm-closed-instructed"
    }

    fn initialize(&mut self, init: &PlannerInitialization) -> Result<(), PlannerError> {
        self.stop = None;
        self.last_position = None;
        self.inner.initialize(init)
    }

    fn compute_trajectory(&mut self, input: &PlannerInput) -> Result<Trajectory, PlannerError> {
        let _span = tracing::debug_span!("pdm_closed_instructed", commands = input.commands.len()).entered();
        let ego = *input.current_ego();
        let here = ego.rear_axle.point();
        let driven = self.last_position.map_or(0.0, |p| (here[0] - p[0]).hypot(here[1] - p[1]));
        self.last_position = Some(here);
        let active = input.active_commands();
        self.inner.set_speed_cap(active.target_speed().map(|v| v + SPEED_BAND_AIM));
        self.stop = match (active.stop, self.stop) {
            (None, _) => None,
            // The same stop: drive the remaining distance down.
            (Some(c), Some((t, remaining))) if t == c.t_cmd => Some((t, (remaining - driven).max(0.0))),
            (Some(c), _) => Some((c.t_cmd, stopping_distance(ego.speed()))),
        };
        let plan = self.inner.compute_trajectory(input)?;
        Ok(match self.stop {
            Some((_, remaining)) => cap_by_stop(&plan, &ego, remaining),
            None => plan,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::Pose;

    #[test]
    fn the_stop_cap_brakes_at_the_planned_rate_to_rest_on_the_path() {
        let dt = 0.1;
        let v0 = 10.0;
        let states: Vec<EgoState> = (0..=80)
            .map(|k| EgoState {
                time_s: k as f64 * dt,
                rear_axle: Pose::new(v0 * k as f64 * dt, 0.0, 0.0),
                velocity: [v0, 0.0],
                ..Default::default()
            })
            .collect();
        let plan = Trajectory::new(states.clone());
        let capped = cap_by_stop(&plan, &states[0], stopping_distance(v0));
        let last = capped.states.last().unwrap();
        assert!(last.speed() < 1e-9, "{}", last.speed());
        assert!((last.rear_axle.x - stopping_distance(v0)).abs() < 0.6, "{}", last.rear_axle.x);
        let min_a = capped.states.iter().map(|s| s.acceleration[0]).fold(0.0, f64::min);
        assert!(min_a > -4.05, "{min_a}");
        // At rest within v0 / STOP_DECEL + a step.
        let rest = capped.states.iter().find(|s| s.speed() < 0.3).unwrap().time_s;
        assert!(rest <= v0 / STOP_DECEL + 0.2, "{rest}");
        // Without a stop ahead nothing changes but the re-timing.
        let free = cap_by_stop(&plan, &states[0], 1e6);
        assert!((free.states[40].rear_axle.x - states[40].rear_axle.x).abs() < 1e-6);
    }
}
