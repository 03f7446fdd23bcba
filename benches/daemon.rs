//! 10 000 small frames dropped at once into a running daemon (ingest and grouping only): how long
//! until every one is catalogued, and the daemon's peak resident memory. None may be lost.
//!
//! `cargo bench --bench daemon` (the release binary under test is built for it).

use std::fs;
use std::time::{Duration, Instant};

#[path = "../tests/common/mod.rs"]
mod common;
use common::{passes, wait_until, Site, WATCHING_CONFIG};

/// Peak resident set (VmHWM) of a process, in KiB.
fn vm_hwm_kb(pid: u32) -> u64 {
    fs::read_to_string(format!("/proc/{pid}/status"))
        .unwrap_or_default()
        .lines()
        .find_map(|l| l.strip_prefix("VmHWM:"))
        .and_then(|v| v.trim().trim_end_matches("kB").trim().parse().ok())
        .unwrap_or(0)
}

fn main() {
    let mut site = Site::with_config(WATCHING_CONFIG, vec!["ingest.rescan_interval_s=5".to_string()]);
    let a = site.simulate("SAT-A", 1);
    let b = site.simulate("SAT-B", 2);
    // Distinct content per file (else they are duplicates): the same frame with a changing
    // header card, written straight into the drop folder in one go while the daemon runs.
    let n = 10_000;
    let daemon = site.start();
    let t0 = Instant::now();
    let templates: Vec<Vec<u8>> = a.iter().chain(&b).map(|p| fs::read(p).unwrap()).collect();
    for i in 0..n {
        let mut bytes = templates[i % templates.len()].clone();
        // The first pixel after the header carries the index: same structure, distinct content.
        let end_card = (0..bytes.len() / 80).find(|c| bytes[c * 80..c * 80 + 8] == *b"END     ").unwrap();
        let data = (end_card * 80 + 80).div_ceil(2880) * 2880;
        bytes[data..data + 4].copy_from_slice(&(i as u32).to_be_bytes());
        let dir = site.drop.join(format!("batch{:02}", i / 1000));
        fs::create_dir_all(&dir).unwrap();
        fs::write(dir.join(format!("f{i:05}.fits")), bytes).unwrap();
    }
    let written = t0.elapsed();
    let mut peak_rss_kb = 0;
    let pid = daemon.child.id();
    wait_until("10,000 frames catalogued", Duration::from_secs(600), || {
        peak_rss_kb = peak_rss_kb.max(vm_hwm_kb(pid));
        let s = site.status();
        let frames: u64 = passes(&s).iter().map(|p| p["n_frames"].as_u64().unwrap_or(0)).sum();
        let rejected = s["rejected"].as_array().map_or(0, Vec::len) as u64;
        frames + rejected >= n as u64
    });
    let total = t0.elapsed();
    let s = site.status();
    let rejected = s["rejected"].as_array().map_or(0, Vec::len);
    let frames: u64 = passes(&s).iter().map(|p| p["n_frames"].as_u64().unwrap_or(0)).sum();
    peak_rss_kb = peak_rss_kb.max(vm_hwm_kb(pid));
    println!(
        "10k frames: written in {:.1} s, all catalogued after {:.1} s; {frames} in passes, {rejected} rejected; daemon peak RSS {:.1} MiB",
        written.as_secs_f64(),
        total.as_secs_f64(),
        peak_rss_kb as f64 / 1024.0
    );
    assert_eq!(rejected, 0, "{:#}", s["rejected"]);
}
