//! Durable file writes, for every stage that writes: a file is written under a hidden temporary
//! name beside its destination, fsynced and renamed into place, so a reader (or a restart after a
//! crash) sees the old file or the whole new one, never a part. Also the crash points the
//! crash-consistency tests stop the process at. Format writers (FITS, PNG, SER, EXR) and stages
//! bring their own error types: `write_atomically` passes their errors through and adds its own
//! as a `WriteError`.

use std::fs;
use std::io::Write;
use std::path::{Path, PathBuf};

/// A write that failed at the filesystem: the destination and what went wrong.
#[derive(Debug, thiserror::Error)]
#[error("{}: {reason}", .path.display())]
pub struct WriteError {
    pub path: PathBuf,
    pub reason: String,
}

impl WriteError {
    pub fn io(path: &Path, what: &str, e: &std::io::Error) -> WriteError {
        WriteError { path: path.to_path_buf(), reason: format!("{what}: {e}") }
    }
}

/// The hidden temporary name a writer uses beside `path`: `.<name>.<pid>.part`. The drop-folder
/// watcher ignores such names, so a frame being written is never ingested half-done.
pub fn temp_path_for(path: &Path) -> PathBuf {
    let name = path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_else(|| "frame".to_string());
    let tmp_name = format!(".{name}.{}.part", std::process::id());
    match path.parent() {
        Some(dir) if !dir.as_os_str().is_empty() => dir.join(tmp_name),
        _ => PathBuf::from(tmp_name),
    }
}

/// Runs `write` on a hidden temporary file in `path`'s folder, fsyncs it and renames it onto
/// `path`, so readers see either the old file or the whole new one. On failure the temporary file
/// is removed and `path` is untouched.
pub fn write_atomically<E, F>(path: &Path, write: F) -> Result<(), E>
where
    E: From<WriteError>,
    F: FnOnce(&Path) -> Result<(), E>,
{
    let tmp = temp_path_for(path);
    // A stale temporary from a crashed writer with the same pid would make cfitsio refuse to create.
    let _ = fs::remove_file(&tmp);
    let result = write(&tmp).and_then(|()| {
        let file = fs::OpenOptions::new()
            .read(true)
            .open(&tmp)
            .map_err(|e| WriteError::io(path, "reopening the temporary file", &e))?;
        file.sync_all().map_err(|e| WriteError::io(path, "fsync", &e))?;
        fs::rename(&tmp, path).map_err(|e| WriteError::io(path, "renaming the temporary file into place", &e))?;
        Ok(())
    });
    match result {
        Ok(()) => {
            // Make the rename itself durable; a failure here loses nothing already visible.
            if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
                if let Ok(d) = fs::File::open(dir) {
                    let _ = d.sync_all();
                }
            }
            Ok(())
        }
        Err(e) => {
            let _ = fs::remove_file(&tmp);
            Err(e)
        }
    }
}

/// Writes `bytes` to `path` atomically.
pub fn write_bytes_atomically(path: &Path, bytes: &[u8]) -> Result<(), WriteError> {
    write_atomically(path, |tmp| {
        let mut f = fs::File::create(tmp).map_err(|e| WriteError::io(path, "creating the temporary file", &e))?;
        f.write_all(bytes).map_err(|e| WriteError::io(path, "writing", &e))
    })
}

/// The environment variable that names a [`crash_point`].
pub const CRASH_AT_ENV: &str = "SATD_CRASH_AT";

/// A place where the crash-consistency tests stop the process: when `SATD_CRASH_AT` names `point`,
/// the process aborts there, as a power cut or `kill -9` would stop it, so the tests can check
/// that a restart puts everything right. Unset, it costs one environment lookup per call.
pub fn crash_point(point: &str) {
    if std::env::var_os(CRASH_AT_ENV).is_some_and(|v| v == point) {
        abort_at(point);
    }
}

fn abort_at(point: &str) -> ! {
    eprintln!("satd: {CRASH_AT_ENV}={point}: aborting here");
    std::process::abort();
}

/// A [`crash_point`] for one file: aborts when `SATD_CRASH_AT` is `<point>:<file name>`.
pub fn crash_point_for(point: &str, file: &Path) {
    let Some(v) = std::env::var_os(CRASH_AT_ENV) else { return };
    let at = format!("{point}:{}", file.file_name().map(|n| n.to_string_lossy()).unwrap_or_default());
    if v.to_string_lossy() == at {
        abort_at(&at);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn atomic_write_leaves_no_temporary_and_keeps_old_file_on_failure() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("f.bin");
        write_bytes_atomically(&path, b"one").unwrap();
        assert_eq!(fs::read(&path).unwrap(), b"one");
        let err = write_atomically(&path, |tmp| {
            fs::write(tmp, b"half").unwrap();
            Err(WriteError { path: path.clone(), reason: "simulated".into() })
        });
        assert_eq!(err.unwrap_err().to_string(), format!("{}: simulated", path.display()));
        assert_eq!(fs::read(&path).unwrap(), b"one");
        let names: Vec<_> = fs::read_dir(dir.path()).unwrap().map(|e| e.unwrap().file_name()).collect();
        assert_eq!(names.len(), 1, "{names:?}");
    }

    #[test]
    fn a_write_into_a_missing_folder_names_the_file() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("no/such/f.bin");
        let err = write_bytes_atomically(&path, b"x").unwrap_err();
        assert_eq!(err.path, path);
        assert!(err.reason.starts_with("creating the temporary file:"), "{}", err.reason);
    }
}
