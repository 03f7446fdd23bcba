//! The paper's preprocessing experiment (Tables 3–5) on the simulator or a user's pass: the
//! control (calibrate + crop + center + resize), calibration alone (Table 3's "without"), each
//! photometric and geometric transform alone after the control (Table 4), and denoise, max
//! filter and Gaussian blur in every order (Table 5), all trained with one budget.
//!
//! This module only names the chains and lays out the table; `commands::study` runs them through
//! `bench::run_case`. The paper's crop, center and resize are one step here
//! (`crop_center_resize`, the control), so its "crop/center/resize" row is the control row.

use crate::bench::report::BenchRow;
use crate::preprocess::STEP_NAMES;

/// The control chain every study row starts from.
pub const CONTROL: &str = "calibrate,crop_center_resize";

/// Steps that make up the control (or are folded into it) and so are not studied singly.
const CONTROL_STEPS: [&str; 5] = ["calibrate", "crop_center_resize", "crop", "center", "resize"];

/// The transforms evaluated singly after the control: every chain step but the control's, in
/// `STEP_NAMES` order, which is Table 4's.
pub fn single_transforms() -> impl Iterator<Item = &'static str> {
    STEP_NAMES.iter().copied().filter(|s| !CONTROL_STEPS.contains(s))
}

/// One study run: a label in the paper's words and the chain.
#[derive(Clone, Debug, PartialEq)]
pub struct StudyRun {
    pub group: &'static str,
    pub label: String,
    pub chain: Vec<String>,
}

fn split(chain: &str) -> Vec<String> {
    chain.split(',').map(|s| s.trim().to_string()).filter(|s| !s.is_empty()).collect()
}

