//! The job queue: queueing a pass for processing, claiming a job under a lease, renewing and
//! releasing leases, finishing or failing a job, the Slurm job that runs it, cancel requests, and
//! the pass status each of these implies. Apart because it is the part that several workers
//! (threads, processes, a restarted daemon) contend for: each change checks the job's state or
//! lease under the write lock.

use std::path::{Path, PathBuf};
use std::str::FromStr;
use std::time::Duration;

use rusqlite::{params, Connection, OptionalExtension};
use serde::Serialize;

use super::{path_text, Catalog, CatalogError, Ctx};
use crate::group::PassId;
use crate::time::UtcTime;

/// A job's row id.
pub type JobId = i64;

/// The state of a processing job. The three ends that are not `done` are apart because the
/// daemon treats them differently: a `failed` job counts towards `daemon.max_attempts` and is
/// retried after a backoff; a `cancelled` one (stopped by `satd cancel`) is not retried until
/// something new queues its pass; an `interrupted` one (satd stopped under it) neither counts nor
/// waits: its pass is queued again at once and resumes from its checkpoint.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum JobState {
    Queued,
    Running,
    Done,
    Failed,
    Cancelled,
    Interrupted,
}

impl JobState {
    /// Every state, in the order status and metrics list them.
    pub const ALL: [JobState; 6] = [
        JobState::Queued,
        JobState::Running,
        JobState::Done,
        JobState::Failed,
        JobState::Cancelled,
        JobState::Interrupted,
    ];

    /// The name stored in the catalog and shown in `satd status`.
    pub fn as_str(self) -> &'static str {
        match self {
            JobState::Queued => "queued",
            JobState::Running => "running",
            JobState::Done => "done",
            JobState::Failed => "failed",
            JobState::Cancelled => "cancelled",
            JobState::Interrupted => "interrupted",
        }
    }

    /// Whether the job has ended (no worker will touch it again).
    pub fn is_final(self) -> bool {
        !matches!(self, JobState::Queued | JobState::Running)
    }
}

impl FromStr for JobState {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        JobState::ALL.into_iter().find(|state| state.as_str() == s).ok_or_else(|| format!("unknown job state '{s}'"))
    }
}

/// A job as `satd status --json` shows it.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct JobRow {
    pub id: JobId,
    pub pass_id: PassId,
    pub inputs_hash: String,
    pub state: JobState,
    pub attempts: u32,
    pub last_error: Option<String>,
    pub lease_owner: Option<String>,
    pub lease_until: Option<UtcTime>,
    /// 0 to 1.
    pub progress: f64,
    pub created_at: UtcTime,
    pub started_at: Option<UtcTime>,
    pub finished_at: Option<UtcTime>,
    /// The Slurm batch job running it (executor = "slurm"), once submitted.
    pub slurm_job_id: Option<String>,
    /// The staging folder the Slurm job writes into.
    pub staging_dir: Option<PathBuf>,
    /// `satd cancel` asked for this running job to stop.
    pub cancel_requested: bool,
}

/// What [`Catalog::request_cancel`] did.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum CancelRequest {
    /// The pass had a queued job: it is `cancelled` at once.
    Dequeued(JobId),
    /// The pass's job is running: its worker stops it (scancel for Slurm) and records it.
    Requested(JobId),
    /// Nothing queued or running for this pass.
    NothingToCancel,
}

/// The note recorded with a job stopped by `satd cancel`, for people reading `satd status`; the
/// daemon decides on the job's state, never on this text.
pub const CANCELLED: &str = "cancelled by the operator (satd cancel)";

/// The note recorded with a job that satd stopped under (SIGTERM, a restart); as [`CANCELLED`],
/// for people only.
pub const INTERRUPTED: &str = "interrupted: satd stopped; the pass resumes from its checkpoint";

