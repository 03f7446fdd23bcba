//! The trained model: field, the pass's cameras, per-frame appearance, and the optimiser state that
//! makes training resumable. Pure data plus the packing of camera parameters into the flat vector
//! the camera optimiser works on. Serialisation is in `checkpoint`.
//!
//! Camera parametrisation. Frame i's rotation is the axis-angle ω_i = δ_i + a·τ_i, where δ_i is a
//! per-frame residual, `a` one learned sweep vector (axis × rate) shared by the pass and τ_i the
//! frame's time, centred and scaled to [−½, ½]. With pose_init = "identity" `a` stays 0 (NeRF--);
//! with "sweep" it is learned, so the dominant, uniform part of the aspect change is a single
//! 3-vector every frame's gradient pushes on. The pinhole's focal is shared: f = a_f² · W (NeRF--).
//!
//! With pose_init = "flyby" the shared path is a straight-line pass instead of a uniform rotation:
//! a satellite moving at constant velocity past the telescope is seen along a line of sight that
//! turns by θ_i = atan(ρ (τ_i − τ_c)) about one axis (ρ = |a|, τ_c the time of closest approach),
//! while its range grows as 1/cos θ_i, so the magnification falls as cos θ_i:
//! ω_i = δ_i + â θ_i and ln s_i = σ_i − ½ ln(1 + ρ² (τ_i − τ_c)²). Tying scale to rotation is
//! meant to weaken the orthographic bas-relief ambiguity (less rotation + a deeper object fits the
//! images almost as well): the object's size change along the pass then constrains ρ. Measured on
//! the reference pass it does not, by itself, lead an identity start out of the small-rotation
//! basin (7.1° error, as without it); it is an option, not the default.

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
    /// The shared path is a straight-line flyby (see the module doc) rather than a uniform sweep.
    #[serde(default)]
    pub flyby: bool,
    /// τ_c: the time of closest approach of a flyby path, in τ units.
    #[serde(default)]
    pub closest_tau: f64,
    /// τ_i per frame.
    pub tau: Vec<f64>,
    /// Frame width the focal refers to.
    pub width: usize,
}

impl CameraSet {
    pub fn identity(kind: CameraKind, n_frames: usize, tau: Vec<f64>, width: usize) -> CameraSet {
        CameraSet {
            kind,
            per_frame: vec![[0.0; 6]; n_frames],
            sweep: [0.0; 3],
            focal_a: 1.0,
            flyby: false,
            closest_tau: 0.0,
            tau,
            width,
        }
    }

    pub fn n_frames(&self) -> usize {
        self.per_frame.len()
    }

    /// The shared path's contribution at time τ: rotation (3) and, for a flyby, ln s (else 0).
    pub fn path_at(&self, tau: f64) -> ([f64; 3], f64) {
        let a = self.sweep;
        if !self.flyby {
            return ([a[0] * tau, a[1] * tau, a[2] * tau], 0.0);
        }
        let rho = (a[0] * a[0] + a[1] * a[1] + a[2] * a[2]).sqrt();
        let u = tau - self.closest_tau;
        let x = rho * u;
        // θ/ρ = atan(ρu)/ρ → u as ρ → 0; the series keeps it exact to f64 there.
        let theta_over_rho = if x.abs() < 1e-4 { u * (1.0 - x * x / 3.0) } else { x.atan() / rho };
        ([a[0] * theta_over_rho, a[1] * theta_over_rho, a[2] * theta_over_rho], -0.5 * (x * x).ln_1p())
    }

    /// Frame i's effective parameters: [rotation (3), offset or translation (3)], the shared path
    /// folded in (for a flyby also into ln s).
    pub fn effective_params(&self, i: usize) -> [f64; 6] {
        let mut p = self.per_frame[i];
        let (rot, log_scale) = self.path_at(self.tau[i]);
        for a in 0..3 {
            p[a] += rot[a];
        }
        if self.kind == CameraKind::Orthographic {
            p[5] += log_scale;
        }
        p
    }

