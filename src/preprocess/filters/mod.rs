//! The paper's neighbourhood filters on f32 images, with Pillow's `ImageFilter` semantics.
//!
//! Each function takes a row-major `width × height` image and returns a new one of the same size.
//! Border handling follows Pillow exactly, because the paper's transforms are Pillow's:
//! - rank filters (median, min, max) see the image expanded by edge replication (`ImagingExpand`);
//! - the mode filter counts only in-image pixels of its window, keeps the centre pixel unless the
//!   most frequent value occurs more than twice, and breaks ties towards the smaller value;
//! - `GaussianBlur(radius)` is three passes of an extended box blur (Gwosdek et al. 2011) per axis
//!   with replicated edges, `radius` being the Gaussian's σ: an approximation of the Gaussian
//!   (`gaussian_blur_box`, the chain's `gaussian_blur(method=box)`); the exact one, which the chain
//!   runs by default, is `super::gaussian`;
//! - the 3×3 kernels (SMOOTH, SHARPEN, EDGE_ENHANCE) leave the one-pixel border unchanged.
//!
//! Pillow rounds to 8 bits after each pass; these work in f32 throughout, so on 8-bit inputs they
//! agree with Pillow to the rounding of intermediate passes (tests/preprocess_fixtures.rs states the
//! tolerances) and they never lose 16-bit precision. Nothing here looks at the validity mask: the
//! caller fills masked pixels first (see `calibrate`), so a filter never reads NaN.
//!
//! Speed: every inner loop runs over whole rows or fixed-width lane blocks (min/max/add over
//! slices), which the compiler vectorises, and each band of rows is compiled for AVX-512F/AVX2 when
//! the CPU has them (`simd::simd_dispatch!`); bands run in parallel with rayon. Medians of 5×5 and
//! 7×7 windows use a selection network (`MedianNetwork`): columns are sorted once per row and
//! shared by the neighbouring windows, then a merge network pruned to the middle rank finds the
//! median — 142 min/max per pixel for 5×5 instead of a sort. The box Gaussian runs all six passes
//! of a band of rows in cache, with a halo, instead of six sweeps over the image.

use std::sync::OnceLock;

use rayon::prelude::*;

use super::median25;
use super::simd::simd_dispatch;

mod network;
use network::median_by_network;

/// Rows per rayon task: big enough to amortise scheduling, small enough to balance 2–16 cores.
const ROWS_PER_TASK: usize = 16;
/// Pixels per block of the selection networks: four AVX-512 registers per step, so the step's
/// bookkeeping is shared by 64 pixels, and a 5×5 median's 149 values (38 KB) stay in L1.
const LANES: usize = 64;
/// Largest window the median network is built for (5 and 7); other sizes select by sorting.
const MAX_NETWORK_SIZE: usize = 7;

/// Pillow `MedianFilter(size)`: the median of the `size × size` window, edges replicated.
pub fn median_filter(img: &[f32], width: usize, height: usize, size: usize) -> Vec<f32> {
    if size <= 1 || width == 0 || height == 0 {
        return img.to_vec();
    }
    if size == 3 {
        return median3(img, width, height);
    }
    if size == 5 || size == MAX_NETWORK_SIZE {
        return median_by_network(img, width, height, size);
    }
    rank_filter(img, width, height, size, size * size / 2)
}

/// Pillow `MinFilter(size)`: separable, since the minimum of a square is the minimum of row minima.
pub fn min_filter(img: &[f32], width: usize, height: usize, size: usize) -> Vec<f32> {
    extremum_filter(img, width, height, size, false)
}

/// Pillow `MaxFilter(size)`.
pub fn max_filter(img: &[f32], width: usize, height: usize, size: usize) -> Vec<f32> {
    extremum_filter(img, width, height, size, true)
}

