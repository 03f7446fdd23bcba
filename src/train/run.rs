//! One training run from a given model (fresh, searched or resumed) as the steps of a `Run`: grow
//! the grid (coarse to fine), register frames (sequential registration), sample the step's rays,
//! take the step (forward and backward through the `Session`, gradients merged in chunk order,
//! priors, clipping, NaN rollback, Adam), refresh the occupancy, validate, and hand progress and
//! checkpoints to the caller. The sweep search's trials are `Run`s too. This module owns no
//! numerics beyond sums of gradients: the per-ray math is the backend's.

use super::adam::{clip_norm_f32, clip_norm_f64, AdamParams, AdamState};
use super::backend::Backend;
use super::camera::{Camera, CameraKind};
use super::composite::apply_appearance;
use super::cpu::{MarchParams, RayTask};
use super::encoding::c2f_weights;
use super::field::grid::GridGradRecord;
use super::field::Field;
use super::frames::PreparedFrames;
use super::gpu::FieldStep;
use super::model::{CameraSet, Model};
use super::occupancy::{occupancy_res, refresh_occupancy, Occupancy};
use super::priors::{appearance_prior, flyby_scale_prior, pose_anchor_prior, prior_anchor, smoothness_prior};
use super::registration::{register_frame, RegistrationSchedule};
use super::rng::{mix, Rng};
use super::session::{FieldGrad, Session};
use super::setup::{grid_res_at, sample_step, Setup};
use super::{
    Control, CurvePoint, PoseInit, PoseMode, Progress, Registration, StopReason, TrainConfig, TrainError, TrainInput,
    TrainOutcome,
};
use crate::clock::Clock;

/// Learning rate of each grid channel: the field's for density and radiance, and for the view
/// coefficients `view_lr_factor` times it once training is past `view_start` (0 before: the view
/// dependence waits for the geometry, or each frame's own residuals become a view lobe).
pub(super) fn grid_channel_lrs(cfg: &TrainConfig, channels: usize, lr_field: f64, p: f64) -> Vec<f64> {
    let view = if p >= cfg.view_start { lr_field * cfg.view_lr_factor } else { 0.0 };
    (0..channels).map(|c| if c < 2 { lr_field } else { view }).collect()
}

/// Whether the cameras start somewhere worth keeping (a pose prior or a searched sweep): only then
/// do the camera warm-up and the slower residuals apply. From the identity there is nothing to
/// keep, and freezing it only delays the poses (measured: −0.6 dB held-out on the reference pass).
pub(super) fn start_is_informed(input: &TrainInput, cfg: &TrainConfig) -> bool {
    input.pose_prior.is_some() || cfg.searches_sweep()
}

/// The learning-rate vector of the camera optimiser: cameras, sweep, focal, τ_c, then appearance.
/// Rotations (per frame and shared) are frozen when `poses = "fixed"`, and during the camera
/// warm-up (training progress `p` below `camera_warmup`) of an informed start.
pub(super) fn camera_lrs(
    cfg: &TrainConfig,
    cams: &CameraSet,
    n_frames: usize,
    factor: f64,
    p: f64,
    informed: bool,
    has_prior: bool,
) -> Vec<f64> {
    let mut lr = vec![cfg.lr_camera * factor; cams.n_params()];
    let n = cams.per_frame.len();
    let rotations_frozen = cfg.poses == PoseMode::Fixed || (informed && p < cfg.camera_warmup);
    let residual_factor = if informed { cfg.residual_lr_factor } else { 1.0 };
    // With a pose prior the path is known: a learned shared sweep on top would only let the whole
    // pass turn less together (the drift the warm-up guards against), so it stays at zero.
    if cfg.pose_init == PoseInit::Identity || rotations_frozen || has_prior {
        for v in &mut lr[n * 6..n * 6 + 3] {
            *v = 0.0;
        }
    }
    if !cams.flyby || rotations_frozen || has_prior {
        lr[n * 6 + 4] = 0.0;
    }
    let residual_lr = if rotations_frozen { 0.0 } else { cfg.lr_camera * factor * residual_factor };
    for f in 0..n {
        lr[f * 6..f * 6 + 3].iter_mut().for_each(|v| *v = residual_lr);
    }
    if cams.kind == CameraKind::Orthographic {
        lr[n * 6 + 3] = 0.0;
    }
    lr.extend(std::iter::repeat_n(cfg.lr_appearance * factor, 2 * n_frames));
    lr
}

