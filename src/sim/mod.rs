//! The pass simulator: a procedural satellite seen by a telescope through the atmosphere onto a
//! real sensor, frame by frame, with the ground truth every benchmark and test scores against.
//!
//! [`simulate`] is pure and deterministic: a [`SimSpec`] (every parameter, serialisable, built from
//! a [`Preset`] or by hand) gives the same 16-bit frames bit for bit on any machine and thread
//! count, because the random numbers come from this module's own generator ([`rng`]), one stream
//! per frame and row. `spec.seed` drives only the noise (shot, read, cosmic rays); everything in
//! [`Truth`] (poses, sun, drift, seeing, hot-pixel layout, clean images) comes from
//! `spec.scene_seed`, so two seeds give different noise over the same truth. [`write_pass`] is the
//! thin shell that puts a pass on disk through the ingest writers (FITS, SER or raw + TOML) with
//! its truth beside it.
//!
//! The pipeline per frame: [`camera::pass_geometry`] (line of sight, sun, roll, drift, seeing) →
//! [`render::render`] (supersampled ray casting with sun shadows, Gaussian seeing) →
//! [`sensor::expose`] (sky, dark, Poisson, cosmic rays, read noise, gain, bias, clipping).
//!
//! Materials are Lambertian plus a normalised Blinn–Phong lobe, and, for the solar wing of the
//! `glint` and `glint-wide` presets, a GGX rough-conductor lobe ([`brdf`]) that mirrors the sun
//! into the telescope for a few frames: on the 30° `glint` pass the brightest noise-free object
//! pixel goes from 304 to 24 996 e- (82×, peak in frames 18–19), on the 60° `glint-wide` pass
//! from 53 to 24 996 e- (471×, peak at frame 17), while the matte bus stays darker than the wing
//! in every frame (`satd simulate` prints the range of every pass it writes). Those presets also drift the object in a damped random walk scaled to ±30 px
//! ([`DriftSpec::walk_max_px`]). Every other preset's output is pinned bit for bit by a test.
//!
//! Two pass geometries: the straight-line flyby of [`PassSpec`] past an attitude-fixed satellite
//! (every preset but one), or, when [`SimSpec::orbit`] is set, a real orbit: the line of sight,
//! the sun, the field rotation and the range of every frame come from [`crate::ephemeris`] for the
//! spec's TLE seen from its site, and the TLE and the site are written into the headers, so the
//! truth is exactly what the ephemeris computes from those headers (the `overhead` preset).
//!
//! Deliberately not modelled: motion blur within an exposure (the geometry is frozen at
//! DATE-OBS; exposures are tens of milliseconds), atmospheric extinction and scintillation,
//! flat-field and nonlinearity, and the Earth's shadow (an orbit pass is chosen sunlit).

pub mod brdf;
pub mod camera;
pub mod presets;
pub mod render;
pub mod rng;
pub mod scene;
pub mod sensor;
pub mod write;

use std::path::PathBuf;

use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::frame::{Frame, FrameMeta, SampleType, SourceFormat};
use crate::ingest::{HeaderCard, HeaderValue, ReaderConfig};
use crate::time::UtcTime;

pub use brdf::Microfacet;
pub use camera::{pass_geometry, FrameGeometry};
pub use presets::Preset;
pub use scene::{CellGrid, Material, Part, SatelliteShape, Scene, Shape, WingedCylinderShape};
pub use sensor::HotPixel;
pub use write::{write_pass, OutputFormat, WrittenPass};

/// Why a simulation could not be set up or written.
#[derive(Debug, thiserror::Error)]
pub enum SimError {
    #[error("unknown preset '{0}' (expected reference, wide, dim, tiny, overhead, glint or glint-wide)")]
    UnknownPreset(String),
    #[error("unknown output format '{0}' (expected fits, ser or raw)")]
    UnknownFormat(String),
    #[error("invalid simulation spec: {0}")]
    InvalidSpec(String),
    #[error("{}: {reason}", .path.display())]
    Io { path: PathBuf, reason: String },
    #[error(transparent)]
    Ingest(#[from] crate::ingest::IngestError),
    #[error(transparent)]
    Write(#[from] crate::durable::WriteError),
}

/// Header identity of the simulated target.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TargetSpec {
    /// OBJECT card.
    pub object: String,
    /// NORAD_ID card (omitted when `None`), which readers try before OBJECT.
    pub norad_id: Option<i64>,
}

/// The observatory: header cards for every pass, and the observer of an orbit pass (the flyby
/// geometry does not use it).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SiteSpec {
    pub lat_deg: f64,
    pub lon_deg: f64,
    pub elev_m: f64,
    pub telescope: String,
    pub instrument: String,
}

