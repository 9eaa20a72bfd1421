//! Batches through iceoryx2 shared memory, for stages run as processes.
//!
//! Each stream is a publish-subscribe service of `[T]` slices with a
//! [`BatchHeader`], paired with an event service of the same name that wakes
//! the consumer. Every endpoint builds its services through [`ShmStreams`],
//! so creator and openers agree on the settings (the creator fixes them).
//!
//! A stream with several consumers is one single-subscriber link per
//! consumer ([`ShmStreams::fan_out`], [`link_name`]); the links share one
//! replay buffer.
//!
//! # Exactly once across restarts
//!
//! A sender keeps the last frames it sent (a ring counted in frames,
//! whatever the batch sizes; how many: [`Keep`]). Every (re)connection of
//! a link is the same handshake: `HELLO` probes until the consumer answers,
//! then a `START` marker carrying the first `seq` the stream ever had, then
//! the whole ring, then new batches. A consumer ignores data that reaches it
//! before a `START` (it is in the ring), so the replay always comes before
//! any new batch. After each `START` the consumer skips what it already has
//! and checks that the first frame it keeps is the one it needs
//! ([`Resume`]); if the ring no longer holds it, the receive fails with
//! [`TransportError::Lost`] naming the stream and the missing range — never a
//! silent skip.
//!
//! Four iceoryx2 0.10 behaviours lose or stall data unless handled
//! (`docs/engine.md`):
//!
//! * a publisher that sends before the subscriber's side of the connection
//!   exists loses samples: iceoryx2 silently skips a sample that finds the
//!   queue full while the receiver is not attached
//!   (`NoConnectedReceiverAndBufferIsFull` is ignored: iceoryx2 0.10.0,
//!   `iceoryx2/src/port/details/sender.rs`, the delivery loop's match, "it is
//!   no failure when we skip delivering data"). Only a consumer that has
//!   answered a `HELLO` is surely attached.
//! * a dead subscriber stalls a `RetryUntilDelivered` publisher: the
//!   back-pressure handler gives up on a receiver after
//!   [`ShmOptions::consumer_timeout`]; the sender then waits for the
//!   consumer's restart and replays, or fails with
//!   [`TransportError::ConsumerGone`], naming the frames not delivered.
//! * a node's clean-up of dead nodes at creation can take a live node that is
//!   still starting for dead: it is switched off (see [`ShmStreams::new`]).
//! * a process killed while creating a service leaves it half made for
//!   everyone: the launcher creates every link's services first
//!   ([`HeldServices`]).

use std::cell::RefCell;
use std::fmt::Debug;
use std::rc::Rc;
use std::time::{Duration, Instant};

use iceoryx2::port::BackpressureAction;
use iceoryx2::port::listener::{Listener, ListenerWaitError};
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::port::update_connections::UpdateConnections;
use iceoryx2::prelude::*;

use super::ring::ReplayRing;
use super::{FrameReceiver, FrameSender, HasSeq, OnBatch, Received, Seqs, TransportError};

/// Marks a batch as data, a connection's start, or the end of the stream.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, ZeroCopySend)]
#[repr(C)]
pub struct BatchHeader {
    /// `seq` of the first frame; for `START`, the first `seq` the stream
    /// ever carried ([`NO_SEQ`] while it has carried none).
    pub first_seq: u64,
    /// [`BatchHeader::DATA`], [`BatchHeader::END`], [`BatchHeader::HELLO`]
    /// or [`BatchHeader::START`].
    pub kind: u32,
    /// [`BatchHeader::CONSECUTIVE`] or 0.
    pub flags: u32,
    /// Wall-clock send time, ns since the Unix epoch (for hop latency).
    pub sent_ns: u64,
}

/// "No frame yet" in a `START` marker.
pub const NO_SEQ: u64 = u64::MAX;

fn wall_ns() -> u64 {
    std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_nanos() as u64).unwrap_or(0)
}

/// Events a consumer sends back to its producer on the link's `ack` service.
const ACK: EventId = EventId::new(1);
/// "I am new (a restart): connect me again and replay what you hold."
const REPLAY: EventId = EventId::new(2);
/// "I have read the end of the stream."
const END_ACK: EventId = EventId::new(3);

