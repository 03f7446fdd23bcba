//! `satd preprocess [--chain LIST] [--bias F] [--dark F] [--flat F] FILE... --out DIR`: run the
//! preprocessing chain over files as one pass, with optional master calibration frames, and write
//! what it made.
//!
//! Per processed frame: `<stem>.fits` (float32, the input's header cards carried over, plus a
//! `CHAIN` card with the canonical chain, `HISTORY` lines with every decision for that frame and the
//! crop record as `CROPX0`/`CROPY0`/`CROPWIN`/`CROPSCAL`) and `<stem>.png` (16-bit preview, sky at 0,
//! the 99.9th percentile of valid pixels at full scale). For the pass: `contact_sheet.png` (8-bit,
//! one row per input frame: before | after, rejected frames with an empty right half) and
//! `decisions.json` (decisions, rejected frames with reasons, timings). This is glue: the pure work
//! is `preprocess::run_pass`; reading and writing formats is `ingest`'s.

use std::path::{Path, PathBuf};

use anyhow::{bail, Context};
use serde::Serialize;

use crate::frame::Frame;
use crate::ingest::{self, HeaderCard, HeaderValue, ReaderConfig};
use crate::preprocess::{run_pass, Calibration, Chain, Decision, PreprocessConfig, StepTiming};

/// Arguments of `satd preprocess` (the clap struct in `main.rs` converts into this).
#[derive(Clone, Debug, Default)]
pub struct PreprocessArgs {
    /// The chain, in `Chain::parse` syntax; `None`: the config's (default: the recommended chain).
    pub chain: Option<String>,
    pub files: Vec<PathBuf>,
    pub out: PathBuf,
    /// Output side of crop_center_resize / resize when the chain gives none.
    pub size: Option<usize>,
    /// Master calibration frames for `calibrate` (bias, dark scaled by exposure, flat); each is
    /// optional and its sub-step is skipped (and recorded) without it.
    pub bias: Option<PathBuf>,
    pub dark: Option<PathBuf>,
    pub flat: Option<PathBuf>,
}

/// Thumbnail side in the contact sheet.
const THUMB: usize = 160;

pub fn run(args: PreprocessArgs) -> anyhow::Result<()> {
    run_with(args, PreprocessConfig::default())
}

/// `run` with an explicit stage configuration (the daemon and tests pass the config file's).
pub fn run_with(args: PreprocessArgs, mut cfg: PreprocessConfig) -> anyhow::Result<()> {
    if args.files.is_empty() {
        bail!("no input files given");
    }
    if let Some(size) = args.size {
        if size == 0 {
            bail!("--size must be at least 1");
        }
        cfg.size = size;
    }
    let chain = match &args.chain {
        Some(text) => Chain::parse(text)?,
        None => Chain::from_list(&cfg.chain)?,
    };
    let reader = ReaderConfig::default();
    let calib = Calibration {
        bias: read_master(args.bias.as_deref(), "bias", &reader)?,
        dark: read_master(args.dark.as_deref(), "dark", &reader)?,
        flat: read_master(args.flat.as_deref(), "flat", &reader)?,
    };
    let mut frames = Vec::new();
    let mut names = Vec::new();
    for path in &args.files {
        let read = ingest::read_frames(path, &reader)?;
        let stem = path.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_else(|| "frame".into());
        let n = read.len();
        for (k, frame) in read.into_iter().enumerate() {
            names.push(if n == 1 { stem.clone() } else { format!("{stem}_{k:04}") });
            frames.push(frame);
        }
    }
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("{}: cannot create output folder", args.out.display()))?;
    let inputs = frames.clone();
    let pass = run_pass(frames, &chain, &calib, &cfg, &crate::clock::SystemClock::new())?;
    let chain_text = chain.to_text();
    for (frame, &idx) in pass.frames.iter().zip(&pass.frame_idx) {
        let decisions: Vec<&Decision> = pass.decisions.iter().filter(|d| d.frame_idx == Some(idx)).collect();
        let cards = output_cards(frame, &chain_text, &decisions);
        let fits_path = args.out.join(format!("{}.fits", names[idx]));
        ingest::fits::write_f32(&fits_path, frame.width, frame.height, &frame.pixels, &cards)?;
        let png_path = args.out.join(format!("{}.png", names[idx]));
        ingest::image16::write_png16(&png_path, frame.width, frame.height, &preview_u16(frame))?;
    }
    let mut outputs: Vec<Option<&Frame>> = vec![None; inputs.len()];
    for (frame, &idx) in pass.frames.iter().zip(&pass.frame_idx) {
        outputs[idx] = Some(frame);
    }
    let (sw, sh, sheet) = contact_sheet(&inputs, &outputs, THUMB);
    let sheet_path = args.out.join("contact_sheet.png");
    let img = image::GrayImage::from_raw(sw as u32, sh as u32, sheet).context("contact sheet buffer")?;
    img.save(&sheet_path).with_context(|| format!("{}: cannot write contact sheet", sheet_path.display()))?;
    write_report(
        &args.out.join("decisions.json"),
        &names,
        &chain_text,
        &pass.decisions,
        &pass.rejected,
        &pass.timings,
    )?;
    for (idx, reason) in &pass.rejected {
        eprintln!(
            "rejected {}: {reason}",
            args.files.get(*idx).map_or_else(|| names[*idx].clone(), |p| p.display().to_string())
        );
    }
    Ok(())
}

