//! Batches through iceoryx2 shared memory, for stages run as processes.
//!
//! Each stream is a publish-subscribe service of `[T]` slices with a
//! [`BatchHeader`], paired with an event service of the same name that wakes
//! the consumer. Every endpoint builds its services through [`ShmStreams`],
//! so creator and openers agree on the settings (the creator fixes them).
//!
//! A stream with several consumers is one single-subscriber link per
//! consumer ([`ShmFanOut`], [`link_name`]).
//!
//! Two iceoryx2 0.10 behaviours lose or stall data unless handled
//! (`shared/notes/crates.md`), and we measured a third:
//!
//! * a publisher that sends before the subscriber's side of the connection
//!   exists loses samples: iceoryx2 silently skips a sample that finds the
//!   queue full while the receiver is not attached
//!   (`NoConnectedReceiverAndBufferIsFull` is ignored in 0.10). So `connect`
//!   waits for the subscriber, calls `update_connections`, then sends empty
//!   `HELLO` probes until the consumer acknowledges one on a reverse event
//!   service: a consumer that has read a sample is attached. (Waiting for
//!   `number_of_subscribers` and `update_connections` alone still lost the
//!   first buffer-full in about one run in four with 8 runs at once.)
//! * a dead subscriber stalls a `RetryUntilDelivered` publisher: the
//!   back-pressure handler gives up on a receiver after
//!   [`ShmOptions::consumer_timeout`] and the send fails with
//!   [`TransportError::ConsumerGone`], naming the frames not delivered.
//! * a node's clean-up of dead nodes at creation can take a live node that is
//!   still starting for dead: it is switched off (see [`ShmStreams::new`]).

use std::fmt::Debug;
use std::time::{Duration, Instant};

use iceoryx2::port::BackpressureAction;
use iceoryx2::port::listener::{Listener, ListenerWaitError};
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::port::update_connections::UpdateConnections;
use iceoryx2::prelude::*;

use super::{FrameReceiver, FrameSender, HasSeq, Received, TransportError};

/// Marks a batch as data or as the end of the stream.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, ZeroCopySend)]
#[repr(C)]
pub struct BatchHeader {
    /// `seq` of the first frame (0 for an end marker).
    pub first_seq: u64,
    /// [`BatchHeader::DATA`] or [`BatchHeader::END`].
    pub kind: u32,
    pub _reserved: u32,
    /// Wall-clock send time, ns since the Unix epoch (for hop latency).
    pub sent_ns: u64,
}

fn wall_ns() -> u64 {
    std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_nanos() as u64).unwrap_or(0)
}

/// Events a consumer sends back to its producer on the link's `ack` service.
const ACK: EventId = EventId::new(1);
/// "I am new (a restart): send me what you still hold."
const REPLAY: EventId = EventId::new(2);
/// "I have read the end of the stream."
const END_ACK: EventId = EventId::new(3);

impl BatchHeader {
    pub const DATA: u32 = 0;
    pub const END: u32 = 1;
    /// A probe sent until every consumer has attached (see `connect`).
    pub const HELLO: u32 = 2;
}

/// Settings shared by every endpoint of a run.
#[derive(Debug, Clone)]
pub struct ShmOptions {
    /// Isolates runs: every file iceoryx2 creates starts with this prefix.
    pub run_id: String,
    /// Largest batch in one sample; longer sends are split.
    pub max_batch: usize,
    /// Batches a subscriber buffers before the publisher waits.
    pub buffer_batches: usize,
    /// How long a publisher retries a full, unresponsive consumer.
    pub consumer_timeout: Duration,
    /// How long a receiver polls before it sleeps on the event (0: sleep at
    /// once, no CPU while idle; a few tens of µs buy low latency at high rates).
    pub spin: Duration,
    /// Batches a sender keeps to replay to a restarted consumer (0: a
    /// consumer that stops reading is an error). More than the consumer's
    /// buffer plus what it holds, so nothing it had not passed on is lost.
    pub replay_batches: usize,
    /// How long a sender waits for a dead consumer to come back.
    pub restart_wait: Duration,
}

impl ShmOptions {
    pub fn new(run_id: &str) -> Self {
        Self {
            run_id: run_id.into(),
            max_batch: 256,
            buffer_batches: 16,
            consumer_timeout: Duration::from_secs(2),
            spin: Duration::ZERO,
            replay_batches: REPLAY_BATCHES,
            restart_wait: Duration::from_secs(60),
        }
    }
}

