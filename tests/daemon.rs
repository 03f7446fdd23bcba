//! `satd run` and `satd reprocess` through the real binary, on temporary folders, with real SQLite
//! and real inotify: frames written the ways cameras and transfer tools write them, bad files,
//! two targets interleaved, retries, SIGTERM, kill -9 and restarts.
//!
//! Each test gets its own [`Site`] (drop, state and output folders plus a config file) and starts
//! daemons as child processes whose JSON log lines (stdout) are read back as events. Settle and
//! quiet periods are shortened with `--set`, and tests that publish train for a few hundred steps
//! on 32×32 frames ([`FAST_TRAINING`]), so every test takes seconds.
//!
//! `SATD_TEST_BIN` runs the suite against another satd binary (e.g. an installed package).

use std::fs;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use serde_json::Value;

mod common;
use common::{passes, running_as_root, text, wait_until, Daemon, Site, FAST_TRAINING, WATCHING_CONFIG};

/// A site with the daemon tests' configuration and `sets` on every command.
fn daemon_site(sets: &[&str]) -> Site {
    Site::with_config(WATCHING_CONFIG, sets.iter().map(|s| s.to_string()).collect())
}

fn n_frames_by_target(status: &Value) -> Vec<(String, u64)> {
    let mut v: Vec<(String, u64)> = passes(status)
        .iter()
        .map(|p| (p["target"].as_str().unwrap_or("").to_string(), p["n_frames"].as_u64().unwrap_or(0)))
        .collect();
    v.sort();
    v
}

fn file_name(p: &Path) -> String {
    p.file_name().unwrap().to_string_lossy().into_owned()
}

// --- the ways frames arrive -------------------------------------------------------------------

/// A camera writing its own file in a few chunks through one handle, pausing between them.
fn write_in_chunks(src: &Path, dst: &Path, n_chunks: usize, pause: Duration) {
    let bytes = fs::read(src).unwrap();
    let mut f = fs::File::create(dst).unwrap();
    for chunk in bytes.chunks(bytes.len().div_ceil(n_chunks)) {
        f.write_all(chunk).unwrap();
        f.flush().unwrap();
        std::thread::sleep(pause);
    }
}

/// rsync / scp style: a hidden temporary name, renamed into place.
fn write_temp_then_rename(src: &Path, dst: &Path) {
    let tmp = dst.with_file_name(format!(".{}.part", file_name(dst)));
    fs::copy(src, &tmp).unwrap();
    fs::rename(&tmp, dst).unwrap();
}

/// `mv` from another folder of the same filesystem: only a `Name(To)` event.
fn move_in(src: &Path, dst: &Path, outside: &Path) {
    let staged = outside.join(file_name(dst));
    fs::copy(src, &staged).unwrap();
    fs::rename(&staged, dst).unwrap();
}

/// A slow network copy: small pieces with pauses shorter than the settle time.
fn copy_slowly(src: &Path, dst: &Path, piece: usize, pause: Duration) {
    let bytes = fs::read(src).unwrap();
    let mut f = fs::OpenOptions::new().create(true).append(true).open(dst).unwrap();
    for p in bytes.chunks(piece) {
        f.write_all(p).unwrap();
        f.flush().unwrap();
        std::thread::sleep(pause);
    }
}

fn sum_field(events: &[Value], field: &str) -> u64 {
    events.iter().map(|e| e[field].as_u64().unwrap_or(0)).sum()
}

#[test]
fn files_written_every_way_are_taken_once_and_only_when_complete() {
    let mut site = daemon_site(&[]);
    let frames = site.simulate("SAT-A", 1);
    let daemon = site.start();
    let drop = site.drop.clone();
    let outside = site.outside();
    let dst = |i: usize| drop.join(file_name(&frames[i]));

    // Leftover temporaries a writer never renamed: never candidates.
    fs::copy(&frames[0], drop.join(format!(".{}.4242.part", file_name(&frames[0])))).unwrap();
    fs::copy(&frames[0], drop.join(format!("{}.part", file_name(&frames[0])))).unwrap();

    write_in_chunks(&frames[0], &dst(0), 4, Duration::from_millis(120));
    write_in_chunks(&frames[1], &dst(1), 3, Duration::from_millis(200));
    write_temp_then_rename(&frames[2], &dst(2));
    write_temp_then_rename(&frames[3], &dst(3));
    move_in(&frames[4], &dst(4), &outside);
    // A sub-folder created after start-up.
    fs::create_dir_all(drop.join("night2")).unwrap();
    move_in(&frames[5], &drop.join("night2").join(file_name(&frames[5])), &outside);
    // Byte-level trickle: 64-byte pieces every 10 ms, never quiet for the 0.3 s settle time.
    copy_slowly(&frames[6], &dst(6), 64, Duration::from_millis(10));
    assert!(
        daemon.named("file_quarantined").is_empty(),
        "a file still being written was taken as bad\n{}",
        daemon.tail()
    );
    fs::copy(&frames[7], dst(7)).unwrap();

    wait_until("8 frames in one pass", Duration::from_secs(30), || {
        n_frames_by_target(&site.status()) == [("SAT-A".to_string(), 8)]
    });
    let status = site.status();
    assert_eq!(status["rejected"].as_array().map(Vec::len), Some(0), "{status:#}");
    // Each frame was recorded exactly once: a half-written file would have been recorded (or
    // rejected) first and then updated, counting twice.
    std::thread::sleep(Duration::from_millis(500));
    let ingested = daemon.named("ingested");
    assert_eq!(sum_field(&ingested, "n_new_frames"), 8, "{ingested:#?}");
    assert_eq!(sum_field(&ingested, "n_rejected"), 0);
    assert!(!site.quarantine().exists() || fs::read_dir(site.quarantine()).unwrap().next().is_none());
    // Inputs are never modified or moved.
    for (i, f) in frames.iter().enumerate() {
        let at = if i == 5 { drop.join("night2").join(file_name(f)) } else { dst(i) };
        assert_eq!(fs::read(&at).unwrap(), fs::read(f).unwrap(), "{}", at.display());
    }
}

#[test]
fn two_targets_interleaved_with_bad_files_rejected_while_good_passes_publish() {
    let mut site = fast_site(&[]);
    let a = site.simulate("SAT-A", 1);
    let b = site.simulate("SAT-B", 2);
    let daemon = site.start();
    for i in 0..8 {
        write_temp_then_rename(&a[i], &site.drop.join(format!("a_{}", file_name(&a[i]))));
        write_temp_then_rename(&b[i], &site.drop.join(format!("b_{}", file_name(&b[i]))));
        if i == 3 {
            let junk = site.outside().join("junk.fits");
            fs::write(&junk, b"this is not a FITS file").unwrap();
            fs::rename(&junk, site.drop.join("junk.fits")).unwrap();
            let bytes = fs::read(&a[0]).unwrap();
            let short = site.outside().join("truncated.fits");
            fs::write(&short, &bytes[..bytes.len() / 2]).unwrap();
            fs::rename(&short, site.drop.join("truncated.fits")).unwrap();
            fs::write(site.outside().join("empty.fits"), b"").unwrap();
            fs::rename(site.outside().join("empty.fits"), site.drop.join("empty.fits")).unwrap();
        }
    }
    wait_until("both passes complete and 3 rejections", Duration::from_secs(30), || {
        let s = site.status();
        n_frames_by_target(&s) == [("SAT-A".to_string(), 8), ("SAT-B".to_string(), 8)]
            && s["rejected"].as_array().map(Vec::len) == Some(3)
    });
    let status = site.status();
    for p in passes(&status) {
        let id = p["id"].as_str().unwrap();
        let target = p["target"].as_str().unwrap();
        assert!(id.starts_with(&format!("{target}-")), "{id}");
    }
    let mut reasons: Vec<(String, String)> = status["rejected"]
        .as_array()
        .unwrap()
        .iter()
        .map(|r| (file_name(Path::new(r["path"].as_str().unwrap())), r["reason"].as_str().unwrap().to_string()))
        .collect();
    reasons.sort();
    assert_eq!(reasons[0].0, "empty.fits");
    assert!(reasons[0].1.contains("zero-length"), "{reasons:?}");
    assert_eq!(reasons[1].0, "junk.fits");
    assert_eq!(reasons[2].0, "truncated.fits");
    assert!(reasons[2].1.contains("truncated"), "{reasons:?}");
    // The bad file is moved (not copied) to quarantine with a reason file. The empty and the
    // truncated one may still be being written: recorded, left where they are, never moved.
    assert!(!site.drop.join("junk.fits").exists(), "junk.fits still in the drop folder");
    assert!(site.quarantine().join("junk.fits").exists(), "junk.fits not in quarantine");
    let reason = fs::read_to_string(site.quarantine().join("junk.fits.reason")).unwrap();
    assert!(reason.starts_with("reason: "), "{reason}");
    for name in ["empty.fits", "truncated.fits"] {
        assert!(site.drop.join(name).exists(), "{name} was moved");
        assert!(!site.quarantine().join(name).exists(), "{name} in quarantine");
    }
    assert!(reasons[0].1.contains("left in place") && reasons[2].1.contains("left in place"), "{reasons:?}");
    assert_eq!(daemon.named("file_quarantined").len(), 1, "{}", daemon.tail());
    assert_eq!(daemon.named("file_rejected_in_place").len(), 2, "{}", daemon.tail());
    assert_eq!(fs::read_dir(&site.drop).unwrap().count(), 18);
    // Both good passes publish, one version each.
    wait_until("two publications", Duration::from_secs(90), || daemon.named("pass_published").len() == 2);
    let mut published: Vec<String> =
        daemon.named("pass_published").iter().map(|e| e["target"].as_str().unwrap().to_string()).collect();
    published.sort();
    assert_eq!(published, ["SAT-A", "SAT-B"]);
    for p in passes(&site.status()) {
        assert_eq!((p["status"].as_str(), p["version"].as_u64()), (Some("done"), Some(1)), "{p}");
    }
}

