//! `model.safetensors`: a `Model` to bytes and back, losslessly (field, cameras, appearance,
//! occupancy, both optimisers' moments; config, step and bookkeeping as string metadata), so a run
//! resumed from it continues the same curve. Pure: the caller writes the bytes atomically (a
//! temporary file renamed into place) and reads them back; this module never touches the filesystem. Little-endian tensors,
//! as safetensors specifies.

use std::collections::HashMap;

use safetensors::tensor::{Dtype, SafeTensors, TensorView};

use super::adam::AdamState;
use super::camera::{Camera, CameraKind, Pinhole, PINHOLE_INIT_DISTANCE};
use super::field::grid::{sh_coeffs, DenseGrid};
use super::field::mlp::{Mlp, MlpSpec};
use super::field::Field;
use super::model::{Appearance, CameraSet, Model, OptimState};
use super::occupancy::Occupancy;
use super::TrainConfig;

/// Value of the `format` metadata key; bumped when the layout changes.
pub const FORMAT: &str = "satd-model-3";

/// The format before the pinhole translation was counted from the orbiting centre
/// (`camera::Pinhole::centre`): read, with its pinhole translations converted.
const FORMAT_FIXED_CENTRE: &str = "satd-model-2";

#[derive(Debug, thiserror::Error)]
pub enum CheckpointError {
    #[error("not a safetensors file: {0}")]
    Parse(String),
    #[error("unsupported checkpoint format {0:?} (expected {FORMAT})")]
    Format(String),
    #[error("checkpoint is missing {0}")]
    Missing(String),
    #[error("checkpoint field {0} is malformed: {1}")]
    Malformed(String, String),
}

/// Pinhole translations of `FORMAT_FIXED_CENTRE` to the current convention: the centre was
/// trans + (0, 0, D) and is now the orbit point plus trans, so each frame keeps its camera.
fn convert_fixed_centre(cameras: &mut CameraSet) {
    for i in 0..cameras.n_frames() {
        let Camera::Pinhole(cam) = cameras.camera(i) else { continue };
        let orbit = Pinhole { trans: [0.0; 3], ..cam }.centre();
        let t = &mut cameras.per_frame[i];
        t[3] -= orbit[0];
        t[4] -= orbit[1];
        t[5] += PINHOLE_INIT_DISTANCE - orbit[2];
    }
}

fn f32_bytes(v: &[f32]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}

fn f64_bytes(v: &[f64]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}

struct Tensors(Vec<(String, Dtype, Vec<usize>, Vec<u8>)>);

impl Tensors {
    fn f32(&mut self, name: &str, shape: Vec<usize>, v: &[f32]) {
        self.0.push((name.into(), Dtype::F32, shape, f32_bytes(v)));
    }
    fn f64(&mut self, name: &str, shape: Vec<usize>, v: &[f64]) {
        self.0.push((name.into(), Dtype::F64, shape, f64_bytes(v)));
    }
}

/// A float from model metadata: decimal text, or (files written before decimal text) the
/// all-digit u64 bit pattern.
fn metadata_float(text: &str) -> Option<f64> {
    if !text.is_empty() && text.bytes().all(|b| b.is_ascii_digit()) {
        text.parse::<u64>().ok().map(f64::from_bits)
    } else {
        text.parse::<f64>().ok()
    }
}

/// Metadata key that marks a file written without the field's Adam moments
/// (`Model::to_published_bytes`).
const FIELD_MOMENTS_KEY: &str = "optim.field";
const FIELD_MOMENTS_OMITTED: &str = "omitted";

/// Whether `meta` (as `from_safetensors_bytes` returns it) is that of a file without the field's
/// Adam moments: such a model renders and evaluates exactly, but a run resumed from it would
/// restart the field's optimiser.
pub fn field_moments_omitted(meta: &HashMap<String, String>) -> bool {
    meta.get(FIELD_MOMENTS_KEY).is_some_and(|v| v == FIELD_MOMENTS_OMITTED)
}

impl Model {
    /// Serialise to safetensors bytes, everything a resumed run needs; `extra` metadata (e.g. pass
    /// id, input hashes) is stored beside the model's own keys (which win on a clash).
    pub fn to_safetensors_bytes(&self, extra: &HashMap<String, String>) -> Vec<u8> {
        self.serialise(extra, true)
    }

