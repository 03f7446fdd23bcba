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
        self.entries.push((
            step.into(),
            ran,
            why.into(),
            numbers.into_iter().map(|(k, v)| (k.to_string(), v)).collect(),
        ));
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
            let mut n_sat = 0usize;
            for (p, v) in frame.pixels.iter().zip(frame.valid.iter_mut()) {
                if *v && *p >= level {
                    *v = false;
                    n_sat += 1;
                }
            }
            let fraction = n_sat as f64 / n.max(1) as f64;
            report.push(
                "saturation",
                true,
                format!("level from {source}"),
                vec![("level", level as f64), ("n_saturated", n_sat as f64)],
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

/// Detect and repair cosmic-ray hits and hot pixels; returns the number of pixels repaired.
///
/// Candidates stand `cosmic_sigma` local σ above their 3×3 median (a cheap, vectorised full-frame
/// pass). A candidate is confirmed when it is sharper than the PSF allows (`PsfBound`, PSF of
/// `cosmic_psf_fwhm`) by `cosmic_sigma` σ; the 8 neighbours of a hit are tested at half that
/// (L.A.Cosmic's sigfrac). Hits are repaired and the search repeated `cosmic_iters` times, since a
/// repaired core uncovers its wings; finally line-like groups of hits are completed along their
/// track (`complete_tracks`).
///
/// Measured on the simulator's reference pass (32 frames, 779 hot/cosmic pixels inside the crops,
/// tests/preprocess_fixtures.rs): 0 left, 0.12 % of the satellite's pixels masked without an
/// artefact under them. The median-based L.A.Cosmic variant this replaced (excess over the 5×5
/// median against objlim × fine structure) left 5 and masked 1.25 %: on the satellite's texture
/// the fine structure is large, so faint hits there passed, and sharp texture was taken.
pub fn remove_cosmics(frame: &mut Frame, sky: &[f32], sky_sigma: f64, gain: f64, cfg: &PreprocessConfig) -> usize {
    search_cosmics(frame, sky, sky_sigma, gain, cfg, true)
}

/// `remove_cosmics`, with the rounds after the first searching only near the last repairs
/// (`local`) or, for the test that shows the two agree, the whole frame again.
fn search_cosmics(
    frame: &mut Frame,
    sky: &[f32],
    sky_sigma: f64,
    gain: f64,
    cfg: &PreprocessConfig,
    local: bool,
) -> usize {
    let (w, h) = (frame.width, frame.height);
    let noise = NoiseModel::new(sky_sigma, gain);
    let psf = PsfBound::new(cfg.cosmic_psf_fwhm);
    let k = cfg.cosmic_sigma as f32;
    let mut all_hits = Vec::new();
    let mut is_hit = vec![false; w * h];
    // Pixels whose test can have changed since the last round (None: the whole frame). A pixel's
    // test reads its 3×3 median and `sharper`'s pixels, all within 2 px, so a pixel farther than
    // 2 px from every repaired one gets the same answer as in the round before: the search after
    // the first round looks only near the last repairs, with exactly the full search's result.
    let mut region: Option<Vec<usize>> = None;
    for _ in 0..cfg.cosmic_iters.max(1) {
        let px = &frame.pixels;
        let confirm = |i: usize, k: f32| psf.sharper(px, w, h, i, sky[i], noise, k);
        let candidates = match &region {
            None => above_median(px, &frame.valid, &median_filter(px, w, h, 3), sky, noise, k, w),
            Some(near) => near
                .iter()
                .copied()
                .filter(|&i| frame.valid[i] && stands_out(px[i], median3_at(px, w, h, i), sky[i], noise, k * k))
                .collect(),
        };
        let mut hits: Vec<usize> = candidates.into_par_iter().filter(|&i| !is_hit[i] && confirm(i, k)).collect();
        for &i in &hits {
            is_hit[i] = true;
        }
        let mut grown = Vec::new();
        for &i in &hits {
            for j in neighbours_8(i, w, h) {
                if !is_hit[j] && frame.valid[j] && confirm(j, k / 2.0) {
                    is_hit[j] = true;
                    grown.push(j);
                }
            }
        }
        hits.extend(grown);
        if hits.is_empty() {
            break;
        }
        repair(frame, &hits, &is_hit, sky);
        if local {
            region = Some(within_2px(&hits, w, h));
        }
        all_hits.extend(hits);
    }
    all_hits.len() + complete_tracks(frame, &all_hits, &mut is_hit, sky, noise, k)
}

/// The sharpness a real image can have. The image is a non-negative scene convolved with the PSF
/// (Gaussian of σ = FWHM / 2.355; pixel integration only blurs further), so along any direction
/// the second difference D₁ = I − (I₋₁ + I₊₁) / 2 is bounded by what a point source centred on the
/// pixel gives, whatever the rest of the scene is:
/// - D₁ ≤ c · (I − sky), with c = 1 − r₁ and r_d = e^(−d²/2σ²) the PSF at the neighbour distance;
/// - D₁ ≤ κ · D₂, with D₂ = I − (I₋₂ + I₊₂) / 2 (the pixels two steps out) and κ = c / (1 − r₂):
///   on a bright plateau this is the tight one (D₂ measures how much of I is a peak at all).
/// Distances are 1 and 2 on the axes, √2 and 2√2 on the diagonals. A cosmic ray or hot pixel is
/// not convolved with the PSF and breaks the bounds: a single pixel has D₁ ≈ D₂ ≈ its deposit, a
/// track has D₁ ≈ its deposit across the track. A pixel is taken when its largest excess over the
/// tighter bound exceeds k times that excess's own noise; a real feature exceeds it only by noise.
#[derive(Clone, Copy)]
struct PsfBound {
    /// (c, κ) on the axes and on the diagonals.
    axis: (f32, f32),
    diag: (f32, f32),
}

impl PsfBound {
    fn new(fwhm: f64) -> Self {
        let sigma = (fwhm / (8.0 * std::f64::consts::LN_2).sqrt()).max(1e-3);
        let r = |d2: f64| (-d2 / (2.0 * sigma * sigma)).exp();
        let pair = |d2: f64| ((1.0 - r(d2)) as f32, ((1.0 - r(d2)) / (1.0 - r(4.0 * d2))) as f32);
        PsfBound { axis: pair(1.0), diag: pair(2.0) }
    }

    /// Whether pixel `i` is sharper than the PSF allows by more than `k` σ in some direction.
    fn sharper(self, px: &[f32], w: usize, h: usize, i: usize, sky: f32, noise: NoiseModel, k: f32) -> bool {
        let (x, y) = ((i % w) as isize, (i / w) as isize);
        let v = px[i];
        let var_v = noise.variance(v, sky);
        let at = |x: isize, y: isize| {
            (x >= 0 && y >= 0 && x < w as isize && y < h as isize).then(|| px[y as usize * w + x as usize])
        };
        let directions =
            [((1isize, 0isize), self.axis), ((0, 1), self.axis), ((1, 1), self.diag), ((1, -1), self.diag)];
        for ((dx, dy), (c, kappa)) in directions {
            let (Some(a), Some(b)) = (at(x - dx, y - dy), at(x + dx, y + dy)) else { continue };
            let d1 = v - 0.5 * (a + b);
            let mut bound = c * (v - sky).max(0.0);
            let mut far_var = 0.0;
            if let (Some(a2), Some(b2)) = (at(x - 2 * dx, y - 2 * dy), at(x + 2 * dx, y + 2 * dy)) {
                let by_d2 = kappa * (v - 0.5 * (a2 + b2)).max(0.0);
                if by_d2 < bound {
                    bound = by_d2;
                    far_var = 0.25 * kappa * kappa * (noise.variance(a2, sky) + noise.variance(b2, sky));
                }
            }
            let excess = d1 - bound;
            if excess <= 0.0 {
                continue;
            }
            // Noise of the excess, to first order (the bound's own share of I is folded in).
            let var =
                (1.0 - c) * (1.0 - c) * var_v + 0.25 * (noise.variance(a, sky) + noise.variance(b, sky)) + far_var;
            if excess * excess > k * k * var {
                return true;
            }
        }
        false
    }
}

/// Read + Poisson noise in ADU at a level above the sky.
#[derive(Clone, Copy)]
struct NoiseModel {
    read_var: f32,
    inv_gain: f32,
}

impl NoiseModel {
    fn new(sky_sigma: f64, gain: f64) -> Self {
        NoiseModel { read_var: (sky_sigma * sky_sigma) as f32, inv_gain: (1.0 / gain) as f32 }
    }

    #[inline]
    fn variance(self, level: f32, sky: f32) -> f32 {
        self.read_var + (level - sky).max(0.0) * self.inv_gain
    }
}

/// The pixels within 2 px (Chebyshev) of any of `hits`, in index order.
fn within_2px(hits: &[usize], w: usize, h: usize) -> Vec<usize> {
    let mut near = Vec::with_capacity(hits.len() * 25);
    for &i in hits {
        let (x, y) = (i % w, i / w);
        for yy in y.saturating_sub(2)..(y + 3).min(h) {
            near.extend(yy * w + x.saturating_sub(2)..yy * w + (x + 3).min(w));
        }
    }
    near.sort_unstable();
    near.dedup();
    near
}

/// The 3×3 median at pixel `i`, edges replicated: `median_filter(.., 3)`'s value there.
fn median3_at(px: &[f32], w: usize, h: usize, i: usize) -> f32 {
    let (x, y) = ((i % w) as isize, (i / w) as isize);
    let mut window = [0.0f32; 9];
    for (k, v) in window.iter_mut().enumerate() {
        let (dx, dy) = ((k % 3) as isize - 1, (k / 3) as isize - 1);
        let (xx, yy) = ((x + dx).clamp(0, w as isize - 1), (y + dy).clamp(0, h as isize - 1));
        *v = px[yy as usize * w + xx as usize];
    }
    *window.select_nth_unstable_by(4, f32::total_cmp).1
}

/// Whether a pixel of value `p` stands out from its 3×3 median `m` by more than √`k2` σ.
#[inline(always)]
fn stands_out(p: f32, m: f32, sky: f32, noise: NoiseModel, k2: f32) -> bool {
    let e = p - m;
    (e > 0.0) & (e * e > k2 * noise.variance(m, sky).max(1e-12))
}

/// Valid pixels more than `k` σ above their 3×3 median `m3`, in index order. The test is squared
/// (e > 0 and e² > k²σ²) so the row loop has no square root and vectorises.
fn above_median(
    px: &[f32],
    valid: &[bool],
    m3: &[f32],
    sky: &[f32],
    noise: NoiseModel,
    k: f32,
    w: usize,
) -> Vec<usize> {
    let k2 = k * k;
    px.par_chunks(w.max(1))
        .enumerate()
        .flat_map_iter(|(y, row)| {
            let o = y * w;
            let (m, s, v) = (&m3[o..o + row.len()], &sky[o..o + row.len()], &valid[o..o + row.len()]);
            let mut flag = vec![false; row.len()];
            for ((((f, &p), &m), &s), &v) in flag.iter_mut().zip(row).zip(m).zip(s).zip(v) {
                *f = v & stands_out(p, m, s, noise, k2);
            }
            flag.into_iter().enumerate().filter(|&(_, f)| f).map(move |(x, _)| o + x)
        })
        .collect()
}

/// The in-frame 8-neighbours of pixel `i`.
fn neighbours_8(i: usize, w: usize, h: usize) -> impl Iterator<Item = usize> {
    let (x, y) = ((i % w) as isize, (i / w) as isize);
    NEIGHBOURS_8.iter().filter_map(move |&(dx, dy)| {
        let (nx, ny) = (x + dx, y + dy);
        (nx >= 0 && ny >= 0 && nx < w as isize && ny < h as isize).then(|| ny as usize * w + nx as usize)
    })
}

/// Completion of tracks: a cosmic ray that crosses the detector at a slant deposits charge in
/// every pixel its straight path crosses, and where the path runs over the satellite's texture the
/// faint pixels between the detected ones pass every local test. A group of ≥ 3 connected hits
/// that is line-like (√ of the moment eigenvalue ratio ≥ 2) is taken as a track: its principal
/// axis is fitted, and every pixel whose centre lies within 0.65 px of that axis (a diagonal
/// track's side neighbours are at 0.71), from one pixel before the first hit to one after the
/// last, is masked and repaired. Returns the pixels added.
fn complete_tracks(
    frame: &mut Frame,
    hits: &[usize],
    is_hit: &mut [bool],
    sky: &[f32],
    noise: NoiseModel,
    k_sigma: f32,
) -> usize {
    let (w, h) = (frame.width, frame.height);
    let mut seen: std::collections::HashSet<usize> = std::collections::HashSet::new();
    let mut added = Vec::new();
    let mut retouch = Vec::new();
    for &start in hits {
        if !seen.insert(start) {
            continue;
        }
        let first_added = added.len();
        let mut group = vec![start];
        let mut k = 0;
        while k < group.len() {
            for j in neighbours_8(group[k], w, h) {
                if is_hit[j] && seen.insert(j) {
                    group.push(j);
                }
            }
            k += 1;
        }
        if group.len() < 3 {
            continue;
        }
        let n = group.len() as f64;
        let centre = |i: usize| ((i % w) as f64 + 0.5, (i / w) as f64 + 0.5);
        let (mx, my) = group.iter().fold((0.0, 0.0), |(a, b), &i| (a + centre(i).0 / n, b + centre(i).1 / n));
        let (mut sxx, mut syy, mut sxy) = (0.0, 0.0, 0.0);
        for &i in &group {
            let (dx, dy) = (centre(i).0 - mx, centre(i).1 - my);
            (sxx, syy, sxy) = (sxx + dx * dx / n, syy + dy * dy / n, sxy + dx * dy / n);
        }
        let disc = ((sxx - syy).powi(2) / 4.0 + sxy * sxy).sqrt();
        let (l1, l2) = ((sxx + syy) / 2.0 + disc, (sxx + syy) / 2.0 - disc);
        if l1 < 4.0 * l2.max(1.0 / 12.0) {
            continue; // a blob, not a line
        }
        let angle = 0.5 * (2.0 * sxy).atan2(sxx - syy);
        let (ux, uy) = (angle.cos(), angle.sin());
        let along = |x: f64, y: f64| (x - mx) * ux + (y - my) * uy;
        let (t0, t1) = group.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &i| {
            let t = along(centre(i).0, centre(i).1);
            (a.min(t), b.max(t))
        });
        let (t0, t1) = (t0 - 1.0, t1 + 1.0);
        let ends = [(mx + t0 * ux, my + t0 * uy), (mx + t1 * ux, my + t1 * uy)];
        let (xa, xb) = (ends[0].0.min(ends[1].0).floor() as isize - 1, ends[0].0.max(ends[1].0).ceil() as isize + 1);
        let (ya, yb) = (ends[0].1.min(ends[1].1).floor() as isize - 1, ends[0].1.max(ends[1].1).ceil() as isize + 1);
        for y in ya.max(0)..=yb.min(h as isize - 1) {
            for x in xa.max(0)..=xb.min(w as isize - 1) {
                let (cx, cy) = (x as f64 + 0.5, y as f64 + 0.5);
                let t = along(cx, cy);
                let across = ((cx - mx) * -uy + (cy - my) * ux).abs();
                let j = y as usize * w + x as usize;
                if !(t >= t0 && t <= t1) || is_hit[j] || !frame.valid[j] {
                    continue;
                }
                // On the line: always part of the track. Up to 1.6 px off it: the other half of a
                // track that deposits on two pixel columns (an oblique hit shares its charge
                // between neighbours), taken when it stands `k_sigma` σ above the sky. Both halves are
                // sharp together but neither alone breaks the PSF bound by much, and leaving the
                // second column repaired the first from it: ~1000 ADU ridges stayed behind on a
                // Mitsuba pass's 2-px-wide tracks.
                let excess = frame.pixels[j] - sky[j];
                let stands_above =
                    excess > 0.0 && excess * excess > k_sigma * k_sigma * noise.variance(frame.pixels[j], sky[j]);
                if across <= 0.65 || (across <= 1.6 && stands_above) {
                    is_hit[j] = true;
                    added.push(j);
                }
            }
        }
        if added.len() > first_added {
            // The group's pixels were repaired from neighbours that are only now known to be
            // track: repair them again from what is left.
            retouch.extend(group.iter().copied());
        }
    }
    retouch.extend(added.iter().copied());
    repair(frame, &retouch, is_hit, sky);
    added.len()
}

