//! The command-line contract, exercised through the real binary on temporary directories:
//! validate, inspect, simulate, ingest, status, train-pass and eval, with their exit codes.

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
    assert_eq!(s["schema"], 2, "{s}");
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

/// Every frame's `ephemeris` object of an `inspect --json` run, by file name.
fn inspect_ephemeris(args: &[&str]) -> Vec<(String, serde_json::Value)> {
    let o = satd(args);
    assert_eq!(o.status.code(), Some(0), "{}", text(&o));
    let reports: serde_json::Value = serde_json::from_slice(&o.stdout).expect("inspect --json prints JSON");
    reports
        .as_array()
        .expect("one object per file")
        .iter()
        .map(|r| {
            let name = Path::new(r["path"].as_str().unwrap()).file_name().unwrap().to_string_lossy().into_owned();
            (name, r["ephemeris"].clone())
        })
        .collect()
}

/// `satd train` on the tiny simulated pass in `dir` with `max_steps` and `time_budget_s`; returns
/// the output folder.
fn train_tiny_model(dir: &Path, max_steps: u32, time_budget_s: u32) -> PathBuf {
    let frames = common::simulate_tiny(dir);
    let out = dir.join("model");
    let (steps, budget) = (format!("train.max_steps={max_steps}"), format!("train.time_budget_s={time_budget_s}"));
    let mut args = vec!["--set", steps.as_str(), "--set", budget.as_str(), "train"];
    args.extend(frames.iter().map(String::as_str));
    args.extend(["--out", out.to_str().unwrap()]);
    let o = satd(&args);
    assert_eq!(o.status.code(), Some(0), "{}", text(&o));
    out
}

/// With `search_axes = "estimate"` the search's first round tries one axis, the one the frames
/// give, at each size, and no sweep; with "both" (the default) also the four fixed axes at the
/// first size; with "grid" the four fixed axes at each size. The estimate is in the manifest.
#[test]
fn the_searched_axis_comes_from_the_frames_when_asked() {
    // The reference pass (32 frames; the tiny one has too few to search), trained small and short.
    let dir = tempfile::tempdir().unwrap();
    let frames = common::simulate(dir.path(), "reference");
    let first_round = |setting: Option<&str>| {
        let out = dir.path().join(format!("model-{}", setting.unwrap_or("default")));
        let axes = setting.map(|s| format!("train.search_axes=\"{s}\""));
        let sets: Vec<&str> = ["train.max_steps=60", "train.train_resolution=48", "train.grid_resolution=32"]
            .into_iter()
            .chain(axes.as_deref())
            .collect();
        let manifest = train_with(&frames, &sets, &out);
        let metrics = &manifest["metrics"];
        let axis = &metrics["pose_search_axis"];
        let angle = (!axis.is_null()).then(|| num(&axis["angle_deg"]));
        if let Some(angle) = angle {
            assert!((0.0..180.0).contains(&angle), "{axis}");
            assert!(num(&axis["contrast"]) >= 1.0 && num(&axis["frame_pairs"]) >= 1.0, "{axis}");
        }
        let starts: Vec<Vec<f64>> = metrics["pose_search"]
            .as_array()
            .unwrap()
            .iter()
            .filter(|t| t["round"] == 1)
            .map(|t| t["start_deg"].as_array().unwrap().iter().map(num).collect())
            .collect();
        (angle, starts)
    };
    // On an axis at θ: the start is a multiple of (cos θ, sin θ, 0).
    let on_axis = |d: &[f64], theta_deg: f64| {
        let (s, c) = theta_deg.to_radians().sin_cos();
        (d[0] * s - d[1] * c).abs() < 1e-6 && d[2] == 0.0
    };
    let (angle, first) = first_round(Some("estimate"));
    let angle = angle.expect("the estimate in the manifest");
    assert_eq!(first.len(), 4, "three sizes about one axis and no sweep: {first:?}");
    assert!(first[..3].iter().all(|d| on_axis(d, angle)), "{first:?}");
    assert_eq!(first[3], [0.0; 3]);

    let (angle_both, first) = first_round(None);
    assert_eq!(angle_both, Some(angle), "the same frames give the same axis");
    assert_eq!(first.len(), 8, "three sizes about the estimate, four axes at 30°, no sweep: {first:?}");
    // Size by size: the estimate and the four axes at 30°, then the estimate at 15° and 90°.
    let size = |d: &Vec<f64>| d[0].hypot(d[1]);
    assert!(on_axis(&first[0], angle) && (size(&first[0]) - 30.0).abs() < 1e-6, "{first:?}");
    for (d, grid) in first[1..5].iter().zip([0.0, 45.0, 90.0, 135.0]) {
        assert!(on_axis(d, grid) && (size(d) - 30.0).abs() < 1e-6, "{grid}°: {d:?}");
    }
    for (d, deg) in first[5..7].iter().zip([15.0, 90.0]) {
        assert!(on_axis(d, angle) && (size(d) - deg).abs() < 1e-6, "{deg}°: {d:?}");
    }
    assert_eq!(first[7], [0.0; 3]);
    assert_eq!(first_round(Some("both")).1, first, "\"both\" is the default");

    let (angle_grid, first) = first_round(Some("grid"));
    assert_eq!(angle_grid, None, "the grid estimates no axis");
    assert_eq!(first.len(), 13, "four axes at each of three sizes and no sweep: {first:?}");
    for (k, d) in first[..12].iter().enumerate() {
        let size = [30.0, 15.0, 90.0][k / 4];
        let grid = [0.0, 45.0, 90.0, 135.0][k % 4];
        assert!(on_axis(d, grid) && (d[0].hypot(d[1]) - size).abs() < 1e-6, "{size}° about {grid}°: {d:?}");
    }
}

/// The search and the model do not depend on the thread count: the CPU merges ray chunks and grid
/// slabs in a fixed order, so one thread and two give the same trials, bit for bit, and the same
/// cameras.
#[test]
fn one_thread_and_two_give_the_same_search_and_model() {
    let dir = tempfile::tempdir().unwrap();
    let frames = common::simulate(dir.path(), "reference");
    let train = |threads: u32| {
        let out = dir.path().join(format!("model-{threads}"));
        let threads = format!("train.threads={threads}");
        let sets = ["train.max_steps=60", "train.train_resolution=48", "train.grid_resolution=32", threads.as_str()];
        let manifest = train_with(&frames, &sets, &out);
        let trials: Vec<(u64, Vec<f64>, f64, Vec<f64>)> = manifest["metrics"]["pose_search"]
            .as_array()
            .unwrap()
            .iter()
            .map(|t| {
                let v = |key: &str| t[key].as_array().unwrap().iter().map(num).collect::<Vec<f64>>();
                (t["round"].as_u64().unwrap(), v("start_deg"), num(&t["probe_psnr"]), v("learned_deg"))
            })
            .collect();
        let cameras = std::fs::read_to_string(out.join("cameras.json")).unwrap();
        (trials, cameras)
    };
    let (one, cameras_one) = train(1);
    let (two, cameras_two) = train(2);
    assert!(one.len() >= 10, "8 first-round trials and 2-3 finals: {one:?}");
    assert_eq!(two, one);
    assert_eq!(cameras_two, cameras_one);
}

