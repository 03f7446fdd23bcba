//! `satd inspect FILE... [--json]`: shape, sample type, masked count, statistics of valid pixels and
//! all parsed metadata per file, and for a frame whose header carries a TLE, a time and a site, the
//! geometry the ephemeris start would use (aspect, phase, range, elevation). Any bad file makes the
//! exit code 3, with a one-line reason each.

use std::path::PathBuf;

use super::{exit, Failure, Globals};
use crate::config::Config;
use crate::ingest::{self, InspectReport};

pub fn run(globals: &Globals, files: &[PathBuf], json: bool) -> Result<(), Failure> {
    // The target keyword list is configurable, so use the operator's file when one is found;
    // inspecting a file must not require a daemon installation, hence the fallback to defaults.
    let reader = match Config::locate(globals.config.as_deref()) {
        Ok(path) if path.is_file() || globals.config.is_some() => super::load_config(globals)?.reader,
        _ => Config::defaults().reader,
    };
    let reports: Vec<InspectReport> = files.iter().map(|f| ingest::inspect(f, &reader)).collect();
    if json {
        let text = serde_json::to_string_pretty(&reports).map_err(|e| Failure::failed(anyhow::Error::from(e)))?;
        println!("{text}");
    } else {
        for r in &reports {
            print_human(r);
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

fn print_human(r: &InspectReport) {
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
    if let Some(m) = &r.meta {
        let field = |name: &str, v: Option<String>| {
            if let Some(v) = v {
                println!("    {name:<12} {v}");
            }
        };
        field("time", m.time.map(|t| format!("{t} (from {})", m.time_source.as_deref().unwrap_or("?"))));
        field("mjd_obs", m.mjd_obs.map(|v| format!("{v}")));
        field("target", m.target.as_ref().map(|t| format!("{t} (from {})", m.target_key.as_deref().unwrap_or("?"))));
        field("exposure_s", m.exposure_s.map(|v| format!("{v}")));
        field("telescope", m.telescope.clone());
        field("instrument", m.instrument.clone());
        field("site", m.site.map(|s| format!("lat {} lon {} elev {:?}", s.lat_deg, s.lon_deg, s.elev_m)));
        field("pixel_scale", m.pixel_scale_arcsec.map(|v| format!("{v} arcsec/px")));
        field("fov_deg", m.fov_deg.map(|v| format!("{v}")));
        if m.tle.is_some() {
            // Default attitude (nadir) and mount (alt-az): what a pass would start from.
            let cfg = crate::ephemeris::EphemerisConfig::default();
            field(
                "ephemeris",
                Some(match crate::ephemeris::pass_ephemeris(std::slice::from_ref(m), None, &cfg) {
                    Ok(p) => {
                        let v = &p.views[0];
                        format!(
                            "NORAD {} aspect {:.2}° (az {:.1}°) phase {:.2}° range {:.1} km elevation {:.2}°{}",
                            p.tle.norad_id,
                            v.aspect_angle_deg,
                            v.aspect_azimuth_deg,
                            v.phase_angle_deg,
                            v.range_km,
                            v.elevation_deg,
                            if v.sunlit { "" } else { " (in the Earth's shadow)" }
                        )
                    }
                    Err(e) => format!("unavailable: {e}"),
                }),
            );
        }
        for w in &m.warnings {
            println!("    warning      {w}");
        }
    }
}

fn fmt_num(v: Option<f64>) -> String {
    v.map_or("-".to_string(), |v| format!("{v:.6}"))
}
