//! Configuration: the TOML file an operator edits, checked strictly, resolved into per-stage settings.
//!
//! Two layers (ripgrep's LowArgs/HiArgs): `RawConfig` mirrors the file with `deny_unknown_fields`, so
//! a misspelt key is an error naming it and its line; `Config` is the resolved, range-checked value
//! that stages receive a piece of. `--set section.key=value` overrides are applied to the parsed
//! document before resolution, and a range error on an overridden key says so instead of naming a
//! line. This module reads no files itself except in `Config::load`.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::ephemeris::EphemerisSettings;
use crate::group::GroupConfig;
use crate::ingest::ReaderConfig;
use crate::pipeline::PipelineConfig;
use crate::preprocess::{Chain, PreprocessConfig};
use crate::train::eval::EvalConfig;
use crate::train::TrainConfig;

/// Where the configuration came from, for messages.
const DEFAULT_SEARCH: [&str; 2] = ["/etc/satd/satd.toml", "config/satd.toml"];

#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    #[error("cannot read config {path}: {source}")]
    Read { path: PathBuf, source: std::io::Error },
    #[error("config {origin}: {message}")]
    Syntax { origin: String, message: String },
    #[error("config {origin}: `{key}` {location}: {message}")]
    Invalid { origin: String, key: String, location: String, message: String },
    #[error("--set {text}: {message}")]
    BadOverride { text: String, message: String },
    #[error("no config file: --config not given, $SATD_CONFIG unset, and none of {tried:?} exists")]
    NotFound { tried: Vec<String> },
}

/// The file as written. Every section is optional and defaults to the documented values.
#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields, default)]
struct RawConfig {
    paths: RawPaths,
    drop: Vec<RawDrop>,
    ingest: RawIngest,
    group: RawGroup,
    daemon: RawDaemon,
    log: RawLog,
    /// Stage sections deserialise straight into the stage's own settings (each is
    /// `deny_unknown_fields` + `default`), so their docs live beside their fields.
    preprocess: PreprocessConfig,
    train: TrainConfig,
    eval: EvalConfig,
    output: RawOutput,
    /// Read only when `daemon.executor = "slurm"`.
    slurm: SlurmConfig,
    ephemeris: EphemerisSettings,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields, default)]
struct RawOutput {
    n_views: i64,
}

impl Default for RawOutput {
    fn default() -> Self {
        RawOutput { n_views: 24 }
    }
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields, default)]
struct RawPaths {
    state_dir: PathBuf,
    output_dir: PathBuf,
    quarantine_dir: Option<PathBuf>,
}

impl Default for RawPaths {
    fn default() -> Self {
        RawPaths {
            state_dir: PathBuf::from("/var/lib/satd"),
            output_dir: PathBuf::from("/var/lib/satd/output"),
            quarantine_dir: None,
        }
    }
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawDrop {
    path: PathBuf,
    #[serde(default)]
    mode: DropMode,
}

/// How a drop directory is observed.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum DropMode {
    /// inotify events, with the periodic rescan as the backstop.
    #[default]
    Watch,
    /// Periodic scanning only: for NFS/SMB mounts, which deliver no events.
    Poll,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields, default)]
struct RawIngest {
    target_keys: Vec<String>,
    settle_s: f64,
    rescan_interval_s: f64,
    time_disagreement_warn_s: f64,
    follow_links_outside: bool,
    max_frames_per_file: i64,
    max_header_cards: i64,
    max_header_kib: i64,
    max_gz_expansion: i64,
    max_decompressed_mib: i64,
}

impl Default for RawIngest {
    fn default() -> Self {
        let reader = ReaderConfig::default();
        RawIngest {
            target_keys: reader.target_keys,
            settle_s: 5.0,
            rescan_interval_s: 60.0,
            time_disagreement_warn_s: reader.time_disagreement_warn_s,
            follow_links_outside: false,
            max_frames_per_file: reader.limits.max_frames_per_file as i64,
            max_header_cards: reader.limits.max_header_cards as i64,
            max_header_kib: (reader.limits.max_header_bytes >> 10) as i64,
            max_gz_expansion: reader.limits.max_gz_expansion as i64,
            max_decompressed_mib: (reader.limits.max_decompressed_bytes >> 20) as i64,
        }
    }
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields, default)]
struct RawGroup {
    max_gap_s: f64,
    min_frames: i64,
    quiet_period_s: f64,
}