impl BatchHeader {
    pub const DATA: u32 = 0;
    pub const END: u32 = 1;
    /// A probe sent until the consumer has attached (see `handshake`).
    pub const HELLO: u32 = 2;
    /// Begins a connection: the replay and new batches follow.
    pub const START: u32 = 3;
    /// In `flags`: the frames' `seq`s are consecutive ([`Seqs::Consecutive`]).
    pub const CONSECUTIVE: u32 = 1;

    fn new(kind: u32, first_seq: u64, seqs: Seqs) -> Self {
        let flags = if seqs == Seqs::Consecutive { Self::CONSECUTIVE } else { 0 };
        Self { first_seq, kind, flags, sent_ns: wall_ns() }
    }

    fn seqs(&self) -> Seqs {
        if self.flags & Self::CONSECUTIVE != 0 { Seqs::Consecutive } else { Seqs::Unchecked }
    }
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
    /// Frames a sender of a recorded stream ([`Keep::Recorded`]) keeps to
    /// replay to a restarted consumer (0: none; a consumer that stops
    /// reading is an error). Memory: this many frames per stream, shared by
    /// its consumers.
    pub replay_frames: usize,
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
            replay_frames: REPLAY_FRAMES,
            restart_wait: Duration::from_secs(60),
        }
    }

    /// Frames a consumer can hold that it has not made durable: its queue,
    /// the batch in hand and the samples it borrows. A recorder's open part
    /// plus this must fit in the replay buffer.
    pub fn in_flight_frames(&self) -> usize {
        (self.buffer_batches + 3) * self.max_batch
    }
}

/// Frames the sender of a recorded stream keeps for a restarted consumer by
/// default (4.7 MB of raw frames, 6.8 MB of corrected frames per stream).
/// Enough for a recorder's open part and what is in flight; a stage that
/// needs more of its input reads the input's recording back. Measured
/// (`cargo bench -p magpipe-pipeline --bench chain`): copying every batch
/// into a buffer of 2¹⁵ frames on every stream cost the 5-process chain a
/// third of its throughput (6.7 M against 9.8 M frames/s with in-flight
/// buffers, [`Keep::InFlight`]): it is streamed through memory, and one
/// that fits the caches costs less.
pub const REPLAY_FRAMES: usize = 1 << 15;

type PubSub<T> = iceoryx2::service::port_factory::publish_subscribe::PortFactory<ipc::Service, [T], BatchHeader>;
type EventFactory = iceoryx2::service::port_factory::event::PortFactory<ipc::Service>;

/// A node of one run, from which stream endpoints are made.
pub struct ShmStreams {
    node: Node<ipc::Service>,
    config: Config,
    opts: ShmOptions,
}

fn shm_err(stream: &str, source: impl std::error::Error + Send + Sync + 'static) -> TransportError {
    TransportError::Shm { stream: stream.into(), source: Box::new(source) }
}

/// Once the run is stopping, a dead consumer is not waited for long: its
/// restart will not come.
fn stopping_wait(wait: Duration) -> Duration {
    if crate::shutdown::requested() { wait.min(Duration::from_secs(3)) } else { wait }
}

/// Whether this process is a restart of a stage that died.
fn restarted() -> bool {
    crate::env::restart_number() > 0
}

/// Nodes on one link's services: the launcher, its producer and consumer,
/// and their restarts while a dead predecessor is still registered.
const MAX_NODES: usize = 8;

/// The services of every link of a run, created by the launcher before any
/// stage starts and held until the run ends. A process killed while
/// creating a service leaves it half made, and iceoryx2 then refuses every
/// later open with `HangsInCreation` (0.10.0: `service/builder/mod.rs`, the
/// open loop waits `creation_timeout` and gives up); with the launcher as
/// creator a stage only ever opens, and its restart finds the services whole.
#[derive(Default)]
pub struct HeldServices(Vec<Box<dyn std::any::Any>>);

