//! Puts a simulated pass on disk the way an observatory would deliver it, with its truth beside it.
//!
//! Layout under `out/`: the frames (`frame_000.fits`…, or one `pass.ser` video with a UTC
//! trailer and a `pass.toml` sidecar holding the pass-constant header cards: target, exposure,
//! TLE, site; or `frame_000.raw` + `frame_000.toml`), then `truth/truth.json` (the spec and every
//! per-frame quantity except images), `truth/clean/frame_NNN.fits` and `truth/depth/frame_NNN.fits`
//! (float32) and `truth/mask/frame_NNN.png` (16-bit, 65535 on the object, 0 elsewhere). Every file
//! goes through the ingest writers, which write atomically, so a watcher pointed at `out/` never
//! sees half a frame. Existing files of the same names are replaced; nothing else is removed.
//! This module only writes: it never decides what to simulate.

use std::fmt;
use std::path::{Path, PathBuf};
use std::str::FromStr;

use serde::{Deserialize, Serialize};

use super::{SimError, SimPass};
use crate::ingest::{fits, image16, raw, ser, HeaderCard, HeaderValue};

/// The container the frames are written in.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum OutputFormat {
    /// One uint16 FITS file per frame with the full header.
    #[default]
    Fits,
    /// One SER video holding every frame, with per-frame UTC timestamps.
    Ser,
    /// Headerless little-endian `.raw` frames with TOML sidecars.
    Raw,
}

impl OutputFormat {
    pub fn name(self) -> &'static str {
        match self {
            OutputFormat::Fits => "fits",
            OutputFormat::Ser => "ser",
            OutputFormat::Raw => "raw",
        }
    }
}

impl fmt::Display for OutputFormat {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for OutputFormat {
    type Err = SimError;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        [OutputFormat::Fits, OutputFormat::Ser, OutputFormat::Raw]
            .into_iter()
            .find(|f| f.name().eq_ignore_ascii_case(s.trim()))
            .ok_or_else(|| SimError::UnknownFormat(s.to_string()))
    }
}

/// What [`write_pass`] wrote.
#[derive(Clone, Debug, PartialEq)]
pub struct WrittenPass {
    pub dir: PathBuf,
    /// The frame files in frame order (one entry, the video, for SER).
    pub frame_files: Vec<PathBuf>,
    pub truth_json: PathBuf,
    pub n_frames: usize,
}

