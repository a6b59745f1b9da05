//! CommonRoad XML scenarios (formats 2018b and 2020a).
//!
//! Mapping:
//! - **Lanelets** → lanes: centerline = mid-line of the left/right bounds (both resampled by arc
//!   length and averaged); predecessor/successor; `adjacentLeft/Right` with
//!   `drivingDir="same"` → neighbours (opposite-direction adjacency is dropped). Crosswalk
//!   lanelets become crosswalk polygons; sidewalk and bicycle lanelets are left out.
//! - **Connectors**: the lanelets an `<intersection>` lists as `successorsLeft/Right/Straight`
//!   of its incomings. A scenario without intersection elements has no connectors.
//! - **Speed limits**: 2018b `<speedLimit>`; 2020a speed-limit traffic signs (`R2-1`, `274`,
//!   values in m/s) on the lanelets that reference them; lanelets without one inherit their
//!   predecessor's limit, connectors take the highest limit they join, the rest get
//!   [`DEFAULT_SPEED_LIMIT`] (flagged).
//! - **Traffic lights**: a light referenced by a lanelet controls the connectors that lanelet
//!   leads into; its cycle (durations in steps, colours, time offset) gives the state at every
//!   step. Stop lines sit at the start of those connectors.
//! - **Ego**: CommonRoad has no recorded ego, only a planning problem. The expert ego is the
//!   recorded vehicle with the longest trajectory, ties broken by distance to the planning
//!   problem's initial position; it is removed from the agents and the log spans its
//!   trajectory. Its rear axle is 1.461 m behind the recorded centre (the Pacifica offset, not
//!   the recorded car's own geometry), velocity = recorded speed along the orientation.
//! - **Obstacles**: dynamic obstacles with rectangle (or circle) shapes; static obstacles are
//!   held at their initial state over the whole log.
//! - No drivable-area polygons: drivable area = lanes and connectors.

use super::{
    DEFAULT_SPEED_LIMIT, HISTORY_STEPS, ImportError, LOG_DT, MAX_LOG_STEPS, RawLane, build_lane_graph, choose_timing,
    ego_states, file_safe, finish_scenario, midline, midline_samples, read_file, rear_axle_from_center, timing_notes,
};
use crate::geometry::Pose;
use crate::map::{Crosswalk, LaneId, Map, StopLine};
use crate::scenario::{AgentTrack, FORMAT_VERSION, Scenario, ScenarioSource, TrafficLightTrack};
use crate::state::{AgentKind, AgentState, EgoState, SignalState, VehicleParameters};
use roxmltree::{Document, Node};
use std::collections::HashMap;
use std::path::Path;

/// Traffic-sign ids that mean "maximum speed" (USA, Germany and CommonRoad's generic id).
const MAX_SPEED_SIGNS: [&str; 3] = ["R2-1", "274", "MAX_SPEED"];
/// Depth of a stop-line polygon along the lane (m).
const STOP_LINE_DEPTH: f64 = 1.0;

/// Imports a CommonRoad XML file (plain or gzip), or every `.xml` / `.xml.gz` file of a directory.
pub fn import_commonroad(path: impl AsRef<Path>) -> Result<Vec<Scenario>, ImportError> {
    let files = super::files_with_extension(path.as_ref(), ".xml", "CommonRoad .xml or .xml.gz file")?;
    files.iter().map(|f| import_file(f)).collect()
}

fn child<'a, 'i>(n: Node<'a, 'i>, name: &str) -> Option<Node<'a, 'i>> {
    n.children().find(|c| c.has_tag_name(name))
}

fn children<'a, 'i: 'a>(n: Node<'a, 'i>, name: &'a str) -> impl Iterator<Item = Node<'a, 'i>> + 'a {
    n.children().filter(move |c| c.has_tag_name(name))
}

/// Reading context: the file, for error messages.
struct Ctx<'p> {
    path: &'p Path,
}

