//! Moving batches of frames between stages.
//!
//! One mechanism, two carriers: [`shm`] publishes each batch into loaned
//! iceoryx2 shared memory between processes; [`channel`] hands batches over a
//! bounded `crossbeam-channel` between threads. Both are lossless by default
//! (a slow consumer makes the producer wait), end a stream with an explicit
//! end-of-stream message, replay to a restarted consumer under one
//! exactly-once rule ([`exactly_once`]), and are exercised by one
//! conformance test suite (`pipeline/tests/engine/transport_conformance.rs`).

pub mod channel;
pub mod exactly_once;
pub mod ring;
pub mod shm;

use std::time::Duration;

/// What a receive call saw.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Received {
    /// This many frames were handed to the callback.
    Frames(usize),
    /// Nothing arrived within the timeout.
    Idle,
    /// The producer ended the stream; nothing more will come.
    End,
}

/// What the producer vouches for about a batch's `seq`s, so that a
/// consumer knows nothing is missing inside it without reading every frame:
/// the producer reads them as it sends, from memory it has just written,
/// where a consumer would pull each frame's memory over to its core only to
/// check it (a third of one hop's throughput over shared memory).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Seqs {
    /// Each `seq` is one more than the one before it.
    Consecutive,
    /// Not known: the consumer reads every frame's `seq`.
    Unchecked,
}

impl Seqs {
    pub fn of<T: HasSeq>(frames: &[T]) -> Self {
        // Checked sums: a frame's `seq` may be anything a file held, u64::MAX included.
        let consecutive = match frames.first() {
            Some(f) => frames.iter().enumerate().all(|(i, g)| f.seq().checked_add(i as u64) == Some(g.seq())),
            None => true,
        };
        if consecutive { Seqs::Consecutive } else { Seqs::Unchecked }
    }
}

/// The producing end of a stream.
pub trait FrameSender<T> {
    /// Waits until `consumers` consumers are connected (at most `timeout`).
    /// Call before the first send: a shared-memory publisher that sends
    /// earlier loses frames.
    fn connect(&mut self, consumers: usize, timeout: Duration) -> Result<(), TransportError>;
    /// Sends `frames` (in one or more batches), waiting while the consumer's
    /// buffer is full.
    fn send(&mut self, frames: &[T]) -> Result<(), TransportError>;
    /// Sends `n` frames that `fill` writes straight into the transport's
    /// memory, a range of them at a time (`fill(range, slots)`; it returns
    /// `false` to send nothing of that range and stop). By default through
    /// a batch and [`FrameSender::send`].
    fn send_into(
        &mut self,
        n: usize,
        fill: &mut dyn FnMut(std::ops::Range<usize>, &mut [T]) -> bool,
    ) -> Result<(), TransportError>
    where
        T: Default + Clone,
    {
        send_through_batch(self, n, fill)
    }
    /// Ends the stream.
    fn end(&mut self) -> Result<(), TransportError>;
    /// After [`FrameSender::end`]: waits until every consumer is done with
    /// the stream, serving the restart of one that dies first. A stage ends
    /// all its outputs before it waits on any: a consumer of two of them
    /// finishes only when both have ended.
    fn await_consumers(&mut self) -> Result<(), TransportError> {
        Ok(())
    }
    /// How many sends so far found the consumer's buffer full and waited.
    fn backpressure_waits(&self) -> u64 {
        0
    }
}

/// [`FrameSender::send_into`] through one batch and [`FrameSender::send`],
/// for a transport with no memory to lend.
pub fn send_through_batch<T: Default + Clone, S: FrameSender<T> + ?Sized>(
    sender: &mut S,
    n: usize,
    fill: &mut dyn FnMut(std::ops::Range<usize>, &mut [T]) -> bool,
) -> Result<(), TransportError> {
    let mut batch = vec![T::default(); n];
    if fill(0..n, &mut batch) { sender.send(&batch) } else { Ok(()) }
}

/// What a receiver hands each batch to.
pub type OnBatch<'a, T> = dyn FnMut(&[T], Seqs) + 'a;

