//! The training loop: input checks and normalisation, the coarse-to-fine schedule, the sweep start
//! search and the sequential registration schedule (which frames train yet), ray sampling,
//! gradient merging, regularisers, clipping, NaN rollback, occupancy refresh, validation, early
//! stopping and the caller's progress/checkpoint hook. The per-ray math is in `cpu` behind
//! `Backend`; this module only orchestrates it and owns no numerics beyond sums of gradients.

use std::time::{Duration, Instant};

use super::adam::{clip_norm_f32, clip_norm_f64, AdamParams, AdamState};
use super::backend::{flush_denormals, Backend, DenormalGuard};
use super::camera::{
    det, extrapolate_rotation, mat_mul, so3_exp, so3_log, transpose, Camera, CameraKind, Mat3, BOX_HALF_DIAGONAL,
};
use super::cpu::{MarchParams, RayTask};
use super::encoding::c2f_weights;
use super::field::grid::DenseGrid;
use super::field::mlp::{Mlp, MlpSpec};
use super::field::{Field, FieldKind};
use super::gpu::{FieldStep, GpuSession};
use super::model::{Appearance, CameraSet, Model, OptimState, CAMERA_PARAMS_PER_FRAME};
use super::occupancy::Occupancy;
use super::rng::{mix, Rng};
use super::{
    Control, CurvePoint, PhotometricLoss, PoseInit, PoseMode, Progress, Registration, SearchProbes, SearchScore,
    StopReason, TrainConfig, TrainError, TrainInput, TrainOutcome,
};
use crate::frame::Frame;

/// Occupancy resolution (cells per axis) for the MLP field, whose refresh costs one network
/// evaluation per cell: 16³ keeps a refresh near half a second on 2 cores.
const MLP_OCCUPANCY_RES: usize = 16;

/// Jittered probes per MLP occupancy cell: a thin panel between cell centres is found by some.
const MLP_OCCUPANCY_PROBES: usize = 4;
/// Steps between in-memory snapshots that a NaN rolls back to.
const SNAPSHOT_EVERY: u64 = 50;
/// Weight of the prior that keeps per-frame gain and offset near identity (fixes the gauge between
/// field brightness and gains without fighting real exposure changes).
const APPEARANCE_PRIOR: f64 = 1e-4;

/// Training frames after downsampling and normalisation.
#[derive(Clone, Debug)]
pub struct PreparedFrames {
    pub width: usize,
    pub height: usize,
    /// Normalised intensities per frame (raw / scale), row-major.
    pub pixels: Vec<Vec<f32>>,
    pub valid: Vec<Vec<bool>>,
    /// Raw intensity mapped to 1.0.
    pub scale: f64,
    /// Per frame, its own robust peak (99.9th percentile of its valid pixels, at least 1e-3) in
    /// normalised units: on a pass whose wing glints, 0.01 in the dim frames and ~1 at the glint.
    pub frame_peak: Vec<f64>,
    /// Per frame, the robust σ of its pixels (1.4826 × the median absolute deviation; the sky
    /// dominates a centred crop) in normalised units.
    pub frame_noise: Vec<f64>,
}

/// The 99.9th percentile and the MAD-based σ of a frame's valid pixels (0, 0 without any).
fn frame_peak_and_noise(pixels: &[f32], valid: &[bool]) -> (f64, f64) {
    let mut v: Vec<f32> = pixels.iter().zip(valid).filter(|(_, &ok)| ok).map(|(&p, _)| p).collect();
    if v.is_empty() {
        return (0.0, 0.0);
    }
    let k = ((v.len() - 1) as f64 * 0.999).round() as usize;
    let peak = *v.select_nth_unstable_by(k, |a, b| a.total_cmp(b)).1 as f64;
    let mid = v.len() / 2;
    let median = *v.select_nth_unstable_by(mid, |a, b| a.total_cmp(b)).1;
    let mut dev: Vec<f32> = v.iter().map(|&p| (p - median).abs()).collect();
    let mad = *dev.select_nth_unstable_by(mid, |a, b| a.total_cmp(b)).1 as f64;
    (peak, 1.4826 * mad)
}

/// Area-average resample of one frame to `w` × `h`, counting only valid, finite pixels. An output
/// pixel is valid when at least half of its footprint was.
pub fn resample_frame(frame: &Frame, w: usize, h: usize) -> (Vec<f32>, Vec<bool>) {
    let (sw, sh) = (frame.width, frame.height);
    if sw == w && sh == h {
        let valid: Vec<bool> = frame.pixels.iter().zip(&frame.valid).map(|(p, &ok)| ok && p.is_finite()).collect();
        let pixels = frame.pixels.iter().zip(&valid).map(|(&p, &ok)| if ok { p } else { 0.0 }).collect();
        return (pixels, valid);
    }
    let weights = |n_src: usize, n_dst: usize| -> Vec<Vec<(usize, f64)>> {
        let s = n_src as f64 / n_dst as f64;
        (0..n_dst)
            .map(|i| {
                let (a, b) = (i as f64 * s, (i + 1) as f64 * s);
                let mut out = Vec::new();
                let mut j = a.floor() as usize;
                while (j as f64) < b && j < n_src {
                    let ov = (b.min(j as f64 + 1.0) - a.max(j as f64)).max(0.0);
                    if ov > 0.0 {
                        out.push((j, ov));
                    }
                    j += 1;
                }
                out
            })
            .collect()
    };
    let (wx, wy) = (weights(sw, w), weights(sh, h));
    let mut pixels = vec![0.0f32; w * h];
    let mut valid = vec![false; w * h];
    for y in 0..h {
        for x in 0..w {
            let (mut sum, mut wsum, mut total) = (0.0f64, 0.0f64, 0.0f64);
            for &(sy, ky) in &wy[y] {
                for &(sx, kx) in &wx[x] {
                    let i = sy * sw + sx;
                    let k = kx * ky;
                    total += k;
                    let p = frame.pixels[i];
                    if frame.valid[i] && p.is_finite() {
                        sum += k * p as f64;
                        wsum += k;
                    }
                }
            }
            if wsum >= 0.5 * total && wsum > 0.0 {
                pixels[y * w + x] = (sum / wsum) as f32;
                valid[y * w + x] = true;
            }
        }
    }
    (pixels, valid)
}

/// Downsample every frame to the training resolution and normalise intensities by the robust
/// pass-wide peak (99.9th percentile of valid pixels of the training frames).
pub fn prepare_frames(
    frames: &[Frame],
    train_resolution: usize,
    training: &[usize],
) -> Result<PreparedFrames, TrainError> {
    let first = frames.first().ok_or_else(|| TrainError::InsufficientData("no frames".into()))?;
    let (fw, fh) = (first.width, first.height);
    if fw == 0 || fh == 0 {
        return Err(TrainError::BadInput("frames have zero size".into()));
    }
    for (i, f) in frames.iter().enumerate() {
        if f.width != fw || f.height != fh || f.pixels.len() != fw * fh || f.valid.len() != fw * fh {
            return Err(TrainError::BadInput(format!(
                "frame {i} ({}) is {}×{} but frame 0 is {fw}×{fh}; preprocess frames to one size",
                f.meta.path.display(),
                f.width,
                f.height
            )));
        }
    }
    let w = fw.min(train_resolution);
    let h = ((fh as f64 * w as f64 / fw as f64).round() as usize).max(1);
    let mut pixels = Vec::with_capacity(frames.len());
    let mut valid = Vec::with_capacity(frames.len());
    for f in frames {
        let (p, v) = resample_frame(f, w, h);
        pixels.push(p);
        valid.push(v);
    }
    let mut sample: Vec<f32> =
        training.iter().flat_map(|&i| pixels[i].iter().zip(&valid[i]).filter(|(_, &ok)| ok).map(|(&p, _)| p)).collect();
    let n_total = training.len() * w * h;
    if sample.len() < (n_total / 100).max(16) {
        return Err(TrainError::InsufficientData(format!(
            "only {} of {} training pixels are valid (NaN, masked or saturated)",
            sample.len(),
            n_total
        )));
    }
    let k = ((sample.len() - 1) as f64 * 0.999).round() as usize;
    let (_, peak, _) = sample.select_nth_unstable_by(k, |a, b| a.total_cmp(b));
    let peak = *peak as f64;
    let max_abs = sample.iter().fold(0.0f64, |m, &p| m.max((p as f64).abs()));
    if !(peak > 0.0) || !peak.is_finite() || peak <= 1e-9 * max_abs.max(f64::MIN_POSITIVE) {
        return Err(TrainError::InsufficientData(
            "no signal above the background in the training frames (all black)".into(),
        ));
    }
    // Outliers (hot pixels, cosmic rays) beyond twice the peak are clamped so one pixel cannot own
    // the loss; negative noise is kept down to −1 so the background stays unbiased.
    let inv = 1.0 / peak;
    for p in pixels.iter_mut().flatten() {
        *p = ((*p as f64 * inv) as f32).clamp(-1.0, 2.0);
    }
    let (frame_peak, frame_noise) = pixels
        .iter()
        .zip(&valid)
        .map(|(p, v)| {
            let (fp, noise) = frame_peak_and_noise(p, v);
            (fp.max(MIN_FRAME_PEAK), noise)
        })
        .unzip();
    Ok(PreparedFrames { width: w, height: h, pixels, valid, scale: peak, frame_peak, frame_noise })
}

