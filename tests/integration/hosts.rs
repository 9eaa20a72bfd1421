//! One pipeline on two hosts, as two `magpipe run --host` processes on
//! loopback with the raw stream crossing over Zenoh (docs/engine.md,
//! "Across hosts"): every frame on both sides exactly once and in order,
//! the link cut and restored mid-run included; a subscriber further behind
//! than the publisher keeps fails naming the frames.

use crate::support;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use crate::support::{Run, check_test_signal, exe, pipeline, repo};
use magpipe_schemas::io::parquet::read_parquet;
use magpipe_schemas::{CorrectedFrame, RawFrame, Record};
use magpipe_twin::{Scenario, Twin};

/// `magpipe zenoh-router` on a port, killed (SIGKILL) when dropped.
struct Router(Child);

impl Router {
    fn start(port: u16) -> Self {
        let child = Command::new(exe())
            .args(["zenoh-router", &format!("tcp/127.0.0.1:{port}")])
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .unwrap();
        Self(child)
    }
}

impl Drop for Router {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// The instrument makes the test signal (`frames` at `rate_hz`, or as fast
/// as it goes) and records it; the ground station passes it through a
/// stage and records both.
fn chain(port: u16, frames: u64, rate_hz: Option<f64>, network: &str) -> String {
    let rate = rate_hz.map(|r| format!(", rate_hz = {r}")).unwrap_or_default();
    format!(
        r#"[pipeline]
name = "hosts-{port}"
record = ["raw", "p1"]

[network]
router = "tcp/127.0.0.1:{port}"
{network}

[hosts.instrument]
[hosts.ground]

[[stage]]
name = "source"
host = "instrument"
kind = "test-signal"
outputs = ["raw"]
params = {{ frames = {frames}{rate} }}

[[stage]]
name = "p1"
host = "ground"
kind = "passthrough"
inputs = ["raw"]
outputs = ["p1"]
"#
    )
}

fn counter(m: &serde_json::Value, stage: &str, key: &str) -> u64 {
    let s = m["stages"].as_array().unwrap().iter().find(|s| s["name"] == stage).unwrap();
    s["report"]["counters"][key].as_u64().unwrap_or_else(|| panic!("no counter {key} in {s}"))
}

/// Waits until `run` has recorded `rows` rows of `stream`; fails when it ends first.
fn wait_rows(run: &mut Run, stream: &str, rows: u64) {
    let dir = run.out.join(stream);
    let deadline = Instant::now() + Duration::from_secs(120);
    while support::recorded_rows(&dir) < rows {
        assert!(run.child.try_wait().unwrap().is_none(), "the run ended early:\n{}", run.log());
        assert!(Instant::now() < deadline, "{}: fewer than {rows} rows:\n{}", dir.display(), run.log());
        std::thread::sleep(Duration::from_millis(5));
    }
}

/// Both hosts of `p` started through a router on `port`, the ground first
/// (its subscriber is there before the instrument's first frame), the router
/// killed once the ground has recorded `rows` rows and restarted `away`
/// later: `(ground, instrument, router)`.
fn cut_router_midway(p: &Path, port: u16, rows: u64, away: Duration) -> (Run, Run, Router) {
    let dir = p.parent().unwrap();
    let router = Router::start(port);
    let mut ground = Run::start(p, &dir.join("ground"), &["--host", "ground"]);
    std::thread::sleep(Duration::from_millis(300));
    let instrument = Run::start(p, &dir.join("instrument"), &["--host", "instrument"]);
    wait_rows(&mut ground, "raw", rows);
    drop(router);
    std::thread::sleep(away);
    (ground, instrument, Router::start(port))
}

#[test]
fn two_hosts_lose_and_duplicate_nothing_when_their_router_is_stopped_and_restarted_mid_run() {
    // 20 kHz for 12 s, cut after 3 s for 4 s: the publisher keeps 65 536
    // frames, fewer than the 80 000 of the cut, so it publishes into the cut
    // and then waits for the ground. Slow enough that the ground keeps up
    // beside the full-speed test and a loaded machine (at 100 kHz it fell
    // behind there, the publisher's buffer was full before the cut and
    // nothing was in flight to recover).
    lose_nothing_over_a_router_cut(17461, 240_000, Some(20_000.0), 60_000, Duration::from_secs(4));
}

#[test]
fn the_same_at_full_speed() {
    lose_nothing_over_a_router_cut(17466, 1_500_000, None, 100_000, Duration::from_secs(2));
}

fn lose_nothing_over_a_router_cut(port: u16, frames: u64, rate_hz: Option<f64>, cut_at_rows: u64, away: Duration) {
    let dir = tempfile::tempdir().unwrap();
    let p = pipeline(dir.path(), "hosts", &chain(port, frames, rate_hz, "replay_frames = 65536"));
    let (mut ground, mut instrument, _router) = cut_router_midway(&p, port, cut_at_rows, away);
    assert_eq!(instrument.wait(Duration::from_secs(180)), Some(0), "{}", instrument.log());
    assert_eq!(ground.wait(Duration::from_secs(60)), Some(0), "{}", ground.log());
    assert_eq!(check_test_signal(&instrument.out.join("raw"), frames), Ok(frames));
    assert_eq!(check_test_signal(&ground.out.join("raw"), frames), Ok(frames));
    assert_eq!(check_test_signal(&ground.out.join("p1"), frames), Ok(frames));
    let m = ground.manifest();
    assert_eq!(m["status"], "complete", "{m}");
    // Paced, the instrument goes on publishing into the cut until its
    // buffer is full: those frames are lost in flight and come again by
    // the replay. At full speed the buffer is full before the cut and the
    // publisher may be waiting for acknowledgements with nothing in
    // flight when the link goes (seen on a loaded machine: nothing to
    // recover), so there only the frames themselves are checked.
    let recovered = counter(&m, "zenoh-in:raw", "bridge_recovered_frames");
    if rate_hz.is_some() {
        assert!(recovered > 0 && counter(&m, "zenoh-in:raw", "bridge_gaps") > 0, "{m}");
    }
    eprintln!(
        "recovered {recovered} frames in {} gaps, {} duplicates skipped",
        counter(&m, "zenoh-in:raw", "bridge_gaps"),
        counter(&m, "zenoh-in:raw", "bridge_duplicates")
    );
}

#[test]
fn a_subscriber_away_longer_than_the_publisher_keeps_fails_naming_the_frames_and_the_instrument_keeps_all() {
    let dir = tempfile::tempdir().unwrap();
    let port = 17471;
    let frames = 800_000;
    // 1.3 s of frames kept: a slow start of the ground station (seen: 0.17 s
    // on a busy machine) loses nothing, the router's 4 s away does.
    let network = "replay_frames = 131072\nwhen_full = \"drop-oldest\"\nlinger_s = 3";
    let p = pipeline(dir.path(), "hosts", &chain(port, frames, Some(100_000.0), network));
    let (mut ground, mut instrument, _router) = cut_router_midway(&p, port, 50_000, Duration::from_secs(4));
    // The ground station cannot have frames the instrument no longer holds.
    assert_eq!(ground.wait(Duration::from_secs(120)), Some(1), "{}", ground.log());
    let log = ground.log();
    assert!(log.contains("are lost") && log.contains("replay_frames"), "{log}");
    // What is lost is what the cut took, not the start.
    let from: u64 = log
        .split("frames from ")
        .nth(1)
        .and_then(|t| t.split(' ').next())
        .and_then(|n| n.parse().ok())
        .unwrap_or_else(|| panic!("no `frames from N`: {log}"));
    assert!(from >= 50_000, "lost from {from}, before the cut:\n{log}");
    // The instrument did not wait on the link: its recording is whole; its
    // bridge says the ground station did not confirm.
    assert_eq!(instrument.wait(Duration::from_secs(120)), Some(1), "{}", instrument.log());
    assert!(instrument.log().contains("not confirmed"), "{}", instrument.log());
    assert_eq!(check_test_signal(&instrument.out.join("raw"), frames), Ok(frames));
}

fn seqs<R: Record>(dir: &Path) -> Vec<u64> {
    let mut out = Vec::new();
    for part in magpipe_pipeline::recorder::existing_parts(dir) {
        out.extend(read_parquet::<R>(&part).unwrap().0.iter().map(Record::seq));
    }
    out
}

/// `examples/pipelines/two-hosts.toml` with the twin's own calibration, its
/// scenario paths absolute and its port `port`.
fn two_hosts_example(dir: &Path, port: u16) -> (PathBuf, u64) {
    let scenario = repo("examples/scenarios/survey-grid.toml");
    let mut l = Scenario::load(&scenario).unwrap();
    l.scenario.precal = None;
    l.scenario.bench = None;
    let twin = Twin::new(l).unwrap();
    let cal = dir.join("truth.toml");
    twin.truth_calibration().save(&cal).unwrap();
    let text = std::fs::read_to_string(repo("examples/pipelines/two-hosts.toml"))
        .unwrap()
        .replace("../../out/bench/calibration.toml", cal.to_str().unwrap())
        .replace("../scenarios/", repo("examples/scenarios/").to_str().unwrap())
        .replace("127.0.0.1:7450", &format!("127.0.0.1:{port}"));
    (pipeline(dir, "two-hosts", &text), twin.frame_count())
}

#[test]
fn the_two_hosts_example_acquires_on_one_and_corrects_and_locates_on_the_other() {
    let dir = tempfile::tempdir().unwrap();
    let (p, n) = two_hosts_example(dir.path(), 17481);
    // The ground station first: it waits for the instrument.
    let mut ground = Run::start(&p, &dir.path().join("ground"), &["--host", "ground"]);
    std::thread::sleep(Duration::from_millis(300));
    let mut instrument = Run::start(&p, &dir.path().join("instrument"), &["--host", "instrument"]);
    assert_eq!(instrument.wait(Duration::from_secs(300)), Some(0), "{}", instrument.log());
    assert_eq!(ground.wait(Duration::from_secs(60)), Some(0), "{}", ground.log());
    let all: Vec<u64> = (0..n).collect();
    assert_eq!(seqs::<RawFrame>(&instrument.out.join("raw")), all);
    assert_eq!(seqs::<RawFrame>(&ground.out.join("raw")), all);
    assert_eq!(seqs::<CorrectedFrame>(&ground.out.join("corrected")), all);
    let targets = support::recorded_rows(&ground.out.join("targets"));
    assert!(targets >= 4, "the grid's four dipoles: {targets} passes located");
    // Each host records only the streams it has.
    assert!(!instrument.out.join("corrected").exists());
    for run in [&instrument, &ground] {
        assert!(!run.log().contains("WARN"), "a normal run warns nothing:\n{}", run.log());
    }
}

/// A TCP relay from `from` to `to` on loopback whose connections the test
/// cuts: the link between two peers, dropped and restored.
struct Relay {
    cut: std::sync::Arc<std::sync::atomic::AtomicBool>,
    streams: std::sync::Arc<std::sync::Mutex<Vec<std::net::TcpStream>>>,
}

impl Relay {
    fn start(from: u16, to: u16) -> Self {
        use std::net::{TcpListener, TcpStream};
        use std::sync::atomic::Ordering;
        let cut = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
        let streams = std::sync::Arc::new(std::sync::Mutex::new(Vec::<TcpStream>::new()));
        let (c, s) = (cut.clone(), streams.clone());
        std::thread::spawn(move || {
            let listener = TcpListener::bind(("127.0.0.1", from)).unwrap();
            listener.set_nonblocking(true).unwrap();
            loop {
                match listener.accept() {
                    // While cut, a connection is refused at once.
                    Ok((inbound, _)) if c.load(Ordering::Relaxed) => drop(inbound),
                    Ok((inbound, _)) => {
                        inbound.set_nonblocking(false).unwrap();
                        let Ok(outbound) = TcpStream::connect(("127.0.0.1", to)) else { continue };
                        for (mut a, mut b) in [
                            (inbound.try_clone().unwrap(), outbound.try_clone().unwrap()),
                            (outbound.try_clone().unwrap(), inbound.try_clone().unwrap()),
                        ] {
                            std::thread::spawn(move || {
                                let _ = std::io::copy(&mut a, &mut b);
                                let _ = b.shutdown(std::net::Shutdown::Both);
                            });
                        }
                        s.lock().unwrap().extend([inbound, outbound]);
                    }
                    Err(_) => std::thread::sleep(Duration::from_millis(5)),
                }
            }
        });
        Self { cut, streams }
    }

