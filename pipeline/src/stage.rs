//! Stages, written once and run over any transport.
//!
//! A stage is a [`Source`] (produces frames), a [`Filter`] (frames in,
//! frames out) or a [`Sink`] (consumes frames). The runners here move frames
//! between the stage and its [`transport`](crate::transport) endpoints,
//! check `seq` continuity of the input, forward end-of-stream, and contain
//! panics: a panic is reported with the `seq` of the frame that caused it,
//! and the frame is skipped or the stage stopped per [`PanicPolicy`].

use std::panic::{AssertUnwindSafe, catch_unwind};
use std::time::{Duration, Instant};

use crate::seq::{SeqEvent, SeqReport, SeqTracker};
use crate::transport::{FrameReceiver, FrameSender, HasSeq, Received, Seqs, TransportError};

/// Produces frames until it returns `false`.
pub trait Source {
    type Out;
    /// Appends the next frames to `out`; `false` when there are no more.
    fn next_batch(&mut self, out: &mut Vec<Self::Out>) -> Result<bool, StageError>;
    /// A source that knows how many frames it makes next (a generator, not
    /// a reader) says so here, `Some(0)` at the end; the runner then lends
    /// it the output's shared memory for [`Source::next_into`], so no batch
    /// is made and copied in between. `None`: frames come by
    /// [`Source::next_batch`].
    fn next_len(&mut self) -> Option<usize> {
        None
    }
    /// After [`Source::next_len`] said `n`: writes the next `out.len()`
    /// frames (a part of the `n`, in order) into `out`, every one of them
    /// (it holds earlier frames).
    fn next_into(&mut self, _out: &mut [Self::Out]) -> Result<(), StageError> {
        Err(StageError::failed("", "next_len without next_into"))
    }
    /// What the source counted and did not pass on (malformed lines, …),
    /// for the stage's report and the run manifest.
    fn counters(&self) -> Vec<(&'static str, u64)> {
        Vec::new()
    }
    /// How many frames it makes in all, when that is known (a recording, a
    /// simulated session): the run's progress bar is drawn from it.
    fn total_frames(&self) -> Option<u64> {
        None
    }
    /// The stream is about to end (its last batch sent, or the run
    /// stopping): a source that serves other outputs itself ends them here,
    /// before the runner waits for its outputs' consumers — which may be
    /// waiting for those other streams' ends.
    fn ending(&mut self) -> Result<(), StageError> {
        Ok(())
    }
}

/// Turns input frames into output frames.
pub trait Filter {
    type In;
    type Out;
    /// Every input frame makes exactly one output frame, written by
    /// [`Filter::process_into`]: the runner lends the filter the output's
    /// shared memory, so no batch is made and copied in between.
    const ONE_TO_ONE: bool = false;
    fn process(&mut self, input: &[Self::In], out: &mut Vec<Self::Out>) -> Result<(), StageError>;
    /// For a [`Filter::ONE_TO_ONE`] filter: the output of `input`, one frame
    /// each, into `out` (as long as `input`; it holds earlier frames, so
    /// write every one). By default through [`Filter::process`].
    fn process_into(&mut self, input: &[Self::In], out: &mut [Self::Out]) -> Result<(), StageError>
    where
        Self::Out: Copy,
    {
        let mut made = Vec::with_capacity(input.len());
        self.process(input, &mut made)?;
        if made.len() != out.len() {
            return Err(StageError::failed(
                "",
                format!("a one-to-one filter made {} frames of {}", made.len(), input.len()),
            ));
        }
        out.copy_from_slice(&made);
        Ok(())
    }
    /// Called once at end of stream, to flush what the filter holds.
    fn finish(&mut self, _out: &mut Vec<Self::Out>) -> Result<(), StageError> {
        Ok(())
    }
    /// Called instead of [`Filter::finish`] when the input stopped without
    /// its end, before the outputs end: a filter that serves outputs of its
    /// own ends them here.
    fn interrupted(&mut self) -> Result<(), StageError> {
        Ok(())
    }
}

