//! Image quality metrics: PSNR and SSIM, as the paper reports them and as scikit-image computes them.
//!
//! `psnr` is 10·log10(peak² / MSE) (skimage `peak_signal_noise_ratio` with `data_range = peak`).
//! `ssim` is Wang et al. 2004 with an 11×11 Gaussian window (σ = 1.5, truncated at 3.5σ), K1 = 0.01,
//! K2 = 0.03, population covariances and symmetric ("reflect") borders, averaged over the map with a
//! 5-pixel border cropped: exactly skimage's `structural_similarity(a, b, gaussian_weights=True,
//! sigma=1.5, use_sample_covariance=False, data_range=R)`, checked against its values in
//! `tests/metrics.rs`. The masked variants average over the masked pixels only (PSNR: the MSE over
//! the mask; SSIM: the mean of the full SSIM map over the mask, borders included).
//!
//! Pure functions on slices: no frames, no files. Images are row-major, `width * height` long; a
//! length mismatch is a caller bug (two images of one evaluation always share a size) and panics.

/// Gaussian window parameters of Wang et al. 2004, as skimage uses them.
const SSIM_SIGMA: f64 = 1.5;
const SSIM_TRUNCATE: f64 = 3.5;
const SSIM_K1: f64 = 0.01;
const SSIM_K2: f64 = 0.03;

/// Peak signal-to-noise ratio in dB. Identical images give `f64::INFINITY` (as skimage does).
pub fn psnr(a: &[f32], b: &[f32], peak: f64) -> f64 {
    assert_eq!(a.len(), b.len(), "psnr: images differ in size");
    let sse: f64 = a.iter().zip(b).map(|(&x, &y)| (x as f64 - y as f64).powi(2)).sum();
    psnr_from_mse(sse / a.len().max(1) as f64, peak)
}

/// PSNR over the pixels where `mask` is true; `None` when the mask selects nothing.
pub fn psnr_masked(a: &[f32], b: &[f32], mask: &[bool], peak: f64) -> Option<f64> {
    assert!(a.len() == b.len() && a.len() == mask.len(), "psnr_masked: images differ in size");
    let (mut sse, mut n) = (0.0f64, 0usize);
    for ((&x, &y), &m) in a.iter().zip(b).zip(mask) {
        if m {
            sse += (x as f64 - y as f64).powi(2);
            n += 1;
        }
    }
    (n > 0).then(|| psnr_from_mse(sse / n as f64, peak))
}

fn psnr_from_mse(mse: f64, peak: f64) -> f64 {
    if mse == 0.0 {
        f64::INFINITY
    } else {
        10.0 * (peak * peak / mse).log10()
    }
}

/// Mean SSIM (skimage's definition: the SSIM map averaged with a 5-pixel border cropped).
pub fn ssim(a: &[f32], b: &[f32], width: usize, height: usize, data_range: f64) -> f64 {
    let map = ssim_map(a, b, width, height, data_range);
    let pad = ssim_radius();
    let (mut sum, mut n) = (0.0f64, 0usize);
    for y in pad..height.saturating_sub(pad) {
        for x in pad..width.saturating_sub(pad) {
            sum += map[y * width + x];
            n += 1;
        }
    }
    if n == 0 {
        // An image smaller than the window: fall back to the whole map rather than divide by zero.
        return map.iter().sum::<f64>() / map.len().max(1) as f64;
    }
    sum / n as f64
}

/// Mean of the SSIM map over the pixels where `mask` is true; `None` when it selects nothing.
pub fn ssim_masked(a: &[f32], b: &[f32], mask: &[bool], width: usize, height: usize, data_range: f64) -> Option<f64> {
    assert_eq!(mask.len(), width * height, "ssim_masked: mask differs in size");
    let map = ssim_map(a, b, width, height, data_range);
    let (mut sum, mut n) = (0.0f64, 0usize);
    for (&s, &m) in map.iter().zip(mask) {
        if m {
            sum += s;
            n += 1;
        }
    }
    (n > 0).then(|| sum / n as f64)
}