impl Catalog {
    /// Queues a job for a pass and marks the pass `queued`. If the pass already has a queued or
    /// running job, returns that job instead of adding another.
    pub fn enqueue_job(&mut self, pass_id: &PassId, now: UtcTime) -> Result<JobId, CatalogError> {
        self.write(|w| {
            let path = w.path;
            let active: Option<i64> =
                w.tx.query_row(
                    "SELECT id FROM jobs WHERE pass_id = ?1 AND state IN ('queued', 'running')",
                    [pass_id.as_str()],
                    |r| r.get(0),
                )
                .optional()
                .ctx(path, "looking up active jobs")?;
            if let Some(id) = active {
                return Ok(id);
            }
            let hash: Option<String> =
                w.tx.query_row("SELECT inputs_hash FROM passes WHERE id = ?1", [pass_id.as_str()], |r| r.get(0))
                    .optional()
                    .ctx(path, "reading a pass")?;
            let hash =
                hash.ok_or_else(|| CatalogError::NoSuchPass { path: path.to_path_buf(), id: pass_id.to_string() })?;
            w.tx.execute(
                "INSERT INTO jobs (pass_id, inputs_hash, state, created_at_us) VALUES (?1, ?2, 'queued', ?3)",
                params![pass_id.as_str(), hash, now.unix_us()],
            )
            .ctx(path, "queueing a job")?;
            let id = w.tx.last_insert_rowid();
            w.tx.execute(
                "UPDATE passes SET status = 'queued', updated_at_us = ?2 WHERE id = ?1",
                params![pass_id.as_str(), now.unix_us()],
            )
            .ctx(path, "marking a pass queued")?;
            Ok(id)
        })
    }

    /// Claims the oldest claimable job for `owner` for `lease` from `now`: a queued job, or a
    /// running one whose lease has expired (its worker died). One `UPDATE ... WHERE` under the
    /// write lock, so of two concurrent claimers exactly one gets a given job.
    pub fn claim_job(&mut self, owner: &str, lease: Duration, now: UtcTime) -> Result<Option<JobRow>, CatalogError> {
        let until = now.unix_us().saturating_add(i64::try_from(lease.as_micros()).unwrap_or(i64::MAX));
        self.write(|w| {
            let path = w.path;
            let id: Option<i64> =
                w.tx.query_row(
                    "UPDATE jobs SET state = 'running', lease_owner = ?1, lease_until_us = ?2, attempts = attempts + 1,
                                     started_at_us = ?3
                     WHERE id = (SELECT id FROM jobs
                                 WHERE state = 'queued' OR (state = 'running' AND lease_until_us < ?3)
                                 ORDER BY id LIMIT 1)
                     RETURNING id",
                    params![owner, until, now.unix_us()],
                    |r| r.get(0),
                )
                .optional()
                .ctx(path, "claiming a job")?;
            let Some(id) = id else { return Ok(None) };
            w.tx.execute(
                "UPDATE passes SET status = 'running', updated_at_us = ?2
                 WHERE id = (SELECT pass_id FROM jobs WHERE id = ?1) AND status IN ('queued', 'running')",
                params![id, now.unix_us()],
            )
            .ctx(path, "marking a pass running")?;
            job_by_id(&w.tx, path, id).map(Some)
        })
    }

    /// Extends a lease and records progress (0–1). Fails with [`CatalogError::LeaseLost`] if the
    /// job is no longer running under `owner` (another worker reclaimed it after expiry).
    pub fn renew_lease(
        &mut self,
        job: JobId,
        owner: &str,
        lease: Duration,
        progress: f64,
        now: UtcTime,
    ) -> Result<(), CatalogError> {
        let until = now.unix_us().saturating_add(i64::try_from(lease.as_micros()).unwrap_or(i64::MAX));
        let progress = if progress.is_finite() { progress.clamp(0.0, 1.0) } else { 0.0 };
        self.update_leased(
            job,
            owner,
            "UPDATE jobs SET lease_until_us = ?3, progress = ?4 WHERE id = ?1 AND lease_owner = ?2 AND state = 'running'",
            params![job, owner, until, progress],
        )
    }

    /// Marks a job done (the caller publishes and calls [`Catalog::mark_published`]).
    pub fn finish_job(&mut self, job: JobId, owner: &str, now: UtcTime) -> Result<(), CatalogError> {
        self.update_leased(
            job,
            owner,
            "UPDATE jobs SET state = 'done', progress = 1, finished_at_us = ?3, lease_owner = NULL, lease_until_us = NULL
             WHERE id = ?1 AND lease_owner = ?2 AND state = 'running'",
            params![job, owner, now.unix_us()],
        )
    }

    /// Marks a job failed with its error, and its pass `failed` unless the pass changed (was
    /// reopened) meanwhile. Retrying is the daemon's decision: it enqueues again.
    pub fn fail_job(&mut self, job: JobId, owner: &str, error: &str, now: UtcTime) -> Result<(), CatalogError> {
        self.write(|w| end_leased(&w.tx, w.path, job, owner, JobState::Failed, error, now))
    }

    /// Marks a running job `cancelled` (its worker stopped it for `satd cancel`), and its pass
    /// `failed`: the pass has no output, and it stays so until something new queues it.
    pub fn cancel_job(&mut self, job: JobId, owner: &str, now: UtcTime) -> Result<(), CatalogError> {
        self.write(|w| end_leased(&w.tx, w.path, job, owner, JobState::Cancelled, CANCELLED, now))
    }

