//! The producing end of a stream: a link per consumer, the handshake, the
//! replay of what it keeps to a restarted consumer.

use std::fmt::Debug;
use std::time::{Duration, Instant};

use iceoryx2::port::listener::{Listener, ListenerWaitError};
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::update_connections::UpdateConnections;
use iceoryx2::prelude::*;

use super::protocol::{ACK, BatchHeader, END_ACK, REPLAY};
use super::{PubSub, remove_dead_nodes, shm_err, stopping_wait};
use crate::transport::exactly_once::NO_SEQ;
use crate::transport::ring::ReplayRing;
use crate::transport::{FrameSender, HasSeq, Seqs, TransportError, send_through_batch};

/// One link of a stream to one consumer.
pub(super) struct Link<T: Debug + ZeroCopySend + 'static> {
    pub(super) publisher: Publisher<ipc::Service, [T], BatchHeader>,
    pub(super) notifier: Notifier<ipc::Service>,
    /// The consumer's answers (`ACK`, `REPLAY`, `END_ACK`).
    pub(super) acks: Listener<ipc::Service>,
    pub(super) pubsub: PubSub<T>,
    pub(super) name: String,
    /// Batches for a full consumer are dropped, not waited for.
    pub(super) lossy: bool,
    /// Sends that found the consumer's buffer full (counted by the handler).
    pub(super) waits: std::sync::Arc<std::sync::atomic::AtomicU64>,
    /// A restarted consumer asked for a replay (seen while connecting).
    pub(super) replay_requested: bool,
}

/// What a consumer said back on the link's `ack` service.
#[derive(Debug, Default)]
struct Replies {
    ack: bool,
    replay: bool,
    end_ack: bool,
}

impl Replies {
    fn note(&mut self, id: EventId) {
        self.ack |= id == ACK;
        self.replay |= id == REPLAY;
        self.end_ack |= id == END_ACK;
    }
}

impl<T: Debug + ZeroCopySend + Copy + HasSeq + 'static> Link<T> {
    /// Sends one sample; returns how many consumers it reached.
    fn publish(&self, frames: &[T], kind: u32, first_seq: u64) -> Result<usize, TransportError> {
        let gone = || TransportError::ConsumerGone {
            stream: self.name.clone(),
            first_seq: frames.first().map(HasSeq::seq).unwrap_or(0),
            frames: frames.len(),
        };
        let mut sample = self.publisher.loan_slice_uninit(frames.len()).map_err(|e| shm_err(&self.name, e))?;
        *sample.user_header_mut() = BatchHeader::new(kind, first_seq, Seqs::of(frames));
        let sample = sample.write_from_slice(frames);
        let recipients = sample.send().map_err(|_| gone())?;
        self.notifier.notify().map_err(|e| shm_err(&self.name, e))?;
        Ok(recipients)
    }

    /// Sends data (or a marker) that the consumer must get: reaching nobody
    /// means the consumer's port is gone (it died and its restart cleaned
    /// up), and the sender must stop until it is back, or it would run on
    /// past what its ring can replay.
    fn publish_data(&self, frames: &[T], kind: u32, first_seq: u64) -> Result<usize, TransportError> {
        match self.publish(frames, kind, first_seq)? {
            0 if !self.lossy => Err(TransportError::ConsumerGone {
                stream: self.name.clone(),
                first_seq: frames.first().map(HasSeq::seq).unwrap_or(0),
                frames: frames.len(),
            }),
            n => Ok(n),
        }
    }

    /// The consumer's replies: waiting up to `wait`, or only what is there.
    fn replies(&mut self, wait: Option<Duration>) -> Result<Replies, TransportError> {
        let mut r = Replies::default();
        let result = match wait {
            Some(t) => self.acks.timed_wait(|e| r.note(e.id), t),
            None => self.acks.try_wait(|e| r.note(e.id)),
        };
        match result {
            // A signal (a shutdown request) woke the wait: nothing was said.
            Ok(_) | Err(ListenerWaitError::InterruptSignal) => {}
            Err(e) => return Err(shm_err(&self.name, e)),
        }
        self.replay_requested |= r.replay;
        Ok(r)
    }

    /// Waits until the consumer is connected and has read a `HELLO`, so the
    /// next sample is not lost (see the module documentation).
    fn handshake(&mut self, timeout: Duration, config: &Config) -> Result<(), TransportError> {
        let start = Instant::now();
        let mut warned = Instant::now();
        let timeout = stopping_wait(timeout);
        let none = |name: &str| TransportError::NoConsumer { stream: name.into(), waited: timeout };
        while self.pubsub.dynamic_config().number_of_subscribers() < 1 {
            if start.elapsed() > timeout {
                return Err(none(&self.name));
            }
            std::thread::sleep(Duration::from_millis(1));
        }
        self.publisher.update_connections().map_err(|e| shm_err(&self.name, e))?;
        loop {
            match self.publish(&[], BatchHeader::HELLO, 0) {
                Ok(_) | Err(TransportError::ConsumerGone { .. }) => {}
                Err(e) => return Err(e),
            }
            if self.replies(Some(Duration::from_millis(20)))?.ack {
                // Swallow the acks of earlier probes.
                self.replies(None)?;
                return Ok(());
            }
            if start.elapsed() > timeout {
                // Still attached once dead processes are cleaned up: the
                // consumer lives (stopped, or slow) — back-pressure, not a
                // death: wait on, unless the run is stopping.
                remove_dead_nodes(config);
                if crate::shutdown::requested() || self.pubsub.dynamic_config().number_of_subscribers() < 1 {
                    return Err(none(&self.name));
                }
                if warned.elapsed() > Duration::from_secs(30) {
                    warned = Instant::now();
                    tracing::warn!(stream = %self.name, waited_s = start.elapsed().as_secs(), "the consumer is alive but not reading (stopped?); waiting for it");
                }
            }
        }
    }
}

