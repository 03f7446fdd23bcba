//! Preprocessing of one pass: calibration, the paper's crop + center + resize "control", and the
//! 16 transforms it evaluates, run as a configured chain of named steps.
//!
//! `run_pass` takes the frames of a pass and returns the processed frames, the frames it rejected
//! (with the reason), a `Decision` for every step on every frame (ran / skipped / rejected / warning,
//! why, and the numbers behind it) and the wall time per step. Per-frame steps run in parallel over
//! frames with rayon; `crop_center_resize` (`window`) is the one pass-level step (one window size for the whole
//! pass, so apparent size stays consistent from frame to frame).
//!
//! Output units: pixels stay linear and in the input's units (ADU after calibration), background
//! subtracted when `calibrate` ran — no normalisation; the trainer normalises. Masked pixels keep
//! `valid = false` and hold a neighbourhood fill, never NaN. Each output's `meta.crop` maps its
//! pixels back to the source frame.
//!
//! Pure: no filesystem, no logging; the only clock read is the per-step wall time reported in
//! `timings`, which never influences a result. The `satd preprocess` command
//! (`commands::preprocess`) does the IO.

pub mod calibrate;
pub mod chain;
pub mod crop;
pub mod filters;
pub mod gaussian;
mod median25;
pub mod nlm;
pub mod noise;
mod parts;
mod simd;
pub mod stack;
pub mod transforms;
mod window;

use crate::clock::{Clock, ManualClock};

use rayon::prelude::*;
use serde::Serialize;

pub use calibrate::Calibration;
pub use chain::{BlurMethod, Chain, Step, RECOMMENDED_CHAIN, STEP_NAMES};
pub use crop::ObjectInfo;

use crate::frame::Frame;

/// Preprocessing settings. Every field is documented as it appears in `[preprocess]` of satd.toml.
#[derive(Clone, Debug, PartialEq, Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PreprocessConfig {
    /// The chain, one step per entry (`name` or `name(key=value, ...)`). Default: the paper's
    /// recommendation, `["calibrate", "crop_center_resize", "denoise", "gaussian_blur"]`.
    /// `gaussian_blur(sigma=2)` is an exact Gaussian (sampled kernel over ±4σ, OpenCV
    /// GaussianBlur's conventions); `gaussian_blur(sigma=2, method=box)` is Pillow's three-box
    /// approximation, which the paper's transform used.
    pub chain: Vec<String>,
    /// Output side in pixels of `crop_center_resize` and `resize` when the step gives none (the
    /// paper's control resolution, 512).
    pub size: usize,
    /// Run `denoise` only on frames whose estimated noise σ (Immerkær) exceeds this, in data units
    /// (ADU after calibration; 8-bit LSB for 8-bit sources). Default 1.0.
    pub denoise_noise_threshold: f64,
    /// `denoise` without an explicit `h` uses h = this × the frame's estimated noise σ. Default 1.0.
    pub denoise_h_factor: f64,
    /// Background mesh cell side in pixels (Source Extractor's BACK_SIZE). Default 64.
    pub background_mesh: usize,
    /// Median filter over the background mesh, in cells (BACK_FILTERSIZE). Default 3.
    pub background_filter: usize,
    /// κ of the κσ clipping of background cells and sky statistics. Default 3.0.
    pub sigma_clip: f64,
    /// Iterations of κσ clipping. Default 5.
    pub sigma_clip_iters: usize,
    /// A cosmic ray / hot pixel exceeds its 3×3 median, and the sharpness the PSF allows, by this
    /// many local σ (read + sky + Poisson); its neighbours by half as many. Default 6.0.
    pub cosmic_sigma: f64,
    /// FWHM in pixels of the sharpest real detail (the PSF): a cosmic ray or hot pixel is what is
    /// sharper than this allows (see `calibrate::remove_cosmics`). Below the true PSF is safe (the
    /// bound only loosens); above it, sharp real detail is taken for hits. Default 2.0 (the
    /// simulator's reference PSF is 2.5).
    pub cosmic_psf_fwhm: f64,
    /// Detect-and-repair iterations for cosmic rays. Default 3.
    pub cosmic_iters: usize,
    /// A pixel is a hot-pixel candidate in a frame when it exceeds its 3×3 median by this many
    /// local σ; hot when it is a candidate in at least half the frames of the pass. Default 5.0.
    pub hot_sigma: f64,
    /// Reject a frame when more than this fraction of its pixels is saturated. Default 0.5.
    pub max_saturated_fraction: f64,
    /// Object detection threshold, in sky σ of the binned frame. Default 5.0.
    pub detect_sigma: f64,
    /// Smallest object, in detection bins (up to 4×4 pixels each). Default 2.
    pub min_object_bins: usize,
    /// Components more elongated than this (√ of the moment eigenvalue ratio) are streaks. Default 8.
    pub max_elongation: f64,
    /// Components join the object (the brightest component) when their bounding boxes come within
    /// `part_gap_px` pixels, or `part_gap_fraction` of the object's extent when that is larger: a
    /// satellite's dim bus, wings on booms and antennas are separate components above the
    /// threshold. Booms are short against the whole object, and a stray source (a cosmic-ray residue
    /// 14 bins off the object's corner on a Mitsuba pass) joined at 0.5. Defaults 8.0 and 0.25.
    pub part_gap_px: f64,
    pub part_gap_fraction: f64,
    /// Warn when object extents in one pass differ by more than this factor. Default 2.0.
    pub size_ratio_warn: f64,
    /// Most frames of one pass that are read and trained on; a longer pass (a video of thousands
    /// of frames) uses this many, evenly spaced in time (`pipeline::evenly_spaced`), so memory
    /// is bounded by the cap and not by the pass. Default 128 (a pass is about 32 frames).
    pub max_frames: usize,
}

