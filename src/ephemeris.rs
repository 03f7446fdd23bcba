//! Pass geometry from an orbit: where the telescope and the sun are, seen from the satellite's
//! body, frame by frame, so that wide passes can start their cameras from physics instead of from
//! identity.
//!
//! The chain: a TLE (two lines from the FITS header, or a TLE/3LE catalog text looked up by NORAD
//! id) → SGP4 (the `sgp4` crate, WGS84 constants) → the satellite's position and velocity in TEME
//! at each frame's UTC time → the site (OBSGEO-X/Y/Z, else SITELAT/SITELONG/SITEELEV on WGS84)
//! turned from Earth-fixed into TEME by the Greenwich mean sidereal time (IAU 1982) → the sun from
//! the Astronomical Almanac's low-precision formula → both directions in the body frame of an
//! attitude model (nadir-pointing orbital frame, or inertially fixed) → an orthographic camera
//! rotation per frame (image up toward the zenith for an alt-az mount, or toward the celestial
//! pole for an equatorial one), the aspect and phase angles and the range.
//!
//! Precision, and why it is enough: starting rotations need to be within a few degrees for the
//! optimiser to refine them; this chain is good to a few hundredths of a degree. TEME → Earth-fixed
//! by the GMST rotation alone ignores UT1 − UTC (below 0.9 s: at most ~0.4 km of site position,
//! < 0.05° of line of sight at 500 km) and polar motion (~10 m). The sun formula is good to 0.01°
//! between 1950 and 2050, and is applied in TEME although it gives the equator and equinox of
//! date (the difference is nutation, < 20″). Light time (~2 ms, 15 m of orbit) and aberration are
//! ignored. SGP4 itself is good to about a kilometre near the TLE epoch and degrades by a few
//! kilometres per day, which is why [`EphemerisConfig::max_tle_age_days`] exists.
//!
//! Deliberately not here: reading files (the caller passes catalog text), choosing the TLE of a
//! pass from a network source, refraction (the camera looks along the geometric line of sight),
//! and mirrored optics (the camera is right-handed: x right, y down, z away from the telescope).
//! Pure functions of their arguments; no IO, no clock.

use glam::{DMat3, DQuat, DVec3};
use serde::{Deserialize, Serialize};

use crate::frame::{FrameMeta, Site};
use crate::time::UtcTime;

/// WGS84 equatorial radius, km.
pub const WGS84_A_KM: f64 = 6378.137;
/// WGS84 flattening.
pub const WGS84_F: f64 = 1.0 / 298.257_223_563;
/// The astronomical unit, km (IAU 2012).
pub const AU_KM: f64 = 149_597_870.7;
/// Unix microseconds of J2000.0 taken on the UTC axis (2000-01-01T12:00:00 UTC). The 64 s between
/// TT and UTC shift the sun by 0.0007° and are ignored (the sun formula's argument is days).
const J2000_UNIX_US: i64 = 946_728_000_000_000;
const US_PER_DAY: f64 = 86_400e6;

/// Why a pass's geometry could not be computed.
#[derive(Debug, thiserror::Error)]
pub enum EphemerisError {
    #[error("TLE unusable: {0}")]
    Tle(String),
    #[error("no TLE for NORAD id {0} in the catalog")]
    NotInCatalog(u64),
    #[error("no TLE: neither TLE1/TLE2 in the headers nor a catalog entry for the target")]
    NoTle,
    #[error("{path}: no observation time, so no ephemeris")]
    NoTime { path: String },
    #[error("no observing site: neither OBSGEO-X/Y/Z nor SITELAT/SITELONG in the headers")]
    NoSite,
    #[error("unusable site: {0}")]
    BadSite(String),
    #[error("the frames carry different TLEs ({first} and {other}): one pass, one orbit")]
    MixedTle { first: String, other: String },
    #[error(
        "TLE epoch {epoch} is {age_days:.1} days from frame time {time} (limit {limit_days} days): SGP4 too far off"
    )]
    StaleTle { epoch: String, time: String, age_days: f64, limit_days: f64 },
    #[error("SGP4 failed at {time}: {reason}")]
    Propagation { time: String, reason: String },
}

impl EphemerisError {
    /// A stable snake_case name of the variant, for scripts that read `satd inspect --json`
    /// (the message may be reworded; these names are kept).
    pub fn kind(&self) -> &'static str {
        match self {
            EphemerisError::Tle(_) => "bad_tle",
            EphemerisError::NotInCatalog(_) => "not_in_catalog",
            EphemerisError::NoTle => "no_tle",
            EphemerisError::NoTime { .. } => "no_time",
            EphemerisError::NoSite => "no_site",
            EphemerisError::BadSite(_) => "bad_site",
            EphemerisError::MixedTle { .. } => "mixed_tle",
            EphemerisError::StaleTle { .. } => "stale_tle",
            EphemerisError::Propagation { .. } => "propagation",
        }
    }
}

