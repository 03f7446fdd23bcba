//! Every hand-written backward pass of the trainer against central finite differences: compositing
//! (with transmittance and early termination), the grid's trilinear interpolation (values and
//! spatial gradient), the positional encoding under a partly open BARF window, the MLP (parameters
//! and inputs), both cameras including axis-angle and the shared sweep/focal, the gain/offset, and
//! the whole per-ray chain from camera parameters to the loss.
//!
//! Camera math is f64 and is checked to 1e-7 relative; the per-sample kernels are f32, checked with
//! a step of 1e-2..1e-3 against f64-accumulated differences and the tolerances stated per test.

use satd::train::camera::{so3_exp, Camera, CameraKind, Orthographic, Pinhole, PINHOLE_INIT_DISTANCE};
use satd::train::composite::{
    appearance_backward, apply_appearance, composite_backward, composite_forward, CompositeScratch, OutputGrad, Samples,
};
use satd::train::cpu::{grid_train_chunk, mlp_train_chunk, MarchParams, RayTask};
use satd::train::encoding::{c2f_weights, encode, encode_backward, encoded_dim};
use satd::train::field::grid::{DenseGrid, GridGradRecord, ShBasis};
use satd::train::field::mlp::{Mlp, MlpCache, MlpSpec};
use satd::train::model::{Appearance, CameraSet};
use satd::train::rng::Rng;

fn close(analytic: f64, numeric: f64, abs: f64, rel: f64) -> bool {
    (analytic - numeric).abs() <= abs + rel * numeric.abs().max(analytic.abs())
}

/// Central differences (h = 1e-2) on a spread of the network's parameters, from every layer
/// (first, skip, heads, last), against `grad`; returns how many were checked.
fn check_mlp_params(mlp: &Mlp, grad: &[f32], loss: impl Fn(&Mlp) -> f64, rel: f64, what: &str) -> usize {
    let mut checked = 0;
    for layer in &mlp.layers {
        for &off in &[layer.w, layer.w + layer.n_in * layer.n_out / 2, layer.b] {
            let h = 1e-2f32;
            let (mut plus, mut minus) = (mlp.clone(), mlp.clone());
            plus.params[off] += h;
            minus.params[off] -= h;
            let num = (loss(&plus) - loss(&minus)) / (2.0 * h as f64);
            let ana = grad[off] as f64;
            assert!(close(ana, num, 2e-4, rel), "MLP param {off} {what}: {ana} vs {num}");
            checked += 1;
        }
    }
    checked
}

#[test]
fn compositing_matches_finite_differences() {
    let mut rng = Rng::for_step(1, 0, 0);
    let n = 24;
    let sigma: Vec<f32> = (0..n).map(|k| if k % 5 == 0 { 0.0 } else { rng.next_f32() * 30.0 }).collect();
    let radiance: Vec<f32> = (0..n).map(|_| rng.next_f32()).collect();
    let delta = vec![0.02f32; n];
    let z: Vec<f32> = (0..n).map(|k| -0.5 + 0.02 * k as f32).collect();
    // Loss mixes intensity, depth and alpha so every term of the backward is exercised.
    let (wc, wd, wa) = (0.7f32, -0.3f32, 0.4f32);
    let loss = |s: &[f32], c: &[f32]| {
        let mut scratch = CompositeScratch::default();
        let o = composite_forward(s, c, &delta, &z, 1e-4, &mut scratch);
        (wc * o.intensity + wd * o.depth + wa * o.alpha) as f64
    };
    let mut scratch = CompositeScratch::default();
    let fwd = composite_forward(&sigma, &radiance, &delta, &z, 1e-4, &mut scratch);
    assert_eq!(fwd.n_used, n, "this scene must not terminate early");
    let (mut ds, mut dc) = (vec![0.0; n], vec![0.0; n]);
    let samples = Samples { sigma: &sigma, radiance: &radiance, delta: &delta, z: &z };
    composite_backward(samples, &fwd, &scratch, OutputGrad { intensity: wc, depth: wd, alpha: wa }, &mut ds, &mut dc);
    for k in 0..n {
        if sigma[k] == 0.0 {
            continue; // the σ ≥ 0 clamp has a kink at 0
        }
        let h = 1e-2f32;
        let (mut sp, mut sm) = (sigma.clone(), sigma.clone());
        sp[k] += h;
        sm[k] -= h;
        let num = (loss(&sp, &radiance) - loss(&sm, &radiance)) / (2.0 * h as f64);
        assert!(close(ds[k] as f64, num, 2e-5, 2e-3), "dσ[{k}]: {} vs {num}", ds[k]);
        // The loss is linear in c, so a large step has no truncation error and less f32 rounding.
        let h = 5e-2f32;
        let (mut cp, mut cm) = (radiance.clone(), radiance.clone());
        cp[k] += h;
        cm[k] -= h;
        let num = (loss(&sigma, &cp) - loss(&sigma, &cm)) / (2.0 * h as f64);
        assert!(close(dc[k] as f64, num, 2e-5, 2e-3), "dc[{k}]: {} vs {num}", dc[k]);
    }
}

