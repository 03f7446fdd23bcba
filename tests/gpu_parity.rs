//! The GPU backend against its CPU twin, the reference: every kernel on sizes that cross workgroup
//! edges (64 invocations; frames of 37×29 pixels, grids of 13³ vertices, 3219-ray batches), with
//! the tolerances stated at each assertion, then whole training runs on both backends giving the
//! same loss curve. Runs on whatever Vulkan adapter `SATD_TEST_ADAPTER` names (default
//! "llvmpipe", Mesa's lavapipe, which CI installs); where none exists every test prints
//! "SKIPPED: no adapter" and returns, unless `SATD_REQUIRE_TOOLS` names `lavapipe` (CI's does),
//! and then it fails. Each kernel test runs twice: with native float atomics and
//! one binding's cap as the adapter gives it, and with the compare-exchange fallback and a binding
//! cap small enough that the grid is split over two pages (one such context per channel count,
//! since the page holds a fixed number of bytes).
//!
//! Grids are tested view-independent (degree 0, 2 channels, every frame weighted 1 with the
//! global sky threshold: the path of `sh_degree = 0`) and with spherical harmonics of degree 2 (10
//! channels, view coefficients of the same order as the radiance, so the view dependence changes
//! the renders by far more than the tolerances) under per-frame loss weights and sky thresholds.
//!
//! Why tolerances at all: the GPU evaluates rays in f32 from an affine map (the CPU in f64, then
//! rounds the sample points), its shader compiler may fuse multiply-adds, and atomics sum in
//! arrival order. Samples within ~1e-6 of a box face or an occupancy-cell face can therefore
//! appear on one side only; the bounds below allow for that and nothing more.

mod common;

use satd::train::adam::{clip_norm_f32, AdamParams, AdamState};
use satd::train::camera::{Camera, CameraGrad, Orthographic, Pinhole, BOX_HALF_DIAGONAL};
use satd::train::composite::Composite;
use satd::train::cpu::{self, box_interval, ChunkOut, MarchParams, RayTask};
use satd::train::field::grid::DenseGrid;
use satd::train::gpu::{FieldStep, GpuContext, GpuOptions, GpuSession};
use satd::train::occupancy::Occupancy;
use satd::train::rng::Rng;
use satd::train::{Appearance, CameraSet, Field, Model, TrainConfig};

const W: usize = 37;
const H: usize = 29;
const N_FRAMES: usize = 3;
const RES: usize = 13;

fn adapter() -> String {
    std::env::var("SATD_TEST_ADAPTER").unwrap_or_else(|_| "llvmpipe".to_string())
}

/// The contexts each kernel test runs on for a grid of `channels` values per vertex, or None
/// (after printing why) without an adapter.
fn contexts(test: &str, channels: usize) -> Option<Vec<(&'static str, &'static GpuContext)>> {
    let base = GpuOptions::named(&adapter());
    let native = match GpuContext::shared(&base) {
        Ok(c) => c,
        Err(e) => {
            common::skip_unless_required("lavapipe", &format!("no adapter for {test} ({e})"));
            return None;
        }
    };
    // 4·(C + 1) gradient bytes per vertex: 1200 vertices per page split the 13³ = 2197-vertex
    // grid in two; 1000 rays' worth of samples (42 per ray at 32 bytes) split a 3219-ray step
    // into four dispatches.
    let grad_bytes = 4 * (channels as u64 + 1);
    let split = GpuOptions {
        force_cas_atomics: true,
        page_bytes: Some(1200 * grad_bytes),
        scratch_bytes: Some(1000 * 42 * 32),
        ..base
    };
    let cas = GpuContext::shared(&split).expect("the same adapter opens with the fallback options");
    assert!(cas.page_bytes < 2197 * grad_bytes, "the fallback context must split the grid");
    Some(vec![("native atomics, one page", native), ("CAS atomics, two pages, batched", cas)])
}

/// A blob of matter with textured radiance, plus noise so no two vertices are alike; at degree 2
/// view coefficients of magnitude ~1, so the radiance's argument turns by ~±1 with the direction.
fn test_grid(sh_degree: usize) -> DenseGrid {
    let mut g = DenseGrid::new(RES, sh_degree);
    let mut rng = Rng::for_step(7, 0, 0);
    for v in 0..g.n_vertices() {
        let x = g.vertex_position(v);
        let r2 = (x[0] - 0.1).powi(2) + (x[1] + 0.05).powi(2) * 1.5 + x[2].powi(2);
        let raw_density = -6.0 + 9.0 * (-r2 / 0.3).exp() + 0.5 * (rng.next_f32() - 0.5);
        let raw_radiance = 1.5 * (3.0 * x[0]).sin() + (2.0 * x[1]).cos() + 0.3 * (rng.next_f32() - 0.5);
        let vals = g.vertex_mut(v);
        vals[0] = raw_density;
        vals[1] = raw_radiance;
        for j in 0..vals.len() - 2 {
            let jf = j as f32;
            vals[2 + j] = 0.9 * (2.0 * x[0] + 1.3 * x[2] + jf).sin()
                + 0.6 * (3.0 * x[1] - jf).cos()
                + 0.2 * (rng.next_f32() - 0.5);
        }
    }
    g
}

