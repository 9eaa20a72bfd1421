//! `zenoh-publish`: a local stream out to other hosts.

use std::collections::{BTreeMap, VecDeque};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use magpipe_pipeline::frames::{Frame, FrameVisitor, with_frame_type};
use magpipe_pipeline::kind::{Kind, ParamContext, ParamProblem, Params, Ports, StageContext};
use magpipe_pipeline::stage::{Sink, StageError, StageStats};
use magpipe_pipeline::transport::shm::Resume;
use serde::Deserialize;
use zenoh::Wait;

use crate::wire::{Codec, Kind as Msg};
use crate::{HEARTBEAT, Mode, REFUSED, ack_key, data_key, open_session, replay_key};

pub static PUBLISH: Kind<PublishParams> = Kind::new(
    "zenoh-publish",
    "(feature `zenoh`) its input, of the entry's `input_type`, to other hosts over Zenoh, lossless: every frame kept until each subscriber confirms it (docs/engine.md \"Across hosts\")",
    Ports::any_sink(),
    run,
);

#[derive(Debug, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct PublishParams {
    /// The stream's key on the network.
    pub key: String,
    /// `peer` (the default: listen on `endpoint`) or `client` (through the
    /// router at `endpoint`).
    #[serde(default)]
    pub mode: Mode,
    /// `tcp/ADDRESS:PORT`.
    pub endpoint: String,
    /// The hosts that must confirm every frame, a list.
    pub subscribers: Vec<String>,
    /// Frames kept until every subscriber has them (default 262144).
    pub replay_frames: Option<u64>,
    /// When every kept frame is unconfirmed: `wait` (the default: hold the
    /// input until the subscribers catch up, as a local stream does) or
    /// `drop-oldest` (go on; a subscriber further behind fails naming its
    /// gap: for an instrument whose own recording must never wait on a link).
    #[serde(default)]
    pub when_full: WhenFull,
    /// How long it waits for a subscriber, s (default 600).
    pub linger_s: Option<f64>,
}

/// What a publisher does when its replay buffer holds only frames that a
/// subscriber has not confirmed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize, schemars::JsonSchema)]
#[serde(rename_all = "kebab-case")]
pub enum WhenFull {
    /// Hold the input (back-pressure), as a local stream does.
    #[default]
    Wait,
    /// Drop the oldest: a subscriber that was away longer fails, naming
    /// the frames it lacks.
    DropOldest,
}

impl Params for PublishParams {
    fn check(&self, ctx: &ParamContext<'_>) -> Result<(), ParamProblem> {
        if self.subscribers.is_empty() {
            return Err(ParamProblem::new("subscribers", "name at least one host that reads the stream"));
        }
        if let Some(n) = self.replay_frames {
            ctx.within("replay_frames", n as f64, 1024.0, (1u64 << 26) as f64, "frames")?;
        }
        ctx.within_opt("linger_s", self.linger_s, 0.0, 86_400.0, "s")
    }
}

fn run(ctx: &StageContext<'_>, p: PublishParams) -> Result<StageStats, StageError> {
    let ty = ctx.spec.input_frame_type();
    with_frame_type(ty, Run { ctx, p })
}

struct Run<'a, 'b> {
    ctx: &'a StageContext<'b>,
    p: PublishParams,
}

impl FrameVisitor for Run<'_, '_> {
    type Output = Result<StageStats, StageError>;
    fn visit<T: Frame>(self) -> Self::Output {
        let mut sink = Publisher::<T>::open(self.ctx.name(), self.ctx.input_name(0), &self.p)?;
        // Without state across frames: after a restart it continues from
        // what its producer holds (the subscriber then names any gap).
        self.ctx.run_sink(&mut sink, Resume::for_filter())
    }
}

/// What the publisher still holds: frames `first..first + frames.len()`.
struct Ring<T> {
    first: u64,
    frames: VecDeque<T>,
    capacity: usize,
}

/// Per subscriber host: the frame it needs next, and whether it has the end.
type Acks = BTreeMap<String, (u64, bool)>;

