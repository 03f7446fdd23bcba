//! One pass from catalogued frames to a complete version folder: read → preprocess → train →
//! render → write, all into a staging folder the caller owns.
//!
//! This is the seam between the daemon (or `satd reprocess`, `satd train`, a Slurm job) and the
//! stages. It writes only inside `staging` and `work_dir` (checkpoints); publishing the staging
//! folder into the output tree is `publish`'s job, so a crash here never leaves a visible
//! half-version. Stopping is cooperative: the progress callback returns `Control::Stop` and the
//! pipeline checkpoints and returns `PipelineError::Interrupted`.

use std::path::{Path, PathBuf};
use std::time::Instant;

use serde::{Deserialize, Serialize};

use crate::catalog::FrameRecord;
use crate::ephemeris::{self, EphemerisError, EphemerisSettings, EphemerisStart, ViewGeometry};
use crate::frame::Frame;
use crate::group::PassId;
use crate::ingest::{self, ReaderConfig};
use std::collections::HashMap;

use crate::outputs::{self, HeldoutResult, RunMetrics, VersionInputs};
use crate::preprocess::{self, Calibration, Chain, Decision, PreprocessConfig};
use crate::train::eval::{self, EvalConfig};
use crate::train::{self, Model, TrainConfig, TrainInput, TrainOutcome};
use crate::truth::PassTruth;

/// The model-file metadata entry holding the pass's `PassPreprocessing` as JSON.
pub const PREPROCESSING_METADATA_KEY: &str = "preprocessing";

/// What the pipeline needs to know about a pass.
#[derive(Clone, Debug)]
pub struct PassInput {
    pub pass_id: PassId,
    pub target: String,
    /// Member frames in pass order.
    pub frames: Vec<FrameRecord>,
}

/// Settings of every stage the pipeline runs.
#[derive(Clone, Debug)]
pub struct PipelineConfig {
    pub reader: ReaderConfig,
    pub preprocess: PreprocessConfig,
    pub train: TrainConfig,
    pub eval: EvalConfig,
    /// Novel views rendered along the trajectory.
    pub n_views: usize,
    /// Where the running pass's checkpoint lives (`<dir>/<pass_id>.safetensors`), so a crash or
    /// SIGTERM resumes instead of restarting; `None` disables checkpoints.
    pub checkpoint_dir: Option<PathBuf>,
    /// Known body-to-camera rotations by frame name (`--cameras`): the training's pose prior.
    pub known_cameras: Option<KnownCameras>,
    /// Whether cameras start from the orbit (TLE + site + time) when there are no known cameras.
    pub ephemeris: EphemerisSettings,
}

impl Default for PipelineConfig {
    fn default() -> Self {
        PipelineConfig {
            reader: ReaderConfig::default(),
            preprocess: PreprocessConfig::default(),
            train: TrainConfig::default(),
            eval: EvalConfig::default(),
            n_views: 24,
            checkpoint_dir: None,
            known_cameras: None,
            ephemeris: EphemerisSettings::default(),
        }
    }
}

/// Where the pipeline is, for progress bars, `satd status` and the daemon's lease renewals.
#[derive(Clone, Debug, Serialize)]
pub struct Progress {
    pub stage: &'static str,
    /// 0..1 within the whole pass.
    pub fraction: f64,
    pub message: String,
}

/// The caller's answer to a progress report.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Control {
    Continue,
    /// Checkpoint and return `PipelineError::Interrupted` (SIGTERM, lease lost).
    Stop,
}

/// Wall time of one stage.
#[derive(Clone, Debug, Serialize)]
pub struct StageTiming {
    pub stage: String,
    pub seconds: f64,
}

/// What a finished pass produced, for the manifest and the `pass_published` event.
#[derive(Clone, Debug, Serialize)]
pub struct PassReport {
    pub pass_id: String,
    pub n_input_frames: usize,
    pub n_training_frames: usize,
    pub rejected_frames: Vec<(String, String)>,
    pub decisions: Vec<Decision>,
    pub timings: Vec<StageTiming>,
    /// Files written into the staging folder, relative to it.
    pub files: Vec<PathBuf>,
    pub metrics: RunMetrics,
    /// The checkpoint step training resumed from, if it did.
    pub resumed_from_step: Option<u64>,
    pub provenance: Provenance,
}

