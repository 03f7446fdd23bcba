//! Scoring a trained model against a simulated pass's ground truth (`truth/` beside the frames):
//! held-out renders against the clean noise-free images, rotation error after similarity
//! alignment, and depth error against the truth depth.
//!
//! The truth lives in the simulator's raw frame geometry; every comparison first maps it through
//! the preprocessed frame's `CropRecord` (and to the model's resolution) with the same resampling
//! preprocessing used, so the render and the truth cover the same sky. `load_truth` reads files;
//! `score` is pure.

use std::path::{Path, PathBuf};

use serde::Serialize;

use crate::frame::{Frame, FrameMeta};
use crate::ingest::{self, ReaderConfig};
use crate::preprocess::crop::apply_window;
use crate::sim::TruthFrame;
use crate::train::eval::{align_rotations, depth_error, image_metrics, ImageMetrics};
use crate::train::render::render_frame;
use crate::train::Model;

#[derive(Debug, thiserror::Error)]
pub enum TruthError {
    #[error("{path}: {reason}")]
    Read { path: PathBuf, reason: String },
}

/// The truth of one simulated frame, images included.
#[derive(Clone, Debug)]
pub struct TruthImages {
    pub frame: TruthFrame,
    /// Noise-free signal above bias and sky, ADU, seeing blur included.
    pub clean: Frame,
    /// Metres along the line of sight from the plane through the body origin.
    pub depth: Frame,
    pub mask: Frame,
}

/// A simulated pass's truth: per frame images and geometry, the object's size.
#[derive(Clone, Debug)]
pub struct PassTruth {
    pub object_size_m: f64,
    pub frames: Vec<TruthImages>,
}

#[derive(serde::Deserialize)]
struct TruthFile {
    object_size_m: f64,
    frames: Vec<TruthFrame>,
}

fn read_one(path: &Path) -> Result<Frame, TruthError> {
    let mut frames = ingest::read_frames(path, &ReaderConfig::default())
        .map_err(|e| TruthError::Read { path: path.to_path_buf(), reason: e.to_string() })?;
    if frames.is_empty() {
        return Err(TruthError::Read { path: path.to_path_buf(), reason: "no image".into() });
    }
    Ok(frames.swap_remove(0))
}

/// Reads `dir/truth.json` and the clean, depth and mask images it describes.
pub fn load_truth(dir: &Path) -> Result<PassTruth, TruthError> {
    let json_path = dir.join("truth.json");
    let text = std::fs::read_to_string(&json_path)
        .map_err(|e| TruthError::Read { path: json_path.clone(), reason: e.to_string() })?;
    let file: TruthFile =
        serde_json::from_str(&text).map_err(|e| TruthError::Read { path: json_path.clone(), reason: e.to_string() })?;
    let mut frames = Vec::with_capacity(file.frames.len());
    for f in file.frames {
        let name = format!("frame_{:03}", f.frame_idx);
        let clean = read_one(&dir.join("clean").join(format!("{name}.fits")))?;
        let depth = read_one(&dir.join("depth").join(format!("{name}.fits")))?;
        let mask = read_one(&dir.join("mask").join(format!("{name}.png")))?;
        frames.push(TruthImages { frame: f, clean, depth, mask });
    }
    Ok(PassTruth { object_size_m: file.object_size_m, frames })
}

/// What the truth says about a model.
#[derive(Clone, Debug, Default, Serialize)]
pub struct TruthScore {
    /// Per held-out frame: (frame index in the pass, metrics of the fitted render vs clean truth).
    pub heldout: Vec<(usize, ImageMetrics)>,
    pub mean_psnr: Option<f64>,
    pub mean_ssim: Option<f64>,
    pub mean_psnr_mask: Option<f64>,
    pub rotation_error_mean_deg: Option<f64>,
    pub rotation_error_max_deg: Option<f64>,
    /// Median over object pixels of training frames, relative to the object's size.
    pub depth_error_rel: Option<f64>,
}

/// The truth image mapped into a preprocessed frame's geometry at `w` × `h`.
fn mapped(truth: &Frame, meta: &FrameMeta, src_size: (usize, usize), w: usize, h: usize) -> Vec<f32> {
    let mut t = truth.clone();
    t.meta.crop = None;
    match meta.crop {
        Some(rec) => {
            apply_window(&mut t, rec.x0, rec.y0, src_size.0 as f64 * rec.scale, src_size.1 as f64 * rec.scale, w, h)
        }
        None => apply_window(&mut t, 0.0, 0.0, truth.width as f64, truth.height as f64, w, h),
    }
    t.pixels.iter().zip(&t.valid).map(|(&p, &ok)| if ok && p.is_finite() { p } else { 0.0 }).collect()
}