/// The publishing end of a stream, as a [`Sink`].
pub struct Publisher<T: Frame> {
    stage: String,
    stream: String,
    session: zenoh::Session,
    data: zenoh::pubsub::Publisher<'static>,
    ring: Arc<Mutex<Ring<T>>>,
    acks: Arc<Mutex<Acks>>,
    head: Arc<AtomicU64>,
    codec: Arc<Codec<T>>,
    stop: Arc<AtomicBool>,
    heartbeat: Option<std::thread::JoinHandle<()>>,
    _replay: zenoh::query::Queryable<()>,
    _ack: zenoh::pubsub::Subscriber<()>,
    subscribers: Vec<String>,
    /// Frames the ring holds at most.
    capacity: usize,
    when_full: WhenFull,
    linger: Duration,
}

/// Frames per message of a replay.
const REPLAY_CHUNK: usize = 4096;
/// Frames one replay query gets at most; the subscriber asks again.
const REPLAY_PER_QUERY: u64 = 1 << 16;

impl<T: Frame> Publisher<T> {
    /// Opens the session and declares the stream's keys: `stage` names
    /// the stage in errors, `stream` the stream it publishes.
    pub fn open(stage: &str, stream: &str, p: &PublishParams) -> Result<Self, StageError> {
        let failed = |message: String| StageError::failed(stage, message);
        let stream = stream.to_string();
        let session = open_session(p.mode, &p.endpoint, true).map_err(|e| failed(e.to_string()))?;
        let data = session
            .declare_publisher(data_key(&p.key))
            // A subscriber that is slow makes the publisher wait, as a local consumer does.
            .congestion_control(zenoh::qos::CongestionControl::Block)
            .wait()
            .map_err(|e| failed(format!("declaring the publisher of {}: {e}", data_key(&p.key))))?;
        let capacity = p.replay_frames.unwrap_or(magpipe_pipeline::config::DEFAULT_BRIDGE_REPLAY_FRAMES) as usize;
        let ring = Arc::new(Mutex::new(Ring { first: 0, frames: VecDeque::new(), capacity }));
        let codec = Arc::new(Codec::<T>::new());
        let replay = {
            let (ring, codec) = (ring.clone(), codec.clone());
            session
                .declare_queryable(replay_key(&p.key))
                .callback(move |q| answer_replay(&q, &ring, &codec))
                .wait()
                .map_err(|e| failed(format!("declaring the replay of {}: {e}", replay_key(&p.key))))?
        };
        let acks: Arc<Mutex<Acks>> = Arc::new(Mutex::new(BTreeMap::new()));
        let ack = {
            let acks = acks.clone();
            let prefix = ack_key(&p.key, "");
            session
                .declare_subscriber(ack_key(&p.key, "*"))
                .callback(move |s| {
                    let host = s.key_expr().as_str().strip_prefix(&prefix).unwrap_or("").to_string();
                    let b = s.payload().to_bytes();
                    if b.len() == 9 {
                        let next = u64::from_le_bytes(b[..8].try_into().unwrap_or_default());
                        if let Ok(mut a) = acks.lock() {
                            let e = a.entry(host).or_insert((0, false));
                            *e = (e.0.max(next), e.1 || b[8] == 1);
                        }
                    }
                })
                .wait()
                .map_err(|e| failed(format!("declaring the acknowledgements of {}: {e}", ack_key(&p.key, "*"))))?
        };
        let head = Arc::new(AtomicU64::new(0));
        let stop = Arc::new(AtomicBool::new(false));
        let heartbeat = {
            let (session, key, head, stop, codec) =
                (session.clone(), data_key(&p.key), head.clone(), stop.clone(), codec.clone());
            std::thread::spawn(move || {
                while !stop.load(Ordering::Relaxed) {
                    let mut msg = Vec::new();
                    codec.encode(Msg::Heartbeat, head.load(Ordering::Relaxed), &[], &mut msg);
                    let _ = session.put(&key, msg).wait();
                    std::thread::sleep(HEARTBEAT);
                }
            })
        };
        tracing::debug!(stage, stream = %stream, key = %p.key, endpoint = %p.endpoint, "publishing over zenoh");
        Ok(Self {
            stage: stage.to_string(),
            stream,
            session,
            data,
            ring,
            acks,
            head,
            codec,
            stop,
            heartbeat: Some(heartbeat),
            _replay: replay,
            _ack: ack,
            subscribers: p.subscribers.clone(),
            capacity,
            when_full: p.when_full,
            linger: Duration::from_secs_f64(p.linger_s.unwrap_or(600.0)),
        })
    }

