//! The camera priors of a run: where a pose prior (ephemeris, cameras file) or a range prior puts
//! each camera at the start, and the penalties that hold the cameras while they learn (pose
//! smoothness in time, the anchor to a pose prior, the flyby's shared scale, appearance near
//! identity). Each penalty adds its gradient into the flat camera gradient and returns its value;
//! none of them reads the frames.

use super::camera::{mat_mul, transpose, Camera, CameraKind, Mat3};
use super::model::{Appearance, CameraSet, CAMERA_PARAMS_PER_FRAME};
use super::TrainInput;

/// Weight of the prior that keeps per-frame gain and offset near identity (fixes the gauge between
/// field brightness and gains without fighting real exposure changes).
const APPEARANCE_PRIOR: f64 = 1e-4;

/// Start every camera at its prior rotation, expressed in the camera frame of `reference_frame`
/// (which thus sits at identity): the box axes then line up with that frame's view, as they do
/// for the identity start, so the box's extent and the grid's resolution are used the same way.
pub(super) fn apply_pose_prior(cameras: &mut CameraSet, prior: &[Mat3], reference_frame: usize) {
    let reference_t = transpose(&prior[reference_frame]);
    for (i, r) in prior.iter().enumerate() {
        let cam = Camera::from_rotation(cameras.kind, &mat_mul(r, &reference_t), cameras.width);
        cameras.set_camera(i, &cam);
    }
}

/// Start each orthographic camera's magnification at range[reference] / range[i] (ln s), so a
/// pass whose range halves does not have to learn a 2× scale change. Pinhole cameras carry range in
/// their translation instead and are left alone, as are non-finite or non-positive ranges.
pub(super) fn apply_range_prior(cameras: &mut CameraSet, ranges: &[f64], reference_frame: usize) {
    let Some(&reference) = ranges.get(reference_frame) else { return };
    if cameras.kind != CameraKind::Orthographic || !(reference > 0.0 && reference.is_finite()) {
        return;
    }
    for (p, &r) in cameras.per_frame.iter_mut().zip(ranges) {
        if r > 0.0 && r.is_finite() {
            p[5] += (reference / r).ln();
        }
    }
}

/// Gradient of the pose smoothness prior λ Σ |a_i|² (a_i the time-aware second difference of each
/// training frame's effective rotation and offset, made dimensionless by the mean frame spacing)
/// added into the flat camera gradient; returns the prior's value.
pub(super) fn smoothness_prior(cams: &CameraSet, order: &[usize], times: &[f64], weight: f64, grad: &mut [f64]) -> f64 {
    if weight <= 0.0 || order.len() < 3 {
        return 0.0;
    }
    let span = times[order[order.len() - 1]] - times[order[0]];
    let mean_dt = if span > 0.0 { span / (order.len() - 1) as f64 } else { 1.0 };
    let mut value = 0.0;
    // Effective rotation ω_i = δ_i + a τ_i: the sweep is linear in time and has no second
    // difference, so only the per-frame parameters δ and the offsets feel the prior.
    let param = |i: usize, c: usize| cams.per_frame[i][c];
    for w in order.windows(3) {
        let (a, b, c) = (w[0], w[1], w[2]);
        let (mut h1, mut h2) = (times[b] - times[a], times[c] - times[b]);
        if !(h1 > 0.0 && h2 > 0.0) {
            h1 = mean_dt;
            h2 = mean_dt;
        }
        // Second derivative on a non-uniform grid, scaled by mean_dt² to stay dimensionless.
        let k = 2.0 * mean_dt * mean_dt / (h1 + h2);
        let (ka, kb, kc) = (k / h1, -k * (1.0 / h1 + 1.0 / h2), k / h2);
        for comp in 0..CAMERA_PARAMS_PER_FRAME {
            let acc = ka * param(a, comp) + kb * param(b, comp) + kc * param(c, comp);
            value += weight * acc * acc;
            let g = 2.0 * weight * acc;
            grad[a * 6 + comp] += g * ka;
            grad[b * 6 + comp] += g * kb;
            grad[c * 6 + comp] += g * kc;
        }
    }
    value
}

