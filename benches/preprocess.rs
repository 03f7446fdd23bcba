//! Preprocessing speed: the recommended chain over a pass of the paper's raw size (32 frames of
//! 1960×920, 16-bit values), and the heavy steps one at a time on one 512×512 frame and one raw
//! frame, the images that `scripts/bench_preprocess_peers.py` times OpenCV and Pillow on (written
//! to `target/bench_preprocess_512.f32` and `target/bench_preprocess_1960x920.f32`). Run: `cargo bench --bench preprocess` (RAYON_NUM_THREADS
//! sets the core count; `-- --steps-only` skips the 32-frame chain). Prints seconds; asserts nothing — this is a measurement, not a test.

use std::time::Instant;

use satd::frame::{Frame, FrameMeta, SampleType};
use satd::preprocess::{calibrate, crop, filters, gaussian, nlm, run_pass, Calibration, Chain, PreprocessConfig};

/// A deterministic frame: sky 1000 ADU with ≈ √(signal) noise, a satellite-sized bright object
/// drifting with the frame index, a few hot pixels and cosmic-ray hits.
fn synthetic(w: usize, h: usize, k: usize) -> Frame {
    let mut state = 0x9E37_79B9_7F4A_7C15u64 ^ (k as u64).wrapping_mul(0xD1B5_4A32_D192_ED03);
    let mut next = move || {
        state ^= state << 13;
        state ^= state >> 7;
        state ^= state << 17;
        (state >> 11) as f64 / (1u64 << 53) as f64
    };
    let (cx, cy) = (w as f64 * 0.45 + 3.0 * k as f64, h as f64 * 0.5 - 1.5 * k as f64);
    let mut px = vec![0.0f32; w * h];
    for y in 0..h {
        for x in 0..w {
            let (dx, dy) = ((x as f64 - cx) / 60.0, (y as f64 - cy) / 25.0);
            let body: f64 = if dx.abs() < 1.0 && dy.abs() < 1.0 { 8000.0 } else { 0.0 };
            let panel = if (dx.abs() - 2.0).abs() < 0.9 && dy.abs() < 0.4 { 3000.0 } else { 0.0 };
            let signal: f64 = 1000.0 + body + panel;
            // Uniform noise of the Poisson σ: cheap, and enough to make denoise do real work.
            px[y * w + x] = (signal + signal.sqrt() * 3.46 * (next() - 0.5)) as f32;
        }
    }
    for j in 0..40 {
        px[(j * 7919 % h) * w + (j * 104729 % w)] = 30000.0;
    }
    for _ in 0..4 {
        let (x, y) = ((next() * (w - 8) as f64) as usize, (next() * (h - 8) as f64) as usize);
        for t in 0..5 {
            px[(y + t) * w + x + t] += 4000.0;
        }
    }
    let meta = FrameMeta { sample_type: Some(SampleType::U16), gain_e_per_adu: Some(1.0), ..Default::default() };
    Frame::new(w, h, px, meta)
}

/// The fastest of `reps` runs after a warm-up: on a shared machine the minimum is the figure least
/// disturbed by other processes (the peer script reports its minimum too).
fn time<T>(label: &str, reps: usize, mut f: impl FnMut() -> T) -> f64 {
    let _ = f(); // warm-up
    let mut best = f64::INFINITY;
    for _ in 0..reps {
        let t = Instant::now();
        std::hint::black_box(f());
        best = best.min(t.elapsed().as_secs_f64());
    }
    println!("{label:<48} {:>9.2} ms", best * 1e3);
    best
}

