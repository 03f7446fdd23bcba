//! The SQLite catalog on a real file in a temporary state directory: schema migrations, frame
//! upserts, regrouping with stable pass ids, the late-frame reopen, concurrent connections and job
//! leases. Intake tests (real frame files written by the ingest writers) follow at the end.

use std::path::{Path, PathBuf};
use std::sync::{Arc, Barrier};
use std::time::{Duration, Instant};

use satd::catalog::{
    Catalog, CatalogError, FileStamp, FrameChange, FrameRow, FrameStatus, JobState, PassChange, PassStatus,
    SCHEMA_VERSION,
};
use satd::frame::SourceFormat;
use satd::group::{GroupConfig, PassId};
use satd::time::UtcTime;

fn t(s: &str) -> UtcTime {
    UtcTime::parse_iso(s).unwrap()
}

fn row(path: &str, target: Option<&str>, time: Option<&str>, sha: &str) -> FrameRow {
    FrameRow {
        path: PathBuf::from(path),
        frame_in_file: 0,
        stamp: FileStamp { size: 8640, mtime_ns: 1_000 },
        sha256: sha.to_string(),
        format: Some(SourceFormat::Fits),
        width: 64,
        height: 48,
        time: time.map(t),
        target: target.map(str::to_string),
        meta_json: "{}".to_string(),
    }
}

fn cfg() -> GroupConfig {
    GroupConfig { max_gap_s: 300.0, min_frames: 3 }
}

fn pid(s: &str) -> PassId {
    PassId::parse(s).unwrap()
}

const NOW: &str = "2026-12-15T04:00:00";

#[test]
fn migrates_from_empty_and_reopening_is_a_no_op() {
    let dir = tempfile::tempdir().unwrap();
    let mut cat = Catalog::open(dir.path()).unwrap();
    assert_eq!(cat.path(), dir.path().join("catalog.sqlite"));
    assert_eq!(cat.schema_version().unwrap(), SCHEMA_VERSION);
    cat.record_frame(&row("/d/a.fits", Some("ISS"), Some("2026-01-01T00:00:00"), "aa")).unwrap();
    drop(cat);

    let raw = rusqlite::Connection::open(dir.path().join("catalog.sqlite")).unwrap();
    let mode: String = raw.query_row("PRAGMA journal_mode", [], |r| r.get(0)).unwrap();
    assert_eq!(mode, "wal");
    let mut tables: Vec<String> = raw
        .prepare("SELECT name FROM sqlite_master WHERE type = 'table' ORDER BY name")
        .unwrap()
        .query_map([], |r| r.get(0))
        .unwrap()
        .collect::<Result<_, _>>()
        .unwrap();
    tables.sort();
    assert_eq!(tables, ["frame_path_history", "frames", "jobs", "pass_frames", "passes", "rejected_files"]);
    drop(raw);

    let cat = Catalog::open(dir.path()).unwrap();
    assert_eq!(cat.schema_version().unwrap(), SCHEMA_VERSION);
    assert_eq!(cat.frames_for_grouping().unwrap().len(), 1, "reopening keeps the data");
}

#[test]
fn a_newer_schema_is_refused_naming_both_versions_and_the_file() {
    let dir = tempfile::tempdir().unwrap();
    drop(Catalog::open(dir.path()).unwrap());
    let raw = rusqlite::Connection::open(dir.path().join("catalog.sqlite")).unwrap();
    raw.execute_batch("PRAGMA user_version = 99").unwrap();
    drop(raw);
    let err = Catalog::open(dir.path()).err().expect("a newer schema must not open");
    assert!(matches!(err, CatalogError::NewerSchema { found: 99, known, .. } if known == SCHEMA_VERSION), "{err}");
    let msg = err.to_string();
    assert!(msg.contains("99") && msg.contains(&format!("the {SCHEMA_VERSION} this satd knows")), "{msg}");
    assert!(msg.contains(&dir.path().join("catalog.sqlite").display().to_string()), "{msg}");
}

