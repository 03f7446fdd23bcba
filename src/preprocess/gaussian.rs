//! Exact Gaussian blur of f32 images, with OpenCV `GaussianBlur(src, (0, 0), sigma)`'s conventions.
//!
//! The `gaussian_blur` chain step's default. It is a separable convolution with a sampled Gaussian,
//! as OpenCV defines one for an explicit σ:
//! - taps exp(−x²/2σ²) at the integer offsets x = −r..=r, normalised to sum 1 (`getGaussianKernel`
//!   with σ > 0; its hard-coded binomial tables are used only for σ ≤ 0, which satd never asks for);
//! - kernel size round(2·t·σ + 1) | 1 (`createGaussianKernels`), t = 3 for 8-bit images and t = 4
//!   for every other depth. satd's frames are f32 in data units (ADU, up to 16 bits of range), so
//!   the chain uses t = 4 (`KernelExtent::Float`): it is what cv2 does to the same frame as
//!   float32, and the taps it cuts off would carry 0.3–3.5·10⁻⁵ of the weight for σ 1–4, against
//!   0.2–1.7·10⁻³ at t = 3. OpenCV can stop at 3σ for 8-bit images because it rounds their taps to
//!   multiples of 1/256, which makes the further ones zero anyway; on 16-bit data the shorter
//!   kernel moves the blur of a 30 000 ADU pixel by up to 2.6 ADU (σ = 2). t = 3
//!   (`KernelExtent::EightBit`) is there to reproduce cv2 on uint8 images;
//! - border BORDER_REFLECT_101 (gfedcb|abcdefgh|gfedcba), reflected again where the kernel is wider
//!   than the image, and a one-pixel-wide axis left unfiltered, as OpenCV does.
//!
//! Arithmetic is f32 with f32 taps, like OpenCV's float path, so on float32 input the two agree to
//! a few 10⁻⁷ relative. On uint8 input OpenCV instead rounds the taps to multiples of 1/256 and sums
//! in fixed point; its output then differs from the exact Gaussian by up to 0.85 of a level
//! (tests/preprocess_fixtures.rs measures it and reproduces OpenCV's fixed-point result exactly).
//!
//! Speed: each band of output rows keeps a ring of the 2r + 1 most recent row-filtered source rows,
//! so every source row is row-filtered once per band (plus a 2r-row halo at the band's start) and
//! the column pass reads contiguous rows that are still in cache. Both passes fold the symmetric
//! kernel (r + 1 multiplies per pixel instead of 2r + 1) and accumulate blocks of 64 or 128 pixels
//! in registers across all taps, so a tap costs two loads and no store; the bands are compiled for
//! AVX-512F/AVX2 (`simd::simd_dispatch!`) and run in parallel with rayon.

use rayon::prelude::*;

use super::simd::simd_dispatch;

/// Pixels accumulated at once where the CPU has AVX-512 (eight of its 32 registers): on the
/// development machine, 512², σ = 2, one thread, 0.25 ms against 0.30 ms for 64 and 0.35 ms for 32
/// (256 was no faster).
const WIDE_BLOCK: usize = 128;
/// Pixels accumulated at once otherwise: eight of AVX2's 16 registers, leaving room for the tap
/// and the loads, so the accumulators need not spill (not measured: the development CPU has
/// AVX-512).
const NARROW_BLOCK: usize = 64;

/// Whether `WIDE_BLOCK` fits in the registers of this CPU.
fn wide_blocks() -> bool {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx512f") {
        return true;
    }
    false
}

/// How far the kernel reaches, as a multiple of σ: OpenCV's two kernel-size rules.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum KernelExtent {
    /// ±3σ, OpenCV's rule for 8-bit images.
    EightBit,
    /// ±4σ, OpenCV's rule for all other depths (float32 included); satd's default.
    Float,
}

/// OpenCV's kernel size for σ: round(2·t·σ + 1) made odd (`cvRound(sigma*t*2 + 1) | 1`); 1 (no blur)
/// for σ ≤ 0 or non-finite σ.
pub fn kernel_size(sigma: f64, extent: KernelExtent) -> usize {
    if !(sigma > 0.0 && sigma.is_finite()) {
        return 1;
    }
    let t = match extent {
        KernelExtent::EightBit => 3.0,
        KernelExtent::Float => 4.0,
    };
    // Same order of operations as OpenCV; ties round to even there, which `| 1` makes irrelevant.
    ((sigma * t * 2.0 + 1.0).round_ties_even() as usize) | 1
}

