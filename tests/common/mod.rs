//! What the daemon tests (`tests/daemon.rs`, `tests/slurm.rs`) share: the binary under test, an
//! installation (`Site`: drop, state and output folders and a config file), a running `satd run`
//! child whose JSON log lines are read back as events, and polling helpers. Each test file writes
//! its own configuration (executor, timings) into its sites.

// Each test crate uses a different subset of these helpers.
#![allow(dead_code)]

use std::fs;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Output, Stdio};
use std::time::{Duration, Instant};

use serde_json::Value;

pub mod slurm;

/// One installation: drop, state and output folders under a temporary root and a config file
/// pointing at them. Every command it runs gets its `--set` overrides and its environment.
pub struct Site {
    pub dir: tempfile::TempDir,
    pub drop: PathBuf,
    pub state: PathBuf,
    pub out: PathBuf,
    pub config: PathBuf,
    pub sets: Vec<String>,
    /// Environment of every command (`SLURM_CONF` for a test cluster).
    pub env: Vec<(String, PathBuf)>,
    /// How many daemons this site has started (each start logs to its own file).
    pub n_starts: usize,
}

impl Site {
    /// A site whose config is `[paths]` (state and output folders) followed by `body`, in which
    /// `{drop}` stands for the drop folder's path.
    pub fn with_config(body: &str, sets: Vec<String>) -> Site {
        let dir = tempfile::tempdir().unwrap();
        let drop = dir.path().join("drop");
        let state = dir.path().join("state");
        let out = dir.path().join("out");
        fs::create_dir_all(&drop).unwrap();
        let config = dir.path().join("satd.toml");
        let text = format!(
            "[paths]\nstate_dir = \"{}\"\noutput_dir = \"{}\"\n\n{}",
            state.display(),
            out.display(),
            body.replace("{drop}", &drop.display().to_string())
        );
        fs::write(&config, text).unwrap();
        Site { dir, drop, state, out, config, sets, env: Vec::new(), n_starts: 0 }
    }

    pub fn command(&self, args: &[&str]) -> Command {
        let mut c = site_command(&self.config, &self.sets, args);
        for (k, v) in &self.env {
            c.env(k, v);
        }
        c
    }

    pub fn run(&self, args: &[&str]) -> Output {
        self.command(args).output().expect("satd runs")
    }

    pub fn status(&self) -> Value {
        status_json(self.command(&["status", "--json"]))
    }

    /// `satd run` on this site; each start's log goes to its own file.
    pub fn start(&mut self) -> Daemon {
        self.n_starts += 1;
        Daemon::spawn(self.command(&["run"]), self.dir.path(), self.n_starts)
    }

    /// A simulated tiny pass (8 FITS frames) of `target`, outside the drop folder.
    pub fn simulate(&self, target: &str, seed: u64) -> Vec<PathBuf> {
        let frames = self.simulate_preset("tiny", target, seed);
        assert_eq!(frames.len(), 8, "the tiny preset has 8 frames");
        frames
    }

    /// The frames of `satd simulate --preset PRESET` for `target`, sorted.
    pub fn simulate_preset(&self, preset: &str, target: &str, seed: u64) -> Vec<PathBuf> {
        let out = self.dir.path().join(format!("sim-{preset}-{seed}"));
        let o = Command::new(satd_bin())
            .args(["simulate", "--preset", preset, "--seed", &seed.to_string(), "--target", target, "--out"])
            .arg(&out)
            .output()
            .unwrap();
        assert!(o.status.success(), "simulate: {}", text(&o));
        let mut frames: Vec<PathBuf> = fs::read_dir(&out)
            .unwrap()
            .map(|e| e.unwrap().path())
            .filter(|p| p.extension().is_some_and(|e| e == "fits"))
            .collect();
        frames.sort();
        frames
    }

    pub fn quarantine(&self) -> PathBuf {
        self.state.join("quarantine")
    }

    /// A folder on the drop's filesystem but outside it, for `mv`-style arrivals.
    pub fn outside(&self) -> PathBuf {
        let p = self.dir.path().join("outside");
        fs::create_dir_all(&p).unwrap();
        p
    }
}

/// The daemon tests' configuration (`Site::with_config` body): a watched drop folder, fast
/// settling, and passes that never go quiet (no training starts) unless a `--set` says otherwise.
pub const WATCHING_CONFIG: &str = r#"[[drop]]
path = "{drop}"
mode = "watch"

[ingest]
settle_s = 0.3
rescan_interval_s = 2.0

[group]
quiet_period_s = 3600.0

[daemon]
max_concurrent_jobs = 1
max_attempts = 3
retry_backoff_s = 0.5

[log]
format = "json"
level = "info"
"#;

/// The passes of a `satd status --json` answer.
pub fn passes(status: &Value) -> Vec<Value> {
    status["passes"].as_array().cloned().unwrap_or_default()
}

