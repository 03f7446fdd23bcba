//! Every call into cfitsio (`fitsio-sys`) and so every `unsafe` block of the FITS module: reading
//! pixels from an in-memory copy of a checked file ([`MemFits`]), turning cfitsio's status into an
//! [`IngestError`], and creating a new image file ([`create_image`]). Keeping them in one place
//! keeps the invariants each block relies on (live handles, buffer sizes, buffers that outlive the
//! handle) next to each other, with safe functions as the only way in.

use std::ffi::{c_char, c_int, c_long, c_void, CStr, CString};
use std::path::Path;
use std::ptr;

use fitsio::sys;

use super::{is_storage_keyword, FitsCompression, BLOCK};
use crate::ingest::{HeaderCard, HeaderValue, IngestError};

/// The samples of an image to write, in the type they are stored as.
#[derive(Clone, Copy)]
pub(super) enum Samples<'a> {
    /// Unsigned shorts (BITPIX 16, BZERO 32768).
    U16(&'a [u16]),
    /// Floats (BITPIX −32).
    F32(&'a [f32]),
}

/// One image for [`write_image`]: its size, samples, header cards and tile compression.
pub(super) struct ImageToWrite<'a> {
    pub(super) width: usize,
    pub(super) height: usize,
    /// `width * height` of them (checked by [`check_len`]).
    pub(super) samples: Samples<'a>,
    pub(super) cards: &'a [HeaderCard],
    pub(super) compress: Option<FitsCompression>,
}

/// Keywords cfitsio writes itself from the image description; a caller's copy (e.g. cards carried
/// over from an input frame) would contradict them, so they are skipped.
pub(super) fn is_reserved_for_writer(key: &str) -> bool {
    const EXACT: &[&str] =
        &["SIMPLE", "BITPIX", "NAXIS", "EXTEND", "BZERO", "BSCALE", "BLANK", "END", "XTENSION", "PCOUNT", "GCOUNT"];
    EXACT.contains(&key) || is_storage_keyword(key)
}

/// A cfitsio handle on an in-memory copy of the file. The buffer pointer and size live in boxes
/// because cfitsio keeps pointers to them until the file is closed.
pub(super) struct MemFits {
    fptr: *mut sys::fitsfile,
    _buffer: Vec<u8>,
    _buf_ptr: Box<*mut c_void>,
    _buf_size: Box<usize>,
}

impl MemFits {
    pub(super) fn open(mut buffer: Vec<u8>, path: &Path) -> Result<MemFits, IngestError> {
        // cfitsio reads whole 2880-byte records; a file missing its final padding (which `scan`
        // tolerates with a warning) would make it read past the end of the buffer.
        let padded = (buffer.len() as u64).div_ceil(BLOCK) * BLOCK;
        buffer.resize(padded as usize, 0);
        let mut buf_ptr = Box::new(buffer.as_mut_ptr() as *mut c_void);
        let mut buf_size = Box::new(buffer.len());
        let mut fptr: *mut sys::fitsfile = ptr::null_mut();
        let mut status: c_int = 0;
        let name = c"satd-frame.fits";
        // SAFETY: `name` is a static C string; the buffer's heap block and the two boxed cells do
        // not move when the MemFits does and outlive `fptr` (closed in Drop before the fields are
        // freed); READONLY with no realloc function, so cfitsio never writes or resizes the buffer.
        unsafe {
            sys::ffomem(&mut fptr, name.as_ptr(), 0, &mut *buf_ptr, &mut *buf_size, 0, None, &mut status);
        }
        if status != 0 || fptr.is_null() {
            return Err(cfitsio_error(path, "cfitsio cannot open the file", status));
        }
        Ok(MemFits { fptr, _buffer: buffer, _buf_ptr: buf_ptr, _buf_size: buf_size })
    }

    pub(super) fn move_to(&mut self, index: usize, path: &Path) -> Result<(), IngestError> {
        let mut status: c_int = 0;
        let mut hdu_type: c_int = 0;
        // SAFETY: fptr is live: only open() makes a MemFits, from a non-null handle, and only Drop
        // closes it.
        unsafe { sys::ffmahd(self.fptr, index as c_int + 1, &mut hdu_type, &mut status) };
        if status != 0 {
            return Err(cfitsio_error(path, &format!("cfitsio cannot move to HDU {index}"), status));
        }
        Ok(())
    }

    /// Reads `values.len()` pixels starting at 1-based element `first`, with null flags.
    pub(super) fn read_pixels(
        &mut self,
        first: i64,
        values: &mut [f64],
        nulls: &mut [c_char],
        path: &Path,
    ) -> Result<(), IngestError> {
        assert_eq!(values.len(), nulls.len(), "one null flag per pixel");
        let mut status: c_int = 0;
        let mut anynul: c_int = 0;
        // SAFETY: fptr is live (as in move_to); both buffers hold exactly values.len() elements
        // (asserted above), which is the number cfitsio is asked to write.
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
        // SAFETY: fptr came from ffomem (non-null, checked in open) and this is its only close.
        unsafe { sys::ffclos(self.fptr, &mut status) };
    }
}

