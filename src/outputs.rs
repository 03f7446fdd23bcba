//! The files of one version folder, written from a trained pass into a folder the
//! caller owns (a publish staging folder, or `satd train --out`).
//!
//! `frames/` (preprocessed training frames, 16-bit PNG), `model.safetensors`, `cameras.json` and
//! `transforms.json`, `views/` (novel views, 16-bit PNG + animated GIF preview), `depth/` (EXR
//! float32 Z + alpha, PNG previews) and `report/` (metrics.json, training curve CSV + PNG, contact
//! sheet). Every file is written atomically (hidden temporary name, fsync, rename), so even inside
//! the staging folder no reader meets a torn file. This module renders (pure calls into `train`)
//! and writes; it decides nothing about where the folder lives or when it is published.

use std::collections::HashMap;
use std::fs;
use std::path::{Path, PathBuf};

use serde::Serialize;

use crate::frame::Frame;
use crate::ingest::{image16, write_atomically, IngestError};
use crate::plot::{self, Canvas, Series};
use crate::train::camera::{so3_exp, transpose, Camera, Mat3};
use crate::train::eval::ImageMetrics;
use crate::train::render::{novel_trajectory, render_frame, render_view, RenderedView};
use crate::train::{CurvePoint, Model, StopReason};

#[derive(Debug, thiserror::Error)]
pub enum OutputError {
    #[error("writing {path}: {reason}")]
    Write { path: PathBuf, reason: String },
}

fn write_err(path: &Path, reason: impl ToString) -> OutputError {
    OutputError::Write { path: path.to_path_buf(), reason: reason.to_string() }
}

/// Held-out evaluation of one frame, for the report.
#[derive(Clone, Debug, Serialize)]
pub struct HeldoutResult {
    pub frame_idx: usize,
    pub name: String,
    /// Against the (noisy) preprocessed frame itself.
    pub vs_frame: ImageMetrics,
    /// Against the simulator's clean render, when the pass is simulated.
    pub vs_truth: Option<ImageMetrics>,
}

/// Everything the report says about the run.
#[derive(Clone, Debug, Serialize)]
pub struct RunMetrics {
    pub pass_id: String,
    pub n_frames: usize,
    pub heldout: Vec<HeldoutResult>,
    pub mean_heldout_psnr: Option<f64>,
    pub mean_heldout_ssim: Option<f64>,
    pub mean_heldout_psnr_vs_truth: Option<f64>,
    pub mean_heldout_ssim_vs_truth: Option<f64>,
    pub mean_heldout_psnr_mask_vs_truth: Option<f64>,
    pub rotation_error_deg: Option<f64>,
    pub depth_error_rel: Option<f64>,
    pub train_steps: u64,
    pub train_wall_s: f64,
    pub stop_reason: StopReason,
    pub rollbacks: u32,
    pub mean_samples_per_ray: f64,
    /// PSNR of the last validation render over the held-back training pixels of every frame, peak
    /// 1 on the pass's intensity scale: what early stopping watches, not an image metric (it
    /// flatters a pass whose frames differ in brightness; the held-out figures above do not).
    pub final_val_psnr_pass_peak: Option<f64>,
    /// How every image metric here is computed (`train::eval::METRIC_CONVENTION`).
    pub metric_convention: &'static str,
    /// Where the cameras started: "sweep start", "sweep search", "cameras file …", "ephemeris (…)".
    pub pose_source: String,
    /// Per frame, what the ephemeris gave (aspect, phase, range, …), when the cameras started from it.
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub geometry: Vec<crate::ephemeris::ViewGeometry>,
}

/// What a version folder is made from.
pub struct VersionInputs<'a> {
    /// Preprocessed frames of the pass, in pass order (training and held-out).
    pub frames: &'a [Frame],
    /// A short name per frame (`frame_000`), used for file names.
    pub names: &'a [String],
    pub model: &'a Model,
    pub curve: &'a [CurvePoint],
    pub metrics: &'a RunMetrics,
    /// Extra safetensors metadata (pass id, input hashes, satd version).
    pub model_metadata: HashMap<String, String>,
    /// Number of novel views along the trajectory.
    pub n_views: usize,
}

