//! `satd bench [--quick] [--out DIR]`: trains each configuration of a TOML list
//! (`config/bench.toml`, `config/bench-quick.toml` with `--quick`, both built in) on simulated
//! passes and any given folder of frames, and writes time against error as CSV, markdown and PNG
//! charts, plus the skips table (what each skip saves and costs). `--stress` runs the numerical
//! stress suite, long cases included, instead.
//!
//! Settings layer in this order: built-in defaults (or `--config`), `[bench]` of the list, the
//! configuration's own patch, then the operator's `--set train.*|preprocess.*|eval.*`, so a
//! `--set` always wins. The measuring itself is `bench::run_case`.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{anyhow, Context};

use super::{load_config, Failure, Globals};
use crate::bench::configs::{BackendChoice, BenchFile};
use crate::bench::report::{self, BenchRow, SkipRow};
use crate::bench::{self, stress, PassData};
use crate::pipeline::PipelineConfig;
use crate::sim::Preset;
use crate::truth::load_truth;

const FULL_LIST: &str = include_str!("../../config/bench.toml");
const QUICK_LIST: &str = include_str!("../../config/bench-quick.toml");

/// Everything `satd bench` can be asked for.
#[derive(Clone, Debug, Default)]
pub struct BenchArgs {
    pub quick: bool,
    pub out: Option<PathBuf>,
    /// Another configuration list instead of the built-in one.
    pub configs: Option<PathBuf>,
    /// Folders of frames to benchmark on besides the simulated presets.
    pub frames: Vec<PathBuf>,
    /// Run the stress suite (long cases included) instead of the configurations.
    pub stress: bool,
    /// Simulated presets to run instead of the list's `[bench].presets` (empty: the list's).
    pub presets: Vec<String>,
}

/// `--set section.key=value` for the stage sections, as patches applied after the list's.
pub(crate) fn stage_overrides(globals: &Globals) -> Result<Vec<(String, String, toml::Value)>, Failure> {
    let mut out = Vec::new();
    for text in &globals.overrides {
        let (key, value) =
            text.split_once('=').ok_or_else(|| Failure::usage(anyhow!("--set {text}: expected section.key=value")))?;
        let Some((section, field)) = key.trim().split_once('.') else {
            continue;
        };
        if !matches!(section, "train" | "preprocess" | "eval") {
            continue;
        }
        let v = value.trim();
        let value = toml::from_str::<toml::Table>(&format!("v = {v}"))
            .ok()
            .and_then(|mut t| t.remove("v"))
            .unwrap_or_else(|| toml::Value::String(v.to_string()));
        out.push((section.to_string(), field.trim().to_string(), value));
    }
    Ok(out)
}

/// Applies `stage_overrides` to a configuration.
pub(crate) fn apply_overrides(
    cfg: &mut PipelineConfig,
    overrides: &[(String, String, toml::Value)],
) -> Result<(), Failure> {
    use crate::bench::configs::patched;
    for (section, key, value) in overrides {
        let mut t = toml::Table::new();
        t.insert(key.clone(), value.clone());
        let e = |why: String| Failure::usage(anyhow!("--set {section}.{key}: {why}"));
        match section.as_str() {
            "train" => cfg.train = patched(&cfg.train, &t).map_err(e)?,
            "preprocess" => cfg.preprocess = patched(&cfg.preprocess, &t).map_err(e)?,
            _ => cfg.eval = patched(&cfg.eval, &t).map_err(e)?,
        }
    }
    cfg.train.validate().map_err(Failure::usage)
}

