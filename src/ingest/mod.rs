//! Frame readers and writers: FITS (plain, tile-compressed, gzip'd), SER video, headerless `.raw`
//! with a TOML sidecar, and 16-bit PNG/TIFF, all turned into [`Frame`]s with parsed [`FrameMeta`].
//!
//! Every byte read here comes from outside (a camera, a network share, an operator's copy), so no
//! function in this module panics on file content: a bad file is an [`IngestError`] that names the
//! file and says in one line what is wrong with it, which the daemon writes into the quarantine
//! `.reason` file. Structural checks (sizes, header blocks, frame counts) are done by this module
//! itself before any decoder sees the bytes, because decoder error messages ("error reading from
//! FITS file") do not tell an operator what to fix.
//!
//! A file can be read whole ([`read_frames`]), for its frames' shapes and metadata only
//! ([`read_frame_infos`], what the catalog records), or for some of its frames
//! ([`read_frames_at`], what a pass reads): a SER video of a whole night holds thousands of frames,
//! and the last two read only the pixels they need from it.
//!
//! Writers (used by the simulator, preprocessing and publishing) are atomic: they write a hidden
//! `.<name>.<pid>.part` file in the destination folder, fsync it and rename it into place, so a
//! watcher never sees half a file ([`is_candidate`] ignores such names).
//!
//! This module deliberately does not decide where frames go (that is `intake`, the catalog and
//! `group`), never modifies or deletes an input file, and does not sanitise header strings: a
//! target like `../../etc` is returned verbatim and made path-safe by grouping.

pub mod fits;
pub mod header;
pub mod image16;
pub mod intake;
pub mod raw;
pub mod ser;

use std::collections::{BTreeSet, HashMap};
use std::fs;
use std::path::{Path, PathBuf};

use serde::Serialize;

use crate::durable::{write_atomically, write_bytes_atomically, WriteError};
use crate::frame::{Frame, FrameInfo, FrameMeta, SampleType};

/// Settings shared by every reader.
#[derive(Clone, Debug, PartialEq)]
pub struct ReaderConfig {
    /// Header keywords that name the observed target, tried in this order; the first one present
    /// with a non-empty value wins. No FITS standard keyword exists for a satellite, so sites use
    /// NORAD catalogue numbers or free-text OBJECT names.
    pub target_keys: Vec<String>,
    /// When both DATE-OBS (or DATE-BEG) and MJD-OBS are present and differ by more than this many
    /// seconds, the frame gets a warning (the DATE string is still used: float32 MJDs written by
    /// some camera software are off by minutes).
    pub time_disagreement_warn_s: f64,
    /// How SER byte order is decided; see [`ser::SerByteOrder`].
    pub ser_byte_order: ser::SerByteOrder,
    /// How much one file may hold.
    pub limits: ReadLimits,
}

impl Default for ReaderConfig {
    fn default() -> Self {
        ReaderConfig {
            target_keys: ["NORAD_ID", "NORADID", "NORAD", "OBJECT", "SATNAME"].iter().map(|s| s.to_string()).collect(),
            time_disagreement_warn_s: 1.0,
            ser_byte_order: ser::SerByteOrder::Auto,
            limits: ReadLimits::default(),
        }
    }
}

/// Caps on what one file may make the reader hold: a small hostile file (a SER of 100 000 1×1
/// frames, a FITS cube of 5000 planes under a header of 1000 cards) would otherwise cost memory and
/// catalog space far beyond its size, and a 1 MB `.fits.gz` of zeros inflates to a gigabyte.
/// Each refusal names the limit and its configuration key. Tile decompression inside a FITS file
/// is capped by the tile sizes its header declares.
#[derive(Clone, Debug, PartialEq)]
pub struct ReadLimits {
    /// Frames one file (SER video, FITS cube) may hold: `ingest.max_frames_per_file`.
    pub max_frames_per_file: u64,
    /// Header cards one frame may carry (every frame of a cube or a video keeps them):
    /// `ingest.max_header_cards`.
    pub max_header_cards: usize,
    /// Bytes of keywords and values one frame's header may hold, and the most a sidecar file may
    /// be: `ingest.max_header_kib`. The card count alone does not bound them, since a sidecar's
    /// values (and a FITS string continued over CONTINUE cards) may be of any length.
    pub max_header_bytes: u64,
    /// How many times its own size a `.fits.gz` may inflate to (at least 64 KiB):
    /// `ingest.max_gz_expansion`.
    pub max_gz_expansion: u64,
    /// The most bytes a `.fits.gz` may inflate to, whatever its size: `ingest.max_decompressed_mib`.
    pub max_decompressed_bytes: u64,
}

