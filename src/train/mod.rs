//! NeRF-- training: a radiance field optimised jointly with every frame's camera from the
//! preprocessed frames of one pass.
//!
//! `train` takes frames in memory and returns a `Model` (field, cameras, appearance, optimiser
//! state) and the training curve; it never touches the filesystem (checkpoints are handed to the
//! caller through `Progress` as a `&Model`, which `Model::to_safetensors_bytes` serialises). The
//! frames held out for evaluation never steer training: early stopping watches a validation split
//! of the *training* pixels. Randomness is a pure function of (seed, step), and gradient chunks are
//! merged in a fixed order, so a run is bit-identical for a seed whatever the thread count, and a
//! resumed run continues the same curve. Time comes from the caller's `Clock`.
//!
//! Submodules, leaves first: `camera` (pixel → ray and back), `field` (grid, MLP), `encoding`
//! (positional + BARF window), `composite` (volume rendering), `adam`, `rng`, `frames` (frames as
//! training sees them), `occupancy` (the bitfield and its refresh), `priors` (camera priors),
//! `registration` (sequential registration), `cpu` (the reference kernels), `gpu` (their wgpu
//! twins), `backend` (the closed backend enum), `model`, `checkpoint` (safetensors), `render`
//! (images from a model), `eval` (held-out pose fit and metrics); then the run: `session` (the
//! backend's state for one run), `setup` (what a run fixes first), `run` (the steps), `search`
//! (the sweep search, whose trials are runs) and `trainer` (a run end to end).

pub mod adam;
pub mod axis;
pub mod backend;
pub mod camera;
pub mod checkpoint;
pub mod composite;
pub mod cpu;
pub mod encoding;
pub mod eval;
pub mod field;
pub mod frames;
pub mod gpu;
pub mod model;
pub mod occupancy;
mod priors;
mod registration;
pub mod render;
pub mod rng;
mod run;
mod search;
mod session;
mod setup;
mod trainer;

use serde::{Deserialize, Serialize};

use crate::clock::Clock;
use crate::frame::Frame;

pub use backend::{Backend, BackendChoice};
pub use camera::{Camera, CameraKind};
pub use field::{Field, FieldKind};
pub use model::{Appearance, CameraSet, Model};

/// The `camera` setting.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum CameraChoice {
    /// Telescope model: per-frame rotation about the object centre, image offset and scale.
    Orthographic,
    /// NeRF-- as published: shared learned focal, per-frame rotation + translation.
    Pinhole,
    /// Orthographic unless the training crop spans at least [`AUTO_PINHOLE_MIN_FOV_DEG`].
    Auto,
}

/// The `pose_init` setting.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum PoseInit {
    /// Every camera at identity (NeRF--); no shared sweep.
    Identity,
    /// Identity plus one learned sweep vector (axis × rate) shared by the pass.
    Sweep,
    /// Identity plus a learned straight-line flyby (axis, rate, time of closest approach) whose
    /// range change sets each frame's scale: the geometry of a linear pass of an attitude-stable
    /// target (see `model`'s module doc for what it does and does not achieve).
    Flyby,
}

/// The `poses` setting: whether camera rotations are optimised.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum PoseMode {
    /// Rotations are learned (NeRF--), starting from the pose prior when the input has one.
    Learned,
    /// Rotations stay at the input's pose prior (ephemeris or a cameras file): the plain-NeRF
    /// control of the paper's Table 1. Image offsets, scale and appearance are still learned, since
    /// a prior gives directions, not where the crop put the object. Needs a pose prior.
    Fixed,
}

/// The `registration` setting: which frames train from the first step.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Registration {
    /// Every training frame from the first step (NeRF--).
    Joint,
    /// Sequential registration for passes without a pose prior: the middle frames in time train
    /// first, and neighbours join one per side at a time, each starting at the rotation its two
    /// registered neighbours extrapolate to (constant rate) and at its neighbour's offset, scale and
    /// appearance. Frames not yet registered contribute no rays. With a pose prior it is ignored.
    /// Measured on the wide pass (90°, no ephemeris, 2 seeds): from the default start 23.1° / 22.8°
    /// rotation error against joint's 26.5° / 26.4° (the middle frames settle on a far too small
    /// rate and the extrapolation carries it outward: orthographic views of a narrow arc cannot
    /// tell a small rotation of a deep object from a large one of a flat object); from a searched
    /// flyby start 1.00° / 1.25° against joint's 1.04° / 1.08°. Hence off by default.
    Sequential,
}

