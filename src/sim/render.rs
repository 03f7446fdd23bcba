//! Noise-free images of one frame: supersampled radiance with sun shadows, Gaussian seeing blur,
//! and the per-pixel truth (depth, mask) at pixel centres.
//!
//! Radiance is in units of the sun's irradiance `E` (a white Lambertian plate facing a head-on sun
//! has radiance `E/π`); the sensor turns it into electrons. Each pixel averages an S×S grid of
//! rays at the centres of its sub-cells (stratified, no jitter, so a test can predict coverage),
//! and the image is rendered with a margin of the blur kernel's radius so light from just outside
//! the frame blurs in as it would on a real detector. This module adds no noise and reads no
//! files; rows are rendered in parallel with rayon, deterministically.

use std::f64::consts::PI;

use glam::DVec3;
use rayon::prelude::*;

use super::camera::FrameGeometry;
use super::scene::{CompiledScene, Hit, Material};
use super::LightingSpec;

/// FWHM of a Gaussian in units of its σ: 2·sqrt(2·ln 2).
pub const FWHM_PER_SIGMA: f64 = 2.354_820_045_030_949_4;

/// One frame's noise-free products, `width × height`, row-major.
#[derive(Clone, Debug)]
pub struct Rendered {
    /// Pixel-averaged radiance after seeing blur.
    pub radiance: Vec<f64>,
    /// `z_cam` of the first surface hit at the pixel centre (metres from the plane through the
    /// body origin perpendicular to the line of sight, positive away from the telescope); 0 where
    /// the centre ray misses.
    pub depth: Vec<f32>,
    /// 1 where the pixel-centre ray hits the object.
    pub mask: Vec<u8>,
}

/// Radiance leaving `hit` toward the telescope.
pub fn shade(scene: &CompiledScene, hit: &Hit, to_eye: DVec3, sun: DVec3, light: &LightingSpec) -> f64 {
    let n = hit.normal;
    if n.dot(sun) <= 0.0 {
        return ambient_radiance(&hit.material, light);
    }
    // The shadow ray starts a micrometre off the surface so it cannot re-hit its own origin.
    if light.shadows && scene.occluded(hit.point + n * 1e-6, sun, 0.0) {
        return ambient_radiance(&hit.material, light);
    }
    sunlit_radiance(&hit.material, n, to_eye, sun, light)
}

/// Earthshine as a uniform ambient irradiance: small, unshadowed, diffuse only (and only what a
/// microfacet coat lets through to the diffuse base).
fn ambient_radiance(m: &Material, light: &LightingSpec) -> f64 {
    let ambient = m.albedo * light.earthshine_irradiance / PI;
    match m.microfacet {
        None => ambient,
        Some(lobe) => ambient * (1.0 - lobe.f0),
    }
}

/// Radiance toward `to_eye` of a surface with unit normal `n` in full sun (unit `sun`), Earthshine
/// included, no shadow test: the value a flat, unshadowed panel has at every pixel.
pub fn sunlit_radiance(m: &Material, n: DVec3, to_eye: DVec3, sun: DVec3, light: &LightingSpec) -> f64 {
    let ambient = ambient_radiance(m, light);
    let cos_i = n.dot(sun);
    if cos_i <= 0.0 {
        return ambient;
    }
    let mut brdf = match m.microfacet {
        None => m.albedo / PI,
        // The base under the coat gets only the light the coat transmits.
        Some(lobe) => m.albedo / PI * (1.0 - lobe.fresnel(cos_i)),
    };
    if m.specular > 0.0 {
        if let Some(h) = (sun + to_eye).try_normalize() {
            let c = n.dot(h).max(0.0);
            brdf += m.specular * (m.shininess + 8.0) / (8.0 * PI) * c.powf(m.shininess);
        }
    }
    if let Some(lobe) = m.microfacet {
        brdf += lobe.brdf(n, sun, to_eye);
    }
    ambient + light.sun_irradiance * cos_i * brdf
}

