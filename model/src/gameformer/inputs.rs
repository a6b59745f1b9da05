//! The network's input tensors, built from protocol [`SceneFrame`]s.

use asyncdriver_protocol::SceneFrame;
use asyncdriver_protocol::dims::*;
use candle_core::{Device, Result, Tensor};

/// GameFormer's vectorised scene for a batch (fact sheet §1.1), ego frame, raw SI units.
#[derive(Debug, Clone)]
pub struct SceneInputs {
    /// `(B, 21, 7)`: ego history, channels [`asyncdriver_protocol::dims::ego`].
    pub ego_past: Tensor,
    /// `(B, 20, 21, 11)`: neighbour histories, channels [`asyncdriver_protocol::dims::neighbor`].
    pub neighbors_past: Tensor,
    /// `(B, 40, 50, 7)`: lane baselines, channels [`asyncdriver_protocol::dims::lane`].
    pub lanes: Tensor,
    /// `(B, 5, 30, 3)`: crosswalk outlines, channels [`asyncdriver_protocol::dims::polyline`].
    pub crosswalks: Tensor,
    /// `(B, 10, 50, 3)`: route lanes, channels [`asyncdriver_protocol::dims::polyline`].
    pub route_lanes: Tensor,
}

impl SceneInputs {
    /// Batch of one.
    pub fn from_frame(frame: &SceneFrame, device: &Device) -> Result<Self> {
        Self::from_frames(std::slice::from_ref(frame), device)
    }

    /// Stacks frames into one batch, in order. The frames are taken as they are: callers that
    /// read them from another process validate them first (`SceneFrame::validate`).
    pub fn from_frames<F: std::borrow::Borrow<SceneFrame>>(frames: &[F], device: &Device) -> Result<Self> {
        let b = frames.len();
        if b == 0 {
            candle_core::bail!("SceneInputs::from_frames: empty batch");
        }
        let mut ego = Vec::with_capacity(b * EGO_PAST_STEPS * EGO_CHANNELS);
        let mut neighbors = Vec::with_capacity(b * MAX_NEIGHBORS * NEIGHBOR_PAST_STEPS * NEIGHBOR_CHANNELS);
        let mut lanes = Vec::with_capacity(b * MAX_LANES * LANE_POINTS * LANE_CHANNELS);
        let mut crosswalks = Vec::with_capacity(b * MAX_CROSSWALKS * CROSSWALK_POINTS * CROSSWALK_CHANNELS);
        let mut route = Vec::with_capacity(b * MAX_ROUTE_LANES * ROUTE_LANE_POINTS * ROUTE_LANE_CHANNELS);
        for f in frames {
            let f = f.borrow();
            ego.extend_from_slice(f.ego_agent_past.as_flattened());
            neighbors.extend_from_slice(f.neighbor_agents_past.as_flattened().as_flattened());
            lanes.extend_from_slice(f.map_lanes.as_flattened().as_flattened());
            crosswalks.extend_from_slice(f.map_crosswalks.as_flattened().as_flattened());
            route.extend_from_slice(f.route_lanes.as_flattened().as_flattened());
        }
        Ok(Self {
            ego_past: Tensor::from_vec(ego, (b, EGO_PAST_STEPS, EGO_CHANNELS), device)?,
            neighbors_past: Tensor::from_vec(
                neighbors,
                (b, MAX_NEIGHBORS, NEIGHBOR_PAST_STEPS, NEIGHBOR_CHANNELS),
                device,
            )?,
            lanes: Tensor::from_vec(lanes, (b, MAX_LANES, LANE_POINTS, LANE_CHANNELS), device)?,
            crosswalks: Tensor::from_vec(
                crosswalks,
                (b, MAX_CROSSWALKS, CROSSWALK_POINTS, CROSSWALK_CHANNELS),
                device,
            )?,
            route_lanes: Tensor::from_vec(route, (b, MAX_ROUTE_LANES, ROUTE_LANE_POINTS, ROUTE_LANE_CHANNELS), device)?,
        })
    }

    /// Batch size.
    pub fn batch(&self) -> Result<usize> {
        self.ego_past.dim(0)
    }

    /// Checks every shape against [`asyncdriver_protocol::dims`] and a common batch size.
    pub fn check_shapes(&self) -> Result<usize> {
        let b = self.batch()?;
        let expect: [(&str, &Tensor, &[usize]); 5] = [
            ("ego_past", &self.ego_past, &[b, EGO_PAST_STEPS, EGO_CHANNELS]),
            ("neighbors_past", &self.neighbors_past, &[b, MAX_NEIGHBORS, NEIGHBOR_PAST_STEPS, NEIGHBOR_CHANNELS]),
            ("lanes", &self.lanes, &[b, MAX_LANES, LANE_POINTS, LANE_CHANNELS]),
            ("crosswalks", &self.crosswalks, &[b, MAX_CROSSWALKS, CROSSWALK_POINTS, CROSSWALK_CHANNELS]),
            ("route_lanes", &self.route_lanes, &[b, MAX_ROUTE_LANES, ROUTE_LANE_POINTS, ROUTE_LANE_CHANNELS]),
        ];
        for (name, t, shape) in expect {
            if t.dims() != shape {
                candle_core::bail!("SceneInputs.{name}: shape {:?}, expected {shape:?}", t.dims());
            }
        }
        Ok(b)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::IndexOp;

    #[test]
    fn frames_stack_in_order_with_channels_in_place() {
        let mut a = SceneFrame::boxed_zeroed();
        let mut b = SceneFrame::boxed_zeroed();
        a.ego_agent_past[EGO_PAST_STEPS - 1][ego::VX] = 3.0;
        b.neighbor_agents_past[4][7][neighbor::WIDTH] = 1.9;
        b.map_lanes[39][49][lane::LIGHT_RED] = 1.0;
        b.map_crosswalks[2][5][polyline::Y] = -4.0;
        a.route_lanes[9][0][polyline::HEADING] = 0.25;
        let inputs = SceneInputs::from_frames(&[a, b], &Device::Cpu).unwrap();
        assert_eq!(inputs.check_shapes().unwrap(), 2);
        assert_eq!(inputs.ego_past.i((0, EGO_PAST_STEPS - 1, ego::VX)).unwrap().to_scalar::<f32>().unwrap(), 3.0);
        assert_eq!(inputs.ego_past.i((1, EGO_PAST_STEPS - 1, ego::VX)).unwrap().to_scalar::<f32>().unwrap(), 0.0);
        assert_eq!(inputs.neighbors_past.i((1, 4, 7, neighbor::WIDTH)).unwrap().to_scalar::<f32>().unwrap(), 1.9);
        assert_eq!(inputs.lanes.i((1, 39, 49, lane::LIGHT_RED)).unwrap().to_scalar::<f32>().unwrap(), 1.0);
        assert_eq!(inputs.crosswalks.i((1, 2, 5, polyline::Y)).unwrap().to_scalar::<f32>().unwrap(), -4.0);
        assert_eq!(inputs.route_lanes.i((0, 9, 0, polyline::HEADING)).unwrap().to_scalar::<f32>().unwrap(), 0.25);
        assert!(SceneInputs::from_frames::<SceneFrame>(&[], &Device::Cpu).is_err());
    }
}