/// One parsed two-line element set, with the name line of a 3LE when there was one.
#[derive(Clone, Debug)]
pub struct Tle {
    /// Line 0 of a 3LE (without the `0 ` prefix of Space-Track files), or `None`.
    pub name: Option<String>,
    pub norad_id: u64,
    /// The two lines as given, trailing blanks removed.
    pub lines: [String; 2],
    /// Epoch of the elements, UTC.
    pub epoch: UtcTime,
    elements: sgp4::Elements,
}

impl Tle {
    /// Parses two TLE lines (checksums and column layout checked by the `sgp4` crate).
    pub fn parse(line1: &str, line2: &str) -> Result<Tle, EphemerisError> {
        let (l1, l2) = (line1.trim_end(), line2.trim_end());
        // sgp4 2.4 subtracts b'0' from the checksum byte unchecked, which panics under this
        // crate's overflow checks when that byte is not a digit: check the layout it assumes first.
        for (n, line) in [(1, l1), (2, l2)] {
            if line.len() != 69 || !line.is_ascii() || !line.as_bytes()[68].is_ascii_digit() {
                return Err(EphemerisError::Tle(format!(
                    "line {n} '{line}' is not 69 ASCII characters ending in a checksum digit"
                )));
            }
        }
        let elements = sgp4::Elements::from_tle(None, l1.as_bytes(), l2.as_bytes())
            .map_err(|e| EphemerisError::Tle(format!("{e} (line 1 '{l1}', line 2 '{l2}')")))?;
        let epoch = UtcTime::from_unix_us(elements.datetime.and_utc().timestamp_micros());
        Ok(Tle { name: None, norad_id: elements.norad_id, lines: [l1.to_string(), l2.to_string()], epoch, elements })
    }

    /// Inclination (degrees) and mean motion (revolutions per day), for reports and sanity checks.
    pub fn inclination_deg(&self) -> f64 {
        self.elements.inclination
    }

    pub fn mean_motion_rev_per_day(&self) -> f64 {
        self.elements.mean_motion
    }
}

/// Every element set in a TLE or 3LE catalog text (CelesTrak, Space-Track; both may be mixed): a
/// line starting `1 ` followed by one starting `2 ` is a set, and the line before it, when it is
/// neither, is its name. Blank lines are skipped. A set that does not parse fails the whole text,
/// naming its line number, because a corrupt catalog should be noticed rather than half-used.
pub fn parse_catalog(text: &str) -> Result<Vec<Tle>, EphemerisError> {
    let lines: Vec<&str> = text.lines().map(str::trim_end).collect();
    let mut out = Vec::new();
    let mut i = 0;
    while i < lines.len() {
        let line = lines[i];
        if line.starts_with("1 ") && lines.get(i + 1).is_some_and(|l| l.starts_with("2 ")) {
            let mut tle = Tle::parse(line, lines[i + 1])
                .map_err(|e| EphemerisError::Tle(format!("catalog line {}: {e}", i + 1)))?;
            let name_line = i
                .checked_sub(1)
                .map(|j| lines[j].trim())
                .filter(|l| !l.is_empty() && !l.starts_with("1 ") && !l.starts_with("2 "));
            tle.name = name_line.map(|l| l.strip_prefix("0 ").unwrap_or(l).trim().to_string());
            out.push(tle);
            i += 2;
        } else {
            i += 1;
        }
    }
    Ok(out)
}

/// The element set of `norad_id` in a catalog text; the one with the latest epoch when the text
/// holds several (catalog histories do).
pub fn find_in_catalog(text: &str, norad_id: u64) -> Result<Tle, EphemerisError> {
    parse_catalog(text)?
        .into_iter()
        .filter(|t| t.norad_id == norad_id)
        .max_by_key(|t| t.epoch)
        .ok_or(EphemerisError::NotInCatalog(norad_id))
}

/// A satellite's position and velocity, km and km/s.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct StateVector {
    pub position_km: DVec3,
    pub velocity_km_s: DVec3,
}

/// An initialised SGP4 propagator for one element set.
pub struct Orbit {
    tle: Tle,
    constants: sgp4::Constants,
}

