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
use crate::ingest::{image16, write_atomically, HeaderCard, HeaderValue, IngestError};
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
    let model_bytes = v.model.to_safetensors_bytes(&v.model_metadata);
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

/// The header of `report/lightcurve.csv`; the comment lines above it state the units.
const LIGHT_CURVE_COLUMNS: &str =
    "frame,name,heldout,utc,mjd,measured_flux,model_flux,gain,offset,phase_deg,aspect_deg,range_km";

/// `report/lightcurve.csv` (per frame: time, the measured object flux, the model's prediction of
/// it, the learned gain and offset, and the ephemeris geometry when known),
/// `report/lightcurve_novel.csv` (the field's flux along the novel-view trajectory, at the
/// training frames' median gain) and `report/lightcurve.png`.
///
/// Flux is the frame's calibrated intensity (above sky) summed over the crop window, in source
/// pixels: each model pixel counts (crop scale × frame width / model width)² source pixels, so
/// frames cropped at different scales compare. Measured and predicted are summed over the same
/// valid pixels; the prediction includes the frame's learned gain and offset, as training fitted.
fn write_light_curve(
    dir: &Path,
    v: &VersionInputs,
    seen: &[FrameAndRender],
    trajectory: &[Camera],
    view_taus: &[f64],
    view_times: &[Option<crate::time::UtcTime>],
) -> Result<Vec<PathBuf>, OutputError> {
    let m = v.model;
    let (w, h) = (m.width, m.height);
    let source_px = |f: &Frame| f.meta.crop.map_or(1.0, |c| c.scale * f.width as f64 / w as f64);
    let mut csv = String::from(
        "# flux: calibrated intensity above sky summed over the crop window, per source pixel (ADU or e- as calibrated)\n\
         # model_flux: the model's render of the frame with its learned gain and offset; gain = exp(log_gain)\n",
    );
    csv.push_str(LIGHT_CURVE_COLUMNS);
    csv.push('\n');
    let (mut measured_pts, mut model_pts, mut gains) = (Vec::new(), Vec::new(), Vec::new());
    let fmt_opt = |x: Option<f64>, digits: usize| x.map(|x| format!("{x:.digits$}")).unwrap_or_default();
    for (i, (frame, fr)) in v.frames.iter().zip(seen).enumerate() {
        let area = source_px(frame).powi(2);
        let (mut measured, mut predicted) = (0.0f64, 0.0f64);
        for ((&p, &ok), &r) in fr.pixels.iter().zip(&fr.valid).zip(&fr.render.intensity) {
            if ok {
                measured += p as f64;
                predicted += r as f64 * m.intensity_scale;
            }
        }
        let (measured, predicted) = (measured * area, predicted * area);
        let a = m.appearance[i];
        let heldout = m.heldout.contains(&i);
        if !heldout {
            gains.push(a.log_gain.exp());
        }
        let time = frame.meta.time;
        let geo = v.metrics.geometry.get(i);
        let name = v.names.get(i).map(String::as_str).unwrap_or("");
        csv.push_str(&format!(
            "{i},{name},{heldout},{},{},{measured:.6e},{predicted:.6e},{:.6},{:.6e},{},{},{}\n",
            time.map(|t| t.to_iso()).unwrap_or_default(),
            fmt_opt(time.map(|t| t.mjd()), 8),
            a.log_gain.exp(),
            a.offset * m.intensity_scale,
            fmt_opt(geo.map(|g| g.phase_angle_deg), 3),
            fmt_opt(geo.map(|g| g.aspect_angle_deg), 3),
            fmt_opt(geo.map(|g| g.range_km), 3),
        ));
        let x = m.cameras.tau[i];
        measured_pts.push((x, measured));
        model_pts.push((x, predicted));
    }
    let mut files = vec![write_bytes(dir, "report/lightcurve.csv", csv.as_bytes())?];

    // The novel views: the field alone through each trajectory camera, at the training frames'
    // median gain (the gain absorbs exposure and transparency, which a novel view has no value of).
    gains.sort_by(f64::total_cmp);
    let gain = gains.get(gains.len() / 2).copied().unwrap_or(1.0);
    let mut scales: Vec<f64> = v.frames.iter().map(|f| source_px(f).powi(2)).collect();
    scales.sort_by(f64::total_cmp);
    let area = scales.get(scales.len() / 2).copied().unwrap_or(1.0);
    let mut novel = String::from(
        "# the field's flux through each novel-view camera at the training frames' median gain, summed as in lightcurve.csv\n\
         view,tau,utc,mjd,model_flux\n",
    );
    let mut novel_pts = Vec::new();
    for (k, ((cam, &tau), &time)) in trajectory.iter().zip(view_taus).zip(view_times).enumerate() {
        let view = render_view(m, cam, w, h);
        let flux = view.intensity.iter().map(|&c| c as f64).sum::<f64>() * m.intensity_scale * gain * area;
        novel.push_str(&format!(
            "{k},{tau:.6},{},{},{flux:.6e}\n",
            time.map(|t| t.to_iso()).unwrap_or_default(),
            fmt_opt(time.map(|t| t.mjd()), 8)
        ));
        novel_pts.push((tau, flux));
    }
    files.push(write_bytes(dir, "report/lightcurve_novel.csv", novel.as_bytes())?);
    let chart = plot::line_chart(
        &format!("{} light curve", v.metrics.pass_id),
        "pass time (tau)",
        "flux",
        &[
            Series { label: "measured".into(), points: measured_pts },
            Series { label: "model".into(), points: model_pts },
            Series { label: "novel views".into(), points: novel_pts },
        ],
        720,
        420,
    );
    write_canvas(&dir.join("report/lightcurve.png"), &chart)?;
    files.push(PathBuf::from("report/lightcurve.png"));
    Ok(files)
}

