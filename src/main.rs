//! The satd command line: parses the subcommands and their arguments and hands each subcommand to
//! `satd::commands`. Exit codes: 0 done, 1 failed, 2 usage or configuration error, 3 bad input data.

use std::path::PathBuf;
use std::process::ExitCode;

use clap::{Args, Parser, Subcommand};

use satd::commands::{self, Failure, Globals};

/// `satd --version`: the release, the commit it was built from, and what is compiled in.
const LONG_VERSION: &str = concat!(
    env!("CARGO_PKG_VERSION"),
    " (commit ",
    env!("SATD_GIT_COMMIT"),
    "; backends: cpu, gpu via wgpu/Vulkan; readers: FITS (cfitsio, Rice/gzip), SER, raw + sidecar, 16-bit PNG/TIFF)"
);

#[derive(Parser, Debug)]
#[command(
    name = "satd",
    version = LONG_VERSION,
    about = "Telescope frames of satellite passes in; radiance models, novel views and depth maps out"
)]
struct Cli {
    /// Configuration file [default: $SATD_CONFIG, then /etc/satd/satd.toml, then config/satd.toml].
    #[arg(long, global = true, value_name = "F")]
    config: Option<PathBuf>,
    /// Overrides paths.state_dir (catalog, quarantine, staging).
    #[arg(long, global = true, value_name = "DIR")]
    state_dir: Option<PathBuf>,
    /// Overrides paths.output_dir (the published tree).
    #[arg(long, global = true, value_name = "DIR")]
    output_dir: Option<PathBuf>,
    /// Replaces the configured drop directories (repeatable).
    #[arg(long = "drop-dir", global = true, value_name = "DIR")]
    drop_dirs: Vec<PathBuf>,
    /// Overrides one configuration value, e.g. --set group.max_gap_s=120 (repeatable).
    #[arg(long = "set", global = true, value_name = "SECTION.KEY=VALUE")]
    overrides: Vec<String>,
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// The daemon: watch, ingest, group, process, publish.
    Run,
    /// One-shot ingest of files or folders into the catalog, then grouping.
    Ingest {
        /// Frame files (FITS, .fits.gz/.fz, SER, raw + TOML sidecar, 16-bit PNG/TIFF) or folders,
        /// walked recursively.
        #[arg(required = true)]
        paths: Vec<PathBuf>,
    },
    /// Passes, jobs and rejected files in the catalog.
    Status {
        /// Print JSON ({"schema", "passes", "rejected", "jobs"}) instead of the text summary.
        #[arg(long)]
        json: bool,
    },
    /// Process one pass now, in the foreground.
    Reprocess {
        /// The pass, as `satd status` names it: <target>-<YYYYMMDDTHHMMSSZ>.
        pass_id: String,
        /// Process even when inputs and configuration are unchanged since the last version.
        #[arg(long)]
        force: bool,
    },
    /// Check a configuration file and exit.
    Validate,
    /// Metadata and pixel statistics of frame files; exit 3 on bad input.
    Inspect {
        /// Frame files to read.
        #[arg(required = true)]
        files: Vec<PathBuf>,
        /// Print one JSON report per file instead of text.
        #[arg(long)]
        json: bool,
    },
    /// Write a simulated pass (frames + truth/).
    Simulate(SimulateArgs),
    /// Run a preprocessing chain over frames, writing float32 FITS and 16-bit PNG previews.
    Preprocess {
        /// Chain steps, e.g. "calibrate,crop_center_resize(size=512),denoise,gaussian_blur(sigma=1.5)".
        #[arg(long)]
        chain: Option<String>,
        /// Frame files to preprocess.
        #[arg(required = true)]
        files: Vec<PathBuf>,
        /// Folder to write the preprocessed frames, `decisions.json` and the contact sheet into.
        #[arg(long, value_name = "DIR")]
        out: PathBuf,
        /// Output size of crop_center_resize (overrides the chain's and the config's).
        #[arg(long)]
        size: Option<usize>,
        /// Master bias frame for `calibrate` (subtracted).
        #[arg(long, value_name = "FILE")]
        bias: Option<PathBuf>,
        /// Master dark frame for `calibrate` (scaled by EXPTIME, subtracted).
        #[arg(long, value_name = "FILE")]
        dark: Option<PathBuf>,
        /// Master flat frame for `calibrate` (normalised to its median, divided).
        #[arg(long, value_name = "FILE")]
        flat: Option<PathBuf>,
    },
    /// Train one pass from files, without the catalog; same outputs as a publish.
    Train {
        /// The pass's frame files, in any order (they are sorted by time).
        #[arg(required = true)]
        frames: Vec<PathBuf>,
        /// Folder for the version (built beside it and renamed into place; must not exist or be
        /// empty).
        #[arg(long, value_name = "DIR")]
        out: PathBuf,
        /// Known cameras (a `cameras.json` from an earlier run, or a simulated pass's
        /// `truth/truth.json`): training starts from these rotations; with `train.poses = "fixed"`
        /// it keeps them.
        #[arg(long)]
        cameras: Option<PathBuf>,
    },
    /// Fit held-out frames' poses with the field frozen; write renders, targets and metrics.
    /// Raw frames (as they landed) go through the model's recorded preprocessing first.
    Eval {
        /// A model.safetensors of a published version or `satd train` output.
        model: PathBuf,
        /// Frames to score: raw frames as they landed, or preprocessed PNGs of the model's size.
        #[arg(required = true)]
        files: Vec<PathBuf>,
        /// Folder for each frame's render, target and `metrics.json` (created if missing).
        #[arg(long, value_name = "DIR")]
        out: PathBuf,
        /// An object mask per frame file (0/1 image in that frame's source pixels, same order):
        /// adds the in-mask PSNR and SSIM.
        #[arg(long = "mask")]
        masks: Vec<PathBuf>,
        /// auto: preprocessed when the file is a `satd preprocess` FITS or a version's
        /// frames/*.png, raw otherwise; raw or preprocessed force one.
        #[arg(long, value_enum, default_value = "auto")]
        input: commands::eval::EvalInput,
    },
    /// Render novel views, depth maps (EXR, FITS, PNG) and the mesh (PLY, GLB, box units) from a model.
    Render {
        /// A model.safetensors of a published version or `satd train` output.
        model: PathBuf,
        /// Folder to write views/, depth/ and mesh/ into (created if missing).
        #[arg(long, value_name = "DIR")]
        out: PathBuf,
        /// Which cameras: `pass[:N[:EXTEND]]` (default `pass:48:0.25`), N views on a smooth path
        /// through the learned poses running EXTEND (a fraction of the pass) beyond each end; or
        /// `frames`, every frame's learned camera.
        #[arg(long, value_name = "SPEC")]
        trajectory: Option<String>,
    },
    /// Simulate a pass and process it end to end.
    Demo {
        /// Folder for the demo's drop/, state/ and output/ [default: ./satd-demo].
        #[arg(long, value_name = "DIR")]
        out: Option<PathBuf>,
    },
    /// Run time against error: train configurations and write CSV + plots.
    Bench {
        /// The short list (config/bench-quick.toml): under 3 minutes on 2 cores.
        #[arg(long)]
        quick: bool,
        /// Folder for the CSV, markdown and PNG charts [default: ./bench-results, ./bench-stress
        /// with --stress].
        #[arg(long, value_name = "DIR")]
        out: Option<PathBuf>,
        /// A configuration list of your own instead of the built-in one.
        #[arg(long, value_name = "FILE")]
        configs: Option<PathBuf>,
        /// A folder of frames to benchmark on besides the simulated presets (repeatable); its
        /// `truth/` is used when present.
        #[arg(long, value_name = "DIR")]
        frames: Vec<PathBuf>,
        /// Run the numerical stress suite, long cases included, instead of the configurations.
        #[arg(long)]
        stress: bool,
        /// Simulated presets instead of the list's, comma-separated (e.g. "reference").
        #[arg(long, value_delimiter = ',', value_name = "LIST")]
        presets: Vec<String>,
    },
    /// The paper's preprocessing study on simulated or given passes.
    Study {
        /// reference | wide | dim | overhead | tiny | glint | glint-wide
        #[arg(long)]
        preset: Option<String>,
        /// Folder for the study's CSV, markdown and charts [default: ./study-results].
        #[arg(long, value_name = "DIR")]
        out: Option<PathBuf>,
        /// A folder of frames to study besides (or instead of) the preset (repeatable).
        #[arg(long, value_name = "DIR")]
        frames: Vec<PathBuf>,
    },
    /// Preprocess + train one catalogued pass into its staging folder (what a Slurm job runs);
    /// the daemon publishes it. Exit 0 ready, 3 insufficient data, 1 failed or stopped.
    TrainPass {
        /// The catalogued pass to train, as `satd status` names it.
        #[arg(long)]
        pass: String,
        /// The `.staging-*` folder inside the pass's output folder to fill [default: a new one].
        #[arg(long, value_name = "DIR")]
        staging: Option<PathBuf>,
        /// The daemon's job spec (pass and frames as catalogued at submission) instead of the
        /// catalog.
        #[arg(long, value_name = "FILE")]
        spec: Option<PathBuf>,
    },
    /// Stop a pass's queued or running job (scancel for a Slurm job); it is not retried.
    Cancel {
        /// The pass, as `satd status` names it: <target>-<YYYYMMDDTHHMMSSZ>.
        pass_id: String,
    },
}

