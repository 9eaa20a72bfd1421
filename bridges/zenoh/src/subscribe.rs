//! `zenoh-subscribe`: a stream from another host, frame for frame.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::{Duration, Instant};

use magpipe_pipeline::frames::{Frame, FrameVisitor, with_frame_type};
use magpipe_pipeline::kind::{Kind, ParamContext, ParamProblem, Params, Ports, StageContext};
use magpipe_pipeline::stage::{Source, StageError, StageStats};
use serde::Deserialize;
use zenoh::Wait;

use crate::wire::{Codec, Kind as Msg};
use crate::{HEARTBEAT, Mode, ack_key, data_key, open_session, replay_key};

pub static SUBSCRIBE: Kind<SubscribeParams> = Kind::new(
    "zenoh-subscribe",
    "the stream another host publishes with zenoh-publish (output_type), every frame once and in order, what a dropped link lost asked for again: params key, mode (peer or client), endpoint (the publisher's, or the router's), host (this host's name, which the publisher waits for)",
    Ports::any_source(),
    run,
);

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SubscribeParams {
    pub key: String,
    #[serde(default)]
    pub mode: Mode,
    pub endpoint: String,
    pub host: String,
}

impl Params for SubscribeParams {
    fn check(&self, _ctx: &ParamContext<'_>) -> Result<(), ParamProblem> {
        if self.host.is_empty() || self.host.contains(['/', '*', '$', '?', '#']) {
            return Err(ParamProblem::new("host", "a name without / * $ ? #"));
        }
        Ok(())
    }
}

fn run(ctx: &StageContext<'_>, p: SubscribeParams) -> Result<StageStats, StageError> {
    with_frame_type(ctx.spec.output_frame_type(), Run { ctx, p })
}

struct Run<'a, 'b> {
    ctx: &'a StageContext<'b>,
    p: SubscribeParams,
}

impl FrameVisitor for Run<'_, '_> {
    type Output = Result<StageStats, StageError>;
    fn visit<T: Frame>(self) -> Self::Output {
        let mut source = Subscriber::<T>::open(self.ctx.name(), &self.p)?;
        self.ctx.run_source(&mut source)
    }
}

/// The subscribing end of a stream, as a [`Source`].
pub struct Subscriber<T: Frame> {
    stage: String,
    key: String,
    session: zenoh::Session,
    data: zenoh::pubsub::Subscriber<zenoh::handlers::FifoChannelHandler<zenoh::sample::Sample>>,
    codec: Codec<T>,
    /// The frame needed next (counted from the publisher's first).
    next: Arc<AtomicU64>,
    /// Whether every frame and the end are here.
    done: Arc<AtomicBool>,
    /// How far the publisher says it is.
    head: u64,
    end: Option<u64>,
    /// A replay is due: a gap was seen, or the publisher is ahead and quiet.
    behind_since: Option<Instant>,
    last_query: Option<Instant>,
    last_data: Instant,
    warned: Instant,
    duplicates: u64,
    replayed: u64,
    gaps: u64,
    acker: Option<(Arc<AtomicBool>, std::thread::JoinHandle<()>)>,
}

/// How often the subscriber says how far it is: the publisher frees its
/// buffer by it, so this paces a stream that fills the buffer.
const ACK_EVERY: Duration = Duration::from_millis(20);

/// How long a replay query waits for its answers.
const QUERY_TIMEOUT: Duration = Duration::from_secs(5);

impl<T: Frame> Subscriber<T> {
    /// Opens the session and subscribes; `stage` names the stage in errors.
    pub fn open(stage: &str, p: &SubscribeParams) -> Result<Self, StageError> {
        let failed = |message: String| StageError::Failed { stage: stage.into(), message };
        let session = open_session(p.mode, &p.endpoint, false).map_err(|e| failed(e.to_string()))?;
        let data = session
            .declare_subscriber(data_key(&p.key))
            .wait()
            .map_err(|e| failed(format!("subscribing to {}: {e}", data_key(&p.key))))?;
        let next = Arc::new(AtomicU64::new(0));
        let done = Arc::new(AtomicBool::new(false));
        // Acknowledgements go out on their own clock, until this stage's
        // process ends: the publisher holds the stream until it has the last.
        let stop = Arc::new(AtomicBool::new(false));
        let acker = {
            let (session, key, next, done, stop) =
                (session.clone(), ack_key(&p.key, &p.host), next.clone(), done.clone(), stop.clone());
            std::thread::spawn(move || {
                while !stop.load(Ordering::Relaxed) {
                    let mut m = next.load(Ordering::Relaxed).to_le_bytes().to_vec();
                    m.push(u8::from(done.load(Ordering::Relaxed)));
                    let _ = session.put(&key, m).wait();
                    std::thread::sleep(ACK_EVERY);
                }
            })
        };
        tracing::debug!(stage, key = %p.key, endpoint = %p.endpoint, "subscribed over zenoh");
        Ok(Self {
            stage: stage.to_string(),
            key: p.key.clone(),
            session,
            data,
            codec: Codec::new(),
            next,
            done,
            head: 0,
            end: None,
            // What was published before this subscriber came is asked for at once.
            behind_since: Some(Instant::now()),
            last_query: None,
            last_data: Instant::now(),
            warned: Instant::now(),
            duplicates: 0,
            replayed: 0,
            gaps: 0,
            acker: Some((stop, acker)),
        })
    }

    fn failed(&self, message: impl std::fmt::Display) -> StageError {
        StageError::Failed { stage: self.stage.clone(), message: message.to_string() }
    }

