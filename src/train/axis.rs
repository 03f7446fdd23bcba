//! The sweep's axis, estimated from the frames themselves before any trial runs.
//!
//! An orthographic camera turning about an axis `a` in the image plane moves every point of the
//! object along the perpendicular direction `b` only, by an amount that depends on the point's
//! depth: nothing moves along `a` (the same fact that makes the projection onto the tilt axis a
//! common line in single-axis tomography). So between two frames of the pass, the change of the
//! image is explained by its gradient along `b` times a smooth depth-dependent motion field, plus
//! a global shift (tracking drift left after centring) and a brightness change, and by nothing
//! that moves along `a`. For each candidate direction the estimate fits exactly that model, by
//! least squares, to pairs of frames a few apart in time, and keeps the direction that leaves the
//! least unexplained. Glints and other changes of appearance are left unexplained at every
//! direction alike, so they flatten the score without biasing it. The frames are compared as
//! square roots of their intensities, which keeps a glint frame from drowning the geometry of the
//! rest, and each pair's score is normalised before the pairs are summed, so every pair counts.
//!
//! The estimate fixes the axis only up to its sense (a start and its mirror score alike) and says
//! nothing about the sweep's size (a smaller turn of a deeper object moves the image the same:
//! the bas-relief ambiguity). Both are left to the search's trials.

use rayon::prelude::*;

use crate::preprocess::gaussian::gaussian_blur;

/// Frames this far apart in time are compared: near neighbours barely move, and far ones change
/// appearance (glints, shading) more than they move. 2 and 4 gave the same axes on the Mitsuba
/// passes; 4 separates the directions more.
pub const FRAME_GAP: usize = 4;

/// Candidate directions are this far apart (degrees, over a half turn); the best is then refined
/// by a parabola through its neighbours.
const ANGLE_STEP_DEG: f64 = 3.0;

/// Blur (pixels at the training resolution) before the gradients are taken: the frames are noisy,
/// and a gradient of noise explains noise at every direction.
const BLUR_SIGMA: f64 = 1.0;

/// Columns of the motion model: shift along `a`, brightness, and the motion along `b` as a
/// quadratic in the image coordinates (a depth map that is smooth over the object). A turn of the
/// image about the line of sight (an alt-az mount's field rotation) is not in it: with a turn
/// column, a wrong direction explains a flat object's motion as well as the right one (9 of the
/// 11 Mitsuba passes' estimates then fell 17-68° off), and
/// without one the simulator's reference pass, which rolls 4.5° while it turns 30°, is estimated
/// 26° off. Hence the search tries the four fixed axes beside the estimate (`SearchAxes::Both`).
const N_COLS: usize = 8;

/// The in-plane axis the frames turn about.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize)]
pub struct AxisEstimate {
    /// Direction of the axis in the image, radians in [0, π): 0 along the image's x (columns), π/2
    /// along its y (rows, downwards). A camera rotation vector (cos θ, sin θ, 0) turns about it.
    pub angle_rad: f64,
    /// Worst over best summed score: 1 means the frames could not tell directions apart.
    pub contrast: f64,
    /// Frame pairs that entered the score.
    pub pairs: usize,
}

/// Estimates the sweep axis from `frames` (pixels row-major, `width` × `height`, in time order,
/// with their validity masks). `None` when fewer than two frames, or no pair of them, carry
/// signal.
pub fn estimate_sweep_axis(frames: &[&[f32]], valid: &[&[bool]], width: usize, height: usize) -> Option<AxisEstimate> {
    let n = frames.len();
    if n < 2 || width < 8 || height < 8 {
        return None;
    }
    let gap = FRAME_GAP.min(n - 1);
    let smoothed: Vec<Vec<f32>> = frames
        .par_iter()
        .zip(valid.par_iter())
        .map(|(px, ok)| {
            let root: Vec<f32> =
                px.iter().zip(ok.iter()).map(|(&p, &v)| if v && p > 0.0 { p.sqrt() } else { 0.0 }).collect();
            gaussian_blur(&root, width, height, BLUR_SIGMA)
        })
        .collect();
    let angles: Vec<f64> =
        (0..(180.0 / ANGLE_STEP_DEG).round() as usize).map(|k| (k as f64 * ANGLE_STEP_DEG).to_radians()).collect();
    let per_pair: Vec<Vec<f64>> = (0..n - gap)
        .into_par_iter()
        .filter_map(|i| {
            let both_valid = |p: usize| valid[i][p] && valid[i + gap][p];
            pair_residuals(&smoothed[i], &smoothed[i + gap], &both_valid, width, height, &angles)
        })
        .collect();
    if per_pair.is_empty() {
        return None;
    }
    let mut total = vec![0.0; angles.len()];
    for rss in &per_pair {
        let mean = rss.iter().sum::<f64>() / rss.len() as f64;
        for (t, r) in total.iter_mut().zip(rss) {
            *t += r / mean;
        }
    }
    let (best, &min) = total.iter().enumerate().min_by(|a, b| a.1.total_cmp(b.1))?;
    let max = total.iter().copied().fold(f64::MIN, f64::max);
    if !(min > 0.0) || !max.is_finite() {
        return None;
    }
    // The scores are periodic over the half turn: the parabola takes its neighbours round the end.
    let k = angles.len();
    let (lo, mid, hi) = (total[(best + k - 1) % k], total[best], total[(best + 1) % k]);
    let curvature = lo - 2.0 * mid + hi;
    let shift = if curvature > 0.0 { (0.5 * (lo - hi) / curvature).clamp(-0.5, 0.5) } else { 0.0 };
    let angle = (angles[best] + shift * ANGLE_STEP_DEG.to_radians()).rem_euclid(std::f64::consts::PI);
    Some(AxisEstimate { angle_rad: angle, contrast: max / min, pairs: per_pair.len() })
}