/// The per-frame rotation residuals δ⁰ a pose prior starts from (what `apply_pose_prior` sets),
/// recomputed from the input so a resumed run anchors to the same values.
pub(super) fn prior_anchor(input: &TrainInput, cams: &CameraSet, reference_frame: usize) -> Option<Vec<[f64; 3]>> {
    let prior = input.pose_prior.as_deref()?;
    let mut start = CameraSet::identity(cams.kind, cams.n_frames(), cams.tau.clone(), cams.width);
    start.flyby = cams.flyby;
    apply_pose_prior(&mut start, prior, reference_frame);
    Some(start.per_frame.iter().map(|p| [p[0], p[1], p[2]]).collect())
}

/// Gradient of the pose-prior anchor λ Σ |δ_i − δ_i⁰|² over training frames; returns its value.
pub(super) fn pose_anchor_prior(
    cams: &CameraSet,
    anchor: &[[f64; 3]],
    training: &[usize],
    weight: f64,
    grad: &mut [f64],
) -> f64 {
    if weight <= 0.0 {
        return 0.0;
    }
    let mut value = 0.0;
    for &i in training {
        for a in 0..3 {
            let r = cams.per_frame[i][a] - anchor[i][a];
            value += weight * r * r;
            grad[i * 6 + a] += 2.0 * weight * r;
        }
    }
    value
}

/// Gradient of the flyby scale prior λ Σ (σ_i − σ̄)² over training frames (σ_i the residual ln-scale
/// of frame i, σ̄ their mean) added into the flat camera gradient; returns the prior's value.
pub(super) fn flyby_scale_prior(cams: &CameraSet, training: &[usize], weight: f64, grad: &mut [f64]) -> f64 {
    if !cams.flyby || weight <= 0.0 || training.is_empty() {
        return 0.0;
    }
    let mean = training.iter().map(|&i| cams.per_frame[i][5]).sum::<f64>() / training.len() as f64;
    let mut value = 0.0;
    // Σ (σ_i − σ̄) = 0, so the mean's own derivative drops out of the gradient.
    for &i in training {
        let r = cams.per_frame[i][5] - mean;
        value += weight * r * r;
        grad[i * 6 + 5] += 2.0 * weight * r;
    }
    value
}

/// Gradient of the appearance prior λ Σ (log_gain² + offset²), added at `offset` of the flat
/// camera gradient (each frame's gain, then its offset).
pub(super) fn appearance_prior(appearance: &[Appearance], offset: usize, grad: &mut [f64]) {
    for (f, a) in appearance.iter().enumerate() {
        grad[offset + 2 * f] += 2.0 * APPEARANCE_PRIOR * a.log_gain;
        grad[offset + 2 * f + 1] += 2.0 * APPEARANCE_PRIOR * a.offset;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn range_prior_sets_orthographic_magnification_relative_to_the_reference() {
        let mut cams = CameraSet::identity(CameraKind::Orthographic, 4, vec![0.0, 0.3, 0.6, 1.0], 64);
        cams.per_frame[3][5] = 0.25;
        // Frame 1 is the reference; a bad range leaves its frame alone.
        apply_range_prior(&mut cams, &[1000.0, 500.0, 2000.0, f64::NAN], 1);
        let ln_s: Vec<f64> = cams.per_frame.iter().map(|p| p[5]).collect();
        let want = [-std::f64::consts::LN_2, 0.0, -2.0 * std::f64::consts::LN_2, 0.25];
        assert!(ln_s.iter().zip(&want).all(|(a, b)| (a - b).abs() < 1e-12), "{ln_s:?}");
        // Pinhole cameras keep range in their translation: untouched.
        let mut pinhole = CameraSet::identity(CameraKind::Pinhole, 2, vec![0.0, 1.0], 64);
        apply_range_prior(&mut pinhole, &[1000.0, 500.0], 0);
        assert!(pinhole.per_frame.iter().all(|p| p[5] == 0.0));
    }
}
