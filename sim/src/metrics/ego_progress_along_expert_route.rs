//! `ego_progress_along_expert_route`: the ego's progress along the roadblocks the expert drove,
//! relative to the expert's own.
//!
//! The expert's centre path is mapped to lane objects ([`super::route::driven_route`]),
//! consecutive repeats are dropped, and the first lane object of every new roadblock gives a
//! (roadblock, baseline) pair. Progress per frame is the change of the projection onto the
//! current pair's baseline; leaving the roadblock moves on to the next pair that contains the
//! pose, adding what remained of the old baseline, the offset into the new one and any skipped
//! roadblocks (nuPlan's `PerFrameProgressAlongRouteComputer`). The ratio is 0 when the ego's total
//! is below −2 m, otherwise `min(1, max(ego, 2)/max(expert, 2))`, and 1 when the expert was never
//! on a lane.

use super::route::{RouteObjects, distance_along_baseline, driven_route, roadblock_contains};
use super::statistics::{Statistic, StatisticType};
use crate::map::{LaneId, Map, RoadblockId};
use serde::{Deserialize, Serialize};

/// nuPlan's metric name.
pub const NAME: &str = "ego_progress_along_expert_route";
/// Progress (m) below which ego and expert totals are floored, and the tolerated backwards total.
pub const SCORE_PROGRESS_THRESHOLD: f64 = 2.0;

/// One link of the expert route: a roadblock and the baseline of its first lane object.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct RouteLink {
    /// Roadblock (or roadblock connector) the expert passed through.
    pub roadblock: RoadblockId,
    /// First lane object of that roadblock on the expert route; progress is measured along its
    /// centreline.
    pub baseline: LaneId,
}

/// Drops consecutive entries that share a lane object with the previous kept one, and leading
/// empty entries (`get_route_simplified`).
pub fn simplify_route(route: &[RouteObjects]) -> Vec<RouteObjects> {
    let Some(start) = route.iter().position(|r| !r.is_empty()) else { return Vec::new() };
    let mut out = vec![route[start].clone()];
    for objs in &route[start + 1..] {
        let last = out.last().map_or(&[][..], |v| v.as_slice());
        if !objs.is_empty() && !objs.iter().any(|id| last.contains(id)) {
            out.push(objs.clone());
        }
    }
    out
}

/// The (roadblock, baseline) chain of a simplified route (`get_route_baseline_roadblock_linkedlist`).
pub fn route_links(map: &Map, simplified: &[RouteObjects]) -> Vec<RouteLink> {
    let mut links: Vec<RouteLink> = Vec::new();
    for objs in simplified {
        let Some(&first) = objs.first() else { continue };
        let roadblock = map.lane(first).roadblock;
        if links.last().is_none_or(|l| l.roadblock != roadblock) {
            links.push(RouteLink { roadblock, baseline: first });
        }
    }
    links
}

fn first_point(map: &Map, lane: LaneId) -> [f64; 2] {
    map.lane(lane).centerline.points()[0]
}

fn last_point(map: &Map, lane: LaneId) -> [f64; 2] {
    let pts = map.lane(lane).centerline.points();
    pts[pts.len() - 1]
}

