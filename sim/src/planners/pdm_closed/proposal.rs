//! Proposals (`proposal/*`): lateral paths (centerline and its parallel offsets) × longitudinal
//! IDM policies (one per speed-limit fraction), unrolled along their path at 0.1 s with the
//! leader searched in the path's driving corridor.

use super::config::{IdmConfig, ProposalConfig, SamplingConfig};
use super::observation::{Footprint, MapRings, Observation};
use super::path::PdmPath;
use super::shapes::{Corridor, Rect};
use crate::geometry::{Pose, wrap_angle};
use crate::state::{EgoState, VehicleParameters};

/// Longitudinal state of one IDM proposal.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct IdmState {
    /// Arc length along the proposal's path (m).
    pub progress: f64,
    /// Speed along the path (m/s).
    pub velocity: f64,
}

/// What the IDM follows: the leader's progress along the path, its speed along the ego heading
/// and the length from its reference point to its rear (all m, m/s).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Leader {
    /// Arc length along the path where the gap ends (m): the follower's progress plus the footprint
    /// distance to the object, or the path length on free road.
    pub progress: f64,
    /// Leader speed along the ego heading (m/s); 0 for static objects, red lights and free road.
    pub velocity: f64,
    /// Taken off `progress` to get the gap (m): half the ego length on free road, else 0.
    pub length_rear: f64,
}

/// One IDM policy per speed-limit fraction (`BatchIDMPolicy`).
#[derive(Debug, Clone, PartialEq)]
pub struct BatchIdm {
    cfg: IdmConfig,
    /// Current target speed per policy (m/s).
    target_velocities: Vec<f64>,
}

impl BatchIdm {
    /// Policies at `speed_limit_fractions × fallback_target_velocity` until [`BatchIdm::update`].
    pub fn new(cfg: IdmConfig) -> Self {
        let target_velocities = cfg.speed_limit_fractions.iter().map(|f| f * cfg.fallback_target_velocity).collect();
        Self { cfg, target_velocities }
    }

    /// Number of longitudinal policies (one per speed-limit fraction).
    pub fn num_policies(&self) -> usize {
        self.target_velocities.len()
    }

    /// Sets the target speeds from the current lane's speed limit (fallback when it has none).
    pub fn update(&mut self, speed_limit: Option<f64>) {
        let base = speed_limit.unwrap_or(self.cfg.fallback_target_velocity);
        for (t, f) in self.target_velocities.iter_mut().zip(&self.cfg.speed_limit_fractions) {
            *t = (f * base).max(self.cfg.min_target_velocity);
        }
    }

    /// Current target speed of `policy` (m/s).
    pub fn target_velocity(&self, policy: usize) -> f64 {
        self.target_velocities[policy]
    }

    /// Highest current target speed (m/s, 0 without policies); sets the corridor length.
    pub fn max_target_velocity(&self) -> f64 {
        self.target_velocities.iter().copied().fold(0.0, f64::max)
    }

    /// One forward-Euler IDM step of `dt` seconds; the acceleration is clipped to
    /// `[-decel_max, accel_max]`. (PDM does not clip the speed at zero either.)
    pub fn step(&self, policy: usize, state: IdmState, leader: Leader, dt: f64) -> IdmState {
        let c = &self.cfg;
        let v = state.velocity;
        let v0 = self.target_velocities[policy];
        let s_star = c.min_gap_to_lead_agent
            + v * c.headway_time
            + v * (v - leader.velocity) / (2.0 * (c.accel_max * c.decel_max).sqrt());
        let s_alpha = (leader.progress - state.progress - leader.length_rear).max(c.min_gap_to_lead_agent);
        let accel = c.accel_max * (1.0 - (v / v0).powf(c.acceleration_exponent) - (s_star / s_alpha).powi(2));
        let accel = accel.clamp(-c.decel_max, c.accel_max);
        IdmState { progress: state.progress + dt * v, velocity: v + dt * accel }
    }
}

/// A proposal: which path and which longitudinal policy.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Proposal {
    /// Index of the path: 0 is the centerline, then one per lateral offset.
    pub lateral: usize,
    /// Index of the IDM policy (speed-limit fraction).
    pub longitudinal: usize,
}

