//! The sweep search: which shared rotation (axis and size of the pass's sweep) the cameras start
//! from, chosen by short training runs from candidate starts, each scored on frames it never
//! trained on. Its trials are ordinary `Run`s of a cheaper configuration (`trial_config`).

use super::adam::AdamState;
use super::axis::estimate_sweep_axis;
use super::backend::Backend;
use super::eval::init_heldout_camera;
use super::field::Field;
use super::frames::{frame_loss_terms, prepare_frames, PreparedFrames};
use super::model::Model;
use super::render::render_view;
use super::run::{psnr_from_mse, Run};
use super::setup::setup;
use super::{
    Control, Progress, Registration, SearchAxes, SearchAxisRecord, SearchProbes, SearchScore, SearchStage, SearchTrial,
    StopReason, TrainConfig, TrainError, TrainInput,
};
use crate::clock::Deadline;

/// Try sweep starts in short runs and return the shared path of the one that best predicts
/// frames it never saw. Each trial leaves out every fourth training frame in time (the probes),
/// runs the real schedule compressed into `sweep_search_steps` with rotations frozen for the first
/// half while the field forms, and then renders each probe from the pose its neighbours imply.
/// Scoring on left-out *frames* is the point: validation pixels of trained frames reward a start
/// that lets the field fit every frame on its own (a wrong, large sweep does that best), whereas a
/// frame between two others is only predicted by a field and path consistent across views.
/// Candidate axes lie in the image plane (a straight pass turns the line of sight about an axis
/// perpendicular to it): four 45° apart, or with `search_axes = "estimate"` the one the frames'
/// own motion gives (`axis`); each in one sense first and in both for the finalist. The optimiser
/// refines axis and rate afterwards.
/// `training` is the training frames in time order (`Setup::time_order`); no trial starts once
/// `deadline` has passed. Every trial step is reported to `progress` (with `Progress::search`
/// set, `wall_s` counted from `start_s` like the real run's), and its `Control::Stop` ends the
/// search at once.
pub(super) fn search_sweep(
    input: &TrainInput,
    cfg: &TrainConfig,
    base: &Model,
    training: &[usize],
    control: SearchControl,
    backend: Backend,
    pool: &rayon::ThreadPool,
) -> Result<SearchOutcome, TrainError> {
    let n = training.len();
    let probes: Vec<usize> = match cfg.search_probes {
        SearchProbes::Interleaved => {
            training.iter().copied().enumerate().filter(|(k, _)| k % 4 == 2).map(|(_, f)| f).collect()
        }
        SearchProbes::Ends => {
            let k = (n / 8).max(1);
            training[..k].iter().chain(&training[n.saturating_sub(k)..]).copied().collect()
        }
    };
    if training.len() < 8 || probes.len() < 2 {
        tracing::warn!(n_training = training.len(), "too few frames for a sweep search; starting from no sweep");
        return Ok(SearchOutcome { start: ([0.0; 3], 0.0), trials: Vec::new(), axis: None, stopped: false });
    }
    let mut probe_input = input.clone();
    probe_input.heldout.extend(&probes);
    let kept: Vec<usize> = training.iter().copied().filter(|f| !probes.contains(f)).collect();
    let targets = prepare_frames(&input.frames, cfg.train_resolution, &kept)?;
    let mut probe_base = base.clone();
    probe_base.heldout = probe_input.heldout.clone();
    // Trials fit at the search's own view-dependent degree: a trial has only to tell basins apart,
    // and a degree-0 trial step costs about half of a degree-2 one.
    if let Field::Grid(g) = &probe_base.field {
        probe_base.field = Field::Grid(g.with_sh_degree(cfg.search_sh_degree));
        probe_base.optim.field = AdamState::new(probe_base.field.n_params());
    }
    let mut trials = SweepTrials {
        input: &probe_input,
        cfg,
        base: &probe_base,
        probes: &probes,
        targets: &targets,
        control,
        records: Vec::new(),
        stopped: false,
        cut: false,
        pace_s_per_step: None,
    };

    // Round one tries each axis in one sense only: a start and its mirror image (the opposite
    // sense, a depth-reversed object) score alike until self-occlusion and shadows are fitted
    // (on the reference pass the 30° pair scored 41.02 and 41.07 dB, the 21° diagonal pair 40.71
    // and 40.64 dB), so telling them apart is the longer second round's job. Round two re-runs
    // the best start, its mirror, and the runner-up (when it is another start) three times
    // longer (`finalists`).
    // A shorter first round does not thin the field safely: at a third of the steps every trial
    // still favours the smallest sweeps, and on the reference pass the 30° starts (the truth's)
    // ranked below all 15° ones and the no-sweep start.
    // Trials run in the list's order of sizes, each size about every axis, and the no-sweep
    // start last: a budget that cuts round one short cuts the least likely starts, and where no
    // trial could finish the run starts from the first candidate untried. At a budget that lets
    // every trial run the order changes nothing (each trial starts from the same model and seed).
    // With `search_axes = "estimate"`, the axis the frames' own motion gives: on the 11 Mitsuba
    // passes (orthographic and pinhole, 30-90°) it came within 0.4-5.2° of the truth's, and round
    // one then tries that axis at each size instead of four axes, a third of the trials. With
    // "both", the estimate at each size and the four axes at the first size: where the frames'
    // motion misleads (the simulator's reference pass rolls 4.5° while it turns), the probe scores
    // take the grid's start instead.
    let axis = match cfg.search_axes {
        SearchAxes::Grid => None,
        SearchAxes::Estimate | SearchAxes::Both => frame_axis(&targets, training, trials.control.deadline.clock, pool),
    };
    let grid = [0.0, 1.0, 2.0, 3.0].map(|k| k * std::f64::consts::FRAC_PI_4);
    // Axes tried at every size, then axes tried at the first size only.
    let (every_size, first_size): (Vec<f64>, &[f64]) = match &axis {
        None => (grid.to_vec(), &[]),
        Some(a) if cfg.search_axes == SearchAxes::Both => (vec![a.angle_deg.to_radians()], &grid),
        Some(a) => (vec![a.angle_deg.to_radians()], &[]),
    };
    let start = |deg: f64, phi: f64| [deg.to_radians() * phi.cos(), deg.to_radians() * phi.sin(), 0.0];
    // Size by size, so that a short budget cuts the least likely sizes and not the fixed axes:
    // with "both" at `time_budget_s = 15` on the simulator's reference pass, the estimate at every
    // size first (26° off there) left no time for the fixed axes and the run ended 3.35° off.
    let mut candidates = Vec::new();
    for (k, &deg) in cfg.sweep_search_deg.iter().enumerate() {
        candidates.extend(every_size.iter().map(|&phi| start(deg, phi)));
        if k == 0 {
            candidates.extend(first_size.iter().map(|&phi| start(deg, phi)));
        }
    }
    candidates.push([0.0; 3]);
    let steps = cfg.sweep_search_steps.min(cfg.max_steps / 4).max(8);
    // Round two reruns at most three starts.
    let planned = candidates.len() + 3;
    let mut scored = trials.run(1, &candidates, steps, planned, backend, pool)?;
    scored.sort_by(|a, b| a.probe_mse.total_cmp(&b.probe_mse));
    let ranked: Vec<[f64; 3]> = scored.iter().map(|t| t.start).collect();
    let finalists = finalists(&ranked);
    let planned = candidates.len() + finalists.len();
    let mut finals = trials.run(2, &finalists, steps * 3, planned, backend, pool)?;
    finals.sort_by(|a, b| a.probe_mse.total_cmp(&b.probe_mse));
    // Past the deadline the finals may not have run; the best first-round trial stands in. With
    // no trial finished, the first candidate does: the likeliest start (the frames' own axis at
    // the first size), or no sweep where the frames gave no axis.
    let best = finals.first().or(scored.first());
    let untried = if axis.is_some() { candidates[0] } else { [0.0; 3] };
    let start = best.map(|t| t.learned).unwrap_or((untried, base.cameras.closest_tau));
    Ok(SearchOutcome { start, stopped: trials.stopped, trials: trials.records, axis })
}