#[test]
fn sigterm_exits_cleanly_and_files_dropped_while_down_are_ingested_on_restart() {
    let mut site = daemon_site(&[]);
    let a = site.simulate("SAT-A", 1);
    let b = site.simulate("SAT-B", 2);
    let mut daemon = site.start();
    for f in &a[..4] {
        write_temp_then_rename(f, &site.drop.join(file_name(f)));
    }
    wait_until("4 frames", Duration::from_secs(20), || {
        n_frames_by_target(&site.status()) == [("SAT-A".to_string(), 4)]
    });
    let t = Instant::now();
    daemon.signal("TERM");
    let exit = daemon.wait_exit(Duration::from_secs(10));
    assert!(exit.success(), "exit status {exit:?}\n{}", daemon.tail());
    assert!(t.elapsed() < Duration::from_secs(5), "idle daemon took {:?} to stop", t.elapsed());
    daemon.wait_event("shutdown_requested", |_| true, Duration::from_secs(1));
    daemon.wait_event("daemon_stopped", |_| true, Duration::from_secs(1));

    // While it is down: the rest of A (written in place) and all of B.
    for f in &a[4..] {
        fs::copy(f, site.drop.join(file_name(f))).unwrap();
    }
    for f in &b {
        fs::copy(f, site.drop.join(format!("b_{}", file_name(f)))).unwrap();
    }
    let daemon = site.start();
    wait_until("every frame after the restart", Duration::from_secs(30), || {
        n_frames_by_target(&site.status()) == [("SAT-A".to_string(), 8), ("SAT-B".to_string(), 8)]
    });
    // The four frames catalogued before the stop were not read again.
    std::thread::sleep(Duration::from_millis(500));
    assert_eq!(sum_field(&daemon.named("ingested"), "n_new_frames"), 12, "{}", daemon.tail());
}

#[test]
fn kill9_leaves_nothing_half_done_and_restart_cleans_stale_staging() {
    let mut site = daemon_site(&[]);
    let a = site.simulate("SAT-A", 1);
    let mut daemon = site.start();
    for f in &a {
        write_temp_then_rename(f, &site.drop.join(file_name(f)));
    }
    daemon.wait_event("ingested", |_| true, Duration::from_secs(20));
    daemon.kill9();
    // What a builder killed mid-publish leaves: a staging folder of a dead pid, a temporary link.
    let pass_dir = site.out.join("SAT-A").join("SAT-A-20250101T000000Z");
    fs::create_dir_all(pass_dir.join(".staging-v1-999999999/frames")).unwrap();
    fs::write(pass_dir.join(".staging-v1-999999999/frames/000.png"), b"half").unwrap();
    std::os::unix::fs::symlink("v1", pass_dir.join(".latest-999999999-v1")).unwrap();

    let daemon = site.start();
    let removed = daemon.named("stale_staging_removed");
    assert_eq!(removed.len(), 2, "{removed:#?}");
    assert_eq!(fs::read_dir(&pass_dir).unwrap().count(), 0, "leftovers remain");
    wait_until("all 8 frames", Duration::from_secs(20), || {
        n_frames_by_target(&site.status()) == [("SAT-A".to_string(), 8)]
    });
}

#[test]
fn a_failing_pass_is_retried_with_backoff_then_left_failed_with_its_reason() {
    // The pass goes quiet after 1 s; its files vanish before then, so every attempt fails to read.
    // No presence checks (a rescan interval of an hour), which would forget the vanished files.
    let mut site = daemon_site(&["group.quiet_period_s=1.0", "ingest.rescan_interval_s=3600"]);
    let a = site.simulate("SAT-A", 1);
    let daemon = site.start();
    for f in &a {
        write_temp_then_rename(f, &site.drop.join(file_name(f)));
    }
    wait_until("8 frames", Duration::from_secs(20), || {
        n_frames_by_target(&site.status()) == [("SAT-A".to_string(), 8)]
    });
    for f in &a {
        fs::remove_file(site.drop.join(file_name(f))).unwrap();
    }
    daemon.wait_event("pass_failed", |e| e["final_failure"] == true, Duration::from_secs(30));
    let failures = daemon.named("pass_failed");
    assert_eq!(failures.len(), 3, "max_attempts = 3\n{}", daemon.tail());
    let attempts: Vec<u64> = failures.iter().map(|e| e["attempt"].as_u64().unwrap()).collect();
    assert_eq!(attempts, [1, 2, 3]);
    let delays: Vec<f64> = failures.iter().filter_map(|e| e["retry_in_s"].as_f64()).collect();
    assert_eq!(delays, [0.5, 1.0], "back-off doubles from retry_backoff_s");
    assert!(failures.iter().all(|e| e["error"].as_str().unwrap().contains(&file_name(&a[0]))));
    // The back-off was respected between attempts.
    let t: Vec<f64> = failures.iter().map(|e| seconds_of_day(e["timestamp"].as_str().unwrap())).collect();
    assert!(t[1] - t[0] >= 0.5 && t[2] - t[1] >= 1.0, "failures at {t:?}");

    let status = site.status();
    let p = &passes(&status)[0];
    assert_eq!(p["status"], "failed");
    let jobs = status["jobs"].as_array().unwrap();
    assert_eq!(jobs.len(), 3);
    for j in jobs {
        assert_eq!(j["state"], "failed");
        assert!(j["last_error"].as_str().unwrap().contains(&file_name(&a[0])), "{j}");
    }
    // Nothing was published and nothing is left in staging.
    assert!(
        !site.out.join("SAT-A").exists()
            || fs::read_dir(site.out.join("SAT-A"))
                .unwrap()
                .all(|e| { fs::read_dir(e.unwrap().path()).unwrap().next().is_none() })
    );
}

// --- publishing (needs a short training budget through [train]) ------------------------------

fn fast_site(extra: &[&str]) -> Site {
    let mut sets: Vec<&str> = vec!["group.quiet_period_s=1.0"];
    sets.extend_from_slice(FAST_TRAINING);
    sets.extend_from_slice(extra);
    daemon_site(&sets)
}

fn versions(pass_dir: &Path) -> Vec<String> {
    let mut v: Vec<String> = fs::read_dir(pass_dir)
        .map(|rd| rd.map(|e| e.unwrap().file_name().to_string_lossy().into_owned()).collect())
        .unwrap_or_default();
    v.sort();
    v
}

fn sha256_hex(path: &Path) -> String {
    use sha2::Digest;
    let digest = sha2::Sha256::digest(fs::read(path).unwrap());
    digest.iter().map(|b| format!("{b:02x}")).collect()
}

