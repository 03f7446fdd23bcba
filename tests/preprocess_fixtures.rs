//! The paper's transforms against the libraries its names point at, on the 64×48 fixtures in
//! `tests/fixtures/preprocess/` (made once by `scripts/make_preprocess_fixtures.py` with Pillow 13,
//! OpenCV 5.1 and scikit-image 0.26; see the README there).
//!
//! satd computes in f32; the references round to 8 bits (Pillow after every pass). Each test rounds
//! satd's output the way the reference does and states its tolerance: exact for rank, mode and 3×3
//! kernel filters; ±1 LSB (and ≤ 1 % of pixels off) for the pointwise exposure functions (f32 vs
//! f64 at a truncation boundary; measured: exact); ±1 LSB, mean ≤ 0.25 LSB for Pillow's GaussianBlur
//! (its six 8-bit roundings; measured 0.15–0.21); ±1 LSB, mean ≤ 0.01 for OpenCV's NLM (its integer
//! fixed-point weights; measured 0.0007 at h = 3).
//!
//! The exact Gaussian is checked against OpenCV's GaussianBlur three ways: against its float32
//! output (on the 8-bit card and on 16-bit-like ADU data) to 10⁻⁵ relative; against its uint8
//! output before rounding to within 1 level (OpenCV rounds the taps to 1/256; measured ≤ 0.85); and
//! through a re-enactment of that fixed-point arithmetic on satd's kernel, which must reproduce
//! OpenCV's uint8 output exactly — so kernel size, taps and border are OpenCV's, and the uint8
//! difference is OpenCV's quantisation alone.

use satd::preprocess::gaussian::{self, KernelExtent};
use satd::preprocess::{filters, nlm, noise, transforms};

const W: usize = 64;
const H: usize = 48;

fn load(name: &str) -> Vec<f32> {
    let path = format!("{}/tests/fixtures/preprocess/{name}.u8", env!("CARGO_MANIFEST_DIR"));
    let bytes = std::fs::read(&path).unwrap_or_else(|e| panic!("{path}: {e}"));
    assert_eq!(bytes.len(), W * H, "{path}: wrong size");
    bytes.into_iter().map(f32::from).collect()
}

/// A headerless little-endian f32 fixture of `n` pixels.
fn load_f32(name: &str, n: usize) -> Vec<f32> {
    let path = format!("{}/tests/fixtures/preprocess/{name}.f32", env!("CARGO_MANIFEST_DIR"));
    let bytes = std::fs::read(&path).unwrap_or_else(|e| panic!("{path}: {e}"));
    assert_eq!(bytes.len(), 4 * n, "{path}: wrong size");
    bytes.chunks_exact(4).map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])).collect()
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
    assert!(
        max <= max_lsb && mean <= mean_lsb,
        "{name}: max |Δ| {max} LSB (allowed {max_lsb}), mean {mean:.4} (allowed {mean_lsb})"
    );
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
        assert_within(name, &filters::gaussian_blur_box(&src, W, H, r), round8, 1.0, 0.25);
    }
}

/// The sigmas of the OpenCV GaussianBlur fixtures, as their file names write them.
const GAUSS_SIGMAS: [(f64, &str); 4] = [(1.0, "1"), (1.5, "1.5"), (2.0, "2"), (4.0, "4")];

/// Largest |ours − reference| / |reference|.
fn max_relative(ours: &[f32], reference: &[f32]) -> f64 {
    assert_eq!(ours.len(), reference.len());
    ours.iter().zip(reference).map(|(&a, &b)| ((a as f64 - b as f64) / b as f64).abs()).fold(0.0, f64::max)
}

