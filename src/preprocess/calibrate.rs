//! Calibration of one frame, in ccdproc's order: saturation mask on the raw values, bias, dark
//! (scaled by exposure), flat; then sky background estimation, hot-pixel and cosmic-ray removal and
//! background subtraction, so the sky is zero and the object positive; masked pixels are filled.
//!
//! - Saturation: `FrameMeta::saturation`, else a SATURATE / DATAMAX card, else the sample type's
//!   full scale; pixels at or above it are masked (their value is unknown, not "bright").
//! - Background: Source Extractor's mesh (Bertin & Arnouts 1996): per cell, a κσ-clipped sample gives
//!   the mode estimate 2.5·median − 1.5·mean (the median when the distribution is skewed); the grid is
//!   median-filtered (so a cell covered by the satellite does not become sky) and interpolated
//!   bilinearly. Two rounds: the second excludes pixels the first found above 3σ.
//! - Cosmic rays and hot pixels: a median-based L.A.Cosmic variant (van Dokkum 2001). A pixel is hit
//!   when it exceeds its 3×3 median by `cosmic_sigma` times the local noise (read + Poisson) and the
//!   excess is `cosmic_objlim` times larger than the fine structure (3×3 median minus the 7×7 median
//!   of it) — a seeing-blurred satellite has fine structure, a cosmic ray has none. Neighbours of hits
//!   are tested at a lower threshold, and the search is iterated. Hits are replaced by the median of
//!   their valid 5×5 neighbours and masked, so they can never become a "feature".
//! - Fill: every masked pixel gets the mean of its already-valid or filled neighbours, layer by layer
//!   from the edge of the masked region, so later filters never see NaN or a saturated plateau.
//! Pure: frames in, frames and numbers out. Whether to run is decided by the caller.

use rayon::prelude::*;

use super::filters::median_filter;
use super::PreprocessConfig;
use crate::frame::{Frame, FrameMeta, SampleType};

/// Master calibration frames; any may be absent, and its step is then skipped (and recorded).
#[derive(Clone, Debug, Default)]
pub struct Calibration {
    pub bias: Option<Frame>,
    pub dark: Option<Frame>,
    pub flat: Option<Frame>,
}

/// What calibration did to one frame: (sub-step, ran?, why, numbers) entries for the decision log.
#[derive(Clone, Debug, Default)]
pub struct CalibrationReport {
    pub entries: Vec<(String, bool, String, Vec<(String, f64)>)>,
    /// Robust σ of the sky after subtraction, in data units.
    pub sky_sigma: f64,
}

impl CalibrationReport {
    fn push(&mut self, step: &str, ran: bool, why: impl Into<String>, numbers: Vec<(&str, f64)>) {
        self.entries.push((step.into(), ran, why.into(), numbers.into_iter().map(|(k, v)| (k.to_string(), v)).collect()));
    }
}

/// The saturation level in the frame's physical units, and where it came from.
pub fn saturation_level(meta: &FrameMeta) -> Option<(f64, &'static str)> {
    if let Some(s) = meta.saturation.filter(|s| s.is_finite()) {
        return Some((s, "FrameMeta.saturation"));
    }
    for key in ["SATURATE", "DATAMAX"] {
        if let Some(v) = meta.card(key).and_then(|v| v.trim().trim_matches('\'').trim().parse::<f64>().ok()) {
            if v.is_finite() {
                return Some((v, if key == "SATURATE" { "SATURATE" } else { "DATAMAX" }));
            }
        }
    }
    match meta.sample_type {
        Some(SampleType::U8) => Some((255.0, "8-bit full scale")),
        Some(SampleType::U16) => Some((65535.0, "16-bit full scale")),
        Some(SampleType::I16) => Some((32767.0, "16-bit full scale")),
        _ => None,
    }
}

