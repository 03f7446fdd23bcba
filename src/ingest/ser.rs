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
//!
//! **Sidecar.** The fixed header has no room for the target, the exposure, the target's orbit or
//! the observing site, so a TOML sidecar beside the video supplies them: `pass.toml` or
//! `pass.ser.toml` next to `pass.ser`, the raw format's sidecar (see [`super::raw`]) with every
//! key optional:
//! ```toml
//! target = "99001"                 # the pass's target (wins over NORAD_ID/OBJECT keys)
//! exposure_s = 0.05
//! TLE1 = "1 99001U 26001A   26073.20833333  .00000000  00000-0  20000-4 0    00"
//! TLE2 = "2 99001  97.6000  99.4809 0007000   0.0000 305.7885 15.02237003    08"
//! OBSGEO-X = -5466009.563          # metres, Earth-fixed; or SITELAT / SITELONG / SITEELEV
//! OBSGEO-Y = -2404293.336
//! OBSGEO-Z = 2242296.483
//! GAIN = 1.2                       # any other key: a header card of every frame
//! width = 320                      # optional; when given, must match the SER header
//! height = 256
//! ```
//! Every key applies to every frame of the video, so only pass-constant values belong there, and
//! a sidecar key wins over the SER header's observer/instrument/telescope strings (which are cut
//! at 40 characters). Times stay the SER's own (header start and per-frame trailer): a sidecar
//! `time`, DATE-OBS, DATE-BEG, MJD-OBS, UT, TIME-OBS or TIMESYS is ignored with a warning, and
//! `endianness`/`bit_depth` mean nothing here. A sidecar is a deliberate statement, so unlike a
//! FITS header (where such values become warnings) a bad one fails the read, naming the sidecar
//! and the reason: TOML that does not parse, a shape that is not the video's, or TLE1/TLE2 or a
//! site (OBSGEO-X/Y/Z, SITELAT/SITELONG) that is given but unusable. Editing the sidecar gets the
//! video read again by the daemon (its modification time counts as the video's).

use std::collections::BTreeSet;
use std::fs::File;
use std::io::{Read, Seek, SeekFrom};
use std::path::{Path, PathBuf};