#[test]
fn exact_gaussian_matches_opencv_float32() {
    // The 8-bit card as float32, 16-bit-like ADU values, and a 9×7 image the σ = 4 kernel (reach
    // 16 px) overhangs on every side, so its borders reflect more than once.
    let card = load("input");
    let adu = load_f32("input_adu", W * H);
    for (sigma, tag) in GAUSS_SIGMAS {
        for (input, name) in [(&card, format!("cv_gauss{tag}_f32")), (&adu, format!("cv_gauss{tag}_adu"))] {
            let worst = max_relative(&gaussian::gaussian_blur(input, W, H, sigma), &load_f32(&name, W * H));
            eprintln!("{name}: max relative difference {worst:.2e}");
            assert!(worst <= 1e-5, "{name}: max relative difference {worst:.2e}");
        }
    }
    let small = load_f32("input_small", 9 * 7);
    let worst = max_relative(&gaussian::gaussian_blur(&small, 9, 7, 4.0), &load_f32("cv_gauss4_small", 9 * 7));
    eprintln!("cv_gauss4_small: max relative difference {worst:.2e}");
    assert!(worst <= 1e-5, "cv_gauss4_small: max relative difference {worst:.2e}");
}

/// OpenCV's uint8 GaussianBlur in its own arithmetic, from satd's kernel: the taps as multiples of
/// 1/256, rounded from the outside in with the rounding error carried to the next tap and the
/// centre taking what makes them sum to 256 (`getGaussianKernelFixedPoint_ED`); exact integer sums
/// along rows, then columns (the products never overflow, so no intermediate rounding); the result
/// rounded half up from 16 fractional bits.
fn opencv_u8_fixed_point(src: &[f32], w: usize, h: usize, sigma: f64) -> Vec<f32> {
    let kernel = gaussian::gaussian_kernel(gaussian::kernel_size(sigma, KernelExtent::EightBit), sigma);
    let n = kernel.len();
    let mut taps = vec![0i64; n];
    let (mut carried, mut side_sum) = (0.0f64, 0i64);
    for i in 0..n / 2 {
        let wanted = kernel[i] * 256.0 + carried;
        let v = wanted.round() as i64;
        carried = wanted - v as f64;
        taps[i] = v;
        taps[n - 1 - i] = v;
        side_sum += v;
    }
    taps[n / 2] = 256 - 2 * side_sum;
    let r = (n / 2) as isize;
    let pixel: Vec<i64> = src.iter().map(|&v| v as i64).collect();
    let mut rows = vec![0i64; w * h];
    for y in 0..h {
        for x in 0..w {
            rows[y * w + x] =
                (0..n).map(|j| taps[j] * pixel[y * w + gaussian::reflect101(x as isize + j as isize - r, w)]).sum();
        }
    }
    let mut out = vec![0.0f32; w * h];
    for y in 0..h {
        for x in 0..w {
            let s: i64 =
                (0..n).map(|j| taps[j] * rows[gaussian::reflect101(y as isize + j as isize - r, h) * w + x]).sum();
            out[y * w + x] = ((s + (1 << 15)) >> 16) as f32;
        }
    }
    out
}

#[test]
fn exact_gaussian_matches_opencv_uint8_to_its_fixed_point_rounding() {
    let src = load("input");
    for (sigma, tag) in GAUSS_SIGMAS {
        let name = format!("cv_gauss{tag}");
        let reference = load(&name);
        let ours = gaussian::gaussian_blur_with(&src, W, H, sigma, KernelExtent::EightBit);
        let worst = ours.iter().zip(&reference).map(|(a, b)| (a - b).abs()).fold(0.0f32, f32::max);
        let n_off = ours.iter().zip(&reference).filter(|&(&a, &b)| round8(a) != b).count();
        eprintln!("{name}: max |ours − OpenCV uint8| {worst:.3} levels, {n_off} of {} pixels round differently", W * H);
        assert!(worst <= 1.0, "{name}: {worst} levels");
        assert!(n_off * 20 <= W * H, "{name}: {n_off} pixels round differently");
        assert_within(&name, &opencv_u8_fixed_point(&src, W, H, sigma), round8, 0.0, 0.0);
    }
}

