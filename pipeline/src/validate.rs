//! A pipeline file judged against the kinds a binary knows, beside their
//! registry: each stage's kind, ports and params, the streams and their
//! frame types, the hosts a pipeline is split over. `config` reads the file
//! and knows no kind; this module is where the two meet.

use std::collections::BTreeMap;
use std::path::Path;

use magpipe_schemas::FrameType;
use toml::Spanned;

use crate::config::{
    ConfigError, DEFAULT_BRIDGE_REPLAY_FRAMES, MAX_REPLAY_FRAMES, Pipeline, PipelineFile, RestartPolicy, StageInputs,
    StageSpec,
};
use crate::kind::{ParamSource, Registry};
use crate::stage::PanicPolicy;

impl Pipeline {
    /// Reads and checks the whole pipeline, every stage's params included:
    /// what the launcher does before anything starts.
    pub fn load(path: &Path, kinds: &Registry) -> Result<Self, ConfigError> {
        let text =
            std::fs::read_to_string(path).map_err(|source| ConfigError::Io { path: path.to_path_buf(), source })?;
        Self::parse(path, &text, kinds)
    }

    /// The pipeline as a stage process of a checked run reads it: its shape
    /// again (kinds, streams, types), but not the other stages' params — a
    /// restarted recorder must not fail on another stage's input file.
    pub fn load_for_stage(path: &Path, kinds: &Registry) -> Result<Self, ConfigError> {
        let text =
            std::fs::read_to_string(path).map_err(|source| ConfigError::Io { path: path.to_path_buf(), source })?;
        Self::parse_checking(path, &text, kinds, false)
    }

    pub fn parse(path: &Path, text: &str, kinds: &Registry) -> Result<Self, ConfigError> {
        Self::parse_checking(path, text, kinds, true)
    }

    fn parse_checking(path: &Path, text: &str, kinds: &Registry, params: bool) -> Result<Self, ConfigError> {
        let here = Here { path, text };
        let file: PipelineFile = toml::from_str(text).map_err(|e| ConfigError::Syntax {
            path: path.to_path_buf(),
            line: e.span().map(|s| here.line(s)).unwrap_or(1),
            message: e.message().to_string(),
        })?;
        Self::check(path, text, file, kinds, params)
    }

