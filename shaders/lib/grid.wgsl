// The dense grid as the kernels see it: `p.channels` f32 values per vertex, vertex-major
// ([raw density, raw radiance, k_1 … k_n], `DenseGrid::values`), read through `value` (lib
// `values`, over the paged bindings); the spherical-harmonic basis (`sh_basis`, mirroring
// `ShBasis::at`); trilinear lookup (`locate`, `trilinear`, `grid_eval`, mirroring
// `DenseGrid::locate/raw_at/eval_at`) and the occupancy test (`occupied`, mirroring
// `Occupancy::occupied`). Needs `math`, `paged` and `values`; the including kernel declares
// `values_a`, `values_b`, `occ` and `p`.
//
// The channel count is a runtime uniform rather than a per-count pipeline: every invocation of a
// dispatch takes the same trip count through the channel loops (no divergence), and one pipeline
// per kernel keeps the device's start-up compile the same for every degree.

// `ShBasis`: per view coefficient j, (Y_j(d), ∂Y_j/∂d) at the unit direction, in the order
// [Y₁₋₁, Y₁₀, Y₁₁, Y₂₋₂, Y₂₋₁, Y₂₀, Y₂₁, Y₂₂] and with the constants of grid.rs.
struct Sh {
    b: array<vec4<f32>, 8>,
}

const SH_C1: f32 = 0.4886025;
const SH_C2_0: f32 = 1.0925485;
const SH_C2_1: f32 = -1.0925485;
const SH_C2_2: f32 = 0.31539157;
const SH_C2_3: f32 = -1.0925485;
const SH_C2_4: f32 = 0.5462742;

// `ShBasis::at`: d is normalised here; a zero direction gives the all-zero basis.
fn sh_basis(d: vec3<f32>) -> Sh {
    var out: Sh;
    let n = sqrt(d.x * d.x + d.y * d.y + d.z * d.z);
    if !(n > 0.0) {
        return out;
    }
    let x = d.x / n;
    let y = d.y / n;
    let z = d.z / n;
    out.b[0] = vec4<f32>(-SH_C1 * y, 0.0, -SH_C1, 0.0);
    out.b[1] = vec4<f32>(SH_C1 * z, 0.0, 0.0, SH_C1);
    out.b[2] = vec4<f32>(-SH_C1 * x, -SH_C1, 0.0, 0.0);
    out.b[3] = vec4<f32>(SH_C2_0 * x * y, SH_C2_0 * y, SH_C2_0 * x, 0.0);
    out.b[4] = vec4<f32>(SH_C2_1 * y * z, 0.0, SH_C2_1 * z, SH_C2_1 * y);
    out.b[5] = vec4<f32>(
        SH_C2_2 * (2.0 * z * z - x * x - y * y),
        -2.0 * SH_C2_2 * x,
        -2.0 * SH_C2_2 * y,
        4.0 * SH_C2_2 * z,
    );
    out.b[6] = vec4<f32>(SH_C2_3 * x * z, SH_C2_3 * z, 0.0, SH_C2_3 * x);
    out.b[7] = vec4<f32>(SH_C2_4 * (x * x - y * y), 2.0 * SH_C2_4 * x, -2.0 * SH_C2_4 * y, 0.0);
    return out;
}

// The basis a ray needs: none for a view-independent grid (`cpu::view_basis`).
fn view_basis(d: vec3<f32>) -> Sh {
    var out: Sh;
    if p.channels > 2u {
        out = sh_basis(d);
    }
    return out;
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

// One channel of `DenseGrid::raw_at`: the trilinear raw value and its gradient with respect to
// the fractional coordinates, as (value, ∂/∂fx, ∂/∂fy, ∂/∂fz), in the CPU's order of operations.
fn trilinear(loc: Loc, ch: u32) -> vec4<f32> {
    let r = p.res;
    let b = loc.base;
    let fx = loc.frac.x;
    let fy = loc.frac.y;
    let fz = loc.frac.z;
    let c000 = value(b, ch);
    let c100 = value(b + 1u, ch);
    let c010 = value(b + r, ch);
    let c110 = value(b + 1u + r, ch);
    let c001 = value(b + r * r, ch);
    let c101 = value(b + 1u + r * r, ch);
    let c011 = value(b + r + r * r, ch);
    let c111 = value(b + 1u + r + r * r, ch);
    let x00 = c000 + fx * (c100 - c000);
    let x10 = c010 + fx * (c110 - c010);
    let x01 = c001 + fx * (c101 - c001);
    let x11 = c011 + fx * (c111 - c011);
    let y0 = x00 + fy * (x10 - x00);
    let y1 = x01 + fy * (x11 - x01);
    let dx00 = c100 - c000;
    let dx10 = c110 - c010;
    let dx01 = c101 - c001;
    let dx11 = c111 - c011;
    let dy0 = dx00 + fy * (dx10 - dx00);
    let dy1 = dx01 + fy * (dx11 - dx01);
    let ey0 = x10 - x00;
    let ey1 = x11 - x01;
    return vec4<f32>(y0 + fz * (y1 - y0), dy0 + fz * (dy1 - dy0), ey0 + fz * (ey1 - ey0), y1 - y0);
}

// `GridEval`: activated density and radiance with their spatial and raw derivatives.
struct Eval {
    sigma: f32,
    radiance: f32,
    d_sigma_dx: vec3<f32>,
    d_radiance_dx: vec3<f32>,
    d_sigma_draw: f32,
    d_radiance_draw: f32,
    // ∂(Σ k_j Y_j)/∂d: how the radiance's argument turns with the view direction.
    d_pre_ddir: vec3<f32>,
}

// `DenseGrid::eval_at`, seen along the direction whose basis is `sh` (ignored without view
// channels): c = sigmoid(raw_c + Σ_j k_j · Y_j(d)).
fn grid_eval(loc: Loc, sh: Sh) -> Eval {
    let scale = 0.5 * f32(p.res - 1u);
    let dens = trilinear(loc, 0u);
    let rad = trilinear(loc, 1u);
    var pre = rad.x;
    var d_pre = rad.yzw;
    var d_pre_ddir = vec3<f32>(0.0);
    for (var j = 0u; j + 2u < p.channels; j++) {
        let t = trilinear(loc, 2u + j);
        let y = sh.b[j];
        pre += t.x * y.x;
        d_pre += t.yzw * y.x;
        d_pre_ddir += t.x * y.yzw;
    }
    let sp = softplus(dens.x);
    let sig = sigmoid(dens.x);
    let c = sigmoid(pre);
    let ds = DENSITY_SCALE * sig;
    let dc = c * (1.0 - c);
    var e: Eval;
    e.sigma = DENSITY_SCALE * sp;
    e.radiance = c;
    e.d_sigma_draw = ds;
    e.d_radiance_draw = dc;
    e.d_sigma_dx = vec3<f32>(ds * dens.y * scale, ds * dens.z * scale, ds * dens.w * scale);
    e.d_radiance_dx = vec3<f32>(dc * d_pre.x * scale, dc * d_pre.y * scale, dc * d_pre.z * scale);
    e.d_pre_ddir = d_pre_ddir;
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