    /// Marks a running job `interrupted` (satd is stopping under it) and, in the same
    /// transaction, queues its pass again so that the next daemon resumes it; a crash between the
    /// two could otherwise leave the pass failed with nothing to retry it. A pass that changed
    /// meanwhile (reopened by new frames) is left to its quiet period instead. Returns the new
    /// job, if one was queued.
    pub fn interrupt_job(&mut self, job: JobId, owner: &str, now: UtcTime) -> Result<Option<JobId>, CatalogError> {
        self.write(|w| {
            end_leased(&w.tx, w.path, job, owner, JobState::Interrupted, INTERRUPTED, now)?;
            let pass: (String, String, String) =
                w.tx.query_row(
                    "SELECT p.id, p.status, p.inputs_hash FROM passes p JOIN jobs j ON j.pass_id = p.id WHERE j.id = ?1",
                    [job],
                    |r| Ok((r.get(0)?, r.get(1)?, r.get(2)?)),
                )
                .ctx(w.path, "reading an interrupted job's pass")?;
            let (pass_id, status, hash) = pass;
            if status != "failed" {
                return Ok(None);
            }
            w.tx.execute(
                "INSERT INTO jobs (pass_id, inputs_hash, state, created_at_us) VALUES (?1, ?2, 'queued', ?3)",
                params![pass_id, hash, now.unix_us()],
            )
            .ctx(w.path, "queueing an interrupted pass again")?;
            let again = w.tx.last_insert_rowid();
            w.tx.execute("UPDATE passes SET status = 'queued', updated_at_us = ?2 WHERE id = ?1", params![pass_id, now.unix_us()])
                .ctx(w.path, "marking an interrupted pass queued")?;
            Ok(Some(again))
        })
    }

    fn update_leased<P: rusqlite::Params>(
        &mut self,
        job: JobId,
        owner: &str,
        sql: &str,
        params: P,
    ) -> Result<(), CatalogError> {
        let n = self.write(|w| w.tx.execute(sql, params).ctx(w.path, "updating a leased job"))?;
        if n == 0 {
            return Err(CatalogError::LeaseLost { path: self.path.clone(), job, owner: owner.to_string() });
        }
        Ok(())
    }

    /// Records the Slurm job that runs `job` and the staging folder it writes into, under our
    /// lease. Called right after `sbatch` answers, before anything else can fail.
    pub fn set_slurm_job(
        &mut self,
        job: JobId,
        owner: &str,
        slurm_job_id: &str,
        staging_dir: &Path,
    ) -> Result<(), CatalogError> {
        let staging = path_text(&self.path, staging_dir)?.to_string();
        self.update_leased(
            job,
            owner,
            "UPDATE jobs SET slurm_job_id = ?3, staging_dir = ?4 WHERE id = ?1 AND lease_owner = ?2 AND state = 'running'",
            params![job, owner, slurm_job_id, staging],
        )
    }

    /// Gives up our lease on a running job without ending it (the daemon stops while its Slurm
    /// job runs on): the next daemon may claim it at once and re-attach.
    pub fn release_lease(&mut self, job: JobId, owner: &str, now: UtcTime) -> Result<(), CatalogError> {
        self.update_leased(
            job,
            owner,
            "UPDATE jobs SET lease_until_us = ?3 WHERE id = ?1 AND lease_owner = ?2 AND state = 'running'",
            params![job, owner, now.unix_us().saturating_sub(1)],
        )
    }

    /// Cancels the active job of a pass: a queued one is `cancelled` here (and the pass marked
    /// failed); a running one is flagged for its worker, which stops it and records the same.
    pub fn request_cancel(&mut self, pass_id: &PassId, now: UtcTime) -> Result<CancelRequest, CatalogError> {
        self.write(|w| {
            let path = w.path;
            let active: Option<(i64, String)> =
                w.tx.query_row(
                    "SELECT id, state FROM jobs WHERE pass_id = ?1 AND state IN ('queued', 'running')",
                    [pass_id.as_str()],
                    |r| Ok((r.get(0)?, r.get(1)?)),
                )
                .optional()
                .ctx(path, "looking up active jobs")?;
            match active {
                None => Ok(CancelRequest::NothingToCancel),
                Some((id, state)) if state == "queued" => {
                    w.tx.execute(
                        "UPDATE jobs SET state = 'cancelled', last_error = ?2, finished_at_us = ?3 WHERE id = ?1",
                        params![id, CANCELLED, now.unix_us()],
                    )
                    .ctx(path, "cancelling a queued job")?;
                    w.tx.execute(
                        "UPDATE passes SET status = 'failed', updated_at_us = ?2 WHERE id = ?1 AND status = 'queued'",
                        params![pass_id.as_str(), now.unix_us()],
                    )
                    .ctx(path, "marking a cancelled pass failed")?;
                    Ok(CancelRequest::Dequeued(id))
                }
                Some((id, _)) => {
                    w.tx.execute("UPDATE jobs SET cancel_requested = 1 WHERE id = ?1", [id])
                        .ctx(path, "flagging a job for cancellation")?;
                    Ok(CancelRequest::Requested(id))
                }
            }
        })
    }