/// The same grid with its view coefficients zeroed (what a kernel ignoring them would see).
fn without_view(g: &DenseGrid) -> DenseGrid {
    let mut out = g.clone();
    for v in 0..out.n_vertices() {
        out.vertex_mut(v)[2..].fill(0.0);
    }
    out
}

fn ortho_cameras() -> Vec<Camera> {
    (0..N_FRAMES)
        .map(|i| {
            let t = i as f64 - 1.0;
            Camera::Orthographic(Orthographic {
                rot: [0.3 + 0.1 * t, -0.25 * t, 0.05],
                offset: [0.02 * t, -0.03],
                log_scale: 0.1 - 0.05 * t,
            })
        })
        .collect()
}

fn pinhole_cameras() -> Vec<Camera> {
    (0..N_FRAMES)
        .map(|i| {
            let t = i as f64 - 1.0;
            Camera::Pinhole(Pinhole { rot: [0.1 * t, 0.2, -0.1], trans: [0.05 * t, -0.1, 0.2], focal_px: 45.0 })
        })
        .collect()
}

fn appearance() -> Vec<Appearance> {
    (0..N_FRAMES).map(|i| Appearance { log_gain: 0.1 * i as f64 - 0.1, offset: 0.01 * i as f64 }).collect()
}

/// Occupancy with part of the box empty, dilated as the trainer's is.
fn test_occupancy() -> Occupancy {
    let cells = RES - 1;
    let mut occ = Occupancy::empty(cells);
    for k in 0..cells {
        for j in 0..cells {
            for i in 0..cells {
                let c = |a: usize| -1.0 + (a as f32 + 0.5) * 2.0 / cells as f32;
                let x = [c(i), c(j), c(k)];
                if x[0] * x[0] + x[1] * x[1] + x[2] * x[2] < 0.45 {
                    occ.mark(x);
                }
            }
        }
    }
    occ.dilated()
}

/// Marching settings; with `per_frame`, non-uniform frame weights and sky thresholds (targets
/// are uniform in [0, 0.6), so each threshold puts a different share of a frame's rays under the
/// silhouette prior), else the defaults (weight 1, `bg_threshold`).
fn march_params(camera_grads: bool, per_frame: bool) -> MarchParams {
    let (frame_weight, sky_below) =
        if per_frame { (vec![0.6, 1.0, 2.7], vec![0.05, 0.14, 0.02]) } else { (Vec::new(), Vec::new()) };
    MarchParams {
        step: (2.0 * BOX_HALF_DIAGONAL / 40.0) as f32,
        t_min: 1e-4,
        width: W,
        height: H,
        c2f: Vec::new(),
        camera_grads,
        field_grads: true,
        bg_alpha_weight: 0.1,
        bg_threshold: 0.05,
        opacity_weight: 0.05,
        frame_weight,
        sky_below,
    }
}

/// Every pixel of every frame, with pseudo-random targets and jitters.
fn all_pixel_tasks() -> Vec<RayTask> {
    let mut rng = Rng::for_step(3, 1, 2);
    let mut tasks = Vec::new();
    for f in 0..N_FRAMES as u32 {
        for v in 0..H as u32 {
            for u in 0..W as u32 {
                tasks.push(RayTask { frame: f, u, v, target: rng.next_f32() * 0.6, jitter: rng.next_f32() });
            }
        }
    }
    tasks
}

fn model_with(grid: DenseGrid, cams: &[Camera], occ: Occupancy) -> Model {
    let kind = cams[0].kind();
    let mut set = CameraSet::identity(kind, cams.len(), vec![0.0; cams.len()], W);
    for (i, c) in cams.iter().enumerate() {
        set.set_camera(i, c);
    }
    let mut m = Model::with_field(Field::Grid(grid), set, W, H, TrainConfig::default());
    m.occupancy = occ;
    m
}

fn lattice(ray: &satd::train::camera::Ray, step: f32, jitter: f32) -> (i64, i64) {
    match box_interval(ray) {
        Some((t0, t1)) => {
            let (s, j) = (step as f64, jitter as f64);
            let k0 = ((t0 - ray.z_near) / s - j).ceil().max(0.0) as i64;
            let k1 = ((t1 - ray.z_near) / s - j).floor() as i64 + 1;
            (k0, k1.max(k0))
        }
        None => (0, 0),
    }
}

#[test]
fn ray_matches_camera_ray_for_both_camera_models() {
    let Some(ctxs) = contexts("ray", 2) else { return };
    let mp = march_params(false, false);
    let tasks = all_pixel_tasks();
    for (what, ctx) in ctxs {
        for cams in [ortho_cameras(), pinhole_cameras()] {
            let model = model_with(test_grid(0), &cams, Occupancy::full(RES - 1));
            let mut s = GpuSession::new(ctx, &model).unwrap();
            let rays = s.rays(&cams, &tasks, &mp).unwrap();
            assert_eq!(rays.len(), tasks.len());
            let (mut worst, mut k_mismatch) = (0.0f64, 0usize);
            for (t, g) in tasks.iter().zip(&rays) {
                let r = cams[t.frame as usize].ray(t.u as f64, t.v as f64, W, H);
                for a in 0..3 {
                    worst = worst.max((g.o[a] as f64 - r.o[a]).abs()).max((g.d[a] as f64 - r.d[a]).abs());
                }
                let (k0, k1) = lattice(&r, mp.step, t.jitter);
                if (g.k0 as i64, g.k1 as i64) != (k0, k1) {
                    // Only a lattice point within f32 rounding of a box face may flip.
                    assert!(
                        (g.k0 as i64 - k0).abs() <= 1 && (g.k1 as i64 - k1).abs() <= 1,
                        "{what}: {g:?} vs {k0}..{k1}"
                    );
                    k_mismatch += 1;
                }
            }
            println!(
                "ray [{what}, {:?}]: max |Δo|,|Δd| = {worst:.2e}, lattice ends differing: {k_mismatch}",
                cams[0].kind()
            );
            // f32 evaluation of an affine map with coefficients of magnitude ≲ 3: a few ulps
            // (measured on lavapipe: 1.4e-7).
            assert!(worst < 1e-6, "{what}: ray origin/direction off by {worst}");
            assert!(k_mismatch * 500 <= tasks.len(), "{what}: {k_mismatch} lattice ranges differ");
        }
    }
}