#[test]
fn record_and_regroup() {
    let dir = tempfile::tempdir().unwrap();
    let mut cat = Catalog::open(dir.path()).unwrap();
    let a1 = cat.record_frame(&row("/d/a1.fits", Some("ISS (ZARYA)"), Some("2026-01-01T00:00:00"), "a1")).unwrap();
    assert_eq!(a1.change, FrameChange::New);
    cat.record_frame(&row("/d/a2.fits", Some("ISS (ZARYA)"), Some("2026-01-01T00:01:00"), "a2")).unwrap();
    cat.record_frame(&row("/d/a3.fits", Some("ISS (ZARYA)"), Some("2026-01-01T00:02:00"), "a3")).unwrap();
    cat.record_frame(&row("/d/b1.fits", Some("25544"), Some("2026-01-01T00:00:30"), "b1")).unwrap();
    cat.record_frame(&row("/d/b2.fits", Some("25544"), Some("2026-01-01T00:01:30"), "b2")).unwrap();
    let nt = cat.record_frame(&row("/d/nt.fits", None, Some("2026-01-01T00:01:30"), "nt")).unwrap();
    let dup =
        cat.record_frame(&row("/d/copy-of-a1.fits", Some("ISS (ZARYA)"), Some("2026-01-01T00:00:00"), "a1")).unwrap();

    let updates = cat.regroup(&cfg(), t(NOW)).unwrap().updates;
    assert_eq!(updates.len(), 2);
    assert!(updates.iter().all(|u| u.change == PassChange::Created));

    let passes = cat.passes().unwrap();
    let summary: Vec<(&str, usize, PassStatus, u32)> =
        passes.iter().map(|p| (p.id.as_str(), p.n_frames, p.status, p.version)).collect();
    assert_eq!(
        summary,
        vec![
            ("25544-20260101T000030Z", 2, PassStatus::Insufficient, 0),
            ("ISS_ZARYA-20260101T000000Z", 3, PassStatus::Open, 0),
        ]
    );
    let json = serde_json::to_value(&passes[1]).unwrap();
    assert_eq!(
        json,
        serde_json::json!({
            "id": "ISS_ZARYA-20260101T000000Z", "target": "ISS_ZARYA", "n_frames": 3,
            "start": "2026-01-01T00:00:00.000000Z", "end": "2026-01-01T00:02:00.000000Z",
            "status": "open", "version": 0
        })
    );

    let members = cat.frames_of_pass(&pid("ISS_ZARYA-20260101T000000Z")).unwrap();
    let paths: Vec<&Path> = members.iter().map(|f| f.path.as_path()).collect();
    assert_eq!(paths, [Path::new("/d/a1.fits"), Path::new("/d/a2.fits"), Path::new("/d/a3.fits")]);
    assert!(members.iter().all(|f| f.status == FrameStatus::Ok && f.width == 64 && f.height == 48));

    let rejected = cat.rejected().unwrap();
    let reasons: Vec<(&Path, &str)> = rejected.iter().map(|r| (r.path.as_path(), r.reason.as_str())).collect();
    assert_eq!(
        reasons,
        [
            (Path::new("/d/copy-of-a1.fits"), format!("duplicate of frame {}", a1.id).as_str()),
            (Path::new("/d/nt.fits"), "no target in the header"),
        ]
    );
    assert_ne!(nt.id, dup.id);

    // The same file again is a no-op; a touched file only refreshes its stamp; new content is an
    // update of the same row.
    let again = cat.record_frame(&row("/d/a1.fits", Some("ISS (ZARYA)"), Some("2026-01-01T00:00:00"), "a1")).unwrap();
    assert_eq!((again.id, again.change), (a1.id, FrameChange::Unchanged));
    let mut touched = row("/d/a1.fits", Some("ISS (ZARYA)"), Some("2026-01-01T00:00:00"), "a1");
    touched.stamp.mtime_ns = 2_000;
    let same = cat.record_frame(&touched).unwrap();
    assert_eq!((same.id, same.change), (a1.id, FrameChange::Unchanged));
    assert_eq!(cat.file_stamp(Path::new("/d/a1.fits")).unwrap(), Some(FileStamp { size: 8640, mtime_ns: 2_000 }));
    let mut rewritten = row("/d/a1.fits", Some("ISS (ZARYA)"), Some("2026-01-01T00:00:01"), "a1-new");
    rewritten.stamp.mtime_ns = 3_000;
    let upd = cat.record_frame(&rewritten).unwrap();
    assert_eq!((upd.id, upd.change), (a1.id, FrameChange::Updated));
    // Restore the original content for the checks below.
    cat.record_frame(&touched).unwrap();
    assert_eq!(cat.file_stamp(Path::new("/d/never.fits")).unwrap(), None);

    // Regrouping without changes changes nothing, not even updated_at.
    let before = cat.passes().unwrap();
    let updates = cat.regroup(&cfg(), t("2026-12-15T05:00:00")).unwrap().updates;
    assert!(updates.iter().all(|u| u.change == PassChange::Unchanged), "{updates:?}");
    assert_eq!(cat.passes().unwrap(), before);

    // A third 25544 frame completes the insufficient pass.
    cat.record_frame(&row("/d/b3.fits", Some("25544"), Some("2026-01-01T00:02:30"), "b3")).unwrap();
    cat.regroup(&cfg(), t(NOW)).unwrap();
    let b = cat.pass(&pid("25544-20260101T000030Z")).unwrap().unwrap();
    assert_eq!((b.n_frames, b.status), (3, PassStatus::Open));
}