impl Orbit {
    pub fn new(tle: &Tle) -> Result<Orbit, EphemerisError> {
        let constants = sgp4::Constants::from_elements(&tle.elements)
            .map_err(|e| EphemerisError::Tle(format!("elements out of SGP4's range: {e}")))?;
        Ok(Orbit { tle: tle.clone(), constants })
    }

    pub fn tle(&self) -> &Tle {
        &self.tle
    }

    /// Position and velocity in TEME (true equator, mean equinox of date) at UTC time `t`.
    pub fn teme_state(&self, t: UtcTime) -> Result<StateVector, EphemerisError> {
        let minutes = (t.unix_us() - self.tle.epoch.unix_us()) as f64 / 60e6;
        let p = self
            .constants
            .propagate(sgp4::MinutesSinceEpoch(minutes))
            .map_err(|e| EphemerisError::Propagation { time: t.to_iso(), reason: e.to_string() })?;
        Ok(StateVector { position_km: DVec3::from_array(p.position), velocity_km_s: DVec3::from_array(p.velocity) })
    }
}

/// Days since J2000.0 (UTC axis), exact to the microsecond before the conversion to f64.
fn days_since_j2000(t: UtcTime) -> f64 {
    (t.unix_us() - J2000_UNIX_US) as f64 / US_PER_DAY
}

/// Greenwich mean sidereal time, radians in [0, 2π), IAU 1982 (the angle TEME is defined against),
/// with UT1 taken as UTC.
pub fn gmst_rad(t: UtcTime) -> f64 {
    let d = days_since_j2000(t);
    let c = d / 36_525.0;
    // The dominant term, (876600 h)·c = 86400 s · d, is one turn per day: keep only the day
    // fraction of it, so the sum stays small and keeps its digits.
    let day_frac = d - d.floor();
    let seconds = 67_310.548_41 + 8_640_184.812_866 * c + 0.093_104 * c * c - 6.2e-6 * c * c * c + 86_400.0 * day_frac;
    // 240 time-seconds per degree (86400 s / 360°).
    (seconds / 240.0).to_radians().rem_euclid(std::f64::consts::TAU)
}

/// Earth-fixed (ITRS, polar motion ignored) → TEME at sidereal angle `gmst`.
pub fn ecef_to_teme(v: DVec3, gmst: f64) -> DVec3 {
    DMat3::from_rotation_z(gmst) * v
}

/// TEME → Earth-fixed at sidereal angle `gmst`.
pub fn teme_to_ecef(v: DVec3, gmst: f64) -> DVec3 {
    DMat3::from_rotation_z(-gmst) * v
}

/// Geodetic latitude, longitude (degrees, east positive) and height above the WGS84 ellipsoid
/// (metres) → Earth-fixed position, metres (the closed form).
pub fn geodetic_to_ecef_m(lat_deg: f64, lon_deg: f64, height_m: f64) -> DVec3 {
    let (a, f) = (WGS84_A_KM * 1e3, WGS84_F);
    let e2 = f * (2.0 - f);
    let (sp, cp) = lat_deg.to_radians().sin_cos();
    let (sl, cl) = lon_deg.to_radians().sin_cos();
    let n = a / (1.0 - e2 * sp * sp).sqrt();
    DVec3::new((n + height_m) * cp * cl, (n + height_m) * cp * sl, (n * (1.0 - e2) + height_m) * sp)
}

/// Earth-fixed metres → geodetic (latitude°, longitude°, height m) on WGS84, by fixed-point
/// iteration on the latitude (converges to below a micrometre in a handful of steps for any
/// point outside the Earth's core).
pub fn ecef_to_geodetic(p_m: DVec3) -> (f64, f64, f64) {
    let (a, f) = (WGS84_A_KM * 1e3, WGS84_F);
    let e2 = f * (2.0 - f);
    let lon = p_m.y.atan2(p_m.x);
    let rho = p_m.x.hypot(p_m.y);
    let mut lat = p_m.z.atan2(rho * (1.0 - e2));
    let mut h = 0.0;
    for _ in 0..10 {
        let s = lat.sin();
        let n = a / (1.0 - e2 * s * s).sqrt();
        h = if lat.cos().abs() > 1e-9 { rho / lat.cos() - n } else { p_m.z.abs() - n * (1.0 - e2) };
        lat = p_m.z.atan2(rho * (1.0 - e2 * n / (n + h)));
    }
    (lat.to_degrees(), lon.to_degrees(), h)
}

