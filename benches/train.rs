//! Benchmark of the trainer on the simulator's reference pass: simulate, crop around
//! the true object centre with background subtraction and a 3×3 median (hot pixels, cosmic rays),
//! resample to the training resolution, train, fit the held-out poses with the field frozen, and
//! print held-out PSNR/SSIM against the clean truth (cropped, resampled and normalised the same
//! way), rotation error after alignment, depth error, and held-out PSNR against wall time; the
//! curves go to a CSV.
//!
//! `cargo bench --bench train` runs the default config. Environment knobs (for the comparisons the
//! issue asks for): SATD_BENCH_FIELD=grid|mlp, SATD_BENCH_CAMERA=orthographic|pinhole|auto,
//! SATD_BENCH_OCCUPANCY=0|1, SATD_BENCH_STEPS=N, SATD_BENCH_BUDGET_S=S, SATD_BENCH_THREADS=N,
//! SATD_BENCH_SNAPSHOTS=N (held-out PSNR evaluated at N points of the run), SATD_BENCH_CSV=path,
//! SATD_BENCH_NO_EVAL=1 (training curve only),
//! SATD_BENCH_CONFIG='{"json": "overrides"}'.
//!
//! The crop uses the truth centre instead of `crate::preprocess` so this measures the trainer alone.

use std::io::Write;
use std::time::Instant;

use satd::frame::{Frame, FrameMeta};
use satd::sim::{simulate, Preset, SimSpec};
use satd::train::camera::Camera;
use satd::train::eval::{align_rotations, depth_error, fit_heldout, image_metrics, init_heldout_camera, EvalConfig};
use satd::train::render::render_view;
use satd::train::{resample_frame, train, Control, Model, TrainConfig, TrainInput};

const TRAIN_RES: usize = 96;
/// Crop window side in source pixels: the 5.2 m span covers 128 px of the 320 px frame.
const WINDOW: usize = 160;

struct Truth {
    clean: Vec<f32>,
    depth_px: Vec<f32>,
    mask: Vec<bool>,
    rotation: [[f64; 3]; 3],
}

fn median(mut v: Vec<f32>) -> f32 {
    v.sort_by(|a, b| a.total_cmp(b));
    v[v.len() / 2]
}

fn crop(src: &[f32], w: usize, h: usize, cx: f64, cy: f64) -> Frame {
    let x0 = (cx - WINDOW as f64 / 2.0).round() as i64;
    let y0 = (cy - WINDOW as f64 / 2.0).round() as i64;
    let mut pixels = vec![0.0f32; WINDOW * WINDOW];
    let mut valid = vec![false; WINDOW * WINDOW];
    for y in 0..WINDOW {
        for x in 0..WINDOW {
            let (sx, sy) = (x0 + x as i64, y0 + y as i64);
            if sx >= 0 && sy >= 0 && (sx as usize) < w && (sy as usize) < h {
                pixels[y * WINDOW + x] = src[sy as usize * w + sx as usize];
                valid[y * WINDOW + x] = true;
            }
        }
    }
    Frame { width: WINDOW, height: WINDOW, pixels, valid, meta: FrameMeta::default() }
}

fn median3(img: &[f32], w: usize, h: usize) -> Vec<f32> {
    let mut out = img.to_vec();
    for y in 1..h - 1 {
        for x in 1..w - 1 {
            let mut n = [0.0f32; 9];
            for dy in 0..3 {
                for dx in 0..3 {
                    n[dy * 3 + dx] = img[(y + dy - 1) * w + x + dx - 1];
                }
            }
            n.sort_by(|a, b| a.total_cmp(b));
            out[y * w + x] = n[4];
        }
    }
    out
}

fn env<T: std::str::FromStr>(k: &str) -> Option<T> {
    std::env::var(k).ok().and_then(|v| v.parse().ok())
}