/// The marching settings at training progress `p` (the sample step of the field's current
/// resolution, the MLP's encoding window) with the run's per-frame loss terms.
pub(super) fn march_params(cfg: &TrainConfig, s: &Setup, model: &Model, p: f64, camera_grads: bool) -> MarchParams {
    let (step, c2f) = match &model.field {
        Field::Grid(g) => (sample_step(cfg, Some(g.res)), Vec::new()),
        Field::Mlp(m) => (sample_step(cfg, None), c2f_weights(m.spec.pos_freqs, p, cfg.c2f_start, cfg.c2f_end)),
    };
    MarchParams {
        step,
        t_min: cfg.early_termination,
        width: model.width,
        height: model.height,
        c2f,
        camera_grads,
        field_grads: true,
        bg_alpha_weight: cfg.background_alpha_weight as f32,
        opacity_weight: cfg.opacity_prior_weight as f32,
        bg_threshold: cfg.background_threshold as f32,
        frame_weight: s.frame_weight.clone(),
        sky_below: s.sky_below.clone(),
    }
}

/// Mean squared error of the model on a pixel list (appearance applied, each residual weighted as
/// in training), rendered without jitter.
fn pixel_mse(
    model: &Model,
    prep: &PreparedFrames,
    px: &[(u32, u32)],
    mp: &MarchParams,
    session: &mut Session,
) -> Result<f64, TrainError> {
    if px.is_empty() {
        return Ok(f64::NAN);
    }
    let w = prep.width as u32;
    let tasks: Vec<RayTask> =
        px.iter().map(|&(f, p)| RayTask { frame: f, u: p % w, v: p / w, target: 0.0, jitter: 0.5 }).collect();
    let cams: Vec<Camera> = (0..model.cameras.n_frames()).map(|i| model.camera(i)).collect();
    let comps = session.render_rays(model, &cams, &tasks, mp)?;
    let mut se = 0.0;
    for (t, c) in tasks.iter().zip(&comps) {
        let a = model.appearance[t.frame as usize];
        let pred = apply_appearance(c.intensity, a.log_gain as f32, a.offset as f32);
        let target = prep.pixels[t.frame as usize][(t.v * w + t.u) as usize];
        se += mp.loss_weight(t.frame as usize) as f64 * ((pred - target) as f64).powi(2);
    }
    Ok(se / px.len() as f64)
}

/// PSNR in dB of a mean squared error on the normalised scale (peak 1).
pub(super) fn psnr_from_mse(mse: f64) -> f64 {
    -10.0 * mse.max(1e-20).log10()
}

/// Steps between in-memory snapshots that a NaN rolls back to.
const SNAPSHOT_EVERY: u64 = 50;

/// How one step ended.
enum StepEnd {
    /// The step was taken; its data loss.
    Taken(f64),
    /// A non-finite loss or gradient: the run went back to its last snapshot instead.
    RolledBack,
}

/// One training run in progress: the model and what the loop keeps between its steps.
pub(super) struct Run<'a, 'p> {
    input: &'a TrainInput,
    cfg: &'a TrainConfig,
    s: &'a Setup,
    session: Session<'p>,
    model: Model,
    /// The last good state a non-finite step rolls back to.
    snapshot: Model,
    fgrad: FieldGrad,
    hp: AdamParams,
    informed_start: bool,
    /// The pose prior's per-frame residuals, when there is one.
    anchor: Option<Vec<[f64; 3]>>,
    schedule: Option<RegistrationSchedule>,
    /// Under sequential registration: the registered positions of `Setup::time_order`, per frame
    /// whether it is registered, and the training pixels of the registered frames.
    active_range: std::ops::Range<usize>,
    is_active: Vec<bool>,
    active_px: Vec<(u32, u32)>,
    injected: bool,
    total_samples: u64,
    total_rays: u64,
}

