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
//! - Cosmic rays and hot pixels: what is sharper than the PSF can make it. A pixel well above its
//!   3×3 median (`cosmic_sigma` times the local read + Poisson noise) is a hit when its second
//!   differences break the bound that any non-negative scene convolved with a PSF of
//!   `cosmic_psf_fwhm` obeys (see `PsfBound`); neighbours of hits are tested at half the
//!   threshold, the search is iterated, line-like groups of hits are completed along their track.
//!   Hot pixels are also voted over the pass (`hot_pixel_vote`). Hits are replaced from their
//!   neighbours and masked, so they can never become a "feature".
//! - Fill: every masked pixel gets the mean of its already-valid or filled neighbours, layer by layer
//!   from the edge of the masked region, so later filters never see NaN or a saturated plateau.
//!
//! Pure: frames in, frames and numbers out. Whether to run is decided by the caller.

use rayon::prelude::*;

use super::filters::median_filter;
use super::PreprocessConfig;
use crate::frame::{Frame, FrameMeta, SampleType};

mod cosmics;
pub use cosmics::remove_cosmics;
use cosmics::{above_median, repair, NoiseModel};

/// Master calibration frames; any may be absent, and its step is then skipped (and recorded).
#[derive(Clone, Debug, Default)]
pub struct Calibration {
    pub bias: Option<Frame>,
    pub dark: Option<Frame>,
    pub flat: Option<Frame>,
}

/// What calibration did to one frame, sub-step by sub-step, for the decision log.
#[derive(Clone, Debug, Default)]
pub struct CalibrationReport {
    pub entries: Vec<CalibrationEntry>,
    /// Robust σ of the sky after subtraction, in data units.
    pub sky_sigma: f64,
}

/// One sub-step of calibration (`bias`, `cosmics`, ...): whether it ran, why, and its numbers.
#[derive(Clone, Debug)]
pub struct CalibrationEntry {
    pub step: String,
    pub ran: bool,
    pub why: String,
    pub numbers: Vec<(String, f64)>,
}

