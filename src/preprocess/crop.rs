//! Finding the satellite in a frame, and the geometric steps built on it: crop + center + resize
//! (the paper's "control"), plain crop, center, resize — all one resampler.
//!
//! Detection: a robust sky level and σ (κσ-clipped sample), a binned copy of the frame (so single hot
//! pixels and noise do not form objects), 8-connected components above `detect_sigma`, streak-like
//! components (elongation above `max_elongation`) skipped, the component with the most flux taken;
//! then the flux-weighted centroid of its full-resolution pixels above 3σ. Coordinates are
//! continuous with pixel i spanning [i, i+1), so a pixel centre is at i + 0.5; a `CropRecord` maps
//! output to source as source = x0 + out · scale in the same convention.
//!
//! Resampling is separable and mask-aware: area averaging when shrinking, bilinear when enlarging;
//! an output pixel is the weighted mean of the valid source pixels under it and is valid when at
//! least half its weight came from valid, in-frame pixels (outside the frame counts as invalid and
//! reads as 0, the subtracted sky). This module does not decide the window for a pass; `run_pass`
//! does, from every frame's `ObjectInfo` and the footprint in the pass's registered stack
//! (`stack`), which shows parts too dim for any one frame.

use rayon::prelude::*;

use super::calibrate::clipped_stats;
use super::parts::{compact_parts, detection_bin, merge_parts};
use super::PreprocessConfig;
use crate::frame::{CropRecord, Frame};

/// Where the object is in one frame, in source pixel coordinates.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ObjectInfo {
    pub cx: f64,
    pub cy: f64,
    /// Largest side of the object's bounding box above the detection threshold, in pixels.
    pub extent: f64,
    /// Summed excess over the sky, in data units.
    pub flux: f64,
    pub n_pixels: usize,
    /// Separate components (bus, wings, antennas) taken together as the object.
    pub n_parts: usize,
    pub touches_border: bool,
    pub sky: f64,
    pub sky_sigma: f64,
}

/// Find the object. `Err(reason)` when there is none (flat frame, nothing above threshold).
pub fn detect_object(frame: &Frame, cfg: &PreprocessConfig) -> Result<ObjectInfo, String> {
    detect_silhouette(frame, cfg).map(|(o, _)| o)
}

/// `detect_object`, with the object's silhouette for registering frames against each other.
pub fn detect_silhouette(frame: &Frame, cfg: &PreprocessConfig) -> Result<(ObjectInfo, Silhouette), String> {
    detect_silhouette_above(frame, cfg, 0.0)
}

