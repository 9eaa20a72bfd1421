//! Throughput and latency of the engine, in one run so ratios compare:
//! `cargo bench -p magpipe-pipeline --bench chain`.
//!
//! * frames/s through a chain of 5 pass-through stages (7 processes over
//!   iceoryx2, keeping for restarts what unrecorded streams keep and what
//!   recorded ones keep; the same chain as threads over crossbeam);
//! * one hop: the framework over iceoryx2, raw iceoryx2 publish-subscribe
//!   with no framework (busy-polling subscriber, reading the first frame of
//!   each batch or every frame's `seq`), and a Unix pipe of the same bytes;
//! * per-hop latency p50/p99 at a low rate (one frame every 100 µs), the
//!   framework against raw iceoryx2.
//!
//! The binary re-runs itself with `MAGPIPE_BENCH_ROLE` set for the child
//! processes.

use std::io::{Read, Write};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use iceoryx2::prelude::*;
use magpipe_pipeline::stage::{PassThrough, RunOptions, Sink, Source, StageError, run_filter, run_sink, run_source};
use magpipe_pipeline::transport::channel;
use magpipe_pipeline::transport::shm::{Keep, ShmOptions, ShmStreams, link_name};
use magpipe_schemas::RawFrame;

const BATCH: usize = 256;
/// Rounds of the throughput cases; each case reports its median.
const ROUNDS: usize = 5;

fn now_ns() -> f64 {
    SystemTime::now().duration_since(UNIX_EPOCH).map(|d| d.as_nanos() as f64).unwrap_or(0.0)
}

/// Frames stamped with the send time in `t_s` (ns), `n` in all, `batch` at a
/// time, with an optional pause between batches; written straight into the
/// output's memory unless `through_vec`.
struct Stamped {
    next: u64,
    n: u64,
    batch: usize,
    pause: Duration,
    through_vec: bool,
}

impl Stamped {
    fn new(n: u64, batch: usize, pause: Duration, through_vec: bool) -> Self {
        Self { next: 0, n, batch, pause, through_vec }
    }

    fn due(&mut self) -> usize {
        if !self.pause.is_zero() {
            let until = Instant::now() + self.pause;
            while Instant::now() < until {
                std::hint::spin_loop();
            }
        }
        self.batch.min((self.n - self.next) as usize)
    }
}

impl Source for Stamped {
    type Out = RawFrame;
    fn next_batch(&mut self, out: &mut Vec<RawFrame>) -> Result<bool, StageError> {
        let end = self.next + self.due() as u64;
        let t = now_ns();
        out.extend((self.next..end).map(|seq| RawFrame { seq, t_s: t, ..Default::default() }));
        self.next = end;
        Ok(self.next < self.n)
    }
    fn next_len(&mut self) -> Option<usize> {
        (!self.through_vec).then(|| self.due())
    }
    fn next_into(&mut self, out: &mut [RawFrame]) -> Result<(), StageError> {
        let t = now_ns();
        for (slot, seq) in out.iter_mut().zip(self.next..) {
            *slot = RawFrame { seq, t_s: t, ..Default::default() };
        }
        self.next += out.len() as u64;
        Ok(())
    }
}

/// Counts frames and records the latency of the first frame of each batch.
#[derive(Default)]
struct Measure {
    frames: u64,
    latencies_ns: Vec<f64>,
}

impl Sink for Measure {
    type In = RawFrame;
    fn write(&mut self, frames: &[RawFrame]) -> Result<(), StageError> {
        self.frames += frames.len() as u64;
        self.latencies_ns.push(now_ns() - frames[0].t_s);
        Ok(())
    }
    fn finish(&mut self) -> Result<(), StageError> {
        Ok(())
    }
}

fn percentile(v: &mut [f64], p: f64) -> f64 {
    v.sort_by(f64::total_cmp);
    v[((v.len() - 1) as f64 * p) as usize]
}