/// Consumes frames.
pub trait Sink {
    type In;
    fn write(&mut self, frames: &[Self::In]) -> Result<(), StageError>;
    fn finish(&mut self) -> Result<(), StageError>;
    /// Called instead of [`Sink::finish`] when the input stopped without
    /// its end (the run was stopped): keep what is complete, conclude
    /// nothing from a part of the stream. By default the same as `finish`.
    fn interrupted(&mut self) -> Result<(), StageError> {
        self.finish()
    }
}

/// What to do when a stage panics on a frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Deserialize, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum PanicPolicy {
    /// Stop the stage (and so the pipeline) with an error naming the frame.
    #[default]
    Stop,
    /// Drop the frame, count and log it, go on.
    Skip,
}

/// What a stage's failure came from: an error of its own (kept as the
/// failure's `source`), or a sentence.
pub type Cause = Box<dyn std::error::Error + Send + Sync + 'static>;

#[derive(Debug, thiserror::Error)]
pub enum StageError {
    #[error(transparent)]
    Transport(#[from] TransportError),
    #[error("stage `{stage}` panicked on the frame with seq {seq}: {message}")]
    Panicked { stage: String, seq: u64, message: String },
    #[error("stage `{stage}`: {source}")]
    Failed {
        stage: String,
        #[source]
        source: Cause,
    },
}

impl StageError {
    /// Stage `stage` failed because of `source`; an empty `stage` is named
    /// by the runner (a stage's own code does not know its name).
    pub fn failed(stage: impl Into<String>, source: impl Into<Cause>) -> Self {
        Self::Failed { stage: stage.into(), source: source.into() }
    }
}

/// Counters of one stage run.
#[derive(Debug, Clone, Default)]
pub struct StageStats {
    pub frames_in: u64,
    pub frames_out: u64,
    /// Frames sent on each output, in the order of the stage's `outputs`
    /// (empty: every output got `frames_out`).
    pub sent: Vec<u64>,
    pub batches_in: u64,
    /// Receive calls that found nothing within the timeout.
    pub idle_waits: u64,
    /// Sends that waited for a full consumer (back-pressure), all outputs.
    pub backpressure_waits: u64,
    /// Frames dropped because the stage panicked on them (policy `skip`).
    pub skipped: Vec<u64>,
    /// Frames of a replay after a restart that had already been delivered
    /// (skipped by the transport; never counted as input).
    pub replayed: u64,
    /// The input is a sparse stream: its `seq` jumps by design.
    pub input_sparse: bool,
    /// The input ended without its end-of-stream: the run was stopped and
    /// the producer had gone.
    pub interrupted: bool,
    /// The source's own counts ([`Source::counters`]).
    pub counters: Vec<(&'static str, u64)>,
    pub input_seq: SeqReport,
    pub elapsed: Duration,
    /// Hop latency of the input batches over the whole run, µs (p50, p99),
    /// to the upper edge of a 10-per-decade bucket.
    pub latency_us: Option<(f64, f64)>,
}

/// Latencies in logarithmic buckets (10 per decade, 0.1 µs to 100 s):
/// constant memory however long the run, percentiles to within 12 %.
#[derive(Debug, Clone)]
struct LatencyHistogram {
    counts: [u64; 90],
    total: u64,
}

impl LatencyHistogram {
    fn new() -> Self {
        Self { counts: [0; 90], total: 0 }
    }

    fn add(&mut self, us: f64) {
        let b = ((us.max(0.1).log10() + 1.0) * 10.0).floor().clamp(0.0, 89.0) as usize;
        self.counts[b] += 1;
        self.total += 1;
    }

