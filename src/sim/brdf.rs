//! The microfacet lobe of the simulator's glinting materials: a GGX (Trowbridge–Reitz) rough
//! conductor with the separable Smith shadowing–masking term and Schlick's Fresnel.
//!
//! Solar wings glint: a flat panel of polished cells mirrors the sun into the telescope for a few
//! frames of a pass, and the brightest pixel of the object changes by two orders of magnitude
//! along it. A normalised Blinn–Phong lobe (the other materials of [`super::scene::Material`])
//! reproduces neither the height of that flash nor its long tails; the GGX lobe of a physically
//! based renderer does both, so the simulator's glint passes can stand beside independently
//! rendered ones. The lobe is
//!
//! `f(l, v) = D(h)·G(l, v)·F(v·h) / (4·(n·l)·(n·v))`, `h = (l + v)/|l + v|`,
//!
//! with `D(h) = α² / (π·((n·h)²(α² − 1) + 1)²)`, which is normalised over projected solid angle
//! (`∫ D(h)(n·h) dω_h = 1`), `G = G₁(l)·G₁(v)` with
//! `G₁(w) = 2(n·w) / ((n·w) + sqrt(α² + (1 − α²)(n·w)²))`, and
//! `F(c) = f0 + (1 − f0)(1 − c)⁵`. Because `D` is normalised and `G ≤ 1`, the lobe reflects at
//! most the Fresnel fraction of what it receives. This module is pure arithmetic on unit vectors;
//! it casts no rays and knows nothing of the scene.

use std::f64::consts::PI;

use glam::DVec3;
use serde::{Deserialize, Serialize};

/// A GGX microfacet lobe: roughness and normal-incidence reflectance of a rough conductor.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Microfacet {
    /// GGX roughness α (the width of the facet-slope distribution): 0.05 is a polished panel
    /// whose glint lasts a few degrees of the sun's mirror direction, 0.3 a satin metal.
    pub alpha: f64,
    /// Fresnel reflectance at normal incidence (Schlick): 0.9 for aluminium-like metallisation,
    /// 0.04 for bare glass.
    pub f0: f64,
}

impl Microfacet {
    /// The distribution of facet normals, `D(h)`, from the cosine between the facet normal and
    /// the surface normal. Per steradian of facet-normal direction; `∫ D(h)(n·h) dω_h = 1`.
    pub fn distribution(&self, cos_h: f64) -> f64 {
        if cos_h <= 0.0 {
            return 0.0;
        }
        let a2 = self.alpha * self.alpha;
        let t = cos_h * cos_h * (a2 - 1.0) + 1.0;
        a2 / (PI * t * t)
    }

    /// Smith's masking of one direction at cosine `cos_w` from the normal (1 head-on, 0 grazing).
    pub fn smith_g1(&self, cos_w: f64) -> f64 {
        if cos_w <= 0.0 {
            return 0.0;
        }
        let a2 = self.alpha * self.alpha;
        2.0 * cos_w / (cos_w + (a2 + (1.0 - a2) * cos_w * cos_w).sqrt())
    }

    /// Schlick's approximation of the Fresnel reflectance at cosine `cos_d` between the light and
    /// the facet normal.
    pub fn fresnel(&self, cos_d: f64) -> f64 {
        let m = (1.0 - cos_d.clamp(0.0, 1.0)).powi(5);
        self.f0 + (1.0 - self.f0) * m
    }

    /// The lobe's BRDF (per steradian) for unit normal `n`, unit direction toward the light `l`
    /// and unit direction toward the viewer `v`; 0 when either lies below the surface.
    pub fn brdf(&self, n: DVec3, l: DVec3, v: DVec3) -> f64 {
        let (cos_l, cos_v) = (n.dot(l), n.dot(v));
        if cos_l <= 0.0 || cos_v <= 0.0 {
            return 0.0;
        }
        let Some(h) = (l + v).try_normalize() else {
            return 0.0;
        };
        let d = self.distribution(n.dot(h));
        let g = self.smith_g1(cos_l) * self.smith_g1(cos_v);
        let f = self.fresnel(l.dot(h));
        d * g * f / (4.0 * cos_l * cos_v)
    }

    /// The BRDF at the mirror direction of a light at incidence cosine `cos_i` (`h = n`), the
    /// peak of the glint: `F(cos_i)·G₁(cos_i)² / (4π α² cos_i²)`.
    pub fn mirror_brdf(&self, cos_i: f64) -> f64 {
        if cos_i <= 0.0 {
            return 0.0;
        }
        let g1 = self.smith_g1(cos_i);
        self.fresnel(cos_i) * g1 * g1 / (4.0 * PI * self.alpha * self.alpha * cos_i * cos_i)
    }

