//! The closed set of compute backends, an enum like candle's `Storage { Cpu, Cuda, Metal }`. `Cpu` is
//! the reference: every operation a backend offers is defined by the `cpu` function of the same
//! name, and `Gpu` (wgpu compute shaders, `gpu`) mirrors those functions kernel by kernel, checked
//! against them with explicit tolerances in `tests/gpu_parity.rs`.
//!
//! A training run drives its backend through one `Session` (`session.rs`), whose CPU and GPU
//! variants each implement every operation the loop needs. Held-out pose fitting and rendering,
//! which call per image, use the CPU's batch kernels (`cpu::train_rays`, `cpu::render_rays`)
//! directly. `Backend::for_config` resolves `backend = "auto" | "cpu" | "gpu"` and logs which
//! adapter will run.

use serde::{Deserialize, Serialize};

use super::field::FieldKind;
use super::gpu::{GpuContext, GpuOptions};
use super::{TrainConfig, TrainError};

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
