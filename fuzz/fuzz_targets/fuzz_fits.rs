//! Arbitrary bytes as a `.fits` file (and, when they start with the gzip magic, as `.fits.gz`):
//! the reader, the completeness check and `inspect` must return, never panic or crash.
#![no_main]

use libfuzzer_sys::fuzz_target;
use satd::ingest::{self, ReaderConfig};

fuzz_target!(|data: &[u8]| {
    let dir = tempfile::tempdir().expect("temp dir");
    let name = if data.starts_with(&[0x1f, 0x8b]) { "input.fits.gz" } else { "input.fits" };
    let path = dir.path().join(name);
    std::fs::write(&path, data).expect("write input");
    let cfg = ReaderConfig::default();
    let _ = ingest::read_frames(&path, &cfg);
    let _ = ingest::check_complete(&path);
    let _ = ingest::inspect(&path, &cfg);
});
