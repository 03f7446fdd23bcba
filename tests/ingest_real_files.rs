//! Real FITS files from the astropy and ccdproc wheels (tests/data/README.md) read by satd's
//! readers and compared with what astropy sees (tests/data/expectations.json, written by
//! scripts/make_fits_expectations.py): HDU choice, shapes exactly, masked counts exactly, pixel
//! statistics and sample pixels to 1e-6 relative, and the parsed times. Plus the two files that
//! must be refused, with their reasons.

use std::path::{Path, PathBuf};

use satd::ingest::{self, IngestError, ReaderConfig};
use satd::time::UtcTime;
use serde_json::Value;

fn data(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data").join(name)
}

fn expectations() -> serde_json::Map<String, Value> {
    let text = std::fs::read_to_string(data("expectations.json")).expect("tests/data/expectations.json");
    match serde_json::from_str(&text).expect("valid JSON") {
        Value::Object(map) => map,
        _ => panic!("expectations.json is not an object"),
    }
}

fn close(a: f64, b: f64) -> bool {
    (a - b).abs() <= 1e-6 * a.abs().max(b.abs()).max(1.0)
}

#[test]
fn every_readable_fixture_matches_astropy() {
    let cfg = ReaderConfig::default();
    let mut checked = 0;
    for (name, want) in expectations() {
        if want.get("reject").is_some() {
            continue;
        }
        let path = data(&name);
        let frames = ingest::read_frames(&path, &cfg).unwrap_or_else(|e| panic!("{name}: {e}"));
        assert_eq!(frames.len() as u64, want["n_frames"].as_u64().unwrap(), "{name}: frames");
        let f = &frames[0];
        assert_eq!(f.meta.hdu, want["hdu"].as_u64().map(|h| h as usize), "{name}: hdu");
        assert_eq!(f.width as u64, want["width"].as_u64().unwrap(), "{name}: width");
        assert_eq!(f.height as u64, want["height"].as_u64().unwrap(), "{name}: height");

        let report = ingest::inspect(&path, &cfg);
        assert!(report.ok, "{name}: {:?}", report.reason);
        assert_eq!(report.n_masked.unwrap() as u64, want["n_masked"].as_u64().unwrap(), "{name}: n_masked");
        for key in ["min", "max", "mean"] {
            let got = match key {
                "min" => report.min,
                "max" => report.max,
                _ => report.mean,
            };
            match want[key].as_f64() {
                Some(w) => assert!(close(got.unwrap(), w), "{name}: {key} {got:?} vs astropy {w}"),
                None => assert!(got.is_none(), "{name}: {key} should be absent (no valid pixel)"),
            }
        }
        // Row order: row 0 is the first row stored in the file. Masked pixels hold 0 by
        // convention, so only valid ones are compared.
        let row0: Vec<f64> = want["row0_first5"].as_array().unwrap().iter().map(|v| v.as_f64().unwrap()).collect();
        for (i, w) in row0.iter().enumerate() {
            if f.valid[i] {
                assert!(close(f.pixels[i] as f64, *w), "{name}: row 0 pixel {i}: {} vs {w}", f.pixels[i]);
            }
        }
        let last: Vec<f64> = want["last_row_last5"].as_array().unwrap().iter().map(|v| v.as_f64().unwrap()).collect();
        let n = f.pixels.len();
        for (i, w) in last.iter().enumerate() {
            let at = n - last.len() + i;
            if f.valid[at] {
                let p = f.pixels[at] as f64;
                assert!(close(p, *w), "{name}: last row pixel {i}: {p} vs {w}");
            }
        }
        match want["time_iso"].as_str() {
            Some(iso) => assert_eq!(f.meta.time, Some(UtcTime::parse_iso(iso).unwrap()), "{name}: time"),
            None => assert!(f.meta.time.is_none(), "{name}: unexpected time {:?}", f.meta.time),
        }
        if let Some(mjd) = want["MJD-OBS"].as_f64() {
            assert_eq!(f.meta.mjd_obs, Some(mjd), "{name}: MJD-OBS");
        }
        match want["OBJECT"].as_str() {
            Some(obj) => {
                assert_eq!(f.meta.card("OBJECT"), Some(obj), "{name}: OBJECT card");
                assert_eq!(f.meta.target.as_deref(), Some(obj), "{name}: target");
            }
            None => assert!(
                f.meta.warnings.iter().any(|w| w.starts_with("no target keyword")),
                "{name}: {:?}",
                f.meta.warnings
            ),
        }
        ingest::check_complete(&path).unwrap_or_else(|e| panic!("{name}: check_complete: {e}"));
        checked += 1;
    }
    assert_eq!(checked, 12);
}