    fn failed(&self, message: impl std::fmt::Display) -> StageError {
        StageError::failed(self.stage.clone(), message.to_string())
    }

    /// The hosts that have not confirmed frames up to `head` and the end:
    /// `(host, frames it has)`.
    fn unconfirmed(&self, head: u64) -> Vec<(String, u64)> {
        let acks = self.acks.lock().map(|a| a.clone()).unwrap_or_default();
        self.subscribers
            .iter()
            .filter_map(|h| match acks.get(h) {
                Some(&(next, true)) if next >= head => None,
                Some(&(next, _)) => Some((h.clone(), next)),
                None => Some((h.clone(), 0)),
            })
            .collect()
    }

    /// The first frame some subscriber still needs.
    fn confirmed(&self) -> u64 {
        let acks = self.acks.lock().map(|a| a.clone()).unwrap_or_default();
        self.subscribers.iter().map(|h| acks.get(h).map_or(0, |a| a.0)).min().unwrap_or(0)
    }

    /// Puts `frames` into the ring: past what every subscriber has, or
    /// (when full) over the oldest, or after waiting for them.
    fn keep(&mut self, frames: &[T]) -> Result<(), StageError> {
        let started = Instant::now();
        let mut warned = Instant::now();
        loop {
            let confirmed = self.confirmed();
            {
                let mut r = self.ring.lock().map_err(|_| self.failed("the replay queryable panicked"))?;
                let over = (r.frames.len() + frames.len()).saturating_sub(r.capacity);
                let spare = confirmed.saturating_sub(r.first).min(r.frames.len() as u64) as usize;
                if over <= spare || self.when_full == WhenFull::DropOldest {
                    let gone = over.min(r.frames.len());
                    r.frames.drain(..gone);
                    r.first += gone as u64;
                    r.frames.extend(frames.iter().copied());
                    return Ok(());
                }
            }
            if magpipe_pipeline::shutdown::requested() {
                return Err(self.failed("the run was stopped while the subscribers were behind"));
            }
            if started.elapsed() > self.linger {
                return Err(self.failed(format!(
                    "stream `{}`: a subscriber has not confirmed frame {confirmed} for linger_s = {} s, and the replay buffer (replay_frames) is full; is the other host running and reachable?",
                    self.stream,
                    self.linger.as_secs_f64()
                )));
            }
            if warned.elapsed() > Duration::from_secs(30) {
                tracing::warn!(stage = %self.stage, stream = %self.stream, confirmed, "the subscribers are behind by the whole replay buffer: waiting for them");
                warned = Instant::now();
            }
            std::thread::sleep(Duration::from_millis(2));
        }
    }

    fn stop_heartbeat(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(h) = self.heartbeat.take() {
            let _ = h.join();
        }
    }
}

