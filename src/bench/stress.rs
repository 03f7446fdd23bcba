//! The numerical stress suite: degenerate passes built in memory from the
//! tiny simulated preset, extreme learning rates and f32 edge values, each run through the real
//! `pipeline::process_frames` into a scratch folder with a small budget.
//!
//! A case passes when the pipeline returns a model whose every written float is finite (the
//! report's metrics, every f32 tensor of `model.safetensors`, every depth EXR sample), or a clear
//! `Insufficient`/`Preprocess` error; NaN/Inf anywhere, any other error or a panic fails it.
//! `tests/stress.rs` runs the fast cases in `cargo test`; `satd bench --stress` adds the long
//! ones (10× the default steps). This module builds and judges cases; it writes only inside the
//! scratch folder it is given.

use std::path::Path;
use std::time::Instant;

use crate::frame::Frame;
use crate::ingest::ReaderConfig;
use crate::pipeline::{self, Control, PassReport, PipelineConfig, PipelineError};
use crate::sim::{self, Preset, SimSpec};
use crate::train::TrainConfig;

/// What a case does to the tiny pass or to the configuration.
#[derive(Clone, Debug)]
pub struct StressCase {
    pub name: &'static str,
    pub frames: Vec<Frame>,
    pub names: Vec<String>,
    pub cfg: PipelineConfig,
}

/// How a case ended.
#[derive(Clone, Debug, PartialEq)]
pub enum StressOutcome {
    /// A model, every float finite; the held-out PSNR when there was one, and what training did:
    /// the mean training loss of its first and last five steps and how often it rolled back from
    /// a non-finite state; the frames it trained on; and every number preprocessing reported per
    /// frame, as (frame, `step.number`, value): so that a case can show its change reached the run.
    Model {
        psnr: Option<f64>,
        steps: u64,
        loss_first: f64,
        loss_last: f64,
        rollbacks: u32,
        n_training_frames: usize,
        frame_numbers: Vec<(usize, String, f64)>,
    },
    /// The expected "insufficient data" / preprocessing refusal, with its message.
    Refused(String),
    /// Anything else: a non-finite float, another error, a panic.
    Broken(String),
}

impl StressOutcome {
    pub fn is_acceptable(&self) -> bool {
        !matches!(self, StressOutcome::Broken(_))
    }
}

/// The small budget every case runs with, on top of the trainer's current defaults.
pub fn small_config() -> PipelineConfig {
    let mut cfg = PipelineConfig::default();
    cfg.preprocess.size = 32;
    cfg.train = TrainConfig {
        train_resolution: 16,
        grid_resolution: 16,
        max_steps: 60,
        rays_per_step: 256,
        samples_per_ray: 32,
        sweep_search_deg: Vec::new(),
        threads: 2,
        ..TrainConfig::default()
    };
    cfg.eval.steps = 20;
    cfg.eval.rays_per_step = 256;
    cfg.n_views = 2;
    cfg.checkpoint_dir = None;
    cfg
}

/// A tiny, deterministic generator for the pixel edits (no dependence on the simulator's RNG).
struct Lcg(u64);
impl Lcg {
    fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        self.0 >> 33
    }
}

fn tiny() -> (Vec<Frame>, Vec<String>) {
    let pass = sim::simulate(&SimSpec::preset(Preset::Tiny, 3));
    let frames = pass.to_frames(&ReaderConfig::default());
    let names = pass.truth.frames.iter().map(|t| t.file_name.trim_end_matches(".fits").to_string()).collect();
    (frames, names)
}

fn edited(name: &'static str, edit: impl Fn(usize, &mut Frame)) -> StressCase {
    let (mut frames, names) = tiny();
    for (k, f) in frames.iter_mut().enumerate() {
        edit(k, f);
    }
    StressCase { name, frames, names, cfg: small_config() }
}

fn with_train(name: &'static str, change: impl Fn(&mut TrainConfig)) -> StressCase {
    let (frames, names) = tiny();
    let mut cfg = small_config();
    change(&mut cfg.train);
    StressCase { name, frames, names, cfg }
}