    fn check(
        path: &Path,
        text: &str,
        mut file: PipelineFile,
        kinds: &Registry,
        params: bool,
    ) -> Result<Self, ConfigError> {
        let at = Here { path, text };
        // Each stage's inputs matched to its kind's ports and put in their
        // order, whether the file names the ports or lists the streams.
        for s in &mut file.stages {
            let Some(kind) = kinds.get(s.kind.get_ref()) else { continue };
            let ports: Vec<(&str, &str)> =
                kind.ports().inputs.iter().map(|p| (p.name, p.frame_type.schema_name())).collect();
            let name = s.name.span();
            s.inputs.bind(&ports, name).map_err(|m| {
                at.stage(m.span, s.name.get_ref(), format!("kind `{}` {}", s.kind.get_ref(), m.message))
            })?;
        }
        // Every stream has exactly one producer, of a known type.
        let mut streams: BTreeMap<String, (usize, FrameType)> = BTreeMap::new();
        for (i, s) in file.stages.iter().enumerate() {
            let name = s.name.get_ref();
            if file.stages[..i].iter().any(|o| o.name.get_ref() == name) {
                return Err(at.stage(s.name.span(), name, "a second stage of that name".into()));
            }
            let out_types: Vec<FrameType> = match s.kind.get_ref().as_str() {
                "custom" => {
                    if s.command.is_none() {
                        return Err(at.stage(
                            s.kind.span(),
                            name,
                            "kind \"custom\" needs `command`, the program to run".into(),
                        ));
                    }
                    vec![s.output_frame_type(); s.outputs.len()]
                }
                k => {
                    let kind = kinds.get(k).ok_or_else(|| ConfigError::UnknownKind {
                        path: path.to_path_buf(),
                        line: at.line(s.kind.span()),
                        stage: name.clone(),
                        kind: k.to_string(),
                        known: kinds.names(),
                    })?;
                    let spec = kind.ports();
                    if let Some(t) = s.input_type.as_ref().or(s.output_type.as_ref())
                        && !spec.any_type
                    {
                        return Err(at.stage(
                            t.span(),
                            name,
                            format!("input_type/output_type are for kind \"custom\"; kind `{k}` has fixed frame types"),
                        ));
                    }
                    if s.outputs.len() < spec.min_outputs || s.outputs.len() > spec.outputs.len() {
                        return Err(at.stage(
                            s.name.span(),
                            name,
                            format!(
                                "kind `{k}` has {}..={} outputs, {} given",
                                spec.min_outputs,
                                spec.outputs.len(),
                                s.outputs.len()
                            ),
                        ));
                    }
                    if params {
                        kind.check_params(&ParamSource { path, text, stage: s })?;
                    }
                    if spec.any_type {
                        vec![s.output_frame_type(); s.outputs.len()]
                    } else {
                        spec.outputs[..s.outputs.len()].to_vec()
                    }
                }
            };
            for (o, t) in s.outputs.iter().zip(out_types) {
                if let Some((j, _)) = streams.get(o.get_ref()) {
                    return Err(at.stream(
                        o,
                        format!(
                            "stream `{}` is already produced by stage `{}`",
                            o.get_ref(),
                            file.stages[*j].name.get_ref()
                        ),
                    ));
                }
                streams.insert(o.get_ref().clone(), (i, t));
            }
        }
        // Every input exists and has the type the stage takes.
        for s in &file.stages {
            let want: Vec<FrameType> = match s.kind.get_ref().as_str() {
                "custom" => vec![s.input_frame_type(); s.inputs.len()],
                k => match kinds.get(k).map(|x| x.ports()) {
                    Some(p) if p.any_type => vec![s.input_frame_type(); s.inputs.len()],
                    Some(p) => p.inputs.iter().map(|p| p.frame_type).collect(),
                    None => Vec::new(),
                },
            };
            for (n, inp) in s.inputs.iter().enumerate() {
                let want = want.get(n).copied();
                let (_, ty) = streams.get(inp.get_ref()).ok_or_else(|| {
                    at.stream(
                        inp,
                        format!("stage `{}`: no stage produces the input stream `{}`", s.name.get_ref(), inp.get_ref()),
                    )
                })?;
                if let Some(want) = want
                    && want != *ty
                {
                    return Err(at.stream(
                        inp,
                        format!(
                            "stage `{}`: input `{}` carries {ty} frames, the stage takes {want}",
                            s.name.get_ref(),
                            inp.get_ref()
                        ),
                    ));
                }
            }
        }
        let h = &file.pipeline;
        let replay = *h.replay_frames.get_ref();
        if !(1024..=MAX_REPLAY_FRAMES).contains(&replay) {
            return Err(at.setting(
                "replay_frames",
                h.replay_frames.span(),
                format!(
                    "replay_frames = {replay} must be 1024..={MAX_REPLAY_FRAMES} frames (memory: that many frames per stream)"
                ),
            ));
        }
        let in_flight = crate::transport::shm::ShmOptions::new("check").in_flight_frames() as u64;
        let part_rows = *h.part_rows.get_ref();
        if part_rows == 0 || part_rows + in_flight > replay {
            return Err(at.setting(
                "part_rows",
                h.part_rows.span(),
                format!(
                    "part_rows = {part_rows} must be 1..={}: a killed recorder loses its open part and what was in flight ({in_flight} frames), and its producer can replay only replay_frames = {replay}",
                    replay.saturating_sub(in_flight)
                ),
            ));
        }
        let secs = *h.part_seconds.get_ref();
        if !(0.1..=86_400.0).contains(&secs) {
            let message = format!("part_seconds = {secs} must be 0.1..=86400 s");
            return Err(at.setting("part_seconds", h.part_seconds.span(), message));
        }
        let sync = *h.sync_seconds.get_ref();
        if !(0.01..=60.0).contains(&sync) {
            let message = format!("sync_seconds = {sync} must be 0.01..=60 s");
            return Err(at.setting("sync_seconds", h.sync_seconds.span(), message));
        }
        for (what, list) in [("record", &h.record), ("lossy", &h.lossy)] {
            if let Some(r) = list.iter().find(|r| !streams.contains_key(r.get_ref())) {
                return Err(at.stream(r, format!("{what}: no stage produces the stream `{}`", r.get_ref())));
            }
            if let Some((_, r)) =
                list.iter().enumerate().find(|(i, r)| list[..*i].iter().any(|o| o.get_ref() == r.get_ref()))
            {
                return Err(at.stream(r, format!("{what}: the stream `{}` is listed twice", r.get_ref())));
            }
        }
        if let Some(r) = h.record.iter().find(|r| h.lossy.iter().any(|l| l.get_ref() == r.get_ref())) {
            return Err(at.stream(
                r,
                format!(
                    "record: the stream `{}` is lossy; its recording would have gaps. Record the stream it is made from",
                    r.get_ref()
                ),
            ));
        }
        check_hosts(&file, &at)?;
        let p = Self { path: path.to_path_buf(), file, streams };
        if let Some(i) = p.find_cycle() {
            let s = &p.file.stages[i];
            return Err(ConfigError::Cycle {
                path: path.to_path_buf(),
                line: at.line(s.name.span()),
                stage: s.name.get_ref().clone(),
            });
        }
        Ok(p)
    }

