//! The named passes of `satd simulate --preset`: reference, wide, dim, tiny, overhead, glint and
//! glint-wide.
//!
//! The reference pass is the acceptance scene (the defaults' quality targets are measured on it);
//! wide, dim and tiny change one thing each (sweep, flux, size) so a benchmark can attribute a
//! difference to it. `overhead` is the
//! reference satellite, sensor and optics flown on a real orbit ([`OVERHEAD_TLE`]) over the
//! reference site, with the TLE and the site in the headers: the pass the ephemeris start is for.
//! `glint` and `glint-wide` fly another satellite, a dim bus with one polished solar wing that
//! mirrors the sun into the telescope for a few frames, over the reference sweep and over twice
//! it: the brightest pixel changes by two orders of magnitude along the pass, as it does on real
//! satellites and in physically based renders.
//! Every number a preset sets is in the spec and therefore in `truth.json`. This module only
//! builds specs; it casts no rays (the glint presets evaluate their wing's closed-form radiance
//! to set the flux).

use std::fmt;
use std::str::FromStr;

use serde::{Deserialize, Serialize};

use glam::DVec3;

use super::camera::{self, sun_direction};
use super::render;
use super::scene::{Material, SatelliteShape, Scene, WingedCylinderShape};
use super::{
    DriftSpec, LightingSpec, OpticsSpec, OrbitSpec, PassSpec, Projection, SensorSpec, SimError, SimSpec, SiteSpec,
    TargetSpec,
};
use crate::ephemeris::{Attitude, ImageUp};
use crate::time::UtcTime;

/// A named simulated pass.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Preset {
    /// 32 frames of 320×256, 30° aspect sweep, high SNR (peak ~20 000 e-).
    Reference,
    /// The reference pass with a 90° sweep (a lower, closer flyby: the image scale changes ~30%)
    /// and the sun higher, so the phase stays between 40° and 57°.
    Wide,
    /// The reference geometry with 15× fewer object electrons (shorter exposure, fainter target)
    /// over a bright twilight sky: peak SNR ≈ 20.
    Dim,
    /// 8 frames of 32×32 for unit tests.
    Tiny,
    /// 32 frames of 320×256 of a sun-synchronous LEO satellite passing 78° high over the site at
    /// evening twilight: the nadir-pointing body turns 109° in front of the telescope over 248 s,
    /// the range goes 1068 → 566 → 1078 km, the phase 67° → 63° → 91°, and the alt-az image rolls
    /// through 190°. TLE and site in the headers; no flyby sweep.
    Overhead,
    /// 32 frames of 256×256 over the reference's 30° sweep of a different satellite: a dim
    /// cylindrical bus and one polished solar wing (GGX rough conductor, α = 0.05) that mirrors
    /// the sun into the telescope past mid-pass (frames 18–19), so the brightest noise-free
    /// object pixel goes from 304 e- (frame 0) to 25 000 e- (82×); the bus stays darker than the
    /// wing in every frame. The mount drifts in a damped random walk of up to ±30 px. The
    /// reference sensor, with the flux set so that the glint peaks at 25 000 e-.
    Glint,
    /// The glint pass over a 60° sweep (−20° to 40°): a longer run-up to the glint (peak at
    /// frame 17) and a longer fall after it; brightest object pixel 53 → 25 000 e- (471×).
    #[serde(rename = "glint-wide")]
    GlintWide,
}

impl Preset {
    pub const ALL: [Preset; 7] = [
        Preset::Reference,
        Preset::Wide,
        Preset::Dim,
        Preset::Tiny,
        Preset::Overhead,
        Preset::Glint,
        Preset::GlintWide,
    ];

    pub fn name(self) -> &'static str {
        match self {
            Preset::Reference => "reference",
            Preset::Wide => "wide",
            Preset::Dim => "dim",
            Preset::Tiny => "tiny",
            Preset::Overhead => "overhead",
            Preset::Glint => "glint",
            Preset::GlintWide => "glint-wide",
        }
    }
}