/// The `photometric_loss` setting: how each frame's residuals are weighed.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PhotometricLoss {
    /// Squared residuals on the pass's intensity scale (NeRF--): the brightest frames own the loss.
    Linear,
    /// Each frame's squared residuals in units of its own peak (weight 1 / peak², mean weight 1),
    /// the scale the per-frame metrics judge it on. A pass whose wing glints 130× brighter for a
    /// few frames then still trains on the dim frames and on the dim bus.
    PerFrame,
}

/// The `search_probes` setting: which training frames the sweep search leaves out to score its
/// trials on.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SearchProbes {
    /// Every fourth frame in time: each probe lies between two trained frames.
    Interleaved,
    /// The first and last eighth of the pass: the trials train on the middle and predict the
    /// ends, so a wrong sweep's error grows with the distance it extrapolates.
    Ends,
}

/// The `search_axes` setting: which in-plane axes the sweep search's first round tries.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SearchAxes {
    /// The axis the frames' own motion gives (`axis::estimate_sweep_axis`), at every size, and
    /// the no-sweep start; the four fixed axes when the frames give none.
    Estimate,
    /// Four fixed axes 45° apart (x, the diagonals, y), each at every size.
    Grid,
    /// The estimated axis at every size and the four fixed axes at the first size, so that the
    /// probe scores choose between the estimate and the grid where the frames' motion misleads
    /// (a turn about the line of sight): 8 first-round trials instead of 13.
    Both,
}

/// The `search_score` setting: how a sweep-search trial is judged on its probe frames.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SearchScore {
    /// The render's intensity against the probe after a least-squares gain and offset.
    Photometric,
    /// The render's opacity against the probe's object mask: indifferent to how bright a part
    /// glints, which a trial's view-dependent radiance extrapolates poorly.
    Silhouette,
}

