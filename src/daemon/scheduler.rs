//! Running one claimed job to its end, and the rules around it: leases, the unchanged-pass key,
//! retries with back-off, crash recovery of a publication the catalog did not record.
//!
//! [`run_job`] is what a worker thread does with a job the daemon (or `satd reprocess`) claimed:
//! it opens its own catalog connection, checks the pass did not change since the job was queued,
//! skips passes whose inputs and configuration match their latest published version, runs
//! [`pipeline::process_pass`] into a staging folder while a heartbeat thread renews the lease,
//! publishes, and records the outcome in the catalog. Every outcome is a value ([`Outcome`]); no
//! error in one pass escapes to stop the others.
//!
//! Crash safety rests on three facts: a `v<N>` folder is only ever complete (see `publish`); the
//! next version number is above both the catalog's count and every folder on disk; and a job whose
//! latest version already carries its key is *recorded*, not run again. So whatever moment a
//! `kill -9` hits, the restarted job either resumes (pipeline checkpoint) or notices the version
//! it already published, and nothing is published twice.
//!
//! This module deliberately does not decide when a pass is ready or how many jobs run at once
//! (the daemon's loop does), and holds no state between jobs.

use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use sha2::{Digest, Sha256};

use serde::{Deserialize, Serialize};

use crate::catalog::{hex, Catalog, CatalogError, FrameRecord, JobRow, JobState, PassRow, PassStatus};
use crate::config::{Config, DaemonConfig};
use crate::group::PassId;
use crate::pipeline::{self, Control, PassInput, PassReport, PipelineConfig, PipelineError};
use crate::publish::{self, Manifest, ManifestInput, PublishError};
use crate::time::UtcTime;

/// How long a claimed job stays ours without a renewal. After a crash, another worker (the
/// restarted daemon) may claim it once this has passed.
pub const LEASE: Duration = Duration::from_secs(15);
/// How often the heartbeat renews the lease; several renewals fit in one lease.
pub const RENEW_EVERY: Duration = Duration::from_secs(3);

/// The wall clock as catalog time.
pub fn now_utc() -> UtcTime {
    let us = SystemTime::now().duration_since(UNIX_EPOCH).map_or(0, |d| d.as_micros());
    UtcTime::from_unix_us(i64::try_from(us).unwrap_or(i64::MAX))
}

/// The lease owner name of this process: host and pid, so `satd status` says who runs what.
pub fn owner_name(role: &str) -> String {
    format!("{role}@{}:{}", crate::pipeline::host_name(), std::process::id())
}

/// The pipeline settings a job runs with (checkpoints in `<state_dir>/checkpoints`, which
/// survives restarts; staging folders do not).
pub fn pipeline_config(cfg: &Config) -> PipelineConfig {
    cfg.pipeline()
}

/// The unchanged-pass key: SHA-256 over the pass's frame-content hash and every pipeline setting.
/// The settings enter through their `Debug` text, which covers every field, including fields
/// added later, without a list to keep in sync; where checkpoints go does not change a result and
/// is left out.
pub fn pass_key(frames_hash: &str, pipeline: &PipelineConfig) -> String {
    let mut settings = pipeline.clone();
    settings.checkpoint_dir = None;
    let mut h = Sha256::new();
    h.update(b"satd-pass-key-v1\n");
    h.update(frames_hash.as_bytes());
    h.update(b"\n");
    h.update(format!("{settings:?}").as_bytes());
    hex(&h.finalize())
}

/// The configuration as the manifest records it.
pub fn config_json(pipeline: &PipelineConfig) -> serde_json::Value {
    let value = |v: Result<serde_json::Value, serde_json::Error>| v.unwrap_or(serde_json::Value::Null);
    serde_json::json!({
        "reader": {
            "target_keys": pipeline.reader.target_keys,
            "time_disagreement_warn_s": pipeline.reader.time_disagreement_warn_s,
            "ser_byte_order": format!("{:?}", pipeline.reader.ser_byte_order),
        },
        "preprocess": value(serde_json::to_value(&pipeline.preprocess)),
        "train": value(serde_json::to_value(&pipeline.train)),
        "eval": value(serde_json::to_value(&pipeline.eval)),
        "n_views": pipeline.n_views,
    })
}

