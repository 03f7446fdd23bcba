//! What a run fixes before its first step: the input checked, the frames prepared, the pixels
//! split into training and validation by a hash of (seed, frame, pixel), the per-frame loss terms,
//! and a fresh model; plus the schedule functions of training progress (grid resolution, sample
//! step) that both the loop and a fresh model follow.

use super::camera::{det, mat_mul, transpose, CameraKind, Mat3, BOX_HALF_DIAGONAL};
use super::field::grid::DenseGrid;
use super::field::mlp::{Mlp, MlpSpec};
use super::field::{Field, FieldKind};
use super::frames::{frame_loss_terms, prepare_frames, PreparedFrames};
use super::model::{CameraSet, Model};
use super::priors::{apply_pose_prior, apply_range_prior};
use super::rng::mix;
use super::{PhotometricLoss, PoseInit, PoseMode, TrainConfig, TrainError, TrainInput, AUTO_PINHOLE_MIN_FOV_DEG};

/// Everything fixed for the run, derived from the input.
pub(super) struct Setup {
    pub(super) prep: PreparedFrames,
    pub(super) training: Vec<usize>,
    pub(super) time_order: Vec<usize>,
    pub(super) times: Vec<f64>,
    pub(super) train_px: Vec<(u32, u32)>,
    pub(super) val_px: Vec<(u32, u32)>,
    /// Per frame: loss weight and sky threshold (`frame_loss_terms`).
    pub(super) frame_weight: Vec<f32>,
    pub(super) sky_below: Vec<f32>,
}

impl Setup {
    /// The frame in the middle of the training frames' time order: a pose prior is expressed
    /// relative to it, so it sits at identity as in an uninformed start.
    pub(super) fn reference_frame(&self) -> usize {
        self.time_order[self.time_order.len() / 2]
    }
}

/// Check the input against itself and the configuration, prepare the frames and split the
/// training pixels into the ones that train and the validation ones early stopping watches.
pub(super) fn setup(input: &TrainInput, cfg: &TrainConfig) -> Result<Setup, TrainError> {
    let n = input.frames.len();
    if input.times.len() != n {
        return Err(TrainError::BadInput(format!("{} frames but {} times", n, input.times.len())));
    }
    if let Some(&bad) = input.heldout.iter().find(|&&i| i >= n) {
        return Err(TrainError::BadInput(format!("held-out index {bad} is out of range for {n} frames")));
    }
    let training: Vec<usize> = (0..n).filter(|i| !input.heldout.contains(i)).collect();
    if training.len() < 2 {
        return Err(TrainError::InsufficientData(format!(
            "{} training frame(s) after holding out {}; at least 2 are needed",
            training.len(),
            input.heldout.len()
        )));
    }
    match &input.pose_prior {
        Some(prior) if prior.len() != n => {
            return Err(TrainError::BadInput(format!("{n} frames but a pose prior for {}", prior.len())));
        }
        Some(prior) => {
            if let Some(i) = prior.iter().position(|r| !is_rotation(r)) {
                return Err(TrainError::BadInput(format!("pose prior of frame {i} is not a rotation matrix")));
            }
        }
        None if cfg.poses == PoseMode::Fixed => {
            return Err(TrainError::Config(
                "poses = \"fixed\" needs known cameras (ephemeris or a cameras file), and this pass has none".into(),
            ));
        }
        None => {}
    }
    let prep = prepare_frames(&input.frames, cfg.train_resolution, &training)?;
    let times: Vec<f64> = input.times.iter().map(|&t| if t.is_finite() { t } else { 0.0 }).collect();
    let mut time_order = training.clone();
    time_order.sort_by(|&a, &b| times[a].total_cmp(&times[b]).then(a.cmp(&b)));
    let val_cut = (cfg.val_fraction * u64::MAX as f64) as u64;
    let (mut train_px, mut val_px) = (Vec::new(), Vec::new());
    for &f in &training {
        for (p, &ok) in prep.valid[f].iter().enumerate() {
            if !ok {
                continue;
            }
            let h = mix(cfg.seed ^ mix(((f as u64) << 32) | p as u64));
            if h < val_cut {
                val_px.push((f as u32, p as u32));
            } else {
                train_px.push((f as u32, p as u32));
            }
        }
    }
    if train_px.is_empty() {
        return Err(TrainError::InsufficientData("no valid training pixels".into()));
    }
    let (frame_weight, sky_below) = frame_loss_terms(&prep, cfg);
    tracing::debug!(
        frame_peak = ?prep.frame_peak.iter().map(|p| (p * 1e4).round() / 1e4).collect::<Vec<_>>(),
        frame_noise = ?prep.frame_noise.iter().map(|p| (p * 1e5).round() / 1e5).collect::<Vec<_>>(),
        frame_weight = ?frame_weight.iter().map(|p| (p * 1e3).round() / 1e3).collect::<Vec<_>>(),
        "per-frame loss terms"
    );
    Ok(Setup { prep, training, time_order, times, train_px, val_px, frame_weight, sky_below })
}