#[test]
fn a_late_earlier_frame_reopens_a_done_pass_keeping_id_and_version() {
    let dir = tempfile::tempdir().unwrap();
    let mut cat = Catalog::open(dir.path()).unwrap();
    for (i, time) in ["2026-01-01T00:10:00", "2026-01-01T00:11:00", "2026-01-01T00:12:00"].iter().enumerate() {
        cat.record_frame(&row(&format!("/d/f{i}.fits"), Some("SAT"), Some(time), &format!("h{i}"))).unwrap();
    }
    cat.regroup(&cfg(), t(NOW)).unwrap();
    let id = pid("SAT-20260101T001000Z");
    let hash_before = cat.pass(&id).unwrap().unwrap().inputs_hash;
    assert_eq!(cat.mark_published(&id, t(NOW)).unwrap(), 1);

    // A frame 4 minutes *before* the first one: grouping alone would call the pass SAT-...000600Z.
    let late = cat.record_frame(&row("/d/late.fits", Some("SAT"), Some("2026-01-01T00:06:00"), "late")).unwrap();
    let updates = cat.regroup(&cfg(), t("2026-12-15T04:30:00")).unwrap().updates;
    assert_eq!(updates.len(), 1);
    assert_eq!(updates[0].id, id);
    assert_eq!(updates[0].change, PassChange::Reopened { was: PassStatus::Done });

    let p = cat.pass(&id).unwrap().unwrap();
    assert_eq!((p.status, p.version, p.n_frames), (PassStatus::Open, 1, 4));
    assert_eq!(p.start, t("2026-01-01T00:06:00"));
    assert_eq!(p.updated_at, t("2026-12-15T04:30:00"));
    assert_ne!(p.inputs_hash, hash_before);
    assert_eq!(cat.frames_of_pass(&id).unwrap()[0].id, late.id);
    assert!(cat.pass(&pid("SAT-20260101T000600Z")).unwrap().is_none());
    assert_eq!(cat.passes().unwrap().len(), 1);
    assert_eq!(cat.mark_published(&id, t(NOW)).unwrap(), 2, "the next publish is a new version");
}

#[test]
fn a_bridging_frame_merges_two_passes_and_supersedes_one() {
    let dir = tempfile::tempdir().unwrap();
    let mut cat = Catalog::open(dir.path()).unwrap();
    let times = [
        "2026-01-01T00:00:00",
        "2026-01-01T00:03:00",
        "2026-01-01T00:07:00",
        "2026-01-01T00:07:30",
        "2026-01-01T00:08:00",
    ];
    for (i, time) in times.iter().enumerate() {
        cat.record_frame(&row(&format!("/d/m{i}.fits"), Some("SAT"), Some(time), &format!("m{i}"))).unwrap();
    }
    // 00:03 → 00:07 is 240 s; with max_gap 200 s that splits into 2 + 3 frames.
    let narrow = GroupConfig { max_gap_s: 200.0, min_frames: 2 };
    cat.regroup(&narrow, t(NOW)).unwrap();
    let ids: Vec<String> = cat.passes().unwrap().iter().map(|p| p.id.to_string()).collect();
    assert_eq!(ids, ["SAT-20260101T000000Z", "SAT-20260101T000700Z"]);
    cat.record_frame(&row("/d/bridge.fits", Some("SAT"), Some("2026-01-01T00:05:00"), "bridge")).unwrap();
    let updates = cat.regroup(&narrow, t(NOW)).unwrap().updates;
    let changes: Vec<(String, PassChange)> = updates.iter().map(|u| (u.id.to_string(), u.change)).collect();
    // The later pass shares more frames (3 vs 2) with the merged pass, so it keeps its id.
    assert_eq!(
        changes,
        [
            ("SAT-20260101T000000Z".to_string(), PassChange::Superseded),
            ("SAT-20260101T000700Z".to_string(), PassChange::FramesChanged),
        ]
    );
    let passes = cat.passes().unwrap();
    assert_eq!(passes.len(), 1);
    assert_eq!((passes[0].n_frames, passes[0].start), (6, t("2026-01-01T00:00:00")));
    let gone = cat.pass(&pid("SAT-20260101T000000Z")).unwrap().unwrap();
    assert_eq!((gone.status, gone.n_frames), (PassStatus::Superseded, 0));
}

