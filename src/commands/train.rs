//! `satd train FRAMES... --out DIR`: one pass from files, without the catalog, into the same
//! version layout a publish writes. The folder is built beside DIR and renamed into place, so DIR
//! either does not exist or is complete.

use std::path::{Path, PathBuf};

use anyhow::Context;

use super::progress::PassProgress;
use super::{load_config, Failure, Globals};
use crate::config::LogConfig;
use crate::daemon::logging::init_logging;
use crate::frame::Frame;
use crate::group::sanitize_target;
use crate::ingest;
use crate::pipeline::{self, Control, PassReport, PipelineConfig, PipelineError, Progress};
use crate::truth::{load_truth, PassTruth};

/// Reads every frame of every file, sorted by time (then file order), with file-name-safe names.
pub fn read_pass_files(files: &[PathBuf], reader: &ingest::ReaderConfig) -> Result<(Vec<Frame>, Vec<String>), Failure> {
    read_pass_files_at_most(files, reader, usize::MAX).map(|(frames, names, _)| (frames, names))
}

/// At most `max` frames of the files, evenly spaced in time over all of them (see
/// [`pipeline::evenly_spaced`]), sorted by time (then file order), with the file-name-safe names
/// they have among all the files' frames. The files' headers are read first and only the kept
/// frames' pixels after, so a night's SER video costs the frames kept, not the frames it holds.
/// The third value is how many frames the files hold.
pub fn read_pass_files_at_most(
    files: &[PathBuf],
    reader: &ingest::ReaderConfig,
    max: usize,
) -> Result<(Vec<Frame>, Vec<String>, usize), Failure> {
    let mut keys = Vec::new();
    let mut times = Vec::new();
    for path in files {
        let infos = ingest::read_frame_infos(path, reader).map_err(Failure::bad_input)?;
        let multi = infos.len() > 1;
        for info in infos {
            keys.push((path.as_path(), info.meta.index_in_file, multi));
            times.push(info.meta.time);
        }
    }
    let names = pipeline::distinct_frame_names(keys.iter().copied());
    let mut order: Vec<usize> = (0..keys.len()).collect();
    order.sort_by_key(|&k| times[k]);
    let kept = pipeline::evenly_spaced(order, max);
    let list: Vec<(&Path, u32)> = kept.iter().map(|&k| (keys[k].0, keys[k].1)).collect();
    let read = ingest::read_listed_frames(&list, reader).map_err(Failure::bad_input)?;
    let mut frames = Vec::with_capacity(kept.len());
    for (frame, (path, idx)) in read.into_iter().zip(list) {
        frames.push(frame.ok_or_else(|| {
            Failure::bad_input(anyhow::anyhow!("{}: frame {idx} changed while it was read", path.display()))
        })?);
    }
    let kept_names = kept.iter().map(|&k| names[k].clone()).collect();
    Ok((frames, kept_names, keys.len()))
}

/// `<target>-<start>` like a catalogued pass, or `pass-<start>` without a target.
pub fn pass_id_of(frames: &[Frame]) -> String {
    let target =
        frames.iter().find_map(|f| f.meta.target.clone()).map(|t| sanitize_target(&t)).unwrap_or_else(|| "pass".into());
    match frames.iter().filter_map(|f| f.meta.time).min() {
        Some(t) => format!("{target}-{}", t.to_compact()),
        None => target,
    }
}

/// Runs the pipeline into a sibling build folder, then renames it onto `out`.
pub fn train_into(
    cfg: &PipelineConfig,
    pass_id: &str,
    frames: Vec<Frame>,
    names: &[String],
    truth: Option<&PassTruth>,
    out: &Path,
) -> Result<PassReport, Failure> {
    if out.exists() && std::fs::read_dir(out).map(|mut d| d.next().is_some()).unwrap_or(true) {
        return Err(Failure::usage(anyhow::anyhow!(
            "{} already exists and is not empty; choose a new --out",
            out.display()
        )));
    }
    let parent = out.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(Path::new("."));
    std::fs::create_dir_all(parent).with_context(|| format!("creating {}", parent.display()))?;
    let name = out.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_else(|| "out".into());
    let build = parent.join(format!(".{name}.{}.partial", std::process::id()));
    let _ = std::fs::remove_dir_all(&build);
    let mut display = PassProgress::on_stderr();
    let result = pipeline::process_frames(cfg, pass_id, frames, names, truth, &build, &mut |p: &Progress| {
        display.update(p);
        Control::Continue
    });
    display.finish();
    match result {
        Ok(report) => {
            crate::outputs::write_json(&build, "manifest.json", &report).map_err(Failure::failed)?;
            // Something else filled `out` while this run trained: the finished result is not
            // thrown away but kept beside it under a name of its own.
            if out.exists() && std::fs::remove_dir(out).is_err() {
                let kept = parent.join(format!("{name}.{}", std::process::id()));
                std::fs::rename(&build, &kept)
                    .with_context(|| format!("renaming {} to {}", build.display(), kept.display()))?;
                return Err(Failure::failed(anyhow::anyhow!(
                    "{} was filled by something else while training ran; this run's result is kept at {}",
                    out.display(),
                    kept.display()
                )));
            }
            std::fs::rename(&build, out)
                .with_context(|| format!("renaming {} to {}", build.display(), out.display()))?;
            Ok(report)
        }
        Err(e) => {
            let _ = std::fs::remove_dir_all(&build);
            Err(match e {
                PipelineError::Insufficient(_) | PipelineError::Read { .. } => Failure::bad_input(e),
                other => Failure::failed(other),
            })
        }
    }
}