/// Header cards of a synthetic frame: time, target, exposure.
pub fn frame_cards(target: &str, time: &str) -> Vec<satd::ingest::HeaderCard> {
    use satd::ingest::{HeaderCard, HeaderValue};
    vec![
        HeaderCard::new("DATE-OBS", HeaderValue::Str(time.to_string())),
        HeaderCard::new("OBJECT", HeaderValue::Str(target.to_string())),
        HeaderCard::new("EXPTIME", HeaderValue::Float(0.01)),
    ]
}

/// A deterministic 16-bit frame: a gradient, a bright "satellite" blob and hash noise, so
/// every frame (and its compressed form) differs.
pub fn frame_pixels(width: usize, height: usize, seed: u64) -> Vec<u16> {
    (0..width * height)
        .map(|i| {
            let (x, y) = ((i % width) as f64, (i / width) as f64);
            let mut h = (i as u64 ^ seed.wrapping_mul(0x9E37_79B9_7F4A_7C15)).wrapping_mul(0xD6E8_FEB8_6659_FD93);
            h ^= h >> 32;
            let blob =
                20_000.0 * (-((x - width as f64 / 2.0).powi(2) + (y - height as f64 / 2.0).powi(2)) / 200.0).exp();
            (1000.0 + x + y + blob) as u16 + (h % 64) as u16
        })
        .collect()
}

/// Settings for training small enough that a tiny pass publishes in seconds.
pub const FAST_TRAINING: &[&str] = &[
    "train.max_steps=150",
    "train.time_budget_s=20",
    "train.train_resolution=32",
    "train.grid_resolution=24",
    "train.rays_per_step=256",
    "train.checkpoint_every=10",
    "train.threads=1",
];

/// A test that cannot run because `tool` is missing: prints `SKIPPED: reason` and returns, unless
/// `SATD_REQUIRE_TOOLS` (a comma-separated list, which CI sets for every tool it installed) names
/// the tool, in which case the test fails: a tool CI provides must not be skipped silently.
pub fn skip_unless_required(tool: &str, reason: &str) {
    let required = std::env::var("SATD_REQUIRE_TOOLS").unwrap_or_default();
    if required.split(',').any(|t| t.trim() == tool) {
        panic!("{tool} is required here (SATD_REQUIRE_TOOLS={required}) but {reason}");
    }
    println!("SKIPPED: {reason}");
    eprintln!("SKIPPED: {reason}");
}

/// The satd binary under test; `SATD_TEST_BIN` points the suite at another one (e.g. a package).
pub fn satd_bin() -> PathBuf {
    std::env::var_os("SATD_TEST_BIN").map(PathBuf::from).unwrap_or_else(|| PathBuf::from(env!("CARGO_BIN_EXE_satd")))
}

/// `satd ARGS` from the crate root, without the caller's SATD_CONFIG, run to completion.
pub fn satd(args: &[&str]) -> Output {
    Command::new(satd_bin())
        .args(args)
        .env_remove("SATD_CONFIG")
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .output()
        .expect("the satd binary runs")
}

/// `satd ARGS` run in `dir` (for relative paths), with no configuration file there.
pub fn satd_in(dir: &Path, args: &[&str]) -> Output {
    Command::new(satd_bin())
        .args(args)
        .env_remove("SATD_CONFIG")
        .current_dir(dir)
        .output()
        .expect("the satd binary runs")
}

/// `satd --config CONFIG [--set S]... ARGS`, isolated from the caller's environment (config,
/// systemd notify socket, log filter), for a site's own commands.
pub fn site_command(config: &Path, sets: &[String], args: &[&str]) -> Command {
    let mut c = Command::new(satd_bin());
    c.arg("--config").arg(config);
    for s in sets {
        c.arg("--set").arg(s);
    }
    c.args(args).env_remove("SATD_CONFIG").env_remove("NOTIFY_SOCKET").env_remove("RUST_LOG");
    c
}

/// `satd status --json` of a site, parsed.
pub fn status_json(mut status_command: Command) -> Value {
    let o = status_command.output().expect("satd runs");
    assert!(o.status.success(), "status failed: {}", text(&o));
    serde_json::from_slice(&o.stdout).expect("status --json prints JSON")
}

/// A finished command's exit code and output, for assertion messages.
pub fn text(o: &Output) -> String {
    format!(
        "exit {:?}\nstdout:\n{}\nstderr:\n{}",
        o.status.code(),
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    )
}

/// A running `satd run` (stdout to `log`, stderr to `err`); killed if the test ends first.
pub struct Daemon {
    pub child: Child,
    pub log: PathBuf,
    pub err: PathBuf,
}