impl Ctx<'_> {
    fn err(&self, what: &str, reason: impl std::fmt::Display) -> ImportError {
        ImportError::invalid(self.path, format!("{what}: {reason}"))
    }

    fn number(&self, n: Node, what: &str) -> Result<f64, ImportError> {
        let t = n.text().unwrap_or("").trim();
        let v: f64 = t.parse().map_err(|_| self.err(what, format!("`{t}` is not a number")))?;
        if v.is_finite() { Ok(v) } else { Err(self.err(what, "non-finite number")) }
    }

    /// A child's value: its `<exact>`, or the midpoint of `<intervalStart>`/`<intervalEnd>`,
    /// or (2020a orientation in goal rectangles) its own text.
    fn value(&self, n: Node, name: &str, what: &str) -> Result<Option<f64>, ImportError> {
        let Some(c) = child(n, name) else { return Ok(None) };
        if let Some(e) = child(c, "exact") {
            return self.number(e, what).map(Some);
        }
        if let (Some(a), Some(b)) = (child(c, "intervalStart"), child(c, "intervalEnd")) {
            return Ok(Some(0.5 * (self.number(a, what)? + self.number(b, what)?)));
        }
        self.number(c, what).map(Some)
    }

    fn point(&self, n: Node, what: &str) -> Result<[f64; 2], ImportError> {
        let x = child(n, "x").ok_or_else(|| self.err(what, "point without <x>"))?;
        let y = child(n, "y").ok_or_else(|| self.err(what, "point without <y>"))?;
        Ok([self.number(x, what)?, self.number(y, what)?])
    }

    fn bound(&self, lanelet: Node, name: &str, what: &str) -> Result<Vec<[f64; 2]>, ImportError> {
        let b = child(lanelet, name).ok_or_else(|| self.err(what, format!("no <{name}>")))?;
        children(b, "point").map(|p| self.point(p, what)).collect()
    }

    fn id(&self, n: Node, attr: &str, what: &str) -> Result<i64, ImportError> {
        let v = n.attribute(attr).ok_or_else(|| self.err(what, format!("missing `{attr}` attribute")))?;
        v.trim().parse().map_err(|_| self.err(what, format!("`{attr}` = `{v}` is not an integer id")))
    }

    /// The state of an obstacle at one time step: `(step, centre pose, speed)`.
    fn state(&self, s: Node, what: &str) -> Result<(usize, Pose, f64), ImportError> {
        let pos =
            child(s, "position").and_then(|p| child(p, "point")).ok_or_else(|| self.err(what, "no position point"))?;
        let [x, y] = self.point(pos, what)?;
        let heading = self.value(s, "orientation", what)?.ok_or_else(|| self.err(what, "no orientation"))?;
        let t = self.value(s, "time", what)?.ok_or_else(|| self.err(what, "no time"))?;
        let step = (t >= 0.0 && t < MAX_LOG_STEPS as f64 && t.fract() == 0.0)
            .then_some(t as usize)
            .ok_or_else(|| self.err(what, format!("time step {t} is not an integer in [0, {MAX_LOG_STEPS})")))?;
        let speed = self.value(s, "velocity", what)?.unwrap_or(0.0);
        Ok((step, Pose::new(x, y, heading), speed))
    }
}

/// An obstacle as read: its kind, size, and states by CommonRoad time step.
struct Obstacle {
    id: i64,
    kind: AgentKind,
    length: f64,
    width: f64,
    is_static: bool,
    states: Vec<(usize, Pose, f64)>,
}

fn obstacle_kind(t: &str) -> AgentKind {
    match t {
        "car" | "truck" | "bus" | "priorityVehicle" | "parkedVehicle" | "taxi" | "train" => AgentKind::Vehicle,
        "bicycle" | "motorcycle" => AgentKind::Bicycle,
        "pedestrian" => AgentKind::Pedestrian,
        "constructionZone" => AgentKind::TrafficCone,
        _ => AgentKind::GenericObject,
    }
}

fn read_obstacle(ctx: &Ctx, n: Node, is_static: bool) -> Result<Obstacle, ImportError> {
    let id = ctx.id(n, "id", "obstacle")?;
    let what = format!("obstacle {id}");
    let kind = obstacle_kind(child(n, "type").and_then(|t| t.text()).unwrap_or("").trim());
    let shape = child(n, "shape").ok_or_else(|| ctx.err(&what, "no <shape>"))?;
    let (length, width) = if let Some(r) = child(shape, "rectangle") {
        let l = child(r, "length").ok_or_else(|| ctx.err(&what, "rectangle without length"))?;
        let w = child(r, "width").ok_or_else(|| ctx.err(&what, "rectangle without width"))?;
        (ctx.number(l, &what)?, ctx.number(w, &what)?)
    } else if let Some(c) = child(shape, "circle") {
        let r = child(c, "radius").ok_or_else(|| ctx.err(&what, "circle without radius"))?;
        let d = 2.0 * ctx.number(r, &what)?;
        (d, d)
    } else {
        return Err(ctx.err(&what, "shape is neither a rectangle nor a circle"));
    };
    if !(length > 0.0 && width > 0.0) {
        return Err(ctx.err(&what, format!("non-positive size {length} x {width}")));
    }
    let init = child(n, "initialState").ok_or_else(|| ctx.err(&what, "no <initialState>"))?;
    let mut states = vec![ctx.state(init, &what)?];
    if let Some(traj) = child(n, "trajectory") {
        for s in children(traj, "state") {
            states.push(ctx.state(s, &what)?);
        }
    }
    states.sort_by_key(|s| s.0);
    states.dedup_by_key(|s| s.0);
    Ok(Obstacle { id, kind, length, width, is_static, states })
}

