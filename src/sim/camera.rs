//! The pass geometry: where the telescope looks from, where the sun is, how the image rolls and
//! drifts, frame by frame, all in the satellite's body frame.
//!
//! The pass is a straight-line flyby at constant speed past an attitude-fixed satellite: the line
//! of sight turns about a fixed body axis by `θ(t) = θ_ca + atan(τ(t))` with `τ` linear in time
//! (so the angular rate peaks at closest approach, as on a real pass) and the range is
//! `range_min·sqrt(1 + τ²)`, which shrinks the image scale away from closest approach. The sun is
//! fixed in inertial space and turns in the body frame only with the satellite's attitude, so the
//! phase angle changes because the line of sight sweeps past it, as on a real pass. An alt-az
//! mount's field rotation rolls the camera about the line of sight; the tracking error moves the
//! object in the frame as a linear drift plus a smooth random walk. Everything here is a pure
//! function of the spec and its `scene_seed`; this module casts no rays and adds no noise.
//!
//! Conventions (also written into `truth.json`): camera axes x right, y down the image rows, z
//! along the line of sight away from the telescope. Pixel (col, row) covers `[col, col+1) ×
//! [row, row+1)`, so its centre is at `(col + 0.5, row + 0.5)`. A body point `p` projects
//! orthographically to `center_px + pixels_per_metre · (x_cam, y_cam)` with
//! `p_cam = R_body_to_camera · p`.
//!
//! An orbit pass ([`SimSpec::orbit`]) replaces the flyby's line of sight, sun, roll and range by
//! those [`crate::ephemeris`] computes for the TLE and the site at each frame's DATE-OBS, with the
//! same drift and seeing; so a camera started from the ephemeris of the written headers starts
//! at the truth.

use glam::{DMat3, DVec2, DVec3};

use super::rng::{tag, Rng};
use super::{OrbitSpec, PassSpec, Projection, SimSpec};
use crate::ephemeris::{self, EphemerisError, ViewGeometry};
use crate::time::UtcTime;

/// Camera pose, lighting and image placement of one frame.
#[derive(Clone, Debug, PartialEq)]
pub struct FrameGeometry {
    pub frame_idx: usize,
    pub time: UtcTime,
    /// Camera x, y, z axes in body coordinates (the rows of the body→camera rotation).
    pub axes: [DVec3; 3],
    /// Unit line of sight, telescope → satellite, in the body frame (= `axes[2]`).
    pub view_dir: DVec3,
    /// Unit vector from the satellite toward the sun, body frame.
    pub sun_dir: DVec3,
    pub phase_angle_deg: f64,
    /// Sweep angle of the line of sight about the sweep axis, from the spec's reference direction.
    pub aspect_angle_deg: f64,
    /// Field rotation: the camera x axis turned toward its y axis by this angle, about z.
    pub roll_deg: f64,
    pub range_km: f64,
    /// Image scale at the body origin.
    pub pixels_per_metre: f64,
    /// Where the body origin lands in the image (pixel centres at integer + 0.5).
    pub center_px: DVec2,
    pub psf_fwhm_px: f64,
    /// Pinhole only: distance from the camera centre to the body origin, metres.
    pub camera_distance_m: Option<f64>,
}

impl FrameGeometry {
    /// Body→camera rotation, row-major (`p_cam[i] = Σ_j R[i][j]·p_body[j]`).
    pub fn rotation_body_to_camera(&self) -> [[f64; 3]; 3] {
        self.axes.map(|a| a.to_array())
    }

    /// The same as a glam matrix (glam is column-major: its columns are our rows' transposes).
    pub fn rotation_matrix(&self) -> DMat3 {
        DMat3::from_cols(self.axes[0], self.axes[1], self.axes[2]).transpose()
    }

    pub fn to_camera(&self, p_body: DVec3) -> DVec3 {
        DVec3::new(self.axes[0].dot(p_body), self.axes[1].dot(p_body), self.axes[2].dot(p_body))
    }

