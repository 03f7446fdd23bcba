//! Non-local means denoising (Buades, Coll & Morel 2005) with OpenCV `fastNlMeansDenoising`'s
//! definitions, hand-written because no crate matches them.
//!
//! For each pixel p and each offset d in the `search × search` window, the patch distance is the mean
//! squared difference of the `template × template` patches around p and p + d; the weight is
//! exp(−dist / h²), cut to zero below 0.001; the output is the weighted mean of the I(p + d).
//! As in OpenCV: borders are mirrored without repeating the edge (BORDER_REFLECT_101), and the
//! distance is quantised — the patch SSD is divided by the power of two ≥ template² and looked up in
//! a weight table — so on 8-bit data these weights are OpenCV's. The quantum never exceeds OpenCV's
//! relative to h² (so small-range data is not over-quantised) and the table is capped at 4096 entries
//! (so 16-bit data with a large h stays in cache).
//!
//! Speed (OpenCV instead keeps per-pixel incremental sums): the loop is offset-major over bands of
//! rows; for one offset, squared differences of a band are summed down columns (running sums) and
//! then across rows (shifted slice adds), all over whole rows so the compiler vectorises them; the
//! weight table is evaluated in closed form (no gather); each patch pair is computed once and
//! weighs both of its pixels (half the offsets); the band loop is compiled for AVX-512F/AVX2 when
//! the CPU has them (`simd::simd_dispatch!`, portable fallback); bands run in parallel with rayon. Cost is
//! O(search² · pixels / 2), independent of the template size up to the template-wide adds. This
//! module does not estimate noise or pick h; the chain does (see `noise`).

use rayon::prelude::*;

use super::simd::simd_dispatch;

/// Rows per band of p rows: its squared differences ((rows + template) × width) and sums ((rows +
/// search / 2) × width × 2) stay in L2; measured on 512² (32: 80 ms, 64: 75, 96–128: 71 on one core).
const BAND_ROWS: usize = 64;
/// OpenCV's weight threshold: weights below it are dropped.
const WEIGHT_THRESHOLD: f64 = 0.001;
/// Largest weight table, in entries.
const MAX_LUT: usize = 4096;

/// Non-local means parameters; OpenCV's defaults are h = 3, template 7, search 21 (8-bit units).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct NlmParams {
    /// Filter strength, in data units.
    pub h: f64,
    /// Patch side (odd).
    pub template: usize,
    /// Search window side (odd).
    pub search: usize,
}

impl Default for NlmParams {
    fn default() -> Self {
        NlmParams { h: 3.0, template: 7, search: 21 }
    }
}

/// OpenCV BORDER_REFLECT_101 index: gfedcb|abcdefgh|gfedcba.
fn reflect101(i: isize, n: usize) -> usize {
    if n == 1 {
        return 0;
    }
    let period = 2 * n as isize - 2;
    let j = i.rem_euclid(period);
    (if j >= n as isize { period - j } else { j }) as usize
}

/// The weight table: entry q holds the weight of patch SSDs in [q·bin, (q+1)·bin).
struct WeightLut {
    inv_bin: f32,
    weights: Vec<f32>,
}

impl WeightLut {
    fn new(p: &NlmParams) -> Self {
        let n_t = (p.template * p.template) as f64;
        // OpenCV divides the SSD by 2^shift, the power of two ≥ template², then rescales.
        let shift_pow = (p.template * p.template).next_power_of_two() as f64;
        let h2 = p.h * p.h;
        let cutoff_dist = -WEIGHT_THRESHOLD.ln() * h2; // mean squared distance where w = threshold
        let mut bin = shift_pow * (h2 / 9.0).min(1.0);
        bin = bin.max(cutoff_dist * n_t / MAX_LUT as f64);
        let mut weights = Vec::new();
        loop {
            let dist = weights.len() as f64 * bin / n_t;
            let w = (-dist / h2).exp();
            if w < WEIGHT_THRESHOLD || weights.len() > MAX_LUT {
                break;
            }
            weights.push(w as f32);
        }
        WeightLut { inv_bin: (1.0 / bin) as f32, weights }
    }

    /// The reference lookup (the tests' brute force uses it; `weights_row` is its closed form).
    #[cfg(test)]
    fn weight(&self, ssd: f32) -> f32 {
        // Negative (rounding) or NaN SSDs cast to index 0; anything past the table weighs nothing.
        let q = (ssd * self.inv_bin) as usize;
        self.weights.get(q).copied().unwrap_or(0.0)
    }
}