impl Default for PreprocessConfig {
    fn default() -> Self {
        PreprocessConfig {
            chain: RECOMMENDED_CHAIN.iter().map(|s| s.to_string()).collect(),
            size: 512,
            denoise_noise_threshold: 1.0,
            denoise_h_factor: 1.0,
            background_mesh: 64,
            background_filter: 3,
            sigma_clip: 3.0,
            sigma_clip_iters: 5,
            cosmic_sigma: 6.0,
            cosmic_psf_fwhm: 2.0,
            cosmic_iters: 3,
            hot_sigma: 5.0,
            max_saturated_fraction: 0.5,
            detect_sigma: 5.0,
            min_object_bins: 2,
            max_elongation: 8.0,
            part_gap_px: 8.0,
            part_gap_fraction: 0.25,
            size_ratio_warn: 2.0,
            max_frames: 128,
        }
    }
}

/// Errors of the preprocessing stage. Bad frames are not errors: they are rejected with a reason.
#[derive(Debug, thiserror::Error)]
pub enum PreprocessError {
    #[error("unknown preprocessing step `{name}`; valid steps: {valid}")]
    UnknownStep { name: String, valid: String },
    #[error("unknown parameter `{key}` for step `{step}`; valid parameters: {valid}")]
    UnknownParameter { step: String, key: String, valid: String },
    #[error("bad value for `{key}` of step `{step}`: {reason}")]
    BadParameter { step: String, key: String, reason: String },
    #[error("cannot parse chain `{text}`: {reason}")]
    ChainSyntax { text: String, reason: String },
    #[error("every frame of the pass was rejected ({n_frames} frames); first reason: {first_reason}")]
    NoFramesLeft { n_frames: usize, first_reason: String },
}

/// What happened to one frame at one step.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Outcome {
    Ran,
    Skipped,
    /// The frame was dropped from the pass here.
    Rejected,
    /// Processed, with something the operator should know.
    Warning,
}

/// One entry of the decision log, shown in the pass manifest.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Decision {
    /// Index of the frame in the input list; `None` for pass-level decisions.
    pub frame_idx: Option<usize>,
    /// Step name, with a sub-step after a dot where one step makes several decisions
    /// (e.g. `calibrate.dark`).
    pub step: String,
    pub outcome: Outcome,
    pub reason: String,
    pub numbers: Vec<(String, f64)>,
}