/// Tracking error of the mount, in pixels.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct DriftSpec {
    /// Total linear drift (x, y) from the first frame to the last.
    pub linear_px: [f64; 2],
    /// Standard deviation of the per-frame change of the drift velocity (px/frame²): a random
    /// walk on velocity, so the path is smooth.
    pub walk_px: f64,
    /// Fraction of the drift velocity lost each frame (0 keeps it all): a damped walk wanders
    /// back and forth instead of running away in one direction, as a mount's guiding does.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub walk_damping: f64,
    /// When set, the walk (mean removed, before the linear drift is added) is scaled so that its
    /// largest excursion along either image axis is exactly this many pixels.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub walk_max_px: Option<f64>,
}

impl DriftSpec {
    /// A linear drift plus an undamped, unscaled random walk of velocity.
    pub const fn linear_and_walk(linear_px: [f64; 2], walk_px: f64) -> DriftSpec {
        DriftSpec { linear_px, walk_px, walk_damping: 0.0, walk_max_px: None }
    }
}

fn is_zero(x: &f64) -> bool {
    *x == 0.0
}

/// How the line of sight and the sun move through the pass, in the body frame.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct PassSpec {
    /// Line of sight (telescope → satellite) at sweep angle 0.
    pub view_dir_ref: [f64; 3],
    /// Body axis the line of sight turns about (made perpendicular to `view_dir_ref`); it is
    /// also "up" in the unrolled image.
    pub sweep_axis: [f64; 3],
    /// Sweep angle of the first and last frame, degrees (right-handed about `sweep_axis`).
    pub sweep_start_deg: f64,
    pub sweep_end_deg: f64,
    /// Sweep angle at closest approach: the angular rate peaks and the range is least there.
    pub closest_approach_deg: f64,
    pub range_min_km: f64,
    /// Field rotation of the alt-az mount at the first and last frame, degrees (linear between).
    pub roll_start_deg: f64,
    pub roll_end_deg: f64,
    /// The sun, fixed in inertial space: its azimuth about `sweep_axis` at the first frame, in
    /// the same sense and from the same zero as the sweep angle but measured from the direction
    /// back to the telescope (so azimuth = sweep angle and elevation 0 is zero phase).
    pub sun_azimuth_deg: f64,
    /// The sun's elevation toward `sweep_axis` (image up) above the sweep plane.
    pub sun_elevation_deg: f64,
    /// How far the satellite's attitude turns the sun about `sweep_axis` in the body frame over
    /// the pass (0 for an inertially fixed satellite, about 4° per minute for a nadir-pointing
    /// one in low orbit). The phase angle follows from the sun and the line of sight.
    pub sun_rotation_deg: f64,
    pub drift: DriftSpec,
}

/// A pass flown on an orbit: the geometry comes from the ephemeris of `tle` seen from the spec's
/// site (its latitude, longitude and elevation taken as WGS84 geodetic), not from the flyby
/// fields of [`PassSpec`] (of which only `range_min_km`, the range the image scale refers to, and
/// `drift` are used).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct OrbitSpec {
    /// The two TLE lines, written as the TLE1/TLE2 cards.
    pub tle: [String; 2],
    /// The satellite's attitude: the simulated body frame is this model's body frame.
    pub attitude: crate::ephemeris::Attitude,
    /// How the camera sits on the mount (image up).
    pub image_up: crate::ephemeris::ImageUp,
}

impl OrbitSpec {
    /// The ephemeris settings that reproduce this pass's truth from its headers.
    pub fn ephemeris_config(&self) -> crate::ephemeris::EphemerisConfig {
        crate::ephemeris::EphemerisConfig { attitude: self.attitude, image_up: self.image_up, ..Default::default() }
    }
}

/// Projection model of the camera.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum Projection {
    /// Parallel rays along the line of sight: a telescope at hundreds of kilometres.
    Orthographic,
    /// A pinhole at `distance_m` from the body origin at closest approach (further away in
    /// proportion to the range elsewhere), focal length `pixels_per_metre · distance_m` pixels.
    Pinhole { distance_m: f64 },
}

