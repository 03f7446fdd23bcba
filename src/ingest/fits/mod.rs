//! FITS frames: a structural parser of our own plus cfitsio (bundled through `fitsio-sys`) for the
//! pixels, and atomic FITS writers.
//!
//! Before cfitsio sees a file, [`scan()`] walks its HDUs itself: 2880-byte header blocks of
//! printable ASCII, an END card, `SIMPLE = T`, legal BITPIX and NAXISn, and data that fits in the
//! file. That turns "error reading from FITS file" into reasons an operator can act on ("truncated:
//! header says 512x512 BITPIX 16 = 524288 data bytes, file has 100000"). cfitsio then decodes the
//! first image HDU with data (NAXIS > 0, every axis > 0; a tile-compressed image is a BINTABLE with
//! ZIMAGE = T) from an in-memory copy of the bytes we checked, so extended-filename syntax in a
//! hostile file name (`x.fits[1]`) can never change what is opened, and `.gz` files are gunzipped
//! once, here.
//!
//! Pixels are read as f64 with BZERO/BSCALE applied and a null flag per pixel: cfitsio compares the
//! raw stored integer with BLANK (ZBLANK for compressed images) and flags NaN in float images, so
//! masking never depends on float equality after scaling. Values become f32 in the [`Frame`]; a
//! non-finite value, or one beyond f32 range, is masked too. Masked pixels hold 0.
//!
//! A cube (NAXIS = 3, or more with the extra axes flattened) gives one frame per plane, with
//! `index_in_file` the plane number. Random groups, SIMPLE = F and files without image data are
//! rejected with their reason. We use `fitsio-sys` directly rather than the `fitsio` wrapper because
//! the wrapper panics on some legal headers (e.g. unsigned 64-bit images) and on non-UTF-8 paths.
//!
//! **Tile-compressed input is checked before cfitsio decodes it**, because cfitsio 3.49's tile
//! decoders trust the file (see `tiles`).
//!
//! Where things are: this file holds the public entry points ([`read`], [`check_complete`], the
//! re-exported [`scan()`], [`write_u16`] and [`write_f32`]) and the layout types; `scan` walks
//! headers and parses cards, `tiles` checks tile-compressed tables and their streams, `write` holds
//! the writers, and `ffi` every call into cfitsio (and so every `unsafe` block of this module).
//!
//! Not done here: WCS beyond the pixel scale (see `header`), tables, writing anything but 2-D
//! images.

mod ffi;
mod scan;
mod tiles;
mod write;

use std::ffi::c_char;
use std::fs;
use std::io::Read;
use std::path::Path;

use super::{header, make_frame, FileKind, IngestError, ReadLimits, ReaderConfig};
use crate::frame::{Frame, FrameMeta, SampleType, SourceFormat};

use ffi::MemFits;
pub use scan::scan;
use tiles::check_tiles;
pub use write::{write_f32, write_u16};

/// FITS block size: headers and data are padded to multiples of it.
pub const BLOCK: u64 = 2880;
/// Largest image (pixels, all planes) we decode; a tile-compressed header can claim any size in a
/// tiny file, and decoding 10^10 pixels would exhaust memory rather than fail cleanly.
pub const MAX_PIXELS: u64 = 1 << 30;
/// A tile-compressed image may expand at most this many times its stored bytes (lossless
/// compression of real frames stays far below; GZIP of an all-zero frame reaches about 1000).
const MAX_COMPRESSION_RATIO: u64 = 4096;
/// Pixels decoded per cfitsio call.
const READ_CHUNK: usize = 1 << 20;

/// Tile compression for [`write_u16`] (lossless for integer images).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum FitsCompression {
    Rice,
    Gzip,
    Hcompress,
    Plio,
}

impl FitsCompression {
    fn cfitsio_letter(self) -> &'static str {
        match self {
            FitsCompression::Rice => "R",
            FitsCompression::Gzip => "G",
            FitsCompression::Hcompress => "H",
            FitsCompression::Plio => "P",
        }
    }
}

/// Where an HDU's header and data lie, and the structural keywords that describe it.
#[derive(Clone, Debug, PartialEq)]
pub struct HduLayout {
    /// 0 = primary.
    pub index: usize,
    pub header_start: u64,
    pub data_start: u64,
    /// Data bytes the header announces, before padding to 2880.
    pub data_bytes: u64,
    /// "PRIMARY", or the XTENSION value ("IMAGE", "BINTABLE", ...).
    pub kind: String,
    pub bitpix: i64,
    /// NAXIS1, NAXIS2, ... (NAXIS1 is the row length).
    pub naxes: Vec<u64>,
    /// Every card as (keyword, value text), strings unquoted; COMMENT/HISTORY keep their text.
    pub cards: Vec<(String, String)>,
    /// For a tile-compressed image (BINTABLE with ZIMAGE = T): ZBITPIX and ZNAXISn.
    pub compressed: Option<(i64, Vec<u64>)>,
}

