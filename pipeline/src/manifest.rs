//! `RUN/manifest.json`: what a run did, judged from what it left.
//!
//! Written by the launcher on every way a run ends, and by `magpipe recover`
//! for a run whose launcher died. Every recorded stream is read back from its
//! parts (the `seq` column) and checked for exactly one copy of every frame;
//! every stage's own report says what its input looked like. Anything lost,
//! duplicated or unfinished is a *problem*: the run's exit status is then
//! non-zero and the problems are listed, each naming the stream or stage.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

use magpipe_schemas::provenance::{sha256_file, sha256_hex};
use serde::{Deserialize, Serialize};

use crate::config::PipelineFile;
use crate::env::status_dir;
use crate::recorder::existing_parts;
use crate::seq::{SeqEvent, SeqTracker};
use crate::status::{SeqCounts, StageStatus};

/// What was started, written to `RUN/.magpipe/run.json` before any stage.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct RunInfo {
    pub run_id: String,
    pub pipeline_name: String,
    pub pipeline_file: PathBuf,
    pub started_utc: String,
    pub launcher_pid: u32,
    /// Every input file, hashed when the run started.
    pub inputs_sha256: BTreeMap<String, String>,
}

impl RunInfo {
    pub fn path(run_dir: &Path) -> PathBuf {
        status_dir(run_dir).join("run.json")
    }

    /// A copy of the pipeline file as it was run (for `magpipe recover`).
    pub fn pipeline_copy(run_dir: &Path) -> PathBuf {
        status_dir(run_dir).join("pipeline.toml")
    }

    pub fn write(&self, run_dir: &Path) -> std::io::Result<()> {
        std::fs::copy(&self.pipeline_file, Self::pipeline_copy(run_dir))?;
        std::fs::write(Self::path(run_dir), serde_json::to_vec_pretty(self).map_err(std::io::Error::other)?)
    }

    pub fn read(run_dir: &Path) -> std::io::Result<Self> {
        serde_json::from_slice(&std::fs::read(Self::path(run_dir))?).map_err(std::io::Error::other)
    }
}

/// Hashes of the pipeline file and of every stage parameter that names an
/// existing file or stream directory (scenario, replayed data, calibration,
/// instrument, …), keyed `STAGE.PARAM`.
pub fn hash_inputs(
    pipeline: &Path,
    file: &PipelineFile,
) -> Result<BTreeMap<String, String>, magpipe_schemas::SchemaError> {
    let mut out = BTreeMap::new();
    out.insert("pipeline".to_string(), sha256_file(pipeline)?);
    let base = pipeline.parent().unwrap_or(Path::new("."));
    for s in &file.stages {
        let mut paths: Vec<(String, PathBuf)> =
            s.params.get_ref().iter().filter_map(|(k, v)| Some((k.clone(), base.join(v.as_str()?)))).collect();
        if let Some(c) = &s.command {
            paths.push(("command".into(), base.join(c)));
        }
        for (key, path) in paths {
            let name = format!("{}.{key}", s.name.get_ref());
            if path.is_file() {
                out.insert(name, sha256_file(&path)?);
            } else if path.is_dir() {
                // A stream directory: the hash of its parts' hashes, in order.
                let parts = existing_parts(&path);
                if !parts.is_empty() {
                    let hashes = parts.iter().map(|p| sha256_file(p)).collect::<Result<Vec<_>, _>>()?;
                    out.insert(name, sha256_hex(hashes.join("\n").as_bytes()));
                }
            }
        }
    }
    Ok(out)
}

/// The params whose files a run keeps a copy of, so that what it recorded
/// can be reprocessed and reported with nothing from outside it; and the
/// `navigation` kind's `file`. Recorded data a stage replays is not copied.
const CARRIED: [&str; 3] = ["instrument", "calibration", "scenario"];

/// Where a run keeps its copies: `RUN/inputs/STAGE.PARAM.EXT`.
pub fn inputs_dir(run_dir: &Path) -> PathBuf {
    run_dir.join("inputs")
}

