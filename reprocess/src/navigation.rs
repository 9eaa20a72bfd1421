//! A recorded run's navigation, for placing its reprocessed frames on the
//! map as its live `georeference` stage did (docs/method.md §9).
//!
//! The whole of `RUN/nav/` is read into one track; the origin and the date
//! of the main field are the run's own `georeference` stage's, from the
//! copy of the pipeline the run keeps (`RUN/.magpipe/pipeline.toml`); a run
//! without that stage gets the first navigation row as origin and no main
//! field. The mounting (lever arm, boresight) is the instrument's.

use std::path::{Path, PathBuf};

use magpipe_georeference::stage::GeoreferenceParams;
use magpipe_georeference::{Georeferencer, LineConfig, MainField, Mounting, NavTrack};
use magpipe_pipeline::config::PipelineFile;
use magpipe_pipeline::manifest::RunInfo;
use magpipe_pipeline::recorder::existing_parts;
use magpipe_schemas::NavFrame;
use magpipe_schemas::instrument::Instrument;
use magpipe_schemas::io::parquet::read_parquet;
use magpipe_schemas::provenance::{sha256_file, sha256_hex};

use crate::ReprocessError;

/// The run's navigation, ready to place frames.
#[derive(Debug)]
pub struct RunNavigation {
    pub track: NavTrack,
    pub geo: Georeferencer,
    /// How its stage split the track into survey lines.
    pub lines: LineConfig,
    pub summary: NavigationSummary,
}

/// What `reprocess.json` says of a run's navigation.
#[derive(Debug, Clone, serde::Serialize)]
pub struct NavigationSummary {
    pub rows: u64,
    pub parts: usize,
    /// The local frame's origin: latitude, longitude (deg), height (m);
    /// `None`: the first navigation row.
    pub origin_deg: Option<[f64; 3]>,
    /// The main field's date.
    pub date: Option<String>,
    /// The pipeline file these came from, when the run had a
    /// `georeference` stage.
    pub params_from: Option<PathBuf>,
    /// Of the navigation parts' hashes and the parameters: a geo part made
    /// with another navigation or origin is redone.
    pub sha256: String,
}

impl RunNavigation {
    /// `run_dir`'s navigation, or `None` when it recorded none.
    pub fn load(run_dir: &Path, instrument: &Instrument) -> Result<Option<Self>, ReprocessError> {
        let parts = existing_parts(&run_dir.join("nav"));
        if parts.is_empty() {
            return Ok(None);
        }
        let (params, params_from) = georeference_params(run_dir)?;
        let mut rows: Vec<NavFrame> = Vec::new();
        let mut hashes = Vec::with_capacity(parts.len());
        for p in &parts {
            rows.extend(read_parquet::<NavFrame>(p)?.0);
            hashes.push(sha256_file(p)?);
        }
        let origin = params.as_ref().and_then(GeoreferenceParams::origin);
        let lines = params.as_ref().map_or_else(LineConfig::default, GeoreferenceParams::lines);
        let (origin_deg, date) = params.map(|p| (p.origin_deg, p.date)).unwrap_or_default();
        let nav_err = |message: String| ReprocessError::Archive { path: run_dir.join("nav"), message };
        let track = NavTrack::new(&rows, origin).map_err(|e| nav_err(e.to_string()))?;
        // As the live stage: a main field needs a place on WGS84, which a
        // local navigation without an origin does not give.
        let main_field = match (&date, track.frame()) {
            (Some(d), Some(frame)) => Some(MainField::new(frame, d).map_err(nav_err)?),
            _ => None,
        };
        let geo = Georeferencer { mounting: Mounting::from_spec(&instrument.navigation), main_field };
        hashes.push(format!("origin_deg={origin_deg:?} date={date:?}"));
        let summary = NavigationSummary {
            rows: rows.len() as u64,
            parts: parts.len(),
            origin_deg,
            date,
            params_from,
            sha256: sha256_hex(hashes.join("\n").as_bytes()),
        };
        Ok(Some(Self { track, geo, lines, summary }))
    }
}

/// The run's `georeference` stage's parameters and the pipeline copy they
/// were read from; `(None, None)` when it kept no copy or had no such stage.
fn georeference_params(run_dir: &Path) -> Result<(Option<GeoreferenceParams>, Option<PathBuf>), ReprocessError> {
    let copy = RunInfo::pipeline_copy(run_dir);
    if !copy.is_file() {
        return Ok((None, None));
    }
    let file = PipelineFile::load_unchecked(&copy)
        .map_err(|e| ReprocessError::Archive { path: copy.clone(), message: e.to_string() })?;
    let Some(stage) = file.stages.iter().find(|s| s.kind.get_ref() == "georeference") else {
        return Ok((None, None));
    };
    let params = stage
        .params_as::<GeoreferenceParams>()
        .map_err(|message| ReprocessError::Archive { path: copy.clone(), message })?;
    Ok((Some(params), Some(copy)))
}
