//! Crash-consistent files of a run directory.
//!
//! A rename is atomic against a kill, not against an OS crash or a power
//! loss: until the file's data and the directory entry are on disk, the
//! kernel may persist the rename before the data, or neither. So every file
//! a resume reads is written here as: data to a temporary file beside it,
//! `fsync` of that file, rename, `fsync` of the directory. A state file
//! (`ls3-state.json`, `slac-state.json`) is written only after the files it
//! names and the logs it counts are synced this way, so after any crash it
//! is either the previous state whole or the new one with everything it
//! names on disk (docs/RELIABILITY.md, "Crash consistency").

use std::fs::File;
use std::io::Write;
use std::path::{Path, PathBuf};

/// A run-directory file that could not be written, synced, renamed or read
/// back: what was being done, to which path, and the system's error.
#[derive(Debug, thiserror::Error)]
pub enum RunFileError {
    #[error("{op} {}", path.display())]
    Io {
        op: &'static str,
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("rename {} to {}", from.display(), to.display())]
    Rename {
        from: PathBuf,
        to: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{op} {}", path.display())]
    Json {
        op: &'static str,
        path: PathBuf,
        #[source]
        source: serde_json::Error,
    },
}

/// The error of `op` on `path`.
pub(crate) fn io(op: &'static str, path: &Path) -> impl FnOnce(std::io::Error) -> RunFileError {
    let path = path.to_owned();
    move |source| RunFileError::Io { op, path, source }
}

/// Writes `bytes` to `path` durably: a temporary file beside it
/// (`NAME.tmp`), synced, renamed over `path`, the directory synced.
pub fn write_file(path: &Path, bytes: &[u8]) -> Result<(), RunFileError> {
    let tmp = tmp_path(path);
    let mut file = File::create(&tmp).map_err(io("create", &tmp))?;
    file.write_all(bytes)
        .and_then(|()| file.sync_all())
        .map_err(io("write", &tmp))?;
    drop(file);
    rename_synced(&tmp, path)
}

/// Renames a finished file into place durably: the file's data synced
/// first, the directory after (`from` and `to` in the same directory).
pub fn rename_synced(from: &Path, to: &Path) -> Result<(), RunFileError> {
    sync_file(from)?;
    std::fs::rename(from, to).map_err(|source| RunFileError::Rename {
        from: from.to_owned(),
        to: to.to_owned(),
        source,
    })?;
    sync_parent(to)
}

/// Syncs what has been written to `path` so far, through any handle (fsync
/// applies to the file, not the descriptor): for a log another handle
/// appends to.
pub fn sync_file(path: &Path) -> Result<(), RunFileError> {
    File::open(path)
        .and_then(|f| f.sync_all())
        .map_err(io("sync", path))
}

/// Syncs the directory holding `path`, so its entries (a rename, a new
/// file) are on disk.
pub fn sync_parent(path: &Path) -> Result<(), RunFileError> {
    let dir = match path.parent() {
        Some(d) if !d.as_os_str().is_empty() => d,
        _ => Path::new("."),
    };
    File::open(dir)
        .and_then(|d| d.sync_all())
        .map_err(io("sync directory", dir))
}

fn tmp_path(path: &Path) -> PathBuf {
    let mut name = path.file_name().unwrap_or_default().to_os_string();
    name.push(".tmp");
    path.with_file_name(name)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_durable_write_replaces_the_file_and_leaves_no_temporary() {
        let dir = std::env::temp_dir().join(format!("safepix-durable-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("state.json");
        write_file(&path, b"one").unwrap();
        write_file(&path, b"two").unwrap();
        assert_eq!(std::fs::read(&path).unwrap(), b"two");
        let names: Vec<_> = std::fs::read_dir(&dir)
            .unwrap()
            .map(|e| e.unwrap().file_name())
            .collect();
        assert_eq!(names, vec![std::ffi::OsString::from("state.json")]);
        // A missing source is an error that names it, not a silent no-op.
        let err = rename_synced(&dir.join("absent"), &path).unwrap_err();
        assert!(format!("{err:#}").contains("absent"), "{err:#}");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