/// Starts whose rotation vectors lie closer than this are one start: with `search_axes = "both"`
/// the estimated axis and a fixed one can coincide (0.01-0.9° apart at 30° on three of the 11
/// Mitsuba passes), and a first-round trial moves its start by 1-4° anyway.
const SAME_START_DEG: f64 = 3.0;

/// Round two's starts from round one's, best first: the best start, its mirror image (unless it is
/// the no-sweep start) and the runner-up of round one, unless the runner-up is the best start again
/// under another name (`SAME_START_DEG`): rerunning it would tell nothing and cost a third of the
/// finals.
fn finalists(ranked: &[[f64; 3]]) -> Vec<[f64; 3]> {
    let mirror = |a: [f64; 3]| [-a[0], -a[1], a[2]];
    let same = |a: &[f64; 3], b: &[f64; 3]| {
        let d = a.iter().zip(b).map(|(x, y)| (x - y).powi(2)).sum::<f64>().sqrt();
        d.to_degrees() < SAME_START_DEG
    };
    let mut out: Vec<[f64; 3]> = Vec::new();
    if let Some(&best) = ranked.first() {
        out.push(best);
        if best != [0.0; 3] {
            out.push(mirror(best));
        }
    }
    if let Some(other) = ranked.iter().skip(1).find(|a| !out.contains(a)) {
        if !out.iter().any(|f| same(f, other)) {
            out.push(*other);
        }
    }
    out
}