#[test]
fn publishes_then_a_late_frame_publishes_v2_and_unchanged_passes_are_skipped() {
    let mut site = fast_site(&[]);
    let a = site.simulate("SAT-A", 1);
    let mut daemon = site.start();
    for f in &a[..7] {
        write_temp_then_rename(f, &site.drop.join(file_name(f)));
    }
    let v1 = daemon.wait_event("pass_published", |_| true, Duration::from_secs(60));
    assert_eq!(v1["version"], 1);
    let id = v1["pass_id"].as_str().unwrap().to_string();
    let pass_dir = site.out.join("SAT-A").join(&id);
    assert_eq!(fs::read_link(pass_dir.join("latest")).unwrap(), PathBuf::from("v1"));
    let manifest: Value = serde_json::from_slice(&fs::read(pass_dir.join("v1/manifest.json")).unwrap()).unwrap();
    let inputs = manifest["inputs"].as_array().unwrap();
    assert_eq!(inputs.len(), 7);
    for (input, f) in inputs.iter().zip(&a[..7]) {
        assert_eq!(input["sha256"].as_str().unwrap(), sha256_hex(f));
    }
    for key in ["config", "versions", "timings", "metrics", "decisions", "provenance"] {
        assert!(!manifest[key].is_null(), "manifest lacks {key}");
    }

    // The operator's view: a live daemon, the published version's folder and headline figures,
    // and (within a heartbeat) the Prometheus textfile counting the published pass.
    let status = site.status();
    assert_eq!(status["daemon"]["alive"], true, "{status:#}");
    assert_eq!(status["daemon"]["pid"], daemon.child.id(), "{status:#}");
    let entry = status["passes"].as_array().unwrap().iter().find(|p| p["id"] == id.as_str()).unwrap().clone();
    assert_eq!(PathBuf::from(entry["output"].as_str().unwrap()), fs::canonicalize(pass_dir.join("v1")).unwrap());
    // Seven frames leave none held out: the held-out figures are null, the training ones are there.
    assert!(entry["metrics"]["train_steps"].as_f64().is_some_and(|s| s > 0.0), "{entry:#}");
    wait_until("metrics.prom to count the published pass", Duration::from_secs(30), || {
        fs::read_to_string(site.state.join("metrics.prom")).is_ok_and(|t| {
            t.contains("satd_passes{state=\"done\"} 1\n") && t.contains("satd_last_success_timestamp_seconds ")
        })
    });

    // The late frame reopens the pass; the next publication is v2, v1 stays as it was.
    let v1_manifest = fs::read(pass_dir.join("v1/manifest.json")).unwrap();
    write_temp_then_rename(&a[7], &site.drop.join(file_name(&a[7])));
    daemon.wait_event("pass_reopened", |e| e["pass_id"] == id.as_str(), Duration::from_secs(20));
    let v2 = daemon.wait_event("pass_published", |e| e["version"] == 2, Duration::from_secs(60));
    assert_eq!(v2["pass_id"], id.as_str());
    assert_eq!(fs::read_link(pass_dir.join("latest")).unwrap(), PathBuf::from("v2"));
    assert_eq!(fs::read(pass_dir.join("v1/manifest.json")).unwrap(), v1_manifest);
    assert_eq!(versions(&pass_dir), ["latest", "v1", "v2"]);

    // A restart over the same inputs and config processes nothing.
    daemon.signal("TERM");
    assert!(daemon.wait_exit(Duration::from_secs(30)).success());
    let daemon = site.start();
    std::thread::sleep(Duration::from_secs(3));
    assert!(daemon.named("pass_queued").is_empty(), "{}", daemon.tail());
    drop(daemon);

    // reprocess: unchanged without --force; a new version with it.
    let o = site.run(&["reprocess", &id]);
    assert!(o.status.success(), "{}", text(&o));
    assert!(String::from_utf8_lossy(&o.stdout).contains("unchanged"), "{}", text(&o));
    let o = site.run(&["reprocess", &id, "--force"]);
    assert!(o.status.success(), "{}", text(&o));
    assert!(String::from_utf8_lossy(&o.stdout).contains("published v3"), "{}", text(&o));
    assert_eq!(fs::read_link(pass_dir.join("latest")).unwrap(), PathBuf::from("v3"));
}

#[test]
fn kill9_mid_training_resumes_from_the_checkpoint_and_publishes_once() {
    let mut site = fast_site(&["train.max_steps=3000", "train.time_budget_s=60"]);
    let a = site.simulate("SAT-A", 1);
    let mut daemon = site.start();
    for f in &a {
        write_temp_then_rename(f, &site.drop.join(file_name(f)));
    }
    daemon.wait_event("stage_started", |e| e["stage"] == "train", Duration::from_secs(30));
    let checkpoints = site.state.join("checkpoints");
    // A whole one: a checkpoint being written is a hidden temporary until it is renamed.
    wait_until("a checkpoint", Duration::from_secs(30), || {
        fs::read_dir(&checkpoints)
            .is_ok_and(|rd| rd.flatten().any(|e| !e.file_name().to_string_lossy().starts_with('.')))
    });
    daemon.kill9();
    // Killed mid-training: no version is visible, only the staging folder the restart removes.
    let id = passes(&site.status())[0]["id"].as_str().unwrap().to_string();
    let pass_dir = site.out.join("SAT-A").join(&id);
    assert!(versions(&pass_dir).iter().all(|n| n.starts_with(".staging-")), "{:?}", versions(&pass_dir));

    let daemon = site.start();
    // The dead daemon's lease must lapse before the job is claimed again.
    let published = daemon.wait_event("pass_published", |_| true, Duration::from_secs(90));
    assert_eq!(published["version"], 1);
    assert!(published["resumed_from_step"].as_u64().is_some_and(|s| s > 0), "{published}");
    assert_eq!(versions(&pass_dir), ["latest", "v1"]);
    std::thread::sleep(Duration::from_secs(2));
    assert_eq!(daemon.named("pass_published").len(), 1);
}

#[test]
fn sigterm_during_training_checkpoints_exits_and_resumes() {
    let mut site = fast_site(&["train.max_steps=3000", "train.time_budget_s=60"]);
    let a = site.simulate("SAT-A", 1);
    let mut daemon = site.start();
    for f in &a {
        write_temp_then_rename(f, &site.drop.join(file_name(f)));
    }
    daemon.wait_event("stage_started", |e| e["stage"] == "train", Duration::from_secs(30));
    std::thread::sleep(Duration::from_millis(500));
    let t = Instant::now();
    daemon.signal("TERM");
    let exit = daemon.wait_exit(Duration::from_secs(30));
    assert!(exit.success(), "{exit:?}\n{}", daemon.tail());
    assert!(t.elapsed() < Duration::from_secs(15), "stop took {:?}", t.elapsed());
    daemon.wait_event("job_interrupted", |_| true, Duration::from_secs(1));
    let status = site.status();
    let jobs = status["jobs"].as_array().unwrap();
    assert!(jobs.iter().any(|j| j["state"] == "queued"), "queued again: {status:#}");
    assert!(jobs.iter().any(|j| j["state"] == "interrupted"), "the stopped job is interrupted: {status:#}");

    // The restart picks it up at once (no lease to wait for) and resumes.
    let daemon = site.start();
    let published = daemon.wait_event("pass_published", |_| true, Duration::from_secs(60));
    assert!(published["resumed_from_step"].as_u64().is_some_and(|s| s > 0), "{published}");
}

/// The pose search answers the stop flag like training does: SIGTERM during a search trial
/// stops the daemon within seconds, leaves no checkpoint (a model that has taken no step would
/// make the restart skip the search), and after the restart `satd cancel` stops the search again.
#[test]
fn sigterm_and_cancel_during_the_pose_search_stop_it_within_seconds() {
    // A first search trial of 100 000 steps: minutes, so both stops land inside the search. The
    // reference preset's 32 frames, since a search needs 8 training frames.
    let mut site =
        fast_site(&["train.max_steps=400000", "train.sweep_search_steps=100000", "train.time_budget_s=3600"]);
    let a = site.simulate_preset("reference", "SAT-A", 1);
    let mut daemon = site.start();
    for f in &a {
        write_temp_then_rename(f, &site.drop.join(file_name(f)));
    }
    let started = daemon.wait_event("stage_started", |e| e["stage"] == "search", Duration::from_secs(30));
    let id = started["pass_id"].as_str().unwrap().to_string();
    assert!(started["detail"].as_str().is_some_and(|d| d.starts_with("pose search trial 1/")), "{started}");
    std::thread::sleep(Duration::from_millis(500));
    let t = Instant::now();
    daemon.signal("TERM");
    let exit = daemon.wait_exit(Duration::from_secs(30));
    assert!(exit.success(), "{exit:?}\n{}", daemon.tail());
    assert!(t.elapsed() < Duration::from_secs(10), "stop during the search took {:?}", t.elapsed());
    daemon.wait_event("job_interrupted", |_| true, Duration::from_secs(1));
    assert!(daemon.named("stage_started").iter().all(|e| e["stage"] != "train"), "{}", daemon.tail());
    let checkpoints = site.state.join("checkpoints");
    let kept: Vec<String> = fs::read_dir(&checkpoints)
        .map(|rd| rd.flatten().map(|e| e.file_name().to_string_lossy().into_owned()).collect())
        .unwrap_or_default();
    assert!(kept.is_empty(), "a checkpoint of an unsearched model: {kept:?}");

    let daemon = site.start();
    daemon.wait_event("stage_started", |e| e["stage"] == "search", Duration::from_secs(30));
    let t = Instant::now();
    let o = site.run(&["cancel", &id]);
    assert!(o.status.success(), "{}", text(&o));
    daemon.wait_event("pass_cancelled", |e| e["pass_id"] == id.as_str(), Duration::from_secs(10));
    assert!(t.elapsed() < Duration::from_secs(10), "cancel during the search took {:?}", t.elapsed());
    let status = site.status();
    assert!(status["jobs"].as_array().unwrap().iter().any(|j| j["state"] == "cancelled"), "{status:#}");
}

