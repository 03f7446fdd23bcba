//! `satd train-pass --pass PASS_ID [--staging DIR] [--spec FILE]`: preprocess + train one pass into
//! a staging folder, and nothing else. This is what a Slurm batch job runs on a compute node
//! (`daemon.executor = "slurm"`); the daemon that submitted it publishes the folder.
//!
//! It reads the pass's frames from the daemon's job spec (`--spec`: the frame list as the catalog
//! had it at submission, so a compute node never opens SQLite over a network filesystem) or,
//! without one, from the catalog; then the frame files. It writes only inside the staging folder
//! (plus the pass's checkpoint under `<state_dir>/checkpoints`, so a retried or requeued job
//! resumes), and ends by writing `daemon::slurm::RESULT_FILE` there: the status, the frames hash
//! and configuration key it used, and the report the manifest needs. SIGTERM (Slurm's time limit, preemption, scancel) stops
//! training at the next step after a checkpoint. Exit codes: 0 ready to publish, 3 insufficient
//! data, 1 failed or stopped, 2 usage.
//!
//! This command deliberately does not publish, record job states in the catalog, or talk to
//! Slurm: the daemon owns all three, so a job killed at any moment leaves at most a staging
//! folder the daemon discards.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Instant;

use anyhow::anyhow;

use super::{load_config, Failure, Globals};
use crate::catalog::{Catalog, FrameRecord};
use crate::daemon::logging::init_logging;
use crate::daemon::scheduler::{self, ReportSummary};
use crate::daemon::slurm::{self, JobResult, ResultStatus, RESULT_FILE, RESULT_SCHEMA};
use crate::durable::write_bytes_atomically;
use crate::group::PassId;
use crate::pipeline::{self, Control, PassInput, PipelineError};
use crate::publish;

/// The pass to process, from the daemon's spec file or the catalog.
struct PassToTrain {
    target: String,
    inputs_hash: String,
    /// Published versions so far (only known from the catalog; used to name a default staging).
    version: u32,
    frames: Vec<FrameRecord>,
}

pub fn run(globals: &Globals, pass_id: &str, staging: Option<&Path>, spec: Option<&Path>) -> Result<(), Failure> {
    let id = PassId::parse(pass_id).map_err(Failure::usage)?;
    let config = load_config(globals)?;
    init_logging(&config.log);
    let pass = match spec {
        Some(path) => {
            let spec = slurm::read_spec(path).map_err(Failure::usage)?;
            if spec.pass_id != id.as_str() {
                return Err(Failure::usage(anyhow!(
                    "--spec {} is for pass {}, not {id}",
                    path.display(),
                    spec.pass_id
                )));
            }
            PassToTrain { target: spec.target, inputs_hash: spec.inputs_hash, version: 0, frames: spec.frames }
        }
        None => read_pass(&Catalog::open(&config.paths.state_dir).map_err(Failure::failed)?, &id)?,
    };
    let output_dir = &config.paths.output_dir;
    let staging = match staging {
        Some(dir) => prepare_staging(output_dir, &id, dir)?,
        None => {
            let next = pass.version.max(publish::highest_version_on_disk(output_dir, &id)) + 1;
            publish::create_staging(output_dir, &id, next).map_err(Failure::failed)?
        }
    };
    let pipeline = config.pipeline();
    let key = scheduler::pass_key(&pass.inputs_hash, &pipeline);
    let stop = Arc::new(AtomicBool::new(false));
    spawn_signal_watch(stop.clone());

    let started = Instant::now();
    let frames = scheduler::pass_frames_to_use(pass.frames, &pipeline, &id);
    let input = PassInput { pass_id: id.clone(), target: pass.target.clone(), frames };
    tracing::info!(pass_id = %id, staging = %staging.display(), n_frames = input.frames.len(), "train_pass_started");
    let mut stage = "";
    let result = pipeline::process_pass(&pipeline, &input, &staging, &mut |p| {
        if p.stage != stage {
            stage = p.stage;
            tracing::info!(pass_id = %id, stage, fraction = p.fraction, detail = %p.message, "stage_started");
        }
        if stop.load(Ordering::SeqCst) {
            Control::Stop
        } else {
            Control::Continue
        }
    });
    let (status, error, report) = match &result {
        Ok(report) => (ResultStatus::Ready, None, Some(ReportSummary::of(report))),
        Err(PipelineError::Insufficient(why)) => (ResultStatus::Insufficient, Some(why.clone()), None),
        Err(PipelineError::Interrupted) => {
            (ResultStatus::Interrupted, Some("stopped by SIGTERM after checkpointing".to_string()), None)
        }
        Err(e) => (ResultStatus::Failed, Some(e.to_string()), None),
    };
    let job_result = JobResult {
        schema: RESULT_SCHEMA,
        pass_id: id.to_string(),
        slurm_job_id: std::env::var("SLURM_JOB_ID").ok(),
        frames_hash: pass.inputs_hash.clone(),
        pass_key: key,
        status,
        error: error.clone(),
        report,
        wall_s: started.elapsed().as_secs_f64(),
    };
    write_result(&staging, &job_result).map_err(Failure::failed)?;
    tracing::info!(pass_id = %id, status = ?status, wall_s = job_result.wall_s, "train_pass_done");
    match status {
        ResultStatus::Ready => {
            println!("{id}: ready to publish in {} ({:.1} s)", staging.display(), job_result.wall_s);
            Ok(())
        }
        ResultStatus::Insufficient => {
            Err(Failure::bad_input(anyhow!("{id}: insufficient data: {}", error.unwrap_or_default())))
        }
        _ => Err(Failure::failed(anyhow!("{id}: {}", error.unwrap_or_default()))),
    }
}

