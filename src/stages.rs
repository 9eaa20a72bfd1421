//! The built-in stage kinds and the entry point of a stage process
//! (`magpipe stage`, started by `magpipe run`).

use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use magpipe_pipeline::config::{KindSpec, Pipeline, recorder_name};
use magpipe_pipeline::recorder::PartRecorder;
use magpipe_pipeline::stage::{
    PassThrough, RunOptions, Source, StageError, StageStats, run_filter, run_sink, run_source,
};
use magpipe_pipeline::transport::FrameSender;
use magpipe_pipeline::transport::shm::{ShmFanOut, ShmOptions, ShmStreams, link_name};
use magpipe_schemas::{CorrectedFrame, FileMeta, RawFrame, TargetFrame, TruthFrame};
use magpipe_twin::{Scenario, Twin};

/// The kinds `pipeline.toml` may name (besides `custom`).
pub const KINDS: &[KindSpec] = &[
    KindSpec {
        name: "simulate",
        input_type: None,
        output_types: &["raw_frame"],
        min_inputs: 0,
        max_inputs: 0,
        min_outputs: 1,
        required_params: &["scenario"],
        description: "the digital twin as a live source; params: scenario = \"FILE.toml\", optional seed, optional phases = [\"precal\", \"bench\", \"survey\"] (a subset)",
    },
    KindSpec {
        name: "replay",
        input_type: None,
        output_types: &["raw_frame"],
        min_inputs: 0,
        max_inputs: 0,
        min_outputs: 1,
        required_params: &["file"],
        description: "a recorded stream as a source; params: file = \"FILE.parquet|FILE.csv|STREAM-DIR\", rate = \"full\" (default) or \"recorded\", speed = factor on the recorded rate (default 1)",
    },
    KindSpec {
        name: "acquire",
        input_type: None,
        output_types: &["raw_frame"],
        min_inputs: 0,
        max_inputs: 0,
        min_outputs: 1,
        required_params: &[],
        description: "a live instrument sending CSV lines in the raw-frame column order; params: one of listen = \"HOST:PORT\" (TCP server, one connection), connect = \"HOST:PORT\" (TCP client), udp = \"HOST:PORT\" (datagrams of whole lines; a datagram END ends the stream), device = \"/dev/ttyUSB0\" (a serial device or any file, configured beforehand with stty)",
    },
    KindSpec {
        name: "passthrough",
        input_type: Some("raw_frame"),
        output_types: &["raw_frame"],
        min_inputs: 1,
        max_inputs: 1,
        min_outputs: 1,
        required_params: &[],
        description: "copies every frame from its input to its output",
    },
    KindSpec {
        name: "correct",
        input_type: Some("raw_frame"),
        output_types: &["corrected_frame"],
        min_inputs: 1,
        max_inputs: 1,
        min_outputs: 1,
        required_params: &["instrument"],
        description: "applies a calibration file to every raw frame: calibrated vectors in the platform frame, field at the array centre, gradient tensor and its invariants, quality flags; params: calibration = \"calibration.toml\", instrument = \"FILE.toml\", optional level = \"full\" (default) | \"precal\" | \"passport\"",
    },
    KindSpec {
        name: "locate",
        input_type: Some("corrected_frame"),
        output_types: &["target_frame"],
        min_inputs: 1,
        max_inputs: 1,
        min_outputs: 1,
        required_params: &[],
        description: "locates dipole targets as the platform passes them (Euler deconvolution of each pass, from the tensor and the centre field); params: optional threshold_nt_per_m (normalised source strength that starts a pass, default 5)",
    },
    KindSpec {
        name: "calibrate",
        input_type: Some("raw_frame"),
        output_types: &[],
        min_inputs: 1,
        max_inputs: 1,
        min_outputs: 0,
        required_params: &["instrument", "out"],
        description: "runs the three calibration stages on the stream (pre-calibration, base locator, relative pose) and writes the calibration file at its end; params: instrument = \"FILE.toml\", out = \"calibration.toml\" (in the run directory), optional reference = \"scalar\" (default) or a magnitude in nT, variant = \"6+sweep\" | \"12\" | …",
    },
];