impl Default for ReadLimits {
    fn default() -> Self {
        // A night's SER video at 10 frames a second for 15 minutes; headers of real cameras
        // carry a few hundred cards at most; real frames carry sensor noise in every pixel and
        // inflate 1.5-5 times, a file of zeros about 1000 times.
        ReadLimits {
            max_frames_per_file: 10_000,
            max_header_cards: 2_000,
            max_header_bytes: 256 << 10,
            max_gz_expansion: 200,
            max_decompressed_bytes: 8 << 30,
        }
    }
}

impl ReadLimits {
    pub fn check_frames(&self, n_frames: u64, path: &Path) -> Result<(), IngestError> {
        if n_frames > self.max_frames_per_file {
            return Err(IngestError::Unsupported {
                path: path.to_path_buf(),
                reason: format!(
                    "holds {n_frames} frames, more than the limit of {} (ingest.max_frames_per_file)",
                    self.max_frames_per_file
                ),
            });
        }
        Ok(())
    }

    /// Refuses a header of more cards or more keyword and value bytes than the limits allow.
    pub fn check_header(&self, cards: &[(String, String)], path: &Path) -> Result<(), IngestError> {
        if cards.len() > self.max_header_cards {
            return Err(IngestError::Unsupported {
                path: path.to_path_buf(),
                reason: format!(
                    "its header has {} cards, more than the limit of {} (ingest.max_header_cards)",
                    cards.len(),
                    self.max_header_cards
                ),
            });
        }
        let bytes: u64 = cards.iter().map(|(k, v)| (k.len() + v.len()) as u64).sum();
        if bytes > self.max_header_bytes {
            return Err(IngestError::Unsupported {
                path: path.to_path_buf(),
                reason: format!(
                    "its header holds {bytes} bytes of keywords and values, more than the limit of {} KiB \
                     (ingest.max_header_kib)",
                    self.max_header_bytes >> 10
                ),
            });
        }
        Ok(())
    }
}

/// Why a file could not be read (or written). Every variant names the file and carries a one-line
/// human reason; `Display` is `"<path>: <reason>"`.
#[derive(Debug, thiserror::Error)]
pub enum IngestError {
    /// The file could not be opened or read at all (permissions, vanished, not a regular file).
    #[error("{}: {reason}", .path.display())]
    Io { path: PathBuf, reason: String },
    /// The file has zero bytes.
    #[error("{}: zero-length file", .path.display())]
    Empty { path: PathBuf },
    /// The file ends before the data its own header announces.
    #[error("{}: truncated: {reason}", .path.display())]
    Truncated { path: PathBuf, reason: String },
    /// The file is not in the format its name claims, or its structure is broken (missing END,
    /// non-ASCII header, bad magic, impossible dimensions).
    #[error("{}: {reason}", .path.display())]
    Malformed { path: PathBuf, reason: String },
    /// A valid file of a kind that is not an image frame (random groups, SIMPLE = F, tables only,
    /// colour video, an unknown extension).
    #[error("{}: {reason}", .path.display())]
    Unsupported { path: PathBuf, reason: String },
    /// The file parsed but holds no image with data.
    #[error("{}: {reason}", .path.display())]
    NoImage { path: PathBuf, reason: String },
    /// The TOML sidecar of a `.raw` (or PNG/TIFF) frame is missing or wrong.
    #[error("{}: {reason}", .path.display())]
    Sidecar { path: PathBuf, reason: String },
    /// The decoder (cfitsio, png, tiff) refused the pixel data.
    #[error("{}: {reason}", .path.display())]
    Decode { path: PathBuf, reason: String },
    /// A writer failed.
    #[error("{}: {reason}", .path.display())]
    Write { path: PathBuf, reason: String },
}

/// A failed durable write is a write error of the file it was for.
impl From<WriteError> for IngestError {
    fn from(e: WriteError) -> IngestError {
        IngestError::Io { path: e.path, reason: e.reason }
    }
}

impl IngestError {
    /// The file the error is about.
    pub fn path(&self) -> &Path {
        match self {
            IngestError::Io { path, .. }
            | IngestError::Empty { path }
            | IngestError::Truncated { path, .. }
            | IngestError::Malformed { path, .. }
            | IngestError::Unsupported { path, .. }
            | IngestError::NoImage { path, .. }
            | IngestError::Sidecar { path, .. }
            | IngestError::Decode { path, .. }
            | IngestError::Write { path, .. } => path,
        }
    }