/// A search trial whose pace says it would end past the search's share of the budget is cut
/// after its first steps, and with no trial finished the run starts from the first candidate,
/// the frames' own axis at 30°, rather than from no sweep: the real run gets the budget.
#[test]
fn a_trial_that_cannot_finish_in_the_share_is_cut_and_the_run_starts_from_the_estimate() {
    let dir = tempfile::tempdir().unwrap();
    let frames = common::simulate(dir.path(), "reference");
    let out = dir.path().join("model");
    // Trials of 100 000 steps: minutes each, against a share of 3 s.
    let sets = [
        "train.max_steps=400000",
        "train.sweep_search_steps=100000",
        "train.time_budget_s=6",
        "train.train_resolution=48",
        "train.grid_resolution=32",
    ];
    let manifest = train_with(&frames, &sets, &out);
    let metrics = &manifest["metrics"];
    let trials = metrics["pose_search"].as_array().unwrap();
    assert_eq!(trials.len(), 1, "the cut trial ends the search: {trials:?}");
    assert!(trials[0]["probe_psnr"].is_null(), "a cut trial is not scored: {:?}", trials[0]);
    assert!(num(&trials[0]["steps"]) <= 25.0, "cut after its first steps: {:?}", trials[0]);
    assert!(num(&trials[0]["ended_s"]) < 3.0, "cut before the share ended: {:?}", trials[0]);
    assert_eq!(metrics["stop_reason"], "time_budget", "{metrics}");
    assert!(num(&metrics["train_wall_s"]) < 8.0, "{metrics}");
    assert!(num(&metrics["train_steps"]) > 50.0, "the real run got the budget: {metrics}");
    // The run started from the estimate's axis at 30°; its warm-up keeps the rotations frozen
    // for the first half, and the budget ends it before it can move far.
    let angle = num(&metrics["pose_search_axis"]["angle_deg"]);
    let bytes = std::fs::read(out.join("model.safetensors")).unwrap();
    let (model, _) = satd::train::Model::from_safetensors_bytes(&bytes).unwrap();
    let [x, y, _] = model.cameras.sweep.map(f64::to_degrees);
    let size = x.hypot(y);
    let off = ((y.atan2(x).to_degrees() - angle).rem_euclid(180.0) + 90.0).rem_euclid(180.0) - 90.0;
    assert!((size - 30.0).abs() < 3.0 && off.abs() < 5.0, "sweep {x:.2}, {y:.2} against the estimate's {angle:.1}°");
}

/// `satd --set SET... train FRAMES --out OUT`, which must succeed; returns its manifest.
fn train_with(frames: &[String], sets: &[&str], out: &Path) -> serde_json::Value {
    let mut args = vec![];
    for set in sets {
        args.extend(["--set", set]);
    }
    args.push("train");
    args.extend(frames.iter().map(String::as_str));
    args.extend(["--out", out.to_str().unwrap()]);
    let o = satd(&args);
    assert_eq!(o.status.code(), Some(0), "{}", text(&o));
    serde_json::from_str(&std::fs::read_to_string(out.join("manifest.json")).unwrap()).unwrap()
}

fn num(v: &serde_json::Value) -> f64 {
    v.as_f64().unwrap_or_else(|| panic!("not a number: {v}"))
}

/// A pass whose frames carry a plate scale (PIXSCALE) and an ephemeris (TLE + site) gets its
/// mesh in metres: the point cloud's diameter matches the simulated object's 5.2 m span, which
/// box units (the box spans 2) could not.
#[test]
fn a_pass_with_a_plate_scale_and_an_ephemeris_gets_its_mesh_in_metres() {
    let dir = tempfile::tempdir().unwrap();
    let sim = dir.path().join("ovh");
    let o = satd(&["simulate", "--preset", "overhead", "--out", sim.to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(0), "{}", text(&o));
    let truth: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(sim.join("truth/truth.json")).unwrap()).unwrap();
    let span_m = num(&truth["object_size_m"]);
    let mut files: Vec<String> = std::fs::read_dir(&sim)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|e| e == "fits"))
        .map(|p| p.to_string_lossy().into_owned())
        .collect();
    files.sort();
    let out = dir.path().join("model");
    let sets = [
        "train.max_steps=400",
        "train.time_budget_s=60",
        "train.train_resolution=64",
        "train.grid_resolution=48",
        "train.rays_per_step=1024",
    ];
    train_with(&files, &sets, &out);
    let info: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("mesh/mesh.json")).unwrap()).unwrap();
    assert_eq!(info["unit"], "metre", "{info}");
    let metres_per_box = num(&info["metres_per_box_unit"]);
    // points.ply: binary little-endian vertices of x, y, z (float), r, g, b (uchar), radiance (float).
    let ply = std::fs::read(out.join("mesh/points.ply")).unwrap();
    let body = ply.windows(11).position(|w| w == b"end_header\n").unwrap() + 11;
    let points: Vec<[f32; 3]> = ply[body..]
        .chunks_exact(19)
        .map(|v| {
            let f = |k: usize| f32::from_le_bytes(v[4 * k..4 * k + 4].try_into().unwrap());
            [f(0), f(1), f(2)]
        })
        .collect();
    assert_eq!(points.len() as f64, num(&info["n_points"]));
    let diameter = points
        .iter()
        .flat_map(|a| points.iter().map(move |b| (0..3).map(|k| (a[k] - b[k]).powi(2)).sum::<f32>()))
        .fold(0.0f32, f32::max)
        .sqrt() as f64;
    assert!(
        (diameter / span_m - 1.0).abs() < 0.25,
        "point cloud diameter {diameter:.2} m against the object's {span_m} m ({metres_per_box:.3} m per box unit)"
    );
}

