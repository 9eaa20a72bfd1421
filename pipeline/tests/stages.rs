//! The stage runners over channels: a source → filter → sink chain as
//! threads, and a filter that panics on one frame.

use std::time::Duration;

use magpipe_pipeline::stage::{
    Filter, PanicPolicy, PassThrough, RunOptions, Sink, Source, StageError, run_filter, run_sink, run_source,
};
use magpipe_pipeline::transport::channel;
use magpipe_schemas::RawFrame;

struct Counter {
    next: u64,
    n: u64,
}

impl Source for Counter {
    type Out = RawFrame;
    fn next_batch(&mut self, out: &mut Vec<RawFrame>) -> Result<bool, StageError> {
        let end = (self.next + 97).min(self.n);
        out.extend((self.next..end).map(|seq| RawFrame { seq, ..Default::default() }));
        self.next = end;
        Ok(self.next < self.n)
    }
}

#[derive(Default)]
struct Collect(Vec<u64>, bool);

impl Sink for Collect {
    type In = RawFrame;
    fn write(&mut self, frames: &[RawFrame]) -> Result<(), StageError> {
        self.0.extend(frames.iter().map(|f| f.seq));
        Ok(())
    }
    fn finish(&mut self) -> Result<(), StageError> {
        self.1 = true;
        Ok(())
    }
}

/// Panics on seq 1234.
struct Fragile;

impl Filter for Fragile {
    type In = RawFrame;
    type Out = RawFrame;
    fn process(&mut self, input: &[RawFrame], out: &mut Vec<RawFrame>) -> Result<(), StageError> {
        for f in input {
            assert!(f.seq != 1234, "bad frame");
            out.push(*f);
        }
        Ok(())
    }
}

/// [`Fragile`] writing straight into the output's memory (one frame per frame).
struct FragileInPlace;

impl Filter for FragileInPlace {
    type In = RawFrame;
    type Out = RawFrame;
    const ONE_TO_ONE: bool = true;
    fn process(&mut self, input: &[RawFrame], out: &mut Vec<RawFrame>) -> Result<(), StageError> {
        Fragile.process(input, out)
    }
    fn process_into(&mut self, input: &[RawFrame], out: &mut [RawFrame]) -> Result<(), StageError> {
        for (f, o) in input.iter().zip(out) {
            assert!(f.seq != 1234, "bad frame");
            *o = *f;
        }
        Ok(())
    }
}

fn chain<F: Filter<In = RawFrame, Out = RawFrame> + Send>(
    n: u64,
    filter: F,
    policy: PanicPolicy,
) -> (Result<Vec<u64>, StageError>, Result<(), StageError>) {
    let t = Duration::from_secs(5);
    let (mut a_tx, mut a_rx) = channel::stream::<RawFrame>("a", 4, t);
    let (mut b_tx, mut b_rx) = channel::stream::<RawFrame>("b", 4, t);
    std::thread::scope(|s| {
        s.spawn(move || {
            run_source(&RunOptions::new("source"), &mut Counter { next: 0, n }, &mut [&mut a_tx]).map(|_| ())
        });
        let mid = s.spawn(move || {
            let mut filter = filter;
            let opts = RunOptions { panic_policy: policy, ..RunOptions::new("middle") };
            run_filter(&opts, &mut filter, &mut a_rx, &mut [&mut b_tx]).map(|stats| {
                assert_eq!(stats.input_seq.frames, n);
                assert!(stats.input_seq.is_clean());
            })
        });
        let mut sink = Collect::default();
        let r = run_sink(&RunOptions::new("sink"), &mut sink, &mut b_rx).map(|_| {
            assert!(sink.1, "sink finished");
            sink.0
        });
        (r, mid.join().unwrap())
    })
}

#[test]
fn a_chain_of_threads_delivers_every_frame_once_in_order() {
    let (got, mid) = chain(100_000, PassThrough::<RawFrame>::default(), PanicPolicy::Stop);
    mid.unwrap();
    assert_eq!(got.unwrap(), (0..100_000).collect::<Vec<_>>());
}

#[test]
fn a_panic_skips_exactly_that_frame_under_policy_skip() {
    let want: Vec<u64> = (0..5_000).filter(|&s| s != 1234).collect();
    let (got, mid) = chain(5_000, Fragile, PanicPolicy::Skip);
    mid.unwrap();
    assert_eq!(got.unwrap(), want);
    let (got, mid) = chain(5_000, FragileInPlace, PanicPolicy::Skip);
    mid.unwrap();
    assert_eq!(got.unwrap(), want, "a one-to-one filter too");
}

#[test]
fn a_panic_stops_the_stage_with_the_seq_under_policy_stop() {
    let (got, mid) = chain(5_000, Fragile, PanicPolicy::Stop);
    match mid {
        Err(StageError::Panicked { seq, stage, message }) => {
            assert_eq!((seq, stage.as_str()), (1234, "middle"));
            assert!(message.contains("bad frame"));
        }
        other => panic!("expected a panic report, got {other:?}"),
    }
    // Downstream sees the producer vanish without an end: an error, not a silent short stream.
    assert!(got.is_err());
}
