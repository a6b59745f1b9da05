//! Bird's-eye pictures of scenarios and closed-loop runs: single frames (PNG), animations (GIF)
//! and whole-map overviews.
//!
//! A frame is centred on the ego (80 m × 80 m at 800 × 800 px by default) and shows, bottom to
//! top: drivable areas, intersections, pickup/drop-off areas, lanes and connectors (mission route
//! tinted), crosswalks (striped), lane boundaries and dashed centerlines, stop lines, traffic
//! lights as a coloured stripe along the first metres of each signalised connector, the expert's path and its
//! box at this step (faint), agents as oriented boxes coloured by kind with a heading tick, the
//! ego's planned trajectory and the ego box. A HUD strip at the bottom carries a speed bar, the
//! speed, time and iteration in a built-in 5×7 font, and a 10 m scale bar.

mod canvas;
pub mod chart;
pub mod font;

pub use canvas::{Canvas, Pen, Rgba, View, bounds};
pub use tiny_skia::Pixmap;

use crate::command::{ActiveCommands, Expectation, ScenarioCommand};
use crate::geometry::OrientedBox;
use crate::history::{SimulationHistory, SimulationSample};
use crate::map::{LaneId, LaneKind};
use crate::scenario::Scenario;
use crate::state::{AgentKind, EgoState, SignalState, TrackedObject, VehicleParameters};
use crate::trajectory::Trajectory;
use std::collections::HashSet;
use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};

/// The colour scheme. Public so that tests and legends elsewhere can refer to it.
pub mod palette {
    use super::Rgba;

    /// Off-road ground.
    pub const BACKGROUND: Rgba = Rgba::opaque(236, 238, 232);
    /// Drivable areas outside lanes (car parks, shoulders).
    pub const DRIVABLE_AREA: Rgba = Rgba::opaque(214, 214, 214);
    /// Intersection areas.
    pub const INTERSECTION: Rgba = Rgba::opaque(220, 220, 218);
    /// Lanes off the mission route.
    pub const LANE: Rgba = Rgba::opaque(200, 200, 200);
    /// Lane connectors off the mission route.
    pub const CONNECTOR: Rgba = Rgba::opaque(203, 203, 206);
    /// Lanes of the mission route.
    pub const ROUTE_LANE: Rgba = Rgba::opaque(190, 198, 214);
    /// Left and right boundaries of lanes (connectors have none drawn).
    pub const LANE_BOUNDARY: Rgba = Rgba::opaque(140, 140, 140);
    /// Dashed centerlines of lanes and connectors.
    pub const CENTERLINE: Rgba = Rgba(255, 255, 255, 190);
    /// Crosswalk fill, under the stripes.
    pub const CROSSWALK: Rgba = Rgba::opaque(176, 176, 176);
    /// Crosswalk stripes, running along the crossing direction.
    pub const CROSSWALK_STRIPE: Rgba = Rgba::opaque(250, 250, 250);
    /// Stop-line polygons.
    pub const STOP_LINE: Rgba = Rgba::opaque(60, 60, 60);
    /// Translucent fill of pickup/drop-off areas.
    pub const PICKUP_DROPOFF: Rgba = Rgba(170, 120, 200, 90);
    /// Dashed outline of pickup/drop-off areas.
    pub const PICKUP_DROPOFF_OUTLINE: Rgba = Rgba(130, 70, 170, 200);
    /// Stripe along the first metres of a connector with a green light.
    pub const LIGHT_GREEN: Rgba = Rgba::opaque(30, 190, 60);
    /// Stripe of a connector with a yellow light.
    pub const LIGHT_YELLOW: Rgba = Rgba::opaque(245, 200, 0);
    /// Stripe of a connector with a red light; also the speed-limit mark on the HUD speed bar.
    pub const LIGHT_RED: Rgba = Rgba::opaque(225, 30, 30);
    /// Stripe of a connector whose light state is unknown.
    pub const LIGHT_UNKNOWN: Rgba = Rgba::opaque(120, 120, 120);
    /// The expert's whole logged path (box centres), faint.
    pub const EXPERT_PATH: Rgba = Rgba(30, 30, 30, 70);
    /// Dashed outline of the expert's box at the current step; in overviews, the dot where the
    /// simulated part of the expert's path starts.
    pub const EXPERT_GHOST: Rgba = Rgba(30, 30, 30, 200);
    /// Vehicle boxes.
    pub const VEHICLE: Rgba = Rgba::opaque(40, 100, 215);
    /// Pedestrian boxes.
    pub const PEDESTRIAN: Rgba = Rgba::opaque(245, 140, 0);
    /// Bicycle boxes.
    pub const CYCLIST: Rgba = Rgba::opaque(40, 165, 60);
    /// Static objects: barriers, cones, construction-zone signs, generic objects.
    pub const STATIC_OBJECT: Rgba = Rgba::opaque(115, 115, 115);
    /// Thin outline of every box.
    pub const OUTLINE: Rgba = Rgba(25, 25, 25, 220);
    /// Tick from the box centre towards its front bumper.
    pub const HEADING_TICK: Rgba = Rgba(255, 255, 255, 230);
    /// The ego box; in overviews, the dot where the simulated part of the expert's path ends.
    pub const EGO: Rgba = Rgba::opaque(215, 25, 110);
    /// The planned trajectory (rear axle), with a dot every second.
    pub const EGO_TRAJECTORY: Rgba = Rgba(215, 25, 110, 200);
    /// Translucent HUD strip and command banner; also the speed bar's 5 m/s ticks.
    pub const HUD_BACKGROUND: Rgba = Rgba(20, 20, 24, 200);
    /// Empty part of the speed bar.
    pub const HUD_TRACK: Rgba = Rgba(80, 80, 90, 255);
    /// HUD and banner text, and the scale bar.
    pub const HUD_TEXT: Rgba = Rgba::opaque(240, 240, 240);
    /// Filled part of the speed bar while not above the speed limit (or without one).
    pub const HUD_SPEED: Rgba = Rgba::opaque(80, 200, 255);
    /// Filled part of the speed bar above the lane's speed limit.
    pub const HUD_OVERSPEED: Rgba = Rgba::opaque(255, 90, 60);
}