impl CalibrationReport {
    fn push(&mut self, step: &str, ran: bool, why: impl Into<String>, numbers: Vec<(&str, f64)>) {
        self.entries.push(CalibrationEntry {
            step: step.into(),
            ran,
            why: why.into(),
            numbers: numbers.into_iter().map(|(k, v)| (k.to_string(), v)).collect(),
        });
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

/// Stage 1 of calibrating one frame in place: saturation, masters, fill, first background.
/// `Err(reason)` rejects the frame (e.g. fully saturated, a master of the wrong size).
pub fn calibrate_stage1(frame: &mut Frame, calib: &Calibration, cfg: &PreprocessConfig) -> Result<Stage1, String> {
    let mut report = CalibrationReport::default();
    let n = frame.pixels.len();
    match saturation_level(&frame.meta) {
        Some((level, source)) => {
            let level = level as f32;
            // Below minus the saturation level no sensor reads (an unsigned 16-bit camera reads
            // nothing below 0, a signed one with BZERO nothing below -32768): such a value is a
            // defect of the file, and one of them (say -3.4e38 in float data) would otherwise
            // dominate every filter and statistic after it.
            let floor = -level.abs();
            let (mut n_sat, mut n_below) = (0usize, 0usize);
            for (p, v) in frame.pixels.iter().zip(frame.valid.iter_mut()) {
                if *v && *p >= level {
                    *v = false;
                    n_sat += 1;
                } else if *v && *p < floor {
                    *v = false;
                    n_below += 1;
                }
            }
            let fraction = n_sat as f64 / n.max(1) as f64;
            report.push(
                "saturation",
                true,
                format!("level from {source}"),
                vec![("level", level as f64), ("n_saturated", n_sat as f64), ("n_below_range", n_below as f64)],
            );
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
        for ((p, v), (&c, &cv)) in
            frame.pixels.iter_mut().zip(frame.valid.iter_mut()).zip(m.pixels.iter().zip(&m.valid))
        {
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
            for ((p, v), (&f, &fv)) in
                frame.pixels.iter_mut().zip(frame.valid.iter_mut()).zip(flat.pixels.iter().zip(&flat.valid))
            {
                let g = f / median;
                // A pixel with < 5 % of the median response is dead or vignetted out: mask it.
                if fv && g > 0.05 {
                    *p /= g;
                } else {
                    *v = false;
                    n_dead += 1;
                }
            }
            report.push(
                "flat",
                true,
                "divided by normalised master flat",
                vec![("median", median as f64), ("n_dead", n_dead as f64)],
            );
        }
    }
    if frame.valid.iter().all(|v| !v) {
        return Err("no valid pixel left after calibration".into());
    }
    let (w, h) = (frame.width, frame.height);
    fill_masked(&mut frame.pixels, &frame.valid, w, h);

    let bg1 = background_mesh(&frame.pixels, &frame.valid, None, w, h, cfg);
    let hot_candidates = outlier_candidates(frame, &bg1, cfg.hot_sigma);
    Ok(Stage1 { report, bg1, hot_candidates })
}

/// Calibrate one frame on its own (no pass-level hot-pixel map).
pub fn calibrate_frame(
    frame: &mut Frame,
    calib: &Calibration,
    cfg: &PreprocessConfig,
) -> Result<CalibrationReport, String> {
    let s1 = calibrate_stage1(frame, calib, cfg)?;
    Ok(calibrate_stage2(frame, s1, &[], cfg))
}

/// After stage 1 of one frame: its report so far, the first background, and the pixels that stood
/// out from their 3×3 median (hot-pixel candidates for the pass-level vote).
pub struct Stage1 {
    pub report: CalibrationReport,
    bg1: Background,
    pub hot_candidates: Vec<u32>,
}

/// Pixels above their 3×3 median by `k` local σ.
fn outlier_candidates(frame: &Frame, bg: &Background, k: f64) -> Vec<u32> {
    let (w, h) = (frame.width, frame.height);
    let m3 = median_filter(&frame.pixels, w, h, 3);
    let gain = frame.meta.gain_e_per_adu.filter(|g| *g > 0.0).unwrap_or(1.0);
    let noise = NoiseModel::new(bg.sigma, gain);
    above_median(&frame.pixels, &frame.valid, &m3, &bg.map, noise, k as f32, w).into_iter().map(|i| i as u32).collect()
}

/// The pass-level hot-pixel vote: a pixel that stands out from its neighbours in at least half the
/// frames (and at least 3) is hot. The satellite drifts across the detector and changes aspect, so
/// its structure does not stay on one pixel; a hot pixel does — this catches hot pixels on top of the
/// bright object, where the single-frame test cannot tell them from detail.
pub fn hot_pixel_vote(candidates: &[&[u32]], n_pixels: usize) -> Vec<usize> {
    let n_frames = candidates.len();
    if n_frames < 3 {
        return Vec::new();
    }
    let mut count = vec![0u16; n_pixels];
    for list in candidates {
        for &i in *list {
            if let Some(c) = count.get_mut(i as usize) {
                *c = c.saturating_add(1);
            }
        }
    }
    let need = n_frames.div_ceil(2).max(3);
    (0..n_pixels).filter(|&i| count[i] as usize >= need).collect()
}

/// Stage 2 of one frame: repair the pass's hot pixels, remove cosmic rays, subtract the background.
pub fn calibrate_stage2(frame: &mut Frame, s1: Stage1, hot: &[usize], cfg: &PreprocessConfig) -> CalibrationReport {
    let (w, h) = (frame.width, frame.height);
    let Stage1 { mut report, bg1, .. } = s1;
    if !hot.is_empty() {
        let mut is_hot = vec![false; w * h];
        for &i in hot {
            is_hot[i] = true;
        }
        repair(frame, hot, &is_hot, &bg1.map);
    }
    report.push(
        "hot_pixels",
        !hot.is_empty(),
        "pass-level vote of pixels above their 3×3 median",
        vec![("n_hot", hot.len() as f64)],
    );
    let gain = frame.meta.gain_e_per_adu.filter(|g| *g > 0.0).unwrap_or(1.0);
    let hits = remove_cosmics(frame, &bg1.map, bg1.sigma, gain, cfg);
    report.push("cosmics", true, "median-based L.A.Cosmic variant", vec![("n_hits", hits as f64)]);
    // Background round 2, without the object and the hits (pixels above 3σ in round 1).
    let exclude: Vec<bool> = frame.pixels.iter().zip(&bg1.map).map(|(&p, &b)| p - b > 3.0 * bg1.sigma as f32).collect();
    let bg = background_mesh(&frame.pixels, &frame.valid, Some(&exclude), w, h, cfg);
    for (p, &b) in frame.pixels.iter_mut().zip(&bg.map) {
        *p -= b;
    }
    let bg_mean = bg.map.iter().map(|&v| v as f64).sum::<f64>() / bg.map.len().max(1) as f64;
    report.push(
        "background",
        true,
        format!("{}px mesh, κσ clip {}", cfg.background_mesh, cfg.sigma_clip),
        vec![("mean_level", bg_mean), ("sigma", bg.sigma)],
    );
    report.sky_sigma = bg.sigma;
    // No second fill: masked pixels already hold the first fill or their repair.
    report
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
    // Bilinear between cell centres, constant beyond the outermost centres; the per-column cell
    // and fraction are computed once, not per pixel.
    let columns: Vec<(usize, usize, f32)> = (0..width)
        .map(|x| {
            let gx = ((x as f64 + 0.5) / mesh as f64 - 0.5).clamp(0.0, (nx - 1) as f64);
            let x0 = gx.floor() as usize;
            (x0, (x0 + 1).min(nx - 1), (gx - gx.floor()) as f32)
        })
        .collect();
    map.par_chunks_mut(width).enumerate().for_each(|(y, row)| {
        let gy = ((y as f64 + 0.5) / mesh as f64 - 0.5).clamp(0.0, (ny - 1) as f64);
        let (y0, fy) = (gy.floor() as usize, (gy - gy.floor()) as f32);
        let y1 = (y0 + 1).min(ny - 1);
        for (m, &(x0, x1, fx)) in row.iter_mut().zip(&columns) {
            let top = grid[y0 * nx + x0] * (1.0 - fx) + grid[y0 * nx + x1] * fx;
            let bottom = grid[y1 * nx + x0] * (1.0 - fx) + grid[y1 * nx + x1] * fx;
            *m = top * (1.0 - fy) + bottom * fy;
        }
    });
    Background { map, sigma: global.1 }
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
            if x > 0 {
                add(i - 1)
            }
            if x + 1 < width {
                add(i + 1)
            }
            if y > 0 {
                add(i - width)
            }
            if y + 1 < height {
                add(i + width)
            }
            if n > 0 {
                layer.push((i, sum / n as f32))
            } else {
                rest.push(i)
            }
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
    use cosmics::search_cosmics;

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
    fn searching_near_repairs_finds_what_the_full_search_finds() {
        let (w, h) = (160, 120);
        let mut state = 0x2545_F491_4F6C_DD1Du64;
        let mut next = move || {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            (state >> 11) as f32 / (1u64 << 53) as f32
        };
        let mut px = vec![0.0f32; w * h];
        for (i, p) in px.iter_mut().enumerate() {
            let (x, y) = ((i % w) as f32, (i / w) as f32);
            let r2 = ((x - 80.0).powi(2) + (y - 60.0).powi(2)) / (2.0 * 6.0 * 6.0);
            *p = 100.0 + 3000.0 * (-r2).exp() + 12.0 * (next() - 0.5);
        }
        // Hits of 1–3 px with soft wings (the wings only stand out once the core is repaired), and
        // slanted tracks, some over the object.
        for _ in 0..120 {
            let (x, y) = (2 + (next() * (w - 6) as f32) as usize, 2 + (next() * (h - 6) as f32) as usize);
            let (size, deposit) = (1 + (next() * 3.0) as usize, 400.0 + 4000.0 * next());
            for dy in 0..size {
                for dx in 0..size {
                    px[(y + dy) * w + x + dx] += deposit;
                }
            }
            px[(y + size) * w + x] += 0.3 * deposit;
        }
        for t in 0..12 {
            px[(70 + t) * w + 75 + t / 2] += 900.0;
        }
        let sky = vec![100.0f32; w * h];
        let run = |local: bool, iters: usize| {
            let mut frame = Frame::new(w, h, px.clone(), FrameMeta::default());
            let n =
                search_cosmics(&mut frame, &sky, 3.5, 1.0, &PreprocessConfig { cosmic_iters: iters, ..cfg() }, local);
            (n, frame)
        };
        let ((n_local, local), (n_full, full)) = (run(true, 4), run(false, 4));
        assert_eq!((n_local, &local.valid), (n_full, &full.valid));
        assert!(local.pixels.iter().zip(&full.pixels).all(|(a, b)| a.to_bits() == b.to_bits()));
        // The later rounds found more, so the comparison covers them.
        let (n_first_round, _) = run(true, 1);
        assert!(n_first_round < n_full && n_full > 100, "{n_first_round} after one round, {n_full} after four");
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
