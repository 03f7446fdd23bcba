//! Cosmic-ray and hot-pixel repair within one frame: candidates sharper than the PSF allows are
//! confirmed against a Poisson + read noise model, repaired from their neighbours, searched again
//! near the repairs, and line-like groups completed along their track. Apart from calibration's
//! background and hot-pixel steps because it is a search of its own, with its own noise model.

use super::*;

/// Detect and repair cosmic-ray hits and hot pixels; returns the number of pixels repaired.
///
/// Candidates stand `cosmic_sigma` local σ above their 3×3 median (a cheap, vectorised full-frame
/// pass). A candidate is confirmed when it is sharper than the PSF allows (`PsfBound`, PSF of
/// `cosmic_psf_fwhm`) by `cosmic_sigma` σ; the 8 neighbours of a hit are tested at half that
/// (L.A.Cosmic's sigfrac). Hits are repaired and the search repeated `cosmic_iters` times, since a
/// repaired core uncovers its wings; finally line-like groups of hits are completed along their
/// track (`complete_tracks`).
///
/// Measured on the simulator's reference pass (32 frames, 779 hot/cosmic pixels inside the crops,
/// tests/preprocess_fixtures.rs): 0 left, 0.12 % of the satellite's pixels masked without an
/// artefact under them. The median-based L.A.Cosmic variant this replaced (excess over the 5×5
/// median against objlim × fine structure) left 5 and masked 1.25 %: on the satellite's texture
/// the fine structure is large, so faint hits there passed, and sharp texture was taken.
pub fn remove_cosmics(frame: &mut Frame, sky: &[f32], sky_sigma: f64, gain: f64, cfg: &PreprocessConfig) -> usize {
    search_cosmics(frame, sky, sky_sigma, gain, cfg, true)
}

/// `remove_cosmics`, with the rounds after the first searching only near the last repairs
/// (`local`) or, for the test that shows the two agree, the whole frame again.
pub(super) fn search_cosmics(
    frame: &mut Frame,
    sky: &[f32],
    sky_sigma: f64,
    gain: f64,
    cfg: &PreprocessConfig,
    local: bool,
) -> usize {
    let (w, h) = (frame.width, frame.height);
    let noise = NoiseModel::new(sky_sigma, gain);
    let psf = PsfBound::new(cfg.cosmic_psf_fwhm, noise);
    let k = cfg.cosmic_sigma as f32;
    let mut all_hits = Vec::new();
    let mut is_hit = vec![false; w * h];
    // Pixels whose test can have changed since the last round (None: the whole frame). A pixel's
    // test reads its 3×3 median and `sharper`'s pixels, all within 2 px, so a pixel farther than
    // 2 px from every repaired one gets the same answer as in the round before: the search after
    // the first round looks only near the last repairs, with exactly the full search's result.
    let mut region: Option<Vec<usize>> = None;
    for _ in 0..cfg.cosmic_iters.max(1) {
        let px = &frame.pixels;
        let confirm = |i: usize, k: f32| psf.sharper(px, w, h, i, sky[i], k);
        let candidates = match &region {
            None => above_median(px, &frame.valid, &median_filter(px, w, h, 3), sky, noise, k, w),
            Some(near) => near
                .iter()
                .copied()
                .filter(|&i| frame.valid[i] && stands_out(px[i], median3_at(px, w, h, i), sky[i], noise, k * k))
                .collect(),
        };
        let mut hits: Vec<usize> = candidates.into_par_iter().filter(|&i| !is_hit[i] && confirm(i, k)).collect();
        for &i in &hits {
            is_hit[i] = true;
        }
        let mut grown = Vec::new();
        for &i in &hits {
            for j in neighbours_8(i, w, h) {
                if !is_hit[j] && frame.valid[j] && confirm(j, k / 2.0) {
                    is_hit[j] = true;
                    grown.push(j);
                }
            }
        }
        hits.extend(grown);
        if hits.is_empty() {
            break;
        }
        repair(frame, &hits, &is_hit, sky);
        if local {
            region = Some(within_2px(&hits, w, h));
        }
        all_hits.extend(hits);
    }
    all_hits.len() + complete_tracks(frame, &all_hits, &mut is_hit, sky, noise, k)
}