/// Calibrate one frame in place. `Err(reason)` rejects the frame (e.g. fully saturated, a master of
/// the wrong size).
pub fn calibrate_frame(frame: &mut Frame, calib: &Calibration, cfg: &PreprocessConfig) -> Result<CalibrationReport, String> {
    let mut report = CalibrationReport::default();
    let n = frame.pixels.len();
    match saturation_level(&frame.meta) {
        Some((level, source)) => {
            let level = level as f32;
            let mut n_sat = 0usize;
            for (p, v) in frame.pixels.iter().zip(frame.valid.iter_mut()) {
                if *v && *p >= level {
                    *v = false;
                    n_sat += 1;
                }
            }
            let fraction = n_sat as f64 / n.max(1) as f64;
            report.push("saturation", true, format!("level from {source}"), vec![("level", level as f64), ("n_saturated", n_sat as f64)]);
            if fraction > cfg.max_saturated_fraction {
                return Err(format!("{:.1}% of pixels saturated (level {level} from {source})", 100.0 * fraction));
            }
        }
        None => report.push("saturation", false, "no SATURATE/DATAMAX and no integer sample type", vec![]),
    }
    for (name, master) in [("bias", &calib.bias), ("dark", &calib.dark)] {
        let Some(m) = master else {
            report.push(name, false, format!("no master {name}"), vec![]);
            continue;
        };
        check_size(frame, m, name)?;
        let scale = if name == "dark" {
            match (frame.meta.exposure_s, m.meta.exposure_s) {
                (Some(t), Some(td)) if td > 0.0 => t / td,
                _ => {
                    frame.meta.warnings.push("dark not scaled: exposure time of frame or dark unknown".into());
                    1.0
                }
            }
        } else {
            1.0
        } as f32;
        for ((p, v), (&c, &cv)) in frame.pixels.iter_mut().zip(frame.valid.iter_mut()).zip(m.pixels.iter().zip(&m.valid)) {
            *p -= scale * c;
            *v &= cv;
        }
        report.push(name, true, format!("subtracted master {name}"), vec![("scale", scale as f64)]);
    }
    match &calib.flat {
        None => report.push("flat", false, "no master flat", vec![]),
        Some(flat) => {
            check_size(frame, flat, "flat")?;
            let mut vals: Vec<f32> = flat.pixels.iter().zip(&flat.valid).filter(|(_, &v)| v).map(|(&p, _)| p).collect();
            let mid = vals.len() / 2;
            let median = if vals.is_empty() { 0.0 } else { *vals.select_nth_unstable_by(mid, f32::total_cmp).1 };
            if !(median > 0.0) {
                return Err(format!("master flat has median {median}, cannot normalise"));
            }
            let mut n_dead = 0;
            for ((p, v), (&f, &fv)) in frame.pixels.iter_mut().zip(frame.valid.iter_mut()).zip(flat.pixels.iter().zip(&flat.valid)) {
                let g = f / median;
                // A pixel with < 5 % of the median response is dead or vignetted out: mask it.
                if fv && g > 0.05 {
                    *p /= g;
                } else {
                    *v = false;
                    n_dead += 1;
                }
            }
            report.push("flat", true, "divided by normalised master flat", vec![("median", median as f64), ("n_dead", n_dead as f64)]);
        }
    }
    if frame.valid.iter().all(|v| !v) {
        return Err("no valid pixel left after calibration".into());
    }
    let (w, h) = (frame.width, frame.height);
    fill_masked(&mut frame.pixels, &frame.valid, w, h);

    // Background, round 1, then cosmics on the raw-with-sky frame (their noise model needs the sky
    // level), then round 2 of the background without the object and the hits.
    let bg1 = background_mesh(&frame.pixels, &frame.valid, None, w, h, cfg);
    let gain = frame.meta.gain_e_per_adu.filter(|g| *g > 0.0).unwrap_or(1.0);
    let hits = remove_cosmics(frame, &bg1.map, bg1.sigma, gain, cfg);
    report.push("cosmics", true, "median-based L.A.Cosmic variant", vec![("n_hits", hits as f64)]);
    let exclude: Vec<bool> =
        frame.pixels.iter().zip(&bg1.map).map(|(&p, &b)| p - b > 3.0 * bg1.sigma as f32).collect();
    let bg = background_mesh(&frame.pixels, &frame.valid, Some(&exclude), w, h, cfg);
    for (p, &b) in frame.pixels.iter_mut().zip(&bg.map) {
        *p -= b;
    }
    let bg_mean = bg.map.iter().map(|&v| v as f64).sum::<f64>() / bg.map.len().max(1) as f64;
    report.push("background", true, format!("{}px mesh, κσ clip {}", cfg.background_mesh, cfg.sigma_clip),
        vec![("mean_level", bg_mean), ("sigma", bg.sigma)]);
    report.sky_sigma = bg.sigma;
    fill_masked(&mut frame.pixels, &frame.valid, w, h);
    Ok(report)
}

