//! Stage kinds: what `kind = "…"` in `pipeline.toml` names.
//!
//! A kind is a [`Kind<P>`]: its frame types in and out ([`Ports`]), a
//! parameters struct `P` (serde, unknown keys denied) checked when the
//! pipeline is loaded, and its `run`, which gets a [`StageContext`] with
//! the stage's streams. The built-in kinds live beside their algorithms
//! (`stages/<kind>/src/stage.rs`); the binary lists them in one registry.

use std::marker::PhantomData;
use std::path::{Path, PathBuf};

use magpipe_schemas::FrameType;
use serde::de::DeserializeOwned;

use crate::config::{Pipeline, StageSpec};
use crate::frames::Frame;
use crate::input::Input;
use crate::stage::{Filter, RunOptions, Sink, Source, StageError, StageStats, run_filter, run_sink, run_source};
use crate::transport::FrameSender;
use crate::transport::shm::{Keep, Resume, ShmSender, ShmStreams, link_name};

/// One input of a kind: the name a pipeline gives it a stream by
/// (`inputs = { NAME = "stream" }`) and the frames it takes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Port {
    pub name: &'static str,
    pub frame_type: FrameType,
}

impl Port {
    pub const fn new(name: &'static str, frame_type: FrameType) -> Self {
        Self { name, frame_type }
    }
}

/// The streams a kind reads and writes.
#[derive(Debug, Clone, Copy)]
pub struct Ports {
    /// Each input (every one is needed), in the order a list of inputs
    /// gives them; none for a source.
    pub inputs: &'static [Port],
    /// Frame type of each output, in order.
    pub outputs: &'static [FrameType],
    pub min_outputs: usize,
    /// The stage carries whatever frame type its entry names in
    /// `input_type` / `output_type` (a bridge to another host); the types
    /// above then only count the streams.
    pub any_type: bool,
}

impl Ports {
    /// A source of `out` frames, one or more outputs.
    pub const fn source(out: &'static [FrameType]) -> Self {
        Self { inputs: &[], outputs: out, min_outputs: 1, any_type: false }
    }
    /// Inputs `inputs`, one or more outputs of `out` frames.
    pub const fn filter(inputs: &'static [Port], out: &'static [FrameType]) -> Self {
        Self { inputs, outputs: out, min_outputs: 1, any_type: false }
    }
    /// Inputs `inputs`, no outputs.
    pub const fn sink(inputs: &'static [Port]) -> Self {
        Self { inputs, outputs: &[], min_outputs: 0, any_type: false }
    }
    /// One output of the type the entry's `output_type` names.
    pub const fn any_source() -> Self {
        Self { inputs: &[], outputs: &[FrameType::Raw], min_outputs: 1, any_type: true }
    }
    /// One input of the type the entry's `input_type` names.
    pub const fn any_sink() -> Self {
        const IN: &[Port] = &[Port::new("in", FrameType::Raw)];
        Self { inputs: IN, outputs: &[], min_outputs: 0, any_type: true }
    }
}

/// A parameter's value that the kind refuses, found when the pipeline is
/// loaded: `key` names the entry, `message` says what is wanted.
#[derive(Debug, Clone, PartialEq)]
pub struct ParamProblem {
    pub key: &'static str,
    pub message: String,
}

impl ParamProblem {
    pub fn new(key: &'static str, message: impl Into<String>) -> Self {
        Self { key, message: message.into() }
    }
}

/// What a kind's parameter check can see: where relative paths start.
pub struct ParamContext<'a> {
    /// The directory of the pipeline file.
    pub base: &'a Path,
}

impl ParamContext<'_> {
    /// `path` resolved against the pipeline file's directory.
    pub fn resolve(&self, path: &Path) -> PathBuf {
        self.base.join(path)
    }

    /// The file exists (resolved against the pipeline file).
    pub fn existing(&self, key: &'static str, path: &Path) -> Result<PathBuf, ParamProblem> {
        let full = self.resolve(path);
        if full.exists() {
            Ok(full)
        } else {
            Err(ParamProblem::new(key, format!("`{}` does not exist ({})", path.display(), full.display())))
        }
    }

    /// An optional `value`, when given, is finite and in `lo..=hi`.
    pub fn within_opt(
        &self,
        key: &'static str,
        value: Option<f64>,
        lo: f64,
        hi: f64,
        unit: &str,
    ) -> Result<(), ParamProblem> {
        value.map_or(Ok(()), |v| self.within(key, v, lo, hi, unit))
    }

    /// `value` is finite and in `lo..=hi`.
    pub fn within(&self, key: &'static str, value: f64, lo: f64, hi: f64, unit: &str) -> Result<(), ParamProblem> {
        if value.is_finite() && (lo..=hi).contains(&value) {
            Ok(())
        } else {
            Err(ParamProblem::new(key, format!("{key} = {value} must be in {lo}..={hi} {unit}")))
        }
    }
}