/// Telescope optics and seeing.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct OpticsSpec {
    pub projection: Projection,
    /// Image scale at the body origin at closest approach (it shrinks with range elsewhere).
    pub pixels_per_metre: f64,
    /// Rays per pixel along each axis (S×S per pixel, stratified).
    pub supersample: usize,
    /// Nominal seeing FWHM in pixels (Gaussian PSF); 0 disables the blur.
    pub psf_fwhm_px: f64,
    /// Relative rms frame-to-frame variation of the FWHM.
    pub psf_fwhm_jitter: f64,
}

/// Illumination, in units where the sun's irradiance is `sun_irradiance`.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct LightingSpec {
    pub sun_irradiance: f64,
    /// Uniform ambient irradiance standing in for Earthshine (diffuse only, never shadowed).
    pub earthshine_irradiance: f64,
    /// Cast shadow rays toward the sun.
    pub shadows: bool,
}

/// The detector.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct SensorSpec {
    pub exposure_s: f64,
    /// Object electrons per pixel per second for unit radiance (collecting area, throughput and
    /// pixel solid angle folded together).
    pub flux_e_per_s: f64,
    /// Sky background, electrons per pixel per second.
    pub sky_e_per_s: f64,
    pub read_noise_e: f64,
    pub gain_e_per_adu: f64,
    pub bias_adu: f64,
    /// Output values are clipped to `0..=saturation_adu`.
    pub saturation_adu: u16,
    pub n_hot_pixels: usize,
    /// Dark-current range of hot pixels (log-uniform), e-/s.
    pub hot_dark_e_per_s: [f64; 2],
    /// Mean number of cosmic-ray hits per frame (Poisson).
    pub cosmic_rays_per_frame: f64,
    /// Range of the charge a hit leaves per pixel crossed (log-uniform), electrons.
    pub cosmic_ray_e: [f64; 2],
}

/// Every parameter of a simulated pass.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SimSpec {
    /// Preset name or a free label; written to the SIMPRSET card.
    pub name: String,
    /// Noise seed: shot and read noise, cosmic rays.
    pub seed: u64,
    /// Truth seed: drift, seeing, hot-pixel layout.
    pub scene_seed: u64,
    pub n_frames: usize,
    pub width: usize,
    pub height: usize,
    /// DATE-OBS (start of exposure) of frame 0.
    pub start_time: UtcTime,
    /// Seconds between consecutive frames' DATE-OBS.
    pub cadence_s: f64,
    /// Frames with `frame_idx % heldout_every == heldout_offset` are held out for evaluation.
    pub heldout_every: usize,
    pub heldout_offset: usize,
    pub target: TargetSpec,
    pub site: SiteSpec,
    pub scene: Scene,
    pub pass: PassSpec,
    /// A real orbit instead of the straight-line flyby (absent in specs written before it existed).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub orbit: Option<OrbitSpec>,
    pub optics: OpticsSpec,
    pub lighting: LightingSpec,
    pub sensor: SensorSpec,
}

impl SimSpec {
    /// The spec of a named pass with the given noise seed.
    pub fn preset(preset: Preset, seed: u64) -> SimSpec {
        presets::spec(preset, seed)
    }

    /// DATE-OBS of frame `k`, rounded to the microsecond.
    pub fn frame_time(&self, k: usize) -> UtcTime {
        self.start_time.plus_seconds(k as f64 * self.cadence_s)
    }

    pub fn is_heldout(&self, frame_idx: usize) -> bool {
        self.heldout_every > 0 && frame_idx % self.heldout_every == self.heldout_offset
    }

    /// Arcseconds per pixel, the same in every frame (the image scale shrinks with range exactly
    /// as the range grows).
    pub fn pixel_scale_arcsec(&self) -> f64 {
        const ARCSEC_PER_RAD: f64 = 206_264.806_247_096_36;
        ARCSEC_PER_RAD / (self.optics.pixels_per_metre * self.pass.range_min_km * 1e3)
    }