impl Decision {
    fn new(
        frame_idx: Option<usize>,
        step: &str,
        outcome: Outcome,
        reason: impl Into<String>,
        numbers: Vec<(&str, f64)>,
    ) -> Self {
        Decision {
            frame_idx,
            step: step.to_string(),
            outcome,
            reason: reason.into(),
            numbers: numbers.into_iter().map(|(k, v)| (k.to_string(), v)).collect(),
        }
    }
}

/// Wall time of one chain step over the whole pass.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct StepTiming {
    pub step: String,
    pub seconds: f64,
}

/// What a pass's preprocessing decided for the pass as a whole, so that a later frame (a held-out
/// frame scored against the model, a frame of the same target arriving afterwards) lands in the
/// same crop, scale and calibration as the frames the model was trained on (`preprocess_like_pass`).
/// It travels inside the model file.
#[derive(Clone, Debug, PartialEq, Serialize, serde::Deserialize)]
pub struct PassPreprocessing {
    /// The settings the pass ran with, its chain included.
    pub config: PreprocessConfig,
    /// The window side `crop_center_resize` chose for the pass, in source pixels (None when the
    /// chain has no such step or no frame had an object).
    pub window: Option<f64>,
    /// The hot pixels voted over the pass (indices into a `detector` frame), repaired in a lone
    /// frame too, where no vote is possible.
    pub hot_pixels: Vec<usize>,
    pub detector: Option<(usize, usize)>,
    /// Each cropped frame's registered centre against its own silhouette centroid, in pass time
    /// order. A lone frame has no neighbour to register against, so it takes the offset of the
    /// pass's frames about its time (interpolated): it lands where the chain registration would
    /// have put it, not a registration offset away (5 % of the window on the tiny pass).
    #[serde(default)]
    pub registration: Vec<RegistrationOffset>,
    /// The median sky noise σ the pass's frames were detected at (data units after calibration);
    /// a lone frame is detected at no less, so it sees the object its pass saw.
    #[serde(default)]
    pub detection_sigma: Option<f64>,
}

/// Where registration moved one frame's crop centre from its silhouette centroid (source pixels).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, serde::Deserialize)]
pub struct RegistrationOffset {
    /// Frame time (Unix seconds), when the frame had one.
    pub unix_s: Option<f64>,
    pub dx: f64,
    pub dy: f64,
    /// The registered crop centre itself (source pixels): the pass's drift track, which places a
    /// lone frame whose object is too faint to detect.
    #[serde(default)]
    pub centre: Option<[f64; 2]>,
}

/// The result of `run_pass`.
#[derive(Clone, Debug)]
pub struct PreprocessedPass {
    /// Processed frames, in input order, rejected ones left out.
    pub frames: Vec<Frame>,
    /// For each processed frame, its index in the input list.
    pub frame_idx: Vec<usize>,
    /// (input index, reason) of every rejected frame.
    pub rejected: Vec<(usize, String)>,
    pub decisions: Vec<Decision>,
    pub timings: Vec<StepTiming>,
    /// The pass-level decisions a later frame must repeat.
    pub record: PassPreprocessing,
}

/// One frame travelling through the chain.
pub(super) struct Work {
    idx: usize,
    pub(super) frame: Frame,
    pub(super) rejected: Option<String>,
    decisions: Vec<Decision>,
}

impl Work {
    pub(super) fn decide(
        &mut self,
        step: &str,
        outcome: Outcome,
        reason: impl Into<String>,
        numbers: Vec<(&str, f64)>,
    ) {
        self.decisions.push(Decision::new(Some(self.idx), step, outcome, reason, numbers));
    }

    pub(super) fn reject(&mut self, step: &str, reason: String) {
        self.decide(step, Outcome::Rejected, reason.clone(), vec![]);
        self.rejected = Some(reason);
    }
}

/// Run `chain` over the frames of one pass, timing each step on `clock`. Fails only when no
/// frame survives.
pub fn run_pass(
    frames: Vec<Frame>,
    chain: &Chain,
    calib: &Calibration,
    cfg: &PreprocessConfig,
    clock: &dyn Clock,
) -> Result<PreprocessedPass, PreprocessError> {
    run_pass_with(frames, chain, calib, cfg, None, clock)
}