/// Writes the whole version into `dir` (created if missing); returns the files, relative to `dir`.
pub fn write_version(dir: &Path, v: &VersionInputs) -> Result<Vec<PathBuf>, OutputError> {
    let mut files = Vec::new();
    for sub in ["frames", "views", "depth", "report"] {
        fs::create_dir_all(dir.join(sub)).map_err(|e| write_err(&dir.join(sub), e))?;
    }
    files.extend(write_frames(dir, v)?);
    let model_bytes = v.model.to_safetensors_bytes(&v.model_metadata);
    files.push(write_bytes(dir, "model.safetensors", &model_bytes)?);
    files.push(write_json(dir, "cameras.json", &cameras_json(v))?);
    files.push(write_json(dir, "transforms.json", &transforms_json(v))?);
    let trajectory = novel_trajectory(v.model, v.n_views.max(1), 0.25);
    files.extend(write_views_and_depth(dir, v.model, &trajectory)?);
    files.extend(write_report(dir, v)?);
    Ok(files)
}

/// Writes bytes atomically at `dir/rel`.
pub fn write_bytes(dir: &Path, rel: &str, bytes: &[u8]) -> Result<PathBuf, OutputError> {
    let path = dir.join(rel);
    write_atomically(&path, |tmp| fs::write(tmp, bytes).map_err(|e| IngestError::io(&path, "writing", &e)))
        .map_err(|e| write_err(&path, e))?;
    Ok(PathBuf::from(rel))
}

/// Writes a float32 FITS image atomically at `dir/rel`.
pub fn write_fits_f32(
    dir: &Path,
    rel: &str,
    width: usize,
    height: usize,
    values: &[f32],
) -> Result<PathBuf, OutputError> {
    let path = dir.join(rel);
    crate::ingest::fits::write_f32(&path, width, height, values, &[]).map_err(|e| write_err(&path, e))?;
    Ok(PathBuf::from(rel))
}

/// Writes pretty JSON atomically at `dir/rel`.
pub fn write_json<T: Serialize>(dir: &Path, rel: &str, value: &T) -> Result<PathBuf, OutputError> {
    let text = serde_json::to_string_pretty(value).map_err(|e| write_err(&dir.join(rel), e))?;
    write_bytes(dir, rel, text.as_bytes())
}

/// Maps normalised intensities (0..1 nominal) to 16-bit, clamping.
fn to_u16(values: &[f32]) -> Vec<u16> {
    values.iter().map(|&v| if v.is_finite() { (v.clamp(0.0, 1.0) * 65535.0).round() as u16 } else { 0 }).collect()
}

fn normalised(frame: &Frame, scale: f64) -> Vec<f32> {
    let inv = if scale > 0.0 { 1.0 / scale } else { 1.0 };
    frame.pixels.iter().zip(&frame.valid).map(|(&p, &ok)| if ok { (p as f64 * inv) as f32 } else { 0.0 }).collect()
}

fn write_frames(dir: &Path, v: &VersionInputs) -> Result<Vec<PathBuf>, OutputError> {
    let mut files = Vec::new();
    for (frame, name) in v.frames.iter().zip(v.names) {
        let rel = format!("frames/{name}.png");
        let values = normalised(frame, v.model.intensity_scale);
        image16::write_png16(&dir.join(&rel), frame.width, frame.height, &to_u16(&values))
            .map_err(|e| write_err(&dir.join(&rel), e))?;
        files.push(PathBuf::from(rel));
    }
    Ok(files)
}

#[derive(Serialize)]
struct CameraEntry {
    frame_idx: usize,
    name: String,
    #[serde(flatten)]
    time: FrameTime,
    heldout: bool,
    camera: Camera,
    rotation_body_to_camera: Mat3,
    log_gain: f64,
    offset: f64,
}

/// When a frame was taken, as `utc` (ISO 8601) and `mjd` (Modified Julian Date) fields; both
/// absent for a frame whose header gave no time.
#[derive(Serialize)]
struct FrameTime {
    #[serde(skip_serializing_if = "Option::is_none")]
    utc: Option<String>,
    #[serde(skip_serializing_if = "Option::is_none")]
    mjd: Option<f64>,
}