/// Pillow `RankFilter(size, rank)`: the `rank`-th smallest value of the window (0-based), by
/// selection per pixel — the general case; the median filter has faster paths.
pub fn rank_filter(img: &[f32], width: usize, height: usize, size: usize, rank: usize) -> Vec<f32> {
    let r = (size / 2) as isize;
    let n = size * size;
    let rank = rank.min(n - 1);
    let mut out = vec![0.0f32; img.len()];
    out.par_chunks_mut(width * ROWS_PER_TASK).enumerate().for_each(|(chunk, rows)| {
        let mut window = Vec::with_capacity(n);
        for (dy, row) in rows.chunks_mut(width).enumerate() {
            let y = (chunk * ROWS_PER_TASK + dy) as isize;
            for (x, o) in row.iter_mut().enumerate() {
                window.clear();
                for j in -r..=r {
                    let yy = clamp(y + j, height);
                    let line = &img[yy * width..(yy + 1) * width];
                    for i in -r..=r {
                        window.push(line[clamp(x as isize + i, width)]);
                    }
                }
                let (_, v, _) = window.select_nth_unstable_by(rank, f32::total_cmp);
                *o = *v;
            }
        }
    });
    out
}

#[inline]
fn clamp(i: isize, n: usize) -> usize {
    i.clamp(0, n as isize - 1) as usize
}

/// Row `y` of the image padded by `r` replicated pixels on each side.
fn padded_row(img: &[f32], width: usize, y: usize, r: usize, buf: &mut Vec<f32>) {
    let line = &img[y * width..(y + 1) * width];
    buf.clear();
    buf.extend(std::iter::repeat_n(line[0], r));
    buf.extend_from_slice(line);
    buf.extend(std::iter::repeat_n(line[width - 1], r));
}

/// The 3×3 median by the vectorisable network: sort each column triple, then the median of nine is
/// med(max of the three minima, med of the three medians, min of the three maxima).
fn median3(img: &[f32], width: usize, height: usize) -> Vec<f32> {
    let mut out = vec![0.0f32; img.len()];
    out.par_chunks_mut(width * ROWS_PER_TASK)
        .enumerate()
        .for_each(|(chunk, rows)| median3_band(img, width, height, chunk * ROWS_PER_TASK, rows));
    out
}

simd_dispatch! {
    /// Rows `y0..` of the 3×3 median (as many as `rows` holds).
    fn median3_band(img: &[f32], width: usize, height: usize, y0: usize, rows: &mut [f32]) {
        let (mut a, mut b, mut c) = (Vec::new(), Vec::new(), Vec::new());
        let mut lo = vec![0.0f32; width + 2];
        let mut mid = vec![0.0f32; width + 2];
        let mut hi = vec![0.0f32; width + 2];
        for (dy, row) in rows.chunks_mut(width).enumerate() {
            let y = y0 + dy;
            // Rows y − 1 and y are the last row's y and y + 1: pad only the new one.
            if dy == 0 {
                padded_row(img, width, y.saturating_sub(1), 1, &mut a);
                padded_row(img, width, y, 1, &mut b);
            } else {
                std::mem::swap(&mut a, &mut b);
                std::mem::swap(&mut b, &mut c);
            }
            padded_row(img, width, (y + 1).min(height - 1), 1, &mut c);
            // Slice zips (no index bounds checks) and branch-free min/max keep these loops SIMD.
            for ((((p, q), s), (l, m)), hh) in
                a.iter().zip(&b).zip(&c).zip(lo.iter_mut().zip(mid.iter_mut())).zip(hi.iter_mut())
            {
                let (l1, h1) = (fmin(*p, *q), fmax(*p, *q));
                *l = fmin(l1, *s);
                *hh = fmax(h1, *s);
                *m = fmax(l1, fmin(h1, *s));
            }
            let lanes = lo.windows(3).zip(mid.windows(3)).zip(hi.windows(3));
            for (o, ((l, m), hh)) in row.iter_mut().zip(lanes) {
                let max_lo = fmax(fmax(l[0], l[1]), l[2]);
                let min_hi = fmin(fmin(hh[0], hh[1]), hh[2]);
                *o = med3(max_lo, med3(m[0], m[1], m[2]), min_hi);
            }
        }
    }
}