#[test]
fn compositing_terminates_and_its_gradient_is_that_of_the_truncated_sum() {
    let n = 40;
    let sigma: Vec<f32> = (0..n).map(|k| if (10..14).contains(&k) { 200.0 } else { 1.0 }).collect();
    let radiance: Vec<f32> = (0..n).map(|k| 0.2 + 0.01 * k as f32).collect();
    let delta = vec![0.02f32; n];
    let z: Vec<f32> = (0..n).map(|k| 0.02 * k as f32).collect();
    let mut scratch = CompositeScratch::default();
    let fwd = composite_forward(&sigma, &radiance, &delta, &z, 1e-4, &mut scratch);
    // Optical depth 4·200·0.02 = 16 > ln 1e4 ≈ 9.2: terminates inside the slab, before sample 14.
    assert!(fwd.n_used < 14 && fwd.n_used > 10, "n_used = {}", fwd.n_used);
    assert!(fwd.alpha > 0.9999 && fwd.alpha <= 1.0);
    // Transmittance from the optical-depth sum stays exact where a product of (1 − α) would
    // accumulate rounding: compare with the closed form.
    let od: f64 = (0..fwd.n_used).map(|k| sigma[k] as f64 * 0.02).sum();
    assert!((1.0 - fwd.alpha as f64 - (-od).exp()).abs() < 1e-7);
    let (mut ds, mut dc) = (vec![9.0; n], vec![9.0; n]);
    let samples = Samples { sigma: &sigma, radiance: &radiance, delta: &delta, z: &z };
    composite_backward(
        samples,
        &fwd,
        &scratch,
        OutputGrad { intensity: 1.0, depth: 0.0, alpha: 0.0 },
        &mut ds,
        &mut dc,
    );
    for k in fwd.n_used..n {
        assert_eq!((ds[k], dc[k]), (0.0, 0.0));
    }
    for k in 0..fwd.n_used - 1 {
        let h = if sigma[k] > 100.0 { 0.5 } else { 1e-2 };
        let f = |dv: f32| {
            let mut s = sigma.clone();
            s[k] += dv;
            let mut sc = CompositeScratch::default();
            composite_forward(&s, &radiance, &delta, &z, 1e-4, &mut sc).intensity as f64
        };
        let num = (f(h) - f(-h)) / (2.0 * h as f64);
        assert!(close(ds[k] as f64, num, 1e-5, 1e-2), "dσ[{k}]: {} vs {num}", ds[k]);
    }
}

fn test_grid(res: usize, sh_degree: usize, seed: u64) -> DenseGrid {
    let mut g = DenseGrid::new(res, sh_degree);
    let mut rng = Rng::for_step(seed, 0, 0);
    for v in g.values.iter_mut() {
        *v = rng.next_f32() * 4.0 - 2.0;
    }
    g
}

