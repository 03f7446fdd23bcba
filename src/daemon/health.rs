//! What the daemon tells monitoring between log lines: a heartbeat file (`<state_dir>/heartbeat.json`,
//! rewritten every [`HEARTBEAT_EVERY`]) that `satd status` reads to say whether a daemon is alive,
//! and a Prometheus text-format file (`<state_dir>/metrics.prom`) for node_exporter's textfile
//! collector: passes by state, jobs by state, frames catalogued, rejected files by reason, the
//! last publication and job durations.
//!
//! Files rather than a listener: node_exporter already runs on observatory hosts, a file needs no
//! port or firewall rule (the unit denies IP), and it survives the daemon for post-mortems. The
//! text is built by pure functions from catalog rows; only `write_*` touches the filesystem,
//! atomically, so a scraper never reads half a file.

use std::collections::BTreeMap;
use std::path::Path;
use std::time::Duration;

use serde::{Deserialize, Serialize};

use crate::catalog::{JobRow, JobState, PassRow, RejectedRow};
use crate::durable::{write_bytes_atomically, WriteError};
use crate::time::UtcTime;

/// How often the daemon rewrites its heartbeat and metrics.
pub const HEARTBEAT_EVERY: Duration = Duration::from_secs(10);

/// A heartbeat older than this means no daemon is running (three missed beats).
pub const HEARTBEAT_STALE: Duration = Duration::from_secs(30);

pub const HEARTBEAT_FILE: &str = "heartbeat.json";
pub const METRICS_FILE: &str = "metrics.prom";

/// The heartbeat file's content.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Heartbeat {
    pub pid: u32,
    pub host: String,
    pub satd_version: String,
    pub git_commit: String,
    pub started_at: UtcTime,
    pub beat_at: UtcTime,
    /// The daemon's one-line state, as systemd's STATUS shows it.
    pub status: String,
}

/// Whether `beat` is recent enough at `now` for its daemon to count as running.
pub fn is_alive(beat: &Heartbeat, now: UtcTime) -> bool {
    let age = now.seconds_since(beat.beat_at);
    (-5.0..HEARTBEAT_STALE.as_secs_f64()).contains(&age)
}

/// The first clause of a rejection reason (before its first colon), which names the kind of
/// problem without the file-specific detail: "no usable observation time in the header".
fn reason_class(reason: &str) -> String {
    let head = reason.split(':').next().unwrap_or(reason).trim();
    head.chars().take(80).collect()
}

/// A Prometheus label value with `\`, `"` and newlines escaped, as the text format requires.
fn label(value: &str) -> String {
    value.replace('\\', "\\\\").replace('"', "\\\"").replace('\n', "\\n")
}

/// The metrics file's text (Prometheus exposition format, version 0.0.4).
pub fn render_metrics(
    beat: &Heartbeat,
    passes: &[PassRow],
    jobs: &[JobRow],
    rejected: &[RejectedRow],
    n_frames: u64,
) -> String {
    let mut out = String::new();
    let mut metric = |name: &str, kind: &str, help: &str, samples: &[(String, f64)]| {
        out.push_str(&format!("# HELP {name} {help}\n# TYPE {name} {kind}\n"));
        for (labels, v) in samples {
            out.push_str(&format!("{name}{labels} {v}\n"));
        }
    };
    let secs = |t: UtcTime| t.unix_us() as f64 / 1e6;
    metric(
        "satd_heartbeat_timestamp_seconds",
        "gauge",
        "When the daemon last wrote this file.",
        &[(String::new(), secs(beat.beat_at))],
    );
    metric(
        "satd_start_timestamp_seconds",
        "gauge",
        "When the running daemon started.",
        &[(String::new(), secs(beat.started_at))],
    );
    let mut by_state: BTreeMap<&str, f64> = BTreeMap::new();
    for s in ["open", "ready", "queued", "running", "done", "failed", "insufficient", "superseded"] {
        by_state.insert(s, 0.0);
    }
    for p in passes {
        *by_state.entry(p.status.as_str()).or_default() += 1.0;
    }
    let samples: Vec<(String, f64)> = by_state.iter().map(|(s, n)| (format!("{{state=\"{s}\"}}"), *n)).collect();
    metric("satd_passes", "gauge", "Passes in the catalog by state.", &samples);
    let mut jobs_by: BTreeMap<&str, f64> = JobState::ALL.iter().map(|s| (s.as_str(), 0.0)).collect();
    for j in jobs {
        *jobs_by.entry(j.state.as_str()).or_default() += 1.0;
    }
    let samples: Vec<(String, f64)> = jobs_by.iter().map(|(s, n)| (format!("{{state=\"{s}\"}}"), *n)).collect();
    metric("satd_jobs", "gauge", "Jobs in the catalog by state.", &samples);
    metric("satd_frames_catalogued", "gauge", "Frames recorded in the catalog.", &[(String::new(), n_frames as f64)]);
    let mut reasons: BTreeMap<String, f64> = BTreeMap::new();
    for r in rejected {
        *reasons.entry(reason_class(&r.reason)).or_default() += 1.0;
    }
    let samples: Vec<(String, f64)> =
        reasons.iter().map(|(r, n)| (format!("{{reason=\"{}\"}}", label(r)), *n)).collect();
    metric("satd_rejected", "gauge", "Rejected files and frames by the first clause of their reason.", &samples);
    let done: Vec<&JobRow> = jobs.iter().filter(|j| j.state == JobState::Done).collect();
    let durations: Vec<f64> = done
        .iter()
        .filter_map(|j| Some(j.finished_at?.seconds_since(j.started_at?)))
        .filter(|d| d.is_finite() && *d >= 0.0)
        .collect();
    // A summary's _sum and _count are suffixes of its name (passed here where labels go).
    metric(
        "satd_job_duration_seconds",
        "summary",
        "Wall time of finished jobs, start to publication.",
        &[("_sum".to_string(), durations.iter().sum()), ("_count".to_string(), durations.len() as f64)],
    );
    if let Some(last) = done.iter().filter_map(|j| j.finished_at).max() {
        metric(
            "satd_last_success_timestamp_seconds",
            "gauge",
            "When the last job finished and published.",
            &[(String::new(), secs(last))],
        );
    }
    out
}

