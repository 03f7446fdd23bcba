//! The pass simulator against closed forms: radiometry of a flat plate, projection of the body
//! origin, depth of a plate at a known offset, sky noise statistics, the aspect sweep, hot pixels
//! and cosmic rays, determinism, and a round trip through the ingest readers.

use std::f64::consts::PI;
use std::time::Instant;

use glam::DVec3;
use satd::ingest::{read_frames, HeaderValue, ReaderConfig};
use satd::sim::{
    pass_geometry, simulate, write_pass, CellGrid, Material, OutputFormat, Part, Preset, Scene, Shape, SimSpec, Truth,
};

/// A one-frame spec whose camera axes are the body axes (x right, y down, z away from the
/// telescope), with the body origin at pixel (32, 32) of a 64×64 frame, 10 px/m, no blur, no
/// drift, no hot pixels or cosmic rays, and the sun at `sun_tilt_deg` from the line of sight
/// toward +x (0 = head-on, phase 0).
fn bench_spec(scene: Scene, sun_tilt_deg: f64) -> SimSpec {
    let mut s = SimSpec::preset(Preset::Tiny, 7);
    s.name = "bench".into();
    s.n_frames = 1;
    s.width = 64;
    s.height = 64;
    s.scene = scene;
    s.pass.view_dir_ref = [0.0, 0.0, 1.0];
    // Image up (−y_cam) is the sweep axis: body −y, so camera y = body y and x = y × z = body x.
    s.pass.sweep_axis = [0.0, -1.0, 0.0];
    s.pass.sweep_start_deg = 0.0;
    s.pass.sweep_end_deg = 0.0;
    s.pass.closest_approach_deg = 0.0;
    s.pass.roll_start_deg = 0.0;
    s.pass.roll_end_deg = 0.0;
    s.pass.sun_azimuth_deg = sun_tilt_deg;
    s.pass.sun_elevation_deg = 0.0;
    s.pass.sun_rotation_deg = 0.0;
    s.pass.drift.linear_px = [0.0, 0.0];
    s.pass.drift.walk_px = 0.0;
    s.optics.pixels_per_metre = 10.0;
    s.optics.supersample = 4;
    s.optics.psf_fwhm_px = 0.0;
    s.sensor.n_hot_pixels = 0;
    s.sensor.cosmic_rays_per_frame = 0.0;
    s
}

/// A plate facing the telescope (front normal −z), centred at `center`, `w × h` metres.
fn facing_plate(center: [f64; 3], w: f64, h: f64, material: Material) -> Part {
    Part {
        name: "plate".into(),
        // u × v = x × (−y) = −z: the front faces the telescope.
        shape: Shape::Plate {
            center,
            u_axis: [1.0, 0.0, 0.0],
            v_axis: [0.0, -1.0, 0.0],
            half_u: 0.5 * w,
            half_v: 0.5 * h,
            cells: None,
        },
        front: material,
        back: material,
    }
}

/// Pixels covered by a `w_px × h_px` rectangle centred on (32, 32), as the renderer samples it:
/// the fraction of each pixel's S×S sub-cell centres that fall inside, counted independently.
fn sampled_rect_area(spec: &SimSpec, w_px: f64, h_px: f64) -> f64 {
    let ss = spec.optics.supersample;
    let inside_1d = |lo: f64, hi: f64| {
        (0..64 * ss).filter(|k| (lo..=hi).contains(&((*k as f64 + 0.5) / ss as f64))).count() as f64 / ss as f64
    };
    inside_1d(32.0 - 0.5 * w_px, 32.0 + 0.5 * w_px) * inside_1d(32.0 - 0.5 * h_px, 32.0 + 0.5 * h_px)
}

/// Clean ADU of a Lambertian surface of `albedo` lit at incidence `cos_i` (plus Earthshine).
fn lambert_adu(spec: &SimSpec, albedo: f64, cos_i: f64) -> f64 {
    let l = &spec.lighting;
    let radiance = albedo * (l.sun_irradiance * cos_i + l.earthshine_irradiance) / PI;
    radiance * spec.sensor.flux_e_per_s * spec.sensor.exposure_s / spec.sensor.gain_e_per_adu
}

#[test]
fn camera_of_the_bench_spec_is_the_body_frame() {
    let spec = bench_spec(Scene::default(), 0.0);
    let g = &pass_geometry(&spec)[0];
    let r = g.rotation_body_to_camera();
    let identity = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
    for i in 0..3 {
        for j in 0..3 {
            assert!((r[i][j] - identity[i][j]).abs() < 1e-12, "R = {r:?}");
        }
    }
    assert!((g.sun_dir - DVec3::NEG_Z).length() < 1e-12);
    assert!(g.phase_angle_deg.abs() < 1e-6);
    assert_eq!(g.center_px.to_array(), [32.0, 32.0]);
}

