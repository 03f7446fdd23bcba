//! A detection mask's parts: the compact connected components of a binned mask above threshold
//! (streaks counted and left out), and the object as the brightest part together with every part
//! near it. One frame's detection (`crop`) and the pass's registered stack (`stack`) find their
//! object by this same rule, on bins of the same side.

use super::PreprocessConfig;

/// The detection's bin side for a `w × h` frame: about 128 bins across the shorter side, 1 to 4
/// pixels each, so that single hot pixels and noise do not form objects.
pub(super) fn detection_bin(w: usize, h: usize) -> usize {
    (w.min(h) / 128).clamp(1, 4)
}

/// The 8-connected components of `above` (a `bw × bh` grid of bins) with at least
/// `cfg.min_object_bins` bins, each with its flux in `values`; components more elongated than
/// `cfg.max_elongation` are streaks (cosmic rays, trailing stars) and only counted.
pub(super) fn compact_parts(
    above: &[bool],
    values: &[f32],
    bw: usize,
    bh: usize,
    cfg: &PreprocessConfig,
) -> (Vec<Part>, usize) {
    let mut label = vec![false; bw * bh];
    let mut parts: Vec<Part> = Vec::new();
    let mut n_streaks = 0;
    let mut stack = Vec::new();
    for start in 0..bw * bh {
        if !above[start] || label[start] {
            continue;
        }
        let mut members = Vec::new();
        label[start] = true;
        stack.push(start);
        while let Some(i) = stack.pop() {
            members.push(i);
            let (x, y) = ((i % bw) as isize, (i / bw) as isize);
            for dy in -1..=1isize {
                for dx in -1..=1isize {
                    let (nx, ny) = (x + dx, y + dy);
                    if nx < 0 || ny < 0 || nx >= bw as isize || ny >= bh as isize {
                        continue;
                    }
                    let j = ny as usize * bw + nx as usize;
                    if above[j] && !label[j] {
                        label[j] = true;
                        stack.push(j);
                    }
                }
            }
        }
        if members.len() < cfg.min_object_bins {
            continue;
        }
        if elongation(&members, bw) > cfg.max_elongation {
            n_streaks += 1;
            continue;
        }
        parts.push(Part::new(members, values, bw));
    }
    (parts, n_streaks)
}

/// One connected component of the binned detection mask.
pub(super) struct Part {
    members: Vec<usize>,
    flux: f64,
    /// Bounding box in bins, inclusive: x0, x1, y0, y1.
    bbox: [usize; 4],
}

impl Part {
    fn new(members: Vec<usize>, binned: &[f32], bw: usize) -> Part {
        let flux = members.iter().map(|&i| binned[i] as f64).sum();
        let bbox = members.iter().fold([usize::MAX, 0, usize::MAX, 0], |b, &i| {
            [b[0].min(i % bw), b[1].max(i % bw), b[2].min(i / bw), b[3].max(i / bw)]
        });
        Part { members, flux, bbox }
    }
}

/// The object as the brightest part plus every part whose bounding box comes within (Euclidean gap)
/// max(`min_gap`, `gap_fraction` × the object's extent so far) bins of the object's, repeated
/// until nothing more joins: a wing on a boom, a dim bus beside a glinting wing, an antenna. Far
/// sources (another satellite, a star trailing through the field) stay out. Returns the object's
/// bins, the number of parts and their bounding box in bins (x0, x1, y0, y1, inclusive).
pub(super) fn merge_parts(mut parts: Vec<Part>, min_gap: f64, gap_fraction: f64) -> (Vec<usize>, usize, [usize; 4]) {
    parts.sort_by(|a, b| b.flux.total_cmp(&a.flux));
    let mut rest = parts.split_off(1);
    let Some(first) = parts.pop() else { return (Vec::new(), 0, [0; 4]) };
    let mut bbox = first.bbox;
    let mut members = first.members;
    let mut n_parts = 1;
    loop {
        let extent = (bbox[1] - bbox[0] + 1).max(bbox[3] - bbox[2] + 1) as f64;
        let allowed = min_gap.max(gap_fraction * extent);
        let gap = |b: &[usize; 4]| {
            let gx = b[0].saturating_sub(bbox[1]).max(bbox[0].saturating_sub(b[1])) as f64;
            let gy = b[2].saturating_sub(bbox[3]).max(bbox[2].saturating_sub(b[3])) as f64;
            gx.hypot(gy)
        };
        let Some(k) = rest.iter().position(|p| gap(&p.bbox) <= allowed) else { break };
        let part = rest.swap_remove(k);
        bbox = [
            bbox[0].min(part.bbox[0]),
            bbox[1].max(part.bbox[1]),
            bbox[2].min(part.bbox[2]),
            bbox[3].max(part.bbox[3]),
        ];
        members.extend(part.members);
        n_parts += 1;
    }
    (members, n_parts, bbox)
}

/// √(λmax/λmin) of a component's second moments (1 for a disc, large for a streak).
fn elongation(members: &[usize], bw: usize) -> f64 {
    let n = members.len() as f64;
    let (mx, my) = members.iter().fold((0.0, 0.0), |(a, b), &i| (a + (i % bw) as f64, b + (i / bw) as f64));
    let (mx, my) = (mx / n, my / n);
    let (mut sxx, mut syy, mut sxy) = (0.0, 0.0, 0.0);
    for &i in members {
        let (dx, dy) = ((i % bw) as f64 - mx, (i / bw) as f64 - my);
        sxx += dx * dx;
        syy += dy * dy;
        sxy += dx * dy;
    }
    // Each bin is a unit square: add its own variance (1/12) so a one-bin-wide line stays finite.
    let (a, b, c) = (sxx / n + 1.0 / 12.0, syy / n + 1.0 / 12.0, sxy / n);
    let disc = ((a - b).powi(2) / 4.0 + c * c).sqrt();
    let (l1, l2) = ((a + b) / 2.0 + disc, (a + b) / 2.0 - disc);
    (l1 / l2.max(1e-9)).sqrt()
}
