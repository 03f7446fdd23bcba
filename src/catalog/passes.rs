//! Passes: their rows and status, publication counts, and the regrouping that turns a grouping
//! of the current frames into pass rows while keeping each pass's id, output folder and version
//! counter. Apart because that regrouping (greedy maximum overlap, free ids, superseding) is
//! most of the catalog's own logic and reads best on its own.

use std::collections::{BTreeMap, HashMap, HashSet};
use std::fmt;
use std::str::FromStr;

use rusqlite::{params, OptionalExtension};
use serde::Serialize;
use sha2::{Digest, Sha256};

use super::frames::{content_key, frames_for_grouping};
use super::{hex, Catalog, CatalogError, CatalogTx, Ctx};
use crate::group::{into_passes, GroupConfig, Grouping, Pass, PassId, RejectReason, Rejected};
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

/// What apply_grouping knows about an existing pass.
struct ExistingPass {
    target: String,
    inputs_hash: String,
    start_us: i64,
    status: PassStatus,
    frames: HashSet<i64>,
}

impl Catalog {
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

impl CatalogTx<'_> {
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