/// What made a version: the build, the machine, the backend that actually trained, and the
/// settings, as a hash anyone can recompute: the sha256 of `report/config.toml`, the canonical
/// TOML (sorted keys) of every setting that shapes the result.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Provenance {
    pub satd_version: String,
    /// `git rev-parse --short=12 HEAD` of the build (`-dirty` with uncommitted changes).
    pub git_commit: String,
    pub host: String,
    /// "cpu (N threads)" or "gpu: ADAPTER (TYPE)".
    pub backend: String,
    pub config_sha256: String,
    pub config_file: String,
}

/// Where the canonical settings are written inside a version.
pub const CONFIG_FILE: &str = "report/config.toml";

/// The canonical TOML of the settings that shape a version: `[preprocess]`, `[train]`, `[eval]`,
/// `[ephemeris]`, the reader's target keys and time tolerance, and `n_views`. Keys are sorted
/// (toml's tables are ordered maps), so the same settings always give the same text and hash.
pub fn canonical_config_toml(cfg: &PipelineConfig) -> String {
    let mut doc = toml::Table::new();
    let mut put = |key: &str, value: Result<toml::Value, toml::ser::Error>| {
        if let Ok(v) = value {
            doc.insert(key.to_string(), v);
        }
    };
    put("preprocess", toml::Value::try_from(&cfg.preprocess));
    put("train", toml::Value::try_from(&cfg.train));
    put("eval", toml::Value::try_from(&cfg.eval));
    put("ephemeris", toml::Value::try_from(&cfg.ephemeris));
    let mut reader = toml::Table::new();
    reader.insert(
        "target_keys".into(),
        toml::Value::Array(cfg.reader.target_keys.iter().map(|k| toml::Value::String(k.clone())).collect()),
    );
    reader.insert("time_disagreement_warn_s".into(), toml::Value::Float(cfg.reader.time_disagreement_warn_s));
    reader.insert("ser_byte_order".into(), toml::Value::String(format!("{:?}", cfg.reader.ser_byte_order)));
    doc.insert("reader".into(), toml::Value::Table(reader));
    doc.insert(
        "output".into(),
        toml::Value::Table(toml::Table::from_iter([("n_views".to_string(), toml::Value::Integer(cfg.n_views as i64))])),
    );
    toml::to_string(&doc).unwrap_or_default()
}

/// This machine's name: the kernel's, else /etc/hostname (the unit's ProcSubset=pid hides
/// /proc/sys), else "localhost".
pub fn host_name() -> String {
    ["/proc/sys/kernel/hostname", "/etc/hostname"]
        .iter()
        .find_map(|p| std::fs::read_to_string(p).ok().map(|s| s.trim().to_string()).filter(|s| !s.is_empty()))
        .unwrap_or_else(|| "localhost".to_string())
}

#[derive(Debug, thiserror::Error)]
pub enum PipelineError {
    #[error("{path}: {reason}")]
    Read { path: PathBuf, reason: String },
    #[error("preprocessing: {0}")]
    Preprocess(#[from] preprocess::PreprocessError),
    #[error("insufficient data: {0}")]
    Insufficient(String),
    #[error("writing {path}: {reason}")]
    Write { path: PathBuf, reason: String },
    #[error("training: {0}")]
    Train(train::TrainError),
    #[error("stopped on request after checkpointing")]
    Interrupted,
    #[error("ephemeris required but unusable: {0}")]
    Ephemeris(EphemerisError),
}

/// Known camera rotations by frame name, read from a `cameras.json` this pipeline wrote (entries
/// `name` + `rotation_body_to_camera`) or a simulated pass's `truth/truth.json` (`file_name` +
/// `rotation_body_to_camera`). Both use the same camera axes (x right, y down, z along the line of
/// sight), so either can start or fix a training run's poses.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct KnownCameras {
    pub by_name: HashMap<String, train::camera::Mat3>,
    /// Where they came from, for error messages.
    pub source: String,
}

#[derive(serde::Deserialize)]
struct KnownCamerasFile {
    frames: Vec<KnownCameraEntry>,
}

#[derive(serde::Deserialize)]
struct KnownCameraEntry {
    name: Option<String>,
    file_name: Option<String>,
    rotation_body_to_camera: train::camera::Mat3,
}

