//! Arbitrary bytes as a `.raw` frame plus its TOML sidecar: the input up to the first NUL byte is
//! the sidecar text, the rest the pixel data. The reader and completeness check must return.
#![no_main]

use libfuzzer_sys::fuzz_target;
use satd::ingest::{self, ReaderConfig};

fuzz_target!(|data: &[u8]| {
    let split = data.iter().position(|&b| b == 0).unwrap_or(data.len());
    let (sidecar, pixels) = (&data[..split], data.get(split + 1..).unwrap_or(&[]));
    let dir = tempfile::tempdir().expect("temp dir");
    let path = dir.path().join("input.raw");
    std::fs::write(dir.path().join("input.toml"), sidecar).expect("write sidecar");
    std::fs::write(&path, pixels).expect("write input");
    let _ = ingest::read_frames(&path, &ReaderConfig::default());
    let _ = ingest::check_complete(&path);
});