fn cpu_render(model: &Model, cams: &[Camera], tasks: &[RayTask], mp: &MarchParams) -> Vec<Composite> {
    tasks.chunks(128).flat_map(|c| cpu::render_chunk(&model.field, Some(&model.occupancy), cams, c, mp)).collect()
}

#[test]
fn render_chunk_matches_cpu() {
    let mp = march_params(false, false);
    let tasks = all_pixel_tasks();
    for (sh_degree, cams) in [(0, ortho_cameras()), (2, ortho_cameras()), (2, pinhole_cameras())] {
        let grid = test_grid(sh_degree);
        let Some(ctxs) = contexts("render_chunk", grid.channels) else { return };
        let kind = cams[0].kind();
        let model = model_with(grid.clone(), &cams, test_occupancy());
        let want = cpu_render(&model, &cams, &tasks, &mp);
        assert!(want.iter().filter(|c| c.alpha > 0.5).count() > tasks.len() / 10, "the scene must hold opaque matter");
        if sh_degree > 0 {
            // The view coefficients must matter far beyond the tolerance below.
            let flat = cpu_render(&model_with(without_view(&grid), &cams, test_occupancy()), &cams, &tasks, &mp);
            let effect = want.iter().zip(&flat).map(|(a, b)| (a.intensity - b.intensity).abs()).fold(0.0f32, f32::max);
            assert!(effect > 0.05, "the view dependence changes the renders by only {effect}");
        }
        for (what, ctx) in &ctxs {
            let mut s = GpuSession::new(ctx, &model).unwrap();
            let got = s.render_rays(&cams, &tasks, &mp, true).unwrap();
            let (mut worst, mut n_diff) = (0.0f32, 0usize);
            for (g, w) in got.iter().zip(&want) {
                let d = (g.intensity - w.intensity)
                    .abs()
                    .max((g.alpha - w.alpha).abs())
                    .max((g.depth - w.depth).abs() / 2.0);
                worst = worst.max(d);
                n_diff += (g.n_used != w.n_used) as usize;
            }
            println!(
                "render_chunk [{what}, degree {sh_degree}, {kind:?}]: max |Δ| = {worst:.2e}, sample counts differing: \
                 {n_diff}/{}",
                tasks.len()
            );
            // Composites are sums of ≤ 40 f32 terms in [0, 1]; the slack covers the f32-vs-f64 ray
            // (and direction, which the SH basis normalises once more) and the GPU's own exp/log
            // (measured on lavapipe: ≤ 3.6e-6, degree 2 through pinholes).
            assert!(worst < 2e-5, "{what}: composite off by {worst}");
            assert!(n_diff * 200 <= tasks.len(), "{what}: {n_diff} rays used a different number of samples");
        }
    }
}

/// The CPU's step: chunks of 128, merged in order, scattered into a dense gradient.
struct CpuStep {
    out: ChunkOut,
    grad: Vec<f32>,
    touched: Vec<bool>,
    cam: Vec<CameraGrad>,
    app: Vec<[f64; 2]>,
}

fn cpu_step(model: &Model, cams: &[Camera], app: &[Appearance], tasks: &[RayTask], mp: &MarchParams) -> CpuStep {
    let Field::Grid(grid) = &model.field else { unreachable!() };
    let inv_n = 1.0 / tasks.len() as f32;
    let mut out = ChunkOut::default();
    let mut grad = vec![0.0f32; grid.channels * grid.n_vertices()];
    let mut touched = vec![false; grid.n_vertices()];
    let mut cam = vec![CameraGrad::default(); cams.len()];
    let mut appg = vec![[0.0f64; 2]; cams.len()];
    for chunk in tasks.chunks(128) {
        let c = cpu::grid_train_chunk(grid, Some(&model.occupancy), cams, app, chunk, mp, inv_n);
        out.sq_err += c.sq_err;
        out.prior += c.prior;
        out.n_samples += c.n_samples;
        for rec in &c.grid {
            grid.scatter(rec, &mut grad, |v| touched[v as usize] = true);
        }
        for r in &c.cam {
            cam[r.frame as usize].add_scaled(&r.grad, 1.0);
            appg[r.frame as usize][0] += r.d_log_gain;
            appg[r.frame as usize][1] += r.d_offset;
        }
    }
    CpuStep { out, grad, touched, cam, app: appg }
}

fn cam_vec(g: &CameraGrad) -> [f64; 7] {
    [g.rot[0], g.rot[1], g.rot[2], g.trans[0], g.trans[1], g.trans[2], g.scale]
}

