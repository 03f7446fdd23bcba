//! Frames into passes: by target, then by time, with pass ids that are safe to use as paths.
//!
//! A pass is the frames of one target whose consecutive timestamps are at most
//! [`GroupConfig::max_gap_s`] apart. [`into_passes`] is a pure function of its input
//! *set*: the order in which frames arrived never changes the result, so the daemon can regroup the
//! whole catalog after every ingest and get the same passes back. Frames that cannot join a pass
//! (no timestamp, no target, the same content twice) come back as [`Rejected`] values with a reason;
//! nothing here panics on header data, reads files, or reads a clock.
//!
//! This module deliberately does not decide when a pass is *ready* (that needs a clock and is the
//! daemon's job), nor keep pass ids stable across regroupings when a late frame moves a pass's
//! start (that needs the previous grouping and is the catalog's job, see
//! `catalog::Catalog::apply_grouping`).

use std::collections::{BTreeMap, HashMap};
use std::fmt;

use serde::{Deserialize, Deserializer, Serialize, Serializer};
use sha2::{Digest, Sha256};

use crate::time::UtcTime;

/// Settings of the grouping stage.
#[derive(Clone, Debug, PartialEq)]
pub struct GroupConfig {
    /// Largest gap in seconds between consecutive frames of one target that still belong to the
    /// same pass. A gap of exactly this length joins; anything longer starts a new pass. Values
    /// below 1 s are treated as 1 s, because pass ids carry whole seconds and two passes of one
    /// target must never share an id. Default 300 s.
    pub max_gap_s: f64,
    /// Fewest frames a pass needs to be processed. Smaller passes are still passes (so a late frame
    /// can complete them) but carry `too_few_frames = true`, which the catalog records as status
    /// `insufficient`. Default 3.
    pub min_frames: usize,
}

impl Default for GroupConfig {
    fn default() -> Self {
        GroupConfig { max_gap_s: 300.0, min_frames: 3 }
    }
}

/// A configuration value out of range.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum GroupConfigError {
    #[error("group.max_gap_s = {0} must be a finite number of seconds ≥ 1 (pass ids carry whole seconds)")]
    MaxGap(f64),
    #[error("group.min_frames = 0 must be at least 1")]
    MinFrames,
}

impl GroupConfig {
    /// Range checks for `satd validate`; [`into_passes`] itself clamps instead of failing.
    pub fn validate(&self) -> Result<(), GroupConfigError> {
        if !self.max_gap_s.is_finite() || self.max_gap_s < 1.0 {
            return Err(GroupConfigError::MaxGap(self.max_gap_s));
        }
        if self.min_frames == 0 {
            return Err(GroupConfigError::MinFrames);
        }
        Ok(())
    }

    /// The gap that splits passes, in whole microseconds (integer comparison keeps "exactly
    /// `max_gap_s`" exact). NaN and values below 1 s become 1 s; see [`GroupConfig::max_gap_s`].
    fn max_gap_us(&self) -> i64 {
        let s = if self.max_gap_s.is_nan() { 1.0 } else { self.max_gap_s.max(1.0) };
        // Far beyond any real pass; keeps the conversion to i64 from saturating oddly.
        (s.min(1e12) * 1e6).round() as i64
    }
}

/// What grouping needs to know about one catalogued frame.
#[derive(Clone, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct GroupInput {
    /// The catalog's frame id; unique per frame.
    pub frame_id: i64,
    /// Content key: two frames with the same key are the same exposure stored twice. The catalog
    /// uses the file's SHA-256, with `#<frame_in_file>` appended for frames after the first of a
    /// multi-frame file (SER).
    pub sha256: String,
    /// Target exactly as the header gave it (untrusted).
    pub target: Option<String>,
    pub time: Option<UtcTime>,
}

/// Why a frame is in no pass.
#[derive(Clone, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum RejectReason {
    /// No usable timestamp in the header or sidecar.
    NoTime,
    /// No target keyword (or an empty one) in the header or sidecar.
    NoTarget,
    /// The same content as an earlier frame (the lowest frame id is kept).
    Duplicate { of: i64 },
}

impl fmt::Display for RejectReason {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            RejectReason::NoTime => f.write_str("no usable observation time in the header"),
            RejectReason::NoTarget => f.write_str("no target in the header"),
            RejectReason::Duplicate { of } => write!(f, "duplicate of frame {of}"),
        }
    }
}