/// Field values, their spatial gradient and the vertex gradient the trainer scatters, against
/// central differences, for the view-independent grid and for view-dependent radiance of degree 1
/// and 2 (whose direction gradient is checked too).
#[test]
fn grid_interpolation_matches_finite_differences() {
    for sh_degree in 0..=2 {
        let grid = test_grid(6, sh_degree, 3);
        let x = [0.13f32, -0.41, 0.27];
        let dir = [0.3f32, -0.2, 0.93];
        let (w_sigma, w_rad) = (0.6f64, -1.3f64);
        let loss = |g: &DenseGrid, x: [f32; 3], d: [f32; 3]| {
            let (_, e) = g.eval(x, &ShBasis::at(d)).unwrap();
            w_sigma * e.sigma as f64 + w_rad * e.radiance as f64
        };
        let (loc, e) = grid.eval(x, &ShBasis::at(dir)).unwrap();
        // Spatial gradient (used for camera gradients).
        for a in 0..3 {
            let h = 1e-3f32;
            let (mut xp, mut xm) = (x, x);
            xp[a] += h;
            xm[a] -= h;
            let num = (loss(&grid, xp, dir) - loss(&grid, xm, dir)) / (2.0 * h as f64);
            let ana = w_sigma * e.d_sigma_dx[a] as f64 + w_rad * e.d_radiance_dx[a] as f64;
            assert!(close(ana, num, 1e-3, 2e-3), "degree {sh_degree} d/dx[{a}]: {ana} vs {num}");
        }
        // The radiance's turn with the view direction, along directions on the sphere (the
        // caller projects the unconstrained gradient onto it).
        let nd = {
            let n = (dir[0] * dir[0] + dir[1] * dir[1] + dir[2] * dir[2]).sqrt();
            [dir[0] / n, dir[1] / n, dir[2] / n]
        };
        for t in [[1.0f32, 0.0, 0.0], [0.0, 1.0, 0.0]] {
            // A tangent at nd: t minus its component along nd.
            let k = t[0] * nd[0] + t[1] * nd[1] + t[2] * nd[2];
            let tan = [t[0] - k * nd[0], t[1] - k * nd[1], t[2] - k * nd[2]];
            let h = 1e-3f32;
            let dp = [nd[0] + h * tan[0], nd[1] + h * tan[1], nd[2] + h * tan[2]];
            let dm = [nd[0] - h * tan[0], nd[1] - h * tan[1], nd[2] - h * tan[2]];
            let num = (loss(&grid, x, dp) - loss(&grid, x, dm)) / (2.0 * h as f64);
            let ana: f64 = (0..3).map(|a| w_rad * (e.d_radiance_draw * e.d_pre_ddir[a]) as f64 * tan[a] as f64).sum();
            assert!(close(ana, num, 1e-3, 3e-3), "degree {sh_degree} d/ddir: {ana} vs {num}");
        }
        // Vertex values through the record + scatter path the trainer uses.
        let rec =
            GridGradRecord { loc, d_raw: [(w_sigma as f32) * e.d_sigma_draw, (w_rad as f32) * e.d_radiance_draw], dir };
        let nc = grid.channels;
        let mut grad = vec![0.0f32; nc * grid.n_vertices()];
        let mut touched = Vec::new();
        grid.scatter(&rec, &mut grad, |v| touched.push(v));
        assert_eq!(touched.len(), 8);
        for &v in &touched {
            for ch in 0..nc {
                let h = 1e-2f32;
                let (mut gp, mut gm) = (grid.clone(), grid.clone());
                gp.vertex_mut(v as usize)[ch] += h;
                gm.vertex_mut(v as usize)[ch] -= h;
                let num = (loss(&gp, x, dir) - loss(&gm, x, dir)) / (2.0 * h as f64);
                let ana = grad[nc * v as usize + ch] as f64;
                assert!(close(ana, num, 1e-3, 2e-3), "degree {sh_degree} vertex {v} ch {ch}: {ana} vs {num}");
            }
        }
    }
}

#[test]
fn positional_encoding_with_c2f_window_matches_finite_differences() {
    let l = 6;
    // Progress 0.3 of a 0.1..0.5 window: α = 3, so frequencies 0..2 are open, 3 is at the edge.
    let w = c2f_weights(l, 0.3, 0.1, 0.5);
    assert!((w[0] - 1.0).abs() < 1e-6 && (w[2] - 1.0).abs() < 1e-6 && w[3] == 0.0 && w[5] == 0.0);
    let w = c2f_weights(l, 0.35, 0.1, 0.5); // α = 3.75: frequency 3 partly open
    assert!(w[3] > 0.5 && w[3] < 1.0);
    let d = encoded_dim(l);
    let mut rng = Rng::for_step(5, 0, 0);
    let r: Vec<f32> = (0..d).map(|_| rng.next_f32() - 0.5).collect();
    let x = [0.31f32, -0.12, 0.77];
    let loss = |x: [f32; 3]| {
        let mut out = vec![0.0; d];
        encode(x, &w, &mut out);
        out.iter().zip(&r).map(|(a, b)| (*a as f64) * (*b as f64)).sum::<f64>()
    };
    let dx = encode_backward(x, &w, &r);
    for a in 0..3 {
        let h = 1e-3f32;
        let (mut xp, mut xm) = (x, x);
        xp[a] += h;
        xm[a] -= h;
        let num = (loss(xp) - loss(xm)) / (2.0 * h as f64);
        assert!(close(dx[a] as f64, num, 2e-3, 5e-3), "dx[{a}]: {} vs {num}", dx[a]);
    }
}

