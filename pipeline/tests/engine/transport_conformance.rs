//! One test suite for every transport: shared memory (iceoryx2) and channels
//! (crossbeam). Each endpoint is built inside its own thread, as a stage
//! process builds its own.

use std::sync::Mutex;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant};

use magpipe_pipeline::seq::SeqTracker;
use magpipe_pipeline::stage::{RunOptions, Sink, StageError, run_sink};
use magpipe_pipeline::transport::exactly_once::Resume;
use magpipe_pipeline::transport::shm::{ShmOptions, ShmStreams};
use magpipe_pipeline::transport::{FrameReceiver, FrameSender, OnBatch, Received, Seqs, TransportError, channel};
use magpipe_schemas::RawFrame;

type Tx = Box<dyn FrameSender<RawFrame>>;
type Rx = Box<dyn FrameReceiver<RawFrame>>;

/// Makes the two ends of one stream; each is called in the thread that uses it.
trait Carrier: Sync {
    fn sender(&self) -> Tx;
    fn receiver(&self) -> Rx {
        self.receiver_resuming(Resume::FromStreamStart)
    }
    /// A consumer that needs what `resume` says: the first, or the restart
    /// of one that dropped its receiver (a stage that died).
    fn receiver_resuming(&self, resume: Resume) -> Rx;
}

/// Restarts: the sender keeps 4096 frames and waits `restart_wait` for a
/// consumer's restart; a consumer stops reading for 100 ms before its
/// producer looks for one; two batches in flight.
const REPLAY_FRAMES: usize = 4096;
const REPLAY_CONSUMER_TIMEOUT: Duration = Duration::from_millis(100);

struct Shm(ShmOptions);

impl Shm {
    fn new(consumer_timeout: Duration) -> Self {
        static RUN: AtomicU64 = AtomicU64::new(0);
        // A run id per test: tests run in parallel and must not share services.
        // `<pid hex>p…`, so a later run's sweep removes what a killed test left.
        let id = format!("{:x}pt{}", std::process::id(), RUN.fetch_add(1, Ordering::Relaxed));
        // No replay: a consumer that stops reading is an error these tests can see.
        Self(ShmOptions { consumer_timeout, replay_frames: 0, ..ShmOptions::new(&id) })
    }

    /// One whose sender replays to a restarted consumer.
    fn replaying(restart_wait: Duration) -> Self {
        let Shm(opts) = Self::new(REPLAY_CONSUMER_TIMEOUT);
        Self(ShmOptions { replay_frames: REPLAY_FRAMES, buffer_batches: 2, restart_wait, ..opts })
    }
}

/// An endpoint with the node that owns it.
struct Owned<E> {
    _node: ShmStreams,
    end: E,
}

impl<E: FrameSender<RawFrame>> FrameSender<RawFrame> for Owned<E> {
    fn connect(&mut self, n: usize, t: Duration) -> Result<(), TransportError> {
        self.end.connect(n, t)
    }
    fn send(&mut self, f: &[RawFrame]) -> Result<(), TransportError> {
        self.end.send(f)
    }
    fn end(&mut self) -> Result<(), TransportError> {
        self.end.end()
    }
    fn await_consumers(&mut self) -> Result<(), TransportError> {
        self.end.await_consumers()
    }
    fn backpressure_waits(&self) -> u64 {
        self.end.backpressure_waits()
    }
}

impl<E: FrameReceiver<RawFrame>> FrameReceiver<RawFrame> for Owned<E> {
    fn receive(&mut self, t: Duration, f: &mut OnBatch<'_, RawFrame>) -> Result<Received, TransportError> {
        self.end.receive(t, f)
    }
    fn acknowledge_end(&mut self) {
        self.end.acknowledge_end()
    }
}

impl Carrier for Shm {
    fn sender(&self) -> Tx {
        let node = ShmStreams::new(self.0.clone()).unwrap();
        let end = node.sender::<RawFrame>("data").unwrap();
        Box::new(Owned { _node: node, end })
    }
    fn receiver_resuming(&self, resume: Resume) -> Rx {
        let node = ShmStreams::new(self.0.clone()).unwrap();
        let end = node.receiver_resuming::<RawFrame>("data", resume, false).unwrap();
        Box::new(Owned { _node: node, end })
    }
}

type Ends = (Option<channel::ChannelSender<RawFrame>>, Option<channel::ChannelReceiver<RawFrame>>);

/// The two ends, taken once each, and where restarted consumers attach.
struct Chan(Mutex<Ends>, channel::Restarts<RawFrame>);

