//! `satd study [--preset NAME] [--out DIR]`: the paper's preprocessing experiment (Tables 3–5) on a
//! simulated pass, every chain trained with the same small budget, written as a markdown table in
//! the paper's layout (transformation, PSNR, SSIM per dataset, plus time) and CSV.
//!
//! The budget is `[study]`-like defaults set here (a short run per chain so the 23 runs on one
//! preset take about ten minutes on 2 cores), overridden by `--set train.*|preprocess.*|eval.*`.
//! `--preset tiny` is the quick mode for tests. The chains are `bench::study::runs`.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::anyhow;

use super::bench::{apply_overrides, folder_pass, stage_overrides};
use super::{load_config, Failure, Globals};
use crate::bench::configs::patched;
use crate::bench::report::{self, BenchRow};
use crate::bench::{self, study};
use crate::sim::Preset;

/// The per-run budget, as patches over the trainer's defaults read at run time.
const STUDY_BUDGET: &str = r#"
train = { max_steps = 800, train_resolution = 32, grid_resolution = 48, sweep_search_deg = [], time_budget_s = 30.0 }
preprocess = { size = 128 }
eval = { steps = 60, rays_per_step = 1024 }
"#;

pub fn run(globals: &Globals, preset: Option<String>, out: Option<PathBuf>) -> Result<(), Failure> {
    run_with(globals, preset, &[], out)
}

/// `frames`: folders of frames to study besides (or, with no preset, instead of) the simulator.
pub fn run_with(
    globals: &Globals,
    preset: Option<String>,
    frames: &[PathBuf],
    out: Option<PathBuf>,
) -> Result<(), Failure> {
    let out = out.unwrap_or_else(|| PathBuf::from("study-results"));
    let config = load_config(globals)?;
    let mut base = config.pipeline();
    base.checkpoint_dir = None;
    let budget: toml::Table = toml::from_str(STUDY_BUDGET).map_err(|e| Failure::failed(anyhow!(e)))?;
    let section = |name: &str| budget.get(name).and_then(|v| v.as_table()).cloned().unwrap_or_default();
    base.train = patched(&base.train, &section("train")).map_err(|e| Failure::failed(anyhow!(e)))?;
    base.preprocess = patched(&base.preprocess, &section("preprocess")).map_err(|e| Failure::failed(anyhow!(e)))?;
    base.eval = patched(&base.eval, &section("eval")).map_err(|e| Failure::failed(anyhow!(e)))?;
    apply_overrides(&mut base, &stage_overrides(globals)?)?;
    let is_tiny = preset.as_deref().is_some_and(|p| p.eq_ignore_ascii_case("tiny"));
    if is_tiny {
        // 32×32 frames: keep the crop at the frame's own scale.
        base.preprocess.size = base.preprocess.size.min(32);
        base.train.train_resolution = base.train.train_resolution.min(32);
    }

    let mut passes = Vec::new();
    if preset.is_some() || frames.is_empty() {
        let p: Preset = preset.as_deref().unwrap_or("reference").parse().map_err(Failure::usage)?;
        passes.push(bench::simulated_pass(p, 0));
    }
    for dir in frames {
        passes.push(folder_pass(dir, &config.reader)?);
    }
    let datasets: Vec<String> = passes.iter().map(|p| p.label.clone()).collect();

    let runs = study::runs();
    let started = Instant::now();
    let mut rows = Vec::new();
    for pass in &passes {
        for run in &runs {
            let mut cfg = base.clone();
            cfg.preprocess.chain = run.chain.clone();
            let row = match bench::run_case(&cfg, pass, 0) {
                Ok(res) => {
                    let l = res.last().cloned().unwrap_or_default();
                    eprintln!(
                        "[{:6.1} s] {} / {}: PSNR {} dB in {:.1} s",
                        started.elapsed().as_secs_f64(),
                        pass.label,
                        run.label,
                        l.psnr_vs_truth.or(l.psnr_vs_frame).map_or("–".into(), |p| format!("{p:.2}")),
                        res.preprocess_s + res.train_wall_s
                    );
                    BenchRow {
                        pass: pass.label.clone(),
                        config: run.label.clone(),
                        status: "ok".into(),
                        result: Some(res),
                    }
                }
                Err(e) => {
                    eprintln!(
                        "[{:6.1} s] {} / {}: failed: {e}",
                        started.elapsed().as_secs_f64(),
                        pass.label,
                        run.label
                    );
                    BenchRow {
                        pass: pass.label.clone(),
                        config: run.label.clone(),
                        status: format!("failed: {e}"),
                        result: None,
                    }
                }
            };
            rows.push(row);
        }
    }
    let table = study::table_markdown(&runs, &datasets, &rows);
    let md = format!(
        "# satd study: the paper's transforms on {}\n\nEach chain trained with the same budget ({} steps max, {} s max, \
         training resolution {}, crop size {}). PSNR/SSIM: held-out frames after the pose fit, against the clean truth when \
         the pass has one, else against the noisy frame. Time: preprocessing + training, seconds.\n\n{table}",
        datasets.join(", "),
        base.train.max_steps,
        base.train.time_budget_s,
        base.train.train_resolution,
        base.preprocess.size
    );
    let files = report::write_all(
        &out,
        &[("study.md", md.clone()), ("study.csv", study::table_csv(&runs, &datasets, &rows))],
        &[],
    )
    .map_err(Failure::failed)?;
    println!("{md}");
    for f in files {
        println!("wrote {}", f.display());
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The study's quick mode: the tiny preset with a token budget still writes every row.
    #[test]
    fn the_tiny_study_writes_the_table_in_the_papers_layout() {
        let out = std::env::temp_dir().join(format!("satd-study-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&out);
        let globals = Globals {
            overrides: vec!["train.max_steps=15".into(), "eval.steps=5".into(), "train.rays_per_step=128".into()],
            ..Globals::default()
        };
        run(&globals, Some("tiny".into()), Some(out.clone())).map_err(|f| f.error).unwrap();
        let md = std::fs::read_to_string(out.join("study.md")).unwrap();
        let csv = std::fs::read_to_string(out.join("study.csv")).unwrap();
        let _ = std::fs::remove_dir_all(&out);
        assert!(
            md.contains(
                "| transformation | tiny PSNR | tiny SSIM | tiny PSNR in mask | tiny PSNR vs frame | tiny SSIM vs frame | tiny time s |"
            ),
            "{md}"
        );
        assert_eq!(csv.lines().count(), 1 + study::runs().len(), "{csv}");
        assert!(md.contains("| table 5 | gaussian blur, max filter, denoise |"), "{md}");
    }
}
