//! Publishing: a finished version folder moves from staging into the output tree,
//! atomically, so a reader of `<output>/<target>/<pass_id>/` sees whole versions or none.
//!
//! The protocol, in order: the pipeline fills `<output>/<target>/<pass_id>/.staging-v<N>-<pid>/`
//! (same folder as the final version, so the same filesystem and `rename(2)` is atomic);
//! [`publish_version`] writes `manifest.json` into it, fsyncs every file and folder of it, renames
//! it to `v<N>` (refusing to replace an existing version), fsyncs the pass folder, then points
//! `latest` at `v<N>` by creating a symlink under a temporary name and renaming it over `latest`
//! (readers never see `latest` missing or dangling). A crash at any moment leaves at worst a
//! `.staging-*` or `.latest-*` leftover, or a `latest` one version behind, which
//! [`recover_output_tree`] puts right at start-up; the `v<N>` folders are only ever complete.
//!
//! Every path component comes from a [`PassId`] (sanitised by `group`) and a target that is checked
//! again here, so a header `OBJECT = '../../x'` cannot name a folder outside the output tree.
//!
//! This module deliberately does not run the pipeline, choose version numbers (the caller takes
//! them from the catalog and [`highest_version_on_disk`]), or touch the catalog: recording a
//! publication is the daemon's step after this one succeeds.

use std::collections::BTreeMap;
use std::fs;
use std::io::{self, Write};
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::durable::crash_point;
use crate::group::{sanitize_target, PassId};

/// Prefix of staging folders inside a pass folder; hidden, so nothing lists them as versions.
pub const STAGING_PREFIX: &str = ".staging-";
/// Prefix of the temporary symlink that is renamed over `latest`.
const LATEST_TMP_PREFIX: &str = ".latest-";
/// The symlink to the newest version.
pub const LATEST: &str = "latest";
/// The manifest's file name inside a version folder.
pub const MANIFEST_FILE: &str = "manifest.json";
/// Version of the manifest's layout; bump when a field changes meaning.
pub const MANIFEST_SCHEMA: u32 = 1;

/// Why a publication failed. Nothing half-done is visible after any of these: at worst a staging
/// folder stays behind for [`recover_output_tree`].
#[derive(Debug, thiserror::Error)]
pub enum PublishError {
    #[error("target '{0}' is not a safe folder name (expected the sanitised form of the pass id)")]
    UnsafeTarget(String),
    #[error("pass {pass_id}: target '{target}' is not the pass id's target '{expected}'")]
    TargetMismatch { pass_id: String, target: String, expected: String },
    #[error("{}: a version folder of this name already exists; published versions are never replaced", .0.display())]
    VersionExists(PathBuf),
    #[error("staging folder {}: {reason}", .path.display())]
    Staging { path: PathBuf, reason: String },
    #[error("{}: {what}: {source}", .path.display())]
    Io { path: PathBuf, what: &'static str, source: io::Error },
    #[error("manifest of pass {pass_id}: {reason}")]
    Manifest { pass_id: String, reason: String },
}

fn io_err<'p>(path: &'p Path, what: &'static str) -> impl FnOnce(io::Error) -> PublishError + 'p {
    move |source| PublishError::Io { path: path.to_path_buf(), what, source }
}

/// A version now visible in the output tree.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct PublishedVersion {
    pub version: u32,
    /// `<output>/<target>/<pass_id>/v<N>`.
    pub path: PathBuf,
}

/// One input frame of a version, as the manifest lists it.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ManifestInput {
    pub path: PathBuf,
    pub frame_in_file: u32,
    pub sha256: String,
}

/// `manifest.json` of a version. `inputs_hash` is the unchanged-pass key: the
/// SHA-256 over the member frames' content and the configuration sections that shape the result,
/// so a pass whose key equals its latest version's is not processed again.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Manifest {
    pub schema: u32,
    pub pass_id: String,
    /// The pass's target, in the sanitised form that names its folder.
    pub target: String,
    pub version: u32,
    /// `published`, or `insufficient` for a pass too poor to model.
    pub status: String,
    /// ISO UTC time of publication.
    pub created_at: String,
    pub inputs: Vec<ManifestInput>,
    pub inputs_hash: String,
    /// The pass's frame-content hash from the catalog (without configuration).
    pub frames_hash: String,
    /// The configuration the version was made with.
    pub config: serde_json::Value,
    /// `satd` and format versions.
    pub versions: BTreeMap<String, String>,
    /// Wall seconds per stage, in order.
    pub timings: Vec<(String, f64)>,
    /// Quality metrics (held-out PSNR/SSIM and the like) as the pipeline reported them.
    pub metrics: serde_json::Value,
    /// The preprocessing decision log.
    pub decisions: serde_json::Value,
    /// Frames the pipeline left out, with the reason.
    pub rejected_frames: Vec<(String, String)>,
    /// Files of the version, relative to its folder (manifest.json excluded).
    pub files: Vec<PathBuf>,
    /// Build, host, backend and settings hash (absent in manifests written before it existed).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub provenance: Option<crate::pipeline::Provenance>,
}

