//! Evaluation as the pose-free literature does it: freeze the field, fit each held-out frame's
//! camera and gain/offset photometrically, then score the render. Also the image metrics (PSNR and
//! SSIM after Wang et al. 2004, 11×11 Gaussian window, σ = 1.5, K1 = 0.01, K2 = 0.03, each with the
//! data range of the reference frame, scikit-image's convention: `METRIC_CONVENTION`),
//! rotation error after aligning the learned rotations to the truth, and depth error against truth
//! depth. Pure functions on buffers; the simulator's truth is passed in as plain arrays.

use serde::{Deserialize, Serialize};

use super::adam::{AdamParams, AdamState};
use super::camera::{mat_mul, project_to_so3, rotation_angle_deg, transpose, Camera, Mat3};
use super::cpu::RayTask;
use super::frames::resample_frame;
use super::model::{Appearance, Model};
use super::render::{render_params, render_view};
use super::rng::Rng;
use crate::frame::Frame;
use crate::metrics;

/// Settings of the held-out pose fit.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct EvalConfig {
    /// Adam steps of the pose + appearance fit.
    pub steps: u64,
    /// Pixels per step.
    pub rays_per_step: usize,
    /// Learning rates (rotation in rad, offsets in half-widths, log-scale, appearance).
    pub lr_camera: f64,
    pub lr_appearance: f64,
    pub seed: u64,
}

impl Default for EvalConfig {
    fn default() -> Self {
        EvalConfig { steps: 200, rays_per_step: 2048, lr_camera: 3e-3, lr_appearance: 3e-3, seed: 7 }
    }
}

/// Image metrics of a render against a reference.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct ImageMetrics {
    pub psnr: f64,
    pub ssim: f64,
    /// PSNR and SSIM restricted to the object mask (None without a mask).
    pub psnr_mask: Option<f64>,
    pub ssim_mask: Option<f64>,
}

/// The result of fitting one held-out frame.
#[derive(Clone, Debug, PartialEq)]
pub struct HeldoutFit {
    pub camera: Camera,
    pub appearance: Appearance,
    /// Metrics against the (noisy) target frame, at the model's resolution.
    pub metrics: ImageMetrics,
    /// The render with the fitted camera and appearance (normalised intensities).
    pub render: Vec<f32>,
    /// The target, resampled to the model's resolution and normalised like the training frames.
    pub target: Vec<f32>,
}

/// A starting camera for a held-out frame: per-frame parameters interpolated linearly in time
/// between its nearest training neighbours (the sweep is shared already).
pub fn init_heldout_camera(model: &Model, frame_idx: usize) -> Camera {
    let cams = &model.cameras;
    let t = cams.tau[frame_idx];
    let training: Vec<usize> = (0..cams.n_frames()).filter(|i| !model.heldout.contains(i)).collect();
    let before =
        training.iter().copied().filter(|&i| cams.tau[i] <= t).max_by(|&a, &b| cams.tau[a].total_cmp(&cams.tau[b]));
    let after =
        training.iter().copied().filter(|&i| cams.tau[i] >= t).min_by(|&a, &b| cams.tau[a].total_cmp(&cams.tau[b]));
    let mut set = cams.clone();
    let p = match (before, after) {
        (Some(a), Some(b)) if cams.tau[b] > cams.tau[a] => {
            let w = (t - cams.tau[a]) / (cams.tau[b] - cams.tau[a]);
            let mut p = [0.0; 6];
            for c in 0..6 {
                p[c] = (1.0 - w) * cams.per_frame[a][c] + w * cams.per_frame[b][c];
            }
            p
        }
        (Some(a), _) => cams.per_frame[a],
        (_, Some(b)) => cams.per_frame[b],
        _ => [0.0; 6],
    };
    set.per_frame[frame_idx] = p;
    set.camera(frame_idx)
}

