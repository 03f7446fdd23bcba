//! The CPU backend's kernels: march a chunk of rays through the box, evaluate the field, composite,
//! and (for training) run the whole chain backward to field records and camera gradients. This is
//! the reference every other backend is checked against: each public function here
//! is what a GPU kernel of the same name must reproduce.
//!
//! Samples sit on a lattice fixed per ray, z_k = z_near + (k + jitter)·step, which does not depend
//! on the pose, so the camera gradient is exact; samples outside the box or in empty occupancy cells
//! are skipped (their α is below the threshold by construction). A chunk writes only its own output
//! (`ChunkOut`); the trainer merges chunks in index order, so the result is independent of how rayon
//! schedules them. No allocation is shared between threads.

use super::camera::{dot, Camera, CameraGrad, Ray};
use super::composite::{
    appearance_backward, apply_appearance, composite_backward, composite_forward, with_median_depth, Composite,
    CompositeScratch, OutputGrad, Samples,
};
use super::field::grid::{DenseGrid, GridEval, GridGradRecord, GridLoc, ShBasis};
use super::field::mlp::{Mlp, MlpCache};
use super::field::Field;
use super::model::Appearance;
use super::occupancy::Occupancy;
use rayon::prelude::*;

/// Rays per work item. Fixed (not derived from the thread count) so chunk boundaries, and hence
/// the order in which gradients are summed, are the same on any machine.
pub const CHUNK_RAYS: usize = 128;

/// Forward + backward of a batch of training rays on the calling rayon pool, one `ChunkOut` per
/// `CHUNK_RAYS` rays in order.
pub fn train_rays(
    field: &Field,
    occ: Option<&Occupancy>,
    cams: &[Camera],
    appearance: &[Appearance],
    tasks: &[RayTask],
    mp: &MarchParams,
) -> Vec<ChunkOut> {
    let inv_n = 1.0 / tasks.len().max(1) as f32;
    tasks
        .par_chunks(CHUNK_RAYS)
        .map(|chunk| match field {
            Field::Grid(g) => grid_train_chunk(g, occ, cams, appearance, chunk, mp, inv_n),
            Field::Mlp(m) => mlp_train_chunk(m, occ, cams, appearance, chunk, mp, inv_n),
        })
        .collect()
}

/// Composite a batch of rays (no appearance applied) on the calling rayon pool, in task order.
pub fn render_rays(
    field: &Field,
    occ: Option<&Occupancy>,
    cams: &[Camera],
    tasks: &[RayTask],
    mp: &MarchParams,
) -> Vec<Composite> {
    tasks.par_chunks(CHUNK_RAYS).flat_map_iter(|chunk| render_chunk(field, occ, cams, chunk, mp)).collect()
}

/// One training or rendering ray: a pixel of a frame.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RayTask {
    pub frame: u32,
    pub u: u32,
    pub v: u32,
    /// Normalised observed intensity (training only).
    pub target: f32,
    /// Offset of the sample lattice in [0, 1) (0.5 for renders).
    pub jitter: f32,
}

/// Marching settings for one step or render.
#[derive(Clone, Debug, PartialEq)]
pub struct MarchParams {
    /// Sample spacing in box units.
    pub step: f32,
    /// Early-termination transmittance.
    pub t_min: f32,
    /// Frame size the pixels refer to.
    pub width: usize,
    pub height: usize,
    /// BARF window weights of the MLP's position encoding (empty for the grid).
    pub c2f: Vec<f32>,
    /// Whether camera gradients are wanted (false when the poses are frozen).
    pub camera_grads: bool,
    /// Whether field gradients are wanted (false when the field is frozen: held-out pose fits);
    /// without them a chunk returns no grid records and an empty `mlp_grad`, and the MLP skips its
    /// weight products.
    pub field_grads: bool,
    /// Silhouette prior: rays whose target is below their frame's sky threshold (`sky_below`, else
    /// `bg_threshold`) add `bg_alpha_weight · α²`.
    pub bg_alpha_weight: f32,
    pub bg_threshold: f32,
    /// Opacity prior: every ray adds `opacity_weight · α(1 − α)` (`TrainConfig::opacity_prior_weight`).
    pub opacity_weight: f32,
    /// Per frame: the weight of its squared residuals (empty: 1 for every frame; see
    /// `TrainConfig::photometric_loss`).
    pub frame_weight: Vec<f32>,
    /// Per frame: the target below which a pixel is sky for the silhouette prior (empty: `bg_threshold`).
    pub sky_below: Vec<f32>,
}

