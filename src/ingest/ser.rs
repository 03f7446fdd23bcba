//! SER video (the "LUCAM-RECORDER" format planetary and satellite imagers record): reader, writer
//! and completeness check.
//!
//! Layout: a 178-byte little-endian header (signature, LuID, ColorID, LittleEndian flag, width,
//! height, bit depth per plane, frame count, three 40-byte strings for observer, instrument and
//! telescope, local and UTC start times), then `frame_count` frames of `width·height·bytes` pixels,
//! then optionally one u64 UTC timestamp per frame (100 ns ticks since 0001-01-01).
//!
//! **Byte order.** The specification says LittleEndian = 1 means little-endian pixels, but the
//! writers that produced most SER files in circulation (and the readers that consume them, e.g.
//! Siril and PIPP) use the opposite: 0 with little-endian data. We therefore do not trust the flag:
//! with [`SerByteOrder::Auto`] (the default) both byte orders of the first frame are decoded and the
//! plausible one wins (fewest samples above 2^depth, then the smoother image: byte-swapped 16-bit
//! data is noise); when the statistics cannot tell (blank frames, 8-bit data) the de-facto
//! convention decides (flag 0 = little-endian). [`ReaderConfig::ser_byte_order`] overrides this.
//! Our writer stores little-endian data with flag 0, the de-facto convention.
//!
//! Mono and raw Bayer SER are read as grayscale (Bayer with a warning; demosaicing is not done
//! here); RGB/BGR SER is rejected. Each video frame becomes one [`Frame`] with `index_in_file`.

use std::path::Path;

use super::{header, make_frame, write_bytes_atomically, IngestError, ReaderConfig};
use crate::frame::{Frame, FrameMeta, SampleType, SourceFormat};
use crate::time::UtcTime;

pub const HEADER_LEN: usize = 178;
const SIGNATURE: &[u8; 14] = b"LUCAM-RECORDER";
/// 100 ns ticks from 0001-01-01 to 1970-01-01 (the .NET DateTime epoch offset).
const TICKS_AT_UNIX_EPOCH: i64 = 621_355_968_000_000_000;

/// How to decide the byte order of 16-bit SER pixels (see the module docs).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum SerByteOrder {
    /// Decode both ways, keep the plausible one; ties follow the de-facto convention.
    #[default]
    Auto,
    /// Flag 0 = little-endian, 1 = big-endian: what most writers do.
    DeFacto,
    /// Flag 1 = little-endian, as the specification's text says.
    Spec,
    /// Always little-endian, whatever the flag says.
    Little,
    /// Always big-endian, whatever the flag says.
    Big,
}

/// The string fields of a SER header.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct SerInfo {
    pub observer: String,
    pub instrument: String,
    pub telescope: String,
    /// DateTimeUTC of the header; defaults to the first frame's time when per-frame times are given.
    pub start_utc: Option<UtcTime>,
}

/// The decoded 178-byte header.
#[derive(Clone, Debug, PartialEq)]
pub struct SerHeader {
    pub lu_id: i32,
    pub color_id: i32,
    pub little_endian_flag: i32,
    pub width: usize,
    pub height: usize,
    pub depth: u32,
    pub frame_count: usize,
    pub observer: String,
    pub instrument: String,
    pub telescope: String,
    pub date_time_local: i64,
    pub date_time_utc: i64,
}

impl SerHeader {
    pub fn bytes_per_pixel(&self) -> usize {
        if self.depth <= 8 {
            1
        } else {
            2
        }
    }

    /// Bytes per frame; `None` on overflow.
    pub fn frame_bytes(&self) -> Option<usize> {
        self.width.checked_mul(self.height)?.checked_mul(self.bytes_per_pixel())
    }
}

fn i32_at(b: &[u8], at: usize) -> i32 {
    i32::from_le_bytes([b[at], b[at + 1], b[at + 2], b[at + 3]])
}