#[test]
fn rejected_files_are_recorded_and_their_frames_forgotten() {
    let dir = tempfile::tempdir().unwrap();
    let mut cat = Catalog::open(dir.path()).unwrap();
    for i in 0..3 {
        cat.record_frame(&row(
            &format!("/d/r{i}.fits"),
            Some("SAT"),
            Some(&format!("2026-01-01T00:0{i}:00")),
            &format!("r{i}"),
        ))
        .unwrap();
    }
    cat.regroup(&cfg(), t(NOW)).unwrap();
    // r2 was overwritten with garbage and could not be moved.
    let stamp = FileStamp { size: 17, mtime_ns: 5 };
    cat.record_rejected(Path::new("/d/r2.fits"), Some(stamp), "truncated: header ends early", None).unwrap();
    cat.record_rejected(Path::new("/d/bad.fits"), None, "zero-length file", Some(Path::new("/q/bad.fits"))).unwrap();
    assert_eq!(cat.file_stamp(Path::new("/d/r2.fits")).unwrap(), Some(stamp));
    assert_eq!(cat.file_stamp(Path::new("/d/bad.fits")).unwrap(), None, "a quarantined name is free again");
    cat.regroup(&cfg(), t(NOW)).unwrap();
    let p = cat.pass(&pid("SAT-20260101T000000Z")).unwrap().unwrap();
    assert_eq!((p.n_frames, p.status), (2, PassStatus::Insufficient));
    let rejected = cat.rejected().unwrap();
    assert_eq!(rejected.len(), 2);
    let json = serde_json::to_value(&rejected).unwrap();
    let bad = json.as_array().unwrap().iter().find(|r| r["path"] == "/d/bad.fits").unwrap();
    assert_eq!(
        (bad["reason"].as_str(), bad["quarantined_to"].as_str()),
        (Some("zero-length file"), Some("/q/bad.fits"))
    );
    // Failing again replaces the record of a file that stayed in place.
    cat.record_rejected(Path::new("/d/r2.fits"), Some(stamp), "truncated: header ends early", None).unwrap();
    assert_eq!(cat.rejected().unwrap().len(), 2);
}

#[test]
fn two_connections_share_the_catalog_under_wal_and_busy_timeout() {
    let dir = tempfile::tempdir().unwrap();
    let mut first = Catalog::open(dir.path()).unwrap();
    first.record_frame(&row("/d/x0.fits", Some("SAT"), Some("2026-01-01T00:00:00"), "x0")).unwrap();
    let barrier = Arc::new(Barrier::new(2));
    let b2 = barrier.clone();
    let state = dir.path().to_path_buf();
    let writer = std::thread::spawn(move || {
        // Holds the write lock for 500 ms.
        first
            .write(|w| {
                w.record_frame(&row("/d/x1.fits", Some("SAT"), Some("2026-01-01T00:01:00"), "x1"))?;
                b2.wait();
                std::thread::sleep(Duration::from_millis(500));
                Ok(())
            })
            .unwrap();
    });
    let mut second = Catalog::open(&state).unwrap();
    barrier.wait();
    // Readers are not blocked by the writer and see the last committed state.
    let t_read = Instant::now();
    assert_eq!(second.frames_for_grouping().unwrap().len(), 1);
    assert!(t_read.elapsed() < Duration::from_millis(250), "read waited {:?}", t_read.elapsed());
    // A second writer waits for the lock instead of failing with SQLITE_BUSY.
    let t_write = Instant::now();
    second.record_frame(&row("/d/x2.fits", Some("SAT"), Some("2026-01-01T00:02:00"), "x2")).unwrap();
    assert!(t_write.elapsed() >= Duration::from_millis(300), "write did not wait: {:?}", t_write.elapsed());
    writer.join().unwrap();
    assert_eq!(second.frames_for_grouping().unwrap().len(), 3);
    second.regroup(&cfg(), t(NOW)).unwrap();
    assert_eq!(Catalog::open(&state).unwrap().passes().unwrap()[0].n_frames, 3);
}

