//! The shipped systemd files: `systemd-analyze verify` accepts the unit, `systemd-sysusers` and
//! `systemd-tmpfiles` create the user and folders in a scratch root, and the unit keeps the
//! properties the daemon relies on (Type=notify, watchdog, SIGTERM stop, hardening); and the unit
//! runs the daemon under a real systemd booted in a namespace (`scripts/systemd_boot_check.sh`).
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
    assert_eq!(get("StateDirectoryMode"), Some("0750"));
    assert_eq!(get("CapabilityBoundingSet"), Some(""));
    assert_eq!(get("SystemCallErrorNumber"), Some("EPERM"));
    // A poison file or a runaway pass is stopped by the kernel before it takes the host, with room
    // for training (about 1.1 GB at the reference pass) and a 10 000-frame intake.
    let gib = |v: Option<&str>| v.and_then(|v| v.strip_suffix('G')).and_then(|n| n.parse::<u64>().ok());
    assert!(gib(get("MemoryMax")).is_some_and(|g| (2..=64).contains(&g)), "MemoryMax: {:?}", get("MemoryMax"));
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
fn systemd_analyze_security_rates_the_unit_at_most_2() {
    if !have("systemd-analyze") {
        return;
    }
    let out = Command::new("systemd-analyze")
        .args(["security", "--offline=yes", "--no-pager"])
        .arg(systemd_dir().join("satd.service"))
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    let line = stdout.lines().find(|l| l.contains("Overall exposure level")).unwrap_or_else(|| {
        panic!("no exposure level:\n{stdout}\n{}", String::from_utf8_lossy(&out.stderr));
    });
    let score: f64 = line
        .split(':')
        .nth(1)
        .and_then(|v| v.split_whitespace().next())
        .and_then(|v| v.parse().ok())
        .unwrap_or_else(|| panic!("unreadable exposure line: {line}"));
    println!("{line}");
    assert!(score <= 2.0, "{line}");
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
        ("var/lib/satd", 0o750),
        ("var/lib/satd/output", 0o750),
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

/// The system calls a systemd syscall-filter set allows, with its nested `@groups` expanded.
fn syscall_set(group: &str) -> std::collections::BTreeSet<String> {
    let out = Command::new("systemd-analyze").args(["syscall-filter", group]).output().unwrap();
    assert!(out.status.success(), "systemd-analyze syscall-filter {group}: {}", String::from_utf8_lossy(&out.stderr));
    let mut set = std::collections::BTreeSet::new();
    for line in String::from_utf8_lossy(&out.stdout).lines().skip(1).map(str::trim) {
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        if line.starts_with('@') {
            set.extend(syscall_set(line));
        } else {
            set.insert(line.to_string());
        }
    }
    set
}

/// The calls the unit's `SystemCallFilter=` lines allow: the allow-list, less every `~` list.
fn unit_allowed_syscalls() -> std::collections::BTreeSet<String> {
    let mut allowed = std::collections::BTreeSet::new();
    for (key, value) in service_settings(&unit_text()) {
        if key != "SystemCallFilter" {
            continue;
        }
        match value.strip_prefix('~') {
            Some(denied) => {
                for g in denied.split_whitespace() {
                    for call in syscall_set(g) {
                        allowed.remove(&call);
                    }
                }
            }
            None => {
                for g in value.split_whitespace() {
                    allowed.extend(syscall_set(g));
                }
            }
        }
    }
    allowed
}

/// Names of the system calls in an `strace -c` summary table.
fn traced_syscalls(summary: &str) -> std::collections::BTreeSet<String> {
    summary
        .lines()
        .filter(|l| !l.starts_with('%') && !l.starts_with('-') && !l.trim().is_empty())
        .filter_map(|l| l.split_whitespace().last().map(str::to_string))
        .filter(|name| name != "total")
        .collect()
}

#[test]
fn the_daemon_makes_only_system_calls_the_unit_allows() {
    use std::os::unix::net::UnixDatagram;
    use std::time::Duration;
    if !have("systemd-analyze") {
        return;
    }
    if !Command::new("strace").arg("-V").output().is_ok_and(|o| o.status.success()) {
        common::skip_unless_required(
            "strace",
            "`strace` is not installed (apt-get install -y strace); the syscall filter was not checked",
        );
        return;
    }
    let allowed = unit_allowed_syscalls();
    for call in ["read", "openat", "inotify_add_watch", "sendmsg", "renameat2", "futex", "ioctl"] {
        assert!(allowed.contains(call), "the filter must allow {call}: {allowed:?}");
    }
    for call in ["setuid", "chroot", "mount", "reboot"] {
        assert!(!allowed.contains(call), "the filter must deny {call}");
    }

    // A site like the installed one: a drop folder, state and output, the daemon notifying a
    // socket as it would systemd, and one tiny pass that it ingests, trains and publishes.
    let dir = tempfile::tempdir().unwrap();
    let (drop_dir, state, out) = (dir.path().join("drop"), dir.path().join("state"), dir.path().join("out"));
    std::fs::create_dir_all(&drop_dir).unwrap();
    let config = dir.path().join("satd.toml");
    std::fs::write(
        &config,
        format!(
            "[paths]\nstate_dir = {state:?}\noutput_dir = {out:?}\n\n[[drop]]\npath = {drop_dir:?}\nmode = \"watch\"\n\n\
             [ingest]\nsettle_s = 0.3\n\n[group]\nquiet_period_s = 1.0\n\n[log]\nformat = \"json\"\n"
        ),
    )
    .unwrap();
    let sim = dir.path().join("sim");
    let o = common::satd(&[
        "simulate",
        "--preset",
        "tiny",
        "--seed",
        "5",
        "--target",
        "SAT-S",
        "--out",
        sim.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", common::text(&o));
    let socket_path = dir.path().join("notify.sock");
    let socket = UnixDatagram::bind(&socket_path).unwrap();
    socket.set_read_timeout(Some(Duration::from_secs(1))).unwrap();
    // Read the notifications as systemd would: a full datagram queue would block the daemon.
    let stop_reading = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let reader = {
        let stop = stop_reading.clone();
        std::thread::spawn(move || {
            let (mut buf, mut seen) = ([0u8; 4096], String::new());
            while !stop.load(std::sync::atomic::Ordering::Relaxed) {
                if let Ok(n) = socket.recv(&mut buf) {
                    seen.push_str(&String::from_utf8_lossy(&buf[..n]));
                    seen.push('\n');
                }
            }
            seen
        })
    };
    let sets: Vec<String> = common::FAST_TRAINING.iter().map(|s| s.to_string()).collect();

    let summary = dir.path().join("strace.txt");
    let validate_summary = dir.path().join("strace-validate.txt");
    let validate = Command::new("strace")
        .args(["-f", "-c", "-o"])
        .arg(&validate_summary)
        .arg(common::satd_bin())
        .args(["--config"])
        .arg(&config)
        .arg("validate")
        .output()
        .unwrap();
    assert!(validate.status.success(), "{}", common::text(&validate));
    let run = common::site_command(&config, &sets, &["run"]);
    let mut strace = Command::new("strace");
    strace.args(["-f", "-c", "-o"]).arg(&summary).arg(run.get_program()).args(run.get_args());
    strace.env_remove("SATD_CONFIG").env_remove("RUST_LOG").env("NOTIFY_SOCKET", &socket_path);
    strace.env("WATCHDOG_USEC", "2000000");
    let log = dir.path().join("daemon.log");
    let mut child = strace
        .stdout(std::fs::File::create(&log).unwrap())
        .stderr(std::fs::File::create(dir.path().join("daemon.err")).unwrap())
        .spawn()
        .unwrap();
    for entry in std::fs::read_dir(&sim).unwrap() {
        let p = entry.unwrap().path();
        if p.extension().is_some_and(|e| e == "fits") {
            let tmp = drop_dir.join(format!(".{}.part", p.file_name().unwrap().to_string_lossy()));
            std::fs::copy(&p, &tmp).unwrap();
            std::fs::rename(&tmp, drop_dir.join(p.file_name().unwrap())).unwrap();
        }
    }
    let published = || std::fs::read_to_string(&log).unwrap_or_default().contains("\"pass_published\"");
    common::wait_until("the pass to publish under strace", Duration::from_secs(240), || {
        published() || child.try_wait().is_ok_and(|s| s.is_some())
    });
    assert!(published(), "the traced daemon did not publish:\n{}", std::fs::read_to_string(&log).unwrap_or_default());
    // SIGTERM to the daemon itself (strace's child), which then stops cleanly.
    // The daemon lock names its holder as role@host:pid.
    let holder = std::fs::read_to_string(state.join("daemon.lock")).unwrap();
    let daemon_pid = holder.trim().rsplit(':').next().unwrap_or_default().to_string();
    assert!(daemon_pid.parse::<u32>().is_ok(), "no daemon pid in the lock: {holder}");
    assert!(Command::new("kill").args(["-TERM", &daemon_pid]).status().unwrap().success());
    let status = common::exit_within(&mut child, Duration::from_secs(60), "the traced daemon");
    assert!(status.success(), "the traced daemon exited with {status}");
    stop_reading.store(true, std::sync::atomic::Ordering::Relaxed);
    let notified = reader.join().unwrap();
    assert!(notified.contains("READY=1") && notified.contains("STOPPING=1"), "notifications: {notified}");

    let mut made = traced_syscalls(&std::fs::read_to_string(&summary).unwrap());
    made.extend(traced_syscalls(&std::fs::read_to_string(&validate_summary).unwrap()));
    assert!(made.len() > 20 && made.contains("inotify_add_watch"), "the trace parsed: {made:?}");
    // SQLite gives a new journal file its database's owner with fchown, but only when running as
    // root (its robustFchown); the unit runs as User=satd, where that call is never made.
    if common::running_as_root() {
        made.remove("fchown");
    }
    let refused: Vec<&String> = made.iter().filter(|c| !allowed.contains(*c)).collect();
    assert!(refused.is_empty(), "the unit's SystemCallFilter refuses calls the daemon makes: {refused:?}");
}

/// The unit as shipped, under a real systemd: `scripts/systemd_boot_check.sh` boots systemd as
/// PID 1 of a private PID + mount namespace (so it runs where PID 1 is not systemd, as on CI),
/// starts `satd.service` there with every hardening setting, drops a simulated pass in and
/// reads the results back: the unit comes up (READY=1), publishes the pass without a restart,
/// logs a vanished pass's failure at journald's error priority, rates at most 2.0 in the live
/// `systemd-analyze security`, and stops cleanly on SIGTERM.
///
/// Needs root (unshare, mount) besides systemd; without either it is skipped, unless
/// `SATD_REQUIRE_TOOLS` names `systemd-boot`, as CI's does.
#[test]
fn the_unit_runs_the_daemon_under_a_real_systemd() {
    let tools = ["unshare", "nsenter"].iter().all(|t| Command::new(t).arg("--version").output().is_ok());
    if !common::running_as_root() || !tools || !Path::new("/lib/systemd/systemd").exists() {
        common::skip_unless_required(
            "systemd-boot",
            "booting systemd in a namespace needs root, unshare, nsenter and /lib/systemd/systemd",
        );
        return;
    }
    // Outside /tmp: the namespace mounts its own /tmp, and the scratch files are bind-mounted in.
    let scratch = tempfile::tempdir_in(env!("CARGO_TARGET_TMPDIR")).unwrap();
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("scripts/systemd_boot_check.sh");
    let out = Command::new("bash")
        .arg(&script)
        .arg(scratch.path())
        .env("SATD_BIN", common::satd_bin())
        .output()
        .expect("bash runs the boot check");
    let log = format!("{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    assert!(out.status.success(), "{log}");
    let results = std::fs::read_to_string(scratch.path().join("results.tsv")).unwrap();
    let get = |check: &str| -> String {
        results
            .lines()
            .find_map(|l| l.strip_prefix(check).and_then(|r| r.strip_prefix('\t')))
            .unwrap_or_else(|| panic!("no `{check}` in the results:\n{log}"))
            .to_string()
    };
    assert_eq!(get("systemctl start satd"), "ok", "{log}");
    assert_eq!(get("unit state after start"), "active/running", "{log}");
    assert!(get("simulated pass published").ends_with("/latest"), "{log}");
    assert_eq!(get("restarts (NRestarts)"), "0", "{log}");
    assert!(get("journalctl -u satd -p err lines").parse::<u32>().is_ok_and(|n| n >= 1), "{log}");
    assert_eq!(get("journalctl -u satd -p info lines with daemon_started"), "1", "{log}");
    let exposure: f64 = get("systemd-analyze security satd")
        .split_whitespace()
        .next()
        .and_then(|v| v.parse().ok())
        .unwrap_or_else(|| panic!("no exposure figure:\n{log}"));
    assert!(exposure <= 2.0, "exposure {exposure}:\n{log}");
    assert_eq!(get("systemctl stop (SIGTERM)"), "success/inactive", "{log}");
}
