//! The paper's neighbourhood filters on f32 images, with Pillow's `ImageFilter` semantics.
//!
//! Each function takes a row-major `width × height` image and returns a new one of the same size.
//! Border handling follows Pillow exactly, because the paper's transforms are Pillow's:
//! - rank filters (median, min, max) see the image expanded by edge replication (`ImagingExpand`);
//! - the mode filter counts only in-image pixels of its window, keeps the centre pixel unless the
//!   most frequent value occurs more than twice, and breaks ties towards the smaller value;
//! - `GaussianBlur(radius)` is three passes of an extended box blur (Gwosdek et al. 2011) per axis
//!   with replicated edges, `radius` being the Gaussian's σ;
//! - the 3×3 kernels (SMOOTH, SHARPEN, EDGE_ENHANCE) leave the one-pixel border unchanged.
//! Pillow rounds to 8 bits after each pass; these work in f32 throughout, so on 8-bit inputs they
//! agree with Pillow to the rounding of intermediate passes (tests/preprocess_fixtures.rs states the
//! tolerances) and they never lose 16-bit precision. Nothing here looks at the validity mask: the
//! caller fills masked pixels first (see `calibrate`), so a filter never reads NaN.
//!
//! Speed: the 3×3 median, min/max and the box passes are written so that the inner loops run over
//! whole rows (min/max/add over slices), which the compiler vectorises; rows are split over rayon.

use rayon::prelude::*;

/// Rows per rayon task: big enough to amortise scheduling, small enough to balance 2–16 cores.
const ROWS_PER_TASK: usize = 16;

/// Pillow `MedianFilter(size)`: the median of the `size × size` window, edges replicated.
pub fn median_filter(img: &[f32], width: usize, height: usize, size: usize) -> Vec<f32> {
    if size <= 1 {
        return img.to_vec();
    }
    if size == 3 {
        return median3(img, width, height);
    }
    rank_filter(img, width, height, size, size * size / 2)
}

/// Pillow `MinFilter(size)`: separable, since the minimum of a square is the minimum of row minima.
pub fn min_filter(img: &[f32], width: usize, height: usize, size: usize) -> Vec<f32> {
    extremum_filter(img, width, height, size, fmin)
}

/// Pillow `MaxFilter(size)`.
pub fn max_filter(img: &[f32], width: usize, height: usize, size: usize) -> Vec<f32> {
    extremum_filter(img, width, height, size, fmax)
}

/// Pillow `RankFilter(size, rank)`: the `rank`-th smallest value of the window (0-based).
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
    out.par_chunks_mut(width * ROWS_PER_TASK).enumerate().for_each(|(chunk, rows)| {
        let (mut a, mut b, mut c) = (Vec::new(), Vec::new(), Vec::new());
        let mut lo = vec![0.0f32; width + 2];
        let mut mid = vec![0.0f32; width + 2];
        let mut hi = vec![0.0f32; width + 2];
        for (dy, row) in rows.chunks_mut(width).enumerate() {
            let y = chunk * ROWS_PER_TASK + dy;
            padded_row(img, width, y.saturating_sub(1), 1, &mut a);
            padded_row(img, width, y, 1, &mut b);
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
    });
    out
}

#[inline]
fn med3(a: f32, b: f32, c: f32) -> f32 {
    fmax(fmin(a, b), fmin(fmax(a, b), c))
}

/// min/max without NaN handling (inputs are NaN-free by contract), which compile to minps/maxps.
#[inline]
fn fmin(a: f32, b: f32) -> f32 {
    if a < b {
        a
    } else {
        b
    }
}

#[inline]
fn fmax(a: f32, b: f32) -> f32 {
    if a > b {
        a
    } else {
        b
    }
}