fn rel_err(a: &[f64], b: &[f64]) -> f64 {
    let d: f64 = a.iter().zip(b).map(|(x, y)| (x - y).powi(2)).sum::<f64>().sqrt();
    let n: f64 = b.iter().map(|y| y * y).sum::<f64>().sqrt();
    d / n.max(1e-30)
}

/// The device's gradient buffer (C + 1 floats per vertex) split into the C gradients of each
/// vertex and its touched flag.
fn split_grad(g: &[f32], channels: usize) -> (Vec<f32>, Vec<bool>) {
    let grad = g.chunks_exact(channels + 1).flat_map(|v| v[..channels].to_vec()).collect();
    let touched = g.chunks_exact(channels + 1).map(|v| v[channels] != 0.0).collect();
    (grad, touched)
}

/// Relative L2 difference of channel group `chs` (a range of channels) between two gradients.
fn rel_err_channels(got: &[f32], want: &[f32], channels: usize, chs: std::ops::Range<usize>) -> f64 {
    let pick = |g: &[f32]| -> Vec<f64> {
        g.chunks_exact(channels).flat_map(|v| v[chs.clone()].iter().map(|&x| x as f64).collect::<Vec<_>>()).collect()
    };
    rel_err(&pick(got), &pick(want))
}

/// The step configurations of the gradient tests: view-independent with the default loss terms,
/// and degree 2 under per-frame weights and sky thresholds.
const STEP_CASES: [(usize, bool); 2] = [(0, false), (2, true)];

#[test]
fn grid_train_chunk_matches_cpu_for_both_camera_models() {
    let tasks = all_pixel_tasks();
    let app = appearance();
    for (sh_degree, per_frame) in STEP_CASES {
        let mp = march_params(true, per_frame);
        let grid = test_grid(sh_degree);
        let nc = grid.channels;
        let Some(ctxs) = contexts("grid_train_chunk", nc) else { return };
        for cams in [ortho_cameras(), pinhole_cameras()] {
            let model = model_with(grid.clone(), &cams, test_occupancy());
            let want = cpu_step(&model, &cams, &app, &tasks, &mp);
            let n_touched = want.touched.iter().filter(|&&t| t).count();
            assert!(n_touched > 200 && want.out.prior > 0.0, "the scene must exercise the gradient and the prior");
            for (what, ctx) in &ctxs {
                let mut s = GpuSession::new(ctx, &model).unwrap();
                s.backward(&cams, &app, &tasks, &mp, true).unwrap();
                let got = s.read_step(&cams, &mp).unwrap().chunk;
                let (gpu_grad, gpu_touched) = split_grad(&s.download_grad().unwrap(), nc);
                let kind = cams[0].kind();
                let d_sq = (got.sq_err - want.out.sq_err).abs() / want.out.sq_err;
                let d_prior = (got.prior - want.out.prior).abs() / want.out.prior;
                let d_n = (got.n_samples as f64 - want.out.n_samples as f64).abs() / want.out.n_samples as f64;
                let d_grad = rel_err_channels(&gpu_grad, &want.grad, nc, 0..nc);
                let d_density = rel_err_channels(&gpu_grad, &want.grad, nc, 0..1);
                let d_radiance = rel_err_channels(&gpu_grad, &want.grad, nc, 1..2);
                let d_view = if nc > 2 { rel_err_channels(&gpu_grad, &want.grad, nc, 2..nc) } else { 0.0 };
                let touched_diff = gpu_touched.iter().zip(&want.touched).filter(|(a, b)| a != b).count();
                let mut d_cam = 0.0f64;
                let mut d_app = 0.0f64;
                for f in 0..N_FRAMES {
                    let rec = &got.cam[f];
                    d_cam = d_cam.max(rel_err(&cam_vec(&rec.grad), &cam_vec(&want.cam[f])));
                    d_app = d_app.max(rel_err(&[rec.d_log_gain, rec.d_offset], &want.app[f]));
                }
                println!(
                    "grid_train_chunk [{what}, degree {sh_degree}, {kind:?}]: rel Δ sq_err {d_sq:.1e}, prior \
                     {d_prior:.1e}, samples {d_n:.1e}, field grad {d_grad:.1e} (density {d_density:.1e}, radiance \
                     {d_radiance:.1e}, view {d_view:.1e}; touched differ {touched_diff}/{n_touched}), camera \
                     {d_cam:.1e}, appearance {d_app:.1e}"
                );
                // Loss sums: f32 atomics over 3219 rays against f64 sums (measured: ≤ 7e-7).
                assert!(d_sq < 2e-5 && d_prior < 2e-5, "{what}: loss sums differ ({d_sq}, {d_prior})");
                assert!(d_n < 1e-3, "{what}: sample counts differ by {d_n}");
                // Field gradient (relative L2 over all vertices and channels, and over each group
                // of channels; measured ≤ 1.4e-6 overall, ≤ 2.5e-6 for the density alone) and camera
                // and appearance gradients (f32 per-frame sums finished in f64; measured ≤ 4e-6).
                assert!(d_grad < 5e-5, "{what}: field gradient differs by {d_grad}");
                assert!(
                    d_density < 5e-5 && d_radiance < 5e-5 && d_view < 5e-5,
                    "{what}: per-channel gradient differs ({d_density}, {d_radiance}, {d_view})"
                );
                assert!(touched_diff * 100 <= n_touched, "{what}: {touched_diff} vertices touched on one side only");
                assert!(d_cam < 1e-4 && d_app < 1e-4, "{what}: camera gradient {d_cam}, appearance {d_app}");
            }
        }
    }
}

