//! Benchmarks: time against error for training configurations (`satd bench`), the paper's
//! preprocessing study (`satd study`) and the numerical stress suite (`stress`).
//!
//! `run_case` is a measuring twin of `pipeline::process_frames`: it preprocesses and trains the
//! same way, but evaluates the held-out frames (pose fit on a *clone* of the model, so training is
//! not disturbed) at the trainer's checkpoints along the way, and subtracts that evaluation time
//! from the training clock it reports. It writes no version folder: the point is the curve, not
//! the products. Files (CSV, markdown, PNG) are written by `report`; the command glue lives in
//! `commands::bench` and `commands::study`.

pub mod configs;
pub mod report;
pub mod stress;
pub mod study;

use std::time::Instant;

use serde::Serialize;

use crate::frame::{Frame, FrameMeta};
use crate::ingest::ReaderConfig;
use crate::pipeline::{self, PipelineConfig, PipelineError};
use crate::preprocess::{self, Calibration, Chain, Decision};
use crate::sim::{self, Preset, SimSpec};
use crate::train::{self, Model, StopReason};
use crate::truth::{self, PassTruth, TruthImages};

/// One pass to benchmark on: frames in memory, their names, and the truth when simulated.
#[derive(Clone, Debug)]
pub struct PassData {
    /// Short label for tables ("reference", or a folder's name).
    pub label: String,
    pub frames: Vec<Frame>,
    pub names: Vec<String>,
    pub truth: Option<PassTruth>,
}

/// Simulates a preset in memory, truth included (no files).
pub fn simulated_pass(preset: Preset, seed: u64) -> PassData {
    let spec = SimSpec::preset(preset, seed);
    let pass = sim::simulate(&spec);
    let frames = pass.to_frames(&ReaderConfig::default());
    let names = pass.truth.frames.iter().map(|t| t.file_name.trim_end_matches(".fits").to_string()).collect();
    let (w, h) = (spec.width, spec.height);
    let image = |values: Vec<f32>| Frame::new(w, h, values, FrameMeta::default());
    let truth = PassTruth {
        object_size_m: pass.truth.object_size_m,
        frames: pass
            .truth
            .frames
            .iter()
            .map(|t| TruthImages {
                frame: t.clone(),
                clean: image(t.clean.clone()),
                depth: image(t.depth.clone()),
                mask: image(t.mask.iter().map(|&m| if m != 0 { 1.0 } else { 0.0 }).collect()),
            })
            .collect(),
    };
    PassData { label: preset.name().to_string(), frames, names, truth: Some(truth) }
}

/// Held-out quality of a model at one point of training.
#[derive(Clone, Debug, Default, Serialize)]
pub struct Sample {
    pub step: u64,
    /// Training wall time up to this point, evaluation excluded.
    pub train_wall_s: f64,
    /// Time this evaluation took (not counted in `train_wall_s`).
    pub eval_s: f64,
    pub psnr_vs_frame: Option<f64>,
    pub ssim_vs_frame: Option<f64>,
    pub psnr_vs_truth: Option<f64>,
    pub ssim_vs_truth: Option<f64>,
    /// PSNR against the clean truth inside the object's mask: a frame that is mostly black sky
    /// scores a high full-frame PSNR even when the object is wrong.
    pub psnr_mask_vs_truth: Option<f64>,
    pub rotation_error_deg: Option<f64>,
    pub depth_error_rel: Option<f64>,
}

/// What one configuration did on one pass.
#[derive(Clone, Debug, Serialize)]
pub struct CaseResult {
    pub samples: Vec<Sample>,
    pub preprocess_s: f64,
    pub steps: u64,
    /// Training wall time, evaluations excluded.
    pub train_wall_s: f64,
    pub stop_reason: StopReason,
    pub mean_samples_per_ray: f64,
    pub rollbacks: u32,
    pub decisions: Vec<Decision>,
}

impl CaseResult {
    /// The last sample: the model training returned.
    pub fn last(&self) -> Option<&Sample> {
        self.samples.last()
    }
}

fn mean(values: impl Iterator<Item = f64>) -> Option<f64> {
    let v: Vec<f64> = values.filter(|x| x.is_finite()).collect();
    (!v.is_empty()).then(|| v.iter().sum::<f64>() / v.len() as f64)
}