/// `detect_silhouette` with the sky noise taken as at least `sigma_floor`: a frame scored against
/// a pass is detected at the pass's threshold. A noise-free twin of a frame (a simulator's clean
/// render) would otherwise be cut at a tiny multiple of its quantisation noise, take in a faint
/// bus its noisy twin never showed, and be centred 30 px away from it.
pub fn detect_silhouette_above(
    frame: &Frame,
    cfg: &PreprocessConfig,
    sigma_floor: f64,
) -> Result<(ObjectInfo, Silhouette), String> {
    let (w, h) = (frame.width, frame.height);
    // 50 000 samples fix the sky level and σ of the detection threshold to ≈ 0.5 % of σ; the
    // κσ-clip over more (this was 200 000) took most of the detection's time.
    let stride = ((w * h) / 50_000).max(1);
    let mut sample: Vec<f32> =
        frame.pixels.iter().zip(&frame.valid).step_by(stride).filter(|(_, &v)| v).map(|(&p, _)| p).collect();
    let (sky, sigma) =
        clipped_stats(&mut sample, cfg.sigma_clip, cfg.sigma_clip_iters).ok_or("fewer than 8 valid pixels")?;
    let sigma = sigma.max(sigma_floor);
    let peak = frame
        .pixels
        .iter()
        .zip(&frame.valid)
        .filter(|(_, &v)| v)
        .map(|(&p, _)| p as f64)
        .fold(f64::NEG_INFINITY, f64::max);
    if !(peak > sky) {
        return Err(format!("no object: frame is flat at {sky:.3}"));
    }
    // A noiseless frame (σ = 0) still needs a threshold above the sky: 0.1 % of the peak excess.
    // Not more: when a wing glints 130× brighter than the bus, a 1 % floor sits above the whole
    // bus and the crop keeps the wing alone.
    let floor = 1e-3 * (peak - sky);
    let bin = detection_bin(w, h);
    let (bw, bh) = (w.div_ceil(bin), h.div_ceil(bin));
    let mut binned = vec![0.0f32; bw * bh];
    let mut counts = vec![0u16; bw * bh];
    // Chunks of `bin` columns, not a division per pixel (the same sums in the same order).
    for y in 0..h {
        let row = &frame.pixels[y * w..(y + 1) * w];
        let vrow = &frame.valid[y * w..(y + 1) * w];
        let brow = (y / bin) * bw;
        let cells = binned[brow..brow + bw].iter_mut().zip(&mut counts[brow..brow + bw]);
        for ((b, c), (px, ok)) in cells.zip(row.chunks(bin).zip(vrow.chunks(bin))) {
            for (&p, &v) in px.iter().zip(ok) {
                if v {
                    *b += p;
                    *c += 1;
                }
            }
        }
    }
    let bin_threshold = (cfg.detect_sigma * sigma / bin as f64).max(floor) as f32;
    let above: Vec<bool> = binned
        .iter_mut()
        .zip(&counts)
        .map(|(b, &c)| {
            *b = if c > 0 { *b / c as f32 - sky as f32 } else { 0.0 };
            c > 0 && *b > bin_threshold
        })
        .collect();
    // 8-connected components on the binned mask: the satellite's parts (bus, wings on thin
    // booms, antennas) are often separate components, so the object is the brightest compact one
    // together with every compact component near it (`merge_parts`).
    let (parts, n_streaks) = compact_parts(&above, &binned, bw, bh, cfg);
    if parts.is_empty() {
        return Err(format!(
            "no object above {:.1}σ (sky {sky:.2}, σ {sigma:.3}){}",
            cfg.detect_sigma,
            if n_streaks > 0 { format!("; {n_streaks} streak-like source(s) ignored") } else { String::new() }
        ));
    }
    let gap_bins = (cfg.part_gap_px / bin as f64).max(0.0);
    let (members, n_parts, _) = merge_parts(parts, gap_bins, cfg.part_gap_fraction);
    // Refine at full resolution inside the object's bins (dilated by one bin).
    let mut in_region = vec![false; bw * bh];
    for &i in &members {
        let (x, y) = ((i % bw) as isize, (i / bw) as isize);
        for dy in -1..=1isize {
            for dx in -1..=1isize {
                let (nx, ny) = (x + dx, y + dy);
                if nx >= 0 && ny >= 0 && nx < bw as isize && ny < bh as isize {
                    in_region[ny as usize * bw + nx as usize] = true;
                }
            }
        }
    }
    let pix_threshold = (3.0 * sigma).max(floor);
    let (mut sx, mut sy, mut sf, mut n) = (0.0f64, 0.0f64, 0.0f64, 0usize);
    let mut pixels = Vec::new();
    let (mut xmin, mut xmax, mut ymin, mut ymax) = (usize::MAX, 0usize, usize::MAX, 0usize);
    // Only the region's bounding box is visited (same pixels, same order as a full scan).
    let (bx0, bx1, by0, by1) = in_region
        .iter()
        .enumerate()
        .filter(|(_, &r)| r)
        .fold((usize::MAX, 0usize, usize::MAX, 0usize), |(a, b, c, d), (i, _)| {
            (a.min(i % bw), b.max(i % bw), c.min(i / bw), d.max(i / bw))
        });
    for y in (by0 * bin).min(h)..((by1 + 1) * bin).min(h) {
        for x in (bx0 * bin).min(w)..((bx1 + 1) * bin).min(w) {
            if !in_region[(y / bin) * bw + x / bin] {
                continue;
            }
            let i = y * w + x;
            let e = frame.pixels[i] as f64 - sky;
            if !frame.valid[i] || e <= pix_threshold {
                continue;
            }
            // The silhouette's centroid, every pixel of the object counted once: a flux-weighted
            // centroid follows a glinting wing (up to 19 % of the frame width on a Mitsuba pass
            // whose wing flashes 130× brighter than the bus) and the pass's frames would be
            // centred on different parts.
            sx += x as f64 + 0.5;
            sy += y as f64 + 0.5;
            sf += e;
            n += 1;
            pixels.push((x as u32, y as u32));
            (xmin, xmax, ymin, ymax) = (xmin.min(x), xmax.max(x), ymin.min(y), ymax.max(y));
        }
    }
    if n == 0 || !(sf > 0.0) {
        return Err("no object: detection did not survive full-resolution refinement".into());
    }
    let extent = ((xmax - xmin + 1).max(ymax - ymin + 1)) as f64;
    let touches_border = xmin == 0 || ymin == 0 || xmax + 1 == w || ymax + 1 == h;
    let info = ObjectInfo {
        cx: sx / n as f64,
        cy: sy / n as f64,
        extent,
        flux: sf,
        n_pixels: n,
        n_parts,
        touches_border,
        sky,
        sky_sigma: sigma,
    };
    let silhouette = Silhouette { pixels, bbox: [xmin as u32, xmax as u32, ymin as u32, ymax as u32] };
    Ok((info, silhouette))
}