    /// Checks a spec read from outside (a file, the command line) before simulating it.
    pub fn validate(&self) -> Result<(), SimError> {
        let bad = |m: String| Err(SimError::InvalidSpec(m));
        let finite = |name: &str, v: f64| {
            if v.is_finite() {
                Ok(())
            } else {
                bad(format!("{name} is not finite"))
            }
        };
        if self.width == 0 || self.height == 0 || self.width > 16384 || self.height > 16384 {
            return bad(format!("frame size {}×{} must be between 1 and 16384 on each side", self.width, self.height));
        }
        if self.n_frames == 0 || self.n_frames > 100_000 {
            return bad(format!("n_frames = {} must be between 1 and 100000", self.n_frames));
        }
        if self.optics.supersample == 0 || self.optics.supersample > 16 {
            return bad(format!("optics.supersample = {} must be between 1 and 16", self.optics.supersample));
        }
        if !positive_finite(self.optics.pixels_per_metre) {
            return bad("optics.pixels_per_metre must be positive".into());
        }
        if !(0.0..=50.0).contains(&self.optics.psf_fwhm_px) || !(0.0..=1.0).contains(&self.optics.psf_fwhm_jitter) {
            return bad("optics.psf_fwhm_px must be in 0..=50 and psf_fwhm_jitter in 0..=1".into());
        }
        if let Projection::Pinhole { distance_m } = self.optics.projection {
            if !positive_finite(distance_m) {
                return bad("pinhole distance_m must be positive".into());
            }
        }
        if !positive_finite(self.pass.range_min_km) {
            return bad("pass.range_min_km must be positive".into());
        }
        for (name, deg) in [("sweep_start_deg", self.pass.sweep_start_deg), ("sweep_end_deg", self.pass.sweep_end_deg)]
        {
            if (deg - self.pass.closest_approach_deg).abs() >= 89.0 {
                return bad(format!(
                    "pass.{name} must be within 89° of closest_approach_deg (the range grows without bound)"
                ));
            }
        }
        let s = &self.sensor;
        let exposure_ok = s.exposure_s.is_finite() && s.exposure_s >= 0.0;
        if !positive_finite(s.gain_e_per_adu) || !exposure_ok {
            return bad("sensor.gain_e_per_adu must be positive and exposure_s non-negative".into());
        }
        for (name, v) in [
            ("cadence_s", self.cadence_s),
            ("sensor.flux_e_per_s", s.flux_e_per_s),
            ("sensor.sky_e_per_s", s.sky_e_per_s),
            ("sensor.read_noise_e", s.read_noise_e),
            ("sensor.bias_adu", s.bias_adu),
            ("sensor.cosmic_rays_per_frame", s.cosmic_rays_per_frame),
            ("pass.roll_start_deg", self.pass.roll_start_deg),
            ("pass.roll_end_deg", self.pass.roll_end_deg),
            ("pass.sun_azimuth_deg", self.pass.sun_azimuth_deg),
            ("pass.sun_elevation_deg", self.pass.sun_elevation_deg),
            ("pass.sun_rotation_deg", self.pass.sun_rotation_deg),
            ("pass.sweep_start_deg", self.pass.sweep_start_deg),
            ("pass.sweep_end_deg", self.pass.sweep_end_deg),
            ("pass.closest_approach_deg", self.pass.closest_approach_deg),
            ("optics.psf_fwhm_px", self.optics.psf_fwhm_px),
        ] {
            finite(name, v)?;
            if v < 0.0 && !name.starts_with("pass.") && name != "sensor.bias_adu" {
                return bad(format!("{name} must not be negative"));
            }
        }
        for (name, [lo, hi]) in
            [("sensor.hot_dark_e_per_s", s.hot_dark_e_per_s), ("sensor.cosmic_ray_e", s.cosmic_ray_e)]
        {
            if !(positive_finite(lo) && positive_finite(hi) && lo <= hi) {
                return bad(format!("{name} must be a range [low, high] of positive numbers"));
            }
        }
        let d = &self.pass.drift;
        if !(d.walk_damping.is_finite() && (0.0..=1.0).contains(&d.walk_damping)) {
            return bad("pass.drift.walk_damping must be between 0 and 1".into());
        }
        if d.walk_max_px.is_some_and(|m| !(m.is_finite() && m >= 0.0)) {
            return bad("pass.drift.walk_max_px must not be negative".into());
        }
        for part in &self.scene.parts {
            for (side, m) in [("front", &part.front), ("back", &part.back)] {
                if let Some(lobe) = &m.microfacet {
                    if !lobe.is_physical() || !(0.0..=1.0).contains(&m.albedo) {
                        return bad(format!(
                            "part '{}' {side}: a microfacet material needs alpha in 0.001..=1, f0 and albedo in 0..=1",
                            part.name
                        ));
                    }
                }
            }
        }
        if s.cosmic_rays_per_frame > 10_000.0 {
            return bad("sensor.cosmic_rays_per_frame must be at most 10000".into());
        }
        if let Some(orbit) = &self.orbit {
            // The geometry must be computable for every frame, or `simulate` would fall back to the flyby.
            camera::orbit_views(self, orbit).map_err(|e| SimError::InvalidSpec(format!("orbit: {e}")))?;
        }
        Ok(())
    }
}