/// The part of a manifest the daemon reads back to decide "unchanged".
#[derive(Clone, Debug, PartialEq, Eq, Deserialize)]
pub struct ManifestKey {
    pub version: u32,
    pub inputs_hash: String,
}

/// `<output>/<target>/<pass_id>`: the target folder comes from the pass id, which only `group`
/// makes and which is always a single safe component.
pub fn pass_dir(output_dir: &Path, pass_id: &PassId) -> PathBuf {
    output_dir.join(pass_id.target()).join(pass_id.as_str())
}

/// Where version `next_version` of a pass is built: `<output>/<target>/<pass_id>/.staging-vN-<pid>`.
/// The pid keeps a foreground `satd reprocess` and the daemon apart and tells
/// [`recover_output_tree`] whether the builder is still alive.
pub fn staging_dir_for(output_dir: &Path, target: &str, pass_id: &PassId, next_version: u32) -> PathBuf {
    output_dir
        .join(target)
        .join(pass_id.as_str())
        .join(format!("{STAGING_PREFIX}v{next_version}-{}", std::process::id()))
}

/// Creates an empty staging folder for `next_version` (removing a leftover of the same name, which
/// can only be from a dead process whose pid was reused) and returns it.
pub fn create_staging(output_dir: &Path, pass_id: &PassId, next_version: u32) -> Result<PathBuf, PublishError> {
    let dir = staging_dir_for(output_dir, pass_id.target(), pass_id, next_version);
    create_staging_at(&dir)?;
    Ok(dir)
}

/// Makes `dir` an empty staging folder, removing a leftover of the same name first: the step
/// [`create_staging`] takes, for builders whose staging folder is named by something other than
/// their pid (a Slurm job's, named by its catalog job).
pub fn create_staging_at(dir: &Path) -> Result<(), PublishError> {
    if dir.exists() {
        fs::remove_dir_all(dir).map_err(io_err(dir, "removing an old staging folder"))?;
    }
    fs::create_dir_all(dir).map_err(io_err(dir, "creating the staging folder"))?;
    Ok(())
}

fn check_target(target: &str, pass_id: &PassId) -> Result<(), PublishError> {
    if target.is_empty() || sanitize_target(target) != target {
        return Err(PublishError::UnsafeTarget(target.to_string()));
    }
    if target != pass_id.target() {
        return Err(PublishError::TargetMismatch {
            pass_id: pass_id.to_string(),
            target: target.to_string(),
            expected: pass_id.target().to_string(),
        });
    }
    Ok(())
}