/// The producing end of a stream: one link per consumer and the frames
/// kept for a restarted consumer.
pub struct ShmSender<T: Debug + ZeroCopySend + 'static> {
    pub(super) links: Vec<Link<T>>,
    pub(super) max_batch: usize,
    pub(super) config: Config,
    /// The last frames sent, for a restarted consumer.
    pub(super) ring: ReplayRing<T>,
    /// `seq` of the first frame this stream carried.
    pub(super) stream_first: Option<u64>,
    pub(super) restart_wait: Duration,
    /// When the consumers' answers were last looked at.
    pub(super) replies_checked: Instant,
}

/// How often a sending producer looks for a restarted consumer's request:
/// a look is a system call, and until it is served the consumer only
/// ignores what it gets.
const REPLY_CHECK: Duration = Duration::from_millis(1);

impl<T: Debug + ZeroCopySend + Copy + HasSeq + 'static> ShmSender<T> {
    /// Serves restarted consumers' requests, at most every [`REPLY_CHECK`].
    fn serve_replay_requests(&mut self) -> Result<(), TransportError> {
        if self.replies_checked.elapsed() >= REPLY_CHECK {
            for i in 0..self.links.len() {
                self.serve_replay_request(i)?;
            }
            self.replies_checked = Instant::now();
        }
        Ok(())
    }

    /// Connects link `i` (again): handshake, `START`, the whole ring. A
    /// consumer that vanishes meanwhile is waited for, up to `restart_wait`.
    fn start_link(&mut self, i: usize, timeout: Duration) -> Result<(), TransportError> {
        let deadline = Instant::now() + timeout;
        loop {
            let left = deadline.saturating_duration_since(Instant::now());
            self.links[i].handshake(left, &self.config)?;
            self.links[i].replay_requested = false;
            match self.start_and_replay(i) {
                Ok(()) => return Ok(()),
                Err(TransportError::ConsumerGone { .. }) if Instant::now() < deadline => continue,
                Err(e) => return Err(e),
            }
        }
    }

    fn start_and_replay(&self, i: usize) -> Result<(), TransportError> {
        let link = &self.links[i];
        link.publish_data(&[], BatchHeader::START, self.stream_first.unwrap_or(NO_SEQ))?;
        if !self.ring.is_empty() {
            let (a, b) = self.ring.as_slices();
            for chunk in a.chunks(self.max_batch).chain(b.chunks(self.max_batch)) {
                link.publish_data(chunk, BatchHeader::DATA, chunk[0].seq())?;
            }
            let from_seq = self.ring.oldest().map(HasSeq::seq);
            tracing::info!(stream = %link.name, frames = self.ring.len(), from_seq, "replayed to a restarted consumer");
        }
        Ok(())
    }

    /// Whether a consumer that stops reading is waited for and replayed to.
    fn replays(&self) -> bool {
        self.ring.capacity() > 0
    }

    /// A restarted consumer asked to be connected again.
    fn serve_replay_request(&mut self, i: usize) -> Result<(), TransportError> {
        if self.links[i].replay_requested || self.links[i].replies(None)?.replay {
            tracing::info!(stream = %self.links[i].name, "a restarted consumer connected");
            self.start_link(i, self.restart_wait)?;
        }
        Ok(())
    }

    fn publish_or_recover(&mut self, i: usize, frames: &[T], kind: u32) -> Result<(), TransportError> {
        loop {
            let first = frames.first().map(HasSeq::seq).unwrap_or(0);
            match self.links[i].publish_data(frames, kind, first) {
                Ok(_) => return Ok(()),
                Err(TransportError::ConsumerGone { .. }) if !self.links[i].lossy && self.replays() => {
                    self.recover(i, frames)?
                }
                Err(e) => return Err(e),
            }
        }
    }

    /// The consumer stopped reading: clean up after it if it died, wait for
    /// it (or its restart) and connect it again, with the replay.
    fn recover(&mut self, i: usize, pending: &[T]) -> Result<(), TransportError> {
        tracing::warn!(stream = %self.links[i].name, "consumer not reading; waiting for it or its restart");
        remove_dead_nodes(&self.config);
        self.start_link(i, self.restart_wait).map_err(|_| TransportError::ConsumerGone {
            stream: self.links[i].name.clone(),
            first_seq: pending.first().map(HasSeq::seq).unwrap_or(0),
            frames: pending.len(),
        })
    }
}