/// (a) A flat Lambertian plate facing a head-on sun renders albedo·(E + E_earth)/π inside, and
/// its antialiased area matches w·h·ppm².
#[test]
fn flat_plate_renders_albedo_irradiance_over_pi_over_its_area() {
    let albedo = 0.37;
    // Edges at non-integer pixel positions (32 ± 10.25, 32 ± 5.15) so antialiasing is exercised.
    let (w, h) = (2.05, 1.03);
    let spec = bench_spec(Scene { parts: vec![facing_plate([0.0; 3], w, h, Material::lambertian(albedo))] }, 0.0);
    let pass = simulate(&spec);
    let t = &pass.truth.frames[0];
    let expected = lambert_adu(&spec, albedo, 1.0);
    // Interior pixels: columns 22..42 are wholly inside x ∈ [21.75, 42.25], rows 27..37 inside
    // y ∈ [26.85, 37.15].
    for row in 27..37 {
        for col in 22..42 {
            let v = t.clean[row * 64 + col] as f64;
            assert!((v - expected).abs() <= 1e-6 * expected, "pixel ({col}, {row}) = {v}, expected {expected}");
        }
    }
    let ppm = spec.optics.pixels_per_metre;
    let area_px = t.clean.iter().map(|&v| v as f64).sum::<f64>() / expected;
    let want = w * h * ppm * ppm;
    // Within a pixel row (w·ppm pixels) as promised.
    assert!((area_px - want).abs() < w * ppm, "area {area_px} px vs {want}");
    // Exactly the fraction of the S×S sub-pixel centres inside the plate, counted here by hand.
    let sampled = sampled_rect_area(&spec, w * ppm, h * ppm);
    assert!((area_px - sampled).abs() < 1e-6 * sampled, "area {area_px} px vs {sampled} sub-pixel samples");
    // The mask counts pixel centres inside: 20 columns (22..=41 have centres 22.5..41.5 within
    // 21.75..42.25) × 10 rows (27..=36, centres 27.5..36.5 within 26.85..37.15).
    assert_eq!(t.mask.iter().map(|&m| m as usize).sum::<usize>(), 20 * 10);
}

/// Lambert's cosine law and cast shadows: a small occluder in front of a large plate, with the sun
/// 45° off the line of sight, leaves a shadow displaced by d·tan 45° whose pixels carry only
/// Earthshine, while lit pixels carry cos 45° of the head-on value.
#[test]
fn cosine_law_and_cast_shadow() {
    let albedo = 0.5;
    let m = Material::lambertian(albedo);
    let d = 2.0;
    let scene = Scene {
        parts: vec![
            facing_plate([0.0, 0.0, 0.0], 5.0, 3.0, m),
            // 1 m × 1 m occluder 2 m toward the telescope and the sun.
            facing_plate([0.0, 0.0, -d], 1.0, 1.0, m),
        ],
    };
    let spec = bench_spec(scene, 45.0);
    let pass = simulate(&spec);
    let t = &pass.truth.frames[0];
    let lit = lambert_adu(&spec, albedo, 45f64.to_radians().cos());
    let shadow = lambert_adu(&spec, albedo, 0.0);
    let px = |x_m: f64, y_m: f64| {
        let (col, row) = ((32.0 + 10.0 * x_m) as usize, (32.0 + 10.0 * y_m) as usize);
        t.clean[row * 64 + col] as f64
    };
    // The sun is toward +x, so the shadow of x ∈ [−0.5, 0.5] falls at x ∈ [−2.5, −1.5].
    for &(x, y) in &[(-2.0, 0.0), (-2.3, 0.3), (-1.7, -0.3)] {
        assert!((px(x, y) - shadow).abs() < 1e-6 * lit, "shadowed ({x}, {y}): {} vs {shadow}", px(x, y));
    }
    for &(x, y) in &[(-1.0, 0.0), (1.5, 0.0), (2.2, 1.0), (-2.0, 1.2)] {
        assert!((px(x, y) - lit).abs() < 1e-6 * lit, "lit ({x}, {y}): {} vs {lit}", px(x, y));
    }
    // The occluder itself is lit too, and it is 2 m nearer.
    assert!((px(0.0, 0.0) - lit).abs() < 1e-6 * lit);
    assert!((t.depth[32 * 64 + 32] + d as f32).abs() < 1e-5);
}

/// (b) The body origin projects to object_center_px, through roll and drift: the centroid of a
/// symmetric disc at the origin lands there.
#[test]
fn body_origin_projects_to_object_center_px() {
    let disc = Part {
        name: "disc".into(),
        shape: Shape::Disc { center: [0.0; 3], normal: [0.0, -1.0, 0.0], radius: 0.6 },
        front: Material::lambertian(0.8),
        back: Material::lambertian(0.8),
    };
    let mut spec = SimSpec::preset(Preset::Reference, 3);
    spec.n_frames = 5;
    spec.scene = Scene { parts: vec![disc] };
    spec.optics.psf_fwhm_px = 0.0;
    // The disc's normal is body −y and the sun is on the telescope side: the disc is lit evenly,
    // so its centroid is its centre.
    spec.lighting.shadows = false;
    let pass = simulate(&spec);
    let geometry = pass_geometry(&spec);
    for (t, g) in pass.truth.frames.iter().zip(&geometry) {
        let (mut sx, mut sy, mut sw) = (0.0, 0.0, 0.0);
        for (i, &v) in t.clean.iter().enumerate() {
            let (col, row) = ((i % spec.width) as f64, (i / spec.width) as f64);
            sx += v as f64 * (col + 0.5);
            sy += v as f64 * (row + 0.5);
            sw += v as f64;
        }
        let (cx, cy) = (sx / sw, sy / sw);
        let [ox, oy] = t.object_center_px;
        assert!(
            (cx - ox).abs() < 0.02 && (cy - oy).abs() < 0.02,
            "frame {}: centroid ({cx}, {cy}) vs ({ox}, {oy})",
            t.frame_idx
        );
        let p = g.project(DVec3::ZERO).unwrap();
        assert_eq!(p.to_array(), t.object_center_px);
    }
    // The drift really moved it.
    let first = pass.truth.frames[0].object_center_px;
    let last = pass.truth.frames[4].object_center_px;
    assert!((last[0] - first[0]).abs() > 3.0);
}

/// (c) Depth of a plate perpendicular to the line of sight equals its offset along it.
#[test]
fn depth_of_a_plate_equals_its_offset() {
    for offset in [-1.25, 0.0, 0.8] {
        let spec = bench_spec(
            Scene { parts: vec![facing_plate([0.3, -0.2, offset], 1.0, 1.0, Material::lambertian(0.5))] },
            0.0,
        );
        let pass = simulate(&spec);
        let t = &pass.truth.frames[0];
        let n_object = t.mask.iter().filter(|&&m| m == 1).count();
        assert_eq!(n_object, 100);
        for (d, m) in t.depth.iter().zip(&t.mask) {
            if *m == 1 {
                assert!((*d as f64 - offset).abs() < 1e-6, "depth {d} vs {offset}");
            } else {
                assert_eq!(*d, 0.0);
            }
        }
    }
}