/// The calibration stages as a sink: the pre-calibration and the bench
/// reduction accumulate as frames arrive, the rest runs at the end of the
/// stream.
struct CalibrateSink {
    stage: String,
    calibrator: Option<magpipe::calibrate::Calibrator>,
    out: PathBuf,
    source: String,
}

impl magpipe_pipeline::stage::Sink for CalibrateSink {
    type In = RawFrame;
    fn write(&mut self, frames: &[RawFrame]) -> Result<(), StageError> {
        if let Some(c) = self.calibrator.as_mut() {
            frames.iter().for_each(|f| c.push(f));
        }
        Ok(())
    }
    fn finish(&mut self) -> Result<(), StageError> {
        let failed = |message: String| StageError::Failed { stage: self.stage.clone(), message };
        let Some(c) = self.calibrator.take() else { return Ok(()) };
        let provenance = magpipe_schemas::calibration::Provenance {
            software_version: magpipe_schemas::columns::SOFTWARE_VERSION.into(),
            created_utc: magpipe_schemas::provenance::utc_now_rfc3339(),
            source: self.source.clone(),
            inputs_sha256: Default::default(),
        };
        let mut report = c.finish(provenance).map_err(|e| failed(e.to_string()))?;
        report.calibration.save(&self.out).map_err(|e| failed(e.to_string()))?;
        tracing::info!(id = %report.calibration.id, out = %self.out.display(), "calibration written");
        eprint!("{}", magpipe::calibrate::summary(&report));
        Ok(())
    }
}

/// The twin as a pull source: it generates in a thread, a bounded channel
/// keeps memory flat however long the session.
struct SimSource {
    rx: crossbeam_channel::Receiver<Vec<RawFrame>>,
}

impl SimSource {
    fn start(twin: Twin) -> Self {
        let (tx, rx) = crossbeam_channel::bounded(4);
        std::thread::spawn(move || {
            let _ = twin.generate(4096, |raw: &[RawFrame], _: &[TruthFrame]| tx.send(raw.to_vec()));
        });
        Self { rx }
    }
}

impl Source for SimSource {
    type Out = RawFrame;
    fn next_batch(&mut self, out: &mut Vec<RawFrame>) -> Result<bool, StageError> {
        match self.rx.recv() {
            Ok(batch) => {
                out.extend_from_slice(&batch);
                Ok(true)
            }
            Err(_) => Ok(false),
        }
    }
}

/// A recorded stream replayed at full speed or at the recorded rate (`t_s`).
struct ReplaySource {
    frames: Vec<RawFrame>,
    next: usize,
    /// Start of a paced replay, and its speed relative to the recording.
    paced: Option<(std::time::Instant, f64)>,
    /// Last progress line, when stdout is a terminal.
    progress: Option<std::time::Instant>,
}

impl ReplaySource {
    fn open(path: &Path, rate: &str, speed: f64) -> Result<Self> {
        let frames = if path.is_dir() {
            let parts = magpipe_pipeline::recorder::existing_parts(path);
            if parts.is_empty() {
                bail!("{}: no part-*.parquet files to replay", path.display());
            }
            let mut all = Vec::new();
            for p in parts {
                all.extend(magpipe_schemas::io::parquet::read_parquet::<RawFrame>(&p)?.0);
            }
            all
        } else {
            magpipe_schemas::io::read_frames::<RawFrame>(path)?
        };
        let paced = match rate {
            "full" => None,
            "recorded" if speed > 0.0 && speed.is_finite() => Some((std::time::Instant::now(), speed)),
            "recorded" => bail!("params.speed = {speed}: must be a positive factor"),
            other => bail!("params.rate = \"{other}\": use \"full\" or \"recorded\""),
        };
        use std::io::IsTerminal;
        let progress = std::io::stdout().is_terminal().then(std::time::Instant::now);
        Ok(Self { frames, next: 0, paced, progress })
    }
}

