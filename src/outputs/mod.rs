//! The files of one version folder, written from a trained pass into a folder the
//! caller owns (a publish staging folder, or `satd train --out`).
//!
//! `frames/` (preprocessed training frames, 16-bit PNG), `model.safetensors`, `cameras.json` and
//! `transforms.json`, `views/` (novel views, 16-bit PNG + animated GIF preview), `depth/` (EXR
//! float32 Z + alpha, PNG previews) and `report/` (metrics.json, training curve CSV + PNG, contact
//! sheet). Every file is written atomically (hidden temporary name, fsync, rename), so even inside
//! the staging folder no reader meets a torn file. This module renders (pure calls into `train`)
//! and writes; it decides nothing about where the folder lives or when it is published.
//! The camera files are in `cameras`, the views and depth maps in `views`, the light curve in
//! `lightcurve`; this file holds the folder as a whole, the frames, the mesh and the report.

use std::collections::HashMap;
use std::fs;
use std::path::{Path, PathBuf};

use serde::Serialize;

use crate::durable::{write_atomically, write_bytes_atomically, WriteError};
use crate::frame::Frame;
use crate::ingest::{image16, HeaderCard, IngestError};
use crate::plot::{self, Canvas, Series};
use crate::train::camera::Camera;
use crate::train::eval::ImageMetrics;
use crate::train::render::{novel_trajectory, render_frame, RenderedView};
use crate::train::{CurvePoint, Model, SearchTrial, StopReason};

mod cameras;
mod lightcurve;
mod views;

use cameras::{cameras_json, transforms_json};
use lightcurve::{time_of_tau, write_light_curve};

pub use views::{write_views_and_depth, FitsProvenance};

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
    /// The pose search's trials in the order they ran: start, steps, probe PSNR, learned sweep
    /// and their times on the training clock (their curves are in `curve.csv`).
    pub pose_search: Vec<SearchTrial>,
    /// The sweep axis the search estimated from the frames (image-plane direction, degrees), when
    /// it did.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub pose_search_axis: Option<crate::train::SearchAxisRecord>,
}

/// What a version folder is made from.
pub struct VersionInputs<'a> {
    /// Preprocessed frames of the pass, in pass order (training and held-out).
    pub frames: &'a [Frame],
    /// A short name per frame (`frame_000`), used for file names.
    pub names: &'a [String],
    pub model: &'a Model,
    /// The real run's training curve.
    pub curve: &'a [CurvePoint],
    pub metrics: &'a RunMetrics,
    /// Extra safetensors metadata (pass id, input hashes, satd version).
    pub model_metadata: HashMap<String, String>,
    /// Number of novel views along the trajectory.
    pub n_views: usize,
}

/// Lower-case hex sha256 of `bytes`.
pub fn sha256_hex(bytes: &[u8]) -> String {
    use sha2::Digest;
    crate::catalog::hex(&sha2::Sha256::digest(bytes))
}

/// One frame at the model's resolution beside the model's render of it (learned camera and
/// appearance), made once per version for the light curve and the contact sheet.
struct FrameAndRender {
    pixels: Vec<f32>,
    valid: Vec<bool>,
    render: RenderedView,
}

fn frames_and_renders(v: &VersionInputs) -> Vec<FrameAndRender> {
    let m = v.model;
    v.frames
        .iter()
        .enumerate()
        .take(m.cameras.n_frames())
        .map(|(i, frame)| {
            let (pixels, valid) = crate::train::resample_frame(frame, m.width, m.height);
            FrameAndRender { pixels, valid, render: render_frame(m, i, m.width, m.height) }
        })
        .collect()
}

/// How far the novel-view trajectory runs past each end of the pass, as a fraction of it.
const NOVEL_EXTEND: f64 = 0.25;