impl HduLayout {
    /// The image's sample BITPIX and axes, compressed or not; `None` for a non-image HDU.
    pub fn image_shape(&self) -> Option<(i64, &[u64])> {
        if let Some((zbitpix, znaxes)) = &self.compressed {
            return Some((*zbitpix, znaxes));
        }
        (self.kind == "PRIMARY" || self.kind == "IMAGE").then_some((self.bitpix, &self.naxes))
    }

    /// An image HDU with data: NAXIS > 0 and every axis > 0.
    pub fn has_image_data(&self) -> bool {
        matches!(self.image_shape(), Some((_, axes)) if !axes.is_empty() && axes.iter().all(|&n| n > 0))
    }

    fn card(&self, key: &str) -> Option<&str> {
        self.cards.iter().find(|(k, _)| k == key).map(|(_, v)| v.as_str())
    }

    fn padded_end(&self) -> u64 {
        self.data_start.saturating_add(pad(self.data_bytes))
    }
}

/// The result of walking a file's HDUs.
#[derive(Clone, Debug, PartialEq)]
pub struct FitsLayout {
    pub hdus: Vec<HduLayout>,
    pub file_len: u64,
    /// Oddities that do not stop reading (trailing bytes, missing final padding, a broken HDU after
    /// the image); `check_complete` treats them as incomplete.
    pub warnings: Vec<String>,
}

fn pad(n: u64) -> u64 {
    n.div_ceil(BLOCK).saturating_mul(BLOCK)
}

/// Reads a FITS file (plain, tile-compressed or gzip'd) into frames.
pub fn read(path: &Path, cfg: &ReaderConfig) -> Result<Vec<Frame>, IngestError> {
    let bytes = load_bytes(path, &cfg.limits)?;
    let layout = scan(&bytes, path)?;
    let image = layout.hdus.iter().find(|h| h.has_image_data()).ok_or_else(|| no_image(path, &layout))?;
    let (bitpix, axes) = image.image_shape().ok_or_else(|| no_image(path, &layout))?;
    let axes = axes.to_vec();
    if axes.len() < 2 {
        return Err(IngestError::Unsupported {
            path: path.to_path_buf(),
            reason: format!("HDU {} holds 1-D data ({} samples), not an image", image.index, axes[0]),
        });
    }
    let (width, height) = (axes[0], axes[1]);
    let n_planes = axes[2..].iter().try_fold(1u64, |a, &n| a.checked_mul(n)).unwrap_or(u64::MAX);
    check_image_size(image, &axes, path)?;
    cfg.limits.check_frames(n_planes, path)?;
    // Within MAX_PIXELS, so these fit usize on 64-bit targets.
    let (width, height, n_planes) = (width as usize, height as usize, n_planes as usize);
    let plane_len = width * height;

    if image.compressed.is_some() {
        check_tiles(&bytes, image, path)?;
    }
    let mut mem = MemFits::open(bytes, path)?;
    mem.move_to(image.index, path)?;
    let sample_type = sample_type(bitpix, image);
    let cards = metadata_cards(&layout, image);
    cfg.limits.check_header(&cards, path)?;
    let mut base = FrameMeta::for_path(path);
    base.format = Some(SourceFormat::Fits);
    base.sample_type = Some(sample_type);
    base.hdu = Some(image.index);
    header::fill_meta(&mut base, &cards, cfg);
    base.warnings.extend(layout.warnings.iter().cloned());

    let mut frames = Vec::with_capacity(n_planes);
    // Decoded in chunks so the f64 staging buffer stays small whatever the frame size.
    let chunk = plane_len.min(READ_CHUNK);
    let mut values = vec![0f64; chunk];
    let mut nulls = vec![0 as c_char; chunk];
    let mut n_out_of_range = 0usize;
    for plane in 0..n_planes {
        let mut pixels = Vec::with_capacity(plane_len);
        let mut valid = Vec::with_capacity(plane_len);
        let mut done = 0usize;
        while done < plane_len {
            let n = chunk.min(plane_len - done);
            let first = (plane * plane_len + done) as i64 + 1;
            mem.read_pixels(first, &mut values[..n], &mut nulls[..n], path)?;
            for (&v, &null) in values[..n].iter().zip(&nulls[..n]) {
                let p = v as f32;
                let ok = null == 0 && p.is_finite();
                if null == 0 && v.is_finite() && !p.is_finite() {
                    n_out_of_range += 1;
                }
                pixels.push(if ok { p } else { 0.0 });
                valid.push(ok);
            }
            done += n;
        }
        let mut meta = base.clone();
        meta.index_in_file = plane as u32;
        if n_out_of_range > 0 {
            meta.warnings.push(format!("{n_out_of_range} pixels beyond f32 range masked"));
        }
        frames.push(make_frame(path, width, height, pixels, valid, meta)?);
    }
    Ok(frames)
}

