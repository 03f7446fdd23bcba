//! The ephemeris chain against independent references: GMST against erfa's gmst82 and a
//! textbook value, the sun against astropy's `get_sun`, the site against astropy's WGS84
//! `EarthLocation`, SGP4 against python-sgp4 (Vallado's code), and topocentric elevation,
//! azimuth, range and phase against astropy's full IAU chain (IERS UT1 and polar motion), all in
//! `tests/fixtures/ephemeris/values.json` (made by `make_fixtures.py` beside it). Then geometry
//! invariants of the per-frame body-frame cameras, header-driven errors, and the `overhead`
//! simulator preset: its truth is what the ephemeris computes from its own FITS headers.

use std::path::PathBuf;

use glam::{DMat3, DVec3};
use satd::ephemeris::{
    aspect_sweep_deg, gmst_rad, pass_ephemeris, sun_position_km, view_geometry, Attitude, EphemerisConfig,
    EphemerisError, ImageUp, Observer, Orbit, Tle, ViewGeometry, AU_KM,
};
use satd::frame::{FrameMeta, Site};
use satd::ingest::ReaderConfig;
use satd::sim::{self, Preset, SimSpec};
use satd::time::UtcTime;
use serde_json::Value;

fn fixtures() -> Value {
    let path = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/ephemeris/values.json");
    serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap()
}

fn time_of(case: &Value) -> UtcTime {
    let t = UtcTime::from_unix_us(case["unix_us"].as_i64().unwrap());
    // The fixture's Unix microseconds and its ISO string name the same instant.
    let iso = UtcTime::parse_iso(case["utc"].as_str().unwrap()).unwrap();
    assert!(t.seconds_since(iso).abs() < 1e-6, "{t} vs {iso}");
    t
}

fn vec3(v: &Value) -> DVec3 {
    DVec3::new(v[0].as_f64().unwrap(), v[1].as_f64().unwrap(), v[2].as_f64().unwrap())
}

fn angle_deg(a: DVec3, b: DVec3) -> f64 {
    a.normalize().dot(b.normalize()).clamp(-1.0, 1.0).acos().to_degrees()
}

fn overhead_orbit() -> (Orbit, Observer) {
    let [l1, l2] = sim::presets::OVERHEAD_TLE;
    let site = Observer::from_geodetic(20.7083, -156.2571, 3058.0).unwrap();
    (Orbit::new(&Tle::parse(l1, l2).unwrap()).unwrap(), site)
}

/// The overhead preset's frame times: 32 frames, 8 s apart, from 05:18:00.
fn overhead_times() -> Vec<UtcTime> {
    (0..32).map(|k| sim::presets::overhead_epoch().plus_seconds(8.0 * k as f64)).collect()
}

#[test]
fn gmst_matches_erfa_and_the_textbook() {
    let f = fixtures();
    for case in f["gmst"].as_array().unwrap() {
        let want = case["gmst_rad"].as_f64().unwrap();
        let got = gmst_rad(time_of(case));
        let diff = (got - want + std::f64::consts::PI).rem_euclid(std::f64::consts::TAU) - std::f64::consts::PI;
        assert!(diff.abs() < 1e-9, "{}: {got} vs erfa {want}", case["utc"]);
    }
    // Vallado, Fundamentals of Astrodynamics and Applications, Example 3-5: 1992-08-20 12:14 UT1.
    let t = UtcTime::from_civil(1992, 8, 20, 12, 14, 0.0).unwrap();
    assert!((gmst_rad(t).to_degrees() - 152.578_787_886).abs() < 1e-6, "{}", gmst_rad(t).to_degrees());
}