/// Per-frame progress (m) of `points` along `links` (the first frame is 0). `links` must not be
/// empty.
pub fn per_frame_progress(map: &Map, links: &[RouteLink], points: &[[f64; 2]]) -> Vec<f64> {
    let Some(&p0) = points.first() else { return Vec::new() };
    let mut current = 0usize;
    let mut prev_distance = distance_along_baseline(map, links[current].baseline, p0);
    let mut progress = vec![0.0];
    for &p in &points[1..] {
        if roadblock_contains(map, links[current].roadblock, p) {
            let d = distance_along_baseline(map, links[current].baseline, p);
            progress.push(d - prev_distance);
            prev_distance = d;
            continue;
        }
        // Look ahead along the route for the roadblock the pose entered.
        let mut next = current + 1;
        let mut skipped: Option<usize> = None;
        let mut skipped_progress = 0.0;
        let mut multi_block = 0.0;
        while next < links.len() {
            if roadblock_contains(map, links[next].roadblock, p) {
                let in_previous = map.lane(links[current].baseline).centerline.length() - prev_distance;
                let previous_end = last_point(map, links[current].baseline);
                current = next;
                let d = distance_along_baseline(map, links[current].baseline, p);
                let end_on_new = distance_along_baseline(map, links[current].baseline, previous_end);
                multi_block = in_previous + (d - end_on_new) + skipped_progress;
                prev_distance = d;
                break;
            } else if next + 1 >= links.len() {
                break;
            }
            // The roadblock at `next` was skipped: count its length between where the previous
            // baseline ended and where the following one starts.
            let previous_end = last_point(map, links[skipped.unwrap_or(current)].baseline);
            skipped = Some(next);
            let skipped_start = distance_along_baseline(map, links[next].baseline, previous_end);
            next += 1;
            let following_start =
                distance_along_baseline(map, links[next - 1].baseline, first_point(map, links[next].baseline));
            skipped_progress += following_start - skipped_start;
        }
        progress.push(multi_block);
    }
    progress
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
/// Ego and expert progress along the expert route and the metric's score.
pub struct ProgressResult {
    /// `None` when the expert was never on a lane object (no route).
    pub expert_total: Option<f64>,
    /// Sum of the ego's per-frame progress (m); `None` when there is no route.
    pub ego_total: Option<f64>,
    /// The score in [0, 1] (see the module docs); 1 without a route.
    pub ratio: f64,
    /// Per-frame ego progress (m); empty without a route.
    pub ego_progress: Vec<f64>,
}

impl ProgressResult {
    /// nuPlan's statistic list: expert and ego totals (VALUE) and the RATIO; without a route only
    /// an expert total of 0 and the RATIO.
    pub fn statistics(&self) -> Vec<Statistic> {
        match (self.expert_total, self.ego_total) {
            (Some(expert), Some(ego)) => vec![
                Statistic::new("expert_total_progress_along_route", StatisticType::Value, expert),
                Statistic::new("ego_total_progress_along_route", StatisticType::Value, ego),
                Statistic::new("ego_expert_progress_along_route_ratio", StatisticType::Ratio, self.ratio),
            ],
            _ => vec![
                Statistic::new("expert_total_progress_along_route", StatisticType::Value, 0.0),
                Statistic::new("ego_expert_progress_along_route_ratio", StatisticType::Ratio, self.ratio),
            ],
        }
    }
}

/// `ego_centers`, `expert_centers`: centre positions of the ego history and of the expert over
/// the same iterations.
pub fn ego_progress_along_expert_route(
    map: &Map,
    ego_centers: &[[f64; 2]],
    expert_centers: &[[f64; 2]],
    score_progress_threshold: f64,
) -> ProgressResult {
    let simplified = simplify_route(&driven_route(map, expert_centers));
    let links = route_links(map, &simplified);
    if links.is_empty() {
        return ProgressResult { expert_total: None, ego_total: None, ratio: 1.0, ego_progress: Vec::new() };
    }
    let ego_progress = per_frame_progress(map, &links, ego_centers);
    let ego_total: f64 = ego_progress.iter().sum();
    let expert_total: f64 = per_frame_progress(map, &links, expert_centers).iter().sum();
    let ratio = if ego_total < -score_progress_threshold {
        0.0
    } else {
        (ego_total.max(score_progress_threshold) / expert_total.max(score_progress_threshold)).min(1.0)
    };
    ProgressResult { expert_total: Some(expert_total), ego_total: Some(ego_total), ratio, ego_progress }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::{Polyline, Pose};
    use crate::map::{Lane, LaneKind, Roadblock, RoadblockKind};
    use crate::metrics::route::centers;
    use crate::metrics::testing::{drive, straight_road};
    use crate::state::VehicleParameters;

    const V: VehicleParameters = VehicleParameters::PACIFICA;

    /// Three 50 m roadblocks in a row, one lane each.
    fn chain() -> Map {
        let lanes = (0..3)
            .map(|i| {
                let x0 = 50.0 * i as f64;
                let c = Polyline::new(vec![[x0, 0.0], [x0 + 50.0, 0.0]]);
                let mut l = Lane::new(i, LaneKind::Lane, i, c.clone(), c.offset(1.75), c.offset(-1.75), Some(10.0));
                l.successors = if i < 2 { vec![i + 1] } else { vec![] };
                l.predecessors = if i > 0 { vec![i - 1] } else { vec![] };
                l
            })
            .collect();
        let roadblocks = (0..3)
            .map(|i| Roadblock {
                id: i,
                kind: RoadblockKind::Roadblock,
                lanes: vec![i],
                successors: if i < 2 { vec![i + 1] } else { vec![] },
                predecessors: if i > 0 { vec![i - 1] } else { vec![] },
                intersection: None,
            })
            .collect();
        let mut map = Map::default();
        map.lanes = lanes;
        map.roadblocks = roadblocks;
        map.validate().unwrap();
        map
    }

    #[test]
    fn progress_spans_roadblocks_and_compares_with_the_expert() {
        let map = chain();
        let expert = centers(&drive(101, |t| Pose::new(10.0 + 10.0 * t, 0.0, 0.0), 10.0), &V);
        let half = centers(&drive(101, |t| Pose::new(10.0 + 5.0 * t, 0.0, 0.0), 5.0), &V);
        let r = ego_progress_along_expert_route(&map, &half, &expert, SCORE_PROGRESS_THRESHOLD);
        assert!((r.expert_total.unwrap() - 100.0).abs() < 1e-6, "{r:?}");
        assert!((r.ego_total.unwrap() - 50.0).abs() < 1e-6);
        assert!((r.ratio - 0.5).abs() < 1e-6);
    }

    #[test]
    fn reversing_scores_zero_and_no_route_scores_one() {
        let map = straight_road(false);
        let expert = centers(&drive(50, |t| Pose::new(100.0 + 10.0 * t, 0.0, 0.0), 10.0), &V);
        let back = centers(&drive(50, |t| Pose::new(100.0 - 2.0 * t, 0.0, 0.0), 2.0), &V);
        assert_eq!(ego_progress_along_expert_route(&map, &back, &expert, SCORE_PROGRESS_THRESHOLD).ratio, 0.0);
        let off_road = centers(&drive(50, |t| Pose::new(10.0 * t, 40.0, 0.0), 10.0), &V);
        let r = ego_progress_along_expert_route(&map, &back, &off_road, SCORE_PROGRESS_THRESHOLD);
        assert_eq!((r.ratio, r.expert_total), (1.0, None));
    }
}
