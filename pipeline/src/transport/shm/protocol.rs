//! What travels on a link besides the frames, and what each end agrees on:
//! the batch header and its kinds (`HELLO`, `START`, data, `END`), the
//! consumer's answers, what a sender keeps and where a consumer resumes.

use iceoryx2::prelude::*;

use super::restarted;
use crate::transport::Seqs;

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

pub(super) fn wall_ns() -> u64 {
    std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_nanos() as u64).unwrap_or(0)
}

/// Events a consumer sends back to its producer on the link's `ack` service.
pub(super) const ACK: EventId = EventId::new(1);
/// "I am new (a restart): connect me again and replay what you hold."
pub(super) const REPLAY: EventId = EventId::new(2);
/// "I have read the end of the stream."
pub(super) const END_ACK: EventId = EventId::new(3);

impl BatchHeader {
    pub const DATA: u32 = 0;
    pub const END: u32 = 1;
    /// A probe sent until the consumer has attached (see `handshake`).
    pub const HELLO: u32 = 2;
    /// Begins a connection: the replay and new batches follow.
    pub const START: u32 = 3;
    /// In `flags`: the frames' `seq`s are consecutive ([`Seqs::Consecutive`]).
    pub const CONSECUTIVE: u32 = 1;

    pub(super) fn new(kind: u32, first_seq: u64, seqs: Seqs) -> Self {
        let flags = if seqs == Seqs::Consecutive { Self::CONSECUTIVE } else { 0 };
        Self { first_seq, kind, flags, sent_ns: wall_ns() }
    }

    pub(super) fn seqs(&self) -> Seqs {
        if self.flags & Self::CONSECUTIVE != 0 { Seqs::Consecutive } else { Seqs::Unchecked }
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

/// The name of the link that carries `stream` to one `consumer`.
pub fn link_name(stream: &str, consumer: &str) -> String {
    format!("{stream}/{consumer}")
}