impl Default for RawGroup {
    fn default() -> Self {
        let group = GroupConfig::default();
        RawGroup { max_gap_s: group.max_gap_s, min_frames: group.min_frames as i64, quiet_period_s: 600.0 }
    }
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields, default)]
struct RawDaemon {
    max_concurrent_jobs: i64,
    max_attempts: i64,
    retry_backoff_s: f64,
    executor: Executor,
}

impl Default for RawDaemon {
    fn default() -> Self {
        RawDaemon { max_concurrent_jobs: 1, max_attempts: 3, retry_backoff_s: 60.0, executor: Executor::Local }
    }
}

/// Where a pass's preprocess + train runs.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Executor {
    /// On the daemon's own worker threads.
    #[default]
    Local,
    /// As a Slurm batch job (`sbatch` of `satd train-pass`, settings in `[slurm]`).
    Slurm,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields, default)]
struct RawLog {
    format: LogFormat,
    level: String,
}

impl Default for RawLog {
    fn default() -> Self {
        RawLog { format: LogFormat::Auto, level: "info".to_string() }
    }
}

/// How log lines are written.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum LogFormat {
    /// JSON when stdout is not a terminal (journald), human-readable otherwise.
    #[default]
    Auto,
    Json,
    Pretty,
}

/// One watched drop directory.
#[derive(Clone, Debug, PartialEq)]
pub struct DropDir {
    pub path: PathBuf,
    pub mode: DropMode,
}

/// Paths the daemon and the one-shot commands read and write.
#[derive(Clone, Debug, PartialEq)]
pub struct PathsConfig {
    pub state_dir: PathBuf,
    pub output_dir: PathBuf,
    pub quarantine_dir: PathBuf,
}

/// When files are taken from drop directories.
#[derive(Clone, Debug, PartialEq)]
pub struct WatchConfig {
    pub settle_s: f64,
    pub rescan_interval_s: f64,
    /// Whether a symbolic link in a drop folder may lead to a file outside every drop folder.
    pub follow_links_outside: bool,
}

/// The daemon's scheduling limits.
#[derive(Clone, Debug, PartialEq)]
pub struct DaemonConfig {
    pub max_concurrent_jobs: usize,
    pub max_attempts: u32,
    pub retry_backoff_s: f64,
    pub quiet_period_s: f64,
    pub executor: Executor,
}

#[derive(Clone, Debug, PartialEq)]
pub struct LogConfig {
    pub format: LogFormat,
    pub level: String,
}

/// `[slurm]`: how passes are submitted when `daemon.executor = "slurm"`. Every field has a
/// default; strings left empty are not passed to `sbatch`, so the cluster's defaults apply.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SlurmConfig {
    /// `--partition`; empty: the cluster's default partition.
    pub partition: String,
    /// `--time`, in any Slurm time format ("90", "1:30:00", "1-00:00:00"); empty: the partition's.
    pub time_limit: String,
    /// `--gpus`; 0 asks for none.
    pub gpus: u32,
    /// `--mem` (e.g. "8G"); empty: the cluster's default.
    pub mem: String,
    /// `--cpus-per-task` (training uses them all through rayon).
    pub cpus_per_task: u32,
    /// Further `sbatch` arguments, one per element (e.g. ["--account=astro", "--qos=night"]).
    pub extra_args: Vec<String>,
    /// Folder holding sbatch, squeue, sacct and scancel; empty: found on PATH.
    pub bin_dir: PathBuf,
    /// The satd binary the compute nodes run; empty: the daemon's own executable.
    pub satd_path: PathBuf,
    /// Seconds between squeue polls of a running job.
    pub poll_interval_s: f64,
}

impl Default for SlurmConfig {
    fn default() -> Self {
        SlurmConfig {
            partition: String::new(),
            time_limit: "02:00:00".to_string(),
            gpus: 0,
            mem: String::new(),
            cpus_per_task: 2,
            extra_args: Vec::new(),
            bin_dir: PathBuf::new(),
            satd_path: PathBuf::new(),
            poll_interval_s: 10.0,
        }
    }
}

