//! Drop-directory watching: which files are complete and may be ingested.
//!
//! Two sources of observations feed one [`SettleTracker`]: raw inotify events through `notify`
//! (for `mode = "watch"` folders) and periodic scans (every folder at the rescan interval as the
//! backstop for a lost or overflowed inotify queue; `mode = "poll"` folders, e.g. NFS mounts that
//! deliver no events, much more often). A file is handed on once:
//! - it was renamed or moved into place (`Name(To)`/`Name(Both)`): the writer has finished;
//! - or it was closed after writing and its own structure checks out (`ingest::check_complete`);
//! - or its size and mtime have been stable for the settle time and its structure checks out;
//! - or, failing the structure check, it has been stable for [`INCOMPLETE_GRACE_FACTOR`] times the
//!   settle time: then intake reads it and records it with its reason (a file whose content is
//!   wrong is quarantined; one that ends early is recorded where it lies and read again if it
//!   changes, since a stalled writer may still finish it).
//!
//! Temporary and hidden names (`*.part`, `.*`), hidden folders, the quarantine folder and folders
//! marked with a `.satd-ignore` file (as `satd ingest` skips them) are never considered. Files the catalog already holds with the same size and mtime are not re-settled, so
//! a restart over a full drop folder costs a `stat` per file, not a header read.
//!
//! The watcher runs on its own thread (it does blocking `stat`s and header reads) and reports
//! through a callback; it deliberately does not ingest, decode pixels or touch the catalog beyond
//! reading file stamps.

use std::collections::HashMap;
use std::fs;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc;
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use notify::event::{AccessKind, AccessMode, CreateKind, ModifyKind, RenameMode};
use notify::{EventKind, EventKindMask, RecursiveMode, Watcher};

use crate::catalog::{Catalog, FileStamp};
use crate::config::{DropDir, DropMode};
use crate::ingest::intake::IGNORE_MARKER;
use crate::ingest::{check_complete, is_candidate};

/// A stable file that fails its structure check is handed to intake (which records why) after
/// this many settle times: long enough for a stalled writer to resume, short enough that a bad
/// file does not sit unreported.
pub const INCOMPLETE_GRACE_FACTOR: f64 = 20.0;

/// What an observation says about how the file got its current content.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Hint {
    /// Found by a scan or created: nothing known about the writer.
    Seen,
    /// Data or metadata changed: a writer is active.
    Modified,
    /// A writer closed it (inotify `IN_CLOSE_WRITE`); writers may reopen, so this is not proof.
    ClosedWrite,
    /// Renamed or moved into its name: the writer is done (temp-then-rename, `mv`).
    RenamedIn,
}

#[derive(Clone, Debug)]
struct Candidate {
    stamp: FileStamp,
    /// When the file was first seen with `stamp`.
    stable_since: Instant,
    renamed_in: bool,
    closed: bool,
    /// The structure check's answer for `stamp`, once asked (it reads the header).
    complete: Option<bool>,
}

/// Decides when files are complete; pure apart from the callbacks it is given, so the rules are
/// tested with a fake clock and fake files.
#[derive(Debug)]
pub struct SettleTracker {
    settle: Duration,
    grace: Duration,
    pending: HashMap<PathBuf, Candidate>,
    /// Files already handed on, with the stamp they had: the same stamp again is not news.
    taken: HashMap<PathBuf, FileStamp>,
}

impl SettleTracker {
    pub fn new(settle: Duration) -> SettleTracker {
        SettleTracker {
            settle,
            grace: settle.mul_f64(INCOMPLETE_GRACE_FACTOR),
            pending: HashMap::new(),
            taken: HashMap::new(),
        }
    }

    /// Files being watched for completion.
    pub fn n_pending(&self) -> usize {
        self.pending.len()
    }

    /// Marks a file as already handed on with `stamp` (e.g. the catalog holds it unchanged).
    pub fn mark_taken(&mut self, path: PathBuf, stamp: FileStamp) {
        self.pending.remove(&path);
        self.taken.insert(path, stamp);
    }

