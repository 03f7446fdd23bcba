// Kernel `clip_norm_f32`: the squared L2 norm of the field gradient over every channel of the
// touched vertices, the reduction half of `adam::clip_norm_f32` (the scaling half is applied
// inside `step_sparse`, which reads the norm from the same statistics buffer, so no round trip to
// the host is needed between them). Reduced per workgroup, then one atomic add per workgroup.
// #include math
// #include paged
// #include reduce
// #include atomics stats

struct Norm {
    page_vertices: u32,
    n_vertices: u32,
    channels: u32,
    pad1: u32,
}

@group(0) @binding(0) var<uniform> p: Norm;
@group(0) @binding(1) var<storage, read> grad_a: array<f32>;
@group(0) @binding(2) var<storage, read> grad_b: array<f32>;
@group(0) @binding(3) var<storage, read_write> stats: array<AtomicF32>;

@compute @workgroup_size(64)
fn clip_norm_f32(
    @builtin(global_invocation_id) gid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
) {
    let v = flat_index(gid, nwg, 64u);
    var s = 0.0;
    if v < p.n_vertices {
        let row = grad_row(v);
        let g = row.base;
        if row.in_b {
            if grad_b[g + p.channels] != 0.0 {
                for (var ch = 0u; ch < p.channels; ch++) {
                    s += grad_b[g + ch] * grad_b[g + ch];
                }
            }
        } else {
            if grad_a[g + p.channels] != 0.0 {
                for (var ch = 0u; ch < p.channels; ch++) {
                    s += grad_a[g + ch] * grad_a[g + ch];
                }
            }
        }
    }
    let total = workgroup_sum(lid, vec3<f32>(s, 0.0, 0.0));
    if lid == 0u {
        stats_add(STAT_GRAD_SQ, total.x);
    }
}