fn positive_finite(x: f64) -> bool {
    x.is_finite() && x > 0.0
}

/// One simulated frame as a camera would deliver it.
#[derive(Clone, Debug, PartialEq)]
pub struct SimFrame {
    pub width: usize,
    pub height: usize,
    /// Row-major ADU, row 0 first (written as the first FITS row, y = 1).
    pub adu: Vec<u16>,
    /// DATE-OBS, start of exposure.
    pub time: UtcTime,
    /// Header cards beyond the structural ones (the writer adds SIMPLE, BITPIX, NAXIS...).
    pub cards: Vec<HeaderCard>,
}

/// Ground truth of one frame. The images are kept out of `truth.json` (they are written as FITS
/// and PNG beside it).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TruthFrame {
    pub frame_idx: usize,
    /// The file the frame was written to (relative to the pass folder; `pass.ser` for SER, where
    /// `frame_idx` is the index inside the video).
    pub file_name: String,
    pub time: UtcTime,
    /// Held out for evaluation: never to be used in training.
    pub heldout: bool,
    /// Row-major: `p_cam[i] = Σ_j R[i][j]·p_body[j]`; camera x right, y down the rows, z along
    /// the line of sight away from the telescope.
    pub rotation_body_to_camera: [[f64; 3]; 3],
    /// Unit line of sight (telescope → satellite) in the body frame: row 2 of the rotation.
    pub view_dir_body: [f64; 3],
    /// Unit vector from the satellite toward the sun, body frame.
    pub sun_dir_body: [f64; 3],
    pub phase_angle_deg: f64,
    /// Flyby: sweep angle about `spec.pass.sweep_axis` from `spec.pass.view_dir_ref`. Orbit: the
    /// ephemeris aspect angle (satellite → telescope from body +z, the nadir axis).
    pub aspect_angle_deg: f64,
    /// Field rotation about the line of sight (flyby: from the unrolled camera; orbit: the
    /// parallactic angle of the ephemeris).
    pub roll_deg: f64,
    pub range_km: f64,
    /// Image scale at the body origin in this frame.
    pub pixels_per_metre: f64,
    /// Where the body origin projects: x = column, y = row, pixel centres at integer + 0.5
    /// (pixel (0, 0) spans [0, 1) × [0, 1)).
    pub object_center_px: [f64; 2],
    pub psf_fwhm_px: f64,
    /// Pinhole projection only: camera centre to body origin, metres.
    pub camera_distance_m: Option<f64>,
    /// Brightest noise-free object pixel (after blur), electrons.
    pub peak_signal_e: f64,
    /// `peak / sqrt(peak + sky + read²)` at that pixel.
    pub peak_snr: f64,
    /// Noise-free object signal in ADU above bias and sky, seeing blur included, not clipped.
    #[serde(skip)]
    pub clean: Vec<f32>,
    /// Metres along the line of sight from the plane through the body origin perpendicular to
    /// it (positive away from the telescope), at pixel centres, unblurred; 0 where `mask` is 0.
    #[serde(skip)]
    pub depth: Vec<f32>,
    /// 1 where the pixel-centre ray hits the object.
    #[serde(skip)]
    pub mask: Vec<u8>,
}

/// Ground truth of a pass.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Truth {
    pub spec: SimSpec,
    /// A reminder of the coordinate conventions, for whoever opens `truth.json`.
    pub conventions: String,
    /// Largest edge of the object's axis-aligned bounding box in the body frame, metres (the
    /// "object size" depth errors are quoted against).
    pub object_size_m: f64,
    /// The sensor's hot pixels (same in every frame).
    pub hot_pixels: Vec<HotPixel>,
    pub frames: Vec<TruthFrame>,
}