impl FrameTime {
    fn of(v: &VersionInputs, i: usize) -> FrameTime {
        let time = v.frames.get(i).and_then(|f| f.meta.time);
        FrameTime { utc: time.map(|t| t.to_iso()), mjd: time.map(|t| t.mjd()) }
    }
}

#[derive(Serialize)]
struct CamerasFile {
    kind: String,
    width: usize,
    height: usize,
    intensity_scale: f64,
    sweep: [f64; 3],
    focal_a: f64,
    frames: Vec<CameraEntry>,
}

fn cameras_json(v: &VersionInputs) -> CamerasFile {
    let m = v.model;
    CamerasFile {
        kind: format!("{:?}", m.cameras.kind).to_lowercase(),
        width: m.width,
        height: m.height,
        intensity_scale: m.intensity_scale,
        sweep: m.cameras.sweep,
        focal_a: m.cameras.focal_a,
        frames: (0..m.cameras.n_frames())
            .map(|i| {
                let cam = m.camera(i);
                CameraEntry {
                    frame_idx: i,
                    name: v.names.get(i).cloned().unwrap_or_else(|| format!("frame_{i:03}")),
                    time: FrameTime::of(v, i),
                    heldout: m.heldout.contains(&i),
                    camera: cam,
                    rotation_body_to_camera: cam.rotation_body_to_camera(),
                    log_gain: m.appearance.get(i).map_or(0.0, |a| a.log_gain),
                    offset: m.appearance.get(i).map_or(0.0, |a| a.offset),
                }
            })
            .collect(),
    }
}

/// Distance at which an orthographic camera is written as its pinhole limit in transforms.json.
const ORTHO_AS_PINHOLE_DISTANCE: f64 = 1000.0;

/// One frame of transforms.json, with its own intrinsics: the per-frame focal carries each
/// frame's learned magnification (nerfstudio and instant-ngp read frame-level `fl_x` … `h`).
#[derive(Serialize)]
struct TransformFrame {
    file_path: String,
    transform_matrix: [[f64; 4]; 4],
    fl_x: f64,
    fl_y: f64,
    cx: f64,
    cy: f64,
    w: usize,
    h: usize,
    #[serde(flatten)]
    time: FrameTime,
}

#[derive(Serialize)]
struct TransformsFile {
    camera_model: &'static str,
    /// satd's own note on the convention, ignored by nerfstudio/instant-ngp loaders.
    satd_note: &'static str,
    fl_x: f64,
    fl_y: f64,
    cx: f64,
    cy: f64,
    w: usize,
    h: usize,
    frames: Vec<TransformFrame>,
}

/// Camera-to-world in the OpenGL convention (x right, y up, looking along −z) of nerfstudio and
/// instant-ngp, with the focal in pixels of a `width`-wide frame.
fn camera_to_world(cam: &Camera, width: usize) -> ([[f64; 4]; 4], f64) {
    match cam {
        Camera::Orthographic(c) => {
            // R maps body to camera (x right, y down, z away from the telescope). The pinhole
            // limit puts the eye at distance D behind the image plane: X_cam = R X − R C with
            // C = Rᵀ(−t/s, −D); its focal reproduces the magnification s at that distance.
            let r = so3_exp(c.rot);
            let rt = transpose(&r);
            let s = c.log_scale.exp();
            let local = [-c.offset[0] / s, -c.offset[1] / s, -ORTHO_AS_PINHOLE_DISTANCE];
            let centre = crate::train::camera::mat_vec(&rt, local);
            let col = |k: usize, sign: f64| [sign * rt[0][k], sign * rt[1][k], sign * rt[2][k]];
            let (x, y, z) = (col(0, 1.0), col(1, -1.0), col(2, -1.0));
            let m = [
                [x[0], y[0], z[0], centre[0]],
                [x[1], y[1], z[1], centre[1]],
                [x[2], y[2], z[2], centre[2]],
                [0.0, 0.0, 0.0, 1.0],
            ];
            (m, s * width as f64 / 2.0 * ORTHO_AS_PINHOLE_DISTANCE)
        }
        Camera::Pinhole(c) => {
            let r = so3_exp(c.rot);
            let centre = [c.trans[0], c.trans[1], c.trans[2] + crate::train::camera::PINHOLE_INIT_DISTANCE];
            let m = [
                [r[0][0], r[0][1], r[0][2], centre[0]],
                [r[1][0], r[1][1], r[1][2], centre[1]],
                [r[2][0], r[2][1], r[2][2], centre[2]],
                [0.0, 0.0, 0.0, 1.0],
            ];
            (m, c.focal_px * width as f64 / width.max(1) as f64)
        }
    }
}