/// Reads a folder of frames (and its `truth/` when it came from `satd simulate`).
pub(crate) fn folder_pass(dir: &Path, reader: &crate::ingest::ReaderConfig) -> Result<PassData, Failure> {
    let mut files: Vec<PathBuf> = std::fs::read_dir(dir)
        .with_context(|| format!("reading {}", dir.display()))
        .map_err(Failure::bad_input)?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.is_file() && !p.file_name().is_some_and(|n| n.to_string_lossy().starts_with('.')))
        .collect();
    files.sort();
    if files.is_empty() {
        return Err(Failure::bad_input(anyhow!("{}: no frame files", dir.display())));
    }
    let (frames, names) = super::train::read_pass_files(&files, reader)?;
    let truth_dir = dir.join("truth");
    let truth = if truth_dir.join("truth.json").is_file() {
        Some(load_truth(&truth_dir).map_err(Failure::bad_input)?)
    } else {
        None
    };
    let label = dir.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_else(|| "frames".into());
    Ok(PassData { label, frames, names, truth })
}

pub fn run(globals: &Globals, quick: bool, out: Option<PathBuf>) -> Result<(), Failure> {
    run_with(globals, &BenchArgs { quick, out, ..BenchArgs::default() })
}

pub fn run_with(globals: &Globals, args: &BenchArgs) -> Result<(), Failure> {
    let out =
        args.out.clone().unwrap_or_else(|| PathBuf::from(if args.stress { "bench-stress" } else { "bench-results" }));
    if args.stress {
        return run_stress(&out);
    }
    let config = load_config(globals)?;
    let mut base = config.pipeline();
    base.checkpoint_dir = None;
    let overrides = stage_overrides(globals)?;
    let (text, origin) = match &args.configs {
        Some(p) => (
            std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display())).map_err(Failure::usage)?,
            p.display().to_string(),
        ),
        None if args.quick => (QUICK_LIST.to_string(), "built-in config/bench-quick.toml".to_string()),
        None => (FULL_LIST.to_string(), "built-in config/bench.toml".to_string()),
    };
    let mut list = BenchFile::parse(&text, &origin).map_err(Failure::usage)?;
    if !args.presets.is_empty() {
        list.bench.presets.clone_from(&args.presets);
    }

    let mut passes = Vec::new();
    for name in &list.bench.presets {
        let preset: Preset = name.parse().map_err(Failure::usage)?;
        passes.push(bench::simulated_pass(preset, list.bench.seed));
    }
    for dir in &args.frames {
        passes.push(folder_pass(dir, &config.reader)?);
    }

    let started = Instant::now();
    let mut rows = Vec::new();
    let mut hash_s = Vec::new();
    for pass in &passes {
        for entry in &list.configs {
            let mut cfg = list.pipeline_for(entry, &base, &origin).map_err(Failure::usage)?;
            apply_overrides(&mut cfg, &overrides)?;
            let row = |status: String, result| BenchRow {
                pass: pass.label.clone(),
                config: entry.name.clone(),
                status,
                result,
            };
            let gpu_row = entry.backend == BackendChoice::Gpu;
            if gpu_row {
                // A hardware GPU, or the adapter the base config names (e.g. llvmpipe); where
                // there is none the row says so instead of timing the CPU under a GPU label.
                cfg.train.backend = crate::train::BackendChoice::Gpu;
            }
            match bench::run_case(&cfg, pass, entry.samples.unwrap_or(list.bench.samples)) {
                Ok(res) => {
                    let l = res.last().cloned().unwrap_or_default();
                    eprintln!(
                        "[{:6.1} s] {} / {}: {} steps, {:.1} s training, PSNR truth {} dB",
                        started.elapsed().as_secs_f64(),
                        pass.label,
                        entry.name,
                        res.steps,
                        res.train_wall_s,
                        l.psnr_vs_truth.or(l.psnr_vs_frame).map_or("–".into(), |p| format!("{p:.2}"))
                    );
                    if entry.name == list.configs[0].name {
                        hash_s.push((
                            pass.label.clone(),
                            bench::input_hash_seconds(&pass.frames, &cfg),
                            res.preprocess_s + res.train_wall_s,
                        ));
                    }
                    rows.push(row("ok".into(), Some(res)));
                }
                Err(e) => {
                    let status = if gpu_row { format!("no GPU run: {e}") } else { format!("failed: {e}") };
                    eprintln!("[{:6.1} s] {} / {}: {status}", started.elapsed().as_secs_f64(), pass.label, entry.name);
                    rows.push(row(status, None));
                }
            }
            write_results(&out, &origin, &list, &passes, &rows, &hash_s)?;
        }
    }

    let md = write_results(&out, &origin, &list, &passes, &rows, &hash_s)?;
    println!("{md}");
    println!("wrote {}", out.display());
    Ok(())
}

