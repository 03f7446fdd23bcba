//! One training run on the device: the grid's values, its gradient (with a touched flag per
//! vertex), the Adam moments and the occupancy bitfield live in device buffers for the whole run;
//! a step uploads only its rays and the frames' cameras (a few hundred KiB) and reads back only
//! the loss sums and per-frame camera sums (`DeviceStep`). The host model is brought up to date
//! (`download_into`) only for checkpoints, grid growth and the end of the run; NaN rollback keeps
//! its snapshot on the device (`snapshot` / `restore_snapshot`).
//!
//! Per-vertex arrays hold the grid's `channels` values per vertex (2 view-independent, 5 or 10 with
//! spherical harmonics of degree 1 or 2): values and the Adam moments 4·C bytes per vertex, the
//! gradient C floats plus the touched flag. The kernels read C from their uniform.
//!
//! Buffers over a binding's cap: every per-vertex array is split into two pages (`Paged`),
//! vertices [0, page_vertices) and the rest, which the kernels address through one helper; the
//! page size is set by the widest array, the gradient (a 128³ grid of 10 channels is 88 MiB of
//! gradient, one page under lavapipe's 128 MiB cap). The per-sample scratch of the train kernel is
//! bounded by dispatching rays in batches. This module owns no numerics of its own beyond the host
//! half of the camera gradient (`camera_grad`) and the per-channel bias-corrected step sizes.
//! The file is long because it is one type whose methods are the host halves of every kernel
//! (buffers, uniforms, dispatch, read-back), each beside the others it shares device state with.

use std::sync::mpsc;

use bytemuck::Pod;

use super::context::GpuContext;
use super::layout::*;
use super::GpuError;
use crate::train::adam::AdamParams;
use crate::train::camera::{Camera, CameraGrad, BOX_HALF_DIAGONAL};
use crate::train::composite::Composite;
use crate::train::cpu::{CamRecord, ChunkOut, MarchParams, RayTask};
use crate::train::field::grid::{DenseGrid, MAX_CHANNELS};
use crate::train::field::Field;
use crate::train::model::{Appearance, Model};
use crate::train::occupancy::Occupancy;

const WG: u32 = 64;

/// The host's decisions for one field update (learning rates, Adam step count, clipping, TV).
#[derive(Clone, Debug, PartialEq)]
pub struct FieldStep {
    /// Learning rate of each grid channel, as `AdamState::step_sparse_channels` takes them
    /// (`run::grid_channel_lrs`): one per channel, or a single one for all.
    pub channel_lr: Vec<f64>,
    /// Adam's step count after this step (bias correction), as `AdamState::t` would be.
    pub adam_t: u64,
    pub hp: AdamParams,
    pub max_norm: f64,
    pub tv_density: f32,
    pub tv_radiance: f32,
}

/// What a step sends back: the loss sums and camera records the CPU's chunks would carry (with no
/// grid records: the field gradient stayed on the device) and the field gradient's norm.
#[derive(Clone, Debug)]
pub struct DeviceStep {
    pub chunk: ChunkOut,
    pub field_grad_norm: f64,
}

/// A per-vertex array split over two buffers (the second a 16-byte placeholder when one suffices).
struct Paged {
    a: wgpu::Buffer,
    b: wgpu::Buffer,
}

/// A buffer that grows to the largest size asked of it.
struct Slot {
    label: &'static str,
    usage: wgpu::BufferUsages,
    buf: Option<wgpu::Buffer>,
}

impl Slot {
    fn new(label: &'static str, usage: wgpu::BufferUsages) -> Slot {
        Slot { label, usage, buf: None }
    }

    fn ensure(&mut self, device: &wgpu::Device, size: u64) {
        let size = size.max(16).next_multiple_of(16);
        if self.buf.as_ref().is_none_or(|b| b.size() < size) {
            self.buf = Some(device.create_buffer(&wgpu::BufferDescriptor {
                label: Some(self.label),
                size,
                usage: self.usage,
                mapped_at_creation: false,
            }));
        }
    }

    fn get(&self) -> Result<&wgpu::Buffer, GpuError> {
        self.buf.as_ref().ok_or_else(|| GpuError::Runtime(format!("buffer {} used before allocation", self.label)))
    }
}

struct Snapshot {
    values: Paged,
    m: Paged,
    v: Paged,
    occ: wgpu::Buffer,
}

/// The device side of one training run of a grid field.
pub struct GpuSession {
    ctx: &'static GpuContext,
    res: usize,
    /// Values per vertex of the resident grid.
    channels: usize,
    n_vertices: usize,
    page_vertices: usize,
    values: Paged,
    grad: Paged,
    m: Paged,
    v: Paged,
    occ: wgpu::Buffer,
    occ_tmp: wgpu::Buffer,
    occ_res: usize,
    occ_words: usize,
    snapshot: Option<Snapshot>,
    n_frames: usize,
    stats: wgpu::Buffer,
    stats_readback: wgpu::Buffer,
    frames: Slot,
    tasks: Slot,
    rays: Slot,
    samples: Slot,
    composites: Slot,
    march_u: wgpu::Buffer,
    tv_u: wgpu::Buffer,
    norm_u: wgpu::Buffer,
    adam_u: wgpu::Buffer,
    occ_u: wgpu::Buffer,
}

const STORAGE: wgpu::BufferUsages =
    wgpu::BufferUsages::STORAGE.union(wgpu::BufferUsages::COPY_DST).union(wgpu::BufferUsages::COPY_SRC);
const UNIFORM: wgpu::BufferUsages = wgpu::BufferUsages::UNIFORM.union(wgpu::BufferUsages::COPY_DST);

