// Kernel `grid_train_chunk`: forward and backward of training rays through the dense grid, one
// invocation per ray, mirroring `cpu::grid_train_chunk` step for step: march the ray's lattice
// (skipping samples outside the box or in empty occupancy cells, stopping at the termination
// threshold, `march_grid`), composite front to back (`composite_forward`), apply the frame's
// gain and offset (`apply_appearance`), weigh the residual by the frame's loss weight, then run
// the chain backward (`appearance_backward`, the silhouette prior against the frame's sky
// threshold, `composite_backward`) and scatter each sample's raw gradient onto its 8 corners and
// every channel (`DenseGrid::scatter`: the radiance argument's gradient times Y_j(d) on view
// coefficient j) with float atomics, marking the corners touched for the sparse Adam step.
//
// What comes back to the host is deliberately small: the loss sums (reduced per workgroup) and,
// per frame, the sums Σg, Σu·g, Σv·g of the ray-origin and ray-direction gradients. Because a
// ray is affine in its pixel index, those sums determine the frame's camera gradient exactly; the
// host finishes it in f64 with `Camera::ray_backward`, where the pass-wide camera optimiser lives.
// The direction gradient includes the view-dependent radiance's (∂L/∂d through the SH basis,
// projected onto the sphere as on the CPU), so it reaches the camera through the same sums: for
// an orthographic frame d is the same for every pixel (du = dv = 0), for a pinhole it varies.
// Sums by atomics are order-dependent in the last bits; the CPU's fixed-order merge is not.
// #include math
// #include paged
// #include values
// #include grid
// #include march
// #include reduce
// #include atomics grad_a grad_b stats

@group(0) @binding(0) var<uniform> p: March;
@group(0) @binding(1) var<storage, read> frames: array<Frame>;
@group(0) @binding(2) var<storage, read> rays: array<Ray>;
@group(0) @binding(3) var<storage, read> occ: array<u32>;
@group(0) @binding(4) var<storage, read> values_a: array<f32>;
@group(0) @binding(5) var<storage, read> values_b: array<f32>;
@group(0) @binding(6) var<storage, read_write> grad_a: array<AtomicF32>;
@group(0) @binding(7) var<storage, read_write> grad_b: array<AtomicF32>;
@group(0) @binding(8) var<storage, read_write> samples: array<Sample>;
@group(0) @binding(9) var<storage, read_write> stats: array<AtomicF32>;

// What the backward pass needs of a sample besides a re-evaluation of the grid at `loc`.
struct Sample {
    base: u32,
    fx: f32,
    fy: f32,
    fz: f32,
    z: f32,
    weight: f32,
    t_after: f32,
    pad: f32,
}

fn grad_add(v: u32, ch: u32, x: f32) {
    let row = grad_row(v);
    if row.in_b {
        grad_b_add(row.base + ch, x);
    } else {
        grad_a_add(row.base + ch, x);
    }
}

fn grad_touch(v: u32) {
    let row = grad_row(v);
    if row.in_b {
        grad_b_set(row.base + p.channels, 1.0);
    } else {
        grad_a_set(row.base + p.channels, 1.0);
    }
}

// `DenseGrid::scatter`: trilinear weights onto the 8 corners; channel 0 takes ∂L/∂raw_σ, channel
// 1 ∂L/∂(radiance argument) `d_pre` and view coefficient j `d_pre · Y_j(d)`.
fn scatter(loc: Loc, d_sigma: f32, d_pre: f32, sh: Sh) {
    let r = p.res;
    let n_view = p.channels - 2u;
    for (var dz = 0u; dz < 2u; dz++) {
        let wz = select(1.0 - loc.frac.z, loc.frac.z, dz == 1u);
        for (var dy = 0u; dy < 2u; dy++) {
            let wy = select(1.0 - loc.frac.y, loc.frac.y, dy == 1u);
            for (var dx = 0u; dx < 2u; dx++) {
                let wx = select(1.0 - loc.frac.x, loc.frac.x, dx == 1u);
                let w = wx * wy * wz;
                let v = loc.base + dx + r * (dy + r * dz);
                grad_add(v, 0u, w * d_sigma);
                grad_add(v, 1u, w * d_pre);
                for (var j = 0u; j < n_view; j++) {
                    grad_add(v, 2u + j, w * (d_pre * sh.b[j].x));
                }
                grad_touch(v);
            }
        }
    }
}