/// Settings of the training stage. Every field has a default that meets the acceptance numbers on
/// the reference pass on 2 CPU cores.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TrainConfig {
    /// Camera model: "orthographic", "pinhole" (NeRF--) or "auto" (from the crop's field of view).
    pub camera: CameraChoice,
    /// Field: "grid" (dense voxel grid, fast, default) or "mlp" (the paper's 8×256 network).
    pub field: FieldKind,
    /// "per_frame" (default: each frame's residuals in units of its own peak) or "linear" (plain
    /// MSE on the pass's scale, NeRF--).
    pub photometric_loss: PhotometricLoss,
    /// Grid field: spherical-harmonic degree of the view-dependent radiance (0: one radiance per
    /// voxel; 1 or 2: a lobe per voxel that lets a panel glint in some frames and not in others).
    pub sh_degree: usize,
    /// The view coefficients' learning rate as a multiple of the field's.
    pub view_lr_factor: f64,
    /// Fraction of `max_steps` before the view coefficients start to learn.
    pub view_start: f64,
    /// Pose start: "identity" (NeRF--), "sweep" (identity + a learned uniform rotation) or "flyby"
    /// (the default: identity + a learned straight-line pass, whose range change also sets the
    /// scale). A pose prior (ephemeris, a cameras file) replaces it when the input has one.
    pub pose_init: PoseInit,
    /// "learned" (default) or "fixed" (rotations kept at the pose prior; needs one).
    pub poses: PoseMode,
    /// Frames are downsampled (area average) so their width is at most this many pixels.
    pub train_resolution: usize,
    /// "joint" (default: every frame from the start) or "sequential" (middle frames first,
    /// neighbours added outward from the rate of the registered ones; passes without a pose prior).
    pub registration: Registration,
    /// registration = "sequential": training frames registered at the start (the middle ones in time).
    pub registration_seed_frames: usize,
    /// registration = "sequential": fraction of `max_steps` by which the last frame has joined;
    /// frames join in pairs (one per side) at evenly spaced steps until then.
    pub registration_end: f64,
    /// Sweep start search (pose_init = "sweep" or "flyby", passes without a pose prior): total
    /// rotations over the pass, in degrees, tried about the in-plane axes `search_axes` names, each
    /// in one sense (plus no sweep), in short runs scored on left-out probe frames; the best start,
    /// its mirror image and the runner-up (unless it is the best start again) are rerun 3× longer
    /// and the best starts the real run. Gradient descent alone stays in the basin of its start (the field absorbs the
    /// rest). Empty = off. On by default; under the linear loss it took about 45 s on the reference pass:
    /// with the flyby start, [15.0, 30.0, 90.0] gives 0.40–0.46° rotation error and 45.8–45.9 dB
    /// on three seeds of the reference pass (30°), against 7.1° and 44.3 dB from the sweep start
    /// without a search, and 0.39° on the wide pass (90°, no ephemeris; 2.8° with [15, 30, 60]).
    pub sweep_search_deg: Vec<f64>,
    /// Steps of each first-round search run (at most a quarter of `max_steps`, so a short run
    /// searches in proportion). Shorter runs cannot tell the axes apart: on the wide pass at 150
    /// steps every 90° candidate scored within 0.2 dB and the true axis ranked fourth; at 450 it
    /// led by 2 dB.
    pub sweep_search_steps: u64,
    /// Highest spherical-harmonic degree of the search's trial fields. They only have to tell
    /// basins apart: at 0 a trial of 450 steps takes 1.65 s against 3.0 s at 2 (2 cores), and the
    /// reference pass still picks the true basin (0.32° after the run).
    pub search_sh_degree: usize,
    /// Occupancy threshold of the search's trials; `None` takes the run's `occupancy_threshold`.
    /// Trials run without the silhouette prior, so on a noisy pass they grow a faint fog over the
    /// sky that the run's 0.002 keeps: 26.5 samples per ray on `b30` against 6.9 on the
    /// simulator's reference pass. 0.01 skips it (a trial 3× faster on `b30`) and brings the
    /// whole `satd train` under 90 s on `b30`, `b60` and bw30, but moved `b60`'s rotation error
    /// from 8.5° to 16.4° and bw30dim's PSNR down 0.5 dB (0.005: 0.7 dB), so it is not the default.
    pub search_occupancy_threshold: Option<f32>,
    /// "interleaved" or "ends": the frames each search trial is scored on.
    pub search_probes: SearchProbes,
    /// "both", "grid" or "estimate": the axes of the search's first round (see `SearchAxes`).
    /// "both" by default: the estimate took the Mitsuba passes' rotation errors down 2-3.6× where
    /// the grid had chosen a wrong axis, and its 8 first-round trials against the grid's 13 cut
    /// `satd train` by 20-45 %; the grid's axes beside it keep the simulator's reference pass
    /// (4.5° of field rotation, which the estimate has no model of: `axis::N_COLS`) at its model.
    /// Its price: the simulator's glint pass's depth error (11.2 % → 28.3 %, with the rotation
    /// error 22.4° → 6.7°), and 0.8-1.3 dB on `b30` and bw90.
    pub search_axes: SearchAxes,
    /// "photometric" or "silhouette": what the search's trials are scored on.
    pub search_score: SearchScore,
    /// Rays (pixels) per optimisation step.
    pub rays_per_step: usize,
    /// Samples across the box's diagonal at the final grid resolution; sets the sample spacing
    /// (coarser grid stages use proportionally fewer).
    pub samples_per_ray: usize,
    /// Vertices per axis of the final grid (grid field); growth is final/4 → final/2 → final.
    /// 128 rather than 96 (with the search's trial grids kept at 48): on three seeds of the
    /// reference pass the searched start's rotation error is 0.40–0.46° against 0.57–0.61° at 96,
    /// and PSNR 45.8–45.9 dB against 45.5–45.7 dB (linear loss), for a few seconds more training.
    /// With known poses the bus's depth improved (2.14 % → 1.32 %), the whole object's did not
    /// (2.14 % → 2.27 %).
    pub grid_resolution: usize,
    /// Step budget; the coarse-to-fine schedule is laid out over it.
    pub max_steps: u64,
    /// Wall-clock budget in seconds (training stops at the first step past it).
    pub time_budget_s: f64,
    /// Field learning rate; `None` takes the field's default (grid 0.1, mlp 5e-4 as in NeRF).
    pub lr_field: Option<f64>,
    /// Camera learning rate (rotation in radians, offsets in frame half-widths).
    pub lr_camera: f64,
    /// Fraction of `max_steps` during which camera rotations (and the shared path) stay put while
    /// the field forms, when they start from a pose prior or a sweep search: moved against a
    /// still-blurry field, rotations shrink toward a common view (measured on the reference pass
    /// from the true poses: 30° of sweep fell to 11° without the warm-up).
    pub camera_warmup: f64,
    /// Multiplier on `lr_camera` for each frame's own rotation residual δ_i (the shared sweep or
    /// flyby keeps the full rate): residuals are meant for small departures from the shared path,
    /// and at the full rate they let the whole pass drift toward less rotation. Like the warm-up,
    /// it applies to a start from a pose prior or a sweep search.
    pub residual_lr_factor: f64,
    /// With a pose prior (ephemeris, cameras file) and learned poses: weight of the pull of each
    /// frame's rotation back to its prior, λ Σ |δ_i − δ_i⁰|² (radians). The prior is a measurement,
    /// so training refines it (attitude error, timing) instead of wandering off it.
    pub pose_prior_weight: f64,
    /// Learning rate of the per-frame gain (log) and offset.
    pub lr_appearance: f64,
    /// Learning rates decay exponentially to this fraction of their start by `max_steps`.
    pub lr_final_fraction: f64,
    /// Skip samples in cells the occupancy grid marks empty.
    pub occupancy: bool,
    /// A cell is occupied when some sample there has α above this (instant-ngp: 0.01). 0.002: at
    /// 0.01 the first refresh culled a Mitsuba pass's dim bus before its density had formed, for
    /// good (known poses: 33.7 → 37.6 dB held-out).
    pub occupancy_threshold: f32,
    /// Steps between occupancy refreshes.
    pub occupancy_every: u64,
    /// Fraction of `max_steps` before the first refresh (every cell counts as occupied until then).
    /// The MLP field also waits for `c2f_end` (see `TrainConfig::occupancy_start`).
    pub occupancy_warmup: f64,
    /// Rays stop when transmittance falls below this.
    pub early_termination: f32,
    /// Fraction of training pixels set aside for validation (early stopping).
    pub val_fraction: f64,
    /// Steps between validation renders.
    pub val_every: u64,
    /// Stop after this many validations without improvement (after the coarse-to-fine schedule).
    pub patience: u32,
    /// Relative validation-MSE improvement that counts as progress.
    pub min_improvement: f64,
    /// Silhouette prior: weight of α² on sky pixels (the sky must be empty; 0 = off). A pixel is
    /// sky when its target is below `background_threshold` × its frame's peak, or below 3 noise σ
    /// of its frame when that is lower (`photometric_loss = "per_frame"`; "linear": below
    /// `background_threshold` × the pass's peak). The noise bound keeps a dim bus beside a
    /// glinting wing from counting as sky.
    pub background_alpha_weight: f64,
    pub background_threshold: f64,
    /// Opacity prior: weight of α(1 − α) on every ray (0 = off), pushing each pixel's accumulated
    /// opacity towards empty or opaque, so that a semi-transparent fog cannot explain the frames
    /// from wrong poses. Unlike the silhouette prior it does not carve a dark surface away: black
    /// matter in front of black sky is as cheap as empty space.
    pub opacity_prior_weight: f64,
    /// The opacity prior's weight in the sweep search's trials (they run without the silhouette
    /// prior, see `search::trial_config`).
    pub search_opacity_prior_weight: f64,
    /// Weight of the second-difference smoothness prior on poses over time.
    pub smoothness_weight: f64,
    /// pose_init = "flyby": weight of the prior holding each frame's residual ln-scale at the pass
    /// mean, so the size change along the pass has to come from the flyby geometry.
    pub flyby_scale_weight: f64,
    /// Coarse-to-fine schedule (fractions of `max_steps`): BARF's frequency window for the MLP
    /// opens between these; the grid grows to half resolution at the start and full at the end.
    pub c2f_start: f64,
    pub c2f_end: f64,
    /// Total-variation weights on the grid's raw density and radiance (0 = off). Adam normalises
    /// the summed gradient, so even 1e-5 outweighs the per-ray data term and blurs the field
    /// (measured: 40 → 21 dB on the tiny scene); keep these ≤ 1e-7 when used. tv_density = 1e-9
    /// by default: the dark wings' faint density is otherwise noisy in depth. Measured on the
    /// reference pass under the linear loss: median depth error 1.36 % against 2.27 % without it
    /// (known poses), 0.96–0.98 % against 1.96–2.09 % by default on three seeds, PSNR unchanged
    /// or higher (1e-8: 1.56 % but −0.9 dB; 1e-7: 2.47 %, −3.9 dB). The sweep search's trials run
    /// without it.
    pub tv_density: f64,
    pub tv_radiance: f64,
    /// Maximum L2 norm of each parameter group's gradient (field, cameras).
    pub grad_clip: f64,
    /// NaN/Inf recoveries (roll back, halve learning rates) before giving up.
    pub max_rollbacks: u32,
    /// Seed of every random choice.
    pub seed: u64,
    /// Worker threads; 0 means one per core.
    pub threads: usize,
    /// Compute backend: "auto" (a hardware GPU when present and the field is "grid", else the
    /// CPU), "cpu" (the rayon reference) or "gpu" (fails when no adapter matches).
    pub backend: BackendChoice,
    /// Adapter for the GPU backend: a case-insensitive part of its name (e.g. "H100"); unset
    /// takes the first hardware GPU. Software Vulkan ("llvmpipe", the CI's) runs only when named.
    pub adapter: Option<String>,
    /// Steps between checkpoints offered to the caller (0: only at the end).
    pub checkpoint_every: u64,
    /// Test hook: poison the gradient at this step to exercise the NaN rollback.
    #[serde(skip)]
    #[doc(hidden)]
    pub inject_nan_at_step: Option<u64>,
}

