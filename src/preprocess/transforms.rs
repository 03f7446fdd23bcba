//! The paper's pointwise photometric transforms and the rotate augmentation, on f32 data.
//!
//! References (checked on 8-bit data in tests/preprocess_fixtures.rs): `exposure` is scikit-image's
//! `adjust_gamma`, `log_transform` its `adjust_log`, `contrast_stretch` its `rescale_intensity`
//! between two percentiles (the skimage gallery's contrast stretching), `negative` its
//! `util.invert`, `pepper_noise` its `random_noise(mode="pepper")`. skimage scales by the dtype's
//! range; here that range is the frame's *full scale* (`full_scale`: 255 for 8-bit sources, 65535
//! for 16-bit, else the brightest valid pixel), so the same formulas hold on 16-bit data in f32.
//! Background-subtracted frames have slightly negative sky; where skimage would reject negatives
//! these transforms are made odd-symmetric (sign(x)·f(|x|)) so noise stays zero-mean and no NaN
//! appears. Nothing here reads the validity mask except to choose statistics.

use crate::frame::{FrameMeta, SampleType};

/// The value skimage would call the dtype maximum: what "white" means for this frame.
pub fn full_scale(meta: &FrameMeta, pixels: &[f32], valid: &[bool]) -> f32 {
    match meta.sample_type {
        Some(SampleType::U8) => 255.0,
        Some(SampleType::U16) => 65535.0,
        Some(SampleType::I16) => 32767.0,
        _ => {
            let max = pixels.iter().zip(valid).filter(|(_, &ok)| ok).map(|(&p, _)| p).fold(0.0f32, f32::max);
            if max > 0.0 {
                max
            } else {
                1.0
            }
        }
    }
}

/// Gamma correction: s·(x/s)^γ·gain, odd-extended for negative x.
pub fn exposure(img: &mut [f32], gamma: f64, gain: f64, scale: f32) {
    let (g, gain, s) = (gamma as f32, gain as f32, scale);
    for p in img.iter_mut() {
        let v = (p.abs() / s).powf(g) * s * gain;
        *p = v.copysign(*p);
    }
}

/// Logarithmic correction: s·log2(1 + x/s)·gain, odd-extended for negative x.
pub fn log_transform(img: &mut [f32], gain: f64, scale: f32) {
    let (gain, s) = (gain as f32, scale);
    for p in img.iter_mut() {
        let v = (1.0 + p.abs() / s).log2() * s * gain;
        *p = v.copysign(*p);
    }
}

/// Negative: full scale minus the value.
pub fn negative(img: &mut [f32], scale: f32) {
    for p in img.iter_mut() {
        *p = scale - *p;
    }
}

/// numpy's default ("linear") percentile of the valid pixels; `None` when none is valid.
pub fn percentile(pixels: &[f32], valid: &[bool], pct: f64) -> Option<f64> {
    let mut v: Vec<f32> = pixels.iter().zip(valid).filter(|(_, &ok)| ok).map(|(&p, _)| p).collect();
    if v.is_empty() {
        return None;
    }
    let pos = (pct.clamp(0.0, 100.0) / 100.0) * (v.len() - 1) as f64;
    let lo = pos.floor() as usize;
    let hi = (lo + 1).min(v.len() - 1);
    let (_, &mut a, upper) = v.select_nth_unstable_by(lo, f32::total_cmp);
    let b = if hi > lo { upper.iter().copied().fold(f32::INFINITY, f32::min) } else { a };
    Some(a as f64 + (pos - lo as f64) * (b as f64 - a as f64))
}

/// Linear stretch of [lo, hi] onto [0, out_max], clipped (skimage `rescale_intensity`). Returns
/// the input range used; a flat frame (lo == hi) is left unchanged and reported as `None`.
pub fn contrast_stretch(img: &mut [f32], lo: f64, hi: f64, out_max: f32) -> Option<(f64, f64)> {
    if !(hi > lo) {
        return None;
    }
    let inv = 1.0 / (hi - lo);
    for p in img.iter_mut() {
        let t = ((*p as f64).clamp(lo, hi) - lo) * inv;
        *p = (t * out_max as f64) as f32;
    }
    Some((lo, hi))
}

/// A tiny deterministic generator (xorshift64*) so pepper noise is reproducible from its seed.
pub struct Rng(u64);

impl Rng {
    pub fn new(seed: u64) -> Self {
        // SplitMix64 scrambling keeps small seeds (0, 1, 2) from giving correlated streams.
        let mut z = seed.wrapping_add(0x9E37_79B9_7F4A_7C15);
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        Rng((z ^ (z >> 31)) | 1)
    }

