//! Passes: their rows and status, as `satd status` and the daemon read them, and publication
//! counts. How frames become passes (and keep their ids) is `regroup`.

use std::fmt;
use std::str::FromStr;

use rusqlite::{params, OptionalExtension};
use serde::Serialize;

use super::{Catalog, CatalogError, Ctx};
use crate::group::{PassId, Rejected};
use crate::time::UtcTime;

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

impl Catalog {
    /// All passes except superseded ones, by (target, start).
    pub fn passes(&self) -> Result<Vec<PassRow>, CatalogError> {
        self.query_passes("WHERE status != 'superseded' ORDER BY target, start_us, id", [])
    }

    /// One pass by id, any status.
    pub fn pass(&self, id: &PassId) -> Result<Option<PassRow>, CatalogError> {
        Ok(self.query_passes("WHERE id = ?1", [id.as_str()])?.pop())
    }

    pub(super) fn query_passes<P: rusqlite::Params>(
        &self,
        tail: &str,
        params: P,
    ) -> Result<Vec<PassRow>, CatalogError> {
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
}
