//! Known cameras through the real binary: `satd train --cameras` with a simulated pass's truth
//! keeps the true rotations under `train.poses = "fixed"` (the plain-NeRF control), and a bad
//! cameras file is refused before any work, naming the file and the reason.

use std::path::Path;

mod common;
use common::{satd, text};

fn simulate_tiny(dir: &Path) -> Vec<String> {
    let sim = dir.join("sim");
    let o = satd(&["simulate", "--preset", "tiny", "--out", sim.to_str().unwrap()]);
    assert!(o.status.success(), "{}", text(&o));
    let mut frames: Vec<String> = std::fs::read_dir(&sim)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|e| e == "fits"))
        .map(|p| p.to_string_lossy().into_owned())
        .collect();
    frames.sort();
    frames
}

#[test]
fn fixed_truth_cameras_give_exact_rotations_and_a_complete_version() {
    let dir = tempfile::tempdir().unwrap();
    let frames = simulate_tiny(dir.path());
    let truth = dir.path().join("sim/truth/truth.json");
    let out = dir.path().join("model");
    let mut args = vec!["--set", "train.poses=\"fixed\"", "--set", "train.max_steps=150", "train"];
    args.extend(frames.iter().map(String::as_str));
    args.extend(["--out", out.to_str().unwrap(), "--cameras", truth.to_str().unwrap()]);
    let o = satd(&args);
    assert!(o.status.success(), "{}", text(&o));
    let metrics: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("report/metrics.json")).unwrap()).unwrap();
    let rot = metrics["rotation_error_deg"].as_f64().expect("rotation error against the truth");
    // Training frames keep the truth exactly; the held-out frame's pose is fitted, so the mean
    // over all frames is small but not zero.
    assert!(rot < 1.0, "rotation error {rot}° with fixed true cameras");
    assert!(out.join("cameras.json").is_file() && out.join("model.safetensors").is_file());
}

#[test]
fn a_bad_cameras_file_is_refused_naming_it() {
    let dir = tempfile::tempdir().unwrap();
    let frames = simulate_tiny(dir.path());
    let bad = dir.path().join("cams.json");
    std::fs::write(&bad, br#"{"frames": [{"name": "frame_000", "rotation_body_to_camera": [[1, 0"#).unwrap();
    let out = dir.path().join("model");
    let mut args = vec!["train"];
    args.extend(frames.iter().map(String::as_str));
    args.extend(["--out", out.to_str().unwrap(), "--cameras", bad.to_str().unwrap()]);
    let o = satd(&args);
    assert_eq!(o.status.code(), Some(3), "{}", text(&o));
    assert!(String::from_utf8_lossy(&o.stderr).contains("cams.json"), "{}", text(&o));
    assert!(!out.exists(), "a refused run left {}", out.display());

    // A valid file that lacks a frame of the pass names the frame.
    std::fs::write(
        &bad,
        br#"{"frames": [{"name": "frame_000", "rotation_body_to_camera": [[1,0,0],[0,1,0],[0,0,1]]}]}"#,
    )
    .unwrap();
    let o = satd(&args);
    assert_eq!(o.status.code(), Some(3), "{}", text(&o));
    assert!(String::from_utf8_lossy(&o.stderr).contains("has no camera for frame"), "{}", text(&o));
}
