// Kernel `render_chunk`: composite rays through the dense grid, forward only and without the
// frame's appearance, mirroring `cpu::render_chunk` for `Field::Grid` (march with occupancy and
// early termination, the radiance seen along the ray's direction, then `composite_forward`; lib
// `march`). One invocation per ray; writes the ray's `Composite` as (intensity, depth, alpha,
// n_used). Used for validation renders, so the trainer never downloads the field to score it.
// #include math
// #include paged
// #include values
// #include grid
// #include march

@group(0) @binding(0) var<uniform> p: March;
@group(0) @binding(1) var<storage, read> rays: array<Ray>;
@group(0) @binding(2) var<storage, read> occ: array<u32>;
@group(0) @binding(3) var<storage, read> values_a: array<f32>;
@group(0) @binding(4) var<storage, read> values_b: array<f32>;
@group(0) @binding(5) var<storage, read_write> composites: array<vec4<f32>>;

@compute @workgroup_size(64)
fn render_chunk(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = flat_index(gid, nwg, 64u);
    if i >= p.n_rays {
        return;
    }
    let ray = rays[i];
    let sh = view_basis(ray.d.xyz);
    var m = march_start(ray);
    var depth = 0.0;
    while march_next(&m, ray, sh, UNCAPPED) {
        depth += m.w * m.z;
    }
    composites[i] = vec4<f32>(m.intensity, depth, 1.0 - m.t, f32(m.n));
}
