//! A source's progress for the launcher's bar: `RUN/.magpipe/NAME.progress.json`.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::env::status_dir;

/// A source's progress, `RUN/.magpipe/NAME.progress.json`: frames sent of
/// the total it knows, rewritten a few times a second (atomically, so the
/// launcher never reads half a file).
#[derive(Debug, Clone, Copy, Default, Serialize, Deserialize, PartialEq, Eq)]
pub struct Progress {
    pub frames: u64,
    pub total: u64,
}

impl Progress {
    pub fn path(run_dir: &Path, stage: &str) -> PathBuf {
        status_dir(run_dir).join(format!("{stage}.progress.json"))
    }

    /// `None` when the stage has written none (yet).
    pub fn read(run_dir: &Path, stage: &str) -> Option<Self> {
        serde_json::from_slice(&std::fs::read(Self::path(run_dir, stage)).ok()?).ok()
    }
}

/// Writes a [`Progress`] file at most every [`ProgressWriter::EVERY`].
pub struct ProgressWriter {
    path: PathBuf,
    total: u64,
    last: Option<std::time::Instant>,
}

impl ProgressWriter {
    const EVERY: std::time::Duration = std::time::Duration::from_millis(200);

    pub fn new(path: &Path, total: u64) -> Self {
        Self { path: path.to_path_buf(), total, last: None }
    }

    pub fn update(&mut self, frames: u64) {
        if self.last.is_none_or(|t| t.elapsed() >= Self::EVERY) {
            self.write(frames);
        }
    }

    pub fn finish(&mut self, frames: u64) {
        self.write(frames);
    }

    /// Best effort: a progress bar is not worth failing a run for.
    fn write(&mut self, frames: u64) {
        self.last = Some(std::time::Instant::now());
        let tmp = self.path.with_extension("partial");
        let text = serde_json::to_vec(&Progress { frames, total: self.total }).unwrap_or_default();
        if std::fs::write(&tmp, text).is_ok() {
            let _ = std::fs::rename(&tmp, &self.path);
        }
    }
}