/// The object's pixels in one frame (full resolution, above the refinement threshold).
#[derive(Clone, Debug, PartialEq)]
pub struct Silhouette {
    /// (x, y) of every object pixel.
    pub pixels: Vec<(u32, u32)>,
    /// Inclusive bounding box: x min, x max, y min, y max.
    pub bbox: [u32; 4],
}

impl Silhouette {
    /// The largest distance from (cx, cy) to the far side of the bounding box, along x or y.
    pub fn reach(&self, cx: f64, cy: f64) -> f64 {
        let [x0, x1, y0, y1] = self.bbox.map(|v| v as f64);
        [cx - x0, x1 + 1.0 - cx, cy - y0, y1 + 1.0 - cy].into_iter().fold(0.0, f64::max)
    }
}

/// The shift d that best lays silhouette `b` onto silhouette `a`: the point at `a_ref + x` in a's
/// frame and the point at `b_ref + x + d` in b's are the same part of the object. Found by the
/// largest overlap of the two masks, first on a coarse grid over ±`max_shift` pixels, then at full
/// resolution around the coarse peak, with a parabola through the peak and its neighbours for the
/// subpixel part. Overlap of silhouettes, not of intensities, so a part that glints in one frame
/// weighs no more than it does in the other, and a part that vanishes (a wing turned away from the
/// sun) leaves the rest to align.
/// Also returns the overlap at that shift as a fraction of the smaller silhouette (1 when one lies
/// wholly inside the other).
pub fn silhouette_shift(
    a: &Silhouette,
    a_ref: (f64, f64),
    b: &Silhouette,
    b_ref: (f64, f64),
    max_shift: f64,
) -> ((f64, f64), f64) {
    let extent = |s: &Silhouette| (s.bbox[1] - s.bbox[0] + 1).max(s.bbox[3] - s.bbox[2] + 1) as f64;
    let coarse = (extent(a).max(extent(b)) / 48.0).floor().max(1.0) as i64;
    let radius = (max_shift.max(1.0) / coarse as f64).ceil() as i64;
    // Masks relative to their reference points, on a grid of `q`-pixel cells.
    let raster = |s: &Silhouette, r: (f64, f64), q: i64, pad: i64| {
        let rel: Vec<(i64, i64)> = s
            .pixels
            .iter()
            .map(|&(x, y)| {
                (
                    ((x as f64 + 0.5 - r.0).floor() as i64).div_euclid(q),
                    ((y as f64 + 0.5 - r.1).floor() as i64).div_euclid(q),
                )
            })
            .collect();
        let (x0, x1, y0, y1) = rel.iter().fold((i64::MAX, i64::MIN, i64::MAX, i64::MIN), |(a, b, c, d), &(x, y)| {
            (a.min(x), b.max(x), c.min(y), d.max(y))
        });
        let (x0, y0) = (x0 - pad, y0 - pad);
        let (w, h) = ((x1 - x0 + 1 + pad) as usize, (y1 - y0 + 1 + pad) as usize);
        let mut grid = vec![false; w * h];
        for &(x, y) in &rel {
            grid[(y - y0) as usize * w + (x - x0) as usize] = true;
        }
        (rel, grid, x0, y0, w, h)
    };
    let overlap = |rel: &[(i64, i64)], grid: &[bool], gx0: i64, gy0: i64, gw: usize, gh: usize, dx: i64, dy: i64| {
        let mut count = 0u32;
        for &(x, y) in rel {
            let (u, v) = (x + dx - gx0, y + dy - gy0);
            if u >= 0 && v >= 0 && (u as usize) < gw && (v as usize) < gh && grid[v as usize * gw + u as usize] {
                count += 1;
            }
        }
        count
    };
    if a.pixels.is_empty() || b.pixels.is_empty() {
        return ((0.0, 0.0), 0.0);
    }
    // Coarse: a's cells shifted onto b's grid.
    let (ra, _, _, _, _, _) = raster(a, a_ref, coarse, 0);
    let (_, gb, bx0, by0, bw, bh) = raster(b, b_ref, coarse, 0);
    // Coarse cells repeat in `ra`: count each once.
    let mut ra = ra;
    ra.sort_unstable_by_key(|&(x, y)| (y, x));
    ra.dedup();
    let mut best = (0u32, 0i64, 0i64);
    for dy in -radius..=radius {
        for dx in -radius..=radius {
            let c = overlap(&ra, &gb, bx0, by0, bw, bh, dx, dy);
            // Ties go to the smaller shift.
            if c > best.0 || (c == best.0 && dx * dx + dy * dy < best.1 * best.1 + best.2 * best.2) {
                best = (c, dx, dy);
            }
        }
    }
    // Fine: full resolution within one coarse cell of the coarse peak.
    let (ra, _, _, _, _, _) = raster(a, a_ref, 1, 0);
    let (_, gb, bx0, by0, bw, bh) = raster(b, b_ref, 1, 0);
    let (cx, cy) = (best.1 * coarse, best.2 * coarse);
    let reach = coarse + 1;
    let mut scores = std::collections::HashMap::new();
    let mut fine = (0u32, cx, cy);
    for dy in cy - reach..=cy + reach {
        for dx in cx - reach..=cx + reach {
            let c = overlap(&ra, &gb, bx0, by0, bw, bh, dx, dy);
            scores.insert((dx, dy), c);
            let closer = (dx - cx).pow(2) + (dy - cy).pow(2) < (fine.1 - cx).pow(2) + (fine.2 - cy).pow(2);
            if c > fine.0 || (c == fine.0 && closer) {
                fine = (c, dx, dy);
            }
        }
    }
    let mut score = |dx: i64, dy: i64| {
        *scores.entry((dx, dy)).or_insert_with(|| overlap(&ra, &gb, bx0, by0, bw, bh, dx, dy)) as f64
    };
    let vertex = |m: f64, c: f64, p: f64| {
        let denom = m - 2.0 * c + p;
        if denom < 0.0 {
            (0.5 * (m - p) / denom).clamp(-0.5, 0.5)
        } else {
            0.0
        }
    };
    let (fx, fy) = (fine.1, fine.2);
    let c0 = score(fx, fy);
    let sub_x = vertex(score(fx - 1, fy), c0, score(fx + 1, fy));
    let sub_y = vertex(score(fx, fy - 1), c0, score(fx, fy + 1));
    let contained = c0 / a.pixels.len().min(b.pixels.len()) as f64;
    ((fx as f64 + sub_x, fy as f64 + sub_y), contained)
}