#[test]
fn box_approximation_error_against_exact_gaussian() {
    // Pillow's box approximation against the exact Gaussian, in 8-bit levels: inside the image
    // (farther than 4σ + 3 from an edge) and overall, where the box's replicated edge differs from
    // the reflected one most at the corner hot pixels. The bounds hold the measured values.
    let src = load("input");
    for (sigma, inside_bound, overall_bound) in [(1.0, 2.0, 60.0), (1.5, 1.0, 40.0), (2.0, 1.0, 40.0), (4.0, 2.5, 40.0)]
    {
        let approx = filters::gaussian_blur_box(&src, W, H, sigma);
        let exact = gaussian::gaussian_blur(&src, W, H, sigma);
        let margin = (4.0 * sigma).ceil() as usize + 3;
        let (mut inside, mut overall, mut sum) = (0.0f32, 0.0f32, 0.0f64);
        for (i, (a, e)) in approx.iter().zip(&exact).enumerate() {
            let d = (a - e).abs();
            let (x, y) = (i % W, i / W);
            if x >= margin && x < W - margin && y >= margin && y < H - margin {
                inside = inside.max(d);
            }
            overall = overall.max(d);
            sum += d as f64;
        }
        let mean = sum / (W * H) as f64;
        eprintln!("box σ {sigma}: max |box − exact| {inside:.2} levels inside, {overall:.2} overall, mean {mean:.3}");
        assert!(inside <= inside_bound && overall <= overall_bound && mean <= 1.0, "box σ {sigma}");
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
        let cfg = PreprocessConfig::default();
        let out = run_pass(
            frames_of(&pass),
            &Chain::recommended(),
            &Calibration::default(),
            &cfg,
            &satd::clock::SystemClock::new(),
        )
        .unwrap();
        assert!(out.rejected.is_empty(), "rejected: {:?}", out.rejected);
        assert_eq!(out.frames.len(), 32);
        let calibrated = run_pass(
            frames_of(&pass),
            &Chain::parse("calibrate").unwrap(),
            &Calibration::default(),
            &cfg,
            &satd::clock::SystemClock::new(),
        )
        .unwrap();
        let s = &spec.sensor;
        let mut hot_e = vec![0.0f64; w * h];
        for p in &pass.truth.hot_pixels {
            hot_e[p.y as usize * w + p.x as usize] = p.dark_e_per_s * s.exposure_s;
        }
        let (mut worst_false, mut total_artefacts, mut total_residual) = (0.0f64, 0usize, 0usize);
        let mut worst_centroid = 0.0f64;
        let mut worst_body = 0.0f64;
        let mut residuals = Vec::new();
        let (mut n_object, mut n_object_masked) = (0usize, 0usize);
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

            // Inside the crop window: no unmasked calibrated pixel sits more than 6 local σ above the
            // truth (a surviving hot pixel or cosmic ray), and few good pixels are masked.
            let cal = &calibrated.frames[k];
            let s = &spec.sensor;
            let (cosmic_e, _) = sim::sensor::cosmic_rays(&spec, k);
            let (x0, y0) = (rec.x0.max(0.0) as usize, rec.y0.max(0.0) as usize);
            let (x1, y1) =
                (((rec.x0 + rec.window as f64) as usize).min(w), ((rec.y0 + rec.window as f64) as usize).min(h));
            let (mut n_residual, mut n_false_masked, mut n_artefacts) = (0, 0, 0);
            let sky_sigma_adu = (s.sky_e_per_s * s.exposure_s + s.read_noise_e.powi(2)).sqrt() / s.gain_e_per_adu;
            for y in y0..y1 {
                for x in x0..x1 {
                    let i = y * w + x;
                    let clean = truth.clean[i] as f64;
                    let var_e = clean * s.gain_e_per_adu + s.sky_e_per_s * s.exposure_s + s.read_noise_e.powi(2);
                    let sigma_adu = var_e.sqrt() / s.gain_e_per_adu;
                    let hot = hot_e[i] > 0.0;
                    let artefact = hot || cosmic_e[i] as f64 > 3.0 * sigma_adu * s.gain_e_per_adu;
                    n_artefacts += artefact as usize;
                    // A hit counts when its own deposit stands ≥ 8 local σ out (weaker ones are
                    // indistinguishable from shot noise on the satellite's texture).
                    let deposit_adu = (hot_e[i] + cosmic_e[i] as f64) / s.gain_e_per_adu;
                    if cal.valid[i] && deposit_adu > 8.0 * sigma_adu && cal.pixels[i] as f64 - clean > 6.0 * sigma_adu {
                        n_residual += 1;
                        residuals.push(format!(
                            "frame {k} ({x}, {y}): deposit {deposit_adu:.0} ADU ({}), calibrated {:.0}, clean {clean:.0}, σ {sigma_adu:.1}",
                            if hot { "hot" } else { "cosmic" },
                            cal.pixels[i]
                        ));
                    }
                    if !cal.valid[i] && !artefact && cosmic_e[i] == 0.0 {
                        n_false_masked += 1;
                        // On the satellite (≥ 3 sky σ of signal): real detail taken for an artefact.
                        if clean > 3.0 * sky_sigma_adu {
                            n_object_masked += 1;
                        }
                    }
                    n_object += (clean > 3.0 * sky_sigma_adu) as usize;
                }
            }
            let n_crop = (x1 - x0) * (y1 - y0);
            worst_false = worst_false.max(n_false_masked as f64 / n_crop as f64);
            total_artefacts += n_artefacts;
            total_residual += n_residual;
        }
        eprintln!("worst centroid error {worst_centroid:.3} px; worst offset from the body origin {worst_body:.2} px");
        eprintln!(
            "{total_artefacts} hot/cosmic pixels inside crops, {total_residual} left; worst good-pixel masking {:.4} %",
            100.0 * worst_false
        );
        eprintln!(
            "object pixels (≥ 3 sky σ) masked without an artefact: {n_object_masked} of {n_object} ({:.4} %)",
            100.0 * n_object_masked as f64 / n_object.max(1) as f64
        );
        for r in &residuals {
            eprintln!("  left: {r}");
        }
        // Issue 3 asks for zero. Measured: 0 of 780, with 0.12 % of the satellite's pixels masked
        // without an artefact under them (the median-based detector before: 5 left, 1.25 %).
        assert_eq!(total_residual, 0, "residual hot/cosmic pixels in the crops");
        let object_masked = n_object_masked as f64 / n_object.max(1) as f64;
        assert!(object_masked < 0.003, "satellite pixels masked as artefacts: {:.4} %", 100.0 * object_masked);
        assert!(worst_false < 0.005, "too many good pixels masked: {:.4} %", 100.0 * worst_false);
        eprintln!("timings: {:?}", out.timings);
    }
}