fn i64_at(b: &[u8], at: usize) -> i64 {
    let mut a = [0u8; 8];
    a.copy_from_slice(&b[at..at + 8]);
    i64::from_le_bytes(a)
}

fn text_at(b: &[u8], at: usize) -> String {
    let field = &b[at..at + 40];
    let end = field.iter().position(|&c| c == 0).unwrap_or(40);
    String::from_utf8_lossy(&field[..end]).trim().to_string()
}

/// Parses and validates the header; `file_len` is used for the frame-count check.
pub fn parse_header(bytes: &[u8], file_len: u64, path: &Path) -> Result<SerHeader, IngestError> {
    let malformed = |reason: String| IngestError::Malformed { path: path.to_path_buf(), reason };
    if bytes.len() < HEADER_LEN {
        if bytes.starts_with(SIGNATURE) || SIGNATURE.starts_with(bytes) {
            return Err(IngestError::Truncated {
                path: path.to_path_buf(),
                reason: format!("file has {} bytes, a SER header needs {HEADER_LEN}", bytes.len()),
            });
        }
        return Err(malformed(format!("not a SER file: {} bytes and no LUCAM-RECORDER signature", bytes.len())));
    }
    if &bytes[..14] != SIGNATURE {
        return Err(malformed("not a SER file: missing LUCAM-RECORDER signature".to_string()));
    }
    let field = |name: &str, at: usize| -> Result<usize, IngestError> {
        let v = i32_at(bytes, at);
        usize::try_from(v).map_err(|_| malformed(format!("SER header {name} = {v} is negative")))
    };
    let h = SerHeader {
        lu_id: i32_at(bytes, 14),
        color_id: i32_at(bytes, 18),
        little_endian_flag: i32_at(bytes, 22),
        width: field("ImageWidth", 26)?,
        height: field("ImageHeight", 30)?,
        depth: field("PixelDepthPerPlane", 34)? as u32,
        frame_count: field("FrameCount", 38)?,
        observer: text_at(bytes, 42),
        instrument: text_at(bytes, 82),
        telescope: text_at(bytes, 122),
        date_time_local: i64_at(bytes, 162),
        date_time_utc: i64_at(bytes, 170),
    };
    if h.width == 0 || h.height == 0 {
        return Err(IngestError::NoImage {
            path: path.to_path_buf(),
            reason: format!("SER header gives an empty frame size {}x{}", h.width, h.height),
        });
    }
    if !(1..=16).contains(&h.depth) {
        return Err(malformed(format!("SER header PixelDepthPerPlane = {} is not 1..16", h.depth)));
    }
    match h.color_id {
        100 | 101 => {
            return Err(IngestError::Unsupported {
                path: path.to_path_buf(),
                reason: format!(
                    "colour SER ({}) is not supported: record mono or raw Bayer",
                    if h.color_id == 100 { "RGB" } else { "BGR" }
                ),
            })
        }
        0 | 8..=19 => {}
        other => return Err(malformed(format!("SER header ColorID = {other} is not a known colour mode"))),
    }
    if h.frame_count == 0 {
        return Err(IngestError::NoImage {
            path: path.to_path_buf(),
            reason: "SER header claims 0 frames".to_string(),
        });
    }
    let frame_bytes =
        h.frame_bytes().ok_or_else(|| malformed(format!("SER frame size {}x{} overflows", h.width, h.height)))?;
    let need = (h.frame_count as u64).checked_mul(frame_bytes as u64).and_then(|n| n.checked_add(HEADER_LEN as u64));
    let have_frames = file_len.saturating_sub(HEADER_LEN as u64) / frame_bytes as u64;
    if need.is_none_or(|need| need > file_len) {
        return Err(IngestError::Truncated {
            path: path.to_path_buf(),
            reason: format!(
                "SER header claims {} frames of {}x{}x{} bytes, file holds {have_frames}",
                h.frame_count,
                h.width,
                h.height,
                h.bytes_per_pixel()
            ),
        });
    }
    Ok(h)
}