#[test]
fn sun_matches_astropy_to_a_hundredth_of_a_degree() {
    let f = fixtures();
    let mut worst: f64 = 0.0;
    for case in f["sun"].as_array().unwrap() {
        let got = sun_position_km(time_of(case));
        let err = angle_deg(got, vec3(&case["dir"]));
        worst = worst.max(err);
        assert!(err < 0.01, "{}: sun {err}° off astropy", case["utc"]);
        let want_km = case["distance_km"].as_f64().unwrap();
        assert!(
            (got.length() - want_km).abs() < 1e-4 * AU_KM,
            "{}: distance {} vs {want_km}",
            case["utc"],
            got.length()
        );
    }
    assert!(worst > 1e-5, "suspiciously exact: {worst}°");
}

#[test]
fn site_matches_astropy_wgs84() {
    let f = fixtures();
    for case in f["sites"].as_array().unwrap() {
        let (lat, lon, h) =
            (case["lat_deg"].as_f64().unwrap(), case["lon_deg"].as_f64().unwrap(), case["height_m"].as_f64().unwrap());
        let got = DVec3::from_array(Observer::from_geodetic(lat, lon, h).unwrap().ecef_m);
        let want = vec3(&case["ecef_m"]);
        assert!((got - want).length() < 1e-3, "({lat}, {lon}, {h}): {got} vs {want}");
        // And back: OBSGEO-X/Y/Z gives the same geodetic site.
        let back = Observer::from_ecef_m(want.to_array()).unwrap();
        assert!(
            (back.lat_deg - lat).abs() < 1e-9 && (back.lon_deg - lon).abs() < 1e-9 && (back.height_m - h).abs() < 1e-4
        );
    }
}

#[test]
fn propagation_and_topocentric_geometry_match_python_sgp4_and_astropy() {
    let f = fixtures();
    let (orbit, site) = overhead_orbit();
    let cases = f["overhead_pass"].as_array().unwrap();
    let times: Vec<UtcTime> = cases.iter().map(time_of).collect();
    let views = view_geometry(&orbit, &site, &times, &EphemerisConfig::default()).unwrap();
    for (case, v) in cases.iter().zip(&views) {
        let state = orbit.teme_state(v.time).unwrap();
        let dr = (state.position_km - vec3(&case["teme_km"])).length();
        let dv = (state.velocity_km_s - vec3(&case["teme_km_s"])).length();
        assert!(dr < 1e-3 && dv < 1e-6, "{}: TEME off python-sgp4 by {dr} km, {dv} km/s", case["utc"]);
        // GMST-only Earth rotation vs the IAU chain with UT1 and polar motion: a few millidegrees.
        let (el, az) = (case["elevation_deg"].as_f64().unwrap(), case["azimuth_deg"].as_f64().unwrap());
        assert!((v.elevation_deg - el).abs() < 0.01, "{}: elevation {} vs {el}", case["utc"], v.elevation_deg);
        let daz = ((v.azimuth_deg - az + 180.0).rem_euclid(360.0) - 180.0) * el.to_radians().cos();
        assert!(daz.abs() < 0.01, "{}: azimuth {} vs {az}", case["utc"], v.azimuth_deg);
        let range = case["range_km"].as_f64().unwrap();
        assert!((v.range_km - range).abs() < 0.05, "{}: range {} vs {range}", case["utc"], v.range_km);
        let phase = case["phase_deg"].as_f64().unwrap();
        assert!((v.phase_angle_deg - phase).abs() < 0.02, "{}: phase {} vs {phase}", case["utc"], v.phase_angle_deg);
    }
}

fn assert_rotation(r: &DMat3) {
    let should_be_identity = *r * r.transpose();
    assert!((should_be_identity - DMat3::IDENTITY).to_cols_array().iter().all(|e| e.abs() < 1e-12));
    assert!((r.determinant() - 1.0).abs() < 1e-12);
}

