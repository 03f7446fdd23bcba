//! The benchmark's files: per-sample CSV, markdown tables (results, skips) and PNG charts of
//! error against training time, one line per configuration.
//!
//! Text is built by pure functions (tested on their own); `write_all` is the only IO here and
//! writes every file atomically through `outputs`. Missing numbers are empty CSV cells and "–"
//! in markdown, never NaN.

use std::path::{Path, PathBuf};

use crate::bench::CaseResult;
use crate::outputs::{self, OutputError};
use crate::plot::{line_chart, Series};

/// One row of a benchmark: a configuration on a pass, and what became of it.
#[derive(Clone, Debug, serde::Serialize)]
pub struct BenchRow {
    pub pass: String,
    pub config: String,
    /// "ok", "no GPU run: <reason>" (gpu rows without an adapter) or "failed: <reason>".
    pub status: String,
    pub result: Option<CaseResult>,
}

/// A measured skip: the configuration with the skip (`with`) against the one without.
#[derive(Clone, Debug, serde::Serialize)]
pub struct SkipRow {
    pub skip: String,
    pub with: String,
    pub without: String,
    pub pass: String,
}

fn cell(v: Option<f64>, digits: usize) -> String {
    v.filter(|x| x.is_finite()).map_or(String::new(), |x| format!("{x:.digits$}"))
}

fn md(v: Option<f64>, digits: usize) -> String {
    let c = cell(v, digits);
    if c.is_empty() {
        "–".into()
    } else {
        c
    }
}

/// Every sample of every row, one line each.
pub fn samples_csv(rows: &[BenchRow]) -> String {
    let mut s = String::from("pass,config,status,step,train_wall_s,eval_s,psnr_vs_truth,ssim_vs_truth,psnr_mask_vs_truth,psnr_vs_frame,ssim_vs_frame,rotation_error_deg,depth_error_rel\n");
    for r in rows {
        let status = r.status.replace([',', '\n'], ";");
        match &r.result {
            Some(res) => {
                for p in &res.samples {
                    s.push_str(&format!(
                        "{},{},{},{},{:.3},{:.3},{},{},{},{},{},{},{}\n",
                        r.pass,
                        r.config,
                        status,
                        p.step,
                        p.train_wall_s,
                        p.eval_s,
                        cell(p.psnr_vs_truth, 3),
                        cell(p.ssim_vs_truth, 5),
                        cell(p.psnr_mask_vs_truth, 3),
                        cell(p.psnr_vs_frame, 3),
                        cell(p.ssim_vs_frame, 5),
                        cell(p.rotation_error_deg, 4),
                        cell(p.depth_error_rel, 5)
                    ));
                }
            }
            None => s.push_str(&format!("{},{},{},,,,,,,,,,\n", r.pass, r.config, status)),
        }
    }
    s
}

/// The final numbers of each row as a markdown table.
pub fn results_markdown(rows: &[BenchRow]) -> String {
    let mut s = String::from(
        "| pass | config | status | steps | train s | prep s | samples/ray | PSNR truth | SSIM truth | PSNR mask | PSNR frame | SSIM frame | rot ° | depth % | stop |\n\
         |---|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---|\n",
    );
    for r in rows {
        match r.result.as_ref().and_then(|res| res.last().map(|l| (res, l))) {
            Some((res, l)) => s.push_str(&format!(
                "| {} | {} | {} | {} | {:.1} | {:.1} | {:.1} | {} | {} | {} | {} | {} | {} | {} | {:?} |\n",
                r.pass,
                r.config,
                r.status,
                res.steps,
                res.train_wall_s,
                res.preprocess_s,
                res.mean_samples_per_ray,
                md(l.psnr_vs_truth, 2),
                md(l.ssim_vs_truth, 4),
                md(l.psnr_mask_vs_truth, 2),
                md(l.psnr_vs_frame, 2),
                md(l.ssim_vs_frame, 4),
                md(l.rotation_error_deg, 2),
                md(l.depth_error_rel.map(|d| d * 100.0), 1),
                res.stop_reason
            )),
            None => s.push_str(&format!("| {} | {} | {} | | | | | | | | | | | | |\n", r.pass, r.config, r.status)),
        }
    }
    s
}

/// Time saved and error cost of each skip, from pairs of rows on the same pass. `hash_s`: the
/// measured cost of the unchanged-pass check (hashing the inputs), per pass label.
pub fn skips_markdown(skips: &[SkipRow], rows: &[BenchRow], hash_s: &[(String, f64, f64)]) -> String {
    let mut s = String::from(
        "| skip | pass | with skip (config) | without | train s with | train s without | time saved s | PSNR truth with | PSNR truth without | error cost dB |\n\
         |---|---|---|---|---:|---:|---:|---:|---:|---:|\n",
    );
    let find = |pass: &str, config: &str| {
        rows.iter().find(|r| r.pass == pass && r.config == config).and_then(|r| r.result.as_ref())
    };
    for k in skips {
        let (Some(a), Some(b)) = (find(&k.pass, &k.with), find(&k.pass, &k.without)) else {
            s.push_str(&format!("| {} | {} | {} | {} | – | – | – | – | – | – |\n", k.skip, k.pass, k.with, k.without));
            continue;
        };
        let pa = a.last().and_then(|l| l.psnr_vs_truth);
        let pb = b.last().and_then(|l| l.psnr_vs_truth);
        // Time: training plus preprocessing, since the denoise skip saves preprocessing time.
        let (ta, tb) = (a.train_wall_s + a.preprocess_s, b.train_wall_s + b.preprocess_s);
        s.push_str(&format!(
            "| {} | {} | {} | {} | {:.1} | {:.1} | {:.1} | {} | {} | {} |\n",
            k.skip,
            k.pass,
            k.with,
            k.without,
            ta,
            tb,
            tb - ta,
            md(pa, 2),
            md(pb, 2),
            md(pa.zip(pb).map(|(x, y)| y - x), 2)
        ));
    }
    for (pass, hash, full) in hash_s {
        s.push_str(&format!(
            "| unchanged pass (cost of hashing the inputs; a skipped reprocess costs this instead of the run) | {pass} | hash | full run | {hash:.4} | {full:.1} | {:.1} | – | – | 0 |\n",
            full - hash
        ));
    }
    s
}

