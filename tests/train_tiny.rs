//! End-to-end training on a tiny closed-form scene: frames rendered from a known voxel field (a
//! box bus with two panels and a textured radiance) through known orthographic cameras sweeping
//! 30°, then trained from identity poses. Asserts real numbers: the loss falls by a large factor,
//! training views reach a stated PSNR, held-out views after the pose fit too, the learned rotations
//! align to the truth; a poisoned step rolls back; two runs are bit-identical; a checkpoint
//! round-trips exactly and a resumed run continues the very same curve.

use satd::frame::{Frame, FrameMeta};
use satd::train::camera::{Camera, CameraKind, Orthographic};
use satd::train::eval::{align_rotations, fit_heldout, init_heldout_camera, psnr, EvalConfig};
use satd::train::field::grid::DenseGrid;
use satd::train::render::render_frame;
use satd::train::{
    train, BackendChoice, CameraChoice, CameraSet, Control, Field, FieldKind, Model, PoseInit, PoseMode, Registration,
    TrainConfig, TrainError, TrainInput,
};

const W: usize = 32;
const N_FRAMES: usize = 16;
const SWEEP_DEG: f64 = 30.0;

fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + (-x).exp())
}

/// Signed distance to an axis-aligned box of half-extents `h` centred at `c`.
fn sd_box(x: [f32; 3], c: [f32; 3], h: [f32; 3]) -> f32 {
    let q: Vec<f32> = (0..3).map(|a| (x[a] - c[a]).abs() - h[a]).collect();
    let outside = q.iter().map(|v| v.max(0.0).powi(2)).sum::<f32>().sqrt();
    outside + q.iter().cloned().fold(f32::MIN, f32::max).min(0.0)
}

/// The truth field: raw density high inside the bus and panels (smooth edges), radiance textured.
fn truth_grid(res: usize) -> DenseGrid {
    let mut g = DenseGrid::new(res, 0);
    for v in 0..g.n_vertices() {
        let x = g.vertex_position(v);
        let bus = sd_box(x, [0.0, 0.0, 0.0], [0.35, 0.25, 0.25]);
        let panels =
            sd_box(x, [0.62, 0.0, 0.0], [0.22, 0.06, 0.2]).min(sd_box(x, [-0.62, 0.0, 0.0], [0.22, 0.06, 0.2]));
        let d = bus.min(panels);
        let raw_density = -8.0 + 12.0 * sigmoid(-d * 30.0);
        let raw_radiance = 1.2 * (3.0 * x[0]).sin() + 0.8 * (4.0 * x[1]).cos() - 0.5 * x[2];
        g.vertex_mut(v).copy_from_slice(&[raw_density, raw_radiance]);
    }
    g
}

fn truth_cameras() -> Vec<Camera> {
    (0..N_FRAMES)
        .map(|i| {
            let t = i as f64 / (N_FRAMES - 1) as f64 - 0.5;
            let a = (SWEEP_DEG * t).to_radians();
            Camera::Orthographic(Orthographic {
                rot: [0.25, a, 0.05 * t],
                offset: [0.03 * t, -0.02 * t],
                log_scale: 0.0,
            })
        })
        .collect()
}

fn scene() -> (TrainInput, Vec<Camera>, Model) {
    let cams = truth_cameras();
    let mut set = CameraSet::identity(CameraKind::Orthographic, N_FRAMES, vec![0.0; N_FRAMES], W);
    for (i, c) in cams.iter().enumerate() {
        set.set_camera(i, c);
    }
    let truth = Model::with_field(
        Field::Grid(truth_grid(48)),
        set,
        W,
        W,
        TrainConfig { occupancy: false, ..Default::default() },
    );
    let frames = (0..N_FRAMES)
        .map(|i| {
            let v = render_frame(&truth, i, W, W);
            // Raw units far from 1, so normalisation is exercised.
            Frame::new(W, W, v.intensity.iter().map(|p| p * 3000.0).collect(), FrameMeta::default())
        })
        .collect();
    let input = TrainInput {
        frames,
        heldout: vec![4, 12],
        times: (0..N_FRAMES).map(|i| 2.0 * i as f64).collect(),
        fov_deg: Some(0.01),
        pose_prior: None,
        range_prior: None,
    };
    (input, cams, truth)
}

