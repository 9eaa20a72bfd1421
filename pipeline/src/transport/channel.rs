//! Batches over a bounded crossbeam channel, for stages run as threads.
//!
//! Exactly once across restarts as over shared memory
//! ([`crate::transport::exactly_once`]): a sender made [`ChannelSender::replaying`]
//! keeps its last frames; a consumer that drops its receiver (a stage
//! thread that failed) is replaced through [`Restarts::receiver`], and the
//! sender starts the new link with a `START` and what it keeps, from which
//! the new receiver delivers only what it does not have. The end of the
//! stream is acknowledged by the consumer once it is done with it: until
//! then a replaying sender stays, to serve a consumer that went before.

use std::time::{Duration, Instant};

use crossbeam_channel::{Receiver, RecvTimeoutError, SendTimeoutError, Sender, bounded, select, unbounded};

use super::exactly_once::{Delivery, NO_SEQ, Resume};
use super::ring::ReplayRing;
use super::{FrameReceiver, FrameSender, HasSeq, OnBatch, Received, Seqs, TransportError};

enum Message<T> {
    /// Begins a link: the stream's first `seq` ([`NO_SEQ`] before any), then
    /// what the sender keeps, then new batches.
    Start(u64),
    Batch(Vec<T>, Seqs),
    End,
}

/// Frames per batch of a replay.
const REPLAY_BATCH: usize = 256;

/// One link to a consumer: its frames, and its acknowledgement of the end.
type Link<T> = (Sender<Message<T>>, Receiver<()>);

/// Where a restarted consumer's link reaches the sender.
type Links<T> = Sender<Link<T>>;

pub struct ChannelSender<T> {
    tx: Sender<Message<T>>,
    /// The consumer's acknowledgement of the end.
    end_ack: Receiver<()>,
    /// The link has had its `START`.
    started: bool,
    /// New links from restarted consumers, newest last.
    links: Receiver<Link<T>>,
    links_tx: Links<T>,
    capacity: usize,
    stream: String,
    consumer_timeout: Duration,
    restart_wait: Duration,
    ring: ReplayRing<T>,
    /// `seq` of the first frame this stream carried.
    stream_first: Option<u64>,
    waits: u64,
}

pub struct ChannelReceiver<T> {
    rx: Receiver<Message<T>>,
    end_ack: Sender<()>,
    end_acked: bool,
    stream: String,
    ended: bool,
    delivery: Delivery,
}

/// Makes the receivers of restarted consumers of one stream (clone it into
/// the thread that restarts them).
pub struct Restarts<T> {
    links: Links<T>,
    capacity: usize,
    stream: String,
}

impl<T> Clone for Restarts<T> {
    fn clone(&self) -> Self {
        Self { links: self.links.clone(), capacity: self.capacity, stream: self.stream.clone() }
    }
}

/// A stream holding at most `capacity` batches in flight. A send waits for
/// room at most `consumer_timeout`, then fails as for a dead consumer
/// (unless the sender is [`ChannelSender::replaying`]).
pub fn stream<T: Copy + Send>(
    name: &str,
    capacity: usize,
    consumer_timeout: Duration,
) -> (ChannelSender<T>, ChannelReceiver<T>) {
    let capacity = capacity.max(1);
    let (tx, rx) = bounded(capacity);
    let (ack_tx, end_ack) = bounded(1);
    let (links_tx, links) = unbounded();
    (
        ChannelSender {
            tx,
            end_ack,
            started: false,
            links,
            links_tx,
            capacity,
            stream: name.into(),
            consumer_timeout,
            restart_wait: Duration::ZERO,
            ring: ReplayRing::new(0),
            stream_first: None,
            waits: 0,
        },
        ChannelReceiver::new(rx, ack_tx, name, Resume::FromStreamStart),
    )
}

impl<T: Copy + Send + HasSeq> ChannelSender<T> {
    /// Keeps the last `frames` frames for a restarted consumer and waits up
    /// to `restart_wait` for one when its consumer is gone or stops reading.
    pub fn replaying(mut self, frames: usize, restart_wait: Duration) -> Self {
        self.ring = ReplayRing::new(frames);
        self.restart_wait = restart_wait;
        self
    }

    /// Where a restarted consumer gets its receiver.
    pub fn restarts(&self) -> Restarts<T> {
        Restarts { links: self.links_tx.clone(), capacity: self.capacity, stream: self.stream.clone() }
    }

    fn gone(&self, frames: &[T]) -> TransportError {
        TransportError::ConsumerGone {
            stream: self.stream.clone(),
            first_seq: frames.first().map_or(0, HasSeq::seq),
            frames: frames.len(),
        }
    }

