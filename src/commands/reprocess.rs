//! `satd reprocess PASS_ID [--force]`: process one catalogued pass now, in the foreground, with a
//! progress bar and a summary.
//!
//! Coordination with a running daemon goes through the catalog's job lease, never around it: the
//! pass gets a job (or its existing queued/running one), and whoever holds the lease runs it. If
//! the daemon already runs it, this command follows its progress from the jobs table instead of
//! starting a second run; if the job is free, this command claims and runs it. A pass whose
//! inputs and configuration match its latest version is not processed again unless `--force`.
//!
//! Limitation: the catalog claims the oldest claimable job, so when older jobs are queued and no
//! daemon takes them, this command runs them first (announcing each) before reaching its own pass.
//! It always runs in the foreground on this machine; a job already handed to Slurm is left to the
//! daemon that follows it (this command says so and exits 1).

use std::sync::atomic::AtomicBool;
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::anyhow;

use super::progress::PassProgress;
use super::{exit, load_config, Failure, Globals};
use crate::catalog::{Catalog, JobState};
use crate::config::LogConfig;
use crate::daemon::logging::init_logging;
use crate::daemon::scheduler::{self, now_utc, JobContext, Outcome, LEASE};
use crate::group::PassId;
use crate::pipeline::Progress;
use crate::publish;

pub fn run(globals: &Globals, pass_id: &str, force: bool) -> Result<(), Failure> {
    let id = PassId::parse(pass_id).map_err(Failure::usage)?;
    let config = load_config(globals)?;
    run_with_config(&config, &id, force)
}

/// `reprocess` with an already resolved configuration (the demo's, rooted in its own folder).
pub fn run_with_config(config: &crate::config::Config, id: &PassId, force: bool) -> Result<(), Failure> {
    let id = id.clone();
    // Warnings only: info lines would tear the progress bar; the daemon's log has the detail.
    init_logging(&LogConfig { format: config.log.format, level: "warn".to_string() });
    let mut catalog = Catalog::open(&config.paths.state_dir).map_err(Failure::failed)?;
    let pass = catalog
        .pass(&id)
        .map_err(Failure::failed)?
        .ok_or_else(|| Failure::usage(anyhow!("no pass {id} in the catalog (see `satd status`)")))?;
    let pipeline = scheduler::pipeline_config(config);
    let key = scheduler::pass_key(&pass.inputs_hash, &pipeline);
    if !force {
        if let Some(latest) = publish::latest_key(&config.paths.output_dir, &id) {
            if latest.inputs_hash == key {
                println!(
                    "{id}: unchanged since v{} (same frames and configuration); nothing to do (--force to process anyway)",
                    latest.version
                );
                return Ok(());
            }
        }
    }
    let ctx = JobContext {
        state_dir: config.paths.state_dir.clone(),
        output_dir: config.paths.output_dir.clone(),
        pipeline: Arc::new(pipeline),
        owner: scheduler::owner_name("reprocess"),
        force,
    };
    let job_id = catalog.enqueue_job(&id, now_utc()).map_err(Failure::failed)?;
    let mut bar = PassProgress::on_stderr();
    let started = Instant::now();
    let stop = AtomicBool::new(false);
    loop {
        let job = catalog.job(job_id).map_err(Failure::failed)?;
        match job.state {
            state if state.is_final() => {
                // Someone else (the daemon) ran it to its end.
                bar.finish();
                return summarise_followed(&mut catalog, &id, &job, started);
            }
            JobState::Running if job.lease_until.is_some_and(|t| t.unix_us() > now_utc().unix_us()) => {
                let owner = job.lease_owner.as_deref().unwrap_or("another worker");
                bar.update(&Progress { stage: "running", fraction: job.progress, message: format!("run by {owner}") });
                std::thread::sleep(Duration::from_millis(250));
            }
            // Queued, or leased by a worker that stopped renewing: claim it.
            _ => {
                let Some(claimed) = catalog.claim_job(&ctx.owner, LEASE, now_utc()).map_err(Failure::failed)? else {
                    std::thread::sleep(Duration::from_millis(250));
                    continue;
                };
                if let Some(sid) = &claimed.slurm_job_id {
                    // Submitted by a Slurm-configured daemon: only a daemon follows batch jobs.
                    catalog.release_lease(claimed.id, &ctx.owner, now_utc()).map_err(Failure::failed)?;
                    bar.finish();
                    return Err(Failure::failed(anyhow!(
                        "pass {} runs as Slurm job {sid}; start `satd run` to follow and publish it, or `satd cancel` it",
                        claimed.pass_id
                    )));
                }
                if claimed.id != job_id {
                    bar.println(format!(
                        "processing the older queued pass {} first (job {})",
                        claimed.pass_id, claimed.id
                    ));
                }
                let outcome = scheduler::run_job(&ctx, &claimed, &stop, &mut |p| bar.update(p));
                if claimed.id == job_id {
                    bar.finish();
                    return summarise(&id, outcome, started);
                }
                bar.println(format!("  {}: {}", claimed.pass_id, describe(&outcome)));
            }
        }
    }
}

