//! Hostile and broken inputs: a corpus of handcrafted bad files (each must give an error whose
//! reason names the problem, quickly, without panicking) and a seeded random-mutation harness over
//! valid small FITS / compressed FITS / SER / raw / PNG files (byte flips, truncations, header-card
//! edits) asserting that no reader panics or hangs.
//!
//! The long mutation run is `#[ignore]`d; run it with
//! `SATD_FUZZ_SECONDS=600 cargo test --release --test bad_input -- --ignored --test-threads 1`.

use std::panic::{catch_unwind, AssertUnwindSafe};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use satd::ingest::fits::{self, FitsCompression};
use satd::ingest::raw::RawSidecar;
use satd::ingest::ser::{self, SerInfo};
use satd::ingest::{self, image16, raw, HeaderCard, HeaderValue, IngestError, ReaderConfig};

/// Longest any single bad file may take to be refused.
const FAST: Duration = Duration::from_secs(2);

fn card(text: &str) -> String {
    format!("{text:<80}")
}

/// A primary header from card texts (END appended unless `end` is false), padded to 2880.
fn fits_header<S: AsRef<str>>(cards: &[S], end: bool) -> Vec<u8> {
    let mut s: String = cards.iter().map(|c| card(c.as_ref())).collect();
    if end {
        s.push_str(&card("END"));
    }
    let mut bytes = s.into_bytes();
    let padded = bytes.len().div_ceil(2880) * 2880;
    bytes.resize(padded, b' ');
    bytes
}

/// A valid 4x3 BITPIX 16 image with pixel values 0, 100, ..., 1100 and extra header cards.
fn small_fits(extra: &[&str]) -> Vec<u8> {
    let mut cards: Vec<&str> = vec![
        "SIMPLE  =                    T",
        "BITPIX  =                   16",
        "NAXIS   =                    2",
        "NAXIS1  =                    4",
        "NAXIS2  =                    3",
    ];
    cards.extend_from_slice(extra);
    let mut bytes = fits_header(&cards, true);
    let mut data: Vec<u8> = (0..12i16).flat_map(|v| (v * 100).to_be_bytes()).collect();
    data.resize(2880, 0);
    bytes.extend(data);
    bytes
}

/// Reads `path`, requiring an error, within FAST, whose reason contains every `needles` string.
fn expect_rejected(path: &Path, needles: &[&str]) -> IngestError {
    let cfg = ReaderConfig::default();
    let start = Instant::now();
    let result = ingest::read_frames(path, &cfg);
    let took = start.elapsed();
    assert!(took < FAST, "{}: took {took:?}", path.display());
    let err = match result {
        Ok(frames) => panic!("{} was accepted ({} frames)", path.display(), frames.len()),
        Err(e) => e,
    };
    let reason = err.reason();
    for n in needles {
        assert!(reason.contains(n), "{}: reason '{reason}' lacks '{n}'", path.display());
    }
    assert_eq!(err.path(), path);
    assert!(err.to_string().starts_with(&path.display().to_string()));
    let report = ingest::inspect(path, &cfg);
    assert!(!report.ok && report.reason.as_deref() == Some(reason.as_str()));
    err
}

struct Corpus {
    dir: tempfile::TempDir,
}

impl Corpus {
    fn new() -> Self {
        Corpus { dir: tempfile::tempdir().unwrap() }
    }
    fn write(&self, name: &str, bytes: &[u8]) -> PathBuf {
        let p = self.dir.path().join(name);
        std::fs::write(&p, bytes).unwrap();
        p
    }
}

#[test]
fn truncated_mid_data_says_how_much_is_missing() {
    let c = Corpus::new();
    let path = c.dir.path().join("cut.fits");
    fits::write_u16(&path, 512, 512, &vec![1000u16; 512 * 512], &[], None).unwrap();
    let bytes = std::fs::read(&path).unwrap();
    let cut = c.write("cut.fits", &bytes[..100_000]);
    let e = expect_rejected(&cut, &["truncated: header says 512x512 BITPIX 16 = 524288 data bytes, file has 97120"]);
    assert!(matches!(e, IngestError::Truncated { .. }));
    assert!(ingest::check_complete(&cut).is_err());
    // Missing only the final padding: readable, but not complete.
    let unpadded = c.write("unpadded.fits", &bytes[..2880 + 524288]);
    assert!(ingest::read_frames(&unpadded, &ReaderConfig::default()).is_ok());
    assert!(ingest::check_complete(&unpadded).is_err());
}

#[test]
fn header_without_end() {
    let c = Corpus::new();
    let mut bytes = small_fits(&[]);
    bytes.truncate(2880);
    // Blank out END, leaving a header block that never ends.
    let end = bytes.chunks(80).position(|c| c.starts_with(b"END ")).unwrap() * 80;
    bytes[end..end + 3].copy_from_slice(b"   ");
    let p = c.write("noend.fits", &bytes);
    expect_rejected(&p, &["no END card"]);
    assert!(ingest::check_complete(&p).is_err());
}

