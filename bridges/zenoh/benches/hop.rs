//! One hop over Zenoh on loopback beside one hop over shared memory, in one
//! run so they compare: `cargo bench -p magpipe-zenoh --bench hop`.
//!
//! Both carry raw frames stamped with their send time, from one thread to
//! another, through the engine's own ends: for Zenoh the bridge's publisher
//! and subscriber (two sessions over TCP on 127.0.0.1: encoding, the
//! replay buffer, acknowledgements included); for shared memory a stream
//! of the engine (iceoryx2). Throughput: 2·10⁶ frames in batches of 256, as
//! fast as they go (median of 3). Latency: one frame every 100 µs, p50/p99
//! of send to delivery.

use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use magpipe_pipeline::stage::{Sink, Source};
use magpipe_pipeline::transport::shm::{HeldServices, Keep, ShmOptions, ShmStreams, link_name};
use magpipe_pipeline::transport::{FrameReceiver, FrameSender};
use magpipe_schemas::RawFrame;
use magpipe_zenoh::Mode;
use magpipe_zenoh::publish::{PublishParams, Publisher, WhenFull};
use magpipe_zenoh::subscribe::{SubscribeParams, Subscriber};

const BATCH: usize = 256;
const FRAMES: u64 = 2_000_000;
const LATENCY_FRAMES: u64 = 20_000;

fn now_ns() -> f64 {
    SystemTime::now().duration_since(UNIX_EPOCH).map(|d| d.as_nanos() as f64).unwrap_or(0.0)
}

/// Frames `from..from + n`, stamped now.
fn stamped(from: u64, n: usize) -> Vec<RawFrame> {
    let t = now_ns();
    (from..from + n as u64).map(|seq| RawFrame { seq, t_s: t, ..Default::default() }).collect()
}

/// Sends `n` frames `batch` at a time with `pause` between batches.
fn send_all(n: u64, batch: usize, pause: Duration, send: &mut dyn FnMut(&[RawFrame])) {
    let mut next = 0;
    while next < n {
        let k = batch.min((n - next) as usize);
        send(&stamped(next, k));
        next += k as u64;
        if !pause.is_zero() {
            let until = Instant::now() + pause;
            while Instant::now() < until {
                std::hint::spin_loop();
            }
        }
    }
}

fn percentile(v: &mut [f64], p: f64) -> f64 {
    v.sort_by(f64::total_cmp);
    v[((v.len() - 1) as f64 * p) as usize]
}

/// Frames/s and send-to-delivery latencies (µs) over Zenoh.
fn zenoh_hop(case: &str, n: u64, batch: usize, pause: Duration) -> (f64, Vec<f64>) {
    let key = format!("bench/hop/{case}");
    let endpoint = "tcp/127.0.0.1:17501".to_string();
    let publish = PublishParams {
        key: key.clone(),
        mode: Mode::Peer,
        endpoint: endpoint.clone(),
        subscribers: vec!["b".into()],
        replay_frames: None,
        when_full: WhenFull::Wait,
        linger_s: Some(30.0),
    };
    let subscribe = SubscribeParams { key, mode: Mode::Peer, endpoint, host: "b".into() };
    let mut publisher = Publisher::<RawFrame>::open("bench", "raw", &publish).expect("publisher");
    let receiver = std::thread::spawn(move || {
        let mut sub = Subscriber::<RawFrame>::open("bench", &subscribe).expect("subscriber");
        let (mut got, mut lat, mut started) = (0u64, Vec::new(), None);
        let mut out = Vec::new();
        while sub.next_batch(&mut out).expect("receive") {
            if let Some(f) = out.first() {
                started.get_or_insert_with(Instant::now);
                lat.push((now_ns() - f.t_s) / 1e3);
                got += out.len() as u64;
            }
            out.clear();
        }
        (got, lat, started.map(|t| t.elapsed()).unwrap_or_default())
    });
    // The subscriber is there before the clock starts.
    std::thread::sleep(Duration::from_millis(500));
    send_all(n, batch, pause, &mut |f| publisher.write(f).expect("publish"));
    publisher.finish().expect("every frame confirmed");
    let (got, lat, secs) = receiver.join().expect("receiver");
    assert_eq!(got, n, "frames lost");
    (n as f64 / secs.as_secs_f64(), lat)
}

