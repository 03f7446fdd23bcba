//! UTC timestamps as observatories write them: ISO 8601, legacy `DD/MM/YY`, MJD, and TAI/TT scales.
//!
//! A `UtcTime` is microseconds since 1970-01-01T00:00:00 UTC on the civil (leap-second-free) axis,
//! which is what FITS DATE-OBS strings denote. Microseconds are finer than any exposure timestamp
//! and keep the arithmetic exact in i64. Every `UtcTime` lies in the years 0001–9999: that is
//! what a four-digit ISO year and a pass id's stamp can spell, so a time that exists as a value
//! always prints and parses back. Constructors from outside data are checked (`None` or an
//! error past the range, including a leap second rolling 9999-12-31 over and a TAI/TT shift
//! moving year 1 into year 0); the few infallible ones, for the crate's own clock readings and
//! catalog columns, saturate at the ends of the range. Leap seconds matter only when converting from TAI or TT,
//! so the table of TAI−UTC offsets lives here. Pure functions; no clock is read.

use std::fmt;

use serde::{Deserialize, Deserializer, Serialize, Serializer};

/// MJD of the Unix epoch.
const MJD_UNIX_EPOCH: f64 = 40587.0;
const US_PER_DAY: i64 = 86_400_000_000;
/// TT − TAI, exact by definition.
const TT_MINUS_TAI_S: f64 = 32.184;

/// 0001-01-01T00:00:00 UTC, the earliest representable time.
const MIN_UNIX_US: i64 = -719_162 * US_PER_DAY;
/// 9999-12-31T23:59:59.999999 UTC, the latest representable time.
const MAX_UNIX_US: i64 = 2_932_897 * US_PER_DAY - 1;

#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub struct UtcTime {
    unix_us: i64,
}

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum TimeError {
    #[error("'{0}' is not a date/time this reader understands (ISO 8601, DD/MM/YY, or HH:MM:SS)")]
    Unparseable(String),
    #[error("'{0}' names a date or time that does not exist")]
    OutOfRange(String),
    #[error("'{0}' lies outside the years 0001-9999 that a frame time may have")]
    OutsideYears(String),
}

/// The time scale a header's times are written in (FITS TIMESYS).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum TimeScale {
    Utc,
    Tai,
    Tt,
}

impl TimeScale {
    /// The TIMESYS name of the scale.
    pub fn name(self) -> &'static str {
        match self {
            TimeScale::Utc => "UTC",
            TimeScale::Tai => "TAI",
            TimeScale::Tt => "TT",
        }
    }

    /// Parses TIMESYS; `None` for scales this reader does not convert (the caller warns).
    pub fn from_timesys(s: &str) -> Option<TimeScale> {
        match s.trim().to_ascii_uppercase().as_str() {
            "UTC" | "" => Some(TimeScale::Utc),
            "TAI" | "IAT" => Some(TimeScale::Tai),
            "TT" | "TDT" | "ET" => Some(TimeScale::Tt),
            _ => None,
        }
    }
}

/// Days from 1970-01-01 to a proleptic Gregorian date (Howard Hinnant's algorithm).
fn days_from_civil(y: i64, m: u32, d: u32) -> i64 {
    let y = if m <= 2 { y - 1 } else { y };
    let era = if y >= 0 { y } else { y - 399 } / 400;
    let yoe = y - era * 400;
    let mp = (m as i64 + 9) % 12;
    let doy = (153 * mp + 2) / 5 + d as i64 - 1;
    let doe = yoe * 365 + yoe / 4 - yoe / 100 + doy;
    era * 146_097 + doe - 719_468
}

fn civil_from_days(z: i64) -> (i64, u32, u32) {
    let z = z + 719_468;
    let era = if z >= 0 { z } else { z - 146_096 } / 146_097;
    let doe = z - era * 146_097;
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let y = yoe + era * 400;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = (doy - (153 * mp + 2) / 5 + 1) as u32;
    let m = if mp < 10 { mp + 3 } else { mp - 9 } as u32;
    (if m <= 2 { y + 1 } else { y }, m, d)
}

fn days_in_month(y: i64, m: u32) -> u32 {
    match m {
        1 | 3 | 5 | 7 | 8 | 10 | 12 => 31,
        4 | 6 | 9 | 11 => 30,
        2 if (y % 4 == 0 && y % 100 != 0) || y % 400 == 0 => 29,
        _ => 28,
    }
}