impl<'a, 'p> Run<'a, 'p> {
    /// A run of `cfg` from `model` (fresh, searched or resumed) on the frames of `s`.
    pub(super) fn new(
        input: &'a TrainInput,
        cfg: &'a TrainConfig,
        s: &'a Setup,
        mut model: Model,
        backend: Backend,
        pool: &'p rayon::ThreadPool,
    ) -> Result<Run<'a, 'p>, TrainError> {
        // The runtime settings (budgets, threads, hooks) come from the caller; the model keeps its
        // own record of what it was trained with.
        model.config = cfg.clone();
        let n_frames = input.frames.len();
        let anchor = prior_anchor(input, &model.cameras, s.reference_frame());
        // A pose prior already places every frame; registering them one by one would only discard it.
        let schedule = (cfg.registration == Registration::Sequential && input.pose_prior.is_none()).then(|| {
            let end_step = (cfg.registration_end * cfg.max_steps as f64).round() as u64;
            RegistrationSchedule::new(s.time_order.len(), cfg.registration_seed_frames, end_step)
        });
        let session = Session::open(backend, &model, pool)?;
        Ok(Run {
            input,
            cfg,
            s,
            fgrad: FieldGrad::for_field(&model.field),
            snapshot: model.clone(),
            session,
            model,
            hp: AdamParams::default(),
            informed_start: start_is_informed(input, cfg),
            anchor,
            schedule,
            active_range: usize::MAX..usize::MAX,
            is_active: vec![true; n_frames],
            active_px: Vec::new(),
            injected: false,
            total_samples: 0,
            total_rays: 0,
        })
    }

    /// Train until `max_steps`, early stopping, the time budget on `clock` counted from
    /// `start_s` (the run's start, before any search), or the caller's stop. `progress` is called
    /// after every step.
    pub(super) fn train(
        mut self,
        progress: &mut dyn FnMut(&Progress) -> Control,
        clock: &dyn Clock,
        start_s: f64,
    ) -> Result<TrainOutcome, TrainError> {
        let cfg = self.cfg;
        let mut curve = Vec::new();
        let mut stop_reason = StopReason::MaxSteps;
        while self.model.optim.step < cfg.max_steps {
            let step = self.model.optim.step;
            let p = step as f64 / cfg.max_steps as f64;
            self.grow_grid(step, p)?;
            self.register(step);
            let tasks = self.sample_rays(step);
            let loss = match self.step(&tasks, p)? {
                StepEnd::Taken(loss) => loss,
                StepEnd::RolledBack => continue,
            };
            let step = self.model.optim.step;
            let p = step as f64 / cfg.max_steps as f64;
            if cfg.occupancy && p >= cfg.occupancy_start() && step.is_multiple_of(cfg.occupancy_every.max(1)) {
                let mp = march_params(cfg, self.s, &self.model, p, false);
                self.session.refresh_occupancy(&mut self.model, cfg.occupancy_threshold, &mp, mix(cfg.seed ^ step))?;
            }
            let (val_psnr, stop_early) = self.validate(step, p)?;
            let wall_s = clock.now_s() - start_s;
            curve.push(CurvePoint { step, wall_s, loss, val_psnr });
            if step.is_multiple_of(SNAPSHOT_EVERY) {
                self.session.snapshot();
                self.snapshot = self.model.clone();
            }
            let checkpoint_due = cfg.checkpoint_every > 0 && step.is_multiple_of(cfg.checkpoint_every);
            if checkpoint_due {
                self.session.sync_to_host(&mut self.model)?;
            }
            let checkpoint = checkpoint_due.then_some(&self.model);
            let ctl = progress(&Progress {
                step,
                max_steps: cfg.max_steps,
                wall_s,
                loss,
                val_psnr,
                checkpoint,
                search: None,
            });
            if ctl == Control::Stop {
                stop_reason = StopReason::Caller;
                break;
            }
            if stop_early {
                stop_reason = StopReason::EarlyStopping;
                break;
            }
            if wall_s >= cfg.time_budget_s {
                stop_reason = StopReason::TimeBudget;
                break;
            }
        }
        self.session.sync_to_host(&mut self.model)?;
        Ok(TrainOutcome {
            rollbacks: self.model.optim.n_rollbacks,
            backend: self.session.describe(),
            model: self.model,
            curve,
            search: Vec::new(),
            search_axis: None,
            stop_reason,
            mean_samples_per_ray: self.total_samples as f64 / self.total_rays.max(1) as f64,
            wall_s: clock.now_s() - start_s,
        })
    }