@compute @workgroup_size(64)
fn grid_train_chunk(
    @builtin(global_invocation_id) gid: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
) {
    // Rays are dispatched in batches that share the sample scratch: this invocation owns scratch
    // slot `slot` and ray `ray_offset + slot`, valid below `n_rays` (the batch's end).
    let slot = gid.x;
    let i = p.ray_offset + slot;
    var sums = vec3<f32>(0.0);
    if i < p.n_rays {
        let ray = rays[i];
        let first = slot * p.max_samples;
        let sh = view_basis(ray.d.xyz);
        // Forward: march and composite together, storing what the backward pass needs.
        var m = march_start(ray);
        while march_next(&m, ray, sh, p.max_samples) {
            let fr = m.loc.frac;
            samples[first + m.n - 1u] = Sample(m.loc.base, fr.x, fr.y, fr.z, m.z, m.w, m.t, 0.0);
        }
        let n = m.n;
        let intensity = m.intensity;
        let alpha_total = 1.0 - m.t;
        let f = frames[ray.frame];
        let gain = exp(f.log_gain);
        let pred = gain * intensity + f.offset;
        let err = pred - ray.target_value;
        let weight = f.loss_weight;
        let d_pred = 2.0 * weight * err * p.inv_n_rays;
        let d_c = gain * d_pred;
        let d_lg = gain * intensity * d_pred;
        // The α priors (`cpu::alpha_priors`).
        var d_alpha = 0.0;
        var prior = 0.0;
        if p.bg_alpha_weight > 0.0 && ray.target_value < f.sky_below {
            d_alpha = 2.0 * p.bg_alpha_weight * alpha_total * p.inv_n_rays;
            prior = p.bg_alpha_weight * alpha_total * alpha_total;
        }
        if p.opacity_weight > 0.0 {
            d_alpha += p.opacity_weight * (1.0 - 2.0 * alpha_total) * p.inv_n_rays;
            prior += p.opacity_weight * alpha_total * (1.0 - alpha_total);
        }
        sums = vec3<f32>(weight * err * err, prior, f32(n));

        // Backward, back to front with suffix sums (`composite_backward`).
        let t_final = 1.0 - alpha_total;
        var suffix_c = 0.0;
        var g0 = vec3<f32>(0.0);
        var g1 = vec3<f32>(0.0);
        // ∂L/∂(unit direction) through the view-dependent radiance.
        var g_dir = vec3<f32>(0.0);
        for (var kk = 0u; kk < n; kk++) {
            let k = n - 1u - kk;
            let s = samples[first + k];
            var loc: Loc;
            loc.ok = true;
            loc.base = s.base;
            loc.frac = vec3<f32>(s.fx, s.fy, s.fz);
            let e = grid_eval(loc, sh);
            let dc_dtau = s.t_after * e.radiance - suffix_c;
            let d_tau = d_c * dc_dtau + d_alpha * t_final;
            let ds = select(0.0, d_tau * p.step, e.sigma > 0.0);
            let dcr = d_c * s.weight;
            suffix_c += s.weight * e.radiance;
            scatter(loc, ds * e.d_sigma_draw, dcr * e.d_radiance_draw, sh);
            if p.camera_grads != 0u {
                let gx = ds * e.d_sigma_dx + dcr * e.d_radiance_dx;
                g0 += gx;
                g1 += s.z * gx;
                g_dir += dcr * e.d_radiance_draw * e.d_pre_ddir;
            }
        }
        if p.camera_grads != 0u && p.channels > 2u {
            // The field sees d/|d|: ∂L/∂d = (I − n nᵀ) ∂L/∂n / |d|.
            let d = ray.d.xyz;
            let dn = sqrt(d.x * d.x + d.y * d.y + d.z * d.z);
            let nrm = d / dn;
            let proj = nrm.x * g_dir.x + nrm.y * g_dir.y + nrm.z * g_dir.z;
            g1 += (g_dir - nrm * proj) / dn;
        }
        let fs = STAT_FRAMES + ray.frame * FRAME_STATS;
        if p.camera_grads != 0u {
            let u = f32(ray.u);
            let v = f32(ray.v);
            for (var a = 0u; a < 3u; a++) {
                stats_add(fs + a, g0[a]);
                stats_add(fs + 3u + a, u * g0[a]);
                stats_add(fs + 6u + a, v * g0[a]);
                stats_add(fs + 9u + a, g1[a]);
                stats_add(fs + 12u + a, u * g1[a]);
                stats_add(fs + 15u + a, v * g1[a]);
            }
        }
        stats_add(fs + 18u, d_lg);
        stats_add(fs + 19u, d_pred);
    }
    // Loss sums: one atomic per workgroup instead of one per ray.
    let total = workgroup_sum(lid, sums);
    if lid == 0u {
        stats_add(STAT_SQ_ERR, total.x);
        stats_add(STAT_PRIOR, total.y);
        stats_add(STAT_N_SAMPLES, total.z);
    }
}