impl SlurmConfig {
    /// The first field out of range, with the reason (the config layer adds the line).
    pub fn check(&self) -> Result<(), (&'static str, String)> {
        if !(self.poll_interval_s.is_finite() && (0.1..=3600.0).contains(&self.poll_interval_s)) {
            return Err(("poll_interval_s", format!("{} is out of range [0.1, 3600]", self.poll_interval_s)));
        }
        if !(1..=4096).contains(&self.cpus_per_task) {
            return Err(("cpus_per_task", format!("{} is out of range [1, 4096]", self.cpus_per_task)));
        }
        if self.gpus > 64 {
            return Err(("gpus", format!("{} is out of range [0, 64]", self.gpus)));
        }
        let time_ok = self.time_limit.chars().all(|c| c.is_ascii_digit() || c == ':' || c == '-');
        if !time_ok || self.time_limit.eq_ignore_ascii_case("infinite") {
            return Err((
                "time_limit",
                format!("'{}' is not a Slurm time (minutes, H:MM:SS, D-HH:MM:SS)", self.time_limit),
            ));
        }
        if let Some(bad) = self.extra_args.iter().find(|a| !a.starts_with('-')) {
            return Err(("extra_args", format!("'{bad}' is not an option (each element is one --flag=value)")));
        }
        Ok(())
    }
}

/// The resolved configuration. Stages receive their own piece.
#[derive(Clone, Debug)]
pub struct Config {
    /// Where it came from ("config/satd.toml", or "built-in defaults").
    pub origin: String,
    pub paths: PathsConfig,
    pub drops: Vec<DropDir>,
    pub reader: ReaderConfig,
    pub watch: WatchConfig,
    pub group: GroupConfig,
    pub daemon: DaemonConfig,
    pub log: LogConfig,
    pub preprocess: PreprocessConfig,
    pub train: TrainConfig,
    pub eval: EvalConfig,
    /// Novel views rendered per published version.
    pub n_views: usize,
    /// Batch-job settings for `daemon.executor = "slurm"`.
    pub slurm: SlurmConfig,
    /// Cameras from the orbit.
    pub ephemeris: EphemerisSettings,
}

/// A `--set section.key=value` override.
#[derive(Clone, Debug)]
pub struct Override {
    pub text: String,
    path: Vec<String>,
    value: toml::Value,
}

impl Override {
    /// Parses `section.key=value`; the value is TOML (`3`, `1.5`, `true`, `"x"`, `["a", "b"]`),
    /// and a bare word is taken as a string so `--set log.format=json` works without quotes.
    pub fn parse(text: &str) -> Result<Override, ConfigError> {
        let bad = |message: &str| ConfigError::BadOverride { text: text.to_string(), message: message.to_string() };
        let (key, value) = text.split_once('=').ok_or_else(|| bad("expected section.key=value"))?;
        let path: Vec<String> = key.trim().split('.').map(|s| s.trim().to_string()).collect();
        if path.len() < 2 || path.iter().any(|p| p.is_empty()) {
            return Err(bad("the key must be section.key, e.g. group.max_gap_s"));
        }
        let value_text = value.trim();
        let value = toml::from_str::<toml::Table>(&format!("v = {value_text}"))
            .ok()
            .and_then(|mut t| t.remove("v"))
            .unwrap_or_else(|| toml::Value::String(value_text.to_string()));
        Ok(Override { text: text.to_string(), path, value })
    }

    fn dotted(&self) -> String {
        self.path.join(".")
    }
}

/// Accumulates the context needed to name a key's line in range errors.
struct Checker<'a> {
    origin: &'a str,
    source: &'a str,
    overridden: Vec<String>,
}