/// Writes every file of the bench from the rows so far (called after each row, so an interrupted
/// bench still leaves its finished rows); returns the markdown.
fn write_results(
    out: &Path,
    origin: &str,
    list: &BenchFile,
    passes: &[PassData],
    rows: &[BenchRow],
    hash_s: &[(String, f64, f64)],
) -> Result<String, Failure> {
    let skips: Vec<SkipRow> = passes
        .iter()
        .flat_map(|p| {
            list.configs.iter().filter_map(move |c| {
                Some(SkipRow {
                    skip: c.skip.clone().unwrap_or_else(|| c.name.clone()),
                    with: c.skip_of.clone()?,
                    without: c.name.clone(),
                    pass: p.label.clone(),
                })
            })
        })
        .collect();
    let results = report::results_markdown(rows);
    let skips_md = report::skips_markdown(&skips, rows, hash_s);
    let md = format!(
        "# satd bench ({origin})\n\nTimes are training wall time with held-out evaluations excluded; PSNR/SSIM are held-out \
         frames after the test-time pose fit, against the clean truth (\"truth\") and the noisy frame (\"frame\").\n\n\
         ## Results\n\n{results}\n## Skips of work a scene does not need\n\nTime saved = (preprocess + train) without the skip − with it; error cost = PSNR without − PSNR with.\n\n{skips_md}"
    );
    let json = serde_json::to_string_pretty(rows).map_err(|e| Failure::failed(anyhow!(e)))?;
    report::write_all(
        out,
        &[("samples.csv", report::samples_csv(rows)), ("results.md", md.clone()), ("results.json", json)],
        &report::charts(rows),
    )
    .map_err(Failure::failed)?;
    Ok(md)
}

/// The stress suite, long cases included: a table on stdout and `stress.md` in `out`.
fn run_stress(out: &Path) -> Result<(), Failure> {
    let scratch = out.join("scratch");
    let mut md = String::from("| case | outcome | time s |\n|---|---|---:|\n");
    let mut broken = 0;
    for case in stress::cases(true) {
        let (outcome, seconds) = stress::run(&case, &scratch);
        broken += usize::from(!outcome.is_acceptable());
        let line = format!("| {} | {} | {seconds:.1} |\n", case.name, stress::describe(&outcome).replace('|', "/"));
        eprint!("{line}");
        md.push_str(&line);
    }
    let _ = std::fs::remove_dir_all(&scratch);
    report::write_all(out, &[("stress.md", md.clone())], &[]).map_err(Failure::failed)?;
    println!("{md}");
    if broken > 0 {
        return Err(Failure::failed(anyhow!("{broken} stress case(s) broke")));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn set_overrides_win_over_the_list_and_typos_are_usage_errors() {
        let globals =
            Globals { overrides: vec!["train.max_steps=17".into(), "log.format=json".into()], ..Globals::default() };
        let list = BenchFile::parse(QUICK_LIST, "quick").unwrap();
        let mut cfg = list.pipeline_for(&list.configs[0], &PipelineConfig::default(), "quick").unwrap();
        apply_overrides(&mut cfg, &stage_overrides(&globals).unwrap()).unwrap();
        assert_eq!(cfg.train.max_steps, 17);
        let bad = Globals { overrides: vec!["train.max_stpes=17".into()], ..Globals::default() };
        let err = apply_overrides(&mut cfg, &stage_overrides(&bad).unwrap()).err().unwrap();
        assert_eq!(err.code, crate::commands::exit::USAGE);
    }
}