/// Builds and unrolls all proposals (`PDMGenerator`), keeping `[proposal][step]` buffers of
/// poses (rear axle, on the path), IDM states and leaders between calls.
#[derive(Debug, Clone)]
pub struct ProposalGenerator {
    cfg: ProposalConfig,
    sampling: SamplingConfig,
    idm: BatchIdm,
    /// `paths[0]` is the centerline, then one path per lateral offset.
    paths: Vec<PdmPath>,
    proposals: Vec<Proposal>,
    poses: Vec<Vec<Pose>>,
    idm_states: Vec<Vec<IdmState>>,
    leaders: Vec<Vec<Leader>>,
    corridors: Vec<Option<Corridor>>,
    /// Per lateral path, whether each map lane's polygon meets its corridor (`None`: not yet
    /// tested). Lane footprints (red lights) do not move, so the test holds for every step of
    /// the corridor's life; a recorded map's lane polygons have hundreds of edges.
    corridor_lanes: Vec<Vec<Option<bool>>>,
    /// Scratch: (object index, progress along the path) of corridor objects.
    corridor_objects: Vec<(usize, f64)>,
    /// Steps unrolled so far in the current iteration.
    unrolled: usize,
}

impl ProposalGenerator {
    /// A generator with no paths yet; [`ProposalGenerator::set_paths`] sizes it.
    pub fn new(cfg: ProposalConfig, sampling: SamplingConfig) -> Self {
        let idm = BatchIdm::new(cfg.idm.clone());
        Self {
            cfg,
            sampling,
            idm,
            paths: Vec::new(),
            proposals: Vec::new(),
            poses: Vec::new(),
            idm_states: Vec::new(),
            leaders: Vec::new(),
            corridors: Vec::new(),
            corridor_lanes: Vec::new(),
            corridor_objects: Vec::new(),
            unrolled: 0,
        }
    }

    /// Sets the lateral paths from the centerline (iteration 0) and sizes the buffers.
    pub fn set_paths(&mut self, centerline: PdmPath) {
        let mut paths = vec![centerline];
        for &offset in &self.cfg.lateral_offsets {
            paths.push(paths[0].offset(offset));
        }
        self.paths = paths;
        self.proposals.clear();
        for lateral in 0..self.paths.len() {
            for longitudinal in 0..self.idm.num_policies() {
                self.proposals.push(Proposal { lateral, longitudinal });
            }
        }
        let n = self.proposals.len();
        let steps = self.sampling.trajectory_num_poses + 1;
        self.poses = vec![vec![Pose::default(); steps]; n];
        self.idm_states = vec![vec![IdmState::default(); steps]; n];
        self.leaders = vec![vec![Leader::default(); steps]; n];
        self.corridors = vec![None; self.paths.len()];
        self.corridor_lanes = vec![Vec::new(); self.paths.len()];
    }

    /// Whether the lateral paths are set.
    pub fn has_paths(&self) -> bool {
        !self.paths.is_empty()
    }

    /// Drops the paths, so that the next call rebuilds them (after a reroute).
    pub fn clear_paths(&mut self) {
        self.paths.clear();
    }

    /// The centerline (`None` before the paths are set or after [`ProposalGenerator::clear_paths`]).
    pub fn centerline(&self) -> Option<&PdmPath> {
        self.paths.first()
    }

    /// Every proposal, lateral-major: all policies on path 0, then on path 1, ….
    pub fn proposals(&self) -> &[Proposal] {
        &self.proposals
    }

    /// The longitudinal policies, to update their target speeds.
    pub fn idm_mut(&mut self) -> &mut BatchIdm {
        &mut self.idm
    }

    /// The longitudinal policies.
    pub fn idm(&self) -> &BatchIdm {
        &self.idm
    }

    /// Poses of proposal `p` at steps `0..=unrolled` (rear axle).
    pub fn poses(&self, p: usize) -> &[Pose] {
        &self.poses[p][..=self.unrolled]
    }

