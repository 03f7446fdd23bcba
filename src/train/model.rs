//! The trained model: field, the pass's cameras, per-frame appearance, and the optimiser state that
//! makes training resumable. Pure data plus the packing of camera parameters into the flat vector
//! the camera optimiser works on. Serialisation is in `checkpoint`.
//!
//! Camera parametrisation. Frame i's rotation is the axis-angle ω_i = δ_i + a·τ_i, where δ_i is a
//! per-frame residual, `a` one learned sweep vector (axis × rate) shared by the pass and τ_i the
//! frame's time, centred and scaled to [−½, ½]. With pose_init = "identity" `a` stays 0 (NeRF--);
//! with "sweep" it is learned, so the dominant, uniform part of the aspect change is a single
//! 3-vector every frame's gradient pushes on. The pinhole's focal is shared: f = a_f² · W (NeRF--).

use serde::{Deserialize, Serialize};

use super::adam::AdamState;
use super::camera::{Camera, CameraGrad, CameraKind, Orthographic, Pinhole};
use super::field::Field;
use super::occupancy::Occupancy;
use super::TrainConfig;

/// Parameters per frame in the flat camera vector: rotation (3) then offset+log-scale or translation (3).
pub const CAMERA_PARAMS_PER_FRAME: usize = 6;

/// The cameras of every frame of the pass (held-out frames included: their cameras are filled by
/// `eval::fit_heldout`, and start from the sweep).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CameraSet {
    pub kind: CameraKind,
    /// Per frame [δ (3), offset x, offset y, ln s] (orthographic) or [δ (3), translation (3)] (pinhole).
    pub per_frame: Vec<[f64; 6]>,
    /// Sweep vector a (rad per unit of τ).
    pub sweep: [f64; 3],
    /// Pinhole focal parameter a_f (f = a_f² W); unused for orthographic.
    pub focal_a: f64,
    /// τ_i per frame.
    pub tau: Vec<f64>,
    /// Frame width the focal refers to.
    pub width: usize,
}

impl CameraSet {
    pub fn identity(kind: CameraKind, n_frames: usize, tau: Vec<f64>, width: usize) -> CameraSet {
        CameraSet { kind, per_frame: vec![[0.0; 6]; n_frames], sweep: [0.0; 3], focal_a: 1.0, tau, width }
    }

    pub fn n_frames(&self) -> usize {
        self.per_frame.len()
    }

    /// Frame i's effective camera, for a frame `width` pixels wide (the pinhole focal scales with it).
    pub fn camera_at_width(&self, i: usize, width: usize) -> Camera {
        let p = &self.per_frame[i];
        let t = self.tau[i];
        let rot = [p[0] + self.sweep[0] * t, p[1] + self.sweep[1] * t, p[2] + self.sweep[2] * t];
        match self.kind {
            CameraKind::Orthographic => {
                Camera::Orthographic(Orthographic { rot, offset: [p[3], p[4]], log_scale: p[5] })
            }
            CameraKind::Pinhole => Camera::Pinhole(Pinhole {
                rot,
                trans: [p[3], p[4], p[5]],
                focal_px: self.focal_a * self.focal_a * width as f64,
            }),
        }
    }

    /// Frame i's camera at the training resolution.
    pub fn camera(&self, i: usize) -> Camera {
        self.camera_at_width(i, self.width)
    }

    /// Set frame i's per-frame parameters so its effective camera equals `cam` (sweep unchanged).
    pub fn set_camera(&mut self, i: usize, cam: &Camera) {
        let t = self.tau[i];
        let r = cam.rot();
        let delta = [r[0] - self.sweep[0] * t, r[1] - self.sweep[1] * t, r[2] - self.sweep[2] * t];
        self.per_frame[i] = match cam {
            Camera::Orthographic(c) => [delta[0], delta[1], delta[2], c.offset[0], c.offset[1], c.log_scale],
            Camera::Pinhole(c) => [delta[0], delta[1], delta[2], c.trans[0], c.trans[1], c.trans[2]],
        };
    }

    /// Length of the flat camera vector: per-frame parameters, sweep (3), focal (1).
    pub fn n_params(&self) -> usize {
        self.per_frame.len() * CAMERA_PARAMS_PER_FRAME + 4
    }

