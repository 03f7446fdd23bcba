//! The Slurm executor against a real one-node Slurm cluster on localhost: `daemon.executor =
//! "slurm"` submits each pass as `sbatch` of `satd train-pass`, follows it through squeue, and
//! publishes; two passes at once are two jobs; a restarted daemon re-attaches instead of
//! submitting again; `satd cancel` runs scancel; a node failure is retried.
//!
//! Each test starts its own cluster with `scripts/slurm_cluster.sh` (munged, slurmctld and
//! slurmd with a generated slurm.conf under a temporary folder; `install` first, which needs root
//! and apt when the packages are missing) and stops it at the end. Tests run one at a time (a
//! lock), since the clusters would share the machine's CPUs. Where no cluster can start, a test
//! prints `SKIPPED: <reason>` and returns, unless `SATD_REQUIRE_TOOLS` names `slurm` (CI's does),
//! and then it fails. The test that needs no cluster (a missing sbatch is a
//! pass failure naming it) always runs.
//!
//! The overhead of the Slurm path against local execution of the same pass is measured by
//! `cargo test --release --test slurm -- --ignored --nocapture overhead`.

use std::fs;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::{Mutex, OnceLock};
use std::time::{Duration, Instant};

use serde_json::Value;

mod common;
use common::{text, wait_until, Site, FAST_TRAINING};

fn script() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("scripts/slurm_cluster.sh")
}

/// Training small enough that a tiny pass trains in seconds, with a short evaluation and few
/// novel views on top.
const FAST_PUBLISHING: &[&str] = &["eval.steps=40", "output.n_views=4"];

/// One cluster at a time on this machine.
static ONE_CLUSTER: Mutex<()> = Mutex::new(());

/// A running one-node cluster; stopped (its jobs cancelled first) when dropped.
struct Cluster {
    dir: tempfile::TempDir,
    conf: PathBuf,
}