    /// Pixel coordinates (x = column, y = row, centres at +0.5) of a body point; `None` behind a
    /// pinhole camera.
    pub fn project(&self, p_body: DVec3) -> Option<DVec2> {
        let c = self.to_camera(p_body);
        match self.camera_distance_m {
            None => Some(self.center_px + DVec2::new(c.x, c.y) * self.pixels_per_metre),
            Some(dist) => {
                let z = c.z + dist;
                (z > 0.0).then(|| self.center_px + DVec2::new(c.x, c.y) * (self.pixels_per_metre * dist / z))
            }
        }
    }

    /// The ray through image point `(px, py)`: origin (in front of everything within `near`
    /// metres of the body origin, for orthographic) and unit direction, body frame.
    pub fn ray(&self, px: f64, py: f64, near: f64) -> (DVec3, DVec3) {
        let xn = (px - self.center_px.x) / self.pixels_per_metre;
        let yn = (py - self.center_px.y) / self.pixels_per_metre;
        match self.camera_distance_m {
            None => (self.axes[0] * xn + self.axes[1] * yn - self.axes[2] * near, self.axes[2]),
            Some(dist) => {
                // Image scale is pixels_per_metre at the body origin, so the focal length in
                // pixels is pixels_per_metre · distance.
                let dir = (self.axes[0] * (xn / dist) + self.axes[1] * (yn / dist) + self.axes[2]).normalize();
                (-self.axes[2] * dist, dir)
            }
        }
    }
}

fn unit(a: [f64; 3], fallback: DVec3) -> DVec3 {
    DVec3::from_array(a).try_normalize().unwrap_or(fallback)
}

/// The geometry of every frame of the pass: the orbit's when the spec has one (and it computes:
/// [`SimSpec::validate`] reports one that does not), else the straight-line flyby.
pub fn pass_geometry(spec: &SimSpec) -> Vec<FrameGeometry> {
    if let Some(orbit) = &spec.orbit {
        if let Ok(views) = orbit_views(spec, orbit) {
            return orbit_geometry(spec, &views);
        }
    }
    flyby_geometry(spec)
}

/// The ephemeris of every frame of an orbit pass, at DATE-OBS as written (to the millisecond), so
/// the truth is what a reader of the headers computes.
pub fn orbit_views(spec: &SimSpec, orbit: &OrbitSpec) -> Result<Vec<ViewGeometry>, EphemerisError> {
    let tle = ephemeris::Tle::parse(&orbit.tle[0], &orbit.tle[1])?;
    let site = ephemeris::Observer::from_geodetic(spec.site.lat_deg, spec.site.lon_deg, spec.site.elev_m)?;
    let times: Vec<UtcTime> = (0..spec.n_frames).map(|k| written_time(spec.frame_time(k))).collect();
    ephemeris::view_geometry(&ephemeris::Orbit::new(&tle)?, &site, &times, &orbit.ephemeris_config())
}

/// DATE-OBS as the header carries it: rounded to the millisecond.
fn written_time(t: UtcTime) -> UtcTime {
    UtcTime::from_unix_us((t.unix_us() as f64 / 1000.0).round() as i64 * 1000)
}

fn orbit_geometry(spec: &SimSpec, views: &[ViewGeometry]) -> Vec<FrameGeometry> {
    let center_drift = drift_track(spec);
    let fwhm = seeing_track(spec);
    views
        .iter()
        .enumerate()
        .map(|(k, v)| {
            let axes = v.rotation_body_to_camera.map(DVec3::from_array);
            let scale = spec.pass.range_min_km / v.range_km;
            FrameGeometry {
                frame_idx: k,
                time: spec.frame_time(k),
                axes,
                view_dir: axes[2],
                sun_dir: DVec3::from_array(v.sun_dir_body),
                phase_angle_deg: v.phase_angle_deg,
                aspect_angle_deg: v.aspect_angle_deg,
                roll_deg: v.parallactic_angle_deg,
                range_km: v.range_km,
                pixels_per_metre: spec.optics.pixels_per_metre * scale,
                center_px: DVec2::new(0.5 * spec.width as f64, 0.5 * spec.height as f64) + center_drift[k],
                psf_fwhm_px: fwhm[k],
                camera_distance_m: match spec.optics.projection {
                    Projection::Orthographic => None,
                    Projection::Pinhole { distance_m } => Some(distance_m / scale),
                },
            }
        })
        .collect()
}