/// A kind's parameters: a serde struct with `#[serde(deny_unknown_fields)]`,
/// plus the checks serde cannot express (ranges, files that must exist).
/// Its `JsonSchema` carries each field's doc comment: what `magpipe kinds`
/// and the README's table say of the parameter ([`StageKind::param_docs`]).
pub trait Params: DeserializeOwned + schemars::JsonSchema {
    fn check(&self, _ctx: &ParamContext<'_>) -> Result<(), ParamProblem> {
        Ok(())
    }
}

/// A kind without parameters.
#[derive(Debug, Clone, Copy, Default, serde::Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct NoParams {}

impl Params for NoParams {}

/// One parameter of a kind, described from its field's doc comment.
#[derive(Debug, Clone, PartialEq)]
pub struct ParamDoc {
    pub key: String,
    pub required: bool,
    /// The field's doc comment, in one line.
    pub doc: String,
    /// The values it takes, when they are a fixed set (an enum's).
    pub choices: Vec<String>,
}

/// The parameters of the struct whose JSON schema is `schema`.
fn param_docs_of(schema: &schemars::Schema) -> Vec<ParamDoc> {
    let empty = serde_json::Map::new();
    let properties = schema.get("properties").and_then(|p| p.as_object()).unwrap_or(&empty);
    let required: Vec<&str> =
        schema.get("required").and_then(|r| r.as_array()).into_iter().flatten().filter_map(|r| r.as_str()).collect();
    let defs = schema.get("$defs").and_then(|d| d.as_object()).unwrap_or(&empty);
    properties
        .iter()
        .map(|(key, p)| {
            let doc = p.get("description").and_then(|d| d.as_str()).unwrap_or_default();
            let mut choices = Vec::new();
            collect_choices(p, defs, &mut choices);
            ParamDoc {
                key: key.clone(),
                required: required.contains(&key.as_str()),
                doc: doc.split_whitespace().collect::<Vec<_>>().join(" "),
                choices,
            }
        })
        .collect()
}

/// The fixed values a schema allows (`enum`, `const`), through references
/// and alternatives (an `Option` of an enum).
fn collect_choices(
    schema: &serde_json::Value,
    defs: &serde_json::Map<String, serde_json::Value>,
    out: &mut Vec<String>,
) {
    let text = |v: &serde_json::Value| v.as_str().map_or_else(|| v.to_string(), str::to_string);
    if let Some(values) = schema.get("enum").and_then(|e| e.as_array()) {
        out.extend(values.iter().filter(|v| !v.is_null()).map(text));
    }
    if let Some(c) = schema.get("const").filter(|c| !c.is_null()) {
        out.push(text(c));
    }
    if let Some(def) =
        schema.get("$ref").and_then(|r| r.as_str()).and_then(|r| r.strip_prefix("#/$defs/")).and_then(|t| defs.get(t))
    {
        collect_choices(def, defs, out);
    }
    for alt in ["anyOf", "oneOf"] {
        for s in schema.get(alt).and_then(|a| a.as_array()).into_iter().flatten() {
            collect_choices(s, defs, out);
        }
    }
}

/// The `params` of one stage in the pipeline file, with where they are.
pub struct ParamSource<'a> {
    pub path: &'a Path,
    pub text: &'a str,
    pub stage: &'a StageSpec,
}

