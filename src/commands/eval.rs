//! `satd eval MODEL FILE... --out DIR`: freeze a model's field, fit each given frame's camera and
//! gain photometrically, and write per frame the render and its target as float32 FITS plus
//! `metrics.json`. Frames are expected preprocessed (a version's `frames/*.png`, or the float32
//! FITS of `satd preprocess`): the model knows nothing of raw sensor frames.

use std::path::{Path, PathBuf};

use anyhow::Context;
use serde::Serialize;

use super::{load_config_or_defaults, Failure, Globals};
use crate::outputs;
use crate::train::eval::{fit_heldout, ImageMetrics};
use crate::train::render::render_view;
use crate::train::{resample_frame, Camera, Model};

#[derive(Serialize)]
struct FrameResult {
    path: PathBuf,
    initial_camera_from_frame: usize,
    camera: Camera,
    log_gain: f64,
    offset: f64,
    metrics: ImageMetrics,
    render: String,
    target: String,
}

#[derive(Serialize)]
struct EvalReport {
    model: PathBuf,
    frames: Vec<FrameResult>,
    mean_psnr: f64,
    mean_ssim: f64,
}

/// Reads a model file written by `satd train` or a publish.
pub fn load_model(path: &Path) -> Result<Model, Failure> {
    let bytes =
        std::fs::read(path).with_context(|| format!("reading {}", path.display())).map_err(Failure::bad_input)?;
    let (model, _) = Model::from_safetensors_bytes(&bytes)
        .map_err(|e| Failure::bad_input(anyhow::anyhow!("{}: {e}", path.display())))?;
    Ok(model)
}

/// The model camera whose render, at a quarter of the resolution, best matches the target: a
/// start inside the basin of the photometric fit, whatever frame of the pass the file is.
fn best_start(model: &Model, target: &[f32], w: usize, h: usize) -> usize {
    let (qw, qh) = ((w / 4).max(8), (h / 4).max(8));
    let frame = crate::frame::Frame::new(w, h, target.to_vec(), Default::default());
    let (small, _) = resample_frame(&frame, qw, qh);
    let mut best = (f64::INFINITY, 0);
    for i in 0..model.cameras.n_frames() {
        let cam = model.cameras.camera_at_width(i, qw);
        let view = render_view(model, &cam, qw, qh);
        let g = model.appearance.get(i).map_or(1.0, |a| a.log_gain.exp()) as f32;
        let err: f64 = view.intensity.iter().zip(&small).map(|(r, t)| ((g * r - t) as f64).powi(2)).sum();
        if err < best.0 {
            best = (err, i);
        }
    }
    best.1
}

pub fn run(globals: &Globals, model_path: &Path, files: &[PathBuf], out: &Path) -> Result<(), Failure> {
    let config = load_config_or_defaults(globals)?;
    let model = load_model(model_path)?;
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let mut results = Vec::new();
    for path in files {
        let frames = crate::ingest::read_frames(path, &config.reader).map_err(Failure::bad_input)?;
        for frame in frames {
            let (w, h) = (model.width, model.height);
            let (pixels, _) = resample_frame(&frame, w, h);
            let normalised: Vec<f32> = pixels.iter().map(|&p| (p as f64 / model.intensity_scale) as f32).collect();
            let start = best_start(&model, &normalised, w, h);
            let fit = fit_heldout(&model, &frame, model.camera(start), &config.eval);
            let stem = path.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_else(|| "frame".into());
            let stem = format!("{}_{:04}", stem.trim_end_matches(".fits"), frame.meta.index_in_file);
            let render = outputs::write_fits_f32(out, &format!("{stem}_render.fits"), w, h, &fit.render)
                .map_err(Failure::failed)?;
            let target = outputs::write_fits_f32(out, &format!("{stem}_target.fits"), w, h, &fit.target)
                .map_err(Failure::failed)?;
            println!(
                "{}: PSNR {:.2} dB, SSIM {:.4} (start: frame {start})",
                path.display(),
                fit.metrics.psnr,
                fit.metrics.ssim
            );
            results.push(FrameResult {
                path: path.clone(),
                initial_camera_from_frame: start,
                camera: fit.camera,
                log_gain: fit.appearance.log_gain,
                offset: fit.appearance.offset,
                metrics: fit.metrics,
                render: render.display().to_string(),
                target: target.display().to_string(),
            });
        }
    }
    let n = results.len().max(1) as f64;
    let report = EvalReport {
        model: model_path.to_path_buf(),
        mean_psnr: results.iter().map(|r| r.metrics.psnr).sum::<f64>() / n,
        mean_ssim: results.iter().map(|r| r.metrics.ssim).sum::<f64>() / n,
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