#[test]
fn random_bytes_named_fits() {
    let c = Corpus::new();
    let mut state = 0x1234_5678_9abc_def0u64;
    let bytes: Vec<u8> = (0..5000).map(|_| (splitmix(&mut state) >> 24) as u8).collect();
    let p = c.write("noise.fits", &bytes);
    expect_rejected(&p, &["not a FITS file"]);
    let p = c.write("noise.fits.gz", &bytes);
    expect_rejected(&p, &["gzip"]);
    let p = c.write("noise.ser", &bytes);
    expect_rejected(&p, &["not a SER file"]);
    let p = c.write("noise.png", &bytes);
    expect_rejected(&p, &["Png cannot be decoded"]);
}

#[test]
fn zero_length_files_of_every_kind() {
    let c = Corpus::new();
    for name in ["e.fits", "e.fits.fz", "e.fits.gz", "e.ser", "e.png", "e.tif"] {
        let p = c.write(name, b"");
        let e = expect_rejected(&p, &["zero-length file"]);
        assert!(matches!(e, IngestError::Empty { .. }), "{name}: {e:?}");
        assert!(ingest::check_complete(&p).is_err());
    }
    c.write("e.toml", b"width = 4\nheight = 4\n");
    expect_rejected(&c.write("e.raw", b""), &["zero-length file"]);
}

#[test]
fn huge_naxis_on_a_tiny_file() {
    let c = Corpus::new();
    let mut bytes = fits_header(
        &[
            "SIMPLE  =                    T",
            "BITPIX  =                   16",
            "NAXIS   =                    2",
            "NAXIS1  =               100000",
            "NAXIS2  =               100000",
        ],
        true,
    );
    bytes.extend(vec![0u8; 2880]);
    let p = c.write("huge.fits", &bytes);
    expect_rejected(&p, &["header says 100000x100000 BITPIX 16 = 20000000000 data bytes, file has 2880"]);
    // Dimensions whose product overflows 64 bits.
    let bytes = fits_header(
        &[
            "SIMPLE  =                    T",
            "BITPIX  =                  -64",
            "NAXIS   =                    3",
            "NAXIS1  =  9000000000000000000",
            "NAXIS2  =  9000000000000000000",
            "NAXIS3  =                    9",
        ],
        true,
    );
    expect_rejected(&c.write("overflow.fits", &bytes), &["overflow"]);
    let bytes = fits_header(
        &["SIMPLE  =                    T", "BITPIX  =                   12", "NAXIS   =                    0"],
        true,
    );
    expect_rejected(&c.write("bitpix.fits", &bytes), &["BITPIX = 12"]);
    let bytes = fits_header(
        &[
            "SIMPLE  =                    T",
            "BITPIX  =                   16",
            "NAXIS   =                    2",
            "NAXIS1  =                   -4",
            "NAXIS2  =                    4",
        ],
        true,
    );
    expect_rejected(&c.write("negative.fits", &bytes), &["NAXIS1 = -4 is negative"]);
    let bytes = fits_header(
        &["SIMPLE  =                    T", "BITPIX  =                   16", "NAXIS   =                    0"],
        true,
    );
    expect_rejected(&c.write("nodata.fits", &bytes), &["no image HDU with data"]);
}

#[test]
fn non_ascii_header_bytes() {
    let c = Corpus::new();
    let mut bytes = small_fits(&["OBJECT  = 'cafe'"]);
    let at = bytes.windows(5).position(|w| w == b"cafe'").unwrap() + 3;
    bytes[at] = 0xE9; // Latin-1 é
    let p = c.write("latin.fits", &bytes);
    expect_rejected(&p, &["non-ASCII byte 0xE9", "keyword 'OBJECT'"]);
}

#[test]
fn object_with_path_separators_is_just_a_string() {
    let c = Corpus::new();
    let p = c.write("evil.fits", &small_fits(&["OBJECT  = '../../etc'", "DATE-OBS= '2026-12-15T03:00:00'"]));
    let frames = ingest::read_frames(&p, &ReaderConfig::default()).unwrap();
    assert_eq!(frames[0].meta.target.as_deref(), Some("../../etc"));
    assert_eq!(frames[0].pixels[..4], [0.0, 100.0, 200.0, 300.0]);
    ingest::check_complete(&p).unwrap();
}

#[test]
fn ser_with_wrong_frame_count() {
    let c = Corpus::new();
    let p = c.dir.path().join("v.ser");
    let frames: Vec<Vec<u16>> = (0..12).map(|k| vec![k as u16 * 10; 64 * 64]).collect();
    ser::write(&p, 64, 64, &frames, None, &SerInfo::default()).unwrap();
    let mut bytes = std::fs::read(&p).unwrap();
    bytes[38..42].copy_from_slice(&40i32.to_le_bytes());
    let p = c.write("v.ser", &bytes);
    expect_rejected(&p, &["SER header claims 40 frames of 64x64x2 bytes, file holds 12"]);
    assert!(ingest::check_complete(&p).is_err());
    bytes[38..42].copy_from_slice(&(-3i32).to_le_bytes());
    expect_rejected(&c.write("neg.ser", &bytes), &["FrameCount = -3"]);
    expect_rejected(&c.write("short.ser", &bytes[..100]), &["a SER header needs 178"]);
}