impl Daemon {
    /// Spawns `run_command` (a `satd run`) logging to `dir/daemon-N.log` and `.err`, and waits for
    /// its `daemon_started` event; panics with the log if it exits or stays silent for 20 s.
    pub fn spawn(mut run_command: Command, dir: &Path, n: usize) -> Daemon {
        let log = dir.join(format!("daemon-{n}.log"));
        let err = dir.join(format!("daemon-{n}.err"));
        let child = run_command
            .stdout(Stdio::from(fs::File::create(&log).unwrap()))
            .stderr(Stdio::from(fs::File::create(&err).unwrap()))
            .spawn()
            .expect("satd run starts");
        let mut d = Daemon { child, log, err };
        let start = Instant::now();
        while d.named("daemon_started").is_empty() {
            if let Ok(Some(status)) = d.child.try_wait() {
                panic!("satd run exited at start-up with {status}\n{}", d.tail());
            }
            assert!(start.elapsed() < Duration::from_secs(20), "no daemon_started\n{}", d.tail());
            std::thread::sleep(Duration::from_millis(50));
        }
        d
    }

    /// Every JSON log line so far.
    pub fn events(&self) -> Vec<Value> {
        fs::read_to_string(&self.log).unwrap_or_default().lines().filter_map(|l| serde_json::from_str(l).ok()).collect()
    }

    pub fn named(&self, message: &str) -> Vec<Value> {
        self.events().into_iter().filter(|e| e["message"] == message).collect()
    }

    pub fn tail(&self) -> String {
        let log = fs::read_to_string(&self.log).unwrap_or_default();
        let err = fs::read_to_string(&self.err).unwrap_or_default();
        let start = log.len().saturating_sub(8000);
        format!("--- log tail ---\n{}\n--- stderr ---\n{err}", &log[start..])
    }

    /// Waits for an event named `message` matching `pred`; panics with the log on timeout.
    pub fn wait_event(&self, message: &str, pred: impl Fn(&Value) -> bool, timeout: Duration) -> Value {
        let start = Instant::now();
        loop {
            if let Some(e) = self.named(message).into_iter().find(|e| pred(e)) {
                return e;
            }
            assert!(start.elapsed() < timeout, "no `{message}` event within {timeout:?}\n{}", self.tail());
            std::thread::sleep(Duration::from_millis(50));
        }
    }

    pub fn signal(&self, sig: &str) {
        let ok = Command::new("kill")
            .arg(format!("-{sig}"))
            .arg(self.child.id().to_string())
            .status()
            .is_ok_and(|s| s.success());
        assert!(ok, "kill -{sig} failed");
    }

    pub fn wait_exit(&mut self, timeout: Duration) -> ExitStatus {
        let start = Instant::now();
        loop {
            if let Some(s) = self.child.try_wait().unwrap() {
                return s;
            }
            assert!(start.elapsed() < timeout, "daemon did not exit within {timeout:?}\n{}", self.tail());
            std::thread::sleep(Duration::from_millis(50));
        }
    }

    pub fn kill9(&mut self) {
        self.signal("KILL");
        self.wait_exit(Duration::from_secs(10));
    }

    /// SIGTERM, then a clean exit within 30 s.
    pub fn stop(&mut self) {
        self.signal("TERM");
        let s = self.wait_exit(Duration::from_secs(30));
        assert!(s.success(), "daemon exited with {s}\n{}", self.tail());
    }
}

impl Drop for Daemon {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// Waits for `child` to exit; past `timeout` kills it and panics with `what`: for commands that
/// must return, where a bug would make them run forever.
pub fn exit_within(child: &mut Child, timeout: Duration, what: &str) -> ExitStatus {
    let start = Instant::now();
    loop {
        if let Some(s) = child.try_wait().unwrap() {
            return s;
        }
        if start.elapsed() > timeout {
            let _ = child.kill();
            panic!("{what} did not exit within {timeout:?}");
        }
        std::thread::sleep(Duration::from_millis(50));
    }
}

/// Polls `cond` until it holds; panics with `what` after `timeout`.
pub fn wait_until(what: &str, timeout: Duration, mut cond: impl FnMut() -> bool) {
    let start = Instant::now();
    while !cond() {
        assert!(start.elapsed() < timeout, "timed out after {timeout:?} waiting for {what}");
        std::thread::sleep(Duration::from_millis(100));
    }
}

/// Whether this test process runs as root, for whom no file is unreadable.
pub fn running_as_root() -> bool {
    fs::read_to_string("/proc/self/status")
        .is_ok_and(|s| s.lines().any(|l| l.starts_with("Uid:") && l.split_whitespace().nth(2) == Some("0")))
}

/// `satd simulate --preset tiny` into `dir/sim`; its FITS frames, sorted, as strings for argv.
pub fn simulate_tiny(dir: &Path) -> Vec<String> {
    simulate(dir, "tiny")
}

/// `satd simulate --preset PRESET` into `dir/sim`; its FITS frames, sorted, as strings for argv.
pub fn simulate(dir: &Path, preset: &str) -> Vec<String> {
    let sim = dir.join("sim");
    let o = satd(&["simulate", "--preset", preset, "--out", sim.to_str().unwrap()]);
    assert!(o.status.success(), "{}", text(&o));
    let mut frames: Vec<String> = fs::read_dir(&sim)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|e| e == "fits"))
        .map(|p| p.to_string_lossy().into_owned())
        .collect();
    frames.sort();
    frames
}
