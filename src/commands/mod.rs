//! Subcommand implementations: the glue between the command line and the library stages.
//!
//! Each submodule turns parsed arguments into calls on the pure stages and the IO edges, and maps
//! their errors to the exit codes (0 done, 1 failed, 2 usage or configuration, 3 bad input data)
//! through `Failure`. They may use `anyhow`; the stages may not. Nothing here holds pipeline logic
//! of its own.

use std::path::PathBuf;

use crate::config::{Config, Override};

pub mod bench;
pub mod cancel;
pub mod demo;
pub mod eval;
pub mod ingest;
pub mod inspect;
pub mod preprocess;
pub mod progress;
pub mod render;
pub mod reprocess;
pub mod run;
pub mod simulate;
pub mod status;
pub mod study;
pub mod train;
pub mod train_pass;
pub mod validate;

/// Exit codes of the command-line contract.
pub mod exit {
    pub const FAILED: u8 = 1;
    pub const USAGE: u8 = 2;
    pub const BAD_INPUT: u8 = 3;
}

/// Flags every subcommand accepts.
#[derive(Clone, Debug, Default)]
pub struct Globals {
    pub config: Option<PathBuf>,
    pub state_dir: Option<PathBuf>,
    pub output_dir: Option<PathBuf>,
    pub drop_dirs: Vec<PathBuf>,
    pub overrides: Vec<String>,
}

/// A failed command: the exit code and what to tell the operator.
#[derive(Debug)]
pub struct Failure {
    pub code: u8,
    pub error: anyhow::Error,
    /// The command already printed its own per-item reasons (e.g. `inspect`).
    pub already_reported: bool,
}

impl Failure {
    pub fn failed(error: impl Into<anyhow::Error>) -> Self {
        Failure { code: exit::FAILED, error: error.into(), already_reported: false }
    }

    pub fn usage(error: impl Into<anyhow::Error>) -> Self {
        Failure { code: exit::USAGE, error: error.into(), already_reported: false }
    }

    pub fn bad_input(error: impl Into<anyhow::Error>) -> Self {
        Failure { code: exit::BAD_INPUT, error: error.into(), already_reported: false }
    }

    /// A subcommand of the contract whose stage has not been built yet: says so and exits 1.
    pub fn not_yet(command: &str, what: &str) -> Self {
        Failure::failed(anyhow::anyhow!("{command} is not implemented yet: it needs {what}"))
    }

    pub fn reported(mut self) -> Self {
        self.already_reported = true;
        self
    }
}

impl From<anyhow::Error> for Failure {
    fn from(error: anyhow::Error) -> Self {
        Failure::failed(error)
    }
}

/// Loads the configuration the global flags point at, with `--set` and path overrides applied.
/// With no `--config`, no `$SATD_CONFIG` and no file at the default places, the built-in defaults
/// serve (every command works outside an installation) and stderr says so; a file that was asked
/// for must exist. Configuration problems exit 2.
pub fn load_config(globals: &Globals) -> Result<Config, Failure> {
    let overrides =
        globals.overrides.iter().map(|s| Override::parse(s)).collect::<Result<Vec<_>, _>>().map_err(Failure::usage)?;
    let config = match Config::locate(globals.config.as_deref()) {
        Ok(path) => Config::load(&path, &overrides).map_err(Failure::usage)?,
        Err(not_found) => {
            eprintln!("satd: {not_found}; using the built-in defaults");
            Config::from_toml_str("", "built-in defaults", &overrides).map_err(Failure::usage)?
        }
    };
    Ok(config.with_paths(globals.state_dir.clone(), globals.output_dir.clone(), &globals.drop_dirs))
}