/// Below this overlap (fraction of the smaller silhouette) a registration is not trusted and the
/// frame keeps the centre of the frame before it: a wrong shift would carry into every later frame
/// of the chain.
pub const MIN_REGISTRATION_OVERLAP: f64 = 0.5;

/// Frames (indices into `objects`, in pass time order `order`) whose detection sits off the
/// pass's track: farther from the median position of up to two detected neighbours on each side
/// than half the pass's median extent (at least 8 px). Tracking drift moves the object a few pixels
/// between frames, so such a jump is a hot-pixel cluster, a streak or a reflection taken for the
/// object (70 px off on a dim pass whose bus gets 5 e⁻ per pixel). A frame with fewer than two
/// neighbours, or whose neighbours do not agree within that distance, is never judged. Each
/// outlier comes with its distance from the track.
pub fn off_track_detections(objects: &[Option<ObjectInfo>], order: &[usize]) -> Vec<(usize, f64)> {
    let median = |mut v: Vec<f64>| -> f64 {
        v.sort_by(f64::total_cmp);
        let n = v.len();
        if n % 2 == 1 {
            v[n / 2]
        } else {
            0.5 * (v[n / 2 - 1] + v[n / 2])
        }
    };
    let seen: Vec<(usize, ObjectInfo)> = order.iter().filter_map(|&i| Some((i, objects[i]?))).collect();
    if seen.len() < 3 {
        return Vec::new();
    }
    let limit = (0.5 * median(seen.iter().map(|(_, o)| o.extent).collect())).max(8.0);
    let mut out = Vec::new();
    for (p, (i, o)) in seen.iter().enumerate() {
        let near: Vec<&ObjectInfo> =
            seen[p.saturating_sub(2)..(p + 3).min(seen.len())].iter().filter(|(j, _)| j != i).map(|(_, o)| o).collect();
        if near.len() < 2 {
            continue;
        }
        let (mx, my) = (median(near.iter().map(|o| o.cx).collect()), median(near.iter().map(|o| o.cy).collect()));
        // Only a track the neighbours agree on can be left: frames scattered anyway (not one
        // drifting object) judge nothing.
        if near.iter().any(|n| (n.cx - mx).hypot(n.cy - my) > limit) {
            continue;
        }
        let d = (o.cx - mx).hypot(o.cy - my);
        if d > limit {
            out.push((*i, d));
        }
    }
    out
}