#[inline(always)]
fn med3(a: f32, b: f32, c: f32) -> f32 {
    fmax(fmin(a, b), fmin(fmax(a, b), c))
}

/// min/max without NaN handling (inputs are NaN-free by contract), which compile to minps/maxps.
#[inline(always)]
fn fmin(a: f32, b: f32) -> f32 {
    if a < b {
        a
    } else {
        b
    }
}

#[inline(always)]
fn fmax(a: f32, b: f32) -> f32 {
    if a > b {
        a
    } else {
        b
    }
}

/// Separable min/max with replicated edges: per band of output rows, the row pass over the band
/// and r rows either side into a band buffer, then the column pass from it (one sweep, in cache).
fn extremum_filter(img: &[f32], width: usize, height: usize, size: usize, max: bool) -> Vec<f32> {
    if size <= 1 || width == 0 || height == 0 {
        return img.to_vec();
    }
    let mut out = vec![0.0f32; img.len()];
    out.par_chunks_mut(width * ROWS_PER_TASK)
        .enumerate()
        .for_each(|(chunk, band)| extremum_band(img, width, height, size / 2, max, chunk * ROWS_PER_TASK, band));
    out
}

simd_dispatch! {
    /// Output rows `y0..` of the min (`max` false) or max filter of radius `r`.
    fn extremum_band(img: &[f32], width: usize, height: usize, r: usize, max: bool, y0: usize, band: &mut [f32]) {
        if max {
            extremum_rows_then_columns::<true>(img, width, height, r, y0, band)
        } else {
            extremum_rows_then_columns::<false>(img, width, height, r, y0, band)
        }
    }
}

#[inline(always)]
fn pick<const MAX: bool>(a: f32, b: f32) -> f32 {
    if MAX {
        fmax(a, b)
    } else {
        fmin(a, b)
    }
}

#[inline(always)]
fn extremum_rows_then_columns<const MAX: bool>(
    img: &[f32],
    width: usize,
    height: usize,
    r: usize,
    y0: usize,
    band: &mut [f32],
) {
    let n_out = band.len() / width;
    let (lo, hi) = (y0.saturating_sub(r), (y0 + n_out + r).min(height));
    let mut rows = vec![0.0f32; (hi - lo) * width];
    let mut pad = Vec::with_capacity(width + 2 * r);
    for (k, row) in rows.chunks_mut(width).enumerate() {
        padded_row(img, width, lo + k, r, &mut pad);
        row.copy_from_slice(&pad[..width]);
        for t in 1..=2 * r {
            for (o, &p) in row.iter_mut().zip(&pad[t..t + width]) {
                *o = pick::<MAX>(*o, p);
            }
        }
    }
    let row_of = |y: isize| {
        let yy = clamp(y, height) - lo;
        &rows[yy * width..(yy + 1) * width]
    };
    for (dy, out) in band.chunks_mut(width).enumerate() {
        let y = (y0 + dy) as isize;
        out.copy_from_slice(row_of(y - r as isize));
        for j in (y - r as isize + 1)..=(y + r as isize) {
            for (o, &p) in out.iter_mut().zip(row_of(j)) {
                *o = pick::<MAX>(*o, p);
            }
        }
    }
}

/// Pillow `ModeFilter(size)` (ModeFilter.c): the most frequent value among the in-image pixels of
/// the window, ties to the smaller value, the centre pixel kept unless the mode occurs > 2 times.
/// Values compare exactly, which is Pillow's histogram on 8-bit data and on integer ADU alike.
pub fn mode_filter(img: &[f32], width: usize, height: usize, size: usize) -> Vec<f32> {
    let r = (size / 2) as isize;
    let mut out = vec![0.0f32; img.len()];
    out.par_chunks_mut(width).enumerate().for_each(|(y, row)| {
        let mut window = Vec::with_capacity(size * size);
        for (x, o) in row.iter_mut().enumerate() {
            window.clear();
            for yy in (y as isize - r).max(0)..=(y as isize + r).min(height as isize - 1) {
                for xx in (x as isize - r).max(0)..=(x as isize + r).min(width as isize - 1) {
                    window.push(img[yy as usize * width + xx as usize]);
                }
            }
            window.sort_unstable_by(f32::total_cmp);
            let (mut best, mut best_count) = (window[0], 0usize);
            let mut i = 0;
            while i < window.len() {
                let mut j = i + 1;
                while j < window.len() && window[j] == window[i] {
                    j += 1;
                }
                // Strictly greater: the first (smallest) value wins a tie, as in Pillow's scan.
                if j - i > best_count {
                    best_count = j - i;
                    best = window[i];
                }
                i = j;
            }
            *o = if best_count > 2 { best } else { img[y * width + x] };
        }
    });
    out
}