/// Converts SER ticks (100 ns since 0001-01-01) to UTC; `None` for 0 and implausible years.
pub fn ticks_to_utc(ticks: i64) -> Option<UtcTime> {
    if ticks <= 0 {
        return None;
    }
    let t = UtcTime::from_unix_us((ticks - TICKS_AT_UNIX_EPOCH) / 10);
    let year = t.civil().0;
    (1950..=2200).contains(&year).then_some(t)
}

pub fn utc_to_ticks(t: UtcTime) -> i64 {
    t.unix_us().saturating_mul(10).saturating_add(TICKS_AT_UNIX_EPOCH)
}

/// Scores one byte order on a frame: (samples above 2^depth, mean |horizontal difference|).
fn plausibility(frame: &[u8], width: usize, depth: u32, little: bool) -> (usize, f64) {
    let limit = if depth >= 16 { u32::MAX } else { 1u32 << depth };
    let sample = |i: usize| -> u32 {
        let (a, b) = (frame[2 * i], frame[2 * i + 1]);
        u32::from(if little { u16::from_le_bytes([a, b]) } else { u16::from_be_bytes([a, b]) })
    };
    let n = frame.len() / 2;
    // Enough of the frame to decide, cheaply: up to 256k samples from the start.
    let n_used = n.min(1 << 18);
    let (mut over, mut diff, mut n_diff) = (0usize, 0f64, 0usize);
    for i in 0..n_used {
        let v = sample(i);
        if v >= limit {
            over += 1;
        }
        if (i + 1) % width != 0 && i + 1 < n_used {
            diff += (f64::from(v) - f64::from(sample(i + 1))).abs();
            n_diff += 1;
        }
    }
    (over, if n_diff > 0 { diff / n_diff as f64 } else { 0.0 })
}

/// Decides the byte order of 16-bit pixels; the string says how, for the frame's warnings when
/// the flag was overruled.
fn decide_little_endian(h: &SerHeader, first_frame: &[u8], mode: SerByteOrder) -> (bool, Option<String>) {
    let de_facto = h.little_endian_flag == 0;
    match mode {
        SerByteOrder::Little => (true, None),
        SerByteOrder::Big => (false, None),
        SerByteOrder::DeFacto => (de_facto, None),
        SerByteOrder::Spec => (!de_facto, None),
        SerByteOrder::Auto => {
            let le = plausibility(first_frame, h.width, h.depth, true);
            let be = plausibility(first_frame, h.width, h.depth, false);
            let little = if le.0 != be.0 {
                le.0 < be.0
            } else if (le.1 - be.1).abs() > 1e-9 * (le.1 + be.1) && le.1 != be.1 {
                le.1 < be.1
            } else {
                de_facto
            };
            let note = (little != de_facto).then(|| {
                format!(
                    "SER LittleEndian flag = {} read as {}-endian: the pixel statistics contradict the usual convention",
                    h.little_endian_flag,
                    if little { "little" } else { "big" }
                )
            });
            (little, note)
        }
    }
}