fn tiny_config() -> TrainConfig {
    TrainConfig {
        camera: CameraChoice::Auto,
        field: FieldKind::Grid,
        pose_init: PoseInit::Sweep,
        train_resolution: W,
        grid_resolution: 32,
        rays_per_step: 1024,
        samples_per_ray: 96,
        max_steps: 400,
        val_every: 50,
        threads: 2,
        checkpoint_every: 0,
        ..TrainConfig::default()
    }
}

fn run(cfg: &TrainConfig, input: &TrainInput, resume: Option<Model>) -> satd::train::TrainOutcome {
    train(input, cfg, resume, &mut |_| Control::Continue, &satd::clock::SystemClock::new())
        .expect("training the tiny scene")
}

#[test]
fn tiny_scene_trains_recovers_poses_and_generalises() {
    let (input, truth_cams, _) = scene();
    let cfg = tiny_config();
    let out = run(&cfg, &input, None);
    let first: f64 = out.curve[..10].iter().map(|c| c.loss).sum::<f64>() / 10.0;
    let last: f64 = out.curve[out.curve.len() - 10..].iter().map(|c| c.loss).sum::<f64>() / 10.0;
    let model = &out.model;
    let training: Vec<usize> = (0..N_FRAMES).filter(|i| !input.heldout.contains(i)).collect();
    let scale = model.intensity_scale as f32;
    let mut train_psnr = 0.0;
    for &i in &training {
        let v = render_frame(model, i, W, W);
        let target: Vec<f32> = input.frames[i].pixels.iter().map(|p| p / scale).collect();
        train_psnr += psnr(&v.intensity, &target, None) / training.len() as f64;
    }
    let learned: Vec<_> = training.iter().map(|&i| model.camera(i).rotation_body_to_camera()).collect();
    let truth: Vec<_> = training.iter().map(|&i| truth_cams[i].rotation_body_to_camera()).collect();
    let align = align_rotations(&learned, &truth);
    let mut heldout_psnr = Vec::new();
    for &i in &input.heldout {
        let fit = fit_heldout(model, &input.frames[i], init_heldout_camera(model, i), &EvalConfig::default());
        heldout_psnr.push(fit.metrics.psnr);
    }
    eprintln!(
        "loss {first:.5} -> {last:.5} ({:.1}×), train PSNR {train_psnr:.2} dB, rotation error mean {:.2}° max {:.2}° (reversed {}), held-out PSNR {heldout_psnr:?}, {:.1} samples/ray, {:.2} s",
        first / last,
        align.mean_deg,
        align.max_deg,
        align.depth_reversed,
        out.mean_samples_per_ray,
        out.wall_s
    );
    assert!(first / last > 30.0, "loss fell only {:.1}×", first / last);
    assert!(train_psnr > 35.0, "training-view PSNR {train_psnr:.2} dB");
    assert!(heldout_psnr.iter().all(|&p| p > 30.0), "held-out PSNR {heldout_psnr:?}");
    // Poses: the tiny scene's 30° sweep moves its texture by about a pixel at 32 px, and the field
    // absorbs most of it (see the report): bound what is achieved today so a regression shows.
    assert!(align.mean_deg < 9.0, "rotation error {:.2}°", align.mean_deg);
}

#[test]
fn a_poisoned_step_rolls_back_with_a_lower_learning_rate_and_still_converges() {
    let (input, _, _) = scene();
    let cfg = TrainConfig { inject_nan_at_step: Some(120), max_steps: 300, ..tiny_config() };
    let out = run(&cfg, &input, None);
    assert_eq!(out.rollbacks, 1);
    assert_eq!(out.model.optim.lr_scale, 0.5);
    assert!(out.curve.iter().all(|c| c.loss.is_finite()), "a NaN loss reached the curve");
    assert!(out.model.field.params().iter().all(|p| p.is_finite()));
    // The rollback returned to the snapshot at step 100, so steps 101..120 appear twice.
    assert_eq!(out.curve.iter().filter(|c| c.step == 110).count(), 2);
    let last = out.curve.last().unwrap();
    assert!(last.loss < out.curve[0].loss / 20.0, "loss {} -> {}", out.curve[0].loss, last.loss);
}