#[test]
fn overhead_pass_sweeps_past_a_hundred_degrees_in_an_orthonormal_nadir_frame() {
    let (orbit, site) = overhead_orbit();
    let views = view_geometry(&orbit, &site, &overhead_times(), &EphemerisConfig::default()).unwrap();
    let sweep = aspect_sweep_deg(&views);
    assert!((100.0..120.0).contains(&sweep), "aspect sweep {sweep}°");
    for v in &views {
        let r = v.rotation();
        assert_rotation(&r);
        let view = DVec3::from_array(v.view_dir_body);
        let sun = DVec3::from_array(v.sun_dir_body);
        // Row 2 is the line of sight; the quaternion is the same rotation.
        assert!((r.row(2) - view).length() < 1e-12);
        assert!((v.quaternion() * DVec3::X - r * DVec3::X).length() < 1e-9);
        // Phase = the angle between the two body-frame directions; aspect = LOS from body +z.
        assert!((angle_deg(sun, -view) - v.phase_angle_deg).abs() < 1e-9);
        assert!((angle_deg(-view, DVec3::Z) - v.aspect_angle_deg).abs() < 1e-9);
        assert!(v.sunlit && v.elevation_deg > 25.0, "{}: el {} sunlit {}", v.time, v.elevation_deg, v.sunlit);
    }
    // The satellite is seen ahead of it (body +x, its velocity) first and behind it last.
    let (first, last) = (DVec3::from_array(views[0].view_dir_body), DVec3::from_array(views[31].view_dir_body));
    assert!(-first.x > 0.5 && -last.x < -0.5, "{first} → {last}");
    // Closest approach near culmination, 78° high at 566 km (python-sgp4 + astropy: 78.37° at 05:20:04).
    let top = views.iter().max_by(|a, b| a.elevation_deg.total_cmp(&b.elevation_deg)).unwrap();
    assert!((top.elevation_deg - 78.2).abs() < 0.3 && (top.range_km - 566.5).abs() < 1.0, "{top:?}");
}

#[test]
fn inertial_attitude_differs_from_nadir_by_the_orbit_turn() {
    let (orbit, site) = overhead_orbit();
    let times = overhead_times();
    let nadir = view_geometry(&orbit, &site, &times, &EphemerisConfig::default()).unwrap();
    let cfg = EphemerisConfig { attitude: Attitude::Inertial, ..Default::default() };
    let inertial = view_geometry(&orbit, &site, &times, &cfg).unwrap();
    // 15.022 revolutions a day; the two agree at the middle frame.
    let rate_deg_s = 360.0 * orbit.tle().mean_motion_rev_per_day() / 86_400.0;
    let mid = times[16];
    for (n, i) in nadir.iter().zip(&inertial) {
        let turn = (n.rotation() * i.rotation().transpose()).to_cols_array();
        let angle = ((turn[0] + turn[4] + turn[8] - 1.0) / 2.0).clamp(-1.0, 1.0).acos().to_degrees();
        let want = rate_deg_s * n.time.seconds_since(mid).abs();
        assert!((angle - want).abs() < 0.01 * want + 1e-6, "{}: {angle}° vs {want}°", n.time);
        assert!((n.phase_angle_deg - i.phase_angle_deg).abs() < 1e-9 && n.range_km == i.range_km);
    }
    // A nadir-pointing satellite pitches with the line of sight, so an inertially fixed one turns
    // more in front of the telescope: by about the orbit's turn over the pass.
    let more = aspect_sweep_deg(&inertial) - aspect_sweep_deg(&nadir);
    assert!((more - rate_deg_s * 248.0).abs() < 1.0, "{more}°");
}