/// The object-safe face of a [`Kind`], for the registry.
pub trait StageKind: Sync {
    fn name(&self) -> &'static str;
    fn description(&self) -> &'static str;
    fn ports(&self) -> Ports;
    /// The keys `params` accepts.
    fn param_keys(&self) -> &'static [&'static str];
    /// Each parameter with what its doc comment says of it.
    fn param_docs(&self) -> Vec<ParamDoc>;
    /// Checks the stage's `params` before anything starts; the error names
    /// the file, the line and the accepted keys.
    fn check_params(&self, src: &ParamSource<'_>) -> Result<(), crate::config::ConfigError>;
    /// Runs the stage in this process until its streams end.
    fn run(&self, ctx: &StageContext<'_>) -> Result<StageStats, StageError>;
}

/// A stage kind with parameters `P`.
pub struct Kind<P> {
    pub name: &'static str,
    /// What it does, in one line, for `magpipe kinds`, the README's table
    /// and error messages; its parameters are described by their doc
    /// comments ([`StageKind::param_docs`]).
    pub description: &'static str,
    pub ports: Ports,
    pub run: fn(&StageContext<'_>, P) -> Result<StageStats, StageError>,
    _params: PhantomData<fn() -> P>,
}

impl<P> Kind<P> {
    pub const fn new(
        name: &'static str,
        description: &'static str,
        ports: Ports,
        run: fn(&StageContext<'_>, P) -> Result<StageStats, StageError>,
    ) -> Self {
        Self { name, description, ports, run, _params: PhantomData }
    }
}

impl<P: Params> StageKind for Kind<P> {
    fn name(&self) -> &'static str {
        self.name
    }
    fn description(&self) -> &'static str {
        self.description
    }
    fn ports(&self) -> Ports {
        self.ports
    }
    fn param_keys(&self) -> &'static [&'static str] {
        crate::introspect::struct_fields::<P>()
    }
    fn param_docs(&self) -> Vec<ParamDoc> {
        let mut docs = param_docs_of(&schemars::schema_for!(P));
        // The schema's properties come sorted; the struct's order reads better.
        let order = self.param_keys();
        docs.sort_by_key(|d| order.iter().position(|k| *k == d.key));
        docs
    }

    fn check_params(&self, src: &ParamSource<'_>) -> Result<(), crate::config::ConfigError> {
        let stage = src.stage;
        let span = stage.params.span();
        let line_of = |offset: usize| src.text[..offset.min(src.text.len())].matches('\n').count() + 1;
        let keys = self.param_keys();
        let accepted = if keys.is_empty() {
            format!("kind `{}` takes no params", self.name)
        } else {
            format!("kind `{}` accepts params {}", self.name, keys.join(", "))
        };
        let invalid = |line: usize, message: String| crate::config::ConfigError::Params {
            path: src.path.to_path_buf(),
            line,
            stage: stage.name.get_ref().clone(),
            message: format!("{message}; {accepted} ({})", self.description),
        };
        // Without a better place: the `params` entry, or the stage's name.
        let entry = if span.is_empty() { stage.name.span().start } else { span.start };
        // The table decides; the text only says where a refusal points.
        let params: P = match toml::Value::Table(stage.params.get_ref().clone()).try_into::<P>() {
            Ok(p) => p,
            Err(e) => {
                let (offset, message) = match parse_spanned::<P>(src.text, span.clone()) {
                    Err((Some(offset), message)) => (offset, message),
                    _ => (entry, e.message().trim().to_string()),
                };
                return Err(invalid(line_of(offset), message));
            }
        };
        let base = src.path.parent().unwrap_or(Path::new("."));
        params.check(&ParamContext { base }).map_err(|p| {
            let at = key_offset(src.text, span.clone(), p.key).unwrap_or(entry);
            invalid(line_of(at), format!("{}: {}", p.key, p.message))
        })
    }

    fn run(&self, ctx: &StageContext<'_>) -> Result<StageStats, StageError> {
        let params = toml::Value::Table(ctx.spec.params.get_ref().clone())
            .try_into::<P>()
            .map_err(|e| ctx.failed(format!("params: {}", e.message())))?;
        (self.run)(ctx, params)
    }
}