fn transforms_json(v: &VersionInputs) -> TransformsFile {
    let m = v.model;
    let (w, h) = v.frames.first().map_or((m.width, m.height), |f| (f.width, f.height));
    let frames: Vec<TransformFrame> = (0..m.cameras.n_frames().min(v.names.len()))
        .map(|i| {
            let cam = m.cameras.camera_at_width(i, w);
            let (matrix, f) = camera_to_world(&cam, w);
            TransformFrame {
                file_path: format!("frames/{}.png", v.names[i]),
                transform_matrix: matrix,
                fl_x: f,
                fl_y: f,
                cx: w as f64 / 2.0,
                cy: h as f64 / 2.0,
                w,
                h,
                time: FrameTime::of(v, i),
            }
        })
        .collect();
    // The file-level focal is the median frame's, for loaders that read only that one.
    let mut focals: Vec<f64> = frames.iter().map(|f| f.fl_x).collect();
    focals.sort_by(f64::total_cmp);
    let focal = focals.get(focals.len() / 2).copied().unwrap_or(0.0);
    TransformsFile {
        camera_model: "OPENCV",
        satd_note: "orthographic cameras are written as their pinhole limit at 1000 box half-widths; each frame carries its own fl_x/fl_y (its learned magnification); the file-level focal is the median frame's",
        fl_x: focal,
        fl_y: focal,
        cx: w as f64 / 2.0,
        cy: h as f64 / 2.0,
        w,
        h,
        frames,
    }
}

/// Side of rendered views: twice the training resolution, at most 256, for legible previews.
fn view_size(model: &Model) -> (usize, usize) {
    let k = (256 / model.width.max(1)).clamp(1, 2);
    (model.width * k, model.height * k)
}

/// Renders `cameras` into `dir/views/` (16-bit PNG + animated GIF) and `dir/depth/` (EXR Z + A,
/// PNG previews); returns the files relative to `dir`.
pub fn write_views_and_depth(dir: &Path, m: &Model, cameras: &[Camera]) -> Result<Vec<PathBuf>, OutputError> {
    for sub in ["views", "depth"] {
        fs::create_dir_all(dir.join(sub)).map_err(|e| write_err(&dir.join(sub), e))?;
    }
    let (w, h) = view_size(m);
    let views: Vec<RenderedView> = cameras
        .iter()
        .map(|cam| {
            let cam = match cam {
                Camera::Pinhole(p) => Camera::Pinhole(crate::train::camera::Pinhole {
                    focal_px: p.focal_px * w as f64 / m.width as f64,
                    ..*p
                }),
                other => *other,
            };
            render_view(m, &cam, w, h)
        })
        .collect();
    let mut files = Vec::new();
    let mut gif_frames = Vec::new();
    for (k, view) in views.iter().enumerate() {
        let rel = format!("views/view_{k:03}.png");
        image16::write_png16(&dir.join(&rel), w, h, &to_u16(&view.intensity))
            .map_err(|e| write_err(&dir.join(&rel), e))?;
        files.push(PathBuf::from(rel));
        gif_frames.push(view.intensity.clone());

        let rel = format!("depth/view_{k:03}.exr");
        write_depth_exr(&dir.join(&rel), view, m.cameras.kind)?;
        files.push(PathBuf::from(rel));
        let rel = format!("depth/view_{k:03}.png");
        image16::write_png16(&dir.join(&rel), w, h, &depth_preview(view)).map_err(|e| write_err(&dir.join(&rel), e))?;
        files.push(PathBuf::from(rel));
    }
    let rel = "views/preview.gif";
    write_gif(&dir.join(rel), w, h, &gif_frames)?;
    files.push(PathBuf::from(rel));
    Ok(files)
}

