//! The in-memory frame every stage passes around: f32 pixels, a validity mask and the parsed metadata.
//!
//! Pixels are physical values (after BZERO/BSCALE for FITS), stored row-major with row 0 being the
//! first row stored in the file (for FITS that is y = 1, the bottom row in display convention). No
//! stage flips rows, so a pixel keeps its coordinates from file to output. This module holds plain
//! data only: it never reads or writes files.

use std::path::PathBuf;

use serde::{Deserialize, Serialize};

use crate::time::UtcTime;

/// One grayscale frame with its validity mask (`true` = usable pixel).
#[derive(Clone, Debug, PartialEq)]
pub struct Frame {
    pub width: usize,
    pub height: usize,
    pub pixels: Vec<f32>,
    pub valid: Vec<bool>,
    pub meta: FrameMeta,
}

/// A frame's shape and metadata without its pixels: what the catalog records of each frame.
#[derive(Clone, Debug, PartialEq)]
pub struct FrameInfo {
    pub width: usize,
    pub height: usize,
    pub meta: FrameMeta,
}

impl From<Frame> for FrameInfo {
    fn from(frame: Frame) -> FrameInfo {
        FrameInfo { width: frame.width, height: frame.height, meta: frame.meta }
    }
}

impl Frame {
    /// A frame with every pixel valid.
    pub fn new(width: usize, height: usize, pixels: Vec<f32>, meta: FrameMeta) -> Self {
        assert_eq!(pixels.len(), width * height, "pixel buffer does not match the frame size");
        let valid = vec![true; pixels.len()];
        Frame { width, height, pixels, valid, meta }
    }

    #[inline]
    pub fn idx(&self, x: usize, y: usize) -> usize {
        y * self.width + x
    }

    pub fn n_masked(&self) -> usize {
        self.valid.iter().filter(|v| !**v).count()
    }

    /// Minimum, maximum and mean over valid pixels, or `None` when no pixel is valid.
    pub fn valid_stats(&self) -> Option<PixelStats> {
        let mut n = 0usize;
        let (mut min, mut max, mut sum) = (f64::INFINITY, f64::NEG_INFINITY, 0.0f64);
        for (&p, &ok) in self.pixels.iter().zip(&self.valid) {
            if ok {
                let p = p as f64;
                n += 1;
                min = min.min(p);
                max = max.max(p);
                sum += p;
            }
        }
        (n > 0).then(|| PixelStats { n_valid: n, min, max, mean: sum / n as f64 })
    }
}

/// Statistics over the valid pixels of a frame.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct PixelStats {
    pub n_valid: usize,
    pub min: f64,
    pub max: f64,
    pub mean: f64,
}

/// Where a frame came from and how its samples were stored.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum SourceFormat {
    Fits,
    Ser,
    Raw,
    Png,
    Tiff,
}

/// The stored sample type, before conversion to f32.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum SampleType {
    U8,
    I16,
    U16,
    I32,
    U32,
    I64,
    F32,
    F64,
}

/// Observing site, geodetic.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Site {
    pub lat_deg: f64,
    pub lon_deg: f64,
    pub elev_m: Option<f64>,
}

/// Telescope pointing as recorded in the header, any subset.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Pointing {
    pub ra_deg: Option<f64>,
    pub dec_deg: Option<f64>,
    pub az_deg: Option<f64>,
    pub alt_deg: Option<f64>,
}

/// Where a preprocessed frame's pixels came from in its source frame, so cameras and `satd eval`
/// can map pixels back: source = offset + output_pixel * scale.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct CropRecord {
    pub x0: f64,
    pub y0: f64,
    pub window: usize,
    pub scale: f64,
}

/// Everything parsed from a frame's header or sidecar. Missing fields are `None`; disagreements and
/// absences a user should know about are in `warnings`, never failures.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct FrameMeta {
    pub path: PathBuf,
    /// Index of the frame inside its file (SER videos hold many; FITS and images hold one).
    pub index_in_file: u32,
    pub format: Option<SourceFormat>,
    pub sample_type: Option<SampleType>,
    /// FITS HDU (0 = primary) the image came from.
    pub hdu: Option<usize>,
    /// Mid- or start-of-exposure time in UTC, whatever the header gave.
    pub time: Option<UtcTime>,
    /// Which keyword(s) the time came from, e.g. "DATE-OBS" or "DATE-OBS+UT".
    pub time_source: Option<String>,
    /// Why the header's time keywords gave no time, when it had some (a time outside the years
    /// 0001-9999, a malformed date); the grouping names it when it rejects the frame.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub time_problem: Option<String>,
    pub mjd_obs: Option<f64>,
    /// Target string exactly as the header gave it (untrusted: sanitise before using in paths).
    pub target: Option<String>,
    pub target_key: Option<String>,
    pub exposure_s: Option<f64>,
    pub telescope: Option<String>,
    pub instrument: Option<String>,
    pub site: Option<Site>,
    /// OBSGEO-X/Y/Z in metres (ITRS), when given.
    pub obsgeo_m: Option<[f64; 3]>,
    pub pointing: Option<Pointing>,
    /// The target's two-line elements from the TLE1/TLE2 cards (trailing blanks removed), when
    /// both were present and parse; the orbit the ephemeris start propagates.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub tle: Option<[String; 2]>,
    pub pixel_scale_arcsec: Option<f64>,
    pub fov_deg: Option<f64>,
    /// Saturation level in physical units (SATURATE / DATAMAX), when given.
    pub saturation: Option<f64>,
    pub gain_e_per_adu: Option<f64>,
    pub read_noise_e: Option<f64>,
    /// Every header card as (keyword, value text), in file order, so outputs can carry them over.
    /// Shared: every plane of a FITS cube has the same header, and copying it per plane made a
    /// small file of many planes cost gigabytes.
    pub header: std::sync::Arc<[(String, String)]>,
    pub warnings: Vec<String>,
    /// Filled by preprocessing's crop + center + resize.
    pub crop: Option<CropRecord>,
}

impl FrameMeta {
    pub fn for_path(path: impl Into<PathBuf>) -> Self {
        FrameMeta { path: path.into(), ..Default::default() }
    }

    /// The raw text of a header card, by keyword (case-insensitive).
    pub fn card(&self, key: &str) -> Option<&str> {
        self.header.iter().find(|(k, _)| k.eq_ignore_ascii_case(key)).map(|(_, v)| v.as_str())
    }
}