    /// Coarse-to-fine growth of the grid. The schedule is a function of the step, so a resumed
    /// run grows at the same steps.
    fn grow_grid(&mut self, step: u64, p: f64) -> Result<(), TrainError> {
        let cfg = self.cfg;
        let Field::Grid(g) = &self.model.field else { return Ok(()) };
        let want = grid_res_at(cfg, p);
        if g.res == want {
            return Ok(());
        }
        self.model.field = Field::Grid(self.session.grown_grid(g, want)?);
        self.model.optim.field = AdamState::new(self.model.field.n_params());
        self.fgrad = FieldGrad::for_field(&self.model.field);
        let mp = march_params(cfg, self.s, &self.model, p, false);
        self.model.occupancy = if p >= cfg.occupancy_start() {
            refresh_occupancy(&self.model.field, cfg.occupancy_threshold, mp.step, &mp.c2f, mix(cfg.seed ^ step))
        } else {
            Occupancy::full(occupancy_res(&self.model.field))
        };
        self.session.reload(&self.model)?;
        self.snapshot = self.model.clone();
        Ok(())
    }

    /// Under sequential registration, let the frames whose turn it is join. Frames joining now
    /// start from their registered neighbours (a resumed run finds the ones that joined before
    /// its step already in the checkpoint), inner ones first, in case a short schedule lets
    /// several join on one side at once.
    fn register(&mut self, step: u64) {
        let Some(sched) = &self.schedule else { return };
        let range = sched.active(step);
        if range == self.active_range {
            return;
        }
        let s = self.s;
        let earlier = (range.start..sched.seeds.start).rev().map(|pos| (pos, true));
        let later = (sched.seeds.end..range.end).map(|pos| (pos, false));
        for (pos, inner_is_later) in earlier.chain(later) {
            if sched.join_step[pos] == step && step > 0 {
                register_frame(&mut self.model, &s.time_order, &s.times, pos, inner_is_later);
            }
        }
        self.is_active = vec![false; self.input.frames.len()];
        for &f in &s.time_order[range.clone()] {
            self.is_active[f] = true;
        }
        let is_active = &self.is_active;
        self.active_px = s.train_px.iter().copied().filter(|&(f, _)| is_active[f as usize]).collect();
        tracing::debug!(step, first = range.start, end = range.end, "sequential registration");
        self.active_range = range;
    }

    /// The step's rays: `rays_per_step` pixels of the registered training frames, drawn from
    /// (seed, step), each with its sample-lattice jitter.
    fn sample_rays(&self, step: u64) -> Vec<RayTask> {
        let s = self.s;
        let ray_pool: &[(u32, u32)] = if self.schedule.is_some() { &self.active_px } else { &s.train_px };
        let mut rng = Rng::for_step(self.cfg.seed, step, 1);
        let w = s.prep.width as u32;
        (0..self.cfg.rays_per_step)
            .map(|_| {
                let (f, px) = ray_pool[rng.below(ray_pool.len())];
                RayTask {
                    frame: f,
                    u: px % w,
                    v: px / w,
                    target: s.prep.pixels[f as usize][px as usize],
                    jitter: rng.next_f32(),
                }
            })
            .collect()
    }