fn check_size(frame: &Frame, master: &Frame, name: &str) -> Result<(), String> {
    if master.width != frame.width || master.height != frame.height {
        return Err(format!(
            "master {name} is {}×{}, frame is {}×{}",
            master.width, master.height, frame.width, frame.height
        ));
    }
    Ok(())
}

/// A background map with the robust σ of the sky.
pub struct Background {
    pub map: Vec<f32>,
    pub sigma: f64,
}

/// κσ-clipped mode and σ of a sample (SExtractor's estimator); `None` for fewer than 8 values.
pub fn clipped_stats(values: &mut Vec<f32>, kappa: f64, iters: usize) -> Option<(f64, f64)> {
    if values.len() < 8 {
        return None;
    }
    let (mut median, mut sigma) = (0.0f64, 0.0f64);
    for _ in 0..iters.max(1) {
        let mid = values.len() / 2;
        median = *values.select_nth_unstable_by(mid, f32::total_cmp).1 as f64;
        let mut dev: Vec<f32> = values.iter().map(|&v| (v as f64 - median).abs() as f32).collect();
        let mad = *dev.select_nth_unstable_by(mid, f32::total_cmp).1 as f64;
        sigma = 1.4826 * mad;
        let before = values.len();
        let lim = (kappa * sigma).max(f64::MIN_POSITIVE);
        values.retain(|&v| (v as f64 - median).abs() <= lim);
        if values.len() == before || values.len() < 8 {
            break;
        }
    }
    if values.is_empty() {
        return Some((median, sigma));
    }
    let mean = values.iter().map(|&v| v as f64).sum::<f64>() / values.len() as f64;
    let var = values.iter().map(|&v| (v as f64 - mean).powi(2)).sum::<f64>() / values.len() as f64;
    let std = var.sqrt();
    // SExtractor: mode ≈ 2.5·median − 1.5·mean unless the clipped histogram is still skewed.
    let mode = if std > 0.0 && ((mean - median) / std).abs() < 0.3 { 2.5 * median - 1.5 * mean } else { median };
    Some((mode, std))
}

