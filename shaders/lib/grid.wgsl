// The dense grid as the kernels see it: vertex values split over two storage bindings
// (`values_a` holds vertices [0, page_vertices), `values_b` the rest) because a large grid
// exceeds one binding's size cap; trilinear lookup (`locate`, `raw_at`, `grid_eval`, mirroring
// `DenseGrid::locate/raw_at/eval`) and the occupancy test (`occupied`, mirroring
// `Occupancy::occupied`). The including kernel declares `values_a`, `values_b`, `occ` and `p`.

fn vertex(v: u32) -> vec2<f32> {
    if v < p.page_vertices {
        return values_a[v];
    }
    return values_b[v - p.page_vertices];
}

struct Loc {
    ok: bool,
    base: u32,
    frac: vec3<f32>,
}

fn locate(x: vec3<f32>) -> Loc {
    var out: Loc;
    out.ok = false;
    let r = p.res;
    let scale = 0.5 * f32(r - 1u);
    var idx = vec3<u32>(0u);
    for (var a = 0u; a < 3u; a++) {
        let g = (x[a] + 1.0) * scale;
        if !(g >= 0.0 && g <= f32(r - 1u)) {
            return out;
        }
        let i = min(u32(g), r - 2u);
        idx[a] = i;
        out.frac[a] = g - f32(i);
    }
    out.base = (idx.z * r + idx.y) * r + idx.x;
    out.ok = true;
    return out;
}

// Trilinear raw values (x: density, y: radiance) and their gradient with respect to the
// fractional coordinates, in `DenseGrid::raw_at`'s order of operations.
struct Raw {
    val: vec2<f32>,
    gx: vec2<f32>,
    gy: vec2<f32>,
    gz: vec2<f32>,
}

fn raw_at(loc: Loc) -> Raw {
    let r = p.res;
    let b = loc.base;
    let fx = loc.frac.x;
    let fy = loc.frac.y;
    let fz = loc.frac.z;
    let c000 = vertex(b);
    let c100 = vertex(b + 1u);
    let c010 = vertex(b + r);
    let c110 = vertex(b + 1u + r);
    let c001 = vertex(b + r * r);
    let c101 = vertex(b + 1u + r * r);
    let c011 = vertex(b + r + r * r);
    let c111 = vertex(b + 1u + r + r * r);
    let x00 = c000 + fx * (c100 - c000);
    let x10 = c010 + fx * (c110 - c010);
    let x01 = c001 + fx * (c101 - c001);
    let x11 = c011 + fx * (c111 - c011);
    let y0 = x00 + fy * (x10 - x00);
    let y1 = x01 + fy * (x11 - x01);
    var out: Raw;
    out.val = y0 + fz * (y1 - y0);
    let dx00 = c100 - c000;
    let dx10 = c110 - c010;
    let dx01 = c101 - c001;
    let dx11 = c111 - c011;
    let dy0 = dx00 + fy * (dx10 - dx00);
    let dy1 = dx01 + fy * (dx11 - dx01);
    out.gx = dy0 + fz * (dy1 - dy0);
    let ey0 = x10 - x00;
    let ey1 = x11 - x01;
    out.gy = ey0 + fz * (ey1 - ey0);
    out.gz = y1 - y0;
    return out;
}

// `GridEval`: activated density and radiance with their spatial and raw derivatives.
struct Eval {
    sigma: f32,
    radiance: f32,
    d_sigma_dx: vec3<f32>,
    d_radiance_dx: vec3<f32>,
    d_sigma_draw: f32,
    d_radiance_draw: f32,
}

fn grid_eval(loc: Loc) -> Eval {
    let raw = raw_at(loc);
    let scale = 0.5 * f32(p.res - 1u);
    let sp = softplus(raw.val.x);
    let sig = sigmoid(raw.val.x);
    let c = sigmoid(raw.val.y);
    let ds = DENSITY_SCALE * sig;
    let dc = c * (1.0 - c);
    var e: Eval;
    e.sigma = DENSITY_SCALE * sp;
    e.radiance = c;
    e.d_sigma_draw = ds;
    e.d_radiance_draw = dc;
    e.d_sigma_dx = vec3<f32>(ds * raw.gx.x * scale, ds * raw.gy.x * scale, ds * raw.gz.x * scale);
    e.d_radiance_dx = vec3<f32>(dc * raw.gx.y * scale, dc * raw.gy.y * scale, dc * raw.gz.y * scale);
    return e;
}

fn occupied(x: vec3<f32>) -> bool {
    let r = p.occ_res;
    let rf = f32(r);
    var c = vec3<u32>(0u);
    for (var a = 0u; a < 3u; a++) {
        let g = (x[a] + 1.0) * 0.5 * rf;
        if !(g >= 0.0 && g <= rf) {
            return false;
        }
        c[a] = min(u32(g), r - 1u);
    }
    let i = (c.z * r + c.y) * r + c.x;
    return ((occ[i >> 5u] >> (i & 31u)) & 1u) == 1u;
}

// The sample point of lattice index k (`point(ray, z)` on the CPU, in f32 here).
fn sample_z(ray: Ray, k: i32) -> f32 {
    return ray.z_near + (f32(k) + ray.jitter) * p.step;
}
