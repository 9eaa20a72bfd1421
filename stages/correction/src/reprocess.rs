//! Archives reprocessed with a new calibration, every core busy:
//! `magpipe reprocess ARCHIVE --calibration FILE --instrument FILE --out DIR`.
//!
//! The unit of work is one recorded part (`RUN/raw/part-NNNNN.parquet`, a
//! Parquet file of raw frames, whole by construction): parts are
//! independent, so workers take them from one queue and each reads,
//! corrects and writes its part alone. The output mirrors the archive
//! (`DIR/RUN/corrected/part-NNNNN.parquet`, same name, same rows, same
//! `seq`s) and is written as `.partial` and renamed, so a killed run leaves
//! only whole parts. Each output's footer holds the SHA-256 of the part it
//! came from and of the calibration; a resumed run skips a part whose
//! output says both, and redoes any other. `DIR/reprocess.json` names the
//! calibration and lists every part.

use std::path::{Path, PathBuf};
use std::sync::Mutex;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::Instant;

use magpipe_schemas::calibration::Calibration;
use magpipe_schemas::instrument::Instrument;
use magpipe_schemas::io::parquet::{file_meta, read_parquet, write_parquet};
use magpipe_schemas::provenance::sha256_file;
use magpipe_schemas::{CorrectedFrame, FileMeta, RawFrame, SchemaError};

use crate::{Correction, CorrectionError, Level};

