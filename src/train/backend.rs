//! The closed set of compute backends, an enum like candle's `Storage { Cpu, Cuda, Metal }`. `Cpu` is
//! the reference: every operation a backend offers is defined by the `cpu` function of the same
//! name, and `Gpu` (wgpu compute shaders, `gpu`) mirrors those functions kernel by kernel, checked
//! against them with explicit tolerances in `tests/gpu_parity.rs`.
//!
//! The per-call methods here (`train_rays`, `render_rays`) are the CPU's stateless interface and
//! run the rayon kernels on either variant: a GPU keeps its field resident, so the trainer drives
//! it through the `GpuSession` that `Backend::session` opens for a run instead. Held-out pose
//! fitting and rendering, which call per image, stay on the CPU. `Backend::for_config` resolves
//! `backend = "auto" | "cpu" | "gpu"` and logs which adapter will run.

use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::camera::Camera;
use super::composite::Composite;
use super::cpu::{self, ChunkOut, MarchParams, RayTask};
use super::field::{Field, FieldKind};
use super::gpu::{GpuContext, GpuOptions, GpuSession};
use super::model::{Appearance, Model};
use super::occupancy::Occupancy;
use super::{TrainConfig, TrainError};

/// Rays per work item. Fixed (not derived from the thread count) so chunk boundaries, and hence
/// the order in which gradients are summed, are the same on any machine.
pub const CHUNK_RAYS: usize = 128;

/// The `backend` setting.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum BackendChoice {
    /// A hardware GPU when one is present (and the field has GPU kernels), else the CPU.
    #[default]
    Auto,
    Cpu,
    /// The GPU named by `adapter` (any hardware GPU when unset); an error when there is none.
    Gpu,
}

/// Where the per-ray work runs.
#[derive(Clone, Copy, Debug)]
pub enum Backend {
    /// rayon over chunks of rays; the numerical reference.
    Cpu,
    /// wgpu compute shaders on an opened device (grid field only).
    Gpu(&'static GpuContext),
}

impl PartialEq for Backend {
    fn eq(&self, other: &Backend) -> bool {
        match (self, other) {
            (Backend::Cpu, Backend::Cpu) => true,
            (Backend::Gpu(a), Backend::Gpu(b)) => std::ptr::eq(*a, *b),
            _ => false,
        }
    }
}

impl Eq for Backend {}

impl Backend {
    pub fn name(&self) -> &'static str {
        match self {
            Backend::Cpu => "cpu",
            Backend::Gpu(_) => "gpu",
        }
    }

    /// Resolve the `backend` and `adapter` settings. "auto" never picks a software adapter
    /// (lavapipe is slower than rayon) and falls back to the CPU for the MLP field, which has no
    /// GPU kernels; "gpu" fails with the reason instead of falling back.
    pub fn for_config(cfg: &TrainConfig) -> Result<Backend, TrainError> {
        let opts = GpuOptions { adapter: cfg.adapter.clone(), ..GpuOptions::default() };
        let backend = match cfg.backend {
            BackendChoice::Cpu => Backend::Cpu,
            BackendChoice::Gpu => {
                if cfg.field == FieldKind::Mlp {
                    return Err(TrainError::Config(
                        "backend = \"gpu\" runs only field = \"grid\" (the mlp field has no GPU kernels); \
                         use backend = \"cpu\" or \"auto\""
                            .into(),
                    ));
                }
                Backend::Gpu(GpuContext::shared(&opts)?)
            }
            BackendChoice::Auto if cfg.field == FieldKind::Mlp => Backend::Cpu,
            BackendChoice::Auto => match GpuContext::shared(&opts) {
                Ok(ctx) if !ctx.is_software() || cfg.adapter.is_some() => Backend::Gpu(ctx),
                Ok(_) => Backend::Cpu,
                Err(e) => {
                    tracing::debug!(reason = %e, "backend auto: no usable GPU, using the CPU");
                    Backend::Cpu
                }
            },
        };
        match backend {
            Backend::Cpu => tracing::info!(backend = "cpu", threads = cfg.threads, "training backend"),
            Backend::Gpu(ctx) => tracing::info!(
                backend = "gpu",
                adapter = %ctx.adapter_name,
                device_type = ?ctx.device_type,
                driver = %ctx.driver,
                native_float_atomics = ctx.native_atomics,
                "training backend"
            ),
        }
        Ok(backend)
    }