    /// Upper edge of the bucket holding quantile `p`, µs.
    fn quantile(&self, p: f64) -> Option<f64> {
        if self.total == 0 {
            return None;
        }
        let want = (p * self.total as f64).ceil().max(1.0) as u64;
        let mut seen = 0;
        let b = self.counts.iter().position(|&c| {
            seen += c;
            seen >= want
        })?;
        Some(10f64.powf((b as f64 + 1.0) / 10.0 - 1.0))
    }

    fn p50_p99(&self) -> Option<(f64, f64)> {
        Some((self.quantile(0.5)?, self.quantile(0.99)?))
    }
}

/// Runner settings.
#[derive(Debug, Clone)]
pub struct RunOptions {
    pub name: String,
    pub panic_policy: PanicPolicy,
    /// How many consumers each output waits for before the first send.
    pub consumers: Vec<usize>,
    pub connect_timeout: Duration,
    pub receive_timeout: Duration,
    /// The input is a lossy stream: gaps are expected, counted, not warned of.
    pub input_lossy: bool,
    /// After a shutdown request, an input silent this long whose producer
    /// is gone is taken as ended: the stage finishes, marked interrupted.
    pub shutdown_idle: Duration,
    /// Where a source with [`Source::total_frames`] keeps its progress
    /// ([`crate::progress::Progress`]) for the launcher's bar; `None`: nowhere.
    pub progress_file: Option<std::path::PathBuf>,
}

impl RunOptions {
    pub fn new(name: &str) -> Self {
        Self {
            name: name.into(),
            panic_policy: PanicPolicy::Stop,
            consumers: Vec::new(),
            connect_timeout: Duration::from_secs(30),
            receive_timeout: Duration::from_millis(500),
            input_lossy: false,
            shutdown_idle: Duration::from_secs(2),
            progress_file: None,
        }
    }
}

fn connect<T>(opts: &RunOptions, outputs: &mut [&mut dyn FrameSender<T>]) -> Result<(), StageError> {
    for (i, o) in outputs.iter_mut().enumerate() {
        o.connect(opts.consumers.get(i).copied().unwrap_or(1), opts.connect_timeout)?;
    }
    Ok(())
}

fn send_all<T>(outputs: &mut [&mut dyn FrameSender<T>], frames: &[T]) -> Result<(), StageError> {
    for o in outputs.iter_mut() {
        o.send(frames)?;
    }
    Ok(())
}

/// An error from a stage's own code, which does not know its stage's name.
fn named(e: StageError, stage: &str) -> StageError {
    match e {
        StageError::Failed { stage: s, source } if s.is_empty() => StageError::Failed { stage: stage.into(), source },
        e => e,
    }
}

fn panic_text(p: Box<dyn std::any::Any + Send>) -> String {
    p.downcast_ref::<&str>()
        .map(|s| s.to_string())
        .or_else(|| p.downcast_ref::<String>().cloned())
        .unwrap_or_else(|| "panic".into())
}

/// Runs a source into its outputs, then ends them.
pub fn run_source<S: Source>(
    opts: &RunOptions,
    source: &mut S,
    outputs: &mut [&mut dyn FrameSender<S::Out>],
) -> Result<StageStats, StageError>
where
    S::Out: Default + Clone,
{
    let start = Instant::now();
    connect(opts, outputs)?;
    let mut stats = StageStats::default();
    let mut buf = Vec::new();
    let mut progress = opts
        .progress_file
        .as_ref()
        .zip(source.total_frames())
        .map(|(path, total)| crate::progress::ProgressWriter::new(path, total));
    loop {
        if let Some(p) = progress.as_mut() {
            p.update(stats.frames_out);
        }
        if crate::shutdown::requested() {
            tracing::info!(stage = %opts.name, frames = stats.frames_out, "shutdown requested: ending the stream");
            break;
        }
        if let [output] = outputs
            && let Some(n) = source.next_len()
        {
            if n == 0 {
                break;
            }
            let mut failed = None;
            output.send_into(n, &mut |_, slots| match source.next_into(slots) {
                Ok(()) => true,
                Err(e) => {
                    failed = Some(e);
                    false
                }
            })?;
            if let Some(e) = failed {
                return Err(named(e, &opts.name));
            }
            stats.frames_out += n as u64;
            continue;
        }
        buf.clear();
        let more = source.next_batch(&mut buf)?;
        send_all(outputs, &buf)?;
        stats.frames_out += buf.len() as u64;
        if !more {
            break;
        }
    }
    if let Some(p) = progress.as_mut() {
        p.finish(stats.frames_out);
    }
    source.ending()?;
    end_all(outputs)?;
    stats.counters = source.counters();
    stats.backpressure_waits = outputs.iter().map(|o| o.backpressure_waits()).sum();
    stats.elapsed = start.elapsed();
    Ok(stats)
}

/// Discontinuities logged one by one before the rest are only counted.
const SEQ_WARNINGS: u64 = 5;

/// How often a running stage logs its counters.
const REPORT_EVERY: Duration = Duration::from_secs(10);

/// Takes `batch` into `seq` at once when it continues the stream (`true`);
/// otherwise the caller observes its frames one by one. Each frame's `seq`
/// is read only when the producer did not vouch for them.
fn observe_whole<T: HasSeq>(seq: &mut SeqTracker, batch: &[T], seqs: Seqs) -> bool {
    match (seqs, batch.first()) {
        (Seqs::Consecutive, Some(first)) => seq.observe_consecutive(first.seq(), batch.len()),
        _ => seq.observe_run(batch.iter().map(HasSeq::seq)),
    }
}

/// Receives until end of stream, handing each batch to `on_batch`.
fn drive<T: Copy + HasSeq>(
    opts: &RunOptions,
    input: &mut dyn FrameReceiver<T>,
    stats: &mut StageStats,
    mut on_batch: impl FnMut(&[T], &mut StageStats) -> Result<(), StageError>,
) -> Result<(), StageError> {
    let mut seq = SeqTracker::new();
    let mut latency = LatencyHistogram::new();
    let mut last_report = Instant::now();
    let mut warned = 0u64;
    let mut failure = None;
    let mut quiet_since: Option<Instant> = None;
    loop {
        let got = input.receive(opts.receive_timeout, &mut |batch, seqs| {
            if failure.is_some() {
                return;
            }
            stats.batches_in += 1;
            stats.frames_in += batch.len() as u64;
            let in_order = observe_whole(&mut seq, batch, seqs);
            for f in batch.iter().filter(|_| !in_order) {
                match seq.observe(f.seq()) {
                    SeqEvent::InOrder => {}
                    SeqEvent::Gap { .. } if !T::CONTIGUOUS => {}
                    e if opts.input_lossy => tracing::debug!(stage = %opts.name, event = ?e, "lossy input"),
                    e if warned < SEQ_WARNINGS => {
                        warned += 1;
                        tracing::warn!(stage = %opts.name, event = ?e, "input seq discontinuity (the run will end with an error)");
                    }
                    _ => {}
                }
            }
            if let Err(e) = on_batch(batch, stats) {
                failure = Some(e);
            }
        })?;
        if let Some(e) = failure.take() {
            return Err(e);
        }
        match got {
            Received::End => break,
            Received::Idle => {
                stats.idle_waits += 1;
                if crate::shutdown::requested() {
                    let since = *quiet_since.get_or_insert_with(Instant::now);
                    if since.elapsed() >= opts.shutdown_idle && !input.producer_alive() {
                        tracing::warn!(stage = %opts.name, "stopping: the input's producer is gone without ending the stream");
                        stats.interrupted = true;
                        break;
                    }
                }
            }
            Received::Frames(_) => quiet_since = None,
        }
        if last_report.elapsed() >= REPORT_EVERY {
            last_report = Instant::now();
            let mut recent = Vec::new();
            input.take_latencies_us(&mut recent);
            let mut window = LatencyHistogram::new();
            for &us in &recent {
                window.add(us);
                latency.add(us);
            }
            let (p50, p99) = window.p50_p99().unwrap_or((f64::NAN, f64::NAN));
            tracing::debug!(stage = %opts.name, frames_in = stats.frames_in, batches_in = stats.batches_in, idle_waits = stats.idle_waits, replayed = input.replayed(), latency_p50_us = p50, latency_p99_us = p99, seq = %seq.report(), "progress");
        }
    }
    stats.input_seq = seq.report();
    stats.input_sparse = !T::CONTIGUOUS;
    stats.replayed = input.replayed();
    let mut rest = Vec::new();
    input.take_latencies_us(&mut rest);
    rest.iter().for_each(|&us| latency.add(us));
    stats.latency_us = latency.p50_p99();
    Ok(())
}

type BatchFn<'a, T, O> = dyn FnMut(&[T], &mut Vec<O>) -> Result<(), StageError> + 'a;

/// Calls `f` on a batch; if it panics, calls it frame by frame to find the
/// frame, which is skipped or reported per policy.
fn guarded<T: Copy + HasSeq, O>(
    opts: &RunOptions,
    batch: &[T],
    out: &mut Vec<O>,
    stats: &mut StageStats,
    f: &mut BatchFn<'_, T, O>,
) -> Result<(), StageError> {
    let mark = out.len();
    match catch_unwind(AssertUnwindSafe(|| f(batch, out))) {
        Ok(r) => return r,
        Err(_) => out.truncate(mark),
    }
    for frame in batch {
        let one = std::slice::from_ref(frame);
        let mark = out.len();
        match catch_unwind(AssertUnwindSafe(|| f(one, out))) {
            Ok(r) => r?,
            Err(p) => {
                out.truncate(mark);
                let message = panic_text(p);
                match opts.panic_policy {
                    PanicPolicy::Stop => {
                        return Err(StageError::Panicked { stage: opts.name.clone(), seq: frame.seq(), message });
                    }
                    PanicPolicy::Skip => {
                        tracing::error!(stage = %opts.name, seq = frame.seq(), %message, "stage panicked; frame skipped");
                        stats.skipped.push(frame.seq());
                    }
                }
            }
        }
    }
    Ok(())
}

/// Runs a filter from its input to its outputs until end of stream.
pub fn run_filter<F: Filter>(
    opts: &RunOptions,
    filter: &mut F,
    input: &mut dyn FrameReceiver<F::In>,
    outputs: &mut [&mut dyn FrameSender<F::Out>],
) -> Result<StageStats, StageError>
where
    F::In: Copy + HasSeq,
    F::Out: Copy + Default,
{
    let start = Instant::now();
    connect(opts, outputs)?;
    let mut stats = StageStats::default();
    let mut out = Vec::new();
    drive(opts, input, &mut stats, |mut batch, stats| {
        if F::ONE_TO_ONE && outputs.len() == 1 {
            // Straight into the output's memory; a panic there sends nothing
            // of its range, which with the rest takes the guarded path below.
            let mut failed = None;
            let mut sent = 0;
            outputs[0].send_into(batch.len(), &mut |range, slot| {
                let end = range.end;
                match catch_unwind(AssertUnwindSafe(|| filter.process_into(&batch[range], slot))) {
                    Ok(Ok(())) => {
                        sent = end;
                        true
                    }
                    Ok(Err(e)) => {
                        failed = Some(named(e, &opts.name));
                        false
                    }
                    Err(_) => false,
                }
            })?;
            stats.frames_out += sent as u64;
            if let Some(e) = failed {
                return Err(e);
            }
            batch = &batch[sent..];
            if batch.is_empty() {
                return Ok(());
            }
        }
        out.clear();
        guarded(opts, batch, &mut out, stats, &mut |b, o| filter.process(b, o))?;
        stats.frames_out += out.len() as u64;
        send_all(outputs, &out)
    })?;
    if stats.interrupted {
        filter.interrupted()?;
    } else {
        out.clear();
        filter.finish(&mut out)?;
        send_all(outputs, &out)?;
        stats.frames_out += out.len() as u64;
    }
    end_all(outputs)?;
    stats.backpressure_waits = outputs.iter().map(|o| o.backpressure_waits()).sum();
    stats.elapsed = start.elapsed();
    Ok(stats)
}

/// Ends every output, then waits for the consumers of each.
fn end_all<T>(outputs: &mut [&mut dyn FrameSender<T>]) -> Result<(), StageError> {
    for o in outputs.iter_mut() {
        o.end()?;
    }
    for o in outputs.iter_mut() {
        o.await_consumers()?;
    }
    Ok(())
}

/// Runs a sink until end of stream.
pub fn run_sink<K: Sink>(
    opts: &RunOptions,
    sink: &mut K,
    input: &mut dyn FrameReceiver<K::In>,
) -> Result<StageStats, StageError>
where
    K::In: Copy + HasSeq,
{
    let start = Instant::now();
    let mut stats = StageStats::default();
    drive(opts, input, &mut stats, |batch, _| sink.write(batch))?;
    if stats.interrupted {
        sink.interrupted()?
    } else {
        sink.finish()?
    }
    stats.elapsed = start.elapsed();
    Ok(stats)
}

/// What a stage does with each batch of one of its inputs.
type OnBatch<'a, T> = dyn FnMut(&[T]) -> Result<(), StageError> + 'a;

/// One input of a stage that reads several ([`run_inputs`]): its receiver
/// and what the stage does with each batch. Each input's handler owns its
/// own part of the stage's state, so the stage reads all its inputs at
/// once: a producer that ends two of them is never waited on for one.
pub struct Inlet<'a, T> {
    stream: String,
    rx: &'a mut dyn FrameReceiver<T>,
    on_batch: Box<OnBatch<'a, T>>,
    seq: SeqTracker,
    ended: bool,
    batches: u64,
}

impl<'a, T: Copy + HasSeq> Inlet<'a, T> {
    pub fn new(
        stream: &str,
        rx: &'a mut dyn FrameReceiver<T>,
        on_batch: impl FnMut(&[T]) -> Result<(), StageError> + 'a,
    ) -> Self {
        Self {
            stream: stream.into(),
            rx,
            on_batch: Box::new(on_batch),
            seq: SeqTracker::new(),
            ended: false,
            batches: 0,
        }
    }
}

/// An [`Inlet`] of any frame type.
pub trait AnyInlet {
    /// Receives what is there (waiting up to `timeout`) and hands it on.
    fn poll(&mut self, opts: &RunOptions, timeout: Duration) -> Result<Received, StageError>;
    fn ended(&self) -> bool;
    fn producer_alive(&self) -> bool;
    fn report(&self) -> (SeqReport, u64, u64);
}

impl<T: Copy + HasSeq> AnyInlet for Inlet<'_, T> {
    fn poll(&mut self, opts: &RunOptions, timeout: Duration) -> Result<Received, StageError> {
        let mut failure = None;
        let (seq, stream, on_batch, batches) = (&mut self.seq, &self.stream, &mut self.on_batch, &mut self.batches);
        let got = self.rx.receive(timeout, &mut |batch, seqs| {
            if failure.is_some() {
                return;
            }
            *batches += 1;
            let in_order = observe_whole(seq, batch, seqs);
            for f in batch.iter().filter(|_| !in_order) {
                match seq.observe(f.seq()) {
                    SeqEvent::InOrder => {}
                    SeqEvent::Gap { .. } if !T::CONTIGUOUS => {}
                    e => {
                        failure = Some(StageError::failed(
                            opts.name.clone(),
                            format!("input `{stream}`: {e:?}: frames were lost or repeated; the stage stops rather than compute on them"),
                        ));
                        return;
                    }
                }
            }
            if let Err(e) = on_batch(batch) {
                failure = Some(e);
            }
        })?;
        if let Some(e) = failure {
            return Err(e);
        }
        self.ended |= got == Received::End;
        Ok(got)
    }
    fn ended(&self) -> bool {
        self.ended
    }
    fn producer_alive(&self) -> bool {
        self.rx.producer_alive()
    }
    fn report(&self) -> (SeqReport, u64, u64) {
        (self.seq.report(), self.batches, self.rx.replayed())
    }
}