impl KnownCameras {
    /// Parses the JSON text of a cameras file; `source` names it in errors.
    pub fn from_json(text: &str, source: &str) -> Result<KnownCameras, PipelineError> {
        let bad = |reason: String| PipelineError::Read { path: PathBuf::from(source), reason };
        let file: KnownCamerasFile =
            serde_json::from_str(text).map_err(|e| bad(format!("not a cameras or truth file: {e}")))?;
        let mut by_name = HashMap::new();
        for (k, e) in file.frames.into_iter().enumerate() {
            let name = match (e.name, e.file_name) {
                (Some(n), _) => n,
                (None, Some(f)) => safe_frame_name(Path::new(&f), 0, false),
                (None, None) => return Err(bad(format!("frame entry {k} has neither `name` nor `file_name`"))),
            };
            if e.rotation_body_to_camera.iter().flatten().any(|v| !v.is_finite()) {
                return Err(bad(format!("frame {name}: rotation has a non-finite entry")));
            }
            by_name.insert(name, e.rotation_body_to_camera);
        }
        if by_name.is_empty() {
            return Err(bad("lists no frames".into()));
        }
        Ok(KnownCameras { by_name, source: source.to_string() })
    }

    /// The rotations of `names`, in order; an error names the first frame the file lacks.
    pub fn for_frames(&self, names: &[String]) -> Result<Vec<train::camera::Mat3>, PipelineError> {
        names
            .iter()
            .map(|n| {
                self.by_name.get(n).copied().ok_or_else(|| PipelineError::Read {
                    path: PathBuf::from(&self.source),
                    reason: format!("has no camera for frame {n}"),
                })
            })
            .collect()
    }
}

/// Reads the pass's frames from their files (frame `frame_in_file` of each). Each file is opened
/// once, however many of the pass's frames it holds, and only those frames are decoded: a SER
/// video of a whole night holds thousands, of which a pass keeps at most `preprocess.max_frames`.
pub fn load_frames(input: &PassInput, reader: &ReaderConfig) -> Result<Vec<Frame>, PipelineError> {
    let read_err = |path: &Path, reason: String| PipelineError::Read { path: path.to_path_buf(), reason };
    let list: Vec<(&Path, u32)> = input.frames.iter().map(|rec| (rec.path.as_path(), rec.frame_in_file)).collect();
    let mut seen = std::collections::HashSet::with_capacity(list.len());
    if let Some(&(path, idx)) = list.iter().find(|key| !seen.insert(**key)) {
        return Err(read_err(path, format!("frame {idx} is catalogued twice in this pass")));
    }
    let frames = ingest::read_listed_frames(&list, reader).map_err(|e| read_err(e.path(), e.reason()))?;
    frames
        .into_iter()
        .zip(&list)
        .map(|(frame, &(path, idx))| {
            frame.ok_or_else(|| read_err(path, format!("catalogued frame {idx} but the file no longer holds it")))
        })
        .collect()
}

/// At most `max` of `items` (a pass's frames in time order), evenly spaced from the first to the
/// last, so the pass's whole time span is kept; all of them when there are no more than `max`.
pub fn evenly_spaced<T>(items: Vec<T>, max: usize) -> Vec<T> {
    let n = items.len();
    if n <= max || max == 0 {
        return items;
    }
    let keep: std::collections::BTreeSet<usize> = if max == 1 {
        [0].into()
    } else {
        (0..max).map(|k| ((k * (n - 1)) as f64 / (max - 1) as f64).round() as usize).collect()
    };
    items.into_iter().enumerate().filter(|(i, _)| keep.contains(i)).map(|(_, t)| t).collect()
}

/// Tells the caller a stage starts; its `Control::Stop` becomes `PipelineError::Interrupted`.
fn announce(
    progress: &mut dyn FnMut(&Progress) -> Control,
    stage: &'static str,
    fraction: f64,
    message: String,
) -> Result<(), PipelineError> {
    match progress(&Progress { stage, fraction, message }) {
        Control::Continue => Ok(()),
        Control::Stop => Err(PipelineError::Interrupted),
    }
}

/// Runs the whole pass into `staging` (created if missing).
pub fn process_pass(
    cfg: &PipelineConfig,
    input: &PassInput,
    staging: &Path,
    progress: &mut dyn FnMut(&Progress) -> Control,
) -> Result<PassReport, PipelineError> {
    announce(progress, "read", 0.0, format!("{} frames", input.frames.len()))?;
    let t = Instant::now();
    let frames = load_frames(input, &cfg.reader)?;
    let names = frame_names(&input.frames);
    let read = StageTiming { stage: "read".into(), seconds: t.elapsed().as_secs_f64() };
    let mut report = process_frames(cfg, input.pass_id.as_str(), frames, &names, None, staging, progress)?;
    report.timings.insert(0, read);
    Ok(report)
}