/// Publishes `staging_dir` as version `manifest.version` of the pass; see the module docs for the
/// order of steps. `target` is the sanitised target folder name and must match the pass id;
/// `staging_dir` must be a folder directly inside the pass folder (same filesystem).
pub fn publish_version(
    output_dir: &Path,
    target: &str,
    pass_id: &PassId,
    staging_dir: &Path,
    manifest: &Manifest,
) -> Result<PublishedVersion, PublishError> {
    check_target(target, pass_id)?;
    if manifest.pass_id != pass_id.as_str() {
        return Err(PublishError::Manifest {
            pass_id: pass_id.to_string(),
            reason: format!("it names pass '{}'", manifest.pass_id),
        });
    }
    if manifest.version == 0 {
        return Err(PublishError::Manifest {
            pass_id: pass_id.to_string(),
            reason: "version 0 is not a version (they start at 1)".to_string(),
        });
    }
    let dir = pass_dir(output_dir, pass_id);
    let in_pass_dir = staging_dir.parent() == Some(dir.as_path())
        && staging_dir.file_name().is_some_and(|n| n.to_string_lossy().starts_with(STAGING_PREFIX));
    if !in_pass_dir {
        return Err(PublishError::Staging {
            path: staging_dir.to_path_buf(),
            reason: format!("must be a {STAGING_PREFIX}* folder directly inside {}", dir.display()),
        });
    }
    if !staging_dir.is_dir() {
        return Err(PublishError::Staging { path: staging_dir.to_path_buf(), reason: "is not a folder".to_string() });
    }
    let dest = dir.join(format!("v{}", manifest.version));
    // Checked before any work: rename(2) would silently replace an *empty* folder of this name.
    if fs::symlink_metadata(&dest).is_ok() {
        return Err(PublishError::VersionExists(dest));
    }

    let text = serde_json::to_vec_pretty(manifest)
        .map_err(|e| PublishError::Manifest { pass_id: pass_id.to_string(), reason: e.to_string() })?;
    let manifest_path = staging_dir.join(MANIFEST_FILE);
    let mut f = fs::File::create(&manifest_path).map_err(io_err(&manifest_path, "creating"))?;
    f.write_all(&text).map_err(io_err(&manifest_path, "writing"))?;
    drop(f);
    fsync_tree(staging_dir)?;

    crash_point("staging_synced");
    fs::rename(staging_dir, &dest).map_err(io_err(&dest, "renaming the staging folder into place"))?;
    sync_dir(&dir)?;
    crash_point("version_renamed");
    switch_latest(&dir, manifest.version)?;
    Ok(PublishedVersion { version: manifest.version, path: dest })
}

/// Points `<pass_dir>/latest` at `v<version>`: a relative symlink under a temporary name, renamed
/// over `latest` (rename replaces atomically; readers see the old or the new target).
fn switch_latest(dir: &Path, version: u32) -> Result<(), PublishError> {
    let tmp = dir.join(format!("{LATEST_TMP_PREFIX}{}-v{version}", std::process::id()));
    let _ = fs::remove_file(&tmp);
    std::os::unix::fs::symlink(format!("v{version}"), &tmp).map_err(io_err(&tmp, "creating the new latest link"))?;
    let latest = dir.join(LATEST);
    if let Err(e) = fs::rename(&tmp, &latest) {
        let _ = fs::remove_file(&tmp);
        return Err(io_err(&latest, "switching latest")(e));
    }
    sync_dir(dir)
}

fn sync_dir(dir: &Path) -> Result<(), PublishError> {
    fs::File::open(dir).and_then(|d| d.sync_all()).map_err(io_err(dir, "fsync of the folder"))
}

/// fsyncs every regular file and folder below `root` (deepest first, then `root`), so the rename
/// that publishes it cannot become durable before its contents.
fn fsync_tree(root: &Path) -> Result<(), PublishError> {
    let entries = fs::read_dir(root).map_err(io_err(root, "listing"))?;
    for entry in entries {
        let entry = entry.map_err(io_err(root, "listing"))?;
        let path = entry.path();
        let kind = entry.file_type().map_err(io_err(&path, "stat"))?;
        if kind.is_dir() {
            fsync_tree(&path)?;
        } else if kind.is_file() {
            fs::File::open(&path).and_then(|f| f.sync_all()).map_err(io_err(&path, "fsync"))?;
        }
    }
    sync_dir(root)
}

/// The highest `v<N>` folder of a pass on disk (0 if none). The next version is above both this
/// and the catalog's count, so a crash between rename and catalog update never reuses a number.
pub fn highest_version_on_disk(output_dir: &Path, pass_id: &PassId) -> u32 {
    let Ok(entries) = fs::read_dir(pass_dir(output_dir, pass_id)) else {
        return 0;
    };
    entries
        .filter_map(|e| e.ok())
        .filter_map(|e| {
            let name = e.file_name().into_string().ok()?;
            let n: u32 = name.strip_prefix('v')?.parse().ok()?;
            (format!("v{n}") == name && e.file_type().ok()?.is_dir()).then_some(n)
        })
        .max()
        .unwrap_or(0)
}

/// The version number and unchanged-pass key of the version `latest` points at, if any (and if
/// its manifest reads; an unreadable one counts as none, so the pass is processed again).
pub fn latest_key(output_dir: &Path, pass_id: &PassId) -> Option<ManifestKey> {
    let path = pass_dir(output_dir, pass_id).join(LATEST).join(MANIFEST_FILE);
    let text = fs::read(path).ok()?;
    serde_json::from_slice(&text).ok()
}