/// Answers a replay query (its payload: the first frame wanted) with the
/// frames from there that the ring holds, or says they are gone.
fn answer_replay<T: Frame>(q: &zenoh::query::Query, ring: &Mutex<Ring<T>>, codec: &Codec<T>) {
    let from = q.payload().map(|p| p.to_bytes()).and_then(|b| b.get(..8).map(|b| b.try_into().unwrap_or([0; 8])));
    let Some(from) = from.map(u64::from_le_bytes) else {
        let _ = q
            .reply_err(format!("{REFUSED}a replay query's payload is the first frame wanted (8 bytes, little-endian)"))
            .wait();
        return;
    };
    let messages: Result<Vec<Vec<u8>>, String> = match ring.lock() {
        Err(_) => Err("the publisher failed".into()),
        Ok(r) if from < r.first => Err(format!(
            "frames {from}..{} of the stream are no longer held: the publisher keeps its last {} frames (replay_frames)",
            r.first, r.capacity
        )),
        Ok(r) => {
            let held = r.first + r.frames.len() as u64;
            let end = held.min(from + REPLAY_PER_QUERY);
            let (a, b) = r.frames.as_slices();
            let mut all: Vec<T> = Vec::with_capacity((end.saturating_sub(from)) as usize);
            let (lo, hi) = ((from - r.first) as usize, (end - r.first) as usize);
            let split = a.len();
            all.extend_from_slice(&a[lo.min(split)..hi.min(split)]);
            all.extend_from_slice(&b[lo.saturating_sub(split)..hi.saturating_sub(split)]);
            Ok(all
                .chunks(REPLAY_CHUNK)
                .zip((from..).step_by(REPLAY_CHUNK))
                .map(|(c, first)| {
                    let mut m = Vec::new();
                    codec.encode(Msg::Data, first, c, &mut m);
                    m
                })
                .collect())
        }
    };
    match messages {
        Ok(ms) => {
            for m in ms {
                if let Err(e) = q.reply(q.key_expr().clone(), m).wait() {
                    tracing::warn!("answering a replay query of {}: {e}", q.key_expr());
                    break;
                }
            }
        }
        Err(e) => {
            let _ = q.reply_err(format!("{REFUSED}{e}")).wait();
        }
    }
}

impl<T: Frame> Sink for Publisher<T> {
    type In = T;

    fn write(&mut self, frames: &[T]) -> Result<(), StageError> {
        if frames.is_empty() {
            return Ok(());
        }
        let piece = REPLAY_CHUNK.min(self.capacity / 4).max(1);
        for chunk in frames.chunks(piece) {
            self.keep(chunk)?;
            let at = self.head.load(Ordering::Relaxed);
            let mut msg = Vec::new();
            self.codec.encode(Msg::Data, at, chunk, &mut msg);
            self.data.put(msg).wait().map_err(|e| self.failed(format!("publishing: {e}")))?;
            self.head.store(at + chunk.len() as u64, Ordering::Relaxed);
        }
        Ok(())
    }

    fn finish(&mut self) -> Result<(), StageError> {
        let head = self.head.load(Ordering::Relaxed);
        let started = Instant::now();
        let mut warned = Instant::now();
        let mut end = Vec::new();
        self.codec.encode(Msg::End, head, &[], &mut end);
        loop {
            let waiting = self.unconfirmed(head);
            if waiting.is_empty() {
                break;
            }
            if started.elapsed() > self.linger || magpipe_pipeline::shutdown::requested() {
                self.stop_heartbeat();
                let who: Vec<String> = waiting.iter().map(|(h, n)| format!("{h} (has {n})")).collect();
                return Err(self.failed(format!(
                    "stream `{}`: {} of {head} frames not confirmed within linger_s = {} s; that host's run names what it lacks",
                    self.stream,
                    who.join(", "),
                    self.linger.as_secs_f64()
                )));
            }
            if warned.elapsed() > Duration::from_secs(30) {
                let who: Vec<&str> = waiting.iter().map(|(h, _)| h.as_str()).collect();
                tracing::warn!(stage = %self.stage, stream = %self.stream, "waiting for {} to confirm the end", who.join(", "));
                warned = Instant::now();
            }
            // The end again: a link that dropped may have lost it.
            self.data.put(end.clone()).wait().map_err(|e| self.failed(format!("publishing: {e}")))?;
            std::thread::sleep(HEARTBEAT);
        }
        self.stop_heartbeat();
        tracing::debug!(stage = %self.stage, frames = head, "every subscriber confirmed the end");
        Ok(())
    }

    fn interrupted(&mut self) -> Result<(), StageError> {
        self.stop_heartbeat();
        Ok(())
    }
}

impl<T: Frame> Drop for Publisher<T> {
    fn drop(&mut self) {
        self.stop_heartbeat();
        let _ = self.session.close().wait();
    }
}