impl fmt::Display for Preset {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for Preset {
    type Err = SimError;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Preset::ALL
            .into_iter()
            .find(|p| p.name().eq_ignore_ascii_case(s.trim()))
            .ok_or_else(|| SimError::UnknownPreset(s.to_string()))
    }
}

/// The fixed start of every preset pass (DATE-OBS of frame 0).
pub fn epoch() -> UtcTime {
    // 2026-03-14T02:10:00Z: a fixed, valid civil time.
    UtcTime::from_unix_us(1_773_454_200_000_000)
}

/// The seed of everything that is truth rather than noise (drift, seeing, hot-pixel layout),
/// fixed per preset so that changing `--seed` changes only the noise.
const SCENE_SEED: u64 = 0x5A7D_0001;

/// The spec of a preset pass with noise seed `seed`.
pub fn spec(preset: Preset, seed: u64) -> SimSpec {
    let mut s = reference_spec(seed);
    match preset {
        Preset::Glint | Preset::GlintWide => return glint_spec(preset, seed),
        Preset::Reference => {}
        Preset::Wide => {
            s.name = "wide".into();
            s.pass.sweep_start_deg = -40.0;
            s.pass.sweep_end_deg = 50.0;
            // Sun high above the sweep plane at mid-pass: the phase goes 57° → 40° → 57°, so the
            // wide pass tests pose coverage rather than a crescent-lit end.
            s.pass.sun_azimuth_deg = 7.0;
            s.pass.sun_elevation_deg = 40.0;
        }
        Preset::Dim => {
            s.name = "dim".into();
            // A fainter target at twilight: a 2.5× shorter exposure of a 6× fainter target
            // (15× fewer object electrons) over a bright sky (3000 e-/px per frame), which puts
            // the brightest object pixels at SNR ≈ 20 and the median ones near 5.
            s.sensor.exposure_s = 0.02;
            s.sensor.flux_e_per_s = REFERENCE_FLUX_E_PER_S / 6.0;
            s.sensor.sky_e_per_s = 150_000.0;
        }
        Preset::Tiny => {
            s.name = "tiny".into();
            s.n_frames = 8;
            s.width = 32;
            s.height = 32;
            s.optics.pixels_per_metre = 0.4 * 32.0 / SatelliteShape::default().span();
            s.optics.supersample = 3;
            s.optics.psf_fwhm_px = 1.5;
            s.pass.drift = DriftSpec::linear_and_walk([2.0, -1.0], 0.02);
            s.sensor.n_hot_pixels = 2;
            s.sensor.cosmic_rays_per_frame = 0.5;
        }
        Preset::Overhead => {
            s.name = "overhead".into();
            s.start_time = overhead_epoch();
            s.cadence_s = 8.0;
            s.orbit = Some(OrbitSpec {
                tle: OVERHEAD_TLE.map(str::to_string),
                attitude: Attitude::Nadir,
                image_up: ImageUp::Zenith,
            });
            // The image scale refers to the closest approach, as in the flyby presets: the 5.2 m
            // span covers 40% of the frame width there and 21% at the ends of the pass.
            if let Some(views) = s.orbit.as_ref().and_then(|o| camera::orbit_views(&s, o).ok()) {
                s.pass.range_min_km = views.iter().map(|v| v.range_km).fold(f64::INFINITY, f64::min);
            }
        }
    }
    let sun_mid = match &s.orbit {
        Some(o) => camera::orbit_views(&s, o)
            .ok()
            .and_then(|v| v.get(v.len() / 2).map(|g| DVec3::from_array(g.sun_dir_body)))
            .unwrap_or(DVec3::Z),
        None => sun_direction(&s.pass, 0.5),
    };
    s.scene = Scene::satellite(&sun_tracking_shape(sun_mid));
    s
}