impl Source for ReplaySource {
    type Out = RawFrame;
    fn next_batch(&mut self, out: &mut Vec<RawFrame>) -> Result<bool, StageError> {
        let end = (self.next + 256).min(self.frames.len());
        let batch = &self.frames[self.next..end];
        if let (Some((start, speed)), Some(first), Some(last)) = (self.paced, self.frames.first(), batch.last()) {
            // Hold each batch until the recording's clock reaches its last frame.
            let due = std::time::Duration::from_secs_f64(((last.t_s - first.t_s) / speed).max(0.0));
            if let Some(wait) = due.checked_sub(start.elapsed()) {
                std::thread::sleep(wait);
            }
        }
        out.extend_from_slice(batch);
        self.next = end;
        if let Some(last) = self.progress.as_mut()
            && (last.elapsed() > std::time::Duration::from_millis(250) || self.next == self.frames.len())
        {
            *last = std::time::Instant::now();
            let pct = 100.0 * self.next as f64 / self.frames.len().max(1) as f64;
            let bar = "#".repeat((pct / 5.0) as usize);
            print!("\rreplay [{bar:<20}] {}/{} frames ({pct:.0} %)", self.next, self.frames.len());
            if self.next == self.frames.len() {
                println!();
            }
            use std::io::Write;
            let _ = std::io::stdout().flush();
        }
        Ok(self.next < self.frames.len())
    }
}

/// A live instrument: CSV lines in the raw-frame column order over TCP or a
/// serial device. A header line is accepted; a malformed line is counted and
/// logged with its number and content, never dropped in silence.
struct AcquireSource {
    input: std::io::BufReader<Box<dyn std::io::Read + Send>>,
    what: String,
    line_no: u64,
    malformed: u64,
    line: String,
}

impl AcquireSource {
    fn open(spec: &magpipe_pipeline::config::StageSpec) -> Result<Self> {
        let param = |k: &str| spec.params.get(k).and_then(|v| v.as_str()).map(String::from);
        let poll = Some(std::time::Duration::from_millis(200));
        let (input, what): (Box<dyn std::io::Read + Send>, String) = if let Some(addr) = param("listen") {
            let listener = std::net::TcpListener::bind(&addr).with_context(|| format!("listen on {addr}"))?;
            tracing::info!(%addr, "waiting for the instrument to connect");
            let (sock, peer) = listener.accept().with_context(|| format!("accept on {addr}"))?;
            sock.set_read_timeout(poll)?;
            (Box::new(sock), format!("tcp {peer}"))
        } else if let Some(addr) = param("connect") {
            let sock = std::net::TcpStream::connect(&addr).with_context(|| format!("connect to {addr}"))?;
            sock.set_read_timeout(poll)?;
            (Box::new(sock), format!("tcp {addr}"))
        } else if let Some(addr) = param("udp") {
            let socket = std::net::UdpSocket::bind(&addr).with_context(|| format!("bind udp {addr}"))?;
            socket.set_read_timeout(poll)?;
            (Box::new(UdpLines { socket, buf: Vec::new(), pos: 0, ended: false }), format!("udp {addr}"))
        } else if let Some(dev) = param("device") {
            let f = std::fs::File::open(&dev).with_context(|| format!("open {dev}"))?;
            (Box::new(f), dev)
        } else {
            bail!("stage `{}`: give params.listen, params.connect, params.udp or params.device", spec.name.get_ref());
        };
        Ok(Self {
            input: std::io::BufReader::with_capacity(1 << 16, input),
            what,
            line_no: 0,
            malformed: 0,
            line: String::new(),
        })
    }
}

