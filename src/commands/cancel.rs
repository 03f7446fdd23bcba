//! `satd cancel PASS_ID`: stop a pass's queued or running job.
//!
//! A queued job is failed with the "cancelled" error at once, in the catalog. A running job is
//! flagged there; its worker notices within a few seconds, stops it (checkpoint for a local job,
//! `scancel` for a Slurm job) and records it. For a Slurm job this command also runs `scancel`
//! itself, so the batch job stops even while no daemon is up to see the flag. A cancelled pass is
//! not retried; new frames or `satd reprocess` queue it again.
//!
//! This command deliberately does not remove staging folders or checkpoints: the worker (or the
//! next daemon start) cleans its own staging, and a checkpoint lets a later run resume.

use anyhow::anyhow;

use super::{load_config, Failure, Globals};
use crate::catalog::{CancelRequest, Catalog};
use crate::daemon::scheduler::now_utc;
use crate::daemon::slurm::SlurmClient;
use crate::group::PassId;

pub fn run(globals: &Globals, pass_id: &str) -> Result<(), Failure> {
    let id = PassId::parse(pass_id).map_err(Failure::usage)?;
    let config = load_config(globals)?;
    let mut catalog = Catalog::open_existing(&config.paths.state_dir).map_err(Failure::failed)?;
    if catalog.pass(&id).map_err(Failure::failed)?.is_none() {
        return Err(Failure::usage(anyhow!("no pass {id} in the catalog (see `satd status`)")));
    }
    match catalog.request_cancel(&id, now_utc()).map_err(Failure::failed)? {
        CancelRequest::Dequeued(job) => println!("{id}: queued job {job} cancelled"),
        CancelRequest::Requested(job) => {
            let row = catalog.job(job).map_err(Failure::failed)?;
            match &row.slurm_job_id {
                Some(sid) => {
                    SlurmClient::new(&config.slurm).cancel(sid).map_err(Failure::failed)?;
                    println!("{id}: job {job} (Slurm job {sid}) cancelled; the daemon records it");
                }
                None => println!("{id}: job {job} is running; its worker stops it within seconds"),
            }
        }
        CancelRequest::NothingToCancel => println!("{id}: nothing queued or running"),
    }
    Ok(())
}