    /// Uniform in [0, 1).
    pub fn next_f64(&mut self) -> f64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        (self.0.wrapping_mul(0x2545_F491_4F6C_DD1D) >> 11) as f64 / (1u64 << 53) as f64
    }
}

/// Pepper noise: each pixel independently set to `value` with probability `amount`. Returns how
/// many pixels were hit.
pub fn pepper_noise(img: &mut [f32], amount: f64, seed: u64, value: f32) -> usize {
    let mut rng = Rng::new(seed);
    let mut n = 0;
    for p in img.iter_mut() {
        if rng.next_f64() < amount {
            *p = value;
            n += 1;
        }
    }
    n
}

/// Rotation by `angle_deg` (counter-clockwise in display coordinates with row 0 at the top) about
/// the image centre, bilinear, same size. Pixels whose source falls outside become 0 and invalid;
/// a source sample touching a masked pixel marks the output masked too.
pub fn rotate(img: &[f32], valid: &[bool], width: usize, height: usize, angle_deg: f64) -> (Vec<f32>, Vec<bool>) {
    let (s, c) = angle_deg.to_radians().sin_cos();
    let (cx, cy) = (width as f64 / 2.0, height as f64 / 2.0);
    let mut out = vec![0.0f32; img.len()];
    let mut out_valid = vec![false; img.len()];
    for y in 0..height {
        for x in 0..width {
            // Inverse map of the output pixel centre into the source, in continuous coordinates.
            let (u, v) = (x as f64 + 0.5 - cx, y as f64 + 0.5 - cy);
            let sx = c * u - s * v + cx - 0.5;
            let sy = s * u + c * v + cy - 0.5;
            if let Some((val, ok)) = bilinear(img, valid, width, height, sx, sy) {
                out[y * width + x] = val;
                out_valid[y * width + x] = ok;
            }
        }
    }
    (out, out_valid)
}

/// Bilinear sample at pixel-index coordinates (pixel i's centre at i); `None` outside the image.
pub fn bilinear(img: &[f32], valid: &[bool], width: usize, height: usize, x: f64, y: f64) -> Option<(f32, bool)> {
    if !(x > -0.5 && y > -0.5 && x < width as f64 - 0.5 && y < height as f64 - 0.5) {
        return None;
    }
    let x = x.clamp(0.0, (width - 1) as f64);
    let y = y.clamp(0.0, (height - 1) as f64);
    let (x0, y0) = (x.floor() as usize, y.floor() as usize);
    let (x1, y1) = ((x0 + 1).min(width - 1), (y0 + 1).min(height - 1));
    let (fx, fy) = ((x - x0 as f64) as f32, (y - y0 as f64) as f32);
    let i = |xx: usize, yy: usize| yy * width + xx;
    let top = img[i(x0, y0)] * (1.0 - fx) + img[i(x1, y0)] * fx;
    let bottom = img[i(x0, y1)] * (1.0 - fx) + img[i(x1, y1)] * fx;
    let ok = valid[i(x0, y0)] && valid[i(x1, y0)] && valid[i(x0, y1)] && valid[i(x1, y1)];
    Some((top * (1.0 - fy) + bottom * fy, ok))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn percentile_matches_numpy_linear() {
        // numpy.percentile([1, 2, 3, 4], 25) = 1.75; 100 → 4.
        let v = [4.0f32, 1.0, 3.0, 2.0];
        let ok = [true; 4];
        assert_eq!(percentile(&v, &ok, 25.0), Some(1.75));
        assert_eq!(percentile(&v, &ok, 100.0), Some(4.0));
        assert_eq!(percentile(&v, &[false; 4], 50.0), None);
    }

    #[test]
    fn rotate_by_90_permutes_pixels() {
        let (w, h) = (6, 6);
        let img: Vec<f32> = (0..36).map(|i| i as f32).collect();
        let (out, ok) = rotate(&img, &[true; 36], w, h, 90.0);
        // Output (x, y) samples source (w-1-y, x): the top-right corner lands top-left (CCW).
        for y in 0..h {
            for x in 0..w {
                assert!(ok[y * w + x]);
                assert!((out[y * w + x] - img[x * w + (w - 1 - y)]).abs() < 1e-4, "({x},{y})");
            }
        }
    }

    #[test]
    fn odd_extension_keeps_negative_sky_finite() {
        let mut v = vec![-3.0f32, 0.0, 100.0];
        exposure(&mut v, 0.5, 1.0, 255.0);
        assert!(v.iter().all(|p| p.is_finite()) && v[0] < 0.0 && v[1] == 0.0);
        let mut v = vec![-3.0f32, 0.0, 100.0];
        log_transform(&mut v, 1.0, 255.0);
        assert!(v.iter().all(|p| p.is_finite()) && v[0] < 0.0);
    }
}