impl Default for TrainConfig {
    fn default() -> Self {
        TrainConfig {
            camera: CameraChoice::Auto,
            field: FieldKind::Grid,
            photometric_loss: PhotometricLoss::PerFrame,
            sh_degree: 2,
            view_lr_factor: 1.0,
            view_start: 0.0,
            pose_init: PoseInit::Flyby,
            poses: PoseMode::Learned,
            train_resolution: 96,
            registration: Registration::Joint,
            registration_seed_frames: 4,
            registration_end: 0.4,
            sweep_search_deg: vec![30.0, 15.0, 90.0],
            sweep_search_steps: 450,
            search_sh_degree: 0,
            search_occupancy_threshold: None,
            search_probes: SearchProbes::Interleaved,
            search_axes: SearchAxes::Both,
            search_score: SearchScore::Photometric,
            rays_per_step: 4096,
            samples_per_ray: 192,
            grid_resolution: 128,
            max_steps: 3000,
            time_budget_s: 170.0,
            lr_field: None,
            lr_camera: 2e-3,
            camera_warmup: 0.2,
            residual_lr_factor: 0.1,
            pose_prior_weight: 1.0,
            lr_appearance: 2e-3,
            lr_final_fraction: 0.1,
            occupancy: true,
            occupancy_threshold: 0.002,
            occupancy_every: 16,
            occupancy_warmup: 0.05,
            early_termination: 1e-4,
            val_fraction: 1.0 / 32.0,
            val_every: 100,
            patience: 4,
            min_improvement: 2e-3,
            background_alpha_weight: 0.1,
            background_threshold: 0.01,
            opacity_prior_weight: 0.0,
            search_opacity_prior_weight: 0.0,
            smoothness_weight: 1e-2,
            flyby_scale_weight: 1.0,
            c2f_start: 0.1,
            c2f_end: 0.5,
            tv_density: 1e-9,
            tv_radiance: 0.0,
            grad_clip: 10.0,
            max_rollbacks: 5,
            seed: 0,
            threads: 0,
            backend: BackendChoice::Auto,
            adapter: None,
            checkpoint_every: 500,
            inject_nan_at_step: None,
        }
    }
}