/// Local zenith (the ellipsoid normal), east and north, Earth-fixed unit vectors.
fn enu_axes(lat_deg: f64, lon_deg: f64) -> (DVec3, DVec3, DVec3) {
    let (sp, cp) = lat_deg.to_radians().sin_cos();
    let (sl, cl) = lon_deg.to_radians().sin_cos();
    let east = DVec3::new(-sl, cl, 0.0);
    let north = DVec3::new(-sp * cl, -sp * sl, cp);
    let up = DVec3::new(cp * cl, cp * sl, sp);
    (east, north, up)
}

/// An observing site on the Earth.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Observer {
    /// Earth-fixed position, metres.
    pub ecef_m: [f64; 3],
    pub lat_deg: f64,
    pub lon_deg: f64,
    pub height_m: f64,
}

impl Observer {
    /// From geodetic coordinates; the height is above the ellipsoid (SITEELEV is often above sea
    /// level: the geoid's 10–100 m are 0.01° of line of sight at 500 km, below this chain's error).
    pub fn from_geodetic(lat_deg: f64, lon_deg: f64, height_m: f64) -> Result<Observer, EphemerisError> {
        if !(lat_deg.is_finite() && lon_deg.is_finite() && height_m.is_finite())
            || lat_deg.abs() > 90.0
            || !(-12_000.0..=100_000.0).contains(&height_m)
        {
            return Err(EphemerisError::BadSite(format!(
                "latitude {lat_deg}°, longitude {lon_deg}°, height {height_m} m is not on the Earth"
            )));
        }
        Ok(Observer { ecef_m: geodetic_to_ecef_m(lat_deg, lon_deg, height_m).to_array(), lat_deg, lon_deg, height_m })
    }

    /// From an Earth-fixed position (OBSGEO-X/Y/Z), metres.
    pub fn from_ecef_m(p: [f64; 3]) -> Result<Observer, EphemerisError> {
        let v = DVec3::from_array(p);
        let r = v.length();
        // Between the Dead Sea shore and a stratospheric balloon.
        if !r.is_finite() || !(6_340_000.0..6_500_000.0).contains(&r) {
            return Err(EphemerisError::BadSite(format!(
                "OBSGEO-X/Y/Z ({}, {}, {}) m is {:.0} km from the Earth's centre, not on its surface",
                p[0],
                p[1],
                p[2],
                r / 1e3
            )));
        }
        let (lat_deg, lon_deg, height_m) = ecef_to_geodetic(v);
        Ok(Observer { ecef_m: p, lat_deg, lon_deg, height_m })
    }

    /// From a header: OBSGEO-X/Y/Z when given (exact, and the FITS standard's choice), else the
    /// geodetic site (a missing elevation is taken as sea level).
    pub fn from_meta(meta: &FrameMeta) -> Result<Observer, EphemerisError> {
        match (meta.obsgeo_m, meta.site) {
            (Some(p), _) => Observer::from_ecef_m(p),
            (None, Some(Site { lat_deg, lon_deg, elev_m })) => {
                Observer::from_geodetic(lat_deg, lon_deg, elev_m.unwrap_or(0.0))
            }
            (None, None) => Err(EphemerisError::NoSite),
        }
    }

    fn ecef_km(&self) -> DVec3 {
        DVec3::from_array(self.ecef_m) / 1e3
    }
}

/// The sun's geocentric position, km, in the equator and equinox of date (used as TEME), by the
/// Astronomical Almanac's low-precision formula (section C, "Sun": 0.01° from 1950 to 2050).
pub fn sun_position_km(t: UtcTime) -> DVec3 {
    let n = days_since_j2000(t);
    let l = (280.460 + 0.985_647_4 * n).rem_euclid(360.0);
    let g = (357.528 + 0.985_600_3 * n).rem_euclid(360.0).to_radians();
    let lambda = (l + 1.915 * g.sin() + 0.020 * (2.0 * g).sin()).to_radians();
    let eps = (23.439 - 0.000_000_4 * n).to_radians();
    let r_au = 1.000_14 - 0.016_71 * g.cos() - 0.000_14 * (2.0 * g).cos();
    DVec3::new(lambda.cos(), eps.cos() * lambda.sin(), eps.sin() * lambda.sin()) * (r_au * AU_KM)
}

/// How the satellite's body axes are held.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Attitude {
    /// Nadir-pointing: body axes = the orbital frame (LVLH): z toward the Earth's centre, y against
    /// the orbit normal (−r × v), x = y × z (along the velocity for a circular orbit). The body turns
    /// once per orbit, about 4° a minute in low orbit.
    #[default]
    Nadir,
    /// Inertially fixed: the body axes stay where the orbital frame was at the pass's middle frame
    /// (so both models agree there and differ by the orbit's turn elsewhere).
    Inertial,
}

