//! The command-line contract, exercised through the real binary on temporary directories:
//! validate, inspect, simulate, ingest, status and train-pass, with their exit codes (DESIGN §7).

use std::path::{Path, PathBuf};

mod common;
use common::{satd, text};

fn shipped_config() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("config/satd.toml")
}

#[test]
fn validate_accepts_the_shipped_config() {
    let cfg = shipped_config();
    let o = satd(&["validate", "--config", cfg.to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(0), "{}", text(&o));
    assert!(String::from_utf8_lossy(&o.stdout).contains("ok"));
}

#[test]
fn validate_rejects_unknown_keys_and_ranges_with_line_numbers() {
    let dir = tempfile::tempdir().unwrap();
    let bad_key = dir.path().join("bad_key.toml");
    std::fs::write(&bad_key, "[group]\nmax_gap_s = 60\nquiet_perod_s = 10\n").unwrap();
    let o = satd(&["validate", "--config", bad_key.to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(2), "{}", text(&o));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("quiet_perod_s") && err.contains("line 3"), "{err}");

    let bad_range = dir.path().join("bad_range.toml");
    std::fs::write(&bad_range, "[daemon]\nmax_attempts = 0\n").unwrap();
    let o = satd(&["validate", "--config", bad_range.to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(2), "{}", text(&o));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("daemon.max_attempts") && err.contains("line 2"), "{err}");

    let cfg = shipped_config();
    let o = satd(&["validate", "--config", cfg.to_str().unwrap(), "--set", "group.max_gap_s=0"]);
    assert_eq!(o.status.code(), Some(2), "{}", text(&o));
    assert!(String::from_utf8_lossy(&o.stderr).contains("--set"));
}

#[test]
fn train_pass_fills_only_its_staging_folder_and_refuses_others() {
    let dir = tempfile::tempdir().unwrap();
    let (sim, state, out) = (dir.path().join("sim"), dir.path().join("state"), dir.path().join("out"));
    let o = satd(&["simulate", "--preset", "tiny", "--out", sim.to_str().unwrap(), "--target", "SAT-A"]);
    assert_eq!(o.status.code(), Some(0), "{}", text(&o));
    let cfg = shipped_config();
    let mut common = vec!["--config", cfg.to_str().unwrap(), "--state-dir", state.to_str().unwrap()];
    common.extend(["--output-dir", out.to_str().unwrap()]);
    for s in ["train.max_steps=60", "train.train_resolution=32", "train.grid_resolution=16", "eval.steps=10"] {
        common.extend(["--set", s]);
    }
    let with = |args: &[&str]| {
        let mut all = common.clone();
        all.extend_from_slice(args);
        satd(&all)
    };

    let o = with(&["train-pass", "--pass", "SAT-A-20260101T000000Z"]);
    assert_eq!(o.status.code(), Some(2), "{}", text(&o));
    assert!(String::from_utf8_lossy(&o.stderr).contains("no pass"), "{}", text(&o));

    let o = with(&["ingest", sim.to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(0), "{}", text(&o));
    let o = with(&["status", "--json"]);
    let status: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    let id = status["passes"][0]["id"].as_str().unwrap().to_string();
    // Anywhere but a .staging-* folder of this very pass is refused before any work.
    let elsewhere = dir.path().join("elsewhere");
    let o = with(&["train-pass", "--pass", &id, "--staging", elsewhere.to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(2), "{}", text(&o));
    assert!(String::from_utf8_lossy(&o.stderr).contains(".staging-"), "{}", text(&o));
    assert!(!elsewhere.exists());

    let pass_dir = out.join("SAT-A").join(&id);
    let staging = pass_dir.join(".staging-v1-manual");
    let o = with(&["train-pass", "--pass", &id, "--staging", staging.to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(0), "{}", text(&o));
    let result: serde_json::Value =
        serde_json::from_slice(&std::fs::read(staging.join(".satd-result.json")).unwrap()).unwrap();
    assert_eq!(result["status"], "ready", "{result:#}");
    assert_eq!(result["pass_id"], id.as_str());
    assert_eq!(result["frames_hash"].as_str().map(str::len), Some(64));
    assert_eq!(result["report"]["n_input_frames"], 8, "{result:#}");
    assert!(staging.join("model.safetensors").is_file());
    // Nothing is published: only the staging folder exists in the pass folder.
    let names: Vec<String> =
        std::fs::read_dir(&pass_dir).unwrap().map(|e| e.unwrap().file_name().to_string_lossy().into_owned()).collect();
    assert_eq!(names, [".staging-v1-manual"]);
}

#[test]
fn usage_errors_exit_2() {
    let o = satd(&["simulate"]);
    assert_eq!(o.status.code(), Some(2), "{}", text(&o));
    let o = satd(&["no-such-command"]);
    assert_eq!(o.status.code(), Some(2), "{}", text(&o));
}

#[test]
fn inspect_reports_bad_files_with_exit_3() {
    let dir = tempfile::tempdir().unwrap();
    let junk = dir.path().join("junk.fits");
    std::fs::write(&junk, b"this is not a FITS file at all").unwrap();
    let o = satd(&["inspect", junk.to_str().unwrap(), "--json"]);
    assert_eq!(o.status.code(), Some(3), "{}", text(&o));
    let reports: serde_json::Value = serde_json::from_slice(&o.stdout).expect("inspect --json prints JSON");
    assert_eq!(reports[0]["ok"], false);
    assert!(reports[0]["reason"].as_str().unwrap().len() > 5);
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(stderr.contains("junk.fits"), "{stderr}");
}

#[test]
fn simulate_inspect_ingest_status_two_targets_two_passes() {
    let dir = tempfile::tempdir().unwrap();
    let a = dir.path().join("a");
    let b = dir.path().join("b");
    let state = dir.path().join("state");
    let o = satd(&["simulate", "--preset", "tiny", "--out", a.to_str().unwrap(), "--seed", "3"]);
    assert_eq!(o.status.code(), Some(0), "{}", text(&o));
    let o =
        satd(&["simulate", "--preset", "tiny", "--out", b.to_str().unwrap(), "--seed", "4", "--target", "OTHER-SAT"]);
    assert_eq!(o.status.code(), Some(0), "{}", text(&o));
    assert!(a.join("truth/truth.json").is_file());

    let first = std::fs::read_dir(&a)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|e| e == "fits"))
        .min()
        .expect("simulate wrote FITS frames");
    let o = satd(&["inspect", first.to_str().unwrap(), "--json"]);
    assert_eq!(o.status.code(), Some(0), "{}", text(&o));
    let r: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(r[0]["ok"], true);
    assert_eq!(r[0]["width"], 32);

    let cfg = shipped_config();
    let common = ["--config", cfg.to_str().unwrap(), "--state-dir", state.to_str().unwrap()];
    let mut ingest = common.to_vec();
    ingest.extend(["ingest", a.to_str().unwrap(), b.to_str().unwrap()]);
    let o = satd(&ingest);
    assert_eq!(o.status.code(), Some(0), "{}", text(&o));

    let mut status = common.to_vec();
    status.extend(["status", "--json"]);
    let o = satd(&status);
    assert_eq!(o.status.code(), Some(0), "{}", text(&o));
    let s: serde_json::Value = serde_json::from_slice(&o.stdout).expect("status --json prints JSON");
    let passes = s["passes"].as_array().expect("passes array");
    // truth/ carries the ignore marker: its images are not frames and are not even looked at.
    assert_eq!(s["rejected"].as_array().map(Vec::len), Some(0), "{s}");
    assert_eq!(passes.len(), 2, "{s}");
    for p in passes {
        assert_eq!(p["n_frames"], 8, "{p}");
        for key in ["id", "target", "start", "end", "status", "version"] {
            assert!(p.get(key).is_some(), "status pass lacks {key}: {p}");
        }
    }
    // Ingesting the same folders again changes nothing.
    let o = satd(&ingest);
    assert_eq!(o.status.code(), Some(0), "{}", text(&o));
    let o = satd(&status);
    let s2: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(s2["passes"], s["passes"]);
}

#[test]
fn ser_and_raw_simulations_ingest_into_one_pass_each() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = shipped_config();
    for format in ["ser", "raw"] {
        let out = dir.path().join(format);
        let state = dir.path().join(format!("state-{format}"));
        let o = satd(&["simulate", "--preset", "tiny", "--format", format, "--out", out.to_str().unwrap()]);
        assert_eq!(o.status.code(), Some(0), "{}", text(&o));
        let o = satd(&[
            "--config",
            cfg.to_str().unwrap(),
            "--state-dir",
            state.to_str().unwrap(),
            "ingest",
            out.to_str().unwrap(),
        ]);
        assert_eq!(o.status.code(), Some(0), "{}", text(&o));
        let o = satd(&["--config", cfg.to_str().unwrap(), "--state-dir", state.to_str().unwrap(), "status", "--json"]);
        let s: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
        let passes = s["passes"].as_array().unwrap();
        assert_eq!(passes.len(), 1, "{format}: {s}");
        assert_eq!(passes[0]["n_frames"], 8, "{format}: {s}");
        assert_eq!(passes[0]["target"], "99001", "{format}: {s}");
    }
}