/// Fit a held-out frame's camera and appearance with the field frozen, then score it.
/// `target` is the preprocessed frame (any size; resampled to the model's resolution).
pub fn fit_heldout(model: &Model, target: &Frame, init: Camera, cfg: &EvalConfig) -> HeldoutFit {
    let (w, h) = (model.width, model.height);
    let (pixels, valid) = resample_frame(target, w, h);
    let inv = 1.0 / model.intensity_scale;
    let target_px: Vec<f32> = pixels.iter().map(|&p| ((p as f64 * inv) as f32).clamp(-1.0, 2.0)).collect();
    let px: Vec<u32> = (0..(w * h) as u32).filter(|&i| valid[i as usize]).collect();
    // Start where the render already lines up: the image shift and the gain and offset that fit
    // the target best from the initial pose. A held-out frame of a glinting pass can be 100×
    // brighter or dimmer than its neighbours, farther than Adam's steps on ln gain carry in a
    // few hundred steps, and a frame from outside the pass may sit anywhere in its crop.
    let (mut cam, mut app) = aligned_start(model, init, &target_px, &valid, w, h);
    let mut mp = render_params(model, w, h);
    mp.camera_grads = true;
    let hp = AdamParams::default();
    let mut state = AdamState::<f64>::new(8);
    let occ = model.config.occupancy.then_some(&model.occupancy);
    let lrs = [
        cfg.lr_camera,
        cfg.lr_camera,
        cfg.lr_camera,
        cfg.lr_camera,
        cfg.lr_camera,
        cfg.lr_camera,
        cfg.lr_appearance,
        cfg.lr_appearance,
    ];
    if !px.is_empty() {
        for step in 0..cfg.steps {
            let mut rng = Rng::for_step(cfg.seed, step, 3);
            let n = cfg.rays_per_step.min(px.len()).max(1);
            let tasks: Vec<RayTask> = (0..n)
                .map(|_| {
                    let p = px[rng.below(px.len())];
                    RayTask {
                        frame: 0,
                        u: p % w as u32,
                        v: p / w as u32,
                        target: target_px[p as usize],
                        jitter: rng.next_f32(),
                    }
                })
                .collect();
            let chunks = super::cpu::train_rays(&model.field, occ, std::slice::from_ref(&cam), &[app], &tasks, &mp);
            let mut g = [0.0f64; 8];
            for c in &chunks {
                for r in &c.cam {
                    for a in 0..3 {
                        g[a] += r.grad.rot[a];
                    }
                    match cam {
                        Camera::Orthographic(_) => {
                            g[3] += r.grad.trans[0];
                            g[4] += r.grad.trans[1];
                            g[5] += r.grad.scale;
                        }
                        Camera::Pinhole(_) => {
                            for a in 0..3 {
                                g[3 + a] += r.grad.trans[a];
                            }
                        }
                    }
                    g[6] += r.d_log_gain;
                    g[7] += r.d_offset;
                }
            }
            if g.iter().any(|v| !v.is_finite()) {
                break;
            }
            let mut flat = camera_to_flat(&cam);
            flat.push(app.log_gain);
            flat.push(app.offset);
            // Later steps refine: a cosine decay to 10% keeps the fit from rattling at the end.
            let k = 0.1 + 0.9 * 0.5 * (1.0 + (std::f64::consts::PI * step as f64 / cfg.steps as f64).cos());
            let lr: Vec<f64> = lrs.iter().map(|l| l * k).collect();
            state.step(&hp, &lr, &mut flat, &g);
            cam = camera_from_flat(&cam, &flat);
            app = Appearance { log_gain: flat[6].clamp(-5.0, 5.0), offset: flat[7] };
        }
    }
    let view = render_view(model, &cam, w, h);
    let g = app.log_gain.exp() as f32;
    let render: Vec<f32> = view.intensity.iter().map(|&c| g * c + app.offset as f32).collect();
    let metrics = image_metrics(&render, &target_px, None, w, h);
    HeldoutFit { camera: cam, appearance: app, metrics, render, target: target_px }
}

/// Least-squares gain and offset of `target ≈ g · render + c` over the valid pixels, with the gain
/// kept positive (a render with no signal gets the identity).
pub fn affine_appearance(render: &[f32], target: &[f32], valid: &[bool]) -> Appearance {
    let (mut n, mut sr, mut st, mut srr, mut srt) = (0.0f64, 0.0f64, 0.0f64, 0.0f64, 0.0f64);
    for ((&r, &t), &ok) in render.iter().zip(target).zip(valid) {
        if ok {
            let (r, t) = (r as f64, t as f64);
            n += 1.0;
            sr += r;
            st += t;
            srr += r * r;
            srt += r * t;
        }
    }
    if n < 2.0 {
        return Appearance::default();
    }
    let var = srr - sr * sr / n;
    let cov = srt - sr * st / n;
    if !(var > 1e-12 * n) || !(cov > 0.0) {
        return Appearance::default();
    }
    let g = cov / var;
    let c = (st - g * sr) / n;
    Appearance { log_gain: g.ln().clamp(-5.0, 5.0), offset: c }
}