/// Refuses images beyond [`MAX_PIXELS`] and compressed images that claim to expand more than
/// [`MAX_COMPRESSION_RATIO`] times (a tiny hostile file must not make us allocate gigabytes).
/// Returns the pixel count.
fn check_image_size(hdu: &HduLayout, axes: &[u64], path: &Path) -> Result<u64, IngestError> {
    let n_pixels = axes.iter().fold(1u64, |a, &n| a.saturating_mul(n));
    let shape = axes.iter().map(|n| n.to_string()).collect::<Vec<_>>().join("x");
    if n_pixels > MAX_PIXELS {
        return Err(IngestError::Unsupported {
            path: path.to_path_buf(),
            reason: format!(
                "HDU {} claims {n_pixels} pixels ({shape}), more than this reader's limit of {MAX_PIXELS}",
                hdu.index
            ),
        });
    }
    if let Some((zbitpix, _)) = hdu.compressed {
        let image_bytes = n_pixels.saturating_mul(zbitpix.unsigned_abs() / 8);
        if image_bytes > MAX_COMPRESSION_RATIO.saturating_mul(hdu.data_bytes).max(1 << 24) {
            return Err(IngestError::Malformed {
                path: path.to_path_buf(),
                reason: format!(
                    "HDU {} claims a {shape} image ({image_bytes} bytes) stored in {} bytes: not a plausible compression",
                    hdu.index, hdu.data_bytes
                ),
            });
        }
    }
    Ok(n_pixels)
}

fn no_image(path: &Path, layout: &FitsLayout) -> IngestError {
    let kinds: Vec<String> = layout
        .hdus
        .iter()
        .map(|h| {
            let shape = h.image_shape().map(|(_, a)| a.iter().map(|n| n.to_string()).collect::<Vec<_>>().join("x"));
            format!("{} {}", h.kind, shape.filter(|s| !s.is_empty()).unwrap_or_else(|| "no data".into()))
        })
        .collect();
    IngestError::NoImage { path: path.to_path_buf(), reason: format!("no image HDU with data ({})", kinds.join(", ")) }
}

fn malformed(path: &Path, reason: String) -> IngestError {
    IngestError::Malformed { path: path.to_path_buf(), reason }
}

/// The stored sample type: BITPIX, with the unsigned conventions (BZERO = 2^15, 2^31, BSCALE = 1).
fn sample_type(bitpix: i64, hdu: &HduLayout) -> SampleType {
    let num = |k: &str| hdu.card(k).and_then(|v| v.trim().replace(['D', 'd'], "E").parse::<f64>().ok());
    let bzero = num("BZERO").unwrap_or(0.0);
    let unit_scale = num("BSCALE").unwrap_or(1.0) == 1.0;
    match bitpix {
        8 => SampleType::U8,
        16 if unit_scale && bzero == 32768.0 => SampleType::U16,
        16 => SampleType::I16,
        32 if unit_scale && bzero == 2_147_483_648.0 => SampleType::U32,
        32 => SampleType::I32,
        64 => SampleType::I64,
        -32 => SampleType::F32,
        _ => SampleType::F64,
    }
}

/// Keywords that describe the storage, not the observation: dropped from a compressed HDU's cards
/// (the table that holds the tiles) so `FrameMeta::header` reads like the image's own header.
fn is_storage_keyword(key: &str) -> bool {
    const EXACT: &[&str] = &[
        "XTENSION", "BITPIX", "NAXIS", "PCOUNT", "GCOUNT", "TFIELDS", "ZIMAGE", "ZBITPIX", "ZNAXIS", "ZCMPTYPE",
        "ZQUANTIZ", "ZDITHER0", "ZSIMPLE", "ZEXTEND", "ZTENSION", "ZPCOUNT", "ZGCOUNT", "ZHECKSUM", "ZDATASUM",
        "ZBLOCKED", "ZBLANK", "THEAP", "CHECKSUM", "DATASUM",
    ];
    const PREFIXES: &[&str] =
        &["NAXIS", "TTYPE", "TFORM", "TUNIT", "TDIM", "ZNAXIS", "ZTILE", "ZNAME", "ZVAL", "TZERO", "TSCAL"];
    EXACT.contains(&key)
        || PREFIXES.iter().any(|p| key.starts_with(p) && key[p.len()..].bytes().all(|b| b.is_ascii_digit()))
}

