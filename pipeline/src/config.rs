//! `pipeline.toml`: the stages, their parameters, the streams between them
//! and which streams are recorded, read here and checked as a whole against
//! the kinds before any process starts ([`crate::validate`]); every error
//! names the file and line.
//!
//! ```toml
//! [pipeline]
//! name = "passthrough"
//! record = ["raw", "p3"]          # streams written to RUN/STREAM/part-NNNNN.parquet
//! lossy = []                      # streams whose consumers may miss frames (a live display)
//!
//! [[stage]]
//! name = "source"
//! kind = "simulate"               # a built-in kind, or "custom" with `command`
//! outputs = ["raw"]
//! params = { scenario = "../scenarios/paper-bench.toml" }
//!
//! [[stage]]
//! name = "p1"
//! kind = "passthrough"
//! inputs = ["raw"]
//! outputs = ["p1"]
//! on_panic = "skip"               # or "stop" (default)
//! restart = "never"               # default { on_failure = { max_restarts = 3 } }
//!
//! [[stage]]
//! name = "pose"
//! kind = "relative-pose"
//! # A stage with several inputs names its kind's input ports (in any
//! # order; `magpipe kinds` lists them); a list gives them in port order.
//! inputs = { precalibrated = "precalibrated", precal = "precal", stops = "stops", base = "base" }
//! ```
//!
//! Relative paths in `params` and `command` are relative to the pipeline file.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use magpipe_schemas::FrameType;
use serde::Deserialize;
use toml::Spanned;

use crate::stage::PanicPolicy;

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PipelineFile {
    pub pipeline: PipelineHeader,
    #[serde(rename = "stage", default)]
    pub stages: Vec<StageSpec>,
    /// The hosts a pipeline runs on, when it runs on more than one: each
    /// stage names its `host`, and `magpipe run --host NAME` starts that
    /// host's part, with a bridge for every stream another host reads.
    #[serde(default)]
    pub hosts: BTreeMap<String, HostSpec>,
    #[serde(default)]
    pub network: NetworkSpec,
}

/// One host of a pipeline that runs on several.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct HostSpec {
    /// Peer mode: the Zenoh endpoint where this host publishes
    /// (`tcp/ADDRESS:PORT`, an address the other hosts reach); the n-th
    /// stream it publishes, in name order, listens on `PORT + n`.
    #[serde(default)]
    pub listen: Option<Spanned<String>>,
}

/// How the hosts reach each other.
#[derive(Debug, Clone, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct NetworkSpec {
    /// A Zenoh router every bridge connects to as a client
    /// (`tcp/ADDRESS:PORT`); without it the hosts connect as peers, each
    /// subscriber straight to its stream's publisher (`listen`).
    #[serde(default)]
    pub router: Option<Spanned<String>>,
    /// The first part of every stream's key (default `magpipe/PIPELINE`):
    /// two runs of one pipeline on one network need different prefixes.
    #[serde(default)]
    pub key_prefix: Option<String>,
    /// Frames a bridge publisher keeps until every subscriber host has
    /// them (default 262 144).
    #[serde(default)]
    pub replay_frames: Option<u64>,
    /// When they are all unconfirmed: `wait` (default; the input waits, as
    /// on one host) or `drop-oldest` (the publishing host never waits on
    /// the link; a subscriber further behind fails naming its gap).
    #[serde(default)]
    pub when_full: Option<String>,
    /// How long a bridge publisher waits for its subscribers: to catch up
    /// when its buffer is full, and to confirm the end (default 600 s).
    #[serde(default)]
    pub linger_s: Option<f64>,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PipelineHeader {
    pub name: String,
    #[serde(default)]
    pub record: Vec<Spanned<String>>,
    /// Streams whose consumers may miss frames: a producer drops a batch for
    /// a consumer that falls behind instead of waiting (for a live display).
    /// Every other stream is lossless.
    #[serde(default)]
    pub lossy: Vec<Spanned<String>>,
    /// Rows per Parquet part file of a recorded stream. A killed recorder
    /// loses its open part, which its producer then replays: a part and
    /// what is in flight must fit in `replay_frames`.
    #[serde(default = "default_part_rows")]
    pub part_rows: Spanned<u64>,
    /// A part is also closed after this many seconds, so a slow stream
    /// becomes readable too (0.1 s to one day).
    #[serde(default = "default_part_seconds")]
    pub part_seconds: Spanned<f64>,
    /// At most this many seconds of a recorded stream are lost in a power
    /// cut: the open part's journal is synced this often (0.01 s to 60 s).
    #[serde(default = "default_sync_seconds")]
    pub sync_seconds: Spanned<f64>,
    /// Frames every recorded stream keeps for a restarted consumer (memory:
    /// this many frames per stream: 144 B each for raw frames, 208 B for
    /// corrected frames); a stream that is not recorded keeps what is in
    /// flight ([`crate::transport::shm::Keep`]).
    #[serde(default = "default_replay_frames")]
    pub replay_frames: Spanned<u64>,
}