/// Reads every frame of a SER video.
pub fn read(path: &Path, cfg: &ReaderConfig) -> Result<Vec<Frame>, IngestError> {
    let bytes = super::read_input(path)?;
    let h = parse_header(&bytes, bytes.len() as u64, path)?;
    // parse_header checked that the frames fit in the file, so these slices are in bounds.
    let frame_bytes = h.frame_bytes().unwrap_or(0);
    let data_end = HEADER_LEN + h.frame_count * frame_bytes;
    let trailer = &bytes[data_end..];
    let mut warnings = Vec::new();
    let times: Option<Vec<Option<UtcTime>>> = if trailer.len() >= 8 * h.frame_count {
        if trailer.len() > 8 * h.frame_count {
            warnings.push(format!("{} bytes after the timestamp trailer ignored", trailer.len() - 8 * h.frame_count));
        }
        Some(trailer.chunks_exact(8).take(h.frame_count).map(|c| ticks_to_utc(i64_at(c, 0))).collect())
    } else {
        if !trailer.is_empty() {
            warnings
                .push(format!("{} bytes after the frames are too few for a timestamp trailer; ignored", trailer.len()));
        }
        None
    };
    let header_time = ticks_to_utc(h.date_time_utc);
    if times.is_none() && h.frame_count > 1 {
        warnings.push("no per-frame timestamp trailer: every frame carries the header start time".to_string());
    }
    if (8..=19).contains(&h.color_id) {
        warnings.push(format!("raw Bayer SER (ColorID {}) read as grayscale without demosaicing", h.color_id));
    }
    let first = &bytes[HEADER_LEN..HEADER_LEN + frame_bytes];
    let little = if h.bytes_per_pixel() == 2 {
        let (little, note) = decide_little_endian(&h, first, cfg.ser_byte_order);
        warnings.extend(note);
        little
    } else {
        true
    };

    let mut cards: Vec<(String, String)> = vec![
        ("SER-LUID".into(), h.lu_id.to_string()),
        ("SER-COLORID".into(), h.color_id.to_string()),
        ("SER-ENDIANFLAG".into(), h.little_endian_flag.to_string()),
        ("BITDEPTH".into(), h.depth.to_string()),
    ];
    for (k, v) in [("OBSERVER", &h.observer), ("INSTRUME", &h.instrument), ("TELESCOP", &h.telescope)] {
        if !v.is_empty() {
            cards.push((k.into(), v.clone()));
        }
    }
    if let Some(t) = header_time {
        cards.push(("DATE-OBS".into(), t.to_iso().trim_end_matches('Z').to_string()));
    }
    let mut base = FrameMeta::for_path(path);
    base.format = Some(SourceFormat::Ser);
    base.sample_type = Some(if h.bytes_per_pixel() == 1 { SampleType::U8 } else { SampleType::U16 });
    header::fill_meta(&mut base, &cards, cfg);
    if header_time.is_some() {
        base.time_source = Some("SER DateTimeUTC".to_string());
    }
    // SER has no field for the target or the exposure: a `<stem>.toml` sidecar (the raw format's)
    // supplies them. Times stay the SER's own (header and per-frame trailer).
    if let Some(sc) = super::raw::optional_sidecar(path)? {
        if let Some(target) = sc.target.as_ref().filter(|t| !t.trim().is_empty()) {
            header::set_target(&mut base, target.trim(), "sidecar target");
        }
        if sc.exposure_s.is_some() {
            base.exposure_s = sc.exposure_s;
        }
    }
    base.warnings.extend(warnings);

    let n = h.width * h.height;
    let mut frames = Vec::with_capacity(h.frame_count);
    for i in 0..h.frame_count {
        let raw = &bytes[HEADER_LEN + i * frame_bytes..HEADER_LEN + (i + 1) * frame_bytes];
        let pixels: Vec<f32> = if h.bytes_per_pixel() == 1 {
            raw.iter().map(|&b| f32::from(b)).collect()
        } else if little {
            raw.chunks_exact(2).map(|c| f32::from(u16::from_le_bytes([c[0], c[1]]))).collect()
        } else {
            raw.chunks_exact(2).map(|c| f32::from(u16::from_be_bytes([c[0], c[1]]))).collect()
        };
        let mut meta = base.clone();
        meta.index_in_file = i as u32;
        if let Some(t) = times.as_ref().and_then(|ts| ts[i]) {
            meta.time = Some(t);
            meta.time_source = Some("SER trailer".to_string());
            meta.warnings.retain(|w| w != header::MISSING_TIME_WARNING);
        }
        frames.push(make_frame(path, h.width, h.height, pixels, vec![true; n], meta)?);
    }
    Ok(frames)
}