/// (d) Without an object, pixels are bias + sky/gain on average with variance (sky + read²)/gain²
/// (plus 1/12 ADU² of rounding).
#[test]
fn sky_noise_statistics() {
    for (gain, sky_e, read_e) in [(1.5, 200.0, 7.0), (3.0, 40.0, 10.0)] {
        let mut spec = SimSpec::preset(Preset::Reference, 11);
        spec.n_frames = 1;
        spec.scene = Scene::default();
        spec.sensor.n_hot_pixels = 0;
        spec.sensor.cosmic_rays_per_frame = 0.0;
        spec.sensor.gain_e_per_adu = gain;
        spec.sensor.sky_e_per_s = sky_e / spec.sensor.exposure_s;
        spec.sensor.read_noise_e = read_e;
        let pass = simulate(&spec);
        let adu = &pass.frames[0].adu;
        let n = adu.len() as f64;
        let mean = adu.iter().map(|&a| a as f64).sum::<f64>() / n;
        let var = adu.iter().map(|&a| (a as f64 - mean).powi(2)).sum::<f64>() / (n - 1.0);
        let want_mean = spec.sensor.bias_adu + sky_e / gain;
        let want_var = (sky_e + read_e * read_e) / (gain * gain) + 1.0 / 12.0;
        assert!((mean - want_mean).abs() < 5.0 * (want_var / n).sqrt(), "gain {gain}: mean {mean} vs {want_mean}");
        assert!((var / want_var - 1.0).abs() < 0.03, "gain {gain}: variance {var} vs {want_var}");
        assert!(pass.truth.frames[0].clean.iter().all(|&c| c == 0.0));
    }
}

/// (e) The sweep: 30° between the first and last line of sight for reference, 90° for wide, and
/// the truth's rotations are orthonormal, right-handed, with z = view_dir_body.
#[test]
fn aspect_sweep_of_the_presets() {
    for (preset, sweep) in [
        (Preset::Reference, 30.0),
        (Preset::Wide, 90.0),
        (Preset::Dim, 30.0),
        (Preset::Tiny, 30.0),
        (Preset::Glint, 30.0),
        (Preset::GlintWide, 60.0),
    ] {
        let spec = SimSpec::preset(preset, 1);
        let g = pass_geometry(&spec);
        let (first, last) = (g[0].view_dir, g[g.len() - 1].view_dir);
        let angle = first.dot(last).clamp(-1.0, 1.0).acos().to_degrees();
        assert!((angle - sweep).abs() < 1e-9, "{preset}: {angle}°");
        for f in &g {
            let [x, y, z] = f.axes;
            assert!((x.cross(y) - z).length() < 1e-12 && (x.length() - 1.0).abs() < 1e-12 && x.dot(y).abs() < 1e-12);
            // The sweep axis is roughly perpendicular to the line of sight: image up.
            let axis = DVec3::from_array(spec.pass.sweep_axis).normalize();
            assert!(axis.dot(z).abs() < 0.1);
        }
        // Field rotation of a few degrees over the pass.
        let roll = g[g.len() - 1].roll_deg - g[0].roll_deg;
        assert!((2.0..=8.0).contains(&roll), "{preset}: roll {roll}");
    }
    let reference = pass_geometry(&SimSpec::preset(Preset::Reference, 1));
    let (p0, p1) = (reference[0].phase_angle_deg, reference[31].phase_angle_deg);
    assert!((p0 - 40.0).abs() < 1.0 && (p1 - 70.0).abs() < 1.0, "phase {p0} → {p1}");
}

/// The truth of a simulated pass is the geometry, and the held-out frames are 4, 12, 20, 28.
#[test]
fn truth_matches_geometry_and_holds_out_one_in_eight() {
    let spec = SimSpec::preset(Preset::Tiny, 5);
    let pass = simulate(&spec);
    let heldout: Vec<usize> = pass.truth.frames.iter().filter(|t| t.heldout).map(|t| t.frame_idx).collect();
    assert_eq!(heldout, vec![4]);
    for (t, g) in pass.truth.frames.iter().zip(pass_geometry(&spec)) {
        assert_eq!(t.rotation_body_to_camera, g.rotation_body_to_camera());
        assert_eq!(t.view_dir_body, t.rotation_body_to_camera[2]);
        assert_eq!(t.time, spec.start_time.plus_seconds(2.0 * t.frame_idx as f64));
    }
    let reference = SimSpec::preset(Preset::Reference, 1);
    let held: Vec<usize> = (0..reference.n_frames).filter(|&k| reference.is_heldout(k)).collect();
    assert_eq!(held, vec![4, 12, 20, 28]);
}