/// The endpoints of run `run` and what its senders keep for restarts: a
/// run id ending in `s` spins 200 µs before it sleeps; one ending in `k`
/// keeps what a recorded stream keeps (`replay_frames`), any other what an
/// unrecorded one does (what is in flight); in one ending in `v` the source
/// makes its batches in a `Vec` that is copied into shared memory.
fn shm(run: &str) -> (ShmStreams, Keep) {
    let spin = if run.ends_with('s') { Duration::from_micros(200) } else { Duration::ZERO };
    let opts = ShmOptions { max_batch: BATCH, spin, ..ShmOptions::new(run) };
    let keep = if run.ends_with('k') { Keep::Recorded } else { Keep::InFlight };
    (ShmStreams::new(opts).expect("iceoryx2 node"), keep)
}

/// Child process roles.
fn child(role: &str) {
    let parts: Vec<&str> = role.split(':').collect();
    let run = parts[1];
    match parts[0] {
        "source" => {
            let (n, batch, pause_us): (u64, usize, u64) =
                (parts[2].parse().unwrap(), parts[3].parse().unwrap(), parts[4].parse().unwrap());
            let (streams, keep) = shm(run);
            let mut tx = streams.fan_out::<RawFrame>("s0", &["c1".into()], keep).unwrap();
            let mut src = Stamped::new(n, batch, Duration::from_micros(pause_us), run.ends_with('v'));
            run_source(&RunOptions::new("source"), &mut src, &mut [&mut tx]).unwrap();
        }
        "stage" => {
            let k: usize = parts[2].parse().unwrap();
            let (streams, keep) = shm(run);
            let mut rx = streams.receiver::<RawFrame>(&link_name(&format!("s{k}"), &format!("c{}", k + 1))).unwrap();
            let mut tx = streams.fan_out::<RawFrame>(&format!("s{}", k + 1), &[format!("c{}", k + 2)], keep).unwrap();
            run_filter(&RunOptions::new("stage"), &mut PassThrough::<RawFrame>::default(), &mut rx, &mut [&mut tx])
                .unwrap();
        }
        "raw-pub" => {
            let (n, batch, pause_us): (u64, usize, u64) =
                (parts[2].parse().unwrap(), parts[3].parse().unwrap(), parts[4].parse().unwrap());
            raw_publisher(run, n, batch, Duration::from_micros(pause_us));
        }
        "pipe-reader" => {
            let mut buf = vec![0u8; 1 << 16];
            let mut total = 0usize;
            let mut stdin = std::io::stdin().lock();
            loop {
                match stdin.read(&mut buf) {
                    Ok(0) | Err(_) => break,
                    Ok(k) => total += k,
                }
            }
            println!("{total}");
        }
        _ => panic!("unknown role {role}"),
    }
}

fn spawn(role: String) -> std::process::Child {
    Command::new(std::env::current_exe().unwrap()).env("MAGPIPE_BENCH_ROLE", role).spawn().expect("child starts")
}

/// Source process → `stages` pass-through processes → this process's sink.
fn process_chain(run: &str, stages: usize, n: u64, batch: usize, pause_us: u64) -> (f64, Vec<f64>) {
    let mut kids = vec![spawn(format!("source:{run}:{n}:{batch}:{pause_us}"))];
    for k in 0..stages {
        kids.push(spawn(format!("stage:{run}:{k}")));
    }
    let (streams, _) = shm(run);
    let mut rx = streams.receiver::<RawFrame>(&link_name(&format!("s{stages}"), &format!("c{}", stages + 1))).unwrap();
    let mut m = Measure::default();
    let t0 = Instant::now();
    run_sink(&RunOptions::new("sink"), &mut m, &mut rx).unwrap();
    let secs = t0.elapsed().as_secs_f64();
    // The end is acknowledged when the receiver goes; the chain waits for it.
    drop(rx);
    for mut k in kids {
        k.wait().unwrap();
    }
    assert_eq!(m.frames, n, "frames lost");
    (n as f64 / secs, m.latencies_ns)
}