fn default_part_rows() -> Spanned<u64> {
    Spanned::new(0..0, 16_384)
}

fn default_part_seconds() -> Spanned<f64> {
    Spanned::new(0..0, 60.0)
}

fn default_sync_seconds() -> Spanned<f64> {
    Spanned::new(0..0, 1.0)
}

fn default_replay_frames() -> Spanned<u64> {
    Spanned::new(0..0, crate::transport::shm::REPLAY_FRAMES as u64)
}

/// Largest `replay_frames`: 2²⁴ corrected frames are 3.5 GB per stream.
pub const MAX_REPLAY_FRAMES: u64 = 1 << 24;

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StageSpec {
    pub name: Spanned<String>,
    pub kind: Spanned<String>,
    /// The program of a `custom` stage.
    #[serde(default)]
    pub command: Option<PathBuf>,
    /// Stream types of a `custom` stage or a bridge (default `raw_frame`).
    #[serde(default)]
    pub input_type: Option<Spanned<FrameType>>,
    #[serde(default)]
    pub output_type: Option<Spanned<FrameType>>,
    #[serde(default)]
    pub inputs: StageInputs,
    #[serde(default)]
    pub outputs: Vec<Spanned<String>>,
    /// Checked against the kind's parameters when the pipeline is loaded.
    #[serde(default = "no_params")]
    pub params: Spanned<toml::Table>,
    #[serde(default)]
    pub on_panic: PanicPolicy,
    /// What the launcher does when the stage's process fails.
    #[serde(default)]
    pub restart: RestartPolicy,
    /// The host it runs on, one of `[hosts]` (a pipeline on several hosts).
    #[serde(default)]
    pub host: Option<Spanned<String>>,
}

impl StageSpec {
    /// A custom stage's input frame type (default raw frames).
    pub fn input_frame_type(&self) -> FrameType {
        self.input_type.as_ref().map_or(FrameType::Raw, |t| *t.get_ref())
    }

    /// A custom stage's output frame type (default raw frames).
    pub fn output_frame_type(&self) -> FrameType {
        self.output_type.as_ref().map_or(FrameType::Raw, |t| *t.get_ref())
    }

    /// This stage's `params` as `P`: for a custom stage's own parameters,
    /// which only its program knows. Give `P` `#[serde(deny_unknown_fields)]`
    /// so that a typo is refused rather than defaulted.
    pub fn params_as<P: serde::de::DeserializeOwned>(&self) -> Result<P, String> {
        toml::Value::Table(self.params.get_ref().clone()).try_into::<P>().map_err(|e| {
            format!(
                "stage `{}`: params: {}; accepted: {}",
                self.name.get_ref(),
                e.message(),
                crate::introspect::struct_fields::<P>().join(", ")
            )
        })
    }
}

/// A stage's input streams, written as a table of the kind's input ports
/// (`inputs = { frames = "precalibrated", stops = "stops" }`, in any
/// order) or as a list in the order of its ports (`inputs = ["raw"]`).
/// Once the pipeline is checked ([`StageInputs::bind`]) the streams are in
/// the kind's port order, each with its port's name, whichever way the
/// file wrote them. It derefs to the streams.
#[derive(Debug, Clone, Default)]
pub struct StageInputs {
    streams: Vec<Spanned<String>>,
    /// The port of each stream: as the table names it, or, for a list, the
    /// kind's once checked (empty until then).
    ports: Vec<Spanned<String>>,
    named: bool,
}

impl std::ops::Deref for StageInputs {
    type Target = [Spanned<String>];
    fn deref(&self) -> &Self::Target {
        &self.streams
    }
}