/// A simulated pass: the frames and their truth.
#[derive(Clone, Debug, PartialEq)]
pub struct SimPass {
    pub frames: Vec<SimFrame>,
    pub truth: Truth,
}

impl SimPass {
    /// The frames as ingest would hand them on after reading the FITS files, without touching the
    /// filesystem: ADU as f32, every pixel valid, metadata parsed from the same header cards by
    /// the ingest header parser. `meta.path` is the frame's file name (FITS layout), relative.
    pub fn to_frames(&self, cfg: &ReaderConfig) -> Vec<Frame> {
        self.frames
            .iter()
            .zip(&self.truth.frames)
            .map(|(f, t)| {
                let mut meta = FrameMeta::for_path(&t.file_name);
                meta.format = Some(SourceFormat::Fits);
                meta.sample_type = Some(SampleType::U16);
                meta.hdu = Some(0);
                let cards: Vec<(String, String)> = f.cards.iter().map(|c| (c.key.clone(), c.value.to_text())).collect();
                crate::ingest::header::fill_meta(&mut meta, &cards, cfg);
                crate::ingest::header::derive_fov(&mut meta, f.width, f.height);
                let pixels = f.adu.iter().map(|&a| f32::from(a)).collect();
                Frame::new(f.width, f.height, pixels, meta)
            })
            .collect()
    }
}

const CONVENTIONS: &str = "Body frame in metres. Camera axes: x right, y down the image rows, z along the line of \
sight away from the telescope; rotation_body_to_camera is row-major (p_cam = R p_body). Pixel (col, row) spans \
[col, col+1) x [row, row+1): centres at integer + 0.5; object_center_px = (x = column, y = row) of the body origin; \
orthographic projection px = object_center_px + pixels_per_metre * (x_cam, y_cam). Row 0 is the first stored \
row (FITS y = 1). clean: ADU above bias + sky, blurred, unclipped; depth: z_cam of the first hit at the pixel \
centre, 0 off the object; mask: 1 on the object.";

/// The default file name of frame `k` (FITS layout).
pub fn frame_file_name(k: usize) -> String {
    format!("frame_{k:03}.fits")
}

/// Simulates the pass described by `spec`.
///
/// Deterministic: the same spec gives identical output on any machine and thread count.
/// Degenerate specs do not panic (an empty frame size gives empty images, zero frames an empty
/// pass); call [`SimSpec::validate`] first on a spec from outside.
pub fn simulate(spec: &SimSpec) -> SimPass {
    let compiled = scene::CompiledScene::new(&spec.scene);
    let geometry = pass_geometry(spec);
    let hot = sensor::hot_pixels(spec);
    let (w, h) = (spec.width, spec.height);
    let s = &spec.sensor;
    let e_per_radiance = s.flux_e_per_s * s.exposure_s;
    let gain = if s.gain_e_per_adu > 0.0 { s.gain_e_per_adu } else { 1.0 };
    let noise_floor_e = s.sky_e_per_s * s.exposure_s + s.read_noise_e * s.read_noise_e;
    let pixel_scale = spec.pixel_scale_arcsec();

    let (frames, truth_frames): (Vec<SimFrame>, Vec<TruthFrame>) = geometry
        .par_iter()
        .map(|g| {
            let rendered = render::render(&compiled, g, &spec.lighting, w, h, spec.optics.supersample);
            let object_e: Vec<f64> = rendered.radiance.iter().map(|r| r * e_per_radiance).collect();
            let adu = sensor::expose(spec, g.frame_idx, &object_e, &hot);
            let peak = object_e.iter().copied().fold(0.0, f64::max);
            let frame = SimFrame { width: w, height: h, adu, time: g.time, cards: header_cards(spec, g, pixel_scale) };
            let truth = TruthFrame {
                frame_idx: g.frame_idx,
                file_name: frame_file_name(g.frame_idx),
                time: g.time,
                heldout: spec.is_heldout(g.frame_idx),
                rotation_body_to_camera: g.rotation_body_to_camera(),
                view_dir_body: g.view_dir.to_array(),
                sun_dir_body: g.sun_dir.to_array(),
                phase_angle_deg: g.phase_angle_deg,
                aspect_angle_deg: g.aspect_angle_deg,
                roll_deg: g.roll_deg,
                range_km: g.range_km,
                pixels_per_metre: g.pixels_per_metre,
                object_center_px: g.center_px.to_array(),
                psf_fwhm_px: g.psf_fwhm_px,
                camera_distance_m: g.camera_distance_m,
                peak_signal_e: peak,
                peak_snr: peak / (peak + noise_floor_e).max(1e-300).sqrt(),
                clean: object_e.iter().map(|e| (e / gain) as f32).collect(),
                depth: rendered.depth,
                mask: rendered.mask,
            };
            (frame, truth)
        })
        .unzip();

    let truth = Truth {
        spec: spec.clone(),
        conventions: CONVENTIONS.to_string(),
        object_size_m: compiled.aabb_max_edge(),
        hot_pixels: hot,
        frames: truth_frames,
    };
    SimPass { frames, truth }
}

