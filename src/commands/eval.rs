//! `satd eval MODEL FILE... --out DIR`: freeze a model's field, fit each given frame's camera and
//! gain photometrically, and write per frame the render and its target as float32 FITS plus
//! `metrics.json`.
//!
//! A frame exactly as it landed (FITS, SER, raw + sidecar, 16-bit PNG/TIFF) goes through the
//! preprocessing the model's pass recorded (`preprocess::preprocess_like_pass`: the same chain and
//! settings, the pass's crop window and hot-pixel map, the object centred by the same rule), so any
//! held-out or later frame of the target can be scored against the model. Frames that are already
//! preprocessed are taken as they are: a FITS written by `satd preprocess` (it carries the `CHAIN`
//! card) or a version's `frames/*.png` (normalised intensities × 65535). `--input` overrides the
//! choice. Metrics follow `train::eval::METRIC_CONVENTION`; with `--mask FILE` per frame (same
//! order as the frames, a 0/1 image in the frame's source pixels) the in-mask figures are added,
//! mapped through the frame's crop.

use std::path::{Path, PathBuf};

use anyhow::Context;
use serde::Serialize;

use super::{load_config, Failure, Globals};
use crate::frame::{CropRecord, Frame, SourceFormat};
use crate::outputs;
use crate::pipeline::PREPROCESSING_METADATA_KEY;
use crate::preprocess::{self, Calibration, PassPreprocessing};
use crate::train::eval::{affine_appearance, fit_heldout, image_metrics, ImageMetrics, METRIC_CONVENTION};
use crate::train::render::render_view;
use crate::train::{resample_frame, Camera, Model};

/// How `satd eval` treats its input frames.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum EvalInput {
    /// Preprocessed when the file says so (a `satd preprocess` FITS, a version's `frames/*.png`),
    /// raw otherwise.
    Auto,
    /// Every frame goes through the model's recorded preprocessing.
    Raw,
    /// Every frame is taken as preprocessed (data units of the pass after preprocessing).
    Preprocessed,
}

#[derive(Serialize)]
struct FrameResult {
    path: PathBuf,
    /// Whether the frame went through the model's recorded preprocessing here.
    preprocessed_here: bool,
    /// Where the scored pixels came from in the source frame (source = x0 + pixel · scale, at the
    /// preprocessed size; the render and target are at the model's resolution, `model_width`).
    crop: Option<CropRecord>,
    /// Why the crop fell back from the rule the pass used, where it did (for example a frame too
    /// faint to detect, placed on the pass's drift track).
    #[serde(skip_serializing_if = "Option::is_none")]
    crop_note: Option<String>,
    /// The frame's size after preprocessing, the pixels `crop` maps.
    preprocessed_size: (usize, usize),
    initial_camera_from_frame: usize,
    camera: Camera,
    log_gain: f64,
    offset: f64,
    metrics: ImageMetrics,
    render: String,
    target: String,
}

/// One input frame, read, preprocessed and masked, waiting to be fitted.
struct Prepared {
    path: PathBuf,
    frame: crate::frame::Frame,
    preprocessed_here: bool,
    crop_note: Option<String>,
    mask: Option<Vec<bool>>,
}

#[derive(Serialize)]
struct EvalReport {
    model: PathBuf,
    /// Resolution of the renders, targets and metrics.
    model_width: usize,
    model_height: usize,
    metric_convention: &'static str,
    frames: Vec<FrameResult>,
    mean_psnr: f64,
    mean_ssim: f64,
    mean_psnr_mask: Option<f64>,
}

/// Reads a model file written by `satd train` or a publish, with its metadata.
pub fn load_model_with_metadata(path: &Path) -> Result<(Model, std::collections::HashMap<String, String>), Failure> {
    let bytes =
        std::fs::read(path).with_context(|| format!("reading {}", path.display())).map_err(Failure::bad_input)?;
    Model::from_safetensors_bytes(&bytes).map_err(|e| Failure::bad_input(anyhow::anyhow!("{}: {e}", path.display())))
}

/// Reads a model file written by `satd train` or a publish.
pub fn load_model(path: &Path) -> Result<Model, Failure> {
    load_model_with_metadata(path).map(|(m, _)| m)
}