impl TrainConfig {
    /// The paper's configuration: NeRF-- (pinhole, identity start, MLP with PE, 1e-3 for both
    /// optimisers as nerfmm), with the ray and sample counts nerfmm's CPU peer measurements used.
    pub fn paper() -> TrainConfig {
        TrainConfig {
            camera: CameraChoice::Pinhole,
            field: FieldKind::Mlp,
            photometric_loss: PhotometricLoss::Linear,
            pose_init: PoseInit::Identity,
            rays_per_step: 256,
            samples_per_ray: 64,
            lr_field: Some(1e-3),
            lr_camera: 1e-3,
            occupancy: false,
            smoothness_weight: 0.0,
            ..TrainConfig::default()
        }
    }

    /// Training progress from which the occupancy grid is refreshed. The MLP waits for its
    /// encoding window to open fully as well: on the reference pass (orthographic, sweep start) a
    /// refresh at the 5 % default culled the still-faint network to a few cells, and it sat near
    /// the empty render (21.7 dB after 739 steps); refreshed from c2f_end it reached 32.8 dB
    /// (README "Benchmarks"). The grid's refresh is exact, so it keeps `occupancy_warmup`.
    pub fn occupancy_start(&self) -> f64 {
        match self.field {
            FieldKind::Grid => self.occupancy_warmup,
            FieldKind::Mlp => self.occupancy_warmup.max(self.c2f_end),
        }
    }