impl GpuSession {
    /// Upload a grid model (field, Adam moments, occupancy) and allocate the run's buffers.
    pub fn new(ctx: &'static GpuContext, model: &Model) -> Result<GpuSession, GpuError> {
        let Field::Grid(grid) = &model.field else {
            return Err(GpuError::Unsupported(
                "the mlp field has no GPU kernels (only field = \"grid\" does); use backend = \"cpu\"".into(),
            ));
        };
        let device = &ctx.device;
        let buffer = |label, size: u64, usage| {
            device.create_buffer(&wgpu::BufferDescriptor {
                label: Some(label),
                size: size.max(16),
                usage,
                mapped_at_creation: false,
            })
        };
        let n_frames = model.cameras.n_frames();
        let stats_bytes = ((STAT_FRAMES + FRAME_STATS * n_frames) * 4) as u64;
        let mut s = GpuSession {
            ctx,
            res: 0,
            channels: 0,
            n_vertices: 0,
            page_vertices: 0,
            values: Paged { a: buffer("values", 16, STORAGE), b: buffer("values", 16, STORAGE) },
            grad: Paged { a: buffer("grad", 16, STORAGE), b: buffer("grad", 16, STORAGE) },
            m: Paged { a: buffer("adam_m", 16, STORAGE), b: buffer("adam_m", 16, STORAGE) },
            v: Paged { a: buffer("adam_v", 16, STORAGE), b: buffer("adam_v", 16, STORAGE) },
            occ: buffer("occupancy", 16, STORAGE),
            occ_tmp: buffer("occupancy_undilated", 16, STORAGE),
            occ_res: 0,
            occ_words: 0,
            snapshot: None,
            n_frames,
            stats: buffer("stats", stats_bytes, STORAGE),
            stats_readback: buffer(
                "stats_readback",
                stats_bytes,
                wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
            ),
            frames: Slot::new("frames", STORAGE),
            tasks: Slot::new("tasks", STORAGE),
            rays: Slot::new("rays", STORAGE),
            samples: Slot::new("samples", STORAGE),
            composites: Slot::new("composites", STORAGE),
            march_u: buffer("march", std::mem::size_of::<MarchUniform>() as u64, UNIFORM),
            tv_u: buffer("tv", std::mem::size_of::<TvUniform>() as u64, UNIFORM),
            norm_u: buffer("norm", std::mem::size_of::<NormUniform>() as u64, UNIFORM),
            adam_u: buffer("adam", std::mem::size_of::<AdamUniform>() as u64, UNIFORM),
            occ_u: buffer("occ", std::mem::size_of::<OccUniform>() as u64, UNIFORM),
        };
        s.upload_grid(grid, &model.optim.field.m, &model.optim.field.v, &model.occupancy)?;
        Ok(s)
    }

