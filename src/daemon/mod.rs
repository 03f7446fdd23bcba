//! `satd run`: the daemon. Watches the drop folders, ingests complete files, waits for passes to
//! go quiet, runs their jobs on a bounded pool of worker threads, publishes, and retries failures
//! with back-off, until SIGTERM.
//!
//! Everything the daemon reacts to is one [`Event`], handled by one `match` in [`Daemon::run`]:
//! files settling (from the watcher thread), passes becoming ready (found on a
//! tick), jobs finishing (from worker threads), the tick itself, and shutdown (SIGTERM/SIGINT).
//! The loop's own state is small and rebuilt from the catalog at start-up (queued and leased jobs,
//! retry times of failed passes), so a restart after `kill -9` resumes where the catalog says,
//! and staging leftovers are removed before anything else happens.
//!
//! CPU-heavy work never runs on the async runtime: a job runs in `spawn_blocking` (at most
//! `daemon.max_concurrent_jobs` at once), intake of a batch of settled files too. Catalog calls on
//! the loop itself are single short transactions. With `daemon.executor = "slurm"` the blocking
//! task submits the pass as a batch job and follows it (see `slurm`) instead of training here;
//! everything else in the loop is the same.
//!
//! systemd (`Type=notify`): `READY=1` once the catalog is open, stale staging is cleaned and the
//! watches are in place; `STATUS=` says what runs; `WATCHDOG=1` is sent from the tick, so a loop
//! that hangs is restarted; `STOPPING=1` on SIGTERM, after which running jobs checkpoint and the
//! process exits.
//!
//! This module deliberately does not decode frames, group, train or write output files itself:
//! it calls `ingest::intake`, `catalog`, `daemon::scheduler` (and through it `pipeline` and
//! `publish`).

pub mod health;
pub mod logging;
pub mod scheduler;
pub mod slurm;
pub mod watch;

use std::collections::{BTreeSet, HashMap};
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use tokio::sync::mpsc::{unbounded_channel, UnboundedReceiver, UnboundedSender};

use crate::catalog::{Catalog, CatalogError, PassChange, PassStatus};
use crate::config::{Config, Executor};
use crate::group::PassId;
use crate::ingest::intake::{ingest_paths, IntakeError, IntakeOptions, RetryLater};
use crate::publish;
pub use scheduler::Outcome;
use scheduler::{now_utc, JobContext, LEASE};

/// Everything the daemon loop reacts to.
#[derive(Debug)]
pub enum Event {
    /// A file in a drop folder is complete (see `watch`).
    FileSettled(PathBuf),
    /// A pass has been quiet for the quiet period (or is left `ready` from before a restart).
    PassReady(PassId),
    /// A worker finished a pass's job.
    JobFinished(PassId, Outcome),
    /// Periodic: readiness, retries, claimable jobs, watchdog, status.
    Tick,
    /// SIGTERM or SIGINT.
    Shutdown,
}