/// Copies into [`inputs_dir`] each file a stage of `file` reads that
/// [`CARRIED`] names, as it was when the run started. A TOML file is
/// written resolved (its `base` files merged in), and a scenario's
/// instrument is carried beside it and named by it, so every copy reads on
/// its own.
pub fn carry_inputs(pipeline: &Path, file: &PipelineFile, run_dir: &Path) -> Result<(), CarryError> {
    let base = pipeline.parent().unwrap_or(Path::new("."));
    let dir = inputs_dir(run_dir);
    for s in &file.stages {
        let stage = s.name.get_ref();
        for (key, value) in s.params.get_ref() {
            let carried = CARRIED.contains(&key.as_str()) || (s.kind.get_ref() == "navigation" && key == "file");
            let Some(path) = value.as_str().map(|v| base.join(v)).filter(|p| carried && p.is_file()) else {
                continue;
            };
            std::fs::create_dir_all(&dir).map_err(|e| CarryError::io(&dir, e))?;
            if path.extension().is_none_or(|e| e != "toml") {
                let to = dir.join(format!("{stage}.{key}.{}", path.extension().unwrap_or_default().to_string_lossy()));
                std::fs::copy(&path, &to).map_err(|e| CarryError::io(&to, e))?;
                continue;
            }
            let mut table = resolved(&path)?;
            if key == "scenario"
                && let Some(toml::Value::String(inst)) = table.get("instrument")
            {
                let inst_path = path.parent().unwrap_or(Path::new(".")).join(inst);
                let name = format!("{stage}.instrument.toml");
                write_toml(&dir.join(&name), &resolved(&inst_path)?)?;
                table.insert("instrument".into(), toml::Value::String(name));
            }
            write_toml(&dir.join(format!("{stage}.{key}.toml")), &table)?;
        }
    }
    Ok(())
}

fn resolved(path: &Path) -> Result<toml::Table, CarryError> {
    let text = std::fs::read_to_string(path).map_err(|e| CarryError::io(path, e))?;
    magpipe_schemas::instrument::with_base(path, &text).map_err(|e| CarryError::Read(e.to_string()))
}

fn write_toml(to: &Path, table: &toml::Table) -> Result<(), CarryError> {
    let text = toml::to_string_pretty(table).map_err(|e| CarryError::Read(format!("{}: {e}", to.display())))?;
    std::fs::write(to, text).map_err(|e| CarryError::io(to, e))
}

/// Why a run could not keep a copy of an input.
#[derive(Debug, thiserror::Error)]
pub enum CarryError {
    #[error("{path}: {source}")]
    Io { path: PathBuf, source: std::io::Error },
    #[error("{0}")]
    Read(String),
}

impl CarryError {
    fn io(path: &Path, source: std::io::Error) -> Self {
        Self::Io { path: path.to_path_buf(), source }
    }
}

/// The copies of `param` files (`instrument`, …) that the runs under
/// `archive` carry, at any depth, in order.
pub fn carried(archive: &Path, param: &str) -> Vec<PathBuf> {
    let mut found = Vec::new();
    let mut dirs = vec![archive.to_path_buf()];
    while let Some(d) = dirs.pop() {
        for e in std::fs::read_dir(&d).into_iter().flatten().flatten() {
            let p = e.path();
            if p.is_dir() {
                dirs.push(p);
            } else if d.file_name().is_some_and(|n| n == "inputs")
                && p.file_stem().and_then(|s| s.to_str()).is_some_and(|s| s.ends_with(&format!(".{param}")))
            {
                found.push(p);
            }
        }
    }
    found.sort();
    found
}

/// The source counter of frames the instrument sent that never arrived.
pub const LOST_AT_SOURCE: &str = "instrument_missing";

/// How one supervised process ended.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct ProcessEnd {
    pub name: String,
    pub restarts: u32,
    pub exit: String,
}

/// How the run as a whole ended.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum RunEnd {
    /// Every process ended by itself.
    Finished,
    /// A stage failed for good; the others were stopped.
    Failed { stage: String, status: String },
    /// SIGINT/SIGTERM of the launcher.
    Interrupted,
    /// The launcher died; found by `magpipe recover` or the next run.
    LauncherLost,
}

/// How a run ended, as its manifest says.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum RunStatus {
    /// Every process finished and every frame is there once.
    Complete,
    /// Every process finished, with problems (frames lost, a stage's error).
    Incomplete,
    /// A stage failed for good; the others were stopped.
    Failed,
    /// Stopped before its sources ended: a signal, or a launcher that died.
    Interrupted,
}

impl std::fmt::Display for RunStatus {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            RunStatus::Complete => "complete",
            RunStatus::Incomplete => "incomplete",
            RunStatus::Failed => "failed",
            RunStatus::Interrupted => "interrupted",
        })
    }
}