impl<'a> IntoIterator for &'a StageInputs {
    type Item = &'a Spanned<String>;
    type IntoIter = std::slice::Iter<'a, Spanned<String>>;
    fn into_iter(self) -> Self::IntoIter {
        self.streams.iter()
    }
}

impl<'de> Deserialize<'de> for StageInputs {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        struct Visit;
        impl<'de> serde::de::Visitor<'de> for Visit {
            type Value = StageInputs;
            fn expecting(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
                f.write_str("a list of streams, or a table of input ports and their streams")
            }
            fn visit_seq<A: serde::de::SeqAccess<'de>>(self, mut seq: A) -> Result<StageInputs, A::Error> {
                let mut streams = Vec::new();
                while let Some(s) = seq.next_element::<Spanned<String>>()? {
                    streams.push(s);
                }
                Ok(StageInputs { streams, ports: Vec::new(), named: false })
            }
            fn visit_map<A: serde::de::MapAccess<'de>>(self, mut map: A) -> Result<StageInputs, A::Error> {
                let (mut streams, mut ports) = (Vec::new(), Vec::new());
                while let Some((port, stream)) = map.next_entry::<Spanned<String>, Spanned<String>>()? {
                    ports.push(port);
                    streams.push(stream);
                }
                Ok(StageInputs { streams, ports, named: true })
            }
        }
        d.deserialize_any(Visit)
    }
}

/// Why a stage's inputs do not fit its kind's ports, and where.
#[derive(Debug, Clone, PartialEq)]
pub struct InputsMismatch {
    pub span: std::ops::Range<usize>,
    pub message: String,
}

impl StageInputs {
    /// Streams given in this order, for ports to be named when checked.
    pub fn list(streams: Vec<Spanned<String>>) -> Self {
        Self { streams, ports: Vec::new(), named: false }
    }

    /// The names of the ports, in the order of the streams.
    pub fn port_names(&self) -> Vec<&str> {
        self.ports.iter().map(|p| p.get_ref().as_str()).collect()
    }

    /// Where port `port`'s stream is among the streams.
    pub fn port_index(&self, port: &str) -> Option<usize> {
        self.ports.iter().position(|p| p.get_ref() == port)
    }

    /// The streams matched to the kind's input ports `ports` (with their
    /// frame types, for the messages) and put in their order; `at` is
    /// where a missing input is reported (the stage's name).
    pub fn bind(&mut self, ports: &[(&str, &str)], at: std::ops::Range<usize>) -> Result<(), InputsMismatch> {
        let listing = || ports.iter().map(|(p, t)| format!("{p} ({t})")).collect::<Vec<_>>().join(", ");
        if !self.named {
            if self.streams.len() != ports.len() {
                return Err(InputsMismatch {
                    span: at,
                    message: format!("takes {} inputs ({}), {} given", ports.len(), listing(), self.streams.len()),
                });
            }
            self.ports =
                self.streams.iter().zip(ports).map(|(s, (p, _))| Spanned::new(s.span(), p.to_string())).collect();
            return Ok(());
        }
        if let Some(unknown) = self.ports.iter().find(|p| !ports.iter().any(|(name, _)| name == p.get_ref())) {
            return Err(InputsMismatch {
                span: unknown.span(),
                message: format!("has no input `{}`; its inputs: {}", unknown.get_ref(), listing()),
            });
        }
        let missing: Vec<&str> = ports.iter().map(|(p, _)| *p).filter(|p| self.port_index(p).is_none()).collect();
        if !missing.is_empty() {
            return Err(InputsMismatch {
                span: at,
                message: format!("needs a stream for input {}; its inputs: {}", missing.join(", "), listing()),
            });
        }
        let order: Vec<usize> = ports.iter().filter_map(|(p, _)| self.port_index(p)).collect();
        self.streams = order.iter().map(|&i| self.streams[i].clone()).collect();
        self.ports = order.iter().map(|&i| self.ports[i].clone()).collect();
        Ok(())
    }
}

fn no_params() -> Spanned<toml::Table> {
    Spanned::new(0..0, toml::Table::new())
}

/// `restart = "never"`, or `restart = { on_failure = { max_restarts = N } }`
/// (at most N restarts); the default is 3 restarts.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RestartPolicy {
    Never,
    OnFailure { max_restarts: u32 },
}

impl Default for RestartPolicy {
    fn default() -> Self {
        RestartPolicy::OnFailure { max_restarts: 3 }
    }
}