/// Batches a sender keeps for a restarted consumer by default.
pub const REPLAY_BATCHES: usize = 256;
/// Frames a sender keeps by default: a recorder's open part must fit in it,
/// so a killed recorder gets back everything it had not closed.
pub const REPLAY_FRAMES: u64 = (REPLAY_BATCHES * 256) as u64;

type PubSub<T> = iceoryx2::service::port_factory::publish_subscribe::PortFactory<ipc::Service, [T], BatchHeader>;
type EventFactory = iceoryx2::service::port_factory::event::PortFactory<ipc::Service>;

/// A node of one run, from which stream endpoints are made.
pub struct ShmStreams {
    node: Node<ipc::Service>,
    config: Config,
    opts: ShmOptions,
}

fn shm_err(stream: &str) -> impl Fn(&dyn Debug) -> TransportError + '_ {
    move |e| TransportError::Shm { stream: stream.into(), message: format!("{e:?}") }
}

impl ShmStreams {
    pub fn new(opts: ShmOptions) -> Result<Self, TransportError> {
        // iceoryx2 warns on stderr that it runs without a config file; that is intended.
        set_log_level_from_env_or(LogLevel::Error);
        let mut config = Config::global_config().clone();
        let prefix = format!("mp_{}_", opts.run_id);
        config.global.prefix = FileName::new(prefix.as_bytes()).map_err(|e| shm_err("node")(&e))?;
        // Measured here: with 48 stage processes starting at once, a node's
        // creation-time cleanup took a live, still-starting node for dead and
        // removed its ports; its subscriber's queue went with them (16 batches
        // lost, silently). The launcher cleans up dead nodes once, before any
        // stage starts, instead.
        config.global.node.cleanup_dead_nodes_on_creation = false;
        config.global.node.cleanup_dead_nodes_on_destruction = false;
        let node = NodeBuilder::new().config(&config).create::<ipc::Service>().map_err(|e| shm_err("node")(&e))?;
        Ok(Self { node, config, opts })
    }

    pub fn options(&self) -> &ShmOptions {
        &self.opts
    }

    /// Removes what crashed processes of this run left behind (the ports of
    /// a killed stage, so its restart can take its place).
    pub fn cleanup_dead_nodes(&self) {
        let state = self.node.try_cleanup_dead_nodes();
        if state.cleanups > 0 || state.failed_cleanups > 0 {
            tracing::info!(
                cleaned = state.cleanups,
                failed = state.failed_cleanups,
                "removed the resources of dead stage processes"
            );
        }
    }

    /// A node for a stage process; a restarted one first cleans up after
    /// its dead predecessor.
    pub fn for_stage(opts: ShmOptions) -> Result<Self, TransportError> {
        let s = Self::new(opts)?;
        if std::env::var_os(crate::launcher::RESTART_ENV).is_some() {
            s.cleanup_dead_nodes();
        }
        Ok(s)
    }