/// The sweep axis of the `training` frames (time order) as `axis::estimate_sweep_axis` gives it,
/// logged and timed for the report; `None` (and a warning) when the frames give none.
fn frame_axis(
    targets: &PreparedFrames,
    training: &[usize],
    clock: &dyn crate::clock::Clock,
    pool: &rayon::ThreadPool,
) -> Option<SearchAxisRecord> {
    let t0 = clock.now_s();
    let frames: Vec<&[f32]> = training.iter().map(|&f| targets.pixels[f].as_slice()).collect();
    let valid: Vec<&[bool]> = training.iter().map(|&f| targets.valid[f].as_slice()).collect();
    let Some(e) = pool.install(|| estimate_sweep_axis(&frames, &valid, targets.width, targets.height)) else {
        tracing::warn!("the frames give no sweep axis; the search tries four fixed axes");
        return None;
    };
    let record = SearchAxisRecord {
        angle_deg: e.angle_rad.to_degrees(),
        contrast: e.contrast,
        frame_pairs: e.pairs,
        seconds: clock.now_s() - t0,
    };
    tracing::info!(
        angle_deg = record.angle_deg,
        contrast = record.contrast,
        pairs = record.frame_pairs,
        seconds = record.seconds,
        "sweep axis estimated from the frames"
    );
    Some(record)
}

/// What the search answers to: when it must stop starting trials, the run's origin its trials'
/// times are counted from, and the caller's progress callback, which may stop it.
pub(super) struct SearchControl<'c> {
    pub deadline: Deadline<'c>,
    pub start_s: f64,
    pub progress: &'c mut dyn FnMut(&Progress) -> Control,
}

/// What the search found and did.
pub(super) struct SearchOutcome {
    /// The chosen shared sweep and τ_c (no sweep when nothing ran).
    pub start: ([f64; 3], f64),
    /// Every trial in the order it ran.
    pub trials: Vec<SearchTrial>,
    /// The axis estimated from the frames, when the search used one.
    pub axis: Option<SearchAxisRecord>,
    /// The caller stopped it: `start` is then no finished choice.
    pub stopped: bool,
}

