//! Headerless `.raw` frames (16-bit, or 8-bit, samples row after row) described by a TOML sidecar,
//! and the sidecar format itself, which PNG/TIFF frames may carry too.
//!
//! The sidecar of `frame.raw` is `frame.toml` or `frame.raw.toml`:
//! ```toml
//! width = 1960
//! height = 920
//! endianness = "little"        # or "big"
//! bit_depth = 16               # optional, 16 (default) or 8
//! time = "2026-12-15T03:03:11.250Z"   # optional, ISO 8601 UTC (a TOML datetime also works)
//! target = "25544"             # optional
//! exposure_s = 0.01            # optional
//! GAIN = 1.2                   # any other key is kept as a header card (and parsed like one)
//! ```
//! The raw file must hold exactly width·height·bytes; there is no header to check against, so the
//! size is the only structural evidence of a complete frame. This module does not guess shapes from
//! sizes and never reads a raw file without its sidecar.

use std::io::Read;
use std::path::{Path, PathBuf};

use super::{
    header, make_frame, write_atomically, write_bytes_atomically, HeaderValue, IngestError, ReadLimits, ReaderConfig,
};
use crate::frame::{Frame, FrameMeta, SampleType, SourceFormat};
use crate::time::UtcTime;

/// Byte order of 16-bit samples.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum Endianness {
    #[default]
    Little,
    Big,
}

/// The contents of a TOML sidecar.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct RawSidecar {
    pub width: usize,
    pub height: usize,
    pub endianness: Endianness,
    /// 16 (default) or 8 bits per sample.
    pub bit_depth: u32,
    pub time: Option<UtcTime>,
    pub target: Option<String>,
    pub exposure_s: Option<f64>,
    /// Every other key, kept as a header card (keys as written; readers compare case-insensitively).
    pub extra: Vec<(String, HeaderValue)>,
}

impl RawSidecar {
    pub fn new(width: usize, height: usize) -> Self {
        RawSidecar { width, height, bit_depth: 16, ..Default::default() }
    }

    fn bytes_per_sample(&self) -> usize {
        if self.bit_depth == 8 {
            1
        } else {
            2
        }
    }

    /// Data bytes the raw file must hold; `None` on overflow.
    pub fn data_len(&self) -> Option<u64> {
        (self.width as u64).checked_mul(self.height as u64)?.checked_mul(self.bytes_per_sample() as u64)
    }

    /// The TOML text.
    pub fn to_toml(&self) -> String {
        let mut t = toml::Table::new();
        t.insert("width".into(), toml::Value::Integer(self.width as i64));
        t.insert("height".into(), toml::Value::Integer(self.height as i64));
        let e = if self.endianness == Endianness::Little { "little" } else { "big" };
        t.insert("endianness".into(), toml::Value::String(e.into()));
        t.insert("bit_depth".into(), toml::Value::Integer(i64::from(if self.bit_depth == 8 { 8 } else { 16 })));
        if let Some(time) = self.time {
            t.insert("time".into(), toml::Value::String(time.to_iso()));
        }
        if let Some(target) = &self.target {
            t.insert("target".into(), toml::Value::String(target.clone()));
        }
        if let Some(x) = self.exposure_s {
            t.insert("exposure_s".into(), toml::Value::Float(x));
        }
        for (k, v) in &self.extra {
            let value = match v {
                HeaderValue::Str(s) => toml::Value::String(s.clone()),
                HeaderValue::Int(i) => toml::Value::Integer(*i),
                HeaderValue::Float(f) => toml::Value::Float(*f),
                HeaderValue::Bool(b) => toml::Value::Boolean(*b),
            };
            t.insert(k.clone(), value);
        }
        toml::to_string(&t).unwrap_or_default()
    }