/// Which way is image up (−y of the camera): how the camera sits on the mount.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ImageUp {
    /// Toward the zenith (an alt-az mount without field derotator: the image rolls through the pass).
    #[default]
    Zenith,
    /// Toward the celestial pole of date (an equatorial mount).
    CelestialNorth,
}

/// Settings of the ephemeris start.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct EphemerisConfig {
    /// Attitude model of the satellite: "nadir" (orbital frame, default) or "inertial".
    pub attitude: Attitude,
    /// Image orientation of the telescope camera: "zenith" (alt-az, default) or "celestial_north"
    /// (equatorial mount).
    pub image_up: ImageUp,
    /// Largest distance in days between the TLE epoch and a frame: SGP4 drifts by kilometres a
    /// day, so an older TLE is refused rather than trusted.
    pub max_tle_age_days: f64,
}

impl Default for EphemerisConfig {
    fn default() -> Self {
        EphemerisConfig { attitude: Attitude::Nadir, image_up: ImageUp::Zenith, max_tle_age_days: 14.0 }
    }
}

/// When the pipeline starts a pass's cameras from the ephemeris.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum EphemerisStart {
    /// Whenever the frames carry a TLE (or `tle_catalog` holds the target) and a site.
    Auto,
    Off,
    /// A pass without a usable ephemeris fails with the reason.
    Required,
}

/// The `[ephemeris]` section: whether and how training starts from the orbit.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct EphemerisSettings {
    /// "auto" (default), "off" or "required".
    pub start: EphemerisStart,
    /// TLE/3LE catalog file searched by NORAD id when the headers carry no TLE1/TLE2.
    pub tle_catalog: Option<std::path::PathBuf>,
    /// Attitude model of the satellite: "nadir" (orbital frame, default) or "inertial".
    pub attitude: Attitude,
    /// Image orientation of the telescope camera: "zenith" (alt-az, default) or "celestial_north"
    /// (equatorial mount).
    pub image_up: ImageUp,
    /// Largest distance in days between the TLE epoch and a frame (older TLEs are refused).
    pub max_tle_age_days: f64,
}

impl Default for EphemerisSettings {
    fn default() -> Self {
        let g = EphemerisConfig::default();
        EphemerisSettings {
            start: EphemerisStart::Auto,
            tle_catalog: None,
            attitude: g.attitude,
            image_up: g.image_up,
            max_tle_age_days: g.max_tle_age_days,
        }
    }
}

impl EphemerisSettings {
    pub fn geometry(&self) -> EphemerisConfig {
        EphemerisConfig { attitude: self.attitude, image_up: self.image_up, max_tle_age_days: self.max_tle_age_days }
    }
}

/// Geometry of one frame as the ephemeris sees it. Vectors are unit, body frame.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct ViewGeometry {
    pub time: UtcTime,
    /// Body → camera rotation, row-major (`p_cam[i] = Σ_j R[i][j]·p_body[j]`): the convention of
    /// `train::camera::Mat3` and of the simulator's truth. Camera x right, y down the rows, z along
    /// the line of sight away from the telescope.
    pub rotation_body_to_camera: [[f64; 3]; 3],
    /// Telescope → satellite (= row 2 of the rotation).
    pub view_dir_body: [f64; 3],
    /// Satellite → sun.
    pub sun_dir_body: [f64; 3],
    /// Angle between satellite → telescope and body +z (the nadir axis under `nadir`), degrees.
    pub aspect_angle_deg: f64,
    /// Azimuth of satellite → telescope about body +z, from body +x toward +y, degrees.
    pub aspect_azimuth_deg: f64,
    /// Angle at the satellite between the sun and the telescope, degrees (0 = fully lit).
    pub phase_angle_deg: f64,
    pub range_km: f64,
    /// Topocentric elevation and azimuth (from north through east) of the satellite, degrees,
    /// geometric (no refraction).
    pub elevation_deg: f64,
    pub azimuth_deg: f64,
    /// Field rotation: the angle from the celestial north to the zenith in the image, about the
    /// line of sight, degrees (positive from north toward east on the sky; the parallactic
    /// angle). An alt-az image turns by its change over the pass.
    pub parallactic_angle_deg: f64,
    /// False when the satellite is inside the Earth's (cylindrical) shadow.
    pub sunlit: bool,
    /// Frame time minus TLE epoch, days.
    pub tle_age_days: f64,
}

impl ViewGeometry {
    /// The rotation as a glam matrix (column-major storage of the same matrix).
    pub fn rotation(&self) -> DMat3 {
        DMat3::from_cols_array_2d(&self.rotation_body_to_camera).transpose()
    }

