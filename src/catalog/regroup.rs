//! Regrouping: turning a grouping of the current frames into pass rows while keeping each
//! pass's id, output folder and version counter (greedy maximum overlap, free ids, superseding),
//! for the whole catalog or only for what a batch of frames can change, and forgetting the
//! frames of files that vanished before their pass was processed. Apart because it is most of
//! the catalog's own logic and reads best on its own.

use std::collections::{BTreeMap, BTreeSet, HashMap, HashSet};
use std::path::PathBuf;

use rusqlite::{params, OptionalExtension};
use sha2::{Digest, Sha256};

use super::frames::{content_key, frames_for_grouping, group_input, FrameId, GROUP_INPUT_COLUMNS};
use super::passes::{PassChange, PassStatus, PassUpdate, Regrouped};
use super::{hex, Catalog, CatalogError, CatalogTx, Ctx};
use crate::group::{into_passes, pass_target, GroupConfig, GroupInput, Grouping, Pass, PassId, RejectReason};
use crate::time::UtcTime;

/// The part of the catalog a regroup reads and rewrites. Grouping never joins frames of two pass
/// targets, and the only link between targets is duplicate content, so the passes of a set of
/// pass targets, closed under "shares a content key with", regroup exactly as the whole catalog
/// would: a batch of new frames costs what its targets hold, not what the catalog holds.
enum Scope {
    All,
    Targets {
        /// Pass targets (as `passes.target` holds them), as a JSON array for `json_each`.
        pass_targets: String,
        /// Every raw `frames.target` that maps to one of them, as a JSON array.
        raw_targets: String,
        /// Frames without a usable target (rejected for it) are in scope too.
        untargeted: bool,
    },
}

/// A frame `f` whose pass is queued, running or published: its file is that pass's record.
const HELD_BY_A_PASS: &str = "EXISTS (SELECT 1 FROM pass_frames m JOIN passes p ON p.id = m.pass_id
     WHERE m.frame_id = f.id AND p.status IN ('queued', 'running', 'done'))";

/// `frames` rows in a [`Scope::Targets`] (parameters ?1 raw targets, ?2 untargeted).
const FRAME_IN_SCOPE: &str = "(target IN (SELECT value FROM json_each(?1)) OR (?2 AND target IS NULL))";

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
        self.write(|w| w.regroup(cfg, &Scope::All, now))
    }

    /// Regroups what frames `changed` (new, or recorded again with new content) can affect: their
    /// pass targets, the targets of the passes they were in, the targets of passes that lost
    /// frames (a rejected or shortened file) and of duplicates whose original changed, and every
    /// target sharing content with those. The
    /// result is what [`Catalog::regroup`] would give; `updates` and `rejected` cover the scope.
    pub fn regroup_around(
        &mut self,
        cfg: &GroupConfig,
        changed: &[FrameId],
        now: UtcTime,
    ) -> Result<Regrouped, CatalogError> {
        self.write(|w| w.regroup_around(cfg, changed, now))
    }

    /// Paths of catalogued frames that no queued, running or published pass holds: frames in no
    /// pass (rejected, duplicates) or in an open, ready, failed or insufficient one. These are
    /// the files a pass will still read; the daemon checks that they are still there.
    pub fn unprocessed_frame_paths(&self) -> Result<Vec<PathBuf>, CatalogError> {
        let paths: Vec<String> = self
            .conn
            .prepare_cached(&format!("SELECT DISTINCT path FROM frames f WHERE NOT {HELD_BY_A_PASS} ORDER BY path"))
            .and_then(|mut s| s.query_map([], |r| r.get(0))?.collect())
            .ctx(&self.path, "listing the frames passes still need")?;
        Ok(paths.into_iter().map(PathBuf::from).collect())
    }

    /// Forgets the frames of files that are gone (deleted or moved away before their pass was
    /// processed), records each file as rejected with the reason (not moved, so the same file
    /// coming back is read again) and regroups what that changes, all in one transaction: the
    /// passes lose those frames instead of failing on a missing file. A file whose frames a
    /// queued, running or published pass holds by now is left alone, since that pass's record
    /// must stay what it read. Returns the paths forgotten and what the regroup did.
    pub fn forget_vanished(
        &mut self,
        paths: &[PathBuf],
        cfg: &GroupConfig,
        now: UtcTime,
    ) -> Result<(Vec<PathBuf>, Regrouped), CatalogError> {
        self.write(|w| {
            let mut forgotten = Vec::new();
            for p in paths {
                let file = super::path_text(w.path, p)?;
                let held: bool =
                    w.tx.query_row(
                        &format!("SELECT EXISTS (SELECT 1 FROM frames f WHERE f.path = ?1 AND {HELD_BY_A_PASS})"),
                        [file],
                        |r| r.get(0),
                    )
                    .ctx(w.path, "checking a vanished file's passes")?;
                if !held {
                    w.record_rejected(
                        p,
                        None,
                        "vanished: the file is no longer there (its frames were forgotten)",
                        None,
                    )?;
                    forgotten.push(p.clone());
                }
            }
            let scope = w.scope_around(&[])?;
            let regrouped = w.regroup(cfg, &scope, now)?;
            Ok((forgotten, regrouped))
        })
    }
}

