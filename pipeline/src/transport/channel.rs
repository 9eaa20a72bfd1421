//! Batches over a bounded crossbeam channel, for stages run as threads.

use std::time::Duration;

use crossbeam_channel::{Receiver, RecvTimeoutError, Sender, bounded};

use super::{FrameReceiver, FrameSender, HasSeq, OnBatch, Received, Seqs, TransportError};

enum Message<T> {
    Batch(Vec<T>, Seqs),
    End,
}

pub struct ChannelSender<T> {
    tx: Sender<Message<T>>,
    stream: String,
    consumer_timeout: Duration,
    waits: u64,
}

pub struct ChannelReceiver<T> {
    rx: Receiver<Message<T>>,
    stream: String,
    ended: bool,
}

/// A stream holding at most `capacity` batches in flight. A send waits for
/// room at most `consumer_timeout`, then fails as for a dead consumer.
pub fn stream<T: Copy + Send>(
    name: &str,
    capacity: usize,
    consumer_timeout: Duration,
) -> (ChannelSender<T>, ChannelReceiver<T>) {
    let (tx, rx) = bounded(capacity.max(1));
    (
        ChannelSender { tx, stream: name.into(), consumer_timeout, waits: 0 },
        ChannelReceiver { rx, stream: name.into(), ended: false },
    )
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
        self.waits += u64::from(self.tx.is_full());
        self.tx.send_timeout(Message::Batch(frames.to_vec(), Seqs::of(frames)), self.consumer_timeout).map_err(|_| {
            TransportError::ConsumerGone {
                stream: self.stream.clone(),
                first_seq: frames[0].seq(),
                frames: frames.len(),
            }
        })
    }

    fn end(&mut self) -> Result<(), TransportError> {
        self.tx.send_timeout(Message::End, self.consumer_timeout).map_err(|_| TransportError::ConsumerGone {
            stream: self.stream.clone(),
            first_seq: 0,
            frames: 0,
        })
    }
}

impl<T: Copy + Send> FrameReceiver<T> for ChannelReceiver<T> {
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
        let mut n = 0;
        for m in std::iter::once(first).chain(self.rx.try_iter()) {
            match m {
                Message::Batch(b, seqs) => {
                    n += b.len();
                    on_batch(&b, seqs);
                }
                Message::End => {
                    self.ended = true;
                    break;
                }
            }
        }
        Ok(if n == 0 && self.ended { Received::End } else { Received::Frames(n) })
    }
}
