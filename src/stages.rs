//! The built-in stage kinds and the entry point of a stage process
//! (`magpipe stage`, started by `magpipe run`).

use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use magpipe_pipeline::config::{KindSpec, Pipeline, recorder_name};
use magpipe_pipeline::recorder::PartRecorder;
use magpipe_pipeline::stage::{
    PassThrough, RunOptions, Source, StageError, StageStats, run_filter, run_sink, run_source,
};
use magpipe_pipeline::status::StageStatus;
use magpipe_pipeline::transport::FrameSender;
use magpipe_pipeline::transport::shm::{Resume, ShmSender, ShmStreams, link_name};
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
        name: "test-signal",
        input_type: None,
        output_types: &["raw_frame"],
        min_inputs: 0,
        max_inputs: 0,
        min_outputs: 1,
        required_params: &["frames"],
        description: "synthetic raw frames for load and fault tests, at full speed or paced: frame `seq` holds values that are a known function of `seq` ([`magpipe::test_signal`]); params: frames = N, optional rate_hz (default: full speed)",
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
    fn interrupted(&mut self) -> Result<(), StageError> {
        tracing::warn!(stage = %self.stage, "the stream stopped before its end: no calibration is written from part of a session");
        self.calibrator = None;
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

/// Frames whose every value is a known function of `seq`, as fast as the
/// consumers take them or at `rate_hz`.
struct TestSignalSource {
    next: u64,
    frames: u64,
    paced: Option<(std::time::Instant, f64)>,
}

impl Source for TestSignalSource {
    type Out = RawFrame;
    fn next_batch(&mut self, out: &mut Vec<RawFrame>) -> Result<bool, StageError> {
        let batch = match self.paced {
            None => 4096,
            Some((start, rate_hz)) => {
                let due = (start.elapsed().as_secs_f64() * rate_hz) as u64;
                if due <= self.next {
                    std::thread::sleep(std::time::Duration::from_secs_f64(1.0 / rate_hz));
                }
                due.saturating_sub(self.next).clamp(1, 4096)
            }
        };
        let end = (self.next + batch).min(self.frames);
        out.extend((self.next..end).map(magpipe::test_signal::frame));
        self.next = end;
        Ok(self.next < self.frames)
    }
}

/// A recorded stream replayed at full speed or at the recorded rate (`t_s`),
/// read a record batch at a time: memory does not grow with the file.
struct ReplaySource {
    /// Files still to read (one file, or a stream directory's parts).
    files: std::collections::VecDeque<PathBuf>,
    reader: Option<magpipe_schemas::io::parquet::ParquetFrames<RawFrame>>,
    /// Frames read and not yet sent.
    buf: Vec<RawFrame>,
    pos: usize,
    /// Start of a paced replay, its speed relative to the recording, and
    /// the recording's first `t_s`.
    paced: Option<(std::time::Instant, f64)>,
    first_t_s: Option<f64>,
    total: u64,
    sent: u64,
    /// Last progress line, when stdout is a terminal.
    progress: Option<std::time::Instant>,
}

impl ReplaySource {
    fn open(path: &Path, rate: &str, speed: f64) -> Result<Self> {
        let files: std::collections::VecDeque<PathBuf> = if path.is_dir() {
            let parts = magpipe_pipeline::recorder::existing_parts(path);
            if parts.is_empty() {
                bail!("{}: no part-*.parquet files to replay", path.display());
            }
            parts.into()
        } else {
            [path.to_path_buf()].into()
        };
        let paced = match rate {
            "full" => None,
            "recorded" if speed > 0.0 && speed.is_finite() && speed <= 1e6 => Some((std::time::Instant::now(), speed)),
            "recorded" => bail!("params.speed = {speed}: must be a factor in (0, 1e6]"),
            other => bail!("params.rate = \"{other}\": use \"full\" or \"recorded\""),
        };
        let mut total = 0;
        let mut buf = Vec::new();
        for f in &files {
            match f.extension().and_then(|e| e.to_str()) {
                // CSV has no footer to count from: a CSV replay is read whole.
                Some("csv") => {
                    buf = magpipe_schemas::io::csv::read_csv::<RawFrame>(f)?;
                    total += buf.len() as u64;
                }
                _ => total += magpipe_schemas::io::parquet::ParquetFrames::<RawFrame>::open(f)?.total_rows,
            }
        }
        let files = if buf.is_empty() { files } else { Default::default() };
        use std::io::IsTerminal;
        let progress = std::io::stdout().is_terminal().then(std::time::Instant::now);
        Ok(Self { files, reader: None, buf, pos: 0, paced, first_t_s: None, total, sent: 0, progress })
    }

    /// Refills `buf` from the files; `false` when they are exhausted.
    fn refill(&mut self) -> Result<bool, StageError> {
        let failed =
            |e: magpipe_schemas::SchemaError| StageError::Failed { stage: "replay".into(), message: e.to_string() };
        self.buf.clear();
        self.pos = 0;
        loop {
            if let Some(r) = self.reader.as_mut() {
                if r.next_chunk(&mut self.buf).map_err(failed)? {
                    return Ok(true);
                }
                self.reader = None;
            }
            let Some(next) = self.files.pop_front() else { return Ok(false) };
            self.reader = Some(magpipe_schemas::io::parquet::ParquetFrames::open(&next).map_err(failed)?);
        }
    }

    fn show_progress(&mut self) {
        let Some(last) = self.progress.as_mut() else { return };
        let done = self.sent == self.total;
        if last.elapsed() > std::time::Duration::from_millis(250) || done {
            *last = std::time::Instant::now();
            let pct = 100.0 * self.sent as f64 / self.total.max(1) as f64;
            let bar = "#".repeat((pct / 5.0) as usize);
            print!("\rreplay [{bar:<20}] {}/{} frames ({pct:.0} %)", self.sent, self.total);
            if done {
                println!();
            }
            use std::io::Write;
            let _ = std::io::stdout().flush();
        }
    }
}

impl Source for ReplaySource {
    type Out = RawFrame;
    fn next_batch(&mut self, out: &mut Vec<RawFrame>) -> Result<bool, StageError> {
        if self.pos == self.buf.len() && !self.refill()? {
            return Ok(false);
        }
        let end = (self.pos + 256).min(self.buf.len());
        let batch = &self.buf[self.pos..end];
        let first = *self.first_t_s.get_or_insert(batch[0].t_s);
        if let (Some((start, speed)), Some(last)) = (self.paced, batch.last()) {
            // Hold each batch until the recording's clock reaches its last frame.
            let due = std::time::Duration::from_secs_f64(((last.t_s - first) / speed).clamp(0.0, 1e9));
            if let Some(wait) = due.checked_sub(start.elapsed()) {
                std::thread::sleep(wait);
            }
        }
        out.extend_from_slice(batch);
        self.sent += batch.len() as u64;
        self.pos = end;
        self.show_progress();
        Ok(true)
    }
}

/// Longest line `acquire` accepts by default; longer ones are counted and skipped.
const MAX_LINE_BYTES: usize = 64 * 1024;

/// A live instrument: CSV lines in the raw-frame column order over TCP, UDP
/// or a serial device. A header line is accepted. A line that is not UTF-8,
/// does not parse, or is longer than `max_line_bytes` is counted and logged,
/// never dropped in silence; a value that is not finite becomes a flagged
/// missing sample. The stream's `seq` counts the frames received (0, 1, …);
/// the instrument's own counter is checked: what it skipped is counted as
/// frames lost before magpipe, a counter that starts again is counted as a
/// reset.
struct AcquireSource {
    input: std::io::BufReader<Box<dyn std::io::Read + Send>>,
    what: String,
    /// Bytes of the line being read, across read timeouts.
    line: Vec<u8>,
    /// The current line is over the limit: skip to its end.
    skipping: bool,
    max_line_bytes: usize,
    line_no: u64,
    next_seq: u64,
    instrument_last: Option<u64>,
    counts: AcquireCounts,
    /// A UDP stream ends when nothing arrives for this long.
    idle_timeout: Option<std::time::Duration>,
    last_data: std::time::Instant,
    /// Lines logged one by one before the rest are only counted.
    logged: u64,
}

#[derive(Debug, Default, Clone, Copy)]
struct AcquireCounts {
    malformed: u64,
    not_utf8: u64,
    overlong: u64,
    nonfinite_values: u64,
    instrument_missing: u64,
    instrument_resets: u64,
}

/// Problem lines logged one by one; the rest are counted in the report.
const LINES_LOGGED: u64 = 20;

impl AcquireSource {
    fn open(spec: &magpipe_pipeline::config::StageSpec) -> Result<Self> {
        let param = |k: &str| spec.params.get(k).and_then(|v| v.as_str()).map(String::from);
        let number = |k: &str| spec.params.get(k).and_then(|v| v.as_float().or(v.as_integer().map(|i| i as f64)));
        let poll = Some(std::time::Duration::from_millis(200));
        let max_line_bytes = match number("max_line_bytes") {
            None => MAX_LINE_BYTES,
            Some(n) if (64.0..=16.0 * 1024.0 * 1024.0).contains(&n) => n as usize,
            Some(n) => {
                bail!("stage `{}`: params.max_line_bytes = {n} must be 64..=16777216 bytes", spec.name.get_ref())
            }
        };
        let mut idle_timeout = None;
        let (input, what): (Box<dyn std::io::Read + Send>, String) = if let Some(addr) = param("listen") {
            let listener = std::net::TcpListener::bind(&addr).with_context(|| format!("listen on {addr}"))?;
            listener.set_nonblocking(true)?;
            tracing::info!(%addr, "waiting for the instrument to connect");
            // Polled, so that SIGTERM ends a stage still waiting for its instrument.
            let sock = loop {
                match listener.accept() {
                    Ok((sock, _)) => break Some(sock),
                    Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => {
                        if magpipe_pipeline::shutdown::requested() {
                            break None;
                        }
                        std::thread::sleep(std::time::Duration::from_millis(20));
                    }
                    Err(e) => return Err(e).with_context(|| format!("accept on {addr}")),
                }
            };
            match sock {
                Some(sock) => {
                    sock.set_nonblocking(false)?;
                    sock.set_read_timeout(poll)?;
                    let peer = sock.peer_addr().map(|a| a.to_string()).unwrap_or_default();
                    (Box::new(sock), format!("tcp {peer}"))
                }
                None => {
                    tracing::warn!(%addr, "stopped before the instrument connected");
                    (Box::new(std::io::empty()), format!("tcp {addr}"))
                }
            }
        } else if let Some(addr) = param("connect") {
            let sock = std::net::TcpStream::connect(&addr).with_context(|| format!("connect to {addr}"))?;
            sock.set_read_timeout(poll)?;
            (Box::new(sock), format!("tcp {addr}"))
        } else if let Some(addr) = param("udp") {
            let socket = std::net::UdpSocket::bind(&addr).with_context(|| format!("bind udp {addr}"))?;
            socket.set_read_timeout(poll)?;
            grow_receive_buffer(&socket);
            idle_timeout = Some(std::time::Duration::from_secs_f64(match number("idle_timeout_s") {
                None => 10.0,
                Some(s) if (0.1..=86_400.0).contains(&s) => s,
                Some(s) => bail!("stage `{}`: params.idle_timeout_s = {s} must be 0.1..=86400 s", spec.name.get_ref()),
            }));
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
            line: Vec::new(),
            skipping: false,
            max_line_bytes,
            line_no: 0,
            next_seq: 0,
            instrument_last: None,
            counts: AcquireCounts::default(),
            idle_timeout,
            last_data: std::time::Instant::now(),
            logged: 0,
        })
    }

    /// Reads up to the end of a line into `self.line`, at most
    /// `max_line_bytes` kept. `Ok(None)`: no complete line yet (timeout).
    fn read_line(&mut self) -> std::io::Result<Option<LineEnd>> {
        loop {
            let available = match std::io::BufRead::fill_buf(&mut self.input) {
                Ok(b) => b,
                Err(e) if matches!(e.kind(), std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut) => {
                    return Ok(None);
                }
                Err(e) if e.kind() == std::io::ErrorKind::Interrupted => return Ok(None),
                Err(e) => return Err(e),
            };
            if available.is_empty() {
                return Ok(Some(LineEnd::Eof));
            }
            let (chunk, found) = match available.iter().position(|&b| b == b'\n') {
                Some(i) => (&available[..i], Some(i + 1)),
                None => (available, None),
            };
            if !self.skipping {
                let room = self.max_line_bytes.saturating_sub(self.line.len());
                if chunk.len() > room {
                    self.skipping = true;
                    self.line.clear();
                } else {
                    self.line.extend_from_slice(chunk);
                }
            }
            let used = found.unwrap_or(available.len());
            std::io::BufRead::consume(&mut self.input, used);
            if found.is_some() {
                return Ok(Some(if std::mem::take(&mut self.skipping) { LineEnd::TooLong } else { LineEnd::Line }));
            }
        }
    }

    fn log_line(&mut self, what: &str, content: &str) {
        if self.logged < LINES_LOGGED {
            self.logged += 1;
            let content: String = content.chars().take(200).collect();
            tracing::warn!(source = %self.what, line = self.line_no, %content, "{what}");
        }
    }

    /// A parsed frame with the stream's `seq`; the instrument's counter checked.
    fn accept(&mut self, mut f: RawFrame) -> RawFrame {
        let counter = f.seq;
        match self.instrument_last {
            Some(last) if counter <= last => {
                self.counts.instrument_resets += 1;
                self.log_line(
                    "the instrument's counter went back (a reset); the stream's seq goes on",
                    &counter.to_string(),
                );
            }
            Some(last) if counter > last + 1 => self.counts.instrument_missing += counter - last - 1,
            _ => {}
        }
        self.instrument_last = Some(counter);
        // A value that is not finite is a missing sample, flagged.
        for k in 0..magpipe_schemas::frame::N_SENSORS {
            if f.b_nt[k].iter().any(|v| v.is_infinite()) {
                self.counts.nonfinite_values += 1;
                f.b_nt[k] = [f64::NAN; 3];
                f.flags |= magpipe_schemas::frame::flags::dropout(k);
            }
        }
        if f.scalar_nt.is_infinite() {
            self.counts.nonfinite_values += 1;
            f.scalar_nt = f64::NAN;
            f.flags |= magpipe_schemas::frame::flags::SCALAR_DROPOUT;
        }
        if f.azimuth_deg.is_infinite() {
            self.counts.nonfinite_values += 1;
            f.azimuth_deg = f64::NAN;
        }
        f.seq = self.next_seq;
        self.next_seq += 1;
        f
    }
}