#[test]
fn inspect_json_gives_the_overhead_pass_geometry_that_pass_ephemeris_computes() {
    use satd::ephemeris::{pass_ephemeris, EphemerisConfig};
    let dir = tempfile::tempdir().unwrap();
    let sim = dir.path().join("ovh");
    let o = satd(&["simulate", "--preset", "overhead", "--out", sim.to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(0), "{}", text(&o));
    let mut files: Vec<PathBuf> = std::fs::read_dir(&sim)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|e| e == "fits"))
        .collect();
    files.sort();
    assert_eq!(files.len(), 32);

    // The reference: the library's own chain on the frames' headers, the default geometry (the
    // shipped config leaves [ephemeris] at its defaults).
    let metas: Vec<_> = files
        .iter()
        .map(|f| satd::ingest::read_frames(f, &satd::ingest::ReaderConfig::default()).unwrap().remove(0).meta)
        .collect();
    let want = pass_ephemeris(&metas, None, &EphemerisConfig::default()).unwrap();

    let mut args = vec!["inspect", "--json"];
    args.extend(files.iter().map(|f| f.to_str().unwrap()));
    let got = inspect_ephemeris(&args);
    assert_eq!(got.len(), 32);
    let (mut min_range, mut max_range) = (f64::INFINITY, f64::NEG_INFINITY);
    for ((name, e), v) in got.iter().zip(&want.views) {
        assert_eq!(e["available"], true, "{name}: {e:#}");
        assert_eq!(e["reason_code"], serde_json::Value::Null, "{name}");
        assert_eq!((e["tle"]["norad_id"].as_u64(), e["tle"]["source"].as_str()), (Some(99001), Some("TLE1/TLE2")));
        assert_eq!(e["tle"]["epoch"].as_str(), Some(want.tle.epoch.to_iso().as_str()));
        assert!(
            (num(&e["site"]["lat_deg"]) - 20.7083).abs() < 1e-9 && (num(&e["site"]["height_m"]) - 3058.0).abs() < 1e-6
        );
        // The 32 files are one pass, as the catalog would group them.
        let pass = &e["pass"];
        assert_eq!((pass["id"].as_str(), pass["n_frames"].as_u64()), (Some("99001-20260314T051800Z"), Some(32)));
        assert!((num(&pass["aspect_sweep_deg"]) - want.aspect_sweep_deg).abs() < 1e-9 && want.aspect_sweep_deg > 100.0);
        let f = &e["frames"][0];
        assert_eq!(f["time"].as_str(), Some(v.time.to_iso().as_str()), "{name}");
        for (key, value) in [
            ("aspect_angle_deg", v.aspect_angle_deg),
            ("phase_angle_deg", v.phase_angle_deg),
            ("range_km", v.range_km),
            ("elevation_deg", v.elevation_deg),
            ("tle_age_days", v.tle_age_days),
        ] {
            assert!((num(&f[key]) - value).abs() < 1e-9, "{name}: {key} {} vs {value}", f[key]);
        }
        // The TLE epoch is 05:00 UTC, the pass 05:18–05:22: 0.0125–0.0154 days.
        assert!((0.0125..0.0155).contains(&num(&f["tle_age_days"])), "{name}: {f}");
        assert!(num(&f["elevation_deg"]) > 26.9 && f["sunlit"] == true, "{name}: {f}");
        min_range = min_range.min(num(&f["range_km"]));
        max_range = max_range.max(num(&f["range_km"]));
    }
    // 1078 km at 27° elevation at both ends, 566 km near culmination (python-sgp4 + astropy).
    assert!((566.0..567.0).contains(&min_range) && (1077.0..1078.5).contains(&max_range), "{min_range}..{max_range}");

    // One frame alone: the same numbers (nadir attitude is per frame), a pass of one frame.
    let single = inspect_ephemeris(&["inspect", "--json", files[7].to_str().unwrap()]);
    let e = &single[0].1;
    assert_eq!((e["pass"]["n_frames"].as_u64(), num(&e["pass"]["aspect_sweep_deg"])), (Some(1), 0.0));
    assert!((num(&e["frames"][0]["aspect_angle_deg"]) - want.views[7].aspect_angle_deg).abs() < 1e-9);
    let human = satd(&["inspect", files[7].to_str().unwrap()]);
    let human = String::from_utf8_lossy(&human.stdout);
    let line = format!("aspect {:.2}° ", want.views[7].aspect_angle_deg);
    assert!(human.contains(&line) && human.contains("NORAD 99001 from TLE1/TLE2"), "{human}");

    // A TLE older than the configured limit: the reason, never a failed inspect.
    let cfg = shipped_config();
    let stale = inspect_ephemeris(&[
        "--config",
        cfg.to_str().unwrap(),
        "--set",
        "ephemeris.max_tle_age_days=0.01",
        "inspect",
        "--json",
        files[0].to_str().unwrap(),
    ]);
    let e = &stale[0].1;
    assert_eq!((e["available"].as_bool(), e["reason_code"].as_str()), (Some(false), Some("stale_tle")), "{e:#}");
    assert!(e["reason"].as_str().unwrap().contains("0.0 days from frame time"), "{e:#}");
    assert_eq!(e["frames"].as_array().map(Vec::len), Some(0));
}

/// A one-frame uint16 FITS file with these header cards (values as strings).
fn fits_with(path: &Path, cards: &[(&str, &str)]) {
    use satd::ingest::{HeaderCard, HeaderValue};
    let cards: Vec<HeaderCard> =
        cards.iter().map(|(k, v)| HeaderCard::new(*k, HeaderValue::Str(v.to_string()))).collect();
    satd::ingest::fits::write_u16(path, 4, 3, &[1000; 12], &cards, None).unwrap();
}