impl Source for AcquireSource {
    type Out = RawFrame;
    fn next_batch(&mut self, out: &mut Vec<RawFrame>) -> Result<bool, StageError> {
        use std::io::BufRead;
        let header = magpipe_schemas::io::csv::header_line::<RawFrame>();
        loop {
            let n = match self.input.read_line(&mut self.line) {
                Ok(n) => n,
                // A read timeout lets the stage see a shutdown request; a partial line stays in `line`.
                Err(e) if matches!(e.kind(), std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut) => {
                    return Ok(true);
                }
                Err(e) => {
                    return Err(StageError::Failed { stage: "acquire".into(), message: format!("{}: {e}", self.what) });
                }
            };
            if n == 0 && self.line.is_empty() {
                if self.malformed > 0 {
                    tracing::warn!(source = %self.what, malformed = self.malformed, lines = self.line_no, "input ended; malformed lines were skipped");
                }
                return Ok(false);
            }
            self.line_no += 1;
            let text = self.line.trim().to_string();
            self.line.clear();
            if text.is_empty() || text == header {
                continue;
            }
            match magpipe_schemas::io::csv::parse_line::<RawFrame>(&text) {
                Ok(f) => out.push(f),
                Err(why) => {
                    self.malformed += 1;
                    tracing::warn!(source = %self.what, line = self.line_no, content = %text, %why, "malformed line skipped");
                }
            }
            // Hand over what has arrived rather than wait for a full batch.
            if out.len() >= 256 || self.input.buffer().is_empty() {
                return Ok(true);
            }
        }
    }
}

/// UDP datagrams as a byte stream of lines; a datagram `END` ends it.
struct UdpLines {
    socket: std::net::UdpSocket,
    buf: Vec<u8>,
    pos: usize,
    ended: bool,
}

impl std::io::Read for UdpLines {
    fn read(&mut self, out: &mut [u8]) -> std::io::Result<usize> {
        if self.pos == self.buf.len() {
            if self.ended {
                return Ok(0);
            }
            self.buf.resize(65_536, 0);
            let n = self.socket.recv(&mut self.buf)?;
            self.buf.truncate(n);
            self.pos = 0;
            if self.buf.trim_ascii() == b"END" {
                self.ended = true;
                self.buf.clear();
                return Ok(0);
            }
            // A datagram holds whole lines.
            if self.buf.last() != Some(&b'\n') {
                self.buf.push(b'\n');
            }
        }
        let n = out.len().min(self.buf.len() - self.pos);
        out[..n].copy_from_slice(&self.buf[self.pos..self.pos + n]);
        self.pos += n;
        Ok(n)
    }
}

fn log_stats(name: &str, s: &StageStats) {
    tracing::info!(
        stage = name,
        frames_in = s.frames_in,
        frames_out = s.frames_out,
        batches_in = s.batches_in,
        idle_waits = s.idle_waits,
        backpressure_waits = s.backpressure_waits,
        skipped = s.skipped.len(),
        seq = %s.input_seq,
        latency_p50_us = s.latency_us.map(|l| l.0),
        latency_p99_us = s.latency_us.map(|l| l.1),
        elapsed_s = s.elapsed.as_secs_f64(),
        "stage done"
    );
}