/// A master calibration frame: the one image of `path` (a file holding several is ambiguous).
fn read_master(path: Option<&Path>, name: &str, reader: &ReaderConfig) -> anyhow::Result<Option<Frame>> {
    let Some(path) = path else { return Ok(None) };
    let mut frames =
        ingest::read_frames(path, reader).with_context(|| format!("{}: cannot read master {name}", path.display()))?;
    if frames.len() != 1 {
        bail!("{}: master {name} must hold exactly one image, it holds {}", path.display(), frames.len());
    }
    Ok(frames.pop())
}

#[derive(Serialize)]
struct Report<'a> {
    chain: &'a str,
    frames: &'a [String],
    rejected: Vec<(&'a str, &'a str)>,
    decisions: &'a [Decision],
    timings: &'a [StepTiming],
}

fn write_report(
    path: &Path,
    names: &[String],
    chain: &str,
    decisions: &[Decision],
    rejected: &[(usize, String)],
    timings: &[StepTiming],
) -> anyhow::Result<()> {
    let report = Report {
        chain,
        frames: names,
        rejected: rejected.iter().map(|(i, r)| (names[*i].as_str(), r.as_str())).collect(),
        decisions,
        timings,
    };
    let text = serde_json::to_string_pretty(&report)?;
    std::fs::write(path, text).with_context(|| format!("{}: cannot write", path.display()))
}

/// Header cards of an output: the input's cards (the writer drops structural ones), the chain,
/// the crop record and one HISTORY line per decision.
fn output_cards(frame: &Frame, chain: &str, decisions: &[&Decision]) -> Vec<HeaderCard> {
    let mut cards: Vec<HeaderCard> = frame
        .meta
        .header
        .iter()
        .filter(|(k, _)| !matches!(k.as_str(), "CHAIN" | "CROPX0" | "CROPY0" | "CROPWIN" | "CROPSCAL"))
        .map(|(k, v)| HeaderCard::new(k.clone(), parse_value(k, v)))
        .collect();
    cards.push(HeaderCard::new("CHAIN", HeaderValue::Str(chain.to_string())).with_comment("satd preprocessing chain"));
    if let Some(c) = frame.meta.crop {
        cards
            .push(HeaderCard::new("CROPX0", HeaderValue::Float(c.x0)).with_comment("source x = CROPX0 + x * CROPSCAL"));
        cards
            .push(HeaderCard::new("CROPY0", HeaderValue::Float(c.y0)).with_comment("source y = CROPY0 + y * CROPSCAL"));
        cards.push(
            HeaderCard::new("CROPWIN", HeaderValue::Int(c.window as i64)).with_comment("crop window side, source px"),
        );
        cards.push(HeaderCard::new("CROPSCAL", HeaderValue::Float(c.scale)).with_comment("source px per output px"));
    }
    for d in decisions {
        let numbers: Vec<String> = d.numbers.iter().map(|(k, v)| format!("{k}={v:.4}")).collect();
        let line = format!("satd {} {:?}: {} {}", d.step, d.outcome, d.reason, numbers.join(" "));
        cards.push(HeaderCard::new("HISTORY", HeaderValue::Str(line.chars().take(70).collect())));
    }
    cards
}