/// What the launcher and `magpipe recover` need to know of a manifest.
#[derive(Debug, Clone)]
pub struct Verdict {
    pub path: PathBuf,
    pub status: RunStatus,
    pub problems: Vec<String>,
    /// What `magpipe recover` kept of open parts from their journals.
    pub salvaged: Vec<String>,
}

impl Verdict {
    pub fn is_complete(&self) -> bool {
        self.status == RunStatus::Complete
    }
}

/// `RUN/manifest.json`, as written and as read back (`magpipe inspect`,
/// the report).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Manifest {
    pub status: RunStatus,
    /// Everything lost, duplicated or unfinished, each naming its stream or stage.
    pub problems: Vec<String>,
    /// The pipeline's `name`.
    pub pipeline: String,
    pub pipeline_file: PathBuf,
    pub software_version: String,
    pub run_id: String,
    pub started_utc: String,
    pub created_utc: String,
    /// The run's duration, s (none when `magpipe recover` wrote it).
    pub elapsed_s: Option<f64>,
    /// Every input file, hashed when the run started (`STAGE.PARAM`).
    pub inputs_sha256: BTreeMap<String, String>,
    /// Each recorded stream, read back from its parts.
    pub streams: BTreeMap<String, StreamEntry>,
    pub stages: Vec<StageEntry>,
    /// The calibrations each correcting stage applied, in order, as its
    /// `STAGE.calibrations.json` lists them.
    pub calibrations: BTreeMap<String, serde_json::Value>,
    pub processes: Vec<ProcessEnd>,
}

/// The error of a manifest that cannot be read.
#[derive(Debug, thiserror::Error)]
pub enum ManifestError {
    #[error("{path}: {source} (a run still going, or whose launcher died: `magpipe recover` writes it)")]
    Io { path: PathBuf, source: std::io::Error },
    #[error("{path}: not a magpipe manifest: {source}")]
    Json { path: PathBuf, source: serde_json::Error },
}

impl Manifest {
    pub fn path(run_dir: &Path) -> PathBuf {
        run_dir.join("manifest.json")
    }

    pub fn read(run_dir: &Path) -> Result<Self, ManifestError> {
        let path = Self::path(run_dir);
        let bytes = std::fs::read(&path).map_err(|source| ManifestError::Io { path: path.clone(), source })?;
        serde_json::from_slice(&bytes).map_err(|source| ManifestError::Json { path, source })
    }
}

/// A recorded stream in the manifest: its check, or why it could not be read.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(untagged)]
pub enum StreamEntry {
    Checked(StreamCheck),
    Unreadable { error: String },
}

/// A stage in the manifest: how its process ended and its last report.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct StageEntry {
    pub name: String,
    pub restarts: u32,
    pub exit: String,
    pub report: Option<StageStatus>,
}

/// `seq` continuity of a recorded stream, from its parts (`seq.frames` is
/// the number of rows).
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct StreamCheck {
    pub parts: usize,
    #[serde(flatten)]
    pub seq: SeqCounts,
    /// The first few missing ranges, `[first, last]`.
    pub missing_ranges: Vec<[u64; 2]>,
    pub schema: String,
}

/// Missing ranges listed in a manifest per stream.
const RANGES_LISTED: usize = 8;

/// Reads a recorded stream's parts back; `excused` are frames a stage
/// skipped by its `on_panic = "skip"` policy (not losses).
pub fn check_stream(dir: &Path, excused: &BTreeSet<u64>) -> Result<StreamCheck, magpipe_schemas::SchemaError> {
    let parts = existing_parts(dir);
    let mut c = StreamCheck { parts: parts.len(), ..Default::default() };
    let mut t = SeqTracker::new();
    for part in &parts {
        if c.schema.is_empty() {
            c.schema = magpipe_schemas::io::parquet::schema_name(part)?;
        }
        // One target per pass: its `seq` jumps by design.
        let sparse = c.schema == <magpipe_schemas::TargetFrame as magpipe_schemas::Record>::SCHEMA_NAME;
        for seq in magpipe_schemas::io::parquet::read_seqs(part)? {
            match t.observe(seq) {
                SeqEvent::Gap { .. } if sparse => {}
                SeqEvent::Gap { expected, seq } => {
                    let lost = (expected..seq).filter(|s| !excused.contains(s)).count() as u64;
                    if lost > 0 {
                        c.seq.gaps += 1;
                        c.seq.missing += lost;
                        if c.missing_ranges.len() < RANGES_LISTED {
                            c.missing_ranges.push([expected, seq - 1]);
                        }
                    }
                }
                SeqEvent::Duplicate { .. } => c.seq.duplicates += 1,
                SeqEvent::OutOfOrder { .. } => c.seq.out_of_order += 1,
                SeqEvent::InOrder => {}
            }
        }
    }
    let r = t.report();
    (c.seq.frames, c.seq.first_seq, c.seq.last_seq) = (r.frames, r.first, r.last);
    Ok(c)
}

