//! The pass's registered stack: what the frames show together that no single frame shows.
//!
//! A part of the satellite too dim to clear the detection threshold in any one frame (a bus at a
//! few e⁻ per pixel between two bright wings) is still there in every frame. Laid on top of each
//! other at their registered centres, the frames' sky noise averages down by √N while the part
//! does not, so the stack shows the object's whole footprint where each frame showed one wing.
//! The stack is the per-cell median of the frames in units of their own sky σ: a median, not a
//! mean, so a glint or a cosmic-ray residue in a few frames does not join the footprint, and σ
//! units, so a frame 100× brighter at its glint counts no more than a dim one. Cells are the
//! detection's bins, and the footprint is found by the same rule as one frame's object (compact
//! components, the brightest and every part near it).
//!
//! Pure: frames in, a footprint out. `crop_center_resize` decides whether to use it.

use rayon::prelude::*;

use super::parts::{compact_parts, detection_bin, merge_parts};
use super::PreprocessConfig;
use crate::frame::Frame;

/// Fewest frames whose stack is worth reading: with fewer, the median is barely quieter than one
/// frame and says nothing the frames did not.
pub const MIN_STACKED_FRAMES: usize = 4;

/// One frame's part in the stack: its pixels, the registered centre the stack is laid about, and
/// its sky level and σ (from the frame's own detection).
pub struct StackInput<'a> {
    pub frame: &'a Frame,
    pub centre: (f64, f64),
    pub sky: f64,
    pub sigma: f64,
}

/// The object's footprint in the stack, relative to the registered centres (source pixels).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Footprint {
    /// Centre of the footprint's bounding box minus the registered centre.
    pub offset: (f64, f64),
    /// Bounding-box width and height.
    pub size: (f64, f64),
    /// Frames in the stack.
    pub n_frames: usize,
    /// Separate components taken together as the footprint.
    pub n_parts: usize,
}

impl Footprint {
    /// The larger side of the bounding box.
    pub fn extent(&self) -> f64 {
        self.size.0.max(self.size.1)
    }

    /// Largest distance from the footprint's centre to its bounding box, along x or y.
    pub fn reach(&self) -> f64 {
        0.5 * self.extent()
    }
}

/// The footprint of the object in the median stack of `frames` over a square of side `2 · half`
/// source pixels about each frame's centre. `None` when there are fewer than
/// `MIN_STACKED_FRAMES` frames, nothing in the stack clears `cfg.detect_sigma` of the stack's own
/// noise, or the footprint found does not cover the registered centre (it is then not the object
/// the frames were registered on).
pub fn stacked_footprint(frames: &[StackInput], half: f64, cfg: &PreprocessConfig) -> Option<Footprint> {
    if frames.len() < MIN_STACKED_FRAMES || !(half >= 1.0) {
        return None;
    }
    // The detection's binning, so a stack cell is a detection bin and `min_object_bins` and the
    // part gap mean the same here.
    let bin = detection_bin(frames[0].frame.width, frames[0].frame.height);
    let nb = ((2.0 * half) / bin as f64).ceil() as usize;
    // Each frame's bins in σ units, NaN where fewer than half of a bin's pixels are valid, in frame.
    let layers: Vec<Vec<f32>> = frames.par_iter().map(|f| binned_sigma_units(f, half, bin, nb)).collect();
    let n = frames.len();
    let mut column = Vec::with_capacity(n);
    let mut median = vec![0.0f32; nb * nb];
    let mut counted = vec![0usize; nb * nb];
    for (cell, (m, c)) in median.iter_mut().zip(&mut counted).enumerate() {
        column.clear();
        column.extend(layers.iter().map(|l| l[cell]).filter(|v| v.is_finite()));
        *c = column.len();
        if column.is_empty() {
            continue;
        }
        column.sort_by(f32::total_cmp);
        let k = column.len();
        *m = if k % 2 == 1 { column[k / 2] } else { 0.5 * (column[k / 2 - 1] + column[k / 2]) };
    }
    // A bin's mean of bin² pixels has σ 1/bin in σ units; the median of k such values has
    // √(π/2)/√k of that.
    let noise = |k: usize| (std::f64::consts::FRAC_PI_2.sqrt() / (k as f64).sqrt() / bin as f64) as f32;
    let above: Vec<bool> =
        median.iter().zip(&counted).map(|(&m, &k)| 2 * k >= n && m > cfg.detect_sigma as f32 * noise(k)).collect();
    let (parts, _) = compact_parts(&above, &median, nb, nb, cfg);
    if parts.is_empty() {
        return None;
    }
    let gap_bins = (cfg.part_gap_px / bin as f64).max(0.0);
    let (_, n_parts, [x0, x1, y0, y1]) = merge_parts(parts, gap_bins, cfg.part_gap_fraction);
    // Bin edges relative to the centre: bin i spans [i·bin − half, (i+1)·bin − half).
    let edge = |i: usize| (i * bin) as f64 - half;
    let (left, right, top, bottom) = (edge(x0), edge(x1 + 1), edge(y0), edge(y1 + 1));
    if !(left <= 0.0 && right >= 0.0 && top <= 0.0 && bottom >= 0.0) {
        return None;
    }
    Some(Footprint {
        offset: (0.5 * (left + right), 0.5 * (top + bottom)),
        size: (right - left, bottom - top),
        n_frames: n,
        n_parts,
    })
}

