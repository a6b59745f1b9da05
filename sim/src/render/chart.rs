//! Category line charts as PNG (for sweeps such as score and LLM CPU time against the LLM's
//! interval): panels side by side, one x category per configuration, the bitmap font for every
//! label.
//!
//! Points of a series at consecutive categories are joined by a line unless a category is
//! marked `detached` (for example the event-triggered mode beside the fixed intervals), which
//! gets a marker only.

use super::canvas::{Canvas, Rgba, View};
use super::font::{GLYPH_HEIGHT, draw_text, text_width};
use super::{RenderError, save_png};
use std::path::Path;

/// One line of a panel.
#[derive(Debug, Clone)]
pub struct Series {
    /// Legend text (bitmap font: digits, upper-case letters, a few signs).
    pub label: String,
    /// One value per category (`None`: no point there).
    pub values: Vec<Option<f64>>,
    /// Line, marker and legend colour.
    pub color: Rgba,
}

/// One plot: a title, a y-axis label and its series.
#[derive(Debug, Clone)]
pub struct Panel {
    /// Title above the plot.
    pub title: String,
    /// Name of the y quantity, printed at the foot of the panel.
    pub y_label: String,
    /// Lines drawn, legend in this order.
    pub series: Vec<Series>,
}

/// A chart: categories shared by every panel.
#[derive(Debug, Clone)]
pub struct CategoryChart {
    /// x-axis categories, left to right.
    pub categories: Vec<String>,
    /// Per category: drawn as a marker, not joined to its neighbours.
    pub detached: Vec<bool>,
    /// Plots, drawn left to right.
    pub panels: Vec<Panel>,
}

const PANEL_W: u32 = 520;
const PANEL_H: u32 = 360;
const MARGIN_L: f32 = 70.0;
const MARGIN_R: f32 = 20.0;
const MARGIN_T: f32 = 40.0;
const MARGIN_B: f32 = 70.0;
const SCALE: u32 = 2;
const AXIS: Rgba = Rgba(40, 40, 40, 255);
const GRID: Rgba = Rgba(220, 220, 220, 255);
const BACKGROUND: Rgba = Rgba(255, 255, 255, 255);

/// "Nice" lower and upper bounds and a step for `lo..hi` with about five ticks.
fn nice_range(lo: f64, hi: f64) -> (f64, f64, f64) {
    let (lo, hi) = if (hi - lo).abs() < 1e-9 { (lo - 1.0, hi + 1.0) } else { (lo, hi) };
    let raw = (hi - lo) / 5.0;
    let mag = 10f64.powf(raw.log10().floor());
    let step = [1.0, 2.0, 2.5, 5.0, 10.0].iter().map(|m| m * mag).find(|s| *s >= raw).unwrap_or(10.0 * mag);
    ((lo / step).floor() * step, (hi / step).ceil() * step, step)
}

fn label(v: f64, step: f64) -> String {
    if step >= 1.0 {
        format!("{v:.0}")
    } else if step >= 0.1 {
        format!("{v:.1}")
    } else {
        format!("{v:.2}")
    }
}

impl CategoryChart {
    /// Checks that every series has one value per category.
    fn validate(&self) -> Result<(), RenderError> {
        let n = self.categories.len();
        if n == 0 || self.panels.is_empty() || self.detached.len() != n {
            return Err(RenderError::Options("a chart needs categories, panels and one detached flag each".into()));
        }
        for p in &self.panels {
            if let Some(s) = p.series.iter().find(|s| s.values.len() != n) {
                return Err(RenderError::Options(format!(
                    "series {:?} of panel {:?} has {} values for {n} categories",
                    s.label,
                    p.title,
                    s.values.len()
                )));
            }
        }
        Ok(())
    }

    /// Draws the chart (panels left to right).
    pub fn draw(&self) -> Result<tiny_skia::Pixmap, RenderError> {
        self.validate()?;
        let width = PANEL_W * self.panels.len() as u32;
        let view = View::north_up([0.0, 0.0], 1.0, width, PANEL_H);
        let mut canvas = Canvas::new(view, BACKGROUND).ok_or(RenderError::Allocation { width, height: PANEL_H })?;
        for (i, panel) in self.panels.iter().enumerate() {
            self.draw_panel(&mut canvas, panel, (i as u32 * PANEL_W) as f32);
        }
        Ok(canvas.pixmap)
    }

    /// Draws and writes the chart.
    pub fn write_png(&self, path: &Path) -> Result<(), RenderError> {
        save_png(&self.draw()?, path)
    }