/// One frame through the preprocessing a pass recorded: the same chain and settings, the pass's
/// crop window side and hot-pixel map, the object centred by the same rule (its silhouette's
/// centroid: alone, a frame has no neighbours to be registered against). Returns the processed
/// frame and its decisions, or `Err(reason)` when the frame is rejected (no object, saturated…).
pub fn preprocess_like_pass(
    frame: Frame,
    record: &PassPreprocessing,
    calib: &Calibration,
) -> Result<(Frame, Vec<Decision>), PreprocessError> {
    let chain = Chain::from_list(&record.config.chain)?;
    // One frame's step timings are not reported: a clock that stands still serves.
    let mut out = run_pass_with(vec![frame], &chain, calib, &record.config, Some(record), &ManualClock::at(0.0))?;
    let frame = out.frames.pop().ok_or_else(|| PreprocessError::NoFramesLeft {
        n_frames: 1,
        first_reason: out.rejected.first().map(|r| r.1.clone()).unwrap_or_default(),
    })?;
    Ok((frame, out.decisions))
}

/// `run_pass`, with the pass-level decisions taken from `replay` instead of made from the frames.
fn run_pass_with(
    frames: Vec<Frame>,
    chain: &Chain,
    calib: &Calibration,
    cfg: &PreprocessConfig,
    replay: Option<&PassPreprocessing>,
    clock: &dyn Clock,
) -> Result<PreprocessedPass, PreprocessError> {
    let n_frames = frames.len();
    let mut record = PassPreprocessing {
        config: cfg.clone(),
        window: None,
        hot_pixels: Vec::new(),
        detector: None,
        registration: Vec::new(),
        detection_sigma: None,
    };
    let mut works: Vec<Work> = frames
        .into_iter()
        .enumerate()
        .map(|(idx, frame)| Work { idx, frame, rejected: None, decisions: Vec::new() })
        .collect();
    let mut pass_decisions = Vec::new();
    let mut timings = Vec::new();

    let t = clock.now_s();
    works.par_iter_mut().for_each(sanitize);
    timings.push(StepTiming { step: "sanitize".into(), seconds: clock.now_s() - t });

    for step in &chain.steps {
        let t = clock.now_s();
        if let Step::CropCenterResize { size, window, margin } = step {
            let window = replay.and_then(|r| r.window).or(window.map(|w| w as f64));
            let replayed = replay.map(|r| (r.registration.as_slice(), r.detection_sigma.unwrap_or(0.0)));
            let size = size.unwrap_or(cfg.size);
            (record.window, record.registration, record.detection_sigma) =
                window::crop_center_resize(&mut works, size, window, *margin, replayed, cfg, &mut pass_decisions);
        } else if let Step::Calibrate = step {
            let hot = replay.map(|r| (r.hot_pixels.as_slice(), r.detector));
            (record.hot_pixels, record.detector) = calibrate_pass(&mut works, calib, cfg, hot, &mut pass_decisions);
        } else {
            works.par_iter_mut().filter(|w| w.rejected.is_none()).for_each(|w| apply_step(w, step, cfg));
        }
        timings.push(StepTiming { step: step.to_string(), seconds: clock.now_s() - t });
    }

    // Last line of defence for "never NaN in an output": any non-finite value is masked and zeroed.
    for w in works.iter_mut().filter(|w| w.rejected.is_none()) {
        let mut n_bad = 0;
        for (p, v) in w.frame.pixels.iter_mut().zip(w.frame.valid.iter_mut()) {
            if !p.is_finite() {
                *p = 0.0;
                *v = false;
                n_bad += 1;
            }
        }
        if n_bad > 0 {
            w.decide("output", Outcome::Warning, "non-finite values masked", vec![("n_pixels", n_bad as f64)]);
        }
    }

    let mut out = PreprocessedPass {
        frames: Vec::new(),
        frame_idx: Vec::new(),
        rejected: Vec::new(),
        decisions: pass_decisions,
        timings,
        record,
    };
    for w in works {
        out.decisions.extend(w.decisions);
        match w.rejected {
            Some(reason) => out.rejected.push((w.idx, reason)),
            None => {
                out.frame_idx.push(w.idx);
                out.frames.push(w.frame);
            }
        }
    }
    if out.frames.is_empty() {
        let first_reason = out.rejected.first().map(|r| r.1.clone()).unwrap_or_else(|| "no frames given".into());
        return Err(PreprocessError::NoFramesLeft { n_frames, first_reason });
    }
    Ok(out)
}