/// `mode_filter` for data of any precision: values are binned into `levels` equal steps over the
/// image's range (for 256, what an 8-bit export of the frame holds, which is what the paper's
/// Pillow filter saw), the mode is taken over bins with Pillow's rules, and a pixel whose window's
/// mode bin differs from its own takes that bin's centre value; the others keep their exact value.
/// On float data the exact-value filter is the identity (no value repeats). Returns the image and
/// how many pixels changed.
pub fn mode_filter_binned(img: &[f32], width: usize, height: usize, size: usize, levels: usize) -> (Vec<f32>, usize) {
    let (lo, hi) = img.iter().fold((f32::INFINITY, f32::NEG_INFINITY), |(a, b), &v| (a.min(v), b.max(v)));
    if levels < 2 || !(hi > lo) {
        return (img.to_vec(), 0);
    }
    let step = (hi - lo) / (levels - 1) as f32;
    let bins: Vec<f32> = img.iter().map(|&v| ((v - lo) / step).round()).collect();
    let modes = mode_filter(&bins, width, height, size);
    let mut n_changed = 0;
    let out = img
        .iter()
        .zip(bins.iter().zip(&modes))
        .map(|(&v, (&own, &mode))| {
            if mode == own {
                v
            } else {
                n_changed += 1;
                lo + mode * step
            }
        })
        .collect();
    (out, n_changed)
}

/// Pillow `GaussianBlur(radius)`: σ = `radius`, three extended-box passes per axis. The variance is
/// exactly σ², but the kernel is piecewise quadratic rather than Gaussian and the edges are
/// replicated rather than reflected: against the exact Gaussian (`super::gaussian::gaussian_blur`)
/// on the 8-bit test card, 0.7–1.9 levels off away from the edges for σ 1–4 (0.8 at σ = 1.5), and up
/// to 58 levels at a hot pixel in a corner, which replication repeats (tests/preprocess_fixtures.rs
/// measures both). Kept because it is what the paper's transform ran.
pub fn gaussian_blur_box(img: &[f32], width: usize, height: usize, sigma: f64) -> Vec<f32> {
    const PASSES: usize = 3;
    if sigma <= 0.0 {
        return img.to_vec();
    }
    let radius = extended_box_radius(sigma, PASSES);
    box_blur(img, width, height, radius, PASSES)
}

/// The fractional box radius whose `passes`-fold convolution has variance σ² (Pillow's
/// `_gaussian_blur_radius`, after Gwosdek et al., "Theoretical foundations of Gaussian convolution
/// by extended box filtering", 2011, eqs. 7, 11, 14).
pub fn extended_box_radius(sigma: f64, passes: usize) -> f64 {
    let sigma2 = sigma * sigma / passes as f64;
    let big_l = (12.0 * sigma2 + 1.0).sqrt();
    let l = ((big_l - 1.0) / 2.0).floor();
    let a = (2.0 * l + 1.0) * (l * (l + 1.0) - 3.0 * sigma2) / (6.0 * (sigma2 - (l + 1.0) * (l + 1.0)));
    l + a
}

/// Output rows per band of `box_blur`: its halo (passes·(l + 1) rows each side) stays a small
/// fraction, and a band's buffers stay in L2.
const BLUR_BAND_ROWS: usize = 32;

