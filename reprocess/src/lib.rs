//! Archives reprocessed with a new calibration, every core busy:
//! `magpipe reprocess ARCHIVE --calibration FILE --instrument FILE --out DIR`.
//!
//! The unit of work is one recorded part (`RUN/raw/part-NNNNN.parquet`, a
//! Parquet file of raw frames, whole by construction): parts are
//! independent, so workers take them from one queue and each reads,
//! corrects and writes its part alone. The output mirrors the archive
//! (`DIR/RUN/corrected/part-NNNNN.parquet`, same name, same rows, same
//! `seq`s) and, for a run that recorded its navigation, the same frames on
//! the map (`DIR/RUN/geo/part-NNNNN.parquet`, [`navigation`]), its survey
//! lines numbered over the run's parts in order once all are placed. Each file is
//! written as `.partial` and renamed, so a killed run leaves only whole
//! parts. Each output's footer holds the SHA-256 of the part it came from,
//! of the calibration, of the instrument and (geo) of the navigation; a
//! resumed run skips a part whose outputs say all of them, and redoes any
//! other. `DIR/reprocess.json` names the calibration and lists every run
//! and part.

pub mod navigation;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Instant;

use magpipe_correction::{Correction, CorrectionError, Level};
use magpipe_georeference::{Georeferencer, LineConfig, LineTracker};
use magpipe_schemas::calibration::Calibration;
use magpipe_schemas::instrument::Instrument;
use magpipe_schemas::io::parquet::{file_meta, read_parquet, write_parquet};
use magpipe_schemas::provenance::sha256_file;
use magpipe_schemas::{CorrectedFrame, FileMeta, GeoFrame, RawFrame, Record, SchemaError};

use navigation::{NavigationSummary, RunNavigation};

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

/// One recorded part and where its reprocessed versions go.
#[derive(Debug, Clone, PartialEq)]
pub struct Part {
    /// The run's directory, relative to the archive.
    pub run: PathBuf,
    pub input: PathBuf,
    /// `DIR/RUN/corrected/NAME`.
    pub output: PathBuf,
    /// `DIR/RUN/geo/NAME`, written when the run has navigation.
    pub geo_output: PathBuf,
}

/// Every raw part under `archive` (any depth: a season of runs, or one
/// run), in path order, with its outputs under `out`.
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
                    parts.push(Part {
                        output: out.join(&run).join("corrected").join(&name),
                        geo_output: out.join(&run).join("geo").join(&name),
                        run: run.clone(),
                        input,
                    });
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
    /// The geo part, when the run has navigation.
    pub geo_output: Option<PathBuf>,
    pub input_sha256: String,
    pub rows: u64,
    /// Frames the navigation does not cover (flag `NAV_MISSING` in the
    /// geo part).
    pub without_position: u64,
    /// Already done by an earlier run with the same inputs.
    pub skipped: bool,
}

/// One run of the archive.
#[derive(Debug, Clone, serde::Serialize)]
pub struct RunDone {
    pub run: PathBuf,
    pub parts: usize,
    /// `None`: the run recorded no navigation, so no geo stream.
    pub navigation: Option<NavigationSummary>,
}

/// Where the workers' time went, summed over them, s.
#[derive(Debug, Clone, Copy, Default, serde::Serialize)]
pub struct BusyS {
    pub hash: f64,
    pub read: f64,
    pub correct: f64,
    pub georeference: f64,
    pub write: f64,
}

impl BusyS {
    fn add(&mut self, o: &BusyS) {
        self.hash += o.hash;
        self.read += o.read;
        self.correct += o.correct;
        self.georeference += o.georeference;
        self.write += o.write;
    }
}

#[derive(Debug, Clone, serde::Serialize)]
pub struct Summary {
    pub archive: PathBuf,
    pub calibration: PathBuf,
    pub calibration_id: String,
    pub calibration_sha256: String,
    pub instrument: PathBuf,
    pub instrument_sha256: String,
    pub jobs: usize,
    pub frames: u64,
    pub seconds: f64,
    pub busy_s: BusyS,
    pub runs: Vec<RunDone>,
    pub parts: Vec<PartDone>,
}