/// The pass and its frames, read so that they belong together: the frames hash is read again
/// after the frames, and a pass regrouped in between is read once more.
fn read_pass(catalog: &Catalog, id: &PassId) -> Result<PassToTrain, Failure> {
    for _ in 0..3 {
        let pass = catalog
            .pass(id)
            .map_err(Failure::failed)?
            .ok_or_else(|| Failure::usage(anyhow!("no pass {id} in the catalog (see `satd status`)")))?;
        let frames = catalog.frames_of_pass(id).map_err(Failure::failed)?;
        let again = catalog.pass(id).map_err(Failure::failed)?;
        if again.is_some_and(|p| p.inputs_hash == pass.inputs_hash) {
            return Ok(PassToTrain {
                target: pass.target,
                inputs_hash: pass.inputs_hash,
                version: pass.version,
                frames,
            });
        }
    }
    Err(Failure::failed(anyhow!("pass {id} keeps changing while its frames are read; try again later")))
}

/// Checks that `dir` is a staging folder of this pass (a `.staging-*` folder directly inside its
/// pass folder: the only place this command may write) and empties it: a job Slurm requeued
/// starts again from its checkpoint, not from a half-written folder.
fn prepare_staging(output_dir: &Path, id: &PassId, dir: &Path) -> Result<PathBuf, Failure> {
    let pass_dir = publish::pass_dir(output_dir, id);
    let dir = std::path::absolute(dir).unwrap_or_else(|_| dir.to_path_buf());
    let pass_dir = std::path::absolute(&pass_dir).unwrap_or(pass_dir);
    let named = dir.file_name().is_some_and(|n| n.to_string_lossy().starts_with(publish::STAGING_PREFIX));
    if dir.parent() != Some(pass_dir.as_path()) || !named {
        return Err(Failure::usage(anyhow!(
            "--staging {}: must be a {}* folder directly inside {}",
            dir.display(),
            publish::STAGING_PREFIX,
            pass_dir.display()
        )));
    }
    publish::create_staging_at(&dir).map_err(Failure::failed)?;
    Ok(dir)
}

/// Writes the result atomically, so the daemon never reads half of it.
fn write_result(staging: &Path, result: &JobResult) -> anyhow::Result<()> {
    let bytes = serde_json::to_vec_pretty(result)?;
    write_bytes_atomically(&staging.join(RESULT_FILE), &bytes)?;
    Ok(())
}

/// SIGTERM and SIGINT set `stop`; the pipeline checkpoints and returns at its next report.
fn spawn_signal_watch(stop: Arc<AtomicBool>) {
    std::thread::spawn(move || {
        let Ok(rt) = tokio::runtime::Builder::new_current_thread().enable_all().build() else {
            return;
        };
        rt.block_on(async move {
            use tokio::signal::unix::{signal, SignalKind};
            let (Ok(mut term), Ok(mut int)) = (signal(SignalKind::terminate()), signal(SignalKind::interrupt())) else {
                return;
            };
            tokio::select! {
                _ = term.recv() => {}
                _ = int.recv() => {}
            }
            tracing::warn!("stop requested by signal; checkpointing");
            stop.store(true, Ordering::SeqCst);
        });
    });
}
