//! One intake batch into a catalog that already holds 200 000 frames: 100 targets × 50 passes ×
//! 40 frames, recorded straight into the catalog and grouped once, then a batch of 256 new FITS
//! frames (a new pass of one target) through `ingest_paths`, the daemon's intake, five times for
//! five targets. Prints each batch's phases; the regroup phase is what grows with the catalog.
//!
//! `cargo bench --bench catalog_scale`

use std::path::PathBuf;
use std::time::Instant;

use satd::catalog::{Catalog, FileStamp, FrameRow};
use satd::group::GroupConfig;
use satd::ingest::fits::write_u16;
use satd::ingest::intake::{ingest_paths, IntakeOptions};
use satd::ingest::ReaderConfig;
use satd::time::UtcTime;

#[path = "../tests/common/mod.rs"]
mod common;
use common::{frame_cards as cards, frame_pixels as pixels};

const TARGETS: usize = 100;
const PASSES: usize = 50;
const FRAMES: usize = 40;
const BATCH: usize = 256;

fn group() -> GroupConfig {
    GroupConfig { max_gap_s: 300.0, min_frames: 3 }
}

fn target(t: usize) -> String {
    format!("SAT-{t:03}")
}

/// Pass `p` of a target starts on day `p` of 2026, frames 10 s apart.
fn frame_time(p: usize, f: usize) -> UtcTime {
    UtcTime::parse_iso("2026-01-01T02:00:00").unwrap().plus_seconds(p as f64 * 86_400.0 + f as f64 * 10.0)
}

fn main() {
    let state = tempfile::tempdir().unwrap();
    let drop = tempfile::tempdir().unwrap();
    let mut cat = Catalog::open(state.path()).unwrap();
    let t0 = Instant::now();
    for t in 0..TARGETS {
        cat.write(|w| {
            for p in 0..PASSES {
                for f in 0..FRAMES {
                    let n = (t * PASSES + p) * FRAMES + f;
                    let time = frame_time(p, f);
                    w.record_frame(&FrameRow {
                        path: PathBuf::from(format!("/archive/{}/p{p:02}/f{f:02}.fits", target(t))),
                        frame_in_file: 0,
                        stamp: FileStamp { size: 8640, mtime_ns: n as i64 },
                        sha256: format!("{n:064x}"),
                        format: None,
                        width: 64,
                        height: 64,
                        time: Some(time),
                        target: Some(target(t)),
                        meta_json: "{}".to_string(),
                    })?;
                }
            }
            Ok(())
        })
        .unwrap();
    }
    let n_frames = cat.frame_count().unwrap();
    let t_record = t0.elapsed().as_secs_f64();
    let t1 = Instant::now();
    let first = cat.regroup(&group(), UtcTime::parse_iso("2026-12-01T00:00:00").unwrap()).unwrap();
    println!(
        "catalog_scale: {n_frames} frames recorded in {t_record:.1} s; first grouping {:.2} s ({} passes)",
        t1.elapsed().as_secs_f64(),
        first.updates.len()
    );
    assert_eq!(n_frames as usize, TARGETS * PASSES * FRAMES);

    let opts = IntakeOptions {
        reader: ReaderConfig::default(),
        group: group(),
        quarantine_dir: drop.path().join("q"),
        link_roots: Vec::new(),
        follow_links_outside: false,
    };
    let mut totals = Vec::new();
    for (round, t) in [3, 17, 42, 64, 99].into_iter().enumerate() {
        let dir = drop.path().join(format!("batch{round}"));
        std::fs::create_dir(&dir).unwrap();
        for f in 0..BATCH {
            let time = frame_time(PASSES + round, f);
            let path = dir.join(format!("f{f:03}.fits"));
            let seed = (round * BATCH + f) as u64 + 1_000_000;
            write_u16(&path, 64, 64, &pixels(64, 64, seed), &cards(&target(t), &time.to_iso()), None).unwrap();
        }
        let t2 = Instant::now();
        let s = ingest_paths(&mut cat, &[dir], &opts).unwrap();
        let dt = t2.elapsed().as_secs_f64();
        assert_eq!((s.n_new_frames, s.n_rejected), (BATCH, 0));
        let tm = s.timings;
        println!(
            "batch {round} ({} new frames of {}): {dt:.3} s (scan {:.3} s, hash+decode {:.3} s, catalog writes {:.3} s, \
             regroup {:.3} s), {} passes touched",
            BATCH,
            target(t),
            tm.scan_s,
            tm.read_s,
            tm.write_s,
            tm.regroup_s,
            s.pass_updates.len()
        );
        totals.push((dt, tm.regroup_s));
    }
    totals.sort_by(|a, b| a.0.total_cmp(&b.0));
    let (median, regroup) = totals[totals.len() / 2];
    // The whole catalog regrouped, as the daemon does once at start-up: what every batch cost when
    // intake regrouped everything.
    let t3 = Instant::now();
    let whole = cat.regroup(&group(), UtcTime::parse_iso("2026-12-02T00:00:00").unwrap()).unwrap();
    let t_whole = t3.elapsed().as_secs_f64();
    assert!(whole.updates.iter().all(|u| u.change == satd::catalog::PassChange::Unchanged), "the batches left work");
    println!(
        "catalog_scale: median intake batch of {BATCH} frames at {n_frames} catalogued frames: {median:.3} s \
         (its regroup {regroup:.3} s; regrouping the whole catalog instead {t_whole:.3} s)"
    );
}