/// TAI − UTC in seconds at a UTC instant (IERS Bulletin C; constant since 2017-01-01).
/// Before 1972 UTC used rubber seconds; we return 10 s there, which no telescope frame here predates.
fn tai_minus_utc_s(unix_s: i64) -> i64 {
    // (Unix seconds at which the offset starts, offset)
    const TABLE: &[(i64, i64)] = &[
        (63_072_000, 10),
        (78_796_800, 11),
        (94_694_400, 12),
        (126_230_400, 13),
        (157_766_400, 14),
        (189_302_400, 15),
        (220_924_800, 16),
        (252_460_800, 17),
        (283_996_800, 18),
        (315_532_800, 19),
        (362_793_600, 20),
        (394_329_600, 21),
        (425_865_600, 22),
        (489_024_000, 23),
        (567_993_600, 24),
        (631_152_000, 25),
        (662_688_000, 26),
        (709_948_800, 27),
        (741_484_800, 28),
        (773_020_800, 29),
        (820_454_400, 30),
        (867_715_200, 31),
        (915_148_800, 32),
        (1_136_073_600, 33),
        (1_230_768_000, 34),
        (1_341_100_800, 35),
        (1_435_708_800, 36),
        (1_483_228_800, 37),
    ];
    TABLE.iter().rev().find(|(start, _)| unix_s >= *start).map_or(10, |(_, off)| *off)
}

impl UtcTime {
    /// The earliest representable time, 0001-01-01T00:00:00 UTC.
    pub const MIN: UtcTime = UtcTime { unix_us: MIN_UNIX_US };
    /// The latest representable time, 9999-12-31T23:59:59.999999 UTC.
    pub const MAX: UtcTime = UtcTime { unix_us: MAX_UNIX_US };

    /// A time from microseconds since the Unix epoch, saturating at [`UtcTime::MIN`] and
    /// [`UtcTime::MAX`]: for the crate's own clock readings and catalog columns it wrote.
    /// Outside data goes through [`UtcTime::try_from_unix_us`].
    pub fn from_unix_us(unix_us: i64) -> Self {
        UtcTime { unix_us: unix_us.clamp(MIN_UNIX_US, MAX_UNIX_US) }
    }

    /// A time from microseconds since the Unix epoch; `None` outside the years 0001–9999.
    pub fn try_from_unix_us(unix_us: i64) -> Option<Self> {
        (MIN_UNIX_US..=MAX_UNIX_US).contains(&unix_us).then_some(UtcTime { unix_us })
    }

    pub fn unix_us(self) -> i64 {
        self.unix_us
    }

    pub fn unix_seconds(self) -> f64 {
        self.unix_us as f64 * 1e-6
    }

    /// From a calendar date and time of day; `None` if any field is out of range.
    pub fn from_civil(y: i64, mo: u32, d: u32, h: u32, mi: u32, s: f64) -> Option<Self> {
        if !(1..=12).contains(&mo) || d == 0 || d > days_in_month(y, mo) || h > 23 || mi > 59 {
            return None;
        }
        // 60.x is allowed for a leap second; it lands on the next minute's first second.
        if !(0.0..61.0).contains(&s) || !s.is_finite() {
            return None;
        }
        // The year bound first keeps the day arithmetic far from i64 overflow.
        if !(1..=9999).contains(&y) {
            return None;
        }
        let day_us = days_from_civil(y, mo, d) * US_PER_DAY;
        let tod_us = (h as i64 * 3600 + mi as i64 * 60) * 1_000_000 + (s * 1e6).round() as i64;
        UtcTime::try_from_unix_us(day_us + tod_us)
    }

    /// A time from a Modified Julian Date; `None` for NaN, infinities and MJDs outside the years
    /// 0001–9999.
    pub fn from_mjd(mjd: f64) -> Option<Self> {
        let us = (mjd - MJD_UNIX_EPOCH) * US_PER_DAY as f64;
        if !us.is_finite() || us < MIN_UNIX_US as f64 || us > MAX_UNIX_US as f64 {
            return None;
        }
        UtcTime::try_from_unix_us(us.round() as i64)
    }

    pub fn mjd(self) -> f64 {
        MJD_UNIX_EPOCH + self.unix_us as f64 / US_PER_DAY as f64
    }

    /// Julian date (UTC), for ephemeris code.
    pub fn jd(self) -> f64 {
        self.mjd() + 2_400_000.5
    }

