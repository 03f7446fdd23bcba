//! `satd ingest PATH...`: read files or folders into the catalog, quarantine bad files, regroup,
//! and print the passes. Exit 3 when any file was rejected, so scripts notice bad input. Intake
//! regroups only what its batches change; the command then regroups the whole catalog once, as
//! the daemon does at start, so a changed `group` setting reaches every pass (a fraction of a
//! second at 200 000 frames).

use std::path::PathBuf;

use super::{exit, load_config, Failure, Globals};
use crate::catalog::{Catalog, PassChange};
use crate::ingest::intake::{ingest_paths, IntakeOptions, IntakeSummary};

/// Ingests `paths` with the configuration's reader, grouping and quarantine settings.
pub fn ingest(config: &crate::config::Config, paths: &[PathBuf]) -> anyhow::Result<IntakeSummary> {
    std::fs::create_dir_all(&config.paths.state_dir)?;
    let mut catalog = Catalog::open(&config.paths.state_dir)?;
    let opts = IntakeOptions {
        reader: config.reader.clone(),
        group: config.group.clone(),
        quarantine_dir: config.paths.quarantine_dir.clone(),
        // A file the operator names is taken wherever its link leads; folders confine theirs.
        link_roots: Vec::new(),
        follow_links_outside: config.watch.follow_links_outside,
    };
    let mut summary = ingest_paths(&mut catalog, paths, &opts)?;
    let whole = catalog.regroup(&config.group, crate::daemon::scheduler::now_utc())?;
    for u in whole.updates.into_iter().filter(|u| u.change != PassChange::Unchanged) {
        if !summary.pass_updates.iter().any(|known| known.id == u.id) {
            summary.pass_updates.push(u);
        }
    }
    summary.passes = catalog.passes()?;
    Ok(summary)
}

pub fn run(globals: &Globals, paths: &[PathBuf]) -> Result<(), Failure> {
    let config = load_config(globals)?;
    for p in paths {
        if !p.exists() {
            return Err(Failure::usage(anyhow::anyhow!("{}: no such file or folder", p.display())));
        }
    }
    let summary = ingest(&config, paths).map_err(Failure::failed)?;
    print_summary(&summary);
    if summary.n_rejected > 0 {
        return Err(Failure {
            code: exit::BAD_INPUT,
            error: anyhow::anyhow!("{} files rejected (see `satd status`)", summary.n_rejected),
            already_reported: false,
        });
    }
    Ok(())
}

pub fn print_summary(s: &IntakeSummary) {
    // What was skipped and why (names that are not frames, FIFOs, unreadable folders) goes to
    // stderr, one line per path.
    for w in &s.warnings {
        eprintln!("satd: warning: {w}");
    }
    println!(
        "ingested: {} files seen, {} new frames, {} unchanged, {} duplicates, {} rejected",
        s.n_seen, s.n_new_frames, s.n_unchanged, s.n_duplicates, s.n_rejected
    );
    for p in &s.passes {
        println!(
            "pass {}  target {}  {} frames  {} .. {}  {}",
            p.id.as_str(),
            p.target,
            p.n_frames,
            p.start,
            p.end,
            p.status.as_str()
        );
    }
}