fn thread_chain(stages: usize, n: u64) -> f64 {
    let t = Duration::from_secs(10);
    let mut ends: Vec<_> = (0..=stages).map(|k| channel::stream::<RawFrame>(&format!("s{k}"), 16, t)).collect();
    let t0 = Instant::now();
    let frames = std::thread::scope(|s| {
        let (mut tx0, mut rx_prev) = ends.remove(0);
        s.spawn(move || {
            run_source(&RunOptions::new("source"), &mut Stamped::new(n, BATCH, Duration::ZERO, false), &mut [&mut tx0])
                .unwrap()
        });
        for _ in 0..stages {
            let (mut tx, rx) = ends.remove(0);
            let mut input = rx_prev;
            s.spawn(move || {
                run_filter(
                    &RunOptions::new("stage"),
                    &mut PassThrough::<RawFrame>::default(),
                    &mut input,
                    &mut [&mut tx],
                )
                .unwrap()
            });
            rx_prev = rx;
        }
        let mut m = Measure::default();
        run_sink(&RunOptions::new("sink"), &mut m, &mut rx_prev).unwrap();
        m.frames
    });
    assert_eq!(frames, n);
    n as f64 / t0.elapsed().as_secs_f64()
}

type RawPort = iceoryx2::service::port_factory::publish_subscribe::PortFactory<ipc::Service, [RawFrame], ()>;

fn raw_service(run: &str) -> (Node<ipc::Service>, RawPort) {
    let mut config = Config::global_config().clone();
    config.global.prefix = FileName::new(format!("mp_{run}raw_").as_bytes()).unwrap();
    let node = NodeBuilder::new().config(&config).create::<ipc::Service>().unwrap();
    let svc = node
        .service_builder(&"raw".try_into().unwrap())
        .publish_subscribe::<[RawFrame]>()
        .enable_safe_overflow(false)
        .subscriber_max_buffer_size(16)
        .max_publishers(1)
        .max_subscribers(1)
        .open_or_create()
        .unwrap();
    (node, svc)
}

/// Raw iceoryx2: n frames in slices of `batch`, then one empty slice as the end.
fn raw_publisher(run: &str, n: u64, batch: usize, pause: Duration) {
    let (_node, svc) = raw_service(run);
    let publisher = svc
        .publisher_builder()
        .initial_max_slice_len(BATCH)
        .backpressure_strategy(BackpressureStrategy::RetryUntilDelivered)
        .create()
        .unwrap();
    while svc.dynamic_config().number_of_subscribers() < 1 {
        std::thread::sleep(Duration::from_millis(1));
    }
    // Give the subscriber time to attach its side (the framework waits for an acknowledgement instead).
    std::thread::sleep(Duration::from_millis(200));
    let mut seq = 0;
    while seq < n {
        let until = Instant::now() + pause;
        while Instant::now() < until {
            std::hint::spin_loop();
        }
        let len = batch.min((n - seq) as usize);
        let t = now_ns();
        let sample = publisher.loan_slice_uninit(len).unwrap().write_from_fn(|i| RawFrame {
            seq: seq + i as u64,
            t_s: t,
            ..Default::default()
        });
        sample.send().unwrap();
        seq += len as u64;
    }
    let end = publisher.loan_slice_uninit(0).unwrap().write_from_fn(|_| RawFrame::default());
    end.send().unwrap();
}