const NEIGHBOURS_8: [(isize, isize); 8] = [(-1, -1), (0, -1), (1, -1), (-1, 0), (1, 0), (-1, 1), (0, 1), (1, 1)];

/// Replace `hits` and mask them: the mean of the valid non-hit 8 neighbours (exact on a linear
/// gradient, which matters inside the object), else the median of the valid non-hit 5×5
/// neighbourhood, else the sky.
fn repair(frame: &mut Frame, hits: &[usize], is_hit: &[bool], sky: &[f32]) {
    let (w, h) = (frame.width, frame.height);
    let repaired: Vec<(usize, f32)> = hits
        .iter()
        .map(|&i| {
            let (x, y) = ((i % w) as isize, (i / w) as isize);
            let usable = |xx: isize, yy: isize| {
                (xx >= 0 && yy >= 0 && xx < w as isize && yy < h as isize)
                    .then(|| yy as usize * w + xx as usize)
                    .filter(|&q| frame.valid[q] && !is_hit[q])
            };
            let (mut sum, mut n) = (0.0f32, 0);
            for (dx, dy) in NEIGHBOURS_8 {
                if let Some(q) = usable(x + dx, y + dy) {
                    sum += frame.pixels[q];
                    n += 1;
                }
            }
            if n >= 3 {
                return (i, sum / n as f32);
            }
            let mut around = Vec::with_capacity(25);
            for j in -2..=2isize {
                for k in -2..=2isize {
                    if let Some(q) = usable(x + k, y + j) {
                        around.push(frame.pixels[q]);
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