#[test]
fn raw_without_sidecar_and_of_wrong_size() {
    let c = Corpus::new();
    let p = c.write("lonely.raw", &[0u8; 128]);
    expect_rejected(&p, &["no sidecar", "lonely.toml"]);
    assert!(ingest::check_complete(&p).is_err());

    let p = c.dir.path().join("f.raw");
    raw::write(&p, 64, 64, &vec![7u16; 64 * 64], &RawSidecar::new(64, 64)).unwrap();
    let bytes = std::fs::read(&p).unwrap();
    let p = c.write("f.raw", &bytes[..5000]);
    expect_rejected(&p, &["sidecar says 64x64 at 2 bytes per sample = 8192 bytes, file has 5000"]);
    assert!(ingest::check_complete(&p).is_err());
    c.write("g.raw.toml", b"width = 8\n");
    expect_rejected(&c.write("g.raw", &[0u8; 128]), &["sidecar g.raw.toml: missing key 'height'"]);
    c.write("h.toml", b"width = [");
    expect_rejected(&c.write("h.raw", &[0u8; 128]), &["sidecar h.toml: not valid TOML"]);
}

#[test]
fn png_truncated() {
    let c = Corpus::new();
    let p = c.dir.path().join("t.png");
    let px: Vec<u16> = (0..64 * 64).map(|i| (i * 37 % 65536) as u16).collect();
    image16::write_png16(&p, 64, 64, &px).unwrap();
    let bytes = std::fs::read(&p).unwrap();
    let p = c.write("t.png", &bytes[..bytes.len() * 2 / 3]);
    let e = expect_rejected(&p, &["Png cannot be decoded"]);
    assert!(matches!(e, IngestError::Decode { .. }));
    assert!(ingest::check_complete(&p).is_err());
}

#[test]
fn corrupted_compressed_tiles_fail_cleanly() {
    let c = Corpus::new();
    let p = c.dir.path().join("r.fits.fz");
    let px: Vec<u16> = (0..128 * 64).map(|i| (1000 + i % 97) as u16).collect();
    fits::write_u16(&p, 128, 64, &px, &[], Some(FitsCompression::Rice)).unwrap();
    let mut bytes = std::fs::read(&p).unwrap();
    let layout = fits::scan(&bytes, &p).unwrap();
    let heap_start = layout.hdus[1].data_start as usize + 64 * 8; // after the tile descriptors
    for b in &mut bytes[heap_start..heap_start + 200] {
        *b = 0xFF;
    }
    let p = c.write("r.fits.fz", &bytes);
    let start = Instant::now();
    // cfitsio may or may not notice corruption inside a Rice stream; it must not crash or hang.
    let _ = ingest::read_frames(&p, &ReaderConfig::default());
    assert!(start.elapsed() < FAST);
}

fn splitmix(state: &mut u64) -> u64 {
    *state = state.wrapping_add(0x9E37_79B9_7F4A_7C15);
    let mut z = *state;
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// Valid small files of every kind, as (file name, bytes, optional sidecar text).
fn seeds(dir: &Path) -> Vec<(String, Vec<u8>, Option<String>)> {
    let cards = vec![
        HeaderCard::new("DATE-OBS", HeaderValue::Str("2026-12-15T03:00:00.5".into())),
        HeaderCard::new("MJD-OBS", HeaderValue::Float(61389.125)),
        HeaderCard::new("OBJECT", HeaderValue::Str("ISS".into())),
        HeaderCard::new("SITELAT", HeaderValue::Str("-32:22:46".into())),
        HeaderCard::new("SITELONG", HeaderValue::Str("+20 42 30".into())),
        HeaderCard::new("EXPTIME", HeaderValue::Float(0.5)),
        HeaderCard::new("CDELT1", HeaderValue::Float(1e-4)),
    ];
    let (w, h) = (24, 16);
    let px: Vec<u16> = (0..w * h).map(|i| (500 + (i * 31) % 700) as u16).collect();
    let pf: Vec<f32> = px.iter().map(|&p| p as f32 * 0.5 - 3.0).collect();
    let mut out = Vec::new();
    let mut add = |name: &str, write: &dyn Fn(&Path)| {
        let p = dir.join(format!("seed-{name}"));
        write(&p);
        out.push((name.to_string(), std::fs::read(&p).unwrap(), None));
    };
    add("u16.fits", &|p| fits::write_u16(p, w, h, &px, &cards, None).unwrap());
    add("rice.fits.fz", &|p| fits::write_u16(p, w, h, &px, &cards, Some(FitsCompression::Rice)).unwrap());
    add("gzip.fits.fz", &|p| fits::write_u16(p, w, h, &px, &cards, Some(FitsCompression::Gzip)).unwrap());
    add("hcomp.fits.fz", &|p| fits::write_u16(p, w, h, &px, &cards, Some(FitsCompression::Hcompress)).unwrap());
    add("f32.fits", &|p| fits::write_f32(p, w, h, &pf, &cards).unwrap());
    let frames: Vec<Vec<u16>> = (0..3).map(|k| px.iter().map(|&p| p + k).collect()).collect();
    let t0 = satd::time::UtcTime::parse_iso("2026-12-15T03:00:00Z").unwrap();
    let times = [t0, t0.plus_seconds(0.1), t0.plus_seconds(0.2)];
    add("video.ser", &|p| ser::write(p, w, h, &frames, Some(&times), &SerInfo::default()).unwrap());
    add("frame.png", &|p| image16::write_png16(p, w, h, &px).unwrap());
    let mut gz = Vec::new();
    {
        use std::io::Write;
        let mut enc = flate2_free_gzip(&mut gz);
        enc.write_all(&out[0].1).unwrap();
    }
    out.push(("plain.fits.gz".to_string(), gz, None));
    let raw_bytes: Vec<u8> = px.iter().flat_map(|p| p.to_le_bytes()).collect();
    let sidecar = RawSidecar { target: Some("25544".into()), ..RawSidecar::new(w, h) }.to_toml();
    out.push(("frame.raw".to_string(), raw_bytes, Some(sidecar)));
    out
}

/// A stored (uncompressed) gzip stream, so the harness needs no gzip encoder dependency: deflate
/// "stored" blocks plus the CRC-32 trailer.
fn flate2_free_gzip(out: &mut Vec<u8>) -> StoredGzip<'_> {
    StoredGzip { out, data: Vec::new() }
}