/// How pictures are drawn.
#[derive(Debug, Clone, PartialEq)]
pub struct RenderOptions {
    /// Image size (px).
    pub width_px: u32,
    /// Image height (px).
    pub height_px: u32,
    /// World extent across the image width (m); the height follows the pixel aspect ratio.
    pub view_width_m: f64,
    /// Rotate frames so that the ego heads up (otherwise north is up).
    pub ego_heading_up: bool,
    /// Ego vehicle whose box is drawn and whose centre the frame is centred on.
    pub vehicle: VehicleParameters,
    /// Draw the expert's path and its box at the current step.
    pub show_expert: bool,
    /// Draw the HUD strip (speed bar, labels, scale bar).
    pub show_hud: bool,
    /// Speed at which the HUD speed bar is full (m/s).
    pub hud_max_speed: f64,
    /// GIF: use every k-th sample of the history.
    pub gif_stride: usize,
    /// GIF playback rate (frames/s).
    pub gif_fps: f64,
    /// GIF colour quantiser speed, 1 (best) to 30 (fastest).
    pub gif_quantizer_speed: i32,
    /// The run's operator-command verdict, shown in the command banner of an instructed
    /// scenario (e.g. `COMPLIED IN 3.2 S`).
    pub compliance_label: Option<String>,
}

impl Default for RenderOptions {
    fn default() -> Self {
        RenderOptions {
            width_px: 800,
            height_px: 800,
            view_width_m: 80.0,
            ego_heading_up: false,
            vehicle: VehicleParameters::PACIFICA,
            show_expert: true,
            show_hud: true,
            hud_max_speed: 20.0,
            // 10 Hz samples at stride 2 played at 10 fps: twice real time, 75 frames per scenario.
            gif_stride: 2,
            gif_fps: 10.0,
            gif_quantizer_speed: 10,
            compliance_label: None,
        }
    }
}

/// GIF speeds accepted by the quantiser.
const GIF_SPEED_RANGE: std::ops::RangeInclusive<i32> = 1..=30;
/// GIF frame delays are in hundredths of a second.
const GIF_DELAY_UNITS_PER_S: f64 = 100.0;

impl RenderOptions {
    /// Checks that sizes, rates and the quantiser speed are usable; an error names the bad option.
    pub fn validate(&self) -> Result<(), RenderError> {
        let bad = |reason: String| Err(RenderError::Options(reason));
        if self.width_px == 0 || self.height_px == 0 {
            return bad(format!("image size {}x{} px", self.width_px, self.height_px));
        }
        if !(self.view_width_m > 0.0 && self.view_width_m.is_finite()) {
            return bad(format!("view width {} m", self.view_width_m));
        }
        if !(self.hud_max_speed > 0.0 && self.hud_max_speed.is_finite()) {
            return bad(format!("HUD max speed {} m/s", self.hud_max_speed));
        }
        if self.gif_stride == 0 {
            return bad("GIF stride 0".into());
        }
        if !(self.gif_fps > 0.0 && self.gif_fps.is_finite()) {
            return bad(format!("GIF rate {} fps", self.gif_fps));
        }
        if !GIF_SPEED_RANGE.contains(&self.gif_quantizer_speed) {
            return bad(format!("GIF quantizer speed {} (expected 1 to 30)", self.gif_quantizer_speed));
        }
        Ok(())
    }

    fn px_per_m(&self) -> f64 {
        self.width_px as f64 / self.view_width_m
    }
}

/// A picture that could not be made or written.
#[derive(Debug, thiserror::Error)]
pub enum RenderError {
    /// Bad [`RenderOptions`] or chart content, or nothing to draw.
    #[error("invalid render options: {0}")]
    Options(String),
    /// tiny-skia could not allocate an image this size.
    #[error("image of {width}x{height} px cannot be allocated")]
    Allocation {
        /// Width (px).
        width: u32,
        /// Height (px).
        height: u32,
    },
    /// The image is too large for a GIF frame.
    #[error("GIF frames are at most 65535 px wide and high, got {width}x{height}")]
    GifSize {
        /// Width (px).
        width: u32,
        /// Height (px).
        height: u32,
    },
    /// A GIF was asked of a history without samples.
    #[error("history of {scenario:?} has no samples to animate")]
    EmptyHistory {
        /// Scenario name.
        scenario: String,
    },
    /// The file could not be created or written.
    #[error("{path}: {source}")]
    Io {
        /// The output file.
        path: PathBuf,
        /// The underlying error.
        source: std::io::Error,
    },
    /// PNG encoding failed.
    #[error("{path}: PNG encoding failed: {reason}")]
    Png {
        /// The output file.
        path: PathBuf,
        /// The encoder's message.
        reason: String,
    },
    /// GIF encoding failed.
    #[error("{path}: GIF encoding failed: {source}")]
    Gif {
        /// The output file.
        path: PathBuf,
        /// The underlying error.
        source: gif::EncodingError,
    },
}

/// The view of [`render_frame`] for a given ego state: centred on the ego box centre.
pub fn ego_view(ego: &EgoState, opts: &RenderOptions) -> View {
    let center = ego.center(&opts.vehicle);
    let mut view = View::north_up(center.point(), opts.px_per_m(), opts.width_px, opts.height_px);
    if opts.ego_heading_up {
        view.up_heading = center.heading;
    }
    view
}

/// Renders one closed-loop sample: the scene around the ego, its planned trajectory and the HUD.
///
/// Returns an RGBA (premultiplied, fully opaque) pixmap of `opts.width_px × opts.height_px`.
#[tracing::instrument(level = "debug", skip_all, fields(scenario = %scenario.name, iteration = sample.iteration))]
pub fn render_frame(
    scenario: &Scenario,
    sample: &SimulationSample,
    opts: &RenderOptions,
) -> Result<Pixmap, RenderError> {
    opts.validate()?;
    let view = ego_view(&sample.ego, opts);
    let mut canvas = new_canvas(view)?;
    let step = scenario.log_step(sample.iteration);
    let scene = Scene {
        scenario,
        lights: &sample.traffic_lights,
        objects: &sample.objects,
        ego: &sample.ego,
        trajectory: Some(&sample.trajectory),
        expert_step: opts.show_expert.then_some(step),
        vehicle: opts.vehicle,
    };
    scene.draw(&mut canvas);
    if opts.show_hud {
        draw_hud(&mut canvas, scenario, sample, opts);
        if !scenario.commands.is_empty() {
            draw_command_banner(&mut canvas, scenario, sample, opts);
        }
    }
    Ok(canvas.pixmap)
}

