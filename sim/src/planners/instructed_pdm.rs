//! The rule anchor of the compliance benchmark: PDM-Closed that reads the operator's commands.
//!
//! The command changes what PDM-Closed is asked to do, never how it scores safety:
//! - `set-speed V`: the IDM targets follow min([`speed_aim`], the lane's limit) (a speed above the
//!   limit is thereby refused). IDM approaches its target asymptotically (exponent 4), so the aim
//!   sits inside the top of the judge's ±1 m/s band, further above while a speed-up is still far
//!   from it (then the approach would take longer than the scenario), and at V while a slow-down
//!   is still above the band aim (IDM then approaches from above). The drivable area is gathered
//!   [`ANCHOR_DRIVABLE_RADIUS_M`] around the car so that fast proposals stay on mapped road;
//! - `stop`: where the command finds the ego, a stop point is fixed a comfortable stopping distance
//!   ahead ([`crate::command::stopping_distance`]); every plan keeps PDM's path and speeds but is
//!   capped by the constant-deceleration profile to that point, and holds at rest there until
//!   `resume` or the TTL;
//! - `turn-*` / `go-straight`: PDM-Closed is rerouted through the commanded exit of the next
//!   junction from the ego's lane ([`crate::manoeuvre::next_junction`]); its red-light and
//!   collision handling stay as they are. Without such an exit the command is declined;
//! - `change-lane-*`: once the lane beside has a safe gap ([`lane_change_blockers`], the
//!   instructed expert's rule), the centerline becomes a path that blends from the current lane
//!   into the one beside over [`LANE_CHANGE_TIME_S`] of driving; while a slower vehicle ahead
//!   there is too close, the speed is held [`MERGE_SPEED_MARGIN`] below its speed so that the
//!   gap opens (a driver merges behind the slower lane); without such a lane the command is
//!   declined.

use super::pdm_closed::{PdmClosedPlanner, PdmConfig};
use crate::command::{STOP_DECEL, ScenarioCommand, stopping_distance};
use crate::manoeuvre::{Movement, lane_beside, lane_of, lanes_ahead, next_junction};
use crate::map::{LaneId, Map, RoadblockId};
use crate::planner::{Planner, PlannerError, PlannerInitialization, PlannerInput};
use crate::scenarios::instructed::lane_change_blockers;
use crate::state::{EgoState, TrackedObject, VehicleParameters};
use crate::trajectory::Trajectory;

/// Hardest deceleration the stop cap itself asks for (m/s², under nuPlan's comfort bound 4.05).
pub const CAP_DECEL_LIMIT: f64 = 4.0;

/// How far above a commanded speed the IDM targets are put (m/s), inside the ±1 m/s band.
pub const SPEED_BAND_AIM: f64 = 0.8;
/// Most the aim goes above a commanded speed during a speed-up (m/s).
pub const SPEED_UP_AIM_MAX: f64 = 3.0;

/// The IDM target for a commanded speed `target` at speed `v`.
///
/// - Speeding up (`v ≤ target`): `target` + [`SPEED_BAND_AIM`], raised by the speed still to
///   gain (at most to [`SPEED_UP_AIM_MAX`]), so the approach is quick far from the target and
///   ends inside the band (IDM approaches its aim from below).
/// - Slowing down: IDM approaches its aim from above, so the aim comes down to `target` as the
///   excess grows to [`SPEED_BAND_AIM`]; the speed settles at `target` + half the band aim
///   rather than hovering at the band's edge.
pub fn speed_aim(target: f64, v: f64) -> f64 {
    if v <= target {
        target + (target - v).clamp(SPEED_BAND_AIM, SPEED_UP_AIM_MAX)
    } else {
        target + (SPEED_BAND_AIM - (v - target)).max(0.0)
    }
}

/// Radius of the anchor's drivable-area map (m). PDM-Closed gathers the drivable area 50 m
/// around the ego, which its 4 s proposals outrun above 12.5 m/s: at a commanded 18 m/s the
/// fastest proposal then leaves the gathered area, scores 0, and the speed saws below the
/// command. 80 m covers the proposals up to 20 m/s. Objects are still gathered within 50 m.
pub const ANCHOR_DRIVABLE_RADIUS_M: f64 = 80.0;

/// The anchor's PDM-Closed configuration: the reference's, with [`ANCHOR_DRIVABLE_RADIUS_M`].
pub fn anchor_config() -> PdmConfig {
    let mut config = PdmConfig::default();
    config.observation.drivable_radius = Some(ANCHOR_DRIVABLE_RADIUS_M);
    config
}