    /// Parses sidecar text. With `require_shape` (raw frames) width and height must be present;
    /// image frames take their shape from the image and only check it when given.
    pub fn parse(text: &str, sidecar_path: &Path, require_shape: bool) -> Result<RawSidecar, IngestError> {
        let name = sidecar_path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
        let bad = |reason: String| IngestError::Sidecar {
            path: sidecar_path.to_path_buf(),
            reason: format!("sidecar {name}: {reason}"),
        };
        let table: toml::Table =
            text.parse().map_err(|e: toml::de::Error| bad(format!("not valid TOML: {}", e.message())))?;
        let mut sc = RawSidecar { bit_depth: 16, ..Default::default() };
        let dim = |key: &str| -> Result<Option<usize>, IngestError> {
            match table.get(key) {
                None => Ok(None),
                Some(toml::Value::Integer(i)) if *i > 0 && *i <= 1 << 20 => Ok(Some(*i as usize)),
                Some(v) => Err(bad(format!("'{key}' = {v} is not a positive integer up to 2^20"))),
            }
        };
        match (dim("width")?, dim("height")?) {
            (Some(w), Some(h)) => (sc.width, sc.height) = (w, h),
            (None, _) if require_shape => return Err(bad("missing key 'width'".into())),
            (_, None) if require_shape => return Err(bad("missing key 'height'".into())),
            (Some(_), None) | (None, Some(_)) => return Err(bad("give both 'width' and 'height' or neither".into())),
            (None, None) => {}
        }
        for (key, value) in &table {
            match key.as_str() {
                "width" | "height" => {}
                "endianness" => {
                    sc.endianness = match value.as_str() {
                        Some("little") => Endianness::Little,
                        Some("big") => Endianness::Big,
                        _ => return Err(bad(format!("'endianness' = {value} must be \"little\" or \"big\""))),
                    }
                }
                "bit_depth" => {
                    sc.bit_depth = match value.as_integer() {
                        Some(16) => 16,
                        Some(8) => 8,
                        _ => return Err(bad(format!("'bit_depth' = {value} must be 16 or 8"))),
                    }
                }
                "time" => {
                    let text = match value {
                        toml::Value::String(s) => s.clone(),
                        toml::Value::Datetime(d) => d.to_string(),
                        _ => return Err(bad(format!("'time' = {value} is not a date-time"))),
                    };
                    let t = UtcTime::parse_iso(&text).map_err(|e| bad(format!("'time': {e}")))?;
                    sc.time = Some(t);
                }
                "target" => {
                    sc.target = Some(match value {
                        toml::Value::String(s) => s.clone(),
                        toml::Value::Integer(i) => i.to_string(),
                        _ => return Err(bad(format!("'target' = {value} is not a string"))),
                    })
                }
                "exposure_s" => {
                    sc.exposure_s = Some(match value {
                        toml::Value::Float(f) if f.is_finite() && *f >= 0.0 => *f,
                        toml::Value::Integer(i) if *i >= 0 => *i as f64,
                        _ => return Err(bad(format!("'exposure_s' = {value} is not a non-negative number"))),
                    })
                }
                _ => {
                    let v = match value {
                        toml::Value::String(s) => HeaderValue::Str(s.clone()),
                        toml::Value::Integer(i) => HeaderValue::Int(*i),
                        toml::Value::Float(f) => HeaderValue::Float(*f),
                        toml::Value::Boolean(b) => HeaderValue::Bool(*b),
                        other => HeaderValue::Str(other.to_string()),
                    };
                    sc.extra.push((key.clone(), v));
                }
            }
        }
        Ok(sc)
    }

    /// Fills a frame's metadata from the sidecar: extra keys and time/exposure as header cards,
    /// parsed like any header, then the explicit `target` (which wins over header keys). Cards
    /// beyond the header limits refuse the frame (`path` names it).
    pub fn fill_meta(&self, meta: &mut FrameMeta, cfg: &ReaderConfig, path: &Path) -> Result<(), IngestError> {
        let mut cards: Vec<(String, String)> =
            self.extra.iter().map(|(k, v)| (k.to_ascii_uppercase(), v.to_text())).collect();
        if let Some(t) = self.time {
            cards.push(("DATE-OBS".into(), t.to_iso().trim_end_matches('Z').to_string()));
        }
        if let Some(x) = self.exposure_s {
            cards.push(("EXPTIME".into(), format!("{x:?}")));
        }
        cfg.limits.check_header(&cards, path)?;
        header::fill_meta(meta, &cards, cfg);
        if self.time.is_some() {
            meta.time_source = Some("sidecar time".to_string());
        }
        if let Some(target) = self.target.as_ref().filter(|t| !t.trim().is_empty()) {
            header::set_target(meta, target.trim(), "sidecar target");
        }
        Ok(())
    }
}

