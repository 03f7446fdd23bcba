//! Intake: files and folders in, catalogued frames and regrouped passes out; bad files to quarantine.
//!
//! [`ingest_paths`] walks its paths recursively in sorted order, so two runs over the same tree do
//! the same thing in the same order (hidden folders, links to folders and the quarantine folder
//! are not entered; only names `ingest::is_candidate` accepts are considered). It skips files the
//! catalog already holds with the same size and modification time, hashes and decodes the rest in
//! parallel (rayon; decoding is the cost), and writes the results from this one thread in one
//! transaction per batch of files. A file whose content is wrong is recorded with its reason and
//! *moved* (renamed, never copied) into the quarantine folder with a `<name>.reason` file beside
//! it; where the quarantine is on another filesystem it is recorded where it lies. A file that
//! ends early, is empty or lacks its sidecar is recorded where it lies and never moved: a stalled
//! writer may still finish it, and a changed file is read again. A file that cannot be opened or
//! read just now (permissions, IO errors) is not recorded at all and is handed back in
//! [`IntakeSummary::retry`]. Every other input file is only ever read. The transaction that
//! records a batch also regroups the passes the batch can change (`regroup_around`: the targets of
//! its frames and of the passes that lost frames, closed under shared content), so frames and
//! passes commit together; the result is what a regroup of the whole catalog would give, at the
//! cost of those targets rather than of the catalog.
//!
//! This module deliberately does not watch folders or decide when a file being written is
//! complete (the daemon does, with `check_complete` and a settle time).

use std::collections::{BTreeMap, HashSet};
use std::fs;
use std::io::{self, Read, Write};
use std::path::{Path, PathBuf};
use std::time::{Instant, SystemTime, UNIX_EPOCH};

use rayon::prelude::*;
use sha2::{Digest, Sha256};

use crate::catalog::{hex, Catalog, CatalogError, FileStamp, FrameChange, FrameId, FrameRow, PassRow, PassUpdate};
use crate::group::{GroupConfig, PassId, RejectReason};
use crate::ingest::{is_candidate, raw, read_frame_infos, IngestError, ReaderConfig};
use crate::time::UtcTime;

/// Files decoded in parallel before their results are written in one transaction: enough to keep
/// every core busy and amortise the commit, few enough that decoded metadata stays small.
const BATCH_FILES: usize = 64;

/// Read buffer for hashing; files are streamed, never held whole just to hash them.
const HASH_BUF: usize = 1 << 20;

/// Settings of one intake run.
#[derive(Clone, Debug, PartialEq)]
pub struct IntakeOptions {
    /// How frames and their headers are read.
    pub reader: ReaderConfig,
    /// How frames are grouped into passes after intake.
    pub group: GroupConfig,
    /// Where unreadable files are moved, each with a `<name>.reason` file. Created if missing, and
    /// never walked even when it lies inside an input folder.
    pub quarantine_dir: PathBuf,
    /// The folders a symbolic link must resolve inside. A link found while walking a folder must
    /// lead inside that folder; a file named in `paths` that is a link must lead inside one of
    /// these (the daemon names its drop folders; empty takes a named link wherever it leads, as
    /// an operator's `satd ingest FILE` means). Links leading elsewhere are skipped with a warning.
    pub link_roots: Vec<PathBuf>,
    /// Follow every link wherever it leads (`ingest.follow_links_outside`).
    pub follow_links_outside: bool,
}

/// Where links may lead: the canonical folders, or anywhere.
struct LinkPolicy {
    roots: Vec<PathBuf>,
    anywhere: bool,
}

impl LinkPolicy {
    /// `None` if `path` is no link or may be followed; otherwise the warning that skips it.
    fn refusal(&self, path: &Path, walked_root: Option<&Path>) -> Option<String> {
        if self.anywhere || !fs::symlink_metadata(path).is_ok_and(|m| m.file_type().is_symlink()) {
            return None;
        }
        let target = fs::canonicalize(path).ok()?;
        let inside = match walked_root {
            Some(root) => target.starts_with(root),
            None => self.roots.is_empty() || self.roots.iter().any(|r| target.starts_with(r)),
        };
        (!inside).then(|| {
            format!(
                "{}: a link to {}, outside the folder it was found in; skipped (ingest.follow_links_outside)",
                path.display(),
                target.display()
            )
        })
    }
}