impl Cluster {
    fn start() -> Result<Cluster, String> {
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

    fn command(&self, program: &str) -> Command {
        let mut c = Command::new(program);
        c.env("SLURM_CONF", &self.conf);
        c
    }

    /// The state squeue reports for a job (all states, so recently ended jobs too).
    fn job_state(&self, id: &str) -> String {
        let o = self.command("squeue").args(["--noheader", "--states=all", "--format=%T", "--jobs", id]).output();
        o.map(|o| String::from_utf8_lossy(&o.stdout).trim().to_string()).unwrap_or_default()
    }

    fn scontrol(&self, args: &[&str]) {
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

/// Starts a cluster or prints why not; the caller returns on `None`.
macro_rules! cluster_or_skip {
    () => {
        match Cluster::start() {
            Ok(c) => c,
            Err(reason) => {
                common::skip_unless_required("slurm", &reason);
                return;
            }
        }
    };
}

/// The Slurm tests' configuration, for the executor named at `{executor}`.
const SLURM_CONFIG: &str = r#"[[drop]]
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
fn slurm_site(executor: &str, cluster: Option<&Cluster>, extra: &[&str]) -> Site {
    let mut sets: Vec<String> = FAST_TRAINING.iter().chain(FAST_PUBLISHING).map(|s| s.to_string()).collect();
    sets.extend(extra.iter().map(|s| s.to_string()));
    let mut site = Site::with_config(&SLURM_CONFIG.replace("{executor}", executor), sets);
    if let Some(c) = cluster {
        site.env.push(("SLURM_CONF".into(), c.conf.clone()));
    }
    site
}

/// A simulated tiny pass of `target` (8 FITS frames), renamed into the drop folder.
fn drop_pass(site: &Site, target: &str, seed: u64) {
    for p in site.simulate(target, seed) {
        let name = format!("{target}_{}", p.file_name().unwrap().to_string_lossy());
        let tmp = site.drop.join(format!(".{name}.part"));
        fs::copy(&p, &tmp).unwrap();
        fs::rename(&tmp, site.drop.join(name)).unwrap();
    }
}

fn names(dir: &Path) -> Vec<String> {
    let mut v: Vec<String> = fs::read_dir(dir)
        .map(|rd| rd.map(|e| e.unwrap().file_name().to_string_lossy().into_owned()).collect())
        .unwrap_or_default();
    v.sort();
    v
}

/// Seconds since the Unix epoch of an event's ISO timestamp (`2026-12-15T06:01:02.123456Z`).
fn event_time(e: &Value) -> f64 {
    let ts = e["timestamp"].as_str().unwrap_or("");
    let t = ts.split('T').nth(1).unwrap_or("0:0:0Z").trim_end_matches('Z');
    let parts: Vec<f64> = t.split(':').map(|p| p.parse().unwrap_or(0.0)).collect();
    parts.first().copied().unwrap_or(0.0) * 3600.0
        + parts.get(1).copied().unwrap_or(0.0) * 60.0
        + parts.get(2).copied().unwrap_or(0.0)
}

/// The JSON lines of a Slurm job's log (the `satd train-pass` output).
fn job_log_events(state: &Path, slurm_job_id: &str) -> Vec<Value> {
    let dir = state.join("slurm");
    let log = names(&dir).into_iter().find(|n| n.ends_with(&format!("-{slurm_job_id}.log"))).expect("a job log");
    fs::read_to_string(dir.join(log)).unwrap().lines().filter_map(|l| serde_json::from_str(l).ok()).collect()
}

fn check_published(site: &Site, e: &Value) {
    let target = e["target"].as_str().unwrap();
    let id = e["pass_id"].as_str().unwrap();
    let pass_dir = site.out.join(target).join(id);
    assert_eq!(names(&pass_dir), ["latest", "v1"], "{}", pass_dir.display());
    let v1 = pass_dir.join("v1");
    let manifest: Value = serde_json::from_slice(&fs::read(v1.join("manifest.json")).unwrap()).unwrap();
    assert_eq!(manifest["inputs"].as_array().map(Vec::len), Some(8));
    assert!(manifest["metrics"]["mean_heldout_psnr"].as_f64().is_some_and(|p| p > 10.0), "{manifest:#}");
    for f in manifest["files"].as_array().unwrap() {
        assert!(v1.join(f.as_str().unwrap()).is_file(), "{f} listed but missing");
    }
    assert!(v1.join("model.safetensors").is_file());
    assert!(!v1.join(".satd-result.json").exists(), "the job's result file was published");
}

#[test]
fn without_sbatch_a_pass_fails_with_the_reason_and_is_retried() {
    let _one = ONE_CLUSTER.lock().unwrap_or_else(|e| e.into_inner());
    let mut site = slurm_site("slurm", None, &["slurm.bin_dir=/nonexistent/slurm/bin", "daemon.max_attempts=2"]);
    let daemon = site.start();
    drop_pass(&site, "SAT-A", 1);
    let first = daemon.wait_event("pass_failed", |_| true, Duration::from_secs(30));
    assert!(first["error"].as_str().unwrap().contains("/nonexistent/slurm/bin/sbatch"), "{first}");
    assert_eq!(first["final_failure"], false);
    let last = daemon.wait_event("pass_failed", |e| e["final_failure"] == true, Duration::from_secs(30));
    assert_eq!(last["attempt"], 2);
    // Nothing half-made stays behind in the output tree.
    let id = last["pass_id"].as_str().unwrap();
    assert!(names(&site.out.join("SAT-A").join(id)).is_empty());
}

/// `satd cancel` works the same without Slurm: the local worker checkpoints and stops.
#[test]
fn cancelling_a_local_job_stops_it_and_it_is_not_retried() {
    let _one = ONE_CLUSTER.lock().unwrap_or_else(|e| e.into_inner());
    // Long enough that the cancel always lands during training: the tiny pass early-stops after
    // about 2 s, so early stopping is off and the step budget is ≈ 15 s of training.
    let mut site =
        slurm_site("local", None, &["train.max_steps=20000", "train.patience=1000000", "train.time_budget_s=60"]);
    let daemon = site.start();
    drop_pass(&site, "SAT-A", 1);
    let started = daemon.wait_event("stage_started", |e| e["stage"] == "train", Duration::from_secs(30));
    let id = started["pass_id"].as_str().unwrap().to_string();
    let o = site.run(&["cancel", &id]);
    assert!(o.status.success(), "{}", text(&o));
    daemon.wait_event("pass_cancelled", |e| e["pass_id"] == id.as_str(), Duration::from_secs(15));
    std::thread::sleep(Duration::from_secs(2));
    assert_eq!(daemon.named("job_started").len(), 1, "cancelled pass was retried\n{}", daemon.tail());
    assert!(daemon.named("pass_published").is_empty());
    let status = site.status();
    assert_eq!(status["passes"][0]["status"], "failed", "{status:#}");
    // Cancelling again finds nothing to stop.
    let o = site.run(&["cancel", &id]);
    assert!(String::from_utf8_lossy(&o.stdout).contains("nothing queued or running"), "{}", text(&o));
}

#[test]
fn two_passes_at_once_run_as_two_slurm_jobs_and_both_publish() {
    let _one = ONE_CLUSTER.lock().unwrap_or_else(|e| e.into_inner());
    let cluster = cluster_or_skip!();
    // The Slurm clients by folder, as a site with Slurm outside PATH would configure them.
    let sbatch =
        String::from_utf8(Command::new("bash").args(["-c", "command -v sbatch"]).output().unwrap().stdout).unwrap();
    let bin_dir = Path::new(sbatch.trim()).parent().unwrap().display().to_string();
    let mut site = slurm_site("slurm", Some(&cluster), &[&format!("slurm.bin_dir={bin_dir}")]);
    let daemon = site.start();
    let t0 = Instant::now();
    drop_pass(&site, "SAT-A", 1);
    drop_pass(&site, "SAT-B", 2);
    wait_until("two publications", Duration::from_secs(120), || daemon.named("pass_published").len() == 2);
    let wall = t0.elapsed().as_secs_f64();
    let published = daemon.named("pass_published");
    let submitted = daemon.named("slurm_job_submitted");
    assert_eq!(submitted.len(), 2, "{}", daemon.tail());
    let mut ids: Vec<String> = submitted.iter().map(|e| e["slurm_job_id"].as_str().unwrap().to_string()).collect();
    ids.sort();
    ids.dedup();
    assert_eq!(ids.len(), 2, "two separate jobs: {ids:?}");
    for e in &published {
        check_published(&site, e);
        assert!(ids.iter().any(|id| e["slurm_job_id"] == id.as_str()), "{e}");
    }
    // Both ran on the one node at the same time (two CPUs, one each).
    let spans: Vec<(f64, f64)> = ids
        .iter()
        .map(|id| {
            let ev = job_log_events(&site.state, id);
            let start = ev.iter().find(|e| e["message"] == "train_pass_started").map(event_time).unwrap();
            let end = ev.iter().find(|e| e["message"] == "train_pass_done").map(event_time).unwrap();
            (start, end)
        })
        .collect();
    let overlap = spans[0].1.min(spans[1].1) - spans[0].0.max(spans[1].0);
    for id in &ids {
        assert_eq!(cluster.job_state(id), "COMPLETED");
    }
    println!(
        "two passes: published both in {wall:.1} s; jobs {ids:?} ran {:.1} s and {:.1} s, overlapping {overlap:.1} s",
        spans[0].1 - spans[0].0,
        spans[1].1 - spans[1].0
    );
    // The generated node has as many CPUs as this machine, and each job asks for one.
    if std::thread::available_parallelism().map_or(1, |n| n.get()) >= 2 {
        assert!(overlap > 0.0, "the two jobs did not run side by side: {spans:?}");
    }
}

#[test]
fn a_restarted_daemon_reattaches_to_the_running_job_instead_of_submitting_again() {
    let _one = ONE_CLUSTER.lock().unwrap_or_else(|e| e.into_inner());
    let cluster = cluster_or_skip!();
    let mut site = slurm_site("slurm", Some(&cluster), &["train.max_steps=2500", "train.time_budget_s=40"]);
    let mut daemon = site.start();
    drop_pass(&site, "SAT-A", 1);
    let submitted = daemon.wait_event("slurm_job_submitted", |_| true, Duration::from_secs(30));
    let sid = submitted["slurm_job_id"].as_str().unwrap().to_string();
    daemon.wait_event(
        "slurm_job_state",
        |e| e["state"].as_str().is_some_and(|s| s.contains("RUNNING")),
        Duration::from_secs(30),
    );
    daemon.stop();
    daemon.wait_event("job_detached", |e| e["slurm_job_id"] == sid.as_str(), Duration::from_secs(1));
    // The daemon is gone; the batch job is not.
    assert_eq!(cluster.job_state(&sid), "RUNNING");
    let status = site.status();
    let job = &status["jobs"][0];
    assert_eq!(
        (job["state"].as_str(), job["slurm_job_id"].as_str()),
        (Some("running"), Some(sid.as_str())),
        "{status:#}"
    );

    let daemon = site.start();
    let again = daemon.wait_event("slurm_job_reattached", |_| true, Duration::from_secs(20));
    assert_eq!(again["slurm_job_id"], sid.as_str());
    let published = daemon.wait_event("pass_published", |_| true, Duration::from_secs(120));
    assert_eq!(published["slurm_job_id"], sid.as_str());
    assert!(daemon.named("slurm_job_submitted").is_empty(), "submitted twice\n{}", daemon.tail());
    check_published(&site, &published);
    let scripts: Vec<String> = names(&site.state.join("slurm")).into_iter().filter(|n| n.ends_with(".sh")).collect();
    assert_eq!(scripts.len(), 1, "{scripts:?}");
}

#[test]
fn cancelling_a_pass_cancels_its_slurm_job_and_it_is_not_retried() {
    let _one = ONE_CLUSTER.lock().unwrap_or_else(|e| e.into_inner());
    let cluster = cluster_or_skip!();
    let mut site = slurm_site("slurm", Some(&cluster), &["train.max_steps=3000", "train.time_budget_s=60"]);
    let daemon = site.start();
    drop_pass(&site, "SAT-A", 1);
    let submitted = daemon.wait_event("slurm_job_submitted", |_| true, Duration::from_secs(30));
    let sid = submitted["slurm_job_id"].as_str().unwrap().to_string();
    let id = submitted["pass_id"].as_str().unwrap().to_string();
    daemon.wait_event(
        "slurm_job_state",
        |e| e["state"].as_str().is_some_and(|s| s.contains("RUNNING")),
        Duration::from_secs(30),
    );
    let o = site.run(&["cancel", &id]);
    assert!(o.status.success(), "{}", text(&o));
    assert!(String::from_utf8_lossy(&o.stdout).contains(&format!("Slurm job {sid}")), "{}", text(&o));
    daemon.wait_event("pass_cancelled", |e| e["pass_id"] == id.as_str(), Duration::from_secs(20));
    wait_until("squeue says CANCELLED", Duration::from_secs(20), || cluster.job_state(&sid) == "CANCELLED");
    std::thread::sleep(Duration::from_secs(3));
    assert_eq!(daemon.named("slurm_job_submitted").len(), 1, "cancelled pass was retried\n{}", daemon.tail());
    let status = site.status();
    assert_eq!(status["passes"][0]["status"], "failed", "{status:#}");
    assert!(status["jobs"][0]["last_error"].as_str().unwrap().contains("cancelled"), "{status:#}");
    assert!(names(&site.out.join("SAT-A").join(&id)).is_empty(), "staging left behind");
}

#[test]
fn a_node_failure_is_retried_within_the_attempt_limit_and_publishes() {
    let _one = ONE_CLUSTER.lock().unwrap_or_else(|e| e.into_inner());
    let cluster = cluster_or_skip!();
    let mut site = slurm_site("slurm", Some(&cluster), &["train.max_steps=1500", "train.time_budget_s=30"]);
    let daemon = site.start();
    drop_pass(&site, "SAT-A", 1);
    let first = daemon.wait_event("slurm_job_submitted", |_| true, Duration::from_secs(30));
    let sid = first["slurm_job_id"].as_str().unwrap().to_string();
    daemon.wait_event(
        "slurm_job_state",
        |e| e["state"].as_str().is_some_and(|s| s.contains("RUNNING")),
        Duration::from_secs(30),
    );
    // The node goes down under the running job, then comes back.
    cluster.scontrol(&["update", "nodename=localhost", "state=down", "reason=satd-test"]);
    let failed = daemon.wait_event("pass_failed", |_| true, Duration::from_secs(60));
    assert!(failed["error"].as_str().unwrap().contains("NODE_FAIL"), "{failed}");
    assert_eq!(failed["final_failure"], false);
    // With ReturnToService=2 the node may already be back once slurmd re-registers; resume it
    // if it is not.
    let _ = cluster.command("scontrol").args(["update", "nodename=localhost", "state=resume"]).output();
    let published = daemon.wait_event("pass_published", |_| true, Duration::from_secs(180));
    assert_ne!(published["slurm_job_id"], sid.as_str(), "the retry is a new job");
    assert_eq!(daemon.named("slurm_job_submitted").len(), 2);
    check_published(&site, &published);
}

/// A job past its time limit: Slurm's SIGTERM makes train-pass checkpoint, the TIMEOUT is a
/// failed attempt, and the retry resumes from the checkpoint. Ignored by default because
/// slurmctld enforces time limits on a 30 s tick (a minute or two of wall time).
#[test]
#[ignore = "slurmctld enforces time limits on a 30 s tick: a minute or two of wall time"]
fn a_timed_out_job_is_retried_and_resumes_from_its_checkpoint() {
    let _one = ONE_CLUSTER.lock().unwrap_or_else(|e| e.into_inner());
    let cluster = cluster_or_skip!();
    let sets = ["slurm.time_limit=0:10", "train.max_steps=1000000", "train.time_budget_s=600", "daemon.max_attempts=2"];
    let mut site = slurm_site("slurm", Some(&cluster), &sets);
    let daemon = site.start();
    drop_pass(&site, "SAT-A", 1);
    let failed = daemon.wait_event("pass_failed", |_| true, Duration::from_secs(180));
    assert!(failed["error"].as_str().unwrap().contains("TIMEOUT"), "{failed}");
    assert_eq!(failed["final_failure"], false);
    let second = daemon.wait_event("slurm_job_submitted", |e| e["job"] == 2, Duration::from_secs(30));
    let sid = second["slurm_job_id"].as_str().unwrap().to_string();
    wait_until("the retry resumes from the checkpoint", Duration::from_secs(60), || {
        let dir = site.state.join("slurm");
        names(&dir)
            .iter()
            .filter(|n| n.ends_with(&format!("-{sid}.log")))
            .any(|n| fs::read_to_string(dir.join(n)).is_ok_and(|t| t.contains("resuming from checkpoint")))
    });
}

/// The Slurm path's overhead against local execution on the same pass: from `pass_queued` to
/// `pass_published`, both on this machine.
#[test]
#[ignore = "benchmark: mean of three runs each way; run by hand for the README figure"]
fn overhead_against_local() {
    let _one = ONE_CLUSTER.lock().unwrap_or_else(|e| e.into_inner());
    let cluster = cluster_or_skip!();
    let mut rows = Vec::new();
    for round in 0..3 {
        for executor in ["local", "slurm"] {
            let mut site = slurm_site(executor, Some(&cluster), &["train.threads=2", "slurm.cpus_per_task=2"]);
            let daemon = site.start();
            drop_pass(&site, "SAT-A", 1);
            let published = daemon.wait_event("pass_published", |_| true, Duration::from_secs(180));
            let queued = daemon.wait_event("pass_queued", |_| true, Duration::from_secs(1));
            let wall = event_time(&published) - event_time(&queued);
            let train = published["train_wall_s"].as_f64().unwrap_or(0.0);
            println!("round {round} {executor}: queued -> published {wall:.2} s (training {train:.2} s)");
            if executor == "slurm" {
                // Where the time goes: sbatch, Slurm starting the job, the job, noticing its end.
                let submitted = daemon.wait_event("slurm_job_submitted", |_| true, Duration::from_secs(1));
                let job = job_log_events(&site.state, submitted["slurm_job_id"].as_str().unwrap());
                let at = |m: &str| job.iter().find(|e| e["message"] == m).map(event_time).unwrap();
                let (started, done) = (at("train_pass_started"), at("train_pass_done"));
                println!(
                    "  submit {:.2} s, queue + job start-up {:.2} s, train-pass {:.2} s, end seen + publish {:.2} s",
                    event_time(&submitted) - event_time(&queued),
                    started - event_time(&submitted),
                    done - started,
                    event_time(&published) - done
                );
            }
            // The same pass, trained with the same settings, is the same model either way.
            let result = (
                published["n_training_frames"].as_u64(),
                published["train_steps"].as_u64(),
                published["heldout_psnr_db"].as_f64().map(|p| (p * 1e6).round() as i64),
            );
            assert!(result.0.is_some() && result.1.is_some(), "{published}");
            assert_eq!(published["slurm_job_id"].is_string(), executor == "slurm", "{published}");
            rows.push((executor, wall, result));
        }
    }
    let results: Vec<_> = rows.iter().map(|r| r.2).collect();
    assert!(results.windows(2).all(|w| w[0] == w[1]), "runs differ between executors or rounds: {rows:?}");
    let mean = |x: &str| {
        let v: Vec<f64> = rows.iter().filter(|r| r.0 == x).map(|r| r.1).collect();
        v.iter().sum::<f64>() / v.len() as f64
    };
    let overhead = mean("slurm") - mean("local");
    println!(
        "mean queued -> published: local {:.2} s, slurm {:.2} s, overhead {overhead:.2} s",
        mean("local"),
        mean("slurm")
    );
    // Measured on the 2-core machine: 1.5 s (queue and job start-up 0.8–2.0 s). Ten times that
    // means a lost poll or a stuck job, not a slow cluster.
    assert!(overhead < 15.0, "Slurm adds {overhead:.1} s a pass");
}
