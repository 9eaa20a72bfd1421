//! Exactly once across restarts, whatever carries the frames: what a
//! sender keeps for a restarted consumer ([`Keep`]), where a (re)started
//! consumer resumes ([`Resume`]), and what it delivers of the batches that
//! reach it after each `START` ([`Delivery`]). The shared-memory carrier's
//! handshake is in [`crate::transport::shm`]; the channel carrier's in
//! [`crate::transport::channel`]; both are held to the same conformance
//! tests (`pipeline/tests/engine/transport_conformance.rs`).

use crate::transport::{HasSeq, Seqs};

/// "No frame yet" in a `START` marker (the stream has carried no frame).
pub const NO_SEQ: u64 = u64::MAX;

/// What a sender keeps of what it sent, for the restart of a consumer.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Keep {
    /// Nothing: a lossy stream drops batches for a consumer that falls
    /// behind, and a dead consumer is not waited for.
    Lossy,
    /// What a consumer can hold that it has not passed on
    /// ([`crate::transport::shm::ShmOptions::in_flight_frames`]): all that the restart of a stage
    /// without state across batches needs while its own consumers live on
    /// (if they die with it, [`Keep::Frames`]).
    InFlight,
    /// [`crate::transport::shm::ShmOptions::replay_frames`]: also a recorder's open part, and what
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
        if crate::env::restart_number() > 0 { Resume::FromReplay } else { Resume::FromStreamStart }
    }
}

/// Frames `first_seq..=last_seq` that a consumer needs and the stream no
/// longer holds.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Missing {
    pub first_seq: u64,
    pub last_seq: u64,
}

/// What a consumer delivers of the batches that reach it, across restarts
/// of either end: nothing before the first `START` (the replay that follows
/// it holds those frames); after each `START`, only the frames it does not
/// have yet — what it already delivered, or read back from the recording
/// ([`Resume`]); and a frame it needs that is not there is [`Missing`],
/// never skipped.
#[derive(Debug, Clone)]
pub struct Delivery {
    resume: Resume,
    /// Frames may be dropped on the way (a live display): a gap is not a loss.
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

impl Delivery {
    pub fn new(resume: Resume, lossy: bool) -> Self {
        let mut d = Self { resume, lossy, started: false, need: None, next: None, replayed: 0, read_back_from: None };
        d.set_resume(resume);
        d
    }

    /// A `START` has been read.
    pub fn started(&self) -> bool {
        self.started
    }

    /// Frames that reached this consumer again and were not delivered twice.
    pub fn replayed(&self) -> u64 {
        self.replayed
    }

    /// `frames` reached it after the end of the stream (a restarted
    /// producer's replay of what was delivered).
    pub fn after_end(&mut self, frames: usize) {
        self.replayed += frames as u64;
    }

    /// Changes where it resumes; only before the first `START`.
    pub fn set_resume(&mut self, resume: Resume) {
        debug_assert!(!self.started, "the resume point is set before the first START");
        self.resume = resume;
        self.read_back_from = match resume {
            Resume::After { first, .. } => Some(first),
            _ => None,
        };
    }

    /// A `START` that says the stream began at `stream_first` ([`NO_SEQ`]:
    /// it has carried nothing yet).
    pub fn on_start(&mut self, stream_first: u64) -> Result<(), Missing> {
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
    fn check_read_back(&mut self, stream_first: u64) -> Result<(), Missing> {
        match self.read_back_from.take() {
            Some(first) if stream_first < first => Err(Missing { first_seq: stream_first, last_seq: first - 1 }),
            _ => Ok(()),
        }
    }

    /// The part of a data batch to deliver (`first_seq` and `seqs` from its
    /// header; nothing before the first `START`), or the frames missing
    /// before it.
    pub fn on_data<'a, T: HasSeq>(&mut self, batch: &'a [T], first_seq: u64, seqs: Seqs) -> Result<&'a [T], Missing> {
        if !self.started {
            return Ok(&[]);
        }
        if !batch.is_empty() {
            self.check_read_back(first_seq)?;
        }
        let rest = self.fresh(batch)?;
        if let Some(last) = rest.last() {
            // Vouched for, the end is known without reading the last frame.
            self.next = Some(match seqs {
                Seqs::Consecutive => first_seq.saturating_add(batch.len() as u64),
                Seqs::Unchecked => last.seq().saturating_add(1),
            });
        }
        Ok(rest)
    }