/// The time at τ = 0 and seconds per unit τ, by least squares over the frames whose header gave a
/// time (τ is the model's normalised frame time); `None` with fewer than two timed frames.
fn time_of_tau(v: &VersionInputs) -> (Option<crate::time::UtcTime>, Option<f64>) {
    let m = v.model;
    let timed: Vec<(f64, crate::time::UtcTime)> = (0..v.frames.len().min(m.cameras.n_frames()))
        .filter_map(|i| v.frames[i].meta.time.map(|t| (m.cameras.tau[i], t)))
        .collect();
    let Some(&(_, first)) = timed.first() else { return (None, None) };
    let pts: Vec<(f64, f64)> = timed.iter().map(|&(tau, t)| (tau, t.seconds_since(first))).collect();
    let n = pts.len() as f64;
    let (mx, my) = (pts.iter().map(|p| p.0).sum::<f64>() / n, pts.iter().map(|p| p.1).sum::<f64>() / n);
    let sxx: f64 = pts.iter().map(|p| (p.0 - mx).powi(2)).sum();
    if pts.len() < 2 || sxx <= 0.0 {
        return (None, None);
    }
    let rate = pts.iter().map(|p| (p.0 - mx) * (p.1 - my)).sum::<f64>() / sxx;
    (first.checked_plus_seconds(my - rate * mx), Some(rate))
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
    write_atomically(&path, |tmp| fs::write(tmp, bytes).map_err(|e| IngestError::io(&path, "writing", &e)))
        .map_err(|e| write_err(&path, e))?;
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
    write_atomically(&path, |tmp| crate::ingest::fits::write_f32(tmp, width, height, values, cards))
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

/// What every FITS product of a version carries: the target, the provenance and, per view, the
/// time it stands for (a novel view's τ mapped through the pass's frame times).
#[derive(Clone, Debug, Default)]
pub struct FitsProvenance {
    pub target: Option<String>,
    pub norad_id: Option<String>,
    pub pass_id: Option<String>,
    /// sha256 of the model.safetensors the products were rendered from (with the pass id, it
    /// identifies the published version: the manifest lists each version's model hash).
    pub model_sha256: Option<String>,
    pub view_times: Vec<Option<crate::time::UtcTime>>,
}

impl FitsProvenance {
    /// Cards common to every product of the version.
    fn cards(&self) -> Vec<HeaderCard> {
        let text = |k: &str, v: &str, c: &str| HeaderCard::new(k, HeaderValue::Str(v.to_string())).with_comment(c);
        let mut cards = vec![
            text("ORIGIN", "satd", "software that wrote this file"),
            text("SATDVER", env!("CARGO_PKG_VERSION"), "satd version"),
        ];
        if let Some(t) = &self.target {
            cards.push(text("OBJECT", t, "target as the frames' headers named it"));
        }
        if let Some(n) = &self.norad_id {
            cards.push(text("NORAD_ID", n, "catalogue number from the frames' headers"));
        }
        if let Some(p) = &self.pass_id {
            cards.push(text("PASSID", p, "satd pass id"));
        }
        if let Some(sha) = &self.model_sha256 {
            // 64 hex digits do not fit one 68-character string value with a comment: two cards.
            cards.push(text("MODSHA1", &sha[..sha.len().min(32)], "model.safetensors sha256, first half"));
            cards.push(text("MODSHA2", &sha[sha.len().min(32)..], "model.safetensors sha256, second half"));
        }
        cards
    }
}

/// Renders `cameras` into `dir/views/` (16-bit PNG + FITS + animated GIF; `views/views.json`
/// records the PNG scale) and `dir/depth/` (EXR Z + A, FITS, PNG previews); returns the files
/// relative to `dir`. The PNGs are scaled by the brightest view so a glint is not clipped.
pub fn write_views_and_depth(
    dir: &Path,
    m: &Model,
    cameras: &[Camera],
    provenance: &FitsProvenance,
) -> Result<Vec<PathBuf>, OutputError> {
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
    // Full scale of the PNG previews: the brightest pixel of any view (at least the pass's
    // robust peak, 1.0), so a glint above the robust peak is not clipped.
    let full_scale =
        views.iter().flat_map(|v| v.intensity.iter().copied()).filter(|x| x.is_finite()).fold(1.0f32, f32::max);
    let common = provenance.cards();
    let depth_unit = match m.cameras.kind {
        crate::train::camera::CameraKind::Orthographic => {
            "box half-widths along the view axis from the box centre's plane"
        }
        crate::train::camera::CameraKind::Pinhole => "box half-widths along the camera axis from the camera",
    };
    for (k, view) in views.iter().enumerate() {
        let rel = format!("views/view_{k:03}.png");
        let scaled: Vec<f32> = view.intensity.iter().map(|&x| x / full_scale).collect();
        image16::write_png16(&dir.join(&rel), w, h, &to_u16(&scaled)).map_err(|e| write_err(&dir.join(&rel), e))?;
        files.push(PathBuf::from(rel));
        gif_frames.push(scaled);

        let mut cards = common.clone();
        if let Some(t) = provenance.view_times.get(k).copied().flatten() {
            // FITS dates carry no zone letter; TIMESYS says the scale.
            let iso = t.to_iso();
            cards.push(
                HeaderCard::new("DATE-OBS", HeaderValue::Str(iso.trim_end_matches('Z').to_string()))
                    .with_comment("the view's pass time mapped to UTC"),
            );
            cards.push(
                HeaderCard::new("TIMESYS", HeaderValue::Str("UTC".into())).with_comment("time scale of DATE-OBS"),
            );
            cards.push(HeaderCard::new("MJD-OBS", HeaderValue::Float(t.mjd())).with_comment("the same, as MJD (UTC)"));
        }
        cards.push(HeaderCard::new("VIEW", HeaderValue::Int(k as i64)).with_comment("novel-view index"));
        let rel = format!("views/view_{k:03}.fits");
        let mut view_cards = cards.clone();
        view_cards.push(
            HeaderCard::new("BUNIT", HeaderValue::Str("relative".into())).with_comment("1 = the pass's robust peak"),
        );
        view_cards.push(
            HeaderCard::new("INTSCALE", HeaderValue::Float(m.intensity_scale))
                .with_comment("calibrated units above sky per BUNIT 1"),
        );
        files.push(write_fits_f32(dir, &rel, w, h, &view.intensity, &view_cards)?);
        let rel = format!("depth/view_{k:03}.fits");
        let background = |i: usize| !view.alpha[i].is_finite() || view.alpha[i] <= BACKGROUND_ALPHA;
        let depth: Vec<f32> =
            (0..view.depth.len()).map(|i| if background(i) { f32::NAN } else { view.depth[i] }).collect();
        let mut depth_cards = cards;
        depth_cards.push(HeaderCard::new("BUNIT", HeaderValue::Str("box".into())).with_comment(depth_unit));
        depth_cards
            .push(HeaderCard::new("COMMENT", HeaderValue::Str("NaN = background: no surface along the ray".into())));
        files.push(write_fits_f32(dir, &rel, w, h, &depth, &depth_cards)?);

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
    let scale = serde_json::json!({
        "png_full_scale": full_scale,
        "meaning": "a view PNG value of 65535 is this intensity (1 = the pass's robust peak); the GIF uses the same scale",
        "intensity_scale": m.intensity_scale,
        "fits": "views/*.fits hold the intensity unscaled (BUNIT relative, INTSCALE calibrated units per 1)",
    });
    files.push(write_json(dir, "views/views.json", &scale)?);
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

fn write_report(dir: &Path, v: &VersionInputs, seen: &[FrameAndRender]) -> Result<Vec<PathBuf>, OutputError> {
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
        c.text(x as i64, y as i64 + 2, &label, [255, 200, 0], 1);
    }
    c
}