    /// Frame i's effective camera, for a frame `width` pixels wide (the pinhole focal scales with it).
    pub fn camera_at_width(&self, i: usize, width: usize) -> Camera {
        let p = self.effective_params(i);
        let rot = [p[0], p[1], p[2]];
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

    /// Set frame i's per-frame parameters so its effective camera equals `cam` (path unchanged).
    pub fn set_camera(&mut self, i: usize, cam: &Camera) {
        let (path_rot, path_log_scale) = self.path_at(self.tau[i]);
        let r = cam.rot();
        let delta = [r[0] - path_rot[0], r[1] - path_rot[1], r[2] - path_rot[2]];
        self.per_frame[i] = match cam {
            Camera::Orthographic(c) => {
                [delta[0], delta[1], delta[2], c.offset[0], c.offset[1], c.log_scale - path_log_scale]
            }
            Camera::Pinhole(c) => [delta[0], delta[1], delta[2], c.trans[0], c.trans[1], c.trans[2]],
        };
    }

    /// Length of the flat camera vector: per-frame parameters, sweep (3), focal (1), τ_c (1).
    pub fn n_params(&self) -> usize {
        self.per_frame.len() * CAMERA_PARAMS_PER_FRAME + 5
    }

    pub fn pack(&self, out: &mut Vec<f64>) {
        for p in &self.per_frame {
            out.extend_from_slice(p);
        }
        out.extend_from_slice(&self.sweep);
        out.push(self.focal_a);
        out.push(self.closest_tau);
    }

    pub fn unpack(&mut self, v: &[f64]) {
        let n = self.per_frame.len();
        for (i, p) in self.per_frame.iter_mut().enumerate() {
            p.copy_from_slice(&v[i * 6..i * 6 + 6]);
        }
        self.sweep.copy_from_slice(&v[n * 6..n * 6 + 3]);
        self.focal_a = v[n * 6 + 3];
        self.closest_tau = v[n * 6 + 4];
    }

    /// Add frame i's effective-camera gradient into the flat gradient vector (chain through the
    /// shared path and the shared focal).
    pub fn accumulate_grad(&self, i: usize, g: &CameraGrad, flat: &mut [f64]) {
        let n = self.per_frame.len();
        let t = self.tau[i];
        for a in 0..3 {
            flat[i * 6 + a] += g.rot[a];
        }
        if self.flyby {
            let d = self.path_jacobian(t);
            let d_log_scale = if self.kind == CameraKind::Orthographic { g.scale } else { 0.0 };
            for j in 0..3 {
                flat[n * 6 + j] += (0..3).map(|k| g.rot[k] * d.rot_by_sweep[k][j]).sum::<f64>()
                    + d_log_scale * d.log_scale_by_sweep[j];
            }
            flat[n * 6 + 4] +=
                (0..3).map(|k| g.rot[k] * d.rot_by_closest[k]).sum::<f64>() + d_log_scale * d.log_scale_by_closest;
        } else {
            for a in 0..3 {
                flat[n * 6 + a] += t * g.rot[a];
            }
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

/// Derivatives of a flyby path's rotation and ln s at one τ with respect to the sweep vector a and τ_c.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PathJacobian {
    /// ∂ω_k/∂a_j.
    pub rot_by_sweep: [[f64; 3]; 3],
    pub rot_by_closest: [f64; 3],
    pub log_scale_by_sweep: [f64; 3],
    pub log_scale_by_closest: f64,
}

impl CameraSet {
    /// The flyby path's Jacobian at τ (see `path_at`): with ρ = |a|, u = τ − τ_c, g(ρ) = atan(ρu)/ρ,
    /// ω = a g, ln s = −½ ln(1 + ρ²u²).
    pub fn path_jacobian(&self, tau: f64) -> PathJacobian {
        let a = self.sweep;
        let rho = (a[0] * a[0] + a[1] * a[1] + a[2] * a[2]).sqrt();
        let u = tau - self.closest_tau;
        let x = rho * u;
        let q = 1.0 / (1.0 + x * x);
        // g and dg/dρ / ρ (the form the chain rule needs, ∂ρ/∂a = a/ρ), by series near ρu = 0
        // where the closed form cancels catastrophically.
        let (g, dg_over_rho) = if x.abs() < 1e-4 {
            (u * (1.0 - x * x / 3.0), u * u * u * (-2.0 / 3.0 + 0.8 * x * x))
        } else {
            let g = x.atan() / rho;
            (g, (u * q - g) / (rho * rho))
        };
        let mut rot_by_sweep = [[0.0; 3]; 3];
        for k in 0..3 {
            for j in 0..3 {
                rot_by_sweep[k][j] = if k == j { g } else { 0.0 } + a[k] * dg_over_rho * a[j];
            }
        }
        // ∂g/∂u = q, so ∂ω/∂τ_c = −a q; ln s = −½ ln(1 + ρ²u²) gives ∂/∂a_j = −u² q a_j, ∂/∂τ_c = ρ² u q.
        PathJacobian {
            rot_by_sweep,
            rot_by_closest: [-a[0] * q, -a[1] * q, -a[2] * q],
            log_scale_by_sweep: [-u * u * q * a[0], -u * u * q * a[1], -u * u * q * a[2]],
            log_scale_by_closest: rho * rho * u * q,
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
        let occ_res = super::occupancy::occupancy_res(&field);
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

#[cfg(test)]
mod tests {
    use super::*;

    fn flyby_set(sweep: [f64; 3], closest_tau: f64) -> CameraSet {
        let mut s = CameraSet::identity(CameraKind::Orthographic, 5, vec![-0.5, -0.2, 0.0, 0.3, 0.5], 64);
        s.flyby = true;
        s.sweep = sweep;
        s.closest_tau = closest_tau;
        s
    }

    /// The analytic path Jacobian against central differences of `path_at`, including the
    /// near-zero rate where the closed form would cancel.
    #[test]
    fn flyby_path_jacobian_matches_central_differences() {
        for (sweep, tc) in [([0.3, -0.5, 0.1], 0.12), ([2e-6, 1e-6, 0.0], -0.2), ([1.4, 0.2, -0.3], 0.4)] {
            let base = flyby_set(sweep, tc);
            for &tau in &[-0.5, -0.1, 0.37] {
                let j = base.path_jacobian(tau);
                let h = 1e-6;
                for a in 0..3 {
                    let (mut p, mut m) = (base.clone(), base.clone());
                    p.sweep[a] += h;
                    m.sweep[a] -= h;
                    let ((rp, sp), (rm, sm)) = (p.path_at(tau), m.path_at(tau));
                    for k in 0..3 {
                        let fd = (rp[k] - rm[k]) / (2.0 * h);
                        assert!(
                            (fd - j.rot_by_sweep[k][a]).abs() < 1e-7,
                            "dω{k}/da{a}: {fd} vs {}",
                            j.rot_by_sweep[k][a]
                        );
                    }
                    let fd = (sp - sm) / (2.0 * h);
                    assert!(
                        (fd - j.log_scale_by_sweep[a]).abs() < 1e-7,
                        "dlns/da{a}: {fd} vs {}",
                        j.log_scale_by_sweep[a]
                    );
                }
                let (mut p, mut m) = (base.clone(), base.clone());
                p.closest_tau += h;
                m.closest_tau -= h;
                let ((rp, sp), (rm, sm)) = (p.path_at(tau), m.path_at(tau));
                for k in 0..3 {
                    let fd = (rp[k] - rm[k]) / (2.0 * h);
                    assert!((fd - j.rot_by_closest[k]).abs() < 1e-7);
                }
                assert!(((sp - sm) / (2.0 * h) - j.log_scale_by_closest).abs() < 1e-7);
            }
        }
    }

    /// A flyby's geometry in closed form: at τ − τ_c = u the line of sight has turned by
    /// atan(ρu) and the magnification is cos of that angle.
    #[test]
    fn flyby_path_is_a_straight_line_pass() {
        let rho: f64 = 0.8;
        let set = flyby_set([0.0, rho, 0.0], 0.1);
        let (rot, log_s) = set.path_at(0.5);
        let theta = (rho * 0.4).atan();
        assert!((rot[1] - theta).abs() < 1e-12 && rot[0] == 0.0 && rot[2] == 0.0);
        assert!((log_s - theta.cos().ln()).abs() < 1e-12);
        // The effective camera and set_camera are inverse to each other with the path on.
        let mut s = set.clone();
        s.per_frame[3] = [0.01, -0.02, 0.03, 0.1, -0.1, 0.05];
        let cam = s.camera(3);
        let mut t = set.clone();
        t.set_camera(3, &cam);
        for c in 0..6 {
            assert!((t.per_frame[3][c] - s.per_frame[3][c]).abs() < 1e-12);
        }
    }

    /// accumulate_grad chains a camera gradient through the flyby path as the Jacobian says.
    #[test]
    fn flyby_gradient_reaches_rate_and_closest_approach() {
        let set = flyby_set([0.1, 0.6, 0.0], 0.05);
        let g = CameraGrad { rot: [0.2, -1.0, 0.4], trans: [0.0; 3], scale: 0.7 };
        let mut flat = vec![0.0; set.n_params()];
        set.accumulate_grad(4, &g, &mut flat);
        let j = set.path_jacobian(set.tau[4]);
        let n = set.n_frames();
        for a in 0..3 {
            let want = (0..3).map(|k| g.rot[k] * j.rot_by_sweep[k][a]).sum::<f64>() + g.scale * j.log_scale_by_sweep[a];
            assert!((flat[n * 6 + a] - want).abs() < 1e-12);
        }
        assert!(flat[n * 6 + 4].abs() > 0.0);
        assert_eq!(flat[4 * 6 + 5], 0.7);
    }
}