    pub fn context(&self) -> &'static GpuContext {
        self.ctx
    }

    /// Vertices in the first page (the split point of every per-vertex array).
    pub fn page_vertices(&self) -> usize {
        self.page_vertices
    }

    /// Values per vertex of the resident grid.
    pub fn channels(&self) -> usize {
        self.channels
    }

    /// Bytes per vertex of the values and of each Adam moment.
    fn value_stride(&self) -> u64 {
        4 * self.channels as u64
    }

    /// Bytes per vertex of the gradient.
    fn grad_stride_bytes(&self) -> u64 {
        4 * grad_stride(self.channels) as u64
    }

    /// Replace the device state with the model's (after grid growth, or to start over).
    pub fn upload(&mut self, model: &Model) -> Result<(), GpuError> {
        let Field::Grid(grid) = &model.field else {
            return Err(GpuError::Unsupported("the mlp field has no GPU kernels".into()));
        };
        self.upload_grid(grid, &model.optim.field.m, &model.optim.field.v, &model.occupancy)
    }

    fn paged(&self, label: &'static str, stride_bytes: u64) -> Paged {
        let pv = self.page_vertices as u64;
        let rest = (self.n_vertices - self.page_vertices) as u64;
        let make = |n: u64| {
            self.ctx.device.create_buffer(&wgpu::BufferDescriptor {
                label: Some(label),
                size: (n * stride_bytes).max(16),
                usage: STORAGE,
                mapped_at_creation: false,
            })
        };
        Paged { a: make(pv), b: make(rest) }
    }

    fn write_paged<T: Pod>(&self, p: &Paged, data: &[T], per_vertex: usize) {
        let split = self.page_vertices * per_vertex;
        self.ctx.queue.write_buffer(&p.a, 0, bytemuck::cast_slice(&data[..split]));
        if data.len() > split {
            self.ctx.queue.write_buffer(&p.b, 0, bytemuck::cast_slice(&data[split..]));
        }
    }

    fn upload_grid(&mut self, grid: &DenseGrid, m: &[f32], v: &[f32], occ: &Occupancy) -> Result<(), GpuError> {
        let nc = grid.channels;
        if !(2..=MAX_CHANNELS).contains(&nc) || !grid.values.len().is_multiple_of(nc) {
            return Err(GpuError::Unsupported(format!("a grid of {nc} channels per vertex")));
        }
        let n = grid.n_vertices();
        if m.len() != nc * n || v.len() != nc * n {
            return Err(GpuError::Runtime(format!(
                "Adam state has {} moments for {} grid parameters",
                m.len(),
                nc * n
            )));
        }
        // The gradient is the widest per-vertex array (C + 1 floats): it sets the page size.
        let grad_bytes = 4 * grad_stride(nc) as u64;
        let per_page = (self.ctx.page_bytes / grad_bytes) as usize;
        if n > 2 * per_page {
            return Err(GpuError::TooLarge(format!(
                "a {}³ grid of {nc} channels needs {} MiB per gradient binding in two pages; the adapter allows {} MiB",
                grid.res,
                (n as u64 * grad_bytes).div_ceil(2) >> 20,
                self.ctx.page_bytes >> 20
            )));
        }
        if self.res != grid.res || self.channels != nc {
            self.res = grid.res;
            self.channels = nc;
            self.n_vertices = n;
            self.page_vertices = n.min(per_page);
            self.values = self.paged("values", self.value_stride());
            self.grad = self.paged("grad", self.grad_stride_bytes());
            self.m = self.paged("adam_m", self.value_stride());
            self.v = self.paged("adam_v", self.value_stride());
            self.snapshot = None;
        }
        self.write_paged(&self.values, &grid.values, nc);
        self.write_paged(&self.m, m, nc);
        self.write_paged(&self.v, v, nc);
        let mut enc = self.ctx.device.create_command_encoder(&Default::default());
        enc.clear_buffer(&self.grad.a, 0, None);
        enc.clear_buffer(&self.grad.b, 0, None);
        self.ctx.queue.submit([enc.finish()]);
        self.upload_occupancy(occ);
        Ok(())
    }

    fn upload_occupancy(&mut self, occ: &Occupancy) {
        // u64 words in little-endian order are exactly the kernels' u32 words.
        let words = occ.bits.len() * 2;
        if words != self.occ_words {
            let make = |label| {
                self.ctx.device.create_buffer(&wgpu::BufferDescriptor {
                    label: Some(label),
                    size: (words as u64 * 4).max(16),
                    usage: STORAGE,
                    mapped_at_creation: false,
                })
            };
            self.occ = make("occupancy");
            self.occ_tmp = make("occupancy_undilated");
            self.occ_words = words;
        }
        self.occ_res = occ.res;
        self.ctx.queue.write_buffer(&self.occ, 0, bytemuck::cast_slice(&occ.bits));
    }

    /// Bring the host model's field, Adam moments and occupancy up to date with the device.
    pub fn download_into(&self, model: &mut Model) -> Result<(), GpuError> {
        let values: Vec<f32> = self.read_paged(&self.values, self.value_stride())?;
        let m: Vec<f32> = self.read_paged(&self.m, self.value_stride())?;
        let v: Vec<f32> = self.read_paged(&self.v, self.value_stride())?;
        let bits: Vec<u64> = self.read(&self.occ, self.occ_words as u64 * 4)?;
        match &mut model.field {
            Field::Grid(g) if g.res == self.res && g.channels == self.channels => g.values = values,
            _ => return Err(GpuError::Runtime("the host model's field no longer matches the device's".into())),
        }
        model.optim.field.m = m;
        model.optim.field.v = v;
        model.occupancy = Occupancy::from_bits(self.occ_res, bits);
        Ok(())
    }

    /// The resident grid (for growth, which resamples on the host: twice per run).
    pub fn download_grid(&self) -> Result<DenseGrid, GpuError> {
        Ok(DenseGrid {
            res: self.res,
            channels: self.channels,
            values: self.read_paged(&self.values, self.value_stride())?,
        })
    }

    /// Keep a device copy of the field, moments and occupancy for `restore_snapshot`.
    pub fn snapshot(&mut self) {
        let snap = match self.snapshot.take() {
            Some(s) => s,
            None => Snapshot {
                values: self.paged("snapshot_values", self.value_stride()),
                m: self.paged("snapshot_m", self.value_stride()),
                v: self.paged("snapshot_v", self.value_stride()),
                occ: self.ctx.device.create_buffer(&wgpu::BufferDescriptor {
                    label: Some("snapshot_occupancy"),
                    size: self.occ.size(),
                    usage: STORAGE,
                    mapped_at_creation: false,
                }),
            },
        };
        let mut enc = self.ctx.device.create_command_encoder(&Default::default());
        for (src, dst) in [(&self.values, &snap.values), (&self.m, &snap.m), (&self.v, &snap.v)] {
            enc.copy_buffer_to_buffer(&src.a, 0, &dst.a, 0, None);
            enc.copy_buffer_to_buffer(&src.b, 0, &dst.b, 0, None);
        }
        enc.copy_buffer_to_buffer(&self.occ, 0, &snap.occ, 0, None);
        self.ctx.queue.submit([enc.finish()]);
        self.snapshot = Some(snap);
    }

    /// Return to the last `snapshot` (NaN rollback) and clear the gradient.
    pub fn restore_snapshot(&mut self) -> Result<(), GpuError> {
        let snap = self.snapshot.as_ref().ok_or_else(|| GpuError::Runtime("no device snapshot to restore".into()))?;
        let mut enc = self.ctx.device.create_command_encoder(&Default::default());
        for (dst, src) in [(&self.values, &snap.values), (&self.m, &snap.m), (&self.v, &snap.v)] {
            enc.copy_buffer_to_buffer(&src.a, 0, &dst.a, 0, None);
            enc.copy_buffer_to_buffer(&src.b, 0, &dst.b, 0, None);
        }
        enc.copy_buffer_to_buffer(&snap.occ, 0, &self.occ, 0, None);
        enc.clear_buffer(&self.grad.a, 0, None);
        enc.clear_buffer(&self.grad.b, 0, None);
        self.ctx.queue.submit([enc.finish()]);
        Ok(())
    }

    /// One whole field step: rays, forward + backward with the gradient scattered on the device,
    /// TV, clipping and the sparse Adam update; returns the loss and camera sums.
    pub fn train_step(
        &mut self,
        cams: &[Camera],
        appearance: &[Appearance],
        tasks: &[RayTask],
        mp: &MarchParams,
        use_occupancy: bool,
        step: &FieldStep,
    ) -> Result<DeviceStep, GpuError> {
        self.backward(cams, appearance, tasks, mp, use_occupancy)?;
        if step.tv_density != 0.0 || step.tv_radiance != 0.0 {
            self.add_tv_grad(step.tv_density, step.tv_radiance)?;
        }
        self.step_sparse(step)?;
        self.read_step(cams, mp)
    }

    fn march_uniform(&self, n_rays: usize, mp: &MarchParams, use_occupancy: bool) -> MarchUniform {
        MarchUniform {
            n_rays: n_rays as u32,
            ray_offset: 0,
            max_samples: max_samples(mp.step),
            res: self.res as u32,
            step: mp.step,
            t_min: mp.t_min,
            width: mp.width as u32,
            height: mp.height as u32,
            bg_alpha_weight: mp.bg_alpha_weight,
            opacity_weight: mp.opacity_weight,
            channels: self.channels as u32,
            inv_n_rays: 1.0 / n_rays.max(1) as f32,
            camera_grads: mp.camera_grads as u32,
            occ_res: self.occ_res as u32,
            use_occ: use_occupancy as u32,
            page_vertices: self.page_vertices as u32,
            n_frames: self.n_frames as u32,
            pad: [0; 3],
        }
    }

    /// Upload frames and tasks and generate rays (`ray` kernel) into `self.rays`.
    fn encode_rays(
        &mut self,
        cams: &[Camera],
        appearance: &[Appearance],
        tasks: &[RayTask],
        mp: &MarchParams,
        mu: &MarchUniform,
        enc: &mut wgpu::CommandEncoder,
    ) -> Result<(), GpuError> {
        if cams.len() != self.n_frames || appearance.len() != self.n_frames {
            return Err(GpuError::Runtime(format!(
                "{} cameras and {} appearances for a session of {} frames",
                cams.len(),
                appearance.len(),
                self.n_frames
            )));
        }
        if let Some(t) = tasks.iter().find(|t| t.frame as usize >= self.n_frames) {
            return Err(GpuError::Runtime(format!("ray of frame {} in a pass of {}", t.frame, self.n_frames)));
        }
        // The per-frame loss terms are resolved here (an empty list means 1 and `bg_threshold`).
        let frames: Vec<GpuFrame> = cams
            .iter()
            .zip(appearance)
            .enumerate()
            .map(|(f, (c, a))| {
                Ok(GpuFrame {
                    loss_weight: mp.loss_weight(f),
                    sky_below: mp.sky_threshold(f),
                    ..gpu_frame(c, a, mp.width, mp.height)?
                })
            })
            .collect::<Result<_, GpuError>>()?;
        let gtasks: Vec<GpuTask> = tasks
            .iter()
            .map(|t| GpuTask { frame: t.frame, u: t.u, v: t.v, target: t.target, jitter: t.jitter, pad: [0; 3] })
            .collect();
        let rays_bytes = tasks.len() as u64 * std::mem::size_of::<GpuRay>() as u64;
        if rays_bytes > self.ctx.max_binding_bytes {
            return Err(GpuError::TooLarge(format!("{} rays in one call exceed a binding", tasks.len())));
        }
        let device = &self.ctx.device;
        self.frames.ensure(device, std::mem::size_of_val(frames.as_slice()) as u64);
        self.tasks.ensure(device, std::mem::size_of_val(gtasks.as_slice()) as u64);
        self.rays.ensure(device, rays_bytes);
        let q = &self.ctx.queue;
        q.write_buffer(self.frames.get()?, 0, bytemuck::cast_slice(&frames));
        q.write_buffer(self.tasks.get()?, 0, bytemuck::cast_slice(&gtasks));
        q.write_buffer(&self.march_u, 0, bytemuck::bytes_of(mu));
        let bg = self
            .bind(&self.ctx.pipelines.ray, &[&self.march_u, self.frames.get()?, self.tasks.get()?, self.rays.get()?]);
        let mut pass = enc.begin_compute_pass(&Default::default());
        self.dispatch(&mut pass, &self.ctx.pipelines.ray, &bg, tasks.len());
        Ok(())
    }

    /// The `ray` kernel alone (for the parity tests).
    pub fn rays(&mut self, cams: &[Camera], tasks: &[RayTask], mp: &MarchParams) -> Result<Vec<GpuRay>, GpuError> {
        let app = vec![Appearance::default(); cams.len()];
        let mu = self.march_uniform(tasks.len(), mp, false);
        let scope = self.ctx.device.push_error_scope(wgpu::ErrorFilter::Validation);
        let mut enc = self.ctx.device.create_command_encoder(&Default::default());
        self.encode_rays(cams, &app, tasks, mp, &mu, &mut enc)?;
        self.ctx.queue.submit([enc.finish()]);
        check(scope)?;
        self.read(self.rays.get()?, (tasks.len() * std::mem::size_of::<GpuRay>()) as u64)
    }

    /// Forward and backward of a batch of training rays: the gradient accumulates in the
    /// device's gradient buffer and the sums in the statistics buffer (`read_step` reads them).
    pub fn backward(
        &mut self,
        cams: &[Camera],
        appearance: &[Appearance],
        tasks: &[RayTask],
        mp: &MarchParams,
        use_occupancy: bool,
    ) -> Result<(), GpuError> {
        let mut mu = self.march_uniform(tasks.len(), mp, use_occupancy);
        let per_ray = mu.max_samples as u64 * SAMPLE_BYTES;
        let max_batch = (self.ctx.scratch_bytes / per_ray).min(WG as u64 * self.ctx.max_workgroups_per_dim as u64);
        let batch = (tasks.len() as u64).min(max_batch).max(1) as usize;
        self.samples.ensure(&self.ctx.device, batch as u64 * per_ray);
        let scope = self.ctx.device.push_error_scope(wgpu::ErrorFilter::Validation);
        let mut enc = self.ctx.device.create_command_encoder(&Default::default());
        enc.clear_buffer(&self.stats, 0, None);
        self.encode_rays(cams, appearance, tasks, mp, &mu, &mut enc)?;
        let frames = self.frames.get()?;
        let bg = self.bind(
            &self.ctx.pipelines.grid_train_chunk,
            &[
                &self.march_u,
                frames,
                self.rays.get()?,
                &self.occ,
                &self.values.a,
                &self.values.b,
                &self.grad.a,
                &self.grad.b,
                self.samples.get()?,
                &self.stats,
            ],
        );
        // The first batch shares the submission (and uniform) of the ray kernel. Later batches
        // reuse the sample scratch, so each gets its own submission with the uniform rewritten in
        // between (a write lands before the next submit): `ray_offset` is the batch's first ray
        // and `n_rays` its end, while the inverse ray count stays that of the whole step.
        let mut offset = 0;
        while offset < tasks.len() {
            let n = batch.min(tasks.len() - offset);
            if offset > 0 {
                let done = std::mem::replace(&mut enc, self.ctx.device.create_command_encoder(&Default::default()));
                self.ctx.queue.submit([done.finish()]);
                mu.ray_offset = offset as u32;
                mu.n_rays = (offset + n) as u32;
                self.ctx.queue.write_buffer(&self.march_u, 0, bytemuck::bytes_of(&mu));
            } else if n < tasks.len() {
                // The ray kernel needs every ray; the first batch ends earlier.
                let done = std::mem::replace(&mut enc, self.ctx.device.create_command_encoder(&Default::default()));
                self.ctx.queue.submit([done.finish()]);
                mu.n_rays = n as u32;
                self.ctx.queue.write_buffer(&self.march_u, 0, bytemuck::bytes_of(&mu));
            }
            let mut pass = enc.begin_compute_pass(&Default::default());
            pass.set_pipeline(&self.ctx.pipelines.grid_train_chunk);
            pass.set_bind_group(0, &bg, &[]);
            pass.dispatch_workgroups((n as u32).div_ceil(WG), 1, 1);
            drop(pass);
            offset += n;
        }
        self.ctx.queue.submit([enc.finish()]);
        check(scope)
    }

    /// The `add_tv_grad` kernel on the gradient accumulated so far.
    pub fn add_tv_grad(&mut self, w_density: f32, w_radiance: f32) -> Result<(), GpuError> {
        let u = TvUniform {
            res: self.res as u32,
            page_vertices: self.page_vertices as u32,
            n_vertices: self.n_vertices as u32,
            channels: self.channels as u32,
            w_density,
            w_radiance,
            pad1: [0.0; 2],
        };
        self.ctx.queue.write_buffer(&self.tv_u, 0, bytemuck::bytes_of(&u));
        let p = &self.ctx.pipelines.add_tv_grad;
        let bg = self.bind(p, &[&self.tv_u, &self.values.a, &self.values.b, &self.grad.a, &self.grad.b]);
        self.run(p, &bg, self.n_vertices)
    }

    /// `clip_norm_f32` then `step_sparse`: clip by the norm and update the touched vertices, channel
    /// ch with the learning rate `step.channel_lr[ch]` (or the single one given).
    pub fn step_sparse(&mut self, step: &FieldStep) -> Result<(), GpuError> {
        let nc = self.channels;
        let lrs = &step.channel_lr;
        if !(lrs.len() == 1 || lrs.len() == nc) {
            return Err(GpuError::Runtime(format!("{} learning rates for a grid of {nc} channels", lrs.len())));
        }
        let t = step.adam_t.min(i32::MAX as u64) as i32;
        let bc1 = 1.0 - step.hp.beta1.powi(t);
        let bc2 = 1.0 - step.hp.beta2.powi(t);
        // `step_sparse_channels`' step sizes, in f64 then rounded, per channel.
        let mut steps = [0.0f32; ADAM_MAX_CHANNELS];
        for (ch, s) in steps.iter_mut().enumerate().take(nc) {
            *s = (lrs[ch % lrs.len()] * bc2.sqrt() / bc1) as f32;
        }
        let nu = NormUniform {
            page_vertices: self.page_vertices as u32,
            n_vertices: self.n_vertices as u32,
            channels: nc as u32,
            pad: 0,
        };
        let au = AdamUniform {
            page_vertices: self.page_vertices as u32,
            n_vertices: self.n_vertices as u32,
            channels: nc as u32,
            pad: 0,
            eps: (step.hp.eps * bc2.sqrt()) as f32,
            beta1: step.hp.beta1 as f32,
            beta2: step.hp.beta2 as f32,
            max_norm: step.max_norm as f32,
            steps,
        };
        let q = &self.ctx.queue;
        q.write_buffer(&self.norm_u, 0, bytemuck::bytes_of(&nu));
        q.write_buffer(&self.adam_u, 0, bytemuck::bytes_of(&au));
        let pn = &self.ctx.pipelines.clip_norm_f32;
        let pa = &self.ctx.pipelines.step_sparse;
        let bn = self.bind(pn, &[&self.norm_u, &self.grad.a, &self.grad.b, &self.stats]);
        let ba = self.bind(
            pa,
            &[
                &self.adam_u,
                &self.values.a,
                &self.values.b,
                &self.grad.a,
                &self.grad.b,
                &self.m.a,
                &self.m.b,
                &self.v.a,
                &self.v.b,
                &self.stats,
            ],
        );
        let scope = self.ctx.device.push_error_scope(wgpu::ErrorFilter::Validation);
        let mut enc = self.ctx.device.create_command_encoder(&Default::default());
        {
            let mut pass = enc.begin_compute_pass(&Default::default());
            self.dispatch(&mut pass, pn, &bn, self.n_vertices);
        }
        {
            let mut pass = enc.begin_compute_pass(&Default::default());
            self.dispatch(&mut pass, pa, &ba, self.n_vertices);
        }
        self.ctx.queue.submit([enc.finish()]);
        check(scope)
    }

    /// Read the step's sums and turn them into the chunk the CPU path would have merged.
    pub fn read_step(&mut self, cams: &[Camera], mp: &MarchParams) -> Result<DeviceStep, GpuError> {
        let n = STAT_FRAMES + FRAME_STATS * self.n_frames;
        let mut enc = self.ctx.device.create_command_encoder(&Default::default());
        enc.copy_buffer_to_buffer(&self.stats, 0, &self.stats_readback, 0, (n * 4) as u64);
        self.ctx.queue.submit([enc.finish()]);
        let stats: Vec<f32> = map_read(&self.ctx.device, &self.stats_readback, (n * 4) as u64)?;
        let mut chunk = ChunkOut {
            sq_err: stats[STAT_SQ_ERR] as f64,
            prior: stats[STAT_PRIOR] as f64,
            n_samples: stats[STAT_N_SAMPLES] as u64,
            ..Default::default()
        };
        for (f, cam) in cams.iter().enumerate() {
            let s = &stats[STAT_FRAMES + FRAME_STATS * f..STAT_FRAMES + FRAME_STATS * (f + 1)];
            let grad = if mp.camera_grads { camera_grad(cam, mp.width, mp.height, s) } else { CameraGrad::default() };
            chunk.cam.push(CamRecord { frame: f as u32, grad, d_log_gain: s[18] as f64, d_offset: s[19] as f64 });
        }
        Ok(DeviceStep { chunk, field_grad_norm: (stats[STAT_GRAD_SQ] as f64).sqrt() })
    }

    /// Composite rays through the resident field (`ray` + `render_chunk`), in task order.
    pub fn render_rays(
        &mut self,
        cams: &[Camera],
        tasks: &[RayTask],
        mp: &MarchParams,
        use_occupancy: bool,
    ) -> Result<Vec<Composite>, GpuError> {
        let app = vec![Appearance::default(); cams.len()];
        let max_batch = (self.ctx.max_binding_bytes / std::mem::size_of::<GpuRay>() as u64).max(1) as usize;
        let mut out = Vec::with_capacity(tasks.len());
        for batch in tasks.chunks(max_batch) {
            let mu = self.march_uniform(batch.len(), mp, use_occupancy);
            self.composites.ensure(&self.ctx.device, batch.len() as u64 * 16);
            let scope = self.ctx.device.push_error_scope(wgpu::ErrorFilter::Validation);
            let mut enc = self.ctx.device.create_command_encoder(&Default::default());
            self.encode_rays(cams, &app, batch, mp, &mu, &mut enc)?;
            let p = &self.ctx.pipelines.render_chunk;
            let bg = self.bind(
                p,
                &[&self.march_u, self.rays.get()?, &self.occ, &self.values.a, &self.values.b, self.composites.get()?],
            );
            {
                let mut pass = enc.begin_compute_pass(&Default::default());
                self.dispatch(&mut pass, p, &bg, batch.len());
            }
            self.ctx.queue.submit([enc.finish()]);
            check(scope)?;
            let c: Vec<[f32; 4]> = self.read(self.composites.get()?, batch.len() as u64 * 16)?;
            out.extend(c.iter().map(|c| Composite {
                intensity: c[0],
                depth: c[1],
                alpha: c[2],
                n_used: c[3] as usize,
                median_depth: 0.0,
            }));
        }
        Ok(out)
    }

    /// Rebuild the occupancy bitfield from the resident field (`refresh_occupancy` + `dilated`),
    /// with the CPU's σ threshold for `threshold` and sample spacing `step`.
    pub fn refresh_occupancy(&mut self, threshold: f32, step: f32) -> Result<(), GpuError> {
        let cells = self.res - 1;
        let n_words = (cells * cells * cells).div_ceil(64) * 2;
        if n_words != self.occ_words {
            self.upload_occupancy(&Occupancy::empty(cells));
        }
        self.occ_res = cells;
        let u = OccUniform {
            res: self.res as u32,
            page_vertices: self.page_vertices as u32,
            cells: cells as u32,
            n_words: n_words as u32,
            sigma_min: -(1.0 - threshold).ln() / step,
            channels: self.channels as u32,
            pad: [0.0; 2],
        };
        self.ctx.queue.write_buffer(&self.occ_u, 0, bytemuck::bytes_of(&u));
        let pr = &self.ctx.pipelines.refresh_occupancy;
        let pd = &self.ctx.pipelines.dilated;
        let br = self.bind(pr, &[&self.occ_u, &self.values.a, &self.values.b, &self.occ_tmp]);
        let bd = self.bind(pd, &[&self.occ_u, &self.occ_tmp, &self.occ]);
        let scope = self.ctx.device.push_error_scope(wgpu::ErrorFilter::Validation);
        let mut enc = self.ctx.device.create_command_encoder(&Default::default());
        {
            let mut pass = enc.begin_compute_pass(&Default::default());
            self.dispatch(&mut pass, pr, &br, n_words);
        }
        {
            let mut pass = enc.begin_compute_pass(&Default::default());
            self.dispatch(&mut pass, pd, &bd, n_words);
        }
        self.ctx.queue.submit([enc.finish()]);
        check(scope)?;
        // As on the CPU: a field with no occupied cell keeps every cell, or no sample would ever
        // be evaluated again. One read of the bits per refresh (cells³/8 bytes).
        if self.occupancy()?.fraction() == 0.0 {
            self.upload_occupancy(&Occupancy::full(cells));
        }
        Ok(())
    }

    /// The device's occupancy bitfield.
    pub fn occupancy(&self) -> Result<Occupancy, GpuError> {
        let bits: Vec<u64> = self.read(&self.occ, self.occ_words as u64 * 4)?;
        Ok(Occupancy::from_bits(self.occ_res, bits))
    }

    /// The gradient buffer, `channels + 1` floats per vertex [∂ each channel's raw value…,
    /// touched ≠ 0].
    pub fn download_grad(&self) -> Result<Vec<f32>, GpuError> {
        self.read_paged(&self.grad, self.grad_stride_bytes())
    }

    /// Overwrite the gradient buffer (same layout as `download_grad`).
    pub fn upload_grad(&self, grad: &[f32]) -> Result<(), GpuError> {
        if grad.len() != self.n_vertices * grad_stride(self.channels) {
            return Err(GpuError::Runtime(format!(
                "gradient of {} floats for {} vertices",
                grad.len(),
                self.n_vertices
            )));
        }
        self.write_paged(&self.grad, grad, grad_stride(self.channels));
        Ok(())
    }

    /// Zero the statistics (before `step_sparse` is run on an uploaded gradient).
    pub fn clear_stats(&self) {
        let mut enc = self.ctx.device.create_command_encoder(&Default::default());
        enc.clear_buffer(&self.stats, 0, None);
        self.ctx.queue.submit([enc.finish()]);
    }

    fn bind(&self, pipeline: &wgpu::ComputePipeline, buffers: &[&wgpu::Buffer]) -> wgpu::BindGroup {
        let entries: Vec<wgpu::BindGroupEntry> = buffers
            .iter()
            .enumerate()
            .map(|(i, b)| wgpu::BindGroupEntry { binding: i as u32, resource: b.as_entire_binding() })
            .collect();
        self.ctx.device.create_bind_group(&wgpu::BindGroupDescriptor {
            label: None,
            layout: &pipeline.get_bind_group_layout(0),
            entries: &entries,
        })
    }

    /// Dispatch one invocation per item, in two dimensions when one would exceed the adapter's
    /// workgroup count (the kernels flatten the index with `flat_index`).
    fn dispatch(&self, pass: &mut wgpu::ComputePass, p: &wgpu::ComputePipeline, bg: &wgpu::BindGroup, n: usize) {
        let groups = (n as u64).div_ceil(WG as u64).max(1);
        let max = self.ctx.max_workgroups_per_dim.max(1) as u64;
        let x = groups.min(max);
        let y = groups.div_ceil(x);
        pass.set_pipeline(p);
        pass.set_bind_group(0, bg, &[]);
        pass.dispatch_workgroups(x as u32, y as u32, 1);
    }

    fn run(&self, p: &wgpu::ComputePipeline, bg: &wgpu::BindGroup, n: usize) -> Result<(), GpuError> {
        let scope = self.ctx.device.push_error_scope(wgpu::ErrorFilter::Validation);
        let mut enc = self.ctx.device.create_command_encoder(&Default::default());
        {
            let mut pass = enc.begin_compute_pass(&Default::default());
            self.dispatch(&mut pass, p, bg, n);
        }
        self.ctx.queue.submit([enc.finish()]);
        check(scope)
    }

    fn read<T: Pod>(&self, src: &wgpu::Buffer, bytes: u64) -> Result<Vec<T>, GpuError> {
        let bytes = bytes.next_multiple_of(4);
        let staging = self.ctx.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("readback"),
            size: bytes.max(16),
            usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        if bytes > 0 {
            let mut enc = self.ctx.device.create_command_encoder(&Default::default());
            enc.copy_buffer_to_buffer(src, 0, &staging, 0, bytes);
            self.ctx.queue.submit([enc.finish()]);
        }
        map_read(&self.ctx.device, &staging, bytes)
    }

    fn read_paged<T: Pod>(&self, p: &Paged, stride_bytes: u64) -> Result<Vec<T>, GpuError> {
        let mut out: Vec<T> = self.read(&p.a, self.page_vertices as u64 * stride_bytes)?;
        let rest = (self.n_vertices - self.page_vertices) as u64;
        if rest > 0 {
            out.extend(self.read::<T>(&p.b, rest * stride_bytes)?);
        }
        Ok(out)
    }
}

