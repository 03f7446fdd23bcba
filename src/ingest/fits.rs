//! FITS frames: a structural parser of our own plus cfitsio (bundled through `fitsio-sys`) for the
//! pixels, and atomic FITS writers.
//!
//! Before cfitsio sees a file, [`scan`] walks its HDUs itself: 2880-byte header blocks of printable
//! ASCII, an END card, `SIMPLE = T`, legal BITPIX and NAXISn, and data that fits in the file. That
//! turns "error reading from FITS file" into reasons an operator can act on ("truncated: header says
//! 512x512 BITPIX 16 = 524288 data bytes, file has 100000"). cfitsio then decodes the first image
//! HDU with data (NAXIS > 0, every axis > 0; a tile-compressed image is a BINTABLE with ZIMAGE = T)
//! from an in-memory copy of the bytes we checked, so extended-filename syntax in a hostile file
//! name (`x.fits[1]`) can never change what is opened, and `.gz` files are gunzipped once, here.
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
//! **Tile-compressed input is checked before cfitsio decodes it** (`check_tiles`): the seeded
//! mutation harness (tests/bad_input.rs) run under valgrind showed that cfitsio 3.49's tile
//! decoders trust the file: the H-decompressor writes as many pixels as its stream claims, the
//! Rice decoder reads past its buffer on a corrupt stream, a GZIP tile of the wrong width is read
//! as doubles, and a bad tiling keyword (missing, non-numeric or overflowing ZVALn, ZTILEn larger
//! than the image, table rows not matching the tile count) leaves its table description
//! half-initialised and later dereferences it. Each of those is refused here with a reason. What
//! remains is the H-decompressor reading (never writing) past the end of a corrupt stream; there is
//! no cheap way to bound it short of reimplementing the decoder.
//!
//! Not done here: WCS beyond the pixel scale (see `header`), tables, writing anything but 2-D
//! images.

use std::ffi::{c_char, c_int, c_long, c_void, CString};
use std::fs;
use std::io::{Read, Seek, SeekFrom};
use std::path::Path;
use std::ptr;

use fitsio::sys;

use super::{header, make_frame, write_atomically, FileKind, HeaderCard, HeaderValue, IngestError, ReaderConfig};
use crate::frame::{Frame, FrameMeta, SampleType, SourceFormat};

/// FITS block size: headers and data are padded to multiples of it.
pub const BLOCK: u64 = 2880;
const CARD: usize = 80;
/// Largest decompressed `.gz` we accept (a guard against gzip bombs in a drop folder).
const MAX_GZ_BYTES: u64 = 8 << 30;
/// A `.gz` file may inflate to at most this many times its own size (and at least 64 KiB). Real
/// frames carry sensor noise in every pixel and inflate 1.5-5 times; a file of zeros reaches about
/// 1000, which is how a 1 MB file claims a gigabyte.
pub const MAX_GZ_EXPANSION: u64 = 200;
/// Largest image (pixels, all planes) we decode; a tile-compressed header can claim any size in a
/// tiny file, and decoding 10^10 pixels would exhaust memory rather than fail cleanly.
pub const MAX_PIXELS: u64 = 1 << 30;
/// A tile-compressed image may expand at most this many times its stored bytes (lossless
/// compression of real frames stays far below; GZIP of an all-zero frame reaches about 1000).
const MAX_COMPRESSION_RATIO: u64 = 4096;
/// Pixels decoded per cfitsio call.
const READ_CHUNK: usize = 1 << 20;
/// Header blocks we read before giving up on finding END (a 100 MB header is not a camera frame).
const MAX_HEADER_BLOCKS: u64 = 36_000;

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

/// Reads `len` bytes at `offset` from wherever the file's bytes are (memory or disk); returns fewer
/// bytes at end of file.
trait ByteSource {
    fn len(&self) -> u64;
    fn read_at(&mut self, offset: u64, len: usize) -> std::io::Result<Vec<u8>>;
}

impl ByteSource for &[u8] {
    fn len(&self) -> u64 {
        <[u8]>::len(self) as u64
    }
    fn read_at(&mut self, offset: u64, len: usize) -> std::io::Result<Vec<u8>> {
        let start = usize::try_from(offset).unwrap_or(usize::MAX).min(<[u8]>::len(self));
        let end = start.saturating_add(len).min(<[u8]>::len(self));
        Ok(self[start..end].to_vec())
    }
}

struct FileSource {
    file: fs::File,
    len: u64,
}

impl ByteSource for FileSource {
    fn len(&self) -> u64 {
        self.len
    }
    fn read_at(&mut self, offset: u64, len: usize) -> std::io::Result<Vec<u8>> {
        self.file.seek(SeekFrom::Start(offset))?;
        let mut buf = Vec::with_capacity(len);
        (&mut self.file).take(len as u64).read_to_end(&mut buf)?;
        Ok(buf)
    }
}

/// Walks every HDU of a FITS byte stream, checking structure (see the module docs). Errors are for
/// problems in the primary HDU or in the first image HDU with data; problems after it become
/// warnings so a readable image is still read.
pub fn scan(bytes: &[u8], path: &Path) -> Result<FitsLayout, IngestError> {
    let mut src: &[u8] = bytes;
    scan_source(&mut src, path)
}

fn scan_source(src: &mut dyn ByteSource, path: &Path) -> Result<FitsLayout, IngestError> {
    let file_len = src.len();
    if file_len == 0 {
        return Err(IngestError::Empty { path: path.to_path_buf() });
    }
    let mut layout = FitsLayout { hdus: Vec::new(), file_len, warnings: Vec::new() };
    let mut offset = 0u64;
    while offset < file_len {
        let index = layout.hdus.len();
        let image_found = layout.hdus.iter().any(|h| h.has_image_data());
        match scan_hdu(src, path, index, offset) {
            Ok(hdu) => {
                if index == 0 {
                    check_primary(&hdu, path)?;
                }
                let data_end = hdu.data_start.saturating_add(hdu.data_bytes);
                if data_end > file_len {
                    let err = truncation(path, &hdu, file_len);
                    if image_found {
                        layout.warnings.push(err.reason());
                        break;
                    }
                    return Err(err);
                }
                offset = hdu.padded_end();
                if offset > file_len {
                    layout.warnings.push(format!("HDU {index} lacks the padding to a multiple of 2880 bytes"));
                }
                layout.hdus.push(hdu);
            }
            Err(e) if index > 0 && image_found => {
                layout.warnings.push(format!("ignored after HDU {}: {}", index - 1, e.reason()));
                break;
            }
            Err(e) => return Err(e),
        }
    }
    Ok(layout)
}