/// `nb × nb` bins of `bin` pixels over [centre − half, centre + half) of one frame, each the mean
/// excess over the sky in units of the frame's σ. The window's origin is rounded to a whole pixel:
/// the footprint is measured to a bin, not to a fraction of a pixel.
fn binned_sigma_units(input: &StackInput, half: f64, bin: usize, nb: usize) -> Vec<f32> {
    let f = input.frame;
    let (w, h) = (f.width as i64, f.height as i64);
    let ox = (input.centre.0 - half).round() as i64;
    let oy = (input.centre.1 - half).round() as i64;
    let scale = if input.sigma > 0.0 { 1.0 / input.sigma } else { 0.0 };
    let mut out = vec![f32::NAN; nb * nb];
    for by in 0..nb {
        for bx in 0..nb {
            let (mut sum, mut count) = (0.0f64, 0usize);
            for y in (oy + (by * bin) as i64)..(oy + ((by + 1) * bin) as i64) {
                if y < 0 || y >= h {
                    continue;
                }
                for x in (ox + (bx * bin) as i64)..(ox + ((bx + 1) * bin) as i64) {
                    if x < 0 || x >= w {
                        continue;
                    }
                    let i = (y * w + x) as usize;
                    if f.valid[i] {
                        sum += f.pixels[i] as f64 - input.sky;
                        count += 1;
                    }
                }
            }
            if 2 * count >= bin * bin && scale > 0.0 {
                out[by * nb + bx] = (sum / count as f64 * scale) as f32;
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::preprocess::crop::detect_silhouette_above;
    use crate::sim::rng::Rng;

    /// A 256² frame, σ = 1 sky, with a bright 30×12 wing whose left edge is at `x`, and a dim
    /// 20×20 bus 6 px to the wing's left (a boom's gap) at 0.8σ per pixel: the bus is below 5σ
    /// even in 2×2 bins (1.6σ there), and 30 frames stacked show it at about 7σ of the stack's
    /// noise.
    fn frame_with_dim_bus(x: usize, y: usize, noise: &mut Rng) -> Frame {
        let (w, h) = (256, 256);
        let mut pixels = vec![0.0f32; w * h];
        for (i, p) in pixels.iter_mut().enumerate() {
            let (px, py) = (i % w, i / w);
            let wing = (x..x + 30).contains(&px) && (y..y + 12).contains(&py);
            let bus = (x - 26..x - 6).contains(&px) && (y - 4..y + 16).contains(&py);
            let level = if wing {
                40.0
            } else if bus {
                0.8
            } else {
                0.0
            };
            *p = (level + noise.normal()) as f32;
        }
        Frame::new(w, h, pixels, crate::frame::FrameMeta::default())
    }

    #[test]
    fn the_stack_finds_a_bus_no_single_frame_shows() {
        let cfg = PreprocessConfig::default();
        let mut noise = Rng::seed_from_u64(7);
        // The object drifts 1 px per frame, as a tracked satellite does.
        let frames: Vec<Frame> = (0..30).map(|k| frame_with_dim_bus(120 + k, 110 + k / 2, &mut noise)).collect();
        let detections: Vec<_> = frames.iter().map(|f| detect_silhouette_above(f, &cfg, 0.0).unwrap()).collect();
        // Each frame sees the wing alone: 30 px wide (up to 2 px more where noise next to its edge
        // clears the 3σ refinement).
        for (o, _) in &detections {
            assert!((30.0..=34.0).contains(&o.extent), "extent {}", o.extent);
            assert_eq!(o.n_parts, 1);
        }
        let inputs: Vec<StackInput> = frames
            .iter()
            .zip(&detections)
            .map(|(f, (o, _))| StackInput { frame: f, centre: (o.cx, o.cy), sky: o.sky, sigma: o.sky_sigma })
            .collect();
        let fp = stacked_footprint(&inputs, 60.0, &cfg).expect("a footprint");
        // Bus and wing together span 56 px (x − 26 .. x + 30): the wing's centre is 13 px right
        // of the footprint's, to within a bin on each edge.
        assert!((fp.size.0 - 56.0).abs() <= 4.0, "{fp:?}");
        assert!((fp.offset.0 + 13.0).abs() <= 2.0, "{fp:?}");
        assert!((fp.size.1 - 20.0).abs() <= 4.0, "{fp:?}");
        assert_eq!(fp.n_frames, 30);
    }

    #[test]
    fn a_few_frames_or_an_empty_sky_give_no_footprint() {
        let cfg = PreprocessConfig::default();
        let mut noise = Rng::seed_from_u64(3);
        let frames: Vec<Frame> =
            (0..MIN_STACKED_FRAMES + 2).map(|_| frame_with_dim_bus(120, 110, &mut noise)).collect();
        fn at(frame: &Frame, centre: (f64, f64)) -> StackInput<'_> {
            StackInput { frame, centre, sky: 0.0, sigma: 1.0 }
        }
        let few: Vec<StackInput> = frames.iter().take(MIN_STACKED_FRAMES - 1).map(|f| at(f, (135.0, 116.0))).collect();
        assert_eq!(stacked_footprint(&few, 60.0, &cfg), None);
        // Stacked about an empty patch of sky: nothing clears the stack's threshold.
        let sky: Vec<StackInput> = frames.iter().map(|f| at(f, (40.0, 200.0))).collect();
        assert_eq!(stacked_footprint(&sky, 30.0, &cfg), None);
    }
}