/// One stage process.
pub fn stage_main(
    pipeline: &Path,
    stage: Option<&str>,
    record: Option<&str>,
    run_id: &str,
    run_dir: &Path,
) -> Result<()> {
    magpipe_pipeline::shutdown::install();
    let p = Pipeline::load(pipeline, KINDS)?;
    let shm = ShmStreams::for_stage(ShmOptions::new(run_id))?;
    if let Some(stream) = record {
        return match p.streams.get(stream).map(|(_, t)| t.as_str()) {
            Some("raw_frame") => record_stream::<RawFrame>(&p, &shm, stream, run_id, run_dir),
            Some("corrected_frame") => record_stream::<CorrectedFrame>(&p, &shm, stream, run_id, run_dir),
            Some("target_frame") => record_stream::<TargetFrame>(&p, &shm, stream, run_id, run_dir),
            Some(t) => bail!("recording {t} streams is not supported (stream `{stream}`)"),
            None => bail!("no stage produces the stream `{stream}`"),
        };
    }
    let name = stage.context("give --stage NAME or --record STREAM")?;
    let spec = p.stage(name).with_context(|| format!("{}: no stage `{name}`", pipeline.display()))?;
    let mut opts = RunOptions::new(name);
    opts.panic_policy = spec.on_panic;
    opts.consumers = spec.outputs.iter().map(|o| p.consumers(o.get_ref())).collect();
    opts.input_lossy = spec.inputs.iter().any(|i| p.file.is_lossy(i.get_ref()));
    // Output endpoints are typed by the stream: raw frames for every
    // built-in kind but `correct` and `locate`.
    let raw_out = !matches!(spec.kind.get_ref().as_str(), "correct" | "locate");
    let mut outs: Vec<ShmFanOut<RawFrame>> = if raw_out { fan_outs(&p, &shm, &spec.outputs)? } else { Vec::new() };
    let mut out_refs: Vec<&mut dyn FrameSender<RawFrame>> =
        outs.iter_mut().map(|o| o as &mut dyn FrameSender<RawFrame>).collect();
    let stats = match spec.kind.get_ref().as_str() {
        "simulate" => {
            let scenario: PathBuf = p.path_param(spec, "scenario").context("params.scenario must be a file name")?;
            let mut loaded = Scenario::load(&scenario)?;
            if let Some(seed) = spec.params.get("seed").and_then(|v| v.as_integer()) {
                loaded.scenario.seed = seed as u64;
            }
            // `phases = ["survey"]`: simulate only those parts of the session.
            if let Some(phases) = spec.params.get("phases").and_then(|v| v.as_array()) {
                let want: Vec<&str> = phases.iter().filter_map(|v| v.as_str()).collect();
                if let Some(bad) = want.iter().find(|w| !["precal", "bench", "survey"].contains(w)) {
                    bail!("stage `{name}`: params.phases: `{bad}` is not one of precal, bench, survey");
                }
                let sc = &mut loaded.scenario;
                if !want.contains(&"precal") {
                    sc.precal = None;
                }
                if !want.contains(&"bench") {
                    sc.bench = None;
                }
                if !want.contains(&"survey") {
                    sc.survey = None;
                }
            }
            let mut src = SimSource::start(Twin::new(loaded)?);
            run_source(&opts, &mut src, &mut out_refs)?
        }
        "replay" => {
            let file = p.path_param(spec, "file").context("params.file must be a file or directory name")?;
            let rate = spec.params.get("rate").and_then(|v| v.as_str()).unwrap_or("full");
            let speed =
                spec.params.get("speed").and_then(|v| v.as_float().or(v.as_integer().map(|i| i as f64))).unwrap_or(1.0);
            let mut src = ReplaySource::open(&file, rate, speed)?;
            run_source(&opts, &mut src, &mut out_refs)?
        }
        "acquire" => {
            let mut src = AcquireSource::open(spec)?;
            run_source(&opts, &mut src, &mut out_refs)?
        }
        "passthrough" => {
            let mut rx = shm.receiver::<RawFrame>(&link_name(spec.inputs[0].get_ref(), name))?;
            run_filter(&opts, &mut PassThrough::<RawFrame>::default(), &mut rx, &mut out_refs)?
        }
        "calibrate" => {
            let instrument = p.path_param(spec, "instrument").context("params.instrument must be a file name")?;
            // Relative to the run directory, beside the recordings.
            let out = run_dir
                .join(spec.params.get("out").and_then(|v| v.as_str()).context("params.out must be a file name")?);
            let inst = magpipe_schemas::instrument::Instrument::load(&instrument)?;
            let mut cal_opts = magpipe::calibrate::CalibrateOptions::default();
            if let Some(v) = spec.params.get("variant").and_then(|v| v.as_str()) {
                cal_opts.pose_variant =
                    Some(magpipe_relative_pose::bench_fit::Variant::from_name(v).with_context(|| {
                        format!("stage `{name}`: params.variant `{v}`: use 3, 6, 9, 12 or 6+sweep")
                    })?);
            }
            if let Some(r) = spec.params.get("reference") {
                match (r.as_str(), r.as_float().or(r.as_integer().map(|i| i as f64))) {
                    (Some("scalar"), _) => {}
                    (_, Some(m)) if m > 0.0 => cal_opts.reference = magpipe::calibrate::ReferenceChoice::Fixed(m),
                    _ => bail!("stage `{name}`: params.reference must be \"scalar\" or a magnitude in nT"),
                }
            }
            let mut sink = CalibrateSink {
                stage: name.to_string(),
                calibrator: Some(magpipe::calibrate::Calibrator::new(inst, cal_opts)?),
                out,
                source: format!("magpipe run {} (stage {name})", pipeline.display()),
            };
            let mut rx = shm.receiver::<RawFrame>(&link_name(spec.inputs[0].get_ref(), name))?;
            run_sink(&opts, &mut sink, &mut rx)?
        }
        "correct" => {
            let instrument = p.path_param(spec, "instrument").context("params.instrument must be a file name")?;
            let level_name = spec.params.get("level").and_then(|v| v.as_str()).unwrap_or("full");
            let level = magpipe_correction::Level::from_name(level_name).with_context(|| {
                format!("stage `{name}`: params.level `{level_name}`: use full, precal or passport")
            })?;
            let inst = magpipe_schemas::instrument::Instrument::load(&instrument)?;
            let correction = if level == magpipe_correction::Level::Passport {
                magpipe_correction::Correction::passport(&inst)?
            } else {
                let calibration = p.path_param(spec, "calibration").with_context(|| {
                    format!("stage `{name}`: params.calibration = \"FILE.toml\" is needed for level {level_name}")
                })?;
                let cal = magpipe_schemas::calibration::Calibration::load(&calibration).with_context(|| {
                    format!("stage `{name}`: run the bench pipeline first to make the calibration file")
                })?;
                magpipe_correction::Correction::new(&cal, &inst, level)?
            };
            tracing::info!(calibration = %correction.calibration_id, ?level, "correction");
            let watch = (level != magpipe_correction::Level::Passport)
                .then(|| p.path_param(spec, "calibration"))
                .flatten()
                .map(|path| CalibrationWatch::new(path, inst.clone(), level));
            let mut filter = CorrectFilter {
                correction,
                watch,
                log_path: run_dir.join(format!("{name}.calibrations.json")),
                applied: Vec::new(),
            };
            let mut outs: Vec<ShmFanOut<CorrectedFrame>> = fan_outs(&p, &shm, &spec.outputs)?;
            let mut refs: Vec<&mut dyn FrameSender<CorrectedFrame>> =
                outs.iter_mut().map(|o| o as &mut dyn FrameSender<CorrectedFrame>).collect();
            let mut rx = shm.receiver::<RawFrame>(&link_name(spec.inputs[0].get_ref(), name))?;
            run_filter(&opts, &mut filter, &mut rx, &mut refs)?
        }
        "locate" => {
            let mut cfg = magpipe_locate::LocateConfig::default();
            if let Some(t) = spec.params.get("threshold_nt_per_m") {
                cfg.threshold_nt_per_m =
                    t.as_float().or(t.as_integer().map(|i| i as f64)).filter(|v| *v > 0.0).with_context(|| {
                        format!("stage `{name}`: params.threshold_nt_per_m must be a positive number")
                    })?;
            }
            let mut outs: Vec<ShmFanOut<TargetFrame>> = fan_outs(&p, &shm, &spec.outputs)?;
            let mut refs: Vec<&mut dyn FrameSender<TargetFrame>> =
                outs.iter_mut().map(|o| o as &mut dyn FrameSender<TargetFrame>).collect();
            let mut rx = shm.receiver::<CorrectedFrame>(&link_name(spec.inputs[0].get_ref(), name))?;
            run_filter(&opts, &mut LocateFilter(magpipe_locate::Locator::new(cfg)), &mut rx, &mut refs)?
        }
        k => bail!("stage kind `{k}` is not built into this magpipe"),
    };
    log_stats(name, &stats);
    Ok(())
}