/// Delay before attempt `n_failures + 1`, or `None` when `max_attempts` are used up: the back-off
/// doubles per failure (`retry_backoff_s`, 2×, 4×, ...), capped at a day.
pub fn retry_delay(n_failures: u32, cfg: &DaemonConfig) -> Option<Duration> {
    if n_failures == 0 || n_failures >= cfg.max_attempts {
        return None;
    }
    let factor = 2f64.powi(i32::try_from(n_failures - 1).unwrap_or(30).min(30));
    Some(Duration::from_secs_f64((cfg.retry_backoff_s * factor).min(86_400.0)))
}

/// Failures of a pass's current content: failed jobs with the pass's inputs hash (interrupted
/// and cancelled jobs are not failures). Returns their number and when the last one ended.
pub fn failures(jobs: &[JobRow], pass: &PassRow) -> (u32, Option<UtcTime>) {
    let mine = jobs
        .iter()
        .filter(|j| j.pass_id == pass.id && j.inputs_hash == pass.inputs_hash && j.state == JobState::Failed);
    let mut n = 0;
    let mut last = None;
    for j in mine {
        n += 1;
        last = last.max(j.finished_at);
    }
    (n, last)
}

/// Whether the pass's newest job was stopped by `satd cancel`: such a pass is not retried until
/// something new (frames, `satd reprocess`) queues it again.
pub fn cancelled(jobs: &[JobRow], pass: &PassRow) -> bool {
    jobs.iter().filter(|j| j.pass_id == pass.id).max_by_key(|j| j.id).is_some_and(|j| j.state == JobState::Cancelled)
}

/// Why a job could not even be run or recorded (the catalog or the output tree is in trouble).
#[derive(Debug, thiserror::Error)]
pub enum JobError {
    #[error(transparent)]
    Catalog(#[from] CatalogError),
    #[error(transparent)]
    Publish(#[from] PublishError),
    #[error("pass {0} is no longer in the catalog")]
    NoPass(String),
}

/// What a finished pipeline run reports, in the form the manifest records and a Slurm job hands
/// back through its result file (so it round-trips through JSON; [`PassReport`] only serialises).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct ReportSummary {
    pub n_input_frames: usize,
    pub n_training_frames: usize,
    pub rejected_frames: Vec<(String, String)>,
    pub decisions: serde_json::Value,
    /// Wall seconds per stage, in order.
    pub timings: Vec<(String, f64)>,
    /// Files written into the staging folder, relative to it.
    pub files: Vec<PathBuf>,
    pub metrics: serde_json::Value,
    pub resumed_from_step: Option<u64>,
    #[serde(default)]
    pub provenance: crate::pipeline::Provenance,
}

impl ReportSummary {
    pub fn of(report: &PassReport) -> ReportSummary {
        let to_value = |v: Result<serde_json::Value, serde_json::Error>| v.unwrap_or(serde_json::Value::Null);
        ReportSummary {
            n_input_frames: report.n_input_frames,
            n_training_frames: report.n_training_frames,
            rejected_frames: report.rejected_frames.clone(),
            decisions: to_value(serde_json::to_value(&report.decisions)),
            timings: report.timings.iter().map(|t| (t.stage.clone(), t.seconds)).collect(),
            files: report.files.clone(),
            metrics: to_value(serde_json::to_value(&report.metrics)),
            resumed_from_step: report.resumed_from_step,
            provenance: report.provenance.clone(),
        }
    }