impl Chan {
    fn new(consumer_timeout: Duration) -> Self {
        let (tx, rx) = channel::stream("data", 16, consumer_timeout);
        let restarts = tx.restarts();
        Self(Mutex::new((Some(tx), Some(rx))), restarts)
    }

    /// One whose sender replays to a restarted consumer.
    fn replaying(restart_wait: Duration) -> Self {
        let (tx, rx) = channel::stream("data", 2, REPLAY_CONSUMER_TIMEOUT);
        let tx = tx.replaying(REPLAY_FRAMES, restart_wait);
        let restarts = tx.restarts();
        Self(Mutex::new((Some(tx), Some(rx))), restarts)
    }
}

impl Carrier for Chan {
    fn sender(&self) -> Tx {
        Box::new(self.0.lock().unwrap().0.take().unwrap())
    }
    fn receiver_resuming(&self, resume: Resume) -> Rx {
        match self.0.lock().unwrap().1.take() {
            Some(mut first) => {
                first.set_resume(resume);
                Box::new(first)
            }
            None => Box::new(self.1.receiver(resume)),
        }
    }
}

fn frames(range: std::ops::Range<u64>) -> Vec<RawFrame> {
    range.map(|seq| RawFrame { seq, t_s: seq as f64, ..Default::default() }).collect()
}

/// Sends `n` frames in batches of `batch`; the consumer appears after
/// `consumer_late` and, if `slow`, sleeps every few receives. Returns the
/// seqs received.
fn transfer(c: &dyn Carrier, n: u64, batch: u64, consumer_late: Duration, slow: bool) -> (Vec<u64>, u64) {
    std::thread::scope(|s| {
        let producer = s.spawn(|| {
            let mut tx = c.sender();
            tx.connect(1, Duration::from_secs(10)).unwrap();
            let mut seq = 0;
            while seq < n {
                let end = (seq + batch).min(n);
                tx.send(&frames(seq..end)).unwrap();
                seq = end;
            }
            tx.end().unwrap();
            tx.await_consumers().unwrap();
            tx.backpressure_waits()
        });
        std::thread::sleep(consumer_late);
        let mut rx = c.receiver();
        let mut got = Vec::new();
        let mut calls = 0u64;
        let deadline = Instant::now() + Duration::from_secs(60);
        loop {
            assert!(Instant::now() < deadline, "transfer did not finish");
            match rx.receive(Duration::from_millis(200), &mut |b, _| got.extend(b.iter().map(|f| f.seq))).unwrap() {
                Received::End => break,
                _ => {
                    calls += 1;
                    if slow && calls.is_multiple_of(8) {
                        std::thread::sleep(Duration::from_millis(2));
                    }
                }
            }
        }
        rx.acknowledge_end();
        let waits = producer.join().unwrap();
        (got, waits)
    })
}

fn check_lossless(c: &dyn Carrier) {
    let n = 200_000;
    let (got, waits) = transfer(c, n, 100, Duration::ZERO, true);
    assert_eq!(got.len() as u64, n, "frames lost or duplicated");
    assert!(waits > 0, "the slow consumer held the producer back, and that was counted");
    assert!(got.iter().enumerate().all(|(i, &s)| s == i as u64), "frames out of order");
}

fn check_late_consumer(c: &dyn Carrier) {
    // The consumer's side appears 100 ms after the producer is ready to send.
    let (got, _) = transfer(c, 5_000, 7, Duration::from_millis(100), false);
    assert_eq!(got, (0..5_000).collect::<Vec<_>>());
}

fn check_stalled_consumer(c: &dyn Carrier) {
    std::thread::scope(|s| {
        let producer = s.spawn(move || {
            let mut tx = c.sender();
            tx.connect(1, Duration::from_secs(10)).unwrap();
            let started = Instant::now();
            let mut seq = 0;
            loop {
                match tx.send(&frames(seq..seq + 10)) {
                    Ok(()) => seq += 10,
                    Err(e) => return (e, seq, started.elapsed()),
                }
                assert!(started.elapsed() < Duration::from_secs(20), "a stalled consumer stalled the producer");
            }
        });
        // The consumer reads the first batch, then hangs (a stage stuck in a loop).
        let mut rx = c.receiver();
        let mut first = 0;
        while first == 0 {
            if let Received::Frames(n) = rx.receive(Duration::from_millis(100), &mut |_, _| {}).unwrap() {
                first = n;
            }
        }
        let (err, seq, took) = producer.join().unwrap();
        match err {
            TransportError::ConsumerGone { first_seq, frames, .. } => {
                assert_eq!((first_seq, frames), (seq, 10), "the error names the undelivered frames");
            }
            other => panic!("expected ConsumerGone, got {other}"),
        }
        assert!(took >= Duration::from_millis(200), "gave up after {took:?}, before the timeout");
    });
}