/// One chart per pass and metric: metric against training seconds, one line per configuration.
pub fn charts(rows: &[BenchRow]) -> Vec<(String, crate::plot::Canvas)> {
    type Pick = fn(&crate::bench::Sample) -> Option<f64>;
    // (file key, title, short axis label: the chart draws it beside the title, so keep it short)
    let metrics: [(&str, &str, &str, Pick); 3] = [
        ("psnr_truth", "held-out PSNR vs clean truth", "dB", |s| s.psnr_vs_truth.or(s.psnr_vs_frame)),
        ("rotation", "rotation error after alignment", "deg", |s| s.rotation_error_deg),
        ("depth", "depth error, % of object size", "%", |s| s.depth_error_rel.map(|d| d * 100.0)),
    ];
    let mut passes: Vec<&str> = rows.iter().map(|r| r.pass.as_str()).collect();
    passes.dedup();
    let mut out = Vec::new();
    for pass in passes {
        for (key, label, unit, pick) in metrics {
            let series: Vec<Series> = rows
                .iter()
                .filter(|r| r.pass == pass)
                .filter_map(|r| {
                    let pts: Vec<(f64, f64)> = r
                        .result
                        .as_ref()?
                        .samples
                        .iter()
                        .filter_map(|s| pick(s).filter(|v| v.is_finite()).map(|v| (s.train_wall_s, v)))
                        .collect();
                    (!pts.is_empty()).then(|| Series { label: r.config.clone(), points: pts })
                })
                .collect();
            if series.is_empty() {
                continue;
            }
            let title = format!("{pass}: {label}");
            out.push((
                format!("{pass}_{key}.png"),
                line_chart(&title, "training wall time (s), evaluation excluded", unit, &series, 900, 560),
            ));
        }
    }
    out
}

/// Writes `name` = `text` pairs and the charts into `dir`; returns the paths written.
pub fn write_all(
    dir: &Path,
    texts: &[(&str, String)],
    charts: &[(String, crate::plot::Canvas)],
) -> Result<Vec<PathBuf>, OutputError> {
    std::fs::create_dir_all(dir).map_err(|e| OutputError::Write { path: dir.to_path_buf(), reason: e.to_string() })?;
    let mut files = Vec::new();
    for (name, text) in texts {
        outputs::write_bytes(dir, name, text.as_bytes())?;
        files.push(dir.join(name));
    }
    for (name, canvas) in charts {
        let path = dir.join(name);
        outputs::write_canvas(&path, canvas)?;
        files.push(path);
    }
    Ok(files)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::bench::Sample;
    use crate::train::StopReason;

    fn row(config: &str, psnr: f64, wall: f64) -> BenchRow {
        let sample = Sample { step: 10, train_wall_s: wall, psnr_vs_truth: Some(psnr), ..Sample::default() };
        BenchRow {
            pass: "reference".into(),
            config: config.into(),
            status: "ok".into(),
            result: Some(CaseResult {
                samples: vec![sample],
                preprocess_s: 1.0,
                steps: 10,
                train_wall_s: wall,
                stop_reason: StopReason::MaxSteps,
                mean_samples_per_ray: 3.0,
                rollbacks: 0,
                decisions: vec![],
            }),
        }
    }

    #[test]
    fn skip_rows_subtract_the_pair() {
        let rows = [row("grid", 30.0, 10.0), row("no-occ", 30.5, 25.0)];
        let skips = [SkipRow {
            skip: "occupancy".into(),
            with: "grid".into(),
            without: "no-occ".into(),
            pass: "reference".into(),
        }];
        let t = skips_markdown(&skips, &rows, &[]);
        // saved 25 - 10 = 15 s; cost 30.5 - 30 = 0.5 dB
        assert!(t.contains("| 11.0 | 26.0 | 15.0 | 30.00 | 30.50 | 0.50 |"), "{t}");
    }

    #[test]
    fn missing_numbers_are_blank_not_nan() {
        let mut r = row("grid", f64::NAN, 1.0);
        r.result.as_mut().unwrap().samples[0].psnr_vs_truth = Some(f64::NAN);
        let csv = samples_csv(&[r.clone()]);
        assert!(!csv.to_lowercase().contains("nan"), "{csv}");
        assert!(!results_markdown(&[r]).to_lowercase().contains("nan"));
    }
}
