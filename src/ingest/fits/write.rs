//! FITS writers: 2-D images as one atomically renamed file, through `ffi`'s cfitsio calls. The
//! safe half lives here: the argument checks and the cfitsio file name (with its tile-compression
//! suffix); `ffi` holds the image description and which header keywords cfitsio writes itself.

use std::ffi::CString;
use std::path::Path;

use super::ffi::{self, ImageToWrite, Samples};
use super::FitsCompression;
use crate::ingest::{write_atomically, HeaderCard, IngestError};

/// Writes a 16-bit unsigned image (BITPIX 16, BZERO 32768, as cfitsio stores unsigned shorts),
/// optionally tile-compressed (then the image is HDU 1 behind an empty primary). Rows are written
/// in frame order, so reading the file back gives `pixels` exactly.
pub fn write_u16(
    path: &Path,
    width: usize,
    height: usize,
    pixels: &[u16],
    cards: &[HeaderCard],
    compress: Option<FitsCompression>,
) -> Result<(), IngestError> {
    check_len(path, width, height, pixels.len())?;
    write_image(path, &ImageToWrite { width, height, samples: Samples::U16(pixels), cards, compress })
}

/// Writes a float32 image (BITPIX −32), uncompressed (cfitsio's float compression is lossy).
pub fn write_f32(
    path: &Path,
    width: usize,
    height: usize,
    pixels: &[f32],
    cards: &[HeaderCard],
) -> Result<(), IngestError> {
    check_len(path, width, height, pixels.len())?;
    write_image(path, &ImageToWrite { width, height, samples: Samples::F32(pixels), cards, compress: None })
}

fn check_len(path: &Path, width: usize, height: usize, n: usize) -> Result<(), IngestError> {
    if width == 0 || height == 0 || width.checked_mul(height) != Some(n) {
        return Err(IngestError::Write {
            path: path.to_path_buf(),
            reason: format!("{n} pixels do not make a {width}x{height} image"),
        });
    }
    Ok(())
}

fn write_image(path: &Path, image: &ImageToWrite) -> Result<(), IngestError> {
    write_atomically(path, |tmp| {
        let tmp_str = tmp
            .to_str()
            .ok_or_else(|| IngestError::Write { path: path.to_path_buf(), reason: "path is not UTF-8".into() })?;
        let spec = match image.compress {
            Some(c) => format!("{tmp_str}[compress {}]", c.cfitsio_letter()),
            None => tmp_str.to_string(),
        };
        let c_name = CString::new(spec)
            .map_err(|_| IngestError::Write { path: path.to_path_buf(), reason: "path contains NUL".into() })?;
        ffi::create_image(path, &c_name, image)
    })
}

#[cfg(test)]
mod tests {
    use super::super::{check_complete, read};
    use super::*;
    use crate::frame::SampleType;
    use crate::ingest::{HeaderValue, ReaderConfig};

    fn cards() -> Vec<HeaderCard> {
        vec![
            HeaderCard::new("DATE-OBS", HeaderValue::Str("2026-12-15T03:03:11.250".into()))
                .with_comment("start of exposure"),
            HeaderCard::new("OBJECT", HeaderValue::Str("ISS (ZARYA) it's".into())),
            HeaderCard::new("NORAD_ID", HeaderValue::Int(25544)),
            HeaderCard::new("EXPTIME", HeaderValue::Float(0.012_345_678_901_234_567)),
            HeaderCard::new("TRACKING", HeaderValue::Bool(true)),
            HeaderCard::new("BITPIX", HeaderValue::Int(-64)),
            HeaderCard::new("HISTORY", HeaderValue::Str("written by satd tests".into())),
        ]
    }

    fn ramp_u16(w: usize, h: usize) -> Vec<u16> {
        (0..w * h).map(|i| ((i * 7919) % 65536) as u16).collect()
    }