#[test]
fn mlp_backward_matches_finite_differences() {
    let spec = MlpSpec { width: 16, depth: 4, skip: 2, pos_freqs: 3, dir_freqs: 2, head_width: 8 };
    let mlp = Mlp::new(spec, 11);
    let c2f = c2f_weights(3, 0.4, 0.1, 0.5);
    let pos = vec![[0.1f32, 0.2, -0.3], [-0.5, 0.05, 0.4], [0.33, -0.21, 0.08]];
    let dirs = vec![[0.0f32, 0.6, 0.8], [0.6, 0.0, 0.8], [0.0, 0.0, 1.0]];
    let (ws, wc) = ([0.02f32, -0.01, 0.03], [0.7f32, -0.4, 0.5]);
    let loss = |m: &Mlp, p: &[[f32; 3]], d: &[[f32; 3]]| {
        let mut cache = MlpCache::default();
        let (s, c) = m.forward(p, d, &c2f, &mut cache);
        (0..3).map(|i| ws[i] as f64 * s[i] as f64 + wc[i] as f64 * c[i] as f64).sum::<f64>()
    };
    let mut cache = MlpCache::default();
    mlp.forward(&pos, &dirs, &c2f, &mut cache);
    let mut grad = vec![0.0f32; mlp.n_params()];
    let (dx, dd) = mlp.backward(&cache, &c2f, &ws, &wc, &mut grad);
    // The frozen-network path (held-out pose fits) skips the weight products only: same ∂x, ∂dir.
    assert_eq!(mlp.backward_inputs(&cache, &c2f, &ws, &wc), (dx.clone(), dd.clone()));
    let checked = check_mlp_params(&mlp, &grad, |m| loss(m, &pos, &dirs), 1e-2, "alone");
    assert_eq!(checked, 3 * mlp.layers.len());
    for i in 0..3 {
        for a in 0..3 {
            let h = 1e-3f32;
            let (mut pp, mut pm) = (pos.clone(), pos.clone());
            pp[i][a] += h;
            pm[i][a] -= h;
            let num = (loss(&mlp, &pp, &dirs) - loss(&mlp, &pm, &dirs)) / (2.0 * h as f64);
            assert!(close(dx[i][a] as f64, num, 5e-4, 1e-2), "dx[{i}][{a}]: {} vs {num}", dx[i][a]);
            let (mut dp, mut dm) = (dirs.clone(), dirs.clone());
            dp[i][a] += h;
            dm[i][a] -= h;
            let num = (loss(&mlp, &pos, &dp) - loss(&mlp, &pos, &dm)) / (2.0 * h as f64);
            assert!(close(dd[i][a] as f64, num, 5e-4, 1e-2), "ddir[{i}][{a}]: {} vs {num}", dd[i][a]);
        }
    }
}

/// L = g_o·o + g_d·d of the ray through (u, v): checks `ray_backward` for every camera parameter.
fn check_camera(
    cam: Camera,
    perturb: impl Fn(&Camera, usize, f64) -> Camera,
    n_params: usize,
    pick: impl Fn(&satd::train::camera::CameraGrad, usize) -> f64,
) {
    let (w, h) = (40, 30);
    let (go, gd) = ([0.3, -0.7, 0.2], [-0.4, 0.1, 0.9]);
    for &(u, v) in &[(3.0, 4.0), (25.0, 17.0), (39.0, 0.0)] {
        let loss = |c: &Camera| {
            let r = c.ray(u, v, w, h);
            (0..3).map(|a| go[a] * r.o[a] + gd[a] * r.d[a]).sum::<f64>()
        };
        let g = cam.ray_backward(u, v, w, h, go, gd);
        for p in 0..n_params {
            let e = 1e-6;
            let num = (loss(&perturb(&cam, p, e)) - loss(&perturb(&cam, p, -e))) / (2.0 * e);
            let ana = pick(&g, p);
            assert!(close(ana, num, 1e-8, 1e-6), "param {p} at ({u},{v}): {ana} vs {num}");
        }
    }
}