impl Serialize for RejectReason {
    fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        s.collect_str(self)
    }
}

/// A frame that joined no pass, and why.
#[derive(Clone, Debug, PartialEq, Eq, Serialize)]
pub struct Rejected {
    pub frame_id: i64,
    pub reason: RejectReason,
}

/// The frames of one target in one pass over the site.
#[derive(Clone, Debug, PartialEq, Eq, Serialize)]
pub struct Pass {
    /// `<target>-<YYYYMMDDTHHMMSSZ>` of the first frame.
    pub id: PassId,
    /// The sanitised target, safe as a single path component.
    pub target: String,
    /// Time of the first frame.
    pub start: UtcTime,
    /// Time of the last frame.
    pub end: UtcTime,
    /// Member frames in time order, ties broken by frame id.
    pub frame_ids: Vec<i64>,
    /// Fewer than [`GroupConfig::min_frames`] frames: kept as a pass so a late frame can complete
    /// it, but not to be processed ("insufficient data").
    pub too_few_frames: bool,
}

impl Pass {
    pub fn n_frames(&self) -> usize {
        self.frame_ids.len()
    }
}

/// The result of grouping: every input frame is in exactly one pass or in `rejected`.
#[derive(Clone, Debug, Default, PartialEq, Eq, Serialize)]
pub struct Grouping {
    /// Sorted by (target, start).
    pub passes: Vec<Pass>,
    /// Sorted by frame id.
    pub rejected: Vec<Rejected>,
}

/// Groups frames into passes. Pure and order-independent: any permutation of `frames` gives the
/// same `Grouping`.
///
/// Steps: (1) frames sharing a content key keep the lowest frame id, the rest are rejected as
/// duplicates; (2) frames without time or target are rejected; (3) the rest are split by
/// [`pass_target`], the *sanitised* target (two header spellings that sanitise alike would
/// otherwise produce the same pass id), sorted by (time, frame id) and cut wherever consecutive times are more than
/// `max_gap_s` apart.
pub fn into_passes(frames: &[GroupInput], cfg: &GroupConfig) -> Grouping {
    let mut sorted: Vec<&GroupInput> = frames.iter().collect();
    // Sorting on the whole value first makes every later "first wins" rule independent of arrival
    // order, even for the degenerate case of one frame id given twice.
    sorted.sort();
    sorted.dedup_by(|b, a| a.frame_id == b.frame_id);

    let mut rejected = Vec::new();
    let mut first_with_key: HashMap<&str, i64> = HashMap::new();
    let mut by_target: BTreeMap<String, Vec<(UtcTime, i64)>> = BTreeMap::new();
    for f in sorted {
        // Ascending frame id, so the first frame seen with a key is the one kept.
        if let Some(&of) = first_with_key.get(f.sha256.as_str()) {
            rejected.push(Rejected { frame_id: f.frame_id, reason: RejectReason::Duplicate { of } });
            continue;
        }
        first_with_key.insert(&f.sha256, f.frame_id);
        let Some(time) = f.time else {
            rejected.push(Rejected { frame_id: f.frame_id, reason: RejectReason::NoTime });
            continue;
        };
        match f.target.as_deref().and_then(pass_target) {
            Some(t) => by_target.entry(t).or_default().push((time, f.frame_id)),
            None => rejected.push(Rejected { frame_id: f.frame_id, reason: RejectReason::NoTarget }),
        }
    }

    let max_gap_us = cfg.max_gap_us();
    let mut passes = Vec::new();
    for (target, mut members) in by_target {
        members.sort();
        let mut run: Vec<(UtcTime, i64)> = Vec::new();
        for m in members {
            if let Some(&(last, _)) = run.last() {
                if m.0.unix_us().saturating_sub(last.unix_us()) > max_gap_us {
                    passes.push(make_pass(&target, std::mem::take(&mut run), cfg));
                }
            }
            run.push(m);
        }
        if !run.is_empty() {
            passes.push(make_pass(&target, run, cfg));
        }
    }
    rejected.sort_by_key(|r| r.frame_id);
    Grouping { passes, rejected }
}

fn make_pass(target: &str, run: Vec<(UtcTime, i64)>, cfg: &GroupConfig) -> Pass {
    // `run` is non-empty by construction in `into_passes`.
    let start = run[0].0;
    let end = run[run.len() - 1].0;
    Pass {
        id: PassId::new(target, start),
        target: target.to_string(),
        start,
        end,
        too_few_frames: run.len() < cfg.min_frames,
        frame_ids: run.into_iter().map(|(_, id)| id).collect(),
    }
}