/// (f) Hot pixels sit in the same place in every frame; cosmic rays land somewhere new each time.
#[test]
fn hot_pixels_are_fixed_and_cosmic_rays_are_not() {
    let mut spec = SimSpec::preset(Preset::Reference, 21);
    spec.n_frames = 6;
    spec.width = 128;
    spec.height = 128;
    spec.scene = Scene::default();
    spec.sensor.n_hot_pixels = 20;
    spec.sensor.cosmic_rays_per_frame = 5.0;
    let pass = simulate(&spec);
    let s = &spec.sensor;
    let sky_adu = s.bias_adu + s.sky_e_per_s * s.exposure_s / s.gain_e_per_adu;
    let sigma = ((s.sky_e_per_s * s.exposure_s + s.read_noise_e.powi(2)) / s.gain_e_per_adu.powi(2)).sqrt();
    let hot: std::collections::BTreeSet<usize> =
        pass.truth.hot_pixels.iter().map(|p| p.y as usize * spec.width + p.x as usize).collect();
    assert_eq!(hot.len(), 20);
    let mut cosmic_sets = Vec::new();
    for f in &pass.frames {
        let outliers: std::collections::BTreeSet<usize> =
            f.adu.iter().enumerate().filter(|(_, &a)| a as f64 > sky_adu + 8.0 * sigma).map(|(i, _)| i).collect();
        assert!(hot.is_subset(&outliers), "a hot pixel is missing from a frame");
        cosmic_sets.push(outliers.difference(&hot).copied().collect::<Vec<_>>());
    }
    assert!(cosmic_sets.iter().filter(|c| !c.is_empty()).count() >= 4, "cosmic rays: {cosmic_sets:?}");
    for i in 0..cosmic_sets.len() {
        for j in i + 1..cosmic_sets.len() {
            if !cosmic_sets[i].is_empty() {
                assert_ne!(cosmic_sets[i], cosmic_sets[j]);
            }
        }
    }
    // Hot pixels are sensor truth: another noise seed keeps them.
    let mut other = spec.clone();
    other.seed = 22;
    assert_eq!(simulate(&other).truth.hot_pixels, pass.truth.hot_pixels);
}

#[test]
fn same_seed_is_identical_and_another_seed_changes_only_the_noise() {
    let spec = SimSpec::preset(Preset::Tiny, 42);
    let a = simulate(&spec);
    let b = simulate(&spec);
    assert_eq!(a, b);
    let mut other = spec.clone();
    other.seed = 43;
    let c = simulate(&other);
    let mut truth_c = c.truth.clone();
    truth_c.spec.seed = 42;
    assert_eq!(truth_c, a.truth, "truth must not depend on the noise seed");
    let differing = a.frames[0].adu.iter().zip(&c.frames[0].adu).filter(|(x, y)| x != y).count();
    assert!(differing > a.frames[0].adu.len() * 9 / 10, "only {differing} pixels differ");
}

#[test]
fn presets_meet_their_brief() {
    for name in ["reference", "wide", "dim", "tiny", "overhead", "glint", "glint-wide", " Reference ", "GLINT-wide"] {
        let p: Preset = name.parse().unwrap();
        assert_eq!(p.name(), name.trim().to_ascii_lowercase());
    }
    assert!("huge".parse::<Preset>().is_err());

    let t0 = Instant::now();
    let tiny = simulate(&SimSpec::preset(Preset::Tiny, 1));
    let dt = t0.elapsed().as_secs_f64();
    println!("tiny simulate: {dt:.3} s");
    assert!(dt < 0.3, "tiny simulate took {dt} s");
    assert_eq!(tiny.frames.len(), 8);
    assert!(tiny.frames.iter().all(|f| f.width == 32 && f.height == 32 && f.adu.len() == 1024));

    let t0 = Instant::now();
    let spec = SimSpec::preset(Preset::Reference, 1);
    let reference = simulate(&spec);
    println!("reference simulate: {:.3} s", t0.elapsed().as_secs_f64());
    assert_eq!((reference.frames.len(), spec.width, spec.height), (32, 320, 256));
    for t in &reference.truth.frames {
        // The object spans ~40% of the width (the wings, foreshortened by the sweep).
        let cols: Vec<usize> =
            t.mask.iter().enumerate().filter(|(_, &m)| m == 1).map(|(i, _)| i % spec.width).collect();
        let span = cols.iter().max().unwrap() - cols.iter().min().unwrap() + 1;
        assert!((105..=135).contains(&span), "frame {}: {span} px across", t.frame_idx);
        assert!((15_000.0..=25_000.0).contains(&t.peak_signal_e), "peak {}", t.peak_signal_e);
        assert!((1.5..=3.5).contains(&t.psf_fwhm_px));
        assert!(reference.frames[t.frame_idx].adu.iter().all(|&a| a < 65535), "nothing saturates");
    }
    // Sub-arcsecond field: the telescope case satd is built for.
    assert!(spec.pixel_scale_arcsec() * spec.width as f64 / 3600.0 < 1.0);

    let dim = simulate(&SimSpec::preset(Preset::Dim, 1));
    for (d, r) in dim.truth.frames.iter().zip(&reference.truth.frames) {
        let ratio = r.peak_signal_e / d.peak_signal_e;
        assert!((ratio - 15.0).abs() < 0.01, "dim flux ratio {ratio}");
        assert!((10.0..=22.0).contains(&d.peak_snr), "dim peak SNR {}", d.peak_snr);
    }
}

#[test]
fn header_cards_are_consistent() {
    let spec = SimSpec::preset(Preset::Tiny, 1);
    let pass = simulate(&spec);
    let f = &pass.frames[3];
    let t = &pass.truth.frames[3];
    let card = |k: &str| f.cards.iter().find(|c| c.key == k).map(|c| c.value.clone());
    assert_eq!(card("DATE-OBS"), Some(HeaderValue::Str("2026-03-14T02:10:06.000".into())));
    assert_eq!(card("NORAD_ID"), Some(HeaderValue::Int(99001)));
    assert_eq!(card("OBJECT"), Some(HeaderValue::Str("SATD-SIM-1".into())));
    assert_eq!(card("FRAMEIDX"), Some(HeaderValue::Int(3)));
    assert_eq!(card("SATURATE"), Some(HeaderValue::Int(65535)));
    assert_eq!(card("IMAGETYP"), Some(HeaderValue::Str("object".into())));
    let Some(HeaderValue::Float(mjd)) = card("MJD-OBS") else { panic!("MJD-OBS") };
    assert!((mjd - (61113.0 + (2.0 * 3600.0 + 600.0 + 6.0) / 86400.0)).abs() < 1e-9, "MJD {mjd}");
    // Plate scale: one pixel subtends 1/ppm metres at the range.
    let (Some(HeaderValue::Float(scale)), Some(HeaderValue::Float(range))) = (card("PIXSCALE"), card("RANGE_KM"))
    else {
        panic!("PIXSCALE / RANGE_KM")
    };
    let metres_per_px = scale / 206_264.806_247 * range * 1e3;
    assert!((metres_per_px * t.pixels_per_metre - 1.0).abs() < 1e-9);
    for key in ["EXPTIME", "TELESCOP", "INSTRUME", "SITELAT", "SITELONG", "SITEELEV", "GAIN", "RDNOISE"] {
        assert!(card(key).is_some(), "{key} missing");
    }
}