impl MarchParams {
    /// The weight of frame `f`'s squared residuals.
    #[inline]
    pub fn loss_weight(&self, f: usize) -> f32 {
        self.frame_weight.get(f).copied().unwrap_or(1.0)
    }

    /// The target below which a pixel of frame `f` is sky.
    #[inline]
    pub fn sky_threshold(&self, f: usize) -> f32 {
        self.sky_below.get(f).copied().unwrap_or(self.bg_threshold)
    }
}

/// A camera gradient from one ray, with the appearance gradient of its frame.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct CamRecord {
    pub frame: u32,
    pub grad: CameraGrad,
    pub d_log_gain: f64,
    pub d_offset: f64,
}

/// What one training chunk produces.
#[derive(Clone, Debug, Default)]
pub struct ChunkOut {
    /// Σ over rays of the squared error, each times its frame's loss weight.
    pub sq_err: f64,
    /// Σ over rays of the silhouette prior (the gradient is that of (sq_err + prior) / n_rays).
    pub prior: f64,
    pub grid: Vec<GridGradRecord>,
    /// Dense MLP gradient (empty for the grid).
    pub mlp_grad: Vec<f32>,
    pub cam: Vec<CamRecord>,
    pub n_samples: u64,
}

impl ChunkOut {
    /// The loss the chunk's gradients are the gradient of (times n_rays).
    pub fn total(&self) -> f64 {
        self.sq_err + self.prior
    }
}

/// Ray parameter interval inside the box [-1, 1]³ (slab test), intersected with the ray's own range.
pub fn box_interval(ray: &Ray) -> Option<(f64, f64)> {
    let (mut t0, mut t1) = (ray.z_near, ray.z_far);
    for a in 0..3 {
        if ray.d[a].abs() < 1e-12 {
            if ray.o[a].abs() > 1.0 {
                return None;
            }
            continue;
        }
        let inv = 1.0 / ray.d[a];
        let (mut lo, mut hi) = ((-1.0 - ray.o[a]) * inv, (1.0 - ray.o[a]) * inv);
        if lo > hi {
            std::mem::swap(&mut lo, &mut hi);
        }
        t0 = t0.max(lo);
        t1 = t1.min(hi);
    }
    (t0 < t1).then_some((t0, t1))
}

/// Lattice indices k whose z_k = z_near + (k + jitter)·step fall inside the box.
#[inline]
fn lattice_range(ray: &Ray, step: f32, jitter: f32) -> std::ops::Range<i64> {
    match box_interval(ray) {
        Some((t0, t1)) => {
            let s = step as f64;
            let j = jitter as f64;
            let k0 = ((t0 - ray.z_near) / s - j).ceil().max(0.0) as i64;
            let k1 = ((t1 - ray.z_near) / s - j).floor() as i64 + 1;
            k0..k1.max(k0)
        }
        None => 0..0,
    }
}

#[inline]
fn point(ray: &Ray, z: f64) -> [f32; 3] {
    [(ray.o[0] + z * ray.d[0]) as f32, (ray.o[1] + z * ray.d[1]) as f32, (ray.o[2] + z * ray.d[2]) as f32]
}

/// Reusable per-thread buffers for one ray.
#[derive(Default)]
struct RayBuf {
    sigma: Vec<f32>,
    radiance: Vec<f32>,
    delta: Vec<f32>,
    z: Vec<f32>,
    evals: Vec<(GridLoc, GridEval)>,
    d_sigma: Vec<f32>,
    d_radiance: Vec<f32>,
    scratch: CompositeScratch,
}

impl RayBuf {
    fn clear(&mut self) {
        self.sigma.clear();
        self.radiance.clear();
        self.delta.clear();
        self.z.clear();
        self.evals.clear();
    }
}

/// The unit direction of a ray, as the grid's view-dependent radiance sees it.
#[inline]
fn unit_dir(ray: &Ray) -> [f32; 3] {
    let n = dot(ray.d, ray.d).sqrt();
    [(ray.d[0] / n) as f32, (ray.d[1] / n) as f32, (ray.d[2] / n) as f32]
}

/// The spherical-harmonic basis a grid needs along `ray` (none for a view-independent grid).
#[inline]
fn view_basis(grid: &DenseGrid, ray: &Ray) -> ShBasis {
    if grid.n_view_coeffs() > 0 {
        ShBasis::at(unit_dir(ray))
    } else {
        ShBasis::default()
    }
}