/// Depth shown near = bright over the pixels the object covers; empty sky is black.
fn depth_preview(view: &RenderedView) -> Vec<u16> {
    let covered: Vec<f32> = view.depth.iter().zip(&view.alpha).filter(|(_, &a)| a > 0.5).map(|(&d, _)| d).collect();
    let lo = covered.iter().copied().fold(f32::INFINITY, f32::min);
    let hi = covered.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    let span = (hi - lo).max(1e-6);
    view.depth
        .iter()
        .zip(&view.alpha)
        .map(|(&d, &a)| {
            if a > 0.5 && lo.is_finite() {
                (((hi - d) / span * 0.8 + 0.2).clamp(0.0, 1.0) * 65535.0) as u16
            } else {
                0
            }
        })
        .collect()
}

/// Alpha at or below which a ray met nothing: the renderer's own threshold for a depth.
const BACKGROUND_ALPHA: f32 = 1e-4;

/// Writes a depth map as EXR channels Z and A. Background (alpha at or below
/// [`BACKGROUND_ALPHA`]) has A = 0 and Z = +inf: a depth of 0 is a real surface on the plane
/// through the box centre, so it cannot mark "nothing". The header says the units and the
/// convention (`satdDepthUnits`, `satdDepthConvention`, `satdBackground`).
fn write_depth_exr(
    path: &Path,
    view: &RenderedView,
    kind: crate::train::camera::CameraKind,
) -> Result<(), OutputError> {
    use exr::prelude::*;
    let background: Vec<bool> = view.alpha.iter().map(|a| !a.is_finite() || *a <= BACKGROUND_ALPHA).collect();
    let z: Vec<f32> = view
        .depth
        .iter()
        .zip(&background)
        .map(|(d, &bg)| if bg || !d.is_finite() { f32::INFINITY } else { *d })
        .collect();
    let a: Vec<f32> = view.alpha.iter().zip(&background).map(|(a, &bg)| if bg { 0.0 } else { *a }).collect();
    let mut channels = SmallVec::<[AnyChannel<FlatSamples>; 4]>::new();
    channels.push(AnyChannel::new("Z", FlatSamples::F32(z)));
    channels.push(AnyChannel::new("A", FlatSamples::F32(a)));
    let convention = match kind {
        crate::train::camera::CameraKind::Orthographic => {
            "orthographic: median ray-termination depth along the view axis, from the plane through the box centre, positive away from the camera"
        }
        crate::train::camera::CameraKind::Pinhole => {
            "pinhole: median ray-termination depth along the view axis, from the camera centre"
        }
    };
    let mut attributes = LayerAttributes::named("depth");
    for (key, value) in [
        ("satdDepthUnits", "box units: the reconstruction volume spans -1 .. 1 on each axis"),
        ("satdDepthConvention", convention),
        ("satdBackground", "Z = +inf and A = 0 where the ray met nothing (alpha <= 1e-4)"),
    ] {
        attributes.other.insert(Text::from(key), AttributeValue::Text(Text::from(value)));
    }
    let layer = Layer::new((view.width, view.height), attributes, Encoding::FAST_LOSSLESS, AnyChannels::sort(channels));
    let image = Image::from_layer(layer);
    write_atomically(path, |tmp| {
        image.write().to_file(tmp).map_err(|e| IngestError::Write { path: path.to_path_buf(), reason: e.to_string() })
    })
    .map_err(|e| write_err(path, e))
}

fn write_gif(path: &Path, w: usize, h: usize, frames: &[Vec<f32>]) -> Result<(), OutputError> {
    use image::codecs::gif::{GifEncoder, Repeat};
    use image::{Delay, Frame as GifFrame, RgbaImage};
    write_atomically(path, |tmp| {
        let file = fs::File::create(tmp).map_err(|e| IngestError::io(path, "creating", &e))?;
        let mut enc = GifEncoder::new_with_speed(std::io::BufWriter::new(file), 10);
        enc.set_repeat(Repeat::Infinite)
            .map_err(|e| IngestError::Write { path: path.to_path_buf(), reason: e.to_string() })?;
        for f in frames {
            let mut rgba = RgbaImage::new(w as u32, h as u32);
            for (p, &val) in rgba.pixels_mut().zip(f) {
                let g = (val.clamp(0.0, 1.0) * 255.0).round() as u8;
                *p = image::Rgba([g, g, g, 255]);
            }
            enc.encode_frame(GifFrame::from_parts(rgba, 0, 0, Delay::from_numer_denom_ms(100, 1)))
                .map_err(|e| IngestError::Write { path: path.to_path_buf(), reason: e.to_string() })?;
        }
        Ok(())
    })
    .map_err(|e| write_err(path, e))
}