/// The target a frame's passes are filed under: [`sanitize_target`] of the header value, or `None`
/// for a blank one. A value with any non-ASCII character ("Космос-2553") also gets `-` and 8 hex
/// digits of its SHA-256 ("Kosmos-2553-1f0e5a3c"): transliteration keeps the name readable, the
/// tag keeps apart satellites whose names differ only where it loses information ("Космос-2553"
/// and "Союз-2553" once both became "2553"). A value of which nothing survives becomes
/// `unknown-<tag>`.
pub fn pass_target(raw: &str) -> Option<String> {
    let raw = raw.trim();
    if raw.is_empty() {
        return None;
    }
    let target = sanitize_target(raw);
    if raw.is_ascii() && !(target == UNKNOWN_TARGET && raw != UNKNOWN_TARGET) {
        return Some(target);
    }
    let digest = Sha256::digest(raw.as_bytes());
    let tag: String = digest[..4].iter().map(|b| format!("{b:02x}")).collect();
    // Room for the tag within MAX_TARGET_LEN; only ASCII is left, so any byte is a boundary.
    let base = target[..target.len().min(MAX_TARGET_LEN - tag.len() - 1)].trim_end_matches(['_', '-']);
    let base = if base.is_empty() { UNKNOWN_TARGET } else { base };
    Some(format!("{base}-{tag}"))
}

/// The Latin spelling of a letter of the Cyrillic, Greek or accented Latin alphabets (as
/// satellite names in those scripts are usually romanised), or `None` for any other character.
fn transliterate(c: char) -> Option<&'static str> {
    const TABLE: &[(char, &str)] = &[
        ('а', "a"),
        ('б', "b"),
        ('в', "v"),
        ('г', "g"),
        ('д', "d"),
        ('е', "e"),
        ('ё', "e"),
        ('ж', "zh"),
        ('з', "z"),
        ('и', "i"),
        ('й', "y"),
        ('к', "k"),
        ('л', "l"),
        ('м', "m"),
        ('н', "n"),
        ('о', "o"),
        ('п', "p"),
        ('р', "r"),
        ('с', "s"),
        ('т', "t"),
        ('у', "u"),
        ('ф', "f"),
        ('х', "kh"),
        ('ц', "ts"),
        ('ч', "ch"),
        ('ш', "sh"),
        ('щ', "shch"),
        ('ъ', ""),
        ('ы', "y"),
        ('ь', ""),
        ('э', "e"),
        ('ю', "yu"),
        ('я', "ya"),
        ('і', "i"),
        ('ї', "yi"),
        ('є', "ye"),
        ('ґ', "g"),
        ('α', "a"),
        ('β', "b"),
        ('γ', "g"),
        ('δ', "d"),
        ('ε', "e"),
        ('ζ', "z"),
        ('η', "i"),
        ('θ', "th"),
        ('ι', "i"),
        ('κ', "k"),
        ('λ', "l"),
        ('μ', "m"),
        ('ν', "n"),
        ('ξ', "x"),
        ('ο', "o"),
        ('π', "p"),
        ('ρ', "r"),
        ('σ', "s"),
        ('ς', "s"),
        ('τ', "t"),
        ('υ', "y"),
        ('φ', "f"),
        ('χ', "ch"),
        ('ψ', "ps"),
        ('ω', "o"),
        ('ά', "a"),
        ('έ', "e"),
        ('ή', "i"),
        ('ί', "i"),
        ('ό', "o"),
        ('ύ', "y"),
        ('ώ', "o"),
        ('à', "a"),
        ('á', "a"),
        ('â', "a"),
        ('ã', "a"),
        ('ä', "a"),
        ('å', "a"),
        ('æ', "ae"),
        ('ç', "c"),
        ('è', "e"),
        ('é', "e"),
        ('ê', "e"),
        ('ë', "e"),
        ('ì', "i"),
        ('í', "i"),
        ('î', "i"),
        ('ï', "i"),
        ('ñ', "n"),
        ('ò', "o"),
        ('ó', "o"),
        ('ô', "o"),
        ('õ', "o"),
        ('ö', "o"),
        ('ø', "o"),
        ('ù', "u"),
        ('ú', "u"),
        ('û', "u"),
        ('ü', "u"),
        ('ý', "y"),
        ('ÿ', "y"),
        ('ß', "ss"),
    ];
    let lower = c.to_lowercase().next()?;
    TABLE.iter().find(|(k, _)| *k == lower).map(|(_, v)| *v)
}