/// What every sweep trial shares: the input with the probes held out, and the probes' targets;
/// what the search answers to, and what the trials so far recorded.
struct SweepTrials<'a, 'c> {
    input: &'a TrainInput,
    cfg: &'a TrainConfig,
    base: &'a Model,
    probes: &'a [usize],
    targets: &'a PreparedFrames,
    /// Its deadline is a share of the run's time budget: later trials are skipped.
    control: SearchControl<'c>,
    records: Vec<SearchTrial>,
    /// The caller answered `Control::Stop`: no further trial starts.
    stopped: bool,
    /// The share is spent: a trial was cut at it (`ends_past`), or the next one would have ended
    /// past it. No further trial starts.
    cut: bool,
    /// Seconds per step of the last finished trial, scoring included: what the next trial's
    /// length is predicted from.
    pace_s_per_step: Option<f64>,
}

/// Steps a trial runs before its end is projected from its pace.
const PACE_STEPS: u64 = 20;

/// Whether the trial that began at `started_s` and reports `p` would, at its pace so far, end
/// after `deadline_s` (both on the run's clock). Such a trial is cut at once instead of running on
/// into the real run's share: under `time_budget_s = 6` a trial of 4–6 s used to leave the real
/// run 1–148 steps on `b30`.
fn ends_past(started_s: f64, p: &Progress, deadline_s: f64) -> bool {
    if p.step < PACE_STEPS || p.step >= p.max_steps {
        return false;
    }
    let per_step = (p.wall_s - started_s) / p.step as f64;
    started_s + per_step * p.max_steps as f64 > deadline_s
}

/// One short training from a sweep start: where it began, how well it predicts the probe frames
/// (mean MSE, infinite when not finite), and the sweep and τ_c it learned.
#[derive(Clone, Copy, Debug)]
struct Trial {
    start: [f64; 3],
    probe_mse: f64,
    learned: ([f64; 3], f64),
}

impl SweepTrials<'_, '_> {
    /// Short trainings of round `round` from each start, in order, until the deadline or the
    /// caller's stop; `planned` is the whole search's trial count, for the progress report.
    fn run(
        &mut self,
        round: u8,
        starts: &[[f64; 3]],
        steps: u64,
        planned: usize,
        backend: Backend,
        pool: &rayon::ThreadPool,
    ) -> Result<Vec<Trial>, TrainError> {
        if self.stopped || self.cut {
            return Ok(Vec::new());
        }
        let cfg = self.cfg;
        let trial_cfg = trial_config(cfg, steps);
        // Every trial trains the same frames with the same pixel split: one setup serves them all.
        let setup = setup(self.input, &trial_cfg)?;
        let mut out = Vec::with_capacity(starts.len());
        let (deadline, origin) = (self.control.deadline, self.control.start_s);
        let clock = deadline.clock;
        // The share's end on the run's clock, which the trials report on.
        let share_end_s = deadline.at_s - origin;
        for &a in starts {
            // No trial starts past the share, nor one that the last finished trial's pace says
            // would end past it (before any has finished, the share's end alone decides).
            if deadline.passed_after(self.pace_s_per_step.unwrap_or(0.0) * steps as f64) {
                tracing::warn!(
                    tried = out.len(),
                    skipped = starts.len() - out.len(),
                    "sweep search stopped: the next trial would end past its share of the time budget"
                );
                self.cut = true;
                break;
            }
            let mut m = self.base.clone();
            m.cameras.sweep = a;
            m.config = trial_cfg.clone();
            let stage = SearchStage { round, trial: self.records.len(), planned, start_deg: a.map(f64::to_degrees) };
            let started_s = clock.now_s() - origin;
            let progress = &mut *self.control.progress;
            let mut cut = false;
            let run = Run::new(self.input, &trial_cfg, &setup, m, backend, pool)?.train(
                &mut |p| {
                    if ends_past(started_s, p, share_end_s) {
                        cut = true;
                        return Control::Stop;
                    }
                    progress(&Progress { checkpoint: None, search: Some(stage), ..*p })
                },
                clock,
                origin,
            )?;
            let learned = run.model.cameras.sweep;
            let mut record = SearchTrial {
                round,
                start_deg: stage.start_deg,
                steps: run.model.optim.step,
                probe_psnr: None,
                learned_deg: learned.map(f64::to_degrees),
                started_s,
                ended_s: clock.now_s() - origin,
                curve: run.curve,
            };
            if cut {
                // The later trials of this round are as long, and the next round's longer.
                tracing::warn!(
                    trial = stage.trial,
                    steps = record.steps,
                    "sweep search trial cut: it would end past the search's share of the time budget"
                );
                self.records.push(record);
                self.cut = true;
                break;
            }
            if run.stop_reason == StopReason::Caller {
                tracing::info!(trial = stage.trial, "pose search stopped by the caller");
                self.stopped = true;
                self.records.push(record);
                break;
            }
            let (cfg, probes, targets) = (self.cfg, self.probes, self.targets);
            let mse = pool.install(|| probe_mse(cfg, probes, targets, &run.model));
            record.probe_psnr = Some(psnr_from_mse(mse)).filter(|v| v.is_finite());
            record.ended_s = clock.now_s() - origin;
            self.pace_s_per_step = Some((record.ended_s - record.started_s) / steps.max(1) as f64);
            self.records.push(record);
            tracing::info!(
                steps,
                start_deg = ?a.map(f64::to_degrees),
                probe_psnr = psnr_from_mse(mse),
                learned_deg = ?learned.map(f64::to_degrees),
                "sweep start trial"
            );
            out.push(Trial {
                start: a,
                probe_mse: if mse.is_finite() { mse } else { f64::INFINITY },
                learned: (learned, run.model.cameras.closest_tau),
            });
        }
        Ok(out)
    }
}