const DISCONTINUOUS: [&[u64]; 6] = [&[0, 1, 2, 3], &[4, 5, 5, 6], &[7, 8], &[12, 13, 14], &[15, 13], &[16, 17]];

/// Sends [`DISCONTINUOUS`] in its batches and ends the stream.
fn send_discontinuous(c: &dyn Carrier) {
    let mut tx = c.sender();
    tx.connect(1, Duration::from_secs(10)).unwrap();
    for batch in DISCONTINUOUS {
        let frames: Vec<RawFrame> = batch.iter().map(|&seq| RawFrame { seq, ..Default::default() }).collect();
        tx.send(&frames).unwrap();
    }
    tx.end().unwrap();
    tx.await_consumers().unwrap();
}

/// Frames that skip, repeat or go back, inside a batch or across two: the
/// producer vouches only for the consecutive batches (`a`), and a stage
/// counts every discontinuity as it would reading each frame (`b`).
fn check_discontinuities_are_seen(a: &dyn Carrier, b: &dyn Carrier) {
    std::thread::scope(|s| {
        s.spawn(|| send_discontinuous(a));
        let mut rx = a.receiver();
        let (mut vouched, mut got) = (Vec::new(), Vec::new());
        let deadline = Instant::now() + Duration::from_secs(20);
        let mut on_batch = |frames: &[RawFrame], v| {
            vouched.push(v);
            got.extend(frames.iter().map(|f| f.seq));
        };
        while rx.receive(Duration::from_millis(100), &mut on_batch).unwrap() != Received::End {
            assert!(Instant::now() < deadline, "the stream did not end");
        }
        rx.acknowledge_end();
        use Seqs::{Consecutive as C, Unchecked as U};
        assert_eq!(vouched, [C, U, C, C, U, C]);
        assert_eq!(got, DISCONTINUOUS.concat());
    });
    let mut seen = SeenSeqs::default();
    let stats = std::thread::scope(|s| {
        s.spawn(|| send_discontinuous(b));
        let mut rx = b.receiver();
        run_sink(&RunOptions::new("sink"), &mut seen, &mut *rx).unwrap()
    });
    assert_eq!(seen.0, DISCONTINUOUS.concat(), "the stage hands every frame on, as it came");
    let mut one_by_one = SeqTracker::new();
    DISCONTINUOUS.concat().into_iter().for_each(|seq| {
        one_by_one.observe(seq);
    });
    let r = stats.input_seq;
    assert_eq!(r, one_by_one.report());
    // 5 repeated; 9..=11 missing (across batches the producer vouched for); 13 after 15.
    assert_eq!((r.duplicates, r.gaps, r.missing, r.out_of_order), (1, 1, 3, 1), "{r}");
}

#[derive(Default)]
struct SeenSeqs(Vec<u64>);

impl Sink for SeenSeqs {
    type In = RawFrame;
    fn write(&mut self, frames: &[RawFrame]) -> Result<(), StageError> {
        self.0.extend(frames.iter().map(|f| f.seq));
        Ok(())
    }
    fn finish(&mut self) -> Result<(), StageError> {
        Ok(())
    }
}

#[test]
fn shm_producer_vouches_only_for_consecutive_batches_and_a_stage_sees_every_discontinuity() {
    check_discontinuities_are_seen(&Shm::new(Duration::from_secs(5)), &Shm::new(Duration::from_secs(5)));
}

#[test]
fn channel_producer_vouches_only_for_consecutive_batches_and_a_stage_sees_every_discontinuity() {
    check_discontinuities_are_seen(&Chan::new(Duration::from_secs(5)), &Chan::new(Duration::from_secs(5)));
}

#[test]
fn shm_is_lossless_under_backpressure() {
    check_lossless(&Shm::new(Duration::from_secs(5)));
}

#[test]
fn channel_is_lossless_under_backpressure() {
    check_lossless(&Chan::new(Duration::from_secs(5)));
}

#[test]
fn shm_loses_nothing_when_the_consumer_connects_late() {
    check_late_consumer(&Shm::new(Duration::from_secs(5)));
}

#[test]
fn channel_loses_nothing_when_the_consumer_connects_late() {
    check_late_consumer(&Chan::new(Duration::from_secs(5)));
}

#[test]
fn shm_producer_gives_up_on_a_stalled_consumer() {
    check_stalled_consumer(&Shm::new(Duration::from_millis(200)));
}

#[test]
fn channel_producer_gives_up_on_a_stalled_consumer() {
    check_stalled_consumer(&Chan::new(Duration::from_millis(200)));
}