/// Mask NaN/±inf and fill masked pixels; reject frames that are empty, inconsistent or all masked.
fn sanitize(w: &mut Work) {
    let f = &mut w.frame;
    if f.width == 0 || f.height == 0 || f.pixels.len() != f.width * f.height || f.valid.len() != f.pixels.len() {
        let reason = format!("inconsistent frame: {}×{} with {} pixels", f.width, f.height, f.pixels.len());
        return w.reject("sanitize", reason);
    }
    let mut n_nan = 0;
    for (p, v) in f.pixels.iter_mut().zip(f.valid.iter_mut()) {
        if !p.is_finite() {
            *v = false;
            n_nan += 1;
        }
    }
    let n_masked = f.n_masked();
    if n_masked == f.pixels.len() {
        return w.reject("sanitize", "no valid pixel (all masked or NaN)".into());
    }
    calibrate::fill_masked(&mut f.pixels, &f.valid, f.width, f.height);
    if n_nan > 0 {
        w.decide(
            "sanitize",
            Outcome::Warning,
            "non-finite pixels masked and filled",
            vec![("n_nonfinite", n_nan as f64)],
        );
    }
}

/// Run one per-frame step on one frame and record the decision.
fn apply_step(w: &mut Work, step: &Step, cfg: &PreprocessConfig) {
    match frame_step(&mut w.frame, w.idx, step, cfg) {
        Ok(decisions) => w.decisions.extend(decisions),
        Err(reason) => w.reject(step.name(), reason),
    }
}

