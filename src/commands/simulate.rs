//! `satd simulate --preset NAME --out DIR [--seed N] [--format fits|ser|raw]`: write a simulated
//! pass (frames + `truth/`) for demos, tests and benchmarks.

use std::path::Path;
use std::str::FromStr;
use std::time::Instant;

use anyhow::Context;

use super::Failure;
use crate::sim::{self, OutputFormat, Preset, SimSpec};

pub fn run(preset: &str, out: &Path, seed: u64, format: &str, target: Option<&str>) -> Result<(), Failure> {
    let preset = Preset::from_str(preset).map_err(Failure::usage)?;
    let format = OutputFormat::from_str(format).map_err(Failure::usage)?;
    let mut spec = SimSpec::preset(preset, seed);
    if let Some(t) = target {
        spec.target.object = t.to_string();
        // A renamed target must not share the preset's NORAD id, or readers would still group
        // it with the original (NORAD_ID is tried before OBJECT).
        spec.target.norad_id = None;
    }
    let started = Instant::now();
    let pass = sim::simulate(&spec);
    let written = sim::write_pass(&pass, out, format)
        .with_context(|| format!("writing the simulated pass to {}", out.display()))?;
    println!(
        "simulated {} pass ({} frames, {}x{}, seed {}) into {} in {:.2} s",
        preset,
        pass.frames.len(),
        spec.width,
        spec.height,
        seed,
        out.display(),
        started.elapsed().as_secs_f64()
    );
    println!("  frames: {}  truth: {}", written.frame_files.len(), written.truth_json.display());
    Ok(())
}
