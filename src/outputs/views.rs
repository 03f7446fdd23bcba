//! Novel views and depth maps: 16-bit PNG previews scaled by the brightest view, float32 FITS
//! with times and provenance, EXR depth with its units and convention in the header, and the
//! animated GIF preview.

use std::fs;
use std::path::{Path, PathBuf};

use super::{to_u16, write_err, write_fits_f32, write_json, OutputError};
use crate::durable::{write_atomically, WriteError};
use crate::ingest::{image16, HeaderCard, HeaderValue};
use crate::train::camera::Camera;
use crate::train::render::{render_view, RenderedView};
use crate::train::Model;

/// Side of rendered views: twice the training resolution, at most 256, for legible previews.
pub(super) fn view_size(model: &Model) -> (usize, usize) {
    let k = (256 / model.width.max(1)).clamp(1, 2);
    (model.width * k, model.height * k)
}

/// What every FITS product of a version carries: the target, the provenance and, per view, the
/// time it stands for (a novel view's τ mapped through the pass's frame times).
#[derive(Clone, Debug, Default)]
pub struct FitsProvenance {
    pub target: Option<String>,
    pub norad_id: Option<String>,
    pub pass_id: Option<String>,
    /// sha256 of the model.safetensors the products were rendered from (with the pass id, it
    /// identifies the published version: the manifest lists each version's model hash).
    pub model_sha256: Option<String>,
    pub view_times: Vec<Option<crate::time::UtcTime>>,
}

impl FitsProvenance {
    /// Cards common to every product of the version.
    fn cards(&self) -> Vec<HeaderCard> {
        let text = |k: &str, v: &str, c: &str| HeaderCard::new(k, HeaderValue::Str(v.to_string())).with_comment(c);
        let mut cards = vec![
            text("ORIGIN", "satd", "software that wrote this file"),
            text("SATDVER", env!("CARGO_PKG_VERSION"), "satd version"),
        ];
        if let Some(t) = &self.target {
            cards.push(text("OBJECT", t, "target as the frames' headers named it"));
        }
        if let Some(n) = &self.norad_id {
            cards.push(text("NORAD_ID", n, "catalogue number from the frames' headers"));
        }
        if let Some(p) = &self.pass_id {
            cards.push(text("PASSID", p, "satd pass id"));
        }
        if let Some(sha) = &self.model_sha256 {
            // 64 hex digits do not fit one 68-character string value with a comment: two cards.
            cards.push(text("MODSHA1", &sha[..sha.len().min(32)], "model.safetensors sha256, first half"));
            cards.push(text("MODSHA2", &sha[sha.len().min(32)..], "model.safetensors sha256, second half"));
        }
        cards
    }
}