/// Adam moments of a realistic scale for the gradients of `test_grid`'s steps (|g| ~ 1e-5..1e-3
/// per parameter): v of the order of g², so an update still depends smoothly on the gradient
/// (with v = 0 the first step is ±lr whatever |g|, and the sign of a near-zero gradient decides).
fn test_moments(n: usize, scale: f32, seed: u64) -> AdamState<f32> {
    let mut rng = Rng::for_step(seed, 0, 0);
    AdamState {
        m: (0..n).map(|_| 0.1 * scale * (rng.next_f32() - 0.5)).collect(),
        v: (0..n).map(|_| (scale * (0.5 + rng.next_f32())).powi(2)).collect(),
        t: 4,
    }
}

/// Per-channel learning rates of a grid of `channels`: density and radiance apart, view
/// coefficients each their own, one of them frozen at 0 (`view_start` not yet reached).
fn test_lrs(channels: usize) -> Vec<f64> {
    (0..channels).map(|c| if c == 3 { 0.0 } else { 0.1 / (1.0 + c as f64) }).collect()
}

#[test]
fn step_sparse_matches_clipped_sparse_adam() {
    for sh_degree in [0, 2] {
        let grid = test_grid(sh_degree);
        let nc = grid.channels;
        let Some(ctxs) = contexts("step_sparse", nc) else { return };
        let n = grid.n_vertices();
        let mut rng = Rng::for_step(11, 0, 0);
        let mut model = model_with(grid, &ortho_cameras(), Occupancy::full(RES - 1));
        model.optim.field = test_moments(nc * n, 0.3, 13);
        // A third of the vertices touched, some of them with an exactly zero gradient (they still decay).
        let mut g_dev = vec![0.0f32; (nc + 1) * n];
        let mut touched_params = Vec::new();
        for v in 0..n {
            if rng.next_f32() < 0.33 {
                let zero = rng.next_f32() < 0.1;
                for ch in 0..nc {
                    let scale = if ch == 0 { 1.0 } else { 0.2 };
                    g_dev[(nc + 1) * v + ch] = if zero { 0.0 } else { scale * (rng.next_f32() - 0.5) };
                    touched_params.push((nc * v + ch) as u32);
                }
                g_dev[(nc + 1) * v + nc] = 1.0;
            }
        }
        let hp = AdamParams::default();
        // Degree 0 with one learning rate for all (the broadcast form), degree 2 per channel.
        let channel_lr = if sh_degree == 0 { vec![0.1] } else { test_lrs(nc) };
        let step = FieldStep {
            channel_lr: channel_lr.clone(),
            adam_t: 5,
            hp,
            max_norm: 1.0,
            tv_density: 0.0,
            tv_radiance: 0.0,
        };
        // The CPU: clip (the norm is ~5, so clipping is active) then the sparse step.
        let mut want = model.clone();
        let (mut grad, _) = split_grad(&g_dev, nc);
        let norm = clip_norm_f32(&mut grad, Some(&touched_params), step.max_norm);
        assert!(norm > 2.0, "the test must exercise clipping (norm {norm})");
        {
            let Model { field, optim, .. } = &mut want;
            optim.field.step_sparse_channels(&hp, &channel_lr, field.params_mut(), &grad, &touched_params);
        }
        for (what, ctx) in &ctxs {
            let mut s = GpuSession::new(ctx, &model).unwrap();
            s.upload_grad(&g_dev).unwrap();
            s.clear_stats();
            s.step_sparse(&step).unwrap();
            let got_norm = s.read_step(&ortho_cameras(), &march_params(false, false)).unwrap().field_grad_norm;
            let mut got = model.clone();
            s.download_into(&mut got).unwrap();
            let worst = |a: &[f32], b: &[f32]| {
                a.iter().zip(b).map(|(x, y)| ((x - y).abs() / (1e-3 + y.abs())) as f64).fold(0.0, f64::max)
            };
            let d_p = worst(got.field.params(), want.field.params());
            let d_m = worst(&got.optim.field.m, &want.optim.field.m);
            let d_v = worst(&got.optim.field.v, &want.optim.field.v);
            // The frozen channel must not move at all, though its moments do.
            let frozen_moved =
                (nc > 3) && (0..n).any(|v| got.field.params()[nc * v + 3] != model.field.params()[nc * v + 3]);
            let residual = s.download_grad().unwrap().iter().map(|g| g.abs()).fold(0.0f32, f32::max);
            println!(
                "step_sparse [{what}, {nc} channels, lrs {channel_lr:?}]: norm {got_norm:.6} vs {norm:.6}, rel Δ params \
                 {d_p:.1e}, m {d_m:.1e}, v {d_v:.1e}"
            );
            // Same f32 arithmetic on both sides except the norm (f32 vs f64 sum): 1e-5 relative.
            assert!((got_norm - norm).abs() < 1e-5 * norm, "{what}: norm {got_norm} vs {norm}");
            assert!(d_p < 1e-5 && d_m < 1e-5 && d_v < 1e-5, "{what}: Adam state differs ({d_p}, {d_m}, {d_v})");
            assert!(!frozen_moved, "{what}: a channel with learning rate 0 moved");
            assert_eq!(residual, 0.0, "{what}: the gradient buffer must be cleared for the next step");
        }
    }
}

