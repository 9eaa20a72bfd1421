//! `zenoh-subscribe`: a stream from another host, frame for frame.

use std::collections::VecDeque;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::{Duration, Instant};

use magpipe_pipeline::frames::{Frame, FrameVisitor, with_frame_type};
use magpipe_pipeline::kind::{Kind, ParamContext, ParamProblem, Params, Ports, StageContext};
use magpipe_pipeline::stage::{Source, StageError, StageStats};
use serde::Deserialize;
use zenoh::Wait;

use crate::wire::{Codec, Kind as Msg};
use crate::{HEARTBEAT, Mode, REFUSED, ack_key, data_key, open_session, replay_key};

pub static SUBSCRIBE: Kind<SubscribeParams> = Kind::new(
    "zenoh-subscribe",
    "(feature `zenoh`) the stream another host publishes, of the entry's `output_type`, every frame once and in order, what a dropped link lost asked for again",
    Ports::any_source(),
    run,
);

#[derive(Debug, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct SubscribeParams {
    /// The stream's key on the network, as its publisher has it.
    pub key: String,
    /// `peer` (the default) or `client` (through the router at `endpoint`).
    #[serde(default)]
    pub mode: Mode,
    /// `tcp/ADDRESS:PORT`: the publisher's, or the router's.
    pub endpoint: String,
    /// This host's name, which the publisher waits for.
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
    /// Data messages taken off `data` while a replay is answered: the
    /// replies come through the thread that fills `data`, which blocks
    /// when `data` is full, so it is kept drained.
    set_aside: VecDeque<zenoh::sample::Sample>,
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
        let failed = |message: String| StageError::failed(stage, message);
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
            set_aside: VecDeque::new(),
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
        StageError::failed(self.stage.clone(), message.to_string())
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
        loop {
            self.drain_data()?;
            let reply = match replies.recv_timeout(Duration::from_millis(2)) {
                Ok(Some(reply)) => reply,
                Ok(None) => continue,
                // Every reply is in: the query is over.
                Err(_) => break,
            };
            match reply.result() {
                Ok(sample) => {
                    let msg = sample.payload().to_bytes();
                    if !self.take(&msg, out)? {
                        break;
                    }
                }
                Err(e) => {
                    let why = e.payload().try_to_string().map(|s| s.to_string()).unwrap_or_default();
                    if let Some(why) = why.strip_prefix(REFUSED) {
                        return Err(self.failed(format!(
                            "stream from {}: frames from {from} are lost: {why}. Record the stream on the publishing host and reprocess from there, or raise [network] replay_frames",
                            self.key
                        )));
                    }
                    // Not the publisher's answer (a query that timed out
                    // with the link): what came is kept, the rest asked
                    // for again after the next heartbeat.
                    tracing::info!(stage = %self.stage, from, "a replay query went unanswered ({why}); asking again");
                    break;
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

    /// Moves what `data` holds to `set_aside`.
    fn drain_data(&mut self) -> Result<(), StageError> {
        while let Some(sample) = self.data.try_recv().map_err(|e| self.failed(format!("receiving: {e}")))? {
            self.set_aside.push_back(sample);
        }
        Ok(())
    }

    /// The next data message: one set aside first.
    fn receive(&mut self, timeout: Duration) -> Result<Option<zenoh::sample::Sample>, StageError> {
        match self.set_aside.pop_front() {
            Some(sample) => Ok(Some(sample)),
            None => self.data.recv_timeout(timeout).map_err(|e| self.failed(format!("receiving: {e}"))),
        }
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
            let sample = self.receive(HEARTBEAT / 4)?;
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::publish::{PublishParams, Publisher, WhenFull};
    use magpipe_pipeline::stage::Sink;
    use magpipe_schemas::RawFrame;

    fn frames(seqs: std::ops::Range<u64>) -> Vec<RawFrame> {
        seqs.map(|seq| RawFrame { seq, t_s: seq as f64 * 1e-5, ..Default::default() }).collect()
    }

    /// A subscriber that comes late asks for the frames it missed while the
    /// publisher goes on in batches of one frame: the replies arrive behind
    /// hundreds of live messages. It once stopped reading those while it
    /// waited, Zenoh's receiving thread blocked on their full queue, and the
    /// replay timed out (`frames from 0 are lost: Timeout`, on CI).
    #[test]
    fn a_replay_behind_a_flood_of_live_messages_is_answered_and_nothing_is_lost() {
        let port = std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port();
        let endpoint = format!("tcp/127.0.0.1:{port}");
        let p = PublishParams {
            key: format!("test/flood/{port}"),
            mode: Mode::Peer,
            endpoint: endpoint.clone(),
            subscribers: vec!["ground".into()],
            replay_frames: Some(1 << 17),
            when_full: WhenFull::Wait,
            linger_s: Some(60.0),
        };
        let (early, late) = (65_536, 20_000);
        let mut publisher = Publisher::<RawFrame>::open("uplink", "raw", &p).unwrap();
        publisher.write(&frames(0..early)).unwrap();
        let s = SubscribeParams { key: p.key.clone(), mode: Mode::Peer, endpoint, host: "ground".into() };
        let mut subscriber = Subscriber::<RawFrame>::open("downlink", &s).unwrap();
        let flood = std::thread::spawn(move || {
            for seq in early..early + late {
                publisher.write(&frames(seq..seq + 1)).unwrap();
            }
            publisher.finish().unwrap();
        });
        let (mut got, mut batch) = (Vec::new(), Vec::new());
        let started = Instant::now();
        while subscriber.next_batch(&mut batch).unwrap() {
            got.extend(batch.drain(..).map(|f| f.seq));
            assert!(started.elapsed() < Duration::from_secs(60), "{} frames after 60 s", got.len());
        }
        flood.join().unwrap();
        assert_eq!(got, (0..early + late).collect::<Vec<_>>());
        assert!(subscriber.replayed >= early, "recovered only {}: the test did not replay", subscriber.replayed);
    }
}