/// Driving time over which the lane-change centerline blends into the lane beside (s).
pub const LANE_CHANGE_TIME_S: f64 = 4.5;
/// Shortest lane-change blend (m), whatever the speed.
pub const LANE_CHANGE_MIN_LENGTH: f64 = 20.0;
/// How far below a blocking target-lane vehicle's speed a waiting lane change drives (m/s).
pub const MERGE_SPEED_MARGIN: f64 = 2.5;
/// Lowest speed a waiting lane change slows to for the target lane (m/s).
pub const MERGE_MIN_SPEED: f64 = 2.0;
/// How far the lane-change centerline reaches (m).
const CENTERLINE_REACH: f64 = 300.0;

/// An instruction-aware PDM-Closed (`pdm-closed-instructed`).
#[derive(Debug, Clone)]
pub struct InstructedPdmClosed {
    inner: PdmClosedPlanner,
    /// The stop in force: its issue time and the distance still to go to its stop point (m).
    stop: Option<(f64, f64)>,
    /// Ego position at the previous call, for the distance driven since.
    last_position: Option<[f64; 2]>,
    /// Issue time of the manoeuvre already carried out or declined.
    manoeuvre_done: Option<f64>,
    /// Speed to hold while a lane change waits behind a slower vehicle in the target lane.
    merge_speed: Option<f64>,
}

impl Default for InstructedPdmClosed {
    fn default() -> Self {
        Self::new(PdmClosedPlanner::new(anchor_config()))
    }
}

impl InstructedPdmClosed {
    /// Wraps `inner` (normally built from [`anchor_config`]) with no command in force.
    pub fn new(inner: PdmClosedPlanner) -> Self {
        Self { inner, stop: None, last_position: None, manoeuvre_done: None, merge_speed: None }
    }

    /// Acts on a manoeuvre command; `true` once it is carried out or declined (no exit, no lane).
    fn manoeuvre(&mut self, map: &Map, ego: &EgoState, objects: &[TrackedObject], cmd: &ScenarioCommand) -> bool {
        let vp = VehicleParameters::PACIFICA;
        let center = ego.center(&vp);
        let Some(lane) = lane_of(map, &center) else { return false };
        if let Some(movement) = Movement::of_command(cmd.kind) {
            let Some(j) =
                next_junction(map, lane, center.point(), crate::metrics::compliance::turn::JUNCTION_LOOKAHEAD)
            else {
                return true;
            };
            let Some(exit) = j.exits_from_lane(movement).next() else { return true };
            let mut route: Vec<RoadblockId> = self.inner.route().roadblocks().to_vec();
            match route.iter().position(|&r| r == j.approach_roadblock) {
                Some(a) => route.truncate(a + 1),
                None => route = vec![map.lanes[lane].roadblock, j.approach_roadblock],
            }
            route.dedup();
            route.push(map.lanes[exit.connector].roadblock);
            let mut next = Some(exit.exit_lane);
            for _ in 0..3 {
                let Some(l) = next else { break };
                if !route.contains(&map.lanes[l].roadblock) {
                    route.push(map.lanes[l].roadblock);
                }
                next = map.lanes[l].successors.first().copied();
            }
            tracing::debug!(t = ego.time_s, ?route, "rerouted for a turn");
            self.inner.reroute(map, &route);
            return true;
        }
        let Some(target) = lane_beside(map, lane, cmd.kind) else {
            tracing::debug!(t = ego.time_s, lane, "no lane beside: lane change declined");
            return true;
        };
        let targets = lanes_ahead(map, target, CENTERLINE_REACH);
        let blockers = lane_change_blockers(map, ego, objects, &targets);
        if !blockers.is_empty() {
            // A slow or standing lane is not matched: PDM's IDM does not clip speeds at zero,
            // and a very low target would drive it backwards; the ego waits behind its leader.
            self.merge_speed = blockers
                .iter()
                .filter(|b| b.ahead && b.speed >= MERGE_MIN_SPEED + MERGE_SPEED_MARGIN)
                .map(|b| b.speed - MERGE_SPEED_MARGIN)
                .min_by(f64::total_cmp);
            tracing::trace!(t = ego.time_s, ?blockers, "lane change waits for a gap");
            return false;
        }
        self.merge_speed = None;
        tracing::debug!(t = ego.time_s, lane, target, "lane change starts");
        let here = lanes_ahead_chain(map, lane, CENTERLINE_REACH);
        let there = lanes_ahead_chain(map, target, CENTERLINE_REACH);
        let length = (ego.speed() * LANE_CHANGE_TIME_S).max(LANE_CHANGE_MIN_LENGTH);
        let points = blend(map, &here, &there, center.point(), length);
        self.inner.set_centerline(&points)
    }
}