impl Summary {
    pub fn skipped(&self) -> usize {
        self.parts.iter().filter(|p| p.skipped).count()
    }

    /// Parts placed on the map.
    pub fn georeferenced(&self) -> usize {
        self.parts.iter().filter(|p| p.geo_output.is_some()).count()
    }
}

/// A run's navigation, read when its first part is taken and dropped
/// after its last: a season's tracks are never all in memory.
struct RunSlot {
    dir: PathBuf,
    loaded: Option<Option<Arc<RunNavigation>>>,
    summary: Option<NavigationSummary>,
    /// How its lines are numbered, kept past the navigation.
    lines: LineConfig,
    parts: usize,
    remaining: usize,
}

impl RunSlot {
    fn take(&mut self, inst: &Instrument) -> Result<Option<Arc<RunNavigation>>, ReprocessError> {
        if self.loaded.is_none() {
            let nav = RunNavigation::load(&self.dir, inst)?;
            self.summary = nav.as_ref().map(|n| n.summary.clone());
            self.lines = nav.as_ref().map_or_else(LineConfig::default, |n| n.lines);
            self.loaded = Some(nav.map(Arc::new));
        }
        Ok(self.loaded.clone().flatten())
    }

    fn part_done(&mut self) {
        self.remaining -= 1;
        if self.remaining == 0 {
            self.loaded = Some(None);
        }
    }
}

fn lock(m: &Mutex<RunSlot>) -> std::sync::MutexGuard<'_, RunSlot> {
    m.lock().unwrap_or_else(|e| e.into_inner())
}