#[test]
fn orthographic_camera_backward_matches_finite_differences() {
    let cam = Camera::Orthographic(Orthographic { rot: [0.3, -0.2, 0.5], offset: [0.05, -0.1], log_scale: 0.2 });
    check_camera(
        cam,
        |c, p, e| {
            let Camera::Orthographic(mut o) = *c else { unreachable!() };
            match p {
                0..=2 => o.rot[p] += e,
                3 | 4 => o.offset[p - 3] += e,
                _ => o.log_scale += e,
            }
            Camera::Orthographic(o)
        },
        6,
        |g, p| match p {
            0..=2 => g.rot[p],
            3 | 4 => g.trans[p - 3],
            _ => g.scale,
        },
    );
    // Near-identity rotations use the series branch of the Jacobian.
    let cam = Camera::Orthographic(Orthographic { rot: [1e-6, -2e-6, 0.0], offset: [0.0, 0.0], log_scale: 0.0 });
    check_camera(
        cam,
        |c, p, e| {
            let Camera::Orthographic(mut o) = *c else { unreachable!() };
            o.rot[p] += e;
            Camera::Orthographic(o)
        },
        3,
        |g, p| g.rot[p],
    );
}

#[test]
fn pinhole_camera_backward_matches_finite_differences() {
    let cam = Camera::Pinhole(Pinhole { rot: [-0.1, 0.4, 0.2], trans: [0.1, 0.2, -0.3], focal_px: 37.0 });
    check_camera(
        cam,
        |c, p, e| {
            let Camera::Pinhole(mut o) = *c else { unreachable!() };
            match p {
                0..=2 => o.rot[p] += e,
                3..=5 => o.trans[p - 3] += e,
                _ => o.focal_px += e * 100.0,
            }
            Camera::Pinhole(o)
        },
        7,
        |g, p| match p {
            0..=2 => g.rot[p],
            3..=5 => g.trans[p - 3],
            _ => g.scale * 100.0,
        },
    );
}

#[test]
fn camera_set_chains_through_sweep_and_shared_focal() {
    for kind in [CameraKind::Orthographic, CameraKind::Pinhole] {
        let mut set = CameraSet::identity(kind, 3, vec![-0.5, 0.1, 0.5], 40);
        set.per_frame[1] = [0.1, -0.2, 0.05, 0.02, -0.03, 0.1];
        set.sweep = [0.2, 0.3, -0.1];
        set.focal_a = 1.1;
        let (go, gd) = ([0.3, -0.7, 0.2], [-0.4, 0.1, 0.9]);
        let loss = |s: &CameraSet| {
            let r = s.camera(1).ray(12.0, 9.0, 40, 30);
            (0..3).map(|a| go[a] * r.o[a] + gd[a] * r.d[a]).sum::<f64>()
        };
        let g = set.camera(1).ray_backward(12.0, 9.0, 40, 30, go, gd);
        let mut flat_grad = vec![0.0; set.n_params()];
        set.accumulate_grad(1, &g, &mut flat_grad);
        let mut flat = Vec::new();
        set.pack(&mut flat);
        for p in 0..flat.len() {
            let e = 1e-6;
            let (mut sp, mut sm) = (set.clone(), set.clone());
            let (mut fp, mut fm) = (flat.clone(), flat.clone());
            fp[p] += e;
            fm[p] -= e;
            sp.unpack(&fp);
            sm.unpack(&fm);
            let num = (loss(&sp) - loss(&sm)) / (2.0 * e);
            assert!(close(flat_grad[p], num, 1e-8, 1e-6), "{kind:?} flat param {p}: {} vs {num}", flat_grad[p]);
        }
    }
}