    /// Serialise a finished model for publishing: as `to_safetensors_bytes`, less the field's Adam
    /// moments. Those are two more copies of the field (on a 128³ grid of degree 2, 168 MB of the
    /// 252 MB) and only a resumed run reads them; rendering, evaluation and meshing do not, and
    /// the daemon resumes from its own checkpoints.
    pub fn to_published_bytes(&self, extra: &HashMap<String, String>) -> Vec<u8> {
        self.serialise(extra, false)
    }

    fn serialise(&self, extra: &HashMap<String, String>, field_moments: bool) -> Vec<u8> {
        let mut t = Tensors(Vec::new());
        let mut meta = extra.clone();
        match &self.field {
            Field::Grid(g) => {
                t.f32("field.grid", vec![g.res, g.res, g.res, g.channels], &g.values);
                meta.insert("field".into(), "grid".into());
                meta.insert("grid_res".into(), g.res.to_string());
            }
            Field::Mlp(m) => {
                for (i, l) in m.layers.iter().enumerate() {
                    t.f32(&format!("field.mlp.{i}.weight"), vec![l.n_in, l.n_out], &m.params[l.w..l.b]);
                    t.f32(&format!("field.mlp.{i}.bias"), vec![l.n_out], &m.params[l.b..l.b + l.n_out]);
                }
                meta.insert("field".into(), "mlp".into());
                let s = m.spec;
                meta.insert(
                    "mlp_spec".into(),
                    format!("{},{},{},{},{},{}", s.width, s.depth, s.skip, s.pos_freqs, s.dir_freqs, s.head_width),
                );
            }
        }
        let n = self.cameras.n_frames();
        t.f64("cameras.per_frame", vec![n, 6], self.cameras.per_frame.as_flattened());
        t.f64("cameras.sweep", vec![3], &self.cameras.sweep);
        t.f64("cameras.focal_a", vec![1], &[self.cameras.focal_a]);
        let flyby = if self.cameras.flyby { 1.0 } else { 0.0 };
        t.f64("cameras.flyby", vec![2], &[flyby, self.cameras.closest_tau]);
        t.f64("cameras.tau", vec![n], &self.cameras.tau);
        let app: Vec<f64> = self.appearance.iter().flat_map(|a| [a.log_gain, a.offset]).collect();
        t.f64("appearance", vec![n, 2], &app);
        let occ = self.occupancy.to_bytes();
        t.0.push(("occupancy".into(), Dtype::U8, vec![occ.len()], occ));
        if field_moments {
            t.f32("optim.field.m", vec![self.optim.field.m.len()], &self.optim.field.m);
            t.f32("optim.field.v", vec![self.optim.field.v.len()], &self.optim.field.v);
        } else {
            meta.insert(FIELD_MOMENTS_KEY.into(), FIELD_MOMENTS_OMITTED.into());
        }
        t.f64("optim.camera.m", vec![self.optim.camera.m.len()], &self.optim.camera.m);
        t.f64("optim.camera.v", vec![self.optim.camera.v.len()], &self.optim.camera.v);
        meta.insert("format".into(), FORMAT.into());
        meta.insert(
            "camera".into(),
            match self.cameras.kind {
                CameraKind::Orthographic => "orthographic".into(),
                CameraKind::Pinhole => "pinhole".into(),
            },
        );
        meta.insert("camera_width".into(), self.cameras.width.to_string());
        meta.insert("step".into(), self.optim.step.to_string());
        meta.insert("optim.field.t".into(), self.optim.field.t.to_string());
        meta.insert("optim.camera.t".into(), self.optim.camera.t.to_string());
        // Floats as decimal text that reads back to the same bits: Rust's `{:?}` is the shortest
        // round-trip form and always has a point, an exponent, `inf` or `NaN`, so it never looks
        // like the all-digit bit patterns older files stored (`metadata_float` reads both).
        meta.insert("lr_scale".into(), format!("{:?}", self.optim.lr_scale));
        meta.insert("best_val_mse".into(), format!("{:?}", self.optim.best_val_mse));
        meta.insert("intensity_scale".into(), format!("{:?}", self.intensity_scale));
        meta.insert("n_rollbacks".into(), self.optim.n_rollbacks.to_string());
        meta.insert("evals_since_best".into(), self.optim.evals_since_best.to_string());
        meta.insert("width".into(), self.width.to_string());
        meta.insert("height".into(), self.height.to_string());
        meta.insert("occupancy_res".into(), self.occupancy.res.to_string());
        meta.insert("heldout".into(), serde_json::to_string(&self.heldout).unwrap_or_else(|_| "[]".into()));
        meta.insert("config".into(), serde_json::to_string(&self.config).unwrap_or_else(|_| "{}".into()));
        let views: Vec<(String, TensorView)> =
            t.0.iter()
                .filter_map(|(name, dt, shape, bytes)| {
                    TensorView::new(*dt, shape.clone(), bytes).ok().map(|v| (name.clone(), v))
                })
                .collect();
        // Shapes are built from the data above, so serialisation cannot fail on them; an empty
        // buffer (rejected by from_safetensors_bytes) is the fallback rather than a panic.
        safetensors::serialize(views, Some(meta)).unwrap_or_default()
    }

