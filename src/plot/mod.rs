//! Raster plots and image sheets for reports: line charts (training curves, light curves, error
//! against time) drawn with plotters, and contact sheets, into RGB buffers.
//!
//! Text is drawn with DejaVu Sans, bundled here (`DejaVuSans-subset.ttf`: ASCII, the degree sign,
//! ×, −, µ and a few Greek letters; licence in `LICENSE_DEJAVU`) and read by ab_glyph, so a fresh
//! machine without fontconfig or system fonts draws the same charts. Legends sit in a strip below
//! the plot, never over the data; ticks are the round values plotters chooses. Pure: returns
//! pixels; the caller encodes and writes them.

use std::sync::Once;

use plotters::backend::BitMapBackend;
use plotters::coord::Shift;
use plotters::prelude::*;

/// The bundled font, registered with plotters under `FONT` on first use.
const FONT_BYTES: &[u8] = include_bytes!("DejaVuSans-subset.ttf");
const FONT: &str = "sans-serif";

fn register_font() {
    static ONCE: Once = Once::new();
    ONCE.call_once(|| {
        // The bytes are this crate's own file; a failure would be a build defect, and the
        // charts would then only lack their text.
        if plotters::style::register_font(FONT, FontStyle::Normal, FONT_BYTES).is_err() {
            tracing::error!("the bundled chart font does not parse; charts are drawn without text");
        }
    });
}

/// An RGB image, row-major, 3 bytes a pixel.
#[derive(Clone, Debug, PartialEq)]
pub struct Canvas {
    pub width: usize,
    pub height: usize,
    pub rgb: Vec<u8>,
}

pub type Rgb = [u8; 3];

/// Line colours, distinguishable and colour-blind safe (Okabe–Ito).
pub const PALETTE: [Rgb; 8] = [
    [0, 114, 178],
    [213, 94, 0],
    [0, 158, 115],
    [204, 121, 167],
    [230, 159, 0],
    [86, 180, 233],
    [240, 228, 66],
    [0, 0, 0],
];

fn color(c: Rgb) -> RGBColor {
    RGBColor(c[0], c[1], c[2])
}

impl Canvas {
    pub fn new(width: usize, height: usize, background: Rgb) -> Canvas {
        let mut rgb = Vec::with_capacity(width * height * 3);
        for _ in 0..width * height {
            rgb.extend_from_slice(&background);
        }
        Canvas { width, height, rgb }
    }

    /// The canvas as a plotters drawing area (its buffer, drawn in place).
    fn area(&mut self) -> DrawingArea<BitMapBackend<'_>, Shift> {
        register_font();
        BitMapBackend::with_buffer(&mut self.rgb, (self.width as u32, self.height as u32)).into_drawing_area()
    }

    /// Text `height_px` pixels high with its top-left corner at (x, y).
    pub fn text(&mut self, x: i32, y: i32, s: &str, c: Rgb, height_px: u32) {
        let area = self.area();
        let style = (FONT, height_px).into_font().color(&color(c));
        // Drawing into a buffer fails only without the font; the canvas then keeps no text.
        let _ = area.draw(&Text::new(s.to_string(), (x, y), style));
        let _ = area.present();
    }

    /// Copies a grayscale image (values 0..1) into the canvas at (x, y).
    pub fn blit_gray(&mut self, x: usize, y: usize, width: usize, height: usize, values: &[f32]) {
        for row in 0..height {
            for col in 0..width {
                let (cx, cy) = (x + col, y + row);
                if cx < self.width && cy < self.height {
                    let v = (values[row * width + col].clamp(0.0, 1.0) * 255.0).round() as u8;
                    let i = (cy * self.width + cx) * 3;
                    self.rgb[i..i + 3].copy_from_slice(&[v, v, v]);
                }
            }
        }
    }
}

/// One line of a chart. A non-finite point breaks the line (the pose search's trials are one
/// series of separate runs).
#[derive(Clone, Debug)]
pub struct Series {
    pub label: String,
    pub points: Vec<(f64, f64)>,
}

impl Series {
    /// The runs of finite points between breaks.
    fn segments(&self) -> Vec<Vec<(f64, f64)>> {
        let mut out = vec![Vec::new()];
        for &(x, y) in &self.points {
            if x.is_finite() && y.is_finite() {
                if let Some(s) = out.last_mut() {
                    s.push((x, y));
                }
            } else if out.last().is_some_and(|s| !s.is_empty()) {
                out.push(Vec::new());
            }
        }
        out.retain(|s| !s.is_empty());
        out
    }
}