#[test]
fn inspect_names_why_there_is_no_geometry_and_uses_the_tle_catalog() {
    let [l1, l2] = satd::sim::presets::OVERHEAD_TLE;
    let dir = tempfile::tempdir().unwrap();
    let time = ("DATE-OBS", "2026-03-14T05:20:00.000");
    let site = [("SITELAT", "20.7083"), ("SITELONG", "-156.2571"), ("SITEELEV", "3058")];
    let (no_tle, no_site, no_time) =
        (dir.path().join("no_tle.fits"), dir.path().join("no_site.fits"), dir.path().join("no_time.fits"));
    fits_with(&no_tle, &[time, ("NORAD_ID", "99001"), site[0], site[1], site[2]]);
    fits_with(&no_site, &[time, ("OBJECT", "B"), ("TLE1", l1), ("TLE2", l2)]);
    fits_with(&no_time, &[("OBJECT", "C"), ("TLE1", l1), ("TLE2", l2), site[0], site[1]]);
    let paths = [&no_tle, &no_site, &no_time].map(|p| p.to_str().unwrap().to_string());
    let mut args = vec!["inspect", "--json"];
    args.extend(paths.iter().map(String::as_str));
    let got = inspect_ephemeris(&args);
    let codes: Vec<Option<&str>> = got.iter().map(|(_, e)| e["reason_code"].as_str()).collect();
    assert_eq!(codes, [Some("no_tle"), Some("no_site"), Some("no_time")], "{got:#?}");
    assert!(got.iter().all(|(_, e)| e["available"] == false && e["reason"].as_str().is_some_and(|r| r.len() > 10)));
    assert!(got[2].1["reason"].as_str().unwrap().contains("no_time.fits"));

    // The configured catalog supplies the orbit of a frame that names only its NORAD id ...
    let catalog = dir.path().join("catalog.tle");
    std::fs::write(&catalog, format!("0 SATD-SIM-1\n{l1}\n{l2}\n")).unwrap();
    let config = dir.path().join("satd.toml");
    std::fs::write(&config, format!("[ephemeris]\ntle_catalog = {:?}\n", catalog.to_str().unwrap())).unwrap();
    let got = inspect_ephemeris(&["--config", config.to_str().unwrap(), "inspect", "--json", &paths[0]]);
    let e = &got[0].1;
    assert_eq!((e["available"].as_bool(), e["tle"]["source"].as_str()), (Some(true), Some("catalog")), "{e:#}");
    assert_eq!(e["tle"]["name"].as_str(), Some("SATD-SIM-1"));
    // 05:20:00 is near culmination: 78° high, about 570 km away.
    let f = &e["frames"][0];
    assert!(num(&f["elevation_deg"]) > 77.0 && (566.0..580.0).contains(&num(&f["range_km"])), "{f}");

    // ... and an unreadable one is named as the reason.
    std::fs::remove_file(&catalog).unwrap();
    let got = inspect_ephemeris(&["--config", config.to_str().unwrap(), "inspect", "--json", &paths[0]]);
    let e = &got[0].1;
    assert_eq!(e["reason_code"].as_str(), Some("catalog_unreadable"), "{e:#}");
    assert!(e["reason"].as_str().unwrap().contains("catalog.tle"), "{e:#}");
}

/// `satd eval` on a frame exactly as it landed (FITS) goes through the model's recorded
/// preprocessing: it lands on exactly the crop its twin had in training (the registration offset
/// of the pass at its time included), and is scored under the documented convention. Preprocessed
/// frames are still accepted. A mask of the wrong size is bad input naming the file (exit 3), and
/// nothing is written.
#[test]
fn eval_scores_raw_frames_through_the_models_preprocessing() {
    let dir = tempfile::tempdir().unwrap();
    let (sim, model_dir) = (dir.path().join("sim"), dir.path().join("model"));
    let o = satd(&["simulate", "--preset", "tiny", "--out", sim.to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(0), "{}", text(&o));
    let mut frames: Vec<PathBuf> = std::fs::read_dir(&sim)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|x| x == "fits"))
        .collect();
    frames.sort();
    let mut args = vec!["train".to_string()];
    args.extend(frames.iter().map(|p| p.display().to_string()));
    args.extend(["--out".into(), model_dir.display().to_string()]);
    for s in ["train.max_steps=60", "train.train_resolution=32", "train.grid_resolution=16", "eval.steps=10"] {
        args.extend(["--set".into(), s.into()]);
    }
    let o = satd(&args.iter().map(String::as_str).collect::<Vec<_>>());
    assert_eq!(o.status.code(), Some(0), "{}", text(&o));
    let model = model_dir.join("model.safetensors");
    let manifest: serde_json::Value =
        serde_json::from_slice(&std::fs::read(model_dir.join("manifest.json")).unwrap()).unwrap();
    let eval = |input: &Path, mode: &str, out: &Path| {
        let o = satd(&[
            "eval",
            model.to_str().unwrap(),
            input.to_str().unwrap(),
            "--input",
            mode,
            "--out",
            out.to_str().unwrap(),
        ]);
        assert_eq!(o.status.code(), Some(0), "{}", text(&o));
        let m: serde_json::Value = serde_json::from_slice(&std::fs::read(out.join("metrics.json")).unwrap()).unwrap();
        m
    };
    for k in [1usize, 3, 5] {
        let raw = &frames[k];
        let from_raw = eval(raw, "auto", &dir.path().join(format!("eval_raw_{k}")));
        let f = &from_raw["frames"][0];
        assert_eq!(f["preprocessed_here"], true, "{from_raw:#}");
        let trained = manifest["decisions"]
            .as_array()
            .unwrap()
            .iter()
            .find(|d| d["frame_idx"] == k && d["step"] == "crop_center_resize")
            .unwrap_or_else(|| panic!("frame {k}'s crop decision in {manifest:#}"));
        let number = |name: &str| {
            trained["numbers"].as_array().unwrap().iter().find(|p| p[0] == name).unwrap()[1].as_f64().unwrap()
        };
        for (key, name) in [("x0", "x0"), ("y0", "y0"), ("scale", "scale")] {
            let (got, want) = (f["crop"][key].as_f64().unwrap(), number(name));
            assert!((got - want).abs() < 1e-9, "frame {k} {key}: eval {got} against training {want}");
        }
        assert!(from_raw["mean_psnr"].as_f64().unwrap().is_finite());
        assert!(from_raw["metric_convention"].as_str().unwrap().contains("max - min"), "{from_raw:#}");
    }
    let stem = frames[3].file_stem().unwrap().to_string_lossy().into_owned();
    let png = model_dir.join("frames").join(format!("{stem}.png"));
    let from_png = eval(&png, "preprocessed", &dir.path().join("eval_png"));
    assert_eq!(from_png["frames"][0]["preprocessed_here"], false, "{from_png:#}");

    let bad_mask = dir.path().join("mask.png");
    image::GrayImage::from_raw(3, 2, vec![1, 1, 1, 0, 0, 0]).unwrap().save(&bad_mask).unwrap();
    let out = dir.path().join("eval_bad");
    let o = satd(&[
        "eval",
        model.to_str().unwrap(),
        frames[3].to_str().unwrap(),
        "--mask",
        bad_mask.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(3), "{}", text(&o));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("mask.png"), "the error names the mask: {err}");
    assert!(!out.join("metrics.json").exists(), "nothing is written for bad input");

    // A bad frame after a good one: every frame is read before any is fitted, so the good one
    // leaves no render behind either.
    let truncated = dir.path().join("truncated.fits");
    std::fs::write(&truncated, &std::fs::read(&frames[1]).unwrap()[..2880]).unwrap();
    let out = dir.path().join("eval_truncated");
    let o = satd(&[
        "eval",
        model.to_str().unwrap(),
        frames[3].to_str().unwrap(),
        truncated.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(3), "{}", text(&o));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("truncated.fits"), "the error names the file: {err}");
    assert!(!out.exists(), "nothing is written when one frame is bad");
}