    /// The rotation as a unit quaternion.
    pub fn quaternion(&self) -> DQuat {
        DQuat::from_mat3(&self.rotation())
    }

    /// Magnification relative to a frame at `range_ref_km` (an orthographic image scales as 1/range).
    pub fn relative_scale(&self, range_ref_km: f64) -> f64 {
        range_ref_km / self.range_km
    }
}

/// Body axes (rows: body x, y, z in TEME) of the orbital frame at a state.
fn orbital_axes(s: &StateVector) -> DMat3 {
    let z = -s.position_km.normalize();
    let y = -s.position_km.cross(s.velocity_km_s).normalize();
    let x = y.cross(z);
    DMat3::from_cols(x, y, z).transpose()
}

/// The geometry of the frames at `times` for a satellite on `orbit` seen from `site`.
pub fn view_geometry(
    orbit: &Orbit,
    site: &Observer,
    times: &[UtcTime],
    cfg: &EphemerisConfig,
) -> Result<Vec<ViewGeometry>, EphemerisError> {
    let inertial_axes = match (cfg.attitude, times.get(times.len() / 2)) {
        (Attitude::Inertial, Some(&mid)) => Some(orbital_axes(&orbit.teme_state(mid)?)),
        _ => None,
    };
    let (east, north, up) = enu_axes(site.lat_deg, site.lon_deg);
    times
        .iter()
        .map(|&t| {
            let age_days = t.seconds_since(orbit.tle.epoch) / 86_400.0;
            if age_days.abs() > cfg.max_tle_age_days {
                return Err(EphemerisError::StaleTle {
                    epoch: orbit.tle.epoch.to_iso(),
                    time: t.to_iso(),
                    age_days: age_days.abs(),
                    limit_days: cfg.max_tle_age_days,
                });
            }
            let state = orbit.teme_state(t)?;
            let gmst = gmst_rad(t);
            let site_teme = ecef_to_teme(site.ecef_km(), gmst);
            let body = inertial_axes.unwrap_or_else(|| orbital_axes(&state));

            let to_sat = state.position_km - site_teme;
            let range_km = to_sat.length();
            let view = to_sat / range_km;
            let sun_km = sun_position_km(t);
            // From the satellite, not the Earth's centre: the parallax is up to 0.003°.
            let sun = (sun_km - state.position_km).normalize();
            let sun_geo = sun_km.normalize();

            // Image up in TEME, made perpendicular to the line of sight; the other choice when the
            // first is (nearly) along it (an alt-az mount at the zenith, an equatorial one at the pole).
            let zenith = ecef_to_teme(up, gmst);
            let pole = DVec3::Z;
            let (first, second) = match cfg.image_up {
                ImageUp::Zenith => (zenith, pole),
                ImageUp::CelestialNorth => (pole, zenith),
            };
            let perp = |u: DVec3| (u - view * u.dot(view)).try_normalize().filter(|_| u.cross(view).length() > 1e-6);
            let image_up = perp(first).or_else(|| perp(second)).unwrap_or_else(|| view.any_orthonormal_vector());
            // Parallactic angle: from the projected pole to the projected zenith, measured about
            // the direction back to the telescope so that north → east on the sky is positive.
            let parallactic_angle_deg = match (perp(pole), perp(zenith)) {
                (Some(n), Some(z)) => n.cross(z).dot(-view).atan2(n.dot(z)).to_degrees(),
                _ => 0.0,
            };
            let cam_y = -image_up;
            let cam_x = cam_y.cross(view);
            // Rows of body→camera: each camera axis expressed in body coordinates.
            let to_body = |v: DVec3| body * v;
            let rows = [to_body(cam_x), to_body(cam_y), to_body(view)];
            let to_scope_body = -rows[2];
            let sun_body = to_body(sun);

            let ecef_los = teme_to_ecef(view, gmst);
            let elevation_deg = ecef_los.dot(up).clamp(-1.0, 1.0).asin().to_degrees();
            let azimuth_deg = ecef_los.dot(east).atan2(ecef_los.dot(north)).to_degrees().rem_euclid(360.0);

            // Cylindrical shadow: behind the Earth as seen from the sun, within one Earth radius of the axis.
            let along = state.position_km.dot(sun_geo);
            let sunlit = along >= 0.0 || (state.position_km - sun_geo * along).length() > WGS84_A_KM;

            Ok(ViewGeometry {
                time: t,
                rotation_body_to_camera: rows.map(|r| r.to_array()),
                view_dir_body: rows[2].to_array(),
                sun_dir_body: sun_body.to_array(),
                aspect_angle_deg: to_scope_body.z.clamp(-1.0, 1.0).acos().to_degrees(),
                aspect_azimuth_deg: to_scope_body.y.atan2(to_scope_body.x).to_degrees(),
                phase_angle_deg: sun.dot(-view).clamp(-1.0, 1.0).acos().to_degrees(),
                range_km,
                elevation_deg,
                azimuth_deg,
                parallactic_angle_deg,
                sunlit,
                tle_age_days: age_days,
            })
        })
        .collect()
}