/// Writes the manifest of the run in `run_dir` and judges it.
pub fn write(
    run_dir: &Path,
    file: &PipelineFile,
    info: &RunInfo,
    processes: &[ProcessEnd],
    end: &RunEnd,
    elapsed_s: Option<f64>,
) -> std::io::Result<Verdict> {
    let mut problems = Vec::new();
    let mut stages = Vec::new();
    let mut statuses: BTreeMap<String, StageStatus> = BTreeMap::new();
    for p in processes {
        let status = StageStatus::latest(run_dir, &p.name);
        match &status {
            None => problems.push(format!(
                "`{}` left no report ({}): what it had not passed on is unaccounted for",
                p.name, p.exit
            )),
            Some(s) => {
                if let Some(e) = &s.error {
                    problems.push(format!("`{}` failed: {e}", p.name));
                }
                if s.interrupted {
                    problems.push(format!("`{}` stopped before the end of its input", p.name));
                }
            }
        }
        if p.exit != crate::env::EXIT_OK && status.as_ref().is_none_or(|s| s.error.is_none()) {
            problems.push(format!("`{}` ended with {}", p.name, p.exit));
        }
        if let Some(s) = &status {
            statuses.insert(p.name.clone(), s.clone());
        }
        stages.push(StageEntry { name: p.name.clone(), restarts: p.restarts, exit: p.exit.clone(), report: status });
    }
    for s in statuses.values() {
        if let Some(&n) = s.counters.get(LOST_AT_SOURCE)
            && n > 0
        {
            problems.push(format!(
                "`{}`: the instrument's own counter skipped {n} frames: they were lost before magpipe (a UDP or serial link that dropped them)",
                s.name
            ));
        }
    }
    let excused: BTreeSet<u64> = statuses.values().flat_map(|s| s.skipped_seqs.iter().copied()).collect();
    for s in statuses.values() {
        if let Some(seq) = &s.input_seq
            && !s.input_lossy
        {
            let lost = if s.input_sparse { 0 } else { seq.missing.saturating_sub(excused.len() as u64) };
            if lost > 0 || seq.duplicates > 0 || seq.out_of_order > 0 {
                problems.push(format!(
                    "`{}` input: {lost} frames missing, {} duplicated, {} out of order",
                    s.name, seq.duplicates, seq.out_of_order
                ));
            }
        }
    }
    let mut streams = BTreeMap::new();
    for r in &file.pipeline.record {
        let name = r.get_ref();
        match check_stream(&run_dir.join(name), &excused) {
            Ok(c) => {
                if !c.seq.is_clean() {
                    let ranges: Vec<String> = c.missing_ranges.iter().map(|[a, b]| format!("{a}..={b}")).collect();
                    problems.push(format!(
                        "stream `{name}`: {} frames missing (seq {}), {} duplicated, {} out of order",
                        c.seq.missing,
                        if ranges.is_empty() { "-".into() } else { ranges.join(", ") },
                        c.seq.duplicates,
                        c.seq.out_of_order
                    ));
                }
                // A producer that was never restarted says how much it sent
                // (each of its outputs gets every frame it sends).
                let producer = file.stages.iter().find(|s| s.outputs.iter().any(|o| o.get_ref() == name));
                let sent = producer.and_then(|s| {
                    let st = statuses.get(s.name.get_ref())?;
                    let at = s.outputs.iter().position(|o| o.get_ref() == name)?;
                    (st.restart == 0 && st.error.is_none()).then(|| st.sent.get(at).copied().unwrap_or(st.frames_out))
                });
                if let Some(sent) = sent
                    && sent != c.seq.frames
                {
                    problems.push(format!("stream `{name}`: {sent} frames sent, {} recorded", c.seq.frames));
                }
                streams.insert(name.clone(), StreamEntry::Checked(c));
            }
            Err(e) => {
                problems.push(format!("stream `{name}`: {e}"));
                streams.insert(name.clone(), StreamEntry::Unreadable { error: e.to_string() });
            }
        }
    }
    // Parts left open by a process that was killed have no footer.
    for r in &file.pipeline.record {
        let _ = crate::recorder::clean_partials(&run_dir.join(r.get_ref()));
    }
    let status = match end {
        RunEnd::Failed { stage, status } => {
            problems.insert(0, format!("stage `{stage}` failed ({status}); the other stages were stopped"));
            RunStatus::Failed
        }
        RunEnd::Interrupted => {
            problems.insert(0, "the run was interrupted (SIGINT/SIGTERM) before its sources ended".into());
            RunStatus::Interrupted
        }
        RunEnd::LauncherLost => {
            problems.insert(0, "the launcher died before the run ended; finalised by `magpipe recover`".into());
            RunStatus::Interrupted
        }
        RunEnd::Finished if problems.is_empty() => RunStatus::Complete,
        RunEnd::Finished => RunStatus::Incomplete,
    };
    let mut calibrations = BTreeMap::new();
    for st in &file.stages {
        let log = run_dir.join(format!("{}.calibrations.json", st.name.get_ref()));
        if let Ok(text) = std::fs::read_to_string(&log)
            && let Ok(v) = serde_json::from_str::<serde_json::Value>(&text)
        {
            calibrations.insert(st.name.get_ref().clone(), v);
        }
    }
    let manifest = Manifest {
        status,
        problems,
        pipeline: file.pipeline.name.clone(),
        pipeline_file: info.pipeline_file.clone(),
        software_version: magpipe_schemas::columns::SOFTWARE_VERSION.to_string(),
        run_id: info.run_id.clone(),
        started_utc: info.started_utc.clone(),
        created_utc: magpipe_schemas::provenance::utc_now_rfc3339(),
        elapsed_s,
        inputs_sha256: info.inputs_sha256.clone(),
        streams,
        stages,
        calibrations,
        processes: processes.to_vec(),
    };
    let path = Manifest::path(run_dir);
    let tmp = path.with_extension("json.partial");
    std::fs::write(&tmp, serde_json::to_string_pretty(&manifest).map_err(std::io::Error::other)?)?;
    std::fs::rename(&tmp, &path)?;
    Ok(Verdict { path, status, problems: manifest.problems, salvaged: Vec::new() })
}