    /// Whether `path` with `stamp` was already handed on.
    pub fn is_taken(&self, path: &Path, stamp: FileStamp) -> bool {
        self.taken.get(path) == Some(&stamp)
    }

    /// Records an observation of `path` with its current `stamp`.
    pub fn observe(&mut self, path: &Path, stamp: FileStamp, hint: Hint, now: Instant) {
        if self.is_taken(path, stamp) && !self.pending.contains_key(path) {
            return;
        }
        let c = self.pending.entry(path.to_path_buf()).or_insert_with(|| Candidate {
            stamp,
            stable_since: now,
            renamed_in: false,
            closed: false,
            complete: None,
        });
        if c.stamp != stamp {
            *c = Candidate { stamp, stable_since: now, renamed_in: false, closed: false, complete: None };
        }
        match hint {
            Hint::RenamedIn => c.renamed_in = true,
            Hint::ClosedWrite => c.closed = true,
            // A write after a close means the writer came back: the close proved nothing.
            Hint::Modified => c.closed = false,
            Hint::Seen => {}
        }
    }

    /// Stops tracking a file (removed, or renamed away).
    pub fn forget(&mut self, path: &Path) {
        self.pending.remove(path);
        self.taken.remove(path);
    }

    /// The files complete at `now`, each returned once per content. `stat` gives a file's current
    /// stamp (`None`: gone); `complete` is the structure check.
    pub fn due(
        &mut self,
        now: Instant,
        stat: &mut dyn FnMut(&Path) -> Option<FileStamp>,
        complete: &mut dyn FnMut(&Path) -> bool,
    ) -> Vec<PathBuf> {
        let mut ready = Vec::new();
        let mut gone = Vec::new();
        for (path, c) in self.pending.iter_mut() {
            let Some(stamp) = stat(path) else {
                gone.push(path.clone());
                continue;
            };
            if stamp != c.stamp {
                // Still being written: the settle clock starts again, and a rename or close seen
                // for the old content no longer vouches for the new one.
                *c = Candidate { stamp, stable_since: now, renamed_in: false, closed: false, complete: None };
                continue;
            }
            let stable_for = now.saturating_duration_since(c.stable_since);
            let take = if c.renamed_in {
                true
            } else if c.closed || stable_for >= self.settle {
                let ok = *c.complete.get_or_insert_with(|| complete(path));
                ok || stable_for >= self.grace
            } else {
                false
            };
            if take {
                ready.push(path.clone());
            }
        }
        for path in gone {
            self.pending.remove(&path);
        }
        for path in &ready {
            if let Some(c) = self.pending.remove(path) {
                self.taken.insert(path.clone(), c.stamp);
            }
        }
        ready.sort();
        ready
    }
}

/// Why the watcher could not start.
#[derive(Debug, thiserror::Error)]
pub enum WatchError {
    #[error("drop folder {}: {source}", .path.display())]
    DropDir { path: PathBuf, source: std::io::Error },
    #[error("drop folder {}: cannot watch: {source}", .path.display())]
    Notify { path: PathBuf, source: notify::Error },
    #[error("starting the watcher thread: {0}")]
    Thread(std::io::Error),
}

/// Settings of the watcher.
#[derive(Clone, Debug)]
pub struct WatchOptions {
    pub drops: Vec<DropDir>,
    pub quarantine_dir: PathBuf,
    /// The catalog's folder, to skip files already catalogued with the same stamp.
    pub state_dir: PathBuf,
    pub settle: Duration,
    pub rescan_interval: Duration,
}

impl WatchOptions {
    /// How often `poll` folders are scanned and pending files are checked: a fraction of the
    /// settle time, so a file is taken at most this late, within sane bounds.
    pub fn poll_interval(&self) -> Duration {
        self.settle.div_f64(2.0).clamp(Duration::from_millis(100), Duration::from_secs(2)).min(self.rescan_interval)
    }
}

/// The running watcher thread; dropping it does not stop it, [`DropWatcher::stop`] does.
pub struct DropWatcher {
    stop: Arc<AtomicBool>,
    thread: Option<JoinHandle<()>>,
}

