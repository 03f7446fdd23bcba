//! Arbitrary bytes as a `.ser` video: the reader and the completeness check must return.
#![no_main]

use libfuzzer_sys::fuzz_target;
use satd::ingest::{self, ReaderConfig};

fuzz_target!(|data: &[u8]| {
    let dir = tempfile::tempdir().expect("temp dir");
    let path = dir.path().join("input.ser");
    std::fs::write(&path, data).expect("write input");
    let _ = ingest::read_frames(&path, &ReaderConfig::default());
    let _ = ingest::check_complete(&path);
});
