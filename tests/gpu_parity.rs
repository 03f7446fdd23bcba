//! The GPU backend against its CPU twin (STYLE #10): every kernel on sizes that cross workgroup
//! edges (64 invocations; frames of 37×29 pixels, grids of 13³ vertices, 3219-ray batches), with
//! the tolerances stated at each assertion, then whole training runs on both backends giving the
//! same loss curve. Runs on whatever Vulkan adapter `SATD_TEST_ADAPTER` names (default
//! "llvmpipe", Mesa's lavapipe, which CI installs); where none exists every test prints
//! "SKIPPED: no adapter" and returns. Each kernel test runs twice: with native float atomics and
//! one binding's cap as the adapter gives it, and with the compare-exchange fallback and a binding
//! cap small enough that the grid is split over two pages.
//!
//! Why tolerances at all: the GPU evaluates rays in f32 from an affine map (the CPU in f64, then
//! rounds the sample points), its shader compiler may fuse multiply-adds, and atomics sum in
//! arrival order. Samples within ~1e-6 of a box face or an occupancy-cell face can therefore
//! appear on one side only; the bounds below allow for that and nothing more.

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

/// The contexts each kernel test runs on, or None (after printing why) without an adapter.
fn contexts(test: &str) -> Option<Vec<(&'static str, &'static GpuContext)>> {
    let base = GpuOptions::named(&adapter());
    let native = match GpuContext::shared(&base) {
        Ok(c) => c,
        Err(e) => {
            println!("SKIPPED: no adapter for {test} ({e})");
            return None;
        }
    };
    // 12 bytes per vertex: 1200 vertices per page split the 13³ = 2197-vertex grid in two; 1000
    // rays' worth of samples (42 per ray at 32 bytes) split a 3219-ray step into four dispatches.
    let split = GpuOptions {
        force_cas_atomics: true,
        page_bytes: Some(1200 * 12),
        scratch_bytes: Some(1000 * 42 * 32),
        ..base
    };
    let cas = GpuContext::shared(&split).expect("the same adapter opens with the fallback options");
    assert!(cas.page_bytes < 2197 * 12, "the fallback context must split the grid");
    Some(vec![("native atomics, one page", native), ("CAS atomics, two pages, batched", cas)])
}