    /// Whether the sweep start is searched (`sweep_search_deg` non-empty, a shared path to search).
    pub fn searches_sweep(&self) -> bool {
        self.pose_init != PoseInit::Identity && !self.sweep_search_deg.is_empty()
    }

    pub fn lr_field_or_default(&self) -> f64 {
        self.lr_field.unwrap_or(match self.field {
            FieldKind::Grid => 0.1,
            FieldKind::Mlp => 5e-4,
        })
    }

    /// Resolve `camera = "auto"` from the training frames' field of view in degrees (see
    /// [`AUTO_PINHOLE_MIN_FOV_DEG`]).
    pub fn camera_kind(&self, fov_deg: Option<f64>) -> CameraKind {
        match self.camera {
            CameraChoice::Orthographic => CameraKind::Orthographic,
            CameraChoice::Pinhole => CameraKind::Pinhole,
            CameraChoice::Auto => match fov_deg {
                Some(f) if f >= AUTO_PINHOLE_MIN_FOV_DEG => CameraKind::Pinhole,
                _ => CameraKind::Orthographic,
            },
        }
    }

    /// Range checks, so a bad config fails before any work.
    pub fn validate(&self) -> Result<(), TrainError> {
        let bad = |what: &str| Err(TrainError::Config(what.to_string()));
        if self.train_resolution < 8 {
            return bad("train_resolution must be at least 8");
        }
        if self.rays_per_step == 0 || self.samples_per_ray < 4 {
            return bad("rays_per_step must be > 0 and samples_per_ray >= 4");
        }
        if self.field == FieldKind::Grid && self.grid_resolution < 8 {
            return bad("grid_resolution must be at least 8");
        }
        if self.sh_degree > field::grid::MAX_SH_DEGREE {
            return bad("sh_degree must be 0, 1 or 2");
        }
        if !(0.0..=1.0).contains(&self.c2f_start)
            || !(0.0..=1.0).contains(&self.c2f_end)
            || self.c2f_end < self.c2f_start
        {
            return bad("c2f_start and c2f_end must satisfy 0 <= start <= end <= 1");
        }
        if !(self.pose_prior_weight >= 0.0 && self.pose_prior_weight.is_finite()) {
            return bad("pose_prior_weight must be a finite non-negative number");
        }
        if !(self.residual_lr_factor >= 0.0 && self.residual_lr_factor.is_finite()) {
            return bad("residual_lr_factor must be a finite non-negative number");
        }
        if self.registration_seed_frames < 2 {
            return bad("registration_seed_frames must be at least 2 (a rate needs two registered frames)");
        }
        if !(0.0..1.0).contains(&self.registration_end) {
            return bad("registration_end must be in [0, 1)");
        }
        if !(0.0..1.0).contains(&self.camera_warmup) {
            return bad("camera_warmup must be in [0, 1)");
        }
        for (name, w) in [
            ("flyby_scale_weight", self.flyby_scale_weight),
            ("opacity_prior_weight", self.opacity_prior_weight),
            ("search_opacity_prior_weight", self.search_opacity_prior_weight),
        ] {
            if !(w >= 0.0 && w.is_finite()) {
                return Err(TrainError::Config(format!("{name} must be a finite non-negative number")));
            }
        }
        if !(0.0..0.5).contains(&self.val_fraction) {
            return bad("val_fraction must be in [0, 0.5)");
        }
        if !(self.early_termination > 0.0 && self.early_termination < 1.0) {
            return bad("early_termination must be in (0, 1)");
        }
        if !(self.grad_clip > 0.0) || !(self.time_budget_s > 0.0) {
            return bad("grad_clip and time_budget_s must be positive");
        }
        for (name, v) in [
            ("lr_camera", self.lr_camera),
            ("lr_appearance", self.lr_appearance),
            ("lr_field", self.lr_field_or_default()),
        ] {
            if !(v >= 0.0 && v.is_finite()) {
                return Err(TrainError::Config(format!("{name} must be a finite non-negative number")));
            }
        }
        Ok(())
    }
}

/// `camera = "auto"` takes the pinhole model only for training frames at least this wide in angle
/// (the crop, see [`crop_fov_deg`]); narrower frames are orthographic to within their perspective.
/// On Mitsuba pinhole passes rendered at a 20° field of view (crops 27° wide), satd's pinhole,
/// its focal started at the crop's field and its cameras orbiting the box, against the
/// orthographic model: held-out 39.11 against 41.32 dB and rotation error 1.9° against 18.1° (a
/// 30° pass), 39.92 against 36.50 dB and 5.2° against 16.7° (a 60° pass). A telescope's crop spans
/// arcminutes, so a real pass stays orthographic.
pub const AUTO_PINHOLE_MIN_FOV_DEG: f64 = 20.0;