    /// A number from the metrics (`mean_heldout_psnr`, `train_steps`, ...), if present.
    pub fn metric(&self, name: &str) -> Option<f64> {
        self.metrics.get(name).and_then(serde_json::Value::as_f64)
    }
}

/// A published version, with what the `pass_published` event reports.
#[derive(Clone, Debug)]
pub struct Published {
    pub version: u32,
    pub path: PathBuf,
    pub target: String,
    pub n_input_frames: usize,
    pub n_training_frames: usize,
    pub wall_s: f64,
    /// Boxed: the outcome travels in every `Event`, most of which are small.
    pub summary: Box<ReportSummary>,
    /// The full report, when the pipeline ran in this process (not for a Slurm job).
    pub report: Option<Box<PassReport>>,
    /// The Slurm job that built it, if one did.
    pub slurm_job_id: Option<String>,
}

/// How a job ended.
#[derive(Clone, Debug)]
pub enum Outcome {
    Published(Published),
    /// The latest version already has this pass's inputs and configuration.
    Unchanged {
        version: u32,
    },
    /// Too few usable frames: recorded as `insufficient`, not retried.
    Insufficient {
        reason: String,
    },
    /// Recorded as failed; the daemon decides about a retry.
    Failed {
        error: String,
        attempt: u32,
    },
    /// Stopped by SIGTERM after checkpointing; queued again.
    Interrupted,
    /// The pass's frames changed after the job was queued; its next job will see them.
    Superseded,
    /// Another worker took the job over after our lease expired; nothing recorded by us.
    LeaseLost,
    /// `satd cancel` stopped it (scancel for a Slurm job); recorded as failed, not retried.
    Cancelled,
    /// The daemon stopped while the job's Slurm job runs on; the next daemon re-attaches to it.
    Detached {
        slurm_job_id: String,
    },
}

/// What a worker needs besides the job.
#[derive(Clone, Debug)]
pub struct JobContext {
    pub state_dir: PathBuf,
    pub output_dir: PathBuf,
    pub pipeline: Arc<PipelineConfig>,
    pub owner: String,
    /// Process even when the latest version has the same key (`satd reprocess --force`).
    pub force: bool,
}

/// Progress as the heartbeat reports it, shared with the pipeline's callback (or the Slurm
/// tracker).
pub(crate) struct Shared {
    pub(crate) fraction_bits: AtomicU64,
    pub(crate) lease_lost: AtomicBool,
    /// `satd cancel` flagged the job (seen by the heartbeat).
    pub(crate) cancelled: AtomicBool,
    pub(crate) done: AtomicBool,
}

impl Shared {
    pub(crate) fn new() -> Shared {
        Shared {
            fraction_bits: AtomicU64::new(0f64.to_bits()),
            lease_lost: AtomicBool::new(false),
            cancelled: AtomicBool::new(false),
            done: AtomicBool::new(false),
        }
    }
}

/// What a job finds before it runs anything.
pub(crate) enum Start {
    /// Run it: the pass as read now and its unchanged-pass key.
    Ready { pass: PassRow, key: String },
    /// Nothing to run; already recorded.
    Done(Outcome),
}

/// The checks every executor makes first: the pass still exists and still has the frames the job
/// was queued for (else `Superseded`), and its latest version does not already carry this key
/// (else `Unchanged`, which also records a publication a crash left unrecorded).
pub(crate) fn precheck(ctx: &JobContext, catalog: &mut Catalog, job: &JobRow) -> Result<Start, JobError> {
    let id = &job.pass_id;
    let pass = catalog.pass(id)?.ok_or_else(|| JobError::NoPass(id.to_string()))?;
    if pass.inputs_hash != job.inputs_hash {
        catalog.finish_job(job.id, &ctx.owner, now_utc())?;
        return Ok(Start::Done(Outcome::Superseded));
    }
    let key = pass_key(&pass.inputs_hash, &ctx.pipeline);
    if let Some(latest) = publish::latest_key(&ctx.output_dir, id).filter(|_| !ctx.force) {
        if latest.inputs_hash == key {
            // Either unchanged, or published just before a crash and not yet recorded.
            let version = record_publication(catalog, id, pass.version, latest.version)?;
            catalog.finish_job(job.id, &ctx.owner, now_utc())?;
            reopen_if_changed(catalog, id, &job.inputs_hash)?;
            return Ok(Start::Done(Outcome::Unchanged { version }));
        }
    }
    Ok(Start::Ready { pass, key })
}

/// The version number the next publication of `pass` gets: above both the catalog's count and
/// every folder on disk.
pub(crate) fn next_version(ctx: &JobContext, pass: &PassRow) -> u32 {
    pass.version.max(publish::highest_version_on_disk(&ctx.output_dir, &pass.id)) + 1
}

/// A finished staging folder and what [`publish_staged`] records with it.
pub(crate) struct StagedVersion<'a> {
    /// The pass as read when the job started.
    pub(crate) pass: &'a PassRow,
    /// The frames the pipeline read, which the manifest lists: frames that arrived while it ran
    /// reopen the pass for the next version and are not this one's.
    pub(crate) trained_frames: &'a [FrameRecord],
    pub(crate) staging: &'a std::path::Path,
    /// The unchanged-pass key the manifest records.
    pub(crate) key: String,
    pub(crate) finished: Finished,
}