/// Pillow `BoxBlur` with a fractional radius: `passes` horizontal passes then `passes` vertical.
///
/// Each band of output rows is blurred start to finish in cache: the horizontal passes run over
/// the band plus a halo of passes·(l + 1) rows on each side (a pass reads l + 1 rows beyond its
/// output), then each vertical pass shrinks the halo by l + 1. Pillow replicates the edge row of
/// each pass's own input; a band that reaches an image edge holds that edge row at every pass, so
/// clamping the row index gives exactly that. Taps are direct sums (2l + 3 per pixel and pass), so
/// no running-sum rounding accumulates.
pub fn box_blur(img: &[f32], width: usize, height: usize, radius: f64, passes: usize) -> Vec<f32> {
    if width == 0 || height == 0 || passes == 0 || img.len() != width * height {
        return img.to_vec();
    }
    let mut out = vec![0.0f32; img.len()];
    out.par_chunks_mut(width * BLUR_BAND_ROWS)
        .enumerate()
        .for_each(|(band, rows)| box_blur_band(img, width, height, radius, passes, band * BLUR_BAND_ROWS, rows));
    out
}

simd_dispatch! {
    /// Output rows `y0..` of `box_blur` (as many as `rows` holds).
    fn box_blur_band(img: &[f32], width: usize, height: usize, radius: f64, passes: usize, y0: usize, rows: &mut [f32]) {
        let l = radius.floor().max(0.0) as usize;
        let frac = (radius - l as f64) as f32;
        let norm = (1.0 / (2.0 * radius + 1.0)) as f32;
        let reach = l + 1;
        let n_out = rows.len() / width;
        // The image rows a pass's output must cover with `halo` rows on each side.
        let span = |halo: usize| (y0.saturating_sub(halo), (y0 + n_out + halo).min(height));
        let (mut lo, hi) = span(passes * reach);
        let mut cur: Vec<f32> = img[lo * width..hi * width].to_vec();
        let mut pad = Vec::with_capacity(width + 2 * reach);
        for row in cur.chunks_mut(width) {
            for _ in 0..passes {
                box_row(row, l, frac, norm, &mut pad);
            }
        }
        let mut next = Vec::new();
        for pass in 1..=passes {
            let (next_lo, next_hi) = span((passes - pass) * reach);
            next.clear();
            next.resize((next_hi - next_lo) * width, 0.0f32);
            let src = |y: isize| {
                let yy = clamp(y, height) - lo;
                &cur[yy * width..(yy + 1) * width]
            };
            for (i, o) in next.chunks_mut(width).enumerate() {
                let y = (next_lo + i) as isize;
                let l = l as isize;
                o.copy_from_slice(src(y - l));
                for j in (1 - l)..=l {
                    for (o, &p) in o.iter_mut().zip(src(y + j)) {
                        *o += p;
                    }
                }
                for ((o, &p), &q) in o.iter_mut().zip(src(y - l - 1)).zip(src(y + l + 1)) {
                    *o = (*o + frac * (p + q)) * norm;
                }
            }
            std::mem::swap(&mut cur, &mut next);
            lo = next_lo;
        }
        rows.copy_from_slice(&cur);
    }
}

/// One horizontal extended-box pass over one row in place, edges replicated (`ImagingLineBoxBlur`).
#[inline(always)]
fn box_row(row: &mut [f32], l: usize, frac: f32, norm: f32, pad: &mut Vec<f32>) {
    let n = row.len();
    padded_row(row, n, 0, l + 1, pad);
    // pad[x + l + 1] is row[x]: the box covers pad[x + 1 ..= x + 2l + 1], the fractional taps
    // pad[x] and pad[x + 2l + 2].
    row.copy_from_slice(&pad[1..1 + n]);
    for k in 2..=2 * l + 1 {
        for (o, &p) in row.iter_mut().zip(&pad[k..k + n]) {
            *o += p;
        }
    }
    for ((o, &p), &q) in row.iter_mut().zip(&pad[..n]).zip(&pad[2 * l + 2..2 * l + 2 + n]) {
        *o = (*o + frac * (p + q)) * norm;
    }
}