/// The weight table in closed form, so the inner loop has no table gather and vectorises: entry q
/// of `WeightLut` is exp(−q·bin / (template²·h²)) = 2^(q·`log2_step`), and it exists while q <
/// `n_lut`. `weights_row` evaluates that with a Cephes exp2 polynomial (relative error < 2e-7, far
/// below the f32 rounding of the table itself).
#[derive(Clone, Copy)]
struct WeightKernel {
    inv_bin: f32,
    n_lut: f32,
    log2_step: f32,
}

impl WeightKernel {
    fn new(p: &NlmParams, lut: &WeightLut) -> Self {
        let n_t = (p.template * p.template) as f64;
        let bin = 1.0 / lut.inv_bin as f64;
        let log2_step = -bin / (n_t * p.h * p.h) / std::f64::consts::LN_2;
        WeightKernel { inv_bin: lut.inv_bin, n_lut: lut.weights.len() as f32, log2_step: log2_step as f32 }
    }
}

/// Weights of one row of patch SSDs: `WeightLut::weight`, branch-free.
#[inline(always)]
fn weights_row(ssd: &[f32], out: &mut [f32], k: WeightKernel) {
    for (o, &s) in out.iter_mut().zip(ssd) {
        // The table index; `max` also maps a NaN SSD to index 0, as the table lookup does.
        let q = (s * k.inv_bin).floor().max(0.0);
        // 2^x for x ≤ 0, x clamped so the exponent bits below never underflow (such weights are
        // cut by the `n_lut` test anyway).
        let x = (q * k.log2_step).max(-64.0);
        let xi = (x + 0.5).floor();
        let f = x - xi; // in [−0.5, 0.5)
        let poly = 1.0
            + f * (6.931_472e-1
                + f * (2.402_265e-1 + f * (5.550_332e-2 + f * (9.618_437e-3 + f * (1.339_887e-3 + f * 1.535_336e-4)))));
        // 2^xi from its exponent bits: xi + 127 sits in the low mantissa bits of xi + 127 + 2^23.
        let scale = f32::from_bits((xi + (127.0 + 8_388_608.0)).to_bits() << 23);
        *o = if q < k.n_lut { poly * scale } else { 0.0 };
    }
}

/// The mirrored image: pixel (x, y) at (x + b, y + b), `b` = search radius + template radius.
struct Extended {
    px: Vec<f32>,
    /// Row stride (width + 2b).
    stride: usize,
    b: isize,
}

impl Extended {
    fn new(img: &[f32], width: usize, height: usize, b: usize) -> Self {
        let stride = width + 2 * b;
        let mut px = vec![0.0f32; stride * (height + 2 * b)];
        for (ey, row) in px.chunks_mut(stride).enumerate() {
            let src = &img[reflect101(ey as isize - b as isize, height) * width..][..width];
            for (ex, v) in row.iter_mut().enumerate() {
                *v = src[reflect101(ex as isize - b as isize, width)];
            }
        }
        Extended { px, stride, b: b as isize }
    }

    /// `len` pixels of row `y` from column `x` on (image coordinates, inside the mirrored border).
    #[inline(always)]
    fn row(&self, x: isize, y: isize, len: usize) -> &[f32] {
        let start = ((y + self.b) as usize) * self.stride + (x + self.b) as usize;
        &self.px[start..start + len]
    }
}