#[test]
fn appearance_backward_matches_finite_differences() {
    let (c, lg, off, d) = (0.37f32, 0.2f32, -0.05f32, 1.7f32);
    let (dc, dlg, doff) = appearance_backward(c, lg, d);
    let h = 1e-3f32;
    let f = |c: f32, lg: f32, off: f32| d as f64 * apply_appearance(c, lg, off) as f64;
    assert!(close(dc as f64, (f(c + h, lg, off) - f(c - h, lg, off)) / (2.0 * h as f64), 1e-4, 1e-3));
    assert!(close(dlg as f64, (f(c, lg + h, off) - f(c, lg - h, off)) / (2.0 * h as f64), 1e-4, 1e-3));
    assert!(close(doff as f64, (f(c, lg, off + h) - f(c, lg, off - h)) / (2.0 * h as f64), 1e-4, 1e-3));
}

/// A smooth blob well inside the box, so no sample near the box faces matters (the lattice is fixed
/// per ray, but which samples fall inside the box is not).
/// With `sh_degree` > 0 the view coefficients vary smoothly too, so the radiance turns with the
/// view direction everywhere on the blob.
fn blob_grid(res: usize, sh_degree: usize) -> DenseGrid {
    let mut g = DenseGrid::new(res, sh_degree);
    for v in 0..g.n_vertices() {
        let x = g.vertex_position(v);
        let r2 = x[0] * x[0] + 2.0 * x[1] * x[1] + 1.5 * x[2] * x[2];
        let vals = g.vertex_mut(v);
        vals[0] = 3.0 - 20.0 * r2;
        vals[1] = 2.0 * x[0] - x[1] + 0.5 * x[2];
        for (j, k) in vals[2..].iter_mut().enumerate() {
            *k = 0.8 * ((j as f32 + 1.0) * x[0] - 0.5 * x[1] + 0.3 * j as f32).sin();
        }
    }
    g
}