enum LineEnd {
    Line,
    TooLong,
    Eof,
}

/// A larger socket buffer rides out bursts (the kernel drops what does not fit).
fn grow_receive_buffer(socket: &std::net::UdpSocket) {
    use std::os::fd::AsRawFd;
    let bytes: libc::c_int = 16 << 20;
    for opt in [libc::SO_RCVBUFFORCE, libc::SO_RCVBUF] {
        // SAFETY: setsockopt(2) on our own socket with a pointer to a live c_int.
        let r = unsafe {
            libc::setsockopt(
                socket.as_raw_fd(),
                libc::SOL_SOCKET,
                opt,
                (&bytes as *const libc::c_int).cast(),
                std::mem::size_of::<libc::c_int>() as libc::socklen_t,
            )
        };
        if r == 0 {
            return;
        }
    }
}

impl Source for AcquireSource {
    type Out = RawFrame;
    fn next_batch(&mut self, out: &mut Vec<RawFrame>) -> Result<bool, StageError> {
        let header = magpipe_schemas::io::csv::header_line::<RawFrame>();
        loop {
            if magpipe_pipeline::shutdown::requested() {
                return Ok(false);
            }
            let end = match self.read_line() {
                Ok(Some(end)) => end,
                Ok(None) => {
                    if let Some(t) = self.idle_timeout
                        && self.line_no > 0
                        && self.last_data.elapsed() > t
                    {
                        tracing::warn!(source = %self.what, idle_s = t.as_secs_f64(), "nothing received for the idle timeout: ending the stream (was END lost?)");
                        return Ok(false);
                    }
                    return Ok(true);
                }
                Err(e) => {
                    return Err(StageError::Failed { stage: "acquire".into(), message: format!("{}: {e}", self.what) });
                }
            };
            self.last_data = std::time::Instant::now();
            match end {
                LineEnd::Eof if self.line.is_empty() => return Ok(false),
                LineEnd::Eof | LineEnd::Line => {}
                LineEnd::TooLong => {
                    self.line_no += 1;
                    self.counts.overlong += 1;
                    let limit = self.max_line_bytes;
                    self.log_line("line longer than max_line_bytes skipped", &format!("(over {limit} bytes)"));
                    continue;
                }
            }
            self.line_no += 1;
            let bytes = std::mem::take(&mut self.line);
            match std::str::from_utf8(&bytes) {
                Err(_) => {
                    self.counts.not_utf8 += 1;
                    self.counts.malformed += 1;
                    self.log_line("malformed line skipped (not UTF-8)", &String::from_utf8_lossy(&bytes));
                }
                Ok(text) => {
                    let text = text.trim();
                    if !text.is_empty() && text != header {
                        match magpipe_schemas::io::csv::parse_line::<RawFrame>(text) {
                            Ok(f) if f.t_s.is_finite() && f.moment_am2.is_finite() => {
                                let f = self.accept(f);
                                out.push(f);
                            }
                            Ok(_) => {
                                self.counts.malformed += 1;
                                let text = text.to_string();
                                self.log_line("malformed line skipped (t_s or moment_am2 not finite)", &text);
                            }
                            Err(why) => {
                                self.counts.malformed += 1;
                                let text = format!("{text} ({why})");
                                self.log_line("malformed line skipped", &text);
                            }
                        }
                    }
                }
            }
            if matches!(end, LineEnd::Eof) {
                return Ok(false);
            }
            // Hand over what has arrived rather than wait for a full batch.
            if out.len() >= 256 || (!out.is_empty() && self.input.buffer().is_empty()) {
                return Ok(true);
            }
        }
    }

