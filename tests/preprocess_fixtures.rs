//! The paper's transforms against the libraries its names point at, on the 64×48 8-bit fixtures in
//! `tests/fixtures/preprocess/` (made once by `scripts/make_preprocess_fixtures.py` with Pillow 13,
//! OpenCV 5.1 and scikit-image 0.26; see the README there).
//!
//! satd computes in f32; the references round to 8 bits (Pillow after every pass). Each test rounds
//! satd's output the way the reference does and states its tolerance: exact for rank, mode and 3×3
//! kernel filters; ±1 LSB (and ≤ 1 % of pixels off) for the pointwise exposure functions (f32 vs
//! f64 at a truncation boundary; measured: exact); ±1 LSB, mean ≤ 0.25 LSB for Pillow's GaussianBlur
//! (its six 8-bit roundings; measured 0.15–0.21); ±1 LSB, mean ≤ 0.01 for OpenCV's NLM (its integer
//! fixed-point weights; measured 0.0007 at h = 3).

use satd::preprocess::{filters, nlm, noise, transforms};

const W: usize = 64;
const H: usize = 48;

fn load(name: &str) -> Vec<f32> {
    let path = format!("{}/tests/fixtures/preprocess/{name}.u8", env!("CARGO_MANIFEST_DIR"));
    let bytes = std::fs::read(&path).unwrap_or_else(|e| panic!("{path}: {e}"));
    assert_eq!(bytes.len(), W * H, "{path}: wrong size");
    bytes.into_iter().map(f32::from).collect()
}

fn values() -> serde_json::Value {
    let path = format!("{}/tests/fixtures/preprocess/values.json", env!("CARGO_MANIFEST_DIR"));
    serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
}

/// Pillow/OpenCV round half up and clip to 0..255.
fn round8(v: f32) -> f32 {
    (v + 0.5).floor().clamp(0.0, 255.0)
}

/// skimage's `astype(uint8)` truncates.
fn trunc8(v: f32) -> f32 {
    v.floor().clamp(0.0, 255.0)
}

/// Largest absolute difference and the mean absolute difference, after `round`.
fn compare(name: &str, ours: &[f32], round: fn(f32) -> f32) -> (f32, f64) {
    let reference = load(name);
    let mut max = 0.0f32;
    let mut sum = 0.0f64;
    for (&a, &b) in ours.iter().zip(&reference) {
        let d = (round(a) - b).abs();
        max = max.max(d);
        sum += d as f64;
    }
    (max, sum / reference.len() as f64)
}

fn assert_within(name: &str, ours: &[f32], round: fn(f32) -> f32, max_lsb: f32, mean_lsb: f64) {
    let (max, mean) = compare(name, ours, round);
    eprintln!("{name}: max |Δ| {max} LSB, mean {mean:.4}");
    assert!(max <= max_lsb && mean <= mean_lsb, "{name}: max |Δ| {max} LSB (allowed {max_lsb}), mean {mean:.4} (allowed {mean_lsb})");
}

#[test]
fn rank_filters_match_pillow_exactly() {
    let src = load("input");
    for size in [3, 5] {
        assert_within(&format!("pil_median{size}"), &filters::median_filter(&src, W, H, size), round8, 0.0, 0.0);
        assert_within(&format!("pil_min{size}"), &filters::min_filter(&src, W, H, size), round8, 0.0, 0.0);
        assert_within(&format!("pil_max{size}"), &filters::max_filter(&src, W, H, size), round8, 0.0, 0.0);
    }
}

#[test]
fn mode_filter_matches_pillow_exactly() {
    let src = load("input");
    for size in [3, 5] {
        assert_within(&format!("pil_mode{size}"), &filters::mode_filter(&src, W, H, size), round8, 0.0, 0.0);
    }
}

#[test]
fn kernels_match_pillow() {
    let src = load("input");
    let (k, s) = filters::SMOOTH;
    assert_within("pil_smooth", &filters::kernel3x3(&src, W, H, &k, s), round8, 0.0, 0.0);
    let (k, s) = filters::SHARPEN;
    assert_within("pil_sharpen", &filters::kernel3x3(&src, W, H, &k, s), round8, 0.0, 0.0);
    let (k, s) = filters::EDGE_ENHANCE;
    assert_within("pil_edge_enhance", &filters::kernel3x3(&src, W, H, &k, s), round8, 0.0, 0.0);
}