impl ShmStreams {
    /// Creates (or opens) the services of link `link` carrying `T` and keeps
    /// them in `held`.
    pub fn hold_link<T: Debug + ZeroCopySend + Copy + 'static>(
        &self,
        link: &str,
        held: &mut HeldServices,
    ) -> Result<(), TransportError> {
        let (pubsub, event) = self.services::<T>(link)?;
        let ack = self.ack_service(link)?;
        held.0.push(Box::new((pubsub, event, ack)));
        Ok(())
    }

    pub fn new(opts: ShmOptions) -> Result<Self, TransportError> {
        // iceoryx2 warns on stderr that it runs without a config file; that is intended.
        set_log_level_from_env_or(LogLevel::Error);
        let mut config = Config::global_config().clone();
        let prefix = format!("mp_{}_", opts.run_id);
        config.global.prefix = FileName::new(prefix.as_bytes()).map_err(|e| shm_err("node", e))?;
        // Measured here: with 48 stage processes starting at once, a node's
        // creation-time cleanup took a live, still-starting node for dead and
        // removed its ports; its subscriber's queue went with them (16 batches
        // lost, silently). The launcher cleans up dead nodes once, before any
        // stage starts, instead.
        config.global.node.cleanup_dead_nodes_on_creation = false;
        config.global.node.cleanup_dead_nodes_on_destruction = false;
        let node = NodeBuilder::new().config(&config).create::<ipc::Service>().map_err(|e| shm_err("node", e))?;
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
            tracing::debug!(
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
        if restarted() {
            s.cleanup_dead_nodes();
        }
        Ok(s)
    }

    fn services<T: Debug + ZeroCopySend + Copy + 'static>(
        &self,
        stream: &str,
    ) -> Result<(PubSub<T>, EventFactory), TransportError> {
        let name: ServiceName = format!("magpipe/{stream}").as_str().try_into().map_err(|e| shm_err(stream, e))?;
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
            .max_nodes(MAX_NODES)
            .open_or_create()
            .map_err(|e| shm_err(stream, e))?;
        let event = self
            .node
            .service_builder(&name)
            .event()
            .max_notifiers(2)
            .max_listeners(2)
            .max_nodes(MAX_NODES)
            .open_or_create()
            .map_err(|e| shm_err(stream, e))?;
        Ok((pubsub, event))
    }

    /// The reverse event service on which a consumer answers its producer.
    fn ack_service(&self, stream: &str) -> Result<EventFactory, TransportError> {
        let name: ServiceName = format!("magpipe/{stream}/ack").as_str().try_into().map_err(|e| shm_err(stream, e))?;
        self.node
            .service_builder(&name)
            .event()
            .max_notifiers(2)
            .max_listeners(2)
            .max_nodes(MAX_NODES)
            .open_or_create()
            .map_err(|e| shm_err(stream, e))
    }

    /// A sender of the single-consumer stream `stream`, keeping
    /// [`Keep::Recorded`].
    pub fn sender<T: Debug + ZeroCopySend + Copy + HasSeq + 'static>(
        &self,
        stream: &str,
    ) -> Result<ShmSender<T>, TransportError> {
        Ok(self.sender_of(vec![self.link(stream, false)?], Keep::Recorded))
    }

    /// A sender that drops a batch for a consumer whose buffer is full
    /// instead of waiting (an explicit per-stream choice, for a live display).
    pub fn lossy_sender<T: Debug + ZeroCopySend + Copy + HasSeq + 'static>(
        &self,
        stream: &str,
    ) -> Result<ShmSender<T>, TransportError> {
        Ok(self.sender_of(vec![self.link(stream, true)?], Keep::Lossy))
    }

    /// A sender of `stream` to each of `consumers` (stage names), one
    /// single-subscriber link each, keeping `keep` for their restarts.
    ///
    /// Measured here: with two subscribers on one service, one in four
    /// concurrent runs lost one batch (the 16th, as the subscriber buffer
    /// filled) on one of the two subscribers, silently, under
    /// `RetryUntilDelivered`; with a link per consumer, none did.
    pub fn fan_out<T: Debug + ZeroCopySend + Copy + HasSeq + 'static>(
        &self,
        stream: &str,
        consumers: &[String],
        keep: Keep,
    ) -> Result<ShmSender<T>, TransportError> {
        let lossy = keep == Keep::Lossy;
        let links = consumers.iter().map(|c| self.link(&link_name(stream, c), lossy)).collect::<Result<_, _>>()?;
        Ok(self.sender_of(links, keep))
    }

    fn sender_of<T: Debug + ZeroCopySend + Copy + 'static>(&self, links: Vec<Link<T>>, keep: Keep) -> ShmSender<T> {
        let replay = match keep {
            _ if links.is_empty() => 0,
            Keep::Lossy => 0,
            Keep::InFlight => self.opts.in_flight_frames(),
            Keep::Recorded => self.opts.replay_frames,
            Keep::Frames(n) => n,
        };
        ShmSender {
            links,
            max_batch: self.opts.max_batch,
            config: self.config.clone(),
            ring: ReplayRing::new(replay),
            stream_first: None,
            restart_wait: self.opts.restart_wait,
            replies_checked: Instant::now(),
        }
    }

    fn link<T: Debug + ZeroCopySend + Copy + 'static>(
        &self,
        name: &str,
        lossy: bool,
    ) -> Result<Link<T>, TransportError> {
        let (pubsub, event) = self.services::<T>(name)?;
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
        .map_err(|e| shm_err(name, e))?;
        let notifier = event.notifier_builder().create().map_err(|e| shm_err(name, e))?;
        let acks = self.ack_service(name)?.listener_builder().create().map_err(|e| shm_err(name, e))?;
        Ok(Link { publisher, notifier, acks, pubsub, name: name.into(), lossy, waits, replay_requested: false })
    }

    /// Tells the producer of link `link` that its end was read: the
    /// launcher says it for a consumer that had finished and was killed
    /// before it could say so itself.
    pub fn acknowledge_end_of(&self, link: &str) -> Result<(), TransportError> {
        let ack = self.ack_service(link)?.notifier_builder().create().map_err(|e| shm_err(link, e))?;
        ack.notify_with_custom_event_id(END_ACK).map_err(|e| shm_err(link, e))?;
        Ok(())
    }

    /// A receiver that continues as [`Resume::for_filter`] says.
    pub fn receiver<T: Debug + ZeroCopySend + Copy + HasSeq + 'static>(
        &self,
        stream: &str,
    ) -> Result<ShmReceiver<T>, TransportError> {
        self.receiver_resuming(stream, Resume::for_filter(), false)
    }

    /// A receiver that needs the frames `resume` names; `lossy` streams
    /// may skip frames (no [`TransportError::Lost`]).
    pub fn receiver_resuming<T: Debug + ZeroCopySend + Copy + HasSeq + 'static>(
        &self,
        stream: &str,
        resume: Resume,
        lossy: bool,
    ) -> Result<ShmReceiver<T>, TransportError> {
        let (pubsub, event) = self.services::<T>(stream)?;
        let subscriber = pubsub.subscriber_builder().create().map_err(|e| shm_err(stream, e))?;
        let listener = event.listener_builder().create().map_err(|e| shm_err(stream, e))?;
        let ack = self.ack_service(stream)?.notifier_builder().create().map_err(|e| shm_err(stream, e))?;
        if restarted() {
            // What the predecessor held in its queue is gone: ask for the handshake and the replay.
            ack.notify_with_custom_event_id(REPLAY).map_err(|e| shm_err(stream, e))?;
        }
        Ok(ShmReceiver {
            pubsub,
            config: self.config.clone(),
            subscriber,
            listener,
            ack: Rc::new(ack),
            stream: stream.into(),
            ended: false,
            end_acked: false,
            spin: self.opts.spin,
            latencies_us: Vec::new(),
            resume,
            lossy,
            started: false,
            need: None,
            next: None,
            replayed: 0,
            read_back_from: match resume {
                Resume::After { first, .. } => Some(first),
                _ => None,
            },
        })
    }
}