/// Source Extractor style background mesh, interpolated to a full-resolution map.
pub fn background_mesh(
    img: &[f32],
    valid: &[bool],
    exclude: Option<&[bool]>,
    width: usize,
    height: usize,
    cfg: &PreprocessConfig,
) -> Background {
    let mesh = cfg.background_mesh.max(8);
    let (nx, ny) = (width.div_ceil(mesh), height.div_ceil(mesh));
    // Large cells are sampled on a 2×2 lattice: the sky statistic does not need every pixel.
    let stride = if mesh >= 48 { 2 } else { 1 };
    let cells: Vec<Option<(f64, f64)>> = (0..nx * ny)
        .into_par_iter()
        .map(|c| {
            let (cx, cy) = (c % nx, c / nx);
            let mut vals = Vec::with_capacity(mesh * mesh / (stride * stride));
            for y in (cy * mesh..((cy + 1) * mesh).min(height)).step_by(stride) {
                for x in (cx * mesh..((cx + 1) * mesh).min(width)).step_by(stride) {
                    let i = y * width + x;
                    if valid[i] && !exclude.is_some_and(|e| e[i]) {
                        vals.push(img[i]);
                    }
                }
            }
            clipped_stats(&mut vals, cfg.sigma_clip, cfg.sigma_clip_iters)
        })
        .collect();
    let known: Vec<(f64, f64)> = cells.iter().flatten().copied().collect();
    let global = if known.is_empty() {
        (0.0, 0.0)
    } else {
        let mut levels: Vec<f32> = known.iter().map(|c| c.0 as f32).collect();
        let mut sigmas: Vec<f32> = known.iter().map(|c| c.1 as f32).collect();
        let mid = levels.len() / 2;
        (
            *levels.select_nth_unstable_by(mid, f32::total_cmp).1 as f64,
            *sigmas.select_nth_unstable_by(mid, f32::total_cmp).1 as f64,
        )
    };
    // Median-filter the grid (3×3, over known cells) so an object-covered cell takes its
    // neighbours' sky; cells with no sky sample take the global level.
    let grid: Vec<f32> = (0..nx * ny)
        .map(|c| {
            let (cx, cy) = ((c % nx) as isize, (c / nx) as isize);
            let r = (cfg.background_filter / 2) as isize;
            let mut around: Vec<f32> = Vec::new();
            for j in -r..=r {
                for i in -r..=r {
                    let (x, y) = (cx + i, cy + j);
                    if x >= 0 && y >= 0 && (x as usize) < nx && (y as usize) < ny {
                        if let Some((level, _)) = cells[y as usize * nx + x as usize] {
                            around.push(level as f32);
                        }
                    }
                }
            }
            if around.is_empty() {
                global.0 as f32
            } else {
                let mid = around.len() / 2;
                *around.select_nth_unstable_by(mid, f32::total_cmp).1
            }
        })
        .collect();
    let mut map = vec![0.0f32; width * height];
    map.par_chunks_mut(width).enumerate().for_each(|(y, row)| {
        // Bilinear between cell centres, constant beyond the outermost centres.
        let gy = ((y as f64 + 0.5) / mesh as f64 - 0.5).clamp(0.0, (ny - 1) as f64);
        let (y0, fy) = (gy.floor() as usize, (gy - gy.floor()) as f32);
        let y1 = (y0 + 1).min(ny - 1);
        for (x, m) in row.iter_mut().enumerate() {
            let gx = ((x as f64 + 0.5) / mesh as f64 - 0.5).clamp(0.0, (nx - 1) as f64);
            let (x0, fx) = (gx.floor() as usize, (gx - gx.floor()) as f32);
            let x1 = (x0 + 1).min(nx - 1);
            let top = grid[y0 * nx + x0] * (1.0 - fx) + grid[y0 * nx + x1] * fx;
            let bottom = grid[y1 * nx + x0] * (1.0 - fx) + grid[y1 * nx + x1] * fx;
            *m = top * (1.0 - fy) + bottom * fy;
        }
    });
    Background { map, sigma: global.1 }
}

