//! Observation metadata from header cards: a pure function from `(keyword, value text)` pairs to
//! the fields of [`FrameMeta`], shared by every format (FITS cards, SER header fields, sidecar keys).
//!
//! What it understands: time (DATE-BEG, else DATE-OBS, in ISO or legacy `DD/MM/YY` form, a
//! date-only value completed by UT or TIME-OBS; MJD-OBS as a cross-check or as the only time;
//! TIMESYS UTC/TAI/TT converted to UTC), the target (the first non-empty key of
//! [`ReaderConfig::target_keys`]), exposure, telescope, instrument, site (SITELAT/SITELONG in
//! degrees or sexagesimal, SITEELEV/OBSGEO-H), OBSGEO-X/Y/Z, pointing (RA/DEC in degrees or
//! sexagesimal with RA in hours; AZ/ALT or AZIMUTH/ELEVAT), the target's TLE (TLE1/TLE2, kept only
//! when the lines parse), pixel scale (PIXSCALE, SECPIX, or from CDELT/CD in degrees), field of view
//! (FOV, degrees), saturation, gain and read noise.
//!
//! Nothing here fails: a missing time or target, an unparseable value, or two keywords that
//! disagree become warnings on the frame, because a frame with imperfect metadata is still data and
//! the grouping stage decides what it can do without a time or a target. Values are never
//! sanitised (a target `../../etc` is returned as written). No I/O.

use super::ReaderConfig;
use crate::frame::{FrameMeta, Pointing, Site};
use crate::time::{TimeScale, UtcTime};

/// The warning a frame gets when no time keyword could be used.
pub const MISSING_TIME_WARNING: &str = "no usable observation time (DATE-BEG, DATE-OBS or MJD-OBS)";
/// The warning prefix a frame gets when none of the target keys is present.
pub const MISSING_TARGET_PREFIX: &str = "no target keyword";

/// Fills `meta` from `cards` (keywords compared case-insensitively; values as text, strings
/// unquoted) and stores the cards in `meta.header`. Existing warnings are kept.
pub fn fill_meta(meta: &mut FrameMeta, cards: &[(String, String)], cfg: &ReaderConfig) {
    let h = Cards(cards);
    meta.header = cards.to_vec().into();
    let mut warnings = Vec::new();

    fill_time(meta, &h, cfg, &mut warnings);

    meta.target = None;
    meta.target_key = None;
    for key in &cfg.target_keys {
        if let Some(v) = h.text(key) {
            meta.target = Some(v.to_string());
            meta.target_key = Some(key.clone());
            break;
        }
    }
    if meta.target.is_none() {
        warnings.push(format!("{MISSING_TARGET_PREFIX} ({}) present", cfg.target_keys.join(", ")));
    }

    meta.exposure_s = h.number_of(&["EXPTIME", "EXPOSURE"], &mut warnings);
    meta.telescope = h.text("TELESCOP").map(str::to_string);
    meta.instrument = h.text("INSTRUME").map(str::to_string);

    let lat = h.angle_of(&["SITELAT", "LAT-OBS", "OBS-LAT", "LATITUDE"], &mut warnings);
    let lon = h.angle_of(&["SITELONG", "LONG-OBS", "OBS-LONG", "LONGITUD"], &mut warnings);
    let elev = h.number_of(&["SITEELEV", "OBSGEO-H", "ALT-OBS"], &mut warnings);
    meta.site = match (lat, lon) {
        (Some(lat), Some(lon)) if lat.abs() <= 90.0 && lon.abs() <= 360.0 => {
            Some(Site { lat_deg: lat, lon_deg: lon, elev_m: elev })
        }
        (Some(lat), Some(lon)) => {
            warnings.push(format!("site latitude {lat} / longitude {lon} out of range; site ignored"));
            None
        }
        (Some(_), None) | (None, Some(_)) => {
            warnings.push("site has a latitude or a longitude but not both; site ignored".to_string());
            None
        }
        (None, None) => None,
    };
    meta.obsgeo_m = match (h.number("OBSGEO-X"), h.number("OBSGEO-Y"), h.number("OBSGEO-Z")) {
        (Some(x), Some(y), Some(z)) => Some([x, y, z]),
        _ => None,
    };
    meta.tle = tle_of(&h, &mut warnings);

    let pointing = Pointing {
        ra_deg: h.right_ascension(&["RA", "OBJCTRA"], &mut warnings),
        dec_deg: h.angle_of(&["DEC", "OBJCTDEC"], &mut warnings),
        az_deg: h.angle_of(&["AZ", "AZIMUTH"], &mut warnings),
        alt_deg: h.angle_of(&["ALT", "ELEVAT", "ALTITUDE"], &mut warnings),
    };
    meta.pointing = (pointing != Pointing::default()).then_some(pointing);

    meta.pixel_scale_arcsec = h.number_of(&["PIXSCALE", "SECPIX"], &mut warnings).or_else(|| pixel_scale_from_wcs(&h));
    meta.fov_deg = h.number("FOV");
    meta.saturation = h.number_of(&["SATURATE", "DATAMAX"], &mut warnings);
    meta.gain_e_per_adu = h.number_of(&["GAIN", "EGAIN"], &mut warnings);
    meta.read_noise_e = h.number_of(&["RDNOISE", "READNOIS", "RDNOISE1"], &mut warnings);
    meta.warnings.extend(warnings);
}