/// Longest sanitised target, in bytes. Leaves room for the `-YYYYMMDDTHHMMSSZ` suffix and a
/// version folder well inside any filesystem's 255-byte name limit.
pub const MAX_TARGET_LEN: usize = 64;

/// Target used when nothing printable survives sanitising.
pub const UNKNOWN_TARGET: &str = "unknown";

/// Turns an untrusted header target into a single, safe path component.
///
/// Keeps ASCII letters, digits, `_` and `-`; spells Cyrillic, Greek and accented Latin letters in
/// Latin; every other character (`/`, `\`, `.`, spaces, control characters, NUL, other
/// non-ASCII) becomes `_`; runs of `_` collapse to one; leading and trailing
/// `_`/`-` are trimmed (a leading `-` would read as a command-line flag); the result is cut to
/// [`MAX_TARGET_LEN`] bytes. An empty result becomes [`UNKNOWN_TARGET`]. Since `.` never survives,
/// the result can never be `.`, `..`, an absolute path or contain a separator.
pub fn sanitize_target(raw: &str) -> String {
    let mut out = String::with_capacity(raw.len().min(MAX_TARGET_LEN * 2));
    for c in raw.chars() {
        if let Some(latin) = transliterate(c) {
            // An upper-case letter stays upper case in its first Latin letter ("Космос" → "Kosmos").
            let mut letters = latin.chars();
            if let Some(first) = letters.next() {
                out.push(if c.is_uppercase() { first.to_ascii_uppercase() } else { first });
                out.extend(letters);
            }
            continue;
        }
        let c = if c.is_ascii_alphanumeric() || c == '-' || c == '_' { c } else { '_' };
        if c == '_' && out.ends_with('_') {
            continue;
        }
        out.push(c);
        if out.len() > MAX_TARGET_LEN * 2 {
            // Enough to fill the limit after trimming; the rest of a huge header value is noise.
            break;
        }
    }
    let trim = |s: &str| s.trim_matches(|c| c == '_' || c == '-').to_string();
    let mut out = trim(&out);
    if out.len() > MAX_TARGET_LEN {
        // Only ASCII is left, so any byte index is a character boundary.
        out = trim(&out[..MAX_TARGET_LEN]);
    }
    if out.is_empty() {
        UNKNOWN_TARGET.to_string()
    } else {
        out
    }
}

/// A pass id, `<sanitised target>-<YYYYMMDDTHHMMSSZ>`. Only [`into_passes`] and [`PassId::parse`]
/// make one, so every `PassId` is a safe single path component.
#[derive(Clone, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct PassId(String);

/// Why a string is not a pass id.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum PassIdError {
    #[error("'{0}' is not a pass id: expected <target>-<YYYYMMDDTHHMMSSZ>, e.g. ISS-20261215T031500Z")]
    Form(String),
    #[error("'{0}' is not a pass id: its target part is not in sanitised form (letters, digits, '_' and '-', at most {MAX_TARGET_LEN} bytes)")]
    Target(String),
    #[error("'{0}' is not a pass id: its time stamp names no real UTC second")]
    Stamp(String),
}

/// Length of `-YYYYMMDDTHHMMSSZ`.
const STAMP_SUFFIX_LEN: usize = 17;

impl PassId {
    /// The id of a pass of `target` (already sanitised) starting at `start`.
    pub fn new(target: &str, start: UtcTime) -> PassId {
        PassId(format!("{target}-{}", start.to_compact()))
    }

