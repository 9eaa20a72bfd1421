//! A live instrument over TCP and UDP: streaming a session through a local
//! socket gives the same recording as the file, and a malformed line is
//! reported with its content.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use crate::support::repo;
use magpipe_pipeline::recorder::existing_parts;
use magpipe_schemas::RawFrame;
use magpipe_schemas::io::{csv, parquet};

/// Simulates the default session into `tmp/session`, with a CSV copy.
fn simulated_session(tmp: &Path) -> PathBuf {
    let session = tmp.join("session");
    let sim = Command::new(crate::support::exe())
        .arg("simulate")
        .arg(repo("examples/scenarios/paper-bench.toml"))
        .arg("--out")
        .arg(&session)
        .arg("--csv")
        .output()
        .unwrap();
    assert!(sim.status.success(), "{}", String::from_utf8_lossy(&sim.stderr));
    session
}

/// Starts `magpipe run` on a one-stage pipeline (`acquire` with `params`,
/// its stream recorded to `tmp/run/raw`).
fn start_live_run(tmp: &Path, params: &str) -> Child {
    let pipeline = tmp.join("live.toml");
    let text = format!(
        "[pipeline]\nname = \"live\"\nrecord = [\"raw\"]\n\n[[stage]]\nname = \"instrument\"\nkind = \"acquire\"\noutputs = [\"raw\"]\nparams = {{ {params} }}\n"
    );
    std::fs::write(&pipeline, text).unwrap();
    Command::new(crate::support::exe())
        .arg("run")
        .arg(&pipeline)
        .arg("--out")
        .arg(tmp.join("run"))
        .stderr(Stdio::piped())
        .spawn()
        .unwrap()
}

/// Waits for the run; returns its log and the recorded frames.
fn finish(run: Child, tmp: &Path) -> (String, Vec<RawFrame>) {
    let done = run.wait_with_output().unwrap();
    let log = String::from_utf8_lossy(&done.stderr).into_owned();
    assert!(done.status.success(), "{log}");
    let frames = existing_parts(&tmp.join("run/raw"))
        .iter()
        .flat_map(|p| parquet::read_parquet::<RawFrame>(p).unwrap().0)
        .collect();
    (log, frames)
}

fn same(a: &[RawFrame], b: &[RawFrame]) -> bool {
    a.len() == b.len() && format!("{a:?}") == format!("{b:?}")
}

#[test]
fn tcp_stream_records_the_same_frames_as_the_file() {
    let tmp = tempfile::tempdir().unwrap();
    let session = simulated_session(tmp.path());
    let port = std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port();
    let run = start_live_run(tmp.path(), &format!("listen = \"127.0.0.1:{port}\""));
    let deadline = Instant::now() + Duration::from_secs(20);
    let mut sock = loop {
        match std::net::TcpStream::connect(("127.0.0.1", port)) {
            Ok(s) => break s,
            Err(_) if Instant::now() < deadline => std::thread::sleep(Duration::from_millis(20)),
            Err(e) => panic!("the acquire stage never listened: {e}"),
        }
    };
    let text = std::fs::read_to_string(session.join("raw.csv")).unwrap();
    for (i, line) in text.lines().enumerate() {
        if i == 1000 {
            writeln!(sock, "12,not-a-number,broken").unwrap();
        }
        writeln!(sock, "{line}").unwrap();
    }
    drop(sock);
    let (log, recorded) = finish(run, tmp.path());
    assert!(log.contains("malformed line skipped") && log.contains("12,not-a-number,broken"), "{log}");
    let from_file: Vec<RawFrame> = csv::read_csv(&session.join("raw.csv")).unwrap();
    assert!(same(&recorded, &from_file), "the live recording differs from the file");
}

#[test]
fn udp_datagrams_record_the_same_frames_as_the_file() {
    let tmp = tempfile::tempdir().unwrap();
    let session = simulated_session(tmp.path());
    let port = std::net::UdpSocket::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port();
    let run = start_live_run(tmp.path(), &format!("udp = \"127.0.0.1:{port}\""));
    let sock = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();
    sock.connect(("127.0.0.1", port)).unwrap();
    sock.set_read_timeout(Some(Duration::from_millis(50))).unwrap();
    // An empty datagram is an empty line (skipped); until the stage has bound
    // the port, the kernel answers it with "connection refused".
    let deadline = Instant::now() + Duration::from_secs(20);
    loop {
        let _ = sock.send(b"");
        let mut b = [0u8; 1];
        match sock.recv(&mut b) {
            Err(e) if e.kind() == std::io::ErrorKind::ConnectionRefused => {
                assert!(Instant::now() < deadline, "the acquire stage never bound its port");
                std::thread::sleep(Duration::from_millis(20));
            }
            _ => break,
        }
    }
    let text = std::fs::read_to_string(session.join("raw.csv")).unwrap();
    // Header and 5000 frames, 20 lines a datagram, paced so loopback drops none.
    let lines: Vec<&str> = text.lines().take(5001).collect();
    for chunk in lines.chunks(20) {
        sock.send((chunk.join("\n") + "\n").as_bytes()).unwrap();
        std::thread::sleep(Duration::from_millis(1));
    }
    sock.send(b"END").unwrap();
    let (_, recorded) = finish(run, tmp.path());
    let from_file: Vec<RawFrame> = csv::read_csv(&session.join("raw.csv")).unwrap().into_iter().take(5000).collect();
    assert!(same(&recorded, &from_file), "the UDP recording differs from the file");
}