/// The target's TLE from TLE1/TLE2, kept only when the two lines parse as an element set; when a
/// NORAD id card names another object than the TLE, the TLE is still kept (the header's lines are
/// the orbit the observer used) but the frame gets a warning.
fn tle_of(h: &Cards, warnings: &mut Vec<String>) -> Option<[String; 2]> {
    match (h.text("TLE1"), h.text("TLE2")) {
        (Some(l1), Some(l2)) => match crate::ephemeris::Tle::parse(l1, l2) {
            Ok(tle) => {
                let named = ["NORAD_ID", "NORAD", "NORADID"].iter().find_map(|k| h.text(k).map(|v| (*k, v)));
                if let Some((key, id)) = named {
                    if id.parse::<u64>().ok() != Some(tle.norad_id) {
                        warnings.push(format!("{key} = {id} but TLE1/TLE2 are for NORAD id {}", tle.norad_id));
                    }
                }
                Some(tle.lines)
            }
            Err(e) => {
                warnings.push(format!("TLE1/TLE2 ignored: {e}"));
                None
            }
        },
        (Some(_), None) | (None, Some(_)) => {
            warnings.push("only one of TLE1/TLE2 present; TLE ignored".to_string());
            None
        }
        (None, None) => None,
    }
}

/// Sets an explicit target (e.g. a sidecar's `target`), replacing any header one and dropping the
/// missing-target warning.
pub fn set_target(meta: &mut FrameMeta, target: &str, source: &str) {
    meta.target = Some(target.to_string());
    meta.target_key = Some(source.to_string());
    meta.warnings.retain(|w| !w.starts_with(MISSING_TARGET_PREFIX));
}

/// Field of view from the pixel scale and the frame size, when the header gave a scale but no FOV.
pub fn derive_fov(meta: &mut FrameMeta, width: usize, height: usize) {
    if meta.fov_deg.is_none() {
        if let Some(scale) = meta.pixel_scale_arcsec {
            meta.fov_deg = Some(scale * width.max(height) as f64 / 3600.0);
        }
    }
}