/// Denoise a `width × height` image. `h <= 0` or a 1-pixel search returns the input unchanged.
///
/// Patch distances are symmetric: the distance of p to p + d is that of p + d to p − d's partner,
/// so each pair is computed once, for the half of the search window with dy > 0 (or dy = 0,
/// dx > 0), and its weight is added to both pixels. For a pixel q of the image the pair partner
/// p = q − d can lie in the mirrored border, so the "p" pixels of offset d cover the image and the
/// image shifted by −d. Work is split into bands of p rows; a band's sums reach `search / 2` rows
/// below it, and the bands' partial sums are added up at the end (in band order, deterministic).
pub fn nlm_denoise(img: &[f32], width: usize, height: usize, p: &NlmParams) -> Vec<f32> {
    let tr = p.template / 2;
    let sr = p.search / 2;
    if !(p.h > 0.0) || sr == 0 || width == 0 || height == 0 || img.len() != width * height {
        return img.to_vec();
    }
    let ext = Extended::new(img, width, height, sr + tr);
    let kernel = WeightKernel::new(p, &WeightLut::new(p));
    let geo = Geometry { width, height, tr, sr };
    let band_starts: Vec<isize> = (-(sr as isize)..height as isize).step_by(BAND_ROWS).collect();
    let partial: Vec<(isize, Vec<f32>, Vec<f32>)> = band_starts
        .par_iter()
        .map(|&y0| {
            let y1 = (y0 + BAND_ROWS as isize).min(height as isize);
            let (acc_w, acc_v) = accumulate_band(&ext, &geo, kernel, y0, y1);
            (y0, acc_w, acc_v)
        })
        .collect();
    // The zero offset weighs 1 (SSD 0), so every weight sum is ≥ 1.
    let mut sum_w = vec![1.0f32; img.len()];
    let mut sum_v = img.to_vec();
    for (y0, acc_w, acc_v) in &partial {
        for (r, (aw, av)) in acc_w.chunks(width).zip(acc_v.chunks(width)).enumerate() {
            let y = y0 + r as isize;
            if y < 0 || y >= height as isize {
                continue;
            }
            let o = y as usize * width;
            for ((sw, sv), (&a, &b)) in
                sum_w[o..o + width].iter_mut().zip(&mut sum_v[o..o + width]).zip(aw.iter().zip(av))
            {
                *sw += a;
                *sv += b;
            }
        }
    }
    sum_v.iter().zip(&sum_w).map(|(&v, &w)| v / w).collect()
}

/// Image size and radii of one denoising run.
struct Geometry {
    width: usize,
    height: usize,
    tr: usize,
    sr: usize,
}

simd_dispatch! {
    /// The weight and weighted-value sums that the p rows `y0..y1` contribute, as rows `y0..y1 +
    /// sr`; compiled for AVX-512F/AVX2 when the CPU has them (about 3× the SSE2 build with AVX2).
    fn accumulate_band(ext: &Extended, g: &Geometry, k: WeightKernel, y0: isize, y1: isize) -> (Vec<f32>, Vec<f32>) {
        accumulate_band_portable(ext, g, k, y0, y1)
    }
}

#[inline(always)]
fn accumulate_band_portable(
    ext: &Extended,
    g: &Geometry,
    k: WeightKernel,
    y0: isize,
    y1: isize,
) -> (Vec<f32>, Vec<f32>) {
    let (width, w, h) = (g.width, g.width as isize, g.height as isize);
    let (tr, sr) = (g.tr, g.sr as isize);
    let t = 2 * tr + 1;
    let n_band = (y1 - y0).max(0) as usize;
    let mut acc_w = vec![0.0f32; (n_band + g.sr) * width];
    let mut acc_v = vec![0.0f32; (n_band + g.sr) * width];
    let max_cols = width + g.sr + 2 * tr;
    let mut d2 = vec![0.0f32; (n_band + 2 * tr) * max_cols];
    let mut colsum = vec![0.0f32; max_cols];
    let mut ssd = vec![0.0f32; max_cols];
    let mut wrow = vec![0.0f32; max_cols];
    for dy in 0..=sr {
        for dx in -sr..=sr {
            if dy == 0 && dx <= 0 {
                continue;
            }
            // p columns: the image and the image shifted by −dx; p rows: this band's rows that
            // are in the image or whose partner row p + dy is.
            let xlo = (-dx).min(0);
            let xn = (w.max(w - dx) - xlo) as usize;
            let cols = xn + 2 * tr;
            let ra = y0.max(-dy);
            if ra >= y1 {
                continue;
            }
            let nr = (y1 - ra) as usize;
            // Squared differences of the rows the band's patches span.
            for (r, row) in d2.chunks_mut(cols).take(nr + 2 * tr).enumerate() {
                let py = ra - tr as isize + r as isize;
                let a = ext.row(xlo - tr as isize, py, cols);
                let s = ext.row(xlo - tr as isize + dx, py + dy, cols);
                for ((d, &p), &q) in row.iter_mut().zip(a).zip(s) {
                    let e = p - q;
                    *d = e * e;
                }
            }
            let colsum = &mut colsum[..cols];
            colsum.fill(0.0);
            for row in d2.chunks(cols).take(t) {
                for (c, &v) in colsum.iter_mut().zip(row) {
                    *c += v;
                }
            }
            for r in 0..nr {
                if r > 0 {
                    let (add, sub) = (&d2[(r + t - 1) * cols..][..cols], &d2[(r - 1) * cols..][..cols]);
                    for ((c, &a), &s) in colsum.iter_mut().zip(add).zip(sub) {
                        *c += a - s;
                    }
                }
                let ssd = &mut ssd[..xn];
                row_box(colsum, ssd, t);
                weights_row(ssd, &mut wrow[..xn], k);
                let py = ra + r as isize;
                // p in the image: weight of its partner p + d.
                if py >= 0 {
                    let o = (py - y0) as usize * width;
                    let wt = &wrow[(-xlo) as usize..][..width];
                    add_weighted(&mut acc_w[o..o + width], &mut acc_v[o..o + width], wt, ext.row(dx, py + dy, width));
                }
                // p + d in the image: weight of its partner p.
                if py + dy < h {
                    let o = (py + dy - y0) as usize * width;
                    let wt = &wrow[(-dx - xlo) as usize..][..width];
                    add_weighted(&mut acc_w[o..o + width], &mut acc_v[o..o + width], wt, ext.row(-dx, py, width));
                }
            }
        }
    }
    (acc_w, acc_v)
}