/// Mean over probes of the MSE of the render from the pose the neighbours imply, after the
/// least-squares gain and offset (a probe's own appearance was never learned), each probe's
/// MSE weighted as training weighs its frame (`frame_loss_terms`): under the per-frame loss a
/// dim probe counts as much as one at the glint.
fn probe_mse(cfg: &TrainConfig, probes: &[usize], targets: &PreparedFrames, model: &Model) -> f64 {
    let (w, h) = (targets.width, targets.height);
    let (weight, _) = frame_loss_terms(targets, cfg);
    let mut total = 0.0;
    for &p in probes {
        let cam = init_heldout_camera(model, p);
        let view = render_view(model, &cam, w, h);
        let pairs: Vec<(f64, f64)> = view
            .intensity
            .iter()
            .zip(&targets.pixels[p])
            .zip(&targets.valid[p])
            .filter(|(_, &ok)| ok)
            .map(|((&r, &t), _)| (r as f64, t as f64))
            .collect();
        total += match cfg.search_score {
            SearchScore::Photometric => weight[p] as f64 * affine_fit_mse(&pairs),
            SearchScore::Silhouette => {
                // The probe's object mask: what stands well above its sky (a twentieth of its
                // own peak, and 5 noise σ), against the render's opacity.
                let thr = (0.05 * targets.frame_peak[p]).max(5.0 * targets.frame_noise[p]) as f32;
                let (mut se, mut n) = (0.0f64, 0usize);
                for ((&a, &t), &ok) in view.alpha.iter().zip(&targets.pixels[p]).zip(&targets.valid[p]) {
                    if ok {
                        let m = if t > thr { 1.0 } else { 0.0 };
                        se += (a as f64 - m).powi(2);
                        n += 1;
                    }
                }
                se / n.max(1) as f64
            }
        };
    }
    total / probes.len() as f64
}