/// Light colour of a CommonRoad cycle at time step `t`: the cycle starts at `offset` and repeats.
fn cycle_state(cycle: &[(usize, SignalState)], offset: i64, t: i64) -> SignalState {
    let total: i64 = cycle.iter().map(|c| c.0 as i64).sum();
    if total <= 0 {
        return SignalState::Unknown;
    }
    let mut phase = (t - offset).rem_euclid(total);
    for &(d, s) in cycle {
        if phase < d as i64 {
            return s;
        }
        phase -= d as i64;
    }
    SignalState::Unknown
}

fn colour(c: &str) -> SignalState {
    match c {
        "green" => SignalState::Green,
        "yellow" => SignalState::Yellow,
        // Red-yellow still means stop.
        "red" | "redYellow" => SignalState::Red,
        _ => SignalState::Unknown,
    }
}

struct Light {
    cycle: Vec<(usize, SignalState)>,
    offset: i64,
}

fn import_file(path: &Path) -> Result<Scenario, ImportError> {
    let _span = tracing::info_span!("import_commonroad", path = %path.display()).entered();
    let bytes = read_file(path)?;
    let text = std::str::from_utf8(&bytes).map_err(|e| ImportError::invalid(path, format!("not UTF-8 text ({e})")))?;
    let doc = Document::parse(text).map_err(|source| ImportError::Xml { path: path.to_path_buf(), source })?;
    let root = doc.root_element();
    if !root.has_tag_name("commonRoad") {
        return Err(ImportError::invalid(
            path,
            format!("root element is <{}>, not <commonRoad>", root.tag_name().name()),
        ));
    }
    let ctx = Ctx { path };
    let dt: f64 = root
        .attribute("timeStepSize")
        .and_then(|v| v.trim().parse().ok())
        .ok_or_else(|| ctx.err("commonRoad", "missing or malformed timeStepSize"))?;
    let supported = (dt - LOG_DT).abs() <= 0.01 * LOG_DT;
    if !supported {
        return Err(ctx.err("commonRoad", format!("time step {dt} s is not the supported {LOG_DT} s")));
    }
    let mut notes: Vec<String> = Vec::new();
    let (speed_signs, lights) = read_signs_and_lights(&ctx, root)?;
    let LaneletMap { map, lane_of_raw, light_of_raw } = read_lanelets(&ctx, root, &speed_signs, &lights, &mut notes)?;
    let Traffic { ego, ego_vehicle, agents, first, n } = read_traffic(&ctx, root, &mut notes)?;
    let traffic_lights = light_tracks(&light_of_raw, &lane_of_raw, &lights, first, n);
    if traffic_lights.is_empty() {
        notes.push("no traffic lights: traffic-light metrics see no signals".into());
    }

    let (t0, iterations) = choose_timing(path, n, HISTORY_STEPS)?;
    let mut all_notes = timing_notes(n, t0, iterations);
    all_notes.extend(notes);
    let name = root
        .attribute("benchmarkID")
        .map(str::to_owned)
        .unwrap_or_else(|| path.file_stem().and_then(|s| s.to_str()).unwrap_or("scenario").to_owned());
    let sc = Scenario {
        format_version: FORMAT_VERSION,
        name: file_safe(&format!("commonroad_{name}")),
        source: ScenarioSource::CommonRoad { file: path.display().to_string() },
        scenario_type: None,
        dt: LOG_DT,
        t0_index: t0,
        num_iterations: iterations,
        map,
        ego,
        agents,
        traffic_lights,
        route_roadblocks: vec![],
        notes: all_notes,
        commands: vec![],
        ego_vehicle,
    };
    finish_scenario(path, sc)
}

/// The map as lanes, with which raw lanelet became which lane and the light each signalised
/// connector (raw index) carries.
struct LaneletMap {
    map: Map,
    lane_of_raw: Vec<Option<LaneId>>,
    light_of_raw: HashMap<usize, i64>,
}