    /// Parse a checkpoint to resume from: as `from_safetensors_bytes`, but a published model (no
    /// field moments) is an error, since resuming from it would restart the field's optimiser
    /// mid-run and give another model than an uninterrupted run.
    pub fn from_checkpoint_bytes(bytes: &[u8]) -> Result<(Model, HashMap<String, String>), CheckpointError> {
        let (model, meta) = Model::from_safetensors_bytes(bytes)?;
        if field_moments_omitted(&meta) {
            return Err(CheckpointError::Missing("the field's optimiser moments (it is a published model)".into()));
        }
        Ok((model, meta))
    }

    /// Parse bytes written by `to_safetensors_bytes` or `to_published_bytes` (whose field moments
    /// read as zeros, at the file's Adam step; `field_moments_omitted` tells them apart by the
    /// metadata). Returns the model and all metadata.
    pub fn from_safetensors_bytes(bytes: &[u8]) -> Result<(Model, HashMap<String, String>), CheckpointError> {
        let (_, header) = SafeTensors::read_metadata(bytes).map_err(|e| CheckpointError::Parse(e.to_string()))?;
        let meta = header.metadata().clone().unwrap_or_default();
        let st = SafeTensors::deserialize(bytes).map_err(|e| CheckpointError::Parse(e.to_string()))?;
        let get = |k: &str| meta.get(k).ok_or_else(|| CheckpointError::Missing(format!("metadata {k}")));
        let num = |k: &str| -> Result<u64, CheckpointError> {
            get(k)?.parse::<u64>().map_err(|e| CheckpointError::Malformed(k.into(), e.to_string()))
        };
        let fbits = |k: &str| -> Result<f64, CheckpointError> {
            metadata_float(get(k)?).ok_or_else(|| {
                CheckpointError::Malformed(
                    k.into(),
                    format!("not a number: {}", get(k).map(String::as_str).unwrap_or("")),
                )
            })
        };
        let format = get("format")?;
        let fixed_centre = format == FORMAT_FIXED_CENTRE;
        if format != FORMAT && !fixed_centre {
            return Err(CheckpointError::Format(format.clone()));
        }
        let tensor = |name: &str, dt: Dtype| -> Result<TensorView, CheckpointError> {
            let v = st.tensor(name).map_err(|_| CheckpointError::Missing(format!("tensor {name}")))?;
            if v.dtype() != dt {
                return Err(CheckpointError::Malformed(name.into(), format!("dtype {:?}, expected {dt:?}", v.dtype())));
            }
            Ok(v)
        };
        let f32s = |name: &str| -> Result<Vec<f32>, CheckpointError> {
            Ok(tensor(name, Dtype::F32)?
                .data()
                .chunks_exact(4)
                .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                .collect())
        };
        let f64s = |name: &str| -> Result<Vec<f64>, CheckpointError> {
            Ok(tensor(name, Dtype::F64)?
                .data()
                .chunks_exact(8)
                .map(|c| f64::from_le_bytes([c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7]]))
                .collect())
        };
        let field = match get("field")?.as_str() {
            "grid" => {
                let res = num("grid_res")? as usize;
                let flat = f32s("field.grid")?;
                let n_vertices = res * res * res;
                // Channels per vertex: 2 (view-independent), 5 or 10 (spherical harmonics of degree 1, 2).
                let channels = if res >= 2 { flat.len() / n_vertices } else { 0 };
                let known = [2, 2 + sh_coeffs(1), 2 + sh_coeffs(2)];
                if res < 2 || flat.len() != channels * n_vertices || !known.contains(&channels) {
                    return Err(CheckpointError::Malformed(
                        "field.grid".into(),
                        format!("{} values for res {res}", flat.len()),
                    ));
                }
                Field::Grid(DenseGrid { res, channels, values: flat })
            }
            "mlp" => {
                let parts: Vec<usize> = get("mlp_spec")?.split(',').filter_map(|p| p.parse().ok()).collect();
                let [width, depth, skip, pos_freqs, dir_freqs, head_width] = parts[..] else {
                    return Err(CheckpointError::Malformed("mlp_spec".into(), get("mlp_spec")?.clone()));
                };
                let spec = MlpSpec { width, depth, skip, pos_freqs, dir_freqs, head_width };
                let mut mlp = Mlp::new(spec, 0);
                for (i, l) in mlp.layers.clone().iter().enumerate() {
                    let w = f32s(&format!("field.mlp.{i}.weight"))?;
                    let b = f32s(&format!("field.mlp.{i}.bias"))?;
                    if w.len() != l.n_in * l.n_out || b.len() != l.n_out {
                        return Err(CheckpointError::Malformed(format!("field.mlp.{i}"), "shape".into()));
                    }
                    mlp.params[l.w..l.b].copy_from_slice(&w);
                    mlp.params[l.b..l.b + l.n_out].copy_from_slice(&b);
                }
                Field::Mlp(mlp)
            }
            other => return Err(CheckpointError::Malformed("field".into(), other.into())),
        };
        let kind = match get("camera")?.as_str() {
            "orthographic" => CameraKind::Orthographic,
            "pinhole" => CameraKind::Pinhole,
            other => return Err(CheckpointError::Malformed("camera".into(), other.into())),
        };
        let per_frame: Vec<[f64; 6]> =
            f64s("cameras.per_frame")?.chunks_exact(6).map(|c| [c[0], c[1], c[2], c[3], c[4], c[5]]).collect();
        let n = per_frame.len();
        let sweep = f64s("cameras.sweep")?;
        let focal = f64s("cameras.focal_a")?;
        let tau = f64s("cameras.tau")?;
        let app = f64s("appearance")?;
        if sweep.len() != 3 || focal.len() != 1 || tau.len() != n || app.len() != 2 * n {
            return Err(CheckpointError::Malformed("cameras".into(), "inconsistent frame counts".into()));
        }
        // [flag, τ_c].
        let flyby = f64s("cameras.flyby")?;
        if flyby.len() != 2 {
            return Err(CheckpointError::Malformed("cameras.flyby".into(), "size".into()));
        }
        let mut cameras = CameraSet {
            kind,
            per_frame,
            sweep: [sweep[0], sweep[1], sweep[2]],
            focal_a: focal[0],
            flyby: flyby[0] != 0.0,
            closest_tau: flyby[1],
            tau,
            width: num("camera_width")? as usize,
        };
        if fixed_centre && kind == CameraKind::Pinhole {
            convert_fixed_centre(&mut cameras);
        }
        let occ_res = num("occupancy_res")? as usize;
        let occupancy = Occupancy::from_bytes(occ_res, tensor("occupancy", Dtype::U8)?.data())
            .ok_or_else(|| CheckpointError::Malformed("occupancy".into(), "size".into()))?;
        let field_state = if field_moments_omitted(&meta) {
            AdamState { t: num("optim.field.t")?, ..AdamState::new(field.n_params()) }
        } else {
            AdamState { m: f32s("optim.field.m")?, v: f32s("optim.field.v")?, t: num("optim.field.t")? }
        };
        let camera_state =
            AdamState { m: f64s("optim.camera.m")?, v: f64s("optim.camera.v")?, t: num("optim.camera.t")? };
        if field_state.m.len() != field.n_params() || field_state.v.len() != field.n_params() {
            return Err(CheckpointError::Malformed("optim.field".into(), "size".into()));
        }
        if camera_state.m.len() != cameras.n_params() + 2 * n || camera_state.v.len() != camera_state.m.len() {
            return Err(CheckpointError::Malformed("optim.camera".into(), "size".into()));
        }
        let config: TrainConfig = serde_json::from_str(get("config")?)
            .map_err(|e| CheckpointError::Malformed("config".into(), e.to_string()))?;
        let heldout: Vec<usize> = serde_json::from_str(get("heldout")?)
            .map_err(|e| CheckpointError::Malformed("heldout".into(), e.to_string()))?;
        let model = Model {
            field,
            cameras,
            appearance: app.chunks_exact(2).map(|c| Appearance { log_gain: c[0], offset: c[1] }).collect(),
            occupancy,
            optim: OptimState {
                field: field_state,
                camera: camera_state,
                step: num("step")?,
                lr_scale: fbits("lr_scale")?,
                n_rollbacks: num("n_rollbacks")? as u32,
                best_val_mse: fbits("best_val_mse")?,
                evals_since_best: num("evals_since_best")? as u32,
            },
            width: num("width")? as usize,
            height: num("height")? as usize,
            intensity_scale: fbits("intensity_scale")?,
            heldout,
            config,
        };
        Ok((model, meta))
    }
}