/// Every permutation of `items`, in lexicographic order of positions.
fn permutations(items: &[&'static str]) -> Vec<Vec<&'static str>> {
    if items.len() <= 1 {
        return vec![items.to_vec()];
    }
    let mut out = Vec::new();
    for i in 0..items.len() {
        let mut rest = items.to_vec();
        let first = rest.remove(i);
        for mut p in permutations(&rest) {
            p.insert(0, first);
            out.push(p);
        }
    }
    out
}

/// The study's runs: 1 without the control, the control, 15 single transforms, 6 orders of
/// denoise + max filter + blur, and the recommended denoise + blur (23 in all).
pub fn runs() -> Vec<StudyRun> {
    let mut runs = vec![
        StudyRun { group: "table 3", label: "none (calibrate only)".into(), chain: split("calibrate") },
        StudyRun { group: "table 3/4", label: "crop/center/resize (control)".into(), chain: split(CONTROL) },
    ];
    for t in single_transforms() {
        runs.push(StudyRun { group: "table 4", label: t.replace('_', " "), chain: split(&format!("{CONTROL},{t}")) });
    }
    for order in permutations(&["denoise", "max_filter", "gaussian_blur"]) {
        let label = order.iter().map(|s| s.replace('_', " ")).collect::<Vec<_>>().join(", ");
        runs.push(StudyRun { group: "table 5", label, chain: split(&format!("{CONTROL},{}", order.join(","))) });
    }
    runs.push(StudyRun {
        group: "table 5",
        label: "denoise, gaussian blur (recommended)".into(),
        chain: split(&format!("{CONTROL},denoise,gaussian_blur")),
    });
    runs
}

/// The table in the paper's layout: transformation, then PSNR and SSIM per dataset (against the
/// clean truth where the pass has one, else against the noisy held-out frame), PSNR inside the
/// object mask, then PSNR/SSIM against the *preprocessed* held-out frame (the paper's protocol:
/// a photometric transform such as `negative` changes the target itself, so only this pair is
/// comparable with the paper; the truth columns say whether the satellite was learned), then time.
/// `rows` are keyed by `config` = run label and `pass` = dataset.
pub fn table_markdown(runs: &[StudyRun], datasets: &[String], rows: &[BenchRow]) -> String {
    let mut s = String::from("| group | transformation |");
    let mut rule = String::from("|---|---|");
    for d in datasets {
        s.push_str(&format!(
            " {d} PSNR | {d} SSIM | {d} PSNR in mask | {d} PSNR vs frame | {d} SSIM vs frame | {d} time s |"
        ));
        rule.push_str("---:|---:|---:|---:|---:|---:|");
    }
    s.push('\n');
    s.push_str(&rule);
    s.push('\n');
    for run in runs {
        s.push_str(&format!("| {} | {} |", run.group, run.label));
        for d in datasets {
            let r = rows.iter().find(|r| &r.pass == d && r.config == run.label);
            match r.and_then(|r| r.result.as_ref().and_then(|res| res.last().map(|l| (res, l)))) {
                Some((res, l)) => {
                    let psnr = l.psnr_vs_truth.or(l.psnr_vs_frame);
                    let ssim = l.ssim_vs_truth.or(l.ssim_vs_frame);
                    s.push_str(&format!(
                        " {} | {} | {} | {} | {} | {:.1} |",
                        psnr.map_or("–".into(), |v| format!("{v:.2}")),
                        ssim.map_or("–".into(), |v| format!("{v:.4}")),
                        l.psnr_mask_vs_truth.map_or("–".into(), |v| format!("{v:.2}")),
                        l.psnr_vs_frame.map_or("–".into(), |v| format!("{v:.2}")),
                        l.ssim_vs_frame.map_or("–".into(), |v| format!("{v:.4}")),
                        res.preprocess_s + res.train_wall_s
                    ));
                }
                None => s.push_str(&format!(" {} | | | | | |", r.map_or("–", |r| r.status.as_str()))),
            }
        }
        s.push('\n');
    }
    s
}

/// The same numbers as CSV, one line per (run, dataset).
pub fn table_csv(runs: &[StudyRun], datasets: &[String], rows: &[BenchRow]) -> String {
    let mut s = String::from("group,transformation,chain,dataset,status,psnr_vs_truth,ssim_vs_truth,psnr_mask_vs_truth,psnr_vs_frame,ssim_vs_frame,preprocess_s,train_wall_s,steps\n");
    let f = |v: Option<f64>| v.filter(|x| x.is_finite()).map_or(String::new(), |x| format!("{x:.5}"));
    for run in runs {
        for d in datasets {
            let Some(r) = rows.iter().find(|r| &r.pass == d && r.config == run.label) else {
                continue;
            };
            let chain = run.chain.join(";");
            match r.result.as_ref().and_then(|res| res.last().map(|l| (res, l))) {
                Some((res, l)) => s.push_str(&format!(
                    "{},{},{},{},{},{},{},{},{},{},{:.3},{:.3},{}\n",
                    run.group,
                    run.label.replace(',', ";"),
                    chain,
                    d,
                    r.status,
                    f(l.psnr_vs_truth),
                    f(l.ssim_vs_truth),
                    f(l.psnr_mask_vs_truth),
                    f(l.psnr_vs_frame),
                    f(l.ssim_vs_frame),
                    res.preprocess_s,
                    res.train_wall_s,
                    res.steps
                )),
                None => s.push_str(&format!(
                    "{},{},{},{},{},,,,,,,,\n",
                    run.group,
                    run.label.replace(',', ";"),
                    chain,
                    d,
                    r.status.replace(',', ";")
                )),
            }
        }
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::preprocess::Chain;

    #[test]
    fn the_study_has_every_order_and_every_chain_parses() {
        let runs = runs();
        assert_eq!(runs.len(), 2 + 15 + 6 + 1);
        let t5: Vec<_> = runs.iter().filter(|r| r.group == "table 5").map(|r| r.chain[2..].join(",")).collect();
        let mut unique = t5.clone();
        unique.sort();
        unique.dedup();
        assert_eq!(unique.len(), 7);
        assert!(t5.contains(&"gaussian_blur,max_filter,denoise".to_string()));
        for r in &runs {
            Chain::from_list(&r.chain).unwrap_or_else(|e| panic!("{}: {e}", r.label));
        }
    }
}
