// Shared declarations of every satd kernel: the host structs (mirrored by #[repr(C)] types in
// src/train/gpu/layout.rs, whose sizes are asserted there) and the scalar functions WGSL lacks.
// Included textually by the kernels that name it in a `// #include` line; not a kernel itself.

// Per-step marching settings (host: `MarchUniform`).
struct March {
    n_rays: u32,
    ray_offset: u32,
    max_samples: u32,
    res: u32,
    step: f32,
    t_min: f32,
    width: u32,
    height: u32,
    bg_alpha_weight: f32,
    // Values per grid vertex (2, 5 or 10: `DenseGrid::channels`).
    channels: u32,
    inv_n_rays: f32,
    camera_grads: u32,
    occ_res: u32,
    use_occ: u32,
    page_vertices: u32,
    n_frames: u32,
    // Opacity prior α(1 − α) on every ray (host: `MarchParams::opacity_weight`), then padding.
    opacity_weight: f32,
    pad0: u32,
    pad1: u32,
    pad2: u32,
}

// One frame: its camera as an affine map of the pixel index (ray(u, v) = o0 + u·ou + v·ov,
// d0 + u·du + v·dv, derived on the host from `Camera::ray` in f64), its appearance and its loss
// terms (`MarchParams::loss_weight` and `MarchParams::sky_threshold`, resolved on the host).
struct Frame {
    o0: vec4<f32>,
    ou: vec4<f32>,
    ov: vec4<f32>,
    d0: vec4<f32>,
    du: vec4<f32>,
    dv: vec4<f32>,
    z_near: f32,
    z_far: f32,
    log_gain: f32,
    offset: f32,
    loss_weight: f32,
    sky_below: f32,
    pad0: f32,
    pad1: f32,
}

// One training or rendering ray before generation (host: `RayTask`).
struct Task {
    frame: u32,
    u: u32,
    v: u32,
    target_value: f32,
    jitter: f32,
    pad0: u32,
    pad1: u32,
    pad2: u32,
}

// A generated ray with its sample lattice [k0, k1) (z_k = z_near + (k + jitter)·step).
struct Ray {
    o: vec4<f32>,
    d: vec4<f32>,
    frame: u32,
    u: u32,
    v: u32,
    k0: i32,
    k1: i32,
    target_value: f32,
    z_near: f32,
    jitter: f32,
}

// Offsets into the f32 statistics buffer (host: `stats` in session.rs).
const STAT_SQ_ERR: u32 = 0u;
const STAT_PRIOR: u32 = 1u;
const STAT_N_SAMPLES: u32 = 2u;
const STAT_GRAD_SQ: u32 = 3u;
const STAT_FRAMES: u32 = 8u;
// Per frame: Σg_o, Σu·g_o, Σv·g_o, Σg_d, Σu·g_d, Σv·g_d (3 each), ∂/∂log_gain, ∂/∂offset.
const FRAME_STATS: u32 = 20u;

const DENSITY_SCALE: f32 = 64.0;

// ln(1 + y) without the cancellation of log(1 + y) for small y (Goldberg's trick): the CPU's
// `ln_1p`, needed because softplus(−7) ≈ 1e-3 would otherwise lose four digits.
fn log1p_acc(y: f32) -> f32 {
    let u = 1.0 + y;
    if u == 1.0 {
        return y;
    }
    return log(u) * (y / (u - 1.0));
}

// e^x − 1 accurately for small x (Kahan): the CPU's `exp_m1`, so α = −expm1(−τ) keeps thin
// samples accurate.
fn expm1_acc(x: f32) -> f32 {
    let u = exp(x);
    if u == 1.0 {
        return x;
    }
    let um1 = u - 1.0;
    if um1 == -1.0 {
        return -1.0;
    }
    return um1 * (x / log(u));
}

fn softplus(x: f32) -> f32 {
    if x > 20.0 {
        return x;
    }
    return log1p_acc(exp(x));
}

fn sigmoid(x: f32) -> f32 {
    return 1.0 / (1.0 + exp(-x));
}

// Finite test on the bits: comparisons with NaN may be folded away by shader compilers.
fn is_finite(x: f32) -> bool {
    return (bitcast<u32>(x) & 0x7f800000u) != 0x7f800000u;
}

// Flat invocation index of a possibly two-dimensional dispatch (large grids exceed 65 535
// workgroups in one dimension).
fn flat_index(gid: vec3<u32>, nwg: vec3<u32>, wg_size: u32) -> u32 {
    return gid.x + gid.y * nwg.x * wg_size;
}
