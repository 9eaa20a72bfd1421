//! The `acquire` kind: a live instrument sending CSV lines in the
//! raw-frame column order, over TCP, UDP or a serial device; and
//! `acquire-nav`, the same for a live GNSS/INS sending navigation rows.

use std::path::PathBuf;

use magpipe_pipeline::kind::{Kind, ParamContext, ParamProblem, Params, Ports, StageContext};
use magpipe_pipeline::stage::{Source, StageError, StageStats};
use magpipe_schemas::{FrameType, NavFrame, RawFrame, Record};
use serde::Deserialize;

pub static KIND: Kind<AcquireParams> = Kind::new(
    "acquire",
    "a live instrument: CSV lines in the raw-frame column order (no header needed) from one of `listen`, `connect`, `udp`, `device`; malformed, non-UTF-8 and overlong lines are counted (the first 20 logged), non-finite values become flagged dropouts; the stream's `seq` counts frames received, the instrument's own counter is checked for skipped frames and resets",
    Ports::source(&[FrameType::Raw]),
    run::<RawFrame>,
);

pub static NAV: Kind<AcquireParams> = Kind::new(
    "acquire-nav",
    "a live GNSS/INS: CSV lines in the `nav_frame` column order over TCP, UDP or a serial device, checked as `acquire` checks an instrument (its own `seq` counter: skipped rows counted as lost at the source)",
    Ports::source(&[FrameType::Nav]),
    run::<NavFrame>,
);

/// What a live source reads, one CSV line a frame.
pub trait Acquired: Record + magpipe_pipeline::frames::Frame {
    /// Why a parsed line is no frame (a time that is not finite, …).
    fn unusable(&self) -> Option<&'static str>;
    /// Values that are not finite become missing (NaN, flagged where the
    /// frame has flags); returns how many there were.
    fn clean(&mut self) -> u64;
    fn set_seq(&mut self, seq: u64);
}

impl Acquired for RawFrame {
    fn unusable(&self) -> Option<&'static str> {
        (!(self.t_s.is_finite() && self.moment_am2.is_finite())).then_some("t_s or moment_am2 not finite")
    }
    fn clean(&mut self) -> u64 {
        let mut n = 0;
        for k in 0..magpipe_schemas::frame::N_SENSORS {
            if self.b_nt[k].iter().any(|v| v.is_infinite()) {
                n += 1;
                self.b_nt[k] = [f64::NAN; 3];
                self.flags |= magpipe_schemas::frame::flags::dropout(k);
            }
        }
        if self.scalar_nt.is_infinite() {
            n += 1;
            self.scalar_nt = f64::NAN;
            self.flags |= magpipe_schemas::frame::flags::SCALAR_DROPOUT;
        }
        if self.azimuth_deg.is_infinite() {
            n += 1;
            self.azimuth_deg = f64::NAN;
        }
        n
    }
    fn set_seq(&mut self, seq: u64) {
        self.seq = seq;
    }
}

impl Acquired for NavFrame {
    fn unusable(&self) -> Option<&'static str> {
        (!self.t_s.is_finite()).then_some("t_s not finite")
    }
    fn clean(&mut self) -> u64 {
        let mut n = 0;
        for v in self
            .geodetic
            .iter_mut()
            .chain(&mut self.enu_m)
            .chain(&mut self.attitude_deg)
            .chain(&mut self.quaternion)
            .chain(&mut self.velocity_ned_m_s)
        {
            if v.is_infinite() {
                n += 1;
                *v = f64::NAN;
            }
        }
        n
    }
    fn set_seq(&mut self, seq: u64) {
        self.seq = seq;
    }
}

#[derive(Debug, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct AcquireParams {
    /// `HOST:PORT` to listen on as a TCP server, for one connection.
    pub listen: Option<String>,
    /// `HOST:PORT` to connect to as a TCP client.
    pub connect: Option<String>,
    /// `HOST:PORT` to receive datagrams of whole lines on; a datagram `END`,
    /// or `idle_timeout_s` without any, ends the stream.
    pub udp: Option<String>,
    /// A serial device (or any file) to read, set up beforehand with `stty`.
    pub device: Option<PathBuf>,
    /// Longer lines are counted and skipped, bytes (default 65536).
    pub max_line_bytes: Option<u64>,
    /// UDP only: the stream ends when nothing arrives for this long, s
    /// (default 10).
    pub idle_timeout_s: Option<f64>,
}