/// Learning rate of each grid channel: the field's for density and radiance, and for the view
/// coefficients `view_lr_factor` times it once training is past `view_start` (0 before: the view
/// dependence waits for the geometry, or each frame's own residuals become a view lobe).
fn grid_channel_lrs(cfg: &TrainConfig, channels: usize, lr_field: f64, p: f64) -> Vec<f64> {
    let view = if p >= cfg.view_start { lr_field * cfg.view_lr_factor } else { 0.0 };
    (0..channels).map(|c| if c < 2 { lr_field } else { view }).collect()
}

/// Smallest per-frame peak (normalised units) the per-frame loss divides by: a frame 1000× dimmer
/// than the pass's brightest is weighed as if it were only that much dimmer, so a blank frame's
/// noise is not blown up without bound.
const MIN_FRAME_PEAK: f64 = 1e-3;

/// Per frame, the weight of its squared residuals and the target below which its pixels are sky,
/// from the prepared frames and `cfg.photometric_loss`. Per frame: 1 / peak², the peak on the
/// pass's scale (whose brightest frames peak near 1), so every frame's residuals count as the
/// brightest frames' do under plain MSE and the priors keep their balance with the data term; a
/// pass of evenly lit frames trains as with plain MSE. (Normalised to a mean weight of 1 instead,
/// a pass whose dim frames are 100× dimmer gave the data term 1/3000 of its usual weight against
/// the priors, and the silhouette prior and fog won.) The sky
/// threshold is `background_threshold` × the frame's peak, or 3 noise σ when that is lower: on a
/// pass whose wing glints 130× brighter than the bus, a fixed fraction of the glint frame's peak
/// lies above the whole bus, and the silhouette prior would empty it.
fn frame_loss_terms(prep: &PreparedFrames, cfg: &TrainConfig) -> (Vec<f32>, Vec<f32>) {
    let n = prep.pixels.len();
    let sky: Vec<f32> = (0..n)
        .map(|f| match cfg.photometric_loss {
            PhotometricLoss::Linear => cfg.background_threshold as f32,
            PhotometricLoss::PerFrame => {
                (cfg.background_threshold * prep.frame_peak[f]).min(3.0 * prep.frame_noise[f]) as f32
            }
        })
        .collect();
    let weight = match cfg.photometric_loss {
        PhotometricLoss::Linear => vec![1.0; n],
        PhotometricLoss::PerFrame => prep.frame_peak.iter().map(|&p| (1.0 / (p * p)) as f32).collect(),
    };
    (weight, sky)
}

/// τ_i: frame times centred and scaled to [−½, ½] (frame index when the times carry no spread).
fn normalised_times(times: &[f64], n: usize) -> Vec<f64> {
    let (lo, hi) = times.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &t| (a.min(t), b.max(t)));
    if times.len() == n && hi > lo && hi.is_finite() && lo.is_finite() {
        times.iter().map(|&t| (t - 0.5 * (lo + hi)) / (hi - lo)).collect()
    } else if n > 1 {
        (0..n).map(|i| i as f64 / (n - 1) as f64 - 0.5).collect()
    } else {
        vec![0.0; n]
    }
}

/// Grid resolution at training progress p: final/4, then final/2 from c2f_start, final from c2f_end.
fn grid_res_at(cfg: &TrainConfig, p: f64) -> usize {
    let r = cfg.grid_resolution;
    if p < cfg.c2f_start {
        (r / 4).max(8)
    } else if p < cfg.c2f_end {
        (r / 2).max(8)
    } else {
        r
    }
}

/// Sample spacing for a field at grid resolution `res` (coarser grids take proportionally larger steps).
fn sample_step(cfg: &TrainConfig, res: Option<usize>) -> f32 {
    let base = 2.0 * BOX_HALF_DIAGONAL / cfg.samples_per_ray as f64;
    match res {
        Some(r) => (base * (cfg.grid_resolution as f64 / r as f64)) as f32,
        None => base as f32,
    }
}

/// The raw radiance a fresh grid starts at. Plain MSE: 0 (c = ½). Per-frame loss: c = half the
/// dimmest training frame's peak, so the faint fog of a fresh grid errs by no more than that
/// frame's own scale; at c = ½ it was 60× brighter than a glinting pass's dim frames, which the
/// per-frame weights then emptied of all density before the object formed (1.8 samples per ray,
/// an empty render).
fn initial_raw_radiance(cfg: &TrainConfig, prep: &PreparedFrames, training: &[usize]) -> f32 {
    match cfg.photometric_loss {
        PhotometricLoss::Linear => 0.0,
        PhotometricLoss::PerFrame => {
            let dimmest = training.iter().map(|&f| prep.frame_peak[f]).fold(f64::INFINITY, f64::min);
            let c = (0.5 * dimmest).clamp(1e-4, 0.5);
            (c / (1.0 - c)).ln() as f32
        }
    }
}

#[allow(clippy::too_many_arguments)]
fn new_model(
    cfg: &TrainConfig,
    kind: CameraKind,
    prep: &PreparedFrames,
    training: &[usize],
    tau: Vec<f64>,
    heldout: &[usize],
    pose_prior: Option<&[Mat3]>,
    range_prior: Option<&[f64]>,
    reference_frame: usize,
) -> Model {
    let n_frames = prep.pixels.len();
    let field = match cfg.field {
        FieldKind::Grid => {
            let mut grid = DenseGrid::new(grid_res_at(cfg, 0.0), cfg.sh_degree);
            let raw_radiance = initial_raw_radiance(cfg, prep, training);
            grid.values.chunks_exact_mut(grid.channels).for_each(|v| v[1] = raw_radiance);
            Field::Grid(grid)
        }
        FieldKind::Mlp => Field::Mlp(Mlp::new(MlpSpec::default(), cfg.seed)),
    };
    let mut cameras = CameraSet::identity(kind, n_frames, tau, prep.width);
    // A pose prior gives each frame's rotation and range itself; a flyby path on top would only
    // pull those ranges toward its own (its scale prior holds residual scales at the pass mean).
    cameras.flyby = cfg.pose_init == PoseInit::Flyby && kind == CameraKind::Orthographic && pose_prior.is_none();
    if let Some(prior) = pose_prior {
        apply_pose_prior(&mut cameras, prior, reference_frame);
    }
    if let Some(ranges) = range_prior {
        apply_range_prior(&mut cameras, ranges, reference_frame);
    }
    let n_cam = cameras.n_params() + 2 * n_frames;
    let occ_res = occupancy_res(&field);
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
        width: prep.width,
        height: prep.height,
        intensity_scale: prep.scale,
        heldout: heldout.to_vec(),
        config: cfg.clone(),
    }
}

/// Start every camera at its prior rotation, expressed in the camera frame of `reference_frame`
/// (which thus sits at identity): the box axes then line up with that frame's view, as they do
/// for the identity start, so the box's extent and the grid's resolution are used the same way.
fn apply_pose_prior(cameras: &mut CameraSet, prior: &[Mat3], reference_frame: usize) {
    let reference_t = transpose(&prior[reference_frame]);
    for (i, r) in prior.iter().enumerate() {
        let cam = Camera::from_rotation(cameras.kind, &mat_mul(r, &reference_t), cameras.width);
        cameras.set_camera(i, &cam);
    }
}