/// Writes the whole version into `dir` (created if missing); returns the files, relative to `dir`.
pub fn write_version(dir: &Path, v: &VersionInputs) -> Result<Vec<PathBuf>, OutputError> {
    let mut files = Vec::new();
    for sub in ["frames", "views", "depth", "report"] {
        fs::create_dir_all(dir.join(sub)).map_err(|e| write_err(&dir.join(sub), e))?;
    }
    files.extend(write_frames(dir, v)?);
    // Without the field's Adam moments: two thirds of the file, and nothing downstream reads
    // them (resuming is from the daemon's own checkpoints).
    let model_bytes = v.model.to_published_bytes(&v.model_metadata);
    files.push(write_bytes(dir, "model.safetensors", &model_bytes)?);
    files.push(write_json(dir, "cameras.json", &cameras_json(v))?);
    files.push(write_json(dir, "transforms.json", &transforms_json(v))?);
    let trajectory = novel_trajectory(v.model, v.n_views.max(1), NOVEL_EXTEND);
    let view_taus: Vec<f64> = (0..trajectory.len())
        .map(|k| crate::train::render::trajectory_tau(trajectory.len(), k, NOVEL_EXTEND))
        .collect();
    let (t0, rate) = time_of_tau(v);
    let provenance = FitsProvenance {
        target: v.frames.iter().find_map(|f| f.meta.target.clone()),
        norad_id: v
            .frames
            .iter()
            .find_map(|f| f.meta.card("NORAD_ID").map(str::trim).filter(|n| !n.is_empty()).map(String::from)),
        pass_id: Some(v.metrics.pass_id.clone()),
        model_sha256: Some(sha256_hex(&model_bytes)),
        view_times: view_taus
            .iter()
            .map(|tau| t0.zip(rate).and_then(|(t0, rate)| t0.checked_plus_seconds(tau * rate)))
            .collect(),
    };
    files.extend(write_views_and_depth(dir, v.model, &trajectory, &provenance)?);
    files.extend(write_mesh(dir, v)?);
    let seen = frames_and_renders(v);
    files.extend(write_light_curve(dir, v, &seen, &trajectory, &view_taus, &provenance.view_times)?);
    files.extend(write_report(dir, v, &seen)?);
    Ok(files)
}

/// Metres per box unit, where the pass gives both a pixel scale (PIXSCALE, SECPIX or a WCS) and
/// each frame's range (the ephemeris): an orthographic frame's magnification s maps a box unit to
/// s · W/2 preprocessed pixels, each `crop.scale` source pixels of `pixel_scale_arcsec` at the
/// range. The median over the frames that have all of it; `None` otherwise (box units stand).
pub fn metres_per_box_unit(
    frames: &[Frame],
    model: &Model,
    geometry: &[crate::ephemeris::ViewGeometry],
) -> Option<f64> {
    let mut per_frame: Vec<f64> = (0..frames.len().min(geometry.len()).min(model.cameras.n_frames()))
        .filter_map(|i| {
            let f = &frames[i];
            let (crop, arcsec) = (f.meta.crop?, f.meta.pixel_scale_arcsec?);
            let Camera::Orthographic(c) = model.camera(i) else { return None };
            let source_px = c.log_scale.exp() * f.width as f64 / 2.0 * crop.scale;
            let m = source_px * (arcsec / 3600.0).to_radians() * geometry[i].range_km * 1000.0;
            (m.is_finite() && m > 0.0).then_some(m)
        })
        .collect();
    if per_frame.is_empty() {
        return None;
    }
    per_frame.sort_by(f64::total_cmp);
    Some(per_frame[per_frame.len() / 2])
}

/// What `mesh/mesh.json` says about the surface and point cloud beside it.
#[derive(Serialize)]
struct MeshInfo {
    /// "metre" or "box" (the reconstruction box is [−1, 1]³ in its own frame).
    unit: &'static str,
    metres_per_box_unit: Option<f64>,
    /// Density (per box unit) of the surface and of the points.
    level_sigma_per_box_unit: f64,
    level_meaning: &'static str,
    method: &'static str,
    lattice_resolution: usize,
    n_vertices: usize,
    n_triangles: usize,
    n_points: usize,
    /// In the unit above (squared, cubed).
    surface_area: f64,
    enclosed_volume: f64,
    frame: &'static str,
    colour: &'static str,
}

