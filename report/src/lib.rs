//! One self-contained HTML page per run directory (`RUN/report.html`):
//! the calibration (verdict, pre-calibration per sensor, the bench, the
//! relative pose, the closing check) and the survey (field, tensor,
//! targets), as the run's files hold them. Nothing is recomputed: every
//! number shown is read from `calibration.toml` or a recorded stream, so
//! the page and the files cannot disagree. Figures are inline SVG; the page
//! needs no network.

use std::path::{Path, PathBuf};

use magpipe_schemas::SchemaError;
use magpipe_schemas::io::parquet::read_parquet;

mod calibration;
pub mod html;
pub mod plot;
mod survey;

#[derive(Debug, thiserror::Error)]
pub enum ReportError {
    #[error("{0}: no such run directory")]
    NoRun(PathBuf),
    #[error(
        "{0}: nothing to report — a run directory with calibration.toml, or a `corrected` or `targets` stream, was expected"
    )]
    Nothing(PathBuf),
    #[error("{path}: {source}")]
    Io { path: PathBuf, source: std::io::Error },
    #[error("{path}: {source}")]
    Json { path: PathBuf, source: serde_json::Error },
    #[error(transparent)]
    Schema(#[from] SchemaError),
    #[error("drawing a figure: {0}")]
    Plot(String),
}

/// What a written report holds.
#[derive(Debug, Clone, PartialEq)]
pub struct Written {
    pub path: PathBuf,
    /// The calibration's closing check passed; `None` without a calibration.
    pub calibration_passed: Option<bool>,
    pub survey: bool,
}

/// Whether `run` holds anything a report shows.
pub fn has_content(run: &Path) -> bool {
    run.join("calibration.toml").is_file() || run.join("corrected").is_dir() || run.join("targets").is_dir()
}

/// Writes `out` (default `RUN/report.html`) for run directory `run`.
pub fn write(run: &Path, out: Option<&Path>) -> Result<Written, ReportError> {
    if !run.is_dir() {
        return Err(ReportError::NoRun(run.to_path_buf()));
    }
    if !has_content(run) {
        return Err(ReportError::Nothing(run.to_path_buf()));
    }
    let mut page = html::Page::default();
    let calibration_passed =
        if run.join("calibration.toml").is_file() { Some(calibration::section(&mut page, run)?) } else { None };
    let survey = run.join("corrected").is_dir() || run.join("targets").is_dir();
    if survey {
        survey::section(&mut page, run)?;
    }
    let title = format!(
        "magpipe report — {}",
        run.file_name().map_or(run.display().to_string(), |n| n.to_string_lossy().into())
    );
    let path = out.map_or_else(|| run.join("report.html"), Path::to_path_buf);
    std::fs::write(&path, page.finish(&title)).map_err(|e| ReportError::Io { path: path.clone(), source: e })?;
    Ok(Written { path, calibration_passed, survey })
}

/// Every part of a recorded stream, in part order.
pub(crate) fn read_stream<R: magpipe_schemas::Record>(dir: &Path) -> Result<Vec<R>, ReportError> {
    let mut parts: Vec<PathBuf> = std::fs::read_dir(dir)
        .map_err(|e| ReportError::Io { path: dir.to_path_buf(), source: e })?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|x| x == "parquet"))
        .collect();
    parts.sort();
    let mut out = Vec::new();
    for p in parts {
        out.extend(read_parquet::<R>(&p)?.0);
    }
    Ok(out)
}
