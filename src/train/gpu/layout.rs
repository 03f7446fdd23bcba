//! Host twins of the structs the shaders declare (`shaders/lib/math.wgsl` and the kernels'
//! uniforms): `#[repr(C)]`, `bytemuck::Pod`, every field 4 bytes wide and vec4-aligned where the
//! WGSL side has a `vec4`, with compile-time size checks so a field added on one side only fails
//! the build instead of shifting every value after it.

use bytemuck::{Pod, Zeroable};

/// `March`: per-step marching settings.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, Pod, Zeroable)]
pub struct MarchUniform {
    pub n_rays: u32,
    pub ray_offset: u32,
    pub max_samples: u32,
    pub res: u32,
    pub step: f32,
    pub t_min: f32,
    pub width: u32,
    pub height: u32,
    pub bg_alpha_weight: f32,
    /// Values per grid vertex (`DenseGrid::channels`).
    pub channels: u32,
    pub inv_n_rays: f32,
    pub camera_grads: u32,
    pub occ_res: u32,
    pub use_occ: u32,
    pub page_vertices: u32,
    pub n_frames: u32,
    /// `MarchParams::opacity_weight`; then padding to the uniform's 16-byte multiple.
    pub opacity_weight: f32,
    pub pad: [u32; 3],
}

/// `Frame`: a frame's camera as an affine map of the pixel index, its appearance and its loss terms.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, Pod, Zeroable)]
pub struct GpuFrame {
    pub o0: [f32; 4],
    pub ou: [f32; 4],
    pub ov: [f32; 4],
    pub d0: [f32; 4],
    pub du: [f32; 4],
    pub dv: [f32; 4],
    pub z_near: f32,
    pub z_far: f32,
    pub log_gain: f32,
    pub offset: f32,
    /// `MarchParams::loss_weight` of the frame.
    pub loss_weight: f32,
    /// `MarchParams::sky_threshold` of the frame.
    pub sky_below: f32,
    pub pad: [f32; 2],
}

/// `Task`: a `RayTask` as the shaders read it.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, Pod, Zeroable)]
pub struct GpuTask {
    pub frame: u32,
    pub u: u32,
    pub v: u32,
    pub target: f32,
    pub jitter: f32,
    pub pad: [u32; 3],
}

/// `Ray`: what the `ray` kernel writes.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, Pod, Zeroable)]
pub struct GpuRay {
    pub o: [f32; 4],
    pub d: [f32; 4],
    pub frame: u32,
    pub u: u32,
    pub v: u32,
    pub k0: i32,
    pub k1: i32,
    pub target: f32,
    pub z_near: f32,
    pub jitter: f32,
}

/// `Sample` of `grid_train_chunk` (only its size matters on the host).
pub const SAMPLE_BYTES: u64 = 32;

/// `Tv` of `add_tv_grad`.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, Pod, Zeroable)]
pub struct TvUniform {
    pub res: u32,
    pub page_vertices: u32,
    pub n_vertices: u32,
    pub channels: u32,
    pub w_density: f32,
    pub w_radiance: f32,
    pub pad1: [f32; 2],
}

/// `Norm` of `clip_norm_f32`.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, Pod, Zeroable)]
pub struct NormUniform {
    pub page_vertices: u32,
    pub n_vertices: u32,
    pub channels: u32,
    pub pad: u32,
}

/// `Adam` of `step_sparse`.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, Pod, Zeroable)]
pub struct AdamUniform {
    pub page_vertices: u32,
    pub n_vertices: u32,
    pub channels: u32,
    pub pad: u32,
    pub eps: f32,
    pub beta1: f32,
    pub beta2: f32,
    pub max_norm: f32,
    /// Bias-corrected step size per channel (entries past `channels` unused).
    pub steps: [f32; ADAM_MAX_CHANNELS],
}

/// Channels `AdamUniform::steps` has room for (WGSL `array<vec4<f32>, 3>`: a uniform array's
/// stride is 16 bytes, so the lrs are packed four to a vec4). At least `grid::MAX_CHANNELS`.
pub const ADAM_MAX_CHANNELS: usize = 12;

/// `OccParams` of `refresh_occupancy` and `dilated`.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, Pod, Zeroable)]
pub struct OccUniform {
    pub res: u32,
    pub page_vertices: u32,
    pub cells: u32,
    pub n_words: u32,
    pub sigma_min: f32,
    pub channels: u32,
    pub pad: [f32; 2],
}

/// Layout of the f32 statistics buffer (`STAT_*` in math.wgsl).
pub const STAT_SQ_ERR: usize = 0;
pub const STAT_PRIOR: usize = 1;
pub const STAT_N_SAMPLES: usize = 2;
pub const STAT_GRAD_SQ: usize = 3;
pub const STAT_FRAMES: usize = 8;
pub const FRAME_STATS: usize = 20;

/// Floats per vertex in the gradient buffer of a grid with `channels` values per vertex: the
/// gradient of each channel, then the touched flag.
pub const fn grad_stride(channels: usize) -> usize {
    channels + 1
}

const _: () = {
    assert!(std::mem::size_of::<MarchUniform>() == 80);
    assert!(std::mem::size_of::<GpuFrame>() == 128);
    assert!(std::mem::size_of::<GpuTask>() == 32);
    assert!(std::mem::size_of::<GpuRay>() == 64);
    assert!(std::mem::size_of::<TvUniform>() == 32);
    assert!(std::mem::size_of::<NormUniform>() == 16);
    assert!(std::mem::size_of::<AdamUniform>() == 80);
    assert!(ADAM_MAX_CHANNELS >= crate::train::field::grid::MAX_CHANNELS);
    assert!(std::mem::size_of::<OccUniform>() == 32);
};