/// Scores `model` (whose held-out cameras were already fitted) against the truth.
/// `frames` are the preprocessed frames the model was trained on, `source_idx[i]` the truth
/// frame each came from; `heldout_renders` the fitted renders of the held-out frames (normalised).
pub fn score(
    model: &Model,
    frames: &[Frame],
    source_idx: &[usize],
    heldout_renders: &[(usize, Vec<f32>)],
    truth: &PassTruth,
) -> TruthScore {
    let (w, h) = (model.width, model.height);
    let inv = 1.0 / model.intensity_scale;
    let mut out = TruthScore::default();
    for (i, render) in heldout_renders {
        let Some(t) = source_idx.get(*i).and_then(|&k| truth.frames.get(k)) else { continue };
        let f = &frames[*i];
        let clean: Vec<f32> =
            mapped(&t.clean, &f.meta, (f.width, f.height), w, h).iter().map(|&p| (p as f64 * inv) as f32).collect();
        let mask: Vec<bool> = mapped(&t.mask, &f.meta, (f.width, f.height), w, h).iter().map(|&m| m >= 0.5).collect();
        out.heldout.push((*i, image_metrics(render, &clean, Some(&mask), w, h)));
    }
    let mean = |v: Vec<f64>| (!v.is_empty()).then(|| v.iter().sum::<f64>() / v.len() as f64);
    out.mean_psnr = mean(out.heldout.iter().map(|(_, m)| m.psnr).collect());
    out.mean_ssim = mean(out.heldout.iter().map(|(_, m)| m.ssim).collect());
    out.mean_psnr_mask = mean(out.heldout.iter().filter_map(|(_, m)| m.psnr_mask).collect());

    let n = frames.len().min(source_idx.len()).min(model.cameras.n_frames());
    let learned: Vec<_> = (0..n).map(|i| model.camera(i).rotation_body_to_camera()).collect();
    let truth_rot: Vec<_> =
        (0..n).filter_map(|i| truth.frames.get(source_idx[i]).map(|t| t.frame.rotation_body_to_camera)).collect();
    if truth_rot.len() == learned.len() && !learned.is_empty() {
        let a = align_rotations(&learned, &truth_rot);
        out.rotation_error_mean_deg = Some(a.mean_deg);
        out.rotation_error_max_deg = Some(a.max_deg);
    }

    // Depth: both sides in pixels of the model's resolution, so the unknown scale cancels.
    let mut errs = Vec::new();
    for i in (0..n).filter(|i| !model.heldout.contains(i)) {
        let Some(t) = truth.frames.get(source_idx[i]) else { continue };
        let f = &frames[i];
        let Some(rec) = f.meta.crop else { continue };
        let view = render_frame(model, i, w, h);
        // Source pixels per model pixel.
        let src_per_model = rec.scale * f.width as f64 / w as f64;
        let to_model_px = t.frame.pixels_per_metre / src_per_model;
        let truth_depth: Vec<f32> = mapped(&t.depth, &f.meta, (f.width, f.height), w, h)
            .iter()
            .map(|&d| (d as f64 * to_model_px) as f32)
            .collect();
        let mask: Vec<bool> = mapped(&t.mask, &f.meta, (f.width, f.height), w, h).iter().map(|&m| m >= 0.99).collect();
        // Model depth is in box units; the camera's magnification s maps a box half-width to
        // half the frame width, so one box unit is s·w/2 model pixels.
        let s = match model.camera(i) {
            crate::train::Camera::Orthographic(c) => c.log_scale.exp(),
            crate::train::Camera::Pinhole(_) => continue,
        };
        let depth_px: Vec<f32> = view.depth.iter().map(|&d| (d as f64 * s * w as f64 / 2.0) as f32).collect();
        let size_px = truth.object_size_m * to_model_px;
        // The learned depth axis may be reversed (orthographic views cannot tell); take the better.
        let fwd = depth_error(&depth_px, &view.alpha, &truth_depth, &mask, size_px);
        let rev_depth: Vec<f32> = depth_px.iter().map(|d| -d).collect();
        let rev = depth_error(&rev_depth, &view.alpha, &truth_depth, &mask, size_px);
        if let Some(e) = [fwd, rev].into_iter().flatten().reduce(f64::min) {
            errs.push(e);
        }
    }
    errs.sort_by(|a, b| a.total_cmp(b));
    out.depth_error_rel = errs.get(errs.len() / 2).copied();
    out
}
