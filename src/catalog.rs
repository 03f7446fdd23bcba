//! The SQLite catalog in the state directory: every frame ever seen, the passes they form, the
//! files rejected at intake, and the processing jobs with their leases.
//!
//! One file, `<state_dir>/catalog.sqlite`, in WAL mode with a 10 s busy timeout, because the daemon
//! and a foreground `satd reprocess` (or `satd status`) open it at the same time. Every write runs
//! in a `BEGIN IMMEDIATE` transaction: it takes the write lock up front, so a second writer waits
//! in the busy handler instead of failing half-way with a stale snapshot. The schema is versioned
//! by `PRAGMA user_version` and upgraded by the ordered [`MIGRATIONS`]; a database written by a
//! newer satd is refused rather than guessed at.
//!
//! Pass identity across regroupings is decided here (grouping itself is a pure function of the
//! current frames, see [`crate::group`]): a new grouping's pass keeps the id of the existing pass
//! of the same target it shares most frames with, so a late frame that arrives *earlier* than a
//! pass's first frame does not rename the pass, its output folder, or lose its version counter.
//!
//! This module deliberately does not read frame files, decide when a pass is ready, or run jobs:
//! it records what `ingest`, `group` and the daemon decided. It reads the wall clock only to stamp
//! `ingested_at`/`at` columns; anything that drives a decision (leases, regrouping) takes `now`.

use std::collections::{BTreeMap, HashMap, HashSet};
use std::fmt;
use std::path::{Path, PathBuf};
use std::str::FromStr;
use std::time::{Duration, SystemTime, UNIX_EPOCH};

use rusqlite::{params, Connection, OptionalExtension, TransactionBehavior};
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use crate::frame::{Frame, SourceFormat};
use crate::group::{into_passes, GroupConfig, GroupInput, Grouping, Pass, PassId, RejectReason, Rejected};
use crate::time::UtcTime;

/// The catalog's file name inside the state directory.
pub const CATALOG_FILE: &str = "catalog.sqlite";

/// How long a connection waits for another process's write lock before giving up.
pub const BUSY_TIMEOUT: Duration = Duration::from_secs(10);

/// Schema migrations, in order: `MIGRATIONS[i]` upgrades `user_version` i to i + 1. Append only;
/// never edit a released entry.
///
/// Version 1 tables:
/// - `frames`: one row per frame of an input file, unique by (`path`, `frame_in_file`). `size` and
///   `mtime_ns` are the file's at ingest (the cheap "unchanged" test), `sha256` the whole file's.
///   `status` is what the last grouping said: `ok` (in a pass), `rejected` (no time or target) or
///   `duplicate` (same content as a lower frame id); `reason` says why for the latter two.
/// - `passes`: `id` is the [`PassId`]; `status` one of [`PassStatus`]; `version` counts published
///   versions (0 = never published) and survives a reopen; `inputs_hash` is the SHA-256 of the
///   member frames' content keys in pass order, so an unchanged pass is never processed twice.
/// - `pass_frames`: membership; a frame is in at most one pass.
/// - `rejected_files`: files that could not be read at all, where they were moved, and why. Rows
///   with `quarantined_to` NULL are files that could not be moved; their `size`/`mtime_ns` keep
///   intake from retrying them until they change.
/// - `jobs`: processing requests for a pass. `state` is `queued`, `running`, `done` or `failed`;
///   a `running` job is leased to `lease_owner` until `lease_until_us`; after that any worker may
///   claim it again (`attempts` counts claims). `inputs_hash` is the pass's at enqueue time, so a
///   result computed from frames that changed meanwhile can be recognised. At most one queued or
///   running job per pass.
///
/// Version 3 adds `frame_path_history`: the paths a frame had before its file was renamed or
/// moved (a frame is its content; its path is where the content was last seen).
///
/// Version 2 (the Slurm executor) adds to `jobs`: `slurm_job_id`, the batch job running it (set
/// right after `sbatch`, so a restarted daemon re-attaches instead of submitting twice);
/// `staging_dir`, the folder that job writes into; and `cancel_requested`, set by `satd cancel`
/// for a running job, which its worker turns into `scancel` (or a cooperative stop) and records.
pub const MIGRATIONS: &[&str] = &[
    r#"
CREATE TABLE frames (
    id             INTEGER PRIMARY KEY,
    path           TEXT    NOT NULL,
    frame_in_file  INTEGER NOT NULL,
    size           INTEGER NOT NULL,
    mtime_ns       INTEGER NOT NULL,
    sha256         TEXT    NOT NULL,
    format         TEXT,
    width          INTEGER NOT NULL,
    height         INTEGER NOT NULL,
    time_us        INTEGER,
    target         TEXT,
    meta_json      TEXT    NOT NULL,
    status         TEXT    NOT NULL DEFAULT 'ok' CHECK (status IN ('ok', 'rejected', 'duplicate')),
    reason         TEXT,
    ingested_at_us INTEGER NOT NULL,
    UNIQUE (path, frame_in_file)
);
CREATE TABLE passes (
    id            TEXT    PRIMARY KEY,
    target        TEXT    NOT NULL,
    start_us      INTEGER NOT NULL,
    end_us        INTEGER NOT NULL,
    n_frames      INTEGER NOT NULL,
    status        TEXT    NOT NULL CHECK (status IN
                      ('open', 'ready', 'queued', 'running', 'done', 'failed', 'insufficient', 'superseded')),
    version       INTEGER NOT NULL DEFAULT 0,
    inputs_hash   TEXT    NOT NULL,
    updated_at_us INTEGER NOT NULL
);
CREATE TABLE pass_frames (
    pass_id  TEXT    NOT NULL REFERENCES passes(id) ON DELETE CASCADE,
    frame_id INTEGER NOT NULL REFERENCES frames(id) ON DELETE CASCADE,
    PRIMARY KEY (pass_id, frame_id)
);
CREATE UNIQUE INDEX pass_frames_one_pass_per_frame ON pass_frames(frame_id);
CREATE TABLE rejected_files (
    id             INTEGER PRIMARY KEY,
    path           TEXT    NOT NULL,
    size           INTEGER,
    mtime_ns       INTEGER,
    reason         TEXT    NOT NULL,
    quarantined_to TEXT,
    at_us          INTEGER NOT NULL
);
CREATE INDEX rejected_files_path ON rejected_files(path);
CREATE TABLE jobs (
    id             INTEGER PRIMARY KEY,
    pass_id        TEXT    NOT NULL REFERENCES passes(id) ON DELETE CASCADE,
    inputs_hash    TEXT    NOT NULL,
    state          TEXT    NOT NULL CHECK (state IN ('queued', 'running', 'done', 'failed')),
    attempts       INTEGER NOT NULL DEFAULT 0,
    last_error     TEXT,
    lease_owner    TEXT,
    lease_until_us INTEGER,
    progress       REAL    NOT NULL DEFAULT 0,
    created_at_us  INTEGER NOT NULL,
    started_at_us  INTEGER,
    finished_at_us INTEGER
);
CREATE INDEX jobs_by_state ON jobs(state, id);
CREATE UNIQUE INDEX jobs_one_active_per_pass ON jobs(pass_id) WHERE state IN ('queued', 'running');
"#,
    r#"
ALTER TABLE jobs ADD COLUMN slurm_job_id TEXT;
ALTER TABLE jobs ADD COLUMN staging_dir TEXT;
ALTER TABLE jobs ADD COLUMN cancel_requested INTEGER NOT NULL DEFAULT 0;
"#,
    r#"
CREATE TABLE frame_path_history (
    frame_id INTEGER NOT NULL REFERENCES frames(id) ON DELETE CASCADE,
    path     TEXT    NOT NULL,
    until_us INTEGER NOT NULL
);
CREATE INDEX frame_path_history_by_frame ON frame_path_history(frame_id);
CREATE INDEX frames_by_content ON frames(sha256, frame_in_file);
"#,
];