/// Start each orthographic camera's magnification at range[reference] / range[i] (ln s), so a
/// pass whose range halves does not have to learn a 2× scale change. Pinhole cameras carry range in
/// their translation instead and are left alone, as are non-finite or non-positive ranges.
fn apply_range_prior(cameras: &mut CameraSet, ranges: &[f64], reference_frame: usize) {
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

pub(crate) fn occupancy_res(field: &Field) -> usize {
    match field {
        Field::Grid(g) => g.res - 1,
        Field::Mlp(_) => MLP_OCCUPANCY_RES,
    }
}

/// Rebuild the occupancy bitfield from the field. For the grid the test is exact: trilinear
/// interpolation cannot exceed the largest corner, and softplus is monotone, so a voxel whose
/// corners all have α below the threshold has no sample above it. The MLP has no such bound, so each
/// of its cells is probed at `MLP_OCCUPANCY_PROBES` jittered points (drawn from `probe_seed`),
/// through the encoding window `c2f` that training uses now: the fully open encoding of a network
/// still trained on low frequencies is not the field being rendered. The result is dilated by one
/// cell. A field with no cell above the threshold keeps every cell: an empty bitfield evaluates no
/// sample, so no gradient could ever bring matter back (the paper MLP on the reference pass was
/// culled to nothing this way 150 steps in, and its loss rose from then on).
pub(crate) fn refresh_occupancy(
    field: &Field,
    threshold: f32,
    sample_step: f32,
    c2f: &[f32],
    probe_seed: u64,
) -> Occupancy {
    let sigma_min = -(1.0 - threshold).ln() / sample_step;
    let occ = match field {
        Field::Grid(g) => {
            let r = g.res;
            let hot: Vec<bool> = g
                .values
                .chunks_exact(g.channels)
                .map(|v| super::field::grid::softplus(v[0]) * super::field::grid::DENSITY_SCALE > sigma_min)
                .collect();
            let cells = r - 1;
            let mut occ = Occupancy::empty(cells);
            for k in 0..cells {
                for j in 0..cells {
                    for i in 0..cells {
                        let any = (0..8).any(|c| hot[(i + (c & 1)) + r * ((j + (c >> 1 & 1)) + r * (k + (c >> 2)))]);
                        if any {
                            let cell = (k * cells + j) * cells + i;
                            occ.bits[cell >> 6] |= 1 << (cell & 63);
                        }
                    }
                }
            }
            occ
        }
        Field::Mlp(m) => {
            let r = MLP_OCCUPANCY_RES;
            let cell = 2.0 / r as f32;
            let mut rng = Rng::for_step(probe_seed, 0, 0x4F43_43);
            let mut pts = Vec::with_capacity(r * r * r * MLP_OCCUPANCY_PROBES);
            for k in 0..r {
                for j in 0..r {
                    for i in 0..r {
                        for _ in 0..MLP_OCCUPANCY_PROBES {
                            let mut c = |a: usize| -1.0 + (a as f32 + rng.next_f32()) * cell;
                            pts.push([c(i), c(j), c(k)]);
                        }
                    }
                }
            }
            let dirs = vec![[0.0f32, 0.0, 1.0]; pts.len()];
            let c2f = if c2f.len() == m.spec.pos_freqs { c2f.to_vec() } else { vec![1.0f32; m.spec.pos_freqs] };
            let mut cache = super::field::mlp::MlpCache::default();
            let (sigma, _) = m.forward(&pts, &dirs, &c2f, &mut cache);
            let mut occ = Occupancy::empty(r);
            for (x, s) in pts.iter().zip(&sigma) {
                if *s > sigma_min {
                    occ.mark(*x);
                }
            }
            occ
        }
    };
    if occ.fraction() == 0.0 {
        Occupancy::full(occ.res)
    } else {
        occ.dilated()
    }
}

/// Gradient of the pose smoothness prior λ Σ |a_i|² (a_i the time-aware second difference of each
/// training frame's effective rotation and offset, made dimensionless by the mean frame spacing)
/// added into the flat camera gradient; returns the prior's value.
fn smoothness_prior(cams: &CameraSet, order: &[usize], times: &[f64], weight: f64, grad: &mut [f64]) -> f64 {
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
fn prior_anchor(input: &TrainInput, cams: &CameraSet, reference_frame: usize) -> Option<Vec<[f64; 3]>> {
    let prior = input.pose_prior.as_deref()?;
    let mut start = CameraSet::identity(cams.kind, cams.n_frames(), cams.tau.clone(), cams.width);
    start.flyby = cams.flyby;
    apply_pose_prior(&mut start, prior, reference_frame);
    Some(start.per_frame.iter().map(|p| [p[0], p[1], p[2]]).collect())
}

/// Gradient of the pose-prior anchor λ Σ |δ_i − δ_i⁰|² over training frames; returns its value.
fn pose_anchor_prior(cams: &CameraSet, anchor: &[[f64; 3]], training: &[usize], weight: f64, grad: &mut [f64]) -> f64 {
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
fn flyby_scale_prior(cams: &CameraSet, training: &[usize], weight: f64, grad: &mut [f64]) -> f64 {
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

/// Try sweep starts in short runs and return the shared path of the one that best predicts
/// frames it never saw. Each trial leaves out every fourth training frame in time (the probes),
/// runs the real schedule compressed into `sweep_search_steps` with rotations frozen for the first
/// half while the field forms, and then renders each probe from the pose its neighbours imply.
/// Scoring on left-out *frames* is the point: validation pixels of trained frames reward a start
/// that lets the field fit every frame on its own (a wrong, large sweep does that best), whereas a
/// frame between two others is only predicted by a field and path consistent across views.
/// Candidate axes lie in the image plane (a straight pass turns the line of sight about an axis
/// perpendicular to it), 45° apart, each in one sense first and in both for the finalist; the
/// optimiser refines axis and rate afterwards.
/// `training` is the training frames in time order (`Setup::time_order`).
fn search_sweep(
    input: &TrainInput,
    cfg: &TrainConfig,
    base: &Model,
    training: &[usize],
    deadline: Option<Instant>,
    backend: Backend,
    pool: &rayon::ThreadPool,
) -> Result<([f64; 3], f64), TrainError> {
    let n = training.len();
    let probes: Vec<usize> = match cfg.search_probes {
        SearchProbes::Interleaved => {
            training.iter().copied().enumerate().filter(|(k, _)| k % 4 == 2).map(|(_, f)| f).collect()
        }
        SearchProbes::Ends => {
            let k = (n / 8).max(1);
            training[..k].iter().chain(&training[n.saturating_sub(k)..]).copied().collect()
        }
    };
    if training.len() < 8 || probes.len() < 2 {
        tracing::warn!(n_training = training.len(), "too few frames for a sweep search; starting from no sweep");
        return Ok(([0.0; 3], 0.0));
    }
    let mut probe_input = input.clone();
    probe_input.heldout.extend(&probes);
    let kept: Vec<usize> = training.iter().copied().filter(|f| !probes.contains(f)).collect();
    let targets = prepare_frames(&input.frames, cfg.train_resolution, &kept)?;
    let mut probe_base = base.clone();
    probe_base.heldout = probe_input.heldout.clone();
    // Trials fit at the search's own view-dependent degree: a trial has only to tell basins apart,
    // and a degree-0 trial step costs about half of a degree-2 one.
    if let Field::Grid(g) = &probe_base.field {
        probe_base.field = Field::Grid(g.with_sh_degree(cfg.search_sh_degree));
        probe_base.optim.field = AdamState::new(probe_base.field.n_params());
    }
    let trials =
        SweepTrials { input: &probe_input, cfg, base: &probe_base, probes: &probes, targets: &targets, deadline };

    // Round one tries each axis in one sense only: a start and its mirror image (the opposite
    // sense, a depth-reversed object) score alike until self-occlusion and shadows are fitted
    // (on the reference pass the 30° pair scored 41.02 and 41.07 dB, the 21° diagonal pair 40.71
    // and 40.64 dB), so telling them apart is the longer second round's job. Round two re-runs
    // the best start, its mirror, and the best start of another axis or size three times longer.
    // A shorter first round does not thin the field safely: at a third of the steps every trial
    // still favours the smallest sweeps, and on the reference pass the 30° starts (the truth's)
    // ranked below all 15° ones and the no-sweep start.
    let mut candidates = vec![[0.0; 3]];
    for &deg in &cfg.sweep_search_deg {
        let r = deg.to_radians();
        for k in 0..4 {
            let phi = k as f64 * std::f64::consts::FRAC_PI_4;
            candidates.push([r * phi.cos(), r * phi.sin(), 0.0]);
        }
    }
    let steps = cfg.sweep_search_steps.min(cfg.max_steps / 4).max(8);
    let mut scored = trials.run(&candidates, steps, backend, pool)?;
    scored.sort_by(|a, b| a.1.total_cmp(&b.1));
    let mirror = |a: [f64; 3]| [-a[0], -a[1], a[2]];
    let mut finalists: Vec<[f64; 3]> = Vec::new();
    if let Some(&(best, _, _)) = scored.first() {
        finalists.push(best);
        if best != [0.0; 3] {
            finalists.push(mirror(best));
        }
    }
    if let Some(&(other, _, _)) = scored.iter().skip(1).find(|(a, _, _)| !finalists.contains(a)) {
        finalists.push(other);
    }
    let mut finals = trials.run(&finalists, steps * 3, backend, pool)?;
    finals.sort_by(|a, b| a.1.total_cmp(&b.1));
    // Past the deadline the finals may not have run; the best first-round trial stands in.
    let best = finals.first().or(scored.first());
    Ok(best.map(|(_, _, path)| *path).unwrap_or(([0.0; 3], 0.0)))
}

/// What every sweep trial shares: the input with the probes held out, and the probes' targets.
struct SweepTrials<'a> {
    input: &'a TrainInput,
    cfg: &'a TrainConfig,
    base: &'a Model,
    probes: &'a [usize],
    targets: &'a PreparedFrames,
    /// When the search must stop (a share of the run's time budget): later trials are skipped.
    deadline: Option<Instant>,
}

impl SweepTrials<'_> {
    /// Short trainings from each start: (start, mean probe MSE, learned (sweep, τ_c)).
    fn run(
        &self,
        starts: &[[f64; 3]],
        steps: u64,
        backend: Backend,
        pool: &rayon::ThreadPool,
    ) -> Result<Vec<([f64; 3], f64, ([f64; 3], f64))>, TrainError> {
        let cfg = self.cfg;
        let trial_cfg = trial_config(cfg, steps);
        let mut out = Vec::with_capacity(starts.len());
        for &a in starts {
            if self.deadline.is_some_and(|d| Instant::now() >= d) {
                tracing::warn!(
                    tried = out.len(),
                    skipped = starts.len() - out.len(),
                    "sweep search stopped at its share of the time budget"
                );
                break;
            }
            let mut m = self.base.clone();
            m.cameras.sweep = a;
            m.config = trial_cfg.clone();
            let run = run_in_pool(self.input, &trial_cfg, Some(m), &mut |_| Control::Continue, backend, pool)?;
            let mse = pool.install(|| self.probe_mse(&run.model));
            let learned = run.model.cameras.sweep;
            tracing::info!(
                steps,
                start_deg = ?a.map(f64::to_degrees),
                probe_psnr = psnr_from_mse(mse),
                learned_deg = ?learned.map(f64::to_degrees),
                "sweep start trial"
            );
            out.push((a, if mse.is_finite() { mse } else { f64::INFINITY }, (learned, run.model.cameras.closest_tau)));
        }
        Ok(out)
    }

    /// Mean over probes of the MSE of the render from the pose the neighbours imply, after the
    /// least-squares gain and offset (a probe's own appearance was never learned), each probe's
    /// MSE weighted as training weighs its frame (`frame_loss_terms`): under the per-frame loss a
    /// dim probe counts as much as one at the glint.
    fn probe_mse(&self, model: &Model) -> f64 {
        let (w, h) = (self.targets.width, self.targets.height);
        let (weight, _) = frame_loss_terms(self.targets, self.cfg);
        let mut total = 0.0;
        for &p in self.probes {
            let cam = super::eval::init_heldout_camera(model, p);
            let view = super::render::render_view(model, &cam, w, h);
            let pairs: Vec<(f64, f64)> = view
                .intensity
                .iter()
                .zip(&self.targets.pixels[p])
                .zip(&self.targets.valid[p])
                .filter(|(_, &ok)| ok)
                .map(|((&r, &t), _)| (r as f64, t as f64))
                .collect();
            total += match self.cfg.search_score {
                SearchScore::Photometric => weight[p] as f64 * affine_fit_mse(&pairs),
                SearchScore::Silhouette => {
                    // The probe's object mask: what stands well above its sky (a twentieth of its
                    // own peak, and 5 noise σ), against the render's opacity.
                    let thr = (0.05 * self.targets.frame_peak[p]).max(5.0 * self.targets.frame_noise[p]) as f32;
                    let (mut se, mut n) = (0.0f64, 0usize);
                    for ((&a, &t), &ok) in view.alpha.iter().zip(&self.targets.pixels[p]).zip(&self.targets.valid[p]) {
                        if ok {
                            let m = if t > thr { 1.0 } else { 0.0 };
                            se += (a as f64 - m).powi(2);
                            n += 1;
                        }
                    }
                    se / n.max(1) as f64
                }
            };
        }
        total / self.probes.len() as f64
    }
}

/// Share of `time_budget_s` the sweep search may use before it stops starting trials, so the real
/// run keeps the rest. Before it existed, under a 60 s budget the search took 45–60 s and the real
/// run got between 1396 steps and one, with the machine's load. At the default 170 s budget the
/// reference pass's search (about 65 s) is untouched.
const SEARCH_BUDGET_SHARE: f64 = 0.5;

/// The configuration of one sweep-search trial of `steps` steps, derived from the run's own.
fn trial_config(cfg: &TrainConfig, steps: u64) -> TrainConfig {
    // Half the final grid resolution, at most 48, and half the rays: a trial has only to tell
    // basins apart. A finer trial grid fits the wrong one too well: with a 128 final grid, trials at
    // 64 chose a basin 4.4° off on three seeds of the reference pass (flyby, [15, 30, 60]), at 48
    // the right one (0.40–0.46°).
    // The occupancy warm-up is stretched to at least 60 steps: at the 5 % default, a 150-step
    // trial refreshed its occupancy after 7 steps, found no cell occupied yet and culled every
    // sample for good, so all first-round trials rendered nothing and tied (measured on the wide
    // pass: every one scored 22.247 dB and the first three candidates went through).
    // `refresh_occupancy` itself now keeps every cell when it finds none; the stretch stays
    // because a refresh that early still cuts a barely formed field to a few cells (not re-measured
    // without it).
    let grid_resolution = (cfg.grid_resolution / 2).clamp(16, 48);
    TrainConfig {
        max_steps: steps,
        camera_warmup: 0.5,
        occupancy_warmup: cfg.occupancy_warmup.max(60.0 / steps as f64).min(0.5),
        grid_resolution,
        // The run's samples per grid cell: the sample step follows the trial's coarser grid.
        samples_per_ray: (cfg.samples_per_ray * grid_resolution / cfg.grid_resolution.max(1)).max(16),
        rays_per_step: (cfg.rays_per_step / 2).max(256),
        sh_degree: cfg.sh_degree.min(cfg.search_sh_degree),
        // No smoothness priors in the trials: with the default tv_density on, the reference pass's
        // seed 2 chose a basin 3.7° off (seeds 1 and 3 unchanged).
        tv_density: 0.0,
        tv_radiance: 0.0,
        // No silhouette prior in the trials either: it takes every pixel near the sky level for
        // empty space, and a conductor wing outside its glint is that dark, so the prior carved
        // the wing out of the dark frames and no pose fitted the glint frames with it. On `b30`
        // the first-round probe PSNRs rose from 23–27 dB to 30–32 dB without it, and the true
        // axis led that round. The real run keeps the prior: without it there, floaters in the
        // sky cost SSIM (b30: 0.921 against 0.988).
        background_alpha_weight: 0.0,
        val_every: 0,
        checkpoint_every: 0,
        // `sweep_search_deg` stays as it is: it marks the trial's start as informed, so the
        // warm-up above and the slower residuals apply (with it cleared, as it once was, a trial
        // never froze its rotations). A trial resumes from its start model, so it never searches.
        registration: Registration::Joint,
        time_budget_s: f64::INFINITY,
        inject_nan_at_step: None,
        ..cfg.clone()
    }
}

/// MSE of t ≈ g·r + c with g, c chosen by least squares.
fn affine_fit_mse(pairs: &[(f64, f64)]) -> f64 {
    let n = pairs.len() as f64;
    if pairs.is_empty() {
        return f64::INFINITY;
    }
    let (sr, st) = pairs.iter().fold((0.0, 0.0), |(a, b), &(r, t)| (a + r, b + t));
    let (mr, mt) = (sr / n, st / n);
    let (srr, srt) =
        pairs.iter().fold((0.0, 0.0), |(a, b), &(r, t)| (a + (r - mr) * (r - mr), b + (r - mr) * (t - mt)));
    let g = if srr > 1e-20 { srt / srr } else { 0.0 };
    pairs.iter().map(|&(r, t)| (t - mt - g * (r - mr)).powi(2)).sum::<f64>() / n
}

/// Sequential registration (`registration = "sequential"`): the step at which each training frame
/// joins, as a function of its place in time only, so a resumed run registers the same frames at
/// the same steps. The registered frames are always one contiguous run of the time order around
/// its middle, so a joining frame has two registered neighbours on its inner side to extrapolate
/// from.
#[derive(Clone, Debug, PartialEq)]
struct RegistrationSchedule {
    /// Per position in `Setup::time_order`: the step at which that frame joins (0 for the seeds).
    join_step: Vec<u64>,
    /// The positions of the seed frames.
    seeds: std::ops::Range<usize>,
}

impl RegistrationSchedule {
    /// `n` frames in time order, `seeds` of them (the middle ones) from step 0, the rest in pairs
    /// (one per side; the longer side alone at the end when the split is uneven) at evenly spaced
    /// steps, the last at `end_step`.
    fn new(n: usize, seeds: usize, end_step: u64) -> RegistrationSchedule {
        let seeds = seeds.clamp(1, n.max(1)).min(n);
        let lo = (n - seeds) / 2;
        let hi = lo + seeds;
        let events = lo.max(n - hi);
        let mut join_step = vec![0; n];
        for k in 1..=events {
            let at = (end_step as f64 * k as f64 / events as f64).round() as u64;
            if k <= lo {
                join_step[lo - k] = at;
            }
            if hi + k - 1 < n {
                join_step[hi + k - 1] = at;
            }
        }
        RegistrationSchedule { join_step, seeds: lo..hi }
    }

    /// The positions in time order registered at `step`, as a range (contiguous by construction).
    fn active(&self, step: u64) -> std::ops::Range<usize> {
        let first = self.join_step.iter().position(|&s| s <= step).unwrap_or(0);
        let last = self.join_step.iter().rposition(|&s| s <= step).map_or(first, |p| p + 1);
        first..last
    }
}

/// Start the frame at `pos` of `order` (which joins now) from its two registered neighbours on the
/// inner side. Its departure from the shared path (sweep or flyby; none from an identity start) is
/// extrapolated at the neighbours' constant rate, and its offset, scale residual (pinhole:
/// translation) and appearance are the nearer one's. Extrapolating the departure rather than the
/// whole rotation keeps a flyby path's changing rate: measured on the wide pass from a searched
/// flyby start, chaining whole-rotation extrapolations during the camera warm-up carried the
/// middle's rate to the ends (2.3° rotation error; this way 1.0–1.25°, as joint training's
/// 1.04–1.08°). With no shared path the two are the same.
fn register_frame(model: &mut Model, order: &[usize], times: &[f64], pos: usize, inner_is_later: bool) {
    let (near, far) =
        if inner_is_later { (pos + 1, Some(pos + 2)) } else { (pos.saturating_sub(1), pos.checked_sub(2)) };
    let (f, a) = (order[pos], order[near]);
    let b = far.and_then(|k| order.get(k)).copied().unwrap_or(a);
    let departure = |i: usize| {
        let p = model.cameras.per_frame[i];
        so3_exp([p[0], p[1], p[2]])
    };
    let rot = so3_log(&extrapolate_rotation(&departure(b), times[b], &departure(a), times[a], times[f]));
    let mut params = model.cameras.per_frame[a];
    params[..3].copy_from_slice(&rot);
    model.cameras.per_frame[f] = params;
    model.appearance[f] = model.appearance[a];
}

/// Everything fixed for the run, derived from the input.
struct Setup {
    prep: PreparedFrames,
    training: Vec<usize>,
    time_order: Vec<usize>,
    times: Vec<f64>,
    train_px: Vec<(u32, u32)>,
    val_px: Vec<(u32, u32)>,
    /// Per frame: loss weight and sky threshold (`frame_loss_terms`).
    frame_weight: Vec<f32>,
    sky_below: Vec<f32>,
}

fn setup(input: &TrainInput, cfg: &TrainConfig) -> Result<Setup, TrainError> {
    let n = input.frames.len();
    if input.times.len() != n {
        return Err(TrainError::BadInput(format!("{} frames but {} times", n, input.times.len())));
    }
    if let Some(&bad) = input.heldout.iter().find(|&&i| i >= n) {
        return Err(TrainError::BadInput(format!("held-out index {bad} is out of range for {n} frames")));
    }
    let training: Vec<usize> = (0..n).filter(|i| !input.heldout.contains(i)).collect();
    if training.len() < 2 {
        return Err(TrainError::InsufficientData(format!(
            "{} training frame(s) after holding out {}; at least 2 are needed",
            training.len(),
            input.heldout.len()
        )));
    }
    match &input.pose_prior {
        Some(prior) if prior.len() != n => {
            return Err(TrainError::BadInput(format!("{n} frames but a pose prior for {}", prior.len())));
        }
        Some(prior) => {
            if let Some(i) = prior.iter().position(|r| !is_rotation(r)) {
                return Err(TrainError::BadInput(format!("pose prior of frame {i} is not a rotation matrix")));
            }
        }
        None if cfg.poses == PoseMode::Fixed => {
            return Err(TrainError::Config(
                "poses = \"fixed\" needs known cameras (ephemeris or a cameras file), and this pass has none".into(),
            ));
        }
        None => {}
    }
    let prep = prepare_frames(&input.frames, cfg.train_resolution, &training)?;
    let times: Vec<f64> = input.times.iter().map(|&t| if t.is_finite() { t } else { 0.0 }).collect();
    let mut time_order = training.clone();
    time_order.sort_by(|&a, &b| times[a].total_cmp(&times[b]).then(a.cmp(&b)));
    let val_cut = (cfg.val_fraction * u64::MAX as f64) as u64;
    let (mut train_px, mut val_px) = (Vec::new(), Vec::new());
    for &f in &training {
        for (p, &ok) in prep.valid[f].iter().enumerate() {
            if !ok {
                continue;
            }
            let h = mix(cfg.seed ^ mix(((f as u64) << 32) | p as u64));
            if h < val_cut {
                val_px.push((f as u32, p as u32));
            } else {
                train_px.push((f as u32, p as u32));
            }
        }
    }
    if train_px.is_empty() {
        return Err(TrainError::InsufficientData("no valid training pixels".into()));
    }
    let (frame_weight, sky_below) = frame_loss_terms(&prep, cfg);
    tracing::debug!(
        frame_peak = ?prep.frame_peak.iter().map(|p| (p * 1e4).round() / 1e4).collect::<Vec<_>>(),
        frame_noise = ?prep.frame_noise.iter().map(|p| (p * 1e5).round() / 1e5).collect::<Vec<_>>(),
        frame_weight = ?frame_weight.iter().map(|p| (p * 1e3).round() / 1e3).collect::<Vec<_>>(),
        "per-frame loss terms"
    );
    Ok(Setup { prep, training, time_order, times, train_px, val_px, frame_weight, sky_below })
}

/// Orthonormal with determinant +1, to 1e-6.
fn is_rotation(r: &Mat3) -> bool {
    let rtr = mat_mul(&transpose(r), r);
    let off: f64 = (0..3)
        .flat_map(|i| (0..3).map(move |j| (i, j)))
        .map(|(i, j)| (rtr[i][j] - if i == j { 1.0 } else { 0.0 }).abs())
        .fold(0.0, f64::max);
    off < 1e-6 && (det(r) - 1.0).abs() < 1e-6
}

/// Whether the cameras start somewhere worth keeping (a pose prior or a searched sweep): only then
/// do the camera warm-up and the slower residuals apply. From the identity there is nothing to
/// keep, and freezing it only delays the poses (measured: −0.6 dB held-out on the reference pass).
fn start_is_informed(input: &TrainInput, cfg: &TrainConfig) -> bool {
    input.pose_prior.is_some() || cfg.searches_sweep()
}

/// The learning-rate vector of the camera optimiser: cameras, sweep, focal, τ_c, then appearance.
/// Rotations (per frame and shared) are frozen when `poses = "fixed"`, and during the camera
/// warm-up (training progress `p` below `camera_warmup`) of an informed start.
fn camera_lrs(
    cfg: &TrainConfig,
    cams: &CameraSet,
    n_frames: usize,
    factor: f64,
    p: f64,
    informed: bool,
    has_prior: bool,
) -> Vec<f64> {
    let mut lr = vec![cfg.lr_camera * factor; cams.n_params()];
    let n = cams.per_frame.len();
    let rotations_frozen = cfg.poses == PoseMode::Fixed || (informed && p < cfg.camera_warmup);
    let residual_factor = if informed { cfg.residual_lr_factor } else { 1.0 };
    // With a pose prior the path is known: a learned shared sweep on top would only let the whole
    // pass turn less together (the drift the warm-up guards against), so it stays at zero.
    if cfg.pose_init == PoseInit::Identity || rotations_frozen || has_prior {
        for v in &mut lr[n * 6..n * 6 + 3] {
            *v = 0.0;
        }
    }
    if !cams.flyby || rotations_frozen || has_prior {
        lr[n * 6 + 4] = 0.0;
    }
    let residual_lr = if rotations_frozen { 0.0 } else { cfg.lr_camera * factor * residual_factor };
    for f in 0..n {
        lr[f * 6..f * 6 + 3].iter_mut().for_each(|v| *v = residual_lr);
    }
    if cams.kind == CameraKind::Orthographic {
        lr[n * 6 + 3] = 0.0;
    }
    lr.extend(std::iter::repeat_n(cfg.lr_appearance * factor, 2 * n_frames));
    lr
}

fn march_params(cfg: &TrainConfig, s: &Setup, model: &Model, p: f64, camera_grads: bool) -> MarchParams {
    let (step, c2f) = match &model.field {
        Field::Grid(g) => (sample_step(cfg, Some(g.res)), Vec::new()),
        Field::Mlp(m) => (sample_step(cfg, None), c2f_weights(m.spec.pos_freqs, p, cfg.c2f_start, cfg.c2f_end)),
    };
    MarchParams {
        step,
        t_min: cfg.early_termination,
        width: model.width,
        height: model.height,
        c2f,
        camera_grads,
        field_grads: true,
        bg_alpha_weight: cfg.background_alpha_weight as f32,
        bg_threshold: cfg.background_threshold as f32,
        frame_weight: s.frame_weight.clone(),
        sky_below: s.sky_below.clone(),
    }
}

/// Mean squared error of the model on a pixel list (appearance applied, each residual weighted as
/// in training), rendered without jitter.
fn pixel_mse(
    model: &Model,
    prep: &PreparedFrames,
    px: &[(u32, u32)],
    mp: &MarchParams,
    backend: Backend,
    device: Option<&mut GpuSession>,
) -> Result<f64, TrainError> {
    if px.is_empty() {
        return Ok(f64::NAN);
    }
    let w = prep.width as u32;
    let tasks: Vec<RayTask> =
        px.iter().map(|&(f, p)| RayTask { frame: f, u: p % w, v: p / w, target: 0.0, jitter: 0.5 }).collect();
    let cams: Vec<Camera> = (0..model.cameras.n_frames()).map(|i| model.camera(i)).collect();
    let occ = model.config.occupancy.then_some(&model.occupancy);
    let comps = match device {
        Some(d) => d.render_rays(&cams, &tasks, mp, occ.is_some())?,
        None => backend.render_rays(&model.field, occ, &cams, &tasks, mp),
    };
    let mut se = 0.0;
    for (t, c) in tasks.iter().zip(&comps) {
        let a = model.appearance[t.frame as usize];
        let pred = super::composite::apply_appearance(c.intensity, a.log_gain as f32, a.offset as f32);
        let target = prep.pixels[t.frame as usize][(t.v * w + t.u) as usize];
        se += mp.loss_weight(t.frame as usize) as f64 * ((pred - target) as f64).powi(2);
    }
    Ok(se / px.len() as f64)
}

pub(crate) fn psnr_from_mse(mse: f64) -> f64 {
    -10.0 * mse.max(1e-20).log10()
}

/// Dense gradient buffer of the field with the list of entries a step touched.
struct FieldGrad {
    grad: Vec<f32>,
    stamp: Vec<u64>,
    touched_vertices: Vec<u32>,
    touched_params: Vec<u32>,
}

impl FieldGrad {
    /// A buffer for `field`'s parameters, stamped per grid vertex (the MLP never stamps).
    fn for_field(field: &Field) -> FieldGrad {
        let n_vertices = match field {
            Field::Grid(g) => g.n_vertices(),
            Field::Mlp(_) => 0,
        };
        FieldGrad::new(field.n_params(), n_vertices)
    }

    fn new(n_params: usize, n_vertices: usize) -> FieldGrad {
        FieldGrad {
            grad: vec![0.0; n_params],
            stamp: vec![u64::MAX; n_vertices],
            touched_vertices: Vec::new(),
            touched_params: Vec::new(),
        }
    }

    fn clear(&mut self) {
        for &i in &self.touched_params {
            self.grad[i as usize] = 0.0;
        }
        self.touched_vertices.clear();
        self.touched_params.clear();
    }
}

pub(crate) fn build_pool(threads: usize) -> Result<rayon::ThreadPool, TrainError> {
    rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .start_handler(|_| flush_denormals())
        .build()
        .map_err(|e| TrainError::ThreadPool(e.to_string()))
}

pub(crate) fn run(
    input: &TrainInput,
    cfg: &TrainConfig,
    resume: Option<Model>,
    progress: &mut dyn FnMut(&Progress) -> Control,
    backend: Backend,
) -> Result<TrainOutcome, TrainError> {
    cfg.validate()?;
    let pool = build_pool(cfg.threads)?;
    // The loop itself runs on the caller's thread (the progress callback need not be Send); only
    // the per-ray work goes to the pool. Denormals are flushed here too, and restored on return.
    let _ftz = DenormalGuard::new();
    run_in_pool(input, cfg, resume, progress, backend, &pool)
}

fn run_in_pool(
    input: &TrainInput,
    cfg: &TrainConfig,
    resume: Option<Model>,
    progress: &mut dyn FnMut(&Progress) -> Control,
    backend: Backend,
    pool: &rayon::ThreadPool,
) -> Result<TrainOutcome, TrainError> {
    let start = Instant::now();
    let s = setup(input, cfg)?;
    let kind = cfg.camera_kind(input.fov_deg);
    let n_frames = input.frames.len();
    let reference = s.time_order[s.time_order.len() / 2];
    let mut model = match resume {
        Some(m) => {
            if m.field.kind() != cfg.field || m.cameras.kind != kind {
                return Err(TrainError::Resume("checkpoint has a different field or camera model".into()));
            }
            if m.width != s.prep.width || m.height != s.prep.height || m.cameras.n_frames() != n_frames {
                return Err(TrainError::Resume(format!(
                    "checkpoint is {}×{} with {} frames, input is {}×{} with {n_frames}",
                    m.width,
                    m.height,
                    m.cameras.n_frames(),
                    s.prep.width,
                    s.prep.height
                )));
            }
            m
        }
        None => {
            let prior = input.pose_prior.as_deref();
            let ranges = input.range_prior.as_deref();
            let times = normalised_times(&s.times, n_frames);
            let mut m = new_model(cfg, kind, &s.prep, &s.training, times, &input.heldout, prior, ranges, reference);
            if cfg.searches_sweep() && prior.is_none() {
                let deadline = Duration::try_from_secs_f64(cfg.time_budget_s * SEARCH_BUDGET_SHARE)
                    .ok()
                    .and_then(|d| start.checked_add(d));
                (m.cameras.sweep, m.cameras.closest_tau) =
                    search_sweep(input, cfg, &m, &s.time_order, deadline, backend, pool)?;
            }
            m
        }
    };
    // The runtime settings (budgets, threads, hooks) come from the caller; the model keeps its own
    // record of what it was trained with.
    model.config = cfg.clone();
    let hp = AdamParams::default();
    let informed_start = start_is_informed(input, cfg);
    let anchor = prior_anchor(input, &model.cameras, reference);
    // A pose prior already places every frame; registering them one by one would only discard it.
    let schedule = (cfg.registration == Registration::Sequential && input.pose_prior.is_none()).then(|| {
        let end_step = (cfg.registration_end * cfg.max_steps as f64).round() as u64;
        RegistrationSchedule::new(s.time_order.len(), cfg.registration_seed_frames, end_step)
    });
    let mut active_range = usize::MAX..usize::MAX;
    let mut active_px: Vec<(u32, u32)> = Vec::new();
    let mut is_active = vec![true; n_frames];
    let mut fgrad = FieldGrad::for_field(&model.field);
    let n_cam = model.optim.camera.m.len();
    let mut curve = Vec::new();
    let mut snapshot = model.clone();
    // The GPU keeps the field, its gradient and the Adam moments on the device for the whole run
    // (`None` on the CPU, whose state is `model` itself); the host model is refreshed from it only
    // for checkpoints, grid growth and the end of the run.
    let mut device = backend.session(&model)?;
    if let Some(d) = device.as_mut() {
        d.snapshot();
    }
    let mut injected = false;
    let mut total_samples = 0u64;
    let mut total_rays = 0u64;
    let mut stop_reason = StopReason::MaxSteps;

    while model.optim.step < cfg.max_steps {
        let step = model.optim.step;
        let p = step as f64 / cfg.max_steps as f64;
        // Coarse-to-fine growth of the grid (the schedule is a function of the step, so a resumed
        // run grows at the same steps).
        if let Field::Grid(g) = &model.field {
            let want = grid_res_at(cfg, p);
            if g.res != want {
                let finer = match &device {
                    Some(d) => d.download_grid()?.resampled(want),
                    None => g.resampled(want),
                };
                model.field = Field::Grid(finer);
                model.optim.field = AdamState::new(model.field.n_params());
                fgrad = FieldGrad::for_field(&model.field);
                let mp = march_params(cfg, &s, &model, p, false);
                model.occupancy = if p >= cfg.occupancy_start() {
                    refresh_occupancy(&model.field, cfg.occupancy_threshold, mp.step, &mp.c2f, mix(cfg.seed ^ step))
                } else {
                    Occupancy::full(occupancy_res(&model.field))
                };
                if let Some(d) = device.as_mut() {
                    d.upload(&model)?;
                    d.snapshot();
                }
                snapshot = model.clone();
            }
        }
        if let Some(sched) = &schedule {
            let range = sched.active(step);
            if range != active_range {
                // Frames joining now start from their registered neighbours (a resumed run
                // finds the ones that joined before its step already in the checkpoint), inner
                // ones first, in case a short schedule lets several join on one side at once.
                let earlier = (range.start..sched.seeds.start).rev().map(|pos| (pos, true));
                let later = (sched.seeds.end..range.end).map(|pos| (pos, false));
                for (pos, inner_is_later) in earlier.chain(later) {
                    if sched.join_step[pos] == step && step > 0 {
                        register_frame(&mut model, &s.time_order, &s.times, pos, inner_is_later);
                    }
                }
                is_active = vec![false; n_frames];
                for &f in &s.time_order[range.clone()] {
                    is_active[f] = true;
                }
                active_px = s.train_px.iter().copied().filter(|&(f, _)| is_active[f as usize]).collect();
                tracing::debug!(step, first = range.start, end = range.end, "sequential registration");
                active_range = range;
            }
        }
        let ray_pool: &[(u32, u32)] = if schedule.is_some() { &active_px } else { &s.train_px };
        let lr_factor = cfg.lr_final_fraction.powf(p) * model.optim.lr_scale;
        let mp = march_params(cfg, &s, &model, p, true);
        let mut rng = Rng::for_step(cfg.seed, step, 1);
        let w = s.prep.width as u32;
        let tasks: Vec<RayTask> = (0..cfg.rays_per_step)
            .map(|_| {
                let (f, px) = ray_pool[rng.below(ray_pool.len())];
                RayTask {
                    frame: f,
                    u: px % w,
                    v: px / w,
                    target: s.prep.pixels[f as usize][px as usize],
                    jitter: rng.next_f32(),
                }
            })
            .collect();
        let cams: Vec<Camera> = (0..n_frames).map(|i| model.camera(i)).collect();
        let occ = cfg.occupancy.then_some(&model.occupancy);
        let mut device_field_norm = None;
        let chunks = match device.as_mut() {
            Some(d) => {
                // The device runs the whole field step (gradient, TV, clipping, Adam) in place.
                let fs = FieldStep {
                    channel_lr: grid_channel_lrs(cfg, d.channels(), cfg.lr_field_or_default() * lr_factor, p),
                    adam_t: model.optim.field.t + 1,
                    hp,
                    max_norm: cfg.grad_clip,
                    tv_density: cfg.tv_density as f32,
                    tv_radiance: cfg.tv_radiance as f32,
                };
                let out = d.train_step(&cams, &model.appearance, &tasks, &mp, cfg.occupancy, &fs)?;
                device_field_norm = Some(out.field_grad_norm);
                vec![out.chunk]
            }
            None => pool.install(|| backend.train_rays(&model.field, occ, &cams, &model.appearance, &tasks, &mp)),
        };

        // Merge in chunk order: the sum does not depend on scheduling.
        let mut sq_err = 0.0;
        let mut cam_grad = vec![0.0f64; n_cam];
        let n_cam_params = model.cameras.n_params();
        for c in &chunks {
            sq_err += c.sq_err;
            total_samples += c.n_samples;
            for r in &c.cam {
                let f = r.frame as usize;
                model.cameras.accumulate_grad(f, &r.grad, &mut cam_grad);
                cam_grad[n_cam_params + 2 * f] += r.d_log_gain;
                cam_grad[n_cam_params + 2 * f + 1] += r.d_offset;
            }
        }
        total_rays += tasks.len() as u64;
        match &model.field {
            Field::Grid(g) => {
                let FieldGrad { grad, stamp, touched_vertices, touched_params } = &mut fgrad;
                for c in &chunks {
                    for rec in &c.grid {
                        g.scatter(rec, grad, |v| {
                            if stamp[v as usize] != step {
                                stamp[v as usize] = step;
                                touched_vertices.push(v);
                            }
                        });
                    }
                }
                g.add_tv_grad(touched_vertices, grad, cfg.tv_density as f32, cfg.tv_radiance as f32);
                let nc = g.channels as u32;
                touched_params.extend(touched_vertices.iter().flat_map(|&v| nc * v..nc * v + nc));
            }
            Field::Mlp(_) => {
                for c in &chunks {
                    for (g, d) in fgrad.grad.iter_mut().zip(&c.mlp_grad) {
                        *g += d;
                    }
                }
            }
        }
        let mut loss = sq_err / tasks.len() as f64;
        // Frames not yet registered are outside every prior: their cameras wait, untouched, for
        // the neighbours they will start from.
        let (registered_order, registered): (&[usize], Vec<usize>) = match &schedule {
            Some(_) => {
                (&s.time_order[active_range.clone()], s.training.iter().copied().filter(|&f| is_active[f]).collect())
            }
            None => (&s.time_order, s.training.clone()),
        };
        let prior = smoothness_prior(&model.cameras, registered_order, &s.times, cfg.smoothness_weight, &mut cam_grad)
            + flyby_scale_prior(&model.cameras, &registered, cfg.flyby_scale_weight, &mut cam_grad)
            + match &anchor {
                Some(a) => pose_anchor_prior(&model.cameras, a, &s.training, cfg.pose_prior_weight, &mut cam_grad),
                None => 0.0,
            };
        for (f, a) in model.appearance.iter().enumerate() {
            cam_grad[n_cam_params + 2 * f] += 2.0 * APPEARANCE_PRIOR * a.log_gain;
            cam_grad[n_cam_params + 2 * f + 1] += 2.0 * APPEARANCE_PRIOR * a.offset;
        }
        // Held-out frames' cameras and appearance are never moved by training, nor those of
        // frames not yet registered.
        for f in input.heldout.iter().copied().chain((0..n_frames).filter(|&f| !is_active[f])) {
            cam_grad[f * 6..f * 6 + 6].iter_mut().for_each(|g| *g = 0.0);
            cam_grad[n_cam_params + 2 * f] = 0.0;
            cam_grad[n_cam_params + 2 * f + 1] = 0.0;
        }
        if cfg.inject_nan_at_step == Some(step) && !injected {
            injected = true;
            loss = f64::NAN;
            if let Some(g) = fgrad.grad.first_mut() {
                *g = f32::NAN;
            }
        }
        let field_is_grid = matches!(model.field, Field::Grid(_));
        let idx = field_is_grid.then_some(fgrad.touched_params.as_slice());
        let field_norm = match device_field_norm {
            Some(norm) => norm,
            None => clip_norm_f32(&mut fgrad.grad, idx, cfg.grad_clip),
        };
        let cam_norm = clip_norm_f64(&mut cam_grad, cfg.grad_clip);
        if !(loss.is_finite() && field_norm.is_finite() && cam_norm.is_finite() && prior.is_finite()) {
            // Roll back to the last good state with half the learning rate instead of publishing
            // garbage. The snapshot's own step counter makes the schedule continue from there.
            let n_rollbacks = model.optim.n_rollbacks + 1;
            let lr_scale = model.optim.lr_scale * 0.5;
            if n_rollbacks > cfg.max_rollbacks {
                return Err(TrainError::Diverged(format!(
                    "non-finite loss or gradient at step {step} after {} rollbacks",
                    n_rollbacks - 1
                )));
            }
            model = snapshot.clone();
            if let Some(d) = device.as_mut() {
                d.restore_snapshot()?;
            }
            model.optim.n_rollbacks = n_rollbacks;
            model.optim.lr_scale = lr_scale;
            fgrad = FieldGrad::for_field(&model.field);
            tracing::warn!(step, n_rollbacks, lr_scale, "non-finite gradient: rolled back to the last good state");
            continue;
        }
        let lr_field = cfg.lr_field_or_default() * lr_factor;
        if device.is_some() {
            // The device already took this step (`step_sparse`); keep the host's step count.
            model.optim.field.t += 1;
        } else {
            let Model { field, optim, .. } = &mut model;
            match field {
                Field::Grid(g) => {
                    let lrs = grid_channel_lrs(cfg, g.channels, lr_field, p);
                    optim.field.step_sparse_channels(&hp, &lrs, &mut g.values, &fgrad.grad, &fgrad.touched_params);
                }
                Field::Mlp(m) => optim.field.step(&hp, lr_field, &mut m.params, &fgrad.grad),
            }
        }
        if field_is_grid {
            fgrad.clear();
        } else {
            fgrad.grad.iter_mut().for_each(|g| *g = 0.0);
        }
        let lrs = camera_lrs(cfg, &model.cameras, n_frames, lr_factor, p, informed_start, input.pose_prior.is_some());
        let mut flat = Vec::with_capacity(n_cam);
        model.cameras.pack(&mut flat);
        for a in &model.appearance {
            flat.push(a.log_gain);
            flat.push(a.offset);
        }
        model.optim.camera.step(&hp, &lrs, &mut flat, &cam_grad);
        model.cameras.unpack(&flat[..n_cam_params]);
        for (f, a) in model.appearance.iter_mut().enumerate() {
            a.log_gain = flat[n_cam_params + 2 * f].clamp(-5.0, 5.0);
            a.offset = flat[n_cam_params + 2 * f + 1];
        }
        model.optim.step += 1;
        let step = model.optim.step;
        let p = step as f64 / cfg.max_steps as f64;

        if cfg.occupancy && p >= cfg.occupancy_start() && step % cfg.occupancy_every.max(1) == 0 {
            let mp = march_params(cfg, &s, &model, p, false);
            match device.as_mut() {
                Some(d) => d.refresh_occupancy(cfg.occupancy_threshold, mp.step)?,
                None => {
                    model.occupancy = pool.install(|| {
                        refresh_occupancy(&model.field, cfg.occupancy_threshold, mp.step, &mp.c2f, mix(cfg.seed ^ step))
                    })
                }
            }
        }
        let mut val_psnr = None;
        let mut stop_early = false;
        if cfg.val_every > 0 && (step % cfg.val_every == 0 || step == cfg.max_steps) && !s.val_px.is_empty() {
            let mp = march_params(cfg, &s, &model, p, false);
            let mse = pool.install(|| pixel_mse(&model, &s.prep, &s.val_px, &mp, backend, device.as_mut()))?;
            val_psnr = Some(psnr_from_mse(mse));
            if mse < model.optim.best_val_mse * (1.0 - cfg.min_improvement) {
                model.optim.best_val_mse = mse;
                model.optim.evals_since_best = 0;
            } else if p >= cfg.c2f_end {
                model.optim.evals_since_best += 1;
                stop_early = model.optim.evals_since_best >= cfg.patience;
            }
        }
        let wall_s = start.elapsed().as_secs_f64();
        curve.push(CurvePoint { step, wall_s, loss, val_psnr });
        if step % SNAPSHOT_EVERY == 0 {
            if let Some(d) = device.as_mut() {
                d.snapshot();
            }
            snapshot = model.clone();
        }
        let checkpoint_due = cfg.checkpoint_every > 0 && step % cfg.checkpoint_every == 0;
        if let (true, Some(d)) = (checkpoint_due, &device) {
            d.download_into(&mut model)?;
        }
        let checkpoint = checkpoint_due.then_some(&model);
        let ctl = progress(&Progress { step, max_steps: cfg.max_steps, wall_s, loss, val_psnr, checkpoint });
        if ctl == Control::Stop {
            stop_reason = StopReason::Caller;
            break;
        }
        if stop_early {
            stop_reason = StopReason::EarlyStopping;
            break;
        }
        if wall_s >= cfg.time_budget_s {
            stop_reason = StopReason::TimeBudget;
            break;
        }
    }
    if let Some(d) = &device {
        d.download_into(&mut model)?;
    }
    Ok(TrainOutcome {
        rollbacks: model.optim.n_rollbacks,
        model,
        curve,
        stop_reason,
        mean_samples_per_ray: total_samples as f64 / total_rays.max(1) as f64,
        wall_s: start.elapsed().as_secs_f64(),
        backend: match &backend {
            Backend::Cpu => format!("cpu ({} threads)", pool.current_num_threads()),
            Backend::Gpu(ctx) => format!("gpu: {} ({:?})", ctx.adapter_name, ctx.device_type),
        },
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_occupancy_refresh_that_finds_nothing_keeps_every_cell() {
        // A field with no density anywhere: culling every cell would stop training for good.
        let mut grid = DenseGrid::new(9, 0);
        grid.values.chunks_exact_mut(2).for_each(|v| v.copy_from_slice(&[-20.0, 0.0]));
        let occ = refresh_occupancy(&Field::Grid(grid.clone()), 0.01, 0.05, &[], 0);
        assert_eq!(occ, Occupancy::full(8));
        // One hot vertex: its eight cells, dilated by one (a 4³ block at the corner of the box).
        grid.values[0] = 5.0;
        let occ = refresh_occupancy(&Field::Grid(grid), 0.01, 0.05, &[], 0);
        assert!((occ.fraction() - 8.0 / 512.0).abs() < 1e-9, "{}", occ.fraction());
        // The fresh network is transparent (σ = 0.01 per unit, under the threshold): all kept.
        let mlp = Mlp::new(MlpSpec { width: 16, depth: 3, skip: 1, pos_freqs: 2, dir_freqs: 1, head_width: 8 }, 3);
        let occ = refresh_occupancy(&Field::Mlp(mlp), 0.01, 0.05, &[0.0, 0.0], 9);
        assert_eq!(occ, Occupancy::full(MLP_OCCUPANCY_RES));
    }

    #[test]
    fn sweep_search_trials_freeze_their_rotations_during_the_warm_up() {
        let cfg = TrainConfig { sweep_search_deg: vec![30.0], ..TrainConfig::default() };
        let trial = trial_config(&cfg, 450);
        let input = TrainInput {
            frames: Vec::new(),
            heldout: Vec::new(),
            times: Vec::new(),
            fov_deg: None,
            pose_prior: None,
            range_prior: None,
        };
        // The trial's start is a searched one, so the warm-up applies (it once did not).
        let informed = start_is_informed(&input, &trial);
        assert!(informed);
        let n = 4;
        let cams = CameraSet::identity(CameraKind::Orthographic, n, vec![0.0, 0.3, 0.6, 1.0], 64);
        let frozen = camera_lrs(&trial, &cams, n, 1.0, 0.25, informed, false);
        assert!((0..n).all(|f| frozen[f * 6..f * 6 + 3].iter().all(|&v| v == 0.0)));
        assert!(frozen[n * 6..n * 6 + 3].iter().all(|&v| v == 0.0), "the shared sweep moved during the warm-up");
        let free = camera_lrs(&trial, &cams, n, 1.0, 0.75, informed, false);
        assert_eq!(free[0], trial.lr_camera * trial.residual_lr_factor);
        assert_eq!(free[n * 6], trial.lr_camera);
    }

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

    /// 14 frames, 4 seeds, last join at step 120: the seeds are the middle four, the others join
    /// in pairs outward at 24, 48, …, 120, the registered run stays contiguous and grows by one
    /// per side at each join, and everything is registered from `end_step` on.
    #[test]
    fn sequential_schedule_grows_outward_from_the_middle() {
        let s = RegistrationSchedule::new(14, 4, 120);
        assert_eq!(s.seeds, 5..9);
        assert_eq!(s.join_step, vec![120, 96, 72, 48, 24, 0, 0, 0, 0, 24, 48, 72, 96, 120]);
        assert_eq!(s.active(0), 5..9);
        assert_eq!(s.active(23), 5..9);
        assert_eq!(s.active(24), 4..10);
        assert_eq!(s.active(60), 3..11);
        assert_eq!(s.active(120), 0..14);
        assert_eq!(s.active(10_000), 0..14);
        // An uneven split: the longer (later) side takes the last join alone.
        let s = RegistrationSchedule::new(7, 2, 90);
        assert_eq!(s.seeds, 2..4);
        assert_eq!(s.join_step, vec![60, 30, 0, 0, 30, 60, 90]);
        assert_eq!((s.active(59), s.active(60)), (1..5, 0..6));
        // More seeds than frames: everything from the start.
        assert_eq!(RegistrationSchedule::new(3, 8, 50).active(0), 0..3);
    }
}