impl Checker<'_> {
    fn location(&self, key: &str) -> String {
        if self.overridden.iter().any(|k| k == key) {
            return "(set by --set)".to_string();
        }
        match key_line(self.source, key) {
            Some(line) => format!("at line {line}"),
            None => "(default)".to_string(),
        }
    }

    fn invalid(&self, key: &str, message: impl Into<String>) -> ConfigError {
        ConfigError::Invalid {
            origin: self.origin.to_string(),
            key: key.to_string(),
            location: self.location(key),
            message: message.into(),
        }
    }

    fn range_f64(&self, key: &str, value: f64, min: f64, max: f64) -> Result<f64, ConfigError> {
        if value.is_finite() && (min..=max).contains(&value) {
            Ok(value)
        } else {
            Err(self.invalid(key, format!("{value} is out of range [{min}, {max}]")))
        }
    }

    fn range_int(&self, key: &str, value: i64, min: i64, max: i64) -> Result<i64, ConfigError> {
        if (min..=max).contains(&value) {
            Ok(value)
        } else {
            Err(self.invalid(key, format!("{value} is out of range [{min}, {max}]")))
        }
    }
}

/// 1-based line of a dotted key (`group.max_gap_s`, or `drop.0.path` for array tables) in the
/// source text, found through toml's spanned parser.
fn key_line(source: &str, dotted: &str) -> Option<usize> {
    use toml::de::{DeTable, DeValue};
    let doc = DeTable::parse(source).ok()?;
    let mut table: &DeTable = doc.get_ref();
    let parts: Vec<&str> = dotted.split('.').collect();
    let mut span = None;
    let mut idx = 0;
    while idx < parts.len() {
        let (key, value) = table.iter().find(|(k, _)| k.get_ref().as_ref() == parts[idx])?;
        span = Some(key.span());
        idx += 1;
        match value.get_ref() {
            DeValue::Table(t) => table = t,
            DeValue::Array(items) if idx < parts.len() => {
                let item_idx: usize = parts[idx].parse().ok()?;
                idx += 1;
                match items.get(item_idx)?.get_ref() {
                    DeValue::Table(t) => table = t,
                    _ => break,
                }
            }
            _ => break,
        }
    }
    let offset = span?.start;
    Some(source[..offset.min(source.len())].matches('\n').count() + 1)
}

/// Strips toml's multi-line error rendering down to its first line plus the caret context, which
/// already names the line and column.
fn syntax_message(err: &toml::de::Error) -> String {
    err.to_string().trim_end().to_string()
}

impl Config {
    /// The built-in defaults, as if from an empty file.
    pub fn defaults() -> Config {
        Config::from_toml_str("", "built-in defaults", &[]).expect("the built-in defaults are valid")
    }

    /// Which file `--config` resolves to: the flag, then `$SATD_CONFIG`, then the search list.
    pub fn locate(flag: Option<&Path>) -> Result<PathBuf, ConfigError> {
        if let Some(p) = flag {
            return Ok(p.to_path_buf());
        }
        if let Some(p) = std::env::var_os("SATD_CONFIG").filter(|p| !p.is_empty()) {
            return Ok(PathBuf::from(p));
        }
        DEFAULT_SEARCH
            .iter()
            .map(PathBuf::from)
            .find(|p| p.is_file())
            .ok_or_else(|| ConfigError::NotFound { tried: DEFAULT_SEARCH.iter().map(|s| s.to_string()).collect() })
    }

    pub fn load(path: &Path, overrides: &[Override]) -> Result<Config, ConfigError> {
        let source =
            std::fs::read_to_string(path).map_err(|source| ConfigError::Read { path: path.to_path_buf(), source })?;
        Config::from_toml_str(&source, &path.display().to_string(), overrides)
    }

    pub fn from_toml_str(source: &str, origin: &str, overrides: &[Override]) -> Result<Config, ConfigError> {
        let syntax =
            |e: toml::de::Error| ConfigError::Syntax { origin: origin.to_string(), message: syntax_message(&e) };
        // The file alone first, so unknown keys and type errors carry its line numbers.
        let mut raw: RawConfig = toml::from_str(source).map_err(syntax)?;
        if !overrides.is_empty() {
            let mut doc: toml::Table = toml::from_str(source).map_err(syntax)?;
            for ov in overrides {
                apply_override(&mut doc, ov)?;
            }
            raw = RawConfig::deserialize(toml::Value::Table(doc)).map_err(|e| ConfigError::BadOverride {
                text: overrides.iter().map(|o| o.text.as_str()).collect::<Vec<_>>().join(" "),
                message: e.to_string().trim().to_string(),
            })?;
        }
        let checker = Checker { origin, source, overridden: overrides.iter().map(Override::dotted).collect() };
        resolve(raw, &checker, origin)
    }