/// The consuming end of a stream.
pub trait FrameReceiver<T> {
    /// Waits up to `timeout` for data and hands every batch that is there to
    /// `on_batch`, in order, with what its producer vouches for about its
    /// `seq`s. Uses no CPU while waiting.
    fn receive(&mut self, timeout: Duration, on_batch: &mut OnBatch<'_, T>) -> Result<Received, TransportError>;
    /// Moves the send-to-delivery times (µs, one per batch) measured since
    /// the last call into `out`; a transport that does not measure adds none.
    fn take_latencies_us(&mut self, _out: &mut Vec<f64>) {}
    /// Frames skipped because they had already been delivered (the overlap
    /// of a replay after a restart).
    fn replayed(&self) -> u64 {
        0
    }
    /// Tells the producer this consumer is done with the stream, once it
    /// has read its end and done all it does with it (the runners call it
    /// last; dropping the receiver does it too). The producer stays until
    /// then, so a consumer killed before is served again when restarted.
    fn acknowledge_end(&mut self) {}
    /// Whether the producer still exists (a stage stopping on a silent
    /// input asks this before it gives up on the end of the stream).
    fn producer_alive(&self) -> bool {
        true
    }
}

#[derive(Debug, thiserror::Error)]
pub enum TransportError {
    #[error("stream `{stream}`: the consumer is gone; {frames} frames from seq {first_seq} were not delivered")]
    ConsumerGone { stream: String, first_seq: u64, frames: usize },
    #[error(
        "stream `{stream}`: frames seq {first_seq}..={last_seq} are lost: the producer no longer holds them (it keeps the last `replay_frames` frames) and no recording of the stream has them; record the stream (`record` in [pipeline]) so that a restarted stage reads it back, or raise `replay_frames`, and run again"
    )]
    Lost { stream: String, first_seq: u64, last_seq: u64 },
    #[error("stream `{stream}`: reading its recording back after a restart: {path}: {message}")]
    Recording { stream: String, path: std::path::PathBuf, message: String },
    #[error("stream `{stream}`: the producer is gone without ending the stream")]
    ProducerGone { stream: String },
    #[error("stream `{stream}`: no consumer connected within {waited:?}; is the next stage running?")]
    NoConsumer { stream: String, waited: Duration },
    #[error("stream `{stream}`: shared memory: {source}")]
    Shm { stream: String, source: Box<dyn std::error::Error + Send + Sync> },
}

/// Frames that carry a sequence number: every frame type of the schemas
/// (error reports name the first undelivered `seq`).
pub trait HasSeq {
    /// Every `seq` is in the stream (see [`magpipe_schemas::Record::CONTIGUOUS_SEQ`]).
    const CONTIGUOUS: bool = true;
    fn seq(&self) -> u64;
}

impl<R: magpipe_schemas::Record> HasSeq for R {
    const CONTIGUOUS: bool = R::CONTIGUOUS_SEQ;
    fn seq(&self) -> u64 {
        magpipe_schemas::Record::seq(self)
    }
}

#[cfg(test)]
mod tests {
    use super::Seqs;
    use magpipe_schemas::RawFrame;

    fn frames(seqs: &[u64]) -> Vec<RawFrame> {
        seqs.iter().map(|&seq| RawFrame { seq, ..Default::default() }).collect()
    }

    #[test]
    fn only_consecutive_numbers_are_vouched_for_even_at_the_end_of_u64() {
        assert_eq!(Seqs::of(&frames(&[7, 8, 9])), Seqs::Consecutive);
        assert_eq!(Seqs::of(&frames(&[u64::MAX - 1, u64::MAX])), Seqs::Consecutive);
        assert_eq!(Seqs::of(&frames(&[u64::MAX, 0])), Seqs::Unchecked);
        assert_eq!(Seqs::of(&frames(&[7, 9])), Seqs::Unchecked);
        assert_eq!(Seqs::of(&frames(&[7, 7])), Seqs::Unchecked);
        assert_eq!(Seqs::of(&frames(&[])), Seqs::Consecutive);
    }
}