/// March one ray through the grid, stopping at the termination threshold; fills `buf`.
fn march_grid(grid: &DenseGrid, occ: Option<&Occupancy>, ray: &Ray, mp: &MarchParams, jitter: f32, buf: &mut RayBuf) {
    buf.clear();
    let sh = view_basis(grid, ray);
    let mut optical_depth = 0.0f32;
    let ln_t_min = -mp.t_min.ln();
    let lattice = lattice_range(ray, mp.step, jitter);
    let mut next = lattice.start;
    while next < lattice.end {
        let k = next;
        next += 1;
        let z = ray.z_near + (k as f64 + jitter as f64) * mp.step as f64;
        let x = point(ray, z);
        if let Some(skip_to) = occ.and_then(|o| o.next_if_empty(ray, x, k, mp.step, jitter)) {
            next = skip_to;
            continue;
        }
        let Some((loc, e)) = grid.eval(x, &sh) else {
            continue;
        };
        buf.sigma.push(e.sigma);
        buf.radiance.push(e.radiance);
        buf.delta.push(mp.step);
        buf.z.push(z as f32);
        buf.evals.push((loc, e));
        optical_depth += e.sigma.max(0.0) * mp.step;
        if optical_depth > ln_t_min {
            break;
        }
    }
}

/// The α priors of one ray, value and ∂/∂α (already divided by the ray count): the silhouette
/// prior (sky pixels, target below the threshold, should see no matter; without it a
/// semi-transparent fog explains the frames from wrong poses and the poses never move) and the
/// opacity prior α(1 − α) on every ray.
#[inline]
fn alpha_priors(comp: &Composite, task: &RayTask, mp: &MarchParams, inv_n_rays: f32) -> (f32, f32) {
    let a = comp.alpha;
    let (mut value, mut d_alpha) = (0.0, 0.0);
    if mp.bg_alpha_weight > 0.0 && task.target < mp.sky_threshold(task.frame as usize) {
        value += mp.bg_alpha_weight * a * a;
        d_alpha += 2.0 * mp.bg_alpha_weight * a * inv_n_rays;
    }
    if mp.opacity_weight > 0.0 {
        value += mp.opacity_weight * a * (1.0 - a);
        d_alpha += mp.opacity_weight * (1.0 - 2.0 * a) * inv_n_rays;
    }
    (value, d_alpha)
}

/// Forward and backward of a chunk of training rays through a grid field.
pub fn grid_train_chunk(
    grid: &DenseGrid,
    occ: Option<&Occupancy>,
    cams: &[Camera],
    appearance: &[Appearance],
    tasks: &[RayTask],
    mp: &MarchParams,
    inv_n_rays: f32,
) -> ChunkOut {
    let mut out = ChunkOut::default();
    let mut buf = RayBuf::default();
    for task in tasks {
        let f = task.frame as usize;
        let cam = &cams[f];
        let (u, v) = (task.u as f64, task.v as f64);
        let ray = cam.ray(u, v, mp.width, mp.height);
        march_grid(grid, occ, &ray, mp, task.jitter, &mut buf);
        out.n_samples += buf.sigma.len() as u64;
        let comp = composite_forward(&buf.sigma, &buf.radiance, &buf.delta, &buf.z, mp.t_min, &mut buf.scratch);
        let app = appearance[f];
        let pred = apply_appearance(comp.intensity, app.log_gain as f32, app.offset as f32);
        let err = pred - task.target;
        let weight = mp.loss_weight(f);
        out.sq_err += (weight * err) as f64 * err as f64;
        let d_pred = 2.0 * weight * err * inv_n_rays;
        let (d_c, d_lg, d_off) = appearance_backward(comp.intensity, app.log_gain as f32, d_pred);
        let (prior, d_alpha) = alpha_priors(&comp, task, mp, inv_n_rays);
        out.prior += prior as f64;
        let n = buf.sigma.len();
        buf.d_sigma.resize(n, 0.0);
        buf.d_radiance.resize(n, 0.0);
        composite_backward(
            Samples { sigma: &buf.sigma, radiance: &buf.radiance, delta: &buf.delta, z: &buf.z },
            &comp,
            &buf.scratch,
            OutputGrad { intensity: d_c, depth: 0.0, alpha: d_alpha },
            &mut buf.d_sigma,
            &mut buf.d_radiance,
        );
        let mut g0 = [0.0f64; 3];
        let mut g1 = [0.0f64; 3];
        // ∂L/∂(unit direction) through the view-dependent radiance.
        let mut g_dir = [0.0f64; 3];
        let dir = unit_dir(&ray);
        for k in 0..comp.n_used {
            let (loc, e) = buf.evals[k];
            let (ds, dc) = (buf.d_sigma[k], buf.d_radiance[k]);
            if mp.field_grads {
                out.grid.push(GridGradRecord { loc, d_raw: [ds * e.d_sigma_draw, dc * e.d_radiance_draw], dir });
            }
            if mp.camera_grads {
                let z = buf.z[k] as f64;
                for a in 0..3 {
                    let gx = (ds * e.d_sigma_dx[a] + dc * e.d_radiance_dx[a]) as f64;
                    g0[a] += gx;
                    g1[a] += z * gx;
                    g_dir[a] += (dc * e.d_radiance_draw * e.d_pre_ddir[a]) as f64;
                }
            }
        }
        if mp.camera_grads && grid.n_view_coeffs() > 0 {
            // The field sees d/|d|: ∂L/∂d = (I − n nᵀ) ∂L/∂n / |d|.
            let dn = dot(ray.d, ray.d).sqrt();
            let nrm = [ray.d[0] / dn, ray.d[1] / dn, ray.d[2] / dn];
            let proj = dot(nrm, g_dir);
            for a in 0..3 {
                g1[a] += (g_dir[a] - nrm[a] * proj) / dn;
            }
        }
        let grad =
            if mp.camera_grads { cam.ray_backward(u, v, mp.width, mp.height, g0, g1) } else { CameraGrad::default() };
        out.cam.push(CamRecord { frame: task.frame, grad, d_log_gain: d_lg as f64, d_offset: d_off as f64 });
    }
    out
}