    /// Takes a data message's frames that come next; `false` when it starts
    /// past the next frame needed (a gap).
    fn take(&mut self, msg: &[u8], out: &mut Vec<T>) -> Result<bool, StageError> {
        let h = self.codec.header(msg).map_err(|e| self.failed(format!("{}: {e}", self.key)))?;
        let next = self.next.load(Ordering::Relaxed);
        let count = u64::from(h.count);
        self.head = self.head.max(h.first + count);
        if h.first > next {
            return Ok(false);
        }
        if h.first + count <= next {
            self.duplicates += count;
            return Ok(true);
        }
        let skip = (next - h.first) as usize;
        self.duplicates += skip as u64;
        self.codec.decode(msg, skip, out).map_err(|e| self.failed(format!("{}: {e}", self.key)))?;
        self.next.store(h.first + count, Ordering::Relaxed);
        Ok(true)
    }

    /// Asks the publisher for the frames from the next one needed.
    fn recover(&mut self, out: &mut Vec<T>) -> Result<(), StageError> {
        if self.last_query.is_some_and(|t| t.elapsed() < HEARTBEAT) {
            return Ok(());
        }
        self.last_query = Some(Instant::now());
        let from = self.next.load(Ordering::Relaxed);
        tracing::debug!(stage = %self.stage, from, "asking for a replay");
        let replies = self
            .session
            .get(replay_key(&self.key))
            .payload(from.to_le_bytes().to_vec())
            // Every reply, in order: they all have the replay's key, which
            // Zenoh's default consolidation would reduce to the last.
            .consolidation(zenoh::query::ConsolidationMode::None)
            .timeout(QUERY_TIMEOUT)
            .wait()
            .map_err(|e| self.failed(format!("asking {} for frames from {from}: {e}", replay_key(&self.key))))?;
        let before = out.len();
        while let Ok(reply) = replies.recv() {
            match reply.result() {
                Ok(sample) => {
                    let msg = sample.payload().to_bytes();
                    if !self.take(&msg, out)? {
                        break;
                    }
                }
                Err(e) => {
                    let why = e.payload().try_to_string().map(|s| s.to_string()).unwrap_or_default();
                    return Err(self.failed(format!(
                        "stream from {}: frames from {from} are lost: {why}. Record the stream on the publishing host and reprocess from there, or raise [network] replay_frames",
                        self.key
                    )));
                }
            }
        }
        let got = (out.len() - before) as u64;
        tracing::debug!(stage = %self.stage, from, got, "replay answered");
        if got > 0 {
            self.replayed += got;
            self.gaps += 1;
            tracing::info!(stage = %self.stage, from, frames = got, "recovered frames a link had lost");
        }
        if self.next.load(Ordering::Relaxed) >= self.head {
            self.behind_since = None;
        }
        Ok(())
    }
}

impl<T: Frame> Source for Subscriber<T> {
    type Out = T;

    fn next_batch(&mut self, out: &mut Vec<T>) -> Result<bool, StageError> {
        let started = Instant::now();
        while out.is_empty() && started.elapsed() < HEARTBEAT {
            if self.end.is_some_and(|e| self.next.load(Ordering::Relaxed) >= e) {
                self.done.store(true, Ordering::Relaxed);
                return Ok(false);
            }
            if self.behind_since.is_some_and(|t| t.elapsed() >= HEARTBEAT / 4) {
                self.recover(out)?;
                if !out.is_empty() {
                    break;
                }
            }
            let sample = self.data.recv_timeout(HEARTBEAT / 4).map_err(|e| self.failed(format!("receiving: {e}")))?;
            let Some(sample) = sample else {
                if self.last_data.elapsed() > Duration::from_secs(30) && self.warned.elapsed() > Duration::from_secs(30)
                {
                    tracing::warn!(stage = %self.stage, key = %self.key, "nothing from the publisher for 30 s; is its host running and reachable?");
                    self.warned = Instant::now();
                }
                continue;
            };
            self.last_data = Instant::now();
            let msg = sample.payload().to_bytes();
            let h = self.codec.header(&msg).map_err(|e| self.failed(format!("{}: {e}", self.key)))?;
            match h.kind {
                Msg::Data => {
                    if !self.take(&msg, out)? {
                        // A gap: what the link lost comes first, then this again.
                        self.behind_since.get_or_insert_with(Instant::now);
                        self.last_query = None;
                        self.recover(out)?;
                        self.take(&msg, out)?;
                    }
                }
                Msg::Heartbeat | Msg::End => {
                    if h.kind == Msg::End {
                        self.end = Some(h.first);
                    }
                    self.head = self.head.max(h.first);
                    if self.head > self.next.load(Ordering::Relaxed) {
                        self.behind_since.get_or_insert_with(Instant::now);
                    } else {
                        self.behind_since = None;
                    }
                }
            }
        }
        Ok(true)
    }

    fn counters(&self) -> Vec<(&'static str, u64)> {
        vec![
            ("bridge_recovered_frames", self.replayed),
            ("bridge_gaps", self.gaps),
            ("bridge_duplicates", self.duplicates),
        ]
    }
}

impl<T: Frame> Drop for Subscriber<T> {
    fn drop(&mut self) {
        if let Some((stop, h)) = self.acker.take() {
            // The last acknowledgement says done, if it is.
            std::thread::sleep(HEARTBEAT);
            stop.store(true, Ordering::Relaxed);
            let _ = h.join();
        }
        let _ = self.session.close().wait();
    }
}