    fn services<T: Debug + ZeroCopySend + Copy + 'static>(
        &self,
        stream: &str,
    ) -> Result<(PubSub<T>, EventFactory), TransportError> {
        let err = shm_err(stream);
        let name: ServiceName = format!("magpipe/{stream}").as_str().try_into().map_err(|e| err(&e))?;
        let pubsub = self
            .node
            .service_builder(&name)
            .publish_subscribe::<[T]>()
            .user_header::<BatchHeader>()
            .enable_safe_overflow(false)
            .history_size(0)
            .subscriber_max_buffer_size(self.opts.buffer_batches)
            .subscriber_max_borrowed_samples(2)
            .max_publishers(1)
            .max_subscribers(1)
            .max_nodes(4)
            .open_or_create()
            .map_err(|e| err(&e))?;
        let event = self
            .node
            .service_builder(&name)
            .event()
            .max_notifiers(2)
            .max_listeners(2)
            .max_nodes(4)
            .open_or_create()
            .map_err(|e| err(&e))?;
        Ok((pubsub, event))
    }

    /// The reverse event service on which a consumer acknowledges a `HELLO`.
    fn ack_service(&self, stream: &str) -> Result<EventFactory, TransportError> {
        let err = shm_err(stream);
        let name: ServiceName = format!("magpipe/{stream}/ack").as_str().try_into().map_err(|e| err(&e))?;
        self.node
            .service_builder(&name)
            .event()
            .max_notifiers(2)
            .max_listeners(2)
            .max_nodes(4)
            .open_or_create()
            .map_err(|e| err(&e))
    }

    pub fn sender<T: Debug + ZeroCopySend + Copy + HasSeq + 'static>(
        &self,
        stream: &str,
    ) -> Result<ShmSender<T>, TransportError> {
        self.link_sender(stream, false)
    }

    /// A sender that drops a batch for a consumer whose buffer is full
    /// instead of waiting (an explicit per-stream choice, for a live display).
    pub fn lossy_sender<T: Debug + ZeroCopySend + Copy + HasSeq + 'static>(
        &self,
        stream: &str,
    ) -> Result<ShmSender<T>, TransportError> {
        self.link_sender(stream, true)
    }

    fn link_sender<T: Debug + ZeroCopySend + Copy + HasSeq + 'static>(
        &self,
        stream: &str,
        lossy: bool,
    ) -> Result<ShmSender<T>, TransportError> {
        let err = shm_err(stream);
        let (pubsub, event) = self.services::<T>(stream)?;
        let timeout = self.opts.consumer_timeout;
        let waits = std::sync::Arc::new(std::sync::atomic::AtomicU64::new(0));
        let counter = waits.clone();
        let builder = pubsub.publisher_builder().initial_max_slice_len(self.opts.max_batch);
        let publisher = if lossy {
            builder.backpressure_strategy(BackpressureStrategy::DiscardData).create()
        } else {
            builder
                .backpressure_strategy(BackpressureStrategy::RetryUntilDelivered)
                .set_backpressure_handler(move |info: &iceoryx2::port::BackpressureInfo| {
                    if info.retries == 0 {
                        counter.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                    }
                    if info.elapsed_time < timeout {
                        std::thread::yield_now();
                        BackpressureAction::Retry
                    } else {
                        BackpressureAction::DiscardDataAndFail
                    }
                })
                .create()
        }
        .map_err(|e| err(&e))?;
        let notifier = event.notifier_builder().create().map_err(|e| err(&e))?;
        let acks = self.ack_service(stream)?.listener_builder().create().map_err(|e| err(&e))?;
        Ok(ShmSender {
            publisher,
            notifier,
            acks,
            pubsub,
            stream: stream.into(),
            max_batch: self.opts.max_batch,
            config: self.config.clone(),
            retained: std::collections::VecDeque::new(),
            retain: if lossy { 0 } else { self.opts.replay_batches },
            lossy,
            waits,
            restart_wait: self.opts.restart_wait,
            replay_requested: false,
        })
    }

    pub fn receiver<T: Debug + ZeroCopySend + Copy + 'static>(
        &self,
        stream: &str,
    ) -> Result<ShmReceiver<T>, TransportError> {
        let err = shm_err(stream);
        let (pubsub, event) = self.services::<T>(stream)?;
        let subscriber = pubsub.subscriber_builder().create().map_err(|e| err(&e))?;
        let listener = event.listener_builder().create().map_err(|e| err(&e))?;
        let ack = self.ack_service(stream)?.notifier_builder().create().map_err(|e| err(&e))?;
        if std::env::var_os(crate::launcher::RESTART_ENV).is_some() {
            // A restarted consumer: what its predecessor held in its queue is gone.
            ack.notify_with_custom_event_id(REPLAY).map_err(|e| err(&e))?;
        }
        Ok(ShmReceiver {
            subscriber,
            listener,
            ack,
            stream: stream.into(),
            ended: false,
            spin: self.opts.spin,
            latencies_us: Vec::new(),
        })
    }
}

pub struct ShmSender<T: Debug + ZeroCopySend + 'static> {
    publisher: Publisher<ipc::Service, [T], BatchHeader>,
    notifier: Notifier<ipc::Service>,
    /// Wakes when the consumer acknowledges a `HELLO`.
    acks: Listener<ipc::Service>,
    pubsub: PubSub<T>,
    stream: String,
    max_batch: usize,
    config: Config,
    /// The last batches sent, for a restarted consumer.
    retained: std::collections::VecDeque<Vec<T>>,
    retain: usize,
    restart_wait: Duration,
    /// A restarted consumer asked for a replay (seen while connecting).
    replay_requested: bool,
    /// Batches for a full consumer are dropped, not waited for.
    lossy: bool,
    /// Sends that found the consumer's buffer full (counted by the handler).
    waits: std::sync::Arc<std::sync::atomic::AtomicU64>,
}