impl<T: Debug + ZeroCopySend + Copy + magpipe_schemas::Record> FrameSender<T> for ShmSender<T> {
    fn backpressure_waits(&self) -> u64 {
        self.links.iter().map(|l| l.waits.load(std::sync::atomic::Ordering::Relaxed)).sum()
    }

    /// Each link has exactly one consumer; `_consumers` is implied by the links.
    fn connect(&mut self, _consumers: usize, timeout: Duration) -> Result<(), TransportError> {
        (0..self.links.len()).try_for_each(|i| self.start_link(i, timeout))
    }

    fn send(&mut self, frames: &[T]) -> Result<(), TransportError> {
        self.serve_replay_requests()?;
        for chunk in frames.chunks(self.max_batch) {
            self.stream_first.get_or_insert(chunk[0].seq());
            for i in 0..self.links.len() {
                self.publish_or_recover(i, chunk, BatchHeader::DATA)?;
            }
            self.ring.push(chunk);
        }
        Ok(())
    }

    /// Each range is written into a sample loaned from the first link's
    /// publisher; the other links and the replay ring copy from it, and the
    /// sample itself goes to the first link last (had its consumer gone, the
    /// ring then holds the range for its restart).
    fn send_into(
        &mut self,
        n: usize,
        fill: &mut dyn FnMut(std::ops::Range<usize>, &mut [T]) -> bool,
    ) -> Result<(), TransportError>
    where
        T: Default + Clone,
    {
        if self.links.is_empty() {
            // A stream nobody reads: there is no memory to lend.
            return send_through_batch(self, n, fill);
        }
        self.serve_replay_requests()?;
        let mut from = 0;
        while from < n {
            let range = from..(from + self.max_batch).min(n);
            from = range.end;
            let name = self.links[0].name.clone();
            let mut sample = self.links[0].publisher.loan_slice_uninit(range.len()).map_err(|e| shm_err(&name, e))?;
            let slots = sample.payload_mut();
            // SAFETY: the loaned memory holds frames: the data segment is
            // zero-filled when it is made, all-zero bytes are a `T`
            // (`Record`'s contract), and only whole `T`s are written into
            // it. So it is lent as frames to be overwritten without being
            // set first (a pass over cold shared memory less per batch:
            // ~20 % of the CPU of the 5-process chain, measured with perf).
            let slots = unsafe { std::slice::from_raw_parts_mut(slots.as_mut_ptr().cast::<T>(), slots.len()) };
            if !fill(range, slots) {
                return Ok(());
            }
            // SAFETY: every slot holds a `T` (above), now those `fill` wrote.
            let mut sample = unsafe { sample.assume_init() };
            let first = sample.payload()[0].seq();
            self.stream_first.get_or_insert(first);
            for i in 1..self.links.len() {
                self.publish_or_recover(i, sample.payload(), BatchHeader::DATA)?;
            }
            self.ring.push(sample.payload());
            // The frames were just written here: checking them costs this core little.
            *sample.user_header_mut() = BatchHeader::new(BatchHeader::DATA, first, Seqs::of(sample.payload()));
            let len = sample.payload().len();
            let lossy = self.links[0].lossy;
            let delivered = match sample.send() {
                Ok(r) => {
                    self.links[0].notifier.notify().map_err(|e| shm_err(&name, e))?;
                    r > 0 || lossy
                }
                Err(_) => false,
            };
            if !delivered {
                if lossy || !self.replays() {
                    return Err(TransportError::ConsumerGone { stream: name, first_seq: first, frames: len });
                }
                // The ring holds this range: the restarted consumer gets it with the replay.
                self.recover(0, &[])?;
            }
        }
        Ok(())
    }