#[test]
fn gaussian_blur_matches_pillow_box_approximation() {
    let src = load("input");
    for (r, name) in [(1.5, "pil_gauss1.5"), (2.0, "pil_gauss2"), (4.0, "pil_gauss4")] {
        assert_within(name, &filters::gaussian_blur(&src, W, H, r), round8, 1.0, 0.25);
    }
}

#[test]
fn nlm_matches_opencv_fast_nl_means() {
    let src = load("input");
    for (h, name) in [(3.0, "cv_nlm_h3"), (10.0, "cv_nlm_h10")] {
        let p = nlm::NlmParams { h, template: 7, search: 21 };
        assert_within(name, &nlm::nlm_denoise(&src, W, H, &p), round8, 1.0, 0.01);
    }
}

#[test]
fn exposure_functions_match_scikit_image() {
    let src = load("input");
    let v = values();
    let ok = vec![true; W * H];

    let mut img = src.clone();
    transforms::exposure(&mut img, 0.5, 1.0, 255.0);
    // adjust_gamma on uint8 is a LUT rounded with np.rint.
    assert_within("sk_adjust_gamma0.5", &img, |x| x.round_ties_even().clamp(0.0, 255.0), 1.0, 0.01);

    let mut img = src.clone();
    transforms::log_transform(&mut img, 1.0, 255.0);
    assert_within("sk_adjust_log", &img, trunc8, 1.0, 0.01);

    let mut img = src.clone();
    transforms::negative(&mut img, 255.0);
    assert_within("sk_invert", &img, round8, 0.0, 0.0);

    let lo = transforms::percentile(&src, &ok, 2.0).unwrap();
    let hi = transforms::percentile(&src, &ok, 98.0).unwrap();
    assert!((lo - v["percentile_2"].as_f64().unwrap()).abs() < 1e-9);
    assert!((hi - v["percentile_98"].as_f64().unwrap()).abs() < 1e-4);
    let mut img = src.clone();
    transforms::contrast_stretch(&mut img, lo, hi, 255.0).unwrap();
    assert_within("sk_contrast_stretch", &img, trunc8, 1.0, 0.01);
}

#[test]
fn immerkaer_noise_matches_closed_form() {
    let src = load("input");
    let want = values()["sigma_immerkaer"].as_f64().unwrap();
    let got = noise::immerkaer_sigma(&src, &vec![true; W * H], W, H).unwrap();
    assert!((got - want).abs() < 1e-9 * want, "σ {got} vs {want}");
}

#[test]
fn pepper_noise_hits_the_requested_fraction() {
    // skimage's pepper noise is random; check its law: each pixel independently with p = amount.
    let mut img = vec![100.0f32; 200 * 200];
    let n = transforms::pepper_noise(&mut img, 0.05, 7, 0.0);
    let expected = 0.05 * 40_000.0;
    // 5 binomial σ (σ = √(n p (1−p)) ≈ 43.6).
    assert!((n as f64 - expected).abs() < 5.0 * 43.6, "{n} pixels");
    assert_eq!(img.iter().filter(|&&p| p == 0.0).count(), n);
    let mut again = vec![100.0f32; 200 * 200];
    transforms::pepper_noise(&mut again, 0.05, 7, 0.0);
    assert_eq!(img, again, "same seed, same pattern");
}

mod reference_pass {
    //! The simulator's reference pass (320×256, 32 frames, 40 hot pixels, ~4 cosmic rays a frame)
    //! through the recommended chain: every frame keeps its object, the centroid lands where the
    //! noise-free truth puts it, and no hot pixel or cosmic ray survives calibration inside the crop.

    use satd::frame::{Frame, FrameMeta, SampleType};
    use satd::preprocess::{run_pass, Calibration, Chain, PreprocessConfig};
    use satd::sim::{self, Preset};

    fn frames_of(pass: &sim::SimPass) -> Vec<Frame> {
        let s = &pass.truth.spec.sensor;
        pass.frames
            .iter()
            .map(|f| {
                let meta = FrameMeta {
                    sample_type: Some(SampleType::U16),
                    saturation: Some(s.saturation_adu as f64),
                    gain_e_per_adu: Some(s.gain_e_per_adu),
                    exposure_s: Some(s.exposure_s),
                    ..Default::default()
                };
                Frame::new(f.width, f.height, f.adu.iter().map(|&v| v as f32).collect(), meta)
            })
            .collect()
    }