/// The schema version this build writes.
pub const SCHEMA_VERSION: i64 = MIGRATIONS.len() as i64;

/// Why a catalog operation failed. Every variant names the database file.
#[derive(Debug, thiserror::Error)]
pub enum CatalogError {
    #[error("catalog {}: cannot create the state directory: {source}", .path.display())]
    StateDir { path: PathBuf, source: std::io::Error },
    #[error(
        "catalog {}: no catalog here; nothing was ever ingested into this state directory (check \
         --state-dir or paths.state_dir)",
        .path.display()
    )]
    Missing { path: PathBuf },
    #[error("catalog {}: {context}: {source}", .path.display())]
    Sqlite { path: PathBuf, context: &'static str, source: rusqlite::Error },
    #[error(
        "catalog {}: schema version {found} is newer than the {known} this satd knows; \
         upgrade satd or point --state-dir elsewhere",
        .path.display()
    )]
    NewerSchema { path: PathBuf, found: i64, known: i64 },
    #[error("catalog {}: path {} is not valid UTF-8 and cannot be catalogued", .path.display(), .file.display())]
    NonUtf8Path { path: PathBuf, file: PathBuf },
    #[error("catalog {}: no pass {id}", .path.display())]
    NoSuchPass { path: PathBuf, id: String },
    #[error("catalog {}: job {job} is not running under a lease held by '{owner}'", .path.display())]
    LeaseLost { path: PathBuf, job: i64, owner: String },
    #[error("catalog {}: unexpected value in the database: {what}", .path.display())]
    Corrupt { path: PathBuf, what: String },
}

/// Attaches the database path and a short description of the operation to SQLite errors.
trait Ctx<T> {
    fn ctx(self, path: &Path, context: &'static str) -> Result<T, CatalogError>;
}

impl<T> Ctx<T> for Result<T, rusqlite::Error> {
    fn ctx(self, path: &Path, context: &'static str) -> Result<T, CatalogError> {
        self.map_err(|source| CatalogError::Sqlite { path: path.to_path_buf(), context, source })
    }
}

/// A frame's row id.
pub type FrameId = i64;
/// A job's row id.
pub type JobId = i64;

/// Size and modification time of a file, the cheap test for "unchanged since last ingest".
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct FileStamp {
    pub size: u64,
    pub mtime_ns: i64,
}

impl FileStamp {
    /// The stamp of a file's metadata (modification time 0 where the filesystem has none).
    pub fn of(md: &std::fs::Metadata) -> FileStamp {
        let mtime_ns = md
            .modified()
            .ok()
            .and_then(|t| t.duration_since(UNIX_EPOCH).ok())
            .map_or(0, |d| i64::try_from(d.as_nanos()).unwrap_or(i64::MAX));
        FileStamp { size: md.len(), mtime_ns }
    }
}

/// One frame to record.
#[derive(Clone, Debug, PartialEq)]
pub struct FrameRow {
    pub path: PathBuf,
    pub frame_in_file: u32,
    pub stamp: FileStamp,
    /// SHA-256 of the whole file, lowercase hex.
    pub sha256: String,
    pub format: Option<SourceFormat>,
    pub width: u32,
    pub height: u32,
    pub time: Option<UtcTime>,
    /// Target exactly as the header gave it.
    pub target: Option<String>,
    /// The frame's `FrameMeta` as JSON.
    pub meta_json: String,
}

impl FrameRow {
    /// The row for a frame read from a file with the given stamp and hash.
    pub fn from_frame(frame: &Frame, stamp: FileStamp, sha256: &str) -> FrameRow {
        FrameRow {
            path: frame.meta.path.clone(),
            frame_in_file: frame.meta.index_in_file,
            stamp,
            sha256: sha256.to_string(),
            format: frame.meta.format,
            width: u32::try_from(frame.width).unwrap_or(u32::MAX),
            height: u32::try_from(frame.height).unwrap_or(u32::MAX),
            time: frame.meta.time,
            target: frame.meta.target.clone(),
            meta_json: meta_json(&frame.meta),
        }
    }
}

/// A frame's metadata as the catalog stores it. Every frame of a multi-frame file has the same
/// header, so only the file's first frame stores it: a cube of 5000 planes under a header of 1000
/// cards otherwise filled 290 MB of catalog from a 95 KB file.
fn meta_json(meta: &crate::frame::FrameMeta) -> String {
    let text = if meta.index_in_file > 0 && !meta.header.is_empty() {
        let mut without_header = meta.clone();
        without_header.header = std::sync::Arc::from([]);
        serde_json::to_string(&without_header)
    } else {
        serde_json::to_string(meta)
    };
    // FrameMeta has only string keys and finite-or-null numbers; "{}" is a safe fallback.
    text.unwrap_or_else(|_| "{}".to_string())
}

/// What [`CatalogTx::record_frame`] did.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum FrameChange {
    /// A frame not seen before.
    New,
    /// Same path, frame index, content hash and metadata as recorded (at most the file's stamp
    /// was refreshed).
    Unchanged,
    /// The file changed since it was recorded; the row (and its id) now describes the new content.
    Updated,
    /// The same content under a new path, whose old file is gone (renamed or moved): the row,
    /// its id and its pass moved with it, and the old path is in its history.
    Moved,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Recorded {
    pub id: FrameId,
    pub change: FrameChange,
}

/// A frame's grouping status.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum FrameStatus {
    Ok,
    Rejected,
    Duplicate,
}

/// A catalogued frame, as the pipeline reads it back (and a Slurm job's spec file carries it).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct FrameRecord {
    pub id: FrameId,
    pub path: PathBuf,
    pub frame_in_file: u32,
    pub sha256: String,
    pub format: Option<String>,
    pub width: u32,
    pub height: u32,
    pub time: Option<UtcTime>,
    pub target: Option<String>,
    pub status: FrameStatus,
    pub reason: Option<String>,
    #[serde(skip)]
    pub meta_json: String,
}

/// The life of a pass.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum PassStatus {
    /// Frames may still arrive.
    Open,
    /// Quiet long enough (or closed by a marker): to be queued.
    Ready,
    Queued,
    Running,
    /// Published; `version` counts the publications.
    Done,
    Failed,
    /// Fewer frames than `group.min_frames`: "insufficient data", not processed.
    Insufficient,
    /// Its frames now belong to other passes (a merge) or to none; kept so published versions
    /// stay traceable.
    Superseded,
}

impl PassStatus {
    pub fn as_str(self) -> &'static str {
        match self {
            PassStatus::Open => "open",
            PassStatus::Ready => "ready",
            PassStatus::Queued => "queued",
            PassStatus::Running => "running",
            PassStatus::Done => "done",
            PassStatus::Failed => "failed",
            PassStatus::Insufficient => "insufficient",
            PassStatus::Superseded => "superseded",
        }
    }
}