/// A pass longer than `preprocess.max_frames` is read and trained on that many frames, evenly
/// spaced over its whole time span, and the manifest lists exactly those: memory follows the cap,
/// not the pass.
#[test]
fn a_pass_longer_than_max_frames_trains_on_evenly_spaced_frames_and_lists_them() {
    let mut site = fast_site(&["preprocess.max_frames=12"]);
    let a = site.simulate_preset("reference", "SAT-A", 1);
    assert_eq!(a.len(), 32);
    let daemon = site.start();
    for f in &a {
        write_temp_then_rename(f, &site.drop.join(file_name(f)));
    }
    let subsampled = daemon.wait_event("pass_frames_subsampled", |_| true, Duration::from_secs(30));
    assert_eq!((subsampled["n_frames"].as_u64(), subsampled["max_frames"].as_u64()), (Some(32), Some(12)));
    let published = daemon.wait_event("pass_published", |_| true, Duration::from_secs(120));
    let manifest: Value = serde_json::from_str(
        &fs::read_to_string(Path::new(published["path"].as_str().unwrap()).join("manifest.json")).unwrap(),
    )
    .unwrap();
    let mut names: Vec<String> = manifest["inputs"]
        .as_array()
        .unwrap()
        .iter()
        .map(|i| file_name(Path::new(i["path"].as_str().unwrap())))
        .collect();
    names.sort();
    // Frames 0, 3, 6, 8, …, 31: round(k · 31 / 11) for k = 0…11, first and last kept.
    let want: Vec<String> =
        (0..12).map(|k| format!("frame_{:03}.fits", (k as f64 * 31.0 / 11.0).round() as usize)).collect();
    assert_eq!(names, want, "{manifest:#}");
    assert_eq!(passes(&site.status())[0]["n_frames"], 32, "the catalogued pass keeps every frame");
}

#[test]
fn a_hostile_target_header_stays_inside_the_output_tree() {
    let mut site = fast_site(&[]);
    // Deep enough that a naive join of `<out>/../../x` would land inside the site, where it
    // can be checked: <site>/deep/x.
    site.out = site.dir.path().join("deep/er/out");
    let out = format!("paths.output_dir=\"{}\"", site.out.display());
    site.sets.push(out);
    let a = site.simulate("../../x", 1);
    let daemon = site.start();
    for f in &a {
        write_temp_then_rename(f, &site.drop.join(file_name(f)));
    }
    wait_until("the pass", Duration::from_secs(20), || passes(&site.status()).len() == 1);
    let status = site.status();
    let id = passes(&status)[0]["id"].as_str().unwrap().to_string();
    assert!(id.starts_with("x-"), "sanitised pass id: {id}");
    assert_eq!(passes(&status)[0]["target"], "x");
    daemon.wait_event("pass_published", |_| true, Duration::from_secs(60));
    assert!(site.out.join("x").join(&id).join("v1/manifest.json").exists());
    // Nothing outside the output folder.
    assert!(!site.dir.path().join("deep/x").exists());
    assert!(!site.dir.path().join("deep/er/x").exists());
    let mut under_deep: Vec<String> = fs::read_dir(site.dir.path().join("deep/er"))
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    under_deep.sort();
    assert_eq!(under_deep, ["out"]);
    let top: Vec<String> =
        fs::read_dir(&site.out).unwrap().map(|e| e.unwrap().file_name().to_string_lossy().into_owned()).collect();
    assert_eq!(top, ["x"]);
}

/// Seconds since midnight of an RFC 3339 timestamp like `2026-12-15T04:20:01.123456Z`.
fn seconds_of_day(ts: &str) -> f64 {
    let time = &ts[11..ts.len() - 1];
    let parts: Vec<f64> = time.split(':').map(|p| p.parse().unwrap()).collect();
    parts[0] * 3600.0 + parts[1] * 60.0 + parts[2]
}

/// `satd run` notifying `socket` as it would systemd, with a 2 s watchdog, logging to `log_name`.
/// Not [`Daemon::spawn`]: that waits for `daemon_started`, and these tests read the socket
/// from the start.
fn spawn_notifying(site: &mut Site, socket: &Path, log_name: &str) -> Daemon {
    site.n_starts += 1;
    let log = site.dir.path().join(log_name);
    let child = site
        .command(&["run"])
        .env("NOTIFY_SOCKET", socket)
        .env("WATCHDOG_USEC", "2000000")
        .stdout(Stdio::from(fs::File::create(&log).unwrap()))
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    Daemon { child, log, err: site.dir.path().join("none") }
}

/// The watchdog keeps beating while a flood of files is ingested: intake runs in batches of 256
/// files on a blocking thread, and each batch regroups only its targets, so no gap between
/// `WATCHDOG=1` reaches `WATCHDOG_USEC` (2 s).
#[test]
fn the_watchdog_keeps_beating_while_2000_files_land_at_once() {
    use std::os::unix::net::UnixDatagram;
    use std::sync::atomic::{AtomicBool, Ordering};
    use std::sync::{Arc, Mutex};
    const N: usize = 2000;
    let mut site = daemon_site(&["group.quiet_period_s=3600"]);
    let template = fs::read(&site.simulate("MANY", 1)[0]).unwrap();
    let stamp_at = template.windows(9).position(|w| w == b"DATE-OBS=").expect("a DATE-OBS card");
    let staging = site.dir.path().join("many");
    fs::create_dir(&staging).unwrap();
    for k in 0..N {
        let mut bytes = template.clone();
        let card = format!("DATE-OBS= '2026-03-14T{:02}:{:02}:{:02}'", 2 + k / 3600, (k / 60) % 60, k % 60);
        bytes[stamp_at..stamp_at + 80].copy_from_slice(format!("{card:<80}").as_bytes());
        fs::write(staging.join(format!("f{k:05}.fits")), bytes).unwrap();
    }
    let socket_path = site.dir.path().join("notify.sock");
    let socket = UnixDatagram::bind(&socket_path).unwrap();
    socket.set_read_timeout(Some(Duration::from_millis(200))).unwrap();
    let beats = Arc::new(Mutex::new(Vec::<Instant>::new()));
    let done = Arc::new(AtomicBool::new(false));
    let reader = {
        let (beats, done) = (beats.clone(), done.clone());
        std::thread::spawn(move || {
            let mut buf = [0u8; 4096];
            while !done.load(Ordering::SeqCst) {
                if let Ok(n) = socket.recv(&mut buf) {
                    if String::from_utf8_lossy(&buf[..n]).contains("WATCHDOG=1") {
                        beats.lock().unwrap().push(Instant::now());
                    }
                }
            }
        })
    };
    let daemon = spawn_notifying(&mut site, &socket_path, "flood.log");
    daemon.wait_event("daemon_started", |_| true, Duration::from_secs(20));
    let t0 = Instant::now();
    fs::rename(&staging, site.drop.join("many")).unwrap();
    wait_until("every file catalogued", Duration::from_secs(120), || {
        n_frames_by_target(&site.status()).iter().map(|(_, n)| n).sum::<u64>() == N as u64
    });
    let took = t0.elapsed();
    done.store(true, Ordering::SeqCst);
    reader.join().unwrap();
    let beats: Vec<Instant> = beats.lock().unwrap().iter().copied().filter(|b| *b >= t0).collect();
    let longest = beats.windows(2).map(|w| w[1] - w[0]).max().unwrap_or(took);
    println!("{N} files catalogued in {took:?}; {} beats, longest gap {longest:?}", beats.len());
    // Measured at 1.00 s (the tick) on the 2-core machine; 2 s is where systemd would kill it.
    assert!(beats.len() >= 2 && longest < Duration::from_secs(2), "longest watchdog gap {longest:?}");
}

#[test]
fn tells_systemd_ready_status_watchdog_and_stopping() {
    use std::os::unix::net::UnixDatagram;
    let mut site = daemon_site(&[]);
    let socket_path = site.dir.path().join("notify.sock");
    let socket = UnixDatagram::bind(&socket_path).unwrap();
    socket.set_read_timeout(Some(Duration::from_secs(10))).unwrap();
    let mut daemon = spawn_notifying(&mut site, &socket_path, "notify.log");
    let mut seen = Vec::new();
    let mut buf = [0u8; 4096];
    let want = |seen: &[String], s: &str| seen.iter().any(|m| m.lines().any(|l| l.starts_with(s)));
    let start = Instant::now();
    while !(want(&seen, "READY=1") && want(&seen, "WATCHDOG=1") && want(&seen, "STATUS=")) {
        assert!(start.elapsed() < Duration::from_secs(10), "got only {seen:?}");
        let n = socket.recv(&mut buf).expect("a notification within 10 s");
        seen.push(String::from_utf8_lossy(&buf[..n]).into_owned());
    }
    // READY first (start-up is done before the loop beats), then the watchdog keeps beating
    // well within WATCHDOG_USEC.
    assert!(seen[0].contains("READY=1"), "{seen:?}");
    let t = Instant::now();
    loop {
        let n = socket.recv(&mut buf).expect("watchdog beats continue");
        if String::from_utf8_lossy(&buf[..n]).contains("WATCHDOG=1") {
            break;
        }
    }
    assert!(t.elapsed() < Duration::from_secs(2), "watchdog gap {:?}", t.elapsed());
    daemon.signal("TERM");
    let mut stopping = false;
    while let Ok(n) = socket.recv(&mut buf) {
        if String::from_utf8_lossy(&buf[..n]).contains("STOPPING=1") {
            stopping = true;
            break;
        }
    }
    assert!(stopping, "no STOPPING=1 after SIGTERM");
    assert!(daemon.wait_exit(Duration::from_secs(10)).success());
}