/// Raw iceoryx2 publish-subscribe; a run id ending in `q` reads the `seq`
/// of every frame it gets, as any consumer reads its frames (otherwise it
/// reads the first frame of each batch only, and the frames' memory never
/// moves to its core).
fn raw_iceoryx2(run: &str, n: u64, batch: usize, pause_us: u64) -> (f64, Vec<f64>) {
    let read_all = run.ends_with('q');
    let (_node, svc) = raw_service(run);
    let sub = svc.subscriber_builder().create().unwrap();
    let mut kid = spawn(format!("raw-pub:{run}:{n}:{batch}:{pause_us}"));
    let mut got = 0u64;
    let mut t0 = None;
    let mut lat = Vec::new();
    loop {
        if let Some(s) = sub.receive().unwrap() {
            if s.payload().is_empty() {
                break;
            }
            lat.push(now_ns() - s.payload()[0].t_s);
            t0.get_or_insert_with(Instant::now);
            if read_all {
                let expect = s.payload()[0].seq;
                let in_order = s.payload().iter().zip(expect..).all(|(f, seq)| f.seq == seq);
                assert!(std::hint::black_box(in_order), "raw iceoryx2 frames out of order");
            }
            got += s.payload().len() as u64;
        }
    }
    kid.wait().unwrap();
    assert_eq!(got, n, "raw iceoryx2 lost frames (its start-up hazard; see transport::shm)");
    (got as f64 / t0.map(|t| t.elapsed().as_secs_f64()).unwrap_or(f64::NAN), lat)
}

fn pipe(n: u64) -> f64 {
    let mut kid = Command::new(std::env::current_exe().unwrap())
        .env("MAGPIPE_BENCH_ROLE", "pipe-reader:x")
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .spawn()
        .unwrap();
    let mut stdin = kid.stdin.take().unwrap();
    let batch: Vec<RawFrame> = (0..BATCH as u64).map(|seq| RawFrame { seq, ..Default::default() }).collect();
    // SAFETY: RawFrame is repr(C) plain data without padding (checked in the schemas crate).
    let bytes =
        unsafe { std::slice::from_raw_parts(batch.as_ptr() as *const u8, std::mem::size_of_val(batch.as_slice())) };
    let t0 = Instant::now();
    let mut sent = 0;
    while sent < n {
        stdin.write_all(bytes).unwrap();
        sent += BATCH as u64;
    }
    drop(stdin);
    let out = kid.wait_with_output().unwrap();
    let secs = t0.elapsed().as_secs_f64();
    let total: usize = String::from_utf8_lossy(&out.stdout).trim().parse().unwrap();
    assert_eq!(total, sent as usize * std::mem::size_of::<RawFrame>());
    sent as f64 / secs
}