/// Outside an installation (no --config, no $SATD_CONFIG, no file at the default places) every
/// command runs on the built-in defaults and says so on stderr, rather than failing.
#[test]
fn commands_run_on_built_in_defaults_outside_an_installation() {
    if Path::new("/etc/satd/satd.toml").exists() {
        eprintln!("SKIPPED: /etc/satd/satd.toml exists, so this machine is an installation");
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let pass = dir.path().join("pass");
    assert!(satd(&["simulate", "--preset", "tiny", "--out", pass.to_str().unwrap()]).status.success());
    let frame = pass.join("frame_000.fits");
    let state = dir.path().join("state");
    let run = |args: &[&str]| {
        std::process::Command::new(common::satd_bin())
            .args(["--state-dir", state.to_str().unwrap()])
            .args(args)
            .env_remove("SATD_CONFIG")
            .current_dir(dir.path())
            .output()
            .unwrap()
    };
    // A read-only command on a state directory that holds no catalog fails, creating nothing.
    let o = run(&["status"]);
    assert_eq!(o.status.code(), Some(1), "{}", text(&o));
    assert!(String::from_utf8_lossy(&o.stderr).contains("no catalog here"), "{}", text(&o));
    assert!(!state.exists(), "status created {}", state.display());
    for args in [vec!["ingest", frame.to_str().unwrap()], vec!["status"], vec!["inspect", frame.to_str().unwrap()]] {
        let o = run(&args);
        assert_eq!(o.status.code(), Some(0), "{args:?}: {}", text(&o));
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(err.contains("using the built-in defaults"), "{args:?} says where its settings came from: {err}");
    }
    assert!(state.join("catalog.sqlite").is_file());
    // A file that was asked for must exist.
    let o = run(&["--config", "missing.toml", "status"]);
    assert_eq!(o.status.code(), Some(2), "{}", text(&o));
    assert!(String::from_utf8_lossy(&o.stderr).contains("missing.toml"));
}

/// `satd ingest` of a FIFO, or of a link to a device, returns at once with a warning naming the
/// path, instead of reading forever.
#[test]
fn ingest_skips_fifos_and_devices_instead_of_hanging() {
    let dir = tempfile::tempdir().unwrap();
    let fifo = dir.path().join("a.fits");
    assert!(std::process::Command::new("mkfifo").arg(&fifo).status().unwrap().success());
    let zero = dir.path().join("z.fits");
    std::os::unix::fs::symlink("/dev/zero", &zero).unwrap();
    let state = dir.path().join("state");
    let mut child = std::process::Command::new(common::satd_bin())
        .args(["--state-dir", state.to_str().unwrap(), "ingest", fifo.to_str().unwrap(), zero.to_str().unwrap()])
        .env_remove("SATD_CONFIG")
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    common::exit_within(&mut child, std::time::Duration::from_secs(20), "satd ingest of a FIFO and /dev/zero");
    let o = child.wait_with_output().unwrap();
    assert_eq!(o.status.code(), Some(0), "{}", text(&o));
    let err = String::from_utf8_lossy(&o.stderr);
    for p in [&fifo, &zero] {
        let line = err.lines().find(|l| l.contains(p.to_str().unwrap())).unwrap_or_else(|| panic!("{err}"));
        assert!(line.contains("not a regular file"), "{line}");
    }
    assert!(String::from_utf8_lossy(&o.stdout).contains("0 files seen"), "{}", text(&o));
}

#[test]
fn frames_with_impossible_times_are_rejected_with_their_reason_and_every_other_pass_forms() {
    let dir = tempfile::tempdir().unwrap();
    let good = dir.path().join("good");
    let bad = dir.path().join("bad");
    let state = dir.path().join("state");
    let o = satd(&["simulate", "--preset", "tiny", "--out", good.to_str().unwrap(), "--seed", "3"]);
    assert_eq!(o.status.code(), Some(0), "{}", text(&o));
    std::fs::create_dir(&bad).unwrap();
    // A leap second that rolls the last second of 9999 into year 10000, a TAI time that the
    // 32 s shift moves into year 0, a year 0, and the last representable second (which is fine).
    fits_with(&bad.join("leap.fits"), &[("OBJECT", "BAD-SAT"), ("DATE-OBS", "9999-12-31T23:59:60.5")]);
    fits_with(&bad.join("tai.fits"), &[("OBJECT", "BAD-SAT"), ("DATE-OBS", "0001-01-01T00:00:05"), ("TIMESYS", "TAI")]);
    fits_with(&bad.join("year0.fits"), &[("OBJECT", "BAD-SAT"), ("DATE-OBS", "0000-06-01T00:00:00")]);
    fits_with(&bad.join("last.fits"), &[("OBJECT", "LATE-SAT"), ("DATE-OBS", "9999-12-31T23:59:59")]);

    let cfg = shipped_config();
    let common = ["--config", cfg.to_str().unwrap(), "--state-dir", state.to_str().unwrap()];
    // The bad frames land first: the pass that arrives after them must still form.
    for folder in [&bad, &good] {
        let mut ingest = common.to_vec();
        ingest.extend(["ingest", folder.to_str().unwrap()]);
        let o = satd(&ingest);
        assert_eq!(o.status.code(), Some(0), "{}", text(&o));
    }
    let mut status = common.to_vec();
    status.extend(["status", "--json"]);
    let o = satd(&status);
    assert_eq!(o.status.code(), Some(0), "{}", text(&o));
    let s: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    let passes = s["passes"].as_array().expect("passes array");
    let good_pass = passes.iter().find(|p| p["target"] != "LATE-SAT").expect("the good pass formed");
    assert_eq!(good_pass["n_frames"], 8, "{s:#}");
    let late = passes.iter().find(|p| p["target"] == "LATE-SAT").expect("the last second of 9999 is a time");
    assert_eq!(late["id"], "LATE-SAT-99991231T235959Z");
    let reason_of = |name: &str| {
        s["rejected"]
            .as_array()
            .unwrap()
            .iter()
            .find(|r| r["path"].as_str().is_some_and(|p| p.ends_with(name)))
            .and_then(|r| r["reason"].as_str().map(str::to_string))
            .unwrap_or_else(|| panic!("{name} not rejected: {s:#}"))
    };
    for (name, why) in [
        ("leap.fits", "'9999-12-31T23:59:60.5' lies outside the years 0001-9999"),
        ("tai.fits", "DATE-OBS = 0001-01-01T00:00:05.000000Z in TAI falls before UTC year 0001"),
        ("year0.fits", "'0000-06-01T00:00:00' lies outside the years 0001-9999"),
    ] {
        let reason = reason_of(name);
        assert!(reason.starts_with("no usable observation time in the header: "), "{name}: {reason}");
        assert!(reason.contains(why), "{name}: {reason}");
    }
    assert_eq!(passes.len(), 2, "{s:#}");
}

#[test]
fn unicode_targets_that_once_collided_file_two_readable_passes() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = shipped_config();
    let state = dir.path().join("state");
    for (k, target) in ["Космос-2553", "Союз-2553"].iter().enumerate() {
        let out = dir.path().join(format!("raw-{k}"));
        let o = satd(&[
            "simulate",
            "--preset",
            "tiny",
            "--format",
            "raw",
            "--seed",
            &k.to_string(),
            "--target",
            target,
            "--out",
            out.to_str().unwrap(),
        ]);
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
    }
    let o = satd(&["--config", cfg.to_str().unwrap(), "--state-dir", state.to_str().unwrap(), "status", "--json"]);
    let s: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    let mut targets: Vec<&str> =
        s["passes"].as_array().unwrap().iter().map(|p| p["target"].as_str().unwrap()).collect();
    targets.sort();
    // Tags: hashlib.sha256(name.encode()).hexdigest()[:8].
    assert_eq!(targets, ["Kosmos-2553-68944a59", "Soyuz-2553-fd296391"], "{s:#}");
}

