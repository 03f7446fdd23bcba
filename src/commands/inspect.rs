//! `satd inspect FILE... [--json]`: shape, sample type, masked count, statistics of valid pixels,
//! all parsed metadata, and the ephemeris geometry of every frame, per file. Any unreadable file
//! makes the exit code 3, with a one-line reason each.
//!
//! The geometry is what a pass's cameras would start from: the inspected frames are grouped into
//! passes as the catalog groups them (`group::into_passes` under the configured `[group]`), and
//! each pass goes through `ephemeris::pass_ephemeris` with the configured `[ephemeris]` attitude,
//! image orientation, TLE age limit and `tle_catalog`. Grouping matters because the site may come
//! from another frame of the pass, an inertial attitude is fixed at the pass's middle frame, and
//! the aspect sweep is a property of the pass. Per frame the report gives aspect, phase, range,
//! elevation and the TLE age; per file the TLE (NORAD id, source, epoch), the site and the pass.
//!
//! When the geometry cannot be computed (no TLE, no site, no time, TLE too old, unreadable TLE
//! catalog, ...) the file's `ephemeris` object says why, with a stable `reason_code` beside the
//! message; that never changes the exit code, which only says whether the files could be read.
//! Deliberately not here: the `ephemeris.start` decision (the geometry is shown even when training
//! would not use it) and any choice of TLE from the network.

use std::collections::BTreeSet;
use std::path::PathBuf;

use serde::Serialize;

use super::{exit, Failure, Globals};
use crate::config::Config;
use crate::ephemeris::{self, Attitude, EphemerisError, ImageUp, Observer, ViewGeometry};
use crate::frame::FrameMeta;
use crate::group::{self, GroupConfig, GroupInput};
use crate::ingest::{self, InspectReport, ReaderConfig};
use crate::time::UtcTime;

/// One element of `inspect --json`: the ingest report (`InspectReport`'s keys, unchanged) and the
/// ephemeris geometry of its frames.
#[derive(Serialize)]
struct FileReport<'a> {
    #[serde(flatten)]
    report: &'a InspectReport,
    ephemeris: &'a EphemerisReport,
}

/// A file's ephemeris geometry, or why there is none.
#[derive(Clone, Debug, Default, Serialize)]
struct EphemerisReport {
    /// True when every frame of the file has its geometry.
    available: bool,
    /// Stable name of the first failure (`no_tle`, `no_site`, `no_time`, `stale_tle`, `bad_tle`,
    /// `bad_site`, `mixed_tle`, `not_in_catalog`, `catalog_unreadable`, `propagation`,
    /// `unreadable_file`), `null` when available.
    reason_code: Option<&'static str>,
    reason: Option<String>,
    tle: Option<TleInfo>,
    site: Option<Observer>,
    attitude: Attitude,
    image_up: ImageUp,
    /// The pass the file's first frame with geometry belongs to.
    pass: Option<PassInfo>,
    /// One per frame with geometry, in file order.
    frames: Vec<FrameGeometry>,
}

impl EphemerisReport {
    /// Records a failure; the first one is kept (it names the earliest cause).
    fn fail(&mut self, code: &'static str, reason: String) {
        if self.reason.is_none() {
            self.reason_code = Some(code);
            self.reason = Some(reason);
        }
    }
}

#[derive(Clone, Debug, Serialize)]
struct TleInfo {
    norad_id: u64,
    /// The 3LE name line, when the TLE came from a catalog that has one.
    name: Option<String>,
    /// "TLE1/TLE2" (the headers) or "catalog".
    source: &'static str,
    epoch: UtcTime,
}

#[derive(Clone, Debug, Serialize)]
struct PassInfo {
    /// The id the catalog would give the pass; `null` for a frame that joins no pass (no target).
    id: Option<String>,
    n_frames: usize,
    n_files: usize,
    start: UtcTime,
    end: UtcTime,
    /// Widest angle between the body-frame lines of sight of two frames of the pass.
    aspect_sweep_deg: f64,
}