/// The normalised sampled Gaussian of `size` taps (odd), OpenCV `getGaussianKernel(size, sigma)`
/// for σ > 0. σ ≤ 0 or `size` ≤ 1 gives the identity kernel `[1.0]`.
pub fn gaussian_kernel(size: usize, sigma: f64) -> Vec<f64> {
    if size <= 1 || !(sigma > 0.0) {
        return vec![1.0];
    }
    let r = (size / 2) as i64;
    let scale = -0.5 / (sigma * sigma);
    let taps: Vec<f64> = (-r..=r).map(|x| ((x * x) as f64 * scale).exp()).collect();
    let sum: f64 = taps.iter().sum();
    taps.into_iter().map(|t| t / sum).collect()
}

/// The exact Gaussian of σ with the ±4σ kernel (`KernelExtent::Float`), for f32 frames.
pub fn gaussian_blur(img: &[f32], width: usize, height: usize, sigma: f64) -> Vec<f32> {
    gaussian_blur_with(img, width, height, sigma, KernelExtent::Float)
}

/// The exact Gaussian of σ with the kernel size of `extent`: cv2 `GaussianBlur(img, (0, 0), sigma)`
/// on a float32 image (`Float`), or the same convolution in exact arithmetic that OpenCV
/// approximates in fixed point on a uint8 image (`EightBit`).
pub fn gaussian_blur_with(img: &[f32], width: usize, height: usize, sigma: f64, extent: KernelExtent) -> Vec<f32> {
    if width == 0 || height == 0 || img.len() != width * height {
        return img.to_vec();
    }
    let size = kernel_size(sigma, extent);
    let taps: Vec<f32> = gaussian_kernel(size, sigma).into_iter().map(|t| t as f32).collect();
    // OpenCV does not filter along an axis of length 1 (the reflected taps would all be the pixel
    // itself, so only the f32 rounding of the kernel's sum would change it).
    let kx: &[f32] = if width == 1 { &[1.0] } else { &taps };
    let ky: &[f32] = if height == 1 { &[1.0] } else { &taps };
    if kx.len() == 1 && ky.len() == 1 {
        return img.to_vec();
    }
    separable_symmetric(img, width, height, kx, ky)
}

/// OpenCV's BORDER_REFLECT_101 index of `i` on an axis of `n` pixels, reflecting as often as needed.
pub fn reflect101(i: isize, n: usize) -> usize {
    if n <= 1 {
        return 0;
    }
    let n = n as isize;
    let mut i = i;
    loop {
        if i < 0 {
            i = -i;
        } else if i >= n {
            i = 2 * (n - 1) - i;
        } else {
            return i as usize;
        }
    }
}

/// Convolve rows with `kx` and columns with `ky` (odd, symmetric), reflect-101 borders.
fn separable_symmetric(img: &[f32], width: usize, height: usize, kx: &[f32], ky: &[f32]) -> Vec<f32> {
    let rx = kx.len() / 2;
    // Where each position of a row padded by rx on both sides reads in the row.
    let pad_map: Vec<usize> = (0..width + 2 * rx).map(|i| reflect101(i as isize - rx as isize, width)).collect();
    // One band for one thread (no halo to recompute); otherwise about two per thread, so a thread
    // slowed by other load can hand work over while the halo stays a small share.
    let threads = rayon::current_num_threads().max(1);
    let band_rows = if threads == 1 { height } else { height.div_ceil(2 * threads).max(16) };
    let conv = Separable { img, width, height, kx, ky, pad_map: &pad_map, wide: wide_blocks() };
    let mut out = vec![0.0f32; img.len()];
    out.par_chunks_mut(width * band_rows)
        .enumerate()
        .for_each(|(band, rows)| gaussian_band(&conv, band * band_rows, rows));
    out
}

/// One separable convolution, as every band of it reads it: the image, its kernels, where a
/// padded row reads in the row, and whether to use `WIDE_BLOCK` over `NARROW_BLOCK`.
struct Separable<'a> {
    img: &'a [f32],
    width: usize,
    height: usize,
    kx: &'a [f32],
    ky: &'a [f32],
    pad_map: &'a [usize],
    wide: bool,
}