    /// Converts a time read on another scale to UTC; `None` where the shift leaves the years
    /// 0001–9999 (a TAI time in the first half-minute of year 1).
    pub fn from_scale(t: UtcTime, scale: TimeScale) -> Option<UtcTime> {
        let offset_s = match scale {
            TimeScale::Utc => return Some(t),
            TimeScale::Tai => 0.0,
            TimeScale::Tt => TT_MINUS_TAI_S,
        };
        // t is really TAI (or TT); UTC = TAI − (TAI−UTC). The offset is looked up at the
        // approximate UTC, which is exact except within a minute of a leap second.
        let approx_tai_us = t.unix_us - (offset_s * 1e6).round() as i64;
        let leap = tai_minus_utc_s(approx_tai_us.div_euclid(1_000_000) - 37);
        UtcTime::try_from_unix_us(approx_tai_us - leap * 1_000_000)
    }

    /// Calendar fields (year, month, day, hour, minute, second, microsecond).
    pub fn civil(self) -> (i64, u32, u32, u32, u32, u32, u32) {
        let days = self.unix_us.div_euclid(US_PER_DAY);
        let rem = self.unix_us.rem_euclid(US_PER_DAY);
        let (y, m, d) = civil_from_days(days);
        let secs = (rem / 1_000_000) as u32;
        let us = (rem % 1_000_000) as u32;
        (y, m, d, secs / 3600, (secs / 60) % 60, secs % 60, us)
    }

    /// `YYYY-MM-DDTHH:MM:SS.ffffffZ`.
    pub fn to_iso(self) -> String {
        let (y, m, d, h, mi, s, us) = self.civil();
        format!("{y:04}-{m:02}-{d:02}T{h:02}:{mi:02}:{s:02}.{us:06}Z")
    }

    /// `YYYYMMDDTHHMMSSZ`, the stamp in pass ids.
    pub fn to_compact(self) -> String {
        let (y, m, d, h, mi, s, _) = self.civil();
        format!("{y:04}{m:02}{d:02}T{h:02}{mi:02}{s:02}Z")
    }

    /// Parses ISO 8601 as FITS writes it: `YYYY-MM-DD`, optionally `THH:MM:SS[.fff]` (or a space
    /// instead of `T`), optionally a trailing `Z`. Offsets other than Z are rejected.
    pub fn parse_iso(text: &str) -> Result<Self, TimeError> {
        let bad = || TimeError::Unparseable(text.to_string());
        let t = text.trim().trim_end_matches('Z');
        let (date, time) = match t.find(['T', ' ']) {
            Some(i) => (&t[..i], Some(&t[i + 1..])),
            None => (t, None),
        };
        let mut parts = date.split('-');
        let (y, m, d) = match (parts.next(), parts.next(), parts.next(), parts.next()) {
            (Some(y), Some(m), Some(d), None) if y.len() == 4 && m.len() == 2 && d.len() == 2 => {
                (parse_int(y).ok_or_else(bad)?, parse_int(m).ok_or_else(bad)?, parse_int(d).ok_or_else(bad)?)
            }
            _ => return Err(bad()),
        };
        let (h, mi, s) = match time {
            Some(tm) => parse_hms_fields(tm).ok_or_else(bad)?,
            None => (0, 0, 0.0),
        };
        if !(1..=9999).contains(&y) {
            return Err(TimeError::OutsideYears(text.to_string()));
        }
        if !(1..=12).contains(&m) || d == 0 || d > days_in_month(y, m as u32) as i64 {
            return Err(TimeError::OutOfRange(text.to_string()));
        }
        // Valid fields that still fail can only be the last second of 9999 rolled over by a
        // leap second (or its rounding).
        UtcTime::from_civil(y, m as u32, d as u32, h, mi, s).ok_or_else(|| TimeError::OutsideYears(text.to_string()))
    }

    /// Parses the pre-1999 FITS date form `DD/MM/YY`, years 1900–1999 as the standard says.
    pub fn parse_legacy_date(text: &str) -> Result<Self, TimeError> {
        let bad = || TimeError::Unparseable(text.to_string());
        let mut parts = text.trim().split('/');
        match (parts.next(), parts.next(), parts.next(), parts.next()) {
            (Some(d), Some(m), Some(y), None) if d.len() == 2 && m.len() == 2 && y.len() == 2 => {
                let (d, m, y) =
                    (parse_int(d).ok_or_else(bad)?, parse_int(m).ok_or_else(bad)?, parse_int(y).ok_or_else(bad)?);
                UtcTime::from_civil(1900 + y, m as u32, d as u32, 0, 0, 0.0)
                    .ok_or_else(|| TimeError::OutOfRange(text.to_string()))
            }
            _ => Err(bad()),
        }
    }

    /// Either accepted date form: ISO first, then `DD/MM/YY`.
    /// An ISO date that parsed but names no representable time keeps that reason.
    pub fn parse_any_date(text: &str) -> Result<Self, TimeError> {
        match UtcTime::parse_iso(text) {
            Err(TimeError::Unparseable(_)) => UtcTime::parse_legacy_date(text),
            iso => iso,
        }
    }

