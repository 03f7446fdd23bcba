//! Images from a trained model: intensity, depth and alpha for any camera, a frame's view with its
//! learned appearance, and a smooth novel-view trajectory through and beyond the learned poses.
//! Pure: returns buffers; writing PNG/EXR is the publisher's job.
//!
//! Depth is the median of the ray's termination distribution (where the accumulated weight reaches
//! half of alpha: the depth of the surface the ray saw, `Composite::median_depth`), in box
//! units along the view axis (orthographic: from the plane through the box centre, positive away
//! from the camera; pinhole: from the camera centre). Where alpha is below 1e-4 depth is 0, never
//! NaN.

use super::camera::Camera;
use super::cpu::{MarchParams, RayTask};
use super::encoding::c2f_weights;
use super::field::Field;
use super::model::Model;

/// A rendered view, row-major, `width` × `height`.
#[derive(Clone, Debug, PartialEq)]
pub struct RenderedView {
    pub width: usize,
    pub height: usize,
    /// Composited intensity on the normalised scale (multiply by `Model::intensity_scale` for raw units).
    pub intensity: Vec<f32>,
    pub depth: Vec<f32>,
    pub alpha: Vec<f32>,
}

/// The march settings a trained model renders with: its grid's resolution, and for the MLP the
/// encoding window at the step training stopped. A run ended by its time budget or by early
/// stopping before `c2f_end` never trained its high frequencies, and opening them anyway renders
/// noise (measured: an MLP at 28.2 dB in validation at step 400 of 3000 scored 20.7 dB, the empty
/// render, when evaluated fully open).
pub fn render_params(model: &Model, width: usize, height: usize) -> MarchParams {
    let cfg = &model.config;
    let base = 2.0 * super::camera::BOX_HALF_DIAGONAL / cfg.samples_per_ray as f64;
    let (step, c2f) = match &model.field {
        Field::Grid(g) => ((base * cfg.grid_resolution as f64 / g.res as f64) as f32, Vec::new()),
        Field::Mlp(m) => {
            let progress = (model.optim.step as f64 / cfg.max_steps.max(1) as f64).min(1.0);
            (base as f32, c2f_weights(m.spec.pos_freqs, progress, cfg.c2f_start, cfg.c2f_end))
        }
    };
    MarchParams {
        step,
        t_min: cfg.early_termination,
        width,
        height,
        c2f,
        camera_grads: false,
        field_grads: false,
        bg_alpha_weight: 0.0,
        bg_threshold: 0.0,
        opacity_weight: 0.0,
        frame_weight: Vec::new(),
        sky_below: Vec::new(),
    }
}

/// Render the field through `camera` at `width` × `height` (no per-frame appearance applied).
/// A pinhole camera's focal must be in pixels of this width (`CameraSet::camera_at_width`).
pub fn render_view(model: &Model, camera: &Camera, width: usize, height: usize) -> RenderedView {
    let mp = render_params(model, width, height);
    let tasks: Vec<RayTask> = (0..width * height)
        .map(|i| RayTask { frame: 0, u: (i % width) as u32, v: (i / width) as u32, target: 0.0, jitter: 0.5 })
        .collect();
    let occ = model.config.occupancy.then_some(&model.occupancy);
    let comps = super::cpu::render_rays(&model.field, occ, std::slice::from_ref(camera), &tasks, &mp);
    let mut view = RenderedView {
        width,
        height,
        intensity: Vec::with_capacity(comps.len()),
        depth: Vec::with_capacity(comps.len()),
        alpha: Vec::with_capacity(comps.len()),
    };
    for c in comps {
        let ok = c.intensity.is_finite() && c.alpha.is_finite() && c.median_depth.is_finite();
        view.intensity.push(if ok { c.intensity } else { 0.0 });
        view.alpha.push(if ok { c.alpha } else { 0.0 });
        view.depth.push(if ok && c.alpha > 1e-4 { c.median_depth } else { 0.0 });
    }
    view
}

/// Frame `frame_idx` as the model sees it: its learned camera and appearance applied.
pub fn render_frame(model: &Model, frame_idx: usize, width: usize, height: usize) -> RenderedView {
    let cam = model.cameras.camera_at_width(frame_idx, width);
    let mut v = render_view(model, &cam, width, height);
    let a = model.appearance[frame_idx];
    let g = a.log_gain.exp() as f32;
    for p in &mut v.intensity {
        *p = g * *p + a.offset as f32;
    }
    v
}

