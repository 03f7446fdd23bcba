//! The light curve, the radiometry product: per frame, the measured object flux beside the
//! model's prediction of it, the learned gain and the ephemeris geometry, and the field's flux
//! along the novel-view trajectory, as CSV and a plot.

use std::path::{Path, PathBuf};

use super::{write_bytes, write_canvas, FrameAndRender, OutputError, VersionInputs};
use crate::frame::Frame;
use crate::plot::{self, Series};
use crate::train::camera::Camera;
use crate::train::render::render_view;

/// The header of `report/lightcurve.csv`; the comment lines above it state the units.
pub(super) const LIGHT_CURVE_COLUMNS: &str =
    "frame,name,heldout,utc,mjd,measured_flux,model_flux,gain,offset,phase_deg,aspect_deg,range_km";

/// `report/lightcurve.csv` (per frame: time, the measured object flux, the model's prediction of
/// it, the learned gain and offset, and the ephemeris geometry when known),
/// `report/lightcurve_novel.csv` (the field's flux along the novel-view trajectory, at the
/// training frames' median gain) and `report/lightcurve.png`.
///
/// Flux is the frame's calibrated intensity (above sky) summed over the crop window, in source
/// pixels: each model pixel counts (crop scale × frame width / model width)² source pixels, so
/// frames cropped at different scales compare. Measured and predicted are summed over the same
/// valid pixels; the prediction includes the frame's learned gain and offset, as training fitted.
pub(super) fn write_light_curve(
    dir: &Path,
    v: &VersionInputs,
    seen: &[FrameAndRender],
    trajectory: &[Camera],
    view_taus: &[f64],
    view_times: &[Option<crate::time::UtcTime>],
) -> Result<Vec<PathBuf>, OutputError> {
    let m = v.model;
    let (w, h) = (m.width, m.height);
    let source_px = |f: &Frame| f.meta.crop.map_or(1.0, |c| c.scale * f.width as f64 / w as f64);
    let mut csv = String::from(
        "# flux: calibrated intensity above sky summed over the crop window, per source pixel (ADU or e- as calibrated)\n\
         # model_flux: the model's render of the frame with its learned gain and offset; gain = exp(log_gain)\n",
    );
    csv.push_str(LIGHT_CURVE_COLUMNS);
    csv.push('\n');
    let (mut measured_pts, mut model_pts, mut gains) = (Vec::new(), Vec::new(), Vec::new());
    let fmt_opt = |x: Option<f64>, digits: usize| x.map(|x| format!("{x:.digits$}")).unwrap_or_default();
    for (i, (frame, fr)) in v.frames.iter().zip(seen).enumerate() {
        let area = source_px(frame).powi(2);
        let (mut measured, mut predicted) = (0.0f64, 0.0f64);
        for ((&p, &ok), &r) in fr.pixels.iter().zip(&fr.valid).zip(&fr.render.intensity) {
            if ok {
                measured += p as f64;
                predicted += r as f64 * m.intensity_scale;
            }
        }
        let (measured, predicted) = (measured * area, predicted * area);
        let a = m.appearance[i];
        let heldout = m.heldout.contains(&i);
        if !heldout {
            gains.push(a.log_gain.exp());
        }
        let time = frame.meta.time;
        let geo = v.metrics.geometry.get(i);
        let name = v.names.get(i).map(String::as_str).unwrap_or("");
        csv.push_str(&format!(
            "{i},{name},{heldout},{},{},{measured:.6e},{predicted:.6e},{:.6},{:.6e},{},{},{}\n",
            time.map(|t| t.to_iso()).unwrap_or_default(),
            fmt_opt(time.map(|t| t.mjd()), 8),
            a.log_gain.exp(),
            a.offset * m.intensity_scale,
            fmt_opt(geo.map(|g| g.phase_angle_deg), 3),
            fmt_opt(geo.map(|g| g.aspect_angle_deg), 3),
            fmt_opt(geo.map(|g| g.range_km), 3),
        ));
        let x = m.cameras.tau[i];
        measured_pts.push((x, measured));
        model_pts.push((x, predicted));
    }
    let mut files = vec![write_bytes(dir, "report/lightcurve.csv", csv.as_bytes())?];

    // The novel views: the field alone through each trajectory camera, at the training frames'
    // median gain (the gain absorbs exposure and transparency, which a novel view has no value of).
    gains.sort_by(f64::total_cmp);
    let gain = gains.get(gains.len() / 2).copied().unwrap_or(1.0);
    let mut scales: Vec<f64> = v.frames.iter().map(|f| source_px(f).powi(2)).collect();
    scales.sort_by(f64::total_cmp);
    let area = scales.get(scales.len() / 2).copied().unwrap_or(1.0);
    let mut novel = String::from(
        "# the field's flux through each novel-view camera at the training frames' median gain, summed as in lightcurve.csv\n\
         view,tau,utc,mjd,model_flux\n",
    );
    let mut novel_pts = Vec::new();
    for (k, ((cam, &tau), &time)) in trajectory.iter().zip(view_taus).zip(view_times).enumerate() {
        let view = render_view(m, cam, w, h);
        let flux = view.intensity.iter().map(|&c| c as f64).sum::<f64>() * m.intensity_scale * gain * area;
        novel.push_str(&format!(
            "{k},{tau:.6},{},{},{flux:.6e}\n",
            time.map(|t| t.to_iso()).unwrap_or_default(),
            fmt_opt(time.map(|t| t.mjd()), 8)
        ));
        novel_pts.push((tau, flux));
    }
    files.push(write_bytes(dir, "report/lightcurve_novel.csv", novel.as_bytes())?);
    let chart = plot::line_chart(
        &format!("{} light curve", v.metrics.pass_id),
        "pass time (tau)",
        "flux",
        &[
            Series { label: "measured".into(), points: measured_pts },
            Series { label: "model".into(), points: model_pts },
            Series { label: "novel views".into(), points: novel_pts },
        ],
        720,
        420,
    );
    write_canvas(&dir.join("report/lightcurve.png"), &chart)?;
    files.push(PathBuf::from("report/lightcurve.png"));
    Ok(files)
}

/// The time at τ = 0 and seconds per unit τ, by least squares over the frames whose header gave a
/// time (τ is the model's normalised frame time); `None` with fewer than two timed frames.
pub(super) fn time_of_tau(v: &VersionInputs) -> (Option<crate::time::UtcTime>, Option<f64>) {
    let m = v.model;
    let timed: Vec<(f64, crate::time::UtcTime)> = (0..v.frames.len().min(m.cameras.n_frames()))
        .filter_map(|i| v.frames[i].meta.time.map(|t| (m.cameras.tau[i], t)))
        .collect();
    let Some(&(_, first)) = timed.first() else { return (None, None) };
    let pts: Vec<(f64, f64)> = timed.iter().map(|&(tau, t)| (tau, t.seconds_since(first))).collect();
    let n = pts.len() as f64;
    let (mx, my) = (pts.iter().map(|p| p.0).sum::<f64>() / n, pts.iter().map(|p| p.1).sum::<f64>() / n);
    let sxx: f64 = pts.iter().map(|p| (p.0 - mx).powi(2)).sum();
    if pts.len() < 2 || sxx <= 0.0 {
        return (None, None);
    }
    let rate = pts.iter().map(|p| (p.0 - mx) * (p.1 - my)).sum::<f64>() / sxx;
    (first.checked_plus_seconds(my - rate * mx), Some(rate))
}