/// The manifest of version `version` of a pass, if it reads.
pub fn version_key(output_dir: &Path, pass_id: &PassId, version: u32) -> Option<ManifestKey> {
    let path = pass_dir(output_dir, pass_id).join(format!("v{version}")).join(MANIFEST_FILE);
    serde_json::from_slice(&fs::read(path).ok()?).ok()
}

/// Whether a process with this pid exists on this machine (Linux `/proc`).
fn process_alive(pid: u32) -> bool {
    Path::new("/proc").join(pid.to_string()).exists()
}

/// The pid a staging (`.staging-v3-1234`) or temporary link (`.latest-1234-v3`) name carries.
fn leftover_pid(name: &str) -> Option<u32> {
    if let Some(rest) = name.strip_prefix(STAGING_PREFIX) {
        return rest.rsplit('-').next()?.parse().ok();
    }
    let rest = name.strip_prefix(LATEST_TMP_PREFIX)?;
    rest.split('-').next()?.parse().ok()
}

/// What [`recover_output_tree`] found and did.
#[derive(Debug, Default)]
pub struct Recovery {
    /// `.staging-*` folders and `.latest-*` links of dead builders, removed.
    pub removed: Vec<PathBuf>,
    /// Pass folders whose `latest` was behind their newest complete version (a crash between the
    /// version's rename and the link switch), with the version `latest` now names.
    pub relinked: Vec<(PathBuf, u32)>,
    /// Folders that could not be listed, with the reason; left alone so that one bad folder does
    /// not stop the daemon serving every other pass.
    pub unreadable: Vec<(PathBuf, String)>,
}

/// Brings every pass folder under `output_dir` back to the published protocol's resting state
/// after a crash, and reports what it did:
/// - removes `.staging-*` folders and `.latest-*` links left by crashed builders. Leftovers of a
///   process that is still alive (a foreground `satd reprocess` building right now) are kept,
///   unless the pid is our own, which can only be a pid reused from before a crash;
/// - points `latest` at the newest `v<N>` that holds a manifest, where a crash after the rename
///   left it on an older one: that version is complete (it was fsynced before its rename), and
///   with `latest` on it the daemon records it instead of training the pass again into a
///   duplicate version.
///
/// Only an unreadable `output_dir` itself is an error.
pub fn recover_output_tree(output_dir: &Path) -> Result<Recovery, PublishError> {
    let mut report = Recovery::default();
    let targets = match fs::read_dir(output_dir) {
        Ok(rd) => rd,
        Err(e) if e.kind() == io::ErrorKind::NotFound => return Ok(report),
        Err(e) => return Err(io_err(output_dir, "listing the output folder")(e)),
    };
    for target in targets.filter_map(|e| e.ok()) {
        if !target.file_type().is_ok_and(|t| t.is_dir()) {
            continue;
        }
        let passes = match fs::read_dir(target.path()) {
            Ok(rd) => rd,
            Err(e) => {
                report.unreadable.push((target.path(), e.to_string()));
                continue;
            }
        };
        for pass in passes.filter_map(|e| e.ok()) {
            if !pass.file_type().is_ok_and(|t| t.is_dir()) {
                continue;
            }
            let pass_path = pass.path();
            if let Err(e) = recover_pass_folder(&pass_path, &mut report) {
                report.unreadable.push((pass_path, e.to_string()));
            }
        }
    }
    Ok(report)
}