mod command {
    //! `satd preprocess` end to end on files: simulated FITS in, float32 FITS + PNG previews +
    //! contact sheet + decisions.json out, the chain recorded in the header, bad frames reported.

    use satd::commands::preprocess::{run, PreprocessArgs};
    use satd::ingest::{self, ReaderConfig};
    use satd::sim::{self, OutputFormat, Preset};

    #[test]
    fn writes_fits_previews_sheet_and_decisions() {
        let dir = tempfile::tempdir().unwrap();
        let input = dir.path().join("in");
        let mut spec = sim::presets::spec(Preset::Reference, 3);
        spec.n_frames = 4;
        let pass = sim::simulate(&spec);
        sim::write_pass(&pass, &input, OutputFormat::Fits).unwrap();
        let mut files: Vec<_> = (0..4).map(|k| input.join(sim::frame_file_name(k))).collect();
        // An all-black frame of the same size: rejected as data, not an error.
        let black = input.join("black.fits");
        ingest::fits::write_f32(&black, spec.width, spec.height, &vec![0.0; spec.width * spec.height], &[]).unwrap();
        files.push(black);
        // A master bias at the simulator's bias level: subtracted and recorded; no dark, no flat.
        let bias = dir.path().join("bias.fits");
        let level = spec.sensor.bias_adu as f32;
        ingest::fits::write_f32(&bias, spec.width, spec.height, &vec![level; spec.width * spec.height], &[]).unwrap();
        let out = dir.path().join("out");
        run(PreprocessArgs {
            chain: Some("calibrate,crop_center_resize(size=128),denoise,gaussian_blur(sigma=1.5)".into()),
            files,
            out: out.clone(),
            size: None,
            bias: Some(bias),
            ..Default::default()
        })
        .unwrap();
        let frames = ingest::read_frames(&out.join("frame_002.fits"), &ReaderConfig::default()).unwrap();
        let f = &frames[0];
        assert_eq!((f.width, f.height), (128, 128));
        assert!(f.pixels.iter().all(|p| p.is_finite()));
        let chain = f.meta.card("CHAIN").unwrap();
        assert!(chain.starts_with("calibrate,crop_center_resize(size=128"), "{chain}");
        assert!(f.meta.card("CROPSCAL").is_some() && f.meta.card("OBJECT") == Some("SATD-SIM-1"));
        assert!(out.join("frame_002.png").exists() && out.join("contact_sheet.png").exists());
        assert!(!out.join("black.fits").exists());
        let report: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(out.join("decisions.json")).unwrap()).unwrap();
        let rejected = report["rejected"].as_array().unwrap();
        assert_eq!(rejected.len(), 1);
        assert_eq!(rejected[0][0], "black");
        let outcome_of = |step: &str| -> Vec<String> {
            let decisions = report["decisions"].as_array().unwrap();
            let of_step = decisions.iter().filter(|d| d["step"] == step && d["frame_idx"] == 0);
            of_step.map(|d| d["outcome"].as_str().unwrap().to_string()).collect()
        };
        assert_eq!(outcome_of("calibrate.bias"), ["ran"]);
        assert_eq!(outcome_of("calibrate.dark"), ["skipped"]);
        assert_eq!(outcome_of("calibrate.flat"), ["skipped"]);
    }
}