/// What a sender keeps of what it sent, for the restart of a consumer.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Keep {
    /// Nothing: a lossy stream drops batches for a consumer that falls
    /// behind, and a dead consumer is not waited for.
    Lossy,
    /// What a consumer can hold that it has not passed on
    /// ([`ShmOptions::in_flight_frames`]): all that the restart of a stage
    /// without state across batches needs while its own consumers live on
    /// (if they die with it, [`Keep::Frames`]).
    InFlight,
    /// [`ShmOptions::replay_frames`]: also a recorder's open part, and what
    /// follows the recording for a stage that reads it back. A recorded
    /// stream.
    Recorded,
    /// This many: what a stream's consumers may need after restarts
    /// ([`crate::config::PipelineFile::frames_behind`]).
    Frames(usize),
}

/// Which frames a (re)started consumer needs; what comes before is skipped.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Resume {
    /// Everything from the stream's first frame (a new consumer, or one
    /// whose state depends on the whole stream, such as an accumulating sink).
    FromStreamStart,
    /// Everything from this `seq` on (a recorder whose parts hold what is before).
    From(u64),
    /// What the producer still holds: a restarted stage that keeps no state
    /// across frames; its own consumers check that nothing they need is missing.
    FromReplay,
    /// Frames `first..next` were read back from the stream's recording
    /// ([`crate::input`]): the stream must have begun at `first`, and
    /// `next` is needed next.
    After { first: u64, next: u64 },
}