struct StoredGzip<'a> {
    out: &'a mut Vec<u8>,
    data: Vec<u8>,
}

impl std::io::Write for StoredGzip<'_> {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        self.data.extend_from_slice(buf);
        Ok(buf.len())
    }
    fn flush(&mut self) -> std::io::Result<()> {
        Ok(())
    }
}

impl Drop for StoredGzip<'_> {
    fn drop(&mut self) {
        self.out.extend_from_slice(&[0x1f, 0x8b, 8, 0, 0, 0, 0, 0, 0, 255]);
        let chunks: Vec<&[u8]> = self.data.chunks(65535).collect();
        for (i, chunk) in chunks.iter().enumerate() {
            self.out.push(u8::from(i + 1 == chunks.len()));
            let n = chunk.len() as u16;
            self.out.extend_from_slice(&n.to_le_bytes());
            self.out.extend_from_slice(&(!n).to_le_bytes());
            self.out.extend_from_slice(chunk);
        }
        self.out.extend_from_slice(&crc32(&self.data).to_le_bytes());
        self.out.extend_from_slice(&(self.data.len() as u32).to_le_bytes());
    }
}

fn crc32(data: &[u8]) -> u32 {
    let mut crc = 0xFFFF_FFFFu32;
    for &b in data {
        crc ^= u32::from(b);
        for _ in 0..8 {
            crc = if crc & 1 != 0 { (crc >> 1) ^ 0xEDB8_8320 } else { crc >> 1 };
        }
    }
    !crc
}

/// Values a header edit puts into a card: boundaries and garbage.
const EVIL_VALUES: &[&str] = &[
    "0",
    "-1",
    "1",
    "2",
    "3",
    "7",
    "8",
    "16",
    "-32",
    "-64",
    "64",
    "999",
    "1000",
    "65536",
    "2147483647",
    "-2147483648",
    "9223372036854775807",
    "1E300",
    "NaN",
    "'abc'",
    "T",
    "F",
    "",
    "'",
    "4294967296",
    "100000",
    "1.5",
    "-0",
];
const EVIL_KEYS: &[&str] = &[
    "BITPIX", "NAXIS", "NAXIS1", "NAXIS2", "PCOUNT", "GCOUNT", "BZERO", "BSCALE", "BLANK", "ZBITPIX", "ZNAXIS",
    "ZNAXIS1", "ZNAXIS2", "ZTILE1", "ZTILE2", "ZCMPTYPE", "TFORM1", "NAXIS3", "EXTEND", "SIMPLE", "XTENSION",
    "DATE-OBS", "MJD-OBS", "SITELAT", "ZVAL1", "ZVAL2", "THEAP", "GROUPS", "ZBLANK", "ZQUANTIZ",
];