/// Share of `time_budget_s` the sweep search may use before it stops starting trials, so the real
/// run keeps the rest. Before it existed, under a 60 s budget the search took 45–60 s and the real
/// run got between 1396 steps and one, with the machine's load. At the default 170 s budget the
/// reference pass's search (about 65 s) is untouched.
pub(super) const SEARCH_BUDGET_SHARE: f64 = 0.5;

/// The configuration of one sweep-search trial of `steps` steps, derived from the run's own.
fn trial_config(cfg: &TrainConfig, steps: u64) -> TrainConfig {
    // Half the final grid resolution, at most 48, and half the rays: a trial has only to tell
    // basins apart. A finer trial grid fits the wrong one too well: with a 128 final grid, trials at
    // 64 chose a basin 4.4° off on three seeds of the reference pass (flyby, [15, 30, 60]), at 48
    // the right one (0.40–0.46°).
    // The occupancy warm-up is stretched to at least 60 steps: at the 5 % default, a 150-step
    // trial refreshed its occupancy after 7 steps, found no cell occupied yet and culled every
    // sample for good, so all first-round trials rendered nothing and tied (measured on the wide
    // pass: every one scored 22.247 dB and the first three candidates went through).
    // `refresh_occupancy` itself now keeps every cell when it finds none; the stretch stays
    // because a refresh that early still cuts a barely formed field to a few cells (not re-measured
    // without it).
    let grid_resolution = (cfg.grid_resolution / 2).clamp(16, 48);
    TrainConfig {
        max_steps: steps,
        camera_warmup: 0.5,
        occupancy_warmup: cfg.occupancy_warmup.max(60.0 / steps as f64).min(0.5),
        grid_resolution,
        // The run's samples per grid cell: the sample step follows the trial's coarser grid.
        samples_per_ray: (cfg.samples_per_ray * grid_resolution / cfg.grid_resolution.max(1)).max(16),
        rays_per_step: (cfg.rays_per_step / 2).max(256),
        sh_degree: cfg.sh_degree.min(cfg.search_sh_degree),
        // No smoothness priors in the trials: with the default tv_density on, the reference pass's
        // seed 2 chose a basin 3.7° off (seeds 1 and 3 unchanged).
        tv_density: 0.0,
        tv_radiance: 0.0,
        // No silhouette prior in the trials either: it takes every pixel near the sky level for
        // empty space, and a conductor wing outside its glint is that dark, so the prior carved
        // the wing out of the dark frames and no pose fitted the glint frames with it. On `b30`
        // the first-round probe PSNRs rose from 23–27 dB to 30–32 dB without it, and the true
        // axis led that round. The real run keeps the prior: without it there, floaters in the
        // sky cost SSIM (b30: 0.921 against 0.988).
        background_alpha_weight: 0.0,
        opacity_prior_weight: cfg.search_opacity_prior_weight,
        // See `search_occupancy_threshold` for what the trials' fog costs.
        occupancy_threshold: cfg.search_occupancy_threshold.unwrap_or(cfg.occupancy_threshold),
        val_every: 0,
        checkpoint_every: 0,
        // `sweep_search_deg` stays as it is: it marks the trial's start as informed, so the
        // warm-up above and the slower residuals apply (with it cleared, as it once was, a trial
        // never froze its rotations). A trial resumes from its start model, so it never searches.
        registration: Registration::Joint,
        time_budget_s: f64::INFINITY,
        inject_nan_at_step: None,
        ..cfg.clone()
    }
}