    /// The settings `pipeline::process_pass` needs; checkpoints go under the state directory.
    pub fn pipeline(&self) -> PipelineConfig {
        PipelineConfig {
            reader: self.reader.clone(),
            preprocess: self.preprocess.clone(),
            train: self.train.clone(),
            eval: self.eval.clone(),
            n_views: self.n_views,
            checkpoint_dir: Some(self.paths.state_dir.join("checkpoints")),
            known_cameras: None,
            ephemeris: self.ephemeris.clone(),
        }
    }

    /// Applies the global path flags (`--state-dir`, `--output-dir`, `--drop-dir`).
    pub fn with_paths(mut self, state_dir: Option<PathBuf>, output_dir: Option<PathBuf>, drops: &[PathBuf]) -> Config {
        if let Some(s) = state_dir {
            // The quarantine follows the state dir unless the file placed it explicitly elsewhere.
            if self.paths.quarantine_dir == self.paths.state_dir.join("quarantine") {
                self.paths.quarantine_dir = s.join("quarantine");
            }
            self.paths.state_dir = s;
        }
        if let Some(o) = output_dir {
            self.paths.output_dir = o;
        }
        if !drops.is_empty() {
            self.drops = drops.iter().map(|p| DropDir { path: p.clone(), mode: DropMode::Watch }).collect();
        }
        self
    }
}

fn apply_override(doc: &mut toml::Table, ov: &Override) -> Result<(), ConfigError> {
    let mut table = doc;
    for part in &ov.path[..ov.path.len() - 1] {
        let entry = table.entry(part.clone()).or_insert_with(|| toml::Value::Table(toml::Table::new()));
        table = entry.as_table_mut().ok_or_else(|| ConfigError::BadOverride {
            text: ov.text.clone(),
            message: format!("`{part}` is not a section"),
        })?;
    }
    let last = ov.path[ov.path.len() - 1].clone();
    table.insert(last, ov.value.clone());
    Ok(())
}