    fn end(&mut self) -> Result<(), TransportError> {
        for i in 0..self.links.len() {
            self.serve_replay_request(i)?;
            if self.links[i].lossy {
                // Data may be dropped on a lossy link, the end of the stream may not.
                let start = Instant::now();
                while self.links[i].publish(&[], BatchHeader::END, 0)? == 0 {
                    if start.elapsed() > self.restart_wait {
                        return Err(TransportError::ConsumerGone {
                            stream: self.links[i].name.clone(),
                            first_seq: 0,
                            frames: 0,
                        });
                    }
                    std::thread::sleep(Duration::from_millis(5));
                }
                continue;
            }
            self.publish_or_recover(i, &[], BatchHeader::END)?;
        }
        Ok(())
    }

    /// Stays until every consumer has read the end: if one dies first, its
    /// restart asks for a replay, and only a live producer can answer.
    fn await_consumers(&mut self) -> Result<(), TransportError> {
        let start = Instant::now();
        let mut pending: Vec<usize> = (0..self.links.len()).filter(|&i| !self.links[i].lossy).collect();
        while !pending.is_empty() {
            let mut still = Vec::new();
            for i in pending {
                let r = self.links[i].replies(Some(Duration::from_millis(20)))?;
                if self.links[i].replay_requested {
                    tracing::info!(stream = %self.links[i].name, "a restarted consumer connected after the end");
                    self.start_link(i, self.restart_wait)?;
                    self.publish_or_recover(i, &[], BatchHeader::END)?;
                    still.push(i);
                } else if !r.end_ack {
                    still.push(i);
                }
            }
            pending = still;
            if !pending.is_empty() && start.elapsed() > stopping_wait(self.restart_wait) {
                return Err(TransportError::ConsumerGone {
                    stream: self.links[pending[0]].name.clone(),
                    first_seq: 0,
                    frames: 0,
                });
            }
        }
        Ok(())
    }
}
