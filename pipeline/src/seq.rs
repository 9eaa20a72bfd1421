//! Sequence-number continuity of a frame stream.

/// What one frame's `seq` says about the stream.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SeqEvent {
    /// The next expected number (or the first frame).
    InOrder,
    /// Frames `expected..seq` are missing.
    Gap { expected: u64, seq: u64 },
    /// `seq` was already seen as the latest frame.
    Duplicate { seq: u64 },
    /// `seq` is older than the latest frame `latest`.
    OutOfOrder { seq: u64, latest: u64 },
}

/// Counts over a whole stream.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct SeqReport {
    pub frames: u64,
    pub gaps: u64,
    /// Frames missing in all gaps together.
    pub missing: u64,
    pub duplicates: u64,
    pub out_of_order: u64,
    pub first: Option<u64>,
    pub last: Option<u64>,
}

impl SeqReport {
    pub fn is_clean(&self) -> bool {
        self.gaps == 0 && self.duplicates == 0 && self.out_of_order == 0
    }
}

impl std::fmt::Display for SeqReport {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match (self.first, self.last) {
            (Some(a), Some(b)) => write!(f, "{} frames, seq {a}..={b}", self.frames)?,
            _ => write!(f, "no frames")?,
        }
        write!(
            f,
            "; {} gaps ({} frames missing), {} duplicates, {} out of order",
            self.gaps, self.missing, self.duplicates, self.out_of_order
        )
    }
}

/// Tracks one stream. The latest `seq` is the reference: a number below it
/// is out of order (or a duplicate when equal), never a negative gap.
#[derive(Debug, Clone, Default)]
pub struct SeqTracker {
    report: SeqReport,
}

impl SeqTracker {
    pub fn new() -> Self {
        Self::default()
    }

    pub fn observe(&mut self, seq: u64) -> SeqEvent {
        let r = &mut self.report;
        r.frames += 1;
        let event = match r.last {
            None => {
                r.first = Some(seq);
                SeqEvent::InOrder
            }
            Some(latest) if seq == latest => SeqEvent::Duplicate { seq },
            Some(latest) if seq < latest => SeqEvent::OutOfOrder { seq, latest },
            Some(latest) if seq == latest + 1 => SeqEvent::InOrder,
            Some(latest) => SeqEvent::Gap { expected: latest + 1, seq },
        };
        match event {
            SeqEvent::InOrder => r.last = Some(seq),
            SeqEvent::Gap { expected, seq } => {
                r.gaps += 1;
                r.missing += seq - expected;
                r.last = Some(seq);
            }
            SeqEvent::Duplicate { .. } => r.duplicates += 1,
            SeqEvent::OutOfOrder { .. } => r.out_of_order += 1,
        }
        event
    }

    /// Takes a whole batch at once when it simply continues the stream
    /// (each `seq` one more than the last): `true`. Otherwise nothing is
    /// taken and the caller observes its frames one by one.
    pub fn observe_run(&mut self, seqs: impl ExactSizeIterator<Item = u64> + Clone) -> bool {
        let n = seqs.len();
        let mut it = seqs.clone();
        let Some(first) = it.next() else { return true };
        seqs.enumerate().all(|(i, s)| first.checked_add(i as u64) == Some(s)) && self.observe_consecutive(first, n)
    }

    /// [`SeqTracker::observe_run`] of `n` frames known to be numbered
    /// `first, first + 1, …` (their producer checked them).
    pub fn observe_consecutive(&mut self, first: u64, n: usize) -> bool {
        if n == 0 {
            return true;
        }
        let Some(last) = first.checked_add(n as u64 - 1) else { return false };
        if self.report.last.is_some_and(|l| l.checked_add(1) != Some(first)) {
            return false;
        }
        let r = &mut self.report;
        r.first.get_or_insert(first);
        r.frames += n as u64;
        r.last = Some(last);
        true
    }

    pub fn report(&self) -> SeqReport {
        self.report
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn classifies_gaps_duplicates_and_reordering() {
        let mut t = SeqTracker::new();
        let events: Vec<_> = [5, 6, 6, 9, 7, 10].into_iter().map(|s| t.observe(s)).collect();
        assert_eq!(
            events,
            vec![
                SeqEvent::InOrder,
                SeqEvent::InOrder,
                SeqEvent::Duplicate { seq: 6 },
                SeqEvent::Gap { expected: 7, seq: 9 },
                SeqEvent::OutOfOrder { seq: 7, latest: 9 },
                SeqEvent::InOrder,
            ]
        );
        let r = t.report();
        assert_eq!((r.frames, r.gaps, r.missing, r.duplicates, r.out_of_order), (6, 1, 2, 1, 1));
        assert_eq!((r.first, r.last), (Some(5), Some(10)));
        assert!(!r.is_clean());
    }

    #[test]
    fn a_run_is_taken_whole_only_when_it_continues_the_stream() {
        let mut t = SeqTracker::new();
        assert!(t.observe_run([3, 4, 5, 6].into_iter()));
        assert!(t.observe_run([7, 8].into_iter()));
        assert!(!t.observe_run([10, 11].into_iter()), "a gap");
        assert!(!t.observe_run([9, 10, 10].into_iter()), "a duplicate inside");
        assert!(!t.observe_run([8, 9].into_iter()), "a repeat");
        let r = t.report();
        assert_eq!((r.frames, r.first, r.last), (6, Some(3), Some(8)));
        assert!(r.is_clean());
        // What was refused is observed frame by frame, as before.
        for s in [9, 10, 10] {
            t.observe(s);
        }
        assert_eq!((t.report().frames, t.report().duplicates), (9, 1));
    }
}
