// Kernel `step_sparse`: the sparse Adam step of the grid, mirroring `AdamState::step_sparse`
// (PyTorch SparseAdam semantics: only touched vertices move, untouched moments do not decay)
// after the clipping of `adam::clip_norm_f32` (scale by max_norm / norm when the norm exceeds it).
// The bias-corrected step size and ε are computed on the host in f64, exactly as the CPU does.
// When the norm is not finite the parameters are left alone: the host sees the same norm, rolls
// back to its snapshot and restores the device's. Every touched gradient is cleared for the next
// step, so the gradient buffer is all zeros between steps.
// #include math

struct Adam {
    page_vertices: u32,
    n_vertices: u32,
    pad0: u32,
    pad1: u32,
    step: f32,
    eps: f32,
    beta1: f32,
    beta2: f32,
    max_norm: f32,
    pad2: f32,
    pad3: f32,
    pad4: f32,
}

@group(0) @binding(0) var<uniform> p: Adam;
@group(0) @binding(1) var<storage, read_write> values_a: array<vec2<f32>>;
@group(0) @binding(2) var<storage, read_write> values_b: array<vec2<f32>>;
@group(0) @binding(3) var<storage, read_write> grad_a: array<f32>;
@group(0) @binding(4) var<storage, read_write> grad_b: array<f32>;
@group(0) @binding(5) var<storage, read_write> m_a: array<vec2<f32>>;
@group(0) @binding(6) var<storage, read_write> m_b: array<vec2<f32>>;
@group(0) @binding(7) var<storage, read_write> v_a: array<vec2<f32>>;
@group(0) @binding(8) var<storage, read_write> v_b: array<vec2<f32>>;
@group(0) @binding(9) var<storage, read> stats: array<f32>;

fn adam(g: vec2<f32>, m0: vec2<f32>, v0: vec2<f32>, x0: vec2<f32>) -> array<vec2<f32>, 3> {
    let m = p.beta1 * m0 + (1.0 - p.beta1) * g;
    let v = p.beta2 * v0 + (1.0 - p.beta2) * g * g;
    let x = x0 - p.step * m / (sqrt(v) + p.eps);
    return array<vec2<f32>, 3>(m, v, x);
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
    if i < p.page_vertices {
        let gi = 3u * i;
        if grad_a[gi + 2u] == 0.0 {
            return;
        }
        if update {
            let g = vec2<f32>(grad_a[gi], grad_a[gi + 1u]) * k;
            let r = adam(g, m_a[i], v_a[i], values_a[i]);
            m_a[i] = r[0];
            v_a[i] = r[1];
            values_a[i] = r[2];
        }
        grad_a[gi] = 0.0;
        grad_a[gi + 1u] = 0.0;
        grad_a[gi + 2u] = 0.0;
    } else {
        let j = i - p.page_vertices;
        let gi = 3u * j;
        if grad_b[gi + 2u] == 0.0 {
            return;
        }
        if update {
            let g = vec2<f32>(grad_b[gi], grad_b[gi + 1u]) * k;
            let r = adam(g, m_b[j], v_b[j], values_b[j]);
            m_b[j] = r[0];
            v_b[j] = r[1];
            values_b[j] = r[2];
        }
        grad_b[gi] = 0.0;
        grad_b[gi + 1u] = 0.0;
        grad_b[gi + 2u] = 0.0;
    }
}