fn flyby_geometry(spec: &SimSpec) -> Vec<FrameGeometry> {
    let n = spec.n_frames;
    let p = &spec.pass;
    let (v0, axis) = sweep_frame(p);

    let (th0, th1, th_ca) =
        (p.sweep_start_deg.to_radians(), p.sweep_end_deg.to_radians(), p.closest_approach_deg.to_radians());
    let (tau0, tau1) = ((th0 - th_ca).tan(), (th1 - th_ca).tan());
    let center_drift = drift_track(spec);
    let fwhm = seeing_track(spec);

    (0..n)
        .map(|k| {
            let s = if n > 1 { k as f64 / (n - 1) as f64 } else { 0.5 };
            let tau = tau0 + s * (tau1 - tau0);
            let theta = th_ca + tau.atan();
            let range_km = p.range_min_km * (1.0 + tau * tau).sqrt();
            let scale = p.range_min_km / range_km;

            let rot = DMat3::from_axis_angle(axis, theta);
            let z = rot * v0;
            // Unrolled camera: image up (−y) along the sweep axis, which stays perpendicular to z.
            let y0 = -axis;
            let x0 = y0.cross(z);
            let roll = lerp(p.roll_start_deg, p.roll_end_deg, s).to_radians();
            let (sr, cr) = roll.sin_cos();
            let x = x0 * cr + y0 * sr;
            let y = y0 * cr - x0 * sr;

            let sun = sun_direction(p, s);

            let camera_distance_m = match spec.optics.projection {
                Projection::Orthographic => None,
                Projection::Pinhole { distance_m } => Some(distance_m / scale),
            };
            FrameGeometry {
                frame_idx: k,
                time: spec.frame_time(k),
                axes: [x, y, z],
                view_dir: z,
                sun_dir: sun,
                phase_angle_deg: sun.dot(-z).clamp(-1.0, 1.0).acos().to_degrees(),
                aspect_angle_deg: theta.to_degrees(),
                roll_deg: roll.to_degrees(),
                range_km,
                pixels_per_metre: spec.optics.pixels_per_metre * scale,
                center_px: DVec2::new(0.5 * spec.width as f64, 0.5 * spec.height as f64) + center_drift[k],
                psf_fwhm_px: fwhm[k],
                camera_distance_m,
            }
        })
        .collect()
}

/// The reference line of sight and the sweep axis, made perpendicular to it so that the angle
/// between two frames' lines of sight is exactly the difference of their sweep angles.
pub fn sweep_frame(p: &PassSpec) -> (DVec3, DVec3) {
    let v0 = unit(p.view_dir_ref, DVec3::Y);
    let raw_axis = unit(p.sweep_axis, DVec3::Z);
    let axis = (raw_axis - v0 * v0.dot(raw_axis)).try_normalize().unwrap_or_else(|| v0.any_orthonormal_vector());
    (v0, axis)
}

/// The flyby's line of sight (telescope → satellite, body frame) at sweep angle `theta_deg`.
pub fn flyby_view_dir(p: &PassSpec, theta_deg: f64) -> DVec3 {
    let (v0, axis) = sweep_frame(p);
    DMat3::from_axis_angle(axis, theta_deg.to_radians()) * v0
}