/// Render a chunk of rays through any field (forward only, no appearance applied), with each
/// ray's median depth filled in (the training chunks skip it: no loss reads it).
pub fn render_chunk(
    field: &Field,
    occ: Option<&Occupancy>,
    cams: &[Camera],
    tasks: &[RayTask],
    mp: &MarchParams,
) -> Vec<Composite> {
    match field {
        Field::Grid(grid) => {
            let mut buf = RayBuf::default();
            tasks
                .iter()
                .map(|t| {
                    let ray = cams[t.frame as usize].ray(t.u as f64, t.v as f64, mp.width, mp.height);
                    march_grid(grid, occ, &ray, mp, t.jitter, &mut buf);
                    let c =
                        composite_forward(&buf.sigma, &buf.radiance, &buf.delta, &buf.z, mp.t_min, &mut buf.scratch);
                    with_median_depth(c, &buf.scratch, &buf.z)
                })
                .collect()
        }
        Field::Mlp(mlp) => {
            let batch = MlpBatch::gather(occ, cams, tasks, mp);
            let mut cache = MlpCache::default();
            let (sigma, radiance) = mlp.forward(&batch.x, &batch.dir, &mp.c2f, &mut cache);
            let mut scratch = CompositeScratch::default();
            (0..tasks.len())
                .map(|r| {
                    let s = batch.ranges[r].clone();
                    let delta = vec![mp.step; s.len()];
                    let c = composite_forward(
                        &sigma[s.clone()],
                        &radiance[s.clone()],
                        &delta,
                        &batch.z[s.clone()],
                        mp.t_min,
                        &mut scratch,
                    );
                    with_median_depth(c, &scratch, &batch.z[s])
                })
                .collect()
        }
    }
}

/// The samples of a chunk of rays, flattened for a batched MLP evaluation.
struct MlpBatch {
    rays: Vec<Ray>,
    x: Vec<[f32; 3]>,
    dir: Vec<[f32; 3]>,
    z: Vec<f32>,
    ranges: Vec<std::ops::Range<usize>>,
}

impl MlpBatch {
    fn gather(occ: Option<&Occupancy>, cams: &[Camera], tasks: &[RayTask], mp: &MarchParams) -> MlpBatch {
        let mut b = MlpBatch { rays: Vec::new(), x: Vec::new(), dir: Vec::new(), z: Vec::new(), ranges: Vec::new() };
        for t in tasks {
            let ray = cams[t.frame as usize].ray(t.u as f64, t.v as f64, mp.width, mp.height);
            let dn = dot(ray.d, ray.d).sqrt();
            let dir = [(ray.d[0] / dn) as f32, (ray.d[1] / dn) as f32, (ray.d[2] / dn) as f32];
            let start = b.x.len();
            for k in lattice_range(&ray, mp.step, t.jitter) {
                let z = ray.z_near + (k as f64 + t.jitter as f64) * mp.step as f64;
                let x = point(&ray, z);
                if occ.is_some_and(|o| !o.occupied(x)) {
                    continue;
                }
                b.x.push(x);
                b.dir.push(dir);
                b.z.push(z as f32);
            }
            b.ranges.push(start..b.x.len());
            b.rays.push(ray);
        }
        b
    }
}