#[test]
fn training_is_bit_identical_for_a_seed_and_independent_of_thread_count() {
    let (input, _, _) = scene();
    // The CPU is the deterministic reference; GPU atomics sum in arrival order.
    let cfg = TrainConfig { max_steps: 120, threads: 1, backend: BackendChoice::Cpu, ..tiny_config() };
    let a = run(&cfg, &input, None);
    let b = run(&cfg, &input, None);
    let c = run(&TrainConfig { threads: 2, ..cfg.clone() }, &input, None);
    assert_eq!(a.model.field, b.model.field);
    assert_eq!(a.model.cameras, b.model.cameras);
    let losses = |o: &satd::train::TrainOutcome| o.curve.iter().map(|c| c.loss.to_bits()).collect::<Vec<_>>();
    assert_eq!(losses(&a), losses(&b));
    // Chunks are merged in a fixed order, so two threads give the same bits as one.
    assert_eq!(losses(&a), losses(&c));
    assert_eq!(a.model.field, c.model.field);
    let d = run(&TrainConfig { seed: 9, ..cfg }, &input, None);
    assert_ne!(losses(&a), losses(&d), "a different seed must draw different rays");
}

#[test]
fn checkpoint_round_trips_and_resume_continues_the_same_curve() {
    let (input, _, _) = scene();
    let cfg = TrainConfig { max_steps: 240, checkpoint_every: 100, ..tiny_config() };
    let full = run(&cfg, &input, None);
    // Stop at the first checkpoint, as a daemon would on SIGTERM, keeping the bytes it would write.
    let mut bytes = Vec::new();
    let stopped = train(
        &input,
        &cfg,
        None,
        &mut |p| {
            if let Some(m) = p.checkpoint {
                let meta = std::collections::HashMap::from([("pass_id".to_string(), "test".to_string())]);
                bytes = m.to_safetensors_bytes(&meta);
                return Control::Stop;
            }
            Control::Continue
        },
        &satd::clock::SystemClock::new(),
    )
    .unwrap();
    assert_eq!(stopped.stop_reason, satd::train::StopReason::Caller);
    assert_eq!(stopped.model.optim.step, 100);
    let (restored, meta) = Model::from_safetensors_bytes(&bytes).unwrap();
    assert_eq!(meta.get("pass_id").map(String::as_str), Some("test"));
    assert_eq!(meta.get("step").map(String::as_str), Some("100"));
    assert_eq!(restored, stopped.model, "the checkpoint must be lossless");
    let resumed = run(&cfg, &input, Some(restored));
    let tail: Vec<u64> = full.curve.iter().filter(|c| c.step > 100).map(|c| c.loss.to_bits()).collect();
    let again: Vec<u64> = resumed.curve.iter().map(|c| c.loss.to_bits()).collect();
    assert_eq!(tail, again, "a resumed run must continue the very same curve");
    assert_eq!(resumed.model.field, full.model.field);
    // Garbage is an error, not a panic.
    assert!(Model::from_safetensors_bytes(&bytes[..bytes.len() / 2]).is_err());
    assert!(Model::from_safetensors_bytes(b"not a checkpoint").is_err());
}

/// The published model leaves out the field's Adam moments: smaller by exactly those two copies
/// of the field, it reads back with the same field, cameras, appearance and occupancy (so it
/// renders the same pixels), its metadata says what it lacks, and its moments read as zeros.
#[test]
fn the_published_model_drops_the_field_moments_and_renders_the_same() {
    let (input, _, _) = scene();
    let out = run(&TrainConfig { max_steps: 120, ..tiny_config() }, &input, None);
    let meta = std::collections::HashMap::from([("pass_id".to_string(), "test".to_string())]);
    let full = out.model.to_safetensors_bytes(&meta);
    let published = out.model.to_published_bytes(&meta);
    let n = out.model.field.n_params();
    assert!(out.model.optim.field.m.iter().any(|&m| m != 0.0), "a trained field has moments to drop");
    // Two f32 tensors of n values, less the few header bytes that name them.
    let saved = full.len() - published.len();
    assert!(saved >= 2 * 4 * n && saved < 2 * 4 * n + 256, "saved {saved} bytes of {}", 2 * 4 * n);
    let (restored, read_meta) = Model::from_safetensors_bytes(&published).unwrap();
    assert!(satd::train::checkpoint::field_moments_omitted(&read_meta));
    let (_, full_meta) = Model::from_safetensors_bytes(&full).unwrap();
    assert!(!satd::train::checkpoint::field_moments_omitted(&full_meta));
    assert_eq!(read_meta.get("pass_id").map(String::as_str), Some("test"));
    // It is no checkpoint to resume from; the full file is.
    let refused = Model::from_checkpoint_bytes(&published).unwrap_err().to_string();
    assert!(refused.contains("optimiser moments"), "{refused}");
    assert!(Model::from_checkpoint_bytes(&full).is_ok());
    assert_eq!(restored.field, out.model.field);
    assert_eq!(restored.cameras, out.model.cameras);
    assert_eq!(restored.appearance, out.model.appearance);
    assert_eq!(restored.occupancy, out.model.occupancy);
    assert_eq!(restored.optim.camera, out.model.optim.camera);
    assert_eq!(restored.optim.field.t, out.model.optim.field.t);
    assert!(
        restored.optim.field.m.len() == n
            && restored.optim.field.m.iter().chain(&restored.optim.field.v).all(|&x| x == 0.0)
    );
    for f in 0..input.frames.len() {
        let (a, b) = (render_frame(&restored, f, W, W), render_frame(&out.model, f, W, W));
        assert_eq!(a.intensity, b.intensity, "frame {f}");
        assert_eq!(a.depth, b.depth, "frame {f}");
    }
}