/// The sharpness a real image can have. The image is a non-negative scene convolved with the PSF
/// (Gaussian of σ = FWHM / 2.355; pixel integration only blurs further), so along any direction
/// the second difference D₁ = I − (I₋₁ + I₊₁) / 2 is bounded by what a point source centred on the
/// pixel gives, whatever the rest of the scene is:
/// - D₁ ≤ c · (I − sky), with c = 1 − r₁ and r_d = e^(−d²/2σ²) the PSF at the neighbour distance;
/// - D₁ ≤ κ · D₂, with D₂ = I − (I₋₂ + I₊₂) / 2 (the pixels two steps out) and κ = c / (1 − r₂):
///   on a bright plateau this is the tight one (D₂ measures how much of I is a peak at all).
///
/// Distances are 1 and 2 on the axes, √2 and 2√2 on the diagonals. A cosmic ray or hot pixel is
/// not convolved with the PSF and breaks the bounds: a single pixel has D₁ ≈ D₂ ≈ its deposit, a
/// track has D₁ ≈ its deposit across the track. A pixel is taken when its largest excess over the
/// tighter bound exceeds k times that excess's own noise; a real feature exceeds it only by noise.
#[derive(Clone, Copy)]
pub(super) struct PsfBound {
    /// (c, κ) on the axes and on the diagonals.
    axis: (f32, f32),
    diag: (f32, f32),
    /// The frame's noise, which an excess over the bound is measured against.
    noise: NoiseModel,
}

impl PsfBound {
    pub(super) fn new(fwhm: f64, noise: NoiseModel) -> Self {
        let sigma = (fwhm / (8.0 * std::f64::consts::LN_2).sqrt()).max(1e-3);
        let r = |d2: f64| (-d2 / (2.0 * sigma * sigma)).exp();
        let pair = |d2: f64| ((1.0 - r(d2)) as f32, ((1.0 - r(d2)) / (1.0 - r(4.0 * d2))) as f32);
        PsfBound { axis: pair(1.0), diag: pair(2.0), noise }
    }

    /// Whether pixel `i` is sharper than the PSF allows by more than `k` σ in some direction.
    pub(super) fn sharper(self, px: &[f32], w: usize, h: usize, i: usize, sky: f32, k: f32) -> bool {
        let noise = self.noise;
        let (x, y) = ((i % w) as isize, (i / w) as isize);
        let v = px[i];
        let var_v = noise.variance(v, sky);
        let at = |x: isize, y: isize| {
            (x >= 0 && y >= 0 && x < w as isize && y < h as isize).then(|| px[y as usize * w + x as usize])
        };
        let directions =
            [((1isize, 0isize), self.axis), ((0, 1), self.axis), ((1, 1), self.diag), ((1, -1), self.diag)];
        for ((dx, dy), (c, kappa)) in directions {
            let (Some(a), Some(b)) = (at(x - dx, y - dy), at(x + dx, y + dy)) else { continue };
            let d1 = v - 0.5 * (a + b);
            let mut bound = c * (v - sky).max(0.0);
            let mut far_var = 0.0;
            if let (Some(a2), Some(b2)) = (at(x - 2 * dx, y - 2 * dy), at(x + 2 * dx, y + 2 * dy)) {
                let by_d2 = kappa * (v - 0.5 * (a2 + b2)).max(0.0);
                if by_d2 < bound {
                    bound = by_d2;
                    far_var = 0.25 * kappa * kappa * (noise.variance(a2, sky) + noise.variance(b2, sky));
                }
            }
            let excess = d1 - bound;
            if excess <= 0.0 {
                continue;
            }
            // Noise of the excess, to first order (the bound's own share of I is folded in).
            let var =
                (1.0 - c) * (1.0 - c) * var_v + 0.25 * (noise.variance(a, sky) + noise.variance(b, sky)) + far_var;
            if excess * excess > k * k * var {
                return true;
            }
        }
        false
    }
}

/// Read + Poisson noise in ADU at a level above the sky.
#[derive(Clone, Copy)]
pub(super) struct NoiseModel {
    read_var: f32,
    inv_gain: f32,
}

impl NoiseModel {
    pub(super) fn new(sky_sigma: f64, gain: f64) -> Self {
        NoiseModel { read_var: (sky_sigma * sky_sigma) as f32, inv_gain: (1.0 / gain) as f32 }
    }

    #[inline]
    pub(super) fn variance(self, level: f32, sky: f32) -> f32 {
        self.read_var + (level - sky).max(0.0) * self.inv_gain
    }
}

/// The pixels within 2 px (Chebyshev) of any of `hits`, in index order.
pub(super) fn within_2px(hits: &[usize], w: usize, h: usize) -> Vec<usize> {
    let mut near = Vec::with_capacity(hits.len() * 25);
    for &i in hits {
        let (x, y) = (i % w, i / w);
        for yy in y.saturating_sub(2)..(y + 3).min(h) {
            near.extend(yy * w + x.saturating_sub(2)..yy * w + (x + 3).min(w));
        }
    }
    near.sort_unstable();
    near.dedup();
    near
}