/// For one pair of smoothed frames, the residual sum of squares of the motion model at each of
/// `angles`, or `None` when the pair carries no signal.
fn pair_residuals(
    a: &[f32],
    b: &[f32],
    both_valid: &dyn Fn(usize) -> bool,
    w: usize,
    h: usize,
    angles: &[f64],
) -> Option<Vec<f64>> {
    let total: f64 = a.iter().chain(b).map(|&v| v as f64).sum();
    if !(total > 0.0) || !total.is_finite() {
        return None;
    }
    let inv = 1.0 / total;
    let mean: Vec<f64> = a.iter().zip(b).map(|(&x, &y)| 0.5 * (x as f64 + y as f64) * inv).collect();
    // Per interior pixel whose 4-neighbourhood is valid in both frames: the central-difference
    // gradients of the pair's mean, the mean itself, the difference, and the coordinates.
    struct Px {
        gx: f64,
        gy: f64,
        m: f64,
        d: f64,
        x: f64,
        y: f64,
    }
    let mut pixels = Vec::new();
    let (hw, hh) = (0.5 * w as f64, 0.5 * h as f64);
    for v in 1..h - 1 {
        for u in 1..w - 1 {
            let p = v * w + u;
            if ![p, p - 1, p + 1, p - w, p + w].iter().all(|&q| both_valid(q)) {
                continue;
            }
            pixels.push(Px {
                gx: 0.5 * (mean[p + 1] - mean[p - 1]),
                gy: 0.5 * (mean[p + w] - mean[p - w]),
                m: mean[p],
                d: (b[p] as f64 - a[p] as f64) * inv,
                x: (u as f64 + 0.5 - hw) / hw,
                y: (v as f64 + 0.5 - hh) / hh,
            });
        }
    }
    let dd: f64 = pixels.iter().map(|p| p.d * p.d).sum();
    if pixels.len() < 4 * N_COLS || !(dd > 0.0) {
        return None;
    }
    let rss = angles
        .iter()
        .map(|&theta| {
            let (s, c) = theta.sin_cos();
            let mut gram = [[0.0f64; N_COLS]; N_COLS];
            let mut rhs = [0.0f64; N_COLS];
            for p in &pixels {
                let ga = c * p.gx + s * p.gy;
                let gb = -s * p.gx + c * p.gy;
                let row = [ga, p.m, gb, p.x * gb, p.y * gb, p.x * p.x * gb, p.x * p.y * gb, p.y * p.y * gb];
                for i in 0..N_COLS {
                    rhs[i] += row[i] * p.d;
                    for j in 0..=i {
                        gram[i][j] += row[i] * row[j];
                    }
                }
            }
            for i in 0..N_COLS {
                for j in 0..i {
                    gram[j][i] = gram[i][j];
                }
            }
            // Explained energy rᵀ G⁻¹ r; the ridge keeps an empty column (a flat pair) harmless.
            let explained = solve_spd(gram, rhs).map(|x| x.iter().zip(&rhs).map(|(a, b)| a * b).sum::<f64>());
            (dd - explained.unwrap_or(0.0)).max(0.0)
        })
        .collect();
    Some(rss)
}