/// A file rejected in this run.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct IntakeRejection {
    pub path: PathBuf,
    pub reason: String,
    /// Where it was moved; `None` if moving failed (then see `IntakeSummary::warnings`).
    pub quarantined_to: Option<PathBuf>,
}

/// What one intake run did.
#[derive(Clone, Debug, PartialEq)]
pub struct IntakeSummary {
    /// Candidate frame files found under the given paths.
    pub n_seen: usize,
    /// Frames recorded as new, or as new content of a changed file.
    pub n_new_frames: usize,
    /// Files skipped because the catalog holds them with the same size, mtime (and hash).
    pub n_unchanged: usize,
    /// Files that could not be read and were rejected.
    pub n_rejected: usize,
    /// Frames of this run that grouping found to duplicate an earlier frame's content.
    pub n_duplicates: usize,
    /// Every current pass after regrouping (what `satd status` would show).
    pub passes: Vec<PassRow>,
    /// The passes this run's regrouping touched.
    pub pass_updates: Vec<PassUpdate>,
    /// This run's rejected files.
    pub rejected: Vec<IntakeRejection>,
    /// Problems that did not stop the run: unreadable sub-folders, files that changed while being
    /// read (left for the next run), non-candidate files named explicitly, failed moves.
    pub warnings: Vec<String>,
    /// Files that could not be read just now (permissions, IO errors): not recorded, to be
    /// offered again later.
    pub retry: Vec<RetryLater>,
    /// Where the time went, for the stage's log event and the throughput benchmark.
    pub timings: IntakeTimings,
}

/// Wall-clock seconds per intake step.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct IntakeTimings {
    /// Listing folders and the size+mtime test against the catalog.
    pub scan_s: f64,
    /// Hashing and decoding, in parallel.
    pub read_s: f64,
    /// Quarantine moves and catalog transactions.
    pub write_s: f64,
    /// Regrouping the passes the batch can change.
    pub regroup_s: f64,
}

/// Why an intake run stopped. Bad *files* never stop a run; they are rejected and quarantined.
#[derive(Debug, thiserror::Error)]
pub enum IntakeError {
    #[error(transparent)]
    Catalog(#[from] CatalogError),
    #[error("{}: cannot ingest: {source}", .path.display())]
    Input { path: PathBuf, source: io::Error },
    #[error("quarantine folder {}: {source}", .path.display())]
    Quarantine { path: PathBuf, source: io::Error },
}

/// The outcome of reading one file, computed in parallel.
enum FileOutcome {
    Frames {
        path: PathBuf,
        rows: Vec<FrameRow>,
    },
    Bad {
        path: PathBuf,
        stamp: FileStamp,
        reason: String,
        kind: BadKind,
    },
    /// Size or mtime moved while we read it: still being written; the next run takes it.
    Changed {
        path: PathBuf,
    },
}

/// A file that could not be read just now, and why (the OS error).
#[derive(Clone, Debug, PartialEq)]
pub struct RetryLater {
    pub path: PathBuf,
    pub reason: String,
}

/// What a file that did not read needs.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum BadKind {
    /// Its content is wrong for good: quarantined (moved when the quarantine is on the same
    /// filesystem, else recorded where it is).
    Content,
    /// It ends early, is empty or lacks its sidecar: a writer may not be done with it, so it is
    /// recorded where it is, never moved, and read again once it (or its sidecar) changes.
    Incomplete,
    /// It could not be opened or read just now (permissions, an IO error): not recorded at all,
    /// and tried again later.
    Transient,
}

impl BadKind {
    fn of(e: &IngestError) -> BadKind {
        match e {
            IngestError::Io { .. } => BadKind::Transient,
            IngestError::Empty { .. } | IngestError::Truncated { .. } | IngestError::Sidecar { .. } => {
                BadKind::Incomplete
            }
            _ => BadKind::Content,
        }
    }
}