#[test]
fn image_up_choices_differ_by_the_parallactic_angle_about_the_line_of_sight() {
    let (orbit, site) = overhead_orbit();
    let times = overhead_times();
    let zen = view_geometry(&orbit, &site, &times, &EphemerisConfig::default()).unwrap();
    let cfg = EphemerisConfig { image_up: ImageUp::CelestialNorth, ..Default::default() };
    let north = view_geometry(&orbit, &site, &times, &cfg).unwrap();
    let mut spread = (f64::INFINITY, f64::NEG_INFINITY);
    for (z, n) in zen.iter().zip(&north) {
        // Camera_zenith = Rz(q) · camera_north: the same line of sight, rolled by q.
        let roll = z.rotation() * n.rotation().transpose();
        assert!((roll * DVec3::Z - DVec3::Z).length() < 1e-12);
        let q = (roll * DVec3::X).y.atan2((roll * DVec3::X).x).to_degrees();
        assert!((q.abs() - z.parallactic_angle_deg.abs()).abs() < 1e-9, "{q} vs {}", z.parallactic_angle_deg);
        spread = (spread.0.min(z.parallactic_angle_deg), spread.1.max(z.parallactic_angle_deg));
    }
    // The alt-az image rolls through a large angle on a high pass.
    assert!(spread.1 - spread.0 > 60.0, "{spread:?}");
}

fn meta_with(path: &str, t: Option<UtcTime>, tle: Option<[&str; 2]>) -> FrameMeta {
    let mut m = FrameMeta::for_path(path);
    m.time = t;
    m.tle = tle.map(|l| l.map(str::to_string));
    m.site = Some(Site { lat_deg: 20.7083, lon_deg: -156.2571, elev_m: Some(3058.0) });
    m
}

#[test]
fn pass_ephemeris_takes_tle_and_site_from_headers_or_a_catalog_and_names_what_is_missing() {
    let tle = sim::presets::OVERHEAD_TLE;
    let times = overhead_times();
    let metas: Vec<FrameMeta> =
        times.iter().enumerate().map(|(k, t)| meta_with(&format!("f{k}.fits"), Some(*t), Some(tle))).collect();
    let p = pass_ephemeris(&metas, None, &EphemerisConfig::default()).unwrap();
    assert_eq!((p.tle_source, p.tle.norad_id, p.views.len()), ("TLE1/TLE2", 99001, 32));
    assert!(p.aspect_sweep_deg > 100.0);

    // From a 3LE catalog by the target's NORAD id.
    let catalog = format!("0 SATD-SIM-1\n{}\n{}\n", tle[0], tle[1]);
    let mut bare: Vec<FrameMeta> = metas.iter().map(|m| FrameMeta { tle: None, ..m.clone() }).collect();
    bare.iter_mut().for_each(|m| m.target = Some("99001".into()));
    let c = pass_ephemeris(&bare, Some(&catalog), &EphemerisConfig::default()).unwrap();
    assert_eq!((c.tle_source, c.tle.name.as_deref()), ("catalog", Some("SATD-SIM-1")));
    assert_eq!(c.views[7].rotation_body_to_camera, p.views[7].rotation_body_to_camera);
    assert!(matches!(pass_ephemeris(&bare, None, &EphemerisConfig::default()), Err(EphemerisError::NoTle)));

    let mut no_time = metas.clone();
    no_time[3].time = None;
    let e = pass_ephemeris(&no_time, None, &EphemerisConfig::default()).unwrap_err();
    assert!(e.to_string().contains("f3.fits"), "{e}");

    let mut no_site = metas.clone();
    no_site.iter_mut().for_each(|m| m.site = None);
    assert!(matches!(pass_ephemeris(&no_site, None, &EphemerisConfig::default()), Err(EphemerisError::NoSite)));

    let stale: Vec<FrameMeta> = metas
        .iter()
        .map(|m| FrameMeta { time: m.time.map(|t| t.plus_seconds(30.0 * 86_400.0)), ..m.clone() })
        .collect();
    let e = pass_ephemeris(&stale, None, &EphemerisConfig::default()).unwrap_err();
    assert!(matches!(e, EphemerisError::StaleTle { .. }), "{e}");

    let mut mixed = metas.clone();
    let iss = [
        "1 25544U 98067A   08264.51782528 -.00002182  00000-0 -11606-4 0  2927",
        "2 25544  51.6416 247.4627 0006703 130.5360 325.0288 15.72125391563537",
    ];
    mixed[5].tle = Some(iss.map(str::to_string));
    assert!(matches!(pass_ephemeris(&mixed, None, &EphemerisConfig::default()), Err(EphemerisError::MixedTle { .. })));
}