/// cfitsio's status text plus the first message on its error stack, which is usually the specific
/// one ("... tile 3 ... decompression error").
fn cfitsio_error(path: &Path, what: &str, status: c_int) -> IngestError {
    let mut text = [0 as c_char; 31];
    let mut msg = [0 as c_char; 81];
    // SAFETY: cfitsio writes at most 30 (+NUL) and 80 (+NUL) characters into these buffers, which
    // hold 31 and 81; ffcmsg only clears cfitsio's own message stack.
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

/// Closes a cfitsio handle opened for writing, even on an early return.
struct WriteHandle(*mut sys::fitsfile);

impl WriteHandle {
    fn close(mut self) -> c_int {
        let mut status = 0;
        // SAFETY: the handle is live (made non-null by create_image, never closed before: close
        // consumes self) and closed once (Drop sees a null pointer afterwards).
        unsafe { sys::ffclos(self.0, &mut status) };
        self.0 = ptr::null_mut();
        status
    }
}

impl Drop for WriteHandle {
    fn drop(&mut self) {
        if !self.0.is_null() {
            let mut status = 0;
            // SAFETY: a non-null pointer is a live handle that close() has not closed (it nulls
            // the pointer); reached only on error paths.
            unsafe { sys::ffclos(self.0, &mut status) };
        }
    }
}

/// Creates the file `file_name` (a cfitsio file name, which may carry a `[compress X]` suffix) and
/// writes `image` into it; `path` is the name errors report.
pub(super) fn create_image(path: &Path, file_name: &CStr, image: &ImageToWrite) -> Result<(), IngestError> {
    let fail = |what: &str, status: c_int| {
        let e = cfitsio_error(path, what, status);
        IngestError::Write { path: path.to_path_buf(), reason: e.reason() }
    };
    let (bitpix, datatype, data, n) = match image.samples {
        Samples::U16(p) => (sys::USHORT_IMG as c_int, sys::TUSHORT as c_int, p.as_ptr() as *mut c_void, p.len()),
        Samples::F32(p) => (sys::FLOAT_IMG, sys::TFLOAT as c_int, p.as_ptr() as *mut c_void, p.len()),
    };
    let mut fptr: *mut sys::fitsfile = ptr::null_mut();
    let mut status: c_int = 0;
    // SAFETY: file_name is a NUL-terminated C string; fptr receives the new handle.
    unsafe { sys::ffinit(&mut fptr, file_name.as_ptr(), &mut status) };
    if status != 0 || fptr.is_null() {
        return Err(fail("cfitsio cannot create the file", status));
    }
    let handle = WriteHandle(fptr);
    let mut naxes: [c_long; 2] = [image.width as c_long, image.height as c_long];
    // SAFETY: the handle is live (checked non-null above, not yet closed); naxes holds the NAXIS = 2
    // entries cfitsio reads.
    unsafe { sys::ffcrim(handle.0, bitpix, 2, naxes.as_mut_ptr(), &mut status) };
    if status == 0 {
        for card in image.cards {
            write_card(&handle, card, &mut status);
            if status != 0 {
                return Err(fail(&format!("cannot write header card {}", card.key), status));
            }
        }
        // SAFETY: the handle is live; `data` points to `n` samples of `datatype`, borrowed from
        // `image` for the whole call, and cfitsio only reads them.
        unsafe { sys::ffppr(handle.0, datatype, 1, n as i64, data, &mut status) };
    }
    if status != 0 {
        return Err(fail("cfitsio cannot write the image", status));
    }
    let status = handle.close();
    if status != 0 {
        return Err(fail("cfitsio cannot finish the file", status));
    }
    Ok(())
}

/// Header text must be printable ASCII; anything else becomes '?'.
fn ascii_text(s: &str) -> CString {
    let clean: String = s.chars().map(|c| if (' '..='~').contains(&c) { c } else { '?' }).collect();
    // No NUL can survive the mapping above.
    CString::new(clean).unwrap_or_default()
}

/// Appends one card to the HDU `handle` is positioned on, unless cfitsio writes that keyword itself.
fn write_card(handle: &WriteHandle, card: &HeaderCard, status: &mut c_int) {
    let key = card.key.trim().to_ascii_uppercase();
    if key.is_empty() || is_reserved_for_writer(&key) {
        return;
    }
    let fptr = handle.0;
    let c_key = ascii_text(&key);
    let comment = card.comment.as_deref().map(ascii_text);
    let c_comment = comment.as_ref().map_or(ptr::null(), |c| c.as_ptr());
    // SAFETY: a WriteHandle holds a live handle until close() consumes it; every string passed is
    // NUL-terminated and outlives its call (c_key and comment live to the end of this function, the
    // ascii_text temporaries to the end of their statement), and a null comment means none.
    unsafe {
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
}