    /// Starts the link `tx`: `START` and all that is kept, the oldest
    /// first, waiting on a slow consumer until `deadline`.
    fn start(&mut self, (tx, end_ack): Link<T>, deadline: Instant) -> Result<(), SendTimeoutError<Message<T>>> {
        self.tx = tx;
        self.end_ack = end_ack;
        self.started = false;
        self.put_until(Message::Start(self.stream_first.unwrap_or(NO_SEQ)), deadline)?;
        self.started = true;
        let (a, b) = self.ring.as_slices();
        let kept: Vec<Vec<T>> = a.chunks(REPLAY_BATCH).chain(b.chunks(REPLAY_BATCH)).map(<[T]>::to_vec).collect();
        for chunk in kept {
            let seqs = Seqs::of(&chunk);
            self.put_until(Message::Batch(chunk, seqs), deadline)?;
        }
        Ok(())
    }

    fn put(&mut self, m: Message<T>) -> Result<(), SendTimeoutError<Message<T>>> {
        self.waits += u64::from(self.tx.is_full());
        self.tx.send_timeout(m, self.consumer_timeout)
    }

    /// [`ChannelSender::put`], waiting on a consumer that reads slowly until `deadline`.
    fn put_until(&mut self, mut m: Message<T>, deadline: Instant) -> Result<(), SendTimeoutError<Message<T>>> {
        loop {
            match self.put(m) {
                Err(SendTimeoutError::Timeout(back)) if Instant::now() < deadline => m = back,
                done => return done,
            }
        }
    }

    /// Takes the newest link a restarted consumer made, if any.
    fn serve_restarts(&mut self) -> Result<(), TransportError> {
        if let Some(tx) = self.links.try_iter().last() {
            self.restart_on(tx)?;
        }
        Ok(())
    }

    /// Starts `tx`; a consumer that is gone again meanwhile is waited for.
    fn restart_on(&mut self, mut link: Link<T>) -> Result<(), TransportError> {
        let deadline = Instant::now() + self.restart_wait;
        loop {
            match self.start(link, deadline) {
                Ok(()) => return Ok(()),
                Err(SendTimeoutError::Disconnected(_)) => {
                    link = self.next_link(deadline).ok_or_else(|| self.gone(&[]))?;
                }
                Err(SendTimeoutError::Timeout(_)) => return Err(self.gone(&[])),
            }
        }
    }

    /// A restarted consumer's link, waited for until `deadline`.
    fn next_link(&self, deadline: Instant) -> Option<Link<T>> {
        let first = self.links.recv_timeout(deadline.saturating_duration_since(Instant::now())).ok()?;
        Some(self.links.try_iter().last().unwrap_or(first))
    }

    /// Sends `m`, through a restart of the consumer when the sender replays:
    /// a consumer that is gone is waited for (its restart gets `m` with the
    /// replay when `m` is a kept batch); one that is only slow, waited on.
    fn deliver(&mut self, m: Message<T>, kept: bool, frames: &[T]) -> Result<(), TransportError> {
        if !self.started {
            self.put(Message::Start(self.stream_first.unwrap_or(NO_SEQ))).map_err(|_| self.gone(frames))?;
            self.started = true;
        }
        let deadline = Instant::now() + self.restart_wait;
        let mut m = m;
        let mut warned = false;
        loop {
            match self.put(m) {
                Ok(()) => return Ok(()),
                Err(_) if self.ring.capacity() == 0 || Instant::now() >= deadline => return Err(self.gone(frames)),
                Err(SendTimeoutError::Timeout(back)) => {
                    if !warned {
                        warned = true;
                        tracing::warn!(stream = %self.stream, "consumer not reading; waiting for it or its restart");
                    }
                    if let Some(tx) = self.links.try_iter().last() {
                        self.restart_on(tx)?;
                        if kept {
                            return Ok(());
                        }
                    }
                    m = back;
                }
                Err(SendTimeoutError::Disconnected(back)) => {
                    let tx = self.next_link(deadline).ok_or_else(|| self.gone(frames))?;
                    self.restart_on(tx)?;
                    if kept {
                        return Ok(());
                    }
                    m = back;
                }
            }
        }
    }
}

impl<T> Restarts<T> {
    /// The receiver of a restarted consumer that needs what `resume` says;
    /// its link starts at the sender's next send, end, or wait for the end's
    /// acknowledgement.
    pub fn receiver(&self, resume: Resume) -> ChannelReceiver<T> {
        let (tx, rx) = bounded(self.capacity);
        let (ack_tx, ack_rx) = bounded(1);
        // A sender that is gone has ended or failed: the receiver then says so.
        let _ = self.links.send((tx, ack_rx));
        ChannelReceiver::new(rx, ack_tx, &self.stream, resume)
    }
}