/// The same over one shared-memory stream of the engine.
fn shm_hop(case: &str, n: u64, batch: usize, pause: Duration) -> (f64, Vec<f64>) {
    let run = format!("zb{}{case}", std::process::id());
    let opts = ShmOptions { max_batch: BATCH, ..ShmOptions::new(&run) };
    let streams = ShmStreams::new(opts).expect("iceoryx2 node");
    // Made before either end opens them, as the launcher does.
    let mut held = HeldServices::default();
    streams.hold_link::<RawFrame>(&link_name("s", "c"), &mut held).expect("services");
    let mut tx = streams.fan_out::<RawFrame>("s", &["c".into()], Keep::InFlight).expect("sender");
    let receiver = std::thread::spawn(move || {
        let streams = ShmStreams::for_stage(ShmOptions { max_batch: BATCH, ..ShmOptions::new(&run) }).expect("node");
        let mut rx = streams.receiver::<RawFrame>(&link_name("s", "c")).expect("receiver");
        let (mut got, mut lat, mut started) = (0u64, Vec::new(), None);
        loop {
            let r = rx
                .receive(Duration::from_millis(100), &mut |f, _| {
                    started.get_or_insert_with(Instant::now);
                    lat.push((now_ns() - f[0].t_s) / 1e3);
                    got += f.len() as u64;
                })
                .expect("receive");
            if r == magpipe_pipeline::transport::Received::End {
                break;
            }
        }
        rx.acknowledge_end();
        (got, lat, started.map(|t| t.elapsed()).unwrap_or_default())
    });
    tx.connect(1, Duration::from_secs(10)).expect("consumer");
    send_all(n, batch, pause, &mut |f| tx.send(f).expect("send"));
    tx.end().expect("end");
    tx.await_consumers().expect("consumer done");
    let (got, lat, secs) = receiver.join().expect("receiver");
    drop(held);
    assert_eq!(got, n, "frames lost");
    (n as f64 / secs.as_secs_f64(), lat)
}

fn main() {
    println!(
        "RawFrame = {} bytes; throughput: {FRAMES} frames in batches of {BATCH} (median of 3); latency: 1 frame every 100 µs, {LATENCY_FRAMES} frames",
        std::mem::size_of::<RawFrame>()
    );
    let median = |f: &dyn Fn(usize) -> f64| {
        let mut v: Vec<f64> = (0..3).map(f).collect();
        v.sort_by(f64::total_cmp);
        v[1]
    };
    let z = median(&|r| zenoh_hop(&format!("t{r}"), FRAMES, BATCH, Duration::ZERO).0);
    let s = median(&|r| shm_hop(&format!("t{r}"), FRAMES, BATCH, Duration::ZERO).0);
    println!("1 hop, Zenoh over TCP loopback:  {:>6.2} M frames/s ({:.0} MB/s)", z / 1e6, z * 144.0 / 1e6);
    println!("1 hop, shared memory (iceoryx2): {:>6.2} M frames/s ({:.0} MB/s)", s / 1e6, s * 144.0 / 1e6);
    println!("  shared memory / Zenoh: {:.1}×", s / z);
    let pause = Duration::from_micros(100);
    let (_, mut zl) = zenoh_hop("l", LATENCY_FRAMES, 1, pause);
    let (_, mut sl) = shm_hop("l", LATENCY_FRAMES, 1, pause);
    println!(
        "latency, Zenoh: p50 {:.0} µs, p99 {:.0} µs; shared memory: p50 {:.0} µs, p99 {:.0} µs",
        percentile(&mut zl, 0.5),
        percentile(&mut zl, 0.99),
        percentile(&mut sl, 0.5),
        percentile(&mut sl, 0.99)
    );
}