/// `mesh/surface.ply`, `mesh/surface.glb`, `mesh/points.ply` and `mesh/mesh.json`: the density
/// field's surface at `mesh::SURFACE_SIGMA` and the lattice points inside it, in metres where the pass's scale is
/// known (`metres_per_box_unit`), box units otherwise.
fn write_mesh(dir: &Path, v: &VersionInputs) -> Result<Vec<PathBuf>, OutputError> {
    let metres = metres_per_box_unit(v.frames, v.model, &v.metrics.geometry);
    write_mesh_files(dir, v.model, metres, &v.metrics.pass_id)
}

/// The `mesh/` folder of `model` (see `write_mesh`), in metres when `metres` gives the scale.
pub fn write_mesh_files(
    dir: &Path,
    model: &Model,
    metres: Option<f64>,
    pass_id: &str,
) -> Result<Vec<PathBuf>, OutputError> {
    fs::create_dir_all(dir.join("mesh")).map_err(|e| write_err(&dir.join("mesh"), e))?;
    let lattice = crate::mesh::DensityLattice::of_field(&model.field);
    let level = crate::mesh::SURFACE_SIGMA;
    let factor = metres.unwrap_or(1.0) as f32;
    let surface = crate::mesh::extract_surface(&lattice, level).scaled(factor);
    let points = crate::mesh::opaque_points(&lattice, level).scaled(factor);
    let unit = if metres.is_some() { "metre" } else { "box" };
    let info = MeshInfo {
        unit,
        metres_per_box_unit: metres,
        level_sigma_per_box_unit: level as f64,
        level_meaning: "unit optical depth per box unit: one box half-width of this density stops 63 % of the light",
        method: "marching tetrahedra (six per lattice cell, Kuhn split) on the field's vertex lattice",
        lattice_resolution: lattice.res,
        n_vertices: surface.positions.len(),
        n_triangles: surface.triangles.len(),
        n_points: points.positions.len(),
        surface_area: surface.area(),
        enclosed_volume: surface.volume(),
        frame: "the model's body frame: cameras.json's rotation_body_to_camera maps it to each camera",
        colour: "view-independent radiance on the pass's intensity scale; PLY grey and glTF COLOR_0 scaled to its peak",
    };
    let comments = vec![
        format!("satd {} pass {pass_id}", env!("CARGO_PKG_VERSION")),
        format!("unit {unit}{}", metres.map(|m| format!(" ({m:.6} m per box unit)")).unwrap_or_default()),
        format!("surface sigma = {level} per box unit (unit optical depth per box half-width)"),
    ];
    let extras = serde_json::to_value(&info).map_err(|e| write_err(&dir.join("mesh/surface.glb"), e))?;
    let mut files = vec![write_bytes(dir, "mesh/points.ply", &points.to_ply(&comments))?];
    // A field with nothing that dense (a run stopped early, an empty pass) has no surface; glTF
    // allows no empty accessor, so then only mesh.json (n_triangles 0) and the points are written.
    if !surface.triangles.is_empty() {
        files.push(write_bytes(dir, "mesh/surface.ply", &surface.to_ply(&comments))?);
        files.push(write_bytes(dir, "mesh/surface.glb", &surface.to_glb(&extras))?);
    }
    files.push(write_json(dir, "mesh/mesh.json", &info)?);
    Ok(files)
}

/// Writes bytes atomically at `dir/rel`.
pub fn write_bytes(dir: &Path, rel: &str, bytes: &[u8]) -> Result<PathBuf, OutputError> {
    let path = dir.join(rel);
    write_bytes_atomically(&path, bytes).map_err(|e| write_err(&path, e))?;
    Ok(PathBuf::from(rel))
}