/// Writes an RGB canvas as PNG, atomically.
pub fn write_canvas(path: &Path, canvas: &Canvas) -> Result<(), OutputError> {
    write_atomically(path, |tmp| {
        image::save_buffer_with_format(
            tmp,
            &canvas.rgb,
            canvas.width as u32,
            canvas.height as u32,
            image::ExtendedColorType::Rgb8,
            image::ImageFormat::Png,
        )
        .map_err(|e| IngestError::Write { path: path.to_path_buf(), reason: e.to_string() })
    })
    .map_err(|e| write_err(path, e))
}

/// The training curve as CSV text: step, wall_s, loss, val_psnr (empty when not validated).
pub fn curve_csv(curve: &[CurvePoint]) -> String {
    let mut s = String::from("step,wall_s,loss,val_psnr\n");
    for p in curve {
        let val = p.val_psnr.map_or(String::new(), |v| format!("{v:.4}"));
        s.push_str(&format!("{},{:.4},{:.6e},{}\n", p.step, p.wall_s, p.loss, val));
    }
    s
}

fn write_report(dir: &Path, v: &VersionInputs) -> Result<Vec<PathBuf>, OutputError> {
    let mut files = vec![write_json(dir, "report/metrics.json", v.metrics)?];
    files.push(write_bytes(dir, "report/curve.csv", curve_csv(v.curve).as_bytes())?);
    let val: Vec<(f64, f64)> = v.curve.iter().filter_map(|p| p.val_psnr.map(|q| (p.wall_s, q))).collect();
    let loss: Vec<(f64, f64)> =
        v.curve.iter().filter(|p| p.loss > 0.0).map(|p| (p.wall_s, -10.0 * p.loss.log10())).collect();
    let chart = plot::line_chart(
        &format!("{} training", v.metrics.pass_id),
        "wall time s",
        "PSNR dB",
        &[Series { label: "train batch".into(), points: loss }, Series { label: "validation".into(), points: val }],
        720,
        420,
    );
    write_canvas(&dir.join("report/curve.png"), &chart)?;
    files.push(PathBuf::from("report/curve.png"));
    write_canvas(&dir.join("report/contact_sheet.png"), &contact_sheet(v))?;
    files.push(PathBuf::from("report/contact_sheet.png"));
    Ok(files)
}

/// Inputs beside their renders: one cell pair per frame, held-out frames marked with "H".
fn contact_sheet(v: &VersionInputs) -> Canvas {
    let m = v.model;
    let (w, h) = (m.width, m.height);
    let cols = 4;
    let n = v.frames.len();
    let rows = n.div_ceil(cols);
    let (cell_w, cell_h) = (2 * w + 12, h + 16);
    let mut c = Canvas::new(cols * cell_w + 8, rows * cell_h + 8, [32, 32, 32]);
    for (i, frame) in v.frames.iter().enumerate() {
        let (x, y) = (4 + (i % cols) * cell_w, 4 + (i / cols) * cell_h);
        let (pixels, valid) = crate::train::resample_frame(frame, w, h);
        let input: Vec<f32> = pixels
            .iter()
            .zip(&valid)
            .map(|(&p, &ok)| if ok { (p as f64 / m.intensity_scale) as f32 } else { 0.0 })
            .collect();
        c.blit_gray(x, y + 12, w, h, &input);
        let render = render_frame(m, i, w, h);
        c.blit_gray(x + w + 2, y + 12, w, h, &render.intensity);
        let label = if m.heldout.contains(&i) { format!("{i} H") } else { format!("{i}") };
        c.text(x as i64, y as i64 + 2, &label, [255, 200, 0], 1);
    }
    c
}