/// The model camera whose render, at a quarter of the resolution, best matches the target after
/// its own least-squares gain and offset: a start inside the basin of the photometric fit, whatever
/// frame of the pass the file is and however bright it is. Only trained frames' cameras compete:
/// those of the model's own held-out frames were never fitted.
fn best_start(model: &Model, target: &[f32], valid: &[bool], w: usize, h: usize) -> usize {
    let (qw, qh) = ((w / 4).max(8), (h / 4).max(8));
    let mut frame = Frame::new(w, h, target.to_vec(), Default::default());
    frame.valid = valid.to_vec();
    let (small, small_valid) = resample_frame(&frame, qw, qh);
    let mut best = (f64::INFINITY, 0);
    for i in (0..model.cameras.n_frames()).filter(|i| !model.heldout.contains(i)) {
        let cam = model.cameras.camera_at_width(i, qw);
        let view = render_view(model, &cam, qw, qh);
        let a = affine_appearance(&view.intensity, &small, &small_valid);
        let g = a.log_gain.exp() as f32;
        let err: f64 = view
            .intensity
            .iter()
            .zip(&small)
            .zip(&small_valid)
            .filter(|(_, &ok)| ok)
            .map(|((r, t), _)| ((g * r + a.offset as f32 - t) as f64).powi(2))
            .sum();
        if err < best.0 {
            best = (err, i);
        }
    }
    best.1
}

/// Whether `auto` takes this frame as preprocessed, and the factor that brings its pixels to the
/// pass's preprocessed data units.
fn preprocessed_scale(frame: &Frame, model: &Model) -> Option<f64> {
    if frame.meta.header.iter().any(|(k, _)| k == "CHAIN") {
        return Some(1.0);
    }
    let in_frames_dir =
        frame.meta.path.parent().and_then(|p| p.file_name()).is_some_and(|n| n == std::ffi::OsStr::new("frames"));
    // A version's frames/*.png hold intensity / intensity_scale × 65535 (`outputs::write_frames`).
    (frame.meta.format == Some(SourceFormat::Png) && in_frames_dir).then(|| model.intensity_scale / 65535.0)
}

/// A 0/1 mask image (any format satd reads) in the source frame's pixels, mapped through `crop`
/// onto the model's `w × h` grid: a model pixel is in the mask when most of its footprint is.
/// `preprocessed` is the frame's size after preprocessing (what `crop` maps to source pixels).
fn mask_for(
    path: &Path,
    reader: &crate::ingest::ReaderConfig,
    crop: Option<CropRecord>,
    preprocessed: (usize, usize),
    src: (usize, usize),
    (w, h): (usize, usize),
) -> Result<Vec<bool>, Failure> {
    let mut frames = crate::ingest::read_frames(path, reader).map_err(Failure::bad_input)?;
    let mut m = frames.pop().ok_or_else(|| Failure::bad_input(anyhow::anyhow!("{}: no image", path.display())))?;
    if (m.width, m.height) != src {
        return Err(Failure::bad_input(anyhow::anyhow!(
            "{}: mask is {}×{} but its frame is {}×{}",
            path.display(),
            m.width,
            m.height,
            src.0,
            src.1
        )));
    }
    for p in m.pixels.iter_mut() {
        *p = if *p > 0.0 { 1.0 } else { 0.0 };
    }
    m.valid = vec![true; m.pixels.len()];
    // The crop's window in source pixels, from its scale (its `window` is rounded).
    let (x0, y0, win_w, win_h) = match crop {
        Some(c) => (c.x0, c.y0, c.scale * preprocessed.0 as f64, c.scale * preprocessed.1 as f64),
        None => (0.0, 0.0, m.width as f64, m.height as f64),
    };
    let mut mapped = m;
    crate::preprocess::crop::apply_window(&mut mapped, x0, y0, win_w, win_h, w, h);
    Ok(mapped.pixels.iter().zip(&mapped.valid).map(|(&p, &ok)| ok && p >= 0.5).collect())
}