/// Parses `P` from the params table at `span` of `text`, so that a serde
/// error points at its key: `(byte offset, message)` on error.
fn parse_spanned<P: DeserializeOwned>(text: &str, span: std::ops::Range<usize>) -> Result<P, (Option<usize>, String)> {
    let region = &text[span.clone()];
    let message = |e: &toml::de::Error| e.message().trim().to_string();
    if span.is_empty() {
        // No `params` at all.
        return toml::from_str::<P>("").map_err(|e| (None, message(&e)));
    }
    if region.starts_with('{') {
        // `params = { … }`: parse it as the value of a one-key document.
        #[derive(serde::Deserialize)]
        struct Doc<P> {
            p: P,
        }
        const PREFIX: &str = "p = ";
        let doc = format!("{PREFIX}{region}");
        return toml::from_str::<Doc<P>>(&doc)
            .map(|d| d.p)
            .map_err(|e| (e.span().map(|s| span.start + s.start.saturating_sub(PREFIX.len())), message(&e)));
    }
    // `[stages.params]`: the table runs to the next header.
    let body_start = span.end;
    let rest = &text[body_start..];
    let body_len = rest
        .match_indices('\n')
        .map(|(i, _)| i + 1)
        .find(|&i| rest[i..].trim_start().starts_with('['))
        .unwrap_or(rest.len());
    toml::from_str::<P>(&rest[..body_len]).map_err(|e| (e.span().map(|s| body_start + s.start), message(&e)))
}

/// Where `key = …` is written in the params at `span`, if it is.
fn key_offset(text: &str, span: std::ops::Range<usize>, key: &str) -> Option<usize> {
    let from = span.start.min(text.len());
    let rest = &text[from..];
    let end = rest.find("[[").unwrap_or(rest.len());
    let region = &rest[..end];
    region
        .match_indices(key)
        .find(|(i, _)| {
            let before = region[..*i].chars().next_back();
            let after = region[i + key.len()..].trim_start();
            !before.is_some_and(|c| c.is_alphanumeric() || c == '_') && after.starts_with('=')
        })
        .map(|(i, _)| from + i)
}

/// What a running stage has: its entry, its streams, where to write.
pub struct StageContext<'a> {
    pub pipeline: &'a Pipeline,
    pub spec: &'a StageSpec,
    pub shm: &'a ShmStreams,
    pub opts: RunOptions,
    pub run_id: &'a str,
    pub run_dir: &'a Path,
}

impl<'a> StageContext<'a> {
    /// The context of stage `spec` of `pipeline`: run options from its entry.
    pub fn new(
        pipeline: &'a Pipeline,
        spec: &'a StageSpec,
        shm: &'a ShmStreams,
        run_id: &'a str,
        run_dir: &'a Path,
    ) -> Self {
        let name = spec.name.get_ref();
        let mut opts = RunOptions::new(name);
        opts.panic_policy = spec.on_panic;
        opts.consumers = spec.outputs.iter().map(|o| pipeline.consumers(o.get_ref())).collect();
        opts.input_lossy = spec.inputs.iter().any(|i| pipeline.file.is_lossy(i.get_ref()));
        if spec.inputs.is_empty() {
            opts.progress_file = Some(crate::progress::Progress::path(run_dir, name));
        }
        Self { pipeline, spec, shm, opts, run_id, run_dir }
    }

    pub fn name(&self) -> &str {
        self.spec.name.get_ref()
    }

    /// A path from `params`, resolved against the pipeline file.
    pub fn path(&self, p: &Path) -> PathBuf {
        self.pipeline.path.parent().unwrap_or(Path::new(".")).join(p)
    }

    /// This stage failed: `message` says why and what to do.
    /// This stage failed because of `source` (an error, kept as the
    /// failure's source, or a sentence).
    pub fn failed(&self, source: impl Into<crate::stage::Cause>) -> StageError {
        StageError::failed(self.name(), source)
    }

    /// The producer of output number `i`, if the pipeline gives the stage
    /// that many outputs.
    pub fn output_at<T: Frame>(&self, i: usize) -> Result<Option<ShmSender<T>>, StageError> {
        let Some(o) = self.spec.outputs.get(i) else { return Ok(None) };
        let stream = o.get_ref();
        self.expect_type::<T>(stream)?;
        let file = &self.pipeline.file;
        let mut consumers = file.consumer_names(stream);
        if crate::env::restart_number() > 0 {
            // A consumer that finished has every frame: it will not answer again.
            consumers.retain(|c| !crate::status::finished(self.run_dir, c));
        }
        let keep = if file.is_lossy(stream) {
            Keep::Lossy
        } else {
            let opts = self.shm.options();
            let behind = file.frames_behind(stream, opts.in_flight_frames() as u64) as usize;
            let recorded = if file.is_recorded(stream) { opts.replay_frames } else { 0 };
            Keep::Frames(behind.max(recorded))
        };
        Ok(Some(self.shm.fan_out::<T>(stream, &consumers, keep)?))
    }