/// Ingests files and folders into the catalog, then regroups; see the module documentation.
pub fn ingest_paths(
    catalog: &mut Catalog,
    paths: &[PathBuf],
    opts: &IntakeOptions,
) -> Result<IntakeSummary, IntakeError> {
    fs::create_dir_all(&opts.quarantine_dir)
        .map_err(|source| IntakeError::Quarantine { path: opts.quarantine_dir.clone(), source })?;
    let quarantine = fs::canonicalize(&opts.quarantine_dir)
        .map_err(|source| IntakeError::Quarantine { path: opts.quarantine_dir.clone(), source })?;

    let mut timings = IntakeTimings::default();
    let t_scan = Instant::now();
    let mut warnings = Vec::new();
    let links = LinkPolicy {
        roots: opts.link_roots.iter().filter_map(|r| fs::canonicalize(r).ok()).collect(),
        anywhere: opts.follow_links_outside,
    };
    // The catalog records absolute paths: a relative one would name another file, or none, for
    // a daemon or a later command started in another working directory.
    let paths: Vec<PathBuf> = paths.iter().map(|p| std::path::absolute(p).unwrap_or_else(|_| p.clone())).collect();
    let files = collect_files(&paths, &quarantine, &links, &mut warnings)?;
    let mut summary = IntakeSummary {
        n_seen: files.len(),
        n_new_frames: 0,
        n_unchanged: 0,
        n_rejected: 0,
        n_duplicates: 0,
        passes: Vec::new(),
        pass_updates: Vec::new(),
        rejected: Vec::new(),
        warnings: Vec::new(),
        retry: Vec::new(),
        timings: IntakeTimings::default(),
    };

    // The cheap test first: a file with the catalogued size and mtime is not opened at all.
    let mut todo = Vec::new();
    for path in files {
        match fs::metadata(&path) {
            Ok(md) => {
                let stamp = stamp_with_sidecar(&path, &md);
                if path.to_str().is_some() && catalog.file_stamp(&path)? == Some(stamp) {
                    summary.n_unchanged += 1;
                } else {
                    todo.push((path, stamp));
                }
            }
            // Vanished between listing and stat (a camera's temp file): nothing to ingest.
            Err(e) => warnings.push(format!("{}: skipped: {e}", path.display())),
        }
    }

    timings.scan_s = t_scan.elapsed().as_secs_f64();

    // A batch that was being decoded when the process died (a decoder crash, the OOM killer) is
    // read again one file at a time, and a file that was alone in its batch then is the one that
    // kills the reader: it is quarantined unread, so a restart cannot stop on it again.
    let state_dir = catalog.path().parent().map_or_else(|| PathBuf::from("."), Path::to_path_buf);
    let marker = state_dir.join(format!("{IN_PROGRESS_PREFIX}{}.json", std::process::id()));
    let (suspects, dead_markers) = read_in_progress(&state_dir);
    let (suspect_todo, rest): (Vec<_>, Vec<_>) = todo.into_iter().partition(|(p, _)| suspects.contains(p));
    let mut batches: Vec<&[(PathBuf, FileStamp)]> = Vec::new();
    let mut poison: Vec<&(PathBuf, FileStamp)> = Vec::new();
    if suspects.len() == 1 {
        poison.extend(suspect_todo.iter());
    } else {
        batches.extend(suspect_todo.chunks(1));
    }
    batches.extend(rest.chunks(BATCH_FILES));
    if batches.is_empty() && !poison.is_empty() {
        batches.push(&[]);
    }

    if batches.is_empty() {
        // Nothing to read: the suspects are gone or catalogued since.
        for m in &dead_markers {
            let _ = fs::remove_file(m);
        }
    }

    let mut updates: BTreeMap<PassId, PassUpdate> = BTreeMap::new();
    let mut n_batches = 0;
    for batch in batches {
        n_batches += 1;
        let t_read = Instant::now();
        write_in_progress(&marker, batch).map_err(|source| IntakeError::Input { path: marker.clone(), source })?;
        // Our own marker now covers whatever is being read; the dead runs' markers are spent.
        for m in &dead_markers {
            let _ = fs::remove_file(m);
        }
        let mut outcomes: Vec<FileOutcome> =
            batch.par_iter().map(|(path, stamp)| read_file(path, *stamp, &opts.reader)).collect();
        outcomes.extend(poison.drain(..).map(|(path, stamp)| FileOutcome::Bad {
            path: path.clone(),
            stamp: *stamp,
            reason:
                "satd stopped while reading this file, alone, at its last attempt; it is not read again".to_string(),
            kind: BadKind::Content,
        }));
        timings.read_s += t_read.elapsed().as_secs_f64();
        let t_write = Instant::now();
        // Moves happen before the transaction so the catalog records where each file went.
        let mut bad = Vec::new();
        let mut good = Vec::new();
        for outcome in outcomes {
            match outcome {
                FileOutcome::Frames { path, rows } => good.push((path, rows)),
                FileOutcome::Bad { path, reason, kind: BadKind::Transient, .. } => {
                    warnings.push(format!("{}: cannot be read now ({reason}); tried again later", path.display()));
                    summary.retry.push(RetryLater { path, reason });
                }
                FileOutcome::Bad { path, stamp, reason, kind: BadKind::Incomplete } => {
                    let reason = format!("{reason}; left in place, read again once it changes");
                    bad.push((path, stamp, reason, None));
                }
                FileOutcome::Bad { path, stamp, reason, kind: BadKind::Content } => {
                    let moved = match quarantine_file(&path, &reason, &opts.quarantine_dir) {
                        Ok(dest) => Some(dest),
                        Err(e) => {
                            warnings.push(format!(
                                "{}: rejected ({reason}) but not moved to quarantine: {e}",
                                path.display()
                            ));
                            None
                        }
                    };
                    bad.push((path, stamp, reason, moved));
                }
                FileOutcome::Changed { path } => {
                    warnings.push(format!("{}: changed while being read; left for the next run", path.display()))
                }
            }
        }
        let mut batch_ids = HashSet::new();
        let mut regroup_s = 0.0;
        let regrouped = catalog.write(|w| {
            for (path, rows) in &good {
                let mut all_unchanged = true;
                for row in rows {
                    let rec = match w.record_moved_frame(row)? {
                        Some(moved) => moved,
                        None => w.record_frame(row)?,
                    };
                    if !matches!(rec.change, FrameChange::Unchanged | FrameChange::Moved) {
                        all_unchanged = false;
                        summary.n_new_frames += 1;
                        batch_ids.insert(rec.id);
                    }
                }
                // A multi-frame file rewritten shorter must not keep its old tail.
                w.retain_frames_of_file(path, u32::try_from(rows.len()).unwrap_or(u32::MAX))?;
                if all_unchanged {
                    // Touched but identical content (same hash): nothing new.
                    summary.n_unchanged += 1;
                }
            }
            for (path, stamp, reason, moved) in &bad {
                w.record_rejected(path, (moved.is_none()).then_some(*stamp), reason, moved.as_deref())?;
            }
            // The frames and the passes they change commit together: a crash leaves both or
            // neither.
            let t_regroup = Instant::now();
            let changed: Vec<FrameId> = batch_ids.iter().copied().collect();
            let regrouped = w.regroup_around(&opts.group, &changed, now())?;
            regroup_s = t_regroup.elapsed().as_secs_f64();
            Ok(regrouped)
        })?;
        let _ = fs::remove_file(&marker);
        summary.n_duplicates += regrouped
            .rejected
            .iter()
            .filter(|r| matches!(r.reason, RejectReason::Duplicate { .. }) && batch_ids.contains(&r.frame_id))
            .count();
        for u in regrouped.updates {
            updates.insert(u.id.clone(), u);
        }
        timings.regroup_s += regroup_s;
        summary.n_rejected += bad.len();
        summary.rejected.extend(bad.into_iter().map(|(path, _, reason, quarantined_to)| IntakeRejection {
            path,
            reason,
            quarantined_to,
        }));
        timings.write_s += t_write.elapsed().as_secs_f64() - regroup_s;
        crate::durable::crash_point("frames_recorded");
    }
    if n_batches == 0 {
        // Nothing read: still settle passes that lost frames since (a file rejected elsewhere).
        let t_regroup = Instant::now();
        for u in catalog.regroup_around(&opts.group, &[], now())?.updates {
            updates.insert(u.id.clone(), u);
        }
        timings.regroup_s = t_regroup.elapsed().as_secs_f64();
    }
    summary.pass_updates = updates.into_values().collect();
    summary.passes = catalog.passes()?;
    summary.warnings = warnings;
    summary.timings = timings;
    Ok(summary)
}

