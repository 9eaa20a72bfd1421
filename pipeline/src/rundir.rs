//! Run directories: one run at a time, finished runs kept unless the user
//! asks to replace them, and a run whose launcher died finalised by the
//! next command that opens it.
//!
//! `RUN/.magpipe/` holds the lock (an `flock` held by the launcher for the
//! whole run), `run.json` (what was run, with the input hashes taken at the
//! start) and the stage reports ([`crate::status`]). A directory is
//! *finished* when it has `manifest.json`, *abandoned* when it holds a run
//! but no manifest and nobody holds its lock.

use std::io::Write;
use std::os::fd::AsRawFd;
use std::path::{Path, PathBuf};

use crate::env::status_dir;

#[derive(Debug, thiserror::Error)]
pub enum RunDirError {
    #[error("run directory {dir}: {message}; choose another with --out")]
    Unusable { dir: PathBuf, message: String },
    #[error(
        "run directory {dir} is in use by another magpipe run ({holder}); wait for it to end or choose another --out"
    )]
    InUse { dir: PathBuf, holder: String },
    #[error(
        "run directory {dir} holds a finished run ({what}); pass --replace to overwrite it, or choose another --out"
    )]
    Finished { dir: PathBuf, what: String },
    #[error("run directory {dir} holds {what}; choose an empty directory or a new one with --out")]
    Foreign { dir: PathBuf, what: String },
}

/// The lock of a run directory, held until dropped.
#[derive(Debug)]
pub struct RunDirLock {
    file: std::fs::File,
    pub dir: PathBuf,
}

impl RunDirLock {
    /// Says in the lock file who holds it (for the error of a second run).
    pub fn set_holder(&mut self, text: &str) -> std::io::Result<()> {
        self.file.set_len(0)?;
        use std::io::Seek;
        self.file.seek(std::io::SeekFrom::Start(0))?;
        self.file.write_all(text.as_bytes())
    }
}

fn lock_path(dir: &Path) -> PathBuf {
    status_dir(dir).join("lock")
}

/// Takes the lock of `dir` (created if needed), or says who holds it.
pub fn lock(dir: &Path) -> Result<RunDirLock, RunDirError> {
    let bad = |message: String| RunDirError::Unusable { dir: dir.to_path_buf(), message };
    std::fs::create_dir_all(status_dir(dir)).map_err(|e| bad(format!("cannot create it: {e}")))?;
    let path = lock_path(dir);
    let file = std::fs::OpenOptions::new()
        .read(true)
        .write(true)
        .create(true)
        .truncate(false)
        .open(&path)
        .map_err(|e| bad(format!("{}: {e}", path.display())))?;
    // SAFETY: flock(2) on a descriptor we own; no memory is touched.
    if unsafe { libc::flock(file.as_raw_fd(), libc::LOCK_EX | libc::LOCK_NB) } != 0 {
        let holder = std::fs::read_to_string(&path).unwrap_or_default();
        let holder = if holder.trim().is_empty() { "another process".to_string() } else { holder.trim().to_string() };
        return Err(RunDirError::InUse { dir: dir.to_path_buf(), holder });
    }
    Ok(RunDirLock { file, dir: dir.to_path_buf() })
}

/// What a locked run directory holds.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Contents {
    Empty,
    /// A run with its manifest.
    Finished,
    /// A run without a manifest: its launcher was killed.
    Abandoned,
    /// Files that are not a magpipe run.
    Other(String),
}

/// Looks at a directory whose lock is held.
pub fn contents(dir: &Path) -> Contents {
    if dir.join("manifest.json").is_file() {
        return Contents::Finished;
    }
    if status_dir(dir).join("run.json").is_file() {
        return Contents::Abandoned;
    }
    let other: Vec<String> = std::fs::read_dir(dir)
        .into_iter()
        .flatten()
        .flatten()
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .filter(|n| n != ".magpipe")
        .collect();
    if other.is_empty() { Contents::Empty } else { Contents::Other(other.join(", ")) }
}

/// Empties a locked run directory, keeping the lock.
pub fn clear(dir: &Path) -> std::io::Result<()> {
    for e in std::fs::read_dir(dir)?.flatten() {
        let path = e.path();
        if e.file_name() == ".magpipe" {
            for s in std::fs::read_dir(&path)?.flatten() {
                if s.file_name() != "lock" {
                    remove(&s.path())?;
                }
            }
        } else {
            remove(&path)?;
        }
    }
    Ok(())
}

fn remove(path: &Path) -> std::io::Result<()> {
    if path.is_dir() { std::fs::remove_dir_all(path) } else { std::fs::remove_file(path) }
}

/// Fails early, before any process starts, if `dir` cannot hold recordings.
pub fn check_writable(dir: &Path) -> Result<(), RunDirError> {
    let bad = |message: String| RunDirError::Unusable { dir: dir.to_path_buf(), message };
    if dir.exists() && !dir.is_dir() {
        return Err(bad("it is not a directory".into()));
    }
    std::fs::create_dir_all(dir).map_err(|e| bad(format!("cannot create it: {e}")))?;
    let probe = dir.join(".magpipe-write-probe");
    std::fs::write(&probe, [0u8; 4096]).map_err(|e| bad(format!("not writable: {e}")))?;
    std::fs::remove_file(&probe).map_err(|e| bad(format!("not writable: {e}")))?;
    Ok(())
}