use super::{header, make_frame, write_bytes_atomically, IngestError, ReaderConfig};
use crate::frame::{Frame, FrameInfo, FrameMeta, SampleType, SourceFormat};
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

    /// Where the frames end and the optional timestamp trailer begins. Only for a header
    /// `parse_header` accepted, which checked that the frames fit in the file.
    fn data_end(&self) -> u64 {
        HEADER_LEN as u64 + (self.frame_count * self.frame_bytes().unwrap_or(0)) as u64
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
    let t = UtcTime::try_from_unix_us((ticks - TICKS_AT_UNIX_EPOCH) / 10)?;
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

/// An open SER video: its header, frame times and the metadata its frames share, with pixels read
/// from the file only for the frames asked for. A night's video holds thousands of frames and a
/// pass trains on at most `preprocess.max_frames` of them, while the catalog needs none: holding
/// the whole file and every decoded frame at once (5 bytes a pixel for each) would cost gigabytes.
struct SerVideo {
    path: PathBuf,
    file: File,
    header: SerHeader,
    frame_bytes: usize,
    little: bool,
    times: Option<Vec<Option<UtcTime>>>,
    base: FrameMeta,
}

impl SerVideo {
    fn open(path: &Path, cfg: &ReaderConfig) -> Result<SerVideo, IngestError> {
        let (mut file, len, h) = open_header(path)?;
        cfg.limits.check_frames(h.frame_count as u64, path)?;
        let frame_bytes = h.frame_bytes().unwrap_or(0);
        let data_end = h.data_end();
        let trailer_len = len - data_end;
        let trailer_need = 8 * h.frame_count as u64;
        let mut warnings = Vec::new();
        let times: Option<Vec<Option<UtcTime>>> = if trailer_len >= trailer_need {
            if trailer_len > trailer_need {
                warnings.push(format!("{} bytes after the timestamp trailer ignored", trailer_len - trailer_need));
            }
            let mut trailer = vec![0u8; 8 * h.frame_count];
            read_exact_at(&mut file, data_end, &mut trailer, path)?;
            Some(trailer.chunks_exact(8).map(|c| ticks_to_utc(i64_at(c, 0))).collect())
        } else {
            if trailer_len > 0 {
                warnings
                    .push(format!("{trailer_len} bytes after the frames are too few for a timestamp trailer; ignored"));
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
        let little = if h.bytes_per_pixel() == 2 {
            let mut first = vec![0u8; frame_bytes];
            read_exact_at(&mut file, HEADER_LEN as u64, &mut first, path)?;
            let (little, note) = decide_little_endian(&h, &first, cfg.ser_byte_order);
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
        // The sidecar's cards go before the header's strings: the first card of a keyword wins.
        let sidecar = super::raw::optional_sidecar(path, &cfg.limits)?;
        if let Some(sc) = &sidecar {
            check_sidecar_shape(sc, &h, path)?;
            cards.extend(sidecar_cards(sc, path, &mut warnings));
        }
        for (k, v) in [("OBSERVER", &h.observer), ("INSTRUME", &h.instrument), ("TELESCOP", &h.telescope)] {
            if !v.is_empty() && !cards.iter().any(|(c, _)| c.eq_ignore_ascii_case(k)) {
                cards.push((k.into(), v.clone()));
            }
        }
        if let Some(t) = header_time {
            cards.push(("DATE-OBS".into(), t.to_iso().trim_end_matches('Z').to_string()));
        }
        let mut base = FrameMeta::for_path(path);
        base.format = Some(SourceFormat::Ser);
        base.sample_type = Some(if h.bytes_per_pixel() == 1 { SampleType::U8 } else { SampleType::U16 });
        cfg.limits.check_header(&cards, path)?;
        header::fill_meta(&mut base, &cards, cfg);
        if header_time.is_some() {
            base.time_source = Some("SER DateTimeUTC".to_string());
        }
        if let Some(sc) = &sidecar {
            check_sidecar_ephemeris(sc, &base, path)?;
            if let Some(target) = sc.target.as_ref().filter(|t| !t.trim().is_empty()) {
                header::set_target(&mut base, target.trim(), "sidecar target");
            }
            if sc.exposure_s.is_some() {
                base.exposure_s = sc.exposure_s;
            }
        }
        base.warnings.extend(warnings);
        header::derive_fov(&mut base, h.width, h.height);
        Ok(SerVideo { path: path.to_path_buf(), file, header: h, frame_bytes, little, times, base })
    }

    /// Frame `i`'s metadata: the shared one with its index and, from the trailer, its own time.
    fn meta(&self, i: usize) -> FrameMeta {
        let mut meta = self.base.clone();
        meta.index_in_file = i as u32;
        if let Some(t) = self.times.as_ref().and_then(|ts| ts[i]) {
            meta.time = Some(t);
            meta.time_source = Some("SER trailer".to_string());
            meta.warnings.retain(|w| w != header::MISSING_TIME_WARNING);
        }
        meta
    }

    /// Frame `i` (below the frame count), its pixels read from the file.
    fn frame(&mut self, i: usize) -> Result<Frame, IngestError> {
        let h = &self.header;
        let mut raw = vec![0u8; self.frame_bytes];
        read_exact_at(&mut self.file, (HEADER_LEN + i * self.frame_bytes) as u64, &mut raw, &self.path)?;
        let pixels: Vec<f32> = if h.bytes_per_pixel() == 1 {
            raw.iter().map(|&b| f32::from(b)).collect()
        } else if self.little {
            raw.chunks_exact(2).map(|c| f32::from(u16::from_le_bytes([c[0], c[1]]))).collect()
        } else {
            raw.chunks_exact(2).map(|c| f32::from(u16::from_be_bytes([c[0], c[1]]))).collect()
        };
        let n = h.width * h.height;
        make_frame(&self.path, h.width, h.height, pixels, vec![true; n], self.meta(i))
    }
}

/// Opens a SER file and reads its header: the file, its length and the checked header.
fn open_header(path: &Path) -> Result<(File, u64, SerHeader), IngestError> {
    let len = super::file_len(path)?;
    let mut file = File::open(path).map_err(|e| IngestError::io(path, "cannot open file", &e))?;
    let mut head = Vec::with_capacity(HEADER_LEN);
    (&mut file)
        .take(HEADER_LEN as u64)
        .read_to_end(&mut head)
        .map_err(|e| IngestError::io(path, "cannot read file", &e))?;
    let h = parse_header(&head, len, path)?;
    Ok((file, len, h))
}

/// Reads `buf.len()` bytes at `offset`; a file that shrank since its size was read gets an I/O
/// error, as any other failed read (the caller sees the file change and reads it again).
fn read_exact_at(file: &mut File, offset: u64, buf: &mut [u8], path: &Path) -> Result<(), IngestError> {
    file.seek(SeekFrom::Start(offset))
        .and_then(|_| file.read_exact(buf))
        .map_err(|e| IngestError::io(path, "cannot read file", &e))
}

/// Reads every frame of a SER video.
pub fn read(path: &Path, cfg: &ReaderConfig) -> Result<Vec<Frame>, IngestError> {
    let mut video = SerVideo::open(path, cfg)?;
    (0..video.header.frame_count).map(|i| video.frame(i)).collect()
}

/// Reads the frames of a SER video whose index is in `wanted`, in index order, reading only their
/// pixels from the file; indices past the video's end are left out.
pub fn read_selected(path: &Path, cfg: &ReaderConfig, wanted: &BTreeSet<u32>) -> Result<Vec<Frame>, IngestError> {
    let mut video = SerVideo::open(path, cfg)?;
    let n = video.header.frame_count;
    wanted.iter().map(|&i| i as usize).filter(|&i| i < n).map(|i| video.frame(i)).collect()
}

/// Every frame's shape and metadata, reading no pixels but the first frame's (for its byte order).
pub fn read_infos(path: &Path, cfg: &ReaderConfig) -> Result<Vec<FrameInfo>, IngestError> {
    let video = SerVideo::open(path, cfg)?;
    let (width, height) = (video.header.width, video.header.height);
    Ok((0..video.header.frame_count).map(|i| FrameInfo { width, height, meta: video.meta(i) }).collect())
}

/// Keys of a sidecar that would set a time: a SER video's times are its own (module docs).
const SIDECAR_TIME_KEYS: [&str; 6] = ["DATE-OBS", "DATE-BEG", "MJD-OBS", "UT", "TIME-OBS", "TIMESYS"];

/// The sidecar's file name, for messages (the error's path is the video's).
fn sidecar_name(video: &Path) -> String {
    super::raw::find_sidecar(video)
        .and_then(|p| p.file_name().map(|n| n.to_string_lossy().into_owned()))
        .unwrap_or_else(|| "sidecar".to_string())
}

fn sidecar_error(video: &Path, reason: String) -> IngestError {
    IngestError::Sidecar { path: video.to_path_buf(), reason: format!("sidecar {}: {reason}", sidecar_name(video)) }
}

/// A sidecar that names a shape must name the video's: anything else is another video's sidecar.
fn check_sidecar_shape(sc: &super::raw::RawSidecar, h: &SerHeader, video: &Path) -> Result<(), IngestError> {
    // The raw parser leaves 0×0 when the sidecar gives no shape (and refuses only one of the two).
    if sc.width != 0 && (sc.width, sc.height) != (h.width, h.height) {
        return Err(sidecar_error(
            video,
            format!("width x height = {}x{} but the SER header says {}x{}", sc.width, sc.height, h.width, h.height),
        ));
    }
    Ok(())
}

/// The sidecar's extra keys as header cards, without the time keys (each noted in `warnings`).
fn sidecar_cards(sc: &super::raw::RawSidecar, video: &Path, warnings: &mut Vec<String>) -> Vec<(String, String)> {
    let name = sidecar_name(video);
    if sc.time.is_some() {
        warnings.push(format!("sidecar {name}: 'time' ignored: the SER header and trailer give the frame times"));
    }
    let mut cards = Vec::with_capacity(sc.extra.len());
    for (key, value) in &sc.extra {
        let key = key.to_ascii_uppercase();
        if SIDECAR_TIME_KEYS.contains(&key.as_str()) {
            warnings.push(format!("sidecar {name}: {key} ignored: the SER header and trailer give the frame times"));
        } else {
            cards.push((key, value.to_text()));
        }
    }
    cards
}

/// TLE1/TLE2 and the site are what a sidecar is written for (the ephemeris start): when it gives
/// them, they must be usable, rather than end as a warning and a pass without its orbit.
fn check_sidecar_ephemeris(sc: &super::raw::RawSidecar, meta: &FrameMeta, video: &Path) -> Result<(), IngestError> {
    let gives = |keys: &[&str]| sc.extra.iter().any(|(k, _)| keys.iter().any(|key| k.eq_ignore_ascii_case(key)));
    // The header parser's warning says what is wrong; its "ignored" wording is for a frame that is
    // kept, which this one is not.
    let why = |word: &str, fallback: &str| {
        let warning = meta.warnings.iter().find(|w| w.to_ascii_lowercase().contains(word));
        warning.map_or(fallback.to_string(), |w| {
            let w = w.trim_start_matches("TLE1/TLE2 ignored: ");
            w.trim_end_matches("; TLE ignored").trim_end_matches("; site ignored").to_string()
        })
    };
    if gives(&["TLE1", "TLE2"]) && meta.tle.is_none() {
        return Err(sidecar_error(video, why("tle", "TLE1/TLE2 do not parse")));
    }
    if gives(&["OBSGEO-X", "OBSGEO-Y", "OBSGEO-Z"]) && meta.obsgeo_m.is_none() {
        return Err(sidecar_error(video, "OBSGEO-X, OBSGEO-Y and OBSGEO-Z must all be numbers (metres)".into()));
    }
    if gives(&["SITELAT", "SITELONG"]) && meta.site.is_none() && meta.obsgeo_m.is_none() {
        return Err(sidecar_error(video, why("site", "SITELAT/SITELONG do not give a site")));
    }
    if gives(&["OBSGEO-X", "OBSGEO-Y", "OBSGEO-Z", "SITELAT", "SITELONG", "SITEELEV"]) {
        crate::ephemeris::Observer::from_meta(meta).map_err(|e| sidecar_error(video, e.to_string()))?;
    }
    Ok(())
}

/// Size check only: 178 + N·frame bytes, plus nothing or a complete 8·N-byte trailer.
pub fn check_complete(path: &Path) -> Result<(), IngestError> {
    let (_, len, h) = open_header(path)?;
    let rest = len - h.data_end();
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
    Ok(write_bytes_atomically(path, &out)?)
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
    fn selected_frames_and_infos_match_the_whole_read() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("night.ser");
        let frames = video(11, 5, 9);
        let t0 = UtcTime::parse_iso("2026-12-15T03:00:00").unwrap();
        let times: Vec<UtcTime> = (0..9).map(|i| t0.plus_seconds(i as f64 * 0.1)).collect();
        write(&path, 11, 5, &frames, Some(&times), &SerInfo::default()).unwrap();
        let cfg = ReaderConfig::default();
        let all = read(&path, &cfg).unwrap();
        // Out-of-order and out-of-range indices: frames come back in index order, 12 left out.
        let wanted: BTreeSet<u32> = [7, 0, 12, 3].into();
        let some = read_selected(&path, &cfg, &wanted).unwrap();
        assert_eq!(some, vec![all[0].clone(), all[3].clone(), all[7].clone()]);
        let infos = read_infos(&path, &cfg).unwrap();
        assert_eq!(infos, all.into_iter().map(FrameInfo::from).collect::<Vec<_>>());
        assert_eq!(infos[4].meta.time, Some(times[4]));
    }

    #[test]
    fn a_selected_read_of_a_video_that_shrank_is_an_io_error() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("short.ser");
        write(&path, 8, 8, &video(8, 8, 3), None, &SerInfo::default()).unwrap();
        let mut video = SerVideo::open(&path, &ReaderConfig::default()).unwrap();
        let len = std::fs::metadata(&path).unwrap().len();
        std::fs::OpenOptions::new().write(true).open(&path).unwrap().set_len(len - 64).unwrap();
        let err = video.frame(2).unwrap_err();
        assert!(matches!(err, IngestError::Io { .. }), "{err}");
        assert!(video.frame(1).is_ok());
    }

    #[test]
    fn sidecar_supplies_orbit_and_site_and_a_bad_one_fails_naming_itself() {
        let [l1, l2] = crate::sim::presets::OVERHEAD_TLE;
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("pass.ser");
        let t0 = UtcTime::parse_iso("2026-03-14T05:18:00Z").unwrap();
        let times: Vec<UtcTime> = (0..3).map(|i| t0.plus_seconds(8.0 * i as f64)).collect();
        let info = SerInfo { telescope: "RC16".into(), ..SerInfo::default() };
        write(&path, 13, 7, &video(13, 7, 3), Some(&times), &info).unwrap();
        let sidecar = dir.path().join("pass.ser.toml");
        let with_sidecar = |text: &str| {
            std::fs::write(&sidecar, text).unwrap();
            read(&path, &ReaderConfig::default())
        };

        let good = format!(
            "target = \"99001\"\nTLE1 = \"{l1}\"\nTLE2 = \"{l2}\"\nSITELAT = \"20:42:29.88\"\nSITELONG = -156.2571\n\
             SITEELEV = 3058\nTELESCOP = \"AEOS 3.67 m, Haleakala (a name longer than forty bytes)\"\n\
             DATE-OBS = \"2030-01-01T00:00:00\"\nwidth = 13\nheight = 7\n"
        );
        let frames = with_sidecar(&good).unwrap();
        for (f, t) in frames.iter().zip(&times) {
            assert_eq!(f.meta.tle, Some([l1.to_string(), l2.to_string()]));
            let site = f.meta.site.unwrap();
            assert!(
                (site.lat_deg - (20.0 + 42.0 / 60.0 + 29.88 / 3600.0)).abs() < 1e-12 && site.elev_m == Some(3058.0)
            );
            // The sidecar's telescope wins over the header's 40-byte string; its DATE-OBS does not
            // touch the trailer's times.
            assert!(f.meta.telescope.as_deref().is_some_and(|t| t.ends_with("forty bytes)")));
            assert_eq!((f.meta.time, f.meta.target.as_deref()), (Some(*t), Some("99001")));
            assert!(f.meta.warnings.iter().any(|w| w.contains("DATE-OBS ignored")), "{:?}", f.meta.warnings);
        }

        let bad_checksum = good.replace(l2, &format!("{}9", &l2[..68]));
        for (text, expect) in [
            ("target = [unclosed", "not valid TOML"),
            (bad_checksum.as_str(), "sidecar pass.ser.toml: TLE unusable: "),
            ("TLE1 = \"1 99001U\"\n", "only one of TLE1/TLE2 present"),
            ("SITELAT = 20.7\n", "latitude or a longitude but not both"),
            ("OBSGEO-X = 1.0\nOBSGEO-Y = 2.0\n", "OBSGEO-X, OBSGEO-Y and OBSGEO-Z"),
            ("OBSGEO-X = 1.0\nOBSGEO-Y = 2.0\nOBSGEO-Z = 3.0\n", "from the Earth's centre"),
            ("width = 14\nheight = 7\n", "14x7 but the SER header says 13x7"),
        ] {
            let e = with_sidecar(text).unwrap_err();
            let message = e.to_string();
            assert!(matches!(e, IngestError::Sidecar { .. }), "{text}: {message}");
            assert!(message.contains("pass.ser: ") && message.contains("sidecar pass.ser.toml: "), "{message}");
            assert!(message.contains(expect) && !message.contains("ignored"), "{text}: {message} lacks '{expect}'");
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
