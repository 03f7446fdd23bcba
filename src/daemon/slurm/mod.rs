//! The Slurm executor (`daemon.executor = "slurm"`): a pass's preprocess + train runs as a batch
//! job, `sbatch` of `satd train-pass`, and the daemon tracks it, publishes its staging folder and
//! records the outcome.
//!
//! A job's life: the daemon claims the catalog job as for local execution (lease + heartbeat),
//! creates the staging folder `.staging-v<N>-slurm-j<job>` in the pass folder (no pid in the name,
//! so `publish::recover_output_tree` keeps it across daemon restarts), writes a batch script under
//! `<state_dir>/slurm/`, submits it with `sbatch --parsable` and stores the Slurm job id and the
//! staging folder in the catalog *before* anything else can fail. It then polls `squeue` (all
//! states, so a job that just ended is still seen), falling back to `sacct`: the job's *state* is
//! the truth, never an exit code (a job cancelled for an unmet dependency "exits" 0). The job
//! itself writes only into its staging folder (and its checkpoint), ending with
//! [`RESULT_FILE`]; the daemon checks that result's frames hash and configuration key against its
//! own before publishing.
//!
//! Failure handling: TIMEOUT, NODE_FAIL, PREEMPTED, BOOT_FAIL, DEADLINE and OUT_OF_MEMORY are
//! recorded as failures of the pass, so the daemon's back-off retries them within
//! `daemon.max_attempts` (a retry resumes from the shared checkpoint); a job requeued by Slurm
//! itself is simply followed. `satd cancel` becomes `scancel`. On SIGTERM the daemon does not
//! cancel anything: it releases its lease and leaves the Slurm job running, and the next daemon
//! claims the catalog job, finds the Slurm job id and re-attaches instead of submitting again.
//!
//! This module deliberately does not run the pipeline itself (that is `satd train-pass` on a
//! compute node), parse Slurm's configuration, or talk to slurmctld other than through its
//! command-line clients, whose folder `slurm.bin_dir` can name.
//!
//! This file holds the executor: submitting, following and finishing a job, and the files it
//! exchanges with `satd train-pass`. `client` runs sbatch, squeue, sacct and scancel; `parse`
//! reads what they print. The settings are `crate::config::SlurmConfig`.

mod client;
mod parse;

use std::ffi::OsString;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use serde::{Deserialize, Serialize};

pub use client::SlurmClient;
pub use parse::{parse_job_id, parse_squeue, JobState};

use super::scheduler::{
    self, now_utc, Finished, JobContext, JobError, Outcome, ReportSummary, Shared, StagedVersion, Start,
};
use crate::catalog::{Catalog, JobRow, PassStatus};
use crate::config::SlurmConfig;
use crate::group::PassId;
use crate::publish;

/// The file a `satd train-pass` job writes last into its staging folder. The daemon reads it and
/// removes it before publishing, so it never appears in a version.
pub const RESULT_FILE: &str = ".satd-result.json";
/// Version of [`JobResult`]'s layout.
pub const RESULT_SCHEMA: u32 = 1;
/// Marks a staging folder built by a Slurm job (the suffix is the catalog job id, not a pid).
const STAGING_TAG: &str = "slurm-j";
/// Consecutive polls in which neither squeue nor sacct knows the job before it counts as lost.
const LOST_AFTER_POLLS: u32 = 3;

/// How the daemon was started, so a batch job runs `satd train-pass` with the same configuration:
/// the same file, the same `--set` overrides and the resolved (absolute) state and output folders.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Invocation {
    /// The configuration file, absolute; `None` for the built-in defaults.
    pub config_file: Option<PathBuf>,
    /// `--set` texts, in order.
    pub overrides: Vec<String>,
}