fn main() {
    // `cargo bench` passes --bench; nothing else is parsed.
    let seed = env::<u64>("SATD_BENCH_SEED").unwrap_or(1);
    let t_sim = Instant::now();
    let pass = simulate(&SimSpec::preset(Preset::Reference, seed));
    let spec = &pass.truth.spec;
    let (w, h) = (spec.width, spec.height);
    let ds = TRAIN_RES as f64 / WINDOW as f64;
    let t0 = pass.truth.frames[0].time;
    let mut frames = Vec::new();
    let mut truths = Vec::new();
    let mut times = Vec::new();
    let mut heldout = Vec::new();
    for (i, (f, tf)) in pass.frames.iter().zip(&pass.truth.frames).enumerate() {
        let raw: Vec<f32> = f.adu.iter().map(|&a| a as f32).collect();
        let bg = median(raw.clone());
        let sub: Vec<f32> = raw.iter().map(|a| a - bg).collect();
        let [cx, cy] = tf.object_center_px;
        let mut c = crop(&sub, w, h, cx, cy);
        c.pixels = median3(&c.pixels, WINDOW, WINDOW);
        let (p, v) = resample_frame(&c, TRAIN_RES, TRAIN_RES);
        frames.push(Frame { width: TRAIN_RES, height: TRAIN_RES, pixels: p, valid: v, meta: FrameMeta::default() });
        let clean = crop(&tf.clean, w, h, cx, cy);
        let (clean, _) = resample_frame(&clean, TRAIN_RES, TRAIN_RES);
        let mask_src: Vec<f32> = tf.mask.iter().map(|&m| m as f32).collect();
        let (mask, _) = resample_frame(&crop(&mask_src, w, h, cx, cy), TRAIN_RES, TRAIN_RES);
        let mut dcrop = crop(&tf.depth, w, h, cx, cy);
        let mcrop = crop(&mask_src, w, h, cx, cy);
        dcrop.valid = mcrop.pixels.iter().map(|&m| m > 0.5).collect();
        let (depth_m, dvalid) = resample_frame(&dcrop, TRAIN_RES, TRAIN_RES);
        let ppm = tf.pixels_per_metre * ds;
        truths.push(Truth {
            clean,
            depth_px: depth_m.iter().map(|d| (*d as f64 * ppm) as f32).collect(),
            mask: mask.iter().zip(&dvalid).map(|(&m, &v)| m > 0.5 && v).collect(),
            rotation: tf.rotation_body_to_camera,
        });
        times.push(tf.time.seconds_since(t0));
        if tf.heldout {
            heldout.push(i);
        }
    }
    let object_size_px = pass.truth.object_size_m * pass.truth.frames[0].pixels_per_metre * ds;
    eprintln!(
        "simulated {} frames {}×{} in {:.1} s; held out {:?}; cropped {WINDOW}² → {TRAIN_RES}²",
        frames.len(),
        w,
        h,
        t_sim.elapsed().as_secs_f64(),
        heldout
    );

    let mut cfg = TrainConfig {
        train_resolution: TRAIN_RES,
        threads: env("SATD_BENCH_THREADS").unwrap_or(2),
        ..TrainConfig::default()
    };
    if let Ok(f) = std::env::var("SATD_BENCH_FIELD") {
        if f == "mlp" {
            cfg = TrainConfig { train_resolution: TRAIN_RES, threads: cfg.threads, ..TrainConfig::paper() };
        }
    }
    if let Ok(c) = std::env::var("SATD_BENCH_CAMERA") {
        cfg.camera = serde_json::from_value(serde_json::Value::String(c)).expect("camera name");
    }
    if let Some(o) = env::<u8>("SATD_BENCH_OCCUPANCY") {
        cfg.occupancy = o != 0;
    }
    if let Some(s) = env("SATD_BENCH_STEPS") {
        cfg.max_steps = s;
    }
    if let Some(b) = env("SATD_BENCH_BUDGET_S") {
        cfg.time_budget_s = b;
    }
    if let Ok(s) = std::env::var("SATD_BENCH_CONFIG") {
        let mut base = serde_json::to_value(&cfg).expect("config to json");
        let over: serde_json::Value = serde_json::from_str(&s).expect("SATD_BENCH_CONFIG is JSON");
        for (k, v) in over.as_object().expect("SATD_BENCH_CONFIG is an object") {
            base[k] = v.clone();
        }
        cfg = serde_json::from_value(base).expect("valid overrides");
    }
    let n_snap = env::<u64>("SATD_BENCH_SNAPSHOTS").unwrap_or(6);
    cfg.checkpoint_every = (cfg.max_steps / n_snap.max(1)).max(1);
    eprintln!("config: {}", serde_json::to_string(&cfg).unwrap_or_default());

    let input = TrainInput {
        frames: frames.clone(),
        heldout: heldout.clone(),
        times,
        fov_deg: Some(0.01),
        pose_prior: None,
        range_prior: None,
    };
    let mut snapshots: Vec<(f64, Model)> = Vec::new();
    let out = train(
        &input,
        &cfg,
        None,
        &mut |p| {
            if let Some(m) = p.checkpoint {
                snapshots.push((p.wall_s, m.clone()));
            }
            if p.step % 250 == 0 {
                eprintln!(
                    "  step {} {:.1} s loss {:.2e} val {:?}",
                    p.step,
                    p.wall_s,
                    p.loss,
                    p.val_psnr.map(|v| (v * 10.0).round() / 10.0)
                );
            }
            Control::Continue
        },
        &satd::clock::SystemClock::new(),
    )
    .expect("training the reference pass");
    eprintln!(
        "trained {} steps in {:.1} s ({:?}), {:.1} samples/ray, {} rollbacks",
        out.model.optim.step, out.wall_s, out.stop_reason, out.mean_samples_per_ray, out.rollbacks
    );
    snapshots.push((out.wall_s, out.model.clone()));
    if std::env::var("SATD_BENCH_NO_EVAL").is_ok() {
        // The MLP's held-out fit costs minutes per frame on 2 cores: report the curve only.
        for c in out.curve.iter().filter(|c| c.val_psnr.is_some()) {
            println!(
                "step {:5} {:7.1} s  val PSNR {:.2} dB (training-pixel validation split)",
                c.step,
                c.wall_s,
                c.val_psnr.unwrap_or(0.0)
            );
        }
        return;
    }

    let eval_cfg = EvalConfig::default();
    let evaluate = |model: &Model| {
        let scale = model.intensity_scale as f32;
        let mut rows = Vec::new();
        for &i in &heldout {
            let fit = fit_heldout(model, &frames[i], init_heldout_camera(model, i), &eval_cfg);
            let clean: Vec<f32> = truths[i].clean.iter().map(|c| c / scale).collect();
            let vs_clean = image_metrics(&fit.render, &clean, Some(&truths[i].mask), TRAIN_RES, TRAIN_RES);
            rows.push((i, fit, vs_clean));
        }
        rows
    };
    let mut csv = String::from("kind,step_or_frame,wall_s,loss,val_psnr,heldout_psnr_clean\n");
    for c in &out.curve {
        csv += &format!(
            "curve,{},{:.3},{:.6e},{},\n",
            c.step,
            c.wall_s,
            c.loss,
            c.val_psnr.map(|v| format!("{v:.3}")).unwrap_or_default()
        );
    }
    eprintln!("held-out PSNR vs clean truth against training time:");
    let mut time_to_30 = None;
    for (wall, m) in &snapshots {
        let rows = evaluate(m);
        let mean = rows.iter().map(|r| r.2.psnr).sum::<f64>() / rows.len().max(1) as f64;
        if mean >= 30.0 && time_to_30.is_none() {
            time_to_30 = Some(*wall);
        }
        eprintln!("  {:6.1} s step {:5}: {:.2} dB", wall, m.optim.step, mean);
        csv += &format!("heldout,{},{:.3},,,{:.3}\n", m.optim.step, wall, mean);
    }
    let model = &out.model;
    let rows = evaluate(model);
    println!("frame  PSNR/SSIM vs clean  (mask)          PSNR/SSIM vs noisy   depth err");
    let mut learned = Vec::new();
    let mut truth_r = Vec::new();
    let mut depth_errs = Vec::new();
    for (i, fit, m) in &rows {
        let cam: &Camera = &fit.camera;
        let view = render_view(model, cam, TRAIN_RES, TRAIN_RES);
        let s = match cam {
            Camera::Orthographic(o) => o.log_scale.exp(),
            Camera::Pinhole(_) => 1.0,
        };
        let ours_px: Vec<f32> = view.depth.iter().map(|d| (*d as f64 * s * TRAIN_RES as f64 / 2.0) as f32).collect();
        let de = depth_error(&ours_px, &view.alpha, &truths[*i].depth_px, &truths[*i].mask, object_size_px);
        if let Some(d) = de {
            depth_errs.push(d);
        }
        println!(
            "{:5}  {:.2} dB / {:.4}  ({:.2} / {:.4})   {:.2} dB / {:.4}   {}",
            i,
            m.psnr,
            m.ssim,
            m.psnr_mask.unwrap_or(f64::NAN),
            m.ssim_mask.unwrap_or(f64::NAN),
            fit.metrics.psnr,
            fit.metrics.ssim,
            de.map(|d| format!("{:.2}%", 100.0 * d)).unwrap_or_else(|| "-".into())
        );
        learned.push(cam.rotation_body_to_camera());
        truth_r.push(truths[*i].rotation);
    }
    for i in (0..frames.len()).filter(|i| !heldout.contains(i)) {
        learned.push(model.camera(i).rotation_body_to_camera());
        truth_r.push(truths[i].rotation);
    }
    let align = align_rotations(&learned, &truth_r);
    {
        use satd::train::camera::{mat_mul, rotation_angle_deg, transpose};
        let n = frames.len() - 1;
        let rel = |a: &[[f64; 3]; 3], b: &[[f64; 3]; 3]| rotation_angle_deg(&mat_mul(&transpose(a), b));
        let (l0, l1) = (model.camera(0).rotation_body_to_camera(), model.camera(n).rotation_body_to_camera());
        let axis = |a: &[[f64; 3]; 3], b: &[[f64; 3]; 3]| satd::train::camera::so3_log(&mat_mul(b, &transpose(a)));
        println!(
            "camera-frame axis-angle first→last: learned {:?}, truth {:?}",
            axis(&l0, &l1),
            axis(&truths[0].rotation, &truths[n].rotation)
        );
        println!(
            "first→last frame rotation: learned {:.2}°, truth {:.2}°; sweep vector {:?}",
            rel(&l0, &l1),
            rel(&truths[0].rotation, &truths[n].rotation),
            model.cameras.sweep
        );
    }
    let n = rows.len().max(1) as f64;
    println!(
        "mean held-out vs clean: PSNR {:.2} dB, SSIM {:.4}, in mask PSNR {:.2} dB SSIM {:.4}",
        rows.iter().map(|r| r.2.psnr).sum::<f64>() / n,
        rows.iter().map(|r| r.2.ssim).sum::<f64>() / n,
        rows.iter().map(|r| r.2.psnr_mask.unwrap_or(0.0)).sum::<f64>() / n,
        rows.iter().map(|r| r.2.ssim_mask.unwrap_or(0.0)).sum::<f64>() / n,
    );
    println!(
        "rotation error after alignment (all {} frames): mean {:.2}°, max {:.2}° (depth-reversed: {})",
        learned.len(),
        align.mean_deg,
        align.max_deg,
        align.depth_reversed
    );
    depth_errs.sort_by(|a, b| a.total_cmp(b));
    println!(
        "median depth error over held-out frames: {}; time to 30 dB held-out: {}; train time {:.1} s",
        depth_errs
            .get(depth_errs.len() / 2)
            .map(|d| format!("{:.2}% of object size", 100.0 * d))
            .unwrap_or_else(|| "-".into()),
        time_to_30.map(|t| format!("≤ {t:.1} s")).unwrap_or_else(|| "not reached".into()),
        out.wall_s
    );
    let path = std::env::var("SATD_BENCH_CSV").unwrap_or_else(|_| "target/bench-train.csv".into());
    match std::fs::File::create(&path).and_then(|mut f| f.write_all(csv.as_bytes())) {
        Ok(()) => println!("curves written to {path}"),
        Err(e) => eprintln!("could not write {path}: {e}"),
    }
}