#[test]
fn cameras_and_transforms_carry_each_frames_time_and_own_focal() {
    let dir = tempfile::tempdir().unwrap();
    let out = train_tiny_model(dir.path(), 60, 20);
    let read = |name: &str| -> serde_json::Value {
        serde_json::from_str(&std::fs::read_to_string(out.join(name)).unwrap()).unwrap()
    };
    let cameras = read("cameras.json");
    let transforms = read("transforms.json");
    let cams = cameras["frames"].as_array().unwrap();
    // The tiny preset starts at 2026-03-14T02:10:00 UTC, one frame every 2 s: MJD 61113 + 7800/86400
    // (astropy: Time("2026-03-14T02:10:00", scale="utc").mjd = 61113.09027777778).
    assert_eq!(cams[0]["utc"], "2026-03-14T02:10:00.000000Z", "{}", cams[0]);
    assert!((num(&cams[0]["mjd"]) - 61_113.090_277_777_78).abs() < 1e-9, "{}", cams[0]);
    assert!((num(&cams[1]["mjd"]) - num(&cams[0]["mjd"]) - 2.0 / 86400.0).abs() < 1e-9);
    let tf = transforms["frames"].as_array().unwrap();
    assert_eq!(tf.len(), cams.len());
    for (t, c) in tf.iter().zip(cams) {
        assert_eq!(t["utc"], c["utc"]);
        let name = c["name"].as_str().unwrap();
        assert_eq!(t["file_path"], format!("frames_srgb8/{name}.png"));
        // Orthographic: the focal of the pinhole limit is proportional to the frame's magnification.
        let ratio = num(&t["fl_x"]) / num(&tf[0]["fl_x"]);
        let scale = |c: &serde_json::Value| num(&c["camera"]["Orthographic"]["log_scale"]).exp();
        assert!((ratio - scale(c) / scale(&cams[0])).abs() < 1e-9, "{t} vs {c}");
        // The 8-bit frame nerfstudio reads is the sRGB encoding of the 16-bit linear one.
        let linear = image::open(out.join(format!("frames/{name}.png"))).unwrap().into_luma16();
        let srgb = image::open(out.join(format!("frames_srgb8/{name}.png"))).unwrap();
        assert_eq!(srgb.color(), image::ColorType::L8, "{name}: nerfstudio needs 8 bits");
        let srgb = srgb.into_luma8();
        assert_eq!((t["w"].as_u64(), t["h"].as_u64()), (Some(srgb.width() as u64), Some(srgb.height() as u64)));
        for (l, e) in linear.pixels().zip(srgb.pixels()) {
            let v = l.0[0] as f64 / 65535.0;
            let want = if v <= 0.0031308 { 12.92 * v } else { 1.055 * v.powf(1.0 / 2.4) - 0.055 } * 255.0;
            // Half a level of rounding, plus the 16-bit file's own rounding through the steepest
            // part of the curve (12.92 × 255 / 65535 / 2 = 0.025 levels).
            assert!((e.0[0] as f64 - want).abs() <= 0.526, "{name}: {} for {want}", e.0[0]);
        }
    }
    // A file-level focal would override every frame's in nerfstudio's loader.
    for key in ["fl_x", "fl_y", "cx", "cy", "w", "h"] {
        assert!(transforms.get(key).is_none(), "file-level {key} in transforms.json");
    }

    // Depth: background is Z = +inf with A = 0, the object finite, and the header says so.
    use exr::prelude::*;
    let image = read_all_flat_layers_from_file(out.join("depth/view_000.exr")).unwrap();
    let layer = &image.layer_data[0];
    let channel = |name: &str| -> Vec<f32> {
        let ch = layer.channel_data.list.iter().find(|c| c.name.to_string() == name).unwrap();
        match &ch.sample_data {
            FlatSamples::F32(v) => v.clone(),
            other => panic!("{name}: {other:?}"),
        }
    };
    let (z, a) = (channel("Z"), channel("A"));
    let background = a.iter().filter(|&&x| x == 0.0).count();
    assert!(background > 0 && background < a.len(), "{background} of {} background pixels", a.len());
    for (zi, ai) in z.iter().zip(&a) {
        assert_eq!(*ai == 0.0, *zi == f32::INFINITY, "A {ai} with Z {zi}");
        assert!(zi.is_finite() || *zi == f32::INFINITY, "Z {zi}");
    }
    let attr = |key: &str| match layer.attributes.other.get(&Text::from(key)) {
        Some(AttributeValue::Text(t)) => t.to_string(),
        other => panic!("{key}: {other:?}"),
    };
    assert!(attr("satdDepthUnits").starts_with("box units"));
    assert!(attr("satdDepthConvention").starts_with("orthographic"));
    assert!(attr("satdBackground").contains("+inf"));
}