/// The rotation angle between two body→camera rotations, degrees, from the Frobenius norm of
/// their difference (2√2·sin(θ/2)), which unlike acos of the trace keeps its digits near zero.
fn rotation_gap_deg(a: &[[f64; 3]; 3], b: &[[f64; 3]; 3]) -> f64 {
    let d2: f64 = (0..3).flat_map(|i| (0..3).map(move |j| (a[i][j] - b[i][j]).powi(2))).sum();
    (2.0 * (d2.sqrt() / 8f64.sqrt()).min(1.0).asin()).to_degrees()
}

#[test]
fn overhead_preset_truth_is_what_the_ephemeris_reads_from_its_fits_headers() {
    // The overhead geometry at a tiny frame size: the geometry does not depend on it.
    let mut spec = SimSpec::preset(Preset::Overhead, 3);
    assert!(spec.validate().is_ok());
    spec.width = 24;
    spec.height = 20;
    spec.optics.supersample = 1;
    let pass = sim::simulate(&spec);
    let dir = tempfile::tempdir().unwrap();
    let written = sim::write_pass(&pass, dir.path(), sim::OutputFormat::Fits).unwrap();
    let cfg = ReaderConfig::default();
    let metas: Vec<FrameMeta> =
        written.frame_files.iter().map(|f| satd::ingest::read_frames(f, &cfg).unwrap().remove(0).meta).collect();
    // The 69-character TLE lines survive the FITS long-string (CONTINUE) cards.
    assert_eq!(metas[0].tle.as_ref().map(|l| l[1].as_str()), Some(sim::presets::OVERHEAD_TLE[1]));
    assert!(metas[0].obsgeo_m.is_some() && metas[0].warnings.is_empty(), "{:?}", metas[0].warnings);

    let eph = pass_ephemeris(&metas, None, &spec.orbit.as_ref().unwrap().ephemeris_config()).unwrap();
    for (v, t) in eph.views.iter().zip(&pass.truth.frames) {
        let gap = rotation_gap_deg(&v.rotation_body_to_camera, &t.rotation_body_to_camera);
        assert!(gap < 1e-7, "frame {}: ephemeris start {gap}° from truth", t.frame_idx);
        assert!((v.range_km - t.range_km).abs() < 1e-6 && (v.phase_angle_deg - t.phase_angle_deg).abs() < 1e-6);
    }
    assert!(eph.aspect_sweep_deg > 100.0, "{}", eph.aspect_sweep_deg);
    let phases: Vec<f64> = pass.truth.frames.iter().map(|t| t.phase_angle_deg).collect();
    let (lo, hi) = phases.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &p| (a.min(p), b.max(p)));
    assert!(lo > 55.0 && hi < 95.0, "phase {lo}..{hi}");
}

#[test]
fn wide_preset_sweeps_ninety_degrees_without_an_ephemeris() {
    let spec = SimSpec::preset(Preset::Wide, 1);
    assert!(spec.orbit.is_none());
    let g = sim::pass_geometry(&spec);
    let views: Vec<ViewGeometry> = g
        .iter()
        .map(|f| ViewGeometry {
            time: f.time,
            rotation_body_to_camera: f.rotation_body_to_camera(),
            view_dir_body: f.view_dir.to_array(),
            sun_dir_body: f.sun_dir.to_array(),
            aspect_angle_deg: 0.0,
            aspect_azimuth_deg: 0.0,
            phase_angle_deg: f.phase_angle_deg,
            range_km: f.range_km,
            elevation_deg: 0.0,
            azimuth_deg: 0.0,
            parallactic_angle_deg: 0.0,
            sunlit: true,
            tle_age_days: 0.0,
        })
        .collect();
    assert!((aspect_sweep_deg(&views) - 90.0).abs() < 1e-9);
    // No TLE in its headers: the ephemeris start has nothing to go on.
    let metas: Vec<FrameMeta> = sim::simulate(&SimSpec { width: 8, height: 8, ..SimSpec::preset(Preset::Wide, 1) })
        .to_frames(&ReaderConfig::default())
        .into_iter()
        .map(|f| f.meta)
        .collect();
    assert!(metas.iter().all(|m| m.tle.is_none()));
    assert!(matches!(pass_ephemeris(&metas, None, &EphemerisConfig::default()), Err(EphemerisError::NoTle)));
}

