//! Known cameras through the real binary: `satd train --cameras` with a simulated pass's truth
//! keeps the true rotations under `train.poses = "fixed"` (the plain-NeRF control), and a bad
//! cameras file is refused before any work, naming the file and the reason.

mod common;
use common::{satd, simulate_tiny, text};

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
    // Training frames keep the truth exactly: every rotation relative to the first training
    // frame is the truth's, to rounding.
    let read = |p: &std::path::Path| -> serde_json::Value {
        serde_json::from_str(&std::fs::read_to_string(p).unwrap()).unwrap()
    };
    let (learned, truth_json) = (read(&out.join("cameras.json")), read(&truth));
    let matrix = |f: &serde_json::Value| -> [[f64; 3]; 3] {
        let m = &f["rotation_body_to_camera"];
        let mut r = [[0.0; 3]; 3];
        for (i, row) in r.iter_mut().enumerate() {
            for (j, v) in row.iter_mut().enumerate() {
                *v = m[i][j].as_f64().expect("a 3×3 rotation");
            }
        }
        r
    };
    // Angle of A·Bᵀ·(C·Dᵀ)ᵀ: how far relative rotation A·Bᵀ is from C·Dᵀ.
    let relative_angle = |a: [[f64; 3]; 3], b: [[f64; 3]; 3], c: [[f64; 3]; 3], d: [[f64; 3]; 3]| {
        let mul_t = |x: [[f64; 3]; 3], y: [[f64; 3]; 3]| {
            let mut o = [[0.0; 3]; 3];
            for i in 0..3 {
                for j in 0..3 {
                    o[i][j] = (0..3).map(|k| x[i][k] * y[j][k]).sum();
                }
            }
            o
        };
        let e = mul_t(mul_t(a, b), mul_t(c, d));
        (((e[0][0] + e[1][1] + e[2][2] - 1.0) / 2.0).clamp(-1.0, 1.0)).acos().to_degrees()
    };
    let frames_l = learned["frames"].as_array().expect("cameras.json frames");
    let frames_t = truth_json["frames"].as_array().expect("truth.json frames");
    let training: Vec<usize> = (0..frames_l.len()).filter(|&i| frames_l[i]["heldout"] == false).collect();
    let r0 = training[0];
    for &i in &training[1..] {
        let err =
            relative_angle(matrix(&frames_l[i]), matrix(&frames_l[r0]), matrix(&frames_t[i]), matrix(&frames_t[r0]));
        assert!(err < 1e-3, "training frame {i} moved {err}° off its fixed true camera");
    }
    // The held-out frame's pose is fitted against this 150-step field of the 32×32 pass, which
    // puts it well off: 2.34° in the mean over the 8 frames (0.89° with the linear loss, whose
    // 150-step field is a little sharper). An occupancy refresh that culls the field to nothing
    // leaves the fit no gradient to follow, and the mean is then 0.006°: the bound below keeps
    // the fit live as well as bounded.
    assert!(rot > 0.05 && rot < 3.0, "rotation error {rot}° with fixed true cameras");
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