mod bad_input {
    //! Degenerate frames end as recorded decisions — a rejection with its reason or a warning —
    //! never a panic, never NaN in an output.

    use satd::frame::{Frame, FrameMeta, SampleType};
    use satd::preprocess::{run_pass, Calibration, Chain, Outcome, PreprocessConfig, PreprocessedPass};

    const W: usize = 200;
    const H: usize = 150;

    /// A u16-like frame: sky 1000 ± noise, a Gaussian object of σ `size` px at (cx, cy).
    fn frame(cx: f64, cy: f64, size: f64, seed: usize) -> Frame {
        let px = (0..W * H)
            .map(|i| {
                let (x, y) = ((i % W) as f64 + 0.5, (i / W) as f64 + 0.5);
                let noise = (((i + seed * 7717) * 2654435761) % 41) as f64 - 20.0;
                (1000.0 + noise + 5000.0 * (-((x - cx).powi(2) + (y - cy).powi(2)) / (2.0 * size * size)).exp()) as f32
            })
            .collect();
        let meta = FrameMeta { sample_type: Some(SampleType::U16), ..Default::default() };
        Frame::new(W, H, px, meta)
    }

    #[test]
    fn degenerate_frames_are_decided_not_panicked() {
        let mut frames = vec![frame(100.0, 75.0, 6.0, 0), frame(104.0, 73.0, 18.0, 1)]; // 3× sizes
        let mut black = frame(0.0, 0.0, 1.0, 2);
        black.pixels.iter_mut().for_each(|p| *p = 0.0);
        frames.push(black); // 2: all black
        let mut saturated = frame(100.0, 75.0, 6.0, 3);
        saturated.pixels.iter_mut().for_each(|p| *p = 65535.0);
        frames.push(saturated); // 3: all saturated
        let mut nan = frame(98.0, 77.0, 6.0, 5);
        for y in 20..40 {
            for x in 30..60 {
                nan.pixels[y * W + x] = f32::NAN;
            }
        }
        nan.pixels[75 * W + 98] = f32::NAN; // one inside the object too
        frames.push(nan); // 4: NaN islands
        let chain = Chain::parse("calibrate,crop_center_resize(size=64),denoise(force=true),gaussian_blur").unwrap();
        let out = run_pass(
            frames,
            &chain,
            &Calibration::default(),
            &PreprocessConfig::default(),
            &satd::clock::SystemClock::new(),
        )
        .unwrap();
        // An object on the border, alone: within a pass a 97 px jump from its neighbours' track
        // would be rejected as not the object.
        let border = run_pass(
            vec![frame(3.0, 70.0, 6.0, 4)],
            &chain,
            &Calibration::default(),
            &Default::default(),
            &satd::clock::SystemClock::new(),
        );
        let border = border.unwrap();
        let rejected: Vec<usize> = out.rejected.iter().map(|r| r.0).collect();
        assert_eq!(rejected, vec![2, 3], "{:?}", out.rejected);
        assert!(out.rejected[0].1.contains("no object"), "{}", out.rejected[0].1);
        assert!(out.rejected[1].1.contains("saturated"), "{}", out.rejected[1].1);
        assert_eq!(out.frame_idx, vec![0, 1, 4]);
        for f in out.frames.iter().chain(&border.frames) {
            assert!(f.pixels.iter().all(|p| p.is_finite()));
            assert_eq!((f.width, f.height), (64, 64));
        }
        let warned = |out: &PreprocessedPass, idx: Option<usize>, step: &str| {
            out.decisions.iter().any(|d| d.frame_idx == idx && d.step == step && d.outcome == Outcome::Warning)
        };
        assert!(warned(&border, Some(0), "crop_center_resize"), "border warning missing");
        assert!(warned(&out, Some(4), "sanitize"), "NaN warning missing");
        assert!(warned(&out, None, "crop_center_resize"), "size-ratio warning missing");
        // The border frame's outside-the-detector pixels are masked.
        assert!(border.frames[0].valid.iter().any(|v| !v));
    }
}