#[cfg(test)]
mod tests {
    use super::{convert_fixed_centre, metadata_float, Camera, CameraKind, CameraSet, PINHOLE_INIT_DISTANCE};

    /// A pinhole camera set written with the fixed-centre convention (centre = trans + (0, 0, D))
    /// reads back with the same centres, rotations and rays, its shared sweep included.
    #[test]
    fn fixed_centre_pinhole_translations_convert_to_the_same_cameras() {
        let mut cams = CameraSet::identity(CameraKind::Pinhole, 3, vec![-1.0, 0.0, 1.0], 64);
        cams.sweep = [0.2, -0.1, 0.05];
        cams.per_frame = vec![
            [0.01, 0.02, -0.03, 0.1, -0.2, 0.3],
            [0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
            [-0.02, 0.01, 0.0, -0.05, 0.04, -0.1],
        ];
        let old_centres: Vec<[f64; 3]> = (0..3)
            .map(|i| {
                let p = cams.per_frame[i];
                [p[3], p[4], p[5] + PINHOLE_INIT_DISTANCE]
            })
            .collect();
        let before: Vec<Camera> = (0..3).map(|i| cams.camera(i)).collect();
        convert_fixed_centre(&mut cams);
        for i in 0..3 {
            let (Camera::Pinhole(a), Camera::Pinhole(b)) = (before[i], cams.camera(i)) else { unreachable!() };
            assert_eq!(a.rot, b.rot, "frame {i}: the rotation is untouched");
            for k in 0..3 {
                assert!((b.centre()[k] - old_centres[i][k]).abs() < 1e-12, "frame {i}: {:?}", b.centre());
            }
            let ray = cams.camera(i).ray(10.0, 50.0, 64, 64);
            for k in 0..3 {
                assert!((ray.o[k] - old_centres[i][k]).abs() < 1e-12);
            }
        }
    }

    /// Decimal text reads back to the same bits (infinity included), and an older file's
    /// all-digit bit pattern still reads as the float it encoded.
    #[test]
    fn metadata_floats_round_trip_as_decimal_and_legacy_bit_patterns_still_read() {
        for v in [1.0, 0.1, 1e-7, 12345.678, f64::INFINITY, f64::MIN_POSITIVE, 0.0] {
            let text = format!("{v:?}");
            assert!(!text.bytes().all(|b| b.is_ascii_digit()), "{text} must not look like a bit pattern");
            assert_eq!(metadata_float(&text).map(f64::to_bits), Some(v.to_bits()), "{text}");
        }
        assert_eq!(metadata_float(&1.5f64.to_bits().to_string()), Some(1.5));
        assert_eq!(metadata_float(&f64::INFINITY.to_bits().to_string()), Some(f64::INFINITY));
        assert_eq!(metadata_float("soon"), None);
        assert_eq!(metadata_float(""), None);
    }
}