/// The shared-memory producers of `outputs`, one fan-out per stream.
fn fan_outs<T>(p: &Pipeline, shm: &ShmStreams, outputs: &[toml::Spanned<String>]) -> Result<Vec<ShmFanOut<T>>>
where
    T: std::fmt::Debug + iceoryx2::prelude::ZeroCopySend + Copy + magpipe_pipeline::transport::HasSeq + 'static,
{
    outputs
        .iter()
        .map(|o| {
            shm.fan_out::<T>(o.get_ref(), &p.file.consumer_names(o.get_ref()), p.file.is_lossy(o.get_ref()))
                .map_err(Into::into)
        })
        .collect()
}

/// The recorder process of one stream.
fn record_stream<R>(p: &Pipeline, shm: &ShmStreams, stream: &str, run_id: &str, run_dir: &Path) -> Result<()>
where
    R: magpipe_schemas::Record + std::fmt::Debug + iceoryx2::prelude::ZeroCopySend,
{
    let name = recorder_name(stream);
    let meta =
        FileMeta::new("unknown").with("stream", stream).with("pipeline", &p.file.pipeline.name).with("run_id", run_id);
    let part_time = std::time::Duration::from_secs_f64(p.file.pipeline.part_seconds);
    let mut rec =
        PartRecorder::<R>::new(&name, &run_dir.join(stream), meta, *p.file.pipeline.part_rows.get_ref(), part_time)?;
    let mut rx = shm.receiver::<R>(&link_name(stream, &name))?;
    let opts = RunOptions { resume_after: rec.last_seq, ..RunOptions::new(&name) };
    let stats = run_sink(&opts, &mut rec, &mut rx)?;
    log_stats(&name, &stats);
    Ok(())
}