fn describe(outcome: &Outcome) -> String {
    match outcome {
        Outcome::Published(p) => format!("published v{} at {}", p.version, p.path.display()),
        Outcome::Unchanged { version } => format!("unchanged since v{version}"),
        Outcome::Insufficient { reason } => format!("insufficient data: {reason}"),
        Outcome::Failed { error, attempt } => format!("failed (attempt {attempt}): {error}"),
        Outcome::Interrupted => "interrupted".to_string(),
        Outcome::Superseded => "its frames changed meanwhile; queued again by the daemon".to_string(),
        Outcome::LeaseLost => "taken over by another worker".to_string(),
        Outcome::Cancelled => "cancelled (satd cancel)".to_string(),
        Outcome::Detached { slurm_job_id } => format!("left running as Slurm job {slurm_job_id}"),
    }
}

/// Prints the summary of a run we did ourselves and maps it to the exit code.
fn summarise(id: &PassId, outcome: Outcome, started: Instant) -> Result<(), Failure> {
    let total = started.elapsed().as_secs_f64();
    match outcome {
        Outcome::Published(p) => {
            println!("{id}: published v{} -> {}", p.version, p.path.display());
            println!("  frames: {} in, {} used for training", p.n_input_frames, p.n_training_frames);
            if let Some(r) = &p.report {
                let m = &r.metrics;
                if let (Some(psnr), Some(ssim)) = (m.mean_heldout_psnr, m.mean_heldout_ssim) {
                    println!("  held-out: PSNR {psnr:.2} dB, SSIM {ssim:.4}");
                }
                println!("  training: {} steps in {:.1} s", m.train_steps, m.train_wall_s);
                if let Some(step) = r.resumed_from_step {
                    println!("  resumed from the checkpoint at step {step}");
                }
                let stages: Vec<String> = r.timings.iter().map(|t| format!("{} {:.1} s", t.stage, t.seconds)).collect();
                println!("  stages: {}", stages.join(", "));
            }
            println!("  total {total:.1} s");
            Ok(())
        }
        Outcome::Unchanged { version } => {
            println!("{id}: unchanged since v{version}; nothing published ({total:.1} s)");
            Ok(())
        }
        Outcome::Insufficient { reason } => Err(Failure {
            code: exit::BAD_INPUT,
            error: anyhow!("{id}: insufficient data: {reason}"),
            already_reported: false,
        }),
        other => Err(Failure::failed(anyhow!("{id}: {}", describe(&other)))),
    }
}

/// The summary when the daemon ran the job while we watched.
fn summarise_followed(
    catalog: &mut Catalog,
    id: &PassId,
    job: &crate::catalog::JobRow,
    started: Instant,
) -> Result<(), Failure> {
    let total = started.elapsed().as_secs_f64();
    let pass = catalog.pass(id).map_err(Failure::failed)?;
    match (job.state, pass) {
        (JobState::Done, Some(p)) => {
            println!(
                "{id}: {} by {} (version {}, {total:.1} s)",
                p.status,
                job.lease_owner.as_deref().unwrap_or("the daemon"),
                p.version
            );
            Ok(())
        }
        _ => Err(Failure::failed(anyhow!(
            "{id}: {}: {}",
            job.state.as_str(),
            job.last_error.as_deref().unwrap_or("no reason recorded")
        ))),
    }
}