    /// The name of input number `i`'s stream.
    pub fn input_name(&self, i: usize) -> &str {
        self.spec.inputs.get(i).map_or("", |s| s.get_ref())
    }

    /// The input the pipeline gives port `port` of the kind
    /// ([`StageContext::input_at`]), whichever way its entry wrote it.
    pub fn input_port<T: Frame>(&self, port: &str, resume: Resume) -> Result<Input<T>, StageError> {
        let i = self.spec.inputs.port_index(port).ok_or_else(|| {
            self.failed(format!(
                "has no input `{port}` (its inputs: {}): was the pipeline checked against this kind?",
                self.spec.inputs.port_names().join(", ")
            ))
        })?;
        self.input_at(i, resume)
    }

    /// The stream the pipeline gives port `port`, or "" without one.
    pub fn port_stream(&self, port: &str) -> &str {
        self.spec.inputs.port_index(port).map_or("", |i| self.input_name(i))
    }

    /// This stage's first input ([`StageContext::input_at`]).
    pub fn input<T: Frame>(&self, resume: Resume) -> Result<Input<T>, StageError> {
        self.input_at(0, resume)
    }

    /// Input number `i`, resuming as `resume` says after a restart. A
    /// restarted stage that needs the stream from its start
    /// ([`Resume::FromStreamStart`]) first reads back the stream's
    /// recording, if it is recorded: the producer's replay holds only its
    /// last frames.
    pub fn input_at<T: Frame>(&self, i: usize, resume: Resume) -> Result<Input<T>, StageError> {
        let stream = self.spec.inputs.get(i).ok_or_else(|| self.failed(format!("has no input {}", i + 1)))?.get_ref();
        self.expect_type::<T>(stream)?;
        let rx = self.shm.receiver_resuming::<T>(&link_name(stream, self.name()), resume, self.opts.input_lossy)?;
        let restarted = crate::env::restart_number() > 0;
        Ok(if restarted && resume == Resume::FromStreamStart && self.pipeline.file.is_recorded(stream) {
            Input::read_back(rx, stream, self.run_dir.join(stream))
        } else {
            Input::live(rx)
        })
    }

    fn expect_type<T: Frame>(&self, stream: &str) -> Result<(), StageError> {
        match self.pipeline.streams.get(stream) {
            Some((_, t)) if t.schema_name() == T::SCHEMA_NAME => Ok(()),
            Some((_, t)) => Err(self.failed(format!(
                "stream `{stream}` carries {t} frames, this program handles {}: set input_type/output_type to match",
                T::SCHEMA_NAME
            ))),
            None => Err(self.failed(format!("no stream `{stream}` in the pipeline"))),
        }
    }

    /// Runs `source` into every output until it ends.
    pub fn run_source<S: Source>(&self, source: &mut S) -> Result<StageStats, StageError>
    where
        S::Out: Frame,
    {
        self.run_source_outputs(source, 0..self.spec.outputs.len())
    }

    /// [`StageContext::run_source`] into the outputs numbered `outputs`
    /// only; the kind serves the others itself (outputs of other types).
    pub fn run_source_outputs<S: Source>(
        &self,
        source: &mut S,
        outputs: std::ops::Range<usize>,
    ) -> Result<StageStats, StageError>
    where
        S::Out: Frame,
    {
        let positions = outputs.clone();
        let mut outs: Vec<ShmSender<S::Out>> =
            outputs.filter_map(|i| self.output_at::<S::Out>(i).transpose()).collect::<Result<_, _>>()?;
        let mut refs: Vec<&mut dyn FrameSender<S::Out>> =
            outs.iter_mut().map(|o| o as &mut dyn FrameSender<S::Out>).collect();
        let mut stats = run_source(&self.opts, source, &mut refs)?;
        let n = self.spec.outputs.len();
        stats.sent = (0..n).map(|i| if positions.contains(&i) { stats.frames_out } else { 0 }).collect();
        Ok(stats)
    }