/// Writes the heartbeat and metrics files atomically.
pub fn write(state_dir: &Path, beat: &Heartbeat, metrics: &str) -> Result<(), WriteError> {
    let json = serde_json::to_vec_pretty(beat).unwrap_or_default();
    write_bytes_atomically(&state_dir.join(HEARTBEAT_FILE), &json)?;
    write_bytes_atomically(&state_dir.join(METRICS_FILE), metrics.as_bytes())
}

/// The heartbeat in `state_dir`, if a daemon ever wrote one and it parses.
pub fn read(state_dir: &Path) -> Option<Heartbeat> {
    serde_json::from_slice(&std::fs::read(state_dir.join(HEARTBEAT_FILE)).ok()?).ok()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::catalog::PassStatus;

    fn t(s: &str) -> UtcTime {
        UtcTime::parse_iso(s).unwrap()
    }

    fn beat(at: &str) -> Heartbeat {
        Heartbeat {
            pid: 1,
            host: "h".into(),
            satd_version: "0".into(),
            git_commit: "c".into(),
            started_at: t("2026-12-22T00:00:00"),
            beat_at: t(at),
            status: String::new(),
        }
    }

    #[test]
    fn a_beat_is_alive_for_three_intervals_and_then_stale() {
        let b = beat("2026-12-22T01:00:00");
        assert!(is_alive(&b, t("2026-12-22T01:00:29")));
        assert!(!is_alive(&b, t("2026-12-22T01:00:31")));
        assert!(!is_alive(&b, t("2026-12-22T00:59:00")), "a beat from the future is a clock problem, not life");
    }

    /// Every sample line is `name{labels} value` with a finite value, labels escaped, and each
    /// metric introduced by HELP and TYPE: the exposition format node_exporter parses.
    #[test]
    fn metrics_text_counts_passes_and_reasons_in_the_exposition_format() {
        let pass = |status| PassRow {
            id: crate::group::PassId::new("P", t("2026-01-01T00:00:00")),
            target: "P".into(),
            n_frames: 3,
            start: t("2026-01-01T00:00:00"),
            end: t("2026-01-01T00:01:00"),
            status,
            version: 1,
            inputs_hash: String::new(),
            updated_at: t("2026-01-01T00:01:00"),
        };
        let rejected = |reason: &str| RejectedRow {
            path: "/d/x.fits".into(),
            reason: reason.into(),
            frame_in_file: None,
            quarantined_to: None,
            at: t("2026-01-01T00:00:00"),
        };
        let text = render_metrics(
            &beat("2026-12-22T01:00:00"),
            &[pass(PassStatus::Done), pass(PassStatus::Done), pass(PassStatus::Open)],
            &[],
            &[
                rejected("no usable observation time in the header: DATE-OBS \"x\""),
                rejected("truncated \"file\": 10 bytes"),
            ],
            42,
        );
        assert!(text.contains("satd_passes{state=\"done\"} 2\n"), "{text}");
        assert!(text.contains("satd_passes{state=\"open\"} 1\n"), "{text}");
        assert!(text.contains("satd_frames_catalogued 42\n"), "{text}");
        assert!(text.contains("satd_rejected{reason=\"no usable observation time in the header\"} 1\n"), "{text}");
        assert!(text.contains("satd_rejected{reason=\"truncated \\\"file\\\"\"} 1\n"), "{text}");
        for line in text.lines().filter(|l| !l.starts_with('#')) {
            let (name, value) = line.rsplit_once(' ').unwrap();
            assert!(value.parse::<f64>().is_ok_and(f64::is_finite), "{line}");
            let metric = name.split('{').next().unwrap().trim_end_matches("_sum").trim_end_matches("_count");
            assert!(text.contains(&format!("# TYPE {metric} ")), "{line} has no TYPE");
        }
    }
}