mod lone_frames {
    //! A lone frame scored against a trained pass goes through that pass's recorded preprocessing;
    //! one whose object is too faint to detect is placed on the pass's drift track.

    use satd::frame::{Frame, FrameMeta, SampleType};
    use satd::preprocess::{preprocess_like_pass, run_pass, Calibration, Chain, Outcome, PreprocessConfig};
    use satd::time::UtcTime;

    const W: usize = 200;
    const H: usize = 150;
    const T0_US: i64 = 1_800_000_000_000_000;

    /// Sky 1000 ± 20, a Gaussian object of peak `peak` and σ 6 px at (cx, cy), taken at `t_s`.
    fn frame(cx: f64, cy: f64, peak: f64, t_s: i64, seed: usize) -> Frame {
        let px = (0..W * H)
            .map(|i| {
                let (x, y) = ((i % W) as f64 + 0.5, (i / W) as f64 + 0.5);
                let noise = (((i + seed * 7717) * 2654435761) % 41) as f64 - 20.0;
                (1000.0 + noise + peak * (-((x - cx).powi(2) + (y - cy).powi(2)) / 72.0).exp()) as f32
            })
            .collect();
        let time = Some(UtcTime::from_unix_us(T0_US + t_s * 1_000_000));
        let meta = FrameMeta { sample_type: Some(SampleType::U16), time, ..Default::default() };
        Frame::new(W, H, px, meta)
    }