/// A finished staging folder becomes the next version: manifest, atomic publish, catalog record.
pub(crate) fn publish_staged(
    ctx: &JobContext,
    catalog: &mut Catalog,
    job: &JobRow,
    staged: StagedVersion,
) -> Result<Outcome, JobError> {
    let StagedVersion { pass, trained_frames, staging, key, finished } = staged;
    let id = &job.pass_id;
    let next = next_version(ctx, pass);
    let manifest = build_manifest(pass, trained_frames, &finished.summary, next, key, &ctx.pipeline);
    let published = publish::publish_version(&ctx.output_dir, id.target(), id, staging, &manifest)?;
    let version = record_publication(catalog, id, pass.version, published.version)?;
    catalog.finish_job(job.id, &ctx.owner, now_utc())?;
    reopen_if_changed(catalog, id, &job.inputs_hash)?;
    Ok(Outcome::Published(Published {
        version,
        path: published.path,
        target: pass.target.clone(),
        n_input_frames: finished.summary.n_input_frames,
        n_training_frames: finished.summary.n_training_frames,
        wall_s: finished.wall_s,
        summary: Box::new(finished.summary),
        report: finished.report,
        slurm_job_id: finished.slurm_job_id,
    }))
}

/// What a finished pipeline run hands to [`publish_staged`].
pub(crate) struct Finished {
    pub(crate) summary: ReportSummary,
    pub(crate) report: Option<Box<PassReport>>,
    pub(crate) wall_s: f64,
    pub(crate) slurm_job_id: Option<String>,
}

/// Runs a claimed job to its end and records the outcome; see the module docs. `stop` asks for a
/// checkpoint and an early return (SIGTERM). `on_progress` sees every pipeline progress report.
pub fn run_job(
    ctx: &JobContext,
    job: &JobRow,
    stop: &AtomicBool,
    on_progress: &mut dyn FnMut(&pipeline::Progress),
) -> Outcome {
    try_run_job(ctx, job, stop, on_progress).unwrap_or_else(|e| record_failure(ctx, job, e.to_string()))
}

/// The end of a job whose catalog or output tree failed us (local or Slurm): record the failure
/// if the catalog still answers, and report it.
pub(crate) fn record_failure(ctx: &JobContext, job: &JobRow, error: String) -> Outcome {
    if let Ok(mut c) = Catalog::open(&ctx.state_dir) {
        let _ = c.fail_job(job.id, &ctx.owner, &error, now_utc());
    }
    Outcome::Failed { error, attempt: job.attempts }
}

/// The frames of a pass that are read and trained on: all of them, or `preprocess.max_frames`
/// evenly spaced in time when the pass is longer (logged, since the manifest then lists fewer
/// frames than the pass has).
pub(crate) fn pass_frames_to_use(frames: Vec<FrameRecord>, pipeline: &PipelineConfig, id: &PassId) -> Vec<FrameRecord> {
    let (n, max) = (frames.len(), pipeline.preprocess.max_frames);
    if n > max {
        tracing::info!(pass_id = %id, n_frames = n, max_frames = max, "pass_frames_subsampled");
    }
    pipeline::evenly_spaced(frames, max)
}

