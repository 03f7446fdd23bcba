//! The Slurm path's overhead against local execution of the same pass, both on this machine:
//! from `pass_queued` to `pass_published`, three rounds each way on a one-node cluster on
//! localhost, with where the Slurm time goes (sbatch, queue and job start-up, the job, noticing
//! its end and publishing). The same pass with the same settings must give the same model either
//! way; a run that differs ends the benchmark with an error.
//!
//! `cargo bench --bench slurm` (needs `scripts/slurm_cluster.sh install`: Debian's slurm-wlm and
//! munge, root to install them).

use std::time::Duration;

#[path = "../tests/common/mod.rs"]
mod common;
use common::slurm::{drop_pass, event_time, job_log_events, slurm_site, Cluster};

const ROUNDS: usize = 3;

fn main() {
    let cluster = match Cluster::start() {
        Ok(c) => c,
        Err(reason) => {
            eprintln!("slurm bench: no cluster: {reason}");
            std::process::exit(1);
        }
    };
    let mut rows = Vec::new();
    for round in 0..ROUNDS {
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
                let submitted = daemon.wait_event("slurm_job_submitted", |_| true, Duration::from_secs(1));
                let job = job_log_events(&site.state, submitted["slurm_job_id"].as_str().unwrap_or(""));
                let at = |m: &str| job.iter().find(|e| e["message"] == m).map(event_time);
                let (Some(started), Some(done)) = (at("train_pass_started"), at("train_pass_done")) else {
                    eprintln!("slurm bench: the job log lacks train_pass_started/done");
                    std::process::exit(1);
                };
                println!(
                    "  submit {:.2} s, queue + job start-up {:.2} s, train-pass {:.2} s, end seen + publish {:.2} s",
                    event_time(&submitted) - event_time(&queued),
                    started - event_time(&submitted),
                    done - started,
                    event_time(&published) - done
                );
            }
            let model = (
                published["n_training_frames"].as_u64(),
                published["train_steps"].as_u64(),
                published["heldout_psnr_db"].as_f64().map(|p| (p * 1e6).round() as i64),
            );
            rows.push((executor, wall, model));
        }
    }
    if rows.windows(2).any(|w| w[0].2 != w[1].2) {
        eprintln!("slurm bench: the model differs between executors or rounds: {rows:?}");
        std::process::exit(1);
    }
    let mean = |x: &str| {
        let v: Vec<f64> = rows.iter().filter(|r| r.0 == x).map(|r| r.1).collect();
        v.iter().sum::<f64>() / v.len() as f64
    };
    println!(
        "mean queued -> published over {ROUNDS} rounds: local {:.2} s, slurm {:.2} s, overhead {:.2} s",
        mean("local"),
        mean("slurm"),
        mean("slurm") - mean("local")
    );
}