    /// This date's midnight plus a time of day `HH:MM:SS[.fff]` (the UT / TIME-OBS keywords).
    pub fn with_time_of_day(self, hms: &str) -> Result<Self, TimeError> {
        let (h, mi, s) = parse_hms_fields(hms).ok_or_else(|| TimeError::Unparseable(hms.to_string()))?;
        let midnight = self.unix_us.div_euclid(US_PER_DAY) * US_PER_DAY;
        let tod = (h as i64 * 3600 + mi as i64 * 60) * 1_000_000 + (s * 1e6).round() as i64;
        UtcTime::try_from_unix_us(midnight + tod)
            .ok_or_else(|| TimeError::OutsideYears(format!("{} {hms}", self.to_iso())))
    }

    /// Whether the time of day is exactly midnight (a date-only value).
    pub fn is_midnight(self) -> bool {
        self.unix_us.rem_euclid(US_PER_DAY) == 0
    }

    pub fn seconds_since(self, earlier: UtcTime) -> f64 {
        (self.unix_us - earlier.unix_us) as f64 * 1e-6
    }

    /// This time plus `s` seconds, saturating at the ends of the range (for leases, cadences
    /// and other offsets the crate computes itself).
    pub fn plus_seconds(self, s: f64) -> UtcTime {
        UtcTime::from_unix_us(self.unix_us.saturating_add((s * 1e6).round() as i64))
    }

    /// This time plus `s` seconds; `None` if that leaves the years 0001–9999.
    pub fn checked_plus_seconds(self, s: f64) -> Option<UtcTime> {
        let us = s * 1e6;
        if !us.is_finite() {
            return None;
        }
        UtcTime::try_from_unix_us(self.unix_us.checked_add(us.round() as i64)?)
    }
}

fn parse_int(s: &str) -> Option<i64> {
    if s.is_empty() || !s.bytes().all(|b| b.is_ascii_digit()) {
        return None;
    }
    s.parse().ok()
}

fn parse_hms_fields(tm: &str) -> Option<(u32, u32, f64)> {
    let mut parts = tm.trim().split(':');
    let h = parse_int(parts.next()?)?;
    let mi = parse_int(parts.next()?)?;
    let s_text = parts.next().unwrap_or("0");
    if parts.next().is_some() {
        return None;
    }
    let int_part = s_text.split('.').next()?;
    if int_part.is_empty() || !s_text.bytes().all(|b| b.is_ascii_digit() || b == b'.') {
        return None;
    }
    let s: f64 = s_text.parse().ok()?;
    if h > 23 || mi > 59 || !(0.0..61.0).contains(&s) {
        return None;
    }
    Some((h as u32, mi as u32, s))
}

impl fmt::Display for UtcTime {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.to_iso())
    }
}

impl Serialize for UtcTime {
    fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        s.serialize_str(&self.to_iso())
    }
}

impl<'de> Deserialize<'de> for UtcTime {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        let text = String::deserialize(d)?;
        UtcTime::parse_iso(&text).map_err(serde::de::Error::custom)
    }
}

/// The range invariant: what is refused, what saturates, and that every time prints a stamp.
#[cfg(test)]
mod range_tests {
    use super::*;

    #[test]
    fn the_range_ends_are_the_first_and_last_microsecond_of_years_1_and_9999() {
        assert_eq!(UtcTime::MIN.to_iso(), "0001-01-01T00:00:00.000000Z");
        assert_eq!(UtcTime::MAX.to_iso(), "9999-12-31T23:59:59.999999Z");
        assert_eq!(UtcTime::MIN.unix_us(), days_from_civil(1, 1, 1) * US_PER_DAY);
        assert_eq!(UtcTime::MAX.unix_us(), days_from_civil(10000, 1, 1) * US_PER_DAY - 1);
        assert_eq!(UtcTime::parse_iso(&UtcTime::MAX.to_iso()), Ok(UtcTime::MAX));
    }