#[test]
fn compressed_m13_variants_decode_identically_to_the_plain_file() {
    let cfg = ReaderConfig::default();
    let plain = &ingest::read_frames(&data("m13.fits"), &cfg).unwrap()[0];
    for name in ["m13_rice.fits", "m13_gzip.fits", "m13_plio.fits", "m13_hcomp.fits", "m13.fits.gz"] {
        let f = &ingest::read_frames(&data(name), &cfg).unwrap()[0];
        assert_eq!(f.pixels, plain.pixels, "{name}");
        assert_eq!(f.valid, plain.valid, "{name}");
    }
}

#[test]
fn fixed_1890_warns_that_date_obs_and_float32_mjd_disagree() {
    let f = &ingest::read_frames(&data("fixed-1890.fits"), &ReaderConfig::default()).unwrap()[0];
    // DATE-OBS 10:33:45.368; MJD-OBS 55820.44140625 = 10:35:37.500: 112.132 s apart.
    assert!(
        f.meta.warnings.iter().any(|w| w.contains("DATE-OBS and MJD-OBS disagree by 112.132 s")),
        "{:?}",
        f.meta.warnings
    );
    assert_eq!(f.meta.time_source.as_deref(), Some("DATE-OBS"));
    assert_eq!(f.meta.sample_type, Some(satd::frame::SampleType::U16));
    assert_eq!(f.meta.exposure_s, Some(50.0));
}

#[test]
fn test0_legacy_date_combines_with_time_obs() {
    let f = &ingest::read_frames(&data("test0.fits"), &ReaderConfig::default()).unwrap()[0];
    assert_eq!(f.meta.time.unwrap().to_iso(), "1994-05-19T15:41:16.000000Z");
    assert_eq!(f.meta.time_source.as_deref(), Some("DATE-OBS+TIME-OBS"));
    // The image is in HDU 1; DATE-OBS is inherited from the primary header.
    assert_eq!(f.meta.hdu, Some(1));
}

#[test]
fn a8280271_date_only_plus_ut_and_detector_keywords() {
    let f = &ingest::read_frames(&data("a8280271.fits"), &ReaderConfig::default()).unwrap()[0];
    assert_eq!(f.meta.time.unwrap().to_iso(), "2013-07-13T00:57:33.000000Z");
    assert_eq!(f.meta.time_source.as_deref(), Some("DATE-OBS+UT"));
    assert_eq!(f.meta.target.as_deref(), Some("rf0420"));
    assert_eq!(f.meta.target_key.as_deref(), Some("OBJECT"));
    assert_eq!(f.meta.gain_e_per_adu, Some(1.9));
    assert_eq!(f.meta.read_noise_e, Some(5.0));
    assert_eq!(f.meta.exposure_s, Some(150.04));
    assert_eq!(f.meta.sample_type, Some(satd::frame::SampleType::U16));
    // MJD-OBS here is the date's midnight, 57 min before DATE-OBS + UT: a warning, not a failure.
    assert!(f.meta.warnings.iter().any(|w| w.contains("disagree by 3453.000 s")), "{:?}", f.meta.warnings);
}