/// Why a pipeline file cannot run, with the file and line (1-based; 0
/// where no line applies) and, by variant, what it concerns.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    #[error("{path}: {source}")]
    Io { path: PathBuf, source: std::io::Error },
    /// Not TOML, or not of a pipeline file's shape (serde's words).
    #[error("{path}:{line}: {message}")]
    Syntax { path: PathBuf, line: usize, message: String },
    /// A stage's kind that this binary does not know.
    #[error("{path}:{line}: stage `{stage}`: unknown kind `{kind}`; known kinds: {known}")]
    UnknownKind { path: PathBuf, line: usize, stage: String, kind: String, known: String },
    /// A stage entry that cannot run as written: its name, its `command`,
    /// its frame types, its inputs and outputs against its kind's ports.
    #[error("{path}:{line}: stage `{stage}`: {message}")]
    Stage { path: PathBuf, line: usize, stage: String, message: String },
    /// A stage's `params` that its kind refuses.
    #[error("{path}:{line}: stage `{stage}`: params: {message}")]
    Params { path: PathBuf, line: usize, stage: String, message: String },
    /// A stream produced twice, read or listed but produced by no stage,
    /// or read as frames it does not carry.
    #[error("{path}:{line}: {message}")]
    Stream { path: PathBuf, line: usize, stream: String, message: String },
    /// A `[pipeline]` setting outside what a run can keep.
    #[error("{path}:{line}: {message}")]
    Setting { path: PathBuf, line: usize, key: &'static str, message: String },
    /// A stage whose outputs feed back into its inputs.
    #[error("{path}:{line}: stage `{stage}` is part of a cycle: its output feeds back into its input")]
    Cycle { path: PathBuf, line: usize, stage: String },
    /// The hosts of a pipeline on several: a stage's `host`, `--host`, the
    /// bridges between them.
    #[error("{path}:{line}: {message}")]
    Hosts { path: PathBuf, line: usize, message: String },
}

impl ConfigError {
    /// The line of the pipeline file it points at (0: none in particular).
    pub fn line(&self) -> Option<usize> {
        match self {
            ConfigError::Io { .. } => None,
            ConfigError::Syntax { line, .. }
            | ConfigError::UnknownKind { line, .. }
            | ConfigError::Stage { line, .. }
            | ConfigError::Params { line, .. }
            | ConfigError::Stream { line, .. }
            | ConfigError::Setting { line, .. }
            | ConfigError::Cycle { line, .. }
            | ConfigError::Hosts { line, .. } => Some(*line),
        }
    }
}

/// A checked pipeline.
#[derive(Debug, Clone)]
pub struct Pipeline {
    pub path: PathBuf,
    pub file: PipelineFile,
    /// Stream name → (producing stage index, frame type).
    pub streams: BTreeMap<String, (usize, FrameType)>,
}

impl Pipeline {
    /// The pipeline as a `custom` stage's program sees it: the launcher has
    /// checked the whole file; the program knows only its own streams, of
    /// the types its entry declares (`input_type`, `output_type`).
    pub fn for_custom_stage(path: &Path, stage: &str) -> Result<Self, ConfigError> {
        let file = PipelineFile::load_unchecked(path)?;
        let (i, spec) = file.stages.iter().enumerate().find(|(_, s)| s.name.get_ref() == stage).ok_or_else(|| {
            ConfigError::Stage {
                path: path.to_path_buf(),
                line: 0,
                stage: stage.to_string(),
                message: "no such stage in the pipeline".into(),
            }
        })?;
        let input = spec.input_frame_type();
        let output = spec.output_frame_type();
        let streams = spec
            .inputs
            .iter()
            .map(|s| (s.get_ref().clone(), (i, input)))
            .chain(spec.outputs.iter().map(|s| (s.get_ref().clone(), (i, output))))
            .collect();
        Ok(Self { path: path.to_path_buf(), file, streams })
    }