/// Finalises a run directory whose launcher died: the manifest from what
/// the stages left, marked interrupted.
pub fn recover(run_dir: &Path) -> Result<Verdict, String> {
    let info = RunInfo::read(run_dir).map_err(|e| format!("{}: not a magpipe run ({e})", run_dir.display()))?;
    let pipeline = RunInfo::pipeline_copy(run_dir);
    let file = PipelineFile::load_unchecked(&pipeline).map_err(|e| e.to_string())?;
    let mut processes: Vec<ProcessEnd> = file
        .pipeline
        .record
        .iter()
        .map(|r| crate::config::recorder_name(r.get_ref()))
        .chain(file.stages.iter().map(|s| s.name.get_ref().clone()))
        .map(|name| ProcessEnd { name, restarts: 0, exit: "unknown (the launcher died)".into() })
        .collect();
    for p in &mut processes {
        if let Some(s) = StageStatus::latest(run_dir, &p.name) {
            p.restarts = s.restart;
            p.exit = if s.error.is_some() { "failed".into() } else { crate::env::EXIT_OK.into() };
        }
    }
    // What a power cut left of the open parts, before the streams are read.
    let mut salvaged = Vec::new();
    for stream in &file.pipeline.record {
        let dir = run_dir.join(stream.get_ref());
        if !dir.is_dir() {
            continue;
        }
        let s = crate::recorder::salvage(&dir).map_err(|e| format!("stream `{}`: {e}", stream.get_ref()))?;
        for (part, rows) in &s.parts {
            salvaged.push(format!(
                "stream `{}`: {rows} frames of its open part kept in {}",
                stream.get_ref(),
                part.display()
            ));
        }
        if s.torn_bytes > 0 {
            salvaged.push(format!(
                "stream `{}`: {} bytes after the last whole batch of its journal dropped (not yet synced when the run stopped)",
                stream.get_ref(),
                s.torn_bytes
            ));
        }
    }
    let mut v = write(run_dir, &file, &info, &processes, &RunEnd::LauncherLost, None)
        .map_err(|e| format!("{}: {e}", run_dir.display()))?;
    v.salvaged = salvaged;
    Ok(v)
}
