//! The catalog's schema: the DDL of every version and the upgrade of an older file to the
//! current one. Apart because it is the only part that changes the shape of the database; the
//! other parts read and write rows of the schema written here.

use rusqlite::TransactionBehavior;

use super::{Catalog, CatalogError, Ctx};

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
/// Version 5 indexes frames and passes by target, and the duplicate frames, for the regroup of
/// only what a batch of frames can change.
///
/// Version 4 gives jobs two more end states, `cancelled` (stopped by `satd cancel`) and
/// `interrupted` (satd stopped under the job), which version 3 recorded as `failed` with a fixed
/// `last_error` text. SQLite cannot change a CHECK constraint in place, so the table is rebuilt and
/// those rows take their own state; nothing references `jobs`, so the rebuild is a plain copy.
///
/// Version 3 adds `frame_path_history`: the paths a frame had before its file was renamed or
/// moved (a frame is its content; its path is where the content was last seen).
///
/// Version 2 (the Slurm executor) adds to `jobs`: `slurm_job_id`, the batch job running it (set
/// right after `sbatch`, so a restarted daemon re-attaches instead of submitting twice);
/// `staging_dir`, the folder that job writes into; and `cancel_requested`, set by `satd cancel`
/// for a running job, which its worker turns into `scancel` (or a cooperative stop) and records.
///
/// [`PassId`]: crate::group::PassId
/// [`PassStatus`]: super::PassStatus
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
    r#"
CREATE TABLE jobs_v4 (
    id               INTEGER PRIMARY KEY,
    pass_id          TEXT    NOT NULL REFERENCES passes(id) ON DELETE CASCADE,
    inputs_hash      TEXT    NOT NULL,
    state            TEXT    NOT NULL CHECK (state IN
                         ('queued', 'running', 'done', 'failed', 'cancelled', 'interrupted')),
    attempts         INTEGER NOT NULL DEFAULT 0,
    last_error       TEXT,
    lease_owner      TEXT,
    lease_until_us   INTEGER,
    progress         REAL    NOT NULL DEFAULT 0,
    created_at_us    INTEGER NOT NULL,
    started_at_us    INTEGER,
    finished_at_us   INTEGER,
    slurm_job_id     TEXT,
    staging_dir      TEXT,
    cancel_requested INTEGER NOT NULL DEFAULT 0
);
INSERT INTO jobs_v4 (id, pass_id, inputs_hash, state, attempts, last_error, lease_owner, lease_until_us, progress,
                     created_at_us, started_at_us, finished_at_us, slurm_job_id, staging_dir, cancel_requested)
SELECT id, pass_id, inputs_hash,
       CASE
           WHEN state = 'failed' AND last_error = 'cancelled by the operator (satd cancel)' THEN 'cancelled'
           WHEN state = 'failed' AND last_error = 'interrupted: satd stopped; the pass resumes from its checkpoint'
               THEN 'interrupted'
           ELSE state
       END,
       attempts, last_error, lease_owner, lease_until_us, progress, created_at_us, started_at_us, finished_at_us,
       slurm_job_id, staging_dir, cancel_requested
FROM jobs;
DROP TABLE jobs;
ALTER TABLE jobs_v4 RENAME TO jobs;
CREATE INDEX jobs_by_state ON jobs(state, id);
CREATE UNIQUE INDEX jobs_one_active_per_pass ON jobs(pass_id) WHERE state IN ('queued', 'running');
"#,
    r#"
CREATE INDEX frames_by_target ON frames(target);
CREATE INDEX frames_duplicates ON frames(id) WHERE status = 'duplicate';
CREATE INDEX passes_by_target ON passes(target);
"#,
];

/// The schema version this build writes.
pub const SCHEMA_VERSION: i64 = MIGRATIONS.len() as i64;

impl Catalog {
    /// The schema version stored in the file.
    pub fn schema_version(&self) -> Result<i64, CatalogError> {
        self.conn.query_row("PRAGMA user_version", [], |r| r.get(0)).ctx(&self.path, "reading user_version")
    }

    pub(super) fn migrate(&mut self) -> Result<(), CatalogError> {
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
}

#[cfg(test)]
mod tests {
    use rusqlite::Connection;

    use super::super::test_support::{add_pass, PASS};
    use super::super::{JobState, CATALOG_FILE};
    use super::*;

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
        assert_eq!(cat.schema_version().unwrap(), SCHEMA_VERSION);
        let history: i64 = cat.conn.query_row("SELECT count(*) FROM frame_path_history", [], |r| r.get(0)).unwrap();
        assert_eq!(history, 0);
        let jobs = cat.jobs().unwrap();
        assert_eq!(jobs.len(), 1);
        assert_eq!((jobs[0].slurm_job_id.as_deref(), jobs[0].staging_dir.as_deref()), (None, None));
        assert!(!jobs[0].cancel_requested);
    }

    /// A version-3 catalog's cancelled and interrupted jobs, recorded then as `failed` with a
    /// fixed text, take their own states; a real failure, a done job and a queued one keep
    /// theirs, and every other column survives the rebuild.
    #[test]
    fn version_3_catalogs_give_cancelled_and_interrupted_jobs_their_own_state() {
        let dir = tempfile::tempdir().unwrap();
        let conn = Connection::open(dir.path().join(CATALOG_FILE)).unwrap();
        for sql in &MIGRATIONS[..3] {
            conn.execute_batch(sql).unwrap();
        }
        conn.execute_batch("PRAGMA user_version = 3").unwrap();
        add_pass(&conn);
        let rows = [
            ("failed", Some(super::super::CANCELLED)),
            ("failed", Some(super::super::INTERRUPTED)),
            ("failed", Some("exit status 3")),
            ("done", None),
            ("queued", None),
        ];
        for (i, (state, error)) in rows.iter().enumerate() {
            conn.execute(
                "INSERT INTO jobs (pass_id, inputs_hash, state, attempts, last_error, created_at_us, slurm_job_id)
                 VALUES (?1, 'h1', ?2, ?3, ?4, 5, '77')",
                rusqlite::params![PASS, state, i as i64 + 1, error],
            )
            .unwrap();
        }
        drop(conn);
        let cat = Catalog::open(dir.path()).unwrap();
        assert_eq!(cat.schema_version().unwrap(), SCHEMA_VERSION);
        let mut jobs = cat.jobs().unwrap();
        jobs.reverse();
        let states: Vec<JobState> = jobs.iter().map(|j| j.state).collect();
        assert_eq!(
            states,
            [JobState::Cancelled, JobState::Interrupted, JobState::Failed, JobState::Done, JobState::Queued]
        );
        assert_eq!(jobs.iter().map(|j| j.attempts).collect::<Vec<_>>(), [1, 2, 3, 4, 5]);
        assert_eq!(jobs[2].last_error.as_deref(), Some("exit status 3"));
        assert!(jobs.iter().all(|j| j.slurm_job_id.as_deref() == Some("77")));
        // The rebuilt table still allows one active job per pass, and no unknown state.
        let second_active = cat.conn.execute(
            "INSERT INTO jobs (pass_id, inputs_hash, state, created_at_us) VALUES (?1, 'h1', 'running', 6)",
            [PASS],
        );
        assert!(second_active.is_err(), "a second active job was accepted");
        let unknown = cat.conn.execute(
            "INSERT INTO jobs (pass_id, inputs_hash, state, created_at_us) VALUES (?1, 'h1', 'paused', 6)",
            [PASS],
        );
        assert!(unknown.is_err(), "an unknown state was accepted");
    }
}