fn catalog_with_ready_pass(dir: &Path) -> (Catalog, PassId) {
    let mut cat = Catalog::open(dir).unwrap();
    for i in 0..3 {
        cat.record_frame(&row(
            &format!("/d/j{i}.fits"),
            Some("SAT"),
            Some(&format!("2026-01-01T00:0{i}:00")),
            &format!("j{i}"),
        ))
        .unwrap();
    }
    cat.regroup(&cfg(), t(NOW)).unwrap();
    let id = pid("SAT-20260101T000000Z");
    cat.set_pass_status(&id, PassStatus::Ready, t(NOW)).unwrap();
    (cat, id)
}

#[test]
fn job_lease_two_claimers_one_wins_and_expiry_lets_another_claim() {
    let dir = tempfile::tempdir().unwrap();
    let (mut cat, id) = catalog_with_ready_pass(dir.path());
    let job = cat.enqueue_job(&id, t(NOW)).unwrap();
    assert_eq!(cat.enqueue_job(&id, t(NOW)).unwrap(), job, "one active job per pass");
    assert_eq!(cat.pass(&id).unwrap().unwrap().status, PassStatus::Queued);

    let lease = Duration::from_secs(60);
    let barrier = Arc::new(Barrier::new(2));
    let claimers: Vec<_> = ["worker-a", "worker-b"]
        .into_iter()
        .map(|owner| {
            let (state, barrier) = (dir.path().to_path_buf(), barrier.clone());
            std::thread::spawn(move || {
                let mut c = Catalog::open(&state).unwrap();
                barrier.wait();
                c.claim_job(owner, lease, t(NOW)).unwrap().map(|j| (owner, j))
            })
        })
        .collect();
    let won: Vec<_> = claimers.into_iter().filter_map(|h| h.join().unwrap()).collect();
    assert_eq!(won.len(), 1, "exactly one claimer gets the job");
    let (winner, claimed) = &won[0];
    assert_eq!((claimed.id, claimed.state, claimed.attempts), (job, JobState::Running, 1));
    assert_eq!(claimed.lease_until, Some(t(NOW).plus_seconds(60.0)));
    assert_eq!(cat.pass(&id).unwrap().unwrap().status, PassStatus::Running);
    let loser = if *winner == "worker-a" { "worker-b" } else { "worker-a" };

    // Within the lease nobody else can claim; after it, the job is claimable again.
    assert!(cat.claim_job(loser, lease, t(NOW).plus_seconds(60.0)).unwrap().is_none());
    let reclaimed = cat.claim_job(loser, lease, t(NOW).plus_seconds(61.0)).unwrap().expect("expired lease");
    assert_eq!((reclaimed.id, reclaimed.attempts, reclaimed.lease_owner.as_deref()), (job, 2, Some(loser)));

    // The first worker lost its lease: it can neither renew nor finish.
    assert!(matches!(
        cat.renew_lease(job, winner, lease, 0.5, t(NOW).plus_seconds(62.0)),
        Err(CatalogError::LeaseLost { .. })
    ));
    assert!(matches!(cat.finish_job(job, winner, t(NOW).plus_seconds(62.0)), Err(CatalogError::LeaseLost { .. })));
    cat.renew_lease(job, loser, lease, 0.5, t(NOW).plus_seconds(62.0)).unwrap();
    assert_eq!(cat.job(job).unwrap().progress, 0.5);
    cat.finish_job(job, loser, t(NOW).plus_seconds(70.0)).unwrap();
    let done = cat.job(job).unwrap();
    assert_eq!((done.state, done.progress, done.finished_at), (JobState::Done, 1.0, Some(t(NOW).plus_seconds(70.0))));
    assert!(cat.claim_job(winner, lease, t(NOW).plus_seconds(1000.0)).unwrap().is_none(), "a done job stays done");
    assert_eq!(cat.mark_published(&id, t(NOW)).unwrap(), 1);
}