/// One deterministic mutation of `bytes`.
fn mutate(name: &str, bytes: &[u8], state: &mut u64) -> Vec<u8> {
    let mut b = bytes.to_vec();
    let r = splitmix(state);
    let pick = |s: &mut u64, n: usize| {
        if n == 0 {
            0
        } else {
            (splitmix(s) % n as u64) as usize
        }
    };
    match r % 6 {
        // Flip a few bytes, mostly near the start where headers live.
        0 | 1 => {
            for _ in 0..1 + pick(state, 8) {
                let limit = if splitmix(state).is_multiple_of(2) { b.len().min(3000) } else { b.len() };
                let i = pick(state, limit);
                if let Some(x) = b.get_mut(i) {
                    *x ^= 1 << pick(state, 8);
                }
            }
        }
        // Truncate anywhere.
        2 => {
            let n = pick(state, b.len() + 1);
            b.truncate(n);
        }
        // Overwrite a random byte range with random bytes.
        3 => {
            let i = pick(state, b.len());
            let n = 1 + pick(state, 64);
            for k in i..(i + n).min(b.len()) {
                b[k] = splitmix(state) as u8;
            }
        }
        // Edit a header card (FITS) or a header field (SER).
        _ => {
            if name.ends_with(".ser") && b.len() >= 178 {
                let field = [14, 18, 22, 26, 30, 34, 38][pick(state, 7)];
                let v = [0i32, -1, 1, 8, 16, 17, 100, 101, 65535, i32::MAX, i32::MIN, 3, 4][pick(state, 13)];
                b[field..field + 4].copy_from_slice(&v.to_le_bytes());
            } else {
                let key = EVIL_KEYS[pick(state, EVIL_KEYS.len())];
                let value = EVIL_VALUES[pick(state, EVIL_VALUES.len())];
                let header_len = b.len().min(2880 * 4);
                let pattern = format!("{key:<8}=");
                let mut starts: Vec<usize> =
                    (0..header_len / 80).map(|i| i * 80).filter(|&s| b[s..].starts_with(pattern.as_bytes())).collect();
                if starts.is_empty() {
                    starts.push(80 * pick(state, header_len / 80));
                }
                let s = starts[pick(state, starts.len())];
                let text = format!("{key:<8}= {value:>20}");
                let text = format!("{text:<80}");
                if s + 80 <= b.len() {
                    b[s..s + 80].copy_from_slice(text.as_bytes());
                }
            }
        }
    }
    b
}

/// Runs the harness for `iterations` (or until `deadline`), returning (iterations, accepted).
fn run_mutations(seed: u64, iterations: u64, deadline: Option<Instant>) -> (u64, u64) {
    let dir = tempfile::tempdir().unwrap();
    let seeds = seeds(dir.path());
    let cfg = ReaderConfig::default();
    let mut state = seed;
    let (mut n, mut accepted) = (0u64, 0u64);
    while n < iterations && deadline.is_none_or(|d| Instant::now() < d) {
        let (name, bytes, sidecar) = &seeds[(splitmix(&mut state) % seeds.len() as u64) as usize];
        let mut mutated = mutate(name, bytes, &mut state);
        if splitmix(&mut state).is_multiple_of(4) {
            mutated = mutate(name, &mutated, &mut state);
        }
        let path = dir.path().join(format!("m{}-{name}", n % 4));
        std::fs::write(&path, &mutated).unwrap();
        if let Some(sc) = sidecar {
            let sc_bytes = if splitmix(&mut state).is_multiple_of(3) {
                mutate("sidecar.toml", sc.as_bytes(), &mut state)
            } else {
                sc.clone().into_bytes()
            };
            std::fs::write(path.with_extension("toml"), sc_bytes).unwrap();
        }
        if std::env::var_os("SATD_FUZZ_TRACE").is_some() {
            // A crash inside C code (cfitsio) cannot be caught: keep the input that is running.
            eprintln!("iteration {n}: {name}");
            let _ = std::fs::write(std::env::temp_dir().join(format!("satd-fuzz-current-{name}")), &mutated);
        }
        if let Some(dump) = std::env::var_os("SATD_FUZZ_DUMP") {
            // Every input, for replaying one per process when C code corrupts memory silently.
            let _ = std::fs::write(Path::new(&dump).join(format!("{n:06}-{name}")), &mutated);
        }
        let start = Instant::now();
        let outcome = catch_unwind(AssertUnwindSafe(|| {
            let frames = ingest::read_frames(&path, &cfg);
            let _ = ingest::check_complete(&path);
            let report = ingest::inspect(&path, &cfg);
            // Whatever was accepted must be internally consistent.
            if let Ok(frames) = &frames {
                for f in frames {
                    assert_eq!(f.pixels.len(), f.width * f.height);
                    assert_eq!(f.valid.len(), f.pixels.len());
                    assert!(f.pixels.iter().zip(&f.valid).all(|(p, &v)| !v || p.is_finite()));
                }
                assert!(report.ok);
            }
            frames.is_ok()
        }));
        let took = start.elapsed();
        match outcome {
            Ok(ok) => accepted += u64::from(ok),
            Err(_) => {
                let keep = std::env::temp_dir().join(format!("satd-ingest-crash-{seed}-{n}-{name}"));
                let _ = std::fs::write(&keep, &mutated);
                panic!("iteration {n} ({name}) panicked; input saved to {}", keep.display());
            }
        }
        assert!(took < Duration::from_secs(5), "iteration {n} ({name}) took {took:?}");
        n += 1;
    }
    (n, accepted)
}