/// The cases; `long` adds the slow ones (10× the default step budget).
pub fn cases(long: bool) -> Vec<StressCase> {
    let mut cases = vec![
        edited("baseline (tiny preset)", |_, _| {}),
        edited("all black", |_, f| f.pixels.fill(0.0)),
        edited("saturated", |_, f| f.pixels.fill(65535.0)),
        {
            let (frames, names) = tiny();
            StressCase {
                name: "2 frames",
                frames: frames[..2].to_vec(),
                names: names[..2].to_vec(),
                cfg: small_config(),
            }
        },
        {
            let (mut frames, names) = tiny();
            let first = frames[0].pixels.clone();
            for f in &mut frames {
                f.pixels.clone_from(&first);
            }
            StressCase { name: "duplicated frames", frames, names, cfg: small_config() }
        },
        // Valid flags left set: an in-memory source that did not mask its NaNs.
        edited("NaN-filled", |_, f| f.pixels.fill(f32::NAN)),
        edited("half NaN, half Inf", |_, f| {
            let n = f.pixels.len();
            for (i, p) in f.pixels.iter_mut().enumerate() {
                *p = if i < n / 2 { f32::NAN } else { f32::INFINITY };
            }
        }),
        edited("hot-pixel storm (5% at 65535)", |k, f| {
            let mut rng = Lcg(k as u64 + 11);
            let n = f.pixels.len();
            for _ in 0..n / 20 {
                let i = rng.next() as usize % n;
                f.pixels[i] = 65535.0;
            }
        }),
        edited("dynamic range 1e-3..65535", |_, f| {
            let max = f.pixels.iter().copied().fold(1.0f32, f32::max) as f64;
            for p in &mut f.pixels {
                let t = (*p as f64 / max).clamp(0.0, 1.0);
                *p = (1e-3 * (65535.0f64 / 1e-3).powf(t)) as f32;
            }
        }),
        edited("exposures ×0.01..×10", |k, f| {
            let factor = [0.01f32, 10.0, 0.1, 3.0][k % 4];
            for p in &mut f.pixels {
                *p *= factor;
            }
        }),
        edited("f32 edge values", |k, f| {
            let edges = [f32::MAX, f32::MIN_POSITIVE, 1e-45, -0.0, -f32::MAX, f32::EPSILON];
            let n = f.pixels.len();
            for (j, e) in edges.iter().enumerate() {
                f.pixels[(k * 7 + j * 97) % n] = *e;
            }
        }),
        with_train("learning rates ×1e4", |t| {
            t.lr_field = Some(t.lr_field_or_default() * 1e4);
            t.lr_camera *= 1e4;
            t.lr_appearance *= 1e4;
        }),
        with_train("learning rates 0", |t| {
            t.lr_field = Some(0.0);
            t.lr_camera = 0.0;
            t.lr_appearance = 0.0;
        }),
        with_train("learning rates 1e-12", |t| {
            t.lr_field = Some(1e-12);
            t.lr_camera = 1e-12;
            t.lr_appearance = 1e-12;
        }),
    ];
    if long {
        cases.push(with_train("10× default steps", |t| {
            t.max_steps = TrainConfig::default().max_steps * 10;
            t.time_budget_s = 1e9;
            t.patience = u32::MAX;
        }));
    }
    cases
}

/// Every f32 of every F32 tensor of a safetensors file, checked for finiteness.
fn safetensors_finite(path: &Path) -> Result<(), String> {
    let bytes = std::fs::read(path).map_err(|e| format!("{}: {e}", path.display()))?;
    let st = safetensors::SafeTensors::deserialize(&bytes).map_err(|e| format!("{}: {e}", path.display()))?;
    for (name, view) in st.tensors() {
        if view.dtype() == safetensors::Dtype::F32 {
            let bad = view
                .data()
                .chunks_exact(4)
                .filter(|c| !f32::from_le_bytes([c[0], c[1], c[2], c[3]]).is_finite())
                .count();
            if bad > 0 {
                return Err(format!("{}: tensor {name} holds {bad} non-finite values", path.display()));
            }
        }
    }
    Ok(())
}

/// Every sample of every channel of an EXR file, checked for finiteness; only depth (Z) may be
/// +inf, which marks background.
fn exr_finite(path: &Path) -> Result<(), String> {
    use exr::prelude::*;
    let image = read_all_flat_layers_from_file(path).map_err(|e| format!("{}: {e}", path.display()))?;
    for layer in &image.layer_data {
        for ch in &layer.channel_data.list {
            let depth = ch.name.to_string() == "Z";
            let ok = |x: f32| x.is_finite() || (depth && x == f32::INFINITY);
            let bad = match &ch.sample_data {
                FlatSamples::F32(v) => v.iter().filter(|x| !ok(**x)).count(),
                FlatSamples::F16(v) => v.iter().filter(|x| !ok(x.to_f32())).count(),
                FlatSamples::U32(_) => 0,
            };
            if bad > 0 {
                return Err(format!("{}: channel {} holds {bad} non-finite values", path.display(), ch.name));
            }
        }
    }
    Ok(())
}