/// Forward and backward of a chunk of training rays through the MLP field.
pub fn mlp_train_chunk(
    mlp: &Mlp,
    occ: Option<&Occupancy>,
    cams: &[Camera],
    appearance: &[Appearance],
    tasks: &[RayTask],
    mp: &MarchParams,
    inv_n_rays: f32,
) -> ChunkOut {
    let batch = MlpBatch::gather(occ, cams, tasks, mp);
    let mut cache = MlpCache::default();
    let (sigma, radiance) = mlp.forward(&batch.x, &batch.dir, &mp.c2f, &mut cache);
    let n = sigma.len();
    let mut d_sigma = vec![0.0f32; n];
    let mut d_radiance = vec![0.0f32; n];
    let mut out = ChunkOut { n_samples: n as u64, ..Default::default() };
    let mut scratch = CompositeScratch::default();
    let mut d_app = Vec::with_capacity(tasks.len());
    for (r, task) in tasks.iter().enumerate() {
        let s = batch.ranges[r].clone();
        let delta = vec![mp.step; s.len()];
        let comp = composite_forward(
            &sigma[s.clone()],
            &radiance[s.clone()],
            &delta,
            &batch.z[s.clone()],
            mp.t_min,
            &mut scratch,
        );
        let app = appearance[task.frame as usize];
        let pred = apply_appearance(comp.intensity, app.log_gain as f32, app.offset as f32);
        let err = pred - task.target;
        let weight = mp.loss_weight(task.frame as usize);
        out.sq_err += (weight * err) as f64 * err as f64;
        let (d_c, d_lg, d_off) =
            appearance_backward(comp.intensity, app.log_gain as f32, 2.0 * weight * err * inv_n_rays);
        d_app.push((d_lg as f64, d_off as f64));
        let (prior, d_alpha) = alpha_priors(&comp, task, mp, inv_n_rays);
        out.prior += prior as f64;
        composite_backward(
            Samples { sigma: &sigma[s.clone()], radiance: &radiance[s.clone()], delta: &delta, z: &batch.z[s.clone()] },
            &comp,
            &scratch,
            OutputGrad { intensity: d_c, depth: 0.0, alpha: d_alpha },
            &mut d_sigma[s.clone()],
            &mut d_radiance[s],
        );
    }
    let (dx, ddir) = if mp.field_grads {
        out.mlp_grad = vec![0.0f32; mlp.n_params()];
        mlp.backward(&cache, &mp.c2f, &d_sigma, &d_radiance, &mut out.mlp_grad)
    } else {
        mlp.backward_inputs(&cache, &mp.c2f, &d_sigma, &d_radiance)
    };
    for (r, task) in tasks.iter().enumerate() {
        let ray = &batch.rays[r];
        let mut grad = CameraGrad::default();
        if mp.camera_grads {
            let mut g0 = [0.0f64; 3];
            let mut g1 = [0.0f64; 3];
            let mut gdir = [0.0f64; 3];
            for k in batch.ranges[r].clone() {
                let z = batch.z[k] as f64;
                for a in 0..3 {
                    g0[a] += dx[k][a] as f64;
                    g1[a] += z * dx[k][a] as f64;
                    gdir[a] += ddir[k][a] as f64;
                }
            }
            // The network sees d/|d|: ∂L/∂d = (I − n nᵀ) ∂L/∂n / |d|.
            let dn = dot(ray.d, ray.d).sqrt();
            let nrm = [ray.d[0] / dn, ray.d[1] / dn, ray.d[2] / dn];
            let proj = dot(nrm, gdir);
            for a in 0..3 {
                g1[a] += (gdir[a] - nrm[a] * proj) / dn;
            }
            grad = cams[task.frame as usize].ray_backward(task.u as f64, task.v as f64, mp.width, mp.height, g0, g1);
        }
        out.cam.push(CamRecord { frame: task.frame, grad, d_log_gain: d_app[r].0, d_offset: d_app[r].1 });
    }
    out
}