/// Where the glint falls: the sweep angle at which the wing faces the bisector of the sun and
/// the telescope. Past mid-pass and off the frames (between frames 18 and 19 of the 30° pass,
/// just before frame 17 of the 60° one), so the pass has no mirror symmetry and no frame sits
/// exactly on the peak.
const GLINT_SWEEP_DEG: f64 = 7.8;
const GLINT_WIDE_SWEEP_DEG: f64 = 13.0;

/// The brightest noise-free object pixel of a glint pass, electrons above sky: the glint's peak.
const GLINT_PEAK_E: f64 = 25_000.0;

/// The glint passes: the reference pass's site, sun, sensor and sweep law, a 256×256 frame, the
/// winged cylinder with its wing turned to mirror the sun at [`GLINT_SWEEP_DEG`], and the flux
/// set from the wing's closed-form radiance so the glint peaks at [`GLINT_PEAK_E`].
fn glint_spec(preset: Preset, seed: u64) -> SimSpec {
    let mut s = reference_spec(seed);
    s.name = preset.name().into();
    s.target = TargetSpec { object: "SATD-SIM-2".into(), norad_id: Some(99002) };
    s.width = 256;
    s.height = 256;
    let glint_deg = if preset == Preset::GlintWide {
        s.pass.sweep_start_deg = -20.0;
        s.pass.sweep_end_deg = 40.0;
        s.pass.closest_approach_deg = 10.0;
        GLINT_WIDE_SWEEP_DEG
    } else {
        GLINT_SWEEP_DEG
    };
    // A guided mount's error: a damped random walk that wanders to ±30 px and back, no trend.
    s.pass.drift = DriftSpec { linear_px: [0.0, 0.0], walk_px: 1.0, walk_damping: 0.15, walk_max_px: Some(30.0) };

    // The wing faces the bisector of the sun and the telescope at the glint's sweep angle: the
    // mirror direction of the sun is the line of sight there.
    let to_eye = -camera::flyby_view_dir(&s.pass, glint_deg);
    let sun = sun_direction(&s.pass, camera::flyby_fraction_at(&s.pass, glint_deg));
    let wing_normal = (sun + to_eye).try_normalize().unwrap_or(to_eye);
    let shape = WingedCylinderShape { wing_normal: wing_normal.to_array(), ..WingedCylinderShape::default() };
    // The object spans 45% of the frame at closest approach, leaving room for the ±30 px drift.
    s.optics.pixels_per_metre = 0.45 * s.width as f64 / shape.span();
    s.scene = Scene::winged_cylinder(&shape);

    // The flat wing has one radiance per frame, which the blur leaves unchanged inside it: its
    // brightest frame sets the flux.
    let peak_radiance = camera::pass_geometry(&s)
        .iter()
        .map(|g| render::sunlit_radiance(&Material::GLINT_CELL, wing_normal, -g.view_dir, g.sun_dir, &s.lighting))
        .fold(0.0, f64::max);
    if peak_radiance > 0.0 {
        s.sensor.flux_e_per_s = GLINT_PEAK_E / (s.sensor.exposure_s * peak_radiance);
    }
    s
}

/// The orbit of the `overhead` preset: a sun-synchronous (97.6°, 560 km, near-circular) LEO
/// satellite whose evening pass over the reference site (Haleakalā) on 2026-03-14 culminates at
/// 78° elevation at 05:20:03 UTC, sunlit while the site is in nautical twilight (sun 11° below
/// the horizon). Made for this preset (NORAD id 99001 is the simulator's, not a real object's)
/// with python-sgp4's `sgp4init` + `export_tle` from elements chosen to put the culmination over
/// the site; the epoch is 18 minutes before the first frame, as fresh as an operator's TLE.
pub const OVERHEAD_TLE: [&str; 2] = [
    "1 99001U 26001A   26073.20833333  .00000000  00000-0  20000-4 0    00",
    "2 99001  97.6000  99.4809 0007000   0.0000 305.7885 15.02237003    08",
];