fn fill_time(meta: &mut FrameMeta, h: &Cards, cfg: &ReaderConfig, warnings: &mut Vec<String>) {
    let scale = match h.text("TIMESYS") {
        None => TimeScale::Utc,
        Some(s) => TimeScale::from_timesys(s).unwrap_or_else(|| {
            warnings.push(format!("TIMESYS '{s}' is not converted; times taken as UTC"));
            TimeScale::Utc
        }),
    };
    let mut date_time: Option<(UtcTime, String)> = None;
    // Why time keywords that are present gave no time; kept apart from the other warnings so a
    // rejected frame's status can name them.
    let mut problems: Vec<String> = Vec::new();
    for key in ["DATE-BEG", "DATE-OBS"] {
        let Some(text) = h.text(key) else { continue };
        match UtcTime::parse_any_date(text) {
            Ok(t) => {
                let date_only = !text.contains(':');
                if date_only {
                    match ["UT", "TIME-OBS", "UTC-OBS", "UTSTART"].iter().find_map(|k| h.text(k).map(|v| (*k, v))) {
                        Some((tk, tod)) => match t.with_time_of_day(tod) {
                            Ok(full) => date_time = Some((full, format!("{key}+{tk}"))),
                            Err(e) => {
                                warnings.push(format!("{tk} = '{tod}' unusable ({e}); time of day unknown"));
                                date_time = Some((t, key.to_string()));
                            }
                        },
                        None => {
                            warnings.push(format!("{key} = '{text}' gives only a date and no UT/TIME-OBS keyword"));
                            date_time = Some((t, key.to_string()));
                        }
                    }
                } else {
                    date_time = Some((t, key.to_string()));
                }
                break;
            }
            Err(e) => problems.push(format!("{key} unusable: {e}")),
        }
    }
    meta.mjd_obs = h.number("MJD-OBS");
    if h.text("MJD-OBS").is_some() && meta.mjd_obs.is_none() {
        problems.push(format!("MJD-OBS = '{}' is not a number", h.text("MJD-OBS").unwrap_or("")));
    }
    // MJD 0 is 1858 and 200 000 is 2406: anything outside is a placeholder or a typo.
    let mjd_time = meta.mjd_obs.filter(|m| (0.0..200_000.0).contains(m)).and_then(UtcTime::from_mjd);
    if let (Some(m), None) = (meta.mjd_obs, mjd_time) {
        problems.push(format!("MJD-OBS = {m} lies outside MJD 0-200000"));
    }
    match (date_time, mjd_time) {
        (Some((t, source)), mjd) => {
            if let Some(m) = mjd {
                let diff = t.seconds_since(m);
                if diff.abs() > cfg.time_disagreement_warn_s {
                    warnings.push(format!(
                        "{} and MJD-OBS disagree by {:.3} s ({} = {}, MJD-OBS = {}); {} used",
                        source,
                        diff.abs(),
                        source,
                        t.to_iso(),
                        m.to_iso(),
                        source
                    ));
                }
            }
            meta.time = UtcTime::from_scale(t, scale);
            if meta.time.is_none() {
                problems.push(format!("{source} = {} in {} falls before UTC year 0001", t.to_iso(), scale.name()));
            }
            meta.time_source = meta.time.map(|_| source);
        }
        (None, Some(m)) => {
            meta.time = UtcTime::from_scale(m, scale);
            if meta.time.is_none() {
                problems.push(format!("MJD-OBS = {} in {} falls before UTC year 0001", m.to_iso(), scale.name()));
            }
            meta.time_source = meta.time.map(|_| "MJD-OBS".to_string());
        }
        (None, None) => {
            meta.time = None;
            meta.time_source = None;
        }
    }
    meta.time_problem = (meta.time.is_none() && !problems.is_empty()).then(|| problems.join("; "));
    warnings.extend(problems);
    if meta.time.is_none() {
        warnings.push(MISSING_TIME_WARNING.to_string());
    }
}

/// Pixel scale in arcsec from CDELT1/2 or the CD matrix (both in degrees per pixel).
fn pixel_scale_from_wcs(h: &Cards) -> Option<f64> {
    if let (Some(c1), c2) = (h.number("CDELT1"), h.number("CDELT2")) {
        let c2 = c2.unwrap_or(c1);
        if c1 != 0.0 && c2 != 0.0 {
            return Some((c1.abs() * c2.abs()).sqrt() * 3600.0);
        }
    }
    let cd = |k: &str| h.number(k).unwrap_or(0.0);
    let det = cd("CD1_1") * cd("CD2_2") - cd("CD1_2") * cd("CD2_1");
    (det != 0.0 && det.is_finite()).then(|| det.abs().sqrt() * 3600.0)
}

/// Parses a FITS number (accepting the Fortran `D` exponent).
pub fn parse_number(text: &str) -> Option<f64> {
    let t = text.trim();
    if t.is_empty() {
        return None;
    }
    let v: f64 = t.replace(['D', 'd'], "E").parse().ok()?;
    v.is_finite().then_some(v)
}

/// Parses an angle written as a number or as sexagesimal (`-32:22:46`, `+20 42 30`,
/// `20h42m30.5s`, `-32d22m46s`). Returns the value in the unit of its first field and whether it
/// was sexagesimal (callers interpret a sexagesimal RA as hours).
pub fn parse_angle(text: &str) -> Option<(f64, bool)> {
    let t = text.trim();
    if let Some(v) = parse_number(t) {
        return Some((v, false));
    }
    let (negative, body) = match t.strip_prefix('-') {
        Some(rest) => (true, rest),
        None => (false, t.strip_prefix('+').unwrap_or(t)),
    };
    let cleaned: String = body
        .chars()
        .map(|c| if matches!(c, ':' | 'h' | 'd' | 'm' | 's' | '\'' | '"' | '°') { ' ' } else { c })
        .collect();
    let fields: Vec<&str> = cleaned.split_whitespace().collect();
    if fields.is_empty() || fields.len() > 3 {
        return None;
    }
    let mut value = 0.0;
    for (i, f) in fields.iter().enumerate() {
        if f.starts_with(['+', '-']) {
            return None;
        }
        let v: f64 = f.parse().ok()?;
        if !v.is_finite() || v < 0.0 || (i > 0 && v >= 60.0) {
            return None;
        }
        value += v / 60f64.powi(i as i32);
    }
    Some((if negative { -value } else { value }, true))
}