/// The expert ego (removed from the obstacles) and the agents, over the ego's `n` steps from
/// log step `first`.
struct Traffic {
    ego: Vec<EgoState>,
    ego_vehicle: Option<VehicleParameters>,
    agents: Vec<AgentTrack>,
    first: usize,
    n: usize,
}

/// Speed-limit signs by id (m/s).
type SpeedSigns = HashMap<i64, f64>;
/// Active traffic lights by id.
type Lights = HashMap<i64, Light>;

/// Speed-limit signs and active traffic lights.
fn read_signs_and_lights(ctx: &Ctx, root: Node) -> Result<(SpeedSigns, Lights), ImportError> {
    let mut speed_signs: HashMap<i64, f64> = HashMap::new();
    for s in children(root, "trafficSign") {
        let id = ctx.id(s, "id", "trafficSign")?;
        for e in children(s, "trafficSignElement") {
            let sid = child(e, "trafficSignID").and_then(|n| n.text()).unwrap_or("").trim();
            if MAX_SPEED_SIGNS.contains(&sid)
                && let Some(v) = child(e, "additionalValue")
            {
                let v = ctx.number(v, &format!("traffic sign {id}"))?;
                if v > 0.0 {
                    speed_signs.insert(id, v);
                }
            }
        }
    }
    let mut lights: HashMap<i64, Light> = HashMap::new();
    for l in children(root, "trafficLight") {
        let id = ctx.id(l, "id", "trafficLight")?;
        let what = format!("traffic light {id}");
        if child(l, "active").and_then(|a| a.text()).is_some_and(|t| t.trim() == "false") {
            continue;
        }
        let Some(cycle) = child(l, "cycle") else { continue };
        let mut elems = Vec::new();
        for e in children(cycle, "cycleElement") {
            let d = child(e, "duration").ok_or_else(|| ctx.err(&what, "cycle element without duration"))?;
            let d = ctx.number(d, &what)?;
            if !(0.0..=MAX_LOG_STEPS as f64).contains(&d) {
                return Err(ctx.err(&what, format!("cycle duration {d} out of range")));
            }
            elems.push((d as usize, colour(child(e, "color").and_then(|c| c.text()).unwrap_or("").trim())));
        }
        let offset = match child(cycle, "timeOffset") {
            Some(o) => ctx.number(o, &what)?.clamp(-(MAX_LOG_STEPS as f64), MAX_LOG_STEPS as f64) as i64,
            None => 0,
        };
        lights.insert(id, Light { cycle: elems, offset });
    }

    Ok((speed_signs, lights))
}

/// The lanelets an intersection names as an incoming's successors: the connectors.
fn connector_ids_of(ctx: &Ctx, root: Node) -> Result<std::collections::HashSet<i64>, ImportError> {
    let mut connector_ids = std::collections::HashSet::new();
    for inter in children(root, "intersection") {
        for inc in children(inter, "incoming") {
            for tag in ["successorsLeft", "successorsRight", "successorsStraight"] {
                for s in children(inc, tag) {
                    connector_ids.insert(ctx.id(s, "ref", "intersection successor")?);
                }
            }
        }
    }
    Ok(connector_ids)
}

/// The lanelets sorted by use: driving lanelets (with their ids, in file order), crosswalk
/// outlines, and the count of sidewalk and bicycle lanelets left out.
struct SortedLanelets<'a, 'i> {
    driving: Vec<(i64, Node<'a, 'i>)>,
    crosswalks: Vec<Vec<[f64; 2]>>,
    excluded: usize,
}

fn sort_lanelets<'a, 'i>(ctx: &Ctx, root: Node<'a, 'i>) -> Result<SortedLanelets<'a, 'i>, ImportError> {
    let mut sorted = SortedLanelets { driving: Vec::new(), crosswalks: Vec::new(), excluded: 0 };
    for n in children(root, "lanelet") {
        let id = ctx.id(n, "id", "lanelet")?;
        let types: Vec<&str> = children(n, "laneletType").filter_map(|t| t.text()).map(str::trim).collect();
        if types.contains(&"crosswalk") {
            let what = format!("lanelet {id}");
            let mut outline = ctx.bound(n, "leftBound", &what)?;
            outline.extend(ctx.bound(n, "rightBound", &what)?.into_iter().rev());
            sorted.crosswalks.push(outline);
        } else if types.iter().any(|t| matches!(*t, "sidewalk" | "bicycleLane")) {
            sorted.excluded += 1;
        } else {
            sorted.driving.push((id, n));
        }
    }
    Ok(sorted)
}