#[test]
fn spec_and_truth_round_trip_through_json() {
    let spec = SimSpec::preset(Preset::Wide, 9);
    let text = serde_json::to_string(&spec).unwrap();
    let back: SimSpec = serde_json::from_str(&text).unwrap();
    assert_eq!(back, spec);
    assert!(back.validate().is_ok());
    let mut bad = spec.clone();
    bad.width = 0;
    assert!(bad.validate().is_err());
    // A cell grid survives too.
    assert!(text.contains("\"n_u\":6"));
    let _ = CellGrid { n_u: 1, n_v: 1, gap_fraction: 0.0, gap: Material::CELL_GAP };
}

/// The tiny pass written as FITS, SER and raw reads back through ingest with the same pixels and
/// times; the truth files match the in-memory truth.
#[test]
fn written_pass_reads_back_through_ingest() {
    let pass = simulate(&SimSpec::preset(Preset::Tiny, 1));
    let cfg = ReaderConfig::default();
    let dir = tempfile::tempdir().unwrap();

    let fits_dir = dir.path().join("fits");
    let written = write_pass(&pass, &fits_dir, OutputFormat::Fits).unwrap();
    assert_eq!(written.frame_files.len(), 8);
    let in_memory = pass.to_frames(&cfg);
    for ((path, f), m) in written.frame_files.iter().zip(&pass.frames).zip(&in_memory) {
        let frames = read_frames(path, &cfg).unwrap();
        assert_eq!(frames.len(), 1);
        let r = &frames[0];
        assert_eq!((r.width, r.height), (f.width, f.height));
        assert!(r.pixels.iter().zip(&f.adu).all(|(&p, &a)| p == a as f32), "{}: pixels differ", path.display());
        assert_eq!(r.meta.time, Some(f.time));
        assert_eq!(r.meta.target.as_deref(), Some("99001"));
        assert_eq!(r.meta.exposure_s, Some(0.05));
        assert_eq!(r.meta.gain_e_per_adu, Some(1.5));
        // The in-memory frames agree with what ingest read from disk.
        assert_eq!(m.pixels, r.pixels);
        assert_eq!((m.meta.time, &m.meta.target, m.meta.exposure_s), (r.meta.time, &r.meta.target, r.meta.exposure_s));
        assert_eq!(
            (m.meta.pixel_scale_arcsec, m.meta.fov_deg, m.meta.site),
            (r.meta.pixel_scale_arcsec, r.meta.fov_deg, r.meta.site)
        );
        assert!(m.meta.warnings.is_empty(), "{:?}", m.meta.warnings);
    }
    // Same seed, same bytes on disk.
    let again = dir.path().join("fits2");
    let written2 = write_pass(&simulate(&SimSpec::preset(Preset::Tiny, 1)), &again, OutputFormat::Fits).unwrap();
    for (a, b) in written.frame_files.iter().zip(&written2.frame_files) {
        assert_eq!(std::fs::read(a).unwrap(), std::fs::read(b).unwrap(), "{} differs between runs", a.display());
    }

    // Truth: JSON without images, clean/depth as float32 FITS, mask as PNG.
    let truth: Truth = serde_json::from_str(&std::fs::read_to_string(&written.truth_json).unwrap()).unwrap();
    assert_eq!(truth.frames.len(), 8);
    assert_eq!(truth.spec, pass.truth.spec);
    // serde_json's default float parser may miss the last bit.
    for (a, b) in truth.frames[2]
        .rotation_body_to_camera
        .iter()
        .flatten()
        .zip(pass.truth.frames[2].rotation_body_to_camera.iter().flatten())
    {
        assert!((a - b).abs() < 1e-15);
    }
    assert_eq!(truth.frames[2].file_name, "frame_002.fits");
    let clean = read_frames(&fits_dir.join("truth/clean/frame_002.fits"), &cfg).unwrap();
    assert_eq!(clean[0].pixels, pass.truth.frames[2].clean);
    let depth = read_frames(&fits_dir.join("truth/depth/frame_002.fits"), &cfg).unwrap();
    assert_eq!(depth[0].pixels, pass.truth.frames[2].depth);
    let mask = read_frames(&fits_dir.join("truth/mask/frame_002.png"), &cfg).unwrap();
    let mask_back: Vec<u8> = mask[0].pixels.iter().map(|&p| u8::from(p > 0.0)).collect();
    assert_eq!(mask_back, pass.truth.frames[2].mask);

    let ser_dir = dir.path().join("ser");
    let written = write_pass(&pass, &ser_dir, OutputFormat::Ser).unwrap();
    let frames = read_frames(&written.frame_files[0], &cfg).unwrap();
    assert_eq!(frames.len(), 8);
    for (r, f) in frames.iter().zip(&pass.frames) {
        assert!(r.pixels.iter().zip(&f.adu).all(|(&p, &a)| p == a as f32));
        assert_eq!(r.meta.time, Some(f.time));
    }

    let raw_dir = dir.path().join("raw");
    let written = write_pass(&pass, &raw_dir, OutputFormat::Raw).unwrap();
    for (path, f) in written.frame_files.iter().zip(&pass.frames) {
        let r = &read_frames(path, &cfg).unwrap()[0];
        assert!(r.pixels.iter().zip(&f.adu).all(|(&p, &a)| p == a as f32));
        assert_eq!(r.meta.time, Some(f.time));
        assert_eq!(r.meta.target.as_deref(), Some("99001"));
    }
    assert!("tiff".parse::<OutputFormat>().is_err());
}