fn try_run_job(
    ctx: &JobContext,
    job: &JobRow,
    stop: &AtomicBool,
    on_progress: &mut dyn FnMut(&pipeline::Progress),
) -> Result<Outcome, JobError> {
    let mut catalog = Catalog::open(&ctx.state_dir)?;
    let id = &job.pass_id;
    let (pass, key) = match precheck(ctx, &mut catalog, job)? {
        Start::Ready { pass, key } => (pass, key),
        Start::Done(outcome) => return Ok(outcome),
    };
    let staging = publish::create_staging(&ctx.output_dir, id, next_version(ctx, &pass))?;
    let frames = pass_frames_to_use(catalog.frames_of_pass(id)?, &ctx.pipeline, id);
    let input = PassInput { pass_id: id.clone(), target: pass.target.clone(), frames };
    let started = Instant::now();
    let shared = Shared::new();
    let result = std::thread::scope(|scope| {
        scope.spawn(|| heartbeat(ctx, job, &shared));
        let mut stage = "";
        let r = pipeline::process_pass(&ctx.pipeline, &input, &staging, &mut |p| {
            if p.stage != stage {
                stage = p.stage;
                tracing::info!(pass_id = %id, target = %pass.target, stage, fraction = p.fraction, detail = %p.message, "stage_started");
            }
            shared.fraction_bits.store(p.fraction.to_bits(), Ordering::Relaxed);
            on_progress(p);
            let stopping = stop.load(Ordering::SeqCst)
                || shared.lease_lost.load(Ordering::SeqCst)
                || shared.cancelled.load(Ordering::SeqCst);
            if stopping {
                Control::Stop
            } else {
                Control::Continue
            }
        });
        shared.done.store(true, Ordering::SeqCst);
        r
    });
    let lease_lost = shared.lease_lost.load(Ordering::SeqCst);
    let now = now_utc();
    let report = match result {
        Ok(report) => report,
        Err(e) => {
            let _ = std::fs::remove_dir_all(&staging);
            return Ok(match e {
                PipelineError::Interrupted if lease_lost => Outcome::LeaseLost,
                PipelineError::Interrupted if shared.cancelled.load(Ordering::SeqCst) => {
                    catalog.cancel_job(job.id, &ctx.owner, now)?;
                    Outcome::Cancelled
                }
                PipelineError::Interrupted => {
                    catalog.interrupt_job(job.id, &ctx.owner, now)?;
                    Outcome::Interrupted
                }
                PipelineError::Insufficient(reason) => {
                    catalog.finish_job(job.id, &ctx.owner, now)?;
                    catalog.set_pass_status(id, PassStatus::Insufficient, now)?;
                    Outcome::Insufficient { reason }
                }
                other => {
                    let error = other.to_string();
                    catalog.fail_job(job.id, &ctx.owner, &error, now)?;
                    Outcome::Failed { error, attempt: job.attempts }
                }
            });
        }
    };
    if lease_lost {
        // Someone else owns the job now and will publish; ours must not appear as well.
        let _ = std::fs::remove_dir_all(&staging);
        return Ok(Outcome::LeaseLost);
    }
    let finished = Finished {
        summary: ReportSummary::of(&report),
        report: Some(Box::new(report)),
        wall_s: started.elapsed().as_secs_f64(),
        slurm_job_id: None,
    };
    let staged = StagedVersion { pass: &pass, trained_frames: &input.frames, staging: &staging, key, finished };
    publish_staged(ctx, &mut catalog, job, staged)
}

/// Brings the catalog's version count up to `published` (normally one step; more only when the
/// catalog lost publications, e.g. a restored backup). Returns the recorded version.
fn record_publication(catalog: &mut Catalog, id: &PassId, recorded: u32, published: u32) -> Result<u32, CatalogError> {
    let now = now_utc();
    let mut v = recorded;
    while v < published {
        v = catalog.mark_published(id, now)?;
    }
    if v == recorded {
        // Nothing new to count, but the pass is no longer queued or running.
        catalog.set_pass_status(id, PassStatus::Done, now)?;
    }
    Ok(v)
}

/// A late frame that arrived while the job ran reopened the pass, but recording the publication
/// marked it `done`: open it again, so its quiet period queues the next version.
fn reopen_if_changed(catalog: &mut Catalog, id: &PassId, job_hash: &str) -> Result<(), CatalogError> {
    match catalog.pass(id)? {
        Some(p) if p.inputs_hash != job_hash && p.status == PassStatus::Done => {
            tracing::info!(pass_id = %id, "pass_changed_while_running");
            catalog.set_pass_status(id, PassStatus::Open, now_utc())
        }
        _ => Ok(()),
    }
}