/// Why talking to Slurm failed.
#[derive(Debug, thiserror::Error)]
pub enum SlurmError {
    #[error("{command}: cannot run: {source} (is Slurm installed? slurm.bin_dir names its folder)")]
    Spawn { command: String, source: std::io::Error },
    #[error("{command} failed ({status}): {stderr}")]
    Command { command: String, status: String, stderr: String },
    #[error("sbatch answered '{0}', not a job id")]
    BadJobId(String),
    #[error("{}: {what}: {source}", .path.display())]
    Io { path: PathBuf, what: &'static str, source: std::io::Error },
}

/// What the daemon hands a batch job besides its command line: the pass and its frames as the
/// catalog had them at submission, so the compute node need not open the SQLite catalog (whose
/// WAL mode does not work across machines on a network filesystem).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct JobSpec {
    pub schema: u32,
    pub pass_id: String,
    pub target: String,
    /// The pass's frame-content hash at submission (the job's `inputs_hash`).
    pub inputs_hash: String,
    /// Member frames in pass order.
    pub frames: Vec<crate::catalog::FrameRecord>,
}

/// Reads a job spec, naming the file in the error.
pub fn read_spec(path: &Path) -> Result<JobSpec, SlurmError> {
    let bytes = std::fs::read(path).map_err(io_err(path, "reading the job spec"))?;
    serde_json::from_slice(&bytes).map_err(|e| SlurmError::Io {
        path: path.to_path_buf(),
        what: "parsing the job spec",
        source: std::io::Error::new(std::io::ErrorKind::InvalidData, e),
    })
}

/// What `satd train-pass` reports through [`RESULT_FILE`].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct JobResult {
    pub schema: u32,
    pub pass_id: String,
    /// `SLURM_JOB_ID` of the job that wrote it, when run under Slurm.
    pub slurm_job_id: Option<String>,
    /// The pass's frame-content hash the job processed.
    pub frames_hash: String,
    /// The unchanged-pass key of the job's configuration: the daemon publishes only if it equals
    /// its own, so a compute node reading another config file cannot publish under false pretences.
    pub pass_key: String,
    pub status: ResultStatus,
    pub error: Option<String>,
    pub report: Option<ReportSummary>,
    pub wall_s: f64,
}

/// How the job's pipeline run ended.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ResultStatus {
    /// The staging folder is a complete version, ready to publish.
    Ready,
    Insufficient,
    Failed,
    /// Stopped by SIGTERM (time limit, preemption) after checkpointing.
    Interrupted,
}

/// Reads a staging folder's result, if the job got that far.
pub fn read_result(staging: &Path) -> Option<JobResult> {
    let bytes = std::fs::read(staging.join(RESULT_FILE)).ok()?;
    serde_json::from_slice(&bytes).ok()
}

/// Single-quotes an argument for `/bin/sh`.
pub fn shell_quote(arg: &str) -> String {
    format!("'{}'", arg.replace('\'', r"'\''"))
}

/// The staging folder of catalog job `job` building version `next_version` of a pass.
pub fn staging_dir(output_dir: &Path, pass_id: &PassId, next_version: u32, job: i64) -> PathBuf {
    publish::pass_dir(output_dir, pass_id)
        .join(format!("{}v{next_version}-{STAGING_TAG}{job}", publish::STAGING_PREFIX))
}

/// The catalog job id a Slurm staging folder's name carries.
pub fn staging_job(name: &str) -> Option<i64> {
    let rest = name.strip_prefix(publish::STAGING_PREFIX)?;
    rest.rsplit_once(&format!("-{STAGING_TAG}"))?.1.parse().ok()
}

/// What the daemon needs to submit and track Slurm jobs.
#[derive(Clone, Debug)]
pub struct SlurmExecutor {
    pub cfg: SlurmConfig,
    pub client: SlurmClient,
    /// The satd the compute nodes run.
    pub satd: PathBuf,
    pub invocation: Invocation,
}

impl SlurmExecutor {
    pub fn new(cfg: &SlurmConfig, invocation: Invocation) -> SlurmExecutor {
        let satd = if cfg.satd_path.as_os_str().is_empty() {
            std::env::current_exe().unwrap_or_else(|_| PathBuf::from("satd"))
        } else {
            cfg.satd_path.clone()
        };
        SlurmExecutor { cfg: cfg.clone(), client: SlurmClient::new(cfg), satd, invocation }
    }

