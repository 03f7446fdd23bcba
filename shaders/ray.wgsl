// Kernel `ray`: one invocation per task, mirroring `Camera::ray` followed by `cpu::box_interval`
// and the CPU's lattice range. The camera arrives as an affine map of the pixel index whose
// coefficients the host takes from `Camera::ray` itself (both camera models are affine in (u, v)),
// so this kernel never duplicates camera math; it only evaluates the map in f32 and clips the ray
// to the box [-1, 1]³.
// #include math

@group(0) @binding(0) var<uniform> p: March;
@group(0) @binding(1) var<storage, read> frames: array<Frame>;
@group(0) @binding(2) var<storage, read> tasks: array<Task>;
@group(0) @binding(3) var<storage, read_write> rays: array<Ray>;

// Slab test of `cpu::box_interval`: (t0, t1, hit).
fn box_interval(o: vec3<f32>, d: vec3<f32>, z_near: f32, z_far: f32) -> vec3<f32> {
    var t0 = z_near;
    var t1 = z_far;
    for (var a = 0u; a < 3u; a++) {
        if abs(d[a]) < 1e-12 {
            if abs(o[a]) > 1.0 {
                return vec3<f32>(0.0, 0.0, 0.0);
            }
            continue;
        }
        let inv = 1.0 / d[a];
        var lo = (-1.0 - o[a]) * inv;
        var hi = (1.0 - o[a]) * inv;
        if lo > hi {
            let s = lo;
            lo = hi;
            hi = s;
        }
        t0 = max(t0, lo);
        t1 = min(t1, hi);
    }
    return vec3<f32>(t0, t1, select(0.0, 1.0, t0 < t1));
}

@compute @workgroup_size(64)
fn ray(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = flat_index(gid, nwg, 64u);
    if i >= p.n_rays {
        return;
    }
    let t = tasks[i];
    let f = frames[t.frame];
    let u = f32(t.u);
    let v = f32(t.v);
    let o = f.o0.xyz + u * f.ou.xyz + v * f.ov.xyz;
    let d = f.d0.xyz + u * f.du.xyz + v * f.dv.xyz;
    var out: Ray;
    out.o = vec4<f32>(o, 0.0);
    out.d = vec4<f32>(d, 0.0);
    out.frame = t.frame;
    out.u = t.u;
    out.v = t.v;
    out.target_value = t.target_value;
    out.z_near = f.z_near;
    out.jitter = t.jitter;
    out.k0 = 0;
    out.k1 = 0;
    let hit = box_interval(o, d, f.z_near, f.z_far);
    if hit.z > 0.5 {
        let k0 = max(ceil((hit.x - f.z_near) / p.step - t.jitter), 0.0);
        let k1 = floor((hit.y - f.z_near) / p.step - t.jitter) + 1.0;
        out.k0 = i32(k0);
        out.k1 = max(i32(k1), i32(k0));
    }
    rays[i] = out;
}