#[derive(Debug, thiserror::Error)]
pub enum ReprocessError {
    #[error("{path}: {message}")]
    Archive { path: PathBuf, message: String },
    #[error(transparent)]
    Schema(#[from] SchemaError),
    #[error(transparent)]
    Correction(#[from] CorrectionError),
    #[error("{path}: {source}")]
    Io { path: PathBuf, source: std::io::Error },
}

/// One recorded part and where its reprocessed version goes.
#[derive(Debug, Clone, PartialEq)]
pub struct Part {
    /// The run's directory, relative to the archive.
    pub run: PathBuf,
    pub input: PathBuf,
    pub output: PathBuf,
}

/// Every raw part under `archive` (any depth: a season of runs, or one
/// run), in path order, with its output under `out`.
pub fn discover(archive: &Path, out: &Path) -> Result<Vec<Part>, ReprocessError> {
    let mut parts = Vec::new();
    let mut dirs = vec![archive.to_path_buf()];
    while let Some(dir) = dirs.pop() {
        let entries = std::fs::read_dir(&dir).map_err(|source| ReprocessError::Io { path: dir.clone(), source })?;
        for e in entries.flatten() {
            let path = e.path();
            if !path.is_dir() || path.starts_with(out) {
                continue;
            }
            if path.file_name().is_some_and(|n| n == "raw") {
                let run = dir.strip_prefix(archive).unwrap_or(&dir).to_path_buf();
                for input in magpipe_pipeline::recorder::existing_parts(&path) {
                    let name = input.file_name().map(PathBuf::from).unwrap_or_default();
                    parts.push(Part { output: out.join(&run).join("corrected").join(name), run: run.clone(), input });
                }
            } else {
                dirs.push(path);
            }
        }
    }
    if parts.is_empty() {
        return Err(ReprocessError::Archive {
            path: archive.to_path_buf(),
            message: "no recorded raw parts (RUN/raw/part-NNNNN.parquet) under it".into(),
        });
    }
    parts.sort_by(|a, b| a.input.cmp(&b.input));
    Ok(parts)
}

/// What happened to one part.
#[derive(Debug, Clone, serde::Serialize)]
pub struct PartDone {
    pub input: PathBuf,
    pub output: PathBuf,
    pub input_sha256: String,
    pub rows: u64,
    /// Already done by an earlier run with the same calibration.
    pub skipped: bool,
}

#[derive(Debug, Clone, serde::Serialize)]
pub struct Summary {
    pub archive: PathBuf,
    pub calibration: PathBuf,
    pub calibration_id: String,
    pub calibration_sha256: String,
    pub instrument: PathBuf,
    pub jobs: usize,
    pub frames: u64,
    pub seconds: f64,
    pub parts: Vec<PartDone>,
}

impl Summary {
    pub fn skipped(&self) -> usize {
        self.parts.iter().filter(|p| p.skipped).count()
    }
}

/// Reprocesses every raw part of `archive` into `out` on `jobs` threads
/// (`progress(done, total)` after each part).
pub fn reprocess(
    archive: &Path,
    calibration: &Path,
    instrument: &Path,
    out: &Path,
    jobs: usize,
    progress: &(dyn Fn(usize, usize) + Sync),
) -> Result<Summary, ReprocessError> {
    let started = Instant::now();
    let parts = discover(archive, out)?;
    let cal = Calibration::load(calibration)?;
    let inst = Instrument::load(instrument)?;
    let correction = Correction::new(&cal, &inst, Level::Full)?;
    let calibration_sha256 = sha256_file(calibration)?;
    let next = AtomicUsize::new(0);
    let done: Mutex<Vec<Option<PartDone>>> = Mutex::new(vec![None; parts.len()]);
    let failed: Mutex<Option<ReprocessError>> = Mutex::new(None);
    let jobs = jobs.max(1).min(parts.len());
    std::thread::scope(|s| {
        for _ in 0..jobs {
            s.spawn(|| {
                loop {
                    let i = next.fetch_add(1, Ordering::Relaxed);
                    if i >= parts.len() || failed.lock().map(|f| f.is_some()).unwrap_or(true) {
                        break;
                    }
                    match one_part(&parts[i], &correction, &cal.id, &calibration_sha256) {
                        Ok(d) => {
                            let mut all = done.lock().unwrap_or_else(|e| e.into_inner());
                            all[i] = Some(d);
                            let n = all.iter().filter(|d| d.is_some()).count();
                            drop(all);
                            progress(n, parts.len());
                        }
                        Err(e) => {
                            let mut f = failed.lock().unwrap_or_else(|e| e.into_inner());
                            f.get_or_insert(e);
                        }
                    }
                }
            });
        }
    });
    if let Some(e) = failed.into_inner().unwrap_or_else(|e| e.into_inner()) {
        return Err(e);
    }
    let parts: Vec<PartDone> = done.into_inner().unwrap_or_else(|e| e.into_inner()).into_iter().flatten().collect();
    let summary = Summary {
        archive: archive.to_path_buf(),
        calibration: calibration.to_path_buf(),
        calibration_id: cal.id.clone(),
        calibration_sha256,
        instrument: instrument.to_path_buf(),
        jobs,
        frames: parts.iter().map(|p| p.rows).sum(),
        seconds: started.elapsed().as_secs_f64(),
        parts,
    };
    let manifest = out.join("reprocess.json");
    let text = serde_json::to_string_pretty(&summary).unwrap_or_default();
    std::fs::write(&manifest, text).map_err(|source| ReprocessError::Io { path: manifest, source })?;
    Ok(summary)
}

/// Footer keys of a reprocessed part.
const INPUT_SHA256: &str = "reprocessed_from_sha256";
const CALIBRATION_SHA256: &str = "calibration_sha256";

fn one_part(
    part: &Part,
    correction: &Correction,
    calibration_id: &str,
    calibration_sha256: &str,
) -> Result<PartDone, ReprocessError> {
    let input_sha256 = sha256_file(&part.input)?;
    let finished = |rows, skipped| PartDone {
        input: part.input.clone(),
        output: part.output.clone(),
        input_sha256: input_sha256.clone(),
        rows,
        skipped,
    };
    if part.output.is_file()
        && let Ok(meta) = file_meta(&part.output)
        && meta.extra.get(INPUT_SHA256).map(String::as_str) == Some(input_sha256.as_str())
        && meta.extra.get(CALIBRATION_SHA256).map(String::as_str) == Some(calibration_sha256)
    {
        let rows = magpipe_schemas::io::parquet::row_count(&part.output)?;
        return Ok(finished(rows, true));
    }
    let (raw, raw_meta) = read_parquet::<RawFrame>(&part.input)?;
    let mut corrected: Vec<CorrectedFrame> = Vec::with_capacity(raw.len());
    correction.apply_all(&raw, &mut corrected);
    let mut meta = FileMeta::new(raw_meta.instrument_id.clone())
        .with("stream", "corrected")
        .with("reprocessed_from", part.input.display().to_string())
        .with(INPUT_SHA256, input_sha256.clone())
        .with(CALIBRATION_SHA256, calibration_sha256);
    meta.calibration_id = calibration_id.to_string();
    let dir = part.output.parent().unwrap_or(Path::new("."));
    std::fs::create_dir_all(dir).map_err(|source| ReprocessError::Io { path: dir.to_path_buf(), source })?;
    let partial = part.output.with_extension("parquet.partial");
    let rows = write_parquet(&partial, &corrected, &meta).inspect_err(|_| {
        let _ = std::fs::remove_file(&partial);
    })?;
    std::fs::rename(&partial, &part.output)
        .map_err(|source| ReprocessError::Io { path: part.output.clone(), source })?;
    Ok(finished(rows, false))
}