impl fmt::Display for PassStatus {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

impl FromStr for PassStatus {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Ok(match s {
            "open" => PassStatus::Open,
            "ready" => PassStatus::Ready,
            "queued" => PassStatus::Queued,
            "running" => PassStatus::Running,
            "done" => PassStatus::Done,
            "failed" => PassStatus::Failed,
            "insufficient" => PassStatus::Insufficient,
            "superseded" => PassStatus::Superseded,
            other => return Err(format!("unknown pass status '{other}'")),
        })
    }
}

/// A pass as `satd status --json` shows it: `{"id","target","n_frames","start","end","status",
/// "version"}` with ISO times. `inputs_hash` and `updated_at` are for the daemon and not printed.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct PassRow {
    pub id: PassId,
    pub target: String,
    pub n_frames: usize,
    pub start: UtcTime,
    pub end: UtcTime,
    pub status: PassStatus,
    pub version: u32,
    #[serde(skip)]
    pub inputs_hash: String,
    #[serde(skip)]
    pub updated_at: UtcTime,
}

/// A file or frame that is in no pass, for `satd status`. File-level rejections (unreadable
/// files) have no `frame_in_file`; grouping rejections (no time, no target, duplicate) have one.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct RejectedRow {
    pub path: PathBuf,
    pub reason: String,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub frame_in_file: Option<u32>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub quarantined_to: Option<PathBuf>,
    pub at: UtcTime,
}

/// How [`Catalog::apply_grouping`] changed a pass.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum PassChange {
    Created,
    /// Same frames with the same content as before (its status may still move between `open` and
    /// `insufficient` when `min_frames` changed).
    Unchanged,
    /// Frames joined, left or changed content in a pass that had not been processed.
    FramesChanged,
    /// Frames joined, left or changed content in a pass that had been queued, processed or
    /// failed: it is `open`
    /// (or `insufficient`) again, version counter kept, and the next publish is a new version.
    Reopened {
        was: PassStatus,
    },
    /// No frames left (merged into another pass, or its files were rejected).
    Superseded,
}

#[derive(Clone, Debug, PartialEq, Eq)]
pub struct PassUpdate {
    pub id: PassId,
    pub change: PassChange,
}

/// What [`Catalog::regroup`] did.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Regrouped {
    /// Every pass the grouping touched, by id.
    pub updates: Vec<PassUpdate>,
    /// Frames in no pass, by frame id, with the reason.
    pub rejected: Vec<Rejected>,
}

/// The state of a processing job.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum JobState {
    Queued,
    Running,
    Done,
    Failed,
}

impl FromStr for JobState {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Ok(match s {
            "queued" => JobState::Queued,
            "running" => JobState::Running,
            "done" => JobState::Done,
            "failed" => JobState::Failed,
            other => return Err(format!("unknown job state '{other}'")),
        })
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
    /// The pass had a queued job: it is failed with [`CANCELLED`] at once.
    Dequeued(JobId),
    /// The pass's job is running: its worker stops it (scancel for Slurm) and records it.
    Requested(JobId),
    /// Nothing queued or running for this pass.
    NothingToCancel,
}

/// The error recorded for a job stopped by `satd cancel`. Not retried.
pub const CANCELLED: &str = "cancelled by the operator (satd cancel)";

/// An open catalog. Not `Sync`: one per thread; open another for another thread or process.
pub struct Catalog {
    conn: Connection,
    path: PathBuf,
}

fn wall_clock() -> UtcTime {
    let us = SystemTime::now().duration_since(UNIX_EPOCH).map_or(0, |d| d.as_micros());
    UtcTime::from_unix_us(i64::try_from(us).unwrap_or(i64::MAX))
}

fn path_text<'p>(db: &Path, file: &'p Path) -> Result<&'p str, CatalogError> {
    file.to_str().ok_or_else(|| CatalogError::NonUtf8Path { path: db.to_path_buf(), file: file.to_path_buf() })
}

fn format_name(f: SourceFormat) -> &'static str {
    match f {
        SourceFormat::Fits => "fits",
        SourceFormat::Ser => "ser",
        SourceFormat::Raw => "raw",
        SourceFormat::Png => "png",
        SourceFormat::Tiff => "tiff",
    }
}

/// The grouping content key of a frame (see [`GroupInput::sha256`]).
fn content_key(sha256: &str, frame_in_file: u32) -> String {
    if frame_in_file == 0 {
        sha256.to_string()
    } else {
        format!("{sha256}#{frame_in_file}")
    }
}

fn to_i64(v: u64) -> i64 {
    i64::try_from(v).unwrap_or(i64::MAX)
}

impl Catalog {
    /// Opens (creating if needed) `state_dir/catalog.sqlite` and brings its schema up to date.
    pub fn open(state_dir: &Path) -> Result<Catalog, CatalogError> {
        let path = state_dir.join(CATALOG_FILE);
        std::fs::create_dir_all(state_dir).map_err(|source| CatalogError::StateDir { path: path.clone(), source })?;
        let conn = Connection::open(&path).ctx(&path, "opening")?;
        conn.busy_timeout(BUSY_TIMEOUT).ctx(&path, "setting the busy timeout")?;
        // journal_mode answers with the mode now in force; anything but "wal" (e.g. a filesystem
        // without shared memory) would silently lose concurrent readers, so refuse it.
        let mode: String = conn.query_row("PRAGMA journal_mode = WAL", [], |r| r.get(0)).ctx(&path, "enabling WAL")?;
        if !mode.eq_ignore_ascii_case("wal") {
            return Err(CatalogError::Corrupt { path, what: format!("journal_mode is '{mode}', WAL is required") });
        }
        // NORMAL is durable across process crashes in WAL mode; a power cut may lose the last
        // transactions, which a rescan of the drop directories recreates.
        conn.execute_batch("PRAGMA foreign_keys = ON; PRAGMA synchronous = NORMAL;").ctx(&path, "setting pragmas")?;
        let mut catalog = Catalog { conn, path };
        catalog.migrate()?;
        Ok(catalog)
    }

    /// Opens the catalog of `state_dir` only if it exists: for commands that only read or
    /// change what is there (`status`, `cancel`), which must not leave an empty catalog behind
    /// a mistyped `--state-dir`.
    pub fn open_existing(state_dir: &Path) -> Result<Catalog, CatalogError> {
        let path = state_dir.join(CATALOG_FILE);
        if !path.is_file() {
            return Err(CatalogError::Missing { path });
        }
        Catalog::open(state_dir)
    }

    /// The database file.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// The schema version stored in the file.
    pub fn schema_version(&self) -> Result<i64, CatalogError> {
        self.conn.query_row("PRAGMA user_version", [], |r| r.get(0)).ctx(&self.path, "reading user_version")
    }