/// The most lattice points a ray can have inside the box: its chord is at most 2√3 in z (|d| ≥ 1
/// for both camera models), plus one for the fencepost and one for rounding.
pub fn max_samples(step: f32) -> u32 {
    ((2.0 * BOX_HALF_DIAGONAL) / step as f64).ceil() as u32 + 2
}

/// A frame's camera as the affine pixel→ray map the `ray` kernel evaluates: both camera models
/// give rays affine in (u, v), so `Camera::ray` at three pixels fixes the map. The far corner is
/// checked against the map, so a future camera model that is not affine is refused rather than
/// silently mis-rendered. The frame's loss terms are left at weight 1 and sky threshold 0: they
/// come from `MarchParams`, which the caller fills in (`encode_rays` does).
pub fn gpu_frame(cam: &Camera, app: &Appearance, width: usize, height: usize) -> Result<GpuFrame, GpuError> {
    let r00 = cam.ray(0.0, 0.0, width, height);
    let r10 = cam.ray(1.0, 0.0, width, height);
    let r01 = cam.ray(0.0, 1.0, width, height);
    let sub = |a: [f64; 3], b: [f64; 3]| [a[0] - b[0], a[1] - b[1], a[2] - b[2]];
    let (ou, ov, du, dv) = (sub(r10.o, r00.o), sub(r01.o, r00.o), sub(r10.d, r00.d), sub(r01.d, r00.d));
    let (u, v) = ((width.max(1) - 1) as f64, (height.max(1) - 1) as f64);
    let far = cam.ray(u, v, width, height);
    let off = (0..3)
        .map(|a| {
            let o = r00.o[a] + u * ou[a] + v * ov[a] - far.o[a];
            let d = r00.d[a] + u * du[a] + v * dv[a] - far.d[a];
            o.abs().max(d.abs())
        })
        .fold((far.z_near - r00.z_near).abs().max((far.z_far - r00.z_far).abs()), f64::max);
    if off > 1e-9 * (1.0 + u + v) {
        return Err(GpuError::Unsupported(format!(
            "a {:?} camera whose rays are not affine in the pixel (off by {off:.1e} at the far corner)",
            cam.kind()
        )));
    }
    let v4 = |a: [f64; 3]| [a[0] as f32, a[1] as f32, a[2] as f32, 0.0];
    Ok(GpuFrame {
        o0: v4(r00.o),
        ou: v4(ou),
        ov: v4(ov),
        d0: v4(r00.d),
        du: v4(du),
        dv: v4(dv),
        z_near: r00.z_near as f32,
        z_far: r00.z_far as f32,
        log_gain: app.log_gain as f32,
        offset: app.offset as f32,
        loss_weight: 1.0,
        sky_below: 0.0,
        pad: [0.0; 2],
    })
}