#[test]
fn a_failed_job_records_its_error_and_fails_the_pass() {
    let dir = tempfile::tempdir().unwrap();
    let (mut cat, id) = catalog_with_ready_pass(dir.path());
    let job = cat.enqueue_job(&id, t(NOW)).unwrap();
    cat.claim_job("w", Duration::from_secs(10), t(NOW)).unwrap().unwrap();
    cat.fail_job(job, "w", "training diverged: NaN loss at step 12", t(NOW)).unwrap();
    let j = cat.job(job).unwrap();
    assert_eq!((j.state, j.last_error.as_deref()), (JobState::Failed, Some("training diverged: NaN loss at step 12")));
    assert_eq!(cat.pass(&id).unwrap().unwrap().status, PassStatus::Failed);
    // A retry is a new job.
    let retry = cat.enqueue_job(&id, t(NOW)).unwrap();
    assert_ne!(retry, job);
    assert_eq!(cat.jobs().unwrap().len(), 2);
    assert!(matches!(
        cat.set_pass_status(&pid("NOPE-20260101T000000Z"), PassStatus::Ready, t(NOW)),
        Err(CatalogError::NoSuchPass { .. })
    ));
}

// ------------------------------------------------------------------------------------------------
// Intake: real frame files written by the ingest writers.
// ------------------------------------------------------------------------------------------------

use satd::ingest::fits::{write_u16, FitsCompression};
use satd::ingest::intake::{ingest_paths, IntakeOptions};
use satd::ingest::ReaderConfig;

mod common;
use common::{frame_cards as cards, frame_pixels as pixels};

fn options(quarantine: &Path) -> IntakeOptions {
    IntakeOptions {
        reader: ReaderConfig::default(),
        group: cfg(),
        quarantine_dir: quarantine.to_path_buf(),
        link_roots: Vec::new(),
        follow_links_outside: false,
    }
}

fn snapshot(path: &Path) -> (Vec<u8>, std::time::SystemTime) {
    (std::fs::read(path).unwrap(), std::fs::metadata(path).unwrap().modified().unwrap())
}