fn recover_pass_folder(pass_path: &Path, report: &mut Recovery) -> Result<(), PublishError> {
    let me = std::process::id();
    let mut newest_complete = 0u32;
    let entries = fs::read_dir(pass_path).map_err(io_err(pass_path, "listing"))?;
    for entry in entries.filter_map(|e| e.ok()) {
        let name = entry.file_name().to_string_lossy().into_owned();
        let path = entry.path();
        let is_dir = entry.file_type().is_ok_and(|t| t.is_dir());
        if let Some(n) = name.strip_prefix('v').and_then(|n| n.parse::<u32>().ok()) {
            if is_dir && format!("v{n}") == name && path.join(MANIFEST_FILE).is_file() {
                newest_complete = newest_complete.max(n);
            }
            continue;
        }
        let Some(pid) = leftover_pid(&name) else {
            continue;
        };
        if pid != me && process_alive(pid) {
            continue;
        }
        let result = if is_dir { fs::remove_dir_all(&path) } else { fs::remove_file(&path) };
        result.map_err(io_err(&path, "removing a stale staging leftover"))?;
        report.removed.push(path);
    }
    let linked = fs::read_link(pass_path.join(LATEST))
        .ok()
        .and_then(|t| t.to_str()?.strip_prefix('v')?.parse::<u32>().ok())
        .unwrap_or(0);
    if newest_complete > linked {
        switch_latest(pass_path, newest_complete)?;
        report.relinked.push((pass_path.to_path_buf(), newest_complete));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::time::UtcTime;

    fn pass() -> PassId {
        PassId::new("ISS", UtcTime::parse_iso("2026-12-15T03:15:00Z").unwrap())
    }

    fn manifest(version: u32) -> Manifest {
        Manifest {
            schema: MANIFEST_SCHEMA,
            pass_id: pass().to_string(),
            target: "ISS".into(),
            version,
            status: "published".into(),
            created_at: "2026-12-15T04:00:00Z".into(),
            inputs: vec![ManifestInput { path: "/drop/a.fits".into(), frame_in_file: 0, sha256: "ab".repeat(32) }],
            inputs_hash: format!("key{version}"),
            frames_hash: "f".into(),
            config: serde_json::json!({"preprocess": {"size": 512}}),
            versions: BTreeMap::from([("satd".to_string(), "0.1.0".to_string())]),
            timings: vec![("read".into(), 0.5)],
            metrics: serde_json::json!({"psnr_db": 35.0}),
            decisions: serde_json::json!([]),
            rejected_frames: vec![],
            files: vec!["frames/000.png".into()],
            provenance: None,
        }
    }

    /// A staging folder with a nested file, as the pipeline would leave it.
    fn stage(out: &Path, version: u32, body: &str) -> PathBuf {
        let s = create_staging(out, &pass(), version).unwrap();
        fs::create_dir_all(s.join("frames")).unwrap();
        fs::write(s.join("frames/000.png"), body).unwrap();
        s
    }

    #[test]
    fn publishes_versions_and_switches_latest() {
        let out = tempfile::tempdir().unwrap();
        let p = pass();
        let s1 = stage(out.path(), 1, "one");
        assert_eq!(s1, out.path().join("ISS/ISS-20261215T031500Z").join(format!(".staging-v1-{}", std::process::id())));
        let v1 = publish_version(out.path(), "ISS", &p, &s1, &manifest(1)).unwrap();
        assert_eq!(v1.version, 1);
        assert!(!s1.exists());
        let dir = pass_dir(out.path(), &p);
        assert_eq!(fs::read_link(dir.join(LATEST)).unwrap(), PathBuf::from("v1"));
        assert_eq!(fs::read_to_string(dir.join("latest/frames/000.png")).unwrap(), "one");
        let s2 = stage(out.path(), 2, "two");
        publish_version(out.path(), "ISS", &p, &s2, &manifest(2)).unwrap();
        assert_eq!(fs::read_link(dir.join(LATEST)).unwrap(), PathBuf::from("v2"));
        assert_eq!(fs::read_to_string(dir.join("v1/frames/000.png")).unwrap(), "one");
        assert_eq!(highest_version_on_disk(out.path(), &p), 2);
        let key = latest_key(out.path(), &p).unwrap();
        assert_eq!((key.version, key.inputs_hash.as_str()), (2, "key2"));
        let back: Manifest = serde_json::from_slice(&fs::read(dir.join("v2/manifest.json")).unwrap()).unwrap();
        assert_eq!(back, manifest(2));
        // Only versions and the link are visible: no temporary names left behind.
        let mut names: Vec<String> =
            fs::read_dir(&dir).unwrap().map(|e| e.unwrap().file_name().to_string_lossy().into_owned()).collect();
        names.sort();
        assert_eq!(names, ["latest", "v1", "v2"]);
    }

    #[test]
    fn never_replaces_a_version_even_an_empty_one() {
        let out = tempfile::tempdir().unwrap();
        let p = pass();
        let s = stage(out.path(), 1, "x");
        fs::create_dir_all(pass_dir(out.path(), &p).join("v1")).unwrap();
        let err = publish_version(out.path(), "ISS", &p, &s, &manifest(1)).unwrap_err();
        assert!(matches!(err, PublishError::VersionExists(_)), "{err}");
        assert!(s.join("frames/000.png").exists(), "staging kept for inspection");
        assert!(fs::symlink_metadata(pass_dir(out.path(), &p).join(LATEST)).is_err());
    }

    #[test]
    fn refuses_unsafe_targets_and_foreign_staging() {
        let out = tempfile::tempdir().unwrap();
        let p = pass();
        let s = stage(out.path(), 1, "x");
        for bad in ["../../x", "..", "", "a/b", "ISS/.."] {
            let err = publish_version(out.path(), bad, &p, &s, &manifest(1)).unwrap_err();
            assert!(matches!(err, PublishError::UnsafeTarget(_)), "{bad}: {err}");
        }
        let err = publish_version(out.path(), "HST", &p, &s, &manifest(1)).unwrap_err();
        assert!(matches!(err, PublishError::TargetMismatch { .. }), "{err}");
        let elsewhere = out.path().join(".staging-v1-1");
        fs::create_dir_all(&elsewhere).unwrap();
        let err = publish_version(out.path(), "ISS", &p, &elsewhere, &manifest(1)).unwrap_err();
        assert!(matches!(err, PublishError::Staging { .. }), "{err}");
        // Nothing was created but the pass's own folder.
        let mut names: Vec<_> = fs::read_dir(out.path()).unwrap().map(|e| e.unwrap().file_name()).collect();
        names.sort();
        assert_eq!(names, [".staging-v1-1", "ISS"]);
        let names: Vec<_> = fs::read_dir(out.path().join("ISS")).unwrap().map(|e| e.unwrap().file_name()).collect();
        assert_eq!(names, ["ISS-20261215T031500Z"]);
    }

    #[test]
    fn cleans_leftovers_of_dead_builders_only() {
        let out = tempfile::tempdir().unwrap();
        let p = pass();
        let dir = pass_dir(out.path(), &p);
        let published = stage(out.path(), 1, "x");
        publish_version(out.path(), "ISS", &p, &published, &manifest(1)).unwrap();
        // pid 0 never names a process in /proc; ours is alive but counts as a reused pid.
        let dead = dir.join(".staging-v2-0");
        let mine = stage(out.path(), 3, "mine");
        let link = dir.join(".latest-0-v2");
        fs::create_dir_all(dead.join("frames")).unwrap();
        std::os::unix::fs::symlink("v2", &link).unwrap();
        // A live foreign builder: pid 1 always exists on Linux.
        let live = dir.join(".staging-v2-1");
        fs::create_dir_all(&live).unwrap();
        let report = recover_output_tree(out.path()).unwrap();
        let mut removed = report.removed.clone();
        removed.sort();
        let mut want = vec![dead, mine, link];
        want.sort();
        assert_eq!(removed, want);
        assert!(live.exists());
        assert!(dir.join("v1/manifest.json").exists());
        assert_eq!(fs::read_link(dir.join(LATEST)).unwrap(), PathBuf::from("v1"));
        assert!(report.relinked.is_empty() && report.unreadable.is_empty(), "{report:?}");
        let missing = recover_output_tree(&out.path().join("missing")).unwrap();
        assert!(missing.removed.is_empty() && missing.relinked.is_empty());
    }

    #[test]
    fn a_version_renamed_into_place_before_a_crash_becomes_latest() {
        let out = tempfile::tempdir().unwrap();
        let p = pass();
        let dir = pass_dir(out.path(), &p);
        let staged = stage(out.path(), 1, "one");
        publish_version(out.path(), "ISS", &p, &staged, &manifest(1)).unwrap();
        // Version 2 as the crash left it: complete and renamed, `latest` still on v1. A v3
        // folder without a manifest is no version (the protocol never makes one) and is ignored.
        let staged = stage(out.path(), 2, "two");
        fs::write(staged.join(MANIFEST_FILE), serde_json::to_vec(&manifest(2)).unwrap()).unwrap();
        fs::rename(&staged, dir.join("v2")).unwrap();
        fs::create_dir_all(dir.join("v3")).unwrap();
        assert_eq!(latest_key(out.path(), &p).map(|k| k.version), Some(1));
        let report = recover_output_tree(out.path()).unwrap();
        assert_eq!(report.relinked, [(dir.clone(), 2)]);
        assert_eq!(fs::read_link(dir.join(LATEST)).unwrap(), PathBuf::from("v2"));
        assert_eq!(latest_key(out.path(), &p).map(|k| k.version), Some(2));
        // A pass folder holding only a renamed version (the crash hit its first publication).
        fs::remove_file(dir.join(LATEST)).unwrap();
        fs::remove_dir_all(dir.join("v1")).unwrap();
        assert_eq!(recover_output_tree(out.path()).unwrap().relinked, [(dir.clone(), 2)]);
        // Once right, nothing more to do.
        assert!(recover_output_tree(out.path()).unwrap().relinked.is_empty());
    }
}