/// Solves G x = r for a symmetric positive semi-definite G by Cholesky, with a ridge of 1e-9 of
/// its mean diagonal; `None` when G is empty or not positive.
fn solve_spd(mut g: [[f64; N_COLS]; N_COLS], r: [f64; N_COLS]) -> Option<[f64; N_COLS]> {
    let trace: f64 = (0..N_COLS).map(|i| g[i][i]).sum();
    if !(trace > 0.0) {
        return None;
    }
    let ridge = 1e-9 * trace / N_COLS as f64;
    for (i, row) in g.iter_mut().enumerate() {
        row[i] += ridge;
    }
    let mut l = [[0.0f64; N_COLS]; N_COLS];
    for i in 0..N_COLS {
        for j in 0..=i {
            let s = g[i][j] - (0..j).map(|k| l[i][k] * l[j][k]).sum::<f64>();
            if i == j {
                if !(s > 0.0) {
                    return None;
                }
                l[i][i] = s.sqrt();
            } else {
                l[i][j] = s / l[j][j];
            }
        }
    }
    let mut y = [0.0; N_COLS];
    for i in 0..N_COLS {
        y[i] = (r[i] - (0..i).map(|k| l[i][k] * y[k]).sum::<f64>()) / l[i][i];
    }
    let mut x = [0.0; N_COLS];
    for i in (0..N_COLS).rev() {
        x[i] = (y[i] - (i + 1..N_COLS).map(|k| l[k][i] * x[k]).sum::<f64>()) / l[i][i];
    }
    Some(x)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::train::camera::{so3_exp, Camera, CameraKind};

    /// Frames of Gaussian blobs on a smooth curved surface, seen by satd's own orthographic camera as it turns
    /// `sweep_deg` about the in-plane axis at `axis_deg`, with a small drift and, in some frames,
    /// one blob flaring 30× (a glint).
    fn turning_blobs(axis_deg: f64, sweep_deg: f64, n: usize, size: usize) -> Vec<Vec<f32>> {
        let mut seed = 12345u64;
        let mut next = || {
            seed = seed.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            ((seed >> 11) as f64 / (1u64 << 53) as f64) * 2.0 - 1.0
        };
        // Blobs on a smooth curved surface (a satellite's faces are smooth in depth), well apart.
        let points: Vec<([f64; 3], f64)> = (0..16)
            .map(|_| {
                let (x, y) = (0.5 * next(), 0.5 * next());
                ([x, y, 0.5 * x - 0.4 * y + 0.6 * x * y], 0.5 + 0.5 * next().abs())
            })
            .collect();
        let (sa, ca) = axis_deg.to_radians().sin_cos();
        (0..n)
            .map(|i| {
                let t = i as f64 / (n - 1) as f64 - 0.5;
                let angle = (sweep_deg * t).to_radians();
                let cam = match Camera::identity(CameraKind::Orthographic, size) {
                    Camera::Orthographic(mut c) => {
                        c.rot = [angle * ca, angle * sa, 0.0];
                        c.offset = [0.02 * (i as f64 * 0.7).sin(), 0.02 * (i as f64 * 0.4).cos()];
                        c
                    }
                    Camera::Pinhole(_) => unreachable!("asked for an orthographic camera"),
                };
                let r = so3_exp(cam.rot);
                let mut img = vec![0.0f32; size * size];
                for (k, (p, bright)) in points.iter().enumerate() {
                    // Camera coordinates of the point: R p, then the image point q = (x, y) + offset.
                    let x = r[0][0] * p[0] + r[0][1] * p[1] + r[0][2] * p[2] + cam.offset[0];
                    let y = r[1][0] * p[0] + r[1][1] * p[1] + r[1][2] * p[2] + cam.offset[1];
                    let half = 0.5 * size as f64;
                    let (pu, pv) = (x * half + half - 0.5, y * half + half - 0.5);
                    let glint = if k == 3 && i % 7 == 2 { 30.0 } else { 1.0 };
                    for v in 0..size {
                        for u in 0..size {
                            let d2 = (u as f64 - pu).powi(2) + (v as f64 - pv).powi(2);
                            img[v * size + u] += (bright * glint * (-d2 / 8.0).exp()) as f32;
                        }
                    }
                }
                img
            })
            .collect()
    }

    fn angle_error_deg(est: f64, truth_deg: f64) -> f64 {
        let d = (est.to_degrees() - truth_deg).rem_euclid(180.0);
        d.min(180.0 - d)
    }

    #[test]
    fn finds_the_axis_a_turning_object_moves_perpendicular_to() {
        for axis_deg in [0.0, 37.0, 90.0, 128.0] {
            let frames = turning_blobs(axis_deg, 30.0, 24, 64);
            let refs: Vec<&[f32]> = frames.iter().map(|f| f.as_slice()).collect();
            let ok = vec![true; 64 * 64];
            let valid: Vec<&[bool]> = frames.iter().map(|_| ok.as_slice()).collect();
            let est = estimate_sweep_axis(&refs, &valid, 64, 64).expect("an estimate");
            let err = angle_error_deg(est.angle_rad, axis_deg);
            assert!(err < 3.0, "axis {axis_deg}°: estimated {:.1}°", est.angle_rad.to_degrees());
            assert!(est.contrast > 2.0, "axis {axis_deg}°: contrast {:.3}", est.contrast);
            assert_eq!(est.pairs, 24 - FRAME_GAP);
        }
    }

    #[test]
    fn blank_frames_give_no_estimate() {
        let blank = vec![0.0f32; 32 * 32];
        let ok = vec![true; 32 * 32];
        let refs: Vec<&[f32]> = (0..10).map(|_| blank.as_slice()).collect();
        let valid: Vec<&[bool]> = (0..10).map(|_| ok.as_slice()).collect();
        assert_eq!(estimate_sweep_axis(&refs, &valid, 32, 32), None);
        assert_eq!(estimate_sweep_axis(&refs[..1], &valid[..1], 32, 32), None);
    }
}