#[test]
fn add_tv_grad_matches_cpu() {
    for sh_degree in [0, 2] {
        let grid = test_grid(sh_degree);
        let nc = grid.channels;
        let Some(ctxs) = contexts("add_tv_grad", nc) else { return };
        let n = grid.n_vertices();
        let model = model_with(grid.clone(), &ortho_cameras(), Occupancy::full(RES - 1));
        // Touch every third vertex (edges, faces and corners of the grid included).
        let touched: Vec<u32> = (0..n as u32).filter(|v| v % 3 == 0).collect();
        let mut g_dev = vec![0.0f32; (nc + 1) * n];
        for &v in &touched {
            g_dev[(nc + 1) * v as usize + nc] = 1.0;
        }
        let mut want = vec![0.0f32; nc * n];
        grid.add_tv_grad(&touched, &mut want, 0.01, 0.002);
        for (what, ctx) in &ctxs {
            let mut s = GpuSession::new(ctx, &model).unwrap();
            s.upload_grad(&g_dev).unwrap();
            s.add_tv_grad(0.01, 0.002).unwrap();
            let (got, got_touched) = split_grad(&s.download_grad().unwrap(), nc);
            let worst = got.iter().zip(&want).map(|(g, w)| (g - w).abs()).fold(0.0f32, f32::max);
            let view_nonzero = got.chunks_exact(nc).filter(|v| v[2..].iter().any(|&x| x != 0.0)).count();
            println!("add_tv_grad [{what}, {nc} channels]: max |Δ| = {worst:.2e}");
            // Six f32 differences of O(10) values, same order on both sides.
            assert!(worst < 1e-5, "{what}: TV gradient off by {worst}");
            assert_eq!(got_touched.iter().filter(|&&t| t).count(), touched.len(), "{what}: touched flags changed");
            if nc > 2 {
                assert!(view_nonzero * 2 > touched.len(), "{what}: the view coefficients got no TV gradient");
            }
        }
    }
}

/// The trainer's CPU field step after the chunks: TV at the touched vertices, clipping over their
/// parameters, then the per-channel sparse Adam step (`trainer::train` with `backend = "cpu"`).
fn cpu_field_step(model: &mut Model, step: &CpuStep, fs: &FieldStep) -> f64 {
    let Model { field, optim, .. } = model;
    let Field::Grid(grid) = field else { unreachable!() };
    let nc = grid.channels;
    let touched: Vec<u32> = (0..grid.n_vertices() as u32).filter(|&v| step.touched[v as usize]).collect();
    let mut grad = step.grad.clone();
    grid.add_tv_grad(&touched, &mut grad, fs.tv_density, fs.tv_radiance);
    let params: Vec<u32> = touched.iter().flat_map(|&v| nc as u32 * v..nc as u32 * (v + 1)).collect();
    let norm = clip_norm_f32(&mut grad, Some(&params), fs.max_norm);
    optim.field.t = fs.adam_t - 1;
    optim.field.step_sparse_channels(&fs.hp, &fs.channel_lr, &mut grid.values, &grad, &params);
    norm
}

