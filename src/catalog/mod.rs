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
//!
//! The parts: `schema` holds the DDL and the migrations that upgrade older files; `frames`
//! records intake (frames, files that moved, files rejected) and reads frames back; `passes`
//! holds pass rows and their status; `regroup` turns frames into passes while keeping pass ids
//! stable (for the whole catalog or a batch's part of it) and forgets vanished files; `jobs` holds
//! the job queue with its leases and cancel requests. This file holds what they all share: the
//! [`Catalog`] and [`CatalogTx`] handles, opening, the error type and small helpers.

use std::path::{Path, PathBuf};
use std::time::{Duration, SystemTime, UNIX_EPOCH};

use rusqlite::{Connection, TransactionBehavior};

use crate::time::UtcTime;

mod frames;
mod jobs;
mod passes;
mod regroup;
mod schema;

pub use frames::{FileStamp, FrameChange, FrameId, FrameRecord, FrameRow, FrameStatus, Recorded, RejectedRow};
pub use jobs::{CancelRequest, JobId, JobRow, JobState, CANCELLED, INTERRUPTED};
pub use passes::{PassChange, PassRow, PassStatus, PassUpdate, Regrouped};
pub use schema::{MIGRATIONS, SCHEMA_VERSION};

/// The catalog's file name inside the state directory.
pub const CATALOG_FILE: &str = "catalog.sqlite";

/// How long a connection waits for another process's write lock before giving up.
pub const BUSY_TIMEOUT: Duration = Duration::from_secs(10);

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

    fn corrupt(&self, what: String) -> CatalogError {
        CatalogError::Corrupt { path: self.path.clone(), what }
    }
}

/// A write transaction on the catalog; see [`Catalog::write`].
pub struct CatalogTx<'c> {
    tx: rusqlite::Transaction<'c>,
    path: &'c Path,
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
mod test_support {
    use rusqlite::Connection;

    pub(super) const PASS: &str = "SAT-A-20260314T021000Z";

    pub(super) fn add_pass(conn: &Connection) {
        conn.execute(
            "INSERT INTO passes (id, target, start_us, end_us, n_frames, status, inputs_hash, updated_at_us)
             VALUES (?1, 'SAT-A', 0, 1, 8, 'ready', 'h1', 0)",
            [PASS],
        )
        .unwrap();
    }
}