fn degenerate(frames: Vec<Vec<f32>>) -> Result<satd::train::TrainOutcome, TrainError> {
    let n = frames.len();
    let input = TrainInput {
        frames: frames.into_iter().map(|p| Frame::new(W, W, p, FrameMeta::default())).collect(),
        heldout: Vec::new(),
        times: (0..n).map(|i| i as f64).collect(),
        fov_deg: None,
        pose_prior: None,
        range_prior: None,
    };
    train(
        &input,
        &TrainConfig { max_steps: 60, ..tiny_config() },
        None,
        &mut |_| Control::Continue,
        &satd::clock::SystemClock::new(),
    )
}

fn assert_finite(out: &satd::train::TrainOutcome) {
    assert!(out.curve.iter().all(|c| c.loss.is_finite()));
    assert!(out.model.field.params().iter().all(|p| p.is_finite()));
    let v = render_frame(&out.model, 0, W, W);
    assert!(v.intensity.iter().chain(&v.depth).chain(&v.alpha).all(|p| p.is_finite()));
}

#[test]
fn degenerate_passes_give_a_valid_model_or_insufficient_data_never_nan() {
    let (input, _, _) = scene();
    let good: Vec<Vec<f32>> = input.frames.iter().map(|f| f.pixels.clone()).collect();
    // All black.
    let e = degenerate(vec![vec![0.0; W * W]; 6]).unwrap_err();
    assert!(matches!(e, TrainError::InsufficientData(_)), "{e}");
    // NaN-filled.
    let e = degenerate(vec![vec![f32::NAN; W * W]; 6]).unwrap_err();
    assert!(matches!(e, TrainError::InsufficientData(_)), "{e}");
    // One frame only.
    let e = degenerate(vec![good[0].clone()]).unwrap_err();
    assert!(matches!(e, TrainError::InsufficientData(_)), "{e}");
    // Two frames, a repeated frame, saturation, a hot-pixel storm and a huge dynamic range all train.
    assert_finite(&degenerate(vec![good[0].clone(), good[8].clone()]).unwrap());
    assert_finite(&degenerate(vec![good[3].clone(); 5]).unwrap());
    assert_finite(&degenerate(vec![vec![65535.0; W * W]; 4]).unwrap());
    let storm: Vec<Vec<f32>> = good[..6]
        .iter()
        .enumerate()
        .map(|(k, f)| f.iter().enumerate().map(|(i, &p)| if (i * 7 + k) % 11 == 0 { 1e6 } else { p }).collect())
        .collect();
    assert_finite(&degenerate(storm).unwrap());
    let range: Vec<Vec<f32>> =
        good[..6].iter().map(|f| f.iter().map(|&p| 1e-3 + p / 3000.0 * 65535.0).collect()).collect();
    assert_finite(&degenerate(range).unwrap());
    // Partly NaN frames: the NaN pixels are simply not trained on.
    let holes: Vec<Vec<f32>> = good[..6]
        .iter()
        .map(|f| f.iter().enumerate().map(|(i, &p)| if i % 3 == 0 { f32::NAN } else { p }).collect())
        .collect();
    assert_finite(&degenerate(holes).unwrap());
}

