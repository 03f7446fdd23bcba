//! The detector: object electrons plus sky and dark charge, Poisson shot noise, cosmic-ray hits,
//! Gaussian read noise, gain, bias, and 16-bit clipping.
//!
//! Per pixel, `ADU = clip(round(bias + (Poisson(object + sky + dark) + cosmic + N(0, read²)) /
//! gain), 0, saturation)`. Hot pixels are a fixed property of the sensor (drawn once from the
//! scene seed, so they are part of the truth and sit in the same place in every frame); shot
//! noise, read noise and cosmic rays come from the noise seed, one stream per frame and row, so
//! rows can be exposed in parallel with identical results. No flat field and no nonlinearity:
//! the preprocessing stage has no flat to correct with, and a simulator feature nothing measures
//! would only hide bugs.

use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::rng::{tag, Rng};
use super::SimSpec;

/// A pixel with a high dark current.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct HotPixel {
    /// Column.
    pub x: u32,
    /// Row.
    pub y: u32,
    pub dark_e_per_s: f64,
}

/// The sensor's hot pixels: distinct positions, dark currents log-uniform in the spec's range.
pub fn hot_pixels(spec: &SimSpec) -> Vec<HotPixel> {
    let s = &spec.sensor;
    let n_pix = (spec.width * spec.height) as u64;
    let n_hot = (s.n_hot_pixels as u64).min(n_pix / 2);
    let mut rng = Rng::stream(spec.scene_seed, &[tag::HOT_PIXELS]);
    let mut taken = std::collections::HashSet::new();
    let mut out = Vec::with_capacity(n_hot as usize);
    let (lo, hi) = (s.hot_dark_e_per_s[0].max(1e-9), s.hot_dark_e_per_s[1].max(1e-9));
    while (out.len() as u64) < n_hot {
        let idx = rng.below(n_pix);
        let rate = (lo.ln() + (hi.ln() - lo.ln()) * rng.uniform()).exp();
        if taken.insert(idx) {
            out.push(HotPixel {
                x: (idx % spec.width as u64) as u32,
                y: (idx / spec.width as u64) as u32,
                dark_e_per_s: rate,
            });
        }
    }
    out
}

/// Charge deposited by cosmic rays in one frame (electrons per pixel), and how many hit.
pub fn cosmic_rays(spec: &SimSpec, frame_idx: usize) -> (Vec<f32>, usize) {
    let (w, h) = (spec.width, spec.height);
    let mut map = vec![0.0f32; w * h];
    if w == 0 || h == 0 {
        return (map, 0);
    }
    let s = &spec.sensor;
    let mut rng = Rng::stream(spec.seed, &[tag::COSMIC_RAYS, frame_idx as u64]);
    let n = rng.poisson(s.cosmic_rays_per_frame) as usize;
    let (lo, hi) = (s.cosmic_ray_e[0].max(1.0), s.cosmic_ray_e[1].max(1.0));
    let mut deposit = |x: f64, y: f64, e: f64| {
        if x >= 0.0 && y >= 0.0 && (x as usize) < w && (y as usize) < h {
            map[y as usize * w + x as usize] += e as f32;
        }
    };
    for _ in 0..n {
        let (x0, y0) = (rng.uniform() * w as f64, rng.uniform() * h as f64);
        // Charge per pixel crossed, log-uniform: muons and secondaries span an order of magnitude.
        let e = (lo.ln() + (hi.ln() - lo.ln()) * rng.uniform()).exp();
        if rng.uniform() < 0.6 {
            // A short straight track, walked in quarter-pixel steps.
            let len = rng.uniform_in(2.0, 10.0);
            let ang = rng.uniform() * std::f64::consts::TAU;
            let steps = (len * 4.0).ceil() as usize;
            for k in 0..steps {
                let t = k as f64 / 4.0;
                deposit(x0 + t * ang.cos(), y0 + t * ang.sin(), e / 4.0);
            }
        } else {
            // A blob: a bright pixel bleeding into its four neighbours.
            let bleed = rng.uniform_in(0.1, 0.4);
            deposit(x0, y0, e);
            for (dx, dy) in [(1.0, 0.0), (-1.0, 0.0), (0.0, 1.0), (0.0, -1.0)] {
                deposit(x0 + dx, y0 + dy, e * bleed);
            }
        }
    }
    (map, n)
}

/// Exposes one frame: `object_e` is the noise-free object signal in electrons per pixel.
pub fn expose(spec: &SimSpec, frame_idx: usize, object_e: &[f64], hot: &[HotPixel]) -> Vec<u16> {
    let (w, h) = (spec.width, spec.height);
    let s = &spec.sensor;
    let sky_e = s.sky_e_per_s * s.exposure_s;
    let mut dark = vec![0.0f64; w * h];
    for p in hot {
        dark[p.y as usize * w + p.x as usize] += p.dark_e_per_s * s.exposure_s;
    }
    let (cosmic, _) = cosmic_rays(spec, frame_idx);
    let gain = if s.gain_e_per_adu > 0.0 { s.gain_e_per_adu } else { 1.0 };
    let sat = s.saturation_adu as f64;
    let mut adu = vec![0u16; w * h];
    if w == 0 {
        return adu;
    }
    adu.par_chunks_mut(w).enumerate().for_each(|(j, row)| {
        let mut rng = Rng::stream(spec.seed, &[tag::SHOT_NOISE, frame_idx as u64, j as u64]);
        for (i, out) in row.iter_mut().enumerate() {
            let k = j * w + i;
            let mean_e = object_e[k].max(0.0) + sky_e + dark[k];
            let electrons = rng.poisson(mean_e) as f64 + cosmic[k] as f64 + s.read_noise_e * rng.normal();
            let value = (s.bias_adu + electrons / gain).round();
            *out = value.clamp(0.0, sat) as u16;
        }
    });
    adu
}