    /// The part of a pipeline on several hosts that runs on `host`: its
    /// stages, a `zenoh-publish` bridge (`zenoh-out:STREAM`) for every
    /// stream of theirs that another host reads, a `zenoh-subscribe`
    /// bridge (`zenoh-in:STREAM`) for every stream they read from another
    /// host, and the recorded streams that are here. A pipeline on one
    /// host is returned as it is (`host` must then be `None`). `params`:
    /// check every stage's params again (the launcher; a stage process
    /// does not, as [`Pipeline::load_for_stage`]).
    pub fn on_host(self, host: Option<&str>, kinds: &Registry, params: bool) -> Result<Self, ConfigError> {
        let invalid = |message: String| ConfigError::Hosts { path: self.path.clone(), line: 0, message };
        let hosts = &self.file.hosts;
        let Some(here) = host else {
            if hosts.is_empty() {
                return Ok(self);
            }
            let names: Vec<&str> = hosts.keys().map(String::as_str).collect();
            return Err(invalid(format!("the pipeline runs on the hosts {}: give --host NAME", names.join(", "))));
        };
        if !hosts.contains_key(here) {
            let names: Vec<&str> = hosts.keys().map(String::as_str).collect();
            return Err(invalid(if names.is_empty() {
                format!("--host {here}: the pipeline names no [hosts]; it runs on one host")
            } else {
                format!("--host {here}: no such host; the pipeline's hosts are {}", names.join(", "))
            }));
        }
        if kinds.get("zenoh-publish").is_none() {
            return Err(invalid(format!(
                "--host {here}: this magpipe was built without the bridges between hosts; build it with `--features zenoh`"
            )));
        }
        let host_of = |s: &StageSpec| s.host.as_ref().map_or("", |h| h.get_ref().as_str()).to_string();
        let mut file = self.file.clone();
        file.stages.retain(|s| host_of(s) == here);
        let prefix =
            self.file.network.key_prefix.clone().unwrap_or_else(|| format!("magpipe/{}", self.file.pipeline.name));
        let replay = self.file.network.replay_frames.unwrap_or(DEFAULT_BRIDGE_REPLAY_FRAMES);
        let router = self.file.network.router.as_ref().map(|r| r.get_ref().clone());
        // Streams each host publishes to others, in name order (their ports).
        let mut published: BTreeMap<String, Vec<String>> = BTreeMap::new();
        let mut bridges = Vec::new();
        for (stream, (i, ty)) in &self.streams {
            let from = host_of(&self.file.stages[*i]);
            let mut readers: Vec<String> = self
                .file
                .stages
                .iter()
                .filter(|s| s.inputs.iter().any(|x| x.get_ref() == stream))
                .map(host_of)
                .filter(|h| *h != from)
                .collect();
            readers.sort();
            readers.dedup();
            if readers.is_empty() {
                continue;
            }
            let list = published.entry(from.clone()).or_default();
            list.push(stream.clone());
            let endpoint = match &router {
                Some(r) => r.clone(),
                None => {
                    let listen = hosts[&from].listen.as_ref().ok_or_else(|| {
                        invalid(format!(
                            "stream `{stream}` goes from host `{from}` to {}: give [hosts.{from}] listen = \"tcp/ADDRESS:PORT\" or [network] router",
                            readers.join(", ")
                        ))
                    })?;
                    offset_port(listen.get_ref(), list.len() - 1).map_err(&invalid)?
                }
            };
            let mode = if router.is_some() { "client" } else { "peer" };
            let key = format!("{prefix}/{stream}");
            let mut params = toml::Table::new();
            params.insert("key".into(), key.into());
            params.insert("mode".into(), mode.into());
            params.insert("endpoint".into(), endpoint.into());
            if from == here {
                params.insert("subscribers".into(), readers.clone().into());
                params.insert("replay_frames".into(), (replay as i64).into());
                if let Some(w) = &self.file.network.when_full {
                    params.insert("when_full".into(), w.clone().into());
                }
                if let Some(l) = self.file.network.linger_s {
                    params.insert("linger_s".into(), l.into());
                }
                bridges.push(bridge_stage(format!("zenoh-out:{stream}"), "zenoh-publish", params, *ty, stream, true));
            } else if readers.iter().any(|r| r == here) {
                params.insert("host".into(), here.into());
                bridges.push(bridge_stage(format!("zenoh-in:{stream}"), "zenoh-subscribe", params, *ty, stream, false));
            }
        }
        file.stages.extend(bridges);
        let present: Vec<String> =
            file.stages.iter().flat_map(|s| s.outputs.iter().map(|o| o.get_ref().clone())).collect();
        file.pipeline.record.retain(|r| present.contains(r.get_ref()));
        file.pipeline.lossy.retain(|r| present.contains(r.get_ref()));
        file.hosts.clear();
        for s in &mut file.stages {
            s.host = None;
        }
        let text = std::fs::read_to_string(&self.path).unwrap_or_default();
        Self::check(&self.path, &text, file, kinds, params)
    }
}