impl CatalogTx<'_> {
    /// See [`Catalog::apply_grouping`].
    pub fn apply_grouping(&mut self, grouping: &Grouping, now: UtcTime) -> Result<Vec<PassUpdate>, CatalogError> {
        let keys = self.content_keys()?;
        self.apply_scoped(grouping, &Scope::All, &keys, now)
    }

    fn regroup(&mut self, cfg: &GroupConfig, scope: &Scope, now: UtcTime) -> Result<Regrouped, CatalogError> {
        let frames = self.frames_in(scope)?;
        let grouping = into_passes(&frames, cfg);
        let keys: HashMap<i64, String> = frames.into_iter().map(|f| (f.frame_id, f.sha256)).collect();
        let updates = self.apply_scoped(&grouping, scope, &keys, now)?;
        Ok(Regrouped { updates, rejected: grouping.rejected })
    }

    /// See [`Catalog::regroup_around`]; inside a transaction that also records the frames.
    pub fn regroup_around(
        &mut self,
        cfg: &GroupConfig,
        changed: &[FrameId],
        now: UtcTime,
    ) -> Result<Regrouped, CatalogError> {
        let scope = self.scope_around(changed)?;
        self.regroup(cfg, &scope, now)
    }

    fn frames_in(&self, scope: &Scope) -> Result<Vec<GroupInput>, CatalogError> {
        let Scope::Targets { raw_targets, untargeted, .. } = scope else {
            return frames_for_grouping(&self.tx, self.path);
        };
        self.tx
            .prepare_cached(&format!("SELECT {GROUP_INPUT_COLUMNS} FROM frames WHERE {FRAME_IN_SCOPE} ORDER BY id"))
            .and_then(|mut s| s.query_map(params![raw_targets, untargeted], group_input)?.collect())
            .ctx(self.path, "reading frames for grouping")
    }

    /// See [`Catalog::regroup_around`].
    fn scope_around(&self, changed: &[FrameId]) -> Result<Scope, CatalogError> {
        let path = self.path;
        let mut targets: BTreeSet<String> = BTreeSet::new();
        let mut untargeted = false;
        let add_raw = |raw: Option<&str>, targets: &mut BTreeSet<String>, untargeted: &mut bool| match raw
            .and_then(pass_target)
        {
            Some(t) => {
                targets.insert(t);
            }
            None => *untargeted = true,
        };
        {
            let mut own = self.tx.prepare_cached("SELECT target FROM frames WHERE id = ?1").ctx(path, "preparing")?;
            let mut was_in = self
                .tx
                .prepare_cached(
                    "SELECT p.target FROM pass_frames f JOIN passes p ON p.id = f.pass_id WHERE f.frame_id = ?1",
                )
                .ctx(path, "preparing")?;
            for &id in changed {
                let raw: Option<Option<String>> =
                    own.query_row([id], |r| r.get(0)).optional().ctx(path, "reading a frame's target")?;
                if let Some(raw) = raw {
                    add_raw(raw.as_deref(), &mut targets, &mut untargeted);
                }
                let old: Option<String> =
                    was_in.query_row([id], |r| r.get(0)).optional().ctx(path, "reading a frame's pass")?;
                targets.extend(old);
            }
        }
        // A pass whose membership no longer matches its count lost frames to a delete.
        let shrunk: Vec<String> = self
            .tx
            .prepare_cached(
                "SELECT target FROM passes p WHERE n_frames != (SELECT count(*) FROM pass_frames f WHERE f.pass_id = p.id)",
            )
            .and_then(|mut s| s.query_map([], |r| r.get(0))?.collect())
            .ctx(path, "finding passes that lost frames")?;
        targets.extend(shrunk);
        // A duplicate whose original changed content or went: it may be the one kept now.
        let orphaned: Vec<Option<String>> = self
            .tx
            .prepare_cached(
                "SELECT target FROM frames d INDEXED BY frames_duplicates WHERE status = 'duplicate' AND NOT EXISTS
                     (SELECT 1 FROM frames o WHERE o.sha256 = d.sha256 AND o.frame_in_file = d.frame_in_file AND o.id < d.id)",
            )
            .and_then(|mut s| s.query_map([], |r| r.get(0))?.collect())
            .ctx(path, "finding duplicates whose original changed")?;
        for raw in &orphaned {
            add_raw(raw.as_deref(), &mut targets, &mut untargeted);
        }

        let raws: Vec<String> = self
            .tx
            .prepare_cached("SELECT DISTINCT target FROM frames WHERE target IS NOT NULL")
            .and_then(|mut s| s.query_map([], |r| r.get(0))?.collect())
            .ctx(path, "listing targets")?;
        let mut linked = self
            .tx
            .prepare_cached(&format!(
                "SELECT DISTINCT o.target FROM frames o JOIN (SELECT sha256, frame_in_file FROM frames WHERE {FRAME_IN_SCOPE}) k
                     ON o.sha256 = k.sha256 AND o.frame_in_file = k.frame_in_file"
            ))
            .ctx(path, "preparing")?;
        loop {
            let in_scope: Vec<&String> =
                raws.iter().filter(|r| pass_target(r).map_or(untargeted, |t| targets.contains(&t))).collect();
            let raw_json = serde_json::to_string(&in_scope).unwrap_or_default();
            let sharing: Vec<Option<String>> = linked
                .query_map(params![raw_json, untargeted], |r| r.get(0))
                .and_then(|rows| rows.collect())
                .ctx(path, "following shared content between targets")?;
            let before = (targets.len(), untargeted);
            for raw in &sharing {
                add_raw(raw.as_deref(), &mut targets, &mut untargeted);
            }
            if (targets.len(), untargeted) == before {
                let pass_targets = serde_json::to_string(&targets).unwrap_or_default();
                return Ok(Scope::Targets { pass_targets, raw_targets: raw_json, untargeted });
            }
        }
    }

    fn apply_scoped(
        &mut self,
        grouping: &Grouping,
        scope: &Scope,
        keys: &HashMap<i64, String>,
        now: UtcTime,
    ) -> Result<Vec<PassUpdate>, CatalogError> {
        let path = self.path;
        let now_us = now.unix_us();

        // Frame statuses: everything in scope ok, then the grouping's rejections.
        match scope {
            Scope::All => self.tx.execute("UPDATE frames SET status = 'ok', reason = NULL WHERE status != 'ok'", []),
            Scope::Targets { raw_targets, untargeted, .. } => self.tx.execute(
                &format!("UPDATE frames SET status = 'ok', reason = NULL WHERE status != 'ok' AND {FRAME_IN_SCOPE}"),
                params![raw_targets, untargeted],
            ),
        }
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

        let existing = self.existing_passes(scope)?;
        // Passes of targets outside the scope, which a fresh id must not take either.
        let mut taken_elsewhere =
            self.tx.prepare_cached("SELECT target FROM passes WHERE id = ?1").ctx(path, "preparing")?;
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
                    let other_target = match existing.get(id.as_str()) {
                        Some(e) => e.target != p.target,
                        None => taken_elsewhere
                            .query_row([id.as_str()], |r| r.get::<_, String>(0))
                            .optional()
                            .ok()
                            .flatten()
                            .is_some_and(|t| t != p.target),
                    };
                    !claimed.contains(id.as_str()) && !other_target
                })
                .expect("the time range holds more stamps than a catalog holds passes");
            claimed.insert(id.to_string());
            assigned[i] = Some(id.to_string());
        }

        drop(taken_elsewhere);
        let mut updates = Vec::new();
        for (p, id) in grouping.passes.iter().zip(assigned) {
            let Some(id) = id else { continue };
            let update = self.write_pass(p, &id, existing.get(id.as_str()), keys, now_us)?;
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

    fn existing_passes(&self, scope: &Scope) -> Result<HashMap<String, ExistingPass>, CatalogError> {
        let path = self.path;
        let mut existing: HashMap<String, ExistingPass> = HashMap::new();
        let (filter, targets) = match scope {
            Scope::All => ("", "[]"),
            Scope::Targets { pass_targets, .. } => {
                (" WHERE target IN (SELECT value FROM json_each(?1))", pass_targets.as_str())
            }
        };
        let bind = |s: &mut rusqlite::CachedStatement<'_>| {
            if filter.is_empty() {
                Ok(())
            } else {
                s.raw_bind_parameter(1, targets)
            }
        };
        let rows: Vec<(String, String, i64, String, String)> = self
            .tx
            .prepare_cached(&format!("SELECT id, target, start_us, status, inputs_hash FROM passes{filter}"))
            .and_then(|mut s| {
                bind(&mut s)?;
                let mut rows = s.raw_query();
                let mut out = Vec::new();
                while let Some(r) = rows.next()? {
                    out.push((r.get(0)?, r.get(1)?, r.get(2)?, r.get(3)?, r.get(4)?));
                }
                Ok(out)
            })
            .ctx(path, "reading passes")?;
        for (id, target, start_us, status, inputs_hash) in rows {
            let status = status.parse().map_err(|what| CatalogError::Corrupt { path: path.to_path_buf(), what })?;
            existing.insert(id, ExistingPass { target, inputs_hash, start_us, status, frames: HashSet::new() });
        }
        let members: Vec<(String, i64)> = self
            .tx
            .prepare_cached(&format!(
                "SELECT pass_id, frame_id FROM pass_frames{}",
                if filter.is_empty() {
                    ""
                } else {
                    " WHERE pass_id IN (SELECT id FROM passes WHERE target IN (SELECT value FROM json_each(?1)))"
                }
            ))
            .and_then(|mut s| {
                bind(&mut s)?;
                let mut rows = s.raw_query();
                let mut out = Vec::new();
                while let Some(r) = rows.next()? {
                    out.push((r.get(0)?, r.get(1)?));
                }
                Ok(out)
            })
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

#[cfg(test)]
mod tests {
    use std::path::PathBuf;

    use super::super::{FileStamp, FrameRow, PassRow};
    use super::*;

    fn t(s: i64) -> UtcTime {
        UtcTime::from_unix_us((1_780_000_000 + s) * 1_000_000)
    }

    fn row(path: &str, target: Option<&str>, time: Option<i64>, sha: &str) -> FrameRow {
        FrameRow {
            path: PathBuf::from(path),
            frame_in_file: 0,
            stamp: FileStamp { size: 1, mtime_ns: sha.len() as i64 },
            sha256: sha.to_string(),
            format: None,
            width: 8,
            height: 8,
            time: time.map(t),
            target: target.map(str::to_string),
            meta_json: "{}".to_string(),
        }
    }

    /// Everything a regroup decides: passes, their members and every frame's status.
    #[derive(Debug, PartialEq)]
    struct Decided {
        passes: Vec<PassRow>,
        members: Vec<(String, i64)>,
        statuses: Vec<(i64, String, Option<String>)>,
    }

    fn state(cat: &Catalog) -> Decided {
        let members = cat
            .conn
            .prepare("SELECT pass_id, frame_id FROM pass_frames ORDER BY pass_id, frame_id")
            .unwrap()
            .query_map([], |r| Ok((r.get(0)?, r.get(1)?)))
            .unwrap()
            .collect::<Result<_, _>>()
            .unwrap();
        let statuses = cat
            .conn
            .prepare("SELECT id, status, reason FROM frames ORDER BY id")
            .unwrap()
            .query_map([], |r| Ok((r.get(0)?, r.get(1)?, r.get(2)?)))
            .unwrap()
            .collect::<Result<_, _>>()
            .unwrap();
        let superseded = cat.query_passes("WHERE status = 'superseded' ORDER BY id", []).unwrap();
        let mut passes = cat.passes().unwrap();
        passes.extend(superseded);
        Decided { passes, members, statuses }
    }

    /// Batch after batch, regrouping only around each batch's frames leaves the catalog exactly
    /// as regrouping everything does: new passes, a late frame that merges two passes, the same
    /// content under two targets (a duplicate that links them), targets that differ only in
    /// spaces (one pass target), frames without a target or time, a file rewritten in place
    /// under another target, and a file rejected after it was catalogued.
    #[test]
    fn regrouping_around_a_batch_equals_regrouping_the_whole_catalog() {
        let cfg = GroupConfig { max_gap_s: 100.0, min_frames: 2 };
        let batches: Vec<Vec<FrameRow>> = vec![
            vec![
                row("/d/a1", Some("SAT-A"), Some(0), "a1"),
                row("/d/a2", Some("SAT-A"), Some(10), "a2"),
                row("/d/a3", Some("SAT-A"), Some(300), "a3"),
                row("/d/a4", Some("SAT-A"), Some(310), "a4"),
                row("/d/b1", Some("SAT-B"), Some(0), "b1"),
                row("/d/b2", Some("SAT-B"), Some(20), "b2"),
                row("/d/c1", Some("SAT-C"), Some(0), "c1"),
            ],
            // A late frame that bridges SAT-A's two passes; SAT-B and SAT-C untouched.
            vec![row("/d/a5", Some("SAT-A"), Some(150), "a5")],
            // SAT-C's content again under SAT-D, and a SAT-D frame of its own.
            vec![row("/d/d1", Some("SAT-D"), Some(5), "c1"), row("/d/d2", Some("SAT-D"), Some(15), "d2")],
            // Spaces around a name: the same pass target as SAT-B; no target; no time.
            vec![
                row("/d/b3", Some("  SAT-B "), Some(40), "b3"),
                row("/d/x1", None, Some(50), "x1"),
                row("/d/x2", Some("  "), Some(60), "x2"),
                row("/d/b4", Some("SAT-B"), None, "b4"),
            ],
            // A SAT-B file rewritten in place as SAT-E, far from SAT-E's other frames.
            vec![row("/d/b2", Some("SAT-E"), Some(5000), "e1"), row("/d/e2", Some("SAT-E"), Some(5010), "e2")],
            // New content that duplicates an untargeted frame.
            vec![row("/d/c2", Some("SAT-C"), Some(30), "x1")],
        ];
        let dirs = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
        let mut around = Catalog::open(dirs.0.path()).unwrap();
        let mut whole = Catalog::open(dirs.1.path()).unwrap();
        for (i, batch) in batches.iter().enumerate() {
            let now = t(10_000 + i as i64);
            let mut changed = Vec::new();
            for r in batch {
                changed.push(around.record_frame(r).unwrap().id);
                whole.record_frame(r).unwrap();
            }
            around.regroup_around(&cfg, &changed, now).unwrap();
            whole.regroup(&cfg, now).unwrap();
            assert_eq!(state(&around), state(&whole), "after batch {i}");
        }
        // A catalogued file turns out bad: its frame leaves its pass, which is found by its count.
        let now = t(20_000);
        for cat in [&mut around, &mut whole] {
            cat.record_rejected(std::path::Path::new("/d/a5"), None, "bad", None).unwrap();
        }
        around.regroup_around(&cfg, &[], now).unwrap();
        whole.regroup(&cfg, now).unwrap();
        assert_eq!(state(&around), state(&whole), "after a rejection");
        let passes = state(&around).passes;
        assert!(passes.iter().any(|p| p.target == "SAT-A" && p.n_frames == 2 && p.status != PassStatus::Superseded));
        assert!(passes.iter().any(|p| p.target == "SAT-E" && p.n_frames == 2));
    }
}