impl<T: Debug + ZeroCopySend + Copy + HasSeq + 'static> ShmSender<T> {
    /// Waits until `n` consumers are connected, then connects to them, so the
    /// first batch is not lost (see the module documentation).
    fn wait_for_consumers(&mut self, n: usize, timeout: Duration) -> Result<(), TransportError> {
        let start = Instant::now();
        while self.pubsub.dynamic_config().number_of_subscribers() < n {
            if start.elapsed() > timeout {
                return Err(TransportError::NoConsumer { stream: self.stream.clone(), waited: timeout });
            }
            std::thread::sleep(Duration::from_millis(1));
        }
        self.publisher.update_connections().map_err(|e| shm_err(&self.stream)(&e))?;
        // Only a consumer that has read a HELLO is surely attached: until then
        // iceoryx2 drops a sample that finds the queue full, without an error.
        loop {
            match self.publish(&[], BatchHeader::HELLO) {
                Ok(_) | Err(TransportError::ConsumerGone { .. }) => {}
                Err(e) => return Err(e),
            }
            let mut r = self.replies(Some(Duration::from_millis(20)))?;
            if r.ack {
                // Swallow the acks of earlier probes.
                r.replay |= self.replies(None)?.replay;
                self.replay_requested |= r.replay;
                return Ok(());
            }
            self.replay_requested |= r.replay;
            if start.elapsed() > timeout {
                return Err(TransportError::NoConsumer { stream: self.stream.clone(), waited: timeout });
            }
        }
    }

    /// Sends one sample; returns how many consumers it reached.
    fn publish(&self, frames: &[T], kind: u32) -> Result<usize, TransportError> {
        let gone = || TransportError::ConsumerGone {
            stream: self.stream.clone(),
            first_seq: frames.first().map(HasSeq::seq).unwrap_or(0),
            frames: frames.len(),
        };
        let mut sample = self.publisher.loan_slice_uninit(frames.len()).map_err(|e| shm_err(&self.stream)(&e))?;
        *sample.user_header_mut() = BatchHeader {
            first_seq: frames.first().map(HasSeq::seq).unwrap_or(0),
            kind,
            _reserved: 0,
            sent_ns: wall_ns(),
        };
        let sample = sample.write_from_slice(frames);
        let recipients = sample.send().map_err(|_| gone())?;
        self.notifier.notify().map_err(|e| shm_err(&self.stream)(&e))?;
        Ok(recipients)
    }
}

impl<T: Debug + ZeroCopySend + Copy + HasSeq + 'static> FrameSender<T> for ShmSender<T> {
    fn backpressure_waits(&self) -> u64 {
        self.waits.load(std::sync::atomic::Ordering::Relaxed)
    }

    fn connect(&mut self, consumers: usize, timeout: Duration) -> Result<(), TransportError> {
        self.wait_for_consumers(consumers, timeout)
    }

    fn send(&mut self, frames: &[T]) -> Result<(), TransportError> {
        self.serve_replay_request()?;
        for chunk in frames.chunks(self.max_batch) {
            self.publish_or_recover(chunk, BatchHeader::DATA)?;
            if self.retain > 0 {
                if self.retained.len() == self.retain {
                    self.retained.pop_front();
                }
                self.retained.push_back(chunk.to_vec());
            }
        }
        Ok(())
    }

    fn end(&mut self) -> Result<(), TransportError> {
        self.serve_replay_request()?;
        if self.lossy {
            // Data may be dropped on a lossy link, the end of the stream may not.
            let start = Instant::now();
            while self.publish(&[], BatchHeader::END)? == 0 {
                if start.elapsed() > self.restart_wait {
                    return Err(TransportError::ConsumerGone { stream: self.stream.clone(), first_seq: 0, frames: 0 });
                }
                std::thread::sleep(Duration::from_millis(5));
            }
            return Ok(());
        }
        self.publish_or_recover(&[], BatchHeader::END)?;
        // Stay until the consumer has read the end: if it dies first, its
        // restart asks for a replay, and only a live producer can answer.
        let start = Instant::now();
        loop {
            let r = self.replies(Some(Duration::from_millis(100)))?;
            if r.end_ack && !r.replay {
                return Ok(());
            }
            if r.replay {
                tracing::warn!(stream = %self.stream, "a restarted consumer connected after the end; replaying {} batches and the end", self.retained.len());
                self.wait_for_consumers(1, self.restart_wait)?;
                self.replay()?;
                self.publish_or_recover(&[], BatchHeader::END)?;
            }
            if start.elapsed() > self.restart_wait {
                return Err(TransportError::ConsumerGone { stream: self.stream.clone(), first_seq: 0, frames: 0 });
            }
        }
    }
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