    /// IDM states of proposal `p` at steps `0..=unrolled`.
    pub fn idm_states(&self, p: usize) -> &[IdmState] {
        &self.idm_states[p][..=self.unrolled]
    }

    /// Unrolls every proposal over the proposal horizon (`generate_proposals`).
    pub fn generate(&mut self, ego: &EgoState, obs: &Observation, rings: &MapRings, vehicle: &VehicleParameters) {
        let _span = tracing::trace_span!("pdm.generate").entered();
        self.corridors.iter_mut().for_each(|c| *c = None);
        self.unrolled = self.sampling.proposal_num_poses;
        for lateral in 0..self.paths.len() {
            let path = &self.paths[lateral];
            let progress = path.project(ego.rear_axle.point());
            let start = path.interpolate(progress);
            let first = IdmState { progress, velocity: ego.velocity[0] };
            for p in 0..self.proposals.len() {
                if self.proposals[p].lateral == lateral {
                    self.idm_states[p][0] = first;
                    self.poses[p][0] = start;
                }
            }
            for step in 1..=self.sampling.proposal_num_poses {
                self.unroll_step(lateral, None, step, obs, rings, vehicle);
            }
        }
    }

    /// Continues proposal `best` to the trajectory horizon (`generate_trajectory`).
    pub fn extend(&mut self, best: usize, obs: &Observation, rings: &MapRings, vehicle: &VehicleParameters) {
        let _span = tracing::trace_span!("pdm.extend").entered();
        let lateral = self.proposals[best].lateral;
        for step in self.sampling.proposal_num_poses + 1..=self.sampling.trajectory_num_poses {
            self.unroll_step(lateral, Some(best), step, obs, rings, vehicle);
        }
        self.unrolled = self.sampling.trajectory_num_poses;
    }

    /// Advances the proposals of one path (or only `only`) from `step - 1` to `step`.
    fn unroll_step(
        &mut self,
        lateral: usize,
        only: Option<usize>,
        step: usize,
        obs: &Observation,
        rings: &MapRings,
        vehicle: &VehicleParameters,
    ) {
        let in_batch = |p: usize, proposals: &[Proposal]| match only {
            Some(b) => p == b,
            None => proposals[p].lateral == lateral,
        };
        let dt = self.sampling.interval_s;
        let update_rate = self.cfg.leading_agent_update_rate.max(1);
        if !step.is_multiple_of(update_rate) {
            for p in 0..self.proposals.len() {
                if in_batch(p, &self.proposals) {
                    self.leaders[p][step] = self.leaders[p][step - 1];
                }
            }
        } else {
            self.collect_corridor_objects(lateral, only, step, obs, rings, vehicle);
            for p in 0..self.proposals.len() {
                if in_batch(p, &self.proposals) {
                    self.leaders[p][step] = self.find_leader(p, step, obs, rings, vehicle);
                }
            }
        }
        for p in 0..self.proposals.len() {
            if in_batch(p, &self.proposals) {
                let next = self.idm.step(
                    self.proposals[p].longitudinal,
                    self.idm_states[p][step - 1],
                    self.leaders[p][step],
                    dt,
                );
                self.idm_states[p][step] = next;
                self.poses[p][step] = self.paths[lateral].interpolate(next.progress);
            }
        }
    }