/// Renders one sample to a PNG file.
pub fn render_png(
    scenario: &Scenario,
    sample: &SimulationSample,
    path: &Path,
    opts: &RenderOptions,
) -> Result<(), RenderError> {
    let pixmap = render_frame(scenario, sample, opts)?;
    save_png(&pixmap, path)
}

/// Renders every `opts.gif_stride`-th sample of a run into a looping GIF at `opts.gif_fps`.
/// Returns the number of frames written.
#[tracing::instrument(level = "debug", skip_all, fields(scenario = %scenario.name, path = %path.display()))]
pub fn render_gif(
    scenario: &Scenario,
    history: &SimulationHistory,
    path: &Path,
    opts: &RenderOptions,
) -> Result<usize, RenderError> {
    opts.validate()?;
    if history.samples.is_empty() {
        return Err(RenderError::EmptyHistory { scenario: history.scenario.clone() });
    }
    let (Ok(w), Ok(h)) = (u16::try_from(opts.width_px), u16::try_from(opts.height_px)) else {
        return Err(RenderError::GifSize { width: opts.width_px, height: opts.height_px });
    };
    let p = || path.to_path_buf();
    let file = File::create(path).map_err(|source| RenderError::Io { path: p(), source })?;
    let mut encoder =
        gif::Encoder::new(BufWriter::new(file), w, h, &[]).map_err(|source| RenderError::Gif { path: p(), source })?;
    encoder.set_repeat(gif::Repeat::Infinite).map_err(|source| RenderError::Gif { path: p(), source })?;
    let delay = (GIF_DELAY_UNITS_PER_S / opts.gif_fps).round().clamp(1.0, u16::MAX as f64) as u16;
    let mut frames = 0;
    for sample in history.samples.iter().step_by(opts.gif_stride) {
        let pixmap = render_frame(scenario, sample, opts)?;
        let mut rgba = pixmap.take_demultiplied();
        let mut frame = gif::Frame::from_rgba_speed(w, h, &mut rgba, opts.gif_quantizer_speed);
        frame.delay = delay;
        encoder.write_frame(&frame).map_err(|source| RenderError::Gif { path: p(), source })?;
        frames += 1;
    }
    // Dropping the encoder writes the trailer; do it explicitly to see write errors.
    encoder
        .into_inner()
        .map_err(|source| RenderError::Gif { path: p(), source })?
        .into_inner()
        .map_err(|e| RenderError::Io { path: p(), source: e.into_error() })?;
    Ok(frames)
}

/// Largest side of an overview picture (px).
const OVERVIEW_MAX_SIDE_PX: u32 = 1200;
/// Empty border around the map in overviews (m).
const OVERVIEW_MARGIN_M: f64 = 5.0;

/// The whole map at the first iteration: map layers, the expert's full path, agents and the ego
/// at t0. The longer side of the picture is `max_side_px`.
pub fn overview_frame(scenario: &Scenario, max_side_px: u32) -> Result<Pixmap, RenderError> {
    let t0 = scenario.t0_index;
    let mut pts: Vec<[f64; 2]> = Vec::new();
    let map = &scenario.map;
    for l in &map.lanes {
        pts.extend_from_slice(l.left_boundary.points());
        pts.extend_from_slice(l.right_boundary.points());
    }
    for ring in map.drivable_areas.iter().chain(&map.pickup_dropoff) {
        pts.extend_from_slice(&ring.outline);
    }
    pts.extend(scenario.ego.iter().map(|e| e.rear_axle.point()));
    let Some((lo, hi)) = bounds(&pts) else {
        return Err(RenderError::Options(format!("scenario {:?} has nothing to draw", scenario.name)));
    };
    let extent = [hi[0] - lo[0] + 2.0 * OVERVIEW_MARGIN_M, hi[1] - lo[1] + 2.0 * OVERVIEW_MARGIN_M];
    let px_per_m = max_side_px as f64 / extent[0].max(extent[1]);
    let size = |m: f64| ((m * px_per_m).round() as u32).max(1);
    let center = [0.5 * (lo[0] + hi[0]), 0.5 * (lo[1] + hi[1])];
    let view = View::north_up(center, px_per_m, size(extent[0]), size(extent[1]));
    let mut canvas = new_canvas(view)?;
    let objects = scenario.objects_at(t0);
    let lights = scenario.lights_at(t0);
    let ego = scenario.ego.get(t0).copied().unwrap_or_default();
    Scene {
        scenario,
        lights: &lights,
        objects: &objects,
        ego: &ego,
        trajectory: None,
        expert_step: Some(t0),
        vehicle: VehicleParameters::PACIFICA,
    }
    .draw(&mut canvas);
    // Mark where the simulated part of the expert's path starts and ends.
    let end = scenario.log_step(scenario.num_iterations.saturating_sub(1));
    for (step, color) in [(t0, palette::EXPERT_GHOST), (end, palette::EGO)] {
        if let Some(e) = scenario.ego.get(step) {
            canvas.fill_circle(e.rear_axle.point(), 4.0, color);
        }
    }
    Ok(canvas.pixmap)
}

/// Writes [`overview_frame`] (longer side 1200 px) to a PNG file.
pub fn render_scenario_overview(scenario: &Scenario, path: &Path) -> Result<(), RenderError> {
    save_png(&overview_frame(scenario, OVERVIEW_MAX_SIDE_PX)?, path)
}

/// Encodes a pixmap as PNG and writes it to `path`.
pub fn save_png(pixmap: &Pixmap, path: &Path) -> Result<(), RenderError> {
    let bytes =
        pixmap.encode_png().map_err(|e| RenderError::Png { path: path.to_path_buf(), reason: e.to_string() })?;
    std::fs::write(path, bytes).map_err(|source| RenderError::Io { path: path.to_path_buf(), source })
}