/// A frame's camera gradient from the device's per-frame sums. `Camera::ray_backward(u, v, g_o,
/// g_d)` is affine in (u, v) and linear in the gradients, so Σ over rays equals
/// f(0,0,Σg) + [f(1,0,Σu·g) − f(0,0,Σu·g)] + [f(0,1,Σv·g) − f(0,0,Σv·g)], evaluated in f64.
pub fn camera_grad(cam: &Camera, width: usize, height: usize, s: &[f32]) -> CameraGrad {
    let v3 = |i: usize| [s[i] as f64, s[i + 1] as f64, s[i + 2] as f64];
    let (g0, gu, gv) = (v3(0), v3(3), v3(6));
    let (d0, du, dv) = (v3(9), v3(12), v3(15));
    let f = |u: f64, v: f64, go, gd| cam.ray_backward(u, v, width, height, go, gd);
    let mut g = f(0.0, 0.0, g0, d0);
    g.add_scaled(&f(1.0, 0.0, gu, du), 1.0);
    g.add_scaled(&f(0.0, 0.0, gu, du), -1.0);
    g.add_scaled(&f(0.0, 1.0, gv, dv), 1.0);
    g.add_scaled(&f(0.0, 0.0, gv, dv), -1.0);
    g
}

fn check(scope: wgpu::ErrorScopeGuard) -> Result<(), GpuError> {
    match pollster::block_on(scope.pop()) {
        Some(e) => Err(GpuError::Runtime(e.to_string())),
        None => Ok(()),
    }
}