fn truncation(path: &Path, hdu: &HduLayout, file_len: u64) -> IngestError {
    let have = file_len.saturating_sub(hdu.data_start);
    let shape = hdu.naxes.iter().map(|n| n.to_string()).collect::<Vec<_>>().join("x");
    let hdu_name = if hdu.index == 0 { String::new() } else { format!("HDU {} ", hdu.index) };
    IngestError::Truncated {
        path: path.to_path_buf(),
        reason: format!(
            "{hdu_name}header says {shape} BITPIX {} = {} data bytes, file has {have}",
            hdu.bitpix, hdu.data_bytes
        ),
    }
}

fn check_primary(hdu: &HduLayout, path: &Path) -> Result<(), IngestError> {
    let unsupported = |reason: &str| IngestError::Unsupported { path: path.to_path_buf(), reason: reason.to_string() };
    match hdu.card("SIMPLE").map(str::trim) {
        Some("T") => {}
        Some("F") => return Err(unsupported("SIMPLE = F: not a standard FITS file")),
        _ => return Err(malformed(path, "not a FITS file: SIMPLE = T is not the first card".to_string())),
    }
    if hdu.card("GROUPS").map(str::trim) == Some("T") && hdu.naxes.first() == Some(&0) {
        return Err(unsupported("random groups FITS is not an image"));
    }
    Ok(())
}

fn malformed(path: &Path, reason: String) -> IngestError {
    IngestError::Malformed { path: path.to_path_buf(), reason }
}

