//! Ingest throughput: 200 frames of 512×512 uint16 FITS, plain and Rice-compressed, through
//! `ingest_paths` into a fresh catalog, then the unchanged rescan of the same folders. Prints
//! frames per second and the time of each intake phase.
//!
//! `cargo bench --bench ingest`

use std::path::Path;
use std::time::Instant;

use satd::catalog::Catalog;
use satd::group::GroupConfig;
use satd::ingest::fits::{write_u16, FitsCompression};
use satd::ingest::intake::{ingest_paths, IntakeOptions};
use satd::ingest::ReaderConfig;

#[path = "../tests/common/mod.rs"]
mod common;
use common::{frame_cards as cards, frame_pixels as pixels};
use satd::time::UtcTime;

fn options(quarantine: &Path) -> IntakeOptions {
    IntakeOptions {
        reader: ReaderConfig::default(),
        group: GroupConfig { max_gap_s: 300.0, min_frames: 3 },
        quarantine_dir: quarantine.to_path_buf(),
        link_roots: Vec::new(),
        follow_links_outside: false,
    }
}

fn main() {
    const N: usize = 200;
    let (w, h) = (512, 512);
    let drop = tempfile::tempdir().unwrap();
    for (folder, compress) in [("plain", None), ("rice", Some(FitsCompression::Rice))] {
        let dir = drop.path().join(folder);
        std::fs::create_dir(&dir).unwrap();
        let frames: Vec<_> = (0..N).collect();
        // Writing is not what is measured; spread it over the cores.
        std::thread::scope(|s| {
            for chunk in frames.chunks(N.div_ceil(4)) {
                let dir = &dir;
                s.spawn(move || {
                    for &i in chunk {
                        let time = UtcTime::parse_iso("2026-01-01T00:00:00").unwrap().plus_seconds(i as f64 * 2.0);
                        let ext = if compress.is_some() { "fits.fz" } else { "fits" };
                        let path = dir.join(format!("f{i:04}.{ext}"));
                        write_u16(
                            &path,
                            w,
                            h,
                            &pixels(w, h, i as u64 + 7 * compress.is_some() as u64 * 1000),
                            &cards(folder, &time.to_iso()),
                            compress,
                        )
                        .unwrap();
                    }
                });
            }
        });
    }
    let state = tempfile::tempdir().unwrap();
    let mut cat = Catalog::open(state.path()).unwrap();
    let quarantine = drop.path().join("q");
    for folder in ["plain", "rice"] {
        let dir = drop.path().join(folder);
        let bytes: u64 = std::fs::read_dir(&dir).unwrap().map(|e| e.unwrap().metadata().unwrap().len()).sum();
        let t0 = Instant::now();
        let s = ingest_paths(&mut cat, std::slice::from_ref(&dir), &options(&quarantine)).unwrap();
        let dt = t0.elapsed().as_secs_f64();
        assert_eq!((s.n_new_frames, s.n_rejected), (N, 0));
        let t1 = Instant::now();
        let again = ingest_paths(&mut cat, &[dir], &options(&quarantine)).unwrap();
        let dt_again = t1.elapsed().as_secs_f64();
        assert_eq!(again.n_unchanged, N);
        let tm = s.timings;
        println!(
            "ingest_throughput_512 {folder:>5}: {N} frames 512x512 u16 ({:.1} MiB) in {dt:.3} s = {:.0} frames/s \
             (scan {:.3} s, hash+decode {:.3} s, catalog writes {:.3} s, regroup {:.3} s); \
             unchanged rescan {dt_again:.3} s = {:.0} files/s ({} rayon threads)",
            bytes as f64 / (1 << 20) as f64,
            N as f64 / dt,
            tm.scan_s,
            tm.read_s,
            tm.write_s,
            tm.regroup_s,
            N as f64 / dt_again,
            rayon::current_num_threads()
        );
    }
}