    #[test]
    fn an_undetectable_lone_frame_is_cropped_on_the_pass_track() {
        // The object drifts 4 px right per second; the lone frame at t = 5 s is at the noise level.
        let pass: Vec<Frame> = (0..4).map(|k| frame(80.0 + 8.0 * k as f64, 70.0, 5000.0, 2 * k, k as usize)).collect();
        let cfg = PreprocessConfig {
            chain: vec!["calibrate".into(), "crop_center_resize(size=64)".into()],
            ..Default::default()
        };
        let chain = Chain::from_list(&cfg.chain).unwrap();
        let out = run_pass(pass, &chain, &Calibration::default(), &cfg, &satd::clock::SystemClock::new()).unwrap();
        let track: Vec<[f64; 2]> = out.record.registration.iter().map(|r| r.centre.unwrap()).collect();
        assert_eq!(track.len(), 4);
        let window = out.record.window.unwrap();

        let faint = frame(100.0, 70.0, 3.0, 5, 9);
        let (f, decisions) = preprocess_like_pass(faint, &out.record, &Calibration::default()).unwrap();
        assert_eq!((f.width, f.height), (64, 64));
        let d = decisions.iter().find(|d| d.step == "crop_center_resize" && d.frame_idx == Some(0)).unwrap();
        assert_eq!(d.outcome, Outcome::Warning, "{d:?}");
        assert!(d.reason.contains("drift track"), "{}", d.reason);
        let num = |k: &str| d.numbers.iter().find(|(n, _)| n == k).map(|(_, v)| *v).unwrap();
        // Halfway between the frames at 4 s and 6 s.
        let want = [(track[2][0] + track[3][0]) / 2.0, (track[2][1] + track[3][1]) / 2.0];
        assert!((num("cx") - want[0]).abs() < 1e-9 && (num("cy") - want[1]).abs() < 1e-9, "{d:?} vs {want:?}");
        assert!((num("x0") - (want[0] - window / 2.0)).abs() < 1e-9);

        // Without a time, a lone frame with nothing detectable is rejected, naming the reason.
        let mut timeless = frame(100.0, 70.0, 3.0, 5, 9);
        timeless.meta.time = None;
        let err = preprocess_like_pass(timeless, &out.record, &Calibration::default()).unwrap_err();
        assert!(err.to_string().contains("no object"), "{err}");
    }
}

mod dim_parts {
    //! A satellite whose bus is too dim for any one frame (a few e⁻ per pixel between two bright
    //! wings): each frame detects one wing, the pass's registered stack shows the whole object,
    //! and the window is centred on and sized for that. The same pass with a bright bus is
    //! cropped as before.

    use satd::frame::{Frame, FrameMeta, SampleType};
    use satd::preprocess::{preprocess_like_pass, run_pass, Calibration, Chain, PreprocessConfig, PreprocessedPass};
    use satd::sim::rng::Rng;
    use satd::time::UtcTime;

    const W: usize = 256;
    const H: usize = 256;
    const T0_US: i64 = 1_800_000_000_000_000;

    /// Sky 500 with σ 10; the bus's left edge at `x`: bus 20 × 20 px at `bus` above the sky,
    /// 4 px booms, then two 36 × 12 wings at 400 (the right wing at 500, so each frame's brightest
    /// part is the right wing).
    fn frame(x: f64, y: f64, bus: f64, k: usize, noise: &mut Rng) -> Frame {
        let px = (0..W * H)
            .map(|i| {
                let (px, py) = ((i % W) as f64 + 0.5, (i / W) as f64 + 0.5);
                let inside =
                    |x0: f64, w: f64, y0: f64, h: f64| (x0..x0 + w).contains(&px) && (y0..y0 + h).contains(&py);
                let level = if inside(x, 20.0, y, 20.0) {
                    bus
                } else if inside(x + 24.0, 36.0, y + 4.0, 12.0) {
                    500.0
                } else if inside(x - 40.0, 36.0, y + 4.0, 12.0) {
                    400.0
                } else {
                    0.0
                };
                (500.0 + level + 10.0 * noise.normal()) as f32
            })
            .collect();
        let time = Some(UtcTime::from_unix_us(T0_US + k as i64 * 1_000_000));
        let meta = FrameMeta { sample_type: Some(SampleType::U16), time, ..Default::default() };
        Frame::new(W, H, px, meta)
    }

    fn pass(bus: f64) -> (PreprocessedPass, PreprocessConfig) {
        let mut noise = Rng::seed_from_u64(11);
        // Drifting 1.5 px right and 0.5 px down per frame, as a tracked satellite does.
        let frames: Vec<Frame> =
            (0..24).map(|k| frame(110.0 + 1.5 * k as f64, 110.0 + 0.5 * k as f64, bus, k, &mut noise)).collect();
        let cfg = PreprocessConfig {
            chain: vec!["calibrate".into(), "crop_center_resize(size=64)".into()],
            ..Default::default()
        };
        let chain = Chain::from_list(&cfg.chain).unwrap();
        (run_pass(frames, &chain, &Calibration::default(), &cfg, &satd::clock::SystemClock::new()).unwrap(), cfg)
    }