pub fn run(
    globals: &Globals,
    model_path: &Path,
    files: &[PathBuf],
    masks: &[PathBuf],
    input: EvalInput,
    out: &Path,
) -> Result<(), Failure> {
    let config = load_config(globals)?;
    let (model, metadata) = load_model_with_metadata(model_path)?;
    let record: Option<PassPreprocessing> = match metadata.get(PREPROCESSING_METADATA_KEY) {
        Some(text) => Some(serde_json::from_str(text).map_err(|e| {
            Failure::bad_input(anyhow::anyhow!("{}: unreadable preprocessing record: {e}", model_path.display()))
        })?),
        None => None,
    };
    if !masks.is_empty() && masks.len() != files.len() {
        return Err(Failure::usage(anyhow::anyhow!(
            "{} --mask files for {} frames: give one mask per frame file, in the same order",
            masks.len(),
            files.len()
        )));
    }
    // Every frame is read, preprocessed and given its mask before anything is fitted or written:
    // a bad file fails the command naming it, with no half-written output folder behind it.
    let mut prepared = Vec::new();
    for (k, path) in files.iter().enumerate() {
        let frames = crate::ingest::read_frames(path, &config.reader).map_err(Failure::bad_input)?;
        for frame in frames {
            let src_size = (frame.width, frame.height);
            let as_is = match input {
                EvalInput::Auto => preprocessed_scale(&frame, &model),
                EvalInput::Raw => None,
                EvalInput::Preprocessed => Some(preprocessed_scale(&frame, &model).unwrap_or(1.0)),
            };
            let (frame, preprocessed_here, crop_note) = match as_is {
                Some(scale) => {
                    let mut f = frame;
                    if scale != 1.0 {
                        f.pixels.iter_mut().for_each(|p| *p = (*p as f64 * scale) as f32);
                    }
                    (f, false, None)
                }
                None => {
                    let record = record.as_ref().ok_or_else(|| {
                        Failure::bad_input(anyhow::anyhow!(
                            "{}: the model records no preprocessing (trained before satd kept it), so raw frames \
                             cannot be put in its crop; give preprocessed frames (`satd preprocess`) with --input preprocessed",
                            model_path.display()
                        ))
                    })?;
                    let (f, decisions) = preprocess::preprocess_like_pass(frame, record, &Calibration::default())
                        .map_err(|e| Failure::bad_input(anyhow::anyhow!("{}: {e}", path.display())))?;
                    // A crop that needed a fallback (the pass's drift track, a border) says so.
                    let note = decisions
                        .iter()
                        .find(|d| {
                            d.step == "crop_center_resize"
                                && d.frame_idx.is_some()
                                && d.outcome == preprocess::Outcome::Warning
                        })
                        .map(|d| d.reason.clone());
                    if let Some(note) = &note {
                        tracing::warn!(file = %path.display(), "{note}");
                    }
                    (f, true, note)
                }
            };
            let (w, h) = (model.width, model.height);
            let crop = frame.meta.crop;
            let preprocessed_size = (frame.width, frame.height);
            let mask = match masks.get(k) {
                Some(m) => Some(mask_for(m, &config.reader, crop, preprocessed_size, src_size, (w, h))?),
                None => None,
            };
            prepared.push(Prepared { path: path.clone(), frame, preprocessed_here, crop_note, mask });
        }
    }

    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let mut results = Vec::new();
    for Prepared { path, frame, preprocessed_here, crop_note, mask } in prepared {
        let (w, h) = (model.width, model.height);
        let crop = frame.meta.crop;
        let preprocessed_size = (frame.width, frame.height);
        let (pixels, valid) = resample_frame(&frame, w, h);
        let normalised: Vec<f32> = pixels.iter().map(|&p| (p as f64 / model.intensity_scale) as f32).collect();
        let start = best_start(&model, &normalised, &valid, w, h);
        let fit = fit_heldout(&model, &frame, model.camera(start), &config.eval);
        let metrics = image_metrics(&fit.render, &fit.target, mask.as_deref(), w, h);
        let stem = path.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_else(|| "frame".into());
        let stem = format!("{}_{:04}", stem.trim_end_matches(".fits"), frame.meta.index_in_file);
        let render = outputs::write_fits_f32(out, &format!("{stem}_render.fits"), w, h, &fit.render, &[])
            .map_err(Failure::failed)?;
        let target = outputs::write_fits_f32(out, &format!("{stem}_target.fits"), w, h, &fit.target, &[])
            .map_err(Failure::failed)?;
        let in_mask = metrics.psnr_mask.map(|p| format!(", in mask {p:.2} dB")).unwrap_or_default();
        println!(
            "{}: PSNR {:.2} dB{in_mask}, SSIM {:.4} (start: frame {start})",
            path.display(),
            metrics.psnr,
            metrics.ssim
        );
        results.push(FrameResult {
            path,
            preprocessed_here,
            crop,
            crop_note,
            preprocessed_size,
            initial_camera_from_frame: start,
            camera: fit.camera,
            log_gain: fit.appearance.log_gain,
            offset: fit.appearance.offset,
            metrics,
            render: render.display().to_string(),
            target: target.display().to_string(),
        });
    }
    let n = results.len().max(1) as f64;
    let masked: Vec<f64> = results.iter().filter_map(|r| r.metrics.psnr_mask).collect();
    let report = EvalReport {
        model: model_path.to_path_buf(),
        model_width: model.width,
        model_height: model.height,
        metric_convention: METRIC_CONVENTION,
        mean_psnr: results.iter().map(|r| r.metrics.psnr).sum::<f64>() / n,
        mean_ssim: results.iter().map(|r| r.metrics.ssim).sum::<f64>() / n,
        mean_psnr_mask: (!masked.is_empty()).then(|| masked.iter().sum::<f64>() / masked.len() as f64),
        frames: results,
    };
    outputs::write_json(out, "metrics.json", &report).map_err(Failure::failed)?;
    println!(
        "mean PSNR {:.2} dB, SSIM {:.4} over {} frames; written to {}",
        report.mean_psnr,
        report.mean_ssim,
        report.frames.len(),
        out.display()
    );
    Ok(())
}