/// The 3×3 median at pixel `i`, edges replicated: `median_filter(.., 3)`'s value there.
pub(super) fn median3_at(px: &[f32], w: usize, h: usize, i: usize) -> f32 {
    let (x, y) = ((i % w) as isize, (i / w) as isize);
    let mut window = [0.0f32; 9];
    for (k, v) in window.iter_mut().enumerate() {
        let (dx, dy) = ((k % 3) as isize - 1, (k / 3) as isize - 1);
        let (xx, yy) = ((x + dx).clamp(0, w as isize - 1), (y + dy).clamp(0, h as isize - 1));
        *v = px[yy as usize * w + xx as usize];
    }
    *window.select_nth_unstable_by(4, f32::total_cmp).1
}

/// Whether a pixel of value `p` stands out from its 3×3 median `m` by more than √`k2` σ.
#[inline(always)]
pub(super) fn stands_out(p: f32, m: f32, sky: f32, noise: NoiseModel, k2: f32) -> bool {
    let e = p - m;
    (e > 0.0) & (e * e > k2 * noise.variance(m, sky).max(1e-12))
}

/// Valid pixels more than `k` σ above their 3×3 median `m3`, in index order. The test is squared
/// (e > 0 and e² > k²σ²) so the row loop has no square root and vectorises.
pub(super) fn above_median(
    px: &[f32],
    valid: &[bool],
    m3: &[f32],
    sky: &[f32],
    noise: NoiseModel,
    k: f32,
    w: usize,
) -> Vec<usize> {
    let k2 = k * k;
    px.par_chunks(w.max(1))
        .enumerate()
        .flat_map_iter(|(y, row)| {
            let o = y * w;
            let (m, s, v) = (&m3[o..o + row.len()], &sky[o..o + row.len()], &valid[o..o + row.len()]);
            let mut flag = vec![false; row.len()];
            for ((((f, &p), &m), &s), &v) in flag.iter_mut().zip(row).zip(m).zip(s).zip(v) {
                *f = v & stands_out(p, m, s, noise, k2);
            }
            flag.into_iter().enumerate().filter(|&(_, f)| f).map(move |(x, _)| o + x)
        })
        .collect()
}

/// The in-frame 8-neighbours of pixel `i`.
pub(super) fn neighbours_8(i: usize, w: usize, h: usize) -> impl Iterator<Item = usize> {
    let (x, y) = ((i % w) as isize, (i / w) as isize);
    NEIGHBOURS_8.iter().filter_map(move |&(dx, dy)| {
        let (nx, ny) = (x + dx, y + dy);
        (nx >= 0 && ny >= 0 && nx < w as isize && ny < h as isize).then(|| ny as usize * w + nx as usize)
    })
}