/// The scalar geometry of one frame (`ephemeris::ViewGeometry` without its vectors).
#[derive(Clone, Debug, Serialize)]
struct FrameGeometry {
    index_in_file: u32,
    time: UtcTime,
    /// Frame time minus TLE epoch.
    tle_age_days: f64,
    aspect_angle_deg: f64,
    aspect_azimuth_deg: f64,
    phase_angle_deg: f64,
    range_km: f64,
    elevation_deg: f64,
    azimuth_deg: f64,
    parallactic_angle_deg: f64,
    sunlit: bool,
}

impl FrameGeometry {
    fn new(index_in_file: u32, v: &ViewGeometry) -> Self {
        FrameGeometry {
            index_in_file,
            time: v.time,
            tle_age_days: v.tle_age_days,
            aspect_angle_deg: v.aspect_angle_deg,
            aspect_azimuth_deg: v.aspect_azimuth_deg,
            phase_angle_deg: v.phase_angle_deg,
            range_km: v.range_km,
            elevation_deg: v.elevation_deg,
            azimuth_deg: v.azimuth_deg,
            parallactic_angle_deg: v.parallactic_angle_deg,
            sunlit: v.sunlit,
        }
    }
}

pub fn run(globals: &Globals, files: &[PathBuf], json: bool) -> Result<(), Failure> {
    // The target keywords, grouping and ephemeris settings are configurable: the operator's file
    // when one is found, the built-in defaults otherwise.
    let config = super::load_config(globals)?;
    let reports: Vec<InspectReport> = files.iter().map(|f| ingest::inspect(f, &config.reader)).collect();
    let geometry = ephemeris_reports(&reports, &config);
    if json {
        let out: Vec<FileReport> =
            reports.iter().zip(&geometry).map(|(report, ephemeris)| FileReport { report, ephemeris }).collect();
        let text = serde_json::to_string_pretty(&out).map_err(|e| Failure::failed(anyhow::Error::from(e)))?;
        println!("{text}");
    } else {
        for (r, e) in reports.iter().zip(&geometry) {
            print_human(r, e);
        }
    }
    let bad: Vec<&InspectReport> = reports.iter().filter(|r| !r.ok).collect();
    for r in &bad {
        eprintln!("{}: {}", r.path.display(), r.reason.as_deref().unwrap_or("unreadable"));
    }
    if bad.is_empty() {
        Ok(())
    } else {
        Err(Failure {
            code: exit::BAD_INPUT,
            error: anyhow::anyhow!("{} of {} files are bad", bad.len(), reports.len()),
            already_reported: false,
        })
    }
}

/// Every frame's metadata of a readable file. The report keeps only the first frame's, which is
/// the whole story for single-frame files; a multi-frame file (SER video, cube) is read again.
fn frame_metas(r: &InspectReport, reader: &ReaderConfig) -> Result<Vec<FrameMeta>, String> {
    match (&r.meta, r.n_frames) {
        (Some(m), Some(1)) => Ok(vec![m.clone()]),
        _ => ingest::read_frames(&r.path, reader)
            .map(|frames| frames.into_iter().map(|f| f.meta).collect())
            .map_err(|e| e.reason()),
    }
}

/// The frames (indices into `frames`) of each pass among them, as the catalog would group them.
/// A frame that joins no pass (no time or no target) is a pass of its own, so that it still gets
/// its geometry, or the reason it has none.
fn passes_of(frames: &[(usize, FrameMeta)], cfg: &GroupConfig) -> Vec<(Option<String>, Vec<usize>)> {
    let inputs: Vec<GroupInput> = frames
        .iter()
        .enumerate()
        .map(|(i, (_, m))| GroupInput {
            frame_id: i as i64,
            // Content keys only serve duplicate detection, which inspecting does not want.
            sha256: i.to_string(),
            target: m.target.clone(),
            time: m.time,
        })
        .collect();
    let grouping = group::into_passes(&inputs, cfg);
    let mut passes: Vec<(Option<String>, Vec<usize>)> = grouping
        .passes
        .iter()
        .map(|p| (Some(p.id.as_str().to_string()), p.frame_ids.iter().map(|&id| id as usize).collect()))
        .collect();
    passes.extend(grouping.rejected.iter().map(|r| (None, vec![r.frame_id as usize])));
    passes
}