    fn fresh<'a, T: HasSeq>(&mut self, batch: &'a [T]) -> Result<&'a [T], Missing> {
        let Some(need) = self.need else { return Ok(batch) };
        // Frames of one stream increase, so what was already delivered is a prefix.
        let skip = batch.iter().position(|f| f.seq() >= need).unwrap_or(batch.len());
        self.replayed += skip as u64;
        let rest = &batch[skip..];
        if let Some(first) = rest.first() {
            // A sparse stream (targets) skips numbers by design.
            if first.seq() > need && !self.lossy && T::CONTIGUOUS {
                return Err(Missing { first_seq: need, last_seq: first.seq() - 1 });
            }
            self.need = None;
        }
        Ok(rest)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A frame that is only its `seq`.
    #[derive(Debug, Clone, Copy, PartialEq)]
    struct F(u64);
    impl HasSeq for F {
        fn seq(&self) -> u64 {
            self.0
        }
    }

    fn batch(seqs: std::ops::Range<u64>) -> Vec<F> {
        seqs.map(F).collect()
    }

    /// Delivers `b` (consecutive), returning the seqs delivered.
    fn data(d: &mut Delivery, b: &[F]) -> Result<Vec<u64>, Missing> {
        Ok(d.on_data(b, b.first().map_or(0, |f| f.0), Seqs::Consecutive)?.iter().map(|f| f.0).collect())
    }

    #[test]
    fn nothing_before_a_start_then_each_frame_once_across_replays() {
        let mut d = Delivery::new(Resume::FromStreamStart, false);
        assert!(data(&mut d, &batch(0..10)).unwrap().is_empty(), "before START: in the replay");
        d.on_start(0).unwrap();
        assert_eq!(data(&mut d, &batch(0..10)).unwrap(), (0..10).collect::<Vec<_>>());
        assert_eq!(data(&mut d, &batch(10..20)).unwrap(), (10..20).collect::<Vec<_>>());
        // The producer restarts: a new START, its ring from 5, then new frames.
        d.on_start(0).unwrap();
        assert_eq!(data(&mut d, &batch(5..25)).unwrap(), (20..25).collect::<Vec<_>>());
        assert_eq!(d.replayed(), 15);
        // A third START whose ring holds only what was delivered, then more.
        d.on_start(0).unwrap();
        assert!(data(&mut d, &batch(15..25)).unwrap().is_empty());
        assert_eq!(data(&mut d, &batch(25..30)).unwrap(), (25..30).collect::<Vec<_>>());
    }

    #[test]
    fn a_replay_that_no_longer_reaches_what_is_needed_names_the_missing_frames() {
        let mut d = Delivery::new(Resume::FromStreamStart, false);
        d.on_start(0).unwrap();
        data(&mut d, &batch(0..10)).unwrap();
        d.on_start(0).unwrap();
        assert_eq!(data(&mut d, &batch(14..20)), Err(Missing { first_seq: 10, last_seq: 13 }));
        // A lossy link delivers what comes.
        let mut l = Delivery::new(Resume::FromStreamStart, true);
        l.on_start(0).unwrap();
        data(&mut l, &batch(0..10)).unwrap();
        l.on_start(0).unwrap();
        assert_eq!(data(&mut l, &batch(14..20)).unwrap(), (14..20).collect::<Vec<_>>());
    }

    #[test]
    fn after_a_read_back_it_continues_at_next_and_refuses_a_recording_that_began_late() {
        let mut d = Delivery::new(Resume::After { first: 0, next: 500 }, false);
        d.on_start(0).unwrap();
        assert_eq!(data(&mut d, &batch(400..600)).unwrap(), (500..600).collect::<Vec<_>>());
        let mut late = Delivery::new(Resume::After { first: 100, next: 500 }, false);
        assert_eq!(late.on_start(0), Err(Missing { first_seq: 0, last_seq: 99 }));
        // Where the START does not say (nothing sent yet), the first frame does.
        let mut late = Delivery::new(Resume::After { first: 100, next: 500 }, false);
        late.on_start(NO_SEQ).unwrap();
        assert_eq!(data(&mut late, &batch(0..10)), Err(Missing { first_seq: 0, last_seq: 99 }));
    }

    #[test]
    fn a_restarted_stateless_consumer_takes_what_the_replay_holds() {
        let mut d = Delivery::new(Resume::FromReplay, false);
        d.on_start(0).unwrap();
        assert_eq!(data(&mut d, &batch(700..710)).unwrap(), (700..710).collect::<Vec<_>>());
        let mut from = Delivery::new(Resume::From(705), false);
        from.on_start(0).unwrap();
        assert_eq!(data(&mut from, &batch(700..710)).unwrap(), (705..710).collect::<Vec<_>>());
        assert_eq!(from.replayed(), 5);
    }
}