/// Fits the held-out poses on a copy of `model` and scores it against the frames and the truth.
fn evaluate(
    model: &Model,
    frames: &[Frame],
    names: &[String],
    source_idx: &[usize],
    truth: Option<&PassTruth>,
    cfg: &PipelineConfig,
) -> Sample {
    let mut m = model.clone();
    let (heldout, renders) = pipeline::evaluate_heldout(&mut m, frames, names, &cfg.eval);
    let mut s = Sample {
        psnr_vs_frame: mean(heldout.iter().map(|h| h.vs_frame.psnr)),
        ssim_vs_frame: mean(heldout.iter().map(|h| h.vs_frame.ssim)),
        ..Sample::default()
    };
    if let Some(truth) = truth {
        let score = truth::score(&m, frames, source_idx, &renders, truth);
        s.psnr_vs_truth = score.mean_psnr;
        s.ssim_vs_truth = score.mean_ssim;
        s.psnr_mask_vs_truth = score.mean_psnr_mask;
        s.rotation_error_deg = score.rotation_error_mean_deg;
        s.depth_error_rel = score.depth_error_rel;
    }
    s
}

/// Preprocesses and trains `pass` with `cfg`, evaluating `n_samples` times along training (at
/// the trainer's checkpoints) and once at the end.
pub fn run_case(cfg: &PipelineConfig, pass: &PassData, n_samples: u64) -> Result<CaseResult, PipelineError> {
    let t = Instant::now();
    let chain = Chain::from_list(&cfg.preprocess.chain)?;
    let pre = preprocess::run_pass(
        pass.frames.clone(),
        &chain,
        &Calibration::default(),
        &cfg.preprocess,
        &crate::clock::SystemClock::new(),
    )?;
    let preprocess_s = t.elapsed().as_secs_f64();
    let names: Vec<String> =
        pre.frame_idx.iter().map(|&i| pass.names.get(i).cloned().unwrap_or_else(|| format!("frame_{i:03}"))).collect();
    let source_idx: Vec<usize> = match &pass.truth {
        Some(truth) => names
            .iter()
            .map(|n| {
                truth.frames.iter().position(|t| t.frame.file_name.trim_end_matches(".fits") == n).unwrap_or(usize::MAX)
            })
            .collect(),
        None => Vec::new(),
    };
    let input = pipeline::training_input(&pre, pipeline::source_side(&pass.frames))?;

    let mut train_cfg = cfg.train.clone();
    train_cfg.checkpoint_every = if n_samples > 0 { (train_cfg.max_steps / (n_samples + 1)).max(1) } else { 0 };
    let mut samples = Vec::new();
    let mut eval_total = 0.0;
    let outcome = train::train(
        &input,
        &train_cfg,
        None,
        &mut |p: &train::Progress| {
            if let Some(model) = p.checkpoint {
                let t = Instant::now();
                let mut s = evaluate(model, &pre.frames, &names, &source_idx, pass.truth.as_ref(), cfg);
                s.eval_s = t.elapsed().as_secs_f64();
                s.step = p.step;
                s.train_wall_s = p.wall_s - eval_total;
                eval_total += s.eval_s;
                samples.push(s);
            }
            train::Control::Continue
        },
        &crate::clock::SystemClock::new(),
    )
    .map_err(|e| match e {
        train::TrainError::InsufficientData(why) => PipelineError::Insufficient(why),
        other => PipelineError::Train(other),
    })?;
    let train_wall_s = outcome.wall_s - eval_total;
    let steps = outcome.curve.last().map_or(0, |p| p.step);
    if samples.last().map(|s| s.step) != Some(steps) {
        let t = Instant::now();
        let mut s = evaluate(&outcome.model, &pre.frames, &names, &source_idx, pass.truth.as_ref(), cfg);
        s.eval_s = t.elapsed().as_secs_f64();
        s.step = steps;
        s.train_wall_s = train_wall_s;
        samples.push(s);
    }
    Ok(CaseResult {
        samples,
        preprocess_s,
        steps,
        train_wall_s,
        stop_reason: outcome.stop_reason,
        mean_samples_per_ray: outcome.mean_samples_per_ray,
        rollbacks: outcome.rollbacks,
        decisions: pre.decisions,
    })
}

/// Seconds to hash a pass's inputs the way an unchanged-pass check must (SHA-256 over every
/// pixel and the pipeline settings): the whole cost of a skipped reprocess, measured here rather
/// than through the catalog.
pub fn input_hash_seconds(frames: &[Frame], cfg: &PipelineConfig) -> f64 {
    use sha2::{Digest, Sha256};
    let t = Instant::now();
    let mut h = Sha256::new();
    for f in frames {
        for p in &f.pixels {
            h.update(p.to_le_bytes());
        }
    }
    h.update(format!("{:?}{:?}", cfg.preprocess, cfg.train).as_bytes());
    let digest = h.finalize();
    std::hint::black_box(digest);
    t.elapsed().as_secs_f64()
}