#[test]
fn seeded_mutations_never_panic() {
    let start = Instant::now();
    let (n, accepted) = run_mutations(0x5A7D_2026, 2000, None);
    assert_eq!(n, 2000);
    // Some mutations are harmless (pixel bytes, comments): the readers must still accept those.
    assert!(accepted > 100 && accepted < 1900, "accepted {accepted} of {n}");
    eprintln!("2000 mutations in {:?}, {accepted} still readable", start.elapsed());
}

#[test]
#[ignore = "long fuzz-style run: SATD_FUZZ_SECONDS (default 600)"]
fn long_mutation_run() {
    let secs: u64 = std::env::var("SATD_FUZZ_SECONDS").ok().and_then(|s| s.parse().ok()).unwrap_or(600);
    let deadline = Instant::now() + Duration::from_secs(secs);
    let mut total = 0;
    // SATD_FUZZ_FIRST_ROUND replays from a given round (each round's seed is fixed).
    let mut round: u64 = std::env::var("SATD_FUZZ_FIRST_ROUND").ok().and_then(|s| s.parse().ok()).unwrap_or(0);
    while Instant::now() < deadline {
        let (n, accepted) =
            run_mutations(0xF0F0_0000 + round, u64::MAX, Some(deadline.min(Instant::now() + Duration::from_secs(60))));
        total += n;
        eprintln!("round {round}: {n} iterations, {accepted} accepted");
        round += 1;
    }
    eprintln!("long mutation run: {total} iterations in {secs} s, no panic");
}

/// Replaces the value of the first card `key` in a FITS byte stream.
fn set_card(bytes: &mut [u8], key: &str, value: &str) {
    let pattern = format!("{key:<8}=");
    let at = (0..bytes.len() / 80)
        .map(|i| i * 80)
        .find(|&s| bytes[s..].starts_with(pattern.as_bytes()))
        .unwrap_or_else(|| panic!("no {key} card"));
    let card = format!("{:<80}", format!("{key:<8}= {value:>20}"));
    bytes[at..at + 80].copy_from_slice(card.as_bytes());
}

/// Inputs the mutation harness found to corrupt or overrun memory inside cfitsio 3.49 (seen under
/// valgrind, or as glibc heap-corruption aborts), now refused before cfitsio decodes anything.
#[test]
fn cfitsio_traps_are_refused_before_decoding() {
    let c = Corpus::new();
    let px: Vec<u16> = (0..24 * 16).map(|i| (500 + i % 300) as u16).collect();
    let compressed = |comp: FitsCompression| {
        let p = c.dir.path().join("seed.fits.fz");
        fits::write_u16(&p, 24, 16, &px, &[], Some(comp)).unwrap();
        std::fs::read(&p).unwrap()
    };
    let cases: Vec<(&str, FitsCompression, &str, &str, &str)> = vec![
        (
            "tile-too-big",
            FitsCompression::Rice,
            "ZTILE1",
            "2147483647",
            "ZTILE1 = 2147483647 must be between 1 and ZNAXIS1 = 24",
        ),
        ("rows-vs-tiles", FitsCompression::Gzip, "ZTILE2", "7", "needs 3 tiles but its table has 16 rows"),
        (
            "zval-overflow",
            FitsCompression::Rice,
            "ZVAL1",
            "9223372036854775807",
            "ZVAL1 = 9223372036854775807 is out of range",
        ),
        ("rice-as-double", FitsCompression::Rice, "ZBITPIX", "-64", "float image with an integer tile coder"),
        (
            "gzip-width",
            FitsCompression::Gzip,
            "ZBITPIX",
            "-32",
            "GZIP stream inflates to 48 bytes, not 24 pixels of BITPIX -32",
        ),
        ("zval-garbage", FitsCompression::Hcompress, "ZVAL1", "`0.0E+00", "ZVAL1 = '`0.0E+00' is not a number"),
        ("unknown-coder", FitsCompression::Rice, "ZCMPTYPE", "'LZW_9'", "tile compression \"LZW_9\" is not supported"),
    ];
    for (name, comp, key, value, reason) in cases {
        let mut bytes = compressed(comp);
        set_card(&mut bytes, key, value);
        let p = c.write(&format!("{name}.fits.fz"), &bytes);
        expect_rejected(&p, &[reason]);
        assert!(ingest::check_complete(&p).is_err(), "{name}");
    }
    // An HCOMPRESS stream whose own header claims a bigger tile than the table describes (the
    // decoder would write nx*ny pixels into the tile's buffer).
    let mut bytes = compressed(FitsCompression::Hcompress);
    let at = bytes.windows(2).rposition(|w| w == [0xDD, 0x99]).unwrap();
    bytes[at + 2..at + 6].copy_from_slice(&1000i32.to_be_bytes());
    let p = c.write("hcomp-size.fits.fz", &bytes);
    expect_rejected(&p, &["HCOMPRESS stream claims 1000x"]);
}