fn rejection(name: &str) -> IngestError {
    match ingest::read_frames(&data(name), &ReaderConfig::default()) {
        Ok(_) => panic!("{name} must be rejected"),
        Err(e) => e,
    }
}

#[test]
fn random_groups_and_simple_false_are_rejected_with_their_reason() {
    let e = rejection("random_groups.fits");
    assert_eq!(e.reason(), "random groups FITS is not an image");
    assert_eq!(e.path(), data("random_groups.fits"));
    let e = rejection("header_with_time.fits");
    assert_eq!(e.reason(), "SIMPLE = F: not a standard FITS file");
    let report = ingest::inspect(&data("header_with_time.fits"), &ReaderConfig::default());
    assert!(!report.ok);
    assert_eq!(report.reason.as_deref(), Some("SIMPLE = F: not a standard FITS file"));
}

#[test]
fn inspect_json_has_the_documented_fields() {
    let report = ingest::inspect(&data("scale.fits"), &ReaderConfig::default());
    let v = serde_json::to_value(&report).unwrap();
    for key in [
        "path", "ok", "reason", "hdu", "width", "height", "n_masked", "min", "max", "mean", "meta", "dtype", "n_frames",
    ] {
        assert!(v.get(key).is_some(), "missing {key} in {v}");
    }
    assert_eq!(v["dtype"], "i16");
    assert_eq!(v["width"], 20);
    assert_eq!(v["height"], 21);
}

/// A pass of 200 frames that all live in one SER video is loaded with one decode of the file,
/// not one per frame: loading the pass costs what one decode costs (measured 0.98-1.01×),
/// where a decode per frame would cost 200×.
#[test]
fn a_pass_held_in_one_ser_video_decodes_it_once() {
    use satd::catalog::{FrameRecord, FrameStatus};
    use satd::group::PassId;
    use satd::ingest::ser::{self, SerInfo};
    use satd::pipeline::{load_frames, PassInput};
    use std::time::Instant;
    const N: usize = 200;
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("video.ser");
    let frames: Vec<Vec<u16>> =
        (0..N).map(|k| (0..128 * 128).map(|i| ((i * 7 + k * 13) % 4000) as u16).collect()).collect();
    ser::write(&path, 128, 128, &frames, None, &SerInfo::default()).unwrap();
    let reader = ReaderConfig::default();
    let start = UtcTime::parse_iso("2026-03-14T02:10:00").unwrap();
    let input = PassInput {
        pass_id: PassId::new("SAT-A", start),
        target: "SAT-A".to_string(),
        frames: (0..N)
            .map(|k| FrameRecord {
                id: k as i64 + 1,
                path: path.clone(),
                frame_in_file: k as u32,
                sha256: "0".repeat(64),
                format: Some("ser".to_string()),
                width: 128,
                height: 128,
                time: Some(start.plus_seconds(k as f64)),
                target: Some("SAT-A".to_string()),
                status: FrameStatus::Ok,
                reason: None,
                meta_json: "{}".to_string(),
            })
            .collect(),
    };
    // The faster of three tries each, so a busy machine slows both alike.
    let best = |f: &dyn Fn()| {
        (0..3)
            .map(|_| {
                let t = Instant::now();
                f();
                t.elapsed().as_secs_f64()
            })
            .fold(f64::MAX, f64::min)
    };
    let one_decode = best(&|| assert_eq!(ingest::read_frames(&path, &reader).unwrap().len(), N));
    let pass = best(&|| {
        let loaded = load_frames(&input, &reader).unwrap();
        assert_eq!(loaded.len(), N);
        assert_eq!(loaded[N - 1].pixels[1], ((7 + (N - 1) * 13) % 4000) as f32);
    });
    println!("one decode {one_decode:.4} s, the whole pass {pass:.4} s ({:.2}×)", pass / one_decode);
    assert!(pass < 10.0 * one_decode, "the pass took {pass:.3} s, one decode {one_decode:.3} s");
}