pub fn print_report(report: &PassReport, out: &Path) {
    let m = &report.metrics;
    println!(
        "pass {}: {} frames in, {} trained on, {} rejected",
        report.pass_id,
        report.n_input_frames,
        report.n_training_frames,
        report.rejected_frames.len()
    );
    for (path, why) in &report.rejected_frames {
        println!("  rejected {path}: {why}");
    }
    for t in &report.timings {
        println!("  {:<10} {:7.2} s", t.stage, t.seconds);
    }
    println!(
        "  training: {} steps, {:.1} s, stopped by {:?}, {:.1} samples/ray",
        m.train_steps, m.train_wall_s, m.stop_reason, m.mean_samples_per_ray
    );
    if let (Some(p), Some(s)) = (m.mean_heldout_psnr, m.mean_heldout_ssim) {
        println!(
            "  held-out ({} frames, pose fitted): PSNR {:.2} dB, SSIM {:.4} against the frames",
            m.heldout.len(),
            p,
            s
        );
    }
    if let (Some(p), Some(s)) = (m.mean_heldout_psnr_vs_truth, m.mean_heldout_ssim_vs_truth) {
        println!("  held-out against the clean truth: PSNR {:.2} dB, SSIM {:.4}", p, s);
    }
    if let Some(r) = m.rotation_error_deg {
        println!("  rotation error after alignment: {r:.3}° (mean over frames)");
    }
    if let Some(d) = m.depth_error_rel {
        println!("  depth error: {:.2}% of the object size (median over object pixels)", d * 100.0);
    }
    println!("  written to {}", out.display());
}

pub fn run(globals: &Globals, files: &[PathBuf], out: &Path, cameras: Option<&Path>) -> Result<(), Failure> {
    let config = load_config(globals)?;
    // Warnings (NaN rollbacks, unreadable truth) reach the terminal; RUST_LOG=info shows more.
    init_logging(&LogConfig { format: config.log.format, level: "warn".to_string() });
    let (frames, names, n_in_files) = read_pass_files_at_most(files, &config.reader, config.preprocess.max_frames)?;
    if frames.len() < n_in_files {
        eprintln!(
            "{n_in_files} frames in the files; training on {} evenly spaced in time (preprocess.max_frames)",
            frames.len()
        );
    }
    let pass_id = pass_id_of(&frames);
    let mut cfg = config.pipeline();
    if let Some(path) = cameras {
        let text = std::fs::read_to_string(path)
            .map_err(|e| Failure::bad_input(anyhow::anyhow!("{}: cannot read: {e}", path.display())))?;
        let known =
            pipeline::KnownCameras::from_json(&text, &path.display().to_string()).map_err(Failure::bad_input)?;
        cfg.known_cameras = Some(known);
    }
    // No catalog, no daemon: checkpoints are not resumable across `satd train` runs.
    cfg.checkpoint_dir = None;
    // Frames straight from `satd simulate` carry their truth beside them: score against it too.
    let truth =
        files.first().and_then(|f| f.parent()).map(|d| d.join("truth")).filter(|d| d.join("truth.json").is_file());
    let truth = match truth {
        Some(dir) => Some(load_truth(&dir).map_err(Failure::bad_input)?),
        None => None,
    };
    let report = train_into(&cfg, &pass_id, frames, &names, truth.as_ref(), out)?;
    print_report(&report, out);
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::{read_pass_files, read_pass_files_at_most};
    use crate::ingest::{fits, ser, HeaderCard, HeaderValue, ReaderConfig};
    use crate::time::UtcTime;

    #[test]
    fn at_most_n_frames_are_kept_evenly_in_time_across_a_video_and_single_frames() {
        let dir = tempfile::tempdir().unwrap();
        let t0 = UtcTime::parse_iso("2026-12-11T14:40:00").unwrap();
        // A video of frames 1..=7 s and two single frames at 0 s and 8 s, named out of time order.
        let video = dir.path().join("a.ser");
        let frames: Vec<Vec<u16>> = (0..7).map(|k| vec![100 + k as u16; 12]).collect();
        let times: Vec<UtcTime> = (1..=7).map(|k| t0.plus_seconds(f64::from(k))).collect();
        ser::write(&video, 4, 3, &frames, Some(&times), &ser::SerInfo::default()).unwrap();
        let single = |name: &str, at: f64| {
            let p = dir.path().join(name);
            let cards = [HeaderCard::new("DATE-OBS", HeaderValue::Str(t0.plus_seconds(at).to_iso()))];
            fits::write_u16(&p, 4, 3, &[7; 12], &cards, None).unwrap();
            p
        };
        let files = vec![single("z_last.fits", 8.0), video, single("b_first.fits", 0.0)];
        let reader = ReaderConfig::default();
        let (all, all_names) = read_pass_files(&files, &reader).unwrap();
        assert_eq!(all.len(), 9);
        let (kept, names, n) = read_pass_files_at_most(&files, &reader, 5).unwrap();
        assert_eq!(n, 9);
        // Evenly spaced over the 9 in time order: 0, 2, 4, 6 and 8 s.
        let at: Vec<f64> = kept.iter().map(|f| f.meta.time.unwrap().seconds_since(t0)).collect();
        assert_eq!(at, [0.0, 2.0, 4.0, 6.0, 8.0]);
        let expected = [0, 2, 4, 6, 8];
        assert_eq!(kept, expected.iter().map(|&k| all[k].clone()).collect::<Vec<_>>());
        assert_eq!(names, expected.iter().map(|&k| all_names[k].clone()).collect::<Vec<_>>());
        assert_eq!(names[1], "a_0001");
    }
}