fn main() {
    if let Ok(role) = std::env::var("MAGPIPE_BENCH_ROLE") {
        child(&role);
        return;
    }
    set_log_level(LogLevel::Error);
    // Run ids `<pid hex>p…`: `magpipe run` sweeps what a killed bench leaves.
    let id = format!("{:x}p", std::process::id());
    let n = 2_000_000;
    // One case alone, for a profiler: `MAGPIPE_BENCH_CASE=hop`, `raw`, `rawq` or `chain`.
    match std::env::var("MAGPIPE_BENCH_CASE").as_deref() {
        Ok("hop") => {
            let (hop1, _) = process_chain(&format!("{id}b"), 0, 10 * n, BATCH, 0);
            println!("1 hop, framework over iceoryx2: {hop1:.0} frames/s");
            return;
        }
        Ok(case @ ("raw" | "rawq")) => {
            let run = if case == "raw" { format!("{id}c") } else { format!("{id}cq") };
            let (raw1, _) = raw_iceoryx2(&run, 10 * n, BATCH, 0);
            println!("1 hop, raw iceoryx2 ({case}): {raw1:.0} frames/s");
            return;
        }
        Ok("chain") => {
            let (chain5, _) = process_chain(&format!("{id}a"), 5, 5 * n, BATCH, 0);
            println!("5 pass-through processes over iceoryx2: {chain5:.0} frames/s");
            return;
        }
        _ => {}
    }
    println!(
        "RawFrame = {} bytes, batches of {BATCH}, {n} frames per throughput case (10× for one hop), \
         median of {ROUNDS} rounds, the cases interleaved",
        std::mem::size_of::<RawFrame>()
    );
    let hop_n = 10 * n;
    // Each case's run id starts with its letter(s), then the round.
    type Case<'a> = (&'a str, &'a dyn Fn(&str) -> f64);
    let cases: [Case; 10] = [
        ("5 pass-through processes over iceoryx2", &|r| process_chain(&format!("{id}{r}a"), 5, n, BATCH, 0).0),
        ("  the same, every stream kept as if recorded", &|r| process_chain(&format!("{id}{r}hk"), 5, n, BATCH, 0).0),
        ("5 pass-through threads over crossbeam", &|_| thread_chain(5, n)),
        ("1 hop, framework over iceoryx2", &|r| process_chain(&format!("{id}{r}b"), 0, hop_n, BATCH, 0).0),
        ("  the same, kept as if recorded", &|r| process_chain(&format!("{id}{r}ik"), 0, hop_n, BATCH, 0).0),
        ("  the same, the source's batches copied in", &|r| process_chain(&format!("{id}{r}kv"), 0, hop_n, BATCH, 0).0),
        ("  the same spinning 200 µs before it sleeps", &|r| {
            process_chain(&format!("{id}{r}js"), 0, hop_n, BATCH, 0).0
        }),
        ("1 hop, raw iceoryx2 (busy-poll)", &|r| raw_iceoryx2(&format!("{id}{r}c"), hop_n, BATCH, 0).0),
        ("  the same reading every frame's seq", &|r| raw_iceoryx2(&format!("{id}{r}cq"), hop_n, BATCH, 0).0),
        ("1 hop, Unix pipe of the same bytes", &|_| pipe(hop_n)),
    ];
    let mut rates = vec![Vec::new(); cases.len()];
    for round in 0..ROUNDS {
        for (k, (_, run)) in cases.iter().enumerate() {
            rates[k].push(run(&format!("r{round}")));
        }
    }
    let median: Vec<f64> = rates.iter_mut().map(|v| percentile(v, 0.5)).collect();
    println!("{:<44} {:>14} {:>14} {:>14}", "case", "frames/s", "min", "max");
    for ((name, _), (m, v)) in cases.iter().zip(median.iter().zip(&rates)) {
        println!("{name:<44} {m:>14.0} {:>14.0} {:>14.0}", v[0], v[v.len() - 1]);
    }
    let [chain5, _, threads5, hop1, _, _, hop1_spin, raw1, raw1_read, pipe1] = median[..] else { unreachable!() };
    println!(
        "ratios of medians: processes/threads {:.2}, framework/raw iceoryx2 {:.2} (both polling: {:.2}; \
         raw reading every frame: {:.2}, both polling {:.2}), framework/pipe {:.2}",
        chain5 / threads5,
        hop1 / raw1,
        hop1_spin / raw1,
        hop1 / raw1_read,
        hop1_spin / raw1_read,
        hop1 / pipe1
    );

    // Latency at a low rate: one frame per batch, a batch every 100 µs.
    let pct = |v: &mut Vec<f64>| (percentile(v, 0.5) / 1e3, percentile(v, 0.99) / 1e3);
    let (_, mut raw) = raw_iceoryx2(&format!("{id}r"), 20_000, 1, 100);
    let (_, mut sleep1) = process_chain(&format!("{id}d"), 0, 20_000, 1, 100);
    let (_, mut spin1) = process_chain(&format!("{id}fs"), 0, 20_000, 1, 100);
    let (_, mut spin5) = process_chain(&format!("{id}gs"), 5, 20_000, 1, 100);
    println!("latency of one hop, 1 frame every 100 µs:          p50 µs    p99 µs");
    for (name, v) in [
        ("raw iceoryx2, busy-poll", &mut raw),
        ("framework, sleeps on the event", &mut sleep1),
        ("framework, spins 200 µs then sleeps", &mut spin1),
    ] {
        let (a, b) = pct(v);
        println!("  {name:<44} {a:>8.1} {b:>9.1}");
    }
    let (a, b) = pct(&mut spin5);
    println!(
        "  {:<44} {:>8.1} {:>9.1}   (6 hops: p50 {a:.1}, p99 {b:.1})",
        "framework, spinning, 5 stages, per hop",
        a / 6.0,
        b / 6.0
    );
}
