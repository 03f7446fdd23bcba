//! Frames and files at intake: the rows intake records (new, unchanged, updated or moved
//! frames, and files rejected outright), the stamps that let intake skip unchanged files, and the
//! reads of frames back (for grouping, for a pass, for `satd status`). Apart because this is the
//! only part that writes the `frames`, `frame_path_history` and `rejected_files` tables outside a
//! regroup.

use std::path::{Path, PathBuf};
use std::time::UNIX_EPOCH;

use rusqlite::{params, Connection, OptionalExtension};
use serde::{Deserialize, Serialize};

use super::{path_text, to_i64, wall_clock, Catalog, CatalogError, CatalogTx, Ctx};
use crate::frame::{FrameInfo, SourceFormat};
use crate::group::{GroupInput, PassId};
use crate::time::UtcTime;

/// A frame's row id.
pub type FrameId = i64;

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
    pub fn from_info(frame: &FrameInfo, stamp: FileStamp, sha256: &str) -> FrameRow {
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
pub(super) fn content_key(sha256: &str, frame_in_file: u32) -> String {
    if frame_in_file == 0 {
        sha256.to_string()
    } else {
        format!("{sha256}#{frame_in_file}")
    }
}

impl Catalog {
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
}

pub(super) fn frames_for_grouping(conn: &Connection, path: &Path) -> Result<Vec<GroupInput>, CatalogError> {
    conn.prepare_cached(&format!("SELECT {GROUP_INPUT_COLUMNS} FROM frames ORDER BY id"))
        .and_then(|mut s| s.query_map([], group_input)?.collect())
        .ctx(path, "reading frames for grouping")
}

/// The columns [`group_input`] reads, in its order.
pub(super) const GROUP_INPUT_COLUMNS: &str = "id, sha256, frame_in_file, target, time_us";

/// A frame as grouping wants it, from a row of [`GROUP_INPUT_COLUMNS`].
pub(super) fn group_input(r: &rusqlite::Row<'_>) -> rusqlite::Result<GroupInput> {
    Ok(GroupInput {
        frame_id: r.get(0)?,
        sha256: content_key(&r.get::<_, String>(1)?, r.get(2)?),
        target: r.get(3)?,
        // A time outside the years 0001-9999 (stored by an older reader) is no time: the frame
        // is rejected and cannot give a pass an id that does not parse.
        time: r.get::<_, Option<i64>>(4)?.and_then(UtcTime::try_from_unix_us),
    })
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
}