/// The ephemeris report of each file of `reports`, in order.
fn ephemeris_reports(reports: &[InspectReport], config: &Config) -> Vec<EphemerisReport> {
    let settings = &config.ephemeris;
    let geometry = settings.geometry();
    let mut out: Vec<EphemerisReport> = reports
        .iter()
        .map(|_| EphemerisReport { attitude: geometry.attitude, image_up: geometry.image_up, ..Default::default() })
        .collect();

    let mut frames: Vec<(usize, FrameMeta)> = Vec::new();
    for (file_idx, r) in reports.iter().enumerate() {
        if !r.ok {
            out[file_idx].fail("unreadable_file", "the file could not be read (see its reason)".to_string());
            continue;
        }
        match frame_metas(r, &config.reader) {
            Ok(metas) => frames.extend(metas.into_iter().map(|m| (file_idx, m))),
            Err(reason) => out[file_idx].fail("unreadable_file", reason),
        }
    }

    // Read once for all passes; only a pass without TLE1/TLE2 needs it, so an unreadable catalog
    // is reported there rather than for every file.
    let catalog: Result<Option<String>, String> = match &settings.tle_catalog {
        None => Ok(None),
        Some(path) => std::fs::read_to_string(path)
            .map(Some)
            .map_err(|e| format!("the TLE catalog {} cannot be read: {e}", path.display())),
    };
    let catalog_text = catalog.as_ref().ok().and_then(|c| c.as_deref());

    for (pass_id, members) in passes_of(&frames, &config.group) {
        let metas: Vec<FrameMeta> = members.iter().map(|&i| frames[i].1.clone()).collect();
        match ephemeris::pass_ephemeris(&metas, catalog_text, &geometry) {
            Ok(p) => {
                let files: BTreeSet<usize> = members.iter().map(|&i| frames[i].0).collect();
                let pass = PassInfo {
                    id: pass_id,
                    n_frames: p.views.len(),
                    n_files: files.len(),
                    start: p.views.iter().map(|v| v.time).min().unwrap_or(p.tle.epoch),
                    end: p.views.iter().map(|v| v.time).max().unwrap_or(p.tle.epoch),
                    aspect_sweep_deg: p.aspect_sweep_deg,
                };
                let tle = TleInfo {
                    norad_id: p.tle.norad_id,
                    name: p.tle.name.clone(),
                    source: p.tle_source,
                    epoch: p.tle.epoch,
                };
                for (&i, view) in members.iter().zip(&p.views) {
                    let (file_idx, meta) = &frames[i];
                    let r = &mut out[*file_idx];
                    r.tle.get_or_insert_with(|| tle.clone());
                    r.site.get_or_insert(p.observer);
                    r.pass.get_or_insert_with(|| pass.clone());
                    r.frames.push(FrameGeometry::new(meta.index_in_file, view));
                }
            }
            Err(e) => {
                let (code, reason) = match (&e, &catalog) {
                    (EphemerisError::NoTle, Err(unreadable)) => ("catalog_unreadable", format!("{e}; {unreadable}")),
                    _ => (e.kind(), e.to_string()),
                };
                for &i in &members {
                    out[frames[i].0].fail(code, reason.clone());
                }
            }
        }
    }
    for r in &mut out {
        r.frames.sort_by_key(|f| f.index_in_file);
        r.available = r.reason.is_none() && !r.frames.is_empty();
    }
    out
}