#[test]
fn intake_catalogues_two_targets_rejects_bad_files_and_leaves_good_ones_alone() {
    let state = tempfile::tempdir().unwrap();
    let drop = tempfile::tempdir().unwrap();
    let night2 = drop.path().join("night2");
    std::fs::create_dir(&night2).unwrap();
    let mut good = Vec::new();
    for i in 0..3 {
        let a = drop.path().join(format!("iss_{i}.fits"));
        write_u16(&a, 32, 24, &pixels(32, 24, i), &cards("ISS (ZARYA)", &format!("2026-01-01T00:0{i}:00")), None)
            .unwrap();
        let b = night2.join(format!("norad_{i}.fits.fz"));
        let compressed = Some(FitsCompression::Rice);
        write_u16(&b, 32, 24, &pixels(32, 24, 100 + i), &cards("25544", &format!("2026-01-02T03:0{i}:30")), compressed)
            .unwrap();
        good.push(a);
        good.push(b);
    }
    std::fs::write(drop.path().join("bad.fits"), b"SIMPLE  =   this is not a FITS file").unwrap();
    std::fs::write(night2.join("empty.fits"), b"").unwrap();
    std::fs::write(drop.path().join("notes.txt"), b"not a frame").unwrap();
    let before: Vec<_> = good.iter().map(|p| snapshot(p)).collect();
    // The quarantine folder lies inside the drop folder: intake must not walk into it.
    let quarantine = drop.path().join("quarantine");

    let mut cat = Catalog::open(state.path()).unwrap();
    let s = ingest_paths(&mut cat, &[drop.path().to_path_buf()], &options(&quarantine)).unwrap();
    assert_eq!((s.n_seen, s.n_new_frames, s.n_unchanged, s.n_rejected, s.n_duplicates), (8, 6, 0, 2, 0), "{s:?}");
    let passes: Vec<(String, usize, PassStatus)> =
        s.passes.iter().map(|p| (p.id.to_string(), p.n_frames, p.status)).collect();
    assert_eq!(
        passes,
        [
            ("25544-20260102T030030Z".to_string(), 3, PassStatus::Open),
            ("ISS_ZARYA-20260101T000000Z".to_string(), 3, PassStatus::Open),
        ]
    );

    // The bad file moved with its reason; the empty one (a writer may not have started) recorded
    // where it is; good files byte- and mtime-identical in place.
    let (name, original) = ("bad.fits", drop.path().join("bad.fits"));
    assert!(!original.exists(), "{} must have been moved", original.display());
    assert!(quarantine.join(name).is_file());
    let reason = std::fs::read_to_string(quarantine.join(format!("{name}.reason"))).unwrap();
    assert!(reason.contains(&format!("original: {}", original.display())), "{reason}");
    let recorded = s.rejected.iter().find(|r| r.path == original).unwrap();
    assert!(reason.starts_with(&format!("reason: {}\n", recorded.reason)), "{reason}");
    assert_eq!(recorded.quarantined_to.as_deref(), Some(quarantine.join(name).as_path()));
    let empty = s.rejected.iter().find(|r| r.path.ends_with("empty.fits")).unwrap();
    assert_eq!(empty.reason, "zero-length file; left in place, read again once it changes");
    assert_eq!(empty.quarantined_to, None);
    assert!(night2.join("empty.fits").is_file() && !quarantine.join("empty.fits").exists());
    for (p, snap) in good.iter().zip(&before) {
        assert_eq!(&snapshot(p), snap, "{} was modified", p.display());
    }
    let catalogued = cat.rejected().unwrap();
    assert_eq!(catalogued.len(), 2);

    // The frames carry the hash of their file.
    let iss = cat.frames_of_pass(&pid("ISS_ZARYA-20260101T000000Z")).unwrap();
    assert_eq!(iss[0].path, good[0]);
    assert_eq!(iss[0].sha256, satd::ingest::intake::hash_file(&good[0]).unwrap());
    assert_eq!(iss[0].format.as_deref(), Some("fits"));
    assert_eq!((iss[0].width, iss[0].height), (32, 24));

    // A second run opens nothing, and a copy of a frame under a new name counts once.
    std::fs::copy(&good[0], drop.path().join("iss_0_copy.fits")).unwrap();
    let s2 = ingest_paths(&mut cat, &[drop.path().to_path_buf()], &options(&quarantine)).unwrap();
    assert_eq!((s2.n_seen, s2.n_new_frames, s2.n_unchanged, s2.n_rejected, s2.n_duplicates), (8, 1, 7, 0, 1), "{s2:?}");
    assert_eq!(s2.passes.iter().map(|p| p.n_frames).collect::<Vec<_>>(), [3, 3]);

    // A late frame before the ISS pass's first frame joins it under the same id.
    let late = drop.path().join("iss_late.fits");
    write_u16(&late, 32, 24, &pixels(32, 24, 9), &cards("ISS (ZARYA)", "2025-12-31T23:58:00"), None).unwrap();
    cat.mark_published(&pid("ISS_ZARYA-20260101T000000Z"), t(NOW)).unwrap();
    let s3 = ingest_paths(&mut cat, std::slice::from_ref(&late), &options(&quarantine)).unwrap();
    assert_eq!((s3.n_seen, s3.n_new_frames), (1, 1));
    let iss = s3.passes.iter().find(|p| p.target == "ISS_ZARYA").unwrap();
    assert_eq!(
        (iss.id.as_str(), iss.n_frames, iss.status, iss.version),
        ("ISS_ZARYA-20260101T000000Z", 4, PassStatus::Open, 1)
    );
    assert_eq!(iss.start, t("2025-12-31T23:58:00"));
}

#[test]
fn intake_of_a_missing_path_is_an_error_naming_it() {
    let state = tempfile::tempdir().unwrap();
    let mut cat = Catalog::open(state.path()).unwrap();
    let missing = state.path().join("no-such-folder");
    let err = ingest_paths(&mut cat, std::slice::from_ref(&missing), &options(&state.path().join("q"))).unwrap_err();
    assert!(err.to_string().contains(&missing.display().to_string()), "{err}");
}