impl Resume {
    /// A filter: from the stream's start, or from the replay after a restart.
    pub fn for_filter() -> Self {
        if restarted() { Resume::FromReplay } else { Resume::FromStreamStart }
    }
}

/// One link of a stream to one consumer.
struct Link<T: Debug + ZeroCopySend + 'static> {
    publisher: Publisher<ipc::Service, [T], BatchHeader>,
    notifier: Notifier<ipc::Service>,
    /// The consumer's answers (`ACK`, `REPLAY`, `END_ACK`).
    acks: Listener<ipc::Service>,
    pubsub: PubSub<T>,
    name: String,
    /// Batches for a full consumer are dropped, not waited for.
    lossy: bool,
    /// Sends that found the consumer's buffer full (counted by the handler).
    waits: std::sync::Arc<std::sync::atomic::AtomicU64>,
    /// A restarted consumer asked for a replay (seen while connecting).
    replay_requested: bool,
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

/// Removes the ports of processes of this run that died.
fn remove_dead_nodes(config: &Config) {
    let _ = Node::<ipc::Service>::list(config, |state| {
        if let NodeState::Dead(dead) = state {
            let _ = dead.try_remove_stale_resources();
        }
        CallbackProgression::Continue
    });
}

/// The producing end of a stream: one link per consumer and the frames
/// kept for a restarted consumer.
pub struct ShmSender<T: Debug + ZeroCopySend + 'static> {
    links: Vec<Link<T>>,
    max_batch: usize,
    config: Config,
    /// The last frames sent, for a restarted consumer.
    ring: ReplayRing<T>,
    /// `seq` of the first frame this stream carried.
    stream_first: Option<u64>,
    restart_wait: Duration,
    /// When the consumers' answers were last looked at.
    replies_checked: Instant,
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
            return super::send_through_batch(self, n, fill);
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

/// The name of the link that carries `stream` to one `consumer`.
pub fn link_name(stream: &str, consumer: &str) -> String {
    format!("{stream}/{consumer}")
}

pub struct ShmReceiver<T: Debug + ZeroCopySend + 'static> {
    pubsub: PubSub<T>,
    config: Config,
    subscriber: Subscriber<ipc::Service, [T], BatchHeader>,
    listener: Listener<ipc::Service>,
    ack: Rc<Notifier<ipc::Service>>,
    stream: String,
    ended: bool,
    end_acked: bool,
    spin: Duration,
    /// Send-to-delivery time of batches since the last `take_latencies_us`.
    latencies_us: Vec<f64>,
    resume: Resume,
    lossy: bool,
    /// A `START` has been read: data is delivered from here on.
    started: bool,
    /// After a `START`: the `seq` the next delivered frame must have
    /// (earlier ones are skipped; a later one means frames are lost).
    need: Option<u64>,
    /// `seq` after the last delivered frame.
    next: Option<u64>,
    /// Frames skipped because they were already delivered.
    replayed: u64,
    /// [`Resume::After`]: where the recording read back began; the stream
    /// must not hold an earlier frame (checked on the first `START` that
    /// says where the stream began, or else on the first frame).
    read_back_from: Option<u64>,
}

/// How long a receiver that finds nothing gives its core away and looks
/// again before it sleeps on the event: at full speed the next batch comes
/// within it, so neither end pays for a sleep and a wake-up per batch; idle,
/// it costs this once per batch.
const LINGER: Duration = Duration::from_micros(20);

