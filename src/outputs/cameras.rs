//! `cameras.json` (satd's own camera record, per frame with its UTC/MJD) and `transforms.json`
//! (the nerfstudio / instant-ngp convention: camera-to-world matrices, orthographic cameras as
//! distant pinholes with per-frame focal lengths).

use serde::Serialize;

use super::VersionInputs;
use crate::train::camera::{so3_exp, transpose, Camera, Mat3};

#[derive(Serialize)]
pub(super) struct CameraEntry {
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
pub(super) struct FrameTime {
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
pub(super) struct CamerasFile {
    kind: String,
    width: usize,
    height: usize,
    intensity_scale: f64,
    sweep: [f64; 3],
    focal_a: f64,
    frames: Vec<CameraEntry>,
}

pub(super) fn cameras_json(v: &VersionInputs) -> CamerasFile {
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
pub(super) const ORTHO_AS_PINHOLE_DISTANCE: f64 = 1000.0;

/// One frame of transforms.json, with its own intrinsics: the per-frame focal carries each
/// frame's learned magnification (nerfstudio and instant-ngp read frame-level `fl_x` … `h`).
#[derive(Serialize)]
pub(super) struct TransformFrame {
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

/// The file: no file-level intrinsics, because nerfstudio lets a file-level `fl_x` override
/// every frame's (it would collapse the per-frame magnification to one focal).
#[derive(Serialize)]
pub(super) struct TransformsFile {
    camera_model: &'static str,
    /// satd's own note on the convention, ignored by nerfstudio/instant-ngp loaders.
    satd_note: &'static str,
    /// The linear value that the 8-bit frames' level 255 stands for, in the units of
    /// `frames/` (the model's intensity scale is 1).
    satd_frames_8bit_scale: f64,
    frames: Vec<TransformFrame>,
}

/// Camera-to-world in the OpenGL convention (x right, y up, looking along −z) of nerfstudio and
/// instant-ngp, with the focal in pixels of a `width`-wide frame.
pub(super) fn camera_to_world(cam: &Camera, width: usize) -> ([[f64; 4]; 4], f64) {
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
            let centre = c.centre();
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

pub(super) fn transforms_json(v: &VersionInputs) -> TransformsFile {
    let m = v.model;
    let (w, h) = v.frames.first().map_or((m.width, m.height), |f| (f.width, f.height));
    let frames: Vec<TransformFrame> = (0..m.cameras.n_frames().min(v.names.len()))
        .map(|i| {
            let cam = m.cameras.camera_at_width(i, w);
            let (matrix, f) = camera_to_world(&cam, w);
            TransformFrame {
                file_path: format!("{}/{}.png", super::FRAMES_8BIT_DIR, v.names[i]),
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
    TransformsFile {
        camera_model: "OPENCV",
        satd_note: "orthographic cameras are written as their pinhole limit at 1000 box half-widths; each frame carries its own fl_x/fl_y (its learned magnification), cx/cy and w/h; file_path names 8-bit greyscale PNGs whose levels are the sRGB encoding of frames/ (16-bit, linear) divided by satd_frames_8bit_scale",
        satd_frames_8bit_scale: 1.0,
        frames,
    }
}