/// The optional pinhole camera: the body origin still lands at object_center_px, and a plate
/// 5 m beyond it at 20 m from the camera appears 20/25 as large, at depth 5 m.
#[test]
fn pinhole_projection_scales_with_distance() {
    let (w, h) = (2.0, 1.6);
    let mut spec =
        bench_spec(Scene { parts: vec![facing_plate([0.0, 0.0, 5.0], w, h, Material::lambertian(0.5))] }, 0.0);
    spec.optics.projection = satd::sim::Projection::Pinhole { distance_m: 20.0 };
    let pass = simulate(&spec);
    let t = &pass.truth.frames[0];
    assert_eq!(t.camera_distance_m, Some(20.0));
    let expected = lambert_adu(&spec, 0.5, 1.0);
    // The plate is perpendicular to the axis and the sun head-on, so every ray sees cos i = 1.
    let area_px = t.clean.iter().map(|&v| v as f64).sum::<f64>() / expected;
    let scale = 10.0 * 20.0 / 25.0;
    let sampled = sampled_rect_area(&spec, w * scale, h * scale);
    assert!((area_px - sampled).abs() < 1e-6 * sampled, "area {area_px} vs {sampled}");
    assert!((area_px - w * h * scale * scale).abs() < w * scale, "area {area_px} px");
    for (d, m) in t.depth.iter().zip(&t.mask) {
        if *m == 1 {
            assert!((*d - 5.0).abs() < 1e-5);
        }
    }
    let g = &pass_geometry(&spec)[0];
    let corner = g.project(DVec3::new(1.0, 0.8, 5.0)).unwrap();
    assert!((corner.x - (32.0 + 8.0)).abs() < 1e-9 && (corner.y - (32.0 + 6.4)).abs() < 1e-9);
}

/// The thread count does not change a single bit: noise streams are per frame and row, and every
/// sum runs in a fixed order.
#[test]
fn output_is_independent_of_the_thread_count() {
    let spec = SimSpec::preset(Preset::Tiny, 77);
    let pool = rayon::ThreadPoolBuilder::new().num_threads(1).build().unwrap();
    let single = pool.install(|| simulate(&spec));
    let pool = rayon::ThreadPoolBuilder::new().num_threads(3).build().unwrap();
    let several = pool.install(|| simulate(&spec));
    assert_eq!(single, several);
}

/// SHA-256 of everything a simulated pass produces (frames, header cards, clean renders, depth,
/// masks and the truth as JSON), in frame order, as lowercase hex.
fn pass_digest(pass: &satd::sim::SimPass) -> String {
    use sha2::{Digest, Sha256};
    let mut h = Sha256::new();
    for (f, t) in pass.frames.iter().zip(&pass.truth.frames) {
        h.update(f.adu.iter().flat_map(|a| a.to_le_bytes()).collect::<Vec<u8>>());
        for c in &f.cards {
            h.update(format!("{}={};", c.key, c.value.to_text()));
        }
        h.update(t.clean.iter().flat_map(|v| v.to_bits().to_le_bytes()).collect::<Vec<u8>>());
        h.update(t.depth.iter().flat_map(|v| v.to_bits().to_le_bytes()).collect::<Vec<u8>>());
        h.update(&t.mask);
    }
    h.update(serde_json::to_string(&pass.truth).unwrap());
    h.finalize().iter().map(|b| format!("{b:02x}")).collect()
}

/// The reference pass is the acceptance scene and the other presets are benchmarked against it:
/// their frames and truth are pinned bit for bit, so a new material, preset or drift option
/// cannot move them.
#[test]
fn existing_presets_are_pinned_bit_for_bit() {
    let mut mismatches = Vec::new();
    for (preset, pinned) in [
        (Preset::Reference, "311a2c0be518e2c5c505a0f49c99f35fc1df28bb7a57808a8a1e7cd082396aaf"),
        (Preset::Wide, "d7ad6d818c16b7e31f152343c6ae48560d225bb56e076b62413296515832edff"),
        (Preset::Dim, "703d8feba3ac50fe12dfabe173e67480cad5257f3bb86f69949cbce79110c7c5"),
        (Preset::Tiny, "81d59e368b5293db9c5bbca451f3c6bdaa392829f714b92f3c1d484be165cbc3"),
        (Preset::Overhead, "de7bcff6443e6fd9f13c4e7622fde330e8dc2f1c2652839a7b4de70556e9c32e"),
    ] {
        let digest = pass_digest(&simulate(&SimSpec::preset(preset, 1)));
        println!("{preset} seed 1: {digest}");
        if digest != pinned {
            mismatches.push(format!("{preset}: {digest}"));
        }
    }
    assert!(mismatches.is_empty(), "changed: {mismatches:?}");
}

/// The brightest noise-free object pixel of every frame, ADU above bias and sky.
fn brightest_pixels(pass: &satd::sim::SimPass) -> Vec<f64> {
    pass.truth.frames.iter().map(|t| t.clean.iter().map(|&v| v as f64).fold(0.0, f64::max)).collect()
}

