//! A one-node Slurm cluster on localhost for the Slurm executor's tests and its overhead
//! benchmark: `scripts/slurm_cluster.sh` (munged, slurmctld and slurmd with a generated
//! slurm.conf under a temporary folder) started per use and stopped when dropped, sites whose
//! jobs run under it, and readers for the events a Slurm job writes into its log.

use std::fs;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::{Mutex, OnceLock};

use serde_json::Value;

use super::{Site, FAST_TRAINING};

pub fn script() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("scripts/slurm_cluster.sh")
}

/// Training small enough that a tiny pass trains in seconds, with a short evaluation and few
/// novel views on top.
pub const FAST_PUBLISHING: &[&str] = &["eval.steps=40", "output.n_views=4"];

/// One cluster at a time on this machine.
pub static ONE_CLUSTER: Mutex<()> = Mutex::new(());

/// A running one-node cluster; stopped (its jobs cancelled first) when dropped.
pub struct Cluster {
    dir: tempfile::TempDir,
    pub conf: PathBuf,
}

impl Cluster {
    pub fn start() -> Result<Cluster, String> {
        // Installing (or failing to) is tried once per test binary, not once per test.
        static INSTALLED: OnceLock<Result<(), String>> = OnceLock::new();
        INSTALLED
            .get_or_init(|| {
                let o = Command::new("bash").arg(script()).arg("install").output().map_err(|e| e.to_string())?;
                o.status.success().then_some(()).ok_or_else(|| String::from_utf8_lossy(&o.stderr).trim().to_string())
            })
            .clone()?;
        let dir = tempfile::tempdir().map_err(|e| e.to_string())?;
        let o = Command::new("bash").arg(script()).arg("start").arg(dir.path()).output().map_err(|e| e.to_string())?;
        let cluster = Cluster { conf: dir.path().join("slurm.conf"), dir };
        if !o.status.success() {
            return Err(format!("the one-node cluster did not start: {}", String::from_utf8_lossy(&o.stderr).trim()));
        }
        Ok(cluster)
    }

    pub fn command(&self, program: &str) -> Command {
        let mut c = Command::new(program);
        c.env("SLURM_CONF", &self.conf);
        c
    }

    /// The state squeue reports for a job (all states, so recently ended jobs too).
    pub fn job_state(&self, id: &str) -> String {
        let o = self.command("squeue").args(["--noheader", "--states=all", "--format=%T", "--jobs", id]).output();
        o.map(|o| String::from_utf8_lossy(&o.stdout).trim().to_string()).unwrap_or_default()
    }

    pub fn scontrol(&self, args: &[&str]) {
        // Only for commands that must succeed.
        let o = self.command("scontrol").args(args).output().expect("scontrol runs");
        assert!(o.status.success(), "scontrol {args:?}: {}", String::from_utf8_lossy(&o.stderr));
    }
}

impl Drop for Cluster {
    fn drop(&mut self) {
        let _ = self.command("scancel").args(["--partition=debug"]).output();
        let _ = Command::new("bash").arg(script()).arg("stop").arg(self.dir.path()).output();
    }
}

/// The Slurm tests' configuration, for the executor named at `{executor}`.
pub const SLURM_CONFIG: &str = r#"[[drop]]
path = "{drop}"

[ingest]
settle_s = 0.3
rescan_interval_s = 2.0

[group]
quiet_period_s = 1.0

[daemon]
executor = "{executor}"
max_concurrent_jobs = 2
max_attempts = 3
retry_backoff_s = 0.5

[slurm]
time_limit = "10:00"
cpus_per_task = 1
poll_interval_s = 0.3

[log]
format = "json"
level = "info"
"#;

/// A site running jobs with `executor` ("slurm" or "local") on `cluster`, fast training and
/// publishing, and `extra` overrides.
pub fn slurm_site(executor: &str, cluster: Option<&Cluster>, extra: &[&str]) -> Site {
    let mut sets: Vec<String> = FAST_TRAINING.iter().chain(FAST_PUBLISHING).map(|s| s.to_string()).collect();
    sets.extend(extra.iter().map(|s| s.to_string()));
    let mut site = Site::with_config(&SLURM_CONFIG.replace("{executor}", executor), sets);
    if let Some(c) = cluster {
        site.env.push(("SLURM_CONF".into(), c.conf.clone()));
    }
    site
}

/// A simulated tiny pass of `target` (8 FITS frames), renamed into the drop folder.
pub fn drop_pass(site: &Site, target: &str, seed: u64) {
    for p in site.simulate(target, seed) {
        let name = format!("{target}_{}", p.file_name().unwrap().to_string_lossy());
        let tmp = site.drop.join(format!(".{name}.part"));
        fs::copy(&p, &tmp).unwrap();
        fs::rename(&tmp, site.drop.join(name)).unwrap();
    }
}

pub fn names(dir: &Path) -> Vec<String> {
    let mut v: Vec<String> = fs::read_dir(dir)
        .map(|rd| rd.map(|e| e.unwrap().file_name().to_string_lossy().into_owned()).collect())
        .unwrap_or_default();
    v.sort();
    v
}

/// Seconds since the Unix epoch of an event's ISO timestamp (`2026-12-15T06:01:02.123456Z`).
pub fn event_time(e: &Value) -> f64 {
    let ts = e["timestamp"].as_str().unwrap_or("");
    let t = ts.split('T').nth(1).unwrap_or("0:0:0Z").trim_end_matches('Z');
    let parts: Vec<f64> = t.split(':').map(|p| p.parse().unwrap_or(0.0)).collect();
    parts.first().copied().unwrap_or(0.0) * 3600.0
        + parts.get(1).copied().unwrap_or(0.0) * 60.0
        + parts.get(2).copied().unwrap_or(0.0)
}

/// The JSON lines of a Slurm job's log (the `satd train-pass` output).
pub fn job_log_events(state: &Path, slurm_job_id: &str) -> Vec<Value> {
    let dir = state.join("slurm");
    let log = names(&dir).into_iter().find(|n| n.ends_with(&format!("-{slurm_job_id}.log"))).expect("a job log");
    fs::read_to_string(dir.join(log)).unwrap().lines().filter_map(|l| serde_json::from_str(l).ok()).collect()
}