/// Parses one HDU's header starting at `offset` and computes where its data lie.
fn scan_hdu(src: &mut dyn ByteSource, path: &Path, index: usize, offset: u64) -> Result<HduLayout, IngestError> {
    let mut cards: Vec<(String, String)> = Vec::new();
    let mut n_blocks = 0u64;
    let mut found_end = false;
    let mut card_no = 0usize;
    let mut continuing = false;
    while !found_end {
        if n_blocks >= MAX_HEADER_BLOCKS {
            return Err(malformed(
                path,
                format!("header of HDU {index} has no END card in its first {MAX_HEADER_BLOCKS} blocks"),
            ));
        }
        let block_start = offset + n_blocks * BLOCK;
        let block = src.read_at(block_start, BLOCK as usize).map_err(|e| IngestError::io(path, "reading", &e))?;
        if block.len() < BLOCK as usize {
            let reason = if n_blocks == 0 && index > 0 && block.iter().all(|&b| b == 0 || b == b' ') {
                format!("{} bytes of padding after HDU {}", block.len(), index - 1)
            } else {
                format!(
                    "header of HDU {index} has no END card (file ends inside header block {} after {} header bytes)",
                    n_blocks + 1,
                    block.len() as u64 + n_blocks * BLOCK
                )
            };
            return Err(malformed(path, reason));
        }
        if index > 0 && n_blocks == 0 && !block.starts_with(b"XTENSION=") {
            let what =
                if block.iter().all(|&b| b == 0) { "zero bytes" } else { "bytes that are not an XTENSION header" };
            return Err(malformed(path, format!("{what} after HDU {}", index - 1)));
        }
        if index == 0 && n_blocks == 0 && !block.starts_with(b"SIMPLE  =") {
            return Err(malformed(path, "not a FITS file: does not start with SIMPLE =".to_string()));
        }
        for raw in block.chunks_exact(CARD) {
            card_no += 1;
            if let Some(pos) = raw.iter().position(|&b| !(0x20..=0x7e).contains(&b)) {
                let key = String::from_utf8_lossy(&raw[..8.min(pos)]).trim().to_string();
                return Err(malformed(
                    path,
                    format!(
                        "header of HDU {index} has non-ASCII byte 0x{:02X} in card {card_no} (keyword '{key}'): not a valid FITS header",
                        raw[pos]
                    ),
                ));
            }
            // Checked above: every byte is printable ASCII, so this is valid UTF-8.
            let text = String::from_utf8_lossy(raw);
            let key = text[..8].trim_end().to_string();
            if key == "END" {
                found_end = true;
                break;
            }
            if key == "CONTINUE" {
                if continuing {
                    if let Some(last) = cards.last_mut() {
                        let (part, more) = parse_string_value(&text[8..]).unwrap_or_default();
                        last.1.pop(); // the '&' that announced this card
                        last.1.push_str(&part);
                        continuing = more;
                    }
                }
                continue;
            }
            let (key, value, is_long) = parse_card(&text);
            continuing = is_long;
            cards.push((key, value));
        }
        n_blocks += 1;
    }
    let data_start = offset + n_blocks * BLOCK;
    let get = |k: &str| cards.iter().find(|(key, _)| key == k).map(|(_, v)| v.trim());
    let int = |k: &str| -> Result<i64, IngestError> {
        let v = get(k).ok_or_else(|| malformed(path, format!("HDU {index} header lacks required keyword {k}")))?;
        parse_int(v).ok_or_else(|| malformed(path, format!("HDU {index}: {k} = '{v}' is not an integer")))
    };
    let kind = if index == 0 { "PRIMARY".to_string() } else { get("XTENSION").unwrap_or("").trim().to_string() };
    if index == 0 && get("SIMPLE") == Some("F") {
        // Nothing else in a non-standard file can be trusted; report SIMPLE = F itself.
        return Ok(HduLayout {
            index,
            header_start: offset,
            data_start,
            data_bytes: 0,
            kind,
            bitpix: 0,
            naxes: vec![],
            cards,
            compressed: None,
        });
    }
    let bitpix = int("BITPIX")?;
    if ![8, 16, 32, 64, -32, -64].contains(&bitpix) {
        return Err(malformed(path, format!("HDU {index}: BITPIX = {bitpix} is not a FITS sample type")));
    }
    let naxis = int("NAXIS")?;
    if !(0..=999).contains(&naxis) {
        return Err(malformed(path, format!("HDU {index}: NAXIS = {naxis} is out of range 0..999")));
    }
    let mut naxes = Vec::with_capacity(naxis as usize);
    for i in 1..=naxis {
        let n = int(&format!("NAXIS{i}"))?;
        if n < 0 {
            return Err(malformed(path, format!("HDU {index}: NAXIS{i} = {n} is negative")));
        }
        naxes.push(n as u64);
    }
    let pcount = if get("PCOUNT").is_some() { int("PCOUNT")? } else { 0 };
    let gcount = if get("GCOUNT").is_some() { int("GCOUNT")? } else { 1 };
    if pcount < 0 || gcount < 0 {
        return Err(malformed(path, format!("HDU {index}: PCOUNT = {pcount}, GCOUNT = {gcount} must not be negative")));
    }
    let overflow = || malformed(path, format!("HDU {index}: header dimensions overflow 64 bits"));
    let groups = index == 0 && get("GROUPS") == Some("T") && naxes.first() == Some(&0);
    let n_elements = if naxes.is_empty() {
        0
    } else {
        let axes = if groups { &naxes[1..] } else { &naxes[..] };
        axes.iter().try_fold(1u64, |acc, &n| acc.checked_mul(n)).ok_or_else(overflow)?
    };
    let data_bytes = (bitpix.unsigned_abs() / 8)
        .checked_mul(gcount as u64)
        .and_then(|b| b.checked_mul((pcount as u64).checked_add(n_elements)?))
        .ok_or_else(overflow)?;
    let compressed = if kind == "BINTABLE" && get("ZIMAGE") == Some("T") {
        let zbitpix = int("ZBITPIX")?;
        if ![8, 16, 32, 64, -32, -64].contains(&zbitpix) {
            return Err(malformed(path, format!("HDU {index}: ZBITPIX = {zbitpix} is not a FITS sample type")));
        }
        let znaxis = int("ZNAXIS")?;
        // cfitsio decompresses at most 6 dimensions.
        if !(0..=6).contains(&znaxis) {
            return Err(malformed(path, format!("HDU {index}: ZNAXIS = {znaxis} is out of range 0..6")));
        }
        let mut znaxes = Vec::new();
        for i in 1..=znaxis {
            let n = int(&format!("ZNAXIS{i}"))?;
            if !(0..=i64::from(i32::MAX)).contains(&n) {
                return Err(malformed(path, format!("HDU {index}: ZNAXIS{i} = {n} is out of range")));
            }
            znaxes.push(n as u64);
        }
        // Each tile is one table row (cfitsio requires exactly one per tile): a header claiming more
        // or fewer tiles than rows (e.g. an inflated
        // ZNAXISn) is caught here, before cfitsio allocates the claimed image.
        let mut n_tiles = 1u64;
        for (i, &n) in znaxes.iter().enumerate() {
            let key = format!("ZTILE{}", i + 1);
            let tile = if get(&key).is_some() {
                int(&key)?
            } else if i == 0 {
                n as i64
            } else {
                1
            };
            // cfitsio sizes its tile buffers from ZTILEn, so a tile larger than the image would
            // make it allocate (and index) far more than the image needs.
            if n > 0 && (tile <= 0 || tile as u64 > n) {
                return Err(malformed(
                    path,
                    format!("HDU {index}: {key} = {tile} must be between 1 and ZNAXIS{} = {n}", i + 1),
                ));
            }
            if n > 0 {
                n_tiles = n_tiles.saturating_mul(n.div_ceil(tile as u64));
            }
        }
        let rows = naxes.get(1).copied().unwrap_or(0);
        if znaxes.iter().all(|&n| n > 0) && !znaxes.is_empty() && n_tiles != rows {
            return Err(malformed(
                path,
                format!("HDU {index}: compressed image needs {n_tiles} tiles but its table has {rows} rows"),
            ));
        }
        Some((zbitpix, znaxes))
    } else {
        None
    };
    Ok(HduLayout { index, header_start: offset, data_start, data_bytes, kind, bitpix, naxes, cards, compressed })
}

/// Splits one 80-character card into (keyword, value text, value continues on a CONTINUE card).
fn parse_card(text: &str) -> (String, String, bool) {
    let key = text[..8].trim_end();
    if key == "HIERARCH" {
        // ESO convention: `HIERARCH ESO DET DIT = 1.5 / comment`.
        if let Some(eq) = text.find('=') {
            let name = text[8..eq].trim().to_string();
            let (value, long) = parse_value_field(&text[eq + 1..]);
            return (name, value, long);
        }
    }
    if &text[8..10] == "= " {
        let (value, long) = parse_value_field(&text[10..]);
        return (key.to_string(), value, long);
    }
    // Commentary cards (COMMENT, HISTORY, blank keyword): keep the text.
    (key.to_string(), text[8..].trim().to_string(), false)
}

/// A value field: a quoted string (with '' escapes, trailing blanks dropped) or the text before
/// the comment slash.
fn parse_value_field(field: &str) -> (String, bool) {
    if field.trim_start().starts_with('\'') {
        if let Some((s, more)) = parse_string_value(field) {
            return (s, more);
        }
    }
    let value = field.split('/').next().unwrap_or("").trim();
    (value.to_string(), false)
}

fn parse_string_value(field: &str) -> Option<(String, bool)> {
    let body = field.trim_start().strip_prefix('\'')?;
    let mut out = String::new();
    let mut chars = body.chars().peekable();
    while let Some(c) = chars.next() {
        if c == '\'' {
            if chars.peek() == Some(&'\'') {
                chars.next();
                out.push('\'');
            } else {
                let s = out.trim_end().to_string();
                let more = s.ends_with('&');
                return Some((if more { out.trim_end().to_string() } else { s }, more));
            }
        } else {
            out.push(c);
        }
    }
    // Unterminated string: take what there is.
    Some((out.trim_end().to_string(), false))
}