/// Renders one frame of `width × height` pixels with `supersample²` rays per pixel.
pub fn render(
    scene: &CompiledScene,
    geom: &FrameGeometry,
    light: &LightingSpec,
    width: usize,
    height: usize,
    supersample: usize,
) -> Rendered {
    let sigma = geom.psf_fwhm_px / FWHM_PER_SIGMA;
    let kernel = gaussian_kernel(sigma);
    let margin = kernel.len() / 2;
    let (bw, bh) = (width + 2 * margin, height + 2 * margin);
    let ss = supersample.max(1);
    // Orthographic rays start this far in front of the body origin, beyond every part.
    let near = 2.0 * (scene.bound_center.length() + scene.bound_radius) + 1.0;
    let cull = pixel_cull(scene, geom);

    let mut big = vec![0.0f64; bw * bh];
    let mut depth = vec![0.0f32; width * height];
    let mut mask = vec![0u8; width * height];
    if width == 0 || height == 0 || scene.is_empty() {
        return Rendered { radiance: vec![0.0; width * height], depth, mask };
    }

    big.par_chunks_mut(bw).enumerate().for_each(|(bj, row)| {
        let py0 = bj as f64 - margin as f64;
        for (bi, out) in row.iter_mut().enumerate() {
            let px0 = bi as f64 - margin as f64;
            if !cull.may_cover(px0 + 0.5, py0 + 0.5) {
                continue;
            }
            let mut sum = 0.0;
            for b in 0..ss {
                let py = py0 + (b as f64 + 0.5) / ss as f64;
                for a in 0..ss {
                    let px = px0 + (a as f64 + 0.5) / ss as f64;
                    sum += trace(scene, geom, light, px, py, near);
                }
            }
            *out = sum / (ss * ss) as f64;
        }
    });

    depth.par_chunks_mut(width).zip(mask.par_chunks_mut(width)).enumerate().for_each(|(j, (drow, mrow))| {
        let py = j as f64 + 0.5;
        for i in 0..width {
            let px = i as f64 + 0.5;
            if !cull.may_cover(px, py) {
                continue;
            }
            let (o, d) = geom.ray(px, py, near);
            if !scene.ray_may_hit(o, d) {
                continue;
            }
            if let Some(hit) = scene.intersect(o, d, 0.0, f64::INFINITY) {
                drow[i] = geom.to_camera(hit.point).z as f32;
                mrow[i] = 1;
            }
        }
    });

    let radiance = blur_and_crop(&big, bw, bh, &kernel, width, height);
    Rendered { radiance, depth, mask }
}

fn trace(scene: &CompiledScene, geom: &FrameGeometry, light: &LightingSpec, px: f64, py: f64, near: f64) -> f64 {
    let (o, d) = geom.ray(px, py, near);
    if !scene.ray_may_hit(o, d) {
        return 0.0;
    }
    match scene.intersect(o, d, 0.0, f64::INFINITY) {
        Some(hit) => shade(scene, &hit, -d, geom.sun_dir, light),
        None => 0.0,
    }
}

/// A cheap per-pixel test: pixels whose centre lies farther than the object's projected bounding
/// circle plus a pixel and a half cannot contain any of its sub-pixel rays.
struct PixelCull {
    center: glam::DVec2,
    radius_px: f64,
}

impl PixelCull {
    #[inline]
    fn may_cover(&self, px: f64, py: f64) -> bool {
        let dx = px - self.center.x;
        let dy = py - self.center.y;
        dx * dx + dy * dy <= self.radius_px * self.radius_px
    }
}