fn now() -> UtcTime {
    let us = SystemTime::now().duration_since(UNIX_EPOCH).map_or(0, |d| d.as_micros());
    UtcTime::from_unix_us(i64::try_from(us).unwrap_or(i64::MAX))
}

/// A file's stamp; for frames described by a sidecar (`.raw`, SER videos, optionally PNG/TIFF) the
/// later of the two modification times, so editing a sidecar gets the frame read again.
fn stamp_with_sidecar(path: &Path, md: &fs::Metadata) -> FileStamp {
    let mut stamp = FileStamp::of(md);
    if let Some(sidecar) = raw::find_sidecar(path) {
        if let Ok(smd) = fs::metadata(sidecar) {
            stamp.mtime_ns = stamp.mtime_ns.max(FileStamp::of(&smd).mtime_ns);
        }
    }
    stamp
}

/// Candidate files under `paths`, sorted and without repeats. A path that does not exist is an
/// error (an operator typo should not pass silently); trouble below it is a warning.
fn collect_files(
    paths: &[PathBuf],
    quarantine: &Path,
    links: &LinkPolicy,
    warnings: &mut Vec<String>,
) -> Result<Vec<PathBuf>, IntakeError> {
    let mut files = Vec::new();
    for path in paths {
        let md = fs::metadata(path).map_err(|source| IntakeError::Input { path: path.clone(), source })?;
        if md.is_dir() {
            let root = fs::canonicalize(path).map_err(|source| IntakeError::Input { path: path.clone(), source })?;
            walk(path, &Walk { quarantine, links, root: &root }, &mut files, warnings);
        } else if let Some(refusal) = links.refusal(path, None) {
            warnings.push(refusal);
        } else if !md.is_file() {
            // A FIFO or a device (or a link to one) never ends: reading it would hang intake.
            warnings.push(format!("{}: not a regular file (a FIFO, socket or device); skipped", path.display()));
        } else if is_candidate(path) {
            files.push(path.clone());
        } else {
            warnings.push(format!("{}: not a frame file name (see `satd inspect`); skipped", path.display()));
        }
    }
    files.sort();
    files.dedup();
    Ok(files)
}

