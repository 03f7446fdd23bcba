//! Per-frame noise estimation, so a step like denoise runs only where it is needed.
//!
//! Immerkær's method ("Fast noise variance estimation", CVIU 64(2), 1996): convolve with the
//! difference of two Laplacians N = [[1,−2,1],[−2,4,−2],[1,−2,1]], which annihilates locally linear
//! signal, and take σ = √(π/2) · Σ|I∗N| / (6·n). Windows that touch a masked pixel are skipped, so a
//! hot-pixel column or a saturated star does not pass for noise. This module only measures; it never
//! changes pixels.

/// Immerkær's σ over the interior 3×3 windows whose nine pixels are all valid; `None` when there is
/// no such window (frame smaller than 3×3, or fully masked).
pub fn immerkaer_sigma(img: &[f32], valid: &[bool], width: usize, height: usize) -> Option<f64> {
    if width < 3 || height < 3 {
        return None;
    }
    let mut sum = 0.0f64;
    let mut n = 0usize;
    for y in 1..height - 1 {
        let (a, b, c) = ((y - 1) * width, y * width, (y + 1) * width);
        for x in 1..width - 1 {
            let ok = (x - 1..=x + 1).all(|i| valid[a + i] && valid[b + i] && valid[c + i]);
            if !ok {
                continue;
            }
            let v = img[a + x - 1] - 2.0 * img[a + x] + img[a + x + 1]
                - 2.0 * (img[b + x - 1] - 2.0 * img[b + x] + img[b + x + 1])
                + img[c + x - 1]
                - 2.0 * img[c + x]
                + img[c + x + 1];
            sum += (v as f64).abs();
            n += 1;
        }
    }
    (n > 0).then(|| (std::f64::consts::PI / 2.0).sqrt() * sum / (6.0 * n as f64))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn linear_ramps_have_no_noise() {
        let (w, h) = (20, 10);
        let img: Vec<f32> = (0..w * h).map(|i| (i % w) as f32 * 3.0 + (i / w) as f32 * 0.5).collect();
        assert_eq!(immerkaer_sigma(&img, &vec![true; w * h], w, h), Some(0.0));
        assert_eq!(immerkaer_sigma(&img, &vec![false; w * h], w, h), None);
    }

    #[test]
    fn recovers_gaussian_sigma() {
        // A deterministic xorshift + Box–Muller field of σ = 5: the estimate lands within 3 %.
        let (w, h) = (256, 256);
        let mut s = 0x9E3779B97F4A7C15u64;
        let mut uniform = || {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            ((s >> 11) as f64 + 0.5) / (1u64 << 53) as f64
        };
        let img: Vec<f32> = (0..w * h)
            .map(|_| (5.0 * (-2.0 * uniform().ln()).sqrt() * (std::f64::consts::TAU * uniform()).cos()) as f32)
            .collect();
        let sigma = immerkaer_sigma(&img, &vec![true; w * h], w, h).unwrap();
        assert!((sigma - 5.0).abs() < 0.15, "σ estimate {sigma}");
    }
}