/// What `raw_lanes` counted for the import notes.
#[derive(Default)]
struct RawLaneCounts {
    /// Adjacencies with the opposite driving direction (not neighbours).
    opposite: usize,
    /// Lanelets with a limit of their own (attribute or sign).
    signed: usize,
}

/// One raw lane per driving lanelet: bounds, mid-line, own or signed speed limit, graph links
/// as indices into `lanelets`.
fn raw_lanes(
    ctx: &Ctx,
    lanelets: &[(i64, Node)],
    connector_ids: &std::collections::HashSet<i64>,
    speed_signs: &SpeedSigns,
) -> Result<(Vec<RawLane>, RawLaneCounts), ImportError> {
    let index_of: HashMap<i64, usize> = lanelets.iter().enumerate().map(|(i, (id, _))| (*id, i)).collect();
    let refs = |n: Node, tag: &str| -> Vec<usize> {
        children(n, tag)
            .filter_map(|c| c.attribute("ref"))
            .filter_map(|r| r.trim().parse::<i64>().ok())
            .filter_map(|id| index_of.get(&id).copied())
            .collect()
    };
    let mut raw: Vec<RawLane> = Vec::with_capacity(lanelets.len());
    let mut counts = RawLaneCounts::default();
    for (id, n) in lanelets {
        let what = format!("lanelet {id}");
        let left = ctx.bound(*n, "leftBound", &what)?;
        let right = ctx.bound(*n, "rightBound", &what)?;
        if left.len() < 2 || right.len() < 2 {
            return Err(ctx.err(&what, "a bound has fewer than two points"));
        }
        let samples = midline_samples(&left, &right).max(left.len()).max(right.len());
        let centerline = midline(&left, &right, samples);
        let adjacent = |tag: &str, opposite: &mut usize| -> Option<usize> {
            let a = child(*n, tag)?;
            let target = a.attribute("ref")?.trim().parse::<i64>().ok()?;
            if a.attribute("drivingDir") == Some("same") {
                index_of.get(&target).copied()
            } else {
                *opposite += 1;
                None
            }
        };
        let mut speed_limit = match child(*n, "speedLimit") {
            Some(v) => Some(ctx.number(v, &what)?).filter(|v| *v > 0.0),
            None => None,
        };
        if speed_limit.is_none() {
            speed_limit = children(*n, "trafficSignRef")
                .filter_map(|r| r.attribute("ref")?.trim().parse::<i64>().ok())
                .filter_map(|sid| speed_signs.get(&sid).copied())
                .reduce(f64::min);
        }
        counts.signed += usize::from(speed_limit.is_some());
        raw.push(RawLane {
            name: id.to_string(),
            centerline,
            left,
            right,
            speed_limit,
            successors: refs(*n, "successor"),
            predecessors: refs(*n, "predecessor"),
            left_neighbor: adjacent("adjacentLeft", &mut counts.opposite),
            right_neighbor: adjacent("adjacentRight", &mut counts.opposite),
            connector: connector_ids.contains(id),
            signalized: false,
        });
    }
    Ok((raw, counts))
}

/// Lanelets without their own limit inherit their predecessor's, along the lane graph
/// (connectors keep none: they take the default later). Returns how many inherited.
fn inherit_speed_limits(raw: &mut [RawLane]) -> usize {
    let mut inherited = 0;
    loop {
        let known: Vec<Option<f64>> = raw.iter().map(|r| r.speed_limit).collect();
        let mut changed = false;
        for r in raw.iter_mut().filter(|r| r.speed_limit.is_none() && !r.connector) {
            if let Some(v) = r.predecessors.iter().find_map(|&p| known[p]) {
                r.speed_limit = Some(v);
                inherited += 1;
                changed = true;
            }
        }
        if !changed {
            break;
        }
    }
    inherited
}

/// Where the lanelets' lights and stop lines act, as raw-lane indices.
struct RawControls {
    /// The light guarding each signalised raw lane.
    light_of_raw: HashMap<usize, i64>,
    /// Raw lanes that get a stop line at their start (may repeat).
    guarded_raw: Vec<usize>,
    /// Light references that lead into no connector.
    unplaced_lights: usize,
}