/// Orthonormal with determinant +1, to 1e-6.
fn is_rotation(r: &Mat3) -> bool {
    let rtr = mat_mul(&transpose(r), r);
    let off: f64 = (0..3)
        .flat_map(|i| (0..3).map(move |j| (i, j)))
        .map(|(i, j)| (rtr[i][j] - if i == j { 1.0 } else { 0.0 }).abs())
        .fold(0.0, f64::max);
    off < 1e-6 && (det(r) - 1.0).abs() < 1e-6
}

/// τ_i: frame times centred and scaled to [−½, ½] (frame index when the times carry no spread).
fn normalised_times(times: &[f64], n: usize) -> Vec<f64> {
    let (lo, hi) = times.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &t| (a.min(t), b.max(t)));
    if times.len() == n && hi > lo && hi.is_finite() && lo.is_finite() {
        times.iter().map(|&t| (t - 0.5 * (lo + hi)) / (hi - lo)).collect()
    } else if n > 1 {
        (0..n).map(|i| i as f64 / (n - 1) as f64 - 0.5).collect()
    } else {
        vec![0.0; n]
    }
}

/// Grid resolution at training progress p: final/4, then final/2 from c2f_start, final from c2f_end.
pub(super) fn grid_res_at(cfg: &TrainConfig, p: f64) -> usize {
    let r = cfg.grid_resolution;
    if p < cfg.c2f_start {
        (r / 4).max(8)
    } else if p < cfg.c2f_end {
        (r / 2).max(8)
    } else {
        r
    }
}

/// Sample spacing for a field at grid resolution `res` (coarser grids take proportionally larger steps).
pub(super) fn sample_step(cfg: &TrainConfig, res: Option<usize>) -> f32 {
    let base = 2.0 * BOX_HALF_DIAGONAL / cfg.samples_per_ray as f64;
    match res {
        Some(r) => (base * (cfg.grid_resolution as f64 / r as f64)) as f32,
        None => base as f32,
    }
}

/// The raw radiance a fresh grid starts at. Plain MSE: 0 (c = ½). Per-frame loss: c = half the
/// dimmest training frame's peak, so the faint fog of a fresh grid errs by no more than that
/// frame's own scale; at c = ½ it was 60× brighter than a glinting pass's dim frames, which the
/// per-frame weights then emptied of all density before the object formed (1.8 samples per ray,
/// an empty render).
fn initial_raw_radiance(cfg: &TrainConfig, prep: &PreparedFrames, training: &[usize]) -> f32 {
    match cfg.photometric_loss {
        PhotometricLoss::Linear => 0.0,
        PhotometricLoss::PerFrame => {
            let dimmest = training.iter().map(|&f| prep.frame_peak[f]).fold(f64::INFINITY, f64::min);
            let c = (0.5 * dimmest).clamp(1e-4, 0.5);
            (c / (1.0 - c)).ln() as f32
        }
    }
}