fn main() {
    let threads = rayon::current_num_threads();
    println!("satd preprocess bench, {threads} rayon threads");

    // 1. The recommended chain over 32 frames of 1960×920 (`-- --steps-only`: 2 frames, just to
    //    make the 512² image the single-step timings use).
    let steps_only = std::env::args().any(|a| a == "--steps-only");
    let frames: Vec<Frame> = (0..if steps_only { 2 } else { 32 }).map(|k| synthetic(1960, 920, k)).collect();
    let cfg = PreprocessConfig::default();
    let chain = Chain::recommended();
    let t = Instant::now();
    let pass = match run_pass(frames, &chain, &Calibration::default(), &cfg, &satd::clock::SystemClock::new()) {
        Ok(p) => p,
        Err(e) => {
            eprintln!("run_pass failed: {e}");
            return;
        }
    };
    let total = t.elapsed().as_secs_f64();
    println!(
        "recommended chain, {} × 1960×920 → {} × 512²: {total:.3} s (target < 3 s on 2 cores for 32)",
        if steps_only { 2 } else { 32 },
        pass.frames.len()
    );
    for s in &pass.timings {
        println!("  {:<46} {:>8.3} s", s.step, s.seconds);
    }
    let n_denoised =
        pass.decisions.iter().filter(|d| d.step == "denoise" && d.outcome == satd::preprocess::Outcome::Ran).count();
    println!("  denoise ran on {n_denoised} of {} frames", pass.frames.len());

    // 2. Single steps on one 512×512 frame (the chain's output size).
    let img: Vec<f32> = match pass.frames.first() {
        Some(f) => f.pixels.clone(),
        None => return,
    };
    // The same image as 8 bits (0..255) for the 8-bit references, and written for the peer script.
    let top = img.iter().copied().fold(1.0f32, f32::max);
    let img8: Vec<f32> = img.iter().map(|&v| (v.max(0.0) / top * 255.0).round()).collect();
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("target/bench_preprocess_512.f32");
    let bytes: Vec<u8> = img8.iter().flat_map(|v| v.to_le_bytes()).collect();
    if let Err(e) = std::fs::write(&path, bytes) {
        eprintln!("{}: {e}", path.display());
    }
    let (w, h) = (512, 512);
    let p = nlm::NlmParams { h: 3.0, template: 7, search: 21 };
    time("denoise (NLM h=3, 7, 21) 512², 8-bit values", 3, || nlm::nlm_denoise(&img8, w, h, &p));
    for sigma in [1.5, 2.0] {
        time(&format!("gaussian_blur σ={sigma} 512²"), 20, || gaussian::gaussian_blur(&img8, w, h, sigma));
    }
    time("gaussian_blur box σ=2 512²", 20, || filters::gaussian_blur_box(&img8, w, h, 2.0));
    time("median_filter 3 512²", 20, || filters::median_filter(&img8, w, h, 3));
    time("median_filter 5 512²", 5, || filters::median_filter(&img8, w, h, 5));
    time("max_filter 3 512²", 20, || filters::max_filter(&img8, w, h, 3));
    let raw = synthetic(1960, 920, 0);
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("target/bench_preprocess_1960x920.f32");
    let bytes: Vec<u8> = raw.pixels.iter().flat_map(|v| v.to_le_bytes()).collect();
    if let Err(e) = std::fs::write(&path, bytes) {
        eprintln!("{}: {e}", path.display());
    }
    for sigma in [1.5, 2.0] {
        time(&format!("gaussian_blur σ={sigma} 1960×920"), 10, || {
            gaussian::gaussian_blur(&raw.pixels, 1960, 920, sigma)
        });
    }
    time("gaussian_blur box σ=2 1960×920", 10, || filters::gaussian_blur_box(&raw.pixels, 1960, 920, 2.0));
    time("median_filter 3 1960×920", 10, || filters::median_filter(&raw.pixels, 1960, 920, 3));

    // 3. Where the pass-level steps spend their time, on one raw frame (all threads on one frame).
    let calib = Calibration::default();
    time("calibrate one 1960×920 frame", 5, || {
        let mut f = raw.clone();
        calibrate::calibrate_frame(&mut f, &calib, &cfg).map(|r| r.sky_sigma)
    });
    let bg = calibrate::background_mesh(&raw.pixels, &raw.valid, None, 1960, 920, &cfg);
    time("  background_mesh 1960×920", 5, || {
        calibrate::background_mesh(&raw.pixels, &raw.valid, None, 1960, 920, &cfg)
    });
    time("  remove_cosmics 1960×920", 5, || {
        let mut f = raw.clone();
        calibrate::remove_cosmics(&mut f, &bg.map, bg.sigma, 1.0, &cfg)
    });
    let mut calibrated = raw.clone();
    if let Err(e) = calibrate::calibrate_frame(&mut calibrated, &calib, &cfg) {
        eprintln!("calibrate failed: {e}");
        return;
    }
    time("detect_object 1960×920", 5, || crop::detect_object(&calibrated, &cfg).map(|o| o.cx));
    time("crop + resize 525² window → 512²", 5, || {
        let mut f = calibrated.clone();
        crop::apply_window(&mut f, 600.0, 200.0, 525.0, 525.0, 512, 512);
        calibrate::fill_masked(&mut f.pixels, &f.valid, 512, 512);
        f.width
    });
}