/// DATE-OBS of the first `overhead` frame: 2026-03-14T05:18:00Z, the satellite 27° high in the
/// south; the last frame (248 s later) sees it 27° high in the north.
pub fn overhead_epoch() -> UtcTime {
    UtcTime::from_unix_us(1_773_465_480_000_000)
}

/// The default satellite with its wings turned about their axis to face the sun (unit vector
/// `sun`, body frame) at mid-pass, as a sun-tracking array would.
fn sun_tracking_shape(sun: DVec3) -> SatelliteShape {
    SatelliteShape { wing_tilt_deg: sun.z.atan2(-sun.y).to_degrees(), ..SatelliteShape::default() }
}

/// Electrons per pixel per second for unit radiance in the reference pass: sets the brightest
/// bus pixels near 20 000 e- in a 0.05 s exposure.
const REFERENCE_FLUX_E_PER_S: f64 = 1.6e6;

fn reference_spec(seed: u64) -> SimSpec {
    let shape = SatelliteShape::default();
    let (width, height) = (320, 256);
    SimSpec {
        name: "reference".into(),
        seed,
        scene_seed: SCENE_SEED,
        n_frames: 32,
        width,
        height,
        start_time: epoch(),
        cadence_s: 2.0,
        heldout_every: 8,
        heldout_offset: 4,
        target: TargetSpec { object: "SATD-SIM-1".into(), norad_id: Some(99001) },
        site: SiteSpec {
            // Haleakalā, where the AMOS telescopes of the paper's real passes stand.
            lat_deg: 20.7083,
            lon_deg: -156.2571,
            elev_m: 3058.0,
            telescope: "SATD-SIM 3.6m AO".into(),
            instrument: "SATD-SIM sCMOS".into(),
        },
        // Replaced by the sun-tracking satellite once the pass is final.
        scene: Scene::default(),
        pass: PassSpec {
            // The telescope looks along +y and down onto the top face.
            view_dir_ref: [0.0, 1.0, -0.4],
            sweep_axis: [0.1, 0.35, 1.0],
            // Deliberately not symmetric about the face-on view, so no frame pair is a mirror image.
            sweep_start_deg: -10.0,
            sweep_end_deg: 20.0,
            closest_approach_deg: 5.0,
            range_min_km: 800.0,
            roll_start_deg: -2.0,
            roll_end_deg: 2.5,
            // Upper left in the image; the phase grows from 40° to 70° as the view swings away.
            sun_azimuth_deg: -45.0,
            sun_elevation_deg: 20.0,
            // A nadir-pointing satellite turns about 4° in a minute.
            sun_rotation_deg: -4.0,
            drift: DriftSpec::linear_and_walk([28.0, -16.0], 0.12),
        },
        orbit: None,
        optics: OpticsSpec {
            projection: Projection::Orthographic,
            // The 5.2 m span covers 40% of the frame width at closest approach.
            pixels_per_metre: 0.4 * width as f64 / shape.span(),
            supersample: 4,
            psf_fwhm_px: 2.5,
            psf_fwhm_jitter: 0.08,
        },
        lighting: LightingSpec { sun_irradiance: 1.0, earthshine_irradiance: 0.02, shadows: true },
        sensor: SensorSpec {
            exposure_s: 0.05,
            flux_e_per_s: REFERENCE_FLUX_E_PER_S,
            sky_e_per_s: 4000.0,
            read_noise_e: 7.0,
            gain_e_per_adu: 1.5,
            bias_adu: 1000.0,
            saturation_adu: 65535,
            n_hot_pixels: 40,
            hot_dark_e_per_s: [2.0e4, 5.0e5],
            cosmic_rays_per_frame: 4.0,
            cosmic_ray_e: [800.0, 6000.0],
        },
    }
}