/// The calibration file of a `correct` stage, watched for a new version.
struct CalibrationWatch {
    path: PathBuf,
    instrument: magpipe_schemas::instrument::Instrument,
    level: magpipe_correction::Level,
    modified: Option<std::time::SystemTime>,
    last_check: std::time::Instant,
}

impl CalibrationWatch {
    /// How often the file's modification time is looked at.
    const EVERY: std::time::Duration = std::time::Duration::from_millis(200);

    fn new(
        path: PathBuf,
        instrument: magpipe_schemas::instrument::Instrument,
        level: magpipe_correction::Level,
    ) -> Self {
        let modified = std::fs::metadata(&path).and_then(|m| m.modified()).ok();
        Self { path, instrument, level, modified, last_check: std::time::Instant::now() }
    }

    /// A new correction when the file changed and the new version is valid;
    /// an invalid one is logged and the current calibration stays.
    fn poll(&mut self) -> Option<magpipe_correction::Correction> {
        if self.last_check.elapsed() < Self::EVERY {
            return None;
        }
        self.last_check = std::time::Instant::now();
        let modified = std::fs::metadata(&self.path).and_then(|m| m.modified()).ok();
        if modified == self.modified {
            return None;
        }
        self.modified = modified;
        let loaded = magpipe_schemas::calibration::Calibration::load(&self.path)
            .map_err(anyhow::Error::from)
            .and_then(|c| Ok(magpipe_correction::Correction::new(&c, &self.instrument, self.level)?));
        match loaded {
            Ok(c) => Some(c),
            Err(e) => {
                tracing::warn!(file = %self.path.display(), "new calibration refused, the current one stays: {e:#}");
                None
            }
        }
    }
}

/// The `correct` kind: every raw frame through the calibration; a new
/// version of the calibration file takes effect at the next batch (a frame
/// boundary; no frame is dropped), and `RUN/STAGE.calibrations.json` says
/// which calibration applied from which `seq`.
struct CorrectFilter {
    correction: magpipe_correction::Correction,
    watch: Option<CalibrationWatch>,
    log_path: PathBuf,
    /// `(first seq, calibration id)`.
    applied: Vec<(u64, String)>,
}

impl CorrectFilter {
    fn record(&mut self, seq: u64) -> Result<(), StageError> {
        self.applied.push((seq, self.correction.calibration_id.clone()));
        tracing::info!(seq, calibration = %self.correction.calibration_id, "calibration applies from this frame");
        let json = serde_json::json!(
            self.applied
                .iter()
                .map(|(s, id)| serde_json::json!({ "from_seq": s, "calibration_id": id }))
                .collect::<Vec<_>>()
        );
        let tmp = self.log_path.with_extension("json.partial");
        std::fs::write(&tmp, format!("{json:#}\n")).and_then(|_| std::fs::rename(&tmp, &self.log_path)).map_err(|e| {
            StageError::Failed { stage: "correct".into(), message: format!("{}: {e}", self.log_path.display()) }
        })
    }
}