/// The pass fraction (0 = first frame, 1 = last) at which the flyby's line of sight reaches sweep
/// angle `theta_deg`: the inverse of the sweep law, outside 0..1 for an angle the pass misses.
pub fn flyby_fraction_at(p: &PassSpec, theta_deg: f64) -> f64 {
    let ca = p.closest_approach_deg.to_radians();
    let tau = |deg: f64| (deg.to_radians() - ca).tan();
    let (tau0, tau1) = (tau(p.sweep_start_deg), tau(p.sweep_end_deg));
    if tau1 == tau0 {
        return 0.5;
    }
    (tau(theta_deg) - tau0) / (tau1 - tau0)
}

/// Unit vector toward the sun in the body frame at pass fraction `s` (0 = first frame, 1 = last):
/// azimuth/elevation about the sweep axis from the reference direction back to the telescope,
/// turned by the attitude's own rotation. Field rotation turns the camera, not the sky, so it
/// does not enter.
pub fn sun_direction(p: &PassSpec, s: f64) -> DVec3 {
    let (v0, axis) = sweep_frame(p);
    let az = (p.sun_azimuth_deg + s * p.sun_rotation_deg).to_radians();
    let el = p.sun_elevation_deg.to_radians();
    (DMat3::from_axis_angle(axis, az) * (-v0 * el.cos() + axis * el.sin())).normalize()
}

fn lerp(a: f64, b: f64, s: f64) -> f64 {
    a + (b - a) * s
}

/// Tracking error: a linear drift across the pass plus a random walk on the velocity (smooth in
/// position; optionally damped, and optionally scaled to a set largest excursion), with its mean
/// removed so the object stays about the frame centre.
fn drift_track(spec: &SimSpec) -> Vec<DVec2> {
    let n = spec.n_frames;
    let d = &spec.pass.drift;
    let mut rng = Rng::stream(spec.scene_seed, &[tag::DRIFT]);
    let (mut vel, mut pos) = (DVec2::ZERO, DVec2::ZERO);
    let mut walk = Vec::with_capacity(n);
    for _ in 0..n {
        walk.push(pos);
        if d.walk_damping > 0.0 {
            vel *= 1.0 - d.walk_damping;
        }
        vel += DVec2::new(rng.normal(), rng.normal()) * d.walk_px;
        pos += vel;
    }
    let mean = if n > 0 { walk.iter().sum::<DVec2>() / n as f64 } else { DVec2::ZERO };
    // Scaling to a set excursion keeps the walk's shape but fixes how far the object wanders,
    // whatever the seed draws.
    let scale = match d.walk_max_px {
        Some(max_px) => {
            let largest = walk.iter().map(|w| (*w - mean).abs().max_element()).fold(0.0, f64::max);
            if largest > 0.0 {
                max_px / largest
            } else {
                0.0
            }
        }
        None => 1.0,
    };
    let linear = DVec2::from_array(d.linear_px);
    walk.iter()
        .enumerate()
        .map(|(k, w)| {
            let s = if n > 1 { k as f64 / (n - 1) as f64 - 0.5 } else { 0.0 };
            let wander = *w - mean;
            linear * s + if d.walk_max_px.is_some() { wander * scale } else { wander }
        })
        .collect()
}

/// Seeing FWHM per frame: the nominal value times exp of an AR(1) process (correlation 0.7 from
/// frame to frame), so it wanders by about `psf_fwhm_jitter` (relative, rms).
fn seeing_track(spec: &SimSpec) -> Vec<f64> {
    let o = &spec.optics;
    let mut rng = Rng::stream(spec.scene_seed, &[tag::SEEING]);
    let rho: f64 = 0.7;
    let mut x = rng.normal();
    (0..spec.n_frames)
        .map(|k| {
            if k > 0 {
                x = rho * x + (1.0 - rho * rho).sqrt() * rng.normal();
            }
            (o.psf_fwhm_px * (o.psf_fwhm_jitter * x).exp()).max(0.0)
        })
        .collect()
}