    #[test]
    fn times_past_the_range_are_refused_with_their_reason() {
        let leap_rollover = "9999-12-31T23:59:60.5";
        assert_eq!(UtcTime::parse_iso(leap_rollover), Err(TimeError::OutsideYears(leap_rollover.into())));
        // 60.9999996 s rounds to the next minute's first second, still inside the range.
        assert_eq!(
            UtcTime::parse_iso("2016-12-31T23:59:60.9999996").map(UtcTime::to_iso),
            Ok("2017-01-01T00:00:01.000000Z".to_string())
        );
        assert!(matches!(UtcTime::parse_iso("0000-06-01T00:00:00"), Err(TimeError::OutsideYears(_))));
        assert!(matches!(UtcTime::parse_iso("9999-02-30T00:00:00"), Err(TimeError::OutOfRange(_))));
        let first_second_tai = UtcTime::parse_iso("0001-01-01T00:00:05").unwrap();
        assert_eq!(UtcTime::from_scale(first_second_tai, TimeScale::Tai), None);
        assert_eq!(UtcTime::from_scale(first_second_tai, TimeScale::Utc), Some(first_second_tai));
        for mjd in [f64::NAN, f64::INFINITY, -1e300, -678_576.0, 2_973_484.0] {
            assert_eq!(UtcTime::from_mjd(mjd), None, "MJD {mjd}");
        }
        assert_eq!(UtcTime::from_mjd(-678_575.0), Some(UtcTime::MIN));
        assert_eq!(UtcTime::MAX.checked_plus_seconds(1e-6), None);
        assert_eq!(UtcTime::MAX.plus_seconds(10.0), UtcTime::MAX);
        assert_eq!(UtcTime::from_unix_us(i64::MIN), UtcTime::MIN);
        assert_eq!(UtcTime::try_from_unix_us(i64::MAX), None);
        let date = UtcTime::parse_iso("9999-12-31").unwrap();
        assert!(matches!(date.with_time_of_day("23:59:60.5"), Err(TimeError::OutsideYears(_))));
    }

    #[test]
    fn every_representable_time_gives_a_compact_stamp_of_four_digit_years() {
        for t in [UtcTime::MIN, UtcTime::MAX, UtcTime::from_unix_us(0), UtcTime::from_unix_us(-1)] {
            let stamp = t.to_compact();
            assert_eq!(stamp.len(), 16, "{stamp}");
            assert!(stamp.bytes().next().is_some_and(|b| b.is_ascii_digit()), "{stamp}");
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn iso_round_trip_and_mjd() {
        let t = UtcTime::parse_iso("2026-12-15T03:03:11.250Z").unwrap();
        assert_eq!(t.to_iso(), "2026-12-15T03:03:11.250000Z");
        assert_eq!(t.to_compact(), "20261215T030311Z");
        // MJD 51544.5 is 2000-01-01T12:00:00 UTC.
        let j2000 = UtcTime::parse_iso("2000-01-01T12:00:00").unwrap();
        assert!((j2000.mjd() - 51544.5).abs() < 1e-9);
        assert_eq!(UtcTime::from_mjd(51544.5), Some(j2000));
    }

    #[test]
    fn legacy_and_date_only_forms() {
        let t = UtcTime::parse_any_date("19/05/94").unwrap();
        assert_eq!(t.to_iso(), "1994-05-19T00:00:00.000000Z");
        assert!(t.is_midnight());
        let t2 = t.with_time_of_day("21:09:30.5").unwrap();
        assert_eq!(t2.to_iso(), "1994-05-19T21:09:30.500000Z");
        assert!(UtcTime::parse_any_date("1994-02-30").is_err());
        assert!(UtcTime::parse_any_date("yesterday").is_err());
        assert!(UtcTime::parse_iso("2020-01-01T25:00:00").is_err());
    }

    #[test]
    fn tai_and_tt_convert_with_leap_seconds() {
        let tai = UtcTime::parse_iso("2020-06-01T00:00:37").unwrap();
        assert_eq!(UtcTime::from_scale(tai, TimeScale::Tai).unwrap().to_iso(), "2020-06-01T00:00:00.000000Z");
        let tt = UtcTime::parse_iso("2020-06-01T00:01:09.184").unwrap();
        assert_eq!(UtcTime::from_scale(tt, TimeScale::Tt).unwrap().to_iso(), "2020-06-01T00:00:00.000000Z");
        let tai_1999 = UtcTime::parse_iso("1999-06-01T00:00:32").unwrap();
        assert_eq!(UtcTime::from_scale(tai_1999, TimeScale::Tai).unwrap().to_iso(), "1999-06-01T00:00:00.000000Z");
    }

    #[test]
    fn civil_conversion_matches_known_days() {
        assert_eq!(days_from_civil(1970, 1, 1), 0);
        assert_eq!(days_from_civil(2000, 3, 1), 11_017);
        for z in [-800_000i64, -1, 0, 1, 11_016, 20_000, 800_000] {
            let (y, m, d) = civil_from_days(z);
            assert_eq!(days_from_civil(y, m, d), z);
        }
    }
}