/// A blob of matter with textured radiance, plus noise so no two vertices are alike.
fn test_grid() -> DenseGrid {
    let mut g = DenseGrid::new(RES);
    let mut rng = Rng::for_step(7, 0, 0);
    for v in 0..g.n_vertices() {
        let x = g.vertex_position(v);
        let r2 = (x[0] - 0.1).powi(2) + (x[1] + 0.05).powi(2) * 1.5 + x[2].powi(2);
        let raw_density = -6.0 + 9.0 * (-r2 / 0.3).exp() + 0.5 * (rng.next_f32() - 0.5);
        let raw_radiance = 1.5 * (3.0 * x[0]).sin() + (2.0 * x[1]).cos() + 0.3 * (rng.next_f32() - 0.5);
        g.values[v] = [raw_density, raw_radiance];
    }
    g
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

fn march_params(camera_grads: bool) -> MarchParams {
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
    let Some(ctxs) = contexts("ray") else { return };
    let mp = march_params(false);
    let tasks = all_pixel_tasks();
    for (what, ctx) in ctxs {
        for cams in [ortho_cameras(), pinhole_cameras()] {
            let model = model_with(test_grid(), &cams, Occupancy::full(RES - 1));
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
    let Some(ctxs) = contexts("render_chunk") else { return };
    let mp = march_params(false);
    let tasks = all_pixel_tasks();
    let cams = ortho_cameras();
    let model = model_with(test_grid(), &cams, test_occupancy());
    let want = cpu_render(&model, &cams, &tasks, &mp);
    assert!(want.iter().filter(|c| c.alpha > 0.5).count() > tasks.len() / 10, "the scene must hold opaque matter");
    for (what, ctx) in ctxs {
        let mut s = GpuSession::new(ctx, &model).unwrap();
        let got = s.render_rays(&cams, &tasks, &mp, true).unwrap();
        let (mut worst, mut n_diff) = (0.0f32, 0usize);
        for (g, w) in got.iter().zip(&want) {
            let d =
                (g.intensity - w.intensity).abs().max((g.alpha - w.alpha).abs()).max((g.depth - w.depth).abs() / 2.0);
            worst = worst.max(d);
            n_diff += (g.n_used != w.n_used) as usize;
        }
        println!("render_chunk [{what}]: max |Δ| = {worst:.2e}, sample counts differing: {n_diff}/{}", tasks.len());
        // Composites are sums of ≤ 40 f32 terms in [0, 1]; the slack covers the f32-vs-f64 ray
        // and the GPU's own exp/log (measured on lavapipe: 2.2e-6).
        assert!(worst < 2e-5, "{what}: composite off by {worst}");
        assert!(n_diff * 200 <= tasks.len(), "{what}: {n_diff} rays used a different number of samples");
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
    let mut grad = vec![0.0f32; 2 * grid.n_vertices()];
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

#[test]
fn grid_train_chunk_matches_cpu_for_both_camera_models() {
    let Some(ctxs) = contexts("grid_train_chunk") else { return };
    let mp = march_params(true);
    let tasks = all_pixel_tasks();
    let app = appearance();
    for cams in [ortho_cameras(), pinhole_cameras()] {
        let model = model_with(test_grid(), &cams, test_occupancy());
        let want = cpu_step(&model, &cams, &app, &tasks, &mp);
        let n_touched = want.touched.iter().filter(|&&t| t).count();
        assert!(n_touched > 200 && want.out.prior > 0.0, "the scene must exercise the gradient and the prior");
        for (what, ctx) in &ctxs {
            let mut s = GpuSession::new(ctx, &model).unwrap();
            s.backward(&cams, &app, &tasks, &mp, true).unwrap();
            let got = s.read_step(&cams, &mp).unwrap().chunk;
            let g3 = s.download_grad().unwrap();
            let kind = cams[0].kind();
            let d_sq = (got.sq_err - want.out.sq_err).abs() / want.out.sq_err;
            let d_prior = (got.prior - want.out.prior).abs() / want.out.prior;
            let d_n = (got.n_samples as f64 - want.out.n_samples as f64).abs() / want.out.n_samples as f64;
            let gpu_grad: Vec<f64> = (0..g3.len() / 3).flat_map(|v| [g3[3 * v] as f64, g3[3 * v + 1] as f64]).collect();
            let cpu_grad: Vec<f64> = want.grad.iter().map(|&g| g as f64).collect();
            let d_grad = rel_err(&gpu_grad, &cpu_grad);
            let touched_diff = (0..g3.len() / 3).filter(|&v| (g3[3 * v + 2] != 0.0) != want.touched[v]).count();
            let mut d_cam = 0.0f64;
            let mut d_app = 0.0f64;
            for f in 0..N_FRAMES {
                let rec = &got.cam[f];
                d_cam = d_cam.max(rel_err(&cam_vec(&rec.grad), &cam_vec(&want.cam[f])));
                d_app = d_app.max(rel_err(&[rec.d_log_gain, rec.d_offset], &want.app[f]));
            }
            println!(
                "grid_train_chunk [{what}, {kind:?}]: rel Δ sq_err {d_sq:.1e}, prior {d_prior:.1e}, samples {d_n:.1e}, \
                 field grad {d_grad:.1e} (touched differ {touched_diff}/{n_touched}), camera {d_cam:.1e}, appearance {d_app:.1e}"
            );
            // Loss sums: f32 atomics over 3219 rays against f64 sums (measured: ≤ 7e-7).
            assert!(d_sq < 2e-5 && d_prior < 2e-5, "{what}: loss sums differ ({d_sq}, {d_prior})");
            assert!(d_n < 1e-3, "{what}: sample counts differ by {d_n}");
            // Field gradient (relative L2 over all vertices; measured 1.4e-6) and camera and
            // appearance gradients (f32 per-frame sums finished in f64; measured ≤ 4e-6).
            assert!(d_grad < 5e-5, "{what}: field gradient differs by {d_grad}");
            assert!(touched_diff * 100 <= n_touched, "{what}: {touched_diff} vertices touched on one side only");
            assert!(d_cam < 1e-4 && d_app < 1e-4, "{what}: camera gradient {d_cam}, appearance {d_app}");
        }
    }
}

#[test]
fn step_sparse_matches_clipped_sparse_adam() {
    let Some(ctxs) = contexts("step_sparse") else { return };
    let grid = test_grid();
    let n = grid.n_vertices();
    let mut rng = Rng::for_step(11, 0, 0);
    let mut model = model_with(grid, &ortho_cameras(), Occupancy::full(RES - 1));
    model.optim.field = AdamState {
        m: (0..2 * n).map(|_| 0.1 * (rng.next_f32() - 0.5)).collect(),
        v: (0..2 * n).map(|_| 0.01 * rng.next_f32()).collect(),
        t: 4,
    };
    // A third of the vertices touched, some of them with an exactly zero gradient (they still decay).
    let mut g3 = vec![0.0f32; 3 * n];
    let mut touched_params = Vec::new();
    for v in 0..n {
        if rng.next_f32() < 0.33 {
            let zero = rng.next_f32() < 0.1;
            g3[3 * v] = if zero { 0.0 } else { rng.next_f32() - 0.5 };
            g3[3 * v + 1] = if zero { 0.0 } else { 0.2 * (rng.next_f32() - 0.5) };
            g3[3 * v + 2] = 1.0;
            touched_params.extend([2 * v as u32, 2 * v as u32 + 1]);
        }
    }
    let hp = AdamParams::default();
    let step = FieldStep { lr: 0.1, adam_t: 5, hp, max_norm: 1.0, tv_density: 0.0, tv_radiance: 0.0 };
    // The CPU: clip (the norm is ~5, so clipping is active) then the sparse step.
    let mut want = model.clone();
    let mut grad: Vec<f32> = (0..n).flat_map(|v| [g3[3 * v], g3[3 * v + 1]]).collect();
    let norm = clip_norm_f32(&mut grad, Some(&touched_params), step.max_norm);
    assert!(norm > 2.0, "the test must exercise clipping (norm {norm})");
    {
        let Model { field, optim, .. } = &mut want;
        optim.field.step_sparse(&hp, step.lr, field.params_mut(), &grad, &touched_params);
    }
    for (what, ctx) in ctxs {
        let mut s = GpuSession::new(ctx, &model).unwrap();
        s.upload_grad(&g3).unwrap();
        s.clear_stats();
        s.step_sparse(&step).unwrap();
        let got_norm = s.read_step(&ortho_cameras(), &march_params(false)).unwrap().field_grad_norm;
        let mut got = model.clone();
        s.download_into(&mut got).unwrap();
        let worst = |a: &[f32], b: &[f32]| {
            a.iter().zip(b).map(|(x, y)| ((x - y).abs() / (1e-3 + y.abs())) as f64).fold(0.0, f64::max)
        };
        let d_p = worst(got.field.params(), want.field.params());
        let d_m = worst(&got.optim.field.m, &want.optim.field.m);
        let d_v = worst(&got.optim.field.v, &want.optim.field.v);
        let residual = s.download_grad().unwrap().iter().map(|g| g.abs()).fold(0.0f32, f32::max);
        println!(
            "step_sparse [{what}]: norm {got_norm:.6} vs {norm:.6}, rel Δ params {d_p:.1e}, m {d_m:.1e}, v {d_v:.1e}"
        );
        // Same f32 arithmetic on both sides except the norm (f32 vs f64 sum): 1e-5 relative.
        assert!((got_norm - norm).abs() < 1e-5 * norm, "{what}: norm {got_norm} vs {norm}");
        assert!(d_p < 1e-5 && d_m < 1e-5 && d_v < 1e-5, "{what}: Adam state differs ({d_p}, {d_m}, {d_v})");
        assert_eq!(residual, 0.0, "{what}: the gradient buffer must be cleared for the next step");
    }
}

#[test]
fn add_tv_grad_matches_cpu() {
    let Some(ctxs) = contexts("add_tv_grad") else { return };
    let grid = test_grid();
    let n = grid.n_vertices();
    let model = model_with(grid.clone(), &ortho_cameras(), Occupancy::full(RES - 1));
    // Touch every third vertex (edges, faces and corners of the grid included).
    let touched: Vec<u32> = (0..n as u32).filter(|v| v % 3 == 0).collect();
    let mut g3 = vec![0.0f32; 3 * n];
    for &v in &touched {
        g3[3 * v as usize + 2] = 1.0;
    }
    let mut want = vec![0.0f32; 2 * n];
    grid.add_tv_grad(&touched, &mut want, 0.01, 0.002);
    for (what, ctx) in ctxs {
        let mut s = GpuSession::new(ctx, &model).unwrap();
        s.upload_grad(&g3).unwrap();
        s.add_tv_grad(0.01, 0.002).unwrap();
        let got = s.download_grad().unwrap();
        let worst = (0..n)
            .flat_map(|v| [(got[3 * v] - want[2 * v]).abs(), (got[3 * v + 1] - want[2 * v + 1]).abs()])
            .fold(0.0f32, f32::max);
        println!("add_tv_grad [{what}]: max |Δ| = {worst:.2e}");
        // Six f32 differences of O(10) values, same order on both sides.
        assert!(worst < 1e-5, "{what}: TV gradient off by {worst}");
    }
}

mod training {
    //! Whole runs: the same tiny pass trained on both backends. Pixel selection and jitter are
    //! the host's (one RNG stream), so both backends see the same rays at every step and their
    //! curves may differ only by the rounding differences above, compounded over the steps.

    use super::*;
    use satd::frame::{Frame, FrameMeta};
    use satd::train::render::render_frame;
    use satd::train::{train, BackendChoice, CameraChoice, Control, FieldKind, PoseInit, TrainInput, TrainOutcome};

    const TW: usize = 32;
    const T_FRAMES: usize = 12;

    fn truth_grid(res: usize) -> DenseGrid {
        let mut g = DenseGrid::new(res);
        for v in 0..g.n_vertices() {
            let x = g.vertex_position(v);
            let inside = (x[0].abs() - 0.4).max(x[1].abs() - 0.25).max(x[2].abs() - 0.25);
            g.values[v] = [-8.0 + 12.0 / (1.0 + (inside * 30.0).exp()), (3.0 * x[0]).sin() + 0.8 * (4.0 * x[1]).cos()];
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
            backend,
            adapter,
            ..TrainConfig::default()
        }
    }

    fn run(cfg: &TrainConfig, input: &TrainInput) -> (TrainOutcome, f64) {
        let t = std::time::Instant::now();
        let out = train(input, cfg, None, &mut |_| Control::Continue).expect("training the tiny pass");
        (out, t.elapsed().as_secs_f64())
    }

    #[test]
    fn loss_curves_match_between_backends() {
        let adapter = adapter();
        if let Err(e) = GpuContext::shared(&GpuOptions::named(&adapter)) {
            println!("SKIPPED: no adapter for the training parity run ({e})");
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
        let field_d: f64 = gc
            .values
            .iter()
            .zip(&gg.values)
            .map(|(a, b)| ((a[0] - b[0]).abs() as f64).max((a[1] - b[1]).abs() as f64))
            .fold(0.0, f64::max);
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
        // gradient differences on near-zero moments (measured on lavapipe: 6e-5 per step and
        // 0.000 dB at the end).
        assert!(worst < 2e-3, "loss curves differ by {worst} relative");
        assert!((vc - vg).abs() < 0.02, "validation PSNR {vc} vs {vg}");
        assert_eq!(gpu.model.occupancy.res, cpu.model.occupancy.res);
    }

    #[test]
    fn the_mlp_field_is_refused_on_the_gpu_with_a_reason() {
        let cfg = TrainConfig { field: FieldKind::Mlp, ..config(BackendChoice::Gpu, Some(adapter())) };
        let err = train(&input(), &cfg, None, &mut |_| Control::Continue).unwrap_err().to_string();
        assert!(err.contains("mlp") && err.contains("backend = \"cpu\""), "{err}");
    }
}