/// Latency samples kept between two reports (one per batch).
const MAX_LATENCY_SAMPLES: usize = 1 << 16;

impl<T: Debug + ZeroCopySend + Copy + HasSeq + 'static> ShmReceiver<T> {
    fn on_start(&mut self, stream_first: u64) -> Result<(), TransportError> {
        let from_resume = match self.resume {
            Resume::FromStreamStart => (stream_first != NO_SEQ).then_some(stream_first),
            Resume::From(seq) => Some(seq),
            Resume::FromReplay => None,
            Resume::After { next, .. } => Some(next),
        };
        // A later `START` (the producer restarted, or its replay timed out
        // while this consumer was busy and it connected again): continue
        // where delivery stopped — or, when the replays so far held only
        // frames this consumer already had, where the resume point says.
        self.need = if self.started { self.next.or(from_resume) } else { from_resume };
        self.started = true;
        if stream_first != NO_SEQ {
            self.check_read_back(stream_first)?;
        }
        Ok(())
    }

    /// What was read back must be the stream's beginning, not a later start.
    fn check_read_back(&mut self, stream_first: u64) -> Result<(), TransportError> {
        match self.read_back_from.take() {
            Some(first) if stream_first < first => {
                Err(TransportError::Lost { stream: self.stream.clone(), first_seq: stream_first, last_seq: first - 1 })
            }
            _ => Ok(()),
        }
    }

    /// Changes where this receiver resumes; only before it has read its first `START`.
    pub fn set_resume(&mut self, resume: Resume) {
        debug_assert!(!self.started, "the resume point is set before the first START");
        self.resume = resume;
        self.read_back_from = match resume {
            Resume::After { first, .. } => Some(first),
            _ => None,
        };
    }

    /// The part of `batch` to deliver, or the frames that cannot be.
    fn fresh<'a>(&mut self, batch: &'a [T]) -> Result<&'a [T], TransportError> {
        let Some(need) = self.need else { return Ok(batch) };
        // Frames of one stream increase, so what was already delivered is a prefix.
        let skip = batch.iter().position(|f| f.seq() >= need).unwrap_or(batch.len());
        self.replayed += skip as u64;
        let rest = &batch[skip..];
        if let Some(first) = rest.first() {
            // A sparse stream (targets) skips numbers by design.
            if first.seq() > need && !self.lossy && T::CONTIGUOUS {
                return Err(TransportError::Lost {
                    stream: self.stream.clone(),
                    first_seq: need,
                    last_seq: first.seq() - 1,
                });
            }
            self.need = None;
        }
        Ok(rest)
    }

    fn drain(&mut self, on_batch: &mut OnBatch<'_, T>) -> Result<usize, TransportError> {
        let mut n = 0;
        loop {
            let Some(sample) = self.subscriber.receive().map_err(|e| shm_err(&self.stream, e))? else {
                break;
            };
            let header = *sample.user_header();
            match header.kind {
                // Answered after the end too: a producer restarted while this
                // consumer still works on other inputs connects it again.
                BatchHeader::HELLO => {
                    self.ack.notify_with_custom_event_id(ACK).map_err(|e| shm_err(&self.stream, e))?;
                }
                // After the end: a restarted producer's replay of what was delivered.
                _ if self.ended => self.replayed += sample.payload().len() as u64,
                // Acknowledged when this receiver is dropped, once the stage
                // has done all it does with the stream (see `Drop`).
                BatchHeader::END if self.started => self.ended = true,
                BatchHeader::START => self.on_start(header.first_seq)?,
                // Before a START: the replay that follows it holds these.
                _ if !self.started => {}
                BatchHeader::DATA => {
                    let (frames, seqs) = (sample.payload(), header.seqs());
                    if !frames.is_empty() {
                        self.check_read_back(header.first_seq)?;
                    }
                    let batch = self.fresh(frames)?;
                    if let Some(last) = batch.last() {
                        n += batch.len();
                        // Vouched for, the end is known without reading the last frame.
                        let end = match seqs {
                            Seqs::Consecutive => header.first_seq.saturating_add(frames.len() as u64),
                            Seqs::Unchecked => last.seq().saturating_add(1),
                        };
                        self.next = Some(end);
                        on_batch(batch, seqs);
                        if self.latencies_us.len() < MAX_LATENCY_SAMPLES {
                            self.latencies_us.push(wall_ns().saturating_sub(header.sent_ns) as f64 / 1e3);
                        }
                    }
                }
                _ => {}
            }
        }
        Ok(n)
    }
}

