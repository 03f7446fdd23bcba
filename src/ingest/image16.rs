//! 16-bit (and 8-bit) grayscale PNG and TIFF frames through the `image` crate, and the 16-bit PNG
//! writer every stage uses for previews and published frames.
//!
//! These formats carry no observation metadata we trust, so everything beyond the pixels comes from
//! an optional TOML sidecar with the same keys as a `.raw` sidecar (see [`super::raw`]); a sidecar
//! width/height, when given, must match the image. Colour images are converted to luminance with a
//! warning (the pipeline is grayscale). The `image` crate's default decoding limits stay on, so a
//! PNG claiming a gigapixel canvas fails instead of exhausting memory.

use std::fs;
use std::io::{BufReader, BufWriter};
use std::path::Path;

use image::{DynamicImage, ImageBuffer, ImageFormat, ImageReader, Luma};

use super::{make_frame, raw, write_atomically, FileKind, IngestError, ReaderConfig};
use crate::frame::{Frame, FrameMeta, SampleType, SourceFormat};

fn format_of(path: &Path) -> (ImageFormat, SourceFormat) {
    if super::file_kind(path) == Some(FileKind::Tiff) {
        (ImageFormat::Tiff, SourceFormat::Tiff)
    } else {
        (ImageFormat::Png, SourceFormat::Png)
    }
}

fn decode(path: &Path) -> Result<DynamicImage, IngestError> {
    super::file_len(path)?;
    let (format, _) = format_of(path);
    let file = fs::File::open(path).map_err(|e| IngestError::io(path, "cannot open", &e))?;
    let mut reader = ImageReader::new(BufReader::new(file));
    reader.set_format(format);
    reader.decode().map_err(|e| IngestError::Decode {
        path: path.to_path_buf(),
        reason: format!("{format:?} cannot be decoded: {e}"),
    })
}

/// Reads a PNG or TIFF frame (and its optional sidecar).
pub fn read(path: &Path, cfg: &ReaderConfig) -> Result<Vec<Frame>, IngestError> {
    let sidecar = raw::optional_sidecar(path, &cfg.limits)?;
    let img = decode(path)?;
    let (width, height) = (img.width() as usize, img.height() as usize);
    let mut warnings = Vec::new();
    let (pixels, sample_type): (Vec<f32>, SampleType) = match img {
        DynamicImage::ImageLuma16(buf) => (buf.into_raw().into_iter().map(f32::from).collect(), SampleType::U16),
        DynamicImage::ImageLuma8(buf) => (buf.into_raw().into_iter().map(f32::from).collect(), SampleType::U8),
        other => {
            warnings.push(format!("{:?} image converted to 16-bit luminance", other.color()));
            (other.into_luma16().into_raw().into_iter().map(f32::from).collect(), SampleType::U16)
        }
    };
    let mut meta = FrameMeta::for_path(path);
    meta.format = Some(format_of(path).1);
    meta.sample_type = Some(sample_type);
    match &sidecar {
        Some(sc) => {
            if sc.width != 0 && (sc.width, sc.height) != (width, height) {
                return Err(IngestError::Sidecar {
                    path: path.to_path_buf(),
                    reason: format!("sidecar says {}x{}, image is {width}x{height}", sc.width, sc.height),
                });
            }
            sc.fill_meta(&mut meta, cfg, path)?;
        }
        None => super::header::fill_meta(&mut meta, &[], cfg),
    }
    meta.warnings.extend(warnings);
    let n = pixels.len();
    Ok(vec![make_frame(path, width, height, pixels, vec![true; n], meta)?])
}

/// The image decodes completely (PNG and TIFF have no cheaper trustworthy size check).
pub fn check_complete(path: &Path) -> Result<(), IngestError> {
    decode(path).map(|_| ())
}

/// Writes a 16-bit grayscale PNG, rows in frame order (row 0 first), atomically.
pub fn write_png16(path: &Path, width: usize, height: usize, pixels: &[u16]) -> Result<(), IngestError> {
    let bad = |reason: String| IngestError::Write { path: path.to_path_buf(), reason };
    let (w, h) = (
        u32::try_from(width).map_err(|_| bad("width too large".into()))?,
        u32::try_from(height).map_err(|_| bad("height too large".into()))?,
    );
    if width == 0 || height == 0 || width.checked_mul(height) != Some(pixels.len()) {
        return Err(bad(format!("{} pixels do not make a {width}x{height} image", pixels.len())));
    }
    let buf: ImageBuffer<Luma<u16>, Vec<u16>> =
        ImageBuffer::from_raw(w, h, pixels.to_vec()).ok_or_else(|| bad("pixel buffer size mismatch".into()))?;
    write_atomically(path, |tmp| {
        let file = fs::File::create(tmp).map_err(|e| IngestError::io(path, "creating the temporary file", &e))?;
        let mut out = BufWriter::new(file);
        buf.write_to(&mut out, ImageFormat::Png).map_err(|e| bad(format!("PNG encoding failed: {e}")))?;
        out.into_inner().map_err(|e| bad(format!("flushing: {e}")))?;
        Ok(())
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn png16_round_trip_and_truncation() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("f.png");
        let px: Vec<u16> = (0..19 * 6).map(|i| (i * 577 % 65536) as u16).collect();
        write_png16(&path, 19, 6, &px).unwrap();
        check_complete(&path).unwrap();
        let f = &read(&path, &ReaderConfig::default()).unwrap()[0];
        assert_eq!((f.width, f.height), (19, 6));
        assert_eq!(f.pixels.iter().map(|&p| p as u16).collect::<Vec<_>>(), px);
        assert_eq!(f.meta.sample_type, Some(SampleType::U16));
        let bytes = fs::read(&path).unwrap();
        let cut = dir.path().join("cut.png");
        fs::write(&cut, &bytes[..bytes.len() / 2]).unwrap();
        assert!(matches!(read(&cut, &ReaderConfig::default()), Err(IngestError::Decode { .. })));
        assert!(check_complete(&cut).is_err());
    }

    #[test]
    fn tiff16_with_sidecar() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("f.tif");
        let px: Vec<u16> = (0..8 * 3).map(|i| i as u16 * 1000).collect();
        let buf: ImageBuffer<Luma<u16>, Vec<u16>> = ImageBuffer::from_raw(8, 3, px.clone()).unwrap();
        buf.save_with_format(&path, ImageFormat::Tiff).unwrap();
        fs::write(dir.path().join("f.toml"), "target = \"SPOT 2\"\ntime = \"2026-01-02T03:04:05Z\"\n").unwrap();
        let f = &read(&path, &ReaderConfig::default()).unwrap()[0];
        assert_eq!(f.pixels.iter().map(|&p| p as u16).collect::<Vec<_>>(), px);
        assert_eq!(f.meta.target.as_deref(), Some("SPOT 2"));
        assert_eq!(f.meta.format, Some(SourceFormat::Tiff));
        assert_eq!(f.meta.time.unwrap().to_iso(), "2026-01-02T03:04:05.000000Z");
        fs::write(dir.path().join("f.toml"), "width = 9\nheight = 3\n").unwrap();
        assert!(matches!(read(&path, &ReaderConfig::default()), Err(IngestError::Sidecar { .. })));
    }
}