/// The integer image shift (pixels, within ±`max_shift`) that best lays `render` onto `target`
/// after each shift's own least-squares gain and offset: (du, dv) means target(u, v) ≈ render(u − du, v − dv).
fn best_shift(render: &[f32], target: &[f32], valid: &[bool], w: usize, h: usize, max_shift: i64) -> (i64, i64) {
    let mut best = (f64::INFINITY, 0i64, 0i64);
    for dv in -max_shift..=max_shift {
        for du in -max_shift..=max_shift {
            let (mut n, mut sr, mut st, mut srr, mut srt, mut stt) = (0.0f64, 0.0, 0.0, 0.0, 0.0, 0.0);
            for v in 0..h as i64 {
                let sv = v - dv;
                for u in 0..w as i64 {
                    let i = (v * w as i64 + u) as usize;
                    if !valid[i] {
                        continue;
                    }
                    let su = u - du;
                    let r = if su >= 0 && sv >= 0 && su < w as i64 && sv < h as i64 {
                        render[(sv * w as i64 + su) as usize] as f64
                    } else {
                        0.0
                    };
                    let t = target[i] as f64;
                    n += 1.0;
                    sr += r;
                    st += t;
                    srr += r * r;
                    srt += r * t;
                    stt += t * t;
                }
            }
            if n < 2.0 {
                continue;
            }
            let var_r = srr - sr * sr / n;
            let cov = srt - sr * st / n;
            let var_t = stt - st * st / n;
            // Residual of the affine fit; a shift that anti-correlates fits no better than a constant.
            let sse = if var_r > 1e-12 && cov > 0.0 { var_t - cov * cov / var_r } else { var_t };
            let closer = du * du + dv * dv < best.1 * best.1 + best.2 * best.2;
            if sse < best.0 - 1e-12 * best.0.abs() || (sse <= best.0 && closer) {
                best = (sse, du, dv);
            }
        }
    }
    (best.1, best.2)
}

/// The starting camera and appearance of a held-out fit: `init` shifted in the image plane by the
/// best whole-pixel shift of its render onto the target (orthographic cameras; a pinhole camera's
/// shift would need its depth), and the least-squares gain and offset of that render.
fn aligned_start(
    model: &Model,
    init: Camera,
    target: &[f32],
    valid: &[bool],
    w: usize,
    h: usize,
) -> (Camera, Appearance) {
    let view = render_view(model, &init, w, h);
    let mut cam = init;
    let mut render = view.intensity;
    if let Camera::Orthographic(c) = &mut cam {
        let max_shift = (w.max(h) / 8).max(1) as i64;
        let (du, dv) = best_shift(&render, target, valid, w, h, max_shift);
        if (du, dv) != (0, 0) {
            // Offsets are in half-widths of the frame on both axes (`camera` module).
            c.offset[0] += 2.0 * du as f64 / w as f64;
            c.offset[1] += 2.0 * dv as f64 / w as f64;
            render = render_view(model, &cam, w, h).intensity;
        }
    }
    (cam, affine_appearance(&render, target, valid))
}

fn camera_to_flat(cam: &Camera) -> Vec<f64> {
    match cam {
        Camera::Orthographic(c) => vec![c.rot[0], c.rot[1], c.rot[2], c.offset[0], c.offset[1], c.log_scale],
        Camera::Pinhole(c) => vec![c.rot[0], c.rot[1], c.rot[2], c.trans[0], c.trans[1], c.trans[2]],
    }
}

fn camera_from_flat(like: &Camera, f: &[f64]) -> Camera {
    match like {
        Camera::Orthographic(c) => {
            let mut c = *c;
            c.rot = [f[0], f[1], f[2]];
            c.offset = [f[3], f[4]];
            c.log_scale = f[5];
            Camera::Orthographic(c)
        }
        Camera::Pinhole(c) => {
            let mut c = *c;
            c.rot = [f[0], f[1], f[2]];
            c.trans = [f[3], f[4], f[5]];
            Camera::Pinhole(c)
        }
    }
}

