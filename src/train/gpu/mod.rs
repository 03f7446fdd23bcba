//! The GPU backend: the grid field's training step on wgpu compute shaders (`shaders/` at the
//! crate root, one file per kernel, each named after the CPU function it mirrors), checked
//! against the CPU reference by `tests/gpu_parity.rs`.
//!
//! `context` finds an adapter and builds the device and every pipeline once per process;
//! `session` holds one training run's buffers (field values, gradient, Adam moments, occupancy)
//! resident on the device across steps and drives the kernels; `shaders` assembles and validates
//! the WGSL; `layout` holds the `#[repr(C)]` structs shared with it. Only the grid field runs here,
//! at every spherical-harmonic degree (2, 5 or 10 channels per vertex, the channel count a runtime
//! uniform of each kernel rather than one pipeline per count: the channel loops are uniform across
//! a dispatch, so they cost no divergence, and the device compiles each kernel once), with the
//! per-frame loss weights and sky thresholds and the per-channel learning rates of the CPU path;
//! the MLP field stays on the CPU. Pixel selection, the camera/appearance optimiser (f64, a few
//! hundred parameters coupled in time by the smoothness prior) and the training schedule stay on
//! the host, which is why a step sends its rays up and gets back only losses and per-frame camera
//! sums. This module never touches the filesystem; without a Vulkan adapter it still compiles and
//! answers `GpuError::NoAdapter` as a value.

pub mod context;
pub mod layout;
pub mod session;
pub mod shaders;

pub use context::{GpuContext, GpuOptions};
pub use session::{DeviceStep, FieldStep, GpuSession};

/// Why the GPU backend cannot run (or stopped running).
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum GpuError {
    /// No adapter matched the request; the message lists what was found.
    #[error("no adapter: {0}")]
    NoAdapter(String),
    #[error("cannot open the device on {adapter}: {reason}")]
    Device { adapter: String, reason: String },
    #[error("shader {kernel}: {reason}")]
    Shader { kernel: String, reason: String },
    /// The run needs more device memory per binding than the adapter allows.
    #[error("too large for the adapter: {0}")]
    TooLarge(String),
    /// The run asks for something the GPU kernels do not implement.
    #[error("not supported on the gpu backend: {0}")]
    Unsupported(String),
    /// A validation, out-of-memory or mapping error reported by wgpu during a step.
    #[error("device error: {0}")]
    Runtime(String),
}