    /// Validates an id given on the command line (`satd reprocess PASS_ID`): accepts exactly the
    /// strings [`PassId::new`] produces for sanitised targets and four-digit years.
    pub fn parse(text: &str) -> Result<PassId, PassIdError> {
        let form = || PassIdError::Form(text.to_string());
        if !text.is_ascii() || text.len() <= STAMP_SUFFIX_LEN {
            return Err(form());
        }
        let (target, suffix) = text.split_at(text.len() - STAMP_SUFFIX_LEN);
        let s = suffix.as_bytes();
        let digits = |r: std::ops::Range<usize>| s[r].iter().all(u8::is_ascii_digit);
        if s[0] != b'-' || !digits(1..9) || s[9] != b'T' || !digits(10..16) || s[16] != b'Z' {
            return Err(form());
        }
        if target.is_empty() || sanitize_target(target) != target {
            return Err(PassIdError::Target(text.to_string()));
        }
        let num = |a: usize, b: usize| suffix[a..b].parse::<u32>().unwrap_or(u32::MAX);
        let time =
            UtcTime::from_civil(num(1, 5) as i64, num(5, 7), num(7, 9), num(10, 12), num(12, 14), num(14, 16) as f64);
        // Seconds must be 00–59: to_compact never writes 60, so such an id cannot name a pass.
        match time {
            Some(t) if num(14, 16) < 60 && t.to_compact() == suffix[1..] => Ok(PassId(text.to_string())),
            _ => Err(PassIdError::Stamp(text.to_string())),
        }
    }

    pub fn as_str(&self) -> &str {
        &self.0
    }

    /// The sanitised target part.
    pub fn target(&self) -> &str {
        &self.0[..self.0.len() - STAMP_SUFFIX_LEN]
    }
}

impl fmt::Display for PassId {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.0)
    }
}

impl std::str::FromStr for PassId {
    type Err = PassIdError;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        PassId::parse(s)
    }
}

impl<'de> Deserialize<'de> for PassId {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        let text = String::deserialize(d)?;
        PassId::parse(&text).map_err(serde::de::Error::custom)
    }
}

impl Serialize for PassId {
    fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        s.serialize_str(&self.0)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn t(s: &str) -> UtcTime {
        UtcTime::parse_iso(s).unwrap()
    }

    fn frame(id: i64, target: &str, time: &str) -> GroupInput {
        GroupInput { frame_id: id, sha256: format!("h{id}"), target: Some(target.into()), time: Some(t(time)) }
    }

    #[test]
    fn a_gap_of_exactly_max_gap_joins_and_one_microsecond_more_splits() {
        let cfg = GroupConfig { max_gap_s: 300.0, min_frames: 1 };
        let joined = [frame(1, "ISS", "2026-01-01T00:00:00"), frame(2, "ISS", "2026-01-01T00:05:00")];
        let g = into_passes(&joined, &cfg);
        assert_eq!(g.passes.len(), 1);
        assert_eq!(g.passes[0].frame_ids, vec![1, 2]);
        assert_eq!(g.passes[0].id.as_str(), "ISS-20260101T000000Z");

        let split = [frame(1, "ISS", "2026-01-01T00:00:00"), frame(2, "ISS", "2026-01-01T00:05:00.000001")];
        let g = into_passes(&split, &cfg);
        assert_eq!(g.passes.len(), 2);
        assert_eq!(g.passes[1].id.as_str(), "ISS-20260101T000500Z");
        assert_eq!(
            (g.passes[1].start, g.passes[1].end),
            (t("2026-01-01T00:05:00.000001"), t("2026-01-01T00:05:00.000001"))
        );
    }

    #[test]
    fn sub_second_max_gap_is_clamped_so_ids_stay_unique() {
        let cfg = GroupConfig { max_gap_s: 0.1, min_frames: 1 };
        assert_eq!(cfg.validate(), Err(GroupConfigError::MaxGap(0.1)));
        let frames = [frame(1, "A", "2026-01-01T00:00:00.1"), frame(2, "A", "2026-01-01T00:00:00.9")];
        let g = into_passes(&frames, &cfg);
        assert_eq!(g.passes.len(), 1, "0.8 s apart is within the 1 s floor");
    }

    #[test]
    fn short_passes_are_flagged_and_missing_fields_rejected() {
        let cfg = GroupConfig::default();
        let mut frames = vec![frame(1, "A", "2026-01-01T00:00:00"), frame(2, "A", "2026-01-01T00:00:10")];
        frames.push(GroupInput { frame_id: 3, sha256: "x".into(), target: None, time: Some(t("2026-01-01T00:00:20")) });
        frames.push(GroupInput { frame_id: 4, sha256: "y".into(), target: Some("A".into()), time: None });
        frames.push(GroupInput {
            frame_id: 5,
            sha256: "z".into(),
            target: Some("  ".into()),
            time: Some(t("2026-01-01T00:00:20")),
        });
        frames.push(GroupInput {
            frame_id: 6,
            sha256: "h1".into(),
            target: Some("A".into()),
            time: Some(t("2026-01-01T00:00:30")),
        });
        let g = into_passes(&frames, &cfg);
        assert_eq!(g.passes.len(), 1);
        assert!(g.passes[0].too_few_frames);
        let reasons: Vec<(i64, String)> = g.rejected.iter().map(|r| (r.frame_id, r.reason.to_string())).collect();
        assert_eq!(
            reasons,
            vec![
                (3, "no target in the header".to_string()),
                (4, "no usable observation time in the header".to_string()),
                (5, "no target in the header".to_string()),
                (6, "duplicate of frame 1".to_string()),
            ]
        );
    }