/// Why the daemon could not start (once running, errors are logged and the loop goes on).
#[derive(Debug, thiserror::Error)]
pub enum DaemonError {
    #[error("{}: cannot create folder: {source}", .path.display())]
    Folder { path: PathBuf, source: std::io::Error },
    #[error(transparent)]
    Catalog(#[from] CatalogError),
    #[error("cleaning stale staging folders: {0}")]
    Staging(#[from] publish::PublishError),
    #[error(transparent)]
    Watch(#[from] watch::WatchError),
    #[error("starting the async runtime or signal handlers: {0}")]
    Runtime(std::io::Error),
    #[error("{}: another satd daemon runs on this state directory ({holder}); one daemon per state directory", .path.display())]
    AlreadyRunning { path: PathBuf, holder: String },
    #[error("{}: cannot take the daemon lock: {source}", .path.display())]
    Lock { path: PathBuf, source: std::io::Error },
}

/// The name of the lock file in the state directory that one daemon holds while it runs.
pub const DAEMON_LOCK_FILE: &str = "daemon.lock";

/// Takes the state directory's exclusive daemon lock, or says who holds it: two daemons on one
/// catalog would both claim and publish the same passes. The lock is an advisory `flock` on the
/// open file, so it goes with the process however that ends (no stale lock after a kill -9); the
/// file holds the holder's lease name for the message. One-shot commands (`ingest`, `reprocess`,
/// `status`) do not take it: they share the catalog with a running daemon by design.
fn take_daemon_lock(state_dir: &std::path::Path, owner: &str) -> Result<std::fs::File, DaemonError> {
    use std::io::{Read, Seek, Write};
    let path = state_dir.join(DAEMON_LOCK_FILE);
    let lock_err = |source| DaemonError::Lock { path: path.clone(), source };
    let mut file =
        std::fs::File::options().read(true).write(true).create(true).truncate(false).open(&path).map_err(lock_err)?;
    match file.try_lock() {
        Ok(()) => {}
        Err(std::fs::TryLockError::WouldBlock) => {
            let mut holder = String::new();
            let _ = file.read_to_string(&mut holder);
            let holder =
                if holder.trim().is_empty() { "holder unknown".to_string() } else { holder.trim().to_string() };
            return Err(DaemonError::AlreadyRunning { path, holder });
        }
        Err(std::fs::TryLockError::Error(e)) => return Err(lock_err(e)),
    }
    file.set_len(0).map_err(lock_err)?;
    file.rewind().map_err(lock_err)?;
    writeln!(file, "{owner}").map_err(lock_err)?;
    Ok(file)
}

/// Settled files ingested per intake call: bounds the time the loop spends away from other
/// events (shutdown, watchdog) when thousands of files arrive at once.
const INGEST_BATCH: usize = 256;

pub use slurm::Invocation;

/// A job running on a worker thread.
struct Running {
    stop: Arc<AtomicBool>,
    job_id: i64,
    started: Instant,
}

/// The loop's state.
struct Daemon {
    cfg: Arc<Config>,
    ctx: JobContext,
    /// Submits and follows Slurm jobs: every job when `daemon.executor = "slurm"`, and under the
    /// local executor the jobs a Slurm-configured run left behind (followed, not run twice).
    slurm: Arc<slurm::SlurmExecutor>,
    /// `None` only while an intake batch holds it on a blocking thread.
    catalog: Option<Catalog>,
    tx: UnboundedSender<Event>,
    pending_files: BTreeSet<PathBuf>,
    /// Files intake could not read just now (permissions, IO errors), with how often in a row:
    /// offered again after the rescan interval, doubling up to an hour.
    unreadable_files: HashMap<PathBuf, u32>,
    running: HashMap<PassId, Running>,
    /// When each failed pass may be tried again.
    retry_at: HashMap<PassId, Instant>,
    shutting_down: bool,
    watcher: Option<watch::DropWatcher>,
    watchdog: bool,
    status_line: String,
    n_published: u64,
    n_failed: u64,
    started_at: crate::time::UtcTime,
    /// When the heartbeat and metrics files are next rewritten.
    next_beat: Instant,
    /// When the files of unprocessed passes are next checked for presence.
    next_presence_check: Instant,
    /// Files found missing at the last check: forgotten if still missing at the next one, so a
    /// file renamed within a drop folder is ingested under its new name (and stays the same
    /// frame) before its old name is taken for gone.
    missing_once: BTreeSet<PathBuf>,
}

/// Runs the daemon until SIGTERM/SIGINT; see the module docs. Slurm jobs (if configured) run
/// `satd train-pass` with the configuration file `cfg.origin` names and no overrides; use
/// [`run_with`] to hand on the command line's `--set` overrides.
pub fn run(cfg: Config) -> Result<(), DaemonError> {
    let config_file = Some(PathBuf::from(&cfg.origin)).filter(|p| p.is_file());
    run_with(cfg, Invocation { config_file, overrides: Vec::new() })
}

/// [`run`], with how the daemon itself was configured, so batch jobs get the same configuration.
pub fn run_with(cfg: Config, invocation: Invocation) -> Result<(), DaemonError> {
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .max_blocking_threads(cfg.daemon.max_concurrent_jobs + 4)
        .thread_name("satd-rt")
        .enable_all()
        .build()
        .map_err(DaemonError::Runtime)?;
    runtime.block_on(run_async(cfg, invocation))
}

fn create_dir(path: &std::path::Path) -> Result<(), DaemonError> {
    std::fs::create_dir_all(path).map_err(|source| DaemonError::Folder { path: path.to_path_buf(), source })
}

async fn run_async(cfg: Config, invocation: Invocation) -> Result<(), DaemonError> {
    let cfg = Arc::new(cfg);
    for dir in [&cfg.paths.state_dir, &cfg.paths.output_dir, &cfg.paths.quarantine_dir] {
        create_dir(dir)?;
    }
    // Held until this function returns: the daemon's whole life.
    let _lock = take_daemon_lock(&cfg.paths.state_dir, &scheduler::owner_name("daemon"))?;
    let mut catalog = Catalog::open(&cfg.paths.state_dir)?;
    // Intake records frames and regroups in one transaction; the whole catalog is regrouped once
    // here for what no batch covers: changed `group` settings (`min_frames`, `max_gap_s`) and a
    // catalog an older satd left.
    for u in catalog.regroup(&cfg.group, scheduler::now_utc())?.updates {
        if u.change == PassChange::Created {
            tracing::info!(pass_id = %u.id, "pass_opened");
        }
    }
    let recovery = publish::recover_output_tree(&cfg.paths.output_dir)?;
    for removed in &recovery.removed {
        tracing::warn!(path = %removed.display(), "stale_staging_removed");
    }
    for (pass_dir, version) in &recovery.relinked {
        tracing::warn!(path = %pass_dir.display(), version, "latest_recovered");
    }
    for (path, reason) in &recovery.unreadable {
        tracing::error!(path = %path.display(), reason = %reason, "output_folder_unreadable");
    }
    // Slurm staging folders outlive daemons on purpose; only those of finished jobs go.
    for removed in slurm::clean_orphan_staging(&cfg.paths.output_dir, &catalog) {
        tracing::warn!(path = %removed.display(), "stale_staging_removed");
    }
    let slurm = Arc::new(slurm::SlurmExecutor::new(&cfg.slurm, invocation));
    let (tx, rx) = unbounded_channel();
    let ctx = JobContext {
        state_dir: cfg.paths.state_dir.clone(),
        output_dir: cfg.paths.output_dir.clone(),
        pipeline: Arc::new(scheduler::pipeline_config(&cfg)),
        owner: scheduler::owner_name("daemon"),
        force: false,
    };
    let mut daemon = Daemon {
        cfg: cfg.clone(),
        ctx,
        slurm,
        catalog: Some(catalog),
        tx: tx.clone(),
        pending_files: BTreeSet::new(),
        unreadable_files: HashMap::new(),
        running: HashMap::new(),
        retry_at: HashMap::new(),
        shutting_down: false,
        watcher: None,
        watchdog: sd_notify::watchdog_enabled().is_some(),
        status_line: String::new(),
        n_published: 0,
        n_failed: 0,
        started_at: now_utc(),
        next_beat: Instant::now(),
        next_presence_check: Instant::now() + Duration::from_secs_f64(cfg.watch.rescan_interval_s),
        missing_once: BTreeSet::new(),
    };
    daemon.restore_retries()?;

    let settled_tx = tx.clone();
    daemon.watcher = Some(watch::spawn(
        watch::WatchOptions {
            drops: cfg.drops.clone(),
            quarantine_dir: cfg.paths.quarantine_dir.clone(),
            state_dir: cfg.paths.state_dir.clone(),
            settle: Duration::from_secs_f64(cfg.watch.settle_s),
            rescan_interval: Duration::from_secs_f64(cfg.watch.rescan_interval_s),
        },
        move |path| {
            let _ = settled_tx.send(Event::FileSettled(path));
        },
    )?);
    spawn_signal_handler(tx.clone()).map_err(DaemonError::Runtime)?;
    let tick = Duration::from_secs_f64((cfg.daemon.quiet_period_s / 2.0).clamp(0.1, 1.0));
    let tick_tx = tx.clone();
    tokio::spawn(async move {
        let mut interval = tokio::time::interval(tick);
        interval.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
        loop {
            interval.tick().await;
            if tick_tx.send(Event::Tick).is_err() {
                break;
            }
        }
    });
    drop(tx);

    tracing::info!(
        owner = %daemon.ctx.owner,
        state_dir = %cfg.paths.state_dir.display(),
        output_dir = %cfg.paths.output_dir.display(),
        drops = ?cfg.drops.iter().map(|d| format!("{} ({:?})", d.path.display(), d.mode)).collect::<Vec<_>>(),
        max_concurrent_jobs = cfg.daemon.max_concurrent_jobs,
        executor = ?cfg.daemon.executor,
        settle_s = cfg.watch.settle_s,
        quiet_period_s = cfg.daemon.quiet_period_s,
        "daemon_started"
    );
    notify_systemd(&[sd_notify::NotifyState::Ready]);
    daemon.run(rx).await;
    if let Some(mut w) = daemon.watcher.take() {
        w.stop();
    }
    tracing::info!(n_published = daemon.n_published, n_failed = daemon.n_failed, "daemon_stopped");
    Ok(())
}

/// SIGTERM (systemd's stop) and SIGINT (Ctrl-C) both mean: checkpoint and exit.
fn spawn_signal_handler(tx: UnboundedSender<Event>) -> std::io::Result<()> {
    use tokio::signal::unix::{signal, SignalKind};
    let mut term = signal(SignalKind::terminate())?;
    let mut int = signal(SignalKind::interrupt())?;
    tokio::spawn(async move {
        loop {
            tokio::select! {
                _ = term.recv() => {}
                _ = int.recv() => {}
            }
            if tx.send(Event::Shutdown).is_err() {
                break;
            }
        }
    });
    Ok(())
}

/// sd_notify without a socket is a no-op; a failing socket must not stop the daemon.
fn notify_systemd(state: &[sd_notify::NotifyState<'_>]) {
    if let Err(e) = sd_notify::notify(state) {
        tracing::debug!(error = %e, "sd_notify failed");
    }
}

fn log_catalog_error(what: &str, e: &CatalogError) {
    tracing::error!(error = %e, during = what, "catalog_error");
}

impl Daemon {
    fn catalog(&mut self) -> &mut Catalog {
        // Only `ingest_pending` takes the catalog, and it puts it back before returning.
        self.catalog.as_mut().expect("the catalog is only lent out during intake")
    }

    /// The event loop: one match over [`Event`], then housekeeping that follows every event.
    async fn run(&mut self, mut rx: UnboundedReceiver<Event>) {
        // First round at once: jobs queued or leased before a restart resume without waiting.
        let _ = self.tx.send(Event::Tick);
        while let Some(event) = rx.recv().await {
            match event {
                Event::FileSettled(path) => {
                    if !self.shutting_down {
                        self.pending_files.insert(path);
                    }
                }
                Event::PassReady(id) => self.on_pass_ready(&id),
                Event::JobFinished(id, outcome) => self.on_job_finished(id, outcome),
                Event::Tick => self.on_tick(),
                Event::Shutdown => self.on_shutdown(),
            }
            if self.shutting_down {
                if self.running.is_empty() {
                    break;
                }
                continue;
            }
            // Intake waits until the queue is drained, so a burst of files is one batch.
            if !self.pending_files.is_empty() && rx.is_empty() {
                self.ingest_pending().await;
            }
            self.start_jobs();
        }
    }

    /// Failed passes with attempts left get their retry time back after a restart.
    fn restore_retries(&mut self) -> Result<(), CatalogError> {
        let passes = self.catalog().passes()?;
        let jobs = self.catalog().jobs()?;
        let now = now_utc();
        for pass in passes.iter().filter(|p| p.status == PassStatus::Failed) {
            if scheduler::cancelled(&jobs, pass) {
                continue;
            }
            let (n, last) = scheduler::failures(&jobs, pass);
            let Some(delay) = scheduler::retry_delay(n, &self.cfg.daemon) else {
                continue;
            };
            let elapsed_us = last.map_or(0, |t| now.unix_us().saturating_sub(t.unix_us()));
            let elapsed = Duration::from_micros(u64::try_from(elapsed_us).unwrap_or(0));
            self.retry_at.insert(pass.id.clone(), Instant::now() + delay.saturating_sub(elapsed));
        }
        Ok(())
    }

    fn on_tick(&mut self) {
        if self.watchdog {
            notify_systemd(&[sd_notify::NotifyState::Watchdog]);
        }
        if self.shutting_down {
            return;
        }
        let now = now_utc();
        let quiet_us = (self.cfg.daemon.quiet_period_s * 1e6) as i64;
        match self.catalog().passes() {
            Ok(passes) => {
                for p in passes {
                    let quiet = now.unix_us().saturating_sub(p.updated_at.unix_us()) >= quiet_us;
                    let ready = match p.status {
                        PassStatus::Open => quiet,
                        // Marked ready by an earlier run that stopped before queueing it.
                        PassStatus::Ready => true,
                        _ => false,
                    };
                    if ready {
                        let _ = self.tx.send(Event::PassReady(p.id));
                    }
                }
            }
            Err(e) => log_catalog_error("checking pass readiness", &e),
        }
        let due: Vec<PassId> =
            self.retry_at.iter().filter(|(_, at)| **at <= Instant::now()).map(|(id, _)| id.clone()).collect();
        for id in due {
            self.retry_at.remove(&id);
            match self.catalog().pass(&id) {
                // A pass reopened meanwhile has new content: the quiet period decides instead.
                Ok(Some(p)) if p.status == PassStatus::Failed => match self.catalog().enqueue_job(&id, now_utc()) {
                    Ok(job) => tracing::info!(pass_id = %id, job, "pass_retry_queued"),
                    Err(e) => log_catalog_error("queueing a retry", &e),
                },
                Ok(_) => {}
                Err(e) => log_catalog_error("reading a pass to retry", &e),
            }
        }
        if Instant::now() >= self.next_presence_check && self.catalog.is_some() {
            self.next_presence_check = Instant::now() + Duration::from_secs_f64(self.cfg.watch.rescan_interval_s);
            self.check_presence();
        }
        self.update_status();
        if Instant::now() >= self.next_beat {
            self.write_heartbeat();
            self.next_beat = Instant::now() + health::HEARTBEAT_EVERY;
        }
    }

    /// Forgets the frames of files that unprocessed passes need and that are gone at two checks in
    /// a row (a rescan interval apart): their passes regroup without them instead of failing on
    /// a missing file later. Only a file that is certainly absent counts; one that cannot be
    /// examined just now (permissions, IO errors) is left for a later check.
    fn check_presence(&mut self) {
        let paths = match self.catalog().unprocessed_frame_paths() {
            Ok(p) => p,
            Err(e) => return log_catalog_error("listing the frames passes still need", &e),
        };
        let missing: BTreeSet<PathBuf> = paths
            .into_iter()
            .filter(|p| std::fs::symlink_metadata(p).is_err_and(|e| e.kind() == std::io::ErrorKind::NotFound))
            .filter(|p| !self.pending_files.contains(p))
            .collect();
        let gone: Vec<PathBuf> = missing.intersection(&self.missing_once).cloned().collect();
        self.missing_once = missing.difference(&self.missing_once).cloned().collect();
        if gone.is_empty() {
            return;
        }
        let group = self.cfg.group.clone();
        match self.catalog().forget_vanished(&gone, &group, now_utc()) {
            Ok((forgotten, regrouped)) => {
                for p in &forgotten {
                    tracing::warn!(path = %p.display(), "file_vanished");
                }
                log_pass_updates(&regrouped.updates);
            }
            Err(e) => log_catalog_error("forgetting vanished files", &e),
        }
    }

    /// Rewrites `heartbeat.json` and `metrics.prom` in the state directory (see `health`).
    fn write_heartbeat(&mut self) {
        let beat = health::Heartbeat {
            pid: std::process::id(),
            host: crate::pipeline::host_name(),
            satd_version: env!("CARGO_PKG_VERSION").to_string(),
            git_commit: env!("SATD_GIT_COMMIT").to_string(),
            started_at: self.started_at,
            beat_at: now_utc(),
            status: self.status_line.clone(),
        };
        let cat = self.catalog();
        let rows = (|| Ok::<_, CatalogError>((cat.passes()?, cat.jobs()?, cat.rejected()?, cat.frame_count()?)))();
        let metrics = match rows {
            Ok((passes, jobs, rejected, n_frames)) => {
                health::render_metrics(&beat, &passes, &jobs, &rejected, n_frames)
            }
            Err(e) => return log_catalog_error("collecting metrics", &e),
        };
        if let Err(e) = health::write(&self.ctx.state_dir, &beat, &metrics) {
            tracing::warn!(error = %e, "heartbeat_write_failed");
        }
    }

    fn on_pass_ready(&mut self, id: &PassId) {
        if self.shutting_down {
            return;
        }
        let pass = match self.catalog().pass(id) {
            Ok(Some(p)) => p,
            Ok(None) => return,
            Err(e) => return log_catalog_error("reading a ready pass", &e),
        };
        if !matches!(pass.status, PassStatus::Open | PassStatus::Ready) {
            return;
        }
        let key = scheduler::pass_key(&pass.inputs_hash, &self.ctx.pipeline);
        let latest = publish::latest_key(&self.cfg.paths.output_dir, id);
        if latest.is_some_and(|l| l.inputs_hash == key && l.version == pass.version) {
            tracing::info!(pass_id = %id, version = pass.version, "pass_unchanged");
            if let Err(e) = self.catalog().set_pass_status(id, PassStatus::Done, now_utc()) {
                log_catalog_error("marking an unchanged pass done", &e);
            }
            return;
        }
        match self.catalog().enqueue_job(id, now_utc()) {
            Ok(job) => tracing::info!(
                pass_id = %id,
                target = %pass.target,
                n_frames = pass.n_frames,
                start = %pass.start,
                end = %pass.end,
                job,
                "pass_queued"
            ),
            Err(e) => log_catalog_error("queueing a pass", &e),
        }
    }

    /// Claims jobs (ours or queued by `satd reprocess`, or leased by a dead worker) while there
    /// is room in the pool.
    fn start_jobs(&mut self) {
        while self.running.len() < self.cfg.daemon.max_concurrent_jobs {
            let owner = self.ctx.owner.clone();
            let job = match self.catalog().claim_job(&owner, LEASE, now_utc()) {
                Ok(Some(job)) => job,
                Ok(None) => return,
                Err(e) => return log_catalog_error("claiming a job", &e),
            };
            if self.running.contains_key(&job.pass_id) {
                // Our own worker's lease lapsed and we re-claimed it: the worker still runs it.
                tracing::warn!(pass_id = %job.pass_id, job = job.id, "job_reclaimed_while_running");
                return;
            }
            tracing::info!(pass_id = %job.pass_id, job = job.id, attempt = job.attempts, "job_started");
            let stop = Arc::new(AtomicBool::new(false));
            self.running
                .insert(job.pass_id.clone(), Running { stop: stop.clone(), job_id: job.id, started: Instant::now() });
            let ctx = self.ctx.clone();
            let tx = self.tx.clone();
            let slurm =
                (self.cfg.daemon.executor == Executor::Slurm || job.slurm_job_id.is_some()).then(|| self.slurm.clone());
            tokio::task::spawn_blocking(move || {
                // A panic in a stage is this pass's failure, not the daemon's.
                let outcome = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| match &slurm {
                    Some(slurm) => slurm::run_job(&ctx, &job, &stop, slurm),
                    None => scheduler::run_job(&ctx, &job, &stop, &mut |_| {}),
                }))
                .unwrap_or_else(|panic| {
                    let what = panic
                        .downcast_ref::<String>()
                        .cloned()
                        .or_else(|| panic.downcast_ref::<&str>().map(|s| s.to_string()))
                        .unwrap_or_else(|| "unknown panic".to_string());
                    let error = format!("internal error (panic): {what}");
                    if let Ok(mut c) = Catalog::open(&ctx.state_dir) {
                        let _ = c.fail_job(job.id, &ctx.owner, &error, now_utc());
                    }
                    Outcome::Failed { error, attempt: job.attempts }
                });
                let _ = tx.send(Event::JobFinished(job.pass_id.clone(), outcome));
            });
        }
    }

    fn on_job_finished(&mut self, id: PassId, outcome: Outcome) {
        let running = self.running.remove(&id);
        let job = running.as_ref().map_or(0, |r| r.job_id);
        let secs = running.map_or(0.0, |r| r.started.elapsed().as_secs_f64());
        match outcome {
            Outcome::Published(p) => {
                self.n_published += 1;
                let s = &p.summary;
                for (stage, seconds) in &s.timings {
                    tracing::info!(pass_id = %id, target = %p.target, stage = %stage, duration_s = seconds, "stage_done");
                }
                tracing::info!(
                    pass_id = %id,
                    target = %p.target,
                    version = p.version,
                    path = %p.path.display(),
                    n_input_frames = p.n_input_frames,
                    n_training_frames = p.n_training_frames,
                    duration_s = p.wall_s,
                    heldout_psnr_db = s.metric("mean_heldout_psnr"),
                    heldout_ssim = s.metric("mean_heldout_ssim"),
                    train_steps = s.metric("train_steps").map(|v| v as u64),
                    train_wall_s = s.metric("train_wall_s"),
                    resumed_from_step = s.resumed_from_step,
                    slurm_job_id = p.slurm_job_id.as_deref(),
                    job,
                    "pass_published"
                );
            }
            Outcome::Unchanged { version } => {
                tracing::info!(pass_id = %id, version, job, "pass_unchanged")
            }
            Outcome::Insufficient { reason } => {
                tracing::warn!(pass_id = %id, reason = %reason, job, "pass_insufficient")
            }
            Outcome::Failed { error, attempt } => {
                self.n_failed += 1;
                let (n_failures, retry) = self.schedule_retry(&id);
                tracing::error!(
                    pass_id = %id,
                    target = %id.target(),
                    error = %error,
                    attempt = n_failures,
                    max_attempts = self.cfg.daemon.max_attempts,
                    final_failure = retry.is_none(),
                    retry_in_s = retry.map(|d| d.as_secs_f64()),
                    duration_s = secs,
                    job,
                    job_claims = attempt,
                    "pass_failed"
                );
            }
            Outcome::Interrupted => {
                tracing::info!(pass_id = %id, job, duration_s = secs, "job_interrupted")
            }
            Outcome::Superseded => tracing::info!(pass_id = %id, job, "job_superseded"),
            Outcome::LeaseLost => tracing::warn!(pass_id = %id, job, "job_lease_lost"),
            Outcome::Cancelled => tracing::info!(pass_id = %id, job, duration_s = secs, "pass_cancelled"),
            Outcome::Detached { slurm_job_id } => {
                tracing::info!(pass_id = %id, job, slurm_job_id = %slurm_job_id, "job_detached")
            }
        }
        self.update_status();
    }

    /// Counts the failures of a failed pass's current content and schedules its next attempt if
    /// it has attempts left. Returns (failures so far, delay until the retry).
    fn schedule_retry(&mut self, id: &PassId) -> (u32, Option<Duration>) {
        let pass = match self.catalog().pass(id) {
            Ok(Some(p)) => p,
            Ok(None) => return (0, None),
            Err(e) => {
                log_catalog_error("reading a failed pass", &e);
                return (0, None);
            }
        };
        let jobs = match self.catalog().jobs() {
            Ok(j) => j,
            Err(e) => {
                log_catalog_error("reading jobs", &e);
                return (0, None);
            }
        };
        let (n, _) = scheduler::failures(&jobs, &pass);
        // A pass reopened meanwhile (status open) is queued by its quiet period instead; a
        // cancelled one waits for the operator.
        if pass.status != PassStatus::Failed || scheduler::cancelled(&jobs, &pass) {
            return (n, None);
        }
        let delay = scheduler::retry_delay(n, &self.cfg.daemon);
        if let Some(d) = delay {
            self.retry_at.insert(id.clone(), Instant::now() + d);
        }
        (n, delay)
    }

    fn on_shutdown(&mut self) {
        if self.shutting_down {
            return;
        }
        self.shutting_down = true;
        tracing::info!(
            n_running = self.running.len(),
            n_pending_files = self.pending_files.len(),
            "shutdown_requested"
        );
        let status = format!("stopping: checkpointing {} job(s)", self.running.len());
        notify_systemd(&[sd_notify::NotifyState::Stopping, sd_notify::NotifyState::Status(&status)]);
        // Files not yet ingested are found again by the start-up scan: nothing is lost.
        if let Some(mut w) = self.watcher.take() {
            w.stop();
        }
        for r in self.running.values() {
            r.stop.store(true, Ordering::SeqCst);
        }
    }

    /// Ingests one batch of settled files on a blocking thread.
    async fn ingest_pending(&mut self) {
        let batch: Vec<PathBuf> = self.pending_files.iter().take(INGEST_BATCH).cloned().collect();
        for p in &batch {
            self.pending_files.remove(p);
        }
        // A file moved away after settling is simply gone; intake would call it an operator error.
        let batch: Vec<PathBuf> = batch.into_iter().filter(|p| p.exists()).collect();
        if batch.is_empty() {
            return;
        }
        let Some(mut catalog) = self.catalog.take() else {
            return;
        };
        let opts = IntakeOptions {
            reader: self.cfg.reader.clone(),
            group: self.cfg.group.clone(),
            quarantine_dir: self.cfg.paths.quarantine_dir.clone(),
            link_roots: self.cfg.drops.iter().map(|d| d.path.clone()).collect(),
            follow_links_outside: self.cfg.watch.follow_links_outside,
        };
        let paths = batch.clone();
        let joined = tokio::task::spawn_blocking(move || {
            let r = ingest_paths(&mut catalog, &paths, &opts);
            (catalog, r)
        })
        .await;
        let (catalog, result) = match joined {
            Ok(pair) => pair,
            Err(e) => {
                // The catalog went down with the panicking thread; open a new connection.
                tracing::error!(error = %e, "intake panicked");
                match Catalog::open(&self.cfg.paths.state_dir) {
                    Ok(c) => self.catalog = Some(c),
                    Err(e) => log_catalog_error("reopening after an intake panic", &e),
                }
                return;
            }
        };
        self.catalog = Some(catalog);
        match result {
            Ok(s) => {
                tracing::info!(
                    n_files = batch.len(),
                    n_new_frames = s.n_new_frames,
                    n_unchanged = s.n_unchanged,
                    n_duplicates = s.n_duplicates,
                    n_rejected = s.n_rejected,
                    n_passes = s.passes.len(),
                    scan_s = s.timings.scan_s,
                    read_s = s.timings.read_s,
                    write_s = s.timings.write_s,
                    regroup_s = s.timings.regroup_s,
                    "ingested"
                );
                for r in &s.rejected {
                    match &r.quarantined_to {
                        Some(q) => tracing::warn!(
                            path = %r.path.display(),
                            reason = %r.reason,
                            quarantined_to = %q.display(),
                            "file_quarantined"
                        ),
                        // Incomplete (a writer may still finish it) or the quarantine is on
                        // another filesystem: recorded, left where it is.
                        None => tracing::warn!(path = %r.path.display(), reason = %r.reason, "file_rejected_in_place"),
                    }
                }
                for w in &s.warnings {
                    tracing::warn!(warning = %w, "ingest_warning");
                }
                for p in &batch {
                    if !s.retry.iter().any(|r| &r.path == p) {
                        self.unreadable_files.remove(p);
                    }
                }
                for RetryLater { path: p, reason } in s.retry {
                    let n = self.unreadable_files.entry(p.clone()).or_insert(0);
                    *n += 1;
                    let delay = (self.cfg.watch.rescan_interval_s * 2f64.powi(*n as i32 - 1)).min(3600.0);
                    tracing::warn!(path = %p.display(), %reason, attempt = *n, retry_in_s = delay, "ingest_retry_scheduled");
                    let tx = self.tx.clone();
                    tokio::spawn(async move {
                        tokio::time::sleep(Duration::from_secs_f64(delay)).await;
                        let _ = tx.send(Event::FileSettled(p));
                    });
                }
                log_pass_updates(&s.pass_updates);
            }
            Err(IntakeError::Input { path, source }) => {
                // Vanished between the check and intake: retry the rest of the batch without it.
                tracing::warn!(path = %path.display(), error = %source, "ingest_skipped");
                self.pending_files.extend(batch.into_iter().filter(|p| *p != path));
            }
            Err(e) => {
                tracing::error!(error = %e, n_files = batch.len(), "ingest_failed");
                // Left for the next rescan, which finds the files again.
            }
        }
    }

    fn update_status(&mut self) {
        let running: Vec<&str> = self.running.keys().map(|k| k.as_str()).collect();
        let line = format!(
            "{} running{}; {} files pending; {} published, {} failed since start",
            running.len(),
            if running.is_empty() { String::new() } else { format!(" ({})", running.join(", ")) },
            self.pending_files.len(),
            self.n_published,
            self.n_failed
        );
        if line != self.status_line {
            notify_systemd(&[sd_notify::NotifyState::Status(&line)]);
            self.status_line = line;
        }
    }
}

/// One log line per pass a regroup opened, reopened or superseded.
fn log_pass_updates(updates: &[crate::catalog::PassUpdate]) {
    for u in updates {
        match u.change {
            PassChange::Created => tracing::info!(pass_id = %u.id, "pass_opened"),
            PassChange::Reopened { was } => tracing::info!(pass_id = %u.id, was = %was, "pass_reopened"),
            PassChange::Superseded => tracing::info!(pass_id = %u.id, "pass_superseded"),
            PassChange::FramesChanged | PassChange::Unchanged => {}
        }
    }
}