/// A folder holding a file of this name is not walked: operators mark folders that hold
/// non-observations (the simulator's `truth/`, calibration masters, scratch) this way.
pub const IGNORE_MARKER: &str = ".satd-ignore";

/// What a folder walk needs besides the folder: what to leave out and where links may lead.
struct Walk<'a> {
    quarantine: &'a Path,
    links: &'a LinkPolicy,
    /// The canonical folder the walk started at; links must resolve inside it.
    root: &'a Path,
}

fn walk(dir: &Path, w: &Walk<'_>, files: &mut Vec<PathBuf>, warnings: &mut Vec<String>) {
    if fs::canonicalize(dir).is_ok_and(|c| c == w.quarantine) || dir.join(IGNORE_MARKER).exists() {
        return;
    }
    let entries = match fs::read_dir(dir) {
        Ok(rd) => rd,
        Err(e) => {
            warnings.push(format!("{}: cannot list folder: {e}", dir.display()));
            return;
        }
    };
    let mut entries: Vec<PathBuf> = entries.filter_map(|e| e.ok().map(|e| e.path())).collect();
    entries.sort();
    for path in entries {
        // Symbolic links to files are followed (inside the walked folder, unless configured
        // otherwise); links to folders are not, so a link loop cannot make the walk endless.
        let Ok(lmd) = fs::symlink_metadata(&path) else {
            continue;
        };
        if lmd.is_dir() {
            let hidden = path.file_name().is_some_and(|n| n.to_string_lossy().starts_with('.'));
            if !hidden {
                walk(&path, w, files, warnings);
            }
        } else if is_candidate(&path) && fs::metadata(&path).is_ok_and(|m| m.is_file()) {
            match w.links.refusal(&path, Some(w.root)) {
                Some(refusal) => warnings.push(refusal),
                None => files.push(path),
            }
        }
    }
}

/// Beside the catalog, `intake-in-progress-<pid>.json`: the files of the batch that process is
/// decoding now (one per process: `satd ingest` and the daemon may take files at once).
pub const IN_PROGRESS_PREFIX: &str = "intake-in-progress-";