fn map_read<T: Pod>(device: &wgpu::Device, staging: &wgpu::Buffer, bytes: u64) -> Result<Vec<T>, GpuError> {
    if bytes == 0 {
        return Ok(Vec::new());
    }
    let slice = staging.slice(..bytes);
    let (tx, rx) = mpsc::channel();
    slice.map_async(wgpu::MapMode::Read, move |r| {
        let _ = tx.send(r);
    });
    device.poll(wgpu::PollType::wait_indefinitely()).map_err(|e| GpuError::Runtime(e.to_string()))?;
    rx.recv()
        .map_err(|e| GpuError::Runtime(e.to_string()))?
        .map_err(|e| GpuError::Runtime(format!("mapping a readback buffer: {e}")))?;
    let out = {
        let view = slice.get_mapped_range().map_err(|e| GpuError::Runtime(e.to_string()))?;
        bytemuck::pod_collect_to_vec(&view)
    };
    staging.unmap();
    Ok(out)
}

#[cfg(test)]
mod tests {
    //! The occupancy kernels against the trainer's own refresh (crate-private, hence here rather
    //! than in tests/gpu_parity.rs, which holds the other kernels' parity tests).
    use super::*;
    use crate::train::camera::{CameraKind, Orthographic};
    use crate::train::gpu::GpuOptions;
    use crate::train::model::CameraSet;
    use crate::train::TrainConfig;