/// The field of view of the training frames in degrees: `fov_deg` across a source frame whose
/// longer side is `source_side` pixels (what a header's FOV describes), cut to the `window`
/// source pixels the crop kept; the whole frame's without a crop.
pub fn crop_fov_deg(fov_deg: Option<f64>, window: Option<f64>, source_side: usize) -> Option<f64> {
    let fov = fov_deg?;
    match window {
        Some(w) if source_side > 0 && w > 0.0 => Some(fov * w / source_side as f64),
        _ => Some(fov),
    }
}

/// The frames of one pass, preprocessed (background ≈ 0, object positive, linear units, all the
/// same size).
#[derive(Clone, Debug)]
pub struct TrainInput {
    pub frames: Vec<Frame>,
    /// Indices of frames held out for evaluation (never trained on).
    pub heldout: Vec<usize>,
    /// Seconds from the pass start, per frame (smoothness prior and sweep).
    pub times: Vec<f64>,
    /// Field of view of the training frames (the crop, see [`crop_fov_deg`]), degrees, for
    /// camera = "auto".
    pub fov_deg: Option<f64>,
    /// Known body-to-camera rotations per frame (camera x right, y down, z along the line of sight),
    /// in any common body frame: from ephemeris or a cameras file. Cameras start here instead of at
    /// identity; with `poses = "fixed"` they stay.
    pub pose_prior: Option<Vec<camera::Mat3>>,
    /// Range to the target per frame (any unit), from the ephemeris: an orthographic camera starts
    /// at the magnification it implies, relative to the reference frame (image scale ∝ 1/range;
    /// preprocessing crops one window size for the whole pass, so the range change survives it).
    pub range_prior: Option<Vec<f64>>,
}

/// Hold out one frame in eight (the pose-free literature's split): frames 4, 12, 20, … so held-out
/// frames sit between training frames and never at the ends of the pass.
pub fn heldout_one_in_eight(n_frames: usize) -> Vec<usize> {
    if n_frames < 8 {
        return Vec::new();
    }
    (0..n_frames).filter(|i| i % 8 == 4).collect()
}

/// What the caller hears after each step, and answers with `Control`.
pub struct Progress<'a> {
    pub step: u64,
    pub max_steps: u64,
    pub wall_s: f64,
    /// Training loss (MSE on normalised intensities) of this step.
    pub loss: f64,
    /// Validation PSNR when this step validated.
    pub val_psnr: Option<f64>,
    /// Set every `checkpoint_every` steps: the model to save (then resume from with `train`).
    pub checkpoint: Option<&'a Model>,
    /// Set while the step belongs to a pose-search trial rather than the real run: which trial.
    /// `step` and `max_steps` are then the trial's own, `wall_s` is on the run's clock.
    pub search: Option<SearchStage>,
}

/// Where the pose search is: the trial running, out of the trials it plans.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SearchStage {
    /// 1 for the short first round, 2 for the finals.
    pub round: u8,
    /// 0-based over the whole search.
    pub trial: usize,
    /// Trials planned: round one's, plus at most three finals.
    pub planned: usize,
    /// The trial's start: total sweep rotation (axis × angle) in degrees.
    pub start_deg: [f64; 3],
}

/// One pose-search trial as it ran, for the report and `curve.csv`.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct SearchTrial {
    pub round: u8,
    pub start_deg: [f64; 3],
    pub steps: u64,
    /// PSNR of the probe frames it never trained on (what chose the start); absent when the
    /// trial was stopped before it finished.
    pub probe_psnr: Option<f64>,
    /// The sweep it had learned when it ended, degrees.
    pub learned_deg: [f64; 3],
    /// Seconds on the run's clock (the same axis as `CurvePoint::wall_s`).
    pub started_s: f64,
    pub ended_s: f64,
    /// Its training curve, `wall_s` on the run's clock.
    #[serde(skip)]
    pub curve: Vec<CurvePoint>,
}

/// The axis estimate the search started from, for the report.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct SearchAxisRecord {
    /// Image-plane direction of the axis, degrees in [0, 180): 0 along x (columns), 90 along y
    /// (rows, downwards).
    pub angle_deg: f64,
    /// Worst over best score of the directions (1: the frames did not tell them apart).
    pub contrast: f64,
    pub frame_pairs: usize,
    /// Wall time of the estimate.
    pub seconds: f64,
}