/// Pixel sizes of a chart's text.
const TITLE_PX: u32 = 17;
const LABEL_PX: u32 = 13;
const LEGEND_ROW_PX: u32 = 18;

/// A line chart with axes, round ticks, axis titles and a legend below the plot.
pub fn line_chart(title: &str, x_label: &str, y_label: &str, series: &[Series], width: usize, height: usize) -> Canvas {
    let mut c = Canvas::new(width, height, [255, 255, 255]);
    // Drawing into a buffer fails only without the font; the chart then keeps what was drawn.
    let _ = draw_line_chart(&mut c, title, x_label, y_label, series);
    c
}

fn draw_line_chart(
    c: &mut Canvas,
    title: &str,
    x_label: &str,
    y_label: &str,
    series: &[Series],
) -> Result<(), Box<dyn std::error::Error>> {
    let (width, height) = (c.width as u32, c.height as u32);
    let finite: Vec<(f64, f64)> = series.iter().flat_map(Series::segments).flatten().collect();
    let (x0, x1, y0, y1) = bounds(&finite);
    let root = c.area();
    // The legend's strip: as many columns as the longest label allows.
    let label_font = (FONT, LABEL_PX).into_font();
    let measure = label_font.color(&BLACK);
    let widest =
        series.iter().map(|s| root.estimate_text_size(&s.label, &measure).map_or(0, |(w, _)| w)).max().unwrap_or(0);
    let entry_w = widest + 40;
    let cols = ((width.saturating_sub(80)) / entry_w.max(1)).max(1) as usize;
    let rows = series.len().div_ceil(cols) as u32;
    let legend_h = if series.is_empty() { 0 } else { rows * LEGEND_ROW_PX + 8 };
    let (plot_area, legend_area) = root.split_vertically(height.saturating_sub(legend_h));

    let (xspan, yspan) = (x1 - x0, y1 - y0);
    // Room for the widest y tick label and the axis title beside it.
    let tick_w = [y0, y1, 0.5 * (y0 + y1)]
        .iter()
        .map(|&v| root.estimate_text_size(&tick_label(v, yspan), &measure).map_or(0, |(w, _)| w))
        .max()
        .unwrap_or(0);
    let mut chart = ChartBuilder::on(&plot_area)
        .caption(title, (FONT, TITLE_PX))
        .margin(12)
        .x_label_area_size(40)
        .y_label_area_size(tick_w + 12 + 2 * LABEL_PX)
        .build_cartesian_2d(x0..x1, y0..y1)?;
    chart
        .configure_mesh()
        .x_labels(7)
        .y_labels(7)
        .x_label_formatter(&|v| tick_label(*v, xspan))
        .y_label_formatter(&|v| tick_label(*v, yspan))
        .label_style((FONT, LABEL_PX))
        .axis_desc_style((FONT, LABEL_PX))
        .x_desc(x_label)
        .y_desc(y_label)
        .bold_line_style(RGBColor(215, 215, 215))
        .light_line_style(RGBColor(240, 240, 240))
        .draw()?;
    for (k, s) in series.iter().enumerate() {
        let style = color(PALETTE[k % PALETTE.len()]).stroke_width(2);
        for seg in s.segments() {
            if seg.len() == 1 {
                chart.draw_series(std::iter::once(Circle::new(seg[0], 3, style.filled())))?;
            } else {
                chart.draw_series(LineSeries::new(seg, style))?;
            }
        }
    }
    for (k, s) in series.iter().enumerate() {
        let (col, row) = ((k % cols) as i32, (k / cols) as i32);
        let (x, y) = (70 + col * entry_w as i32, 4 + row * LEGEND_ROW_PX as i32 + LEGEND_ROW_PX as i32 / 2);
        let style = color(PALETTE[k % PALETTE.len()]).stroke_width(3);
        legend_area.draw(&PathElement::new(vec![(x, y), (x + 24, y)], style))?;
        let text_style = label_font.color(&BLACK).pos(plotters::style::text_anchor::Pos::new(
            plotters::style::text_anchor::HPos::Left,
            plotters::style::text_anchor::VPos::Center,
        ));
        legend_area.draw(&Text::new(s.label.clone(), (x + 32, y), text_style))?;
    }
    root.present()?;
    Ok(())
}