fn pixel_cull(scene: &CompiledScene, geom: &FrameGeometry) -> PixelCull {
    let r = scene.bound_radius;
    let everywhere = PixelCull { center: geom.center_px, radius_px: f64::INFINITY };
    match geom.camera_distance_m {
        None => match geom.project(scene.bound_center) {
            Some(c) => PixelCull { center: c, radius_px: r * geom.pixels_per_metre + 1.5 },
            None => everywhere,
        },
        Some(dist) => {
            let z = geom.to_camera(scene.bound_center).z + dist;
            match geom.project(scene.bound_center) {
                // The sphere's image is within the angle asin(r/z) of its centre's direction;
                // bound it by the projection at the sphere's near side, with slack.
                Some(c) if z > 1.5 * r => {
                    PixelCull { center: c, radius_px: 1.5 * r * geom.pixels_per_metre * dist / (z - r) + 1.5 }
                }
                _ => everywhere,
            }
        }
    }
}

/// A normalised, sampled Gaussian over `[-ceil(4σ), ceil(4σ)]`; `[1.0]` (no blur) for σ ≈ 0.
pub fn gaussian_kernel(sigma: f64) -> Vec<f64> {
    if !(sigma.is_finite() && sigma > 1e-6) {
        return vec![1.0];
    }
    let radius = (4.0 * sigma).ceil() as i64;
    let mut k: Vec<f64> = (-radius..=radius).map(|i| (-(i * i) as f64 / (2.0 * sigma * sigma)).exp()).collect();
    let total: f64 = k.iter().sum();
    k.iter_mut().for_each(|v| *v /= total);
    k
}

/// Separable convolution of the margin-padded image, keeping the central `width × height`.
fn blur_and_crop(big: &[f64], bw: usize, bh: usize, kernel: &[f64], width: usize, height: usize) -> Vec<f64> {
    let margin = kernel.len() / 2;
    // Horizontal pass over every padded row, output columns of the frame only.
    let mut horiz = vec![0.0f64; width * bh];
    horiz.par_chunks_mut(width).enumerate().for_each(|(j, out)| {
        let src = &big[j * bw..(j + 1) * bw];
        for (i, o) in out.iter_mut().enumerate() {
            // Output column i sits at padded column i + margin; the kernel spans i..=i + 2·margin.
            *o = kernel.iter().zip(&src[i..i + kernel.len()]).map(|(k, v)| k * v).sum();
        }
    });
    let mut out = vec![0.0f64; width * height];
    out.par_chunks_mut(width).enumerate().for_each(|(j, row)| {
        for (t, k) in kernel.iter().enumerate() {
            let src = &horiz[(j + t) * width..(j + t + 1) * width];
            for (o, v) in row.iter_mut().zip(src) {
                *o += k * v;
            }
        }
    });
    debug_assert_eq!(bh, height + 2 * margin);
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn kernel_is_normalised_with_the_right_width() {
        let sigma = 1.1;
        let k = gaussian_kernel(sigma);
        assert_eq!(k.len(), 2 * 5 + 1);
        assert!((k.iter().sum::<f64>() - 1.0).abs() < 1e-12);
        let var: f64 = k.iter().enumerate().map(|(i, v)| v * (i as f64 - 5.0).powi(2)).sum();
        assert!((var - sigma * sigma).abs() < 1e-3, "sampled variance {var}");
        assert_eq!(gaussian_kernel(0.0), vec![1.0]);
    }

    #[test]
    fn blur_conserves_flux_of_an_interior_point() {
        let kernel = gaussian_kernel(1.3);
        let m = kernel.len() / 2;
        let (w, h) = (21, 17);
        let (bw, bh) = (w + 2 * m, h + 2 * m);
        let mut big = vec![0.0; bw * bh];
        big[(m + 8) * bw + (m + 10)] = 7.0;
        let out = blur_and_crop(&big, bw, bh, &kernel, w, h);
        assert!((out.iter().sum::<f64>() - 7.0).abs() < 1e-9);
        // Peak stays at the source and equals 7·k0².
        let k0 = kernel[m];
        assert!((out[8 * w + 10] - 7.0 * k0 * k0).abs() < 1e-12);
    }
}
