//! Checks of tile-compressed images (a BINTABLE with ZIMAGE = T) made before cfitsio decodes
//! them. The seeded mutation harness (tests/bad_input.rs) run under valgrind showed that cfitsio
//! 3.49's tile decoders trust the file: the H-decompressor writes as many pixels as its stream
//! claims, the Rice decoder reads past its buffer on a corrupt stream, a GZIP tile of the wrong
//! width is read as doubles, and a bad tiling keyword (missing, non-numeric or overflowing ZVALn,
//! ZTILEn larger than the image, table rows not matching the tile count) leaves its table
//! description half-initialised and later dereferences it. Each of those is refused here with a
//! reason: [`check_tiles`] checks the table's keywords and descriptors and dry-runs each tile's
//! stream against its decoder. What remains is the H-decompressor reading (never writing) past the
//! end of a corrupt stream; there is no cheap way to bound it short of reimplementing the decoder.

use std::io::Read;
use std::path::Path;

use super::scan::parse_int;
use super::{header, malformed, HduLayout, IngestError};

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
pub(super) fn check_tiles(bytes: &[u8], hdu: &HduLayout, path: &Path) -> Result<(), IngestError> {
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