/// Runs a pass already in memory (`satd train` reads files without a catalog): preprocess, train,
/// evaluate, write. `names` are file-name-safe frame names, one per frame. With the truth of a
/// simulated pass (frames named like its files), the report also scores against it.
pub fn process_frames(
    cfg: &PipelineConfig,
    pass_id: &str,
    frames: Vec<Frame>,
    names: &[String],
    truth: Option<&PassTruth>,
    staging: &Path,
    progress: &mut dyn FnMut(&Progress) -> Control,
) -> Result<PassReport, PipelineError> {
    let mut timings = Vec::new();
    let n_input_frames = frames.len();
    let input_paths: Vec<String> = frames.iter().map(|f| f.meta.path.display().to_string()).collect();
    announce(progress, "preprocess", 0.02, cfg.preprocess.chain.join(", "))?;
    let t = Instant::now();
    let chain = Chain::from_list(&cfg.preprocess.chain)?;
    let source_side = source_side(&frames);
    let pre = preprocess::run_pass(
        frames,
        &chain,
        &Calibration::default(),
        &cfg.preprocess,
        &crate::clock::SystemClock::new(),
    )?;
    timings.push(StageTiming { stage: "preprocess".into(), seconds: t.elapsed().as_secs_f64() });
    let names: Vec<String> =
        pre.frame_idx.iter().map(|&i| names.get(i).cloned().unwrap_or_else(|| format!("frame_{i:03}"))).collect();
    let rejected_frames: Vec<(String, String)> =
        pre.rejected.iter().map(|(i, why)| (input_paths.get(*i).cloned().unwrap_or_default(), why.clone())).collect();

    let mut train_input = training_input(&pre, source_side)?;
    let mut geometry = Vec::new();
    let pose_source = if let Some(known) = &cfg.known_cameras {
        train_input.pose_prior = Some(known.for_frames(&names)?);
        format!("cameras file {}", known.source)
    } else if let Some((views, source)) = ephemeris_views(&cfg.ephemeris, &pre.frames)? {
        train_input.pose_prior = Some(views.iter().map(|v| v.rotation_body_to_camera).collect());
        train_input.range_prior = Some(views.iter().map(|v| v.range_km).collect());
        geometry = views;
        source
    } else if cfg.train.searches_sweep() {
        "sweep search".to_string()
    } else {
        format!("{:?} start", cfg.train.pose_init).to_lowercase()
    };
    let checkpoint_path = cfg.checkpoint_dir.as_ref().map(|d| d.join(format!("{pass_id}.safetensors")));
    let resume = match &checkpoint_path {
        Some(p) => load_checkpoint(p, &cfg.train),
        None => None,
    };
    let resumed_from = resume.as_ref().map(|m| m.optim.step);

    let t = Instant::now();
    let mut stop_requested = false;
    let mut checkpoint_error = None;
    let outcome = train::train(
        &train_input,
        &cfg.train,
        resume,
        &mut |p: &train::Progress| {
            if let (Some(model), Some(path)) = (p.checkpoint, &checkpoint_path) {
                if let Err(e) = save_checkpoint(path, model) {
                    checkpoint_error = Some(e);
                }
            }
            let (stage, fraction, message) = training_progress(&cfg.train, p);
            match progress(&Progress { stage, fraction, message }) {
                Control::Continue => train::Control::Continue,
                Control::Stop => {
                    stop_requested = true;
                    train::Control::Stop
                }
            }
        },
        &crate::clock::SystemClock::new(),
    )
    .map_err(|e| match e {
        train::TrainError::InsufficientData(why) => PipelineError::Insufficient(why),
        other => PipelineError::Train(other),
    })?;
    timings.push(StageTiming { stage: "train".into(), seconds: t.elapsed().as_secs_f64() });
    if let Some(e) = checkpoint_error {
        return Err(e);
    }
    if stop_requested {
        // Stopped during the pose search the model has taken no step: a checkpoint of it would
        // make the next attempt resume without searching, so the next attempt searches again.
        if let Some(path) = checkpoint_path.as_ref().filter(|_| outcome.model.optim.step > 0) {
            save_checkpoint(path, &outcome.model)?;
        }
        return Err(PipelineError::Interrupted);
    }

    announce(progress, "evaluate", 0.9, format!("{} held-out frames", train_input.heldout.len()))?;
    let t = Instant::now();
    let mut model = outcome.model.clone();
    let (mut heldout, renders) = evaluate_heldout(&mut model, &pre.frames, &names, &cfg.eval);
    let truth_score = truth.map(|truth| {
        // Truth frames are matched by file name, so any subset or order of frames scores right.
        let source_idx: Vec<usize> = names
            .iter()
            .map(|n| {
                truth.frames.iter().position(|t| t.frame.file_name.trim_end_matches(".fits") == n).unwrap_or(usize::MAX)
            })
            .collect();
        crate::truth::score(&model, &pre.frames, &source_idx, &renders, truth)
    });
    if let Some(score) = &truth_score {
        for h in &mut heldout {
            h.vs_truth = score.heldout.iter().find(|(i, _)| *i == h.frame_idx).map(|(_, m)| *m);
        }
    }
    timings.push(StageTiming { stage: "evaluate".into(), seconds: t.elapsed().as_secs_f64() });

    announce(progress, "write", 0.95, staging.display().to_string())?;
    let t = Instant::now();
    let mut metrics = run_metrics(pass_id, &outcome, heldout, pre.frames.len());
    metrics.pose_source = pose_source;
    metrics.geometry = geometry;
    if let Some(score) = &truth_score {
        metrics.rotation_error_deg = score.rotation_error_mean_deg;
        metrics.depth_error_rel = score.depth_error_rel;
    }
    let mut model_metadata = HashMap::new();
    model_metadata.insert("pass_id".to_string(), pass_id.to_string());
    model_metadata.insert("satd_version".to_string(), env!("CARGO_PKG_VERSION").to_string());
    // What a later frame must go through to be scored against this model (`satd eval`).
    if let Ok(record) = serde_json::to_string(&pre.record) {
        model_metadata.insert(PREPROCESSING_METADATA_KEY.to_string(), record);
    }
    if let Some(step) = resumed_from {
        model_metadata.insert("resumed_from_step".to_string(), step.to_string());
    }
    let files = outputs::write_version(
        staging,
        &VersionInputs {
            frames: &pre.frames,
            names: &names,
            model: &model,
            curve: &outcome.curve,
            metrics: &metrics,
            model_metadata,
            n_views: cfg.n_views,
        },
    )
    .map_err(|e| PipelineError::Write { path: staging.to_path_buf(), reason: e.to_string() })?;
    let mut files = files;
    let config_text = canonical_config_toml(cfg);
    files.push(
        outputs::write_bytes(staging, CONFIG_FILE, config_text.as_bytes())
            .map_err(|e| PipelineError::Write { path: staging.to_path_buf(), reason: e.to_string() })?,
    );
    let provenance = Provenance {
        satd_version: env!("CARGO_PKG_VERSION").to_string(),
        git_commit: env!("SATD_GIT_COMMIT").to_string(),
        host: host_name(),
        backend: outcome.backend.clone(),
        config_sha256: outputs::sha256_hex(config_text.as_bytes()),
        config_file: CONFIG_FILE.to_string(),
    };
    timings.push(StageTiming { stage: "write".into(), seconds: t.elapsed().as_secs_f64() });
    if let Some(path) = &checkpoint_path {
        // The version's model.safetensors supersedes the working checkpoint.
        let _ = std::fs::remove_file(path);
    }
    Ok(PassReport {
        pass_id: pass_id.to_string(),
        n_input_frames,
        n_training_frames: pre.frames.len() - train_input.heldout.len(),
        rejected_frames,
        decisions: pre.decisions,
        timings,
        files,
        metrics,
        resumed_from_step: resumed_from,
        provenance,
    })
}

