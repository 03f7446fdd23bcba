//! `satd status [--json]`: passes, what is running now (with progress), queued and failed jobs, and
//! rejected files, from the catalog. The JSON shape is a contract for scripts:
//! `{"schema": 2, "daemon": {...}, "passes": [...], "rejected": [...], "jobs": [...]}`: `daemon` is
//! its last heartbeat and whether it is recent, a published pass carries its `output` folder and
//! headline `metrics`, a running job its `progress` and `eta_s`. A job's `state` is one of
//! `queued`, `running`, `done`, `failed`, `cancelled` (by `satd cancel`) or `interrupted` (satd
//! stopped under it). A state directory without a catalog is an error, not an empty report.

use std::path::{Path, PathBuf};

use serde::Serialize;

use super::{load_config, Failure, Globals};
use crate::catalog::{Catalog, JobRow, JobState, PassRow, RejectedRow};
use crate::daemon::health;
use crate::time::UtcTime;

/// Version of the JSON shape; bumped when a field changes meaning or goes. Version 2: jobs
/// stopped by `satd cancel` or by satd stopping are `cancelled` and `interrupted`, no longer
/// `failed`.
const STATUS_SCHEMA: u32 = 2;

#[derive(Serialize)]
struct StatusReport {
    schema: u32,
    /// The daemon's last heartbeat (`null` when none ever wrote one) and whether it is recent.
    daemon: Option<DaemonLiveness>,
    passes: Vec<PassEntry>,
    rejected: Vec<RejectedRow>,
    jobs: Vec<JobEntry>,
}

#[derive(Serialize)]
struct DaemonLiveness {
    /// The heartbeat is younger than `health::HEARTBEAT_STALE`.
    alive: bool,
    age_s: f64,
    #[serde(flatten)]
    beat: health::Heartbeat,
}

#[derive(Serialize)]
struct PassEntry {
    #[serde(flatten)]
    pass: PassRow,
    /// The newest published version's folder, when one exists.
    #[serde(skip_serializing_if = "Option::is_none")]
    output: Option<PathBuf>,
    /// Its headline figures (held-out PSNR/SSIM, rotation error, training time and steps).
    #[serde(skip_serializing_if = "Option::is_none")]
    metrics: Option<serde_json::Value>,
}

#[derive(Serialize)]
struct JobEntry {
    #[serde(flatten)]
    job: JobRow,
    /// A running job's remaining seconds at its rate so far (from 5 % progress on).
    #[serde(skip_serializing_if = "Option::is_none")]
    eta_s: Option<f64>,
}

/// The metrics of a published version that an operator scans for: the rest is in its manifest.
const HEADLINE_METRICS: [&str; 6] = [
    "mean_heldout_psnr",
    "mean_heldout_ssim",
    "mean_heldout_psnr_vs_truth",
    "rotation_error_deg",
    "train_wall_s",
    "train_steps",
];

/// The newest version of `pass` under `output_dir` (its `latest` link) and its headline metrics.
fn published(output_dir: &Path, pass: &PassRow) -> (Option<PathBuf>, Option<serde_json::Value>) {
    if pass.version == 0 {
        return (None, None);
    }
    let latest = output_dir.join(&pass.target).join(pass.id.as_str()).join("latest");
    let Ok(dir) = std::fs::canonicalize(&latest) else { return (None, None) };
    let metrics = std::fs::read(dir.join("manifest.json"))
        .ok()
        .and_then(|b| serde_json::from_slice::<serde_json::Value>(&b).ok())
        .map(|m| {
            let all = &m["metrics"];
            serde_json::Value::Object(
                HEADLINE_METRICS.iter().filter_map(|k| all.get(*k).map(|v| (k.to_string(), v.clone()))).collect(),
            )
        });
    (Some(dir), metrics)
}

fn eta(job: &JobRow, now: UtcTime) -> Option<f64> {
    if job.state != JobState::Running || job.progress < 0.05 || job.progress >= 1.0 {
        return None;
    }
    let elapsed = now.seconds_since(job.started_at?);
    (elapsed.is_finite() && elapsed >= 0.0).then(|| elapsed * (1.0 - job.progress) / job.progress)
}

pub fn run(globals: &Globals, json: bool) -> Result<(), Failure> {
    let config = load_config(globals)?;
    let catalog = Catalog::open_existing(&config.paths.state_dir).map_err(Failure::failed)?;
    let now = crate::daemon::scheduler::now_utc();
    let report = StatusReport {
        schema: STATUS_SCHEMA,
        daemon: health::read(&config.paths.state_dir).map(|beat| DaemonLiveness {
            alive: health::is_alive(&beat, now),
            age_s: now.seconds_since(beat.beat_at),
            beat,
        }),
        passes: catalog
            .passes()
            .map_err(Failure::failed)?
            .into_iter()
            .map(|pass| {
                let (output, metrics) = published(&config.paths.output_dir, &pass);
                PassEntry { pass, output, metrics }
            })
            .collect(),
        rejected: catalog.rejected().map_err(Failure::failed)?,
        jobs: catalog
            .jobs()
            .map_err(Failure::failed)?
            .into_iter()
            .map(|job| JobEntry { eta_s: eta(&job, now), job })
            .collect(),
    };
    if json {
        let text = serde_json::to_string_pretty(&report).map_err(|e| Failure::failed(anyhow::Error::from(e)))?;
        println!("{text}");
        return Ok(());
    }
    println!("catalog {}", catalog.path().display());
    match &report.daemon {
        Some(d) => println!(
            "daemon {} (pid {} on {}, last heartbeat {:.0} s ago){}",
            if d.alive { "running" } else { "not running" },
            d.beat.pid,
            d.beat.host,
            d.age_s,
            if d.alive && !d.beat.status.is_empty() { format!(": {}", d.beat.status) } else { String::new() }
        ),
        None => println!("daemon: no heartbeat (never run on this state directory)"),
    }
    println!("{} passes", report.passes.len());
    for p in report.passes.iter().map(|e| &e.pass) {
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
    let running: Vec<&JobEntry> = report.jobs.iter().filter(|j| j.job.state == JobState::Running).collect();
    if !running.is_empty() {
        println!("{} running now", running.len());
        for entry in running {
            let j = &entry.job;
            println!(
                "  {:<40} {:>5.1}%{}  by {}  since {}  attempt {}{}",
                j.pass_id.as_str(),
                j.progress * 100.0,
                entry.eta_s.map_or(String::new(), |s| format!(" (about {s:.0} s left)")),
                j.lease_owner.as_deref().unwrap_or("?"),
                j.started_at.map_or("-".to_string(), |t| t.to_string()),
                j.attempts,
                j.slurm_job_id.as_ref().map_or(String::new(), |id| format!("  slurm job {id}"))
            );
        }
    }
    let queued = report.jobs.iter().filter(|j| j.job.state == JobState::Queued).count();
    if queued > 0 {
        println!("{queued} queued");
    }
    let cancelled = report.jobs.iter().filter(|j| j.job.state == JobState::Cancelled).count();
    if cancelled > 0 {
        println!("{cancelled} cancelled by the operator");
    }
    let failed: Vec<&JobRow> = report.jobs.iter().map(|j| &j.job).filter(|j| j.state == JobState::Failed).collect();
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