/// Size check only: 178 + N·frame bytes, plus nothing or a complete 8·N-byte trailer.
pub fn check_complete(path: &Path) -> Result<(), IngestError> {
    use std::io::Read;
    let len = super::file_len(path)?;
    let mut head = Vec::with_capacity(HEADER_LEN);
    let file = std::fs::File::open(path).map_err(|e| IngestError::io(path, "cannot open", &e))?;
    file.take(HEADER_LEN as u64).read_to_end(&mut head).map_err(|e| IngestError::io(path, "reading", &e))?;
    let h = parse_header(&head, len, path)?;
    let data_end = HEADER_LEN as u64 + (h.frame_count * h.frame_bytes().unwrap_or(0)) as u64;
    let rest = len - data_end;
    if rest != 0 && rest < 8 * h.frame_count as u64 {
        return Err(IngestError::Truncated {
            path: path.to_path_buf(),
            reason: format!("SER timestamp trailer has {rest} of {} bytes", 8 * h.frame_count),
        });
    }
    Ok(())
}

/// Writes a 16-bit mono SER video (little-endian pixels, flag 0: the de-facto convention), with a
/// timestamp trailer when `times` is given (one per frame).
pub fn write(
    path: &Path,
    width: usize,
    height: usize,
    frames: &[Vec<u16>],
    times: Option<&[UtcTime]>,
    info: &SerInfo,
) -> Result<(), IngestError> {
    let bad = |reason: String| IngestError::Write { path: path.to_path_buf(), reason };
    if width == 0 || height == 0 || frames.is_empty() {
        return Err(bad(format!("cannot write {} frames of {width}x{height}", frames.len())));
    }
    if let Some(f) = frames.iter().position(|f| f.len() != width * height) {
        return Err(bad(format!("frame {f} has {} pixels, not {width}x{height}", frames[f].len())));
    }
    if let Some(t) = times {
        if t.len() != frames.len() {
            return Err(bad(format!("{} timestamps for {} frames", t.len(), frames.len())));
        }
    }
    let as_i32 =
        |v: usize, what: &str| i32::try_from(v).map_err(|_| bad(format!("{what} {v} does not fit a SER header")));
    let mut out = Vec::with_capacity(HEADER_LEN + frames.len() * width * height * 2 + frames.len() * 8);
    out.extend_from_slice(SIGNATURE);
    out.extend_from_slice(&0i32.to_le_bytes()); // LuID
    out.extend_from_slice(&0i32.to_le_bytes()); // ColorID: mono
    out.extend_from_slice(&0i32.to_le_bytes()); // LittleEndian flag: 0 with little-endian data
    out.extend_from_slice(&as_i32(width, "width")?.to_le_bytes());
    out.extend_from_slice(&as_i32(height, "height")?.to_le_bytes());
    out.extend_from_slice(&16i32.to_le_bytes());
    out.extend_from_slice(&as_i32(frames.len(), "frame count")?.to_le_bytes());
    for s in [&info.observer, &info.instrument, &info.telescope] {
        let mut field = [0u8; 40];
        let ascii: Vec<u8> = s.bytes().map(|b| if b.is_ascii() && b != 0 { b } else { b'?' }).take(40).collect();
        field[..ascii.len()].copy_from_slice(&ascii);
        out.extend_from_slice(&field);
    }
    let start = info.start_utc.or_else(|| times.and_then(|t| t.first().copied()));
    let start_ticks = start.map_or(0, utc_to_ticks);
    out.extend_from_slice(&start_ticks.to_le_bytes()); // DateTime (local): we only know UTC
    out.extend_from_slice(&start_ticks.to_le_bytes()); // DateTimeUTC
    for frame in frames {
        for &p in frame {
            out.extend_from_slice(&p.to_le_bytes());
        }
    }
    if let Some(times) = times {
        for &t in times {
            out.extend_from_slice(&utc_to_ticks(t).to_le_bytes());
        }
    }
    write_bytes_atomically(path, &out)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn video(w: usize, h: usize, n: usize) -> Vec<Vec<u16>> {
        (0..n).map(|k| (0..w * h).map(|i| (300 + 20 * k + (i % w) * 3 + (i / w)) as u16).collect()).collect()
    }

    #[test]
    fn round_trip_with_trailer() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("pass.ser");
        let frames = video(13, 7, 4);
        let t0 = UtcTime::parse_iso("2026-12-15T03:00:00.1234567").unwrap();
        let times: Vec<UtcTime> = (0..4).map(|i| t0.plus_seconds(i as f64 * 0.5)).collect();
        let info =
            SerInfo { observer: "satd".into(), instrument: "QHY600".into(), telescope: "RC16".into(), start_utc: None };
        write(&path, 13, 7, &frames, Some(&times), &info).unwrap();
        check_complete(&path).unwrap();
        let back = read(&path, &ReaderConfig::default()).unwrap();
        assert_eq!(back.len(), 4);
        for (k, f) in back.iter().enumerate() {
            assert_eq!((f.width, f.height), (13, 7));
            let px: Vec<u16> = f.pixels.iter().map(|&p| p as u16).collect();
            assert_eq!(px, frames[k]);
            assert_eq!(f.meta.time, Some(times[k]));
            assert_eq!(f.meta.index_in_file, k as u32);
            assert_eq!(f.meta.telescope.as_deref(), Some("RC16"));
            assert_eq!(f.meta.instrument.as_deref(), Some("QHY600"));
            assert_eq!(f.meta.sample_type, Some(SampleType::U16));
            assert!(!f.meta.warnings.iter().any(|w| w.contains("endian")), "{:?}", f.meta.warnings);
        }
    }

    #[test]
    fn ticks_match_dotnet_epoch() {
        // 2000-01-01T00:00:00Z is 630822816000000000 ticks in .NET.
        let t = UtcTime::parse_iso("2000-01-01T00:00:00").unwrap();
        assert_eq!(utc_to_ticks(t), 630_822_816_000_000_000);
        assert_eq!(ticks_to_utc(630_822_816_000_000_000), Some(t));
        assert_eq!(ticks_to_utc(0), None);
    }

    #[test]
    fn auto_byte_order_overrules_a_wrong_flag() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("be.ser");
        let frames = video(16, 8, 1);
        write(&path, 16, 8, &frames, None, &SerInfo::default()).unwrap();
        // Rewrite the pixels big-endian but leave flag 0 (which the de-facto convention reads as LE).
        let mut bytes = std::fs::read(&path).unwrap();
        for c in bytes[HEADER_LEN..].chunks_exact_mut(2) {
            c.swap(0, 1);
        }
        std::fs::write(&path, &bytes).unwrap();
        let f = &read(&path, &ReaderConfig::default()).unwrap()[0];
        let px: Vec<u16> = f.pixels.iter().map(|&p| p as u16).collect();
        assert_eq!(px, frames[0]);
        assert!(f.meta.warnings.iter().any(|w| w.contains("big-endian")), "{:?}", f.meta.warnings);
        // Forcing the de-facto reading gives the swapped values.
        let cfg = ReaderConfig { ser_byte_order: SerByteOrder::DeFacto, ..Default::default() };
        let f = &read(&path, &cfg).unwrap()[0];
        assert_eq!(f.pixels[0] as u16, frames[0][0].swap_bytes());
    }

    #[test]
    fn wrong_frame_count_is_truncation_with_numbers() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("short.ser");
        write(&path, 64, 64, &video(64, 64, 12), None, &SerInfo::default()).unwrap();
        let mut bytes = std::fs::read(&path).unwrap();
        bytes[38..42].copy_from_slice(&40i32.to_le_bytes());
        std::fs::write(&path, &bytes).unwrap();
        let e = read(&path, &ReaderConfig::default()).unwrap_err();
        assert_eq!(e.reason(), "truncated: SER header claims 40 frames of 64x64x2 bytes, file holds 12");
        assert!(check_complete(&path).is_err());
    }
}
