//! satd: telescope frames of a satellite pass in; a radiance model, novel views and depth maps out.
//!
//! The modules below are listed in pipeline order, then the shared foundations, then the glue.
//! The pure core (`group`, `preprocess`, `train`, `render`, `metrics`, `mesh`) never touches the
//! filesystem, threads beyond rayon, or the system clock (it is handed a `clock::Clock`); IO lives
//! in `ingest`, `catalog`, `outputs`, `publish`, `durable` and `daemon`, with `commands` as the
//! glue of the command line.

// The pipeline, in the order a frame meets it.
/// The SQLite catalog of frames, passes, jobs and rejected files.
pub mod catalog;
/// The daemon: watching drop folders, settling files, scheduling jobs, systemd, logging.
pub mod daemon;
/// Frames into passes: by target, by time, with safe pass ids.
pub mod group;
/// Frame readers (FITS, SER, raw + sidecar, 16-bit PNG/TIFF), header metadata, format writers.
pub mod ingest;
/// The trained field as a triangle surface and point cloud (PLY, glTF binary).
pub mod mesh;
/// The files of a version folder: frames, model, cameras, views, depth, report.
pub mod outputs;
/// One pass from catalogued frames to a complete version folder in staging.
pub mod pipeline;
/// Calibration, crop + center + resize, the paper's transforms, denoise and blur.
pub mod preprocess;
/// Atomic publication of version folders into the output tree.
pub mod publish;
/// NeRF-- training: cameras, fields, compositing, optimisers, checkpoints.
pub mod train;

// Foundations the stages share.
/// The clocks the pure stages are handed (the system's, or a test's).
pub mod clock;
/// Configuration: the TOML file, its validation, and the per-stage settings.
pub mod config;
/// Durable writes (temporary, fsync, rename) and the crash points of the crash-consistency tests.
pub mod durable;
/// Orbit geometry of a pass: TLE + site + time → per-frame line of sight, sun, camera rotation.
pub mod ephemeris;
/// The in-memory frame: f32 pixels, validity mask, parsed metadata.
pub mod frame;
/// Image quality metrics: PSNR and SSIM (checked against scikit-image).
pub mod metrics;
/// Raster line charts and sheets for reports, with a built-in font.
pub mod plot;
/// Calendar and time-scale arithmetic for header timestamps.
pub mod time;

// Measuring the pipeline.
/// Benchmarks: time against error, the paper's preprocessing study, the numerical stress suite.
pub mod bench;
/// The pass simulator: a procedural satellite seen by a telescope and a real sensor, with truth.
pub mod sim;
/// Scoring a model against a simulated pass's ground truth.
pub mod truth;

// The command line.
/// Subcommand glue between the command line and the stages.
pub mod commands;

/// Rendering lives beside the trainer it shares kernels with; this is its public path.
pub use train::render;