/// `poses = "fixed"` keeps every camera at its prior: rotations relative to the reference frame
/// stay exactly the prior's, so alignment to the truth is exact, while the field still trains.
#[test]
fn fixed_known_poses_keep_the_prior_rotations_and_train_the_field() {
    let (mut input, truth_cams, _) = scene();
    let prior: Vec<_> = truth_cams.iter().map(|c| c.rotation_body_to_camera()).collect();
    input.pose_prior = Some(prior.clone());
    let cfg = TrainConfig { poses: PoseMode::Fixed, max_steps: 200, ..tiny_config() };
    let out = run(&cfg, &input, None);
    let learned: Vec<_> = (0..N_FRAMES).map(|i| out.model.camera(i).rotation_body_to_camera()).collect();
    let align = align_rotations(&learned, &prior);
    // Only the axis-angle round trip (log, then exp about the reference) separates them.
    assert!(align.mean_deg < 1e-4 && align.max_deg < 1e-4, "fixed poses moved: {:.2e}°", align.max_deg);
    let (first, last) = (out.curve[0].loss, out.curve.last().unwrap().loss);
    assert!(first / last > 20.0, "loss {first} -> {last}");
}

/// A known-pose start with learned poses ends nearer the truth than the identity start does.
#[test]
fn a_pose_prior_start_beats_the_identity_start() {
    let (mut input, truth_cams, _) = scene();
    let prior: Vec<_> = truth_cams.iter().map(|c| c.rotation_body_to_camera()).collect();
    let training: Vec<usize> = (0..N_FRAMES).filter(|i| !input.heldout.contains(i)).collect();
    let error = |m: &Model| {
        let l: Vec<_> = training.iter().map(|&i| m.camera(i).rotation_body_to_camera()).collect();
        let t: Vec<_> = training.iter().map(|&i| prior[i]).collect();
        align_rotations(&l, &t).mean_deg
    };
    let cfg = TrainConfig { max_steps: 300, camera_warmup: 0.2, residual_lr_factor: 0.1, ..tiny_config() };
    let from_identity = error(&run(&cfg, &input, None).model);
    input.pose_prior = Some(prior.clone());
    let from_prior = error(&run(&cfg, &input, None).model);
    eprintln!("rotation error: identity start {from_identity:.2}°, prior start {from_prior:.2}°");
    assert!(from_prior < 1.0, "from the prior: {from_prior:.2}°");
    assert!(from_prior < from_identity, "prior {from_prior:.2}° vs identity {from_identity:.2}°");
}

#[test]
fn fixed_poses_need_a_prior_and_a_prior_must_fit_the_pass() {
    let (mut input, truth_cams, _) = scene();
    let fixed = TrainConfig { poses: PoseMode::Fixed, max_steps: 10, ..tiny_config() };
    match train(&input, &fixed, None, &mut |_| Control::Continue, &satd::clock::SystemClock::new()) {
        Err(TrainError::Config(msg)) => assert!(msg.contains("fixed"), "{msg}"),
        other => panic!("expected a config error, got {:?}", other.map(|o| o.curve.len())),
    }
    input.pose_prior = Some(truth_cams[..3].iter().map(|c| c.rotation_body_to_camera()).collect());
    match train(&input, &fixed, None, &mut |_| Control::Continue, &satd::clock::SystemClock::new()) {
        Err(TrainError::BadInput(msg)) => assert!(msg.contains("pose prior"), "{msg}"),
        other => panic!("expected bad input, got {:?}", other.map(|o| o.curve.len())),
    }
    let mut not_rotation = truth_cams.iter().map(|c| c.rotation_body_to_camera()).collect::<Vec<_>>();
    not_rotation[5][0][0] *= 2.0;
    input.pose_prior = Some(not_rotation);
    match train(&input, &fixed, None, &mut |_| Control::Continue, &satd::clock::SystemClock::new()) {
        Err(TrainError::BadInput(msg)) => assert!(msg.contains("frame 5"), "{msg}"),
        other => panic!("expected bad input, got {:?}", other.map(|o| o.curve.len())),
    }
}