/// Renews the lease every [`RENEW_EVERY`] until the job ends, on its own connection, so a long
/// stage without progress reports cannot let the lease lapse; notices `satd cancel` on the way.
pub(crate) fn heartbeat(ctx: &JobContext, job: &JobRow, shared: &Shared) {
    let Ok(mut catalog) = Catalog::open(&ctx.state_dir) else {
        return;
    };
    let mut last = Instant::now();
    while !shared.done.load(Ordering::SeqCst) {
        std::thread::sleep(Duration::from_millis(100));
        if last.elapsed() < RENEW_EVERY {
            continue;
        }
        last = Instant::now();
        let fraction = f64::from_bits(shared.fraction_bits.load(Ordering::Relaxed));
        if catalog.cancel_requested(job.id).unwrap_or(false) && !shared.cancelled.swap(true, Ordering::SeqCst) {
            tracing::info!(pass_id = %job.pass_id, job = job.id, "job_cancel_requested");
        }
        match catalog.renew_lease(job.id, &ctx.owner, LEASE, fraction, now_utc()) {
            Ok(()) => {}
            Err(CatalogError::LeaseLost { .. }) => {
                tracing::warn!(pass_id = %job.pass_id, job = job.id, "lease lost to another worker; stopping");
                shared.lease_lost.store(true, Ordering::SeqCst);
                return;
            }
            // A busy or briefly unavailable catalog: the next beat tries again within the lease.
            Err(e) => tracing::warn!(pass_id = %job.pass_id, error = %e, "lease renewal failed"),
        }
    }
}

fn build_manifest(
    pass: &PassRow,
    frames: &[FrameRecord],
    report: &ReportSummary,
    version: u32,
    key: String,
    pipeline: &PipelineConfig,
) -> Manifest {
    Manifest {
        schema: publish::MANIFEST_SCHEMA,
        pass_id: pass.id.to_string(),
        target: pass.target.clone(),
        version,
        status: "published".to_string(),
        created_at: now_utc().to_iso(),
        inputs: frames
            .iter()
            .map(|f| ManifestInput { path: f.path.clone(), frame_in_file: f.frame_in_file, sha256: f.sha256.clone() })
            .collect(),
        inputs_hash: key,
        frames_hash: pass.inputs_hash.clone(),
        config: config_json(pipeline),
        versions: [
            ("satd", env!("CARGO_PKG_VERSION")),
            ("manifest", "1"),
            ("catalog_schema", &crate::catalog::SCHEMA_VERSION.to_string()),
        ]
        .into_iter()
        .map(|(k, v)| (k.to_string(), v.to_string()))
        .collect(),
        timings: report.timings.clone(),
        metrics: report.metrics.clone(),
        decisions: report.decisions.clone(),
        rejected_frames: report.rejected_frames.clone(),
        files: report.files.clone(),
        provenance: Some(report.provenance.clone()),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn daemon_cfg(max_attempts: u32, backoff: f64) -> DaemonConfig {
        DaemonConfig {
            max_concurrent_jobs: 1,
            max_attempts,
            retry_backoff_s: backoff,
            quiet_period_s: 1.0,
            executor: crate::config::Executor::Local,
        }
    }

    #[test]
    fn backoff_doubles_until_attempts_run_out() {
        let cfg = daemon_cfg(4, 10.0);
        let secs: Vec<Option<f64>> = (0..5).map(|n| retry_delay(n, &cfg).map(|d| d.as_secs_f64())).collect();
        assert_eq!(secs, [None, Some(10.0), Some(20.0), Some(40.0), None]);
        assert_eq!(retry_delay(1, &daemon_cfg(1, 10.0)), None);
        let capped = retry_delay(40, &daemon_cfg(100, 60.0)).unwrap();
        assert_eq!(capped, Duration::from_secs(86_400));
    }

    #[test]
    fn key_follows_frames_and_settings_but_not_checkpoint_place() {
        let a = PipelineConfig::default();
        let mut b = a.clone();
        b.checkpoint_dir = Some(PathBuf::from("/elsewhere"));
        assert_eq!(pass_key("f1", &a), pass_key("f1", &b));
        assert_ne!(pass_key("f1", &a), pass_key("f2", &a));
        let mut c = a.clone();
        c.n_views += 1;
        assert_ne!(pass_key("f1", &a), pass_key("f1", &c));
        assert_eq!(pass_key("f1", &a).len(), 64);
    }
}