simd_dispatch! {
    /// Output rows `y0..` (as many as `rows` holds) of the separable convolution.
    fn gaussian_band(conv: &Separable, y0: usize, rows: &mut [f32]) {
        let Separable { img, width, height, kx, ky, pad_map, wide } = *conv;
        let (rx, ry) = (kx.len() / 2, ky.len() / 2);
        // Row-filtered source row y lives in slot y % ring. With ring = 2ry + 1 ≤ height a window
        // needs rows y − ry ..= y + ry only (one reflection reaches no further), which are distinct
        // modulo the ring; a shorter image keeps every row.
        let ring = (2 * ry + 1).min(height);
        let mut filtered = vec![0.0f32; ring * width];
        let mut pad = vec![0.0f32; width + 2 * rx];
        let mut slots = vec![0usize; ky.len()];
        let mut next = if ring == height { 0 } else { y0.saturating_sub(ry) };
        for (dy, out) in rows.chunks_mut(width).enumerate() {
            let y = y0 + dy;
            let last = if ring == height { height - 1 } else { (y + ry).min(height - 1) };
            while next <= last {
                let src = &img[next * width..(next + 1) * width];
                pad[rx..rx + width].copy_from_slice(src);
                for i in (0..rx).chain(rx + width..width + 2 * rx) {
                    pad[i] = src[pad_map[i]];
                }
                let slot = next % ring;
                let dst = &mut filtered[slot * width..(slot + 1) * width];
                let tap = |j: usize| &pad[j..j + width];
                if wide {
                    symmetric_taps::<WIDE_BLOCK>(dst, kx, tap);
                } else {
                    symmetric_taps::<NARROW_BLOCK>(dst, kx, tap);
                }
                next += 1;
            }
            for (j, s) in slots.iter_mut().enumerate() {
                *s = reflect101(y as isize + j as isize - ry as isize, height) % ring;
            }
            let filtered = &filtered;
            let tap = |j: usize| &filtered[slots[j] * width..(slots[j] + 1) * width];
            if wide {
                symmetric_taps::<WIDE_BLOCK>(out, ky, tap);
            } else {
                symmetric_taps::<NARROW_BLOCK>(out, ky, tap);
            }
        }
    }
}