/// A card's text back into a typed value (header text is all the ingest side keeps).
fn parse_value(key: &str, text: &str) -> HeaderValue {
    if matches!(key, "COMMENT" | "HISTORY") {
        return HeaderValue::Str(text.to_string());
    }
    match text.trim() {
        "T" => HeaderValue::Bool(true),
        "F" => HeaderValue::Bool(false),
        t => t
            .parse::<i64>()
            .map(HeaderValue::Int)
            .or_else(|_| t.parse::<f64>().map(HeaderValue::Float))
            .unwrap_or_else(|_| HeaderValue::Str(text.to_string())),
    }
}

/// Linear preview: 0 (the subtracted sky) → 0, the 99.9th percentile of valid pixels → 65535.
pub fn preview_u16(frame: &Frame) -> Vec<u16> {
    let top = crate::preprocess::transforms::percentile(&frame.pixels, &frame.valid, 99.9).unwrap_or(1.0).max(1e-6);
    frame.pixels.iter().map(|&p| ((p as f64 / top).clamp(0.0, 1.0) * 65535.0).round() as u16).collect()
}

/// The contact sheet, 8-bit: one row per input frame, its input thumbnail (stretched between its
/// median and 99.5th percentile, so the sky is dark whatever the bias) left, the output (0 to its
/// 99.5th percentile) right; a rejected frame's right half stays black. Returns (width, height, pixels).
pub fn contact_sheet(inputs: &[Frame], outputs: &[Option<&Frame>], thumb: usize) -> (usize, usize, Vec<u8>) {
    let gap = 4;
    let width = 2 * thumb + 3 * gap;
    let height = inputs.len().max(1) * (thumb + gap) + gap;
    let mut sheet = vec![32u8; width * height];
    for (row, input) in inputs.iter().enumerate() {
        let y0 = gap + row * (thumb + gap);
        let lo = crate::preprocess::transforms::percentile(&input.pixels, &input.valid, 50.0).unwrap_or(0.0);
        draw_thumb(&mut sheet, width, gap, y0, thumb, input, lo);
        if let Some(out) = outputs.get(row).copied().flatten() {
            draw_thumb(&mut sheet, width, 2 * gap + thumb, y0, thumb, out, 0.0);
        } else {
            for y in y0..y0 + thumb {
                sheet[y * width + 2 * gap + thumb..y * width + 2 * gap + 2 * thumb].fill(0);
            }
        }
    }
    (width, height, sheet)
}

fn draw_thumb(sheet: &mut [u8], sheet_w: usize, x0: usize, y0: usize, thumb: usize, f: &Frame, lo: f64) {
    let hi = crate::preprocess::transforms::percentile(&f.pixels, &f.valid, 99.5).unwrap_or(lo + 1.0);
    let span = (hi - lo).max(1e-6);
    // Nearest-neighbour fit of the longer side, aspect kept.
    let scale = f.width.max(f.height) as f64 / thumb as f64;
    for ty in 0..thumb {
        for tx in 0..thumb {
            let (sx, sy) = ((tx as f64 * scale) as usize, (ty as f64 * scale) as usize);
            let v = if sx < f.width && sy < f.height {
                let i = sy * f.width + sx;
                if f.valid[i] {
                    (((f.pixels[i] as f64 - lo) / span).clamp(0.0, 1.0) * 255.0) as u8
                } else {
                    0
                }
            } else {
                16
            };
            sheet[(y0 + ty) * sheet_w + x0 + tx] = v;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::frame::FrameMeta;

    #[test]
    fn contact_sheet_layout_and_rejected_rows() {
        let f = Frame::new(10, 5, (0..50).map(|i| i as f32).collect(), FrameMeta::default());
        let (w, h, px) = contact_sheet(&[f.clone(), f.clone()], &[Some(&f), None], 8);
        assert_eq!((w, h, px.len()), (28, 2 * 12 + 4, 28 * 28));
        // Row 2's right thumbnail is black (rejected), row 1's is not.
        let right = |row: usize| (0..8).map(|y| px[(4 + row * 12 + y) * w + 12 + 7] as u32).sum::<u32>();
        assert!(right(0) > 0);
        assert_eq!(right(1), 0);
    }

    #[test]
    fn header_values_are_typed_back() {
        assert_eq!(parse_value("EXPTIME", "0.05"), HeaderValue::Float(0.05));
        assert_eq!(parse_value("NAXIS1", "512"), HeaderValue::Int(512));
        assert_eq!(parse_value("OBJECT", "SATD-SIM-1"), HeaderValue::Str("SATD-SIM-1".into()));
        assert_eq!(parse_value("SIMPLE", "T"), HeaderValue::Bool(true));
    }
}