    #[test]
    fn sanitize_examples() {
        for (raw, want) in [
            ("ISS (ZARYA)", "ISS_ZARYA"),
            ("NORAD 25544", "NORAD_25544"),
            ("../../etc/passwd", "etc_passwd"),
            ("/abs/path", "abs_path"),
            ("..", "unknown"),
            (".", "unknown"),
            ("", "unknown"),
            ("\0", "unknown"),
            ("--rm -rf", "rm_-rf"),
            ("Ünïcødé", "Unicode"),
            ("Космос-2553", "Kosmos-2553"),
            ("Союз МС-24", "Soyuz_MS-24"),
            ("Ωμέγα ☄ 7", "Omega_7"),
            ("a\\b", "a_b"),
        ] {
            assert_eq!(sanitize_target(raw), want, "sanitising {raw:?}");
        }
        assert_eq!(sanitize_target(&"x".repeat(500)).len(), MAX_TARGET_LEN);
    }

    #[test]
    fn targets_that_sanitise_to_nothing_stay_apart() {
        assert_eq!(pass_target("  "), None);
        assert_eq!(pass_target(" ISS (ZARYA) ").as_deref(), Some("ISS_ZARYA"));
        assert_eq!(pass_target("unknown").as_deref(), Some("unknown"));
        // Tags from Python: hashlib.sha256("Спутник".encode()).hexdigest()[:8], and for "Молния".
        let a = pass_target("Спутник").unwrap();
        let b = pass_target("Молния").unwrap();
        assert_eq!((a.as_str(), b.as_str()), ("Sputnik-13e9175c", "Molniya-16d12526"));
        // Names that once both became "2553", from hashlib.sha256(name.encode()).hexdigest()[:8].
        assert_eq!(pass_target("Космос-2553").as_deref(), Some("Kosmos-2553-68944a59"));
        assert_eq!(pass_target("Союз-2553").as_deref(), Some("Soyuz-2553-fd296391"));
        assert_eq!(pass_target("☄☄").as_deref(), Some("unknown-f2670bcb"));
        let long = pass_target(&format!("Ж{}", "x".repeat(200))).unwrap();
        assert_eq!(long.len(), MAX_TARGET_LEN, "{long}");
        for t in [&a, &b] {
            assert_eq!(&sanitize_target(t), t, "still a sanitised target");
        }
        let frames = [
            GroupInput {
                frame_id: 1,
                sha256: "a".into(),
                target: Some("Спутник".into()),
                time: Some(t("2026-01-01T00:00:00")),
            },
            GroupInput {
                frame_id: 2,
                sha256: "b".into(),
                target: Some("Молния".into()),
                time: Some(t("2026-01-01T00:00:10")),
            },
        ];
        assert_eq!(into_passes(&frames, &GroupConfig::default()).passes.len(), 2);
    }

    #[test]
    fn pass_id_parse_accepts_what_new_makes_and_nothing_else() {
        let id = PassId::new("ISS_ZARYA", t("2026-12-15T03:15:00.5"));
        assert_eq!(id.as_str(), "ISS_ZARYA-20261215T031500Z");
        assert_eq!(PassId::parse(id.as_str()), Ok(id.clone()));
        assert_eq!(id.target(), "ISS_ZARYA");
        assert!(PassId::parse("a-b-20261215T031500Z").is_ok());
        for bad in [
            "",
            "ISS",
            "-20261215T031500Z",
            "../x-20261215T031500Z",
            "ISS-20261315T031500Z",
            "ISS-20261215T031560Z",
            "ISS-20260230T000000Z",
            "ISS-20261215T031500",
            "ISS_-20261215T031500Z",
            "ISS-20261215t031500Z",
            "IS S-20261215T031500Z",
            "ISS-2026121xT031500Z",
        ] {
            assert!(PassId::parse(bad).is_err(), "{bad:?} must be rejected");
        }
    }
}