/// One centre per frame that follows the same part of the object through the pass: the first
/// frame's silhouette centroid, then each frame registered onto the one before it in `order` (by
/// `silhouette_shift`), all moved together so that their mean offset from the centroids is zero.
/// A frame's centroid alone jumps when a part appears or vanishes between frames (a wing turning
/// dark once its glint has passed moved it by 20 px on a Mitsuba pass); the registered centre does
/// not. Where two silhouettes overlap too little to register (the lit part changed wholesale), a
/// frame keeps the centre of the one before it: drift moves the object a few pixels between
/// frames, while the centroid jumps from one part to the other. `objects[i]` is `None` for
/// frames without an object, which get `None`.
pub fn registered_centres(objects: &[Option<(ObjectInfo, Silhouette)>], order: &[usize]) -> Vec<Option<(f64, f64)>> {
    let mut centres: Vec<Option<(f64, f64)>> = vec![None; objects.len()];
    let mut prev: Option<usize> = None;
    for &i in order {
        let Some((o, sil)) = &objects[i] else { continue };
        let c = (o.cx, o.cy);
        let p = match prev.and_then(|j| objects[j].as_ref().zip(centres[j])) {
            Some(((po, psil), pp)) => {
                let max_shift = 0.5 * o.extent.max(po.extent);
                let (d, overlap) = silhouette_shift(psil, (po.cx, po.cy), sil, c, max_shift);
                if overlap >= MIN_REGISTRATION_OVERLAP {
                    (c.0 + (pp.0 - po.cx) + d.0, c.1 + (pp.1 - po.cy) + d.1)
                } else {
                    pp
                }
            }
            None => c,
        };
        centres[i] = Some(p);
        prev = Some(i);
    }
    let offsets: Vec<(f64, f64)> = objects
        .iter()
        .zip(&centres)
        .filter_map(|(o, c)| Some((c.as_ref()?.0 - o.as_ref()?.0.cx, c.as_ref()?.1 - o.as_ref()?.0.cy)))
        .collect();
    if !offsets.is_empty() {
        let n = offsets.len() as f64;
        let (mx, my) = offsets.iter().fold((0.0, 0.0), |(a, b), &(x, y)| (a + x / n, b + y / n));
        for c in centres.iter_mut().flatten() {
            c.0 -= mx;
            c.1 -= my;
        }
    }
    centres
}

/// Per-axis resampling weights: for each output index, (source index, weight), weights summing to 1
/// (indices may fall outside 0..n; they then count as invalid).
fn axis_weights(origin: f64, window: f64, n_out: usize) -> Vec<Vec<(isize, f32)>> {
    let s = window / n_out as f64;
    (0..n_out)
        .map(|j| {
            if s > 1.0 {
                // Area: overlap of [a, b) with each source pixel [i, i+1).
                let (a, b) = (origin + j as f64 * s, origin + (j + 1) as f64 * s);
                let mut w = Vec::with_capacity(s.ceil() as usize + 2);
                let mut i = a.floor();
                while i < b {
                    let overlap = (b.min(i + 1.0) - a.max(i)) / s;
                    if overlap > 1e-9 {
                        w.push((i as isize, overlap as f32));
                    }
                    i += 1.0;
                }
                w
            } else {
                // Bilinear between the two source pixel centres around the output pixel centre;
                // at s = 1 with an integer origin this is an exact copy.
                let c = origin + (j as f64 + 0.5) * s - 0.5;
                let i0 = c.floor();
                let f = (c - i0) as f32;
                if f < 1e-6 {
                    vec![(i0 as isize, 1.0)]
                } else {
                    vec![(i0 as isize, 1.0 - f), (i0 as isize + 1, f)]
                }
            }
        })
        .collect()
}