    /// Whether `satd cancel` flagged this job.
    pub fn cancel_requested(&self, job: JobId) -> Result<bool, CatalogError> {
        self.conn
            .query_row("SELECT cancel_requested FROM jobs WHERE id = ?1", [job], |r| r.get::<_, i64>(0))
            .map(|v| v != 0)
            .ctx(&self.path, "reading a cancel request")
    }

    /// One job by id.
    pub fn job(&self, id: JobId) -> Result<JobRow, CatalogError> {
        job_by_id(&self.conn, &self.path, id)
    }

    /// All jobs, newest first.
    pub fn jobs(&self) -> Result<Vec<JobRow>, CatalogError> {
        let ids: Vec<i64> = self
            .conn
            .prepare_cached("SELECT id FROM jobs ORDER BY id DESC")
            .and_then(|mut s| s.query_map([], |r| r.get(0))?.collect())
            .ctx(&self.path, "listing jobs")?;
        ids.into_iter().map(|id| job_by_id(&self.conn, &self.path, id)).collect()
    }
}

/// The shared part of every end but `done`: the job leaves `running` under our lease, and its
/// pass, if still `running`, becomes `failed`.
fn end_leased(
    tx: &Connection,
    path: &Path,
    job: JobId,
    owner: &str,
    state: JobState,
    note: &str,
    now: UtcTime,
) -> Result<(), CatalogError> {
    debug_assert!(state.is_final() && state != JobState::Done);
    let n = tx
        .execute(
            "UPDATE jobs SET state = ?5, last_error = ?3, finished_at_us = ?4, lease_owner = NULL, lease_until_us = NULL
             WHERE id = ?1 AND lease_owner = ?2 AND state = 'running'",
            params![job, owner, note, now.unix_us(), state.as_str()],
        )
        .ctx(path, "ending a job")?;
    if n == 0 {
        return Err(CatalogError::LeaseLost { path: path.to_path_buf(), job, owner: owner.to_string() });
    }
    tx.execute(
        "UPDATE passes SET status = 'failed', updated_at_us = ?2
         WHERE id = (SELECT pass_id FROM jobs WHERE id = ?1) AND status = 'running'",
        params![job, now.unix_us()],
    )
    .ctx(path, "marking a pass failed")?;
    Ok(())
}

fn job_by_id(conn: &Connection, path: &Path, id: JobId) -> Result<JobRow, CatalogError> {
    let raw = conn
        .prepare_cached(
            "SELECT pass_id, inputs_hash, state, attempts, last_error, lease_owner, lease_until_us, progress,
                    created_at_us, started_at_us, finished_at_us, slurm_job_id, staging_dir, cancel_requested
             FROM jobs WHERE id = ?1",
        )
        .and_then(|mut s| {
            s.query_row([id], |r| {
                Ok((
                    r.get::<_, String>(0)?,
                    r.get::<_, String>(1)?,
                    r.get::<_, String>(2)?,
                    r.get::<_, u32>(3)?,
                    r.get::<_, Option<String>>(4)?,
                    r.get::<_, Option<String>>(5)?,
                    r.get::<_, Option<i64>>(6)?,
                    r.get::<_, f64>(7)?,
                    r.get::<_, i64>(8)?,
                    r.get::<_, Option<i64>>(9)?,
                    r.get::<_, Option<i64>>(10)?,
                    r.get::<_, Option<String>>(11)?,
                    r.get::<_, Option<String>>(12)?,
                    r.get::<_, i64>(13)?,
                ))
            })
        })
        .ctx(path, "reading a job")?;
    let corrupt = |what: String| CatalogError::Corrupt { path: path.to_path_buf(), what };
    let (
        pass_id,
        inputs_hash,
        state,
        attempts,
        last_error,
        lease_owner,
        lease_until,
        progress,
        created,
        started,
        finished,
        slurm_job_id,
        staging_dir,
        cancel_requested,
    ) = raw;
    Ok(JobRow {
        id,
        pass_id: PassId::parse(&pass_id).map_err(|e| corrupt(e.to_string()))?,
        inputs_hash,
        state: state.parse().map_err(corrupt)?,
        attempts,
        last_error,
        lease_owner,
        lease_until: lease_until.map(UtcTime::from_unix_us),
        progress,
        created_at: UtcTime::from_unix_us(created),
        started_at: started.map(UtcTime::from_unix_us),
        finished_at: finished.map(UtcTime::from_unix_us),
        slurm_job_id,
        staging_dir: staging_dir.map(PathBuf::from),
        cancel_requested: cancel_requested != 0,
    })
}