/// File-name-safe short names of a pass's catalogued frames: each file stem, plus the frame index
/// for multi-frame files, made unique and bounded by [`distinct_frame_names`].
pub fn frame_names(recs: &[FrameRecord]) -> Vec<String> {
    distinct_frame_names(recs.iter().map(|rec| {
        let multi = rec.frame_in_file > 0 || rec.format.as_deref() == Some("ser");
        (rec.path.as_path(), rec.frame_in_file, multi)
    }))
}

/// The longest frame name an output file is given: with a prefix and an extension it stays far
/// below the 255-byte limit of a file name.
pub const MAX_FRAME_NAME_LEN: usize = 96;

/// Names for the frames (path, frame in file, whether the file holds several), as
/// [`safe_frame_name`] gives them, except that a name longer than [`MAX_FRAME_NAME_LEN`] is cut
/// and one that two frames share (same file name in two folders) gets a suffix: `_` and 8 hex
/// digits of the SHA-256 of the frame's full path and index, so names stay stable between runs
/// and versions.
pub fn distinct_frame_names<'p>(frames: impl Iterator<Item = (&'p Path, u32, bool)>) -> Vec<String> {
    use sha2::Digest;
    let frames: Vec<(&Path, u32, bool)> = frames.collect();
    let tag = |path: &Path, idx: u32| {
        let mut h = sha2::Sha256::new();
        h.update(path.as_os_str().as_encoded_bytes());
        h.update(idx.to_le_bytes());
        h.finalize().iter().take(4).map(|b| format!("{b:02x}")).collect::<String>()
    };
    let plain: Vec<String> = frames.iter().map(|&(p, i, multi)| safe_frame_name(p, i, multi)).collect();
    let mut count: std::collections::HashMap<&str, usize> = std::collections::HashMap::new();
    for n in &plain {
        *count.entry(n.as_str()).or_default() += 1;
    }
    plain
        .iter()
        .zip(&frames)
        .map(|(name, &(path, idx, _))| {
            if count[name.as_str()] == 1 && name.len() <= MAX_FRAME_NAME_LEN {
                return name.clone();
            }
            // safe_frame_name gives ASCII only, so cutting at a byte is cutting at a character.
            let keep = name.len().min(MAX_FRAME_NAME_LEN - 9);
            format!("{}_{}", &name[..keep], tag(path, idx))
        })
        .collect()
}