/// Resample the source window [x0, x0 + win_w) × [y0, y0 + win_h) into `out_w × out_h`.
pub fn resample(
    frame: &Frame,
    x0: f64,
    y0: f64,
    win_w: f64,
    win_h: f64,
    out_w: usize,
    out_h: usize,
) -> (Vec<f32>, Vec<bool>) {
    let (w, h) = (frame.width as isize, frame.height as isize);
    let wx = axis_weights(x0, win_w, out_w);
    let wy = axis_weights(y0, win_h, out_h);
    let row_lo = wy.iter().flatten().map(|e| e.0).min().unwrap_or(0).max(0);
    let row_hi = wy.iter().flatten().map(|e| e.0).max().unwrap_or(-1).min(h - 1);
    let n_rows = (row_hi - row_lo + 1).max(0) as usize;
    // Horizontal pass on the rows the vertical weights touch: weighted values and valid weight.
    let mut hv = vec![0.0f32; n_rows * out_w];
    let mut hm = vec![0.0f32; n_rows * out_w];
    hv.par_chunks_mut(out_w.max(1)).zip(hm.par_chunks_mut(out_w.max(1))).enumerate().for_each(|(r, (vrow, mrow))| {
        let y = (row_lo + r as isize) as usize;
        let src = &frame.pixels[y * frame.width..(y + 1) * frame.width];
        let ok = &frame.valid[y * frame.width..(y + 1) * frame.width];
        for (j, weights) in wx.iter().enumerate() {
            let (mut v, mut m) = (0.0f32, 0.0f32);
            for &(i, wt) in weights {
                if i >= 0 && i < w && ok[i as usize] {
                    v += wt * src[i as usize];
                    m += wt;
                }
            }
            vrow[j] = v;
            mrow[j] = m;
        }
    });
    let mut out = vec![0.0f32; out_w * out_h];
    let mut valid = vec![false; out_w * out_h];
    out.par_chunks_mut(out_w.max(1)).zip(valid.par_chunks_mut(out_w.max(1))).enumerate().for_each(
        |(j, (orow, vrow))| {
            let mut v = vec![0.0f32; out_w];
            let mut m = vec![0.0f32; out_w];
            for &(i, wt) in &wy[j] {
                if i < row_lo || i > row_hi {
                    continue;
                }
                let r = (i - row_lo) as usize;
                for x in 0..out_w {
                    v[x] += wt * hv[r * out_w + x];
                    m[x] += wt * hm[r * out_w + x];
                }
            }
            for x in 0..out_w {
                if m[x] > 1e-6 {
                    orow[x] = v[x] / m[x];
                }
                vrow[x] = m[x] >= 0.5;
            }
        },
    );
    (out, valid)
}

