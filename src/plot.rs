//! Small raster plots and image sheets for reports: line charts (training curves, error against
//! time) and contact sheets, drawn into RGB buffers.
//!
//! Plotting crates draw text through system font libraries, which a fresh Debian machine lacks;
//! a report only needs numbers and a few words, so this module carries a 3×5 pixel font and draws
//! everything itself. Pure: returns pixels; the caller encodes and writes them.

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

impl Canvas {
    pub fn new(width: usize, height: usize, background: Rgb) -> Canvas {
        let mut rgb = Vec::with_capacity(width * height * 3);
        for _ in 0..width * height {
            rgb.extend_from_slice(&background);
        }
        Canvas { width, height, rgb }
    }

    pub fn set(&mut self, x: i64, y: i64, c: Rgb) {
        if x >= 0 && y >= 0 && (x as usize) < self.width && (y as usize) < self.height {
            let i = (y as usize * self.width + x as usize) * 3;
            self.rgb[i..i + 3].copy_from_slice(&c);
        }
    }

    /// A line of the given thickness (Bresenham, stamped).
    pub fn line(&mut self, (x0, y0): (f64, f64), (x1, y1): (f64, f64), c: Rgb, thickness: i64) {
        if !(x0.is_finite() && y0.is_finite() && x1.is_finite() && y1.is_finite()) {
            return;
        }
        let n = ((x1 - x0).abs().max((y1 - y0).abs()).ceil() as i64).clamp(1, 100_000);
        for k in 0..=n {
            let t = k as f64 / n as f64;
            let (x, y) = ((x0 + t * (x1 - x0)).round() as i64, (y0 + t * (y1 - y0)).round() as i64);
            for dy in 0..thickness {
                for dx in 0..thickness {
                    self.set(x + dx - thickness / 2, y + dy - thickness / 2, c);
                }
            }
        }
    }

    /// Text in the built-in 3×5 font, `scale` pixels per font pixel; unknown characters are blank.
    pub fn text(&mut self, x: i64, y: i64, s: &str, c: Rgb, scale: i64) {
        for (k, ch) in s.chars().enumerate() {
            let glyph = glyph(ch.to_ascii_uppercase());
            for (row, bits) in glyph.iter().enumerate() {
                for col in 0..3 {
                    if bits & (0b100 >> col) != 0 {
                        for sy in 0..scale {
                            for sx in 0..scale {
                                self.set(x + (k as i64 * 4 + col) * scale + sx, y + row as i64 * scale + sy, c);
                            }
                        }
                    }
                }
            }
        }
    }

    /// Copies a grayscale image (values 0..1) into the canvas at (x, y).
    pub fn blit_gray(&mut self, x: usize, y: usize, width: usize, height: usize, values: &[f32]) {
        for row in 0..height {
            for col in 0..width {
                let v = (values[row * width + col].clamp(0.0, 1.0) * 255.0).round() as u8;
                self.set((x + col) as i64, (y + row) as i64, [v, v, v]);
            }
        }
    }
}

/// Width in pixels of `s` drawn at `scale`.
pub fn text_width(s: &str, scale: i64) -> i64 {
    s.chars().count() as i64 * 4 * scale
}

/// One line of a chart.
#[derive(Clone, Debug)]
pub struct Series {
    pub label: String,
    pub points: Vec<(f64, f64)>,
}

/// A line chart with axes, tick labels, axis titles and a legend.
pub fn line_chart(title: &str, x_label: &str, y_label: &str, series: &[Series], width: usize, height: usize) -> Canvas {
    let mut c = Canvas::new(width, height, [255, 255, 255]);
    let (left, right, top, bottom) = (70.0, 20.0, 30.0, 50.0);
    let (pw, ph) = (width as f64 - left - right, height as f64 - top - bottom);
    let finite: Vec<(f64, f64)> =
        series.iter().flat_map(|s| s.points.iter().copied()).filter(|(x, y)| x.is_finite() && y.is_finite()).collect();
    let (mut x0, mut x1, mut y0, mut y1) =
        finite.iter().fold((f64::MAX, f64::MIN, f64::MAX, f64::MIN), |(a, b, c, d), &(x, y)| {
            (a.min(x), b.max(x), c.min(y), d.max(y))
        });
    if finite.is_empty() {
        (x0, x1, y0, y1) = (0.0, 1.0, 0.0, 1.0);
    }
    if x1 - x0 < 1e-12 {
        x1 = x0 + 1.0;
    }
    if y1 - y0 < 1e-12 {
        y0 -= 0.5;
        y1 += 0.5;
    }
    let pad = 0.05 * (y1 - y0);
    let (y0, y1) = (y0 - pad, y1 + pad);
    let px = |x: f64| left + (x - x0) / (x1 - x0) * pw;
    let py = |y: f64| top + ph - (y - y0) / (y1 - y0) * ph;
    let axis = [60, 60, 60];
    let grid = [225, 225, 225];
    for k in 0..=5 {
        let fx = x0 + (x1 - x0) * k as f64 / 5.0;
        let fy = y0 + (y1 - y0) * k as f64 / 5.0;
        c.line((px(fx), top), (px(fx), top + ph), grid, 1);
        c.line((left, py(fy)), (left + pw, py(fy)), grid, 1);
        let xl = tick_label(fx, x1 - x0);
        c.text(px(fx) as i64 - text_width(&xl, 2) / 2, (top + ph + 8.0) as i64, &xl, axis, 2);
        let yl = tick_label(fy, y1 - y0);
        c.text(left as i64 - 8 - text_width(&yl, 2), py(fy) as i64 - 5, &yl, axis, 2);
    }
    c.line((left, top), (left, top + ph), axis, 2);
    c.line((left, top + ph), (left + pw, top + ph), axis, 2);
    c.text(left as i64, 8, title, [0, 0, 0], 2);
    c.text((left + pw / 2.0) as i64 - text_width(x_label, 2) / 2, height as i64 - 18, x_label, axis, 2);
    c.text(4, top as i64 - 20, y_label, axis, 2);
    for (k, s) in series.iter().enumerate() {
        let color = PALETTE[k % PALETTE.len()];
        let pts: Vec<(f64, f64)> = s.points.iter().copied().filter(|(x, y)| x.is_finite() && y.is_finite()).collect();
        for w in pts.windows(2) {
            c.line((px(w[0].0), py(w[0].1)), (px(w[1].0), py(w[1].1)), color, 2);
        }
        if pts.len() == 1 {
            c.line((px(pts[0].0) - 2.0, py(pts[0].1)), (px(pts[0].0) + 2.0, py(pts[0].1)), color, 4);
        }
        let ly = top as i64 + 8 + k as i64 * 14;
        let lx = (left + pw) as i64 - 12 - text_width(&s.label, 2) - 24;
        c.line((lx as f64, ly as f64 + 5.0), (lx as f64 + 18.0, ly as f64 + 5.0), color, 3);
        c.text(lx + 24, ly, &s.label, [0, 0, 0], 2);
    }
    c
}