    fn draw_panel(&self, canvas: &mut Canvas, panel: &Panel, x0: f32) {
        let values: Vec<f64> = panel.series.iter().flat_map(|s| s.values.iter().flatten().copied()).collect();
        let lo = values.iter().copied().fold(f64::INFINITY, f64::min);
        let hi = values.iter().copied().fold(f64::NEG_INFINITY, f64::max);
        let (lo, hi, step) = if values.is_empty() { (0.0, 1.0, 0.2) } else { nice_range(lo, hi) };
        let (left, right) = (x0 + MARGIN_L, x0 + PANEL_W as f32 - MARGIN_R);
        let (top, bottom) = (MARGIN_T, PANEL_H as f32 - MARGIN_B);
        let n = self.categories.len();
        let x_of = |i: usize| left + (right - left) * (i as f32 + 0.5) / n as f32;
        let y_of = |v: f64| bottom - (bottom - top) * ((v - lo) / (hi - lo)) as f32;
        let text = |c: &mut Canvas, x: f32, y: f32, s: &str, color: Rgba| {
            draw_text(&mut c.pixmap, x, y, SCALE, s, color.color());
        };
        let glyph_h = (GLYPH_HEIGHT * SCALE) as f32;
        // Grid and y labels.
        let mut v = lo;
        while v <= hi + step * 1e-6 {
            let y = y_of(v);
            canvas.line_px([left, y], [right, y], 1.0, GRID);
            let l = label(v, step);
            text(canvas, left - 8.0 - text_width(&l, SCALE) as f32, y - glyph_h / 2.0, &l, AXIS);
            v += step;
        }
        canvas.line_px([left, top], [left, bottom], 2.0, AXIS);
        canvas.line_px([left, bottom], [right, bottom], 2.0, AXIS);
        for (i, c) in self.categories.iter().enumerate() {
            let w = text_width(c, SCALE) as f32;
            text(canvas, x_of(i) - w / 2.0, bottom + 10.0, c, AXIS);
        }
        text(canvas, left, 12.0, &panel.title, AXIS);
        text(canvas, left, PANEL_H as f32 - 2.0 * glyph_h - 6.0, &panel.y_label, AXIS);
        // Series: lines between attached neighbours, a square marker at every point, the
        // legend under the title.
        for (k, s) in panel.series.iter().enumerate() {
            for i in 1..n {
                if self.detached[i] || self.detached[i - 1] {
                    continue;
                }
                if let (Some(a), Some(b)) = (s.values[i - 1], s.values[i]) {
                    canvas.line_px([x_of(i - 1), y_of(a)], [x_of(i), y_of(b)], 3.0, s.color);
                }
            }
            for (i, v) in s.values.iter().enumerate() {
                if let Some(v) = v {
                    canvas.fill_rect_px(x_of(i) - 5.0, y_of(*v) - 5.0, 10.0, 10.0, s.color);
                }
            }
            let ly = MARGIN_T + 6.0 + k as f32 * (glyph_h + 6.0);
            canvas.fill_rect_px(right - 150.0, ly, 12.0, glyph_h, s.color);
            text(canvas, right - 132.0, ly, &s.label, s.color);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn chart(values: Vec<Option<f64>>) -> CategoryChart {
        CategoryChart {
            categories: vec!["1".into(), "10".into(), "EVENT".into()],
            detached: vec![false, false, true],
            panels: vec![Panel {
                title: "SCORE".into(),
                y_label: "NUPLAN SCORE".into(),
                series: vec![Series { label: "SCORE".into(), values, color: Rgba(200, 30, 30, 255) }],
            }],
        }
    }

    #[test]
    fn a_chart_draws_its_points_and_refuses_ragged_series() {
        let img = chart(vec![Some(80.0), Some(79.0), Some(81.0)]).draw().unwrap();
        assert_eq!((img.width(), img.height()), (PANEL_W, PANEL_H));
        let red = img.pixels().iter().filter(|p| p.red() > 150 && p.green() < 80 && p.blue() < 80).count();
        assert!(red > 200, "the series is drawn: {red} red pixels");
        let err = chart(vec![Some(1.0)]).draw().unwrap_err().to_string();
        assert!(err.contains("1 values for 3 categories"), "{err}");
    }

    #[test]
    fn ranges_are_rounded_outwards_to_a_few_ticks() {
        let (lo, hi, step) = nice_range(61.3, 67.9);
        assert!(lo <= 61.3 && hi >= 67.9 && step > 0.0, "{lo} {hi} {step}");
        assert!(((hi - lo) / step).round() <= 10.0);
        let (lo, hi, _) = nice_range(5.0, 5.0);
        assert!(lo < 5.0 && hi > 5.0);
    }
}