    pub fn pack(&self, out: &mut Vec<f64>) {
        for p in &self.per_frame {
            out.extend_from_slice(p);
        }
        out.extend_from_slice(&self.sweep);
        out.push(self.focal_a);
    }

    pub fn unpack(&mut self, v: &[f64]) {
        let n = self.per_frame.len();
        for (i, p) in self.per_frame.iter_mut().enumerate() {
            p.copy_from_slice(&v[i * 6..i * 6 + 6]);
        }
        self.sweep.copy_from_slice(&v[n * 6..n * 6 + 3]);
        self.focal_a = v[n * 6 + 3];
    }

    /// Add frame i's effective-camera gradient into the flat gradient vector (chain through the
    /// sweep and the shared focal).
    pub fn accumulate_grad(&self, i: usize, g: &CameraGrad, flat: &mut [f64]) {
        let n = self.per_frame.len();
        let t = self.tau[i];
        for a in 0..3 {
            flat[i * 6 + a] += g.rot[a];
            flat[n * 6 + a] += t * g.rot[a];
        }
        match self.kind {
            CameraKind::Orthographic => {
                flat[i * 6 + 3] += g.trans[0];
                flat[i * 6 + 4] += g.trans[1];
                flat[i * 6 + 5] += g.scale;
            }
            CameraKind::Pinhole => {
                for a in 0..3 {
                    flat[i * 6 + 3 + a] += g.trans[a];
                }
                flat[n * 6 + 3] += g.scale * 2.0 * self.focal_a * self.width as f64;
            }
        }
    }
}

/// Per-frame photometric model: observed = exp(log_gain) · rendered + offset.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Appearance {
    pub log_gain: f64,
    pub offset: f64,
}

/// Everything the optimisers carry between steps, so a resumed run continues the same curve.
#[derive(Clone, Debug, PartialEq)]
pub struct OptimState {
    pub field: AdamState<f32>,
    /// One Adam over [cameras (flat), appearance (2 per frame)].
    pub camera: AdamState<f64>,
    /// Steps taken.
    pub step: u64,
    /// Multiplier on every learning rate, halved at each NaN rollback.
    pub lr_scale: f64,
    pub n_rollbacks: u32,
    /// Early stopping: best validation MSE so far and evaluations since it improved.
    pub best_val_mse: f64,
    pub evals_since_best: u32,
}

/// A trained (or training) model of one pass.
#[derive(Clone, Debug, PartialEq)]
pub struct Model {
    pub field: Field,
    pub cameras: CameraSet,
    pub appearance: Vec<Appearance>,
    pub occupancy: Occupancy,
    pub optim: OptimState,
    /// Training resolution (pixels) the cameras refer to.
    pub width: usize,
    pub height: usize,
    /// Raw intensity that maps to 1.0 (the pass's robust peak): normalised = raw / intensity_scale.
    pub intensity_scale: f64,
    /// Frames held out for evaluation (indices into the pass).
    pub heldout: Vec<usize>,
    /// The configuration the model was trained with (resume refuses a different field or camera).
    pub config: TrainConfig,
}

impl Model {
    /// The camera of frame i at the training resolution.
    pub fn camera(&self, i: usize) -> Camera {
        self.cameras.camera(i)
    }
}

impl Model {
    /// A model around a given field and cameras with fresh optimiser state: for rendering scenes
    /// with a known field (tests, synthetic references) and for starting a run from known poses.
    pub fn with_field(field: Field, cameras: CameraSet, width: usize, height: usize, config: TrainConfig) -> Model {
        let n_frames = cameras.n_frames();
        let n_cam = cameras.n_params() + 2 * n_frames;
        let occ_res = super::trainer::occupancy_res(&field);
        Model {
            optim: OptimState {
                field: AdamState::new(field.n_params()),
                camera: AdamState::new(n_cam),
                step: 0,
                lr_scale: 1.0,
                n_rollbacks: 0,
                best_val_mse: f64::INFINITY,
                evals_since_best: 0,
            },
            field,
            cameras,
            appearance: vec![Appearance::default(); n_frames],
            occupancy: Occupancy::full(occ_res),
            width,
            height,
            intensity_scale: 1.0,
            heldout: Vec::new(),
            config,
        }
    }
}