    /// Runs `filter` from the input to every output until the input ends;
    /// `resume` says where a restarted filter starts: one that keeps no
    /// state across frames continues from what its producer still holds
    /// ([`Resume::for_filter`]; its consumers check nothing was lost), one
    /// whose state depends on the whole stream from its start
    /// ([`Resume::FromStreamStart`], read back from the recording).
    pub fn run_filter<F: Filter>(&self, filter: &mut F, resume: Resume) -> Result<StageStats, StageError>
    where
        F::In: Frame,
        F::Out: Frame,
    {
        self.run_filter_outputs(filter, resume, 0..self.spec.outputs.len())
    }

    /// [`StageContext::run_filter`] into the outputs numbered `outputs`
    /// only; the kind serves the others itself (outputs of other types).
    pub fn run_filter_outputs<F: Filter>(
        &self,
        filter: &mut F,
        resume: Resume,
        outputs: std::ops::Range<usize>,
    ) -> Result<StageStats, StageError>
    where
        F::In: Frame,
        F::Out: Frame,
    {
        let mut rx = self.input::<F::In>(resume)?;
        let positions = outputs.clone();
        let mut outs: Vec<ShmSender<F::Out>> =
            outputs.filter_map(|i| self.output_at::<F::Out>(i).transpose()).collect::<Result<_, _>>()?;
        let mut refs: Vec<&mut dyn FrameSender<F::Out>> =
            outs.iter_mut().map(|o| o as &mut dyn FrameSender<F::Out>).collect();
        let mut stats = run_filter(&self.opts, filter, &mut rx, &mut refs)?;
        let n = self.spec.outputs.len();
        stats.sent = (0..n).map(|i| if positions.contains(&i) { stats.frames_out } else { 0 }).collect();
        Ok(stats)
    }

    /// Runs `sink` on the input until it ends; `resume` says where a
    /// restarted sink must start (an accumulating sink: the stream's start).
    pub fn run_sink<K: Sink>(&self, sink: &mut K, resume: Resume) -> Result<StageStats, StageError>
    where
        K::In: Frame,
    {
        let mut rx = self.input::<K::In>(resume)?;
        run_sink(&self.opts, sink, &mut rx)
    }
}

/// The kinds a binary knows, looked up by name.
#[derive(Clone, Copy)]
pub struct Registry {
    kinds: &'static [&'static dyn StageKind],
}

impl Registry {
    pub const fn new(kinds: &'static [&'static dyn StageKind]) -> Self {
        Self { kinds }
    }
    pub fn get(&self, name: &str) -> Option<&'static dyn StageKind> {
        self.kinds.iter().copied().find(|k| k.name() == name)
    }
    pub fn kinds(&self) -> &'static [&'static dyn StageKind] {
        self.kinds
    }
    /// `a, b, c, custom`.
    pub fn names(&self) -> String {
        self.kinds.iter().map(|k| k.name()).chain(["custom"]).collect::<Vec<_>>().join(", ")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[derive(Debug, serde::Deserialize)]
    #[serde(deny_unknown_fields)]
    #[allow(dead_code)]
    struct P {
        file: String,
        threshold: Option<f64>,
    }

    #[test]
    fn serde_errors_point_at_their_key_in_both_table_forms() {
        let inline = "[[stages]]\nname = \"a\"\nparams = { file = \"x\",\n  threshold = \"q\" }\n";
        let start = inline.find('{').unwrap();
        let end = inline.rfind('}').unwrap() + 1;
        let (at, m) = parse_spanned::<P>(inline, start..end).unwrap_err();
        assert_eq!(inline[..at.unwrap()].matches('\n').count() + 1, 4, "{m}");
        assert!(m.contains("expected f64"), "{m}");

        let header =
            "[[stages]]\nname = \"a\"\n[stages.params]\nfile = \"x\"\ntreshold = 4\n\n[[stages]]\nname = \"b\"\n";
        let h = header.find("[stages.params]").unwrap();
        let (at, m) = parse_spanned::<P>(header, h..h + "[stages.params]".len()).unwrap_err();
        assert_eq!(header[..at.unwrap()].matches('\n').count() + 1, 5, "{m}");
        assert!(m.contains("treshold") && m.contains("threshold"), "{m}");
        assert_eq!(key_offset(header, h..h + 15, "file"), header.find("file"));
        assert_eq!(key_offset(header, h..h + 15, "threshold"), None);
    }
}