impl magpipe_pipeline::stage::Filter for CorrectFilter {
    type In = RawFrame;
    type Out = CorrectedFrame;
    fn process(&mut self, input: &[RawFrame], out: &mut Vec<CorrectedFrame>) -> Result<(), StageError> {
        let Some(first) = input.first() else { return Ok(()) };
        if let Some(next) = self.watch.as_mut().and_then(CalibrationWatch::poll) {
            self.correction = next;
            self.record(first.seq)?;
        } else if self.applied.is_empty() {
            self.record(first.seq)?;
        }
        let start = out.len();
        out.resize(start + input.len(), CorrectedFrame::default());
        self.correction.apply_slice(input, &mut out[start..]);
        Ok(())
    }
}

/// The `locate` kind: a target per pass, emitted when the pass ends.
struct LocateFilter(magpipe_locate::Locator);

impl magpipe_pipeline::stage::Filter for LocateFilter {
    type In = CorrectedFrame;
    type Out = TargetFrame;
    fn process(&mut self, input: &[CorrectedFrame], out: &mut Vec<TargetFrame>) -> Result<(), StageError> {
        out.extend(input.iter().filter_map(|f| self.0.push(f)));
        Ok(())
    }
    fn finish(&mut self, out: &mut Vec<TargetFrame>) -> Result<(), StageError> {
        out.extend(self.0.finish());
        let c = self.0.counts;
        tracing::info!(passes = c.passes, not_located = c.passes_not_located, invalid = c.invalid, "locate");
        Ok(())
    }
}

/// Writes `RUN/manifest.json`: the pipeline, versions, input hashes, row
/// counts per recorded stream, and how each process ended.
pub fn write_manifest(p: &Pipeline, report: &magpipe_pipeline::launcher::RunReport) -> Result<PathBuf> {
    let mut streams = serde_json::Map::new();
    for r in &p.file.pipeline.record {
        let parts = magpipe_pipeline::recorder::existing_parts(&report.run_dir.join(r.get_ref()));
        let mut rows = 0;
        for part in &parts {
            rows += magpipe_schemas::io::parquet::row_count(part)?;
        }
        streams.insert(
            r.get_ref().clone(),
            serde_json::json!({ "rows": rows, "parts": parts.len(), "schema": p.streams[r.get_ref()].1 }),
        );
    }
    let mut inputs = serde_json::Map::new();
    inputs.insert("pipeline".into(), magpipe_schemas::provenance::sha256_file(&p.path)?.into());
    for s in &p.file.stages {
        if let Some(path) = p.path_param(s, "scenario") {
            inputs.insert(
                format!("{}.scenario", s.name.get_ref()),
                magpipe_schemas::provenance::sha256_file(&path)?.into(),
            );
        }
    }
    // Which calibration applied to which seq range, per `correct` stage.
    let mut calibrations = serde_json::Map::new();
    for st in p.file.stages.iter().filter(|s| s.kind.get_ref() == "correct") {
        let log = report.run_dir.join(format!("{}.calibrations.json", st.name.get_ref()));
        if let Ok(text) = std::fs::read_to_string(&log)
            && let Ok(v) = serde_json::from_str::<serde_json::Value>(&text)
        {
            calibrations.insert(st.name.get_ref().clone(), v);
        }
    }
    let manifest = serde_json::json!({
        "calibrations": calibrations,
        "pipeline": p.file.pipeline.name,
        "pipeline_file": p.path.display().to_string(),
        "software_version": magpipe_schemas::columns::SOFTWARE_VERSION,
        "run_id": report.run_id,
        "created_utc": magpipe_schemas::provenance::utc_now_rfc3339(),
        "elapsed_s": report.elapsed.as_secs_f64(),
        "inputs_sha256": inputs,
        "streams": streams,
        "processes": report.exits.iter().map(|(n, s)| serde_json::json!({ "name": n, "exit": s })).collect::<Vec<_>>(),
    });
    let path = report.run_dir.join("manifest.json");
    std::fs::write(&path, serde_json::to_string_pretty(&manifest)?).with_context(|| path.display().to_string())?;
    Ok(path)
}
