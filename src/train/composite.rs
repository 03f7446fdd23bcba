//! Volume compositing along one ray and its exact backward pass, plus the per-frame photometric
//! gain/offset applied to the composited intensity.
//!
//! Transmittance is computed from the running optical depth, T_k = exp(−Σ_{j<k} σ_j δ_j), never as
//! a running product of (1 − α): the product underflows and loses digits after many nearly-opaque
//! samples, the sum does not. α_k = −expm1(−σ_k δ_k) keeps thin samples accurate. Compositing stops
//! after the first sample that leaves T below the termination threshold (instant-ngp's 1e-4); the
//! backward pass sees exactly the same truncated sum, so the gradient is that of the function the
//! forward pass computed. This module knows nothing of fields or cameras: samples in, sums out.

/// What one ray composites to. Background is black (the preprocessed sky is ~0), so there is no
/// background term.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Composite {
    /// Σ w_k c_k.
    pub intensity: f32,
    /// Σ w_k z_k (expected depth, not divided by alpha).
    pub depth: f32,
    /// Σ w_k = 1 − T after the last used sample.
    pub alpha: f32,
    /// Depth at which the accumulated weight reaches alpha / 2, interpolated within the sample
    /// (the median of the ray's termination distribution). The depth maps use it: a surface
    /// blurred along the ray pulls the expected depth toward the side with the longer tail, the
    /// median stays at the surface. Not differentiated (no loss reads it), so only the render path
    /// fills it (`with_median_depth`); training steps and the device's chunk kernels leave it 0.
    pub median_depth: f32,
    /// Number of samples used before early termination.
    pub n_used: usize,
}

/// Per-sample weights and transmittances the backward pass reuses.
#[derive(Clone, Debug, Default)]
pub struct CompositeScratch {
    pub weight: Vec<f32>,
    /// T_{k+1}: transmittance just after sample k.
    pub t_after: Vec<f32>,
}

/// Composite samples in front-to-back order. `t_min` ends the ray once transmittance drops below it.
pub fn composite_forward(
    sigma: &[f32],
    radiance: &[f32],
    delta: &[f32],
    z: &[f32],
    t_min: f32,
    scratch: &mut CompositeScratch,
) -> Composite {
    scratch.weight.clear();
    scratch.t_after.clear();
    let mut optical_depth = 0.0f32;
    let mut t = 1.0f32;
    let mut out = Composite::default();
    for k in 0..sigma.len() {
        let tau = sigma[k].max(0.0) * delta[k];
        let alpha = -(-tau).exp_m1();
        let w = t * alpha;
        optical_depth += tau;
        let t_next = (-optical_depth).exp();
        scratch.weight.push(w);
        scratch.t_after.push(t_next);
        out.intensity += w * radiance[k];
        out.depth += w * z[k];
        t = t_next;
        out.n_used = k + 1;
        if t < t_min {
            break;
        }
    }
    out.alpha = 1.0 - t;
    out
}

/// `c` with its median depth filled in, from the weights `composite_forward` left in `scratch`
/// for the same ray and its sample depths `z`.
pub fn with_median_depth(mut c: Composite, scratch: &CompositeScratch, z: &[f32]) -> Composite {
    c.median_depth = weighted_median(&scratch.weight, z, 0.5 * c.alpha);
    c
}

/// The depth where the running sum of `weight` reaches `half`, linear within the sample that
/// crosses it (its weight spread evenly over the sample's spacing around z); 0 for an empty ray.
fn weighted_median(weight: &[f32], z: &[f32], half: f32) -> f32 {
    if !(half > 0.0) {
        return 0.0;
    }
    let mut acc = 0.0f32;
    for k in 0..weight.len() {
        let next = acc + weight[k];
        if next >= half {
            let frac = if weight[k] > 0.0 { (half - acc) / weight[k] } else { 0.5 };
            // Half a spacing either side of z_k: from the midpoints to the neighbours.
            let lo = if k > 0 { 0.5 * (z[k - 1] + z[k]) } else { z[k] - 0.5 * z.get(1).map_or(0.0, |z1| z1 - z[0]) };
            let hi = if k + 1 < z.len() { 0.5 * (z[k] + z[k + 1]) } else { z[k] + (z[k] - lo) };
            return lo + frac * (hi - lo);
        }
        acc = next;
    }
    z[weight.len().saturating_sub(1)]
}

/// One ray's samples, front to back: density, radiance, spacing and depth of each.
#[derive(Clone, Copy, Debug)]
pub struct Samples<'a> {
    pub sigma: &'a [f32],
    pub radiance: &'a [f32],
    pub delta: &'a [f32],
    pub z: &'a [f32],
}

/// ∂L/∂ of a ray's composited intensity, depth and alpha.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct OutputGrad {
    pub intensity: f32,
    pub depth: f32,
    pub alpha: f32,
}