/// `n_views` cameras along a smooth path through the learned poses and `extend` (fraction of the
/// pass) beyond each end: every camera parameter of the training frames is fitted by a quadratic in
/// the frame time τ, which passes near the poses without their jitter and extrapolates smoothly.
pub fn novel_trajectory(model: &Model, n_views: usize, extend: f64) -> Vec<Camera> {
    let training: Vec<usize> = (0..model.cameras.n_frames()).filter(|i| !model.heldout.contains(i)).collect();
    let mut fitted = model.cameras.clone();
    // Fit the effective parameters (path folded in), then express each view with no shared path.
    let eff: Vec<[f64; 6]> = training.iter().map(|&i| model.cameras.effective_params(i)).collect();
    let taus: Vec<f64> = training.iter().map(|&i| model.cameras.tau[i]).collect();
    let coeffs: Vec<[f64; 3]> =
        (0..6).map(|c| quadratic_fit(&taus, &eff.iter().map(|p| p[c]).collect::<Vec<_>>())).collect();
    fitted.sweep = [0.0; 3];
    fitted.flyby = false;
    let n = n_views.max(1);
    (0..n)
        .map(|k| {
            let t = trajectory_tau(n, k, extend);
            let mut p = [0.0; 6];
            for c in 0..6 {
                p[c] = coeffs[c][0] + coeffs[c][1] * t + coeffs[c][2] * t * t;
            }
            fitted.per_frame[0] = p;
            fitted.tau[0] = t;
            fitted.camera(0)
        })
        .collect()
}

/// The normalised pass time τ of view `k` of the `n_views` of `novel_trajectory(…, extend)`:
/// evenly from −0.5 − extend to 0.5 + extend (the pass itself spans −0.5 … 0.5).
pub fn trajectory_tau(n_views: usize, k: usize, extend: f64) -> f64 {
    if n_views <= 1 {
        0.0
    } else {
        -0.5 - extend + (1.0 + 2.0 * extend) * k as f64 / (n_views - 1) as f64
    }
}

/// Least-squares y ≈ c0 + c1 t + c2 t² (lower degree when there are too few points).
fn quadratic_fit(t: &[f64], y: &[f64]) -> [f64; 3] {
    let n = t.len();
    if n == 0 {
        return [0.0; 3];
    }
    let mean = y.iter().sum::<f64>() / n as f64;
    if n < 3 {
        return [mean, 0.0, 0.0];
    }
    let mut a = [[0.0f64; 3]; 3];
    let mut b = [0.0f64; 3];
    for (&ti, &yi) in t.iter().zip(y) {
        let basis = [1.0, ti, ti * ti];
        for r in 0..3 {
            for c in 0..3 {
                a[r][c] += basis[r] * basis[c];
            }
            b[r] += basis[r] * yi;
        }
    }
    match super::camera::inverse(&a) {
        Some(inv) => super::camera::mat_vec(&inv, b),
        None => [mean, 0.0, 0.0],
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::train::camera::CameraKind;
    use crate::train::field::mlp::{Mlp, MlpSpec};
    use crate::train::model::CameraSet;
    use crate::train::TrainConfig;

    #[test]
    fn an_mlp_renders_through_the_encoding_window_it_was_trained_with() {
        let spec = MlpSpec { width: 8, depth: 2, skip: 1, pos_freqs: 4, dir_freqs: 1, head_width: 4 };
        let cfg = TrainConfig { max_steps: 1000, c2f_start: 0.1, c2f_end: 0.5, ..TrainConfig::default() };
        let cams = CameraSet::identity(CameraKind::Orthographic, 1, vec![0.0], 8);
        let mut model = Model::with_field(Field::Mlp(Mlp::new(spec, 1)), cams, 8, 8, cfg);
        // Stopped at step 100 (progress 0.1): only the identity term of the encoding was trained.
        model.optim.step = 100;
        assert_eq!(render_params(&model, 8, 8).c2f, vec![0.0; 4]);
        // Progress 0.3: α = 2, frequencies 0 and 1 open.
        model.optim.step = 300;
        assert_eq!(render_params(&model, 8, 8).c2f, vec![1.0, 1.0, 0.0, 0.0]);
        // Past c2f_end (or a resumed run beyond max_steps): everything open.
        model.optim.step = 1200;
        assert_eq!(render_params(&model, 8, 8).c2f, vec![1.0; 4]);
    }
}