/// `out[x]` = Σ_{j < t} `c[x + j]`: one pass for the default template (7), shifted adds otherwise.
#[inline(always)]
fn row_box(c: &[f32], out: &mut [f32], t: usize) {
    let n = out.len();
    if t == 7 {
        let lanes = c.iter().zip(&c[1..]).zip(&c[2..]).zip(&c[3..]).zip(&c[4..]).zip(&c[5..]).zip(&c[6..n + 6]);
        for (o, ((((((&a, &b), &c), &d), &e), &f), &g)) in out.iter_mut().zip(lanes) {
            *o = ((a + b) + (c + d)) + ((e + f) + g);
        }
        return;
    }
    out.copy_from_slice(&c[..n]);
    for j in 1..t {
        for (o, &v) in out.iter_mut().zip(&c[j..j + n]) {
            *o += v;
        }
    }
}

#[inline(always)]
fn add_weighted(acc_w: &mut [f32], acc_v: &mut [f32], wt: &[f32], src: &[f32]) {
    for ((aw, av), (&w, &s)) in acc_w.iter_mut().zip(acc_v.iter_mut()).zip(wt.iter().zip(src)) {
        *aw += w;
        *av += w * s;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The definition, pixel by pixel, with the same quantised weights.
    fn brute_force(img: &[f32], w: usize, h: usize, p: &NlmParams) -> Vec<f32> {
        let lut = WeightLut::new(p);
        let (tr, sr) = ((p.template / 2) as isize, (p.search / 2) as isize);
        let at = |x: isize, y: isize| img[reflect101(y, h) * w + reflect101(x, w)];
        let mut out = vec![0.0; img.len()];
        for y in 0..h as isize {
            for x in 0..w as isize {
                let (mut sw, mut sv) = (0.0f64, 0.0f64);
                for dy in -sr..=sr {
                    for dx in -sr..=sr {
                        let mut ssd = 0.0f32;
                        for j in -tr..=tr {
                            for i in -tr..=tr {
                                let d = at(x + i, y + j) - at(x + dx + i, y + dy + j);
                                ssd += d * d;
                            }
                        }
                        let wt = lut.weight(ssd) as f64;
                        sw += wt;
                        sv += wt * at(x + dx, y + dy) as f64;
                    }
                }
                out[y as usize * w + x as usize] = (sv / sw) as f32;
            }
        }
        out
    }

    #[test]
    fn fast_path_equals_definition() {
        let (w, h) = (29, 23);
        let img: Vec<f32> = (0..w * h).map(|i| (((i * 7919) % 31) as f32) + (i % w) as f32).collect();
        let p = NlmParams { h: 6.0, template: 5, search: 9 };
        let fast = nlm_denoise(&img, w, h, &p);
        let slow = brute_force(&img, w, h, &p);
        for (a, b) in fast.iter().zip(&slow) {
            assert!((a - b).abs() < 1e-3, "{a} vs {b}");
        }
    }

    #[test]
    fn reflect101_matches_opencv() {
        // BORDER_REFLECT_101 on n = 4: −1 → 1, −2 → 2, 4 → 2, 5 → 1.
        assert_eq!([-2, -1, 0, 3, 4, 5].map(|i| reflect101(i, 4)), [2, 1, 0, 3, 2, 1]);
    }
}