/// The file stem (without `.fits` of `.fits.gz`/`.fits.fz`) with anything but `[A-Za-z0-9_-]`
/// replaced, plus `_NNNN` for a frame of a multi-frame file: safe as an output file name.
pub fn safe_frame_name(path: &Path, frame_in_file: u32, multi_frame_file: bool) -> String {
    let stem = path.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_else(|| "frame".into());
    let stem = stem.trim_end_matches(".fits");
    let safe: String =
        stem.chars().map(|c| if c.is_ascii_alphanumeric() || c == '-' || c == '_' { c } else { '_' }).collect();
    if multi_frame_file {
        format!("{safe}_{frame_in_file:04}")
    } else {
        safe
    }
}

/// Every frame's geometry from the orbit, when the settings and the frames allow it, with a
/// description of where the orbit came from. `Auto` falls back to `None` (logging why) where the
/// pass has no TLE, site or times; `Required` turns any failure into an error.
pub fn ephemeris_views(
    settings: &EphemerisSettings,
    frames: &[Frame],
) -> Result<Option<(Vec<ViewGeometry>, String)>, PipelineError> {
    if settings.start == EphemerisStart::Off {
        return Ok(None);
    }
    let catalog = match &settings.tle_catalog {
        Some(path) => Some(std::fs::read_to_string(path).map_err(|e| PipelineError::Read {
            path: path.clone(),
            reason: format!("cannot read the TLE catalog: {e}"),
        })?),
        None => None,
    };
    let metas: Vec<_> = frames.iter().map(|f| f.meta.clone()).collect();
    match ephemeris::pass_ephemeris(&metas, catalog.as_deref(), &settings.geometry()) {
        Ok(e) => {
            tracing::info!(
                source = e.tle_source,
                aspect_sweep_deg = e.aspect_sweep_deg,
                "cameras start from the ephemeris"
            );
            let source = format!(
                "ephemeris ({}, NORAD {}, aspect sweep {:.1}°)",
                e.tle_source, e.tle.norad_id, e.aspect_sweep_deg
            );
            Ok(Some((e.views, source)))
        }
        Err(e) if settings.start == EphemerisStart::Required => Err(PipelineError::Ephemeris(e)),
        Err(e @ (EphemerisError::NoTle | EphemerisError::NoSite | EphemerisError::NoTime { .. })) => {
            tracing::debug!(reason = %e, "no ephemeris for this pass");
            Ok(None)
        }
        Err(e) => {
            tracing::warn!(reason = %e, "ephemeris unusable; cameras start without it");
            Ok(None)
        }
    }
}

/// The longer side of the frames as read, the extent a header's field of view describes.
pub fn source_side(frames: &[Frame]) -> usize {
    frames.iter().map(|f| f.width.max(f.height)).max().unwrap_or(0)
}