/// One per-frame step: the decisions it made, or `Err(reason)` to reject the frame.
fn frame_step(f: &mut Frame, idx: usize, step: &Step, cfg: &PreprocessConfig) -> Result<Vec<Decision>, String> {
    let name = step.name();
    let (width, height) = (f.width, f.height);
    let one =
        |outcome, why: &str, numbers: Vec<(&str, f64)>| Ok(vec![Decision::new(Some(idx), name, outcome, why, numbers)]);
    match step {
        // Pass-level steps: `run_pass` runs them over all frames at once and never sends them here.
        Step::Calibrate => return Ok(vec![]),
        Step::CropCenterResize { .. } => return Ok(vec![]),
        Step::Rotate { angle } => {
            let (p, v) = transforms::rotate(&f.pixels, &f.valid, width, height, *angle);
            (f.pixels, f.valid) = (p, v);
            calibrate::fill_masked(&mut f.pixels, &f.valid, width, height);
            let why = if f.meta.crop.is_some() {
                "rotated; the crop record does not include the rotation"
            } else {
                "rotated"
            };
            return one(
                if f.meta.crop.is_some() { Outcome::Warning } else { Outcome::Ran },
                why,
                vec![("angle_deg", *angle)],
            );
        }
        Step::Crop { width: cw, height: ch, x, y } => {
            let x0 = x.unwrap_or((width as f64 - *cw as f64) / 2.0);
            let y0 = y.unwrap_or((height as f64 - *ch as f64) / 2.0);
            crop::apply_window(f, x0, y0, *cw as f64, *ch as f64, *cw, *ch);
            return one(Outcome::Ran, "cropped", vec![("x0", x0), ("y0", y0)]);
        }
        Step::Center => {
            let o = crop::detect_object(f, cfg)?;
            let (x0, y0) = (o.cx - width as f64 / 2.0, o.cy - height as f64 / 2.0);
            crop::apply_window(f, x0, y0, width as f64, height as f64, width, height);
            calibrate::fill_masked(&mut f.pixels, &f.valid, width, height);
            return one(Outcome::Ran, "object centred", vec![("cx", o.cx), ("cy", o.cy)]);
        }
        Step::Resize { width: rw, height: rh } => {
            let (ow, oh) = (rw.unwrap_or(cfg.size), rh.or(*rw).unwrap_or(cfg.size));
            crop::apply_window(f, 0.0, 0.0, width as f64, height as f64, ow, oh);
            return one(Outcome::Ran, "resized", vec![("width", ow as f64), ("height", oh as f64)]);
        }
        Step::Denoise { h, template, search, force } => {
            let sigma = noise::immerkaer_sigma(&f.pixels, &f.valid, width, height).unwrap_or(0.0);
            if !force && sigma <= cfg.denoise_noise_threshold {
                let why = format!("noise σ {sigma:.3} ≤ threshold {}", cfg.denoise_noise_threshold);
                return one(Outcome::Skipped, &why, vec![("noise_sigma", sigma)]);
            }
            let h = h.unwrap_or(cfg.denoise_h_factor * sigma);
            if !(h > 0.0) {
                return one(Outcome::Skipped, "h = 0 (noise-free frame)", vec![("noise_sigma", sigma)]);
            }
            let p = nlm::NlmParams { h, template: *template, search: *search };
            f.pixels = nlm::nlm_denoise(&f.pixels, width, height, &p);
            return one(Outcome::Ran, "noise above threshold", vec![("noise_sigma", sigma), ("h", h)]);
        }
        Step::Exposure { gamma, gain } => {
            let s = transforms::full_scale(&f.meta, &f.pixels, &f.valid);
            transforms::exposure(&mut f.pixels, *gamma, *gain, s);
        }
        Step::EdgeEnhance => {
            f.pixels = filters::kernel3x3(&f.pixels, width, height, &filters::EDGE_ENHANCE.0, filters::EDGE_ENHANCE.1)
        }
        Step::Sharpen => {
            f.pixels = filters::kernel3x3(&f.pixels, width, height, &filters::SHARPEN.0, filters::SHARPEN.1)
        }
        Step::Smooth => f.pixels = filters::kernel3x3(&f.pixels, width, height, &filters::SMOOTH.0, filters::SMOOTH.1),
        Step::Negative => {
            let s = transforms::full_scale(&f.meta, &f.pixels, &f.valid);
            transforms::negative(&mut f.pixels, s);
        }
        Step::ContrastStretch { low, high } => {
            let lo = transforms::percentile(&f.pixels, &f.valid, *low);
            let hi = transforms::percentile(&f.pixels, &f.valid, *high);
            let s = transforms::full_scale(&f.meta, &f.pixels, &f.valid);
            match (lo, hi) {
                (Some(lo), Some(hi)) if transforms::contrast_stretch(&mut f.pixels, lo, hi, s).is_some() => {
                    return one(
                        Outcome::Ran,
                        "stretched",
                        vec![("in_low", lo), ("in_high", hi), ("out_max", s as f64)],
                    );
                }
                _ => return one(Outcome::Skipped, "flat frame: percentiles coincide", vec![]),
            }
        }
        Step::LogTransform { gain } => {
            let s = transforms::full_scale(&f.meta, &f.pixels, &f.valid);
            transforms::log_transform(&mut f.pixels, *gain, s);
        }
        Step::ModeFilter { size, levels } => {
            if *levels == 0 {
                f.pixels = filters::mode_filter(&f.pixels, width, height, *size);
            } else {
                let (pixels, n_changed) = filters::mode_filter_binned(&f.pixels, width, height, *size, *levels);
                f.pixels = pixels;
                return one(
                    Outcome::Ran,
                    "mode over equal bins of the frame's range",
                    vec![("levels", *levels as f64), ("n_changed", n_changed as f64)],
                );
            }
        }
        Step::MinFilter { size } => f.pixels = filters::min_filter(&f.pixels, width, height, *size),
        Step::MaxFilter { size } => f.pixels = filters::max_filter(&f.pixels, width, height, *size),
        Step::MedianFilter { size } => f.pixels = filters::median_filter(&f.pixels, width, height, *size),
        Step::GaussianBlur { sigma, method: BlurMethod::Exact } => {
            f.pixels = gaussian::gaussian_blur(&f.pixels, width, height, *sigma)
        }
        Step::GaussianBlur { sigma, method: BlurMethod::Box } => {
            f.pixels = filters::gaussian_blur_box(&f.pixels, width, height, *sigma)
        }
        Step::PepperNoise { amount, seed } => {
            // One stream per frame, so frames do not share a noise pattern.
            let n = transforms::pepper_noise(&mut f.pixels, *amount, seed.wrapping_add(idx as u64), 0.0);
            return one(Outcome::Ran, "pepper noise added", vec![("n_pixels", n as f64)]);
        }
    }
    one(Outcome::Ran, "applied", vec![])
}

