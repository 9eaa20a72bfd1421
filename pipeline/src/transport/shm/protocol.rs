//! What travels on a link besides the frames: the batch header and its
//! kinds (`HELLO`, `START`, data, `END`) and the consumer's answers; what
//! the two ends do with them is [`crate::transport::exactly_once`].

use iceoryx2::prelude::*;

use crate::transport::Seqs;

/// Marks a batch as data, a connection's start, or the end of the stream.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, ZeroCopySend)]
#[repr(C)]
pub struct BatchHeader {
    /// `seq` of the first frame; for `START`, the first `seq` the stream
    /// ever carried ([`NO_SEQ`](crate::transport::exactly_once::NO_SEQ) while it has carried none).
    pub first_seq: u64,
    /// [`BatchHeader::DATA`], [`BatchHeader::END`], [`BatchHeader::HELLO`]
    /// or [`BatchHeader::START`].
    pub kind: u32,
    /// [`BatchHeader::CONSECUTIVE`] or 0.
    pub flags: u32,
    /// Wall-clock send time, ns since the Unix epoch (for hop latency).
    pub sent_ns: u64,
}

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

/// The name of the link that carries `stream` to one `consumer`.
pub fn link_name(stream: &str, consumer: &str) -> String {
    format!("{stream}/{consumer}")
}