    /// One optimisation step on `tasks` at training progress `p`: forward and backward, the
    /// gradients merged in chunk order (the sum does not depend on scheduling), the priors,
    /// clipping, then Adam on the field and on the cameras and appearance. A non-finite loss or
    /// gradient rolls back instead.
    fn step(&mut self, tasks: &[RayTask], p: f64) -> Result<StepEnd, TrainError> {
        let (cfg, s, hp) = (self.cfg, self.s, self.hp);
        let step = self.model.optim.step;
        let n_frames = self.input.frames.len();
        let lr_factor = cfg.lr_final_fraction.powf(p) * self.model.optim.lr_scale;
        let mp = march_params(cfg, s, &self.model, p, true);
        let cams: Vec<Camera> = (0..n_frames).map(|i| self.model.camera(i)).collect();
        let adam_t = self.model.optim.field.t + 1;
        let rays = self.session.train_rays(&self.model, &cams, tasks, &mp, |channels| FieldStep {
            channel_lr: grid_channel_lrs(cfg, channels, cfg.lr_field_or_default() * lr_factor, p),
            adam_t,
            hp,
            max_norm: cfg.grad_clip,
            tv_density: cfg.tv_density as f32,
            tv_radiance: cfg.tv_radiance as f32,
        })?;

        let model = &mut self.model;
        let n_cam = model.optim.camera.m.len();
        let mut sq_err = 0.0;
        let mut cam_grad = vec![0.0f64; n_cam];
        let n_cam_params = model.cameras.n_params();
        for c in &rays.chunks {
            sq_err += c.sq_err;
            self.total_samples += c.n_samples;
            for r in &c.cam {
                let f = r.frame as usize;
                model.cameras.accumulate_grad(f, &r.grad, &mut cam_grad);
                cam_grad[n_cam_params + 2 * f] += r.d_log_gain;
                cam_grad[n_cam_params + 2 * f + 1] += r.d_offset;
            }
        }
        self.total_rays += tasks.len() as u64;
        match (&model.field, &mut self.fgrad) {
            (Field::Grid(g), FieldGrad::Grid(gg)) => {
                let records: Vec<&[GridGradRecord]> = rays.chunks.iter().map(|c| c.grid.as_slice()).collect();
                let tv = [cfg.tv_density as f32, cfg.tv_radiance as f32];
                self.session.pool().install(|| gg.accumulate(g, &records, step, tv));
            }
            (Field::Mlp(_), FieldGrad::Mlp(grad)) => {
                for c in &rays.chunks {
                    for (g, d) in grad.iter_mut().zip(&c.mlp_grad) {
                        *g += d;
                    }
                }
            }
            _ => unreachable!("the gradient buffer is made for the run's field"),
        }
        let mut loss = sq_err / tasks.len() as f64;
        // Frames not yet registered are outside every prior: their cameras wait, untouched, for
        // the neighbours they will start from.
        let (registered_order, registered): (&[usize], Vec<usize>) = match &self.schedule {
            Some(_) => (
                &s.time_order[self.active_range.clone()],
                s.training.iter().copied().filter(|&f| self.is_active[f]).collect(),
            ),
            None => (&s.time_order, s.training.clone()),
        };
        let prior = smoothness_prior(&model.cameras, registered_order, &s.times, cfg.smoothness_weight, &mut cam_grad)
            + flyby_scale_prior(&model.cameras, &registered, cfg.flyby_scale_weight, &mut cam_grad)
            + match &self.anchor {
                Some(a) => pose_anchor_prior(&model.cameras, a, &s.training, cfg.pose_prior_weight, &mut cam_grad),
                None => 0.0,
            };
        appearance_prior(&model.appearance, n_cam_params, &mut cam_grad);
        // Held-out frames' cameras and appearance are never moved by training, nor those of
        // frames not yet registered.
        for f in self.input.heldout.iter().copied().chain((0..n_frames).filter(|&f| !self.is_active[f])) {
            cam_grad[f * 6..f * 6 + 6].iter_mut().for_each(|g| *g = 0.0);
            cam_grad[n_cam_params + 2 * f] = 0.0;
            cam_grad[n_cam_params + 2 * f + 1] = 0.0;
        }
        if cfg.inject_nan_at_step == Some(step) && !self.injected {
            self.injected = true;
            loss = f64::NAN;
            self.fgrad.poison();
        }
        let field_norm = match (rays.device_field_norm, &mut self.fgrad) {
            (Some(norm), _) => norm,
            (None, FieldGrad::Grid(gg)) => self.session.pool().install(|| gg.norm()),
            (None, FieldGrad::Mlp(grad)) => clip_norm_f32(grad, None, cfg.grad_clip),
        };
        // The grid's clipping is folded into its Adam step (the MLP's is done above, in place).
        let clip_scale = if field_norm > cfg.grad_clip && field_norm.is_finite() {
            (cfg.grad_clip / field_norm) as f32
        } else {
            1.0
        };
        let cam_norm = clip_norm_f64(&mut cam_grad, cfg.grad_clip);
        if !(loss.is_finite() && field_norm.is_finite() && cam_norm.is_finite() && prior.is_finite()) {
            self.roll_back(step)?;
            return Ok(StepEnd::RolledBack);
        }
        let lr_field = cfg.lr_field_or_default() * lr_factor;
        self.session.apply_field_update(
            model,
            &hp,
            lr_field,
            |channels| grid_channel_lrs(cfg, channels, lr_field, p),
            &mut self.fgrad,
            clip_scale,
        );
        let has_prior = self.input.pose_prior.is_some();
        let lrs = camera_lrs(cfg, &model.cameras, n_frames, lr_factor, p, self.informed_start, has_prior);
        let mut flat = Vec::with_capacity(n_cam);
        model.cameras.pack(&mut flat);
        for a in &model.appearance {
            flat.push(a.log_gain);
            flat.push(a.offset);
        }
        model.optim.camera.step(&hp, &lrs, &mut flat, &cam_grad);
        model.cameras.unpack(&flat[..n_cam_params]);
        for (f, a) in model.appearance.iter_mut().enumerate() {
            a.log_gain = flat[n_cam_params + 2 * f].clamp(-5.0, 5.0);
            a.offset = flat[n_cam_params + 2 * f + 1];
        }
        model.optim.step += 1;
        Ok(StepEnd::Taken(loss))
    }

