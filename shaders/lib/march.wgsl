// The march of one ray through the dense grid with front-to-back compositing, shared by
// `render_chunk` and `grid_train_chunk` as the CPU's kernels share `march_grid` and
// `composite_forward`: visit the ray's lattice [k0, k1), skip samples outside the box or (with
// `p.use_occ`) in empty occupancy cells, evaluate the grid at the rest and composite them, and stop
// once the transmittance falls below `p.t_min`. The two are fused because the stop depends on the
// composite. WGSL has no closures, so the march is a cursor: the kernel calls `march_next` until it
// returns false and reads the current sample between calls. Needs `math`, `paged`, `values` and
// `grid`.

struct Marcher {
    // The next lattice index to visit.
    k: i32,
    // Samples composited so far, the current one included.
    n: u32,
    optical_depth: f32,
    // Transmittance after the current sample.
    t: f32,
    // Σ w · radiance up to the current sample.
    intensity: f32,
    // The current sample ended the march (its transmittance is below the threshold).
    done: bool,
    ln_t_min: f32,
    // The current sample: its depth, where it is in the grid, the field there and its weight T·α.
    z: f32,
    loc: Loc,
    e: Eval,
    w: f32,
}

// No cap on the number of samples (`render_chunk` stores none).
const UNCAPPED: u32 = 0xffffffffu;

fn march_start(ray: Ray) -> Marcher {
    var m: Marcher;
    m.k = ray.k0;
    m.t = 1.0;
    m.ln_t_min = -log(p.t_min);
    return m;
}

// Advance to the next sample and composite it. False when the lattice is exhausted, the previous
// sample ended the march, or `cap` samples have been taken and another would follow (that one is
// not evaluated: `grid_train_chunk`'s per-ray sample scratch holds `cap`).
fn march_next(m: ptr<function, Marcher>, ray: Ray, sh: Sh, cap: u32) -> bool {
    if (*m).done {
        return false;
    }
    for (var k = (*m).k; k < ray.k1; k++) {
        let z = sample_z(ray, k);
        let x = ray.o.xyz + z * ray.d.xyz;
        if p.use_occ != 0u && !occupied(x) {
            continue;
        }
        let loc = locate(x);
        if !loc.ok {
            continue;
        }
        if (*m).n >= cap {
            break;
        }
        let e = grid_eval(loc, sh);
        let tau = max(e.sigma, 0.0) * p.step;
        let alpha = -expm1_acc(-tau);
        let w = (*m).t * alpha;
        (*m).optical_depth += tau;
        (*m).t = exp(-(*m).optical_depth);
        (*m).intensity += w * e.radiance;
        (*m).n += 1u;
        (*m).k = k + 1;
        (*m).z = z;
        (*m).loc = loc;
        (*m).e = e;
        (*m).w = w;
        (*m).done = (*m).t < p.t_min || (*m).optical_depth > (*m).ln_t_min;
        return true;
    }
    (*m).done = true;
    return false;
}
