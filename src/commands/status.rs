//! `satd status [--json]`: passes, what is running now (with progress), queued and failed jobs, and
//! rejected files, from the catalog. The JSON shape is a contract for scripts:
//! `{"schema": 1, "passes": [...], "rejected": [...], "jobs": [...]}` (running jobs carry
//! `progress`). A state directory without a catalog is an error, not an empty report.

use serde::Serialize;

use super::{load_config, Failure, Globals};
use crate::catalog::{Catalog, JobRow, JobState, PassRow, RejectedRow};

/// Version of the JSON shape; bumped when a field changes meaning or goes.
const STATUS_SCHEMA: u32 = 1;

#[derive(Serialize)]
struct StatusReport {
    schema: u32,
    passes: Vec<PassRow>,
    rejected: Vec<RejectedRow>,
    jobs: Vec<JobRow>,
}

pub fn run(globals: &Globals, json: bool) -> Result<(), Failure> {
    let config = load_config(globals)?;
    let catalog = Catalog::open_existing(&config.paths.state_dir).map_err(Failure::failed)?;
    let report = StatusReport {
        schema: STATUS_SCHEMA,
        passes: catalog.passes().map_err(Failure::failed)?,
        rejected: catalog.rejected().map_err(Failure::failed)?,
        jobs: catalog.jobs().map_err(Failure::failed)?,
    };
    if json {
        let text = serde_json::to_string_pretty(&report).map_err(|e| Failure::failed(anyhow::Error::from(e)))?;
        println!("{text}");
        return Ok(());
    }
    println!("catalog {}", catalog.path().display());
    println!("{} passes", report.passes.len());
    for p in &report.passes {
        println!(
            "  {:<40} {:>4} frames  {} .. {}  {:<12} v{}",
            p.id.as_str(),
            p.n_frames,
            p.start,
            p.end,
            p.status.as_str(),
            p.version
        );
    }
    let running: Vec<&JobRow> = report.jobs.iter().filter(|j| j.state == JobState::Running).collect();
    if !running.is_empty() {
        println!("{} running now", running.len());
        for j in running {
            println!(
                "  {:<40} {:>5.1}%  by {}  since {}  attempt {}{}",
                j.pass_id.as_str(),
                j.progress * 100.0,
                j.lease_owner.as_deref().unwrap_or("?"),
                j.started_at.map_or("-".to_string(), |t| t.to_string()),
                j.attempts,
                j.slurm_job_id.as_ref().map_or(String::new(), |id| format!("  slurm job {id}"))
            );
        }
    }
    let queued = report.jobs.iter().filter(|j| j.state == JobState::Queued).count();
    if queued > 0 {
        println!("{queued} queued");
    }
    let failed: Vec<&JobRow> = report.jobs.iter().filter(|j| j.state == JobState::Failed).collect();
    if !failed.is_empty() {
        println!("{} failed jobs", failed.len());
        for j in failed {
            println!(
                "  {:<40} attempt {}: {}",
                j.pass_id.as_str(),
                j.attempts,
                j.last_error.as_deref().unwrap_or("no error recorded")
            );
        }
    }
    if !report.rejected.is_empty() {
        println!("{} rejected", report.rejected.len());
        for r in &report.rejected {
            println!("  {}: {}", r.path.display(), r.reason);
        }
    }
    Ok(())
}
