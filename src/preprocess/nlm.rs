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
//! Speed: instead of OpenCV's per-pixel incremental sums this loops offset-major over bands of rows:
//! for one offset, squared differences of a band are summed down columns (running sums) and then
//! across rows (shifted slice adds), all over whole rows so the compiler vectorises them; bands run
//! in parallel with rayon. Cost is O(search² · pixels), independent of the template size up to the
//! template-wide adds. This module does not estimate noise or pick h; the chain does (see `noise`).

use rayon::prelude::*;

/// Rows per band: the band's squared-difference buffer ((rows + template) × width) stays in L2.
const BAND_ROWS: usize = 16;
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
            if w < WEIGHT_THRESHOLD || weights.len() >= MAX_LUT + 1 {
                break;
            }
            weights.push(w as f32);
        }
        WeightLut { inv_bin: (1.0 / bin) as f32, weights }
    }

    #[inline]
    fn weight(&self, ssd: f32) -> f32 {
        // Negative (rounding) or NaN SSDs cast to index 0; anything past the table weighs nothing.
        let q = (ssd * self.inv_bin) as usize;
        self.weights.get(q).copied().unwrap_or(0.0)
    }
}

/// Denoise a `width × height` image. `h <= 0` or a 1-pixel search returns the input unchanged.
pub fn nlm_denoise(img: &[f32], width: usize, height: usize, p: &NlmParams) -> Vec<f32> {
    let tr = p.template / 2;
    let sr = p.search / 2;
    if !(p.h > 0.0) || sr == 0 || width == 0 || height == 0 {
        return img.to_vec();
    }
    let t = 2 * tr + 1;
    let b = sr + tr;
    let ew = width + 2 * b;
    let eh = height + 2 * b;
    let mut ext = vec![0.0f32; ew * eh];
    for (ey, row) in ext.chunks_mut(ew).enumerate() {
        let sy = reflect101(ey as isize - b as isize, height);
        for (ex, v) in row.iter_mut().enumerate() {
            *v = img[sy * width + reflect101(ex as isize - b as isize, width)];
        }
    }
    let lut = WeightLut::new(p);
    let cols = width + 2 * tr; // columns of the squared-difference rows: x − tr .. x + tr
    let mut out = vec![0.0f32; img.len()];
    out.par_chunks_mut(width * BAND_ROWS).enumerate().for_each(|(band, out_rows)| {
        let y0 = band * BAND_ROWS;
        let n_rows = out_rows.len() / width;
        let d2_rows = n_rows + 2 * tr;
        let mut d2 = vec![0.0f32; d2_rows * cols];
        let mut colsum = vec![0.0f32; cols];
        let mut ssd = vec![0.0f32; width];
        let mut acc_w = vec![0.0f32; n_rows * width];
        let mut acc_v = vec![0.0f32; n_rows * width];
        for dy in -(sr as isize)..=sr as isize {
            for dx in -(sr as isize)..=sr as isize {
                // Squared differences for band rows y0 − tr .. y0 + n_rows + tr, in extended coords:
                // pixel (x, y) of the image is ext (x + b, y + b).
                for (r, d2_row) in d2.chunks_mut(cols).enumerate() {
                    let ey = y0 + r + b - tr;
                    let a0 = ey * ew + b - tr;
                    let s0 = ((ey as isize + dy) as usize) * ew + (b as isize - tr as isize + dx) as usize;
                    let (a, s) = (&ext[a0..a0 + cols], &ext[s0..s0 + cols]);
                    for ((d, &p), &q) in d2_row.iter_mut().zip(a).zip(s) {
                        let diff = p - q;
                        *d = diff * diff;
                    }
                }
                colsum.iter_mut().for_each(|c| *c = 0.0);
                for d2_row in d2.chunks(cols).take(t) {
                    for (c, &v) in colsum.iter_mut().zip(d2_row) {
                        *c += v;
                    }
                }
                for r in 0..n_rows {
                    if r > 0 {
                        let (add, sub) = (&d2[(r + t - 1) * cols..(r + t) * cols], &d2[(r - 1) * cols..r * cols]);
                        for ((c, &a), &s) in colsum.iter_mut().zip(add).zip(sub) {
                            *c += a - s;
                        }
                    }
                    ssd.copy_from_slice(&colsum[..width]);
                    for k in 1..t {
                        for (s, &c) in ssd.iter_mut().zip(&colsum[k..k + width]) {
                            *s += c;
                        }
                    }
                    let ey = y0 + r + b;
                    let src0 = ((ey as isize + dy) as usize) * ew + (b as isize + dx) as usize;
                    let src = &ext[src0..src0 + width];
                    let (aw, av) = (&mut acc_w[r * width..(r + 1) * width], &mut acc_v[r * width..(r + 1) * width]);
                    for x in 0..width {
                        let w = lut.weight(ssd[x]);
                        aw[x] += w;
                        av[x] += w * src[x];
                    }
                }
            }
        }
        // The zero offset always weighs 1, so every weight sum is ≥ 1.
        for ((o, &w), &v) in out_rows.iter_mut().zip(&acc_w).zip(&acc_v) {
            *o = v / w;
        }
    });
    out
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