/// The files every part is made with and their hashes.
struct Inputs<'a> {
    correction: Correction,
    calibration_id: &'a str,
    calibration_sha256: &'a str,
    instrument_sha256: &'a str,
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
    let discovered = discover(archive, out)?;
    let parts = &discovered;
    let cal = Calibration::load(calibration)?;
    let inst = Instrument::load(instrument)?;
    let calibration_sha256 = sha256_file(calibration)?;
    let instrument_sha256 = sha256_file(instrument)?;
    let inputs = Inputs {
        correction: Correction::new(&cal, &inst, Level::Full)?,
        calibration_id: &cal.id,
        calibration_sha256: &calibration_sha256,
        instrument_sha256: &instrument_sha256,
    };
    let mut runs: BTreeMap<PathBuf, Mutex<RunSlot>> = BTreeMap::new();
    for p in parts {
        let slot = runs.entry(p.run.clone()).or_insert_with(|| {
            Mutex::new(RunSlot {
                dir: archive.join(&p.run),
                loaded: None,
                summary: None,
                lines: LineConfig::default(),
                parts: 0,
                remaining: 0,
            })
        });
        let slot = slot.get_mut().unwrap_or_else(|e| e.into_inner());
        slot.parts += 1;
        slot.remaining += 1;
    }
    let next = AtomicUsize::new(0);
    let done: Mutex<Vec<Option<PartDone>>> = Mutex::new(vec![None; parts.len()]);
    let failed: Mutex<Option<ReprocessError>> = Mutex::new(None);
    let busy: Mutex<BusyS> = Mutex::new(BusyS::default());
    let jobs = jobs.max(1).min(parts.len());
    std::thread::scope(|s| {
        for _ in 0..jobs {
            s.spawn(|| {
                let mut mine = BusyS::default();
                loop {
                    let i = next.fetch_add(1, Ordering::Relaxed);
                    if i >= parts.len() || failed.lock().map(|f| f.is_some()).unwrap_or(true) {
                        break;
                    }
                    let part = &parts[i];
                    let slot = &runs[&part.run];
                    // The run's lock only while its navigation is taken,
                    // not while the part is made.
                    let nav = lock(slot).take(&inst);
                    let result = nav.and_then(|nav| one_part(part, &inputs, nav.as_deref(), &mut mine));
                    lock(slot).part_done();
                    match result {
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
                busy.lock().unwrap_or_else(|e| e.into_inner()).add(&mine);
            });
        }
    });
    if let Some(e) = failed.into_inner().unwrap_or_else(|e| e.into_inner()) {
        return Err(e);
    }
    let parts: Vec<PartDone> = done.into_inner().unwrap_or_else(|e| e.into_inner()).into_iter().flatten().collect();
    // A survey line runs across parts: each run's are numbered in order
    // once all of them are on the map.
    let t = Instant::now();
    for (run, slot) in &runs {
        let geo: Vec<PathBuf> = discovered
            .iter()
            .zip(&parts)
            .filter(|(p, _)| &p.run == run)
            .filter_map(|(_, d)| d.geo_output.clone())
            .collect();
        number_lines(&geo, lock(slot).lines)?;
    }
    let mut busy = busy.into_inner().unwrap_or_else(|e| e.into_inner());
    busy.georeference += t.elapsed().as_secs_f64();
    let runs = runs
        .into_iter()
        .map(|(run, slot)| {
            let slot = slot.into_inner().unwrap_or_else(|e| e.into_inner());
            RunDone { run, parts: slot.parts, navigation: slot.summary }
        })
        .collect();
    let summary = Summary {
        archive: archive.to_path_buf(),
        calibration: calibration.to_path_buf(),
        calibration_id: cal.id.clone(),
        calibration_sha256: calibration_sha256.clone(),
        instrument: instrument.to_path_buf(),
        instrument_sha256: instrument_sha256.clone(),
        jobs,
        frames: parts.iter().map(|p| p.rows).sum(),
        seconds: started.elapsed().as_secs_f64(),
        busy_s: busy,
        runs,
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
const INSTRUMENT_SHA256: &str = "instrument_sha256";
const NAVIGATION_SHA256: &str = "navigation_sha256";
/// Of a geo part: its frames the navigation does not cover.
const WITHOUT_POSITION: &str = "frames_without_position";

/// Whether `path` was made from exactly `keys` (footer key, hash).
fn made_from(path: &Path, keys: &[(&str, &str)]) -> bool {
    path.is_file()
        && file_meta(path).is_ok_and(|meta| keys.iter().all(|(k, v)| meta.extra.get(*k).map(String::as_str) == Some(v)))
}

fn one_part(
    part: &Part,
    inputs: &Inputs<'_>,
    nav: Option<&RunNavigation>,
    busy: &mut BusyS,
) -> Result<PartDone, ReprocessError> {
    let t = Instant::now();
    let input_sha256 = sha256_file(&part.input)?;
    busy.hash += t.elapsed().as_secs_f64();
    let mut keys = vec![
        (INPUT_SHA256, input_sha256.as_str()),
        (CALIBRATION_SHA256, inputs.calibration_sha256),
        (INSTRUMENT_SHA256, inputs.instrument_sha256),
    ];
    let corrected_done = made_from(&part.output, &keys);
    if let Some(n) = nav {
        keys.push((NAVIGATION_SHA256, n.summary.sha256.as_str()));
    }
    let finished = |rows, without_position, skipped| PartDone {
        input: part.input.clone(),
        output: part.output.clone(),
        geo_output: nav.map(|_| part.geo_output.clone()),
        input_sha256: input_sha256.clone(),
        rows,
        without_position,
        skipped,
    };
    if corrected_done && (nav.is_none() || made_from(&part.geo_output, &keys)) {
        let rows = magpipe_schemas::io::parquet::row_count(&part.output)?;
        let without = match nav {
            Some(_) => file_meta(&part.geo_output)?.extra.get(WITHOUT_POSITION).and_then(|v| v.parse().ok()),
            None => Some(0),
        };
        // A geo part without its count is redone.
        if let Some(without) = without {
            return Ok(finished(rows, without, true));
        }
    }
    let t = Instant::now();
    let (raw, raw_meta) = read_parquet::<RawFrame>(&part.input)?;
    busy.read += t.elapsed().as_secs_f64();
    let t = Instant::now();
    let mut corrected: Vec<CorrectedFrame> = Vec::with_capacity(raw.len());
    inputs.correction.apply_all(&raw, &mut corrected);
    busy.correct += t.elapsed().as_secs_f64();
    let meta = |stream: &str, keys: &[(&str, &str)]| {
        let mut m = FileMeta::new(raw_meta.instrument_id.clone())
            .with("stream", stream)
            .with("reprocessed_from", part.input.display().to_string());
        for (k, v) in keys {
            m = m.with(*k, *v);
        }
        m.calibration_id = inputs.calibration_id.to_string();
        m
    };
    let mut without_position = 0;
    // The geo part first: a part whose corrected file is there but not its
    // geo file is redone whole.
    if let Some(n) = nav {
        let t = Instant::now();
        let mut hint = 0;
        let geo: Vec<GeoFrame> = corrected
            .iter()
            .map(|f| {
                n.geo.on_track(&n.track, f, &mut hint).unwrap_or_else(|| {
                    without_position += 1;
                    Georeferencer::without_navigation(f)
                })
            })
            .collect();
        busy.georeference += t.elapsed().as_secs_f64();
        let t = Instant::now();
        let count = without_position.to_string();
        let mut m = meta("geo", &keys);
        m = m.with(WITHOUT_POSITION, count);
        write_whole(&part.geo_output, &geo, &m)?;
        busy.write += t.elapsed().as_secs_f64();
    }
    let t = Instant::now();
    let rows = write_whole(&part.output, &corrected, &meta("corrected", &keys[..3]))?;
    busy.write += t.elapsed().as_secs_f64();
    Ok(finished(rows, without_position, false))
}

/// Numbers the survey lines of one run's geo parts (in order) as the live
/// georeference stage numbers its stream (docs/method.md §9, *Lines*); a
/// part whose lines are already these is left as it is.
fn number_lines(geo_parts: &[PathBuf], cfg: LineConfig) -> Result<(), ReprocessError> {
    let mut tracker = LineTracker::new(cfg);
    let mut waiting = Waiting::new();
    let mut labelled = Vec::new();
    for path in geo_parts {
        let (frames, meta) = read_parquet::<GeoFrame>(path)?;
        tracker.push(&frames, &mut labelled);
        waiting.push_back((path.clone(), meta, frames));
        write_numbered(&mut waiting, &mut labelled)?;
    }
    tracker.finish(&mut labelled);
    write_numbered(&mut waiting, &mut labelled)
}

/// Geo parts read and not yet written back: path, footer, frames as read.
type Waiting = std::collections::VecDeque<(PathBuf, FileMeta, Vec<GeoFrame>)>;

/// Writes back each waiting part whose frames are all `labelled`.
fn write_numbered(waiting: &mut Waiting, labelled: &mut Vec<GeoFrame>) -> Result<(), ReprocessError> {
    while waiting.front().is_some_and(|(_, _, frames)| labelled.len() >= frames.len()) {
        let Some((path, meta, frames)) = waiting.pop_front() else { break };
        let numbered: Vec<GeoFrame> = labelled.drain(..frames.len()).collect();
        if numbered.iter().zip(&frames).any(|(a, b)| a.line != b.line) {
            write_whole(&path, &numbered, &meta)?;
        }
    }
    Ok(())
}

/// `frames` to `path`, through `path.partial`: whole or not at all.
fn write_whole<R: Record>(path: &Path, frames: &[R], meta: &FileMeta) -> Result<u64, ReprocessError> {
    let dir = path.parent().unwrap_or(Path::new("."));
    std::fs::create_dir_all(dir).map_err(|source| ReprocessError::Io { path: dir.to_path_buf(), source })?;
    let partial = path.with_extension("parquet.partial");
    let rows = write_parquet(&partial, frames, meta).inspect_err(|_| {
        let _ = std::fs::remove_file(&partial);
    })?;
    std::fs::rename(&partial, path).map_err(|source| ReprocessError::Io { path: path.to_path_buf(), source })?;
    Ok(rows)
}
