//! Log output: `tracing` events as JSON lines on stdout (journald stores each line, and monitoring
//! greps for `pass_published` / `pass_failed` in the `message` field), or a human-readable format
//! on a terminal.
//!
//! The event name is the message and every number is a field, so `jq 'select(.message ==
//! "pass_failed")'` finds everything an alert needs without parsing prose. `RUST_LOG`, when set,
//! overrides the configured level (for one-off debugging of a module). This module deliberately
//! does not decide what is logged; the daemon's events are emitted where they happen.

use std::io::IsTerminal;

use tracing_subscriber::EnvFilter;

use crate::config::{LogConfig, LogFormat};

/// Whether the JSON format is used for `format` with the given stdout.
pub fn use_json(format: LogFormat, stdout_is_terminal: bool) -> bool {
    match format {
        LogFormat::Json => true,
        LogFormat::Pretty => false,
        LogFormat::Auto => !stdout_is_terminal,
    }
}

/// Installs the global subscriber. A second call (tests, or a command that set one up already)
/// keeps the first and is not an error.
pub fn init_logging(cfg: &LogConfig) {
    let filter = EnvFilter::try_from_default_env()
        .or_else(|_| EnvFilter::try_new(&cfg.level))
        .unwrap_or_else(|_| EnvFilter::new("info"));
    let json = use_json(cfg.format, std::io::stdout().is_terminal());
    let builder = tracing_subscriber::fmt().with_env_filter(filter).with_writer(std::io::stdout);
    let _ = if json {
        builder
            .json()
            // Fields at the top level: {"timestamp","level","message":"pass_published","pass_id",...}.
            .flatten_event(true)
            // The module path would take the `target` key, which our events use for the satellite.
            .with_target(false)
            .with_current_span(false)
            .with_span_list(false)
            .try_init()
    } else {
        builder.with_target(false).try_init()
    };
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn auto_means_json_off_a_terminal() {
        assert!(use_json(LogFormat::Auto, false));
        assert!(!use_json(LogFormat::Auto, true));
        assert!(use_json(LogFormat::Json, true));
        assert!(!use_json(LogFormat::Pretty, false));
    }
}