    /// Drops every connection and refuses new ones for `away`.
    fn cut_for(&self, away: Duration) {
        use std::sync::atomic::Ordering;
        self.cut.store(true, Ordering::Relaxed);
        for s in self.streams.lock().unwrap().drain(..) {
            let _ = s.shutdown(std::net::Shutdown::Both);
        }
        std::thread::sleep(away);
        self.cut.store(false, Ordering::Relaxed);
    }
}

#[test]
fn bridges_written_by_hand_between_peers_recover_what_a_dropped_connection_lost() {
    let dir = tempfile::tempdir().unwrap();
    let (publisher, relay) = (17491, 17492);
    let frames = 600_000;
    let instrument = pipeline(
        dir.path(),
        "instrument",
        &format!(
            r#"[pipeline]
name = "instrument"
record = ["raw"]

[[stage]]
name = "source"
kind = "test-signal"
outputs = ["raw"]
params = {{ frames = {frames}, rate_hz = 100000.0 }}

[[stage]]
name = "uplink"
kind = "zenoh-publish"
input_type = "raw_frame"
inputs = ["raw"]
params = {{ key = "test/peers/raw", endpoint = "tcp/127.0.0.1:{publisher}", subscribers = ["ground"], replay_frames = 65536 }}
"#
        ),
    );
    let ground = pipeline(
        dir.path(),
        "ground",
        &format!(
            r#"[pipeline]
name = "ground"
record = ["raw", "p1"]

[[stage]]
name = "downlink"
kind = "zenoh-subscribe"
output_type = "raw_frame"
outputs = ["raw"]
params = {{ key = "test/peers/raw", endpoint = "tcp/127.0.0.1:{relay}", host = "ground" }}

[[stage]]
name = "p1"
kind = "passthrough"
inputs = ["raw"]
outputs = ["p1"]
"#
        ),
    );
    let link = Relay::start(relay, publisher);
    let mut a = Run::start(&instrument, &dir.path().join("instrument"), &[]);
    let mut b = Run::start(&ground, &dir.path().join("ground"), &[]);
    wait_rows(&mut b, "raw", 100_000);
    link.cut_for(Duration::from_secs(2));
    assert_eq!(a.wait(Duration::from_secs(180)), Some(0), "{}", a.log());
    assert_eq!(b.wait(Duration::from_secs(60)), Some(0), "{}", b.log());
    assert_eq!(check_test_signal(&a.out.join("raw"), frames), Ok(frames));
    assert_eq!(check_test_signal(&b.out.join("raw"), frames), Ok(frames));
    assert_eq!(check_test_signal(&b.out.join("p1"), frames), Ok(frames));
    let m = b.manifest();
    let recovered = counter(&m, "downlink", "bridge_recovered_frames");
    assert!(recovered > 0, "the cut lost nothing in flight, so it tested nothing: {m}");
    eprintln!("peers: recovered {recovered} frames in {} gaps", counter(&m, "downlink", "bridge_gaps"));
}