/// The data range of a reference frame, scikit-image's convention for PSNR and SSIM:
/// `max − min` over the frame (finite values only); 1 for an empty or flat frame, so a metric of
/// a blank target stays defined.
pub fn data_range(reference: &[f32]) -> f64 {
    let (lo, hi) = reference
        .iter()
        .filter(|v| v.is_finite())
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &v| (a.min(v as f64), b.max(v as f64)));
    if hi > lo {
        hi - lo
    } else {
        1.0
    }
}

/// PSNR of `render` against `reference` with the reference's own data range as the peak, over the
/// pixels where `mask` is true (all when None); NaN when none is selected. A thin view of
/// `crate::metrics`, the implementation checked against scikit-image.
pub fn psnr(render: &[f32], reference: &[f32], mask: Option<&[bool]>) -> f64 {
    let range = data_range(reference);
    match mask {
        None => metrics::psnr(render, reference, range),
        Some(m) => metrics::psnr_masked(render, reference, m, range).unwrap_or(f64::NAN),
    }
}

/// SSIM (Wang 2004, 11×11 Gaussian σ = 1.5) with the reference's data range, averaged over the
/// frame or over the pixels in `mask`; see `crate::metrics`.
pub fn ssim(render: &[f32], reference: &[f32], w: usize, h: usize, mask: Option<&[bool]>) -> f64 {
    let range = data_range(reference);
    match mask {
        None => metrics::ssim(render, reference, w, h, range),
        Some(m) => metrics::ssim_masked(render, reference, m, w, h, range).unwrap_or(f64::NAN),
    }
}

/// The metric convention every figure satd reports follows, written into manifests and reports.
pub const METRIC_CONVENTION: &str = "per frame against that frame's reference, scikit-image's \
convention: PSNR = 10 log10(R^2 / MSE) and SSIM (Gaussian 11x11, sigma 1.5, K1 0.01, K2 0.03, \
population covariances) with R = max - min of the reference frame; in-mask figures use the same R \
over the mask's pixels; means are over frames";

/// PSNR and SSIM on the whole frame and (with a mask) inside it, each with the reference frame's
/// data range (`METRIC_CONVENTION`): a pass whose frames differ 100× in brightness is scored on
/// each frame's own scale, not on the pass's brightest.
pub fn image_metrics(render: &[f32], reference: &[f32], mask: Option<&[bool]>, w: usize, h: usize) -> ImageMetrics {
    ImageMetrics {
        psnr: psnr(render, reference, None),
        ssim: ssim(render, reference, w, h, None),
        psnr_mask: mask.map(|m| psnr(render, reference, Some(m))),
        ssim_mask: mask.map(|m| ssim(render, reference, w, h, Some(m))),
    }
}

/// Rotation error after aligning learned body-to-camera rotations to the truth.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RotationAlignment {
    /// The body-frame rotation G with learned_i ≈ truth_i · G.
    pub body_rotation: Mat3,
    /// Whether the learned set matched the depth-reversed truth better (the orthographic Necker
    /// ambiguity: R and F R F, F = diag(1, 1, −1), give the same silhouettes).
    pub depth_reversed: bool,
    pub errors_deg: Vec<f64>,
    pub mean_deg: f64,
    pub max_deg: f64,
}

/// Align learned rotations to truth by the one body-frame rotation the reconstruction cannot fix
/// (Horn/Umeyama restricted to rotations: G = proj_SO3(Σ T_iᵀ L_i)), and report the residual angles.
pub fn align_rotations(learned: &[Mat3], truth: &[Mat3]) -> RotationAlignment {
    let flip = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, -1.0]];
    let solve = |truth: &[Mat3]| {
        let mut m = [[0.0; 3]; 3];
        for (l, t) in learned.iter().zip(truth) {
            let p = mat_mul(&transpose(t), l);
            for i in 0..3 {
                for j in 0..3 {
                    m[i][j] += p[i][j];
                }
            }
        }
        let g = project_to_so3(&m);
        let errs: Vec<f64> = learned
            .iter()
            .zip(truth)
            .map(|(l, t)| rotation_angle_deg(&mat_mul(&transpose(l), &mat_mul(t, &g))))
            .collect();
        (g, errs)
    };
    let (g0, e0) = solve(truth);
    let reversed: Vec<Mat3> = truth.iter().map(|t| mat_mul(&flip, &mat_mul(t, &flip))).collect();
    let (g1, e1) = solve(&reversed);
    let mean = |e: &[f64]| e.iter().sum::<f64>() / e.len().max(1) as f64;
    let (g, errs, depth_reversed) = if mean(&e1) < mean(&e0) { (g1, e1, true) } else { (g0, e0, false) };
    RotationAlignment {
        body_rotation: g,
        depth_reversed,
        mean_deg: mean(&errs),
        max_deg: errs.iter().cloned().fold(0.0, f64::max),
        errors_deg: errs,
    }
}