fn parse_int(v: &str) -> Option<i64> {
    let v = v.trim();
    let digits = v.strip_prefix('+').unwrap_or(v);
    digits.parse::<i64>().ok().or_else(|| {
        // Some writers put integers as `512.` or `5.12E2`; accept exact integral floats.
        let f: f64 = digits.replace(['D', 'd'], "E").parse().ok()?;
        (f.fract() == 0.0 && f.abs() < 9.0e15).then_some(f as i64)
    })
}

/// Reads a FITS file (plain, tile-compressed or gzip'd) into frames.
pub fn read(path: &Path, cfg: &ReaderConfig) -> Result<Vec<Frame>, IngestError> {
    let bytes = load_bytes(path)?;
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
    cfg.limits.check_header_cards(cards.len(), path)?;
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

/// Bytes per element of a binary-table TFORM type code, and whether it is an array descriptor.
fn tform_width(code: char) -> Option<(u64, bool)> {
    Some(match code {
        'L' | 'B' | 'A' => (1, false),
        'I' => (2, false),
        'J' | 'E' => (4, false),
        'K' | 'D' | 'C' => (8, false),
        'M' => (16, false),
        'P' => (8, true),
        'Q' => (16, true),
        _ => return None,
    })
}

/// Parses a TFORM like `1PB(26)`, `8A`, `1QI`: (bytes in the row, heap element size if a
/// descriptor).
fn parse_tform(tform: &str) -> Option<(u64, Option<u64>)> {
    let t = tform.trim();
    let digits: String = t.chars().take_while(|c| c.is_ascii_digit()).collect();
    let repeat: u64 = if digits.is_empty() { 1 } else { digits.parse().ok()? };
    let mut rest = t[digits.len()..].chars();
    let code = rest.next()?;
    if code == 'X' {
        return Some((repeat.div_ceil(8), None));
    }
    let (width, is_descriptor) = tform_width(code)?;
    if is_descriptor {
        let elem = match rest.next()? {
            'X' => 1,
            c => tform_width(c).filter(|(_, d)| !d)?.0,
        };
        return Some((width.checked_mul(repeat.min(1))?, Some(elem)));
    }
    Some((width.checked_mul(repeat)?, None))
}

/// Checks a tile-compressed HDU's table before cfitsio decodes it: every tile descriptor points
/// inside the heap, and each HCOMPRESS tile declares the size of its tile. cfitsio 3.49 trusts
/// both (its H-decompressor writes `nx·ny` pixels, taken from the stream, into a buffer sized for
/// the tile), so a crafted file could otherwise corrupt memory.
fn check_tiles(bytes: &[u8], hdu: &HduLayout, path: &Path) -> Result<(), IngestError> {
    let bad = |reason: String| malformed(path, format!("HDU {}: {reason}", hdu.index));
    // cfitsio parses these lazily while decoding and, when one is garbage, can go on with a
    // half-initialised table description; check them first.
    const ALGORITHMS: &[&str] = &["RICE_1", "RICE_ONE", "GZIP_1", "GZIP_2", "PLIO_1", "HCOMPRESS_1", "NOCOMPRESS"];
    match hdu.card("ZCMPTYPE").map(str::trim) {
        Some(a) if ALGORITHMS.contains(&a) => {}
        other => {
            return Err(IngestError::Unsupported {
                path: path.to_path_buf(),
                reason: format!(
                    "HDU {}: tile compression {:?} is not supported",
                    hdu.index,
                    other.unwrap_or("(missing ZCMPTYPE)")
                ),
            })
        }
    }
    let numeric = |key: &str| {
        ["BZERO", "BSCALE", "BLANK", "ZBLANK", "ZDITHER0", "THEAP", "ZSCALE", "ZZERO"].contains(&key)
            || ["ZVAL", "TZERO", "TSCAL", "TNULL", "ZTILE"].iter().any(|p| {
                key.starts_with(p) && key.len() > p.len() && key[p.len()..].bytes().all(|b| b.is_ascii_digit())
            })
    };
    for (key, value) in hdu.cards.iter().filter(|(k, _)| numeric(k)) {
        match header::parse_number(value) {
            None => return Err(bad(format!("{key} = '{value}' is not a number"))),
            // cfitsio reads the tiling and algorithm parameters as C ints; an overflowing value
            // fails there and leaves the table description half-initialised.
            Some(v)
                if (key.starts_with("ZVAL")
                    || key.starts_with("ZTILE")
                    || ["ZDITHER0", "ZBLANK", "BLANK"].contains(&key.as_str()))
                    && v.abs() > i32::MAX as f64 =>
            {
                return Err(bad(format!("{key} = {value} is out of range")));
            }
            Some(_) => {}
        }
    }
    let num = |k: &str| hdu.card(k).and_then(parse_int);
    let row_len = hdu.naxes.first().copied().unwrap_or(0);
    let n_rows = hdu.naxes.get(1).copied().unwrap_or(0);
    let table_len = row_len.checked_mul(n_rows).ok_or_else(|| bad("table size overflows".into()))?;
    let theap = num("THEAP").map_or(table_len, |t| t.max(0) as u64);
    if theap < table_len || theap > hdu.data_bytes {
        return Err(bad(format!("THEAP = {theap} lies outside the data")));
    }
    let n_fields = num("TFIELDS").unwrap_or(0).clamp(0, 999) as usize;
    let mut col_offset = 0u64;
    let mut descriptors = Vec::new(); // (column name, offset in row, descriptor width, heap element size)
    let column_names: Vec<&str> = (1..=n_fields).map(|i| hdu.card(&format!("TTYPE{i}")).unwrap_or("").trim()).collect();
    for i in 1..=n_fields {
        let tform = hdu.card(&format!("TFORM{i}")).unwrap_or("");
        let (width, heap_elem) =
            parse_tform(tform).ok_or_else(|| bad(format!("TFORM{i} = '{tform}' is not understood")))?;
        if let Some(elem) = heap_elem.filter(|_| width > 0) {
            let name = hdu.card(&format!("TTYPE{i}")).unwrap_or("").trim().to_string();
            descriptors.push((name, col_offset, width, elem));
        }
        col_offset = col_offset.saturating_add(width);
    }
    if col_offset > row_len {
        return Err(bad(format!("columns need {col_offset} bytes per row, NAXIS1 = {row_len}")));
    }
    if !descriptors.iter().any(|(name, ..)| name == "COMPRESSED_DATA") {
        return Err(bad("compressed image table has no COMPRESSED_DATA column".into()));
    }
    let algorithm = match hdu.card("ZCMPTYPE").map(str::trim) {
        Some("RICE_1") | Some("RICE_ONE") => {
            // As cfitsio reads them: ZVAL1 block size (required), ZVAL2 bytes per pixel
            // (default 4, ignored in old files whose ZNAME2 is NOISEBIT), swapped when reversed.
            let block = num("ZVAL1").ok_or_else(|| bad("RICE_1 without an integer ZVAL1 (block size)".into()))?;
            let old_format = hdu.card("ZNAME2").map(str::trim) == Some("NOISEBIT");
            let bytepix = if old_format { 4 } else { num("ZVAL2").unwrap_or(4) };
            let (block, bytepix) = if block < 16 && bytepix > 8 { (bytepix, block) } else { (block, bytepix) };
            if !(1..=4096).contains(&block) || ![1, 2, 4, 8].contains(&bytepix) {
                return Err(bad(format!("RICE_1 block size {block} / bytes per pixel {bytepix} are not valid")));
            }
            TileAlgorithm::Rice { block: block as u64, bytepix }
        }
        Some("HCOMPRESS_1") => {
            if hdu.card("ZVAL1").is_none() {
                return Err(bad("HCOMPRESS_1 without ZVAL1 (scale)".into()));
            }
            TileAlgorithm::Hcompress
        }
        Some("PLIO_1") => TileAlgorithm::Plio,
        Some("GZIP_1") | Some("GZIP_2") => {
            TileAlgorithm::Gzip { zbitpix: hdu.compressed.as_ref().map_or(0, |(z, _)| *z) }
        }
        _ => TileAlgorithm::Other,
    };
    // A float image is stored losslessly only with GZIP; the integer coders need the quantising
    // ZSCALE/ZZERO (and 4-byte ints for Rice). Without them cfitsio 3.49 reads the integer tile
    // as doubles, past the end of its buffer.
    if hdu.compressed.as_ref().is_some_and(|(z, _)| *z < 0)
        && !matches!(algorithm, TileAlgorithm::Gzip { .. } | TileAlgorithm::Other)
    {
        let present = |k: &str| column_names.contains(&k) || hdu.card(k).is_some();
        let quantized = present("ZSCALE") && present("ZZERO") && hdu.card("ZQUANTIZ").map(str::trim) != Some("NONE");
        let rice_ok = !matches!(algorithm, TileAlgorithm::Rice { bytepix, .. } if bytepix != 4);
        if !quantized || !rice_ok {
            return Err(bad("float image with an integer tile coder but no ZSCALE/ZZERO quantisation".into()));
        }
    }
    let (_, znaxes) = hdu.compressed.as_ref().ok_or_else(|| bad("not a compressed image".into()))?;
    let tiles: Vec<u64> = (0..znaxes.len())
        .map(|i| {
            let key = format!("ZTILE{}", i + 1);
            num(&key).map_or(if i == 0 { znaxes[0] } else { 1 }, |t| t.max(1) as u64)
        })
        .collect();
    let data = &bytes[hdu.data_start as usize..(hdu.data_start + hdu.data_bytes) as usize];
    let be_u32 = |at: usize| u32::from_be_bytes([data[at], data[at + 1], data[at + 2], data[at + 3]]) as u64;
    let be_u64 = |at: usize| (be_u32(at) << 32) | be_u32(at + 4);
    for row in 0..n_rows {
        for (name, offset, width, elem) in &descriptors {
            let at = (row * row_len + offset) as usize;
            let (count, heap_offset) =
                if *width == 8 { (be_u32(at), be_u32(at + 4)) } else { (be_u64(at), be_u64(at + 8)) };
            let start = theap.checked_add(heap_offset);
            let end = count.checked_mul(*elem).and_then(|n| start?.checked_add(n));
            match (start, end) {
                (Some(_), Some(end)) if end <= hdu.data_bytes => {}
                _ => return Err(bad(format!("tile {} of column {name} points outside the heap", row + 1))),
            }
            if name == "COMPRESSED_DATA" && count > 0 {
                // The tile's own size: tiles are laid out with axis 1 fastest; edge tiles are cut.
                let mut k = row;
                let mut tile_len = 1u64;
                for (n, t) in znaxes.iter().zip(&tiles) {
                    let n_tiles = n.div_ceil(*t).max(1);
                    let coord = k % n_tiles;
                    k /= n_tiles;
                    tile_len = tile_len.saturating_mul((*t).min(n.saturating_sub(coord * t)));
                }
                let s = (theap + heap_offset) as usize;
                let stream = &data[s..s + (count * elem) as usize];
                check_tile_stream(algorithm, stream, tile_len)
                    .map_err(|why| bad(format!("tile {}: {why}", row + 1)))?;
            }
        }
    }
    Ok(())
}

/// The tile decoders whose input cfitsio 3.49 does not bounds-check.
#[derive(Clone, Copy, Debug)]
enum TileAlgorithm {
    Rice {
        block: u64,
        bytepix: i64,
    },
    Hcompress,
    Plio,
    /// zlib checks its input, but cfitsio infers the sample width from the inflated size.
    Gzip {
        zbitpix: i64,
    },
    /// NOCOMPRESS, and anything cfitsio rejects itself.
    Other,
}

/// Checks that cfitsio's decoder for `algorithm` stays inside `stream` and inside a tile of
/// `tile_len` pixels.
fn check_tile_stream(algorithm: TileAlgorithm, stream: &[u8], tile_len: u64) -> Result<(), String> {
    match algorithm {
        TileAlgorithm::Rice { block, bytepix } => rice_stream_fits(stream, tile_len, block, bytepix),
        TileAlgorithm::Hcompress => {
            // The H-decompressor writes nx·ny pixels, both read from the stream.
            if stream.len() < 25 || stream[..2] != [0xDD, 0x99] {
                return Err("HCOMPRESS stream has no valid header".to_string());
            }
            let nx = i32::from_be_bytes([stream[2], stream[3], stream[4], stream[5]]);
            let ny = i32::from_be_bytes([stream[6], stream[7], stream[8], stream[9]]);
            if nx <= 0 || ny <= 0 || (nx as u64) * (ny as u64) != tile_len {
                return Err(format!("HCOMPRESS stream claims {nx}x{ny} pixels, the tile has {tile_len}"));
            }
            Ok(())
        }
        TileAlgorithm::Plio => {
            // pl_l2pi reads words llfirt..=lllen of the (1-based) line list from its header.
            let word = |i: usize| i16::from_be_bytes([stream[2 * (i - 1)], stream[2 * (i - 1) + 1]]) as i64;
            let n_words = stream.len() / 2;
            if n_words < 5 {
                return Err(format!("PLIO line list of {n_words} words is shorter than its header"));
            }
            let (lllen, llfirt) = if word(3) > 0 { (word(3), 4) } else { ((word(5) << 15) + word(4), word(2) + 1) };
            if llfirt < 1 || lllen > n_words as i64 {
                return Err(format!("PLIO line list claims words {llfirt}..{lllen}, the stream holds {n_words}"));
            }
            Ok(())
        }
        TileAlgorithm::Gzip { zbitpix } => {
            // cfitsio picks the tile's sample type from the inflated length; a length that does
            // not match the image's BITPIX makes it read the buffer as a wider type than it is.
            // Integer images may be stored in 1, 2 or 4 bytes (older cfitsio wrote 16-bit data
            // as 4-byte ints); float images as 4-byte ints/floats, doubles also as 8 bytes.
            let widths: &[u64] = match zbitpix {
                8 | 16 | 32 => &[1, 2, 4],
                -32 => &[4],
                _ => &[4, 8],
            };
            let limit = tile_len.saturating_mul(8).saturating_add(1);
            let mut inflated = Vec::new();
            flate2::read::MultiGzDecoder::new(stream)
                .take(limit)
                .read_to_end(&mut inflated)
                .map_err(|e| format!("GZIP stream does not inflate: {e}"))?;
            let n = inflated.len() as u64;
            if !widths.iter().any(|w| w * tile_len == n) {
                return Err(format!("GZIP stream inflates to {n} bytes, not {tile_len} pixels of BITPIX {zbitpix}"));
            }
            Ok(())
        }
        TileAlgorithm::Other => Ok(()),
    }
}

/// Dry run of cfitsio's Rice decoder (`fits_rdecomp`, `_short`, `_byte`), returning an error where
/// it would read past the end of the stream. cfitsio checks only after decoding, so a corrupted
/// stream makes it read beyond its buffer.
fn rice_stream_fits(c: &[u8], nx: u64, nblock: u64, bytepix: i64) -> Result<(), String> {
    let (first, fsbits, fsmax, bbits): (usize, i32, i64, i32) = match bytepix {
        1 => (1, 3, 6, 8),
        2 => (2, 4, 14, 16),
        _ => (4, 5, 25, 32),
    };
    let overrun = || format!("Rice stream of {} bytes ends before its {nx} pixels are decoded", c.len());
    let mut pos = first;
    let mut next = || -> Result<u64, String> {
        let b = *c.get(pos).ok_or_else(overrun)?;
        pos += 1;
        Ok(u64::from(b))
    };
    // Bit buffer as in the C code (an unsigned int there; wider here, masked the same way).
    let mut b = next()?;
    let mut nbits: i32 = 8;
    let mut i = 0u64;
    while i < nx {
        nbits -= fsbits;
        while nbits < 0 {
            b = ((b << 8) | next()?) & 0xFFFF_FFFF;
            nbits += 8;
        }
        let fs = (b >> nbits) as i64 - 1;
        b &= (1u64 << nbits) - 1;
        let imax = (i + nblock).min(nx);
        if fs < 0 {
            i = imax;
        } else if fs == fsmax {
            while i < imax {
                let mut k = bbits - nbits - 8;
                while k >= 0 {
                    next()?;
                    k -= 8;
                }
                if nbits > 0 {
                    b = next()?;
                    b &= (1u64 << nbits) - 1;
                } else {
                    b = 0;
                }
                i += 1;
            }
        } else {
            while i < imax {
                while b == 0 {
                    nbits += 8;
                    b = next()?;
                }
                if b > 255 {
                    return Err("Rice stream is inconsistent".to_string());
                }
                let nzero = nbits - (64 - b.leading_zeros() as i32);
                nbits -= nzero + 1;
                if nbits < 0 {
                    return Err("Rice stream is inconsistent".to_string());
                }
                b ^= 1u64 << nbits;
                nbits -= fs as i32;
                while nbits < 0 {
                    b = ((b << 8) | next()?) & 0xFFFF_FFFF;
                    nbits += 8;
                }
                b &= (1u64 << nbits) - 1;
                i += 1;
            }
        }
    }
    Ok(())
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

fn load_bytes(path: &Path) -> Result<Vec<u8>, IngestError> {
    let raw = super::read_input(path)?;
    if super::file_kind(path) != Some(FileKind::FitsGz) {
        return Ok(raw);
    }
    gunzip(&raw, path)
}

fn gunzip(raw: &[u8], path: &Path) -> Result<Vec<u8>, IngestError> {
    let cap = (raw.len() as u64).saturating_mul(MAX_GZ_EXPANSION).clamp(64 << 10, MAX_GZ_BYTES);
    let mut out = Vec::new();
    let mut dec = flate2::read::MultiGzDecoder::new(raw).take(cap + 1);
    dec.read_to_end(&mut out).map_err(|e| IngestError::Decode {
        path: path.to_path_buf(),
        reason: format!("gzip data cannot be decoded: {e}"),
    })?;
    if out.len() as u64 > cap {
        return Err(IngestError::Unsupported {
            path: path.to_path_buf(),
            reason: format!(
                "gzip expands to more than {cap} bytes, {MAX_GZ_EXPANSION} times its {} bytes (the limit on \
                 inflation, against gzip bombs)",
                raw.len()
            ),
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
        let bytes = load_bytes(path)?;
        (scan(&bytes, path)?, Some(bytes))
    } else {
        let len = super::file_len(path)?;
        let file = fs::File::open(path).map_err(|e| IngestError::io(path, "cannot open", &e))?;
        (scan_source(&mut FileSource { file, len }, path)?, None)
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

/// A cfitsio handle on an in-memory copy of the file. The buffer pointer and size live in boxes
/// because cfitsio keeps pointers to them until the file is closed.
struct MemFits {
    fptr: *mut sys::fitsfile,
    _buffer: Vec<u8>,
    _buf_ptr: Box<*mut c_void>,
    _buf_size: Box<usize>,
}

impl MemFits {
    fn open(mut buffer: Vec<u8>, path: &Path) -> Result<MemFits, IngestError> {
        // cfitsio reads whole 2880-byte records; a file missing its final padding (which `scan`
        // tolerates with a warning) would make it read past the end of the buffer.
        let padded = (buffer.len() as u64).div_ceil(BLOCK) * BLOCK;
        buffer.resize(padded as usize, 0);
        let mut buf_ptr = Box::new(buffer.as_mut_ptr() as *mut c_void);
        let mut buf_size = Box::new(buffer.len());
        let mut fptr: *mut sys::fitsfile = ptr::null_mut();
        let mut status: c_int = 0;
        let name = c"satd-frame.fits";
        // SAFETY: the buffer and the two boxed cells outlive `fptr` (closed in Drop before they are
        // freed); READONLY with no realloc function, so cfitsio never writes or resizes the buffer.
        unsafe {
            sys::ffomem(&mut fptr, name.as_ptr(), 0, &mut *buf_ptr, &mut *buf_size, 0, None, &mut status);
        }
        if status != 0 || fptr.is_null() {
            return Err(cfitsio_error(path, "cfitsio cannot open the file", status));
        }
        Ok(MemFits { fptr, _buffer: buffer, _buf_ptr: buf_ptr, _buf_size: buf_size })
    }

    fn move_to(&mut self, index: usize, path: &Path) -> Result<(), IngestError> {
        let mut status: c_int = 0;
        let mut hdu_type: c_int = 0;
        // SAFETY: fptr is a live cfitsio handle.
        unsafe { sys::ffmahd(self.fptr, index as c_int + 1, &mut hdu_type, &mut status) };
        if status != 0 {
            return Err(cfitsio_error(path, &format!("cfitsio cannot move to HDU {index}"), status));
        }
        Ok(())
    }

    /// Reads `values.len()` pixels starting at 1-based element `first`, with null flags.
    fn read_pixels(
        &mut self,
        first: i64,
        values: &mut [f64],
        nulls: &mut [c_char],
        path: &Path,
    ) -> Result<(), IngestError> {
        let mut status: c_int = 0;
        let mut anynul: c_int = 0;
        // SAFETY: both buffers hold exactly values.len() elements, which is what we ask for.
        unsafe {
            sys::ffgpfd(
                self.fptr,
                1,
                first,
                values.len() as i64,
                values.as_mut_ptr(),
                nulls.as_mut_ptr(),
                &mut anynul,
                &mut status,
            )
        };
        if status != 0 {
            return Err(cfitsio_error(path, "cfitsio cannot decode the pixels", status));
        }
        Ok(())
    }
}

impl Drop for MemFits {
    fn drop(&mut self) {
        let mut status: c_int = 0;
        // SAFETY: fptr came from ffomem and is closed exactly once.
        unsafe { sys::ffclos(self.fptr, &mut status) };
    }
}

/// cfitsio's status text plus the first message on its error stack, which is usually the specific
/// one ("... tile 3 ... decompression error").
fn cfitsio_error(path: &Path, what: &str, status: c_int) -> IngestError {
    let mut text = [0 as c_char; 31];
    let mut msg = [0 as c_char; 81];
    // SAFETY: cfitsio writes at most 30 (+NUL) and 80 (+NUL) characters into these buffers.
    let (status_text, detail) = unsafe {
        sys::ffgerr(status, text.as_mut_ptr());
        let got = sys::ffgmsg(msg.as_mut_ptr());
        sys::ffcmsg();
        (c_buf_to_string(&text), if got != 0 { c_buf_to_string(&msg) } else { String::new() })
    };
    let detail = if detail.is_empty() { String::new() } else { format!(" ({detail})") };
    IngestError::Decode {
        path: path.to_path_buf(),
        reason: format!("{what}: cfitsio status {status}: {status_text}{detail}"),
    }
}

fn c_buf_to_string(buf: &[c_char]) -> String {
    let bytes: Vec<u8> = buf.iter().take_while(|&&c| c != 0).map(|&c| c as u8).collect();
    String::from_utf8_lossy(&bytes).trim().to_string()
}

// ---------------------------------------------------------------------------------------------
// Writers
// ---------------------------------------------------------------------------------------------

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
    let data = pixels.as_ptr() as *mut c_void;
    write_image(path, width, height, sys::USHORT_IMG as c_int, sys::TUSHORT as c_int, data, cards, compress)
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
    let data = pixels.as_ptr() as *mut c_void;
    write_image(path, width, height, sys::FLOAT_IMG, sys::TFLOAT as c_int, data, cards, None)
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

/// Closes a cfitsio handle opened for writing, even on an early return.
struct WriteHandle(*mut sys::fitsfile);

impl WriteHandle {
    fn close(mut self) -> c_int {
        let mut status = 0;
        // SAFETY: the handle is live and closed once (Drop sees a null pointer afterwards).
        unsafe { sys::ffclos(self.0, &mut status) };
        self.0 = ptr::null_mut();
        status
    }
}

impl Drop for WriteHandle {
    fn drop(&mut self) {
        if !self.0.is_null() {
            let mut status = 0;
            // SAFETY: as in close(); reached only on error paths.
            unsafe { sys::ffclos(self.0, &mut status) };
        }
    }
}

#[allow(clippy::too_many_arguments)]
fn write_image(
    path: &Path,
    width: usize,
    height: usize,
    bitpix: c_int,
    datatype: c_int,
    data: *mut c_void,
    cards: &[HeaderCard],
    compress: Option<FitsCompression>,
) -> Result<(), IngestError> {
    let fail = |what: &str, status: c_int| {
        let e = cfitsio_error(path, what, status);
        IngestError::Write { path: path.to_path_buf(), reason: e.reason() }
    };
    write_atomically(path, |tmp| {
        let tmp_str = tmp
            .to_str()
            .ok_or_else(|| IngestError::Write { path: path.to_path_buf(), reason: "path is not UTF-8".into() })?;
        let spec = match compress {
            Some(c) => format!("{tmp_str}[compress {}]", c.cfitsio_letter()),
            None => tmp_str.to_string(),
        };
        let c_name = CString::new(spec)
            .map_err(|_| IngestError::Write { path: path.to_path_buf(), reason: "path contains NUL".into() })?;
        let mut fptr: *mut sys::fitsfile = ptr::null_mut();
        let mut status: c_int = 0;
        // SAFETY: c_name is a valid C string; fptr receives the new handle.
        unsafe { sys::ffinit(&mut fptr, c_name.as_ptr(), &mut status) };
        if status != 0 || fptr.is_null() {
            return Err(fail("cfitsio cannot create the file", status));
        }
        let handle = WriteHandle(fptr);
        let mut naxes: [c_long; 2] = [width as c_long, height as c_long];
        // SAFETY: live handle; naxes holds NAXIS = 2 entries; data holds width*height samples of
        // `datatype` (checked by the callers).
        unsafe {
            sys::ffcrim(handle.0, bitpix, 2, naxes.as_mut_ptr(), &mut status);
            if status == 0 {
                for card in cards {
                    write_card(handle.0, card, &mut status);
                    if status != 0 {
                        return Err(fail(&format!("cannot write header card {}", card.key), status));
                    }
                }
                sys::ffppr(handle.0, datatype, 1, (width * height) as i64, data, &mut status);
            }
        }
        if status != 0 {
            return Err(fail("cfitsio cannot write the image", status));
        }
        let status = handle.close();
        if status != 0 {
            return Err(fail("cfitsio cannot finish the file", status));
        }
        Ok(())
    })
}

/// Keywords cfitsio writes itself from the image description; a caller's copy (e.g. cards carried
/// over from an input frame) would contradict them, so they are skipped.
fn is_reserved_for_writer(key: &str) -> bool {
    const EXACT: &[&str] =
        &["SIMPLE", "BITPIX", "NAXIS", "EXTEND", "BZERO", "BSCALE", "BLANK", "END", "XTENSION", "PCOUNT", "GCOUNT"];
    EXACT.contains(&key) || is_storage_keyword(key)
}

/// Header text must be printable ASCII; anything else becomes '?'.
fn ascii_text(s: &str) -> CString {
    let clean: String = s.chars().map(|c| if (' '..='~').contains(&c) { c } else { '?' }).collect();
    // No NUL can survive the mapping above.
    CString::new(clean).unwrap_or_default()
}

/// # Safety
/// `fptr` must be a live cfitsio handle positioned on the HDU to write into.
unsafe fn write_card(fptr: *mut sys::fitsfile, card: &HeaderCard, status: &mut c_int) {
    let key = card.key.trim().to_ascii_uppercase();
    if key.is_empty() || is_reserved_for_writer(&key) {
        return;
    }
    let c_key = ascii_text(&key);
    let comment = card.comment.as_deref().map(ascii_text);
    let c_comment = comment.as_ref().map_or(ptr::null(), |c| c.as_ptr());
    match (&card.value, key.as_str()) {
        (HeaderValue::Str(s), "COMMENT") => {
            sys::ffpcom(fptr, ascii_text(s).as_ptr(), status);
        }
        (HeaderValue::Str(s), "HISTORY") => {
            sys::ffphis(fptr, ascii_text(s).as_ptr(), status);
        }
        (HeaderValue::Str(s), _) if s.len() > 68 => {
            sys::ffpkls(fptr, c_key.as_ptr(), ascii_text(s).as_ptr(), c_comment, status);
        }
        (HeaderValue::Str(s), _) => {
            sys::ffpkys(fptr, c_key.as_ptr(), ascii_text(s).as_ptr(), c_comment, status);
        }
        (HeaderValue::Int(i), _) => {
            sys::ffpkyj(fptr, c_key.as_ptr(), *i, c_comment, status);
        }
        (HeaderValue::Float(f), _) if f.is_finite() => {
            // 17 significant digits: an f64 survives the text round trip exactly.
            sys::ffpkyd(fptr, c_key.as_ptr(), *f, -17, c_comment, status);
        }
        (HeaderValue::Float(f), _) => {
            // FITS has no literal for NaN/Inf; keep the information as a string.
            sys::ffpkys(fptr, c_key.as_ptr(), ascii_text(&f.to_string()).as_ptr(), c_comment, status);
        }
        (HeaderValue::Bool(b), _) => {
            sys::ffpkyl(fptr, c_key.as_ptr(), c_int::from(*b), c_comment, status);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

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

    #[test]
    fn card_parsing() {
        let card = |s: &str| format!("{s:<80}");
        assert_eq!(parse_card(&card("OBJECT  = 'M13 ''core'' '     / the target")).1, "M13 'core'");
        assert_eq!(parse_card(&card("EXPTIME =                 12.5 / s")).1, "12.5");
        assert_eq!(parse_card(&card("SIMPLE  =                    T")).1, "T");
        assert_eq!(parse_card(&card("HISTORY  made by hand")), ("HISTORY".into(), "made by hand".into(), false));
        assert_eq!(parse_card(&card("HIERARCH ESO DET DIT = 1.5 / s")).1, "1.5");
        assert_eq!(parse_card(&card("HIERARCH ESO DET DIT = 1.5 / s")).0, "ESO DET DIT");
        assert_eq!(parse_int("+512"), Some(512));
        assert_eq!(parse_int("512."), Some(512));
        assert_eq!(parse_int("5.5"), None);
    }
}