    #[test]
    fn u16_round_trip_plain_and_every_compression() {
        let dir = tempfile::tempdir().unwrap();
        let (w, h) = (37, 23);
        let mut px = ramp_u16(w, h);
        px[0] = 0;
        px[1] = 65535;
        let cfg = ReaderConfig::default();
        for (name, comp) in [
            ("plain.fits", None),
            ("rice.fits.fz", Some(FitsCompression::Rice)),
            ("gzip.fits.fz", Some(FitsCompression::Gzip)),
            ("hcomp.fits.fz", Some(FitsCompression::Hcompress)),
        ] {
            let path = dir.path().join(name);
            write_u16(&path, w, h, &px, &cards(), comp).unwrap();
            let frames = read(&path, &cfg).unwrap();
            assert_eq!(frames.len(), 1, "{name}");
            let f = &frames[0];
            assert_eq!((f.width, f.height), (w, h), "{name}");
            let back: Vec<u16> = f.pixels.iter().map(|&p| p as u16).collect();
            assert_eq!(back, px, "{name}");
            assert!(f.valid.iter().all(|&v| v));
            assert_eq!(f.meta.sample_type, Some(SampleType::U16), "{name}");
            assert_eq!(f.meta.hdu, Some(if comp.is_some() { 1 } else { 0 }), "{name}");
            assert_eq!(f.meta.card("OBJECT"), Some("ISS (ZARYA) it's"));
            assert_eq!(f.meta.card("NORAD_ID"), Some("25544"));
            assert_eq!(f.meta.card("TRACKING"), Some("T"));
            assert_eq!(f.meta.target.as_deref(), Some("25544"));
            let exptime: f64 = f.meta.card("EXPTIME").unwrap().replace('E', "e").parse().unwrap();
            assert_eq!(exptime, 0.012_345_678_901_234_567);
            // The caller's BITPIX card must not override the real one.
            assert_eq!(f.meta.card("BITPIX"), if comp.is_some() { None } else { Some("16") });
            check_complete(&path).unwrap();
            assert!(!std::fs::read_dir(dir.path()).unwrap().any(|e| e
                .unwrap()
                .file_name()
                .to_string_lossy()
                .ends_with(".part")));
        }
    }

    #[test]
    fn plio_round_trip_high_and_low_samples() {
        // PLIO codes integers in 0..2^24; cfitsio handles the BZERO 32768 offset of unsigned
        // shorts, so samples on both sides of 32768 must come back exactly.
        let dir = tempfile::tempdir().unwrap();
        for (name, base) in [("high.fits.fz", 40000u16), ("low.fits.fz", 100)] {
            let path = dir.path().join(name);
            let px: Vec<u16> = (0..64 * 8).map(|i| (i % 50) as u16 + base).collect();
            write_u16(&path, 64, 8, &px, &[], Some(FitsCompression::Plio)).unwrap();
            let f = &read(&path, &ReaderConfig::default()).unwrap()[0];
            let back: Vec<u16> = f.pixels.iter().map(|&p| p as u16).collect();
            assert_eq!(back, px, "{name}");
        }
    }

    #[test]
    fn f32_round_trip_with_nan_masked() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("f.fits");
        let (w, h) = (5, 4);
        let mut px: Vec<f32> = (0..w * h).map(|i| i as f32 * 0.25 - 1.5).collect();
        px[7] = f32::NAN;
        px[3] = 1.0e-30;
        write_f32(&path, w, h, &px, &cards()).unwrap();
        let f = &read(&path, &ReaderConfig::default()).unwrap()[0];
        assert_eq!(f.meta.sample_type, Some(SampleType::F32));
        for (i, (&want, (&got, &valid))) in px.iter().zip(f.pixels.iter().zip(&f.valid)).enumerate() {
            assert_eq!(valid, i != 7, "pixel {i}");
            if valid {
                assert_eq!(got.to_bits(), want.to_bits(), "pixel {i}");
            }
        }
        assert_eq!(f.n_masked(), 1);
    }
}