/// Detect and repair cosmic-ray hits and hot pixels; returns the number of pixels repaired.
pub fn remove_cosmics(frame: &mut Frame, sky: &[f32], sky_sigma: f64, gain: f64, cfg: &PreprocessConfig) -> usize {
    let (w, h) = (frame.width, frame.height);
    let read_var = (sky_sigma * sky_sigma) as f32;
    let inv_gain = (1.0 / gain) as f32;
    let mut total = 0;
    for iter in 0..cfg.cosmic_iters.max(1) {
        let m3 = median_filter(&frame.pixels, w, h, 3);
        let k = cfg.cosmic_sigma as f32;
        let noise = |i: usize| (read_var + (m3[i] - sky[i]).max(0.0) * inv_gain).sqrt().max(1e-6);
        // Cheap full-frame pass: only pixels far above their 3×3 median are candidates.
        let candidates: Vec<usize> = (0..w * h)
            .into_par_iter()
            .filter(|&i| frame.valid[i] && frame.pixels[i] - m3[i] > k * noise(i))
            .collect();
        let fine = |i: usize| fine_structure(&m3, w, h, i);
        let objlim = cfg.cosmic_objlim as f32;
        let mut hits: Vec<usize> = candidates
            .into_iter()
            .filter(|&i| {
                let excess = frame.pixels[i] - m3[i];
                excess > objlim * fine(i).max(0.0)
            })
            .collect();
        // Grow: the 8 neighbours of a hit are hits at a third of the threshold (L.A.Cosmic's
        // sigfrac), which catches the wings of a cosmic-ray track.
        let mut is_hit = vec![false; w * h];
        for &i in &hits {
            is_hit[i] = true;
        }
        let mut grown = Vec::new();
        for &i in &hits {
            let (x, y) = ((i % w) as isize, (i / w) as isize);
            for (dx, dy) in [(-1, -1), (0, -1), (1, -1), (-1, 0), (1, 0), (-1, 1), (0, 1), (1, 1)] {
                let (nx, ny) = (x + dx, y + dy);
                if nx < 0 || ny < 0 || nx >= w as isize || ny >= h as isize {
                    continue;
                }
                let j = ny as usize * w + nx as usize;
                if !is_hit[j] && frame.valid[j] && frame.pixels[j] - m3[j] > (k / 3.0) * noise(j)
                    && frame.pixels[j] - m3[j] > objlim * fine(j).max(0.0)
                {
                    is_hit[j] = true;
                    grown.push(j);
                }
            }
        }
        hits.extend(grown);
        if hits.is_empty() {
            break;
        }
        // Repair from the valid, non-hit 5×5 neighbourhood, then mask.
        let repaired: Vec<(usize, f32)> = hits
            .iter()
            .map(|&i| {
                let (x, y) = ((i % w) as isize, (i / w) as isize);
                let mut around = Vec::with_capacity(25);
                for j in -2..=2isize {
                    for k in -2..=2isize {
                        let (xx, yy) = (x + k, y + j);
                        if xx >= 0 && yy >= 0 && xx < w as isize && yy < h as isize {
                            let q = yy as usize * w + xx as usize;
                            if frame.valid[q] && !is_hit[q] {
                                around.push(frame.pixels[q]);
                            }
                        }
                    }
                }
                let v = if around.is_empty() {
                    sky[i]
                } else {
                    let mid = around.len() / 2;
                    *around.select_nth_unstable_by(mid, f32::total_cmp).1
                };
                (i, v)
            })
            .collect();
        for (i, v) in repaired {
            frame.pixels[i] = v;
            frame.valid[i] = false;
        }
        total += hits.len();
        if iter + 1 == cfg.cosmic_iters {
            break;
        }
    }
    total
}

/// L.A.Cosmic's fine-structure image at one pixel: m3 minus the 7×7 median of m3.
fn fine_structure(m3: &[f32], w: usize, h: usize, i: usize) -> f32 {
    let (x, y) = ((i % w) as isize, (i / w) as isize);
    let mut around = Vec::with_capacity(49);
    for j in -3..=3isize {
        let yy = (y + j).clamp(0, h as isize - 1) as usize;
        for k in -3..=3isize {
            let xx = (x + k).clamp(0, w as isize - 1) as usize;
            around.push(m3[yy * w + xx]);
        }
    }
    let (_, &mut med, _) = around.select_nth_unstable_by(24, f32::total_cmp);
    m3[i] - med
}