/// Longest wait on one input while others are open.
const INLET_WAIT: Duration = Duration::from_millis(2);

/// Reads every input until each has ended (or, after a shutdown request,
/// until their producers are gone: `interrupted`).
pub fn run_inputs(opts: &RunOptions, inputs: &mut [&mut dyn AnyInlet]) -> Result<StageStats, StageError> {
    let start = Instant::now();
    let mut stats = StageStats::default();
    let mut quiet_since: Option<Instant> = None;
    while inputs.iter().any(|i| !i.ended()) {
        let open = inputs.iter().filter(|i| !i.ended()).count() as u32;
        let wait = (opts.receive_timeout / open).min(INLET_WAIT);
        let mut got_any = false;
        for i in inputs.iter_mut() {
            // An ended input is still answered: its producer, restarted,
            // connects to every consumer again before it replays.
            let wait = if i.ended() { Duration::ZERO } else { wait };
            got_any |= matches!(i.poll(opts, wait)?, Received::Frames(_));
        }
        if got_any {
            quiet_since = None;
        } else if crate::shutdown::requested() {
            let since = *quiet_since.get_or_insert_with(Instant::now);
            if since.elapsed() >= opts.shutdown_idle && inputs.iter().any(|i| !i.ended() && !i.producer_alive()) {
                tracing::warn!(stage = %opts.name, "stopping: an input's producer is gone without ending its stream");
                stats.interrupted = true;
                break;
            }
        }
    }
    for i in inputs.iter() {
        let (seq, batches, replayed) = i.report();
        stats.frames_in += seq.frames;
        stats.batches_in += batches;
        stats.replayed += replayed;
        let r = &mut stats.input_seq;
        r.frames += seq.frames;
        r.gaps += seq.gaps;
        r.missing += seq.missing;
        r.duplicates += seq.duplicates;
        r.out_of_order += seq.out_of_order;
        r.first = r.first.or(seq.first);
        r.last = r.last.or(seq.last);
    }
    stats.elapsed = start.elapsed();
    Ok(stats)
}

/// The built-in pass-through: every frame out as it came in.
#[derive(Debug, Default)]
pub struct PassThrough<T>(std::marker::PhantomData<T>);

impl<T: Copy> Filter for PassThrough<T> {
    type In = T;
    type Out = T;
    const ONE_TO_ONE: bool = true;
    fn process(&mut self, input: &[T], out: &mut Vec<T>) -> Result<(), StageError> {
        out.extend_from_slice(input);
        Ok(())
    }
    fn process_into(&mut self, input: &[T], out: &mut [T]) -> Result<(), StageError> {
        out.copy_from_slice(input);
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::LatencyHistogram;

    #[test]
    fn histogram_quantiles_are_within_a_bucket() {
        let mut h = LatencyHistogram::new();
        for i in 1..=1000 {
            h.add(i as f64); // 1..1000 µs, uniform
        }
        let (p50, p99) = h.p50_p99().unwrap();
        assert!((500.0..=500.0 * 1.26).contains(&p50), "{p50}");
        assert!((990.0..=990.0 * 1.26).contains(&p99), "{p99}");
        assert!(LatencyHistogram::new().p50_p99().is_none());
    }
}
