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

mod protocol;
mod receiver;
mod sender;

pub use super::exactly_once::{Delivery, Keep, Missing, NO_SEQ, Resume};
pub use protocol::{BatchHeader, link_name};
pub use receiver::{ShmReceiver, hold_end_acks, release_end_acks};
pub use sender::ShmSender;

use std::fmt::Debug;
use std::rc::Rc;
use std::time::{Duration, Instant};

use iceoryx2::port::BackpressureAction;
use iceoryx2::prelude::*;

use super::ring::ReplayRing;
use super::{HasSeq, TransportError};
use protocol::{END_ACK, REPLAY};
use sender::Link;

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

pub(super) type PubSub<T> =
    iceoryx2::service::port_factory::publish_subscribe::PortFactory<ipc::Service, [T], BatchHeader>;
type EventFactory = iceoryx2::service::port_factory::event::PortFactory<ipc::Service>;

/// A node of one run, from which stream endpoints are made.
pub struct ShmStreams {
    node: Node<ipc::Service>,
    config: Config,
    opts: ShmOptions,
}

pub(super) fn shm_err(stream: &str, source: impl std::error::Error + Send + Sync + 'static) -> TransportError {
    TransportError::Shm { stream: stream.into(), source: Box::new(source) }
}

/// Once the run is stopping, a dead consumer is not waited for long: its
/// restart will not come.
pub(super) fn stopping_wait(wait: Duration) -> Duration {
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
        Ok((pubsub, self.event_service(&name, stream)?))
    }

    /// The reverse event service on which a consumer answers its producer.
    fn ack_service(&self, stream: &str) -> Result<EventFactory, TransportError> {
        let name: ServiceName = format!("magpipe/{stream}/ack").as_str().try_into().map_err(|e| shm_err(stream, e))?;
        self.event_service(&name, stream)
    }

    /// An event service between one producer and one consumer of `stream`.
    fn event_service(&self, name: &ServiceName, stream: &str) -> Result<EventFactory, TransportError> {
        self.node
            .service_builder(name)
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
            delivery: Delivery::new(resume, lossy),
        })
    }
}

/// Removes the ports of processes of this run that died.
pub(super) fn remove_dead_nodes(config: &Config) {
    let _ = Node::<ipc::Service>::list(config, |state| {
        if let NodeState::Dead(dead) = state {
            let _ = dead.try_remove_stale_resources();
        }
        CallbackProgression::Continue
    });
}