/// Case-insensitive access to the card list.
struct Cards<'a>(&'a [(String, String)]);

impl Cards<'_> {
    /// A card's value, trimmed; `None` when absent or empty.
    fn text(&self, key: &str) -> Option<&str> {
        self.0.iter().find(|(k, _)| k.eq_ignore_ascii_case(key)).map(|(_, v)| v.trim()).filter(|v| !v.is_empty())
    }

    fn number(&self, key: &str) -> Option<f64> {
        self.text(key).and_then(parse_number)
    }

    /// The first of `keys` that parses; a later key with a different value gets a warning, an
    /// unparseable one too.
    fn first_of<T: PartialEq + std::fmt::Display + Copy>(
        &self,
        keys: &[&str],
        parse: impl Fn(&str) -> Option<T>,
        close: impl Fn(T, T) -> bool,
        warnings: &mut Vec<String>,
    ) -> Option<T> {
        let mut found: Option<(&str, T)> = None;
        for key in keys {
            let Some(text) = self.text(key) else { continue };
            match parse(text) {
                Some(v) => match found {
                    None => found = Some((key, v)),
                    Some((k0, v0)) if !close(v0, v) => {
                        warnings.push(format!("{k0} = {v0} and {key} = {v} disagree; {k0} used"))
                    }
                    Some(_) => {}
                },
                None => warnings.push(format!("{key} = '{text}' is not a number")),
            }
        }
        found.map(|(_, v)| v)
    }

    fn number_of(&self, keys: &[&str], warnings: &mut Vec<String>) -> Option<f64> {
        self.first_of(keys, parse_number, |a, b| (a - b).abs() <= 1e-9 * a.abs().max(b.abs()), warnings)
    }

    fn angle_of(&self, keys: &[&str], warnings: &mut Vec<String>) -> Option<f64> {
        self.first_of(keys, |t| parse_angle(t).map(|(v, _)| v), |a, b| (a - b).abs() < 1e-6, warnings)
    }

    /// RA in degrees: a plain number is degrees, a sexagesimal string is hours.
    fn right_ascension(&self, keys: &[&str], warnings: &mut Vec<String>) -> Option<f64> {
        self.first_of(
            keys,
            |t| parse_angle(t).map(|(v, sexa)| if sexa { v * 15.0 } else { v }),
            |a, b| (a - b).abs() < 1e-6,
            warnings,
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn meta_of(cards: &[(&str, &str)]) -> FrameMeta {
        let cards: Vec<(String, String)> = cards.iter().map(|(k, v)| (k.to_string(), v.to_string())).collect();
        let mut meta = FrameMeta::default();
        fill_meta(&mut meta, &cards, &ReaderConfig::default());
        meta
    }

    #[test]
    fn iso_date_with_agreeing_mjd() {
        let m = meta_of(&[("DATE-OBS", "2020-06-01T12:00:00.5"), ("MJD-OBS", "59001.5000057870"), ("OBJECT", "ISS")]);
        assert_eq!(m.time.unwrap().to_iso(), "2020-06-01T12:00:00.500000Z");
        assert_eq!(m.time_source.as_deref(), Some("DATE-OBS"));
        assert!((m.mjd_obs.unwrap() - 59001.500005787).abs() < 1e-9);
        assert!(m.warnings.is_empty(), "{:?}", m.warnings);
    }

    #[test]
    fn date_beg_wins_and_mjd_disagreement_is_reported_in_seconds() {
        let m = meta_of(&[
            ("DATE-OBS", "2020-06-01T11:00:00"),
            ("DATE-BEG", "2020-06-01T12:00:00"),
            ("MJD-OBS", "59001.501"),
            ("NORAD", "25544"),
        ]);
        assert_eq!(m.time_source.as_deref(), Some("DATE-BEG"));
        assert_eq!(m.time.unwrap().to_iso(), "2020-06-01T12:00:00.000000Z");
        // 0.001 day = 86.4 s.
        assert_eq!(m.warnings.len(), 1, "{:?}", m.warnings);
        assert!(m.warnings[0].contains("disagree by 86.400 s"), "{}", m.warnings[0]);
    }

    #[test]
    fn legacy_date_plus_ut_and_time_obs() {
        let m = meta_of(&[("DATE-OBS", "19/05/94"), ("UT", "21:09:30.5"), ("OBJECT", "x")]);
        assert_eq!(m.time.unwrap().to_iso(), "1994-05-19T21:09:30.500000Z");
        assert_eq!(m.time_source.as_deref(), Some("DATE-OBS+UT"));
        let m = meta_of(&[("DATE-OBS", "1999-12-31"), ("TIME-OBS", "23:59:59"), ("OBJECT", "x")]);
        assert_eq!(m.time.unwrap().to_iso(), "1999-12-31T23:59:59.000000Z");
        let m = meta_of(&[("DATE-OBS", "1999-12-31"), ("OBJECT", "x")]);
        assert!(m.warnings.iter().any(|w| w.contains("only a date")), "{:?}", m.warnings);
    }

    #[test]
    fn mjd_alone_and_time_scales() {
        let m = meta_of(&[("MJD-OBS", "51544.5"), ("OBJECT", "x")]);
        assert_eq!(m.time.unwrap().to_iso(), "2000-01-01T12:00:00.000000Z");
        assert_eq!(m.time_source.as_deref(), Some("MJD-OBS"));
        let m = meta_of(&[("DATE-OBS", "2020-06-01T00:00:37"), ("TIMESYS", "TAI"), ("OBJECT", "x")]);
        assert_eq!(m.time.unwrap().to_iso(), "2020-06-01T00:00:00.000000Z");
        let m = meta_of(&[("DATE-OBS", "2020-06-01T00:01:09.184"), ("TIMESYS", "TT"), ("OBJECT", "x")]);
        assert_eq!(m.time.unwrap().to_iso(), "2020-06-01T00:00:00.000000Z");
        let m = meta_of(&[("DATE-OBS", "2020-06-01T00:00:00"), ("TIMESYS", "GPS"), ("OBJECT", "x")]);
        assert!(m.warnings.iter().any(|w| w.contains("TIMESYS 'GPS'")), "{:?}", m.warnings);
    }

    #[test]
    fn missing_time_and_target_are_warnings() {
        let m = meta_of(&[("TELESCOP", "1.6m")]);
        assert!(m.time.is_none());
        assert!(m.warnings.iter().any(|w| w == MISSING_TIME_WARNING));
        assert!(m.warnings.iter().any(|w| w.starts_with(MISSING_TARGET_PREFIX)));
        assert_eq!(m.telescope.as_deref(), Some("1.6m"));
        let m = meta_of(&[("DATE-OBS", "not a date"), ("OBJECT", " ")]);
        assert!(m.warnings.iter().any(|w| w.starts_with("DATE-OBS unusable")), "{:?}", m.warnings);
        assert!(m.target.is_none());
    }

    #[test]
    fn target_follows_configured_order_and_is_not_sanitised() {
        let m = meta_of(&[("OBJECT", "../../etc"), ("SATNAME", "ISS"), ("NORADID", "25544")]);
        assert_eq!(m.target.as_deref(), Some("25544"));
        assert_eq!(m.target_key.as_deref(), Some("NORADID"));
        let m = meta_of(&[("OBJECT", "../../etc"), ("NORAD_ID", "")]);
        assert_eq!(m.target.as_deref(), Some("../../etc"));
    }

    #[test]
    fn site_pointing_and_optics() {
        let m = meta_of(&[
            ("SITELAT", "-32:22:46"),
            ("SITELONG", "+20 42 30"),
            ("SITEELEV", "1798"),
            ("RA", "12:30:00"),
            ("DEC", "-45.5"),
            ("AZIMUTH", "180.25"),
            ("ELEVAT", "45"),
            ("CDELT1", "-2.7777777777778E-4"),
            ("CDELT2", "2.7777777777778E-4"),
            ("EXPTIME", "0.5"),
            ("EXPOSURE", "0.7"),
            ("SATURATE", "65000"),
            ("EGAIN", "1.3"),
            ("READNOIS", "4.5D0"),
            ("OBSGEO-X", "5327448.9957"),
            ("OBSGEO-Y", "-1718665.7387"),
            ("OBSGEO-Z", "3051566.9090"),
            ("OBJECT", "x"),
        ]);
        let site = m.site.unwrap();
        assert!((site.lat_deg - -(32.0 + 22.0 / 60.0 + 46.0 / 3600.0)).abs() < 1e-12);
        assert!((site.lon_deg - (20.0 + 42.0 / 60.0 + 30.0 / 3600.0)).abs() < 1e-12);
        assert_eq!(site.elev_m, Some(1798.0));
        let p = m.pointing.unwrap();
        assert_eq!(p.ra_deg, Some(187.5));
        assert_eq!(p.dec_deg, Some(-45.5));
        assert_eq!(p.az_deg, Some(180.25));
        assert_eq!(p.alt_deg, Some(45.0));
        assert!((m.pixel_scale_arcsec.unwrap() - 1.0).abs() < 1e-9);
        assert_eq!(m.exposure_s, Some(0.5));
        assert!(m.warnings.iter().any(|w| w.contains("EXPTIME = 0.5 and EXPOSURE = 0.7 disagree")), "{:?}", m.warnings);
        assert_eq!(m.saturation, Some(65000.0));
        assert_eq!(m.gain_e_per_adu, Some(1.3));
        assert_eq!(m.read_noise_e, Some(4.5));
        assert_eq!(m.obsgeo_m, Some([5327448.9957, -1718665.7387, 3051566.9090]));
        let mut m = m;
        derive_fov(&mut m, 2048, 1024);
        assert!((m.fov_deg.unwrap() - 2048.0 / 3600.0).abs() < 1e-9);
    }

    #[test]
    fn tle_lines_are_kept_when_they_parse() {
        let l1 = "1 25544U 98067A   08264.51782528 -.00002182  00000-0 -11606-4 0  2927";
        let l2 = "2 25544  51.6416 247.4627 0006703 130.5360 325.0288 15.72125391563537";
        let m = meta_of(&[("TLE1", l1), ("TLE2", l2), ("NORAD", "25544"), ("OBJECT", "ISS"), ("MJD-OBS", "54729.5")]);
        assert_eq!(m.tle, Some([l1.to_string(), l2.to_string()]));
        assert!(m.warnings.is_empty(), "{:?}", m.warnings);
        let m = meta_of(&[("TLE1", l1), ("TLE2", l2), ("NORAD_ID", "99001"), ("OBJECT", "x")]);
        assert!(m.tle.is_some());
        assert!(m.warnings.iter().any(|w| w.contains("NORAD_ID = 99001 but")), "{:?}", m.warnings);
        // A corrupted checksum digit: the lines are not trusted.
        let m = meta_of(&[("TLE1", l1), ("TLE2", &l2.replace("563537", "563538")), ("OBJECT", "x")]);
        assert_eq!(m.tle, None);
        assert!(m.warnings.iter().any(|w| w.starts_with("TLE1/TLE2 ignored")), "{:?}", m.warnings);
        let m = meta_of(&[("TLE1", l1), ("OBJECT", "x")]);
        assert_eq!(m.tle, None);
        assert!(m.warnings.iter().any(|w| w.contains("only one of TLE1/TLE2")), "{:?}", m.warnings);
    }

    #[test]
    fn cd_matrix_and_pixscale() {
        let m = meta_of(&[("CD1_1", "0"), ("CD1_2", "1.0E-4"), ("CD2_1", "-1.0E-4"), ("CD2_2", "0"), ("OBJECT", "x")]);
        assert!((m.pixel_scale_arcsec.unwrap() - 0.36).abs() < 1e-12);
        let m = meta_of(&[("PIXSCALE", "0.25"), ("CDELT1", "1"), ("OBJECT", "x")]);
        assert_eq!(m.pixel_scale_arcsec, Some(0.25));
    }

    #[test]
    fn sexagesimal_forms() {
        assert_eq!(parse_angle("20h42m30s"), Some((20.0 + 42.0 / 60.0 + 0.5 / 60.0, true)));
        assert_eq!(parse_angle("-00:30:00"), Some((-0.5, true)));
        assert_eq!(parse_angle("12.5"), Some((12.5, false)));
        assert_eq!(parse_angle("12:61:00"), None);
        assert_eq!(parse_angle("north"), None);
        assert_eq!(parse_angle("1 2 3 4"), None);
    }
}