#[test]
fn a_renamed_file_keeps_its_frame_and_the_old_path_goes_to_history() {
    let state = tempfile::tempdir().unwrap();
    let drop = tempfile::tempdir().unwrap();
    let quarantine = state.path().join("quarantine");
    let first = drop.path().join("a.fits");
    write_u16(&first, 32, 24, &pixels(32, 24, 1), &cards("ISS (ZARYA)", "2026-01-01T00:00:00"), None).unwrap();
    let mut cat = Catalog::open(state.path()).unwrap();
    ingest_paths(&mut cat, std::slice::from_ref(&first), &options(&quarantine)).unwrap();
    let before = cat.frames_of_pass(&pid("ISS_ZARYA-20260101T000000Z")).unwrap();
    let moved = drop.path().join("night-1").join("b.fits");
    std::fs::create_dir_all(moved.parent().unwrap()).unwrap();
    std::fs::rename(&first, &moved).unwrap();
    let s = ingest_paths(&mut cat, std::slice::from_ref(&moved), &options(&quarantine)).unwrap();
    assert_eq!((s.n_new_frames, s.n_rejected), (0, 0), "{s:?}");
    let after = cat.frames_of_pass(&pid("ISS_ZARYA-20260101T000000Z")).unwrap();
    assert_eq!((after.len(), after[0].id, after[0].path.as_path()), (1, before[0].id, moved.as_path()));
    let history = cat.write(|w| w.path_history(after[0].id)).unwrap();
    assert_eq!(history, std::slice::from_ref(&first));
    // A copy whose original still exists is a duplicate, not a move.
    let copy = drop.path().join("copy.fits");
    std::fs::copy(&moved, &copy).unwrap();
    let s = ingest_paths(&mut cat, std::slice::from_ref(&copy), &options(&quarantine)).unwrap();
    assert_eq!((s.n_new_frames, s.n_duplicates), (1, 1), "{s:?}");
}

/// A pass of a SER video reads the catalogued frames it holds, in pass order, and only those; a
/// frame catalogued twice or gone from the file is named.
#[test]
fn a_pass_reads_its_own_frames_of_a_video_in_pass_order_and_names_what_is_missing() {
    use satd::ingest::ser::{self, SerInfo};
    use satd::pipeline::{load_frames, PassInput, PipelineError};
    use satd::time::UtcTime;
    let state = tempfile::tempdir().unwrap();
    let drop = tempfile::tempdir().unwrap();
    let video = drop.path().join("night.ser");
    let frames: Vec<Vec<u16>> = (0..6).map(|k| (0..40).map(|i| (100 * k + i) as u16).collect()).collect();
    let t0 = UtcTime::parse_iso("2026-12-11T14:40:00").unwrap();
    let times: Vec<UtcTime> = (0..6).map(|k| t0.plus_seconds(f64::from(k))).collect();
    ser::write(&video, 8, 5, &frames, Some(&times), &SerInfo::default()).unwrap();
    std::fs::write(drop.path().join("night.toml"), "target = \"99001\"\n").unwrap();
    let mut cat = Catalog::open(state.path()).unwrap();
    let s = ingest_paths(&mut cat, &[drop.path().to_path_buf()], &options(&drop.path().join("q"))).unwrap();
    assert_eq!(s.n_new_frames, 6, "{s:?}");
    let id = s.passes[0].id.clone();
    let records = cat.frames_of_pass(&id).unwrap();
    assert_eq!(records.iter().map(|r| r.frame_in_file).collect::<Vec<_>>(), [0, 1, 2, 3, 4, 5]);
    let input = |order: &[usize]| PassInput {
        pass_id: id.clone(),
        target: "99001".into(),
        frames: order.iter().map(|&k| records[k].clone()).collect(),
    };
    let reader = ReaderConfig::default();
    let all = satd::ingest::read_frames(&video, &reader).unwrap();
    let some = load_frames(&input(&[5, 1, 3]), &reader).unwrap();
    assert_eq!(some, vec![all[5].clone(), all[1].clone(), all[3].clone()]);
    let reason = |r: Result<Vec<satd::frame::Frame>, PipelineError>| match r {
        Err(PipelineError::Read { reason, .. }) => reason,
        other => panic!("{:?}", other.map(|f| f.len())),
    };
    assert_eq!(reason(load_frames(&input(&[2, 4, 2]), &reader)), "frame 2 is catalogued twice in this pass");
    let mut gone = input(&[0]);
    gone.frames[0].frame_in_file = 9;
    assert_eq!(reason(load_frames(&gone, &reader)), "catalogued frame 9 but the file no longer holds it");
}