/// `tcp/ADDRESS:PORT` with `n` added to its port.
fn offset_port(endpoint: &str, n: usize) -> Result<String, String> {
    let bad = || format!("`{endpoint}` is not a Zenoh endpoint `PROTOCOL/ADDRESS:PORT`");
    let (head, port) = endpoint.rsplit_once(':').ok_or_else(bad)?;
    let port: u16 = port.parse().map_err(|_| bad())?;
    let port = port.checked_add(n as u16).ok_or_else(bad)?;
    Ok(format!("{head}:{port}"))
}

/// A bridge's entry, made by [`Pipeline::on_host`].
fn bridge_stage(
    name: String,
    kind: &str,
    params: toml::Table,
    ty: FrameType,
    stream: &str,
    publish: bool,
) -> StageSpec {
    let at = |v: String| Spanned::new(0..0, v);
    let typed = || Some(Spanned::new(0..0, ty));
    StageSpec {
        name: at(name),
        kind: at(kind.into()),
        command: None,
        input_type: if publish { typed() } else { None },
        output_type: if publish { None } else { typed() },
        inputs: StageInputs::list(if publish { vec![at(stream.into())] } else { Vec::new() }),
        outputs: if publish { Vec::new() } else { vec![at(stream.into())] },
        params: Spanned::new(0..0, params),
        on_panic: PanicPolicy::Stop,
        // A bridge holds what the other host has not confirmed: a restart
        // would not have it (docs/engine.md, "Across hosts").
        restart: RestartPolicy::Never,
        host: None,
    }
}

/// Where in the pipeline file a refusal points.
struct Here<'a> {
    path: &'a Path,
    text: &'a str,
}

impl Here<'_> {
    /// The 1-based line of a byte span.
    fn line(&self, span: std::ops::Range<usize>) -> usize {
        self.text[..span.start.min(self.text.len())].matches('\n').count() + 1
    }

    fn stage(&self, span: std::ops::Range<usize>, stage: &str, message: String) -> ConfigError {
        ConfigError::Stage { path: self.path.to_path_buf(), line: self.line(span), stage: stage.to_string(), message }
    }

    fn stream(&self, stream: &Spanned<String>, message: String) -> ConfigError {
        let (path, line) = (self.path.to_path_buf(), self.line(stream.span()));
        ConfigError::Stream { path, line, stream: stream.get_ref().clone(), message }
    }

    fn setting(&self, key: &'static str, span: std::ops::Range<usize>, message: String) -> ConfigError {
        ConfigError::Setting { path: self.path.to_path_buf(), line: self.line(span), key, message }
    }
}