impl<T: Copy + Send + HasSeq> FrameSender<T> for ChannelSender<T> {
    fn backpressure_waits(&self) -> u64 {
        self.waits
    }

    /// A channel's consumer end exists from the start.
    fn connect(&mut self, _consumers: usize, _timeout: Duration) -> Result<(), TransportError> {
        Ok(())
    }

    fn send(&mut self, frames: &[T]) -> Result<(), TransportError> {
        if frames.is_empty() {
            return Ok(());
        }
        self.serve_restarts()?;
        self.stream_first.get_or_insert(frames[0].seq());
        // Kept before it is sent: a consumer that dies with it gets it in the replay.
        self.ring.push(frames);
        let kept = self.ring.capacity() >= frames.len();
        self.deliver(Message::Batch(frames.to_vec(), Seqs::of(frames)), kept, frames)
    }

    fn end(&mut self) -> Result<(), TransportError> {
        self.serve_restarts()?;
        self.deliver(Message::End, false, &[])
    }

    /// A replaying sender stays until its consumer acknowledges the end; a
    /// consumer that went before it had read the end is waited for, and its
    /// restart gets the replay and the end. Without replay there is no
    /// restart to serve.
    fn await_consumers(&mut self) -> Result<(), TransportError> {
        if self.ring.capacity() == 0 {
            return Ok(());
        }
        loop {
            let deadline = Instant::now() + self.restart_wait;
            let link = select! {
                recv(self.end_ack) -> ack => match ack {
                    Ok(()) => return Ok(()),
                    // Gone without acknowledging: its restart will ask again.
                    Err(_) => self.next_link(deadline),
                },
                recv(self.links) -> link => link.ok(),
                default(self.restart_wait) => None,
            };
            let link = link.ok_or_else(|| self.gone(&[]))?;
            self.restart_on(link)?;
            self.deliver(Message::End, false, &[])?;
        }
    }
}

impl<T> ChannelReceiver<T> {
    fn new(rx: Receiver<Message<T>>, end_ack: Sender<()>, stream: &str, resume: Resume) -> Self {
        Self {
            rx,
            end_ack,
            end_acked: false,
            stream: stream.into(),
            ended: false,
            delivery: Delivery::new(resume, false),
        }
    }

    fn ack_end(&mut self) {
        if self.ended && !self.end_acked {
            self.end_acked = self.end_ack.try_send(()).is_ok();
        }
    }

    /// Changes where this receiver resumes; only before its first receive.
    pub fn set_resume(&mut self, resume: Resume) {
        self.delivery.set_resume(resume);
    }
}

impl<T: Copy + Send + HasSeq> FrameReceiver<T> for ChannelReceiver<T> {
    fn receive(&mut self, timeout: Duration, on_batch: &mut OnBatch<'_, T>) -> Result<Received, TransportError> {
        if self.ended {
            return Ok(Received::End);
        }
        let first = match self.rx.recv_timeout(timeout) {
            Ok(m) => m,
            Err(RecvTimeoutError::Timeout) => return Ok(Received::Idle),
            Err(RecvTimeoutError::Disconnected) => {
                return Err(TransportError::ProducerGone { stream: self.stream.clone() });
            }
        };
        let lost = |stream: &str, m: super::exactly_once::Missing| TransportError::Lost {
            stream: stream.into(),
            first_seq: m.first_seq,
            last_seq: m.last_seq,
        };
        let mut n = 0;
        for m in std::iter::once(first).chain(self.rx.try_iter()) {
            match m {
                Message::Start(first) => self.delivery.on_start(first).map_err(|m| lost(&self.stream, m))?,
                Message::Batch(b, seqs) => {
                    let first_seq = b.first().map_or(0, HasSeq::seq);
                    let fresh = self.delivery.on_data(&b, first_seq, seqs).map_err(|m| lost(&self.stream, m))?;
                    if !fresh.is_empty() {
                        n += fresh.len();
                        on_batch(fresh, seqs);
                    }
                }
                Message::End if self.delivery.started() => {
                    self.ended = true;
                    break;
                }
                Message::End => {}
            }
        }
        Ok(if n == 0 && self.ended {
            Received::End
        } else if n == 0 {
            Received::Idle
        } else {
            Received::Frames(n)
        })
    }

    fn replayed(&self) -> u64 {
        self.delivery.replayed()
    }

    fn acknowledge_end(&mut self) {
        self.ack_end();
    }
}

/// Dropped once it has read the end, the consumer is done with the stream.
impl<T> Drop for ChannelReceiver<T> {
    fn drop(&mut self) {
        self.ack_end();
    }
}
