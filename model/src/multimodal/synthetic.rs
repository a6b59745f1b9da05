//! A deterministic, valid [`SceneFrame`] for tests and benchmarks of the feature pipeline
//! (the simulator builds real ones; this crate cannot depend on it).

use asyncdriver_protocol::SceneFrame;
use asyncdriver_protocol::dims::*;

/// 64-bit LCG, so that scenes are reproducible from a seed (also used by the GameFormer tests).
pub(crate) struct Lcg(pub(crate) u64);

impl Lcg {
    /// Uniform in [0, 1).
    pub(crate) fn unit(&mut self) -> f32 {
        self.0 = self.0.wrapping_mul(6_364_136_223_846_793_005).wrapping_add(1_442_695_040_888_963_407);
        ((self.0 >> 40) as f32) / ((1u64 << 24) as f32)
    }
    /// Uniform in [lo, hi).
    pub(crate) fn range(&mut self, lo: f32, hi: f32) -> f32 {
        lo + (hi - lo) * self.unit()
    }
}

/// The ego driving straight, `neighbors` vehicles (≤ 20), `lanes` parallel lanes (≤ 40),
/// `crosswalks` crosswalks (≤ 5) and one route lane; passes `SceneFrame::validate`. The valid
/// scene tokens are `1 + neighbors + 5·lanes + 3·crosswalks` (236 at the maxima).
pub fn synthetic_frame(seed: u64, neighbors: usize, lanes: usize, crosswalks: usize) -> Box<SceneFrame> {
    let mut rng = Lcg(seed ^ 0x5eed);
    let neighbors = neighbors.min(MAX_NEIGHBORS);
    let lanes = lanes.min(MAX_LANES);
    let crosswalks = crosswalks.min(MAX_CROSSWALKS);
    let mut f = SceneFrame::boxed_zeroed();
    let speed = rng.range(3.0, 12.0);
    let dt = STEP_S as f32;
    for (i, row) in f.ego_agent_past.iter_mut().enumerate() {
        let t = (i as f32 - (EGO_PAST_STEPS - 1) as f32) * dt;
        row[ego::X] = speed * t;
        row[ego::VX] = speed;
    }
    f.ego_speed = speed;
    f.ego_velocity = [speed, 0.0];
    f.speed_limit = 13.9;
    f.neighbor_count = neighbors as u32;
    for a in 0..neighbors {
        let (x0, y0) = (rng.range(5.0, 60.0), rng.range(-8.0, 8.0));
        let v = rng.range(0.0, 10.0);
        for (i, row) in f.neighbor_agents_past[a].iter_mut().enumerate() {
            let t = (i as f32 - (NEIGHBOR_PAST_STEPS - 1) as f32) * dt;
            row[neighbor::X] = x0 + v * t;
            row[neighbor::Y] = y0;
            row[neighbor::VX] = v;
            row[neighbor::LENGTH] = 4.5;
            row[neighbor::WIDTH] = 1.9;
            row[neighbor::IS_VEHICLE] = 1.0;
        }
    }
    f.lane_count = lanes as u32;
    for l in 0..lanes {
        let y = (l as f32 - lanes as f32 / 2.0) * 3.5;
        for (p, pt) in f.map_lanes[l].iter_mut().enumerate() {
            pt[lane::X] = -20.0 + 2.0 * p as f32 + 0.01;
            pt[lane::Y] = y;
            pt[lane::LIGHT_UNKNOWN] = 1.0;
        }
    }
    f.crosswalk_count = crosswalks as u32;
    for c in 0..crosswalks {
        for (p, pt) in f.map_crosswalks[c].iter_mut().enumerate() {
            let a = p as f32 / CROSSWALK_POINTS as f32 * std::f32::consts::TAU;
            pt[polyline::X] = 30.0 + 15.0 * c as f32 + 2.0 * a.cos();
            pt[polyline::Y] = 6.0 * a.sin();
        }
    }
    f.route_lane_count = 1;
    for (p, pt) in f.route_lanes[0].iter_mut().enumerate() {
        pt[polyline::X] = 0.5 + 2.0 * p as f32;
    }
    f
}

#[cfg(test)]
mod tests {
    #[test]
    fn synthetic_frames_validate() {
        for seed in 0..3 {
            super::synthetic_frame(seed, 7, 12, 2).validate().unwrap();
            super::synthetic_frame(seed, 20, 40, 5).validate().unwrap();
        }
    }
}