    /// Without an adapter a test prints why and returns, unless `SATD_REQUIRE_TOOLS` names
    /// `lavapipe` (CI installs it and sets that), and then it fails.
    fn skip_unless_lavapipe_required(reason: &str) {
        let required = std::env::var("SATD_REQUIRE_TOOLS").unwrap_or_default();
        assert!(!required.split(',').any(|t| t.trim() == "lavapipe"), "lavapipe is required here but {reason}");
        println!("SKIPPED: {reason}");
    }

    #[test]
    fn refresh_occupancy_matches_the_trainers() {
        let adapter = std::env::var("SATD_TEST_ADAPTER").unwrap_or_else(|_| "llvmpipe".to_string());
        let ctx = match GpuContext::shared(&GpuOptions::named(&adapter)) {
            Ok(c) => c,
            Err(e) => {
                skip_unless_lavapipe_required(&format!("no adapter for refresh_occupancy ({e})"));
                return;
            }
        };
        // 21³ vertices, 20³ cells = 250 words: four workgroups, the last one partial. Degree 0 and
        // 2 (2 and 10 channels): only channel 0 decides, so the view coefficients are noise here.
        for sh_degree in [0, 2] {
            let mut grid = DenseGrid::new(21, sh_degree);
            for v in 0..grid.n_vertices() {
                let x = grid.vertex_position(v);
                let r2 = x[0] * x[0] + 2.0 * x[1] * x[1] + 0.5 * x[2] * x[2];
                let vals = grid.vertex_mut(v);
                for (ch, val) in vals.iter_mut().enumerate() {
                    *val = if ch == 0 {
                        -9.0 + 10.0 * (-r2 / 0.2).exp() + 0.3 * (7.0 * x[0]).sin()
                    } else {
                        // Large enough that reading the wrong channel would flip many cells.
                        8.0 * (3.0 * x[1] + ch as f32).sin()
                    };
                }
            }
            let channels = grid.channels;
            let model = grid_model(grid);
            let (threshold, step) = (0.01f32, 0.05f32);
            let want = crate::train::occupancy::refresh_occupancy(&model.field, threshold, step, &[], 0);
            assert!((0.05..0.9).contains(&want.fraction()), "the test needs a partly empty box: {}", want.fraction());
            let mut s = GpuSession::new(ctx, &model).unwrap();
            s.refresh_occupancy(threshold, step).unwrap();
            let got = s.occupancy().unwrap();
            println!(
                "refresh_occupancy + dilated ({channels} channels): {:.3} of cells occupied on both",
                want.fraction()
            );
            // Bit-exact: the σ test is far from ties for these values, and the rest is integer logic.
            assert_eq!(got, want, "{channels} channels");
        }
    }