/// Separable min/max with replicated edges: rows first into a scratch image, then columns.
fn extremum_filter<F: Fn(f32, f32) -> f32 + Sync + Copy>(
    img: &[f32],
    width: usize,
    height: usize,
    size: usize,
    op: F,
) -> Vec<f32> {
    if size <= 1 {
        return img.to_vec();
    }
    let r = size / 2;
    let mut rows = vec![0.0f32; img.len()];
    rows.par_chunks_mut(width).enumerate().for_each(|(y, row)| {
        let mut pad = Vec::with_capacity(width + 2 * r);
        padded_row(img, width, y, r, &mut pad);
        row.copy_from_slice(&pad[..width]);
        for k in 1..=2 * r {
            for (o, &p) in row.iter_mut().zip(&pad[k..k + width]) {
                *o = op(*o, p);
            }
        }
    });
    let mut out = vec![0.0f32; img.len()];
    out.par_chunks_mut(width).enumerate().for_each(|(y, row)| {
        let y0 = y.saturating_sub(r);
        row.copy_from_slice(&rows[y0 * width..(y0 + 1) * width]);
        for j in (y as isize - r as isize)..=(y + r) as isize {
            let yy = clamp(j, height);
            for (o, &p) in row.iter_mut().zip(&rows[yy * width..(yy + 1) * width]) {
                *o = op(*o, p);
            }
        }
    });
    out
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

/// Pillow `GaussianBlur(radius)`: σ = `radius`, three extended-box passes per axis.
pub fn gaussian_blur(img: &[f32], width: usize, height: usize, sigma: f64) -> Vec<f32> {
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

/// Pillow `BoxBlur` with a fractional radius: `passes` horizontal passes then `passes` vertical.
///
/// The horizontal passes run row by row with the row in L1 (direct taps over shifted slices, which
/// vectorise; Pillow's running sum is serial), the vertical ones as running sums over whole rows;
/// two buffers are reused, so no pass allocates. Measured on 512², σ = 2, 2 shared cores: 0.64 ms
/// (the former transpose-based version 1.35; OpenCV's f32 GaussianBlur 0.43, Pillow's 2.2).
pub fn box_blur(img: &[f32], width: usize, height: usize, radius: f64, passes: usize) -> Vec<f32> {
    if width == 0 || height == 0 {
        return img.to_vec();
    }
    let l = radius.floor().max(0.0) as usize;
    let frac = (radius - l as f64) as f32;
    let norm = (1.0 / (2.0 * radius + 1.0)) as f32;
    let mut a = img.to_vec();
    a.par_chunks_mut(width * ROWS_PER_TASK).for_each(|rows| {
        let mut pad = Vec::with_capacity(width + 2 * (l + 1));
        for row in rows.chunks_mut(width) {
            for _ in 0..passes {
                box_row(row, l, frac, norm, &mut pad);
            }
        }
    });
    let mut b = vec![0.0f32; img.len()];
    for _ in 0..passes {
        box_pass_vertical(&a, &mut b, width, height, radius);
        std::mem::swap(&mut a, &mut b);
    }
    a
}

/// One horizontal extended-box pass over one row in place, edges replicated (`ImagingLineBoxBlur`).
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

/// One vertical extended-box pass: weight 1 on the 2l+1 central rows, `a` on the two next ones,
/// normalised by 2r+1 (r = l + a), edges replicated, as Pillow's `ImagingLineBoxBlur`.
fn box_pass_vertical(img: &[f32], out: &mut [f32], width: usize, height: usize, radius: f64) {
    let l = radius.floor() as isize;
    let frac = (radius - l as f64) as f32;
    let norm = (1.0 / (2.0 * radius + 1.0)) as f32;
    let row = |y: isize| {
        let yy = clamp(y, height);
        &img[yy * width..(yy + 1) * width]
    };

    // Each task owns a band of output rows and keeps its own running row sum, recomputed at the
    // band's start so f32 rounding never accumulates over more than one band.
    out.par_chunks_mut(width * ROWS_PER_TASK * 4).enumerate().for_each(|(band, rows)| {
        let y0 = (band * ROWS_PER_TASK * 4) as isize;
        let mut acc = vec![0.0f32; width];
        for j in -l..=l {
            for (a, &p) in acc.iter_mut().zip(row(y0 + j)) {
                *a += p;
            }
        }
        for (dy, o) in rows.chunks_mut(width).enumerate() {
            let y = y0 + dy as isize;
            if dy > 0 {
                for ((a, &add), &sub) in acc.iter_mut().zip(row(y + l)).zip(row(y - l - 1)) {
                    *a += add - sub;
                }
            }
            for (((o, &a), &p), &q) in o.iter_mut().zip(&acc).zip(row(y - l - 1)).zip(row(y + l + 1)) {
                *o = (a + frac * (p + q)) * norm;
            }
        }
    });
}

/// Cache-blocked transpose of a `width × height` image into `height × width`.
pub fn transpose(img: &[f32], width: usize, height: usize) -> Vec<f32> {
    const B: usize = 32;
    let mut out = vec![0.0f32; img.len()];
    // Parallel over bands of output rows (= input columns).
    out.par_chunks_mut(height * B).enumerate().for_each(|(band, dst)| {
        let x0 = band * B;
        let x1 = (x0 + B).min(width);
        for yb in (0..height).step_by(B) {
            for x in x0..x1 {
                let d = &mut dst[(x - x0) * height..(x - x0 + 1) * height];
                for y in yb..(yb + B).min(height) {
                    d[y] = img[y * width + x];
                }
            }
        }
    });
    out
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

    #[test]
    fn blur_preserves_flux_and_constants() {
        let (w, h) = (40, 30);
        let flat = vec![3.25f32; w * h];
        assert!(gaussian_blur(&flat, w, h, 2.0).iter().all(|&v| (v - 3.25).abs() < 1e-5));
        let mut spike = vec![0.0f32; w * h];
        spike[15 * w + 20] = 1000.0;
        let total: f32 = gaussian_blur(&spike, w, h, 2.0).iter().sum();
        assert!((total - 1000.0).abs() < 1e-2, "flux {total}");
    }
}