impl<T: Debug + ZeroCopySend + Copy + HasSeq + 'static> ShmSender<T> {
    /// The consumer's replies: waiting up to `wait`, or only what is there.
    fn replies(&self, wait: Option<Duration>) -> Result<Replies, TransportError> {
        let mut r = Replies::default();
        let result = match wait {
            Some(t) => self.acks.timed_wait(|e| r.note(e.id), t),
            None => self.acks.try_wait(|e| r.note(e.id)),
        };
        match result {
            // A signal (a shutdown request) woke the wait: nothing was said.
            Ok(_) | Err(ListenerWaitError::InterruptSignal) => Ok(r),
            Err(e) => Err(shm_err(&self.stream)(&e)),
        }
    }

    /// A restarted consumer asked for what this sender still holds: make
    /// sure it is attached, then replay.
    fn serve_replay_request(&mut self) -> Result<(), TransportError> {
        if self.retain == 0 {
            return Ok(());
        }
        let replay = self.replay_requested || self.replies(None)?.replay;
        self.replay_requested = false;
        if replay {
            tracing::warn!(stream = %self.stream, "a restarted consumer connected; replaying {} batches", self.retained.len());
            self.wait_for_consumers(1, self.restart_wait)?;
            self.replay()?;
        }
        Ok(())
    }

    fn replay(&mut self) -> Result<(), TransportError> {
        for i in 0..self.retained.len() {
            let batch = std::mem::take(&mut self.retained[i]);
            let sent = self.publish(&batch, BatchHeader::DATA);
            self.retained[i] = batch;
            sent?;
        }
        tracing::info!(stream = %self.stream, "replayed {} batches", self.retained.len());
        Ok(())
    }

    fn publish_or_recover(&mut self, frames: &[T], kind: u32) -> Result<(), TransportError> {
        loop {
            match self.publish(frames, kind) {
                Ok(_) => return Ok(()),
                Err(TransportError::ConsumerGone { .. }) if self.retain > 0 => self.recover(frames)?,
                Err(e) => return Err(e),
            }
        }
    }

    /// The consumer stopped reading: clean up after it if it died, wait for
    /// it (or its restart) to connect, then replay the retained batches; the
    /// consumer drops what it already had by `seq`.
    fn recover(&mut self, pending: &[T]) -> Result<(), TransportError> {
        tracing::warn!(stream = %self.stream, "consumer not reading; waiting for it or its restart, then replaying {} batches", self.retained.len());
        let _ = Node::<ipc::Service>::list(&self.config, |state| {
            if let NodeState::Dead(dead) = state {
                let _ = dead.try_remove_stale_resources();
            }
            CallbackProgression::Continue
        });
        self.wait_for_consumers(1, self.restart_wait).map_err(|_| TransportError::ConsumerGone {
            stream: self.stream.clone(),
            first_seq: pending.first().map(HasSeq::seq).unwrap_or(0),
            frames: pending.len(),
        })?;
        self.replay()
    }
}

/// The name of the link that carries `stream` to one `consumer`.
pub fn link_name(stream: &str, consumer: &str) -> String {
    format!("{stream}/{consumer}")
}

/// A stream with several consumers: one single-subscriber link each.
///
/// Measured here: with two subscribers on one service, one in four
/// concurrent runs lost one batch (the 16th, as the subscriber buffer
/// filled) on one of the two subscribers, silently, under
/// `RetryUntilDelivered`; with a link per consumer, none did.
pub struct ShmFanOut<T: Debug + ZeroCopySend + 'static> {
    links: Vec<ShmSender<T>>,
}