/// The pinhole's starting focal parameter a (f = a²·W): the training frames' own field of view
/// when the header gives one, else NeRF--'s f = W (53°), which the run then learns. The start is
/// kept between `AUTO_PINHOLE_MIN_FOV_DEG` (20°) and 53°: from `PINHOLE_INIT_DISTANCE` a wider
/// field would make the frame wider than the box, so the object, which the crop makes fill the
/// frame, would stick out of it; a narrower one would leave the object in less than half the
/// box's width, and the grid's resolution with it (the run learns the rest of the focal).
pub(super) fn initial_focal_a(fov_deg: Option<f64>) -> f64 {
    let widest = 2.0 * 0.5f64.atan().to_degrees();
    match fov_deg {
        Some(fov) if fov.is_finite() && fov > 0.0 => {
            let fov = fov.clamp(AUTO_PINHOLE_MIN_FOV_DEG, widest);
            (0.5 / (0.5 * fov).to_radians().tan()).sqrt()
        }
        _ => 1.0,
    }
}

/// A fresh model for the run: the field at its coarsest resolution (a grid starts at
/// `initial_raw_radiance`), identity cameras on the pass's time axis, and the input's pose and
/// range priors applied around the reference frame.
pub(super) fn new_model(cfg: &TrainConfig, kind: CameraKind, s: &Setup, input: &TrainInput) -> Model {
    let (prep, training) = (&s.prep, s.training.as_slice());
    let pose_prior = input.pose_prior.as_deref();
    let range_prior = input.range_prior.as_deref();
    let reference_frame = s.reference_frame();
    let tau = normalised_times(&s.times, prep.pixels.len());
    let n_frames = prep.pixels.len();
    let field = match cfg.field {
        FieldKind::Grid => {
            let mut grid = DenseGrid::new(grid_res_at(cfg, 0.0), cfg.sh_degree);
            let raw_radiance = initial_raw_radiance(cfg, prep, training);
            grid.values.chunks_exact_mut(grid.channels).for_each(|v| v[1] = raw_radiance);
            Field::Grid(grid)
        }
        FieldKind::Mlp => Field::Mlp(Mlp::new(MlpSpec::default(), cfg.seed)),
    };
    let mut cameras = CameraSet::identity(kind, n_frames, tau, prep.width);
    if kind == CameraKind::Pinhole {
        cameras.focal_a = initial_focal_a(input.fov_deg);
    }
    // A pose prior gives each frame's rotation and range itself; a flyby path on top would only
    // pull those ranges toward its own (its scale prior holds residual scales at the pass mean).
    cameras.flyby = cfg.pose_init == PoseInit::Flyby && kind == CameraKind::Orthographic && pose_prior.is_none();
    if let Some(prior) = pose_prior {
        apply_pose_prior(&mut cameras, prior, reference_frame);
    }
    if let Some(ranges) = range_prior {
        apply_range_prior(&mut cameras, ranges, reference_frame);
    }
    let mut model = Model::with_field(field, cameras, prep.width, prep.height, cfg.clone());
    model.intensity_scale = prep.scale;
    model.heldout = input.heldout.clone();
    model
}

#[cfg(test)]
mod tests {
    use super::initial_focal_a;

    /// f = a²·W puts the frame's edge at half the field of view: tan(fov / 2) = (W / 2) / f.
    #[test]
    fn the_pinhole_focal_starts_at_the_frames_field_of_view_between_20_and_53_degrees() {
        let field = |a: f64| 2.0 * (0.5 / (a * a)).atan().to_degrees();
        for fov in [20.0f64, 27.2, 45.0, 53.0] {
            let got = field(initial_focal_a(Some(fov)));
            assert!((got - fov).abs() < 1e-9, "{fov}° gave {got}°");
        }
        assert!((field(initial_focal_a(Some(2.0))) - 20.0).abs() < 1e-9, "narrower than 20°: 20°");
        assert_eq!(initial_focal_a(Some(90.0)), 1.0, "wider than 53°: f = W");
        assert_eq!(initial_focal_a(None), 1.0, "no field of view: NeRF--'s f = W");
        assert_eq!(initial_focal_a(Some(0.0)), 1.0);
        assert_eq!(initial_focal_a(Some(f64::NAN)), 1.0);
    }
}