    /// The command line the batch job runs.
    pub fn train_pass_argv(&self, ctx: &JobContext, pass_id: &PassId, staging: &Path, spec: &Path) -> Vec<String> {
        let mut argv = vec![self.satd.display().to_string()];
        if let Some(f) = &self.invocation.config_file {
            argv.extend(["--config".to_string(), f.display().to_string()]);
        }
        for s in &self.invocation.overrides {
            argv.extend(["--set".to_string(), s.clone()]);
        }
        argv.extend([
            "--state-dir".to_string(),
            absolute(&ctx.state_dir).display().to_string(),
            "--output-dir".to_string(),
            absolute(&ctx.output_dir).display().to_string(),
            "train-pass".to_string(),
            "--pass".to_string(),
            pass_id.to_string(),
            "--staging".to_string(),
            staging.display().to_string(),
            "--spec".to_string(),
            spec.display().to_string(),
        ]);
        argv
    }

    /// The batch script: a comment saying what it is and one `exec` line.
    pub fn script(&self, ctx: &JobContext, job: &JobRow, staging: &Path, spec: &Path) -> String {
        let argv = self.train_pass_argv(ctx, &job.pass_id, staging, spec);
        let line: Vec<String> = argv.iter().map(|a| shell_quote(a)).collect();
        format!(
            "#!/bin/sh\n# satd job {} of pass {}: preprocess + train into its staging folder; the daemon publishes.\nexec {}\n",
            job.id,
            job.pass_id,
            line.join(" ")
        )
    }

    /// `sbatch` options (everything but `--parsable` and the script).
    pub fn sbatch_args(&self, job: &JobRow, log: &Path) -> Vec<OsString> {
        let c = &self.cfg;
        let mut args: Vec<OsString> = vec![
            format!("--job-name=satd-{}", job.pass_id).into(),
            format!("--output={}", log.display()).into(),
            format!("--cpus-per-task={}", c.cpus_per_task).into(),
            // Slurm requeues on node failure by default; so do we, through the catalog, with the
            // attempt limit, so Slurm's own requeue stays off and one state means one attempt.
            "--no-requeue".into(),
        ];
        if !c.partition.is_empty() {
            args.push(format!("--partition={}", c.partition).into());
        }
        if !c.time_limit.is_empty() {
            args.push(format!("--time={}", c.time_limit).into());
        }
        if c.gpus > 0 {
            args.push(format!("--gpus={}", c.gpus).into());
        }
        if !c.mem.is_empty() {
            args.push(format!("--mem={}", c.mem).into());
        }
        args.extend(c.extra_args.iter().map(OsString::from));
        args
    }
}

fn absolute(p: &Path) -> PathBuf {
    std::path::absolute(p).unwrap_or_else(|_| p.to_path_buf())
}

fn io_err<'p>(path: &'p Path, what: &'static str) -> impl FnOnce(std::io::Error) -> SlurmError + 'p {
    move |source| SlurmError::Io { path: path.to_path_buf(), what, source }
}

/// Removes Slurm staging folders whose catalog job is no longer running (its result was
/// published or discarded and the daemon died before removing it). Returns what was removed.
pub fn clean_orphan_staging(output_dir: &Path, catalog: &Catalog) -> Vec<PathBuf> {
    let mut removed = Vec::new();
    let Ok(targets) = std::fs::read_dir(output_dir) else {
        return removed;
    };
    for pass_dir in targets.flatten().filter_map(|t| std::fs::read_dir(t.path()).ok()).flatten().flatten() {
        let Ok(entries) = std::fs::read_dir(pass_dir.path()) else { continue };
        for entry in entries.flatten() {
            let name = entry.file_name().to_string_lossy().into_owned();
            let Some(job) = staging_job(&name) else { continue };
            let running = catalog.job(job).is_ok_and(|j| j.state == crate::catalog::JobState::Running);
            if !running && std::fs::remove_dir_all(entry.path()).is_ok() {
                removed.push(entry.path());
            }
        }
    }
    removed
}

/// Runs a claimed job through Slurm to its end and records the outcome; see the module docs.
/// `stop` (SIGTERM) detaches: the Slurm job keeps running and the next daemon re-attaches.
pub fn run_job(ctx: &JobContext, job: &JobRow, stop: &AtomicBool, slurm: &SlurmExecutor) -> Outcome {
    try_run_job(ctx, job, stop, slurm).unwrap_or_else(|e| super::scheduler::record_failure(ctx, job, e.to_string()))
}

