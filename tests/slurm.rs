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
//! The overhead of the Slurm path against local execution of the same pass is a benchmark:
//! `cargo bench --bench slurm`.

use std::fs;
use std::path::Path;
use std::process::Command;
use std::time::{Duration, Instant};

use serde_json::Value;

mod common;
use common::slurm::{drop_pass, event_time, job_log_events, names, slurm_site, Cluster, ONE_CLUSTER};
use common::{text, wait_until, Site};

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
    assert_eq!(status["jobs"][0]["state"], "cancelled", "{status:#}");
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
    assert_eq!(status["jobs"][0]["state"], "cancelled", "{status:#}");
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
