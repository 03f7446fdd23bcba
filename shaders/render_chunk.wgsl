// Kernel `render_chunk`: composite rays through the dense grid, forward only and without the
// frame's appearance, mirroring `cpu::render_chunk` for `Field::Grid` (march with occupancy and
// early termination, the radiance seen along the ray's direction, then `composite_forward`). One invocation per ray; writes the ray's
// `Composite` as (intensity, depth, alpha, n_used). Used for validation renders, so the trainer
// never downloads the field to score it.
// #include math
// #include grid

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
    let ln_t_min = -log(p.t_min);
    var optical_depth = 0.0;
    var t = 1.0;
    var intensity = 0.0;
    var depth = 0.0;
    var n = 0u;
    for (var k = ray.k0; k < ray.k1; k++) {
        let z = sample_z(ray, k);
        let x = ray.o.xyz + z * ray.d.xyz;
        if p.use_occ != 0u && !occupied(x) {
            continue;
        }
        let loc = locate(x);
        if !loc.ok {
            continue;
        }
        let e = grid_eval(loc, sh);
        let tau = max(e.sigma, 0.0) * p.step;
        let alpha = -expm1_acc(-tau);
        let w = t * alpha;
        optical_depth += tau;
        t = exp(-optical_depth);
        intensity += w * e.radiance;
        depth += w * z;
        n += 1u;
        if t < p.t_min || optical_depth > ln_t_min {
            break;
        }
    }
    composites[i] = vec4<f32>(intensity, depth, 1.0 - t, f32(n));
}