/// Lights and stop lines go on the connectors a referencing lanelet leads into (or on the
/// lanelet itself if it is a connector); a connector with a light is marked signalised.
fn place_controls(lanelets: &[(i64, Node)], raw: &mut [RawLane], lights: &Lights) -> RawControls {
    let mut controls = RawControls { light_of_raw: HashMap::new(), guarded_raw: Vec::new(), unplaced_lights: 0 };
    for (i, (_, n)) in lanelets.iter().enumerate() {
        let light = children(*n, "trafficLightRef")
            .filter_map(|r| r.attribute("ref")?.trim().parse::<i64>().ok())
            .find(|l| lights.contains_key(l));
        let has_stop_line = child(*n, "stopLine").is_some();
        let targets: Vec<usize> = if raw[i].connector {
            vec![i]
        } else {
            raw[i].successors.iter().copied().filter(|&s| raw[s].connector).collect()
        };
        if let Some(l) = light {
            if targets.is_empty() {
                controls.unplaced_lights += 1;
            }
            for &t in &targets {
                controls.light_of_raw.entry(t).or_insert(l);
                raw[t].signalized = true;
            }
        }
        if has_stop_line {
            controls.guarded_raw.extend(targets);
        }
    }
    controls
}

/// Lanelets into lanes and connectors (intersection successors), with speed limits (own,
/// signed, inherited along predecessors, defaulted), lights on the connectors they guard,
/// crosswalks and stop lines; what was inferred goes into `notes`.
fn read_lanelets(
    ctx: &Ctx,
    root: Node,
    speed_signs: &SpeedSigns,
    lights: &Lights,
    notes: &mut Vec<String>,
) -> Result<LaneletMap, ImportError> {
    let connector_ids = connector_ids_of(ctx, root)?;
    let lanelets = sort_lanelets(ctx, root)?;
    let (mut raw, counts) = raw_lanes(ctx, &lanelets.driving, &connector_ids, speed_signs)?;
    let inherited = inherit_speed_limits(&mut raw);
    let controls = place_controls(&lanelets.driving, &mut raw, lights);
    let defaulted = super::fill_speed_limits(&mut raw);
    if connector_ids.is_empty() {
        notes.push("no intersection elements: every lanelet is a lane (no connectors)".into());
    }
    if defaulted > 0 {
        notes.push(format!(
            "{defaulted} of {} lanelets have no speed limit (sign or attribute, own or inherited): default \
             {DEFAULT_SPEED_LIMIT:.2} m/s assumed (speed_limit_compliance there is against this default)",
            raw.len()
        ));
    }
    if inherited > 0 {
        notes.push(format!(
            "{inherited} lanelets inherit their predecessor's speed limit ({} carry their own)",
            counts.signed
        ));
    }
    if counts.opposite > 0 {
        notes.push(format!("{} opposite-direction adjacencies are not neighbours", counts.opposite));
    }
    if lanelets.excluded > 0 {
        notes.push(format!("{} sidewalk/bicycle lanelets left out", lanelets.excluded));
    }
    if controls.unplaced_lights > 0 {
        notes.push(format!(
            "{} traffic-light references lead into no connector and were dropped",
            controls.unplaced_lights
        ));
    }
    let graph = build_lane_graph(raw);
    if !graph.dropped.is_empty() {
        notes.push(format!("degenerate lanelets dropped: {}", graph.dropped.join(", ")));
    }
    let lane_of_raw = graph.lane_of_raw;
    let mut map = graph.map;
    for outline in lanelets.crosswalks {
        map.crosswalks.push(Crosswalk { id: map.crosswalks.len(), outline });
    }
    let mut guarded: Vec<LaneId> = controls.guarded_raw.into_iter().filter_map(|r| lane_of_raw[r]).collect();
    guarded.sort_unstable();
    guarded.dedup();
    for l in guarded {
        let outline = super::stop_line_outline(&map.lanes[l], STOP_LINE_DEPTH);
        map.stop_lines.push(StopLine { id: map.stop_lines.len(), outline, lane: l });
    }
    notes.push("no drivable-area polygons in CommonRoad: drivable area = lanes and connectors".into());

    Ok(LaneletMap { map, lane_of_raw, light_of_raw: controls.light_of_raw })
}

