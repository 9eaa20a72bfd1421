//! The consuming end of a stream: what it delivers after each `START`,
//! and what it checks so that nothing is skipped or repeated.

use std::cell::RefCell;
use std::fmt::Debug;
use std::rc::Rc;
use std::time::{Duration, Instant};

use iceoryx2::port::listener::{Listener, ListenerWaitError};
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;

use super::protocol::{ACK, BatchHeader, END_ACK, wall_ns};
use super::{PubSub, remove_dead_nodes, shm_err};
use crate::transport::exactly_once::{Delivery, Missing, Resume};
use crate::transport::{FrameReceiver, HasSeq, OnBatch, Received, TransportError};

pub struct ShmReceiver<T: Debug + ZeroCopySend + 'static> {
    pub(super) pubsub: PubSub<T>,
    pub(super) config: Config,
    pub(super) subscriber: Subscriber<ipc::Service, [T], BatchHeader>,
    pub(super) listener: Listener<ipc::Service>,
    pub(super) ack: Rc<Notifier<ipc::Service>>,
    pub(super) stream: String,
    pub(super) ended: bool,
    pub(super) end_acked: bool,
    pub(super) spin: Duration,
    /// Send-to-delivery time of batches since the last `take_latencies_us`.
    pub(super) latencies_us: Vec<f64>,
    /// What of the batches that arrive is delivered: once each.
    pub(super) delivery: Delivery,
}

/// How long a receiver that finds nothing gives its core away and looks
/// again before it sleeps on the event: at full speed the next batch comes
/// within it, so neither end pays for a sleep and a wake-up per batch; idle,
/// it costs this once per batch.
const LINGER: Duration = Duration::from_micros(20);

/// Latency samples kept between two reports (one per batch).
const MAX_LATENCY_SAMPLES: usize = 1 << 16;

impl<T: Debug + ZeroCopySend + Copy + HasSeq + 'static> ShmReceiver<T> {
    /// Changes where this receiver resumes; only before it has read its first `START`.
    pub fn set_resume(&mut self, resume: Resume) {
        self.delivery.set_resume(resume);
    }

    fn lost(&self, m: Missing) -> TransportError {
        TransportError::Lost { stream: self.stream.clone(), first_seq: m.first_seq, last_seq: m.last_seq }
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
                _ if self.ended => self.delivery.after_end(sample.payload().len()),
                // Acknowledged when this receiver is dropped, once the stage
                // has done all it does with the stream (see `Drop`).
                BatchHeader::END if self.delivery.started() => self.ended = true,
                BatchHeader::START => self.delivery.on_start(header.first_seq).map_err(|m| self.lost(m))?,
                BatchHeader::DATA => {
                    let seqs = header.seqs();
                    let batch =
                        self.delivery.on_data(sample.payload(), header.first_seq, seqs).map_err(|m| self.lost(m))?;
                    if !batch.is_empty() {
                        n += batch.len();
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
        self.delivery.replayed()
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