/// Accumulated opacity below which a ray holds no surface: its median depth means nothing.
pub const MIN_SURFACE_ALPHA: f32 = 0.05;

/// Median depth error over the object's pixels (`mask`, from the truth), relative to the object's
/// size. Both depths are in the same length unit (the caller converts: box units × scale, metres ×
/// pixels per metre); the unknown depth origin is removed by the median difference over the pixels
/// where the model has a surface (α ≥ `MIN_SURFACE_ALPHA`). An object pixel without one counts as
/// a whole object size wrong, so a model cannot pass by leaving the hard parts empty.
///
/// Every object pixel counts, not only the opaque ones: the reference pass's dark solar wings come
/// out semi-transparent (α 0.1–0.2 over about 80 % of the object), and an α > 0.5 filter scored the
/// bright bus alone (measured on the reference pass: known poses 2.16 % either way; a searched
/// flyby start 5.07 % on the bus, 1.99 % over the object, whose wings carry most of its depth
/// range).
/// Returns None without object pixels or without any surface on them.
pub fn depth_error(depth: &[f32], alpha: &[f32], truth: &[f32], mask: &[bool], object_size: f64) -> Option<f64> {
    let object: Vec<usize> = (0..depth.len()).filter(|&i| mask[i] && truth[i].is_finite()).collect();
    let has_surface = |i: usize| alpha[i] >= MIN_SURFACE_ALPHA && depth[i].is_finite();
    let mut diff: Vec<f64> =
        object.iter().filter(|&&i| has_surface(i)).map(|&i| depth[i] as f64 - truth[i] as f64).collect();
    if diff.is_empty() || !(object_size > 0.0) {
        return None;
    }
    let offset = median(&mut diff);
    let mut err: Vec<f64> = object
        .iter()
        .map(|&i| if has_surface(i) { (depth[i] as f64 - truth[i] as f64 - offset).abs() } else { object_size })
        .collect();
    Some(median(&mut err) / object_size)
}

fn median(v: &mut [f64]) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    let n = v.len();
    if n % 2 == 1 {
        v[n / 2]
    } else {
        0.5 * (v[n / 2 - 1] + v[n / 2])
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn depth_error_ignores_the_depth_origin_and_counts_empty_object_pixels_as_wrong() {
        // Five object pixels and one sky pixel; the model's depths are the truth + 7 (the unknown
        // origin) except one pixel 2 units off. Object size 10.
        let truth = [1.0, 2.0, 3.0, 4.0, 5.0, 0.0];
        let depth = [8.0, 9.0, 10.0, 11.0, 14.0, 0.0];
        let mask = [true, true, true, true, true, false];
        let opaque = [1.0; 6];
        // Errors 0, 0, 0, 0, 2 → median 0.
        assert_eq!(depth_error(&depth, &opaque, &truth, &mask, 10.0), Some(0.0));
        // Faint matter still has a surface: α 0.1 counts like α 1.
        let faint = [0.1; 6];
        assert_eq!(depth_error(&depth, &faint, &truth, &mask, 10.0), Some(0.0));
        // Three of five object pixels empty: each counts as one object size, so the median is 1.
        let holes = [1.0, 0.0, 0.0, 0.0, 1.0, 1.0];
        let e = depth_error(&depth, &holes, &truth, &mask, 10.0).unwrap();
        assert!((e - 1.0).abs() < 1e-12, "{e}");
        // Pixels 1 and 2 empty: the offset comes from pixels 0, 3, 4 (differences 7, 7, 9 → 7), and
        // the errors are 0, 10, 10, 0, 2 → median 2, a fifth of the object size.
        let two = [1.0, 0.0, 0.0, 1.0, 1.0, 1.0];
        let e = depth_error(&depth, &two, &truth, &mask, 10.0).unwrap();
        assert!((e - 0.2).abs() < 1e-12, "{e}");
        // No surface anywhere on the object, or no object: no figure.
        assert_eq!(depth_error(&depth, &[0.0; 6], &truth, &mask, 10.0), None);
        assert_eq!(depth_error(&depth, &opaque, &truth, &[false; 6], 10.0), None);
    }
}