#[test]
fn a_version_carries_a_mesh_a_light_curve_and_fits_products_with_times_and_provenance() {
    use sha2::Digest;
    let dir = tempfile::tempdir().unwrap();
    let out = train_tiny_model(dir.path(), 150, 30);
    let cameras: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("cameras.json")).unwrap()).unwrap();
    let cams = cameras["frames"].as_array().unwrap();

    // Light curve: a row per frame with its time and learned gain, a prediction near the
    // measurement for the trained frames (the model fitted them), and the novel views' curve.
    let csv = std::fs::read_to_string(out.join("report/lightcurve.csv")).unwrap();
    let rows: Vec<Vec<&str>> =
        csv.lines().filter(|l| !l.starts_with('#')).skip(1).map(|l| l.split(',').collect()).collect();
    assert_eq!(rows.len(), cams.len(), "{csv}");
    for (r, c) in rows.iter().zip(cams) {
        assert_eq!(r[3], c["utc"].as_str().unwrap());
        let gain: f64 = r[7].parse().unwrap();
        assert!((gain - num(&c["log_gain"]).exp()).abs() < 1e-5, "{r:?} vs {c}");
        let (measured, model): (f64, f64) = (r[5].parse().unwrap(), r[6].parse().unwrap());
        assert!(measured > 0.0, "{r:?}");
        if r[2] == "false" {
            assert!((model / measured - 1.0).abs() < 0.25, "trained frame's flux off: {r:?}");
        }
    }
    let novel = std::fs::read_to_string(out.join("report/lightcurve_novel.csv")).unwrap();
    let mjds: Vec<f64> = novel.lines().skip(2).map(|l| l.split(',').nth(3).unwrap().parse().unwrap()).collect();
    assert_eq!(mjds.len(), 24, "one row per novel view: {novel}");
    assert!(mjds.windows(2).all(|w| w[1] > w[0]), "novel views' times increase: {novel}");
    assert!(out.join("report/lightcurve.png").is_file());

    // FITS products: the view and its depth with the view's time, the pass, and the model's hash.
    let sha: String = sha2::Sha256::digest(std::fs::read(out.join("model.safetensors")).unwrap())
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect();
    let cfg = satd::ingest::ReaderConfig::default();
    for rel in ["views/view_000.fits", "depth/view_000.fits"] {
        let f = &satd::ingest::read_frames(&out.join(rel), &cfg).unwrap()[0];
        let card = |k: &str| f.meta.header.iter().find(|(key, _)| key == k).map(|(_, v)| v.trim().to_string());
        assert_eq!(format!("{}{}", card("MODSHA1").unwrap(), card("MODSHA2").unwrap()), sha, "{rel}");
        assert_eq!(card("PASSID").as_deref(), Some("99001-20260314T021000Z"), "{rel}");
        assert_eq!(card("TIMESYS").as_deref(), Some("UTC"), "{rel}");
        // The first view lies a quarter of the pass before its first frame.
        let date = card("DATE-OBS").unwrap();
        assert!(date.as_str() < "2026-03-14T02:10:00", "{rel}: {date}");
        assert!(card("BUNIT").is_some(), "{rel}");
    }
    let depth = &satd::ingest::read_frames(&out.join("depth/view_000.fits"), &cfg).unwrap()[0];
    // satd's reader marks NaN pixels invalid (checked against astropy elsewhere).
    let nan = depth.valid.iter().filter(|ok| !**ok).count();
    assert!(nan > 0 && nan < depth.pixels.len(), "background NaN, object finite: {nan} of {}", depth.pixels.len());

    // Mesh: the counts mesh.json states are the files' own.
    let info: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("mesh/mesh.json")).unwrap()).unwrap();
    assert_eq!(info["unit"], "box", "the tiny pass gives no pixel scale and no range");
    let ply = std::fs::read(out.join("mesh/points.ply")).unwrap();
    let head = String::from_utf8_lossy(&ply[..ply.windows(10).position(|w| w == b"end_header").unwrap()]).into_owned();
    assert!(head.contains(&format!("element vertex {}\n", info["n_points"])), "{head}");
    assert_eq!(out.join("mesh/surface.glb").is_file(), num(&info["n_triangles"]) > 0.0);

    // Provenance: the settings hash is recomputable from the version's own config.toml, the
    // backend is the one that ran, and the commit is the one `--version` names.
    let manifest: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("manifest.json")).unwrap()).unwrap();
    let p = &manifest["provenance"];
    let config = std::fs::read(out.join(p["config_file"].as_str().unwrap())).unwrap();
    let config_sha: String = sha2::Sha256::digest(&config).iter().map(|b| format!("{b:02x}")).collect();
    assert_eq!(p["config_sha256"], config_sha.as_str());
    let parsed: toml::Table = toml::from_str(std::str::from_utf8(&config).unwrap()).unwrap();
    assert_eq!(parsed["train"]["max_steps"].as_integer(), Some(150), "the --set value is what config.toml records");
    assert!(p["backend"].as_str().unwrap().starts_with("cpu ("), "{p}");
    let version = satd(&["--version"]);
    let version = String::from_utf8_lossy(&version.stdout).into_owned();
    assert!(version.contains(&format!("commit {}", p["git_commit"].as_str().unwrap())), "{version} vs {p}");
    assert!(!p["host"].as_str().unwrap().is_empty());
}

#[test]
fn frames_ingested_by_a_relative_path_are_catalogued_by_their_absolute_path() {
    let dir = tempfile::tempdir().unwrap();
    let frames = common::simulate_tiny(dir.path());
    let pass_dir = Path::new(&frames[0]).parent().unwrap().to_path_buf();
    let state = dir.path().join("state");
    let o = common::satd_in(
        dir.path(),
        &["--state-dir", state.to_str().unwrap(), "ingest", pass_dir.file_name().unwrap().to_str().unwrap()],
    );
    assert_eq!(o.status.code(), Some(0), "{}", text(&o));
    let conn = rusqlite::Connection::open(state.join("catalog.sqlite")).unwrap();
    let paths: Vec<String> = conn
        .prepare("SELECT path FROM frames")
        .unwrap()
        .query_map([], |r| r.get(0))
        .unwrap()
        .map(Result::unwrap)
        .collect();
    assert_eq!(paths.len(), frames.len());
    for p in &paths {
        assert!(Path::new(p).is_absolute(), "{p}");
        assert!(Path::new(p).is_file(), "{p} names the file from any working directory");
    }
}