thread_local! {
    /// End acknowledgements held back until the process's report is
    /// written (`None`: each is sent when its receiver is done).
    static HELD_END_ACKS: RefCell<Option<Vec<Rc<Notifier<ipc::Service>>>>> = const { RefCell::new(None) };
}

/// From now on this thread's receivers hold their end acknowledgement
/// back until [`release_end_acks`]. A stage process does this so that its
/// producers stay until its report is written: killed before, it is
/// restarted and served again; killed after, it has nothing left to do and
/// the launcher acknowledges for it (`crate::launcher`).
pub fn hold_end_acks() {
    HELD_END_ACKS.with(|h| h.borrow_mut().get_or_insert_with(Vec::new).clear());
}

/// Sends the end acknowledgements held since [`hold_end_acks`].
pub fn release_end_acks() {
    for ack in HELD_END_ACKS.with(|h| h.borrow_mut().take()).into_iter().flatten() {
        let _ = ack.notify_with_custom_event_id(END_ACK);
    }
}

/// The end of the stream is acknowledged only when the consumer is done
/// with it (its sink finished, its own outputs ended, and in a stage
/// process its report written): until then its producer stays, so a
/// consumer killed while finishing is restarted and served again.
impl<T: Debug + ZeroCopySend + 'static> ShmReceiver<T> {
    fn ack_end(&mut self) {
        if self.ended && !self.end_acked {
            let held = HELD_END_ACKS.with(|h| h.borrow_mut().as_mut().map(|acks| acks.push(self.ack.clone())));
            self.end_acked = held.is_some() || self.ack.notify_with_custom_event_id(END_ACK).is_ok();
        }
    }
}

impl<T: Debug + ZeroCopySend + 'static> Drop for ShmReceiver<T> {
    fn drop(&mut self) {
        self.ack_end();
    }
}

impl<T: Debug + ZeroCopySend + Copy + HasSeq + 'static> FrameReceiver<T> for ShmReceiver<T> {
    fn take_latencies_us(&mut self, out: &mut Vec<f64>) {
        out.append(&mut self.latencies_us);
    }

    fn replayed(&self) -> u64 {
        self.replayed
    }

    fn acknowledge_end(&mut self) {
        self.ack_end();
    }

    fn producer_alive(&self) -> bool {
        remove_dead_nodes(&self.config);
        self.pubsub.dynamic_config().number_of_publishers() > 0
    }

    fn receive(&mut self, timeout: Duration, on_batch: &mut OnBatch<'_, T>) -> Result<Received, TransportError> {
        let mut n = self.drain(on_batch)?;
        if n == 0 && !self.ended {
            let until = Instant::now() + self.spin.max(LINGER);
            while n == 0 && !self.ended && Instant::now() < until {
                if self.spin.is_zero() {
                    std::thread::yield_now();
                } else {
                    std::hint::spin_loop();
                }
                n = self.drain(on_batch)?;
            }
        }
        if n == 0 && !self.ended {
            // The listener is level-triggered: drop the notifications of what
            // was read before, then look again (data may have come with the
            // last of them), and only then sleep. While data flows no call
            // reaches the listener at all.
            let _ = self.listener.try_wait(|_| {});
            n = self.drain(on_batch)?;
            if n == 0 && !self.ended {
                match self.listener.timed_wait(|_| {}, timeout) {
                    // A signal (a shutdown request) woke the wait: the stage decides what it means.
                    Ok(_) | Err(ListenerWaitError::InterruptSignal) => {}
                    Err(e) => return Err(shm_err(&self.stream, e)),
                }
                n = self.drain(on_batch)?;
            }
        }
        Ok(match (n, self.ended) {
            (0, true) => Received::End,
            (0, false) => Received::Idle,
            (n, _) => Received::Frames(n),
        })
    }
}