/// The widest angle between the body-frame lines of sight of any two frames, degrees: how far
/// the pass turns the satellite in front of the telescope (NeRF-- copes with about 40).
pub fn aspect_sweep_deg(views: &[ViewGeometry]) -> f64 {
    let dirs: Vec<DVec3> = views.iter().map(|v| DVec3::from_array(v.view_dir_body)).collect();
    let mut widest: f64 = 0.0;
    for (i, a) in dirs.iter().enumerate() {
        for b in &dirs[i + 1..] {
            widest = widest.max(a.dot(*b).clamp(-1.0, 1.0).acos().to_degrees());
        }
    }
    widest
}

/// A pass's geometry from its frames' metadata, with where the orbit and the site came from.
#[derive(Clone, Debug)]
pub struct PassEphemeris {
    pub tle: Tle,
    /// "TLE1/TLE2" or "catalog".
    pub tle_source: &'static str,
    pub observer: Observer,
    /// One per frame, in the order of the metadata given.
    pub views: Vec<ViewGeometry>,
    pub aspect_sweep_deg: f64,
}

/// The NORAD id a frame names: the TLE-bearing header's NORAD/NORAD_ID card, else a numeric target.
fn norad_id_of(meta: &FrameMeta) -> Option<u64> {
    ["NORAD_ID", "NORAD", "NORADID"]
        .iter()
        .find_map(|k| meta.card(k))
        .or(meta.target.as_deref())
        .and_then(|s| s.trim().parse::<u64>().ok())
}

/// The site of the first frame that names a usable one; when none does, the first frame's reason.
fn first_site(metas: &[FrameMeta]) -> Result<Observer, EphemerisError> {
    let mut first_error = None;
    for m in metas {
        match Observer::from_meta(m) {
            Ok(o) => return Ok(o),
            Err(e) => {
                first_error.get_or_insert(e);
            }
        }
    }
    Err(first_error.unwrap_or(EphemerisError::NoSite))
}

/// The geometry of every frame of a pass from the frames' headers: the TLE from their TLE1/TLE2
/// cards (which must agree), else from `catalog` (TLE/3LE text the caller read) by the NORAD id
/// of the target; the site from the first frame's OBSGEO-X/Y/Z or SITELAT/SITELONG/SITEELEV;
/// each frame's own time.
pub fn pass_ephemeris(
    metas: &[FrameMeta],
    catalog: Option<&str>,
    cfg: &EphemerisConfig,
) -> Result<PassEphemeris, EphemerisError> {
    let mut header_tle: Option<&[String; 2]> = None;
    for m in metas {
        if let Some(lines) = &m.tle {
            match header_tle {
                None => header_tle = Some(lines),
                Some(first) if first != lines => {
                    return Err(EphemerisError::MixedTle { first: first[0].clone(), other: lines[0].clone() })
                }
                Some(_) => {}
            }
        }
    }
    let (tle, tle_source) = match (header_tle, catalog) {
        (Some([l1, l2]), _) => (Tle::parse(l1, l2)?, "TLE1/TLE2"),
        (None, Some(text)) => {
            let id = metas.iter().find_map(norad_id_of).ok_or(EphemerisError::NoTle)?;
            (find_in_catalog(text, id)?, "catalog")
        }
        (None, None) => return Err(EphemerisError::NoTle),
    };
    let observer = first_site(metas)?;
    let times = metas
        .iter()
        .map(|m| m.time.ok_or_else(|| EphemerisError::NoTime { path: m.path.display().to_string() }))
        .collect::<Result<Vec<_>, _>>()?;
    let orbit = Orbit::new(&tle)?;
    let views = view_geometry(&orbit, &observer, &times, cfg)?;
    let aspect_sweep_deg = aspect_sweep_deg(&views);
    Ok(PassEphemeris { tle, tle_source, observer, views, aspect_sweep_deg })
}

#[cfg(test)]
mod tests {
    use super::*;

