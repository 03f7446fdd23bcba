//! Running Slurm's command-line clients (sbatch, squeue, sacct, scancel) from `slurm.bin_dir` or
//! PATH, and turning their exit status and stderr into [`SlurmError`]s. What they print is read by
//! `parse`.

use std::ffi::OsString;
use std::path::{Path, PathBuf};
use std::process::Command;

use super::parse::{parse_job_id, parse_sacct, parse_squeue};
use super::{JobState, SlurmError};
use crate::config::SlurmConfig;

/// The Slurm command-line clients.
#[derive(Clone, Debug)]
pub struct SlurmClient {
    bin_dir: PathBuf,
}

impl SlurmClient {
    pub fn new(cfg: &SlurmConfig) -> SlurmClient {
        SlurmClient { bin_dir: cfg.bin_dir.clone() }
    }

    fn program(&self, name: &str) -> PathBuf {
        if self.bin_dir.as_os_str().is_empty() {
            PathBuf::from(name)
        } else {
            self.bin_dir.join(name)
        }
    }

    fn run(&self, name: &str, args: &[OsString]) -> Result<(bool, String, String), SlurmError> {
        let program = self.program(name);
        let command = program.display().to_string();
        let out = Command::new(&program)
            .args(args)
            .output()
            .map_err(|source| SlurmError::Spawn { command: command.clone(), source })?;
        let stdout = String::from_utf8_lossy(&out.stdout).into_owned();
        let stderr = String::from_utf8_lossy(&out.stderr).trim().to_string();
        if !out.status.success() {
            // Callers that expect "unknown job" answers look at the text themselves.
            return Ok((false, stdout, if stderr.is_empty() { out.status.to_string() } else { stderr }));
        }
        Ok((true, stdout, stderr))
    }

    /// `sbatch --parsable ARGS SCRIPT`; returns the job id.
    pub fn submit(&self, args: &[OsString], script: &Path) -> Result<String, SlurmError> {
        let mut all = vec![OsString::from("--parsable")];
        all.extend_from_slice(args);
        all.push(script.as_os_str().to_os_string());
        let (ok, stdout, stderr) = self.run("sbatch", &all)?;
        if !ok {
            return Err(SlurmError::Command { command: "sbatch".into(), status: "non-zero exit".into(), stderr });
        }
        parse_job_id(&stdout)
    }

    /// The job's state: squeue first (it lists ended jobs for MinJobAge), then sacct; `None` when
    /// neither knows the job (purged, or accounting disabled).
    pub fn state(&self, job_id: &str) -> Result<Option<JobState>, SlurmError> {
        let args: Vec<OsString> = ["--noheader", "--states=all", "--format=%T|%r"]
            .iter()
            .map(OsString::from)
            .chain([format!("--jobs={job_id}").into()])
            .collect();
        let (ok, stdout, stderr) = self.run("squeue", &args)?;
        if ok {
            if let Some(state) = parse_squeue(&stdout) {
                return Ok(Some(state));
            }
        } else if !stderr.contains("Invalid job id") {
            return Err(SlurmError::Command { command: "squeue".into(), status: "non-zero exit".into(), stderr });
        }
        let args: Vec<OsString> = ["--noheader", "--parsable2", "--allocations", "--format=State"]
            .iter()
            .map(OsString::from)
            .chain([format!("--jobs={job_id}").into()])
            .collect();
        match self.run("sacct", &args) {
            Ok((true, stdout, _)) => Ok(parse_sacct(&stdout)),
            // Accounting disabled or sacct missing: only squeue can tell, and it no longer knows.
            Ok((false, _, _)) | Err(SlurmError::Spawn { .. }) => Ok(None),
            Err(e) => Err(e),
        }
    }

    /// `scancel JOB`.
    pub fn cancel(&self, job_id: &str) -> Result<(), SlurmError> {
        let (ok, _, stderr) = self.run("scancel", &[OsString::from(job_id)])?;
        if !ok && !stderr.contains("Invalid job id") && !stderr.contains("already completing or completed") {
            return Err(SlurmError::Command { command: "scancel".into(), status: "non-zero exit".into(), stderr });
        }
        Ok(())
    }
}