/// MSE of t ≈ g·r + c with g, c chosen by least squares.
fn affine_fit_mse(pairs: &[(f64, f64)]) -> f64 {
    let n = pairs.len() as f64;
    if pairs.is_empty() {
        return f64::INFINITY;
    }
    let (sr, st) = pairs.iter().fold((0.0, 0.0), |(a, b), &(r, t)| (a + r, b + t));
    let (mr, mt) = (sr / n, st / n);
    let (srr, srt) =
        pairs.iter().fold((0.0, 0.0), |(a, b), &(r, t)| (a + (r - mr) * (r - mr), b + (r - mr) * (t - mt)));
    let g = if srr > 1e-20 { srt / srr } else { 0.0 };
    pairs.iter().map(|&(r, t)| (t - mt - g * (r - mr)).powi(2)).sum::<f64>() / n
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::train::camera::CameraKind;
    use crate::train::model::CameraSet;
    use crate::train::run::{camera_lrs, start_is_informed};

    #[test]
    fn round_two_reruns_the_best_its_mirror_and_a_runner_up_that_is_another_start() {
        let d = |x: f64, y: f64| [x.to_radians(), y.to_radians(), 0.0];
        // The runner-up is another axis: three finals.
        assert_eq!(
            finalists(&[d(30.0, 0.0), d(21.2, 21.2), d(0.0, 30.0)]),
            vec![d(30.0, 0.0), d(-30.0, 0.0), d(21.2, 21.2)]
        );
        // The estimate's 30° start and the fixed 0° axis's, 0.1° apart: the runner-up is the best
        // again, so two finals (the diagonal third in round one is not promoted in its place).
        let est = d(29.99995, 0.05);
        assert_eq!(finalists(&[est, d(30.0, 0.0), d(21.2, 21.2)]), vec![est, [-est[0], -est[1], 0.0]]);
        // 5° apart is another start.
        assert_eq!(finalists(&[d(30.0, 0.0), d(29.6, 5.2)]).len(), 3);
        // The no-sweep start has no mirror; the runner-up is its one rival.
        assert_eq!(finalists(&[[0.0; 3], d(-21.2, 21.2)]), vec![[0.0; 3], d(-21.2, 21.2)]);
        // The runner-up that is the best's mirror is already a finalist: the next one is taken.
        assert_eq!(
            finalists(&[d(30.0, 0.0), d(-30.0, 0.0), d(90.0, 0.0)]),
            vec![d(30.0, 0.0), d(-30.0, 0.0), d(90.0, 0.0)]
        );
        assert!(finalists(&[]).is_empty());
    }

    #[test]
    fn the_trials_take_the_search_occupancy_threshold_or_else_the_runs() {
        let run = TrainConfig { occupancy_threshold: 0.003, ..TrainConfig::default() };
        assert_eq!(trial_config(&run, 450).occupancy_threshold, 0.003);
        let set = TrainConfig { search_occupancy_threshold: Some(0.01), ..run };
        assert_eq!(trial_config(&set, 450).occupancy_threshold, 0.01);
        assert_eq!(set.occupancy_threshold, 0.003, "the run keeps its own");
    }

    #[test]
    fn sweep_search_trials_freeze_their_rotations_during_the_warm_up() {
        let cfg = TrainConfig { sweep_search_deg: vec![30.0], ..TrainConfig::default() };
        let trial = trial_config(&cfg, 450);
        let input = TrainInput {
            frames: Vec::new(),
            heldout: Vec::new(),
            times: Vec::new(),
            fov_deg: None,
            pose_prior: None,
            range_prior: None,
        };
        // The trial's start is a searched one, so the warm-up applies (it once did not).
        let informed = start_is_informed(&input, &trial);
        assert!(informed);
        let n = 4;
        let cams = CameraSet::identity(CameraKind::Orthographic, n, vec![0.0, 0.3, 0.6, 1.0], 64);
        let frozen = camera_lrs(&trial, &cams, n, 1.0, 0.25, informed, false);
        assert!((0..n).all(|f| frozen[f * 6..f * 6 + 3].iter().all(|&v| v == 0.0)));
        assert!(frozen[n * 6..n * 6 + 3].iter().all(|&v| v == 0.0), "the shared sweep moved during the warm-up");
        let free = camera_lrs(&trial, &cams, n, 1.0, 0.75, informed, false);
        assert_eq!(free[0], trial.lr_camera * trial.residual_lr_factor);
        assert_eq!(free[n * 6], trial.lr_camera);
    }
}
