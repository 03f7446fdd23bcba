//! `satd demo [--out DIR]`: the embedded default job. Simulates the reference pass into a drop
//! folder, ingests it, and processes the pass exactly as the daemon would (preprocess, train,
//! evaluate, publish), with a configuration rooted in DIR, so it needs no installation and touches
//! nothing outside DIR (default `./satd-demo`). Run it twice and the second run finds the pass
//! unchanged and skips it.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::Context;

use super::{Failure, Globals};
use crate::config::{Config, Override};
use crate::sim::{self, OutputFormat, Preset, SimSpec};

pub fn run(globals: &Globals, out: Option<&Path>) -> Result<(), Failure> {
    let root = out.map(Path::to_path_buf).unwrap_or_else(|| PathBuf::from("satd-demo"));
    let drop_dir = root.join("drop").join("reference");
    let overrides =
        globals.overrides.iter().map(|s| Override::parse(s)).collect::<Result<Vec<_>, _>>().map_err(Failure::usage)?;
    // The shipped defaults, re-rooted into the demo folder; --set still applies.
    let config = Config::from_toml_str("", "demo defaults", &overrides).map_err(Failure::usage)?.with_paths(
        Some(root.join("state")),
        Some(root.join("output")),
        &[root.join("drop")],
    );

    let started = Instant::now();
    let spec = SimSpec::preset(Preset::Reference, 1);
    let pass = sim::simulate(&spec);
    sim::write_pass(&pass, &drop_dir, OutputFormat::Fits)
        .with_context(|| format!("writing the simulated pass to {}", drop_dir.display()))?;
    println!(
        "demo: simulated the reference pass ({} frames) into {} in {:.1} s",
        pass.frames.len(),
        drop_dir.display(),
        started.elapsed().as_secs_f64()
    );

    let summary = super::ingest::ingest(&config, std::slice::from_ref(&drop_dir)).map_err(Failure::failed)?;
    super::ingest::print_summary(&summary);
    let n_passes = summary.passes.len();
    if n_passes != 1 {
        return Err(Failure::failed(anyhow::anyhow!(
            "demo: expected one pass from the simulated frames, found {n_passes}"
        )));
    }
    // The same path the daemon and `satd reprocess` take: a job in the catalog, preprocess, train,
    // evaluate, publish atomically into the output tree.
    let pass = &summary.passes[0];
    super::reprocess::run_with_config(&config, &pass.id, false)?;
    let latest = config.paths.output_dir.join(pass.id.target()).join(pass.id.as_str()).join("latest");
    println!("demo: done in {:.1} s; the published version is {}", started.elapsed().as_secs_f64(), latest.display());
    println!("demo: views in {0}/views, depth maps in {0}/depth, report in {0}/report", latest.display());
    Ok(())
}