impl DropWatcher {
    /// Stops watching and waits for the thread (at most one poll interval).
    pub fn stop(&mut self) {
        self.stop.store(true, Ordering::SeqCst);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

/// Starts watching: creates missing drop folders, registers inotify watches for `watch` folders,
/// then scans every folder once (files that arrived while satd was down) and reports each complete
/// file through `on_settled`, from the watcher's thread.
pub fn spawn(opts: WatchOptions, on_settled: impl FnMut(PathBuf) + Send + 'static) -> Result<DropWatcher, WatchError> {
    for d in &opts.drops {
        fs::create_dir_all(&d.path).map_err(|source| WatchError::DropDir { path: d.path.clone(), source })?;
    }
    let (raw_tx, raw_rx) = mpsc::channel();
    // Close(Write) is wanted (a writer has finished the file); Close(NoWrite) and Open are noise
    // from our own reads.
    let config = notify::Config::default().with_event_kinds(EventKindMask::CORE | EventKindMask::ACCESS_CLOSE);
    let mut watcher = notify::RecommendedWatcher::new(raw_tx, config)
        .map_err(|source| WatchError::Notify { path: PathBuf::new(), source })?;
    let mut watched = Vec::new();
    for d in opts.drops.iter().filter(|d| d.mode == DropMode::Watch) {
        watcher
            .watch(&d.path, RecursiveMode::Recursive)
            .map_err(|source| WatchError::Notify { path: d.path.clone(), source })?;
        watched.push(WatchedDrop { path: d.path.clone(), identity: folder_identity(&d.path) });
    }
    let stop = Arc::new(AtomicBool::new(false));
    let thread_stop = stop.clone();
    let thread = std::thread::Builder::new()
        .name("satd-watch".into())
        .spawn(move || {
            // The watcher lives as long as the loop: dropping it removes the inotify watches.
            let mut watches = Watches { watcher, watched };
            watch_loop(opts, raw_rx, thread_stop, &mut watches, on_settled);
        })
        .map_err(WatchError::Thread)?;
    Ok(DropWatcher { stop, thread: Some(thread) })
}

/// A watched drop folder and the (device, inode) its watch was put on.
struct WatchedDrop {
    path: PathBuf,
    identity: Option<(u64, u64)>,
}

/// The inotify watches and what they were put on. An inotify watch follows its inode: a drop
/// folder deleted and made again (an operator's `rm -r` and `mkdir`, a remount) is a new inode
/// without a watch, whose files only a rescan would see.
struct Watches {
    watcher: notify::RecommendedWatcher,
    watched: Vec<WatchedDrop>,
}

fn folder_identity(path: &Path) -> Option<(u64, u64)> {
    use std::os::unix::fs::MetadataExt;
    fs::metadata(path).ok().filter(|m| m.is_dir()).map(|m| (m.dev(), m.ino()))
}

impl Watches {
    /// Puts a new watch on every drop folder whose inode changed since its watch was put on,
    /// and returns those folders (to be walked: files may have landed before the new watch). A
    /// folder that is gone is reported once and watched again when it comes back.
    fn renew(&mut self) -> Vec<PathBuf> {
        let mut renewed = Vec::new();
        for w in &mut self.watched {
            let now = folder_identity(&w.path);
            if now == w.identity {
                continue;
            }
            let _ = self.watcher.unwatch(&w.path);
            match now {
                None => tracing::warn!(path = %w.path.display(), "drop_folder_missing"),
                Some(_) => match self.watcher.watch(&w.path, RecursiveMode::Recursive) {
                    Ok(()) => {
                        tracing::info!(path = %w.path.display(), "drop_folder_watched_again");
                        renewed.push(w.path.clone());
                    }
                    Err(e) => {
                        // Tried again at the next poll.
                        tracing::warn!(path = %w.path.display(), error = %e, "drop_folder_watch_failed");
                        continue;
                    }
                },
            }
            w.identity = now;
        }
        renewed
    }
}

/// Cached catalog look-ups for "already catalogued with this stamp"; without a readable catalog
/// every file is simply settled and intake's own stamp test skips it.
struct Known {
    catalog: Option<Catalog>,
}

impl Known {
    fn contains(&self, path: &Path, stamp: FileStamp) -> bool {
        self.catalog.as_ref().and_then(|c| c.file_stamp(path).ok().flatten()) == Some(stamp)
    }
}

struct Scanner {
    quarantine: Option<PathBuf>,
}

impl Scanner {
    /// A folder that is hidden, the quarantine, or marked with `.satd-ignore` (as `satd ingest`
    /// skips it: the simulator's `truth/`, calibration masters, scratch).
    fn excluded_dir(&self, dir: &Path) -> bool {
        let hidden = dir.file_name().is_some_and(|n| n.to_string_lossy().starts_with('.'));
        hidden
            || dir.join(IGNORE_MARKER).exists()
            || self.quarantine.as_ref().is_some_and(|q| fs::canonicalize(dir).is_ok_and(|c| &c == q))
    }

    /// Whether any folder between `path` and its drop root is excluded, or the root is marked.
    fn excluded_path(&self, path: &Path, roots: &[DropDir]) -> bool {
        let Some(root) = roots.iter().find(|r| path.starts_with(&r.path)) else {
            return true;
        };
        let mut dir = path.parent();
        while let Some(d) = dir {
            if d == root.path {
                return d.join(IGNORE_MARKER).exists();
            }
            if self.excluded_dir(d) {
                return true;
            }
            dir = d.parent();
        }
        false
    }

    /// Candidate files below `dir`, recursively (links to folders are not followed); nothing if
    /// `dir` itself is hidden or the quarantine.
    fn walk(&self, dir: &Path, out: &mut Vec<PathBuf>) {
        if !self.excluded_dir(dir) {
            self.walk_root(dir, out);
        }
    }

    /// Like [`Scanner::walk`] for a drop folder itself, which may have any name.
    fn walk_root(&self, dir: &Path, out: &mut Vec<PathBuf>) {
        if dir.join(IGNORE_MARKER).exists() {
            return;
        }
        let Ok(entries) = fs::read_dir(dir) else {
            return;
        };
        // The listing is later than the check above: a marker written in between shows here.
        let entries: Vec<fs::DirEntry> = entries.filter_map(|e| e.ok()).collect();
        if entries.iter().any(|e| e.file_name() == IGNORE_MARKER) {
            return;
        }
        for entry in entries {
            let path = entry.path();
            match entry.file_type() {
                Ok(t) if t.is_dir() => self.walk(&path, out),
                Ok(_) if is_candidate(&path) => out.push(path),
                _ => {}
            }
        }
    }
}

fn stamp_of(path: &Path) -> Option<FileStamp> {
    fs::metadata(path).ok().filter(|m| m.is_file()).map(|m| FileStamp::of(&m))
}

fn watch_loop(
    opts: WatchOptions,
    raw_rx: mpsc::Receiver<notify::Result<notify::Event>>,
    stop: Arc<AtomicBool>,
    watches: &mut Watches,
    mut on_settled: impl FnMut(PathBuf),
) {
    let known = Known { catalog: Catalog::open(&opts.state_dir).ok() };
    let scanner = Scanner { quarantine: fs::canonicalize(&opts.quarantine_dir).ok() };
    let mut tracker = SettleTracker::new(opts.settle);
    let poll = opts.poll_interval();
    let mut observe = |tracker: &mut SettleTracker, path: &Path, hint: Hint| {
        if !is_candidate(path) {
            return;
        }
        let Some(stamp) = stamp_of(path) else { return };
        if tracker.is_taken(path, stamp) {
            return;
        }
        if known.contains(path, stamp) {
            tracker.mark_taken(path.to_path_buf(), stamp);
            return;
        }
        tracker.observe(path, stamp, hint, Instant::now());
    };
    let scan = |tracker: &mut SettleTracker,
                observe: &mut dyn FnMut(&mut SettleTracker, &Path, Hint),
                dirs: &mut dyn Iterator<Item = &DropDir>| {
        for d in dirs {
            let mut files = Vec::new();
            scanner.walk_root(&d.path, &mut files);
            for f in files {
                observe(tracker, &f, Hint::Seen);
            }
        }
    };

    scan(&mut tracker, &mut observe, &mut opts.drops.iter());
    let mut next_rescan = Instant::now() + opts.rescan_interval;
    let mut next_poll = Instant::now() + poll;
    while !stop.load(Ordering::SeqCst) {
        let mut rescan_all = false;
        match raw_rx.recv_timeout(poll) {
            Ok(first) => {
                // Drain what is queued so a burst of events costs one round of checks.
                for ev in std::iter::once(first).chain(raw_rx.try_iter().take(100_000)) {
                    match ev {
                        Ok(ev) => {
                            if ev.need_rescan() {
                                tracing::warn!("inotify queue overflowed; rescanning drop folders");
                                rescan_all = true;
                            }
                            handle_event(&ev, &opts.drops, &scanner, &mut tracker, &mut observe);
                        }
                        Err(e) => {
                            tracing::warn!(error = %e, "watch error; rescanning drop folders");
                            rescan_all = true;
                        }
                    }
                }
            }
            Err(mpsc::RecvTimeoutError::Timeout) => {}
            Err(mpsc::RecvTimeoutError::Disconnected) => break,
        }
        let now = Instant::now();
        if rescan_all || now >= next_rescan {
            scan(&mut tracker, &mut observe, &mut opts.drops.iter());
            next_rescan = now + opts.rescan_interval;
        }
        if now >= next_poll {
            scan(&mut tracker, &mut observe, &mut opts.drops.iter().filter(|d| d.mode == DropMode::Poll));
            let renewed = watches.renew();
            scan(&mut tracker, &mut observe, &mut opts.drops.iter().filter(|d| renewed.contains(&d.path)));
            next_poll = now + poll;
        }
        if tracker.n_pending() > 0 {
            let ready = tracker.due(Instant::now(), &mut |p| stamp_of(p), &mut |p| check_complete(p).is_ok());
            // A folder can be marked after its file was first seen (an operator marks it at
            // once, and the file's first event may come before the marker is written): the mark
            // counts as of the hand-over. Forgotten rather than taken, so that removing the
            // marker later brings the file in at the next scan.
            for path in ready {
                if scanner.excluded_path(&path, &opts.drops) {
                    tracker.forget(&path);
                } else {
                    on_settled(path);
                }
            }
        }
    }
}

/// Turns one inotify event into tracker observations.
fn handle_event(
    ev: &notify::Event,
    drops: &[DropDir],
    scanner: &Scanner,
    tracker: &mut SettleTracker,
    observe: &mut dyn FnMut(&mut SettleTracker, &Path, Hint),
) {
    let relevant = |p: &Path| !scanner.excluded_path(p, drops);
    // A folder that appears (created or moved in) may already hold files whose events came
    // before its watch was added: walk it. Files inside a moved-in folder were complete.
    let walk_in = |tracker: &mut SettleTracker,
                   observe: &mut dyn FnMut(&mut SettleTracker, &Path, Hint),
                   dir: &Path,
                   hint: Hint| {
        let mut files = Vec::new();
        scanner.walk(dir, &mut files);
        for f in files {
            observe(tracker, &f, hint);
        }
    };
    match ev.kind {
        EventKind::Create(CreateKind::Folder) => {
            for p in ev.paths.iter().filter(|p| relevant(p)) {
                walk_in(tracker, observe, p, Hint::Seen);
            }
        }
        EventKind::Create(_) => {
            for p in ev.paths.iter().filter(|p| relevant(p)) {
                observe(tracker, p, Hint::Seen);
            }
        }
        EventKind::Modify(ModifyKind::Name(mode)) => {
            let (from, to): (&[PathBuf], &[PathBuf]) = match mode {
                RenameMode::From => (&ev.paths[..], &[]),
                RenameMode::To => (&[], &ev.paths[..]),
                RenameMode::Both if ev.paths.len() == 2 => (&ev.paths[..1], &ev.paths[1..]),
                // Unpaired or unknown: whatever still exists is treated as new.
                _ => (&[], &ev.paths[..]),
            };
            for p in from {
                tracker.forget(p);
            }
            for p in to.iter().filter(|p| relevant(p)) {
                if p.is_dir() {
                    walk_in(tracker, observe, p, Hint::RenamedIn);
                } else {
                    observe(tracker, p, Hint::RenamedIn);
                }
            }
        }
        EventKind::Modify(_) => {
            for p in ev.paths.iter().filter(|p| relevant(p)) {
                observe(tracker, p, Hint::Modified);
            }
        }
        EventKind::Access(AccessKind::Close(AccessMode::Write)) => {
            for p in ev.paths.iter().filter(|p| relevant(p)) {
                observe(tracker, p, Hint::ClosedWrite);
            }
        }
        EventKind::Remove(_) => {
            for p in &ev.paths {
                tracker.forget(p);
            }
        }
        _ => {}
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn stamp(size: u64, mtime_ns: i64) -> FileStamp {
        FileStamp { size, mtime_ns }
    }

    /// A fake filesystem: current stamps and structure-check answers per path.
    struct Fake {
        stamps: HashMap<PathBuf, FileStamp>,
        complete: HashMap<PathBuf, bool>,
        checks: usize,
    }

    impl Fake {
        fn due(&mut self, t: &mut SettleTracker, now: Instant) -> Vec<PathBuf> {
            let stamps = self.stamps.clone();
            let complete = self.complete.clone();
            let checks = &mut self.checks;
            t.due(now, &mut |p| stamps.get(p).copied(), &mut |p| {
                *checks += 1;
                complete.get(p).copied().unwrap_or(false)
            })
        }
    }

    #[test]
    fn stable_complete_file_is_taken_after_exactly_the_settle_time() {
        let t0 = Instant::now();
        let s = Duration::from_millis(500);
        let mut t = SettleTracker::new(s);
        let p = PathBuf::from("/d/a.fits");
        let mut fs = Fake {
            stamps: HashMap::from([(p.clone(), stamp(2880, 1))]),
            complete: HashMap::from([(p.clone(), true)]),
            checks: 0,
        };
        t.observe(&p, stamp(2880, 1), Hint::Seen, t0);
        assert!(fs.due(&mut t, t0 + s - Duration::from_millis(1)).is_empty());
        assert_eq!(fs.checks, 0, "no header read before the settle time");
        assert_eq!(fs.due(&mut t, t0 + s), vec![p.clone()]);
        // Taken once: the same content observed again is not news.
        t.observe(&p, stamp(2880, 1), Hint::Seen, t0 + s);
        assert_eq!(t.n_pending(), 0);
        // New content is.
        t.observe(&p, stamp(5760, 2), Hint::Seen, t0 + s);
        assert_eq!(t.n_pending(), 1);
    }

    #[test]
    fn growth_restarts_the_settle_clock() {
        let t0 = Instant::now();
        let s = Duration::from_secs(1);
        let mut t = SettleTracker::new(s);
        let p = PathBuf::from("/d/slow.fits");
        let mut fs = Fake { stamps: HashMap::new(), complete: HashMap::from([(p.clone(), true)]), checks: 0 };
        t.observe(&p, stamp(100, 1), Hint::Seen, t0);
        // Byte-by-byte copy: a new size at every check, never stable for 1 s.
        for i in 1..20u64 {
            fs.stamps.insert(p.clone(), stamp(100 + i, 1 + i as i64));
            let now = t0 + Duration::from_millis(900 * i);
            assert!(fs.due(&mut t, now).is_empty(), "taken while growing at {i}");
        }
        let last = t0 + Duration::from_millis(900 * 19);
        assert!(fs.due(&mut t, last + Duration::from_millis(999)).is_empty());
        assert_eq!(fs.due(&mut t, last + s), vec![p]);
    }

    #[test]
    fn rename_takes_at_once_and_close_takes_when_complete() {
        let t0 = Instant::now();
        let mut t = SettleTracker::new(Duration::from_secs(60));
        let renamed = PathBuf::from("/d/r.ser");
        let closed_ok = PathBuf::from("/d/c.fits");
        let closed_short = PathBuf::from("/d/short.fits");
        let mut fs = Fake {
            stamps: HashMap::from([
                (renamed.clone(), stamp(10, 1)),
                (closed_ok.clone(), stamp(2880, 1)),
                (closed_short.clone(), stamp(1000, 1)),
            ]),
            complete: HashMap::from([(closed_ok.clone(), true)]),
            checks: 0,
        };
        t.observe(&renamed, stamp(10, 1), Hint::RenamedIn, t0);
        t.observe(&closed_ok, stamp(2880, 1), Hint::ClosedWrite, t0);
        t.observe(&closed_short, stamp(1000, 1), Hint::ClosedWrite, t0);
        assert_eq!(fs.due(&mut t, t0), vec![closed_ok, renamed]);
        // The truncated one waits; its check is asked once per content, not at every poll.
        assert!(fs.due(&mut t, t0 + Duration::from_secs(1)).is_empty());
        assert_eq!(fs.checks, 2);
        // After the grace period (20 × settle) it goes to intake, which records why.
        assert!(fs.due(&mut t, t0 + Duration::from_secs(1199)).is_empty());
        assert_eq!(fs.due(&mut t, t0 + Duration::from_secs(1200)), vec![closed_short]);
    }

    #[test]
    fn writes_after_close_or_rename_void_them_and_vanished_files_are_dropped() {
        let t0 = Instant::now();
        let s = Duration::from_secs(5);
        let mut t = SettleTracker::new(s);
        let p = PathBuf::from("/d/a.fits");
        let gone = PathBuf::from("/d/gone.fits");
        let mut fs = Fake {
            stamps: HashMap::from([(p.clone(), stamp(3000, 2))]),
            complete: HashMap::from([(p.clone(), true)]),
            checks: 0,
        };
        t.observe(&p, stamp(2880, 1), Hint::RenamedIn, t0);
        t.observe(&gone, stamp(1, 1), Hint::Seen, t0);
        // The file changed since the rename was seen: settle again from now.
        assert!(fs.due(&mut t, t0).is_empty());
        assert_eq!(t.n_pending(), 1, "the vanished file is no longer tracked");
        t.observe(&p, stamp(3000, 2), Hint::ClosedWrite, t0);
        t.observe(&p, stamp(3000, 2), Hint::Modified, t0);
        assert!(fs.due(&mut t, t0 + s - Duration::from_millis(1)).is_empty());
        assert_eq!(fs.due(&mut t, t0 + s), vec![p]);
    }

    #[test]
    fn scanner_skips_hidden_temporary_and_quarantine() {
        let dir = tempfile::tempdir().unwrap();
        let root = dir.path();
        for f in [
            "a.fits",
            "sub/b.ser",
            ".c.fits.123.part",
            "d.fits.part",
            ".hidden/e.fits",
            "quarantine/f.fits",
            "notes.txt",
        ] {
            let p = root.join(f);
            fs::create_dir_all(p.parent().unwrap()).unwrap();
            fs::write(&p, b"x").unwrap();
        }
        let scanner = Scanner { quarantine: fs::canonicalize(root.join("quarantine")).ok() };
        let mut files = Vec::new();
        scanner.walk_root(root, &mut files);
        files.sort();
        assert_eq!(files, vec![root.join("a.fits"), root.join("sub/b.ser")]);
        let drops = [DropDir { path: root.to_path_buf(), mode: DropMode::Watch }];
        assert!(scanner.excluded_path(&root.join("quarantine/f.fits"), &drops));
        assert!(scanner.excluded_path(&root.join(".hidden/e.fits"), &drops));
        assert!(!scanner.excluded_path(&root.join("sub/b.ser"), &drops));
        assert!(scanner.excluded_path(Path::new("/elsewhere/x.fits"), &drops));
    }
}
