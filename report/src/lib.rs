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
pub mod map;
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
    #[error(transparent)]
    Manifest(#[from] magpipe_pipeline::manifest::ManifestError),
    #[error(transparent)]
    Map(magpipe_grid::GridError),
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

#[cfg(test)]
mod tests {
    use magpipe_schemas::calibration::{
        Calibration, CalibrationKind, PRECAL_PARAMS, Param, PrecalResult, Provenance, SensorCalibration,
    };

    use super::*;

    #[test]
    fn errors_name_what_the_user_gave() {
        let dir = tempfile::tempdir().unwrap();
        let missing = dir.path().join("nothere");
        let e = write(&missing, None).unwrap_err().to_string();
        assert!(e.contains("nothere: no such run directory"), "{e}");
        let e = write(dir.path(), None).unwrap_err().to_string();
        assert!(e.contains("nothing to report") && e.contains("calibration.toml"), "{e}");
    }

    /// A pre-calibration alone (`magpipe precal`'s file) in a folder
    /// without streams: the page says what it holds and what it lacks.
    #[test]
    fn a_calibration_without_streams_still_reports_its_parameters() {
        let dir = tempfile::tempdir().unwrap();
        let mut cal = Calibration::new(CalibrationKind::Estimate, "tmg-x", "s1", Provenance::default());
        cal.sensors.push(SensorCalibration {
            id: "s1".into(),
            precal: Some(PrecalResult {
                residual_rms_nt: Some(1.25),
                frames_used: Some(3000),
                params: PRECAL_PARAMS.iter().map(|n| (n.to_string(), Param::estimate(0.5, 0.01, None))).collect(),
            }),
            pose: None,
            pose_variants: Vec::new(),
        });
        cal.save(&dir.path().join("calibration.toml")).unwrap();
        let w = write(dir.path(), None).unwrap();
        assert_eq!(w.calibration_passed, Some(true));
        assert!(!w.survey);
        let page = std::fs::read_to_string(&w.path).unwrap();
        assert!(page.contains("pre-calibration only"), "the verdict");
        assert!(page.contains("1.250 nT over 3000 frames"), "the residual, from the file");
        assert!(page.contains("recorded no sweep frames") && page.contains("No instrument.toml"), "what it lacks");
        assert!(page.contains("offset_x_nt") && page.contains("+0.500"), "the parameter table");
    }
}