fn resolve(raw: RawConfig, c: &Checker, origin: &str) -> Result<Config, ConfigError> {
    let paths = PathsConfig {
        quarantine_dir: raw.paths.quarantine_dir.clone().unwrap_or_else(|| raw.paths.state_dir.join("quarantine")),
        state_dir: raw.paths.state_dir,
        output_dir: raw.paths.output_dir,
    };
    if paths.state_dir.as_os_str().is_empty() {
        return Err(c.invalid("paths.state_dir", "must not be empty"));
    }
    if paths.output_dir.as_os_str().is_empty() {
        return Err(c.invalid("paths.output_dir", "must not be empty"));
    }
    for (i, d) in raw.drop.iter().enumerate() {
        if d.path.as_os_str().is_empty() {
            return Err(c.invalid(&format!("drop.{i}.path"), "must not be empty"));
        }
    }
    let drops = raw.drop.into_iter().map(|d| DropDir { path: d.path, mode: d.mode }).collect();

    if raw.ingest.target_keys.is_empty() || raw.ingest.target_keys.iter().any(|k| k.trim().is_empty()) {
        return Err(c.invalid("ingest.target_keys", "needs at least one non-empty header keyword"));
    }
    if let Some(k) = raw.ingest.target_keys.iter().find(|k| k.len() > 8 && !k.starts_with("HIERARCH")) {
        return Err(c.invalid("ingest.target_keys", format!("'{k}' is longer than a FITS keyword (8 characters)")));
    }
    let reader = ReaderConfig {
        target_keys: raw.ingest.target_keys.iter().map(|k| k.trim().to_ascii_uppercase()).collect(),
        time_disagreement_warn_s: c.range_f64(
            "ingest.time_disagreement_warn_s",
            raw.ingest.time_disagreement_warn_s,
            0.0,
            86_400.0,
        )?,
        limits: crate::ingest::ReadLimits {
            max_frames_per_file: c.range_int(
                "ingest.max_frames_per_file",
                raw.ingest.max_frames_per_file,
                1,
                10_000_000,
            )? as u64,
            max_header_cards: c.range_int("ingest.max_header_cards", raw.ingest.max_header_cards, 36, 1_000_000)?
                as usize,
            max_header_bytes: (c.range_int("ingest.max_header_kib", raw.ingest.max_header_kib, 4, 1 << 20)? as u64)
                << 10,
            max_gz_expansion: c.range_int("ingest.max_gz_expansion", raw.ingest.max_gz_expansion, 2, 100_000)? as u64,
            max_decompressed_bytes: (c.range_int(
                "ingest.max_decompressed_mib",
                raw.ingest.max_decompressed_mib,
                1,
                1 << 20,
            )? as u64)
                << 20,
        },
        ..ReaderConfig::default()
    };
    let watch = WatchConfig {
        settle_s: c.range_f64("ingest.settle_s", raw.ingest.settle_s, 0.0, 3600.0)?,
        rescan_interval_s: c.range_f64("ingest.rescan_interval_s", raw.ingest.rescan_interval_s, 1.0, 86_400.0)?,
        follow_links_outside: raw.ingest.follow_links_outside,
    };
    let group = GroupConfig {
        max_gap_s: c.range_f64("group.max_gap_s", raw.group.max_gap_s, 1.0, 86_400.0)?,
        min_frames: c.range_int("group.min_frames", raw.group.min_frames, 1, 100_000)? as usize,
    };
    let daemon = DaemonConfig {
        max_concurrent_jobs: c.range_int("daemon.max_concurrent_jobs", raw.daemon.max_concurrent_jobs, 1, 64)? as usize,
        max_attempts: c.range_int("daemon.max_attempts", raw.daemon.max_attempts, 1, 100)? as u32,
        retry_backoff_s: c.range_f64("daemon.retry_backoff_s", raw.daemon.retry_backoff_s, 0.0, 86_400.0)?,
        quiet_period_s: c.range_f64("group.quiet_period_s", raw.group.quiet_period_s, 0.0, 7.0 * 86_400.0)?,
        executor: raw.daemon.executor,
    };
    if let Err((field, message)) = raw.slurm.check() {
        return Err(c.invalid(&format!("slurm.{field}"), message));
    }
    let level = raw.log.level.trim().to_ascii_lowercase();
    if !["error", "warn", "info", "debug", "trace"].contains(&level.as_str()) {
        return Err(
            c.invalid("log.level", format!("'{}' is not one of error, warn, info, debug, trace", raw.log.level))
        );
    }
    let preprocess = raw.preprocess;
    Chain::from_list(&preprocess.chain).map_err(|e| c.invalid("preprocess.chain", e.to_string()))?;
    if !(8..=8192).contains(&preprocess.size) {
        return Err(c.invalid("preprocess.size", format!("{} is out of range [8, 8192]", preprocess.size)));
    }
    if !(8..=100_000).contains(&preprocess.max_frames) {
        return Err(
            c.invalid("preprocess.max_frames", format!("{} is out of range [8, 100000]", preprocess.max_frames))
        );
    }
    for (key, value) in [
        ("preprocess.part_gap_px", preprocess.part_gap_px),
        ("preprocess.part_gap_fraction", preprocess.part_gap_fraction),
    ] {
        if !(value >= 0.0 && value.is_finite()) {
            return Err(c.invalid(key, format!("{value} must be a finite non-negative number")));
        }
    }
    let train = raw.train;
    if let Err(e) = train.validate() {
        // The trainer's message starts with the offending field's name; point at its line.
        let message = e.to_string();
        let field = message
            .trim_start_matches("invalid training configuration: ")
            .split_whitespace()
            .next()
            .unwrap_or("")
            .to_string();
        return Err(c.invalid(&format!("train.{field}"), message));
    }
    let n_views = c.range_int("output.n_views", raw.output.n_views, 1, 1000)? as usize;
    Ok(Config {
        preprocess,
        train,
        eval: raw.eval,
        n_views,
        slurm: raw.slurm,
        ephemeris: raw.ephemeris,
        origin: origin.to_string(),
        paths,
        drops,
        reader,
        watch,
        group,
        daemon,
        log: LogConfig { format: raw.log.format, level },
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn unknown_key_names_key_and_line() {
        let src = "[group]\nmax_gap_s = 100\nmax_gapp = 3\n";
        let err = Config::from_toml_str(src, "t.toml", &[]).unwrap_err().to_string();
        assert!(err.contains("max_gapp"), "{err}");
        assert!(err.contains("line 3"), "{err}");
    }

    #[test]
    fn out_of_range_names_key_and_line() {
        let src = "# comment\n[daemon]\n\nmax_concurrent_jobs = 0\n";
        let err = Config::from_toml_str(src, "t.toml", &[]).unwrap_err().to_string();
        assert!(err.contains("daemon.max_concurrent_jobs"), "{err}");
        assert!(err.contains("line 4"), "{err}");
        assert!(err.contains("out of range"), "{err}");
    }

    #[test]
    fn drop_array_key_lines() {
        let src = "[[drop]]\npath = \"/a\"\n[[drop]]\npath = \"\"\n";
        let err = Config::from_toml_str(src, "t.toml", &[]).unwrap_err().to_string();
        assert!(err.contains("drop.1.path") && err.contains("line 4"), "{err}");
    }

    #[test]
    fn overrides_apply_and_are_named() {
        let ov = [Override::parse("group.max_gap_s=42").unwrap(), Override::parse("log.format=json").unwrap()];
        let cfg = Config::from_toml_str("[group]\nmax_gap_s = 100\n", "t", &ov).unwrap();
        assert_eq!(cfg.group.max_gap_s, 42.0);
        assert_eq!(cfg.log.format, LogFormat::Json);
        let bad = [Override::parse("group.max_gap_s=-1").unwrap()];
        let err = Config::from_toml_str("", "t", &bad).unwrap_err().to_string();
        assert!(err.contains("set by --set"), "{err}");
        assert!(Override::parse("nodot=3").is_err());
        let unknown = [Override::parse("group.nope=3").unwrap()];
        assert!(Config::from_toml_str("", "t", &unknown).unwrap_err().to_string().contains("nope"));
    }

    #[test]
    fn stage_sections_reject_unknown_keys_and_bad_values() {
        let err = Config::from_toml_str("[train]\nrays_per_stepp = 3\n", "t", &[]).unwrap_err().to_string();
        assert!(err.contains("rays_per_stepp") && err.contains("line 2"), "{err}");
        let err = Config::from_toml_str("[train]\n\ntrain_resolution = 2\n", "t", &[]).unwrap_err().to_string();
        assert!(err.contains("train.train_resolution") && err.contains("line 3"), "{err}");
        let err = Config::from_toml_str("[preprocess]\nchain = [\"calibrate\", \"sharpenn\"]\n", "t", &[])
            .unwrap_err()
            .to_string();
        assert!(err.contains("preprocess.chain") && err.contains("sharpenn"), "{err}");
        let cfg =
            Config::from_toml_str("[train]\nmax_steps = 10\n", "t", &[Override::parse("train.field=mlp").unwrap()])
                .unwrap();
        assert_eq!(cfg.train.max_steps, 10);
        assert_eq!(cfg.train.field, crate::train::FieldKind::Mlp);
    }

    /// The shipped file parses, and documents every key of every stage section (as a setting or a
    /// commented-out default), so a new field cannot ship undocumented.
    #[test]
    fn shipped_config_parses_and_documents_every_key() {
        let src = include_str!("../config/satd.toml");
        Config::from_toml_str(src, "config/satd.toml", &[]).unwrap();
        let sections = [
            ("preprocess", toml::Value::try_from(PreprocessConfig::default()).unwrap()),
            ("train", toml::Value::try_from(TrainConfig::default()).unwrap()),
            ("eval", toml::Value::try_from(EvalConfig::default()).unwrap()),
            ("slurm", toml::Value::try_from(SlurmConfig::default()).unwrap()),
            ("ephemeris", toml::Value::try_from(EphemerisSettings::default()).unwrap()),
        ];
        for (section, value) in sections {
            let mut keys: Vec<String> = value.as_table().unwrap().keys().cloned().collect();
            if section == "train" {
                keys.push("lr_field".into()); // an Option, absent from the serialised defaults
                keys.retain(|k| k != "inject_nan_at_step");
            }
            if section == "ephemeris" {
                keys.push("tle_catalog".into()); // an Option too
            }
            let body =
                src.split(&format!("[{section}]")).nth(1).unwrap_or_else(|| panic!("no [{section}] in satd.toml"));
            let body = body.split("\n[").next().unwrap();
            for key in keys {
                let documented = body.lines().any(|l| {
                    let l = l.trim_start_matches('#').trim();
                    let l = l.strip_prefix("e.g. ").unwrap_or(l);
                    l.starts_with(&format!("{key} =")) || l.starts_with(&format!("{key}="))
                });
                assert!(documented, "config/satd.toml [{section}] does not document `{key}`");
            }
        }
    }

    /// Each commented `# key = value` line of the shipped file, uncommented on its own, is valid
    /// and leaves the configuration exactly as it was (it shows the built-in default); each
    /// `# e.g. key = value` line (a key unset by default) is valid.
    #[test]
    fn every_commented_default_is_valid_uncommented_and_is_the_default() {
        let src = include_str!("../config/satd.toml");
        let shipped = format!("{:?}", Config::from_toml_str(src, "t", &[]).unwrap());
        let lines: Vec<&str> = src.lines().collect();
        let (mut defaults, mut examples) = (0, 0);
        for (i, line) in lines.iter().enumerate() {
            let (body, example) = match (line.strip_prefix("# e.g. "), line.strip_prefix("# ")) {
                (Some(b), _) => (b, true),
                (None, Some(b)) => (b, false),
                _ => continue,
            };
            let Some((key, _)) = body.split_once(" = ") else { continue };
            if key.is_empty() || !key.chars().all(|c| c.is_ascii_lowercase() || c.is_ascii_digit() || c == '_') {
                continue;
            }
            let mut edited = lines.clone();
            edited[i] = body;
            let cfg = Config::from_toml_str(&edited.join("\n"), "t", &[])
                .unwrap_or_else(|e| panic!("line {}: `{body}` uncommented: {e}", i + 1));
            if example {
                examples += 1;
            } else {
                assert_eq!(format!("{cfg:?}"), shipped, "line {}: `{body}` is not the default", i + 1);
                defaults += 1;
            }
        }
        assert!(defaults > 80 && examples >= 4, "{defaults} defaults and {examples} examples found");
    }

    #[test]
    fn executor_is_local_unless_asked_and_slurm_keys_are_checked() {
        assert_eq!(Config::defaults().daemon.executor, Executor::Local);
        let src = "[daemon]\nexecutor = \"slurm\"\n[slurm]\npartition = \"gpu\"\ngpus = 1\n";
        let cfg = Config::from_toml_str(src, "t", &[]).unwrap();
        assert_eq!((cfg.daemon.executor, cfg.slurm.partition.as_str(), cfg.slurm.gpus), (Executor::Slurm, "gpu", 1));
        let err = Config::from_toml_str("[daemon]\nexecutor = \"pbs\"\n", "t", &[]).unwrap_err().to_string();
        assert!(err.contains("pbs") && err.contains("line 2"), "{err}");
        let err = Config::from_toml_str("[slurm]\n\ntime_limit = \"soon\"\n", "t", &[]).unwrap_err().to_string();
        assert!(err.contains("slurm.time_limit") && err.contains("line 3"), "{err}");
    }

    #[test]
    fn defaults_are_valid() {
        let cfg = Config::defaults();
        assert_eq!(cfg.paths.quarantine_dir, PathBuf::from("/var/lib/satd/quarantine"));
        assert_eq!(cfg.daemon.max_concurrent_jobs, 1);
    }

    #[test]
    fn slurm_defaults_check_and_bad_values_are_named() {
        assert!(SlurmConfig::default().check().is_ok());
        let bad = SlurmConfig { time_limit: "two hours".into(), ..SlurmConfig::default() };
        assert_eq!(bad.check().unwrap_err().0, "time_limit");
        let bad = SlurmConfig { extra_args: vec!["astro".into()], ..SlurmConfig::default() };
        assert_eq!(bad.check().unwrap_err().0, "extra_args");
        let bad = SlurmConfig { poll_interval_s: 0.0, ..SlurmConfig::default() };
        assert_eq!(bad.check().unwrap_err().0, "poll_interval_s");
    }
}