/// The files that runs which have since died were decoding when they stopped, and their marker
/// files. A live process's marker (another intake running now) is left alone.
fn read_in_progress(state_dir: &Path) -> (Vec<PathBuf>, Vec<PathBuf>) {
    let (mut suspects, mut markers) = (Vec::new(), Vec::new());
    let Ok(entries) = fs::read_dir(state_dir) else { return (suspects, markers) };
    for e in entries.filter_map(|e| e.ok()) {
        let name = e.file_name().to_string_lossy().into_owned();
        let Some(pid) = name.strip_prefix(IN_PROGRESS_PREFIX).and_then(|r| r.strip_suffix(".json")) else {
            continue;
        };
        let Ok(pid) = pid.parse::<u32>() else { continue };
        if pid != std::process::id() && process_alive(pid) {
            continue;
        }
        let paths: Vec<PathBuf> =
            fs::read(e.path()).ok().and_then(|b| serde_json::from_slice(&b).ok()).unwrap_or_default();
        suspects.extend(paths);
        markers.push(e.path());
    }
    suspects.sort();
    suspects.dedup();
    (suspects, markers)
}

/// Whether `pid` names a live process. `/proc/<n>` also answers for a thread id of any process,
/// and thread ids are taken from the same numbers, so a dead intake's pid soon reads as alive
/// unless the entry is checked to be a process (its thread-group id is itself).
fn process_alive(pid: u32) -> bool {
    fs::read_to_string(format!("/proc/{pid}/status"))
        .is_ok_and(|s| s.lines().any(|l| l.strip_prefix("Tgid:").is_some_and(|t| t.trim() == pid.to_string())))
}

/// Names the batch about to be decoded, durably (a crash right after must find it).
fn write_in_progress(marker: &Path, batch: &[(PathBuf, FileStamp)]) -> io::Result<()> {
    let paths: Vec<&PathBuf> = batch.iter().map(|(p, _)| p).collect();
    let tmp = marker.with_extension("json.tmp");
    let mut f = fs::File::create(&tmp)?;
    f.write_all(&serde_json::to_vec(&paths).map_err(io::Error::other)?)?;
    f.sync_all()?;
    fs::rename(&tmp, marker)
}

/// Hashes and decodes one file. Runs on a rayon worker; touches nothing but the file.
fn read_file(path: &Path, stamp: FileStamp, reader: &ReaderConfig) -> FileOutcome {
    let bad = |reason: String, kind: BadKind| FileOutcome::Bad { path: path.to_path_buf(), stamp, reason, kind };
    if path.to_str().is_none() {
        return bad("file name is not valid UTF-8".to_string(), BadKind::Content);
    }
    let sha256 = match hash_file(path) {
        Ok(h) => h,
        Err(e) => return bad(format!("cannot read file: {e}"), BadKind::Transient),
    };
    crate::durable::crash_point_for("decoding", path);
    let frames = match read_frame_infos(path, reader) {
        Ok(frames) if frames.is_empty() => return bad("no frames in file".to_string(), BadKind::Content),
        Ok(frames) => frames,
        Err(e) => return bad(e.reason(), BadKind::of(&e)),
    };
    // A file still being written would be recorded with a hash of bytes it no longer has.
    match fs::metadata(path) {
        Ok(md) if stamp_with_sidecar(path, &md) == stamp => {}
        _ => return FileOutcome::Changed { path: path.to_path_buf() },
    }
    let rows = frames
        .iter()
        .map(|f| {
            let mut row = FrameRow::from_info(f, stamp, &sha256);
            // The catalog's key is the path we were given, whatever the reader put in the meta.
            row.path = path.to_path_buf();
            row
        })
        .collect();
    FileOutcome::Frames { path: path.to_path_buf(), rows }
}

/// SHA-256 of a file, streamed.
pub fn hash_file(path: &Path) -> io::Result<String> {
    let mut file = fs::File::open(path)?;
    let mut hasher = Sha256::new();
    let mut buf = vec![0u8; HASH_BUF];
    loop {
        let n = match file.read(&mut buf) {
            Ok(0) => break,
            Ok(n) => n,
            Err(e) if e.kind() == io::ErrorKind::Interrupted => continue,
            Err(e) => return Err(e),
        };
        hasher.update(&buf[..n]);
    }
    Ok(hex(&hasher.finalize()))
}