/// Renders `cameras` into `dir/views/` (16-bit PNG + FITS + animated GIF; `views/views.json`
/// records the PNG scale) and `dir/depth/` (EXR Z + A, FITS, PNG previews); returns the files
/// relative to `dir`. The PNGs are scaled by the brightest view so a glint is not clipped.
pub fn write_views_and_depth(
    dir: &Path,
    m: &Model,
    cameras: &[Camera],
    provenance: &FitsProvenance,
) -> Result<Vec<PathBuf>, OutputError> {
    for sub in ["views", "depth"] {
        fs::create_dir_all(dir.join(sub)).map_err(|e| write_err(&dir.join(sub), e))?;
    }
    let (w, h) = view_size(m);
    let views: Vec<RenderedView> = cameras
        .iter()
        .map(|cam| {
            let cam = match cam {
                Camera::Pinhole(p) => Camera::Pinhole(crate::train::camera::Pinhole {
                    focal_px: p.focal_px * w as f64 / m.width as f64,
                    ..*p
                }),
                other => *other,
            };
            render_view(m, &cam, w, h)
        })
        .collect();
    let mut files = Vec::new();
    let mut gif_frames = Vec::new();
    // Full scale of the PNG previews: the brightest pixel of any view (at least the pass's
    // robust peak, 1.0), so a glint above the robust peak is not clipped.
    let full_scale =
        views.iter().flat_map(|v| v.intensity.iter().copied()).filter(|x| x.is_finite()).fold(1.0f32, f32::max);
    let common = provenance.cards();
    let depth_unit = match m.cameras.kind {
        crate::train::camera::CameraKind::Orthographic => {
            "box half-widths along the view axis from the box centre's plane"
        }
        crate::train::camera::CameraKind::Pinhole => "box half-widths along the camera axis from the camera",
    };
    for (k, view) in views.iter().enumerate() {
        let rel = format!("views/view_{k:03}.png");
        let scaled: Vec<f32> = view.intensity.iter().map(|&x| x / full_scale).collect();
        image16::write_png16(&dir.join(&rel), w, h, &to_u16(&scaled)).map_err(|e| write_err(&dir.join(&rel), e))?;
        files.push(PathBuf::from(rel));
        gif_frames.push(scaled);

        let mut cards = common.clone();
        if let Some(t) = provenance.view_times.get(k).copied().flatten() {
            // FITS dates carry no zone letter; TIMESYS says the scale.
            let iso = t.to_iso();
            cards.push(
                HeaderCard::new("DATE-OBS", HeaderValue::Str(iso.trim_end_matches('Z').to_string()))
                    .with_comment("the view's pass time mapped to UTC"),
            );
            cards.push(
                HeaderCard::new("TIMESYS", HeaderValue::Str("UTC".into())).with_comment("time scale of DATE-OBS"),
            );
            cards.push(HeaderCard::new("MJD-OBS", HeaderValue::Float(t.mjd())).with_comment("the same, as MJD (UTC)"));
        }
        cards.push(HeaderCard::new("VIEW", HeaderValue::Int(k as i64)).with_comment("novel-view index"));
        let rel = format!("views/view_{k:03}.fits");
        let mut view_cards = cards.clone();
        view_cards.push(
            HeaderCard::new("BUNIT", HeaderValue::Str("relative".into())).with_comment("1 = the pass's robust peak"),
        );
        view_cards.push(
            HeaderCard::new("INTSCALE", HeaderValue::Float(m.intensity_scale))
                .with_comment("calibrated units above sky per BUNIT 1"),
        );
        files.push(write_fits_f32(dir, &rel, w, h, &view.intensity, &view_cards)?);
        let rel = format!("depth/view_{k:03}.fits");
        let background = |i: usize| !view.alpha[i].is_finite() || view.alpha[i] <= BACKGROUND_ALPHA;
        let depth: Vec<f32> =
            (0..view.depth.len()).map(|i| if background(i) { f32::NAN } else { view.depth[i] }).collect();
        let mut depth_cards = cards;
        depth_cards.push(HeaderCard::new("BUNIT", HeaderValue::Str("box".into())).with_comment(depth_unit));
        depth_cards
            .push(HeaderCard::new("COMMENT", HeaderValue::Str("NaN = background: no surface along the ray".into())));
        files.push(write_fits_f32(dir, &rel, w, h, &depth, &depth_cards)?);

        let rel = format!("depth/view_{k:03}.exr");
        write_depth_exr(&dir.join(&rel), view, m.cameras.kind)?;
        files.push(PathBuf::from(rel));
        let rel = format!("depth/view_{k:03}.png");
        image16::write_png16(&dir.join(&rel), w, h, &depth_preview(view)).map_err(|e| write_err(&dir.join(&rel), e))?;
        files.push(PathBuf::from(rel));
    }
    let rel = "views/preview.gif";
    write_gif(&dir.join(rel), w, h, &gif_frames)?;
    files.push(PathBuf::from(rel));
    let scale = serde_json::json!({
        "png_full_scale": full_scale,
        "meaning": "a view PNG value of 65535 is this intensity (1 = the pass's robust peak); the GIF uses the same scale",
        "intensity_scale": m.intensity_scale,
        "fits": "views/*.fits hold the intensity unscaled (BUNIT relative, INTSCALE calibrated units per 1)",
    });
    files.push(write_json(dir, "views/views.json", &scale)?);
    Ok(files)
}

/// Depth shown near = bright over the pixels the object covers; empty sky is black.
pub(super) fn depth_preview(view: &RenderedView) -> Vec<u16> {
    let covered: Vec<f32> = view.depth.iter().zip(&view.alpha).filter(|(_, &a)| a > 0.5).map(|(&d, _)| d).collect();
    let lo = covered.iter().copied().fold(f32::INFINITY, f32::min);
    let hi = covered.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    let span = (hi - lo).max(1e-6);
    view.depth
        .iter()
        .zip(&view.alpha)
        .map(|(&d, &a)| {
            if a > 0.5 && lo.is_finite() {
                (((hi - d) / span * 0.8 + 0.2).clamp(0.0, 1.0) * 65535.0) as u16
            } else {
                0
            }
        })
        .collect()
}