/// Gradients of a loss with respect to each used sample's density and radiance, given ∂L/∂C,
/// ∂L/∂D and ∂L/∂A of the composited intensity, depth and alpha. Samples past `fwd.n_used` get 0.
///
/// With τ_m = σ_m δ_m: ∂C/∂τ_m = T_{m+1} c_m − Σ_{k>m} w_k c_k, ∂D/∂τ_m likewise with z, and
/// ∂A/∂τ_m = T_N (the final transmittance). Suffix sums are accumulated back to front so no
/// difference of two large sums is ever taken.
pub fn composite_backward(
    samples: Samples,
    fwd: &Composite,
    scratch: &CompositeScratch,
    upstream: OutputGrad,
    d_sigma: &mut [f32],
    d_radiance: &mut [f32],
) {
    let Samples { sigma, radiance, delta, z } = samples;
    let OutputGrad { intensity: d_intensity, depth: d_depth, alpha: d_alpha } = upstream;
    let n = fwd.n_used;
    let t_final = 1.0 - fwd.alpha;
    let mut suffix_c = 0.0f32;
    let mut suffix_z = 0.0f32;
    for k in (0..n).rev() {
        let w = scratch.weight[k];
        let ta = scratch.t_after[k];
        let dc_dtau = ta * radiance[k] - suffix_c;
        let dz_dtau = ta * z[k] - suffix_z;
        let d_tau = d_intensity * dc_dtau + d_depth * dz_dtau + d_alpha * t_final;
        // σ was clamped at 0 in the forward pass; the clamp's gradient is 0 below it.
        d_sigma[k] = if sigma[k] > 0.0 { d_tau * delta[k] } else { 0.0 };
        d_radiance[k] = d_intensity * w;
        suffix_c += w * radiance[k];
        suffix_z += w * z[k];
    }
    for k in n..sigma.len() {
        d_sigma[k] = 0.0;
        d_radiance[k] = 0.0;
    }
}

/// The per-frame photometric model: observed = exp(log_gain) · C + offset.
#[inline]
pub fn apply_appearance(intensity: f32, log_gain: f32, offset: f32) -> f32 {
    log_gain.exp() * intensity + offset
}

/// Backward of `apply_appearance`: (∂L/∂C, ∂L/∂log_gain, ∂L/∂offset) from ∂L/∂observed.
#[inline]
pub fn appearance_backward(intensity: f32, log_gain: f32, d_observed: f32) -> (f32, f32, f32) {
    let g = log_gain.exp();
    (g * d_observed, g * intensity * d_observed, d_observed)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A slab of constant σ over [a, b] inside a ray of fine samples: the termination density is
    /// σ·exp(−σ(z − a)) on the slab, so the median depth is a − ln(1 − α/2)/σ with α = 1 − e^{−σ(b−a)}
    /// (closed form), while the expected depth sits elsewhere.
    #[test]
    fn median_depth_of_a_uniform_slab_matches_the_closed_form() {
        let (a, b, sigma0) = (0.3f32, 0.7f32, 6.0f32);
        let n = 2000;
        let dz = 2.0 / n as f32;
        let z: Vec<f32> = (0..n).map(|k| -1.0 + (k as f32 + 0.5) * dz).collect();
        let sigma: Vec<f32> = z.iter().map(|&z| if (a..b).contains(&z) { sigma0 } else { 0.0 }).collect();
        let radiance = vec![1.0f32; n];
        let delta = vec![dz; n];
        let mut scratch = CompositeScratch::default();
        let c = composite_forward(&sigma, &radiance, &delta, &z, 0.0, &mut scratch);
        let c = with_median_depth(c, &scratch, &z);
        let alpha = 1.0 - (-sigma0 * (b - a)).exp();
        assert!((c.alpha - alpha).abs() < 1e-3, "alpha {} vs {alpha}", c.alpha);
        let want = a - (1.0 - alpha / 2.0).ln() / sigma0;
        assert!((c.median_depth - want).abs() < 2.0 * dz, "median {} vs {want}", c.median_depth);
        assert!((c.depth / c.alpha - want).abs() > 10.0 * dz, "the expected depth should differ here");
    }

    #[test]
    fn median_depth_of_one_opaque_sample_is_inside_that_sample_and_an_empty_ray_gives_zero() {
        let z = [0.0f32, 0.1, 0.2, 0.3];
        let delta = [0.1f32; 4];
        let radiance = [0.5f32; 4];
        let mut s = CompositeScratch::default();
        let c = with_median_depth(composite_forward(&[0.0, 0.0, 1e4, 0.0], &radiance, &delta, &z, 0.0, &mut s), &s, &z);
        assert!((0.15..=0.25).contains(&c.median_depth), "{}", c.median_depth);
        let empty = with_median_depth(composite_forward(&[0.0; 4], &radiance, &delta, &z, 0.0, &mut s), &s, &z);
        assert_eq!(empty.median_depth, 0.0);
    }
}
