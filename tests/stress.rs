//! The numerical stress suite's fast cases: degenerate passes, extreme
//! learning rates and f32 edge values through the whole pipeline with a small budget. Each must
//! end in a model whose every written float is finite, or a clear insufficient-data /
//! preprocessing refusal; never NaN, never a panic. And each shows that its change reached the
//! run: a refusal names what the edit did, a model shows it in the training loss or in what
//! preprocessing measured. Run with `--nocapture` for the table.
//! The long cases (10× the default steps) are in `satd bench --stress`.

use std::time::Instant;

use satd::bench::stress::{self, StressOutcome};

#[test]
fn degenerate_passes_end_in_a_finite_model_or_a_clear_refusal() {
    let scratch = std::env::temp_dir().join(format!("satd-stress-{}", std::process::id()));
    let started = Instant::now();
    let mut table = String::from("| case | outcome | time s |\n|---|---|---:|\n");
    let mut broken = Vec::new();
    let mut outcomes = Vec::new();
    for case in stress::cases(false) {
        let (outcome, seconds) = stress::run(&case, &scratch);
        table.push_str(&format!("| {} | {} | {seconds:.1} |\n", case.name, stress::describe(&outcome)));
        if !outcome.is_acceptable() {
            broken.push(format!("{}: {}", case.name, stress::describe(&outcome)));
        }
        outcomes.push((case.name, outcome));
    }
    let _ = std::fs::remove_dir_all(&scratch);
    println!("{table}total {:.1} s", started.elapsed().as_secs_f64());
    assert!(broken.is_empty(), "broken cases:\n{}", broken.join("\n"));

    // The suite would pass vacuously if everything were refused: the untouched pass must train,
    // and a refusal must say why.
    let get = |name: &str| outcomes.iter().find(|(n, _)| n.starts_with(name)).map(|(_, o)| o.clone()).unwrap();
    assert!(matches!(get("baseline"), StressOutcome::Model { steps, .. } if steps > 0), "{:?}", get("baseline"));
    for (name, o) in &outcomes {
        if let StressOutcome::Refused(why) = o {
            assert!(why.len() > 20, "{name}: refusal without a reason: {why:?}");
        }
    }
    // A pass with no finite pixel holds nothing to learn.
    assert!(matches!(get("NaN-filled"), StressOutcome::Refused(_)), "{:?}", get("NaN-filled"));

    // Each learning-rate case shows that its rates reached the run: against the baseline, whose
    // loss falls (measured: 1.45e-2 to 5.39e-3 in 60 steps), rates 0 and 1e-12 leave it where
    // it starts (1.55e-2 to 1.50e-2), and ×1e4 throws the first steps far off (7.8e3) yet ends finite.
    let losses = |name: &str| match get(name) {
        StressOutcome::Model { loss_first, loss_last, .. } => (loss_first, loss_last),
        other => panic!("{name}: {other:?}"),
    };
    let (base_first, base_last) = losses("baseline");
    assert!(base_last < 0.5 * base_first, "the baseline learns: {base_first:.3e} -> {base_last:.3e}");
    for name in ["learning rates 0", "learning rates 1e-12"] {
        let (first, last) = losses(name);
        assert!((last / first - 1.0).abs() < 0.15, "{name}: no learning, yet {first:.3e} -> {last:.3e}");
        assert!(last > 2.0 * base_last, "{name}: ends at {last:.3e}, as low as the baseline's {base_last:.3e}");
    }
    let (first, last) = losses("learning rates ×1e4");
    assert!(first > 100.0 * base_first && last.is_finite(), "×1e4: {first:.3e} -> {last:.3e}");

    // Each pixel edit shows in what preprocessing measured (the baseline's figures in brackets).
    let refusal = |name: &str| match get(name) {
        StressOutcome::Refused(why) => why,
        other => panic!("{name}: {other:?}"),
    };
    assert!(refusal("all black").contains("frame is flat"), "{}", refusal("all black"));
    assert!(refusal("saturated").contains("100.0% of pixels saturated"), "{}", refusal("saturated"));
    for name in ["NaN-filled", "half NaN, half Inf"] {
        assert!(refusal(name).contains("no valid pixel"), "{name}: {}", refusal(name));
    }
    let model = |name: &str| match get(name) {
        StressOutcome::Model { n_training_frames, frame_numbers, .. } => (n_training_frames, frame_numbers),
        other => panic!("{name}: {other:?}"),
    };
    let per_frame = |name: &str, key: &str| -> Vec<f64> {
        model(name).1.iter().filter(|(_, k, _)| k == key).map(|(_, _, v)| *v).collect()
    };
    assert_eq!(model("2 frames").0, 2);
    // Six f32 edge values a frame: ±3.4e38 are masked as outside the sensor's range (one above
    // saturation, one below minus it), the denormals and -0 are read as they are, and the model
    // scores near the baseline.
    for key in ["calibrate.saturation.n_saturated", "calibrate.saturation.n_below_range"] {
        let n = per_frame("f32 edge values", key);
        assert!(n.len() == 8 && n.iter().all(|&x| x == 1.0), "{key}: {n:?}");
    }
    let psnr = |name: &str| match get(name) {
        StressOutcome::Model { psnr: Some(p), .. } => p,
        other => panic!("{name}: {other:?}"),
    };
    assert!(psnr("f32 edge values") > psnr("baseline") - 3.0, "{} vs {}", psnr("f32 edge values"), psnr("baseline"));
    // Eight copies of one frame: one crop centre (the baseline's move as the object turns).
    let spread = |v: &[f64]| v.iter().copied().fold(f64::MIN, f64::max) - v.iter().copied().fold(f64::MAX, f64::min);
    let (cx, base_cx) =
        (per_frame("duplicated frames", "crop_center_resize.cx"), per_frame("baseline", "crop_center_resize.cx"));
    assert!(cx.len() == 8 && spread(&cx) == 0.0 && spread(&base_cx) > 0.1, "centres {cx:?} (baseline {base_cx:?})");
    // 5 % of 1024 pixels at 65535: about 50 a frame found saturated and repaired (0).
    let hot = per_frame("hot-pixel storm", "calibrate.saturation.n_saturated");
    assert!(hot.iter().all(|&n| n >= 40.0), "{hot:?}");
    assert!(per_frame("baseline", "calibrate.saturation.n_saturated").iter().all(|&n| n == 0.0));
    // The log stretch puts the sky near 1e-2 (about 1130).
    let sky = per_frame("dynamic range", "calibrate.background.mean_level");
    assert!(sky.iter().all(|&s| s < 1.0), "{sky:?}");
    // Exposures ×0.01 to ×10: the sky level spans the same factor of 1000 (the baseline's, 1).
    let sky = per_frame("exposures", "calibrate.background.mean_level");
    let ratio = sky.iter().copied().fold(f64::MIN, f64::max) / sky.iter().copied().fold(f64::MAX, f64::min);
    assert!((500.0..2000.0).contains(&ratio), "sky levels {sky:?}");
}