impl ShmStreams {
    /// A sender of `stream` to each of `consumers` (stage names); `lossy`
    /// drops batches for a consumer that falls behind instead of waiting.
    pub fn fan_out<T: Debug + ZeroCopySend + Copy + HasSeq + 'static>(
        &self,
        stream: &str,
        consumers: &[String],
        lossy: bool,
    ) -> Result<ShmFanOut<T>, TransportError> {
        let links =
            consumers.iter().map(|c| self.link_sender(&link_name(stream, c), lossy)).collect::<Result<_, _>>()?;
        Ok(ShmFanOut { links })
    }
}

impl<T: Debug + ZeroCopySend + Copy + HasSeq + 'static> FrameSender<T> for ShmFanOut<T> {
    /// Each link has exactly one consumer; `_consumers` is implied by the links.
    fn connect(&mut self, _consumers: usize, timeout: Duration) -> Result<(), TransportError> {
        self.links.iter_mut().try_for_each(|l| l.connect(1, timeout))
    }

    fn send(&mut self, frames: &[T]) -> Result<(), TransportError> {
        self.links.iter_mut().try_for_each(|l| l.send(frames))
    }

    fn end(&mut self) -> Result<(), TransportError> {
        self.links.iter_mut().try_for_each(|l| l.end())
    }

    fn backpressure_waits(&self) -> u64 {
        self.links.iter().map(|l| l.backpressure_waits()).sum()
    }
}

pub struct ShmReceiver<T: Debug + ZeroCopySend + 'static> {
    subscriber: Subscriber<ipc::Service, [T], BatchHeader>,
    listener: Listener<ipc::Service>,
    ack: Notifier<ipc::Service>,
    stream: String,
    ended: bool,
    spin: Duration,
    /// Send-to-delivery time of batches since the last `take_latencies_us`.
    latencies_us: Vec<f64>,
}

/// Latency samples kept between two reports (one per batch).
const MAX_LATENCY_SAMPLES: usize = 1 << 16;

impl<T: Debug + ZeroCopySend + Copy + 'static> ShmReceiver<T> {
    fn drain(&mut self, on_batch: &mut dyn FnMut(&[T])) -> Result<usize, TransportError> {
        let mut n = 0;
        while !self.ended {
            let Some(sample) = self.subscriber.receive().map_err(|e| shm_err(&self.stream)(&e))? else {
                break;
            };
            match sample.user_header().kind {
                BatchHeader::END => {
                    self.ended = true;
                    self.ack.notify_with_custom_event_id(END_ACK).map_err(|e| shm_err(&self.stream)(&e))?;
                }
                BatchHeader::HELLO => {
                    self.ack.notify_with_custom_event_id(ACK).map_err(|e| shm_err(&self.stream)(&e))?;
                }
                _ => {
                    n += sample.payload().len();
                    let sent = sample.user_header().sent_ns;
                    on_batch(sample.payload());
                    if self.latencies_us.len() < MAX_LATENCY_SAMPLES {
                        self.latencies_us.push(wall_ns().saturating_sub(sent) as f64 / 1e3);
                    }
                }
            }
        }
        Ok(n)
    }
}

impl<T: Debug + ZeroCopySend + Copy + 'static> FrameReceiver<T> for ShmReceiver<T> {
    fn take_latencies_us(&mut self, out: &mut Vec<f64>) {
        out.append(&mut self.latencies_us);
    }

    fn receive(&mut self, timeout: Duration, on_batch: &mut dyn FnMut(&[T])) -> Result<Received, TransportError> {
        let mut n = self.drain(on_batch)?;
        if n == 0 && !self.ended && !self.spin.is_zero() {
            let until = Instant::now() + self.spin;
            while n == 0 && !self.ended && Instant::now() < until {
                std::hint::spin_loop();
                n = self.drain(on_batch)?;
            }
        }
        if n == 0 && !self.ended {
            // Notifications that came before this call are counted, so none is missed.
            match self.listener.timed_wait(|_| {}, timeout) {
                // A signal (a shutdown request) woke the wait: the stage decides what it means.
                Ok(_) | Err(ListenerWaitError::InterruptSignal) => {}
                Err(e) => return Err(shm_err(&self.stream)(&e)),
            }
            n = self.drain(on_batch)?;
        }
        // Drain the notifications of what was just read: the listener is level-triggered.
        let _ = self.listener.try_wait(|_| {});
        Ok(match (n, self.ended) {
            (0, true) => Received::End,
            (0, false) => Received::Idle,
            (n, _) => Received::Frames(n),
        })
    }
}