    /// Whether the parameters describe a lobe that reflects no more than it receives.
    pub fn is_physical(&self) -> bool {
        self.alpha.is_finite() && (1e-3..=1.0).contains(&self.alpha) && (0.0..=1.0).contains(&self.f0)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Midpoint rule over θ in `[0, π/2]` with `n` steps of `f(θ)·sin θ`, times 2π: the integral
    /// over the hemisphere of a function of the polar angle only.
    fn hemisphere_integral(n: usize, f: impl Fn(f64) -> f64) -> f64 {
        let dt = 0.5 * PI / n as f64;
        let sum: f64 = (0..n).map(|k| (k as f64 + 0.5) * dt).map(|t| f(t) * t.sin()).sum();
        2.0 * PI * sum * dt
    }

    #[test]
    fn distribution_is_normalised_over_projected_solid_angle() {
        for alpha in [0.02, 0.05, 0.1, 0.3, 0.7, 1.0] {
            let lobe = Microfacet { alpha, f0: 1.0 };
            let total = hemisphere_integral(400_000, |t| lobe.distribution(t.cos()) * t.cos());
            assert!((total - 1.0).abs() < 1e-6, "α = {alpha}: ∫ D cos = {total}");
        }
        // α = 1 is the uniform distribution of projected area: D = 1/π everywhere.
        let flat = Microfacet { alpha: 1.0, f0: 1.0 };
        assert!((flat.distribution(0.3) - 1.0 / PI).abs() < 1e-15);
    }

    #[test]
    fn masking_is_one_head_on_and_falls_toward_grazing() {
        let lobe = Microfacet { alpha: 0.3, f0: 0.9 };
        assert!((lobe.smith_g1(1.0) - 1.0).abs() < 1e-15);
        assert!(lobe.smith_g1(0.5) < 1.0 && lobe.smith_g1(0.05) < lobe.smith_g1(0.5));
        assert_eq!(lobe.smith_g1(0.0), 0.0);
        assert!((lobe.fresnel(1.0) - 0.9).abs() < 1e-15 && (lobe.fresnel(0.0) - 1.0).abs() < 1e-15);
    }

    #[test]
    fn brdf_at_the_mirror_direction_is_the_closed_form() {
        let lobe = Microfacet { alpha: 0.05, f0: 0.9 };
        let n = DVec3::Z;
        for incidence_deg in [0.0f64, 20.0, 45.0, 70.0] {
            let (s, c) = incidence_deg.to_radians().sin_cos();
            let (l, v) = (DVec3::new(s, 0.0, c), DVec3::new(-s, 0.0, c));
            let f = lobe.brdf(n, l, v);
            let want = lobe.mirror_brdf(c);
            assert!((f - want).abs() <= 1e-12 * want, "{incidence_deg}°: {f} vs {want}");
        }
        // Head on: D(n) = 1/(πα²), G = 1, F = f0.
        let head_on = lobe.brdf(n, n, n);
        assert!((head_on - 0.9 / (4.0 * PI * 0.05 * 0.05)).abs() < 1e-9);
        assert_eq!(lobe.brdf(n, -n, n), 0.0);
    }

    /// White furnace: over the outgoing hemisphere, `∫ f(l, v)(n·v) dω_v` is the fraction of the
    /// light the lobe reflects. It stays below F, and for a polished lobe it is within a few
    /// percent of it at moderate incidence (Smith's masking costs little there).
    #[test]
    fn lobe_reflects_at_most_the_fresnel_fraction() {
        for (alpha, f0) in [(0.05, 1.0), (0.05, 0.9), (0.3, 1.0)] {
            let lobe = Microfacet { alpha, f0 };
            for incidence_deg in [0.0f64, 30.0, 60.0] {
                let (s, c) = incidence_deg.to_radians().sin_cos();
                let l = DVec3::new(s, 0.0, c);
                // Integrate over the half-vector hemisphere, where the lobe is centred:
                // dω_v = 4 (v·h) dω_h, so the integrand is D·G·F·(l·h)/(n·l).
                let (n_t, n_p) = (3000, 720);
                let (dt, dp) = (0.5 * PI / n_t as f64, 2.0 * PI / n_p as f64);
                let mut total = 0.0;
                for i in 0..n_t {
                    let t = (i as f64 + 0.5) * dt;
                    for j in 0..n_p {
                        let p = (j as f64 + 0.5) * dp;
                        let h = DVec3::new(t.sin() * p.cos(), t.sin() * p.sin(), t.cos());
                        let lh = l.dot(h);
                        if lh <= 0.0 {
                            continue;
                        }
                        let v = 2.0 * lh * h - l;
                        if v.z <= 0.0 {
                            continue;
                        }
                        let g = lobe.smith_g1(c) * lobe.smith_g1(v.z);
                        total += lobe.distribution(h.z) * g * lobe.fresnel(lh) * lh / c * t.sin() * dt * dp;
                    }
                }
                let fresnel = lobe.fresnel(c);
                assert!(total <= fresnel * 1.0001, "α {alpha}, {incidence_deg}°: reflects {total} > F {fresnel}");
                if alpha <= 0.05 && incidence_deg <= 30.0 {
                    assert!(total > 0.97 * fresnel, "α {alpha}, {incidence_deg}°: reflects only {total}");
                }
            }
        }
    }
}
