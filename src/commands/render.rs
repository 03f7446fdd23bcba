//! `satd render MODEL --out DIR [--trajectory pass[:N[:EXTEND]]|frames]`: novel views and depth
//! maps from a model. `pass` (default) follows a smooth path through the learned poses and EXTEND
//! (fraction of the pass, default 0.25) beyond each end; `frames` renders every frame's learned
//! camera.

use std::path::Path;

use anyhow::Context;

use super::{eval::load_model_with_metadata, Failure};
use crate::outputs;
use crate::train::render::novel_trajectory;
use crate::train::Camera;

fn parse_trajectory(spec: &str, model: &crate::train::Model) -> Result<Vec<Camera>, Failure> {
    let bad = || Failure::usage(anyhow::anyhow!("--trajectory {spec}: expected pass[:N[:EXTEND]] or frames"));
    let mut parts = spec.split(':');
    match parts.next() {
        Some("frames") => Ok((0..model.cameras.n_frames()).map(|i| model.camera(i)).collect()),
        Some("pass") => {
            let n: usize = parts.next().map(|s| s.parse().map_err(|_| bad())).transpose()?.unwrap_or(48);
            let extend: f64 = parts.next().map(|s| s.parse().map_err(|_| bad())).transpose()?.unwrap_or(0.25);
            if n == 0 || n > 10_000 || !(0.0..=10.0).contains(&extend) {
                return Err(bad());
            }
            Ok(novel_trajectory(model, n, extend))
        }
        _ => Err(bad()),
    }
}

pub fn run(model_path: &Path, out: &Path, trajectory: Option<&str>) -> Result<(), Failure> {
    let (model, metadata) = load_model_with_metadata(model_path)?;
    let cameras = parse_trajectory(trajectory.unwrap_or("pass"), &model)?;
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let bytes = std::fs::read(model_path).with_context(|| format!("reading {}", model_path.display()))?;
    let provenance = outputs::FitsProvenance {
        model_sha256: Some(outputs::sha256_hex(&bytes)),
        pass_id: metadata.get("pass_id").cloned(),
        ..Default::default()
    };
    let mut files = outputs::write_views_and_depth(out, &model, &cameras, &provenance).map_err(Failure::failed)?;
    // The model file alone gives no pixel scale or range: the mesh is in box units.
    let pass_id = metadata.get("pass_id").map(String::as_str).unwrap_or("");
    files.extend(outputs::write_mesh_files(out, &model, None, pass_id).map_err(Failure::failed)?);
    println!("rendered {} views ({} files) into {}", cameras.len(), files.len(), out.display());
    Ok(())
}