    const ISS_L1: &str = "1 25544U 98067A   08264.51782528 -.00002182  00000-0 -11606-4 0  2927";
    const ISS_L2: &str = "2 25544  51.6416 247.4627 0006703 130.5360 325.0288 15.72125391563537";

    #[test]
    fn tle_parses_with_epoch_and_rejects_a_bad_checksum() {
        let tle = Tle::parse(ISS_L1, ISS_L2).unwrap();
        assert_eq!(tle.norad_id, 25544);
        // Day 264.51782528 of 2008 = 2008-09-20T12:25:40.104 UTC.
        let expect = UtcTime::from_civil(2008, 9, 20, 12, 25, 40.104_192).unwrap();
        assert!(tle.epoch.seconds_since(expect).abs() < 1e-3, "{}", tle.epoch);
        let bad = ISS_L2.replace("563537", "563538");
        assert!(matches!(Tle::parse(ISS_L1, &bad), Err(EphemerisError::Tle(_))));
    }

    #[test]
    fn header_garbage_is_an_error_not_a_panic() {
        // Header values are untrusted: every truncation and a byte swapped for odd characters at
        // every column must come back as Ok or Err.
        for n in 0..=ISS_L1.len() {
            let _ = Tle::parse(&ISS_L1[..n], ISS_L2);
            let _ = Tle::parse(ISS_L1, &ISS_L2[..n]);
        }
        for col in 0..ISS_L2.len() {
            for c in ["x", "-", ".", "9", " ", "é", "+"] {
                let mut l2 = ISS_L2.to_string();
                l2.replace_range(col..col + 1, c);
                let _ = Tle::parse(ISS_L1, &l2);
                let _ = Tle::parse(&l2, ISS_L1);
            }
        }
        assert!(Tle::parse("", "").is_err());
    }

    /// `line` with its checksum digit recomputed (digits summed, '-' counts 1, modulo 10).
    fn with_checksum(line: &str) -> String {
        let sum: u32 = line[..68].chars().map(|c| c.to_digit(10).unwrap_or(u32::from(c == '-'))).sum();
        format!("{}{}", &line[..68], sum % 10)
    }

    #[test]
    fn absurd_elements_fail_at_setup_or_propagation_without_panicking() {
        let t = UtcTime::from_civil(2008, 9, 21, 0, 0, 0.0).unwrap();
        // Mean motion 0, 99 rev/day (inside the Earth), eccentricity 0.9999999.
        for (from, to) in [("15.72125391", "00.00000000"), ("15.72125391", "99.00000000"), ("0006703", "9999999")] {
            let l2 = with_checksum(&ISS_L2.replace(from, to));
            let Ok(tle) = Tle::parse(ISS_L1, &l2) else { continue };
            if let Ok(orbit) = Orbit::new(&tle) {
                let _ = orbit.teme_state(t);
            }
        }
        assert_eq!(with_checksum(ISS_L2), ISS_L2);
    }

    #[test]
    fn catalog_mixes_3le_and_tle() {
        let text = format!("0 ISS (ZARYA)\n{ISS_L1}\n{ISS_L2}\n\n{ISS_L1}  \n{ISS_L2}\n");
        let all = parse_catalog(&text).unwrap();
        assert_eq!(all.len(), 2);
        assert_eq!(all[0].name.as_deref(), Some("ISS (ZARYA)"));
        assert_eq!(all[1].name, None);
        assert_eq!(find_in_catalog(&text, 25544).unwrap().norad_id, 25544);
        assert!(matches!(find_in_catalog(&text, 1), Err(EphemerisError::NotInCatalog(1))));
    }

    #[test]
    fn geodetic_round_trip_and_closed_form_limits() {
        // On the equator at the prime meridian: (a, 0, 0); at the pole: (0, 0, b).
        let p = geodetic_to_ecef_m(0.0, 0.0, 0.0);
        assert!((p - DVec3::new(6_378_137.0, 0.0, 0.0)).length() < 1e-6);
        let b = 6_378_137.0 * (1.0 - WGS84_F);
        assert!((geodetic_to_ecef_m(90.0, 0.0, 0.0) - DVec3::new(0.0, 0.0, b)).length() < 1e-6);
        for (lat, lon, h) in [(20.7083, -156.2571, 3058.0), (-32.38, 20.81, 1798.0), (89.9, 10.0, -50.0)] {
            let (la, lo, hh) = ecef_to_geodetic(geodetic_to_ecef_m(lat, lon, h));
            assert!((la - lat).abs() < 1e-9 && (lo - lon).abs() < 1e-9 && (hh - h).abs() < 1e-5, "{la} {lo} {hh}");
        }
    }
}