#[test]
fn shm_lossy_link_never_makes_the_producer_wait() {
    let opts = Shm::new(Duration::from_secs(30)).0;
    std::thread::scope(|s| {
        let producer = s.spawn(|| {
            let node = ShmStreams::new(opts.clone()).unwrap();
            let mut tx = node.lossy_sender::<RawFrame>("display").unwrap();
            tx.connect(1, Duration::from_secs(10)).unwrap();
            let started = Instant::now();
            for b in 0..2_000u64 {
                tx.send(&frames(b * 10..b * 10 + 10)).unwrap();
            }
            let took = started.elapsed();
            // The end of the stream waits for room: it must not be dropped.
            tx.end().unwrap();
            tx.await_consumers().unwrap();
            took
        });
        let node = ShmStreams::new(opts.clone()).unwrap();
        let mut rx = node.receiver::<RawFrame>("display").unwrap();
        // Attach (answering the HELLO), then fall behind: read nothing for a while.
        while rx.receive(Duration::from_millis(50), &mut |_, _| {}).unwrap() == Received::Idle {}
        std::thread::sleep(Duration::from_millis(1500));
        let mut got = 0;
        let deadline = Instant::now() + Duration::from_secs(20);
        while rx.receive(Duration::from_millis(100), &mut |b, _| got += b.len()).unwrap() != Received::End {
            assert!(Instant::now() < deadline, "the end of a lossy stream must still arrive");
        }
        let took = producer.join().unwrap();
        // A lossless link would have held the producer until the consumer read (1.5 s).
        assert!(took < Duration::from_millis(1200), "a lossy link made the producer wait {took:?}");
        assert!(got < 20_000, "the consumer fell behind, so some frames were dropped: got {got}");
    });
}

/// A consumer that read frames `first..next` from the stream's recording
/// (a restarted stage, `magpipe_pipeline::input`) continues at `next`, and
/// only if the recording began where the stream began.
fn check_continues_after_what_was_read_back(carrier: &dyn Fn() -> Box<dyn Carrier>) {
    for (first, next) in [(0, 500), (100, 500)] {
        let c = carrier();
        let c = c.as_ref();
        std::thread::scope(|s| {
            let producer = s.spawn(|| {
                let mut tx = c.sender();
                tx.connect(1, Duration::from_secs(10))?;
                tx.send(&frames(0..1000))?;
                tx.end()?;
                tx.await_consumers()
            });
            let mut rx = c.receiver_resuming(Resume::After { first, next });
            let mut got = Vec::new();
            let deadline = Instant::now() + Duration::from_secs(20);
            let end = loop {
                assert!(Instant::now() < deadline, "the stream did not end");
                match rx.receive(Duration::from_millis(50), &mut |b, _| got.extend(b.iter().map(|f| f.seq))) {
                    Ok(Received::End) => break Ok(()),
                    Ok(_) => {}
                    Err(e) => break Err(e),
                }
            };
            drop(rx);
            if first == 0 {
                end.unwrap();
                assert_eq!(got, (500..1000).collect::<Vec<_>>(), "from `next` on, each once");
                producer.join().unwrap().unwrap();
            } else {
                match end {
                    Err(TransportError::Lost { first_seq: 0, last_seq: 99, .. }) => {}
                    other => panic!("expected frames 0..=99 named lost, got {other:?}"),
                }
                assert!(got.is_empty(), "nothing is delivered after a recording that starts late");
                // The producer waits for a consumer that will not come back; its error is expected.
                let _ = producer.join().unwrap();
            }
        });
    }
}

#[test]
fn shm_continues_after_what_was_read_back_and_refuses_a_recording_that_starts_late() {
    check_continues_after_what_was_read_back(&|| Box::new(Shm::replaying(Duration::from_secs(1))));
}

#[test]
fn channel_continues_after_what_was_read_back_and_refuses_a_recording_that_starts_late() {
    check_continues_after_what_was_read_back(&|| Box::new(Chan::replaying(Duration::from_secs(1))));
}