/// Errors of the Slurm path: the catalog/output tree (as for local jobs) or Slurm itself.
#[derive(Debug, thiserror::Error)]
enum SlurmJobError {
    #[error(transparent)]
    Job(#[from] JobError),
    #[error(transparent)]
    Slurm(#[from] SlurmError),
}

impl From<crate::catalog::CatalogError> for SlurmJobError {
    fn from(e: crate::catalog::CatalogError) -> Self {
        SlurmJobError::Job(JobError::Catalog(e))
    }
}

impl From<publish::PublishError> for SlurmJobError {
    fn from(e: publish::PublishError) -> Self {
        SlurmJobError::Job(JobError::Publish(e))
    }
}

fn try_run_job(
    ctx: &JobContext,
    job: &JobRow,
    stop: &AtomicBool,
    slurm: &SlurmExecutor,
) -> Result<Outcome, SlurmJobError> {
    let mut catalog = Catalog::open(&ctx.state_dir)?;
    let id = &job.pass_id;
    let (slurm_id, staging) = match (&job.slurm_job_id, &job.staging_dir) {
        (Some(sid), Some(staging)) => {
            tracing::info!(pass_id = %id, job = job.id, slurm_job_id = %sid, "slurm_job_reattached");
            (sid.clone(), staging.clone())
        }
        _ => {
            let pass = match scheduler::precheck(ctx, &mut catalog, job)? {
                Start::Ready { pass, .. } => pass,
                Start::Done(outcome) => return Ok(outcome),
            };
            let staging = staging_dir(&ctx.output_dir, id, scheduler::next_version(ctx, &pass), job.id);
            publish::create_staging_at(&staging)?;
            let dir = ctx.state_dir.join("slurm");
            std::fs::create_dir_all(&dir).map_err(io_err(&dir, "creating the batch script folder"))?;
            let spec_path = dir.join(format!("job-{}.json", job.id));
            let spec = JobSpec {
                schema: RESULT_SCHEMA,
                pass_id: id.to_string(),
                target: pass.target.clone(),
                inputs_hash: job.inputs_hash.clone(),
                frames: catalog.frames_of_pass(id)?,
            };
            let spec_text = serde_json::to_vec_pretty(&spec).map_err(|e| SlurmError::Io {
                path: spec_path.clone(),
                what: "serialising the job spec",
                source: std::io::Error::other(e),
            })?;
            std::fs::write(&spec_path, spec_text).map_err(io_err(&spec_path, "writing"))?;
            let script = dir.join(format!("job-{}.sh", job.id));
            std::fs::write(&script, slurm.script(ctx, job, &staging, &spec_path))
                .map_err(io_err(&script, "writing"))?;
            let log = dir.join(format!("job-{}-%j.log", job.id));
            let args = slurm.sbatch_args(job, &log);
            let sid = match slurm.client.submit(&args, &script) {
                Ok(sid) => sid,
                Err(e) => {
                    let _ = std::fs::remove_dir_all(&staging);
                    return Err(e.into());
                }
            };
            catalog.set_slurm_job(job.id, &ctx.owner, &sid, &staging)?;
            tracing::info!(pass_id = %id, job = job.id, slurm_job_id = %sid, staging = %staging.display(), "slurm_job_submitted");
            (sid, staging)
        }
    };
    let started = Instant::now();
    let shared = Shared::new();
    let state = std::thread::scope(|scope| {
        scope.spawn(|| scheduler::heartbeat(ctx, job, &shared));
        let r = follow(job, &slurm_id, &staging, stop, &shared, slurm);
        shared.done.store(true, Ordering::SeqCst);
        r
    })?;
    let now = now_utc();
    let fail = |catalog: &mut Catalog, error: String| -> Result<Outcome, SlurmJobError> {
        let _ = std::fs::remove_dir_all(&staging);
        catalog.fail_job(job.id, &ctx.owner, &error, now)?;
        Ok(Outcome::Failed { error, attempt: job.attempts })
    };
    let log_hint =
        format!("log: {}", ctx.state_dir.join("slurm").join(format!("job-{}-{slurm_id}.log", job.id)).display());
    match state {
        Followed::Detached => {
            catalog.release_lease(job.id, &ctx.owner, now)?;
            Ok(Outcome::Detached { slurm_job_id: slurm_id })
        }
        Followed::LeaseLost => Ok(Outcome::LeaseLost),
        Followed::Cancelled => {
            let _ = std::fs::remove_dir_all(&staging);
            catalog.cancel_job(job.id, &ctx.owner, now)?;
            Ok(Outcome::Cancelled)
        }
        Followed::Ended(JobState::Retryable(why)) => fail(
            &mut catalog,
            format!("slurm job {slurm_id} ended {why}; retried within daemon.max_attempts ({log_hint})"),
        ),
        // `satd cancel` runs scancel itself, so its CANCELLED can arrive before the flag does.
        Followed::Ended(JobState::Cancelled) if catalog.cancel_requested(job.id)? => {
            let _ = std::fs::remove_dir_all(&staging);
            catalog.cancel_job(job.id, &ctx.owner, now)?;
            Ok(Outcome::Cancelled)
        }
        Followed::Ended(JobState::Cancelled) => {
            fail(&mut catalog, format!("slurm job {slurm_id} was cancelled outside satd ({log_hint})"))
        }
        Followed::NeverStarts(reason) => {
            fail(&mut catalog, format!("slurm job {slurm_id} can never start ({reason}); cancelled it"))
        }
        Followed::Lost => fail(
            &mut catalog,
            format!("slurm job {slurm_id} is no longer known to squeue or sacct and left no result ({log_hint})"),
        ),
        Followed::Ended(state) => {
            let result = read_result(&staging);
            let ended =
                EndedJob { slurm_id: &slurm_id, staging: &staging, state, result, started, log_hint: &log_hint };
            finish(ctx, &mut catalog, job, ended)
        }
    }
}

/// A Slurm job that ended, as [`finish`] receives it.
struct EndedJob<'a> {
    slurm_id: &'a str,
    staging: &'a Path,
    /// Its final Slurm state.
    state: JobState,
    /// Its result file, if it wrote one.
    result: Option<JobResult>,
    /// When the daemon began following it.
    started: Instant,
    /// Where its log is, for error messages.
    log_hint: &'a str,
}

/// Publishes or records what an ended job left, according to its state *and* its result file.
fn finish(ctx: &JobContext, catalog: &mut Catalog, job: &JobRow, ended: EndedJob) -> Result<Outcome, SlurmJobError> {
    let EndedJob { slurm_id, staging, state, result, started, log_hint } = ended;
    let id = &job.pass_id;
    let now = now_utc();
    let discard = || {
        let _ = std::fs::remove_dir_all(staging);
    };
    let failed = |catalog: &mut Catalog, error: String| -> Result<Outcome, SlurmJobError> {
        discard();
        catalog.fail_job(job.id, &ctx.owner, &error, now)?;
        Ok(Outcome::Failed { error, attempt: job.attempts })
    };
    let Some(result) = result else {
        return failed(catalog, format!("slurm job {slurm_id} ended {state} without a result file ({log_hint})"));
    };
    if result.frames_hash != job.inputs_hash {
        discard();
        catalog.finish_job(job.id, &ctx.owner, now)?;
        return Ok(Outcome::Superseded);
    }
    match (state, result.status) {
        (JobState::Completed, ResultStatus::Ready) => {
            let pass = catalog.pass(id)?.ok_or_else(|| JobError::NoPass(id.to_string()))?;
            if pass.inputs_hash != job.inputs_hash {
                discard();
                catalog.finish_job(job.id, &ctx.owner, now)?;
                return Ok(Outcome::Superseded);
            }
            let key = scheduler::pass_key(&pass.inputs_hash, &ctx.pipeline);
            if result.pass_key != key {
                return failed(
                    catalog,
                    format!(
                        "slurm job {slurm_id} ran with another configuration than the daemon's \
                         (check that the compute nodes read the same --config file)"
                    ),
                );
            }
            let Some(summary) = result.report else {
                return failed(catalog, format!("slurm job {slurm_id}: result file has no report"));
            };
            std::fs::remove_file(staging.join(RESULT_FILE)).map_err(io_err(staging, "removing the result file"))?;
            let finished = Finished {
                summary,
                report: None,
                wall_s: started.elapsed().as_secs_f64().max(result.wall_s),
                slurm_job_id: Some(slurm_id.to_string()),
            };
            // The pass's content hash still equals the job's (checked above), so its frames now
            // are the ones the job was submitted with.
            let frames = scheduler::pass_frames_to_use(catalog.frames_of_pass(id)?, &ctx.pipeline, id);
            let staged = StagedVersion { pass: &pass, trained_frames: &frames, staging, key, finished };
            Ok(scheduler::publish_staged(ctx, catalog, job, staged)?)
        }
        (_, ResultStatus::Insufficient) => {
            discard();
            catalog.finish_job(job.id, &ctx.owner, now)?;
            catalog.set_pass_status(id, PassStatus::Insufficient, now)?;
            Ok(Outcome::Insufficient { reason: result.error.unwrap_or_else(|| "insufficient data".to_string()) })
        }
        (state, status) => {
            let why = result.error.unwrap_or_else(|| format!("{status:?}"));
            failed(catalog, format!("slurm job {slurm_id} ended {state}: {why} ({log_hint})"))
        }
    }
}

/// How following a Slurm job ended.
enum Followed {
    Ended(JobState),
    NeverStarts(String),
    Cancelled,
    Detached,
    LeaseLost,
    Lost,
}

/// Polls the job until it ends, we stop, or it is cancelled through the catalog.
fn follow(
    job: &JobRow,
    slurm_id: &str,
    staging: &Path,
    stop: &AtomicBool,
    shared: &Shared,
    slurm: &SlurmExecutor,
) -> Result<Followed, SlurmError> {
    let poll = Duration::from_secs_f64(slurm.cfg.poll_interval_s);
    let mut n_unknown = 0;
    let mut last_state = None;
    loop {
        if stop.load(Ordering::SeqCst) {
            tracing::info!(pass_id = %job.pass_id, job = job.id, slurm_job_id = %slurm_id, "slurm_job_detached");
            return Ok(Followed::Detached);
        }
        if shared.lease_lost.load(Ordering::SeqCst) {
            return Ok(Followed::LeaseLost);
        }
        if shared.cancelled.load(Ordering::SeqCst) {
            slurm.client.cancel(slurm_id)?;
            tracing::info!(pass_id = %job.pass_id, job = job.id, slurm_job_id = %slurm_id, "slurm_job_cancelled");
            return Ok(Followed::Cancelled);
        }
        match slurm.client.state(slurm_id) {
            Ok(Some(state)) => {
                n_unknown = 0;
                if last_state.as_ref() != Some(&state) {
                    tracing::info!(pass_id = %job.pass_id, job = job.id, slurm_job_id = %slurm_id, state = %state, "slurm_job_state");
                    last_state = Some(state.clone());
                }
                match state {
                    s if s.never_starts() => {
                        slurm.client.cancel(slurm_id)?;
                        let JobState::Pending(reason) = s else {
                            unreachable!("never_starts is only true when pending")
                        };
                        return Ok(Followed::NeverStarts(reason));
                    }
                    JobState::Pending(_) | JobState::Active(_) => {}
                    ended => return Ok(Followed::Ended(ended)),
                }
            }
            Ok(None) => {
                // Purged from squeue and no accounting: a result file still tells how it went.
                if let Some(r) = read_result(staging) {
                    let state = if r.status == ResultStatus::Ready {
                        JobState::Completed
                    } else {
                        JobState::Failed("FAILED".into())
                    };
                    return Ok(Followed::Ended(state));
                }
                n_unknown += 1;
                if n_unknown >= LOST_AFTER_POLLS {
                    return Ok(Followed::Lost);
                }
            }
            // squeue briefly failing (slurmctld restarting) is not the job's failure.
            Err(e) => tracing::warn!(slurm_job_id = %slurm_id, error = %e, "slurm_query_failed"),
        }
        let until = Instant::now() + poll;
        while Instant::now() < until {
            if stop.load(Ordering::SeqCst)
                || shared.cancelled.load(Ordering::SeqCst)
                || shared.lease_lost.load(Ordering::SeqCst)
            {
                break;
            }
            std::thread::sleep(Duration::from_millis(50));
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn script_quotes_every_argument_and_staging_names_carry_the_job() {
        assert_eq!(shell_quote("a b"), "'a b'");
        assert_eq!(shell_quote("it's"), r"'it'\''s'");
        let id = PassId::parse("SAT-A-20260101T000000Z").unwrap();
        let dir = staging_dir(Path::new("/out"), &id, 3, 42);
        assert_eq!(dir, Path::new("/out/SAT-A/SAT-A-20260101T000000Z/.staging-v3-slurm-j42"));
        let name = dir.file_name().unwrap().to_str().unwrap();
        assert_eq!(staging_job(name), Some(42));
        assert_eq!(staging_job(".staging-v3-1234"), None);
    }

    #[test]
    fn sbatch_gets_the_configured_resources_and_the_job_the_daemons_configuration() {
        let cfg = SlurmConfig {
            partition: "gpu".into(),
            time_limit: "1:30:00".into(),
            gpus: 1,
            mem: "8G".into(),
            extra_args: vec!["--account=astro".into()],
            satd_path: "/opt/satd/bin/satd".into(),
            ..SlurmConfig::default()
        };
        let invocation =
            Invocation { config_file: Some("/etc/satd/satd.toml".into()), overrides: vec!["train.max_steps=9".into()] };
        let slurm = SlurmExecutor::new(&cfg, invocation);
        let pass_id = PassId::parse("SAT-A-20260101T000000Z").unwrap();
        let now = crate::time::UtcTime::from_unix_us(0);
        let job = JobRow {
            id: 7,
            pass_id: pass_id.clone(),
            inputs_hash: "h".into(),
            state: crate::catalog::JobState::Running,
            attempts: 1,
            last_error: None,
            lease_owner: None,
            lease_until: None,
            progress: 0.0,
            created_at: now,
            started_at: None,
            finished_at: None,
            slurm_job_id: None,
            staging_dir: None,
            cancel_requested: false,
        };
        let args: Vec<String> =
            slurm.sbatch_args(&job, Path::new("/s/job-7-%j.log")).iter().map(|a| a.to_string_lossy().into()).collect();
        for want in
            ["--partition=gpu", "--time=1:30:00", "--gpus=1", "--mem=8G", "--cpus-per-task=2", "--account=astro"]
        {
            assert!(args.iter().any(|a| a == want), "{want} missing from {args:?}");
        }
        assert!(args.contains(&"--output=/s/job-7-%j.log".to_string()), "{args:?}");
        let defaults = SlurmExecutor::new(
            &SlurmConfig { time_limit: String::new(), ..SlurmConfig::default() },
            Invocation::default(),
        );
        let plain: Vec<String> =
            defaults.sbatch_args(&job, Path::new("/l")).iter().map(|a| a.to_string_lossy().into()).collect();
        assert!(!plain
            .iter()
            .any(|a| a.starts_with("--partition") || a.starts_with("--gpus") || a.starts_with("--time")));

        let ctx = JobContext {
            state_dir: "/var/lib/satd".into(),
            output_dir: "/srv/out".into(),
            pipeline: std::sync::Arc::new(crate::pipeline::PipelineConfig::default()),
            owner: "t".into(),
            force: false,
        };
        let script =
            slurm.script(&ctx, &job, Path::new("/srv/out/SAT-A/x/.staging-v1-slurm-j7"), Path::new("/s/job-7.json"));
        let exec = script.lines().find(|l| l.starts_with("exec ")).unwrap();
        assert_eq!(
            exec,
            "exec '/opt/satd/bin/satd' '--config' '/etc/satd/satd.toml' '--set' 'train.max_steps=9' \
             '--state-dir' '/var/lib/satd' '--output-dir' '/srv/out' 'train-pass' '--pass' 'SAT-A-20260101T000000Z' \
             '--staging' '/srv/out/SAT-A/x/.staging-v1-slurm-j7' '--spec' '/s/job-7.json'"
        );
    }
}