/// The axis ranges: the data's x extent, its y extent padded by 5 %, unit ranges when empty or
/// flat.
fn bounds(points: &[(f64, f64)]) -> (f64, f64, f64, f64) {
    if points.is_empty() {
        return (0.0, 1.0, 0.0, 1.0);
    }
    let (mut x0, mut x1, mut y0, mut y1) = points
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY, f64::INFINITY, f64::NEG_INFINITY), |(a, b, c, d), &(x, y)| {
            (a.min(x), b.max(x), c.min(y), d.max(y))
        });
    if x1 - x0 < 1e-12 * x0.abs().max(1.0) {
        x0 -= 0.5;
        x1 += 0.5;
    }
    if y1 - y0 < 1e-12 * y0.abs().max(1.0) {
        y0 -= 0.5;
        y1 += 0.5;
    }
    let pad = 0.05 * (y1 - y0);
    (x0, x1, y0 - pad, y1 + pad)
}

/// A tick value with as many decimals as a tenth of the axis span needs, so round ticks print
/// round ("0.3", never "0.30000000000000004").
fn tick_label(v: f64, span: f64) -> String {
    let step = span / 10.0;
    let decimals = if step > 0.0 && step.is_finite() { (-step.log10().floor()).clamp(0.0, 8.0) as usize } else { 0 };
    let s = format!("{v:.decimals$}");
    // "-0" and "-0.0" read as a sign error.
    if s.trim_start_matches('-').chars().all(|ch| ch == '0' || ch == '.') {
        s.trim_start_matches('-').to_string()
    } else {
        s
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn count(c: &Canvas, rgb: Rgb) -> usize {
        c.rgb.chunks(3).filter(|p| *p == rgb).count()
    }

    #[test]
    fn chart_draws_each_series_and_its_legend_below_the_plot() {
        let s = Series { label: "a".into(), points: vec![(0.0, 0.0), (1.0, 1.0)] };
        let c = line_chart("T", "X", "Y", &[s], 300, 200);
        assert_eq!(c.rgb.len(), 300 * 200 * 3);
        let blue = PALETTE[0];
        assert!(count(&c, blue) > 50, "the line was drawn");
        // The legend's sample line lies in the strip under the plot: blue pixels in the bottom
        // rows, where no data can be.
        let strip = &c.rgb[(200 - 22) * 300 * 3..];
        assert!(strip.chunks(3).any(|p| p == blue), "no legend in the strip below the plot");
        // Text is drawn: dark anti-aliased pixels beyond the axes and lines.
        assert!(c.rgb.chunks(3).filter(|p| p[0] < 80 && p[1] < 80 && p[2] < 80).count() > 100);
    }

    #[test]
    fn non_finite_points_break_a_line_and_never_panic() {
        let s =
            Series { label: "s".into(), points: vec![(0.0, 0.0), (1.0, 1.0), (f64::NAN, 0.0), (2.0, 0.0), (3.0, 1.0)] };
        assert_eq!(s.segments(), vec![vec![(0.0, 0.0), (1.0, 1.0)], vec![(2.0, 0.0), (3.0, 1.0)]]);
        let bad = Series { label: "nan".into(), points: vec![(f64::NAN, 1.0), (0.0, f64::INFINITY)] };
        let _ = line_chart("T", "X", "Y", &[bad], 120, 100);
        let _ = line_chart("T", "X", "Y", &[], 120, 100);
        let flat = Series { label: "flat".into(), points: vec![(5.0, 2.0), (5.0, 2.0)] };
        let _ = line_chart("T", "X", "Y", &[flat], 120, 100);
    }

    #[test]
    fn ticks_print_round_values() {
        assert_eq!(tick_label(0.1 + 0.2, 1.0), "0.3");
        assert_eq!(tick_label(40.0, 120.0), "40");
        assert_eq!(tick_label(-0.000_01, 1.0), "0.0");
        assert_eq!(tick_label(3e-4, 1e-3), "0.0003");
        assert_eq!(tick_label(9_500_000.0, 2e6), "9500000");
    }

    #[test]
    fn text_uses_the_bundled_font() {
        let mut c = Canvas::new(80, 24, [255, 255, 255]);
        c.text(2, 2, " ", [0, 0, 0], 16);
        assert!(c.rgb.iter().all(|&v| v == 255));
        c.text(2, 2, "Z2", [0, 0, 0], 16);
        let inked = c.rgb.chunks(3).filter(|p| p[0] < 128).count();
        assert!(inked > 20, "{inked} dark pixels");
    }
}