/// Which part (index into `spec.scene.parts`) each pixel centre of each frame sees first (`None`
/// off the object): the renderer's own rays cast against every part alone, nearest hit wins.
fn part_labels(spec: &SimSpec) -> Vec<Vec<Option<usize>>> {
    let parts: Vec<satd::sim::scene::CompiledScene> = spec
        .scene
        .parts
        .iter()
        .map(|p| satd::sim::scene::CompiledScene::new(&Scene { parts: vec![p.clone()] }))
        .collect();
    pass_geometry(spec)
        .iter()
        .map(|g| {
            (0..spec.width * spec.height)
                .map(|i| {
                    let (px, py) = ((i % spec.width) as f64 + 0.5, (i / spec.width) as f64 + 0.5);
                    let (o, d) = g.ray(px, py, 100.0);
                    let hits = parts
                        .iter()
                        .enumerate()
                        .filter_map(|(k, p)| Some((k, p.intersect(o, d, 0.0, f64::INFINITY)?.t)));
                    hits.min_by(|a, b| a.1.total_cmp(&b.1)).map(|(k, _)| k)
                })
                .collect()
        })
        .collect()
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    if v.is_empty() {
        f64::NAN
    } else {
        v[v.len() / 2]
    }
}

/// The GGX terms written out for the closed-form checks, independently of the library's own.
fn ggx_d(alpha: f64, cos_h: f64) -> f64 {
    let tan2 = (1.0 - cos_h * cos_h) / (cos_h * cos_h);
    alpha * alpha / (PI * cos_h.powi(4) * (alpha * alpha + tan2).powi(2))
}
fn ggx_g1(alpha: f64, c: f64) -> f64 {
    let tan2 = (1.0 - c * c) / (c * c);
    2.0 / (1.0 + (1.0 + alpha * alpha * tan2).sqrt())
}
fn schlick(f0: f64, c: f64) -> f64 {
    f0 + (1.0 - f0) * (1.0 - c).powi(5)
}

/// Clean ADU of the glinting cell material for incidence cosine `cos_l`, viewing cosine `cos_v`,
/// facet cosine `cos_h` and light-to-facet cosine `cos_d`, Earthshine included.
fn glint_cell_adu(spec: &SimSpec, cos_l: f64, cos_v: f64, cos_h: f64, cos_d: f64) -> f64 {
    let m = Material::GLINT_CELL;
    let lobe = m.microfacet.unwrap();
    let (a, f0) = (lobe.alpha, lobe.f0);
    let specular = ggx_d(a, cos_h) * ggx_g1(a, cos_l) * ggx_g1(a, cos_v) * schlick(f0, cos_d) / (4.0 * cos_l * cos_v);
    let diffuse = m.albedo / PI * (1.0 - schlick(f0, cos_l));
    let l = &spec.lighting;
    let radiance =
        l.sun_irradiance * cos_l * (diffuse + specular) + m.albedo * l.earthshine_irradiance / PI * (1.0 - f0);
    radiance * spec.sensor.flux_e_per_s * spec.sensor.exposure_s / spec.sensor.gain_e_per_adu
}

/// A rendered flat panel of polished cells: at the sun's mirror direction every pixel inside it
/// carries the closed-form GGX value (`D = 1/(πα²)`, Smith G, Schlick F) times the irradiance;
/// turned 5° off the bisector it carries the closed form there, about 16× fainter.
#[test]
fn glinting_panel_renders_the_closed_form_brdf() {
    let sun_tilt_deg = 40.0;
    let probe = bench_spec(Scene::default(), sun_tilt_deg);
    let g = &pass_geometry(&probe)[0];
    let (sun, to_eye) = (g.sun_dir, -g.view_dir);
    let bisector = (sun + to_eye).normalize();
    let mut values = Vec::new();
    for off_deg in [0.0f64, 5.0] {
        // The panel's normal turned `off_deg` from the bisector about body y, in the plane of the
        // sun and the line of sight; u = y and v = n × u keep u × v = n.
        let n = glam::DMat3::from_axis_angle(DVec3::Y, off_deg.to_radians()) * bisector;
        let panel = Part {
            name: "panel".into(),
            shape: Shape::Plate {
                center: [0.0; 3],
                u_axis: [0.0, 1.0, 0.0],
                v_axis: n.cross(DVec3::Y).to_array(),
                half_u: 1.0,
                half_v: 1.0,
                cells: None,
            },
            front: Material::GLINT_CELL,
            back: Material::GLINT_CELL,
        };
        let spec = bench_spec(Scene { parts: vec![panel] }, sun_tilt_deg);
        let t = &simulate(&spec).truth.frames[0];
        let h = bisector;
        let want = glint_cell_adu(&spec, n.dot(sun), n.dot(to_eye), n.dot(h), sun.dot(h));
        // Pixels well inside the 2 m panel (±8 px of its centre at 10 px/m, foreshortened).
        for row in 26..38 {
            for col in 26..38 {
                let v = t.clean[row * 64 + col] as f64;
                assert!((v - want).abs() <= 1e-5 * want, "{off_deg}° off: pixel ({col}, {row}) = {v}, want {want}");
            }
        }
        values.push(want);
    }
    // At the mirror direction the closed form is F·G₁²/(4πα²cos²i) of the irradiance: ~30×.
    let c = (0.5 * sun_tilt_deg).to_radians().cos();
    let lobe = Material::GLINT_CELL.microfacet.unwrap();
    assert!(
        (lobe.mirror_brdf(c) - ggx_d(0.05, 1.0) * ggx_g1(0.05, c).powi(2) * schlick(0.9, c) / (4.0 * c * c)).abs()
            < 1e-9
    );
    let fall = values[0] / values[1];
    assert!((12.0..=20.0).contains(&fall), "5° off the glint is {fall}× fainter");
}