    fn migrate(&mut self) -> Result<(), CatalogError> {
        let path = self.path.clone();
        let found = self.schema_version()?;
        if found > SCHEMA_VERSION {
            return Err(CatalogError::NewerSchema { path, found, known: SCHEMA_VERSION });
        }
        if found == SCHEMA_VERSION {
            return Ok(());
        }
        let tx =
            self.conn.transaction_with_behavior(TransactionBehavior::Immediate).ctx(&path, "starting a migration")?;
        // Read again under the write lock: another process may have migrated while we waited.
        let found: i64 = tx.query_row("PRAGMA user_version", [], |r| r.get(0)).ctx(&path, "reading user_version")?;
        if found > SCHEMA_VERSION {
            return Err(CatalogError::NewerSchema { path, found, known: SCHEMA_VERSION });
        }
        for (i, sql) in MIGRATIONS.iter().enumerate().skip(found as usize) {
            tx.execute_batch(sql).ctx(&path, "applying a schema migration")?;
            // PRAGMA takes no bound parameters; the value is our own integer.
            tx.execute_batch(&format!("PRAGMA user_version = {}", i + 1)).ctx(&path, "setting user_version")?;
        }
        tx.commit().ctx(&path, "committing the migration")
    }

    /// Runs `f` in one write transaction (`BEGIN IMMEDIATE`), committed if `f` succeeds and rolled
    /// back otherwise. Intake batches a chunk of files into one call.
    pub fn write<T>(
        &mut self,
        f: impl FnOnce(&mut CatalogTx<'_>) -> Result<T, CatalogError>,
    ) -> Result<T, CatalogError> {
        let tx =
            self.conn.transaction_with_behavior(TransactionBehavior::Immediate).ctx(&self.path, "starting a write")?;
        let mut ctx = CatalogTx { tx, path: &self.path };
        let out = f(&mut ctx)?;
        ctx.tx.commit().ctx(&self.path, "committing")?;
        Ok(out)
    }

    /// Records one frame in its own transaction; see [`CatalogTx::record_frame`].
    pub fn record_frame(&mut self, row: &FrameRow) -> Result<Recorded, CatalogError> {
        self.write(|w| w.record_frame(row))
    }

    /// Records an unreadable file; see [`CatalogTx::record_rejected`].
    pub fn record_rejected(
        &mut self,
        path: &Path,
        stamp: Option<FileStamp>,
        reason: &str,
        quarantined_to: Option<&Path>,
    ) -> Result<(), CatalogError> {
        self.write(|w| w.record_rejected(path, stamp, reason, quarantined_to))
    }

    /// The recorded stamp of a file, whether it was catalogued as frames or rejected without being
    /// moved; `None` for a file never seen (or quarantined, which frees its name).
    pub fn file_stamp(&self, path: &Path) -> Result<Option<FileStamp>, CatalogError> {
        let p = path_text(&self.path, path)?;
        let row =
            |r: &rusqlite::Row<'_>| Ok(FileStamp { size: r.get::<_, i64>(0)?.max(0) as u64, mtime_ns: r.get(1)? });
        let framed = self
            .conn
            .prepare_cached("SELECT size, mtime_ns FROM frames WHERE path = ?1 ORDER BY frame_in_file LIMIT 1")
            .and_then(|mut s| s.query_row([p], row).optional())
            .ctx(&self.path, "looking up a file")?;
        if framed.is_some() {
            return Ok(framed);
        }
        self.conn
            .prepare_cached(
                "SELECT size, mtime_ns FROM rejected_files
                 WHERE path = ?1 AND quarantined_to IS NULL AND size IS NOT NULL AND mtime_ns IS NOT NULL
                 ORDER BY id DESC LIMIT 1",
            )
            .and_then(|mut s| s.query_row([p], row).optional())
            .ctx(&self.path, "looking up a rejected file")
    }

    /// Every catalogued frame, as grouping wants it (all statuses: a duplicate becomes the kept
    /// frame when the original's file is rejected later).
    pub fn frames_for_grouping(&self) -> Result<Vec<GroupInput>, CatalogError> {
        frames_for_grouping(&self.conn, &self.path)
    }

    /// Writes a grouping: frame statuses, passes and membership, in one transaction.
    ///
    /// Identity: each pass of `grouping` takes over the existing pass of the same target that
    /// shares the most frames with it (ties: the existing pass that starts first), so a late frame
    /// earlier than a pass's first frame keeps the pass's id. Only passes that match no existing
    /// pass get their natural id `<target>-<start>`; should that id belong to a pass already taken
    /// over in this grouping (possible only after frames were removed), the stamp moves forward by
    /// whole seconds until free. Existing passes left without frames become `superseded`.
    ///
    /// Status: a pass whose frame set (or a member's content) changed becomes `open` (or `insufficient` below
    /// `min_frames`) whatever it was — the late-frame reopen — and keeps its `version`, so the
    /// next publish is `v<version + 1>`. A pass with unchanged frames keeps its status, except that
    /// `open` and `insufficient` follow the current `min_frames`.
    pub fn apply_grouping(&mut self, grouping: &Grouping, now: UtcTime) -> Result<Vec<PassUpdate>, CatalogError> {
        self.write(|w| w.apply_grouping(grouping, now))
    }

    /// Reads every frame, groups and applies the grouping in one transaction, so two processes
    /// regrouping at once cannot interleave a stale grouping.
    pub fn regroup(&mut self, cfg: &GroupConfig, now: UtcTime) -> Result<Regrouped, CatalogError> {
        self.write(|w| {
            let frames = frames_for_grouping(&w.tx, w.path)?;
            let grouping = into_passes(&frames, cfg);
            let updates = w.apply_grouping(&grouping, now)?;
            Ok(Regrouped { updates, rejected: grouping.rejected })
        })
    }

    /// All passes except superseded ones, by (target, start).
    pub fn passes(&self) -> Result<Vec<PassRow>, CatalogError> {
        self.query_passes("WHERE status != 'superseded' ORDER BY target, start_us, id", [])
    }

    /// One pass by id, any status.
    pub fn pass(&self, id: &PassId) -> Result<Option<PassRow>, CatalogError> {
        Ok(self.query_passes("WHERE id = ?1", [id.as_str()])?.pop())
    }

    fn query_passes<P: rusqlite::Params>(&self, tail: &str, params: P) -> Result<Vec<PassRow>, CatalogError> {
        let sql = format!(
            "SELECT id, target, n_frames, start_us, end_us, status, version, inputs_hash, updated_at_us FROM passes {tail}"
        );
        let raw = self
            .conn
            .prepare_cached(&sql)
            .and_then(|mut s| {
                s.query_map(params, |r| {
                    Ok((
                        r.get::<_, String>(0)?,
                        r.get::<_, String>(1)?,
                        r.get::<_, i64>(2)?,
                        r.get::<_, i64>(3)?,
                        r.get::<_, i64>(4)?,
                        r.get::<_, String>(5)?,
                        r.get::<_, i64>(6)?,
                        r.get::<_, String>(7)?,
                        r.get::<_, i64>(8)?,
                    ))
                })?
                .collect::<Result<Vec<_>, _>>()
            })
            .ctx(&self.path, "reading passes")?;
        raw.into_iter()
            .map(|(id, target, n, start, end, status, version, inputs_hash, updated)| {
                Ok(PassRow {
                    id: PassId::parse(&id).map_err(|e| self.corrupt(e.to_string()))?,
                    target,
                    n_frames: n.max(0) as usize,
                    start: UtcTime::from_unix_us(start),
                    end: UtcTime::from_unix_us(end),
                    status: status.parse().map_err(|e: String| self.corrupt(e))?,
                    version: u32::try_from(version)
                        .map_err(|_| self.corrupt(format!("pass {id} version {version}")))?,
                    inputs_hash,
                    updated_at: UtcTime::from_unix_us(updated),
                })
            })
            .collect()
    }

    fn corrupt(&self, what: String) -> CatalogError {
        CatalogError::Corrupt { path: self.path.clone(), what }
    }

    /// Frames recorded (every status).
    pub fn frame_count(&self) -> Result<u64, CatalogError> {
        let n: i64 =
            self.conn.query_row("SELECT count(*) FROM frames", [], |r| r.get(0)).ctx(&self.path, "counting frames")?;
        Ok(n.max(0) as u64)
    }

    /// Rejected files (newest first) and then frames rejected by grouping (by path).
    pub fn rejected(&self) -> Result<Vec<RejectedRow>, CatalogError> {
        let mut out = self
            .conn
            .prepare_cached(
                "SELECT path, reason, quarantined_to, at_us FROM rejected_files ORDER BY at_us DESC, id DESC",
            )
            .and_then(|mut s| {
                s.query_map([], |r| {
                    Ok(RejectedRow {
                        path: PathBuf::from(r.get::<_, String>(0)?),
                        reason: r.get(1)?,
                        frame_in_file: None,
                        quarantined_to: r.get::<_, Option<String>>(2)?.map(PathBuf::from),
                        at: UtcTime::from_unix_us(r.get(3)?),
                    })
                })?
                .collect::<Result<Vec<_>, _>>()
            })
            .ctx(&self.path, "reading rejected files")?;
        let frames = self
            .conn
            .prepare_cached(
                "SELECT path, frame_in_file, COALESCE(reason, status), ingested_at_us FROM frames
                 WHERE status != 'ok' ORDER BY path, frame_in_file",
            )
            .and_then(|mut s| {
                s.query_map([], |r| {
                    Ok(RejectedRow {
                        path: PathBuf::from(r.get::<_, String>(0)?),
                        reason: r.get(2)?,
                        frame_in_file: Some(r.get(1)?),
                        quarantined_to: None,
                        at: UtcTime::from_unix_us(r.get(3)?),
                    })
                })?
                .collect::<Result<Vec<_>, _>>()
            })
            .ctx(&self.path, "reading rejected frames")?;
        out.extend(frames);
        Ok(out)
    }

    /// The member frames of a pass in pass order (time, then frame id).
    pub fn frames_of_pass(&self, id: &PassId) -> Result<Vec<FrameRecord>, CatalogError> {
        let raw = self
            .conn
            .prepare_cached(
                "SELECT f.id, f.path, f.frame_in_file, f.sha256, f.format, f.width, f.height, f.time_us, f.target,
                        f.status, f.reason, f.meta_json
                 FROM pass_frames pf JOIN frames f ON f.id = pf.frame_id
                 WHERE pf.pass_id = ?1 ORDER BY f.time_us, f.id",
            )
            .and_then(|mut s| {
                s.query_map([id.as_str()], |r| {
                    Ok((
                        FrameRecord {
                            id: r.get(0)?,
                            path: PathBuf::from(r.get::<_, String>(1)?),
                            frame_in_file: r.get(2)?,
                            sha256: r.get(3)?,
                            format: r.get(4)?,
                            width: r.get(5)?,
                            height: r.get(6)?,
                            time: r.get::<_, Option<i64>>(7)?.map(UtcTime::from_unix_us),
                            target: r.get(8)?,
                            status: FrameStatus::Ok,
                            reason: r.get(10)?,
                            meta_json: r.get(11)?,
                        },
                        r.get::<_, String>(9)?,
                    ))
                })?
                .collect::<Result<Vec<_>, _>>()
            })
            .ctx(&self.path, "reading the frames of a pass")?;
        raw.into_iter()
            .map(|(mut rec, status)| {
                rec.status = match status.as_str() {
                    "ok" => FrameStatus::Ok,
                    "rejected" => FrameStatus::Rejected,
                    "duplicate" => FrameStatus::Duplicate,
                    other => return Err(self.corrupt(format!("frame {} status '{other}'", rec.id))),
                };
                Ok(rec)
            })
            .collect()
    }

    /// Sets a pass's status (the daemon: `ready`, `queued`, ...).
    pub fn set_pass_status(&mut self, id: &PassId, status: PassStatus, now: UtcTime) -> Result<(), CatalogError> {
        let path = self.path.clone();
        let n = self.write(|w| {
            w.tx.execute(
                "UPDATE passes SET status = ?2, updated_at_us = ?3 WHERE id = ?1",
                params![id.as_str(), status.as_str(), now.unix_us()],
            )
            .ctx(w.path, "setting a pass status")
        })?;
        if n == 0 {
            return Err(CatalogError::NoSuchPass { path, id: id.to_string() });
        }
        Ok(())
    }

    /// Records a publication: `version += 1`, status `done`. Returns the new version (the `v<N>`
    /// folder just published).
    pub fn mark_published(&mut self, id: &PassId, now: UtcTime) -> Result<u32, CatalogError> {
        let path = self.path.clone();
        let v: Option<i64> = self.write(|w| {
            w.tx.query_row(
                "UPDATE passes SET version = version + 1, status = 'done', updated_at_us = ?2
                 WHERE id = ?1 RETURNING version",
                params![id.as_str(), now.unix_us()],
                |r| r.get(0),
            )
            .optional()
            .ctx(w.path, "recording a publication")
        })?;
        let v = v.ok_or_else(|| CatalogError::NoSuchPass { path: path.clone(), id: id.to_string() })?;
        u32::try_from(v).map_err(|_| CatalogError::Corrupt { path, what: format!("pass {id} version {v}") })
    }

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
        self.write(|w| {
            let n =
                w.tx.execute(
                    "UPDATE jobs SET state = 'failed', last_error = ?3, finished_at_us = ?4, lease_owner = NULL,
                                     lease_until_us = NULL
                     WHERE id = ?1 AND lease_owner = ?2 AND state = 'running'",
                    params![job, owner, error, now.unix_us()],
                )
                .ctx(w.path, "failing a job")?;
            if n == 0 {
                return Err(CatalogError::LeaseLost { path: w.path.to_path_buf(), job, owner: owner.to_string() });
            }
            w.tx.execute(
                "UPDATE passes SET status = 'failed', updated_at_us = ?2
                 WHERE id = (SELECT pass_id FROM jobs WHERE id = ?1) AND status = 'running'",
                params![job, now.unix_us()],
            )
            .ctx(w.path, "marking a pass failed")?;
            Ok(())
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

    /// Cancels the active job of a pass: a queued one is failed with [`CANCELLED`] here (and the
    /// pass marked failed); a running one is flagged for its worker, which stops it and records
    /// the same error.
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
                        "UPDATE jobs SET state = 'failed', last_error = ?2, finished_at_us = ?3 WHERE id = ?1",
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

fn frames_for_grouping(conn: &Connection, path: &Path) -> Result<Vec<GroupInput>, CatalogError> {
    conn.prepare_cached("SELECT id, sha256, frame_in_file, target, time_us FROM frames ORDER BY id")
        .and_then(|mut s| {
            s.query_map([], |r| {
                Ok(GroupInput {
                    frame_id: r.get(0)?,
                    sha256: content_key(&r.get::<_, String>(1)?, r.get(2)?),
                    target: r.get(3)?,
                    // A time outside the years 0001-9999 (stored by an older reader) is no time:
                    // the frame is rejected and cannot give a pass an id that does not parse.
                    time: r.get::<_, Option<i64>>(4)?.and_then(UtcTime::try_from_unix_us),
                })
            })?
            .collect()
        })
        .ctx(path, "reading frames for grouping")
}

/// A write transaction on the catalog; see [`Catalog::write`].
pub struct CatalogTx<'c> {
    tx: rusqlite::Transaction<'c>,
    path: &'c Path,
}

/// What apply_grouping knows about an existing pass.
struct ExistingPass {
    target: String,
    inputs_hash: String,
    start_us: i64,
    status: PassStatus,
    frames: HashSet<i64>,
}

impl CatalogTx<'_> {
    /// Upserts a frame by (path, frame_in_file). Same hash and metadata as recorded: unchanged
    /// (only a new size/mtime stamp is stored, so a touched file is skipped cheaply next time).
    /// Otherwise the row is inserted or overwritten in place (its id, and so its pass membership
    /// until the next regroup, is kept). A file that was rejected without being moved
    /// and now reads fine loses its rejection record.
    pub fn record_frame(&mut self, row: &FrameRow) -> Result<Recorded, CatalogError> {
        let path = self.path;
        let file = path_text(path, &row.path)?;
        let existing: Option<(i64, i64, i64, String, String)> = self
            .tx
            .prepare_cached(
                "SELECT id, size, mtime_ns, sha256, meta_json FROM frames WHERE path = ?1 AND frame_in_file = ?2",
            )
            .and_then(|mut s| {
                s.query_row(params![file, row.frame_in_file], |r| {
                    Ok((r.get(0)?, r.get(1)?, r.get(2)?, r.get(3)?, r.get(4)?))
                })
                .optional()
            })
            .ctx(path, "looking up a frame")?;
        let size = to_i64(row.stamp.size);
        let now = wall_clock().unix_us();
        let values = params![
            file,
            row.frame_in_file,
            size,
            row.stamp.mtime_ns,
            row.sha256,
            row.format.map(format_name),
            row.width,
            row.height,
            row.time.map(UtcTime::unix_us),
            row.target,
            row.meta_json,
            now,
        ];
        let recorded = match existing {
            Some((id, s, m, h, meta)) if h == row.sha256 && meta == row.meta_json => {
                if s != size || m != row.stamp.mtime_ns {
                    // Touched (or copied over with the same bytes): remember the new stamp so the
                    // cheap size+mtime test skips it next time, but it is not a new frame.
                    self.tx
                        .prepare_cached("UPDATE frames SET size = ?2, mtime_ns = ?3 WHERE id = ?1")
                        .and_then(|mut st| st.execute(params![id, size, row.stamp.mtime_ns]))
                        .ctx(path, "refreshing a file stamp")?;
                }
                return Ok(Recorded { id, change: FrameChange::Unchanged });
            }
            Some((id, ..)) => {
                self.tx
                    .prepare_cached(
                        "UPDATE frames SET size = ?3, mtime_ns = ?4, sha256 = ?5, format = ?6, width = ?7, height = ?8,
                                time_us = ?9, target = ?10, meta_json = ?11, ingested_at_us = ?12,
                                status = 'ok', reason = NULL
                         WHERE path = ?1 AND frame_in_file = ?2",
                    )
                    .and_then(|mut s| s.execute(values))
                    .ctx(path, "updating a frame")?;
                Recorded { id, change: FrameChange::Updated }
            }
            None => {
                self.tx
                    .prepare_cached(
                        "INSERT INTO frames (path, frame_in_file, size, mtime_ns, sha256, format, width, height, time_us,
                                             target, meta_json, ingested_at_us)
                         VALUES (?1, ?2, ?3, ?4, ?5, ?6, ?7, ?8, ?9, ?10, ?11, ?12)",
                    )
                    .and_then(|mut s| s.execute(values))
                    .ctx(path, "inserting a frame")?;
                Recorded { id: self.tx.last_insert_rowid(), change: FrameChange::New }
            }
        };
        self.tx
            .prepare_cached("DELETE FROM rejected_files WHERE path = ?1 AND quarantined_to IS NULL")
            .and_then(|mut s| s.execute([file]))
            .ctx(path, "clearing an old rejection")?;
        Ok(recorded)
    }

    /// Records `row` as a frame that moved, if it is one: nothing is catalogued at its path, and
    /// a frame of the same content (and index in its file) is catalogued at a path whose file no
    /// longer exists, so the file was renamed or moved. That frame keeps its id, and so its pass,
    /// takes the new path, and its old path goes to its history. `None` (nothing written) for
    /// any other row, which [`CatalogTx::record_frame`] then records. Intake calls this for files
    /// it has just read, whose paths exist.
    pub fn record_moved_frame(&mut self, row: &FrameRow) -> Result<Option<Recorded>, CatalogError> {
        let path = self.path;
        let file = path_text(path, &row.path)?;
        let here: Option<i64> = self
            .tx
            .prepare_cached("SELECT id FROM frames WHERE path = ?1 AND frame_in_file = ?2")
            .and_then(|mut s| s.query_row(params![file, row.frame_in_file], |r| r.get(0)).optional())
            .ctx(path, "looking up a frame")?;
        if here.is_some() {
            return Ok(None);
        }
        let Some((id, old_path)) = self.moved_frame(&row.sha256, row.frame_in_file)? else {
            return Ok(None);
        };
        let now = wall_clock().unix_us();
        self.tx
            .prepare_cached("INSERT INTO frame_path_history (frame_id, path, until_us) VALUES (?1, ?2, ?3)")
            .and_then(|mut s| s.execute(params![id, old_path, now]))
            .ctx(path, "recording a frame's old path")?;
        self.tx
            .prepare_cached("UPDATE frames SET path = ?2, size = ?3, mtime_ns = ?4, meta_json = ?5 WHERE id = ?1")
            .and_then(|mut s| s.execute(params![id, file, to_i64(row.stamp.size), row.stamp.mtime_ns, row.meta_json]))
            .ctx(path, "moving a frame to its new path")?;
        Ok(Some(Recorded { id, change: FrameChange::Moved }))
    }

    /// A catalogued frame with this content whose file no longer exists: (its id, its path).
    fn moved_frame(&mut self, sha256: &str, frame_in_file: u32) -> Result<Option<(i64, String)>, CatalogError> {
        let candidates: Vec<(i64, String)> = self
            .tx
            .prepare_cached("SELECT id, path FROM frames WHERE sha256 = ?1 AND frame_in_file = ?2 ORDER BY id")
            .and_then(|mut s| s.query_map(params![sha256, frame_in_file], |r| Ok((r.get(0)?, r.get(1)?)))?.collect())
            .ctx(self.path, "looking up a frame by content")?;
        Ok(candidates.into_iter().find(|(_, p)| !Path::new(p).exists()))
    }

    /// The paths a frame had before its current one, oldest first.
    pub fn path_history(&mut self, frame_id: i64) -> Result<Vec<PathBuf>, CatalogError> {
        self.tx
            .prepare_cached("SELECT path FROM frame_path_history WHERE frame_id = ?1 ORDER BY until_us, rowid")
            .and_then(|mut s| s.query_map([frame_id], |r| r.get::<_, String>(0))?.collect::<Result<Vec<_>, _>>())
            .map(|v| v.into_iter().map(PathBuf::from).collect())
            .ctx(self.path, "reading a frame's path history")
    }

    /// Forgets frames of `path` with `frame_in_file >= n_frames` (a SER file rewritten shorter).
    pub fn retain_frames_of_file(&mut self, path: &Path, n_frames: u32) -> Result<usize, CatalogError> {
        let file = path_text(self.path, path)?;
        self.tx
            .prepare_cached("DELETE FROM frames WHERE path = ?1 AND frame_in_file >= ?2")
            .and_then(|mut s| s.execute(params![file, n_frames]))
            .ctx(self.path, "forgetting frames")
    }

    /// Records a file that could not be read, with where it was moved (`None`: it could not be
    /// moved, and `stamp` keeps intake from retrying it until it changes). The file's frames, if it
    /// was catalogued before, are forgotten (the next regroup removes them from their pass).
    /// A not-moved file failing again replaces its own earlier record.
    pub fn record_rejected(
        &mut self,
        path: &Path,
        stamp: Option<FileStamp>,
        reason: &str,
        quarantined_to: Option<&Path>,
    ) -> Result<(), CatalogError> {
        // Non-UTF-8 names are exactly the files that may end up here; a lossy name still tells
        // the operator which file it was.
        let file = path.to_string_lossy();
        let moved = quarantined_to.map(|q| q.to_string_lossy().into_owned());
        self.tx
            .execute("DELETE FROM frames WHERE path = ?1", [&*file])
            .ctx(self.path, "forgetting a rejected file's frames")?;
        self.tx
            .execute("DELETE FROM rejected_files WHERE path = ?1 AND quarantined_to IS NULL", [&*file])
            .ctx(self.path, "replacing an old rejection")?;
        self.tx
            .execute(
                "INSERT INTO rejected_files (path, size, mtime_ns, reason, quarantined_to, at_us) VALUES (?1, ?2, ?3, ?4, ?5, ?6)",
                params![&*file, stamp.map(|s| to_i64(s.size)), stamp.map(|s| s.mtime_ns), reason, moved, wall_clock().unix_us()],
            )
            .ctx(self.path, "recording a rejected file")?;
        Ok(())
    }

    /// See [`Catalog::apply_grouping`].
    pub fn apply_grouping(&mut self, grouping: &Grouping, now: UtcTime) -> Result<Vec<PassUpdate>, CatalogError> {
        let path = self.path;
        let now_us = now.unix_us();

        // Frame statuses: everything ok, then the grouping's rejections.
        self.tx
            .execute("UPDATE frames SET status = 'ok', reason = NULL WHERE status != 'ok'", [])
            .ctx(path, "resetting frame statuses")?;
        {
            let mut st = self
                .tx
                // A frame without a time carries the header's reason (a time outside the years
                // 0001-9999, say) in its metadata; the status names it.
                .prepare_cached(
                    "UPDATE frames SET status = ?2, reason = ?3 || CASE WHEN ?4
                         THEN COALESCE(': ' || json_extract(meta_json, '$.time_problem'), '') ELSE '' END
                     WHERE id = ?1",
                )
                .ctx(path, "preparing a frame status update")?;
            for r in &grouping.rejected {
                let status = match r.reason {
                    RejectReason::Duplicate { .. } => "duplicate",
                    RejectReason::NoTime | RejectReason::NoTarget => "rejected",
                };
                let name_time_problem = r.reason == RejectReason::NoTime;
                st.execute(params![r.frame_id, status, r.reason.to_string(), name_time_problem])
                    .ctx(path, "setting a frame status")?;
            }
        }

        let existing = self.existing_passes()?;
        let mut owner_of: HashMap<i64, &str> = HashMap::new();
        for (id, p) in &existing {
            for f in &p.frames {
                owner_of.insert(*f, id.as_str());
            }
        }

        // Greedy maximum overlap: candidate (new pass, existing pass) pairs by overlap, largest
        // first, then by the new pass's order and the existing pass's start.
        let mut pairs: Vec<(usize, usize, i64, &str)> = Vec::new();
        for (i, p) in grouping.passes.iter().enumerate() {
            let mut overlap: BTreeMap<&str, usize> = BTreeMap::new();
            for f in &p.frame_ids {
                if let Some(id) = owner_of.get(f) {
                    *overlap.entry(id).or_default() += 1;
                }
            }
            for (id, n) in overlap {
                let e = &existing[id];
                if e.target == p.target {
                    pairs.push((n, i, e.start_us, id));
                }
            }
        }
        pairs.sort_by(|a, b| b.0.cmp(&a.0).then(a.1.cmp(&b.1)).then(a.2.cmp(&b.2)).then(a.3.cmp(b.3)));
        let mut assigned: Vec<Option<String>> = vec![None; grouping.passes.len()];
        let mut claimed: HashSet<String> = HashSet::new();
        for (_, i, _, id) in pairs {
            if assigned[i].is_none() && !claimed.contains(id) {
                assigned[i] = Some(id.to_string());
                claimed.insert(id.to_string());
            }
        }
        for (i, p) in grouping.passes.iter().enumerate() {
            if assigned[i].is_some() {
                continue;
            }
            // The first free stamp at or after the start; at the end of the time range, before it.
            let later = (0..).map_while(|k: i64| p.start.checked_plus_seconds(k as f64));
            let earlier = (1..).map_while(|k: i64| p.start.checked_plus_seconds(-(k as f64)));
            let id = later
                .chain(earlier)
                .map(|start| PassId::new(&p.target, start))
                .find(|id| {
                    !claimed.contains(id.as_str()) && existing.get(id.as_str()).is_none_or(|e| e.target == p.target)
                })
                .expect("the time range holds more stamps than a catalog holds passes");
            claimed.insert(id.to_string());
            assigned[i] = Some(id.to_string());
        }

        let keys = self.content_keys()?;
        let mut updates = Vec::new();
        for (p, id) in grouping.passes.iter().zip(assigned) {
            let Some(id) = id else { continue };
            let update = self.write_pass(p, &id, existing.get(id.as_str()), &keys, now_us)?;
            updates.push(update);
        }
        for (id, e) in &existing {
            if claimed.contains(id) || (e.status == PassStatus::Superseded && e.frames.is_empty()) {
                continue;
            }
            self.tx.execute("DELETE FROM pass_frames WHERE pass_id = ?1", [id]).ctx(path, "emptying a pass")?;
            self.tx
                .execute(
                    "UPDATE passes SET status = 'superseded', n_frames = 0, updated_at_us = ?2 WHERE id = ?1",
                    params![id, now_us],
                )
                .ctx(path, "superseding a pass")?;
            let pid = PassId::parse(id)
                .map_err(|e| CatalogError::Corrupt { path: path.to_path_buf(), what: e.to_string() })?;
            updates.push(PassUpdate { id: pid, change: PassChange::Superseded });
        }
        updates.sort_by(|a, b| a.id.cmp(&b.id));
        Ok(updates)
    }

    fn existing_passes(&self) -> Result<HashMap<String, ExistingPass>, CatalogError> {
        let path = self.path;
        let mut existing: HashMap<String, ExistingPass> = HashMap::new();
        let rows: Vec<(String, String, i64, String, String)> = self
            .tx
            .prepare_cached("SELECT id, target, start_us, status, inputs_hash FROM passes")
            .and_then(|mut s| {
                s.query_map([], |r| Ok((r.get(0)?, r.get(1)?, r.get(2)?, r.get(3)?, r.get(4)?)))?.collect()
            })
            .ctx(path, "reading passes")?;
        for (id, target, start_us, status, inputs_hash) in rows {
            let status = status.parse().map_err(|what| CatalogError::Corrupt { path: path.to_path_buf(), what })?;
            existing.insert(id, ExistingPass { target, inputs_hash, start_us, status, frames: HashSet::new() });
        }
        let members: Vec<(String, i64)> = self
            .tx
            .prepare_cached("SELECT pass_id, frame_id FROM pass_frames")
            .and_then(|mut s| s.query_map([], |r| Ok((r.get(0)?, r.get(1)?)))?.collect())
            .ctx(path, "reading pass membership")?;
        for (pass_id, frame_id) in members {
            if let Some(p) = existing.get_mut(&pass_id) {
                p.frames.insert(frame_id);
            }
        }
        Ok(existing)
    }

    fn content_keys(&self) -> Result<HashMap<i64, String>, CatalogError> {
        self.tx
            .prepare_cached("SELECT id, sha256, frame_in_file FROM frames")
            .and_then(|mut s| {
                s.query_map([], |r| Ok((r.get(0)?, content_key(&r.get::<_, String>(1)?, r.get(2)?))))?.collect()
            })
            .ctx(self.path, "reading frame hashes")
    }

    fn write_pass(
        &mut self,
        p: &Pass,
        id: &str,
        old: Option<&ExistingPass>,
        keys: &HashMap<i64, String>,
        now_us: i64,
    ) -> Result<PassUpdate, CatalogError> {
        let path = self.path;
        let mut h = Sha256::new();
        for f in &p.frame_ids {
            h.update(keys.get(f).map_or("", String::as_str).as_bytes());
            h.update(b"\n");
        }
        let inputs_hash = hex(&h.finalize());
        let fresh = if p.too_few_frames { PassStatus::Insufficient } else { PassStatus::Open };
        let same_frames = old
            .is_some_and(|o| o.frames.len() == p.frame_ids.len() && p.frame_ids.iter().all(|f| o.frames.contains(f)));
        // Same members with new content (a file rewritten in place) is a change too.
        let unchanged = same_frames && old.is_some_and(|o| o.inputs_hash == inputs_hash);
        let (status, change) = match old {
            None => (fresh, PassChange::Created),
            Some(o) if unchanged => match o.status {
                PassStatus::Open | PassStatus::Insufficient => (fresh, PassChange::Unchanged),
                s => (s, PassChange::Unchanged),
            },
            Some(o) => match o.status {
                PassStatus::Open | PassStatus::Insufficient | PassStatus::Ready | PassStatus::Superseded => {
                    (fresh, PassChange::FramesChanged)
                }
                was => (fresh, PassChange::Reopened { was }),
            },
        };
        let n = p.frame_ids.len() as i64;
        let (start, end) = (p.start.unix_us(), p.end.unix_us());
        if old.is_none() {
            self.tx
                .execute(
                    "INSERT INTO passes (id, target, start_us, end_us, n_frames, status, version, inputs_hash, updated_at_us)
                     VALUES (?1, ?2, ?3, ?4, ?5, ?6, 0, ?7, ?8)",
                    params![id, p.target, start, end, n, status.as_str(), inputs_hash, now_us],
                )
                .ctx(path, "creating a pass")?;
        } else {
            // updated_at moves only when something did, so the daemon's quiet-period clock is not
            // reset by a regroup that changed nothing.
            self.tx
                .execute(
                    "UPDATE passes SET start_us = ?2, end_us = ?3, n_frames = ?4, status = ?5, inputs_hash = ?6,
                            updated_at_us = CASE WHEN ?7 THEN updated_at_us ELSE ?8 END
                     WHERE id = ?1",
                    params![
                        id,
                        start,
                        end,
                        n,
                        status.as_str(),
                        inputs_hash,
                        unchanged && Some(status) == old.map(|o| o.status),
                        now_us
                    ],
                )
                .ctx(path, "updating a pass")?;
        }
        if !same_frames {
            self.tx
                .execute("DELETE FROM pass_frames WHERE pass_id = ?1", [id])
                .ctx(path, "replacing pass membership")?;
            // A frame moving between passes must leave its old pass first (one pass per frame).
            let mut leave =
                self.tx.prepare_cached("DELETE FROM pass_frames WHERE frame_id = ?1").ctx(path, "preparing")?;
            let mut join = self
                .tx
                .prepare_cached("INSERT INTO pass_frames (pass_id, frame_id) VALUES (?1, ?2)")
                .ctx(path, "preparing")?;
            for f in &p.frame_ids {
                leave.execute([f]).ctx(path, "moving a frame between passes")?;
                join.execute(params![id, f]).ctx(path, "adding a frame to a pass")?;
            }
        }
        let id =
            PassId::parse(id).map_err(|e| CatalogError::Corrupt { path: path.to_path_buf(), what: e.to_string() })?;
        Ok(PassUpdate { id, change })
    }
}

/// Lowercase hex of a digest.
pub fn hex(bytes: &[u8]) -> String {
    use std::fmt::Write;
    let mut s = String::with_capacity(bytes.len() * 2);
    for b in bytes {
        let _ = write!(s, "{b:02x}");
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    const PASS: &str = "SAT-A-20260314T021000Z";

    fn add_pass(conn: &Connection) {
        conn.execute(
            "INSERT INTO passes (id, target, start_us, end_us, n_frames, status, inputs_hash, updated_at_us)
             VALUES (?1, 'SAT-A', 0, 1, 8, 'ready', 'h1', 0)",
            [PASS],
        )
        .unwrap();
    }

    /// A version-1 catalog with a running job keeps it through the upgrade, with no Slurm job
    /// and no cancel request, and gains the (empty) path history.
    #[test]
    fn version_1_catalogs_gain_the_slurm_columns_and_path_history_and_keep_their_jobs() {
        let dir = tempfile::tempdir().unwrap();
        let conn = Connection::open(dir.path().join(CATALOG_FILE)).unwrap();
        conn.execute_batch(MIGRATIONS[0]).unwrap();
        conn.execute_batch("PRAGMA user_version = 1").unwrap();
        add_pass(&conn);
        conn.execute(
            "INSERT INTO jobs (pass_id, inputs_hash, state, attempts, created_at_us) VALUES (?1, 'h1', 'queued', 0, 5)",
            [PASS],
        )
        .unwrap();
        drop(conn);
        let cat = Catalog::open(dir.path()).unwrap();
        assert_eq!(cat.schema_version().unwrap(), 3);
        let history: i64 = cat.conn.query_row("SELECT count(*) FROM frame_path_history", [], |r| r.get(0)).unwrap();
        assert_eq!(history, 0);
        let jobs = cat.jobs().unwrap();
        assert_eq!(jobs.len(), 1);
        assert_eq!((jobs[0].slurm_job_id.as_deref(), jobs[0].staging_dir.as_deref()), (None, None));
        assert!(!jobs[0].cancel_requested);
    }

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
        assert_eq!((row.state, row.last_error.as_deref()), (JobState::Failed, Some(CANCELLED)));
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
    }
}