    fn number(d: &satd::preprocess::Decision, key: &str) -> f64 {
        d.numbers.iter().find(|(n, _)| n == key).map(|(_, v)| *v).unwrap_or_else(|| panic!("no {key} in {d:?}"))
    }

    #[test]
    fn a_bus_no_single_frame_shows_is_found_in_the_stack() {
        // Bus at 8 (0.8σ per pixel, 1.6σ in the detection's 2 × 2 bins, 6σ in the median of 24
        // such frames): each frame finds the right wing alone, 36 px wide. The wings' 4 px booms keep the left wing 28 px from the right:
        // out of the per-frame object.
        let (out, _) = pass(8.0);
        let per_frame: Vec<_> = out
            .decisions
            .iter()
            .filter(|d| {
                d.step == "crop_center_resize" && d.frame_idx.is_some() && d.numbers.iter().any(|(n, _)| n == "extent")
            })
            .collect();
        assert_eq!(per_frame.len(), 24);
        for d in &per_frame {
            assert!(number(d, "extent") <= 40.0, "{d:?}");
        }
        let stacked = out
            .decisions
            .iter()
            .find(|d| d.frame_idx.is_none() && d.reason.contains("stacked frames"))
            .expect("the stack's decision");
        // The object spans 100 px (x − 40 .. x + 60) and its centre is 10 px right of the bus's
        // left edge; the right wing's centre is at x + 42, so the stack moves the centre 32 px left.
        assert!((number(stacked, "stack_extent") - 100.0).abs() <= 4.0, "{stacked:?}");
        assert!((number(stacked, "stack_offset_x") + 32.0).abs() <= 2.0, "{stacked:?}");
        let window = out.record.window.unwrap();
        // Reach 50 plus the 0.25 margin of the 100 px extent on each side.
        assert!((window - 150.0).abs() <= 5.0, "window {window}");
        // Every frame's centre sits on the object's, not on the wing's.
        for (k, r) in out.record.registration.iter().enumerate() {
            let c = r.centre.unwrap();
            let want = (110.0 + 1.5 * k as f64 + 10.0, 110.0 + 0.5 * k as f64 + 10.0);
            assert!((c[0] - want.0).abs() <= 2.5 && (c[1] - want.1).abs() <= 2.5, "frame {k}: {c:?} vs {want:?}");
        }
        // A held-out frame goes through the same crop: its wing is found and moved by the pass's
        // offset, so its crop lands on the object too.
        let mut noise = Rng::seed_from_u64(99);
        let held = frame(110.0 + 1.5 * 12.5, 110.0 + 0.5 * 12.5, 8.0, 0, &mut noise);
        let mut held = held;
        held.meta.time = Some(UtcTime::from_unix_us(T0_US + 12_500_000));
        let (_, decisions) = preprocess_like_pass(held, &out.record, &Calibration::default()).unwrap();
        let d = decisions.iter().find(|d| d.step == "crop_center_resize" && d.frame_idx == Some(0)).unwrap();
        let want = 110.0 + 1.5 * 12.5 + 10.0;
        assert!((number(d, "cx") - want).abs() <= 2.5, "{d:?} vs {want}");
    }

    #[test]
    fn a_bus_every_frame_shows_keeps_the_frames_window() {
        // Bus at 100 (10σ): every frame's object is bus and wings, the stack adds nothing.
        let (out, _) = pass(100.0);
        assert!(out.decisions.iter().all(|d| !d.reason.contains("stacked frames")));
        // The same object as the dim-bus pass's stack: its 100 px with the margin, plus the few
        // pixels the noise adds to the farthest frame's silhouette.
        let window = out.record.window.unwrap();
        assert!((145.0..=165.0).contains(&window), "window {window}");
    }
}