#[test]
fn render_writes_the_views_depth_and_mesh_of_a_model_and_refuses_a_bad_trajectory() {
    use sha2::Digest;
    let dir = tempfile::tempdir().unwrap();
    let out = train_tiny_model(dir.path(), 60, 20);
    let model = out.join("model.safetensors");
    let r = dir.path().join("render");
    let o = satd(&["render", model.to_str().unwrap(), "--out", r.to_str().unwrap(), "--trajectory", "pass:5:0"]);
    assert_eq!(o.status.code(), Some(0), "{}", text(&o));
    for k in 0..5 {
        for rel in
            [format!("views/view_{k:03}.png"), format!("views/view_{k:03}.fits"), format!("depth/view_{k:03}.exr")]
        {
            assert!(r.join(&rel).is_file(), "{rel}");
        }
    }
    assert!(!r.join("views/view_005.png").exists(), "five views asked for");
    assert!(r.join("mesh/mesh.json").is_file() && r.join("mesh/points.ply").is_file());
    let sha: String = sha2::Sha256::digest(std::fs::read(&model).unwrap()).iter().map(|b| format!("{b:02x}")).collect();
    let f =
        &satd::ingest::read_frames(&r.join("views/view_000.fits"), &satd::ingest::ReaderConfig::default()).unwrap()[0];
    let card = |k: &str| f.meta.header.iter().find(|(key, _)| key == k).map(|(_, v)| v.trim().to_string()).unwrap();
    assert_eq!(card("MODSHA1") + &card("MODSHA2"), sha);
    let o = satd(&["render", model.to_str().unwrap(), "--out", r.to_str().unwrap(), "--trajectory", "spiral"]);
    assert_eq!(o.status.code(), Some(2), "{}", text(&o));
    assert!(text(&o).contains("pass[:N[:EXTEND]]"), "{}", text(&o));
}

/// `satd ingest` applies the current `group` settings to every pass, not only to those its
/// files touch: run again over unchanged files with a higher `group.min_frames`, the tiny pass
/// becomes insufficient, and back to open with the default.
#[test]
fn ingest_applies_changed_group_settings_to_every_pass() {
    let dir = tempfile::tempdir().unwrap();
    let frames = common::simulate_tiny(dir.path());
    let sim = Path::new(&frames[0]).parent().unwrap().to_path_buf();
    let state = dir.path().join("state");
    let cfg = shipped_config();
    let ingest = |sets: &[&str]| {
        let mut args = vec!["--config", cfg.to_str().unwrap(), "--state-dir", state.to_str().unwrap()];
        for s in sets {
            args.extend(["--set", s]);
        }
        args.extend(["ingest", sim.to_str().unwrap()]);
        let o = satd(&args);
        assert_eq!(o.status.code(), Some(0), "{}", text(&o));
        let o = satd(&["--config", cfg.to_str().unwrap(), "--state-dir", state.to_str().unwrap(), "status", "--json"]);
        let status: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
        status["passes"][0]["status"].as_str().unwrap_or("").to_string()
    };
    assert_eq!(ingest(&[]), "open");
    assert_eq!(ingest(&["group.min_frames=20"]), "insufficient");
    assert_eq!(ingest(&[]), "open");
}

/// A night's SER video is catalogued from its header and timestamp trailer: the reader holds
/// neither the whole file nor its decoded frames (5 bytes a pixel each), so `satd ingest` of a
/// 4000-frame video (131 MB of pixels, about 460 MB read and decoded at once) runs in an address
/// space of 256 MiB.
#[test]
fn a_long_ser_video_is_catalogued_without_holding_its_frames() {
    use satd::ingest::ser::{self, SerInfo};
    use satd::time::UtcTime;
    let dir = tempfile::tempdir().unwrap();
    let video = dir.path().join("night.ser");
    let (w, h, n) = (128usize, 128usize, 4000usize);
    let frames: Vec<Vec<u16>> =
        (0..n).map(|k| (0..w * h).map(|i| (400 + (i * 7 + k) % 900) as u16).collect()).collect();
    let t0 = UtcTime::parse_iso("2026-12-11T14:40:00").unwrap();
    let times: Vec<UtcTime> = (0..n).map(|k| t0.plus_seconds(k as f64 * 0.1)).collect();
    ser::write(&video, w, h, &frames, Some(&times), &SerInfo::default()).unwrap();
    drop(frames);
    std::fs::write(dir.path().join("night.toml"), "target = \"99001\"\n").unwrap();
    let state = dir.path().join("state");
    // One malloc arena and thread pool per core would reserve address space the frames do not need.
    let o = std::process::Command::new("sh")
        .arg("-c")
        .arg("ulimit -v 262144 && exec \"$0\" \"$@\"")
        .arg(common::satd_bin())
        .args(["--state-dir", state.to_str().unwrap(), "ingest", video.to_str().unwrap()])
        .env_remove("SATD_CONFIG")
        .env("MALLOC_ARENA_MAX", "2")
        .env("RAYON_NUM_THREADS", "2")
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(0), "{}", text(&o));
    assert!(String::from_utf8_lossy(&o.stdout).contains("4000 new frames"), "{}", text(&o));
    let o = satd(&["--state-dir", state.to_str().unwrap(), "status", "--json"]);
    let s: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    let passes = s["passes"].as_array().unwrap();
    assert_eq!(passes.len(), 1, "{s}");
    assert_eq!(passes[0]["n_frames"], 4000, "{s}");
}

/// `satd demo`, the README's first command, runs the embedded default job end to end in its own
/// folder: a simulated pass ingested, trained (shortened here by `--set`, which the demo applies
/// on top of the shipped defaults) and published; a second run finds the pass unchanged.
#[test]
fn the_demo_publishes_the_simulated_pass_and_a_second_run_skips_it() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("demo");
    let args = [
        "--set",
        "train.max_steps=60",
        "--set",
        "train.train_resolution=48",
        "--set",
        "train.grid_resolution=32",
        "--set",
        "train.sweep_search_deg=[]",
        "demo",
        "--out",
        root.to_str().unwrap(),
    ];
    let o = satd(&args);
    assert_eq!(o.status.code(), Some(0), "{}", text(&o));
    let out = text(&o);
    let latest = out
        .lines()
        .find_map(|l| l.split("the published version is ").nth(1))
        .unwrap_or_else(|| panic!("no published version in: {out}"));
    let latest = Path::new(latest.trim());
    assert!(latest.starts_with(&root), "{}", latest.display());
    for product in ["manifest.json", "model.safetensors", "report/metrics.json"] {
        assert!(latest.join(product).is_file(), "{product} missing in {}", latest.display());
    }
    let manifest: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(latest.join("manifest.json")).unwrap()).unwrap();
    assert!(num(&manifest["metrics"]["mean_heldout_psnr"]) > 20.0, "{}", manifest["metrics"]);

    let again = satd(&args);
    assert_eq!(again.status.code(), Some(0), "{}", text(&again));
    let versions = std::fs::read_dir(latest.parent().unwrap()).unwrap().count();
    assert_eq!(versions, 2, "v1 and `latest`, nothing republished: {}", text(&again));
}