/// `YYYY-MM-DDThh:mm:ss.sss`, the FITS DATE-OBS form with milliseconds.
pub fn date_obs_string(t: UtcTime) -> String {
    // Round to the millisecond first, so 59.9996 s carries into the next minute correctly.
    let ms = UtcTime::from_unix_us((t.unix_us() as f64 / 1000.0).round() as i64 * 1000);
    let (y, mo, d, h, mi, s, us) = ms.civil();
    format!("{y:04}-{mo:02}-{d:02}T{h:02}:{mi:02}:{s:02}.{:03}", us / 1000)
}

fn header_cards(spec: &SimSpec, g: &FrameGeometry, pixel_scale_arcsec: f64) -> Vec<HeaderCard> {
    use HeaderValue::{Float, Int, Str};
    let s = &spec.sensor;
    let card = |k: &str, v: HeaderValue, c: &str| HeaderCard::new(k, v).with_comment(c);
    let mut cards = vec![
        card("DATE-OBS", Str(date_obs_string(g.time)), "UTC start of exposure"),
        card("TIMESYS", Str("UTC".into()), "time scale of DATE-OBS"),
        card("MJD-OBS", Float(g.time.mjd()), "MJD (UTC) of DATE-OBS"),
        card("EXPTIME", Float(s.exposure_s), "[s] exposure time"),
        card("IMAGETYP", Str("object".into()), "frame type"),
        card("OBJECT", Str(spec.target.object.clone()), "target name"),
    ];
    if let Some(id) = spec.target.norad_id {
        cards.push(card("NORAD_ID", Int(id), "NORAD catalogue number"));
    }
    cards.extend([
        card("TELESCOP", Str(spec.site.telescope.clone()), "telescope"),
        card("INSTRUME", Str(spec.site.instrument.clone()), "camera"),
        card("SITELAT", Float(spec.site.lat_deg), "[deg] site geodetic latitude"),
        card("SITELONG", Float(spec.site.lon_deg), "[deg] site longitude, east positive"),
        card("SITEELEV", Float(spec.site.elev_m), "[m] site elevation"),
    ]);
    if let Some(orbit) = &spec.orbit {
        let [x, y, z] =
            crate::ephemeris::geodetic_to_ecef_m(spec.site.lat_deg, spec.site.lon_deg, spec.site.elev_m).to_array();
        cards.extend([
            card("OBSGEO-X", Float(x), "[m] site, Earth-fixed (ITRS) X"),
            card("OBSGEO-Y", Float(y), "[m] site, Earth-fixed (ITRS) Y"),
            card("OBSGEO-Z", Float(z), "[m] site, Earth-fixed (ITRS) Z"),
            card("TLE1", Str(orbit.tle[0].clone()), "target two-line elements, line 1"),
            card("TLE2", Str(orbit.tle[1].clone()), "target two-line elements, line 2"),
        ]);
    }
    cards.extend([
        card("GAIN", Float(s.gain_e_per_adu), "[e-/ADU] detector gain"),
        card("RDNOISE", Float(s.read_noise_e), "[e-] read noise"),
        card("SATURATE", Int(s.saturation_adu as i64), "[ADU] saturation level"),
        card("PIXSCALE", Float(pixel_scale_arcsec), "[arcsec/px] plate scale"),
        card("RANGE_KM", Float(g.range_km), "[km] simulator truth: range to target"),
        card("FRAMEIDX", Int(g.frame_idx as i64), "frame index in the pass"),
        card("SIMPRSET", Str(spec.name.clone()), "satd simulate preset"),
        card(
            "SIMSEED",
            i64::try_from(spec.seed).map_or_else(|_| Str(spec.seed.to_string()), Int),
            "satd simulate noise seed",
        ),
    ]);
    cards
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn epoch_is_the_documented_instant() {
        assert_eq!(Some(presets::epoch()), UtcTime::from_civil(2026, 3, 14, 2, 10, 0.0));
        let spec = SimSpec::preset(Preset::Reference, 0);
        assert_eq!(date_obs_string(spec.frame_time(31)), "2026-03-14T02:11:02.000");
    }

    #[test]
    fn date_obs_rounds_to_the_millisecond_with_carry() {
        let t = UtcTime::from_civil(2026, 12, 31, 23, 59, 59.9996).unwrap();
        assert_eq!(date_obs_string(t), "2027-01-01T00:00:00.000");
        let t = UtcTime::from_civil(2026, 3, 14, 2, 10, 1.2344).unwrap();
        assert_eq!(date_obs_string(t), "2026-03-14T02:10:01.234");
    }

    #[test]
    fn validate_names_the_bad_field() {
        for p in Preset::ALL {
            assert!(SimSpec::preset(p, 1).validate().is_ok(), "{p}");
        }
        let mut s = SimSpec::preset(Preset::Tiny, 1);
        s.optics.supersample = 0;
        assert!(s.validate().unwrap_err().to_string().contains("supersample"));
        let mut s = SimSpec::preset(Preset::Tiny, 1);
        s.pass.sweep_end_deg = f64::NAN;
        assert!(s.validate().unwrap_err().to_string().contains("sweep_end_deg"));
        let mut s = SimSpec::preset(Preset::Tiny, 1);
        s.sensor.cosmic_ray_e = [10.0, 1.0];
        assert!(s.validate().unwrap_err().to_string().contains("cosmic_ray_e"));
    }

    #[test]
    fn validate_rejects_unphysical_microfacet_materials_and_drift() {
        let mut s = SimSpec::preset(Preset::Glint, 1);
        assert!(s.validate().is_ok());
        let wing = s.scene.parts.iter().position(|p| p.name == "wing").unwrap();
        s.scene.parts[wing].front.microfacet = Some(Microfacet { alpha: 0.0, f0: 0.9 });
        assert!(s.validate().unwrap_err().to_string().contains("part 'wing' front"));
        let mut s = SimSpec::preset(Preset::Glint, 1);
        s.scene.parts[wing].front.albedo = 1.5;
        assert!(s.validate().unwrap_err().to_string().contains("microfacet"));
        let mut s = SimSpec::preset(Preset::Glint, 1);
        s.pass.drift.walk_damping = 1.5;
        assert!(s.validate().unwrap_err().to_string().contains("walk_damping"));
        s.pass.drift.walk_damping = 0.1;
        s.pass.drift.walk_max_px = Some(-1.0);
        assert!(s.validate().unwrap_err().to_string().contains("walk_max_px"));
    }

    #[test]
    fn specs_without_the_new_fields_still_read() {
        // A spec written before microfacet lobes and drift scaling existed has neither key, and
        // the reference spec still writes neither.
        let text = serde_json::to_string(&SimSpec::preset(Preset::Reference, 1)).unwrap();
        assert!(!text.contains("microfacet") && !text.contains("walk_damping") && !text.contains("walk_max_px"));
        let back: SimSpec = serde_json::from_str(&text).unwrap();
        assert_eq!(back.pass.drift.walk_max_px, None);
        assert!(back.scene.parts.iter().all(|p| p.front.microfacet.is_none()));
    }

    #[test]
    fn degenerate_specs_do_not_panic() {
        let mut s = SimSpec::preset(Preset::Tiny, 1);
        s.n_frames = 0;
        assert!(simulate(&s).frames.is_empty());
        let mut s = SimSpec::preset(Preset::Tiny, 1);
        s.width = 0;
        s.n_frames = 2;
        let pass = simulate(&s);
        assert!(pass.frames.iter().all(|f| f.adu.is_empty()));
    }
}