/// The trainer's input from a preprocessed pass: one in eight held out, times from the headers,
/// the field of view that of the crop (`source_side`: the longer side of the frames as read).
pub fn training_input(pre: &preprocess::PreprocessedPass, source_side: usize) -> Result<TrainInput, PipelineError> {
    let frames = &pre.frames;
    if frames.len() < 2 {
        return Err(PipelineError::Insufficient(format!(
            "{} usable frame(s) after preprocessing; at least 2 are needed",
            frames.len()
        )));
    }
    let t0 = frames.iter().filter_map(|f| f.meta.time).min();
    let times = frames
        .iter()
        .enumerate()
        .map(|(i, f)| match (f.meta.time, t0) {
            (Some(t), Some(t0)) => t.seconds_since(t0),
            _ => i as f64,
        })
        .collect();
    Ok(TrainInput {
        heldout: train::heldout_one_in_eight(frames.len()),
        times,
        fov_deg: train::crop_fov_deg(frames.iter().find_map(|f| f.meta.fov_deg), pre.record.window, source_side),
        pose_prior: None,
        range_prior: None,
        frames: frames.to_vec(),
    })
}

/// Fits every held-out frame's camera with the field frozen and stores the fitted cameras in the
/// model (so views and cameras.json show them); returns the per-frame metrics.
pub fn evaluate_heldout(
    model: &mut Model,
    frames: &[Frame],
    names: &[String],
    cfg: &EvalConfig,
) -> (Vec<HeldoutResult>, Vec<(usize, Vec<f32>)>) {
    let mut results = Vec::new();
    let mut renders = Vec::new();
    for &i in &model.heldout.clone() {
        let init = eval::init_heldout_camera(model, i);
        let fit = eval::fit_heldout(model, &frames[i], init, cfg);
        model.cameras.set_camera(i, &fit.camera);
        if let Some(a) = model.appearance.get_mut(i) {
            *a = fit.appearance;
        }
        results.push(HeldoutResult {
            frame_idx: i,
            name: names.get(i).cloned().unwrap_or_default(),
            vs_frame: fit.metrics,
            vs_truth: None,
        });
        renders.push((i, fit.render));
    }
    (results, renders)
}

fn mean(values: impl Iterator<Item = f64>) -> Option<f64> {
    let v: Vec<f64> = values.filter(|x| x.is_finite()).collect();
    (!v.is_empty()).then(|| v.iter().sum::<f64>() / v.len() as f64)
}

/// The pipeline's view of one training report: the stage ("search" for a pose-search trial,
/// "train" for the real run), the pass fraction and a line for the operator. Training spans
/// 0.05–0.90 of the pass, and its share is the larger of the steps taken and the time budget
/// spent: the search takes no step of the real run, and early stopping can end it at any step, so
/// neither alone says how much is left, while both only ever grow.
fn training_progress(cfg: &TrainConfig, p: &train::Progress) -> (&'static str, f64, String) {
    let budget =
        if cfg.time_budget_s.is_finite() && cfg.time_budget_s > 0.0 { p.wall_s / cfg.time_budget_s } else { 0.0 };
    let steps = match p.search {
        Some(_) => 0.0,
        None => p.step as f64 / p.max_steps.max(1) as f64,
    };
    let fraction = 0.05 + 0.85 * steps.max(budget).clamp(0.0, 1.0);
    match p.search {
        Some(s) => {
            let [x, y, _] = s.start_deg;
            let (angle, axis) = (x.hypot(y), y.atan2(x).to_degrees());
            let start = if angle > 0.0 { format!("{angle:.0}° about {axis:.0}°") } else { "no sweep".to_string() };
            let message = format!(
                "pose search trial {}/{} (round {}, {start}) step {}/{}",
                s.trial + 1,
                s.planned,
                s.round,
                p.step,
                p.max_steps
            );
            ("search", fraction, message)
        }
        None => {
            let message = match p.val_psnr {
                Some(v) => format!("step {} loss {:.3e} val {:.2} dB", p.step, p.loss, v),
                None => format!("step {} loss {:.3e}", p.step, p.loss),
            };
            ("train", fraction, message)
        }
    }
}