    /// Index of a stage on a cycle, if any.
    pub(crate) fn find_cycle(&self) -> Option<usize> {
        // 0 = unvisited, 1 = on the current path, 2 = done.
        fn visit(p: &Pipeline, i: usize, state: &mut [u8]) -> Option<usize> {
            match state[i] {
                1 => return Some(i),
                2 => return None,
                _ => {}
            }
            state[i] = 1;
            for inp in &p.file.stages[i].inputs {
                if let Some((j, _)) = p.streams.get(inp.get_ref())
                    && let Some(c) = visit(p, *j, state)
                {
                    return Some(c);
                }
            }
            state[i] = 2;
            None
        }
        let mut state = vec![0u8; self.file.stages.len()];
        (0..self.file.stages.len()).find_map(|i| visit(self, i, &mut state))
    }

    pub fn stage(&self, name: &str) -> Option<&StageSpec> {
        self.file.stage(name)
    }

    pub fn consumers(&self, stream: &str) -> usize {
        self.file.consumers(stream)
    }
}

/// Default of `[network] replay_frames`.
pub const DEFAULT_BRIDGE_REPLAY_FRAMES: u64 = 1 << 18;

/// The name of the process that records `stream`.
pub fn recorder_name(stream: &str) -> String {
    format!("record:{stream}")
}

impl PipelineFile {
    /// The shared-memory settings of this pipeline's stage processes.
    pub fn shm_options(&self, run_id: &str) -> crate::transport::shm::ShmOptions {
        crate::transport::shm::ShmOptions {
            replay_frames: *self.pipeline.replay_frames.get_ref() as usize,
            ..crate::transport::shm::ShmOptions::new(run_id)
        }
    }

    /// Reads a pipeline file without checking stage kinds: for a stage
    /// process, started by a launcher that has checked the whole file.
    pub fn load_unchecked(path: &Path) -> Result<Self, ConfigError> {
        let text =
            std::fs::read_to_string(path).map_err(|source| ConfigError::Io { path: path.to_path_buf(), source })?;
        toml::from_str(&text).map_err(|e| ConfigError::Syntax {
            path: path.to_path_buf(),
            line: 0,
            message: e.message().to_string(),
        })
    }

    pub fn stage(&self, name: &str) -> Option<&StageSpec> {
        self.stages.iter().find(|s| s.name.get_ref() == name)
    }

    /// How many consumers read `stream` (stages, plus its recorder).
    pub fn consumers(&self, stream: &str) -> usize {
        self.consumer_names(stream).len()
    }

    /// The consumers of `stream`: stage names, and `record:STREAM` when recorded.
    pub fn consumer_names(&self, stream: &str) -> Vec<String> {
        let stages = self.stages.iter().filter(|s| s.inputs.iter().any(|i| i.get_ref() == stream));
        let mut names: Vec<String> = stages.map(|s| s.name.get_ref().clone()).collect();
        if self.is_recorded(stream) {
            names.push(recorder_name(stream));
        }
        names
    }

    /// How many frames behind its newest a (re)started consumer of `stream`
    /// may need (`in_flight`: what one consumer holds and has not passed
    /// on): a recorder, its open part and what it had in flight; a stage,
    /// what it had in flight and, restarted at the same moment as consumers
    /// of its own with only its input's replay to make their frames again,
    /// what they need of its outputs (counted one frame out for one in).
    /// Found by `tests/integration/chaos.rs`: a filter and the recorder of its output
    /// killed at once lost the recorder's open part while the filter's
    /// input kept only what was in flight.
    pub fn frames_behind(&self, stream: &str, in_flight: u64) -> u64 {
        self.behind(stream, in_flight, self.stages.len())
    }

    fn behind(&self, stream: &str, in_flight: u64, hops_left: usize) -> u64 {
        if self.is_lossy(stream) {
            return 0;
        }
        let mut need = if self.is_recorded(stream) { *self.pipeline.part_rows.get_ref() + in_flight } else { 0 };
        // Cycles are refused when the file is checked; the count only bounds one that was not.
        if hops_left == 0 {
            return need;
        }
        for s in self.stages.iter().filter(|s| s.inputs.iter().any(|i| i.get_ref() == stream)) {
            let outputs = s.outputs.iter().map(|o| self.behind(o.get_ref(), in_flight, hops_left - 1)).max();
            need = need.max(in_flight + outputs.unwrap_or(0));
        }
        need
    }

    pub fn is_recorded(&self, stream: &str) -> bool {
        self.pipeline.record.iter().any(|r| r.get_ref() == stream)
    }

    pub fn is_lossy(&self, stream: &str) -> bool {
        self.pipeline.lossy.iter().any(|r| r.get_ref() == stream)
    }
}