/// A whole device step (`GpuSession::train_step`: rays, gradient, TV, clipping, per-channel Adam)
/// against the CPU's, on the degree-2 grid under per-frame loss terms, for both camera models.
#[test]
fn train_step_matches_cpu_with_view_dependence() {
    let tasks = all_pixel_tasks();
    let app = appearance();
    let mp = march_params(true, true);
    let grid = test_grid(2);
    let nc = grid.channels;
    let Some(ctxs) = contexts("train_step", nc) else { return };
    for cams in [ortho_cameras(), pinhole_cameras()] {
        let kind = cams[0].kind();
        let mut model = model_with(grid.clone(), &cams, test_occupancy());
        model.optim.field = test_moments(nc * grid.n_vertices(), 2e-4, 17);
        let want_step = cpu_step(&model, &cams, &app, &tasks, &mp);
        let mut fs = FieldStep {
            channel_lr: test_lrs(nc),
            adam_t: 5,
            hp: AdamParams::default(),
            max_norm: f64::INFINITY,
            tv_density: 1e-4,
            tv_radiance: 2e-5,
        };
        // Clip at half the norm, so the scaling is part of what is compared.
        let unclipped = cpu_field_step(&mut model.clone(), &want_step, &fs);
        fs.max_norm = 0.5 * unclipped;
        let mut want = model.clone();
        let norm = cpu_field_step(&mut want, &want_step, &fs);
        let delta = |m: &Model, chs: std::ops::Range<usize>| -> Vec<f64> {
            m.field
                .params()
                .chunks_exact(nc)
                .zip(model.field.params().chunks_exact(nc))
                .flat_map(|(a, b)| chs.clone().map(|c| (a[c] - b[c]) as f64).collect::<Vec<_>>())
                .collect()
        };
        for (what, ctx) in &ctxs {
            let mut s = GpuSession::new(ctx, &model).unwrap();
            let out = s.train_step(&cams, &app, &tasks, &mp, true, &fs).unwrap();
            let mut got = model.clone();
            s.download_into(&mut got).unwrap();
            let d_loss = (out.chunk.total() - want_step.out.total()).abs() / want_step.out.total();
            let d_norm = (out.field_grad_norm - norm).abs() / norm;
            // Parameter updates (relative L2 of the change per channel group) and moments.
            let d_upd: Vec<f64> =
                [0..1, 1..2, 2..nc].into_iter().map(|c| rel_err(&delta(&got, c.clone()), &delta(&want, c))).collect();
            let d_m = rel_err(
                &got.optim.field.m.iter().map(|&x| x as f64).collect::<Vec<_>>(),
                &want.optim.field.m.iter().map(|&x| x as f64).collect::<Vec<_>>(),
            );
            let mut d_cam = 0.0f64;
            for f in 0..N_FRAMES {
                d_cam = d_cam.max(rel_err(&cam_vec(&out.chunk.cam[f].grad), &cam_vec(&want_step.cam[f])));
            }
            println!(
                "train_step [{what}, {kind:?}]: rel Δ loss {d_loss:.1e}, grad norm {d_norm:.1e} ({:.3e}, clipped to \
                 {:.3e}), updates density {:.1e} radiance {:.1e} view {:.1e}, m {d_m:.1e}, camera {d_cam:.1e}",
                norm, fs.max_norm, d_upd[0], d_upd[1], d_upd[2]
            );
            // As in the kernel tests (losses, norm and camera: f32 sums against f64), and the
            // updates with Adam's division by √v on top (measured ≤ 3e-5, pinhole radiance).
            assert!(d_loss < 2e-5, "{what}: loss differs by {d_loss}");
            assert!(d_norm < 5e-5, "{what}: gradient norm differs by {d_norm}");
            assert!(d_upd.iter().all(|&d| d < 2e-4), "{what}: parameter updates differ: {d_upd:?}");
            assert!(d_m < 2e-4, "{what}: first moments differ by {d_m}");
            assert!(d_cam < 1e-4, "{what}: camera gradient differs by {d_cam}");
        }
    }
}

/// Each SH function alone: a grid whose only non-zero view coefficient is j (a constant field,
/// opaque right behind the box face, so a ray composites to ≈ sigmoid(1.5 · Y_j(d))), so an error
/// in one basis function is named rather than lost in the sum over all eight.
#[test]
fn render_chunk_sees_each_sh_function() {
    let mp = march_params(false, false);
    let tasks: Vec<RayTask> = all_pixel_tasks().into_iter().step_by(7).collect();
    let cams = pinhole_cameras();
    let Some(ctxs) = contexts("render_chunk (SH basis)", 10) else { return };
    let (_, ctx) = ctxs[0];
    let constant = |j: Option<usize>| {
        let mut grid = DenseGrid::new(RES, 2);
        for v in 0..grid.n_vertices() {
            let vals = grid.vertex_mut(v);
            vals[0] = 4.0;
            if let Some(j) = j {
                vals[2 + j] = 1.5;
            }
        }
        model_with(grid, &cams, Occupancy::full(RES - 1))
    };
    let flat = cpu_render(&constant(None), &cams, &tasks, &mp);
    for j in 0..8 {
        let model = constant(Some(j));
        let mut s = GpuSession::new(ctx, &model).unwrap();
        let got = s.render_rays(&cams, &tasks, &mp, false).unwrap();
        let want = cpu_render(&model, &cams, &tasks, &mp);
        let worst = got.iter().zip(&want).map(|(g, w)| (g.intensity - w.intensity).abs()).fold(0.0f32, f32::max);
        let effect = want.iter().zip(&flat).map(|(w, f)| (w.intensity - f.intensity).abs()).fold(0.0f32, f32::max);
        println!("render_chunk Y_{j}: max |Δ| = {worst:.2e}, effect of Y_{j} on the renders {effect:.3}");
        assert!(effect > 1e-2, "Y_{j} barely varies over these rays ({effect}): the test would not see it");
        assert!(worst < 2e-5, "Y_{j}: composite off by {worst}");
    }
}

mod training {
    //! Whole runs: the same tiny pass trained on both backends with the default field settings
    //! (degree-2 view dependence, per-frame loss weights and sky thresholds, view coefficients at
    //! their own learning rate). Pixel selection and jitter are the host's (one RNG stream), so
    //! both backends see the same rays at every step and their curves may differ only by the
    //! rounding differences above, compounded over the steps.

    use super::*;
    use satd::frame::{Frame, FrameMeta};
    use satd::train::render::render_frame;
    use satd::train::{train, BackendChoice, CameraChoice, Control, FieldKind, PoseInit, TrainInput, TrainOutcome};

    const TW: usize = 32;
    const T_FRAMES: usize = 12;

    fn truth_grid(res: usize) -> DenseGrid {
        let mut g = DenseGrid::new(res, 0);
        for v in 0..g.n_vertices() {
            let x = g.vertex_position(v);
            let inside = (x[0].abs() - 0.4).max(x[1].abs() - 0.25).max(x[2].abs() - 0.25);
            g.vertex_mut(v).copy_from_slice(&[
                -8.0 + 12.0 / (1.0 + (inside * 30.0).exp()),
                (3.0 * x[0]).sin() + 0.8 * (4.0 * x[1]).cos(),
            ]);
        }
        g
    }

