//! A training run end to end: check the configuration, open the thread pool, prepare the frames
//! (`setup`), decide where the run starts (a resumed checkpoint, or a fresh model from the pose
//! prior or from the sweep search) and hand that start to a `Run`. The dependency order of the
//! training modules reads leaves (frames, occupancy, priors, registration) → setup → run → search
//! → trainer.

use super::backend::{flush_denormals, Backend, DenormalGuard};
use super::model::Model;
use super::run::Run;
use super::search::{search_sweep, SearchControl, SEARCH_BUDGET_SHARE};
use super::setup::{new_model, setup};
use super::{Control, Progress, StopReason, TrainConfig, TrainError, TrainInput, TrainOutcome};
use crate::clock::{Clock, Deadline};

/// The run's rayon pool, with denormals flushed on every worker.
pub(crate) fn build_pool(threads: usize) -> Result<rayon::ThreadPool, TrainError> {
    rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .start_handler(|_| flush_denormals())
        .build()
        .map_err(|e| TrainError::ThreadPool(e.to_string()))
}

/// Train `input` under `cfg` from `resume` or from a fresh start, reading time from `clock`.
pub(crate) fn run(
    input: &TrainInput,
    cfg: &TrainConfig,
    resume: Option<Model>,
    progress: &mut dyn FnMut(&Progress) -> Control,
    backend: Backend,
    clock: &dyn Clock,
) -> Result<TrainOutcome, TrainError> {
    cfg.validate()?;
    let pool = build_pool(cfg.threads)?;
    // The loop itself runs on the caller's thread (the progress callback need not be Send); only
    // the per-ray work goes to the pool. Denormals are flushed here too, and restored on return.
    let _ftz = DenormalGuard::new();
    let start_s = clock.now_s();
    let s = setup(input, cfg)?;
    let kind = cfg.camera_kind(input.fov_deg);
    let n_frames = input.frames.len();
    let mut search = Vec::new();
    let mut search_axis = None;
    let model = match resume {
        Some(m) => {
            if m.field.kind() != cfg.field || m.cameras.kind != kind {
                return Err(TrainError::Resume("checkpoint has a different field or camera model".into()));
            }
            if m.width != s.prep.width || m.height != s.prep.height || m.cameras.n_frames() != n_frames {
                return Err(TrainError::Resume(format!(
                    "checkpoint is {}×{} with {} frames, input is {}×{} with {n_frames}",
                    m.width,
                    m.height,
                    m.cameras.n_frames(),
                    s.prep.width,
                    s.prep.height
                )));
            }
            m
        }
        None => {
            let mut m = new_model(cfg, kind, &s, input);
            if cfg.searches_sweep() && input.pose_prior.is_none() {
                let deadline = Deadline { clock, at_s: start_s + cfg.time_budget_s * SEARCH_BUDGET_SHARE };
                let control = SearchControl { deadline, start_s, progress: &mut *progress };
                let found = search_sweep(input, cfg, &m, &s.time_order, control, backend, &pool)?;
                search = found.trials;
                search_axis = found.axis;
                if found.stopped {
                    // The fresh model, untrained: the caller must not keep it as a checkpoint.
                    return Ok(TrainOutcome {
                        curve: Vec::new(),
                        search,
                        search_axis,
                        stop_reason: StopReason::Caller,
                        rollbacks: 0,
                        mean_samples_per_ray: 0.0,
                        wall_s: clock.now_s() - start_s,
                        backend: backend.name().to_string(),
                        model: m,
                    });
                }
                (m.cameras.sweep, m.cameras.closest_tau) = found.start;
            }
            m
        }
    };
    let mut outcome = Run::new(input, cfg, &s, model, backend, &pool)?.train(progress, clock, start_s)?;
    outcome.search = search;
    outcome.search_axis = search_axis;
    Ok(outcome)
}
