//! Frames as training sees them: each frame resampled (area average) to the training resolution
//! and normalised by the pass's robust peak, with its own peak and noise level, and the per-frame
//! loss weights and sky thresholds that follow from those. A leaf of `train`: the loop, the sweep
//! search, held-out evaluation and the output writers all read frames through it, so they agree
//! on what a training pixel is.

use super::{PhotometricLoss, TrainConfig, TrainError};
use crate::frame::Frame;

/// Training frames after downsampling and normalisation.
#[derive(Clone, Debug)]
pub struct PreparedFrames {
    pub width: usize,
    pub height: usize,
    /// Normalised intensities per frame (raw / scale), row-major.
    pub pixels: Vec<Vec<f32>>,
    pub valid: Vec<Vec<bool>>,
    /// Raw intensity mapped to 1.0.
    pub scale: f64,
    /// Per frame, its own robust peak (99.9th percentile of its valid pixels, at least 1e-3) in
    /// normalised units: on a pass whose wing glints, 0.01 in the dim frames and ~1 at the glint.
    pub frame_peak: Vec<f64>,
    /// Per frame, the robust σ of its pixels (1.4826 × the median absolute deviation; the sky
    /// dominates a centred crop) in normalised units.
    pub frame_noise: Vec<f64>,
}

/// The 99.9th percentile and the MAD-based σ of a frame's valid pixels (0, 0 without any).
fn frame_peak_and_noise(pixels: &[f32], valid: &[bool]) -> (f64, f64) {
    let mut v: Vec<f32> = pixels.iter().zip(valid).filter(|(_, &ok)| ok).map(|(&p, _)| p).collect();
    if v.is_empty() {
        return (0.0, 0.0);
    }
    let k = ((v.len() - 1) as f64 * 0.999).round() as usize;
    let peak = *v.select_nth_unstable_by(k, |a, b| a.total_cmp(b)).1 as f64;
    let mid = v.len() / 2;
    let median = *v.select_nth_unstable_by(mid, |a, b| a.total_cmp(b)).1;
    let mut dev: Vec<f32> = v.iter().map(|&p| (p - median).abs()).collect();
    let mad = *dev.select_nth_unstable_by(mid, |a, b| a.total_cmp(b)).1 as f64;
    (peak, 1.4826 * mad)
}

/// Area-average resample of one frame to `w` × `h`, counting only valid, finite pixels. An output
/// pixel is valid when at least half of its footprint was.
pub fn resample_frame(frame: &Frame, w: usize, h: usize) -> (Vec<f32>, Vec<bool>) {
    let (sw, sh) = (frame.width, frame.height);
    if sw == w && sh == h {
        let valid: Vec<bool> = frame.pixels.iter().zip(&frame.valid).map(|(p, &ok)| ok && p.is_finite()).collect();
        let pixels = frame.pixels.iter().zip(&valid).map(|(&p, &ok)| if ok { p } else { 0.0 }).collect();
        return (pixels, valid);
    }
    let weights = |n_src: usize, n_dst: usize| -> Vec<Vec<(usize, f64)>> {
        let s = n_src as f64 / n_dst as f64;
        (0..n_dst)
            .map(|i| {
                let (a, b) = (i as f64 * s, (i + 1) as f64 * s);
                let mut out = Vec::new();
                let mut j = a.floor() as usize;
                while (j as f64) < b && j < n_src {
                    let ov = (b.min(j as f64 + 1.0) - a.max(j as f64)).max(0.0);
                    if ov > 0.0 {
                        out.push((j, ov));
                    }
                    j += 1;
                }
                out
            })
            .collect()
    };
    let (wx, wy) = (weights(sw, w), weights(sh, h));
    let mut pixels = vec![0.0f32; w * h];
    let mut valid = vec![false; w * h];
    for y in 0..h {
        for x in 0..w {
            let (mut sum, mut wsum, mut total) = (0.0f64, 0.0f64, 0.0f64);
            for &(sy, ky) in &wy[y] {
                for &(sx, kx) in &wx[x] {
                    let i = sy * sw + sx;
                    let k = kx * ky;
                    total += k;
                    let p = frame.pixels[i];
                    if frame.valid[i] && p.is_finite() {
                        sum += k * p as f64;
                        wsum += k;
                    }
                }
            }
            if wsum >= 0.5 * total && wsum > 0.0 {
                pixels[y * w + x] = (sum / wsum) as f32;
                valid[y * w + x] = true;
            }
        }
    }
    (pixels, valid)
}

