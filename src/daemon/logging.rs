//! Log output: `tracing` events as JSON lines on stdout (journald stores each line, and monitoring
//! greps for `pass_published` / `pass_failed` in the `message` field), or a human-readable format
//! on a terminal.
//!
//! The event name is the message and every number is a field, so `jq 'select(.message ==
//! "pass_failed")'` finds everything an alert needs without parsing prose. When stdout is the
//! journal's stream (systemd's `JOURNAL_STREAM` names its device and inode), each line starts with
//! its syslog priority, `<3>` for errors to `<7>` for debug, which journald strips and stores as
//! PRIORITY, so `journalctl -u satd -p warning` finds the warnings and errors. `RUST_LOG`, when set,
//! overrides the configured level (for one-off debugging of a module). This module deliberately
//! does not decide what is logged; the daemon's events are emitted where they happen.

use std::io::{IsTerminal, Write};

use tracing::{Level, Metadata};
use tracing_subscriber::fmt::MakeWriter;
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

/// Whether stdout is the stream journald gave this process: `JOURNAL_STREAM` is
/// `<device>:<inode>` of that stream, and a process whose stdout was redirected elsewhere must not
/// prefix its lines.
pub fn stdout_is_journal(journal_stream: Option<&str>) -> bool {
    use std::os::fd::AsFd;
    use std::os::unix::fs::MetadataExt;
    let Some((dev, ino)) = journal_stream.and_then(|v| v.split_once(':')) else { return false };
    let (Ok(dev), Ok(ino)) = (dev.trim().parse::<u64>(), ino.trim().parse::<u64>()) else { return false };
    let stdout = std::io::stdout();
    let Ok(fd) = stdout.as_fd().try_clone_to_owned() else { return false };
    std::fs::File::from(fd).metadata().is_ok_and(|m| m.dev() == dev && m.ino() == ino)
}

/// The sd-daemon priority prefix of a level (syslog's err, warning, info and debug).
pub fn priority_prefix(level: &Level) -> &'static [u8] {
    match *level {
        Level::ERROR => b"<3>",
        Level::WARN => b"<4>",
        Level::INFO => b"<6>",
        _ => b"<7>",
    }
}

/// Stdout, with each event's line prefixed by its priority when `prefixed`.
struct Stdout {
    prefixed: bool,
}

/// One event's writer: holds the stdout lock for the whole line, so a prefix and its line are
/// never split by another thread's event.
struct EventWriter {
    prefix: Option<&'static [u8]>,
    out: std::io::StdoutLock<'static>,
}

impl Write for EventWriter {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        if let Some(p) = self.prefix.take() {
            self.out.write_all(p)?;
        }
        self.out.write(buf)
    }

    fn flush(&mut self) -> std::io::Result<()> {
        self.out.flush()
    }
}

impl<'a> MakeWriter<'a> for Stdout {
    type Writer = EventWriter;

    fn make_writer(&'a self) -> EventWriter {
        EventWriter { prefix: None, out: std::io::stdout().lock() }
    }

    fn make_writer_for(&'a self, meta: &Metadata<'_>) -> EventWriter {
        let prefix = self.prefixed.then(|| priority_prefix(meta.level()));
        EventWriter { prefix, out: std::io::stdout().lock() }
    }
}

/// Installs the global subscriber. A second call (tests, or a command that set one up already)
/// keeps the first and is not an error.
pub fn init_logging(cfg: &LogConfig) {
    let filter = EnvFilter::try_from_default_env()
        .or_else(|_| EnvFilter::try_new(&cfg.level))
        .unwrap_or_else(|_| EnvFilter::new("info"));
    let json = use_json(cfg.format, std::io::stdout().is_terminal());
    let prefixed = stdout_is_journal(std::env::var("JOURNAL_STREAM").ok().as_deref());
    let builder = tracing_subscriber::fmt().with_env_filter(filter).with_writer(Stdout { prefixed });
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

    #[test]
    fn priorities_follow_syslog_and_a_foreign_stream_is_not_the_journal() {
        assert_eq!(priority_prefix(&Level::ERROR), b"<3>");
        assert_eq!(priority_prefix(&Level::WARN), b"<4>");
        assert_eq!(priority_prefix(&Level::INFO), b"<6>");
        assert_eq!(priority_prefix(&Level::TRACE), b"<7>");
        for v in [None, Some(""), Some("12"), Some("a:b"), Some("0:0")] {
            assert!(!stdout_is_journal(v), "{v:?}");
        }
    }
}