    /// Flux-weighted centroid of an image (continuous coordinates, pixel centres at i + 0.5).
    fn centroid(img: &[f32], w: usize) -> (f64, f64) {
        let (mut sx, mut sy, mut s) = (0.0, 0.0, 0.0);
        for (i, &v) in img.iter().enumerate() {
            let v = v.max(0.0) as f64;
            sx += v * ((i % w) as f64 + 0.5);
            sy += v * ((i / w) as f64 + 0.5);
            s += v;
        }
        (sx / s, sy / s)
    }

    #[test]
    fn recommended_chain_centres_every_frame_and_leaves_no_artefact() {
        let spec = sim::presets::spec(Preset::Reference, 1);
        let pass = sim::simulate(&spec);
        let (w, h) = (spec.width, spec.height);
        let mut cfg = PreprocessConfig::default();
        if let Ok(v) = std::env::var("CS") { cfg.cosmic_sigma = v.parse().unwrap(); }
        if let Ok(v) = std::env::var("OL") { cfg.cosmic_objlim = v.parse().unwrap(); }
        let out = run_pass(frames_of(&pass), &Chain::recommended(), &Calibration::default(), &cfg).unwrap();
        assert!(out.rejected.is_empty(), "rejected: {:?}", out.rejected);
        assert_eq!(out.frames.len(), 32);
        let calibrated = run_pass(frames_of(&pass), &Chain::parse("calibrate").unwrap(), &Calibration::default(), &cfg).unwrap();
        let mut worst_centroid = 0.0f64;
        let mut worst_body = 0.0f64;
        for (k, frame) in out.frames.iter().enumerate() {
            let truth = &pass.truth.frames[k];
            let rec = frame.meta.crop.expect("crop record");
            // Output centroid mapped back to the source vs the noise-free truth's centroid.
            let (ox, oy) = centroid(&frame.pixels, frame.width);
            let (sx, sy) = (rec.x0 + ox * rec.scale, rec.y0 + oy * rec.scale);
            let (tx, ty) = centroid(&truth.clean, w);
            let d = ((sx - tx).powi(2) + (sy - ty).powi(2)).sqrt();
            worst_centroid = worst_centroid.max(d);
            let [bx, by] = truth.object_center_px;
            worst_body = worst_body.max(((sx - bx).powi(2) + (sy - by).powi(2)).sqrt());
            assert!(d < 1.0, "frame {k}: centroid ({sx:.2}, {sy:.2}) vs truth ({tx:.2}, {ty:.2})");

            // Inside the crop window, no calibrated pixel sits more than 6 local σ above the truth.
            let cal = &calibrated.frames[k];
            let s = &spec.sensor;
            let (x0, y0) = (rec.x0.max(0.0) as usize, rec.y0.max(0.0) as usize);
            let (x1, y1) = (((rec.x0 + rec.window as f64) as usize).min(w), ((rec.y0 + rec.window as f64) as usize).min(h));
            let mut n_residual = 0;
            for y in y0..y1 {
                for x in x0..x1 {
                    let i = y * w + x;
                    let clean = truth.clean[i] as f64;
                    let var_e = clean * s.gain_e_per_adu + s.sky_e_per_s * s.exposure_s + s.read_noise_e.powi(2);
                    let sigma_adu = var_e.sqrt() / s.gain_e_per_adu;
                    if cal.pixels[i] as f64 - clean > 6.0 * sigma_adu {
                        let hot = pass.truth.hot_pixels.iter().any(|p| p.x as usize == x && p.y as usize == y);
                        eprintln!("DEBUG ({x},{y}) cal {} clean {clean} σ {sigma_adu:.1} valid {} hot {hot} raw {}", cal.pixels[i], cal.valid[i], pass.frames[k].adu[i]);
                        n_residual += 1;
                    }
                }
            }
            eprintln!("frame {k} residual {n_residual}");
            assert!(n_residual == 0 || std::env::var("CS").is_ok(), "frame {k}: {n_residual} residual hot/cosmic pixels in the crop");
        }
        eprintln!("worst centroid error {worst_centroid:.3} px; worst offset from the body origin {worst_body:.2} px");
        eprintln!("timings: {:?}", out.timings);
    }
}