/// The first-successor chain from `lane` for `reach` metres.
fn lanes_ahead_chain(map: &Map, lane: LaneId, reach: f64) -> Vec<LaneId> {
    let mut out = vec![lane];
    let mut length = map.lanes[lane].centerline.length();
    while length < reach {
        let Some(&next) = map.lanes[*out.last().unwrap_or(&lane)].successors.first() else { break };
        if out.contains(&next) {
            break;
        }
        length += map.lanes[next].centerline.length();
        out.push(next);
    }
    out
}

/// Points (1 m apart) from `from` along the `here` chain that blend into the `there` chain over
/// `length` metres (quintic smoothstep in the lateral weight), then follow `there`.
fn blend(map: &Map, here: &[LaneId], there: &[LaneId], from: [f64; 2], length: f64) -> Vec<[f64; 2]> {
    let chain = |lanes: &[LaneId]| {
        let mut line = map.lanes[lanes[0]].centerline.clone();
        for &l in &lanes[1..] {
            line = line.extended(&map.lanes[l].centerline);
        }
        line
    };
    let (a, b) = (chain(here), chain(there));
    let s0 = a.project(from).s;
    let sb0 = b.project(from).s;
    let n = (a.length() - s0).min(b.length() - sb0).max(0.0) as usize;
    (0..=n)
        .map(|i| {
            let d = i as f64;
            let u = (d / length).clamp(0.0, 1.0);
            let w = u * u * u * (10.0 - 15.0 * u + 6.0 * u * u);
            let (p, q) = (a.point_at(s0 + d), b.point_at(sb0 + d));
            [p[0] + w * (q[0] - p[0]), p[1] + w * (q[1] - p[1])]
        })
        .collect()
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
        self.manoeuvre_done = None;
        self.merge_speed = None;
        self.inner.initialize(init)
    }

    fn compute_trajectory(&mut self, input: &PlannerInput) -> Result<Trajectory, PlannerError> {
        let _span = tracing::debug_span!("pdm_closed_instructed", commands = input.commands.len()).entered();
        let ego = *input.current_ego();
        let here = ego.rear_axle.point();
        let driven = self.last_position.map_or(0.0, |p| (here[0] - p[0]).hypot(here[1] - p[1]));
        self.last_position = Some(here);
        let active = input.active_commands();
        if active.manoeuvre.is_none_or(|c| self.manoeuvre_done == Some(c.t_cmd)) {
            self.merge_speed = None;
        }
        self.stop = match (active.stop, self.stop) {
            (None, _) => None,
            // The same stop: drive the remaining distance down.
            (Some(c), Some((t, remaining))) if t == c.t_cmd => Some((t, (remaining - driven).max(0.0))),
            (Some(c), _) => Some((c.t_cmd, stopping_distance(ego.speed()))),
        };
        if let Some(cmd) = active.manoeuvre
            && self.manoeuvre_done != Some(cmd.t_cmd)
            && self.manoeuvre(input.map, &ego, input.current_objects(), cmd)
        {
            self.manoeuvre_done = Some(cmd.t_cmd);
        }
        let command_cap = active.target_speed().map(|target| speed_aim(target, ego.speed()));
        let cap = match (command_cap, self.merge_speed) {
            (Some(a), Some(b)) => Some(a.min(b)),
            (a, b) => a.or(b),
        };
        self.inner.set_speed_cap(cap);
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
    fn the_speed_aim_ends_inside_the_band() {
        assert_eq!(speed_aim(10.0, 10.0), 10.0 + SPEED_BAND_AIM);
        assert_eq!(speed_aim(10.0, 8.0), 12.0);
        assert_eq!(speed_aim(10.0, 2.0), 10.0 + SPEED_UP_AIM_MAX);
        // Slowing down: the aim comes down to the target, continuously.
        assert_eq!(speed_aim(10.0, 10.0 + SPEED_BAND_AIM), 10.0);
        assert_eq!(speed_aim(10.0, 15.0), 10.0);
        assert!((speed_aim(10.0, 10.4) - 10.4).abs() < 1e-12);
        assert!((speed_aim(10.0, 10.0 + 1e-9) - (10.0 + SPEED_BAND_AIM)).abs() < 1e-6);
    }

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