#[test]
fn reprocess_follows_the_daemons_running_job_instead_of_running_it_twice() {
    let mut site = fast_site(&["train.max_steps=3000", "train.time_budget_s=60"]);
    let a = site.simulate("SAT-A", 1);
    let daemon = site.start();
    for f in &a {
        write_temp_then_rename(f, &site.drop.join(file_name(f)));
    }
    let started = daemon.wait_event("stage_started", |e| e["stage"] == "train", Duration::from_secs(30));
    let id = started["pass_id"].as_str().unwrap().to_string();
    let o = site.run(&["reprocess", &id, "--force"]);
    assert!(o.status.success(), "{}", text(&o));
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(stdout.contains("done") && stdout.contains("version 1"), "{}", text(&o));
    daemon.wait_event("pass_published", |_| true, Duration::from_secs(10));
    let pass_dir = site.out.join("SAT-A").join(&id);
    assert_eq!(versions(&pass_dir), ["latest", "v1"]);
    let status = site.status();
    assert_eq!(status["jobs"].as_array().map(Vec::len), Some(1), "one job, run once: {status:#}");
}

#[test]
fn a_second_daemon_on_the_same_state_directory_refuses_to_start() {
    let mut site = daemon_site(&[]);
    let mut first = site.start();
    first.wait_event("daemon_started", |_| true, Duration::from_secs(20));
    let mut second = site
        .command(&["run"])
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let exit = common::exit_within(&mut second, Duration::from_secs(10), "a second daemon on the same state directory");
    let mut said = String::new();
    std::io::Read::read_to_string(&mut second.stderr.take().unwrap(), &mut said).unwrap();
    assert_eq!(exit.code(), Some(1), "{said}");
    assert!(said.contains("another satd daemon") && said.contains("daemon.lock"), "{said}");
    assert!(said.contains("daemon@"), "the message names the holder: {said}");
    // The first one is untouched and still serving.
    assert!(first.named("daemon_stopped").is_empty(), "{}", first.tail());
    let a = site.simulate("SAT-A", 1);
    write_temp_then_rename(&a[0], &site.drop.join(file_name(&a[0])));
    wait_until("the first daemon still ingests", Duration::from_secs(20), || {
        n_frames_by_target(&site.status()) == [("SAT-A".to_string(), 1)]
    });
    // The lock goes with its process, however it ends: after a kill -9 a new daemon starts.
    first.kill9();
    let third = site.start();
    third.wait_event("daemon_started", |_| true, Duration::from_secs(20));
}

#[test]
fn folders_marked_satd_ignore_are_skipped_by_the_daemon_as_by_ingest() {
    let mut site = daemon_site(&[]);
    let a = site.simulate("SAT-A", 1);
    // A marked folder present at start-up (found by the first scan) and one created while running
    // (found through its events and by the rescan).
    let before = site.drop.join("truth");
    fs::create_dir_all(&before).unwrap();
    fs::write(before.join(".satd-ignore"), "").unwrap();
    fs::copy(&a[1], before.join(file_name(&a[1]))).unwrap();
    let daemon = site.start();
    daemon.wait_event("daemon_started", |_| true, Duration::from_secs(20));
    let during = site.drop.join("masters");
    fs::create_dir_all(&during).unwrap();
    fs::write(during.join(".satd-ignore"), "").unwrap();
    fs::copy(&a[2], during.join(file_name(&a[2]))).unwrap();
    write_temp_then_rename(&a[0], &site.drop.join(file_name(&a[0])));
    wait_until("the unmarked frame", Duration::from_secs(20), || {
        n_frames_by_target(&site.status()) == [("SAT-A".to_string(), 1)]
    });
    // Two rescan intervals later the marked frames are still not catalogued.
    std::thread::sleep(Duration::from_secs(5));
    assert_eq!(n_frames_by_target(&site.status()), [("SAT-A".to_string(), 1)], "{}", daemon.tail());
    // `satd ingest` of the whole drop folder agrees.
    let o = site.run(&["ingest", site.drop.to_str().unwrap()]);
    assert!(o.status.success(), "{}", text(&o));
    assert_eq!(n_frames_by_target(&site.status()), [("SAT-A".to_string(), 1)]);
}

/// A folder marked while its frame is still being written: the frame was seen before the marker
/// existed, and it is still not catalogued once it is complete and settled, nor at the rescans.
#[test]
fn a_folder_marked_while_its_frame_is_being_written_is_skipped() {
    let mut site = daemon_site(&[]);
    let a = site.simulate("SAT-A", 1);
    let daemon = site.start();
    daemon.wait_event("daemon_started", |_| true, Duration::from_secs(20));
    let scratch = site.drop.join("scratch");
    fs::create_dir_all(&scratch).unwrap();
    let bytes = fs::read(&a[1]).unwrap();
    let mut f = fs::File::create(scratch.join(file_name(&a[1]))).unwrap();
    f.write_all(&bytes[..bytes.len() / 2]).unwrap();
    f.flush().unwrap();
    // Past the settle time (0.3 s): the half-written file is pending, an incomplete FITS.
    std::thread::sleep(Duration::from_millis(1000));
    fs::write(scratch.join(".satd-ignore"), "").unwrap();
    f.write_all(&bytes[bytes.len() / 2..]).unwrap();
    drop(f);
    write_temp_then_rename(&a[0], &site.drop.join(file_name(&a[0])));
    wait_until("the unmarked frame", Duration::from_secs(20), || {
        n_frames_by_target(&site.status()) == [("SAT-A".to_string(), 1)]
    });
    // Two rescan intervals later the marked frame is still not catalogued.
    std::thread::sleep(Duration::from_secs(5));
    assert_eq!(n_frames_by_target(&site.status()), [("SAT-A".to_string(), 1)], "{}", daemon.tail());
}

#[test]
fn lines_to_the_journal_stream_carry_their_priority_and_other_stdouts_stay_plain_json() {
    use std::os::unix::fs::MetadataExt;
    // No presence checks (a rescan interval of an hour): the deleted files below must make the
    // pass fail, not be forgotten first.
    let site = daemon_site(&["group.quiet_period_s=1.0", "ingest.rescan_interval_s=3600"]);
    let a = site.simulate("SAT-A", 1);
    let log = site.dir.path().join("journal-stream.log");
    let stream = fs::File::create(&log).unwrap();
    let md = stream.metadata().unwrap();
    let mut child = site
        .command(&["run"])
        .env("JOURNAL_STREAM", format!("{}:{}", md.dev(), md.ino()))
        .stdout(Stdio::from(stream))
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let lines = || fs::read_to_string(&log).unwrap_or_default().lines().map(str::to_string).collect::<Vec<_>>();
    let has = |prefix: &str, message: &str| {
        lines().iter().any(|l| l.starts_with(prefix) && l.contains(&format!("\"message\":\"{message}\"")))
    };
    wait_until("daemon_started at info", Duration::from_secs(20), || has("<6>{", "daemon_started"));
    // A bad file is quarantined (a warning); a pass whose files vanish fails (an error).
    fs::write(site.drop.join("junk.fits"), b"not a FITS file at all").unwrap();
    wait_until("file_quarantined at warning", Duration::from_secs(20), || has("<4>{", "file_quarantined"));
    for f in &a {
        write_temp_then_rename(f, &site.drop.join(file_name(f)));
    }
    wait_until("8 frames", Duration::from_secs(20), || {
        n_frames_by_target(&site.status()) == [("SAT-A".to_string(), 8)]
    });
    for f in &a {
        fs::remove_file(site.drop.join(file_name(f))).unwrap();
    }
    wait_until("pass_failed at err", Duration::from_secs(30), || has("<3>{", "pass_failed"));
    let _ = child.kill();
    let _ = child.wait();
    // The failure names the vanished file once, with the reason.
    let failed = lines().into_iter().find(|l| l.contains("\"message\":\"pass_failed\"")).unwrap();
    let event: Value = serde_json::from_str(&failed[3..]).unwrap();
    let error = event["error"].as_str().unwrap_or_default();
    assert_eq!(error.matches(site.drop.to_str().unwrap()).count(), 1, "{error}");
    assert!(error.contains("cannot read file"), "{error}");
    for l in lines() {
        let (prefix, json) = l.split_at(3);
        assert!(["<3>", "<4>", "<6>", "<7>"].contains(&prefix), "{l}");
        let event: Value = serde_json::from_str(json).unwrap_or_else(|e| panic!("{e}: {l}"));
        let expected = match event["level"].as_str() {
            Some("ERROR") => "<3>",
            Some("WARN") => "<4>",
            Some("INFO") => "<6>",
            _ => "<7>",
        };
        assert_eq!(prefix, expected, "{l}");
    }

    // The same daemon with its stdout in a file that is not the journal's stream writes plain JSON.
    let mut site = site;
    let mut daemon = site.start();
    let plain = fs::read_to_string(&daemon.log).unwrap();
    assert!(plain.lines().all(|l| l.starts_with('{')), "{plain}");
    daemon.stop();
}