/// Moves a bad file into `dir` under a free name, with `<name>.reason` beside it holding the
/// reason, the original path and the time. Returns where the file went.
///
/// The `.reason` file is created first with `create_new`, which reserves the name even against
/// another satd process quarantining a file of the same name at the same moment. The move is a
/// rename only: across filesystems (`EXDEV`) nothing moves, the `.reason` file is removed again
/// and the error returned, and the caller records the file where it lies.
pub fn quarantine_file(file: &Path, reason: &str, dir: &Path) -> io::Result<PathBuf> {
    fs::create_dir_all(dir)?;
    let name = file.file_name().map_or_else(|| "file".into(), |n| n.to_string_lossy().into_owned());
    let (stem, ext) = match name.rfind('.') {
        Some(i) if i > 0 => (&name[..i], &name[i..]),
        _ => (name.as_str(), ""),
    };
    let mut n = 0u32;
    let (dest, reason_path, mut reason_file) = loop {
        let candidate = if n == 0 { name.clone() } else { format!("{stem}.{n}{ext}") };
        let dest = dir.join(&candidate);
        let reason_path = dir.join(format!("{candidate}.reason"));
        n += 1;
        if fs::symlink_metadata(&dest).is_ok() {
            continue;
        }
        match fs::OpenOptions::new().write(true).create_new(true).open(&reason_path) {
            Ok(f) => break (dest, reason_path, f),
            Err(e) if e.kind() == io::ErrorKind::AlreadyExists && n < 100_000 => continue,
            Err(e) => return Err(e),
        }
    };
    let text = format!("reason: {reason}\noriginal: {}\nat: {}\n", file.display(), now().to_iso());
    let moved = reason_file
        .write_all(text.as_bytes())
        .and_then(|()| reason_file.sync_all())
        .and_then(|()| move_file(file, &dest));
    if let Err(e) = moved {
        let _ = fs::remove_file(&reason_path);
        return Err(e);
    }
    if let Ok(d) = fs::File::open(dir) {
        let _ = d.sync_all();
    }
    Ok(dest)
}

/// A rename, never a copy: a copy then unlink across filesystems would lose whatever a writer
/// added after the copy. A quarantine on another filesystem gets the error, and the caller
/// records the file where it is.
fn move_file(from: &Path, to: &Path) -> io::Result<()> {
    fs::rename(from, to)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_quarantine_on_another_filesystem_moves_nothing() {
        use std::os::unix::fs::MetadataExt;
        let drop = tempfile::tempdir().unwrap();
        // /dev/shm is a tmpfs on Linux hosts and containers alike; the temp folder is not.
        let Ok(elsewhere) = tempfile::tempdir_in("/dev/shm") else {
            eprintln!("SKIPPED: no /dev/shm to put a quarantine on another filesystem");
            return;
        };
        let dev = |p: &Path| fs::metadata(p).unwrap().dev();
        if dev(drop.path()) == dev(elsewhere.path()) {
            eprintln!("SKIPPED: /dev/shm and the temp folder share a filesystem here");
            return;
        }
        let f = drop.path().join("bad.fits");
        fs::write(&f, "junk").unwrap();
        let q = elsewhere.path().join("quarantine");
        let err = quarantine_file(&f, "not FITS", &q).unwrap_err();
        assert_eq!(err.kind(), io::ErrorKind::CrossesDevices);
        // Nothing copied, nothing left half-done: the file is where it was, whole.
        assert_eq!(fs::read_to_string(&f).unwrap(), "junk");
        assert_eq!(fs::read_dir(&q).unwrap().count(), 0);
    }

    #[test]
    fn quarantine_picks_free_names_and_writes_reasons() {
        let drop = tempfile::tempdir().unwrap();
        let q = drop.path().join("quarantine");
        for i in 0..3 {
            let f = drop.path().join("bad.fits");
            fs::write(&f, format!("junk {i}")).unwrap();
            let dest = quarantine_file(&f, "zero-length file", &q).unwrap();
            let want = ["bad.fits", "bad.1.fits", "bad.2.fits"][i];
            assert_eq!(dest, q.join(want));
            assert!(!f.exists());
            assert_eq!(fs::read_to_string(&dest).unwrap(), format!("junk {i}"));
            let reason = fs::read_to_string(q.join(format!("{want}.reason"))).unwrap();
            assert!(
                reason.starts_with(&format!("reason: zero-length file\noriginal: {}\nat: ", f.display())),
                "{reason}"
            );
        }
    }

    #[test]
    fn hash_matches_a_known_digest() {
        let dir = tempfile::tempdir().unwrap();
        let f = dir.path().join("abc");
        fs::write(&f, b"abc").unwrap();
        // FIPS 180-2 example.
        assert_eq!(hash_file(&f).unwrap(), "ba7816bf8f01cfea414140de5dae2223b00361a396177a9cb410ff61f20015ad");
    }
}