impl Params for AcquireParams {
    fn check(&self, ctx: &ParamContext<'_>) -> Result<(), ParamProblem> {
        let given = [self.listen.is_some(), self.connect.is_some(), self.udp.is_some(), self.device.is_some()];
        if given.iter().filter(|g| **g).count() != 1 {
            return Err(ParamProblem::new("listen", "give exactly one of listen, connect, udp or device"));
        }
        if let Some(d) = &self.device {
            ctx.existing("device", d)?;
        }
        ctx.within_opt("max_line_bytes", self.max_line_bytes.map(|n| n as f64), 64.0, 16.0 * 1024.0 * 1024.0, "bytes")?;
        ctx.within_opt("idle_timeout_s", self.idle_timeout_s, 0.1, 86_400.0, "s")
    }
}

fn run<T: Acquired>(ctx: &StageContext<'_>, mut p: AcquireParams) -> Result<StageStats, StageError> {
    p.device = p.device.map(|d| ctx.path(&d));
    if magpipe_pipeline::env::restart_number() > 0 {
        // Its frames since the crash are gone, and a new count would reuse
        // the numbers of frames already delivered.
        return Err(ctx.failed("a live source cannot continue its stream after a crash; start a new run"));
    }
    let mut src = AcquireSource::<T>::open(&p).map_err(|e| ctx.failed(e))?;
    ctx.run_source(&mut src)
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
struct AcquireSource<T> {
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
    frame: std::marker::PhantomData<T>,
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

impl<T: Acquired> AcquireSource<T> {
    /// Opens the instrument's connection; the error says what failed where.
    fn open(p: &AcquireParams) -> Result<Self, String> {
        let ctx = |what: String| move |e: std::io::Error| format!("{what}: {e}");
        let poll = Some(std::time::Duration::from_millis(200));
        let max_line_bytes = p.max_line_bytes.map_or(MAX_LINE_BYTES, |n| n as usize);
        let mut idle_timeout = None;
        let (input, what): (Box<dyn std::io::Read + Send>, String) = if let Some(addr) = &p.listen {
            let listener = std::net::TcpListener::bind(addr).map_err(ctx(format!("listen on {addr}")))?;
            listener.set_nonblocking(true).map_err(ctx(format!("listen on {addr}")))?;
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
                    Err(e) => return Err(format!("accept on {addr}: {e}")),
                }
            };
            match sock {
                Some(sock) => {
                    sock.set_nonblocking(false).map_err(ctx(format!("tcp {addr}")))?;
                    sock.set_read_timeout(poll).map_err(ctx(format!("tcp {addr}")))?;
                    let peer = sock.peer_addr().map(|a| a.to_string()).unwrap_or_default();
                    (Box::new(sock), format!("tcp {peer}"))
                }
                None => {
                    tracing::warn!(%addr, "stopped before the instrument connected");
                    (Box::new(std::io::empty()), format!("tcp {addr}"))
                }
            }
        } else if let Some(addr) = &p.connect {
            let sock = std::net::TcpStream::connect(addr).map_err(ctx(format!("connect to {addr}")))?;
            sock.set_read_timeout(poll).map_err(ctx(format!("tcp {addr}")))?;
            (Box::new(sock), format!("tcp {addr}"))
        } else if let Some(addr) = &p.udp {
            let socket = std::net::UdpSocket::bind(addr).map_err(ctx(format!("bind udp {addr}")))?;
            socket.set_read_timeout(poll).map_err(ctx(format!("udp {addr}")))?;
            grow_receive_buffer(&socket);
            idle_timeout = Some(std::time::Duration::from_secs_f64(p.idle_timeout_s.unwrap_or(10.0)));
            (Box::new(UdpLines { socket, buf: Vec::new(), pos: 0, ended: false }), format!("udp {addr}"))
        } else if let Some(dev) = &p.device {
            let f = std::fs::File::open(dev).map_err(ctx(format!("open {}", dev.display())))?;
            (Box::new(f), dev.display().to_string())
        } else {
            return Err("give params.listen, params.connect, params.udp or params.device".into());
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
            frame: std::marker::PhantomData,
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
    fn accept(&mut self, mut f: T) -> T {
        let counter = magpipe_pipeline::transport::HasSeq::seq(&f);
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
        self.counts.nonfinite_values += f.clean();
        f.set_seq(self.next_seq);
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

impl<T: Acquired> Source for AcquireSource<T> {
    type Out = T;
    fn next_batch(&mut self, out: &mut Vec<T>) -> Result<bool, StageError> {
        let header = magpipe_schemas::io::csv::header_line::<T>();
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
                    return Err(StageError::failed("acquire", format!("{}: {e}", self.what)));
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
                        match magpipe_schemas::io::csv::parse_line::<T>(text) {
                            Ok(f) => match f.unusable() {
                                None => {
                                    let f = self.accept(f);
                                    out.push(f);
                                }
                                Some(why) => {
                                    self.counts.malformed += 1;
                                    let text = format!("{text} ({why})");
                                    self.log_line("malformed line skipped", &text);
                                }
                            },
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