/// The detector size (width, height) a hot-pixel map indexes: that of the first frame through
/// calibration's first stage; `None` when no frame got through it.
type DetectorSize = Option<(usize, usize)>;

/// Calibration of the pass: stage 1 per frame, the hot-pixel vote over the pass (or the recorded
/// map of `replay`, for frames of that detector size), stage 2 per frame. Returns the hot pixels
/// used and the detector size they index.
fn calibrate_pass(
    works: &mut [Work],
    calib: &Calibration,
    cfg: &PreprocessConfig,
    replay: Option<(&[usize], DetectorSize)>,
    pass_decisions: &mut Vec<Decision>,
) -> (Vec<usize>, DetectorSize) {
    let stage1: Vec<Option<calibrate::Stage1>> = works
        .par_iter_mut()
        .map(|w| {
            if w.rejected.is_some() {
                return None;
            }
            match calibrate::calibrate_stage1(&mut w.frame, calib, cfg) {
                Ok(s1) => Some(s1),
                Err(reason) => {
                    w.reject("calibrate", reason);
                    None
                }
            }
        })
        .collect();
    // The vote needs one detector geometry: frames of another size get no pass map.
    let size_of = |w: &Work| (w.frame.width, w.frame.height);
    let common = works.iter().zip(&stage1).find(|(_, s)| s.is_some()).map(|(w, _)| size_of(w));
    let voters: Vec<&[u32]> = works
        .iter()
        .zip(&stage1)
        .filter_map(|(w, s)| s.as_ref().filter(|_| Some(size_of(w)) == common).map(|s| s.hot_candidates.as_slice()))
        .collect();
    let (hot, outcome, why) = match replay {
        Some((recorded, detector)) if detector.is_some() && detector == common => {
            (recorded.to_vec(), Outcome::Ran, "hot pixels as voted over the pass the model was trained on")
        }
        Some(_) => (Vec::new(), Outcome::Skipped, "the recorded pass had another detector size: no hot-pixel map"),
        None if voters.len() < 3 => (Vec::new(), Outcome::Skipped, "fewer than 3 frames: no pass-level hot-pixel vote"),
        None => (
            common.map(|(cw, ch)| calibrate::hot_pixel_vote(&voters, cw * ch)).unwrap_or_default(),
            Outcome::Ran,
            "hot pixels voted over the pass",
        ),
    };
    pass_decisions.push(Decision::new(
        None,
        "calibrate.hot_pixels",
        outcome,
        why,
        vec![("n_hot", hot.len() as f64), ("n_voters", voters.len() as f64)],
    ));
    works.par_iter_mut().zip(stage1.into_par_iter()).for_each(|(w, s1)| {
        let Some(s1) = s1 else { return };
        let hot_here: &[usize] = if Some(size_of(w)) == common { &hot } else { &[] };
        let report = calibrate::calibrate_stage2(&mut w.frame, s1, hot_here, cfg);
        for e in report.entries {
            let outcome = if e.ran { Outcome::Ran } else { Outcome::Skipped };
            w.decisions.push(Decision {
                frame_idx: Some(w.idx),
                step: format!("calibrate.{}", e.step),
                outcome,
                reason: e.why,
                numbers: e.numbers,
            });
        }
    });
    (hot, common)
}