/// Peak resident memory of this process so far, in KiB (Linux `VmHWM`).
fn peak_rss_kib() -> u64 {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| s.lines().find(|l| l.starts_with("VmHWM:"))?.split_whitespace().nth(1)?.parse().ok())
        .unwrap_or(0)
}

#[test]
fn small_files_that_would_cost_gigabytes_are_refused_naming_their_limit() {
    use std::io::Write;
    let c = Corpus::new();
    // A gzip bomb: a 16384x16384 16-bit image of zeros (512 MiB) in about half a megabyte.
    let header = fits_header(
        &[
            "SIMPLE  =                    T",
            "BITPIX  =                   16",
            "NAXIS   =                    2",
            "NAXIS1  =                16384",
            "NAXIS2  =                16384",
        ],
        true,
    );
    let mut gz = flate2::write::GzEncoder::new(Vec::new(), flate2::Compression::best());
    gz.write_all(&header).unwrap();
    let zeros = vec![0u8; 1 << 24];
    for _ in 0..32 {
        gz.write_all(&zeros).unwrap();
    }
    let bomb = c.write("bomb.fits.gz", &gz.finish().unwrap());
    expect_rejected(
        &bomb,
        &["gzip expands to more than", "200 times its", "(ingest.max_gz_expansion, against gzip bombs)"],
    );
    assert!(ingest::check_complete(&bomb).is_err(), "the watcher's completeness check inflates no more");
    // Both gzip limits are the configuration's: a looser ratio under a 16 MiB ceiling is refused
    // by the ceiling, and a ratio that allows it reads a small image of zeros the default refuses.
    let ceiling = ReaderConfig {
        limits: ingest::ReadLimits {
            max_gz_expansion: 100_000,
            max_decompressed_bytes: 16 << 20,
            ..Default::default()
        },
        ..Default::default()
    };
    let err = ingest::read_frames(&bomb, &ceiling).err().map(|e| e.reason()).unwrap_or_default();
    assert!(err.contains("more than 16 MiB (ingest.max_decompressed_mib"), "{err}");
    let header = fits_header(
        &[
            "SIMPLE  =                    T",
            "BITPIX  =                   16",
            "NAXIS   =                    2",
            "NAXIS1  =                 2048",
            "NAXIS2  =                 2048",
        ],
        true,
    );
    let mut gz = flate2::write::GzEncoder::new(Vec::new(), flate2::Compression::best());
    gz.write_all(&header).unwrap();
    gz.write_all(&vec![0u8; 2048 * 2048 * 2]).unwrap();
    let zeros = c.write("zeros.fits.gz", &gz.finish().unwrap());
    expect_rejected(&zeros, &["(ingest.max_gz_expansion, against gzip bombs)"]);
    let roomy = ReaderConfig {
        limits: ingest::ReadLimits { max_gz_expansion: 100_000, ..Default::default() },
        ..Default::default()
    };
    let frames = ingest::read_frames(&zeros, &roomy).expect("read under a roomier ratio");
    assert_eq!((frames.len(), frames[0].width, frames[0].height), (1, 2048, 2048));
    drop(frames);

    // A SER of 10 001 frames of 1x1 pixel: 20 KB that would be 10 001 catalogued frames.
    let p = c.dir.path().join("many.ser");
    let frames: Vec<Vec<u16>> = (0..10_001).map(|k| vec![k as u16]).collect();
    ser::write(&p, 1, 1, &frames, None, &SerInfo::default()).unwrap();
    expect_rejected(&p, &["holds 10001 frames, more than the limit of 10000 (ingest.max_frames_per_file)"]);
    let roomier = ReaderConfig {
        limits: ingest::ReadLimits { max_frames_per_file: 20_000, ..Default::default() },
        ..Default::default()
    };
    assert_eq!(ingest::read_frames(&p, &roomier).map(|f| f.len()).ok(), Some(10_001), "the limit is the key's");

    // A FITS header of 2001 cards.
    let mut cards: Vec<String> = [
        "SIMPLE  =                    T",
        "BITPIX  =                   16",
        "NAXIS   =                    2",
        "NAXIS1  =                    1",
        "NAXIS2  =                    1",
    ]
    .iter()
    .map(|s| s.to_string())
    .collect();
    cards.extend((0..1996).map(|i| format!("K{i:07}= 'padding'")));
    let mut bytes = fits_header(&cards, true);
    bytes.extend(vec![0u8; 2880]);
    let p = c.write("cards.fits", &bytes);
    expect_rejected(&p, &["header has 2001 cards, more than the limit of 2000 (ingest.max_header_cards)"]);
    // The same header's 1996 padding cards hold 31 936 bytes of keywords and values: within the
    // default byte limit, beyond a 16 KiB one once the card count is no longer what refuses it.
    let bytes_only = ReaderConfig {
        limits: ingest::ReadLimits { max_header_cards: 1_000_000, max_header_bytes: 16 << 10, ..Default::default() },
        ..Default::default()
    };
    let err = ingest::read_frames(&p, &bytes_only).err().map(|e| e.reason()).unwrap_or_default();
    assert!(err.contains("more than the limit of 16 KiB (ingest.max_header_kib)"), "{err}");
    // A sidecar's values may be of any length: a raw frame whose sidecar carries one 300 KiB
    // value, and a SER video's, are refused by the byte limit, not held in every frame.
    let long = format!("width = 1\nheight = 1\nNOTES = \"{}\"\n", "x".repeat(300 << 10));
    let raw_frame = c.write("long.raw", &[0u8, 0]);
    c.write("long.toml", long.as_bytes());
    expect_rejected(
        &raw_frame,
        &["sidecar", "long.toml", "larger than the header limit of 256 KiB (ingest.max_header_kib)"],
    );
    let video = c.dir.path().join("video.ser");
    ser::write(&video, 1, 1, &[vec![1u16], vec![2u16]], None, &SerInfo::default()).unwrap();
    c.write("video.ser.toml", format!("NOTES = \"{}\"\n", "x".repeat(300 << 10)).as_bytes());
    expect_rejected(&video, &["video.ser.toml", "larger than the header limit of 256 KiB (ingest.max_header_kib)"]);
    // The limit is the key's: 40 values of 4 KiB each (a 160 KiB sidecar) are read under a
    // 200 KiB limit into every frame, and refused under 150 KiB.
    let many: String = (0..40).map(|i| format!("K{i} = \"{}\"\n", "y".repeat(4 << 10))).collect();
    c.write("video.ser.toml", many.as_bytes());
    let roomy = ReaderConfig {
        limits: ingest::ReadLimits { max_header_bytes: 200 << 10, ..Default::default() },
        ..Default::default()
    };
    let frames = ingest::read_frames(&video, &roomy).expect("within 200 KiB");
    assert_eq!(frames.len(), 2);
    assert_eq!(frames[1].meta.header.iter().find(|(k, _)| k == "K39").map(|(_, v)| v.len()), Some(4 << 10));
    drop(frames);
    let tight = ReaderConfig {
        limits: ingest::ReadLimits { max_header_bytes: 150 << 10, ..Default::default() },
        ..Default::default()
    };
    let err = ingest::read_frames(&video, &tight).err().map(|e| e.reason()).unwrap_or_default();
    assert!(err.contains("larger than the header limit of 150 KiB"), "{err}");
    // Each refusal came without holding the claimed sizes: far below the bomb's 512 MiB.
    assert!(peak_rss_kib() < 400 * 1024, "peak RSS {} KiB", peak_rss_kib());
}