    fn input() -> TrainInput {
        let mut set = CameraSet::identity(satd::train::CameraKind::Orthographic, T_FRAMES, vec![0.0; T_FRAMES], TW);
        for i in 0..T_FRAMES {
            let t = i as f64 / (T_FRAMES - 1) as f64 - 0.5;
            let cam = Camera::Orthographic(Orthographic {
                rot: [0.25, (20.0 * t).to_radians(), 0.0],
                offset: [0.0; 2],
                log_scale: 0.0,
            });
            set.set_camera(i, &cam);
        }
        let truth = Model::with_field(
            Field::Grid(truth_grid(40)),
            set,
            TW,
            TW,
            TrainConfig { occupancy: false, ..Default::default() },
        );
        let frames = (0..T_FRAMES)
            .map(|i| {
                let v = render_frame(&truth, i, TW, TW);
                Frame::new(TW, TW, v.intensity.iter().map(|p| p * 1000.0).collect(), FrameMeta::default())
            })
            .collect();
        TrainInput {
            frames,
            heldout: vec![4],
            times: (0..T_FRAMES).map(|i| i as f64).collect(),
            fov_deg: Some(0.01),
            pose_prior: None,
            range_prior: None,
        }
    }

    fn config(backend: BackendChoice, adapter: Option<String>) -> TrainConfig {
        TrainConfig {
            camera: CameraChoice::Orthographic,
            field: FieldKind::Grid,
            pose_init: PoseInit::Sweep,
            train_resolution: TW,
            grid_resolution: 32,
            rays_per_step: 1000,
            samples_per_ray: 96,
            // 300 steps cross both grid growths (steps 30 and 150) and many occupancy refreshes.
            max_steps: 300,
            occupancy_every: 16,
            val_every: 20,
            threads: 2,
            checkpoint_every: 0,
            sh_degree: 2,
            backend,
            adapter,
            ..TrainConfig::default()
        }
    }

    fn run(cfg: &TrainConfig, input: &TrainInput) -> (TrainOutcome, f64) {
        let t = std::time::Instant::now();
        let out = train(input, cfg, None, &mut |_| Control::Continue, &satd::clock::SystemClock::new())
            .expect("training the tiny pass");
        (out, t.elapsed().as_secs_f64())
    }

    #[test]
    fn loss_curves_match_between_backends() {
        let adapter = adapter();
        if let Err(e) = GpuContext::shared(&GpuOptions::named(&adapter)) {
            common::skip_unless_required("lavapipe", &format!("no adapter for the training parity run ({e})"));
            return;
        }
        let input = input();
        let (cpu, cpu_s) = run(&config(BackendChoice::Cpu, None), &input);
        let (gpu, gpu_s) = run(&config(BackendChoice::Gpu, Some(adapter.clone())), &input);
        assert_eq!(cpu.curve.len(), gpu.curve.len());
        let mut worst = 0.0f64;
        for (c, g) in cpu.curve.iter().zip(&gpu.curve) {
            let d = (g.loss - c.loss).abs() / c.loss;
            worst = worst.max(d);
        }
        let mean = |c: &[satd::train::CurvePoint]| c.iter().map(|p| p.loss).sum::<f64>() / c.len() as f64;
        let (c0, c1) = (mean(&cpu.curve[..10]), mean(&cpu.curve[cpu.curve.len() - 10..]));
        let val = |o: &TrainOutcome| o.curve.iter().rev().find_map(|c| c.val_psnr).unwrap_or(f64::NAN);
        let (vc, vg) = (val(&cpu), val(&gpu));
        let Field::Grid(gc) = &cpu.model.field else { unreachable!() };
        let Field::Grid(gg) = &gpu.model.field else { unreachable!() };
        let field_d: f64 = gc.values.iter().zip(&gg.values).map(|(a, b)| (a - b).abs() as f64).fold(0.0, f64::max);
        let n = cpu.curve.len() as f64;
        println!(
            "training [{adapter}]: loss {c0:.5} -> {c1:.5} on the CPU; worst per-step relative loss difference {worst:.2e}; \
             validation PSNR cpu {vc:.3} dB, gpu {vg:.3} dB; max |Δ raw field| {field_d:.2e}; \
             s/step cpu {:.4}, gpu {:.4}",
            cpu_s / n,
            gpu_s / n
        );
        assert!(c1 < 0.5 * c0, "the run must learn something for the comparison to mean anything");
        // f32 rounding compounded over 300 steps of Adam, whose normalised steps amplify tiny
        // gradient differences on near-zero moments (measured on lavapipe at degree 2: 2.1e-5 per
        // step and 0.000 dB at the end).
        assert!(worst < 2e-3, "loss curves differ by {worst} relative");
        assert!((vc - vg).abs() < 0.02, "validation PSNR {vc} vs {vg}");
        assert_eq!(gpu.model.occupancy.res, cpu.model.occupancy.res);
    }

    #[test]
    fn the_mlp_field_is_refused_on_the_gpu_with_a_reason() {
        let cfg = TrainConfig { field: FieldKind::Mlp, ..config(BackendChoice::Gpu, Some(adapter())) };
        let err = train(&input(), &cfg, None, &mut |_| Control::Continue, &satd::clock::SystemClock::new())
            .unwrap_err()
            .to_string();
        assert!(err.contains("mlp") && err.contains("backend = \"cpu\""), "{err}");
    }
}