#[cfg(test)]
mod tests {
    use super::super::test_support::{add_pass, PASS};
    use super::*;
    use crate::catalog::PassStatus;

    #[test]
    fn slurm_job_lease_release_and_cancel_requests() {
        let dir = tempfile::tempdir().unwrap();
        let mut cat = Catalog::open(dir.path()).unwrap();
        add_pass(&cat.conn);
        let id = PassId::parse(PASS).unwrap();
        let t = |s: i64| UtcTime::from_unix_us(s * 1_000_000);
        let lease = Duration::from_secs(15);

        // A queued job is cancelled on the spot.
        let job = cat.enqueue_job(&id, t(1)).unwrap();
        assert_eq!(cat.request_cancel(&id, t(2)).unwrap(), CancelRequest::Dequeued(job));
        let row = cat.job(job).unwrap();
        assert_eq!((row.state, row.last_error.as_deref()), (JobState::Cancelled, Some(CANCELLED)));
        assert_eq!(cat.pass(&id).unwrap().unwrap().status, PassStatus::Failed);
        assert_eq!(cat.request_cancel(&id, t(3)).unwrap(), CancelRequest::NothingToCancel);

        // A running one records its Slurm job, can be handed over, and is only flagged.
        let job = cat.enqueue_job(&id, t(4)).unwrap();
        assert_eq!(cat.claim_job("a", lease, t(5)).unwrap().map(|j| j.id), Some(job));
        cat.set_slurm_job(job, "a", "4242", Path::new("/out/x/.staging-v1-slurm-j2")).unwrap();
        assert!(matches!(cat.set_slurm_job(job, "b", "1", Path::new("/x")), Err(CatalogError::LeaseLost { .. })));
        // Released, another daemon claims it at once (no 15 s wait) and sees the Slurm job.
        assert!(cat.claim_job("b", lease, t(6)).unwrap().is_none());
        cat.release_lease(job, "a", t(6)).unwrap();
        let taken = cat.claim_job("b", lease, t(6)).unwrap().unwrap();
        assert_eq!((taken.id, taken.slurm_job_id.as_deref()), (job, Some("4242")));
        assert_eq!(taken.staging_dir.as_deref(), Some(Path::new("/out/x/.staging-v1-slurm-j2")));
        assert!(!cat.cancel_requested(job).unwrap());
        assert_eq!(cat.request_cancel(&id, t(7)).unwrap(), CancelRequest::Requested(job));
        assert!(cat.cancel_requested(job).unwrap());
        assert_eq!(cat.job(job).unwrap().state, JobState::Running, "the worker records the end, not cancel");

        // The worker records it, under its lease only; the pass has no output and is failed.
        assert!(matches!(cat.cancel_job(job, "a", t(8)), Err(CatalogError::LeaseLost { .. })));
        cat.cancel_job(job, "b", t(8)).unwrap();
        let row = cat.job(job).unwrap();
        assert_eq!((row.state, row.lease_owner.as_deref(), row.finished_at), (JobState::Cancelled, None, Some(t(8))));
        assert_eq!(cat.pass(&id).unwrap().unwrap().status, PassStatus::Failed);

        // An interrupted job is its own end too, and the pass is free to be queued again.
        let job = cat.enqueue_job(&id, t(9)).unwrap();
        cat.claim_job("c", lease, t(9)).unwrap();
        // It is queued again in the same transaction.
        let again = cat.interrupt_job(job, "c", t(10)).unwrap().expect("queued again");
        assert_eq!(cat.job(job).unwrap().state, JobState::Interrupted);
        assert!(cat.job(job).unwrap().state.is_final());
        assert_eq!(cat.job(again).unwrap().state, JobState::Queued);
        assert_eq!(cat.pass(&id).unwrap().unwrap().status, PassStatus::Queued);
        assert_eq!(cat.enqueue_job(&id, t(10)).unwrap(), again);
    }
}
