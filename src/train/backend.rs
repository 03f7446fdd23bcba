//! The closed set of compute backends (STYLE #7: candle's `Storage { Cpu, Cuda, Metal }`). `Cpu` is
//! the reference: every operation a backend offers is defined by the `cpu` function of the same
//! name, and a GPU backend (wgpu, a later issue) is added as a variant whose kernels are checked
//! against it with explicit tolerances. The trainer calls only these methods, never `cpu` directly.

use rayon::prelude::*;

use super::camera::Camera;
use super::composite::Composite;
use super::cpu::{self, ChunkOut, MarchParams, RayTask};
use super::field::Field;
use super::model::Appearance;
use super::occupancy::Occupancy;

/// Rays per work item. Fixed (not derived from the thread count) so chunk boundaries, and hence
/// the order in which gradients are summed, are the same on any machine.
pub const CHUNK_RAYS: usize = 128;

/// Where the per-ray work runs.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Backend {
    /// rayon over chunks of rays; the numerical reference.
    Cpu,
}

impl Backend {
    pub fn name(&self) -> &'static str {
        match self {
            Backend::Cpu => "cpu",
        }
    }

    /// Forward + backward of a batch of training rays, one `ChunkOut` per `CHUNK_RAYS` rays in order.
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
            Backend::Cpu => tasks
                .par_chunks(CHUNK_RAYS)
                .map(|chunk| match field {
                    Field::Grid(g) => cpu::grid_train_chunk(g, occ, cams, appearance, chunk, mp, inv_n),
                    Field::Mlp(m) => cpu::mlp_train_chunk(m, occ, cams, appearance, chunk, mp, inv_n),
                })
                .collect(),
        }
    }

    /// Composite a batch of rays (no appearance applied), in task order.
    pub fn render_rays(
        &self,
        field: &Field,
        occ: Option<&Occupancy>,
        cams: &[Camera],
        tasks: &[RayTask],
        mp: &MarchParams,
    ) -> Vec<Composite> {
        match self {
            Backend::Cpu => tasks
                .par_chunks(CHUNK_RAYS)
                .flat_map_iter(|chunk| cpu::render_chunk(field, occ, cams, chunk, mp))
                .collect(),
        }
    }
}

/// Flush denormals to zero on the calling thread (MXCSR FTZ | DAZ). Shrinking gradients late in
/// training otherwise hit the CPU's microcode path and slow steps 2–3× (STACK.md, nerfmm's peer).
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