/// The sidecar beside `path`, if any: `<stem>.toml`, then `<name>.toml` (e.g. `frame.raw.toml`).
pub fn find_sidecar(path: &Path) -> Option<PathBuf> {
    let stem_toml = path.with_extension("toml");
    if stem_toml.is_file() {
        return Some(stem_toml);
    }
    let mut name = path.file_name()?.to_os_string();
    name.push(".toml");
    let full = path.with_file_name(name);
    full.is_file().then_some(full)
}

fn load_sidecar(path: &Path, require_shape: bool, limits: &ReadLimits) -> Result<Option<RawSidecar>, IngestError> {
    let Some(sc_path) = find_sidecar(path) else {
        return Ok(None);
    };
    let unreadable = |e: std::io::Error| IngestError::Sidecar {
        path: path.to_path_buf(),
        reason: format!("sidecar {} cannot be read: {e}", sc_path.display()),
    };
    // Read through a cap rather than by its stated length, so that a sidecar still growing (or a
    // link to an endless file) cannot make the reader hold more than the header limit.
    let mut text = String::new();
    std::fs::File::open(&sc_path)
        .map_err(unreadable)?
        .take(limits.max_header_bytes + 1)
        .read_to_string(&mut text)
        .map_err(unreadable)?;
    if text.len() as u64 > limits.max_header_bytes {
        return Err(IngestError::Unsupported {
            path: path.to_path_buf(),
            reason: format!(
                "sidecar {} is larger than the header limit of {} KiB (ingest.max_header_kib)",
                sc_path.display(),
                limits.max_header_bytes >> 10
            ),
        });
    }
    RawSidecar::parse(&text, &sc_path, require_shape)
        .map(Some)
        .map_err(|e| IngestError::Sidecar { path: path.to_path_buf(), reason: e.reason() })
}

/// The optional sidecar of an image frame (PNG/TIFF) or a SER video.
pub(crate) fn optional_sidecar(path: &Path, limits: &ReadLimits) -> Result<Option<RawSidecar>, IngestError> {
    load_sidecar(path, false, limits)
}

fn required_sidecar(path: &Path, limits: &ReadLimits) -> Result<RawSidecar, IngestError> {
    load_sidecar(path, true, limits)?.ok_or_else(|| {
        let stem = path.with_extension("toml");
        IngestError::Sidecar {
            path: path.to_path_buf(),
            reason: format!(
                "no sidecar: a .raw frame needs {} (or <name>.raw.toml) with width, height and endianness",
                stem.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default()
            ),
        }
    })
}

fn size_error(path: &Path, sc: &RawSidecar, len: u64) -> IngestError {
    let want = sc.data_len().unwrap_or(u64::MAX);
    let reason = format!(
        "sidecar says {}x{} at {} bytes per sample = {want} bytes, file has {len}",
        sc.width,
        sc.height,
        sc.bytes_per_sample()
    );
    if len < want {
        IngestError::Truncated { path: path.to_path_buf(), reason }
    } else {
        IngestError::Malformed { path: path.to_path_buf(), reason }
    }
}

/// Reads a raw frame using its sidecar.
pub fn read(path: &Path, cfg: &ReaderConfig) -> Result<Vec<Frame>, IngestError> {
    let sc = required_sidecar(path, &cfg.limits)?;
    let len = super::file_len(path)?;
    if Some(len) != sc.data_len() {
        return Err(size_error(path, &sc, len));
    }
    let bytes = super::read_input(path)?;
    if Some(bytes.len() as u64) != sc.data_len() {
        return Err(size_error(path, &sc, bytes.len() as u64));
    }
    let pixels: Vec<f32> = match (sc.bit_depth, sc.endianness) {
        (8, _) => bytes.iter().map(|&b| f32::from(b)).collect(),
        (_, Endianness::Little) => bytes.chunks_exact(2).map(|c| f32::from(u16::from_le_bytes([c[0], c[1]]))).collect(),
        (_, Endianness::Big) => bytes.chunks_exact(2).map(|c| f32::from(u16::from_be_bytes([c[0], c[1]]))).collect(),
    };
    let mut meta = FrameMeta::for_path(path);
    meta.format = Some(SourceFormat::Raw);
    meta.sample_type = Some(if sc.bit_depth == 8 { SampleType::U8 } else { SampleType::U16 });
    sc.fill_meta(&mut meta, cfg, path)?;
    let n = sc.width * sc.height;
    Ok(vec![make_frame(path, sc.width, sc.height, pixels, vec![true; n], meta)?])
}