/// Writes the frames of `pass` in `format` and its truth under `out/truth/`.
pub fn write_pass(pass: &SimPass, out: &Path, format: OutputFormat) -> Result<WrittenPass, SimError> {
    let truth_dir = out.join("truth");
    for dir in [out.to_path_buf(), truth_dir.join("clean"), truth_dir.join("depth"), truth_dir.join("mask")] {
        std::fs::create_dir_all(&dir)
            .map_err(|e| SimError::Io { path: dir.clone(), reason: format!("cannot create the folder: {e}") })?;
    }

    // Truth images are not observations: keep ingest and the daemon out of this folder.
    let marker = truth_dir.join(crate::ingest::intake::IGNORE_MARKER);
    std::fs::write(&marker, b"satd: simulator ground truth, not frames to ingest\n")
        .map_err(|e| SimError::Io { path: marker.clone(), reason: format!("cannot write: {e}") })?;

    let mut truth = pass.truth.clone();
    let frame_files = match format {
        OutputFormat::Fits => {
            let mut files = Vec::with_capacity(pass.frames.len());
            for (frame, t) in pass.frames.iter().zip(truth.frames.iter_mut()) {
                t.file_name = format!("frame_{:03}.fits", t.frame_idx);
                let path = out.join(&t.file_name);
                fits::write_u16(&path, frame.width, frame.height, &frame.adu, &frame.cards, None)?;
                files.push(path);
            }
            files
        }
        OutputFormat::Raw => {
            let mut files = Vec::with_capacity(pass.frames.len());
            for (frame, t) in pass.frames.iter().zip(truth.frames.iter_mut()) {
                t.file_name = format!("frame_{:03}.raw", t.frame_idx);
                let path = out.join(&t.file_name);
                raw::write(&path, frame.width, frame.height, &frame.adu, &raw_sidecar(pass, frame))?;
                files.push(path);
            }
            files
        }
        OutputFormat::Ser => {
            let path = out.join("pass.ser");
            for t in truth.frames.iter_mut() {
                t.file_name = "pass.ser".to_string();
            }
            if let Some(first) = pass.frames.first() {
                // SER has no place for the target, the exposure, the TLE or the site: the sidecar
                // `pass.toml` carries every card that is the same in all frames (a sidecar key
                // applies to the whole video; DATE-OBS is the trailer's, FRAMEIDX and RANGE_KM
                // change per frame). Written before the video, as for raw frames, so a watcher
                // that sees the video can already read its description.
                let mut sc = raw_sidecar(pass, first);
                sc.time = None;
                sc.extra.retain(|(key, value)| {
                    pass.frames.iter().all(|f| f.cards.iter().any(|c| &c.key == key && &c.value == value))
                });
                let toml_path = path.with_extension("toml");
                crate::durable::write_bytes_atomically(&toml_path, sc.to_toml().as_bytes())?;
                let adu: Vec<Vec<u16>> = pass.frames.iter().map(|f| f.adu.clone()).collect();
                let times: Vec<_> = pass.frames.iter().map(|f| f.time).collect();
                let spec = &pass.truth.spec;
                let info = ser::SerInfo {
                    observer: "satd simulate".into(),
                    instrument: spec.site.instrument.clone(),
                    telescope: spec.site.telescope.clone(),
                    start_utc: Some(first.time),
                };
                ser::write(&path, first.width, first.height, &adu, Some(&times), &info)?;
            }
            vec![path]
        }
    };

    let spec = &pass.truth.spec;
    for t in &truth.frames {
        let cards = [
            HeaderCard::new("FRAMEIDX", HeaderValue::Int(t.frame_idx as i64)),
            HeaderCard::new("DATE-OBS", HeaderValue::Str(super::date_obs_string(t.time))),
        ];
        let name = format!("frame_{:03}", t.frame_idx);
        let mut clean_cards = cards.to_vec();
        clean_cards.push(
            HeaderCard::new("BUNIT", HeaderValue::Str("ADU".into())).with_comment("noise-free signal above bias + sky"),
        );
        fits::write_f32(
            &truth_dir.join("clean").join(format!("{name}.fits")),
            spec.width,
            spec.height,
            &t.clean,
            &clean_cards,
        )?;
        let mut depth_cards = cards.to_vec();
        depth_cards.push(
            HeaderCard::new("BUNIT", HeaderValue::Str("m".into())).with_comment("z_cam of first hit; 0 off the object"),
        );
        fits::write_f32(
            &truth_dir.join("depth").join(format!("{name}.fits")),
            spec.width,
            spec.height,
            &t.depth,
            &depth_cards,
        )?;
        let mask: Vec<u16> = t.mask.iter().map(|&m| if m != 0 { u16::MAX } else { 0 }).collect();
        image16::write_png16(&truth_dir.join("mask").join(format!("{name}.png")), spec.width, spec.height, &mask)?;
    }

    let truth_json = truth_dir.join("truth.json");
    let text = serde_json::to_string_pretty(&truth)
        .map_err(|e| SimError::Io { path: truth_json.clone(), reason: format!("cannot serialise the truth: {e}") })?;
    crate::durable::write_bytes_atomically(&truth_json, text.as_bytes())?;
    Ok(WrittenPass { dir: out.to_path_buf(), frame_files, truth_json, n_frames: pass.frames.len() })
}

/// A raw sidecar carrying the frame's header: time, target and exposure in their own keys,
/// every other card as an extra key.
fn raw_sidecar(pass: &SimPass, frame: &super::SimFrame) -> raw::RawSidecar {
    let spec = &pass.truth.spec;
    let mut sc = raw::RawSidecar::new(frame.width, frame.height);
    sc.time = Some(frame.time);
    sc.target = Some(match spec.target.norad_id {
        Some(id) => id.to_string(),
        None => spec.target.object.clone(),
    });
    sc.exposure_s = Some(spec.sensor.exposure_s);
    sc.extra = frame
        .cards
        .iter()
        .filter(|c| !matches!(c.key.as_str(), "DATE-OBS" | "EXPTIME" | "MJD-OBS" | "TIMESYS"))
        .map(|c| (c.key.clone(), c.value.clone()))
        .collect();
    sc
}