#[test]
fn a_crash_at_each_step_of_publishing_publishes_exactly_one_version_after_restart() {
    // After the staging folder is synced (nothing visible yet) and after its rename into place
    // (a complete version that `latest` does not name yet): either way the restart ends with one
    // version, v1, as `latest`, and the catalog knows it.
    for (point, recovered) in [("staging_synced", false), ("version_renamed", true)] {
        let mut site = fast_site(&[]);
        let a = site.simulate("SAT-A", 1);
        site.n_starts += 1;
        let mut crashing = site.command(&["run"]);
        crashing.env("SATD_CRASH_AT", point);
        let mut daemon = Daemon::spawn(crashing, site.dir.path(), site.n_starts);
        for f in &a {
            write_temp_then_rename(f, &site.drop.join(file_name(f)));
        }
        let exit = daemon.wait_exit(Duration::from_secs(90));
        assert!(!exit.success(), "{point}: the daemon was to abort\n{}", daemon.tail());
        assert!(fs::read_to_string(&daemon.err).unwrap().contains(point), "{point}\n{}", daemon.tail());
        let id = passes(&site.status())[0]["id"].as_str().unwrap().to_string();
        let pass_dir = site.out.join("SAT-A").join(&id);
        let on_disk = versions(&pass_dir);
        if recovered {
            assert_eq!(on_disk, ["v1"], "{point}");
        } else {
            assert!(on_disk.iter().all(|n| n.starts_with(".staging-")), "{point}: {on_disk:?}");
        }

        let daemon = site.start();
        let done = |e: &Value| e["message"] == "pass_published" || e["message"] == "pass_unchanged";
        // The dead daemon's 15 s job lease lapses before the job is claimed again.
        wait_until("the pass to be published or recorded", Duration::from_secs(90), || {
            daemon.events().iter().any(done)
        });
        assert_eq!(!daemon.named("latest_recovered").is_empty(), recovered, "{point}\n{}", daemon.tail());
        assert_eq!(versions(&pass_dir), ["latest", "v1"], "{point}");
        assert_eq!(fs::read_link(pass_dir.join("latest")).unwrap(), PathBuf::from("v1"));
        let status = site.status();
        let p = &passes(&status)[0];
        assert_eq!((p["status"].as_str(), p["version"].as_u64()), (Some("done"), Some(1)), "{point}: {p}");
        std::thread::sleep(Duration::from_secs(2));
        assert!(daemon.named("pass_published").len() + daemon.named("pass_unchanged").len() == 1, "{point}");
    }
}

/// Makes every folder below `dir` writable and every file readable by everyone.
fn open_to_everyone(dir: &Path) {
    use std::os::unix::fs::PermissionsExt;
    fs::set_permissions(dir, fs::Permissions::from_mode(0o777)).unwrap();
    for e in fs::read_dir(dir).unwrap() {
        let p = e.unwrap().path();
        if p.is_dir() {
            open_to_everyone(&p);
        } else if p.is_file() {
            fs::set_permissions(&p, fs::Permissions::from_mode(0o666)).unwrap();
        }
    }
}

/// `satd run` for the site as a user whom permissions bind: as root (who reads every file) it
/// runs as nobody, after the site is opened to everyone, so that a mode-0 file or folder is
/// unreadable to it as it would be to the service user. `lock` runs after the opening and before
/// the start.
fn start_unprivileged(site: &mut Site, lock: impl FnOnce()) -> Daemon {
    let command = site.command(&["run"]);
    let as_root = running_as_root();
    if as_root {
        open_to_everyone(site.dir.path());
    }
    lock();
    let run = if as_root {
        let mut c = Command::new("setpriv");
        c.args(["--reuid=65534", "--regid=65534", "--clear-groups", "--"]).arg(command.get_program());
        c.args(command.get_args()).env_remove("SATD_CONFIG").env_remove("NOTIFY_SOCKET").env_remove("RUST_LOG");
        c
    } else {
        command
    };
    site.n_starts += 1;
    Daemon::spawn(run, site.dir.path(), site.n_starts)
}

#[test]
fn an_unreadable_folder_in_the_output_tree_is_reported_and_every_other_pass_is_served() {
    use std::os::unix::fs::PermissionsExt;
    let mut site = fast_site(&[]);
    let a = site.simulate("SAT-A", 1);
    let locked = site.out.join("SAT-X").join("SAT-X-20260101T000000Z");
    fs::create_dir_all(locked.join("v1")).unwrap();
    let mut daemon = start_unprivileged(&mut site, || {
        fs::set_permissions(&locked, fs::Permissions::from_mode(0o000)).unwrap();
    });
    let unreadable = daemon.wait_event("output_folder_unreadable", |_| true, Duration::from_secs(10));
    assert_eq!(unreadable["level"], "ERROR");
    assert!(unreadable["path"].as_str().is_some_and(|p| p.ends_with("SAT-X-20260101T000000Z")), "{unreadable}");
    assert!(unreadable["reason"].as_str().is_some_and(|r| r.contains("ermission denied")), "{unreadable}");
    for f in &a {
        write_temp_then_rename(f, &site.drop.join(file_name(f)));
    }
    let published = daemon.wait_event("pass_published", |_| true, Duration::from_secs(60));
    assert_eq!(published["version"], 1);
    daemon.stop();
    fs::set_permissions(&locked, fs::Permissions::from_mode(0o755)).unwrap();
}

#[test]
fn a_frame_arriving_during_training_is_in_the_next_version_not_in_this_ones_manifest() {
    let mut site = fast_site(&["train.max_steps=3000", "train.time_budget_s=60"]);
    let a = site.simulate("SAT-A", 1);
    let mut daemon = site.start();
    for f in &a[..7] {
        write_temp_then_rename(f, &site.drop.join(file_name(f)));
    }
    daemon.wait_event("stage_started", |e| e["stage"] == "train", Duration::from_secs(30));
    write_temp_then_rename(&a[7], &site.drop.join(file_name(&a[7])));
    daemon.wait_event("pass_reopened", |_| true, Duration::from_secs(20));
    let v1 = daemon.wait_event("pass_published", |e| e["version"] == 1, Duration::from_secs(120));
    assert_eq!(v1["n_input_frames"], 7, "{v1}");
    let pass_dir = PathBuf::from(v1["path"].as_str().unwrap()).parent().unwrap().to_path_buf();
    let manifest: Value = serde_json::from_slice(&fs::read(pass_dir.join("v1/manifest.json")).unwrap()).unwrap();
    let listed: Vec<String> =
        manifest["inputs"].as_array().unwrap().iter().map(|i| i["sha256"].as_str().unwrap().to_string()).collect();
    let trained: Vec<String> = a[..7].iter().map(|f| sha256_hex(f)).collect();
    assert_eq!(listed, trained, "v1 lists exactly the frames it was trained on");
    let v2 = daemon.wait_event("pass_published", |e| e["version"] == 2, Duration::from_secs(120));
    assert_eq!(v2["n_input_frames"], 8, "{v2}");
    let manifest: Value = serde_json::from_slice(&fs::read(pass_dir.join("v2/manifest.json")).unwrap()).unwrap();
    assert_eq!(manifest["inputs"].as_array().map(Vec::len), Some(8));
    daemon.stop();
}

#[test]
fn frames_named_alike_in_two_folders_and_a_245_character_name_publish_under_distinct_bounded_names() {
    let mut site = fast_site(&[]);
    let a = site.simulate("SAT-A", 1);
    let mut daemon = site.start();
    let (left, right) = (site.drop.join("night-1"), site.drop.join("night-2"));
    fs::create_dir_all(&left).unwrap();
    fs::create_dir_all(&right).unwrap();
    // The same four names in both folders, and one name that fills a 255-byte file name.
    for (k, f) in a[..7].iter().enumerate() {
        let dir = if k < 4 { &left } else { &right };
        write_temp_then_rename(f, &dir.join(format!("img_{}.fits", k % 4)));
    }
    let long_name = format!("{}.fits", "L".repeat(245));
    // Built outside the drop folder (a temporary name would not fit) and moved in whole.
    let outside = site.outside().join(&long_name);
    fs::copy(&a[7], &outside).unwrap();
    fs::rename(&outside, left.join(&long_name)).unwrap();
    // Under load the one-second quiet period may end before the last files settle; a first
    // version with fewer frames is then correct behaviour, and the one with all eight follows.
    let all = daemon.wait_event("pass_published", |e| e["n_input_frames"] == 8, Duration::from_secs(120));
    let version = PathBuf::from(all["path"].as_str().unwrap());
    let pngs: Vec<String> = fs::read_dir(version.join("frames"))
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    assert_eq!(pngs.len(), 8, "{pngs:?}");
    assert!(pngs.iter().all(|n| n.len() <= 100), "{pngs:?}");
    let cameras: Value = serde_json::from_slice(&fs::read(version.join("cameras.json")).unwrap()).unwrap();
    let mut names: Vec<&str> =
        cameras["frames"].as_array().unwrap().iter().map(|f| f["name"].as_str().unwrap()).collect();
    names.sort();
    names.dedup();
    assert_eq!(names.len(), 8, "cameras.json names each frame once: {names:?}");
    daemon.stop();
}