/// The raw file's size matches its sidecar. A completeness hint for the watcher, so it reads the
/// sidecar under the default limits; the read itself applies the configured ones.
pub fn check_complete(path: &Path) -> Result<(), IngestError> {
    let sc = required_sidecar(path, &ReadLimits::default())?;
    let len = super::file_len(path)?;
    if Some(len) != sc.data_len() {
        return Err(size_error(path, &sc, len));
    }
    Ok(())
}

/// Writes a 16-bit raw frame and its sidecar `<stem>.toml` (sidecar first, so a watcher that sees
/// the raw file can already read its description). `sidecar.width/height` are set from the
/// arguments; `sidecar.bit_depth` is forced to 16.
pub fn write(
    path: &Path,
    width: usize,
    height: usize,
    pixels: &[u16],
    sidecar: &RawSidecar,
) -> Result<(), IngestError> {
    if width == 0 || height == 0 || width.checked_mul(height) != Some(pixels.len()) {
        return Err(IngestError::Write {
            path: path.to_path_buf(),
            reason: format!("{} pixels do not make a {width}x{height} image", pixels.len()),
        });
    }
    let sc = RawSidecar { width, height, bit_depth: 16, ..sidecar.clone() };
    write_bytes_atomically(&path.with_extension("toml"), sc.to_toml().as_bytes())?;
    write_atomically(path, |tmp| {
        let mut bytes = Vec::with_capacity(pixels.len() * 2);
        for &p in pixels {
            bytes.extend_from_slice(&if sc.endianness == Endianness::Little {
                p.to_le_bytes()
            } else {
                p.to_be_bytes()
            });
        }
        std::fs::write(tmp, &bytes).map_err(|e| IngestError::io(path, "writing", &e))
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trip_both_byte_orders() {
        let dir = tempfile::tempdir().unwrap();
        let px: Vec<u16> = (0..11 * 5).map(|i| (i * 1201 % 65536) as u16).collect();
        for (name, e) in [("le.raw", Endianness::Little), ("be.raw", Endianness::Big)] {
            let path = dir.path().join(name);
            let mut sc = RawSidecar::new(0, 0);
            sc.endianness = e;
            sc.time = Some(UtcTime::parse_iso("2026-12-15T03:03:11.25Z").unwrap());
            sc.target = Some("25544".into());
            sc.exposure_s = Some(0.02);
            sc.extra =
                vec![("GAIN".into(), HeaderValue::Float(1.5)), ("TELESCOP".into(), HeaderValue::Str("RC16".into()))];
            write(&path, 11, 5, &px, &sc).unwrap();
            check_complete(&path).unwrap();
            let f = &read(&path, &ReaderConfig::default()).unwrap()[0];
            assert_eq!((f.width, f.height), (11, 5));
            assert_eq!(f.pixels.iter().map(|&p| p as u16).collect::<Vec<_>>(), px);
            assert_eq!(f.meta.time, sc.time);
            assert_eq!(f.meta.target.as_deref(), Some("25544"));
            assert_eq!(f.meta.exposure_s, Some(0.02));
            assert_eq!(f.meta.gain_e_per_adu, Some(1.5));
            assert_eq!(f.meta.telescope.as_deref(), Some("RC16"));
            assert!(f.meta.warnings.is_empty(), "{:?}", f.meta.warnings);
        }
    }

    #[test]
    fn sidecar_errors_name_the_key() {
        let p = Path::new("/d/x.toml");
        let e = RawSidecar::parse("height = 4\nendianness = \"little\"", p, true).unwrap_err();
        assert_eq!(e.reason(), "sidecar x.toml: missing key 'width'");
        let e = RawSidecar::parse("width = 4\nheight = 4\nendianness = \"middle\"", p, true).unwrap_err();
        assert!(e.reason().contains("endianness"), "{e}");
        let e = RawSidecar::parse("width = -4\nheight = 4", p, true).unwrap_err();
        assert!(e.reason().contains("'width'"), "{e}");
        let sc = RawSidecar::parse("width = 4\nheight = 2\ntime = 2026-12-15T03:00:00Z\n", p, true).unwrap();
        assert_eq!(sc.time.unwrap().to_iso(), "2026-12-15T03:00:00.000000Z");
    }
}