    fn counters(&self) -> Vec<(&'static str, u64)> {
        let c = self.counts;
        if c.malformed + c.overlong + c.nonfinite_values + c.instrument_missing + c.instrument_resets > 0 {
            tracing::warn!(source = %self.what, lines = self.line_no, malformed = c.malformed, not_utf8 = c.not_utf8, overlong = c.overlong, nonfinite_values = c.nonfinite_values, instrument_missing = c.instrument_missing, instrument_resets = c.instrument_resets, "input ended; these were counted");
        }
        vec![
            ("lines", self.line_no),
            ("malformed_lines", c.malformed),
            ("not_utf8_lines", c.not_utf8),
            ("overlong_lines", c.overlong),
            ("nonfinite_values", c.nonfinite_values),
            (magpipe_pipeline::manifest::LOST_AT_SOURCE, c.instrument_missing),
            ("instrument_resets", c.instrument_resets),
        ]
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
            self.pos = 0;
            match self.socket.recv(&mut self.buf) {
                Ok(n) => self.buf.truncate(n),
                Err(e) => {
                    // Nothing arrived (a read timeout): no bytes are pending.
                    self.buf.clear();
                    return Err(e);
                }
            }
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
    tracing::debug!(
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

/// One stage process: runs the stage and leaves its report for the
/// launcher ([`magpipe_pipeline::status`]), whatever the outcome.
pub fn stage_main(
    pipeline: &Path,
    stage: Option<&str>,
    record: Option<&str>,
    run_id: &str,
    run_dir: &Path,
) -> Result<()> {
    magpipe_pipeline::shutdown::install();
    let name = match (stage, record) {
        (Some(s), _) => s.to_string(),
        (None, Some(r)) => recorder_name(r),
        (None, None) => bail!("give --stage NAME or --record STREAM"),
    };
    let result = run_stage(pipeline, stage, record, run_id, run_dir);
    let status = match &result {
        Ok(r) => StageStatus::from_stats(&name, &r.stats, r.has_input, r.input_lossy),
        Err(e) => StageStatus::failed(&name, &format_args!("{e:#}")),
    };
    if let Err(e) = status.write(run_dir) {
        tracing::error!(stage = %name, "cannot write the stage report: {e}");
    }
    log_stats(&name, &result?.stats);
    Ok(())
}

/// What a stage process did.
struct Ran {
    stats: StageStats,
    has_input: bool,
    input_lossy: bool,
}

fn run_stage(pipeline: &Path, stage: Option<&str>, record: Option<&str>, run_id: &str, run_dir: &Path) -> Result<Ran> {
    let p = Pipeline::load(pipeline, KINDS)?;
    let shm = ShmStreams::for_stage(p.file.shm_options(run_id))?;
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
    let mut outs: Vec<ShmSender<RawFrame>> = if raw_out { fan_outs(&p, &shm, &spec.outputs)? } else { Vec::new() };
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
        "test-signal" => {
            let frames = spec
                .params
                .get("frames")
                .and_then(|v| v.as_integer())
                .filter(|n| *n >= 0)
                .with_context(|| format!("stage `{name}`: params.frames must be a whole number of frames"))?
                as u64;
            let paced = spec
                .params
                .get("rate_hz")
                .and_then(|v| v.as_float().or(v.as_integer().map(|i| i as f64)))
                .map(|r| (std::time::Instant::now(), r));
            run_source(&opts, &mut TestSignalSource { next: 0, frames, paced }, &mut out_refs)?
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
            if magpipe_pipeline::status::restart_number() > 0 {
                // Its frames since the crash are gone, and a new count would
                // reuse the numbers of frames already delivered.
                bail!("stage `{name}`: a live source cannot continue its stream after a crash; start a new run");
            }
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
            // It accumulates over the whole stream: a restart needs all of it.
            let mut rx = shm.receiver_resuming::<RawFrame>(
                &link_name(spec.inputs[0].get_ref(), name),
                Resume::FromStreamStart,
                opts.input_lossy,
            )?;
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
            let mut outs: Vec<ShmSender<CorrectedFrame>> = fan_outs(&p, &shm, &spec.outputs)?;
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
            let mut outs: Vec<ShmSender<TargetFrame>> = fan_outs(&p, &shm, &spec.outputs)?;
            let mut refs: Vec<&mut dyn FrameSender<TargetFrame>> =
                outs.iter_mut().map(|o| o as &mut dyn FrameSender<TargetFrame>).collect();
            let mut rx = shm.receiver::<CorrectedFrame>(&link_name(spec.inputs[0].get_ref(), name))?;
            run_filter(&opts, &mut LocateFilter(magpipe_locate::Locator::new(cfg)), &mut rx, &mut refs)?
        }
        k => bail!("stage kind `{k}` is not built into this magpipe"),
    };
    Ok(Ran { stats, has_input: !spec.inputs.is_empty(), input_lossy: opts.input_lossy })
}

/// The shared-memory producers of `outputs`, one fan-out per stream.
fn fan_outs<T>(p: &Pipeline, shm: &ShmStreams, outputs: &[toml::Spanned<String>]) -> Result<Vec<ShmSender<T>>>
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

/// The recorder process of one stream: a restart continues after its last
/// complete part and needs exactly what follows.
fn record_stream<R>(p: &Pipeline, shm: &ShmStreams, stream: &str, run_id: &str, run_dir: &Path) -> Result<Ran>
where
    R: magpipe_schemas::Record + std::fmt::Debug + iceoryx2::prelude::ZeroCopySend,
{
    let name = recorder_name(stream);
    let meta =
        FileMeta::new("unknown").with("stream", stream).with("pipeline", &p.file.pipeline.name).with("run_id", run_id);
    let part_time = std::time::Duration::from_secs_f64(*p.file.pipeline.part_seconds.get_ref());
    let resuming = magpipe_pipeline::status::restart_number() > 0;
    let mut rec = PartRecorder::<R>::new(
        &name,
        &run_dir.join(stream),
        meta,
        *p.file.pipeline.part_rows.get_ref(),
        part_time,
        resuming,
    )?;
    let lossy = p.file.is_lossy(stream);
    let mut rx = shm.receiver_resuming::<R>(&link_name(stream, &name), rec.resume(), lossy)?;
    let opts = RunOptions { input_lossy: lossy, ..RunOptions::new(&name) };
    let stats = run_sink(&opts, &mut rec, &mut rx)?;
    Ok(Ran { stats, has_input: true, input_lossy: lossy })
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

/// Checks the numeric and named parameters of every built-in stage before
/// anything starts: finite, in range, in the stated unit.
pub fn check_params(p: &Pipeline) -> Result<()> {
    for s in &p.file.stages {
        let name = s.name.get_ref();
        let bad = |key: &str, v: &toml::Value, want: &str| {
            anyhow::anyhow!("{}: stage `{name}`: params.{key} = {v} {want}", p.path.display())
        };
        let number = |key: &str, lo: f64, hi: f64, want: &str| -> Result<()> {
            let Some(v) = s.params.get(key) else { return Ok(()) };
            match v.as_float().or(v.as_integer().map(|i| i as f64)) {
                Some(x) if x.is_finite() && x >= lo && x <= hi => Ok(()),
                _ => Err(bad(key, v, want)),
            }
        };
        let one_of = |key: &str, allowed: &[&str]| -> Result<()> {
            let Some(v) = s.params.get(key) else { return Ok(()) };
            match v.as_str() {
                Some(x) if allowed.contains(&x) => Ok(()),
                _ => Err(bad(key, v, &format!("must be one of {}", allowed.join(", ")))),
            }
        };
        match s.kind.get_ref().as_str() {
            "simulate" => number("seed", 0.0, 9.0e15, "must be a whole number ≥ 0")?,
            "test-signal" => {
                number("frames", 0.0, 9.0e15, "must be a whole number of frames")?;
                number("rate_hz", 1e-3, 1e7, "must be a frame rate in Hz, 1e-3..=1e7")?;
            }
            "replay" => {
                one_of("rate", &["full", "recorded"])?;
                number("speed", 1e-6, 1e6, "must be a factor on the recorded rate in [1e-6, 1e6]")?;
            }
            "acquire" => {
                let given =
                    ["listen", "connect", "udp", "device"].iter().filter(|k| s.params.contains_key(**k)).count();
                if given != 1 {
                    bail!(
                        "{}: stage `{name}`: give exactly one of params.listen, connect, udp or device",
                        p.path.display()
                    );
                }
                number("max_line_bytes", 64.0, 16.0 * 1024.0 * 1024.0, "must be 64..=16777216 bytes")?;
                number("idle_timeout_s", 0.1, 86_400.0, "must be 0.1..=86400 s")?;
            }
            "locate" => {
                number("threshold_nt_per_m", 1e-6, 1e6, "must be a positive NSS threshold in nT/m, at most 1e6")?
            }
            "calibrate" => {
                if let Some(v) = s.params.get("reference")
                    && v.as_str() != Some("scalar")
                {
                    number("reference", 1.0, 1e7, "must be \"scalar\" or a field magnitude in nT (1..=1e7)")?;
                }
                one_of("variant", &["3", "6", "9", "12", "6+sweep"])?;
            }
            "correct" => one_of("level", &["full", "precal", "passport"])?,
            _ => {}
        }
    }
    Ok(())
}