#[test]
fn a_link_out_of_the_drop_folder_is_refused_and_links_inside_it_are_followed() {
    let mut site = fast_site(&[]);
    let a = site.simulate("SAT-A", 1);
    let private = site.simulate("PRIVATE", 2);
    let mut daemon = site.start();
    // Seven frames through links to files kept inside the drop folder (in a hidden folder, which
    // is not walked itself), one plain file, and a link to a frame outside every drop folder.
    let store = site.drop.join(".store");
    fs::create_dir_all(&store).unwrap();
    for f in &a[..7] {
        fs::copy(f, store.join(file_name(f))).unwrap();
        std::os::unix::fs::symlink(store.join(file_name(f)), site.drop.join(file_name(f))).unwrap();
    }
    write_temp_then_rename(&a[7], &site.drop.join(file_name(&a[7])));
    let link_out = site.drop.join("elsewhere.fits");
    std::os::unix::fs::symlink(&private[0], &link_out).unwrap();
    let warning = daemon.wait_event(
        "ingest_warning",
        |e| e["warning"].as_str().is_some_and(|w| w.contains("elsewhere.fits") && w.contains("outside")),
        Duration::from_secs(20),
    );
    assert!(warning["warning"].as_str().unwrap().contains("follow_links_outside"), "{warning}");
    wait_until("8 frames of SAT-A", Duration::from_secs(20), || {
        n_frames_by_target(&site.status()) == [("SAT-A".to_string(), 8)]
    });
    assert!(link_out.exists(), "a refused link is left where it is, not quarantined");
    daemon.stop();
}

#[test]
fn a_drop_folder_deleted_and_made_again_is_watched_again() {
    // An hour between rescans: only the inotify watches can see the files in time.
    let mut site = daemon_site(&["ingest.rescan_interval_s=3600"]);
    let a = site.simulate("SAT-A", 1);
    let daemon = site.start();
    fs::remove_dir_all(&site.drop).unwrap();
    daemon.wait_event("drop_folder_missing", |_| true, Duration::from_secs(10));
    fs::create_dir_all(&site.drop).unwrap();
    // A file that lands before the new watch is found by the walk that follows it.
    write_temp_then_rename(&a[0], &site.drop.join(file_name(&a[0])));
    daemon.wait_event("drop_folder_watched_again", |_| true, Duration::from_secs(10));
    for f in &a[1..] {
        write_temp_then_rename(f, &site.drop.join(file_name(f)));
    }
    wait_until("8 frames through the new watch", Duration::from_secs(15), || {
        n_frames_by_target(&site.status()) == [("SAT-A".to_string(), 8)]
    });
}

#[test]
fn a_writer_that_stalls_past_the_grace_period_loses_nothing() {
    // settle 0.3 s: the grace period for an incomplete file is 20 x 0.3 = 6 s.
    let mut site = daemon_site(&[]);
    let a = site.simulate("SAT-A", 1);
    let daemon = site.start();
    let bytes = fs::read(&a[0]).unwrap();
    let dest = site.drop.join(file_name(&a[0]));
    let mut f = fs::File::create(&dest).unwrap();
    f.write_all(&bytes[..bytes.len() / 2]).unwrap();
    f.flush().unwrap();
    let stalled = daemon.wait_event("file_rejected_in_place", |_| true, Duration::from_secs(20));
    assert!(stalled["reason"].as_str().is_some_and(|r| r.contains("truncated")), "{stalled}");
    assert!(dest.exists() && !site.quarantine().join(file_name(&a[0])).exists(), "moved while being written");
    // The writer resumes and finishes: the whole file is catalogued, where it is.
    f.write_all(&bytes[bytes.len() / 2..]).unwrap();
    drop(f);
    for g in &a[1..] {
        write_temp_then_rename(g, &site.drop.join(file_name(g)));
    }
    wait_until("8 frames, the stalled one among them", Duration::from_secs(20), || {
        n_frames_by_target(&site.status()) == [("SAT-A".to_string(), 8)]
    });
    assert_eq!(fs::read(&dest).unwrap(), bytes);
    assert!(daemon.named("file_quarantined").is_empty(), "{}", daemon.tail());
}

#[test]
fn a_file_that_cannot_be_read_now_is_retried_not_quarantined() {
    use std::os::unix::fs::PermissionsExt;
    let mut site = daemon_site(&[]);
    let a = site.simulate("SAT-A", 1);
    let daemon = start_unprivileged(&mut site, || {});
    let locked = site.drop.join(file_name(&a[0]));
    let staged = site.outside().join(file_name(&a[0]));
    fs::copy(&a[0], &staged).unwrap();
    fs::set_permissions(&staged, fs::Permissions::from_mode(0o000)).unwrap();
    fs::rename(&staged, &locked).unwrap();
    let retry = daemon.wait_event("ingest_retry_scheduled", |_| true, Duration::from_secs(20));
    assert_eq!(retry["attempt"], 1, "{retry}");
    assert!(locked.exists() && !site.quarantine().join(file_name(&a[0])).exists());
    // The operator fixes the permissions (mtime unchanged): the next retry reads it.
    fs::set_permissions(&locked, fs::Permissions::from_mode(0o644)).unwrap();
    for g in &a[1..] {
        write_temp_then_rename(g, &site.drop.join(file_name(g)));
    }
    wait_until("8 frames, the once unreadable one among them", Duration::from_secs(30), || {
        n_frames_by_target(&site.status()) == [("SAT-A".to_string(), 8)]
    });
    assert!(site.status()["rejected"].as_array().is_some_and(|r| r.is_empty()), "{}", daemon.tail());
}

/// A disk that fails a read (EIO) is a transient fault like a permission: the file is retried,
/// never quarantined, and catalogued once reads work again. The fault is real at the system-call
/// boundary: `tests/fixtures/eio_shim.c`, preloaded into the daemon, fails every read(2) of that
/// one file while a flag file exists.
#[test]
fn a_file_whose_reads_fail_with_eio_is_retried_not_quarantined() {
    let mut site = daemon_site(&[]);
    let a = site.simulate("SAT-A", 1);
    let shim = site.dir.path().join("eio_shim.so");
    let source = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/eio_shim.c");
    // cc is the linker cargo itself needs, so it is there wherever this test builds.
    let o = Command::new("cc").args(["-shared", "-fPIC", "-O2", "-o"]).arg(&shim).arg(&source).arg("-ldl").output();
    let o = o.expect("cc (the linker cargo uses) runs");
    assert!(o.status.success(), "building the EIO shim: {}", text(&o));
    let flag = site.dir.path().join("disk-failing");
    fs::write(&flag, b"").unwrap();
    let failing = file_name(&a[0]);
    let mut c = site.command(&["run"]);
    c.env("LD_PRELOAD", &shim).env("SATD_EIO_NAME", &failing).env("SATD_EIO_FLAG", &flag);
    site.n_starts += 1;
    let daemon = Daemon::spawn(c, site.dir.path(), site.n_starts);
    for f in &a {
        write_temp_then_rename(f, &site.drop.join(file_name(f)));
    }
    let retry = daemon.wait_event("ingest_retry_scheduled", |_| true, Duration::from_secs(20));
    assert!(retry.to_string().contains("Input/output error"), "{retry}");
    wait_until("the 7 readable frames", Duration::from_secs(20), || {
        n_frames_by_target(&site.status()) == [("SAT-A".to_string(), 7)]
    });
    assert!(site.drop.join(&failing).exists() && !site.quarantine().join(&failing).exists());
    assert!(daemon.named("file_quarantined").is_empty(), "{}", daemon.tail());
    // The disk recovers: the next retry reads the file.
    fs::remove_file(&flag).unwrap();
    wait_until("all 8 frames", Duration::from_secs(30), || {
        n_frames_by_target(&site.status()) == [("SAT-A".to_string(), 8)]
    });
    assert!(site.status()["rejected"].as_array().is_some_and(|r| r.is_empty()), "{}", daemon.tail());
}

