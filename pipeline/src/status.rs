//! What each stage process reports when it ends: `RUN/.magpipe/NAME.json`,
//! read by the launcher for the manifest and the run's exit code.
//!
//! A process writes its report on every way out but a kill; a killed
//! process's restart writes its own (the file names the restart).

use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::env::{restart_number, status_dir};
use crate::seq::SeqReport;
use crate::stage::StageStats;

/// The input `seq` counts of a stage, as in [`SeqReport`].
#[derive(Debug, Clone, Default, Serialize, Deserialize, PartialEq, Eq)]
pub struct SeqCounts {
    pub frames: u64,
    pub first_seq: Option<u64>,
    pub last_seq: Option<u64>,
    pub gaps: u64,
    pub missing: u64,
    pub duplicates: u64,
    pub out_of_order: u64,
}

impl From<SeqReport> for SeqCounts {
    fn from(r: SeqReport) -> Self {
        Self {
            frames: r.frames,
            first_seq: r.first,
            last_seq: r.last,
            gaps: r.gaps,
            missing: r.missing,
            duplicates: r.duplicates,
            out_of_order: r.out_of_order,
        }
    }
}

impl SeqCounts {
    pub fn is_clean(&self) -> bool {
        self.gaps == 0 && self.duplicates == 0 && self.out_of_order == 0
    }
}

/// One stage process's report.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct StageStatus {
    pub name: String,
    /// 0 for the first process, N for the N-th restart.
    pub restart: u32,
    pub frames_in: u64,
    pub frames_out: u64,
    /// Frames sent on each output, in the order of `outputs` (empty: each got `frames_out`).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub sent: Vec<u64>,
    /// The input's `seq` continuity (absent for a source).
    pub input_seq: Option<SeqCounts>,
    /// The input is lossy by choice: its gaps are not losses of the run.
    pub input_lossy: bool,
    /// The input is sparse (targets): its `seq` jumps by design.
    pub input_sparse: bool,
    /// Frames of a replay it already had, skipped.
    pub replayed: u64,
    /// Frames it panicked on and skipped (`on_panic = "skip"`).
    pub skipped_seqs: Vec<u64>,
    /// Its input stopped without the end of the stream.
    pub interrupted: bool,
    /// What a source counted and did not pass on, by name.
    pub counters: std::collections::BTreeMap<String, u64>,
    /// The error it ended with, if any.
    pub error: Option<String>,
}

impl StageStatus {
    pub fn from_stats(name: &str, stats: &StageStats, has_input: bool, input_lossy: bool) -> Self {
        Self {
            name: name.into(),
            restart: restart_number(),
            frames_in: stats.frames_in,
            frames_out: stats.frames_out,
            sent: stats.sent.clone(),
            input_seq: has_input.then(|| stats.input_seq.into()),
            input_lossy,
            input_sparse: stats.input_sparse,
            replayed: stats.replayed,
            skipped_seqs: stats.skipped.clone(),
            interrupted: stats.interrupted,
            counters: stats.counters.iter().map(|(k, v)| (k.to_string(), *v)).collect(),
            error: None,
        }
    }

    /// The process ran to the end of its inputs, without an error.
    pub fn completed(&self) -> bool {
        self.error.is_none() && !self.interrupted
    }

    pub fn failed(name: &str, error: &dyn std::fmt::Display) -> Self {
        Self { name: name.into(), restart: restart_number(), error: Some(error.to_string()), ..Default::default() }
    }

    fn file_name(name: &str, restart: u32) -> String {
        // Recorder names hold a colon (`record:raw`); keep file names plain.
        format!("{}.{restart}.json", name.replace([':', '/'], "_"))
    }

    /// Writes the report into the run directory (atomically: a reader never
    /// sees half a file).
    pub fn write(&self, run_dir: &Path) -> std::io::Result<()> {
        let dir = status_dir(run_dir);
        std::fs::create_dir_all(&dir)?;
        let path = dir.join(Self::file_name(&self.name, self.restart));
        let tmp = path.with_extension("json.partial");
        std::fs::write(&tmp, serde_json::to_vec_pretty(self).map_err(std::io::Error::other)?)?;
        std::fs::rename(&tmp, &path)
    }

    /// The report of the latest process of stage `name` that wrote one.
    pub fn latest(run_dir: &Path, name: &str) -> Option<Self> {
        let prefix = Self::file_name(name, 0).trim_end_matches("0.json").to_string();
        let restart = std::fs::read_dir(status_dir(run_dir))
            .ok()?
            .flatten()
            .filter_map(|e| e.file_name().to_str()?.strip_prefix(&prefix)?.strip_suffix(".json")?.parse::<u32>().ok())
            .max()?;
        serde_json::from_slice(&std::fs::read(status_dir(run_dir).join(Self::file_name(name, restart))).ok()?).ok()
    }
}

/// Whether stage `name` has finished in this run: one of its processes
/// wrote the report of a complete run (its inputs read to their ends, its
/// outputs to their consumers' ends). A process killed after that is not
/// restarted (the launcher acknowledges its inputs' ends for it); a
/// restarted producer has nothing to send it.
pub fn finished(run_dir: &Path, name: &str) -> bool {
    StageStatus::latest(run_dir, name).is_some_and(|s| s.completed())
}

/// Writes the report of a stage process that ran to `result` and passes the
/// result on; a report that cannot be written is logged (the manifest will
/// say the stage left none).
pub fn report(
    run_dir: &Path,
    name: &str,
    result: Result<StageStats, crate::stage::StageError>,
    has_input: bool,
    input_lossy: bool,
) -> Result<StageStats, crate::stage::StageError> {
    let status = match &result {
        Ok(stats) => StageStatus::from_stats(name, stats, has_input, input_lossy),
        Err(e) => StageStatus::failed(name, e),
    };
    if let Err(e) = status.write(run_dir) {
        tracing::error!(stage = name, "cannot write the stage report into {}: {e}", status_dir(run_dir).display());
    }
    result
}
