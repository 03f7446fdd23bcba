//! Header scanning: walks a FITS file's HDUs block by block and parses their 80-character cards,
//! checking structure (printable ASCII, an END card, legal BITPIX/NAXISn, data that fits in the
//! file, a tiling that matches its table) before any decoder sees the bytes, so that a bad file is
//! refused with a reason an operator can act on.

use std::fs;
use std::io::{Read, Seek, SeekFrom};
use std::path::Path;

use super::{malformed, FitsLayout, HduLayout, IngestError, BLOCK};

const CARD: usize = 80;
/// Header blocks we read before giving up on finding END (a 100 MB header is not a camera frame).
const MAX_HEADER_BLOCKS: u64 = 36_000;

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

/// [`scan`] of a file on disk, read block by block rather than loaded whole.
pub(super) fn scan_file(file: fs::File, len: u64, path: &Path) -> Result<FitsLayout, IngestError> {
    scan_source(&mut FileSource { file, len }, path)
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

pub(super) fn parse_int(v: &str) -> Option<i64> {
    let v = v.trim();
    let digits = v.strip_prefix('+').unwrap_or(v);
    digits.parse::<i64>().ok().or_else(|| {
        // Some writers put integers as `512.` or `5.12E2`; accept exact integral floats.
        let f: f64 = digits.replace(['D', 'd'], "E").parse().ok()?;
        (f.fract() == 0.0 && f.abs() < 9.0e15).then_some(f as i64)
    })
}

#[cfg(test)]
mod tests {
    use super::*;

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