    /// Fills `corridor_objects` with the not-yet-collided objects inside the path's corridor at
    /// `step`, with their progress along the path.
    fn collect_corridor_objects(
        &mut self,
        lateral: usize,
        only: Option<usize>,
        step: usize,
        obs: &Observation,
        rings: &MapRings,
        vehicle: &VehicleParameters,
    ) {
        if self.corridors[lateral].is_none() {
            let first = only.unwrap_or_else(|| self.proposals.iter().position(|p| p.lateral == lateral).unwrap_or(0));
            let start = self.idm_states[first][0].progress;
            let horizon = self.sampling.trajectory_num_poses as f64 * self.sampling.interval_s;
            let end = start + self.idm.max_target_velocity().abs() * horizon;
            let line = self.paths[lateral].substring(start, end);
            self.corridors[lateral] = Some(Corridor::new(&line, vehicle.width / 2.0));
            self.corridor_lanes[lateral].clear();
            self.corridor_lanes[lateral].resize(rings.lanes.len(), None);
        }
        let Some(corridor) = &self.corridors[lateral] else { return };
        self.corridor_objects.clear();
        for (i, o) in obs.objects().iter().enumerate() {
            if obs.is_collided(o.id) {
                continue;
            }
            let inside = match &o.footprint {
                Footprint::Rect(_) => obs.rect_at(o, step).is_some_and(|r| corridor.intersects_rect(&r)),
                Footprint::Lane { lane, .. } => match self.corridor_lanes[lateral].get_mut(*lane) {
                    Some(known) => *known.get_or_insert_with(|| corridor.intersects_ring(&rings.lanes[*lane])),
                    None => corridor.intersects_ring(&rings.lanes[*lane]),
                },
            };
            if inside {
                let progress = self.paths[lateral].project(obs.centroid_at(o, step));
                self.corridor_objects.push((i, progress));
            }
        }
    }

    /// The nearest corridor object ahead of proposal `p` at `step`, or a free-road leader at the
    /// end of the path.
    fn find_leader(
        &self,
        p: usize,
        step: usize,
        obs: &Observation,
        rings: &MapRings,
        vehicle: &VehicleParameters,
    ) -> Leader {
        let ego_progress = self.idm_states[p][step - 1].progress;
        let ego_pose = self.poses[p][step - 1];
        let mut nearest: Option<(f64, usize)> = None;
        let mut ego_rect: Option<Rect> = None;
        for &(i, progress) in &self.corridor_objects {
            if progress <= ego_progress {
                continue;
            }
            let rect = *ego_rect.get_or_insert_with(|| Rect::from_box(&vehicle.footprint(&ego_pose)));
            let o = &obs.objects()[i];
            let d = match &o.footprint {
                Footprint::Rect(_) => obs.rect_at(o, step).map_or(f64::INFINITY, |r| rect.distance(&r)),
                Footprint::Lane { lane, .. } => rings.lanes[*lane].rect_distance(&rect),
            };
            if nearest.is_none_or(|(best, _)| d < best) {
                nearest = Some((d, i));
            }
        }
        match nearest {
            Some((d, i)) => {
                let o = &obs.objects()[i];
                let velocity =
                    if o.is_agent() { o.speed * wrap_angle(o.heading - ego_pose.heading).cos() } else { 0.0 };
                Leader { progress: ego_progress + d, velocity, length_rear: 0.0 }
            }
            None => {
                let length = self.paths[self.proposals[p].lateral].length();
                Leader { progress: length, velocity: 0.0, length_rear: vehicle.length / 2.0 }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn idm_reaches_target_and_stops_behind_leader() {
        let mut idm = BatchIdm::new(IdmConfig::default());
        idm.update(Some(10.0));
        assert_eq!(idm.num_policies(), 5);
        assert!((idm.max_target_velocity() - 10.0).abs() < 1e-12);
        // Free road: speed converges to the target of policy 2 (6 m/s).
        let free = Leader { progress: 1e6, velocity: 0.0, length_rear: 0.0 };
        let mut s = IdmState::default();
        for _ in 0..400 {
            s = idm.step(2, s, free, 0.1);
        }
        assert!((s.velocity - 6.0).abs() < 0.05, "{}", s.velocity);
        // A stopped leader 40 m ahead: the IDM stops short of it and never passes it.
        let lead = Leader { progress: 40.0, velocity: 0.0, length_rear: 0.0 };
        let mut s = IdmState { progress: 0.0, velocity: 8.0 };
        for _ in 0..400 {
            s = idm.step(4, s, lead, 0.1);
            assert!(s.progress < 40.0);
        }
        assert!(s.velocity.abs() < 0.3, "{}", s.velocity);
        assert!(s.progress > 30.0);
    }

    #[test]
    fn fallback_speed_without_a_limit() {
        let mut idm = BatchIdm::new(IdmConfig::default());
        idm.update(None);
        assert!((idm.target_velocity(4) - 15.0).abs() < 1e-12);
        assert!((idm.target_velocity(0) - 3.0).abs() < 1e-12);
    }
}