/// Completion of tracks: a cosmic ray that crosses the detector at a slant deposits charge in
/// every pixel its straight path crosses, and where the path runs over the satellite's texture the
/// faint pixels between the detected ones pass every local test. A group of ≥ 3 connected hits
/// that is line-like (√ of the moment eigenvalue ratio ≥ 2) is taken as a track: its principal
/// axis is fitted, and every pixel whose centre lies within 0.65 px of that axis (a diagonal
/// track's side neighbours are at 0.71), from one pixel before the first hit to one after the
/// last, is masked and repaired. Returns the pixels added.
pub(super) fn complete_tracks(
    frame: &mut Frame,
    hits: &[usize],
    is_hit: &mut [bool],
    sky: &[f32],
    noise: NoiseModel,
    k_sigma: f32,
) -> usize {
    let (w, h) = (frame.width, frame.height);
    let mut seen: std::collections::HashSet<usize> = std::collections::HashSet::new();
    let mut added = Vec::new();
    let mut retouch = Vec::new();
    for &start in hits {
        if !seen.insert(start) {
            continue;
        }
        let first_added = added.len();
        let mut group = vec![start];
        let mut k = 0;
        while k < group.len() {
            for j in neighbours_8(group[k], w, h) {
                if is_hit[j] && seen.insert(j) {
                    group.push(j);
                }
            }
            k += 1;
        }
        if group.len() < 3 {
            continue;
        }
        let n = group.len() as f64;
        let centre = |i: usize| ((i % w) as f64 + 0.5, (i / w) as f64 + 0.5);
        let (mx, my) = group.iter().fold((0.0, 0.0), |(a, b), &i| (a + centre(i).0 / n, b + centre(i).1 / n));
        let (mut sxx, mut syy, mut sxy) = (0.0, 0.0, 0.0);
        for &i in &group {
            let (dx, dy) = (centre(i).0 - mx, centre(i).1 - my);
            (sxx, syy, sxy) = (sxx + dx * dx / n, syy + dy * dy / n, sxy + dx * dy / n);
        }
        let disc = ((sxx - syy).powi(2) / 4.0 + sxy * sxy).sqrt();
        let (l1, l2) = ((sxx + syy) / 2.0 + disc, (sxx + syy) / 2.0 - disc);
        if l1 < 4.0 * l2.max(1.0 / 12.0) {
            continue; // a blob, not a line
        }
        let angle = 0.5 * (2.0 * sxy).atan2(sxx - syy);
        let (ux, uy) = (angle.cos(), angle.sin());
        let along = |x: f64, y: f64| (x - mx) * ux + (y - my) * uy;
        let (t0, t1) = group.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &i| {
            let t = along(centre(i).0, centre(i).1);
            (a.min(t), b.max(t))
        });
        let (t0, t1) = (t0 - 1.0, t1 + 1.0);
        let ends = [(mx + t0 * ux, my + t0 * uy), (mx + t1 * ux, my + t1 * uy)];
        let (xa, xb) = (ends[0].0.min(ends[1].0).floor() as isize - 1, ends[0].0.max(ends[1].0).ceil() as isize + 1);
        let (ya, yb) = (ends[0].1.min(ends[1].1).floor() as isize - 1, ends[0].1.max(ends[1].1).ceil() as isize + 1);
        for y in ya.max(0)..=yb.min(h as isize - 1) {
            for x in xa.max(0)..=xb.min(w as isize - 1) {
                let (cx, cy) = (x as f64 + 0.5, y as f64 + 0.5);
                let t = along(cx, cy);
                let across = ((cx - mx) * -uy + (cy - my) * ux).abs();
                let j = y as usize * w + x as usize;
                if !(t >= t0 && t <= t1) || is_hit[j] || !frame.valid[j] {
                    continue;
                }
                // On the line: always part of the track. Up to 1.6 px off it: the other half of a
                // track that deposits on two pixel columns (an oblique hit shares its charge
                // between neighbours), taken when it stands `k_sigma` σ above the sky. Both halves are
                // sharp together but neither alone breaks the PSF bound by much, and leaving the
                // second column repaired the first from it: ~1000 ADU ridges stayed behind on a
                // Mitsuba pass's 2-px-wide tracks.
                let excess = frame.pixels[j] - sky[j];
                let stands_above =
                    excess > 0.0 && excess * excess > k_sigma * k_sigma * noise.variance(frame.pixels[j], sky[j]);
                if across <= 0.65 || (across <= 1.6 && stands_above) {
                    is_hit[j] = true;
                    added.push(j);
                }
            }
        }
        if added.len() > first_added {
            // The group's pixels were repaired from neighbours that are only now known to be
            // track: repair them again from what is left.
            retouch.extend(group.iter().copied());
        }
    }
    retouch.extend(added.iter().copied());
    repair(frame, &retouch, is_hit, sky);
    added.len()
}

pub(super) const NEIGHBOURS_8: [(isize, isize); 8] =
    [(-1, -1), (0, -1), (1, -1), (-1, 0), (1, 0), (-1, 1), (0, 1), (1, 1)];

/// Replace `hits` and mask them: the mean of the valid non-hit 8 neighbours (exact on a linear
/// gradient, which matters inside the object), else the median of the valid non-hit 5×5
/// neighbourhood, else the sky.
pub(super) fn repair(frame: &mut Frame, hits: &[usize], is_hit: &[bool], sky: &[f32]) {
    let (w, h) = (frame.width, frame.height);
    let repaired: Vec<(usize, f32)> = hits
        .iter()
        .map(|&i| {
            let (x, y) = ((i % w) as isize, (i / w) as isize);
            let usable = |xx: isize, yy: isize| {
                (xx >= 0 && yy >= 0 && xx < w as isize && yy < h as isize)
                    .then(|| yy as usize * w + xx as usize)
                    .filter(|&q| frame.valid[q] && !is_hit[q])
            };
            let (mut sum, mut n) = (0.0f32, 0);
            for (dx, dy) in NEIGHBOURS_8 {
                if let Some(q) = usable(x + dx, y + dy) {
                    sum += frame.pixels[q];
                    n += 1;
                }
            }
            if n >= 3 {
                return (i, sum / n as f32);
            }
            let mut around = Vec::with_capacity(25);
            for j in -2..=2isize {
                for k in -2..=2isize {
                    if let Some(q) = usable(x + k, y + j) {
                        around.push(frame.pixels[q]);
                    }
                }
            }
            let v = if around.is_empty() {
                sky[i]
            } else {
                let mid = around.len() / 2;
                *around.select_nth_unstable_by(mid, f32::total_cmp).1
            };
            (i, v)
        })
        .collect();
    for (i, v) in repaired {
        frame.pixels[i] = v;
        frame.valid[i] = false;
    }
}