#[test]
fn whole_ray_chain_camera_gradient_matches_finite_differences() {
    let (w, h) = (32, 32);
    // Frame 0's residuals weigh 3×, its sky threshold 0.2 (the per-frame loss terms).
    let mp = MarchParams {
        step: 0.01,
        t_min: 1e-4,
        width: w,
        height: h,
        c2f: Vec::new(),
        camera_grads: true,
        field_grads: true,
        bg_alpha_weight: 0.3,
        bg_threshold: 0.05,
        opacity_weight: 0.2,
        frame_weight: vec![3.0],
        sky_below: vec![0.2],
    };
    let tasks: Vec<RayTask> = [(14u32, 15u32, 0.4f32), (18, 12, 0.1), (16, 19, 0.7)]
        .iter()
        .map(|&(u, v, t)| RayTask { frame: 0, u, v, target: t, jitter: 0.37 })
        .collect();
    let app = [Appearance { log_gain: 0.1, offset: 0.02 }];
    // The grid's camera chain, orthographic, with and without view-dependent radiance (its
    // direction gradient enters through the rotation).
    for sh_degree in [0, 2] {
        let grid = blob_grid(24, sh_degree);
        let base = Orthographic { rot: [0.2, -0.3, 0.1], offset: [0.02, -0.01], log_scale: 0.1 };
        let loss =
            |o: Orthographic| grid_train_chunk(&grid, None, &[Camera::Orthographic(o)], &app, &tasks, &mp, 1.0).total();
        let out = grid_train_chunk(&grid, None, &[Camera::Orthographic(base)], &app, &tasks, &mp, 1.0);
        let mut g = [0.0f64; 6];
        for r in &out.cam {
            for a in 0..3 {
                g[a] += r.grad.rot[a];
            }
            g[3] += r.grad.trans[0];
            g[4] += r.grad.trans[1];
            g[5] += r.grad.scale;
        }
        for p in 0..6 {
            let e = 2e-3;
            let bump = |s: f64| {
                let mut o = base;
                match p {
                    0..=2 => o.rot[p] += s,
                    3 | 4 => o.offset[p - 3] += s,
                    _ => o.log_scale += s,
                }
                o
            };
            let num = (loss(bump(e)) - loss(bump(-e))) / (2.0 * e);
            assert!(close(g[p], num, 2e-3, 3e-2), "degree {sh_degree} camera param {p}: {} vs {num}", g[p]);
        }
        // The pinhole's per-pixel directions through the view-dependent radiance. Without early
        // termination: the blob is opaque, and a ray ending one sample sooner or later under a ±h
        // bump is a jump in the loss central differences would read as a slope.
        let mp = MarchParams { t_min: 0.0, ..mp.clone() };
        let pin = Pinhole { rot: [0.05, -0.1, 0.02], trans: [0.02, 0.0, 0.1], focal_px: 30.0 };
        let loss = |o: Pinhole| grid_train_chunk(&grid, None, &[Camera::Pinhole(o)], &app, &tasks, &mp, 1.0).total();
        let out = grid_train_chunk(&grid, None, &[Camera::Pinhole(pin)], &app, &tasks, &mp, 1.0);
        let mut g = [0.0f64; 6];
        for r in &out.cam {
            for a in 0..3 {
                g[a] += r.grad.rot[a];
                g[3 + a] += r.grad.trans[a];
            }
        }
        for p in 0..5 {
            let e = 1e-3;
            let bump = |s: f64| {
                let mut o = pin;
                if p < 3 {
                    o.rot[p] += s
                } else {
                    o.trans[p - 3] += s
                }
                o
            };
            let num = (loss(bump(e)) - loss(bump(-e))) / (2.0 * e);
            assert!(close(g[p], num, 2e-3, 3e-2), "degree {sh_degree} pinhole param {p}: {} vs {num}", g[p]);
        }
    }
    // The same chain through the MLP field (pinhole camera, view-dependent radiance).
    let spec = MlpSpec { width: 16, depth: 3, skip: 1, pos_freqs: 2, dir_freqs: 1, head_width: 8 };
    let mut mlp = Mlp::new(spec, 5);
    // A live density: at this seed's initial density-head bias every sample's ReLU is off, which
    // would make the checks below compare zeros.
    let density_bias = mlp.layers[spec.depth].b;
    mlp.params[density_bias] = 0.3;
    let mut mp = mp.clone();
    mp.c2f = vec![1.0, 1.0];
    mp.step = 0.02;
    // No early termination here: the network's rays turn opaque, and a ray ending one sample
    // sooner or later under a ±h bump makes a jump of up to t_min in the loss, which central
    // differences read as a slope of t_min / 2h (0.05 at h = 1e-3).
    mp.t_min = 0.0;
    // The camera centre at (0.02, 0, 0.1 + D), off the orbit its rotation implies: rays that
    // cross this network's ReLU kinks nowhere near a ±1e-2 bump of its parameters.
    let rot = [0.05, -0.1, 0.02];
    let r = so3_exp(rot);
    let d = PINHOLE_INIT_DISTANCE;
    let trans = [0.02 - r[0][2] * d, -r[1][2] * d, 0.1 + d - r[2][2] * d];
    let base = Pinhole { rot, trans, focal_px: 30.0 };
    let loss = |o: Pinhole| mlp_train_chunk(&mlp, None, &[Camera::Pinhole(o)], &app, &tasks, &mp, 1.0).total();
    let out = mlp_train_chunk(&mlp, None, &[Camera::Pinhole(base)], &app, &tasks, &mp, 1.0);
    let mut g = [0.0f64; 6];
    for r in &out.cam {
        for a in 0..3 {
            g[a] += r.grad.rot[a];
            g[3 + a] += r.grad.trans[a];
        }
    }
    // Not the translation along the line of sight: this network has density right up to the box
    // faces, so moving the camera along its axis moves samples across the box boundary, and each
    // sample entering or leaving is a jump central differences cannot see past.
    for p in 0..5 {
        let e = 1e-3;
        let bump = |s: f64| {
            let mut o = base;
            if p < 3 {
                o.rot[p] += s
            } else {
                o.trans[p - 3] += s
            }
            o
        };
        let num = (loss(bump(e)) - loss(bump(-e))) / (2.0 * e);
        assert!(close(g[p], num, 2e-3, 3e-2), "pinhole param {p}: {} vs {num}", g[p]);
    }
    // And the network's own parameters through the whole chain (compositing, appearance, prior).
    let cam = [Camera::Pinhole(base)];
    let field_loss = |m: &Mlp| mlp_train_chunk(m, None, &cam, &app, &tasks, &mp, 1.0).total();
    check_mlp_params(&mlp, &out.mlp_grad, field_loss, 3e-2, "through the chain");
    let _ = so3_exp([0.0; 3]);
}