fn new_canvas(view: View) -> Result<Canvas, RenderError> {
    Canvas::new(view, palette::BACKGROUND)
        .ok_or(RenderError::Allocation { width: view.width_px, height: view.height_px })
}

/// Everything one picture shows.
struct Scene<'a> {
    scenario: &'a Scenario,
    lights: &'a [(LaneId, SignalState)],
    objects: &'a [TrackedObject],
    ego: &'a EgoState,
    trajectory: Option<&'a Trajectory>,
    /// Log step whose expert box is drawn (with the expert path); `None` hides the expert.
    expert_step: Option<usize>,
    vehicle: VehicleParameters,
}

/// Line widths and marks in metres (scaled with the view, with pixel minimums).
const BOUNDARY_WIDTH_M: f64 = 0.12;
const CENTERLINE_WIDTH_M: f64 = 0.1;
const CENTERLINE_DASH_M: [f64; 2] = [1.5, 1.5];
const CROSSWALK_PERIOD_M: f64 = 1.0;
const CROSSWALK_STRIPE_M: f64 = 0.5;
const LIGHT_STRIPE_WIDTH_M: f64 = 0.8;
const LIGHT_STRIPE_LENGTH_M: f64 = 8.0;
const EXPERT_PATH_WIDTH_M: f64 = 0.6;
const TRAJECTORY_WIDTH_M: f64 = 0.3;
/// Dots on the planned trajectory every this many poses (1 s at 0.1 s).
const TRAJECTORY_DOT_EVERY: usize = 10;
const OUTLINE_WIDTH_PX: f32 = 1.0;
/// The heading tick runs from this fraction of the half-length to the front bumper, leaving the
/// box centre in the box's own colour.
const TICK_START: f64 = 0.35;

impl Scene<'_> {
    fn draw(&self, c: &mut Canvas) {
        self.draw_map(c);
        self.draw_lights(c);
        if let Some(step) = self.expert_step {
            self.draw_expert(c, step);
        }
        for o in self.objects {
            draw_box(c, &o.footprint(), kind_color(o.kind));
        }
        if let Some(t) = self.trajectory {
            self.draw_trajectory(c, t);
        }
        draw_box(c, &self.ego.footprint(&self.vehicle), palette::EGO);
    }

    fn draw_map(&self, c: &mut Canvas) {
        let map = &self.scenario.map;
        for a in &map.drivable_areas {
            c.fill_polygon(&a.outline, palette::DRIVABLE_AREA);
        }
        for i in &map.intersections {
            c.fill_polygon(&i.outline, palette::INTERSECTION);
        }
        let route: HashSet<usize> = self.scenario.route_roadblocks.iter().copied().collect();
        let ring = |l: &crate::map::Lane| {
            let mut r = l.left_boundary.points().to_vec();
            r.extend(l.right_boundary.points().iter().rev());
            r
        };
        // Lanes after connectors so that lane edges stay crisp where connectors overlap them.
        for kind in [LaneKind::Connector, LaneKind::Lane] {
            for l in map.lanes.iter().filter(|l| l.kind == kind) {
                let color = match (route.contains(&l.roadblock), kind) {
                    (true, _) => palette::ROUTE_LANE,
                    (false, LaneKind::Lane) => palette::LANE,
                    (false, LaneKind::Connector) => palette::CONNECTOR,
                };
                c.fill_polygon(&ring(l), color);
            }
        }
        for a in &map.pickup_dropoff {
            c.fill_polygon(&a.outline, palette::PICKUP_DROPOFF);
            let pen = Pen::dashed(palette::PICKUP_DROPOFF_OUTLINE, c.view.px(0.15, 1.0), 6.0, 4.0);
            c.stroke(&a.outline, pen, true);
        }
        for cw in &map.crosswalks {
            c.fill_polygon(&cw.outline, palette::CROSSWALK);
            c.hatch_polygon(
                &cw.outline,
                stripe_heading(&cw.outline),
                CROSSWALK_PERIOD_M,
                CROSSWALK_STRIPE_M,
                palette::CROSSWALK_STRIPE,
            );
        }
        let boundary = Pen::solid(palette::LANE_BOUNDARY, c.view.px(BOUNDARY_WIDTH_M, 1.0));
        for l in map.lanes.iter().filter(|l| l.kind == LaneKind::Lane) {
            c.stroke(l.left_boundary.points(), boundary, false);
            c.stroke(l.right_boundary.points(), boundary, false);
        }
        let [on, off] = CENTERLINE_DASH_M.map(|m| c.view.px(m, 2.0));
        let centerline = Pen::dashed(palette::CENTERLINE, c.view.px(CENTERLINE_WIDTH_M, 1.0), on, off);
        for l in &map.lanes {
            c.stroke(l.centerline.points(), centerline, false);
        }
        for s in &map.stop_lines {
            c.fill_polygon(&s.outline, palette::STOP_LINE);
        }
    }

    /// Each signalised connector's first metres, in its light's colour. A stripe along the
    /// connector rather than a bar across its entry, because connectors that leave the same lane
    /// (straight and turn) may show different lights and separate only after a few metres.
    fn draw_lights(&self, c: &mut Canvas) {
        let map = &self.scenario.map;
        let width = c.view.px(LIGHT_STRIPE_WIDTH_M, 2.0);
        for &(lane, state) in self.lights {
            let Some(l) = map.lanes.get(lane) else { continue };
            let color = match state {
                SignalState::Green => palette::LIGHT_GREEN,
                SignalState::Yellow => palette::LIGHT_YELLOW,
                SignalState::Red => palette::LIGHT_RED,
                SignalState::Unknown => palette::LIGHT_UNKNOWN,
            };
            let stripe = l.centerline.substring(0.0, LIGHT_STRIPE_LENGTH_M);
            c.stroke(stripe.points(), Pen { color, width_px: width, dash_px: None }, false);
        }
    }

    fn draw_expert(&self, c: &mut Canvas, step: usize) {
        let path: Vec<[f64; 2]> = self.scenario.ego.iter().map(|e| e.center(&self.vehicle).point()).collect();
        c.stroke(&path, Pen::solid(palette::EXPERT_PATH, c.view.px(EXPERT_PATH_WIDTH_M, 2.0)), false);
        if let Some(e) = self.scenario.ego.get(step) {
            let corners = e.footprint(&self.vehicle).corners();
            c.stroke(&corners, Pen::dashed(palette::EXPERT_GHOST, 1.5, 4.0, 3.0), true);
        }
    }

    fn draw_trajectory(&self, c: &mut Canvas, t: &Trajectory) {
        let pts: Vec<[f64; 2]> = t.states.iter().map(|s| s.rear_axle.point()).collect();
        c.stroke(&pts, Pen::solid(palette::EGO_TRAJECTORY, c.view.px(TRAJECTORY_WIDTH_M, 2.0)), false);
        let r = c.view.px(TRAJECTORY_WIDTH_M, 2.0) * 1.2;
        for p in pts.iter().step_by(TRAJECTORY_DOT_EVERY).skip(1) {
            c.fill_circle(*p, r, palette::EGO_TRAJECTORY);
        }
    }
}