#[derive(Args, Debug)]
struct SimulateArgs {
    /// reference | wide | dim | overhead | tiny | glint | glint-wide
    #[arg(long)]
    preset: String,
    /// Folder for the frames and truth/ (created if missing).
    #[arg(long, value_name = "DIR")]
    out: PathBuf,
    /// Seed of the noise, drift and hot pixels: the same seed gives the same files.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// fits | ser | raw
    #[arg(long, default_value = "fits")]
    format: String,
    /// Target name written into the headers (OBJECT); the default is the preset's.
    #[arg(long)]
    target: Option<String>,
}

fn main() -> ExitCode {
    // Mesa's Vulkan device-select layer complains on stderr ("XDG_RUNTIME_DIR is invalid") on
    // headless machines whenever the GPU backend probes for an adapter; the layer adds nothing
    // for a daemon, so it is switched off unless the operator set it. This runs before any thread
    // exists, so changing the environment is sound.
    if std::env::var_os("NODEVICE_SELECT").is_none() {
        std::env::set_var("NODEVICE_SELECT", "1");
    }
    let cli = Cli::parse();
    let globals = Globals {
        config: cli.config,
        state_dir: cli.state_dir,
        output_dir: cli.output_dir,
        drop_dirs: cli.drop_dirs,
        overrides: cli.overrides,
    };
    let result = match cli.command {
        Command::Validate => commands::validate::run(&globals),
        Command::Inspect { files, json } => commands::inspect::run(&globals, &files, json),
        Command::Simulate(a) => commands::simulate::run(&a.preset, &a.out, a.seed, &a.format, a.target.as_deref()),
        Command::Ingest { paths } => commands::ingest::run(&globals, &paths),
        Command::Status { json } => commands::status::run(&globals, json),
        Command::Demo { out } => commands::demo::run(&globals, out.as_deref()),
        Command::Preprocess { chain, files, out, size, bias, dark, flat } => {
            let args = commands::preprocess::PreprocessArgs { chain, files, out, size, bias, dark, flat };
            commands::load_config(&globals)
                .and_then(|c| commands::preprocess::run_with(args, c.preprocess).map_err(Failure::from))
        }
        Command::Run => commands::run::run(&globals),
        Command::Reprocess { pass_id, force } => commands::reprocess::run(&globals, &pass_id, force),
        Command::Train { frames, out, cameras } => commands::train::run(&globals, &frames, &out, cameras.as_deref()),
        Command::Eval { model, files, out, masks, input } => {
            commands::eval::run(&globals, &model, &files, &masks, input, &out)
        }
        Command::Render { model, out, trajectory } => commands::render::run(&model, &out, trajectory.as_deref()),
        Command::Bench { quick, out, configs, frames, stress, presets } => commands::bench::run_with(
            &globals,
            &commands::bench::BenchArgs { quick, out, configs, frames, stress, presets },
        ),
        Command::Study { preset, out, frames } => commands::study::run_with(&globals, preset, &frames, out),
        Command::TrainPass { pass, staging, spec } => {
            commands::train_pass::run(&globals, &pass, staging.as_deref(), spec.as_deref())
        }
        Command::Cancel { pass_id } => commands::cancel::run(&globals, &pass_id),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(failure) => {
            if !failure.already_reported {
                eprintln!("satd: {:#}", failure.error);
            }
            ExitCode::from(failure.code)
        }
    }
}

#[cfg(test)]
mod tests {
    use clap::CommandFactory;

    use super::Cli;

    /// Every argument of every subcommand says what it is in `--help`.
    #[test]
    fn every_argument_has_help_text() {
        let cli = Cli::command();
        let mut missing = Vec::new();
        for sub in cli.get_subcommands() {
            if sub.get_about().is_none() {
                missing.push(format!("{} (the subcommand)", sub.get_name()));
            }
            for arg in sub.get_arguments() {
                let id = arg.get_id().as_str();
                if id != "help" && id != "version" && arg.get_help().is_none() && arg.get_long_help().is_none() {
                    missing.push(format!("{} {id}", sub.get_name()));
                }
            }
        }
        assert!(missing.is_empty(), "arguments without help text: {missing:?}");
    }
}