/// Writes a float32 FITS image with `cards` atomically at `dir/rel`.
pub fn write_fits_f32(
    dir: &Path,
    rel: &str,
    width: usize,
    height: usize,
    values: &[f32],
    cards: &[HeaderCard],
) -> Result<PathBuf, OutputError> {
    let path = dir.join(rel);
    write_atomically::<IngestError, _>(&path, |tmp| crate::ingest::fits::write_f32(tmp, width, height, values, cards))
        .map_err(|e| write_err(&path, e))?;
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

/// Where `transforms.json` points: 8-bit copies of the training frames. nerfstudio's loader casts
/// every image to uint8, so a 16-bit PNG wraps modulo 256 there; 8-bit greyscale it repeats into
/// three channels exactly, as instant-ngp does.
pub(super) const FRAMES_8BIT_DIR: &str = "frames_srgb8";

/// The sRGB transfer function of a linear value in 0..1: 8 bits then still resolve a frame 100×
/// dimmer than the pass's brightest (linear 8 bits would leave it two or three levels).
fn srgb_encode(v: f32) -> f32 {
    let v = if v.is_finite() { v.clamp(0.0, 1.0) } else { 0.0 };
    if v <= 0.003_130_8 {
        12.92 * v
    } else {
        1.055 * v.powf(1.0 / 2.4) - 0.055
    }
}

/// Linear values in 0..1 as sRGB-encoded 8-bit levels.
fn to_srgb8(values: &[f32]) -> Vec<u8> {
    values.iter().map(|&v| (srgb_encode(v) * 255.0).round() as u8).collect()
}

/// `frames/NAME.png` (16-bit, linear, on the model's intensity scale: satd's own record, which
/// `satd eval` reads back) and `frames_srgb8/NAME.png` (the same values, sRGB-encoded to 8 bits,
/// for nerfstudio and instant-ngp).
fn write_frames(dir: &Path, v: &VersionInputs) -> Result<Vec<PathBuf>, OutputError> {
    let mut files = Vec::new();
    for (frame, name) in v.frames.iter().zip(v.names) {
        let rel = format!("frames/{name}.png");
        let values = normalised(frame, v.model.intensity_scale);
        image16::write_png16(&dir.join(&rel), frame.width, frame.height, &to_u16(&values))
            .map_err(|e| write_err(&dir.join(&rel), e))?;
        files.push(PathBuf::from(rel));
        let rel = format!("{FRAMES_8BIT_DIR}/{name}.png");
        write_png8(&dir.join(&rel), frame.width, frame.height, &to_srgb8(&values), image::ExtendedColorType::L8)?;
        files.push(PathBuf::from(rel));
    }
    Ok(files)
}

/// Writes 8-bit samples (`color`: L8 or Rgb8) as a PNG, atomically, making its folder if needed.
fn write_png8(
    path: &Path,
    width: usize,
    height: usize,
    samples: &[u8],
    color: image::ExtendedColorType,
) -> Result<(), OutputError> {
    if let Some(parent) = path.parent() {
        std::fs::create_dir_all(parent).map_err(|e| write_err(parent, e))?;
    }
    write_atomically::<WriteError, _>(path, |tmp| {
        image::save_buffer_with_format(tmp, samples, width as u32, height as u32, color, image::ImageFormat::Png)
            .map_err(|e| WriteError { path: path.to_path_buf(), reason: e.to_string() })
    })
    .map_err(|e| write_err(path, e))
}

/// Writes an RGB canvas as PNG, atomically.
pub fn write_canvas(path: &Path, canvas: &Canvas) -> Result<(), OutputError> {
    write_png8(path, canvas.width, canvas.height, &canvas.rgb, image::ExtendedColorType::Rgb8)
}

/// The training curve as CSV text: step, wall_s, loss, val_psnr (empty when not validated),
/// phase ("search" or "train") and the search trial's number (empty for the real run). The
/// pose search's trials come first, each with its own steps; every `wall_s` is on one clock, from
/// the start of training.
pub fn curve_csv(search: &[SearchTrial], curve: &[CurvePoint]) -> String {
    let mut s = String::from("step,wall_s,loss,val_psnr,phase,trial\n");
    let row = |s: &mut String, p: &CurvePoint, phase: &str, trial: String| {
        let val = p.val_psnr.map_or(String::new(), |v| format!("{v:.4}"));
        s.push_str(&format!("{},{:.4},{:.6e},{val},{phase},{trial}\n", p.step, p.wall_s, p.loss));
    };
    for (k, t) in search.iter().enumerate() {
        for p in &t.curve {
            row(&mut s, p, "search", k.to_string());
        }
    }
    for p in curve {
        row(&mut s, p, "train", String::new());
    }
    s
}

fn write_report(dir: &Path, v: &VersionInputs, seen: &[FrameAndRender]) -> Result<Vec<PathBuf>, OutputError> {
    let mut files = vec![write_json(dir, "report/metrics.json", v.metrics)?];
    let search = &v.metrics.pose_search;
    files.push(write_bytes(dir, "report/curve.csv", curve_csv(search, v.curve).as_bytes())?);
    let val: Vec<(f64, f64)> = v.curve.iter().filter_map(|p| p.val_psnr.map(|q| (p.wall_s, q))).collect();
    let batch_psnr = |p: &CurvePoint| (p.loss > 0.0).then(|| (p.wall_s, -10.0 * p.loss.log10()));
    let loss: Vec<(f64, f64)> = v.curve.iter().filter_map(batch_psnr).collect();
    // Each trial is its own short run: a break between trials keeps them apart on one series.
    let trials: Vec<(f64, f64)> = search
        .iter()
        .flat_map(|t| t.curve.iter().filter_map(batch_psnr).chain(std::iter::once((f64::NAN, f64::NAN))))
        .collect();
    let mut series = Vec::new();
    if !search.is_empty() {
        series.push(Series { label: format!("pose search, {} trials (batch)", search.len()), points: trials });
    }
    series.push(Series { label: "train batch".into(), points: loss });
    series.push(Series { label: "validation".into(), points: val });
    let chart = plot::line_chart(
        &format!("{} training", v.metrics.pass_id),
        "wall time since training started (s)",
        "PSNR (dB)",
        &series,
        760,
        440,
    );
    write_canvas(&dir.join("report/curve.png"), &chart)?;
    files.push(PathBuf::from("report/curve.png"));
    write_canvas(&dir.join("report/contact_sheet.png"), &contact_sheet(v, seen))?;
    files.push(PathBuf::from("report/contact_sheet.png"));
    Ok(files)
}

/// Inputs beside their renders: one cell pair per frame, held-out frames marked with "H".
fn contact_sheet(v: &VersionInputs, seen: &[FrameAndRender]) -> Canvas {
    let m = v.model;
    let (w, h) = (m.width, m.height);
    let cols = 4;
    let n = seen.len();
    let rows = n.div_ceil(cols);
    let (cell_w, cell_h) = (2 * w + 12, h + 16);
    let mut c = Canvas::new(cols * cell_w + 8, rows * cell_h + 8, [32, 32, 32]);
    for (i, fr) in seen.iter().enumerate() {
        let (x, y) = (4 + (i % cols) * cell_w, 4 + (i / cols) * cell_h);
        let input: Vec<f32> = fr
            .pixels
            .iter()
            .zip(&fr.valid)
            .map(|(&p, &ok)| if ok { (p as f64 / m.intensity_scale) as f32 } else { 0.0 })
            .collect();
        c.blit_gray(x, y + 12, w, h, &input);
        c.blit_gray(x + w + 2, y + 12, w, h, &fr.render.intensity);
        let label = if m.heldout.contains(&i) { format!("{i} H") } else { format!("{i}") };
        c.text(x as i32, y as i32, &label, [255, 200, 0], 11);
    }
    c
}
