//! The shipped systemd files: `systemd-analyze verify` accepts the unit, `systemd-sysusers` and
//! `systemd-tmpfiles` create the user and folders in a scratch root, and the unit keeps the
//! properties the daemon relies on (Type=notify, watchdog, SIGTERM stop, hardening).
//!
//! The systemd tools are not a build dependency: where they are missing, each test prints a
//! clear skip line and passes (install them with `apt-get install -y systemd`), unless
//! `SATD_REQUIRE_TOOLS` names `systemd`, as CI's does, and then it fails.

use std::path::{Path, PathBuf};
use std::process::Command;

mod common;

fn systemd_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("systemd")
}

fn unit_text() -> String {
    std::fs::read_to_string(systemd_dir().join("satd.service")).expect("systemd/satd.service exists")
}

/// Whether a systemd tool is installed; prints the skip message when it is not.
fn have(tool: &str) -> bool {
    let found = Command::new(tool).arg("--version").output().is_ok_and(|o| o.status.success());
    if !found {
        common::skip_unless_required(
            "systemd",
            &format!("`{tool}` is not installed (apt-get install -y systemd); the unit was not verified"),
        );
    }
    found
}

/// The `[Service]` settings as (key, value) pairs, comments dropped.
fn service_settings(text: &str) -> Vec<(String, String)> {
    let mut in_service = false;
    let mut out = Vec::new();
    for line in text.lines().map(str::trim) {
        if line.starts_with('[') {
            in_service = line == "[Service]";
        } else if in_service && !line.starts_with('#') {
            if let Some((k, v)) = line.split_once('=') {
                out.push((k.trim().to_string(), v.trim().to_string()));
            }
        }
    }
    out
}

#[test]
fn unit_has_the_properties_the_daemon_relies_on() {
    let settings = service_settings(&unit_text());
    let get = |k: &str| settings.iter().find(|(key, _)| key == k).map(|(_, v)| v.as_str());
    assert_eq!(get("Type"), Some("notify"));
    assert_eq!(get("Restart"), Some("on-failure"));
    assert_eq!(get("ProtectSystem"), Some("strict"));
    assert_eq!(get("NoNewPrivileges"), Some("yes"));
    assert_eq!(get("PrivateTmp"), Some("yes"));
    assert_eq!(get("KillSignal"), Some("SIGTERM"));
    assert_eq!(get("User"), Some("satd"));
    assert!(get("ExecStartPre").is_some_and(|v| v.ends_with("satd validate")));
    assert!(get("ExecStart").is_some_and(|v| v.ends_with("satd run")));
    let rw = get("ReadWritePaths").unwrap_or_default();
    // The state directory must exist (StateDirectory= creates it); the default drop folder may not.
    for p in ["/var/lib/satd", "-/srv/satd"] {
        assert!(rw.split_whitespace().any(|w| w == p), "ReadWritePaths lacks {p}: {rw}");
    }
    // The daemon pings about once a second and checkpoints on SIGTERM within seconds; both
    // limits must leave room for that.
    let secs = |v: Option<&str>| v.and_then(|v| v.trim_end_matches('s').parse::<u64>().ok());
    assert!(secs(get("WatchdogSec")).is_some_and(|s| s >= 10), "WatchdogSec");
    assert!(secs(get("TimeoutStopSec")).is_some_and(|s| s >= 30), "TimeoutStopSec");
    // GPU hosts need device nodes.
    assert_eq!(get("PrivateDevices"), None);
}

#[test]
fn systemd_analyze_verify_accepts_the_unit() {
    if !have("systemd-analyze") {
        return;
    }
    // verify checks that ExecStart binaries exist: point the copy at the binary just built.
    let dir = tempfile::tempdir().unwrap();
    let unit = dir.path().join("satd.service");
    std::fs::write(&unit, unit_text().replace("/usr/local/bin/satd", env!("CARGO_BIN_EXE_satd"))).unwrap();
    let out = Command::new("systemd-analyze").arg("verify").arg(&unit).output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "systemd-analyze verify failed:\n{stderr}");
    // verify reports some problems as warnings with exit 0: none may mention our unit.
    assert!(!stderr.contains("satd.service"), "systemd-analyze verify complained:\n{stderr}");
}

#[test]
fn sysusers_and_tmpfiles_create_the_user_and_folders() {
    if !have("systemd-sysusers") || !have("systemd-tmpfiles") {
        return;
    }
    let root = tempfile::tempdir().unwrap();
    std::fs::create_dir_all(root.path().join("etc")).unwrap();
    let out = Command::new("systemd-sysusers")
        .arg(format!("--root={}", root.path().display()))
        .arg(systemd_dir().join("satd.sysusers"))
        .output()
        .unwrap();
    assert!(out.status.success(), "sysusers: {}", String::from_utf8_lossy(&out.stderr));
    let passwd = std::fs::read_to_string(root.path().join("etc/passwd")).unwrap();
    let entry = passwd.lines().find(|l| l.starts_with("satd:")).expect("a satd user in passwd");
    let fields: Vec<&str> = entry.split(':').collect();
    let uid: u32 = fields[2].parse().unwrap();
    assert!(uid < 1000, "a system user: uid {uid}");
    assert_eq!(fields[5], "/var/lib/satd");
    assert!(fields[6].ends_with("nologin"), "no login shell: {entry}");

    let out = Command::new("systemd-tmpfiles")
        .arg(format!("--root={}", root.path().display()))
        .arg("--create")
        .arg(systemd_dir().join("satd.tmpfiles"))
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    if !out.status.success() && stderr.contains("Operation not permitted") {
        eprintln!("SKIPPED: systemd-tmpfiles needs root to chown; sysusers was checked");
        return;
    }
    assert!(out.status.success(), "tmpfiles: {stderr}");
    use std::os::unix::fs::MetadataExt;
    for (dir, mode) in [
        ("var/lib/satd", 0o755),
        ("var/lib/satd/output", 0o755),
        ("var/lib/satd/quarantine", 0o750),
        ("var/lib/satd/checkpoints", 0o750),
        ("srv/satd/drop", 0o2775),
    ] {
        let md = std::fs::metadata(root.path().join(dir)).unwrap_or_else(|e| panic!("{dir}: {e}"));
        assert!(md.is_dir(), "{dir}");
        assert_eq!(md.mode() & 0o7777, mode, "{dir} mode");
        assert_eq!(md.uid(), uid, "{dir} owner");
    }
}
