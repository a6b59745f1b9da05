//! The agent tensors: the ego's past and the neighbours' pasts over the history window.

use super::ObservationConfig;
use crate::geometry::{Pose, unwrap_angles};
use crate::metrics::savgol::savgol_derivative_w3;
use crate::planner::PlannerInput;
use crate::state::{AgentKind, EgoState, TrackedObject};
use asyncdriver_protocol::SceneFrame;
use asyncdriver_protocol::dims::{self, *};
use std::collections::HashMap;

/// The frames the tensors are computed over: the last `len` steps of the history, oldest
/// first. A history shorter than that is front-padded with its oldest step, timestamps
/// extrapolated back by [`dims::STEP_S`] so that they stay increasing.
pub(super) struct HistoryWindow<'i> {
    ego: Vec<&'i EgoState>,
    objects: Vec<&'i [TrackedObject]>,
    times: Vec<f64>,
    /// Frames computed but not output (the yaw-rate lead frame).
    lead: usize,
}

impl<'i> HistoryWindow<'i> {
    pub(super) fn new(input: &PlannerInput<'i>, lead_frame: bool) -> Self {
        let lead = usize::from(lead_frame);
        let len = EGO_PAST_STEPS + lead;
        let n = input.ego_history.len();
        let m = input.object_history.len();
        let mut ego = Vec::with_capacity(len);
        let mut objects = Vec::with_capacity(len);
        let mut times = Vec::with_capacity(len);
        for t in 0..len {
            let back = len - 1 - t; // steps before the current one
            let e = &input.ego_history[n - 1 - back.min(n - 1)];
            ego.push(e);
            times.push(input.ego_history[n - 1 - back.min(n - 1)].time_s - back.saturating_sub(n - 1) as f64 * STEP_S);
            objects.push(if m == 0 { &[][..] } else { input.object_history[m - 1 - back.min(m - 1)].as_slice() });
        }
        Self { ego, objects, times, lead }
    }

    pub(super) fn len(&self) -> usize {
        self.ego.len()
    }
}

pub(super) fn fill_ego_past(window: &HistoryWindow, anchor: &Pose, frame: &mut SceneFrame) {
    for (row, e) in frame.ego_agent_past.iter_mut().zip(&window.ego[window.lead..]) {
        let local = anchor.to_local(&e.rear_axle);
        row[ego::X] = local.x as f32;
        row[ego::Y] = local.y as f32;
        row[ego::HEADING] = local.heading as f32;
        row[ego::VX] = e.velocity[0] as f32;
        row[ego::VY] = e.velocity[1] as f32;
        row[ego::AX] = e.acceleration[0] as f32;
        row[ego::AY] = e.acceleration[1] as f32;
    }
}

/// One agent at one frame, in the ego frame.
#[derive(Debug, Clone, Copy)]
pub(super) struct AgentSample {
    pose: Pose,
    /// Velocity rotated into the ego frame (m/s).
    velocity: [f64; 2],
    length: f64,
    width: f64,
}

/// Fills the neighbour tensor and the track id of each written row; returns how many rows were
/// written.
pub(super) fn fill_neighbors(
    window: &HistoryWindow,
    anchor: &Pose,
    cfg: &ObservationConfig,
    frame: &mut SceneFrame,
    track_ids: &mut [u32; MAX_NEIGHBORS],
) -> usize {
    let _span = tracing::trace_span!("observation_agents").entered();
    let frames = window.len();
    let with_statics = cfg.static_object_rows > 0;
    let observed = |o: &TrackedObject| o.kind.is_agent() || (with_statics && o.kind.is_static_object());
    let current: Vec<&TrackedObject> = window.objects[frames - 1].iter().filter(|o| observed(o)).collect();
    if current.is_empty() {
        return 0;
    }
    // Per past frame, where each track id sits.
    let index: Vec<HashMap<u32, &TrackedObject>> = window.objects[..frames - 1]
        .iter()
        .map(|objs| objs.iter().filter(|o| observed(o)).map(|o| (o.id, o)).collect())
        .collect();

    // Back-filled, ego-frame histories: [agent][frame].
    let histories: Vec<Vec<AgentSample>> = current
        .iter()
        .map(|&now| {
            let mut states = vec![now; frames];
            for t in (0..frames - 1).rev() {
                states[t] = index[t].get(&now.id).copied().unwrap_or(states[t + 1]);
            }
            states
                .iter()
                .map(|o| AgentSample {
                    pose: anchor.to_local(&o.state.center),
                    velocity: anchor.vector_to_local(o.state.velocity),
                    length: o.length,
                    width: o.width,
                })
                .collect()
        })
        .collect();

    let delta = (window.times[frames - 1] - window.times[0]) / (frames - 1) as f64;
    let dist = |i: usize| {
        let p = histories[i][frames - 1].pose;
        p.x.hypot(p.y)
    };
    let by_distance = |mut rows: Vec<usize>| {
        rows.sort_by(|&a, &b| dist(a).total_cmp(&dist(b)));
        rows
    };
    // Static objects behind the ego are never useful to plan with, so they are skipped before
    // the nearest are chosen (in training too), and their rows go to objects ahead.
    let mut statics = by_distance(
        (0..current.len())
            .filter(|&i| current[i].kind.is_static_object() && histories[i][frames - 1].pose.x >= cfg.behind_cutoff_m)
            .collect(),
    );
    statics.truncate(cfg.static_object_rows);
    let mut order = by_distance((0..current.len()).filter(|&i| current[i].kind.is_agent()).collect());
    order.truncate(MAX_NEIGHBORS - statics.len());
    let agent_rows = order.len();
    order.extend(statics);

    let mut written = 0;
    for (rank, i) in order.into_iter().enumerate() {
        let h = &histories[i];
        if rank < agent_rows && cfg.drop_agents_behind && h[frames - 1].pose.x < cfg.behind_cutoff_m {
            continue;
        }
        let headings: Vec<f64> = h.iter().map(|s| s.pose.heading).collect();
        let yaw_rate = savgol_derivative_w3(&unwrap_angles(&headings), delta);
        let one_hot = match current[i].kind {
            AgentKind::Vehicle => [1.0, 0.0, 0.0],
            AgentKind::Pedestrian => [0.0, 1.0, 0.0],
            AgentKind::Bicycle => [0.0, 0.0, 1.0],
            _ => [0.0, 0.0, 0.0],
        };
        let is_static = current[i].kind.is_static_object();
        for (t, row) in frame.neighbor_agents_past[written].iter_mut().enumerate() {
            let f = window.lead + t;
            let a = &h[f];
            use dims::neighbor as n;
            row[n::X] = a.pose.x as f32;
            row[n::Y] = a.pose.y as f32;
            row[n::HEADING] = a.pose.heading as f32;
            // A static object does not move, whatever jitter a recorded track has.
            if !is_static {
                row[n::VX] = a.velocity[0] as f32;
                row[n::VY] = a.velocity[1] as f32;
                row[n::YAW_RATE] = yaw_rate[f] as f32;
            }
            row[n::LENGTH] = a.length as f32;
            row[n::WIDTH] = a.width as f32;
            row[n::TYPE_ONE_HOT].copy_from_slice(&one_hot);
        }
        track_ids[written] = current[i].id;
        written += 1;
    }
    written
}
