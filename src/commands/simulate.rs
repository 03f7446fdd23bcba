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
    if let Some(line) = brightness_range(&pass.truth) {
        println!("  {line}");
    }
    Ok(())
}

/// How much the brightest noise-free object pixel changes along the pass: the figure that tells
/// a glinting pass from an evenly lit one. `None` for a pass without frames.
fn brightness_range(truth: &sim::Truth) -> Option<String> {
    let by_peak = |a: &&sim::TruthFrame, b: &&sim::TruthFrame| a.peak_signal_e.total_cmp(&b.peak_signal_e);
    let dimmest = truth.frames.iter().min_by(by_peak)?;
    let brightest = truth.frames.iter().max_by(by_peak)?;
    let range = if dimmest.peak_signal_e > 0.0 {
        format!("{:.1}x", brightest.peak_signal_e / dimmest.peak_signal_e)
    } else {
        "unbounded (a frame without the object)".to_string()
    };
    Some(format!(
        "brightest object pixel (noise-free): {:.0} e- in frame {} to {:.0} e- in frame {}, range {range}",
        dimmest.peak_signal_e, dimmest.frame_idx, brightest.peak_signal_e, brightest.frame_idx
    ))
}