/// Pillow's built-in 3×3 kernels, as (kernel row-major, scale).
pub const SMOOTH: ([f32; 9], f32) = ([1.0, 1.0, 1.0, 1.0, 5.0, 1.0, 1.0, 1.0, 1.0], 13.0);
pub const SHARPEN: ([f32; 9], f32) = ([-2.0, -2.0, -2.0, -2.0, 32.0, -2.0, -2.0, -2.0, -2.0], 16.0);
pub const EDGE_ENHANCE: ([f32; 9], f32) = ([-1.0, -1.0, -1.0, -1.0, 10.0, -1.0, -1.0, -1.0, -1.0], 2.0);

/// Pillow `ImagingFilter` with a 3×3 kernel: interior pixels get Σ k·p / scale, and the one-pixel
/// border is copied unchanged (Pillow's Filter.c does not extend the image for kernels). Pillow
/// pairs kernel row 0 with image row y+1; the row order is kept so asymmetric kernels agree too.
pub fn kernel3x3(img: &[f32], width: usize, height: usize, kernel: &[f32; 9], scale: f32) -> Vec<f32> {
    let mut out = img.to_vec();
    if width < 3 || height < 3 {
        return out;
    }
    let k: Vec<f32> = kernel.iter().map(|v| v / scale).collect();
    out.par_chunks_mut(width).enumerate().skip(1).take(height - 2).for_each(|(y, row)| {
        let below = &img[(y + 1) * width..(y + 2) * width];
        let here = &img[y * width..(y + 1) * width];
        let above = &img[(y - 1) * width..y * width];
        for x in 1..width - 1 {
            row[x] = k[0] * below[x - 1]
                + k[1] * below[x]
                + k[2] * below[x + 1]
                + k[3] * here[x - 1]
                + k[4] * here[x]
                + k[5] * here[x + 1]
                + k[6] * above[x - 1]
                + k[7] * above[x]
                + k[8] * above[x + 1];
        }
    });
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn extended_box_has_the_requested_variance() {
        // Variance of one extended box of radius l + a: (2l+1)·l(l+1)/3 + 2a(l+1)² over (2r+1).
        for sigma in [0.7, 1.5, 2.0, 4.0, 9.3] {
            let r = extended_box_radius(sigma, 3);
            let l = r.floor();
            let a = r - l;
            let var = ((2.0 * l + 1.0) * l * (l + 1.0) / 3.0 + 2.0 * a * (l + 1.0).powi(2)) / (2.0 * r + 1.0);
            assert!((3.0 * var - sigma * sigma).abs() < 1e-9, "σ {sigma}: variance {}", 3.0 * var);
        }
    }

    #[test]
    fn median3_agrees_with_generic_rank_filter() {
        let (w, h) = (23, 17);
        let img: Vec<f32> = (0..w * h).map(|i| ((i * 7919) % 257) as f32 * 0.5).collect();
        assert_eq!(median3(&img, w, h), rank_filter(&img, w, h, 3, 4));
    }

    /// A deterministic test image with repeated values (ties) as well as distinct ones.
    fn test_image(w: usize, h: usize) -> Vec<f32> {
        (0..w * h).map(|i| ((i * 7919 + i / 3) % 257) as f32 * 0.5 - 20.0).collect()
    }

    #[test]
    fn network_medians_agree_with_selection() {
        // Sizes cross the lane width (16) and the row band (16 rows), and are smaller than the window.
        for (w, h) in [(37, 23), (16, 40), (3, 2), (1, 1), (70, 5)] {
            let img = test_image(w, h);
            for size in [5, 7] {
                let got = median_by_network(&img, w, h, size);
                assert_eq!(got, rank_filter(&img, w, h, size, size * size / 2), "{size}×{size} on {w}×{h}");
            }
        }
    }

    /// Pillow's box blur as written: whole-image passes, three along rows, then three along
    /// columns, each replicating its own input's edge.
    fn box_blur_reference(img: &[f32], w: usize, h: usize, radius: f64) -> Vec<f32> {
        let l = radius.floor() as isize;
        let a = radius - l as f64;
        let line = |src: &[f64], n: usize| -> Vec<f64> {
            let at = |i: isize| src[i.clamp(0, n as isize - 1) as usize];
            (0..n as isize)
                .map(|i| {
                    let core: f64 = (-l..=l).map(|k| at(i + k)).sum();
                    (core + a * (at(i - l - 1) + at(i + l + 1))) / (2.0 * radius + 1.0)
                })
                .collect()
        };
        let mut cur: Vec<f64> = img.iter().map(|&v| v as f64).collect();
        for _ in 0..3 {
            cur = cur.chunks(w).flat_map(|r| line(r, w)).collect();
        }
        for _ in 0..3 {
            let mut next = vec![0.0; w * h];
            for x in 0..w {
                let col: Vec<f64> = (0..h).map(|y| cur[y * w + x]).collect();
                for (y, v) in line(&col, h).into_iter().enumerate() {
                    next[y * w + x] = v;
                }
            }
            cur = next;
        }
        cur.into_iter().map(|v| v as f32).collect()
    }

    #[test]
    fn banded_blur_matches_whole_image_passes() {
        // Heights cross the 32-row band with its halo; σ 5 makes the halo 15 rows per side.
        for (w, h, sigma) in [(29, 100, 2.0), (40, 70, 5.0), (7, 3, 2.0), (1, 45, 1.2)] {
            let img = test_image(w, h);
            let got = gaussian_blur_box(&img, w, h, sigma);
            let want = box_blur_reference(&img, w, h, extended_box_radius(sigma, 3));
            let worst = got.iter().zip(&want).map(|(a, b)| (a - b).abs()).fold(0.0f32, f32::max);
            assert!(worst < 1e-3, "{w}×{h} σ {sigma}: max difference {worst}");
        }
    }

    #[test]
    fn binned_mode_acts_on_float_data_and_is_exact_on_8_bit_levels() {
        // Float data near three levels plus noise: no value repeats, so the exact filter changes
        // nothing, while the binned one moves the lone outliers to their neighbours' level.
        let (w, h) = (24, 18);
        let img: Vec<f32> = (0..w * h)
            .map(|i| {
                let level = if (i % w) < 8 {
                    10.0
                } else if (i % w) < 16 {
                    130.0
                } else {
                    250.0
                };
                let outlier = if i % 37 == 5 { 60.0 } else { 0.0 };
                level + outlier + (i as f32 * 0.618).fract() * 0.3
            })
            .collect();
        assert_eq!(mode_filter(&img, w, h, 3), img);
        let (binned, n_changed) = mode_filter_binned(&img, w, h, 3, 256);
        assert!(n_changed >= 8, "{n_changed} changed");
        for (i, (&a, &b)) in img.iter().zip(&binned).enumerate() {
            if i % 37 == 5 && (i % w) % 8 != 0 && (i % w) % 8 != 7 && (i / w) > 0 && (i / w) < h - 1 {
                assert!((b - (a - 60.0)).abs() < 1.5, "outlier {i}: {a} → {b}");
            }
        }
        // 8-bit levels 0..=255 bin to themselves: the same result as the exact filter.
        let bytes: Vec<f32> = (0..w * h)
            .map(|i| {
                if i == 0 {
                    0.0
                } else if i == 1 {
                    255.0
                } else {
                    ((i * 7) % 5) as f32 * 50.0
                }
            })
            .collect();
        assert_eq!(mode_filter_binned(&bytes, w, h, 3, 256).0, mode_filter(&bytes, w, h, 3));
    }

    #[test]
    fn box_blur_preserves_flux_and_constants() {
        let (w, h) = (40, 30);
        let flat = vec![3.25f32; w * h];
        assert!(gaussian_blur_box(&flat, w, h, 2.0).iter().all(|&v| (v - 3.25).abs() < 1e-5));
        let mut spike = vec![0.0f32; w * h];
        spike[15 * w + 20] = 1000.0;
        let total: f32 = gaussian_blur_box(&spike, w, h, 2.0).iter().sum();
        assert!((total - 1000.0).abs() < 1e-2, "flux {total}");
    }
}