/// The obstacles; the longest vehicle track (nearest the planning problem's start on a tie)
/// becomes the expert ego.
fn read_traffic(ctx: &Ctx, root: Node, notes: &mut Vec<String>) -> Result<Traffic, ImportError> {
    let path = ctx.path;
    let mut obstacles: Vec<Obstacle> = Vec::new();
    for n in root.children().filter(|c| c.is_element()) {
        match n.tag_name().name() {
            "dynamicObstacle" => obstacles.push(read_obstacle(ctx, n, false)?),
            "staticObstacle" => obstacles.push(read_obstacle(ctx, n, true)?),
            "obstacle" => {
                let role = child(n, "role").and_then(|r| r.text()).unwrap_or("").trim();
                obstacles.push(read_obstacle(ctx, n, role == "static")?);
            }
            _ => {}
        }
    }
    let planning_start = children(root, "planningProblem")
        .next()
        .and_then(|p| child(p, "initialState"))
        .and_then(|s| child(s, "position"))
        .and_then(|p| child(p, "point"))
        .map(|p| ctx.point(p, "planning problem"))
        .transpose()?;
    let span = |o: &Obstacle| o.states.last().map_or(0, |s| s.0) - o.states.first().map_or(0, |s| s.0);
    let dist = |o: &Obstacle| match (planning_start, o.states.first()) {
        (Some(p), Some(s)) => crate::geometry::distance(p, s.1.point()),
        _ => 0.0,
    };
    let ego_index = obstacles
        .iter()
        .enumerate()
        .filter(|(_, o)| !o.is_static && o.kind == AgentKind::Vehicle && o.states.len() >= 2)
        .max_by(|(_, a), (_, b)| span(a).cmp(&span(b)).then(dist(b).total_cmp(&dist(a))))
        .map(|(i, _)| i)
        .ok_or_else(|| ImportError::Missing {
            path: path.to_path_buf(),
            what: "recorded vehicle to serve as the ego".into(),
        })?;
    let ego_obs = obstacles.remove(ego_index);
    let first = ego_obs.states.first().map_or(0, |s| s.0);
    let last = ego_obs.states.last().map_or(0, |s| s.0);
    let n = last - first + 1;
    let ego_track: Vec<Option<(Pose, f64)>> = {
        let mut v = vec![None; n];
        for &(t, p, s) in &ego_obs.states {
            v[t - first] = Some((p, s));
        }
        v
    };
    let gaps = ego_track.iter().filter(|s| s.is_none()).count();
    let ego_track = super::fill_nearest(&ego_track).ok_or_else(|| ctx.err("ego", "no states"))?;
    if gaps > 0 {
        notes.push(format!("{gaps} missing ego states filled with the nearest recorded one"));
    }
    let centers: Vec<Pose> = ego_track.iter().map(|s| s.0).collect();
    let cvel: Vec<[f64; 2]> = ego_track.iter().map(|(p, v)| [v * p.heading.cos(), v * p.heading.sin()]).collect();
    let ego_vehicle = VehicleParameters::with_box(ego_obs.length, ego_obs.width);
    match &ego_vehicle {
        Some(v) => notes.push(format!(
            "the ego's box is the chosen vehicle's, {:.2} × {:.2} m (the Pacifica's proportions scaled to it)",
            v.length, v.width
        )),
        None => notes.push(format!(
            "the chosen vehicle's box ({:.2} × {:.2} m) is implausible for a car; the ego is the Pacifica",
            ego_obs.length, ego_obs.width
        )),
    }
    let (rear, rvel) =
        rear_axle_from_center(&centers, Some(&cvel), LOG_DT, &ego_vehicle.unwrap_or(VehicleParameters::PACIFICA));
    let ego = ego_states(&rear, rvel.as_deref(), LOG_DT);
    notes.insert(
        0,
        format!(
            "no recorded ego in CommonRoad: obstacle {} (the longest vehicle track, {:.1} m from the planning \
             problem's start) is the expert ego and is removed from the agents",
            ego_obs.id,
            dist(&ego_obs)
        ),
    );
    let agents: Vec<AgentTrack> = obstacles
        .iter()
        .filter_map(|o| {
            let mut states = vec![None; n];
            if o.is_static {
                let (_, p, _) = *o.states.first()?;
                states.fill(Some(AgentState { center: p, velocity: [0.0, 0.0] }));
            } else {
                for &(t, p, v) in &o.states {
                    if t >= first && t <= last {
                        states[t - first] =
                            Some(AgentState { center: p, velocity: [v * p.heading.cos(), v * p.heading.sin()] });
                    }
                }
            }
            states.iter().any(Option::is_some).then_some(AgentTrack {
                id: o.id as u32,
                kind: o.kind,
                length: o.length,
                width: o.width,
                states,
            })
        })
        .collect();

    Ok(Traffic { ego, ego_vehicle, agents, first, n })
}

