//! PSNR and SSIM against scikit-image 0.26 on the fixtures in `tests/fixtures/metrics/`
//! (made by `scripts/make_preprocess_fixtures.py`): a 64×48 reference image, a noisy and a blurred
//! version, a rectangular mask, and skimage's `peak_signal_noise_ratio` / `structural_similarity`
//! (gaussian_weights=True, sigma=1.5, use_sample_covariance=False) values for each pair.

use satd::metrics::{psnr, psnr_masked, ssim, ssim_masked};

const W: usize = 64;
const H: usize = 48;

fn load_f64(name: &str) -> Vec<f32> {
    let path = format!("{}/tests/fixtures/metrics/{name}.f64", env!("CARGO_MANIFEST_DIR"));
    let bytes = std::fs::read(&path).unwrap_or_else(|e| panic!("{path}: {e}"));
    assert_eq!(bytes.len(), W * H * 8, "{path}: wrong size");
    // The fixture values are integers or noise clipped to 0..255: f32 keeps them to ~1e-5.
    bytes.chunks_exact(8).map(|c| f64::from_le_bytes(c.try_into().unwrap()) as f32).collect()
}

fn values() -> serde_json::Value {
    let path = format!("{}/tests/fixtures/metrics/values.json", env!("CARGO_MANIFEST_DIR"));
    serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
}

fn mask() -> Vec<bool> {
    let path = format!("{}/tests/fixtures/metrics/mask.u8", env!("CARGO_MANIFEST_DIR"));
    std::fs::read(path).unwrap().into_iter().map(|b| b != 0).collect()
}

#[test]
fn psnr_and_ssim_match_scikit_image() {
    let v = values();
    let reference = load_f64("ref");
    let mask = mask();
    for name in ["noisy", "blurred"] {
        let img = load_f64(name);
        let want = |k: &str| v[name][k].as_f64().unwrap();
        // f32 storage of the inputs limits agreement to ~1e-6 relative; the tolerances say so.
        let got_psnr = psnr(&reference, &img, 255.0);
        assert!((got_psnr - want("psnr")).abs() < 1e-4, "{name}: psnr {got_psnr} vs {}", want("psnr"));
        let got = psnr_masked(&reference, &img, &mask, 255.0).unwrap();
        assert!((got - want("psnr_masked")).abs() < 1e-4, "{name}: psnr_masked {got}");
        let got = ssim(&reference, &img, W, H, 255.0);
        assert!((got - want("ssim")).abs() < 1e-5, "{name}: ssim {got} vs {}", want("ssim"));
        let got = ssim(&reference, &img, W, H, 100.0);
        assert!((got - want("ssim_range100")).abs() < 1e-5, "{name}: ssim(range 100) {got}");
        let got = ssim_masked(&reference, &img, &mask, W, H, 255.0).unwrap();
        assert!((got - want("ssim_masked")).abs() < 1e-5, "{name}: ssim_masked {got}");
    }
}