/// The caller's answer to a `Progress`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Control {
    Continue,
    /// Stop now (e.g. SIGTERM): `train` returns the model as it is, with `StopReason::Caller`.
    /// Stopped during the pose search, that model has taken no step (`optim.step == 0`) and
    /// is no start to resume from: a resumed run would skip the search.
    Stop,
}

/// One point of the training curve.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct CurvePoint {
    pub step: u64,
    pub wall_s: f64,
    pub loss: f64,
    pub val_psnr: Option<f64>,
}

/// Why training ended.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum StopReason {
    MaxSteps,
    TimeBudget,
    EarlyStopping,
    Caller,
}

/// The result of a training run.
#[derive(Clone, Debug)]
pub struct TrainOutcome {
    pub model: Model,
    /// The real run's curve, `wall_s` counted from the start of training (the search included).
    pub curve: Vec<CurvePoint>,
    /// The pose search's trials in the order they ran (empty when none ran).
    pub search: Vec<SearchTrial>,
    /// The sweep axis the search estimated from the frames, when it did.
    pub search_axis: Option<SearchAxisRecord>,
    pub stop_reason: StopReason,
    /// NaN/Inf events recovered from by rolling back.
    pub rollbacks: u32,
    /// Mean samples evaluated per ray over the run (what occupancy and termination bought).
    pub mean_samples_per_ray: f64,
    pub wall_s: f64,
    /// The backend that ran the steps: "cpu (N threads)" or "gpu: ADAPTER (TYPE)".
    pub backend: String,
}

/// Training failures. `InsufficientData` is the expected answer for degenerate passes.
#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    #[error("insufficient data: {0}")]
    InsufficientData(String),
    #[error("invalid training input: {0}")]
    BadInput(String),
    #[error("invalid training configuration: {0}")]
    Config(String),
    #[error("training diverged: {0}")]
    Diverged(String),
    #[error("cannot resume: {0}")]
    Resume(String),
    #[error("thread pool: {0}")]
    ThreadPool(String),
    #[error("gpu backend: {0}")]
    Gpu(#[from] gpu::GpuError),
}

/// Train a model of one pass. `resume` continues a checkpointed run of the same input and config.
/// `progress` is called after every step and may stop the run. The time budget and the search's
/// share of it are read on `clock` (`clock::SystemClock` in the product).
pub fn train(
    input: &TrainInput,
    cfg: &TrainConfig,
    resume: Option<Model>,
    progress: &mut dyn FnMut(&Progress) -> Control,
    clock: &dyn Clock,
) -> Result<TrainOutcome, TrainError> {
    trainer::run(input, cfg, resume, progress, Backend::for_config(cfg)?, clock)
}

pub use frames::{prepare_frames, resample_frame, PreparedFrames};

#[cfg(test)]
mod tests {
    use super::{crop_fov_deg, CameraChoice, CameraKind, TrainConfig, AUTO_PINHOLE_MIN_FOV_DEG};

    #[test]
    fn auto_takes_the_pinhole_only_for_a_wide_crop() {
        assert_eq!(AUTO_PINHOLE_MIN_FOV_DEG, 20.0);
        // A 38.85° frame of 256 px cropped to a 179 px window spans 27.2°.
        let crop = crop_fov_deg(Some(38.85), Some(179.0), 256).unwrap();
        assert!((crop - 27.1646).abs() < 1e-3, "{crop}");
        assert_eq!(crop_fov_deg(Some(2.0), None, 256), Some(2.0), "no crop: the whole frame");
        assert_eq!(crop_fov_deg(None, Some(100.0), 256), None);
        let auto = TrainConfig { camera: CameraChoice::Auto, ..TrainConfig::default() };
        assert_eq!(auto.camera_kind(Some(crop)), CameraKind::Pinhole);
        assert_eq!(auto.camera_kind(Some(19.9)), CameraKind::Orthographic);
        assert_eq!(auto.camera_kind(None), CameraKind::Orthographic);
        assert_eq!(auto.camera_kind(Some(AUTO_PINHOLE_MIN_FOV_DEG)), CameraKind::Pinhole);
        let pinhole = TrainConfig { camera: CameraChoice::Pinhole, ..TrainConfig::default() };
        assert_eq!(pinhole.camera_kind(Some(0.01)), CameraKind::Pinhole);
    }
}