/// Alpha at or below which a ray met nothing: the renderer's own threshold for a depth.
pub(super) const BACKGROUND_ALPHA: f32 = 1e-4;

/// Writes a depth map as EXR channels Z and A. Background (alpha at or below
/// [`BACKGROUND_ALPHA`]) has A = 0 and Z = +inf: a depth of 0 is a real surface on the plane
/// through the box centre, so it cannot mark "nothing". The header says the units and the
/// convention (`satdDepthUnits`, `satdDepthConvention`, `satdBackground`).
pub(super) fn write_depth_exr(
    path: &Path,
    view: &RenderedView,
    kind: crate::train::camera::CameraKind,
) -> Result<(), OutputError> {
    use exr::prelude::*;
    let background: Vec<bool> = view.alpha.iter().map(|a| !a.is_finite() || *a <= BACKGROUND_ALPHA).collect();
    let z: Vec<f32> = view
        .depth
        .iter()
        .zip(&background)
        .map(|(d, &bg)| if bg || !d.is_finite() { f32::INFINITY } else { *d })
        .collect();
    let a: Vec<f32> = view.alpha.iter().zip(&background).map(|(a, &bg)| if bg { 0.0 } else { *a }).collect();
    let mut channels = SmallVec::<[AnyChannel<FlatSamples>; 4]>::new();
    channels.push(AnyChannel::new("Z", FlatSamples::F32(z)));
    channels.push(AnyChannel::new("A", FlatSamples::F32(a)));
    let convention = match kind {
        crate::train::camera::CameraKind::Orthographic => {
            "orthographic: median ray-termination depth along the view axis, from the plane through the box centre, positive away from the camera"
        }
        crate::train::camera::CameraKind::Pinhole => {
            "pinhole: median ray-termination depth along the view axis, from the camera centre"
        }
    };
    let mut attributes = LayerAttributes::named("depth");
    for (key, value) in [
        ("satdDepthUnits", "box units: the reconstruction volume spans -1 .. 1 on each axis"),
        ("satdDepthConvention", convention),
        ("satdBackground", "Z = +inf and A = 0 where the ray met nothing (alpha <= 1e-4)"),
    ] {
        attributes.other.insert(Text::from(key), AttributeValue::Text(Text::from(value)));
    }
    let layer = Layer::new((view.width, view.height), attributes, Encoding::FAST_LOSSLESS, AnyChannels::sort(channels));
    let image = Image::from_layer(layer);
    write_atomically::<WriteError, _>(path, |tmp| {
        image.write().to_file(tmp).map_err(|e| WriteError { path: path.to_path_buf(), reason: e.to_string() })
    })
    .map_err(|e| write_err(path, e))
}

pub(super) fn write_gif(path: &Path, w: usize, h: usize, frames: &[Vec<f32>]) -> Result<(), OutputError> {
    use image::codecs::gif::{GifEncoder, Repeat};
    use image::{Delay, Frame as GifFrame, RgbaImage};
    write_atomically::<WriteError, _>(path, |tmp| {
        let file = fs::File::create(tmp).map_err(|e| WriteError::io(path, "creating", &e))?;
        let mut enc = GifEncoder::new_with_speed(std::io::BufWriter::new(file), 10);
        enc.set_repeat(Repeat::Infinite).map_err(|e| WriteError { path: path.to_path_buf(), reason: e.to_string() })?;
        for f in frames {
            let mut rgba = RgbaImage::new(w as u32, h as u32);
            for (p, &val) in rgba.pixels_mut().zip(f) {
                let g = (val.clamp(0.0, 1.0) * 255.0).round() as u8;
                *p = image::Rgba([g, g, g, 255]);
            }
            enc.encode_frame(GifFrame::from_parts(rgba, 0, 0, Delay::from_numer_denom_ms(100, 1)))
                .map_err(|e| WriteError { path: path.to_path_buf(), reason: e.to_string() })?;
        }
        Ok(())
    })
    .map_err(|e| write_err(path, e))
}
