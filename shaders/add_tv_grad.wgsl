// Kernel `add_tv_grad`: the total-variation gradient (squared differences to the 6 neighbours)
// added at the vertices this step touched, mirroring `DenseGrid::add_tv_grad`: every channel,
// `w_density` on channel 0 and `w_radiance` on the radiance and every view coefficient. One
// invocation per vertex; a vertex reads its neighbours' values and writes only its own gradient,
// so no atomics. Dispatched only when a TV weight is non-zero (the default is off).
// #include math
// #include paged
// #include values

struct Tv {
    res: u32,
    page_vertices: u32,
    n_vertices: u32,
    channels: u32,
    w_density: f32,
    w_radiance: f32,
    pad1: f32,
    pad2: f32,
}

@group(0) @binding(0) var<uniform> p: Tv;
@group(0) @binding(1) var<storage, read> values_a: array<f32>;
@group(0) @binding(2) var<storage, read> values_b: array<f32>;
@group(0) @binding(3) var<storage, read_write> grad_a: array<f32>;
@group(0) @binding(4) var<storage, read_write> grad_b: array<f32>;

@compute @workgroup_size(64)
fn add_tv_grad(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let v = flat_index(gid, nwg, 64u);
    if v >= p.n_vertices {
        return;
    }
    let row = grad_row(v);
    let g = row.base;
    let touched = select(grad_a[g + p.channels], grad_b[g + p.channels], row.in_b);
    if touched == 0.0 {
        return;
    }
    let r = p.res;
    let i = v % r;
    let j = (v / r) % r;
    let k = v / (r * r);
    for (var ch = 0u; ch < p.channels; ch++) {
        // Neighbours in the CPU's order, so the f32 sum rounds the same way.
        let here = value(v, ch);
        var acc = 0.0;
        if i > 0u {
            acc += here - value(v - 1u, ch);
        }
        if i + 1u < r {
            acc += here - value(v + 1u, ch);
        }
        if j > 0u {
            acc += here - value(v - r, ch);
        }
        if j + 1u < r {
            acc += here - value(v + r, ch);
        }
        if k > 0u {
            acc += here - value(v - r * r, ch);
        }
        if k + 1u < r {
            acc += here - value(v + r * r, ch);
        }
        let w = select(p.w_radiance, p.w_density, ch == 0u);
        let add = 2.0 * w * acc;
        if row.in_b {
            grad_b[g + ch] += add;
        } else {
            grad_a[g + ch] += add;
        }
    }
}