/// A tick value with as many decimals as the axis span needs.
fn tick_label(v: f64, span: f64) -> String {
    let decimals = if span >= 50.0 {
        0
    } else if span >= 5.0 {
        1
    } else if span >= 0.5 {
        2
    } else {
        4
    };
    format!("{v:.decimals$}")
}

/// The 3×5 glyph of a character: five rows, the three low bits of each a pixel (left = 0b100).
fn glyph(c: char) -> [u8; 5] {
    match c {
        '0' => [7, 5, 5, 5, 7],
        '1' => [2, 6, 2, 2, 7],
        '2' => [7, 1, 7, 4, 7],
        '3' => [7, 1, 3, 1, 7],
        '4' => [5, 5, 7, 1, 1],
        '5' => [7, 4, 7, 1, 7],
        '6' => [7, 4, 7, 5, 7],
        '7' => [7, 1, 1, 2, 2],
        '8' => [7, 5, 7, 5, 7],
        '9' => [7, 5, 7, 1, 7],
        'A' => [2, 5, 7, 5, 5],
        'B' => [6, 5, 6, 5, 6],
        'C' => [3, 4, 4, 4, 3],
        'D' => [6, 5, 5, 5, 6],
        'E' => [7, 4, 6, 4, 7],
        'F' => [7, 4, 6, 4, 4],
        'G' => [3, 4, 5, 5, 3],
        'H' => [5, 5, 7, 5, 5],
        'I' => [7, 2, 2, 2, 7],
        'J' => [1, 1, 1, 5, 2],
        'K' => [5, 5, 6, 5, 5],
        'L' => [4, 4, 4, 4, 7],
        'M' => [5, 7, 7, 5, 5],
        'N' => [6, 5, 5, 5, 5],
        'O' => [2, 5, 5, 5, 2],
        'P' => [6, 5, 6, 4, 4],
        'Q' => [2, 5, 5, 6, 3],
        'R' => [6, 5, 6, 5, 5],
        'S' => [3, 4, 2, 1, 6],
        'T' => [7, 2, 2, 2, 2],
        'U' => [5, 5, 5, 5, 7],
        'V' => [5, 5, 5, 5, 2],
        'W' => [5, 5, 7, 7, 5],
        'X' => [5, 5, 2, 5, 5],
        'Y' => [5, 5, 2, 2, 2],
        'Z' => [7, 1, 2, 4, 7],
        '.' => [0, 0, 0, 0, 2],
        ',' => [0, 0, 0, 2, 4],
        '-' => [0, 0, 7, 0, 0],
        '+' => [0, 2, 7, 2, 0],
        ':' => [0, 2, 0, 2, 0],
        '/' => [1, 1, 2, 4, 4],
        '(' => [1, 2, 2, 2, 1],
        ')' => [4, 2, 2, 2, 4],
        '=' => [0, 7, 0, 7, 0],
        '%' => [5, 1, 2, 4, 5],
        '_' => [0, 0, 0, 0, 7],
        '<' => [1, 2, 4, 2, 1],
        '>' => [4, 2, 1, 2, 4],
        _ => [0; 5],
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn chart_draws_series_inside_the_plot_area() {
        let s = Series { label: "a".into(), points: vec![(0.0, 0.0), (1.0, 1.0)] };
        let c = line_chart("T", "X", "Y", &[s], 200, 150);
        assert_eq!(c.rgb.len(), 200 * 150 * 3);
        // The first palette colour appears (the line was drawn).
        let blue = PALETTE[0];
        assert!(c.rgb.chunks(3).any(|p| p == blue));
        // Non-finite points and empty series do not panic.
        let bad = Series { label: "nan".into(), points: vec![(f64::NAN, 1.0), (0.0, f64::INFINITY)] };
        let _ = line_chart("T", "X", "Y", &[bad], 120, 100);
    }

    #[test]
    fn text_sets_pixels_only_for_known_glyphs() {
        let mut c = Canvas::new(40, 10, [255, 255, 255]);
        c.text(0, 0, " ", [0, 0, 0], 1);
        assert!(c.rgb.iter().all(|&v| v == 255));
        c.text(0, 0, "1", [0, 0, 0], 1);
        assert_eq!(c.rgb.chunks(3).filter(|p| p == &[0, 0, 0]).count(), 1 + 2 + 1 + 1 + 3);
    }
}
