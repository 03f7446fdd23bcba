//! The backend as one training run sees it: every operation the loop asks of its backend, each
//! written once for the CPU and once for the GPU. On the CPU the host `Model` is the state and the
//! rayon kernels of `cpu` run on the run's pool; on the GPU the field, its gradient and the Adam
//! moments stay resident on the device for the whole run, and the host model is refreshed from it
//! only for checkpoints, grid growth and the end of the run. Adding a kernel to training means one
//! arm on each side here, and nothing in the loop.

use super::adam::AdamParams;
use super::backend::Backend;
use super::camera::Camera;
use super::composite::Composite;
use super::cpu::{self, ChunkOut, MarchParams, RayTask};
use super::field::grid::DenseGrid;
use super::field::grid_step::GridGrad;
use super::field::Field;
use super::gpu::{FieldStep, GpuSession};
use super::model::Model;
use super::occupancy::refresh_occupancy;
use super::TrainError;

/// The backend state of one training run.
pub(super) enum Session<'p> {
    /// The rayon kernels on the run's pool; the host model is the state.
    Cpu { pool: &'p rayon::ThreadPool },
    /// wgpu kernels with the field resident on the device. Validation and the CPU-side sums still
    /// run on the pool.
    Gpu { pool: &'p rayon::ThreadPool, device: Box<GpuSession> },
}

/// What one step's rays sent back.
pub(super) struct StepRays {
    /// Loss sums and camera records, in chunk order. On the CPU they also carry the field's
    /// gradient records for the host to scatter; the GPU has already applied the field step.
    pub chunks: Vec<ChunkOut>,
    /// The field gradient's norm before clipping, when the device clipped it itself.
    pub device_field_norm: Option<f64>,
}

/// The field's gradient on the host between a step's rays and its optimiser update.
pub(super) enum FieldGrad {
    /// A grid's: the records scattered onto the vertices, the touched ones tracked per slab.
    Grid(GridGrad),
    /// The MLP's dense gradient, clipped in place.
    Mlp(Vec<f32>),
}

impl FieldGrad {
    pub(super) fn for_field(field: &Field) -> FieldGrad {
        match field {
            Field::Grid(g) => FieldGrad::Grid(GridGrad::for_grid(g)),
            Field::Mlp(_) => FieldGrad::Mlp(vec![0.0; field.n_params()]),
        }
    }

    /// Makes the gradient non-finite (the NaN-injection hook).
    pub(super) fn poison(&mut self) {
        match self {
            FieldGrad::Grid(g) => g.poison(),
            FieldGrad::Mlp(g) => {
                if let Some(g) = g.first_mut() {
                    *g = f32::NAN;
                }
            }
        }
    }
}

impl<'p> Session<'p> {
    /// Open the run's session on `backend`, with the device (if any) holding `model` and a
    /// snapshot of it to roll back to.
    pub(super) fn open(
        backend: Backend,
        model: &Model,
        pool: &'p rayon::ThreadPool,
    ) -> Result<Session<'p>, TrainError> {
        Ok(match backend {
            Backend::Cpu => Session::Cpu { pool },
            Backend::Gpu(ctx) => {
                let mut device = Box::new(GpuSession::new(ctx, model)?);
                device.snapshot();
                Session::Gpu { pool, device }
            }
        })
    }

    /// What ran the steps, for the report: "cpu (N threads)" or "gpu: ADAPTER (TYPE)".
    pub(super) fn describe(&self) -> String {
        match self {
            Session::Cpu { pool } => format!("cpu ({} threads)", pool.current_num_threads()),
            Session::Gpu { device, .. } => {
                let ctx = device.context();
                format!("gpu: {} ({:?})", ctx.adapter_name, ctx.device_type)
            }
        }
    }

    /// Forward + backward of one step's rays. The GPU also runs the field's whole update (TV,
    /// clipping, sparse Adam) with the `FieldStep` that `field_step` makes for its channel count.
    pub(super) fn train_rays(
        &mut self,
        model: &Model,
        cams: &[Camera],
        tasks: &[RayTask],
        mp: &MarchParams,
        field_step: impl FnOnce(usize) -> FieldStep,
    ) -> Result<StepRays, TrainError> {
        let use_occupancy = model.config.occupancy;
        match self {
            Session::Cpu { pool } => {
                let occ = use_occupancy.then_some(&model.occupancy);
                let chunks = pool.install(|| cpu::train_rays(&model.field, occ, cams, &model.appearance, tasks, mp));
                Ok(StepRays { chunks, device_field_norm: None })
            }
            Session::Gpu { device, .. } => {
                let fs = field_step(device.channels());
                let out = device.train_step(cams, &model.appearance, tasks, mp, use_occupancy, &fs)?;
                Ok(StepRays { chunks: vec![out.chunk], device_field_norm: Some(out.field_grad_norm) })
            }
        }
    }

    /// The field's Adam update from the merged host gradient (the CPU; the grid's gradient times
    /// `clip_scale`, the MLP's already clipped), which leaves the buffer cleared, or only the step
    /// count (the GPU took the step in `train_rays`). `channel_lrs` gives a grid's per-channel
    /// learning rates for its channel count; the MLP takes `lr_field` for all its parameters.
    pub(super) fn apply_field_update(
        &self,
        model: &mut Model,
        hp: &AdamParams,
        lr_field: f64,
        channel_lrs: impl FnOnce(usize) -> Vec<f64>,
        grad: &mut FieldGrad,
        clip_scale: f32,
    ) {
        match self {
            Session::Cpu { pool } => {
                let Model { field, optim, .. } = model;
                match (field, grad) {
                    (Field::Grid(g), FieldGrad::Grid(gg)) => {
                        let lrs = channel_lrs(g.channels);
                        pool.install(|| gg.apply_adam(&mut g.values, &mut optim.field, hp, &lrs, clip_scale))
                    }
                    (Field::Mlp(m), FieldGrad::Mlp(grad)) => {
                        optim.field.step(hp, lr_field, &mut m.params, grad);
                        grad.fill(0.0);
                    }
                    _ => unreachable!("the gradient buffer is made for the run's field"),
                }
            }
            Session::Gpu { .. } => model.optim.field.t += 1,
        }
    }

    /// The run's thread pool, for host-side work between kernels.
    pub(super) fn pool(&self) -> &'p rayon::ThreadPool {
        match self {
            Session::Cpu { pool } | Session::Gpu { pool, .. } => pool,
        }
    }

    /// Composite rays through the current field (no appearance applied), in task order.
    pub(super) fn render_rays(
        &mut self,
        model: &Model,
        cams: &[Camera],
        tasks: &[RayTask],
        mp: &MarchParams,
    ) -> Result<Vec<Composite>, TrainError> {
        let occ = model.config.occupancy.then_some(&model.occupancy);
        match self {
            Session::Cpu { pool } => Ok(pool.install(|| cpu::render_rays(&model.field, occ, cams, tasks, mp))),
            Session::Gpu { pool, device } => Ok(pool.install(|| device.render_rays(cams, tasks, mp, occ.is_some()))?),
        }
    }

    /// The current grid resampled to `res` per axis (the device's copy is the current one there).
    pub(super) fn grown_grid(&self, host: &DenseGrid, res: usize) -> Result<DenseGrid, TrainError> {
        match self {
            Session::Cpu { .. } => Ok(host.resampled(res)),
            Session::Gpu { device, .. } => Ok(device.download_grid()?.resampled(res)),
        }
    }

    /// Replace the device's state with `model` after the host changed it (grid growth), and
    /// snapshot that.
    pub(super) fn reload(&mut self, model: &Model) -> Result<(), TrainError> {
        if let Session::Gpu { device, .. } = self {
            device.upload(model)?;
            device.snapshot();
        }
        Ok(())
    }

    /// Keep the current state to roll back to (the host keeps its own copy of the model).
    pub(super) fn snapshot(&mut self) {
        if let Session::Gpu { device, .. } = self {
            device.snapshot();
        }
    }

    /// Return to the last snapshot.
    pub(super) fn restore_snapshot(&mut self) -> Result<(), TrainError> {
        if let Session::Gpu { device, .. } = self {
            device.restore_snapshot()?;
        }
        Ok(())
    }

    /// Rebuild the occupancy bitfield from the current field (`refresh_occupancy`, or its shader).
    pub(super) fn refresh_occupancy(
        &mut self,
        model: &mut Model,
        threshold: f32,
        mp: &MarchParams,
        probe_seed: u64,
    ) -> Result<(), TrainError> {
        match self {
            Session::Cpu { pool } => {
                model.occupancy =
                    pool.install(|| refresh_occupancy(&model.field, threshold, mp.step, &mp.c2f, probe_seed));
            }
            Session::Gpu { device, .. } => device.refresh_occupancy(threshold, mp.step)?,
        }
        Ok(())
    }

    /// Bring the host model up to date with the device (a checkpoint, the end of the run).
    pub(super) fn sync_to_host(&self, model: &mut Model) -> Result<(), TrainError> {
        if let Session::Gpu { device, .. } = self {
            device.download_into(model)?;
        }
        Ok(())
    }
}