fn print_human(r: &InspectReport, e: &EphemerisReport) {
    if !r.ok {
        println!("{}: BAD", r.path.display());
        return;
    }
    let dtype = r.dtype.map(|d| format!("{d:?}").to_lowercase()).unwrap_or_else(|| "?".into());
    println!(
        "{}: {}x{} {} frames={} hdu={} masked={} min={} max={} mean={}",
        r.path.display(),
        r.width.unwrap_or(0),
        r.height.unwrap_or(0),
        dtype,
        r.n_frames.unwrap_or(1),
        r.hdu.map_or("-".to_string(), |h| h.to_string()),
        r.n_masked.unwrap_or(0),
        fmt_num(r.min),
        fmt_num(r.max),
        fmt_num(r.mean),
    );
    let field = |name: &str, v: Option<String>| {
        if let Some(v) = v {
            println!("    {name:<12} {v}");
        }
    };
    if let Some(m) = &r.meta {
        field("time", m.time.map(|t| format!("{t} (from {})", m.time_source.as_deref().unwrap_or("?"))));
        field("mjd_obs", m.mjd_obs.map(|v| format!("{v}")));
        field("target", m.target.as_ref().map(|t| format!("{t} (from {})", m.target_key.as_deref().unwrap_or("?"))));
        field("exposure_s", m.exposure_s.map(|v| format!("{v}")));
        field("telescope", m.telescope.clone());
        field("instrument", m.instrument.clone());
        field(
            "site",
            m.site.map(|s| {
                let elev = s.elev_m.map_or("not given".to_string(), |e| format!("{e} m"));
                format!("lat {}° lon {}° elev {elev}", s.lat_deg, s.lon_deg)
            }),
        );
        field("obsgeo_m", m.obsgeo_m.map(|p| format!("{} {} {}", p[0], p[1], p[2])));
        field("pixel_scale", m.pixel_scale_arcsec.map(|v| format!("{v} arcsec/px")));
        field("fov_deg", m.fov_deg.map(|v| format!("{v}")));
        for w in &m.warnings {
            println!("    warning      {w}");
        }
    }
    if let (Some(tle), Some(site)) = (&e.tle, &e.site) {
        field(
            "ephemeris",
            Some(format!(
                "NORAD {}{} from {}, epoch {}; site {:.4}° {:.4}° {:.0} m; attitude {}, image up {}",
                tle.norad_id,
                tle.name.as_ref().map_or(String::new(), |n| format!(" ({n})")),
                tle.source,
                tle.epoch,
                site.lat_deg,
                site.lon_deg,
                site.height_m,
                config_name(&e.attitude),
                config_name(&e.image_up),
            )),
        );
    }
    if let Some(p) = &e.pass {
        field(
            "pass",
            Some(format!(
                "{}: {} frame(s) in {} file(s), {} to {}, aspect sweep {:.1}°",
                p.id.as_deref().unwrap_or("(no target: this frame alone)"),
                p.n_frames,
                p.n_files,
                p.start,
                p.end,
                p.aspect_sweep_deg
            )),
        );
    }
    for f in &e.frames {
        field(
            &format!("frame {}", f.index_in_file),
            Some(format!(
                "aspect {:.2}° (az {:.1}°) phase {:.2}° range {:.1} km elevation {:.2}° TLE age {:.3} d{}",
                f.aspect_angle_deg,
                f.aspect_azimuth_deg,
                f.phase_angle_deg,
                f.range_km,
                f.elevation_deg,
                f.tle_age_days,
                if f.sunlit { "" } else { " (in the Earth's shadow)" }
            )),
        );
    }
    if let Some(reason) = &e.reason {
        field("ephemeris", Some(format!("unavailable ({}): {reason}", e.reason_code.unwrap_or("?"))));
    }
}

/// A settings value as the configuration file spells it ("nadir", "celestial_north").
fn config_name<T: Serialize>(value: &T) -> String {
    serde_json::to_value(value).ok().and_then(|v| v.as_str().map(str::to_string)).unwrap_or_default()
}

fn fmt_num(v: Option<f64>) -> String {
    v.map_or("-".to_string(), |v| format!("{v:.6}"))
}