/// The per-pixel SSIM map (Wang 2004 eq. 13 with local Gaussian-weighted statistics).
pub fn ssim_map(a: &[f32], b: &[f32], width: usize, height: usize, data_range: f64) -> Vec<f64> {
    assert!(a.len() == width * height && b.len() == width * height, "ssim: images differ in size");
    let kernel = gaussian_kernel(SSIM_SIGMA, ssim_radius());
    let x: Vec<f64> = a.iter().map(|&v| v as f64).collect();
    let y: Vec<f64> = b.iter().map(|&v| v as f64).collect();
    let xx: Vec<f64> = x.iter().map(|v| v * v).collect();
    let yy: Vec<f64> = y.iter().map(|v| v * v).collect();
    let xy: Vec<f64> = x.iter().zip(&y).map(|(p, q)| p * q).collect();
    let [ux, uy, uxx, uyy, uxy] = [&x, &y, &xx, &yy, &xy].map(|img| blur_reflect(img, width, height, &kernel));
    let c1 = (SSIM_K1 * data_range).powi(2);
    let c2 = (SSIM_K2 * data_range).powi(2);
    (0..width * height)
        .map(|i| {
            let vx = uxx[i] - ux[i] * ux[i];
            let vy = uyy[i] - uy[i] * uy[i];
            let vxy = uxy[i] - ux[i] * uy[i];
            let num = (2.0 * ux[i] * uy[i] + c1) * (2.0 * vxy + c2);
            let den = (ux[i] * ux[i] + uy[i] * uy[i] + c1) * (vx + vy + c2);
            num / den
        })
        .collect()
}

/// Window radius as scipy.ndimage computes it: int(truncate·σ + 0.5) = 5, an 11×11 window.
fn ssim_radius() -> usize {
    (SSIM_TRUNCATE * SSIM_SIGMA + 0.5) as usize
}

fn gaussian_kernel(sigma: f64, radius: usize) -> Vec<f64> {
    let r = radius as i64;
    let w: Vec<f64> = (-r..=r).map(|i| (-0.5 * (i * i) as f64 / (sigma * sigma)).exp()).collect();
    let total: f64 = w.iter().sum();
    w.into_iter().map(|v| v / total).collect()
}

/// scipy.ndimage "reflect" border: the edge pixel is repeated (d c b a | a b c d).
fn reflect(i: i64, n: usize) -> usize {
    let n = n as i64;
    let period = 2 * n;
    let mut j = i.rem_euclid(period);
    if j >= n {
        j = period - 1 - j;
    }
    j as usize
}

/// Separable convolution with symmetric borders, rows then columns, in f64.
fn blur_reflect(img: &[f64], width: usize, height: usize, kernel: &[f64]) -> Vec<f64> {
    let r = (kernel.len() / 2) as i64;
    let mut rows = vec![0.0; img.len()];
    for y in 0..height {
        let line = &img[y * width..(y + 1) * width];
        for x in 0..width {
            let mut acc = 0.0;
            for (k, &w) in kernel.iter().enumerate() {
                acc += w * line[reflect(x as i64 + k as i64 - r, width)];
            }
            rows[y * width + x] = acc;
        }
    }
    let mut out = vec![0.0; img.len()];
    for y in 0..height {
        for (k, &w) in kernel.iter().enumerate() {
            let src = reflect(y as i64 + k as i64 - r, height);
            let (dst_row, src_row) = (&mut out[y * width..(y + 1) * width], &rows[src * width..(src + 1) * width]);
            for (d, &s) in dst_row.iter_mut().zip(src_row) {
                *d += w * s;
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn psnr_closed_form() {
        // MSE = 4 on a peak of 255: 10·log10(255²/4).
        let a = vec![10.0f32; 100];
        let b = vec![12.0f32; 100];
        let expected = 10.0 * (255.0f64 * 255.0 / 4.0).log10();
        assert!((psnr(&a, &b, 255.0) - expected).abs() < 1e-12);
        assert_eq!(psnr(&a, &a, 255.0), f64::INFINITY);
        assert_eq!(psnr_masked(&a, &b, &[false; 100], 255.0), None);
    }

    #[test]
    fn ssim_of_identical_images_is_one() {
        let a: Vec<f32> = (0..30 * 20).map(|i| ((i * 37) % 101) as f32).collect();
        assert!((ssim(&a, &a, 30, 20, 100.0) - 1.0).abs() < 1e-12);
    }

    #[test]
    fn reflect_matches_scipy() {
        // scipy 'reflect' on n = 4: index -1 → 0, -2 → 1, 4 → 3, 5 → 2.
        assert_eq!([-2, -1, 0, 3, 4, 5].map(|i| reflect(i, 4)), [1, 0, 0, 3, 3, 2]);
    }
}
