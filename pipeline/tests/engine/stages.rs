//! The stage runners over channels: a source → filter → sink chain as
//! threads, a filter that panics on one frame, a stage with two inputs.

use std::time::Duration;

use magpipe_pipeline::stage::{
    AnyInlet, Filter, Inlet, PanicPolicy, PassThrough, RunOptions, Sink, Source, StageError, StageStats, run_filter,
    run_inputs, run_sink, run_source,
};
use magpipe_pipeline::transport::{FrameSender, channel};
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

/// A producer sends batches of 10 to input `a` and the first `b_len` of
/// each to `b`, in turn, more than either buffer holds, and ends both; one
/// stage reads both with `run_inputs`. What each input handed on, and how
/// the stage ended.
fn two_inputs(b_len: usize) -> (Vec<u64>, Vec<u64>, Result<StageStats, StageError>) {
    let t = Duration::from_secs(5);
    let (mut a_tx, mut a_rx) = channel::stream::<RawFrame>("a", 2, t);
    let (mut b_tx, mut b_rx) = channel::stream::<RawFrame>("b", 2, t);
    std::thread::scope(|s| {
        s.spawn(move || {
            for k in 0..100u64 {
                let batch: Vec<RawFrame> =
                    (k * 10..k * 10 + 10).map(|seq| RawFrame { seq, ..Default::default() }).collect();
                // A stage that stopped is gone: sends then fail.
                if a_tx.send(&batch).is_err() || b_tx.send(&batch[..b_len]).is_err() {
                    return;
                }
            }
            let _ = (a_tx.end(), b_tx.end());
        });
        let (mut a, mut b) = (Vec::new(), Vec::new());
        let result = {
            let mut ia = Inlet::new("a", &mut a_rx, |f: &[RawFrame]| {
                a.extend(f.iter().map(|f| f.seq));
                Ok(())
            });
            let mut ib = Inlet::new("b", &mut b_rx, |f: &[RawFrame]| {
                b.extend(f.iter().map(|f| f.seq));
                Ok(())
            });
            run_inputs(&RunOptions::new("two"), &mut [&mut ia as &mut dyn AnyInlet, &mut ib])
        };
        drop((a_rx, b_rx));
        (a, b, result)
    })
}

/// A gap in one of two inputs stops the stage, naming that input.
#[test]
fn a_gap_in_one_of_two_inputs_stops_the_stage_naming_it() {
    // b's frames jump by 5 every 5: a gap.
    let (_, b, result) = two_inputs(5);
    let Err(StageError::Failed { stage, source }) = result else { panic!("{result:?}") };
    let message = source.to_string();
    assert_eq!(stage, "two");
    assert!(message.contains("input `b`") && message.contains("Gap"), "{message}");
    assert_eq!(b, (0..5).collect::<Vec<_>>(), "nothing after the gap is handed on");
}

/// Two inputs that one producer fills in turn and ends together: reading
/// one to its end before the other would never finish; read at once, both
/// come whole.
#[test]
fn a_stage_with_two_inputs_gets_every_frame_of_each() {
    let (a, b, result) = two_inputs(10);
    let stats = result.unwrap();
    assert_eq!(a, (0..1000).collect::<Vec<_>>());
    assert_eq!(b, (0..1000).collect::<Vec<_>>());
    assert_eq!(stats.frames_in, 2000);
    assert!(stats.input_seq.is_clean() && !stats.interrupted);
}

/// A stage's failure keeps the error it came from as its source, for a
/// caller that needs more than the sentence (a full disk, a missing file).
#[test]
fn a_stage_failure_carries_the_error_it_came_from() {
    let io = std::io::Error::new(std::io::ErrorKind::StorageFull, "No space left on device");
    let e = StageError::failed("record:raw", io);
    assert_eq!(e.to_string(), "stage `record:raw`: No space left on device");
    let source = std::error::Error::source(&e).expect("the io error is the source");
    assert_eq!(
        source.downcast_ref::<std::io::Error>().map(std::io::Error::kind),
        Some(std::io::ErrorKind::StorageFull)
    );
    // A sentence is a failure too, with itself as the source.
    let s = StageError::failed("p1", "no input 2");
    assert_eq!(s.to_string(), "stage `p1`: no input 2");
}
