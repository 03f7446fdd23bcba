// Kernel `step_sparse`: the sparse Adam step of the grid, mirroring
// `AdamState::step_sparse_channels` (PyTorch SparseAdam semantics: only touched vertices move,
// untouched moments do not decay; channel ch of every vertex takes its own learning rate) after
// the clipping of `adam::clip_norm_f32` (scale by max_norm / norm when the norm exceeds it). The
// bias-corrected step size of each channel and ε are computed on the host in f64, exactly as the
// CPU does. When the norm is not finite the parameters are left alone: the host sees the same
// norm, rolls back to its snapshot and restores the device's. Every touched gradient is cleared
// for the next step, so the gradient buffer is all zeros between steps.
// #include math
// #include paged

struct Adam {
    page_vertices: u32,
    n_vertices: u32,
    channels: u32,
    pad0: u32,
    eps: f32,
    beta1: f32,
    beta2: f32,
    max_norm: f32,
    // Step size of channel ch at steps[ch / 4][ch % 4] (a uniform array's stride is 16 bytes).
    steps: array<vec4<f32>, 3>,
}

@group(0) @binding(0) var<uniform> p: Adam;
@group(0) @binding(1) var<storage, read_write> values_a: array<f32>;
@group(0) @binding(2) var<storage, read_write> values_b: array<f32>;
@group(0) @binding(3) var<storage, read_write> grad_a: array<f32>;
@group(0) @binding(4) var<storage, read_write> grad_b: array<f32>;
@group(0) @binding(5) var<storage, read_write> m_a: array<f32>;
@group(0) @binding(6) var<storage, read_write> m_b: array<f32>;
@group(0) @binding(7) var<storage, read_write> v_a: array<f32>;
@group(0) @binding(8) var<storage, read_write> v_b: array<f32>;
@group(0) @binding(9) var<storage, read> stats: array<f32>;

// One parameter: (m, v, x) after the step, in the CPU's order of operations.
fn adam(g: f32, m0: f32, v0: f32, x0: f32, step: f32) -> vec3<f32> {
    let m = p.beta1 * m0 + (1.0 - p.beta1) * g;
    let v = p.beta2 * v0 + (1.0 - p.beta2) * g * g;
    let x = x0 - step * m / (sqrt(v) + p.eps);
    return vec3<f32>(m, v, x);
}

@compute @workgroup_size(64)
fn step_sparse(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = flat_index(gid, nwg, 64u);
    if i >= p.n_vertices {
        return;
    }
    let norm = sqrt(stats[STAT_GRAD_SQ]);
    let update = is_finite(norm);
    var k = 1.0;
    if norm > p.max_norm {
        k = p.max_norm / norm;
    }
    // The values and both moments share one layout (`value_row`), the gradient its own. WGSL
    // cannot pass a binding to a function, so each page's branch names its bindings.
    let c = p.channels;
    let row = grad_row(i);
    let gi = row.base;
    let vi = value_row(i).base;
    if row.in_b {
        if grad_b[gi + c] == 0.0 {
            return;
        }
        for (var ch = 0u; ch < c; ch++) {
            if update {
                let pi = vi + ch;
                let r = adam(grad_b[gi + ch] * k, m_b[pi], v_b[pi], values_b[pi], p.steps[ch / 4u][ch % 4u]);
                m_b[pi] = r.x;
                v_b[pi] = r.y;
                values_b[pi] = r.z;
            }
            grad_b[gi + ch] = 0.0;
        }
        grad_b[gi + c] = 0.0;
    } else {
        if grad_a[gi + c] == 0.0 {
            return;
        }
        for (var ch = 0u; ch < c; ch++) {
            if update {
                let pi = vi + ch;
                let r = adam(grad_a[gi + ch] * k, m_a[pi], v_a[pi], values_a[pi], p.steps[ch / 4u][ch % 4u]);
                m_a[pi] = r.x;
                v_a[pi] = r.y;
                values_a[pi] = r.z;
            }
            grad_a[gi + ch] = 0.0;
        }
        grad_a[gi + c] = 0.0;
    }
}