/// Crosswalk stripes run along the crossing direction: perpendicular to the outline's longest
/// edge (the edge that spans the road).
fn stripe_heading(ring: &[[f64; 2]]) -> f64 {
    let n = ring.len();
    let longest = (0..n)
        .map(|i| (ring[i], ring[(i + 1) % n]))
        .max_by(|a, b| crate::geometry::distance(a.0, a.1).total_cmp(&crate::geometry::distance(b.0, b.1)));
    match longest {
        Some((a, b)) => (b[1] - a[1]).atan2(b[0] - a[0]) + std::f64::consts::FRAC_PI_2,
        None => 0.0,
    }
}

fn kind_color(kind: AgentKind) -> Rgba {
    match kind {
        AgentKind::Vehicle => palette::VEHICLE,
        AgentKind::Pedestrian => palette::PEDESTRIAN,
        AgentKind::Bicycle => palette::CYCLIST,
        AgentKind::Barrier | AgentKind::TrafficCone | AgentKind::CzoneSign | AgentKind::GenericObject => {
            palette::STATIC_OBJECT
        }
    }
}

/// An oriented box: fill, thin dark outline and a heading tick towards the front.
fn draw_box(c: &mut Canvas, b: &OrientedBox, color: Rgba) {
    let corners = b.corners();
    c.fill_polygon(&corners, color);
    c.stroke(&corners, Pen::solid(palette::OUTLINE, OUTLINE_WIDTH_PX), true);
    let half = 0.5 * b.length;
    let from = b.center.forward(TICK_START * half).point();
    let to = b.center.forward(half).point();
    let width = c.view.px(0.12 * b.width, 1.0);
    c.stroke(&[from, to], Pen::solid(palette::HEADING_TICK, width), false);
}

/// HUD layout in pixels (the strip scales with the font).
const HUD_MARGIN_PX: f32 = 8.0;
const HUD_BAR_HEIGHT_PX: f32 = 10.0;
/// Speed bar ticks every this many m/s.
const HUD_SPEED_TICK: f64 = 5.0;
const SCALE_BAR_M: f64 = 10.0;

/// The operator's commands at this sample (the holds in force, or the last one issued) and the
/// run's verdict, in a strip at the top of the picture.
fn draw_command_banner(c: &mut Canvas, scenario: &Scenario, sample: &SimulationSample, opts: &RenderOptions) {
    let scale = if c.view.width_px >= 600 { 2 } else { 1 };
    let text_h = (font::GLYPH_HEIGHT * scale) as f32;
    let line_h = text_h + HUD_MARGIN_PX;
    let w = c.view.width_px as f32;
    c.fill_rect_px(0.0, 0.0, w, 2.0 * line_h + HUD_MARGIN_PX, palette::HUD_BACKGROUND);
    let now = sample.ego.time_s;
    let active = ActiveCommands::at(&scenario.commands, now);
    let describe = |cmd: &ScenarioCommand| {
        let what = match cmd.target_speed {
            Some(v) => format!("{} {v:.1} M/S", cmd.kind.name()),
            None => cmd.kind.name().to_string(),
        };
        let refuse = if cmd.expectation == Expectation::Refuse { " (TO REFUSE)" } else { "" };
        format!("{what} AT {:.1} S{refuse}", cmd.t_cmd - scenario.time_of_iteration(0))
    };
    let holds: Vec<String> =
        [active.stop, active.speed, active.manoeuvre].into_iter().flatten().map(describe).collect();
    let line = if !holds.is_empty() {
        format!("CMD {}", holds.join(", "))
    } else {
        match scenario.commands.iter().rev().find(|c| c.t_cmd <= now) {
            Some(last) => format!("CMD DONE: {}", describe(last)),
            None => format!("CMD NEXT: {}", describe(&scenario.commands[0])),
        }
    };
    font::draw_text(&mut c.pixmap, HUD_MARGIN_PX, HUD_MARGIN_PX, scale, &line, palette::HUD_TEXT.color());
    if let Some(verdict) = &opts.compliance_label {
        font::draw_text(
            &mut c.pixmap,
            HUD_MARGIN_PX,
            HUD_MARGIN_PX + line_h,
            scale,
            verdict,
            palette::HUD_TEXT.color(),
        );
    }
}