/// The cards metadata is parsed from: the image HDU's own, then the primary header's keywords the
/// image HDU does not repeat (multi-extension files keep DATE-OBS/OBJECT in the primary).
fn metadata_cards(layout: &FitsLayout, image: &HduLayout) -> Vec<(String, String)> {
    let mut cards: Vec<(String, String)> = if image.compressed.is_some() {
        image.cards.iter().filter(|(k, _)| !is_storage_keyword(k)).cloned().collect()
    } else {
        image.cards.clone()
    };
    if image.index > 0 {
        if let Some(primary) = layout.hdus.first() {
            const STRUCTURAL: &[&str] =
                &["SIMPLE", "BITPIX", "EXTEND", "BZERO", "BSCALE", "BLANK", "COMMENT", "HISTORY", ""];
            let inherited: Vec<(String, String)> = primary
                .cards
                .iter()
                .filter(|(k, _)| !STRUCTURAL.contains(&k.as_str()) && !k.starts_with("NAXIS"))
                .filter(|(k, _)| !cards.iter().any(|(ck, _)| ck == k))
                .cloned()
                .collect();
            cards.extend(inherited);
        }
    }
    cards
}

fn load_bytes(path: &Path, limits: &ReadLimits) -> Result<Vec<u8>, IngestError> {
    let raw = super::read_input(path)?;
    if super::file_kind(path) != Some(FileKind::FitsGz) {
        return Ok(raw);
    }
    gunzip(&raw, path, limits)
}

fn gunzip(raw: &[u8], path: &Path, limits: &ReadLimits) -> Result<Vec<u8>, IngestError> {
    let by_ratio = (raw.len() as u64).saturating_mul(limits.max_gz_expansion).max(64 << 10);
    let cap = by_ratio.min(limits.max_decompressed_bytes);
    let mut out = Vec::new();
    let mut dec = flate2::read::MultiGzDecoder::new(raw).take(cap + 1);
    dec.read_to_end(&mut out).map_err(|e| IngestError::Decode {
        path: path.to_path_buf(),
        reason: format!("gzip data cannot be decoded: {e}"),
    })?;
    if out.len() as u64 > cap {
        return Err(IngestError::Unsupported {
            path: path.to_path_buf(),
            reason: if by_ratio <= limits.max_decompressed_bytes {
                format!(
                    "gzip expands to more than {cap} bytes, {} times its {} bytes (ingest.max_gz_expansion, \
                     against gzip bombs)",
                    limits.max_gz_expansion,
                    raw.len()
                )
            } else {
                format!(
                    "gzip expands to more than {} MiB (ingest.max_decompressed_mib, against gzip bombs)",
                    limits.max_decompressed_bytes >> 20
                )
            },
        });
    }
    if out.is_empty() {
        return Err(IngestError::Empty { path: path.to_path_buf() });
    }
    Ok(out)
}