/// The report's metrics from a training outcome and held-out results.
pub fn run_metrics(pass_id: &str, outcome: &TrainOutcome, heldout: Vec<HeldoutResult>, n_frames: usize) -> RunMetrics {
    RunMetrics {
        pass_id: pass_id.to_string(),
        n_frames,
        mean_heldout_psnr: mean(heldout.iter().map(|h| h.vs_frame.psnr)),
        mean_heldout_ssim: mean(heldout.iter().map(|h| h.vs_frame.ssim)),
        mean_heldout_psnr_vs_truth: mean(heldout.iter().filter_map(|h| h.vs_truth.map(|m| m.psnr))),
        mean_heldout_ssim_vs_truth: mean(heldout.iter().filter_map(|h| h.vs_truth.map(|m| m.ssim))),
        mean_heldout_psnr_mask_vs_truth: mean(heldout.iter().filter_map(|h| h.vs_truth.and_then(|m| m.psnr_mask))),
        heldout,
        rotation_error_deg: None,
        depth_error_rel: None,
        train_steps: outcome.curve.last().map_or(0, |p| p.step),
        train_wall_s: outcome.wall_s,
        stop_reason: outcome.stop_reason,
        rollbacks: outcome.rollbacks,
        mean_samples_per_ray: outcome.mean_samples_per_ray,
        final_val_psnr_pass_peak: outcome.curve.iter().rev().find_map(|p| p.val_psnr),
        metric_convention: eval::METRIC_CONVENTION,
        pose_source: String::new(),
        geometry: Vec::new(),
        pose_search: outcome.search.clone(),
        pose_search_axis: outcome.search_axis,
    }
}

/// A checkpoint to resume from, if one exists, parses, and was made with the same training
/// settings; anything else starts afresh (and says why in the log).
fn load_checkpoint(path: &Path, train_cfg: &TrainConfig) -> Option<Model> {
    let bytes = std::fs::read(path).ok()?;
    match Model::from_checkpoint_bytes(&bytes) {
        Ok((model, _)) if model.config == *train_cfg => {
            tracing::info!(checkpoint = %path.display(), step = model.optim.step, "resuming from checkpoint");
            Some(model)
        }
        Ok(_) => {
            tracing::warn!(checkpoint = %path.display(), "checkpoint was made with other training settings; starting afresh");
            None
        }
        Err(e) => {
            tracing::warn!(checkpoint = %path.display(), error = %e, "unreadable checkpoint; starting afresh");
            None
        }
    }
}

fn save_checkpoint(path: &Path, model: &Model) -> Result<(), PipelineError> {
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir)
            .map_err(|e| PipelineError::Write { path: dir.to_path_buf(), reason: e.to_string() })?;
    }
    let bytes = model.to_safetensors_bytes(&HashMap::new());
    crate::durable::write_bytes_atomically(path, &bytes)
        .map_err(|e| PipelineError::Write { path: path.to_path_buf(), reason: e.to_string() })
}

#[cfg(test)]
mod frame_name_tests {
    use super::*;

    #[test]
    fn names_are_unique_bounded_and_stable() {
        let long = format!("/drop/{}.fits", "x".repeat(245));
        let paths = [
            PathBuf::from("/drop/a/frame_000.fits"),
            PathBuf::from("/drop/b/frame_000.fits"),
            PathBuf::from("/drop/b/frame_001.fits.gz"),
            PathBuf::from(&long),
        ];
        let names = distinct_frame_names(paths.iter().map(|p| (p.as_path(), 0, false)));
        assert_eq!(names[2], "frame_001");
        assert_ne!(names[0], names[1]);
        for n in &names[..2] {
            assert!(n.starts_with("frame_000_") && n.len() == "frame_000_".len() + 8, "{n}");
        }
        assert_eq!(names[3].len(), MAX_FRAME_NAME_LEN, "{}", names[3]);
        assert!(names[3].starts_with("xxxx"));
        // The same frames give the same names in every run.
        assert_eq!(names, distinct_frame_names(paths.iter().map(|p| (p.as_path(), 0, false))));
        // Frames of one multi-frame file are told apart by their index, without a tag.
        let ser = Path::new("/drop/video.ser");
        assert_eq!(distinct_frame_names([(ser, 0, true), (ser, 1, true)].into_iter()), ["video_0000", "video_0001"]);
    }
}

#[cfg(test)]
mod tests {
    use super::evenly_spaced;

    #[test]
    fn evenly_spaced_keeps_the_ends_and_spreads_the_rest() {
        let v: Vec<usize> = (0..10).collect();
        assert_eq!(evenly_spaced(v.clone(), 20), v);
        assert_eq!(evenly_spaced(v.clone(), 10), v);
        assert_eq!(evenly_spaced(v.clone(), 4), [0, 3, 6, 9]);
        assert_eq!(evenly_spaced(v.clone(), 2), [0, 9]);
        assert_eq!(evenly_spaced(v, 1), [0]);
        let long: Vec<usize> = (0..10_000).collect();
        let kept = evenly_spaced(long, 128);
        assert_eq!((kept.len(), kept[0], kept[127]), (128, 0, 9_999));
        assert!(kept.windows(2).all(|w| (78..=80).contains(&(w[1] - w[0]))), "{kept:?}");
    }
}