    /// The device side of a training run: `None` on the CPU, whose state is the host model itself.
    pub fn session(&self, model: &Model) -> Result<Option<GpuSession>, TrainError> {
        match self {
            Backend::Cpu => Ok(None),
            Backend::Gpu(ctx) => Ok(Some(GpuSession::new(ctx, model)?)),
        }
    }

    /// Forward + backward of a batch of training rays, one `ChunkOut` per `CHUNK_RAYS` rays in order
    /// (the rayon kernels on either variant; see the module doc).
    pub fn train_rays(
        &self,
        field: &Field,
        occ: Option<&Occupancy>,
        cams: &[Camera],
        appearance: &[Appearance],
        tasks: &[RayTask],
        mp: &MarchParams,
    ) -> Vec<ChunkOut> {
        let inv_n = 1.0 / tasks.len().max(1) as f32;
        match self {
            Backend::Cpu | Backend::Gpu(_) => tasks
                .par_chunks(CHUNK_RAYS)
                .map(|chunk| match field {
                    Field::Grid(g) => cpu::grid_train_chunk(g, occ, cams, appearance, chunk, mp, inv_n),
                    Field::Mlp(m) => cpu::mlp_train_chunk(m, occ, cams, appearance, chunk, mp, inv_n),
                })
                .collect(),
        }
    }

    /// Composite a batch of rays (no appearance applied), in task order (the rayon kernels on
    /// either variant).
    pub fn render_rays(
        &self,
        field: &Field,
        occ: Option<&Occupancy>,
        cams: &[Camera],
        tasks: &[RayTask],
        mp: &MarchParams,
    ) -> Vec<Composite> {
        match self {
            Backend::Cpu | Backend::Gpu(_) => tasks
                .par_chunks(CHUNK_RAYS)
                .flat_map_iter(|chunk| cpu::render_chunk(field, occ, cams, chunk, mp))
                .collect(),
        }
    }
}

/// Flush denormals to zero on the calling thread (MXCSR FTZ | DAZ). Shrinking gradients late in
/// training otherwise hit the CPU's microcode path for subnormals and slow steps 2–3×.
pub fn flush_denormals() {
    #[cfg(target_arch = "x86_64")]
    #[allow(deprecated)]
    // SAFETY: setting FTZ/DAZ only changes how this thread rounds subnormal floats; no memory is touched.
    unsafe {
        use std::arch::x86_64::{_mm_getcsr, _mm_setcsr};
        _mm_setcsr(_mm_getcsr() | 0x8040);
    }
}

/// Flush denormals on the current thread until dropped, then restore the previous MXCSR, so a
/// caller's thread (the daemon's) is left as it was found.
pub struct DenormalGuard {
    #[cfg(target_arch = "x86_64")]
    saved: u32,
}

impl DenormalGuard {
    pub fn new() -> DenormalGuard {
        #[cfg(target_arch = "x86_64")]
        #[allow(deprecated)]
        // SAFETY: reading MXCSR has no side effects.
        let saved = unsafe { std::arch::x86_64::_mm_getcsr() };
        flush_denormals();
        DenormalGuard {
            #[cfg(target_arch = "x86_64")]
            saved,
        }
    }
}

impl Default for DenormalGuard {
    fn default() -> Self {
        Self::new()
    }
}

impl Drop for DenormalGuard {
    fn drop(&mut self) {
        #[cfg(target_arch = "x86_64")]
        #[allow(deprecated)]
        // SAFETY: restores the rounding/flush mode this thread had before; no memory is touched.
        unsafe {
            std::arch::x86_64::_mm_setcsr(self.saved)
        };
    }
}