    /// The one-line reason without the path (what a quarantine `.reason` file holds).
    pub fn reason(&self) -> String {
        match self {
            IngestError::Empty { .. } => "zero-length file".to_string(),
            IngestError::Truncated { reason, .. } => format!("truncated: {reason}"),
            IngestError::Io { reason, .. }
            | IngestError::Malformed { reason, .. }
            | IngestError::Unsupported { reason, .. }
            | IngestError::NoImage { reason, .. }
            | IngestError::Sidecar { reason, .. }
            | IngestError::Decode { reason, .. }
            | IngestError::Write { reason, .. } => reason.clone(),
        }
    }

    pub(crate) fn io(path: &Path, what: &str, e: &std::io::Error) -> IngestError {
        IngestError::Io { path: path.to_path_buf(), reason: format!("{what}: {e}") }
    }
}

/// The value of a header card to write.
#[derive(Clone, Debug, PartialEq)]
pub enum HeaderValue {
    Str(String),
    Int(i64),
    Float(f64),
    Bool(bool),
}

impl HeaderValue {
    /// The value as text, the way readers hand card values to [`header`] (strings unquoted).
    pub fn to_text(&self) -> String {
        match self {
            HeaderValue::Str(s) => s.clone(),
            HeaderValue::Int(i) => i.to_string(),
            HeaderValue::Float(f) => format!("{f:?}"),
            HeaderValue::Bool(b) => if *b { "T" } else { "F" }.to_string(),
        }
    }
}

/// One header card to write (FITS keyword, SER/raw metadata).
#[derive(Clone, Debug, PartialEq)]
pub struct HeaderCard {
    pub key: String,
    pub value: HeaderValue,
    pub comment: Option<String>,
}

impl HeaderCard {
    pub fn new(key: impl Into<String>, value: HeaderValue) -> Self {
        HeaderCard { key: key.into(), value, comment: None }
    }

    pub fn with_comment(mut self, comment: impl Into<String>) -> Self {
        self.comment = Some(comment.into());
        self
    }
}

/// The kinds of file this module reads, decided from the name alone.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum FileKind {
    Fits,
    /// `.fits.gz`, `.fit.gz`, `.fts.gz`.
    FitsGz,
    Ser,
    Raw,
    Png,
    Tiff,
}

/// Classifies a file name by extension (case-insensitive); `None` for anything else.
pub fn file_kind(path: &Path) -> Option<FileKind> {
    let name = path.file_name()?.to_string_lossy().to_ascii_lowercase();
    let ends = |s: &str| name.len() > s.len() && name.ends_with(s);
    if ends(".fits.gz") || ends(".fit.gz") || ends(".fts.gz") {
        Some(FileKind::FitsGz)
    } else if ends(".fits") || ends(".fit") || ends(".fts") || ends(".fz") {
        Some(FileKind::Fits)
    } else if ends(".ser") {
        Some(FileKind::Ser)
    } else if ends(".raw") {
        Some(FileKind::Raw)
    } else if ends(".png") {
        Some(FileKind::Png)
    } else if ends(".tif") || ends(".tiff") {
        Some(FileKind::Tiff)
    } else {
        None
    }
}

/// Whether a path names a frame file the daemon should consider: a known extension, and not a
/// temporary or hidden name (`*.part`, `*.tmp`, names starting with `.`). Sidecars (`*.toml`) are
/// not frames. Looks at the name only.
pub fn is_candidate(path: &Path) -> bool {
    let Some(name) = path.file_name().map(|n| n.to_string_lossy().to_ascii_lowercase()) else {
        return false;
    };
    if name.starts_with('.') || name.ends_with(".part") || name.ends_with(".tmp") || name.ends_with('~') {
        return false;
    }
    file_kind(path).is_some()
}

/// Reads every frame in a file: one for FITS images and PNG/TIFF, one per plane for FITS cubes,
/// one per video frame for SER. Dispatches on the extension (see [`file_kind`]).
pub fn read_frames(path: &Path, cfg: &ReaderConfig) -> Result<Vec<Frame>, IngestError> {
    match file_kind(path) {
        Some(FileKind::Fits) | Some(FileKind::FitsGz) => fits::read(path, cfg),
        Some(FileKind::Ser) => ser::read(path, cfg),
        Some(FileKind::Raw) => raw::read(path, cfg),
        Some(FileKind::Png) | Some(FileKind::Tiff) => image16::read(path, cfg),
        None => Err(IngestError::Unsupported {
            path: path.to_path_buf(),
            reason: "unknown file extension (expected .fits/.fit/.fts/.fz[.gz], .ser, .raw, .png, .tif/.tiff)"
                .to_string(),
        }),
    }
}