#[test]
fn a_cube_stores_its_header_once_in_the_catalog() {
    use satd::catalog::Catalog;
    use satd::ingest::intake::{ingest_paths, IntakeOptions};
    let c = Corpus::new();
    let mut cards: Vec<String> = [
        "SIMPLE  =                    T",
        "BITPIX  =                   16",
        "NAXIS   =                    3",
        "NAXIS1  =                    2",
        "NAXIS2  =                    2",
        "NAXIS3  =                  300",
        "OBJECT  = 'CUBE'",
        "DATE-OBS= '2026-01-01T00:00:00'",
    ]
    .iter()
    .map(|s| s.to_string())
    .collect();
    cards.extend((0..500).map(|i| format!("K{i:07}= 'a card of a long header, carried by every plane'")));
    let mut bytes = fits_header(&cards, true);
    let mut data: Vec<u8> = (0..1200u16).flat_map(|v| (v as i16).to_be_bytes()).collect();
    data.resize(data.len().div_ceil(2880) * 2880, 0);
    bytes.extend(data);
    let p = c.write("cube.fits", &bytes);
    let state = c.dir.path().join("state");
    let mut catalog = Catalog::open(&state).unwrap();
    let opts = IntakeOptions {
        reader: ReaderConfig::default(),
        group: Default::default(),
        quarantine_dir: state.join("quarantine"),
        link_roots: Vec::new(),
        follow_links_outside: false,
    };
    let summary = ingest_paths(&mut catalog, &[p], &opts).unwrap();
    assert_eq!(summary.n_new_frames, 300);
    let pass = &summary.passes[0];
    let frames = catalog.frames_of_pass(&pass.id).unwrap();
    assert_eq!(frames.len(), 300);
    let header_len = |json: &str| -> usize {
        let v: serde_json::Value = serde_json::from_str(json).unwrap();
        v["header"].as_array().map_or(0, Vec::len)
    };
    assert_eq!(header_len(&frames[0].meta_json), 508, "the first plane carries the header");
    assert!(frames[1..].iter().all(|f| header_len(&f.meta_json) == 0), "the others do not repeat it");
    let catalog_bytes = std::fs::metadata(state.join("catalog.sqlite")).unwrap().len();
    assert!(catalog_bytes < 4 << 20, "catalog of {catalog_bytes} bytes for a {} byte file", bytes.len());
}