/// Each signalised lane's light state at every one of the `n` steps from log step `first`.
fn light_tracks(
    light_of_raw: &HashMap<usize, i64>,
    lane_of_raw: &[Option<LaneId>],
    lights: &HashMap<i64, Light>,
    first: usize,
    n: usize,
) -> Vec<TrafficLightTrack> {
    let mut traffic_lights: Vec<TrafficLightTrack> = light_of_raw
        .iter()
        .filter_map(|(&r, l)| {
            let lane = lane_of_raw[r]?;
            let light = lights.get(l)?;
            let states = (0..n).map(|k| cycle_state(&light.cycle, light.offset, (first + k) as i64)).collect();
            Some(TrafficLightTrack { lane, states })
        })
        .collect();
    traffic_lights.sort_by_key(|t| t.lane);

    traffic_lights
}

#[cfg(test)]
mod tests {
    use super::super::test_support::{corrupt_and_import, sample, temp_dir};
    use super::super::{ego_on_lane_fraction, summary_line};
    use super::*;

    /// Sample files and their number of recorded cars (the ego is one of them).
    const SAMPLES: [(&str, usize); 4] = [
        ("commonroad/USA_Lanker-1_1_T-1.xml", 24),
        ("commonroad/USA_Peach-4_8_T-1.xml", 9),
        ("commonroad/USA_US101-3_3_T-1.xml", 12),
        ("commonroad/USA_US101-4_1_T-1.xml", 22),
    ];

    #[test]
    fn samples_import() {
        for (rel, cars) in SAMPLES {
            let Some(path) = sample(rel) else { return };
            let mut scenarios = import_commonroad(&path).unwrap();
            let sc = &mut scenarios[0];
            sc.validate().unwrap();
            println!("{}", summary_line(sc));
            assert_eq!(sc.agents.len(), cars - 1, "{rel}");
            assert!(sc.agents.iter().all(|a| a.kind == AgentKind::Vehicle));
            assert!((3..=11).contains(&(sc.log_len() / 10)), "{rel}: 3-10 s, got {} steps", sc.log_len());
            let frac = ego_on_lane_fraction(sc);
            println!("commonroad {rel} ego-on-lane fraction {frac:.3}");
            assert!(frac >= 0.8, "{rel}: ego on lane fraction {frac}");
            // The ego is the chosen NGSIM car in its own box, not a Pacifica.
            let v = sc.ego_vehicle.expect("the chosen vehicle's box");
            assert!((2.5..=20.0).contains(&v.length) && v.length > v.width, "{rel}: {v:?}");
            assert!((sc.ego[0].center(&v).distance_to(&sc.ego[0].rear_axle) - v.rear_axle_to_center()).abs() < 1e-9);
        }
    }

    #[test]
    fn peach_has_lights_signs_and_connectors() {
        let Some(path) = sample(SAMPLES[1].0) else { return };
        let sc = &import_commonroad(&path).unwrap()[0];
        assert!(sc.map.lanes.iter().any(|l| l.is_connector()));
        assert!(!sc.traffic_lights.is_empty());
        assert!(sc.traffic_lights.iter().all(|t| sc.map.lanes[t.lane].signalized));
        assert!(!sc.map.stop_lines.is_empty());
        // R2-1 signs of 15.6464 m/s (35 mph) appear on this map.
        assert!(sc.map.lanes.iter().any(|l| l.speed_limit.is_some_and(|v| (v - 15.6464).abs() < 1e-9)));
    }

    #[test]
    fn light_cycle_phases() {
        // Green 2, yellow 3, red 2 steps; offset 0 then 3.
        let cycle = [(2, SignalState::Green), (3, SignalState::Yellow), (2, SignalState::Red)];
        assert_eq!(cycle_state(&cycle, 0, 0), SignalState::Green);
        assert_eq!(cycle_state(&cycle, 0, 4), SignalState::Yellow);
        assert_eq!(cycle_state(&cycle, 0, 8), SignalState::Green);
        assert_eq!(cycle_state(&cycle, 3, 3), SignalState::Green);
        assert_eq!(cycle_state(&cycle, 3, 2), SignalState::Red);
        assert_eq!(cycle_state(&[], 0, 5), SignalState::Unknown);
    }

    #[test]
    fn corrupted_copies_never_panic() {
        let dir = temp_dir("commonroad");
        for (k, (rel, _)) in SAMPLES.iter().enumerate() {
            let Some(path) = sample(rel) else { return };
            let target = dir.join("corrupt.xml");
            let rejected = corrupt_and_import(&path, &target, 0x5EED_0010 + k as u64, |p| import_commonroad(p));
            println!("{rel}: {rejected} of 20 corrupted copies rejected");
            assert!(rejected >= 8, "every truncation must be rejected");
        }
        let _ = std::fs::remove_dir_all(dir);
    }
}