/// Every frame's shape and metadata (what the catalog records). A SER video reads no pixels but
/// its first frame's (for the byte order); the other formats decode each frame, which is what
/// checks their content, and keep only its shape.
pub fn read_frame_infos(path: &Path, cfg: &ReaderConfig) -> Result<Vec<FrameInfo>, IngestError> {
    match file_kind(path) {
        Some(FileKind::Ser) => ser::read_infos(path, cfg),
        _ => Ok(read_frames(path, cfg)?.into_iter().map(FrameInfo::from).collect()),
    }
}

/// The frames of a file whose index in it is in `wanted`, in index order; an index the file does
/// not hold is left out, for the caller to name. A SER video reads only those frames' pixels, so
/// a pass that keeps a few hundred frames of a night's video never holds the rest; the other
/// formats decode the file and drop the frames not asked for.
pub fn read_frames_at(path: &Path, cfg: &ReaderConfig, wanted: &BTreeSet<u32>) -> Result<Vec<Frame>, IngestError> {
    match file_kind(path) {
        Some(FileKind::Ser) => ser::read_selected(path, cfg, wanted),
        _ => Ok(read_frames(path, cfg)?.into_iter().filter(|f| wanted.contains(&f.meta.index_in_file)).collect()),
    }
}

/// The listed frames (a file and the frame's index in it), in list order. Each file is read once
/// with [`read_frames_at`], for all its listed frames, files in the order of their first listed
/// frame (so an error names the earliest). A frame its file does not hold is `None`, for the
/// caller to name, and so is a frame listed a second time.
pub fn read_listed_frames(list: &[(&Path, u32)], cfg: &ReaderConfig) -> Result<Vec<Option<Frame>>, IngestError> {
    let mut files: Vec<(&Path, BTreeSet<u32>)> = Vec::new();
    let mut file_of: HashMap<&Path, usize> = HashMap::new();
    for &(path, idx) in list {
        let k = *file_of.entry(path).or_insert_with(|| {
            files.push((path, BTreeSet::new()));
            files.len() - 1
        });
        files[k].1.insert(idx);
    }
    let mut decoded: HashMap<(&Path, u32), Frame> = HashMap::with_capacity(list.len());
    for (path, indices) in &files {
        for frame in read_frames_at(path, cfg, indices)? {
            decoded.insert((*path, frame.meta.index_in_file), frame);
        }
    }
    Ok(list.iter().map(|key| decoded.remove(key)).collect())
}

/// Cheap structural completeness check, without decoding every pixel: FITS sizes are a multiple of
/// 2880 and hold every HDU their headers announce; gzip'd and tile-compressed FITS, PNG and TIFF
/// decode; SER holds 178 + N·frame bytes (plus an optional trailer); raw matches its sidecar.
/// The daemon uses it to decide that a file whose size has settled is really complete.
pub fn check_complete(path: &Path) -> Result<(), IngestError> {
    match file_kind(path) {
        Some(FileKind::Fits) | Some(FileKind::FitsGz) => fits::check_complete(path),
        Some(FileKind::Ser) => ser::check_complete(path),
        Some(FileKind::Raw) => raw::check_complete(path),
        Some(FileKind::Png) | Some(FileKind::Tiff) => image16::check_complete(path),
        None => {
            Err(IngestError::Unsupported { path: path.to_path_buf(), reason: "unknown file extension".to_string() })
        }
    }
}

/// What `satd inspect` prints for one file: whether it reads and why not, its geometry, pixel
/// statistics and header metadata, plus `dtype` and `n_frames`.
///
/// One report per file. For a multi-frame file (SER video, FITS cube) `width`/`height`, `hdu` and
/// `meta` are the first frame's, while `n_masked`, `min`, `max` and `mean` cover all frames.
/// Statistics are over valid physical pixels (after BZERO/BSCALE; BLANK and NaN excluded).
#[derive(Clone, Debug, Serialize)]
pub struct InspectReport {
    pub path: PathBuf,
    pub ok: bool,
    pub reason: Option<String>,
    pub hdu: Option<usize>,
    pub width: Option<usize>,
    pub height: Option<usize>,
    pub n_masked: Option<usize>,
    pub min: Option<f64>,
    pub max: Option<f64>,
    pub mean: Option<f64>,
    pub meta: Option<FrameMeta>,
    pub dtype: Option<SampleType>,
    pub n_frames: Option<usize>,
}