/// Structural completeness (see [`super::check_complete`]): every HDU complete and padded, the size
/// a multiple of 2880 with nothing after the last HDU; compressed images must decode.
pub fn check_complete(path: &Path) -> Result<(), IngestError> {
    let incomplete = |reason: String| IngestError::Truncated { path: path.to_path_buf(), reason };
    let (layout, bytes) = if super::file_kind(path) == Some(FileKind::FitsGz) {
        // The default limits: a file they refuse is never complete here, and after the watcher's
        // grace period goes to intake, which applies the configured ones and names them.
        let bytes = load_bytes(path, &ReadLimits::default())?;
        (scan(&bytes, path)?, Some(bytes))
    } else {
        let len = super::file_len(path)?;
        let file = fs::File::open(path).map_err(|e| IngestError::io(path, "cannot open", &e))?;
        (scan::scan_file(file, len, path)?, None)
    };
    if let Some(w) = layout.warnings.first() {
        return Err(incomplete(w.clone()));
    }
    if layout.file_len % BLOCK != 0 {
        return Err(incomplete(format!("size {} is not a multiple of 2880", layout.file_len)));
    }
    if layout.hdus.iter().any(|h| h.compressed.is_some()) {
        let bytes = match bytes {
            Some(b) => b,
            None => super::read_input(path)?,
        };
        for hdu in layout.hdus.iter().filter(|h| h.compressed.is_some() && h.has_image_data()) {
            check_tiles(&bytes, hdu, path)?;
        }
        let mut mem = MemFits::open(bytes, path)?;
        for hdu in layout.hdus.iter().filter(|h| h.compressed.is_some() && h.has_image_data()) {
            let (_, axes) = hdu.image_shape().unwrap_or((0, &[]));
            let n = check_image_size(hdu, axes, path)? as usize;
            mem.move_to(hdu.index, path)?;
            let chunk = n.min(READ_CHUNK);
            let mut values = vec![0f64; chunk];
            let mut nulls = vec![0 as c_char; chunk];
            let mut done = 0usize;
            while done < n {
                let k = chunk.min(n - done);
                mem.read_pixels(done as i64 + 1, &mut values[..k], &mut nulls[..k], path)?;
                done += k;
            }
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A hand-built primary HDU: cards, then big-endian i16 samples, both padded to 2880.
    fn handmade(cards: &[&str], samples: &[i16]) -> Vec<u8> {
        let mut text: String = cards.iter().map(|c| format!("{c:<80}")).collect();
        text.push_str(&format!("{:<80}", "END"));
        let mut bytes = text.into_bytes();
        bytes.resize(bytes.len().div_ceil(2880) * 2880, b' ');
        let start = bytes.len();
        bytes.extend(samples.iter().flat_map(|v| v.to_be_bytes()));
        bytes.resize(start + (bytes.len() - start).div_ceil(2880) * 2880, 0);
        bytes
    }

    #[test]
    fn cube_planes_become_frames() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("cube.fits");
        let samples: Vec<i16> = (0..3 * 2 * 4).map(|i| i as i16).collect();
        let cards = [
            "SIMPLE  =                    T",
            "BITPIX  =                   16",
            "NAXIS   =                    3",
            "NAXIS1  =                    3",
            "NAXIS2  =                    2",
            "NAXIS3  =                    4",
            "OBJECT  = 'cube'",
        ];
        std::fs::write(&path, handmade(&cards, &samples)).unwrap();
        let frames = read(&path, &ReaderConfig::default()).unwrap();
        assert_eq!(frames.len(), 4);
        for (k, f) in frames.iter().enumerate() {
            assert_eq!((f.width, f.height, f.meta.index_in_file), (3, 2, k as u32));
            let want: Vec<f32> = (0..6).map(|i| (k * 6 + i) as f32).collect();
            assert_eq!(f.pixels, want);
        }
        check_complete(&path).unwrap();
    }

    #[test]
    fn blank_compares_raw_integers_before_scaling() {
        // Unsigned 16-bit convention: raw -32768 is physical 0, and it is the BLANK value.
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("blank16.fits");
        let cards = [
            "SIMPLE  =                    T",
            "BITPIX  =                   16",
            "NAXIS   =                    2",
            "NAXIS1  =                    2",
            "NAXIS2  =                    2",
            "BZERO   =                32768",
            "BSCALE  =                    1",
            "BLANK   =               -32768",
        ];
        std::fs::write(&path, handmade(&cards, &[-32768, -32767, 0, 32767])).unwrap();
        let f = &read(&path, &ReaderConfig::default()).unwrap()[0];
        assert_eq!(f.valid, vec![false, true, true, true]);
        assert_eq!(f.pixels[1..], [1.0, 32768.0, 65535.0]);
        assert_eq!(f.meta.sample_type, Some(SampleType::U16));
        // With BSCALE 2 the physical value of a BLANK pixel would be -32768: still masked by raw.
        let path = dir.path().join("blank_scaled.fits");
        let cards = [
            "SIMPLE  =                    T",
            "BITPIX  =                   16",
            "NAXIS   =                    2",
            "NAXIS1  =                    2",
            "NAXIS2  =                    1",
            "BZERO   =                32768",
            "BSCALE  =                    2",
            "BLANK   =                  -99",
        ];
        std::fs::write(&path, handmade(&cards, &[-99, -98])).unwrap();
        let f = &read(&path, &ReaderConfig::default()).unwrap()[0];
        assert_eq!(f.valid, vec![false, true]);
        assert_eq!(f.pixels[1], (32768 - 196) as f32);
        assert_eq!(f.meta.sample_type, Some(SampleType::I16));
    }
}