/// out[x] = Σ_j k[j]·tap(j)[x] for a symmetric kernel k of 2r + 1 taps, as
/// k[r]·tap(r)[x] + Σ_{j<r} k[j]·(tap(j)[x] + tap(2r − j)[x]). Blocks of `BLOCK` pixels accumulate in
/// a fixed-size array the compiler keeps in registers; the last block is moved back to end at the
/// row's end (recomputing a few pixels) rather than handled by a scalar tail.
#[inline(always)]
fn symmetric_taps<'a, const BLOCK: usize>(out: &mut [f32], k: &[f32], tap: impl Fn(usize) -> &'a [f32]) {
    let n = out.len();
    let r = k.len() / 2;
    if n < BLOCK {
        let centre = &tap(r)[..n];
        for (o, &c) in out.iter_mut().zip(centre) {
            *o = k[r] * c;
        }
        for j in 0..r {
            let (a, b) = (&tap(j)[..n], &tap(2 * r - j)[..n]);
            for ((o, &p), &q) in out.iter_mut().zip(a).zip(b) {
                *o += k[j] * (p + q);
            }
        }
        return;
    }
    let mut x = 0;
    loop {
        let mut acc = [0.0f32; BLOCK];
        let centre = &tap(r)[x..x + BLOCK];
        for i in 0..BLOCK {
            acc[i] = k[r] * centre[i];
        }
        for j in 0..r {
            let (a, b) = (&tap(j)[x..x + BLOCK], &tap(2 * r - j)[x..x + BLOCK]);
            let kj = k[j];
            for i in 0..BLOCK {
                acc[i] += kj * (a[i] + b[i]);
            }
        }
        out[x..x + BLOCK].copy_from_slice(&acc);
        if x + BLOCK == n {
            break;
        }
        x = (x + BLOCK).min(n - BLOCK);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The definition, in f64: every output pixel summed over the full 2-D window.
    fn reference(img: &[f32], w: usize, h: usize, sigma: f64, extent: KernelExtent) -> Vec<f64> {
        let k = gaussian_kernel(kernel_size(sigma, extent), sigma);
        let kx = if w == 1 { vec![1.0] } else { k.clone() };
        let ky = if h == 1 { vec![1.0] } else { k };
        let (rx, ry) = ((kx.len() / 2) as isize, (ky.len() / 2) as isize);
        let mut out = vec![0.0; w * h];
        for y in 0..h {
            for x in 0..w {
                let mut s = 0.0;
                for (j, &wy) in ky.iter().enumerate() {
                    let yy = reflect101(y as isize + j as isize - ry, h);
                    for (i, &wx) in kx.iter().enumerate() {
                        let xx = reflect101(x as isize + i as isize - rx, w);
                        s += wy * wx * img[yy * w + xx] as f64;
                    }
                }
                out[y * w + x] = s;
            }
        }
        out
    }

    fn test_image(w: usize, h: usize) -> Vec<f32> {
        (0..w * h).map(|i| ((i * 7919 + i / 3) % 257) as f32 * 3.5 + 1000.0).collect()
    }

    #[test]
    fn kernel_sizes_follow_opencv() {
        // cv2.getGaussianKernel sizes GaussianBlur picks for uint8 and float32 (checked with cv2).
        let cases = [(1.0, 7, 9), (1.5, 11, 13), (2.0, 13, 17), (4.0, 25, 33), (0.3, 3, 3), (1.25, 9, 11)];
        for (sigma, eight_bit, float) in cases {
            assert_eq!(kernel_size(sigma, KernelExtent::EightBit), eight_bit, "σ {sigma}");
            assert_eq!(kernel_size(sigma, KernelExtent::Float), float, "σ {sigma}");
        }
        assert_eq!(kernel_size(0.0, KernelExtent::Float), 1);
        let k = gaussian_kernel(13, 2.0);
        assert!((k.iter().sum::<f64>() - 1.0).abs() < 1e-15);
        assert!(k.windows(2).take(6).all(|p| p[0] < p[1]) && (k[0] - k[12]).abs() == 0.0);
    }

    #[test]
    fn reflect101_mirrors_without_repeating_the_edge() {
        let got: Vec<usize> = (-6..10).map(|i| reflect101(i, 4)).collect();
        assert_eq!(got, [0, 1, 2, 3, 2, 1, 0, 1, 2, 3, 2, 1, 0, 1, 2, 3]);
        assert_eq!(reflect101(-5, 1), 0);
    }

    #[test]
    fn banded_blur_matches_the_definition() {
        // Sizes cross the 64-pixel block and the bands; σ 4 and 6 on small images reflect the
        // kernel more than once; one-pixel-wide images filter along one axis only.
        let cases = [
            (97, 80, 1.5),
            (64, 64, 2.0),
            (130, 41, 1.0),
            (9, 7, 4.0),
            (40, 3, 6.0),
            (1, 50, 2.0),
            (50, 1, 2.0),
            (1, 1, 2.0),
        ];
        for (w, h, sigma) in cases {
            let img = test_image(w, h);
            for extent in [KernelExtent::EightBit, KernelExtent::Float] {
                let got = gaussian_blur_with(&img, w, h, sigma, extent);
                let want = reference(&img, w, h, sigma, extent);
                let worst = got.iter().zip(&want).map(|(&a, &b)| ((a as f64 - b) / b).abs()).fold(0.0, f64::max);
                assert!(worst < 1e-6, "{w}×{h} σ {sigma} {extent:?}: relative difference {worst}");
            }
        }
    }

    #[test]
    fn both_block_widths_sum_every_tap() {
        // The CPU picks one block width; check both, on rows shorter than, equal to and between
        // whole blocks (the last block overlaps the one before it).
        let k: Vec<f32> = gaussian_kernel(13, 2.0).into_iter().map(|t| t as f32).collect();
        for n in [1, 5, 63, 64, 65, 127, 128, 129, 300] {
            let src: Vec<f32> = (0..n + 12).map(|i| (i * 37 % 101) as f32 + 1.0).collect();
            let want: Vec<f32> = (0..n).map(|x| (0..13).map(|j| k[j] * src[x + j]).sum()).collect();
            let (mut narrow, mut wide) = (vec![0.0f32; n], vec![0.0f32; n]);
            symmetric_taps::<NARROW_BLOCK>(&mut narrow, &k, |j| &src[j..j + n]);
            symmetric_taps::<WIDE_BLOCK>(&mut wide, &k, |j| &src[j..j + n]);
            for got in [&narrow, &wide] {
                let worst = got.iter().zip(&want).map(|(a, b)| ((a - b) / b).abs()).fold(0.0f32, f32::max);
                assert!(worst < 1e-6, "row of {n}: relative difference {worst}");
            }
        }
    }

    #[test]
    fn flat_stays_flat_and_a_spike_keeps_its_flux() {
        let (w, h) = (40, 30);
        let flat = vec![3.25f32; w * h];
        assert!(gaussian_blur(&flat, w, h, 2.0).iter().all(|&v| (v - 3.25).abs() < 1e-5));
        let mut spike = vec![0.0f32; w * h];
        spike[15 * w + 20] = 1000.0;
        let blurred = gaussian_blur(&spike, w, h, 2.0);
        let total: f32 = blurred.iter().sum();
        assert!((total - 1000.0).abs() < 1e-2, "flux {total}");
        // The peak is the centre tap squared: 1000 / (2πσ²) to the kernel's truncation.
        let peak = blurred[15 * w + 20];
        assert!((peak as f64 - 1000.0 / (2.0 * std::f64::consts::PI * 4.0)).abs() < 0.05, "peak {peak}");
        assert_eq!(gaussian_blur(&spike, w, h, 0.0), spike);
    }
}