/// Reads a file and summarises it; never fails (a bad file gives `ok: false` and the reason).
pub fn inspect(path: &Path, cfg: &ReaderConfig) -> InspectReport {
    let mut report = InspectReport {
        path: path.to_path_buf(),
        ok: false,
        reason: None,
        hdu: None,
        width: None,
        height: None,
        n_masked: None,
        min: None,
        max: None,
        mean: None,
        meta: None,
        dtype: None,
        n_frames: None,
    };
    let frames = match read_frames(path, cfg) {
        Ok(frames) => frames,
        Err(e) => {
            report.reason = Some(e.reason());
            return report;
        }
    };
    let Some(first) = frames.first() else {
        report.reason = Some("no frames in file".to_string());
        return report;
    };
    let (mut n, mut n_masked) = (0usize, 0usize);
    let (mut min, mut max, mut sum) = (f64::INFINITY, f64::NEG_INFINITY, 0.0f64);
    for frame in &frames {
        for (&p, &ok) in frame.pixels.iter().zip(&frame.valid) {
            if ok {
                let p = p as f64;
                n += 1;
                min = min.min(p);
                max = max.max(p);
                sum += p;
            } else {
                n_masked += 1;
            }
        }
    }
    report.ok = true;
    report.hdu = first.meta.hdu;
    report.width = Some(first.width);
    report.height = Some(first.height);
    report.n_masked = Some(n_masked);
    if n > 0 {
        report.min = Some(min);
        report.max = Some(max);
        report.mean = Some(sum / n as f64);
    }
    report.dtype = first.meta.sample_type;
    report.n_frames = Some(frames.len());
    report.meta = Some(first.meta.clone());
    report
}

/// Builds a frame from decoded samples and a mask; the caller guarantees the lengths (checked
/// again here so a reader bug becomes an error, not a panic in `Frame::new`).
pub(crate) fn make_frame(
    path: &Path,
    width: usize,
    height: usize,
    pixels: Vec<f32>,
    valid: Vec<bool>,
    mut meta: FrameMeta,
) -> Result<Frame, IngestError> {
    header::derive_fov(&mut meta, width, height);
    let n = width.saturating_mul(height);
    if pixels.len() != n || valid.len() != n {
        return Err(IngestError::Decode {
            path: path.to_path_buf(),
            reason: format!("decoder returned {} samples for a {width}x{height} frame", pixels.len()),
        });
    }
    Ok(Frame { width, height, pixels, valid, meta })
}

/// Reads a whole input file, mapping an empty file to [`IngestError::Empty`].
pub(crate) fn read_input(path: &Path) -> Result<Vec<u8>, IngestError> {
    let bytes = fs::read(path).map_err(|e| IngestError::io(path, "cannot read file", &e))?;
    if bytes.is_empty() {
        return Err(IngestError::Empty { path: path.to_path_buf() });
    }
    Ok(bytes)
}

/// File size without reading it, mapping an empty file to [`IngestError::Empty`].
pub(crate) fn file_len(path: &Path) -> Result<u64, IngestError> {
    let md = fs::metadata(path).map_err(|e| IngestError::io(path, "cannot stat file", &e))?;
    if !md.is_file() {
        return Err(IngestError::Io { path: path.to_path_buf(), reason: "not a regular file".to_string() });
    }
    if md.len() == 0 {
        return Err(IngestError::Empty { path: path.to_path_buf() });
    }
    Ok(md.len())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::durable::temp_path_for;

    #[test]
    fn candidates_by_name() {
        for yes in ["a.fits", "A.FIT", "b.fts", "c.fits.fz", "d.fits.gz", "e.ser", "f.raw", "g.png", "h.tif", "i.tiff"]
        {
            assert!(is_candidate(Path::new(yes)), "{yes}");
        }
        for no in [".a.fits", "a.fits.part", "a.fits.tmp", "a.raw.toml", "a.toml", "a.txt", "fits", ".fits", "a.fits~"]
        {
            assert!(!is_candidate(Path::new(no)), "{no}");
        }
        assert!(!is_candidate(&temp_path_for(Path::new("/x/y.fits"))));
    }

    #[test]
    fn error_display_names_path_and_reason() {
        let e = IngestError::Truncated { path: "/d/x.fits".into(), reason: "header says more".into() };
        assert_eq!(e.to_string(), "/d/x.fits: truncated: header says more");
        assert_eq!(e.reason(), "truncated: header says more");
        assert_eq!(IngestError::Empty { path: "/d/e.fits".into() }.to_string(), "/d/e.fits: zero-length file");
    }
}
