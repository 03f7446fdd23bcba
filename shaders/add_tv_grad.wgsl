// Kernel `add_tv_grad`: the total-variation gradient (squared differences to the 6 neighbours)
// added at the vertices this step touched, mirroring `DenseGrid::add_tv_grad`. One invocation per
// vertex; a vertex reads its neighbours' values and writes only its own gradient, so no atomics.
// Dispatched only when a TV weight is non-zero (the default is off).
// #include math

struct Tv {
    res: u32,
    page_vertices: u32,
    n_vertices: u32,
    pad: u32,
    w_density: f32,
    w_radiance: f32,
    pad1: f32,
    pad2: f32,
}

@group(0) @binding(0) var<uniform> p: Tv;
@group(0) @binding(1) var<storage, read> values_a: array<vec2<f32>>;
@group(0) @binding(2) var<storage, read> values_b: array<vec2<f32>>;
@group(0) @binding(3) var<storage, read_write> grad_a: array<f32>;
@group(0) @binding(4) var<storage, read_write> grad_b: array<f32>;

fn vertex(v: u32) -> vec2<f32> {
    if v < p.page_vertices {
        return values_a[v];
    }
    return values_b[v - p.page_vertices];
}

@compute @workgroup_size(64)
fn add_tv_grad(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let v = flat_index(gid, nwg, 64u);
    if v >= p.n_vertices {
        return;
    }
    let on_a = v < p.page_vertices;
    let g = select(3u * (v - p.page_vertices), 3u * v, on_a);
    let touched = select(grad_b[g + 2u], grad_a[g + 2u], on_a);
    if touched == 0.0 {
        return;
    }
    let r = p.res;
    let i = v % r;
    let j = (v / r) % r;
    let k = v / (r * r);
    let here = vertex(v);
    var acc = vec2<f32>(0.0);
    if i > 0u {
        acc += here - vertex(v - 1u);
    }
    if i + 1u < r {
        acc += here - vertex(v + 1u);
    }
    if j > 0u {
        acc += here - vertex(v - r);
    }
    if j + 1u < r {
        acc += here - vertex(v + r);
    }
    if k > 0u {
        acc += here - vertex(v - r * r);
    }
    if k + 1u < r {
        acc += here - vertex(v + r * r);
    }
    let add = vec2<f32>(2.0 * p.w_density * acc.x, 2.0 * p.w_radiance * acc.y);
    if on_a {
        grad_a[g] += add.x;
        grad_a[g + 1u] += add.y;
    } else {
        grad_b[g] += add.x;
        grad_b[g + 1u] += add.y;
    }
}