    fn grid_model(grid: DenseGrid) -> Model {
        let cam = Camera::Orthographic(Orthographic { rot: [0.0; 3], offset: [0.0; 2], log_scale: 0.0 });
        let mut set = CameraSet::identity(CameraKind::Orthographic, 1, vec![0.0], 16);
        set.set_camera(0, &cam);
        Model::with_field(Field::Grid(grid), set, 16, 16, TrainConfig::default())
    }

    /// The page size follows the widest per-vertex array, the gradient's C + 1 floats: a 128³ grid
    /// of 10 channels (88 MiB of gradient) is held in one page under a 128 MiB binding cap and its
    /// far vertices are addressed right (the occupancy kernel reads channel 0 of all of them),
    /// while a page cap that two pages of a 2-channel grid fit refuses the same grid at 10.
    #[test]
    fn pages_follow_the_channel_count() {
        let adapter = std::env::var("SATD_TEST_ADAPTER").unwrap_or_else(|_| "llvmpipe".to_string());
        let ctx = match GpuContext::shared(&GpuOptions::named(&adapter)) {
            Ok(c) => c,
            Err(e) => {
                skip_unless_lavapipe_required(&format!("no adapter for the page test ({e})"));
                return;
            }
        };
        let mut grid = DenseGrid::new(128, 2);
        let n = grid.n_vertices();
        for v in 0..n {
            let x = grid.vertex_position(v);
            // Matter in the far corner only (the last vertices), view channels that would fill it all.
            let far = (x[0] + x[1] + x[2] - 2.4).max(-1.0);
            let vals = grid.vertex_mut(v);
            vals[0] = -9.0 + 12.0 * far.max(0.0) * 5.0;
            vals[1..].fill(6.0);
        }
        let need = n as u64 * 4 * grad_stride(10) as u64;
        println!("128³ × 10 channels: {} MiB of gradient; binding cap {} MiB", need >> 20, ctx.page_bytes >> 20);
        if ctx.page_bytes >= need {
            let model = grid_model(grid);
            let mut s = GpuSession::new(ctx, &model).unwrap();
            assert_eq!(s.page_vertices(), n, "one page holds the whole grid");
            let (threshold, step) = (0.01f32, 0.02f32);
            s.refresh_occupancy(threshold, step).unwrap();
            let want = crate::train::occupancy::refresh_occupancy(&model.field, threshold, step, &[], 0);
            assert!(want.fraction() > 0.0 && want.fraction() < 0.05, "matter in the far corner: {}", want.fraction());
            assert_eq!(s.occupancy().unwrap(), want);
        } else {
            println!("the adapter's binding cap is below one page of this grid; the one-page check is skipped");
        }
        // 20³ = 8000 vertices: 94 KiB of gradient at 2 channels, 344 KiB at 10; pages of 64 KiB.
        let small = GpuContext::shared(&GpuOptions { page_bytes: Some(64 << 10), ..GpuOptions::named(&adapter) })
            .expect("the same adapter with a page cap");
        let s = GpuSession::new(small, &grid_model(DenseGrid::new(20, 0))).unwrap();
        assert_eq!(s.page_vertices(), (64 << 10) / 12, "2 channels: 12 bytes of gradient per vertex");
        match GpuSession::new(small, &grid_model(DenseGrid::new(20, 2))) {
            Err(GpuError::TooLarge(msg)) => assert!(msg.contains("10 channels"), "{msg}"),
            Err(e) => panic!("expected TooLarge, got {e}"),
            Ok(_) => panic!("a 10-channel 20³ grid cannot fit two 64 KiB pages"),
        }
    }
}
