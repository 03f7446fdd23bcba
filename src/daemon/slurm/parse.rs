//! Parsers of what Slurm's command-line clients print: the job id `sbatch --parsable` answers,
//! the `STATE|REASON` lines of `squeue`, the `State` column of `sacct`, and the classification of
//! a state into what the daemon does next ([`JobState`]). Kept apart from running the commands so
//! each answer can be tested as text.

use super::SlurmError;

/// A Slurm job's state as the daemon acts on it.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum JobState {
    /// Waiting, with Slurm's reason (`Resources`, `Priority`, `DependencyNeverSatisfied`, ...).
    Pending(String),
    /// Running, completing, suspended, requeued, ...: not over yet.
    Active(String),
    Completed,
    /// Ended for a reason worth another attempt (time limit, node failure, preemption, memory).
    Retryable(String),
    /// The job's own failure (FAILED, SPECIAL_EXIT) or a state satd does not know.
    Failed(String),
    /// Cancelled (by `satd cancel` or by someone else).
    Cancelled,
}

impl JobState {
    /// Classifies a state as squeue (`%T`) or sacct (`State`) prints it; sacct's "CANCELLED by 0"
    /// and squeue's "PENDING" with a reason both come through here.
    pub fn parse(state: &str, reason: &str) -> JobState {
        let base = state.split_whitespace().next().unwrap_or("").trim_end_matches('+').to_ascii_uppercase();
        match base.as_str() {
            "PENDING" => JobState::Pending(reason.trim().to_string()),
            "RUNNING" | "COMPLETING" | "CONFIGURING" | "SUSPENDED" | "REQUEUED" | "REQUEUE_FED" | "REQUEUE_HOLD"
            | "RESIZING" | "SIGNALING" | "STAGE_OUT" | "STOPPED" | "RESV_DEL_HOLD" => JobState::Active(base),
            "COMPLETED" => JobState::Completed,
            "TIMEOUT" | "NODE_FAIL" | "PREEMPTED" | "BOOT_FAIL" | "DEADLINE" | "OUT_OF_MEMORY" => {
                JobState::Retryable(base)
            }
            "CANCELLED" | "REVOKED" => JobState::Cancelled,
            _ => JobState::Failed(if base.is_empty() { "an empty state".to_string() } else { base }),
        }
    }

    /// A pending job that can never start: Slurm keeps it queued forever unless cancelled.
    pub fn never_starts(&self) -> bool {
        matches!(self, JobState::Pending(r) if r == "DependencyNeverSatisfied" || r.starts_with("BadConstraints"))
    }
}

impl std::fmt::Display for JobState {
    /// Slurm's own words: `PENDING (Resources)`, `RUNNING`, `TIMEOUT`, ...
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            JobState::Pending(reason) if reason.is_empty() || reason == "None" => write!(f, "PENDING"),
            JobState::Pending(reason) => write!(f, "PENDING ({reason})"),
            JobState::Active(s) | JobState::Retryable(s) | JobState::Failed(s) => write!(f, "{s}"),
            JobState::Completed => write!(f, "COMPLETED"),
            JobState::Cancelled => write!(f, "CANCELLED"),
        }
    }
}

/// `sbatch --parsable` prints `id` or `id;cluster`.
pub fn parse_job_id(stdout: &str) -> Result<String, SlurmError> {
    let line = stdout.lines().map(str::trim).find(|l| !l.is_empty()).unwrap_or("");
    let id = line.split(';').next().unwrap_or("").trim();
    if id.is_empty() || !id.chars().all(|c| c.is_ascii_digit() || c == '_') {
        return Err(SlurmError::BadJobId(line.to_string()));
    }
    Ok(id.to_string())
}

/// The state on the first non-empty line of `sacct --parsable2 --format=State`.
pub(super) fn parse_sacct(stdout: &str) -> Option<JobState> {
    stdout.lines().map(str::trim).find(|l| !l.is_empty()).map(|l| JobState::parse(l, ""))
}

/// The first `STATE|REASON` line of `squeue --format=%T|%r`.
pub fn parse_squeue(stdout: &str) -> Option<JobState> {
    let line = stdout.lines().map(str::trim).find(|l| !l.is_empty())?;
    let (state, reason) = line.split_once('|').unwrap_or((line, ""));
    Some(JobState::parse(state, reason))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn states_are_classified_by_what_the_daemon_does_next() {
        assert_eq!(JobState::parse("PENDING", "Resources"), JobState::Pending("Resources".into()));
        assert!(JobState::parse("PENDING", "DependencyNeverSatisfied").never_starts());
        assert!(!JobState::parse("PENDING", "Priority").never_starts());
        assert_eq!(JobState::parse("RUNNING", "None"), JobState::Active("RUNNING".into()));
        assert_eq!(JobState::parse("COMPLETING", ""), JobState::Active("COMPLETING".into()));
        assert_eq!(JobState::parse("COMPLETED", ""), JobState::Completed);
        for s in ["TIMEOUT", "NODE_FAIL", "PREEMPTED", "BOOT_FAIL", "DEADLINE", "OUT_OF_MEMORY"] {
            assert_eq!(JobState::parse(s, ""), JobState::Retryable(s.into()), "{s}");
        }
        assert_eq!(JobState::parse("CANCELLED by 0", ""), JobState::Cancelled);
        assert_eq!(JobState::parse("CANCELLED+", ""), JobState::Cancelled);
        assert_eq!(JobState::parse("FAILED", ""), JobState::Failed("FAILED".into()));
        assert_eq!(JobState::parse("", ""), JobState::Failed("an empty state".into()));
    }

    #[test]
    fn sbatch_and_squeue_answers_parse() {
        assert_eq!(parse_job_id("1234\n").unwrap(), "1234");
        assert_eq!(parse_job_id("77;cluster2\n").unwrap(), "77");
        assert!(parse_job_id("sbatch: error: Batch job submission failed").is_err());
        assert!(parse_job_id("").is_err());
        assert_eq!(parse_squeue("RUNNING|None\n"), Some(JobState::Active("RUNNING".into())));
        assert_eq!(parse_squeue("TIMEOUT|TimeLimit\n"), Some(JobState::Retryable("TIMEOUT".into())));
        assert_eq!(parse_squeue("\n"), None);
    }
}