/// The glint presets: the brightest object pixel changes by at least 50× along the pass with the
/// peak inside it and a few frames near it much brighter than the rest; the bus stays darker
/// than the wing; the peak is 25 000 e- and nothing saturates; the drift wanders to ±30 px.
#[test]
fn glint_presets_flash_over_a_dim_bus() {
    for (preset, sweep_deg, min_range) in [(Preset::Glint, 30.0, 50.0), (Preset::GlintWide, 60.0, 50.0)] {
        let spec = SimSpec::preset(preset, 1);
        assert!(spec.validate().is_ok(), "{preset}");
        assert_eq!((spec.n_frames, spec.width, spec.height), (32, 256, 256));
        let g = pass_geometry(&spec);
        let sweep = g[0].view_dir.dot(g[31].view_dir).clamp(-1.0, 1.0).acos().to_degrees();
        assert!((sweep - sweep_deg).abs() < 1e-9, "{preset}: sweep {sweep}°");

        let pass = simulate(&spec);
        let peaks = brightest_pixels(&pass);
        let (lo, hi) = (peaks.iter().copied().fold(f64::INFINITY, f64::min), peaks.iter().copied().fold(0.0, f64::max));
        let peak_frame = peaks.iter().position(|&p| p == hi).unwrap();
        let range = hi / lo;
        let bright: Vec<usize> = (0..32).filter(|&k| peaks[k] >= 0.5 * hi).collect();
        println!("{preset}: brightest pixel {lo:.1} → {hi:.1} ADU, range {range:.1}×, peak in frame {peak_frame}, frames above half the peak {bright:?}");
        assert!(range >= min_range, "{preset}: glint range {range}×");
        assert!((2..=29).contains(&peak_frame), "{preset}: the glint peaks in frame {peak_frame}, at the edge");
        assert!((2..=10).contains(&bright.len()), "{preset}: {} frames above half the peak", bright.len());
        assert!(bright.windows(2).all(|w| w[1] == w[0] + 1), "{preset}: one glint, not several: {bright:?}");

        // Bus and wing medians per frame, from the clean renders through the pixels each sees.
        let labels = part_labels(&spec);
        let part = |name: &str| spec.scene.parts.iter().position(|p| p.name == name).unwrap();
        let (bus, wing) = (part("bus"), part("wing"));
        for (k, t) in pass.truth.frames.iter().enumerate() {
            let median_of = |p: usize| {
                median(t.clean.iter().zip(&labels[k]).filter(|(_, l)| **l == Some(p)).map(|(&v, _)| v as f64).collect())
            };
            let (bus_median, wing_median) = (median_of(bus), median_of(wing));
            let glinting = peaks[k] >= 0.1 * hi;
            if glinting {
                assert!(10.0 * bus_median < wing_median, "{preset} frame {k}: bus {bus_median} vs wing {wing_median}");
            }
            // Darker than the wing throughout, even away from the glint.
            assert!(bus_median < wing_median, "{preset} frame {k}: bus {bus_median} vs wing {wing_median}");
            if k == peak_frame || k == 0 || k == 31 {
                println!("  frame {k:2}: bus median {bus_median:.1} ADU, wing median {wing_median:.1} ADU");
            }
        }

        let peak_e = pass.truth.frames.iter().map(|t| t.peak_signal_e).fold(0.0, f64::max);
        assert!((peak_e / 25_000.0 - 1.0).abs() < 0.01, "{preset}: glint peak {peak_e} e-");
        assert!(pass.frames.iter().all(|f| f.adu.iter().all(|&a| a < 65535)), "{preset}: a pixel saturates");

        let centre = [0.5 * spec.width as f64, 0.5 * spec.height as f64];
        let excursion = pass
            .truth
            .frames
            .iter()
            .map(|t| (t.object_center_px[0] - centre[0]).abs().max((t.object_center_px[1] - centre[1]).abs()))
            .fold(0.0, f64::max);
        assert!((excursion - 30.0).abs() < 1e-9, "{preset}: drift reaches {excursion} px");
        // Smooth: a guided mount does not jump.
        for w in pass.truth.frames.windows(2) {
            let step = (w[1].object_center_px[0] - w[0].object_center_px[0])
                .hypot(w[1].object_center_px[1] - w[0].object_center_px[1]);
            assert!(step < 12.0, "{preset}: the drift jumps {step} px at frame {}", w[1].frame_idx);
        }
        // The object stays in the frame: its mask never touches the border.
        for t in &pass.truth.frames {
            let (w, h) = (spec.width, spec.height);
            let border = (0..w).any(|i| t.mask[i] == 1 || t.mask[(h - 1) * w + i] == 1)
                || (0..h).any(|j| t.mask[j * w] == 1 || t.mask[j * w + w - 1] == 1);
            assert!(!border, "{preset} frame {}: the object leaves the frame", t.frame_idx);
        }
    }
}

/// Same seed, same bytes; another seed changes the noise and nothing of the truth.
#[test]
fn glint_pass_is_deterministic() {
    let spec = SimSpec::preset(Preset::Glint, 5);
    let a = simulate(&spec);
    assert_eq!(pass_digest(&a), pass_digest(&simulate(&spec)));
    let mut other = spec.clone();
    other.seed = 6;
    let b = simulate(&other);
    let mut truth_b = b.truth.clone();
    truth_b.spec.seed = 5;
    assert_eq!(truth_b, a.truth);
    assert_ne!(a.frames[10].adu, b.frames[10].adu);
    // The spec, microfacet lobe included, survives JSON.
    let text = serde_json::to_string(&spec).unwrap();
    assert!(text.contains("\"microfacet\":{\"alpha\":0.05,\"f0\":0.9}"), "{text}");
    // (Materials only: serde_json's default float parser may miss the last bit of the computed
    // wing orientation.)
    let back = serde_json::from_str::<SimSpec>(&text).unwrap();
    let materials = |s: &SimSpec| s.scene.parts.iter().map(|p| (p.front, p.back)).collect::<Vec<_>>();
    assert_eq!(materials(&back), materials(&spec));
    assert!(back.validate().is_ok());
}
