//! `satd status [--json]`: passes, jobs and rejected files from the catalog. The JSON shape is a
//! contract for scripts: `{"passes": [...], "rejected": [...], "jobs": [...]}`.

use serde::Serialize;

use super::{load_config, Failure, Globals};
use crate::catalog::{Catalog, JobRow, PassRow, RejectedRow};

#[derive(Serialize)]
struct StatusReport {
    passes: Vec<PassRow>,
    rejected: Vec<RejectedRow>,
    jobs: Vec<JobRow>,
}

pub fn run(globals: &Globals, json: bool) -> Result<(), Failure> {
    let config = load_config(globals)?;
    let catalog = Catalog::open(&config.paths.state_dir).map_err(Failure::failed)?;
    let report = StatusReport {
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
    if !report.jobs.is_empty() {
        println!("{} jobs", report.jobs.len());
        for j in &report.jobs {
            println!("  {}", serde_json::to_string(j).unwrap_or_default());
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