#[test]
fn a_file_that_kills_the_reader_is_quarantined_instead_of_crash_looping() {
    let mut site = daemon_site(&[]);
    let a = site.simulate("SAT-A", 1);
    let poison = site.simulate("SAT-P", 2).remove(0);
    // Every start aborts while decoding poison.fits, as a decoder bug would.
    let crashing = |site: &mut Site| {
        site.n_starts += 1;
        let mut c = site.command(&["run"]);
        c.env("SATD_CRASH_AT", "decoding:poison.fits");
        Daemon::spawn(c, site.dir.path(), site.n_starts)
    };
    // One batch: the good frames and the poison are there when the daemon starts, and its first
    // scan settles them together.
    for f in &a {
        fs::copy(f, site.drop.join(file_name(f))).unwrap();
    }
    fs::copy(&poison, site.drop.join("poison.fits")).unwrap();
    let mut first = crashing(&mut site);
    assert!(!first.wait_exit(Duration::from_secs(20)).success(), "{}", first.tail());
    // The restart reads that batch one file at a time and stops again on the poison alone.
    let mut second = crashing(&mut site);
    assert!(!second.wait_exit(Duration::from_secs(20)).success(), "{}", second.tail());
    // Then the poison is known: quarantined unread, and the daemon stays up.
    let third = crashing(&mut site);
    let q = third.wait_event("file_quarantined", |_| true, Duration::from_secs(20));
    assert!(q["path"].as_str().unwrap().ends_with("poison.fits"), "{q}");
    assert!(q["reason"].as_str().unwrap().contains("satd stopped while reading this file"), "{q}");
    wait_until("the 8 good frames", Duration::from_secs(20), || {
        n_frames_by_target(&site.status()) == [("SAT-A".to_string(), 8)]
    });
    assert!(site.quarantine().join("poison.fits").exists());
    std::thread::sleep(Duration::from_secs(1));
    let mut third = third;
    assert!(third.child.try_wait().unwrap().is_none(), "the daemon stayed up\n{}", third.tail());
    third.stop();
}

#[test]
fn a_frame_renamed_after_ingest_stays_the_same_frame_and_its_pass_still_trains() {
    let mut site = fast_site(&[]);
    let a = site.simulate("SAT-A", 1);
    let daemon = site.start();
    for f in &a {
        write_temp_then_rename(f, &site.drop.join(file_name(f)));
    }
    let v1 = daemon.wait_event("pass_published", |_| true, Duration::from_secs(60));
    let id = v1["pass_id"].as_str().unwrap().to_string();
    // An operator renames one frame and moves another into a sub-folder.
    fs::rename(site.drop.join(file_name(&a[2])), site.drop.join("renamed.fits")).unwrap();
    fs::create_dir_all(site.drop.join("sorted")).unwrap();
    fs::rename(site.drop.join(file_name(&a[5])), site.drop.join("sorted").join(file_name(&a[5]))).unwrap();
    // A moved frame is read at its new path and counted as unchanged content.
    let moved = || daemon.named("ingested").iter().map(|e| e["n_unchanged"].as_u64().unwrap_or(0)).sum::<u64>();
    wait_until("both moves read", Duration::from_secs(20), || moved() >= 2);
    std::thread::sleep(Duration::from_secs(2));
    let status = site.status();
    assert_eq!(n_frames_by_target(&status), [("SAT-A".to_string(), 8)], "{status:#}");
    assert!(status["rejected"].as_array().unwrap().is_empty(), "the moved frames are no duplicates: {status:#}");
    // Same content, same pass: nothing to publish again.
    assert_eq!(daemon.named("pass_published").len(), 1, "{}", daemon.tail());
    drop(daemon);
    // And the pass trains from the new paths.
    let o = site.run(&["reprocess", &id, "--force"]);
    assert!(o.status.success(), "{}", text(&o));
    assert!(String::from_utf8_lossy(&o.stdout).contains("published v2"), "{}", text(&o));
    let manifest: Value =
        serde_json::from_slice(&fs::read(site.out.join("SAT-A").join(&id).join("v2/manifest.json")).unwrap()).unwrap();
    let paths: Vec<&str> = manifest["inputs"].as_array().unwrap().iter().map(|i| i["path"].as_str().unwrap()).collect();
    assert!(paths.iter().any(|p| p.ends_with("renamed.fits")), "{paths:?}");
    assert!(paths.iter().any(|p| p.ends_with(&format!("sorted/{}", file_name(&a[5])))), "{paths:?}");
}

/// A file deleted before its pass is processed is forgotten after two presence checks (a rescan
/// interval apart), recorded as vanished, and the pass trains on the frames still there instead
/// of failing on the missing one; a file renamed meanwhile stays the same frame. Deleting inputs
/// of a published pass changes nothing: that pass keeps its record.
#[test]
fn a_file_deleted_before_its_pass_is_processed_is_forgotten_and_the_pass_trains_without_it() {
    // The pass stays open (quiet period) while the files go; presence checks every 2 s.
    let mut site = fast_site(&["group.quiet_period_s=10.0"]);
    let a = site.simulate("SAT-A", 1);
    let daemon = site.start();
    for f in &a {
        write_temp_then_rename(f, &site.drop.join(file_name(f)));
    }
    wait_until("8 frames", Duration::from_secs(20), || {
        n_frames_by_target(&site.status()) == [("SAT-A".to_string(), 8)]
    });
    fs::remove_file(site.drop.join(file_name(&a[3]))).unwrap();
    fs::rename(site.drop.join(file_name(&a[6])), site.drop.join("renamed.fits")).unwrap();
    let vanished = daemon.wait_event("file_vanished", |_| true, Duration::from_secs(15));
    assert!(vanished["path"].as_str().unwrap().ends_with(&file_name(&a[3])), "{vanished}");
    let status = site.status();
    assert_eq!(n_frames_by_target(&status), [("SAT-A".to_string(), 7)], "{status:#}");
    let rejected = status["rejected"].as_array().unwrap();
    assert!(rejected.iter().any(|r| r["reason"].as_str().is_some_and(|t| t.starts_with("vanished"))), "{status:#}");
    let v1 = daemon.wait_event("pass_published", |_| true, Duration::from_secs(60));
    assert!(daemon.named("pass_failed").is_empty(), "{}", daemon.tail());
    assert_eq!(daemon.named("file_vanished").len(), 1, "the renamed file was taken for gone\n{}", daemon.tail());
    let id = v1["pass_id"].as_str().unwrap().to_string();
    let manifest: Value =
        serde_json::from_slice(&fs::read(site.out.join("SAT-A").join(&id).join("v1/manifest.json")).unwrap()).unwrap();
    let paths: Vec<&str> = manifest["inputs"].as_array().unwrap().iter().map(|i| i["path"].as_str().unwrap()).collect();
    assert_eq!(paths.len(), 7, "{paths:?}");
    assert!(paths.iter().any(|p| p.ends_with("renamed.fits")), "{paths:?}");

    // Inputs of the published pass go: it keeps its frames and is not reopened.
    for f in &a[..3] {
        fs::remove_file(site.drop.join(file_name(f))).unwrap();
    }
    std::thread::sleep(Duration::from_secs(6));
    assert_eq!(daemon.named("file_vanished").len(), 1, "{}", daemon.tail());
    let status = site.status();
    assert_eq!(n_frames_by_target(&status), [("SAT-A".to_string(), 7)], "{status:#}");
    assert_eq!(passes(&status)[0]["status"], "done", "{status:#}");
}

/// Intake records a batch's frames and the passes they form in one transaction: a crash right
/// after the first batch finds its frames in their pass already, and the restart reads only the
/// files no batch recorded.
#[test]
fn frames_recorded_before_a_crash_are_in_their_pass_and_not_read_again() {
    let mut site = daemon_site(&[]);
    let a = site.simulate("SAT-A", 1);
    // All eight are there at start; the crash comes after the first intake batch commits.
    for f in &a {
        fs::copy(f, site.drop.join(file_name(f))).unwrap();
    }
    site.n_starts += 1;
    let mut crashing = site.command(&["run"]);
    crashing.env("SATD_CRASH_AT", "frames_recorded");
    let mut daemon = Daemon::spawn(crashing, site.dir.path(), site.n_starts);
    assert!(!daemon.wait_exit(Duration::from_secs(20)).success(), "{}", daemon.tail());
    let recorded = match n_frames_by_target(&site.status())[..] {
        [(ref t, n)] if t == "SAT-A" && n >= 1 => n,
        _ => panic!("the first batch's frames are not in a pass: {:#}", site.status()),
    };
    let daemon = site.start();
    wait_until("the pass, whole", Duration::from_secs(20), || {
        n_frames_by_target(&site.status()) == [("SAT-A".to_string(), 8)]
    });
    let read_again: u64 = daemon.named("ingested").iter().map(|e| e["n_new_frames"].as_u64().unwrap_or(0)).sum();
    assert_eq!(read_again, 8 - recorded, "{}", daemon.tail());
}