/// Apply a resampling to the frame in place and compose its `CropRecord` (continuous coordinates).
pub fn apply_window(frame: &mut Frame, x0: f64, y0: f64, win_w: f64, win_h: f64, out_w: usize, out_h: usize) {
    let (pixels, valid) = resample(frame, x0, y0, win_w, win_h, out_w, out_h);
    let scale = win_w / out_w as f64;
    let record = match frame.meta.crop {
        None => CropRecord { x0, y0, window: win_w.round() as usize, scale },
        Some(prev) => CropRecord {
            x0: prev.x0 + x0 * prev.scale,
            y0: prev.y0 + y0 * prev.scale,
            window: (win_w * prev.scale).round() as usize,
            scale: prev.scale * scale,
        },
    };
    if (win_h / out_h as f64 - scale).abs() > 1e-9 * scale.max(1.0) {
        frame.meta.warnings.push(format!(
            "anisotropic resize ({:.4} × {:.4}): crop record holds the x scale only",
            scale,
            win_h / out_h as f64
        ));
    }
    frame.meta.crop = Some(record);
    frame.width = out_w;
    frame.height = out_h;
    frame.pixels = pixels;
    frame.valid = valid;
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::frame::FrameMeta;

    fn at(cx: f64, cy: f64, extent: f64) -> Option<ObjectInfo> {
        Some(ObjectInfo {
            cx,
            cy,
            extent,
            flux: 1.0,
            n_pixels: 1,
            n_parts: 1,
            touches_border: false,
            sky: 0.0,
            sky_sigma: 1.0,
        })
    }

    /// The dim pass's failure: a hot-pixel cluster 70 px from a drifting object is off the track
    /// (so is a lone jump mid-pass), a steady drift of 3 px a frame is not, nor is a centroid that
    /// jumps 22 px when a wing lights up and the extent grows from 37 to 100 px. Missing frames are skipped;
    /// the order is the pass's time order, not the index order.
    #[test]
    fn detections_off_the_drift_track_are_named() {
        let mut objects: Vec<Option<ObjectInfo>> = (0..12).map(|k| at(180.0 - 3.0 * k as f64, 140.0, 38.0)).collect();
        objects[0] = at(111.0, 143.0, 10.0);
        objects[6] = at(104.0, 135.0, 36.0);
        objects[9] = None;
        let order: Vec<usize> = (0..12).rev().collect();
        let mut off = off_track_detections(&objects, &order);
        off.sort_by_key(|(i, _)| *i);
        let ids: Vec<usize> = off.iter().map(|(i, _)| *i).collect();
        assert_eq!(ids, [0, 6], "{off:?}");
        assert!((off[0].1 - 64.57).abs() < 0.01, "distance from the neighbours' median: {off:?}");

        let wing: Vec<Option<ObjectInfo>> = (0..12)
            .map(|k| if k < 6 { at(137.0 + k as f64, 114.0, 37.0) } else { at(108.0 + 2.0 * k as f64, 118.0, 100.0) })
            .collect();
        assert!(off_track_detections(&wing, &(0..12).collect::<Vec<_>>()).is_empty());
        assert!(off_track_detections(&objects[..2], &[0, 1]).is_empty(), "two frames are never judged");
        let scattered = [at(10.0, 10.0, 20.0), at(90.0, 15.0, 20.0), at(40.0, 80.0, 20.0), at(70.0, 60.0, 20.0)];
        assert!(off_track_detections(&scattered, &[0, 1, 2, 3]).is_empty(), "no track, no judgement");
    }

    fn blob(w: usize, h: usize, cx: f64, cy: f64, sigma: f64) -> Frame {
        let px = (0..w * h)
            .map(|i| {
                let (x, y) = ((i % w) as f64 + 0.5, (i / w) as f64 + 0.5);
                (1000.0 * (-((x - cx).powi(2) + (y - cy).powi(2)) / (2.0 * sigma * sigma)).exp()) as f32
                    + ((i * 7919 % 13) as f32 - 6.0) // deterministic ±6 "noise"
            })
            .collect();
        Frame::new(w, h, px, FrameMeta::default())
    }

    /// A faint part 40 levels above the sky is found at the frame's own noise (±6), and with it
    /// the object's extent and centroid; at the noise of a pass with σ = 20 (threshold 100) only
    /// the bright part is.
    #[test]
    fn a_pass_noise_floor_keeps_what_the_pass_could_see() {
        let f = rects(96, 64, &[(20, 36, 24, 40, 1000.0), (40, 56, 24, 40, 40.0)]);
        let cfg = PreprocessConfig::default();
        let (own, _) = detect_silhouette(&f, &cfg).unwrap();
        let (pass, _) = detect_silhouette_above(&f, &cfg, 20.0).unwrap();
        assert!(own.extent >= 35.0 && own.n_parts == 2, "{own:?}");
        assert!(pass.extent <= 17.0 && pass.n_parts == 1 && (pass.cx - 28.0).abs() < 0.5, "{pass:?}");
        assert_eq!(detect_silhouette_above(&f, &cfg, 0.0).unwrap().0, own);
    }

    /// A frame with deterministic ±6 "noise" and, for each (x0, x1, y0, y1, level), a rectangle
    /// of pixel columns x0..x1 and rows y0..y1 at that level above the sky.
    fn rects(w: usize, h: usize, parts: &[(usize, usize, usize, usize, f32)]) -> Frame {
        let px = (0..w * h)
            .map(|i| {
                let (x, y) = (i % w, i / w);
                let lit: f32 =
                    parts.iter().filter(|p| (p.0..p.1).contains(&x) && (p.2..p.3).contains(&y)).map(|p| p.4).sum();
                lit + ((i * 7919 % 13) as f32 - 6.0)
            })
            .collect();
        Frame::new(w, h, px, FrameMeta::default())
    }

    #[test]
    fn detects_a_blob_centroid() {
        let f = blob(300, 200, 123.3, 77.8, 4.0);
        let o = detect_object(&f, &PreprocessConfig::default()).unwrap();
        assert!((o.cx - 123.3).abs() < 0.15 && (o.cy - 77.8).abs() < 0.15, "{o:?}");
        assert!(!o.touches_border);
        // A hard-edged rectangle: its silhouette centroid is its centre.
        let f = rects(200, 160, &[(60, 91, 40, 61, 500.0)]);
        let o = detect_object(&f, &PreprocessConfig::default()).unwrap();
        assert!((o.cx - 75.5).abs() < 1e-9 && (o.cy - 50.5).abs() < 1e-9, "{o:?}");
        assert_eq!((o.extent, o.n_parts), (31.0, 1));
    }

    /// A dim bus beside a wing 5 px away: both are the object, and however bright the wing glints
    /// (here 1× and 100× the bus), the centre stays the silhouette's, where a flux-weighted
    /// centroid would move 24 px toward the wing. A faint source far off stays out.
    #[test]
    fn the_object_is_every_nearby_part_and_its_centre_ignores_a_glint() {
        let cfg = PreprocessConfig::default();
        let centre = |wing: f32| {
            let f = rects(256, 200, &[(100, 130, 80, 120, 300.0), (135, 185, 90, 110, wing), (20, 26, 20, 26, 300.0)]);
            detect_object(&f, &cfg).unwrap()
        };
        let (even, glint) = (centre(300.0), centre(30_000.0));
        assert_eq!((even.n_parts, glint.n_parts), (2, 2));
        assert_eq!((even.extent, glint.extent), (85.0, 85.0));
        // Silhouette: 1200 px of bus centred at (115, 100), 1000 px of wing at (160, 100).
        let want = (1200.0 * 115.0 + 1000.0 * 160.0) / 2200.0;
        for o in [even, glint] {
            assert!((o.cx - want).abs() < 1e-9 && (o.cy - 100.0).abs() < 1e-9, "{o:?}");
        }
    }

    /// Two frames of one object, drifted by (7, −3) px; in the second the wing has turned dark.
    /// Each frame's own centroid jumps 20 px, the registered centres move with the drift.
    #[test]
    fn registration_follows_the_object_when_a_part_vanishes() {
        let cfg = PreprocessConfig::default();
        let a = rects(256, 200, &[(100, 130, 80, 120, 300.0), (135, 185, 90, 110, 900.0)]);
        let b = rects(256, 200, &[(107, 137, 77, 117, 300.0)]);
        let found = vec![detect_silhouette(&a, &cfg).ok(), detect_silhouette(&b, &cfg).ok()];
        let (ca, cb) = (found[0].as_ref().unwrap().0, found[1].as_ref().unwrap().0);
        assert!(((cb.cx - ca.cx) - 7.0).abs() > 10.0, "the centroids should jump: {ca:?} {cb:?}");
        let centres = registered_centres(&found, &[0, 1]);
        let (pa, pb) = (centres[0].unwrap(), centres[1].unwrap());
        assert!(((pb.0 - pa.0) - 7.0).abs() < 0.5 && ((pb.1 - pa.1) + 3.0).abs() < 0.5, "{pa:?} {pb:?}");
    }

    /// When the lit part changes wholesale between frames (one wing dark, the other glinting), the
    /// silhouettes share nothing to register on: the crop stays where the chain had it, since
    /// tracking drift moves it a few pixels at most, instead of following a centroid that jumped
    /// from one part to the other (41 px on a Mitsuba pass, 17.6 % of its window).
    #[test]
    fn registration_keeps_its_centre_when_the_visible_part_switches() {
        let cfg = PreprocessConfig::default();
        // A horizontal wing on the left, then a vertical one on the right: no shift lays one on the other.
        let left = rects(256, 200, &[(40, 100, 95, 105, 900.0)]);
        let right = rects(256, 200, &[(170, 180, 70, 130, 900.0)]);
        let found = vec![detect_silhouette(&left, &cfg).ok(), detect_silhouette(&right, &cfg).ok()];
        let (ca, cb) = (found[0].as_ref().unwrap().0, found[1].as_ref().unwrap().0);
        assert!(cb.cx - ca.cx > 80.0, "the centroids jump from part to part: {ca:?} {cb:?}");
        let centres = registered_centres(&found, &[0, 1]);
        let (pa, pb) = (centres[0].unwrap(), centres[1].unwrap());
        assert!((pb.0 - pa.0).abs() < 1e-9 && (pb.1 - pa.1).abs() < 1e-9, "{pa:?} {pb:?}");
    }

    #[test]
    fn flat_frame_has_no_object() {
        let f = Frame::new(64, 64, vec![0.0; 64 * 64], FrameMeta::default());
        assert!(detect_object(&f, &PreprocessConfig::default()).is_err());
    }

    #[test]
    fn area_resample_preserves_mean_and_maps_coordinates() {
        let f = blob(200, 200, 100.0, 100.0, 10.0);
        let mut g = f.clone();
        // A 128-px window centred on (100, 100), shrunk to 64: the blob lands at the centre.
        apply_window(&mut g, 36.0, 36.0, 128.0, 128.0, 64, 64);
        let o = detect_object(&g, &PreprocessConfig::default()).unwrap();
        assert!((o.cx - 32.0).abs() < 0.05 && (o.cy - 32.0).abs() < 0.05, "{o:?}");
        let rec = g.meta.crop.unwrap();
        assert_eq!((rec.x0, rec.scale, rec.window), (36.0, 2.0, 128));
        // source = x0 + out·scale
        assert!((rec.x0 + o.cx * rec.scale - 100.0).abs() < 0.1);
        // Outside the frame: invalid.
        let mut e = f.clone();
        apply_window(&mut e, -50.0, 0.0, 100.0, 100.0, 100, 100);
        assert!(!e.valid[0] && e.valid[60]);
    }
}