    /// Go back to the last good state with half the learning rate instead of publishing garbage.
    /// The snapshot's own step counter makes the schedule continue from there.
    fn roll_back(&mut self, step: u64) -> Result<(), TrainError> {
        let n_rollbacks = self.model.optim.n_rollbacks + 1;
        let lr_scale = self.model.optim.lr_scale * 0.5;
        if n_rollbacks > self.cfg.max_rollbacks {
            return Err(TrainError::Diverged(format!(
                "non-finite loss or gradient at step {step} after {} rollbacks",
                n_rollbacks - 1
            )));
        }
        self.model = self.snapshot.clone();
        self.session.restore_snapshot()?;
        self.model.optim.n_rollbacks = n_rollbacks;
        self.model.optim.lr_scale = lr_scale;
        self.fgrad = FieldGrad::for_field(&self.model.field);
        tracing::warn!(step, n_rollbacks, lr_scale, "non-finite gradient: rolled back to the last good state");
        Ok(())
    }

    /// Every `val_every` steps (and at the last): the validation pixels' PSNR, and whether early
    /// stopping ends the run (no relative improvement of `min_improvement` for `patience`
    /// evaluations once the coarse-to-fine schedule is through).
    fn validate(&mut self, step: u64, p: f64) -> Result<(Option<f64>, bool), TrainError> {
        let (cfg, s) = (self.cfg, self.s);
        if !(cfg.val_every > 0 && (step.is_multiple_of(cfg.val_every) || step == cfg.max_steps) && !s.val_px.is_empty())
        {
            return Ok((None, false));
        }
        let mp = march_params(cfg, s, &self.model, p, false);
        let mse = pixel_mse(&self.model, &s.prep, &s.val_px, &mp, &mut self.session)?;
        let optim = &mut self.model.optim;
        let mut stop_early = false;
        if mse < optim.best_val_mse * (1.0 - cfg.min_improvement) {
            optim.best_val_mse = mse;
            optim.evals_since_best = 0;
        } else if p >= cfg.c2f_end {
            optim.evals_since_best += 1;
            stop_early = optim.evals_since_best >= cfg.patience;
        }
        Ok((Some(psnr_from_mse(mse)), stop_early))
    }
}