/// Hosts are all declared or none: every stage of a pipeline with `[hosts]`
/// names one of them.
fn check_hosts(file: &PipelineFile, at: &Here<'_>) -> Result<(), ConfigError> {
    let bad = |span, message| ConfigError::Hosts { path: at.path.to_path_buf(), line: at.line(span), message };
    let names: Vec<&str> = file.hosts.keys().map(String::as_str).collect();
    for s in &file.stages {
        match (&s.host, names.is_empty()) {
            (Some(h), true) => {
                return Err(bad(
                    h.span(),
                    format!("stage `{}`: host `{}` but the pipeline has no [hosts]", s.name.get_ref(), h.get_ref()),
                ));
            }
            (Some(h), false) if !names.contains(&h.get_ref().as_str()) => {
                return Err(bad(
                    h.span(),
                    format!(
                        "stage `{}`: no host `{}`; [hosts] are {}",
                        s.name.get_ref(),
                        h.get_ref(),
                        names.join(", ")
                    ),
                ));
            }
            (None, false) => {
                return Err(bad(
                    s.name.span(),
                    format!("stage `{}`: give its `host`, one of {}", s.name.get_ref(), names.join(", ")),
                ));
            }
            _ => {}
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    use std::path::PathBuf;

    use serde::Deserialize;

    use crate::kind::{Kind, NoParams, Params, Port, Ports, StageContext};
    use crate::stage::{StageError, StageStats};

    #[derive(Deserialize, schemars::JsonSchema)]
    #[serde(deny_unknown_fields)]
    #[allow(dead_code)]
    struct SimParams {
        scenario: PathBuf,
        seed: Option<u64>,
    }
    impl Params for SimParams {}

    fn never<P>(_: &StageContext<'_>, _: P) -> Result<StageStats, StageError> {
        unreachable!("the config tests run nothing")
    }

    static SIM: Kind<SimParams> =
        Kind::new("simulate", "the digital twin", Ports::source(&[FrameType::Raw, FrameType::Truth]), never);
    static PASS: Kind<NoParams> = Kind::new(
        "passthrough",
        "copies frames",
        Ports::filter(&[Port::new("in", FrameType::Raw)], &[FrameType::Raw]),
        never,
    );
    static JOIN: Kind<NoParams> = Kind::new(
        "join",
        "two inputs",
        Ports::sink(&[Port::new("frames", FrameType::Raw), Port::new("truth", FrameType::Truth)]),
        never,
    );
    static KINDS: Registry = Registry::new(&[&SIM, &PASS, &JOIN]);

    const GOOD: &str = r#"
[pipeline]
name = "t"
record = ["raw", "b"]

[[stage]]
name = "source"
kind = "simulate"
outputs = ["raw", "truth"]
params = { scenario = "s.toml" }

[[stage]]
name = "a"
kind = "passthrough"
inputs = ["raw"]
outputs = ["a"]

[[stage]]
name = "b"
kind = "passthrough"
inputs = ["a"]
outputs = ["b"]
"#;

    fn err(text: &str) -> (usize, String) {
        match Pipeline::parse(Path::new("p.toml"), text, &KINDS) {
            Err(e) => (e.line().unwrap_or_else(|| panic!("{e}")), e.to_string()),
            Ok(_) => panic!("expected an error"),
        }
    }

    #[test]
    fn a_good_pipeline_is_accepted() {
        let p = Pipeline::parse(Path::new("p.toml"), GOOD, &KINDS).unwrap();
        assert_eq!(p.consumers("raw"), 2);
        assert_eq!(p.consumers("a"), 1);
        assert_eq!(p.consumers("truth"), 0);
        assert_eq!(p.streams["truth"].1, FrameType::Truth);
    }

    fn with_join(inputs: &str) -> String {
        format!("{GOOD}\n[[stage]]\nname = \"j\"\nkind = \"join\"\ninputs = {inputs}\n")
    }

    #[test]
    fn inputs_named_by_port_in_any_order_or_listed_in_port_order() {
        for inputs in
            [r#"{ truth = "truth", frames = "b" }"#, r#"{ frames = "b", truth = "truth" }"#, r#"["b", "truth"]"#]
        {
            let p = Pipeline::parse(Path::new("p.toml"), &with_join(inputs), &KINDS).unwrap();
            let j = p.stage("j").unwrap();
            let streams: Vec<&str> = j.inputs.iter().map(|s| s.get_ref().as_str()).collect();
            assert_eq!(streams, ["b", "truth"], "{inputs}");
            assert_eq!(j.inputs.port_names(), ["frames", "truth"], "{inputs}");
            assert_eq!(j.inputs.port_index("truth"), Some(1));
        }
        // Listed in the wrong order, the types disagree, naming the stream.
        let (line, m) = err(&with_join(r#"["truth", "b"]"#));
        assert_eq!(line, 27, "{m}");
        assert!(m.contains("input `truth` carries truth_frame frames, the stage takes raw_frame"), "{m}");
        let (line, m) = err(&with_join(r#"{ frames = "b", truht = "truth" }"#));
        assert_eq!(line, 27, "{m}");
        assert!(m.contains("has no input `truht`; its inputs: frames (raw_frame), truth (truth_frame)"), "{m}");
        let (line, m) = err(&with_join(r#"{ frames = "b" }"#));
        assert_eq!(line, 25, "{m}");
        assert!(m.contains("needs a stream for input truth"), "{m}");
        let (_, m) = err(&with_join(r#"["b"]"#));
        assert!(m.contains("takes 2 inputs (frames (raw_frame), truth (truth_frame)), 1 given"), "{m}");
        let (_, m) = err(&with_join(r#"{ frames = "b", truth = "nothing" }"#));
        assert!(m.contains("no stage produces the input stream `nothing`"), "{m}");
        let (_, m) = err(&with_join("7"));
        assert!(m.contains("a list of streams, or a table of input ports"), "{m}");
    }

    #[test]
    fn each_kind_of_refusal_is_its_own_variant_naming_what_it_concerns() {
        let parse = |text: &str| Pipeline::parse(Path::new("p.toml"), text, &KINDS).unwrap_err();
        let e =
            parse(&GOOD.replace("kind = \"passthrough\"\ninputs = [\"a\"]", "kind = \"passthru\"\ninputs = [\"a\"]"));
        assert!(
            matches!(&e, ConfigError::UnknownKind { stage, kind, line: 20, .. } if stage == "b" && kind == "passthru"),
            "{e}"
        );
        let e = parse(&GOOD.replace("inputs = [\"raw\"]", "inputs = [\"b\"]"));
        assert!(matches!(&e, ConfigError::Cycle { stage, .. } if stage == "a"), "{e}");
        let e = parse(&GOOD.replace("inputs = [\"a\"]", "inputs = [\"truth\"]"));
        assert!(matches!(&e, ConfigError::Stream { stream, line: 21, .. } if stream == "truth"), "{e}");
        let e =
            parse(&GOOD.replace("params = { scenario = \"s.toml\" }", "params = { scenario = \"s.toml\", sed = 4 }"));
        assert!(matches!(&e, ConfigError::Params { stage, line: 10, .. } if stage == "source"), "{e}");
        let e = parse(&GOOD.replace("name = \"t\"\n", "name = \"t\"\nsync_seconds = 100\n"));
        assert!(matches!(&e, ConfigError::Setting { key: "sync_seconds", line: 4, .. }), "{e}");
        let e = parse(&with_join(r#"{ frames = "b" }"#));
        assert!(matches!(&e, ConfigError::Stage { stage, .. } if stage == "j"), "{e}");
        let e = parse(&GOOD.replace("name = \"b\"\n", "name = \"b\"\nhost = \"x\"\n"));
        assert!(matches!(&e, ConfigError::Hosts { .. }), "{e}");
        let e = parse("[pipeline]\nname = 3\n");
        assert!(matches!(&e, ConfigError::Syntax { line: 2, .. }), "{e}");
        assert!(e.to_string().starts_with("p.toml:2: "), "{e}");
    }

    #[test]
    fn restart_policies_parse() {
        let text = GOOD
            .replace("name = \"a\"\n", "name = \"a\"\nrestart = \"never\"\n")
            .replace("name = \"b\"\n", "name = \"b\"\nrestart = { on_failure = { max_restarts = 7 } }\n");
        let p = Pipeline::parse(Path::new("p.toml"), &text, &KINDS).unwrap();
        assert_eq!(p.stage("a").unwrap().restart, RestartPolicy::Never);
        assert_eq!(p.stage("b").unwrap().restart, RestartPolicy::OnFailure { max_restarts: 7 });
        assert_eq!(p.stage("source").unwrap().restart, RestartPolicy::OnFailure { max_restarts: 3 });
    }

    #[test]
    fn errors_name_the_line() {
        let (line, m) =
            err(&GOOD.replace("kind = \"passthrough\"\ninputs = [\"a\"]", "kind = \"passthru\"\ninputs = [\"a\"]"));
        assert_eq!(line, 20, "{m}");
        assert!(m.contains("unknown kind `passthru`") && m.contains("simulate, passthrough"), "{m}");

        let (line, m) = err(&GOOD.replace("inputs = [\"raw\"]", "inputs = [\"b\"]"));
        assert_eq!(line, 13, "{m}");
        assert!(m.contains("cycle"), "{m}");

        let (line, m) = err(&GOOD.replace("inputs = [\"a\"]", "inputs = [\"truth\"]"));
        assert_eq!(line, 21, "{m}");
        assert!(m.contains("truth_frame") && m.contains("raw_frame"), "{m}");

        let (line, m) = err(&GOOD.replace("params = { scenario = \"s.toml\" }", ""));
        assert_eq!(line, 7, "{m}");
        assert!(m.contains("missing field `scenario`") && m.contains("accepts params scenario, seed"), "{m}");

        // Params: a typo, a wrong type, in both table forms, each on its line.
        let (line, m) =
            err(&GOOD.replace("params = { scenario = \"s.toml\" }", "params = { scenario = \"s.toml\", sed = 4 }"));
        assert_eq!(line, 10, "{m}");
        assert!(m.contains("unknown field `sed`") && m.contains("scenario, seed"), "{m}");
        let (line, m) = err(&GOOD
            .replace("params = { scenario = \"s.toml\" }", "[stage.params]\nscenario = \"s.toml\"\nseed = \"one\"\n"));
        assert_eq!(line, 12, "{m}");
        assert!(m.contains("seed") || m.contains("expected u64"), "{m}");
        let (line, m) = err(&GOOD.replace("outputs = [\"a\"]", "outputs = [\"a\"]\nparams = { x = 1 }"));
        assert_eq!(line, 17, "{m}");
        assert!(m.contains("unknown field `x`") && m.contains("takes no params"), "{m}");
        let (line, m) = err(&GOOD.replace("outputs = [\"a\"]", "outputs = [\"a\"]\ninput_type = \"corrected_frame\""));
        assert_eq!(line, 17, "{m}");
        assert!(m.contains("are for kind \"custom\""), "{m}");
        let (line, m) = err(&GOOD.replace(
            "kind = \"passthrough\"\ninputs = [\"a\"]",
            "kind = \"custom\"\ncommand = \"x\"\ninput_type = \"raw_frames\"\ninputs = [\"a\"]",
        ));
        assert_eq!(line, 22, "{m}");
        assert!(m.contains("unknown frame type `raw_frames`") && m.contains("corrected_frame"), "{m}");

        let (_, m) = err(&GOOD.replace("record = [\"raw\", \"b\"]", "record = [\"raw\", \"zz\"]"));
        assert!(m.contains("`zz`"), "{m}");

        let (line, m) = err(&GOOD.replace("outputs = [\"b\"]", "outputs = [\"a\"]"));
        assert_eq!(line, 22, "{m}");
        assert!(m.contains("already produced by stage `a`"), "{m}");

        let (line, m) = err(&GOOD.replace("name = \"b\"", "nme = \"b\""));
        assert!(line >= 17 && m.contains("nme"), "{line}: {m}");
    }

    #[test]
    fn a_stream_keeps_what_restarts_downstream_may_need() {
        // raw → p1 → p2 → p3, raw and p3 recorded; p3 → view lossy.
        let text = r#"
[pipeline]
name = "t"
record = ["raw", "p3"]
lossy = ["view"]
part_rows = 1000

[[stage]]
name = "source"
kind = "sim"
outputs = ["raw"]

[[stage]]
name = "p1"
kind = "filter"
inputs = ["raw"]
outputs = ["p1"]

[[stage]]
name = "p2"
kind = "filter"
inputs = ["p1"]
outputs = ["p2"]

[[stage]]
name = "p3"
kind = "filter"
inputs = ["p2"]
outputs = ["p3"]

[[stage]]
name = "v"
kind = "filter"
inputs = ["p3"]
outputs = ["view"]
"#;
        let f: PipelineFile = toml::from_str(text).unwrap();
        let hop = 10;
        // p3: its recorder's open part and queue, or `v`'s queue.
        assert_eq!(f.frames_behind("p3", hop), 1000 + hop);
        assert_eq!(f.frames_behind("p2", hop), 1000 + 2 * hop);
        assert_eq!(f.frames_behind("p1", hop), 1000 + 3 * hop);
        assert_eq!(f.frames_behind("raw", hop), 1000 + 4 * hop);
        assert_eq!(f.frames_behind("view", hop), 0);
    }

    #[test]
    fn a_part_must_fit_in_the_replay_buffer_with_what_is_in_flight() {
        let with =
            |extra: &str| GOOD.replace("record = [\"raw\", \"b\"]", &format!("record = [\"raw\", \"b\"]\n{extra}"));
        // 19 batches of 256 frames can be in flight behind a recorder's open part.
        let (line, m) = err(&with("replay_frames = 20000\npart_rows = 15137"));
        assert_eq!(line, 6, "{m}");
        assert!(m.contains("part_rows = 15137 must be 1..=15136"), "{m}");
        assert!(
            Pipeline::parse(Path::new("p.toml"), &with("replay_frames = 20000\npart_rows = 15136"), &KINDS).is_ok()
        );
        let (line, m) = err(&with("replay_frames = 100"));
        assert_eq!(line, 5, "{m}");
        assert!(m.contains("replay_frames = 100 must be 1024..="), "{m}");
    }

    #[test]
    fn a_lossy_stream_cannot_be_recorded() {
        let (_, m) = err(&GOOD.replace("record = [\"raw\", \"b\"]", "record = [\"raw\", \"b\"]\nlossy = [\"b\"]"));
        assert!(m.contains("the stream `b` is lossy"), "{m}");
    }

    /// Any params: the bridges' are the bridge crate's to check.
    #[derive(Deserialize, schemars::JsonSchema)]
    struct AnyParams {}
    impl Params for AnyParams {}
    static ZPUB: Kind<AnyParams> = Kind::new("zenoh-publish", "bridge out", Ports::any_sink(), never);
    static ZSUB: Kind<AnyParams> = Kind::new("zenoh-subscribe", "bridge in", Ports::any_source(), never);
    static HOSTED: Registry = Registry::new(&[&SIM, &PASS, &ZPUB, &ZSUB]);

    const TWO_HOSTS: &str = r#"
[pipeline]
name = "t"
record = ["raw", "a", "b"]

[hosts.air]
listen = "tcp/10.0.0.2:7447"
[hosts.ground]
listen = "tcp/10.0.0.3:7447"

[[stage]]
name = "source"
host = "air"
kind = "simulate"
outputs = ["raw", "truth"]
params = { scenario = "s.toml" }

[[stage]]
name = "a"
host = "ground"
kind = "passthrough"
inputs = ["raw"]
outputs = ["a"]

[[stage]]
name = "b"
host = "air"
kind = "passthrough"
inputs = ["a"]
outputs = ["b"]
"#;

    #[test]
    fn each_host_gets_its_stages_a_bridge_per_crossing_stream_and_the_recordings_it_has() {
        let whole = Pipeline::parse(Path::new("p.toml"), TWO_HOSTS, &HOSTED).unwrap();
        let air = whole.clone().on_host(Some("air"), &HOSTED, false).unwrap();
        let names: Vec<&str> = air.file.stages.iter().map(|s| s.name.get_ref().as_str()).collect();
        // `raw` goes to the ground, `a` comes back: one bridge each way.
        assert_eq!(names, ["source", "b", "zenoh-in:a", "zenoh-out:raw"]);
        let out = air.stage("zenoh-out:raw").unwrap();
        assert_eq!(out.inputs[0].get_ref(), "raw");
        assert_eq!(out.input_frame_type(), FrameType::Raw);
        let params = out.params.get_ref();
        assert_eq!(params["key"].as_str(), Some("magpipe/t/raw"));
        assert_eq!(params["mode"].as_str(), Some("peer"));
        // The air host's streams in name order: `raw` is its only one, on the first port.
        assert_eq!(params["endpoint"].as_str(), Some("tcp/10.0.0.2:7447"));
        assert_eq!(params["subscribers"].as_array().map(Vec::len), Some(1));
        let recorded: Vec<&str> = air.file.pipeline.record.iter().map(|r| r.get_ref().as_str()).collect();
        assert_eq!(recorded, ["raw", "a", "b"], "`a` is recorded on both hosts: it is on both");
        let ground = whole.clone().on_host(Some("ground"), &HOSTED, false).unwrap();
        let names: Vec<&str> = ground.file.stages.iter().map(|s| s.name.get_ref().as_str()).collect();
        assert_eq!(names, ["a", "zenoh-out:a", "zenoh-in:raw"]);
        let recorded: Vec<&str> = ground.file.pipeline.record.iter().map(|r| r.get_ref().as_str()).collect();
        assert_eq!(recorded, ["raw", "a"]);
        assert_eq!(
            ground.stage("zenoh-out:a").unwrap().params.get_ref()["endpoint"].as_str(),
            Some("tcp/10.0.0.3:7447")
        );
        // Without its `listen`, the ground cannot publish `a`, unless through a router.
        let unlisted = TWO_HOSTS.replace("listen = \"tcp/10.0.0.3:7447\"\n", "");
        let p = Pipeline::parse(Path::new("p.toml"), &unlisted, &HOSTED).unwrap();
        let m = p.on_host(Some("ground"), &HOSTED, false).unwrap_err().to_string();
        assert!(m.contains("stream `a` goes from host `ground` to air: give [hosts.ground] listen"), "{m}");
        let routed = unlisted
            .replace("[[stage]]\nname = \"source\"", "[network]\nrouter = \"tcp/r:1\"\n\n[[stage]]\nname = \"source\"");
        let p = Pipeline::parse(Path::new("p.toml"), &routed, &HOSTED).unwrap().on_host(Some("ground"), &HOSTED, false);
        let bridge = p.unwrap().stage("zenoh-out:a").unwrap().params.get_ref().clone();
        assert_eq!((bridge["mode"].as_str(), bridge["endpoint"].as_str()), (Some("client"), Some("tcp/r:1")));
    }

    #[test]
    fn a_host_is_named_by_every_stage_and_given_to_run() {
        let whole = Pipeline::parse(Path::new("p.toml"), TWO_HOSTS, &HOSTED).unwrap();
        let m = whole.clone().on_host(None, &HOSTED, false).unwrap_err().to_string();
        assert!(m.contains("give --host NAME") && m.contains("air, ground"), "{m}");
        let m = whole.clone().on_host(Some("sea"), &HOSTED, false).unwrap_err().to_string();
        assert!(m.contains("no such host"), "{m}");
        let m = whole.on_host(Some("air"), &KINDS, false).unwrap_err().to_string();
        assert!(m.contains("--features zenoh"), "{m}");
        let (line, m) = err(&TWO_HOSTS.replace("host = \"ground\"\n", ""));
        assert!(m.contains("stage `a`: give its `host`, one of air, ground"), "{m}");
        assert_eq!(line, 19, "the line of the stage's name");
        let (_, m) = err(&TWO_HOSTS.replace("host = \"ground\"", "host = \"sea\""));
        assert!(m.contains("no host `sea`"), "{m}");
        let (_, m) = err(&GOOD.replace("name = \"a\"", "name = \"a\"\nhost = \"x\""));
        assert!(m.contains("has no [hosts]"), "{m}");
    }
}