/// `registration = "sequential"`: the 14 training frames join outward from the middle four, a
/// pair every 24 steps until step 120. At the step-60 checkpoint the three outermost frames on
/// each side have not joined yet, so their cameras and gains are exactly where they started (no
/// rays, no prior touched them) while every registered frame has moved; by the end all have
/// joined, the loss is finite and has fallen, the views fit, and a run resumed from the
/// checkpoint continues the very same curve.
#[test]
fn sequential_registration_adds_every_frame_and_trains() {
    let (input, _, _) = scene();
    let cfg = TrainConfig {
        registration: Registration::Sequential,
        registration_seed_frames: 4,
        registration_end: 0.4,
        max_steps: 300,
        checkpoint_every: 60,
        ..tiny_config()
    };
    let training: Vec<usize> = (0..N_FRAMES).filter(|i| !input.heldout.contains(i)).collect();
    let mut at_60 = None;
    let out = train(
        &input,
        &cfg,
        None,
        &mut |p| {
            if p.step == 60 {
                at_60 = p.checkpoint.cloned();
            }
            Control::Continue
        },
        &satd::clock::SystemClock::new(),
    )
    .expect("sequential training of the tiny scene");
    let at_60 = at_60.expect("a checkpoint at step 60");
    let untouched = |m: &Model, f: usize| {
        m.cameras.per_frame[f] == [0.0; 6] && m.appearance[f].log_gain == 0.0 && m.appearance[f].offset == 0.0
    };
    for (pos, &f) in training.iter().enumerate() {
        let waiting = pos < 3 || pos >= training.len() - 3;
        assert_eq!(untouched(&at_60, f), waiting, "frame {f} (time position {pos}) at step 60");
        assert!(!untouched(&out.model, f), "frame {f} never joined");
    }
    assert!(out.curve.iter().all(|c| c.loss.is_finite()));
    let first: f64 = out.curve[..10].iter().map(|c| c.loss).sum::<f64>() / 10.0;
    let last: f64 = out.curve[out.curve.len() - 10..].iter().map(|c| c.loss).sum::<f64>() / 10.0;
    assert!(first / last > 10.0, "loss {first:.3e} -> {last:.3e}");
    let scale = out.model.intensity_scale as f32;
    let psnrs: Vec<f64> = training
        .iter()
        .map(|&f| {
            let v = render_frame(&out.model, f, W, W);
            let target: Vec<f32> = input.frames[f].pixels.iter().map(|p| p / scale).collect();
            psnr(&v.intensity, &target, None)
        })
        .collect();
    let worst = psnrs.iter().cloned().fold(f64::INFINITY, f64::min);
    eprintln!("sequential: training-view PSNR worst {worst:.2} dB, loss {first:.3e} -> {last:.3e}");
    assert!(worst > 25.0, "worst training view {worst:.2} dB: {psnrs:?}");
    // The schedule is a function of the step: resumed from step 60, the later joins happen at the
    // same steps from the same neighbours, and the curve is the very same.
    let resumed = run(&cfg, &input, Some(at_60));
    let tail: Vec<u64> = out.curve.iter().filter(|c| c.step > 60).map(|c| c.loss.to_bits()).collect();
    let again: Vec<u64> = resumed.curve.iter().map(|c| c.loss.to_bits()).collect();
    assert_eq!(tail, again, "a resumed sequential run must continue the very same curve");
}

#[test]
fn the_paper_mlp_forms_the_tiny_scene_from_known_poses() {
    // The 8×256 network with the rotations held at the truth, so only the field has to form. An
    // empty render scores 11.8 dB on these validation pixels; from an opaque start (PyTorch's
    // density-head scale) the density died and every run stayed there, whatever the learning rate.
    // The reference pass needs the gain-free density of `field::mlp` as well (README "Benchmarks").
    let (mut input, truth_cams, _) = scene();
    input.pose_prior = Some(truth_cams.iter().map(|c| c.rotation_body_to_camera()).collect());
    let cfg = TrainConfig {
        field: FieldKind::Mlp,
        poses: PoseMode::Fixed,
        pose_init: PoseInit::Identity,
        rays_per_step: 256,
        samples_per_ray: 48,
        max_steps: 200,
        val_every: 25,
        patience: 1000,
        occupancy: false,
        ..tiny_config()
    };
    let out = run(&cfg, &input, None);
    let vals: Vec<f64> = out.curve.iter().filter_map(|c| c.val_psnr).collect();
    eprintln!("MLP validation PSNR along training: {vals:.1?} in {:.1} s", out.wall_s);
    let (first, last) = (vals[0], *vals.last().expect("validations ran"));
    // Measured: 11.9 → 23.0 dB in 200 steps (NeRF's learning rate, 5e-4; ~50 s on 2 cores).
    assert!(last > 20.0 && last > first + 6.0, "MLP validation PSNR {first:.2} -> {last:.2} dB");
    assert!(out.model.field.params().iter().all(|p| p.is_finite()));
}