/// Downsample every frame to the training resolution and normalise intensities by the robust
/// pass-wide peak (99.9th percentile of valid pixels of the training frames).
pub fn prepare_frames(
    frames: &[Frame],
    train_resolution: usize,
    training: &[usize],
) -> Result<PreparedFrames, TrainError> {
    let first = frames.first().ok_or_else(|| TrainError::InsufficientData("no frames".into()))?;
    let (fw, fh) = (first.width, first.height);
    if fw == 0 || fh == 0 {
        return Err(TrainError::BadInput("frames have zero size".into()));
    }
    for (i, f) in frames.iter().enumerate() {
        if f.width != fw || f.height != fh || f.pixels.len() != fw * fh || f.valid.len() != fw * fh {
            return Err(TrainError::BadInput(format!(
                "frame {i} ({}) is {}×{} but frame 0 is {fw}×{fh}; preprocess frames to one size",
                f.meta.path.display(),
                f.width,
                f.height
            )));
        }
    }
    let w = fw.min(train_resolution);
    let h = ((fh as f64 * w as f64 / fw as f64).round() as usize).max(1);
    let mut pixels = Vec::with_capacity(frames.len());
    let mut valid = Vec::with_capacity(frames.len());
    for f in frames {
        let (p, v) = resample_frame(f, w, h);
        pixels.push(p);
        valid.push(v);
    }
    let mut sample: Vec<f32> =
        training.iter().flat_map(|&i| pixels[i].iter().zip(&valid[i]).filter(|(_, &ok)| ok).map(|(&p, _)| p)).collect();
    let n_total = training.len() * w * h;
    if sample.len() < (n_total / 100).max(16) {
        return Err(TrainError::InsufficientData(format!(
            "only {} of {} training pixels are valid (NaN, masked or saturated)",
            sample.len(),
            n_total
        )));
    }
    let k = ((sample.len() - 1) as f64 * 0.999).round() as usize;
    let (_, peak, _) = sample.select_nth_unstable_by(k, |a, b| a.total_cmp(b));
    let peak = *peak as f64;
    let max_abs = sample.iter().fold(0.0f64, |m, &p| m.max((p as f64).abs()));
    if !(peak > 0.0) || !peak.is_finite() || peak <= 1e-9 * max_abs.max(f64::MIN_POSITIVE) {
        return Err(TrainError::InsufficientData(
            "no signal above the background in the training frames (all black)".into(),
        ));
    }
    // Outliers (hot pixels, cosmic rays) beyond twice the peak are clamped so one pixel cannot own
    // the loss; negative noise is kept down to −1 so the background stays unbiased.
    let inv = 1.0 / peak;
    for p in pixels.iter_mut().flatten() {
        *p = ((*p as f64 * inv) as f32).clamp(-1.0, 2.0);
    }
    let (frame_peak, frame_noise) = pixels
        .iter()
        .zip(&valid)
        .map(|(p, v)| {
            let (fp, noise) = frame_peak_and_noise(p, v);
            (fp.max(MIN_FRAME_PEAK), noise)
        })
        .unzip();
    Ok(PreparedFrames { width: w, height: h, pixels, valid, scale: peak, frame_peak, frame_noise })
}

/// Smallest per-frame peak (normalised units) the per-frame loss divides by: a frame 1000× dimmer
/// than the pass's brightest is weighed as if it were only that much dimmer, so a blank frame's
/// noise is not blown up without bound.
const MIN_FRAME_PEAK: f64 = 1e-3;

/// Per frame, the weight of its squared residuals and the target below which its pixels are sky,
/// from the prepared frames and `cfg.photometric_loss`. Per frame: 1 / peak², the peak on the
/// pass's scale (whose brightest frames peak near 1), so every frame's residuals count as the
/// brightest frames' do under plain MSE and the priors keep their balance with the data term; a
/// pass of evenly lit frames trains as with plain MSE. (Normalised to a mean weight of 1 instead,
/// a pass whose dim frames are 100× dimmer gave the data term 1/3000 of its usual weight against
/// the priors, and the silhouette prior and fog won.) The sky
/// threshold is `background_threshold` × the frame's peak, or 3 noise σ when that is lower: on a
/// pass whose wing glints 130× brighter than the bus, a fixed fraction of the glint frame's peak
/// lies above the whole bus, and the silhouette prior would empty it.
pub(crate) fn frame_loss_terms(prep: &PreparedFrames, cfg: &TrainConfig) -> (Vec<f32>, Vec<f32>) {
    let n = prep.pixels.len();
    let sky: Vec<f32> = (0..n)
        .map(|f| match cfg.photometric_loss {
            PhotometricLoss::Linear => cfg.background_threshold as f32,
            PhotometricLoss::PerFrame => {
                (cfg.background_threshold * prep.frame_peak[f]).min(3.0 * prep.frame_noise[f]) as f32
            }
        })
        .collect();
    let weight = match cfg.photometric_loss {
        PhotometricLoss::Linear => vec![1.0; n],
        PhotometricLoss::PerFrame => prep.frame_peak.iter().map(|&p| (1.0 / (p * p)) as f32).collect(),
    };
    (weight, sky)
}