/// Checks the in-memory metrics and the written model and depth maps.
fn check_written(report: &PassReport, dir: &Path) -> Result<(), String> {
    let m = &report.metrics;
    let options = [
        ("mean_heldout_psnr", m.mean_heldout_psnr),
        ("mean_heldout_ssim", m.mean_heldout_ssim),
        ("mean_heldout_psnr_vs_truth", m.mean_heldout_psnr_vs_truth),
        ("final_val_psnr_pass_peak", m.final_val_psnr_pass_peak),
        ("rotation_error_deg", m.rotation_error_deg),
        ("depth_error_rel", m.depth_error_rel),
    ];
    for (name, v) in options {
        if let Some(x) = v {
            if !x.is_finite() {
                return Err(format!("metric {name} = {x}"));
            }
        }
    }
    if !m.train_wall_s.is_finite() || !m.mean_samples_per_ray.is_finite() {
        return Err("train_wall_s or mean_samples_per_ray is not finite".into());
    }
    for h in &m.heldout {
        if !h.vs_frame.psnr.is_finite() || !h.vs_frame.ssim.is_finite() {
            return Err(format!("held-out frame {} scored {:?}", h.name, h.vs_frame));
        }
    }
    let mut checked_model = false;
    for rel in &report.files {
        let path = dir.join(rel);
        match path.extension().and_then(|e| e.to_str()) {
            Some("safetensors") => {
                safetensors_finite(&path)?;
                checked_model = true;
            }
            Some("exr") => exr_finite(&path)?,
            _ => {}
        }
    }
    if !checked_model {
        return Err("no model.safetensors among the written files".into());
    }
    Ok(())
}

/// Runs one case into `scratch` (a fresh subfolder per case); never panics outward.
pub fn run(case: &StressCase, scratch: &Path) -> (StressOutcome, f64) {
    let t = Instant::now();
    let dir =
        scratch.join(case.name.chars().map(|c| if c.is_ascii_alphanumeric() { c } else { '_' }).collect::<String>());
    let _ = std::fs::remove_dir_all(&dir);
    let result = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
        pipeline::process_frames(&case.cfg, "stress", case.frames.clone(), &case.names, None, &dir, &mut |_| {
            Control::Continue
        })
    }));
    let outcome = match result {
        Ok(Ok(report)) => match check_written(&report, &dir).and_then(|()| loss_ends(&dir.join("report/curve.csv"))) {
            Ok((loss_first, loss_last)) => StressOutcome::Model {
                psnr: report.metrics.mean_heldout_psnr,
                steps: report.metrics.train_steps,
                loss_first,
                loss_last,
                rollbacks: report.metrics.rollbacks,
                n_training_frames: report.n_training_frames,
                frame_numbers: report
                    .decisions
                    .iter()
                    .filter_map(|d| Some((d.frame_idx?, d)))
                    .flat_map(|(i, d)| d.numbers.iter().map(move |(n, v)| (i, format!("{}.{n}", d.step), *v)))
                    .collect(),
            },
            Err(why) => StressOutcome::Broken(why),
        },
        Ok(Err(e @ (PipelineError::Insufficient(_) | PipelineError::Preprocess(_)))) => {
            StressOutcome::Refused(e.to_string())
        }
        Ok(Err(e)) => StressOutcome::Broken(format!("unexpected error: {e}")),
        Err(panic) => {
            let why = panic
                .downcast_ref::<String>()
                .cloned()
                .or_else(|| panic.downcast_ref::<&str>().map(|s| s.to_string()))
                .unwrap_or_default();
            StressOutcome::Broken(format!("panicked: {why}"))
        }
    };
    (outcome, t.elapsed().as_secs_f64())
}

/// The mean training loss of the first and of the last five steps of the real run in a written
/// `curve.csv` (the pose search's rows are left out: each trial starts afresh).
fn loss_ends(curve: &Path) -> Result<(f64, f64), String> {
    let text = std::fs::read_to_string(curve).map_err(|e| format!("{}: {e}", curve.display()))?;
    let losses: Vec<f64> = text
        .lines()
        .skip(1)
        .filter(|l| l.split(',').nth(4) == Some("train"))
        .filter_map(|l| l.split(',').nth(2)?.parse().ok())
        .filter(|l: &f64| l.is_finite())
        .collect();
    if losses.is_empty() {
        return Err(format!("{}: no training loss recorded", curve.display()));
    }
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
    let n = losses.len().min(5);
    Ok((mean(&losses[..n]), mean(&losses[losses.len() - n..])))
}

/// The outcome as one table cell.
pub fn describe(o: &StressOutcome) -> String {
    match o {
        StressOutcome::Model { psnr, steps, loss_first, loss_last, rollbacks, .. } => format!(
            "model, finite ({steps} steps, loss {loss_first:.2e} -> {loss_last:.2e}, {rollbacks} rollbacks, {})",
            psnr.map_or("no held-out frame".to_string(), |p| format!("held-out {p:.1} dB"))
        ),
        StressOutcome::Refused(why) => format!("refused: {why}"),
        StressOutcome::Broken(why) => format!("BROKEN: {why}"),
    }
}