#[test]
fn overhead_pass_written_as_ser_keeps_its_tle_and_site_and_gives_the_fits_geometry() {
    // The SER header cannot hold a TLE or a site: the simulator's `pass.toml` sidecar carries them.
    let mut spec = SimSpec::preset(Preset::Overhead, 5);
    spec.width = 24;
    spec.height = 20;
    spec.optics.supersample = 1;
    let pass = sim::simulate(&spec);
    let dir = tempfile::tempdir().unwrap();
    let cfg = ReaderConfig::default();
    let fits = sim::write_pass(&pass, &dir.path().join("fits"), sim::OutputFormat::Fits).unwrap();
    let ser = sim::write_pass(&pass, &dir.path().join("ser"), sim::OutputFormat::Ser).unwrap();
    assert_eq!(ser.frame_files.len(), 1);
    let sidecar = std::fs::read_to_string(dir.path().join("ser/pass.toml")).unwrap();
    // Only cards that hold for every frame of the video are in it.
    assert!(sidecar.contains("TLE1 = ") && !sidecar.contains("FRAMEIDX") && !sidecar.contains("RANGE_KM"), "{sidecar}");

    let fits_metas: Vec<FrameMeta> =
        fits.frame_files.iter().map(|f| satd::ingest::read_frames(f, &cfg).unwrap().remove(0).meta).collect();
    let ser_metas: Vec<FrameMeta> =
        satd::ingest::read_frames(&ser.frame_files[0], &cfg).unwrap().into_iter().map(|f| f.meta).collect();
    assert_eq!(ser_metas.len(), 32);
    for (s, f) in ser_metas.iter().zip(&fits_metas) {
        assert_eq!(s.tle.as_ref().map(|l| [l[0].as_str(), l[1].as_str()]), Some(sim::presets::OVERHEAD_TLE));
        assert_eq!((s.tle.as_ref(), s.obsgeo_m, s.site), (f.tle.as_ref(), f.obsgeo_m, f.site));
        assert_eq!((s.time, s.target.as_deref(), s.exposure_s), (f.time, Some("99001"), f.exposure_s));
        assert!(s.warnings.is_empty(), "frame {}: {:?}", s.index_in_file, s.warnings);
    }

    let geometry = spec.orbit.as_ref().unwrap().ephemeris_config();
    let from_fits = pass_ephemeris(&fits_metas, None, &geometry).unwrap();
    let from_ser = pass_ephemeris(&ser_metas, None, &geometry).unwrap();
    assert_eq!((from_ser.tle_source, from_ser.observer), (from_fits.tle_source, from_fits.observer));
    for ((s, f), t) in from_ser.views.iter().zip(&from_fits.views).zip(&pass.truth.frames) {
        assert_eq!(s.time, f.time);
        assert!(rotation_gap_deg(&s.rotation_body_to_camera, &f.rotation_body_to_camera) < 1e-9);
        assert!(rotation_gap_deg(&s.rotation_body_to_camera, &t.rotation_body_to_camera) < 1e-7, "{}", t.frame_idx);
        assert!((s.range_km - t.range_km).abs() < 1e-6 && (s.phase_angle_deg - f.phase_angle_deg).abs() < 1e-12);
    }
    assert!(
        (from_ser.aspect_sweep_deg - from_fits.aspect_sweep_deg).abs() < 1e-12 && from_ser.aspect_sweep_deg > 100.0
    );
}