/// Give every masked pixel a value: the mean of its valid (or already filled) 4-neighbours, filled
/// in layers from the edge of each masked region inwards. The mask itself is left unchanged.
pub fn fill_masked(pixels: &mut [f32], valid: &[bool], width: usize, height: usize) {
    let mut known: Vec<bool> = valid.to_vec();
    let mut frontier: Vec<usize> = (0..pixels.len()).filter(|&i| !known[i]).collect();
    if frontier.is_empty() {
        return;
    }
    if frontier.len() == pixels.len() {
        pixels.iter_mut().for_each(|p| *p = 0.0);
        return;
    }
    while !frontier.is_empty() {
        let mut layer: Vec<(usize, f32)> = Vec::new();
        let mut rest = Vec::new();
        for &i in &frontier {
            let (x, y) = (i % width, i / width);
            let (mut sum, mut n) = (0.0f32, 0);
            let mut add = |j: usize| {
                if known[j] {
                    sum += pixels[j];
                    n += 1;
                }
            };
            if x > 0 { add(i - 1) }
            if x + 1 < width { add(i + 1) }
            if y > 0 { add(i - width) }
            if y + 1 < height { add(i + width) }
            if n > 0 { layer.push((i, sum / n as f32)) } else { rest.push(i) }
        }
        if layer.is_empty() {
            // Unreachable regions (cannot happen with at least one known pixel, but never loop).
            for i in rest {
                pixels[i] = 0.0;
            }
            break;
        }
        for (i, v) in layer {
            pixels[i] = v;
            known[i] = true;
        }
        frontier = rest;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cfg() -> PreprocessConfig {
        PreprocessConfig::default()
    }

    #[test]
    fn clipped_stats_ignore_outliers() {
        let mut v: Vec<f32> = (0..1000).map(|i| 100.0 + ((i * 37) % 11) as f32 - 5.0).collect();
        v.extend(std::iter::repeat_n(5000.0, 50));
        let (mode, sigma) = clipped_stats(&mut v, 3.0, 5).unwrap();
        assert!((mode - 100.0).abs() < 1.0 && sigma < 5.0, "mode {mode} σ {sigma}");
    }

    #[test]
    fn fill_reaches_every_masked_pixel() {
        let (w, h) = (8, 6);
        let mut px = vec![f32::NAN; w * h];
        let mut valid = vec![false; w * h];
        px[0] = 4.0;
        valid[0] = true;
        fill_masked(&mut px, &valid, w, h);
        assert!(px.iter().all(|&p| p == 4.0));
    }

    #[test]
    fn cosmic_rays_are_removed_and_a_blurred_object_kept() {
        let (w, h) = (96, 64);
        let mut px = vec![100.0f32; w * h];
        // A seeing-blurred object (σ = 1.5 px, peak 2000) and two hits: a hot pixel and a track.
        for y in 0..h {
            for x in 0..w {
                let r2 = ((x as f32 - 40.0).powi(2) + (y as f32 - 30.0).powi(2)) / (2.0 * 1.5 * 1.5);
                px[y * w + x] += 2000.0 * (-r2).exp();
            }
        }
        px[10 * w + 80] += 3000.0;
        for k in 0..4 {
            px[(50 + k) * w + 20 + k] += 1500.0;
        }
        let mut frame = Frame::new(w, h, px, FrameMeta::default());
        let sky = vec![100.0f32; w * h];
        let hits = remove_cosmics(&mut frame, &sky, 3.0, 1.0, &cfg());
        assert!(!frame.valid[10 * w + 80] && (frame.pixels[10 * w + 80] - 100.0).abs() < 1.0);
        for k in 0..4 {
            assert!(!frame.valid[(50 + k) * w + 20 + k], "track pixel {k} missed");
        }
        // The object's core is untouched.
        assert!(frame.valid[30 * w + 40] && frame.pixels[30 * w + 40] > 2000.0, "object flagged; {hits} hits");
        assert!(hits <= 12, "{hits} hits");
    }
}
