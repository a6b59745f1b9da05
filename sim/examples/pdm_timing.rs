//! Wall time of PDM-Closed planning calls on a busy synthetic road (3 lanes, 1 m vertex spacing,
//! 30 moving vehicles, a stopped one ahead of the ego), closed loop with the two-stage
//! controller for 150 iterations. Run with `cargo run --release --example pdm_timing`.

use asyncdriver_sim::ego::TwoStageController;
use asyncdriver_sim::geometry::{Polyline, Pose};
use asyncdriver_sim::map::{Lane, LaneKind, Map, Roadblock, RoadblockKind};
use asyncdriver_sim::planner::{Planner, PlannerInitialization, PlannerInput};
use asyncdriver_sim::planners::pdm_closed::PdmClosedPlanner;
use asyncdriver_sim::state::{AgentKind, AgentState, EgoState, TrackedObject, VehicleParameters};
use std::time::Instant;

const LANES: usize = 3;
const BLOCKS: usize = 12;
const BLOCK_LENGTH: f64 = 80.0;
const LANE_WIDTH: f64 = 3.5;

fn road() -> anyhow::Result<Map> {
    let mut map = Map::default();
    for b in 0..BLOCKS {
        let mut ids = Vec::new();
        for k in 0..LANES {
            let id = map.lanes.len();
            let x0 = b as f64 * BLOCK_LENGTH;
            let pts: Vec<[f64; 2]> =
                (0..=BLOCK_LENGTH as usize).map(|i| [x0 + i as f64, LANE_WIDTH * k as f64]).collect();
            let c = Polyline::new(pts);
            let half = LANE_WIDTH / 2.0;
            let mut lane = Lane::new(id, LaneKind::Lane, b, c.clone(), c.offset(half), c.offset(-half), Some(15.0));
            if b > 0 {
                lane.predecessors.push(id - LANES);
            }
            if b + 1 < BLOCKS {
                lane.successors.push(id + LANES);
            }
            lane.right_neighbor = (k > 0).then(|| id - 1);
            lane.left_neighbor = (k + 1 < LANES).then_some(id + 1);
            map.lanes.push(lane);
            ids.push(id);
        }
        ids.reverse();
        map.roadblocks.push(Roadblock {
            id: b,
            kind: RoadblockKind::Roadblock,
            lanes: ids,
            successors: if b + 1 < BLOCKS { vec![b + 1] } else { vec![] },
            predecessors: if b > 0 { vec![b - 1] } else { vec![] },
            intersection: None,
        });
    }
    map.validate()?;
    Ok(map)
}

fn main() -> anyhow::Result<()> {
    let map = road()?;
    let route: Vec<usize> = (0..BLOCKS).collect();
    let vehicle = VehicleParameters::PACIFICA;
    let mut times_ms = Vec::new();
    for seed in 0..4u32 {
        let mut planner = PdmClosedPlanner::default();
        planner.initialize(&PlannerInitialization { map: &map, route_roadblocks: &route, vehicle })?;
        let controller = TwoStageController::default();
        let mut ego = EgoState { rear_axle: Pose::new(10.0, 0.0, 0.0), velocity: [8.0, 0.0], ..Default::default() };
        // Deterministic traffic: vehicles spread over the lanes, 4–12 m/s; one stopped ahead.
        let mut objects: Vec<TrackedObject> = (0..30u32)
            .map(|i| {
                let lane = ((i + seed) % LANES as u32) as f64;
                let x = 20.0 + 9.0 * i as f64 + 3.0 * seed as f64;
                let v = 4.0 + ((i * 7 + seed) % 9) as f64;
                TrackedObject {
                    id: i,
                    kind: AgentKind::Vehicle,
                    state: AgentState { center: Pose::new(x, LANE_WIDTH * lane, 0.0), velocity: [v, 0.0] },
                    length: 4.6,
                    width: 1.9,
                }
            })
            .collect();
        objects.push(TrackedObject {
            id: 99,
            kind: AgentKind::Vehicle,
            state: AgentState { center: Pose::new(140.0, 0.0, 0.0), velocity: [0.0, 0.0] },
            length: 4.6,
            width: 1.9,
        });
        for iteration in 0..150 {
            let history = [ego];
            let object_history = vec![objects.clone()];
            let input = PlannerInput {
                iteration,
                ego_history: &history,
                object_history: &object_history,
                traffic_lights: &[],
                map: &map,
                route_roadblocks: &route,
                vehicle,
                commands: &[],
            };
            let t = Instant::now();
            let trajectory = planner.compute_trajectory(&input)?;
            times_ms.push(t.elapsed().as_secs_f64() * 1e3);
            ego = controller.step(&ego, &trajectory, 0.1, &vehicle);
            for o in &mut objects {
                o.state.center.x += o.state.velocity[0] * 0.1;
            }
        }
    }
    times_ms.sort_by(f64::total_cmp);
    let pct = |p: f64| times_ms[((times_ms.len() - 1) as f64 * p).round() as usize];
    let mean = times_ms.iter().sum::<f64>() / times_ms.len() as f64;
    println!(
        "pdm-closed planning time over {} calls: mean {mean:.2} ms, p50 {:.2}, p90 {:.2}, p99 {:.2}, max {:.2}",
        times_ms.len(),
        pct(0.5),
        pct(0.9),
        pct(0.99),
        pct(1.0)
    );
    Ok(())
}
