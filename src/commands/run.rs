//! `satd run`: the daemon (see `crate::daemon`). This file only loads the configuration, sets up
//! logging and maps the daemon's start-up errors to exit codes; the loop itself lives in `daemon`.

use super::{load_config, Failure, Globals};
use crate::daemon;

/// Runs the daemon in the foreground until SIGTERM or SIGINT. Exit 2 on a configuration error,
/// 1 when the daemon cannot start (catalog, folders, watches); 0 after a clean stop.
pub fn run(globals: &Globals) -> Result<(), Failure> {
    let config = load_config(globals)?;
    daemon::logging::init_logging(&config.log);
    if config.drops.is_empty() {
        tracing::warn!("no drop folders configured ([[drop]] or --drop-dir): only jobs queued by `satd reprocess` or `satd ingest` are processed");
    }
    // Slurm jobs run `satd train-pass` with this same file and these same overrides.
    let config_file =
        crate::config::Config::locate(globals.config.as_deref()).ok().map(|p| std::path::absolute(&p).unwrap_or(p));
    let invocation = daemon::Invocation { config_file, overrides: globals.overrides.clone() };
    daemon::run_with(config, invocation).map_err(Failure::failed)
}