/// A consumer dies after taking 1000 frames; its restart has them from the
/// recording and is busy when its producer replays (a slow read-back), so
/// that the replay may time out and come again (over shared memory the
/// producer connects it a second time, with its `START` and ring). No frame
/// may be delivered twice (once a second `START` reset the resume point:
/// 7063 frames delivered twice in `tests/integration/faults.rs`), none lost.
fn check_a_busy_restarted_consumer_gets_each_frame_once(c: &dyn Carrier) {
    std::thread::scope(|s| {
        let (killed_tx, killed_rx) = std::sync::mpsc::channel::<()>();
        let producer = s.spawn(move || {
            let mut tx = c.sender();
            tx.connect(1, Duration::from_secs(10))?;
            tx.send(&frames(0..1000))?;
            killed_rx.recv().unwrap();
            tx.send(&frames(1000..1500))?;
            tx.end()?;
            tx.await_consumers()
        });
        // The first consumer takes all 1000 frames, then dies.
        {
            let mut rx = c.receiver();
            let mut n = 0;
            while n < 1000 {
                rx.receive(Duration::from_millis(50), &mut |b, _| n += b.len()).unwrap();
            }
        }
        killed_tx.send(()).unwrap();
        // The producer finds it gone and waits for its restart.
        std::thread::sleep(Duration::from_millis(500));
        let mut rx = c.receiver_resuming(Resume::After { first: 0, next: 1000 });
        let mut got = Vec::new();
        let deadline = Instant::now() + Duration::from_secs(5);
        while Instant::now() < deadline && got.is_empty() {
            rx.receive(Duration::from_millis(10), &mut |b, _| got.extend(b.iter().map(|f| f.seq))).unwrap();
            std::thread::sleep(Duration::from_millis(400));
        }
        let deadline = Instant::now() + Duration::from_secs(20);
        loop {
            assert!(Instant::now() < deadline, "the stream did not end");
            let r = rx.receive(Duration::from_millis(50), &mut |b, _| got.extend(b.iter().map(|f| f.seq))).unwrap();
            if matches!(r, Received::End) {
                break;
            }
        }
        rx.acknowledge_end();
        drop(rx);
        assert_eq!(got, (1000..1500).collect::<Vec<_>>(), "from `next` on, each once");
        producer.join().unwrap().unwrap();
    });
}

#[test]
fn shm_a_busy_restarted_consumer_gets_each_frame_once() {
    check_a_busy_restarted_consumer_gets_each_frame_once(&Shm::replaying(Duration::from_secs(10)));
}

#[test]
fn channel_a_busy_restarted_consumer_gets_each_frame_once() {
    check_a_busy_restarted_consumer_gets_each_frame_once(&Chan::replaying(Duration::from_secs(10)));
}

/// A consumer that goes with the end of the stream sent to it but not yet
/// read (a stage that died finishing): the producer stays until the end is
/// acknowledged, and the consumer's restart gets it, with nothing again.
/// Over shared memory a restart asks for this itself, as a restarted
/// process (`MAGPIPE_RESTARTED`, which a test thread cannot set for itself
/// alone): `tests/integration/faults.rs`,
/// `kill9_of_stages_that_finished_but_have_not_said_so_loses_nothing_and_ends_0`.
fn check_the_end_is_served_again_to_a_consumer_that_went_before_reading_it(c: &dyn Carrier) {
    std::thread::scope(|s| {
        let (read_tx, read_rx) = std::sync::mpsc::channel::<()>();
        let (ended_tx, ended_rx) = std::sync::mpsc::channel::<()>();
        let producer = s.spawn(move || {
            let mut tx = c.sender();
            tx.connect(1, Duration::from_secs(10))?;
            tx.send(&frames(0..100))?;
            read_rx.recv().unwrap();
            tx.end()?;
            ended_tx.send(()).unwrap();
            tx.await_consumers()
        });
        {
            let mut rx = c.receiver();
            let mut n = 0;
            while n < 100 {
                rx.receive(Duration::from_millis(50), &mut |b, _| n += b.len()).unwrap();
            }
            read_tx.send(()).unwrap();
            // The end is on its way to this consumer, which goes without reading it.
            ended_rx.recv().unwrap();
        }
        std::thread::sleep(Duration::from_millis(300));
        assert!(!producer.is_finished(), "the producer waits for the end to be acknowledged");
        let mut rx = c.receiver_resuming(Resume::After { first: 0, next: 100 });
        let mut got = Vec::new();
        let deadline = Instant::now() + Duration::from_secs(20);
        loop {
            assert!(Instant::now() < deadline, "the restart never got the end");
            let r = rx.receive(Duration::from_millis(50), &mut |b, _| got.extend(b.iter().map(|f| f.seq))).unwrap();
            if r == Received::End {
                break;
            }
        }
        assert!(got.is_empty(), "nothing again: {got:?}");
        rx.acknowledge_end();
        producer.join().unwrap().unwrap();
    });
}

#[test]
fn channel_the_end_is_served_again_to_a_consumer_that_went_before_reading_it() {
    check_the_end_is_served_again_to_a_consumer_that_went_before_reading_it(&Chan::replaying(Duration::from_secs(10)));
}