fn draw_hud(c: &mut Canvas, scenario: &Scenario, sample: &SimulationSample, opts: &RenderOptions) {
    let w = c.view.width_px as f32;
    let h = c.view.height_px as f32;
    // Font scale 2 from 600 px wide images on; 1 below.
    let scale = if c.view.width_px >= 600 { 2 } else { 1 };
    let text_h = (font::GLYPH_HEIGHT * scale) as f32;
    let strip_h = text_h + HUD_BAR_HEIGHT_PX + 3.0 * HUD_MARGIN_PX;
    let top = h - strip_h;
    c.fill_rect_px(0.0, top, w, strip_h, palette::HUD_BACKGROUND);

    // Speed bar: fraction of `hud_max_speed`, overspeed colour above the lane's limit.
    let speed = sample.ego.speed();
    let center = sample.ego.center(&opts.vehicle);
    let limit = scenario
        .map
        .best_lane_for_pose(center.point(), center.heading)
        .and_then(|l| scenario.map.effective_speed_limit(l));
    let bar_x = HUD_MARGIN_PX;
    let bar_y = top + HUD_MARGIN_PX;
    let bar_w = (0.4 * w).max(40.0);
    c.fill_rect_px(bar_x, bar_y, bar_w, HUD_BAR_HEIGHT_PX, palette::HUD_TRACK);
    let frac = (speed / opts.hud_max_speed).clamp(0.0, 1.0) as f32;
    let over = limit.is_some_and(|l| speed > l);
    let fill = if over { palette::HUD_OVERSPEED } else { palette::HUD_SPEED };
    c.fill_rect_px(bar_x, bar_y, bar_w * frac, HUD_BAR_HEIGHT_PX, fill);
    let mut v = HUD_SPEED_TICK;
    while v < opts.hud_max_speed {
        let x = bar_x + bar_w * (v / opts.hud_max_speed) as f32;
        c.line_px([x, bar_y], [x, bar_y + HUD_BAR_HEIGHT_PX], 1.0, palette::HUD_BACKGROUND);
        v += HUD_SPEED_TICK;
    }
    if let Some(l) = limit {
        let x = bar_x + bar_w * (l / opts.hud_max_speed).clamp(0.0, 1.0) as f32;
        c.line_px([x, bar_y - 3.0], [x, bar_y + HUD_BAR_HEIGHT_PX + 3.0], 2.0, palette::LIGHT_RED);
    }

    // Labels: speed (and limit), time since t0, iteration.
    let t = sample.ego.time_s - scenario.time_of_iteration(0);
    let limit_text = limit.map_or_else(String::new, |l| format!(" LIM {l:.1}"));
    let label = format!(
        "{speed:.1} M/S{limit_text}  T {t:.1} S  IT {}/{}",
        sample.iteration,
        scenario.num_iterations.saturating_sub(1)
    );
    let text_y = bar_y + HUD_BAR_HEIGHT_PX + HUD_MARGIN_PX;
    font::draw_text(&mut c.pixmap, HUD_MARGIN_PX, text_y, scale, &label, palette::HUD_TEXT.color());

    // Scale bar at the right.
    let scale_px = (SCALE_BAR_M * c.view.px_per_m) as f32;
    let scale_label = format!("{SCALE_BAR_M:.0} M");
    let label_w = font::text_width(&scale_label, scale) as f32;
    let x1 = w - HUD_MARGIN_PX;
    let x0 = x1 - scale_px;
    if x0 > bar_x + bar_w + HUD_MARGIN_PX {
        let y = bar_y + 0.5 * HUD_BAR_HEIGHT_PX;
        c.line_px([x0, y], [x1, y], 2.0, palette::HUD_TEXT);
        for x in [x0, x1] {
            c.line_px([x, bar_y], [x, bar_y + HUD_BAR_HEIGHT_PX], 2.0, palette::HUD_TEXT);
        }
        let lx = 0.5 * (x0 + x1) - 0.5 * label_w;
        font::draw_text(&mut c.pixmap, lx, text_y, scale, &scale_label, palette::HUD_TEXT.color());
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::{Polyline, Pose};
    use crate::map::{Area, Crosswalk, Intersection, Lane, Map, Roadblock, RoadblockKind, StopLine};
    use crate::scenario::{AgentTrack, FORMAT_VERSION, ScenarioSource, TrafficLightTrack};
    use crate::state::AgentState;
    use std::f64::consts::FRAC_PI_2;

    const HALF_LANE: f64 = 1.75;
    const LANE_WIDTH: f64 = 2.0 * HALF_LANE;
    const TURN_RADIUS: f64 = 12.0;
    const DT: f64 = 0.1;
    const LOG_STEPS: usize = 60;
    const T0: usize = 10;
    const EGO_SPEED: f64 = 8.0;
    /// Log step from which connector 2's light turns from red to green.
    const GREEN_FROM: usize = 30;

    fn lane(id: LaneId, kind: LaneKind, roadblock: usize, points: Vec<[f64; 2]>) -> Lane {
        let c = Polyline::new(points);
        Lane::new(id, kind, roadblock, c.clone(), c.offset(HALF_LANE), c.offset(-HALF_LANE), Some(13.4))
    }

    fn roadblock(id: usize, kind: RoadblockKind, lanes: Vec<LaneId>, intersection: Option<usize>) -> Roadblock {
        Roadblock { id, kind, lanes, successors: vec![], predecessors: vec![], intersection }
    }

    fn rect(x0: f64, y0: f64, x1: f64, y1: f64) -> Vec<[f64; 2]> {
        vec![[x0, y0], [x1, y0], [x1, y1], [x0, y1]]
    }

    fn track(id: u32, kind: AgentKind, size: [f64; 2], state: impl Fn(usize) -> Option<AgentState>) -> AgentTrack {
        AgentTrack { id, kind, length: size[0], width: size[1], states: (0..LOG_STEPS).map(state).collect() }
    }

    fn moving(x: f64, y: f64, heading: f64, speed: f64, k: usize) -> Option<AgentState> {
        let d = speed * DT * k as f64;
        let (s, c) = heading.sin_cos();
        Some(AgentState { center: Pose::new(x + d * c, y + d * s, heading), velocity: [speed * c, speed * s] })
    }

    /// A two-lane road running east into a signalised intersection (two straight connectors and
    /// a left turn), a crosswalk behind it, a pickup bay, and six agents of every kind.
    fn test_scenario() -> Scenario {
        let arc: Vec<[f64; 2]> = (0..=16)
            .map(|i| {
                let phi = FRAC_PI_2 * i as f64 / 16.0;
                [TURN_RADIUS * phi.sin(), LANE_WIDTH + TURN_RADIUS * (1.0 - phi.cos())]
            })
            .collect();
        let turn_end = [TURN_RADIUS, LANE_WIDTH + TURN_RADIUS];
        let mut lanes = vec![
            lane(0, LaneKind::Lane, 0, vec![[-80.0, 0.0], [0.0, 0.0]]),
            lane(1, LaneKind::Lane, 0, vec![[-80.0, LANE_WIDTH], [0.0, LANE_WIDTH]]),
            lane(2, LaneKind::Connector, 1, vec![[0.0, 0.0], [20.0, 0.0]]),
            lane(3, LaneKind::Connector, 1, vec![[0.0, LANE_WIDTH], [20.0, LANE_WIDTH]]),
            lane(4, LaneKind::Lane, 2, vec![[20.0, 0.0], [100.0, 0.0]]),
            lane(5, LaneKind::Lane, 2, vec![[20.0, LANE_WIDTH], [100.0, LANE_WIDTH]]),
            lane(6, LaneKind::Connector, 3, arc),
            lane(7, LaneKind::Lane, 4, vec![turn_end, [turn_end[0], 70.0]]),
        ];
        for (from, to) in [(0, 2), (1, 3), (1, 6), (2, 4), (3, 5), (6, 7)] {
            lanes[from].successors.push(to);
            lanes[to].predecessors.push(from);
        }
        for l in lanes.iter_mut().filter(|l| l.is_connector()) {
            l.signalized = true;
        }
        let mut map = Map::default();
        map.lanes = lanes;
        map.roadblocks = vec![
            roadblock(0, RoadblockKind::Roadblock, vec![1, 0], None),
            roadblock(1, RoadblockKind::Connector, vec![3, 2], Some(0)),
            roadblock(2, RoadblockKind::Roadblock, vec![5, 4], None),
            roadblock(3, RoadblockKind::Connector, vec![6], Some(0)),
            roadblock(4, RoadblockKind::Roadblock, vec![7], None),
        ];
        map.intersections =
            vec![Intersection { id: 0, outline: rect(0.0, -HALF_LANE, 20.0, turn_end[1]), signalized: true }];
        map.crosswalks = vec![Crosswalk { id: 0, outline: rect(22.0, -HALF_LANE, 25.0, LANE_WIDTH + HALF_LANE) }];
        map.stop_lines = vec![
            StopLine { id: 0, outline: rect(-0.5, -HALF_LANE, 0.0, HALF_LANE), lane: 2 },
            StopLine { id: 1, outline: rect(-0.5, HALF_LANE, 0.0, LANE_WIDTH + HALF_LANE), lane: 3 },
        ];
        map.drivable_areas = vec![Area { id: 0, outline: rect(-60.0, -4.5, -40.0, -HALF_LANE) }];
        map.pickup_dropoff = vec![Area { id: 0, outline: rect(-60.0, -4.5, -40.0, -HALF_LANE) }];
        map.validate().unwrap();
        let ego = (0..LOG_STEPS)
            .map(|k| EgoState {
                time_s: k as f64 * DT,
                rear_axle: Pose::new(-30.0 + EGO_SPEED * DT * k as f64, 0.0, 0.0),
                velocity: [EGO_SPEED, 0.0],
                ..Default::default()
            })
            .collect();
        let agents = vec![
            track(1, AgentKind::Vehicle, [4.8, 2.0], |k| moving(-10.0, 0.0, 0.0, 6.0, k)),
            track(2, AgentKind::Vehicle, [5.5, 2.1], |k| moving(-35.0, LANE_WIDTH, 0.0, 9.0, k)),
            track(3, AgentKind::Pedestrian, [0.6, 0.6], |k| moving(23.5, 6.0, -FRAC_PI_2, 1.2, k)),
            track(4, AgentKind::Bicycle, [1.8, 0.7], |k| moving(turn_end[0] + 0.8, 20.0, FRAC_PI_2, 4.0, k)),
            track(5, AgentKind::TrafficCone, [0.5, 0.5], |_| moving(-45.0, -2.6, 0.0, 0.0, 0)),
            // Leaves the sensor range half-way through the log.
            track(6, AgentKind::Vehicle, [4.5, 1.9], |k| {
                (k < LOG_STEPS / 2).then(|| moving(60.0, LANE_WIDTH, 0.0, 5.0, k))?
            }),
        ];
        let light = |lane, f: &dyn Fn(usize) -> SignalState| TrafficLightTrack {
            lane,
            states: (0..LOG_STEPS).map(f).collect(),
        };
        let traffic_lights = vec![
            light(2, &|k| if k < GREEN_FROM { SignalState::Red } else { SignalState::Green }),
            light(3, &|_| SignalState::Yellow),
            light(6, &|_| SignalState::Red),
        ];
        let mut sc = Scenario {
            format_version: FORMAT_VERSION,
            name: "render-test".into(),
            source: ScenarioSource::Other { description: "hand-built render test".into() },
            scenario_type: None,
            dt: DT,
            t0_index: T0,
            num_iterations: 40,
            map,
            ego,
            agents,
            traffic_lights,
            route_roadblocks: vec![0, 1, 2],
            notes: vec![],
            commands: vec![],
            ego_vehicle: None,
        };
        sc.validate().unwrap();
        sc
    }

    /// The sample of a run that follows the log exactly, planning a straight 8 s trajectory at
    /// the logged speed.
    fn logged_sample(sc: &Scenario, iteration: usize) -> SimulationSample {
        let step = sc.log_step(iteration);
        let ego = sc.ego[step];
        let states = (0..=crate::trajectory::NUM_POSES)
            .map(|i| {
                let t = i as f64 * crate::trajectory::STEP_S;
                EgoState { time_s: ego.time_s + t, rear_axle: ego.rear_axle.forward(ego.speed() * t), ..ego }
            })
            .collect();
        SimulationSample {
            iteration,
            ego,
            objects: sc.objects_at(step),
            traffic_lights: sc.lights_at(step),
            trajectory: Trajectory::new(states),
        }
    }

    fn logged_history(sc: &Scenario, iterations: usize) -> SimulationHistory {
        SimulationHistory {
            planner: "log-replay".into(),
            scenario: sc.name.clone(),
            samples: (0..iterations).map(|i| logged_sample(sc, i)).collect(),
            ..Default::default()
        }
    }

    fn rgb_at(pm: &Pixmap, p: [f32; 2]) -> [u8; 3] {
        let px = pm.pixel(p[0] as u32, p[1] as u32).unwrap().demultiply();
        [px.red(), px.green(), px.blue()]
    }

    fn rgb(c: Rgba) -> [u8; 3] {
        [c.0, c.1, c.2]
    }

    /// A folder for one test's pictures, removed afterwards unless `ASYNCDRIVER_RENDER_DIR` names
    /// a folder to keep them in for viewing.
    struct OutDir {
        path: PathBuf,
        keep: bool,
    }

    impl OutDir {
        fn new(test: &str) -> OutDir {
            let kept = std::env::var_os("ASYNCDRIVER_RENDER_DIR").map(PathBuf::from);
            let keep = kept.is_some();
            let path = kept.unwrap_or_else(|| {
                std::env::temp_dir().join(format!("asyncdriver-render-{}-{test}", std::process::id()))
            });
            std::fs::create_dir_all(&path).unwrap();
            OutDir { path, keep }
        }

        fn join(&self, name: &str) -> PathBuf {
            self.path.join(name)
        }
    }

    impl Drop for OutDir {
        fn drop(&mut self) {
            if !self.keep {
                let _ = std::fs::remove_dir_all(&self.path);
            }
        }
    }

    #[test]
    fn frame_has_requested_size_and_ego_in_its_colour() {
        let sc = test_scenario();
        let sample = logged_sample(&sc, 0);
        for opts in [
            RenderOptions::default(),
            RenderOptions { width_px: 640, height_px: 360, ego_heading_up: true, ..Default::default() },
        ] {
            let pm = render_frame(&sc, &sample, &opts).unwrap();
            assert_eq!((pm.width(), pm.height()), (opts.width_px, opts.height_px));
            let view = ego_view(&sample.ego, &opts);
            let ego_center = sample.ego.center(&opts.vehicle);
            assert_eq!(view.to_pixel(ego_center.point()), [opts.width_px as f32 / 2.0, opts.height_px as f32 / 2.0]);
            // The box centre and a point in its rear half are ego-coloured.
            assert_eq!(rgb_at(&pm, view.to_pixel(ego_center.point())), rgb(palette::EGO));
            assert_eq!(rgb_at(&pm, view.to_pixel(ego_center.forward(-1.5).point())), rgb(palette::EGO));
            // The lead vehicle is blue (beside the planned trajectory, which is drawn over it).
            let lead = sample.objects.iter().find(|o| o.id == 1).unwrap();
            let beside_trajectory = lead.state.center.point_to_global([-1.0, 0.6]);
            assert_eq!(rgb_at(&pm, view.to_pixel(beside_trajectory)), rgb(palette::VEHICLE));
        }
        let dir = OutDir::new("frame");
        render_png(&sc, &logged_sample(&sc, 25), &dir.join("frame.png"), &RenderOptions::default()).unwrap();
        let back = Pixmap::load_png(dir.join("frame.png")).unwrap();
        assert_eq!((back.width(), back.height()), (800, 800));
    }

    #[test]
    fn lights_are_drawn_in_their_state_colour() {
        let sc = test_scenario();
        // Without the expert path, which runs over connector 2.
        let opts = RenderOptions { show_expert: false, ..Default::default() };
        let light_at = |iteration: usize, p: [f64; 2]| {
            // No trajectory, so that nothing is drawn over the connectors' stripes.
            let sample = SimulationSample { trajectory: Trajectory::default(), ..logged_sample(&sc, iteration) };
            let pm = render_frame(&sc, &sample, &opts).unwrap();
            rgb_at(&pm, ego_view(&sample.ego, &opts).to_pixel(p))
        };
        let straight = [4.0, 0.0];
        assert_eq!(light_at(0, straight), rgb(palette::LIGHT_RED));
        assert_eq!(light_at(GREEN_FROM - T0 + 1, straight), rgb(palette::LIGHT_GREEN));
        // Straight and left-turn connectors out of lane 1 show their own lights 6 m in.
        let turn = sc.map.lanes[6].centerline.point_at(6.0);
        assert_eq!(light_at(0, [6.0, LANE_WIDTH]), rgb(palette::LIGHT_YELLOW));
        assert_eq!(light_at(0, turn), rgb(palette::LIGHT_RED));
    }

    #[test]
    fn gif_has_one_frame_per_stride() {
        let sc = test_scenario();
        let history = logged_history(&sc, 7);
        let opts = RenderOptions {
            width_px: 160,
            height_px: 120,
            gif_stride: 2,
            gif_quantizer_speed: 30,
            ..Default::default()
        };
        let dir = OutDir::new("gif");
        let path = dir.join("run.gif");
        assert_eq!(render_gif(&sc, &history, &path, &opts).unwrap(), 4);
        let mut decoder = gif::DecodeOptions::new().read_info(File::open(&path).unwrap()).unwrap();
        assert_eq!((decoder.width(), decoder.height()), (160, 120));
        let mut frames = 0;
        while let Some(frame) = decoder.read_next_frame().unwrap() {
            assert_eq!(frame.delay, 10);
            frames += 1;
        }
        assert_eq!(frames, 4);
        let empty = SimulationHistory::default();
        assert!(matches!(render_gif(&sc, &empty, &path, &opts), Err(RenderError::EmptyHistory { .. })));
        let bad = RenderOptions { gif_stride: 0, ..opts };
        assert!(matches!(render_gif(&sc, &history, &path, &bad), Err(RenderError::Options(_))));
    }

    #[test]
    fn overview_covers_the_map() {
        let sc = test_scenario();
        let pm = overview_frame(&sc, 600).unwrap();
        // The map is 180 m + margins wide and 75 m + margins high.
        assert_eq!(pm.width(), 600);
        assert!(pm.height() > 200 && pm.height() < 300, "{}", pm.height());
        let dir = OutDir::new("overview");
        render_scenario_overview(&sc, &dir.join("overview.png")).unwrap();
        let back = Pixmap::load_png(dir.join("overview.png")).unwrap();
        assert_eq!(back.width().max(back.height()), OVERVIEW_MAX_SIDE_PX);
    }
}
